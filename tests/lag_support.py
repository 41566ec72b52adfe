"""How late a vehicle follows its plan: tracking error and the time shift that explains it.

Real PX4 SIH follows a streamed plan late (its airframe's drag is not in PX4's
feed-forward); our simulator with the SIH airframe should too. Used by
``tests/test_sim_lag.py`` and ``benchmarks/bench_sim_lag.py``, measured the
way the SITL runs were: the flown positions (the estimate in the flight log)
against the plan, in mission time, over the mission.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import yaml
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavlink_bridge.clock import ManualClock
from mavlink_bridge.frames import enu_to_ned
from mavlink_bridge.sim.firmware import Role
from mavlink_bridge.sim.fleet import SimFleet
from mavlink_bridge.sim.spec import VehicleSpec
from mavlink_bridge.sim.vehicle import Setpoint
from planning.trajectory import Trajectory
from tests.fly_support import ROOT, Flown, Mission, mission_from
from tests.sim_support import free_udp_base

SITL_PAIR = ROOT / "sitl_configs" / "scenarios" / "sitl_pair.yaml"
PX4_SIH_PARAMS = ROOT / "sitl_configs" / "px4_sih.params"

SHIFTS_S = np.round(np.arange(-1.0, 2.0 + 1e-9, 0.02), 6)
"""Time shifts [s] of the reference searched for the best one (negative: the vehicle is early,
as with a setpoint lead longer than its lag)."""


@dataclasses.dataclass(frozen=True)
class Tracking:
    """How one flight followed its reference.

    Attributes:
        median_m, max_m: distance of the flown positions from the reference at the same mission time [m].
        best_shift_s: the delay ``s`` [s] (one of SHIFTS_S) for which the reference at ``t - s``
            fits the flown positions best (least RMS distance): how late the vehicle follows.
        median_at_best_m: the median distance with that delay [m].
    """

    median_m: float
    max_m: float
    best_shift_s: float
    median_at_best_m: float


def _reference_at(reference: Trajectory, t_s: np.ndarray) -> np.ndarray:
    """Reference positions [m; ENU] at mission times ``t_s`` (held before its start and after its end)."""
    t = np.clip(t_s, reference.t0_s, reference.t_end_s)
    p = reference.position_enu_m
    return np.stack([np.interp(t, reference.t_s, p[:, k]) for k in range(3)], axis=1)


def tracking(t_s: np.ndarray, pos_enu_m: np.ndarray, reference: Trajectory) -> Tracking:
    """The tracking of positions ``pos_enu_m`` [m; ENU] at mission times ``t_s`` [s] inside the reference."""
    inside = (t_s >= reference.t0_s) & (t_s <= reference.t_end_s)
    t, p = np.asarray(t_s)[inside], np.asarray(pos_enu_m)[inside]
    if t.size < 10:
        raise ValueError(f"only {t.size} flown samples inside the reference's {reference.t0_s}..{reference.t_end_s} s")
    err = np.linalg.norm(p - _reference_at(reference, t), axis=1)
    rms = [float(np.sqrt(np.mean(np.sum((p - _reference_at(reference, t - s)) ** 2, axis=1)))) for s in SHIFTS_S]
    best = float(SHIFTS_S[int(np.argmin(rms))])
    at_best = np.linalg.norm(p - _reference_at(reference, t - best), axis=1)
    return Tracking(float(np.median(err)), float(np.max(err)), best, float(np.median(at_best)))


def sih_params() -> dict[str, float]:
    """``sitl_configs/px4_sih.params`` as {name: value} (what the SITL rig loads into PX4 SIH)."""
    out: dict[str, float] = {}
    for line in PX4_SIH_PARAMS.read_text().splitlines():
        words = line.split("#", 1)[0].split()
        if words:
            name, value = words
            out[name] = float(value)
    return out


GAIN_PARAMS = ("MPC_XY_P", "MPC_Z_P", "MPC_XY_VEL_P_ACC", "MPC_XY_VEL_I_ACC", "MPC_Z_VEL_P_ACC", "MPC_Z_VEL_I_ACC",
               "MC_YAW_P")
"""The simulated PX4's controller-gain parameters."""


