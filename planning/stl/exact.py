"""Exact robustness (section 3.3) in numpy, vectorized over time.

Temporal operators reduce sliding windows (a strided view, no copy) row by row,
so the robustness signal at every sample is computed at once.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from numpy.typing import ArrayLike

from planning.stl.evaluator import EXACT, Evaluation, Semantics
from planning.stl.formula import Formula
from planning.stl.ops import NumpyOps

NUMPY = NumpyOps()


def as_signals(signals: Mapping[str, ArrayLike]) -> dict[str, np.ndarray]:
    """Float (T, dim) arrays from array-likes; 1-D inputs become (T, 1)."""
    out: dict[str, np.ndarray] = {}
    for name, value in signals.items():
        arr = np.asarray(value, dtype=float)
        if arr.ndim == 1:
            arr = arr[:, None]
        if arr.ndim != 2:
            raise ValueError(f"signal {name!r} must be (T,) or (T, dim), got shape {arr.shape}")
        out[name] = arr
    return out


def numpy_evaluation(signals: Mapping[str, ArrayLike], semantics: Semantics = EXACT) -> Evaluation:
    """An :class:`Evaluation` over numpy signals (share it to reuse sub-results)."""
    return Evaluation(as_signals(signals), NUMPY, semantics)


def robustness(formula: Formula, signals: Mapping[str, ArrayLike], t: int = 0) -> float:
    """Exact robustness rho(x, t) of ``formula`` at sample ``t``."""
    return float(numpy_evaluation(signals).column(formula, t, 1)[0])


def robustness_signal(formula: Formula, signals: Mapping[str, ArrayLike]) -> np.ndarray:
    """Exact robustness at every sample where it is defined: shape (T - horizon,)."""
    return np.asarray(numpy_evaluation(signals).column(formula), dtype=float)


def named_robustness(formula: Formula, signals: Mapping[str, ArrayLike], semantics: Semantics = EXACT) -> dict[str, float]:
    """Robustness at t = 0 of every named sub-formula, in tree order."""
    ev = numpy_evaluation(signals, semantics)
    return {name: float(ev.column(f, 0, 1)[0]) for name, f in formula.named_subformulas().items()}
