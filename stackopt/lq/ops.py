r"""Shared pieces of the LQ numerics: information structures, costs, small stacked operations.

The constants and types every LQ module reads, the dense helpers of the
batched recursions (products and solves over leading batch axes, kept
elementwise so that an item never depends on its stack), the lifted
form of costs with linear and cross terms, and :func:`derived`, which keeps
what the closed forms derive from a game in the cache of the backend
instance that passes one.

Shapes. The recursions (:func:`~stackopt.lq.tpbvp.olse_sweep`,
:func:`~stackopt.lq.response.follower_riccati`,
:func:`~stackopt.lq.response.follower_feedforward`,
``follower_open_loop``,
:func:`~stackopt.lq.fse.fse_sweep`,
:func:`~stackopt.lq.fse.follower_feedback_sweep`,
:func:`~stackopt.lq.rollout.rollout`) take matrices with leading *batch* axes,
``(..., n, n)``, broadcast against each other, and return stacks with the time
axis first, ``(T, ..., ...)``; an empty batch shape is the single game. With
``time_varying=True`` the dynamics carry one more leading axis, the step: ``A``
of shape ``(T, ..., n, n)``. Every map is linear in the initial state, so
states are carried as matrices of columns (one per initial state or unit
input), and the FB gains do not depend on it at all. Each item of a stack is
computed by its own kernel calls (stacked matmul / solve, elementwise
operations), so an item's numbers never depend on what else shares its stack
(the Monte Carlo kernel's bit-reproducibility).


Linear and cross terms (:class:`~stackopt.QuadraticCost` with ``S, q, r,
q_terminal``).  In the lifted state :math:`\hat x = [x; 1]` such a cost is a
quadratic form, and the cross term goes away in :math:`v = u + G \hat x`
(:func:`lift_cost`); the OLSE is then the TPBVP above with
:math:`A_c = \mathrm{blkdiag}(\tilde A^L, \tilde A^F)` (:func:`~stackopt.lq.olse.affine_tpbvp`),
solved by the same sweep, and the follower's OL best response the same
Riccati recursion on the lifted data.  Feedback with the terms is the affine
FSE of :func:`stackopt.lq.affine.fse_affine` (:func:`~stackopt.lq.fse.fse`,
:func:`~stackopt.lq.fse.follower_feedback_affine`).  Costs without the terms never take these
paths.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, NamedTuple, Protocol, TypeVar

import numpy as np
from numpy.typing import NDArray

from ..cache import LRUCache
from ..games.lqgame import LQGame
from ..games.quadratic import QuadraticCost
from .algebra import lapack

FloatArray = NDArray[np.float64]

#: Products with a constant input matrix of at most this many nonzeros are
#: taken as sums over its nonzero entries when the other factor is a stack.
_SPARSE_TERMS = 16


OPEN_LOOP = "open_loop"
FEEDBACK = "feedback"
INFOS = (OPEN_LOOP, FEEDBACK)
OL_METHODS = ("recursion", "sparse", "batch")


class ConditioningWarning(UserWarning):
    """The O(T) recursion was ill-conditioned; a fallback was used."""


class Cost(Protocol):
    """What the recursions read of a cost: its (possibly stacked) matrices."""

    @property
    def Q(self) -> FloatArray: ...  # noqa: D102

    @property
    def R(self) -> FloatArray: ...  # noqa: D102

    @property
    def Q_terminal(self) -> FloatArray: ...  # noqa: D102


class Weights(NamedTuple):
    """A stack of quadratic costs: ``Q`` (..., n, n), ``R`` (..., m, m), ``Q_terminal``.

    :class:`~stackopt.games.quadratic.QuadraticCost` is the single (validated) cost; this
    is the stacked one the batched recursions also accept (not validated).
    """

    Q: FloatArray
    R: FloatArray
    Q_terminal: FloatArray


# --------------------------------------------------------------------------
# Stacked algebra
# --------------------------------------------------------------------------
# Products with a constant input matrix (B^L, B^F: a few nonzeros in the
# paper's games) are sums over its nonzero entries when the other factor is
# a stack: exact, elementwise per item, and much cheaper than a stacked
# matmul of thousands of rank-one items.  A single game takes np.matmul.

def mT(M: FloatArray) -> FloatArray:
    """The transpose of each matrix of a stack (the last two axes swapped)."""
    return np.swapaxes(M, -1, -2)


def mul(X: FloatArray, Y: FloatArray) -> FloatArray:
    """``X Y``: np.dot for two single matrices (the same BLAS call, half the overhead)."""
    if X.ndim == 2 and Y.ndim == 2:
        return np.asarray(np.dot(X, Y))
    return np.asarray(np.matmul(X, Y))


def at(M: FloatArray, t: int, time_varying: bool) -> FloatArray:
    """Step ``t`` of a per-step stack, or the time-invariant matrix itself."""
    return M[t] if time_varying else M


def _sparse_terms(B: FloatArray, X: FloatArray) -> bool:
    return bool(B.ndim == 2 and X.ndim > 2 and np.count_nonzero(B) <= _SPARSE_TERMS)


def tB(B: FloatArray, X: FloatArray) -> FloatArray:
    """``B^T X`` for an (n, m) B and X (..., n, k)."""
    if not _sparse_terms(B, X):
        return mul(mT(B), X)
    rows = []
    for c in range(B.shape[1]):
        acc = None
        for i in np.flatnonzero(B[:, c]):
            term = B[i, c] * X[..., i, :]
            acc = term if acc is None else acc + term
        rows.append(np.zeros(X.shape[:-2] + X.shape[-1:]) if acc is None else acc)
    return rows[0][..., None, :] if len(rows) == 1 else np.stack(rows, axis=-2)


def Xb(X: FloatArray, B: FloatArray) -> FloatArray:
    """``X B`` for X (..., p, n) and an (n, m) B."""
    if not _sparse_terms(B, X):
        return mul(X, B)
    return mT(tB(B, mT(X)))


def control_input(B: FloatArray, U: FloatArray) -> FloatArray:
    """``B U`` for an (n, m) B and U (..., m, k): only B's nonzero rows."""
    if not _sparse_terms(B, U):
        return mul(B, U)
    out = np.zeros(U.shape[:-2] + (B.shape[0], U.shape[-1]))
    for i in np.flatnonzero(np.any(B != 0, axis=1)):
        acc = None
        for c in np.flatnonzero(B[i]):
            term = B[i, c] * U[..., c, :]
            acc = term if acc is None else acc + term
        out[..., i, :] = acc
    return out


