"""The STL / wSTL formula tree (paper sections 3.2 and 3.5).

Formulas are immutable frozen dataclasses; operators return new nodes and never
touch their operands. Every interpreter (exact, smooth, weighted; numpy or
CasADi) walks the same tree.

Time is discrete: **intervals are in sampling steps** (integers), so
``f.always(0, 20)`` on a 0.05 s grid means "for the next 1.0 s, both ends
included". Convert durations with :meth:`planning.scenario.Timing.steps`.

Signals are named matrices with one row per time sample (e.g. the vehicle
``"uav1"``'s ENU position, shape (T, 3)). A :class:`Predicate` holds a
backend-neutral function of those signals, so the same predicate is evaluated in
numpy over a whole time series and built as a CasADi expression.

Finite-trace semantics: the robustness at step t is defined when every sample
the formula looks at exists, i.e. for ``t + horizon <= T - 1``
(:attr:`Formula.horizon`). Interpreters refuse shorter signals instead of
padding them.

wSTL weights: :class:`And` / :class:`Or` may carry one positive weight per
child, :class:`Always` / :class:`Eventually` / :class:`Until` one positive
weight per step of their interval. Nodes without weights are plain STL nodes in
every interpreter (so an unweighted formula has the same weighted and ordinary
robustness).
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from functools import cached_property
from typing import Any, Protocol

# A "matrix" is a numpy array or a CasADi SX/MX/DM matrix, depending on the backend.
Matrix = Any


class PredicateFn(Protocol):
    """mu(signals) over a window of samples: one value per row [m or signal units].

    ``signals`` maps a signal name to its (L, dim) rows for the L requested
    samples; ``ops`` is the array backend (:class:`planning.stl.ops.NumpyOps` or
    :class:`planning.stl.casadi_backend.CasadiOps`). Returns a column of L values.
    A function may also offer ``negated()`` returning the function of -mu, which
    the interpreters use under a negation.
    """

    def __call__(self, signals: Mapping[str, Matrix], ops: Any) -> Matrix: ...


@dataclass(frozen=True)
class Interval:
    """A bounded time interval [a, b] in sampling steps, both ends included."""

    a: int
    b: int

    def __post_init__(self) -> None:
        if not (isinstance(self.a, int) and isinstance(self.b, int)):
            raise TypeError(f"interval bounds must be whole steps, got [{self.a!r}, {self.b!r}]")
        if not 0 <= self.a <= self.b:
            raise ValueError(f"interval [{self.a}, {self.b}] must satisfy 0 <= a <= b")

    @property
    def width(self) -> int:
        """Number of steps in the interval (b - a + 1)."""
        return self.b - self.a + 1


def _check_weights(weights: tuple[float, ...] | None, n: int, what: str) -> None:
    if weights is None:
        return
    if len(weights) != n:
        raise ValueError(f"{what}: expected {n} weights, got {len(weights)}")
    if not all(w > 0 for w in weights):
        raise ValueError(f"{what}: weights must be positive, got {weights}")


@dataclass(frozen=True)
class Formula:
    """Base of every node. ``name`` labels a requirement for reports."""

    name: str | None = field(default=None, kw_only=True)

    # --- composition (each returns a new node) ---------------------------
    def __and__(self, other: Formula) -> And:
        return And(_flat(self, And) + _flat(other, And))

    def __or__(self, other: Formula) -> Or:
        return Or(_flat(self, Or) + _flat(other, Or))

    def __invert__(self) -> Not:
        return Not(self)

    def implies(self, other: Formula) -> Implies:
        """self => other."""
        return Implies(self, other)

    def always(self, a: int, b: int, *, time_weights: Sequence[float] | None = None) -> Always:
        """G_[a,b] self (steps)."""
        return Always(self, Interval(a, b), _tuple(time_weights))

    def eventually(self, a: int, b: int, *, time_weights: Sequence[float] | None = None) -> Eventually:
        """F_[a,b] self (steps)."""
        return Eventually(self, Interval(a, b), _tuple(time_weights))

    def next(self, steps: int = 1) -> Next:
        """X self: self evaluated ``steps`` samples later."""
        return Next(self, steps)

    def until(self, other: Formula, a: int, b: int, *, time_weights: Sequence[float] | None = None) -> Until:
        """self U_[a,b] other (steps)."""
        return Until(self, other, Interval(a, b), _tuple(time_weights))

    def named(self, name: str) -> Formula:
        """The same node carrying ``name``."""
        return replace(self, name=name)

    # --- structure --------------------------------------------------------
    @property
    def children(self) -> tuple[Formula, ...]:
        """Direct sub-formulas."""
        return ()

    @property
    def horizon(self) -> int:
        """How many samples after t the robustness at t looks at [steps]."""
        raise NotImplementedError

    def walk(self) -> Iterator[Formula]:
        """This node and all sub-formulas, depth first (pre-order)."""
        yield self
        for c in self.children:
            yield from c.walk()

    def named_subformulas(self) -> dict[str, Formula]:
        """Every named sub-formula (including this one), by name."""
        out: dict[str, Formula] = {}
        for node in self.walk():
            if node.name is not None:
                if node.name in out and out[node.name] is not node:
                    raise ValueError(f"two different sub-formulas are named {node.name!r}")
                out[node.name] = node
        return out


def _tuple(x: Sequence[float] | None) -> tuple[float, ...] | None:
    return None if x is None else tuple(float(v) for v in x)


def _flat(f: Formula, kind: type) -> tuple[Formula, ...]:
    """Children to splice into a new n-ary node: only anonymous unweighted nodes of ``kind``."""
    if type(f) is kind and f.name is None and f.weights is None:  # type: ignore[attr-defined]
        return f.children
    return (f,)


@dataclass(frozen=True)
class Predicate(Formula):
    """mu(x(t)) >= 0, robustness mu(x(t)).

    Attributes:
        fn: backend-neutral mu (see :class:`PredicateFn`); a frozen dataclass
            instance gives structural equality and a readable repr.
        label: human-readable description (``"uav1.x >= 0.0"``).
    """

    fn: PredicateFn
    label: str = ""

    @cached_property
    def horizon(self) -> int:
        return 0


@dataclass(frozen=True)
class Not(Formula):
    """not child: rho = -rho(child)."""

    child: Formula

    @property
    def children(self) -> tuple[Formula, ...]:
        return (self.child,)

    @cached_property
    def horizon(self) -> int:
        return self.child.horizon


@dataclass(frozen=True)
class _NAry(Formula):
    """A conjunction or disjunction of one or more formulas; optional wSTL weight per child."""

    args: tuple[Formula, ...]
    weights: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        kind = type(self).__name__
        if not self.args:
            raise ValueError(f"{kind} needs at least one operand")
        _check_weights(self.weights, len(self.args), f"{kind} {self.name or ''}".strip())

    @property
    def children(self) -> tuple[Formula, ...]:
        return self.args

    @cached_property
    def horizon(self) -> int:
        return max(c.horizon for c in self.args)


@dataclass(frozen=True)
class And(_NAry):
    """Conjunction: min over the children."""


@dataclass(frozen=True)
class Or(_NAry):
    """Disjunction: max over the children."""


@dataclass(frozen=True)
class Implies(Formula):
    """lhs => rhs, i.e. (not lhs) or rhs."""

    lhs: Formula
    rhs: Formula

    @property
    def children(self) -> tuple[Formula, ...]:
        return (self.lhs, self.rhs)

    @cached_property
    def horizon(self) -> int:
        return max(self.lhs.horizon, self.rhs.horizon)


@dataclass(frozen=True)
class _Window(Formula):
    """A temporal operator over the window t + I; optional wSTL weight per step of I."""

    child: Formula
    interval: Interval
    time_weights: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        _check_weights(self.time_weights, self.interval.width, f"{type(self).__name__} time_weights")

    @property
    def children(self) -> tuple[Formula, ...]:
        return (self.child,)

    @cached_property
    def horizon(self) -> int:
        return self.interval.b + self.child.horizon


@dataclass(frozen=True)
class Always(_Window):
    """G_I child: min over t' in t + I."""


