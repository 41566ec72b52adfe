"""The scenario file format: validate a plain mapping (parsed YAML) into a :class:`Scenario`.

The format is documented key by key in ``docs/scenario.md``. Everything is in
the scenario's local ENU frame (x east, y north, z up) in metres, seconds and
radians. The parser is strict: an unknown key, a missing key, a wrong type, a
non-finite number or a geometrically impossible mission is refused with a
:class:`~planning.errors.ScenarioError` naming the key path
(``vehicles[1].max_velocity``) and what is wrong, on one line.

Defaults (documented in ``docs/scenario.md``): tuning parameters default to the
paper's Table 2 values (``smoothing`` 10, ``replan.threshold`` 1 m,
``timing.inspect_time`` 1 s, ``timing.blade_time`` 1.5 s), every wSTL weight to
1 (unweighted), ``home_radius`` to 0.5 m, the replanner's relaxed limits to the
vehicle's normal limits, a target's or blade's ``vehicles`` to every vehicle,
``mavlink.system_id`` to the vehicle's index + 1, ``component_id`` to 1 and
``autopilot`` to ``px4``. Geometry, vehicle limits and safety values have no
defaults: they must be written down.

:func:`scenario_to_mapping` is the inverse: it writes a scenario back as a
mapping that :func:`parse_scenario` accepts and that turns into an equal
scenario.
"""

from __future__ import annotations

import difflib
import math
import re
from collections.abc import Callable, Mapping, Sequence
from typing import Any, TypeVar

from planning.errors import ScenarioError
from planning.geometry import box_contains, box_covers, segment_distance
from planning.scenario import (
    AssignmentConfig,
    AssignmentSolver,
    Autopilot,
    Blade,
    BladeSide,
    Box,
    MavlinkConfig,
    Origin,
    ReplanConfig,
    Safety,
    Scenario,
    Target,
    Timing,
    Vec3,
    Vehicle,
    Weights,
)

__all__ = ["parse_scenario", "scenario_to_mapping", "MAX_SAMPLES"]

#: Refuse horizons with more samples than this (horizon / dt): the optimizer's
#: problem grows linearly with it and beyond this it is surely a typo.
MAX_SAMPLES = 20_000

# Names end up inside requirement names (``obstacle:<box>:<veh>``,
# ``separation:<a>-<b>``), rerun entity paths and CLI arguments (NAME=URL), so
# they are identifiers: no ':', '-', '/', '=' or spaces.
_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")

# Relative tolerance when checking that dt divides the horizon.
_DIVIDE_TOL = 1e-6

_T = TypeVar("_T")


# --------------------------------------------------------------------------- reading


