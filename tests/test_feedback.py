"""Feedback information on general games: the iterated-LQ backend on LQ data.

The closed-form FSE of the ``lq`` backend (lqcore's recursion) is the
independent reference: the iterated solver must reproduce it -- trajectory,
costs, gains and the policies at arbitrary points -- on random unstable games
and long horizons, with and without a belief different from the truth.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
import pytest
from strategies import random_game
from tolerances import ILQ

import stackopt as so
from stackopt.games.convex import ConvexGame
from stackopt.games.nonlinear import NonlinearGame
from stackopt.games.player import PlayerModel
from stackopt.lq import affine as lqaffine
from stackopt.lq import fse as lqfse
from stackopt.lq.fse import follower_feedback, fse
from stackopt.residuals import DEFAULT_TOL

pytestmark = pytest.mark.casadi


def rel(a: Any, b: Any) -> float:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return float(np.max(np.abs(a - b)) / max(float(np.max(np.abs(b))), 1e-300))


#: (seed, n, m_L, m_F, T, spectral radius): unstable games up to radius 3.5, long horizons.
CASES = [(0, 3, 2, 1, 30, 3.5), (1, 4, 1, 2, 60, 2.0), (2, 2, 1, 1, 100, 1.5),
         (3, 5, 2, 2, 40, 3.0), (4, 1, 1, 1, 80, 3.5), (5, 6, 2, 1, 25, 0.8)]


@pytest.mark.parametrize("case", CASES)
def test_affine_recursion_is_lqcore_fse_on_lq_data(case: tuple) -> None:
    game, belief, _ = random_game(*case)
    for b in (game.follower, belief):
        ref = fse(game, b)
        approx = lqfse.quadratic_lq_approximation(
            game.A, game.B_leader, game.B_follower,
            (game.leader.Q, game.leader.R, game.leader.Q_terminal), (b.Q, b.R, b.Q_terminal),
            game.horizon)
        sol = lqaffine.fse_affine(approx)
        assert rel(sol.K_leader, ref.K_leader) <= ILQ["affine_vs_lqcore_rel"]
        assert rel(sol.K_follower, ref.K_follower) <= ILQ["affine_vs_lqcore_rel"]
        # the costs are 1/2 z'Hz with H = 2 blkdiag(Q, R): the values are twice the paper's
        assert rel(sol.S_leader / 2, ref.V_leader) <= ILQ["affine_vs_lqcore_rel"]
        assert rel(sol.S_follower / 2, ref.V_follower) <= ILQ["affine_vs_lqcore_rel"]
        assert np.all(sol.k_leader == 0) and np.all(sol.D_state == 0)
        # with the leader's gains given, the same recursion is the follower's best response
        br = lqaffine.fse_affine(approx, K_leader=ref.K_leader)
        KF, _ = follower_feedback(game, ref.K_leader, b)
        assert rel(br.K_follower, KF) <= ILQ["affine_vs_lqcore_rel"]


@pytest.mark.parametrize("bad", ["indefinite", "semidefinite", "nan", "inf"])
def test_a_stage_hessian_that_is_not_positive_definite_is_refused(bad: str) -> None:
    """The recursion's stage Hessians must be positive definite (strict convexity)."""
    game, _, _ = random_game(0, 2, 1, 1, 5, 1.5)
    R = {"indefinite": -1.0, "semidefinite": 0.0, "nan": np.nan, "inf": np.inf}[bad]
    follower = (game.follower.Q, np.array([[R]]), game.follower.Q_terminal)
    approx = lqfse.quadratic_lq_approximation(
        game.A, game.B_leader, np.zeros_like(game.B_follower),  # M_t = R exactly
        (game.leader.Q, game.leader.R, game.leader.Q_terminal), follower, game.horizon)
    with pytest.raises(lqaffine.NotConvexError):
        lqaffine.fse_affine(approx)


def _as_games(game: so.LQGame) -> list[Any]:
    T = game.horizon
    conv = ConvexGame.from_lq(game)
    stacked = ConvexGame(np.stack([game.A] * T), np.stack([game.B_leader] * T),
                         np.stack([game.B_follower] * T), conv.leader, conv.follower, T)
    return [conv, stacked, NonlinearGame.from_lq(game)]


def _worst_gap(ref: so.Result, res: so.Result, rng: np.random.Generator) -> float:
    assert res.status is so.Status.OPTIMAL, res.stats.extra.get("accuracy")
    gaps = [rel(res.x, ref.x), rel(res.u_leader, ref.u_leader),
            rel(res.u_follower, ref.u_follower),
            abs(res.leader_cost - ref.leader_cost) / abs(ref.leader_cost),
            abs(res.follower_cost - ref.follower_cost) / abs(ref.follower_cost),
            rel(res.K_leader, ref.K_leader), rel(res.K_follower, ref.K_follower)]
    n, mL = ref.x.shape[1], ref.u_leader.shape[1]
    for t in range(ref.u_leader.shape[0]):
        x, u = 10 * rng.standard_normal(n), 10 * rng.standard_normal(mL)
        gaps.append(rel(res.leader_policy(t, x), ref.leader_policy(t, x)))
        gaps.append(rel(res.follower_policy(t, x, u), ref.follower_policy(t, x, u)))
    return max(gaps)