@dataclass(frozen=True)
class Eventually(_Window):
    """F_I child: max over t' in t + I."""


@dataclass(frozen=True)
class Next(Formula):
    """X child: the child's robustness ``steps`` samples later."""

    child: Formula
    steps: int = 1

    def __post_init__(self) -> None:
        if not (isinstance(self.steps, int) and self.steps >= 1):
            raise ValueError(f"Next needs a whole number of steps >= 1, got {self.steps!r}")

    @property
    def children(self) -> tuple[Formula, ...]:
        return (self.child,)

    @cached_property
    def horizon(self) -> int:
        return self.steps + self.child.horizon


@dataclass(frozen=True)
class Until(Formula):
    """lhs U_I rhs: max over t' in t+I of min(rhs(t'), min over t'' in [t, t'] of lhs(t'')).

    ``time_weights`` (one per step of I) weight the outer maximum.
    """

    lhs: Formula
    rhs: Formula
    interval: Interval
    time_weights: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        _check_weights(self.time_weights, self.interval.width, "Until time_weights")

    @property
    def children(self) -> tuple[Formula, ...]:
        return (self.lhs, self.rhs)

    @cached_property
    def horizon(self) -> int:
        return self.interval.b + max(self.lhs.horizon, self.rhs.horizon)


def conjunction(items: Sequence[Formula], weights: Sequence[float] | None = None, *, name: str | None = None) -> Formula:
    """And of ``items`` (the item itself when there is just one and no weight)."""
    if len(items) == 1 and weights is None:
        return items[0] if name is None else items[0].named(name)
    return And(tuple(items), _tuple(weights), name=name)


def disjunction(items: Sequence[Formula], weights: Sequence[float] | None = None, *, name: str | None = None) -> Formula:
    """Or of ``items`` (the item itself when there is just one and no weight)."""
    if len(items) == 1 and weights is None:
        return items[0] if name is None else items[0].named(name)
    return Or(tuple(items), _tuple(weights), name=name)
