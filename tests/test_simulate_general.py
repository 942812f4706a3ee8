"""simulate / simulate_belief_update / simulate_periodic on ConvexGame and NonlinearGame.

Independent checks: a belief update equals the concatenation of two solves done
by hand; a ConvexGame or NonlinearGame converted from an LQGame gives the
LQGame's play (the closed form, another code path); an information structure
no installed backend solves is a clear GameError, not a wrong number.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from general_games import by_hand, pendulum_game
from strategies import random_game
from tolerances import CASADI, ILQ

import stackopt as so
from stackopt import ConvexGame, PlayerModel
from stackopt.backends import available_backends, get_backend
from stackopt.estimation import MMAE

pytestmark = pytest.mark.casadi


def rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b)))
                 / max(1.0, float(np.max(np.abs(b)))))


@pytest.mark.parametrize("kind, info, radius, T", [
    ("convex", "open_loop", 2.5, 8), ("convex", "feedback", 2.5, 8),
    ("convex", "feedback", 3.5, 20),  # strongly unstable, the paper's horizon
    ("nonlinear", "feedback", 0.0, 8)])
def test_a_belief_update_is_two_solves_concatenated(kind: str, info: str, radius: float,
                                                    T: int) -> None:
    lq, belief, x0 = random_game(3, 3, 1, 1, T, radius)
    if kind == "convex":
        game: object = ConvexGame.from_lq(lq)
        tol = CASADI["vs_lq_rel"] if info == "open_loop" else ILQ["belief_copy_rel"]
    else:
        game, x0 = pendulum_game(8), np.array([0.8, -0.3])
        belief = so.QuadraticCost(np.diag([0.2, 1.0]), 0.5)
        tol = ILQ["belief_copy_rel"]
    b1 = PlayerModel.from_quadratic(belief, "follower")
    with warnings.catch_warnings():
        warnings.simplefilter("error", so.InaccurateSolutionWarning)
        sim = so.simulate_belief_update(game, x0, info, b1, None, 3)
        x, uL, uF = by_hand(game, x0, info, b1, None, 3)
    assert sim.status.ok
    assert rel(sim.x, x) <= tol and rel(sim.u_leader, uL) <= tol
    # the segment costs are the leader's cost of the concatenated play, split at tau
    J = game.leader_cost(x, uL, uF)  # type: ignore[attr-defined]
    assert sim.leader_cost == pytest.approx(J, rel=tol)
    assert sim.segment_costs.sum() == pytest.approx(sim.leader_cost, rel=1e-12)
    # b1 == b2 == truth and tau = T: one solve
    once = so.solve(game, x0, info=info)
    whole = so.simulate_belief_update(game, x0, info, None, None, T)
    assert rel(whole.x, once.x) <= 1e-12
    assert whole.leader_cost == pytest.approx(once.leader_cost, rel=1e-12)


def test_open_loop_mmae_on_a_convex_game_is_the_lq_games() -> None:
    """The estimator's OL predictions on a ConvexGame (each model's casadi best response)
    against the LQGame's (lqcore's closed-form responses)."""
    lq, belief, x0 = random_game(11, 3, 1, 1, 6, 1.3)
    models = {"truth": lq.follower, "other": belief}
    conv = ConvexGame.from_lq(lq)
    with warnings.catch_warnings():
        warnings.simplefilter("error", so.InaccurateSolutionWarning)
        ref = so.simulate_periodic(lq, x0, "open_loop", 2, MMAE(models, 0.5))
        res = so.simulate_periodic(conv, x0, "open_loop", 2, MMAE(models, 0.5))
        fixed = [so.simulate_periodic(g, x0, "open_loop", 2, belief) for g in (lq, conv)]
    assert fixed[1].status.ok and rel(fixed[1].x, fixed[0].x) <= CASADI["vs_lq_rel"]
    assert res.status.ok and res.belief_names == ref.belief_names
    assert rel(res.x, ref.x) <= CASADI["vs_lq_rel"]
    assert res.probabilities is not None and ref.probabilities is not None
    assert rel(res.residuals, ref.residuals) <= CASADI["vs_lq_rel"]  # type: ignore[arg-type]
    assert res.leader_cost == pytest.approx(ref.leader_cost, rel=CASADI["vs_lq_rel"])


def test_open_loop_on_a_nonlinear_game_is_solved_or_clearly_refused() -> None:
    game = pendulum_game(5)
    x0 = np.array([0.5, 0.0])
    able = [b for b in available_backends() if get_backend(b).accepts(game, "open_loop")]
    calls = [lambda: so.simulate(game, x0, "open_loop", [None], [0]),
             lambda: so.simulate_belief_update(game, x0, "open_loop", None, None, 2),
             lambda: so.simulate_periodic(game, x0, "open_loop", 2)]
    for call in calls:
        if able:  # a backend solves it: re-planning with the truth is a play of the game
            sim = call()
            assert sim.status.ok
            assert rel(sim.x[1:], np.array([game.step(sim.x[t], sim.u_leader[t],
                                                      sim.u_follower[t], t)
                                            for t in range(5)])) <= 1e-9
        else:
            with pytest.raises(so.GameError,
                               match="no installed backend can solve this NonlinearGame with "
                                     "info='open_loop'"):
                call()


def test_feedback_estimator_predicts_with_the_segment_options(monkeypatch: pytest.MonkeyPatch
                                                              ) -> None:
    """The MMAE's model responses on a general feedback game use the segment's ilq tol,
    max_iter and penalty (the leader's plan was made with them), not the defaults."""
    lq, belief, x0 = random_game(5, 3, 1, 1, 6, 1.3)
    game = ConvexGame.from_lq(lq)
    ilq = get_backend("ilq")
    seen: list[dict[str, object]] = []
    respond = type(ilq).response

    def spy(self: object, *args: object, **kwargs: object) -> object:
        seen.append(kwargs)
        return respond(self, *args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(type(ilq), "response", spy)
    options = {"tol": 1e-8, "max_iter": 60, "penalty": (100.0, 10.0, 1e9)}
    models = {"truth": lq.follower, "other": belief}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = so.simulate_periodic(game, x0, "feedback", 2, MMAE(models, 0.5), **options)
    assert res.status.ok and seen
    assert all(kw == options for kw in seen)
