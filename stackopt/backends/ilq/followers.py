r"""Iterated LQ with k followers: feedback Stackelberg equilibria, the followers in stage Nash.

The iteration of :mod:`stackopt.backends.ilq.backend` (linearize the dynamics,
quadratize every player's cost, solve the LQ feedback game with affine terms,
roll out with a line search; constraints through the same augmented
Lagrangian) with the followers' controls stacked,
:math:`u^F = (u^1, \dots, u^k)`: the LQ step is
:func:`stackopt.lq.affine.fse_affine` with one quadratic model per follower,
in which the followers play a simultaneous Nash at each stage, each seeing
:math:`x_t` and :math:`u^L_t` but not the others' controls of the stage
(the information pattern of :func:`stackopt.lq.followers.feedback_sweep`).

The stacking is a view of the game (:class:`_Stacked`): the iteration's
code sees one "follower" whose controls are the stacked ones, whose model is
the k followers' models (:class:`_FollowersDerivatives`: each follower's
cost quadratized in the whole :math:`z = (x, u^L, u^1, \dots, u^k)`, its
constraints on its own controls, the multipliers of all of them stacked).
The backend computes the leader's policy against the believed followers;
:func:`stackopt.pipeline.realize.realize_feedback_followers` realizes the TRUE
followers' Nash response (their own iterated-LQ feedback Nash response to the
announced leader policy) and checks the fixed points.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ...exceptions import GameError
from ...games.convex import PlayerModel
from ...games.lqgame import LQGame
from ...games.nonlinear import NonlinearGame, to_nonlinear
from ...lq.affine import (
    LQApproximation,
    NashSingularError,
    NotConvexError,
    QuadraticModel,
    fse_affine,
)
from ...lq.followers import not_unique
from ...residuals.general import AffinePolicies
from ...result import Result, SolverStats, Status
from ...strategy import FEEDBACK, Strategy
from ..base import check_warm_start
from .iteration import (
    STATUS_MAP,
    DynamicsDerivatives,
    IterationReport,
    Multipliers,
    PlayerDerivatives,
    Problem,
    checked_options,
    deviation_leader,
    guessed_start,
    iterate,
    iterate_from_starts,
    policies_at,
    response_play,
)

FloatArray = NDArray[np.float64]


class _Stacked:
    """A k-follower NonlinearGame seen with one follower whose controls stack theirs.

    What the iteration of :mod:`~stackopt.backends.ilq.backend` reads of a game:
    sizes, ``dynamics`` (here on the stacked controls), ``step``,
    ``rollout`` and ``linear`` (its ``B_follower`` already stacked).
    """

    def __init__(self, game: NonlinearGame) -> None:
        self.game = game
        self.n, self.m_leader, self.horizon = game.n, game.m_leader, game.horizon
        self.m_follower = sum(game.m_followers)
        self.time_offset, self.linear = game.time_offset, game.linear

    def dynamics(self, x: Any, u_leader: Any, u_follower: Any, t: int) -> Any:
        """The game's dynamics, the stacked controls split into the followers' list."""
        return self.game.dynamics(x, u_leader, self.game._controls(u_follower), t)

    def step(self, x: FloatArray, u_leader: FloatArray, u_follower: FloatArray,
             t: int) -> FloatArray:
        """:meth:`NonlinearGame.step` (it takes the stacked controls)."""
        return self.game.step(x, u_leader, u_follower, t)

    def rollout(self, x0: ArrayLike, u_leader: ArrayLike, u_follower: ArrayLike) -> FloatArray:
        """:meth:`NonlinearGame.rollout` (it takes the stacked controls)."""
        return self.game.rollout(x0, u_leader, u_follower)


class _FollowersDerivatives:
    """The k followers as the iteration's one follower: models, constraints, multipliers.

    Follower j's augmented cost is quadratized by its own
    :class:`~stackopt.backends.ilq.iteration.PlayerDerivatives` (its functions get its
    own controls, its constraints are on them); their constraint rows, and so
    the multipliers, are stacked in follower order.
    """

    role = "follower"

    def __init__(self, view: _Stacked, models: tuple[PlayerModel, ...]) -> None:
        cuts = np.cumsum((0, *view.game.m_followers))
        self.parts = [PlayerDerivatives(view, model, "follower",  # type: ignore[arg-type]
                                         slice(int(cuts[j]), int(cuts[j + 1])))
                      for j, model in enumerate(models)]
        self.p = sum(d.p for d in self.parts)
        self.q = sum(d.q for d in self.parts)
        self.sizes = self.parts[0].sizes
        self._rows = (np.cumsum((0, *(d.p for d in self.parts))),
                      np.cumsum((0, *(d.q for d in self.parts))))

    def _split(self, mult: Multipliers, j: int) -> Multipliers:
        """Follower j's rows of the stacked multipliers (one penalty for all)."""
        g, h = self._rows
        rows = slice(int(g[j]), int(g[j + 1]))
        return Multipliers(mult.lam[rows], mult.nu[int(h[j]):int(h[j + 1])], mult.rho,
                           mult.eps, None if mult.clamp is None else mult.clamp[rows])

    def quadratize(self, x: FloatArray, uL: FloatArray, uF: FloatArray,
                   mult: Multipliers) -> tuple[QuadraticModel, ...]:
        """Every follower's quadratic model at a trajectory."""
        return tuple(d.quadratize(x, uL, uF, self._split(mult, j))
                     for j, d in enumerate(self.parts))

    def constraints(self, x: FloatArray, uL: FloatArray,
                    uF: FloatArray) -> tuple[FloatArray, FloatArray]:
        """The followers' constraint values, stacked: ``g`` (p, T) and ``h`` (q, T)."""
        values = [d.constraints(x, uL, uF) for d in self.parts]
        return np.vstack([g for g, _ in values]), np.vstack([h for _, h in values])


