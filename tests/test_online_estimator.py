"""stackopt.ContinuousEstimator in simulate_periodic, and reproduce --intentions continuous.

The expected parameters are those of the TRUE follower that drew the play
(the game's definition, never an output of the estimator); the noisy fits
are checked against their reported covariance by the coverage of their
intervals over seeds.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from strategies import _pd, _psd
from tolerances import ONLINE

import stackopt as so
from stackopt.cli import main
from stackopt.intentions import (
    POLICIES,
    ContinuousStudyResult,
    intention_factors,
    summarize_continuous,
)
from stackopt.montecarlo import StudyConfig


def random_game(seed: int, n: int, T: int, radius: float) -> tuple[so.LQGame, np.ndarray]:
    """A game with spectral radius ``radius`` (> 1: unstable), a PD follower with q, and x0."""
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((n, n))
    A *= radius / np.max(np.abs(np.linalg.eigvals(A)))
    leader = so.QuadraticCost(_psd(rng, n, n) + np.eye(n), _pd(rng, 1))
    follower = so.QuadraticCost(_psd(rng, n, n) + np.eye(n), _pd(rng, 1) + np.eye(1),
                                Q_terminal=_psd(rng, n, n) + np.eye(n),
                                q=rng.standard_normal(n))
    return so.LQGame(A, rng.standard_normal((n, 1)), rng.standard_normal((n, 1)), leader,
                     follower, T), 3.0 * rng.standard_normal(n)


CASES = [(1, 2, 9, 0.6), (2, 3, 9, 1.4), (3, 2, 8, 3.5), (4, 3, 12, 2.0)]


@pytest.mark.parametrize("info", ["open_loop", "feedback"])
@pytest.mark.parametrize("case", CASES, ids=lambda c: f"seed{c[0]}-n{c[1]}-T{c[2]}-rho{c[3]}")
def test_recovers_the_truth_from_noiseless_play(case, info):
    """From a wrong R and q, the estimate after the first segments is the truth to 1e-6."""
    seed, n, T, radius = case
    game, x0 = random_game(seed, n, T, radius)
    truth = game.follower
    wrong = dataclasses.replace(truth, R=2.5 * truth.R, q=np.zeros(n))
    est = so.ContinuousEstimator(wrong, ["follower.R", "follower.q"])
    sim = so.simulate_periodic(game, x0, info, 3, est)
    assert sim.status is so.Status.OPTIMAL
    assert sim.belief_names == ["estimate"] * len(sim.update_times)
    assert est.estimates[0] is wrong  # the first segment is planned against the prior model
    assert len(est.fits) == len(sim.update_times) - 1
    # the first piece may not determine every entry (3 steps of a scalar control for n + 1
    # entries): that fit can end at its evaluation limit; the play so far at the end does
    assert est.fits[-1].status is so.Status.OPTIMAL and not est.fits[-1].unidentifiable
    last = est.estimates[-1]
    tol = ONLINE["recovery"]
    np.testing.assert_allclose(last.R, truth.R, rtol=tol, atol=tol)
    np.testing.assert_allclose(last.q, truth.q, rtol=tol, atol=tol * np.abs(truth.q).max())
    # the beliefs the play was planned against are the estimates, in order
    assert all(b is e for b, e in zip(sim.beliefs, est.estimates))


@pytest.mark.parametrize("info", ["open_loop", "feedback"])
def test_recovers_a_state_weight(info):
    """The whole symmetric Q (its upper triangle) from a play that starts with a wrong one."""
    game, x0 = random_game(5, 2, 10, 1.8)
    truth = game.follower
    wrong = dataclasses.replace(truth, Q=truth.Q + np.diag([0.5, -0.3]))
    est = so.ContinuousEstimator(wrong, "follower.Q")
    sim = so.simulate_periodic(game, x0, info, 2, est)
    assert sim.status is so.Status.OPTIMAL
    np.testing.assert_allclose(est.estimates[-1].Q, truth.Q, rtol=ONLINE["recovery"],
                               atol=ONLINE["recovery"])
    # with the truth known from the second segment on, the play from there is the oracle's
    # play against the truth: the same plan from the same state
    oracle = so.solve(game.remaining(sim.update_times[-1]), sim.x[sim.update_times[-1]], info,
                      backend="lq")
    np.testing.assert_allclose(sim.x[sim.update_times[-1]:], oracle.x, rtol=1e-6, atol=1e-6)


def noisy_loop(game, x0, info, tau, est, sigma, rng):
    """simulate_periodic's loop by hand, the estimator seeing the states with noise.

    The leader re-plans from the true state (its re-plan point is known); the
    observed states between re-plans carry independent N(0, sigma^2) noise.
    """
    T = game.horizon
    est.start(game, info)
    x = np.asarray(x0, dtype=float)
    for start in range(0, T, tau):
        stop = min(start + tau, T)
        belief = est.next_belief()
        seg = so.solve(game.remaining(start), x, info, backend="lq", belief=belief)
        assert seg.status is so.Status.OPTIMAL
        seen = seg.x[:stop - start + 1].copy()
        seen[1:] += sigma * rng.standard_normal(seen[1:].shape)
        est.observe(start, seen, seg.u_leader[:stop - start], belief)
        x = seg.x[stop - start]
    est.next_belief()  # the fit on the whole play


@pytest.mark.slow
def test_noisy_estimates_lie_within_their_covariance():
    """95 % intervals of the reported covariance hold the truth in about 95 % of 100 plays.

    50 plays in open loop and 50 in feedback, each re-planned twice with the
    estimate of the noisy play so far; the interval is that of the fit on the
    whole play.
    """
    game, x0 = random_game(6, 2, 4, 1.2)
    truth = float(game.follower.R[0, 0])
    rng = np.random.default_rng(7)
    z = []
    for info in ("open_loop", "feedback"):
        for _ in range(50):
            est = so.ContinuousEstimator(dataclasses.replace(game.follower,
                                                             R=1.3 * game.follower.R),
                                         "follower.R", noise=0.01)
            noisy_loop(game, x0, info, 2, est, 0.01, rng)
            fit = est.fits[-1]
            assert "noise" in est.pieces[0] and "u_leader" not in est.pieces[0]
            z.append((float(fit.estimate["follower.R"][0, 0]) - truth)
                     / np.sqrt(fit.covariance[0, 0]))
    hits = int(np.sum(np.abs(z) <= 1.96))
    # binomial(100, 0.95): mean 95, sd 2.2; and z^2 is chi-square(1): its mean over 100
    # plays is 1 with sd 0.14, so a covariance too wide (or too narrow) fails either way
    assert 88 <= hits <= 99, hits
    assert 0.6 <= float(np.mean(np.square(z))) <= 1.45, np.mean(np.square(z))


def test_fit_follower_takes_pieces_of_a_replanned_play():
    """A piece (start, steps, belief) is the first steps of the remaining game's play."""
    game, x0 = random_game(8, 2, 7, 2.2)
    belief = dataclasses.replace(game.follower, R=3.0 * game.follower.R)
    seg = so.solve(game.remaining(2), x0, "feedback", backend="lq", belief=belief)
    piece = {"x0": x0, "x": seg.x[:4], "u_leader": seg.u_leader[:3], "start": 2, "steps": 3,
             "belief": belief}
    start = dataclasses.replace(game, follower=dataclasses.replace(game.follower,
                                                                   R=0.5 * game.follower.R))
    fit = so.fit_follower(start, [piece], "follower.R", "feedback")
    assert fit.status is so.Status.OPTIMAL
    np.testing.assert_allclose(fit.estimate["follower.R"], game.follower.R,
                               rtol=ONLINE["recovery"])