def mm(X: FloatArray, Y: FloatArray) -> FloatArray:
    """``X Y`` for X (..., p, m), Y (..., m, k); stacks with m <= 2 as m outer products."""
    if X.shape[-1] > 2 or (X.ndim <= 2 and Y.ndim <= 2):
        return mul(X, Y)
    acc = X[..., :, 0:1] * Y[..., 0:1, :]
    for c in range(1, X.shape[-1]):
        acc = acc + X[..., :, c:c + 1] * Y[..., c:c + 1, :]
    return acc


def mm_fold(X: FloatArray, Y: FloatArray) -> FloatArray:
    """``X Y`` where Y is shared along X's last batch axis: that axis folded into rows.

    One stacked product of (M p) x k items instead of M of p x k (Y (..., 1, k, l)).
    """
    if X.ndim < 4 or Y.ndim != X.ndim or Y.shape[-3] != 1 or X.shape[-3] == 1:
        return mul(X, Y)
    lead = np.broadcast_shapes(X.shape[:-3], Y.shape[:-3])
    Xs = np.broadcast_to(X, lead + X.shape[-3:])
    M, p, k = X.shape[-3:]
    out = np.matmul(np.reshape(Xs, lead + (M * p, k)), Y[..., 0, :, :])
    return out.reshape(lead + (M, p, Y.shape[-1]))


