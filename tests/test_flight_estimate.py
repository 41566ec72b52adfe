"""Flights that fit real estimators: take-off before streaming, estimate validity and
accuracy, refusals in the autopilot's words, and a verdict that knows its resolution."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as apm
from pymavlink.dialects.v20 import common as mav

from gcs.executor import DEFAULT_ACCURACY_M, estimate_accuracy, estimate_problem
from mavlink_bridge.clock import MonotonicClock
from mavlink_bridge.link import CommandError, VehicleLink
from mavlink_bridge.telemetry import TelemetryStore
from planning.scenario import Autopilot
from planning.verdict import FlownTrack, flight_verdict
from tests.fly_support import fly_on_time, mission
from tests.mavlink_fake import FakeVehicle


def _store(*msgs: Any) -> TelemetryStore:
    st = TelemetryStore()
    for m in msgs:
        st.update(m, 0.0)
    return st


def _local() -> Any:
    return mav.MAVLink_local_position_ned_message(0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def _gps(fix: int, h_mm: int, v_mm: int, vel_mm: int = 0) -> Any:
    return mav.MAVLink_gps_raw_int_message(0, fix, 0, 0, 0, 65535, 65535, 0, 0, 10, 0, h_mm, v_mm, vel_mm, 0, 0)


def test_estimate_validity_follows_the_estimator_flags() -> None:
    # ArduCopter 20-40 s after boot: origin set, LOCAL_POSITION_NED flowing, EKF not yet on GPS.
    not_yet = apm.MAVLink_ekf_status_report_message(1 | 2 | 4 | 8, 0.1, 0.1, 0.1, 0.1, 0.0)
    problem = estimate_problem(_store(_local(), not_yet).snapshot(0.0), need_global=False)
    assert "absolute horizontal position" in problem and "EKF_STATUS_REPORT" in problem
    valid = apm.MAVLink_ekf_status_report_message(831, 0.1, 0.1, 0.1, 0.1, 0.0)  # seen on real SITL
    assert estimate_problem(_store(_local(), valid).snapshot(0.0), need_global=False) == ""
    # PX4 reports every bit 0-9 (1023) with a valid estimate; a GPS glitch is not valid.
    px4 = mav.MAVLink_estimator_status_message(0, 1023, 0, 0, 0, 0, 0, 0, 0.29, 0.28)
    assert estimate_problem(_store(_local(), px4).snapshot(0.0), need_global=False) == ""
    glitch = mav.MAVLink_estimator_status_message(0, 1023 | 32768, 0, 0, 0, 0, 0, 0, 0.29, 0.28)
    assert "GPS glitch" in estimate_problem(_store(_local(), glitch).snapshot(0.0), need_global=False)
    assert "fix type 1" in estimate_problem(_store(_local(), _gps(1, 0, 0)).snapshot(0.0), need_global=False)
    assert estimate_problem(_store(_local()).snapshot(0.0), need_global=True) == "no GLOBAL_POSITION_INT"
    assert estimate_problem(_store().snapshot(0.0), need_global=False) == "no LOCAL_POSITION_NED"


def test_accuracy_prefers_the_estimator_then_gps_then_the_default() -> None:
    est = mav.MAVLink_estimator_status_message(0, 1023, 0, 0, 0, 0, 0, 0, 0.29, 0.28)
    a = estimate_accuracy(_store(est, _gps(3, 900, 1780, 400)).snapshot(0.0))
    assert (a.horiz_m, a.vert_m, a.source) == (pytest.approx(0.29), pytest.approx(0.28), "ESTIMATOR_STATUS")
    assert a.speed_mps == pytest.approx(0.4)
    g = estimate_accuracy(_store(_gps(6, 300, 300)).snapshot(0.0))
    assert (g.horiz_m, g.vert_m, g.source) == (0.3, 0.3, "GPS_RAW_INT")
    assert g.position_m == pytest.approx(math.hypot(0.3, 0.3))
    d = estimate_accuracy(_store(_gps(6, 0, 0)).snapshot(0.0))  # 0 = not reported
    assert d.horiz_m == DEFAULT_ACCURACY_M and d.source.startswith("default")


def test_refusal_quotes_the_autopilots_statustext() -> None:
    link = VehicleLink("udpin:127.0.0.1:0", clock=MonotonicClock(), name="uav1").start()
    fv = FakeVehicle(gcs_address=link.local_address, autopilot=mav.MAV_AUTOPILOT_ARDUPILOTMEGA)  # type: ignore[arg-type]

    def refuse(_confirmation: int) -> list[int]:
        fv.send(fv.mav.statustext_encode(mav.MAV_SEVERITY_CRITICAL, b"Arm: Motors: Check frame class and type"))
        return [mav.MAV_RESULT_FAILED]

    fv.scripts[mav.MAV_CMD_COMPONENT_ARM_DISARM] = refuse
    with fv:
        try:
            link.wait_heartbeat(3.0)
            res = link.arm()
            assert not res.ok
            assert res.texts == ("Arm: Motors: Check frame class and type",)
            assert '"Arm: Motors: Check frame class and type"' in res.describe()
            with pytest.raises(CommandError, match="Check frame class"):
                res.raise_for_status()
        finally:
            link.close()


def _tracks_of_plan(plan: Any) -> dict[str, FlownTrack]:
    out = {}
    for name, vp in plan.vehicles.items():
        tr = vp.trajectory
        out[name] = FlownTrack(name, tr.t_s, tr.position_enu_m, tr.velocity_enu_mps, tr.yaw_enu_rad)
    return out


def test_verdict_marks_margins_below_the_accuracy_not_verified(tmp_path: Path) -> None:
    m = mission("two_drones", tmp_path)
    sc = m.scenario
    tracks = _tracks_of_plan(m.plan)
    ref = {n: vp.trajectory for n, vp in m.plan.vehicles.items()}
    exact = flight_verdict(sc, tracks, ref)
    assert exact.satisfied and exact.status == "SATISFIED"
    smallest = min(exact.requirements.values())
    assert smallest > 0
    fine = flight_verdict(sc, tracks, ref, accuracy_m={n: smallest / 2 for n in sc.vehicle_names})
    assert fine.status == "SATISFIED" and not fine.not_verified
    a, b = sc.vehicle_names
    coarse = flight_verdict(sc, tracks, ref, accuracy_m={a: 0.01, b: smallest * 1.5})
    assert not coarse.satisfied and coarse.status == "NOT VERIFIED"
    assert set(coarse.not_verified) == {k for k, v in exact.requirements.items() if v < smallest * 1.5}
    assert all(v > 0 for v in coarse.not_verified.values())


def test_ardupilot_gets_no_position_target_before_the_takeoff_height(tmp_path: Path,
                                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """ArduCopter replaces an accepted NAV_TAKEOFF by a position target sent while landed:
    none may go out before the vehicle is up at the take-off height."""
    sent: list[tuple[str, int, float]] = []  # (message, command, estimated height at the time)
    original = VehicleLink.send_message

    def spy(self: VehicleLink, msg: Any) -> None:
        snap = self.telemetry()
        z = -snap.local_position.value.pos_ned_m[2] if snap.local_position is not None else math.nan
        sent.append((msg.get_type(), int(getattr(msg, "command", -1)), float(z)))
        original(self, msg)

    monkeypatch.setattr(VehicleLink, "send_message", spy)
    m = mission("single_drone", tmp_path)
    f = fly_on_time(tmp_path, m, autopilot=Autopilot.ARDUPILOT, replan=False, before_attempt=sent.clear)
    assert f.post.verdict.satisfied, f.outcome.message
    takeoff = next(i for i, s in enumerate(sent) if s[0] == "COMMAND_LONG" and s[1] == 22)
    targets = [i for i, s in enumerate(sent) if s[0] == "SET_POSITION_TARGET_LOCAL_NED"]
    assert targets and targets[0] > takeoff
    z0 = sent[takeoff][2]
    first_height = sent[targets[0]][2] - z0
    assert first_height >= 1.5 - 0.31, f"first position target at {first_height:.2f} m above the ground"
    # PX4, by contrast, streams before arming: it climbs in OFFBOARD towards the take-off point.
    assert np.isfinite(z0)


class _Fleet:
    """What Preflight._settle_accuracy reads of the executor: options, clock, scenario, events."""

    def __init__(self, margin: float, clock: Any) -> None:
        from types import SimpleNamespace

        from gcs.fly_options import FlyOptions

        self.options = FlyOptions()
        self.clock = clock
        self.scenario = SimpleNamespace(safety=SimpleNamespace(robustness_margin=margin))
        self.events: list[tuple[float, str, str]] = []

    def event(self, text: str, level: str = "INFO") -> None:
        self.events.append((self.clock.now(), level, text))

    def interrupt_pending(self) -> bool:
        return False


class _Link:
    """Telemetry whose ESTIMATOR_STATUS horizontal accuracy is ``accuracy(t)`` at clock time t."""

    def __init__(self, clock: Any, accuracy: Any) -> None:
        self.clock, self.accuracy = clock, accuracy

    def telemetry(self) -> Any:
        h = self.accuracy(self.clock.now())
        return _store(_local(), mav.MAVLink_estimator_status_message(0, 1023, 0, 0, 0, 0, 0, 0, h, 0.1)).snapshot(0.0)


@pytest.mark.parametrize(("accuracy", "margin", "ends_s", "warns"), [
    # PX4 SIH: 1.8 m just after its EKF turns valid, converging: waits until the margin is reached.
    (lambda t: max(0.3, 1.8 - 0.1 * t), 0.5, (13.0, 14.0), False),
    # A plain GPS at 1.2 m that does not get better: stops once it no longer improves (5 s window).
    (lambda t: 1.2, 0.5, (5.0, 5.5), False),
    # Still improving at the bound: flies with what it has after 30 s, warning.
    (lambda t: 3.0 * 0.97 ** t, 0.1, (30.0, 30.5), True),
    # Already within the margin: no wait.
    (lambda t: 0.2, 0.5, (0.0, 0.0), False),
])
def test_preflight_waits_for_the_accuracy_to_settle(accuracy: Any, margin: float, ends_s: tuple[float, float],
                                                   warns: bool) -> None:
    from gcs.preflight import Preflight
    from mavlink_bridge.clock import ManualClock

    clock = ManualClock()
    fleet = _Fleet(margin, clock)
    Preflight(fleet)._settle_accuracy("uav1", _Link(clock, accuracy))  # type: ignore[arg-type]
    assert ends_s[0] <= clock.now() <= ends_s[1], clock.now()
    assert any(level == "WARN" and "did not settle" in text for _t, level, text in fleet.events) == warns
    if clock.now() > 6.0:
        assert any("waiting for the estimate's accuracy to settle" in text for _t, _l, text in fleet.events)
