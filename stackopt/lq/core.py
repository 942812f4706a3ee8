r"""The LQ numerical core: OLSE and FSE recursions, follower best responses, rollouts.

Every LQ computation of stackopt (the ``lq`` backend, the shared play-and-check
pipeline, the Monte Carlo kernel, the belief search, the QP backend) calls
these functions; :mod:`stackopt.lq.reference` holds the one deliberately
independent second path (the sparse TPBVP solve, the follower's sparse KKT
solve, the FB equilibrium from forward rollouts).

Open loop (paper App. A/B and NOTES.md).  The follower's first-order
conditions are a costate recursion; the leader minimizes its cost subject to
the dynamics and that recursion.  Its optimality conditions form a two-point
boundary value problem (TPBVP) on the augmented state
:math:`z_t = [x_t; \mu_t]` and costates :math:`q_t = [\lambda_t; p_t]`:

.. math::

    z_{t+1} = A_c z_t - S_c q_{t+1}, \quad q_t = Q_c z_t + A_c^\top q_{t+1},
    \quad q_T = P_T z_T, \quad \mu_0 = 0,

with :math:`S_i = B^i (R^i)^{-1} B^{i\top}`, :math:`A_c = \mathrm{blkdiag}(A, A)`,
:math:`S_c = [[S_L, S_F], [S_F, 0]]`, :math:`Q_c = [[Q^L, Q^F], [Q^F, 0]]`,
:math:`P_T = [[Q^L_T, Q^F_T], [Q^F_T, 0]]`.  The sweep :math:`q_t = P_t z_t`,

.. math::

    P_t = Q_c + A_c^\top P_{t+1} (I + S_c P_{t+1})^{-1} A_c, \qquad
    z_{t+1} = (I + S_c P_{t+1})^{-1} A_c z_t,

solves it in :math:`O(T)`; :math:`u^L_t = -(R^L)^{-1} B^{L\top} \lambda_{t+1}`.
The same TPBVP is also solved as one sparse block system (the fallback), and
the paper's batch formula is kept as an independent cross-check.

Feedback (App. A/C).  The FSE backward recursion with the corrected leader
value recursion :math:`V^L_t = Q^L + P_t^\top V^L_{t+1} P_t + K^{L\top}_t R^L K^L_t`
(the paper prints :math:`K^F`; NOTES.md), and the follower's FB best
response to announced leader gains.

Linear and cross terms (:class:`~stackopt.QuadraticCost` with ``S, q, r,
q_terminal``).  In the lifted state :math:`\hat x = [x; 1]` such a cost is a
quadratic form, and the cross term goes away in :math:`v = u + G \hat x`
(:func:`lift_cost`); the OLSE is then the TPBVP above with
:math:`A_c = \mathrm{blkdiag}(\tilde A^L, \tilde A^F)` (:func:`affine_tpbvp`),
solved by the same sweep, and the follower's OL best response the same
Riccati recursion on the lifted data.  Feedback with the terms is the affine
FSE of :func:`stackopt.lq.affine.fse_affine` (:func:`fse`,
:func:`follower_feedback_affine`).  Costs without the terms never take these
paths.

Shapes.  The recursions (:func:`olse_sweep`, :func:`follower_riccati`,
:func:`follower_feedforward`, :func:`follower_open_loop`, :func:`fse_sweep`,
:func:`follower_feedback_sweep`, :func:`rollout`) take matrices with leading
*batch* axes, ``(..., n, n)``, broadcast against each other, and return
stacks with the time axis first, ``(T, ..., ...)``; an empty batch shape is
the single game.  With ``time_varying=True`` the dynamics carry one more
leading axis, the step: ``A`` of shape ``(T, ..., n, n)``.  Every map is
linear in the initial state, so states are carried as matrices of columns
(one per initial state or unit input), and the FB gains do not depend on it
at all.  Each item of a stack is computed by its own kernel calls (stacked
matmul / solve, elementwise operations), so an item's numbers never depend on
what else shares its stack (the Monte Carlo kernel's bit-reproducibility).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol

import numpy as np
import scipy.linalg
import scipy.linalg.lapack
import scipy.sparse
import scipy.sparse.linalg
from numpy.typing import ArrayLike, NDArray

from ..exceptions import GameError
from ..games.lqgame import LQGame, QuadraticCost

FloatArray = NDArray[np.float64]

OPEN_LOOP = "open_loop"
FEEDBACK = "feedback"
INFOS = (OPEN_LOOP, FEEDBACK)
OL_METHODS = ("recursion", "sparse", "batch")

#: Relative TPBVP residual above which the O(T) recursion is deemed
#: ill-conditioned and the sparse solve takes over (with a warning).
RECURSION_RTOL = 1e-9

#: Products with a constant input matrix of at most this many nonzeros are
#: taken as sums over its nonzero entries when the other factor is a stack.
_SPARSE_TERMS = 16

_gesv = scipy.linalg.lapack.get_lapack_funcs("gesv", dtype=np.float64)
_maximum = np.maximum.reduce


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

    :class:`~stackopt.games.lqgame.QuadraticCost` is the single (validated) cost; this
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

def _mT(M: FloatArray) -> FloatArray:
    return np.swapaxes(M, -1, -2)


def _mul(X: FloatArray, Y: FloatArray) -> FloatArray:
    """``X Y``: np.dot for two single matrices (the same BLAS call, half the overhead)."""
    if X.ndim == 2 and Y.ndim == 2:
        return np.asarray(np.dot(X, Y))
    return np.asarray(np.matmul(X, Y))


def _at(M: FloatArray, t: int, time_varying: bool) -> FloatArray:
    """Step ``t`` of a per-step stack, or the time-invariant matrix itself."""
    return M[t] if time_varying else M


def _sparse_terms(B: FloatArray, X: FloatArray) -> bool:
    return bool(B.ndim == 2 and X.ndim > 2 and np.count_nonzero(B) <= _SPARSE_TERMS)


def _tB(B: FloatArray, X: FloatArray) -> FloatArray:
    """``B^T X`` for an (n, m) B and X (..., n, k)."""
    if not _sparse_terms(B, X):
        return _mul(_mT(B), X)
    rows = []
    for c in range(B.shape[1]):
        acc = None
        for i in np.flatnonzero(B[:, c]):
            term = B[i, c] * X[..., i, :]
            acc = term if acc is None else acc + term
        rows.append(np.zeros(X.shape[:-2] + X.shape[-1:]) if acc is None else acc)
    return rows[0][..., None, :] if len(rows) == 1 else np.stack(rows, axis=-2)


def _Xb(X: FloatArray, B: FloatArray) -> FloatArray:
    """``X B`` for X (..., p, n) and an (n, m) B."""
    if not _sparse_terms(B, X):
        return _mul(X, B)
    return _mT(_tB(B, _mT(X)))


def control_input(B: FloatArray, U: FloatArray) -> FloatArray:
    """``B U`` for an (n, m) B and U (..., m, k): only B's nonzero rows."""
    if not _sparse_terms(B, U):
        return _mul(B, U)
    out = np.zeros(U.shape[:-2] + (B.shape[0], U.shape[-1]))
    for i in np.flatnonzero(np.any(B != 0, axis=1)):
        acc = None
        for c in np.flatnonzero(B[i]):
            term = B[i, c] * U[..., c, :]
            acc = term if acc is None else acc + term
        out[..., i, :] = acc
    return out


def _mm(X: FloatArray, Y: FloatArray) -> FloatArray:
    """``X Y`` for X (..., p, m), Y (..., m, k); stacks with m <= 2 as m outer products."""
    if X.shape[-1] > 2 or (X.ndim <= 2 and Y.ndim <= 2):
        return _mul(X, Y)
    acc = X[..., :, 0:1] * Y[..., 0:1, :]
    for c in range(1, X.shape[-1]):
        acc = acc + X[..., :, c:c + 1] * Y[..., c:c + 1, :]
    return acc


def _mm_fold(X: FloatArray, Y: FloatArray) -> FloatArray:
    """``X Y`` where Y is shared along X's last batch axis: that axis folded into rows.

    One stacked product of (M p) x k items instead of M of p x k (Y (..., 1, k, l)).
    """
    if X.ndim < 4 or Y.ndim != X.ndim or Y.shape[-3] != 1 or X.shape[-3] == 1:
        return _mul(X, Y)
    lead = np.broadcast_shapes(X.shape[:-3], Y.shape[:-3])
    Xs = np.broadcast_to(X, lead + X.shape[-3:])
    M, p, k = X.shape[-3:]
    out = np.matmul(np.reshape(Xs, lead + (M * p, k)), Y[..., 0, :, :])
    return out.reshape(lead + (M, p, Y.shape[-1]))


def _solve(M: FloatArray, Y: FloatArray, *, adjugate: bool = False) -> FloatArray:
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
        _, _, x, info = _gesv(M, Y)
        if info > 0:
            raise np.linalg.LinAlgError("Singular matrix")
        return np.asarray(x)
    if M.ndim == 2:
        M = np.broadcast_to(M, Y.shape[:-2] + M.shape)
    return np.asarray(np.linalg.solve(M, Y))


class _Steps:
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
        np.add(S, _mT(S), out=slot)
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


def _stack(items: list[FloatArray]) -> FloatArray:
    """Stack along a new first axis, broadcasting the items (a terminal weight) first."""
    shape = np.broadcast_shapes(items[0].shape, items[-1].shape)
    return np.stack([a if a.shape == shape else np.broadcast_to(a, shape) for a in items])


def _mv(M: FloatArray, v: FloatArray) -> FloatArray:
    """``M v`` for matrices (..., a, b) and vectors (..., b)."""
    if M.ndim == 2:
        return M @ v if v.ndim == 1 else v @ M.T
    return np.matmul(M, v[..., None])[..., 0]


def _coupled(upper: FloatArray, lower: FloatArray) -> FloatArray:
    """The TPBVP block :math:`[[U, L], [L, 0]]` for stacks U, L (..., n, n)."""
    shape = np.broadcast_shapes(upper.shape, lower.shape)
    n = shape[-1]
    out = np.zeros(shape[:-2] + (2 * n, 2 * n))
    out[..., :n, :n] = upper
    out[..., :n, n:] = lower
    out[..., n:, :n] = lower
    return out


def _blkdiag2(A: FloatArray) -> FloatArray:
    r""":math:`\mathrm{blkdiag}(A, A)` for a stack A (..., n, n)."""
    n = A.shape[-1]
    out = np.zeros(A.shape[:-2] + (2 * n, 2 * n))
    out[..., :n, :n] = A
    out[..., n:, n:] = A
    return out


# --------------------------------------------------------------------------
# Trajectories
# --------------------------------------------------------------------------

def rollout(A: FloatArray, B_leader: FloatArray, B_follower: FloatArray, x0: FloatArray,
            u_leader: FloatArray, u_follower: FloatArray, *,
            time_varying: bool = False) -> FloatArray:
    r"""States of :math:`x_{t+1} = A_t x_t + B^L_t u^L_t + B^F_t u^F_t`, shape (T+1, ..., n).

    Parameters
    ----------
    A : ndarray, shape (..., n, n), or (T, ..., n, n) with ``time_varying``
        State matrix.
    B_leader, B_follower : ndarray, shapes (..., n, m_L) and (..., n, m_F)
        Input matrices (per step with ``time_varying``).
    x0 : ndarray, shape (..., n)
        Initial state(s).
    u_leader, u_follower : ndarray, shapes (T, ..., m_L) and (T, ..., m_F)
        Open-loop controls; T is read from ``u_leader``.
    time_varying : bool
        Whether the matrices carry a leading step axis.

    Returns
    -------
    ndarray, shape (T+1, ..., n)
        The states :math:`x_0, \dots, x_T`; ``[t]`` is :math:`x_t`.
    """
    T = u_leader.shape[0]
    drive = _mv(B_leader, u_leader) + _mv(B_follower, u_follower)
    xs = [np.asarray(x0, dtype=float)]
    for t in range(T):
        xs.append(_mv(_at(A, t, time_varying), xs[t]) + drive[t])
    return _stack(xs)


