r"""The leader's open-loop Stackelberg equilibrium (OLSE) against one or k followers.

The TPBVP of :mod:`stackopt.lq.tpbvp`, its blocks built once for k
followers (:func:`olse_blocks`, k = 1 for one): one follower
(:func:`olse_maps`, :func:`olse_controls`: with linear and cross terms too,
and the paper's batch formula as a cross-check) and k followers in Nash
(:func:`olse`), solved by the same :func:`~stackopt.lq.tpbvp.solve_tpbvp`.

One leader, followers :math:`j = 1..k`:
:math:`x_{t+1} = A x_t + B^L u^L_t + \sum_j B^j u^j_t`, follower j's cost
:math:`x_T^\top Q^j_T x_T + \sum_t x_t^\top Q^j x_t + u^{j\top}_t R^j u^j_t`
(its own control only; the others' controls act through the shared state).
:math:`S_j = B^j (R^j)^{-1} B^{j\top}`.

Open loop, the OLSE.  The leader's conditions against the followers' costate
equations give the TPBVP of :mod:`stackopt.lq.tpbvp` on
:math:`z = [x; \mu^1; \dots; \mu^k]`, :math:`q = [\lambda; p^1; \dots; p^k]`
(:math:`\mu^j` the leader's multiplier on follower j's costate equation,
:math:`\mu^j_0 = 0`), with "arrow" blocks of size (k+1)n
(:func:`~stackopt.lq.tpbvp.tpbvp_blocks`, k = 1 for one follower):

.. math::

    A_c = \mathrm{blkdiag}(A, \dots, A), \quad
    S_c = \begin{bmatrix} S_L & S_1 & \cdots & S_k \\ S_1 & 0 \\ \vdots & & \ddots \\
          S_k & & & 0 \end{bmatrix}, \quad
    Q_c = \begin{bmatrix} Q^L & Q^1 & \cdots & Q^k \\ Q^1 & 0 \\ \vdots & & \ddots \\
          Q^k & & & 0 \end{bmatrix},

:math:`P_T` as :math:`Q_c` with the terminal weights; it is solved by
:func:`stackopt.lq.tpbvp.solve_tpbvp` (the same sweep, same sparse fallback).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..cache import LRUCache
from ..exceptions import GameError
from ..games.lqgame import LQGame
from ..games.quadratic import QuadraticCost
from .algebra import NASH_RCOND
from .ops import (
    OL_METHODS,
    ConditioningWarning,
    LiftedCost,
    derived,
    inv_R_Bt,
    is_affine,
    lift_cost,
    lift_dynamics,
    stacked_weights,
)
from .response import (
    NashRiccati,
    follower_response_map,
    followers_riccati,
    not_unique,
    split_columns,
)
from .rollout import prediction_matrices
from .tpbvp import (
    RECURSION_RTOL,
    low_rank_coupling,
    solve_tpbvp,
    tpbvp_blocks,
    tpbvp_residual,
)

FloatArray = NDArray[np.float64]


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


def _controls_from_costates(game: LQGame, belief: QuadraticCost,
                            q_next: FloatArray) -> tuple[FloatArray, FloatArray]:
    """u^L_t, u^F_t from q_{t+1} = [lambda; p], for a stack (T, 2n, k)."""
    n = game.n
    KL = inv_R_Bt(game.leader, game.B_leader)
    KF = inv_R_Bt(belief, game.B_follower)
    return -(KL @ q_next[:, :n]), -(KF @ q_next[:, n:])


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

    With :math:`G^i` of :func:`~stackopt.lq.ops.lift_cost` and
    :math:`\tilde A^F = \hat A - \hat B^F G^F`,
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
    blocks = tpbvp_blocks(AF, BL, (BF,), lead, (foll,))
    N = A.shape[0]
    blocks[0][:N, :N] = AF - BL @ lead.G        # the leader's block: A^L, not A^F
    return blocks, lead, foll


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
        residual exceeds :data:`~stackopt.lq.tpbvp.RECURSION_RTOL` it falls back to ``"sparse"``
        with a :class:`~stackopt.lq.ops.ConditioningWarning`.  ``"batch"`` is the paper's formula.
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
    blocks = olse_blocks(game, (belief,))
    z, q, residual, method = solve_tpbvp(blocks, game.horizon, Z0, method)
    uL, uF = _controls_from_costates(game, belief, q[1:])
    return OLSEMaps(uL, uF, method, residual, z, q)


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


# --------------------------------------------------------------------------
# Open loop: the leader's OLSE against k followers
# --------------------------------------------------------------------------

def olse_blocks(game: LQGame, beliefs: tuple[QuadraticCost, ...]) -> tuple[FloatArray, ...]:
    r"""The TPBVP blocks :math:`(A_c, S_c, Q_c, P_T)` of ``game`` against ``beliefs`` (k = 1 too).

    :func:`~stackopt.lq.tpbvp.tpbvp_blocks` of the game's dynamics and
    leader, one belief per follower.
    """
    return tpbvp_blocks(game.A, game.B_leader, game.B_followers, game.leader, beliefs)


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

    The TPBVP of the module docstring, by :func:`stackopt.lq.tpbvp.solve_tpbvp`;
    :math:`u^L_t = -(R^L)^{-1} B^{L\top} \lambda_{t+1}`,
    :math:`u^j_t = -(R^j)^{-1} B^{j\top} p^j_{t+1}`.  Everything that does
    not depend on :math:`x_0` is computed at the game's first solve against
    these beliefs and kept in ``cache`` (:func:`~stackopt.lq.ops.derived`): the believed
    followers' sweep (:func:`~stackopt.lq.response.followers_riccati`) and the TPBVP's solution
    from :math:`Z_0 = [I_n; 0]` (the TPBVP is linear in :math:`x_0`, see
    :func:`stackopt.lq.olse.olse_maps`); a solve applies them to ``x0`` and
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
                         lambda: _followers_olse_maps(game, beliefs, method))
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


class _FollowersOLSEMaps(NamedTuple):
    r"""The k-follower OLSE's TPBVP solved from :math:`Z_0 = [I_n; 0]`.

    The TPBVP is linear in :math:`x_0`: its solution from any :math:`x_0` is
    ``z @ x0``, ``q @ x0``.
    """

    blocks: tuple[FloatArray, ...]
    lead_gain: FloatArray
    z: FloatArray
    q: FloatArray
    method: str


def _followers_olse_maps(game: LQGame, beliefs: tuple[QuadraticCost, ...],
                         method: str) -> _FollowersOLSEMaps:
    """The OLSE's TPBVP maps for ``game`` against ``beliefs`` (the sweep, or the sparse solve)."""
    n, k, T = game.n, len(beliefs), game.horizon
    blocks = olse_blocks(game, beliefs)
    Z0 = np.zeros(((k + 1) * n, n))
    Z0[:n] = np.eye(n)
    low_rank = low_rank_coupling(game.B_leader, game.B_followers, game.leader.R,
                                 [b.R for b in beliefs])
    z, q, _, used = solve_tpbvp(blocks, T, Z0, method, low_rank=low_rank)
    for a in (z, q):
        a.flags.writeable = False   # shared by every solve of the game
    return _FollowersOLSEMaps(blocks, game.leader.R_inverse @ game.B_leader.T, z, q, used)
