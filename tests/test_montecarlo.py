"""The Sec. V study: periodic re-planning, StudyConfig, and the fast kernel vs the naive path."""

from __future__ import annotations

import json

import numpy as np
import pytest
from stackopt.problems import collision_avoidance as ca
from stackopt.problems import get
from tolerances import MONTECARLO

import stackopt as so
from stackopt import montecarlo as mc
from stackopt.estimation import MMAE
from stackopt.simulate import simulate_periodic

REL = MONTECARLO["fast_vs_naive"]
PROBLEM = ca.study_problem()


def rel_err(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b) / np.abs(b)))


@pytest.fixture(scope="module")
def game_x0() -> tuple:
    return ca.game(0.6, "A"), np.random.default_rng(5).uniform(-20, 20, 8)


# ---------------------------------------------------------------- simulate_periodic

@pytest.mark.parametrize("info", ["open_loop", "feedback"])
def test_tau_T_equals_solve(game_x0: tuple, info: str) -> None:
    game, x0 = game_x0
    belief = ca.follower_cost("T")
    res = simulate_periodic(game, x0, info, game.horizon, belief)
    ref = so.solve(game, x0, info=info, belief=belief)
    np.testing.assert_array_equal(res.x, ref.x)
    np.testing.assert_array_equal(res.u_leader, ref.u_leader)
    assert res.leader_cost == pytest.approx(ref.leader_cost, rel=1e-14)
    assert res.update_times.tolist() == [0]


def test_update_times_are_multiples_of_tau(game_x0: tuple) -> None:
    game, x0 = game_x0
    res = simulate_periodic(game, x0, "open_loop", 7, None)
    assert res.update_times.tolist() == [0, 7, 14]
    assert len(res.segments) == 3
    assert res.leader_cost == pytest.approx(float(np.sum(res.segment_costs)))


def test_fb_fixed_belief_does_not_depend_on_tau(game_x0: tuple) -> None:
    # NOTES.md: FB with a fixed belief is time-consistent, so re-solving changes nothing.
    game, x0 = game_x0
    belief = ca.follower_cost("I")
    runs = [simulate_periodic(game, x0, "feedback", tau, belief) for tau in (1, 2, 5, 20)]
    for res in runs[1:]:
        np.testing.assert_array_equal(res.x, runs[0].x)
        np.testing.assert_array_equal(res.u_leader, runs[0].u_leader)
        assert res.leader_cost == pytest.approx(runs[0].leader_cost, rel=1e-13)


def test_ol_replanning_changes_the_play(game_x0: tuple) -> None:
    # OL is not time-consistent: re-planning from x_1 under the truth differs from the
    # t = 0 plan (the follower's multiplier mu restarts at 0).
    game, x0 = game_x0
    every = simulate_periodic(game, x0, "open_loop", 1, None)
    never = simulate_periodic(game, x0, "open_loop", game.horizon, None)
    assert abs(every.leader_cost - never.leader_cost) > 1e-6 * never.leader_cost
    assert np.max(np.abs(every.u_leader - never.u_leader)) > 1e-6


def test_policies_and_errors(game_x0: tuple) -> None:
    game, x0 = game_x0
    models = ca.follower_models()
    ad = simulate_periodic(game, x0, "open_loop", 5, "adaptive", models=models)
    est = MMAE(models)
    same = simulate_periodic(game, x0, "open_loop", 5, est)
    assert ad.leader_cost == same.leader_cost
    assert ad.model_names == ("T", "I", "A")
    # tau = T: the estimator's t = 0 tie-break (first model, T) is used throughout
    fixed = simulate_periodic(game, x0, "open_loop", game.horizon, models["T"])
    once = simulate_periodic(game, x0, "open_loop", game.horizon, MMAE(models))
    assert once.leader_cost == fixed.leader_cost
    with pytest.raises(so.GameError, match="tau must be an integer in 1..20"):
        simulate_periodic(game, x0, "open_loop", 0, None)
    with pytest.raises(so.GameError, match="tau must be an integer in 1..20"):
        simulate_periodic(game, x0, "open_loop", 21, None)
    with pytest.raises(so.GameError, match="policy must be"):
        simulate_periodic(game, x0, "open_loop", 1, "sometimes")
    with pytest.raises(so.GameError, match="needs models"):
        simulate_periodic(game, x0, "open_loop", 1, "adaptive")
    with pytest.raises(so.GameError, match="info must be one of"):
        simulate_periodic(game, x0, "closed", 1, None)
    with pytest.raises(so.GameError, match="apply only to policy='adaptive'"):
        simulate_periodic(game, x0, "open_loop", 1, None, temperature=2.0)


