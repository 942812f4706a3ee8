"""stackopt.fit_follower on ConvexGame and NonlinearGame (parameters= of the models).

The expected parameters are those of the TRUE follower that played (the
game's definition, never an output of the fit).  Noisy fits are checked
against their reported covariance: over independent plays the Mahalanobis
distances of the estimates to the truth are chi-square distributed when the
covariance is right, so their sum is tested against the quantiles of
chi-square(seeds x p) (too wide and too narrow a covariance both fail).
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
import pytest
from tolerances import ONLINE

import stackopt as so

ca = pytest.importorskip("casadi")
pytestmark = pytest.mark.casadi

#: The model solves' accuracy: IPOPT's tolerance well below the recovery target.
OPTIONS: dict[str, Any] = {"tol": 1e-10}

A = np.array([[1.1, 0.2], [0.0, 0.9]])
B_LEADER = np.array([[0.0], [1.0]])
B_FOLLOWER = np.array([[0.3], [0.5]])
X0 = np.array([1.0, -0.5])


def log_cosh_follower(w: float, goal: Any, **extra: Any) -> so.PlayerModel:
    """A convex, non-quadratic follower: log-cosh tracking of goal[0], a quartic control term.

    ``extra`` adds the parameters ``c`` (an additive constant: it moves no
    play) or ``a`` and ``b`` (they scale the tracking term only as ``a * b``).
    """
    def track(x: Any, p: Any) -> Any:
        scale = p["a"] * p["b"] if "a" in p else 1.0
        return scale * p["w"] * ca.log(ca.cosh(x[0] - p["goal"][0])) \
            + (x[1] - p["goal"][1]) ** 2

    def stage(x: Any, uL: Any, uF: Any, t: int, p: Any) -> Any:
        return track(x, p) + uF[0] ** 2 + 0.3 * uF[0] ** 4 + p.get("c", 0.0)

    return so.PlayerModel(stage, lambda x, p: 2 * track(x, p),
                          parameters={"w": w, "goal": goal, **extra})


LEADER = so.PlayerModel(lambda x, uL, uF, t: ca.sumsqr(x) + uL[0] ** 2,
                        lambda x: 2 * ca.sumsqr(x))


def convex_game(follower: so.PlayerModel, horizon: int = 6) -> so.ConvexGame:
    return so.ConvexGame(A, B_LEADER, B_FOLLOWER, LEADER, follower, horizon=horizon)


def play(game: Any, x0: Any, **kwargs: Any) -> so.Result:
    result = so.solve(game, x0, backend="casadi", **OPTIONS, **kwargs)
    assert result.status is so.Status.OPTIMAL
    return result


def pendulum(w: float, goal: float) -> so.NonlinearGame:
    """A damped pendulum pushed by both players; the follower tracks an angle."""
    def dynamics(x: Any, uL: Any, uF: Any, t: int) -> Any:
        return ca.vertcat(x[0] + 0.2 * x[1],
                          x[1] + 0.2 * (-1.5 * ca.sin(x[0]) - 0.1 * x[1] + uL[0] + uF[0]))

    follower = so.PlayerModel(
        lambda x, uL, uF, t, p: p["w"] * (x[0] - p["goal"]) ** 2 + ca.sumsqr(uF),
        lambda x, p: p["w"] * (x[0] - p["goal"]) ** 2, parameters={"w": w, "goal": goal})
    leader = so.PlayerModel(lambda x, uL, uF, t: ca.sumsqr(x) + ca.sumsqr(uL),
                            lambda x: 2 * ca.sumsqr(x))
    return so.NonlinearGame(dynamics, 2, 1, 1, leader, follower, horizon=8)


PENDULUM_X0 = np.array([0.8, -0.3])


# --------------------------------------------------------------------------
# Noiseless play: the truth to 1e-6
# --------------------------------------------------------------------------

def test_convex_game_non_quadratic_follower_from_noiseless_play():
    truth = {"w": 2.0, "goal": np.array([0.5, -0.2])}
    game = convex_game(log_cosh_follower(**truth))
    plays = [(x0, play(game, x0).x) for x0 in (X0, np.array([-0.4, 0.8]))]
    guess = convex_game(log_cosh_follower(1.4, [0.2, 0.1]))
    fit = so.fit_follower(guess, plays, ["follower.w", "follower.goal"], **OPTIONS)
    assert fit.status is so.Status.OPTIMAL and not fit.unidentifiable
    assert fit.entries == ["follower.w", "follower.goal[0]", "follower.goal[1]"]
    tol = ONLINE["recovery"]
    assert abs(float(fit.estimate["follower.w"]) - truth["w"]) <= tol * truth["w"]
    np.testing.assert_allclose(fit.estimate["follower.goal"], truth["goal"], atol=tol)
    # the fitted game is the guess with the estimate: the played game again
    assert isinstance(fit.game, so.ConvexGame)
    assert float(fit.game.follower.parameters["w"]) == float(fit.estimate["follower.w"])
    np.testing.assert_allclose(play(fit.game, X0).x, plays[0][1], atol=1e-7)


def test_nonlinear_game_from_noiseless_play():
    game = pendulum(3.0, 0.4)
    x = play(game, PENDULUM_X0).x
    fit = so.fit_follower(pendulum(2.2, 0.25), [{"x0": PENDULUM_X0, "x": x}],
                          ["follower.w", "follower.goal"], **OPTIONS)
    assert fit.status is so.Status.OPTIMAL and not fit.unidentifiable
    tol = ONLINE["recovery"]
    assert abs(float(fit.estimate["follower.w"]) - 3.0) <= tol * 3.0
    assert abs(float(fit.estimate["follower.goal"]) - 0.4) <= tol


def test_two_followers_on_a_convex_game():
    """k = 2: each follower's own parameters ("follower[j].<name>") from the joint play."""
    def game_of(w0: float, w1: float, g1: float) -> so.ConvexGame:
        followers = [log_cosh_follower(w0, [0.3, 0.0]), log_cosh_follower(w1, [-0.2, g1])]
        return so.ConvexGame(A, B_LEADER, [B_FOLLOWER, np.array([[0.4], [-0.3]])], LEADER,
                             followers, horizon=5)

    truth = game_of(2.0, 0.7, 0.3)
    result = play(truth, X0)
    # the controls of both followers observed: they separate the two responses
    obs = [{"x0": X0, "x": result.x, "u_follower": result.u_follower}]
    names = ["follower[0].w", "follower[1].w", "follower[1].goal"]
    fit = so.fit_follower(game_of(1.5, 1.0, 0.0), obs, names, **OPTIONS)
    assert fit.status is so.Status.OPTIMAL and not fit.unidentifiable
    tol = ONLINE["recovery"]
    assert abs(float(fit.estimate["follower[0].w"]) - 2.0) <= tol * 2.0
    assert abs(float(fit.estimate["follower[1].w"]) - 0.7) <= tol
    np.testing.assert_allclose(fit.estimate["follower[1].goal"], [-0.2, 0.3], atol=tol)


