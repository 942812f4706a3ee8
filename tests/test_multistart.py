"""The multistart that stops starts which cannot win (stackopt.pipeline.screen), issue 21 item 4.

The second code path is the exhaustive multistart: every start of the same
rounds (``start_rounds``) planned whole by the backend's ``plan``, one after
the other, as the multistart did before starts were stopped.  On the 28
published problems and on random limited-follower games:

* the chosen plan is the one of lowest anticipated cost among all the
  starts' whole plans (the pruning never drops the best start);
* no stopped start's whole plan ranks above the chosen one (an early-stopped
  start never wins against a plan the full solve ranks lower), and a start
  reported as another's plan (``same_plan``) has that plan's cost;
* a start that was not stopped reports exactly its whole plan's cost and status
  (a refined start is the same sequence of solves as a plan from it).
"""

from __future__ import annotations

import math
import warnings
from typing import Any

import numpy as np
import pytest
from bilevel_problems import PROBLEMS

import stackopt as so
from stackopt.pipeline.screen import PRUNED, refine, same_play, summary

pytest.importorskip("casadi")

from test_casadi import limited_game  # noqa: E402
from test_nonlinear_open_loop import well_game  # noqa: E402


def _quiet(fn: Any, *args: Any, **kwargs: Any) -> Any:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return fn(*args, **kwargs)


def _exhaustive(backend: Any, game: Any, x0: Any, belief: Any, starts: int, seed: int,
                options: dict[str, Any]) -> list[Any]:
    """Every start of the multistart's round planned whole (the pre-pruning multistart)."""
    rounds = backend.start_rounds(game, x0, info="open_loop", belief=belief, starts=starts,
                                  seed=seed, **options)
    assert rounds is not None and len(rounds) == 1
    return [_quiet(backend.plan, game, x0, info="open_loop", belief=belief,
                   **{**options, **start()}) for start in rounds[0]]


def _scale(c: float) -> float:
    return max(1.0, abs(c))


def _check_against_exhaustive(result: Any, plans: list[Any]) -> None:
    report = result.stats.extra["starts"]
    whole = [summary(p) for p in plans]
    costs = [c for _, c, _ in whole]
    best = min(c for failed, c, _ in whole if not failed)
    chosen = result.planned_leader_cost
    # the chosen plan is the best start's whole plan (to the plans' own agreement)
    assert chosen <= best + 1e-9 * _scale(best), (chosen, best, costs)
    assert result.status is so.Status.OPTIMAL
    k = report["best"]
    assert k not in report["pruned"] and k not in report["same_plan"]
    assert chosen == costs[k]
    for j in report["pruned"]:
        # a stopped start: its whole plan never ranks above the chosen one
        assert report["statuses"][j] == PRUNED and math.isinf(report["planned_leader_costs"][j])
        assert whole[j][0] or costs[j] >= chosen - 1e-9 * _scale(chosen), (j, costs[j], chosen)
    for j, i in report["same_plan"].items():
        # "the same plan": its whole plan's cost is that plan's, to the grading tolerance
        assert not whole[j][0] and costs[j] == pytest.approx(costs[i], rel=1e-7, abs=1e-7)
        assert report["planned_leader_costs"][j] == report["planned_leader_costs"][i]
    stopped = set(report["pruned"]) | set(report["same_plan"])
    for j in set(range(len(plans))) - stopped:
        # a refined start is the same sequence of solves as its whole plan
        assert report["planned_leader_costs"][j] == costs[j]
        assert report["statuses"][j] == whole[j][2]


@pytest.fixture(scope="module")
def casadi() -> Any:
    return so.backends.get_backend("casadi")


@pytest.mark.parametrize("p", PROBLEMS, ids=[p.name for p in PROBLEMS])
def test_published_problems_multistart_is_the_exhaustive_one(p: Any, casadi: Any) -> None:
    problem = p.build()
    result = _quiet(so.solve, problem, starts=8)
    options = {"initial_guess": problem.guess(None), "check_convexity": True}
    plans = _exhaustive(casadi, problem.game, problem.x0, None, 8, 0, options)
    _check_against_exhaustive(result, plans)


