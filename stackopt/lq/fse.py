r"""The feedback Stackelberg equilibrium (FSE) and the followers' feedback best responses.

Feedback (App. A/C).  The FSE backward recursion with the corrected leader
value recursion :math:`V^L_t = Q^L + P_t^\top V^L_{t+1} P_t + K^{L\top}_t R^L K^L_t`
(the paper prints :math:`K^F`; NOTES.md), and the follower's FB best
response to announced leader gains.

One algorithm with one fast path.  The FSE recursion below is written once,
for k followers with linear and cross terms and time-varying data, as
:func:`stackopt.lq.affine.fse_affine`; this module states it in the paper's
variables and calls it: :func:`fse` (one follower with linear or cross
terms), :func:`follower_feedback_affine` (its best response) and
:func:`feedback_sweep` (k followers, with the sensitivity below).  Its k = 1
case on the paper's costs is also written out here as :func:`fse_sweep`
(and :func:`follower_feedback_sweep` for the response), the measured fast
path: batch axes and per-step dynamics (the Monte Carlo kernel's), and
fewer, smaller products than the general stage formulas (z = (x, u^L, u^F)
blocks): at n = 8, T = 250 ``fse_affine`` takes 1.9 times as long on the
same game, with the same gains to 1e-15 (``benchmarks/bench_fse.py``; the
tests check the agreement).

One leader, followers :math:`j = 1..k`:
:math:`x_{t+1} = A x_t + B^L u^L_t + \sum_j B^j u^j_t`, follower j's cost
:math:`x_T^\top Q^j_T x_T + \sum_t x_t^\top Q^j x_t + u^{j\top}_t R^j u^j_t`
(its own control only; the others' controls act through the shared state).

Feedback.  At stage t the followers see :math:`y = A x_t + B^L u^L_t` and
play :math:`u^j_t = -K^j_t y` simultaneously; follower j's stage problem
:math:`\min u^{j\top} R^j u^j + x_{t+1}^\top V^j_{t+1} x_{t+1}` gives the
stacked stationarity system

.. math::

    H_t K^F_t = \begin{bmatrix} B^{1\top} V^1_{t+1} \\ \vdots \\ B^{k\top} V^k_{t+1}
    \end{bmatrix}, \quad
    (H_t)_{ji} = \delta_{ji} R^j + B^{j\top} V^j_{t+1} B^i,

:math:`K^F_t = [K^1_t; \dots; K^k_t]`; :math:`H_t` singular means a
non-unique stage Nash (refused).  With :math:`E_t = I - \sum_j B^j K^j_t`
the leader's gain and values are those of the two-player FSE,
:math:`K^L_t = (W_t B^L + R^L)^{-1} W_t A`, :math:`W_t = B^{L\top} E_t^\top
V^L_{t+1} E_t`, :math:`P_t = E_t (A - B^L K^L_t)`,
:math:`V^L_t = Q^L + P_t^\top V^L_{t+1} P_t + K^{L\top}_t R^L K^L_t`,
:math:`V^j_t = Q^j + P_t^\top V^j_{t+1} P_t + U^{j\top}_t R^j U^j_t`,
:math:`U^j_t = K^j_t (A - B^L K^L_t)`.

Feedback conditioning.  Nonsingular stage systems do not make the gains
well determined either: with k >= 2 followers the backward map
:math:`(V^L_{t+1}, V^j_{t+1}) \mapsto (V^L_t, V^j_t)` can expand at every
stage while the values stay bounded (no :math:`|A|^{2T}` growth: on the
reported game, three followers, n = 3, :math:`\rho(A) = 3.5`, T = 100, the
values stay below 600 and every :math:`H_t` has reciprocal condition
above 1e-6, yet a relative change 1e-14 of :math:`A` grows by about 1.5 a
stage (:math:`\kappa = 2.7 \cdot 10^{19}`) and moves the gains by O(1) at
stage 0).  Each follower's step is a minimization given the others' gains,
but its value also depends on the others' gains, so the contraction that the
envelope argument gives a
Riccati step (one follower, as in :func:`fse_sweep`, where 600 random
games with :math:`\rho(A)` up to 3.5 and T up to 300 moved their gains by at
most 6e5 times a change of :math:`A`) is lost.  The stage residuals then
hold to rounding on meaningless gains; ``feedback_sweep(tangent=True)``
measures the gains' condition :math:`\kappa` with respect to :math:`A`,
graded by the pipeline as ``followers_sensitivity`` :math:`= \kappa\varepsilon`.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import accumulate
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..exceptions import GameError
from ..games.lqgame import LQGame
from ..games.quadratic import QuadraticCost
from .affine import LQApproximation, NotConvexError, QuadraticModel, fse_affine
from .ops import (
    Cost,
    Steps,
    Xb,
    at,
    control_input,
    is_affine,
    mm,
    mm_fold,
    mT,
    mul,
    solve_stack,
    tB,
)
from .response import not_unique, split_columns

FloatArray = NDArray[np.float64]


# --------------------------------------------------------------------------
# One follower's feedback best response to announced leader gains
# --------------------------------------------------------------------------

def follower_gain(B_follower: FloatArray, R: FloatArray,
                   V: FloatArray) -> tuple[FloatArray, FloatArray]:
    r""":math:`K = (R + B^\top V B)^{-1} B^\top V` and :math:`B^\top V`, for V = V^F_{t+1}."""
    BtV = tB(B_follower, V)
    return solve_stack(R + Xb(BtV, B_follower), BtV), BtV


def follower_value(Q: FloatArray, V: FloatArray, BtV: FloatArray, KF: FloatArray,
                    Acl: FloatArray) -> FloatArray:
    r"""The follower's :math:`V_t = Q + \bar A^\top (V - V B^F K^F_t) \bar A`, unsymmetrized.

    :math:`\bar A = A - B^L K^L_t`.  With :math:`K^F_t` its minimizing gain this
    equals :math:`Q + P_t^\top V P_t + U_t^\top R U_t` of the module docstring
    (:math:`P_t = (I - B^F K^F_t) \bar A`, :math:`U_t = K^F_t \bar A`) at two
    products fewer; :math:`V` is exactly symmetric, so :math:`V B^F = (B^{F\top} V)^\top`.
    """
    inner = V - mm(mT(BtV), KF)
    return np.asarray(Q + mul(np.ascontiguousarray(mT(Acl)), mm_fold(inner, Acl)))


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
    KF, VF = Steps(T), Steps(T + 1, history)
    VF_next = VF_T
    for t in range(T - 1, -1, -1):
        BF = at(B_follower, t, time_varying)
        KF_t, BtV = follower_gain(BF, cost.R, VF_next)
        Acl = at(A, t, time_varying) - control_input(at(B_leader, t, time_varying), K_leader[t])
        VF_next = VF.put_sym(t, follower_value(cost.Q, VF_next, BtV, KF_t, Acl))
        KF[t] = KF_t
    return (KF.array(empty=(0,) + K_leader.shape[1:-2] + (B_follower.shape[-1],
                                                          K_leader.shape[-1])),
            VF.array(VF_T))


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


# --------------------------------------------------------------------------
# The FSE with one follower (batched: also the Monte Carlo kernel's)
# --------------------------------------------------------------------------

def fse_sweep(A: FloatArray, B_leader: FloatArray, B_follower: FloatArray, leader: Cost,
              belief: Cost, T: int, *, time_varying: bool = False,
              history: bool = True) -> FSESolution:
    r"""The FSE recursion of :func:`fse_gains` for stacks of games.

    This is :func:`stackopt.lq.affine.fse_affine`'s recursion at k = 1 on the
    paper's costs, in the paper's variables: the measured fast path of the
    module docstring (1.9 times faster at n = 8, T = 250), with batch axes.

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
        As in :func:`~stackopt.lq.tpbvp.olse_sweep`.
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


