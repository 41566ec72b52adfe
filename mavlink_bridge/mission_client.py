"""GCS side of the MAVLink mission protocol over a pymavlink connection.

Upload (https://mavlink.io/en/services/mission.html): we send MISSION_COUNT;
the vehicle asks for every item with MISSION_REQUEST_INT or, like ArduPilot
4.x, the legacy MISSION_REQUEST; we answer *both* with MISSION_ITEM_INT
(int32 degrees * 1e7: a float32 MISSION_ITEM loses up to ~0.3 m of position
near 47 deg; ArduPilot and PX4 accept MISSION_ITEM_INT in reply to either).
The vehicle ends with MISSION_ACK. ACCEPTED means the new mission is stored;
any other result cancels the transfer. Whether the vehicle then keeps its
previous mission depends on the firmware: PX4 uploads are atomic, ArduPilot
writes items as they arrive (``MissionConventions.atomic_upload`` in the
firmware's profile, :mod:`mavlink_bridge.autopilots`). A
transient MAV_MISSION_NO_SPACE (ArduPilot right after boot, while its
storage initialises) is retried after a pause. We never clear before
uploading. A message we sent that gets no answer within
``item_timeout_s`` is sent again, at most ``max_retries`` times; the whole
transfer is also bounded by ``overall_timeout_s``. Every wait is on the
injected clock (the link's, for a :class:`LinkTransport`), through the one
retry engine of :mod:`mavlink_bridge.retry`.

Download: MISSION_REQUEST_LIST -> MISSION_COUNT, then MISSION_REQUEST_INT /
MISSION_ITEM_INT per item, and we end with MISSION_ACK(ACCEPTED).

Every failure is a :class:`MissionProtocolError` naming the vehicle, the
operation, the item (seq) concerned and the reason, with the vehicle's
``MAV_MISSION_RESULT`` where it sent one.

Wire encoding (the one place it happens): latitude/longitude [deg] become
int32 degrees * 1e7; params and altitude are float32.
"""

from __future__ import annotations

import math
import os
import queue
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from mavlink_bridge.autopilots import ARDUCOPTER, PX4, MissionConventions
from mavlink_bridge.clock import Clock, MonotonicClock
from mavlink_bridge.mission_items import POSITIONLESS_COMMANDS, MissionItem, command_name
from mavlink_bridge.mission_wire import FLOAT_TO_INT_FRAME as _FLOAT_TO_INT_FRAME
from mavlink_bridge.mission_wire import MISSION_TYPE_MISSION, WireItem
from mavlink_bridge.retry import POLL_SLICE_S, RetryPolicy, exchange


def mission_result_name(result: int) -> str:
    """``MAV_MISSION_RESULT`` value -> name (``MAV_MISSION_INVALID_PARAM1``...)."""
    entry = mavlink2.enums["MAV_MISSION_RESULT"].get(int(result))
    return entry.name if entry is not None else f"MAV_MISSION_RESULT({result})"


def _result_description(result: int) -> str:
    entry = mavlink2.enums["MAV_MISSION_RESULT"].get(int(result))
    return entry.description.strip().rstrip(".") if entry is not None else "unknown result"


class MissionProtocolError(Exception):
    """A mission transfer failed.

    Attributes:
        system_id: the vehicle.
        operation: ``upload``, ``download``, ``clear``, ``set_current``, ``verify``.
        seq: the item concerned (None if the failure is not about one item).
        reason: what happened, in words.
        result: the vehicle's MAV_MISSION_RESULT, if it sent one.
    """

    def __init__(self, system_id: int, operation: str, seq: int | None, reason: str,
                 result: int | None = None) -> None:
        self.system_id = system_id
        self.operation = operation
        self.seq = seq
        self.reason = reason
        self.result = result
        where = f" at item {seq}" if seq is not None else ""
        super().__init__(f"vehicle {system_id}: mission {operation} failed{where}: {reason}")


class MissionRejected(MissionProtocolError):
    """The vehicle answered with an error MISSION_ACK; it keeps its previous mission."""


class MissionTimeout(MissionProtocolError):
    """The vehicle stopped answering (after every retry)."""


class MissionMismatch(MissionProtocolError):
    """The mission read back differs from the one uploaded.

    Attributes:
        differences: one line per differing item field.
    """

    def __init__(self, system_id: int, differences: Sequence[str]) -> None:
        self.differences = tuple(differences)
        first = self.differences[0] if self.differences else "no difference"
        seq = None
        if self.differences and self.differences[0].startswith("item "):
            seq = int(self.differences[0].split()[1].rstrip(":"))
        super().__init__(system_id, "verify", seq,
                         f"{len(self.differences)} difference(s), first: {first}")