def follower_gradient(A: FloatArray, B_follower: FloatArray, cost: Cost, x: FloatArray,
                      u_follower: FloatArray, *, time_varying: bool = False) -> FloatArray:
    r"""Gradient of :math:`J^F` in the follower's OL controls, by the adjoint.

    .. math::

        \partial J^F / \partial u^F_t = 2 (R^F u^F_t + B^{F\top}_t p_{t+1}),\quad
        p_t = Q^F x_t + A_t^\top p_{t+1},\ p_T = Q^F_T x_T.

    Parameters
    ----------
    A : ndarray, shape (n, n), or (T, n, n) with ``time_varying``
        State matrix.
    B_follower : ndarray, shape (n, m_F), or (T, n, m_F) with ``time_varying``
        Follower input matrix.
    cost : QuadraticCost
        The follower cost :math:`(Q^F, R^F, Q^F_T)` to differentiate.
    x : ndarray, shape (T+1, ..., n)
        The states produced by ``u_follower`` (and the leader's controls)
        under the dynamics; the gradient is that of :math:`J^F` along them.
    u_follower : ndarray, shape (T, ..., m_F)
        The follower's controls; T is read from it.
    time_varying : bool
        Whether the matrices carry a leading step axis.

    Returns
    -------
    ndarray, shape (T, ..., m_F)
        ``[t]`` is :math:`\partial J^F / \partial u^F_t`.
    """
    T = u_follower.shape[0]
    p = _mv(cost.Q_terminal, x[T])
    grad = np.empty(np.broadcast_shapes(u_follower.shape, (T,) + p.shape[:-1]
                                        + u_follower.shape[-1:]))
    if not getattr(cost, "is_plain", True):
        # The terms of a QuadraticCost: 2(R u + S'x + r + B'p), p_t = Qx + Su + q + A'p.
        assert isinstance(cost, QuadraticCost)
        p = p + cost.q_terminal
        for t in range(T - 1, -1, -1):
            grad[t] = 2.0 * (_mv(cost.R, u_follower[t]) + _mv(cost.S.T, x[t]) + cost.r
                             + _mv(_mT(_at(B_follower, t, time_varying)), p))
            p = (_mv(cost.Q, x[t]) + _mv(cost.S, u_follower[t]) + cost.q
                 + _mv(_mT(_at(A, t, time_varying)), p))
        return grad
    for t in range(T - 1, -1, -1):
        grad[t] = 2.0 * (_mv(cost.R, u_follower[t])
                         + _mv(_mT(_at(B_follower, t, time_varying)), p))
        p = _mv(cost.Q, x[t]) + _mv(_mT(_at(A, t, time_varying)), p)
    return grad


def dynamics_residual(game: LQGame, x: FloatArray, u_leader: FloatArray,
                      u_follower: FloatArray) -> float:
    r"""Relative residual of :math:`x_{t+1} = A x_t + B^L u^L_t + B^F u^F_t` along a play.

    .. math::

        \frac{\max_t |x_{t+1} - (A x_t + B^L u^L_t + B^F u^F_t)|_\infty}
             {\max(\max_t |x_t|_\infty, \max_t |A x_t + B^L u^L_t + B^F u^F_t|_\infty)}.

    Parameters
    ----------
    game : LQGame
        The game whose dynamics are checked.
    x : ndarray, shape (T+1, n)
        State trajectory.
    u_leader, u_follower : ndarray, shapes (T, m_L) and (T, m_F)
        The controls played.

    Returns
    -------
    float
        The relative residual; ~1e-15 means the play satisfies the dynamics exactly.
    """
    rhs = x[:-1] @ game.A.T + u_leader @ game.B_leader.T + u_follower @ game.B_follower.T
    return float(np.abs(x[1:] - rhs).max() / max(np.abs(x).max(), np.abs(rhs).max(), 1e-300))


def prediction_matrices(A: FloatArray, B: FloatArray, T: int, *,
                        time_varying: bool = False) -> tuple[FloatArray, FloatArray]:
    r"""The paper's :math:`H` (n(T+1) x n) and :math:`G` (n(T+1) x mT) of eq. (H_G_matrix).

    The stacked states :math:`\mathbf{x} = [x_0; \dots; x_T]` of
    :math:`x_{t+1} = A_t x_t + B_t u_t` are :math:`\mathbf{x} = H x_0 + G \mathbf{u}`
    with :math:`\mathbf{u} = [u_0; \dots; u_{T-1}]`; block row by block row,

    .. math::

        H_0 = I,\ H_{t+1} = A_t H_t, \qquad G_0 = 0,\
        G_{t+1} = A_t G_t + B_t E_t,

    with :math:`E_t` the selector of :math:`u_t`: for constant matrices
    :math:`H_i = A^i` and :math:`G_{ij} = A^{i-1-j} B` (:math:`j < i`, else 0).

    Parameters
    ----------
    A : ndarray, shape (n, n), or (T, n, n) with ``time_varying``
        State matrix.
    B : ndarray, shape (n, m), or (T, n, m) with ``time_varying``
        One player's input matrix.
    T : int
        Horizon.
    time_varying : bool
        Whether the matrices carry a leading step axis.

    Returns
    -------
    H : ndarray, shape (n(T+1), n)
    G : ndarray, shape (n(T+1), mT)
    """
    n, m = B.shape[-2:]
    H = np.empty((T + 1, n, n))
    G = np.zeros((T + 1, n, m * T))
    H[0] = np.eye(n)
    for t in range(T):
        A_t = _at(A, t, time_varying)
        H[t + 1] = A_t @ H[t]
        G[t + 1, :, :t * m] = A_t @ G[t, :, :t * m]
        G[t + 1, :, t * m:(t + 1) * m] = _at(B, t, time_varying)
    return H.reshape(n * (T + 1), n), G.reshape(n * (T + 1), m * T)


# --------------------------------------------------------------------------
# Open loop: the follower's best response
# --------------------------------------------------------------------------

@dataclass
class FollowerPlay:
    r"""The follower's OL best response to a plan, in closed-loop form.

    Attributes
    ----------
    u : ndarray, shape (T, m_F)
        :math:`u^F_t = -K_t x_t - k_t`.
    x : ndarray, shape (T+1, n)
        States propagated under that law (numerically stable where the plan
        alone, re-rolled open loop, would amplify rounding by :math:`|A|^T`).
    p : ndarray, shape (T+1, n)
        Costates :math:`p_t = P_t x_t + s_t` (half the value gradient).
    """

    u: FloatArray
    x: FloatArray
    p: FloatArray

    def kkt_residuals(self, A: FloatArray, B_follower: FloatArray,
                      cost: QuadraticCost) -> dict[str, float]:
        r"""Local (per-stage) KKT residuals of the follower's problem, relative.

        .. math::

            r^u_t = R u_t + B^\top p_{t+1}, \quad
            r^p_t = p_t - Q x_t - A^\top p_{t+1}, \quad r^p_T = p_T - Q_T x_T,

        each divided by the size of its terms, so that ~1e-15 means exact.

        Parameters
        ----------
        A : ndarray, shape (n, n)
            State matrix.
        B_follower : ndarray, shape (n, m_F)
            Follower input matrix :math:`B`.
        cost : QuadraticCost
            The follower cost :math:`(Q, R, Q_T)` the conditions are checked
            against (normally the TRUE one).

        Returns
        -------
        dict of str to float
            ``"follower_stationarity"``: :math:`\max |r^u|` over
            :math:`\max(|R u|, |B^\top p|)`; ``"follower_costate"``:
            :math:`\max(|r^p|)` over :math:`\max(|p|, |Q x|, |A^\top p|)`.
        """
        Ru, Bp = self.u @ cost.R.T, self.p[1:] @ B_follower
        Qx, Ap = self.x[:-1] @ cost.Q.T, self.p[1:] @ A
        stat = np.abs(Ru + Bp).max() / max(np.abs(Ru).max(), np.abs(Bp).max(), 1e-300)
        terminal = self.p[-1] - cost.Q_terminal @ self.x[-1]
        costate = max(np.abs(self.p[:-1] - Qx - Ap).max(), np.abs(terminal).max()) / max(
            np.abs(self.p).max(), np.abs(Qx).max(), np.abs(Ap).max(), 1e-300)
        return {"follower_stationarity": float(stat), "follower_costate": float(costate)}


class FollowerRiccati(NamedTuple):
    r"""The plan-independent part of the follower's OL best response (:func:`follower_riccati`).

    Attributes
    ----------
    P : ndarray, shape (T+1, ..., n, n)
        :math:`P_t` (``P[T]`` the terminal weight).
    K : ndarray, shape (T, ..., m_F, n)
        Feedback gains :math:`K_t = M_t^{-1} B^\top_t P_{t+1} A_t`.
    M : ndarray, shape (T, ..., m_F, m_F)
        :math:`M_t = R + B_t^\top P_{t+1} B_t`.
    A_cl : ndarray, shape (T, ..., n, n)
        :math:`A_t - B_t K_t`.
    """

    P: FloatArray
    K: FloatArray
    M: FloatArray
    A_cl: FloatArray


def follower_riccati(A: FloatArray, B_follower: FloatArray, cost: Cost, T: int, *,
                     time_varying: bool = False) -> FollowerRiccati:
    r"""The follower's OL Riccati recursion (the feedback part of its best response).

    .. math::

        M_t = R + B_t^\top P_{t+1} B_t, \quad K_t = M_t^{-1} B_t^\top P_{t+1} A_t, \quad
        P_t = Q + A_t^\top P_{t+1} (A_t - B_t K_t), \quad P_T = Q_T,

    :math:`P_t` re-symmetrized at every step.

    Parameters
    ----------
    A : ndarray, shape (..., n, n), or (T, ..., n, n) with ``time_varying``
        State matrix.
    B_follower : ndarray, shape (..., n, m_F), or per step
        Follower input matrix :math:`B`.
    cost : QuadraticCost or Weights
        The responding follower cost, possibly stacked (..., n, n).
    T : int
        Horizon.
    time_varying : bool
        Whether ``A`` and ``B_follower`` carry a leading step axis.

    Returns
    -------
    FollowerRiccati
        :math:`P, K, M, A - B K` as stacks over time (batch axes broadcast).
    """
    P_T = np.asarray(cost.Q_terminal, dtype=float)
    P, K, M, Acl = _Steps(T + 1), _Steps(T), _Steps(T), _Steps(T)
    P_next = P_T
    for t in range(T - 1, -1, -1):
        A_t, B_t = _at(A, t, time_varying), _at(B_follower, t, time_varying)
        BtP = _tB(B_t, P_next)
        M_t = cost.R + _Xb(BtP, B_t)
        K_t = _solve(M_t, _mul(BtP, A_t))
        Acl_t = A_t - control_input(B_t, K_t)
        P_next = P.put_sym(t, cost.Q + _mul(_mul(_mT(A_t), P_next), Acl_t))
        K[t], M[t], Acl[t] = K_t, M_t, Acl_t
    m, n = B_follower.shape[-1], P_T.shape[-1]
    return FollowerRiccati(P.array(P_T), K.array(empty=(0, m, n)), M.array(empty=(0, m, m)),
                           Acl.array(empty=(0, n, n)))