class _Reader:
    """Typed access to one node of the mapping, knowing its key path for error messages."""

    def __init__(self, value: Any, path: str, source: str) -> None:
        self.value = value
        self.path = path
        self.source = source

    def error(self, reason: str, key: str | None = None) -> ScenarioError:
        return ScenarioError(self.child_path(key) if key is not None else self.path, reason, self.source)

    def child_path(self, key: str | int) -> str:
        if isinstance(key, int):
            return f"{self.path}[{key}]"
        return f"{self.path}.{key}" if self.path else key

    # -- containers

    def mapping(self, required: Sequence[str], optional: Sequence[str]) -> dict[str, _Reader]:
        """The node as a mapping with exactly these keys (all of ``required``, any of ``optional``)."""
        if not isinstance(self.value, Mapping):
            raise self.error(f"must be a mapping with keys {_key_list(required, optional)}, "
                             f"got {_describe(self.value)}")
        known = list(required) + list(optional)
        out: dict[str, _Reader] = {}
        for key, value in self.value.items():
            if not isinstance(key, str):
                raise self.error(f"keys must be text, got {_describe(key)} key {key!r}")
            if key not in known:
                raise self.error(f"unknown key {key!r}{_suggest(key, known)}", key)
            out[key] = _Reader(value, self.child_path(key), self.source)
        for key in required:
            if key not in out:
                raise self.error(f"missing key {key!r} (required keys: {', '.join(required)})")
        return out

    def sequence(self, allow_empty: bool = True) -> list[_Reader]:
        """The node as a list of child nodes."""
        if isinstance(self.value, (str, bytes)) or not isinstance(self.value, Sequence):
            raise self.error(f"must be a list, got {_describe(self.value)}")
        if not allow_empty and len(self.value) == 0:
            raise self.error("must not be empty")
        return [_Reader(v, self.child_path(i), self.source) for i, v in enumerate(self.value)]

    # -- scalars

    def number(self, *, positive: bool = False, non_negative: bool = False) -> float:
        """A finite real number (ints accepted; booleans and text refused)."""
        v = self.value
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            hint = ""
            if isinstance(v, str) and _looks_numeric(v):
                hint = (" (YAML reads this as text; write it without quotes, and write "
                        "exponents with a dot, e.g. 1.0e-3)")
            raise self.error(f"must be a number, got {_describe(v)}{hint}")
        x = float(v)
        if not math.isfinite(x):
            raise self.error(f"must be a finite number, got {x}")
        if positive and not x > 0:
            raise self.error(f"must be > 0, got {_fmt(x)}")
        if non_negative and x < 0:
            raise self.error(f"must be >= 0, got {_fmt(x)}")
        return x

    def integer(self, lo: int, hi: int) -> int:
        v = self.value
        if isinstance(v, bool) or not isinstance(v, int):
            if isinstance(v, float) and v.is_integer():
                v = int(v)
            else:
                raise self.error(f"must be a whole number, got {_describe(v)}")
        if not lo <= v <= hi:
            raise self.error(f"must be between {lo} and {hi}, got {v}")
        return int(v)

    def text(self) -> str:
        if not isinstance(self.value, str):
            raise self.error(f"must be text, got {_describe(self.value)}")
        return self.value

    def name(self) -> str:
        s = self.text()
        if not _NAME_RE.match(s):
            raise self.error(f"{s!r} is not a valid name: use letters, digits and '_', "
                             "starting with a letter or '_'")
        return s

    def vec3(self) -> Vec3:
        """A point or vector [x, y, z]."""
        items = self._three()
        return (items[0].number(), items[1].number(), items[2].number())

    def limit3(self) -> Vec3:
        """A positive per-axis bound: a scalar (all axes) or [x, y, z]."""
        if isinstance(self.value, (int, float)) and not isinstance(self.value, bool):
            x = self.number(positive=True)
            return (x, x, x)
        if isinstance(self.value, (str, bytes)) or not isinstance(self.value, Sequence):
            raise self.error(f"must be a number or a list [x, y, z] of numbers, got {_describe(self.value)}")
        items = self._three()
        return (items[0].number(positive=True), items[1].number(positive=True),
                items[2].number(positive=True))

    def _three(self) -> list[_Reader]:
        if isinstance(self.value, (str, bytes)) or not isinstance(self.value, Sequence):
            raise self.error(f"must be a list [x, y, z] of 3 numbers, got {_describe(self.value)}")
        if len(self.value) != 3:
            raise self.error(f"must be a list [x, y, z] of 3 numbers, got {len(self.value)} items")
        return self.sequence()


def _describe(v: Any) -> str:
    if v is None:
        return "nothing (null)"
    if isinstance(v, bool):
        return f"a boolean ({str(v).lower()})"
    if isinstance(v, str):
        return f"text {v!r}"
    if isinstance(v, (int, float)):
        return f"the number {_fmt(float(v))}"
    if isinstance(v, Mapping):
        return "a mapping"
    if isinstance(v, Sequence):
        return f"a list of {len(v)} items"
    return f"a {type(v).__name__}"


def _fmt(x: float) -> str:
    return str(int(x)) if x.is_integer() and abs(x) < 1e15 else repr(x)


