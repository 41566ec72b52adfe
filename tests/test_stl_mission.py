"""Mission formula (2): closed-form robustness of hand-built trajectories, and agreement
between the numpy and CasADi interpreters on the same mission."""

from __future__ import annotations

from dataclasses import replace

import casadi as ca
import numpy as np
import pytest

from planning.errors import PlanningError
from planning.mission import (
    MISSION,
    evaluate,
    mission_casadi,
    mission_formula,
    requirement_robustness,
)
from planning.scenario import (
    Blade,
    BladeSide,
    Box,
    MavlinkConfig,
    ReplanConfig,
    Safety,
    Scenario,
    Target,
    Timing,
    Vehicle,
    Weights,
)
from planning.trajectory import Trajectory

DT = 0.1
N = 60  # 6 s
N_INS = 10  # 1.0 s
N_BLA = 15  # 1.5 s


def _vehicle(name: str, home: tuple[float, float, float], sysid: int) -> Vehicle:
    one = (1.0, 1.0, 1.0)
    return Vehicle(name, home, 0.5, one, one, (2.0, 2.0, 2.0), (5.0, 5.0, 5.0), MavlinkConfig(sysid))


def _scenario() -> Scenario:
    return Scenario(
        name="test",
        timing=Timing(DT, N * DT, 1.0, 1.5),
        workspace=Box("ws", (0.0, 0.0, 0.0), (10.0, 10.0, 6.0)),
        vehicles=(_vehicle("a", (1.0, 1.0, 0.5), 1), _vehicle("b", (9.0, 1.0, 0.5), 2)),
        safety=Safety(1.0, 0.2),
        replan=ReplanConfig(1.0),
        smoothing=10.0,
        weights=Weights(workspace=2, obstacles=4, separation=3, targets=1, blades=1, home=1),
        obstacles=(Box("tower", (4.5, 4.5, 0.0), (5.5, 5.5, 5.0)),),
        targets=(
            Target("T1", Box("T1", (2.0, 6.0, 1.0), (3.0, 7.0, 2.0)), None, ("a",)),
            Target("T2", Box("T2", (7.0, 6.0, 1.0), (8.0, 7.0, 2.0)), None, ("a", "b")),
        ),
        blades=(
            Blade("blade1", (5.0, 8.0, 5.0), (5.0, 8.0, 1.0), 2.0, 0.5, ("b",),
                  (BladeSide("front", Box("front", (6.0, 7.0, 1.0), (8.0, 9.0, 5.0))),)),
        ),
    )


def _traj(pos: np.ndarray, dt: float = DT) -> Trajectory:
    n = pos.shape[0]
    z = np.zeros((n, 3))
    return Trajectory(np.arange(n) * dt, pos, z, z, np.zeros(n))


def _hover(home: tuple[float, float, float], stays: list[tuple[int, int, tuple[float, float, float]]]) -> np.ndarray:
    """At home except at the given points over sample ranges [k0, k1] (teleporting: positions only)."""
    pos = np.tile(np.asarray(home, dtype=float), (N + 1, 1))
    for k0, k1, p in stays:
        pos[k0 : k1 + 1] = p
    return pos


def test_hovering_in_a_target_for_the_inspection_time_scores_the_distance_to_the_nearest_face() -> None:
    sc = _scenario()
    p = (2.3, 6.5, 1.5)  # nearest face of T1: x = 2.0, 0.3 away
    a = _hover((1.0, 1.0, 0.5), [(5, 5 + N_INS, p)])
    b = _hover((9.0, 1.0, 0.5), [])
    reqs = requirement_robustness(sc, {"a": _traj(a), "b": _traj(b)})
    assert reqs["target:T1"] == pytest.approx(0.3)
    # One sample short of T_ins is not an inspection.
    a_short = _hover((1.0, 1.0, 0.5), [(5, 5 + N_INS - 1, p)])
    assert requirement_robustness(sc, {"a": _traj(a_short), "b": _traj(b)})["target:T1"] < 0


def test_a_target_never_visited_is_violated_by_the_closest_approach() -> None:
    sc = _scenario()
    a = _hover((1.0, 1.0, 0.5), [(0, N, (2.5, 5.3, 1.5))])  # 0.7 m short of T1 along y
    b = _hover((9.0, 1.0, 0.5), [])
    reqs = requirement_robustness(sc, {"a": _traj(a), "b": _traj(b)})
    assert reqs["target:T1"] == pytest.approx(-0.7)
    # T2 may be done by either vehicle; neither comes closer than b's home.
    assert reqs["target:T2"] < 0


