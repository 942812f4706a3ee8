r"""The residuals of LQ play: the optimality conditions of followers and leader, batched.

The conditions of LQ play in closed-loop form, batched over the stages: the
follower's open-loop stationarity and costate equations
(:func:`follower_open_loop_residuals`), the feedback value and gain
conditions of both players (:func:`feedback_residuals` and the affine
variants), the k followers' Nash conditions
(:func:`followers_open_loop_residuals`, :func:`followers_feedback_residuals`),
a realized play checked and costed in one product (:class:`PlayCheck`) and
the dynamics (:func:`dynamics_residual`); each scaled by
:func:`~stackopt.residuals.relative`, as :data:`~stackopt.residuals.RESIDUALS`
records.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from ..games.lqgame import LQGame
from ..games.quadratic import QuadraticCost
from ..lq.fse import FSESolution
from ..lq.rollout import closed_loop
from . import FloatArray, relative

_TINY = float(np.finfo(float).tiny)

_MAX = np.maximum.reduce


def follower_open_loop_residuals(A: FloatArray, B_follower: FloatArray, cost: QuadraticCost,
                                 x: FloatArray, u_follower: FloatArray,
                                 costate: FloatArray) -> dict[str, float]:
    r"""The OL follower's KKT conditions (strictly convex: they certify its BR).

    .. math::

        R u_t + S^\top x_t + r + B^\top p_{t+1} = 0 \ (t = 0..T-1), \\
        p_t = Q x_t + S u_t + q + A^\top p_{t+1} \ (t = 1..T-1), \quad
        p_T = Q_T x_T + q_T

    (:math:`S, q, r, q_T` the cost's linear and cross terms, zero for the paper's costs).

    Parameters
    ----------
    A, B_follower : ndarray
        Dynamics, shapes (n, n) and (n, m_F).
    cost : QuadraticCost
        The follower cost checked (the TRUE one).
    x : ndarray, shape (T+1, n)
    u_follower : ndarray, shape (T, m_F)
    costate : ndarray, shape (T+1, n)
        :math:`p_t` (``costate[0]`` is not used).

    Returns
    -------
    dict
        ``follower_stationarity`` and ``follower_costate``, each
        :func:`~stackopt.residuals.relative`.
    """
    Ru = u_follower @ cost.R.T
    Bp = costate[1:] @ B_follower
    # Q x_t + A' p_{t+1} for t = 1..T-1, and Q_T x_T as the row t = T (p_{T+1} = 0)
    rhs = np.empty_like(costate[1:])
    np.matmul(x[1:-1], cost.Q.T, out=rhs[:-1])
    Ap = costate[2:] @ A
    rhs[:-1] += Ap
    rhs[-1] = cost.Q_terminal @ x[-1]
    if cost.is_plain:
        return {"follower_stationarity": relative(Ru + Bp, Ru, Bp),
                "follower_costate": relative(costate[1:] - rhs, costate[1:], rhs)}
    Sx = x[:-1] @ cost.S + cost.r
    Su = np.vstack([u_follower[1:] @ cost.S.T + cost.q, cost.q_terminal[None]])
    rhs += Su
    return {"follower_stationarity": relative(Ru + Sx + Bp, Ru, Sx, Bp),
            "follower_costate": relative(costate[1:] - rhs, costate[1:], rhs, Su)}


class _Equations:
    r"""The relative residuals of several equations, from one buffer in one pass.

    Each equation gets two blocks of one flat buffer (:meth:`equation`): one
    for its error, one for its terms, stacked along the first axis.  After
    they are written, :meth:`residuals` takes one in-place :math:`|\cdot|`
    and one ``maximum.reduceat`` over all blocks and forms every equation's
    :func:`~stackopt.residuals.relative` from the two maxima: the same numbers as
    :func:`~stackopt.residuals.relative`
    per equation, where on the small arrays of one game the reductions per
    array cost more than the arithmetic.

    Parameters
    ----------
    size : int
        Floats all the blocks take (see :func:`_feedback_size`).
    """

    def __init__(self, size: int) -> None:
        self._buffer = np.empty(size)
        self._used = 0
        self._starts: list[int] = []
        self._names: list[str] = []

    def equation(self, name: str, error_shape: tuple[int, ...],
                 terms_shape: tuple[int, ...]) -> tuple[FloatArray, FloatArray]:
        """The blocks to write equation ``name``'s error and its stacked terms into.

        Neither may be empty (an LQ game has T, n, m >= 1): reduceat would read
        the next block's first entry as an empty block's maximum.
        """
        start = self._used
        middle = start + math.prod(error_shape)
        end = middle + math.prod(terms_shape)
        buffer = self._buffer
        self._starts += (start, middle)
        self._used = end
        self._names.append(name)
        # a buffer too small makes the slice short, which reshape refuses
        return buffer[start:middle].reshape(error_shape), buffer[middle:end].reshape(terms_shape)

    def residuals(self) -> dict[str, float]:
        """Every equation's :func:`~.relative` (``inf`` if anything is non-finite)."""
        used = self._buffer[:self._used]
        np.abs(used, out=used)
        maxima = np.maximum.reduceat(used, self._starts).tolist()
        out = {}
        for name, error, scale in zip(self._names, maxima[::2], maxima[1::2]):
            finite = math.isfinite(error) and math.isfinite(scale)
            out[name] = error / max(scale, _TINY) if finite else math.inf
        return out


