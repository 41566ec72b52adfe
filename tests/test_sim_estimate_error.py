"""The estimate-error fault: a position estimate that wanders from the truth, as PX4 SIH's EKF2 does.

The error is a first-order Gauss-Markov process per NED axis (``SimFleet.estimate_error``).
The vehicle reports truth + error and flies on it (so the true vehicle sits at setpoint - error),
and reports the configured sigmas as its accuracy. The truth stays ``SimFleet.position_ned_m``.
Statistics and protocol checks run on a ManualClock; one flight per autopilot on the
in-process simulator checks the verdict's claim against the true tracks, as
``tests/test_sitl.py::_check_truth`` does on real SITL.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from gcs.cli import main
from gcs.executor import FlightEnd
from gcs.flight_log import read_flight_log
from gcs.postflight import spliced_reference
from mavlink_bridge.clock import ManualClock
from mavlink_bridge.sim.faults import EstimateError, FaultState
from mavlink_bridge.sim.fleet import SimFleet
from planning.scenario import Autopilot
from planning.verdict import FlownTrack, flight_verdict
from tests.cli_support import SINGLE, one_error
from tests.fly_support import Flown, Mission, fly_on_time, mission
from tests.sim_support import GcsSocket, fleet_specs, free_udp_base, pump
from tests.test_sim_protocol import OFFBOARD, POS_YAW_MASK, command

NAN = math.nan
HOVER_NED_M = (1.0, -2.0, -5.0)


# ---------------------------------------------------------------------------- helpers
@contextlib.contextmanager
def _fleet(kind: Autopilot, seed: int = 0) -> Iterator[tuple[SimFleet, GcsSocket]]:
    """One vehicle on a ManualClock, heard once: its estimate is not valid yet, so a fault set now acts before it is."""
    base = free_udp_base(1)
    gcs = GcsSocket(base)
    try:
        with SimFleet(fleet_specs(1, kind), ManualClock(), base_port=base, gcs_port=None, seed=seed) as fleet:
            assert pump(fleet, gcs, 1.1, lambda m: m.get_type() == "HEARTBEAT") is not None
            yield fleet, gcs
    finally:
        gcs.close()


@pytest.fixture
def px4() -> Iterator[tuple[SimFleet, GcsSocket]]:
    with _fleet(Autopilot.PX4) as fg:
        yield fg


def _setpoint(gcs: GcsSocket, ned: tuple[float, float, float]) -> None:
    gcs.send(mavlink.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, POS_YAW_MASK, *ned, 0, 0, 0, 0, 0, 0, 0.0, 0.0))


def _wait_estimate(fleet: SimFleet, gcs: GcsSocket) -> None:
    assert pump(fleet, gcs, 10.0, lambda m: m.get_type() == "GLOBAL_POSITION_INT") is not None


def _offboard_hover(fleet: SimFleet, gcs: GcsSocket, seconds: float) -> None:
    """Arm, OFFBOARD to HOVER_NED_M and stream it at 10 Hz for ``seconds``."""
    _wait_estimate(fleet, gcs)
    for _ in range(5):
        _setpoint(gcs, HOVER_NED_M)
        pump(fleet, gcs, 0.1)
    assert command(fleet, gcs, 400, 1) == mavlink.MAV_RESULT_ACCEPTED
    assert command(fleet, gcs, 176, *OFFBOARD) == mavlink.MAV_RESULT_ACCEPTED
    for _ in range(int(round(seconds * 10))):
        _setpoint(gcs, HOVER_NED_M)
        pump(fleet, gcs, 0.1)


def _reported_vs_truth(fleet: SimFleet, gcs: GcsSocket, seconds: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Step ``seconds``, streaming the hover setpoint; per LOCAL_POSITION_NED on the wire: (time [s],
    reported position, true position at the tick it arrived in) [m; NED]."""
    t, rep, true = [], [], []
    steps = int(round(seconds / fleet.physics_dt_s))
    for k in range(steps):
        if k % 10 == 0:
            _setpoint(gcs, HOVER_NED_M)
        fleet.step(fleet.physics_dt_s)
        truth = fleet.position_ned_m(0)
        for m in gcs.drain():
            if m.get_type() == "LOCAL_POSITION_NED":
                t.append(m.time_boot_ms / 1000.0)
                rep.append((m.x, m.y, m.z))
                true.append(truth)
    return np.asarray(t), np.asarray(rep), np.asarray(true)


