r"""LQ numerics with k followers in Nash among themselves: OLSE, FSE, the followers' responses.

One leader, followers :math:`j = 1..k`:
:math:`x_{t+1} = A x_t + B^L u^L_t + \sum_j B^j u^j_t`, follower j's cost
:math:`x_T^\top Q^j_T x_T + \sum_t x_t^\top Q^j x_t + u^{j\top}_t R^j u^j_t`
(its own control only; the others' controls act through the shared state).
:math:`S_j = B^j (R^j)^{-1} B^{j\top}`.  The single follower's numbers stay
in :mod:`stackopt.lq.core` (the two-player game keeps its code path); these
are the same constructions with the followers stacked.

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
:func:`stackopt.pipeline.realize.realize_lq_followers`).

Open loop, the OLSE.  The leader's conditions against the followers' costate
equations give the TPBVP of :mod:`stackopt.lq.core` on
:math:`z = [x; \mu^1; \dots; \mu^k]`, :math:`q = [\lambda; p^1; \dots; p^k]`
(:math:`\mu^j` the leader's multiplier on follower j's costate equation,
:math:`\mu^j_0 = 0`), with "arrow" blocks of size (k+1)n:

.. math::

    A_c = \mathrm{blkdiag}(A, \dots, A), \quad
    S_c = \begin{bmatrix} S_L & S_1 & \cdots & S_k \\ S_1 & 0 \\ \vdots & & \ddots \\
          S_k & & & 0 \end{bmatrix}, \quad
    Q_c = \begin{bmatrix} Q^L & Q^1 & \cdots & Q^k \\ Q^1 & 0 \\ \vdots & & \ddots \\
          Q^k & & & 0 \end{bmatrix},

:math:`P_T` as :math:`Q_c` with the terminal weights; it is solved by
:func:`stackopt.lq.core.solve_tpbvp` (the same sweep, same sparse fallback).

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
Riccati step (one follower, as in :mod:`stackopt.lq.core`, where 600 random
games with :math:`\rho(A)` up to 3.5 and T up to 300 moved their gains by at
most 6e5 times a change of :math:`A`) is lost.  The stage residuals then
hold to rounding on meaningless gains; ``feedback_sweep(tangent=True)``
measures the gains' condition :math:`\kappa` with respect to :math:`A`,
graded by the pipeline as ``followers_sensitivity`` :math:`= \kappa\varepsilon`.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple, TypeVar

import numpy as np
import scipy.linalg
import scipy.linalg.blas
import scipy.linalg.lapack
from numpy.typing import NDArray

from ..cache import LRUCache
from ..exceptions import NashNotUnique
from ..games.lqgame import LQGame, QuadraticCost
from .algebra import NASH_RCOND, LUFactor, factor_with_rcond
from .core import RECURSION_RTOL, ConditioningWarning, solve_tpbvp, tpbvp_residual

FloatArray = NDArray[np.float64]

_MAX = np.maximum.reduce


_gesv = scipy.linalg.lapack.get_lapack_funcs(("gesv",), dtype=np.float64)[0]
_gemm = scipy.linalg.blas.get_blas_funcs("gemm", dtype=np.float64)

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


def not_unique(who: str, where: str, rcond: float) -> NashNotUnique:
    """The error refusing followers whose Nash response is not unique (``who``: which ones)."""
    return NashNotUnique(
        f"the {who} followers' Nash response is not unique: their stacked stationarity "
        f"system is singular {where} (reciprocal condition {rcond:.2g} < {NASH_RCOND:g})")


def input_weights(Bs: tuple[FloatArray, ...],
                  costs: tuple[QuadraticCost, ...]) -> tuple[FloatArray, ...]:
    r""":math:`S_j = B^j (R^j)^{-1} B^{j\top}`, one per follower."""
    return tuple(B @ cost.R_inverse @ B.T for B, cost in zip(Bs, costs))


# --------------------------------------------------------------------------
# Open loop: the followers' Nash response to a plan
# --------------------------------------------------------------------------

class NashBlocks(NamedTuple):
    r"""The constant blocks of k followers' OL Nash response (:func:`nash_blocks`).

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
        :math:`I_k \otimes A^\top`.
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
        :func:`stackopt.residuals.followers_open_loop_residuals`'s six stacked arrays.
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


