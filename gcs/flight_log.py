"""The flight log: every telemetry sample, replan and event of a flight, as JSON lines.

The log is the flight's source of truth: the post-flight verdict and
``gcs report`` are computed from it, never from the plan. Each line is
written and flushed as it happens, so a crash, a Ctrl-C or a lost link
loses nothing that was already received. A truncated last line (the process
killed mid-write) is skipped on reading with a warning, never an error.

Line types (``"type"`` key), all positions in scenario ENU metres and times
in mission seconds:

- ``header``: scenario and plan paths, vehicle names, start wall time.
- ``clock``: ``mission_t0_monotonic_s, mission_t0_utc, speed``: when mission
  time 0 happened on the system-wide clocks (Linux ``CLOCK_MONOTONIC`` [s],
  which every process of the machine shares, and UTC as ISO 8601 with
  microseconds), and how many clock seconds pass per real second (1 unless a
  simulated flight ran faster). Mission time ``t`` happened at monotonic
  ``mission_t0_monotonic_s + t / speed``: the line that lets another
  program's log (an autopilot's, a simulator's ground truth) be laid on
  mission time without guessing an offset.
- ``state``: ``vehicle, t, pos, vel, yaw, mode, armed`` (one telemetry sample);
  ``trusted: false, why`` when the plausibility gate rejected it (not used as truth).
- ``landing``: ``vehicle, confirmed, pos, mode, armed, detail``: how its landing ended.
- ``replan``: ``vehicle, t_event, status, compute_s, latency_s, message`` and,
  when accepted, the new window's samples ``window: {t, position, velocity,
  acceleration, yaw}``.
- ``event``: ``t, level, text``.
- ``accuracy``: ``vehicle, horiz_m, vert_m, source``: the 1-sigma position
  accuracy the vehicle reported at pre-flight (the verdict's resolution).
- ``end``: ``t, reason``.
"""

from __future__ import annotations

import datetime
import json
import logging
import math
import threading
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from planning.trajectory import Trajectory
from planning.verdict import FlownTrack

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ReplanRecord:
    """One replan attempt as the executor saw it (a ``replan`` line of the log).

    Attributes:
        vehicle: who was replanned.
        t_event_s: mission time of the deviating sample [s].
        status: ``ok``, ``discarded`` (its window had started), ``failed``, ``error``...
        compute_s: solver time [s].
        latency_s: from the telemetry sample that crossed the threshold to the
            first new setpoint [s]; None when no setpoint of it was sent.
        message: what the replanner or the fleet check said.
    """

    vehicle: str
    t_event_s: float
    status: str
    compute_s: float
    latency_s: float | None = None
    message: str = ""


def _finite_list(v: Iterable[float]) -> list[float | None]:
    return [round(float(x), 5) if math.isfinite(float(x)) else None for x in v]


def trajectory_doc(tr: Trajectory) -> dict[str, Any]:
    """Samples of a trajectory as lists (for replan windows in the log)."""
    return {
        "t": np.round(tr.t_s, 6).tolist(),
        "position": np.round(tr.position_enu_m, 5).tolist(),
        "velocity": np.round(tr.velocity_enu_mps, 5).tolist(),
        "acceleration": np.round(tr.acceleration_enu_mps2, 5).tolist(),
        "yaw": np.round(tr.yaw_enu_rad, 5).tolist(),
    }


def trajectory_from_doc(doc: Mapping[str, Any]) -> Trajectory:
    """Inverse of :func:`trajectory_doc`."""
    return Trajectory(
        np.asarray(doc["t"], dtype=float),
        np.asarray(doc["position"], dtype=float),
        np.asarray(doc["velocity"], dtype=float),
        np.asarray(doc["acceleration"], dtype=float),
        np.asarray(doc["yaw"], dtype=float),
    )


