"""RecedingHorizon: a window of the game re-planned at every step, warm.

Independent paths: the LQ closed loop is rebuilt from the independent
references (the leader's OLSE as a sparse KKT solve, tests/reference.py; the
FSE and the follower's feedback response by backward induction on rollout
values, stackopt.lq.reference), the follower's true response to the
committed plan included; the estimator's probabilities are recomputed with
the textbook Bayes update on predictions of those references.  Warm
re-plans are compared with cold ones (the same play, fewer iterations).
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
import pytest
import reference as ref
from strategies import random_followers_game, random_game
from tolerances import RECEDING

import stackopt as so
from stackopt import ConvexGame, RecedingHorizon, ReplanFailed, StackoptWarning
from stackopt.backends.lq import LQBackend
from stackopt.lq.reference import (
    follower_feedback_reference,
    followers_fse_reference,
    fse_reference,
)
from stackopt.receding import shifted


def rel(a: Any, b: Any) -> float:
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b)))
                 / max(1.0, float(np.max(np.abs(b)))))


def reference_step(window: so.LQGame, info: str, belief: so.QuadraticCost,
                   x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(u^L_t, the TRUE follower's u^F_t, x_{t+1}) of one re-plan, by the references."""
    truth = window.follower
    if info == "open_loop":
        plan = ref.olse(window, belief, x)
        xs, u_f = ref.follower_response(window, truth, plan, x)
        return plan[0], u_f[0], xs[1]
    K_leader, _ = fse_reference(window, belief)
    K_follower, _ = follower_feedback_reference(window, K_leader, truth)
    u_l = -K_leader[0] @ x
    u_f = -K_follower[0] @ (window.A @ x + window.B_leader @ u_l)
    return u_l, u_f, window.step(x, u_l, u_f)


@pytest.mark.parametrize("info", ["open_loop", "feedback"])
@pytest.mark.parametrize("seed, radius, T", [(0, 0.9, 6), (1, 2.0, 12), (2, 3.5, 25)])
def test_one_step_with_the_full_horizon_is_the_closed_form_first_control(
        info: str, seed: int, radius: float, T: int) -> None:
    game, belief, x0 = random_game(seed, 3, 2, 1, T, radius)
    leader = RecedingHorizon(game, info, T, belief=belief)
    u = leader.step(x0)
    u_ref, _, _ = reference_step(game, info, belief, x0)
    assert leader.statuses == [so.Status.OPTIMAL]
    assert rel(u, u_ref) <= RECEDING["vs_reference_rel"]


@pytest.mark.parametrize("info", ["open_loop", "feedback"])
@pytest.mark.parametrize("seed, radius, H, steps", [
    (3, 0.8, 5, 12), (4, 1.8, 8, 10), (5, 3.5, 15, 8),   # unstable, a long window
])
def test_the_lq_closed_loop_is_the_references_one(info: str, seed: int, radius: float, H: int,
                                                  steps: int) -> None:
    """Each step: the window from x_t, the first control, the TRUE follower's response."""
    game, belief, x0 = random_game(seed, 3, 1, 2, 30, radius)
    leader = RecedingHorizon(game, info, H, belief=belief)
    window = game.with_horizon(H)
    x, x_ref = x0, x0
    for _ in range(steps):
        u = leader.step(x)
        assert leader.last is not None
        u_ref, uf_ref, x_next_ref = reference_step(window, info, belief, x_ref)
        assert rel(u, u_ref) <= RECEDING["vs_reference_rel"]
        assert rel(leader.last.u_follower[0], uf_ref) <= RECEDING["vs_reference_rel"]
        x, x_ref = leader.last.x[1], x_next_ref
        assert rel(x, x_ref) <= RECEDING["vs_reference_rel"]
    assert len(leader.timings) == steps and all(t > 0 for t in leader.timings)
    assert leader.statuses == [so.Status.OPTIMAL] * steps and not any(leader.fallbacks)


