"""One replanning window in numbers: its knots, reference path, bounds and linearised safety rows.

Everything :class:`planning.replanner.Replanner` hands to its parametric
problem (:class:`planning.replan_problem.ProblemInputs`) for one attempt
``t_event -> t_rejoin``, computed by pure numpy functions: which plan samples
become optimisation knots, the reference the deviation term pulls towards, the
state, limit, task and workspace bounds, one obstacle face per knot and one
separating half-space per other vehicle and knot. All positions [m; ENU],
velocities [m/s], accelerations [m/s^2], times [s; mission time].
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from planning.geometry import box_outside_margin
from planning.min_time import min_time_to_box
from planning.scenario import Box
from planning.trajectory import Trajectory

#: Constraints are tightened by this much [m] so that IPOPT's bound
#: relaxation (~1e-8) never shows up as a (tiny) violation in the samples.
TIGHTEN_M = 1e-6
#: A box is tightened by at most this fraction of its extent per axis (just under half), so a task
#: margin never closes a box; what is left is the region the vehicle dwells in.
MARGIN_FRACTION = 0.45


@dataclass(frozen=True, eq=False)
class Dwell:
    """A task to do inside the window: stay in [lo, hi] over [start_s, end_s]."""

    task: str
    start_s: float
    end_s: float
    delay_s: float
    lo: np.ndarray
    hi: np.ndarray

    def __eq__(self, other: object) -> bool:
        return (isinstance(other, Dwell) and self.task == other.task
                and abs(self.start_s - other.start_s) < 1e-9 and abs(self.end_s - other.end_s) < 1e-9)

    def __hash__(self) -> int:
        return hash((self.task, round(self.start_s, 6), round(self.end_s, 6)))


@dataclass(frozen=True, eq=False)
class WindowKnots:
    """The knots of one window.

    Attributes:
        t_fine: t_event, then the plan's samples after it up to the rejoin sample [s].
        cidx: indices into ``t_fine`` of the optimisation knots (every m-th counted back
            from the rejoin, plus t_event).
        t_knots: ``t_fine[cidx]`` [s].
        n_steps: the problem's size (the bucket the window is padded up to).
        slack_m: how far a sample between two knots can stray from their chord
            (``|a|max tau^2 / 8``), by which convex constraints are tightened [m].
        k_rejoin: the rejoin sample of the plan.
    """

    t_fine: np.ndarray
    cidx: np.ndarray
    t_knots: np.ndarray
    n_steps: int
    slack_m: float
    k_rejoin: int

    @property
    def n_fine(self) -> int:
        """Plan steps in the window."""
        return int(self.t_fine.shape[0] - 1)

    @property
    def n_win(self) -> int:
        """Optimisation steps in the window (the rest of ``n_steps`` is padding)."""
        return int(self.t_knots.shape[0] - 1)

    def step_lengths(self) -> np.ndarray:
        """(n_steps,) step lengths [s], zero for the padding steps."""
        h = np.zeros(self.n_steps)
        h[: self.n_win] = np.diff(self.t_knots)
        return h


def window_knots(t_grid: np.ndarray, t_event: float, k_rejoin: int, block: int, amax: np.ndarray,
                 buckets: Sequence[int]) -> WindowKnots | str:
    """The knots from ``t_event`` to plan sample ``k_rejoin``, or why there are none.

    ``block`` plan steps per optimisation step (acceleration held over them);
    ``buckets`` are the problem sizes built, the smallest that holds the window is used.
    """
    k_first = int(np.searchsorted(t_grid, t_event + 1e-9, side="left"))
    while k_first < t_grid.shape[0] and t_grid[k_first] <= t_event + 1e-6:
        k_first += 1
    if k_rejoin < k_first:
        return "the rejoin sample is not after t_event"
    t_fine = np.concatenate([[t_event], t_grid[k_first: k_rejoin + 1]])
    n_fine = t_fine.shape[0] - 1
    cidx = np.concatenate([[0], np.arange(n_fine, 0, -block)[::-1]])
    t_knots = t_fine[cidx]
    n_win = t_knots.shape[0] - 1
    block_s = float(np.max(np.diff(t_knots)))
    slack = float(np.linalg.norm(amax)) * block_s**2 / 8 if block > 1 else 0.0
    n = next((b for b in buckets if b >= n_win), None)
    if n is None:
        return f"the window of {n_win} steps exceeds the plan"
    return WindowKnots(t_fine, cidx, t_knots, n, slack, k_rejoin)


@dataclass(frozen=True, eq=False)
class Reference:
    """The path the deviation term pulls towards, at the knots (n_win + 1 rows).

    Attributes:
        pos: reference positions (the plan shifted by the current offset fading out,
            or a detour), ending on the rejoin state [m].
        plan_pos, plan_vel, plan_yaw: the plan at the knots [m, m/s, rad].
        fade: the offset's weight per knot, 1 at t_event, 0 at the rejoin.
    """

    pos: np.ndarray
    plan_pos: np.ndarray
    plan_vel: np.ndarray
    plan_yaw: np.ndarray
    fade: np.ndarray


def reference_path(plan: Trajectory, knots: WindowKnots, p0: np.ndarray, detour: np.ndarray | None) -> Reference:
    """The plan at the knots shifted by the offset ``p0 - plan`` fading out smoothly (smoothstep) towards
    the rejoin, or, with a ``detour`` waypoint, the path through it (:func:`detour_reference`)."""
    t_knots = knots.t_knots
    plan_pos, plan_vel, plan_yaw = states_at(plan, t_knots)
    tau = (t_knots - t_knots[0]) / max(t_knots[-1] - t_knots[0], 1e-9)
    fade = 1.0 - (3 * tau**2 - 2 * tau**3)
    ref = plan_pos + fade[:, None] * (p0 - plan_pos[0])
    if detour is not None:
        ref = detour_reference(tau, p0, np.asarray(detour, dtype=float), plan_pos)
    ref[-1] = plan.position_enu_m[knots.k_rejoin]
    return Reference(ref, plan_pos, plan_vel, plan_yaw, fade)


@dataclass(frozen=True, eq=False)
class WindowBounds:
    """Variable bounds of one window: positions, velocities (n+1, 3), accelerations (n, 3).

    ``task_margin_m`` is the least margin [m] (over the dwells' and the end box's axes) the task
    boxes were tightened by: 0 for the plain boxes, NaN when the window has none;
    ``tightened`` whether any box was tightened at all (else the window is the plain one).
    """

    pos_lo: np.ndarray
    pos_hi: np.ndarray
    vel_lo: np.ndarray
    vel_hi: np.ndarray
    acc_lo: np.ndarray
    acc_hi: np.ndarray
    task_margin_m: float = float("nan")
    tightened: bool = False


def box_margins(lo: np.ndarray, hi: np.ndarray, desired_m: float | np.ndarray) -> np.ndarray:
    """Per-axis margin [m] to tighten the box [lo, hi] by: ``desired_m`` (scalar or per axis), at most
    :data:`MARGIN_FRACTION` of the box's extent on each axis."""
    ext = np.asarray(hi, dtype=float) - np.asarray(lo, dtype=float)
    return np.clip(np.minimum(desired_m, MARGIN_FRACTION * ext), 0.0, None)