def follower_feedforward(riccati: FollowerRiccati, B_leader: FloatArray,
                         B_follower: FloatArray, U: FloatArray, *,
                         generator: FloatArray | None = None, time_varying: bool = False,
                         costates: bool = False) -> tuple[FloatArray, FloatArray | None]:
    r"""The affine part of the follower's OL best response to a plan linear in :math:`y`.

    The leader's plan is :math:`u^L_t = U_t y_t` with :math:`y_{t+1} = \Phi_t y_t`
    (``generator``; :math:`\Phi_t = I` if None: one plan per column of ``U``).
    With the drive :math:`d_t = B^L_t u^L_t`, the response
    :math:`u^F_t = -K_t x_t - \kappa_t y_t` and :math:`s_t = N_t y_t` follow from

    .. math::

        \Omega_t = P_{t+1} B^L_t U_t + N_{t+1} \Phi_t, \quad
        \kappa_t = M_t^{-1} B_t^\top \Omega_t, \quad
        N_t = (A_t - B_t K_t)^\top \Omega_t, \quad N_T = 0

    (:math:`s_t = (A_t - B_t K_t)^\top (P_{t+1} d_t + s_{t+1})`, the costate
    :math:`p_t = P_t x_t + s_t`).

    Parameters
    ----------
    riccati : FollowerRiccati
        The follower's recursion (:func:`follower_riccati`); its batch axes
        broadcast against the plan's.
    B_leader, B_follower : ndarray, shapes (..., n, m_L), (..., n, m_F), or per step
        Input matrices.
    U : ndarray, shape (T, ..., m_L, k)
        The plan's maps :math:`U_t`.
    generator : ndarray, shape (T, ..., k, k), optional
        :math:`\Phi_t`; a stack whose next-to-last batch axis is 1 is shared by
        every item along that axis of the recursion (e.g. every follower
        model responding to one plan).
    time_varying : bool
        Whether the input matrices carry a leading step axis.
    costates : bool
        Whether to keep the stack of :math:`N_t` (else None is returned for it).

    Returns
    -------
    kappa : ndarray, shape (T, ..., m_F, k)
    N : ndarray, shape (T+1, ..., n, k), or None
        ``N[T]`` is zero.
    """
    T = U.shape[0]
    kappa, N = _Steps(T), _Steps(T + 1)
    N_next: FloatArray | None = None
    for t in range(T - 1, -1, -1):
        Om = _mm(_Xb(riccati.P[t + 1], _at(B_leader, t, time_varying)), U[t])
        if N_next is not None:
            Om = Om + (N_next if generator is None else _mm_fold(N_next, generator[t]))
        kappa[t] = _solve(riccati.M[t], _tB(_at(B_follower, t, time_varying), Om))
        N_next = _mul(_mT(riccati.A_cl[t]), Om)
        if costates:
            N[t] = N_next
    n, m, k = riccati.P.shape[-1], B_follower.shape[-1], U.shape[-1]
    stack = N.array(np.zeros(N_next.shape if N_next is not None else (n, k))) if costates \
        else None
    return kappa.array(empty=(0, m, k)), stack


def follower_open_loop(A: FloatArray, B_leader: FloatArray, B_follower: FloatArray,
                       cost: Cost, U: FloatArray, X0: FloatArray, *,
                       time_varying: bool = False) -> tuple[FloatArray, FloatArray, FloatArray]:
    r"""The follower's OL best response to plans :math:`u^L_t = U_t` (one per column).

    :func:`follower_riccati` and :func:`follower_feedforward` (:math:`\Phi = I`),
    then the states under the closed-loop law

    .. math::

        u^F_t = -K_t x_t - \kappa_t, \quad x_{t+1} = A_t x_t + B^L_t U_t + B^F_t u^F_t,
        \quad p_t = P_t x_t + N_t.

    Everything is linear in (plan, initial state): unit columns give the
    response as a matrix (:func:`follower_response_map`'s columns, qp's
    ``response_map``).

    Parameters
    ----------
    A, B_leader, B_follower : ndarray
        Dynamics, shapes (..., n, n), (..., n, m_L), (..., n, m_F), or per step.
    cost : QuadraticCost or Weights
        The responding follower cost.
    U : ndarray, shape (T, ..., m_L, k)
        Leader plans, column j the plan of column j.
    X0 : ndarray, shape (..., n, k)
        Initial states, one per column.
    time_varying : bool
        Whether the dynamics carry a leading step axis.

    Returns
    -------
    u : ndarray, shape (T, ..., m_F, k)
        The follower's controls.
    x : ndarray, shape (T+1, ..., n, k)
        States under the closed-loop law (stable where re-rolling the plans
        through :math:`A` would amplify rounding by :math:`|A|^T`).
    p : ndarray, shape (T+1, ..., n, k)
        Costates (half the value gradient).
    """
    T = U.shape[0]
    ric = follower_riccati(A, B_follower, cost, T, time_varying=time_varying)
    kappa, N = follower_feedforward(ric, B_leader, B_follower, U, time_varying=time_varying,
                                    costates=True)
    assert N is not None
    xs = [np.asarray(X0, dtype=float)]
    us: list[FloatArray] = []
    for t in range(T):
        us.append(-_mul(ric.K[t], xs[t]) - kappa[t])
        xs.append(_mul(_at(A, t, time_varying), xs[t])
                  + control_input(_at(B_leader, t, time_varying), U[t])
                  + control_input(_at(B_follower, t, time_varying), us[t]))
    x = _stack(xs)
    u = _stack(us) if us else np.zeros((0,) + kappa.shape[1:])
    return u, x, np.matmul(ric.P, x) + N


def follower_play_open_loop(A: FloatArray, B_leader: FloatArray, B_follower: FloatArray,
                            cost: QuadraticCost, u_leader: FloatArray,
                            x0: FloatArray, *, time_varying: bool = False) -> FollowerPlay:
    r"""The follower's OL best response to a whole announced leader plan.

    Riccati recursion with the known drive :math:`d_t = B^L u^L_t`
    (:func:`follower_open_loop` with one column):

    .. math::

        K_t = M_t^{-1} B^\top P_{t+1} A,\ k_t = M_t^{-1} B^\top (P_{t+1} d_t + s_{t+1}),
        \ M_t = R + B^\top P_{t+1} B, \\
        P_t = Q + A^\top P_{t+1} (A - B K_t),\
        s_t = (A - B K_t)^\top (P_{t+1} d_t + s_{t+1}),

    with :math:`P_T = Q_T`, :math:`s_T = 0` and :math:`u^F_t = -K_t x_t - k_t`.

    Parameters
    ----------
    A, B_leader, B_follower : ndarray
        Dynamics, shapes (n, n), (n, m_L) and (n, m_F) (per step, (T, ...),
        with ``time_varying``).
    cost : QuadraticCost
        The follower cost that responds (the TRUE one, or a belief).
    u_leader : ndarray, shape (T, m_L)
        The announced leader plan; T is read from it.
    x0 : ndarray, shape (n,)
        Initial state.
    time_varying : bool
        Whether the dynamics carry a leading step axis.

    Returns
    -------
    FollowerPlay
        Controls, states and costates; the unique minimizer of :math:`J^F`
        (strictly convex: :math:`R^F \succ 0`).

    Notes
    -----
    A cost with linear or cross terms responds in the lifted state
    :math:`\hat x = [x; 1]` (:func:`lift_cost`): the same recursion with
    :math:`\hat A - \hat B^F G` and the lifted weights gives
    :math:`v = u^F + G \hat x`; its costates are the follower's own (the
    first n coordinates).
    """
    if not cost.is_plain:
        n = A.shape[-1]
        Ah, BLh, BFh = lift_dynamics(A, B_leader, B_follower)
        lifted = lift_cost(cost)
        v, xh, ph = follower_open_loop(Ah - BFh @ lifted.G, BLh, BFh, lifted,
                                       np.asarray(u_leader, dtype=float)[..., None],
                                       np.append(np.asarray(x0, dtype=float), 1.0)[:, None],
                                       time_varying=time_varying)
        xh, ph = xh[..., 0], ph[..., 0]
        return FollowerPlay(v[..., 0] - xh[:-1] @ lifted.G.T, xh[:, :n], ph[:, :n])
    u, x, p = follower_open_loop(A, B_leader, B_follower, cost,
                                 np.asarray(u_leader, dtype=float)[..., None],
                                 np.asarray(x0, dtype=float)[:, None],
                                 time_varying=time_varying)
    return FollowerPlay(u[..., 0], x[..., 0], p[..., 0])


def follower_response_open_loop(A: FloatArray, B_leader: FloatArray, B_follower: FloatArray,
                                cost: QuadraticCost, u_leader: FloatArray,
                                x0: FloatArray) -> FloatArray:
    """The follower's OL best-response controls.

    Parameters
    ----------
    A, B_leader, B_follower, cost, u_leader, x0
        As in :func:`follower_play_open_loop`.

    Returns
    -------
    ndarray, shape (T, m_F)
        The unique minimizer :math:`u^F` of :math:`J^F` given ``u_leader``
        (``follower_play_open_loop(...).u``).
    """
    return follower_play_open_loop(A, B_leader, B_follower, cost, u_leader, x0).u


def follower_response_map(A: FloatArray, B_leader: FloatArray, B_follower: FloatArray,
                          cost: QuadraticCost, T: int) -> tuple[FloatArray, FloatArray]:
    r"""The affine BR map :math:`b(u^L) = \hat G u^L + \hat H x_0` (paper eq. br_ol_lq).

    .. math::

        \hat G = -(G^{F\top} \bar Q^F G^F + \bar R^F)^{-1} G^{F\top} \bar Q^F G^L,\quad
        \hat H = -(G^{F\top} \bar Q^F G^F + \bar R^F)^{-1} G^{F\top} \bar Q^F H,

    with :math:`H, G^L, G^F` of :func:`prediction_matrices`,
    :math:`\bar Q^F = \mathrm{blkdiag}(Q^F, \dots, Q^F, Q^F_T)` (T+1 blocks) and
    :math:`\bar R^F = \mathrm{blkdiag}(R^F, \dots, R^F)` (T blocks); the controls
    are stacked in time, :math:`u = [u_0; \dots; u_{T-1}]`.  This is the paper's
    dense formula (the batch cross-check's building block); the same map by
    the :math:`O(T)` recursion is :func:`follower_open_loop` on unit columns.

    Parameters
    ----------
    A, B_leader, B_follower : ndarray
        Dynamics, shapes (n, n), (n, m_L) and (n, m_F).
    cost : QuadraticCost
        The follower cost that responds (the TRUE one, or a belief).
    T : int
        Horizon.

    Returns
    -------
    G_hat : ndarray, shape (m_F T, m_L T)
    H_hat : ndarray, shape (m_F T, n)
    """
    H, GL = prediction_matrices(A, B_leader, T)
    _, GF = prediction_matrices(A, B_follower, T)
    Qbar, Rbar = _stacked_weights(cost, T)
    lhs = GF.T @ Qbar @ GF + Rbar
    sol = -np.linalg.solve(lhs, GF.T @ Qbar @ np.hstack([GL, H]))
    return sol[:, :GL.shape[1]], sol[:, GL.shape[1]:]


