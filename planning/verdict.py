"""Post-flight verdict: did what was *flown* satisfy the mission formula (2)?

Everything here works on flown tracks (telemetry converted to the scenario's
ENU frame and to mission time by the shell), never on the plan's own
numbers: the plan is only the reference for the tracking error.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from planning.mission import mission_requirements, mission_signals, requirement_robustness
from planning.scenario import Scenario
from planning.stl.exact import robustness_signal
from planning.stl.formula import Always, Eventually
from planning.tasks import Task, TaskKind, scenario_tasks
from planning.trajectory import Trajectory


@dataclass(frozen=True)
class FlownTrack:
    """One vehicle's telemetry in the scenario frame.

    Attributes:
        vehicle: scenario vehicle name.
        t_s: mission time of each sample [s], strictly increasing.
        position_enu_m: (n, 3) position [m; scenario ENU].
        velocity_enu_mps: (n, 3) velocity [m/s; scenario ENU].
        yaw_enu_rad: (n,) heading [rad; ENU, 0 = east, counter-clockwise].
    """

    vehicle: str
    t_s: np.ndarray
    position_enu_m: np.ndarray
    velocity_enu_mps: np.ndarray
    yaw_enu_rad: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.t_s)
        if n < 2:
            raise ValueError(f"{self.vehicle}: a flown track needs at least 2 samples, got {n}")
        if np.any(np.diff(self.t_s) <= 0):
            raise ValueError(f"{self.vehicle}: track times must be strictly increasing")
        for name in ("position_enu_m", "velocity_enu_mps"):
            if np.shape(getattr(self, name)) != (n, 3):
                raise ValueError(f"{self.vehicle}: {name} must have shape ({n}, 3)")


@dataclass(frozen=True)
class ReplanRecord:
    """One replan as the executor saw it."""

    vehicle: str
    t_event_s: float
    status: str
    compute_s: float
    #: From the telemetry sample that crossed the threshold to the first new setpoint [s].
    latency_s: float | None = None
    message: str = ""


@dataclass(frozen=True)
class TaskCompletion:
    """When a task was done in flight, by whom; ``vehicle`` None when it was not done."""

    task: str
    vehicle: str | None
    start_s: float | None
    end_s: float | None


@dataclass(frozen=True)
class Verdict:
    """The post-flight verdict.

    Attributes:
        satisfied: whole formula (2) has positive exact robustness on the flown tracks.
        exact: exact robustness of the whole formula [m].
        requirements: exact robustness of every named requirement [m].
        tasks: per task, who did it and when (from the flown tracks).
        min_separation_m: smallest distance between two vehicles, with the pair and time.
        max_tracking_error_m: per vehicle, largest distance from the reference plan [m].
        replans: every replan of the flight.
        flight_end: how the flight ended (completed, interrupted, link lost...).
        accuracy_m: per vehicle, the 3-D 1-sigma accuracy of the position
            estimate the tracks come from [m] (empty: not known).
        not_verified: requirements met on the tracks by less than the
            estimate's accuracy (the largest of the fleet's): the telemetry
            cannot tell them from a violation. The flight is then not
            SATISFIED but NOT VERIFIED.
    """

    satisfied: bool
    exact: float
    requirements: Mapping[str, float]
    tasks: tuple[TaskCompletion, ...]
    min_separation_m: float
    min_separation_pair: tuple[str, str] | None
    min_separation_t_s: float | None
    max_tracking_error_m: Mapping[str, float]
    replans: tuple[ReplanRecord, ...] = field(default_factory=tuple)
    #: How the flight ended, from the flight log (None when not known).
    flight_end: str | None = None
    accuracy_m: Mapping[str, float] = field(default_factory=dict)
    not_verified: Mapping[str, float] = field(default_factory=dict)

    @property
    def status(self) -> str:
        """``SATISFIED``, ``NOT VERIFIED`` (every margin positive, some below the accuracy) or ``VIOLATED``."""
        if self.satisfied:
            return "SATISFIED"
        return "NOT VERIFIED" if self.exact > 0 and self.not_verified else "VIOLATED"

    def violated(self) -> dict[str, float]:
        """Requirements not satisfied on the flown tracks, worst first."""
        bad = {k: v for k, v in self.requirements.items() if not v > 0}
        return dict(sorted(bad.items(), key=lambda kv: kv[1]))


def resample_track(track: FlownTrack, dt_s: float, horizon_s: float) -> Trajectory:
    """The track on the grid 0, dt, ..., horizon (linear interpolation).

    Before the first and after the last sample the track holds its first and
    last state: a vehicle that stopped reporting is *not* assumed to have done
    anything afterwards. Acceleration is the forward difference of velocity
    [m/s^2; ENU], zero on the last sample.
    """
    n = int(round(horizon_s / dt_s))
    t = np.arange(n + 1) * dt_s
    pos = np.column_stack([np.interp(t, track.t_s, track.position_enu_m[:, i]) for i in range(3)])
    vel = np.column_stack([np.interp(t, track.t_s, track.velocity_enu_mps[:, i]) for i in range(3)])
    # Unwrap before interpolating so that a heading crossing +-pi does not spin.
    yaw = np.interp(t, track.t_s, np.unwrap(np.asarray(track.yaw_enu_rad, dtype=float)))
    yaw = (yaw + math.pi) % (2 * math.pi) - math.pi
    acc = np.zeros_like(vel)
    acc[:-1] = np.diff(vel, axis=0) / dt_s
    return Trajectory(t, pos, vel, acc, yaw)


def _in_task(task: Task, scenario: Scenario, pos: np.ndarray) -> np.ndarray:
    """Boolean per sample: inside the task region (and the blade band for blade sides)."""
    lo = np.asarray(task.region.lo)
    hi = np.asarray(task.region.hi)
    inside = np.all((pos >= lo) & (pos <= hi), axis=1)
    if task.kind is TaskKind.BLADE_SIDE and task.blade is not None:
        blade = next(b for b in scenario.blades if b.name == task.blade)
        d = segment_distance(pos, np.asarray(blade.rotor_shaft), np.asarray(blade.leading_edge))
        inside &= np.abs(d - blade.distance_m) <= blade.margin_m
    return inside


def segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance [m] from each row of ``p`` (n, 3) to the segment a-b."""
    ab = b - a
    s = np.clip(((p - a) @ ab) / float(ab @ ab), 0.0, 1.0)
    return np.linalg.norm(p - (a + s[:, None] * ab), axis=1)


