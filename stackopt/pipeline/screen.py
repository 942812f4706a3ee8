r"""A multistart's starts planned step by step, and stopped when they cannot win.

A backend whose plan is a homotopy (casadi: Scholtes' relaxation, five IPOPT
solves or more) can plan a start step by step (``plan_steps``: a generator
that yields each solved step's :class:`~stackopt.backends.casadi.homotopy.Iterate`,
its ``cost``, the leader's anticipated cost of the relaxed problem's
solution, and its ``play``, and returns the plan).  A round of starts
(:func:`stackopt.pipeline.starts.solve_from_starts`) is then planned in two
phases:

1. **Screen** (:func:`screen`): every start's first step (from a start on
   the believed follower's response, the one step all starts need).  Starts
   whose first iterates are the same play (:func:`same_play`, to the grading
   ``tol``) are one group: the rest of a homotopy continues from its
   iterate (and its multipliers, which need not be unique), so they end at
   the same plan (on the 28 published problems within :math:`10^{-9}`
   relative of each other).
2. **Refine** (:func:`refine`): the groups' first starts, in the order of
   their first iterates' costs, each continued step by step while
   :math:`c_k \le c^\star + m \max(1, |c^\star|)` at its first step and
   :math:`c_k < c^\star` at the later ones, :math:`c^\star` the final cost of
   the best plan refined so far and :math:`m` :data:`PRUNE_MARGIN`, and while
   its iterate is not the play of a refined start at the same step.  A
   start stopped so is ``pruned`` (it cannot win: the relaxation
   only enlarges the feasible set, so along a path of local solutions the
   cost rises as :math:`\varepsilon \to 0`: a later step's iterate no
   cheaper than :math:`c^\star` ends no cheaper; the first step, a cold solve,
   can land in another basin than its path's end, hence the margin) or
   ``same`` (its plan is that start's).

A refined start is the same sequence of solves as its whole plan, so its
numbers are those of a plan from that start.  Both phases are deterministic
functions of the starts, so ``workers > 1`` (the screen on worker
processes, the refinement here from the same starts) gives the serial
result.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..result import Status
from .realize import planned_leader_cost

#: A start is pruned while its iterate's cost exceeds the best refined plan's cost
#: :math:`c^\star` by more than this times :math:`\max(1, |c^\star|)` (module
#: docstring).  On the 28 published problems a first iterate (eps = 0.1) is at most
#: 0.078 of its final cost above it (bf_1982_01, a start whose first step lands in
#: another basin); the costs of the local plans there differ by 0.2 to 3 (relative).
PRUNE_MARGIN = 0.1

#: A start's status in ``stats.extra["starts"]["statuses"]`` when it was stopped
#: because it cannot win (its cost is reported as inf: it has no plan).
PRUNED = "pruned"

#: What the ranking reads of a plan: (not converged, anticipated cost, status value).
Summary = tuple[bool, float, str]


def planned(plan: Any) -> float:
    """The leader's anticipated cost of a converged plan (inf for one that is not)."""
    if plan.failure is not None or not plan.status.ok:
        return math.inf
    how = plan.realization
    cost = planned_leader_cost(how.game, how.x0, plan)
    return cost if math.isfinite(cost) else math.inf


def summary(plan: Any) -> Summary:
    """A plan as the ranking reads it (a ``Summary``)."""
    failed = plan.failure is not None or not plan.status.ok
    status = plan.status.value if plan.failure is None else Status.SOLVER_ERROR.value
    return failed, planned(plan), status


def same_play(a: Any, b: Any, tol: float) -> bool:
    r"""Whether two plays agree to ``tol``: :math:`\max|a - b| \le tol \max(1, \max|a|)`."""
    if a is None or b is None or np.shape(a) != np.shape(b):
        return False
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return bool(np.max(np.abs(a - b), initial=0.0)
                <= tol * max(1.0, float(np.max(np.abs(a), initial=0.0))))


