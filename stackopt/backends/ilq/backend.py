r"""Iterated-LQ backend: feedback Stackelberg equilibria of convex and nonlinear games.

:class:`ILQBackend` plans the leader's feedback policy by the iteration of
:mod:`stackopt.backends.ilq.iteration` (the algorithm, its line search and
augmented Lagrangian are described there; its starts in
:mod:`stackopt.backends.ilq.starts`) against the believed followers, their
controls stacked (the two-player game is k = 1).  The shared pipeline
(:mod:`stackopt.pipeline.realize_feedback`) realizes the TRUE followers'
response to the announced policy -- their own iterated-LQ feedback (Nash)
response to the announced leader policy -- and checks the fixed points
independently.

The penalty.  Constraints enter each player's stage costs as an augmented
Lagrangian (PHR, :class:`~stackopt.backends.ilq.derivatives.Multipliers`)
whose penalty follows the ``penalty`` option's schedule
:math:`(\rho_0, \gamma, \rho_{\max})`, default
:data:`~stackopt.backends.ilq.derivatives.PENALTY` ``= (10, 10, 1e8)``: it
starts at :math:`\rho_0` and at each multiplier update becomes
:math:`\min(\gamma \rho, \rho_{\max})`, the outer loop stopping as soon as
the violation and complementarity are below ``tol / 10`` (so the final
:math:`\rho`, ``stats.extra["multipliers"][role].rho``, is at most
:math:`\rho_{\max}`).  The plan, the TRUE followers' response of the
realization and ``ILQBackend.response`` follow the same schedule; a warm
start's penalty is reused, kept within :math:`[\rho_0, \rho_{\max}]`.  At a
strictly active row :math:`r(z_t) \le 0` the augmented term is
:math:`\lambda r + \frac\rho2 r^2`, so the multiplier estimate puts the
play on the row (to the tolerance) but the stage problem sees it as a spring of
stiffness :math:`\rho`: its Hessian is :math:`H + \rho C^\top C`
(:math:`C = \partial r / \partial z_t`), whose response to a deviation differs
from that of the exact equality (the KKT system of :math:`H` and :math:`C`) by
:math:`O(1/\rho)`.  The fixed point's gains are therefore :math:`O(1/\rho)`
from the constrained equilibrium's, :math:`O(1/\rho_{\max})` at best.
:func:`stackopt.sensitivity` differentiates that constrained equilibrium (the
limit :math:`\rho \to \infty`) and refuses a result farther from it than
1e-6 (relative): the
default's final penalties are 1e4 to 1e8 (the loop stops early) and its gaps
up to 1e-4 on small random games, so a result meant for ``sensitivity`` is
solved with
:data:`~stackopt.backends.ilq.derivatives.SENSITIVITY_PENALTY`,
``penalty=(1e9, 10, 1e12)``: started high, as the outer loop ends once the
violation is small, its final penalty is at least 1e9 and the gaps about
1e-8 (the rounding of the stiff stage problems stays below that).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Hashable
from dataclasses import replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ...cache import LRUCache, digest
from ...exceptions import GameError
from ...games.cones import cone_refusal
from ...games.convex import ConvexGame
from ...games.lqgame import LQGame
from ...games.nonlinear import NonlinearGame, as_nonlinear, to_nonlinear
from ...games.player import PlayerModel
from ...games.quadratic import QuadraticCost
from ...lq.affine import LQApproximation, NashSingularError, NotConvexError, fse_affine
from ...lq.response import not_unique
from ...residuals import DEFAULT_TOL
from ...residuals.general import AffinePolicies
from ...result import Result, SolverStats, Status
from ...strategy import FEEDBACK, Strategy
from ..base import IterationLog, check_warm_start, sample_start
from .derivatives import (
    PENALTY,
    DynamicsDerivatives,
    FollowersDerivatives,
    Multipliers,
    PlayerDerivatives,
    Problem,
    StackedGame,
    closed_form,
)
from .iteration import (
    DEFAULT_MAX_ITER,
    LOG_COLUMNS,
    STATUS_MAP,
    Iterate,
    IterationReport,
    deviation_leader,
    iterate,
    policies_at,
    response_play,
)
from .starts import (
    check_penalty,
    checked_options,
    guessed_start,
    iterate_from_starts,
    replay_warm_start,
    stacked_rows,
    warm_multipliers,
    warm_secants,
)

FloatArray = NDArray[np.float64]

#: Built CasADi functions kept per backend instance (least recently used dropped).
CACHE_SIZE = 32

#: The cold iterations a backend instance remembers (:func:`cold_key`, its last ones):
#: the unicycle study's first plans against its three beliefs repeat under each TRUE
#: follower; few, as each holds its last iterate's LQ approximation (T (n + m)^2 entries).
REMEMBERED_PLANS = 4


def follower_models(game: Any, belief: Any,
                    name: str = "belief") -> tuple[NonlinearGame, tuple[PlayerModel, ...]]:
    """The game as a NonlinearGame and one checked follower model per follower.

    ``belief`` as the game takes it: for a bare follower one model (None:
    the truth; a QuadraticCost for an LQGame), for a sequence of followers a
    sequence with one entry per follower (None: that TRUE follower).  An
    LQGame's QuadraticCost becomes an unconstrained quadratic model.
    """
    if not game.has_follower_sequence:
        nl, model = as_nonlinear(game, belief, name)
        return nl, (model,)
    if isinstance(game, LQGame):
        costs = game.check_beliefs(belief)
        nl = NonlinearGame.from_lq(game)
        return nl, tuple(truth if cost is true else PlayerModel.from_quadratic(cost, "follower")
                         for cost, true, truth in zip(costs, game.followers, nl.followers))
    # a ConvexGame's follower models are its NonlinearGame's (from_convex keeps them)
    nl = to_nonlinear(game)
    return nl, tuple(game.check_beliefs(belief))


def _refuse_if_not_unique(report: IterationReport, who: str,
                          leader: tuple[FloatArray, FloatArray] | None = None) -> None:
    """Raise NashNotUnique when an iteration failed on a singular followers' stage Nash.

    Around its last iterate, the LQ step without regularization: a singular
    stacked stage system there means the followers' response to the leader's
    (approximate) policy is not unique, which no iteration can resolve.  One
    follower's stage system is symmetric positive definite or not convex,
    never singular: nothing to check.
    """
    it = report.last
    if report.outcome == "converged" or it.approx is None or len(it.approx.followers) < 2:
        return
    lead = None if leader is None else deviation_leader(leader, it.x, it.u_leader)
    try:
        if lead is None:
            fse_affine(it.approx)
        else:
            fse_affine(it.approx, K_leader=lead[0], k_leader=lead[1])
    except NashSingularError as exc:
        raise not_unique(who, f"at stage {exc.t} (feedback, the iterated LQ's approximation "
                              f"around its last iterate)", exc.rcond) from None
    except NotConvexError:
        return


def _quadratic_digest(d: PlayerDerivatives, cost: QuadraticCost) -> bytes:
    """The :func:`~stackopt.cache.digest` of a closed-form player's cost and its game rows."""
    return digest(d.own, d.sizes, *(part for f in dataclasses.fields(cost)
                                    for part in (f.name, getattr(cost, f.name))))