def _autocorrelation(x: np.ndarray, lag: int) -> float:
    x = x - x.mean()
    return float(np.dot(x[:-lag], x[lag:]) / np.dot(x, x))


# ---------------------------------------------------------------------------- the process itself
@pytest.mark.parametrize("dt_s", [0.01, 0.1, 0.5])
def test_the_process_has_its_statistics_whatever_the_step(dt_s: float) -> None:
    # Exact discretisation: the stationary std and the lag-tau autocorrelation do not depend on the step
    # (an Euler step x += -x dt/tau + sigma sqrt(2 dt/tau) n has variance sigma^2 / (1 - dt / 2 tau): 33 %
    # too large at dt = 0.5, tau = 1).
    tau, sigma_h, sigma_v = 1.0, 0.3, 0.5
    f = FaultState(seed=7)
    f.set_estimate_error(EstimateError(sigma_h, sigma_v, tau))
    n = int(round(4000.0 / dt_s))
    xs = np.array([f.advance_estimate_error(k * dt_s, dt_s) for k in range(n)])
    for axis, sigma in enumerate((sigma_h, sigma_h, sigma_v)):
        assert 0.9 * sigma < xs[:, axis].std() < 1.1 * sigma, (axis, xs[:, axis].std())
        rho = _autocorrelation(xs[:, axis], int(round(tau / dt_s)))
        assert abs(rho - math.exp(-1.0)) < 0.08, (axis, rho)
    assert abs(float(np.corrcoef(xs[:, 0], xs[:, 1])[0, 1])) < 0.1  # independent axes


def test_off_or_before_its_start_the_error_is_zero_and_draws_nothing() -> None:
    f = FaultState(seed=3)
    assert f.advance_estimate_error(5.0, 0.01) == (0.0, 0.0, 0.0) and f.reported_accuracy_m(5.0) is None
    f.set_estimate_error(EstimateError(0.3, 0.3, 5.0, start_s=10.0))
    state = f.estimate_rng.getstate()
    assert f.advance_estimate_error(9.99, 0.01) == (0.0, 0.0, 0.0) and f.reported_accuracy_m(9.99) is None
    assert f.estimate_rng.getstate() == state
    assert any(f.advance_estimate_error(10.0, 0.01)) and f.reported_accuracy_m(10.0) == (0.3, 0.3)
    f.set_estimate_error(None)
    assert f.advance_estimate_error(11.0, 0.01) == (0.0, 0.0, 0.0)


# ---------------------------------------------------------------------------- on the wire
def test_hover_reports_truth_plus_an_error_with_the_configured_statistics(px4: tuple[SimFleet, GcsSocket]) -> None:
    # What the vehicle REPORTS minus the truth, over a long hover: per-axis std near sigma, the
    # lag-tau autocorrelation near e^-1. The controller flies the estimate, so the reported position
    # stays on the setpoint and the truth carries the error.
    fleet, gcs = px4
    tau, sigma_h, sigma_v = 1.0, 0.3, 0.5
    fleet.estimate_error(0, sigma_h, sigma_v, tau)
    _offboard_hover(fleet, gcs, 8.0)
    t, rep, true = _reported_vs_truth(fleet, gcs, 300.0)
    assert len(t) > 0.9 * 300 * 20  # LOCAL_POSITION_NED at 20 Hz
    err = rep - true
    for axis, sigma in enumerate((sigma_h, sigma_h, sigma_v)):
        assert 0.75 * sigma < err[:, axis].std() < 1.25 * sigma, (axis, err[:, axis].std())
        lag = int(round(tau / float(np.median(np.diff(t)))))
        rho = _autocorrelation(err[:, axis], lag)
        assert 0.2 < rho < 0.55, (axis, rho)


def test_offboard_hover_flies_the_estimate(px4: tuple[SimFleet, GcsSocket]) -> None:
    # A slow error (a bias: tau far above the position loop's 1 s): the REPORTED position sits on the
    # setpoint, the truth at setpoint - error, as on PX4 and ArduPilot.
    fleet, gcs = px4
    fleet.estimate_error(0, 0.6, 0.6, 1e5)
    _offboard_hover(fleet, gcs, 10.0)
    _t, rep, true = _reported_vs_truth(fleet, gcs, 5.0)
    error = fleet.estimate_error_ned_m(0)
    assert np.linalg.norm(error) > 0.3, error  # seed 0: large enough for the checks below to mean something
    assert np.max(np.linalg.norm(rep - np.asarray(HOVER_NED_M), axis=1)) < 0.03
    assert np.max(np.linalg.norm(true - (np.asarray(HOVER_NED_M) - error), axis=1)) < 0.03