def test_bad_input_names_the_argument():
    game, x0 = random_game(9, 2, 4, 1.0)
    model = game.follower
    with pytest.raises(so.GameError, match="model .* must be a QuadraticCost"):
        so.ContinuousEstimator("T", "follower.R")
    with pytest.raises(so.GameError, match="did you mean 'follower.R'"):
        so.ContinuousEstimator(model, "follower.RR")
    with pytest.raises(so.GameError, match="wrt: 'A' is not a parameter"):
        so.ContinuousEstimator(model, "A")
    with pytest.raises(so.GameError, match="noise"):
        so.ContinuousEstimator(model, "follower.R", noise=-1.0)
    with pytest.raises(so.GameError, match="max_nfev"):
        so.ContinuousEstimator(model, "follower.R", max_nfev=0)
    est = so.ContinuousEstimator(so.QuadraticCost(np.eye(3), 1.0), "follower.R")
    with pytest.raises(so.GameError, match="model .* does not fit the game"):
        so.simulate_periodic(game, x0, "open_loop", 2, est)
    convex = game.to_convex()
    with pytest.raises(so.GameError, match="model .* must be a PlayerModel with parameters for "
                                           "a ConvexGame, got QuadraticCost"):
        so.simulate_periodic(convex, x0, "open_loop", 2, so.ContinuousEstimator(model,
                                                                                "follower.R"))
    plain = so.QuadraticCost(model.Q, model.R)
    two = so.LQGame(game.A, game.B_leader, [game.B_follower, game.B_follower], game.leader,
                    [plain, plain], 4)
    with pytest.raises(so.GameError, match="one follower; the game has a sequence of 2"):
        so.simulate_periodic(two, x0, "open_loop", 2, so.ContinuousEstimator(plain,
                                                                             "follower.R"))
    x = so.solve(game, x0, backend="lq").x
    with pytest.raises(so.GameError, match=r"observations\[0\]\['start'\] must be an integer"):
        so.fit_follower(game, [{"x0": x0, "x": x, "start": 4}], "follower.R")
    with pytest.raises(so.GameError, match=r"observations\[0\]\['steps'\] must be an integer"):
        so.fit_follower(game, [{"x0": x0, "x": x, "steps": 0}], "follower.R")
    with pytest.raises(so.GameError, match=r"observations\[0\]\['x'\] has shape \(5, 2\), "
                                           r"expected \(3, 2\)"):
        so.fit_follower(game, [{"x0": x0, "x": x, "steps": 2}], "follower.R")
    with pytest.raises(so.GameError, match=r"observations\[0\]\['belief'\]"):
        so.fit_follower(game, [{"x0": x0, "x": x, "belief": "T"}], "follower.R")


