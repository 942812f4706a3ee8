r"""Closed-form LQ backend: OL and FB Stackelberg equilibria with numpy/scipy.

The numerics live in :mod:`stackopt.lqcore`; this module is the backend
around them.
"""

from __future__ import annotations

import time
import warnings
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..exceptions import GameError
from ..game import LQGame, QuadraticCost
from ..lqcore import (
    INFOS,
    OPEN_LOOP,
    dynamics_residual,
    feedback_rollout,
    follower_play_open_loop,
    follower_response_feedback,
    fse_gains,
    olse_controls,
)
from ..result import Result, SolverStats, Status

FloatArray = NDArray[np.float64]

# --------------------------------------------------------------------------
# The backend
# --------------------------------------------------------------------------

#: Relative residual above which a closed-form result is reported optimal_inaccurate.
RESIDUAL_RTOL = 1e-8


def _finish(game: LQGame, x: FloatArray, uL: FloatArray, uF: FloatArray, info: str,
            stats: SolverStats, residuals: dict[str, float], KL: FloatArray | None = None,
            KF: FloatArray | None = None) -> Result:
    """Costs and status: never a silent success.

    Non-finite numbers give ``solver_error`` (and NaN numbers); a relative
    residual above :data:`RESIDUAL_RTOL` gives ``optimal_inaccurate``; both warn.
    """
    with np.errstate(all="ignore"):
        residuals["dynamics"] = dynamics_residual(game, x, uL, uF)
        costs = (game.leader.total(x, uL), game.follower.total(x, uF))
    finite = all(np.all(np.isfinite(a)) for a in (x, uL, uF, costs))
    worst = max((v for v in residuals.values() if np.isfinite(v)), default=0.0)
    if not finite or not all(np.isfinite(v) for v in residuals.values()):
        status = Status.SOLVER_ERROR
        warnings.warn("LQ solve produced non-finite numbers (overflow?); status solver_error",
                      RuntimeWarning, stacklevel=3)
        x, uL, uF = (np.full_like(a, np.nan) for a in (x, uL, uF))
        costs = (float("nan"), float("nan"))
    elif worst > RESIDUAL_RTOL:
        status = Status.OPTIMAL_INACCURATE
        warnings.warn(f"LQ solve is inaccurate: relative residuals {residuals} exceed "
                      f"{RESIDUAL_RTOL:g}; status optimal_inaccurate", RuntimeWarning,
                      stacklevel=3)
    else:
        status = Status.OPTIMAL
    return Result(x=x, u_leader=uL, u_follower=uF, leader_cost=float(costs[0]),
                  follower_cost=float(costs[1]), status=status, info=info, K_leader=KL,
                  K_follower=KF, residuals=residuals, stats=stats)


def solve_lq(game: LQGame, x0: ArrayLike, *, info: str = OPEN_LOOP,
             belief: QuadraticCost | None = None, method: str = "recursion") -> Result:
    """Solve an LQ game in closed form; the follower plays its TRUE best response.

    OL: the leader announces the OLSE plan of :func:`olse_controls` under
    ``belief``; the TRUE follower plays :func:`follower_play_open_loop` to it.
    FB: the leader announces the gains ``K_leader`` of :func:`fse_gains` under
    ``belief``; the TRUE follower plays :func:`follower_response_feedback` to
    them (``u^L_t = -K^L_t x_t``, ``u^F_t = -K^F_t (A x_t + B^L u^L_t)``).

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
    method : {"recursion", "sparse", "batch"}
        OL only: how the OLSE is computed (see :func:`olse_maps`); default
        ``"recursion"``; ignored under ``"feedback"``.

    Returns
    -------
    Result
        Residuals, all relative (~1e-15 means exact): OL ``tpbvp`` (the
        leader's optimality system), ``follower_stationarity`` and
        ``follower_costate`` (the TRUE follower's local KKT conditions at the
        realized play), and ``dynamics`` (OL and FB).  The OL states are those
        of the follower's closed-loop law, not a re-roll of the open-loop
        plans (which would amplify rounding by :math:`|A|^T` on unstable games).
        FB results carry ``K_leader`` and ``K_follower`` (the TRUE follower's).
        Non-finite numbers give status ``solver_error`` (NaN numbers), a
        residual above :data:`RESIDUAL_RTOL` ``optimal_inaccurate``; both warn.

    Raises
    ------
    GameError
        If ``info``, ``x0``, ``belief`` or (OL) ``method`` is malformed.

    Warns
    -----
    RuntimeWarning
        With a non-ok or inaccurate status (see Returns).
    ConditioningWarning
        OL, when the recursion falls back to the sparse solve.
    """
    if info not in INFOS:
        raise GameError(f"info must be one of {INFOS}, got {info!r}")
    x0v = game.check_x0(x0)
    belief = game.check_belief(belief)
    start = time.perf_counter()
    if info == OPEN_LOOP:
        with np.errstate(all="ignore"):
            uL, maps = olse_controls(game, x0v, belief, method=method)
            play = follower_play_open_loop(game.A, game.B_leader, game.B_follower,
                                           game.follower, uL, x0v)
            res = {"tpbvp": maps.residual,
                   **play.kkt_residuals(game.A, game.B_follower, game.follower)}
        if method == "batch":
            res.pop("tpbvp")  # the batch formula solves no TPBVP
        stats = SolverStats("lq", method=maps.method, raw_status="closed_form",
                            solve_time=time.perf_counter() - start)
        return _finish(game, play.x, uL, play.u, info, stats, res)
    with np.errstate(all="ignore"):
        KL, _ = fse_gains(game, belief)
        KF = follower_response_feedback(game, KL)
        x, uL, uF = feedback_rollout(game, x0v, KL, KF)
    stats = SolverStats("lq", method="fse_recursion", raw_status="closed_form",
                        solve_time=time.perf_counter() - start)
    return _finish(game, x, uL, uF, info, stats, {}, KL, KF)


class LQBackend:
    """Closed-form backend for :class:`~stackopt.LQGame` (OL and FB)."""

    name = "lq"
    required_modules: tuple[str, ...] = ()
    extra = ""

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

    def solve(self, game: Any, x0: ArrayLike, *, info: str = OPEN_LOOP, belief: Any = None,
              **options: Any) -> Result:
        """See :func:`solve_lq`; ``options`` may hold ``method``.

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
            ``method`` (OL: ``"recursion"``, ``"sparse"`` or ``"batch"``); any
            other keyword is a ``TypeError``.

        Returns
        -------
        Result
            As :func:`solve_lq`.

        Raises
        ------
        GameError
            If ``game`` is not an :class:`~stackopt.LQGame`, or as :func:`solve_lq`.
        """
        if not isinstance(game, LQGame):
            raise GameError(f"the lq backend needs an LQGame, got {type(game).__name__}")
        return solve_lq(game, x0, info=info, belief=belief, **options)