def nash_blocks(A: FloatArray, Bs: tuple[FloatArray, ...],
                costs: tuple[QuadraticCost, ...]) -> NashBlocks:
    """The constant blocks of the followers' OL Nash response (:class:`NashBlocks`)."""
    n, k = A.shape[0], len(costs)
    S = np.hstack(input_weights(Bs, costs))                      # (n, k n)
    bounds = tuple(int(b) for b in np.cumsum([0] + [B.shape[1] for B in Bs]))
    m = bounds[-1]
    # three (T, sum m_j) arrays (stationarity), then three (T, k n) ones (costates)
    starts = [w + b for w in (0, m, 2 * m) for b in bounds[:-1]]
    starts += [3 * m + w + j * n for w in (0, k * n, 2 * k * n) for j in range(k)]
    F = np.asfortranarray   # the sweep's BLAS operands, handed over without copies
    return NashBlocks(
        F(S), F(np.hstack([np.eye(n), A, S])),
        F(np.vstack([cost.Q for cost in costs])),
        F(np.vstack([cost.Q_terminal for cost in costs])),
        F(_blocks_diagonal(A.T, k)),
        _block_diagonal([c.R_inverse @ B.T for B, c in zip(Bs, costs)]),
        _block_diagonal(list(Bs)), _block_diagonal([cost.R for cost in costs]), np.hstack(Bs),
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


def _block_diagonal(blocks: list[FloatArray]) -> FloatArray:
    r""":math:`\mathrm{blkdiag}` of (possibly rectangular) blocks.

    (scipy.linalg.block_diag's array-API dispatch costs 60 us at these sizes.)
    """
    rows, cols = (np.cumsum([0] + [M.shape[axis] for M in blocks]) for axis in (0, 1))
    out = np.zeros((rows[-1], cols[-1]))
    for M, r, c in zip(blocks, rows, cols):
        out[r:r + M.shape[0], c:c + M.shape[1]] = M
    return out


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


def nash_riccati(A: FloatArray, Bs: tuple[FloatArray, ...], costs: tuple[QuadraticCost, ...],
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
    A : ndarray, shape (n, n)
    Bs : tuple of ndarray
        The followers' input matrices :math:`B^j` (n, m_j).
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
    n, k = A.shape[0], len(costs)
    nb = nash_blocks(A, Bs, costs) if blocks is None else blocks
    S, rhs, Q, AkT = nb.S, nb.rhs, nb.Q, nb.AkT
    # Pi_t stacked as (k n, n); A^T acts on every follower's block: I_k (x) A^T.
    Pis: list[FloatArray] = [nb.Q_terminal] * (T + 1)
    Ms, Cs, sols = [rhs] * T, [rhs] * T, [rhs] * T
    singular = []
    eye, gemm, gesv = np.asfortranarray(np.eye(n)), _gemm, _gesv
    with np.errstate(all="ignore"):
        for t in range(T - 1, -1, -1):
            P_next = Pis[t + 1]
            Mt = gemm(1.0, S, P_next, 1.0, eye)                      # I + S Pi_{t+1}
            sol, info = gesv(Mt, rhs)[2:]
            if info != 0:
                singular.append(t)
            Ct = gemm(1.0, AkT, P_next)
            Pis[t] = gemm(1.0, Ct, sol[:, n:2 * n], 1.0, Q)            # M_t^{-1} A
            Ms[t], Cs[t], sols[t] = Mt, Ct, sol
        X = np.array(sols)
        Minv, MS, C = X[:, :, :n], X[:, :, 2 * n:], np.array(Cs)
        rconds = 1.0 / (_MAX(np.abs(np.array(Ms)).sum(axis=1), axis=1)
                        * _MAX(np.abs(Minv).sum(axis=1), axis=1))
        HT = nb.AkT.T - np.matmul(MS.transpose(0, 2, 1), C.transpose(0, 2, 1))
    rconds[~np.isfinite(rconds)] = 0.0
    rconds[singular] = 0.0
    worst = int(np.argmin(rconds))
    return NashRiccati(np.array(Pis).reshape(T + 1, k, n, n), float(rconds[worst]), worst,
                       sols, Minv, MS, C, HT, nb)


def _blocks_diagonal(M: FloatArray, count: int) -> FloatArray:
    r""":math:`I_{count} \otimes M` (np.kron's general product costs more at these sizes)."""
    r, c = M.shape
    out = np.zeros((count * r, count * c))
    for i in range(count):
        out[i * r:(i + 1) * r, i * c:(i + 1) * c] = M
    return out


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
        return tuple(_columns(self.u_stacked, self.blocks.bounds, _follower_axis(self.x)))

    @property
    def p(self) -> tuple[FloatArray, ...]:
        """Follower j's costates, one array per follower."""
        return tuple(_columns(self.p_stacked, self.blocks.costate_bounds,
                              _follower_axis(self.x)))


def control_columns(stacked: FloatArray, blocks: NashBlocks) -> list[FloatArray]:
    """Follower j's columns of stacked controls (T, sum m_j), one view per follower."""
    return _columns(stacked, blocks.bounds, -1)


def _follower_axis(x: FloatArray) -> int:
    """The axis of the followers' stacked columns: -2 with plans as columns, else -1."""
    return -2 if x.ndim == 3 else -1


def nash_open_loop(A: FloatArray, B_leader: FloatArray, Bs: tuple[FloatArray, ...],
                   costs: tuple[QuadraticCost, ...], u_leader: FloatArray, x0: FloatArray, *,
                   riccati: NashRiccati | None = None, who: str = "TRUE") -> FollowersPlay:
    r"""The followers' OL Nash response to a whole announced plan (module docstring).

    With :math:`w_t = M_t^{-1} d_t` and :math:`C_t = (I_k \otimes A^\top) \Pi_{t+1}`
    the offset sweep is :math:`s_t = C_t w_t + H_t s_{t+1}`,
    :math:`H_t = I_k \otimes A^\top - C_t M_t^{-1} S` (of :func:`nash_riccati`;
    the products are batched over the stages, one ``gemm`` a stage is left), then
    :math:`x_{t+1} = M_t^{-1} A x_t + w_t - M_t^{-1} S s_{t+1}`.

    Parameters
    ----------
    A, B_leader : ndarray, shapes (n, n) and (n, m_L)
    Bs : tuple of ndarray
        The followers' input matrices.
    costs : tuple of QuadraticCost
        The responding followers' costs (normally the TRUE ones).
    u_leader : ndarray, shape (T, m_L), or (T, m_L, c)
        The plan, or c plans as columns; T is read from it.
    x0 : ndarray, shape (n,), or (n, c) with c plans
    riccati : NashRiccati, optional
        :func:`nash_riccati` of these followers, when the caller has it.
    who : str
        Which followers, for the refusal's message.

    Returns
    -------
    FollowersPlay
        The unique Nash response, states propagated by the sweep's closed-loop
        map :math:`M_t^{-1} A` (with c plans: one column each, ``u`` of
        shapes (T, m_j, c), ``x`` and ``p`` (T+1, n, c)).

    Raises
    ------
    NashNotUnique
        If a pivot :math:`M_t` is singular (reciprocal condition below
        :data:`NASH_RCOND`).
    """
    T, n, k = u_leader.shape[0], A.shape[0], len(costs)
    ric = nash_riccati(A, Bs, costs, T) if riccati is None else riccati
    if not ric.rcond >= NASH_RCOND:
        raise not_unique(who, f"at stage {ric.worst} (open loop)", ric.rcond)
    columns = u_leader.ndim == 3        # several plans at once, one per column
    U = u_leader if columns else u_leader[..., None]
    X0 = x0 if columns else x0[:, None]
    c = U.shape[-1]
    nb = ric.blocks
    matmul, gemm, sols = np.matmul, _gemm, ric.solutions
    with np.errstate(all="ignore"):
        # Plans as rows, (T, c, .), so that every stage's operand is a Fortran-ordered
        # view for BLAS gemm (one call a stage): w_t, g_t, s_t, x_t stored transposed.
        wT = matmul(matmul(U.transpose(0, 2, 1), B_leader.T),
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
        uT = matmul(pT[1:], nb.gains.T)
        np.negative(uT, out=uT)
    if columns:
        return FollowersPlay(xT.transpose(0, 2, 1), uT.transpose(0, 2, 1),
                             pT.transpose(0, 2, 1), nb)
    return FollowersPlay(xT[:, 0], uT[:, 0], pT[:, 0], nb)


def _columns(stacked: FloatArray, bounds: tuple[int, ...], axis: int) -> list[FloatArray]:
    """The per-follower blocks ``bounds[j]:bounds[j+1]`` of a stack along ``axis`` (views)."""
    lead = (slice(None),) * (stacked.ndim + axis if axis < 0 else axis)
    return [stacked[lead + (slice(a, b),)] for a, b in zip(bounds[:-1], bounds[1:])]


# --------------------------------------------------------------------------
# Open loop: the leader's OLSE against k followers
# --------------------------------------------------------------------------

def _arrow(first: FloatArray, others: tuple[FloatArray, ...]) -> FloatArray:
    """The (k+1)n block matrix with ``first`` at (0, 0), ``others[j]`` at (0, j+1) and (j+1, 0)."""
    n, k = first.shape[0], len(others)
    out = np.zeros(((k + 1) * n, (k + 1) * n))
    out[:n, :n] = first
    for j, M in enumerate(others):
        out[:n, (j + 1) * n:(j + 2) * n] = M
        out[(j + 1) * n:(j + 2) * n, :n] = M
    return out


def olse_blocks(game: LQGame, beliefs: tuple[QuadraticCost, ...]) -> tuple[FloatArray, ...]:
    r"""The k-follower TPBVP blocks :math:`(A_c, S_c, Q_c, P_T)` of the module docstring."""
    k = len(beliefs)
    L = game.leader
    SL = game.B_leader @ L.R_inverse @ game.B_leader.T
    Ac = _blocks_diagonal(game.A, k + 1)
    return (Ac, _arrow(SL, input_weights(game.B_followers, beliefs)),
            _arrow(L.Q, tuple(b.Q for b in beliefs)),
            _arrow(L.Q_terminal, tuple(b.Q_terminal for b in beliefs)))


def olse_low_rank(game: LQGame, beliefs: tuple[QuadraticCost, ...]
                  ) -> tuple[FloatArray, FloatArray]:
    r"""The factors :math:`(G, H^{-1})` of :math:`S_c = G H G^\top` (rank m_L + 2 sum m_j).

    :math:`G` has the columns :math:`[B^L; 0]`, :math:`[B^j; 0]` (follower j
    acting on the state) and :math:`B^j` in block j+1 (on :math:`\mu^j`);
    :math:`H` pairs the last two with :math:`(R^j)^{-1}`, so that
    :math:`H^{-1} = \mathrm{blkdiag}(R^L, [[0, D], [D, 0]])`,
    :math:`D = \mathrm{blkdiag}_j(R^j)`.
    """
    n, k, mL = game.n, len(beliefs), game.m_leader
    Bs = game.B_followers
    bounds = np.cumsum([0] + [B.shape[1] for B in Bs])
    m = int(bounds[-1])
    G = np.zeros(((k + 1) * n, mL + 2 * m))
    G[:n, :mL] = game.B_leader
    Hinv = np.zeros((mL + 2 * m, mL + 2 * m))
    Hinv[:mL, :mL] = game.leader.R
    for j, (B, b) in enumerate(zip(Bs, beliefs)):
        acts = slice(mL + bounds[j], mL + bounds[j + 1])           # on the state
        own = slice(mL + m + bounds[j], mL + m + bounds[j + 1])     # on mu^j
        G[:n, acts] = B
        G[(j + 1) * n:(j + 2) * n, own] = B
        Hinv[acts, own] = b.R
        Hinv[own, acts] = b.R
    return G, Hinv


class FollowersOLSE(NamedTuple):
    """The k-follower OLSE from one initial state (:func:`olse`).

    Attributes
    ----------
    u_leader : ndarray, shape (T, m_L)
    x : ndarray, shape (T+1, n)
        The anticipated states.
    u_stacked : ndarray, shape (T, sum m_j)
        The believed followers' controls side by side.
    costate_stacked : ndarray, shape (T+1, k n)
        Their costates side by side.
    residual : float
        Relative TPBVP residual.
    method : str
        ``"recursion"`` or ``"sparse"``.
    riccati : NashRiccati
        The believed followers' sweep (its ``rcond`` their smallest pivot condition).
    u_followers, costates : tuple of ndarray
        Properties: the believed followers' controls (T, m_j) and costates
        (T+1, n), one array per follower.
    """

    u_leader: FloatArray
    x: FloatArray
    u_stacked: FloatArray
    costate_stacked: FloatArray
    residual: float
    method: str
    riccati: NashRiccati

    @property
    def u_followers(self) -> tuple[FloatArray, ...]:
        """Follower j's anticipated controls, one array per follower."""
        return tuple(_columns(self.u_stacked, self.riccati.blocks.bounds, -1))

    @property
    def costates(self) -> tuple[FloatArray, ...]:
        """Follower j's anticipated costates, one array per follower."""
        return tuple(_columns(self.costate_stacked, self.riccati.blocks.costate_bounds, -1))


def olse(game: LQGame, x0: FloatArray, beliefs: tuple[QuadraticCost, ...], *,
         method: str = "recursion", cache: LRUCache[Any] | None = None) -> FollowersOLSE:
    r"""The leader's OLSE against the (believed) followers' Nash response, from ``x0``.

    The TPBVP of the module docstring, by :func:`stackopt.lq.core.solve_tpbvp`;
    :math:`u^L_t = -(R^L)^{-1} B^{L\top} \lambda_{t+1}`,
    :math:`u^j_t = -(R^j)^{-1} B^{j\top} p^j_{t+1}`.  Everything that does
    not depend on :math:`x_0` is computed at the game's first solve against
    these beliefs and kept in ``cache`` (:func:`derived`): the believed
    followers' sweep (:func:`followers_riccati`) and the TPBVP's solution
    from :math:`Z_0 = [I_n; 0]` (the TPBVP is linear in :math:`x_0`, see
    :func:`stackopt.lq.core.olse_maps`); a solve applies them to ``x0`` and
    checks the TPBVP residual at that solution.

    Parameters
    ----------
    game : LQGame
        Its followers' costs are ignored: the leader plans against ``beliefs``.
    x0 : ndarray, shape (n,)
    beliefs : tuple of QuadraticCost
        One (checked) model per follower.
    method : {"recursion", "sparse"}
    cache : LRUCache, optional
        The backend instance's cache (default: nothing kept).

    Returns
    -------
    FollowersOLSE

    Raises
    ------
    NashNotUnique
        If the believed followers' Nash response is not unique (their stacked
        system singular): the leader's problem is then not defined.

    Warns
    -----
    ConditioningWarning
        When the sweep falls back to the sparse solve.
    """
    n = game.n
    ric = followers_riccati(game, beliefs, cache)
    if not ric.rcond >= NASH_RCOND:
        raise not_unique("believed", f"at stage {ric.worst} (open loop)", ric.rcond)
    maps, kept = derived(cache, game, f"olse:{method}", beliefs,
                         lambda: _olse_maps(game, beliefs, method))
    if maps.method != method and kept:      # the first solve's sweep warned itself
        warnings.warn("OLSE recursion is ill-conditioned for this game and beliefs (relative "
                      f"TPBVP residual > {RECURSION_RTOL:g}); the sparse solve is used",
                      ConditioningWarning, stacklevel=2)
    z, q = maps.z @ x0, maps.q @ x0
    residual = (tpbvp_residual(maps.blocks, z[..., None], q[..., None])
                if np.isfinite(q).all() else float("inf"))
    uL = -(q[1:, :n] @ maps.lead_gain.T)
    uF = -(q[1:, n:] @ ric.blocks.gains.T)
    costate = q[:, n:]
    return FollowersOLSE(uL, z[:, :n], uF, costate, residual, maps.method, ric)


class _OLSEMaps(NamedTuple):
    r"""The k-follower OLSE's TPBVP solved from :math:`Z_0 = [I_n; 0]` (:func:`_olse_maps`).

    The TPBVP is linear in :math:`x_0`: its solution from any :math:`x_0` is
    ``z @ x0``, ``q @ x0``.
    """

    blocks: tuple[FloatArray, ...]
    lead_gain: FloatArray
    z: FloatArray
    q: FloatArray
    method: str


def _olse_maps(game: LQGame, beliefs: tuple[QuadraticCost, ...], method: str) -> _OLSEMaps:
    """The OLSE's TPBVP maps for ``game`` against ``beliefs`` (the sweep, or the sparse solve)."""
    n, k, T = game.n, len(beliefs), game.horizon
    blocks = olse_blocks(game, beliefs)
    Z0 = np.zeros(((k + 1) * n, n))
    Z0[:n] = np.eye(n)
    z, q, _, used = solve_tpbvp(blocks, T, Z0, method, low_rank=olse_low_rank(game, beliefs))
    for a in (z, q):
        a.flags.writeable = False   # shared by every solve of the game
    return _OLSEMaps(blocks, game.leader.R_inverse @ game.B_leader.T, z, q, used)


# --------------------------------------------------------------------------
# Feedback: the FSE and the followers' stage-wise Nash response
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
    rcond : float
        The smallest reciprocal condition of the stage systems :math:`H_t`.
    sensitivity : float or None
        With ``tangent``: the gains' relative condition :math:`\kappa` with
        respect to :math:`A` along the probe :func:`probe_direction`
        (:func:`feedback_sweep`); None without.
    dK_leader : ndarray or None, shape (T, m_L, n)
        With ``tangent``: the leader gains' derivative along that probe (to
        continue it into the followers' response to them); None without.
    """

    K_leader: FloatArray
    K_followers: FloatArray
    V_leader: FloatArray | None
    V_followers: FloatArray
    rcond: float
    sensitivity: float | None = None
    dK_leader: FloatArray | None = None


def feedback_sweep(A: FloatArray, B_leader: FloatArray, Bs: tuple[FloatArray, ...],
                   leader: QuadraticCost, costs: tuple[QuadraticCost, ...], T: int, *,
                   K_leader: FloatArray | None = None, who: str = "believed",
                   tangent: bool = False, dK_leader: FloatArray | None = None
                   ) -> FollowersFSE:
    r"""The FSE with k followers, or (with ``K_leader``) the followers' FB Nash response.

    The backward recursion of the module docstring; with ``K_leader`` given
    the leader's step is skipped and its gains are the announced ones.

    With ``tangent`` the recursion's derivative along the relative probe
    :math:`\dot A = A \circ \Delta` (:func:`probe_direction`) is carried
    with it (forward mode, reusing each stage's factorizations):

    .. math::

        H_t \dot K^F_t = \dot G_t - \dot H_t K^F_t, \quad
        \dot G_t = [B^{j\top} \dot V^j_{t+1}]_j, \ \dot H_t = \dot G_t B^F, \quad
        \dot E_t = -B^F \dot K^F_t, \\
        (W_t B^L + R^L) \dot K^L_t = \dot W_t (A - B^L K^L_t) + W_t \dot A, \quad
        \dot V_t = \mathrm{sym}_2(\dot P_t^\top V_{t+1} P_t) + P_t^\top \dot V_{t+1} P_t
                   + \mathrm{sym}_2(\dot U_t^\top R U_t),

    :math:`\mathrm{sym}_2(X) = X + X^\top`, :math:`\dot V_T = 0`, and

    .. math::

        \kappa = \max\left(\frac{\max|\dot K^L|}{\max|K^L|},
                  \frac{\max|\dot K^F|}{\max|K^F|}\right) \Big/
                  \frac{\max|\dot A|}{\max|A|},

    the relative change of the gains (all stages) per relative change of
    :math:`A`: a rounding error :math:`\varepsilon` in the data or in any
    stage moves the gains by about :math:`\kappa \varepsilon`.  The
    stage systems can all be well conditioned while :math:`\kappa` is
    :math:`10^{100}`: with k >= 2 followers the backward map
    :math:`V_{t+1} \mapsto V_t` of the coupled values is not a
    contraction (the followers' feedback Nash is not a minimization of one
    value, so the envelope argument that makes a Riccati step contract does
    not hold), and on some unstable games it expands at every stage, with
    bounded values: the computed gains then solve the stage equations to
    rounding and mean nothing.  The cost is one more pass of products per
    stage.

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
        Also the sensitivity :math:`\kappa` (above); default False.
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
        If a stage's stacked stationarity system :math:`H_t` is singular.
    """
    n, k = A.shape[0], len(costs)
    BF = np.hstack(Bs)
    sizes = [B.shape[1] for B in Bs]
    offsets = np.cumsum([0] + sizes)
    mL = B_leader.shape[1]
    given = K_leader is not None
    KL = np.empty((T, mL, n)) if K_leader is None else np.asarray(K_leader, dtype=float)
    KF = np.empty((T, int(offsets[-1]), n))
    VF = np.empty((T + 1, k, n, n))
    VL = None if given else np.empty((T + 1, n, n))
    for j, cost in enumerate(costs):
        VF[T, j] = cost.Q_terminal
    if VL is not None:
        VL[T] = leader.Q_terminal
    Rblock = _control_weights(costs)
    eye = np.eye(n)
    rcond = 1.0
    if tangent:     # the derivatives along the probe; values' start at V_T: zero
        dA = A * probe_direction(A.shape)
        dKL = (np.zeros_like(KL) if dK_leader is None or not given
               else np.asarray(dK_leader, dtype=float))
        dKF = np.empty_like(KF)
        dVL, dVF = np.zeros((n, n)), np.zeros((k, n, n))
    with np.errstate(all="ignore"):
        for t in range(T - 1, -1, -1):
            lu, BtV = _stage_system(Bs, BF, Rblock, VF[t + 1])
            if not lu.rcond >= NASH_RCOND:
                raise not_unique(who, f"at stage {t} (feedback)", lu.rcond)
            rcond = min(rcond, lu.rcond)
            KF[t] = lu.solve(BtV)
            E = eye - BF @ KF[t]
            if VL is not None:
                EB = E @ B_leader
                W = EB.T @ VL[t + 1] @ E
                G = W @ B_leader + leader.R
                KL[t] = np.linalg.solve(G, W @ A)
            Acl = A - B_leader @ KL[t]
            P = E @ Acl
            if tangent:
                dG = np.vstack([B.T @ dVF[j] for j, B in enumerate(Bs)])
                dKF[t] = lu.solve(dG @ E)                    # dG - dH K^F_t = dG E_t
                dE = -BF @ dKF[t]
                if VL is not None:
                    dW = (dE @ B_leader).T @ VL[t + 1] @ E + EB.T @ (dVL @ E + VL[t + 1] @ dE)
                    dKL[t] = np.linalg.solve(G, dW @ Acl + W @ dA)
                dAcl = dA - B_leader @ dKL[t]
                dP = dE @ Acl + E @ dAcl
            if VL is not None:
                V = leader.Q + P.T @ VL[t + 1] @ P + KL[t].T @ leader.R @ KL[t]
                if tangent:
                    dVL = _sym2(dP.T @ VL[t + 1] @ P + dKL[t].T @ leader.R @ KL[t]) \
                        + P.T @ dVL @ P
                VL[t] = 0.5 * (V + V.T)
            for j, cost in enumerate(costs):
                U = KF[t, offsets[j]:offsets[j + 1]] @ Acl
                V = cost.Q + P.T @ VF[t + 1, j] @ P + U.T @ cost.R @ U
                VF[t, j] = 0.5 * (V + V.T)
            if tangent:     # every follower at once: dU^j^T R^j U^j summed over its rows
                dU = dKF[t] @ Acl + KF[t] @ dAcl
                RU = Rblock @ (KF[t] @ Acl)
                X = np.matmul(dP.T, np.matmul(VF[t + 1], P)) + np.add.reduceat(
                    dU[:, :, None] * RU[:, None, :], offsets[:-1], axis=0)
                dVF = X + X.transpose(0, 2, 1) + np.matmul(P.T, np.matmul(dVF, P))
    if not tangent:
        return FollowersFSE(KL, KF, VL, VF, rcond)
    moved = max(_relative_change(dKL, KL), _relative_change(dKF, KF))
    kappa = moved / _relative_change(dA, A) if np.isfinite(moved) else float("inf")
    return FollowersFSE(KL, KF, VL, VF, rcond, kappa, dKL)


def probe_direction(shape: tuple[int, ...]) -> FloatArray:
    r"""The fixed relative probe :math:`\Delta` of :func:`feedback_sweep`'s sensitivity.

    Entries :math:`\cos(i + 1/2)` in [-1, 1] (row-major i): deterministic,
    of no structure a game could be aligned with, and applied entrywise
    (:math:`\dot A = A \circ \Delta`) so that the zeros of a structured
    :math:`A` stay zero.
    """
    return np.cos(np.arange(int(np.prod(shape))) + 0.5).reshape(shape)


def _sym2(X: FloatArray) -> FloatArray:
    return X + X.T


def _relative_change(dX: FloatArray, X: FloatArray) -> float:
    r""":math:`\max|\dot X| / \max|X|` (0 for a zero ``X`` with a zero change)."""
    top = float(np.abs(X).max(initial=0.0))
    change = float(np.abs(dX).max(initial=0.0))
    if not np.isfinite(change):
        return float("inf")
    return change / top if top > 0 else (0.0 if change == 0 else float("inf"))


def _control_weights(costs: tuple[QuadraticCost, ...]) -> FloatArray:
    r""":math:`\mathrm{blkdiag}(R^1, \dots, R^k)`."""
    return np.asarray(scipy.linalg.block_diag(*[cost.R for cost in costs]), dtype=np.float64)


def _stage_system(Bs: tuple[FloatArray, ...], BF: FloatArray, Rblock: FloatArray,
                  V_next: FloatArray) -> tuple[LUFactor, FloatArray]:
    r"""The factored stage system :math:`H_t` and its right-hand side :math:`[B^{j\top} V^j]_j`."""
    BtV = np.vstack([B.T @ V_next[j] for j, B in enumerate(Bs)])
    return factor_with_rcond(Rblock + BtV @ BF, equilibrate=True), BtV


def stage_rcond(Bs: tuple[FloatArray, ...], costs: tuple[QuadraticCost, ...],
                V: FloatArray) -> tuple[float, int]:
    r"""The smallest reciprocal condition of the FB stage systems :math:`H_t` and its stage.

    Parameters
    ----------
    Bs : tuple of ndarray
    costs : tuple of QuadraticCost
    V : ndarray, shape (T+1, k, n, n)
        The followers' value matrices.

    Returns
    -------
    rcond : float
    stage : int
    """
    BF, Rblock = np.hstack(Bs), _control_weights(costs)
    values = [_stage_system(Bs, BF, Rblock, V[t + 1])[0].rcond for t in range(V.shape[0] - 1)]
    if not values:
        return 1.0, 0
    worst = int(np.argmin(values))
    return values[worst], worst


def split_rows(stacked: FloatArray, sizes: tuple[int, ...], axis: int = -2
               ) -> list[FloatArray]:
    """Split stacked followers' rows (gains (T, sum m_j, n), controls) per follower."""
    return _columns(stacked, tuple(int(b) for b in np.cumsum((0,) + tuple(sizes))), axis)


__all__ = ["NASH_RCOND", "FollowersFSE", "FollowersOLSE", "FollowersPlay", "NashBlocks",
           "NashRiccati", "control_columns", "derived", "feedback_sweep", "followers_blocks",
           "followers_riccati", "input_weights", "nash_blocks", "nash_open_loop", "nash_riccati",
           "not_unique", "olse", "olse_blocks", "olse_low_rank", "probe_direction", "split_rows",
           "stage_rcond"]
