"""The operator console while flying: a live table on a terminal, log lines otherwise."""

from __future__ import annotations

import collections
import math
import sys
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TextIO

from rich.console import Console, Group
from rich.live import Live
from rich.table import Table
from rich.text import Text


@dataclass(frozen=True)
class VehicleStatus:
    """What the operator sees of one vehicle."""

    name: str
    mode: str
    armed: bool
    link_age_s: float
    error_m: float
    task: str
    replans: int
    last_replan_ms: float | None
    battery_pct: float | None = None
    #: Last replan: from the deviating sample to its first setpoint on the wire [ms].
    last_latency_ms: float | None = None


@dataclass(frozen=True)
class FleetStatus:
    """One refresh of the console."""

    mission_t_s: float
    horizon_s: float
    phase: str
    vehicles: Sequence[VehicleStatus]


class ConsoleView:
    """Live view; thread-safe. Events scroll below the table (last ``keep`` shown)."""

    def __init__(self, stream: TextIO | None = None, keep: int = 10, threshold_m: float = 1.0) -> None:
        self._stream = stream or sys.stderr
        self._console = Console(file=self._stream, highlight=False)
        self._live_mode = self._console.is_terminal
        self._events: collections.deque[str] = collections.deque(maxlen=keep)
        self._lock = threading.Lock()
        self._status: FleetStatus | None = None
        self._live: Live | None = None
        self._threshold = threshold_m

    def __enter__(self) -> ConsoleView:
        if self._live_mode:
            self._live = Live(self._render(), console=self._console, refresh_per_second=8, transient=False)
            self._live.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        if self._live is not None:
            self._live.update(self._render())
            self._live.__exit__(None, None, None)
            self._live = None

    def event(self, t_s: float, text: str, level: str = "INFO") -> None:
        """An event line: scrolls under the table, or is printed as a log line."""
        line = f"[{t_s:7.2f} s] {level:<5} {text}"
        with self._lock:
            self._events.append(line)
        if self._live is None:
            print(line, file=self._stream, flush=True)
        else:
            self._live.update(self._render())

    def update(self, status: FleetStatus) -> None:
        """New vehicle states (called a few times per second)."""
        with self._lock:
            self._status = status
        if self._live is not None:
            self._live.update(self._render())

    def _render(self) -> Group:
        with self._lock:
            status = self._status
            events = list(self._events)
        table = Table(expand=False, title_justify="left")
        title = "waiting for the fleet"
        if status is not None:
            title = f"mission clock {status.mission_t_s:6.2f} / {status.horizon_s:.1f} s   {status.phase}"
        table.title = title
        for col in ("vehicle", "mode", "armed", "link", "error [m]", "task", "replans", "battery"):
            table.add_column(col)
        if status is not None:
            for v in status.vehicles:
                link = "LOST" if v.link_age_s > 1.5 else f"{v.link_age_s * 1000:.0f} ms"
                err_style = "red" if v.error_m > self._threshold else "green"
                err = f"[{err_style}]{v.error_m:.2f}[/{err_style}]" if math.isfinite(v.error_m) else "-"
                rp = f"{v.replans}"
                if v.last_replan_ms is not None:
                    lat = f", {v.last_latency_ms:.0f} ms to wire" if v.last_latency_ms is not None else ""
                    rp += f" ({v.last_replan_ms:.0f} ms{lat})"

                bat = f"{v.battery_pct:.0f}%" if v.battery_pct is not None else "-"
                table.add_row(v.name, v.mode, "yes" if v.armed else "no", link, err, v.task or "-", rp, bat)
        return Group(table, Text("\n".join(events)))
