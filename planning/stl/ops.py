"""Array backends the interpreters and predicates are written against.

A backend provides the few operations the STL walk and the predicates need, on
its own matrix type. Robustness signals are "columns" of L values (a 1-D numpy
array here, an (L, 1) CasADi matrix in :mod:`planning.stl.casadi_backend`);
"tables" are (L, k) matrices whose rows are reduced by min/max.

The smooth reductions (section 3.4) shift by the exact row extreme before
exponentiating, so no ``exp`` argument is ever positive: no overflow for any
lambda * |r| (an unshifted ``exp(lambda r)`` overflows beyond 709).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

# Squared distances below this are clamped before sqrt, keeping the derivative
# of a distance finite (zero) where two points coincide; affects values only
# below 1e-6 m.
SQRT_FLOOR = 1e-12


class NumpyOps:
    """numpy backend: columns are 1-D float arrays, tables 2-D (L, k) arrays."""

    name = "numpy"

    # --- structure -------------------------------------------------------
    @staticmethod
    def table(cols: Sequence[np.ndarray]) -> np.ndarray:
        """Stack k columns of length L into an (L, k) table."""
        return np.stack(cols, axis=1)

    @staticmethod
    def windows(col: np.ndarray, offset: int, width: int, length: int) -> np.ndarray:
        """(length, width) table with entry [t, s] = col[offset + t + s] (a view, no copy)."""
        if length == 1:
            return col[offset : offset + width][None, :]
        return sliding_window_view(col[offset : offset + length + width - 1], width)

    @staticmethod
    def shift(col: np.ndarray, offset: int, length: int) -> np.ndarray:
        """col[offset : offset + length]."""
        return col[offset : offset + length]

    @staticmethod
    def rows(signal: np.ndarray, start: int, length: int) -> np.ndarray:
        """Rows [start, start + length) of a (T, dim) signal."""
        return signal[start : start + length]

    # --- elementwise -----------------------------------------------------
    @staticmethod
    def neg(x: np.ndarray) -> np.ndarray:
        return -x

    @staticmethod
    def minimum(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return np.minimum(a, b)

    @staticmethod
    def maximum(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return np.maximum(a, b)

    @staticmethod
    def abs(x: np.ndarray) -> np.ndarray:
        return np.abs(x)

    @staticmethod
    def exp(x: np.ndarray) -> np.ndarray:
        return np.exp(x)

    @staticmethod
    def log1p(x: np.ndarray) -> np.ndarray:
        return np.log1p(x)

    @staticmethod
    def component(x: np.ndarray, j: int) -> np.ndarray:
        """Column j of an (L, dim) signal."""
        return x[:, j]

    @staticmethod
    def dot_rows(x: np.ndarray, v: Sequence[float]) -> np.ndarray:
        """Row-wise dot product x[t] . v."""
        return x @ np.asarray(v, dtype=float)

    @staticmethod
    def sub_point(x: np.ndarray, p: Sequence[float]) -> np.ndarray:
        """x[t] - p for every row."""
        return x - np.asarray(p, dtype=float)

    @staticmethod
    def outer(col: np.ndarray, v: Sequence[float]) -> np.ndarray:
        """(L, dim) matrix col[t] * v."""
        return np.outer(col, np.asarray(v, dtype=float))

    @staticmethod
    def clip(x: np.ndarray, lo: float, hi: float) -> np.ndarray:
        return np.clip(x, lo, hi)

    @staticmethod
    def norm_rows(x: np.ndarray) -> np.ndarray:
        """Euclidean norm of each row (derivative-safe at 0, see SQRT_FLOOR)."""
        return np.sqrt(np.maximum(np.einsum("ij,ij->i", x, x), SQRT_FLOOR))

    @staticmethod
    def weight_conj(t: np.ndarray, wbar: Sequence[float]) -> np.ndarray:
        """wSTL conjunct scaling of column i of an (L, k) table by normalised weight wbar[i]:
        ((1/2 - wbar) sign(r) + 1/2) r = (1 - wbar) r+ + wbar r-."""
        w = np.asarray(wbar, dtype=float)
        return (1.0 - w) * np.maximum(t, 0.0) + w * np.minimum(t, 0.0)

    @staticmethod
    def weight_disj(t: np.ndarray, wbar: Sequence[float]) -> np.ndarray:
        """wSTL disjunct scaling: ((wbar - 1/2) sign(r) + 1/2) r = wbar r+ + (1 - wbar) r-."""
        w = np.asarray(wbar, dtype=float)
        return w * np.maximum(t, 0.0) + (1.0 - w) * np.minimum(t, 0.0)

    # --- row reductions --------------------------------------------------
    @staticmethod
    def row_min(t: np.ndarray) -> np.ndarray:
        return t.min(axis=1)

    @staticmethod
    def row_max(t: np.ndarray) -> np.ndarray:
        return t.max(axis=1)

    @staticmethod
    def row_smin(t: np.ndarray, lam: float) -> np.ndarray:
        """-1/lam log sum exp(-lam r), shifted by the row minimum (<= min)."""
        m = t.min(axis=1, keepdims=True)
        s = np.exp(-lam * (t - m)).sum(axis=1)
        return m[:, 0] - np.log(s) / lam

    @staticmethod
    def row_smax(t: np.ndarray, lam: float) -> np.ndarray:
        """sum r e^{lam r} / sum e^{lam r}, shifted by the row maximum (<= max)."""
        m = t.max(axis=1, keepdims=True)
        d = t - m
        e = np.exp(lam * d)
        return m[:, 0] + (d * e).sum(axis=1) / e.sum(axis=1)
