"""Sliding-window reductions for G_[a,b] / F_[a,b] without a (length x width) table.

All four reductions are associative on a small state, so the window [t, t+w)
is combined from power-of-two blocks (a sparse table): level k holds the
reduction over [t, t + 2^k), built from two halves of level k-1, and a window
is the combination of the blocks of w's binary digits. That costs about
log2(w) column operations instead of w, both in numpy time and in the size of
a CasADi graph, and gives the same value as the direct reduction:

- exact min / max: ``fmin`` / ``fmax``;
- log-sum-exp min: smin(a, b) = min(a, b) - log1p(exp(-lam |a - b|)) / lam is
  exactly log-sum-exp over the union (log-sum-exp is associative);
- softmax-weighted max: state (A, B) with A = 1/lam log sum e^{lam r} and
  B = sum r e^{lam (r - A)} (= the soft max); two states combine with weights
  e^{lam (A_i - A)} <= 1.

Every exponent is <= 0, so nothing overflows.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

Col = Any


def _levels_needed(width: int) -> int:
    return width.bit_length() - 1


def prefer_blocks(width: int, length: int) -> bool:
    """Whether the block scheme is cheaper than a (length x width) table (rough operation count)."""
    k = _levels_needed(width)
    total = length + width - 1
    blocks = 2 * (k * total + bin(width).count("1") * length)
    return blocks < length * width


def _sparse_reduce(ops: Any, leaf: Any, combine: Callable[[Any, Any], Any], width: int, length: int) -> Any:
    """Generic block reduction of a state over windows [t, t+width), t = 0..length-1."""
    levels = [leaf]
    for k in range(1, _levels_needed(width) + 1):
        prev, half = levels[-1], 1 << (k - 1)
        n_k = length + width - (1 << k)  # entries of level k that can be used
        levels.append(combine(_slice(ops, prev, 0, n_k), _slice(ops, prev, half, n_k)))
    out = None
    offset = 0
    for k in range(len(levels) - 1, -1, -1):
        if width & (1 << k):
            block = _slice(ops, levels[k], offset, length)
            out = block if out is None else combine(out, block)
            offset += 1 << k
    return out


def _slice(ops: Any, state: Any, start: int, length: int) -> Any:
    if isinstance(state, tuple):
        return tuple(ops.shift(s, start, length) for s in state)
    return ops.shift(state, start, length)


def window_min(ops: Any, col: Col, width: int, length: int) -> Col:
    """min over col[t : t+width] for t = 0..length-1."""
    return _sparse_reduce(ops, col, ops.minimum, width, length)


def window_max(ops: Any, col: Col, width: int, length: int) -> Col:
    """max over col[t : t+width] for t = 0..length-1."""
    return _sparse_reduce(ops, col, ops.maximum, width, length)


def window_smin(ops: Any, col: Col, width: int, length: int, lam: float) -> Col:
    """Log-sum-exp min over each window (equal to the direct one)."""

    def combine(a: Col, b: Col) -> Col:
        return ops.minimum(a, b) - ops.log1p(ops.exp(-lam * ops.abs(a - b))) / lam

    return _sparse_reduce(ops, col, combine, width, length)


def window_smax(ops: Any, col: Col, width: int, length: int, lam: float) -> Col:
    """Softmax-weighted max over each window (equal to the direct one)."""

    def combine(a: tuple[Col, Col], b: tuple[Col, Col]) -> tuple[Col, Col]:
        (aa, ba), (ab, bb) = a, b
        gap = ops.abs(aa - ab)
        big = ops.maximum(aa, ab)
        lse = big + ops.log1p(ops.exp(-lam * gap)) / lam
        return lse, ba * ops.exp(lam * (aa - lse)) + bb * ops.exp(lam * (ab - lse))

    return _sparse_reduce(ops, (col, col), combine, width, length)[1]