def solve_stack(M: FloatArray, Y: FloatArray, *, adjugate: bool = False) -> FloatArray:
    r"""``M^{-1} Y``: a division (1x1), the 3x3 adjugate (stacks, with ``adjugate``), else LU.

    The closed forms are elementwise (no per-item LAPACK call), which matters
    for thousands of tiny systems.  The 3x3 one is used only for the OLSE's
    Woodbury inner matrix, whose accuracy the TPBVP residual measures.  A
    single system goes to LAPACK ``gesv`` directly (numpy.linalg.solve's
    overhead is several times the work at these sizes).

    Raises
    ------
    numpy.linalg.LinAlgError
        If a single ``M`` is exactly singular.
    """
    k = M.shape[-1]
    if k == 1:
        return np.asarray(Y / M)
    if M.ndim > 2 and k == 3 and adjugate:
        m = [[M[..., i, j] for j in range(3)] for i in range(3)]
        adj = np.empty(M.shape)
        for i in range(3):
            for j in range(3):
                r0, r1 = [r for r in range(3) if r != j]
                c0, c1 = [c for c in range(3) if c != i]
                sign = 1.0 if (i + j) % 2 == 0 else -1.0
                adj[..., i, j] = sign * (m[r0][c0] * m[r1][c1] - m[r0][c1] * m[r1][c0])
        det = m[0][0] * adj[..., 0, 0] + m[0][1] * adj[..., 1, 0] + m[0][2] * adj[..., 2, 0]
        return np.asarray(np.matmul(adj, Y) / det[..., None, None])
    if M.ndim == 2 and Y.ndim == 2:
        _, _, x, info = lapack("gesv")(M, Y)
        if info > 0:
            raise np.linalg.LinAlgError("Singular matrix")
        return np.asarray(x)
    if M.ndim == 2:
        M = np.broadcast_to(M, Y.shape[:-2] + M.shape)
    return np.asarray(np.linalg.solve(M, Y))


class Steps:
    """A stack over time filled backwards step by step, allocated when first written.

    The batch shape is known only then, and may still grow once (the steps
    next to a terminal weight with fewer batch axes than the recursion makes
    of it); ``array(terminal)`` writes the terminal item, broadcast, at the end.
    """

    def __init__(self, count: int, history: bool = True) -> None:
        self.count = count
        self.history = history      # False: two alternating slots, step 0's kept
        self.data: FloatArray | None = None

    def _slot(self, t: int, shape: tuple[int, ...]) -> FloatArray:
        size = self.count if self.history else 2
        i = t if self.history else t % 2
        if self.data is None:
            self.data = np.empty((size,) + shape)
        elif shape != self.data.shape[1:]:  # the batch grew (first steps: terminal's)
            grown = np.empty((size,) + np.broadcast_shapes(shape, self.data.shape[1:]))
            if self.history:
                grown[t + 1:] = self.data[t + 1:]
            self.data = grown
        return self.data[i]

    def __setitem__(self, t: int, value: FloatArray) -> None:
        self._slot(t, value.shape)[...] = value

    def put_sym(self, t: int, S: FloatArray) -> FloatArray:
        r"""Write :math:`(S + S^\top) / 2` into step ``t`` directly; return that slot."""
        slot = self._slot(t, S.shape)
        np.add(S, mT(S), out=slot)
        np.multiply(slot, 0.5, out=slot)
        return slot

    def array(self, terminal: FloatArray | None = None, *,
              empty: tuple[int, ...] = (0,)) -> FloatArray:
        """The stack; ``terminal`` goes into the last slot (allocated from it if alone).

        Without history: step 0 only, shape (1, ...) (the terminal item if
        there was no other step).
        """
        if not self.history:
            if self.data is None or self.count == 1:
                return np.zeros(empty) if terminal is None else np.asarray(terminal)[None]
            return self.data[:1].copy()
        if self.data is None:
            if terminal is None:
                return np.zeros(empty)
            self.data = np.empty((self.count,) + terminal.shape)
        if terminal is not None:
            self.data[-1] = terminal
        return self.data