def _feedback_size(T: int, n: int, m: int) -> int:
    """Floats one player's FB conditions take in :class:`_Equations` (m its inputs)."""
    return 3 * T * m * n + (4 * T + 3) * n * n


def _value_conditions(eqs: _Equations, name: str, V: FloatArray, cost: QuadraticCost,
                      P: FloatArray, G: FloatArray) -> None:
    r"""The value recursion of a player under played gains, as equation ``name``.

    :math:`V_t = Q + P_t^\top V_{t+1} P_t + G_t^\top R G_t`, :math:`V_T = Q_T`;
    ``G`` is the player's own gain (:math:`U_t` for the follower, :math:`K^L_t`
    for the leader).  Its terms: :math:`V`, :math:`Q`, :math:`P^\top V P`,
    :math:`G^\top R G`.
    """
    T, n = P.shape[0], P.shape[-1]
    error, terms = eqs.equation(name, (T + 1, n, n), (3 * T + 2, n, n))
    PVP, GRG = terms[:T], terms[T:2 * T]
    np.matmul(P.swapaxes(1, 2), np.matmul(V[1:], P), out=PVP)
    np.matmul(G.swapaxes(1, 2), np.matmul(cost.R, G), out=GRG)
    terms[2 * T:-1] = V
    terms[-1] = cost.Q
    stages = error[:T]
    np.subtract(V[:-1], PVP, out=stages)
    stages -= GRG
    stages -= cost.Q
    np.subtract(V[-1], cost.Q_terminal, out=error[T])


def _follower_conditions(eqs: _Equations, B_follower: FloatArray, cost: QuadraticCost,
                         K_follower: FloatArray, V: FloatArray,
                         maps: tuple[FloatArray, FloatArray]) -> None:
    """The equations of :func:`follower_feedback_residuals`, into ``eqs``."""
    T, m, n = K_follower.shape
    error, terms = eqs.equation("follower_stationarity", (T, m, n), (2 * T, m, n))
    BtV, MK = terms[:T], terms[T:]
    np.matmul(B_follower.T, V[1:], out=BtV)
    np.matmul(cost.R + np.matmul(BtV, B_follower), K_follower, out=MK)
    np.subtract(MK, BtV, out=error)
    P, U = maps
    _value_conditions(eqs, "follower_value", V, cost, P, U)


def _leader_conditions(eqs: _Equations, game: LQGame, K_leader: FloatArray,
                       B_follower: FloatArray, K_follower: FloatArray, V: FloatArray,
                       P: FloatArray) -> None:
    """The equations of :func:`leader_feedback_residuals`, into ``eqs``."""
    A, BL, L = game.A, game.B_leader, game.leader
    T, m, n = K_leader.shape
    # W_t = y^T V E with y = E B^L, in products of m x n blocks: W = y^T V - (y^T V B^F) K^F
    y = BL - np.matmul(B_follower, np.matmul(K_follower, BL))
    yV = np.matmul(y.swapaxes(1, 2), V[1:])
    W = yV - np.matmul(np.matmul(yV, B_follower), K_follower)
    error, terms = eqs.equation("leader_stationarity", (T, m, n), (2 * T, m, n))
    lhs, WA = terms[:T], terms[T:]
    np.matmul(np.matmul(W, BL) + L.R, K_leader, out=lhs)
    np.matmul(W, A, out=WA)
    np.subtract(lhs, WA, out=error)
    _value_conditions(eqs, "leader_value", V, L, P, K_leader)


