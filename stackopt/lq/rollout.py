r"""LQ rollouts and checks: open- and closed-loop state trajectories, gradients, residuals.

Batched as the recursions (:mod:`stackopt.lq.ops`): leading batch axes,
the time axis first in what is returned.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ..games.lqgame import LQGame
from ..games.quadratic import QuadraticCost
from .ops import Cost, at, mT, mv, stack_items

FloatArray = NDArray[np.float64]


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
    drive = mv(B_leader, u_leader) + mv(B_follower, u_follower)
    xs = [np.asarray(x0, dtype=float)]
    for t in range(T):
        xs.append(mv(at(A, t, time_varying), xs[t]) + drive[t])
    return stack_items(xs)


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
    p = mv(cost.Q_terminal, x[T])
    grad = np.empty(np.broadcast_shapes(u_follower.shape, (T,) + p.shape[:-1]
                                        + u_follower.shape[-1:]))
    if not getattr(cost, "is_plain", True):
        # The terms of a QuadraticCost: 2(R u + S'x + r + B'p), p_t = Qx + Su + q + A'p.
        assert isinstance(cost, QuadraticCost)
        p = p + cost.q_terminal
        for t in range(T - 1, -1, -1):
            grad[t] = 2.0 * (mv(cost.R, u_follower[t]) + mv(cost.S.T, x[t]) + cost.r
                             + mv(mT(at(B_follower, t, time_varying)), p))
            p = (mv(cost.Q, x[t]) + mv(cost.S, u_follower[t]) + cost.q
                 + mv(mT(at(A, t, time_varying)), p))
        return grad
    for t in range(T - 1, -1, -1):
        grad[t] = 2.0 * (mv(cost.R, u_follower[t])
                         + mv(mT(at(B_follower, t, time_varying)), p))
        p = mv(cost.Q, x[t]) + mv(mT(at(A, t, time_varying)), p)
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
        A_t = at(A, t, time_varying)
        H[t + 1] = A_t @ H[t]
        G[t + 1, :, :t * m] = A_t @ G[t, :, :t * m]
        G[t + 1, :, t * m:(t + 1) * m] = at(B, t, time_varying)
    return H.reshape(n * (T + 1), n), G.reshape(n * (T + 1), m * T)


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
