"""The one walk over a formula tree, shared by every interpreter.

An interpreter is a (backend, semantics) pair: the backend (numpy or CasADi)
says how to compute on columns of values, the :class:`Semantics` says how
min/max are taken (exact, smooth with lambda, wSTL-weighted). Keeping one walk
guarantees that every interpreter aligns time the same way; they differ only in
their reductions.

Demand-driven evaluation: a node is asked for its robustness on the L samples
t0 .. t0+L-1 and asks its children for exactly the samples it needs, so
``G_[0,N] phi`` at t = 0 evaluates phi on N+1 samples once, and a CasADi graph
holds no unused time steps.

Negation is pushed to the predicates during the walk (the node is evaluated
with a polarity; De Morgan and the temporal dualities swap min and max). For the
exact semantics that changes nothing (max(-r) = -min(r)); for the smooth
semantics it makes every value a lower bound of the exact one, even below a
negation, because both smooth reductions under-approximate (section 3.4
soundness).
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from planning.stl import windows
from planning.stl.formula import (
    Always,
    And,
    Eventually,
    Formula,
    Implies,
    Matrix,
    Next,
    Not,
    Or,
    Predicate,
    Until,
)


@dataclass(frozen=True)
class Semantics:
    """How an interpreter takes min and max.

    Attributes:
        smoothing: None for exact min/max; lambda > 0 for the smooth
            approximations of section 3.4 (log-sum-exp min, softmax-weighted max).
        weighted: apply the wSTL weights of weighted nodes (sections 3.5/4.4);
            nodes without weights reduce as plain STL.
    """

    smoothing: float | None = None
    weighted: bool = False

    def __post_init__(self) -> None:
        if self.smoothing is not None and not self.smoothing > 0:
            raise ValueError(f"smoothing lambda must be positive, got {self.smoothing}")

    def conj(self, ops: Any, table: Matrix, weights: tuple[float, ...] | None) -> Matrix:
        """Row-wise (weighted) minimum of an (L, k) table."""
        if self.weighted and weights is not None:
            table = ops.weight_conj(table, _normalised(weights))
        return ops.row_min(table) if self.smoothing is None else ops.row_smin(table, self.smoothing)

    def disj(self, ops: Any, table: Matrix, weights: tuple[float, ...] | None) -> Matrix:
        """Row-wise (weighted) maximum of an (L, k) table."""
        if self.weighted and weights is not None:
            table = ops.weight_disj(table, _normalised(weights))
        return ops.row_max(table) if self.smoothing is None else ops.row_smax(table, self.smoothing)


    def window_conj(self, ops: Any, col: Matrix, width: int, length: int,
                    weights: tuple[float, ...] | None) -> Matrix:
        """(Weighted) minimum over the windows col[t : t+width], t = 0..length-1."""
        if (self.weighted and weights is not None) or not windows.prefer_blocks(width, length):
            return self.conj(ops, ops.windows(col, 0, width, length), weights)
        if self.smoothing is None:
            return windows.window_min(ops, col, width, length)
        return windows.window_smin(ops, col, width, length, self.smoothing)

    def window_disj(self, ops: Any, col: Matrix, width: int, length: int,
                    weights: tuple[float, ...] | None) -> Matrix:
        """(Weighted) maximum over the windows col[t : t+width], t = 0..length-1."""
        if (self.weighted and weights is not None) or not windows.prefer_blocks(width, length):
            return self.disj(ops, ops.windows(col, 0, width, length), weights)
        if self.smoothing is None:
            return windows.window_max(ops, col, width, length)
        return windows.window_smax(ops, col, width, length, self.smoothing)


EXACT = Semantics()


def _normalised(weights: Sequence[float]) -> list[float]:
    total = float(sum(weights))
    return [w / total for w in weights]


class _Rows(Mapping[str, Matrix]):
    """The signals restricted to rows [t0, t0 + L), sliced on access."""

    def __init__(self, signals: Mapping[str, Matrix], ops: Any, t0: int, length: int) -> None:
        self._signals, self._ops, self._t0, self._length = signals, ops, t0, length

    def __getitem__(self, key: str) -> Matrix:
        try:
            sig = self._signals[key]
        except KeyError:
            known = ", ".join(map(str, self._signals)) or "none"
            raise KeyError(f"predicate needs signal {key!r}; signals given: {known}") from None
        return self._ops.rows(sig, self._t0, self._length)

    def __iter__(self) -> Iterator[str]:
        return iter(self._signals)

    def __len__(self) -> int:
        return len(self._signals)


class Evaluation:
    """Robustness of formulas over one set of signals, with a shared cache.

    Args:
        signals: name -> (T, dim) matrix, all with the same number of rows T.
        ops: the backend (:class:`~planning.stl.ops.NumpyOps` or
            :class:`~planning.stl.casadi_backend.CasadiOps`).
        semantics: how min/max are taken.
    """

    def __init__(self, signals: Mapping[str, Matrix], ops: Any, semantics: Semantics = EXACT) -> None:
        if not signals:
            raise ValueError("no signals given")
        lengths = {name: int(sig.shape[0]) for name, sig in signals.items()}
        if len(set(lengths.values())) != 1:
            raise ValueError(f"signals must have the same number of samples, got {lengths}")
        self.signals = signals
        self.ops = ops
        self.semantics = semantics
        self.n_samples = next(iter(lengths.values()))
        self._cache: dict[tuple[int, int, int, bool], Matrix] = {}
        self._keep: list[Formula] = []  # keeps ids in the cache valid

    def column(self, formula: Formula, t0: int = 0, length: int | None = None) -> Matrix:
        """Robustness at samples t0 .. t0+length-1 (default: every defined sample)."""
        last = self.n_samples - 1 - formula.horizon
        if length is None:
            length = last - t0 + 1
        if t0 < 0 or length < 1 or t0 + length - 1 > last:
            raise ValueError(
                f"formula {formula.name or type(formula).__name__} looks {formula.horizon} steps ahead: "
                f"with {self.n_samples} samples it is defined for t in [0, {last}], "
                f"asked for [{t0}, {t0 + (length or 1) - 1}]"
            )
        self._keep.append(formula)
        return self._eval(formula, t0, length, False)

    def _eval(self, f: Formula, t0: int, n: int, neg: bool) -> Matrix:
        key = (id(f), t0, n, neg)
        hit = self._cache.get(key)
        if hit is None:
            hit = self._compute(f, t0, n, neg)
            self._cache[key] = hit
        return hit

    def _compute(self, f: Formula, t0: int, n: int, neg: bool) -> Matrix:
        ops, sem = self.ops, self.semantics
        # Under negation a conjunction becomes a disjunction of negations, etc.
        conj, disj = (sem.disj, sem.conj) if neg else (sem.conj, sem.disj)
        if isinstance(f, Predicate):
            rows = _Rows(self.signals, ops, t0, n)
            if neg:
                # A predicate function may know its own negation (one node less per sample).
                negated = getattr(f.fn, "negated", None)
                return negated()(rows, ops) if negated is not None else ops.neg(f.fn(rows, ops))
            return f.fn(rows, ops)
        if isinstance(f, Not):
            return self._eval(f.child, t0, n, not neg)
        if isinstance(f, And):
            return conj(ops, ops.table([self._eval(c, t0, n, neg) for c in f.args]), f.weights)
        if isinstance(f, Or):
            return disj(ops, ops.table([self._eval(c, t0, n, neg) for c in f.args]), f.weights)
        if isinstance(f, Implies):
            cols = [self._eval(f.lhs, t0, n, not neg), self._eval(f.rhs, t0, n, neg)]
            return disj(ops, ops.table(cols), None)
        if isinstance(f, Always | Eventually):
            iv = f.interval
            child = self._eval(f.child, t0 + iv.a, n + iv.width - 1, neg)
            if isinstance(f, Always) != neg:
                return sem.window_conj(ops, child, iv.width, n, f.time_weights)
            return sem.window_disj(ops, child, iv.width, n, f.time_weights)
        if isinstance(f, Next):
            return self._eval(f.child, t0 + f.steps, n, neg)
        if isinstance(f, Until):
            iv = f.interval
            lhs = self._eval(f.lhs, t0, n + iv.b, neg)
            rhs = self._eval(f.rhs, t0 + iv.a, n + iv.b - iv.a, neg)
            cols = []
            for s in range(iv.a, iv.b + 1):
                parts = [ops.shift(rhs, s - iv.a, n)] + [ops.shift(lhs, u, n) for u in range(s + 1)]
                cols.append(conj(ops, ops.table(parts), None))
            return disj(ops, ops.table(cols), f.time_weights)
        raise TypeError(f"unknown formula node {type(f).__name__}")
