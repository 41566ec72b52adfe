"""The seed: limits at every sample, task regions for the required time, home at the end, on dt."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gcs.scenario_file import load_scenario
from planning.errors import InfeasibleError
from planning.milp import assign_tasks
from planning.mission import requirement_robustness
from planning.plan import VehiclePlan
from planning.scenario import Scenario
from planning.seed import seed_plan
from planning.tasks import scenario_tasks
from planning.visits import FlightModel
from tests.milp_fixtures import blade_scenario, scenario, target, vehicle


def _two_drones() -> Scenario:
    uav1, uav2 = vehicle("uav1", (2, 2, 1), sysid=1), vehicle("uav2", (8, 2, 1), vmax=0.7, amax=0.7, sysid=2)
    return scenario(
        (uav1, uav2),
        (target("A", (3, 5, 2), ("uav1", "uav2"), yaw=1.0), target("B", (7, 5, 2), ("uav2",)),
         target("C", (5, 8, 2), ("uav1",))),
        horizon=25.0,
    )


BUNDLED = Path(__file__).resolve().parent.parent / "scenarios"


def _bundled(name: str) -> Scenario:
    return load_scenario(BUNDLED / f"{name}.yaml")


@pytest.mark.parametrize("make", [_two_drones, lambda: blade_scenario(40.0)])
def test_seed_obeys_the_mission(make) -> None:  # type: ignore[no-untyped-def]
    sc = make()
    _check_seed(sc, seed_plan(sc, assign_tasks(sc)))


def _check_seed(sc: Scenario, plans: dict[str, VehiclePlan]) -> None:
    n = sc.timing.n_steps
    dt = sc.timing.dt_s
    done: dict[str, float] = {}
    for veh in sc.vehicles:
        tr = plans[veh.name].trajectory
        # Sampled on dt from 0 to the horizon, N+1 samples.
        assert tr.t_s.shape == (n + 1,)
        assert np.allclose(tr.t_s, np.arange(n + 1) * dt)
        # Limits at every sample; the discrete double integrator holds exactly.
        assert np.all(np.abs(tr.velocity_enu_mps) <= np.asarray(veh.max_velocity_mps) + 1e-9)
        assert np.all(np.abs(tr.acceleration_enu_mps2) <= np.asarray(veh.max_acceleration_mps2) + 1e-9)
        p, v, a = tr.position_enu_m, tr.velocity_enu_mps, tr.acceleration_enu_mps2
        assert np.allclose(p[1:], p[:-1] + v[:-1] * dt + 0.5 * a[:-1] * dt * dt, atol=1e-9)
        # Starts and ends at home, at rest.
        assert np.allclose(p[0], veh.home_enu_m) and np.allclose(p[-1], veh.home_enu_m)
        assert np.allclose(v[-1], 0)
        assert np.all(np.isfinite(tr.yaw_enu_rad)) and np.all(np.abs(tr.yaw_enu_rad) <= np.pi + 1e-9)
        # Every window: inside the task's region for at least the task's duration.
        tasks = {t.name: t for t in scenario_tasks(sc)}
        for w in plans[veh.name].tasks:
            assert w.vehicle == veh.name
            task = tasks[w.task]
            assert w.end_s - w.start_s >= task.duration_s - 1e-9
            k0, k1 = round(w.start_s / dt), round(w.end_s / dt)
            for k in range(k0, k1 + 1):
                assert task.region.contains(p[k]), (w.task, k, p[k])
            done[w.task] = w.end_s
            if task.kind.value == "target":
                yaw = next(t.yaw_enu_rad for t in sc.targets if f"target:{t.name}" == w.task)
                if yaw is not None:
                    assert np.allclose(np.angle(np.exp(1j * (tr.yaw_enu_rad[k0:k1] - yaw))), 0.0, atol=1e-9)
    # Every task done once, within the horizon.
    assert sorted(done) == sorted(t.name for t in scenario_tasks(sc))
    assert max(done.values()) <= sc.timing.horizon_s


def test_blade_holds_keep_the_blade_distance() -> None:
    sc = blade_scenario(40.0)
    plans = seed_plan(sc, assign_tasks(sc))
    blade = sc.blades[0]
    a, b = np.asarray(blade.rotor_shaft), np.asarray(blade.leading_edge)
    for vp in plans.values():
        p = vp.trajectory.position_enu_m
        for w in vp.tasks:
            if not w.task.startswith("blade:"):
                continue
            k0, k1 = round(w.start_s / sc.timing.dt_s), round(w.end_s / sc.timing.dt_s)
            seg = p[k0:k1 + 1]
            s = np.clip(((seg - a) @ (b - a)) / np.dot(b - a, b - a), 0, 1)
            dist = np.linalg.norm(seg - (a + s[:, None] * (b - a)), axis=1)
            assert np.all(np.abs(dist - blade.distance_m) < blade.margin_m)


def test_slack_is_spent_and_the_route_ends_home() -> None:
    sc = _two_drones()
    a = assign_tasks(sc)
    plans = seed_plan(sc, a)
    for name, vp in plans.items():
        # Extra dwell margin when there is time: each window is longer than the bare minimum.
        for w in vp.tasks:
            assert w.end_s - w.start_s >= sc.timing.inspect_time_s + 0.2 - 1e-9
        assert vp.tasks[-1].end_s < sc.timing.horizon_s
        assert a.route_times_s[name] <= sc.timing.horizon_s


def test_too_long_route_names_the_vehicle() -> None:
    long_sc = scenario((vehicle("uav1", (1, 1, 1)),), (target("A", (9, 9, 3), ("uav1",)),), horizon=40.0)
    a = assign_tasks(long_sc)
    short = scenario((vehicle("uav1", (1, 1, 1)),), (target("A", (9, 9, 3), ("uav1",)),), horizon=10.0)
    with pytest.raises(InfeasibleError, match=r"uav1.*more than the horizon"):
        seed_plan(short, a)
    squeezed = seed_plan(short, a, compress=True)["uav1"]
    assert squeezed.trajectory.t_s.shape == (short.timing.n_steps + 1,)
    assert np.allclose(squeezed.trajectory.position_enu_m[-1], (1, 1, 1))


def test_wind_turbine_fits_the_horizon_strictly_with_margin() -> None:
    # Paper 5.1: 3 drones, 11 tasks in 13 s. Hovering at every box centre needs 14.6 / 13.1 / 14.1 s;
    # holding anywhere in the shrunk boxes, with the braking end of each leg counted, fits with > 1.5 s to spare.
    sc = _bundled("wind_turbine")
    model = FlightModel(sc)
    a = assign_tasks(sc, model=model)  # strict: the horizon is enforced
    assert sorted(t for seq in a.sequences.values() for t in seq) == sorted(t.name for t in scenario_tasks(sc))
    for veh in sc.vehicles:
        assert a.route_times_s[veh.name] <= sc.timing.horizon_s - 1.5, (veh.name, a.route_times_s)
        # The reported route time is the seed's minimum timeline.
        steps = model.route_steps(veh, a.visits[veh.name])
        assert a.route_times_s[veh.name] == pytest.approx(steps * sc.timing.dt_s)
    plans = seed_plan(sc, a, model=model)  # no compression needed
    _check_seed(sc, plans)


@pytest.mark.parametrize("name", ["wind_turbine", "two_drones", "single_drone"])
def test_seed_satisfies_every_requirement_of_the_bundled_scenarios(name: str) -> None:
    sc = _bundled(name)
    plans = seed_plan(sc, assign_tasks(sc))
    _check_seed(sc, plans)
    rho = requirement_robustness(sc, {v: p.trajectory for v, p in plans.items()})
    # Tasks are held inside their boxes shrunk by min(0.25, 0.4 half-size) = 0.2 m (and inside the
    # blade band by as much), so every task keeps that much; homes, workspace, obstacles, separation too.
    for req, value in rho.items():
        assert value > 0.0, (req, value)
        if req.startswith(("target:", "blade:")):
            assert value >= 0.2 - 1e-9, (req, value)


def test_the_milp_prints_nothing() -> None:
    # HiGHS's banner would go to C-level stdout, which capsys cannot see: use a child process.
    code = (
        "from gcs.scenario_file import load_scenario; from planning.milp import assign_tasks; "
        f"assign_tasks(load_scenario({str(BUNDLED / 'single_drone.yaml')!r}))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True,
                         cwd=str(BUNDLED.parent))
    assert out.stdout == ""