def _stacked_weights(cost: QuadraticCost, T: int) -> tuple[FloatArray, FloatArray]:
    r""":math:`\bar Q = \mathrm{blkdiag}(Q, ..., Q, Q_T)` and :math:`\bar R`."""
    Qbar = scipy.linalg.block_diag(*([cost.Q] * T + [cost.Q_terminal]))
    Rbar = scipy.linalg.block_diag(*([cost.R] * T))
    return Qbar, Rbar


# --------------------------------------------------------------------------
# Open loop: the leader's OLSE under a belief
# --------------------------------------------------------------------------

@dataclass
class OLSEMaps:
    r"""OLSE controls as linear maps of the initial state.

    ``u_leader[t] = L[t] @ x0`` and the belief-follower's equilibrium response
    ``u_follower[t] = F[t] @ x0``.

    Attributes
    ----------
    L : ndarray, shape (T, m_L, n)
    F : ndarray, shape (T, m_F, n)
    method : str
        ``"recursion"``, ``"sparse"`` or ``"batch"``.
    residual : float
        Relative TPBVP residual of the solution (NaN for ``"batch"``).
    z, q : ndarray or None, shape (T+1, 2n, k)
        The TPBVP solution: augmented states :math:`z_t = [x_t; \mu_t]` and
        costates :math:`q_t = [\lambda_t; p_t]` (``q[0]`` unused), one column
        per initial state; None for ``"batch"``.
    L_offset, F_offset : ndarray or None, shapes (T, m_L) and (T, m_F)
        Costs with linear or cross terms (:func:`affine_tpbvp`): the plans are
        affine in :math:`x_0`, ``u_leader[t] = L[t] @ x0 + L_offset[t]``;
        None for the paper's costs.
    z_offset, q_offset : ndarray or None, shape (T+1, 2n)
        The same offsets of the TPBVP solution.
    """

    L: FloatArray
    F: FloatArray
    method: str
    residual: float
    z: FloatArray | None = None
    q: FloatArray | None = None
    L_offset: FloatArray | None = None
    F_offset: FloatArray | None = None
    z_offset: FloatArray | None = None
    q_offset: FloatArray | None = None


def _inv_R_Bt(cost: Cost, B: FloatArray) -> FloatArray:
    r""":math:`R^{-1} B^\top` (from the cost's cached inverse when it has one)."""
    inv = getattr(cost, "R_inverse", None)
    if inv is not None:
        return np.asarray(inv @ _mT(B))
    return _solve(cost.R, _mT(B))


def _tpbvp_blocks(game: LQGame, belief: QuadraticCost) -> tuple[FloatArray, ...]:
    """The TPBVP blocks (A_c, S_c, Q_c, P_T) of the module docstring."""
    SL = game.B_leader @ _inv_R_Bt(game.leader, game.B_leader)
    SF = game.B_follower @ _inv_R_Bt(belief, game.B_follower)
    return (_blkdiag2(game.A), _coupled(SL, SF), _coupled(game.leader.Q, belief.Q),
            _coupled(game.leader.Q_terminal, belief.Q_terminal))


def _controls_from_costates(game: LQGame, belief: QuadraticCost,
                            q_next: FloatArray) -> tuple[FloatArray, FloatArray]:
    """u^L_t, u^F_t from q_{t+1} = [lambda; p], for a stack (T, 2n, k)."""
    n = game.n
    KL = _inv_R_Bt(game.leader, game.B_leader)
    KF = _inv_R_Bt(belief, game.B_follower)
    return -(KL @ q_next[:, :n]), -(KF @ q_next[:, n:])


def tpbvp_residual(blocks: tuple[FloatArray, ...], z: FloatArray, q: FloatArray) -> float:
    """Relative residual of the TPBVP at stacks z, q of shape (T+1, 2n, k) (q[0] unused).

    This is the recursion's conditioning check: a backward-stable solve of a
    well-conditioned system leaves a residual near machine precision.
    """
    Ac, Sc, Qc, PT = blocks
    r1 = z[1:] - Ac @ z[:-1] + Sc @ q[1:]
    r2 = q[1:-1] - Qc @ z[1:-1] - Ac.T @ q[2:]
    r3 = q[-1] - PT @ z[-1]

    def peak(a: FloatArray) -> np.float64:
        # the reduction itself: ndarray.max's Python wrapper costs more than these maxima
        return _maximum(np.abs(a), axis=None)

    worst = max(peak(r1), peak(r2) if r2.size else 0.0, peak(r3))
    scale = max(peak(z), peak(q[1:]), 1e-300)
    mat_scale = max(1.0, peak(Ac), peak(Sc), peak(Qc), peak(PT))
    return float(worst / (scale * mat_scale))


class OLSESweep(NamedTuple):
    r"""The OLSE sweep of :func:`olse_sweep`: :math:`q_t = P_t z_t`, :math:`z_{t+1} = F_t z_t`.

    Attributes
    ----------
    P : ndarray, shape (T+1, ..., 2n, 2n)
        :math:`P_t` (``P[T]`` is :math:`P_T`).
    F : ndarray, shape (T, ..., 2n, 2n)
        :math:`F_t = (I + S_c P_{t+1})^{-1} A_c`.
    ell : ndarray, shape (T, ..., m_L, 2n), or None
        The plan generator :math:`\ell_t = -(R^L)^{-1} B^{L\top} [P_{t+1} F_t]_{\lambda}`
        (the :math:`\lambda` rows, the first n), when asked for: a plan
        announced at :math:`s` from :math:`z_s = [x_s; 0]` is
        :math:`u^L_t = \ell_t z_t`, :math:`z_{t+1} = F_t z_t`.
    """

    P: FloatArray
    F: FloatArray
    ell: FloatArray | None = None


def _input_coupling(B_leader: FloatArray, B_follower: FloatArray) -> FloatArray:
    r""":math:`G = [[B^L, B^F, 0], [0, 0, B^F]]`, the factor of :math:`S_c = G H G^\top`."""
    n, mL = B_leader.shape[-2:]
    mF = B_follower.shape[-1]
    lead = np.broadcast_shapes(B_leader.shape[:-2], B_follower.shape[:-2])
    G = np.zeros(lead + (2 * n, mL + 2 * mF))
    G[..., :n, :mL] = B_leader
    G[..., :n, mL:mL + mF] = B_follower
    G[..., n:, mL + mF:] = B_follower
    return G


def olse_sweep(A: FloatArray, B_leader: FloatArray, B_follower: FloatArray, leader: Cost,
               belief: Cost, T: int, *, time_varying: bool = False,
               generator: bool = False, history: bool = True) -> OLSESweep:
    r"""The :math:`O(T)` OLSE sweep of the module docstring, for stacks of games.

    .. math::

        F_t = (I + S_c P_{t+1})^{-1} A_c, \qquad P_t = Q_c + A_c^\top P_{t+1} F_t,
        \qquad P_T = [[Q^L_T, Q^F_T], [Q^F_T, 0]].

    A single game solves :math:`(I + S_c P_{t+1}) F_t = A_c` by LAPACK ``gesv``.
    A stack uses the low rank of :math:`S_c = G H G^\top`
    (:math:`G = [[B^L, B^F, 0], [0, 0, B^F]]`,
    :math:`H = [[R_L^{-1}, 0, 0], [0, 0, R_F^{-1}], [0, R_F^{-1}, 0]]`): by Woodbury

    .. math::

        F_t = A_c - G (H^{-1} + G^\top P_{t+1} G)^{-1} G^\top P_{t+1} A_c,

    an :math:`(m_L + 2 m_F)`-sized solve per item instead of a :math:`2n` one
    (both invertible together).  :math:`P_t` is not re-symmetrized; the
    callers' TPBVP residual (:func:`olse_maps`) checks the outcome.

    Parameters
    ----------
    A : ndarray, shape (..., n, n), or (T, ..., n, n) with ``time_varying``
        State matrix.
    B_leader, B_follower : ndarray, shapes (..., n, m_L) and (..., n, m_F), or per step
        Input matrices.
    leader, belief : QuadraticCost or Weights
        The leader's cost and the follower model it optimizes against,
        possibly stacked.
    T : int
        Horizon.
    time_varying : bool
        Whether the dynamics carry a leading step axis.
    generator : bool
        Whether to also form the plan generator :math:`\ell_t` (from the
        products :math:`P_{t+1} F_t` the sweep forms anyway).
    history : bool
        Whether to keep every :math:`P_t`; False keeps :math:`P_0` only (``P``
        of shape (1, ...)), sparing the memory when only :math:`F` is needed.

    Returns
    -------
    OLSESweep
        :math:`P_t`, :math:`F_t` (and :math:`\ell_t`) as stacks over time
        (batch axes broadcast).
    """
    Ac = _blkdiag2(np.asarray(A, dtype=float))
    Qc = _coupled(leader.Q, belief.Q)
    PT = _coupled(leader.Q_terminal, belief.Q_terminal)
    single = not time_varying and all(np.ndim(M) == 2 for M in (
        A, B_leader, B_follower, leader.Q, leader.R, leader.Q_terminal, belief.Q, belief.R,
        belief.Q_terminal))
    lam_gain = -_mT(_inv_R_Bt(leader, B_leader)) if generator else None   # (..., n, m_L)
    if single:
        Sc = _coupled(B_leader @ _inv_R_Bt(leader, B_leader),
                      B_follower @ _inv_R_Bt(belief, B_follower))
        return _sweep(_gesv_step(Ac, Sc), Ac, Qc, PT, T, False, lam_gain, history)
    step = _woodbury_step(Ac, np.asarray(B_leader, dtype=float),
                          np.asarray(B_follower, dtype=float), leader.R, belief.R, time_varying)
    return _sweep(step, Ac, Qc, PT, T, time_varying, lam_gain, history)


class _Step(NamedTuple):
    """How to get :math:`F_t` from :math:`P_{t+1}`.

    A single game: ``Sc`` given, LAPACK ``gesv`` on :math:`(I + S_c P_{t+1})`,
    inline in :func:`_sweep` (a call per step would cost 10% at n = 8).  A
    stack: ``solve(P_next, t, out)`` writes :math:`F_t`.
    """

    solve: Callable[[FloatArray, int, FloatArray], None] | None
    shape: tuple[int, ...]      # of one step's F_t (batch axes included)
    Sc: FloatArray | None = None


def _gesv_step(Ac: FloatArray, Sc: FloatArray) -> _Step:
    r"""A single game's :math:`F_t = (I + S_c P_{t+1})^{-1} A_c` by LAPACK ``gesv``.

    At n = 8, numpy.linalg.solve's overhead would double the cost of the
    2n x 2n solve.  Both operands are handed over in Fortran order so that
    f2py copies nothing and the solution lands in :math:`F_t` itself:
    :math:`M^\top = P^\top S_c` is formed in C order (:math:`S_c` is symmetric).
    """
    return _Step(None, Ac.shape, Sc)


