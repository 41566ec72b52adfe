"""When a vehicle measured a sample, on the ground station's clock.

A telemetry sample carries the vehicle's own time (``time_boot_ms``) and is
read by the ground station some time later. Stamping it with the time it was
*read* shifts it by however long it waited: the link's latency (small and
steady) plus any backlog (the receive thread not scheduled on a loaded
machine, then reading a burst). A backlogged sample compared with the
reference at read time looks like tracking error that the vehicle never had.

:class:`SampleClock` maps vehicle time to ground-station time with the
smallest offset ``received - vehicle`` seen over a recent window: the sample
that waited least is the best estimate of the latency plus the clocks'
offset (the window follows slow drift between the two clocks). The stamp is
kept inside ``[received - max_backdate_s, received]``: a sample is never
stamped after it arrived, and a lying timestamp (or a reboot that restarts
``time_boot_ms``) can move a stamp back by at most ``max_backdate_s``.
Offsets are learnt only from samples the caller trusts.
"""

from __future__ import annotations

import collections
import math


class SampleClock:
    """Vehicle time -> ground-station clock for one vehicle's samples (one thread: its receive thread).

    Args:
        max_backdate_s: how much earlier than its arrival a sample may be stamped [clock s].
        window_s: how long an offset counts towards the smallest [clock s, arrival time].
    """

    def __init__(self, max_backdate_s: float, window_s: float = 10.0) -> None:
        if not (max_backdate_s >= 0.0 and window_s > 0.0):
            raise ValueError(f"max_backdate_s must be >= 0 and window_s > 0, got {max_backdate_s}, {window_s}")
        self.max_backdate_s = max_backdate_s
        self.window_s = window_s
        #: (arrival [s], offset [s]) with increasing offsets: the front is the window's smallest.
        self._offsets: collections.deque[tuple[float, float]] = collections.deque()
        self._last_vehicle_s = -math.inf
        self._last_stamp_s = -math.inf
        #: How often a trusted sample's vehicle time ran backwards (a reboot) and the window restarted.
        self.restarts = 0

    @property
    def offset_s(self) -> float | None:
        """Current estimate of arrival minus vehicle time [s] (None before the first learnt sample)."""
        return self._offsets[0][1] if self._offsets else None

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
            if vehicle_s < self._last_vehicle_s - 1.0:  # its time ran backwards: the vehicle rebooted
                self._offsets.clear()
                self.restarts += 1
                self._last_vehicle_s = vehicle_s
            self._last_vehicle_s = max(self._last_vehicle_s, vehicle_s)
            self._learn(received_s, received_s - vehicle_s)
        offset = self.offset_s
        stamp = received_s if offset is None else vehicle_s + offset
        return self._monotonic(min(received_s, max(received_s - self.max_backdate_s, stamp)))

    def _learn(self, received_s: float, offset_s: float) -> None:
        q = self._offsets
        while q and q[-1][1] >= offset_s:
            q.pop()
        q.append((received_s, offset_s))
        while q[0][0] < received_s - self.window_s:
            q.popleft()

    def _monotonic(self, stamp_s: float) -> float:
        # Samples keep their order: an offset that shrank never stamps a sample before its predecessor.
        self._last_stamp_s = max(self._last_stamp_s, stamp_s)
        return self._last_stamp_s


__all__ = ["SampleClock"]