def cold_key(problem: Problem, game: StackedGame, x0: FloatArray, tol: float,
             max_iter: int, penalty: tuple[float, float, float]
             ) -> tuple[Hashable, tuple[Any, ...]] | None:
    r"""The key of a cold iteration of ``problem`` from ``x0``, and the objects it names.

    A cold iteration (no warm start, no guess) is a deterministic function of
    the dynamics' derivatives, the leader's and believed followers' models,
    ``x0``, ``tol``, ``max_iter`` and the ``penalty`` schedule: nothing of the
    TRUE followers enters it.  Compiled derivatives (kept in the backend's cache) are named by
    identity, and returned so that the entry holds them (no other object
    takes their ids); closed-form players (nothing compiled, rebuilt at every
    call) by the digests of their quadratic costs.  None when the dynamics
    are linear (read from the game at every call, not kept).
    """
    if game.linear is not None:
        return None
    anchors: list[Any] = [problem.dyn]
    key: list[Hashable] = [id(problem.dyn)]
    whole: PlayerDerivatives | FollowersDerivatives
    for whole, parts in ((problem.leader, [problem.leader]),
                         (problem.followers, problem.followers.parts)):
        costs = [p.quadratic for p in parts]
        if all(c is not None for c in costs):
            key.append(tuple(_quadratic_digest(p, c) for p, c in zip(parts, costs)
                             if c is not None))
        else:  # compiled: the cached object itself
            anchors.append(whole)
            key.append(id(whole))
    return (*key, x0.tobytes(), x0.shape, float(tol), int(max_iter),
            tuple(float(v) for v in penalty)), tuple(anchors)


