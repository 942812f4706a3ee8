"""The global backend: certified optima against published values, enumeration and casadi.

Expected values come from the papers (tests/bilevel_problems.py cites each),
from a hand derivation (Mersha and Dempe's example below) or from the
exhaustive enumeration of the follower's active sets by other solvers
(tests/global_reference.py: HiGHS and Clarabel, no SCIP, no IPOPT).
"""

from __future__ import annotations

import math
import warnings

import casadi as ca
import numpy as np
import pytest
from bilevel_problems import PROBLEMS, by_name
from global_reference import random_boxed_followers, random_linear_bilevel
from tolerances import GLOBAL

import stackopt as so
from stackopt.exceptions import BackendNotFound, GameError
from stackopt.games.convex import ConvexGame
from stackopt.games.nonlinear import NonlinearGame
from stackopt.games.player import PlayerModel

pytestmark = [getattr(pytest.mark, "global"), pytest.mark.casadi]

#: Outside the class: a follower constraint quadratic in y (Dempe 1992, y^2 <= x).
REFUSED = {"d_1992_01"}


def _slack(value: float) -> float:
    """A cost's allowance against a proved bound: SCIP's gap limits (relative and absolute)."""
    return GLOBAL["gap_rel"] * max(1.0, abs(value))


def _quiet(*args: object, **kwargs: object) -> so.Result:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return so.solve(*args, **kwargs)


@pytest.mark.filterwarnings("ignore:.*best response is not unique")  # LP followers
@pytest.mark.parametrize("name", [p.name for p in PROBLEMS if p.name not in REFUSED])
def test_published_problems_reach_the_published_optimum_with_a_proved_bound(name: str) -> None:
    published = by_name(name)
    res = so.solve(published.build(), backend="global")
    assert res.status.value == "optimal", res.stats.extra.get("accuracy")
    assert abs(res.leader_cost - published.best) <= GLOBAL["vs_published_rel"] * max(
        1.0, abs(published.best))
    # the bound is proved: below the optimum, and within SCIP's gap of the plan's cost
    assert res.lower_bound <= published.best + _slack(published.best)
    assert res.leader_cost - res.lower_bound <= _slack(res.lower_bound)


def mersha_dempe() -> so.Bilevel:
    r"""Mersha and Dempe (2006), as Example 2.1 of Dempe et al., Bilevel Programming Problems
    (Springer 2015): min -x - 2y s.t. 2x - 3y >= -12, x + y <= 14, y in
    argmin {-y : -3x + y <= -3, 3x + y <= 30}; x has no bound.

    By hand: the follower answers y = min(3x - 3, 30 - 3x) (feasible for x in
    [1, 9]); the leader's rows cut the graph into x in [1, 3] (F = 6 - 7x, best
    -15 at x = 3) and x in [8, 9] (F = 5x - 60, best -20 at x = 8, y = 6): a
    local optimum at -15 and the global one at -20.
    """
    return so.Bilevel(1, 1, lambda x, y: -x[0] - 2 * y[0], lambda x, y: -y[0],
                      leader_constraints=lambda x, y: [-2 * x[0] + 3 * y[0] - 12,
                                                       x[0] + y[0] - 14],
                      follower_constraints=lambda x, y: [-3 * x[0] + y[0] + 3,
                                                         3 * x[0] + y[0] - 30])


