"""The simulated PX4 follows a moving setpoint late on SIH's airframe, as real PX4 SIH does (issue 9).

Real SIH's drag (SIH_KDV 1 N/(m/s) on SIH_MASS 1 kg) is not in PX4's feed-forward, so
its velocity integrator winds up against it and the vehicle follows late; raising the
velocity gains (sitl_configs/px4_sih.params) and leading the setpoints fixes most of it.
Our PX4 personality now takes its gains from its MPC_* parameters and, with the SIH
airframe, flies SIH's drag: these tests pin both.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from fleet_types import Autopilot
from gcs.cli import main
from gcs.commands import sim
from gcs.sim_vehicles import sim_vehicle_specs
from mavlink_bridge.clock import ManualClock
from mavlink_bridge.sim.firmware import Role
from mavlink_bridge.sim.fleet import SimError, SimFleet
from mavlink_bridge.sim.spec import VehicleSpec
from mavlink_bridge.sim.vehicle import AirframeModel, Gains, Setpoint
from tests.fly_support import Mission, fly
from tests.lag_support import (
    GAIN_PARAMS,
    SITL_PAIR,
    Tracking,
    flown_tracking,
    px4_sih_gains,
    sih_params,
    sitl_pair_one,
    stream_plan,
    tracking,
)
from tests.sim_support import GcsSocket, fleet_specs, free_udp_base, pump

SIM_SIH_LEAD_S = 0.2
"""The lead that suits the simulated SIH airframe with px4_sih.params' gains: it follows them about
0.16 s late (benchmarks/results/sim_lag.json); real SIH follows 0.8 s late and gets 0.8 s."""


# ----------------------------------------------------------------- parameters (no flight)
def _sih_spec(autopilot: Autopilot = Autopilot.PX4) -> VehicleSpec:
    return dataclasses.replace(fleet_specs(1, autopilot)[0], airframe=AirframeModel.SIH)


@contextlib.contextmanager
def _fleet(spec: VehicleSpec) -> Iterator[SimFleet]:
    with SimFleet([spec], ManualClock(), base_port=free_udp_base(1), gcs_port=None).start() as fleet:
        yield fleet


def test_px4_gains_are_parameters_with_px4_defaults() -> None:
    with _fleet(fleet_specs(1)[0]) as fleet:
        _check_px4_gains(fleet)


def _check_px4_gains(fleet: SimFleet) -> None:
    node = fleet.node(0)
    stock = Gains()
    assert [node.params.get(n) for n in GAIN_PARAMS] == [
        stock.pos_xy, stock.pos_z, stock.vel_p_xy, stock.vel_i_xy, stock.vel_p_z, stock.vel_i_z, stock.yaw_p]
    assert (0.95, 1.0, 1.8, 0.4, 4.0, 2.0, 2.8) == (stock.pos_xy, stock.pos_z, stock.vel_p_xy, stock.vel_i_xy,
                                                    stock.vel_p_z, stock.vel_i_z, stock.yaw_p)
    assert "SIH_KDV" not in node.params.names()  # only the SIH airframe has SIH's parameters
    assert node.autopilot.airframe().drag_per_s == pytest.approx(0.15)  # the default airframe is unchanged
    fleet.set_param(0, "MPC_XY_VEL_I_ACC", 2.0)
    assert node.autopilot.gains().vel_i_xy == 2.0
    with pytest.raises(ValueError, match="MPC_XY_VEL_P_ACC"):
        fleet.set_param(0, "MPC_XY_VEL_P_ACC", 0.5)  # PX4's range is 1.2-5


def test_sih_airframe_drag_is_kdv_over_mass() -> None:
    with _fleet(_sih_spec()) as fleet:
        _check_sih_drag(fleet)


def _check_sih_drag(fleet: SimFleet) -> None:
    ap = fleet.node(0).autopilot
    assert (fleet.node(0).params.get("SIH_KDV"), fleet.node(0).params.get("SIH_MASS")) == (1.0, 1.0)
    assert ap.airframe().drag_per_s == pytest.approx(1.0)
    fleet.set_param(0, "SIH_MASS", 2.0)
    fleet.set_param(0, "SIH_KDV", 0.5)
    assert ap.airframe().drag_per_s == pytest.approx(0.25)
    with pytest.raises(ValueError, match="SIH_MASS"):
        fleet.set_param(0, "SIH_MASS", 0.0)


def test_sih_airframe_is_px4_only() -> None:
    with pytest.raises(ValueError, match="SIH airframe is PX4's"):
        _sih_spec(Autopilot.ARDUPILOT)


def test_px4_sih_params_file_names_the_sims_gains() -> None:
    """The SITL rig's parameter file means the same here: every gain it sets is a sim parameter."""
    params = sih_params()
    gains = {n for n in params if n.startswith(("MPC_XY_VEL", "MPC_Z_VEL", "MPC_XY_P", "MPC_Z_P"))}
    assert gains == {"MPC_XY_VEL_P_ACC", "MPC_XY_VEL_I_ACC"}
    with _fleet(_sih_spec()) as fleet:
        assert gains <= set(fleet.node(0).params.names())
        for name in gains:
            fleet.set_param(0, name, params[name])
        assert fleet.node(0).autopilot.gains() == dataclasses.replace(Gains(), vel_p_xy=3.0, vel_i_xy=2.0)