def px4_sih_gains() -> dict[str, float]:
    """The controller gains ``sitl_configs/px4_sih.params`` sets (MPC_XY_VEL_P_ACC 3, MPC_XY_VEL_I_ACC 2)."""
    return {n: v for n, v in sih_params().items() if n in GAIN_PARAMS}


def sitl_pair_one(tmp: Path) -> Mission:
    """``sitl_pair`` with uav1 alone (its two targets) on PX4, as the 1-vehicle SITL runs, planned."""
    doc = yaml.safe_load(SITL_PAIR.read_text())
    doc["vehicles"] = doc["vehicles"][:1]
    doc["targets"] = [t for t in doc["targets"] if t["vehicles"] == ["uav1"]]
    doc["vehicles"][0]["mavlink"] = {"system_id": 1, "autopilot": "px4"}
    path = tmp / "sitl_pair_1.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return mission_from(path, tmp)


def with_lead(m: Mission, lead_s: float) -> Mission:
    """``m`` with every vehicle's ``mavlink.setpoint_lead`` = ``lead_s`` [s] (the plan does not depend on it)."""
    vehicles = tuple(dataclasses.replace(v, mavlink=dataclasses.replace(v.mavlink, setpoint_lead_s=lead_s))
                     for v in m.scenario.vehicles)
    return dataclasses.replace(m, scenario=dataclasses.replace(m.scenario, vehicles=vehicles))


def flown_tracking(m: Mission, flown: Flown) -> dict[str, Tracking]:
    """Per vehicle: the tracking of the positions in the flight log (the estimate) against its plan."""
    out = {}
    for name, vp in m.plan.vehicles.items():
        tr = flown.data.tracks[name]
        out[name] = tracking(np.asarray(tr.t_s), np.asarray(tr.position_enu_m), vp.trajectory)
    return out


STREAM_RATE_HZ = 20.0
"""Setpoint rate of :func:`stream_plan` [Hz] (``gcs fly``'s default)."""


def stream_plan(
    spec: VehicleSpec, reference: Trajectory, *, params: Mapping[str, float] | None = None, lead_s: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Fly ``reference`` on one simulated PX4 vehicle on a manual clock: deterministic, no ground station.

    The vehicle (``spec``, its parameters set to ``params``) arms in OFFBOARD holding the
    reference's first point, settles 4 s, then gets the reference sampled ``lead_s`` [s]
    ahead at STREAM_RATE_HZ, position + velocity + acceleration as ``gcs fly`` streams it.
    Returns (mission times [s], true positions [m; scenario ENU]) every setpoint period.
    """
    floor_enu = np.asarray(spec.home_enu_m, dtype=float)

    def setpoint(t_s: float) -> Setpoint:
        s = reference.sample(t_s)
        p, v, a = (enu_to_ned(np.asarray(x)) for x in (np.asarray(s.position_enu_m) - floor_enu,
                                                       s.velocity_enu_mps, s.acceleration_enu_mps2))
        return Setpoint(tuple(p.tolist()), tuple(v.tolist()), tuple(a.tolist()))

    period = 1.0 / STREAM_RATE_HZ
    times, positions = [], []
    with SimFleet([spec], ManualClock(), base_port=free_udp_base(1), gcs_port=None).start() as fleet:
        for name, value in (params or {}).items():
            fleet.set_param(0, name, value)
        fleet.step(fleet.ekf_startup_s + 0.1)
        ap = fleet.node(0).autopilot
        now = fleet.clock.now
        ap.on_setpoint(setpoint(reference.t0_s), now())
        if ap.set_mode(ap.FACTS.role(Role.OFFBOARD), now()) != mavlink.MAV_RESULT_ACCEPTED \
                or ap.arm(True, False, now()) != mavlink.MAV_RESULT_ACCEPTED:
            raise RuntimeError(f"{spec.name}: the simulated vehicle refused OFFBOARD or arming")
        for _ in range(int(4.0 / period)):
            ap.on_setpoint(setpoint(reference.t0_s), now())
            fleet.step(period)
        t0 = now() - reference.t0_s
        for k in range(int(round((reference.t_end_s - reference.t0_s) / period)) + 1):
            t = reference.t0_s + k * period
            ap.on_setpoint(setpoint(t + lead_s), now())
            times.append(t)
            positions.append(fleet.position_enu_m(0))
            fleet.step(t0 + t + period - now())
    return np.asarray(times), np.asarray(positions, dtype=float)