class _FollowersProblem(Problem):
    """The game with the leader and k follower models: approximations with k follower models."""

    def __init__(self, dynamics: DynamicsDerivatives, leader: PlayerDerivatives,
                 followers: _FollowersDerivatives, sizes: tuple[int, ...]) -> None:
        super().__init__(dynamics, leader, followers)  # type: ignore[arg-type]
        self.sizes = sizes

    def approximate(self, x: FloatArray, uL: FloatArray, uF: FloatArray,
                    mults: dict[str, Multipliers]) -> LQApproximation:
        """The LQ approximation around a trajectory, one quadratic model per follower."""
        A, BL, BF, f = self.dyn.linearize(x, uL, uF)
        lead = self.players["leader"].quadratize(x, uL, uF, mults["leader"])
        followers = self.players["follower"].quadratize(x, uL, uF, mults["follower"])
        return LQApproximation(A, BL, BF, f - x[1:], lead, followers[0],  # type: ignore[index]
                               followers, self.sizes)  # type: ignore[arg-type]


def _problem(backend: Any, source: Any, view: _Stacked,
             models: tuple[PlayerModel, ...]) -> _FollowersProblem:
    """The derivative functions of the game with the leader and ``models`` (cached)."""
    game = view.game
    cache = backend.functions
    dyn, _ = cache.get_or_build(("dyn followers", source),
                                lambda: DynamicsDerivatives(view))  # type: ignore[arg-type]
    lead, _ = cache.get_or_build(("player followers", source, game.leader, "leader"),
                                 lambda: PlayerDerivatives(view,  # type: ignore[arg-type]
                                                           game.leader, "leader"))
    foll, _ = cache.get_or_build(("followers", source, models),
                                 lambda: _FollowersDerivatives(view, models))
    return _FollowersProblem(dyn, lead, foll, game.m_followers)


def _beliefs(game: Any, belief: Any) -> tuple[NonlinearGame, tuple[PlayerModel, ...]]:
    """The game as a NonlinearGame and one checked follower model per follower."""
    if isinstance(game, LQGame):
        costs = game.check_beliefs(belief)
        nl = NonlinearGame.from_lq(game)
        return nl, tuple(truth if cost is true else PlayerModel.from_quadratic(cost, "follower")
                         for cost, true, truth in zip(costs, game.followers, nl.followers))
    # a ConvexGame's follower models are its NonlinearGame's (from_convex keeps them)
    nl = to_nonlinear(game)
    return nl, tuple(game.check_beliefs(belief))


