"""Margins of the mission requirements with every choice fixed from the seed.

The epigraph stage maximises ``t`` subject to ``margin >= t`` for every row
of the margins built here. Each row is a lower bound of the exact robustness
of one requirement at one sample, so ``t`` at the optimum is a certified lower
bound of the exact robustness of formula (2):

- workspace, target and blade-side boxes, home: ``p - lo`` and ``hi - p`` per
  axis (linear);
- obstacles: the exact robustness of "outside the box" is the max over its six
  faces of the signed face distances; we fix one face per sample (linear, and
  a lower bound of the max);
- separation: ``n_k . (p_i - p_j) - Gamma_dis`` with ``n_k`` the unit vector
  between the two seed positions at sample k: linear, and a lower bound of
  ``|p_i - p_j| - Gamma_dis`` (Cauchy-Schwarz), so the bound stays certified
  and the rows add nothing to the Hessian (at 6 vehicles, with the vehicles
  waiting near their homes, exact ``|p_i - p_j|`` rows made every IPOPT
  iteration six times dearer). The refine pass re-linearises at its start;
- blade band: ``dist - (Gamma - eps)`` and ``(Gamma + eps) - dist`` with the
  distance to the blade segment, over the blade-side window only;
- ``eventually``/``or`` are fixed to the seed's vehicle and visit window,
  turning each task into box constraints on positions in that window.

Choosing from the seed (which ignores obstacles and other vehicles) is done
so that the fixed choices are reachable: a run of samples where the seed
cuts through an obstacle gets *one* face for the whole run, the face needing
the least total push and leaving room inside the workspace.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import casadi as ca
import numpy as np

from planning.geometry import box_inside_margin, segment_distance
from planning.plan import VehiclePlan
from planning.plan_checks import trajectory_limit_margins
from planning.requirements import RequirementId, RequirementKind
from planning.scenario import Blade, Box, Scenario
from planning.stl.casadi_backend import CasadiOps
from planning.tasks import Task, TaskWindow, scenario_tasks
from planning.trajectory import true_runs
from planning.transcription import DecisionLayout, FleetTranscription

#: Seed samples less than this outside an obstacle (or inside it) share one fixed face [m].
FACE_RUN_DISTANCE_M = 0.05
#: A face is admissible for such a run if it leaves this much room to the workspace wall [m].
FACE_ROOM_M = 0.6


@dataclass(frozen=True, eq=False)
class MarginRows:
    """Symbolic margins of one named requirement: each row is a lower bound of its robustness [m]."""

    requirement: str
    rows: ca.SX


@dataclass(frozen=True)
class FixedChoice:
    """A task fixed to a vehicle and the sample interval [k_start, k_end] (inclusive)."""

    task: str
    vehicle: str
    k_start: int
    k_end: int


def _blade_band_rows(pos: ca.SX, blade: Blade) -> ca.SX:
    """Both sides of the blade band at positions ``pos`` (3 x k): ``dist - (Gamma - eps)``, ``(Gamma + eps) - dist``."""
    d = segment_distance(pos.T, blade.rotor_shaft, blade.leading_edge, ops=CasadiOps)
    return ca.vertcat(d - (blade.distance_m - blade.margin_m), (blade.distance_m + blade.margin_m) - d)


def _task_margin_numpy(p: np.ndarray, task: Task, blade: Blade | None) -> np.ndarray:
    """Exact robustness [m] of being in ``task`` (and its blade band) at each row of ``p`` (n, 3)."""
    m = box_inside_margin(p, task.region.lo, task.region.hi)
    if blade is not None:
        d = segment_distance(p, blade.rotor_shaft, blade.leading_edge)
        m = np.minimum(m, np.minimum(d - (blade.distance_m - blade.margin_m), blade.distance_m + blade.margin_m - d))
    return m


def _best_subwindow(margin: np.ndarray, k_lo: int, k_hi: int, length: int, n_steps: int) -> int:
    """Start k in [k_lo, k_hi - length] maximising the seed's min margin over [k, k + length]."""
    k_lo = max(0, min(k_lo, n_steps - length))
    k_hi = max(k_lo + length, min(k_hi, n_steps))
    starts = np.arange(k_lo, k_hi - length + 1)
    if starts.size == 0:
        return k_lo
    windows = np.lib.stride_tricks.sliding_window_view(margin[k_lo:k_hi + 1], length + 1)
    return int(starts[int(np.argmax(windows.min(axis=1)[: starts.size]))])


