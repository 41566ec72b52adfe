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

The decision vector's layout (extra variables first, then one block per
vehicle) is owned by :class:`DecisionLayout`; every index into a decision
vector comes from it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import casadi as ca
import numpy as np

from planning.scenario import Vehicle
from planning.trajectory import Trajectory


@dataclass(frozen=True)
class DecisionLayout:
    """Where every decision variable lives in the decision vector: the one home of its offsets.

    The vector is ``[extra variables..., vehicle 1 block, vehicle 2 block, ...]``; a
    vehicle block is ``vec(P) ; vec(V) ; vec(A)`` in CasADi's column-major order,
    with ``P``, ``V`` (3 x N+1) and ``A`` (3 x N). No other module computes an
    index into a decision vector: they ask this object.

    Attributes:
        n_steps: N, sampling intervals.
        vehicles: vehicle names, in block order.
        n_extra: number of leading extra variables (the epigraph ``t``, a margin ``s``).
    """

    n_steps: int
    vehicles: tuple[str, ...]
    n_extra: int = 0

    @property
    def block_size(self) -> int:
        """Decision variables of one vehicle: positions and velocities at N+1 samples, N accelerations."""
        return 3 * (self.n_steps + 1) * 2 + 3 * self.n_steps

    @property
    def size(self) -> int:
        """Length of the decision vector."""
        return self.n_extra + len(self.vehicles) * self.block_size

    def extra_index(self, i: int = 0) -> int:
        """Index of extra variable ``i``."""
        if not 0 <= i < self.n_extra:
            raise IndexError(f"extra variable {i} of {self.n_extra}")
        return i

    def block(self, vehicle: str) -> slice:
        """The slice of ``vehicle``'s block."""
        o = self.n_extra + self.vehicles.index(vehicle) * self.block_size
        return slice(o, o + self.block_size)

    def _field(self, vehicle: str, field: int, ks: np.ndarray | None, n_samples: int) -> np.ndarray:
        """(len(ks), 3) indices of field 0 (P), 1 (V) or 2 (A) at samples ``ks`` (default: all)."""
        m = 3 * (self.n_steps + 1)
        k = np.arange(n_samples) if ks is None else np.asarray(ks, dtype=int).reshape(-1)
        return self.block(vehicle).start + field * m + 3 * k[:, None] + np.arange(3)[None, :]

    def position_index(self, vehicle: str, ks: np.ndarray | None = None) -> np.ndarray:
        """(len(ks), 3) indices of the positions [m; ENU] at samples ``ks`` (default: 0..N)."""
        return self._field(vehicle, 0, ks, self.n_steps + 1)

    def velocity_index(self, vehicle: str, ks: np.ndarray | None = None) -> np.ndarray:
        """(len(ks), 3) indices of the velocities [m/s; ENU] at samples ``ks`` (default: 0..N)."""
        return self._field(vehicle, 1, ks, self.n_steps + 1)

    def acceleration_index(self, vehicle: str, ks: np.ndarray | None = None) -> np.ndarray:
        """(len(ks), 3) indices of the accelerations [m/s^2; ENU] over intervals ``ks`` (default: 0..N-1)."""
        return self._field(vehicle, 2, ks, self.n_steps)

    def all_accelerations(self) -> np.ndarray:
        """Flat indices of every vehicle's accelerations."""
        return np.concatenate([self.acceleration_index(v).reshape(-1) for v in self.vehicles])

    def split(self, z: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX]:
        """A vehicle block's symbols as ``P`` (3 x N+1), ``V`` (3 x N+1), ``A`` (3 x N)."""
        n = self.n_steps
        m = 3 * (n + 1)
        return ca.reshape(z[0:m], 3, n + 1), ca.reshape(z[m:2 * m], 3, n + 1), ca.reshape(z[2 * m:], 3, n)

    def pack(self, extra: Sequence[float], states: Mapping[str, tuple[np.ndarray, np.ndarray, np.ndarray]]
             ) -> np.ndarray:
        """A decision vector from the extra values and per vehicle (P (N+1,3), V (N+1,3), A (N,3))."""
        x = np.zeros(self.size)
        x[: self.n_extra] = np.asarray(extra, dtype=float)
        for v in self.vehicles:
            pos, vel, acc = states[v]
            x[self.position_index(v)] = pos
            x[self.velocity_index(v)] = vel
            x[self.acceleration_index(v)] = acc
        return x

    def unpack(self, x: np.ndarray, vehicle: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Positions (N+1,3) [m], velocities (N+1,3) [m/s], accelerations (N,3) [m/s^2] of ``vehicle``."""
        x = np.asarray(x).reshape(-1)
        return (x[self.position_index(vehicle)], x[self.velocity_index(vehicle)],
                x[self.acceleration_index(vehicle)])


@dataclass(frozen=True, eq=False)
class VehicleVars:
    """Symbolic decision variables of one vehicle.

    Attributes:
        name: vehicle name.
        pos: 3 x (N+1) positions [m; ENU].
        vel: 3 x (N+1) velocities [m/s; ENU].
        acc: 3 x N accelerations [m/s^2; ENU], acc[:, k] held over [t_k, t_k+1).
    """

    name: str
    pos: ca.SX
    vel: ca.SX
    acc: ca.SX


@dataclass(frozen=True, eq=False)
class FleetTranscription:
    """Decision vector, bounds and dynamics of the whole fleet.

    Attributes:
        x: the decision vector (SX column).
        extra: the leading extra variables (e.g. the epigraph variable).
        vehicles: per vehicle, its symbolic variables, in scenario order.
        layout: where each variable is in ``x``.
        dt_s: sampling period [s].
        lbx, ubx: variable bounds (numpy, length of ``x``).
        dynamics: SX column of the dynamics defects (must equal 0).
    """

    x: ca.SX
    extra: ca.SX
    vehicles: tuple[VehicleVars, ...]
    layout: DecisionLayout
    dt_s: float
    lbx: np.ndarray
    ubx: np.ndarray
    dynamics: ca.SX

    @property
    def n_steps(self) -> int:
        """N, number of sampling intervals."""
        return self.layout.n_steps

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
        states = {}
        for v in self.vehicles:
            tr = trajectories[v.name]
            if tr.t_s.shape[0] != n + 1:
                raise ValueError(f"trajectory of {v.name!r} has {tr.t_s.shape[0]} samples, expected {n + 1}")
            states[v.name] = (tr.position_enu_m, tr.velocity_enu_mps, tr.acceleration_enu_mps2[:n])
        return np.clip(self.layout.pack(extra, states), self.lbx, self.ubx)

    def unpack(self, x: np.ndarray, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Positions (N+1,3), velocities (N+1,3), accelerations (N+1,3) of ``name``.

        The acceleration array gets a trailing zero row so that it has one
        entry per sample like the :class:`Trajectory` arrays (the vehicle is
        at rest at the end).
        """
        pos, vel, acc = self.layout.unpack(x, name)
        return pos, vel, np.vstack([acc, np.zeros((1, 3))])


@dataclass(frozen=True)
class _VehicleBounds:
    """Per-sample bounds of one vehicle: positions, velocities (N+1, 3), accelerations (N, 3)."""

    p_lo: np.ndarray
    p_hi: np.ndarray
    v_lo: np.ndarray
    v_hi: np.ndarray
    a_lo: np.ndarray
    a_hi: np.ndarray


def _vehicle_bounds(veh: Vehicle, n: int, *, start_at_rest: bool, end_at_rest: bool,
                    start_pos: np.ndarray | None, start_vel: np.ndarray | None,
                    vmax: np.ndarray, amax: np.ndarray) -> _VehicleBounds:
    """Limits as bounds, the start state (home at rest unless given) and the final rest fixed."""
    p_lo = np.full((n + 1, 3), -np.inf)
    p_hi = np.full((n + 1, 3), np.inf)
    p_lo[0] = p_hi[0] = np.asarray(veh.home_enu_m if start_pos is None else start_pos, dtype=float)
    v_lo = np.tile(-vmax, (n + 1, 1))
    v_hi = np.tile(vmax, (n + 1, 1))
    if start_vel is not None:
        v_lo[0] = v_hi[0] = np.clip(np.asarray(start_vel, dtype=float), -vmax, vmax)
    elif start_at_rest:
        v_lo[0] = v_hi[0] = 0.0
    if end_at_rest:
        v_lo[n] = v_hi[n] = 0.0
    return _VehicleBounds(p_lo, p_hi, v_lo, v_hi, np.tile(-amax, (n, 1)), np.tile(amax, (n, 1)))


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
    layout = DecisionLayout(n_steps, tuple(v.name for v in vehicles), n_extra)
    extra = ca.SX.sym("extra", n_extra)
    n = n_steps
    blocks: list[ca.SX] = [extra]
    lbx = np.full(layout.size, -np.inf)
    ubx = np.full(layout.size, np.inf)
    defects: list[ca.SX] = []
    vvars: list[VehicleVars] = []
    for veh in vehicles:
        z = ca.SX.sym(veh.name, layout.block_size)
        pos, vel, acc = layout.split(z)
        vvars.append(VehicleVars(veh.name, pos, vel, acc))
        blocks.append(z)
        b = _vehicle_bounds(
            veh, n, start_at_rest=start_at_rest, end_at_rest=end_at_rest,
            start_pos=start_pos_enu_m[veh.name] if start_pos_enu_m else None,
            start_vel=start_vel_enu_mps[veh.name] if start_vel_enu_mps is not None else None,
            vmax=np.asarray(velocity_limits_mps[veh.name] if velocity_limits_mps else veh.max_velocity_mps, float),
            amax=np.asarray(acceleration_limits_mps2[veh.name] if acceleration_limits_mps2
                            else veh.max_acceleration_mps2, float))
        for index, lo, hi in ((layout.position_index(veh.name), b.p_lo, b.p_hi),
                              (layout.velocity_index(veh.name), b.v_lo, b.v_hi),
                              (layout.acceleration_index(veh.name), b.a_lo, b.a_hi)):
            lbx[index] = lo
            ubx[index] = hi
        # Exact zero-order-hold discretisation: linear, whole-matrix expressions.
        defects.append(ca.vec(pos[:, 1:] - pos[:, :-1] - dt_s * vel[:, :-1] - (0.5 * dt_s * dt_s) * acc))
        defects.append(ca.vec(vel[:, 1:] - vel[:, :-1] - dt_s * acc))
    return FleetTranscription(x=ca.vertcat(*blocks), extra=extra, vehicles=tuple(vvars), layout=layout,
                              dt_s=dt_s, lbx=lbx, ubx=ubx, dynamics=ca.vertcat(*defects))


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

    Built from the layout's indices (no symbolic differentiation), in the row
    order of :attr:`FleetTranscription.dynamics`.
    """
    layout = fleet.layout
    n = layout.n_steps
    dt = fleet.dt_s
    rows: list[np.ndarray] = []
    cols: list[np.ndarray] = []
    vals: list[np.ndarray] = []
    r0 = 0
    one = np.ones(3 * n)
    for name in layout.vehicles:
        p, v = layout.position_index(name).reshape(-1), layout.velocity_index(name).reshape(-1)
        a_k = layout.acceleration_index(name).reshape(-1)
        p_k, p_k1, v_k, v_k1 = p[:-3], p[3:], v[:-3], v[3:]
        r = r0 + np.arange(3 * n)
        # p[k+1] - p[k] - dt v[k] - dt^2/2 a[k]
        rows += [r, r, r, r]
        cols += [p_k1, p_k, v_k, a_k]
        vals += [one, -one, -dt * one, -0.5 * dt * dt * one]
        r = r0 + 3 * n + np.arange(3 * n)
        # v[k+1] - v[k] - dt a[k]
        rows += [r, r, r]
        cols += [v_k1, v_k, a_k]
        vals += [one, -one, -dt * one]
        r0 += 6 * n
    return ca.DM.triplet(np.concatenate(rows).tolist(), np.concatenate(cols).tolist(),
                         np.concatenate(vals).tolist(), r0, layout.size)
