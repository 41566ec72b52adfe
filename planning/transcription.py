"""Multiple-shooting transcription of the fleet's double-integrator dynamics.

Every vehicle has, per ENU axis, positions and velocities at the N+1 samples
and piecewise-constant accelerations over the N intervals as decision
variables. The exact discretisation of the double integrator

    p[k+1] = p[k] + v[k] dt + a[k] dt^2 / 2,    v[k+1] = v[k] + a[k] dt

enters as *linear* equality constraints. Why this transcription is fast:

- multiple shooting keeps every constraint local in time, so the Jacobian is
  banded and the Hessian block-diagonal (single shooting makes every position
  a dense function of all earlier accelerations: the prototype needed 213 s);
- the dynamics are linear, so they add nothing to the Hessian of the
  Lagrangian and IPOPT satisfies them after its first Newton step;
- velocity and acceleration limits, the start at home at rest and the final
  rest are plain variable bounds (``lbx``/``ubx``), which IPOPT handles by its
  barrier without any constraint rows;
- all expressions are built as whole SX matrices (3 x samples per vehicle),
  never by Python loops over scalars, so building the problem costs a few
  milliseconds of graph construction per constraint family.

The decision vector is ``[extra variables..., vehicle 1 block, vehicle 2 block, ...]``
where a vehicle block is ``vec(P) ; vec(V) ; vec(A)`` in CasADi's column-major
order (so sample k of P is entries 3k..3k+2 of the block).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import casadi as ca
import numpy as np

from planning.scenario import Vehicle
from planning.trajectory import Trajectory


@dataclass(frozen=True, eq=False)
class VehicleVars:
    """Symbolic decision variables of one vehicle.

    Attributes:
        name: vehicle name.
        pos: 3 x (N+1) positions [m; ENU].
        vel: 3 x (N+1) velocities [m/s; ENU].
        acc: 3 x N accelerations [m/s^2; ENU], acc[:, k] held over [t_k, t_k+1).
        offset: index of this vehicle's block in the decision vector.
    """

    name: str
    pos: ca.SX
    vel: ca.SX
    acc: ca.SX
    offset: int


def block_size(n_steps: int) -> int:
    """Number of decision variables of one vehicle with ``n_steps`` intervals."""
    return 3 * (n_steps + 1) * 2 + 3 * n_steps


@dataclass(frozen=True, eq=False)
class FleetTranscription:
    """Decision vector, bounds and dynamics of the whole fleet.

    Attributes:
        x: the decision vector (SX column).
        extra: the leading extra variables (e.g. the epigraph variable).
        vehicles: per vehicle, its symbolic variables, in scenario order.
        n_steps: N, number of sampling intervals.
        dt_s: sampling period [s].
        lbx, ubx: variable bounds (numpy, length of ``x``).
        dynamics: SX column of the dynamics defects (must equal 0).
    """

    x: ca.SX
    extra: ca.SX
    vehicles: tuple[VehicleVars, ...]
    n_steps: int
    dt_s: float
    lbx: np.ndarray
    ubx: np.ndarray
    dynamics: ca.SX

    def vehicle(self, name: str) -> VehicleVars:
        """The variables of vehicle ``name``."""
        for v in self.vehicles:
            if v.name == name:
                return v
        raise KeyError(f"no vehicle named {name!r} in the transcription")

    def pack(self, extra: Sequence[float], trajectories: Mapping[str, Trajectory]) -> np.ndarray:
        """A decision vector from extra values and per-vehicle knot samples.

        The samples are clipped into the variable bounds, so a seed that
        slightly exceeds a limit still is a valid IPOPT start.
        """
        n = self.n_steps
        parts = [np.asarray(extra, dtype=float)]
        for v in self.vehicles:
            tr = trajectories[v.name]
            if tr.t_s.shape[0] != n + 1:
                raise ValueError(f"trajectory of {v.name!r} has {tr.t_s.shape[0]} samples, expected {n + 1}")
            parts += [
                tr.position_enu_m.reshape(-1),
                tr.velocity_enu_mps.reshape(-1),
                tr.acceleration_enu_mps2[:n].reshape(-1),
            ]
        x0 = np.concatenate(parts)
        return np.clip(x0, self.lbx, self.ubx)

    def unpack(self, x: np.ndarray, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Positions (N+1,3), velocities (N+1,3), accelerations (N+1,3) of ``name``.

        The acceleration array gets a trailing zero row so that it has one
        entry per sample like the :class:`Trajectory` arrays (the vehicle is
        at rest at the end).
        """
        n = self.n_steps
        v = self.vehicle(name)
        o = v.offset
        m = 3 * (n + 1)
        pos = np.asarray(x[o:o + m]).reshape(n + 1, 3)
        vel = np.asarray(x[o + m:o + 2 * m]).reshape(n + 1, 3)
        acc = np.vstack([np.asarray(x[o + 2 * m:o + 2 * m + 3 * n]).reshape(n, 3), np.zeros((1, 3))])
        return pos, vel, acc