@pytest.mark.parametrize("seed", range(4))
def test_limited_follower_games_multistart_is_the_exhaustive_one(seed: int,
                                                                 casadi: Any) -> None:
    game, belief, x0 = limited_game(seed)
    model = game.follower.with_quadratic(belief)
    result = _quiet(so.solve, game, x0, backend="casadi", belief=model, starts=6, seed=seed)
    plans = _exhaustive(casadi, game, x0, model, 6, seed, {"check_convexity": True})
    _check_against_exhaustive(result, plans)


@pytest.mark.parametrize("x0", [[0.5], [-1.0]])
def test_a_nonlinear_game_multistart_is_the_exhaustive_one(x0: list[float],
                                                           casadi: Any) -> None:
    # a double-well follower (not convex: local certificates), its second-order restarts
    game = well_game()
    result = _quiet(so.solve, game, x0, check_convexity=False, starts=6, seed=1)
    plans = _exhaustive(casadi, game, x0, None, 6, 1, {"check_convexity": False})
    _check_against_exhaustive(result, plans)


def _lp_verdicts(p: Any, casadi: Any, count: int = 12) -> list[tuple[bool, bool]]:
    """At ``count`` plans sampled in the leader's box: (the LP check's, IPOPT's) feasibility."""
    problem = p.build()
    game, model = casadi.believed(problem.game, None)
    x0 = game.check_x0(problem.x0)
    lower, upper = game.leader.bounds_over(game.m_leader, game.horizon, game.time_offset)
    rng = np.random.default_rng(0)
    plans = [so.backends.base.sample_start(rng, np.zeros_like(lower), lower, upper)
             for _ in range(count)]
    prob, _ = casadi.response_problem(game, model)
    # the rows are affine: the LP decides
    assert prob.infeasibility([prob.parameters(x0, plan, model) for plan in plans]) is not None
    skipped = casadi.infeasible_plans(game, model, x0, plans, {}, checked=False)
    return [(not skip, _quiet(casadi.response_solution, game, plan, x0, model,
                              cost_only=True)[-1].ok) for plan, skip in zip(plans, skipped)]


@pytest.mark.parametrize("p", [p for p in PROBLEMS if p.kind == "LP"], ids=lambda p: p.name)
def test_a_response_the_lp_finds_infeasible_is_one_ipopt_rejects(p: Any, casadi: Any) -> None:
    # the seeded starts skip IPOPT where the LP's least violation exceeds IPOPT's
    # loosest tolerance: at such plans IPOPT's own solve of the response ends non-ok
    # (the start's fallback is the same), and at the others the LP finds them feasible
    verdicts = _lp_verdicts(p, casadi)
    assert all(lp == ipopt for lp, ipopt in verdicts), verdicts


def test_the_lp_check_finds_some_seeded_responses_infeasible(casadi: Any) -> None:
    # not vacuous: on cw_1988_01 some sampled plans leave the follower no feasible point
    found = {lp for lp, _ in _lp_verdicts(PROBLEMS[0], casadi)}
    assert found == {True, False}


def test_starts_share_the_compiled_problems(casadi: Any) -> None:
    # the seeded starts' follower responses and the realization use one built response
    # problem, and every start the one leader NLP: nothing is built per start
    problem = PROBLEMS[0].build()
    casadi.clear_cache()
    _quiet(so.solve, problem)
    one = casadi.cache_size
    casadi.clear_cache()
    _quiet(so.solve, problem, starts=8)
    assert casadi.cache_size == one


def test_plan_steps_run_to_the_end_is_the_plan(casadi: Any) -> None:
    game, belief, x0 = limited_game(1)
    model = game.follower.with_quadratic(belief)
    whole = _quiet(casadi.plan, game, x0, info="open_loop", belief=model)
    steps = casadi.plan_steps(game, x0, info="open_loop", belief=model)
    costs = []
    while True:
        try:
            costs.append(next(steps).cost)
        except StopIteration as done:
            stepped = done.value
            break
    assert len(costs) >= 5  # the default schedule's steps at least
    np.testing.assert_array_equal(stepped.u_leader, whole.u_leader)
    np.testing.assert_array_equal(stepped.u_follower, whole.u_follower)
    assert stepped.leader_residuals == whole.leader_residuals


