"""Weighted robustness of wSTL formulas (sections 3.5 and 4.4).

A weighted conjunction with positive weights w (normalised wbar = w / sum w)
follows the generalised robustness of Mehdipour et al. [30] used in 4.4:

    wrho(and) = min_i ((1/2 - wbar_i) sign(r_i) + 1/2) r_i
              = min_i ((1 - wbar_i) r_i+ + wbar_i r_i-)

and a weighted disjunction ``max_i ((wbar_i - 1/2) sign(r_i) + 1/2) r_i``. Time
weights of G_I / F_I / U_I weight the samples of I the same way. The scaling
keeps each sign, so satisfaction is unchanged; what changes is which conjunct
dominates: a heavily weighted requirement's violation counts fully while a
lightly weighted one's is shrunk. Nodes without weights reduce as plain STL.

With ``smoothing`` the min/max after scaling are the smooth ones of section 3.4
(the paper's weighted smooth robustness); the scaling is piecewise linear
(a kink at r = 0), which IPOPT tolerates.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from numpy.typing import ArrayLike

from planning.stl.evaluator import Semantics
from planning.stl.exact import numpy_evaluation
from planning.stl.formula import Formula


def weighted_robustness(
    formula: Formula, signals: Mapping[str, ArrayLike], *, smoothing: float | None = None, t: int = 0
) -> float:
    """Weighted (optionally smooth) robustness of ``formula`` at sample ``t``."""
    sem = Semantics(smoothing=smoothing, weighted=True)
    return float(numpy_evaluation(signals, sem).column(formula, t, 1)[0])


def weighted_robustness_signal(
    formula: Formula, signals: Mapping[str, ArrayLike], *, smoothing: float | None = None
) -> np.ndarray:
    """Weighted robustness at every sample where it is defined."""
    sem = Semantics(smoothing=smoothing, weighted=True)
    return np.asarray(numpy_evaluation(signals, sem).column(formula), dtype=float)