def build_fleet(vehicles: Sequence[Vehicle], n_steps: int, dt_s: float, n_extra: int = 0,
                *, start_at_rest: bool = True, end_at_rest: bool = True,
                start_pos_enu_m: Mapping[str, np.ndarray] | None = None,
                start_vel_enu_mps: Mapping[str, np.ndarray] | None = None,
                velocity_limits_mps: Mapping[str, np.ndarray] | None = None,
                acceleration_limits_mps2: Mapping[str, np.ndarray] | None = None) -> FleetTranscription:
    """Transcribe the fleet's dynamics and limits over ``n_steps`` intervals of ``dt_s``.

    By default every vehicle starts at its home at rest and ends at rest,
    with its own per-axis velocity and acceleration bounds (heterogeneous
    fleets). ``start_pos_enu_m``/``start_vel_enu_mps`` override the initial
    state and ``*_limits_*`` the bounds (used by replanning).
    """
    if n_steps < 1:
        raise ValueError("need at least one sampling interval")
    extra = ca.SX.sym("extra", n_extra)
    n = n_steps
    blocks: list[ca.SX] = [extra]
    lbx: list[np.ndarray] = [np.full(n_extra, -np.inf)]
    ubx: list[np.ndarray] = [np.full(n_extra, np.inf)]
    defects: list[ca.SX] = []
    vvars: list[VehicleVars] = []
    offset = n_extra
    for veh in vehicles:
        z = ca.SX.sym(veh.name, block_size(n))
        m = 3 * (n + 1)
        pos = ca.reshape(z[0:m], 3, n + 1)
        vel = ca.reshape(z[m:2 * m], 3, n + 1)
        acc = ca.reshape(z[2 * m:], 3, n)
        vvars.append(VehicleVars(veh.name, pos, vel, acc, offset))
        blocks.append(z)
        offset += z.numel()

        vmax = np.asarray(
            velocity_limits_mps[veh.name] if velocity_limits_mps else veh.max_velocity_mps, dtype=float)
        amax = np.asarray(
            acceleration_limits_mps2[veh.name] if acceleration_limits_mps2 else veh.max_acceleration_mps2,
            dtype=float)
        p_lo = np.full((n + 1, 3), -np.inf)
        p_hi = np.full((n + 1, 3), np.inf)
        p0 = np.asarray(start_pos_enu_m[veh.name] if start_pos_enu_m else veh.home_enu_m, dtype=float)
        p_lo[0] = p_hi[0] = p0
        v_lo = np.tile(-vmax, (n + 1, 1))
        v_hi = np.tile(vmax, (n + 1, 1))
        if start_vel_enu_mps is not None:
            v_lo[0] = v_hi[0] = np.clip(np.asarray(start_vel_enu_mps[veh.name], dtype=float), -vmax, vmax)
        elif start_at_rest:
            v_lo[0] = v_hi[0] = 0.0
        if end_at_rest:
            v_lo[n] = v_hi[n] = 0.0
        a_lo = np.tile(-amax, (n, 1))
        a_hi = np.tile(amax, (n, 1))
        lbx += [p_lo.reshape(-1), v_lo.reshape(-1), a_lo.reshape(-1)]
        ubx += [p_hi.reshape(-1), v_hi.reshape(-1), a_hi.reshape(-1)]

        # Exact zero-order-hold discretisation: linear, whole-matrix expressions.
        defects.append(ca.vec(pos[:, 1:] - pos[:, :-1] - dt_s * vel[:, :-1] - (0.5 * dt_s * dt_s) * acc))
        defects.append(ca.vec(vel[:, 1:] - vel[:, :-1] - dt_s * acc))
    return FleetTranscription(
        x=ca.vertcat(*blocks),
        extra=extra,
        vehicles=tuple(vvars),
        n_steps=n,
        dt_s=dt_s,
        lbx=np.concatenate(lbx),
        ubx=np.concatenate(ubx),
        dynamics=ca.vertcat(*defects),
    )


def dynamics_defect(pos: np.ndarray, vel: np.ndarray, acc: np.ndarray, dt_s: float) -> float:
    """Largest violation of the double-integrator discretisation [m or m/s].

    ``pos``/``vel`` are (N+1, 3), ``acc`` is (N+1, 3) or (N, 3) (row k held
    over [t_k, t_k+1)).
    """
    a = acc[: pos.shape[0] - 1]
    dp = pos[1:] - pos[:-1] - dt_s * vel[:-1] - 0.5 * dt_s * dt_s * a
    dv = vel[1:] - vel[:-1] - dt_s * a
    return float(max(np.max(np.abs(dp)), np.max(np.abs(dv))))


def dynamics_matrix(fleet: FleetTranscription) -> ca.DM:
    """The dynamics defects as a constant sparse matrix: ``dynamics == A @ x`` (6 N rows per vehicle).

    Built from index arithmetic on the block layout (no symbolic
    differentiation), in the row order of :attr:`FleetTranscription.dynamics`.
    """
    n = fleet.n_steps
    dt = fleet.dt_s
    m = 3 * (n + 1)
    k = np.repeat(np.arange(n), 3)
    j = np.tile(np.arange(3), n)
    rows: list[np.ndarray] = []
    cols: list[np.ndarray] = []
    vals: list[np.ndarray] = []
    r0 = 0
    nx = int(fleet.x.numel())
    for vv in fleet.vehicles:
        o = vv.offset
        p_k, p_k1 = o + 3 * k + j, o + 3 * (k + 1) + j
        v_k, v_k1 = o + m + 3 * k + j, o + m + 3 * (k + 1) + j
        a_k = o + 2 * m + 3 * k + j
        r = r0 + np.arange(3 * n)
        # p[k+1] - p[k] - dt v[k] - dt^2/2 a[k]
        rows += [r, r, r, r]
        cols += [p_k1, p_k, v_k, a_k]
        vals += [np.ones(3 * n), -np.ones(3 * n), np.full(3 * n, -dt), np.full(3 * n, -0.5 * dt * dt)]
        r = r0 + 3 * n + np.arange(3 * n)
        # v[k+1] - v[k] - dt a[k]
        rows += [r, r, r]
        cols += [v_k1, v_k, a_k]
        vals += [np.ones(3 * n), -np.ones(3 * n), np.full(3 * n, -dt)]
        r0 += 6 * n
    return ca.DM.triplet(np.concatenate(rows).tolist(), np.concatenate(cols).tolist(),
                         np.concatenate(vals).tolist(), r0, nx)