def stack_items(items: list[FloatArray]) -> FloatArray:
    """Stack along a new first axis, broadcasting the items (a terminal weight) first."""
    shape = np.broadcast_shapes(items[0].shape, items[-1].shape)
    return np.stack([a if a.shape == shape else np.broadcast_to(a, shape) for a in items])


def mv(M: FloatArray, v: FloatArray) -> FloatArray:
    """``M v`` for matrices (..., a, b) and vectors (..., b)."""
    if M.ndim == 2:
        return M @ v if v.ndim == 1 else v @ M.T
    return np.matmul(M, v[..., None])[..., 0]


def arrow(first: FloatArray, others: Sequence[FloatArray]) -> FloatArray:
    r"""The TPBVP's "arrow" block: ``first`` at (0, 0), ``others[j]`` at (0, j+1) and (j+1, 0).

    For stacks (..., n, n) broadcast together: the (k+1)n matrix
    :math:`[[U, L_1, \dots, L_k], [L_1, 0, \dots], \dots, [L_k, 0, \dots]]`
    (k = 1: :math:`[[U, L], [L, 0]]`).
    """
    shape = first.shape if all(M.shape == first.shape for M in others) else \
        np.broadcast_shapes(first.shape, *(M.shape for M in others))   # (its call costs 6 us)
    n, k = shape[-1], len(others)
    out = np.zeros(shape[:-2] + ((k + 1) * n, (k + 1) * n))
    out[..., :n, :n] = first
    for j, M in enumerate(others, start=1):
        out[..., :n, j * n:(j + 1) * n] = M
        out[..., j * n:(j + 1) * n, :n] = M
    return out


def block_diagonal(blocks: Sequence[FloatArray]) -> FloatArray:
    r""":math:`\mathrm{blkdiag}` of (possibly rectangular) blocks, stacks (..., r_i, c_i) too.

    (scipy.linalg.block_diag's array-API dispatch costs 60 us at these
    sizes, and it takes no stacks.)
    """
    lead = np.broadcast_shapes(*(M.shape[:-2] for M in blocks)) \
        if any(M.ndim > 2 for M in blocks) else ()
    out = np.zeros(lead + (sum(M.shape[-2] for M in blocks), sum(M.shape[-1] for M in blocks)))
    r = c = 0
    for M in blocks:
        out[..., r:r + M.shape[-2], c:c + M.shape[-1]] = M
        r, c = r + M.shape[-2], c + M.shape[-1]
    return out


def stacked_weights(cost: QuadraticCost, T: int) -> tuple[FloatArray, FloatArray]:
    r""":math:`\bar Q = \mathrm{blkdiag}(Q, ..., Q, Q_T)` and :math:`\bar R`."""
    import scipy.linalg

    Qbar = scipy.linalg.block_diag(*([cost.Q] * T + [cost.Q_terminal]))
    Rbar = scipy.linalg.block_diag(*([cost.R] * T))
    return Qbar, Rbar


def inv_R_Bt(cost: Cost, B: FloatArray) -> FloatArray:
    r""":math:`R^{-1} B^\top` (from the cost's cached inverse when it has one)."""
    inv = getattr(cost, "R_inverse", None)
    if inv is not None:
        return np.asarray(inv @ mT(B))
    return solve_stack(cost.R, mT(B))



# --------------------------------------------------------------------------
# Costs with linear and cross terms: the lifted, cross-term-free form
# --------------------------------------------------------------------------
# A cost x'Qx + u'Ru + 2x'Su + 2q'x + 2r'u is the paper's form in the lifted
# state x^ = [x; 1] (a constant coordinate, A^ = blkdiag(A, 1), inputs with a
# zero last row), once its cross term is removed by v = u + G x^,
# G = R^{-1} [S; r']':  x^'(Q^ - S^ R^{-1} S^')x^ + v'Rv.  The recursions then
# run unchanged on the lifted data; the offsets are the constant column.