@pytest.mark.parametrize("radius", [0.9, 2.5])
def test_two_followers_feedback_closed_loop_is_the_references_one(radius: float) -> None:
    """The leader's FSE gains against the beliefs, the TRUE followers' Nash gains to them."""
    game, beliefs, x0 = random_followers_game(16, 3, 2, 30, radius)
    leader = RecedingHorizon(game, "feedback", 6, belief=beliefs)
    window = game.with_horizon(6)
    K_leader, _ = followers_fse_reference(window, tuple(beliefs))
    _, K_true = followers_fse_reference(window, None, K_leader)
    B = np.hstack(window.B_followers)
    x, x_ref = x0, x0
    for _ in range(6):
        u = leader.step(x)
        u_ref = -K_leader[0] @ x_ref
        pre = window.A @ x_ref + window.B_leader @ u_ref
        x_ref = pre - B @ (K_true[0] @ pre)
        assert leader.last is not None
        x = leader.last.x[1]
        assert rel(u, u_ref) <= RECEDING["vs_reference_rel"]
        assert rel(x, x_ref) <= RECEDING["vs_reference_rel"]
    moved = shifted(leader.last, window)
    assert [u.shape for u in moved.u_follower] == [u.shape for u in leader.last.u_follower]


@pytest.mark.parametrize("info", ["open_loop", "feedback"])
def test_the_estimator_observes_each_state_against_the_references_predictions(
        info: str) -> None:
    """The MMAE's probabilities: textbook Bayes on one-step predictions of the references."""
    game, other, x0 = random_game(6, 3, 1, 1, 30, 1.5)
    models = {"other": other, "truth": game.follower}
    theta = 0.05
    estimator = so.MMAE(models, theta)
    H, steps = 6, 6
    leader = RecedingHorizon(game, info, H, belief=estimator)
    window = game.with_horizon(H)
    log_p = np.log(np.full(2, 0.5))
    x, previous = x0, None
    for _ in range(steps):
        if previous is not None:  # the state reached against each model's prediction
            norms = np.array([np.linalg.norm(x - p) for p in previous])
            log_p = log_p - norms / theta
            log_p -= np.log(np.exp(log_p).sum())
        believed = models[list(models)[int(np.argmax(log_p))]]
        u = leader.step(x)
        assert np.allclose(estimator.probabilities, np.exp(log_p),
                           atol=RECEDING["probability_abs"])
        u_ref, _, _ = reference_step(window, info, believed, x)
        assert rel(u, u_ref) <= RECEDING["vs_reference_rel"]
        previous = [reference_step(window.with_follower(m), info, believed, x)[2]
                    for m in models.values()]
        assert leader.last is not None
        x = leader.last.x[1]
    assert estimator.belief == "truth"


class LastWins:
    """An estimator by protocol only: the model named by the last state's sign."""

    def __init__(self, models: dict[str, so.QuadraticCost]) -> None:
        self.models, self.seen = models, []
        self.belief_model = models["a"]

    def update(self, x: np.ndarray, predictions: np.ndarray) -> None:
        self.seen.append((x.copy(), np.asarray(predictions).shape))
        self.belief_model = self.models["a" if x[0] >= 0 else "b"]

    def reset(self) -> None:
        self.seen = []


def test_any_object_with_the_estimator_protocol_drives_the_belief() -> None:
    game, other, x0 = random_game(15, 2, 1, 1, 10, 1.2)
    estimator = LastWins({"a": game.follower, "b": other})
    leader = RecedingHorizon(game, "open_loop", 4, belief=estimator)
    x = np.abs(x0)
    leader.step(x)
    assert estimator.seen == []               # nothing observed before the first plan
    leader.step(-x)                          # the belief becomes "b"
    assert len(estimator.seen) == 1 and estimator.seen[0][1] == (2, 2)
    u_ref, _, _ = reference_step(game.with_horizon(4), "open_loop", other, -x)
    assert leader.last is not None and rel(leader.last.u_leader[0], u_ref) \
        <= RECEDING["vs_reference_rel"]