def reachable_margins(p0: np.ndarray, v0: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                      desired_m: float | np.ndarray, available_s: float, vmax: np.ndarray, amax: np.ndarray) -> np.ndarray:
    """:func:`box_margins`, scaled down until the tightened box is not provably out of reach.

    From (p0 [m], v0 [m/s]) the vehicle must be inside the tightened box after
    ``available_s`` [s]; the closed-form :func:`~planning.min_time.min_time_to_box` is a lower
    bound, so a margin it rules out cannot be met and costs no solve. A margin it allows may
    still be infeasible (the caller falls back to the plain box). Bisection, 8 steps (0.4 %).
    """
    lo, hi = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
    full = box_margins(lo, hi, desired_m)

    def fits(m: np.ndarray) -> bool:
        return min_time_to_box(p0, v0, lo + m, hi - m, vmax, amax) <= available_s + 1e-9

    if not np.any(full > 0) or fits(full):
        return full
    if not fits(np.zeros(3)):
        return np.zeros(3)
    ok, bad = 0.0, 1.0
    for _ in range(8):
        mid = 0.5 * (ok + bad)
        ok, bad = (mid, bad) if fits(mid * full) else (ok, mid)
    return ok * full


def window_bounds(knots: WindowKnots, p0: np.ndarray, v0: np.ndarray, p_end: np.ndarray, v_end: np.ndarray,
                  vmax: np.ndarray, amax: np.ndarray, dwells: Sequence[Dwell], workspace: Box,
                  widen_s: float, task_margin_m: float = 0.0,
                  end_box: tuple[np.ndarray, np.ndarray] | None = None,
                  margin_caps: Mapping[str, np.ndarray] | None = None) -> WindowBounds | str:
    """The start and rejoin states fixed, the limits, each dwell's task box and the workspace, or why
    they contradict each other.

    A gust can leave the vehicle faster than the relaxed limit: then the velocity bound is
    the braking envelope ``|v0| - amax t`` (never below ``vmax``), so the problem asks for the
    hardest braking the airframe can do, not the impossible. Only the last knot is fixed:
    padding knots follow it through ``h = 0`` steps (fixing them too would leave IPOPT
    degenerate 0 = 0 rows). A dwell's box applies at the knots within ``widen_s`` [s] of its
    window, so that its samples between knots lie between two constrained knots, tightened by
    ``task_margin_m`` [m] per axis (at most :data:`MARGIN_FRACTION` of its extent, less when
    the closed form rules the full margin out: :func:`reachable_margins`), so the flown dwell
    keeps a margin an estimate can verify. With ``end_box`` (lo, hi) [m] the last position is
    not ``p_end`` but anywhere in that box tightened the same way (the velocity stays ``v_end``).
    ``margin_caps`` bound the margin per axis [m] by task (``""``: the end box), e.g. to what
    the plan itself kept there (its margin is known to be reachable).
    """
    caps = margin_caps or {}
    n, n_win, slack = knots.n_steps, knots.n_win, knots.slack_m
    t_knots = knots.t_knots
    pos_lo = np.full((n + 1, 3), -np.inf)
    pos_hi = np.full((n + 1, 3), np.inf)
    env = pad(velocity_envelope(v0, vmax, amax, t_knots - t_knots[0]), n + 1)
    vel_lo, vel_hi = -env, env.copy()
    pos_lo[0] = pos_hi[0] = p0
    vel_lo[0] = vel_hi[0] = v0
    pos_lo[n] = pos_hi[n] = p_end
    vel_lo[n] = vel_hi[n] = v_end
    acc_lo = np.tile(-amax, (n, 1))
    acc_hi = np.tile(amax, (n, 1))
    acc_lo[n_win:] = acc_hi[n_win:] = 0.0
    used: list[float] = []
    tightened = False
    last_end = max((d.end_s for d in dwells), default=-np.inf)
    for d in dwells:
        inside = (t_knots >= d.start_s - widen_s) & (t_knots <= d.end_s + widen_s)
        inside[0] = inside[-1] = False
        idx = np.nonzero(inside)[0]
        if not idx.size:
            continue
        want = np.minimum(task_margin_m, caps.get(d.task, np.inf))
        m = reachable_margins(p0, v0, d.lo, d.hi, want, float(t_knots[idx[0]] - t_knots[0]), vmax, amax)
        if d.end_s == last_end and end_box is None:
            # And back out to the rejoin state in time: the same bound, time reversed (from the
            # rejoin state with its velocity negated back into the box).
            m = np.minimum(m, reachable_margins(p_end, -np.asarray(v_end, dtype=float), d.lo, d.hi, m,
                                                float(t_knots[-1] - t_knots[idx[-1]]), vmax, amax))
        used.append(float(np.min(m)))
        tightened = tightened or bool(np.any(m > 0))
        pos_lo[idx] = np.maximum(pos_lo[idx], d.lo + m + TIGHTEN_M + slack)
        pos_hi[idx] = np.minimum(pos_hi[idx], d.hi - m - TIGHTEN_M - slack)
    if np.any(pos_lo > pos_hi):
        return "the task schedule asks for two regions at once"
    ws_lo = np.asarray(workspace.lo, dtype=float) + TIGHTEN_M + slack
    ws_hi = np.asarray(workspace.hi, dtype=float) - TIGHTEN_M - slack
    if end_box is not None:
        lo, hi = (np.asarray(x, dtype=float) for x in end_box)
        want = np.minimum(task_margin_m, caps.get("", np.inf))
        m = reachable_margins(p0, v0, lo, hi, want, float(t_knots[-1] - t_knots[0]), vmax, amax)
        used.append(float(np.min(m)))
        tightened = tightened or bool(np.any(m > 0))
        pos_lo[n] = np.maximum(lo + m + TIGHTEN_M, ws_lo)
        pos_hi[n] = np.minimum(hi - m - TIGHTEN_M, ws_hi)
    pos_lo[1:n] = np.maximum(pos_lo[1:n], ws_lo)
    pos_hi[1:n] = np.minimum(pos_hi[1:n], ws_hi)
    if np.any(pos_lo > pos_hi):
        return "a task region lies outside the workspace"
    return WindowBounds(pos_lo, pos_hi, vel_lo, vel_hi, acc_lo, acc_hi, min(used) if used else float("nan"),
                        tightened)


