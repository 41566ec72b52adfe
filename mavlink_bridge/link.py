"""One MAVLink 2 link per vehicle: heartbeats, telemetry, commands, signing.

``VehicleLink(connection, clock=...)`` opens any pymavlink connection string
(``udpin:0.0.0.0:14540``, ``udpout:127.0.0.1:14540``, ``tcp:host:5760``, a
serial device path). pymavlink is used only as a transport: the link parses
and packs with its own explicitly imported MAVLink 2 dialect
(``pymavlink.dialects.v20.common`` or ``.ardupilotmega``), so no global
dialect is selected and the wire protocol never "auto-switches".
``pymavlink.mavutil`` is imported when the first link opens, not at import.

Lifecycle::

    link = VehicleLink("udpin:0.0.0.0:14540", clock=MonotonicClock())
    link.start()                       # receive thread + our 1 Hz GCS heartbeat
    status = link.wait_heartbeat(5.0)  # HeartbeatTimeout if nothing comes
    link.arm(); link.set_mode(FlightMode.OFFBOARD)   # CommandResult each
    snap = link.telemetry()            # latest values and their age
    link.close()

Commands follow MAVSDK's contract: a COMMAND_LONG is resent (with
``confirmation`` incremented) every ``retry_interval_s`` until a COMMAND_ACK
arrives, at most ``attempts`` times; IN_PROGRESS acks stop the resending and
extend the wait up to ``in_progress_timeout_s``. The outcome is a
:class:`CommandResult` (never an exception for a refused command; call
:meth:`CommandResult.raise_for_status` to turn it into a
:class:`CommandError`).

Threads: one service thread per link (receive + heartbeat). Sending is
serialised by a lock held only for packing and one non-blocking UDP write,
so a :class:`~mavlink_bridge.setpoints.SetpointStreamer` can use the link
as its sink.
"""

from __future__ import annotations

import dataclasses
import enum
import logging
import math
import os
import queue
import select
import struct
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from fleet_types import Autopilot
from mavlink_bridge.autopilots import (
    AltitudeReference,
    AutopilotProfile,
    ParamEncoding,
    autopilot_from_heartbeat,
    profile_for,
)
from mavlink_bridge.clock import Clock
from mavlink_bridge.dialects import Dialect
from mavlink_bridge.modes import FlightMode, UnsupportedModeError
from mavlink_bridge.signing import SigningConfig, apply_signing, clear_signing
from mavlink_bridge.telemetry import (
    LandedState,
    TelemetrySnapshot,
    TelemetryStore,
    VehicleStatus,
)
from mavlink_bridge.transport import UDP_SCHEMES, UdpTransport, open_udp

log = logging.getLogger(__name__)

MAV_TYPE_GCS = 6
MAV_AUTOPILOT_INVALID = 8
MAV_STATE_ACTIVE = 4
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_SAFETY_ARMED = 128

MAV_PARAM_TYPE_REAL32 = 9
MAV_CMD_NAV_LAND = 21
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_NAV_RETURN_TO_LAUNCH = 20
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_REQUEST_MESSAGE = 512
#: param2 of ARM_DISARM that forces arming/disarming (skips pre-arm checks).
FORCE_ARM_MAGIC = 21196.0


class LinkError(Exception):
    """A link failed: cannot open, closed, misuse. The message names the connection."""


class LinkClosedError(LinkError, ConnectionError):
    """The link was closed; also an OSError, so senders that handle socket errors handle this."""


class HeartbeatTimeout(LinkError):
    """No vehicle HEARTBEAT arrived within the timeout."""

    def __init__(self, connection: str, timeout_s: float) -> None:
        super().__init__(
            f"{connection}: no vehicle HEARTBEAT within {timeout_s:g} s "
            "(is the vehicle sending to this address, and the signing key right?)"
        )
        self.connection = connection
        self.timeout_s = timeout_s