@pytest.mark.parametrize("info", ["open_loop", "feedback"])
def test_the_shifted_plan_is_the_previous_plan_one_stage_on(info: str) -> None:
    game, _, x0 = random_game(8, 3, 1, 1, 7, 1.5)
    result = so.solve(game, x0, info=info)
    moved = shifted(result, game)
    assert np.array_equal(moved.u_leader[:-1], result.u_leader[1:])
    assert np.array_equal(moved.x[:-1], result.x[1:])
    assert np.array_equal(moved.u_leader[-1:], result.u_leader[-1:]) if info == "open_loop" \
        else np.allclose(moved.u_leader[-1], -result.K_leader[-1] @ result.x[-1])
    u_follower = moved.u_follower[-1]
    assert np.allclose(moved.x[-1], game.A @ result.x[-1] + game.B_leader @ moved.u_leader[-1]
                       + game.B_follower @ u_follower)
    if info == "feedback":
        assert np.array_equal(moved.K_leader[:-1], result.K_leader[1:])
        assert np.array_equal(moved.K_leader[-1], result.K_leader[-1])


class FailingLQ(LQBackend):
    """The closed form, failing on the re-plans numbered in ``fail`` (0 is the first)."""

    def __init__(self, fail: set[int]) -> None:
        super().__init__()
        self.fail, self.calls = fail, 0

    def plan(self, game: Any, x0: Any, **options: Any) -> Any:
        strategy = super().plan(game, x0, **options)
        self.calls += 1
        return strategy.failed_on(game, "made to fail") if self.calls - 1 in self.fail \
            else strategy


@pytest.mark.filterwarnings("ignore::stackopt.InaccurateSolutionWarning")
@pytest.mark.parametrize("info", ["open_loop", "feedback"])
def test_a_failed_replan_falls_back_on_the_plan_in_force(info: str) -> None:
    game, _, x0 = random_game(9, 3, 1, 1, 30, 1.2)
    leader = RecedingHorizon(game, info, 6, backend=FailingLQ({1, 2}))
    u0 = leader.step(x0)
    plan = leader.plan
    assert plan is not None and leader.last is plan
    x = plan.x[1]
    with pytest.warns(StackoptWarning, match="re-plan failed"):
        u1 = leader.step(x)
    # the previous plan one stage on: its control (OL), its policy at the state (FB)
    expected = plan.u_leader[1] if info == "open_loop" else -plan.K_leader[1] @ x
    assert np.allclose(u1, expected, rtol=1e-12, atol=1e-12)
    with pytest.warns(StackoptWarning, match="moved on by 2"):
        leader.step(x)
    leader.step(x)
    assert [s.ok for s in leader.statuses] == [True, False, False, True]
    assert leader.fallbacks == [False, True, True, False]
    assert leader.plan is leader.last and not np.allclose(u0, 0)