class ILQBackend:
    """Iterated LQ feedback Stackelberg solver for ConvexGame and NonlinearGame."""

    name = "ilq"
    required_modules: tuple[str, ...] = ("casadi",)
    extra = "casadi"
    #: A fixed point of the stagewise conditions, each stage's from a local expansion.
    leader_optimality = "stationary"

    def __init__(self) -> None:
        #: The CasADi functions built for the games solved (dynamics and player derivatives).
        self.functions: LRUCache[Any] = LRUCache(CACHE_SIZE)
        #: The last cold iterations of :meth:`plan`, by
        #: :func:`~stackopt.backends.ilq.backend.cold_key`, with the objects it names.
        self.cold_plans: LRUCache[Any] = LRUCache(REMEMBERED_PLANS)

    def clear_cache(self) -> None:
        """Forget the CasADi functions built for previous games, the cold plans, the checks."""
        self.functions.clear()
        self.cold_plans.clear()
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
        return (info == FEEDBACK and isinstance(game, (LQGame, ConvexGame, NonlinearGame))
                and self.refusal(game, info) is None)

    def refusal(self, game: Any, info: str) -> str | None:
        """Why ``game`` is refused for its cones (None: no cones, or not this backend's game)."""
        if not isinstance(game, (ConvexGame, NonlinearGame)):
            return None
        return cone_refusal(game, "ilq", "approximates each stage by an LQ game with "
                                         "linear constraints")

    def problem(self, game: StackedGame, models: tuple[PlayerModel, ...]) -> Problem:
        """The derivative functions of ``game`` with the leader and follower ``models`` (cached).

        Keyed by what the functions are built from, so that the games of a
        re-planning loop (:meth:`~stackopt.NonlinearGame.remaining`: the same
        dynamics and players on a shorter horizon) share them: nonlinear
        dynamics by their callable, sizes, horizon and time offset, a
        player's functions by its model, role, sizes, horizon and time offset.
        What compiles nothing is built at every call and not kept: linear
        dynamics (read from the game at every linearization) and players
        whose costs are quadratized in closed form (quadratic, unconstrained),
        so that the beliefs of an estimator, a new model at every update, do
        not push the compiled functions out.
        """
        cache = self.functions
        shape = (game.n, game.m_leader, tuple(game.m_followers), game.horizon,
                 game.time_offset)

        def kept(key: tuple[Any, ...], compiled: bool, build: Any) -> Any:
            return cache.get_or_build(key, build)[0] if compiled else build()

        leader = game.game.leader
        dyn = kept(("dyn", game.game.dynamics, *shape), game.linear is None,
                   lambda: DynamicsDerivatives(game))
        lead = kept(("player", leader, "leader", *shape), not closed_form(leader),
                    lambda: PlayerDerivatives(game, leader, "leader"))
        foll = kept(("followers", models, *shape), not all(map(closed_form, models)),
                    lambda: FollowersDerivatives(game, models))
        return Problem(dyn, lead, foll)

    def response(self, game: Any, x0: ArrayLike, result: Result, model: Any, *,
                 tol: float = DEFAULT_TOL, max_iter: int = DEFAULT_MAX_ITER,
                 penalty: tuple[float, float, float] = PENALTY) -> AffinePolicies | None:
        """Follower models' feedback (Nash) response to the leader policy of a result.

        The iteration of :meth:`plan` with the leader's announced affine
        policy fixed (``roles=("follower",)``), from the result's play.

        Parameters
        ----------
        game : LQGame, ConvexGame or NonlinearGame
            The game ``result`` was solved on.
        x0 : array_like, shape (n,)
        result : Result
            An ok feedback result (its leader policy is the announced one; its
            play is the first nominal).
        model : PlayerModel, or sequence
            The follower model that responds; with a sequence of followers,
            one model per follower (None: that TRUE follower), and the
            response is their feedback Nash response (stacked policies).
        tol, max_iter, penalty
            As for :meth:`plan`.

        Returns
        -------
        AffinePolicies or None
            The models' policies, the followers' rows stacked (those of the
            last iterate when the iteration did not converge; None when there
            is none).

        Raises
        ------
        GameError
            If ``result`` is not an ok feedback result, ``model`` does not fit
            or ``penalty`` is not a schedule
            (:func:`~stackopt.backends.ilq.starts.check_penalty`).
        """
        if game.has_follower_sequence:
            model = list(model)
        nl, models = follower_models(game, model, "model")
        if result.K_leader is None or not result.status.ok:
            raise GameError("response needs an ok feedback result")
        kL = result.k_leader if result.k_leader is not None else np.zeros(result.u_leader.shape)
        x0v = nl.check_x0(x0)
        stacked = StackedGame(nl)
        problem = self.problem(stacked, models)
        rep = iterate(problem, stacked, x0v, result.x, result.u_leader,
                      stacked_rows(result.u_follower), tol=tol, max_iter=int(max_iter),
                      leader=(result.K_leader, kL), roles=("follower",),
                      penalty=check_penalty(penalty))
        return policies_at(rep.last) if rep.last.approx is not None else None

    def start_rounds(self, game: Any, x0: ArrayLike, *, info: str = FEEDBACK,
                     belief: Any = None, starts: int = 1, seed: int = 0,
                     **options: Any) -> list[list[Any]] | None:
        r"""The starts of a multistart (:func:`stackopt.pipeline.starts.solve_from_starts`).

        ``starts > 1``: one round, the default start (``initial_guess`` when
        given, else the starts of :func:`~stackopt.backends.ilq.starts.iterate_from_starts`) and
        ``starts - 1`` seeded leader plans as ``initial_guess`` (uniform within
        the leader's bounds where both are finite, in a box of half-width
        :data:`~stackopt.backends.base.START_RADIUS` ``* max(1, |guess|)`` around the
        guess, zero by default, elsewhere).  None (one plan) otherwise.  Only
        the leader's own data enter a start.
        """
        if starts == 1 or not self.accepts(game, info):
            return None
        nl = to_nonlinear(game)
        T, mL = nl.horizon, nl.m_leader
        guess = options.get("initial_guess")
        center = np.zeros((T, mL)) if guess is None else \
            guessed_start(StackedGame(nl), nl.check_x0(x0), guess)[1]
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
            The game; its ``follower`` (one or a sequence) the TRUE follower(s).
        x0 : array_like, shape (n,)
        info : {"feedback"}
        belief : optional
            The follower model the leader optimizes against (a PlayerModel,
            a QuadraticCost for an LQGame); with a sequence of followers a
            sequence of them, one per follower (None: that TRUE follower).
            Default the truth.
        **options
            ``tol``, ``max_iter`` (LQ solves, default 200), ``verbose``,
            ``warm_start`` (a previous feedback Result: its policies played
            from ``x0`` are the first nominal, and its multipliers and
            penalty start the constraints' outer loop), ``initial_guess``
            (a leader plan (T, m_L): its rollout with the followers' controls
            at zero is the first nominal, :func:`~stackopt.backends.ilq.starts.guessed_start`),
            ``penalty`` (the augmented Lagrangian's schedule ``(initial, growth,
            largest)`` for the constraints, default
            :data:`~stackopt.backends.ilq.derivatives.PENALTY`; the module
            docstring: ``penalty=(1e9, 10, 1e12)`` for a result to differentiate).

        Returns
        -------
        Strategy
            Realized by :func:`stackopt.pipeline.realize_feedback.realize_feedback`
            (with a sequence of followers results carry lists, one entry per
            follower) into feedback policies (``leader_policy``,
            ``follower_policy``) and the realized play of the TRUE
            follower(s); ``stats.iterations`` the LQ solves,
            ``stats.extra["measure"]`` the final fixed-point measure,
            ``stats.extra["anticipated"]`` the play against the belief (the
            trajectory the leader's policy is the LQ equilibrium around, the
            followers' controls stacked).

        Notes
        -----
        A cold plan (no ``warm_start``, no ``initial_guess``, no log) is
        remembered by the backend instance (its last
        :data:`~stackopt.backends.ilq.backend.REMEMBERED_PLANS`,
        :func:`~stackopt.backends.ilq.backend.cold_key`): the same iteration
        asked again, e.g. under another TRUE follower, is answered with the same
        report and only realized anew.

        Raises
        ------
        NashNotUnique
            When the iteration of the believed (or the TRUE) followers fails on a
            singular stacked stage system: their Nash response to the leader's
            policy is not unique there.
        """
        if not self.accepts(game, info):
            raise GameError(f"the ilq backend solves feedback information on LQGame, "
                            f"ConvexGame or NonlinearGame, got {type(game).__name__} with "
                            f"info={info!r}")
        tol, max_iter, penalty = checked_options(self.name, options)
        nl, beliefs = follower_models(game, belief)
        x0v = nl.check_x0(x0)
        warm = check_warm_start(options.get("warm_start"), nl, info)
        start = time.perf_counter()
        stacked = StackedGame(nl)
        problem = self.problem(stacked, beliefs)
        warmed = replay_warm_start(stacked, x0v, warm, problem.dyn.roller) \
            if warm is not None and np.all(np.isfinite(warm.x)) else None
        if warmed is None and options.get("initial_guess") is not None:
            warmed = guessed_start(stacked, x0v, options["initial_guess"])
        verbose = bool(options.get("verbose"))

        def leader_iteration() -> tuple[IterationReport, list[str]]:
            return iterate_from_starts(
                problem, stacked, x0v, warmed, tol=tol, max_iter=int(max_iter),
                multipliers=None if warmed is None or warm is None
                else warm_multipliers(warm, problem, penalty), penalty=penalty,
                secants=None if warmed is None or warm is None else warm_secants(warm, stacked),
                log=IterationLog("ilq: the leader's policy against the belief", LOG_COLUMNS,
                                 verbose))

        # a cold iteration depends on no TRUE follower: the same plan under another truth
        # (the study's first plans) is the one remembered; a logged one is always run
        cold = None if warmed is not None or verbose else \
            cold_key(problem, stacked, x0v, tol, int(max_iter), penalty)
        if cold is None:
            report, tried = leader_iteration()
        else:
            (_, (report, tried)), _ = self.cold_plans.get_or_build(
                cold[0], lambda: (cold[1], leader_iteration()))
        _refuse_if_not_unique(report, "believed")
        it = report.last
        stats = SolverStats(self.name, method="iterated_lq", raw_status=report.outcome,
                            iterations=report.iterations)
        stats.extra.update(measure=it.measure, history=report.history, iteration_starts=tried,
                           violation=report.violation, regularization=it.regularization,
                           multipliers=report.multipliers,
                           secants=None if report.secants is None else replace(
                               report.secants, u_leader=it.u_leader),
                           anticipated={"x": it.x, "u_leader": it.u_leader,
                                        "u_follower": it.u_follower})
        strategy = Strategy(FEEDBACK, stats, x=it.x, u_leader=it.u_leader,
                            u_follower=it.u_follower,
                            status=STATUS_MAP.get(report.outcome, Status.SOLVER_ERROR))
        truth = all(b is f for b, f in zip(beliefs, nl.followers))
        policies = policies_at(it) if it.approx is not None else None
        mults = report.multipliers
        true_problem = problem if truth else self.problem(stacked, nl.followers)
        true_mults: list[dict[str, Multipliers]] = [mults]
        responded: list[Iterate | None] = [None]

        def approximate(x: FloatArray, uL: FloatArray, uF: FloatArray,
                        which: str) -> LQApproximation:
            # the iteration's own approximation around its last iterate (or the TRUE
            # followers' response's), when asked for exactly that one (same trajectory,
            # models and multipliers)
            last: Iterate | None
            if which == "belief" or truth:
                last, approximation, at = it, problem, mults
            else:
                last, approximation, at = responded[0], true_problem, true_mults[0]
            if last is not None and x is last.x and uL is last.u_leader \
                    and uF is last.u_follower and last.approx is not None:
                return last.approx
            return approximation.approximate(x, uL, uF, at)

        def respond(pol: AffinePolicies) -> tuple[Any, ...]:
            rep = iterate(true_problem, stacked, x0v, it.x, it.u_leader, it.u_follower,
                          tol=tol, max_iter=int(max_iter),
                          leader=(pol.K_leader, pol.k_leader), roles=("follower",),
                          penalty=penalty,
                          log=IterationLog("ilq: the TRUE followers' response", LOG_COLUMNS,
                                           verbose))
            true_mults[0] = rep.multipliers
            responded[0] = rep.last
            _refuse_if_not_unique(rep, "TRUE", (pol.K_leader, pol.k_leader))
            return response_play(rep)

        stats.solve_time = time.perf_counter() - start
        return strategy.realized_by("feedback", nl, x0v, policies=policies, beliefs=beliefs,
                                    approximate=approximate, respond=respond,
                                    belief_is_truth=truth)


__all__ = ["CACHE_SIZE", "REMEMBERED_PLANS", "ILQBackend", "cold_key"]