def test_summary_counts_excess_and_beats_by_hand():
    """The summary's excess and share against numbers worked out by hand."""
    config = StudyConfig(runs=2, horizon=4, taus=(2,))
    cost = np.empty((2, 1, 1, 3, len(POLICIES)))
    # per (run, truth): J_Ad, J_Ct, J_Or; Ct below the oracle once, Ad once by rounding only
    rows = [[(11.0, 10.0, 10.0), (20.0, 19.0, 20.0), (30.0, 33.0, 30.0)],
            [(10.0 * (1 - 1e-12), 12.0, 10.0), (4.0, 4.0, 4.0), (6.0, 6.6, 6.0)]]
    for r in range(2):
        for c in range(3):
            cost[r, 0, 0, c] = rows[r][c]
    res = ContinuousStudyResult(np.arange(2), np.ones(2), np.ones((2, 3)), cost,
                                np.ones((2, 1, 1, 3)), ("open_loop",))
    s = summarize_continuous(res, config, 2.0)["open_loop"]["2"]
    ad = [10.0, 0.0, 0.0, -1e-10, 0.0, 0.0]   # % over the oracle
    ct = [0.0, -5.0, 10.0, 20.0, 0.0, 10.0]
    assert s["Ad"]["mean_excess_pct"] == pytest.approx(np.mean(ad))
    assert s["Ct"]["mean_excess_pct"] == pytest.approx(np.mean(ct))
    assert s["Ct"]["median_excess_pct"] == pytest.approx(np.median(ct))
    assert s["Ct"]["max_excess_pct"] == pytest.approx(20.0)
    assert s["Ad"]["beats_oracle_pct"] == 0.0  # 1e-12 below: rounding, not beating
    assert s["Ct"]["beats_oracle_pct"] == pytest.approx(100.0 / 6)
    assert s["Ct"]["max_factor_error"] == 0.0


