"""The unified entry point: :func:`~stackopt.solve` over every registered backend."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, overload

import numpy as np
from numpy.typing import ArrayLike

from .backends import REGISTRY, Backend, available_backends, get_backend, solvers_of
from .exceptions import GameError
from .games.bilevel import Bilevel, BilevelResult, bilevel_result, game_warm_start, rename
from .games.lqgame import LQGame
from .games.validation import check_flag, check_int, register_game_check
from .pipeline.follower_checks import FollowerChecks
from .pipeline.starts import solve_from_starts
from .residuals import DEFAULT_TOL, check_tol
from .result import Problem, Result
from .strategy import warn

INFOS = ("open_loop", "feedback")


@overload
def solve(game: Bilevel, x0: None = None, info: str = "open_loop",
          backend: str | Backend | None = None, belief: None = None,
          **options: Any) -> BilevelResult: ...


@overload
def solve(game: Any, x0: ArrayLike | None = None, info: str = "open_loop",
          backend: str | Backend | None = None, belief: Any = None,
          **options: Any) -> Result: ...


def solve(game: Any, x0: ArrayLike | None = None, info: str = "open_loop",
          backend: str | Backend | None = None, belief: Any = None,
          **options: Any) -> Result | BilevelResult:
    """Solve a Stackelberg game: the leader plans under ``belief``, the follower plays its BR.

    Parameters
    ----------
    game : LQGame, ConvexGame, NonlinearGame or Bilevel
        The game; its ``follower`` is the follower's TRUE cost.  A static
        :class:`~stackopt.Bilevel` problem is solved as its one-stage game,
        without ``x0`` and ``belief``, into a :class:`~stackopt.games.bilevel.BilevelResult`.
    x0 : array_like, shape (n,)
        Initial state (required for a game, None for a Bilevel problem).
    info : {"open_loop", "feedback"}
        Information structure: OLSE (controls announced at t = 0) or FSE
        (gains :math:`u^L_t = -K^L_t x_t`, the follower seeing the leader's
        action: :math:`u^F_t = -K^F_t (A x_t + B^L u^L_t)`); default ``"open_loop"``.
    backend : str or Backend, optional
        A registry name (see :func:`available_backends`) or a backend instance;
        default None: the first installed backend, in registry order
        (``lq``, ``ilq``, ``casadi``, ``qp``, ``global``), that accepts the
        game under ``info`` (``global``, a certified global solve that can take
        exponentially long, comes last); which backend accepts which game is
        :func:`stackopt.backends.capabilities`.
    belief : optional
        The follower model the leader optimizes against, of the same kind as
        ``game.follower``; default None: the true follower.  For a game with
        a sequence of followers, a sequence with one entry per follower (None
        for a true follower).
    **options
        Options every backend accepts: ``tol`` (the largest relative residual
        of an ``optimal`` result, default :data:`stackopt.residuals.DEFAULT_TOL`),
        ``max_iter`` (iterations of an iterative solver), ``verbose`` (print
        the solver's iteration log and :meth:`Result.summary`; what each
        backend logs: the backends guide), ``progress`` (a tqdm progress bar
        of the starts, the iterations on its postfix: None, the default, on a
        terminal once the solve has run 2 s; True always; False never),
        ``warm_start`` (a
        previous :class:`Result` of the same game to start from), and
        ``check_convexity`` (default True: a follower model whose stage or
        terminal cost is not convex in its own controls at a sampled point is
        refused, :class:`~stackopt.pipeline.follower_checks.FollowerChecks`; False
        skips the check, and the result's ``follower_optimality`` is
        ``"local"``).  The casadi and ilq backends (and so a Bilevel problem)
        also take ``initial_guess``, ``starts`` (default 1: plan from that
        many starts, the backend's start and ``starts - 1`` seeded points)
        and ``seed`` (default 0, of the seeded points); the converged plans
        are ranked by the leader's ANTICIPATED cost (its cost against its
        belief, ``result.planned_leader_cost``; never by the realized play)
        and realized in that order until one is graded ``optimal``
        (:func:`stackopt.pipeline.starts.solve_from_starts`; the casadi
        backend's starts that cannot win are stopped after a homotopy step,
        :mod:`stackopt.pipeline.screen`).  ``workers``
        (default 1) plans the starts on that many spawned processes, with
        the same result: each worker imports stackopt and builds the
        problem anew (about a second), so it pays for solves whose starts
        take seconds; the game and options are sent pickled (by cloudpickle
        when installed, else they must be module-level), the backend is
        the registry's of that name, and a script that uses it needs the
        ``if __name__ == "__main__":`` guard of ``multiprocessing``.  The other backends'
        plans are unique: they plan once.  Backend
        options are flat keywords (e.g. ``method="sparse"`` for ``"lq"``); an
        unknown one raises a GameError that lists the backend's options.
        ``certify=True`` (any backend) also solves the game by the global
        backend and reports whether the answer is the global one:
        ``result.certified`` and ``result.lower_bound`` (see :class:`Result`;
        a GameError when the game is outside the global backend's class).

    Returns
    -------
    Result
        ``x`` (T+1, n), ``u_leader`` (T, m_L), ``u_follower`` (T, m_F),
        ``leader_cost``, ``follower_cost``, ``status``; FB results also carry
        ``K_leader`` and ``K_follower``.  ``planned_leader_cost`` is the
        leader's anticipated cost (against its belief), and
        ``follower_optimality`` how far the follower's response is certified:
        ``"global"`` (its problem is convex) or ``"local"`` (first- and
        second-order conditions only: a NonlinearGame, or
        ``check_convexity=False``).  A failed solve returns its status
        (with a warning); only a malformed game or a missing backend raises.

    Raises
    ------
    GameError
        If ``info`` is unknown, the backend does not accept this game under
        ``info`` (the message names the backends that do), or the backend
        rejects ``game``, ``x0``, ``belief`` or an option.
    BackendNotFound
        If ``backend`` is an unknown name, names a backend whose package is
        missing, or is neither a name nor a Backend instance.

    Examples
    --------
    >>> import stackopt as so
    >>> game = so.LQGame(A=1.7, B_leader=1.4, B_follower=0.5,
    ...                  leader=so.QuadraticCost(16, 17), follower=so.QuadraticCost(7, 19),
    ...                  horizon=5)
    >>> res = so.solve(game, x0=7.6)
    >>> round(float(res.u_leader[0, 0]), 2)
    -4.6
    """
    if info not in INFOS:
        raise GameError(f"info must be one of {INFOS}, got {info!r}")
    if getattr(game, "has_follower_sequence", False) and game.n_followers == 1:
        # One follower given as a sequence: the two-player game for every backend, its
        # result with list fields (the very same numbers).
        from .pipeline.realize import follower_lists

        game.check_beliefs(belief)
        single = None if belief is None else belief[0]
        listed = follower_lists(solve(game.single_follower(), x0, info, backend, single,
                                      **options))
        if listed.problem is not None:
            listed.problem = Problem(game, listed.problem.x0, info, belief,
                                     listed.problem.backend, listed.problem.options)
        return listed

    if isinstance(game, Bilevel):
        if x0 is not None:
            raise GameError("a Bilevel problem has no x0: call solve(problem, ...) (pass "
                            "initial_guess= to start from a point)")
        if belief is not None:
            raise GameError("a Bilevel problem has no belief: its follower is the one given")
    elif x0 is None:
        raise GameError(f"x0 must be numeric, got None (the initial state is required to "
                        f"solve a {type(game).__name__})")
    if backend is None:
        # in registry order, looking a backend's packages up only when the ones before
        # it do not accept the game (a missing package is looked up on every call)
        backend = next((name for name, entry in REGISTRY.items()
                        if entry.installed() and get_backend(name).accepts(game, info)), None)
        if backend is None:
            solvers = solvers_of(game)
            raise GameError(f"no installed backend can solve this {type(game).__name__} with "
                            f"info={info!r} (installed: {', '.join(available_backends())})"
                            + (f"; {solvers}" if solvers else ""))
        return _plan_and_realize(get_backend(backend), game, x0, info, belief, options)
    impl = get_backend(backend)
    if not impl.accepts(game, info):
        able = [name for name in available_backends() if get_backend(name).accepts(game, info)]
        if able:
            hint = f"; backends that can: {', '.join(able)} (backend={able[0]!r})"
        else:
            installed = ", ".join(available_backends())
            solvers = solvers_of(game)
            hint = f"; no installed backend accepts it (installed: {installed})" + (
                f"; {solvers}" if solvers else "")
        reason = getattr(impl, "refusal", lambda *_: None)(game, info)
        if isinstance(game, Bilevel):
            raise GameError(f"backend {impl.name!r} cannot solve this Bilevel problem"
                            f"{': ' + rename(reason) if reason else ''}{hint}")
        several = getattr(game, "n_followers", 1)
        what = f" with {several} followers" if several > 1 else ""
        raise GameError(
            f"backend {impl.name!r} cannot solve this {type(game).__name__}{what} with "
            f"info={info!r}{': ' + reason if reason else ''}{hint}"
        )
    return _plan_and_realize(impl, game, x0, info, belief, options)


@dataclass
class GameCheck:
    """What ``game.check()`` checked, and what a solve can promise.

    Attributes
    ----------
    kind : str
        The game's type (``"LQGame"``, ``"ConvexGame"``, ``"NonlinearGame"``, ``"Bilevel"``).
    followers : int
        The number of followers.
    convexity : {"sampled", "exact"}
        How the followers' convexity in their own controls was established:
        ``"sampled"`` (a model of functions, tested at seeded points by
        :class:`~stackopt.pipeline.follower_checks.FollowerChecks`) or
        ``"exact"`` (quadratic data, positive definite by construction).
    follower_optimality : {"global", "local"}
        What a successful solve certifies the followers' responses to be
        (``"local"`` through nonlinear dynamics), as
        ``Result.follower_optimality``.
    backends : dict of str to list of str
        Per information structure, the installed backends that accept the
        game (a Bilevel problem: ``"static"`` only).
    """

    kind: str
    followers: int
    convexity: str
    follower_optimality: str
    backends: dict[str, list[str]] = field(default_factory=dict)

    def __str__(self) -> str:
        solvers = "; ".join(f"{info}: {', '.join(names) or 'none installed'}"
                            for info, names in self.backends.items())
        return (f"{self.kind} with {self.followers} follower(s): well-posed; convexity "
                f"{self.convexity}, responses certified {self.follower_optimality}; "
                f"backends {solvers}")


def check_game(game: Any, x0: Any = None, belief: Any = None) -> GameCheck:
    """The checks :func:`~stackopt.solve` runs before any backend, without solving.

    What ``game.check()`` runs.  The follower models the solve would use are
    checked convex in their own controls
    (:meth:`~stackopt.pipeline.follower_checks.FollowerChecks.check`, centred
    on ``x0``, default zeros),
    the belief and ``x0`` validated as :func:`~stackopt.solve` does, and for an LQ game
    with several followers their Nash response's uniqueness is checked, for
    the TRUE followers and the believed ones (the open-loop sweep
    :func:`~stackopt.lq.response.followers_riccati`).

    Raises
    ------
    GameError
        As :func:`~stackopt.solve` would (e.g. a follower not convex in its own
        controls, a malformed ``x0`` or ``belief``, a non-unique Nash response).
    """
    from .lq.algebra import NASH_RCOND
    from .lq.response import followers_riccati, not_unique

    checks = FollowerChecks()
    if isinstance(game, Bilevel):
        try:
            checks.check(game.game, game.x0, None, show_state=False)
        except GameError as exc:
            raise GameError(rename(str(exc))) from None
        planned, infos, beliefs = game.game, {"static": "open_loop"}, ()
    else:
        x0v = game.check_x0(np.zeros(game.n) if x0 is None else x0)
        beliefs = game.check_beliefs(belief)
        checks.check(game, x0v, belief)
        if isinstance(game, LQGame) and game.n_followers > 1:
            for who, models in (("true", game.followers), ("believed", beliefs)):
                ric = followers_riccati(game, models)
                if not ric.rcond >= NASH_RCOND:
                    raise not_unique(who, f"at stage {ric.worst} (open loop)", ric.rcond)
        planned, infos = game, {info: info for info in INFOS}
    exact = isinstance(planned, LQGame) or all(
        m.quadratic is not None for m in (*planned.followers, *beliefs))
    return GameCheck(
        kind=type(game).__name__, followers=getattr(planned, "n_followers", 1),
        convexity="exact" if exact else "sampled",
        follower_optimality=FollowerChecks.optimality(planned, True),
        backends={label: [name for name in available_backends()
                          if get_backend(name).accepts(game, info)]
                  for label, info in infos.items()})


register_game_check(check_game)


def follower_checks(impl: Backend) -> FollowerChecks:
    """The backend instance's follower checks (compiled once per model, cleared with it)."""
    checks = getattr(impl, "follower_checks", None)
    if checks is None:
        checks = FollowerChecks()
        impl.follower_checks = checks  # type: ignore[attr-defined]
    return checks


def _certify(result: Result, game: Any, x0: Any, info: str, belief: Any, tol: float,
             check: bool) -> None:
    r"""Certify ``result`` by the global backend: ``lower_bound``, ``certified``.

    The global solve of the same game against the same belief proves a
    bound :math:`\underline F` on the leader's anticipated cost; the result
    is certified when its ``planned_leader_cost`` :math:`F` satisfies
    :math:`F - \underline F \le \max(g_a, g_r \max(1, |\underline F|), tol \max(1, |F|))`
    (:data:`~stackopt.backends.mip.scip.SCIP_DEFAULTS`: the gaps of an ``optimal``
    global solve), refuted when the global plan is better than :math:`F` by
    more than that, undecided otherwise.  The global result's status, costs,
    bound and plan are kept in ``stats.extra["certificate"]``.
    """
    from .backends.mip.scip import SCIP_DEFAULTS

    if result.stats.backend == "global":
        result.certified = result.status.value == "optimal" or None
        return
    proof = solve(game, x0, info, "global", belief, tol=tol, check_convexity=check)
    bound, planned = proof.lower_bound, result.planned_leader_cost
    slack = max(SCIP_DEFAULTS["limits/absgap"],
                SCIP_DEFAULTS["limits/gap"] * max(1.0, abs(bound)), tol * max(1.0, abs(planned)))
    result.lower_bound = bound
    if result.status.ok and planned - bound <= slack:
        result.certified = True
    elif proof.status.ok and proof.planned_leader_cost < planned - slack:
        result.certified = False
        warn(f"certify: the global backend found a better plan (leader's anticipated cost "
             f"{proof.planned_leader_cost:.10g} < {planned:.10g}): the answer is a local one",
             UserWarning)
    result.stats.extra["certificate"] = {
        "status": proof.status.value, "lower_bound": bound,
        "planned_leader_cost": proof.planned_leader_cost, "leader_cost": proof.leader_cost,
        "u_leader": np.asarray(proof.u_leader)}


def _plan_and_realize(impl: Backend, game: Any, x0: Any, info: str, belief: Any,
                      options: dict[str, Any]) -> Any:
    """The backend's plan(s), the chosen one realized and graded, timed, printed if verbose.

    A :class:`~stackopt.Bilevel` problem is planned as its one-stage game
    (in the problem's names), unless the backend plans Bilevel problems
    itself (``impl.plans_bilevel``, the qp backend's substituted QP).
    """
    given = dict(options)
    tol = check_tol(options.get("tol", DEFAULT_TOL))
    starts = check_int(options.pop("starts"), "starts", 1) if "starts" in options else 1
    seed = check_int(options.pop("seed"), "seed", 0) if "seed" in options else 0
    workers = check_int(options.pop("workers"), "workers (the processes that plan the starts)",
                        1) if "workers" in options else 1
    certify = check_flag(options.pop("certify", False), "certify",
                         "whether the global backend certifies the answer")
    check = check_flag(options.pop("check_convexity", True), "check_convexity",
                       "whether the followers' convexity is checked")
    if getattr(impl, "checks_convexity", False):
        options["check_convexity"] = bool(check)
    progress = options.pop("progress", None)  # None: a bar on a terminal, for long solves
    if progress is not None:
        progress = check_flag(progress, "progress", "whether a progress bar is shown")
    problem = game if isinstance(game, Bilevel) else None
    given_x0 = x0
    start = time.perf_counter()
    if problem is not None:
        planned, x0 = problem.game, problem.x0
        if "warm_start" in options:
            options["warm_start"] = game_warm_start(options["warm_start"], problem)
        try:
            if check:
                follower_checks(impl).check(planned, x0, None, show_state=False)
            if getattr(impl, "plans_bilevel", False):
                result = solve_from_starts(impl, game, None, info, None, tol, starts, seed,
                                           options, progress, workers)
            else:
                options["initial_guess"] = problem.guess(options.get("initial_guess"))
                result = solve_from_starts(impl, planned, x0, info, None, tol, starts, seed,
                                           options, progress, workers)
        except GameError as exc:
            raise GameError(rename(str(exc))) from None
    else:
        planned = game
        if check:
            follower_checks(impl).check(game, x0, belief)
        result = solve_from_starts(impl, game, x0, info, belief, tol, starts, seed, options,
                                   progress, workers)
    if result.status.ok:
        result.follower_optimality = FollowerChecks.optimality(planned, bool(check))
        result.leader_optimality = getattr(impl, "leader_optimality", "stationary")
    if result.follower_optimality == "local" and result.follower_unique:
        result.follower_unique = None  # a merely local response is never certified unique
    result.lower_bound = float(result.stats.extra.get("lower_bound", np.nan))
    if certify:
        _certify(result, game, given_x0, info, belief, tol, bool(check))
        if result.certified:
            result.leader_optimality = "global"
    out: Result | BilevelResult = result
    result.problem = Problem(game, None if problem is not None else x0, info, belief,
                             impl.name, given)
    if problem is not None:
        out = bilevel_result(result)
    out.stats.solve_time = time.perf_counter() - start
    if options.get("verbose"):
        print(out.summary())
    return out