# ---------------------------------------------------------------- StudyConfig

@pytest.mark.parametrize("kwargs, message", [
    ({"runs": 0}, "runs must be >= 1, got 0"),
    ({"runs": 2.5}, "runs must be an integer, got 2.5"),
    ({"seed": -1}, "seed must be >= 0, got -1"),
    ({"taus": (1, 25)}, "tau 25 is outside 1..20"),
    ({"taus": (0,)}, "tau 0 is outside 1..20"),
    ({"taus": ()}, "taus must hold at least one"),
    ({"taus": (2, 2)}, "taus must be distinct"),
    ({"horizon": 0}, "horizon must be >= 1, got 0"),
    ({"horizon": 10}, "tau 20 is outside 1..10"),
    ({"x0_bound": 0.0}, "x0_bound must be a finite number > 0"),
    ({"temperature": -1.0}, "temperature must be a finite number > 0"),
])
def test_config_validation(kwargs: dict, message: str) -> None:
    with pytest.raises(so.GameError) as err:
        mc.StudyConfig(**kwargs)
    assert message in str(err.value)
    assert "\n" not in str(err.value)


def test_config_dict_and_description() -> None:
    cfg = mc.StudyConfig(runs=7, seed=3, taus=[1, 4])  # type: ignore[arg-type]
    d = cfg.to_dict()
    assert json.loads(json.dumps(d)) == d
    assert mc.StudyConfig(**{**d, "taus": tuple(d["taus"])}) == cfg
    desc = mc.problem_description(cfg, PROBLEM)
    text = json.dumps(desc)
    assert json.loads(text)["study"] == d
    assert set(desc["followers"]) == {"T", "I", "A"}
    np.testing.assert_array_equal(desc["leader"]["Q"], ca.leader_cost().Q)
    assert desc["estimator"]["temperature"] == cfg.temperature


def test_sample_run_streams() -> None:
    cfg = mc.StudyConfig(seed=9)
    sigma, x0 = mc.sample_run(cfg, 4)
    rng = np.random.default_rng([9, 4])
    assert sigma == 1.0 - rng.random()
    np.testing.assert_array_equal(x0, rng.uniform(-20, 20, 8))
    draws = [mc.sample_run(cfg, r) for r in range(200)]
    assert all(0.0 < s <= 1.0 for s, _ in draws)
    assert all(np.max(np.abs(x)) <= 20.0 for _, x in draws)
    assert mc.sample_run(mc.StudyConfig(seed=10), 4)[0] != sigma


# ---------------------------------------------------------------- the kernel

@pytest.fixture(scope="module")
def short_pair() -> tuple:
    cfg = mc.StudyConfig(runs=6, seed=2, horizon=6, taus=(1, 2, 3, 6))
    runs = list(range(6))
    return cfg, mc.compute_chunk(cfg, runs, PROBLEM), mc.compute_chunk_naive(cfg, runs, PROBLEM)


def test_fast_equals_naive_default_config() -> None:
    # The second code path: simulate_periodic + stackopt.solve with the batch formula.
    cfg = mc.StudyConfig()
    fast = mc.compute_chunk(cfg, [0, 123], PROBLEM)
    naive = mc.compute_chunk_naive(cfg, [0, 123], PROBLEM)
    assert fast.leader_cost.shape == (2, 2, 5, 3, 4)
    np.testing.assert_array_equal(fast.sigma, naive.sigma)
    np.testing.assert_array_equal(fast.x0, naive.x0)
    assert rel_err(fast.leader_cost, naive.leader_cost) <= REL


def test_fast_equals_naive_short_horizon(short_pair: tuple) -> None:
    _, fast, naive = short_pair
    assert rel_err(fast.leader_cost, naive.leader_cost) <= REL