class FlightLog:
    """Append-only JSON-lines writer, safe to call from several threads."""

    def __init__(self, path: str | Path, header: Mapping[str, Any]) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._fh: TextIO | None = self.path.open("w", encoding="utf-8", buffering=1)
        self._write({"type": "header", **header})

    def _write(self, record: Mapping[str, Any]) -> None:
        line = json.dumps(record, allow_nan=False)
        with self._lock:
            if self._fh is None:
                return
            self._fh.write(line + "\n")
            self._fh.flush()

    def state(
        self,
        vehicle: str,
        t_s: float,
        pos_enu_m: Iterable[float],
        vel_enu_mps: Iterable[float],
        yaw_enu_rad: float,
        mode: str = "",
        armed: bool = False,
        *,
        trusted: bool = True,
        why: str = "",
        vehicle_t_s: float = math.nan,
        read_t_s: float = math.nan,
    ) -> None:
        """One telemetry sample of ``vehicle`` (non-finite values are written as null).

        ``t_s`` is the mission time the vehicle measured it; ``vehicle_t_s`` its own
        time_boot_ms [s] (``vt``) and ``read_t_s`` the mission time the ground station
        read it (``rx``), when given. A sample the plausibility gate did not trust is
        written with ``trusted: false`` and the reason: kept for the record, never used as truth.
        """
        rec: dict[str, Any] = {
            "type": "state",
            "vehicle": vehicle,
            "t": round(float(t_s), 4),
            "pos": _finite_list(pos_enu_m),
            "vel": _finite_list(vel_enu_mps),
            "yaw": _finite_list([yaw_enu_rad])[0],
            "mode": mode,
            "armed": bool(armed),
        }
        if math.isfinite(vehicle_t_s) and math.isfinite(read_t_s):
            rec["vt"] = round(float(vehicle_t_s), 4)
            rec["rx"] = round(float(read_t_s), 4)
        if not trusted:
            rec["trusted"] = False
            rec["why"] = why
        self._write(rec)

    def landing(
        self,
        vehicle: str,
        confirmed: bool,
        pos_enu_m: Iterable[float] | None,
        mode: str,
        armed: bool | None,
        detail: str,
    ) -> None:
        """How ``vehicle``'s landing ended: confirmed landed and disarmed, or where it was left."""
        self._write({
            "type": "landing", "vehicle": vehicle, "confirmed": bool(confirmed),
            "pos": _finite_list(pos_enu_m) if pos_enu_m is not None else None,
            "mode": mode, "armed": armed, "detail": detail,
        })

    def replan(self, record: ReplanRecord, window: Trajectory | None) -> None:
        """A replan attempt, with the accepted window if any."""
        doc: dict[str, Any] = {
            "type": "replan",
            "vehicle": record.vehicle,
            "t_event": record.t_event_s,
            "status": record.status,
            "compute_s": record.compute_s,
            "latency_s": record.latency_s,
            "message": record.message,
        }
        if window is not None:
            doc["window"] = trajectory_doc(window)
        self._write(doc)

    def accuracy(self, vehicle: str, horiz_m: float, vert_m: float, source: str) -> None:
        """The 1-sigma position accuracy [m] ``vehicle`` reported at pre-flight, and which message said so."""
        self._write({"type": "accuracy", "vehicle": vehicle, "horiz_m": round(float(horiz_m), 4),
                     "vert_m": round(float(vert_m), 4), "source": source})

    def clock(self, mission_clock: MissionClock) -> None:
        """When mission time 0 happened on the system-wide clocks (see :class:`MissionClock`)."""
        self._write({"type": "clock", "mission_t0_monotonic_s": round(mission_clock.t0_monotonic_s, 6),
                     "mission_t0_utc": mission_clock.t0_utc, "speed": mission_clock.speed})

    def event(self, t_s: float, text: str, level: str = "INFO") -> None:
        """An operator-visible event."""
        self._write({"type": "event", "t": round(float(t_s), 4), "level": level, "text": text})

    def close(self, t_s: float, reason: str) -> None:
        """Write the ``end`` line and close the file."""
        self._write({"type": "end", "t": round(float(t_s), 4), "reason": reason})
        with self._lock:
            if self._fh is not None:
                self._fh.close()
                self._fh = None


@dataclass(frozen=True)
class MissionClock:
    """Where mission time 0 lies on the system-wide clocks.

    Attributes:
        t0_monotonic_s: ``time.monotonic()`` [s] at mission time 0 (Linux
            ``CLOCK_MONOTONIC``: the same clock in every process of the machine).
        t0_utc: UTC at mission time 0, ISO 8601 with microseconds.
        speed: mission seconds per real second (1 in real time).
    """

    t0_monotonic_s: float
    t0_utc: str
    speed: float = 1.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.t0_monotonic_s) and math.isfinite(self.speed) and self.speed > 0):
            raise ValueError(f"mission clock needs a finite t0 and a positive speed, got "
                             f"t0 {self.t0_monotonic_s!r} s, speed {self.speed!r}")

    @classmethod
    def locate(cls, t0_clock_s: float, clock_now_s: float, speed: float = 1.0) -> MissionClock:
        """Mission time 0 at ``t0_clock_s`` on an injected clock that reads ``clock_now_s`` now and runs
        ``speed`` times real time, placed on the system clocks read now (the two reads microseconds apart)."""
        if not speed > 0:
            raise ValueError(f"mission clock speed must be positive, got {speed!r}")
        mono, wall = time.monotonic(), time.time()
        ahead_s = (t0_clock_s - clock_now_s) / speed  # real seconds from now to mission time 0
        utc = datetime.datetime.fromtimestamp(wall + ahead_s, datetime.UTC).isoformat(timespec="microseconds")
        return cls(mono + ahead_s, utc, speed)

    def mission_time_s(self, monotonic_s: Any) -> Any:
        """Mission time [s] of ``time.monotonic()`` readings [s] (a float or a numpy array)."""
        return (monotonic_s - self.t0_monotonic_s) * self.speed

    def monotonic_s(self, mission_t_s: Any) -> Any:
        """``time.monotonic()`` [s] at mission time ``mission_t_s`` [s] (inverse of :meth:`mission_time_s`)."""
        return self.t0_monotonic_s + mission_t_s / self.speed


