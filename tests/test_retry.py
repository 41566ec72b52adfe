"""The bridge's one retry engine (mavlink_bridge/retry.py), on a clock another thread drives."""

from __future__ import annotations

import math
import queue
import threading

import pytest

from mavlink_bridge.clock import ManualClock
from mavlink_bridge.retry import RetryPolicy, exchange, wait_for


def _driven(clock: ManualClock, stop: threading.Event, step_s: float = 0.05) -> threading.Thread:
    def run() -> None:
        while not stop.is_set():
            clock.advance(step_s)
            stop.wait(0.001)

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t


def test_resends_until_answered_and_counts_sends() -> None:
    clock = ManualClock(auto_advance=False)
    stop = threading.Event()
    _driven(clock, stop)
    sent: list[int] = []
    answers: queue.SimpleQueue[str] = queue.SimpleQueue()

    def send(attempt: int) -> None:
        sent.append(attempt)
        if attempt == 2:
            answers.put("ack")

    try:
        got, sends = exchange(clock, send, lambda until: wait_for(clock, answers, until), RetryPolicy(0.5, 4))
    finally:
        stop.set()
    assert (got, sends, sent) == ("ack", 3, [0, 1, 2])


def test_gives_up_after_the_attempts_and_waits_each_interval_on_the_clock() -> None:
    clock = ManualClock(auto_advance=False)
    stop = threading.Event()
    _driven(clock, stop)
    empty: queue.SimpleQueue[str] = queue.SimpleQueue()
    sent: list[float] = []
    try:
        got, sends = exchange(clock, lambda _a: sent.append(clock.now()),
                              lambda until: wait_for(clock, empty, until), RetryPolicy(0.5, 3))
        end = clock.now()
    finally:
        stop.set()
    assert got is None and sends == 3
    gaps = [b - a for a, b in zip(sent, sent[1:], strict=False)]
    # Never resent early: at least one interval of clock time between sends (polling may overshoot a little).
    assert all(0.5 <= g < 1.0 for g in gaps), gaps
    assert 1.5 <= end - sent[0] < 3.0


def test_overall_deadline_stops_resending() -> None:
    clock = ManualClock(auto_advance=True)
    sent: list[float] = []
    waits: list[float] = []

    def wait(until_s: float) -> None:  # no answer ever comes: each wait runs to its end, on the clock alone
        waits.append(until_s)
        clock.sleep_until(until_s)

    deadline = clock.now() + 1.2
    got, sends = exchange(clock, lambda _a: sent.append(clock.now()), wait, RetryPolicy(0.5, 10), deadline)
    # Sends at 0, 0.5, 1.0; the third wait is cut to the deadline (1.2), not a full interval (1.5).
    assert got is None and sends == 3 and sent == [0.0, 0.5, 1.0]
    assert waits[-1] == deadline and clock.now() == deadline


def test_a_closed_source_ends_the_wait_at_once() -> None:
    clock = ManualClock(auto_advance=False)  # never advances: only is_closed can end the wait
    empty: queue.SimpleQueue[str] = queue.SimpleQueue()
    assert wait_for(clock, empty, math.inf, is_closed=lambda: True) is None


def test_policy_is_validated() -> None:
    with pytest.raises(ValueError, match="attempts >= 1"):
        RetryPolicy(0.5, 0)
