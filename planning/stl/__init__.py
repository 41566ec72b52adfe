"""Signal temporal logic: one formula tree, several interpreters.

- :mod:`planning.stl.formula` -- the immutable tree (intervals in sampling steps).
- :mod:`planning.stl.predicates` -- boxes, distances, blade bands.
- :mod:`planning.stl.exact` -- exact robustness, numpy.
- :mod:`planning.stl.smooth` -- smooth robustness (lower bound of the exact).
- :mod:`planning.stl.weighted` -- wSTL weighted robustness.
- :mod:`planning.stl.casadi_backend` -- every semantics as CasADi expressions.
"""

from planning.stl.evaluator import EXACT, Evaluation, Semantics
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
    conjunction,
    disjunction,
)

__all__ = [
    "EXACT",
    "Always",
    "And",
    "Evaluation",
    "Eventually",
    "Formula",
    "Implies",
    "Interval",
    "Next",
    "Not",
    "Or",
    "Predicate",
    "Semantics",
    "Until",
    "conjunction",
    "disjunction",
]