def test_bit_identical_across_chunkings(monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = mc.StudyConfig(runs=10)
    ten = mc.compute_chunk(cfg, range(10), PROBLEM).leader_cost
    pair = mc.compute_chunk(cfg, [3, 7], PROBLEM).leader_cost
    assert np.array_equal(pair, ten[[3, 7]])
    for r in range(10):
        assert np.array_equal(mc.compute_chunk(cfg, [r], PROBLEM).leader_cost[0], ten[r])
    monkeypatch.setattr(mc, "_BLOCK", 3)            # internal blocks split the chunk too
    assert np.array_equal(mc.compute_chunk(cfg, range(10), PROBLEM).leader_cost, ten)
    shuffled = [7, 2, 9, 0]
    assert np.array_equal(mc.compute_chunk(cfg, shuffled, PROBLEM).leader_cost, ten[shuffled])


def test_theory_checks_on_the_kernel() -> None:
    # Independent expectations: (1) OL with tau = T is the plain OLSE, which minimizes the
    # leader's cost against the TRUE follower, so the true belief is never beaten; (2) an
    # indifferent follower (I) ignores the leader, so the leader faces a plain LQ control
    # problem and the true belief is optimal under both infos and every tau; (3) FB fixed
    # beliefs are time-consistent: identical over tau.
    cfg = mc.StudyConfig(runs=40)
    cost = mc.compute_chunk(cfg, range(40), PROBLEM).leader_cost
    tol = 1 + MONTECARLO["theory_rel"]
    last = cfg.taus.index(cfg.horizon)
    for c in range(3):
        ol_T = cost[:, 0, last, c]
        assert np.all(ol_T[:, c] <= ol_T.min(axis=1) * tol)
    i = mc.TRUTHS.index("I")
    indiff = cost[:, :, :, i]
    assert np.all(indiff[..., i] <= indiff.min(axis=-1) * tol)
    fb = cost[:, 1, :, :, :3]
    assert np.all(fb == fb[:, :1])
    # (4) with tau = T the MMAE is consulted once, at t = 0, where the uniform prior ties
    # and the documented tie-break picks the first model, T: Ad equals the fixed T belief
    # (the adaptive branch of the kernel against its fixed branch).
    np.testing.assert_allclose(cost[:, :, last, :, 3], cost[:, :, last, :, 0], rtol=1e-12)


def test_naive_fb_fixed_is_tau_independent(short_pair: tuple) -> None:
    _, _, naive = short_pair
    fb = naive.leader_cost[:, 1, :, :, :3]
    np.testing.assert_allclose(fb, np.broadcast_to(fb[:, :1], fb.shape), rtol=1e-12)


def test_bad_runs() -> None:
    cfg = mc.StudyConfig(runs=3)
    with pytest.raises(so.GameError, match="run must be >= 0"):
        mc.compute_chunk(cfg, [-1], PROBLEM)
    with pytest.raises(so.GameError, match="at least one run"):
        mc.compute_chunk(cfg, [], PROBLEM)
    with pytest.raises(so.GameError, match=r"run 3 is outside 0..2"):
        mc.compute_chunk_naive(cfg, [0, 3], PROBLEM)


def test_problem_registered_for_the_study() -> None:
    assert get("collision_avoidance").extras["horizon"] == mc.StudyConfig().horizon


def test_study_problem_plays_the_registered_game() -> None:
    # The kernel's game (passed in) is the registered problem's, matrix for matrix.
    ref = get("collision_avoidance").game
    g = PROBLEM.game(0.5, "A", ref.horizon)
    for name in ("A", "B_leader", "B_follower"):
        np.testing.assert_array_equal(getattr(g, name), getattr(ref, name))
    np.testing.assert_array_equal(g.leader.Q, ref.leader.Q)
    np.testing.assert_array_equal(g.follower.Q, ref.follower.Q)
    assert tuple(PROBLEM.models) == mc.TRUTHS


def test_study_problem_needs_the_truths_in_order() -> None:
    import dataclasses

    swapped = {k: PROBLEM.models[k] for k in ("I", "T", "A")}
    with pytest.raises(so.GameError, match="models must be keyed by T, I, A in that order"):
        dataclasses.replace(PROBLEM, models=swapped)


def test_the_kernel_module_imports_no_problem_definition() -> None:
    # STYLE's one-way data flow: problems -> library, never the reverse.
    import inspect

    source = inspect.getsource(mc)
    assert "import collision_avoidance" not in source and "from .problems" not in source


def test_sharp_estimator_underflow_is_harmless() -> None:
    # A tiny temperature drives the wrong models' probabilities below the smallest
    # double: the log-space update keeps ranking them, and the two paths still agree.
    cfg = mc.StudyConfig(runs=3, horizon=6, taus=(1, 3, 6), temperature=1e-3)
    fast = mc.compute_chunk(cfg, range(3), PROBLEM)
    naive = mc.compute_chunk_naive(cfg, range(3), PROBLEM)
    assert rel_err(fast.leader_cost, naive.leader_cost) <= REL