def test_factors_are_seeded_and_within_the_spread():
    config = StudyConfig(runs=3, seed=4)
    a = intention_factors(config, 1, 2.0)
    assert np.array_equal(a, intention_factors(config, 1, 2.0))
    assert not np.array_equal(a, intention_factors(config, 2, 2.0))
    many = np.array([intention_factors(config, r, 3.0) for r in range(50)])
    assert np.all((many >= 1 / 3.0) & (many <= 3.0))
    assert np.all(intention_factors(config, 0, 1.0) == 1.0)


def test_reproduce_continuous_writes_its_figure_and_report(tmp_path: Path):
    out = tmp_path / "c"
    assert main(["reproduce", "--out", str(out), "--intentions", "continuous", "--runs", "1",
                 "--horizon", "6", "--taus", "3", "--spread", "1.5", "--seed", "3"]) == 0
    assert {p.name for p in out.iterdir()} == {"continuous.csv", "continuous.json",
                                               "continuous_report.md",
                                               "fig_continuous_excess.png"}
    lines = (out / "continuous.csv").read_text().splitlines()
    assert lines[0] == "run,sigma,truth,factor,info,tau,J_Ad,J_Ct,J_Or,Ct_factor"
    assert len(lines) == 1 + 3 * 2  # one run x three intentions x two infos x one tau
    factors = intention_factors(StudyConfig(runs=1, seed=3, horizon=6, taus=(3,)), 0, 1.5)
    for line in lines[1:]:
        cells = line.split(",")
        drawn = factors["TIA".index(cells[2])]
        assert float(cells[3]) == drawn
        # noiseless play: the estimator's last factor is the drawn one
        assert float(cells[9]) == pytest.approx(drawn, rel=ONLINE["recovery"])
    summary = json.loads((out / "continuous.json").read_text())
    assert summary["spread"] == 1.5 and summary["runs"] == 1 and summary["failed_cells"] == 0
    report = (out / "continuous_report.md").read_text()
    for info in ("open_loop", "feedback"):
        for name in ("MMAE over T/I/A", "continuous estimator"):
            assert f"| {info} | 3 | {name} |" in report
    assert "![fig_continuous_excess.png](fig_continuous_excess.png)" in report


@pytest.mark.parametrize("argv, message", [
    (["--spread", "2"], "spread (the factor range of the follower's weights) applies only to "
                        "intentions='continuous'"),
    (["--intentions", "continuous", "--spread", "0.5"],
     "spread (the largest factor of the follower's weights) must be a finite number >= 1, "
     "got 0.5"),
    (["--intentions", "continuous", "--executor", "processes"],
     "executor, chunk_size and kernel: the continuous-intentions study runs serially in one "
     "call (no sweep); leave them at their defaults"),
    (["--intentions", "continuous", "--problem", "collision_unicycle"],
     "problem 'collision_unicycle': the continuous-intentions study needs an LQ study problem "
     "(collision_avoidance)"),
])
def test_reproduce_continuous_bad_input_exits_2(tmp_path: Path, argv, message, capsys):
    assert main(["reproduce", "--out", str(tmp_path / "o"), *argv]) == 2
    assert capsys.readouterr().err == f"stackopt reproduce: error: {message}\n"
    assert not (tmp_path / "o").exists()


# --------------------------------------------------------------------------
# General games: the follower's parameters= of a NonlinearGame
# --------------------------------------------------------------------------

#: The nonlinear game's solves (the play's and the fits' model plays): IPOPT's tolerance well
#: below the recovery target, the same for both so that the fits see no solver gap.
GENERAL = {"backend": "casadi", "tol": 1e-10}


