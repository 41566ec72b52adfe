"""Unit tests of the flight logic without a simulator: the state machine, the plausibility gate,
the status watch, the command cross-check, the fleet checks and holds (issue 10)."""

from __future__ import annotations

import math
import threading
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gcs.commanding import expect_armed, send_checked
from gcs.failsafe import StatusWatch
from gcs.plausibility import PlausibilityLimits, TelemetryGate
from gcs.vehicle_state import SwapRefused, TransitionError, VehicleMachine, VehicleState
from mavlink_bridge.clock import ManualClock
from mavlink_bridge.link import CommandResult, CommandStatus
from mavlink_bridge.telemetry import HeartbeatStatus, Stamped, TelemetrySnapshot
from planning.fleet_check import (
    OtherVehicle,
    hold_point_problems,
    safe_hold_point,
    window_conflicts,
)
from planning.scenario import Autopilot
from planning.scenario_schema import parse_scenario
from planning.trajectory import Trajectory


def _line(t0: float, t1: float, p0: tuple[float, float, float], p1: tuple[float, float, float], n: int = 21) -> Trajectory:
    t = np.linspace(t0, t1, n)
    s = ((t - t0) / (t1 - t0))[:, None]
    p = np.asarray(p0) + s * (np.asarray(p1) - np.asarray(p0))
    v = np.tile((np.asarray(p1) - np.asarray(p0)) / (t1 - t0), (n, 1))
    return Trajectory(t, p, v, np.zeros((n, 3)), np.zeros(n))


class _Sink:
    def __init__(self) -> None:
        self.swaps: list[tuple[str, Trajectory]] = []

    def swap_trajectory(self, name: str, trajectory: Trajectory) -> None:
        self.swaps.append((name, trajectory))


def _machine(events: list[str] | None = None) -> VehicleMachine:
    plan = _line(0.0, 10.0, (0, 0, 1), (5, 0, 1))

    def hook(name: str, old: VehicleState, new: VehicleState, why: str) -> None:
        if events is not None:
            events.append(f"{name}: {old.value} -> {new.value}")

    m = VehicleMachine("uav1", None, None, plan, on_transition=hook)  # type: ignore[arg-type]
    m.attach(_Sink())
    return m


# ---------------------------------------------------------------------------- state machine
def test_transitions_are_checked_and_every_one_is_reported() -> None:
    events: list[str] = []
    m = _machine(events)
    with pytest.raises(TransitionError, match="uav1: no transition from preflight to mission"):
        m.transition(VehicleState.MISSION, "skipping the take-off")
    for s in (VehicleState.TAKING_OFF, VehicleState.MISSION, VehicleState.REPLANNING, VehicleState.HOLDING,
              VehicleState.FAILSAFE, VehicleState.LANDING, VehicleState.LANDED):
        m.transition(s, "")
    assert events[-1] == "uav1: landing -> landed"
    assert len(events) == 7
    with pytest.raises(TransitionError):
        m.transition(VehicleState.MISSION, "after landing")


def test_a_failing_transition_report_does_not_change_the_flight() -> None:
    def boom(*_: Any) -> None:
        raise OSError("disk full")

    m = VehicleMachine("uav1", None, None, _line(0, 1, (0, 0, 0), (1, 0, 0)), on_transition=boom)  # type: ignore[arg-type]
    assert m.transition(VehicleState.TAKING_OFF, "x")
    assert m.state is VehicleState.TAKING_OFF