def quadratic_lq_approximation(A: FloatArray, B_leader: FloatArray,
                               B_follower: FloatArray | tuple[FloatArray, ...],
                               leader: tuple[FloatArray, ...],
                               follower: tuple[Any, ...],
                               horizon: int) -> LQApproximation:
    r"""The paper's LQ game as an :class:`~stackopt.lq.affine.LQApproximation` around zero.

    Costs :math:`x^\top Q x + u^\top R u + 2 x^\top S u + 2 q^\top x + 2 r^\top u`
    of the own control are :math:`\tfrac12 z^\top H z + g^\top z` with
    :math:`H = 2 [[Q, S], [S^\top, R]]` on the player's blocks and
    :math:`g = 2 (q, r)`; the value matrices (and linear terms) are then twice
    the paper's.

    Parameters
    ----------
    A, B_leader : ndarray
        Time-invariant dynamics.
    B_follower : ndarray or tuple of ndarray
        The follower's input matrix, or a tuple of the k followers' (then
        ``follower`` is a tuple of their cost terms, in the same order).
    leader, follower : tuple of ndarray
        ``(Q, R, Q_terminal)`` of each player, optionally followed by
        ``(S, q, r, q_terminal)`` (:class:`~stackopt.QuadraticCost`'s terms).
    horizon : int

    Returns
    -------
    LQApproximation
        With k followers, their models in
        :math:`z = (x, u^L, u^1, \dots, u^k)` and ``B_follower`` stacked.
    """
    several = isinstance(B_follower, tuple)
    Bs = B_follower if isinstance(B_follower, tuple) else (B_follower,)
    costs = follower if several else (follower,)
    T, n = horizon, A.shape[0]
    sizes = tuple(int(B.shape[1]) for B in Bs)
    mL, mF = B_leader.shape[1], sum(sizes)
    N = n + mL + mF
    cuts = np.cumsum((n + mL, *sizes))

    def model(cost: tuple[FloatArray, ...], own: slice) -> QuadraticModel:
        Q, R, QT = cost[:3]
        H = np.zeros((N, N))
        H[:n, :n] = 2 * Q
        H[own, own] = 2 * R
        g, gT = np.zeros(N), np.zeros(n)
        if len(cost) > 3:
            S, q, r, qT = cost[3:]
            H[:n, own], H[own, :n] = 2 * S, 2 * np.transpose(S)
            g[:n], g[own], gT = 2 * q, 2 * r, 2 * qT
        return QuadraticModel(np.broadcast_to(H, (T, N, N)), np.broadcast_to(g, (T, N)),
                              2 * QT, gT)

    models = tuple(model(cost, slice(int(cuts[j]), int(cuts[j + 1])))
                   for j, cost in enumerate(costs))
    BF = Bs[0] if len(Bs) == 1 else np.hstack(Bs)
    return LQApproximation(np.broadcast_to(A, (T, n, n)), np.broadcast_to(B_leader, (T, n, mL)),
                           np.broadcast_to(BF, (T, n, mF)), np.zeros((T, n)),
                           model(leader, slice(n, n + mL)), models[0],
                           models if several else (), sizes if several else ())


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