class LiftedCost(NamedTuple):
    r"""A cost in the lifted state :math:`\hat x = [x; 1]` without cross terms (:func:`lift_cost`).

    Attributes
    ----------
    Q : ndarray, shape (n+1, n+1)
        :math:`\hat Q - \hat S R^{-1} \hat S^\top` with
        :math:`\hat Q = [[Q, q], [q^\top, 0]]`, :math:`\hat S = [S; r^\top]`.
    R : ndarray, shape (m, m)
    Q_terminal : ndarray, shape (n+1, n+1)
        :math:`[[Q_T, q_T], [q_T^\top, 0]]`.
    G : ndarray, shape (m, n+1)
        :math:`R^{-1} \hat S^\top`: the cost is :math:`\hat x^\top Q \hat x + v^\top R v`
        in :math:`v = u + G \hat x`, up to a constant.
    """

    Q: FloatArray
    R: FloatArray
    Q_terminal: FloatArray
    G: FloatArray


def lift_cost(cost: QuadraticCost) -> LiftedCost:
    r"""The lifted form of a cost with linear and cross terms (see :class:`LiftedCost`).

    Parameters
    ----------
    cost : QuadraticCost

    Returns
    -------
    LiftedCost
    """
    n = cost.Q.shape[0]
    Qh = np.zeros((n + 1, n + 1))
    Qh[:n, :n], Qh[:n, n], Qh[n, :n] = cost.Q, cost.q, cost.q
    QTh = np.zeros((n + 1, n + 1))
    QTh[:n, :n], QTh[:n, n], QTh[n, :n] = cost.Q_terminal, cost.q_terminal, cost.q_terminal
    Sh = np.vstack([cost.S, cost.r[None, :]])
    G = np.asarray(cost.R_inverse @ Sh.T)
    Qr = Qh - Sh @ G
    return LiftedCost(0.5 * (Qr + Qr.T), cost.R, QTh, G)


def lift_dynamics(A: FloatArray, *inputs: FloatArray) -> tuple[FloatArray, ...]:
    r""":math:`\hat A = \mathrm{blkdiag}(A, 1)` and the input matrices with a zero row appended.

    Leading (step) axes are kept: ``A`` may be (T, n, n) and the inputs (T, n, m).
    """
    n = A.shape[-1]
    Ah = np.zeros(A.shape[:-2] + (n + 1, n + 1))
    Ah[..., :n, :n] = A
    Ah[..., n, n] = 1.0
    return (Ah, *(np.concatenate([B, np.zeros(B.shape[:-2] + (1, B.shape[-1]))], axis=-2)
                  for B in inputs))


def is_affine(*costs: QuadraticCost) -> bool:
    """Whether any of the costs has linear or cross terms (the lifted code paths)."""
    return any(not c.is_plain for c in costs)


# --------------------------------------------------------------------------
# What the closed forms derive from a game, kept in a backend's cache
# --------------------------------------------------------------------------

_T = TypeVar("_T")


def derived(cache: LRUCache[Any] | None, game: LQGame, kind: str,
            costs: tuple[QuadraticCost, ...], make: Callable[[], _T]) -> tuple[_T, bool]:
    """``make()`` for ``game`` and its followers' ``costs``, kept in ``cache``; and if it was kept.

    The game and the costs are immutable, so the blocks and sweeps they
    determine are computed once per cache (a backend instance's, see
    :class:`~stackopt.backends.lq.LQBackend`); game and costs are keyed by
    identity and kept alive by the entry (their ids stay theirs).  Without a
    cache ``make()`` is computed afresh.
    """
    if cache is None:
        return make(), False
    entry, kept = cache.get_or_build((kind, id(game), *map(id, costs)),
                                     lambda: (game, costs, make()))
    return entry[2], kept