def feedback_residuals(game: LQGame, K_leader: FloatArray, *,
                       leader: tuple[FloatArray, FloatArray, FloatArray] | None = None,
                       follower: tuple[QuadraticCost, FloatArray, FloatArray,
                                       tuple[FloatArray, FloatArray]] | None = None
                       ) -> dict[str, float]:
    r"""Both players' FB conditions in one pass (one buffer, one reduction).

    The equations and numbers of :func:`leader_feedback_residuals` and
    :func:`follower_feedback_residuals`, each scaled as by :func:`~stackopt.residuals.relative`.

    Parameters
    ----------
    game : LQGame
    K_leader : ndarray, shape (T, m_L, n)
    leader : tuple, optional
        ``(K_believed, V_leader, P_believed)``: the believed follower's gains,
        the leader's value matrices and the closed loop :math:`P_t` of the two
        (:func:`~stackopt.lq.rollout.closed_loop`).
    follower : tuple, optional
        ``(cost, K_follower, V_follower, (P, U))``: the follower cost checked,
        its gains and values, and their closed loop.

    Returns
    -------
    dict
        The residuals of the players given.
    """
    T, _, n = K_leader.shape
    size = _feedback_size(T, n, game.m_leader) if leader else 0
    if follower:
        size += _feedback_size(T, n, game.m_follower)
    eqs = _Equations(size)
    if leader:
        K_believed, V_leader, P_believed = leader
        _leader_conditions(eqs, game, K_leader, game.B_follower, K_believed, V_leader,
                           P_believed)
    if follower:
        cost, K_follower, V_follower, maps = follower
        _follower_conditions(eqs, game.B_follower, cost, K_follower, V_follower, maps)
    return eqs.residuals()


def follower_feedback_residuals(game: LQGame, cost: QuadraticCost, K_leader: FloatArray,
                                K_follower: FloatArray, V: FloatArray,
                                maps: tuple[FloatArray, FloatArray] | None = None
                                ) -> dict[str, float]:
    r"""The FB follower's optimality (its dynamic-programming equations) under given gains.

    .. math::

        (R + B^{F\top} V_{t+1} B^F) K^F_t = B^{F\top} V_{t+1}, \quad
        V_t = Q + P_t^\top V_{t+1} P_t + U_t^\top R U_t, \quad V_T = Q_T,

    with :math:`P_t, U_t` of the played gains.  The first is the stage-wise
    minimization of the follower's cost-to-go (strictly convex), the second
    says :math:`V` is that cost-to-go: together they certify the gains as its
    best response to ``K_leader``.

    Parameters
    ----------
    game : LQGame
        The dynamics.
    cost : QuadraticCost
        The follower cost checked.
    K_leader, K_follower : ndarray, shapes (T, m_L, n) and (T, m_F, n)
    V : ndarray, shape (T+1, n, n)
    maps : tuple of ndarray, optional
        :func:`~stackopt.lq.rollout.closed_loop` of the gains, when the caller has it.

    Returns
    -------
    dict
        ``follower_stationarity`` and ``follower_value``, each
        :func:`~stackopt.residuals.relative`.
    """
    if maps is None:
        maps = closed_loop(game.A, game.B_leader, game.B_follower, K_leader, K_follower)
    return feedback_residuals(game, K_leader, follower=(cost, K_follower, V, maps))


def leader_feedback_residuals(game: LQGame, K_leader: FloatArray, K_follower: FloatArray,
                              V: FloatArray,
                              maps: tuple[FloatArray, FloatArray] | None = None, *,
                              B_follower: FloatArray | None = None) -> dict[str, float]:
    r"""The FSE leader's conditions against the believed follower's gains.

    .. math::

        (W_t B^L + R^L) K^L_t = W_t A, \quad W_t = B^{L\top} E_t^\top V^L_{t+1} E_t,
        \quad E_t = I - B^F K^F_t, \\
        V^L_t = Q^L + P_t^\top V^L_{t+1} P_t + K^{L\top}_t R^L K^L_t, \quad V^L_T = Q^L_T.

    Parameters
    ----------
    game : LQGame
    K_leader : ndarray, shape (T, m_L, n)
    K_follower : ndarray, shape (T, m_F, n)
        The BELIEVED follower's gains (the ones the leader optimized against).
    V : ndarray, shape (T+1, n, n)
        The leader's value matrices.
    maps : tuple of ndarray, optional
        :func:`~stackopt.lq.rollout.closed_loop` of the gains, when the caller has it.
    B_follower : ndarray, shape (n, sum m_j), optional
        With k followers: their stacked input matrices :math:`[B^1, \dots, B^k]`
        (``K_follower`` then stacks their gains, :math:`E_t = I - \sum_j B^j K^j_t`);
        default ``game.B_follower``.

    Returns
    -------
    dict
        ``leader_stationarity`` and ``leader_value``, each :func:`~stackopt.residuals.relative`.
    """
    BF = game.B_follower if B_follower is None else B_follower
    P, _ = maps if maps is not None else closed_loop(game.A, game.B_leader, BF, K_leader,
                                                       K_follower)
    T, m, n = K_leader.shape
    eqs = _Equations(_feedback_size(T, n, m))
    _leader_conditions(eqs, game, K_leader, BF, K_follower, V, P)
    return eqs.residuals()