def _woodbury_step(Ac: FloatArray, B_leader: FloatArray, B_follower: FloatArray,
                   R_leader: FloatArray, R_belief: FloatArray, time_varying: bool) -> _Step:
    r"""A stack's :math:`F_t = A_c - G (H^{-1} + G^\top P_{t+1} G)^{-1} G^\top P_{t+1} A_c`."""
    G = _input_coupling(B_leader, B_follower)
    mL, mF = B_leader.shape[-1], B_follower.shape[-1]
    lead = np.broadcast_shapes(np.shape(R_leader)[:-2], np.shape(R_belief)[:-2])
    Hinv = np.zeros(lead + (mL + 2 * mF, mL + 2 * mF))
    Hinv[..., :mL, :mL] = R_leader
    Hinv[..., mL:mL + mF, mL + mF:] = R_belief
    Hinv[..., mL + mF:, mL:mL + mF] = R_belief

    def solve(P_next: FloatArray, t: int, out: FloatArray) -> None:
        G_t, Ac_t = _at(G, t, time_varying), _at(Ac, t, time_varying)
        GtP = _tB(G_t, P_next)
        inner = Hinv + _Xb(GtP, G_t)
        np.subtract(Ac_t, control_input(G_t, _solve(inner, np.matmul(GtP, Ac_t), adjugate=True)),
                    out=out)

    d = Ac.shape[-1]
    step_lead = Ac.shape[1 if time_varying else 0:-2]
    shape = np.broadcast_shapes(step_lead + (d, d), lead + (d, d),
                                G.shape[1 if time_varying else 0:-2] + (d, d))
    return _Step(solve, shape)


def _low_rank_step(Ac: FloatArray, G: FloatArray, Hinv: FloatArray) -> _Step:
    r"""A single game's :math:`F_t = A_c - G (H^{-1} + G^\top P_{t+1} G)^{-1} G^\top P_{t+1} A_c`.

    Woodbury with :math:`S_c = G H G^\top` given by :math:`(G, H^{-1})`: an
    r-sized LAPACK ``gesv`` a stage instead of a d-sized one (d = (k+1)n
    with k followers, r = m_L + 2 sum m_j).  An exactly singular inner
    system gives NaN, which the TPBVP residual check catches.
    """
    GT = np.ascontiguousarray(G.T)
    dot, gesv = np.dot, _gesv

    def solve(P_next: FloatArray, t: int, out: FloatArray) -> None:
        GtP = dot(GT, P_next)
        inner = dot(GtP, G)
        inner += Hinv
        _, _, X, info = gesv(inner, dot(GtP, Ac))
        if info != 0:
            out[...] = np.nan
            return
        np.subtract(Ac, dot(G, X), out=out)

    return _Step(solve, Ac.shape)


def _sweep(step: _Step, Ac: FloatArray, Qc: FloatArray, PT: FloatArray, T: int,
           time_varying: bool, lam_gain: FloatArray | None = None,
           history: bool = True) -> OLSESweep:
    r"""The backward recursion itself; ``step`` gives :math:`F_t` from :math:`P_{t+1}`.

    With ``lam_gain`` :math:`= -(B^L (R^L)^{-1})`, also the plan generator
    :math:`\ell_t` = ``lam_gain``:math:`^\top [P_{t+1} F_t]_{\lambda}`.
    """
    AcT = np.ascontiguousarray(_mT(Ac))
    shape = np.broadcast_shapes(step.shape, Qc.shape, PT.shape)
    # Without history two alternating slots hold P_{t+1} and P_t.
    P = np.empty((T + 1 if history else 2,) + shape)
    P[T if history else T % 2] = PT
    Sc, solve = step.Sc, step.solve
    if Sc is not None:
        # F_t in Fortran order, preset to the right-hand side A_c: gesv solves in place.
        raw = np.empty((T,) + shape)
        raw[...] = np.ascontiguousarray(_mT(Ac))
        F = np.swapaxes(raw, -1, -2)
        eye, MT = np.eye(shape[-1]), np.empty(shape)
    else:
        F = np.empty((T,) + shape)
    buf = np.empty(shape)
    # np.dot: the same BLAS gemm as np.matmul on single matrices, at half the call overhead.
    matmul = np.dot if Sc is not None or len(shape) == 2 else np.matmul
    add, gesv = np.add, _gesv
    n = shape[-1] // 2
    ell = _Steps(T) if lam_gain is not None else None
    # Views made once: at n = 8 the per-step indexing is a visible share of the work.
    Fs = list(F)
    Ps = list(P) if history else [P[t % 2] for t in range(T + 1)]
    AcTs = list(AcT) if time_varying else [AcT] * T
    P_next = Ps[T]
    for t in range(T - 1, -1, -1):
        Ft, Pt = Fs[t], Ps[t]
        if Sc is not None:
            matmul(P_next.T, Sc, out=MT)
            add(MT, eye, out=MT)
            if gesv(MT.T, Ft, 1, 1)[3] != 0:
                Ft[...] = np.nan  # exactly singular: olse_maps' residual check falls back
        elif solve is not None:
            solve(P_next, t, Ft)
        matmul(P_next, Ft, out=buf)
        if ell is not None and lam_gain is not None:
            ell[t] = _tB(_at(lam_gain, t, time_varying), buf[..., :n, :])
        matmul(AcTs[t], buf, out=Pt)
        add(Pt, Qc, out=Pt)
        P_next = Pt
    return OLSESweep(P if history else P[:1].copy(), F,
                     None if ell is None else ell.array(empty=(0, 1, 2 * n)))


def _olse_states(F: FloatArray, Z0: FloatArray) -> FloatArray:
    """:math:`z_{t+1} = F_t z_t` from ``Z0`` (2n, k): the stack (T+1, 2n, k)."""
    z = np.empty((F.shape[0] + 1,) + Z0.shape)
    z[0] = Z0
    zs, Fs, dot = list(z), list(F), np.dot    # single matrices: np.dot's lower call overhead
    for t in range(len(Fs)):
        dot(Fs[t], zs[t], out=zs[t + 1])
    return z


def olse_batch_maps(game: LQGame, belief: QuadraticCost) -> OLSEMaps:
    r"""OLSE by the paper's batch formula (App. A), an independent cross-check.

    .. math::

        u^L = -\left[(G^F \hat G + G^L)^\top \bar Q^L (G^F \hat G + G^L) + \bar R^L\right]^{-1}
        (G^F \hat G + G^L)^\top \bar Q^L (H + G^F \hat H) x_0.

    It squares condition numbers and costs :math:`O(n T^3)`: with an unstable
    ``A`` it drifts already at moderate T.  Use it to check, not to solve.

    Parameters
    ----------
    game : LQGame
        The game (its ``follower`` is ignored: the leader optimizes against
        ``belief``).
    belief : QuadraticCost
        The follower model; required and not validated here (:func:`olse_maps`
        with ``method="batch"`` validates it, and None there means the truth).

    Returns
    -------
    OLSEMaps
        ``L`` of shape (T, m_L, n), ``F`` of shape (T, m_F, n)
        (:math:`u^F = \hat G u^L + \hat H x_0`), method ``"batch"``, residual NaN.
    """
    T, n = game.horizon, game.n
    H, GL = prediction_matrices(game.A, game.B_leader, T)
    _, GF = prediction_matrices(game.A, game.B_follower, T)
    G_hat, H_hat = follower_response_map(game.A, game.B_leader, game.B_follower, belief, T)
    QL, RL = _stacked_weights(game.leader, T)
    Geff = GF @ G_hat + GL
    L = -np.linalg.solve(Geff.T @ QL @ Geff + RL, Geff.T @ QL @ (H + GF @ H_hat))
    F = G_hat @ L + H_hat
    return OLSEMaps(L.reshape(T, game.m_leader, n), F.reshape(T, game.m_follower, n),
                    "batch", float("nan"))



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


