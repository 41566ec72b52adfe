"""Small scenarios and plans for the mission tests (built directly, no files)."""

from __future__ import annotations

import math
import os

import numpy as np

from planning.plan import Plan, Robustness, VehiclePlan
from planning.scenario import (
    Autopilot,
    Box,
    MavlinkConfig,
    Origin,
    ReplanConfig,
    Safety,
    Scenario,
    Target,
    Timing,
    Vehicle,
)
from planning.tasks import TaskWindow
from planning.trajectory import Trajectory

ORIGIN = Origin(47.397742, 8.545594, 488.0)


def vehicle(name: str, home: tuple[float, float, float], sysid: int,
            autopilot: Autopilot = Autopilot.PX4) -> Vehicle:
    """A vehicle with 2 m/s, 2 m/s^2 limits per axis."""
    return Vehicle(name, home, 0.5, (2.0, 2.0, 1.0), (2.0, 2.0, 2.0), (3.0, 3.0, 1.5),
                   (3.0, 3.0, 3.0), MavlinkConfig(sysid, 1, autopilot))


def scenario(autopilots: tuple[Autopilot, ...] = (Autopilot.PX4, Autopilot.ARDUPILOT),
             horizon_s: float = 12.0) -> Scenario:
    """Two vehicles, one target T1 with a heading (north-facing) and one without."""
    vehicles = tuple(vehicle(f"uav{i + 1}", (float(2 * i), 0.0, 1.0), i + 1, ap)
                     for i, ap in enumerate(autopilots))
    return Scenario(
        name="mission_test",
        timing=Timing(dt_s=0.1, horizon_s=horizon_s, inspect_time_s=2.0, blade_time_s=2.0),
        workspace=Box("workspace", (-20.0, -20.0, 0.0), (20.0, 20.0, 10.0)),
        vehicles=vehicles,
        safety=Safety(1.0, 0.05),
        replan=ReplanConfig(0.5),
        targets=(
            Target("T1", Box("T1", (4.0, 4.0, 2.0), (5.0, 5.0, 3.0)), math.pi / 2, ("uav1", "uav2")),
            Target("T2", Box("T2", (-5.0, 4.0, 2.0), (-4.0, 5.0, 3.0)), None, ("uav1", "uav2")),
        ),
        origin=ORIGIN,
    )


def smooth_trajectory(waypoints: list[tuple[float, float, float]], seg_s: float, dwell_s: float,
                      dt_s: float = 0.1) -> tuple[Trajectory, list[tuple[int, float, float]]]:
    """Rest-to-rest quintic moves between ``waypoints`` with a dwell at each inner one.

    Returns the trajectory and (waypoint index, dwell start, dwell end) times.
    """
    ts: list[float] = []
    ps: list[np.ndarray] = []
    vs: list[np.ndarray] = []
    dwells: list[tuple[int, float, float]] = []
    t = 0.0
    for i in range(len(waypoints) - 1):
        a, b = np.array(waypoints[i]), np.array(waypoints[i + 1])
        n = int(round(seg_s / dt_s))
        for k in range(n):
            s = k / n
            blend = 10 * s**3 - 15 * s**4 + 6 * s**5
            dblend = (30 * s**2 - 60 * s**3 + 30 * s**4) / seg_s
            ts.append(t + k * dt_s)
            ps.append(a + blend * (b - a))
            vs.append(dblend * (b - a))
        t += seg_s
        if 0 < i + 1 < len(waypoints) - 1 and dwell_s > 0:
            m = int(round(dwell_s / dt_s))
            dwells.append((i + 1, t, t + dwell_s))
            for k in range(m):
                ts.append(t + k * dt_s)
                ps.append(b.copy())
                vs.append(np.zeros(3))
            t += dwell_s
    ts.append(t)
    ps.append(np.array(waypoints[-1]))
    vs.append(np.zeros(3))
    p = np.array(ps)
    v = np.array(vs)
    acc = np.vstack([np.diff(v, axis=0) / dt_s, np.zeros((1, 3))])
    heading = np.zeros(len(ts))
    for k in range(1, len(ts)):
        d = p[k] - p[k - 1]
        heading[k] = math.atan2(d[1], d[0]) if np.hypot(d[0], d[1]) > 1e-6 else heading[k - 1]
    return Trajectory(np.array(ts), p, v, acc, heading), dwells


def inspection_plan(sc: Scenario) -> Plan:
    """uav1 visits T1, uav2 visits T2; both return home."""
    vps: dict[str, VehiclePlan] = {}
    for veh, tgt in zip(sc.vehicles, ("T1", "T2"), strict=True):
        region = next(t.region for t in sc.targets if t.name == tgt)
        c = region.center
        h = veh.home_enu_m
        traj, dwells = smooth_trajectory([h, (c[0], c[1] - 0.0, c[2]), h], 4.0, 2.0)
        _, t0, t1 = dwells[0]
        vps[veh.name] = VehiclePlan(traj, (TaskWindow(f"target:{tgt}", veh.name, t0, t1),))
    return Plan(sc.name, 0.1, 10.0, vps, Robustness(0.1, float("nan"), {}))


def write_inputs(tmp_path: os.PathLike[str], sc: Scenario | None = None) -> tuple[str, str]:
    """The fixture scenario and plan as files; returns (scenario path, plan path)."""
    import json
    import pathlib

    import yaml

    from planning.plan import plan_to_document
    from planning.scenario_schema import scenario_to_mapping

    sc = sc or scenario()
    d = pathlib.Path(tmp_path)
    s_path, p_path = d / "scenario.yaml", d / "plan.json"
    s_path.write_text(yaml.safe_dump(scenario_to_mapping(sc), sort_keys=False))
    p_path.write_text(json.dumps(plan_to_document(inspection_plan(sc))))
    return str(s_path), str(p_path)