# --------------------------------------------------------------------------
# k followers: the FSE and the followers' stage-wise Nash response
# --------------------------------------------------------------------------

class FollowersFSE(NamedTuple):
    r"""FB gains and values with k followers (:func:`feedback_sweep`).

    Attributes
    ----------
    K_leader : ndarray, shape (T, m_L, n)
    K_followers : ndarray, shape (T, sum m_j, n)
        The stacked :math:`K^F_t = [K^1_t; \dots; K^k_t]`,
        :math:`u^j_t = -K^j_t (A x_t + B^L u^L_t)`.
    V_leader : ndarray or None, shape (T+1, n, n)
        None for a given leader (the followers' response only).
    V_followers : ndarray, shape (T+1, k, n, n)
    rcond : float or None
        The smallest reciprocal condition of the stage systems :math:`H_t`
        (one follower: with ``tangent`` only, else None).
    sensitivity : float or None
        With ``tangent``: the gains' relative condition :math:`\kappa` with
        respect to :math:`A` along the probe
        :func:`~stackopt.lq.affine.probe_direction`; None without.
    dK_leader : ndarray or None, shape (T, m_L, n)
        With ``tangent``: the leader gains' derivative along that probe (to
        continue it into the followers' response to them); None without.
    """

    K_leader: FloatArray
    K_followers: FloatArray
    V_leader: FloatArray | None
    V_followers: FloatArray
    rcond: float | None
    sensitivity: float | None = None
    dK_leader: FloatArray | None = None


