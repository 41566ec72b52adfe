"""Plan -> mission conversion: path bound, dwell points, headings, firmware conventions."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mav

from gcs.missions import fleet_missions, mission_for_vehicle
from mavlink_bridge.frames import yaw_enu_to_ned_deg
from mavlink_bridge.mission_items import EncodingOptions, MissionEnd
from planning.mission_path import PathOptions, polyline_distance, rdp_indices
from planning.plan import VehiclePlan
from planning.scenario import Autopilot
from planning.tasks import TaskWindow
from planning.trajectory import Trajectory
from tests.mission_fixtures import inspection_plan, scenario, smooth_trajectory


def _random_smooth(seed: int) -> Trajectory:
    """A smooth random 3D curve (sum of sines) sampled at 10 Hz for 8 s."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, 8.0 + 1e-9, 0.1)
    p = np.zeros((t.size, 3))
    v = np.zeros((t.size, 3))
    for axis in range(3):
        for _ in range(3):
            amp, freq, phase = rng.uniform(0.2, 2.0), rng.uniform(0.05, 0.4), rng.uniform(0, 6.3)
            w = 2 * math.pi * freq
            p[:, axis] += amp * np.sin(w * t + phase)
            v[:, axis] += amp * w * np.cos(w * t + phase)
    p[:, 2] += 3.0
    yaw = np.arctan2(v[:, 1], v[:, 0])
    return Trajectory(t, p, v, np.zeros_like(p), yaw)


def _dense(traj: Trajectory, per_step: int = 10) -> np.ndarray:
    ts = np.linspace(traj.t0_s, traj.t_end_s, (traj.t_s.size - 1) * per_step + 1)
    return np.array([traj.sample(float(x)).position_enu_m for x in ts])


def test_yaw_conversion_known_answers() -> None:
    assert yaw_enu_to_ned_deg(0.0) == pytest.approx(90.0)  # east
    assert yaw_enu_to_ned_deg(math.pi / 2) == pytest.approx(0.0)  # north
    assert yaw_enu_to_ned_deg(math.pi) == pytest.approx(270.0)  # west
    assert yaw_enu_to_ned_deg(-math.pi / 2) == pytest.approx(180.0)  # south
    assert 0.0 <= yaw_enu_to_ned_deg(math.pi / 2 + 1e-12) < 360.0


def test_rdp_keeps_ends_and_respects_tolerance() -> None:
    x = np.linspace(0, 10, 200)
    pts = np.stack([x, np.sin(x), 0.1 * x], axis=1)
    keep = rdp_indices(pts, 0.05)
    assert keep[0] == 0 and keep[-1] == 199
    assert 5 < keep.size < 60
    assert np.max(polyline_distance(pts, pts[keep])) <= 0.05 + 1e-12


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000), tol=st.sampled_from([0.05, 0.3, 1.0]))
def test_bound_respected_on_random_smooth_trajectories(seed: int, tol: float) -> None:
    sc = scenario()
    traj = _random_smooth(seed)
    m = mission_for_vehicle(sc, "uav1", VehiclePlan(traj), path=PathOptions(tolerance_m=tol))
    assert m.fidelity.path_bound_m <= tol
    # Independent check on a finer grid than the converter used.
    wps = np.array([w.pos_enu_m for w in m.waypoints])
    assert np.max(polyline_distance(_dense(traj), wps)) <= tol + 0.01
    # The reduction does reduce, and the waypoint arrival times follow the plan.
    assert m.fidelity.n_waypoints < traj.t_s.size
    # Legs run at the plan's chord speed unless that exceeds the vehicle's limit.
    vmax = math.hypot(2.0, 2.0)
    if np.max(np.linalg.norm(traj.velocity_enu_mps, axis=1)) <= vmax:
        assert m.fidelity.mission_duration_s == pytest.approx(m.fidelity.plan_duration_s, abs=1e-6)
    else:
        assert m.fidelity.mission_duration_s >= m.fidelity.plan_duration_s - 1e-6
    assert all(0 <= w.speed_to_next_mps <= vmax + 1e-9 for w in m.waypoints)


def test_looser_tolerance_means_fewer_waypoints() -> None:
    sc = scenario()
    traj = _random_smooth(7)
    counts = [mission_for_vehicle(sc, "uav1", VehiclePlan(traj),
                                  path=PathOptions(tolerance_m=tol)).fidelity.n_waypoints
              for tol in (0.02, 0.1, 0.5)]
    assert counts[0] > counts[1] > counts[2]


def test_dwell_at_target_becomes_one_waypoint_with_hold_and_heading() -> None:
    sc = scenario()
    plan = inspection_plan(sc)
    m = fleet_missions(sc, plan)["uav1"]
    dwell = [w for w in m.waypoints if w.task == "target:T1"]
    assert len(dwell) == 1
    win = plan.vehicles["uav1"].tasks[0]
    assert dwell[0].hold_s >= win.end_s - win.start_s - 1e-9
    assert sc.targets[0].region.contains(dwell[0].pos_enu_m)
    item = next(i for i in m.items if i.note == "dwell target:T1")
    assert item.command == mav.MAV_CMD_NAV_WAYPOINT and item.frame == mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    assert item.param1 == pytest.approx(dwell[0].hold_s, abs=1e-3)
    assert item.param4 == pytest.approx(0.0)  # T1 faces north: NED heading 0
    assert item.alt_m == pytest.approx(2.5, abs=0.3)
    assert item.lat_deg > sc.origin.lat_deg  # north of the origin  # type: ignore[union-attr]


