r"""CasADi backend: the open-loop Stackelberg game with the follower replaced by its KKT system.

Formulation (multiple shooting).  The decision variables are the states
:math:`x_1, \dots, x_T`, both players' controls, and the follower's
multipliers: costates :math:`p_{t+1}` of the dynamics, :math:`\lambda_t \ge 0`
of its inequalities :math:`g_t(x_t, u^F_t) \le 0` (control bounds, affine rows,
convex callables) and :math:`\nu_t` of its affine equalities :math:`h_t = 0`.
With the follower's Lagrangian

.. math::

    \mathcal L^F = \phi^F(x_T) + \sum_{t=0}^{T-1} \Big[\ell^F_t(x_t, u^L_t, u^F_t)
    + p_{t+1}^\top (A_t x_t + B^L_t u^L_t + B^F_t u^F_t - x_{t+1})
    + \lambda_t^\top g_t + \nu_t^\top h_t\Big],

the leader solves

.. math::

    \min\ J^L \quad \text{s.t.}\quad \text{dynamics},\quad
    \nabla_{u^F_t} \mathcal L^F = 0,\ \nabla_{x_{t}} \mathcal L^F = 0\ (t = 1..T),\quad
    g_t \le 0,\ h_t = 0,\ \lambda_t \ge 0,\ \lambda_{t,i}\, g_{t,i} \ge -\varepsilon,

plus its own constraints (a :class:`~stackopt.Bilevel` leader of the
follower's ``duals`` sees its multipliers :math:`\lambda, \nu` there:
:func:`~stackopt.backends.casadi.nlp.follower_duals`).  Without follower
inequalities this is a smooth
NLP (one IPOPT solve; for LQ data a convex equality-constrained QP).  With
them it is an MPCC, solved by Scholtes' relaxation: IPOPT solves it for a
decreasing schedule of :math:`\varepsilon` (default
:data:`~stackopt.backends.casadi.solver.DEFAULT_SCHEDULE`, from :math:`10^{-1}`
to :math:`10^{-8}`), each solve warm-started from the previous one.

Status.  IPOPT's ``return_status`` goes through
:data:`~stackopt.backends.casadi.solver.STATUS_MAP` (the claim);
the backend returns the leader's plan with the leader NLP's KKT residuals
(``CasadiKKTBackend.solve``), and the shared pipeline
(:func:`stackopt.pipeline.realize_convex.realize_convex`) plays, checks and grades it with the
``tol`` option, as for every backend.  A schedule stopping at a large
:math:`\varepsilon` leaves the belief's complementarity at about that
:math:`\varepsilon`: graded, never a silent success.  Exceptions raised by
casadi (a misspelled IPOPT option, say) are re-raised as
:class:`~stackopt.BackendError`.

The KKT conditions characterize the follower's best response exactly when
its problem is convex in its OWN decision :math:`u^F` (for the given
:math:`x_0` and leader plan; strict convexity is not needed: an LP follower's
KKT conditions are necessary and sufficient too, and a non-unique response
follows the optimistic convention of :mod:`stackopt.pipeline.realize`).  The check is
exact for a quadratic follower with affine constraints (:math:`Q^F, Q^F_T
\succeq 0`, :math:`R^F \succ 0`: Assumption 1 of the paper, validated with
the model); otherwise the Hessians of its cost and nonlinear constraint rows,
composed with the affine map from :math:`u^F` to the states, are checked at
the solution and at seeded points around it
(:class:`~stackopt.backends.casadi.checks.Convexity`).  A non-convex follower raises
:class:`~stackopt.GameError` naming the function
and the point, unless ``check_convexity=False``.

Caching.  The NLP (and the IPOPT instance) is built once per game structure
(dynamics, horizon, the leader, the belief's constraint pattern) and re-solved
with :math:`x_0` and, for a quadratic belief, its :math:`Q, R, Q_T` as CasADi
parameters.  A general (non-quadratic) belief is cached per model object.

Nonlinear dynamics.  A :class:`~stackopt.NonlinearGame` is formulated the
same way with its own dynamics :math:`x_{t+1} = f_t(x_t, u^L_t, u^F_t)` in
place of :math:`A_t x_t + B^L_t u^L_t + B^F_t u^F_t` (in the Lagrangian and
the dynamics rows).  Its follower's problem is not convex, so the KKT
conditions only make the anticipated response stationary: the solution is a
local Stackelberg equilibrium, and the convexity check is replaced by a
second-order check of the follower's response
(:class:`~stackopt.backends.casadi.checks.SecondOrder`: the reduced Hessian of its Lagrangian
positive definite on the null space of the
dynamics and its active constraints), reported as ``belief_second_order``
(the anticipated response) and ``follower_second_order`` (the TRUE
follower's realized one) and graded with the other residuals.  The TRUE
follower's response is its own NLP solved from the anticipated play (a local
minimum near it; no global check).

The follower in the result.  The TRUE follower's response to the plan is its
own convex problem at fixed :math:`u^L`, solved as a plain NLP by IPOPT (built
once and cached; ``CasadiKKTBackend.responder``), or in closed form for an
unconstrained quadratic follower; the anticipated response is played when it
is optimal for the TRUE follower too (the optimistic convention, see
:mod:`stackopt.pipeline.realize`).

One formulation for 1 and k followers.  The leader's NLP above is the
k-follower one (:meth:`~stackopt.backends.casadi.followers.FollowersProblem.general`:
every believed follower's KKT system stacked, each built by
:func:`~stackopt.backends.casadi.nlp.follower_system` in its own controls,
the others' entering the shared dynamics) with k = 1; its homotopy, its
residuals (:func:`~stackopt.backends.casadi.solver.leader_kkt_residuals`),
its convexity and second-order checks are those of every k.  With k
followers the plan is realized against the TRUE followers' Nash response
(:func:`~stackopt.pipeline.realize_convex.realize_convex`).  Open-loop LQ
games with k followers, and convex games of quadratic followers with
constant bounds, take the same formulation in whole-horizon MX expressions
with every follower's weights as parameters
(:class:`~stackopt.backends.casadi.followers.FollowersProblem`: built in a
tenth of the time of the stage-by-stage SX form at n = 8, T = 100).
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Generator, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ...exceptions import GameError
from ...games.bilevel import Bilevel
from ...games.convex import ConvexGame
from ...games.followers import require_single_follower
from ...games.lqgame import LQGame
from ...games.nonlinear import NonlinearGame
from ...games.player import PlayerModel
from ...games.pricing import pricing_of
from ...games.validation import check_int
from ...residuals import DEFAULT_TOL, check_tol
from ...result import Result, SolverStats, Status
from ...strategy import Strategy, best_from_starts, verification_starts, warn
from ..base import (
    IterationLog,
    check_max_iter,
    check_options,
    check_warm_start,
    lq_beliefs,
    lq_followers_game,
    plan_lq_followers,
)
from .checks import exact_convexity
from .followers import FollowersProblem
from .homotopy import HOMOTOPY_COLUMNS, Homotopy, Iterate, homotopy_steps, run_to_end
from .nlp import (
    OLGame,
    bounded_followers_game,
    bounds_only,
    follower_duals,
    game_key,
    parametric,
)
from .response import OwnProblem, best_response_cost
from .solver import (
    DEFAULT_SCHEDULE,
    OPEN_LOOP,
    REFINE_SCHEDULE,
    FloatArray,
    map_status,
    model_key,
    options_key,
    run_solver,
    structure_key,
)
from .starts import LeaderStarts, Start, plans


class CasadiKKTBackend(LeaderStarts):
    """Open-loop Stackelberg games by KKT substitution of the follower (CasADi + IPOPT).

    Accepts :class:`~stackopt.games.convex.ConvexGame`, :class:`~stackopt.LQGame`
    (converted exactly) and :class:`~stackopt.NonlinearGame` (a local
    equilibrium, second-order checked) under open-loop information.  See the module docstring
    for the formulation; :meth:`plan` for the options.
    """

    name = "casadi"
    required_modules: tuple[str, ...] = ("casadi",)
    extra = "casadi"
    #: IPOPT's KKT point of the leader's NLP (an MPCC's checked B-stationary): for a
    #: non-convex leader problem not necessarily a minimum.
    leader_optimality = "stationary"
    #: Takes ``check_convexity`` itself: it also checks the open-loop problem's whole
    #: Hessian around its solution (:class:`~stackopt.backends.casadi.checks.Convexity`).
    checks_convexity = True

    def accepts(self, game: Any, info: str) -> bool:
        """Open-loop information on an LQGame, a ConvexGame, a NonlinearGame or a Bilevel.

        A game with a sequence of followers too (their stacked KKT systems,
        :mod:`~stackopt.backends.casadi.followers`).
        """
        if getattr(game, "has_follower_sequence", False):
            # k followers: casadi.followers (every open-loop LQ, convex or nonlinear game)
            return info == OPEN_LOOP and (lq_followers_game(game) is not None
                                          or isinstance(game, (ConvexGame, NonlinearGame)))
        return (isinstance(game, (LQGame, ConvexGame, NonlinearGame, Bilevel))
                and info == OPEN_LOOP and not getattr(game, "has_follower_sequence", False))

    def clear_cache(self) -> None:
        """Forget every built NLP, and the solving layer's follower checks kept here."""
        self._leader_cache.clear()
        self._response_cache.clear()
        self._game_cache.clear()
        self._system_cache.clear()
        checks = getattr(self, "follower_checks", None)
        if checks is not None:
            checks.clear_cache()

    @property
    def cache_size(self) -> int:
        """Number of built NLPs held (leader problems and follower responses)."""
        return len(self._leader_cache) + len(self._response_cache)

    def leader_problem(self, game: OLGame, belief: PlayerModel, name: str = "belief",
                       check_convexity: bool = True,
                       solver_options: dict[str, Any] | None = None
                       ) -> tuple[FollowersProblem, bool]:
        """The built (cached) leader NLP of ``game`` against ``belief``, and whether cached.

        The k-follower formulation with k = 1
        (:meth:`~stackopt.backends.casadi.followers.FollowersProblem.general`),
        the belief's plain quadratic weights as parameters, and its IPOPT
        instances built with it (bad options raise here: nothing half-built
        is cached).
        """
        opts = dict(solver_options or {})
        weights = parametric(belief)
        check_hessian = check_convexity and not exact_convexity(belief) \
            and not isinstance(game, NonlinearGame)
        key = (game_key(game, game.leader, belief), model_key(game.leader, False),
               model_key(belief, weights),
               check_hessian, options_key(opts))
        def build() -> FollowersProblem:
            prob = FollowersProblem.general(
                game, (belief,), (name,), opts, check_convexity, (weights,),
                self.follower_system_of(game, belief, name, check_hessian))
            prob.build_solvers()
            return prob

        return self._leader_cache.get_or_build(key, build)

    def leader_solution(self, game: ConvexGame, belief: PlayerModel, x0: ArrayLike, *,
                        check_convexity: bool = True,
                        solver_options: dict[str, Any] | None = None
                        ) -> tuple[FollowersProblem, FloatArray, FloatArray, FloatArray,
                                   FloatArray, Status]:
        r"""The leader's KKT-substituted NLP against ``belief``, one IPOPT solve from zero.

        The smooth case of :func:`~stackopt.solve` (a belief without inequalities: no
        homotopy), used by the sensitivities; returns the built problem,
        IPOPT's solution ``w``, the parameters ``p``, the multipliers and the status.
        """
        prob, _ = self.leader_problem(game, belief, "belief", check_convexity, solver_options)
        pval = prob.parameters(game.check_x0(x0), [belief])
        zeros_w, zeros_g = np.zeros(prob.layout.total), np.zeros(prob.ncon)
        sol = run_solver(prob.solver, "the leader problem", x0=zeros_w, p=pval, lbx=prob.lbx,
                          ubx=prob.ubx, lbg=prob.lbg, ubg=prob.ubg, lam_x0=zeros_w,
                          lam_g0=zeros_g)
        status = map_status(str(prob.solver.stats().get("return_status", "unknown")))
        return (prob, np.asarray(sol["x"]).ravel(), pval, np.asarray(sol["lam_g"]).ravel(),
                np.asarray(sol["lam_x"]).ravel(), status)

    def realized_cost_sensitivity(self, game: ConvexGame, x0: ArrayLike, tau: int,
                                  belief_model: PlayerModel | None = None, *,
                                  check_convexity: bool = True,
                                  solver_options: dict[str, Any] | None = None) -> Any:
        r"""The realized cost of an OL belief update at :math:`\tau`, with its exact gradient.

        :math:`J(b^1, b^2)` of :func:`stackopt.simulate_belief_update` on a
        :class:`~stackopt.ConvexGame` with this backend, as a function of the
        two quadratic beliefs' data, differentiated exactly through this
        backend's NLP solutions (implicit differentiation,
        :mod:`stackopt.backends.casadi.sensitivity`).

        Parameters
        ----------
        game : ConvexGame
        x0 : array_like, shape (n,)
        tau : int
            Update time in ``1..T`` (``T``: no update).
        belief_model : PlayerModel, optional
            Whose constraints the beliefs keep (default: the true follower).
        check_convexity : bool
        solver_options : dict, optional
            IPOPT options.

        Returns
        -------
        RealizedCostSensitivity
            ``evaluate(b1, b2, gradient=True)`` gives the cost and its gradient.
        """
        from .sensitivity import RealizedCostSensitivity

        return RealizedCostSensitivity(game, x0, tau, belief_model, backend=self,
                                       check_convexity=check_convexity,
                                       solver_options=solver_options)

    def plan(self, game: Any, x0: ArrayLike, *, info: str = OPEN_LOOP, belief: Any = None,
             tol: float = DEFAULT_TOL, max_iter: int | None = None, verbose: bool = False,
             warm_start: Result | None = None, check_convexity: bool = True,
             schedule: Sequence[float] | None = None,
             solver_options: dict[str, Any] | None = None, initial_guess: Any = None,
             second_order_restarts: int = 2, **options: Any) -> Strategy:
        r"""The leader's open-loop plan from the KKT-substituted NLP, against its belief.

        :func:`stackopt.solve` realizes it against the TRUE follower
        (:func:`stackopt.pipeline.realize_convex.realize_convex`), checks and grades it; its
        starts (``starts``, ``seed`` and the fallbacks of a nonlinear solve)
        are proposed by ``start_rounds``.

        Parameters
        ----------
        game : ConvexGame, LQGame or NonlinearGame
        x0 : array_like, shape (n,)
        info : {"open_loop"}
            Feedback information is not handled here: it is solved in closed
            form for LQ games by ``backend="lq"``.
        belief : PlayerModel, optional
            The follower model the leader optimizes against (a
            :class:`~stackopt.QuadraticCost` for an LQGame); default the truth.
        tol : float
            The largest relative residual of an ``optimal`` result (default
            :data:`~stackopt.residuals.DEFAULT_TOL`).  IPOPT's own convergence
            tolerances are in :data:`~stackopt.backends.casadi.solver.IPOPT_DEFAULTS`
            (``solver_options``).
        max_iter : int, optional
            IPOPT's iteration limit (default 1000), per homotopy step.
        verbose : bool
            IPOPT's log (print_level 5) and the result's summary.
        warm_start : Result, optional
            A previous result of this game: its plan, states and follower
            controls start IPOPT (multipliers from zero).  On a NonlinearGame
            without ``initial_guess``: the believed follower's response to its
            plan, with that response's multipliers, and when that solve is not
            ok the cold start, then a seeded multistart of
            :data:`~stackopt.backends.casadi.starts.FALLBACK_STARTS` points
            (``stats.extra["fallbacks"]``: the
            statuses of the attempts before the returned one); with k
            followers their Nash response.  A ConvexGame with k followers:
            the warm plan with the believed followers' Nash response to it and
            its multipliers (the warm play when that response fails).
        check_convexity : bool
            Refuse a non-convex follower (see the module docstring).
        schedule : sequence of float, optional
            Scholtes relaxation parameters :math:`\varepsilon`, decreasing
            (default :data:`~stackopt.backends.casadi.solver.DEFAULT_SCHEDULE`,
            continued along :data:`~stackopt.backends.casadi.solver.REFINE_SCHEDULE`
            while the solution still moves); used only when the
            belief has inequality constraints.
        solver_options : dict, optional
            IPOPT options under their IPOPT names, passed through (over
            :data:`~stackopt.backends.casadi.solver.IPOPT_DEFAULTS`).  Options casadi or IPOPT
            reject raise
            :class:`~stackopt.BackendError` (the casadi exception as ``__cause__``).
        initial_guess : array_like or (array_like, array_like), optional
            Where IPOPT starts: the leader's plan (T, m_L), or a pair (plan,
            anticipated follower controls (T, m_F); with k followers their k
            arrays (T, m_j) or the stacked (T, sum m_j)); the states are
            rolled out from it (an open-loop LQ game with k followers: checked,
            its one exact solution needs no start).  Default zeros (or
            ``warm_start``); on a NonlinearGame the zero
            plan with the believed follower's response to it and its
            multipliers (a point that satisfies the KKT rows, where the zero
            start can end in IPOPT's restoration failure), with the fallbacks
            of ``warm_start``.
        starts : int
            Multistart: solve from this many points (the first one is
            ``initial_guess``, the others seeded random points: uniform within
            the bounds where both are finite, in a box of half-width
            :data:`~stackopt.backends.base.START_RADIUS` ``* max(1, |guess|)`` around the guess
            elsewhere), each on the believed followers' response to its plan,
            and keep the ``optimal`` result of lowest anticipated leader cost
            (or the best ``ok`` one when none is optimal); for 1 and k
            followers.  A start that cannot win is stopped after a homotopy
            step (:meth:`plan_steps`, :mod:`stackopt.pipeline.screen`).
            ``stats.extra["starts"]`` says how many succeeded.
        seed : int
            Seed of the multistart points.
        second_order_restarts : int
            NonlinearGame with one follower: when the anticipated response fails its second-order
            check (the leader's NLP found a plan whose believed response is a
            saddle), the leader's NLP is re-solved, at most this many times,
            from the plan and the believed follower's local minimum near that
            saddle
            (:meth:`~stackopt.backends.casadi.response.FollowerResponses.follower_response`);
            the first restart that gives an ok result is returned, else the original one, graded.
            ``stats.extra["second_order_restarts"]`` says how many ran.

        Returns
        -------
        Result
            The leader's checks: ``leader_stationarity`` (the gradient of the
            leader NLP's Lagrangian), ``leader_constraints`` (the NLP's
            constraints: dynamics, the belief's KKT system, the leader's rows,
            relative to :math:`\max(1, |w|)`) and ``belief_complementarity``
            (:math:`\max_i \max(0, -\lambda_i g_i)` relative to
            :math:`\max(1, |\lambda| |g|)`: what a Scholtes schedule stopping at
            :math:`\varepsilon > 0` leaves), ``belief_second_order`` on a
            NonlinearGame (:class:`~stackopt.backends.casadi.checks.SecondOrder`), plus the
            pipeline's (see
            :func:`~stackopt.pipeline.realize_convex.realize_convex`).  ``stats.extra`` holds
            ``build_time``, ``cached``, the homotopy log and the
            follower-response report.
        """
        return run_to_end(self.plan_steps(
            game, x0, info=info, belief=belief, tol=tol, max_iter=max_iter, verbose=verbose,
            warm_start=warm_start, check_convexity=check_convexity, schedule=schedule,
            solver_options=solver_options, initial_guess=initial_guess,
            second_order_restarts=second_order_restarts, **options))

    def plan_steps(self, game: Any, x0: ArrayLike, *, info: str = OPEN_LOOP,
                   belief: Any = None, tol: float = DEFAULT_TOL, max_iter: int | None = None,
                   verbose: bool = False, warm_start: Result | None = None,
                   check_convexity: bool = True, schedule: Sequence[float] | None = None,
                   solver_options: dict[str, Any] | None = None, initial_guess: Any = None,
                   second_order_restarts: int = 2, **options: Any
                   ) -> Generator[Iterate, None, Strategy]:
        """:meth:`plan` step by step: yields each solved homotopy step, returns the plan.

        The :class:`~stackopt.backends.casadi.homotopy.Iterate` of each step of
        the leader's homotopy (none for a plan without one: an equality QP, k
        followers); run to its end it is :meth:`plan`, the same solves.  The
        multistart of :func:`stackopt.pipeline.starts.solve_from_starts` stops
        a start between steps when it cannot win.
        """
        check_options(self.name, {**options, "tol": tol, "max_iter": max_iter,
                                  "verbose": verbose},
                      ("check_convexity", "schedule", "solver_options", "initial_guess",
                       "second_order_restarts"))
        if getattr(game, "has_follower_sequence", False):
            lq = lq_followers_game(game)
            if lq is None and isinstance(game, (ConvexGame, NonlinearGame)):
                return self._plan_convex_followers(game, x0, info, belief, dict(
                    tol=tol, max_iter=max_iter, schedule=schedule,
                    solver_options=solver_options, warm_start=warm_start,
                    check_convexity=bool(check_convexity), initial_guess=initial_guess,
                    verbose=verbose))
            if lq is None:
                raise GameError(f"the casadi backend solves games with several followers "
                                f"given as an LQGame, a ConvexGame or a NonlinearGame, got "
                                f"{type(game).__name__}")
            return self._plan_followers(lq, x0, info, lq_beliefs(game, belief), dict(
                max_iter=max_iter, warm_start=warm_start, solver_options=solver_options,
                initial_guess=initial_guess))
        require_single_follower(game, "the casadi backend")
        restarts = check_int(second_order_restarts, "second_order_restarts", 0)
        if isinstance(game, Bilevel):
            raise GameError("a Bilevel problem is planned as its one-stage game: "
                            "call stackopt.solve(problem, backend='casadi')")
        tol = check_tol(tol)
        if info != OPEN_LOOP:
            raise GameError(f"the casadi backend solves info='open_loop' only, got {info!r}; "
                            f"feedback information is solved in closed form for LQGame: "
                            f"backend='lq'")
        truth_given = belief is None
        cgame, bmodel = self.open_loop(game, belief)
        truth = truth_given or bmodel is cgame.follower
        name = "follower" if truth else "belief"
        x0v = cgame.check_x0(x0)
        eps_list = self._schedule(schedule)
        opts = self.ipopt_options(max_iter, verbose, solver_options)
        warm = check_warm_start(warm_start, cgame, OPEN_LOOP)
        prob, cached = self.leader_problem(cgame, bmodel, name, check_convexity, opts)
        pval = prob.parameters(x0v, [bmodel])

        start = time.perf_counter()
        exact = prob.equality_qp.solve(pval) if prob.equality_qp is not None else None
        if exact is not None:  # one exact Newton step, graded by its KKT residuals
            w, _, leader_residuals = exact
            run = Homotopy(w, np.zeros(0), np.zeros(0), Status.OPTIMAL,
                           "equality_qp_kkt_solve", True,
                           [{"eps": 0.0, "raw_status": "equality_qp_kkt_solve", "iterations": 1}])
        else:
            # step by step: a multistart stops a start between steps (plan_steps)
            run = yield from homotopy_steps(
                prob, pval, eps_list,
                self.initial_point(prob.layout, cgame, x0v, warm, initial_guess),
                IterationLog("casadi: the leader's KKT problem, by homotopy step",
                             HOMOTOPY_COLUMNS, verbose), tol,
                refine=REFINE_SCHEDULE if schedule is None else ())
        method = ("kkt_mpcc_scholtes" if prob.mpcc else
                  "kkt_equality_qp" if exact is not None else "kkt_nlp")
        extra: dict[str, Any] = {"build_time": prob.build_time, "cached": cached,
                                 "homotopy": run.log, "belief_is_truth": truth}
        stats = SolverStats("casadi", method=method, raw_status=run.raw,
                            iterations=run.iterations,
                            solve_time=time.perf_counter() - start, extra=extra)
        strategy = Strategy(OPEN_LOOP, stats, status=run.status)
        if not run.solved:
            return strategy.failed_on(cgame, f"IPOPT: {run.raw}")
        w = run.w
        blocks = prob.layout.unpack(w)
        prob.check_convexity(w, pval)
        strategy.u_leader = blocks["UL"]
        strategy.x = np.vstack([x0v, blocks["X"]])
        strategy.u_follower = blocks["U0"]
        pricing = pricing_of(cgame)
        if pricing is not None:  # the multipliers the leader planned with, and its cost
            duals = pricing.numeric(follower_duals(pricing, bmodel, blocks["LAM0"][0],
                                                   blocks["NU0"][0], np.zeros))
            extra["follower_duals"] = duals
            strategy.planned_leader_cost = pricing.bind_game(cgame, duals).leader_cost(
                strategy.x, strategy.u_leader, strategy.u_follower)
        if bmodel.quadratic is not None:
            # The belief's Lagrangian multipliers p_{t+1} of its dynamics are twice the
            # costates of the convention R u + B' p = 0 (the cost is not halved).
            strategy.costate = np.vstack([np.zeros(cgame.n), 0.5 * blocks["P0"]])
        strategy.leader_residuals = (leader_residuals if exact is not None else
                                     prob.leader_residuals(w, pval, run.lam_g, run.lam_x))
        run.record(strategy.leader_residuals, extra)
        second = prob.second_order(w, pval)[0]
        if second is not None:
            strategy.leader_residuals["belief_second_order"] = second
        if restarts and not strategy.leader_residuals.get("belief_second_order", 0.0) <= tol:
            again = self._second_order_restart(
                game, x0, cgame, bmodel, strategy, restarts, opts, dict(
                    info=info, belief=belief, tol=tol, max_iter=max_iter,
                    check_convexity=check_convexity, schedule=schedule,
                    solver_options=solver_options))
            if again is not None:
                return again
            extra["second_order_restarts"] = restarts
        stats.solve_time = time.perf_counter() - start
        cheap = self.responder(cgame, check_convexity, opts, cost_only=True)
        return strategy.realized_by("convex", cgame, x0v, beliefs=(bmodel,),
                                    respond=self.responder(cgame, check_convexity, opts),
                                    best=best_from_starts(cgame, cheap))

    def _second_order_restart(self, game: Any, x0: ArrayLike, cgame: OLGame,
                              bmodel: PlayerModel, strategy: Strategy, restarts: int,
                              opts: dict[str, Any], options: dict[str, Any]
                              ) -> Strategy | None:
        """Re-plan from the believed follower's local minimum near a saddle (see plan)."""
        uL, uF = strategy.u_leader, strategy.u_follower
        assert uL is not None and uF is not None
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            br, status, report = self.follower_response(
                cgame, uL, cgame.check_x0(x0), bmodel, solver_options=opts, initial_guess=uF,
                check_convexity=options["check_convexity"])
        if not status.ok or not report.get("follower_second_order", 1.0) <= options["tol"]:
            return None
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            again = self.plan(game, x0, initial_guess=Start(uL, br, report["multipliers"]),
                              second_order_restarts=restarts - 1, **options)
        if again.failure is not None or not again.status.ok:
            return None
        for w in caught:
            warn(str(w.message), w.category)
        done = again.stats.extra.get("second_order_restarts", 0)
        again.stats.extra["second_order_restarts"] = done + 1
        return again

    def _plan_followers(self, game: LQGame, x0: ArrayLike, info: str, belief: Any,
                        options: dict[str, Any]) -> Strategy:
        """An open-loop LQ game with k followers (:mod:`~stackopt.backends.casadi.followers`).

        Of the options, ``max_iter`` and ``solver_options`` apply (the NLP is
        an equality QP: there is no homotopy, no start to choose);
        ``warm_start`` and ``initial_guess`` are checked and have nothing to
        do (the one solution is exact from any start).
        """
        if info != OPEN_LOOP:
            raise GameError(f"the casadi backend solves info='open_loop' only, got {info!r}; "
                            f"feedback with several followers: backend='lq'")
        check_warm_start(options["warm_start"], game, info)
        if options["initial_guess"] is not None:
            plans(game, options["initial_guess"])
        opts: dict[str, Any] = {}
        if options["max_iter"] is not None:
            opts["max_iter"] = check_max_iter(options["max_iter"])
        opts.update(options["solver_options"] or {})

        def plan(game: LQGame, x0v: FloatArray, beliefs: tuple[Any, ...]) -> Strategy:
            key = (structure_key(game), options_key(opts))
            prob, cached = self._leader_cache.get_or_build(key,
                                        lambda: FollowersProblem(game, None, opts))
            return prob.plan(x0v, beliefs, cached)

        return plan_lq_followers(game, x0, belief, plan, self._leader_cache)

    def _plan_convex_followers(self, game: OLGame, x0: ArrayLike, info: str,
                               belief: Any, options: dict[str, Any]) -> Strategy:
        """A ConvexGame or NonlinearGame with k followers (casadi.followers).

        The leader's NLP with the believed followers' stacked KKT systems and
        the MPCC homotopy (:class:`~stackopt.backends.casadi.followers.FollowersProblem`:
        its MX form with the weights as parameters for quadratic players with
        constant bounds on fixed matrices, else :meth:`FollowersProblem.general`);
        the realized play the TRUE followers' Nash response to the plan (the
        same formulation at the fixed plan), each follower checked on its own
        problem (:func:`~stackopt.backends.casadi.followers.best_response_cost`,
        :class:`~stackopt.backends.casadi.followers.OwnProblem`) and graded by
        :func:`~stackopt.pipeline.realize_convex.realize_convex`.  The Hessian
        convexity check of a non-quadratic follower is the two-player one in its
        own controls (``check_convexity``; :meth:`FollowersProblem.check_convexity`),
        and its independent best response is re-solved from the seeded starts
        of :func:`~stackopt.strategy.verification_starts` too (the optimality gap).
        """
        if info != OPEN_LOOP:
            raise GameError(f"the casadi backend solves info='open_loop' only, got {info!r}")
        beliefs = game.check_beliefs(belief)
        warm = check_warm_start(options["warm_start"], game, info)
        x0v = game.check_x0(x0)
        guess = options["initial_guess"]
        opts: dict[str, Any] = {}
        if options["max_iter"] is not None:
            opts["max_iter"] = check_max_iter(options["max_iter"])
        opts.update(self.ipopt_options(None, bool(options["verbose"]), None))  # IPOPT's log
        opts.update(options["solver_options"] or {})
        # () is DEFAULT_SCHEDULE
        schedule = (tuple(self._schedule(options["schedule"]))
                    if options["schedule"] is not None else ())
        ms = game.m_followers
        bounded = bounded_followers_game(game) and all(bounds_only(b) for b in beliefs)

        def problem(models: tuple[PlayerModel, ...], names: list[str]
                    ) -> tuple[FollowersProblem, bool]:
            return self._followers_problem(game, models, names, opts,
                                           options["check_convexity"], bounded)

        def weights(models: Any) -> list[Any]:
            return [m.quadratic for m in models] if bounded else list(models)

        k = len(ms)
        truth_names = [f"follower[{j}]" for j in range(k)]
        start = time.perf_counter()
        prob, cached = problem(beliefs, [f"follower[{j}]" if b is f else f"belief[{j}]"
                                         for j, (b, f) in enumerate(zip(beliefs,
                                                                        game.followers))])
        if guess is None and warm is not None:
            # The warm plan with the believed followers' Nash response to it and its
            # multipliers, as a nonlinear solve's warm round with one follower: from the
            # warm play with zero multipliers the homotopy's first relaxation can walk to
            # another local solution of the MPCC (0.007 % costlier, n = 3, k = 2, T = 8).
            guess = self.response_start(game, beliefs, x0v, warm, opts,
                                        check_convexity=options["check_convexity"])
        # IPOPT's start as with one follower (initial_point); zero without a guess or a
        # warm start (a nonlinear solve's cold start is a guess: see start_rounds)
        w0 = (None if warm is None and guess is None
              else self.initial_point(prob.layout, game, x0v, warm, guess))
        strategy = prob.plan(x0v, weights(beliefs), cached, schedule, w0, IterationLog(
            "casadi: the leader's KKT problem of the followers, by homotopy step",
            HOMOTOPY_COLUMNS, bool(options["verbose"])), options["tol"])
        planned_truth = all(b is f for b, f in zip(beliefs, game.followers))
        truth, _ = problem(game.followers, truth_names)

        def nash(u_leader: FloatArray, x0: FloatArray, _guess: FloatArray | None) -> Any:
            pval = truth.parameters(x0, weights(game.followers))
            if planned_truth and strategy.x is not None and strategy.u_follower is not None:
                # The leader planned against the TRUE followers: the anticipated play is
                # their Nash response (checked follower by follower by the pipeline).
                return (strategy.x, strategy.u_follower, strategy.status,
                        truth.follower_residuals(prob.last_plan, pval),
                        {"raw_status": "anticipated"})
            x, uF, raw, comp = truth.nash.respond(x0, weights(game.followers), u_leader,
                                             strategy.u_follower, strategy.x)
            if map_status(raw).ok:
                truth.check_convexity(truth.nash.last_response, pval)
            checked = {"followers_complementarity": comp}
            checked.update(truth.follower_residuals(truth.nash.last_response, pval))
            return x, uF, map_status(raw), checked, {"raw_status": raw}

        own = truth.own_problems  # built once per TRUE followers' problem, kept with it

        def best(j: int, u_leader: FloatArray, controls: list[FloatArray],
                 x0: FloatArray) -> tuple[float, Status]:
            if bounded:
                cost, raw = best_response_cost(game, j, u_leader, controls, x0, opts)
                return cost, map_status(raw)
            if j not in own:
                own[j] = OwnProblem(game, j, game.followers[j], truth_names[j], False, False,
                                    opts)
            with np.errstate(all="ignore"):
                states = game.rollout(x0, u_leader, np.hstack(controls))
                guesses = []
                model = game.followers[j]
                if model.quadratic is None and not isinstance(game, NonlinearGame):
                    # not checked convex (no Hessian check with k followers): re-solved
                    # from the seeded starts of the two-player global check too
                    lo, hi = model.bounds_over(ms[j], game.horizon, game.time_offset)
                    for guess in verification_starts(controls[j], lo, hi):
                        stacked = list(controls)
                        stacked[j] = guess
                        guesses.append((game.rollout(x0, u_leader, np.hstack(stacked)),
                                        guess))
            cost, raw = own[j].best_cost(x0, u_leader, controls, states, guesses)
            return cost, map_status(raw)

        strategy.stats.solve_time = time.perf_counter() - start
        return strategy.realized_by("convex", game, x0v, beliefs=beliefs, respond=nash,
                                    best=best)

    @staticmethod
    def _schedule(schedule: Sequence[float] | None) -> list[float]:
        if schedule is None:
            return list(DEFAULT_SCHEDULE)
        try:
            eps = [float(e) for e in schedule]
        except (TypeError, ValueError):
            raise GameError(f"schedule must be a sequence of positive numbers, got "
                            f"{schedule!r}") from None
        if not eps or any(not np.isfinite(e) or e < 0 for e in eps):
            raise GameError(f"schedule must be a non-empty sequence of finite numbers >= 0, "
                            f"got {eps}")
        if any(b > a for a, b in zip(eps, eps[1:])):
            raise GameError(f"schedule must be non-increasing, got {eps}")
        return eps


__all__ = ["CasadiKKTBackend"]