@pytest.mark.parametrize("case", CASES)
def test_iterated_lq_reproduces_the_closed_form_fse(case: tuple) -> None:
    """Trajectory, both costs, gains and the policies anywhere, with and without a belief."""
    game, belief, x0 = random_game(*case)
    rng = np.random.default_rng(case[0])
    worst = 0.0
    for b in (None, belief):
        ref = so.solve(game, x0, info="feedback", belief=b)
        model = None if b is None else PlayerModel.from_quadratic(b, "follower")
        for g in _as_games(game):
            res = so.solve(g, x0, info="feedback", belief=model)
            assert res.stats.backend == "ilq"
            worst = max(worst, _worst_gap(ref, res, rng))
        # an LQGame given to the ilq backend explicitly (a QuadraticCost belief)
        worst = max(worst, _worst_gap(ref, so.solve(game, x0, info="feedback", belief=b,
                                                    backend="ilq"), rng))
    print(f"largest relative disagreement with the closed-form FSE: {worst:.2e}")
    assert worst <= ILQ["vs_fse_rel"]


def test_policies_replay_the_play_and_are_the_paper_s_form_on_lq_games() -> None:
    game, belief, x0 = random_game(7, 3, 2, 1, 15, 1.3)
    res = so.solve(ConvexGame.from_lq(game), x0, info="feedback",
                   belief=PlayerModel.from_quadratic(belief, "follower"))
    A, BL = game.A, game.B_leader
    rng = np.random.default_rng(0)
    for t in range(game.horizon):
        assert rel(res.leader_policy(t, res.x[t]), res.u_leader[t]) <= ILQ["replay_rel"]
        assert rel(res.follower_policy(t, res.x[t], res.u_leader[t]),
                   res.u_follower[t]) <= ILQ["replay_rel"]
        x, u = rng.standard_normal(3), rng.standard_normal(2)
        assert res.K_leader is not None and res.K_follower is not None
        np.testing.assert_allclose(res.leader_policy(t, x), -res.K_leader[t] @ x,
                                   rtol=ILQ["vs_fse_rel"], atol=1e-12)
        np.testing.assert_allclose(res.follower_policy(t, x, u),
                                   -res.K_follower[t] @ (A @ x + BL @ u),
                                   rtol=ILQ["vs_fse_rel"], atol=1e-12)


def test_max_iter_is_a_user_limit_and_a_warm_start_is_already_converged() -> None:
    game, _, x0 = random_game(8, 3, 1, 1, 20, 1.2)
    conv = ConvexGame.from_lq(game)
    with pytest.warns(so.InaccurateSolutionWarning, match="user_limit"):
        stopped = so.solve(conv, x0, info="feedback", max_iter=0)
    assert stopped.status is so.Status.USER_LIMIT and np.all(np.isnan(stopped.x))
    cold = so.solve(conv, x0, info="feedback")
    warm = so.solve(conv, x0, info="feedback", warm_start=cold)
    assert cold.stats.iterations >= 1 and warm.stats.iterations == 0
    assert warm.status is so.Status.OPTIMAL and rel(warm.x, cold.x) <= ILQ["replay_rel"]


def test_feedback_simulations_of_convex_games_match_the_lq_game() -> None:
    """simulate / simulate_belief_update / simulate_periodic with a ConvexGame under FB."""
    game, belief, x0 = random_game(9, 3, 1, 1, 12, 1.2)
    conv = ConvexGame.from_lq(game)
    model = PlayerModel.from_quadratic(belief, "follower")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        pairs = [(so.simulate_belief_update(game, x0, "feedback", belief, None, 5),
                  so.simulate_belief_update(conv, x0, "feedback", model, None, 5)),
                 (so.simulate_periodic(game, x0, "feedback", 4, belief),
                  so.simulate_periodic(conv, x0, "feedback", 4, model)),
                 (so.simulate_periodic(game, x0, "feedback", 4, belief),
                  so.simulate_periodic(NonlinearGame.from_lq(game), x0, "feedback", 4, model))]
    for ref, res in pairs:
        assert res.status.ok
        assert rel(res.x, ref.x) <= ILQ["vs_fse_rel"]
        assert abs(res.leader_cost - ref.leader_cost) <= ILQ["vs_fse_rel"] * abs(ref.leader_cost)


def test_a_wrong_approximation_is_caught_by_the_closed_form_on_lq_games(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """ilq's own fixed-point check trusts its quadratization; ``leader_plan`` does not."""
    from stackopt.backends.ilq import derivatives as ilq

    game, belief, x0 = random_game(1, 3, 1, 1, 15, 1.5)
    good = so.solve(game, x0, info="feedback", backend="ilq")
    assert good.status is so.Status.OPTIMAL
    assert good.residuals["leader_plan"] <= DEFAULT_TOL
    right = ilq.Problem.approximate

    def doubled_leader_state_weight(self: Any, *args: Any, **kwargs: Any) -> Any:
        approx = right(self, *args, **kwargs)
        n = approx.A.shape[1]
        H = approx.leader.H.copy()
        H[:, :n, :n] *= 2.0
        leader = lqaffine.QuadraticModel(H, approx.leader.g, 2.0 * approx.leader.H_terminal,
                                         approx.leader.g_terminal)
        return lqaffine.LQApproximation(approx.A, approx.B_leader, approx.B_follower,
                                        approx.c, leader, approx.follower)

    monkeypatch.setattr(ilq.Problem, "approximate", doubled_leader_state_weight)
    ilq_backend = so.backends.get_backend("ilq")
    ilq_backend.clear_cache()
    with pytest.warns(so.InaccurateSolutionWarning, match="leader_plan"):
        bad = so.solve(game, x0, info="feedback", backend="ilq")
    assert bad.residuals["leader_fixed_point"] <= DEFAULT_TOL  # fooled
    assert bad.residuals["leader_plan"] > 1e-3
    assert not bad.status.ok
