"""Smooth robustness (section 3.4): log-sum-exp minimum, sound softmax-weighted maximum.

    min(r_1..r_n) ~ -1/lambda log sum_i exp(-lambda r_i)                 (<= min)
    max(r_1..r_n) ~ sum_i r_i exp(lambda r_i) / sum_i exp(lambda r_i)   (<= max)

Both under-approximate, and negation is pushed to the predicates during the
walk, so the smooth robustness of any formula is a lower bound of the exact one
(sound: positive smooth robustness implies satisfaction) and tends to it as
lambda grows. The log-sum-exp min underestimates by at most ln(n)/lambda for n
terms; the softmax max by at most (n-1)/(e lambda) -- with the hundreds of
time steps in a mission window both are visible at lambda = 10.

Every exponent is shifted by the exact row extreme, so nothing overflows for
any lambda * |r|.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from planning.stl.casadi_backend import CasadiOps
from planning.stl.evaluator import Semantics
from planning.stl.exact import NUMPY, numpy_evaluation
from planning.stl.formula import Formula


def smooth_min(values: ArrayLike, lam: float) -> float:
    """-1/lam log sum exp(-lam r) of a 1-D array (a lower bound of its min)."""
    return float(NUMPY.row_smin(np.asarray(values, dtype=float).reshape(1, -1), lam)[0])


def smooth_max(values: ArrayLike, lam: float) -> float:
    """sum r e^{lam r} / sum e^{lam r} of a 1-D array (a lower bound of its max)."""
    return float(NUMPY.row_smax(np.asarray(values, dtype=float).reshape(1, -1), lam)[0])


def casadi_smooth_min(values: Any, lam: float) -> Any:
    """CasADi smooth min of all entries of a vector expression."""
    return CasadiOps.row_smin(values.reshape((1, -1)), lam)


def casadi_smooth_max(values: Any, lam: float) -> Any:
    """CasADi sound smooth max of all entries of a vector expression."""
    return CasadiOps.row_smax(values.reshape((1, -1)), lam)


def smooth_robustness(formula: Formula, signals: Mapping[str, ArrayLike], lam: float, t: int = 0) -> float:
    """Smooth robustness of ``formula`` at sample ``t`` with smoothing ``lam``."""
    return float(numpy_evaluation(signals, Semantics(smoothing=lam)).column(formula, t, 1)[0])


def smooth_robustness_signal(formula: Formula, signals: Mapping[str, ArrayLike], lam: float) -> np.ndarray:
    """Smooth robustness at every sample where it is defined."""
    return np.asarray(numpy_evaluation(signals, Semantics(smoothing=lam)).column(formula), dtype=float)