@dataclass(frozen=True)
class FlightData:
    """A flight log read back."""

    header: Mapping[str, Any]
    tracks: Mapping[str, FlownTrack]
    replans: tuple[ReplanRecord, ...]
    windows: Mapping[str, tuple[Trajectory, ...]]
    events: tuple[tuple[float, str, str], ...]
    end_reason: str | None = None
    skipped_lines: int = 0
    modes: Mapping[str, tuple[tuple[float, str], ...]] = field(default_factory=dict)
    #: Per vehicle, the samples the plausibility gate rejected (not in ``tracks``).
    untrusted: Mapping[str, int] = field(default_factory=dict)
    #: Per vehicle that took off, whether its landing was confirmed (landed and disarmed).
    landings: Mapping[str, bool] = field(default_factory=dict)
    #: Per vehicle, the landing record's detail ("where, what mode") when not confirmed.
    landing_details: Mapping[str, str] = field(default_factory=dict)
    #: Per vehicle: 3-D 1-sigma position accuracy of its estimate [m] (root sum of squares).
    accuracy_m: Mapping[str, float] = field(default_factory=dict)
    #: Where mission time 0 lies on the system-wide clocks (None in a log from before the line existed).
    clock: MissionClock | None = None
    #: Per vehicle, rows (mission time measured, mission time read, the vehicle's own time [s]) of
    #: its trusted samples (empty in a log from before the fields existed).
    timing: Mapping[str, np.ndarray] = field(default_factory=dict)

    def clock_lag_s(self, vehicle: str, t_from_s: float, t_to_s: float, window_s: float = 1.0) -> float:
        """How far ``vehicle``'s own clock fell behind the ground station's over mission time
        [t_from, t_to] [s]: the growth of (read - vehicle time), taking in each ``window_s`` of
        samples the one read most promptly, beyond the smallest so far. A vehicle whose clock ran
        slow (a SITL build starved of CPU) shows; a backlog the ground station read late for less
        than the window does not (the samples just before it were read on time); 0 without timing fields."""
        rows = self.timing.get(vehicle)
        if rows is None or len(rows) == 0:
            return 0.0
        keep = (rows[:, 0] >= t_from_s) & (rows[:, 0] <= t_to_s)
        if not keep.any():
            return 0.0
        t, d = rows[keep, 0], rows[keep, 1] - rows[keep, 2]
        start = np.searchsorted(t, t - window_s, side="left")
        prompt = np.array([d[i:k + 1].min() for k, i in enumerate(start)])  # the window ending at each sample
        return float(np.max(prompt - np.minimum.accumulate(prompt)))


