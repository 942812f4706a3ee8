r"""Forward-mode (tangent) arrays: a value and its derivatives along p directions.

A :class:`Tangent` holds a value :math:`v(\theta)` and :math:`\partial v / \partial
\theta_i` for the p seeded directions :math:`\theta_i`, on the leading axis of
``dot``.  Every operation carries the derivative by its exact rule (product
rule for products, :math:`d(M^{-1} b) = M^{-1}(db - dM\, M^{-1} b)` for a
solve), so a computation written once on tangents returns the values and the
exact directional derivatives together: no finite differences.  A missing
``dot`` (None) is a zero derivative, so constants cost nothing.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from ..exceptions import GameError

FloatArray = NDArray[np.float64]

#: The agreement a differentiator's re-solved point must have with the result it
#: differentiates (relative, per output), else no derivative is returned.
AGREEMENT = 1e-6


class Tangent:
    """A value ``val`` with its derivatives ``dot`` (shape ``(p,) + val.shape``, or None)."""

    __slots__ = ("val", "dot")

    def __init__(self, val: Any, dot: FloatArray | None = None) -> None:
        self.val = np.asarray(val, dtype=float)
        self.dot = dot

    @property
    def shape(self) -> tuple[int, ...]:
        """The value's shape."""
        return self.val.shape

    @property
    def T(self) -> Tangent:
        """The transpose of the last two axes."""
        return Tangent(np.swapaxes(self.val, -1, -2),
                       None if self.dot is None else np.swapaxes(self.dot, -1, -2))

    def __matmul__(self, other: Any) -> Tangent:
        b = lift(other)
        return Tangent(self.val @ b.val, _add(None if self.dot is None else self.dot @ b.val,
                                              None if b.dot is None else self.val @ b.dot))

    def __rmatmul__(self, other: Any) -> Tangent:
        return lift(other) @ self

    def __add__(self, other: Any) -> Tangent:
        b = lift(other)
        return Tangent(self.val + b.val, _add(_grow(self.dot, b.val), _grow(b.dot, self.val)))

    __radd__ = __add__

    def __neg__(self) -> Tangent:
        return Tangent(-self.val, None if self.dot is None else -self.dot)

    def __sub__(self, other: Any) -> Tangent:
        return self + (-lift(other))

    def __rsub__(self, other: Any) -> Tangent:
        return lift(other) - self

    def __mul__(self, other: Any) -> Tangent:
        b = lift(other)
        return Tangent(self.val * b.val, _add(None if self.dot is None else self.dot * b.val,
                                              None if b.dot is None else self.val * b.dot))

    __rmul__ = __mul__

    def __getitem__(self, index: Any) -> Tangent:
        index = index if isinstance(index, tuple) else (index,)
        return Tangent(self.val[index],
                       None if self.dot is None else self.dot[(slice(None),) + index])

    def reshape(self, *shape: int) -> Tangent:
        """The value reshaped (one axis may be -1), the derivatives alike."""
        val = self.val.reshape(shape)
        return Tangent(val, None if self.dot is None
                       else self.dot.reshape(self.dot.shape[:1] + val.shape))

    def moveaxis(self, source: int, destination: int) -> Tangent:
        """The value's axis ``source`` moved to ``destination`` (non-negative axes)."""
        return Tangent(np.moveaxis(self.val, source, destination),
                       None if self.dot is None else np.moveaxis(self.dot, source + 1,
                                                                 destination + 1))

    def sum(self) -> Tangent:
        """The sum of all entries (a scalar value)."""
        return Tangent(self.val.sum(), None if self.dot is None
                       else self.dot.reshape(self.dot.shape[0], -1).sum(axis=1))

    def sym(self) -> Tangent:
        r""":math:`(M + M^\top)/2` (a value matrix kept exactly symmetric)."""
        return 0.5 * (self + self.T)


def lift(value: Any) -> Tangent:
    """``value`` as a tangent (a constant, zero derivative, unless it is one already)."""
    return value if isinstance(value, Tangent) else Tangent(value)