def _replay_followers(game: NonlinearGame, x0: FloatArray,
            warm: Result) -> tuple[FloatArray, FloatArray, FloatArray]:
    """A warm start's trajectory (followers stacked): its policies played from ``x0``."""
    uFs = np.hstack(warm.u_follower)  # type: ignore[call-overload]
    x, uL = warm.x.copy(), warm.u_leader.copy()
    x[0] = x0
    if warm.K_leader is None or warm.K_follower is None or warm.policy_dynamics is None:
        return x, uL, uFs
    uF = uFs.copy()
    k = game.n_followers
    with np.errstate(all="ignore"):
        for t in range(game.horizon):
            uL[t] = warm.leader_policy(t, x[t])
            uF[t] = np.concatenate([warm.follower_policy(t, x[t], uL[t], j) for j in range(k)])
            x[t + 1] = game.step(x[t], uL[t], uF[t], t)
    if not np.all(np.isfinite(x)):
        x, uL, uF = warm.x.copy(), warm.u_leader.copy(), uFs
        x[0] = x0
    return x, uL, uF


def _refuse_if_not_unique(report: IterationReport, who: str,
                          leader: tuple[FloatArray, FloatArray] | None = None) -> None:
    """Raise NashNotUnique when an iteration failed on a singular followers' stage Nash.

    Around its last iterate, the LQ step without regularization: a singular
    stacked stage system there means the followers' response to the leader's
    (approximate) policy is not unique, which no iteration can resolve.
    """
    it = report.last
    if report.outcome == "converged" or it.approx is None:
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


def respond_followers(backend: Any, game: Any, x0: ArrayLike, result: Result,
                      models: Any, *, tol: float, max_iter: int) -> AffinePolicies | None:
    """Modelled followers' feedback Nash response to the leader policy of a k-follower result.

    The iteration of :func:`plan_followers` with the leader's announced
    affine policy fixed (``roles=("follower",)``), from the result's play.

    Parameters
    ----------
    backend : ILQBackend
    game : ConvexGame, NonlinearGame or LQGame
        With a sequence of followers; the game ``result`` was solved on.
    x0 : array_like, shape (n,)
    result : Result
        An ok feedback result (its leader policy is the announced one).
    models : sequence
        One follower model per follower (None: that TRUE follower).
    tol, max_iter
        As for :meth:`~stackopt.backends.ilq.backend.ILQBackend.plan`.

    Returns
    -------
    AffinePolicies or None
        The followers' stacked policies (of the last iterate when the
        iteration did not converge; None when there is none).

    Raises
    ------
    GameError
        If ``result`` is not an ok feedback result or ``models`` does not fit.
    """
    if result.K_leader is None or not result.status.ok:
        raise GameError("response needs an ok feedback result")
    nl, beliefs = _beliefs(game, list(models))
    view = _Stacked(nl)
    x0v = nl.check_x0(x0)
    kL = result.k_leader if result.k_leader is not None else np.zeros(result.u_leader.shape)
    problem = _problem(backend, game, view, beliefs)
    rep = iterate(problem, view, x0v, result.x, result.u_leader,  # type: ignore[arg-type]
                  np.hstack(result.u_follower), tol=tol, max_iter=int(max_iter),  # type: ignore[call-overload]
                  leader=(result.K_leader, kL), roles=("follower",))
    return policies_at(rep.last) if rep.last.approx is not None else None


