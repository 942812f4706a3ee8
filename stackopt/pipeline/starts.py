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
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence
from typing import Any

from ..backends.base import progress_bar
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


def solve_from_starts(backend: Any, game: Any, x0: Any, info: str, belief: Any, tol: float,
                      starts: int, seed: int, options: dict[str, Any],
                      progress: bool | None = None) -> Result:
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
    name = getattr(backend, "name", type(backend).__name__)
    with progress_bar(1 if rounds is None else len(rounds[0]), f"{name} solve", progress) as bar:
        if rounds is None:
            result = realize(backend.plan(game, x0, info=info, belief=belief, **options), tol)
            if bar is not None:
                bar.update(1)
            return result
        return _from_rounds(backend, game, x0, info, belief, tol, seed, options, rounds,
                            bar, name)


def _from_rounds(backend: Any, game: Any, x0: Any, info: str, belief: Any, tol: float,
                 seed: int, options: dict[str, Any], rounds: list[list[Start]],
                 bar: Any, name: str) -> Result:
    """:func:`solve_from_starts` over the backend's rounds of starts, ``bar`` ticked per plan."""
    failed_before: list[str] = []
    result: Result | None = None
    caught: list[warnings.WarningMessage] = []
    for number, starts_of_round in enumerate(rounds):
        if bar is not None and number > 0:  # a fallback round: the bar counts its starts
            bar.reset(total=len(starts_of_round))
            bar.set_description(f"{name} solve: fallback {number}")
        plans = []
        for start in starts_of_round:
            with warnings.catch_warnings(record=True) as seen:
                warnings.simplefilter("always")
                plan = backend.plan(game, x0, info=info, belief=belief,
                                    **{**options, **start()})
            plans.append((plan, list(seen)))
            if bar is not None:
                bar.update(1)
        costs = [_planned(p) for p, _ in plans]
        # converged plans first, by anticipated cost; the order of the starts breaks ties
        order = sorted(range(len(plans)), key=lambda k: (
            plans[k][0].failure is not None or not plans[k][0].status.ok, costs[k]))
        chosen: tuple[int, Result, list[warnings.WarningMessage]] | None = None
        optimal = 0
        for k in order:
            if chosen is not None and chosen[1].status.ok and math.isinf(costs[k]):
                break  # only plans that did not converge are left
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
        if len(plans) > 1:
            result.stats.extra["starts"] = {
                "tried": len(plans), "succeeded": sum(math.isfinite(c) for c in costs),
                "optimal": optimal, "best": best, "seed": seed,
                "planned_leader_costs": costs,
                "statuses": [p.status.value if p.failure is None else Status.SOLVER_ERROR.value
                             for p, _ in plans]}
        if result.status.ok:
            break
        failed_before.append(result.status.value)
    assert result is not None
    if failed_before and result.status.ok:
        result.stats.extra["fallbacks"] = failed_before
    _replay(caught)
    return result


__all__ = ["Start", "solve_from_starts"]
