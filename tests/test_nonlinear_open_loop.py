"""Open-loop Stackelberg equilibria of a NonlinearGame (casadi backend).

The follower's problem is replaced by its first-order conditions (a local
Stackelberg equilibrium) and its response passes a second-order check.
Independent checks:

* on LQ games written as a NonlinearGame with symbolic dynamics (no
  matrices kept), the closed-form OLSE of the lq backend (an O(T) recursion
  with no NLP in it), with and without a belief different from the truth;
* on the unicycle problem, the bounds hold on the returned play and the TRUE
  follower's response is a local minimum of its own problem: no feasible
  perturbation of it, rolled out through the dynamics here, is cheaper;
* a follower whose stationary response is a local maximum (its stage cost
  :math:`(u^2 - 1)^2` has curvature -4 at 0) is reported non-ok.
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np
import pytest
from stackopt.problems import collision_unicycle as cu
from strategies import random_game
from tolerances import CASADI, NONLINEAR_OL

import stackopt as so
from stackopt.games.nonlinear import NonlinearGame

pytestmark = pytest.mark.casadi


def rel_err(a: Any, b: Any) -> float:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return float(np.max(np.abs(a - b)) / max(float(np.max(np.abs(b))), 1e-300))


def symbolic(lq: so.LQGame) -> NonlinearGame:
    """The LQ game as a NonlinearGame that keeps only its CasADi dynamics (no matrices)."""
    nl = NonlinearGame.from_lq(lq)
    return NonlinearGame(nl.dynamics, nl.n, nl.m_leader, nl.m_follower, nl.leader, nl.follower,
                         nl.horizon)


@pytest.mark.parametrize("seed,n,T,radius", [(0, 3, 8, 1.1), (1, 2, 6, 3.5), (2, 4, 40, 0.9),
                                             (3, 3, 12, 1.6)])
@pytest.mark.parametrize("with_belief", [False, True])
def test_lq_games_as_nonlinear_games_match_the_closed_form_olse(seed: int, n: int, T: int,
                                                                radius: float,
                                                                with_belief: bool) -> None:
    lq, belief, x0 = random_game(seed, n, 1, 2, T, radius)
    game = symbolic(lq)
    assert game.linear is None
    model = so.PlayerModel.from_quadratic(belief, "follower") if with_belief else None
    ref = so.solve(lq, x0, backend="lq", belief=belief if with_belief else None)
    res = so.solve(game, x0, belief=model)
    assert res.stats.backend == "casadi"
    assert res.status is so.Status.OPTIMAL, res.stats.extra.get("accuracy")
    # the nonlinear path ran: the second-order checks are reported, and hold
    assert res.residuals["belief_second_order"] <= res.tol
    assert res.residuals["follower_second_order"] <= res.tol
    for got, want in ((res.u_leader, ref.u_leader), (res.u_follower, ref.u_follower),
                      (res.x, ref.x)):
        assert rel_err(got, want) <= CASADI["vs_lq_rel"]
    assert res.leader_cost == pytest.approx(ref.leader_cost, rel=CASADI["vs_lq_rel"])
    assert res.follower_cost == pytest.approx(ref.follower_cost, rel=CASADI["vs_lq_rel"])


def perturbed_costs(game: NonlinearGame, res: so.Result, rng: np.random.Generator,
                    lo: np.ndarray, hi: np.ndarray, size: float) -> list[float]:
    """TRUE follower costs of feasible random perturbations of its response, rolled out."""
    costs = []
    for _ in range(20):
        d = rng.standard_normal(res.u_follower.shape)
        uF = np.clip(res.u_follower + size * d / np.max(np.abs(d)), lo, hi)
        x = game.rollout(res.x[0], res.u_leader, uF)
        costs.append(game.follower_cost(x, res.u_leader, uF))
    return costs


@pytest.mark.parametrize("truth,belief", [("A", "A"), ("A", "T")])
def test_unicycle_open_loop_with_binding_bounds(truth: str, belief: str) -> None:
    T = 10
    x0 = cu.random_x0(np.random.default_rng(3))
    free = so.solve(cu.game(truth, T), x0)
    assert free.status is so.Status.OPTIMAL, free.stats.extra.get("accuracy")
    # bounds at half of each player's free maximum: they bind
    lim_L = 0.5 * np.max(np.abs(free.u_leader), axis=0)
    lim_F = 0.5 * np.max(np.abs(free.u_follower), axis=0)
    game = cu.game(truth, T)
    game = game.with_leader(game.leader.with_constraints(u_lower=-lim_L, u_upper=lim_L))
    game = game.with_follower(game.follower.with_constraints(u_lower=-lim_F, u_upper=lim_F))
    model = game.follower.with_quadratic(cu.follower_cost(belief))
    res = so.solve(game, x0, belief=model)
    assert res.status is so.Status.OPTIMAL, res.stats.extra.get("accuracy")
    tol = NONLINEAR_OL["feasibility_abs"]
    assert np.all(np.abs(res.u_leader) <= lim_L + tol)
    assert np.all(np.abs(res.u_follower) <= lim_F + tol)
    assert np.any(np.isclose(np.abs(res.u_follower), lim_F, atol=tol))  # a bound binds
    np.testing.assert_allclose(game.rollout(x0, res.u_leader, res.u_follower), res.x,
                               rtol=0, atol=NONLINEAR_OL["rollout_abs"])
    base = game.follower_cost(res.x, res.u_leader, res.u_follower)
    assert base == pytest.approx(res.follower_cost, rel=1e-12)
    rng = np.random.default_rng(0)
    for size in (1e-2, 1e-3):
        worst = min(perturbed_costs(game, res, rng, -lim_F, lim_F, size))
        assert worst >= base - NONLINEAR_OL["perturbation_rel"] * max(1.0, abs(base))


def double_well(follower_cost: Any) -> NonlinearGame:
    """A scalar game whose leader pays for the follower's control (it wants u^F = 0)."""
    leader = so.PlayerModel(
        stage_cost=lambda x, uL, uF, t: x[0] ** 2 + uL[0] ** 2 + 10 * uF[0] ** 2,
        terminal_cost=lambda x: x[0] ** 2)
    follower = so.PlayerModel(stage_cost=follower_cost,
                              terminal_cost=lambda x: 0.1 * (x[0] - 1) ** 2)
    return NonlinearGame(lambda x, uL, uF, t: x + 0.1 * ca.sin(x) + uL + 0.1 * uF, 1, 1, 1,
                         leader, follower, 4)


