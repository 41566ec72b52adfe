"""When a vehicle measured a sample, on the ground station's clock.

A telemetry sample carries the vehicle's own time (``time_boot_ms``) and is
read by the ground station some time later. Stamping it with the time it was
*read* shifts it by however long it waited: the link's latency (small and
steady) plus any backlog (the receive thread not scheduled on a loaded
machine, then reading a burst). A backlogged sample compared with the
reference at read time looks like tracking error that the vehicle never had.

:class:`SampleClock` maps vehicle time to ground-station time with the
smallest offset ``received - vehicle`` among the samples read in the last
``window_s``: the sample that waited least is the best estimate of the
latency plus the clocks' offset. A backlog shorter than the window is
corrected in full (a prompt sample read just before it is still in the
window). The window is short on purpose: a vehicle whose own clock runs
slow, such as a SITL build (ArduCopter starved of CPU: 0.95-1.02 of real time
over 5 s at load 5; PX4 SIH up to 23 % slow in one idle run), really measured its sample about
when it arrived, and the short window lets its growing offset through after
``window_s`` (error at most the dilation times the window). The stamp is
kept inside ``[received - max_backdate_s, received]``: a sample is never
stamped after it arrived, and a lying timestamp can move a stamp back by at
most ``max_backdate_s``, for one window. Offsets are learnt only from samples
the caller trusts.
"""

from __future__ import annotations

import collections
import math


class SampleClock:
    """Vehicle time -> ground-station clock for one vehicle's samples (one thread: its receive thread).

    Args:
        max_backdate_s: how much earlier than its arrival a sample may be stamped [clock s].
        window_s: how long a learnt offset counts [clock s, arrival time].
    """

    def __init__(self, max_backdate_s: float, window_s: float = 0.3) -> None:
        if not (max_backdate_s >= 0.0 and window_s > 0.0):
            raise ValueError(f"max_backdate_s must be >= 0 and window_s > 0, got {max_backdate_s}, {window_s}")
        self.max_backdate_s = max_backdate_s
        self.window_s = window_s
        #: (arrival [s], offset [s]) with increasing offsets: the front is the window's smallest.
        self._offsets: collections.deque[tuple[float, float]] = collections.deque()
        self._last_stamp_s = -math.inf

    def offset_s(self, at_s: float) -> float | None:
        """Arrival minus vehicle time [s] estimated at clock ``at_s`` (None without a learnt sample in the window)."""
        q = self._offsets
        while q and q[0][0] < at_s - self.window_s:
            q.popleft()
        return q[0][1] if q else None

    def stamp(self, vehicle_s: float, received_s: float, *, learn: bool = True) -> float:
        """Ground-station time [s, clock] at which the vehicle measured a sample.

        Args:
            vehicle_s: the sample's vehicle time [s] (time_boot_ms / 1000).
            received_s: when the ground station read it [s, clock].
            learn: whether the sample may teach the offset (a trusted sample).
        """
        if not math.isfinite(vehicle_s):
            return self._monotonic(received_s)
        if learn:
            offset = received_s - vehicle_s
            q = self._offsets
            while q and q[-1][1] >= offset:
                q.pop()
            q.append((received_s, offset))
        est = self.offset_s(received_s)
        stamp = received_s if est is None else vehicle_s + est
        return self._monotonic(min(received_s, max(received_s - self.max_backdate_s, stamp)))

    def _monotonic(self, stamp_s: float) -> float:
        # Samples keep their order: an offset that shrank never stamps a sample before its predecessor.
        self._last_stamp_s = max(self._last_stamp_s, stamp_s)
        return self._last_stamp_s


__all__ = ["SampleClock"]
