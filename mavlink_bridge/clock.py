"""Injected monotonic clocks, so the same loops run in real time or faster.

Loops take a :class:`Clock` and keep fixed deadlines
(``deadline += period; clock.sleep_until(deadline)``), never ``sleep(dt)``.
"""

from __future__ import annotations

import threading
import time
from typing import Protocol


class Clock(Protocol):
    """A monotonic time source [s] that can wait for a deadline."""

    def now(self) -> float:
        """Current time [s]; never decreases."""
        ...

    def sleep_until(self, deadline_s: float) -> None:
        """Block until ``now() >= deadline_s`` (return at once if already past)."""
        ...


class MonotonicClock:
    """Wall-clock monotonic time, optionally running ``speed`` times faster.

    With ``speed=1`` this is real time (use it whenever an external MAVLink
    client is attached). ``speed>1`` scales every duration, which keeps
    multi-threaded loops consistent with each other.
    """

    def __init__(self, speed: float = 1.0) -> None:
        if not speed > 0:
            raise ValueError(f"clock speed must be positive, got {speed}")
        self.speed = speed
        self._t0 = time.monotonic()

    def now(self) -> float:
        return (time.monotonic() - self._t0) * self.speed

    def sleep_until(self, deadline_s: float) -> None:
        while True:
            remaining = (deadline_s - self.now()) / self.speed
            if remaining <= 0:
                return
            # Sleep most of the way, then spin briefly: time.sleep overshoots ~0.1 ms.
            if remaining > 0.002:
                time.sleep(remaining - 0.001)
            else:
                time.sleep(0)


class ManualClock:
    """A clock that only moves when told to: deterministic tests.

    ``sleep_until`` advances time itself when called from the single thread
    that drives a test; with ``auto_advance=False`` it instead waits until
    another thread calls :meth:`advance`.
    """

    def __init__(self, start_s: float = 0.0, auto_advance: bool = True) -> None:
        self._now = start_s
        self._auto = auto_advance
        self._cond = threading.Condition()

    def now(self) -> float:
        with self._cond:
            return self._now

    def advance(self, dt_s: float) -> None:
        """Move time forward by ``dt_s`` [s] and wake every sleeper."""
        if dt_s < 0:
            raise ValueError("a monotonic clock cannot go back")
        with self._cond:
            self._now += dt_s
            self._cond.notify_all()

    def sleep_until(self, deadline_s: float) -> None:
        with self._cond:
            if self._auto:
                self._now = max(self._now, deadline_s)
                self._cond.notify_all()
                return
            while self._now < deadline_s:
                self._cond.wait(timeout=1.0)
