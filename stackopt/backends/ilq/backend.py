r"""Iterated-LQ backend: feedback Stackelberg equilibria of convex and nonlinear games.

:class:`ILQBackend` plans the leader's feedback policy by the iteration of
:mod:`stackopt.backends.ilq.iteration` (the algorithm, its line search,
augmented Lagrangian and starts are described there); games with a sequence
of followers go to :mod:`stackopt.backends.ilq.followers` (the same
iteration, the followers' controls stacked).  The shared pipeline
(:func:`stackopt.pipeline.realize.realize_feedback`) realizes the TRUE follower's
response to the announced policy and checks the fixed point independently.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ...cache import LRUCache
from ...exceptions import GameError
from ...games.convex import PlayerModel
from ...games.nonlinear import NonlinearGame, as_nonlinear
from ...lq.affine import LQApproximation
from ...residuals import DEFAULT_TOL
from ...residuals.general import AffinePolicies
from ...result import Result, SolverStats, Status
from ...strategy import FEEDBACK, Strategy
from ..base import check_warm_start
from .iteration import (
    DEFAULT_MAX_ITER,
    STATUS_MAP,
    DynamicsDerivatives,
    Iterate,
    Multipliers,
    PlayerDerivatives,
    Problem,
    checked_options,
    guessed_start,
    iterate,
    iterate_from_starts,
    policies_at,
    replay_warm_start,
    response_play,
    warm_multipliers,
)

FloatArray = NDArray[np.float64]

#: Built CasADi functions kept per backend instance (least recently used dropped).
CACHE_SIZE = 32


class ILQBackend:
    """Iterated LQ feedback Stackelberg solver for ConvexGame and NonlinearGame."""

    name = "ilq"
    required_modules: tuple[str, ...] = ("casadi",)
    extra = "casadi"

    def __init__(self) -> None:
        #: The CasADi functions built for the games solved (dynamics and player derivatives).
        self.functions: LRUCache[Any] = LRUCache(CACHE_SIZE)

    def clear_cache(self) -> None:
        """Forget the CasADi functions built for previous games, and the follower checks."""
        self.functions.clear()
        checks = getattr(self, "follower_checks", None)
        if checks is not None:
            checks.clear_cache()

    def accepts(self, game: Any, info: str) -> bool:
        """Feedback information on an LQGame, a ConvexGame or a NonlinearGame (k followers too).

        Parameters
        ----------
        game : object
        info : str

        Returns
        -------
        bool
        """
        from ...games.convex import ConvexGame
        from ...games.lqgame import LQGame

        return info == FEEDBACK and isinstance(game, (LQGame, ConvexGame, NonlinearGame))

    def problem(self, source: Any, game: NonlinearGame, belief: PlayerModel) -> Problem:
        """The derivative functions of ``game`` with the leader and ``belief`` (cached)."""
        cache = self.functions
        dyn, _ = cache.get_or_build(("dyn", source), lambda: DynamicsDerivatives(game))
        lead, _ = cache.get_or_build(("player", source, game.leader, "leader"),
                                     lambda: PlayerDerivatives(game, game.leader, "leader"))
        foll, _ = cache.get_or_build(("player", source, belief, "follower"),
                                     lambda: PlayerDerivatives(game, belief, "follower"))
        return Problem(dyn, lead, foll)

    def response(self, game: Any, x0: ArrayLike, result: Result, model: PlayerModel, *,
                 tol: float = DEFAULT_TOL,
                 max_iter: int = DEFAULT_MAX_ITER) -> AffinePolicies | None:
        """A follower model's feedback best response to the leader policy of a result.

        Parameters
        ----------
        game : ConvexGame or NonlinearGame
            The game ``result`` was solved on.
        x0 : array_like, shape (n,)
        result : Result
            An ok feedback result (its leader policy is the announced one; its
            play is the first nominal).
        model : PlayerModel, or sequence
            The follower model that responds; with a sequence of followers,
            one model per follower (None: that TRUE follower), and the
            response is their feedback Nash response (stacked policies).
        tol, max_iter
            As for :meth:`solve`.

        Returns
        -------
        AffinePolicies or None
            The model's policies (those of its last iterate when its iteration
            did not converge; None when there is none).
        """
        if getattr(game, "has_follower_sequence", False):
            from .followers import respond_followers

            return respond_followers(self, game, x0, result, model, tol=tol, max_iter=max_iter)
        nl, model = as_nonlinear(game, model, "model")
        if result.K_leader is None or not result.status.ok:
            raise GameError("response needs an ok feedback result")
        kL = result.k_leader if result.k_leader is not None else np.zeros(result.u_leader.shape)
        x0v = nl.check_x0(x0)
        problem = self.problem(game, nl, model)
        rep = iterate(problem, nl, x0v, result.x, result.u_leader, result.u_follower, tol=tol,
                      max_iter=max_iter, leader=(result.K_leader, kL), roles=("follower",))
        return policies_at(rep.last) if rep.last.approx is not None else None

    def start_rounds(self, game: Any, x0: ArrayLike, *, info: str = FEEDBACK,
                     belief: Any = None, starts: int = 1, seed: int = 0,
                     **options: Any) -> list[list[Any]] | None:
        r"""The starts of a multistart (:func:`stackopt.pipeline.starts.solve_from_starts`).

        ``starts > 1``: one round, the default start (``initial_guess`` when
        given, else the starts of :func:`iterate_from_starts`) and
        ``starts - 1`` seeded leader plans as ``initial_guess`` (uniform within
        the leader's bounds where both are finite, in a box of half-width
        :data:`~stackopt.backends.base.START_RADIUS` ``* max(1, |guess|)`` around the
        guess, zero by default, elsewhere).  None (one plan) otherwise.  Only
        the leader's own data enter a start.
        """
        if starts == 1 or not self.accepts(game, info):
            return None
        from ...games.nonlinear import to_nonlinear
        from ..base import sample_start

        nl = to_nonlinear(game)
        T, mL = nl.horizon, nl.m_leader
        guess = options.get("initial_guess")
        center = np.zeros((T, mL)) if guess is None else \
            guessed_start(nl, nl.check_x0(x0), guess)[1]
        lower, upper = nl.leader.bounds_over(mL, T, nl.time_offset)
        drawn: list[FloatArray] = []

        def start(k: int) -> dict[str, Any]:
            if not drawn:
                rng = np.random.default_rng(seed)
                drawn.extend(sample_start(rng, center, lower, upper) for _ in range(starts - 1))
            return {"initial_guess": drawn[k], "warm_start": None}

        # the first start is the backend's own (no option overrides)
        return [[lambda: {}, *[lambda k=k: start(k) for k in range(starts - 1)]]]

    def plan(self, game: Any, x0: ArrayLike, *, info: str = FEEDBACK, belief: Any = None,
             **options: Any) -> Strategy:
        """The leader's feedback policy by iterated LQ (module docstring).

        Parameters
        ----------
        game : LQGame, ConvexGame or NonlinearGame
            The game; its ``follower`` is the TRUE follower.
        x0 : array_like, shape (n,)
        info : {"feedback"}
        belief : PlayerModel, optional
            The follower model the leader optimizes against (a QuadraticCost
            for an LQGame); default the truth.
        **options
            ``tol``, ``max_iter`` (LQ solves, default 200), ``verbose``,
            ``warm_start`` (a previous feedback Result: its policies played
            from ``x0`` are the first nominal, and its multipliers and
            penalty start the constraints' outer loop), ``initial_guess``
            (a leader plan (T, m_L): its rollout with the followers' controls
            at zero is the first nominal, :func:`guessed_start`).

        Returns
        -------
        Strategy
            Realized by :func:`stackopt.pipeline.realize.realize_feedback` into feedback
            policies (``leader_policy``, ``follower_policy``) and the realized
            play of the TRUE follower; ``stats.iterations`` the LQ
            solves, ``stats.extra["measure"]`` the final fixed-point measure,
            ``stats.extra["anticipated"]`` the play against the belief (the
            trajectory the leader's policy is the LQ equilibrium around).
        """
        if getattr(game, "has_follower_sequence", False):
            from .followers import plan_followers  # k followers in Nash

            return plan_followers(self, game, x0, info=info, belief=belief, **options)
        if not self.accepts(game, info):
            raise GameError(f"the ilq backend solves feedback information on LQGame, "
                            f"ConvexGame or NonlinearGame, got {type(game).__name__} with "
                            f"info={info!r}")
        tol, max_iter = checked_options(self.name, options)
        source = game
        given = belief
        nl, belief = as_nonlinear(game, belief)
        x0v = nl.check_x0(x0)
        warm = check_warm_start(options.get("warm_start"), nl, info)
        start = time.perf_counter()
        problem = self.problem(source, nl, belief)
        warmed = replay_warm_start(nl, x0v, warm, problem.dyn.roller) \
            if warm is not None and np.all(np.isfinite(warm.x)) else None
        if warmed is None and options.get("initial_guess") is not None:
            warmed = guessed_start(nl, x0v, options["initial_guess"])
        report, tried = iterate_from_starts(
            problem, nl, x0v, warmed, tol=tol, max_iter=int(max_iter),
            multipliers=None if warmed is None or warm is None
            else warm_multipliers(warm, problem))
        it = report.last
        stats = SolverStats(self.name, method="iterated_lq", raw_status=report.outcome,
                            iterations=report.iterations)
        stats.extra.update(measure=it.measure, history=report.history, iteration_starts=tried,
                           violation=report.violation, regularization=it.regularization,
                           multipliers=report.multipliers,
                           anticipated={"x": it.x, "u_leader": it.u_leader,
                                        "u_follower": it.u_follower})
        strategy = Strategy(FEEDBACK, stats, x=it.x, u_leader=it.u_leader,
                            u_follower=it.u_follower,
                            status=STATUS_MAP.get(report.outcome, Status.SOLVER_ERROR))
        truth = given is None or given is nl.follower or (
            isinstance(source, NonlinearGame) and given is source.follower)
        policies = policies_at(it) if it.approx is not None else None
        mults = report.multipliers

        def approximate(x: FloatArray, uL: FloatArray, uF: FloatArray,
                        which: str) -> LQApproximation:
            if which == "belief" or truth:
                # the iteration's own approximation around its last iterate, when asked for
                # exactly that one (same trajectory, models and multipliers)
                if x is it.x and uL is it.u_leader and uF is it.u_follower \
                        and it.approx is not None:
                    return it.approx
                return problem.approximate(x, uL, uF, mults)
            last = responded[0]
            if last is not None and x is last.x and uL is last.u_leader \
                    and uF is last.u_follower and last.approx is not None:
                return last.approx
            return true_problem.approximate(x, uL, uF, true_mults[0])

        true_problem = problem if truth else self.problem(source, nl, nl.follower)
        true_mults: list[dict[str, Multipliers]] = [mults]
        responded: list[Iterate | None] = [None]

        def respond(pol: AffinePolicies) -> tuple[Any, ...]:
            rep = iterate(true_problem, nl, x0v, it.x, it.u_leader, it.u_follower, tol=tol,
                          max_iter=int(max_iter), leader=(pol.K_leader, pol.k_leader),
                          roles=("follower",))
            true_mults[0] = rep.multipliers
            responded[0] = rep.last
            return response_play(rep)

        stats.solve_time = time.perf_counter() - start
        return strategy.realized_by("feedback", nl, x0v, policies=policies, beliefs=(belief,),
                                    approximate=approximate, respond=respond,
                                    belief_is_truth=truth)


__all__ = ["CACHE_SIZE", "ILQBackend"]
