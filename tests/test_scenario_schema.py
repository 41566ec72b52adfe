"""The scenario format: bundled files load, bad input is refused with the right key path."""

from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Any

import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from gcs.scenario_file import load_scenario
from planning.errors import ScenarioError
from planning.scenario import Autopilot
from planning.scenario_schema import parse_scenario, scenario_to_mapping

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"
BUNDLED = sorted(SCENARIOS.glob("*.yaml"))


def minimal() -> dict[str, Any]:
    """A small valid scenario mapping (two vehicles, one target, one blade, one obstacle)."""
    return {
        "name": "mini",
        "timing": {"dt": 0.1, "horizon": 6.0},
        "workspace": {"min": [0, 0, 0], "max": [10, 10, 5]},
        "obstacles": [{"name": "pole", "min": [4, 4, 0], "max": [5, 5, 4]}],
        "targets": [{"name": "T1", "min": [1, 3, 1], "max": [2, 4, 2], "yaw": 0.5,
                     "vehicles": ["uav1"]}],
        "blades": [{"name": "b1", "rotor_shaft": [7, 5, 4], "leading_edge": [7, 5, 1.5],
                    "distance": 2.0, "margin": 0.5,
                    "sides": [{"name": "b1_front", "min": [5.1, 5.9, 1], "max": [6.1, 6.9, 2]}]}],
        "vehicles": [
            {"name": "uav1", "home": [1, 1, 0.5], "max_velocity": 1.0, "max_acceleration": 1.0},
            {"name": "uav2", "home": [8, 8, 0.5], "max_velocity": [1, 1, 0.5],
             "max_acceleration": 2, "replan_max_velocity": 2, "replan_max_acceleration": 4,
             "mavlink": {"system_id": 7, "autopilot": "ardupilot"}},
        ],
        "safety": {"min_separation": 1.0, "robustness_margin": 0.2},
    }


# ------------------------------------------------------------------ bundled files


@pytest.mark.parametrize("path", BUNDLED, ids=[p.stem for p in BUNDLED])
def test_bundled_scenarios_load_and_round_trip(path: Path) -> None:
    s = load_scenario(path)
    assert s.vehicles
    assert parse_scenario(scenario_to_mapping(s), "again") == s


def test_the_bundled_set_is_complete() -> None:
    assert {p.stem for p in BUNDLED} >= {"wind_turbine", "two_drones", "single_drone"}


def test_wind_turbine_matches_table_2() -> None:
    s = load_scenario(SCENARIOS / "wind_turbine.yaml")
    t = s.timing
    assert (t.dt_s, t.horizon_s, t.inspect_time_s, t.blade_time_s) == (0.05, 13.0, 1.0, 1.5)
    assert t.n_steps == 260
    assert s.workspace.hi[0] - s.workspace.lo[0] == 8
    assert s.workspace.hi[1] - s.workspace.lo[1] == 20
    assert s.workspace.hi[2] - s.workspace.lo[2] == 14
    assert [v.max_velocity_mps for v in s.vehicles] == [(1, 1, 1), (0.7, 0.7, 0.7), (1, 1, 1)]
    assert [v.max_acceleration_mps2 for v in s.vehicles] == [(1, 1, 1), (0.7, 0.7, 0.7), (1, 1, 1)]
    assert all(v.replan_max_velocity_mps == (2, 2, 2) for v in s.vehicles)
    assert all(v.replan_max_acceleration_mps2 == (5, 5, 5) for v in s.vehicles)
    assert [v.mavlink.system_id for v in s.vehicles] == [1, 2, 3]
    assert all(v.mavlink.autopilot is Autopilot.PX4 for v in s.vehicles)
    assert (s.safety.min_separation_m, s.safety.robustness_margin) == (1.0, 0.2)
    assert (s.smoothing, s.replan.threshold_m) == (10, 1.0)
    w = s.weights
    assert (w.workspace, w.obstacles, w.separation, w.targets, w.blades, w.home) == (2, 4, 3, 1, 1, 1)
    assert len(s.targets) == 9
    assert len(s.blades) == 1 and len(s.blades[0].sides) == 2
    b = s.blades[0]
    assert (b.distance_m, b.margin_m) == (2.5, 1.0)
    assert math.dist(b.rotor_shaft, b.leading_edge) == pytest.approx(7.0)
    assert max(o.hi[2] for o in s.obstacles) == pytest.approx(12.0)  # a 12 m turbine
    assert s.origin is not None