def plan_followers(backend: Any, game: Any, x0: ArrayLike, *, info: str = FEEDBACK,
                    belief: Any = None, **options: Any) -> Strategy:
    """Solve a game with a sequence of followers under feedback information by iterated LQ.

    Parameters
    ----------
    backend : ILQBackend
        Its cache holds the derivative functions.
    game : LQGame, ConvexGame or NonlinearGame
        With a sequence of followers (the TRUE ones).
    x0 : array_like, shape (n,)
    info : {"feedback"}
    belief : sequence of (PlayerModel or None), optional
        One model per follower the leader plans against (None: that TRUE
        follower; QuadraticCosts for an LQGame); default every truth.
    **options
        As for :meth:`~stackopt.backends.ilq.backend.ILQBackend.plan`.

    Returns
    -------
    Result
        ``u_follower``, ``follower_cost`` and ``K_follower`` lists (one entry
        per follower); ``follower_policy(t, x, u_leader, j)`` follower j's
        policy; residuals per follower (``follower[j]_fixed_point``,
        ``follower[j]_feasibility``).  One follower (a one-element sequence)
        is solved as the two-player game, with list-valued fields.

    Raises
    ------
    NashNotUnique
        When the iteration of the believed (or the TRUE) followers fails on a
        singular stacked stage system: their Nash response to the leader's
        policy is not unique there.
    """
    if not backend.accepts(game, info):
        raise GameError(f"the ilq backend solves feedback information on LQGame, "
                        f"ConvexGame or NonlinearGame, got {type(game).__name__} with "
                        f"info={info!r}")
    tol, max_iter = checked_options(backend.name, options)
    nl, beliefs = _beliefs(game, belief)
    x0v = nl.check_x0(x0)
    warm = check_warm_start(options.get("warm_start"), nl, info)
    start = time.perf_counter()
    view = _Stacked(nl)
    problem = _problem(backend, game, view, beliefs)
    warmed = _replay_followers(nl, x0v, warm) if warm is not None and np.all(np.isfinite(warm.x)) \
        else None
    if warmed is None and options.get("initial_guess") is not None:
        warmed = guessed_start(view, x0v, options["initial_guess"])
    report, tried = iterate_from_starts(problem, view, x0v, warmed,  # type: ignore[arg-type]
                                        tol=tol, max_iter=int(max_iter))
    _refuse_if_not_unique(report, "believed")
    it = report.last
    stats = SolverStats(backend.name, method="iterated_lq", raw_status=report.outcome,
                        iterations=report.iterations)
    stats.extra.update(measure=it.measure, history=report.history, iteration_starts=tried,
                       violation=report.violation, regularization=it.regularization,
                       anticipated={"x": it.x, "u_leader": it.u_leader,
                                    "u_follower": it.u_follower})
    strategy = Strategy(FEEDBACK, stats, x=it.x, u_leader=it.u_leader, u_follower=it.u_follower,
                        status=STATUS_MAP.get(report.outcome, Status.SOLVER_ERROR))
    truth = all(b is f for b, f in zip(beliefs, nl.followers))
    policies = policies_at(it) if it.approx is not None else None
    mults = report.multipliers
    true_problem = problem if truth else _problem(backend, game, view, nl.followers)
    true_mults: list[dict[str, Multipliers]] = [mults]

    def approximate(x: FloatArray, uL: FloatArray, uF: FloatArray,
                    which: str) -> LQApproximation:
        if which == "belief":
            return problem.approximate(x, uL, uF, mults)
        return true_problem.approximate(x, uL, uF, true_mults[0])

    def respond(pol: AffinePolicies) -> tuple[Any, ...]:
        rep = iterate(true_problem, view, x0v, it.x, it.u_leader,  # type: ignore[arg-type]
                      it.u_follower, tol=tol, max_iter=int(max_iter),
                      leader=(pol.K_leader, pol.k_leader), roles=("follower",))
        true_mults[0] = rep.multipliers
        _refuse_if_not_unique(rep, "TRUE", (pol.K_leader, pol.k_leader))
        return response_play(rep)

    stats.solve_time = time.perf_counter() - start
    return strategy.realized_by("feedback", nl, x0v, policies=policies,
                                beliefs=beliefs, approximate=approximate, respond=respond,
                                belief_is_truth=truth)


__all__ = ["respond_followers", "plan_followers"]