@pytest.mark.parametrize("kind", [Autopilot.PX4, Autopilot.ARDUPILOT])
def test_take_off_and_hold_fly_the_estimate(kind: Autopilot) -> None:
    # The autopilot's own take-off and hold (navigator, not a GCS setpoint) act on the estimate too:
    # a slow, large error (quasi-constant over the test) puts the truth at target - error.
    with _fleet(kind, seed=4) as (fleet, gcs):
        fleet.estimate_error(0, 1.0, 1.0, 1000.0)
        _wait_estimate(fleet, gcs)
        if kind is Autopilot.ARDUPILOT:
            assert command(fleet, gcs, 176, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4) == mavlink.MAV_RESULT_ACCEPTED
        assert command(fleet, gcs, 400, 1) == mavlink.MAV_RESULT_ACCEPTED
        assert command(fleet, gcs, 22, 0, 0, 0, NAN, NAN, NAN, NAN if kind is Autopilot.PX4 else 3.0) \
            == mavlink.MAV_RESULT_ACCEPTED
        home = pump(fleet, gcs, 2.0, lambda m: m.get_type() == "LOCAL_POSITION_NED")
        assert home is not None
        pump(fleet, gcs, 12.0)
        gcs.received.clear()
        pump(fleet, gcs, 0.5)
        local = [m for m in gcs.received if m.get_type() == "LOCAL_POSITION_NED"][-1]
        reported = np.array([local.x, local.y, local.z])
        error = fleet.estimate_error_ned_m(0)
        assert np.linalg.norm(error) > 0.5, error  # seed 4: a large error, so the check below means something
        np.testing.assert_allclose(reported - fleet.position_ned_m(0), error, atol=0.02)
        # Horizontally it holds where the estimate said it took off; the truth is off by the error.
        np.testing.assert_allclose(reported[:2], [home.x, home.y], atol=0.1)


@pytest.mark.parametrize("kind", [Autopilot.PX4, Autopilot.ARDUPILOT])
def test_reported_accuracy_is_the_configured_sigmas(kind: Autopilot) -> None:
    # Decoded from the wire: GPS_RAW_INT h_acc / v_acc [mm] (both firmwares) and PX4's
    # ESTIMATOR_STATUS pos_horiz / pos_vert_accuracy [m]: the spec's 5 mm before the error starts,
    # the sigmas after. (ArduPilot's EKF_STATUS_REPORT variances are innovation test ratios, not metres.)
    with _fleet(kind) as (fleet, gcs):
        start = fleet.clock.now() + 6.0
        fleet.estimate_error(0, 0.29, 0.41, 5.0, start_in_s=6.0)
        _wait_estimate(fleet, gcs)
        gps = pump(fleet, gcs, 1.0, lambda m: m.get_type() == "GPS_RAW_INT" and m.fix_type >= 3)
        assert gps is not None and (gps.h_acc, gps.v_acc) == (5, 5)
        assert fleet.clock.now() < start
        pump(fleet, gcs, start + 0.05 - fleet.clock.now())
        gps = pump(fleet, gcs, 1.0, lambda m: m.get_type() == "GPS_RAW_INT")
        assert gps is not None and (gps.h_acc, gps.v_acc) == (290, 410)
        if kind is Autopilot.PX4:
            est = pump(fleet, gcs, 1.5, lambda m: m.get_type() == "ESTIMATOR_STATUS")
            assert est is not None
            assert (est.pos_horiz_accuracy, est.pos_vert_accuracy) == pytest.approx((0.29, 0.41), abs=1e-6)