def _axis_time(d: float, v: float, a: float) -> float:
    """Rest-to-rest minimum time over distance d [m] with |v| <= v, |a| <= a."""
    d = abs(d)
    return 2 * math.sqrt(d / a) if d <= v * v / a else d / v + v / a


def _boxes_overlap(a: Any, b: Any) -> bool:
    return all(a.lo[j] < b.hi[j] and b.lo[j] < a.hi[j] for j in range(3))


@pytest.mark.parametrize("path", BUNDLED, ids=[p.stem for p in BUNDLED])
def test_bundled_tasks_are_reachable_in_time(path: Path) -> None:
    """Every task alone: some capable vehicle flies there, dwells and returns within the horizon.

    A necessary condition for feasibility, with the task region shrunk by the
    robustness margin (rest-to-rest per axis, the vehicle's own limits).
    """
    s = load_scenario(path)
    margin = max(s.safety.robustness_margin, 0.05)
    tasks = [(t.region, s.timing.inspect_time_s, t.vehicles) for t in s.targets]
    tasks += [(side.region, s.timing.blade_time_s, b.vehicles) for b in s.blades for side in b.sides]
    for region, dwell, who in tasks:
        for obs in s.obstacles:
            assert not _boxes_overlap(region, obs), f"{region.name} intersects {obs.name}"
        best = math.inf
        for name in who:
            v = s.vehicle(name)
            q = [min(max(v.home_enu_m[j], region.lo[j] + margin), region.hi[j] - margin) for j in range(3)]
            one_way = max(_axis_time(q[j] - v.home_enu_m[j], v.max_velocity_mps[j],
                                     v.max_acceleration_mps2[j]) for j in range(3))
            best = min(best, 2 * one_way + dwell)
        assert best <= s.timing.horizon_s, f"{region.name}: {best:.1f} s > horizon"


def test_wind_turbine_sides_lie_in_the_blade_band() -> None:
    s = load_scenario(SCENARIOS / "wind_turbine.yaml")
    b = s.blades[0]
    for side in b.sides:
        c = side.region.center
        # distance from the centre to the vertical blade segment
        z = min(max(c[2], b.leading_edge[2]), b.rotor_shaft[2])
        d = math.dist(c, (b.rotor_shaft[0], b.rotor_shaft[1], z))
        assert b.distance_m - b.margin_m + 0.2 < d < b.distance_m + b.margin_m - 0.2, side.name


# ------------------------------------------------------------------ defaults


def test_defaults() -> None:
    m = minimal()
    s = parse_scenario(m, "x.yaml")
    assert s.smoothing == 10.0
    assert s.replan.threshold_m == 1.0
    assert (s.timing.inspect_time_s, s.timing.blade_time_s) == (1.0, 1.5)
    assert s.weights.obstacles == 1.0
    u1, u2 = s.vehicles
    assert u1.home_radius_m == 0.5
    assert u1.replan_max_velocity_mps == u1.max_velocity_mps == (1.0, 1.0, 1.0)
    assert u1.replan_max_acceleration_mps2 == (1.0, 1.0, 1.0)
    assert (u1.mavlink.system_id, u1.mavlink.component_id, u1.mavlink.autopilot) == (1, 1, Autopilot.PX4)
    assert (u2.mavlink.system_id, u2.mavlink.autopilot) == (7, Autopilot.ARDUPILOT)
    assert u1.mavlink.setpoint_lead_s == u2.mavlink.setpoint_lead_s == 0.0  # default: on time
    assert u2.max_velocity_mps == (1.0, 1.0, 0.5)
    assert s.blades[0].vehicles == ("uav1", "uav2")  # default: everyone
    assert s.targets[0].vehicles == ("uav1",)
    assert s.origin is None and s.description == ""


def test_second_vehicle_default_system_id_is_index_plus_one() -> None:
    m = minimal()
    del m["vehicles"][1]["mavlink"]
    assert parse_scenario(m, "x").vehicles[1].mavlink.system_id == 2


