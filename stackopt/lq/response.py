r"""The single follower's best responses to a leader plan (open loop) or policy (feedback).

Open loop: the follower's Riccati recursion and feedforward, its play and
its response as a linear map of the plan.  Feedback: the follower's
backward recursion given announced leader gains.  With k followers in
Nash among themselves see :mod:`stackopt.lq.nash`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..exceptions import GameError
from ..games.lqgame import LQGame, QuadraticCost
from .ops import (
    Cost,
    Steps,
    Xb,
    at,
    control_input,
    lift_cost,
    lift_dynamics,
    mm,
    mm_fold,
    mT,
    mul,
    solve_stack,
    stack_items,
    stacked_weights,
    tB,
)
from .rollout import prediction_matrices

FloatArray = NDArray[np.float64]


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
    P, K, M, Acl = Steps(T + 1), Steps(T), Steps(T), Steps(T)
    P_next = P_T
    for t in range(T - 1, -1, -1):
        A_t, B_t = at(A, t, time_varying), at(B_follower, t, time_varying)
        BtP = tB(B_t, P_next)
        M_t = cost.R + Xb(BtP, B_t)
        K_t = solve_stack(M_t, mul(BtP, A_t))
        Acl_t = A_t - control_input(B_t, K_t)
        P_next = P.put_sym(t, cost.Q + mul(mul(mT(A_t), P_next), Acl_t))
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
    kappa, N = Steps(T), Steps(T + 1)
    N_next: FloatArray | None = None
    for t in range(T - 1, -1, -1):
        Om = mm(Xb(riccati.P[t + 1], at(B_leader, t, time_varying)), U[t])
        if N_next is not None:
            Om = Om + (N_next if generator is None else mm_fold(N_next, generator[t]))
        kappa[t] = solve_stack(riccati.M[t], tB(at(B_follower, t, time_varying), Om))
        N_next = mul(mT(riccati.A_cl[t]), Om)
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
        us.append(-mul(ric.K[t], xs[t]) - kappa[t])
        xs.append(mul(at(A, t, time_varying), xs[t])
                  + control_input(at(B_leader, t, time_varying), U[t])
                  + control_input(at(B_follower, t, time_varying), us[t]))
    x = stack_items(xs)
    u = stack_items(us) if us else np.zeros((0,) + kappa.shape[1:])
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
    Qbar, Rbar = stacked_weights(cost, T)
    lhs = GF.T @ Qbar @ GF + Rbar
    sol = -np.linalg.solve(lhs, GF.T @ Qbar @ np.hstack([GL, H]))
    return sol[:, :GL.shape[1]], sol[:, GL.shape[1]:]


# --------------------------------------------------------------------------
# Feedback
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