def seeded(value: Any, first: int, p: int, symmetric: bool = False) -> Tangent:
    r"""``value`` as the parameter of directions ``first .. first + value.size - 1`` of p.

    Direction ``first + i`` moves entry i (C order) alone; a ``symmetric``
    matrix enters its computation as :math:`(M + M^\top)/2`, so an
    off-diagonal entry moves both of its places by half.
    """
    val = np.asarray(value, dtype=float)
    dot = np.zeros((p,) + val.shape)
    dot[first:first + val.size].reshape(val.size, val.size)[...] = np.eye(val.size)
    out = Tangent(val, dot)
    return out.sym() if symmetric else out


def solve(M: Tangent, b: Any) -> Tangent:
    r""":math:`X = M^{-1} b` and :math:`dX = M^{-1}(db - dM\, X)`, one LU factorization (2-D M)."""
    rhs = lift(b)
    lu = scipy.linalg.lu_factor(M.val)
    X = scipy.linalg.lu_solve(lu, rhs.val)
    dot = _add(rhs.dot, None if M.dot is None else -(M.dot @ X))
    if dot is None:
        return Tangent(X)
    # the p directions' right-hand sides side by side: one triangular pair of solves
    p, cols = dot.shape[0], dot[0].reshape(dot.shape[1], -1).shape[1]
    stacked = np.moveaxis(dot.reshape(p, dot.shape[1], cols), 0, 1).reshape(dot.shape[1], -1)
    out = scipy.linalg.lu_solve(lu, stacked).reshape(dot.shape[1], p, cols)
    return Tangent(X, np.moveaxis(out, 1, 0).reshape(dot.shape))


def concat(parts: Sequence[Any], axis: int) -> Tangent:
    """The parts joined along ``axis`` (a non-negative axis of the values)."""
    items = [lift(a) for a in parts]
    val = np.concatenate([a.val for a in items], axis=axis)
    if all(a.dot is None for a in items):
        return Tangent(val)
    p = next(a.dot.shape[0] for a in items if a.dot is not None)
    return Tangent(val, np.concatenate([np.zeros((p,) + a.shape) if a.dot is None else a.dot
                                        for a in items], axis=axis + 1))


def stack(parts: Sequence[Any]) -> Tangent:
    """The parts stacked on a new leading axis."""
    return concat([lift(a).reshape(1, *lift(a).shape) for a in parts], axis=0)


def _add(a: FloatArray | None, b: FloatArray | None) -> FloatArray | None:
    if a is None:
        return b
    return a if b is None else a + b


def _grow(dot: FloatArray | None, other: FloatArray) -> FloatArray | None:
    """``dot`` broadcast against the other operand's value (scalars, batch axes)."""
    if dot is None:
        return None
    shape = np.broadcast_shapes(dot.shape[1:], other.shape)
    return dot if dot.shape[1:] == shape else np.broadcast_to(dot, dot.shape[:1] + shape)


def check_agreement(result: Any, outputs: dict[str, Any], what: str, why: str) -> None:
    r"""Raise unless a differentiator's re-solved outputs are the result's, to :data:`AGREEMENT`.

    Per output, :math:`\max|v - r| \le` ``AGREEMENT`` :math:`\max(1, \max|r|)`,
    with the result's ``r`` read in the shape of ``v``.

    Parameters
    ----------
    result : Result or BilevelResult
    outputs : dict
        Output name -> its value (an array or a :class:`Tangent`), or a list of
        them (one per follower).
    what, why : str
        The re-solved point and the cause of a refusal, for the message.

    Raises
    ------
    GameError
        Naming the first output that differs, by how much.
    """
    for key, value in outputs.items():
        reported = getattr(result, key)
        mine = value if isinstance(value, list) else [value]
        theirs = reported if isinstance(reported, list) else [reported]
        for a, b in zip(mine, theirs):
            v = a.val if isinstance(a, Tangent) else np.asarray(a, dtype=float)
            r = np.asarray(b, dtype=float).reshape(v.shape)
            gap = float(np.max(np.abs(v - r), initial=0.0))
            size = max(1.0, float(np.max(np.abs(r), initial=0.0)))
            if not gap <= AGREEMENT * size:
                raise GameError(f"sensitivity: the {what} differs from the result in {key} by "
                                f"{gap:.2g} (relative {gap / size:.2g}): {why}")
