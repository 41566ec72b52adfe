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

from fleet_types import wrap_angle
from planning.geometry import segment_distance
from planning.mission import mission_requirements, mission_signals, requirement_robustness
from planning.requirements import RequirementId, RequirementKind, is_task_requirement
from planning.scenario import Scenario
from planning.stl.exact import robustness_signal
from planning.stl.formula import Always, Eventually
from planning.tasks import Task, scenario_tasks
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
    #: How the flight ended, from the flight log (None when not known).
    flight_end: str | None = None
    accuracy_m: Mapping[str, float] = field(default_factory=dict)
    not_verified: Mapping[str, float] = field(default_factory=dict)

    #: Vehicles whose landing was not confirmed (landed and disarmed): the flight is never SATISFIED then.
    landing_unconfirmed: tuple[str, ...] = ()
    #: Per vehicle, telemetry samples the ground station did not trust (left out of the tracks).
    untrusted_samples: Mapping[str, int] = field(default_factory=dict)
    #: Per vehicle, telemetry gaps longer than :data:`MAX_GAP_S` inside the mission, as (start, end) [s]:
    #: no task is credited across one.
    telemetry_gaps: Mapping[str, tuple[tuple[float, float], ...]] = field(default_factory=dict)
    @property
    def status(self) -> str:
        """``SATISFIED``, ``NOT VERIFIED`` (every margin positive, some below the accuracy) or ``VIOLATED``
        (a margin not positive, or a landing not confirmed)."""
        if self.satisfied:
            return "SATISFIED"
        if self.landing_unconfirmed:
            return "VIOLATED"
        return "NOT VERIFIED" if self.exact > 0 and self.not_verified else "VIOLATED"

    def violated(self) -> dict[str, float]:
        """Requirements not satisfied on the flown tracks, worst first."""
        bad = {k: v for k, v in self.requirements.items() if not v > 0}
        return dict(sorted(bad.items(), key=lambda kv: kv[1]))


#: A hole between two trusted telemetry samples longer than this is a gap [s]:
#: what the vehicle did inside it is not known, so no task is credited there.
MAX_GAP_S = 0.5


def telemetry_gaps(track: FlownTrack, horizon_s: float, max_gap_s: float = MAX_GAP_S) -> tuple[tuple[float, float], ...]:
    """Intervals [s] of [0, horizon] with no trusted sample for more than ``max_gap_s``."""
    t = np.concatenate([[min(0.0, float(track.t_s[0]))], track.t_s, [max(horizon_s, float(track.t_s[-1]))]])
    t = np.clip(t, 0.0, horizon_s)
    out = []
    for a, b in zip(t[:-1], t[1:], strict=True):
        if b - a > max_gap_s:
            out.append((float(a), float(b)))
    return tuple(out)


def _gap_mask(t_grid: np.ndarray, gaps: Sequence[tuple[float, float]]) -> np.ndarray:
    mask = np.zeros(t_grid.shape[0], dtype=bool)
    for a, b in gaps:
        mask |= (t_grid > a) & (t_grid < b)
    return mask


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
    yaw = wrap_angle(yaw)
    acc = np.zeros_like(vel)
    acc[:-1] = np.diff(vel, axis=0) / dt_s
    return Trajectory(t, pos, vel, acc, yaw)


