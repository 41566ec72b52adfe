"""Late replan windows on a loaded machine (docs/flying.md, "Replanning"): a window whose solve took longer
than its lead is discarded, and its retry starts far enough ahead that the discards do not cascade into
a hold. Deterministic: a manual mission clock and a replanner that takes a set time of it per solve."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from gcs.vehicle_state import VehicleState
from planning.replanner import ReplanResult, ReplanStatus
from planning.trajectory import Trajectory
from tests.test_flight_logic import _fleet


class _SlowReplanner:
    """Each solve takes ``compute_s`` of the manual clock (the first ``slow_calls`` take ``slow_s``);
    the window holds the given position from ``t_event`` for 1 s."""

    def __init__(self, clock: Any, compute_s: float, slow_s: float | None = None, slow_calls: int = 0) -> None:
        self.clock, self.compute_s, self.slow_s, self.slow_calls = clock, compute_s, slow_s, slow_calls
        self.t_events: list[float] = []
        self.ended: list[float] = []  # clock time at the end of each solve

    def replan(self, t_event_s: float, pos_enu_m: np.ndarray, vel_enu_mps: np.ndarray, **fleet: Any) -> ReplanResult:
        assert "others" in fleet and "task_margin_m" in fleet
        took = self.slow_s if self.slow_s is not None and len(self.t_events) < self.slow_calls else self.compute_s
        self.t_events.append(t_event_s)
        self.clock.advance(took)
        self.ended.append(self.clock.now())
        t = t_event_s + np.arange(11) * 0.1
        p = np.tile(np.asarray(pos_enu_m, dtype=float), (11, 1))
        window = Trajectory(t, p, np.zeros((11, 3)), np.zeros((11, 3)), np.zeros(11))
        return ReplanResult(ReplanStatus.OK, "uav1", t_event_s, float(t[-1]), window, None, took, 1, message="test")


def _replan_once(tmp_path: Any, fake_for: Any) -> tuple[Any, Any, _SlowReplanner]:
    ex, _ = _fleet(tmp_path, {})
    del ex.runs["uav2"]  # alone: no fleet conflict can refuse a window, only lateness
    fake = fake_for(ex.clock)
    ex.replanners["uav1"] = fake
    r1 = ex.runs["uav1"]
    r1.trusted = (2.0, np.array([1.5, 1.5, 1.5]), np.zeros(3))
    r1.try_transition(VehicleState.REPLANNING, "deviation", only_from=[VehicleState.MISSION])
    job = ex.trigger.job(r1, ex.mission_time(), ex.clock.now(), np.array([1.5, 1.5, 1.5]), np.zeros(3))
    ex.replanning.run(r1, job)
    return ex, r1, fake


def test_a_late_window_is_retried_far_enough_ahead_to_be_in_time(tmp_path: Any) -> None:
    # Every solve takes 0.3 s of mission clock, the first lead is the 0.05 s minimum: late. Before
    # the fix the retries' leads grew by 30 % of the solve time each (0.15 s, 0.24 s): late three
    # times in a row, then a hold with the vehicle far off its reference.
    ex, r1, fake = _replan_once(tmp_path, lambda clock: _SlowReplanner(clock, 0.3))
    statuses = [rec.status for rec in ex.replan_records]
    assert statuses == ["discarded", "ok"], [rec.message for rec in ex.replan_records]
    assert ex.replan_records[0].message.startswith("late:")
    assert r1.state is VehicleState.MISSION
    # The retry's window starts 1.5 x the late solve + 10 ms after it was asked for (on a streamer tick).
    lead = fake.t_events[1] - (fake.ended[0] - ex.t0)
    assert 1.5 * 0.3 + 0.01 - 1e-9 <= lead <= 1.5 * 0.3 + 0.01 + 1.0 / ex.options.rate_hz + 1e-9


def test_late_retries_grow_their_lead_while_the_solves_get_slower(tmp_path: Any) -> None:
    # The first solve takes 0.2 s, the next ones 0.5 s: the first retry's lead (0.31 s + rounding) is too short
    # for them; the second retry's is 1.5 x (1.5 x 0.5 s + 10 ms).
    ex, r1, fake = _replan_once(tmp_path, lambda clock: _SlowReplanner(clock, 0.5, 0.2, 1))
    assert [rec.status for rec in ex.replan_records] == ["discarded", "discarded", "ok"], \
        [rec.message for rec in ex.replan_records]
    assert r1.state is VehicleState.MISSION
    lead_2 = fake.t_events[2] - (fake.ended[1] - ex.t0)
    want = 1.5 * (1.5 * 0.5 + 0.01)
    assert want - 1e-9 <= lead_2 <= want + 1.0 / ex.options.rate_hz + 1e-9


def test_the_lead_follows_the_slowest_recent_solve_at_once(tmp_path: Any) -> None:
    ex, _ = _fleet(tmp_path, {})
    for _ in range(5):
        ex.trigger.note_compute(0.02)
    calm = ex.trigger.lead_s()
    ex.trigger.note_compute(0.2)  # one slow solve: the next lead covers it (the average alone would not)
    assert calm == pytest.approx(max(ex.options.replan_lead_s, 1.5 * 0.02 + 0.01))
    assert ex.trigger.lead_s() == pytest.approx(1.5 * 0.2 + 0.01)
    for _ in range(5):
        ex.trigger.note_compute(0.02)
    assert ex.trigger.lead_s() < 0.1  # and forgets it after a few calm solves


def test_no_second_replan_while_an_accepted_window_has_not_begun(tmp_path: Any) -> None:
    """A late retry's window starts up to 1.2 s ahead; a deviation measured against the reference it
    replaces must not start another replan meanwhile (seen on ArduCopter SITL: the second replan
    superseded the first before any of its setpoints went out)."""
    from gcs.vehicle_state import PendingSwap

    class _Pool:  # records the replans handed to a worker
        def __init__(self) -> None:
            self.jobs: list[Any] = []

        def submit(self, fn: Any, *args: Any) -> None:
            self.jobs.append(args)

    ex, r1, _fake = _replan_once(tmp_path, lambda clock: _SlowReplanner(clock, 0.01))
    assert r1.state is VehicleState.MISSION and r1.pending is None
    pool = _Pool()
    ex.replan_pool = pool
    t = ex.mission_time() + 1.0  # past the cooldown
    r1.error_m = 10.0 * ex.trigger.threshold_m(r1)
    r1.pending = PendingSwap(t + 0.6, ex.clock.now())  # swapped in, not begun
    ex.trigger.maybe_replan(r1, t, ex.clock.now(), np.array([1.5, 1.5, 1.5]), np.zeros(3))
    assert not pool.jobs and r1.state is VehicleState.MISSION, "a second replan started before the window began"
    r1.pending = None  # its first setpoint went out: a deviation now is a new one
    ex.trigger.maybe_replan(r1, t, ex.clock.now(), np.array([1.5, 1.5, 1.5]), np.zeros(3))
    assert len(pool.jobs) == 1 and r1.state is VehicleState.REPLANNING