@dataclass
class StartRun:
    """One start's plan, step by step (the backend's ``plan_steps``), and its warnings.

    ``make()`` creates the generator (the start's options are computed then:
    its seeded point and the believed follower's response to it).
    """

    make: Callable[[], Any]
    steps: Any = None
    plan: Any = None
    last: Any = None  # the last Iterate
    path: list[Any] = field(default_factory=list)  # the plays of its steps, in order
    seen: list[Any] = field(default_factory=list)

    def advance(self) -> bool:
        """The next step (True), or the plan when there is none left (False)."""
        if self.plan is not None:
            return False
        with warnings.catch_warnings(record=True) as seen:
            warnings.simplefilter("always")
            try:
                if self.steps is None:
                    self.steps = self.make()
                self.last = next(self.steps)
                self.path.append(self.last.play)
                return True
            except StopIteration as done:
                self.plan = done.value
                return False
            finally:
                self.seen.extend(seen)

    def finish(self) -> tuple[Any, list[Any]]:
        """The plan (its remaining steps run) and the warnings it raised."""
        while self.advance():
            pass
        return self.plan, self.seen


#: What the screen reads of a start after its first step: the plan's summary when it
#: ended there (else None), its first iterate's cost and play.
Screen = tuple["Summary | None", float, Any]


def screen(run: StartRun) -> Screen:
    """Phase 1 of the module docstring on one start: its first step."""
    if not run.advance():
        return summary(run.plan), math.inf, None
    return None, float(run.last.cost), run.last.play


@dataclass
class Refined:
    """What :func:`refine` decides per start of a round."""

    summaries: list[Summary]
    #: start -> the start whose plan it is (its first iterate or a later one is that play)
    same: dict[int, int]
    pruned: list[int]


def refine(screens: Sequence[Screen], run_of: Callable[[int], StartRun], tol: float
           ) -> Refined:
    """Phase 2 of the module docstring: group, refine the groups' best, prune the rest.

    ``run_of(k)``: start k's run, advanced past its first step (here: the
    screen's own run; after a screen on workers: planned again).
    """
    count = len(screens)
    out: list[Summary | None] = [s for s, _, _ in screens]
    same: dict[int, int] = {}
    firsts: list[int] = []
    for k, (done, _, play) in enumerate(screens):
        if done is not None:
            continue
        j = next((j for j in firsts if same_play(screens[j][2], play, tol)), None)
        if j is None:
            firsts.append(k)
        else:
            same[k] = j
    best = math.inf
    refined: list[tuple[int, list[Any]]] = []
    pruned: list[int] = []
    for k in sorted(firsts, key=lambda k: (screens[k][1], k)):
        run = run_of(k)
        while True:
            cost = float(run.last.cost)
            step = len(run.path) - 1
            if cost > best + PRUNE_MARGIN * max(1.0, abs(best)) or (step and cost >= best):
                pruned.append(k)
                break
            j = next((j for j, path in refined
                      if step < len(path) and same_play(path[step], run.last.play, tol)), None)
            if j is not None:
                same[k] = j
                break
            if not run.advance():
                done = out[k] = summary(run.plan)
                if not done[0]:
                    # the larger of its last iterate's cost and its plan's: a plan moved
                    # after its last step (an escape lowers the cost, a second-order
                    # restart may raise it) prunes no start by a cost it does not have
                    best = min(best, max(float(run.last.cost), done[1]))
                    refined.append((k, run.path))
                break
    pruned_all = set(pruned)

    def resolved(k: int) -> Summary:
        seen = set()
        while k in same and k not in seen:
            seen.add(k)
            k = same[k]
        if k in pruned_all:
            return True, math.inf, PRUNED
        got = out[k]
        assert got is not None
        return got

    for k in list(same):
        if resolved(k)[2] == PRUNED:
            pruned_all.add(k)
    summaries = [resolved(k) for k in range(count)]
    return Refined(summaries, {k: j for k, j in same.items() if k not in pruned_all},
                   sorted(pruned_all))


__all__ = ["PRUNED", "PRUNE_MARGIN", "Refined", "Screen", "StartRun", "Summary", "planned",
           "refine", "same_play", "screen", "summary"]
