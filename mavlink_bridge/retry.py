"""The one retry engine: send, wait for the answer on the injected clock, send again.

Every request/answer exchange of the bridge (COMMAND_LONG -> COMMAND_ACK,
PARAM_REQUEST_READ -> PARAM_VALUE, each mission-protocol step) follows the
same contract: send, wait up to ``interval_s`` for an answer, resend, at
most ``attempts`` sends, never past an overall deadline. All waits are on the
injected :class:`~mavlink_bridge.clock.Clock`, so a sped-up clock shortens
them consistently with the rest of the ground station; the clock must
advance on its own (a real or scaled MonotonicClock, or a ManualClock driven
by another thread), as answers are polled in short real-time slices.
"""

from __future__ import annotations

import math
import queue
from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeVar

from mavlink_bridge.clock import Clock

T = TypeVar("T")

#: Real-time slice of one poll [s]: short enough for a fast clock, long enough to cost nothing.
POLL_SLICE_S = 0.005


@dataclass(frozen=True)
class RetryPolicy:
    """How often to send and how long to wait for each answer.

    Attributes:
        interval_s: wait for an answer before sending again [s, injected clock].
        attempts: total sends before giving up (>= 1).
    """

    interval_s: float
    attempts: int

    def __post_init__(self) -> None:
        if self.attempts < 1 or not self.interval_s > 0:
            raise ValueError(f"a retry policy needs attempts >= 1 and interval_s > 0, got {self}")


def wait_for(clock: Clock, answers: queue.Queue[T] | queue.SimpleQueue[T], until_s: float,
             is_closed: Callable[[], bool] = lambda: False) -> T | None:
    """The next item of ``answers``, or None once ``clock.now() >= until_s`` (or the source closed)."""
    while True:
        try:
            return answers.get(timeout=POLL_SLICE_S)
        except queue.Empty:
            pass
        if clock.now() >= until_s or is_closed():
            try:
                return answers.get_nowait()
            except queue.Empty:
                return None


def exchange(clock: Clock, send: Callable[[int], None], wait: Callable[[float], T | None],
             policy: RetryPolicy, deadline_s: float = math.inf) -> tuple[T | None, int]:
    """Send (``send(attempt)``, attempt 0, 1, ...) until ``wait(until_s)`` returns an answer.

    Each wait ends at ``now + policy.interval_s`` or ``deadline_s``, whichever
    is first; after ``policy.attempts`` sends, or at the deadline, gives up.

    Returns:
        (the answer or None, the number of sends).
    """
    sends = 0
    while sends < policy.attempts:
        send(sends)
        sends += 1
        answer = wait(min(clock.now() + policy.interval_s, deadline_s))
        if answer is not None:
            return answer, sends
        if clock.now() >= deadline_s:
            break
    return None, sends