# --------------------------------------------------------------------------
# Noisy play: within the reported covariance
# --------------------------------------------------------------------------

@pytest.mark.slow
def test_noisy_fits_lie_within_their_covariance():
    r"""Over 20 noisy plays the summed Mahalanobis distances are chi-square(20 p).

    Each play's states carry independent N(0, sigma^2) noise, stated to the
    fit (``noise``): the covariance is then absolute, and
    :math:`(\hat\vartheta - \vartheta)^\top \Sigma^{-1} (\hat\vartheta -
    \vartheta)` is chi-square(p) to first order in sigma.
    """
    from scipy.stats import chi2

    truth = np.array([2.0, 0.5, -0.2])  # w, goal
    game = convex_game(log_cosh_follower(truth[0], truth[1:]), horizon=4)
    clean = play(game, X0).x
    guess = convex_game(log_cosh_follower(1.8, [0.4, -0.1]), horizon=4)
    rng = np.random.default_rng(20)
    sigma, seeds, stat = 0.01, 20, 0.0
    for _ in range(seeds):
        seen = clean.copy()
        seen[1:] += sigma * rng.standard_normal(seen[1:].shape)
        fit = so.fit_follower(guess, [{"x0": X0, "x": seen, "noise": sigma}],
                              ["follower.w", "follower.goal"], **OPTIONS)
        assert fit.status is so.Status.OPTIMAL and not fit.unidentifiable
        error = np.concatenate([np.ravel(fit.estimate["follower.w"]),
                                fit.estimate["follower.goal"]]) - truth
        stat += float(error @ np.linalg.solve(fit.covariance, error))
    dof = seeds * truth.size
    assert chi2.ppf(0.001, dof) <= stat <= chi2.ppf(0.999, dof), (stat, dof)


# --------------------------------------------------------------------------
# Unidentifiable directions, by name
# --------------------------------------------------------------------------

def test_a_parameter_that_moves_no_play_is_reported():
    game = convex_game(log_cosh_follower(2.0, [0.5, -0.2], c=1.0), horizon=3)
    x = play(game, X0).x
    guess = convex_game(log_cosh_follower(1.5, [0.5, -0.2], c=0.3), horizon=3)
    with pytest.warns(so.StackoptWarning, match="do not determine follower.c "):
        fit = so.fit_follower(guess, [(X0, x)], ["follower.w", "follower.c"], **OPTIONS)
    assert fit.unidentifiable == ["follower.c"]
    assert np.all(np.isnan(fit.covariance[1])) and np.all(np.isnan(fit.covariance[:, 1]))
    # the identified one is still found
    assert abs(float(fit.estimate["follower.w"]) - 2.0) <= ONLINE["recovery"] * 2.0