class CommandStatus(enum.Enum):
    """Outcome of a command: the MAV_RESULT values, plus TIMEOUT (no ack at all)."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4
    IN_PROGRESS = 5
    CANCELLED = 6
    COMMAND_LONG_ONLY = 7
    COMMAND_INT_ONLY = 8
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
        status: the final status (IN_PROGRESS only if it never finished in time... see TIMEOUT).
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


@dataclass
class LinkStats:
    """Counters of one link (updated by its service thread)."""

    received: int = 0
    bad_data: int = 0
    bad_signature: int = 0
    other_system: int = 0
    heartbeats_sent: int = 0
    sent: int = 0


class _Pending:
    """Acks of one in-flight command, in arrival order (IN_PROGRESS then final may come back to back)."""

    def __init__(self) -> None:
        self.acks: queue.SimpleQueue[Any] = queue.SimpleQueue()


MessageListener = Callable[[Any], None]


def _open_transport(connection: str, source_system: int, source_component: int, baud: int) -> Any:
    if connection.startswith(UDP_SCHEMES):
        # Our own UDP transport: one peer address, never whoever sent the last datagram.
        try:
            return open_udp(connection)
        except (OSError, ValueError) as exc:
            raise LinkError(str(exc)) from None
    # mavutil selects a global dialect and sets MAVLINK_DIALECT when first
    # imported; import it only here and leave the environment as we found it.
    had_env = "MAVLINK_DIALECT" in os.environ
    from pymavlink import mavutil

    if not had_env:
        os.environ.pop("MAVLINK_DIALECT", None)
    try:
        return mavutil.mavlink_connection(
            connection,
            baud=baud,
            source_system=source_system,
            source_component=source_component,
            autoreconnect=connection.startswith("tcp:"),
        )
    except (OSError, ValueError) as exc:
        raise LinkError(f"{connection}: cannot open: {exc}") from None


class VehicleLink:
    """A MAVLink 2 link to one vehicle over any pymavlink connection string.

    Args:
        connection: pymavlink connection string (udpin:, udpout:, tcp:, serial path).
        clock: time base for heartbeats, ages and command timeouts (must
            advance on its own: MonotonicClock, or a ManualClock driven by
            another thread).
        source_system / source_component: our address (default 255/190, a GCS).
        target_system: the vehicle's system id; None locks onto the first
            autopilot HEARTBEAT seen.
        target_component: the autopilot component (1).
        dialect: COMMON or ARDUPILOTMEGA.
        signing: sign and check every frame (see :mod:`mavlink_bridge.signing`).
        heartbeat_rate_hz: our GCS HEARTBEAT rate (1 Hz; 0 disables).
        command_policy: default retry/timeout policy.
        name: vehicle name used in messages (default: the connection string).
        baud: serial baud rate.
        poll_interval_s: longest real-time wait of the service thread for
            incoming data before it checks the heartbeat deadline [s]; lower
            it only for very fast clocks (waits already scale with a
            MonotonicClock's ``speed``).
    """

    def __init__(
        self,
        connection: str,
        *,
        clock: Clock,
        source_system: int = 255,
        source_component: int = 190,
        target_system: int | None = None,
        target_component: int = 1,
        dialect: Dialect = Dialect.COMMON,
        signing: SigningConfig | None = None,
        heartbeat_rate_hz: float = 1.0,
        command_policy: CommandPolicy | None = None,
        name: str | None = None,
        baud: int = 57600,
        poll_interval_s: float = 0.25,
    ) -> None:
        self.connection = connection
        self.name = name or connection
        self._clock = clock
        self.source_system = source_system
        self.source_component = source_component
        self.target_component = target_component
        self._target_system = target_system
        self.dialect = dialect
        self._mod = dialect.module()
        self._policy = command_policy or CommandPolicy()
        self._poll_s = poll_interval_s
        self._clock_speed = float(getattr(clock, "speed", 1.0)) or 1.0
        self._hb_period = 1.0 / heartbeat_rate_hz if heartbeat_rate_hz > 0 else math.inf
        self._conn = _open_transport(connection, source_system, source_component, baud)
        mav = self._mod.MAVLink(self._conn, srcSystem=source_system, srcComponent=source_component)
        mav.robust_parsing = True
        self._conn.mav = mav
        self._conn.WIRE_PROTOCOL_VERSION = "2.0"
        self._conn.first_byte = False  # no pymavlink auto-switching of the wire protocol
        if isinstance(self._conn, UdpTransport):
            self._conn.accept_peer = self._is_vehicle_heartbeat
        self._mav = mav
        self._send_lock = threading.Lock()
        self._pending_lock = threading.Lock()
        self._pending: dict[int, _Pending] = {}
        self._listeners: list[MessageListener] = []
        self._telemetry = TelemetryStore()
        self._heartbeat_seen = threading.Event()
        self._stop = threading.Event()
        self._wake_r, self._wake_w = os.pipe()
        self._thread: threading.Thread | None = None
        self._closed = False
        self.stats = LinkStats()
        if signing is not None:
            self.setup_signing(signing)

    # -- lifecycle --------------------------------------------------------------------
    def start(self) -> VehicleLink:
        """Start the service thread (receive + GCS heartbeat); returns self."""
        if self._closed:
            raise LinkError(f"{self.name}: link is closed")
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._service, name=f"mavlink-{self.name}", daemon=True)
            self._thread.start()
        return self

    def close(self) -> None:
        """Stop the service thread and close the transport."""
        self._stop.set()
        if self._closed:
            return
        os.write(self._wake_w, b"x")
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(2.0)
            self._thread = None
        self._closed = True
        for fd in (self._wake_r, self._wake_w):
            os.close(fd)
        try:
            self._conn.close()
        except OSError:
            pass

    def __enter__(self) -> VehicleLink:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- signing ----------------------------------------------------------------------
    def setup_signing(self, config: SigningConfig) -> None:
        """Sign outgoing frames and drop incoming ones without a valid signature."""
        with self._send_lock:
            apply_signing(self._mav, config)

    def disable_signing(self) -> None:
        """Stop signing and accept unsigned frames again."""
        with self._send_lock:
            clear_signing(self._mav)

    @property
    def signing_counters(self) -> dict[str, int]:
        """pymavlink's signing counters: good, bad, accepted-unsigned, rejected."""
        s = self._mav.signing
        return {"good": s.goodsig_count, "bad": s.badsig_count, "unsigned": s.unsigned_count, "rejected": s.reject_count}

    @property
    def transport_counters(self) -> dict[str, int]:
        """UDP transport counters (datagrams, ``foreign`` = from another address after the lock,
        ``unlocked`` = before it, ``unsent``); empty for TCP and serial links."""
        return dict(getattr(self._conn, "counters", {}))

    @property
    def peer_address(self) -> tuple[str, int] | None:
        """The vehicle's (host, port) a UDP link talks to; None before a ``udpin`` link locked on."""
        return getattr(self._conn, "peer", None)

    # -- identity ---------------------------------------------------------------------
    @property
    def target_system(self) -> int | None:
        """The vehicle's system id (None until the first heartbeat when not configured)."""
        return self._target_system

    @property
    def local_address(self) -> tuple[str, int] | None:
        """The bound (host, port) of a UDP/TCP transport (e.g. after ``udpin:127.0.0.1:0``)."""
        sock = getattr(self._conn, "port", None)
        if sock is None or not hasattr(sock, "getsockname"):
            return None
        try:
            host, port = sock.getsockname()[:2]
        except OSError:
            return None
        return str(host), int(port)

    @property
    def mav(self) -> Any:
        """The link's pymavlink MAVLink object, for building messages (``link.mav.xxx_encode``)."""
        return self._mav

    @property
    def autopilot(self) -> Autopilot:
        """The autopilot seen in HEARTBEAT (LinkError before the first one)."""
        snap = self._telemetry.snapshot(self._clock.now())
        if snap.status is None:
            raise LinkError(f"{self.name}: autopilot unknown, no HEARTBEAT yet (call wait_heartbeat)")
        return snap.status.value.autopilot

    def wait_heartbeat(self, timeout_s: float = 5.0) -> VehicleStatus:
        """Block until a vehicle HEARTBEAT arrives; HeartbeatTimeout after ``timeout_s`` [clock s]."""
        self.start()
        deadline = self._clock.now() + timeout_s
        while not self._heartbeat_seen.is_set():
            if self._clock.now() >= deadline:
                raise HeartbeatTimeout(self.connection, timeout_s)
            self._heartbeat_seen.wait(0.01)
        snap = self._telemetry.snapshot(self._clock.now())
        assert snap.status is not None
        return snap.status.value

    def telemetry(self) -> TelemetrySnapshot:
        """Latest telemetry with ages measured now."""
        return self._telemetry.snapshot(self._clock.now())

    def add_listener(self, listener: MessageListener) -> None:
        """Call ``listener(msg)`` from the receive thread for every message from the vehicle."""
        self._listeners.append(listener)

    def remove_listener(self, listener: MessageListener) -> None:
        """Undo :meth:`add_listener`."""
        self._listeners.remove(listener)

    # -- sending ----------------------------------------------------------------------
    def send_message(self, msg: Any) -> None:
        """Pack (sequence, signature) and write ``msg``; UDP writes never block."""
        if self._closed:
            raise LinkClosedError(f"{self.name}: link is closed")
        with self._send_lock:
            self._mav.send(msg)
            self.stats.sent += 1

    def send_heartbeat(self) -> None:
        """Send one GCS HEARTBEAT (the service thread does this at the configured rate)."""
        self.send_message(
            self._mod.MAVLink_heartbeat_message(MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID, 0, 0, MAV_STATE_ACTIVE, 3)
        )
        self.stats.heartbeats_sent += 1

    # -- service thread ---------------------------------------------------------------
    def _service(self) -> None:
        next_hb = self._clock.now()
        while not self._stop.is_set():
            now = self._clock.now()
            if now >= next_hb:
                try:
                    self.send_heartbeat()
                except (OSError, LinkError) as exc:
                    log.debug("%s: heartbeat send failed: %s", self.name, exc)
                next_hb += self._hb_period
                if next_hb <= now:  # fell behind (suspended process): resynchronise
                    next_hb = now + self._hb_period
            # Clock seconds to real seconds (MonotonicClock may run faster than real time).
            wait_s = min(self._poll_s, max(0.0, next_hb - now) / self._clock_speed)
            try:
                self._wait_readable(wait_s)
                # Drain what is pending, but never past the heartbeat deadline: a busy
                # link (fast clock, many vehicles) must not starve our GCS heartbeat.
                while not self._stop.is_set() and self._clock.now() < next_hb:
                    msg = self._conn.recv_msg()
                    if msg is None:
                        break
                    self._handle(msg)
            except (OSError, ValueError) as exc:
                if self._stop.is_set():
                    return
                log.warning("%s: receive failed: %s", self.name, exc)
                time.sleep(self._poll_s)

    def _wait_readable(self, timeout_s: float) -> None:
        # Wait on the transport and on our wake-up pipe, so close() interrupts at once
        # and an idle link costs one wake-up per heartbeat, not one per poll.
        fd = getattr(self._conn, "fd", None)
        if fd is None:
            self._conn.select(timeout_s)
            return
        select.select([fd, self._wake_r], [], [], timeout_s)

    def _handle(self, msg: Any) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            reason = str(getattr(msg, "reason", ""))
            if "signature" in reason.lower():
                self.stats.bad_signature += 1
            else:
                self.stats.bad_data += 1
            return
        src = msg.get_srcSystem()
        if self._target_system is None:
            if (
                mtype == "HEARTBEAT"
                and msg.get_srcComponent() == self.target_component
                and autopilot_from_heartbeat(msg.autopilot) is not None
            ):
                self._target_system = src
                log.info("%s: locked onto system %d", self.name, src)
            else:
                self.stats.other_system += 1
                return
        if src != self._target_system:
            self.stats.other_system += 1
            return
        self.stats.received += 1
        now = self._clock.now()
        if mtype == "HEARTBEAT":
            if msg.get_srcComponent() == self.target_component and self._telemetry.update(msg, now):
                self._heartbeat_seen.set()
        elif mtype == "COMMAND_ACK":
            self._on_ack(msg)
        else:
            self._telemetry.update(msg, now)
        for listener in tuple(self._listeners):
            try:
                listener(msg)
            except Exception:  # a listener's bug must not kill the link
                log.exception("%s: message listener failed on %s", self.name, mtype)

    def _is_vehicle_heartbeat(self, msg: Any) -> bool:
        """Whether ``msg`` proves its sender is this link's vehicle (locks a ``udpin`` transport's peer)."""
        return bool(
            msg.get_type() == "HEARTBEAT"
            and msg.get_srcComponent() == self.target_component
            and autopilot_from_heartbeat(msg.autopilot) is not None
            and (self._target_system is None or msg.get_srcSystem() == self._target_system)
        )

    def _on_ack(self, msg: Any) -> None:
        if msg.target_system not in (0, self.source_system):
            return
        with self._pending_lock:
            pending = self._pending.get(msg.command)
        if pending is not None:
            pending.acks.put(msg)

    # -- commands ---------------------------------------------------------------------
    def _unused(self) -> float:
        # MAVSDK sends NaN for unused parameters to PX4 (meaning "default/current"), 0 to ArduPilot.
        profile = self._known_profile()
        return 0.0 if profile is None else profile.unused_command_param

    def _known_autopilot(self) -> Autopilot | None:
        snap = self._telemetry.snapshot(self._clock.now())
        return None if snap.status is None else snap.status.value.autopilot

    def _known_profile(self) -> AutopilotProfile | None:
        ap = self._known_autopilot()
        return None if ap is None else profile_for(ap)

    def command_long(
        self, command: int, params: Sequence[float] = (), *, policy: CommandPolicy | None = None
    ) -> CommandResult:
        """Send COMMAND_LONG ``command`` with up to 7 params and wait for its ack.

        Missing params are 0. Blocks the calling thread (not the service
        thread) for at most ``attempts * retry_interval_s`` (+ the in-progress
        time).
        """
        if len(params) > 7:
            raise ValueError(f"COMMAND_LONG takes at most 7 params, got {len(params)}")
        if self._target_system is None:
            raise LinkError(f"{self.name}: no target system yet (call wait_heartbeat first)")
        pol = policy or self._policy
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        pending = _Pending()
        with self._pending_lock:
            if command in self._pending:
                raise LinkError(f"{self.name}: command {command} is already waiting for its ack")
            self._pending[command] = pending
        start = self._clock.now()
        attempts = 0
        progress: int | None = None
        try:
            in_progress_until: float | None = None
            while True:
                if in_progress_until is None:
                    if attempts >= pol.attempts:
                        return CommandResult(command, CommandStatus.TIMEOUT, attempts, self._clock.now() - start, progress, 0, self.name)
                    self.send_message(
                        self._mod.MAVLink_command_long_message(
                            self._target_system, self.target_component, command, attempts, *p
                        )
                    )
                    attempts += 1
                    wait_until = self._clock.now() + pol.retry_interval_s
                else:
                    wait_until = in_progress_until
                ack = self._wait_ack(pending, wait_until)
                if ack is None:
                    if in_progress_until is not None:
                        return CommandResult(command, CommandStatus.TIMEOUT, attempts, self._clock.now() - start, progress, 0, self.name)
                    continue
                status = CommandStatus.from_mav_result(ack.result)
                if status is CommandStatus.IN_PROGRESS:
                    progress = int(ack.progress)
                    if in_progress_until is None:
                        in_progress_until = self._clock.now() + pol.in_progress_timeout_s
                    continue
                res = CommandResult(
                    command, status, attempts, self._clock.now() - start, progress, int(ack.result_param2), self.name
                )
                return self._with_texts(res, start)
        finally:
            with self._pending_lock:
                self._pending.pop(command, None)

    def _with_texts(self, res: CommandResult, since_s: float, wait_s: float = 0.3) -> CommandResult:
        """Attach the STATUSTEXTs that came with a refusal (they may trail the ACK by a few ms)."""
        if res.ok:
            return res
        deadline = self._clock.now() + wait_s
        texts = self.telemetry().texts_since(since_s)
        while not texts and self._clock.now() < deadline and not self._closed:
            time.sleep(0.01)
            texts = self.telemetry().texts_since(since_s)
        return dataclasses.replace(res, texts=tuple(texts)) if texts else res

    def _wait_ack(self, pending: _Pending, until_s: float) -> Any:
        # Poll in short real-time slices: the deadline is on the injected clock.
        while True:
            try:
                return pending.acks.get(timeout=0.005)
            except queue.Empty:
                pass
            if self._clock.now() >= until_s or self._closed:
                try:
                    return pending.acks.get_nowait()
                except queue.Empty:
                    return None

    def arm(self, *, force: bool = False) -> CommandResult:
        """MAV_CMD_COMPONENT_ARM_DISARM param1 = 1."""
        return self.command_long(MAV_CMD_COMPONENT_ARM_DISARM, (1.0, FORCE_ARM_MAGIC if force else 0.0))

    def disarm(self, *, force: bool = False) -> CommandResult:
        """MAV_CMD_COMPONENT_ARM_DISARM param1 = 0 (force: even in the air)."""
        return self.command_long(MAV_CMD_COMPONENT_ARM_DISARM, (0.0, FORCE_ARM_MAGIC if force else 0.0))

    def set_mode(self, mode: FlightMode) -> CommandResult:
        """MAV_CMD_DO_SET_MODE with the custom-mode flag (+ armed flag when armed, like MAVSDK).

        PX4: param2 main mode, param3 sub mode (OFFBOARD = 6; HOLD = AUTO(4)/LOITER(3),
        LAND = 4/6, RTL = 4/5). ArduCopter: param2 mode number (GUIDED 4, LAND 9,
        RTL 6). Raises UnsupportedModeError if the autopilot has no such mode,
        LinkError before the first heartbeat.
        """
        profile = self._known_profile()
        if profile is None:
            raise LinkError(f"{self.name}: cannot set a mode before the first HEARTBEAT")
        req = profile.mode_request(mode)
        snap = self._telemetry.snapshot(self._clock.now())
        armed = snap.status is not None and snap.status.value.armed
        base = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
        return self.command_long(MAV_CMD_DO_SET_MODE, (float(base), float(req.custom_mode), float(req.custom_sub_mode)))

    def wait_for_mode(self, mode: FlightMode, timeout_s: float = 3.0) -> bool:
        """Wait until HEARTBEAT reports ``mode`` (the ack only says the vehicle agreed to switch)."""
        profile = self._known_profile()
        if profile is None:
            raise LinkError(f"{self.name}: no HEARTBEAT yet")
        wanted = profile.mode_request(mode).name
        return self._wait_status(lambda st: st.mode_name == wanted, timeout_s)

    def wait_for_armed(self, armed: bool = True, timeout_s: float = 3.0) -> bool:
        """Wait until HEARTBEAT reports the armed flag equal to ``armed``."""
        return self._wait_status(lambda st: st.armed == armed, timeout_s)

    def _wait_status(self, pred: Callable[[VehicleStatus], bool], timeout_s: float) -> bool:
        deadline = self._clock.now() + timeout_s
        while True:
            st = self._telemetry.snapshot(self._clock.now()).status
            if st is not None and pred(st.value):
                return True
            if self._clock.now() >= deadline or self._closed:
                return False
            time.sleep(0.005)

    def takeoff(self, altitude_m: float) -> CommandResult:
        """MAV_CMD_NAV_TAKEOFF to ``altitude_m`` above home.

        ArduCopter: param7 = relative altitude (arm in GUIDED first). PX4:
        param7 is AMSL, computed from GLOBAL_POSITION_INT (home AMSL +
        altitude); NaN (PX4's MIS_TAKEOFF_ALT) if no global position yet.
        """
        profile = self._known_profile()
        if profile is None:
            raise LinkError(f"{self.name}: cannot take off before the first HEARTBEAT")
        u = profile.unused_command_param
        if profile.takeoff.altitude_reference is AltitudeReference.HOME:
            alt = altitude_m
        else:
            gp = self.telemetry().global_position
            alt = math.nan if gp is None else gp.value.alt_msl_m - gp.value.rel_alt_m + altitude_m
        res = self.command_long(MAV_CMD_NAV_TAKEOFF, (u, 0.0, 0.0, u, u, u, alt))
        if res.ok or res.attempts < 2:
            return res
        return self._believe_takeoff_refusal(res)

    def _believe_takeoff_refusal(self, res: CommandResult, wait_s: float = 1.5) -> CommandResult:
        """A take-off refused *after a retry*, checked against the telemetry.

        NAV_TAKEOFF is not idempotent: ArduCopter refuses a second one once it
        has left the ground, so when the first ACK is lost the retry comes back
        DENIED although the vehicle is climbing. If it is taking off (landed
        state TAKEOFF/IN_AIR, or 0.1 m up) within ``wait_s``, the result is ACCEPTED.
        """
        deadline = self._clock.now() + wait_s
        while self._clock.now() < deadline:
            snap = self.telemetry()
            ls = snap.landed_state.value if snap.landed_state is not None else None
            lp = snap.local_position
            if ls in (LandedState.TAKEOFF, LandedState.IN_AIR) or (lp is not None and lp.value.pos_ned_m[2] < -0.1):
                log.warning("%s: take-off ACK lost and the retry refused, but the vehicle is climbing", self.name)
                return dataclasses.replace(res, status=CommandStatus.ACCEPTED)
            self._clock.sleep_until(self._clock.now() + 0.05)
        return res

    def land(self) -> CommandResult:
        """MAV_CMD_NAV_LAND here (PX4: NaN position/yaw = current)."""
        u = self._unused()
        return self.command_long(MAV_CMD_NAV_LAND, (0.0, 0.0, 0.0, u, u, u, u))

    def return_to_launch(self) -> CommandResult:
        """MAV_CMD_NAV_RETURN_TO_LAUNCH."""
        return self.command_long(MAV_CMD_NAV_RETURN_TO_LAUNCH)

    def request_message_interval(self, message_id: int, rate_hz: float) -> CommandResult:
        """MAV_CMD_SET_MESSAGE_INTERVAL: ``rate_hz`` > 0 sets it, 0 disables, < 0 restores the default."""
        if rate_hz > 0:
            interval_us = 1e6 / rate_hz
        elif rate_hz == 0:
            interval_us = -1.0
        else:
            interval_us = 0.0
        return self.command_long(MAV_CMD_SET_MESSAGE_INTERVAL, (float(message_id), interval_us))

    def read_param(self, name: str, timeout_s: float = 3.0, attempts: int = 3) -> float | None:
        """PARAM_REQUEST_READ ``name`` -> its value (float), or None if the vehicle never answers.

        A parameter the firmware does not have gets no PARAM_VALUE at all
        (ArduPilot, PX4), so None also means "no such parameter". PX4 sends
        integer parameters byte-wise (the int32's bits in the float field),
        ArduPilot as a C cast: both are decoded to the number.
        """
        profile = self._known_profile()
        bytewise = profile is not None and profile.param_encoding is ParamEncoding.BYTEWISE
        if self._target_system is None:
            raise LinkError(f"{self.name}: no target system yet (call wait_heartbeat first)")
        got: queue.SimpleQueue[float] = queue.SimpleQueue()

        def on_msg(msg: Any) -> None:
            if msg.get_type() == "PARAM_VALUE":
                pid = msg.param_id.decode("ascii", "replace") if isinstance(msg.param_id, bytes) else str(msg.param_id)
                if pid.rstrip("\x00") == name:
                    value = float(msg.param_value)
                    if bytewise and int(msg.param_type) != MAV_PARAM_TYPE_REAL32:
                        value = float(struct.unpack("<i", struct.pack("<f", value))[0])
                    got.put(value)

        self.add_listener(on_msg)
        try:
            for _ in range(attempts):
                self.send_message(self._mod.MAVLink_param_request_read_message(
                    self._target_system, self.target_component, name.encode("ascii"), -1))
                deadline = self._clock.now() + timeout_s / attempts
                while self._clock.now() < deadline:
                    try:
                        return got.get(timeout=0.02)
                    except queue.Empty:
                        pass
            return None
        finally:
            self.remove_listener(on_msg)

    def request_message(self, message_id: int) -> CommandResult:
        """MAV_CMD_REQUEST_MESSAGE: ask for one message now (e.g. HOME_POSITION 242)."""
        return self.command_long(MAV_CMD_REQUEST_MESSAGE, (float(message_id),))


__all__ = [
    "CommandError",
    "CommandPolicy",
    "CommandResult",
    "CommandStatus",
    "Dialect",
    "FlightMode",
    "HeartbeatTimeout",
    "LinkClosedError",
    "LinkError",
    "LinkStats",
    "UnsupportedModeError",
    "VehicleLink",
]