# ----------------------------------------------------------------- PARAM_SET changes the tracking
def _ramp_lag_m(i_gain: float | None) -> float:
    """Along-track lag [m] of a PX4 SIH vehicle after 8 s of a 1.5 m/s ramp, with MPC_XY_VEL_I_ACC set by PARAM_SET."""
    base = free_udp_base(1)
    fleet = SimFleet([_sih_spec()], ManualClock(), base_port=base, gcs_port=None)
    gcs = GcsSocket(base)
    try:
        with fleet.start():
            pump(fleet, gcs, fleet.ekf_startup_s + 0.2)
            if i_gain is not None:
                gcs.send(mavlink.MAVLink_param_set_message(1, 1, b"MPC_XY_VEL_I_ACC", i_gain,
                                                           mavlink.MAV_PARAM_TYPE_REAL32))
                echo = pump(fleet, gcs, 1.0, until=lambda m: m.get_type() == "PARAM_VALUE")
                assert echo is not None and echo.param_value == pytest.approx(i_gain)
            node = fleet.node(0)
            ap = node.autopilot
            now = fleet.clock.now
            hover = Setpoint(pos_ned_m=(0.0, 0.0, -3.0))
            ap.on_setpoint(hover, now())
            assert ap.set_mode(ap.FACTS.role(Role.OFFBOARD), now()) == mavlink.MAV_RESULT_ACCEPTED
            assert ap.arm(True, False, now()) == mavlink.MAV_RESULT_ACCEPTED
            for _ in range(100):  # climb and settle, streaming at 20 Hz
                ap.on_setpoint(hover, now())
                fleet.step(0.05)
            t0 = now()
            for _ in range(160):  # 8 s at 1.5 m/s north
                t = now() - t0
                ap.on_setpoint(Setpoint((1.5 * t, 0.0, -3.0), (1.5, 0.0, 0.0), (0.0, 0.0, 0.0)), now())
                fleet.step(0.05)
            return 1.5 * (now() - t0) - float(fleet.position_ned_m(0)[0])
    finally:
        gcs.close()


def test_param_set_of_the_velocity_integrator_changes_the_tracking() -> None:
    """Against SIH's drag the integrator carries the thrust: with MPC_XY_VEL_I_ACC 0 the vehicle
    settles about drag*v / (P_vel * P_pos) = 0.88 m behind; with 2 (px4_sih.params) it catches up."""
    stock, without_i, high_i = _ramp_lag_m(None), _ramp_lag_m(0.0), _ramp_lag_m(2.0)
    assert without_i == pytest.approx(1.5 / (1.8 * 0.95), abs=0.1)
    assert high_i < 0.1 < stock < without_i - 0.3  # measured: 0.03, 0.19, 0.91 m


# ----------------------------------------------------------------- sitl_pair's plan streamed (manual clock)
@pytest.fixture(scope="module")
def pair(tmp_path_factory: pytest.TempPathFactory) -> Mission:
    return sitl_pair_one(tmp_path_factory.mktemp("sitl_pair"))


def _streamed(m: Mission, airframe: AirframeModel, params: dict[str, float], lead_s: float) -> tuple[Tracking, float]:
    """uav1's plan streamed to a simulated PX4 on ``airframe``: its tracking, and the correlation of
    its error with the plan's speed."""
    ref = m.plan.vehicles["uav1"].trajectory
    t, p = stream_plan(sim_vehicle_specs(m.scenario, airframe=airframe)[0], ref, params=params, lead_s=lead_s)
    err = np.linalg.norm(p - np.array([ref.sample(float(x)).position_enu_m for x in t]), axis=1)
    speed = np.array([np.linalg.norm(ref.sample(float(x)).velocity_enu_mps) for x in t])
    return tracking(t, p, ref), float(np.corrcoef(speed, err)[0, 1])


