r"""LQ numerics with k followers in Nash among themselves: OLSE, FSE, the followers' responses.

One leader, followers :math:`j = 1..k`:
:math:`x_{t+1} = A x_t + B^L u^L_t + \sum_j B^j u^j_t`, follower j's cost
:math:`x_T^\top Q^j_T x_T + \sum_t x_t^\top Q^j x_t + u^{j\top}_t R^j u^j_t`
(its own control only; the others' controls act through the shared state).
:math:`S_j = B^j (R^j)^{-1} B^{j\top}`.  The single follower's numbers stay
in :mod:`stackopt.lqcore` (the two-player game keeps its code path); these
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
sparse KKT solve of :mod:`stackopt.lqreference` measures the same); the
pipeline measures it (``followers_sensitivity`` in
:func:`stackopt.play.realize_lq_followers`).

Open loop, the OLSE.  The leader's conditions against the followers' costate
equations give the TPBVP of :mod:`stackopt.lqcore` on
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
:func:`stackopt.lqcore.solve_tpbvp` (the same sweep, same sparse fallback).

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
Riccati step (one follower, as in :mod:`stackopt.lqcore`, where 600 random
games with :math:`\rho(A)` up to 3.5 and T up to 300 moved their gains by at
most 6e5 times a change of :math:`A`) is lost.  The stage residuals then
hold to rounding on meaningless gains; ``feedback_sweep(tangent=True)``
measures the gains' condition :math:`\kappa` with respect to :math:`A`,
graded by the pipeline as ``followers_sensitivity`` :math:`= \kappa\varepsilon`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import scipy.linalg
import scipy.linalg.lapack
from numpy.typing import NDArray

from .exceptions import NashNotUnique
from .game import LQGame, QuadraticCost
from .lqcore import solve_tpbvp

FloatArray = NDArray[np.float64]

#: Reciprocal condition number (1-norm, after row equilibration) below which
#: the followers' stacked stationarity system is taken as singular: their Nash
#: response is then not unique (or does not exist), and a solve refuses it.
NASH_RCOND = 1e-11

_getrf, _getrs, _gecon = scipy.linalg.lapack.get_lapack_funcs(
    ("getrf", "getrs", "gecon"), dtype=np.float64)


class _LU(NamedTuple):
    """An LU factorization of a (row-scaled) matrix and its reciprocal condition."""

    lu: FloatArray
    piv: NDArray[np.int32]
    scale: FloatArray | None
    rcond: float

    def solve(self, Y: FloatArray) -> FloatArray:
        rhs = Y if self.scale is None else self.scale[:, None] * Y
        x, _ = _getrs(self.lu, self.piv, rhs)
        return np.asarray(x)


def _factor(M: FloatArray, *, equilibrate: bool = False) -> _LU:
    r"""LU-factor ``M`` (rows scaled to unit maxima with ``equilibrate``); its rcond estimate.

    The 1-norm reciprocal condition of LAPACK ``gecon``.  Scaling the rows
    (one follower's conditions in its own units) changes neither the solution
    nor the singularity, only the estimate; the OL pivots :math:`I + S \Pi`
    need none.
    """
    scale = None
    if equilibrate:
        rows = np.abs(M).max(axis=1)
        scale = 1.0 / np.where(rows > 0, rows, 1.0)
        M = scale[:, None] * M
    lu, piv, info = _getrf(M)
    if info != 0:
        return _LU(lu, piv, scale, 0.0)
    rcond, _ = _gecon(lu, float(np.abs(M).sum(axis=0).max()), norm="1")
    return _LU(lu, piv, scale, float(rcond) if np.isfinite(rcond) else 0.0)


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

@dataclass
class NashRiccati:
    r"""The plan-independent part of the followers' OL Nash response (:func:`nash_riccati`).

    Attributes
    ----------
    Pi : ndarray, shape (T+1, k, n, n)
        :math:`\Pi^j_t` (``Pi[T]`` the terminal weights).
    pivots : list of _LU
        The factored :math:`M_t`, t = 0..T-1.
    rcond : float
        The smallest reciprocal condition of the pivots.
    worst : int
        The stage of that pivot.
    MA : ndarray, shape (T, n, n)
        The closed-loop maps :math:`M_t^{-1} A`.
    AkT : ndarray, shape (k n, k n)
        :math:`I_k \otimes A^\top`.
    """

    Pi: FloatArray
    pivots: list[_LU]
    rcond: float
    worst: int
    MA: FloatArray
    AkT: FloatArray


def nash_riccati(A: FloatArray, Bs: tuple[FloatArray, ...], costs: tuple[QuadraticCost, ...],
                 T: int) -> NashRiccati:
    r"""The open-loop Nash Riccati sweep of the followers (module docstring).

    Parameters
    ----------
    A : ndarray, shape (n, n)
    Bs : tuple of ndarray
        The followers' input matrices :math:`B^j` (n, m_j).
    costs : tuple of QuadraticCost
        The responding followers' costs.
    T : int
        Horizon.

    Returns
    -------
    NashRiccati
    """
    n, k = A.shape[0], len(costs)
    S = np.hstack(input_weights(Bs, costs))                      # (n, k n)
    # Pi_t stacked as (k n, n); A^T acts on every follower's block: I_k (x) A^T.
    Pi = np.empty((T + 1, k * n, n))
    Pi[T] = np.vstack([cost.Q_terminal for cost in costs])
    Q = np.vstack([cost.Q for cost in costs])
    AkT = _blocks_diagonal(A.T, k)
    pivots: list[_LU] = [None] * T  # type: ignore[list-item]
    MA = np.empty((T, n, n))
    eye, dot = np.eye(n), np.dot
    rcond, worst = 1.0, 0
    with np.errstate(all="ignore"):
        for t in range(T - 1, -1, -1):
            M = dot(S, Pi[t + 1])
            M += eye
            lu = _factor(M)
            pivots[t] = lu
            if lu.rcond < rcond or not lu.rcond >= 0:
                rcond, worst = lu.rcond, t
            MA[t] = lu.solve(A)                                           # M_t^{-1} A
            np.add(Q, dot(AkT, dot(Pi[t + 1], MA[t])), out=Pi[t])
    return NashRiccati(Pi.reshape(T + 1, k, n, n), pivots, rcond, worst, MA, AkT)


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
        Follower j's controls, shape (T, m_j).
    x : ndarray, shape (T+1, n)
    p : tuple of ndarray
        Follower j's costates :math:`p^j_t`, shape (T+1, n) (``p[j][0]`` from
        :math:`Q^j x_0 + A^\top p^j_1`).
    """

    u: tuple[FloatArray, ...]
    x: FloatArray
    p: tuple[FloatArray, ...]


def nash_open_loop(A: FloatArray, B_leader: FloatArray, Bs: tuple[FloatArray, ...],
                   costs: tuple[QuadraticCost, ...], u_leader: FloatArray, x0: FloatArray, *,
                   riccati: NashRiccati | None = None, who: str = "TRUE") -> FollowersPlay:
    r"""The followers' OL Nash response to a whole announced plan (module docstring).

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
    S = np.hstack(input_weights(Bs, costs))
    Pi = ric.Pi.reshape(T + 1, k * n, n)
    d = np.matmul(B_leader, U)                                    # (T, n, c)
    s = np.zeros((T + 1, k * n, c))
    v = np.empty((T, n, c))          # M_t^{-1} (d_t - S s_{t+1}), reused forwards
    dot = np.dot
    with np.errstate(all="ignore"):
        for t in range(T - 1, -1, -1):
            v[t] = ric.pivots[t].solve(d[t] - dot(S, s[t + 1]))
            s[t] = dot(ric.AkT, dot(Pi[t + 1], v[t]) + s[t + 1])  # A^T (.) per follower
        x = np.empty((T + 1, n, c))
        x[0] = X0
        for t in range(T):
            x[t + 1] = dot(ric.MA[t], x[t]) + v[t]
        p = (np.matmul(Pi, x) + s).reshape(T + 1, k, n, c)
    us = tuple(-np.matmul(cost.R_inverse @ B.T, p[1:, j]) for j, (B, cost) in
               enumerate(zip(Bs, costs)))
    if not columns:
        return FollowersPlay(tuple(u[..., 0] for u in us), x[..., 0],
                             tuple(p[:, j, :, 0] for j in range(k)))
    return FollowersPlay(us, x, tuple(p[:, j] for j in range(k)))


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


class FollowersOLSE(NamedTuple):
    """The k-follower OLSE from one initial state (:func:`olse`).

    Attributes
    ----------
    u_leader : ndarray, shape (T, m_L)
    x : ndarray, shape (T+1, n)
        The anticipated states.
    u_followers, costates : tuple of ndarray
        The believed followers' controls (T, m_j) and costates (T+1, n).
    residual : float
        Relative TPBVP residual.
    method : str
        ``"recursion"`` or ``"sparse"``.
    riccati : NashRiccati
        The believed followers' sweep (its ``rcond`` their smallest pivot condition).
    """

    u_leader: FloatArray
    x: FloatArray
    u_followers: tuple[FloatArray, ...]
    costates: tuple[FloatArray, ...]
    residual: float
    method: str
    riccati: NashRiccati


def olse(game: LQGame, x0: FloatArray, beliefs: tuple[QuadraticCost, ...], *,
         method: str = "recursion") -> FollowersOLSE:
    r"""The leader's OLSE against the (believed) followers' Nash response, from ``x0``.

    The TPBVP of the module docstring, by :func:`stackopt.lqcore.solve_tpbvp`;
    :math:`u^L_t = -(R^L)^{-1} B^{L\top} \lambda_{t+1}`,
    :math:`u^j_t = -(R^j)^{-1} B^{j\top} p^j_{t+1}`.

    Parameters
    ----------
    game : LQGame
        Its followers' costs are ignored: the leader plans against ``beliefs``.
    x0 : ndarray, shape (n,)
    beliefs : tuple of QuadraticCost
        One (checked) model per follower.
    method : {"recursion", "sparse"}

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
    n, k, T = game.n, len(beliefs), game.horizon
    ric = nash_riccati(game.A, game.B_followers, beliefs, T)
    if not ric.rcond >= NASH_RCOND:
        raise not_unique("believed", f"at stage {ric.worst} (open loop)", ric.rcond)
    blocks = olse_blocks(game, beliefs)
    Z0 = np.zeros(((k + 1) * n, 1))
    Z0[:n, 0] = x0
    z, q, residual, used = solve_tpbvp(blocks, T, Z0, method)
    z, q = z[..., 0], q[..., 0]
    uL = -(q[1:, :n] @ (game.leader.R_inverse @ game.B_leader.T).T)
    uF = tuple(-(q[1:, (j + 1) * n:(j + 2) * n] @ (b.R_inverse @ B.T).T)
               for j, (B, b) in enumerate(zip(game.B_followers, beliefs)))
    costates = tuple(q[:, (j + 1) * n:(j + 2) * n] for j in range(k))
    return FollowersOLSE(uL, z[:, :n], uF, costates, residual, used, ric)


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
                  V_next: FloatArray) -> tuple[_LU, FloatArray]:
    r"""The factored stage system :math:`H_t` and its right-hand side :math:`[B^{j\top} V^j]_j`."""
    BtV = np.vstack([B.T @ V_next[j] for j, B in enumerate(Bs)])
    return _factor(Rblock + BtV @ BF, equilibrate=True), BtV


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
    return np.split(stacked, np.cumsum(sizes)[:-1], axis=axis)


__all__ = ["NASH_RCOND", "FollowersFSE", "FollowersOLSE", "FollowersPlay", "NashRiccati",
           "feedback_sweep", "input_weights", "nash_open_loop", "nash_riccati", "not_unique",
           "olse", "olse_blocks", "probe_direction", "split_rows", "stage_rcond"]
