"""The command sender: COMMAND_LONG with retries and ACK matching, on the injected clock.

MAVSDK's contract: a COMMAND_LONG is resent (with ``confirmation``
incremented) every ``retry_interval_s`` until a COMMAND_ACK arrives, at most
``attempts`` times; IN_PROGRESS acks stop the resending and extend the wait
up to ``in_progress_timeout_s``. The outcome is a :class:`CommandResult`
(never an exception for a refused command; :meth:`CommandResult.raise_for_status`
turns it into a :class:`CommandError`). One command id may be in flight at a
time per link. Shared by every service that commands the vehicle
(:mod:`mavlink_bridge.action`, the telemetry rates, ...).
"""

from __future__ import annotations

import dataclasses
import enum
import queue
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from mavlink_bridge.clock import Clock
from mavlink_bridge.connection import LinkError
from mavlink_bridge.retry import RetryPolicy, exchange, wait_for


class CommandStatus(enum.Enum):
    """Outcome of a command: the MAV_RESULT values, plus TIMEOUT (no ack at all)."""

    ACCEPTED = mavlink2.MAV_RESULT_ACCEPTED
    TEMPORARILY_REJECTED = mavlink2.MAV_RESULT_TEMPORARILY_REJECTED
    DENIED = mavlink2.MAV_RESULT_DENIED
    UNSUPPORTED = mavlink2.MAV_RESULT_UNSUPPORTED
    FAILED = mavlink2.MAV_RESULT_FAILED
    IN_PROGRESS = mavlink2.MAV_RESULT_IN_PROGRESS
    CANCELLED = 6  # MAV_RESULT_CANCELLED: newer than the common.xml this pymavlink carries
    COMMAND_LONG_ONLY = mavlink2.MAV_RESULT_COMMAND_LONG_ONLY
    COMMAND_INT_ONLY = mavlink2.MAV_RESULT_COMMAND_INT_ONLY
    TIMEOUT = -1

    @classmethod
    def from_mav_result(cls, result: int) -> CommandStatus:
        """The status for a COMMAND_ACK.result (unknown values count as FAILED)."""
        try:
            return cls(result)
        except ValueError:
            return cls.FAILED


@dataclass(frozen=True)
class CommandResult:
    """What happened to one command.

    Attributes:
        command: the MAV_CMD id.
        status: the final status (TIMEOUT when no final ack came in time).
        attempts: how many times it was sent.
        elapsed_s: from the first send to the outcome [s, injected clock].
        progress: last IN_PROGRESS percentage reported, if any.
        result_param2: the ack's result_param2 (autopilot-specific detail).
        vehicle: the link's name, for messages.
        texts: STATUSTEXTs the vehicle sent while the command was pending
            (and shortly after a refusal): the autopilot's own reason.
    """

    command: int
    status: CommandStatus
    attempts: int
    elapsed_s: float
    progress: int | None = None
    result_param2: int = 0
    vehicle: str = ""
    texts: tuple[str, ...] = ()

    @property
    def reason(self) -> str:
        """The autopilot's own words for the outcome (its STATUSTEXTs joined), or ''."""
        return "; ".join(dict.fromkeys(self.texts))

    def describe(self) -> str:
        """``status after N attempt(s)`` plus the autopilot's STATUSTEXT when it sent one."""
        why = f': "{self.reason}"' if self.texts else ""
        return f"{self.status.name.lower()} after {self.attempts} attempt(s){why}"

    @property
    def ok(self) -> bool:
        """Whether the vehicle accepted the command."""
        return self.status is CommandStatus.ACCEPTED

    def raise_for_status(self) -> CommandResult:
        """Return self if accepted, else raise :class:`CommandError`."""
        if not self.ok:
            raise CommandError(self)
        return self


class CommandError(LinkError):
    """A command was not accepted; ``result`` says how."""

    def __init__(self, result: CommandResult) -> None:
        why = f' ("{result.reason}")' if result.texts else ""
        super().__init__(
            f"{result.vehicle}: command {result.command} {result.status.name} "
            f"after {result.attempts} attempt(s), {result.elapsed_s:.2f} s{why}"
        )
        self.result = result