def well_game() -> NonlinearGame:
    # (u^2 - 1)^2 is stationary at u = 0 with curvature -4 there, minimal near u = +-1
    return double_well(lambda x, uL, uF, t: (uF[0] ** 2 - 1) ** 2 + 0.1 * (x[0] - 1) ** 2)


def test_a_stationary_follower_response_that_is_a_maximum_is_not_ok() -> None:
    # from the zero start (an explicit guess: no fallback starts) the leader's NLP finds
    # the stationary point near u^F = 0 (it prefers it); without restarts the
    # second-order check rejects it
    game = well_game()
    # not convex in its own control: refused unless the user opts into local certificates
    with pytest.raises(so.GameError, match=r"follower\.stage_cost is not convex .* t=0"):
        so.solve(game, [0.5])
    with pytest.warns(so.InaccurateSolutionWarning, match="second_order"):
        res = so.solve(game, [0.5], second_order_restarts=0, initial_guess=np.zeros((4, 1)),
                       check_convexity=False)
    assert not res.status.ok
    assert np.all(np.isnan(res.u_leader)) and np.isnan(res.leader_cost)
    assert res.residuals["belief_second_order"] > NONLINEAR_OL["second_order_fails"]
    # the TRUE follower does not stay at the maximum: its re-solve leaves it along the
    # negative curvature and plays in a well (|u| near 1, curvature about 8 there)
    report = res.stats.extra["follower_response"]
    assert report["escapes"] >= 1
    assert np.min(np.abs(res.stats.extra["rejected"]["u_follower"])) >= 0.5
    assert report["follower_min_curvature"] > 0
    assert res.residuals["follower_second_order"] == 0.0


def test_a_restart_from_the_follower_s_local_minimum_finds_a_local_equilibrium() -> None:
    # from the zero start (as in the test above), the restart does it
    res = so.solve(well_game(), [0.5], initial_guess=np.zeros((4, 1)), check_convexity=False)
    assert res.status is so.Status.OPTIMAL, res.stats.extra.get("accuracy")
    assert res.follower_optimality == "local" and res.follower_unique is not True
    assert res.stats.extra["second_order_restarts"] >= 1
    # the follower now plays in a well (|u| near 1), where its curvature is about 8
    assert np.min(np.abs(res.u_follower)) >= 0.5
    assert res.stats.extra["follower_response"]["follower_min_curvature"] > 0
    assert res.residuals["belief_second_order"] == 0.0


def test_without_a_guess_the_start_is_the_follower_s_local_minimum() -> None:
    # the default start: the zero plan and the believed follower's response to it, which
    # leaves the maximum at u^F = 0 (follower_response's escapes): no restart is needed
    res = so.solve(well_game(), [0.5], check_convexity=False)
    assert res.status is so.Status.OPTIMAL, res.stats.extra.get("accuracy")
    assert res.follower_optimality == "local" and res.follower_unique is not True
    assert "second_order_restarts" not in res.stats.extra
    assert np.min(np.abs(res.u_follower)) >= 0.5
    assert res.residuals["belief_second_order"] == 0.0