def test_same_seed_same_error_sequence_other_seed_another() -> None:
    def sequence(seed: int) -> np.ndarray:
        fleet = SimFleet(fleet_specs(1), ManualClock(), base_port=free_udp_base(1), gcs_port=None, seed=seed)
        with fleet.start():
            fleet.estimate_error(0, 0.3, 0.3, 2.0)
            out = []
            for _ in range(200):
                fleet.step(fleet.physics_dt_s)
                out.append(fleet.estimate_error_ned_m(0))
        return np.asarray(out)

    a, b, c = sequence(5), sequence(5), sequence(6)
    np.testing.assert_array_equal(a, b)
    assert np.all(np.abs(a[0]) > 0)  # a stationary draw from the first step on
    assert np.max(np.abs(a - c)) > 0.1


def test_a_landed_vehicle_stays_on_the_ground_and_the_fault_off_is_the_truth(px4: tuple[SimFleet, GcsSocket]) -> None:
    # A height error does not lift a landed vehicle (the land detector knows the ground); horizontally
    # the report still wanders. With the fault cleared the report is the truth again.
    fleet, gcs = px4
    fleet.estimate_error(0, 0.5, 1.0, 1000.0)
    _wait_estimate(fleet, gcs)
    assert command(fleet, gcs, 400, 1) == mavlink.MAV_RESULT_ACCEPTED  # armed in hold, on the ground
    pump(fleet, gcs, 1.0)
    assert fleet.position_ned_m(0)[2] == 0.0
    local = pump(fleet, gcs, 0.2, lambda m: m.get_type() == "LOCAL_POSITION_NED")
    assert local is not None and local.z == 0.0
    err = fleet.estimate_error_ned_m(0)
    np.testing.assert_allclose([local.x, local.y], fleet.position_ned_m(0)[:2] + err[:2], atol=1e-3)
    fleet.clear_estimate_error(0)
    pump(fleet, gcs, 0.2)
    local = pump(fleet, gcs, 0.2, lambda m: m.get_type() == "LOCAL_POSITION_NED")
    assert local is not None
    np.testing.assert_allclose([local.x, local.y, local.z], fleet.position_ned_m(0), atol=1e-6)


# ---------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    ("args", "named"),
    [
        ((-0.1, 0.3, 5.0), "sigma_h_m"),
        ((NAN, 0.3, 5.0), "sigma_h_m"),
        ((0.3, math.inf, 5.0), "sigma_v_m"),
        ((0.3, -1.0, 5.0), "sigma_v_m"),
        ((0.3, 0.3, 0.0), "tau_s"),
        ((0.3, 0.3, -2.0), "tau_s"),
        ((0.3, 0.3, math.inf), "tau_s"),
        ((0.3, 0.3, NAN), "tau_s"),
    ],
)
def test_bad_estimate_error_is_a_one_line_value_error_naming_the_argument(
    args: tuple[float, float, float], named: str
) -> None:
    fleet = SimFleet(fleet_specs(1), ManualClock(), base_port=free_udp_base(1), gcs_port=None)
    with fleet.start():
        with pytest.raises(ValueError, match=named) as exc:
            fleet.estimate_error(0, *args)
        assert "\n" not in str(exc.value)
        with pytest.raises(ValueError, match="start"):
            fleet.estimate_error(0, 0.3, 0.3, 5.0, start_in_s=-1.0)
        assert fleet.node(0).faults.estimate_error is None  # nothing was set


@pytest.mark.parametrize(
    ("value", "named"),
    [
        ("-0.3,0.3,5", "SIGMA_H"),
        ("0.3,nan,5", "SIGMA_V"),
        ("0.3,11,5", "SIGMA_V"),
        ("0.3,0.3,0", "TAU"),
        ("0.3,0.3,inf", "TAU"),
        ("0.3,0.3", "SIGMA_H,SIGMA_V,TAU"),
        ("uav9:0.3,0.3,5", "uav9"),
        ("uav1:0.3,x,5", "SIGMA_V"),
    ],
)
def test_bad_estimate_error_option_is_refused_in_one_line(
    value: str, named: str, single_plan: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["fly", str(SINGLE), str(single_plan), "--sim", "--estimate-error", value]) == 2
    line = one_error(capsys)
    assert "--estimate-error" in line and named in line


def test_estimate_error_option_names_each_vehicle_once(single_plan: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["fly", str(SINGLE), str(single_plan), "--sim", "--estimate-error", "0.3,0.3,5",
                 "--estimate-error", "uav1:0.5,0.5,5"]) == 2
    assert "twice" in one_error(capsys)