def _looks_numeric(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


def _suggest(word: str, known: Sequence[str]) -> str:
    close = difflib.get_close_matches(word, list(known), n=1, cutoff=0.6)
    if close:
        return f" (did you mean {close[0]!r}?)"
    return f"; known keys: {', '.join(known)}"


def _key_list(required: Sequence[str], optional: Sequence[str]) -> str:
    keys = list(required) + [f"{k}?" for k in optional]
    return "{" + ", ".join(keys) + "}"


def _opt(fields: Mapping[str, _Reader], key: str, read: Callable[[_Reader], _T], default: _T) -> _T:
    return read(fields[key]) if key in fields else default


# --------------------------------------------------------------------------- sections

_TOP_REQUIRED = ("name", "timing", "workspace", "vehicles", "safety")
_TOP_OPTIONAL = ("description", "origin", "obstacles", "targets", "blades",
                 "smoothing", "weights", "replan", "assignment")


def _minmax(r: _Reader, f: Mapping[str, _Reader], name: str) -> Box:
    """The box ``{min, max}`` read from the fields ``f`` of node ``r``."""
    lo = f["min"].vec3()
    hi = f["max"].vec3()
    for j, axis in enumerate("xyz"):
        if not lo[j] < hi[j]:
            raise r.error(f"inverted or empty box: min {axis} = {_fmt(lo[j])} must be < "
                          f"max {axis} = {_fmt(hi[j])}")
    return Box(name, lo, hi)


def _box(r: _Reader, name: str) -> Box:
    """A node ``{min, max}``."""
    return _minmax(r, r.mapping(("min", "max"), ()), name)


def _named_box(r: _Reader, extra: Sequence[str] = ()) -> tuple[str, Box, dict[str, _Reader]]:
    """A list entry ``{name, min, max, ...extra}``: its name, box and all its fields."""
    f = r.mapping(("name", "min", "max"), extra)
    name = f["name"].name()
    return name, _minmax(r, f, name), f


def _timing(r: _Reader) -> Timing:
    f = r.mapping(("dt", "horizon"), ("inspect_time", "blade_time"))
    dt = f["dt"].number(positive=True)
    horizon = f["horizon"].number(positive=True)
    ratio = horizon / dt
    n = round(ratio)
    if n < 2:
        raise f["dt"].error(f"must be at most half the horizon ({_fmt(horizon)} s), got {_fmt(dt)}")
    if abs(ratio - n) > _DIVIDE_TOL * max(1.0, ratio):
        raise f["dt"].error(f"must divide the horizon: {_fmt(horizon)} s / {_fmt(dt)} s = "
                            f"{ratio:.6g} is not a whole number of steps")
    if n > MAX_SAMPLES:
        raise f["dt"].error(f"gives {n} steps over the {_fmt(horizon)} s horizon, more than "
                            f"the {MAX_SAMPLES} allowed; use a larger dt")
    inspect = _opt(f, "inspect_time", lambda x: x.number(positive=True), 1.0)
    blade = _opt(f, "blade_time", lambda x: x.number(positive=True), 1.5)
    for key, value in (("inspect_time", inspect), ("blade_time", blade)):
        if value > horizon:
            raise r.error(f"must not exceed the horizon ({_fmt(horizon)} s), got {_fmt(value)}", key)
    return Timing(dt_s=dt, horizon_s=horizon, inspect_time_s=inspect, blade_time_s=blade)


def _origin(r: _Reader) -> Origin:
    f = r.mapping(("lat", "lon", "alt"), ())
    lat = f["lat"].number()
    lon = f["lon"].number()
    if not -90.0 <= lat <= 90.0:
        raise f["lat"].error(f"must be a latitude in [-90, 90] degrees, got {_fmt(lat)}")
    if not -180.0 <= lon <= 180.0:
        raise f["lon"].error(f"must be a longitude in [-180, 180] degrees, got {_fmt(lon)}")
    return Origin(lat_deg=lat, lon_deg=lon, alt_m=f["alt"].number())


def _safety(r: _Reader) -> Safety:
    f = r.mapping(("min_separation", "robustness_margin"), ())
    return Safety(min_separation_m=f["min_separation"].number(positive=True),
                  robustness_margin=f["robustness_margin"].number(non_negative=True))


def _weights(r: _Reader) -> Weights:
    keys = ("workspace", "obstacles", "separation", "targets", "blades", "home")
    f = r.mapping((), keys)
    return Weights(**{k: f[k].number(positive=True) for k in keys if k in f})


def _assignment(r: _Reader) -> AssignmentConfig:
    f = r.mapping((), ("time_limit", "solver"))
    limit = _opt(f, "time_limit", lambda x: x.number(positive=True), None)
    solver = AssignmentSolver.ROUTING
    if "solver" in f:
        text = f["solver"].text()
        known = [s.value for s in AssignmentSolver]
        if text not in known:
            raise f["solver"].error(f"must be one of {', '.join(known)}, got {text!r}")
        solver = AssignmentSolver(text)
    return AssignmentConfig(time_limit_s=limit, solver=solver)


def _replan(r: _Reader) -> ReplanConfig:
    f = r.mapping((), ("threshold",))
    return ReplanConfig(threshold_m=_opt(f, "threshold", lambda x: x.number(positive=True), 1.0))


#: Largest ``mavlink.setpoint_lead`` [s]: a controller's lag is a fraction of a second; more is a mistake.
MAX_SETPOINT_LEAD_S = 2.0

_VEHICLE_REQUIRED = ("name", "home", "max_velocity", "max_acceleration")
_VEHICLE_OPTIONAL = ("home_radius", "replan_max_velocity", "replan_max_acceleration", "mavlink")


def _mavlink(r: _Reader | None, index: int) -> MavlinkConfig:
    if r is None:
        return MavlinkConfig(system_id=index + 1)
    f = r.mapping((), ("system_id", "component_id", "autopilot", "setpoint_lead"))
    system_id = _opt(f, "system_id", lambda x: x.integer(1, 255), index + 1)
    component_id = _opt(f, "component_id", lambda x: x.integer(1, 255), 1)
    autopilot = Autopilot.PX4
    if "autopilot" in f:
        text = f["autopilot"].text()
        choices = [a.value for a in Autopilot]
        if text.lower() not in choices:
            raise f["autopilot"].error(f"must be one of {', '.join(choices)}, got {text!r}")
        autopilot = Autopilot(text.lower())
    lead = _opt(f, "setpoint_lead", lambda x: x.number(non_negative=True), 0.0)
    if lead > MAX_SETPOINT_LEAD_S:
        raise f["setpoint_lead"].error(f"must be at most {_fmt(MAX_SETPOINT_LEAD_S)} s (a response lag, "
                                       f"not a schedule shift), got {_fmt(lead)}")
    return MavlinkConfig(system_id=system_id, component_id=component_id, autopilot=autopilot, setpoint_lead_s=lead)


def _vehicle(r: _Reader, index: int) -> Vehicle:
    f = r.mapping(_VEHICLE_REQUIRED, _VEHICLE_OPTIONAL)
    vmax = f["max_velocity"].limit3()
    amax = f["max_acceleration"].limit3()
    replan_v = _opt(f, "replan_max_velocity", _Reader.limit3, vmax)
    replan_a = _opt(f, "replan_max_acceleration", _Reader.limit3, amax)
    for key, relaxed, normal, normal_key in (
        ("replan_max_velocity", replan_v, vmax, "max_velocity"),
        ("replan_max_acceleration", replan_a, amax, "max_acceleration"),
    ):
        for j, axis in enumerate("xyz"):
            if relaxed[j] < normal[j]:
                raise r.error(f"the replanner's relaxed limit must be >= {normal_key} "
                              f"on every axis; on {axis} {_fmt(relaxed[j])} < {_fmt(normal[j])}", key)
    return Vehicle(
        name=f["name"].name(),
        home_enu_m=f["home"].vec3(),
        home_radius_m=_opt(f, "home_radius", lambda x: x.number(positive=True), 0.5),
        max_velocity_mps=vmax,
        max_acceleration_mps2=amax,
        replan_max_velocity_mps=replan_v,
        replan_max_acceleration_mps2=replan_a,
        mavlink=_mavlink(f.get("mavlink"), index),
    )


def _capable(r: _Reader | None, vehicle_names: tuple[str, ...]) -> tuple[str, ...]:
    """A ``vehicles:`` capability list (default: every vehicle)."""
    if r is None:
        return vehicle_names
    items = r.sequence()
    if not items:
        raise r.error("names no vehicle, so nobody may do this task; list at least one "
                      "vehicle or remove the key (default: every vehicle)")
    seen: list[str] = []
    for item in items:
        name = item.text()
        if name not in vehicle_names:
            raise item.error(f"unknown vehicle {name!r}{_suggest_vehicle(name, vehicle_names)}")
        if name in seen:
            raise item.error(f"vehicle {name!r} is listed twice")
        seen.append(name)
    return tuple(seen)


def _suggest_vehicle(name: str, known: Sequence[str]) -> str:
    close = difflib.get_close_matches(name, list(known), n=1, cutoff=0.6)
    if close:
        return f" (did you mean {close[0]!r}?)"
    return f"; vehicles: {', '.join(known)}"


def _target(r: _Reader, vehicle_names: tuple[str, ...]) -> Target:
    name, box, f = _named_box(r, ("yaw", "vehicles"))
    yaw = _opt(f, "yaw", _Reader.number, None)
    return Target(name=name, region=box, yaw_enu_rad=yaw,
                  vehicles=_capable(f.get("vehicles"), vehicle_names))


_BLADE_REQUIRED = ("name", "rotor_shaft", "leading_edge", "distance", "margin", "sides")


def _blade(r: _Reader, vehicle_names: tuple[str, ...]) -> Blade:
    f = r.mapping(_BLADE_REQUIRED, ("vehicles",))
    name = f["name"].name()
    shaft = f["rotor_shaft"].vec3()
    tip = f["leading_edge"].vec3()
    if math.dist(shaft, tip) < 1e-6:
        raise f["leading_edge"].error("must differ from rotor_shaft (a blade is the segment "
                                      "between them)")
    distance = f["distance"].number(positive=True)
    margin = f["margin"].number(positive=True)
    if margin >= distance:
        raise f["margin"].error(f"must be < distance ({_fmt(distance)} m), else the band "
                                f"(distance - margin, distance + margin) reaches the blade; got {_fmt(margin)}")
    sides = []
    for s in f["sides"].sequence(allow_empty=False):
        side_name, box, _ = _named_box(s)
        sides.append(BladeSide(side_name, box))
    return Blade(name=name, rotor_shaft=shaft, leading_edge=tip, distance_m=distance,
                 margin_m=margin, vehicles=_capable(f.get("vehicles"), vehicle_names),
                 sides=tuple(sides))


# --------------------------------------------------------------------------- cross checks


def _unique(names: Sequence[tuple[str, _Reader]], what: str) -> None:
    first: dict[str, str] = {}
    for name, r in names:
        if name in first:
            raise r.error(f"duplicate {what} name {name!r} (also at {first[name]})", "name")
        first[name] = r.path


def _fmt_vec(v: Vec3) -> str:
    return "[" + ", ".join(_fmt(x) for x in v) + "]"


def _check_region(r: _Reader, box: Box, ws: Box, obstacles: Sequence[Box], what: str) -> None:
    if not box_covers(ws.lo, ws.hi, box.lo, box.hi):
        raise r.error(f"{what} {box.name!r} {_fmt_vec(box.lo)}..{_fmt_vec(box.hi)} is not inside "
                      f"the workspace {_fmt_vec(ws.lo)}..{_fmt_vec(ws.hi)}")
    for obs in obstacles:
        if box_covers(obs.lo, obs.hi, box.lo, box.hi):
            raise r.error(f"{what} {box.name!r} lies entirely inside obstacle {obs.name!r}, "
                          "so no vehicle can enter it")


def _distance_range(box: Box, a: Vec3, b: Vec3, samples: int = 400) -> tuple[float, float]:
    """The smallest and largest distance [m] from points of ``box`` to the segment ab.

    The distance to a segment is convex in the point, so its maximum over the
    box is at a corner; the minimum is found along the segment (each sample's
    nearest box point), accurate to |ab| / (2 samples).
    """
    corners = [(x, y, z) for x in (box.lo[0], box.hi[0]) for y in (box.lo[1], box.hi[1])
               for z in (box.lo[2], box.hi[2])]
    d_max = float(segment_distance(corners, a, b).max())
    d_min = math.inf
    for k in range(samples + 1):
        t = k / samples
        q = tuple(a[j] + t * (b[j] - a[j]) for j in range(3))
        nearest = tuple(min(max(q[j], box.lo[j]), box.hi[j]) for j in range(3))
        d_min = min(d_min, math.dist(q, nearest))
    return d_min, d_max


# --------------------------------------------------------------------------- entry points


def parse_scenario(mapping: Mapping[str, Any], source: str) -> Scenario:
    """Validate ``mapping`` (a parsed scenario file) into a :class:`Scenario`.

    Args:
        mapping: the scenario as plain data (dicts, lists, numbers, text).
        source: where it came from (a file name), used in error messages.

    Raises:
        ScenarioError: naming the key path and what is wrong, for the first
            problem found.
    """
    root = _Reader(mapping, "", source)
    if not isinstance(mapping, Mapping):
        raise root.error(f"a scenario must be a mapping of keys {_key_list(_TOP_REQUIRED, _TOP_OPTIONAL)}, "
                         f"got {_describe(mapping)}")
    f = root.mapping(_TOP_REQUIRED, _TOP_OPTIONAL)

    name = f["name"].text()
    if not name.strip():
        raise f["name"].error("must not be empty")
    description = _opt(f, "description", _Reader.text, "")
    timing = _timing(f["timing"])
    workspace = _box(f["workspace"], "workspace")
    origin = _opt(f, "origin", _origin, None)
    # Vehicles first: capability lists refer to them.
    vreaders = f["vehicles"].sequence(allow_empty=False)
    vehicles = tuple(_vehicle(v, i) for i, v in enumerate(vreaders))
    _unique([(v.name, r) for v, r in zip(vehicles, vreaders, strict=True)], "vehicle")
    vehicle_names = tuple(v.name for v in vehicles)
    obstacles = _obstacles(f)
    targets = _targets(f, vehicle_names, workspace, obstacles)
    blades = _blades(f, vehicle_names, workspace, obstacles, source)
    safety = _safety(f["safety"])
    _check_vehicles(vehicles, vreaders, workspace, obstacles, safety, source)
    return Scenario(
        name=name,
        timing=timing,
        workspace=workspace,
        vehicles=vehicles,
        safety=safety,
        replan=_opt(f, "replan", _replan, ReplanConfig(threshold_m=1.0)),
        smoothing=_opt(f, "smoothing", lambda x: x.number(positive=True), 10.0),
        weights=_opt(f, "weights", _weights, Weights()),
        obstacles=obstacles,
        targets=targets,
        blades=blades,
        origin=origin,
        description=description,
        assignment=_opt(f, "assignment", _assignment, AssignmentConfig()),
    )


def _obstacles(f: Mapping[str, _Reader]) -> tuple[Box, ...]:
    oreaders = f["obstacles"].sequence() if "obstacles" in f else []
    obstacles = tuple(_named_box(o)[1] for o in oreaders)
    _unique([(b.name, r) for b, r in zip(obstacles, oreaders, strict=True)], "obstacle")
    return obstacles


def _targets(f: Mapping[str, _Reader], vehicle_names: tuple[str, ...], workspace: Box,
             obstacles: Sequence[Box]) -> tuple[Target, ...]:
    treaders = f["targets"].sequence() if "targets" in f else []
    targets = tuple(_target(t, vehicle_names) for t in treaders)
    _unique([(t.name, r) for t, r in zip(targets, treaders, strict=True)], "target")
    for t, r in zip(targets, treaders, strict=True):
        _check_region(r, t.region, workspace, obstacles, "target")
    return targets


def _blades(f: Mapping[str, _Reader], vehicle_names: tuple[str, ...], workspace: Box,
            obstacles: Sequence[Box], source: str) -> tuple[Blade, ...]:
    breaders = f["blades"].sequence() if "blades" in f else []
    blades = tuple(_blade(b, vehicle_names) for b in breaders)
    _unique([(b.name, r) for b, r in zip(blades, breaders, strict=True)], "blade")
    side_entries: list[tuple[str, _Reader]] = []
    for b, r in zip(blades, breaders, strict=True):
        sreaders = _Reader(r.value["sides"], r.child_path("sides"), source).sequence()
        for s, sr in zip(b.sides, sreaders, strict=True):
            side_entries.append((s.name, sr))
            _check_region(sr, s.region, workspace, obstacles, "blade side")
            d_min, d_max = _distance_range(s.region, b.rotor_shaft, b.leading_edge)
            lo_band, hi_band = b.distance_m - b.margin_m, b.distance_m + b.margin_m
            if d_min >= hi_band or d_max <= lo_band:
                raise sr.error(f"no point of blade side {s.name!r} is within {_fmt(lo_band)}.."
                               f"{_fmt(hi_band)} m of the blade (distance +- margin); its points are "
                               f"{d_min:.2f}..{d_max:.2f} m away")
        for key, point in (("rotor_shaft", b.rotor_shaft), ("leading_edge", b.leading_edge)):
            if not workspace.contains(point):
                raise r.error(f"{_fmt_vec(point)} is outside the workspace "
                              f"{_fmt_vec(workspace.lo)}..{_fmt_vec(workspace.hi)}", key)
    _unique(side_entries, "blade side")
    return blades


def _check_vehicles(vehicles: Sequence[Vehicle], vreaders: Sequence[_Reader], workspace: Box,
                    obstacles: Sequence[Box], safety: Safety, source: str) -> None:
    """Homes inside the workspace and outside every obstacle, unique system ids, homes apart."""
    system_ids: dict[int, str] = {}
    for v, r in zip(vehicles, vreaders, strict=True):
        if not box_contains(v.home_enu_m, workspace.lo, workspace.hi, strict=True):
            raise r.error(f"{_fmt_vec(v.home_enu_m)} is not inside the workspace "
                          f"{_fmt_vec(workspace.lo)}..{_fmt_vec(workspace.hi)}", "home")
        for obs in obstacles:
            if obs.contains(v.home_enu_m):
                raise r.error(f"{_fmt_vec(v.home_enu_m)} is inside obstacle {obs.name!r}", "home")
        sid = v.mavlink.system_id
        if sid in system_ids:
            raise ScenarioError(r.child_path("mavlink") + ".system_id",
                                f"system id {sid} is already used by vehicle {system_ids[sid]!r}; "
                                "every vehicle needs its own", source)
        system_ids[sid] = v.name
    # Every vehicle sits at home at t = 0, so the separation requirement (3d)
    # would be violated from the first sample.
    for i, (veh, vr) in enumerate(zip(vehicles, vreaders, strict=True)):
        for other in vehicles[:i]:
            d = math.dist(veh.home_enu_m, other.home_enu_m)
            if d < safety.min_separation_m:
                raise vr.error(f"{d:.3g} m from the home of {other.name!r}, closer than "
                               f"safety.min_separation ({_fmt(safety.min_separation_m)} m)", "home")


def _box_map(box: Box) -> dict[str, Any]:
    return {"name": box.name, "min": list(box.lo), "max": list(box.hi)}


def _limit(v: Vec3) -> float | list[float]:
    return v[0] if v[0] == v[1] == v[2] else list(v)


def scenario_to_mapping(scenario: Scenario) -> dict[str, Any]:
    """The scenario as plain data in the file format (every default written out).

    ``parse_scenario(scenario_to_mapping(s), ...) == s`` for every valid scenario.
    """
    s = scenario
    out: dict[str, Any] = {"name": s.name}
    if s.description:
        out["description"] = s.description
    if s.origin is not None:
        out["origin"] = {"lat": s.origin.lat_deg, "lon": s.origin.lon_deg, "alt": s.origin.alt_m}
    out["timing"] = {"dt": s.timing.dt_s, "horizon": s.timing.horizon_s,
                     "inspect_time": s.timing.inspect_time_s, "blade_time": s.timing.blade_time_s}
    out["workspace"] = {"min": list(s.workspace.lo), "max": list(s.workspace.hi)}
    out["obstacles"] = [_box_map(b) for b in s.obstacles]
    targets = []
    for t in s.targets:
        entry = _box_map(t.region) | {"name": t.name, "vehicles": list(t.vehicles)}
        if t.yaw_enu_rad is not None:
            entry["yaw"] = t.yaw_enu_rad
        targets.append(entry)
    out["targets"] = targets
    out["blades"] = [
        {"name": b.name, "rotor_shaft": list(b.rotor_shaft), "leading_edge": list(b.leading_edge),
         "distance": b.distance_m, "margin": b.margin_m, "vehicles": list(b.vehicles),
         "sides": [_box_map(side.region) | {"name": side.name} for side in b.sides]}
        for b in s.blades
    ]
    out["vehicles"] = [
        {"name": v.name, "home": list(v.home_enu_m), "home_radius": v.home_radius_m,
         "max_velocity": _limit(v.max_velocity_mps),
         "max_acceleration": _limit(v.max_acceleration_mps2),
         "replan_max_velocity": _limit(v.replan_max_velocity_mps),
         "replan_max_acceleration": _limit(v.replan_max_acceleration_mps2),
         "mavlink": {"system_id": v.mavlink.system_id, "component_id": v.mavlink.component_id,
                     "autopilot": v.mavlink.autopilot.value}
         | ({"setpoint_lead": v.mavlink.setpoint_lead_s} if v.mavlink.setpoint_lead_s else {})}
        for v in s.vehicles
    ]
    out["safety"] = {"min_separation": s.safety.min_separation_m,
                     "robustness_margin": s.safety.robustness_margin}
    out["smoothing"] = s.smoothing
    w = s.weights
    out["weights"] = {"workspace": w.workspace, "obstacles": w.obstacles, "separation": w.separation,
                      "targets": w.targets, "blades": w.blades, "home": w.home}
    out["replan"] = {"threshold": s.replan.threshold_m}
    assignment: dict[str, Any] = {"solver": s.assignment.solver.value}
    if s.assignment.time_limit_s is not None:
        assignment["time_limit"] = s.assignment.time_limit_s
    out["assignment"] = assignment
    return out