def test_no_plan_to_fall_back_on_raises() -> None:
    game, _, x0 = random_game(10, 2, 1, 1, 5, 1.2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(ReplanFailed, match="no plan is in force"):
            RecedingHorizon(game, "feedback", 3, backend=FailingLQ({0})).step(x0)
        leader = RecedingHorizon(game, "open_loop", 2, backend=FailingLQ({1, 2}))
        leader.step(x0)
        leader.step(x0)        # falls back on the first plan's stage 1
        with pytest.raises(ReplanFailed, match="ran out after 2 stages"):
            leader.step(x0)
    assert [s.ok for s in leader.statuses] == [True, False, False]


@pytest.mark.casadi
def test_warm_shifted_replans_agree_with_cold_ones_in_fewer_iterations() -> None:
    from stackopt.problems import collision_unicycle as cu

    game = cu.game("A", 20)
    x0 = cu.random_x0(np.random.default_rng(0))
    runs = {}
    for shift in (True, False):
        leader = RecedingHorizon(game, "feedback", 20, shift=shift, backend="ilq")
        x, play = x0, []
        for _ in range(6):
            play.append(leader.step(x))
            assert leader.last is not None
            x = leader.last.x[1]
        runs[shift] = (np.array(play), x, leader.iterations, leader.statuses)
    (warm, x_warm, it_warm, st_warm), (cold, x_cold, it_cold, st_cold) = runs[True], runs[False]
    assert st_warm == st_cold == [so.Status.OPTIMAL] * 6
    assert rel(warm, cold) <= RECEDING["warm_vs_cold_rel"]
    assert rel(x_warm, x_cold) <= RECEDING["warm_vs_cold_rel"]
    assert it_warm[0] == it_cold[0]          # the first re-plan is cold in both
    assert sum(it_warm[1:]) < sum(it_cold[1:])


@pytest.mark.casadi
def test_a_convex_game_open_loop_is_the_lq_references_closed_loop() -> None:
    lq, belief, x0 = random_game(11, 3, 1, 1, 30, 1.6)
    convex = ConvexGame.from_lq(lq)
    runs = {}
    for shift in (True, False):
        leader = RecedingHorizon(convex, "open_loop", 5, belief=so.PlayerModel.from_quadratic(
            belief, "follower"), shift=shift, backend="casadi")
        window = lq.with_horizon(5)
        x = x0
        for _ in range(4):
            u = leader.step(x)
            u_ref, _, x_ref = reference_step(window, "open_loop", belief, x)
            assert rel(u, u_ref) <= RECEDING["casadi_vs_reference_rel"]
            assert leader.last is not None
            x = leader.last.x[1]
            assert rel(x, x_ref) <= RECEDING["casadi_vs_reference_rel"]
        runs[shift] = leader.iterations
    assert sum(runs[True][1:]) <= sum(runs[False][1:])


def test_with_horizon_keeps_the_game() -> None:
    lq, _, _ = random_game(12, 2, 1, 1, 5, 1.0)
    convex = ConvexGame.from_lq(lq)
    longer = convex.with_horizon(9)
    assert longer.horizon == 9 and longer.leader is convex.leader \
        and np.array_equal(longer.A, convex.A)
    with pytest.raises(so.GameError, match="horizon"):
        convex.with_horizon(0)
    varying = ConvexGame(np.stack([lq.A] * 5), lq.B_leader, lq.B_follower, convex.leader,
                         convex.follower, 5)
    with pytest.raises(so.GameError, match="time-invariant"):
        varying.with_horizon(3)
    with pytest.raises(so.GameError, match="time-invariant"):
        RecedingHorizon(varying, "open_loop", 3)


@pytest.mark.parametrize("kwargs, match", [
    ({"horizon": 0}, "horizon"), ({"horizon": 2.5}, "horizon"), ({"horizon": True}, "horizon"),
    ({"horizon": 3, "info": "closed"}, "info"),
    ({"horizon": 3, "shift": "yes"}, "shift"),
    ({"horizon": 3, "warm_start": None}, "warm_start"),
])
def test_bad_arguments_are_named(kwargs: dict[str, Any], match: str) -> None:
    game, _, _ = random_game(13, 2, 1, 1, 5, 1.0)
    kwargs = {"info": "feedback", **kwargs}
    with pytest.raises(so.GameError, match=match):
        RecedingHorizon(game, **kwargs)


def test_a_state_of_the_wrong_shape_is_named() -> None:
    game, _, _ = random_game(14, 2, 1, 1, 5, 1.0)
    leader = RecedingHorizon(game, "feedback", 3)
    with pytest.raises(so.GameError, match=r"x \(the current state\)"):
        leader.step(np.zeros(3))
    with pytest.raises(so.GameError, match=r"x \(the current state\)"):
        leader.step([np.nan, 0.0])
    with pytest.raises(so.GameError, match="game must be"):
        RecedingHorizon(object(), "open_loop", 3)
