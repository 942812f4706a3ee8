r"""Choosing among a backend's plans by what the leader knows: multistart and fallbacks.

A backend with a starting point (casadi) proposes its starts in rounds
(``start_rounds``): the multistart's seeded points, or the fallbacks of a
nonlinear solve (warm start, then cold start, then a seeded multistart).  For
each round every start is planned; the plans that converged are ranked by the
leader's ANTICIPATED cost (:func:`stackopt.pipeline.realize.planned_leader_cost`: its cost
against its belief, the only follower it knows), and realized in that order
until one is graded ``optimal`` (else the best-ranked ``ok`` one is kept).  A
round with no ``ok`` result hands over to the next.  So the true follower
enters only through the grade: the play of a plan the leader prefers that is
then found inaccurate is not reported, but no plan is preferred for how it
does against the truth.

A backend that plans step by step (``plan_steps``: the casadi backend's
homotopy) has a round of several starts screened and refined instead
(:mod:`stackopt.pipeline.screen`): each start's first step, then only the
starts that can still win continued, the others stopped (``pruned``, or
``same_plan`` as a start already planned) and planned whole only when the
walk down the ranking reaches them (every stopped start is, when no plan
is graded ``optimal``).

With ``workers > 1`` a round's starts are planned on that many spawned
processes (:func:`~stackopt.backends.base.spawn_pool`), each worker
re-creating the backend's rounds (they are seeded, so the same starts) and
returning per start only what the ranking reads: whether it converged, its
anticipated cost and its status.  The plans are then realized in the same
order, each re-planned here from its start (a plan is a deterministic
function of its start), so the result is the one of ``workers=1``; what
the workers save is the plans that are not realized.  A screened round's
workers return each start's first step (:func:`~stackopt.pipeline.screen.screen`),
and the refinement runs here, re-planning the starts it continues.
"""

from __future__ import annotations

import math
import pickle
import warnings
from collections.abc import Callable, Sequence
from typing import Any

from ..backends.base import bar_wanted, progress_bar, spawn_pool
from ..exceptions import GameError
from ..result import Result, Status
from ..strategy import warn
from .realize import realize
from .screen import (
    Refined,
    Screen,
    StartRun,
    Summary,
    refine,
    screen,
    summary,
)

#: A start: the option overrides of one plan (e.g. ``{"initial_guess": point}``),
#: computed only when its round is reached.
Start = Callable[[], dict[str, Any]]


def _replay(caught: Sequence[warnings.WarningMessage]) -> None:
    for w in caught:
        warn(str(w.message), w.category)


def _plan_start(backend: Any, game: Any, x0: Any, info: str, belief: Any,
                options: dict[str, Any], start: Start) -> tuple[Any, list[Any]]:
    """One start's plan, with the warnings it raised (recorded, replayed for the chosen one)."""
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        plan = backend.plan(game, x0, info=info, belief=belief, **{**options, **start()})
    return plan, list(seen)


def _worker_summaries(payload: bytes, number: int, ks: Sequence[int]) -> list[Summary]:
    """In a worker: the summaries of starts ``ks`` of round ``number`` (module docstring)."""
    from ..backends import get_backend

    name, game, x0, info, belief, starts, seed, options = pickle.loads(payload)
    backend: Any = get_backend(name)  # one with start_rounds (the parent's has it)
    rounds = backend.start_rounds(game, x0, info=info, belief=belief, starts=starts,
                                  seed=seed, **options)
    out = []
    for k in ks:
        plan, _ = _plan_start(backend, game, x0, info, belief, options, rounds[number][k])
        out.append(summary(plan))
    return out


def _worker_screens(payload: bytes, number: int, ks: Sequence[int]) -> list[Screen]:
    """In a worker: the screens (first steps) of starts ``ks`` of round ``number``."""
    from ..backends import get_backend

    name, game, x0, info, belief, starts, seed, options = pickle.loads(payload)
    backend: Any = get_backend(name)  # one with start_rounds and plan_steps
    rounds = backend.start_rounds(game, x0, info=info, belief=belief, starts=starts,
                                  seed=seed, **options)
    return [screen(_run(backend, game, x0, info, belief, options, rounds[number][k]))
            for k in ks]


def _run(backend: Any, game: Any, x0: Any, info: str, belief: Any, options: dict[str, Any],
         start: Start) -> StartRun:
    """One start's plan, step by step (:class:`~stackopt.pipeline.screen.StartRun`)."""
    return StartRun(lambda: backend.plan_steps(game, x0, info=info, belief=belief,
                                               **{**options, **start()}))


def _dumps(value: Any) -> bytes:
    """``value`` pickled for a spawned worker (by cloudpickle when installed: lambdas too)."""
    try:
        import cloudpickle
    except ImportError:  # the dask extra brings it; plain pickle takes module-level functions
        dump: Callable[[Any], bytes] = pickle.dumps
    else:
        dump = cloudpickle.dumps
    try:
        return dump(value)
    except Exception as exc:  # pickling reports by many types
        raise GameError(f"workers > 1 sends the game and its options to worker processes, "
                        f"and they do not pickle ({type(exc).__name__}: {exc}); use "
                        f"workers=1 or module-level functions (or install cloudpickle)"
                        ) from None