def test_only_capable_vehicles_count_for_a_task() -> None:
    sc = _scenario()
    a = _hover((1.0, 1.0, 0.5), [])
    b = _hover((9.0, 1.0, 0.5), [(5, 5 + N_INS, (2.5, 6.5, 1.5))])  # b inside T1, not allowed
    assert requirement_robustness(sc, {"a": _traj(a), "b": _traj(b)})["target:T1"] < 0


def test_separation_is_min_distance_minus_gamma() -> None:
    sc = _scenario()
    rng = np.random.default_rng(3)
    a = rng.uniform((0.5, 0.5, 0.5), (4.0, 4.0, 5.0), size=(N + 1, 3))
    b = rng.uniform((3.0, 3.0, 0.5), (9.0, 9.0, 5.0), size=(N + 1, 3))
    reqs = requirement_robustness(sc, {"a": _traj(a), "b": _traj(b)})
    want = np.min(np.linalg.norm(a - b, axis=1)) - sc.safety.min_separation_m
    assert reqs["separation"] == pytest.approx(want, abs=1e-12)


def test_workspace_obstacles_and_home_closed_form() -> None:
    sc = _scenario()
    a = _hover((1.0, 1.0, 0.5), [(10, 12, (4.8, 5.0, 2.0))])  # 0.3 m deep into the tower (x face 4.5)
    a[-1] = (1.1, 1.0, 0.5)  # ends 0.4 m from its home box's x face
    b = _hover((9.0, 1.0, 0.5), [(20, 20, (9.0, 9.8, 0.5))])  # 0.2 m from the workspace's y = 10 face
    reqs = requirement_robustness(sc, {"a": _traj(a), "b": _traj(b)})
    assert reqs["obstacles:a"] == pytest.approx(-0.3)
    assert reqs["obstacles:b"] == pytest.approx(3.5)  # at home: 3.5 m beyond the x = 5.5 and y = 4.5 faces
    assert reqs["workspace:b"] == pytest.approx(0.2)
    assert reqs["workspace:a"] == pytest.approx(0.5)  # z = 0.5 above the floor
    assert reqs["home:a"] == pytest.approx(0.4)
    assert reqs["home:b"] == pytest.approx(0.5)


def test_blade_side_needs_the_box_and_the_distance_band() -> None:
    sc = _scenario()
    # Blade segment x = 5, y = 8, z in [1, 5]; 2.0 m away at x = 7: inside "front", band margin 0.5.
    b = _hover((9.0, 1.0, 0.5), [(20, 20 + N_BLA, (7.0, 8.0, 3.0))])
    a = _hover((1.0, 1.0, 0.5), [])
    reqs = requirement_robustness(sc, {"a": _traj(a), "b": _traj(b)})
    assert reqs["blade:front"] == pytest.approx(0.5)  # band |2.0 - 2.0| <= 0.5; box faces 1.0 away
    b_far = _hover((9.0, 1.0, 0.5), [(20, 20 + N_BLA, (7.8, 8.0, 3.0))])  # 2.8 m: 0.3 outside the band
    reqs = requirement_robustness(sc, {"a": _traj(a), "b": _traj(b_far)})
    assert reqs["blade:front"] == pytest.approx(-0.3)


def test_mission_is_the_minimum_of_its_requirements_and_smooth_is_below_exact() -> None:
    sc = _scenario()
    a = _hover((1.0, 1.0, 0.5), [(5, 5 + N_INS, (2.5, 6.5, 1.5)), (25, 25 + N_INS, (7.5, 6.5, 1.5))])
    b = _hover((9.0, 1.0, 0.5), [(20, 20 + N_BLA, (7.0, 8.0, 3.0))])
    trajs = {"a": _traj(a), "b": _traj(b)}
    rob = evaluate(sc, trajs)
    assert set(rob.requirements) == {
        "workspace:a", "workspace:b", "obstacles:a", "obstacles:b", "separation",
        "target:T1", "target:T2", "blade:front", "home:a", "home:b",
    }
    assert rob.exact == pytest.approx(min(rob.requirements.values()))
    assert rob.exact > 0
    assert rob.smooth <= rob.exact
    # With lambda = 10 the many min/max terms cost more than the 0.5 m margin
    # (about ln(n)/lambda each), so the smooth value here is not even positive.
    sharp = replace(sc, smoothing=2000.0)
    assert evaluate(sharp, trajs).smooth == pytest.approx(rob.exact, abs=0.01)
    weighted = evaluate(sharp, trajs, weighted=True)
    # Every requirement holds: the weighted value is min (1 - w_i / sum w) rho_i.
    f = mission_formula(sc)
    assert f.weights is not None
    total = sum(f.weights)
    want = min((1 - w / total) * rob.requirements[str(c.name)] for c, w in zip(f.children, f.weights, strict=True))
    assert weighted.smooth == pytest.approx(want, abs=0.01)