def test_a_local_optimum_is_refuted_and_the_global_one_certified() -> None:
    local = _quiet(mersha_dempe())  # casadi from its default start
    assert local.status.value == "optimal"
    assert abs(local.leader_cost + 15.0) <= _slack(15.0)  # the region x in [1, 3]
    assert local.leader_optimality == "stationary"  # a local optimum, and it says no more
    best = so.solve(mersha_dempe(), backend="global")
    assert best.status.value == "optimal"
    assert abs(best.leader_cost + 20.0) <= _slack(20.0)
    assert best.leader_optimality == "global"
    assert abs(float(best.u_leader[0]) - 8.0) <= GLOBAL["vs_published_rel"] * 8.0
    assert abs(float(best.u_follower[0]) - 6.0) <= GLOBAL["vs_published_rel"] * 6.0
    assert -20.0 - _slack(20.0) <= best.lower_bound <= -20.0 + _slack(20.0)
    with pytest.warns(UserWarning, match="found a better plan"):
        refuted = so.solve(mersha_dempe(), certify=True)
    assert refuted.certified is False and refuted.leader_optimality == "stationary"
    assert refuted.lower_bound <= -20.0 + _slack(20.0)
    assert refuted.stats.extra["certificate"]["planned_leader_cost"] <= -20.0 + _slack(20.0)
    certified = _quiet(mersha_dempe(), starts=8, certify=True)
    assert certified.certified is True and certified.leader_optimality == "global"
    assert abs(certified.leader_cost + 20.0) <= _slack(20.0)
    data = certified.to_dict()
    assert data["certified"] is True and data["leader_optimality"] == "global"
    assert data["lower_bound"] <= -20.0 + _slack(20.0)


@pytest.mark.qp  # the enumeration's convex pieces are solved by cvxpy/Clarabel
@pytest.mark.parametrize("kind", ["LP-LP", "QP-LP", "QP-QP"])
@pytest.mark.parametrize("seed", range(4))
def test_random_bilevel_programs_agree_with_the_enumeration_of_active_sets(kind: str,
                                                                           seed: int) -> None:
    program = random_linear_bilevel(seed, kind)
    exact = program.enumerate()
    assert math.isfinite(exact)
    best = so.solve(program.problem(), backend="global")
    assert best.status.value == "optimal", best.stats.extra.get("accuracy")
    assert abs(best.leader_cost - exact) <= _slack(exact)
    assert best.lower_bound <= exact + _slack(exact)
    local = _quiet(program.problem(), starts=16, certify=True)
    if local.status.ok:
        # a local answer is a bilevel-feasible plan: never below the proved bound, and
        # the global one never worse than it
        assert local.leader_cost >= best.lower_bound - _slack(best.lower_bound)
        assert best.leader_cost <= local.leader_cost + _slack(local.leader_cost)
        if local.certified:
            assert abs(local.leader_cost - best.leader_cost) <= _slack(best.leader_cost)


def _bounded_game(seed: int, n: int, T: int, radius: float) -> tuple[ConvexGame, np.ndarray]:
    """An open-loop LQ game with a box on the follower's input (spectral radius ``radius``)."""
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    A *= radius / max(abs(np.linalg.eigvals(A)))
    M = rng.normal(size=(n, n))
    lq = so.LQGame(A=A, B_leader=rng.normal(size=(n, 1)), B_follower=rng.normal(size=(n, 1)),
                   leader=so.QuadraticCost(np.eye(n), np.eye(1)),
                   follower=so.QuadraticCost(M @ M.T / n + np.eye(n), np.eye(1)), horizon=T)
    game = ConvexGame.from_lq(lq, follower=dict(u_lower=[-0.3], u_upper=[0.3]))
    return game, rng.normal(size=n) * 2


@pytest.mark.parametrize(("seed", "n", "T", "radius"),
                         [(0, 2, 5, 3.5), (1, 2, 5, 0.8), (2, 2, 10, 1.2), (3, 1, 20, 1.1),
                          (4, 2, 20, 1.05)])
def test_open_loop_games_with_bounded_followers_against_casadi(seed: int, n: int, T: int,
                                                               radius: float) -> None:
    game, x0 = _bounded_game(seed, n, T, radius)
    best = so.solve(game, x0, backend="global")
    assert best.status.value == "optimal", best.stats.extra.get("accuracy")
    assert best.leader_cost - best.lower_bound <= _slack(best.lower_bound)
    local = _quiet(game, x0, backend="casadi", starts=8)
    assert local.status.ok
    assert local.leader_cost >= best.lower_bound - _slack(best.lower_bound)
    assert best.leader_cost <= local.leader_cost + _slack(local.leader_cost)
    # the follower's box is honoured by the realized play
    assert np.all(np.abs(best.u_follower) <= 0.3 + 1e-9)


