"""Operator-facing tables of requirement robustness (used by plan, check, report)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import TextIO

from rich.console import Console
from rich.table import Table


def status_of(rho: float, margin: float, tolerance: float = 0.0) -> str:
    """``ok`` above the margin, ``thin`` in (0, margin], ``VIOLATED`` otherwise; with a
    ``tolerance``, a value in [-tolerance, 0] (a limit ridden exactly, to rounding) is ``at limit``."""
    if not math.isfinite(rho) or rho < -tolerance or (rho <= 0.0 and tolerance == 0.0):
        return "VIOLATED"
    if rho <= 0.0:
        return "at limit"
    return "ok" if rho >= margin else "thin"


def requirements_table(
    requirements: Mapping[str, float], margin: float, title: str = "requirements",
    tolerances: Mapping[str, float] | None = None,
) -> Table:
    """A rich table: requirement, exact robustness [m], status; worst first. ``tolerances``: per
    name, how far below 0 still counts as on the limit (the vehicle-limit margins' own tolerance)."""
    table = Table(title=title, title_justify="left")
    table.add_column("requirement")
    table.add_column("robustness [m]", justify="right")
    table.add_column("status")
    for name, rho in sorted(requirements.items(), key=lambda kv: (kv[1], kv[0])):
        st = status_of(rho, margin, (tolerances or {}).get(name, 0.0))
        style = {"ok": "green", "thin": "yellow", "at limit": "yellow", "VIOLATED": "bold red"}[st]
        table.add_row(name, f"{rho:+.3f}", f"[{style}]{st}[/{style}]")
    return table


def print_requirements(
    requirements: Mapping[str, float], margin: float, stream: TextIO, title: str = "requirements",
    tolerances: Mapping[str, float] | None = None,
) -> None:
    """Print the table to ``stream`` (colours only on a terminal)."""
    Console(file=stream, highlight=False).print(requirements_table(requirements, margin, title, tolerances))


def violation_lines(requirements: Mapping[str, float]) -> list[str]:
    """One line per violated requirement: ``VIOLATED target:T3: robustness -0.120 m``."""
    bad = sorted(
        ((k, v) for k, v in requirements.items() if not (math.isfinite(v) and v > 0)),
        key=lambda kv: kv[1],
    )
    return [f"VIOLATED {k}: robustness {v:+.3f} m" for k, v in bad]
