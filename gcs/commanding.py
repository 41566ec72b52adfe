"""Commands cross-checked against telemetry: what the vehicle *did* decides, not only its ACK.

A COMMAND_ACK can be lost on a lossy link while the vehicle obeyed (armed,
switched mode); a retried command can come back refused because the first
one already took effect. Either way the ground station would abort a good
flight on its own bookkeeping. So a command that was not ACCEPTED is
resolved by the telemetry that follows it: the HEARTBEAT (armed flag, mode)
or EXTENDED_SYS_STATE (landed state) received *after the command was first
sent* (never an older one) within ``confirm_s``. The opposite holds too: an
ACCEPTED disarm whose HEARTBEATs keep saying "armed" is not believed (the
landing supervisor checks the vehicle's state, never the ACK alone).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

from mavlink_bridge.autopilots import mode_request
from mavlink_bridge.clock import Clock
from mavlink_bridge.link import CommandResult, LinkError, VehicleLink
from mavlink_bridge.modes import FlightMode, UnsupportedModeError
from mavlink_bridge.telemetry import LandedState, TelemetrySnapshot


@dataclass(frozen=True)
class Expectation:
    """What the telemetry shows once a command took effect.

    Attributes:
        what: in words, e.g. ``armed`` or ``mode AUTO.LAND``.
        field: the stamped telemetry field that must be newer than the command.
        holds: whether the snapshot shows it.
    """

    what: str
    field: str
    holds: Callable[[TelemetrySnapshot], bool]


def expect_armed(armed: bool) -> Expectation:
    """HEARTBEAT armed flag equal to ``armed``."""
    return Expectation("armed" if armed else "disarmed", "status",
                       lambda s: s.status is not None and s.status.value.armed == armed)


def expect_mode(link: VehicleLink, mode: FlightMode) -> Expectation:
    """HEARTBEAT mode equal to ``mode`` on this vehicle's autopilot."""
    snap = link.telemetry()
    ap = snap.status.value.autopilot if snap.status is not None else None
    try:
        name = mode_request(ap, mode).name if ap is not None else ""
    except UnsupportedModeError:
        name = ""
    return Expectation(f"mode {name or mode.value}", "status",
                       lambda s: bool(name) and s.status is not None and s.status.value.mode_name == name)


def expect_landed_state(*states: LandedState) -> Expectation:
    """EXTENDED_SYS_STATE landed state in ``states``."""
    return Expectation("landed state " + "/".join(s.name for s in states), "landed_state",
                       lambda s: s.landed_state is not None and s.landed_state.value in states)


@dataclass(frozen=True)
class CheckedCommand:
    """The outcome of a command resolved against telemetry.

    Attributes:
        ok: the vehicle did it (ACK ACCEPTED, or telemetry newer than the command shows it).
        result: the link's result (None when the link raised).
        note: how it was resolved, in words ('' for a plain ACCEPTED).
        error: why it failed ('' when ok).
    """

    ok: bool
    result: CommandResult | None
    note: str = ""
    error: str = ""


def shown_since(snap: TelemetrySnapshot, expect: Expectation, since_s: float) -> bool:
    """Whether ``snap`` shows ``expect`` in a message received after ``since_s`` (clock s)."""
    item = getattr(snap, expect.field)
    return item is not None and item.received_s > since_s and expect.holds(snap)


def send_checked(
    link: VehicleLink,
    clock: Clock,
    fn: Callable[[], CommandResult],
    expect: Expectation,
    *,
    confirm_s: float = 2.5,
) -> CheckedCommand:
    """Send a command with ``fn``; a missing or refused ACK is resolved by newer telemetry.

    Blocks for the command's own retries plus at most ``confirm_s`` clock
    seconds of waiting for a HEARTBEAT / EXTENDED_SYS_STATE after a non-ACCEPTED result.
    """
    sent_s = clock.now()
    try:
        res: CommandResult | None = fn()
        failure = "" if res is not None and res.ok else (res.describe() if res is not None else "no result")
    except (LinkError, UnsupportedModeError, OSError) as exc:
        res, failure = None, str(exc)
    if res is not None and res.ok:
        return CheckedCommand(True, res)
    deadline = clock.now() + confirm_s
    while True:
        snap = link.telemetry()
        if shown_since(snap, expect, sent_s):
            item = getattr(snap, expect.field)
            return CheckedCommand(
                True, res,
                note=f"ACK {failure}, but the vehicle reports {expect.what} ({expect.field} "
                     f"{item.received_s - sent_s:.2f} s after the command)",
            )
        if clock.now() >= deadline:
            return CheckedCommand(False, res, error=failure)
        clock.sleep_until(min(deadline, clock.now() + 0.05))
        time.sleep(0)  # let the receive thread run on a manual clock


__all__ = [
    "CheckedCommand",
    "Expectation",
    "expect_armed",
    "expect_landed_state",
    "expect_mode",
    "send_checked",
    "shown_since",
]