def test_several_followers_of_an_lq_game_match_the_closed_form() -> None:
    game = so.LQGame(A=np.array([[1.1]]), B_leader=1.0,
                     B_follower=[np.array([[0.5]]), np.array([[0.7]])],
                     leader=so.QuadraticCost(1, 1),
                     follower=[so.QuadraticCost(2, 1), so.QuadraticCost(1, 3)], horizon=4)
    exact = so.solve(game, [1.0], backend="lq")
    best = so.solve(game, [1.0], backend="global")
    assert best.status.value == "optimal"
    assert abs(best.leader_cost - exact.leader_cost) <= GLOBAL["vs_lq_rel"] * exact.leader_cost
    assert best.lower_bound <= exact.leader_cost + _slack(exact.leader_cost)


@pytest.mark.qp  # the enumeration's pieces are solved by cvxpy/Clarabel
@pytest.mark.parametrize("seed", range(2))
def test_two_constrained_followers_agree_with_the_enumeration_of_their_patterns(
        seed: int) -> None:
    reference = random_boxed_followers(seed, 2)
    exact, plan = reference.enumerate()  # 81 patterns of the 4 bounded inputs
    best = so.solve(reference.game(), reference.x0, backend="global")
    assert best.status.value == "optimal", best.stats.extra.get("accuracy")
    assert abs(best.leader_cost - exact) <= _slack(exact)
    assert best.lower_bound <= exact + _slack(exact)
    # the enumeration's plan is Clarabel's (1e-8); the leader's cost is strictly convex in it
    assert np.max(np.abs(best.u_leader.ravel() - plan)) <= 1e-6
    # each TRUE follower's box is honoured, and graded on its own problem
    for j, u in enumerate(best.u_follower):
        assert np.all(np.abs(u) <= reference.box + 1e-9)
        assert best.residuals[f"follower[{j}]_optimality_gap"] <= GLOBAL["gap_rel"]
    local = _quiet(reference.game(), reference.x0, backend="casadi", starts=8)
    if local.status.ok:
        assert best.leader_cost <= local.leader_cost + _slack(local.leader_cost)


def test_a_wrong_belief_of_two_constrained_followers_is_realized_by_the_truth() -> None:
    reference = random_boxed_followers(2, 3)
    game = reference.game()
    wrong = [m.with_quadratic(so.QuadraticCost(5 * np.eye(2), np.eye(1)))
             for m in game.followers]
    believed = so.solve(game, reference.x0, backend="global", belief=wrong)
    assert believed.status.ok, believed.stats.extra.get("accuracy")
    # the plan is played against the TRUE followers: each one's play is graded against
    # its own problem at the others' controls (an exact active-set solve, not SCIP's)
    truth = so.solve(game, reference.x0, backend="global")
    assert believed.leader_cost >= truth.lower_bound - _slack(truth.lower_bound)
    for j in range(2):
        assert believed.residuals[f"follower[{j}]_optimality_gap"] <= GLOBAL["gap_rel"]
        assert np.all(np.abs(believed.u_follower[j]) <= reference.box + 1e-9)


def test_a_time_limit_stops_with_user_limit_and_a_bound() -> None:
    game, x0 = _bounded_game(5, 3, 25, 1.1)  # 50 complementarity pairs: seconds to prove
    with pytest.warns(UserWarning, match="user_limit"):
        stopped = so.solve(game, x0, backend="global", time_limit=0.2)
    assert stopped.status.value == "user_limit"
    assert math.isfinite(stopped.lower_bound)
    local = _quiet(game, x0, backend="casadi")
    assert local.leader_cost >= stopped.lower_bound - _slack(stopped.lower_bound)