def test_moving_task_window_keeps_its_ends() -> None:
    sc = scenario()
    traj, _ = smooth_trajectory([(0, 0, 1), (3, 0, 1), (6, 0, 1), (9, 0, 1)], 2.0, 0.0)
    # A window over a stretch that moves 3 m in a straight line: RDP alone would drop both ends.
    window = TaskWindow("target:T1", "uav1", 2.0, 4.0)
    m = mission_for_vehicle(sc, "uav1", VehiclePlan(traj, (window,)))
    times = [w.arrive_s for w in m.waypoints if w.task == "target:T1"]
    assert times == [pytest.approx(2.0), pytest.approx(4.0)]


def test_speed_per_leg_matches_plan_timing() -> None:
    sc = scenario()
    plan = inspection_plan(sc)
    m = fleet_missions(sc, plan)["uav1"]
    wp = m.waypoints
    for a, b in zip(wp[:-1], wp[1:], strict=True):
        length = float(np.linalg.norm(np.subtract(b.pos_enu_m, a.pos_enu_m)))
        assert a.depart_s + (a.hold_s - (a.depart_s - a.arrive_s)) + length / a.speed_to_next_mps \
            == pytest.approx(b.arrive_s, abs=1e-6)
    speeds = [i.param2 for i in m.items if i.command == mav.MAV_CMD_DO_CHANGE_SPEED]
    assert speeds and all(0 < s <= math.hypot(2.0, 2.0) for s in speeds)
    assert m.fidelity.max_time_deviation_s > 0  # quintic legs are not constant speed
    assert m.fidelity.stop_and_go_duration_s > m.fidelity.mission_duration_s


def test_firmware_differences() -> None:
    sc = scenario(autopilots=(Autopilot.PX4, Autopilot.PX4))
    plan = inspection_plan(sc)
    px4 = mission_for_vehicle(sc, "uav1", plan.vehicles["uav1"], autopilot=Autopilot.PX4)
    ap = mission_for_vehicle(sc, "uav1", plan.vehicles["uav1"], autopilot=Autopilot.ARDUPILOT)
    # ArduPilot: seq 0 is home (absolute altitude), PX4 starts with the takeoff.
    assert px4.items[0].command == mav.MAV_CMD_NAV_TAKEOFF
    assert ap.items[0].command == mav.MAV_CMD_NAV_WAYPOINT and ap.items[0].frame == mav.MAV_FRAME_GLOBAL
    assert ap.items[0].alt_m == pytest.approx(sc.origin.alt_m)  # type: ignore[union-attr]
    assert ap.items[1].command == mav.MAV_CMD_NAV_TAKEOFF
    # Takeoff: PX4 uses lat/lon and yaw, ArduPilot climbs in place.
    assert px4.items[0].lat_deg != 0 and ap.items[1].lat_deg == 0 and ap.items[1].param4 == 0
    # Headings: PX4 in waypoint param4, ArduPilot as CONDITION_YAW items.
    assert not any(i.command == mav.MAV_CMD_CONDITION_YAW for i in px4.items)
    yaws = [i for i in ap.items if i.command == mav.MAV_CMD_CONDITION_YAW]
    assert yaws and all(i.param4 == 0 and i.param3 in (1.0, -1.0) for i in yaws)
    assert all(i.param4 == 0 for i in ap.items if i.command == mav.MAV_CMD_NAV_WAYPOINT)
    assert 0.0 in [i.param1 for i in yaws]  # the target heading (north)
    # Same path either way.
    assert px4.waypoints == ap.waypoints
    for m in (px4, ap):
        assert m.items[-1].command == mav.MAV_CMD_NAV_LAND
        assert not any(math.isnan(p) for i in m.items for p in i.params)


def test_rtl_end_and_missing_origin() -> None:
    sc = scenario()
    plan = inspection_plan(sc)
    m = mission_for_vehicle(sc, "uav1", plan.vehicles["uav1"],
                            encoding=EncodingOptions(end=MissionEnd.RTL))
    assert m.items[-1].command == mav.MAV_CMD_NAV_RETURN_TO_LAUNCH
    from dataclasses import replace

    from planning.errors import ScenarioError
    with pytest.raises(ScenarioError, match="origin"):
        mission_for_vehicle(replace(sc, origin=None), "uav1", plan.vehicles["uav1"])


def test_planning_stays_pure() -> None:
    import ast
    import pathlib

    src = pathlib.Path(__file__).parents[1] / "planning" / "mission_path.py"
    names = {n.names[0].name.split(".")[0] for n in ast.walk(ast.parse(src.read_text()))
             if isinstance(n, ast.Import)}
    names |= {n.module.split(".")[0] for n in ast.walk(ast.parse(src.read_text()))
              if isinstance(n, ast.ImportFrom) and n.module}
    assert not names & {"mavlink_bridge", "gcs", "pymavlink", "socket", "time"}