def _affine_loop(game: LQGame, sol: FSESolution
                 ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    r"""Closed loop of affine FB policies: :math:`x_{t+1} = P_t x_t + c_t`.

    The follower's control is :math:`u^F_t = \bar u_t - U_t x_t`; returns ``(P, c, U, ubar)``.
    """
    A, BL, BF = game.A, game.B_leader, game.B_follower
    KL, KF = sol.K_leader, sol.K_follower
    kL, kF, D = sol.k_leader, sol.k_follower, sol.D_follower
    assert kL is not None and kF is not None and D is not None
    pre = A - np.matmul(BL, KL)
    U = np.matmul(KF, pre) + D
    ubar = kF - np.einsum("tmn,tn->tm", KF, kL @ BL.T)
    return pre - np.matmul(BF, U), kL @ BL.T + ubar @ BF.T, U, ubar


def _affine_value_residual(V: FloatArray, s: FloatArray, cost: QuadraticCost, P: FloatArray,
                           c: FloatArray, G: FloatArray, g: FloatArray) -> float:
    r"""The value recursion of a player whose own control is :math:`u_t = g_t - G_t x_t`.

    .. math::

        V_t = Q + G_t^\top R G_t - S G_t - G_t^\top S^\top + P_t^\top V_{t+1} P_t, \quad
        V_T = Q_T, \\
        s_t = q + S g_t - G_t^\top (R g_t + r) + P_t^\top (V_{t+1} c_t + s_{t+1}), \quad
        s_T = q_T,

    the quadratic and linear parts of the cost-to-go :math:`x^\top V x + 2 s^\top x`
    under :math:`x_{t+1} = P_t x_t + c_t`.
    """
    GT = np.swapaxes(G, 1, 2)
    SG = np.matmul(cost.S, G)
    PVP = np.matmul(np.swapaxes(P, 1, 2), np.matmul(V[1:], P))
    GRG = np.matmul(GT, np.matmul(cost.R, G))
    V_error = V[:-1] - cost.Q - GRG + SG + np.swapaxes(SG, 1, 2) - PVP
    own = np.einsum("tmn,tm->tn", G, g @ cost.R.T + cost.r)
    ahead = np.einsum("tnk,tn->tk", P, np.einsum("tij,tj->ti", V[1:], c) + s[1:])
    Sg = g @ cost.S.T
    s_error = s[:-1] - cost.q - Sg + own - ahead
    return max(relative(np.concatenate([V_error.ravel(), (V[-1] - cost.Q_terminal).ravel()]),
                        V, cost.Q, GRG, SG, PVP),
               relative(np.concatenate([s_error.ravel(), s[-1] - cost.q_terminal]),
                        s, cost.q, Sg, own, ahead))


def follower_feedback_residuals_affine(game: LQGame, cost: QuadraticCost,
                                       sol: FSESolution) -> dict[str, float]:
    r"""The FB follower's DP equations with linear and cross terms, under affine policies.

    With :math:`M_t = R + B^{F\top} V_{t+1} B^F`, the stage minimization over
    :math:`u^F` for every :math:`(x, u^L)` holds iff

    .. math::

        M_t K^F_t = B^{F\top} V_{t+1}, \quad M_t D^F_t = S^\top, \quad
        M_t k^F_t = -(r + B^{F\top} s_{t+1}),

    and the values are the cost-to-go (``_affine_value_residual``).

    Returns
    -------
    dict
        ``follower_stationarity`` and ``follower_value``, each
        :func:`~stackopt.residuals.relative`.
    """
    V, s = sol.V_follower, sol.s_follower
    KF, kF, D = sol.K_follower, sol.k_follower, sol.D_follower
    assert s is not None and kF is not None and D is not None
    BF = game.B_follower
    BtV = np.matmul(BF.T, V[1:])
    M = cost.R + np.matmul(BtV, BF)
    MK, MD = np.matmul(M, KF), np.matmul(M, D)
    Mk = np.einsum("tij,tj->ti", M, kF)
    Bs = s[1:] @ BF
    P, c, U, ubar = _affine_loop(game, sol)
    stat = max(relative(MK - BtV, MK, BtV), relative(MD - cost.S.T, MD, cost.S),
               relative(Mk + cost.r + Bs, Mk, cost.r, Bs))
    return {"follower_stationarity": stat,
            "follower_value": _affine_value_residual(V, s, cost, P, c, U, ubar)}


def leader_feedback_residuals_affine(game: LQGame, sol: FSESolution
                                     ) -> dict[str, float]:
    r"""The FSE leader's conditions with linear and cross terms, against the believed follower.

    With :math:`E_t = I - B^F K^F_t`, :math:`w_t = E_t B^L`,
    :math:`\bar A_t = E_t A - B^F D^F_t`, :math:`N_t = R^L + w_t^\top V^L_{t+1} w_t`:

    .. math::

        N_t K^L_t = S^{L\top} + w_t^\top V^L_{t+1} \bar A_t, \quad
        N_t k^L_t = -(r^L + w_t^\top (V^L_{t+1} B^F k^F_t + s^L_{t+1})),

    and the leader's values are its cost-to-go (``_affine_value_residual``).

    Returns
    -------
    dict
        ``leader_stationarity`` and ``leader_value``, each :func:`~stackopt.residuals.relative`.
    """
    A, BL, BF, L = game.A, game.B_leader, game.B_follower, game.leader
    V, s = sol.V_leader, sol.s_leader
    KL, kL, KF, kF, D = sol.K_leader, sol.k_leader, sol.K_follower, sol.k_follower, \
        sol.D_follower
    assert s is not None and kL is not None and kF is not None and D is not None
    E = np.eye(game.n) - np.matmul(BF, KF)
    w = np.matmul(E, BL)
    wT = np.swapaxes(w, 1, 2)
    wV = np.matmul(wT, V[1:])
    N = L.R + np.matmul(wV, w)
    NK = np.matmul(N, KL)
    target = np.matmul(wV, np.matmul(E, A) - np.matmul(BF, D))
    Nk = np.einsum("tij,tj->ti", N, kL)
    ahead = np.einsum("tmn,tn->tm", wT, np.einsum("tij,tj->ti", V[1:], kF @ BF.T) + s[1:])
    stat = max(relative(NK - L.S.T - target, NK, L.S, target),
               relative(Nk + L.r + ahead, Nk, L.r, ahead))
    P, c, _, _ = _affine_loop(game, sol)
    return {"leader_stationarity": stat,
            "leader_value": _affine_value_residual(V, s, L, P, c, KL, kL)}


class PlayCheck:
    r"""A realized play of an LQGame checked and costed in one product (costs without terms).

    The rows :math:`y_t = [u^L_t;\ x_t;\ x_t;\ u^F_t;\ x_{t+1};\ p_{t+1};\ p_t]`
    (:math:`t = 0..T-1`; the costates only for an open-loop check) times
    one matrix :math:`M` of the game give, per stage, the terms and the
    errors of the equations :func:`dynamics_residual` and
    :func:`follower_open_loop_residuals` check (with the TRUE follower cost):

    .. math::

        y_t^\top M = \big[R^L u^L_t,\ Q^L x_t,\ Q^F x_t,\ R^F u^F_t,\
        f_t,\ x_{t+1} - f_t,\ x_{t+1} \mid B^{F\top} p_{t+1},\
        R^F u^F_t + B^{F\top} p_{t+1},\ Q^F x_t + A^\top p_{t+1},\
        p_t - Q^F x_t - A^\top p_{t+1},\ p_{t+1}\big]

    with :math:`f_t = A x_t + B^L u^L_t + B^F u^F_t`.  The stage costs are
    the products of the first blocks of :math:`y_t` and :math:`y_t^\top M`,
    the costate equations hold from :math:`t = 1`, and the terminal terms
    (:math:`x_T^\top Q_T x_T`, :math:`p_T = Q^F_T x_T`) come from one product
    with :math:`x_T`.  The residuals are those equations with their terms
    and the scaling of :func:`~stackopt.residuals.relative`; one product instead of a few dozen
    small ones is what keeps the pipeline's cost near the recursion's on
    short horizons.

    Parameters
    ----------
    game : LQGame
        One follower, costs without linear or cross terms.
    costate : bool
        Whether the check has the follower's open-loop KKT conditions
        (else: the dynamics and the costs only, for a feedback play).
    """

    def __init__(self, game: LQGame, costate: bool) -> None:
        A, BL, BF, L, F = game.A, game.B_leader, game.B_follower, game.leader, game.follower
        n, mL, mF = game.n, game.m_leader, game.m_follower
        sizes = [mL, n, n, mF, n] + ([n, n] if costate else [])
        rows = np.cumsum([0] + sizes)                # uL, x, x, uF, x_next, p_next, p
        widths = [mL, n, n, mF, n, n, n] + ([mF, mF, n, n, n] if costate else [])
        cols = np.cumsum([0] + widths)
        M = np.zeros((rows[-1], cols[-1]))

        def put(row: int, col: int, block: FloatArray) -> None:
            M[rows[row]:rows[row + 1], cols[col]:cols[col + 1]] += block

        put(0, 0, L.R.T)
        put(1, 1, L.Q.T)
        put(2, 2, F.Q.T)
        put(3, 3, F.R.T)
        for row, block in ((1, A.T), (0, BL.T), (3, BF.T)):    # f_t, and x_{t+1} - f_t
            put(row, 4, block)
            put(row, 5, -block)
        put(4, 5, np.eye(n))
        put(4, 6, np.eye(n))            # x_{t+1} itself: a term of the dynamics
        if costate:
            put(5, 7, BF)
            put(3, 8, F.R.T)
            put(5, 8, BF)
            put(2, 9, F.Q.T)
            put(5, 9, A)
            put(6, 10, np.eye(n))
            put(2, 10, -F.Q.T)
            put(5, 10, -A)
            put(5, 11, np.eye(n))       # p_{t+1} itself: a term of the costate equations
        self.M = M
        self.cols = cols.tolist()
        self.starts = cols[:-1]
        self.terminal = np.hstack([L.Q_terminal.T, F.Q_terminal.T])
        self.costate = costate
        self.n = n
        self.costed = mL + 2 * n + mF               # the cost blocks: the leader's, the follower's
        self.players = np.array([0, mL + n])        # where each player's cost blocks start

    def __call__(self, x: FloatArray, u_leader: FloatArray, u_follower: FloatArray,
                 costate: FloatArray | None = None
                 ) -> tuple[dict[str, float], tuple[float, float]]:
        """The residuals of the dynamics (and of the follower's KKT conditions), the costs.

        Parameters
        ----------
        x : ndarray, shape (T+1, n)
        u_leader, u_follower : ndarray, shapes (T, m_L) and (T, m_F)
        costate : ndarray, shape (T+1, n), optional
            The TRUE follower's :math:`p_t` (``costate[0]`` is not used);
            required by an open-loop check.

        Returns
        -------
        residuals : dict
            ``dynamics``; open loop also ``follower_stationarity`` and
            ``follower_costate``.
        costs : tuple of float
            :math:`(J^L, J^F)` of the play.
        """
        c, n = self.cols, self.n
        xs = x[:-1]
        parts = [u_leader, xs, xs, u_follower, x[1:]]
        if self.costate:
            assert costate is not None
            parts += [costate[1:], costate[:-1]]
        Y = np.concatenate(parts, axis=1)
        W = Y @ self.M
        if self.costate:
            # the costate equations hold from t = 1: row 0 of theirs is not an equation
            W[0, c[9]:c[11]] = 0.0
        # the maxima of |.| over the stages, block by block
        whole = np.maximum.reduceat(_MAX(np.abs(W), axis=0), self.starts).tolist()
        xT, k = x[-1], self.costed
        ends = xT @ self.terminal                   # Q^L_T x_T, then Q^F_T x_T
        # each player's stage costs (its blocks of y_t times y_t' M), then x_T' Q_T x_T
        stage = np.add.reduceat((Y[:, :k] * W[:, :k]).sum(axis=0), self.players)
        a, b = (stage + ends.reshape(2, n) @ xT).tolist()
        costs = (a, b)
        checks = {"dynamics": _ratio((whole[5],), (whole[6], whole[4]))}
        if self.costate:
            assert costate is not None
            # and p_T = Q^F_T x_T apart
            end_rhs = [abs(v) for v in ends[n:].tolist()]
            end_error = [abs(p - v) for p, v in zip(costate[-1].tolist(), ends[n:].tolist())]
            checks["follower_stationarity"] = _ratio((whole[8],), (whole[3], whole[7]))
            checks["follower_costate"] = _ratio([whole[10]] + end_error,
                                                [whole[11], whole[9]] + end_rhs)
        return checks, costs


def play_check(game: LQGame, costate: bool) -> PlayCheck | _SeparateChecks:
    """The game's :class:`PlayCheck` (built once per game and kind), or the separate checks.

    Costs with linear or cross terms are checked by :func:`follower_open_loop_residuals`
    and :func:`dynamics_residual` and costed by the game's cost methods
    (``_SeparateChecks``).
    """
    if not (game.leader.is_plain and game.follower.is_plain):
        return _SeparateChecks(game, costate)
    # An LQGame is immutable: its checks are kept with it (and go with it).
    checks = game.__dict__.setdefault("_play_checks", {})
    check = checks.get(costate)
    if check is None:
        check = checks[costate] = PlayCheck(game, costate)
    return check


class _SeparateChecks:
    """The checks of :class:`PlayCheck` by the separate functions (any costs)."""

    def __init__(self, game: LQGame, costate: bool) -> None:
        self.game, self.costate = game, costate

    def __call__(self, x: FloatArray, u_leader: FloatArray, u_follower: FloatArray,
                 costate: FloatArray | None = None) -> tuple[dict[str, float], None]:
        game = self.game
        checks: dict[str, float] = {}
        if self.costate:
            assert costate is not None
            checks = follower_open_loop_residuals(game.A, game.B_follower, game.follower, x,
                                                  u_follower, costate)
        checks["dynamics"] = dynamics_residual(game.A, game.B_leader, game.B_follower, x,
                                               u_leader, u_follower)
        return checks, None


def _ratio(errors: Sequence[float], terms: Sequence[float]) -> float:
    """:func:`~.relative` from the maxima of an equation's error and of its terms."""
    if not all(map(math.isfinite, errors)) or not all(map(math.isfinite, terms)):
        return float("inf")
    return max(errors) / max(max(terms), _TINY)


def dynamics_residual(A: FloatArray, B_leader: FloatArray, B_follower: FloatArray,
                      x: FloatArray, u_leader: FloatArray, u_follower: FloatArray) -> float:
    r"""Relative residual of :math:`x_{t+1} = A_t x_t + B^L_t u^L_t + B^F_t u^F_t`.

    Its terms are the two sides, :math:`x_{t+1}` and
    :math:`A_t x_t + B^L_t u^L_t + B^F_t u^F_t`.

    Parameters
    ----------
    A, B_leader, B_follower : ndarray
        Time-invariant (2-D) or per-step (T, rows, cols) matrices.
    x : ndarray, shape (T+1, n)
    u_leader, u_follower : ndarray, shapes (T, m_L) and (T, m_F)

    Returns
    -------
    float
        :func:`~stackopt.residuals.relative` of the equation over all stages.
    """
    def times(M: FloatArray, v: FloatArray) -> FloatArray:
        return np.einsum("tij,tj->ti", M, v) if M.ndim == 3 else v @ M.T

    Ax = times(A, x[:-1])
    drive = times(B_leader, u_leader)
    drive += times(B_follower, u_follower)
    rhs = Ax
    rhs += drive
    return relative(x[1:] - rhs, x[1:], rhs)



def followers_feedback_residuals(game: LQGame, costs: tuple[QuadraticCost, ...],
                                 K_followers: FloatArray, V: FloatArray,
                                 maps: tuple[FloatArray, FloatArray]) -> dict[str, float]:
    r"""Every follower's FB optimality against the others' gains (their stage-wise Nash).

    .. math::

        (R^j + B^{j\top} V^j_{t+1} B^j) K^j_t
            = B^{j\top} V^j_{t+1} \Big(I - \sum_{i \ne j} B^i K^i_t\Big), \quad
        V^j_t = Q^j + P_t^\top V^j_{t+1} P_t + U^{j\top}_t R^j U^j_t, \quad V^j_T = Q^j_T:

    follower j's stage-wise minimization given the others' gains (strictly
    convex) and its cost-to-go under the played gains.  Together, for every
    j, they certify the gains as a stage-wise Nash response.

    Parameters
    ----------
    game : LQGame
        With a sequence of followers.
    costs : tuple of QuadraticCost
        The followers' costs checked (the TRUE ones).
    K_followers : ndarray, shape (T, sum m_j, n)
        The stacked gains.
    V : ndarray, shape (T+1, k, n, n)
        The followers' value matrices.
    maps : tuple of ndarray
        :func:`~stackopt.lq.rollout.closed_loop` with the stacked input matrices.

    Returns
    -------
    dict
        ``follower[j]_stationarity`` and ``follower[j]_value`` for every j.
    """
    from ..lq.fse import split_rows

    Bs, n = game.B_followers, game.n
    BF = np.hstack(Bs)
    E = np.eye(n) - np.matmul(BF, K_followers)            # I - sum_i B^i K^i_t
    P, U = maps
    T = K_followers.shape[0]
    eqs = _Equations(sum(_feedback_size(T, n, m) for m in game.m_followers))
    for j, (B, cost, K, Uj) in enumerate(zip(Bs, costs, split_rows(K_followers, game.m_followers),
                                              split_rows(U, game.m_followers))):
        m = B.shape[1]
        error, terms = eqs.equation(f"follower[{j}]_stationarity", (T, m, n), (2 * T, m, n))
        lhs, rhs = terms[:T], terms[T:]
        BtV = np.matmul(B.T, V[1:, j])
        np.matmul(cost.R + np.matmul(BtV, B), K, out=lhs)
        np.matmul(BtV, E + np.matmul(B, K), out=rhs)      # the others' part of E only
        np.subtract(lhs, rhs, out=error)
        _value_conditions(eqs, f"follower[{j}]_value", V[:, j], cost, P, Uj)
    return eqs.residuals()


def followers_open_loop_residuals(blocks: Any, x: FloatArray, u: FloatArray,
                                  p: FloatArray) -> dict[str, float]:
    r"""Every follower's OL KKT residuals at a play, from stacked controls and costates.

    Follower j's conditions of :func:`follower_open_loop_residuals` (its cost
    plain, as every cost of a game with several followers):

    .. math::

        R^j u^j_t + B^{j\top} p^j_{t+1} = 0, \quad
        p^j_t = Q^j x_t + A^\top p^j_{t+1} \ (t = 1..T-1), \quad p^j_T = Q^j_T x_T,

    all followers in one product each (the block-diagonal weights of
    :class:`~stackopt.lq.response.NashBlocks`), each follower scaled on its
    own as by :func:`~stackopt.residuals.relative`.

    Parameters
    ----------
    blocks : NashBlocks
        The checked (TRUE) followers' blocks.
    x : ndarray, shape (T+1, n)
    u : ndarray, shape (T, sum m_j)
        The followers' controls side by side.
    p : ndarray, shape (T+1, k n)
        Their costates side by side (``p[0]`` is not used).

    Returns
    -------
    dict
        ``follower[j]_stationarity`` and ``follower[j]_costate`` for every j.
    """
    Ru = u @ blocks.R.T
    Bp = p[1:] @ blocks.B
    # Q x_t + A' p_{t+1} for t = 1..T-1, and Q_T x_T as the row t = T (p_{T+1} = 0)
    rhs = np.empty_like(p[1:])
    np.matmul(x[1:-1], blocks.Q.T, out=rhs[:-1])
    rhs[:-1] += p[2:] @ blocks.AkT.T
    rhs[-1] = blocks.Q_terminal @ x[-1]
    # one reduction for all: the columns' maxima, then each follower's block of each array
    peaks = np.maximum.reduceat(_MAX(np.abs(np.concatenate(
        [Ru + Bp, Ru, Bp, p[1:] - rhs, p[1:], rhs], axis=1)), axis=0), blocks.check_starts)
    k = len(blocks.bounds) - 1
    peaks = peaks.reshape(2, 3, k)                     # (condition, error or term, follower)
    worst = peaks[:, 0]
    scale = _MAX(peaks[:, 1:], axis=1)                 # NaN-propagating, as relative() is
    ratio = worst / np.maximum(scale, _TINY)
    ratio[~(np.isfinite(worst) & np.isfinite(scale))] = np.inf
    out: dict[str, float] = {}
    for j, (stat, cost) in enumerate(ratio.T.tolist()):
        out[f"follower[{j}]_stationarity"] = stat
        out[f"follower[{j}]_costate"] = cost
    return out



__all__ = ["PlayCheck", "dynamics_residual", "feedback_residuals",
           "follower_feedback_residuals", "follower_feedback_residuals_affine",
           "follower_open_loop_residuals", "followers_feedback_residuals",
           "followers_open_loop_residuals", "leader_feedback_residuals",
           "leader_feedback_residuals_affine", "play_check"]