def solve_from_starts(backend: Any, game: Any, x0: Any, info: str, belief: Any, tol: float,
                      starts: int, seed: int, options: dict[str, Any],
                      progress: bool | None = None, workers: int = 1) -> Result:
    """Plan, choose by the leader's anticipated cost, realize and grade (module docstring).

    Parameters
    ----------
    backend : Backend
        Its ``plan``; its ``start_rounds``, when it has one, proposes the starts.
    game, x0, info, belief
        As :func:`stackopt.solve`.
    tol : float
        The grading tolerance.
    starts : int
        The number of starts asked for (1: the backend's default start, with
        its fallbacks).
    seed : int
        Seed of the backend's random starts.
    options : dict
        The backend's options.
    progress : bool or None
        The progress bar (:func:`~stackopt.backends.base.progress_bar`, one
        unit a start, the iterations of an iterative backend on its postfix):
        None on a terminal once the solve has run 2 s, True always, False never.
    workers : int
        Processes that plan a round's starts (1: here, one after the other;
        the result is the same, see the module docstring).

    Returns
    -------
    Result
        The chosen plan's realized play; with several starts
        ``stats.extra["starts"]`` reports them (``tried``, ``succeeded``,
        ``optimal``: the realized ones graded optimal, ``best``: the index
        returned, ``seed``, ``planned_leader_costs``, ``statuses``; screened
        starts also ``pruned``, the starts stopped because they cannot win,
        reported with cost inf and status ``"pruned"``, and ``same_plan``,
        ``{start: the start whose plan it is}``), and after
        fallbacks ``stats.extra["fallbacks"]`` the statuses of the rounds
        before.
    """
    rounds_of = getattr(backend, "start_rounds", None)
    rounds: list[list[Start]] | None = None if rounds_of is None else rounds_of(
        game, x0, info=info, belief=belief, starts=starts, seed=seed, **options)
    if rounds is None and not bar_wanted(progress):
        return realize(backend.plan(game, x0, info=info, belief=belief, **options), tol)
    name = getattr(backend, "name", type(backend).__name__)
    with progress_bar(1 if rounds is None else len(rounds[0]), f"{name} solve", progress) as bar:
        if rounds is None:
            result = realize(backend.plan(game, x0, info=info, belief=belief, **options), tol)
            if bar is not None:
                bar.update(1)
            return result
        remote = ((name, game, x0, info, belief, starts, seed, options), workers) \
            if workers > 1 else None
        return _from_rounds(backend, game, x0, info, belief, tol, seed, options, rounds,
                            bar, name, remote)


def _on_workers(remote: tuple[tuple[Any, ...], int], number: int, count: int, bar: Any,
                work: Callable[[bytes, int, Sequence[int]], list[Any]]) -> list[Any]:
    """``work`` (a worker's summaries or screens) of round ``number``'s ``count`` starts."""
    arguments, workers = remote
    payload = _dumps(arguments)
    parts = [list(range(count))[w::workers] for w in range(min(workers, count))]
    out: list[Any] = [None] * count
    with spawn_pool(len(parts)) as pool:
        futures = [pool.submit(work, payload, number, ks) for ks in parts]
        for ks, fut in zip(parts, futures):
            for k, got in zip(ks, fut.result()):
                out[k] = got
            if bar is not None:
                bar.update(len(ks))
    return out