def pendulum_game(model):
    """A damped pendulum pushed by both players; the follower tracks an angle (w, goal)."""
    ca = pytest.importorskip("casadi")

    def dynamics(x, uL, uF, t):
        return ca.vertcat(x[0] + 0.2 * x[1],
                          x[1] + 0.2 * (-1.5 * ca.sin(x[0]) - 0.1 * x[1] + uL[0] + uF[0]))

    leader = so.PlayerModel(lambda x, uL, uF, t: ca.sumsqr(x) + ca.sumsqr(uL),
                            lambda x: 2 * ca.sumsqr(x))
    return so.NonlinearGame(dynamics, 2, 1, 1, leader, model, horizon=8)


def tracker(w, goal):
    ca = pytest.importorskip("casadi")
    return so.PlayerModel(
        lambda x, uL, uF, t, p: p["w"] * (x[0] - p["goal"]) ** 2 + ca.sumsqr(uF),
        lambda x, p: p["w"] * (x[0] - p["goal"]) ** 2, parameters={"w": w, "goal": goal})


@pytest.mark.casadi
def test_estimate_converges_to_the_truth_on_a_nonlinear_game():
    """Open loop, re-planning every 3 steps: the refits find the TRUE (w, goal) to 1e-6."""
    game = pendulum_game(tracker(3.0, 0.4))
    x0 = np.array([0.8, -0.3])
    est = so.ContinuousEstimator(tracker(2.0, 0.2), ["follower.w", "follower.goal"],
                                 tol=GENERAL["tol"])
    sim = so.simulate_periodic(game, x0, "open_loop", 3, est, **GENERAL)
    assert sim.status is so.Status.OPTIMAL
    assert len(est.fits) == len(sim.update_times) - 1 == 2
    assert all(f.status is so.Status.OPTIMAL and not f.unidentifiable for f in est.fits)
    tol = ONLINE["recovery"]
    for estimate in est.estimates[1:]:  # each refit, the first after 3 steps already
        assert isinstance(estimate, so.PlayerModel)
        assert abs(float(estimate.parameters["w"]) - 3.0) <= tol * 3.0
        assert abs(float(estimate.parameters["goal"]) - 0.4) <= tol
    # with the truth known at the last update, the play from there is the oracle's
    t = int(sim.update_times[-1])
    oracle = so.solve(game.remaining(t), sim.x[t], **GENERAL)
    np.testing.assert_allclose(sim.x[t:], oracle.x, atol=1e-6)
    assert est.settings()["options"] == {"tol": GENERAL["tol"]}


@pytest.mark.casadi
def test_estimate_converges_under_feedback_on_a_nonlinear_game():
    """Feedback (backend ilq), re-planning every 3 steps: the TRUE (w, goal) to 1e-6."""
    game = pendulum_game(tracker(3.0, 0.4))
    est = so.ContinuousEstimator(tracker(2.0, 0.2), ["follower.w", "follower.goal"])
    sim = so.simulate_periodic(game, np.array([0.8, -0.3]), "feedback", 3, est, backend="ilq")
    assert sim.status is so.Status.OPTIMAL
    assert all(f.status is so.Status.OPTIMAL and not f.unidentifiable for f in est.fits)
    tol = ONLINE["recovery"]
    last = est.estimates[-1]
    assert abs(float(last.parameters["w"]) - 3.0) <= tol * 3.0
    assert abs(float(last.parameters["goal"]) - 0.4) <= tol


@pytest.mark.casadi
def test_general_games_bad_input_names_the_argument():
    ca = pytest.importorskip("casadi")
    plain = so.PlayerModel(lambda x, uL, uF, t: ca.sumsqr(uF))
    with pytest.raises(so.GameError, match="model .* is a PlayerModel without parameters"):
        so.ContinuousEstimator(plain, "follower.w")
    with pytest.raises(so.GameError, match="did you mean 'follower.goal'"):
        so.ContinuousEstimator(tracker(2.0, 0.2), "follower.gaol")
    lq, _ = random_game(9, 2, 4, 1.0)
    with pytest.raises(so.GameError, match="must be a QuadraticCost for a LQGame, got "
                                           "PlayerModel"):
        so.simulate_periodic(lq, np.ones(2), "open_loop", 2,
                             so.ContinuousEstimator(tracker(2.0, 0.2), "follower.w"))

