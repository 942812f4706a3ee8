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

With ``workers > 1`` a round's starts are planned on that many spawned
processes (:func:`~stackopt.backends.base.spawn_pool`), each worker
re-creating the backend's rounds (they are seeded, so the same starts) and
returning per start only what the ranking reads: whether it converged, its
anticipated cost and its status.  The plans are then realized in the same
order, each re-planned here from its start (a plan is a deterministic
function of its start), so the result is the one of ``workers=1``; what
the workers save is the plans that are not realized.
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
from .realize import planned_leader_cost, realize

#: A start: the option overrides of one plan (e.g. ``{"initial_guess": point}``),
#: computed only when its round is reached.
Start = Callable[[], dict[str, Any]]


def _planned(plan: Any) -> float:
    """The leader's anticipated cost of a converged plan (inf for one that is not)."""
    if plan.failure is not None or not plan.status.ok:
        return math.inf
    how = plan.realization
    cost = planned_leader_cost(how.game, how.x0, plan)
    return cost if math.isfinite(cost) else math.inf


def _replay(caught: Sequence[warnings.WarningMessage]) -> None:
    for w in caught:
        warn(str(w.message), w.category)


#: What the ranking reads of a plan: (not converged, anticipated cost, status value).
Summary = tuple[bool, float, str]


def _summary(plan: Any) -> Summary:
    failed = plan.failure is not None or not plan.status.ok
    status = plan.status.value if plan.failure is None else Status.SOLVER_ERROR.value
    return failed, _planned(plan), status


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
        out.append(_summary(plan))
    return out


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
        returned, ``seed``, ``planned_leader_costs``, ``statuses``), and after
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


def _summaries_on(remote: tuple[tuple[Any, ...], int], number: int, count: int,
                  bar: Any) -> list[Summary]:
    """The summaries of round ``number``'s ``count`` starts, planned on ``remote``'s workers."""
    arguments, workers = remote
    payload = _dumps(arguments)
    parts = [list(range(count))[w::workers] for w in range(min(workers, count))]
    out: list[Summary | None] = [None] * count
    with spawn_pool(len(parts)) as pool:
        futures = [pool.submit(_worker_summaries, payload, number, ks) for ks in parts]
        for ks, fut in zip(parts, futures):
            for k, got in zip(ks, fut.result()):
                out[k] = got
            if bar is not None:
                bar.update(len(ks))
    return [s for s in out if s is not None]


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
        plans: dict[int, tuple[Any, list[Any]]] = {}
        if remote is not None and len(starts_of_round) > 1:
            summaries = _summaries_on(remote, number, len(starts_of_round), bar)
        else:
            for k, start in enumerate(starts_of_round):
                plans[k] = _plan_start(backend, game, x0, info, belief, options, start)
                if bar is not None:
                    bar.update(1)
            summaries = [_summary(plans[k][0]) for k in range(len(starts_of_round))]
        costs = [cost for _, cost, _ in summaries]
        # converged plans first, by anticipated cost; the order of the starts breaks ties
        order = sorted(range(len(summaries)), key=lambda k: (summaries[k][0], costs[k]))
        chosen: tuple[int, Result, list[warnings.WarningMessage]] | None = None
        optimal = 0
        for k in order:
            if chosen is not None and chosen[1].status.ok and math.isinf(costs[k]):
                break  # only plans that did not converge are left
            if k not in plans:  # planned by a worker: the same plan, from the same start
                plans[k] = _plan_start(backend, game, x0, info, belief, options,
                                       starts_of_round[k])
            with warnings.catch_warnings(record=True) as seen:
                warnings.simplefilter("always")
                realized = realize(plans[k][0], tol)
            if realized.status is Status.OPTIMAL:
                optimal += 1
                chosen = (k, realized, plans[k][1] + list(seen))
                break
            if chosen is None or (realized.status.ok and not chosen[1].status.ok):
                chosen = (k, realized, plans[k][1] + list(seen))
        assert chosen is not None
        best, result, caught = chosen
        if len(summaries) > 1:
            result.stats.extra["starts"] = {
                "tried": len(summaries), "succeeded": sum(math.isfinite(c) for c in costs),
                "optimal": optimal, "best": best, "seed": seed,
                "planned_leader_costs": costs,
                "statuses": [status for _, _, status in summaries]}
        if result.status.ok:
            break
        failed_before.append(result.status.value)
    assert result is not None
    if failed_before and result.status.ok:
        result.stats.extra["fallbacks"] = failed_before
    _replay(caught)
    return result


__all__ = ["Start", "solve_from_starts"]