@dataclass(frozen=True)
class CommandPolicy:
    """Retry and timeout policy (MAVSDK's: 4 sends 0.5 s apart, then give up).

    Attributes:
        retry_interval_s: wait for an ack before resending [s].
        attempts: total sends before TIMEOUT.
        in_progress_timeout_s: how long an IN_PROGRESS command may take [s].
    """

    retry_interval_s: float = 0.5
    attempts: int = 4
    in_progress_timeout_s: float = 10.0


class CommandSender:
    """Sends COMMAND_LONGs to one vehicle and matches their COMMAND_ACKs.

    Args:
        sink: where messages go (anything with ``send_message``; the link).
        mav_module: the dialect module, for building messages.
        clock: the injected clock (timeouts).
        address: ``() -> (target_system or None, target_component, our source_system)``.
        name: the vehicle, for messages.
        policy: default retry policy.
        texts_since: the vehicle's STATUSTEXTs received since a clock time (refusal reasons).
        is_closed: whether the link closed (waits end at once).
    """

    def __init__(self, sink: Any, mav_module: Any, clock: Clock, address: Callable[[], tuple[int | None, int, int]],
                 name: str, policy: CommandPolicy, texts_since: Callable[[float], list[str]],
                 is_closed: Callable[[], bool]) -> None:
        self._sink = sink
        self._mod = mav_module
        self._clock = clock
        self._address = address
        self.name = name
        self.policy = policy
        self._texts_since = texts_since
        self._is_closed = is_closed
        self._pending_lock = threading.Lock()
        self._pending: dict[int, queue.SimpleQueue[Any]] = {}

    def on_ack(self, msg: Any) -> None:
        """Route a COMMAND_ACK to the command waiting for it (the receive thread calls this)."""
        if msg.target_system not in (0, self._address()[2]):
            return
        with self._pending_lock:
            pending = self._pending.get(msg.command)
        if pending is not None:
            pending.put(msg)

    def command_long(self, command: int, params: Sequence[float] = (), *,
                     policy: CommandPolicy | None = None) -> CommandResult:
        """Send COMMAND_LONG ``command`` with up to 7 params (missing ones 0) and wait for its ack.

        Blocks the calling thread (not the service thread) for at most
        ``attempts * retry_interval_s`` (+ the in-progress time) [clock s].
        """
        if len(params) > 7:
            raise ValueError(f"COMMAND_LONG takes at most 7 params, got {len(params)}")
        target, component, _ = self._address()
        if target is None:
            raise LinkError(f"{self.name}: no target system yet (call wait_heartbeat first)")
        pol = policy or self.policy
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        acks: queue.SimpleQueue[Any] = queue.SimpleQueue()
        with self._pending_lock:
            if command in self._pending:
                raise LinkError(f"{self.name}: command {command} is already waiting for its ack")
            self._pending[command] = acks
        start = self._clock.now()
        try:
            def send(confirmation: int) -> None:
                self._sink.send_message(self._mod.MAVLink_command_long_message(
                    target, component, command, confirmation, *p))

            def wait(until_s: float) -> Any:
                return wait_for(self._clock, acks, until_s, self._is_closed)

            ack, attempts = exchange(self._clock, send, wait, RetryPolicy(pol.retry_interval_s, pol.attempts))
            progress: int | None = None
            in_progress_until = self._clock.now() + pol.in_progress_timeout_s
            while ack is not None and CommandStatus.from_mav_result(ack.result) is CommandStatus.IN_PROGRESS:
                progress = int(ack.progress)
                ack = wait(in_progress_until)
            if ack is None:
                return CommandResult(command, CommandStatus.TIMEOUT, attempts, self._clock.now() - start,
                                     progress, 0, self.name)
            res = CommandResult(command, CommandStatus.from_mav_result(ack.result), attempts,
                                self._clock.now() - start, progress, int(ack.result_param2), self.name)
            return self._with_texts(res, start)
        finally:
            with self._pending_lock:
                self._pending.pop(command, None)

    def _with_texts(self, res: CommandResult, since_s: float, wait_s: float = 0.3) -> CommandResult:
        """Attach the STATUSTEXTs that came with a refusal (they may trail the ACK by a few ms)."""
        if res.ok:
            return res
        deadline = self._clock.now() + wait_s
        texts = self._texts_since(since_s)
        while not texts and self._clock.now() < deadline and not self._is_closed():
            time.sleep(0.01)
            texts = self._texts_since(since_s)
        return dataclasses.replace(res, texts=tuple(texts)) if texts else res
