r"""The global backend: the leader's problem over its followers' exact KKT sets, by SCIP.

A game qualifies when, against the leader's belief, every follower solves an
LP or a convex QP (objective quadratic with a constant Hessian, positive
semidefinite in its own decisions; constraint rows and bounds affine) and
the leader's objective and constraints are linear or quadratic (convex or
not): :mod:`~stackopt.backends.mip.structure` reads that from the CasADi
callables and refuses anything else with a one-line GameError naming the
piece (a :class:`~stackopt.Bilevel` leader of the follower's ``duals``:
quadratic in them too).  The followers' KKT conditions, complementarity as SOS1 sets, and the
leader's problem are one mixed-integer (quadratically constrained) program
(:mod:`~stackopt.backends.mip.scip`) that SCIP solves to global optimality.

``status`` of the plan is ``optimal`` only when SCIP proves global
optimality within its gap limits (:data:`~stackopt.backends.mip.scip.SCIP_DEFAULTS`:
relative 1e-6, absolute 1e-6); the proved bound on the leader's anticipated
cost travels in ``stats.extra["lower_bound"]`` to ``Result.lower_bound``.
With ``time_limit=`` seconds a solve stopped early is ``user_limit``; its
best plan (when one was found) is realized and kept in
``stats.extra["rejected"]`` with the bound.  The plan then goes through the
shared realization and grade: the TRUE follower re-solved by the casadi
backend's independent convex solve
(:meth:`~stackopt.backends.casadi.response.FollowerResponses.responder`),
every constraint checked; an LQGame with k followers through its Nash
realization (:func:`~stackopt.backends.base.plan_lq_followers`), a
ConvexGame with k constrained followers through the convex one
(``GlobalBackend._plan_followers``).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ...exceptions import GameError
from ...games.bilevel import Bilevel
from ...games.cones import cone_refusal
from ...games.convex import ConvexGame, as_convex
from ...games.lqgame import LQGame
from ...games.player import PlayerModel
from ...residuals import DEFAULT_TOL, check_tol, of_cost
from ...result import SolverStats, Status
from ...strategy import OPEN_LOOP, Responder, Strategy
from ..base import (
    COMMON_OPTIONS,
    check_options,
    check_warm_start,
    lq_beliefs,
    lq_followers_game,
    plan_lq_followers,
)
from .polish import polish
from .response import exact_responder, fixed_plan, followers_checked, own_best
from .scip import Solved, solve_program
from .structure import FloatArray, GameProgram, game_program

#: The global backend's own options (besides :data:`~stackopt.backends.base.COMMON_OPTIONS`).
OPTIONS = ("time_limit", "scip_params", "initial_guess")


def _leader_residuals(program: GameProgram, solved: Solved, prefix: list[str]
                      ) -> dict[str, float]:
    r"""The program's own conditions at SCIP's point, in the schema's scalings.

    Per follower: ``belief_stationarity`` (its stationarity rows over
    :math:`\max(1, |f|)`), ``belief_complementarity`` (:math:`\max_i
    \lambda_i s_i` over :math:`\max(1, \max |\lambda| |s|)`) and
    ``belief_kkt_feasibility`` (its rows' violation); ``leader_constraints``
    the leader's rows over :math:`\max(1, |v|)`.
    """
    v = solved.v
    assert v is not None
    out: dict[str, float] = {}
    for f, (lam, nu), name in zip(program.followers, solved.duals, prefix):
        grad = (f.objective.H[0] @ v + f.objective.c[0])[f.own]
        pieces = [grad, f.ineq.c[:, f.own].T @ lam, f.eq.c[:, f.own].T @ nu]
        cost = float(f.objective.value(v)[0])
        out[f"{name}_stationarity"] = of_cost(float(np.max(np.abs(sum(pieces)), initial=0.0)),
                                              cost)
        g = f.ineq.value(v)
        product = np.abs(lam * g)
        out[f"{name}_complementarity"] = float(np.max(product, initial=0.0)) / max(
            1.0, float(np.max(np.abs(lam), initial=0.0)) * float(np.max(np.abs(g), initial=0.0)))
        bad = max(float(np.max(g, initial=0.0)), float(np.max(np.abs(f.eq.value(v)), initial=0.0)))
        out[f"{name}_kkt_feasibility"] = of_cost(bad, cost)
    lead = program.leader_point(v, solved.duals)
    rows = max(float(np.max(program.ineq.value(lead), initial=0.0)),
               float(np.max(np.abs(program.eq.value(lead)), initial=0.0)),
               float(np.max(program.lower - v, initial=0.0)),
               float(np.max(v - program.upper, initial=0.0)))
    out["leader_constraints"] = rows / max(1.0, float(np.max(np.abs(v), initial=0.0)))
    return out


def _cold_retry(respond: Responder) -> Responder:
    """``respond``, solved again from its default start when the guessed start fails.

    The pipeline starts the TRUE follower's solve at the anticipated response:
    for an LP follower SCIP's answer is an exact, often degenerate, vertex,
    from which IPOPT can stall (its multipliers diverge).  Both solves are of
    the follower's own problem; the one with the smaller worst residual is kept.
    """
    def again(u_leader: FloatArray, x0: FloatArray, guess: FloatArray | None) -> Any:
        first = respond(u_leader, x0, guess)
        if guess is None or (first[2].ok and max(first[3].values(), default=0.0) <= 1e-12):
            return first
        second = respond(u_leader, x0, None)
        if not second[2].ok:
            return first
        if not first[2].ok or max(second[3].values(), default=0.0) < max(
                first[3].values(), default=0.0):
            return second
        return first

    return again


class GlobalBackend:
    """SCIP backend: certified global optima of open-loop games with LP/QP followers."""

    name = "global"
    required_modules: tuple[str, ...] = ("pyscipopt", "casadi")
    extra = "global"
    #: An ``ok`` plan is SCIP's, its dual bound within the gaps of ``SCIP_DEFAULTS``.
    leader_optimality = "global"

    def __init__(self) -> None:
        from ..casadi.response import FollowerResponses

        #: The TRUE follower's independent convex solves (casadi), compiled once per model.
        self.responses = FollowerResponses()

    def clear_cache(self) -> None:
        """Forget the compiled follower responses and the follower checks."""
        self.responses = type(self.responses)()
        checks = getattr(self, "follower_checks", None)
        if checks is not None:
            checks.clear_cache()

    def accepts(self, game: Any, info: str) -> bool:
        """Open loop, on a game whose followers solve LPs or convex QPs (:meth:`refusal`).

        An LQGame, a ConvexGame or a Bilevel problem (its one-stage game),
        its pieces linear or quadratic as the module doc says, with one
        follower or several (a ConvexGame's constrained followers too:
        ``_plan_followers``).  The structure is read from the game's own
        callables (against its TRUE followers; a belief is read when planned).
        """
        return self.refusal(game, info) is None

    def refusal(self, game: Any, info: str) -> str | None:
        """Why ``game`` is refused under ``info`` (None: it is accepted)."""
        if info != OPEN_LOOP:
            return f"the global backend solves open-loop games, not info={info!r}"
        if not isinstance(game, (LQGame, ConvexGame, Bilevel)):
            return f"the global backend does not take a {type(game).__name__}"
        cones = cone_refusal(game, "global", "reformulates an LP or convex-QP follower's "
                                             "complementarity exactly (SOS1), and a cone's "
                                             "is not of that kind")
        if cones is not None:
            return cones
        if getattr(game, "has_follower_sequence", False):
            if lq_followers_game(game) is not None:
                return None
            assert isinstance(game, ConvexGame)  # an LQGame's followers are exactly LQ
            try:
                game_program(game, np.zeros(game.n), game.followers,
                             [f"follower[{j}]" for j in range(game.n_followers)])
            except GameError as exc:
                return str(exc)
            return None
        convex = game.game if isinstance(game, Bilevel) else as_convex(game, None)[0]
        try:
            game_program(convex, np.zeros(convex.n), (convex.follower,), ["follower"])
        except GameError as exc:
            return str(exc)
        return None

    def plan(self, game: Any, x0: ArrayLike | None, *, info: str = OPEN_LOOP,
             belief: Any = None, **options: Any) -> Strategy:
        """The leader's globally optimal plan against ``belief`` (see the module doc).

        Parameters
        ----------
        game : LQGame or ConvexGame
        x0 : array_like, shape (n,)
        info : {"open_loop"}
        belief : optional
            As :func:`stackopt.solve`.
        **options
            ``time_limit`` (seconds, default none: until optimality is
            proved), ``scip_params`` (SCIP parameters, passed through over
            :data:`~stackopt.backends.mip.scip.SCIP_DEFAULTS`), ``max_iter``
            (SCIP's node limit), ``verbose`` (SCIP's log), ``tol`` and
            ``warm_start`` (checked; a global solve needs no start), and
            ``initial_guess`` (a Bilevel problem's; nothing to do here).

        Returns
        -------
        Strategy
            ``status`` from SCIP (:data:`~stackopt.backends.mip.scip.STATUS_MAP`);
            ``stats.extra``: ``lower_bound``, ``gap``, ``nodes``, ``pairs``
            (complementarity pairs), ``scip_time``, ``build_time``.

        Raises
        ------
        GameError
            For a game outside the class (naming the piece), a bad option,
            ``x0`` or belief.
        """
        if isinstance(game, Bilevel) or not self.accepts(game, info):
            raise GameError(f"the global backend solves open-loop LQGame and ConvexGame "
                            f"games (and Bilevel problems) whose followers solve LPs or "
                            f"convex QPs; got a {type(game).__name__} with info={info!r}"
                            )
        check_options(self.name, {k: v for k, v in options.items()
                                  if k not in COMMON_OPTIONS}, OPTIONS)
        check_tol(options.get("tol", DEFAULT_TOL))
        time_limit = options.get("time_limit")
        if time_limit is not None and not (isinstance(time_limit, (int, float))
                                           and not isinstance(time_limit, bool)
                                           and time_limit > 0):
            raise GameError(f"time_limit (seconds of the global solve) must be a positive "
                            f"number, got {time_limit!r}")
        params = dict(options.get("scip_params") or {})
        if not isinstance(params, dict):
            raise GameError("scip_params must be a dict of SCIP parameters")
        if options.get("max_iter") is not None:
            params["limits/totalnodes"] = int(options["max_iter"])
        solve = {"time_limit": time_limit, "verbose": bool(options.get("verbose", False)),
                 "params": params}
        if x0 is None:
            raise GameError(f"x0 must be numeric, got None (the initial state is required "
                            f"to solve a {type(game).__name__})")
        if getattr(game, "has_follower_sequence", False) and lq_followers_game(game) is None:
            return self._plan_followers(game, x0, belief, solve, options.get("warm_start"),
                                        info)
        if getattr(game, "has_follower_sequence", False):
            lq = lq_followers_game(game)
            check_warm_start(options.get("warm_start"), game, info)
            beliefs = lq_beliefs(game, belief)

            def planner(lq_game: LQGame, x0v: FloatArray, models: tuple[Any, ...]
                        ) -> Strategy:
                convex = ConvexGame.from_lq(lq_game)
                players = tuple(PlayerModel.from_quadratic(m, "follower") for m in models)
                names = [f"belief[{j}]" for j in range(len(players))]
                return self._plan(convex, x0v, game_program(convex, x0v, players, names),
                                  solve)

            strategy = plan_lq_followers(lq, x0, beliefs, planner)
            if strategy.failure is not None:  # not realized: no plan was found
                return strategy.failed_on(lq, strategy.failure)
            return strategy
        convex, model = as_convex(game, belief)
        check_warm_start(options.get("warm_start"), convex, info)
        x0v = convex.check_x0(x0)
        truth = model is convex.follower
        program = game_program(convex, x0v, (model,), ["follower" if truth else "belief"])
        strategy = self._plan(convex, x0v, program, solve)
        if strategy.failure is not None:
            return strategy
        return strategy.realized_by("convex", convex, x0v, beliefs=(model,),
                                    respond=self._responder(convex, x0v, program, truth))

    def _plan_followers(self, game: ConvexGame, x0: ArrayLike, belief: Any,
                        solve: dict[str, Any], warm_start: Any, info: str) -> Strategy:
        """A ConvexGame with k >= 2 followers in the class, some constrained.

        The leader's program against the believed followers' joint KKT
        conditions (:func:`_plan`), realized by the one convex realization
        (:func:`~stackopt.pipeline.realize_convex.realize_convex`): the TRUE
        followers' Nash response to the plan from their own KKT program with
        the plan fixed (:func:`.response.fixed_plan`, by SCIP, the leader's
        objective choosing among several responses: the optimistic
        convention), and each follower graded against its own problem at the
        others' controls (:func:`.response.own_best`: HiGHS for an LP, the
        exact active-set solve of a QP).
        """
        check_warm_start(warm_start, game, info)
        x0v = game.check_x0(x0)
        beliefs = game.check_beliefs(belief)
        truth = all(b is t for b, t in zip(beliefs, game.followers))
        names = [f"{'follower' if truth else 'belief'}[{j}]" for j in range(len(beliefs))]
        program = game_program(game, x0v, beliefs, names)
        strategy = self._plan(game, x0v, program, solve)
        if strategy.failure is not None:
            return strategy
        true_program = program if truth else game_program(
            game, x0v, game.followers, [f"follower[{j}]" for j in range(len(beliefs))])
        quiet = {**solve, "verbose": False}
        off = true_program.offsets

        def respond(u_leader: FloatArray, x0: FloatArray, guess: FloatArray | None) -> Any:
            fixed = fixed_plan(true_program, u_leader)
            solved = solve_program(fixed, **quiet)
            polished = polish(fixed, solved)
            solved = solved if polished is None else polished
            report = {"raw_status": solved.raw, "method": "kkt_sos1_scip",
                      "nodes": solved.info["nodes"]}
            T = game.horizon
            if solved.v is None or not solved.status.ok:
                status = solved.status if not solved.status.ok else Status.SOLVER_ERROR
                return np.zeros(0), np.full((T, sum(game.m_followers)), np.nan), status, {}, \
                    report
            v = solved.v
            x = np.vstack([x0, v[off["x"]].reshape(T, game.n)])
            uF = np.hstack([v[off[f"u_follower[{j}]"]].reshape(T, m)
                            for j, m in enumerate(game.m_followers)])
            return x, uF, solved.status, followers_checked(fixed, v, solved.duals), report

        def own_qp(f: Any, play: FloatArray) -> tuple[float, Status]:
            """The follower's own convex QP at the others' fixed variables, by SCIP."""
            lower, upper = play.copy(), play.copy()
            lower[f.own], upper[f.own] = -np.inf, np.inf
            alone = GameProgram(true_program.size, off, lower, upper, f.objective, f.ineq,
                                f.eq, ())
            solved = solve_program(alone, **quiet)
            polished = polish(alone, solved)
            solved = solved if polished is None else polished
            if solved.v is None or not solved.status.ok:
                return np.inf, solved.status if not solved.status.ok else Status.SOLVER_ERROR
            return solved.objective, Status.OPTIMAL

        def best(j: int, u_leader: FloatArray, controls: list[FloatArray],
                 x0: FloatArray) -> tuple[float, Status]:
            T = game.horizon
            play = np.zeros(true_program.size)
            play[off["u_leader"]] = np.asarray(u_leader, dtype=float).ravel()
            for i, u in enumerate(controls):
                play[off[f"u_follower[{i}]"]] = np.asarray(u, dtype=float).ravel()
            x = game.rollout(x0, u_leader, np.hstack(controls))
            play[off["x"]] = np.asarray(x)[1:T + 1].ravel()
            return own_best(true_program, j, play, own_qp)

        return strategy.realized_by("convex", game, x0v, beliefs=beliefs, respond=respond,
                                    best=best)

    def _responder(self, game: ConvexGame, x0: FloatArray, program: GameProgram,
                   truth: bool) -> Responder:
        """The TRUE follower's solve: exact in the class (:func:`.response.exact_responder`).

        A TRUE follower outside the class (the belief inside it) is solved by
        casadi's general convex solve.
        """
        try:
            true_program = program if truth else game_program(game, x0, (game.follower,),
                                                               ["follower"])
        except GameError:  # a TRUE follower outside the class: casadi's general solve
            true_program = None
        general = _cold_retry(self.responses.responder(game, True, {}))
        if true_program is None:
            return general
        return exact_responder(true_program, true_program.followers[0], general)

    @staticmethod
    def _plan(game: ConvexGame, x0: FloatArray, program: GameProgram,
              solve: dict[str, Any]) -> Strategy:
        """``program`` (of ``game`` against the believed followers) solved; the plan, its bound."""
        start = time.perf_counter()
        solved = solve_program(program, **solve)
        polished = polish(program, solved)
        solved = solved if polished is None else polished
        solved.info["polished"] = polished is not None
        stats = SolverStats("global", method="kkt_sos1_scip", raw_status=solved.raw,
                            iterations=solved.info["nodes"],
                            extra={**solved.info, "lower_bound": solved.lower_bound,
                                   "gap": solved.gap})
        strategy = Strategy(OPEN_LOOP, stats, status=solved.status)
        stats.solve_time = time.perf_counter() - start
        if solved.v is None:
            return strategy.failed_on(game, f"SCIP: {solved.raw} (no feasible plan found)")
        v = solved.v
        T, n = game.horizon, game.n
        off = program.offsets
        strategy.x = np.vstack([x0, v[off["x"]].reshape(T, n)])
        strategy.u_leader = v[off["u_leader"]].reshape(T, game.m_leader)
        strategy.u_follower = np.hstack([v[off[f"u_follower[{j}]"]].reshape(T, m)
                                         for j, m in enumerate(game.m_followers)])
        strategy.planned_leader_cost = solved.objective
        k = len(program.followers)
        prefix = ["belief"] if k == 1 else [f"belief[{j}]" for j in range(k)]
        strategy.leader_residuals = _leader_residuals(program, solved, prefix)
        stats.extra["duals"] = [{"inequalities": lam, "equalities": nu}
                                for lam, nu in solved.duals]
        if program.named_duals is not None:  # the multipliers the leader planned with
            stats.extra["follower_duals"] = program.named_duals(*solved.duals[0])
        if not solved.status.ok:
            # stopped early: the best plan found is realized and kept with its bound
            stats.extra["incumbent_leader_cost"] = solved.objective
        return strategy


__all__ = ["GlobalBackend", "OPTIONS"]