@dataclass(frozen=True)
class TransferReport:
    """How a transfer went.

    Attributes:
        count: items transferred.
        resends: messages we had to send again after a timeout.
        legacy_requests: legacy MISSION_REQUESTs the vehicle sent (each answered with MISSION_ITEM_INT).
        duration_s: how long it took [s, the client's clock].
        no_space_retries: uploads started again after a transient NO_SPACE.
    """

    count: int
    resends: int
    legacy_requests: int
    duration_s: float
    no_space_retries: int = 0


#: PX4: float32 altitudes and params as sent, atomic uploads.
PX4_STORAGE = PX4.mission
#: ArduCopter 4.x (AP_Mission): centimetre altitudes, item 0 = home, NAV_LAND
#: param4 returned as 1, items written as they arrive.
ARDUPILOT_STORAGE = ARDUCOPTER.mission
#: Exact float32 comparison, no skipped item (our own tests' reference): PX4's storage is exactly that.
EXACT_STORAGE = PX4.mission


def _alt_equal(a: float, b: float, resolution_m: float) -> bool:
    if resolution_m > 0 and math.isfinite(a) and math.isfinite(b):
        # Rounded (or truncated) to the resolution, plus float32 of the way back.
        return abs(a - b) <= resolution_m + 1e-5 * max(1.0, abs(a))
    return _f32_equal(a, b)


def _f32_equal(a: float, b: float) -> bool:
    if math.isnan(a) or math.isnan(b):
        return math.isnan(a) and math.isnan(b)
    return bool(np.float32(a) == np.float32(b)) or math.isclose(a, b, rel_tol=1e-6, abs_tol=1e-6)


def _f32_pos_equal(a: float, b: float) -> bool:
    # One float32 ulp at the value, plus the int32 1e-7 rounding of the way back.
    ulp = float(np.spacing(np.float32(abs(a) if abs(a) > 0 else 1.0)))
    return abs(a - b) <= ulp + 1e-7


def compare_items(sent: Sequence[MissionItem], received: Sequence[MissionItem], *,
                  skip_home: bool = False, float32_positions: bool = False,
                  storage: MissionConventions = EXACT_STORAGE) -> list[str]:
    """Differences between an uploaded and a downloaded mission, one line each.

    Positions compare at the wire's resolution (int32 degrees * 1e7, i.e. one
    unit = 1e-7 deg ~ 1 cm), params and altitude as float32. Integer and float
    variants of a global frame count as equal (ArduPilot reports
    GLOBAL_RELATIVE_ALT for items sent as GLOBAL_RELATIVE_ALT_INT), and the
    frame of items without a position is ignored. With ``skip_home`` item 0
    (ArduPilot's home, which the vehicle overwrites) is not compared. With
    ``float32_positions`` (a legacy MISSION_ITEM transfer, whose lat/lon are
    float32 degrees: ~4e-6 deg, about 0.4 m, near 47 deg) positions compare at
    float32 resolution instead. ``storage`` adds the firmware's conventions
    (altitude resolution, home as item 0, parameters it does not store).
    """
    skip_home = skip_home or storage.home_is_item0
    out: list[str] = []
    if len(sent) != len(received):
        out.append(f"count: uploaded {len(sent)} items, vehicle has {len(received)}")
    for seq, (a, b) in enumerate(zip(sent, received, strict=False)):
        if skip_home and seq == 0:
            continue
        wa, wb = WireItem.from_item(seq, a), WireItem.from_item(seq, b)
        if wa.command != wb.command:
            out.append(f"item {seq}: command {wa.command} != {wb.command}")
            continue
        if wa.command not in POSITIONLESS_COMMANDS:
            fa = _FLOAT_TO_INT_FRAME.get(wa.frame, wa.frame)
            fb = _FLOAT_TO_INT_FRAME.get(wb.frame, wb.frame)
            if fa != fb:
                out.append(f"item {seq}: frame {wa.frame} != {wb.frame}")
            if float32_positions:
                bad = not (_f32_pos_equal(a.lat_deg, b.lat_deg) and _f32_pos_equal(a.lon_deg, b.lon_deg))
            else:
                bad = abs(wa.x - wb.x) > 1 or abs(wa.y - wb.y) > 1
            if bad:
                out.append(f"item {seq}: position {a.lat_deg:.7f},{a.lon_deg:.7f} != "
                           f"{b.lat_deg:.7f},{b.lon_deg:.7f}")
            if not _alt_equal(wa.z, wb.z, storage.altitude_resolution_m):
                out.append(f"item {seq}: altitude {wa.z} != {wb.z}")
        for k, (pa, pb) in enumerate(zip(a.params, b.params, strict=True), start=1):
            if (wa.command, k) in storage.ignored_params:
                continue
            if not _f32_equal(pa, pb):
                out.append(f"item {seq}: param{k} {pa} != {pb}")
        if wa.autocontinue != wb.autocontinue:
            out.append(f"item {seq}: autocontinue {wa.autocontinue} != {wb.autocontinue}")
    return out