def test_two_parameters_seen_only_as_their_product_are_reported():
    game = convex_game(log_cosh_follower(1.0, [0.5, -0.2], a=2.0, b=1.5), horizon=3)
    x = play(game, X0).x
    guess = convex_game(log_cosh_follower(1.0, [0.5, -0.2], a=1.5, b=1.5), horizon=3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", so.StackoptWarning)
        fit = so.fit_follower(guess, [(X0, x)], ["follower.a", "follower.b"], **OPTIONS)
    assert fit.unidentifiable == ["follower.a", "follower.b"]
    assert np.all(np.isnan(fit.covariance))
    # what the plays do determine, the product, is the truth's
    product = float(fit.estimate["follower.a"] * fit.estimate["follower.b"])
    assert abs(product - 3.0) <= ONLINE["recovery"] * 3.0


def test_a_general_matrix_parameter_is_fitted_entry_by_entry():
    """A matrix named Q of a general model is not an LQ weight: no symmetric convention.

    In :math:`x^\top W x` the plays see :math:`W + W^\top` only, so the
    antisymmetric direction (W[0,1] against W[1,0]) is the one reported.
    """
    def model(W: Any) -> so.PlayerModel:
        return so.PlayerModel(lambda x, uL, uF, t, p: ca.bilin(p["Q"], x, x) + uF[0] ** 2,
                              parameters={"Q": W})

    W = np.array([[2.0, 0.4], [0.4, 1.0]])
    x = play(convex_game(model(W), horizon=3), X0).x
    start = np.array([[1.5, 0.2], [0.3, 1.2]])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", so.StackoptWarning)
        fit = so.fit_follower(convex_game(model(start), horizon=3), [(X0, x)], "follower.Q",
                              **OPTIONS)
    assert fit.entries == ["follower.Q[0,0]", "follower.Q[0,1]", "follower.Q[1,0]",
                           "follower.Q[1,1]"]
    assert fit.unidentifiable == ["follower.Q[0,1]", "follower.Q[1,0]"]
    Q, tol = fit.estimate["follower.Q"], ONLINE["recovery"]
    # the symmetric part is determined, and is the truth's (the skew part is arbitrary)
    np.testing.assert_allclose((Q + Q.T) / 2, W, atol=tol)


# --------------------------------------------------------------------------
# Feedback, and bad input
# --------------------------------------------------------------------------

def test_feedback_plays_of_general_games():
    """Under feedback (backend ilq): the pendulum's and the log-cosh follower's parameters."""
    tol = ONLINE["recovery"]
    x = so.solve(pendulum(3.0, 0.4), PENDULUM_X0, "feedback", backend="ilq").x
    fit = so.fit_follower(pendulum(2.2, 0.25), [(PENDULUM_X0, x)],
                          ["follower.w", "follower.goal"], "feedback")
    assert fit.status is so.Status.OPTIMAL and not fit.unidentifiable
    assert abs(float(fit.estimate["follower.w"]) - 3.0) <= tol * 3.0
    assert abs(float(fit.estimate["follower.goal"]) - 0.4) <= tol
    x = so.solve(convex_game(log_cosh_follower(2.0, [0.5, -0.2])), X0, "feedback",
                 backend="ilq").x
    fit = so.fit_follower(convex_game(log_cosh_follower(1.4, [0.2, 0.1])), [(X0, x)],
                          ["follower.w", "follower.goal"], "feedback")
    assert fit.status is so.Status.OPTIMAL and not fit.unidentifiable
    assert abs(float(fit.estimate["follower.w"]) - 2.0) <= tol * 2.0
    np.testing.assert_allclose(fit.estimate["follower.goal"], [0.5, -0.2], atol=tol)


def test_bad_input_names_the_argument():
    game = convex_game(log_cosh_follower(2.0, [0.5, -0.2]), horizon=3)
    x = np.zeros((4, 2))
    with pytest.raises(so.GameError, match="'follower.ww' is not a parameter of this game; "
                                           "did you mean 'follower.w'"):
        so.fit_follower(game, [(X0, x)], "follower.ww")
    with pytest.raises(so.GameError, match="wrt: 'x0' is not a parameter"):
        so.fit_follower(game, [(X0, x)], "x0")
    plain = so.PlayerModel(lambda x, uL, uF, t: ca.sumsqr(x) + ca.sumsqr(uF))
    bare = so.NonlinearGame(lambda x, uL, uF, t: 0.9 * x + uL + uF, 2, 2, 2, plain, plain,
                            horizon=3)
    with pytest.raises(so.GameError, match="the NonlinearGame has no parameters to fit"):
        so.fit_follower(bare, [(X0, x)], "follower.w")
    # a ConvexGame always has its dynamics matrices
    with pytest.raises(so.GameError, match="'follower.w' is not a parameter of this game; "
                                           "did you mean 'B_follower'"):
        so.fit_follower(convex_game(plain, 3), [(X0, x)], "follower.w")
    with pytest.raises(so.GameError, match=r"initial\['follower.goal'\] must be numeric of "
                                           r"shape \(2,\)"):
        so.fit_follower(game, [(X0, x)], "follower.goal", initial={"follower.goal": [1.0]})
    with pytest.raises(so.GameError, match="needs an LQGame, ConvexGame or NonlinearGame, got "
                                           "str"):
        so.fit_follower("game", [(X0, x)], "follower.w")
    with pytest.raises(so.GameError, match=r"observations\[0\]\['x'\] has shape \(3, 2\), "
                                           r"expected \(4, 2\)"):
        so.fit_follower(game, [(X0, x[:3])], "follower.w")