def task_completions(scenario: Scenario, trajectories: Mapping[str, Trajectory]) -> tuple[TaskCompletion, ...]:
    """For each task, the first capable vehicle that stayed in it for the task's duration."""
    dt = scenario.timing.dt_s
    out: list[TaskCompletion] = []
    for task in scenario_tasks(scenario):
        need = scenario.timing.steps(task.duration_s)
        best: tuple[float, str] | None = None
        for veh in task.vehicles:
            if veh not in trajectories:
                continue
            inside = _in_task(task, scenario, trajectories[veh].position_enu_m)
            run = 0
            for k, flag in enumerate(inside):
                run = run + 1 if flag else 0
                if run > need:
                    start = (k - need) * dt
                    if best is None or start < best[0]:
                        best = (start, veh)
                    break
        if best is None:
            out.append(TaskCompletion(task.name, None, None, None))
        else:
            out.append(TaskCompletion(task.name, best[1], best[0], best[0] + need * dt))
    return tuple(out)


def flight_verdict(
    scenario: Scenario,
    tracks: Mapping[str, FlownTrack],
    reference: Mapping[str, Trajectory],
    replans: Sequence[ReplanRecord] = (),
    flight_end: str | None = None,
    accuracy_m: Mapping[str, float] | None = None,
) -> Verdict:
    """The verdict of a flight from its tracks, against the final reference plans.

    With ``accuracy_m`` (per vehicle, 3-D 1-sigma [m]) a requirement whose
    robustness is positive but below the fleet's largest accuracy is "not
    verified", and the flight is not SATISFIED.
    """
    acc = dict(accuracy_m or {})
    dt, horizon = scenario.timing.dt_s, scenario.timing.horizon_s
    flown = {name: resample_track(tr, dt, horizon) for name, tr in tracks.items()}
    missing = [v for v in scenario.vehicle_names if v not in flown]
    if missing:
        # A vehicle with no telemetry at all cannot have satisfied anything: it is
        # reported as a violated requirement rather than silently skipped.
        reqs = {f"telemetry:{v}": -math.inf for v in missing}
        return Verdict(False, -math.inf, reqs, (), math.nan, None, None, {}, tuple(replans), flight_end, acc)
    reqs = dict(requirement_robustness(scenario, flown))
    exact = min(reqs.values()) if reqs else math.nan
    resolution = max(acc.values(), default=0.0)
    not_verified = {k: v for k, v in reqs.items() if 0 < v < resolution}
    best_d, pair, t_min = math.inf, None, None
    for a, b in itertools.combinations(sorted(flown), 2):
        d = np.linalg.norm(flown[a].position_enu_m - flown[b].position_enu_m, axis=1)
        k = int(np.argmin(d))
        if d[k] < best_d:
            best_d, pair, t_min = float(d[k]), (a, b), float(flown[a].t_s[k])
    errors: dict[str, float] = {}
    for name, traj in flown.items():
        ref = reference.get(name)
        if ref is None:
            continue
        ref_pos = np.array([ref.sample(float(t)).position_enu_m for t in traj.t_s])
        errors[name] = float(np.max(np.linalg.norm(traj.position_enu_m - ref_pos, axis=1)))
    return Verdict(
        satisfied=bool(exact > 0) and not not_verified,
        exact=float(exact),
        requirements=reqs,
        tasks=task_completions(scenario, flown),
        min_separation_m=best_d,
        min_separation_pair=pair,
        min_separation_t_s=t_min,
        max_tracking_error_m=errors,
        replans=tuple(replans),
        flight_end=flight_end,
        accuracy_m=acc,
        not_verified=not_verified,
    )