# ------------------------------------------------------------------ refusals


def _set(path: str, value: Any) -> Any:
    """A mutation setting ``a.b[1].c`` to value (or deleting it when value is _DEL)."""

    def mutate(m: dict[str, Any]) -> None:
        parts: list[str | int] = []
        for token in path.replace("]", "").replace("[", ".").split("."):
            parts.append(int(token) if token.isdigit() else token)
        node: Any = m
        for p in parts[:-1]:
            node = node[p]
        if value is _DEL:
            del node[parts[-1]]
        else:
            node[parts[-1]] = value

    return mutate


_DEL = object()
NAN = float("nan")
INF = float("inf")

BAD: list[tuple[str, Any, str, str]] = [
    # (id, mutation, expected key path, expected words in the reason)
    ("unknown-top", _set("weigths", {}), "weigths", "unknown key 'weigths' (did you mean 'weights'?)"),
    ("unknown-vehicle-key", _set("vehicles[1].max_velocty", 1), "vehicles[1].max_velocty",
     "did you mean 'max_velocity'?"),
    ("unknown-no-suggestion", _set("timing.zzz", 1), "timing.zzz", "known keys: dt, horizon"),
    ("missing-top", _set("safety", _DEL), "", "missing key 'safety'"),
    ("missing-vehicle-key", _set("vehicles[0].home", _DEL), "vehicles[0]", "missing key 'home'"),
    ("missing-box-max", _set("obstacles[0].max", _DEL), "obstacles[0]", "missing key 'max'"),
    ("negative-velocity", _set("vehicles[1].max_velocity", -1), "vehicles[1].max_velocity",
     "must be > 0, got -1"),
    ("zero-accel-axis", _set("vehicles[0].max_acceleration", [1, 0, 1]),
     "vehicles[0].max_acceleration[1]", "must be > 0, got 0"),
    ("limit-two-axes", _set("vehicles[0].max_velocity", [1, 1]), "vehicles[0].max_velocity",
     "3 numbers, got 2 items"),
    ("limit-text", _set("vehicles[0].max_velocity", "fast"), "vehicles[0].max_velocity",
     "must be a number or a list"),
    ("number-as-text", _set("timing.dt", "1e-1"), "timing.dt", "YAML reads this as text"),
    ("bool-number", _set("smoothing", True), "smoothing", "must be a number, got a boolean"),
    ("nan", _set("timing.horizon", NAN), "timing.horizon", "finite"),
    ("inf-home", _set("vehicles[0].home", [1, INF, 0.5]), "vehicles[0].home[1]", "finite"),
    ("inverted-box", _set("obstacles[0].max", [5, 3, 4]), "obstacles[0]",
     "inverted or empty box: min y = 4 must be < max y = 3"),
    ("flat-workspace", _set("workspace.max", [10, 10, 0]), "workspace", "min z = 0 must be < max z = 0"),
    ("capability-unknown", _set("targets[0].vehicles", ["uav1", "uav3"]), "targets[0].vehicles[1]",
     "unknown vehicle 'uav3' (did you mean"),
    ("capability-empty", _set("blades[0].vehicles", []), "blades[0].vehicles", "nobody may do this task"),
    ("capability-twice", _set("targets[0].vehicles", ["uav1", "uav1"]), "targets[0].vehicles[1]",
     "listed twice"),
    ("duplicate-vehicle", _set("vehicles[1].name", "uav1"), "vehicles[1].name",
     "duplicate vehicle name 'uav1' (also at vehicles[0])"),
    ("duplicate-obstacle", _set("obstacles", [{"name": "a", "min": [4, 4, 0], "max": [5, 5, 1]},
                                              {"name": "a", "min": [6, 1, 0], "max": [7, 2, 1]}]),
     "obstacles[1].name", "duplicate obstacle name 'a'"),
    ("bad-name", _set("targets[0].name", "T 1"), "targets[0].name", "is not a valid name"),
    ("name-with-colon", _set("vehicles[0].name", "uav:1"), "vehicles[0].name", "is not a valid name"),
    ("home-in-obstacle", _set("vehicles[0].home", [4.5, 4.5, 1]), "vehicles[0].home",
     "inside obstacle 'pole'"),
    ("home-outside", _set("vehicles[1].home", [8, 11, 0.5]), "vehicles[1].home",
     "not inside the workspace"),
    ("home-on-boundary", _set("vehicles[1].home", [8, 8, 0]), "vehicles[1].home",
     "not inside the workspace"),
    ("homes-too-close", _set("vehicles[1].home", [1.5, 1.5, 0.5]), "vehicles[1].home",
     "closer than safety.min_separation"),
    ("target-outside", _set("targets[0].max", [2, 4, 6]), "targets[0]", "is not inside the workspace"),
    ("side-outside", _set("blades[0].sides[0].min", [-1, 5.9, 1]), "blades[0].sides[0]",
     "blade side 'b1_front'"),
    ("target-in-obstacle", _set("targets[0]", {"name": "T1", "min": [4.2, 4.2, 1], "max": [4.8, 4.8, 2]}),
     "targets[0]", "entirely inside obstacle 'pole'"),
    ("blade-outside", _set("blades[0].rotor_shaft", [7, 5, 9]), "blades[0].rotor_shaft",
     "outside the workspace"),
    ("blade-degenerate", _set("blades[0].leading_edge", [7, 5, 4]), "blades[0].leading_edge",
     "must differ from rotor_shaft"),
    ("blade-margin", _set("blades[0].margin", 2.0), "blades[0].margin", "must be < distance"),
    ("side-too-far", _set("blades[0].sides[0]", {"name": "far", "min": [0, 8, 1], "max": [1, 9, 2]}),
     "blades[0].sides[0]", "no point of blade side 'far' is within 1.5..2.5 m of the blade"),
    ("side-too-close", _set("blades[0].sides[0]", {"name": "near", "min": [7.2, 5.2, 2], "max": [7.6, 5.6, 3]}),
     "blades[0].sides[0]", "its points are 0.28..0.85 m away"),
    ("blade-no-sides", _set("blades[0].sides", []), "blades[0].sides", "must not be empty"),
    ("dt-not-dividing", _set("timing.dt", 0.07), "timing.dt", "must divide the horizon"),
    ("dt-too-large", _set("timing.dt", 5.0), "timing.dt", "at most half the horizon"),
    ("too-many-steps", _set("timing.dt", 0.0001), "timing.dt", "more than the 20000 allowed"),
    ("inspect-too-long", _set("timing.inspect_time", 7.0), "timing.inspect_time",
     "must not exceed the horizon (6 s), got 7"),
    ("blade-time-zero", _set("timing.blade_time", 0), "timing.blade_time", "must be > 0"),
    ("duplicate-sysid", _set("vehicles[1].mavlink.system_id", 1), "vehicles[1].mavlink.system_id",
     "system id 1 is already used by vehicle 'uav1'"),
    ("sysid-range", _set("vehicles[1].mavlink.system_id", 256), "vehicles[1].mavlink.system_id",
     "between 1 and 255"),
    ("sysid-float", _set("vehicles[1].mavlink.system_id", 2.5), "vehicles[1].mavlink.system_id",
     "whole number"),
    ("autopilot", _set("vehicles[1].mavlink.autopilot", "inav"), "vehicles[1].mavlink.autopilot",
     "must be one of px4, ardupilot"),
    ("lead-negative", _set("vehicles[1].mavlink.setpoint_lead", -0.2), "vehicles[1].mavlink.setpoint_lead",
     "must be >= 0"),
    ("lead-too-long", _set("vehicles[1].mavlink.setpoint_lead", 5), "vehicles[1].mavlink.setpoint_lead",
     "must be at most 2 s"),
    ("replan-below-normal", _set("vehicles[1].replan_max_velocity", 0.8), "vehicles[1].replan_max_velocity",
     "must be >= max_velocity on every axis; on x 0.8 < 1"),
    ("weights-zero", _set("weights", {"home": 0}), "weights.home", "must be > 0"),
    ("weights-unknown", _set("weights", {"target": 2}), "weights.target", "did you mean 'targets'?"),
    ("smoothing-negative", _set("smoothing", -10), "smoothing", "must be > 0, got -10"),
    ("separation-zero", _set("safety.min_separation", 0), "safety.min_separation", "must be > 0"),
    ("margin-negative", _set("safety.robustness_margin", -0.1), "safety.robustness_margin", "must be >= 0"),
    ("replan-threshold", _set("replan", {"threshold": -1}), "replan.threshold", "must be > 0"),
    ("origin-lat", _set("origin", {"lat": 91, "lon": 0, "alt": 0}), "origin.lat", "latitude"),
    ("origin-missing-alt", _set("origin", {"lat": 50, "lon": 14}), "origin", "missing key 'alt'"),
    ("vehicles-empty", _set("vehicles", []), "vehicles", "must not be empty"),
    ("vehicles-mapping", _set("vehicles", {"uav1": {}}), "vehicles", "must be a list"),
    ("timing-list", _set("timing", [0.1, 6]), "timing", "must be a mapping"),
    ("name-empty", _set("name", " "), "name", "must not be empty"),
    ("yaw-text", _set("targets[0].yaw", "east"), "targets[0].yaw", "must be a number"),
    ("non-text-key", _set("timing.5", 1), "timing", "keys must be text"),
]


