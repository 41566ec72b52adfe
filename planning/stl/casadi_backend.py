"""CasADi backend: the same STL walk and predicates, building symbolic expressions.

Works on SX or MX (and DM for testing). Columns are (L, 1) matrices and tables
(L, k). The graph is kept small by working on whole columns: a window table of
width w is ``horzcat`` of w shifted slices, and a row reduction folds ``fmin``
/ ``fmax`` over the w columns, so Python builds O(w) matrix operations per node
rather than one object per time step. A single row is reduced with
``mmin``/``mmax``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from functools import reduce
from typing import Any

import casadi as ca

from planning.stl.evaluator import EXACT, Evaluation, Semantics
from planning.stl.formula import Formula
from planning.stl.ops import SQRT_FLOOR

Mat = Any  # ca.SX | ca.MX | ca.DM


def _dm_row(v: Sequence[float]) -> ca.DM:
    return ca.DM([[float(x) for x in v]])


class CasadiOps:
    """CasADi backend: columns are (L, 1) matrices, tables (L, k)."""

    name = "casadi"

    # --- structure -------------------------------------------------------
    @staticmethod
    def table(cols: Sequence[Mat]) -> Mat:
        return ca.horzcat(*cols)

    @staticmethod
    def windows(col: Mat, offset: int, width: int, length: int) -> Mat:
        if length == 1:
            return col[offset : offset + width].T
        return ca.horzcat(*[col[offset + s : offset + s + length] for s in range(width)])

    @staticmethod
    def shift(col: Mat, offset: int, length: int) -> Mat:
        return col[offset : offset + length]

    @staticmethod
    def rows(signal: Mat, start: int, length: int) -> Mat:
        return signal[start : start + length, :]

    # --- elementwise -----------------------------------------------------
    @staticmethod
    def neg(x: Mat) -> Mat:
        return -x

    @staticmethod
    def minimum(a: Mat, b: Mat) -> Mat:
        return ca.fmin(a, b)

    @staticmethod
    def maximum(a: Mat, b: Mat) -> Mat:
        return ca.fmax(a, b)

    @staticmethod
    def abs(x: Mat) -> Mat:
        return ca.fabs(x)

    @staticmethod
    def exp(x: Mat) -> Mat:
        return ca.exp(x)

    @staticmethod
    def log1p(x: Mat) -> Mat:
        return ca.log1p(x)

    @staticmethod
    def component(x: Mat, j: int) -> Mat:
        return x[:, j]

    @staticmethod
    def dot_rows(x: Mat, v: Sequence[float]) -> Mat:
        return ca.mtimes(x, _dm_row(v).T)

    @staticmethod
    def sub_point(x: Mat, p: Sequence[float]) -> Mat:
        return x - ca.repmat(_dm_row(p), x.shape[0], 1)

    @staticmethod
    def outer(col: Mat, v: Sequence[float]) -> Mat:
        return ca.mtimes(col, _dm_row(v))

    @staticmethod
    def clip(x: Mat, lo: float, hi: float) -> Mat:
        return ca.fmin(ca.fmax(x, lo), hi)

    @staticmethod
    def norm_rows(x: Mat) -> Mat:
        # sqrt's derivative is infinite at 0; the floor makes it 0 there instead
        # of NaN (two vehicles at the same point, a point on the blade axis).
        return ca.sqrt(ca.fmax(ca.sum2(x * x), SQRT_FLOOR))

    @staticmethod
    def weight_conj(t: Mat, wbar: Sequence[float]) -> Mat:
        w = ca.repmat(_dm_row(wbar), t.shape[0], 1)
        return (1.0 - w) * ca.fmax(t, 0.0) + w * ca.fmin(t, 0.0)

    @staticmethod
    def weight_disj(t: Mat, wbar: Sequence[float]) -> Mat:
        w = ca.repmat(_dm_row(wbar), t.shape[0], 1)
        return w * ca.fmax(t, 0.0) + (1.0 - w) * ca.fmin(t, 0.0)

    # --- row reductions --------------------------------------------------
    @staticmethod
    def row_min(t: Mat) -> Mat:
        if t.shape[1] == 1:
            return t
        if t.shape[0] == 1:
            return ca.mmin(t)
        return reduce(ca.fmin, [t[:, j] for j in range(t.shape[1])])

    @staticmethod
    def row_max(t: Mat) -> Mat:
        if t.shape[1] == 1:
            return t
        if t.shape[0] == 1:
            return ca.mmax(t)
        return reduce(ca.fmax, [t[:, j] for j in range(t.shape[1])])

    @classmethod
    def row_smin(cls, t: Mat, lam: float) -> Mat:
        if t.shape[1] == 1:
            return t
        # Shift by the exact minimum: every exp argument is <= 0. The shift
        # cancels analytically, so the value and derivatives are those of the
        # plain log-sum-exp.
        m = cls.row_min(t)
        d = t - ca.repmat(m, 1, t.shape[1])
        return m - ca.log(ca.sum2(ca.exp(-lam * d))) / lam

    @classmethod
    def row_smax(cls, t: Mat, lam: float) -> Mat:
        if t.shape[1] == 1:
            return t
        m = cls.row_max(t)
        d = t - ca.repmat(m, 1, t.shape[1])
        e = ca.exp(lam * d)
        return m + ca.sum2(d * e) / ca.sum2(e)


CASADI = CasadiOps()


def casadi_evaluation(signals: Mapping[str, Mat], semantics: Semantics = EXACT) -> Evaluation:
    """An :class:`Evaluation` building CasADi expressions from (T, dim) symbols.

    Share one evaluation between formulas over the same symbols: common
    sub-formulas (the same node object) are then built once.
    """
    return Evaluation(signals, CASADI, semantics)


def casadi_robustness(formula: Formula, signals: Mapping[str, Mat], semantics: Semantics = EXACT, t: int = 0) -> Mat:
    """Scalar CasADi expression of the robustness of ``formula`` at sample ``t``."""
    return casadi_evaluation(signals, semantics).column(formula, t, 1)
