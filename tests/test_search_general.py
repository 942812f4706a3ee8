"""The belief search on general games: feedback, NonlinearGame, and what stays LQ-only."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from general_games import by_hand, pendulum_game
from stackopt.problems import get
from tolerances import ILQ

import stackopt as so
from stackopt import ConvexGame, PlayerModel
from stackopt.backends import available_backends, get_backend
from stackopt.search import search, search_convex

pytestmark = pytest.mark.casadi


def test_feedback_search_of_a_converted_lq_game_is_the_lq_search() -> None:
    """App. C as a ConvexGame searched through ilq, against the closed-form FB search."""
    prob = get("appendix_c")
    models = {"truth": prob.game.follower, "alternative": prob.alternative}
    ref = search(prob.game, prob.x0, "feedback", prob.tau, "finite", models=models,
                 bounds=False)
    with warnings.catch_warnings():
        warnings.simplefilter("error", so.InaccurateSolutionWarning)
        res = search_convex(ConvexGame.from_lq(prob.game), prob.x0, prob.tau, "finite",
                            info="feedback", models=models)
    assert res.info == "feedback" and res.status is so.Status.OPTIMAL
    # certified by the closed form of the equivalent LQ game, no iteration in it
    assert res.certificate.passed and "LQGame" in res.certificate.second_path
    assert (res.theta1, res.theta2) == (ref.theta1, ref.theta2)
    assert res.best_cost == pytest.approx(ref.best_cost, rel=ILQ["vs_fse_rel"])
    assert res.true_cost == pytest.approx(ref.true_cost, rel=ILQ["vs_fse_rel"])
    assert res.lower_bound is None and res.markov is None  # LQ-only results


def test_feedback_search_of_a_nonlinear_game_picks_the_cheapest_pair() -> None:
    """Every pair's cost against two solves concatenated by hand (a second route)."""
    game = pendulum_game(6)
    x0 = np.array([0.8, -0.3])
    models = {"truth": game.follower.quadratic,
              "other": so.QuadraticCost(np.diag([0.2, 1.0]), 0.5)}
    res = search_convex(game, x0, 2, "finite", info="feedback", models=models)
    assert res.status is so.Status.OPTIMAL and res.certificate.passed
    assert "replay" in res.certificate.second_path  # no second feedback solver here
    costs = {}
    for i, b1 in enumerate(models.values()):
        for j, b2 in enumerate(models.values()):
            beliefs = [PlayerModel.from_quadratic(b, "follower") for b in (b1, b2)]
            x, uL, uF = by_hand(game, x0, "feedback", *beliefs, 2)
            costs[i, j] = game.leader_cost(x, uL, uF)
    best = min(costs, key=costs.__getitem__)
    assert (res.theta1, res.theta2) == best
    assert res.best_cost == pytest.approx(costs[best], rel=ILQ["belief_copy_rel"])


def test_continuous_feedback_search_of_a_nonlinear_game_never_loses_to_the_truth() -> None:
    game = pendulum_game(5)
    x0 = np.array([0.6, 0.2])
    res = search_convex(game, x0, 2, "diagonal", info="feedback", n_starts=1, maxiter=3)
    assert res.gradient == "fd" and res.certificate.passed
    assert res.improvement >= 0.0 and res.best_cost <= res.true_cost


def test_what_a_general_search_cannot_do_is_refused() -> None:
    game = pendulum_game(4)
    x0 = np.array([0.5, 0.0])
    with pytest.raises(so.GameError, match="gradient='exact' differentiates"):
        search_convex(game, x0, 2, "diagonal", info="feedback", gradient="exact")
    with pytest.raises(so.GameError, match="info must be one of"):
        search_convex(game, x0, 2, "finite", info="closed_loop", models=[game.follower])
    if not any(get_backend(b).accepts(game, "open_loop") for b in available_backends()):
        with pytest.raises(so.GameError, match="cannot solve this NonlinearGame with "
                                               "info='open_loop'.*no installed backend"):
            search_convex(game, x0, 2, "finite", models=[game.follower])
