r"""The k followers' Nash response (open loop), k >= 1: blocks, the Nash Riccati sweep, the play.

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
:func:`stackopt.pipeline.realize.realize_lq_followers`).
"""

from __future__ import annotations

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
from .algebra import NASH_RCOND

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
        F(blocks_diagonal(A.T, k)),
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


def blocks_diagonal(M: FloatArray, count: int) -> FloatArray:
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


def split_columns(stacked: FloatArray, bounds: tuple[int, ...], axis: int) -> list[FloatArray]:
    """The per-follower blocks ``bounds[j]:bounds[j+1]`` of a stack along ``axis`` (views)."""
    lead = (slice(None),) * (stacked.ndim + axis if axis < 0 else axis)
    return [stacked[lead + (slice(a, b),)] for a, b in zip(bounds[:-1], bounds[1:])]


__all__ = ["FollowersPlay", "NashBlocks", "NashRiccati", "blocks_diagonal",
           "control_columns", "derived", "followers_blocks", "followers_riccati", "input_weights",
           "nash_blocks", "nash_open_loop", "nash_riccati", "not_unique", "split_columns"]