@pytest.mark.parametrize(("mutate", "key_path", "words"), [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_bad_input_names_key_path(mutate: Any, key_path: str, words: str) -> None:
    m = minimal()
    mutate(m)
    with pytest.raises(ScenarioError) as info:
        parse_scenario(m, "bad.yaml")
    err = info.value
    assert err.key_path == key_path
    assert words in err.reason
    assert err.source == "bad.yaml"
    line = str(err)
    assert "\n" not in line
    assert line == f"bad.yaml: {key_path}: {err.reason}" if key_path else line == f"bad.yaml: {err.reason}"


def test_minimal_is_valid() -> None:
    parse_scenario(minimal(), "x")  # the base of every refusal test must itself pass


def test_not_a_mapping() -> None:
    with pytest.raises(ScenarioError, match="a scenario must be a mapping"):
        parse_scenario([1, 2], "x.yaml")  # type: ignore[arg-type]


# ------------------------------------------------------------------ file loading


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "s.yaml"
    p.write_text(text, encoding="utf-8")
    return p


def test_yaml_syntax_error_has_line_number(tmp_path: Path) -> None:
    p = _write(tmp_path, "name: x\ntiming: {dt: 0.1, horizon: 6\nworkspace: {}\n")
    with pytest.raises(ScenarioError) as info:
        load_scenario(p)
    msg = str(info.value)
    assert msg.startswith(f"{p}: line ")
    assert "YAML syntax error" in msg
    assert "\n" not in msg


def test_yaml_bad_indentation_line(tmp_path: Path) -> None:
    p = _write(tmp_path, "name: x\ntiming:\n  dt: 0.1\n   horizon: 6\n")
    with pytest.raises(ScenarioError, match=r"line 4, column \d+: YAML syntax error"):
        load_scenario(p)


def test_duplicate_key_refused_with_lines(tmp_path: Path) -> None:
    m = minimal()
    text = yaml.safe_dump(m, sort_keys=False).replace(
        "  max_velocity: 1.0\n", "  max_velocity: 1.0\n  max_velocity: 3.0\n", 1)
    p = _write(tmp_path, text)
    with pytest.raises(ScenarioError, match=r"key 'max_velocity' is written twice \(first on line \d+\)"):
        load_scenario(p)


def test_missing_file(tmp_path: Path) -> None:
    p = tmp_path / "nope.yaml"
    with pytest.raises(ScenarioError) as info:
        load_scenario(p)
    assert str(info.value) == f"{p}: no such file"


def test_directory_and_empty_file(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="is a directory"):
        load_scenario(tmp_path)
    with pytest.raises(ScenarioError, match="the file is empty"):
        load_scenario(_write(tmp_path, "# nothing\n"))


def test_semantic_error_from_file_names_file(tmp_path: Path) -> None:
    m = minimal()
    m["vehicles"][1]["max_velocity"] = -1
    text = yaml.safe_dump(m, sort_keys=False)
    p = _write(tmp_path, text)
    with pytest.raises(ScenarioError) as info:
        load_scenario(p)
    lines = text.splitlines()
    expected = 1 + max(i for i, s in enumerate(lines) if s.strip().startswith("max_velocity:"))
    assert str(info.value) == f"{p}: vehicles[1].max_velocity: must be > 0, got -1 (line {expected})"


def test_line_of_a_missing_key_is_its_parent(tmp_path: Path) -> None:
    text = "name: x\ntiming:\n  dt: 0.1\nworkspace: {min: [0, 0, 0], max: [1, 1, 1]}\n"
    with pytest.raises(ScenarioError) as info:
        load_scenario(_write(tmp_path, text))
    assert info.value.key_path == ""
    text = text + "vehicles: []\nsafety: {min_separation: 1, robustness_margin: 0}\n"
    with pytest.raises(ScenarioError) as info:
        load_scenario(_write(tmp_path, text))
    assert info.value.key_path == "timing"
    assert info.value.reason.endswith("missing key 'horizon' (required keys: dt, horizon) (line 2)")


# ------------------------------------------------------------------ round trip (property)

coord = st.floats(min_value=0.5, max_value=3.5, allow_nan=False)
limit = st.floats(min_value=0.1, max_value=5.0, allow_nan=False)


@st.composite
def valid_mappings(draw: st.DrawFn) -> dict[str, Any]:
    m = minimal()
    m["timing"] = {"dt": draw(st.sampled_from([0.05, 0.1, 0.2, 0.25])),
                   "horizon": draw(st.sampled_from([4.0, 6.0, 13.0])),
                   "inspect_time": draw(st.floats(0.1, 2.0))}
    m["vehicles"][0]["home"] = [draw(coord), draw(coord), draw(st.floats(0.1, 3.0))]
    m["vehicles"][0]["max_velocity"] = draw(st.one_of(limit, st.lists(limit, min_size=3, max_size=3)))
    m["vehicles"][1]["max_acceleration"] = draw(st.lists(limit, min_size=3, max_size=3))
    m["vehicles"][1]["replan_max_acceleration"] = [5.0, 5.0, 5.0]
    m["vehicles"][1]["home_radius"] = draw(st.floats(0.1, 1.0))
    if draw(st.booleans()):
        m["targets"][0].pop("yaw")
    if draw(st.booleans()):
        m["targets"][0].pop("vehicles")
    m["weights"] = {k: draw(st.floats(0.1, 10)) for k in draw(st.sets(st.sampled_from(
        ["workspace", "obstacles", "separation", "targets", "blades", "home"])))}
    if draw(st.booleans()):
        m["origin"] = {"lat": draw(st.floats(-90, 90)), "lon": draw(st.floats(-180, 180)),
                       "alt": draw(st.floats(-100, 4000))}
    m["smoothing"] = draw(st.floats(0.5, 100))
    if draw(st.booleans()):
        m["vehicles"][1]["mavlink"]["setpoint_lead"] = draw(st.floats(0.0, 2.0))
    return m


@settings(max_examples=30, deadline=None)
@given(valid_mappings())
def test_round_trip(m: dict[str, Any]) -> None:
    s = parse_scenario(copy.deepcopy(m), "x")
    back = scenario_to_mapping(s)
    assert parse_scenario(back, "y") == s
    # ... and through YAML text, as a file would be written
    text = yaml.dump(back, Dumper=getattr(yaml, "CSafeDumper", yaml.SafeDumper))
    assert parse_scenario(yaml.load(text, Loader=getattr(yaml, "CSafeLoader", yaml.SafeLoader)), "z") == s


def test_schema_module_is_pure() -> None:
    """planning/ reads no files: the schema works on plain data only."""
    import ast

    import planning.scenario_schema as schema

    tree = ast.parse(Path(schema.__file__).read_text(encoding="utf-8"))
    imported = {alias.name.split(".")[0] for node in ast.walk(tree) if isinstance(node, ast.Import)
                for alias in node.names}
    imported |= {(node.module or "").split(".")[0] for node in ast.walk(tree)
                 if isinstance(node, ast.ImportFrom)}
    assert not imported & {"os", "pathlib", "io", "yaml", "socket", "time", "gcs", "mavlink_bridge"}