def test_set_reference_refuses_a_window_that_already_started_and_a_wrong_state() -> None:
    m = _machine()
    for s in (VehicleState.TAKING_OFF, VehicleState.MISSION, VehicleState.REPLANNING):
        m.transition(s, "")
    new = _line(3.0, 10.0, (1, 1, 1), (5, 0, 1))
    with pytest.raises(SwapRefused, match="late: the window starts at t=3.00 s, already past"):
        m.set_reference(new, allowed=[VehicleState.REPLANNING], mission_now_s=3.2, window_start_s=3.0)
    assert m.reference is m.plan_trajectory  # nothing swapped
    with pytest.raises(SwapRefused, match="fleet says no"):
        m.set_reference(new, allowed=[VehicleState.REPLANNING], mission_now_s=2.9, window_start_s=3.0,
                        check=lambda: "fleet says no")
    m.set_reference(new, allowed=[VehicleState.REPLANNING], mission_now_s=2.9, window_start_s=3.0,
                    then=VehicleState.MISSION)
    assert m.reference is new and m.state is VehicleState.MISSION
    with pytest.raises(SwapRefused, match="the vehicle is mission"):
        m.set_reference(new, allowed=[VehicleState.REPLANNING], mission_now_s=2.9)


def test_only_one_thread_wins_a_transition() -> None:
    m = _machine()
    m.transition(VehicleState.TAKING_OFF, "")
    m.transition(VehicleState.MISSION, "")
    wins: list[bool] = []
    barrier = threading.Barrier(8)

    def race() -> None:
        barrier.wait()
        wins.append(m.try_transition(VehicleState.REPLANNING, "deviation", only_from=[VehicleState.MISSION]))

    threads = [threading.Thread(target=race) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert wins.count(True) == 1


# ---------------------------------------------------------------------------- plausibility
def _gate() -> TelemetryGate:
    return TelemetryGate("uav1", PlausibilityLimits.for_vehicle((4.0, 4.0, 4.0), (2.0, 2.0, 2.0), 0.05))


def _fly_straight(gate: TelemetryGate, t0: float, n: int, p0: np.ndarray, v: np.ndarray, dt: float = 1 / 30) -> float:
    t = t0
    for k in range(n):
        t = t0 + k * dt
        assert gate.check(t, p0 + v * (t - t0), v).trusted, gate.last_reason
    return t


def test_gate_rejects_non_finite_samples_and_keeps_the_last_trusted_state() -> None:
    g = _gate()
    t = _fly_straight(g, 0.0, 30, np.zeros(3), np.array([1.0, 0, 0]))
    last = g.last_trusted
    assert last is not None
    for bad in ([math.nan, 0, 0], [0, math.inf, 0]):
        res = g.check(t + 0.03, np.asarray(bad, dtype=float), np.zeros(3))
        assert not res.trusted and "non-finite" in res.reason
    now = g.last_trusted
    assert now is not None and now[0] == last[0] and np.array_equal(now[1], last[1])


def test_a_burst_after_a_receive_stall_is_no_jump_but_a_forged_timestamp_buys_no_time() -> None:
    g = _gate()
    v = np.array([1.0, 0, 0])
    t = _fly_straight(g, 0.0, 30, np.zeros(3), v)
    # The receive thread stalled 0.3 s: ten queued samples arrive within 1 ms, spaced 1/30 s by the vehicle.
    recv = t + 0.3
    for k in range(1, 11):
        tk = t + k / 30
        assert g.check(tk, v * tk, v, received_s=recv + k * 1e-4).trusted, g.last_reason
    # A sample claiming to be 10 s later (arriving now) may not jump 10 s worth of flight.
    t_last = t + 10 / 30
    far = g.check(t_last + 10.0, v * t_last + np.array([0.0, 20.0, 0.0]), v, received_s=recv + 0.01)
    assert not far.trusted and "position jumped" in far.reason


def test_gate_rejects_a_jump_beyond_what_the_vehicle_could_fly() -> None:
    g = _gate()
    t = _fly_straight(g, 0.0, 30, np.zeros(3), np.array([1.0, 0, 0]))
    res = g.check(t + 1 / 30, np.array([4.0, 0, 0]), np.array([1.0, 0, 0]))
    assert not res.trusted and "position jumped" in res.reason
    # A hard but real gust (12 m/s^2 for a tick) is not a jump.
    g2 = _gate()
    t = _fly_straight(g2, 0.0, 30, np.zeros(3), np.array([1.0, 0, 0]))
    p_last = g2.last_trusted[1]  # type: ignore[index]
    dt = 1 / 30
    v_new = np.array([1.0 + 12 * dt, 0, 0])
    assert g2.check(t + dt, p_last + 0.5 * (np.array([1.0, 0, 0]) + v_new) * dt, v_new).trusted


def test_an_interleaved_forged_stream_never_earns_trust_and_the_real_one_recovers() -> None:
    g = _gate()
    v = np.array([0.5, 0, 0])
    t = _fly_straight(g, 0.0, 30, np.zeros(3), v)
    forged = np.array([3.0, 2.0, 1.0])
    dt = 1 / 60
    for k in range(120):  # 2 s: real and forged samples alternate
        tk = t + (k + 1) * dt
        sample = (forged, np.zeros(3)) if k % 2 == 0 else (v * tk, v)
        assert not g.check(tk, *sample).trusted
    # Forgery over: the real stream is trusted again after recover_s of consistent samples.
    t_end = t + 121 * dt
    trusted_at = None
    for k in range(60):
        tk = t_end + k / 30
        if g.check(tk, v * tk, v).trusted:
            trusted_at = tk
            break
    assert trusted_at is not None and trusted_at - t_end >= g.limits.recover_s - 1e-9


def test_gate_cross_checks_the_global_position() -> None:
    g = _gate()
    t = _fly_straight(g, 0.0, 10, np.zeros(3), np.zeros(3))
    g.note_global(t, np.array([2.0, 0.0, 0.0]))
    res = g.check(t + 0.03, np.zeros(3), np.zeros(3))
    assert not res.trusted and "GLOBAL_POSITION_INT" in res.reason


@settings(max_examples=40, deadline=None)
@given(st.floats(-3, 3), st.floats(-3, 3), st.floats(-1.5, 1.5), st.floats(0.2, 3.0))
def test_gate_trusts_any_flight_within_the_airframes_limits(vx: float, vy: float, vz: float, acc: float) -> None:
    """Property: a smooth flight (constant acceleration within the relaxed limits) is never rejected."""
    g = _gate()
    v0 = np.array([vx, vy, vz]) * 0.5
    a = np.array([acc, -acc, 0.5 * acc]) / math.sqrt(2.25)
    for k in range(60):
        t = k / 30
        assert g.check(t, v0 * t + 0.5 * a * t * t, v0 + a * t).trusted, g.last_reason


# ---------------------------------------------------------------------------- status watch
def test_a_single_odd_heartbeat_is_not_confirmed_a_lasting_one_is() -> None:
    w = StatusWatch(confirm_s=2.0)
    w.observe(False, 0.0)
    w.observe(True, 0.5, "disarmed")  # forged
    w.observe(False, 1.0)
    w.observe(True, 1.1, "disarmed")
    w.observe(False, 2.0)
    assert w.confirmed() == ""
    for t in (3.0, 4.0):
        w.observe(True, t, "disarmed")
        assert w.confirmed() == ""  # 1 s apart: not yet two periods
    w.observe(True, 5.0, "disarmed")
    assert w.confirmed() == "disarmed"


# ---------------------------------------------------------------------------- commands vs telemetry
class _FakeLink:
    """A link whose telemetry is set by the test."""

    def __init__(self, clock: ManualClock) -> None:
        self.clock = clock
        self.status: Stamped[HeartbeatStatus] | None = None

    def telemetry(self) -> TelemetrySnapshot:
        return TelemetrySnapshot(self.clock.now(), self.status, None, None, None, None, None)


def _status(armed: bool, at: float) -> Stamped[HeartbeatStatus]:
    return Stamped(HeartbeatStatus(Autopilot.PX4, 2, armed, 129 if armed else 1, 0, "OFFBOARD", 4), at)


def test_a_lost_ack_is_resolved_by_a_newer_heartbeat_never_an_older_one() -> None:
    clock = ManualClock()
    link = _FakeLink(clock)
    clock.advance(10.0)
    link.status = _status(True, 9.0)  # armed, but from *before* the command: proves nothing

    def lost() -> CommandResult:
        clock.advance(2.0)
        return CommandResult(400, CommandStatus.TIMEOUT, 4, 2.0)

    res = send_checked(link, clock, lost, expect_armed(True), confirm_s=1.0)  # type: ignore[arg-type]
    assert not res.ok and "timeout" in res.error
    sent = clock.now()

    def lost_then_armed() -> CommandResult:
        clock.advance(2.0)
        link.status = _status(True, sent + 1.0)
        return CommandResult(400, CommandStatus.TIMEOUT, 4, 2.0)

    res = send_checked(link, clock, lost_then_armed, expect_armed(True), confirm_s=1.0)  # type: ignore[arg-type]
    assert res.ok and "the vehicle reports armed" in res.note


# ---------------------------------------------------------------------------- fleet checks
_SCENARIO = parse_scenario({
    "name": "t", "timing": {"dt": 0.1, "horizon": 10.0, "inspect_time": 1.0},
    "workspace": {"min": [0, 0, 0], "max": [10, 10, 4]},
    "obstacles": [{"name": "pillar", "min": [4, 4, 0], "max": [5, 5, 3]}],
    "targets": [{"name": "T1", "min": [1, 1, 1], "max": [2, 2, 2]}],
    "safety": {"min_separation": 1.0, "robustness_margin": 0.1},
    "vehicles": [
        {"name": "uav1", "home": [1, 1, 0.5], "max_velocity": 1.0, "max_acceleration": 1.5,
         "mavlink": {"system_id": 1, "autopilot": "px4"}},
        {"name": "uav2", "home": [8, 8, 0.5], "max_velocity": 1.0, "max_acceleration": 1.5,
         "mavlink": {"system_id": 2, "autopilot": "px4"}},
    ],
}, "test")


def test_window_conflicts_see_the_others_reference_margin_and_measurement() -> None:
    mine = _line(0.0, 4.0, (0, 0, 1), (4, 0, 1))
    theirs = _line(0.0, 4.0, (4, 1.2, 1), (0, 1.2, 1))  # crosses 1.2 m away at t=2
    assert window_conflicts("uav1", mine, {"uav2": OtherVehicle(theirs, 0.0)}, 1.0, 0.0, 4.0) == []
    problems = window_conflicts("uav1", mine, {"uav2": OtherVehicle(theirs, 0.3)}, 1.0, 0.0, 4.0)
    assert len(problems) == 1 and problems[0].startswith("uav1-uav2: 1.18 m from uav2's reference at t=2.00 s")
    # Measured 0.5 m off its reference towards mine: the tube widens for a while.
    measured = (1.9, np.array([2.1, 0.7, 1.0]), np.array([-1.0, 0.0, 0.0]))
    problems = window_conflicts("uav1", mine, {"uav2": OtherVehicle(theirs, 0.1, measured)}, 1.0, 0.0, 4.0)
    assert problems and "measured 0.50 m off it" in problems[0]


def test_a_hold_point_inside_an_obstacle_is_moved_out_and_kept_in_the_workspace() -> None:
    margin = _SCENARIO.safety.robustness_margin
    p, why = safe_hold_point(_SCENARIO, np.array([4.1, 4.5, 1.0]))
    assert "out of obstacle 'pillar'" in why
    assert hold_point_problems(_SCENARIO, p) == []
    assert p[0] == pytest.approx(4.0 - margin)
    p, why = safe_hold_point(_SCENARIO, np.array([-0.5, 5.0, 1.0]))
    assert "workspace" in why and p[0] == pytest.approx(margin)
    assert hold_point_problems(_SCENARIO, np.array([4.5, 4.5, 1.0])) == ["inside obstacle 'pillar' by 0.50 m"]


# ---------------------------------------------------------------------------- holds and the fleet
def _fleet(tmp_path: Any, replanners: dict[str, Any]) -> Any:
    from gcs.accuracy import EstimateAccuracy
    from gcs.executor import MissionExecutor
    from gcs.flight_log import FlightLog
    from gcs.vehicle_run import VehicleRun

    clock = ManualClock(100.0)
    log = FlightLog(tmp_path / "f.jsonl", {})
    ex = MissionExecutor(_SCENARIO, None, {}, clock, log, replanners=replanners)  # type: ignore[arg-type]
    plans = {
        "uav1": _line(0.0, 10.0, (1.5, 1.5, 1.5), (1.5, 1.5, 1.5)),
        "uav2": _line(0.0, 10.0, (8.0, 2.0, 1.5), (2.0, 2.0, 1.5)),  # flies west along y = 2 at 0.6 m/s
    }
    for name, plan in plans.items():
        r = VehicleRun(name, None, None, plan, autopilot=Autopilot.PX4, offboard_mode_name="OFFBOARD",  # type: ignore[arg-type]
                       send_targets=True, ground_enu_m=np.zeros(3),
                       accuracy=EstimateAccuracy(0.05, 0.05, None, "test"), gate=_gate(), confirm_s=2.0,
                       on_transition=ex.on_transition)
        r.attach(_Sink())
        r.transition(VehicleState.TAKING_OFF, "")
        r.transition(VehicleState.MISSION, "")
        ex.runs[name] = r
    ex.t0 = clock.now() - 2.0  # mission time 2 s
    ex.phase = "mission"
    return ex, log


def _events(path: Any) -> list[str]:
    import json

    return [json.loads(ln)["text"] for ln in path.read_text().splitlines() if '"event"' in ln]


def test_a_hold_in_another_vehicles_path_makes_it_replan_around(tmp_path: Any) -> None:
    ex, log = _fleet(tmp_path, {"uav1": object(), "uav2": object()})
    r1, r2 = ex.runs["uav1"], ex.runs["uav2"]
    r1.try_transition(VehicleState.REPLANNING, "deviation", only_from=[VehicleState.MISSION])
    r1.trusted = (2.0, np.array([3.0, 2.1, 1.5]), np.zeros(3))  # on uav2's way, reached at t ~ 10 s
    ex.replanning.hold(r1, "no safe replan (test)")
    assert r1.state is VehicleState.HOLDING
    assert np.allclose(r1.reference.sample(5.0).position_enu_m, (3.0, 2.1, 1.5))
    assert r2.replan_requested == "uav1 holds in its path"
    texts = _events(tmp_path / "f.jsonl")
    assert any(t.startswith("uav2: its path passes uav1's hold (uav2-uav1:") for t in texts), texts
    # And a hold elsewhere tells nobody.
    (tmp_path / "b").mkdir()
    ex2, _ = _fleet(tmp_path / "b", {"uav1": object(), "uav2": object()})
    q1 = ex2.runs["uav1"]
    q1.trusted = (2.0, np.array([1.5, 5.5, 1.5]), np.zeros(3))
    ex2.replanning.hold(q1, "no safe replan (test)")
    assert ex2.runs["uav2"].replan_requested == ""


def test_a_vehicle_that_cannot_replan_holds_out_of_the_way_and_a_hold_point_leaves_the_obstacle(tmp_path: Any) -> None:
    ex, _ = _fleet(tmp_path, {"uav1": object()})  # uav2 has no replanner
    r1, r2 = ex.runs["uav1"], ex.runs["uav2"]
    r1.trusted = (2.0, np.array([3.0, 2.1, 1.5]), np.zeros(3))
    r2.trusted = (2.0, np.array([6.8, 2.0, 1.5]), np.zeros(3))
    ex.replanning.hold(r1, "no safe replan (test)")
    assert r2.state is VehicleState.HOLDING  # told, and it could not replan: it holds where it is
    assert np.allclose(r2.reference.sample(9.0).position_enu_m, (6.8, 2.0, 1.5))
    # A vehicle last trusted inside the pillar holds outside it, by the margin.
    r1.trusted = (2.0, np.array([4.5, 4.1, 1.0]), np.zeros(3))
    ex.replanning.hold(r1, "no safe replan (test)")
    held = np.asarray(r1.reference.sample(5.0).position_enu_m)
    assert hold_point_problems(_SCENARIO, held) == []
    assert held[1] == pytest.approx(4.0 - _SCENARIO.safety.robustness_margin)


class _NoOthers:
    """A replanner that does not know ``others``: TypeError mentioning it (the old retry trigger)."""

    def __init__(self) -> None:
        self.calls: list[dict[str, Any]] = []

    def replan(self, t_event_s: float, pos: Any, vel: Any, **kw: Any) -> Any:
        self.calls.append(kw)
        raise TypeError("replan() got an unexpected keyword argument 'others'")


def test_a_replanner_error_is_never_retried_without_separation(tmp_path: Any) -> None:
    fake = _NoOthers()
    ex, _ = _fleet(tmp_path, {"uav1": fake, "uav2": object()})
    r1 = ex.runs["uav1"]
    r1.trusted = (2.0, np.array([1.5, 1.5, 1.5]), np.zeros(3))
    r1.try_transition(VehicleState.REPLANNING, "deviation", only_from=[VehicleState.MISSION])
    job = ex.trigger.job(r1, 2.0, ex.clock.now(), np.array([1.5, 1.5, 1.5]), np.zeros(3))
    ex.replanning.run(r1, job)
    assert fake.calls and all("others" in kw for kw in fake.calls)
    assert r1.state is VehicleState.HOLDING
    assert [rec.status for rec in ex.replan_records] == ["error"]
    assert "TypeError" in ex.replan_records[0].message


def test_a_splice_sampled_a_rounding_before_the_switch_has_no_acceleration_spike() -> None:
    """Seen in the fault campaign: 'setpoint refused (acceleration_limit): ax=-1.1e6 m/s^2' at a swap."""
    from planning.trajectory import splice_window

    plan = _line(0.0, 10.0, (0, 0, 1), (5, 0, 1))
    window = _line(4.7, 6.0, (2.5, 0.5, 1.0), (3.0, 0.0, 1.0), n=14)
    spliced = splice_window(plan, window, plan)
    for dt in (1e-12, 1e-10, 3e-7, 0.0):
        smp = spliced.sample(4.7 - dt)
        assert max(abs(a) for a in smp.acceleration_enu_mps2) < 10.0, (dt, smp.acceleration_enu_mps2)
        assert np.allclose(smp.position_enu_m, (2.5, 0.5, 1.0), atol=1e-5)


# ---------------------------------------------------------------------------- the verdict
def test_the_verdict_credits_no_task_across_a_telemetry_gap_and_needs_confirmed_landings() -> None:
    from planning.verdict import FlownTrack, flight_verdict

    sc = _SCENARIO
    dt = sc.timing.dt_s
    t = np.arange(0.0, sc.timing.horizon_s + 1e-9, dt / 2)
    # uav1 sits in T1 from t = 3 to 6 s (the task needs 1 s), else beside it; uav2 far away.
    inside = (t >= 3.0) & (t <= 6.0)
    p1 = np.where(inside[:, None], np.array([1.5, 1.5, 1.5]), np.array([3.0, 1.5, 1.5]))
    p2 = np.tile([8.0, 8.0, 1.5], (t.shape[0], 1))

    def track(name: str, pos: np.ndarray, keep: np.ndarray) -> FlownTrack:
        return FlownTrack(name, t[keep], pos[keep], np.zeros((int(keep.sum()), 3)), np.zeros(int(keep.sum())))

    every = np.ones(t.shape[0], dtype=bool)
    ref = {"uav1": _line(0, 10, (3, 1.5, 1.5), (3, 1.5, 1.5)), "uav2": _line(0, 10, (8, 8, 1.5), (8, 8, 1.5))}
    full = flight_verdict(sc, {"uav1": track("uav1", p1, every), "uav2": track("uav2", p2, every)}, ref)
    assert full.requirements["target:T1"] > 0
    assert next(c for c in full.tasks if c.task == "target:T1").vehicle == "uav1"
    # Telemetry every 0.9 s inside the task window only: interpolation would "stay in" the box.
    sparse = every & ~(inside & (np.round(t / 0.05) % 18 != 0))
    gapped = flight_verdict(sc, {"uav1": track("uav1", p1, sparse), "uav2": track("uav2", p2, every)}, ref)
    assert gapped.telemetry_gaps["uav1"]
    assert not gapped.requirements["target:T1"] > 0
    assert next(c for c in gapped.tasks if c.task == "target:T1").vehicle is None
    # The same good flight with one landing not confirmed is never SATISFIED.
    ok = {"uav1": track("uav1", p1, every), "uav2": track("uav2", p2, every)}
    assert flight_verdict(sc, ok, ref, landings={"uav1": True, "uav2": True}).satisfied == full.satisfied
    bad = flight_verdict(sc, ok, ref, landings={"uav1": True, "uav2": False})
    assert not bad.satisfied and bad.landing_unconfirmed == ("uav2",) and bad.status == "VIOLATED"


# ---------------------------------------------------------------------------- confirmed landing
class _LandingLink:
    """A vehicle that lands on LAND; its disarm is refused ``refuse_disarm`` times."""

    def __init__(self, clock: ManualClock, refuse_disarm: int, land_ok: bool = True) -> None:
        from mavlink_bridge.telemetry import LandedState, LocalPosition

        self.clock, self.refuse_disarm, self.land_ok = clock, refuse_disarm, land_ok
        self.mode, self.armed, self.landed = "OFFBOARD", True, LandedState.IN_AIR
        self.disarms = 0
        self._local = LocalPosition
        self._states = LandedState

    def telemetry(self) -> TelemetrySnapshot:
        now = self.clock.now()
        if self.mode == "AUTO.LAND":
            self.landed = self._states.ON_GROUND
        status = Stamped(HeartbeatStatus(Autopilot.PX4, 2, self.armed, 129 if self.armed else 1, 0, self.mode, 4), now)
        z = 0.0 if self.landed is self._states.ON_GROUND else -2.0
        lp = Stamped(self._local(0, (0.0, 0.0, z), (0.0, 0.0, 0.0)), now)
        return TelemetrySnapshot(now, status, lp, None, None, None, Stamped(self.landed, now))

    def set_mode(self, mode: Any) -> CommandResult:
        from mavlink_bridge.modes import FlightMode

        self.clock.advance(0.05)
        if mode is FlightMode.LAND and self.land_ok:
            self.mode = "AUTO.LAND"
            return CommandResult(176, CommandStatus.ACCEPTED, 1, 0.05)
        return CommandResult(176, CommandStatus.DENIED, 1, 0.05)

    def land(self) -> CommandResult:
        self.clock.advance(0.05)
        return CommandResult(21, CommandStatus.DENIED, 1, 0.05)

    def disarm(self) -> CommandResult:
        self.clock.advance(0.05)
        self.disarms += 1
        if self.disarms <= self.refuse_disarm:
            return CommandResult(400, CommandStatus.DENIED, 1, 0.05)
        self.armed = False
        return CommandResult(400, CommandStatus.ACCEPTED, 1, 0.05)


def _land(link: _LandingLink, clock: ManualClock, timeout_s: float = 20.0) -> tuple[Any, list[str]]:
    from gcs.failsafe import LandingPolicy, land_vehicle
    from mavlink_bridge.frames import VehicleFrame

    events: list[str] = []
    m = VehicleMachine("uav1", link, VehicleFrame((0.0, 0.0, 0.0)), _line(0, 1, (0, 0, 0), (1, 0, 0)))  # type: ignore[arg-type]
    rep = land_vehicle(m, clock, LandingPolicy(timeout_s=timeout_s), lambda text, level: events.append(text))
    return rep, events


def test_a_refused_disarm_is_not_ignored_and_the_landing_is_not_confirmed() -> None:
    clock = ManualClock(100.0)
    rep, events = _land(_LandingLink(clock, refuse_disarm=1000), clock)
    assert not rep.confirmed and "disarm refused" in rep.detail
    assert any("disarm was refused" in e for e in events)
    assert "NOT confirmed landed and disarmed" in rep.describe() and "mode AUTO.LAND" in rep.describe()


def test_a_disarm_refused_once_is_retried_until_confirmed() -> None:
    clock = ManualClock(100.0)
    link = _LandingLink(clock, refuse_disarm=1)
    rep, events = _land(link, clock)
    assert rep.confirmed and link.disarms == 2 and not link.armed
    assert rep.describe().startswith("uav1: landed and disarmed at (0.00, 0.00, 0.00) m")
    # The report quotes what proved it: messages received after the first landing command.
    assert "HEARTBEAT" in rep.detail and "disarmed, mode AUTO.LAND" in rep.detail
    assert "EXTENDED_SYS_STATE" in rep.detail and "ON_GROUND" in rep.detail, rep.detail


def test_land_refused_falls_back_and_times_out_naming_where_and_the_mode() -> None:
    clock = ManualClock(100.0)
    rep, events = _land(_LandingLink(clock, refuse_disarm=0, land_ok=False), clock, timeout_s=20.0)
    assert not rep.confirmed and "LAND never accepted" in rep.detail
    assert any("NAV_LAND" in e and "RTL" in e for e in events), events  # the fallbacks were tried
    assert "at (0.00, 0.00, 2.00) m, mode OFFBOARD, armed" in rep.describe()


class _Infeasible:
    """A replanner that never finds a window (IPOPT out of time on a loaded machine)."""

    def replan(self, t_event_s: float, pos: Any, vel: Any, **kw: Any) -> Any:
        from planning.replanner import ReplanResult, ReplanStatus

        return ReplanResult(ReplanStatus.TIMEOUT, "uav1", t_event_s, float("nan"), None, None, 0.0, 0,
                            message="IPOPT ran out of time")


def _failed_replan(tmp_path: Any, error_m: float, alone: bool) -> tuple[Any, Any]:
    ex, log = _fleet(tmp_path, {"uav1": _Infeasible()})
    if alone:
        del ex.runs["uav2"]
    r1 = ex.runs["uav1"]
    here = np.array([1.5, 1.5 + error_m, 1.5])
    r1.trusted = (2.0, here, np.zeros(3))
    r1.error_m = error_m
    r1.try_transition(VehicleState.REPLANNING, "deviation", only_from=[VehicleState.MISSION])
    ex.replanning.run(r1, ex.trigger.job(r1, 2.0, ex.clock.now(), here, np.zeros(3)))
    return r1, log


def test_a_failed_replan_within_the_margin_keeps_the_reference_and_beyond_it_holds(tmp_path: Any) -> None:
    """A vehicle 0.05 m off (the plan's robustness margin is 0.1 m) whose replan timed out keeps flying
    its plan: every requirement still holds by the margin, while a hold would leave the plan behind
    (seen on ArduCopter SITL: a 0.10 m deviation, IPOPT out of time, held 1.6 s: 1.45 m off the plan)."""
    r1, log = _failed_replan(tmp_path / "a", 0.05, alone=True)
    assert r1.state is VehicleState.MISSION
    assert r1.hold_point_enu_m is None
    assert np.allclose(r1.reference.sample(5.0).position_enu_m, (1.5, 1.5, 1.5))  # the plan, not a hold
    assert any("keeps flying its reference" in t and "0.05 m is within the plan's robustness margin 0.1 m" in t
               for t in _events(log.path)), _events(log.path)
    # Beyond the margin the plan no longer promises anything: it holds.
    r1, log = _failed_replan(tmp_path / "b", 0.3, alone=True)
    assert r1.state is VehicleState.HOLDING
    assert r1.hold_point_enu_m is not None


def test_a_failed_replan_holds_when_its_reference_conflicts_with_the_fleet(tmp_path: Any) -> None:
    # uav2 passes 0.7 m from uav1's plan at t = 10 s (separation 1.0 m): its reference is not safe to keep.
    r1, _ = _failed_replan(tmp_path, 0.05, alone=False)
    assert r1.state is VehicleState.HOLDING
