r"""Closed-form LQ backend: OL and FB Stackelberg equilibria with numpy/scipy.

The numerics live in :mod:`stackopt.lq` (:mod:`~stackopt.lq.olse`,
:mod:`~stackopt.lq.fse`); this module is the backend around them.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..cache import LRUCache
from ..exceptions import GameError
from ..games.lqgame import LQGame
from ..games.quadratic import QuadraticCost
from ..lq.fse import feedback_sweep, fse
from ..lq.olse import olse, olse_controls, olse_plan
from ..lq.ops import FEEDBACK, INFOS, OL_METHODS, OPEN_LOOP, is_affine
from ..lq.response import NashRiccati, followers_riccati
from ..lq.rollout import closed_loop
from ..residuals import relative
from ..residuals.lq import leader_feedback_residuals, leader_feedback_residuals_affine
from ..result import SolverStats
from ..strategy import Strategy
from .base import check_options, check_warm_start

FloatArray = NDArray[np.float64]

# --------------------------------------------------------------------------
# The backend
# --------------------------------------------------------------------------

#: How many derived pieces (the followers' blocks and sweeps, the OLSE's maps,
#: each per game and costs, :func:`~stackopt.lq.ops.derived`) a backend
#: instance keeps: a solve of a game with k followers against beliefs other
#: than the truth uses five.
CACHE_SIZE = 32


def lq_strategy(game: LQGame, x0: FloatArray, info: str, beliefs: tuple[QuadraticCost, ...],
                method: str = "recursion", cache: LRUCache[Any] | None = None
                ) -> tuple[Strategy, NashRiccati | None]:
    r"""The leader's closed-form strategy against the believed followers, and its anticipation.

    One builder for k followers; one follower is k = 1 (the paper's game).
    The follower fields of the strategy stack the followers (see
    :func:`~stackopt.pipeline.realize.realize_lq`).

    OL: the OLSE plan, the anticipated play the TPBVP solution itself
    (states of its stable forward map, the believed followers' controls and
    costates), the leader's condition its relative TPBVP residual
    ``tpbvp``: :func:`~stackopt.lq.olse.olse_controls` for one follower
    (with linear and cross terms; for ``method="batch"`` there is no TPBVP
    solution: nothing is anticipated, and the leader's check ``leader_plan``
    is the plan's relative distance to the TPBVP's,
    ``_batch_leader_residual``), :func:`~stackopt.lq.olse.olse` for k in
    Nash (with ``stats.extra["nash_rcond"]``, the believed followers'
    smallest pivot condition, and their sweep returned).

    FB: the FSE of :func:`~stackopt.lq.fse.feedback_sweep` (k = 1: its fast
    path on the paper's costs), the believed followers' gains and value
    matrices and the leader's anticipated cost :math:`x_0^\top V^L_0 x_0`.
    One follower: the leader's values in ``Strategy.V_leader``, checked by
    the pipeline in one pass with the follower's
    (:func:`~stackopt.residuals.lq.leader_feedback_residuals`); costs with
    linear or cross terms: the affine FSE of :func:`~stackopt.lq.fse.fse`,
    its policies in ``Strategy.affine``, checked by
    :func:`~stackopt.residuals.lq.leader_feedback_residuals_affine`.  k
    followers: the leader checked here with the stacked inputs,
    ``stats.extra["nash_rcond"]`` the stage systems' reciprocal condition and
    ``stats.extra["plan_tangent"]`` the sweep's ``(sensitivity, dK_leader)``
    for :func:`~stackopt.pipeline.realize.realize_lq`.

    Parameters
    ----------
    game : LQGame
    x0 : ndarray, shape (n,)
    info : {"open_loop", "feedback"}
    beliefs : tuple of QuadraticCost
        The (checked) follower models the leader optimizes against, one per follower.
    method : {"recursion", "sparse", "batch"}
        OL only, see :func:`~stackopt.lq.olse.olse_maps` (``"batch"``: one follower).
    cache : LRUCache, optional
        Where the x0-independent pieces of the k-follower OLSE are kept
        (:class:`LQBackend`'s; default: none).

    Returns
    -------
    Strategy
    NashRiccati or None
        OL with k followers: the believed followers' sweep (the TRUE one when
        they are the truth).

    Raises
    ------
    stackopt.NashNotUnique
        If the believed followers' Nash response is not unique.
    """
    start = time.perf_counter()
    riccati = None
    sequence = game.has_follower_sequence
    with np.errstate(all="ignore"):
        if info == OPEN_LOOP and sequence:
            sol = olse(game, x0, beliefs, method=method, cache=cache)
            stats = SolverStats("lq", method=sol.method, raw_status="closed_form")
            strategy = Strategy(OPEN_LOOP, stats, u_leader=sol.u_leader, x=sol.x,
                                u_follower=sol.u_stacked, costate=sol.costate_stacked,
                                leader_residuals={"tpbvp": sol.residual})
            stats.extra["nash_rcond"] = sol.riccati.rcond
            riccati = sol.riccati
        elif info == OPEN_LOOP:
            uL, maps = olse_plan(game, x0, beliefs[0], method)
            stats = SolverStats("lq", method=maps.method, raw_status="closed_form")
            if maps.z is None or maps.q is None:
                res = {"leader_plan": _batch_leader_residual(game, beliefs[0], x0, uL)}
                strategy = Strategy(OPEN_LOOP, stats, u_leader=uL, leader_residuals=res)
            else:
                n = game.n
                strategy = Strategy(OPEN_LOOP, stats, u_leader=uL, x=maps.z[:, :n, 0],
                                    u_follower=maps.F[:, :, 0], costate=maps.q[:, n:, 0],
                                    leader_residuals={"tpbvp": maps.residual})
        elif not sequence and is_affine(game.leader, beliefs[0]):
            sol_affine = fse(game, beliefs[0])
            stats = SolverStats("lq", method="fse_affine", raw_status="closed_form")
            strategy = Strategy(FEEDBACK, stats, K_leader=sol_affine.K_leader,
                                K_follower=sol_affine.K_follower,
                                V_follower=sol_affine.V_follower, affine=sol_affine,
                                leader_residuals=leader_feedback_residuals_affine(
                                    game, sol_affine))
        else:
            # the beliefs are checked here: the sweep itself, without fse's checks
            fb = feedback_sweep(game.A, game.B_leader, game.B_followers, game.leader, beliefs,
                                game.horizon, tangent=sequence)
            assert fb.V_leader is not None
            stats = SolverStats("lq", method="fse_recursion", raw_status="closed_form")
            BF = np.hstack(game.B_followers) if sequence else game.B_follower
            loop = closed_loop(game.A, game.B_leader, BF, fb.K_leader, fb.K_followers)
            # the leader's anticipated cost is its value at x0: J^L = x0' V^L_0 x0
            planned = float(x0 @ fb.V_leader[0] @ x0)
            if sequence:
                strategy = Strategy(FEEDBACK, stats, K_leader=fb.K_leader,
                                    K_follower=fb.K_followers, V_follower=fb.V_followers,
                                    closed_loop=loop, planned_leader_cost=planned,
                                    leader_residuals=leader_feedback_residuals(
                                        game, fb.K_leader, fb.K_followers, fb.V_leader, loop,
                                        B_follower=BF))
                assert fb.sensitivity is not None and fb.dK_leader is not None
                stats.extra["nash_rcond"] = fb.rcond
                stats.extra["plan_tangent"] = (fb.sensitivity, fb.dK_leader)
            else:
                strategy = Strategy(FEEDBACK, stats, K_leader=fb.K_leader,
                                    K_follower=fb.K_followers, V_follower=fb.V_followers[:, 0],
                                    closed_loop=loop, V_leader=fb.V_leader,
                                    planned_leader_cost=planned)
    stats.solve_time = time.perf_counter() - start
    return strategy, riccati


def _batch_leader_residual(game: LQGame, belief: QuadraticCost, x0: FloatArray,
                           u_leader: FloatArray) -> float:
    r"""The batch plan's distance to the TPBVP plan, :math:`\max|u - u^\star| / \max|u^\star|`.

    The batch formula returns a plan without multipliers, so its leader
    conditions are checked against the sparse TPBVP solve (a stable solve of
    the same conditions): the batch formula squares condition numbers and
    drifts on unstable games, which this exposes.
    """
    exact, _ = olse_controls(game, x0, belief, method="sparse")
    return relative(u_leader - exact, exact)


def plan_lq(game: LQGame, x0: ArrayLike, *, info: str = OPEN_LOOP,
            belief: QuadraticCost | None = None, method: str = "recursion",
            cache: LRUCache[Any] | None = None) -> Strategy:
    """The leader's closed-form strategy on an LQ game, to be realized by the pipeline.

    The strategy is :func:`lq_strategy`; :func:`stackopt.solve` realizes it against the
    TRUE follower(s) (:func:`stackopt.pipeline.realize.realize_lq`,
    :func:`~stackopt.pipeline.realize.realize_lq`), checks and grades it.

    Parameters
    ----------
    game : LQGame
        The game; its ``follower`` is the TRUE follower cost.
    x0 : array_like, shape (n,)
        Initial state.
    info : {"open_loop", "feedback"}
        Information structure; default ``"open_loop"``.
    belief : QuadraticCost, optional
        Follower model the leader optimizes against (default: the truth).
        With a sequence of followers: a sequence with one entry per follower
        (None for a true follower), or None for all the truth; the leader
        plans against the believed followers' Nash response, the TRUE
        followers' Nash response is played.
    method : {"recursion", "sparse", "batch"}
        OL only: how the OLSE is computed (see :func:`~stackopt.lq.olse.olse_maps`);
        default ``"recursion"``; ignored under ``"feedback"``; ``"batch"``
        is for one follower.
    cache : LRUCache, optional
        With a sequence of followers under open loop: where what does not
        depend on x0 is kept between solves (a backend instance's,
        :meth:`LQBackend.clear_cache`); default None, computed afresh.

    Returns
    -------
    Strategy
        Realized into a Result whose residuals are, all relative (see
        :mod:`stackopt.pipeline.realize`): OL ``tpbvp`` (the leader's optimality system),
        ``follower_stationarity`` and ``follower_costate`` (the TRUE
        follower's KKT conditions at the realized play); FB
        ``leader_stationarity``, ``leader_value``, ``follower_stationarity``,
        ``follower_value``; both ``dynamics``.  FB results carry ``K_leader``
        and ``K_follower`` (the TRUE follower's); with linear or cross cost
        terms also the policies' offsets ``k_leader``, ``k_follower`` and the
        follower's direct reaction ``follower_cross``
        (:meth:`~stackopt.Result.follower_policy`), and the residuals are
        those of :func:`~stackopt.residuals.lq.leader_feedback_residuals_affine` and
        :func:`~stackopt.residuals.lq.follower_feedback_residuals_affine`.  With a
        sequence of followers the followers' residuals are named
        ``follower[j]_stationarity``, ``follower[j]_costate`` (OL) or
        ``follower[j]_value`` (FB), with ``followers_sensitivity``.

    Raises
    ------
    GameError
        If ``info``, ``x0``, ``belief`` or ``method`` is malformed;
        :class:`~stackopt.NashNotUnique` (a GameError) if the
        believed followers' Nash response is not unique.

    Warns
    -----
    ConditioningWarning
        OL, when the recursion falls back to the sparse solve.
    """
    if info not in INFOS:
        raise GameError(f"info must be one of {INFOS}, got {info!r}")
    if method not in OL_METHODS:
        raise GameError(f"method must be one of {OL_METHODS}, got {method!r}")
    x0v = game.check_x0(x0)
    beliefs = game.check_beliefs(belief)
    if method == "batch" and game.has_follower_sequence:
        raise GameError("method 'batch' (the paper's formula) is for one follower; with "
                        f"{game.n_followers} followers use 'recursion' or 'sparse'")
    strategy, riccati = lq_strategy(game, x0v, info, beliefs, method, cache)
    truth = all(b is t for b, t in zip(beliefs, game.followers))
    if not game.has_follower_sequence:
        return strategy.realized_by("lq", game, x0v, belief_is_truth=truth)
    # the TRUE followers' sweep for the realization, kept in the same cache
    true_riccati = riccati if truth or riccati is None else followers_riccati(
        game, game.followers, cache)
    return strategy.realized_by(
        "lq", game, x0v, belief_is_truth=truth,
        nash_rcond=strategy.stats.extra["nash_rcond"], beliefs=beliefs,
        riccati=true_riccati, believed_riccati=riccati,
        plan_tangent=strategy.stats.extra.pop("plan_tangent", None))


class LQBackend:
    """Closed-form backend for :class:`~stackopt.LQGame` (OL and FB)."""

    name = "lq"
    required_modules: tuple[str, ...] = ()
    extra = ""
    #: The leader's problem against an unconstrained LQ belief is a convex QP (its cost
    #: convex, the response affine in its plan; each stage's under feedback).
    leader_optimality = "global"

    def __init__(self) -> None:
        #: What the closed forms derive from a game and its (believed) followers
        #: and do not depend on x0, kept between solves (:func:`plan_lq`).
        self.cache: LRUCache[Any] = LRUCache(CACHE_SIZE)

    def clear_cache(self) -> None:
        """Forget what was derived for previous games (the next solves compute it afresh)."""
        self.cache.clear()

    def accepts(self, game: Any, info: str) -> bool:
        """LQ games under either information structure.

        Parameters
        ----------
        game : object
            The game to solve.
        info : str
            The information structure.

        Returns
        -------
        bool
            True iff ``game`` is an :class:`~stackopt.LQGame` and ``info`` is
            ``"open_loop"`` or ``"feedback"``.
        """
        return isinstance(game, LQGame) and info in INFOS

    def plan(self, game: Any, x0: ArrayLike, *, info: str = OPEN_LOOP, belief: Any = None,
             **options: Any) -> Strategy:
        """See :func:`plan_lq`; ``options`` may hold ``method``.

        Parameters
        ----------
        game : LQGame
            The game; its ``follower`` is the TRUE follower cost.
        x0 : array_like, shape (n,)
            Initial state.
        info : {"open_loop", "feedback"}
            Information structure; default ``"open_loop"``.
        belief : QuadraticCost, optional
            Follower model the leader optimizes against; default None (the truth).
        **options
            ``method`` (OL: ``"recursion"``, ``"sparse"`` or ``"batch"``);
            the common options (``tol``, ``verbose``, ``max_iter``,
            ``warm_start``, ``initial_guess``) are accepted and unused: a
            closed form has neither iterations nor a starting point.  Any
            other keyword raises a GameError.

        Returns
        -------
        Strategy
            As :func:`plan_lq`.

        Raises
        ------
        GameError
            If ``game`` is not an :class:`~stackopt.LQGame`, or as :func:`plan_lq`.
        """
        if not isinstance(game, LQGame):
            raise GameError(f"the lq backend needs an LQGame, got {type(game).__name__}")
        check_options(self.name, options, ("method",))
        check_warm_start(options.get("warm_start"), game, info)
        return plan_lq(game, x0, info=info, belief=belief,
                       method=options.get("method", "recursion"), cache=self.cache)
