"""Post-flight report files: verdict JSON, Markdown and a Figure-12-like PNG.

The figure follows the paper's Figure 12: position, velocity and acceleration
of every vehicle over time, the mutual distances against the minimum
separation, the distance to each blade against its band, task windows shaded.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gcs.flight_log import ReplanRecord
from gcs.plan_file import write_json_atomic
from planning.geometry import segment_distance
from planning.requirements import RequirementId
from planning.scenario import Scenario
from planning.trajectory import Trajectory
from planning.verdict import Verdict, verdict_markdown, verdict_to_document


@dataclass(frozen=True)
class ReportFiles:
    """Where the report was written."""

    json: Path
    markdown: Path
    figure: Path


@dataclass(frozen=True)
class FlownMission:
    """What a report shows: the scenario, the flown (and planned) trajectories [m; ENU, mission time], the verdict."""

    scenario: Scenario
    flown: Mapping[str, Trajectory]
    verdict: Verdict
    planned: Mapping[str, Trajectory] | None = None
    replans: tuple[ReplanRecord, ...] = ()


def plot_flight(path: Path, mission: FlownMission) -> Path:
    """Write the PNG figure (one row each for position, velocity, acceleration, then the mutual
    distances and the blade distances when there are any); matplotlib's Agg backend, no display needed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sc, flown, verdict = mission.scenario, mission.flown, mission.verdict
    names = sorted(flown)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    pairs = list(itertools.combinations(names, 2))
    rows = 3 + (1 if pairs else 0) + (1 if sc.blades else 0)
    fig, axes = plt.subplots(rows, 1, figsize=(10, 2.3 * rows), sharex=True, squeeze=False)
    axes = axes[:, 0]
    _plot_states(axes[:3], names, colors, flown, mission.planned)
    if pairs:
        _plot_separation(axes[3], pairs, flown, sc.safety.min_separation_m)
    if sc.blades:
        _plot_blades(axes[-1], sc, names, colors, flown)
    for task in verdict.tasks:
        if task.start_s is None or task.end_s is None or task.vehicle is None:
            continue
        i = names.index(task.vehicle) if task.vehicle in names else 0
        for ax in axes:
            ax.axvspan(task.start_s, task.end_s, color=colors[i % len(colors)], alpha=0.08)
        axes[0].text(task.start_s, axes[0].get_ylim()[1], RequirementId.parse(task.task).subject, fontsize=6, va="top")
    axes[-1].set_xlabel("mission time [s]")
    word = verdict.status.lower() if verdict.status != "VIOLATED" else "VIOLATED"
    fig.suptitle(f"{sc.name}: flown trajectories, formula {word} (robustness {verdict.exact:+.3f} m)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _plot_states(axes: Any, names: list[str], colors: list[str], flown: Mapping[str, Trajectory],
                 planned: Mapping[str, Trajectory] | None) -> None:
    """Position, velocity and acceleration per axis and vehicle (planned positions thin)."""
    labels = [("position [m]", "position_enu_m"), ("velocity [m/s]", "velocity_enu_mps"),
              ("acceleration [m/s^2]", "acceleration_enu_mps2")]
    styles = ["-", "--", ":"]
    for ax, (ylabel, attr) in zip(axes, labels, strict=False):
        for i, name in enumerate(names):
            tr = flown[name]
            data = getattr(tr, attr)
            for axis in range(3):
                ax.plot(tr.t_s, data[:, axis], styles[axis], color=colors[i % len(colors)], lw=1.0,
                        label=f"{name} {'xyz'[axis]}" if ax is axes[0] else None)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    for i, name in enumerate(names):
        if planned and name in planned:
            tr = planned[name]
            for axis in range(3):
                axes[0].plot(tr.t_s, tr.position_enu_m[:, axis], color=colors[i % len(colors)], lw=0.5, alpha=0.5)
    if names:
        axes[0].legend(ncol=max(1, len(names)), fontsize=6, loc="upper right")


def _plot_separation(ax: Any, pairs: list[tuple[str, str]], flown: Mapping[str, Trajectory], min_m: float) -> None:
    """Every pair's distance [m] against the minimum separation."""
    for a, b in pairs:
        d = np.linalg.norm(flown[a].position_enu_m - flown[b].position_enu_m, axis=1)
        ax.plot(flown[a].t_s, d, lw=1.0, label=f"{a}-{b}")
    ax.axhline(min_m, color="red", lw=1.0, ls="--", label="min separation")
    ax.set_ylabel("distance [m]")
    ax.legend(fontsize=6, loc="upper right")
    ax.grid(alpha=0.3)


def _plot_blades(ax: Any, sc: Scenario, names: list[str], colors: list[str], flown: Mapping[str, Trajectory]) -> None:
    """Each assigned vehicle's distance to each blade [m] against the blade's band."""
    for blade in sc.blades:
        for i, name in enumerate(names):
            if name in blade.vehicles:
                d = segment_distance(flown[name].position_enu_m, blade.rotor_shaft, blade.leading_edge)
                ax.plot(flown[name].t_s, d, color=colors[i % len(colors)], lw=1.0, label=f"{name} to {blade.name}")
        ax.axhspan(blade.distance_m - blade.margin_m, blade.distance_m + blade.margin_m, color="green", alpha=0.15)
    ax.set_ylabel("blade distance [m]")
    ax.legend(fontsize=6, loc="upper right")
    ax.grid(alpha=0.3)


def _num(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else round(float(x), 6)


def replans_document(replans: Sequence[ReplanRecord]) -> list[dict[str, Any]]:
    """The flight's replans, JSON-ready (the verdict file's ``replans``)."""
    return [{"vehicle": r.vehicle, "t_event": _num(r.t_event_s), "status": r.status, "compute_s": _num(r.compute_s),
             "latency_s": _num(r.latency_s), "message": r.message} for r in replans]


def replans_markdown(replans: Sequence[ReplanRecord]) -> str:
    """The replans section of the Markdown verdict."""
    lines = ["", f"Replans: {len(replans)}"]
    for r in replans:
        lat = f", first new setpoint after {r.latency_s * 1000:.0f} ms" if r.latency_s is not None else ""
        lines.append(f"- {r.vehicle} at t = {r.t_event_s:.2f} s: {r.status}, compute {r.compute_s * 1000:.0f} ms"
                     f"{lat} {r.message}".rstrip())
    return "\n".join(lines) + "\n"


def write_report(stem: Path, mission: FlownMission) -> ReportFiles:
    """Write ``<stem>.verdict.json``, ``<stem>.verdict.md`` and ``<stem>.png``."""
    doc = verdict_to_document(mission.verdict)
    doc["replans"] = replans_document(mission.replans)
    json_path = write_json_atomic(doc, stem.with_name(stem.name + ".verdict.json"))
    md_path = stem.with_name(stem.name + ".verdict.md")
    md_path.write_text(verdict_markdown(mission.verdict, mission.scenario.name) + replans_markdown(mission.replans),
                       encoding="utf-8")
    fig_path = plot_flight(stem.with_name(stem.name + ".png"), mission)
    return ReportFiles(json_path, md_path, fig_path)
