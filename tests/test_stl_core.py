"""Property tests of the STL interpreters: exact against a brute-force reference,
negation/and/or identities, smooth lower bounds and convergence, numpy vs CasADi."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planning.stl.casadi_backend import casadi_robustness
from planning.stl.evaluator import Semantics
from planning.stl.exact import robustness, robustness_signal
from planning.stl.formula import (
    Always,
    And,
    Eventually,
    Formula,
    Implies,
    Interval,
    Next,
    Not,
    Or,
    Predicate,
    Until,
)
from planning.stl.predicates import Affine
from planning.stl.smooth import (
    casadi_smooth_max,
    casadi_smooth_min,
    smooth_max,
    smooth_min,
    smooth_robustness,
    smooth_robustness_signal,
)
from planning.stl.weighted import weighted_robustness

PREDS = [
    Predicate(Affine("x", (1.0, 0.0), 0.0), "x0 >= 0"),
    Predicate(Affine("x", (0.0, -1.0), 0.5), "x1 <= 0.5"),
    Predicate(Affine("x", (0.5, 0.5), -0.2), "mean >= 0.1"),
]

intervals = st.tuples(st.integers(0, 3), st.integers(0, 3)).map(lambda ab: Interval(ab[0], ab[0] + ab[1]))
weights2 = st.none() | st.tuples(st.floats(0.5, 3.0), st.floats(0.5, 3.0))


def _extend(children: st.SearchStrategy[Formula]) -> st.SearchStrategy[Formula]:
    pair = st.tuples(children, children)
    return st.one_of(
        children.map(Not),
        st.tuples(children, children, weights2).map(lambda a: And((a[0], a[1]), a[2])),
        st.tuples(children, children, weights2).map(lambda a: Or((a[0], a[1]), a[2])),
        pair.map(lambda a: Implies(a[0], a[1])),
        st.tuples(children, intervals).map(lambda a: Always(a[0], a[1])),
        st.tuples(children, intervals).map(lambda a: Eventually(a[0], a[1])),
        st.tuples(children, st.integers(1, 2)).map(lambda a: Next(a[0], a[1])),
        st.tuples(children, children, intervals).map(lambda a: Until(a[0], a[1], a[2])),
    )


formulas = st.recursive(st.sampled_from(PREDS), _extend, max_leaves=6)


def _signal(f: Formula, extra: int, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {"x": rng.uniform(-3.0, 3.0, size=(f.horizon + extra, 2))}


def _ref(f: Formula, x: np.ndarray, t: int) -> float:
    """Plain recursion over the definitions of section 3.3."""
    if isinstance(f, Predicate):
        assert isinstance(f.fn, Affine)
        return float(sum(c * v for c, v in zip(f.fn.coeffs, x[t], strict=True)) + f.fn.offset)
    if isinstance(f, Not):
        return -_ref(f.child, x, t)
    if isinstance(f, And):
        return min(_ref(c, x, t) for c in f.args)
    if isinstance(f, Or):
        return max(_ref(c, x, t) for c in f.args)
    if isinstance(f, Implies):
        return max(-_ref(f.lhs, x, t), _ref(f.rhs, x, t))
    if isinstance(f, Always):
        return min(_ref(f.child, x, t + k) for k in range(f.interval.a, f.interval.b + 1))
    if isinstance(f, Eventually):
        return max(_ref(f.child, x, t + k) for k in range(f.interval.a, f.interval.b + 1))
    if isinstance(f, Next):
        return _ref(f.child, x, t + f.steps)
    if isinstance(f, Until):
        return max(
            min(_ref(f.rhs, x, t + k), min(_ref(f.lhs, x, t + u) for u in range(k + 1)))
            for k in range(f.interval.a, f.interval.b + 1)
        )
    raise TypeError(type(f))


@settings(max_examples=150, deadline=None)
@given(formulas, st.integers(1, 6), st.integers(0, 2**31))
def test_exact_matches_brute_force_at_every_sample(f: Formula, extra: int, seed: int) -> None:
    sig = _signal(f, extra, seed)
    got = robustness_signal(f, sig)
    want = [_ref(f, sig["x"], t) for t in range(extra)]
    assert got.shape == (extra,)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)


@settings(max_examples=80, deadline=None)
@given(formulas, formulas, st.integers(0, 2**31))
def test_negation_and_or_identities(f: Formula, g: Formula, seed: int) -> None:
    sig = _signal(f & g, 3, seed)
    rf, rg = robustness(f, sig), robustness(g, sig)
    assert robustness(~f, sig) == pytest.approx(-rf, abs=1e-12)
    assert robustness(f & g, sig) == pytest.approx(min(rf, rg), abs=1e-12)
    assert robustness(f | g, sig) == pytest.approx(max(rf, rg), abs=1e-12)
    assert smooth_robustness(~~f, sig, 7.0) == pytest.approx(smooth_robustness(f, sig, 7.0), abs=1e-12)


@settings(max_examples=150, deadline=None)
@given(formulas, st.integers(1, 4), st.integers(0, 2**31), st.sampled_from([0.5, 3.0, 10.0, 100.0]))
def test_smooth_is_a_lower_bound_of_exact(f: Formula, extra: int, seed: int, lam: float) -> None:
    # Holds for any formula, negations included (negation is pushed to predicates).
    sig = _signal(f, extra, seed)
    assert np.all(smooth_robustness_signal(f, sig, lam) <= robustness_signal(f, sig) + 1e-9)


@settings(max_examples=100, deadline=None)
@given(formulas, st.integers(0, 2**31))
def test_smooth_converges_to_exact(f: Formula, seed: int) -> None:
    sig = _signal(f, 2, seed)
    exact = robustness(f, sig)
    assert abs(smooth_robustness(f, sig, 1e5) - exact) < 1e-3
    assert abs(smooth_robustness(f, sig, 1e5) - exact) <= abs(smooth_robustness(f, sig, 1.0) - exact) + 1e-9


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-50, 50), min_size=1, max_size=40), st.floats(0.1, 100.0))
def test_smooth_min_max_bounds_and_monotone_in_lambda(values: list[float], lam: float) -> None:
    lo, hi = min(values), max(values)
    n = len(values)
    smin, smax = smooth_min(values, lam), smooth_max(values, lam)
    assert lo - math.log(n) / lam - 1e-9 <= smin <= lo + 1e-9
    assert hi - (n - 1) / (math.e * lam) - 1e-9 <= smax <= hi + 1e-9
    assert smin - 1e-9 <= smooth_min(values, 2 * lam)


def test_no_overflow_at_large_lambda_r() -> None:
    values = np.array([500.0, -500.0, 0.0, 499.0])
    lam = 10.0  # lambda * |r| = 5000, far beyond exp's 709
    assert smooth_min(values, lam) == pytest.approx(-500.0, abs=1e-9)
    assert smooth_max(values, lam) == pytest.approx(500.0, abs=1e-3)
    x = ca.SX.sym("x", 4)
    fn = ca.Function("f", [x], [casadi_smooth_min(x, lam), casadi_smooth_max(x, lam),
                                ca.gradient(casadi_smooth_min(x, lam), x)])
    smin, smax, grad = (np.asarray(v, dtype=float) for v in fn(values))
    assert np.isfinite(grad).all()
    assert smin.item() == pytest.approx(-500.0, abs=1e-9)
    assert smax.item() == pytest.approx(500.0, abs=1e-3)
    np.testing.assert_allclose(grad.ravel(), [0, 1, 0, 0], atol=1e-12)


@settings(max_examples=25, deadline=None)
@given(formulas, st.integers(1, 3), st.integers(0, 2**31))
def test_numpy_and_casadi_interpreters_agree(f: Formula, extra: int, seed: int) -> None:
    sig = _signal(f, extra, seed)
    x = ca.SX.sym("x", *sig["x"].shape)
    for sem in (Semantics(), Semantics(smoothing=4.0), Semantics(weighted=True),
                Semantics(smoothing=4.0, weighted=True)):
        fn = ca.Function("rho", [x], [casadi_robustness(f, {"x": x}, sem, t=extra - 1)])
        got = float(fn(sig["x"]).full().item())
        if sem.weighted:
            want = weighted_robustness(f, sig, smoothing=sem.smoothing, t=extra - 1)
        elif sem.smoothing is not None:
            want = smooth_robustness(f, sig, sem.smoothing, t=extra - 1)
        else:
            want = robustness(f, sig, t=extra - 1)
        assert got == pytest.approx(want, abs=1e-9, rel=1e-9)


@settings(max_examples=80, deadline=None)
@given(formulas, st.integers(0, 2**31))
def test_weighted_keeps_the_sign_and_ignores_unweighted_nodes(f: Formula, seed: int) -> None:
    sig = _signal(f, 1, seed)
    exact, weighted = robustness(f, sig), weighted_robustness(f, sig)
    assert np.sign(weighted) == np.sign(exact) or abs(exact) < 1e-12
    unweighted = all(getattr(n, "weights", None) is None for n in f.walk())
    if unweighted:
        assert weighted == pytest.approx(exact, abs=1e-12)


def test_weighted_conjunction_closed_form() -> None:
    p, q = PREDS[0], PREDS[1]
    sig = {"x": np.array([[2.0, 1.5]])}  # rho_p = 2, rho_q = -1
    f = And((p, q), weights=(1.0, 3.0))  # wbar = (1/4, 3/4)
    # min((1 - 1/4) * 2, 3/4 * -1) = -0.75
    assert weighted_robustness(f, sig) == pytest.approx(-0.75)
    g = Or((p, q), weights=(1.0, 3.0))
    # max(1/4 * 2, (1 - 3/4) * -1) = 0.5
    assert weighted_robustness(g, sig) == pytest.approx(0.5)
    assert weighted_robustness(~f, sig) == pytest.approx(0.75)


def test_time_weights_on_always() -> None:
    p = PREDS[0]
    sig = {"x": np.array([[1.0, 0.0], [4.0, 0.0]])}
    f = p.always(0, 1, time_weights=(3.0, 1.0))  # wbar = (3/4, 1/4)
    assert weighted_robustness(f, sig) == pytest.approx(min(0.25 * 1.0, 0.75 * 4.0))


def test_short_signal_is_refused_with_the_horizon() -> None:
    f = PREDS[0].always(0, 10).named("long")
    with pytest.raises(ValueError, match="long looks 10 steps ahead"):
        robustness(f, {"x": np.zeros((5, 2))})


def test_operators_return_new_nodes_and_flatten_anonymous_conjunctions() -> None:
    p, q, r = PREDS
    f = p & q & r
    assert isinstance(f, And) and f.args == (p, q, r)
    named = (p & q).named("pq")
    g = named & r
    assert g.args == (named, r)
    assert (p | q | r).args == (p, q, r)
    assert p.eventually(1, 3).interval == Interval(1, 3)
    assert f.named_subformulas() == {}
    assert g.named_subformulas() == {"pq": named}
    with pytest.raises(ValueError):
        Interval(3, 1)
    with pytest.raises(ValueError):
        And((p, q), weights=(1.0, -1.0))


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 70), st.integers(1, 40), st.integers(0, 2**31), st.sampled_from([0.7, 10.0, 300.0]))
def test_block_window_reductions_equal_direct_ones(width: int, length: int, seed: int, lam: float) -> None:
    from planning.stl import windows
    from planning.stl.casadi_backend import CASADI
    from planning.stl.exact import NUMPY

    col = np.random.default_rng(seed).uniform(-20, 20, size=length + width - 1)
    table = NUMPY.windows(col, 0, width, length)
    want = {
        "min": table.min(axis=1), "max": table.max(axis=1),
        "smin": NUMPY.row_smin(table, lam), "smax": NUMPY.row_smax(table, lam),
    }
    dm = ca.DM(col)
    for ops, arg, unpack in ((NUMPY, col, np.asarray), (CASADI, dm, lambda v: np.asarray(v).ravel())):
        got = {
            "min": windows.window_min(ops, arg, width, length),
            "max": windows.window_max(ops, arg, width, length),
            "smin": windows.window_smin(ops, arg, width, length, lam),
            "smax": windows.window_smax(ops, arg, width, length, lam),
        }
        for k in want:
            np.testing.assert_allclose(unpack(got[k]), want[k], rtol=1e-10, atol=1e-10, err_msg=k)


def test_no_overflow_through_nested_windows_at_large_lambda_r() -> None:
    p = PREDS[0]
    f = (p.always(0, 30) | ~p.eventually(0, 30)).eventually(0, 30)
    x = np.zeros((f.horizon + 5, 2))
    x[:, 0] = np.where(np.arange(x.shape[0]) % 7 == 0, -5.0, 5.0)  # lambda |r| = 5000
    lam = 1000.0
    exact = robustness_signal(f, {"x": x})
    smooth = smooth_robustness_signal(f, {"x": x}, lam)
    assert np.isfinite(smooth).all()
    assert np.all(smooth <= exact + 1e-12) and np.all(exact - smooth < 0.05)
    xs = ca.SX.sym("x", *x.shape)
    expr = casadi_robustness(f, {"x": xs}, Semantics(smoothing=lam))
    fn = ca.Function("f", [xs], [expr, ca.gradient(expr, xs)])
    value, grad = fn(x)
    assert float(value) == pytest.approx(smooth[0], abs=1e-9)
    assert np.isfinite(np.asarray(grad)).all()