def _in_task(task: Task, scenario: Scenario, pos: np.ndarray) -> np.ndarray:
    """Boolean per sample: inside the task region (and the blade band for blade sides)."""
    lo = np.asarray(task.region.lo)
    hi = np.asarray(task.region.hi)
    inside = np.all((pos >= lo) & (pos <= hi), axis=1)
    if task.kind is RequirementKind.BLADE and task.blade is not None:
        blade = next(b for b in scenario.blades if b.name == task.blade)
        d = segment_distance(pos, blade.rotor_shaft, blade.leading_edge)
        inside &= np.abs(d - blade.distance_m) <= blade.margin_m
    return inside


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
    flight_end: str | None = None,
    accuracy_m: Mapping[str, float] | None = None,
    *,
    landings: Mapping[str, bool] | None = None,
    untrusted: Mapping[str, int] | None = None,
) -> Verdict:
    """The verdict of a flight from its (trusted) tracks, against the final reference plans.

    Args:
        accuracy_m: per vehicle, 3-D 1-sigma [m]: a requirement whose
            robustness is positive but below the fleet's largest accuracy is
            "not verified", and the flight is not SATISFIED.
        landings: per vehicle, whether its landing was confirmed; None when not
            known (e.g. a plan check without a flight). Given, a vehicle missing
            from it or False makes the verdict VIOLATED whatever the robustness.
        untrusted: per vehicle, samples left out because the ground station did not trust them.

    Tasks are not credited across telemetry gaps (:data:`MAX_GAP_S`): the
    task requirements are evaluated with the vehicle taken as absent during a gap.
    """
    acc = dict(accuracy_m or {})
    dt, horizon = scenario.timing.dt_s, scenario.timing.horizon_s
    flown = {name: resample_track(tr, dt, horizon) for name, tr in tracks.items()}
    unconfirmed = tuple(v for v in scenario.vehicle_names if landings is not None and not landings.get(v, False))
    untrusted_doc = {k: int(v) for k, v in (untrusted or {}).items() if v}
    missing = [v for v in scenario.vehicle_names if v not in flown]
    if missing:
        # A vehicle with no telemetry at all cannot have satisfied anything: it is
        # reported as a violated requirement rather than silently skipped.
        reqs = {str(RequirementId(RequirementKind.TELEMETRY, v)): -math.inf for v in missing}
        return Verdict(False, -math.inf, reqs, (), math.nan, None, None, {}, flight_end, acc,
                       landing_unconfirmed=unconfirmed, untrusted_samples=untrusted_doc)
    gaps = {n: telemetry_gaps(tr, horizon) for n, tr in tracks.items()}
    reqs, task_tracks = _requirements_over_gaps(scenario, flown, gaps)
    exact = min(reqs.values()) if reqs else math.nan
    resolution = max(acc.values(), default=0.0)
    not_verified = {k: v for k, v in reqs.items() if 0 < v < resolution}
    best_d, pair, t_min = _closest_pair(flown)
    errors = {name: _max_tracking_error(traj, reference[name]) for name, traj in flown.items() if name in reference}
    return Verdict(
        satisfied=bool(exact > 0) and not not_verified and not unconfirmed,
        exact=float(exact),
        requirements=reqs,
        tasks=task_completions(scenario, task_tracks),
        min_separation_m=best_d,
        min_separation_pair=pair,
        min_separation_t_s=t_min,
        max_tracking_error_m=errors,
        flight_end=flight_end,
        accuracy_m=acc,
        not_verified=not_verified,
        landing_unconfirmed=unconfirmed,
        untrusted_samples=untrusted_doc,
        telemetry_gaps={k: v for k, v in gaps.items() if v},
    )


def _requirements_over_gaps(scenario: Scenario, flown: Mapping[str, Trajectory],
                            gaps: Mapping[str, Sequence[tuple[float, float]]]
                            ) -> tuple[dict[str, float], Mapping[str, Trajectory]]:
    """Every requirement's exact robustness [m] on the flown tracks, tasks judged with each vehicle
    "nowhere" inside its telemetry gaps (only what telemetry showed can do a task); and the tracks
    the tasks were judged on."""
    reqs = dict(requirement_robustness(scenario, flown))
    if not any(gaps.values()):
        return reqs, flown
    absent = {}
    for n, traj in flown.items():
        mask = _gap_mask(traj.t_s, gaps[n])
        pos = traj.position_enu_m.copy()
        pos[mask] = np.asarray(scenario.workspace.hi, dtype=float) + 1e3
        absent[n] = Trajectory(traj.t_s, pos, traj.velocity_enu_mps, traj.acceleration_enu_mps2, traj.yaw_enu_rad)
    for req, rho in requirement_robustness(scenario, absent).items():
        if is_task_requirement(req):
            reqs[req] = min(reqs[req], rho)
    return reqs, absent


def _closest_pair(flown: Mapping[str, Trajectory]) -> tuple[float, tuple[str, str] | None, float | None]:
    """The smallest distance [m] between two vehicles over the flight, which pair, and when [s]."""
    best_d, pair, t_min = math.inf, None, None
    for a, b in itertools.combinations(sorted(flown), 2):
        d = np.linalg.norm(flown[a].position_enu_m - flown[b].position_enu_m, axis=1)
        k = int(np.argmin(d))
        if d[k] < best_d:
            best_d, pair, t_min = float(d[k]), (a, b), float(flown[a].t_s[k])
    return best_d, pair, t_min


def _max_tracking_error(flown: Trajectory, reference: Trajectory) -> float:
    """Largest distance [m] between the flown samples and the reference at the same mission times."""
    ref_pos = np.array([reference.sample(float(t)).position_enu_m for t in flown.t_s])
    return float(np.max(np.linalg.norm(flown.position_enu_m - ref_pos, axis=1)))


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
        "landing_unconfirmed": list(verdict.landing_unconfirmed),
        "untrusted_samples": dict(verdict.untrusted_samples),
        "telemetry_gaps": {k: [list(g) for g in v] for k, v in verdict.telemetry_gaps.items()},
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
    if verdict.landing_unconfirmed:
        lines += ["", "**Landing not confirmed** (landed and disarmed) for " + ", ".join(verdict.landing_unconfirmed)
                  + ": the flight cannot be SATISFIED."]
    for k, n in sorted(verdict.untrusted_samples.items()):
        lines.append(f"- {k}: {n} telemetry sample(s) not trusted (left out of the track)")
    for k, gaps in sorted(verdict.telemetry_gaps.items()):
        spans = ", ".join(f"{a:.2f}-{b:.2f} s" for a, b in gaps)
        lines.append(f"- {k}: telemetry gaps {spans} (no task credited there; safety not verified there)")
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
    return "\n".join(lines) + "\n"