def test_the_same_game_with_a_convex_follower_is_optimal() -> None:
    # the control case: a follower with positive curvature in its control
    game = double_well(lambda x, uL, uF, t: (uF[0] - 1) ** 2 + 0.1 * (x[0] - 1) ** 2)
    res = so.solve(game, [0.5])
    assert res.status is so.Status.OPTIMAL, res.stats.extra.get("accuracy")
    assert res.residuals["follower_second_order"] == 0.0
    assert res.stats.extra["follower_response"]["follower_min_curvature"] > 0


def assert_local_equilibrium(game: NonlinearGame, res: so.Result) -> None:
    """Graded optimal, the anticipated response a local minimum, and so the TRUE one: no
    random perturbation of the TRUE follower's controls, rolled out here, is cheaper."""
    assert res.status is so.Status.OPTIMAL, res.stats.extra.get("accuracy")
    assert res.residuals["belief_second_order"] <= res.tol
    assert res.residuals["follower_second_order"] <= res.tol
    base = game.follower_cost(res.x, res.u_leader, res.u_follower)
    free = np.full(res.u_follower.shape, np.inf)
    rng = np.random.default_rng(1)
    for size in (1e-2, 1e-3):
        worst = min(perturbed_costs(game, res, rng, -free, free, size))
        assert worst >= base - NONLINEAR_OL["perturbation_rel"] * max(1.0, abs(base))


def test_a_cold_unicycle_solve_starts_on_the_believed_response() -> None:
    # From zero plans with the follower's controls and multipliers at zero, IPOPT ended
    # this solve (study run 0, seed 0, T = 4, belief I) in Infeasible_Problem_Detected;
    # from the believed follower's response to the zero plan it is feasible from the start.
    x0 = cu.random_x0(np.random.default_rng([0, 0]))
    game = cu.game("A", 4)
    model = so.PlayerModel.from_quadratic(cu.follower_cost("I"), "follower")
    assert_local_equilibrium(game, so.solve(game, x0, belief=model))


def test_a_warm_started_unicycle_re_plan_that_fails_is_solved_cold() -> None:
    # The re-plan at t = 1 of the study's cell (run 0, seed 0, T = 10, truth I, tau = 1,
    # belief T): from the first plan's tail the leader's NLP converged to a plan whose
    # believed response is a saddle (belief_second_order 0.028, restarts returning to
    # it); the cold start finds a local equilibrium.
    x0 = cu.random_x0(np.random.default_rng([0, 0]))
    game = cu.game("I", 10)
    model = so.PlayerModel.from_quadratic(cu.follower_cost("T"), "follower")
    first = so.solve(game, x0, belief=model)
    assert first.status.ok
    rest = game.remaining(1)
    res = so.solve(rest, first.x[1], belief=model, warm_start=first.tail(1))
    assert_local_equilibrium(rest, res)
    if "warm_start_failed" in res.stats.extra:  # the fallback ran: it says why
        assert res.stats.extra["warm_start_failed"] in {s.value for s in so.Status
                                                        if not s.ok}


def test_the_second_order_check_s_remembered_spectrum_is_its_computed_one() -> None:
    # SecondOrder.spectrum answers a repeat of its last point from memory: at two responses
    # A, B asked A, A, B, A, the repeat is the first answer and the last (computed again
    # after B) is the same to the bit
    from stackopt.backends.casadi.kkt import CasadiKKTBackend

    game, backend = well_game(), CasadiKKTBackend()
    points = []
    for guess in (np.full((4, 1), 0.9), np.full((4, 1), -0.9)):  # the two wells
        prob, w, pval, mult, _, status = backend.response_solution(
            game, np.zeros((4, 1)), [0.5], check_convexity=False, initial_guess=guess)
        assert status.ok
        points.append(prob._curvature_args(w, pval, mult))
    check = prob.second_order
    assert check is not None
    a, b = points
    first = check.spectrum(*a)
    answers = [check.spectrum(*a), check.spectrum(*b), check.spectrum(*a)]
    assert all(x is y for x, y in zip(answers[0], first))  # remembered
    assert not np.array_equal(answers[1][0], first[0])  # another point, another spectrum
    assert answers[2][0] is not first[0]  # computed again
    assert all(np.array_equal(x, y) for x, y in zip(answers[2], first))
    assert first[0][0] > 0  # a well: a strict local minimum