def fix_task_windows(scenario: Scenario, seed: Mapping[str, VehiclePlan]) -> tuple[FixedChoice, ...]:
    """Each task's vehicle and sample window, taken from the seed's task windows.

    When the seed's window is longer than the task needs, the sub-window where
    the seed is deepest inside the task region is chosen. A task missing from
    the seed is left out (its requirement then fails and is reported).
    """
    dt = scenario.timing.dt_s
    n = scenario.timing.n_steps
    tasks = {t.name: t for t in scenario_tasks(scenario)}
    blades = {b.name: b for b in scenario.blades}
    out: list[FixedChoice] = []
    seen: set[str] = set()
    for vname, vp in seed.items():
        p = vp.trajectory.position_enu_m
        for w in vp.tasks:
            task = tasks.get(w.task)
            if task is None or w.task in seen:
                continue
            seen.add(w.task)
            length = scenario.timing.steps(task.duration_s)
            blade = blades[task.blade] if task.kind is RequirementKind.BLADE and task.blade else None
            margin = _task_margin_numpy(p, task, blade)
            k0 = _best_subwindow(margin, int(round(w.start_s / dt)), int(round(w.end_s / dt)), length, n)
            out.append(FixedChoice(w.task, vname, k0, k0 + length))
    return tuple(out)


def reach_radius(t_s: np.ndarray, horizon_s: float, max_velocity_mps: np.ndarray,
                 max_acceleration_mps2: np.ndarray) -> np.ndarray:
    """Per sample and axis, how far from home a vehicle can be [m] (N+1, 3).

    Starting from home at rest at 0 and back at home at rest at ``horizon_s``,
    the per-axis displacement at ``t`` is at most the distance covered
    accelerating from rest at the limits for ``min(t, horizon_s - t)``. A
    necessary condition only (used to exclude obstacle faces nobody can reach).
    """
    tau = np.minimum(t_s, horizon_s - t_s)[:, None]
    v = np.asarray(max_velocity_mps, dtype=float)[None, :]
    a = np.asarray(max_acceleration_mps2, dtype=float)[None, :]
    t_sat = v / a
    return np.where(tau <= t_sat, 0.5 * a * tau**2, v * tau - 0.5 * v * v / a)


def reachable_faces(home_enu_m: np.ndarray, radius_m: np.ndarray, obstacle: Box) -> np.ndarray:
    """(N+1, 6) whether the vehicle can be outside each face (lower x y z, upper x y z) at each sample."""
    home = np.asarray(home_enu_m, dtype=float)[None, :]
    lower = home - radius_m <= np.asarray(obstacle.lo)[None, :]
    upper = home + radius_m >= np.asarray(obstacle.hi)[None, :]
    return np.hstack([lower, upper])


