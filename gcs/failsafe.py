"""The failsafe policy: when an odd status counts, and how a landing is confirmed.

- :class:`StatusWatch`: a single odd HEARTBEAT (disarmed, another mode) or
  SYS_STATUS (battery low) proves nothing: a forged or corrupted packet looks
  the same. An abort needs the oddity *confirmed*: odd messages only, the
  first and the latest at least ``confirm_s`` apart (two heartbeat periods),
  with no normal one in between.
- :func:`land_vehicle`: a landing is confirmed, not assumed. The vehicle
  keeps its streamed hold until LAND is accepted (ACK, or a HEARTBEAT newer
  than the command in the land mode); LAND is re-sent while the vehicle is
  not in it, falling back to NAV_LAND and then the autopilot's RTL; once it
  reports being on the ground it is disarmed if the autopilot has not done
  so (a refused disarm is reported and retried, never ignored). The landing
  is confirmed only when a HEARTBEAT newer than the first landing command
  says disarmed and the vehicle is on the ground by telemetry newer than that
  command too (EXTENDED_SYS_STATE ON_GROUND; only without a fresh one, a still
  position near where it took off); the report quotes those messages.
  Otherwise, at the stated timeout, the report says where the vehicle is, in
  what mode, and whether it is armed.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from gcs.commanding import expect_armed, expect_mode, send_checked
from gcs.vehicle_state import VehicleMachine
from mavlink_bridge.clock import Clock
from mavlink_bridge.modes import FlightMode
from mavlink_bridge.telemetry import LandedState, TelemetrySnapshot


class StatusWatch:
    """Confirms an odd status over time (thread-safe; fed by the receive thread).

    Args:
        confirm_s: the first and latest odd message must be at least this far apart [clock s].
    """

    def __init__(self, confirm_s: float) -> None:
        self.confirm_s = confirm_s
        self._lock = threading.Lock()
        self._first_odd_s: float | None = None
        self._last_odd_s: float | None = None
        self._count = 0
        self._what = ""

    def observe(self, odd: bool, received_s: float, what: str = "") -> None:
        """One message: odd (with what was odd about it) or normal."""
        with self._lock:
            if not odd:
                self._first_odd_s = self._last_odd_s = None
                self._count = 0
                self._what = ""
                return
            if self._first_odd_s is None:
                self._first_odd_s = received_s
            self._last_odd_s = received_s
            self._count += 1
            self._what = what

    def reset(self) -> None:
        """Forget everything (e.g. after a mode command the oddity is expected)."""
        self.observe(False, 0.0)

    def confirmed(self) -> str:
        """What is odd, once confirmed ('' otherwise)."""
        with self._lock:
            if self._first_odd_s is None or self._last_odd_s is None or self._count < 2:
                return ""
            if self._last_odd_s - self._first_odd_s < self.confirm_s:
                return ""
            return self._what

    @property
    def suspect(self) -> str:
        """What is odd so far, not yet confirmed ('' when nothing is)."""
        with self._lock:
            return self._what


@dataclass(frozen=True)
class LandingReport:
    """How one vehicle's landing ended.

    Attributes:
        vehicle: its name.
        confirmed: a HEARTBEAT newer than the landing command said disarmed, on the ground.
        position_enu_m: its last reported position [m; scenario ENU] (None if never).
        mode: the mode it last reported.
        armed: the armed flag it last reported (None if never).
        detail: what happened, in words (the reason when not confirmed).
    """

    vehicle: str
    confirmed: bool
    position_enu_m: tuple[float, float, float] | None
    mode: str
    armed: bool | None
    detail: str

    def describe(self) -> str:
        """One line for the operator."""
        where = ("at (" + ", ".join(f"{x:.2f}" for x in self.position_enu_m) + ") m"
                 if self.position_enu_m is not None else "position unknown")
        if self.confirmed:
            proof = self.detail.removeprefix("landed and disarmed").removeprefix(": ")
            return f"{self.vehicle}: landed and disarmed {where}" + (f" ({proof})" if proof else "")
        armed = "armed" if self.armed else ("disarmed" if self.armed is not None else "armed state unknown")
        return f"{self.vehicle}: NOT confirmed landed and disarmed: {where}, mode {self.mode or '?'}, {armed} ({self.detail})"


@dataclass(frozen=True)
class LandingPolicy:
    """Timing of a confirmed landing [clock s].

    Attributes:
        timeout_s: give up confirming after this long.
        resend_s: re-send LAND this often while the vehicle is not in its land mode.
        fallback_after: failed LAND rounds before NAV_LAND, then RTL, are tried.
        disarm_after_s: on the ground and still armed this long: disarm it.
        ground_tolerance_m: "on the ground" without EXTENDED_SYS_STATE: this close to where it took off [m].
        link_timeout_s: a telemetry field older than this does not count.
    """

    timeout_s: float = 45.0
    resend_s: float = 2.0
    fallback_after: int = 2
    disarm_after_s: float = 3.0
    ground_tolerance_m: float = 0.25
    link_timeout_s: float = 1.5


def landed_state_on_ground(snap: TelemetrySnapshot, since_s: float, fresh_s: float) -> bool | None:
    """EXTENDED_SYS_STATE's word on being on the ground: whether a report received after ``since_s``
    [clock s] and fresher than ``fresh_s`` says ON_GROUND; None without such a report."""
    ls = snap.landed_state
    if ls is None or ls.received_s <= since_s or not snap.is_fresh("landed_state", fresh_s):
        return None
    return ls.value is LandedState.ON_GROUND


def _ground_evidence(m: VehicleMachine, policy: LandingPolicy, since_s: float) -> str:
    """Why ``m`` counts as on the ground, from telemetry received after ``since_s`` [clock s]
    ('' when it does not): EXTENDED_SYS_STATE ON_GROUND, or, only without a fresh
    EXTENDED_SYS_STATE, a still LOCAL_POSITION_NED near where it took off."""
    snap = m.link.telemetry()
    on_ground = landed_state_on_ground(snap, since_s, policy.link_timeout_s)
    if on_ground is not None:
        if not on_ground:
            return ""
        assert snap.landed_state is not None
        return f"EXTENDED_SYS_STATE {snap.landed_state.received_s - since_s:.2f} s after it: landed_state ON_GROUND"
    lp = snap.local_position
    if lp is None or lp.received_s <= since_s or not snap.is_fresh("local_position", policy.link_timeout_s):
        return ""
    pos, vel = lp.value.to_scenario(m.frame)
    height, speed = float(pos[2] - m.ground_enu_m[2]), float(np.linalg.norm(vel))
    if not (height < policy.ground_tolerance_m and speed < 0.2):
        return ""
    return (f"LOCAL_POSITION_NED {lp.received_s - since_s:.2f} s after it: {height:+.2f} m from its take-off "
            f"ground at {speed:.2f} m/s (no fresh EXTENDED_SYS_STATE)")


def _on_ground(m: VehicleMachine, policy: LandingPolicy, since_s: float) -> bool:
    return bool(_ground_evidence(m, policy, since_s))


def land_vehicle(
    m: VehicleMachine,
    clock: Clock,
    policy: LandingPolicy,
    event: Callable[[str, str], None],
    stop: threading.Event | None = None,
) -> LandingReport:
    """Land ``m`` and confirm it (runs on its own thread; see the module docstring).

    ``event(text, level)`` tells the operator; ``stop`` set ends the wait early
    (the report then says so). One loop on purpose (about 70 lines): the
    confirmation, the (re-)sending of LAND with its fallbacks and the ground
    station's disarm share the wait's state (first command time, acceptance,
    time on the ground) and are judged on the same telemetry snapshot each
    0.1 s tick; split, a reader would have to follow that state across calls.
    """
    link = m.link
    start = clock.now()
    deadline = start + policy.timeout_s
    land_name = ""
    accepted_s: float | None = None
    next_send = start
    rounds = 0
    on_ground_since: float | None = None
    next_disarm = start
    disarm_refusals = 0
    detail = f"not confirmed within {policy.timeout_s:g} s"
    first_sent_s: float | None = None  # only telemetry newer than the first landing command proves a landing
    while clock.now() < deadline:
        if stop is not None and stop.is_set():
            detail = "stopped waiting (operator)"
            break
        snap = link.telemetry()
        st = snap.status
        since = first_sent_s if first_sent_s is not None else start
        fresh_status = st is not None and st.received_s > since and snap.is_fresh("status", policy.link_timeout_s)
        if first_sent_s is not None and fresh_status and st is not None and not st.value.armed:
            ground = _ground_evidence(m, policy, first_sent_s)
            if ground:
                return _report(m, True, f"landed and disarmed: HEARTBEAT {st.received_s - first_sent_s:.2f} s after "
                                        f"the first landing command: disarmed, mode {st.value.mode_name}; {ground}")
        now = clock.now()
        in_land_mode = fresh_status and st is not None and bool(land_name) and st.value.mode_name == land_name
        if not land_name or not in_land_mode:
            if accepted_s is not None and fresh_status and not in_land_mode and st is not None and st.value.armed \
                    and now - accepted_s > policy.resend_s and not _on_ground(m, policy, since):
                event(f"{m.name}: left its land mode (now {st.value.mode_name}); LAND again", "WARN")
                accepted_s = None
            if accepted_s is None and now >= next_send:
                if first_sent_s is None:
                    first_sent_s = clock.now()
                how, ok = _send_land(m, clock, policy, rounds, event)
                rounds += 1
                next_send = clock.now() + policy.resend_s
                if ok:
                    accepted_s = clock.now()
                    land_name = how
                    with m.lock:
                        m.send_targets = False  # the autopilot lands it; no more position targets
        if _on_ground(m, policy, since) and fresh_status and st is not None and st.value.armed:
            if on_ground_since is None:
                on_ground_since = now
            if now - on_ground_since >= policy.disarm_after_s and now >= next_disarm:
                res = send_checked(link, clock, link.disarm, expect_armed(False), confirm_s=1.5)
                next_disarm = clock.now() + policy.resend_s
                if res.ok:
                    event(f"{m.name}: on the ground and disarmed by the ground station"
                          + (f" ({res.note})" if res.note else ""), "INFO")
                else:
                    disarm_refusals += 1
                    event(f"{m.name}: on the ground but the disarm was refused ({res.error}); "
                          f"trying again ({disarm_refusals})", "ERROR")
                    detail = f"disarm refused {disarm_refusals} time(s): {res.error}"
        else:
            on_ground_since = None
        clock.sleep_until(clock.now() + 0.1)
    if accepted_s is None and "disarm" not in detail and "operator" not in detail:
        detail = f"LAND never accepted in {rounds} round(s) over {policy.timeout_s:g} s"
    return _report(m, False, detail)


def _send_land(m: VehicleMachine, clock: Clock, policy: LandingPolicy, rounds: int,
               event: Callable[[str, str], None]) -> tuple[str, bool]:
    """One round of landing commands: LAND mode, then (after ``fallback_after`` rounds) NAV_LAND, then RTL.

    Returns (the mode name the vehicle will report, accepted).
    """
    link = m.link
    tries: list[tuple[str, FlightMode, Callable[[], object]]] = [("LAND", FlightMode.LAND, lambda: link.set_mode(FlightMode.LAND))]
    if rounds >= policy.fallback_after:
        tries.append(("NAV_LAND", FlightMode.LAND, link.land))
    if rounds >= policy.fallback_after + 1:
        tries.append(("RTL", FlightMode.RTL, lambda: link.set_mode(FlightMode.RTL)))
    errors: list[str] = []
    for what, mode, fn in tries:
        expect = expect_mode(link, mode)
        res = send_checked(link, clock, fn, expect, confirm_s=1.0)  # type: ignore[arg-type]
        if res.ok:
            note = f" ({res.note})" if res.note else ""
            event(f"{m.name}: {what} accepted{note}", "INFO")
            return expect.what.removeprefix("mode "), True
        errors.append(f"{what}: {res.error}")
    event(f"{m.name}: landing command refused ({'; '.join(errors)}); the vehicle keeps its hold, retrying", "ERROR")
    return "", False


def _report(m: VehicleMachine, confirmed: bool, detail: str) -> LandingReport:
    snap = m.link.telemetry()
    pos: tuple[float, float, float] | None = None
    if snap.local_position is not None:
        p, _ = snap.local_position.value.to_scenario(m.frame)
        if np.all(np.isfinite(p)):
            pos = (float(p[0]), float(p[1]), float(p[2]))
    st = snap.status.value if snap.status is not None else None
    return LandingReport(m.name, confirmed, pos, st.mode_name if st else "", st.armed if st else None, detail)


def heartbeat_confirm_s(period_s: float) -> float:
    """Two heartbeat periods [s]: how long an odd status must last before an abort."""
    return 2.0 * (period_s if math.isfinite(period_s) and period_s > 0 else 1.0)


__all__ = ["LandingPolicy", "LandingReport", "StatusWatch", "heartbeat_confirm_s", "land_vehicle"]