def test_resampling_a_finer_trajectory_gives_the_same_values() -> None:
    sc = _scenario()
    rng = np.random.default_rng(5)
    a = rng.uniform(1.0, 4.0, size=(N + 1, 3))
    b = rng.uniform(6.0, 9.0, size=(N + 1, 3))
    coarse = requirement_robustness(sc, {"a": _traj(a), "b": _traj(b)})
    fine_t = np.arange(2 * N + 1) * DT / 2

    def fine(p: np.ndarray) -> Trajectory:
        q = np.stack([np.interp(fine_t, np.arange(N + 1) * DT, p[:, j]) for j in range(3)], axis=1)
        v = np.gradient(q, DT / 2, axis=0)
        return Trajectory(fine_t, q, v, np.zeros_like(q), np.zeros(fine_t.size))

    # Hermite interpolation through the same knots: every coarse sample is a knot of the fine one.
    refined = requirement_robustness(sc, {"a": fine(a), "b": fine(b)})
    for k, v in coarse.items():
        assert refined[k] == pytest.approx(v, abs=1e-9), k


def test_missing_vehicle_is_named() -> None:
    sc = _scenario()
    with pytest.raises(PlanningError, match="'b'"):
        requirement_robustness(sc, {"a": _traj(_hover((1.0, 1.0, 0.5), []))})


@pytest.mark.parametrize("kind", ["SX", "MX"])
def test_casadi_mission_agrees_with_numpy(kind: str) -> None:
    sc = _scenario()
    rng = np.random.default_rng(11)
    pos = {"a": rng.uniform(0.5, 9.5, size=(N + 1, 3)), "b": rng.uniform(0.5, 9.5, size=(N + 1, 3))}
    trajs = {k: _traj(v) for k, v in pos.items()}
    sym_t = getattr(ca, kind)
    syms = {v: sym_t.sym(v, N + 1, 3) for v in sc.vehicle_names}
    args = [syms[v] for v in sc.vehicle_names]
    vals = [pos[v] for v in sc.vehicle_names]

    exact = mission_casadi(sc, syms, exact=True)
    reqs = requirement_robustness(sc, trajs)
    fn = ca.Function("exact", args, [exact[k] for k in (MISSION, *reqs)])
    got = [float(x) for x in fn(*vals)]
    assert got[0] == pytest.approx(min(reqs.values()), abs=1e-9)
    for g, (name, want) in zip(got[1:], reqs.items(), strict=True):
        assert g == pytest.approx(want, abs=1e-9), name

    for weighted in (False, True):
        smooth = mission_casadi(sc, syms, weighted=weighted)[MISSION]
        fn = ca.Function("smooth", args, [smooth, ca.gradient(smooth, ca.vertcat(*[ca.vec(a) for a in args]))])
        value, grad = fn(*vals)
        assert float(value) == pytest.approx(evaluate(sc, trajs, weighted=weighted).smooth, abs=1e-9)
        assert np.isfinite(np.asarray(grad)).all()


def test_casadi_gradient_is_finite_when_vehicles_coincide() -> None:
    sc = _scenario()
    syms = {v: ca.SX.sym(v, N + 1, 3) for v in sc.vehicle_names}
    sep = mission_casadi(sc, syms)["separation"]
    x = ca.vertcat(*[ca.vec(syms[v]) for v in sc.vehicle_names])
    same = np.full((N + 1, 3), 3.0)
    g = ca.Function("g", [x], [ca.gradient(sep, x)])(np.concatenate([same.ravel("F"), same.ravel("F")]))
    assert np.isfinite(np.asarray(g)).all()


def test_mission_formula_names_and_weights() -> None:
    sc = _scenario()
    f = mission_formula(sc)
    assert f.name == MISSION
    names = [c.name for c in f.children]
    assert names[:2] == ["workspace:a", "workspace:b"]
    assert f.weights is not None
    w = dict(zip(names, f.weights, strict=True))
    assert w["obstacles:a"] == 4 and w["separation"] == 3 and w["target:T1"] == 1 and w["workspace:b"] == 2
    assert f.horizon == N
    assert mission_formula(sc) is f  # built once per scenario
