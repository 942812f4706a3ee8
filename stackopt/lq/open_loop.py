r"""The leader's open-loop Stackelberg equilibrium (OLSE): the TPBVP, its sweep and solves.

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

The TPBVP solve (:func:`solve_tpbvp`: the sweep, with a Woodbury step for
low-rank couplings, the sparse fallback) serves k followers too
(:mod:`stackopt.lq.followers`).  Costs with linear or cross terms take the
lifted form of :mod:`stackopt.lq.ops` (:func:`affine_tpbvp`).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import scipy.linalg.lapack
import scipy.sparse
import scipy.sparse.linalg
from numpy.typing import ArrayLike, NDArray

from ..exceptions import GameError
from ..games.lqgame import LQGame, QuadraticCost
from .ops import (
    OL_METHODS,
    ConditioningWarning,
    Cost,
    LiftedCost,
    Steps,
    Xb,
    at,
    blkdiag2,
    control_input,
    coupled,
    inv_R_Bt,
    is_affine,
    lift_cost,
    lift_dynamics,
    mT,
    solve_stack,
    stacked_weights,
    tB,
)
from .response import follower_response_map
from .rollout import prediction_matrices

FloatArray = NDArray[np.float64]

_gesv = scipy.linalg.lapack.get_lapack_funcs("gesv", dtype=np.float64)


#: Relative TPBVP residual above which the O(T) recursion is deemed
#: ill-conditioned and the sparse solve takes over (with a warning).
RECURSION_RTOL = 1e-9
_maximum = np.maximum.reduce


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


def _tpbvp_blocks(game: LQGame, belief: QuadraticCost) -> tuple[FloatArray, ...]:
    """The TPBVP blocks (A_c, S_c, Q_c, P_T) of the module docstring."""
    SL = game.B_leader @ inv_R_Bt(game.leader, game.B_leader)
    SF = game.B_follower @ inv_R_Bt(belief, game.B_follower)
    return (blkdiag2(game.A), coupled(SL, SF), coupled(game.leader.Q, belief.Q),
            coupled(game.leader.Q_terminal, belief.Q_terminal))


def _controls_from_costates(game: LQGame, belief: QuadraticCost,
                            q_next: FloatArray) -> tuple[FloatArray, FloatArray]:
    """u^L_t, u^F_t from q_{t+1} = [lambda; p], for a stack (T, 2n, k)."""
    n = game.n
    KL = inv_R_Bt(game.leader, game.B_leader)
    KF = inv_R_Bt(belief, game.B_follower)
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
    Ac = blkdiag2(np.asarray(A, dtype=float))
    Qc = coupled(leader.Q, belief.Q)
    PT = coupled(leader.Q_terminal, belief.Q_terminal)
    single = not time_varying and all(np.ndim(M) == 2 for M in (
        A, B_leader, B_follower, leader.Q, leader.R, leader.Q_terminal, belief.Q, belief.R,
        belief.Q_terminal))
    lam_gain = -mT(inv_R_Bt(leader, B_leader)) if generator else None   # (..., n, m_L)
    if single:
        Sc = coupled(B_leader @ inv_R_Bt(leader, B_leader),
                      B_follower @ inv_R_Bt(belief, B_follower))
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
        G_t, Ac_t = at(G, t, time_varying), at(Ac, t, time_varying)
        GtP = tB(G_t, P_next)
        inner = Hinv + Xb(GtP, G_t)
        correction = solve_stack(inner, np.matmul(GtP, Ac_t), adjugate=True)
        np.subtract(Ac_t, control_input(G_t, correction), out=out)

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
    AcT = np.ascontiguousarray(mT(Ac))
    shape = np.broadcast_shapes(step.shape, Qc.shape, PT.shape)
    # Without history two alternating slots hold P_{t+1} and P_t.
    P = np.empty((T + 1 if history else 2,) + shape)
    P[T if history else T % 2] = PT
    Sc, solve = step.Sc, step.solve
    if Sc is not None:
        # F_t in Fortran order, preset to the right-hand side A_c: gesv solves in place.
        raw = np.empty((T,) + shape)
        raw[...] = np.ascontiguousarray(mT(Ac))
        F = np.swapaxes(raw, -1, -2)
        eye, MT = np.eye(shape[-1]), np.empty(shape)
    else:
        F = np.empty((T,) + shape)
    buf = np.empty(shape)
    # np.dot: the same BLAS gemm as np.matmul on single matrices, at half the call overhead.
    matmul = np.dot if Sc is not None or len(shape) == 2 else np.matmul
    add, gesv = np.add, _gesv
    n = shape[-1] // 2
    ell = Steps(T) if lam_gain is not None else None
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
            ell[t] = tB(at(lam_gain, t, time_varying), buf[..., :n, :])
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
    QL, RL = stacked_weights(game.leader, T)
    Geff = GF @ G_hat + GL
    L = -np.linalg.solve(Geff.T @ QL @ Geff + RL, Geff.T @ QL @ (H + GF @ H_hat))
    F = G_hat @ L + H_hat
    return OLSEMaps(L.reshape(T, game.m_leader, n), F.reshape(T, game.m_follower, n),
                    "batch", float("nan"))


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
    Sc = coupled(BL @ inv_R_Bt(lead, BL), BF @ inv_R_Bt(foll, BF))
    return (Ac, Sc, coupled(lead.Q, foll.Q), coupled(lead.Q_terminal, foll.Q_terminal)), \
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
    uL = -(inv_R_Bt(lead, BL) @ q[1:, :N]) - lead.G @ z[:-1, :N]
    uF = -(inv_R_Bt(foll, BF) @ q[1:, N:]) - foll.G @ z[:-1, :N]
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