def test_sih_airframe_with_stock_gains_follows_late(pair: Mission) -> None:
    ours, _ = _streamed(pair, AirframeModel.DEFAULT, {}, 0.0)
    sih, speed_corr = _streamed(pair, AirframeModel.SIH, {}, 0.0)
    assert ours.best_shift_s <= 0.2 and ours.median_m < 0.1, ours  # measured 0.16 s, 0.04 m
    assert sih.best_shift_s >= 0.35, sih  # measured 0.46 s (real SIH: more than 1 s)
    assert sih.median_m > 3 * ours.median_m, (ours, sih)
    assert speed_corr > 0.5, "the error grows with the speed: the drag PX4's feed-forward misses"


def test_px4_sih_gains_and_a_lead_track_markedly_better(pair: Mission) -> None:
    stock, _ = _streamed(pair, AirframeModel.SIH, {}, 0.0)
    gains, _ = _streamed(pair, AirframeModel.SIH, px4_sih_gains(), 0.0)
    led, _ = _streamed(pair, AirframeModel.SIH, px4_sih_gains(), SIM_SIH_LEAD_S)
    assert gains.best_shift_s < stock.best_shift_s - 0.2, (stock, gains)  # measured 0.46 -> 0.18 s
    assert gains.median_m < 0.5 * stock.median_m, (stock, gains)
    assert led.median_m < 0.5 * stock.median_m and led.max_m < 0.5 * stock.max_m, (stock, led)
    assert abs(led.best_shift_s) <= 0.1, led


# ----------------------------------------------------------------- through the ground station (fast clock)
def test_gcs_flight_on_the_sih_airframe_follows_late(tmp_path: Path, pair: Mission) -> None:
    """``gcs fly --sim``'s path (fly_support) with the SIH airframe: the flight log shows the lag.

    Measured 0.28-0.29 m median, 0.44-1.0 s late; our default airframe 0.06 m, 0.10 s (0.13 m, 0.18 s
    at load 7 on 2 cores). Only "at least this late": load makes a fast-clock flight later, never earlier.
    """
    flown = fly(tmp_path, pair, replan=False, airframe=AirframeModel.SIH)
    tr = flown_tracking(pair, flown)["uav1"]
    assert tr.best_shift_s >= 0.35 and tr.median_m > 0.2, tr



def test_set_param_before_the_fleet_started_is_refused() -> None:
    """It used to set nothing (no vehicles yet), so a flight meant to use px4_sih.params flew stock gains."""
    fleet = SimFleet([_sih_spec()], ManualClock(), base_port=free_udp_base(1), gcs_port=None)
    with pytest.raises(SimError, match="start the fleet first"):
        fleet.set_param(None, "MPC_XY_VEL_I_ACC", 2.0)


# ----------------------------------------------------------------- the command line
def _sim_args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    sim.add_arguments(parser)
    return parser.parse_args([str(SITL_PAIR), *argv])


def test_gcs_sim_airframe_sih_serves_sihs_parameters() -> None:
    base, local = free_udp_base(2), free_udp_base(2)
    gcs = GcsSocket(base)
    stop = threading.Event()
    args = _sim_args("--airframe", "sih", "--base-port", str(base), "--gcs-port", "0",
                     "--local-base-port", str(local))
    runner = threading.Thread(target=lambda: sim.run(args, stop))
    runner.start()
    try:
        deadline = time.monotonic() + 10.0
        value = None
        while value is None and time.monotonic() < deadline:
            if gcs.vehicle_addr is not None:
                gcs.send(mavlink.MAVLink_param_request_read_message(1, 1, b"SIH_KDV", -1))
            value = next((m.param_value for m in gcs.drain() if m.get_type() == "PARAM_VALUE"), None)
            time.sleep(0.05)
        assert value == 1.0
    finally:
        stop.set()
        runner.join(5.0)
        gcs.close()


def test_sih_airframe_for_ardupilot_is_one_line_exit_2(pair: Mission, capsys: pytest.CaptureFixture[str]) -> None:
    assert sim.run(_sim_args("--airframe", "sih", "--autopilot", "ardupilot")) == 2
    assert main(["fly", str(pair.scenario_path), str(pair.plan_path), "--sim", "--no-record", "--airframe", "sih",
                 "--autopilot", "ardupilot"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2, err
    assert all("--airframe sih" in line and "PX4" in line for line in err), err