def lift_dynamics(A: FloatArray, B_leader: FloatArray,
                  B_follower: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    r""":math:`\hat A = \mathrm{blkdiag}(A, 1)` and the inputs with a zero row appended.

    Leading (step) axes are kept: ``A`` may be (T, n, n) and the inputs (T, n, m).
    """
    n = A.shape[-1]
    Ah = np.zeros(A.shape[:-2] + (n + 1, n + 1))
    Ah[..., :n, :n] = A
    Ah[..., n, n] = 1.0

    def pad(B: FloatArray) -> FloatArray:
        return np.concatenate([B, np.zeros(B.shape[:-2] + (1, B.shape[-1]))], axis=-2)

    return Ah, pad(B_leader), pad(B_follower)


def is_affine(*costs: QuadraticCost) -> bool:
    """Whether any of the costs has linear or cross terms (the lifted code paths)."""
    return any(not c.is_plain for c in costs)


def affine_tpbvp(game: LQGame, belief: QuadraticCost
                 ) -> tuple[tuple[FloatArray, ...], LiftedCost, LiftedCost]:
    r"""The OLSE TPBVP of costs with linear and cross terms, in the lifted state.

    With :math:`G^i` of :func:`lift_cost` and :math:`\tilde A^F = \hat A - \hat B^F G^F`,
    :math:`\tilde A^L = \tilde A^F - \hat B^L G^L`, the conditions of the
    module docstring hold with

    .. math::

        A_c = \mathrm{blkdiag}(\tilde A^L, \tilde A^F), \quad
        Q_c = [[\tilde Q^L, \tilde Q^F], [\tilde Q^F, 0]], \quad
        u^i_t = -(R^i)^{-1} \hat B^{i\top} \hat q^i_{t+1} - G^i \hat x_t

    (:math:`\tilde Q^i` the lifted state weights, :math:`\hat q^L = \lambda`,
    :math:`\hat q^F = p`): eliminating :math:`u^F_t` from the follower's
    stationarity puts :math:`\tilde A^F` into its costate equation and the
    dynamics, and :math:`u^L_t` then puts :math:`\tilde A^L` into the
    dynamics and the leader's costate; the leader's multiplier of the
    follower's costate equation is propagated by :math:`\tilde A^F`.  The
    constant coordinate has :math:`\hat x_0 = 1`, :math:`\mu_0 = 0`.

    Returns
    -------
    blocks : tuple of ndarray
        :math:`(A_c, S_c, Q_c, P_T)`, each 2(n+1) square.
    leader, belief : LiftedCost
    """
    A, BL, BF = lift_dynamics(game.A, game.B_leader, game.B_follower)
    lead, foll = lift_cost(game.leader), lift_cost(belief)
    AF = A - BF @ foll.G
    AL = AF - BL @ lead.G
    N = A.shape[0]
    Ac = np.zeros((2 * N, 2 * N))
    Ac[:N, :N], Ac[N:, N:] = AL, AF
    Sc = _coupled(BL @ _inv_R_Bt(lead, BL), BF @ _inv_R_Bt(foll, BF))
    return (Ac, Sc, _coupled(lead.Q, foll.Q), _coupled(lead.Q_terminal, foll.Q_terminal)), \
        lead, foll


def _lift_columns(Z0: FloatArray, n: int) -> FloatArray:
    """[x0; mu0] columns (2n, k) -> lifted ones with constant 0, plus the offset column."""
    k = Z0.shape[1]
    Zh = np.zeros((2 * n + 2, k + 1))
    Zh[:n, :k], Zh[n + 1:2 * n + 1, :k] = Z0[:n], Z0[n:]
    Zh[n, k] = 1.0
    return Zh


def _drop_constant(w: FloatArray, n: int) -> FloatArray:
    """Lifted stacks (..., 2n+2, k) -> the original coordinates (..., 2n, k)."""
    return np.concatenate([w[..., :n, :], w[..., n + 1:2 * n + 1, :]], axis=-2)


def _olse_maps_affine(game: LQGame, belief: QuadraticCost, method: str,
                      Z0: FloatArray) -> OLSEMaps:
    """:func:`olse_maps` for costs with linear or cross terms (:func:`affine_tpbvp`)."""
    n, k = game.n, Z0.shape[1]
    blocks, lead, foll = affine_tpbvp(game, belief)
    z, q, residual, method = solve_tpbvp(blocks, game.horizon, _lift_columns(Z0, n), method)
    BL, BF = (np.vstack([B, np.zeros((1, B.shape[1]))])
              for B in (game.B_leader, game.B_follower))
    N = n + 1
    uL = -(_inv_R_Bt(lead, BL) @ q[1:, :N]) - lead.G @ z[:-1, :N]
    uF = -(_inv_R_Bt(foll, BF) @ q[1:, N:]) - foll.G @ z[:-1, :N]
    zo, qo = _drop_constant(z, n), _drop_constant(q, n)
    return OLSEMaps(uL[..., :k], uF[..., :k], method, residual, zo[..., :k], qo[..., :k],
                    uL[..., k], uF[..., k], zo[..., k], qo[..., k])


def _with_offsets(maps: OLSEMaps) -> OLSEMaps:
    """The maps of given initial states with the offsets added to every column."""
    if maps.L_offset is None:
        return maps
    assert maps.F_offset is not None
    z = None if maps.z is None or maps.z_offset is None else maps.z + maps.z_offset[..., None]
    q = None if maps.q is None or maps.q_offset is None else maps.q + maps.q_offset[..., None]
    return OLSEMaps(maps.L + maps.L_offset[..., None], maps.F + maps.F_offset[..., None],
                    maps.method, maps.residual, z, q)


def olse_maps(game: LQGame, belief: QuadraticCost | None = None, *,
              method: str = "recursion", Z0: FloatArray | None = None) -> OLSEMaps:
    r"""The leader's OLSE under ``belief`` as linear maps of :math:`x_0`.

    Solves the TPBVP of the module docstring (with :math:`(Q^F, R^F, Q^F_T)` of
    ``belief``) and reads the controls off the costates
    :math:`q_{t+1} = [\lambda_{t+1}; p_{t+1}]`:

    .. math::

        u^L_t = -(R^L)^{-1} B^{L\top} \lambda_{t+1}, \qquad
        u^F_t = -(R^F)^{-1} B^{F\top} p_{t+1}.

    Parameters
    ----------
    game : LQGame
        The game (its ``follower`` is ignored here: the leader optimizes
        against ``belief``).
    belief : QuadraticCost, optional
        The follower model the leader optimizes against; default the true follower.
    method : {"recursion", "sparse", "batch"}
        ``"recursion"`` (default) is the :math:`O(T)` sweep; when its TPBVP
        residual exceeds :data:`RECURSION_RTOL` it falls back to ``"sparse"``
        with a :class:`ConditioningWarning`.  ``"batch"`` is the paper's formula.
    Z0 : ndarray, shape (2n, k), optional
        Initial augmented states :math:`[x_0; \mu_0 = 0]`, one per column;
        default :math:`[I; 0]`, which yields the maps themselves.  Ignored by
        ``method="batch"`` (which always returns the maps).

    Returns
    -------
    OLSEMaps
        ``L[t] @ x0`` is :math:`u^L_t`; ``F[t] @ x0`` the belief-follower's
        response (with ``Z0`` given: one column per initial state instead).
        ``L`` has shape (T, m_L, n), or (T, m_L, k) with ``Z0``; ``F`` likewise
        with m_F.  ``method`` is the one actually used (``"sparse"`` after a
        fallback).  Costs with linear or cross terms: the plans are affine in
        :math:`x_0`, and ``L_offset``, ``F_offset`` (and ``z_offset``,
        ``q_offset``) hold the constant parts (:func:`olse_controls` adds them).

    Raises
    ------
    GameError
        If ``method`` is unknown or ``belief`` does not fit the game, or
        ``method="batch"`` with costs that have linear or cross terms.

    Warns
    -----
    ConditioningWarning
        When the recursion is ill-conditioned and the sparse solve is used.
    """
    belief = game.check_belief(belief)
    if method not in OL_METHODS:
        raise GameError(f"method must be one of {OL_METHODS}, got {method!r}")
    return _olse_maps(game, belief, method, Z0)


def _olse_maps(game: LQGame, belief: QuadraticCost, method: str,
               Z0: FloatArray | None) -> OLSEMaps:
    """:func:`olse_maps` for a checked ``belief`` and ``method``."""
    affine = is_affine(game.leader, belief)
    if method == "batch":
        if affine:
            raise GameError("method='batch' (the paper's formula) needs costs without linear "
                            "or cross terms; use 'recursion' or 'sparse'")
        return olse_batch_maps(game, belief)
    n = game.n
    if Z0 is None:
        Z0 = np.vstack([np.eye(n), np.zeros((n, n))])
    if affine:
        return _olse_maps_affine(game, belief, method, Z0)
    blocks = _tpbvp_blocks(game, belief)
    z, q, residual, method = solve_tpbvp(blocks, game.horizon, Z0, method)
    uL, uF = _controls_from_costates(game, belief, q[1:])
    return OLSEMaps(uL, uF, method, residual, z, q)


def tpbvp_sparse(blocks: tuple[FloatArray, ...], T: int,
                 Z0: FloatArray) -> tuple[FloatArray, FloatArray]:
    r"""The OLSE TPBVP as one sparse block system in :math:`w = [z_1, q_1, \dots, z_T, q_T]`.

    .. math::

        z_{t+1} + S_c q_{t+1} - A_c z_t = 0, \quad
        q_t - Q_c z_t - A_c^\top q_{t+1} = 0\ (1 \le t < T), \quad q_T - P_T z_T = 0.

    Parameters
    ----------
    blocks : tuple of ndarray
        :math:`(A_c, S_c, Q_c, P_T)`, each (2n, 2n).
    T : int
        Horizon.
    Z0 : ndarray, shape (2n, k)
        Initial augmented states :math:`[x_0; 0]`, one per column.

    Returns
    -------
    z, q : ndarray, shape (T+1, 2n, k)
        Augmented states and costates (``q[0]`` zero, unused).
    """
    Ac, Sc, Qc, PT = blocks
    d = Ac.shape[0]
    eye = scipy.sparse.identity(d, format="csr")
    rows: list[list[Any]] = [[None] * (2 * T) for _ in range(2 * T)]

    # Unknowns w = [z_1, q_1, ..., z_T, q_T]: z_t is block 2(t-1), q_t block 2(t-1)+1.
    def zi(t: int) -> int:
        return 2 * (t - 1)

    def qi(t: int) -> int:
        return 2 * (t - 1) + 1

    for t in range(T):  # dynamics rows: z_{t+1} + Sc q_{t+1} - Ac z_t = 0
        r = 2 * t
        rows[r][zi(t + 1)] = eye
        rows[r][qi(t + 1)] = scipy.sparse.csr_matrix(Sc)
        if t >= 1:
            rows[r][zi(t)] = scipy.sparse.csr_matrix(-Ac)
    for t in range(1, T):  # costate rows: q_t - Qc z_t - Ac^T q_{t+1} = 0
        r = 2 * t - 1
        rows[r][qi(t)] = eye
        rows[r][zi(t)] = scipy.sparse.csr_matrix(-Qc)
        rows[r][qi(t + 1)] = scipy.sparse.csr_matrix(-Ac.T)
    r = 2 * T - 1  # terminal: q_T - P_T z_T = 0
    rows[r][qi(T)] = eye
    rows[r][zi(T)] = scipy.sparse.csr_matrix(-PT)
    K = scipy.sparse.bmat(rows, format="csc")
    rhs = np.zeros((2 * T * d, Z0.shape[1]))
    rhs[:d] = Ac @ Z0
    w = scipy.sparse.linalg.splu(K).solve(rhs).reshape(T, 2, d, Z0.shape[1])
    z = np.concatenate([Z0[None], w[:, 0]])
    q = np.concatenate([np.zeros_like(Z0)[None], w[:, 1]])
    return z, q


def solve_tpbvp(blocks: tuple[FloatArray, ...], T: int, Z0: FloatArray,
                method: str = "recursion",
                low_rank: tuple[FloatArray, FloatArray] | None = None
                ) -> tuple[FloatArray, FloatArray, float, str]:
    r"""The OLSE's TPBVP from :math:`z_0` = ``Z0``: the sweep, or the sparse solve.

    The blocks may be of any size d (2n for one follower, (k+1)n for k of
    them, :mod:`stackopt.lq.followers`).  ``"recursion"`` falls back to
    ``"sparse"`` (with a :class:`ConditioningWarning`) when its relative
    residual exceeds :data:`RECURSION_RTOL`.

    Parameters
    ----------
    blocks : tuple of ndarray
        :math:`(A_c, S_c, Q_c, P_T)`, each (d, d).
    T : int
        Horizon.
    Z0 : ndarray, shape (d, k)
        Initial augmented states, one per column.
    method : {"recursion", "sparse"}
    low_rank : tuple of ndarray, optional
        :math:`(G, H^{-1})` with :math:`S_c = G H G^\top` of low rank r:
        the recursion then solves r-sized systems (:func:`_low_rank_step`);
        default: LAPACK ``gesv`` on :math:`I + S_c P_{t+1}`.

    Returns
    -------
    z, q : ndarray, shape (T+1, d, k)
    residual : float
        Relative TPBVP residual (:func:`tpbvp_residual`; inf if singular).
    method : str
        The method actually used.
    """
    if method == "recursion":
        with np.errstate(all="ignore"):
            Ac, Sc, Qc, PT = blocks
            step = _gesv_step(Ac, Sc) if low_rank is None else _low_rank_step(Ac, *low_rank)
            sweep = _sweep(step, Ac, Qc, PT, T, False)
            z = _olse_states(sweep.F, Z0)
            q = sweep.P @ z
            residual = tpbvp_residual(blocks, z, q) if np.all(np.isfinite(q)) else np.inf
        if not residual <= RECURSION_RTOL:
            warnings.warn(
                f"OLSE recursion is ill-conditioned (relative TPBVP residual {residual:.2g} "
                f"> {RECURSION_RTOL:g}); falling back to the sparse solve",
                ConditioningWarning, stacklevel=3)
            method = "sparse"
    if method == "sparse":
        with np.errstate(all="ignore"):
            try:
                z, q = tpbvp_sparse(blocks, T, Z0)
                residual = tpbvp_residual(blocks, z, q)
            except RuntimeError:  # SuperLU: exactly singular (overflowing data)
                z = np.full((T + 1,) + Z0.shape, np.nan)
                q, residual = z.copy(), float("inf")
    return z, q, residual, method


def olse_controls(game: LQGame, x0: ArrayLike, belief: QuadraticCost | None = None, *,
                  method: str = "recursion") -> tuple[FloatArray, OLSEMaps]:
    r"""The OLSE leader plan from one initial state (cheaper than the full maps).

    :math:`u^L_t = L_t x_0` with :math:`L` of :func:`olse_maps`, computed by
    passing :math:`Z_0 = [x_0; 0]` instead of forming the maps.

    Parameters
    ----------
    game : LQGame
        The game (its ``follower`` is ignored: the leader optimizes against
        ``belief``).
    x0 : array_like, shape (n,)
        Initial state.
    belief : QuadraticCost, optional
        The follower model the leader optimizes against; default the true follower.
    method : {"recursion", "sparse", "batch"}
        As in :func:`olse_maps`; default ``"recursion"``.

    Returns
    -------
    u_leader : ndarray, shape (T, m_L)
    maps : OLSEMaps
        With ``L`` and ``F`` of shape (T, m, 1): the plan and the
        belief-follower's response for this ``x0`` (method and residual as in
        :func:`olse_maps`).  With ``method="batch"``: the full maps, shape
        (T, m, n).

    Raises
    ------
    GameError
        If ``x0``, ``belief`` or ``method`` is malformed.

    Warns
    -----
    ConditioningWarning
        As in :func:`olse_maps`.
    """
    belief = game.check_belief(belief)
    if method not in OL_METHODS:
        raise GameError(f"method must be one of {OL_METHODS}, got {method!r}")
    return olse_plan(game, game.check_x0(x0), belief, method)


def olse_plan(game: LQGame, x0: FloatArray, belief: QuadraticCost,
              method: str = "recursion") -> tuple[FloatArray, OLSEMaps]:
    """:func:`olse_controls` for a checked ``x0`` (a vector), ``belief`` and ``method``."""
    if method == "batch":
        maps = _olse_maps(game, belief, "batch", None)
        return np.einsum("tmn,n->tm", maps.L, x0), maps
    Z0 = np.zeros((2 * game.n, 1))
    Z0[:game.n, 0] = x0
    maps = _with_offsets(_olse_maps(game, belief, method, Z0))
    return maps.L[:, :, 0], maps


# --------------------------------------------------------------------------
# Feedback
# --------------------------------------------------------------------------

def _follower_gain(B_follower: FloatArray, R: FloatArray,
                   V: FloatArray) -> tuple[FloatArray, FloatArray]:
    r""":math:`K = (R + B^\top V B)^{-1} B^\top V` and :math:`B^\top V`, for V = V^F_{t+1}."""
    BtV = _tB(B_follower, V)
    return _solve(R + _Xb(BtV, B_follower), BtV), BtV


def _follower_value(Q: FloatArray, V: FloatArray, BtV: FloatArray, KF: FloatArray,
                    Acl: FloatArray) -> FloatArray:
    r"""The follower's :math:`V_t = Q + \bar A^\top (V - V B^F K^F_t) \bar A`, unsymmetrized.

    :math:`\bar A = A - B^L K^L_t`.  With :math:`K^F_t` its minimizing gain this
    equals :math:`Q + P_t^\top V P_t + U_t^\top R U_t` of the module docstring
    (:math:`P_t = (I - B^F K^F_t) \bar A`, :math:`U_t = K^F_t \bar A`) at two
    products fewer; :math:`V` is exactly symmetric, so :math:`V B^F = (B^{F\top} V)^\top`.
    """
    inner = V - _mm(_mT(BtV), KF)
    return np.asarray(Q + _mul(np.ascontiguousarray(_mT(Acl)), _mm_fold(inner, Acl)))


def fse_sweep(A: FloatArray, B_leader: FloatArray, B_follower: FloatArray, leader: Cost,
              belief: Cost, T: int, *, time_varying: bool = False,
              history: bool = True) -> FSESolution:
    r"""The FSE recursion of :func:`fse_gains` for stacks of games.

    .. math::

        K^F_t = (R^F + B^{F\top} V^F_{t+1} B^F)^{-1} B^{F\top} V^F_{t+1}, \quad
        K^L_t = (W_t B^L + R^L)^{-1} W_t A, \quad
        W_t = B^{L\top} E_t^\top V^L_{t+1} E_t,\ E_t = I - B^F K^F_t,

    with the value recursions of :func:`fse_gains`.  The (believed) follower's is formed as
    :math:`V^F_t = Q^F + \bar A_t^\top (V^F_{t+1} - V^F_{t+1} B^F K^F_t) \bar A_t`,
    :math:`\bar A_t = A - B^L K^L_t`, equal to the form there because
    :math:`K^F_t` minimizes; both values are re-symmetrized at every step.

    Parameters
    ----------
    A, B_leader, B_follower, leader, belief, T, time_varying
        As in :func:`olse_sweep`.
    history : bool
        Whether to keep every value matrix; False keeps :math:`V_0` only
        (shape (1, ...)), sparing the memory when only the gains are needed.

    Returns
    -------
    FSESolution
        Stacks over time (batch axes broadcast).
    """
    VL_T = np.asarray(leader.Q_terminal, dtype=float)
    VF_T = np.asarray(belief.Q_terminal, dtype=float)
    KL, KF, VL, VF = _Steps(T), _Steps(T), _Steps(T + 1, history), _Steps(T + 1, history)
    VL_next, VF_next = VL_T, VF_T
    for t in range(T - 1, -1, -1):
        A_t = _at(A, t, time_varying)
        BL, BF = _at(B_leader, t, time_varying), _at(B_follower, t, time_varying)
        KF_t, BtV = _follower_gain(BF, belief.R, VF_next)
        EB = BL - control_input(BF, _Xb(KF_t, BL))                        # E_t B^L
        VE = VL_next - _mm(_Xb(VL_next, BF), KF_t)              # V^L_{t+1} E_t
        W = _mul(_mT(EB), VE)
        KL_t = _solve(_Xb(W, BL) + leader.R, _mul(W, A_t))
        Acl = A_t - control_input(BL, KL_t)
        P = Acl - control_input(BF, _mul(KF_t, Acl))                 # (I - B^F K^F_t) Acl
        PVP = _mul(_mT(P), _mul(VL_next, P))
        VL_next = VL.put_sym(t, leader.Q + PVP + _mm(_mT(KL_t), _mm(leader.R, KL_t)))
        VF_next = VF.put_sym(t, _follower_value(belief.Q, VF_next, BtV, KF_t, Acl))
        KL[t], KF[t] = KL_t, KF_t
    n, mL, mF = VL_T.shape[-1], B_leader.shape[-1], B_follower.shape[-1]
    return FSESolution(KL.array(empty=(0, mL, n)), KF.array(empty=(0, mF, n)),
                       VL.array(VL_T), VF.array(VF_T))


def follower_feedback_sweep(A: FloatArray, B_leader: FloatArray, B_follower: FloatArray,
                            K_leader: FloatArray, cost: Cost, *, time_varying: bool = False,
                            history: bool = True) -> tuple[FloatArray, FloatArray]:
    r"""The follower's FB best response (:func:`follower_response_feedback`) for stacks.

    .. math::

        K^F_t = (R^F + B^{F\top} V^F_{t+1} B^F)^{-1} B^{F\top} V^F_{t+1},\quad
        V^F_t = Q^F + P_t^\top V^F_{t+1} P_t + U_t^\top R^F U_t,\quad V^F_T = Q^F_T,

    :math:`P_t = (I - B^F K^F_t)(A - B^L K^L_t)`, :math:`U_t = K^F_t (A - B^L K^L_t)`,
    the value formed in the equal minimized form of :func:`fse_sweep`.

    Parameters
    ----------
    A, B_leader, B_follower : ndarray
        Dynamics as in :func:`fse_sweep`.
    K_leader : ndarray, shape (T, ..., m_L, n)
        The announced leader gains.
    cost : QuadraticCost or Weights
        The responding follower cost, possibly stacked.
    time_varying : bool
        Whether the dynamics carry a leading step axis.
    history : bool
        As in :func:`fse_sweep`.

    Returns
    -------
    K_follower : ndarray, shape (T, ..., m_F, n)
    V_follower : ndarray, shape (T+1, ..., n, n), or (1, ..., n, n) without history
    """
    T = K_leader.shape[0]
    VF_T = np.asarray(cost.Q_terminal, dtype=float)
    KF, VF = _Steps(T), _Steps(T + 1, history)
    VF_next = VF_T
    for t in range(T - 1, -1, -1):
        BF = _at(B_follower, t, time_varying)
        KF_t, BtV = _follower_gain(BF, cost.R, VF_next)
        Acl = _at(A, t, time_varying) - control_input(_at(B_leader, t, time_varying), K_leader[t])
        VF_next = VF.put_sym(t, _follower_value(cost.Q, VF_next, BtV, KF_t, Acl))
        KF[t] = KF_t
    return (KF.array(empty=(0,) + K_leader.shape[1:-2] + (B_follower.shape[-1],
                                                          K_leader.shape[-1])),
            VF.array(VF_T))


def fse_gains(game: LQGame, belief: QuadraticCost | None = None) -> tuple[FloatArray, FloatArray]:
    r"""The feedback Stackelberg equilibrium under ``belief`` (paper App. A).

    .. math::

        K^F_t = (R^F + B^{F\top} V^F_{t+1} B^F)^{-1} B^{F\top} V^F_{t+1},\quad
        E_t = I - B^F K^F_t, \\
        K^L_t = (B^{L\top} E_t^\top V^L_{t+1} E_t B^L + R^L)^{-1}
                 B^{L\top} E_t^\top V^L_{t+1} E_t A, \\
        V^L_t = Q^L + P_t^\top V^L_{t+1} P_t + K^{L\top}_t R^L K^L_t,\quad
        V^F_t = Q^F + P_t^\top V^F_{t+1} P_t + U_t^\top R^F U_t,

    with :math:`P_t = E_t (A - B^L K^L_t)`, :math:`U_t = K^F_t (A - B^L K^L_t)`,
    :math:`V^L_T = Q^L_T`, :math:`V^F_T = Q^F_T`; :math:`(Q^F, R^F, Q^F_T)` are the
    belief's.  Convention: :math:`u^L_t = -K^L_t x_t`,
    :math:`u^F_t = -K^F_t (A x_t + B^L u^L_t)`.

    Parameters
    ----------
    game : LQGame
        The game (its ``follower`` is ignored: the equilibrium is computed
        against ``belief``).
    belief : QuadraticCost, optional
        The follower model the leader optimizes against; default the true follower.

    Returns
    -------
    K_leader : ndarray, shape (T, m_L, n)
    K_follower : ndarray, shape (T, m_F, n)
        The belief-follower's equilibrium gains.

    Raises
    ------
    GameError
        If ``belief`` does not fit the game.
    """
    sol = fse(game, belief)
    return sol.K_leader, sol.K_follower


@dataclass
class FSESolution:
    r"""The FSE gains and both players' value matrices (:func:`fse`).

    Attributes
    ----------
    K_leader : ndarray, shape (T, m_L, n)
    K_follower : ndarray, shape (T, m_F, n)
        The (believed) follower's equilibrium gains.
    V_leader, V_follower : ndarray, shape (T+1, n, n)
        :math:`V^L_t, V^F_t` of the recursion (``V[T]`` the terminal weights):
        the cost-to-go of each player is :math:`x_t^\top V_t x_t`.
    k_leader, k_follower, D_follower : ndarray or None
        Costs with linear or cross terms (None for the paper's): the policies
        are affine, :math:`u^L_t = k^L_t - K^L_t x_t` and
        :math:`u^F_t = k^F_t - K^F_t (A x_t + B^L u^L_t) - D^F_t x_t`
        (:math:`D^F_t` the follower's direct reaction to its cross term),
        shapes (T, m_L), (T, m_F), (T, m_F, n).
    s_leader, s_follower : ndarray or None, shape (T+1, n)
        The value functions' linear terms: the cost-to-go is
        :math:`x^\top V_t x + 2 s_t^\top x` + const.
    """

    K_leader: FloatArray
    K_follower: FloatArray
    V_leader: FloatArray
    V_follower: FloatArray
    k_leader: FloatArray | None = None
    k_follower: FloatArray | None = None
    D_follower: FloatArray | None = None
    s_leader: FloatArray | None = None
    s_follower: FloatArray | None = None


def _cost_terms(cost: QuadraticCost) -> tuple[FloatArray, ...]:
    return (cost.Q, cost.R, cost.Q_terminal, cost.S, cost.q, cost.r, cost.q_terminal)


def _fse_affine(game: LQGame, belief: QuadraticCost, K_leader: FloatArray | None = None,
                k_leader: FloatArray | None = None, T: int | None = None) -> FSESolution:
    r"""FB with linear or cross terms: :func:`stackopt.lq.affine.fse_affine` on the game.

    The affine FSE recursion (stage Q-functions with cross terms, affine
    policies) is written once, in :mod:`stackopt.lq.affine`; its values are
    twice the paper's (:math:`\tfrac12 x^\top S x + s^\top x`), halved here.
    With ``K_leader`` (and ``k_leader``) given it is the follower's FB best
    response to that leader policy.
    """
    from .affine import fse_affine, quadratic_lq_approximation

    horizon = game.horizon if T is None else T
    approx = quadratic_lq_approximation(game.A, game.B_leader, game.B_follower,
                                        _cost_terms(game.leader), _cost_terms(belief), horizon)
    sol = fse_affine(approx, K_leader=K_leader, k_leader=k_leader)
    return FSESolution(sol.K_leader, sol.K_follower, 0.5 * sol.S_leader, 0.5 * sol.S_follower,
                       sol.k_leader, sol.k_follower, sol.D_state, 0.5 * sol.s_leader,
                       0.5 * sol.s_follower)


def fse(game: LQGame, belief: QuadraticCost | None = None) -> FSESolution:
    r"""The FSE recursion of :func:`fse_gains`, keeping the value matrices.

    Parameters
    ----------
    game, belief
        As in :func:`fse_gains`.

    Returns
    -------
    FSESolution
        Gains and value matrices; the follower's are the belief's.

    Raises
    ------
    GameError
        If ``belief`` does not fit the game.
    """
    belief = game.check_belief(belief)
    if is_affine(game.leader, belief):
        return _fse_affine(game, belief)
    return fse_sweep(game.A, game.B_leader, game.B_follower, game.leader, belief,
                     game.horizon)


def follower_feedback_affine(game: LQGame, K_leader: ArrayLike, k_leader: ArrayLike | None,
                             cost: QuadraticCost | None = None) -> FSESolution:
    r"""The follower's FB best response to an affine leader policy :math:`k^L_t - K^L_t x`.

    Costs with linear or cross terms (or a leader policy with offsets): the
    response is affine, :math:`u^F_t = k^F_t - K^F_t (A x_t + B^L u^L_t) - D^F_t x_t`,
    by :func:`stackopt.lq.affine.fse_affine` with the leader's policy given.

    Parameters
    ----------
    game : LQGame
        The dynamics (and, by default, the follower cost).
    K_leader : array_like, shape (T', m_L, n)
    k_leader : array_like, shape (T', m_L), or None (zero)
    cost : QuadraticCost, optional
        Follower cost; default ``game.follower``.

    Returns
    -------
    FSESolution
        The given leader policy, the follower's ``K_follower``, ``k_follower``,
        ``D_follower``, ``V_follower`` and ``s_follower`` (and the leader's
        values under the play).

    Raises
    ------
    GameError
        If ``cost`` does not fit the game or ``K_leader`` has the wrong shape.
    """
    cost = game.check_belief(cost, "cost")
    KL = np.asarray(K_leader, dtype=float)
    if KL.ndim != 3 or KL.shape[1:] != (game.m_leader, game.n):
        raise GameError(f"K_leader has shape {KL.shape}, expected (T, {game.m_leader}, {game.n})")
    kL = np.zeros(KL.shape[:2]) if k_leader is None else np.asarray(k_leader, dtype=float)
    return _fse_affine(game, cost, KL, kL, KL.shape[0])


def affine_feedback_rollout(game: LQGame, x0: FloatArray, sol: FSESolution
                            ) -> tuple[FloatArray, FloatArray, FloatArray]:
    r"""Play affine FB policies from ``x0`` (:class:`FSESolution` with offsets).

    .. math::

        u^L_t = k^L_t - K^L_t x_t, \quad
        u^F_t = k^F_t - K^F_t (A x_t + B^L u^L_t) - D^F_t x_t, \quad
        x_{t+1} = A x_t + B^L u^L_t + B^F u^F_t.

    Returns
    -------
    x : ndarray, shape (T+1, n)
    u_leader : ndarray, shape (T, m_L)
    u_follower : ndarray, shape (T, m_F)
    """
    KL, KF = sol.K_leader, sol.K_follower
    T = KL.shape[0]
    kL = np.zeros(KL.shape[:2]) if sol.k_leader is None else sol.k_leader
    kF = np.zeros(KF.shape[:2]) if sol.k_follower is None else sol.k_follower
    D = np.zeros(KF.shape) if sol.D_follower is None else sol.D_follower
    A, BL, BF = game.A, game.B_leader, game.B_follower
    x = np.empty((T + 1, game.n))
    uL, uF = np.empty((T, game.m_leader)), np.empty((T, game.m_follower))
    x[0] = x0
    for t in range(T):
        uL[t] = kL[t] - KL[t] @ x[t]
        y = A @ x[t] + BL @ uL[t]
        uF[t] = kF[t] - KF[t] @ y - D[t] @ x[t]
        x[t + 1] = y + BF @ uF[t]
    return x, uL, uF


def follower_response_feedback(game: LQGame, K_leader: ArrayLike,
                               cost: QuadraticCost | None = None) -> FloatArray:
    r"""The follower's FB best response to an announced leader gain sequence.

    Its own backward recursion with its cost (the TRUE one by default),
    :math:`V^F_T = Q^F_T`, :math:`K^F_t = (R^F + B^{F\top} V^F_{t+1} B^F)^{-1}
    B^{F\top} V^F_{t+1}`, :math:`V^F_t = Q^F + P_t^\top V^F_{t+1} P_t + U_t^\top R^F U_t`.
    The follower sees the leader's action: :math:`u^F_t = -K^F_t (A x_t + B^L u^L_t)`.
    Here

    .. math::

        P_t = (I - B^F K^F_t)(A - B^L K^L_t), \qquad U_t = K^F_t (A - B^L K^L_t).

    Parameters
    ----------
    game : LQGame
        The dynamics (and, by default, the follower cost).
    K_leader : array_like, shape (T', m_L, n)
        Announced gains over the remaining horizon T' (<= T).
    cost : QuadraticCost, optional
        Follower cost; default ``game.follower``.

    Returns
    -------
    ndarray, shape (T', m_F, n)
        The follower's gains :math:`K^F_0, \dots, K^F_{T'-1}`.

    Raises
    ------
    GameError
        If ``cost`` does not fit the game or ``K_leader`` has the wrong shape.
    """
    return follower_feedback(game, K_leader, cost)[0]


def follower_feedback(game: LQGame, K_leader: ArrayLike,
                      cost: QuadraticCost | None = None) -> tuple[FloatArray, FloatArray]:
    r"""The recursion of :func:`follower_response_feedback`, keeping the value matrices.

    Parameters
    ----------
    game, K_leader, cost
        As in :func:`follower_response_feedback`.

    Returns
    -------
    K_follower : ndarray, shape (T', m_F, n)
    V_follower : ndarray, shape (T'+1, n, n)
        :math:`V^F_t` under the played gains (``V[T']`` the terminal weight).

    Raises
    ------
    GameError
        As :func:`follower_response_feedback`.
    """
    cost = game.check_belief(cost, "cost")
    KL = np.asarray(K_leader, dtype=float)
    if KL.ndim != 3 or KL.shape[1:] != (game.m_leader, game.n):
        raise GameError(f"K_leader has shape {KL.shape}, expected (T, {game.m_leader}, {game.n})")
    return follower_feedback_sweep(game.A, game.B_leader, game.B_follower, KL, cost)


def closed_loop(A: FloatArray, B_leader: FloatArray, B_follower: FloatArray,
                K_leader: FloatArray, K_follower: FloatArray) -> tuple[FloatArray, FloatArray]:
    r"""The feedback closed loop of every stage: :math:`P_t` and :math:`U_t`.

    .. math::

        P_t = (I - B^F K^F_t)(A - B^L K^L_t), \qquad U_t = K^F_t (A - B^L K^L_t),

    so that :math:`x_{t+1} = P_t x_t` and :math:`u^F_t = -U_t x_t`.

    Parameters
    ----------
    A, B_leader, B_follower : ndarray
        Dynamics, shapes (n, n), (n, m_L) and (n, m_F).
    K_leader, K_follower : ndarray, shapes (T, m_L, n) and (T, m_F, n)

    Returns
    -------
    P : ndarray, shape (T, n, n)
    U : ndarray, shape (T, m_F, n)
    """
    # in place: two (T, n, n) arrays rather than four
    pre = np.matmul(B_leader, K_leader)
    np.subtract(A, pre, out=pre)
    U = np.matmul(K_follower, pre)
    P = np.matmul(B_follower, U)
    np.subtract(pre, P, out=P)
    return P, U


def feedback_rollout(game: LQGame, x0: FloatArray, K_leader: FloatArray,
                     K_follower: FloatArray,
                     maps: tuple[FloatArray, FloatArray] | None = None
                     ) -> tuple[FloatArray, FloatArray, FloatArray]:
    r"""Play gains from ``x0``: :math:`x_{t+1} = (I - B^F K^F_t)(A - B^L K^L_t) x_t`.

    .. math::

        u^L_t = -K^L_t x_t, \qquad u^F_t = -K^F_t (A x_t + B^L u^L_t), \qquad
        x_{t+1} = A x_t + B^L u^L_t + B^F u^F_t.

    Parameters
    ----------
    game : LQGame
        The dynamics.
    x0 : ndarray, shape (n,) or (n, k)
        Initial state (not validated here), or k of them as columns.
    K_leader : ndarray, shape (T, m_L, n)
        Leader gains; T is read from them.
    K_follower : ndarray, shape (T, m_F, n)
        Follower gains, applied to the post-leader state :math:`A x_t + B^L u^L_t`.
    maps : tuple of ndarray, optional
        :func:`closed_loop` of these gains, when the caller has it already.

    Returns
    -------
    x : ndarray, shape (T+1, n) or (T+1, n, k)
        States.
    u_leader : ndarray, shape (T, m_L) or (T, m_L, k)
    u_follower : ndarray, shape (T, m_F) or (T, m_F, k)
    """
    T = K_leader.shape[0]
    # The closed-loop maps of all stages at once; the only sequential part is
    # x_{t+1} = P_t x_t, then the controls follow from the states in one go.
    P, U = maps if maps is not None else closed_loop(game.A, game.B_leader, game.B_follower,
                                                       K_leader, K_follower)
    columns = x0.ndim == 2
    x = np.empty((T + 1,) + x0.shape)
    x[0] = x0
    states, maps_t, dot = list(x), list(P), np.dot   # np.dot: lower call overhead than matmul
    for t in range(T):
        dot(maps_t[t], states[t], out=states[t + 1])
    xs = x[:-1] if columns else x[:-1, :, None]
    uL = -np.matmul(K_leader, xs)
    uF = -np.matmul(U, xs)
    return (x, uL, uF) if columns else (x, uL[..., 0], uF[..., 0])