def feedback_sweep(A: FloatArray, B_leader: FloatArray, Bs: tuple[FloatArray, ...],
                   leader: QuadraticCost, costs: tuple[QuadraticCost, ...], T: int, *,
                   K_leader: FloatArray | None = None, who: str = "believed",
                   tangent: bool = False, dK_leader: FloatArray | None = None
                   ) -> FollowersFSE:
    r"""The FSE with k followers, or (with ``K_leader``) the followers' FB Nash response.

    The recursion of the module docstring is
    :func:`stackopt.lq.affine.fse_affine` on the game written as an
    :class:`~stackopt.lq.affine.LQApproximation` around zero
    (:func:`quadratic_lq_approximation`, values twice the
    paper's, halved here); with ``K_leader`` given the leader's step is
    skipped and its gains are the announced ones.  One follower on the
    paper's costs without ``tangent`` takes the module's fast path
    (:func:`fse_sweep`, or :func:`follower_feedback_sweep` with
    ``K_leader``), the same recursion in fewer products.  With ``tangent`` it also
    carries the gains' derivative along the probe
    :func:`~stackopt.lq.affine.probe_direction` and reports their relative
    condition :math:`\kappa` with respect to :math:`A` (``fse_affine``'s
    Notes): the stage residuals cannot see an expanding backward recursion,
    its condition can.

    Parameters
    ----------
    A, B_leader : ndarray
    Bs : tuple of ndarray
        The followers' input matrices.
    leader : QuadraticCost
        The leader's cost (unused with ``K_leader``).
    costs : tuple of QuadraticCost
        The followers' costs (the believed ones for the FSE, the TRUE ones
        for a response).
    T : int
        Horizon (the length of ``K_leader`` when given).
    K_leader : ndarray, shape (T, m_L, n), optional
        Announced leader gains.
    who : str
        Which followers, for the refusal's message.
    tangent : bool
        Also the sensitivity :math:`\kappa`; default False.
    dK_leader : ndarray, shape (T, m_L, n), optional
        With ``tangent`` and ``K_leader``: the announced gains' derivative
        along the same probe (a plan's ``dK_leader``), so that
        :math:`\kappa` measures the whole chain plan -> response; default
        zero (the response to fixed gains).

    Returns
    -------
    FollowersFSE

    Raises
    ------
    NashNotUnique
        If a stage's stacked stationarity system :math:`H_t` is singular (or
        its numbers are not finite).
    """
    if len(costs) == 1 and not tangent and costs[0].is_plain and (
            K_leader is not None or leader.is_plain):
        # One follower on the paper's costs: the measured fast path (module docstring).
        if K_leader is not None:
            KF, VF = follower_feedback_sweep(A, B_leader, Bs[0], K_leader, costs[0])
            return FollowersFSE(K_leader, KF, None, VF[:, None], None)
        one = fse_sweep(A, B_leader, Bs[0], leader, costs[0], T)
        return FollowersFSE(one.K_leader, one.K_follower, one.V_leader,
                            one.V_follower[:, None], None)
    approx = quadratic_lq_approximation(A, B_leader, tuple(Bs), _cost_terms(leader),
                                        tuple(_cost_terms(cost) for cost in costs), T)
    with np.errstate(all="ignore"):
        try:
            sol = fse_affine(approx, K_leader=K_leader, tangent=tangent, dK_leader=dK_leader)
        except NotConvexError as err:
            if err.who == "leader":
                raise
            # convex costs: a singular stage system, or numbers that overflowed
            raise not_unique(who, f"at stage {err.t} (feedback)",
                             getattr(err, "rcond", float("nan"))) from None
    values = 0.5 * np.stack(sol.S_followers, axis=1)
    return FollowersFSE(sol.K_leader, sol.K_follower, None if K_leader is not None
                        else 0.5 * sol.S_leader, values, sol.rcond, sol.sensitivity,
                        sol.dK_leader)


def split_rows(stacked: FloatArray, sizes: tuple[int, ...], axis: int = -2
               ) -> list[FloatArray]:
    """Split stacked followers' rows (gains (T, sum m_j, n), controls) per follower."""
    return split_columns(stacked, tuple(accumulate(sizes, initial=0)), axis)
