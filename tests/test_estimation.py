"""The MMAE intention estimator: Bayes update, tie-break, history, both infos, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from stackopt.problems import collision_avoidance as ca
from tolerances import MONTECARLO

import stackopt as so
from stackopt.estimation import MMAE, bayes_update
from stackopt.simulate import simulate_periodic

TWO = {"a": so.QuadraticCost(1, 1), "b": so.QuadraticCost(2, 1)}


def test_bayes_update_by_hand() -> None:
    # Softmin likelihood exp(-||e||/theta): norms (0, theta ln 2) give odds 2 : 1, and a
    # prior of (1/4, 3/4) turns that into (2/4, 3/4) / (5/4) = (0.4, 0.6).
    theta = 0.7
    est = MMAE(TWO, temperature=theta, prior=[0.25, 0.75])
    p = est.update(np.array([0.0]), np.array([[0.0], [theta * math.log(2.0)]]))
    np.testing.assert_allclose(p, [0.4, 0.6], rtol=1e-14)
    assert est.belief == "b"
    np.testing.assert_allclose(est.residual_history, [[0.0, theta * math.log(2.0)]], rtol=1e-14)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(0.01, 1.0), min_size=2, max_size=5),
       st.lists(st.floats(0.0, 5.0), min_size=5, max_size=5), st.floats(0.1, 10.0))
def test_bayes_update_matches_the_textbook_formula(prior: list, norms: list,
                                                   theta: float) -> None:
    # P(b | x) = softmin(||e||)_b P(b) / sum_beta softmin(||e||)_beta P(beta), directly.
    p = np.array(prior) / np.sum(prior)
    e = np.array(norms[:p.size])
    softmin = np.exp(-e / theta) / np.sum(np.exp(-e / theta))
    expected = softmin * p / np.sum(softmin * p)
    got = np.exp(bayes_update(np.log(p), e, theta))
    np.testing.assert_allclose(got, expected, rtol=1e-12)


def test_bayes_update_is_log_space_and_stable() -> None:
    # A model 1e4 residual units behind still keeps its (finite) rank.
    log_p = bayes_update(np.log([0.5, 0.5]), np.array([0.0, 1e4]), 1.0)
    assert np.all(np.isfinite(log_p))
    assert log_p[1] == pytest.approx(-1e4, rel=1e-12)
    assert np.exp(log_p).sum() == pytest.approx(1.0)


def test_uniform_prior_tie_break_is_first_model() -> None:
    est = MMAE(TWO)
    assert est.belief == "a"
    np.testing.assert_array_equal(est.probabilities, [0.5, 0.5])
    rev = MMAE({"b": TWO["b"], "a": TWO["a"]})
    assert rev.belief == "b"
    # an exact tie after an update (equal residuals) also goes to the first model
    three = MMAE({"x": TWO["a"], "y": TWO["b"], "z": TWO["a"]})
    three.update(np.array([0.0]), np.array([[1.0], [0.5], [0.5]]))
    assert three.belief == "y"


def test_prior_and_history() -> None:
    est = MMAE(TWO, prior={"a": 1.0, "b": 3.0})
    np.testing.assert_allclose(est.probabilities, [0.25, 0.75])
    for k in range(4):
        est.update(np.array([float(k)]), np.array([[0.0], [1.0]]))
    assert est.history.shape == (5, 2)
    np.testing.assert_allclose(est.history[0], [0.25, 0.75])
    np.testing.assert_allclose(est.history.sum(axis=1), 1.0)
    assert est.residual_history.shape == (4, 2)
    est.reset()
    assert est.history.shape == (1, 2)


@pytest.mark.parametrize("temperature", [0, -1.0, float("nan"), float("inf"), "hot", None])
def test_bad_temperature(temperature: object) -> None:
    with pytest.raises(so.GameError, match="temperature"):
        MMAE(TWO, temperature=temperature)  # type: ignore[arg-type]


@pytest.mark.parametrize("kwargs, match", [
    ({"models": {}}, "non-empty"),
    ({"models": {"a": 1.0}}, r"models\['a'\] must be a QuadraticCost"),
    ({"models": TWO, "prior": [1.0]}, "prior has 1 entries"),
    ({"models": TWO, "prior": [1.0, 0.0]}, "prior must be finite and > 0"),
    ({"models": TWO, "prior": {"a": 1.0}}, "prior must give a probability"),
])
def test_bad_construction(kwargs: dict, match: str) -> None:
    with pytest.raises(so.GameError, match=match):
        MMAE(**kwargs)


def test_bad_predictions() -> None:
    est = MMAE(TWO)
    with pytest.raises(so.GameError, match="predictions have shape"):
        est.update(np.array([0.0]), np.array([[0.0]]))
    with pytest.raises(so.GameError, match="lack the models"):
        est.update(np.array([0.0]), {"a": [0.0]})


@pytest.mark.parametrize("info", ["open_loop", "feedback"])
@pytest.mark.parametrize("truth", ["T", "I", "A"])
def test_estimator_finds_the_truth(info: str, truth: str) -> None:
    # Noise-free dynamics: the true model's one-step residual is exactly 0 (independent
    # expectation), so its probability never falls and it ends as the belief.
    game = ca.game(0.8, truth)
    x0 = np.random.default_rng(11).uniform(-20, 20, 8)
    est = MMAE(ca.follower_models())
    res = simulate_periodic(game, x0, info, 3, est)
    k = est.names.index(truth)
    T = game.horizon
    assert res.probabilities is not None and res.residuals is not None
    assert res.probabilities.shape == (T + 1, 3)
    assert res.residuals.shape == (T, 3)
    np.testing.assert_array_equal(res.probabilities, est.history)
    assert np.max(res.residuals[:, k]) <= MONTECARLO["true_residual_abs"]
    assert np.min(np.delete(res.residuals, k, axis=1)[0]) > 1e-3   # the others are off
    assert np.all(np.diff(res.probabilities[:, k]) >= -1e-12)
    assert res.probabilities[-1, k] > 0.5
    assert res.belief_names[0] == "T"            # the documented t = 0 tie-break
    assert all(name == truth for name in res.belief_names[1:])