class _LogReader:
    """What :func:`read_flight_log` has gathered so far, one method per line type."""

    def __init__(self) -> None:
        self.header: dict[str, Any] = {}
        self.samples: dict[str, list[tuple[float, list[float], list[float], float]]] = {}
        self.timing: dict[str, list[tuple[float, float, float]]] = {}
        self.modes: dict[str, list[tuple[float, str]]] = {}
        self.replans: list[ReplanRecord] = []
        self.windows: dict[str, list[Trajectory]] = {}
        self.events: list[tuple[float, str, str]] = []
        self.end_reason: str | None = None
        self.accuracy: dict[str, float] = {}
        self.untrusted: dict[str, int] = {}
        self.landings: dict[str, bool] = {}
        self.landing_details: dict[str, str] = {}
        self.clock: MissionClock | None = None

    def line(self, rec: Mapping[str, Any]) -> None:
        """Take one parsed line (KeyError/TypeError/ValueError when it is malformed)."""
        handler = {"header": self._header, "state": self._state, "replan": self._replan, "event": self._event,
                   "landing": self._landing, "accuracy": self._accuracy, "clock": self._clock,
                   "end": self._end}.get(rec["type"])
        if handler is not None:  # an unknown line type is ignored (a newer writer)
            handler(rec)

    def _header(self, rec: Mapping[str, Any]) -> None:
        self.header = dict(rec)

    def _state(self, rec: Mapping[str, Any]) -> None:
        pos, vel = rec["pos"], rec["vel"]
        if rec.get("trusted", True) is False or None in pos or None in vel:
            self.untrusted[rec["vehicle"]] = self.untrusted.get(rec["vehicle"], 0) + 1
            return
        yaw = rec["yaw"] if rec["yaw"] is not None else math.nan
        self.samples.setdefault(rec["vehicle"], []).append((float(rec["t"]), pos, vel, yaw))
        if rec.get("vt") is not None and rec.get("rx") is not None:
            self.timing.setdefault(rec["vehicle"], []).append((float(rec["t"]), float(rec["rx"]), float(rec["vt"])))
        m = self.modes.setdefault(rec["vehicle"], [])
        if not m or m[-1][1] != rec.get("mode", ""):
            m.append((float(rec["t"]), str(rec.get("mode", ""))))

    def _replan(self, rec: Mapping[str, Any]) -> None:
        self.replans.append(ReplanRecord(rec["vehicle"], float(rec["t_event"]), str(rec["status"]),
                                         float(rec["compute_s"]), rec.get("latency_s"), str(rec.get("message", ""))))
        if "window" in rec:
            self.windows.setdefault(rec["vehicle"], []).append(trajectory_from_doc(rec["window"]))

    def _event(self, rec: Mapping[str, Any]) -> None:
        self.events.append((float(rec["t"]), str(rec["level"]), str(rec["text"])))

    def _landing(self, rec: Mapping[str, Any]) -> None:
        self.landings[rec["vehicle"]] = bool(rec["confirmed"])
        if not rec["confirmed"]:
            pos = rec.get("pos")
            where = "at (" + ", ".join(f"{x:.2f}" for x in pos) + ") m" if pos and None not in pos else "position unknown"
            self.landing_details[rec["vehicle"]] = (
                f"{where}, mode {rec.get('mode') or '?'}, armed {rec.get('armed')}: {rec.get('detail', '')}")

    def _accuracy(self, rec: Mapping[str, Any]) -> None:
        self.accuracy[str(rec["vehicle"])] = math.hypot(float(rec["horiz_m"]), float(rec["vert_m"]))

    def _clock(self, rec: Mapping[str, Any]) -> None:
        self.clock = MissionClock(float(rec["mission_t0_monotonic_s"]), str(rec["mission_t0_utc"]),
                                  float(rec.get("speed", 1.0)))

    def _end(self, rec: Mapping[str, Any]) -> None:
        self.end_reason = str(rec.get("reason", ""))

    def tracks(self) -> dict[str, FlownTrack]:
        """Each vehicle's trusted samples in time order (a repeated timestamp keeps its last sample)."""
        out: dict[str, FlownTrack] = {}
        for veh, rows in self.samples.items():
            rows.sort(key=lambda r: r[0])
            # Telemetry can repeat a timestamp (two messages in one tick): keep the last.
            dedup: dict[float, tuple[float, list[float], list[float], float]] = {r[0]: r for r in rows}
            ordered = [dedup[t] for t in sorted(dedup)]
            if len(ordered) < 2:
                continue
            yaw = np.array([r[3] for r in ordered], dtype=float)
            out[veh] = FlownTrack(veh, np.array([r[0] for r in ordered]), np.array([r[1] for r in ordered], dtype=float),
                                  np.array([r[2] for r in ordered], dtype=float), np.where(np.isfinite(yaw), yaw, 0.0))
        return out


def read_flight_log(path: str | Path) -> FlightData:
    """Parse a flight log; bad lines are counted and skipped, never fatal."""
    reader = _LogReader()
    skipped = 0
    with Path(path).open(encoding="utf-8") as fh:
        for lineno, line in enumerate(fh, 1):
            try:
                reader.line(json.loads(line))
            except (ValueError, KeyError, TypeError) as exc:
                skipped += 1
                log.warning("%s:%d: skipped a bad flight-log line (%s)", path, lineno, exc)
    return FlightData(
        header=reader.header,
        tracks=reader.tracks(),
        replans=tuple(reader.replans),
        windows={k: tuple(v) for k, v in reader.windows.items()},
        events=tuple(reader.events),
        end_reason=reader.end_reason,
        skipped_lines=skipped,
        modes={k: tuple(v) for k, v in reader.modes.items()},
        untrusted=reader.untrusted,
        landings=reader.landings,
        landing_details=reader.landing_details,
        timing={k: np.asarray(v, dtype=float).reshape(-1, 3) for k, v in reader.timing.items()},
        accuracy_m=reader.accuracy,
        clock=reader.clock,
    )