def requirement_signals(
    scenario: Scenario, trajectories: Mapping[str, Trajectory]
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per named requirement of formula (2): (mission times [s], robustness [m]) over the flight.

    The value at time t is the exact robustness at t of the requirement's
    body: for an "always" requirement (workspace, obstacles, separation,
    home) its instantaneous margin, for a task ("eventually") the margin of
    doing the task starting at t. The requirement's own robustness is the
    minimum (always) or maximum (eventually) of this signal over its interval.
    """
    signals = mission_signals(scenario, trajectories)
    dt = scenario.timing.dt_s
    out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for name, (formula, _weight) in mission_requirements(scenario).items():
        body = formula.child if isinstance(formula, (Always, Eventually)) else formula
        values = robustness_signal(body, signals)
        out[name] = (np.arange(values.shape[0]) * dt, values)
    return out


def _num(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else round(float(x), 6)


def verdict_to_document(verdict: Verdict) -> dict[str, Any]:
    """JSON-ready form of a verdict (non-finite numbers become null)."""
    return {
        "satisfied": verdict.satisfied,
        "status": verdict.status,
        "flight_end": verdict.flight_end,
        "accuracy_m": {k: _num(v) for k, v in verdict.accuracy_m.items()},
        "not_verified": {k: _num(v) for k, v in verdict.not_verified.items()},
        "exact": _num(verdict.exact),
        "requirements": {k: _num(v) for k, v in verdict.requirements.items()},
        "violated": {k: _num(v) for k, v in verdict.violated().items()},
        "tasks": [
            {"task": t.task, "vehicle": t.vehicle, "start": _num(t.start_s), "end": _num(t.end_s)}
            for t in verdict.tasks
        ],
        "min_separation": {
            "distance_m": _num(verdict.min_separation_m),
            "pair": list(verdict.min_separation_pair) if verdict.min_separation_pair else None,
            "t": _num(verdict.min_separation_t_s),
        },
        "max_tracking_error_m": {k: _num(v) for k, v in verdict.max_tracking_error_m.items()},
        "replans": [
            {
                "vehicle": r.vehicle,
                "t_event": _num(r.t_event_s),
                "status": r.status,
                "compute_s": _num(r.compute_s),
                "latency_s": _num(r.latency_s),
                "message": r.message,
            }
            for r in verdict.replans
        ],
    }


def verdict_markdown(verdict: Verdict, scenario_name: str) -> str:
    """A short Markdown report of the verdict."""
    lines = [f"# Post-flight verdict: {scenario_name}", ""]
    word = verdict.status
    lines.append(f"**{word}**: exact robustness of the mission formula {verdict.exact:+.3f} m (flown tracks).")
    if verdict.accuracy_m:
        accs = ", ".join(f"{k} {v:.2f} m" for k, v in sorted(verdict.accuracy_m.items()))
        lines += ["", f"Position estimate accuracy (3-D, 1 sigma, as the vehicles reported it): {accs}. "
                  "A requirement met by less than the largest is not verified."]
    if verdict.flight_end is not None:
        lines += ["", f"Flight ended: {verdict.flight_end}."]
    lines += ["", "| requirement | robustness [m] |", "|---|---:|"]
    for k, v in sorted(verdict.requirements.items(), key=lambda kv: kv[1]):
        mark = " **not verified**" if k in verdict.not_verified else ("" if v > 0 else " **violated**")
        lines.append(f"| {k} | {v:+.3f}{mark} |")
    lines += ["", "| task | vehicle | start [s] | end [s] |", "|---|---|---:|---:|"]
    for t in verdict.tasks:
        if t.vehicle is None:
            lines.append(f"| {t.task} | **not done** | | |")
        else:
            lines.append(f"| {t.task} | {t.vehicle} | {t.start_s:.2f} | {t.end_s:.2f} |")
    lines.append("")
    if verdict.min_separation_pair:
        a, b = verdict.min_separation_pair
        lines.append(
            f"Minimum separation {verdict.min_separation_m:.2f} m ({a}-{b} at t = {verdict.min_separation_t_s:.2f} s)."
        )
    for k, v in sorted(verdict.max_tracking_error_m.items()):
        lines.append(f"- max tracking error {k}: {v:.2f} m")
    lines += ["", f"Replans: {len(verdict.replans)}"]
    for r in verdict.replans:
        lat = f", first new setpoint after {r.latency_s * 1000:.0f} ms" if r.latency_s is not None else ""
        lines.append(f"- {r.vehicle} at t = {r.t_event_s:.2f} s: {r.status}, compute {r.compute_s * 1000:.0f} ms{lat} {r.message}".rstrip())
    return "\n".join(lines) + "\n"
