r"""The feedback Stackelberg equilibrium (FSE) with one follower.

Feedback (App. A/C).  The FSE backward recursion with the corrected leader
value recursion :math:`V^L_t = Q^L + P_t^\top V^L_{t+1} P_t + K^{L\top}_t R^L K^L_t`
(the paper prints :math:`K^F`; NOTES.md), and the follower's FB best
response to announced leader gains.

Costs with linear or cross terms: the affine k-follower FSE of
:func:`stackopt.lq.affine.fse_affine` with one follower (:func:`fse`,
:func:`follower_feedback_affine`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..exceptions import GameError
from ..games.lqgame import LQGame, QuadraticCost
from .affine import fse_affine, quadratic_lq_approximation
from .ops import Cost, Steps, Xb, at, control_input, is_affine, mm, mT, mul, solve_stack
from .response import follower_gain, follower_value

FloatArray = NDArray[np.float64]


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
    KL, KF, VL, VF = Steps(T), Steps(T), Steps(T + 1, history), Steps(T + 1, history)
    VL_next, VF_next = VL_T, VF_T
    for t in range(T - 1, -1, -1):
        A_t = at(A, t, time_varying)
        BL, BF = at(B_leader, t, time_varying), at(B_follower, t, time_varying)
        KF_t, BtV = follower_gain(BF, belief.R, VF_next)
        EB = BL - control_input(BF, Xb(KF_t, BL))                        # E_t B^L
        VE = VL_next - mm(Xb(VL_next, BF), KF_t)              # V^L_{t+1} E_t
        W = mul(mT(EB), VE)
        KL_t = solve_stack(Xb(W, BL) + leader.R, mul(W, A_t))
        Acl = A_t - control_input(BL, KL_t)
        P = Acl - control_input(BF, mul(KF_t, Acl))                 # (I - B^F K^F_t) Acl
        PVP = mul(mT(P), mul(VL_next, P))
        VL_next = VL.put_sym(t, leader.Q + PVP + mm(mT(KL_t), mm(leader.R, KL_t)))
        VF_next = VF.put_sym(t, follower_value(belief.Q, VF_next, BtV, KF_t, Acl))
        KL[t], KF[t] = KL_t, KF_t
    n, mL, mF = VL_T.shape[-1], B_leader.shape[-1], B_follower.shape[-1]
    return FSESolution(KL.array(empty=(0, mL, n)), KF.array(empty=(0, mF, n)),
                       VL.array(VL_T), VF.array(VF_T))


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