class _Round:
    """One round's plans: planned whole (a backend without ``plan_steps``) or step by step.

    Step by step (several starts, :mod:`stackopt.pipeline.screen`): screened
    (here or on ``remote``'s workers), refined, and a start that was stopped
    is planned whole only when the walk down the ranking reaches it.
    """

    def __init__(self, backend: Any, game: Any, x0: Any, info: str, belief: Any,
                 options: dict[str, Any], starts: list[Start], number: int, tol: float,
                 bar: Any, remote: tuple[tuple[Any, ...], int] | None) -> None:
        self.args = (backend, game, x0, info, belief, options)
        self.starts = starts
        self.plans: dict[int, tuple[Any, list[Any]]] = {}
        self.runs: dict[int, StartRun] = {}
        self.refined: Refined | None = None
        count = len(starts)
        if count > 1 and hasattr(backend, "plan_steps"):
            if remote is not None:
                screens = _on_workers(remote, number, count, bar, _worker_screens)
            else:
                screens = []
                for k in range(count):
                    self.runs[k] = _run(*self.args, starts[k])
                    screens.append(screen(self.runs[k]))
                    if bar is not None:
                        bar.update(1)
            self.refined = refine(screens, self.run_of, tol)
            self.summaries = list(self.refined.summaries)
        elif remote is not None and count > 1:
            self.summaries = _on_workers(remote, number, count, bar, _worker_summaries)
        else:
            for k, start in enumerate(starts):
                self.plans[k] = _plan_start(*self.args, start)
                if bar is not None:
                    bar.update(1)
            self.summaries = [summary(self.plans[k][0]) for k in range(count)]

    def run_of(self, k: int) -> StartRun:
        """Start k's run, past its first step (planned again after a remote screen)."""
        if k not in self.runs:
            self.runs[k] = _run(*self.args, self.starts[k])
            self.runs[k].advance()
        return self.runs[k]

    def plan(self, k: int) -> tuple[Any, list[Any]]:
        """Start k's whole plan and its warnings (its run finished: the same solves)."""
        if k not in self.plans:
            if self.refined is not None:
                self.plans[k] = self.run_of(k).finish()
                self.summaries[k] = summary(self.plans[k][0])
            else:  # planned by a worker: the same plan, from the same start
                self.plans[k] = _plan_start(*self.args, self.starts[k])
        return self.plans[k]

    def order(self, done: set[int]) -> list[int]:
        """The starts not yet realized, converged first, by anticipated cost.

        The order of the starts breaks ties, after a start whose plan is
        another's (that one first: it was planned).
        """
        same = self.refined.same if self.refined is not None else {}
        return sorted((k for k in range(len(self.summaries)) if k not in done),
                      key=lambda k: (self.summaries[k][0], self.summaries[k][1], k in same, k))

    def stopped(self) -> list[int]:
        """The starts stopped by the refinement and not planned whole since."""
        if self.refined is None:
            return []
        return [k for k in (*self.refined.pruned, *self.refined.same) if k not in self.plans]

    def report(self, best: int, optimal: int, seed: int) -> dict[str, Any]:
        """``stats.extra["starts"]`` (see :func:`solve_from_starts`)."""
        costs = [cost for _, cost, _ in self.summaries]
        out: dict[str, Any] = {
            "tried": len(costs), "succeeded": sum(math.isfinite(c) for c in costs),
            "optimal": optimal, "best": best, "seed": seed, "planned_leader_costs": costs,
            "statuses": [status for _, _, status in self.summaries]}
        if self.refined is not None:
            out["pruned"] = [k for k in self.refined.pruned if k not in self.plans]
            out["same_plan"] = {k: j for k, j in self.refined.same.items()
                                if k not in self.plans}
        return out


def _from_rounds(backend: Any, game: Any, x0: Any, info: str, belief: Any, tol: float,
                 seed: int, options: dict[str, Any], rounds: list[list[Start]],
                 bar: Any, name: str, remote: tuple[tuple[Any, ...], int] | None = None
                 ) -> Result:
    """:func:`solve_from_starts` over the backend's rounds of starts, ``bar`` ticked per plan.

    ``remote``: the arguments of :func:`_worker_summaries` (the backend's
    name, the game, ..., the options) and the number of workers that plan
    the rounds of several starts (None: every plan here).
    """
    failed_before: list[str] = []
    result: Result | None = None
    caught: list[warnings.WarningMessage] = []
    for number, starts_of_round in enumerate(rounds):
        if bar is not None and number > 0:  # a fallback round: the bar counts its starts
            bar.reset(total=len(starts_of_round))
            bar.set_description(f"{name} solve: fallback {number}")
        plans = _Round(backend, game, x0, info, belief, options, starts_of_round, number, tol,
                       bar, remote)
        chosen: tuple[int, Result, list[warnings.WarningMessage]] | None = None
        optimal = 0
        done: set[int] = set()
        while True:
            for k in plans.order(done):
                if chosen is not None and chosen[1].status.ok and \
                        math.isinf(plans.summaries[k][1]):
                    break  # only plans that did not converge are left
                done.add(k)
                plan, seen_before = plans.plan(k)
                with warnings.catch_warnings(record=True) as seen:
                    warnings.simplefilter("always")
                    realized = realize(plan, tol)
                if realized.status is Status.OPTIMAL:
                    optimal += 1
                    chosen = (k, realized, seen_before + list(seen))
                    break
                if chosen is None or (realized.status.ok and not chosen[1].status.ok):
                    chosen = (k, realized, seen_before + list(seen))
            stopped = plans.stopped()
            if optimal or not stopped:
                break
            # no plan graded optimal: the stopped starts are planned whole and ranked too
            for k in stopped:
                plans.plan(k)
        assert chosen is not None
        best, result, caught = chosen
        if len(plans.summaries) > 1:
            result.stats.extra["starts"] = plans.report(best, optimal, seed)
        if result.status.ok:
            break
        failed_before.append(result.status.value)
    assert result is not None
    if failed_before and result.status.ok:
        result.stats.extra["fallbacks"] = failed_before
    _replay(caught)
    return result


__all__ = ["Start", "solve_from_starts"]
