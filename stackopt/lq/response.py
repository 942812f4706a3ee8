r"""The followers' open-loop (Nash) response to a leader plan, k >= 1 (one follower: k = 1).

One response: :func:`nash_open_loop` (:func:`nash_riccati`, the sweep
below), for one game and any k, with per-step dynamics (the qp backend) and
linear and cross cost terms (in the lifted state, its Notes).  Its k = 1
case in the follower's control space, :func:`follower_riccati` and
:func:`follower_feedforward`, is kept as the fast path for stacks of games,
which the single-game BLAS sweep does not take: the Monte Carlo kernel of
:mod:`stackopt.montecarlo` (``make run``'s study) and the belief search's
objective.

One leader, followers :math:`j = 1..k`:
:math:`x_{t+1} = A x_t + B^L u^L_t + \sum_j B^j u^j_t`, follower j's cost
:math:`x_T^\top Q^j_T x_T + \sum_t x_t^\top Q^j x_t + u^{j\top}_t R^j u^j_t`
(its own control only; the others' controls act through the shared state).
:math:`S_j = B^j (R^j)^{-1} B^{j\top}`.

Open loop, the followers' Nash response to a plan.  Each follower's
conditions (necessary and sufficient: its problem is strictly convex) are
:math:`u^j_t = -(R^j)^{-1} B^{j\top} p^j_{t+1}`,
:math:`p^j_t = Q^j x_t + A^\top p^j_{t+1}`, :math:`p^j_T = Q^j_T x_T`: a
coupled TPBVP.  With the stacked costate :math:`p = [p^1; \dots; p^k]`
swept as :math:`p_t = \Pi_t x_t + s_t` (:math:`\Pi_t` of shape (kn, n), not
symmetric: the open-loop Nash Riccati equation),

.. math::

    M_t = I + \sum_j S_j \Pi^j_{t+1}, \quad
    \Pi^j_t = Q^j + A^\top \Pi^j_{t+1} M_t^{-1} A, \quad \Pi^j_T = Q^j_T, \\
    x_{t+1} = M_t^{-1} (A x_t + d_t - \textstyle\sum_j S_j s^j_{t+1}), \quad
    s^j_t = A^\top \left(\Pi^j_{t+1} M_t^{-1} (d_t - \textstyle\sum_i S_i s^i_{t+1})
            + s^j_{t+1}\right),

with :math:`d_t = B^L u^L_t`, :math:`s_T = 0`.  The sweep is a block
elimination with pivots :math:`M_t`: when they are all invertible the Nash
response is unique for every plan and from every stage.  A singular pivot
:math:`M_t` means that the followers' response to some plan from some state
at stage t is not unique (or does not exist), as for the game restarted
there (a re-planning); such followers are refused with a
:class:`~stackopt.NashNotUnique` error, also when the response from :math:`x_0` alone
happens to be unique.  Well-conditioned pivots do not make the response
well determined, though: the map from the plan to the followers' play can
amplify by :math:`10^{10}` and more (seen with unstable dynamics, and once
with :math:`\rho(A) = 0.5`; the gain is the game's, not the method's: the
sparse KKT solve of :mod:`stackopt.lq.reference` measures the same); the
pipeline measures it (``followers_sensitivity`` in
:func:`stackopt.pipeline.realize.realize_lq`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from ..cache import LRUCache
from ..exceptions import NashNotUnique
from ..games.lqgame import LQGame
from ..games.quadratic import QuadraticCost
from .algebra import NASH_RCOND, blas, lapack
from .ops import (
    Cost,
    Steps,
    Xb,
    at,
    block_diagonal,
    control_input,
    derived,
    lift_cost,
    lift_dynamics,
    mm,
    mm_fold,
    mT,
    mul,
    solve_stack,
    stacked_weights,
    tB,
)
from .rollout import prediction_matrices

FloatArray = NDArray[np.float64]

_MAX = np.maximum.reduce


# --------------------------------------------------------------------------
# Open loop, k = 1 for stacks of games (the fast path): the follower's best
# response with its pivot in the control space
# --------------------------------------------------------------------------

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


def follower_response_map(A: FloatArray, B_leader: FloatArray, B_follower: FloatArray,
                          cost: QuadraticCost, T: int) -> tuple[FloatArray, FloatArray]:
    r"""The affine BR map :math:`b(u^L) = \hat G u^L + \hat H x_0` (paper eq. br_ol_lq).

    .. math::

        \hat G = -(G^{F\top} \bar Q^F G^F + \bar R^F)^{-1} G^{F\top} \bar Q^F G^L,\quad
        \hat H = -(G^{F\top} \bar Q^F G^F + \bar R^F)^{-1} G^{F\top} \bar Q^F H,

    with :math:`H, G^L, G^F` of :func:`~stackopt.lq.rollout.prediction_matrices`,
    :math:`\bar Q^F = \mathrm{blkdiag}(Q^F, \dots, Q^F, Q^F_T)` (T+1 blocks) and
    :math:`\bar R^F = \mathrm{blkdiag}(R^F, \dots, R^F)` (T blocks); the controls
    are stacked in time, :math:`u = [u_0; \dots; u_{T-1}]`.  This is the paper's
    dense formula (the batch cross-check's building block); the same map by
    the :math:`O(T)` recursion is :func:`nash_open_loop` on unit columns.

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


def not_unique(who: str, where: str, rcond: float) -> NashNotUnique:
    """The error refusing followers whose Nash response is not unique (``who``: which ones)."""
    return NashNotUnique(
        f"the {who} followers' Nash response is not unique: their stacked stationarity "
        f"system is singular {where} (reciprocal condition {rcond:.2g} < {NASH_RCOND:g})")


def input_weights(Bs: tuple[FloatArray, ...],
                  costs: tuple[NashCost, ...]) -> tuple[FloatArray, ...]:
    r""":math:`S_j = B^j (R^j)^{-1} B^{j\top}`, one per follower."""
    return tuple(B @ cost.R_inverse @ mT(B) for B, cost in zip(Bs, costs))


# --------------------------------------------------------------------------
# Open loop: the followers' Nash response to a plan
# --------------------------------------------------------------------------

class NashBlocks(NamedTuple):
    r"""The blocks of k followers' OL Nash response (:func:`nash_blocks`).

    With per-step dynamics every block made of :math:`A` or :math:`B^j`
    carries a leading step axis (T, ...), not in Fortran order.

    Attributes
    ----------
    S : ndarray, shape (n, k n)
        :math:`[S_1, \dots, S_k]` (this and ``rhs``, ``Q``, ``Q_terminal``,
        ``AkT`` in Fortran order, the sweep's BLAS operands).
    rhs : ndarray, shape (n, 2n + k n), Fortran order
        :math:`[I, A, S]`: what each pivot :math:`M_t` is solved against.
    Q, Q_terminal : ndarray, shape (k n, n)
        The followers' weights, stacked.
    AkT : ndarray, shape (k n, k n)
        :math:`\mathrm{blkdiag}_j(A^{j\top})`, :math:`I_k \otimes A^\top` without
        cross terms (:func:`nash_open_loop`).
    gains : ndarray, shape (sum m_j, k n)
        :math:`\mathrm{blkdiag}_j((R^j)^{-1} B^{j\top})`: the stacked controls
        are :math:`u_t = -` ``gains`` :math:`p_{t+1}`.
    B, R : ndarray, shapes (k n, sum m_j) and (sum m_j, sum m_j)
        :math:`\mathrm{blkdiag}_j(B^j)`, :math:`\mathrm{blkdiag}_j(R^j)`.
    BF : ndarray, shape (n, sum m_j)
        :math:`[B^1, \dots, B^k]`.
    bounds, costate_bounds : tuple of int
        Follower j's columns ``bounds[j]:bounds[j+1]`` in a stack of controls,
        ``costate_bounds[j]:costate_bounds[j+1]`` in one of costates.
    check_starts : ndarray of int
        Where each follower's block starts in the columns of
        :func:`stackopt.residuals.lq.followers_open_loop_residuals`'s six stacked arrays.
    """

    S: FloatArray
    rhs: FloatArray
    Q: FloatArray
    Q_terminal: FloatArray
    AkT: FloatArray
    gains: FloatArray
    B: FloatArray
    R: FloatArray
    BF: FloatArray
    bounds: tuple[int, ...]
    costate_bounds: tuple[int, ...]
    check_starts: NDArray[np.intp]


class LiftedNashCost(NamedTuple):
    r"""Follower j's weights in the lifted state :math:`\hat x = [x; 1]` (:func:`~.ops.lift_cost`).

    Attributes
    ----------
    Q, R, Q_terminal, G : ndarray
        Those of :class:`~stackopt.lq.ops.LiftedCost`.
    R_inverse : ndarray
        The follower's :math:`R^{-1}` (its cost's own, cached).
    """

    Q: FloatArray
    R: FloatArray
    Q_terminal: FloatArray
    G: FloatArray
    R_inverse: FloatArray


#: A responding follower's weights: its cost, or their lifted form.
NashCost = QuadraticCost | LiftedNashCost


def nash_blocks(A: FloatArray, Bs: tuple[FloatArray, ...], costs: tuple[NashCost, ...], *,
                own: tuple[FloatArray, ...] | None = None) -> NashBlocks:
    """The blocks of the followers' OL Nash response (:class:`NashBlocks`).

    ``A`` is the map of the state, ``own[j]`` the one of follower j's
    costate equation (default ``A`` for every follower; they differ with
    cross terms, :func:`nash_open_loop`).  ``A`` of shape (T, n, n) means
    per-step dynamics (the inputs and ``own`` per step too): the blocks then
    carry the step axis.
    """
    n, k = A.shape[-1], len(costs)
    S = np.concatenate(input_weights(Bs, costs), axis=-1)         # (n, k n)
    bounds = tuple(int(b) for b in np.cumsum([0] + [B.shape[-1] for B in Bs]))
    m = bounds[-1]
    # three (T, sum m_j) arrays (stationarity), then three (T, k n) ones (costates)
    starts = [w + b for w in (0, m, 2 * m) for b in bounds[:-1]]
    starts += [3 * m + w + j * n for w in (0, k * n, 2 * k * n) for j in range(k)]
    # The sweep's BLAS operands, handed over without copies (per step: copied by f2py).
    F = np.asarray if A.ndim == 3 else np.asfortranarray
    return NashBlocks(
        F(S), F(np.concatenate([np.broadcast_to(np.eye(n), A.shape), A, S], axis=-1)),
        F(np.vstack([cost.Q for cost in costs])),
        F(np.vstack([cost.Q_terminal for cost in costs])),
        F(block_diagonal([mT(M) for M in (own or (A,) * k)])),
        block_diagonal([c.R_inverse @ mT(B) for B, c in zip(Bs, costs)]),
        block_diagonal(Bs), block_diagonal([cost.R for cost in costs]),
        np.concatenate(Bs, axis=-1),
        bounds, tuple(j * n for j in range(k + 1)), np.array(starts, dtype=np.intp))


def followers_blocks(game: LQGame, costs: tuple[QuadraticCost, ...],
                     cache: LRUCache[Any] | None = None) -> NashBlocks:
    """:func:`nash_blocks` of ``game``'s followers with these costs, kept in ``cache`` if given."""
    return derived(cache, game, "nash", costs,
                   lambda: nash_blocks(game.A, game.B_followers, costs))[0]


def followers_riccati(game: LQGame, costs: tuple[QuadraticCost, ...],
                      cache: LRUCache[Any] | None = None) -> NashRiccati:
    """:func:`nash_riccati` of ``game``'s followers with these costs, kept in ``cache`` if given.

    It does not depend on the plan nor on :math:`x_0`; its arrays are shared
    by every solve that finds it in ``cache`` (read them, do not write them).
    """
    def make() -> NashRiccati:
        ric = nash_riccati(game.A, game.B_followers, costs, game.horizon,
                           blocks=followers_blocks(game, costs, cache))
        for a in (ric.Pi, ric.Minv, ric.MS, ric.C, ric.HT, *ric.solutions):
            a.flags.writeable = False   # shared by every solve that finds it in the cache
        return ric

    return derived(cache, game, "riccati", costs, make)[0]


@dataclass
class NashRiccati:
    r"""The plan-independent part of the followers' OL Nash response (:func:`nash_riccati`).

    Attributes
    ----------
    Pi : ndarray, shape (T+1, k, n, n)
        :math:`\Pi^j_t` (``Pi[T]`` the terminal weights).
    rcond : float
        The smallest reciprocal condition (1-norm) of the pivots :math:`M_t`.
    worst : int
        The stage of that pivot.
    solutions : list of ndarray
        Stage t's :math:`M_t^{-1} [I, A, S]`, shape (n, 2n + k n), Fortran order.
    Minv, MS : ndarray, shapes (T, n, n) and (T, n, k n)
        :math:`M_t^{-1}` and :math:`M_t^{-1} S`.
    C : ndarray, shape (T, k n, n)
        :math:`C_t = (I_k \otimes A^\top) \Pi_{t+1}`.
    HT : ndarray, shape (T, k n, k n)
        :math:`H_t^\top`, :math:`H_t = I_k \otimes A^\top - C_t M_t^{-1} S` the
        offsets' backward map (:func:`nash_open_loop`).
    blocks : NashBlocks
        The constant blocks the sweep used.
    """

    Pi: FloatArray
    rcond: float
    worst: int
    solutions: list[FloatArray]
    Minv: FloatArray
    MS: FloatArray
    C: FloatArray
    HT: FloatArray
    blocks: NashBlocks

    @property
    def MA(self) -> FloatArray:
        """:math:`M_t^{-1} A`, shape (T, n, n): the closed-loop maps."""
        n = self.Minv.shape[-1]
        return np.array([sol[:, n:2 * n] for sol in self.solutions])


def nash_riccati(A: FloatArray, Bs: tuple[FloatArray, ...], costs: tuple[NashCost, ...],
                 T: int, *, blocks: NashBlocks | None = None) -> NashRiccati:
    r"""The open-loop Nash Riccati sweep of the followers (module docstring).

    Each pivot is solved once against :math:`[I, A, S]` (LAPACK ``gesv``):
    the closed-loop map, the maps the response to a plan needs, and the
    inverse whose norm gives the pivot's exact 1-norm reciprocal condition
    :math:`1 / (\|M_t\|_1 \|M_t^{-1}\|_1)` (all stages in one batched product).
    The products are BLAS ``gemm`` calls on Fortran-ordered operands,
    :math:`M_t = I + S \Pi_{t+1}` and :math:`\Pi_t = Q + C_t M_t^{-1} A` one
    call each (at n = 8 the calls, not the flops, are the cost).

    Parameters
    ----------
    A : ndarray, shape (n, n), or (T, n, n) per step
    Bs : tuple of ndarray
        The followers' input matrices :math:`B^j` (n, m_j), per step with ``A``.
    costs : tuple of QuadraticCost
        The responding followers' costs.
    T : int
        Horizon.
    blocks : NashBlocks, optional
        :func:`nash_blocks` of these followers, when the caller has them
        (:func:`followers_blocks`).

    Returns
    -------
    NashRiccati
    """
    n, k = A.shape[-1], len(costs)
    nb = nash_blocks(A, Bs, costs) if blocks is None else blocks
    Q = nb.Q

    def steps(M: FloatArray) -> list[FloatArray]:
        return list(M) if M.ndim == 3 else [M] * T      # per-step dynamics, or constant

    Ss, rhss, AkTs = steps(nb.S), steps(nb.rhs), steps(nb.AkT)
    # Pi_t stacked as (k n, n); follower j's block moves by its A^{j T} (AkT).
    Pis: list[FloatArray] = [nb.Q_terminal] * (T + 1)
    Ms, Cs, sols = list(rhss), list(rhss), list(rhss)
    singular = []
    eye, gemm, gesv = np.asfortranarray(np.eye(n)), blas("gemm"), lapack("gesv")
    with np.errstate(all="ignore"):
        for t in range(T - 1, -1, -1):
            P_next = Pis[t + 1]
            Mt = gemm(1.0, Ss[t], P_next, 1.0, eye)                  # I + S Pi_{t+1}
            sol, info = gesv(Mt, rhss[t])[2:]
            if info != 0:
                singular.append(t)
            Ct = gemm(1.0, AkTs[t], P_next)
            Pis[t] = gemm(1.0, Ct, sol[:, n:2 * n], 1.0, Q)            # M_t^{-1} A
            Ms[t], Cs[t], sols[t] = Mt, Ct, sol
        # (reshaped: T = 0 has no stages but keeps the stages' shapes)
        X = np.array(sols).reshape(T, n, nb.rhs.shape[-1])
        Minv, MS, C = X[:, :, :n], X[:, :, 2 * n:], np.array(Cs).reshape(T, k * n, n)
        rconds = 1.0 / (_MAX(np.abs(np.array(Ms).reshape(T, n, n)).sum(axis=1), axis=1)
                        * _MAX(np.abs(Minv).sum(axis=1), axis=1))
        HT = mT(nb.AkT) - np.matmul(MS.transpose(0, 2, 1), C.transpose(0, 2, 1))
    rconds[~np.isfinite(rconds)] = 0.0
    rconds[singular] = 0.0
    worst = int(np.argmin(rconds)) if T else 0
    return NashRiccati(np.array(Pis).reshape(T + 1, k, n, n),
                       float(rconds[worst]) if T else float("inf"), worst,
                       sols, Minv, MS, C, HT, nb)


class FollowersPlay(NamedTuple):
    r"""The followers' Nash response to a plan: controls and costates per follower, states.

    Attributes
    ----------
    u : tuple of ndarray
        Follower j's controls, shape (T, m_j) (a property: column blocks of ``u_stacked``).
    x : ndarray, shape (T+1, n)
    p : tuple of ndarray
        Follower j's costates :math:`p^j_t`, shape (T+1, n) (``p[j][0]`` from
        :math:`Q^j x_0 + A^\top p^j_1`; a property, blocks of ``p_stacked``).
    u_stacked : ndarray, shape (T, sum m_j)
        The controls side by side.
    p_stacked : ndarray, shape (T+1, k n)
        The costates side by side.
    blocks : NashBlocks
        The followers' blocks (where each one's columns are).
    """

    x: FloatArray
    u_stacked: FloatArray
    p_stacked: FloatArray
    blocks: NashBlocks

    @property
    def u(self) -> tuple[FloatArray, ...]:
        """Follower j's controls, one array per follower."""
        return tuple(split_columns(self.u_stacked, self.blocks.bounds, _follower_axis(self.x)))

    @property
    def p(self) -> tuple[FloatArray, ...]:
        """Follower j's costates, one array per follower."""
        return tuple(split_columns(self.p_stacked, self.blocks.costate_bounds,
                              _follower_axis(self.x)))


def control_columns(stacked: FloatArray, blocks: NashBlocks) -> list[FloatArray]:
    """Follower j's columns of stacked controls (T, sum m_j), one view per follower."""
    return split_columns(stacked, blocks.bounds, -1)


def _follower_axis(x: FloatArray) -> int:
    """The axis of the followers' stacked columns: -2 with plans as columns, else -1."""
    return -2 if x.ndim == 3 else -1


def nash_open_loop(A: FloatArray, B_leader: FloatArray, Bs: tuple[FloatArray, ...],
                   costs: tuple[QuadraticCost, ...], u_leader: FloatArray, x0: FloatArray, *,
                   riccati: NashRiccati | None = None, who: str = "TRUE") -> FollowersPlay:
    r"""The followers' OL Nash response to a whole announced plan (module docstring), k >= 1.

    One follower is k = 1: its best response (at n = 8, T = 250 in half the
    time of the one-follower recursion it replaces).  Stacks of games take
    the k = 1 path :func:`follower_riccati` and :func:`follower_feedforward`
    (the Monte Carlo kernel).

    With :math:`w_t = M_t^{-1} d_t` and :math:`C_t = (I_k \otimes A^\top) \Pi_{t+1}`
    the offset sweep is :math:`s_t = C_t w_t + H_t s_{t+1}`,
    :math:`H_t = I_k \otimes A^\top - C_t M_t^{-1} S` (of :func:`nash_riccati`;
    the products are batched over the stages, one ``gemm`` a stage is left), then
    :math:`x_{t+1} = M_t^{-1} A x_t + w_t - M_t^{-1} S s_{t+1}`.

    Parameters
    ----------
    A, B_leader : ndarray, shapes (n, n) and (n, m_L)
        Dynamics; per step (T, n, n) and (T, n, m_L) (the qp backend).
    Bs : tuple of ndarray
        The followers' input matrices, per step with ``A``.
    costs : tuple of QuadraticCost
        The responding followers' costs (normally the TRUE ones), linear and
        cross terms included.
    u_leader : ndarray, shape (T, m_L), or (T, m_L, c)
        The plan, or c plans as columns; T is read from it.
    x0 : ndarray, shape (n,), or (n, c) with c plans
    riccati : NashRiccati, optional
        :func:`nash_riccati` of these followers, when the caller has it
        (costs without linear or cross terms; the others are swept afresh).
    who : str
        Which followers, for the refusal's message.

    Returns
    -------
    FollowersPlay
        The unique Nash response, states propagated by the sweep's closed-loop
        map :math:`M_t^{-1} A` (with c plans: one column each, ``u`` of
        shapes (T, m_j, c), ``x`` and ``p`` (T+1, n, c)).

    Notes
    -----
    Linear and cross terms: follower j's stationarity
    :math:`R^j u^j_t + S^{j\top} x_t + r^j + B^{j\top} p^j_{t+1} = 0` makes
    :math:`u^j_t = v^j_t - G^j \hat x_t` in the lifted state
    :math:`\hat x = [x; 1]` (:func:`~stackopt.lq.ops.lift_cost`), so that the state moves by
    :math:`\bar A = \hat A - \sum_j \hat B^j G^j` and follower j's costate
    by its own :math:`A^j = \hat A - \hat B^j G^j` (the others' controls are
    given sequences in its problem): the sweep above with the lifted weights,
    :math:`\bar A` in :math:`[I, \bar A, S]` and
    :math:`\mathrm{blkdiag}_j(A^{j\top})` for :math:`I_k \otimes A^\top`
    (at k = 1 the lifted best response of one follower).  The costates are
    the first n coordinates of the lifted ones.

    Raises
    ------
    NashNotUnique
        If a pivot :math:`M_t` is singular (reciprocal condition below
        :data:`~stackopt.lq.algebra.NASH_RCOND`), with k >= 2 followers.  One follower's problem
        is strictly convex (:math:`R \succ 0`, :math:`Q \succeq 0`): its
        response is unique, and an ill-conditioned pivot (extreme data) only
        costs accuracy, which the callers' KKT residuals grade.
    """
    if any(not cost.is_plain for cost in costs):
        return _lifted_open_loop(A, B_leader, Bs, costs, u_leader, x0, who)
    ric = nash_riccati(A, Bs, costs, u_leader.shape[0]) if riccati is None else riccati
    return _swept_play(ric, B_leader, u_leader, x0, who)


def _lifted_open_loop(A: FloatArray, B_leader: FloatArray, Bs: tuple[FloatArray, ...],
                      costs: tuple[QuadraticCost, ...], u_leader: FloatArray, x0: FloatArray,
                      who: str) -> FollowersPlay:
    """:func:`nash_open_loop` of costs with linear or cross terms (its Notes)."""
    n, k = A.shape[-1], len(costs)
    Ah, BLh, *lifted_inputs = lift_dynamics(A, B_leader, *Bs)
    Bhs = tuple(lifted_inputs)
    weights = tuple(LiftedNashCost(*lift_cost(cost), cost.R_inverse) for cost in costs)
    own = tuple(Ah - B @ w.G for B, w in zip(Bhs, weights))
    A_state = Ah.copy()
    for B, w in zip(Bhs, weights):
        A_state -= B @ w.G
    ric = nash_riccati(A_state, Bhs, weights, u_leader.shape[0],
                       blocks=nash_blocks(A_state, Bhs, weights, own=own))
    x0 = np.asarray(x0, dtype=float)
    play = _swept_play(ric, BLh, u_leader, np.concatenate([x0, np.ones((1,) + x0.shape[1:])]),
                       who)
    G, xh = np.vstack([w.G for w in weights]), play.x
    u = play.u_stacked - (np.matmul(G, xh[:-1]) if xh.ndim == 3 else xh[:-1] @ G.T)
    own_coordinates = [j * (n + 1) + i for j in range(k) for i in range(n)]
    return FollowersPlay(xh[:, :n], u, play.p_stacked[:, own_coordinates],
                         nash_blocks(A, Bs, costs))


def _swept_play(ric: NashRiccati, B_leader: FloatArray, u_leader: FloatArray,
                x0: FloatArray, who: str) -> FollowersPlay:
    """The play of :func:`nash_open_loop` from the followers' sweep ``ric``."""
    T, k, n = u_leader.shape[0], ric.Pi.shape[1], ric.Pi.shape[-1]
    if k > 1 and not ric.rcond >= NASH_RCOND:
        raise not_unique(who, f"at stage {ric.worst} (open loop)", ric.rcond)
    columns = u_leader.ndim == 3        # several plans at once, one per column
    U = u_leader if columns else u_leader[..., None]
    X0 = x0 if columns else x0[:, None]
    c = U.shape[-1]
    nb = ric.blocks
    matmul, gemm, sols = np.matmul, blas("gemm"), ric.solutions
    with np.errstate(all="ignore"):
        # Plans as rows, (T, c, .), so that every stage's operand is a Fortran-ordered
        # view for BLAS gemm (one call a stage): w_t, g_t, s_t, x_t stored transposed.
        wT = matmul(matmul(U.transpose(0, 2, 1), mT(B_leader)),
                    ric.Minv.transpose(0, 2, 1))                   # (M_t^{-1} d_t)^T
        gT = matmul(wT, ric.C.transpose(0, 2, 1))                  # (C_t w_t)^T
        ss = [np.zeros((k * n, c), order="F")] * (T + 1)
        for t in range(T - 1, -1, -1):
            ss[t] = gemm(1.0, ric.HT[t].T, ss[t + 1], 1.0, gT[t].T)
        sT = np.array([st.T for st in ss])
        vT = wT - matmul(sT[1:], ric.MS.transpose(0, 2, 1))      # M_t^{-1} (d_t - S s_{t+1})
        xs = [np.asfortranarray(X0)] * (T + 1)
        for t in range(T):
            xs[t + 1] = gemm(1.0, sols[t][:, n:2 * n], xs[t], 1.0, vT[t].T)
        xT = np.array([xt.T for xt in xs])
        pT = matmul(xT, ric.Pi.reshape(T + 1, k * n, n).transpose(0, 2, 1))
        pT += sT
        uT = matmul(pT[1:], mT(nb.gains))
        np.negative(uT, out=uT)
    if columns:
        return FollowersPlay(xT.transpose(0, 2, 1), uT.transpose(0, 2, 1),
                             pT.transpose(0, 2, 1), nb)
    return FollowersPlay(xT[:, 0], uT[:, 0], pT[:, 0], nb)


def split_columns(stacked: FloatArray, bounds: tuple[int, ...], axis: int) -> list[FloatArray]:
    """The per-follower blocks ``bounds[j]:bounds[j+1]`` of a stack along ``axis`` (views)."""
    lead = (slice(None),) * (stacked.ndim + axis if axis < 0 else axis)
    return [stacked[lead + (slice(a, b),)] for a, b in zip(bounds[:-1], bounds[1:])]