def test_a_node_limit_keeps_the_best_plan_found_with_its_bound() -> None:
    game, x0 = _bounded_game(5, 3, 25, 1.1)
    stopped = _quiet(game, x0, backend="global", max_iter=20)  # SCIP's nodes: deterministic
    assert stopped.status.value == "user_limit"
    extra = stopped.stats.extra
    assert extra["incumbent_leader_cost"] > stopped.lower_bound  # not proved optimal
    assert extra["gap"] > GLOBAL["gap_rel"]
    plan = extra["rejected"]["u_leader"]  # the best plan found, realized and kept
    assert plan.shape == (25, 1) and np.all(np.isfinite(plan))
    local = _quiet(game, x0, backend="casadi")
    assert local.leader_cost >= stopped.lower_bound - _slack(stopped.lower_bound)


@pytest.mark.parametrize(("problem", "match"), [
    (lambda: by_name("d_1992_01").build(), "follower_constraints .* not affine in the follower"),
    (lambda: so.Bilevel(1, 1, lambda x, y: ca.exp(x[0]) + y[0], lambda x, y: y[0],
                        follower_bounds=([0], [1])), "leader_objective is not quadratic"),
    (lambda: so.Bilevel(1, 1, lambda x, y: x[0] + y[0], lambda x, y: y[0] ** 4 - x[0] * y[0],
                        follower_bounds=([-1], [1])), "follower_objective is not quadratic"),
    (lambda: so.Bilevel(1, 1, lambda x, y: x[0] + y[0], lambda x, y: y[0],
                        leader_constraints=lambda x, y: x[0] ** 3 - 1,
                        follower_bounds=([0], [1])), "leader_constraints is not quadratic"),
])
def test_what_is_not_linear_or_quadratic_is_refused_by_name(problem: object, match: str) -> None:
    with pytest.raises(GameError, match=match):
        so.solve(problem(), backend="global")  # type: ignore[operator]


def test_a_nonconvex_follower_is_refused() -> None:
    problem = so.Bilevel(1, 1, lambda x, y: x[0] + y[0], lambda x, y: -y[0] ** 2 + x[0] * y[0],
                         follower_bounds=([-1], [1]))
    with pytest.raises(GameError, match="not convex"):
        so.solve(problem, backend="global", check_convexity=False)


def test_other_classes_are_refused() -> None:
    game, x0 = _bounded_game(0, 2, 3, 0.9)
    with pytest.raises(GameError, match="cannot solve"):
        so.solve(game, x0, info="feedback", backend="global")
    with pytest.raises(GameError, match="cannot solve"):
        so.solve(NonlinearGame.from_convex(game), x0, backend="global")
    quartic = PlayerModel(stage_cost=lambda x, uL, uF, t: uF[0] ** 4 + x[0] ** 2,
                          terminal_cost=lambda x: 0.0, u_lower=[-1], u_upper=[1])
    two = ConvexGame(np.eye(1), np.ones((1, 1)), [np.ones((1, 1)), np.ones((1, 1))],
                     PlayerModel.from_quadratic(so.QuadraticCost(1, 1), "leader"),
                     [quartic, quartic], horizon=3)
    with pytest.raises(GameError, match="follower.0.\\.stage_cost is not quadratic"):
        so.solve(two, np.ones(1), backend="global")
    with pytest.raises(GameError, match="time_limit"):
        so.solve(game, x0, backend="global", time_limit=-1)
    with pytest.raises(GameError, match="certify"):
        so.solve(game, x0, certify="yes")


def test_other_backends_prove_no_bound() -> None:
    res = _quiet(mersha_dempe())
    assert math.isnan(res.lower_bound) and res.certified is None
    assert res.to_dict()["lower_bound"] is None


def test_a_missing_pyscipopt_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    import importlib.util

    import stackopt.backends as registry

    real = importlib.util.find_spec
    monkeypatch.setattr(registry, "_FOUND", set())
    monkeypatch.setattr(registry, "_INSTANCES", {})
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "pyscipopt" else real(name, *a))
    with pytest.raises(BackendNotFound, match=r"pip install 'stackopt\[global\]'"):
        so.solve(mersha_dempe(), backend="global")
    assert "global" not in so.available_backends()
