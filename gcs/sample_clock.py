"""When a vehicle measured a sample, on the ground station's clock.

A telemetry sample carries the vehicle's own time (``time_boot_ms``) and is
read by the ground station some time later. Stamping it with the time it was
*read* shifts it by however long it waited: the link's latency (small and
steady) plus any backlog (the receive thread not scheduled on a loaded
machine, then reading a burst). A backlogged sample compared with the
reference at read time looks like tracking error that the vehicle never had.

:class:`SampleClock` maps vehicle time to ground-station time with the
lower envelope of the offsets ``received - vehicle`` seen so far, each
allowed to grow at ``drift_rate`` seconds per second since it arrived: the
sample that waited least is the best estimate of the latency plus the
clocks' offset, and the allowed growth follows a vehicle clock that runs
slower than ours (a SITL build starved of CPU runs late by a few per cent;
a faster one lowers the envelope by itself). A backlog of ``B`` seconds is
corrected by ``(1 - drift_rate) B``. The stamp is kept inside
``[received - max_backdate_s, received]``: a sample is never stamped after
it arrived, and a lying timestamp can move a stamp back by at most
``max_backdate_s``. Offsets are learnt only from samples the caller trusts;
a trusted sample whose vehicle time runs backwards (a reboot restarts
``time_boot_ms``) restarts the estimate.
"""

from __future__ import annotations

import math


class SampleClock:
    """Vehicle time -> ground-station clock for one vehicle's samples (one thread: its receive thread).

    Args:
        max_backdate_s: how much earlier than its arrival a sample may be stamped [clock s].
        drift_rate: how fast a learnt offset may grow [s per clock s]: the largest rate at which
            the vehicle's clock is expected to fall behind ours.
    """

    def __init__(self, max_backdate_s: float, drift_rate: float = 0.1) -> None:
        if not (max_backdate_s >= 0.0 and 0.0 < drift_rate < 1.0):
            raise ValueError(f"max_backdate_s must be >= 0 and 0 < drift_rate < 1, got {max_backdate_s}, {drift_rate}")
        self.max_backdate_s = max_backdate_s
        self.drift_rate = drift_rate
        #: min over learnt samples of (offset - drift_rate * arrival) [s]; the envelope at t adds drift_rate * t.
        self._envelope = math.inf
        self._last_vehicle_s = -math.inf
        self._last_stamp_s = -math.inf
        #: How often a trusted sample's vehicle time ran backwards (a reboot) and the estimate restarted.
        self.restarts = 0

    def offset_s(self, at_s: float) -> float | None:
        """The estimate of arrival minus vehicle time [s] at clock ``at_s`` (None before the first learnt sample)."""
        return self._envelope + self.drift_rate * at_s if math.isfinite(self._envelope) else None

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
                self._envelope = math.inf
                self.restarts += 1
                self._last_vehicle_s = vehicle_s
            self._last_vehicle_s = max(self._last_vehicle_s, vehicle_s)
            self._envelope = min(self._envelope, (received_s - vehicle_s) - self.drift_rate * received_s)
        offset = self.offset_s(received_s)
        stamp = received_s if offset is None else vehicle_s + offset
        return self._monotonic(min(received_s, max(received_s - self.max_backdate_s, stamp)))

    def _monotonic(self, stamp_s: float) -> float:
        # Samples keep their order: an offset that shrank never stamps a sample before its predecessor.
        self._last_stamp_s = max(self._last_stamp_s, stamp_s)
        return self._last_stamp_s


__all__ = ["SampleClock"]