def obstacle_rows(obstacles: Sequence[Box], ref: np.ndarray, n_steps: int, n_rows: int, free_end: bool = False
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Per inner knot (and the last one when the window's end is ``free_end``: not the plan's state),
    one face of each of the ``n_rows`` obstacles nearest to the reference path ``ref``
    (n_win + 1 rows): normals (n_rows, n_steps + 1, 3) and offsets (n_rows, n_steps + 1), -inf where inactive."""
    n_win = ref.shape[0] - 1
    normal = np.zeros((n_rows, n_steps + 1, 3))
    offset = np.full((n_rows, n_steps + 1), -np.inf)
    if not n_rows:
        return normal, offset
    faces = [box_faces(ref, np.asarray(b.lo, float), np.asarray(b.hi, float)) for b in obstacles]
    all_normals = np.stack([f[0] for f in faces])  # (n_obs, k, 3)
    all_offsets = np.stack([f[1] for f in faces])  # (n_obs, k)
    clearance = np.stack([box_outside_margin(ref, b.lo, b.hi) for b in obstacles])  # (n_obs, k)
    nearest = np.argsort(clearance, axis=0)[:n_rows]  # (rows, k)
    ks = np.arange(1, n_win + 1 if free_end else n_win)
    for r in range(n_rows):
        normal[r, ks] = all_normals[nearest[r, ks], ks]
        offset[r, ks] = all_offsets[nearest[r, ks], ks]
    return normal, offset


def separation_rows(others: Mapping[str, Trajectory], t_knots: np.ndarray, reference: Reference,
                    gamma_m: float, n_steps: int, free_end: bool = False
                    ) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """Per other vehicle and inner knot (and the last one when ``free_end``), the half-space
    ``n . p >= n . o + gamma_m`` facing the reference.

    Returns normals (n_others, n_steps + 1, 3), offsets (n_others, n_steps + 1) (-inf where
    inactive) and the others' positions at the knots.
    """
    n_win = t_knots.shape[0] - 1
    normal = np.zeros((len(others), n_steps + 1, 3))
    offset = np.full((len(others), n_steps + 1), -np.inf)
    inner = np.zeros(n_win + 1, dtype=bool)
    inner[1: n_win + 1 if free_end else n_win] = True
    positions: dict[str, np.ndarray] = {}
    for o, (name, traj) in enumerate(others.items()):
        op = states_at(traj, t_knots)[0]
        positions[name] = op
        normals = separating_normals(reference.pos, op, reference.plan_pos)
        normal[o, : n_win + 1] = normals
        offset[o, : n_win + 1] = np.where(inner, np.einsum("kj,kj->k", normals, op) + gamma_m, -np.inf)
    return normal, offset, positions


def states_at(traj: Trajectory, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Positions, velocities and yaws of ``traj`` at ``t_s``: knots read directly, others sampled."""
    k = np.clip(np.searchsorted(traj.t_s, t_s), 0, traj.t_s.shape[0] - 1)
    on_knot = np.abs(traj.t_s[k] - t_s) < 1e-9
    pos = traj.position_enu_m[k].copy()
    vel = traj.velocity_enu_mps[k].copy()
    yaw = traj.yaw_enu_rad[k].copy()
    for i in np.nonzero(~on_knot)[0]:
        smp = traj.sample(float(t_s[i]))
        pos[i], vel[i], yaw[i] = smp.position_enu_m, smp.velocity_enu_mps, smp.yaw_enu_rad
    return pos, vel, yaw


def detour_reference(tau: np.ndarray, p0: np.ndarray, way: np.ndarray, plan_pos: np.ndarray) -> np.ndarray:
    """A reference path from ``p0`` to the waypoint ``way`` (first 40 % of the window), then onto the plan.

    ``tau`` is each knot's fraction of the window [0, 1]; the obstacle faces are
    chosen along this path, so they lead around the obstacle instead of through it.
    """
    split = 0.4
    first = np.clip(tau / split, 0.0, 1.0)[:, None]
    s = np.clip((tau - split) / (1.0 - split), 0.0, 1.0)
    blend = (3 * s**2 - 2 * s**3)[:, None]
    towards = p0 + first * (way - p0)
    return np.where((tau <= split)[:, None], towards, way * (1.0 - blend) + plan_pos * blend)


def pad(a: np.ndarray, rows: int) -> np.ndarray:
    """``a`` extended to ``rows`` rows by repeating its last row."""
    out = np.empty((rows, a.shape[1]))
    out[: a.shape[0]] = a
    out[a.shape[0]:] = a[-1]
    return out


def box_faces(ref: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per reference point, the box face it is furthest outside of: normal n, offset d (n.p >= d)."""
    outside = np.concatenate([ref - hi, lo - ref], axis=1)  # (k, 6): +x, +y, +z, -x, -y, -z faces
    face = np.argmax(outside, axis=1)
    normals = np.zeros((ref.shape[0], 3))
    axis = face % 3
    sign = np.where(face < 3, 1.0, -1.0)
    normals[np.arange(ref.shape[0]), axis] = sign
    offsets = np.where(face < 3, hi[axis], -lo[axis])
    return normals, offsets


def separating_normals(ref: np.ndarray, other: np.ndarray, plan: np.ndarray) -> np.ndarray:
    """Unit normals pointing from the other vehicle to the reference (plan, then up, as fallbacks)."""
    out = np.tile(np.array([0.0, 0.0, 1.0]), (ref.shape[0], 1))
    for cand in (plan - other, ref - other):  # later candidates win where usable
        nrm = np.linalg.norm(cand, axis=1)
        ok = nrm > 1e-6
        out[ok] = cand[ok] / nrm[ok, None]
    return out


def velocity_envelope(v0: np.ndarray, vmax: np.ndarray, amax: np.ndarray, elapsed_s: np.ndarray) -> np.ndarray:
    """Per-axis speed bound [m/s] at each elapsed time: vmax, or the braking line from |v0|."""
    brake = np.abs(np.asarray(v0, dtype=float))[None, :] - np.asarray(amax)[None, :] * np.asarray(elapsed_s)[:, None]
    return np.maximum(np.asarray(vmax, dtype=float)[None, :], brake + 1e-9)