class Transport(Protocol):
    """What the client needs from a link: send a message, receive one of some types."""

    source_system: int

    def send(self, msg: Any) -> None:
        """Pack and write one message."""
        ...

    def recv(self, types: Sequence[str], timeout_s: float) -> Any | None:
        """The next message of one of ``types``, or None after ``timeout_s`` [real s: one poll slice]."""
        ...


class MavfileTransport:
    """A pymavlink ``mavfile`` read directly (nobody else may read it meanwhile)."""

    def __init__(self, conn: Any) -> None:
        self.conn = conn
        self.source_system = int(conn.mav.srcSystem)

    def send(self, msg: Any) -> None:
        self.conn.mav.send(msg)

    def recv(self, types: Sequence[str], timeout_s: float) -> Any | None:
        return self.conn.recv_match(type=list(types), blocking=True, timeout=timeout_s)


class LinkTransport:
    """A running :class:`mavlink_bridge.link.VehicleLink`: its receive thread feeds a queue.

    Use as a context manager (or call :meth:`close`) to detach the listener.
    """

    def __init__(self, link: Any) -> None:
        self.link = link
        self.clock: Clock = link.clock
        self.source_system = int(link.source_system)
        self._q: queue.Queue[Any] = queue.Queue()
        link.add_listener(self._q.put)

    def send(self, msg: Any) -> None:
        self.link.send_message(msg)

    def recv(self, types: Sequence[str], timeout_s: float) -> Any | None:
        """The next queued message of ``types`` within ``timeout_s`` real seconds (one poll slice)."""
        until = time.monotonic() + timeout_s
        while True:
            remaining = until - time.monotonic()
            if remaining <= 0:
                return None
            try:
                msg = self._q.get(timeout=remaining)
            except queue.Empty:
                return None
            if msg.get_type() in types:
                return msg

    def close(self) -> None:
        self.link.remove_listener(self._q.put)

    def __enter__(self) -> LinkTransport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class MissionClient:
    """Mission transfers with one vehicle.

    Args:
        conn: a :class:`Transport`, or a pymavlink ``mavfile`` (wrapped in
            :class:`MavfileTransport`). MAVLink 2 is needed only for
            non-default mission types, which are not used here.
        target_system: the vehicle's system id.
        target_component: the autopilot's component id.
        item_timeout_s: wait for each answer before sending again [s] (protocol default 1.5).
        max_retries: resends of one message before giving up (protocol: 5).
        overall_timeout_s: bound on one whole transfer [s].
        clock: the injected clock of every wait; default the transport's
            (a :class:`LinkTransport`: its link's), else real time.
    """

    def __init__(self, conn: Any, target_system: int, target_component: int = 1, *,
                 item_timeout_s: float = 1.5, max_retries: int = 5,
                 overall_timeout_s: float = 60.0, clock: Clock | None = None) -> None:
        self.transport: Transport = conn if hasattr(conn, "recv") and hasattr(conn, "send") \
            and not hasattr(conn, "recv_match") else MavfileTransport(conn)
        self.clock: Clock = clock or getattr(self.transport, "clock", None) or MonotonicClock()
        self.target_system = target_system
        self.target_component = target_component
        self.item_timeout_s = item_timeout_s
        self.max_retries = max_retries
        self.overall_timeout_s = overall_timeout_s

    # ------------------------------------------------------------ receiving

    def _ours(self, msg: Any) -> bool:
        if msg.get_srcSystem() != self.target_system:
            return False
        ts = getattr(msg, "target_system", None)
        if ts not in (None, 0, self.transport.source_system):
            return False
        return getattr(msg, "mission_type", MISSION_TYPE_MISSION) == MISSION_TYPE_MISSION

    def _recv(self, types: Sequence[str], until_s: float) -> Any | None:
        """The next of our messages of ``types`` before clock time ``until_s``, else None."""
        while self.clock.now() < until_s:
            msg = self.transport.recv(types, POLL_SLICE_S)
            if msg is not None and self._ours(msg):
                return msg
        return None

    def _send(self, msg: Any) -> None:
        self.transport.send(msg)

    def _exchange(self, op: str, seq: int | None, send: Any, types: Sequence[str],
                  deadline_s: float, counter: list[int]) -> Any:
        """Send ``send``, wait for one of ``types``; resend on timeout (``counter[0]`` counts resends)."""
        msg, sends = exchange(self.clock, lambda _attempt: self._send(send), lambda until: self._recv(types, until),
                              RetryPolicy(self.item_timeout_s, self.max_retries + 1), deadline_s)
        counter[0] += sends - 1
        if msg is not None:
            return msg
        what = f"no {' or '.join(types)} after {counter[0] + 1} sends"
        raise MissionTimeout(self.target_system, op, seq, f"{what} (timeout {self.item_timeout_s} s)")

    def _msg(self, name: str, *args: Any) -> Any:
        cls = getattr(mavlink2, f"MAVLink_{name}_message")
        return cls(*args)

    # ------------------------------------------------------------ operations

    def upload(self, items: Sequence[MissionItem], *, no_space_retries: int = 3,
               no_space_wait_s: float = 1.0) -> TransferReport:
        """Upload ``items`` (index = seq); a transient MAV_MISSION_NO_SPACE is retried.

        ArduPilot answers NO_SPACE for a while after boot (seen 1.8 s after
        start) while its mission storage initialises: the upload is started
        again up to ``no_space_retries`` times, ``no_space_wait_s`` apart.
        Other rejections are raised at once.
        """
        retries = 0
        while True:
            try:
                report = self._upload_once(items)
            except MissionRejected as exc:
                if exc.result != mavlink2.MAV_MISSION_NO_SPACE or retries >= no_space_retries:
                    raise
                retries += 1
                self.clock.sleep_until(self.clock.now() + no_space_wait_s)
                continue
            return TransferReport(report.count, report.resends, report.legacy_requests, report.duration_s, retries)

    def _upload_once(self, items: Sequence[MissionItem]) -> TransferReport:
        """One upload attempt (see :meth:`upload`).

        Raises:
            MissionRejected: an error ACK (its MAV_MISSION_RESULT and the item it came after).
            MissionTimeout: the vehicle stopped answering.
            MissionProtocolError: the vehicle asked for an item that does not exist.
        """
        t0 = self.clock.now()
        deadline = t0 + self.overall_timeout_s
        ts, tc = self.target_system, self.target_component
        wire = [WireItem.from_item(i, it, current=(i == 0)) for i, it in enumerate(items)]
        counter = [0]
        legacy = 0
        count_msg = self._msg("mission_count", ts, tc, len(wire), MISSION_TYPE_MISSION)
        answers = ["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"]
        msg = self._exchange("upload", None, count_msg, answers, deadline, counter)
        last_sent: Any = count_msg
        last_seq: int | None = None
        while True:
            kind = msg.get_type()
            if kind == "MISSION_ACK":
                if msg.type == mavlink2.MAV_MISSION_ACCEPTED and (last_seq == len(wire) - 1 or not wire):
                    return TransferReport(len(wire), counter[0], legacy, self.clock.now() - t0)
                if msg.type == mavlink2.MAV_MISSION_ACCEPTED:
                    raise MissionRejected(ts, "upload", last_seq,
                                          f"vehicle accepted after item {last_seq} of {len(wire)}", 0)
                result = int(msg.type)
                raise MissionRejected(
                    ts, "upload", last_seq,
                    f"{mission_result_name(result)} ({_result_description(result)})"
                    + (f"; item: {_describe(items[last_seq])}" if last_seq is not None else ""),
                    result,
                )
            seq = int(msg.seq)
            if not 0 <= seq < len(wire):
                raise MissionProtocolError(ts, "upload", seq,
                                           f"vehicle requested item {seq} of a {len(wire)}-item mission")
            if kind == "MISSION_REQUEST":
                legacy += 1  # answered with MISSION_ITEM_INT all the same (see the module docstring)
            last_sent = wire[seq].to_int_message(ts, tc)
            last_seq = seq
            msg = self._exchange("upload", seq, last_sent, answers, deadline, counter)

    def download(self) -> tuple[MissionItem, ...]:
        """The vehicle's mission, item by item.

        Raises:
            MissionTimeout: no answer after every retry.
            MissionRejected: the vehicle ended the transfer with an error ACK.
        """
        items, _ = self.download_with_report()
        return items

    def download_with_report(self) -> tuple[tuple[MissionItem, ...], TransferReport]:
        """:meth:`download` plus its :class:`TransferReport`."""
        t0 = self.clock.now()
        deadline = t0 + self.overall_timeout_s
        ts, tc = self.target_system, self.target_component
        counter = [0]
        req = self._msg("mission_request_list", ts, tc, MISSION_TYPE_MISSION)
        msg = self._exchange("download", None, req, ["MISSION_COUNT"], deadline, counter)
        n = int(msg.count)
        out: list[MissionItem] = []
        for seq in range(n):
            req = self._msg("mission_request_int", ts, tc, seq, MISSION_TYPE_MISSION)
            while True:
                msg = self._exchange("download", seq, req, ["MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_ACK"],
                                     deadline, counter)
                if msg.get_type() == "MISSION_ACK":
                    result = int(msg.type)
                    raise MissionRejected(ts, "download", seq,
                                          f"{mission_result_name(result)} ({_result_description(result)})",
                                          result)
                if int(msg.seq) == seq:
                    break
                # A stale item from an earlier request: ask again.
            out.append(WireItem.from_message(msg).to_item())
        self._send(self._msg("mission_ack", ts, tc, mavlink2.MAV_MISSION_ACCEPTED, MISSION_TYPE_MISSION))
        return tuple(out), TransferReport(n, counter[0], 0, self.clock.now() - t0)

    def clear(self) -> None:
        """MISSION_CLEAR_ALL -> ACK."""
        ts, tc = self.target_system, self.target_component
        msg = self._exchange("clear", None, self._msg("mission_clear_all", ts, tc, MISSION_TYPE_MISSION),
                             ["MISSION_ACK"], self.clock.now() + self.overall_timeout_s, [0])
        if msg.type != mavlink2.MAV_MISSION_ACCEPTED:
            result = int(msg.type)
            raise MissionRejected(ts, "clear", None, mission_result_name(result), result)

    def set_current(self, seq: int) -> None:
        """Make ``seq`` the current item (MISSION_SET_CURRENT -> MISSION_CURRENT(seq))."""
        ts, tc = self.target_system, self.target_component
        deadline = self.clock.now() + self.overall_timeout_s
        counter = [0]
        req = self._msg("mission_set_current", ts, tc, seq)
        for _ in range(self.max_retries + 1):
            msg = self._exchange("set_current", seq, req, ["MISSION_CURRENT", "MISSION_ACK"], deadline, counter)
            if msg.get_type() == "MISSION_ACK":
                result = int(msg.type)
                raise MissionRejected(ts, "set_current", seq, mission_result_name(result), result)
            if int(msg.seq) == seq:
                return
        raise MissionTimeout(ts, "set_current", seq, "MISSION_CURRENT never reported the new item")

    def upload_and_verify(self, items: Sequence[MissionItem], *, skip_home: bool = False,
                          storage: MissionConventions = EXACT_STORAGE,
                          ) -> tuple[TransferReport, tuple[MissionItem, ...]]:
        """Upload, download back and compare under ``storage``'s conventions; :class:`MissionMismatch` on any difference."""
        report = self.upload(items)
        back = self.download()
        diffs = compare_items(items, back, skip_home=skip_home, storage=storage)
        if diffs:
            raise MissionMismatch(self.target_system, diffs)
        return report, back


def _describe(item: MissionItem) -> str:
    name = command_name(item.command).removeprefix("MAV_CMD_")
    extra = f" ({item.note})" if item.note else ""
    return f"{name}{extra} params={list(item.params)} at {item.lat_deg:.7f},{item.lon_deg:.7f},{item.alt_m:.2f} m"


def connect(url: str, *, source_system: int = 255, source_component: int = 190) -> Any:
    """A MAVLink 2 pymavlink connection to ``url`` (``udpin:0.0.0.0:14540``, ``tcp:host:5760``...)."""
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    return mavutil.mavlink_connection(url, source_system=source_system,
                                      source_component=source_component, dialect="common")
