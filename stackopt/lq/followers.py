r"""The leader's OLSE and FSE against k followers in Nash among themselves.

One leader, followers :math:`j = 1..k`:
:math:`x_{t+1} = A x_t + B^L u^L_t + \sum_j B^j u^j_t`, follower j's cost
:math:`x_T^\top Q^j_T x_T + \sum_t x_t^\top Q^j x_t + u^{j\top}_t R^j u^j_t`
(its own control only; the others' controls act through the shared state).
:math:`S_j = B^j (R^j)^{-1} B^{j\top}`.

Open loop, the OLSE.  The leader's conditions against the followers' costate
equations give the TPBVP of :mod:`stackopt.lq.open_loop` on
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
:func:`stackopt.lq.open_loop.solve_tpbvp` (the same sweep, same sparse fallback).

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
Riccati step (one follower, as in :mod:`stackopt.lq.open_loop`, where 600 random
games with :math:`\rho(A)` up to 3.5 and T up to 300 moved their gains by at
most 6e5 times a change of :math:`A`) is lost.  The stage residuals then
hold to rounding on meaningless gains; ``feedback_sweep(tangent=True)``
measures the gains' condition :math:`\kappa` with respect to :math:`A`,
graded by the pipeline as ``followers_sensitivity`` :math:`= \kappa\varepsilon`.
"""

from __future__ import annotations

import warnings
from typing import Any, NamedTuple

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from ..cache import LRUCache
from ..games.lqgame import LQGame, QuadraticCost
from .algebra import NASH_RCOND, LUFactor, factor_with_rcond
from .nash import (
    NashRiccati,
    blocks_diagonal,
    derived,
    followers_riccati,
    input_weights,
    not_unique,
    split_columns,
)
from .open_loop import RECURSION_RTOL, solve_tpbvp, tpbvp_residual
from .ops import ConditioningWarning

FloatArray = NDArray[np.float64]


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
    Ac = blocks_diagonal(game.A, k + 1)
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
        return tuple(split_columns(self.u_stacked, self.riccati.blocks.bounds, -1))

    @property
    def costates(self) -> tuple[FloatArray, ...]:
        """Follower j's anticipated costates, one array per follower."""
        return tuple(split_columns(self.costate_stacked, self.riccati.blocks.costate_bounds, -1))


def olse(game: LQGame, x0: FloatArray, beliefs: tuple[QuadraticCost, ...], *,
         method: str = "recursion", cache: LRUCache[Any] | None = None) -> FollowersOLSE:
    r"""The leader's OLSE against the (believed) followers' Nash response, from ``x0``.

    The TPBVP of the module docstring, by :func:`stackopt.lq.open_loop.solve_tpbvp`;
    :math:`u^L_t = -(R^L)^{-1} B^{L\top} \lambda_{t+1}`,
    :math:`u^j_t = -(R^j)^{-1} B^{j\top} p^j_{t+1}`.  Everything that does
    not depend on :math:`x_0` is computed at the game's first solve against
    these beliefs and kept in ``cache`` (:func:`derived`): the believed
    followers' sweep (:func:`followers_riccati`) and the TPBVP's solution
    from :math:`Z_0 = [I_n; 0]` (the TPBVP is linear in :math:`x_0`, see
    :func:`stackopt.lq.open_loop.olse_maps`); a solve applies them to ``x0`` and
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
    return split_columns(stacked, tuple(int(b) for b in np.cumsum((0,) + tuple(sizes))), axis)


__all__ = ["FollowersFSE", "FollowersOLSE", "feedback_sweep", "olse", "olse_blocks",
           "olse_low_rank", "probe_direction", "split_rows", "stage_rcond"]