def fix_obstacle_faces(seed_pos: np.ndarray, obstacle: Box, workspace: Box,
                       reachable: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per sample, the obstacle face to stay outside of: (axis (n,), sign (n,) +1 upper / -1 lower).

    Where the seed is outside, the face it is farthest outside of (a seed that
    goes around the obstacle switches faces where two are equally far, so the
    choice is continuous). In a run of samples where the seed cuts through or
    grazes the obstacle (less than :data:`FACE_RUN_DISTANCE_M` outside), one
    face for the whole run: the admissible face (with room between it and the
    workspace boundary) needing the least total push, so consecutive samples
    never have to jump between opposite faces.

    ``reachable`` (n, 6) excludes the faces the vehicle cannot be outside of
    at a sample (:func:`reachable_faces`): a seed that does not obey the limits
    (a route squeezed into a horizon too short for it) may be far beyond a
    face the vehicle cannot reach in time, and fixing that face would make
    the stage infeasible. A sample where no face is reachable keeps all.
    """
    lo = np.asarray(obstacle.lo)
    hi = np.asarray(obstacle.hi)
    faces = np.hstack([lo - seed_pos, seed_pos - hi])  # (n, 6): faces 0-2 lower, 3-5 upper
    if reachable is not None:
        usable = reachable & np.any(reachable, axis=1, keepdims=True) | ~np.any(reachable, axis=1, keepdims=True)
        faces = np.where(usable, faces, -np.inf)
    best = np.argmax(faces, axis=1)
    room = np.concatenate([lo - np.asarray(workspace.lo), np.asarray(workspace.hi) - hi])
    admissible = room > FACE_ROOM_M
    close = faces.max(axis=1) < FACE_RUN_DISTANCE_M
    for k, k_end in true_runs(close):
        base = np.maximum(0.0, FACE_ROOM_M - faces[k:k_end + 1]).sum(axis=0)
        unreachable = np.isinf(base)
        push = np.where(admissible, base, np.inf)
        if np.all(np.isinf(push)):
            push = base
        if np.all(np.isinf(push)):
            push = np.where(unreachable, np.inf, 0.0)
        best[k:k_end + 1] = int(np.argmin(push))
    return best % 3, np.where(best >= 3, 1.0, -1.0)


@dataclass(frozen=True, eq=False)
class LinearRows:
    """Single-variable linear margins ``sign * x[index] + const`` of one requirement [m].

    Kept numeric (not SX) so that the optimizer can turn the rows the seed
    satisfies by a wide margin into plain variable bounds (see
    :mod:`planning.optimizer`), and evaluate them with numpy.
    """

    requirement: str
    index: np.ndarray
    sign: np.ndarray
    const: np.ndarray

    def values(self, x: np.ndarray) -> np.ndarray:
        """The margins at decision vector ``x`` [m]."""
        return self.sign * x[self.index] + self.const


@dataclass(frozen=True, eq=False)
class PairRows:
    """Linearised separation margins ``normal . (x[index_a] - x[index_b]) + const`` [m] (one row per sample).

    Attributes:
        requirement: ``"separation"``.
        index_a, index_b: (m, 3) position variable indices of the two vehicles.
        normal: (m, 3) unit vectors from b to a at the linearisation point.
        const: (m,) ``-Gamma_dis``.
    """

    requirement: str
    index_a: np.ndarray
    index_b: np.ndarray
    normal: np.ndarray
    const: np.ndarray

    def values(self, x: np.ndarray) -> np.ndarray:
        """The margins at decision vector ``x`` [m] (each a lower bound of the true separation margin)."""
        return np.sum(self.normal * (x[self.index_a] - x[self.index_b]), axis=1) + self.const


@dataclass(frozen=True, eq=False)
class EpigraphMargins:
    """All margins and the choices they were fixed with.

    Attributes:
        linear: box and obstacle-face rows (single-variable, linear).
        nonlinear: blade-band rows (SX).
        pairs: linearised separation rows.
        tasks: the fixed task choices.
        separation_samples: per vehicle pair, the samples whose separation row
            is in ``nonlinear`` (the others are checked after the solve).
    """

    linear: tuple[LinearRows, ...]
    nonlinear: tuple[MarginRows, ...]
    pairs: tuple[PairRows, ...]
    tasks: tuple[FixedChoice, ...]
    separation_samples: Mapping[tuple[str, str], np.ndarray]


def _box_linear(requirement: str, index: np.ndarray, box: Box) -> LinearRows:
    """``p - lo`` and ``hi - p`` rows of the position variables ``index`` ((K, 3), from the layout)."""
    idx = np.asarray(index, dtype=int).reshape(-1)
    k = idx.size // 3
    lo = np.tile(np.asarray(box.lo, dtype=float), k)
    hi = np.tile(np.asarray(box.hi, dtype=float), k)
    return LinearRows(requirement, np.concatenate([idx, idx]),
                      np.concatenate([np.ones(idx.size), -np.ones(idx.size)]), np.concatenate([-lo, hi]))


def separation_distances(positions: Mapping[str, np.ndarray], names: tuple[str, ...]
                         ) -> dict[tuple[str, str], np.ndarray]:
    """Distance [m] per sample between every pair of vehicles (positions (N+1, 3))."""
    out: dict[tuple[str, str], np.ndarray] = {}
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            out[(a, b)] = np.linalg.norm(positions[a] - positions[b], axis=1)
    return out


def build_margins(scenario: Scenario, fleet: FleetTranscription, seed: Mapping[str, VehiclePlan],
                  separation_samples: Mapping[tuple[str, str], np.ndarray] | None = None,
                  geometry_seed: Mapping[str, VehiclePlan] | None = None) -> EpigraphMargins:
    """Margins of every requirement of formula (2) with the seed's choices fixed.

    ``geometry_seed`` (default ``seed``) is where the obstacle faces and the
    separation directions are taken from; the task windows always come from
    ``seed``.

    ``separation_samples`` selects, per vehicle pair, the samples that get a
    separation row (default: all).
    """
    layout = fleet.layout
    geometry = geometry_seed or seed
    choices = fix_task_windows(scenario, seed)
    linear = [_box_linear(str(RequirementId(RequirementKind.WORKSPACE, v)), layout.position_index(v), scenario.workspace)
              for v in layout.vehicles]
    linear += [rows for v in layout.vehicles
               if (rows := _obstacle_rows(scenario, layout, v, geometry[v].trajectory.position_enu_m)) is not None]
    pairs, sep_k = _separation_rows(scenario, layout, geometry, separation_samples)
    task_linear, nonlinear = _task_rows(scenario, fleet, choices)
    # Formula (2)'s home requirement is hm at the final sample (see planning.mission).
    home = [_box_linear(str(RequirementId(RequirementKind.HOME, v)), layout.position_index(v, np.array([layout.n_steps])),
                        scenario.vehicle(v).home_region) for v in layout.vehicles]
    return EpigraphMargins(tuple(linear + task_linear + home), tuple(nonlinear), tuple(pairs), choices, sep_k)


def _obstacle_rows(scenario: Scenario, layout: DecisionLayout, vehicle: str, seed_pos: np.ndarray
                   ) -> LinearRows | None:
    """One fixed face per obstacle and sample (:func:`fix_obstacle_faces`), or None without obstacles."""
    n = layout.n_steps
    veh = scenario.vehicle(vehicle)
    t_k = np.arange(n + 1) * scenario.timing.dt_s
    radius = reach_radius(t_k, n * scenario.timing.dt_s, np.asarray(veh.max_velocity_mps),
                          np.asarray(veh.max_acceleration_mps2))
    pos_index = layout.position_index(vehicle)
    idx, sign, const = [], [], []
    for obs in scenario.obstacles:
        reach = reachable_faces(np.asarray(veh.home_enu_m), radius, obs)
        axis, sgn = fix_obstacle_faces(seed_pos, obs, scenario.workspace, reach)
        # Signed distance outside the fixed face: sign * p[axis] - (hi or lo)[axis].
        idx.append(pos_index[np.arange(n + 1), axis])
        sign.append(sgn)
        const.append(np.where(sgn > 0, -np.asarray(obs.hi)[axis], np.asarray(obs.lo)[axis]))
    if not idx:
        return None
    return LinearRows(str(RequirementId(RequirementKind.OBSTACLES, vehicle)), np.concatenate(idx), np.concatenate(sign),
                      np.concatenate(const))


def _separation_rows(scenario: Scenario, layout: DecisionLayout, geometry: Mapping[str, VehiclePlan],
                     samples: Mapping[tuple[str, str], np.ndarray] | None
                     ) -> tuple[list[PairRows], dict[tuple[str, str], np.ndarray]]:
    """Linearised separation rows of every pair at its selected samples (default all), and the selection."""
    names = layout.vehicles
    sep_k: dict[tuple[str, str], np.ndarray] = {}
    pairs: list[PairRows] = []
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            ks = np.arange(layout.n_steps + 1) if samples is None else np.asarray(samples[(a, b)], dtype=int)
            sep_k[(a, b)] = ks
            if ks.size:
                pairs.append(_pair_rows(scenario, layout, geometry, a, b, ks))
    return pairs, sep_k


def _task_rows(scenario: Scenario, fleet: FleetTranscription, choices: tuple[FixedChoice, ...]
               ) -> tuple[list[LinearRows], list[MarginRows]]:
    """Each fixed task's box rows over its window, and the blade-band rows of the blade sides."""
    tasks = {t.name: t for t in scenario_tasks(scenario)}
    blades = {b.name: b for b in scenario.blades}
    linear: list[LinearRows] = []
    nonlinear: list[MarginRows] = []
    for c in choices:
        task = tasks[c.task]
        ks = np.arange(c.k_start, c.k_end + 1)
        linear.append(_box_linear(c.task, fleet.layout.position_index(c.vehicle, ks), task.region))
        if task.kind is RequirementKind.BLADE and task.blade is not None:
            pos = fleet.vehicle(c.vehicle).pos[:, c.k_start:c.k_end + 1]
            nonlinear.append(MarginRows(c.task, _blade_band_rows(pos, blades[task.blade])))
    return linear, nonlinear


def _pair_rows(scenario: Scenario, layout: DecisionLayout, seed: Mapping[str, VehiclePlan], a: str, b: str,
               ks: np.ndarray) -> PairRows:
    """Separation rows of pair (a, b) at samples ``ks``, linearised at the seed positions.

    Where the seed positions coincide (no direction), the direction between
    the two homes is used (never zero: homes are apart). If either seed
    breaks its vehicle's velocity or acceleration limits (a route squeezed into the horizon; a
    time-stretched seed, whose resampled columns only disagree slightly with the discretisation,
    does not count), its
    positions are not a place the vehicles can be, and a direction taken from
    them can be infeasible (the vehicles cannot swap sides in one step); then
    the home direction is used at every sample, which the hover-and-return
    plan satisfies.
    """
    realizable = not trajectory_limit_margins(scenario, {a: seed[a].trajectory,
                                                         b: seed[b].trajectory}).limits_violated()
    diff = seed[a].trajectory.position_enu_m[ks] - seed[b].trajectory.position_enu_m[ks]
    if not realizable:
        diff = np.zeros_like(diff)
    norm = np.linalg.norm(diff, axis=1)
    homes = np.asarray(scenario.vehicle(a).home_enu_m, float) - np.asarray(scenario.vehicle(b).home_enu_m, float)
    fallback = homes / max(float(np.linalg.norm(homes)), 1e-9)
    normal = np.where(norm[:, None] > 1e-6, diff / np.maximum(norm, 1e-12)[:, None], fallback[None, :])
    return PairRows(str(RequirementId.separation()), layout.position_index(a, ks), layout.position_index(b, ks), normal,
                    np.full(ks.size, -scenario.safety.min_separation_m))


def robustness_cap(scenario: Scenario) -> float:
    """An upper limit of the robustness of formula (2) [m].

    Home boxes, task boxes and blade bands cannot be satisfied by more than
    their half-width, so neither can the whole conjunction.
    """
    caps = [v.home_radius_m for v in scenario.vehicles]
    caps += [min(t.region.half_size) for t in scenario_tasks(scenario)]
    caps += [b.margin_m for b in scenario.blades if b.sides]
    return float(min(caps))


def windows_from_trajectories(scenario: Scenario, positions: Mapping[str, np.ndarray]) -> dict[str, tuple[TaskWindow, ...]]:
    """Per vehicle, the task windows a trajectory actually achieves, in time order.

    For every task, the capable vehicle and start sample with the largest
    exact robustness of "stay in the task for its duration" (the witness of
    the task's ``eventually``/``or``). Used after the smooth stage, which may
    have moved or reassigned visits.
    """
    dt = scenario.timing.dt_s
    n = scenario.timing.n_steps
    blades = {b.name: b for b in scenario.blades}
    out: dict[str, list[TaskWindow]] = {v: [] for v in scenario.vehicle_names}
    for task in scenario_tasks(scenario):
        length = scenario.timing.steps(task.duration_s)
        if length > n:
            continue
        blade = blades[task.blade] if task.kind is RequirementKind.BLADE and task.blade else None
        best: tuple[float, str, int] | None = None
        for v in task.vehicles:
            if v not in positions:
                continue
            margin = _task_margin_numpy(positions[v], task, blade)
            stay = np.lib.stride_tricks.sliding_window_view(margin, length + 1).min(axis=1)
            k = int(np.argmax(stay))
            if best is None or stay[k] > best[0]:
                best = (float(stay[k]), v, k)
        if best is not None:
            _, v, k = best
            out[v].append(TaskWindow(task.name, v, k * dt, (k + length) * dt))
    return {v: tuple(sorted(ws, key=lambda w: w.start_s)) for v, ws in out.items()}


def windows_from_choices(choices: tuple[FixedChoice, ...], vehicle: str, dt_s: float) -> tuple[TaskWindow, ...]:
    """The fixed task choices of ``vehicle`` as task windows [s], in time order."""
    mine = sorted((c for c in choices if c.vehicle == vehicle), key=lambda c: c.k_start)
    return tuple(TaskWindow(c.task, vehicle, c.k_start * dt_s, c.k_end * dt_s) for c in mine)