# -- the refinement's decisions, on scripted runs ------------------------------------------

class _Iterate:
    def __init__(self, cost: float, play: list[float]) -> None:
        self.cost, self.play = cost, np.asarray(play, dtype=float)


class _Plan:
    """What ``summary`` reads of a converged plan with a given anticipated cost."""

    def __init__(self, cost: float) -> None:
        self.failure = None
        self.status = so.Status.OPTIMAL
        self.planned_leader_cost = cost
        self.realization = type("How", (), {"game": None, "x0": None})()


class _Run:
    """A start's scripted homotopy: its iterates (cost, play) and its plan's final cost."""

    def __init__(self, path: list[tuple[float, list[float]]], final: float) -> None:
        self.script, self.final = path, final
        self.path: list[Any] = []
        self.last: Any = None
        self.plan: Any = None
        self.steps_run = 0

    def advance(self) -> bool:
        if self.plan is not None:
            return False
        if self.steps_run < len(self.script):
            self.last = _Iterate(*self.script[self.steps_run])
            self.path.append(self.last.play)
            self.steps_run += 1
            return True
        self.plan = _Plan(self.final)
        return False


def _decide(runs: list[_Run], tol: float = 1e-7) -> Any:
    screens = []
    for run in runs:
        run.advance()
        screens.append((None, run.last.cost, run.last.play))
    return refine(screens, lambda k: runs[k], tol)


def test_refine_groups_prunes_and_keeps_the_best() -> None:
    runs = [_Run([(-5.2, [1.0]), (-5.05, [1.1]), (-5.0, [1.1])], -5.0),        # a local plan
            _Run([(-5.2, [1.0 + 1e-9]), (-5.05, [1.1]), (-5.0, [1.1])], -5.0),  # its group
            _Run([(-12.3, [3.0]), (-12.1, [3.1]), (-12.0, [3.1])], -12.0),     # the best
            _Run([(-3.0, [7.0]), (-2.9, [7.1])], -2.8),                        # far worse
            _Run([(-12.3, [2.0]), (-12.1, [3.1]), (-12.0, [3.1])], -12.0)]     # joins it
    decided = _decide(runs)
    # 1 is 0's group, 4 joins the best start's play at its second step; 0 (with its
    # group) and 3 are worse than -12 by more than the margin at their first steps
    assert decided.same == {4: 2}
    assert decided.pruned == [0, 1, 3]
    costs = [c for _, c, _ in decided.summaries]
    assert costs[2] == -12.0 and costs[4] == -12.0 and math.isinf(costs[3])
    # the best start ran to its end; the far worse one stopped at its first step
    assert runs[2].plan is not None and runs[3].steps_run == 1


def test_refine_keeps_a_start_whose_first_step_lands_in_another_basin() -> None:
    # first iterate 0.078 of its final cost above it (as bf_1982_01's start 2): within
    # the margin of the best plan so far, so it is refined, and it wins
    runs = [_Run([(-26.3, [1.0]), (-26.03, [1.0]), (-26.0, [1.0])], -26.0),
            _Run([(-25.5, [5.0]), (-27.1, [6.0]), (-27.0, [6.0])], -27.0)]
    decided = _decide(runs)
    assert decided.pruned == [] and decided.same == {}
    assert [c for _, c, _ in decided.summaries] == [-26.0, -27.0]


def test_same_play_is_relative_to_the_plays_size() -> None:
    assert same_play([1000.0, 0.0], [1000.0 + 5e-5, 0.0], 1e-7)
    assert not same_play([1.0, 0.0], [1.0 + 5e-7, 0.0], 1e-7)
    assert not same_play([1.0], [1.0, 2.0], 1e-7) and not same_play(None, [1.0], 1e-7)