def test_gcs_fly_option_flies_with_the_error_and_logs_it(single_plan: Path, tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    # End to end through the CLI: the flight log header lists the fault, and pre-flight read the sigmas
    # as the vehicle's accuracy (the verdict's resolution).
    code = main(["fly", str(SINGLE), str(single_plan), "--sim", "--speed", "4", "--no-record", "--record", str(tmp_path),
                 "--estimate-error", "uav1:0.3,0.2,5"])
    err = capsys.readouterr().err
    assert code in (0, 1) and "Traceback" not in err, err
    (log,) = tmp_path.glob("*.flight.jsonl")
    data = read_flight_log(log)
    assert {"kind": "estimate_error", "vehicle": "uav1", "t_s": 0.0, "vector": [0.3, 0.2, 5.0],
            "duration_s": 0.0} in data.header["faults"]
    assert data.accuracy_m["uav1"] == pytest.approx(math.hypot(0.3, 0.2), abs=1e-3)


# ---------------------------------------------------------------------------- flights
@pytest.fixture(scope="module")
def single(tmp_path_factory: pytest.TempPathFactory) -> Mission:
    return mission("single_drone", tmp_path_factory.mktemp("single-est"))


SAFETY_KINDS = ("separation", "workspace", "obstacle")
"""Requirements that must hold by the truth, not only by the estimate."""


def _truth_tracks(f: Flown) -> dict[str, FlownTrack]:
    """The simulator's true tracks on the mission clock (the flight's own samples are the estimate's)."""
    assert f.t0_clock is not None, "the mission never started"
    tracks = {}
    for name, rows in f.truth.items():
        t = rows[:, 0] - f.t0_clock
        keep = np.concatenate([[True], np.diff(t) > 0])
        t, p = t[keep], rows[keep, 1:4]
        tracks[name] = FlownTrack(name, t, p, np.gradient(p, t, axis=0), np.zeros(len(t)))
    return tracks


@pytest.mark.parametrize("kind", [Autopilot.PX4, Autopilot.ARDUPILOT])
def test_flights_on_a_wandering_estimate_hold_their_verdict_by_the_truth(
    tmp_path: Path, single: Mission, kind: Autopilot
) -> None:
    # SIH-like: 0.3 m 1 sigma on every axis, 5 s correlation. The flight's verdict is on the estimate;
    # by the truth each requirement must stay within 3 x the reported sigma (the verdict's
    # resolution) of what the verdict claims, and the safety ones must hold outright.
    sc = single.scenario
    horizon = sc.timing.horizon_s
    for seed in (1, 2, 3):
        f = fly_on_time(tmp_path / f"seed{seed}", single, autopilot=kind, seed=seed, estimate_error=(0.3, 0.3, 5.0))
        assert f.outcome.end is FlightEnd.COMPLETED, f"seed {seed}: {f.outcome.message}"
        assert f.armed_at_end == {"uav1": False}, f"seed {seed}: not disarmed at the end"
        sigma = max(f.data.accuracy_m.values())
        assert sigma == pytest.approx(math.hypot(0.3, 0.3), abs=1e-3), "pre-flight read the configured sigmas"
        truth = _truth_tracks(f)
        est = f.data.tracks["uav1"]
        inside = (est.t_s >= 0) & (est.t_s <= horizon)
        true_at = np.column_stack([np.interp(est.t_s[inside], truth["uav1"].t_s, truth["uav1"].position_enu_m[:, i])
                                   for i in range(3)])
        off = np.linalg.norm(est.position_enu_m[inside] - true_at, axis=1)
        assert np.median(off) > 0.05, f"seed {seed}: the estimate is the truth ({np.median(off):.3f} m)"
        by_truth = flight_verdict(sc, truth, spliced_reference(single.plan, f.data))
        claimed = f.post.verdict.requirements
        below = {k: (round(v, 3), round(claimed[k], 3)) for k, v in by_truth.requirements.items()
                 if v <= claimed[k] - 3.0 * sigma}
        assert not below, f"seed {seed}: by truth more than 3 x {sigma:.2f} m below the verdict: {below}"
        unsafe = {k: v for k, v in by_truth.requirements.items() if k.split(":")[0] in SAFETY_KINDS and v <= 0}
        assert not unsafe, f"seed {seed}: unsafe by truth: {unsafe}"
