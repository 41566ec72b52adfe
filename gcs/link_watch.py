"""When a vehicle's silence means a lost link: silence counted only while the ground station listened.

A vehicle's link is lost when no LOCAL_POSITION_NED has come from it for
``timeout_s``. The age of its latest sample alone does not prove that: the
age also grows while the ground station itself is not running (its process
not scheduled on a loaded machine, a long garbage collection), and during
such a stall nothing is read whether the vehicle talks or not; the samples
it sent wait in the socket and arrive in a burst afterwards.

:class:`LinkWatch` therefore counts silence on the monitor's ticks: each tick
adds the time since the previous one, but never more than ``credit_periods``
monitor periods (a tick that comes late was late because the ground station
was stalled). A sample received since the previous tick restarts the count.
On a machine that runs the monitor on time this is the plain age of the
latest sample, so a real blackout is "link lost" after ``timeout_s``.

A tick may also learn that datagrams wait unread in the link's socket (the
receive thread, not the vehicle, is behind): such a tick counts no silence,
for at most ``timeout_s`` per silent spell, so a sender that keeps the
socket busy without positions still loses the link, one timeout later.
"""

from __future__ import annotations

import math


class LinkWatch:
    """Silence of one vehicle's position stream, counted while the ground station ran (monitor thread only).

    Args:
        timeout_s: silence after which the link is lost [clock s].
        period_s: the monitor's tick period [clock s].
        credit_periods: at most this many periods of silence are counted per tick.
    """

    def __init__(self, timeout_s: float, period_s: float, credit_periods: float = 2.0) -> None:
        self.timeout_s = timeout_s
        self.credit_s = credit_periods * period_s
        self._silence_s = 0.0
        self._backlog_excused_s = 0.0
        self._heard_s = -math.inf
        self._tick_s: float | None = None
        #: Clock seconds of silence not counted because the monitor itself ran late, or the
        #: receive thread had not read what waited in the socket.
        self.discounted_s = 0.0

    @property
    def silence_s(self) -> float:
        """Silence counted so far [clock s]."""
        return self._silence_s

    @property
    def lost(self) -> bool:
        """Whether the counted silence is beyond ``timeout_s``."""
        return self._silence_s > self.timeout_s

    def tick(self, now_s: float, heard_s: float, backlog: bool = False) -> float:
        """One monitor tick at clock ``now_s``; ``heard_s``: clock time the latest sample was
        received (-inf: none yet); ``backlog``: datagrams wait unread in the link's socket.
        Returns the silence counted so far [clock s]."""
        previous, self._tick_s = self._tick_s, now_s
        if heard_s > self._heard_s:
            self._heard_s = heard_s
            self._silence_s = min(max(0.0, now_s - heard_s), self.credit_s)
            self._backlog_excused_s = 0.0
        elif previous is not None:
            elapsed = max(0.0, now_s - previous)
            counted = min(elapsed, self.credit_s)
            if backlog and self._backlog_excused_s + counted <= self.timeout_s:
                self._backlog_excused_s += counted  # the reader is behind, not the vehicle
                self.discounted_s += elapsed
                return self._silence_s
            self.discounted_s += elapsed - counted
            self._silence_s += counted
        return self._silence_s


__all__ = ["LinkWatch"]
