"""The paper's appendix examples, against the paper's printed digits.

Expected values are the paper's (App. B and C); NOTES.md says where the paper
rounds: it prints J_{0:2} from rounded inputs (1443.18 / 1227.72 vs the exact
1443.226 / 1227.696), and a few entries look double-rounded (0.1146 printed as
0.12, 0.2648 as 0.27), so two-decimal entries are compared to 0.006.
"""

from __future__ import annotations

import numpy as np
import pytest
from stackopt.problems import get
from tolerances import PAPER, PIPELINE

import stackopt as so
from stackopt.lq.fse import fse_gains

TWO_DEC = PAPER["two_decimals_abs"]


@pytest.fixture(scope="module")
def app_b() -> tuple:
    prob = get("appendix_b")
    star = so.simulate_belief_update(prob.game, prob.x0, "open_loop", None, None, prob.tau)
    alt = so.simulate_belief_update(prob.game, prob.x0, "open_loop", prob.alternative,
                                    prob.alternative, prob.tau)
    return prob, star, alt


@pytest.fixture(scope="module")
def app_c() -> tuple:
    prob = get("appendix_c")
    star = so.simulate_belief_update(prob.game, prob.x0, "feedback", None, None, prob.tau)
    alt = so.simulate_belief_update(prob.game, prob.x0, "feedback", prob.alternative,
                                    prob.alternative, prob.tau)
    return prob, star, alt


def test_app_b_plans_at_t0(app_b: tuple) -> None:
    prob, _, _ = app_b
    star = so.solve(prob.game, prob.x0)
    alt = so.solve(prob.game, prob.x0, belief=prob.alternative)
    np.testing.assert_allclose(star.u_leader[:, 0], [-4.6, -0.86, 0.06, 0.19, 0.12], atol=TWO_DEC)
    np.testing.assert_allclose(alt.u_leader[:, 0], [-2.28, 0.4, 0.73, 0.52, 0.25], atol=TWO_DEC)
    np.testing.assert_allclose(star.u_follower[:, 0], [-7.53, -4.14, -2.29, -1.21, -0.53],
                               atol=TWO_DEC)
    np.testing.assert_allclose(alt.u_follower[:, 0], [-13.43, -7.57, -4.25, -2.27, -0.98],
                               atol=TWO_DEC)


def test_app_b_update_at_tau(app_b: tuple) -> None:
    prob, star, alt = app_b
    assert star.x[3, 0] == pytest.approx(1.22, abs=TWO_DEC)
    assert alt.x[3, 0] == pytest.approx(2.13, abs=TWO_DEC)
    np.testing.assert_allclose(star.u_leader[3:, 0], [-1.06, -0.3], atol=TWO_DEC)
    np.testing.assert_allclose(alt.u_leader[3:, 0], [-1.56, -0.41], atol=TWO_DEC)
    np.testing.assert_allclose(star.u_follower[3:, 0], [-0.21, -0.07], atol=TWO_DEC)
    np.testing.assert_allclose(alt.u_follower[3:, 0], [-0.6, -0.23], atol=TWO_DEC)


def test_app_b_costs(app_b: tuple) -> None:
    _, star, alt = app_b
    assert star.segment_costs[0] == pytest.approx(1443.18, abs=PAPER["J_first_segment_abs"])
    assert alt.segment_costs[0] == pytest.approx(1227.72, abs=PAPER["J_first_segment_abs"])
    assert star.segment_costs[1] == pytest.approx(50.72, abs=PAPER["J_abs"])
    assert alt.segment_costs[1] == pytest.approx(162.88, abs=PAPER["J_abs"])
    assert star.leader_cost == pytest.approx(1493.9, abs=0.05)
    assert alt.leader_cost == pytest.approx(1390.6, abs=0.05)
    for sim in (star, alt):
        assert sim.segment_costs.sum() == pytest.approx(sim.leader_cost, rel=1e-14)
    assert alt.leader_cost < star.leader_cost


def test_app_b_olse_is_time_inconsistent(app_b: tuple) -> None:
    prob, star, _ = app_b
    plan_at_0 = so.solve(prob.game, prob.x0).u_leader[3:, 0]
    resolved = star.u_leader[3:, 0]  # re-solved at t = 3 under b*
    np.testing.assert_allclose(plan_at_0, [0.19, 0.12], atol=TWO_DEC)
    assert np.max(np.abs(plan_at_0 - resolved)) > 1.0


def test_app_c_gains_and_costs(app_c: tuple) -> None:
    _, star, alt = app_c
    np.testing.assert_allclose(star.K_leader[:, 0, 0],
                               [0.31, 0.31, 0.31, 0.31, 0.32, 0.32, 0.33, 0.3], atol=TWO_DEC)
    np.testing.assert_allclose(alt.K_leader[:, 0, 0], [0.01] * 7 + [0.02], atol=TWO_DEC)
    np.testing.assert_allclose(star.K_follower[:, 0, 0],
                               [0.27, 0.27, 0.27, 0.26, 0.26, 0.26, 0.25, 0.19], atol=TWO_DEC)
    np.testing.assert_allclose(alt.K_follower[:, 0, 0],
                               [0.37, 0.37, 0.37, 0.37, 0.36, 0.35, 0.31, 0.19], atol=TWO_DEC)
    assert star.leader_cost == pytest.approx(347.2, abs=0.05)
    assert alt.leader_cost == pytest.approx(299.4, abs=0.05)


def test_app_c_follower_gains_are_true_br_not_belief_equilibrium(app_c: tuple) -> None:
    # NOTES.md: the paper's K^{F'} is the TRUE follower's BR to K^{L'}, not the
    # follower gains of the FSE under b'.
    prob, _, alt = app_c
    _, kf_belief = fse_gains(prob.game, prob.alternative)
    assert np.max(np.abs(kf_belief[:, 0, 0] - alt.K_follower[:, 0, 0])) > 0.05


def test_app_c_fixed_belief_is_time_consistent(app_c: tuple) -> None:
    prob, star, _ = app_c
    once = so.solve(prob.game, prob.x0, info="feedback")
    np.testing.assert_allclose(star.K_leader, once.K_leader, rtol=1e-13)
    assert star.leader_cost == pytest.approx(once.leader_cost, rel=1e-13)


def test_appendix_table_cli(capsys: pytest.CaptureFixture[str]) -> None:
    from stackopt.cli import main

    assert main(["appendix"]) == 0
    out = capsys.readouterr().out
    assert "1390.579" in out and "299.426" in out  # NOTES.md's exact totals


# NOTES.md's exact values, recomputed there by an independent implementation.
EXACT_B = {"first": (1443.226, 1227.696), "rest": (50.715, 162.883),
           "total": (1493.941, 1390.579), "x3": (1.2230, 2.1323)}
EXACT_C = (347.205, 299.426)


def test_appendix_costs_at_their_exact_digits(app_b: tuple, app_c: tuple) -> None:
    _, star_b, alt_b = app_b
    _, star_c, alt_c = app_c
    tol = PIPELINE["appendix_exact_abs"]
    for k, sim in enumerate((star_b, alt_b)):
        assert sim.segment_costs[0] == pytest.approx(EXACT_B["first"][k], abs=tol)
        assert sim.segment_costs[1] == pytest.approx(EXACT_B["rest"][k], abs=tol)
        assert sim.leader_cost == pytest.approx(EXACT_B["total"][k], abs=tol)
        assert sim.x[3, 0] == pytest.approx(EXACT_B["x3"][k], abs=PIPELINE["appendix_state_abs"])
    for k, sim in enumerate((star_c, alt_c)):
        assert sim.leader_cost == pytest.approx(EXACT_C[k], abs=tol)


def test_appendix_costs_round_to_the_printed_digits(app_b: tuple, app_c: tuple) -> None:
    # The paper's printed digits (App. B, C); J_{0:2} is printed from rounded inputs
    # (NOTES.md), so it is the one value that does not round to its print.
    _, star_b, alt_b = app_b
    _, star_c, alt_c = app_c
    assert [round(s.segment_costs[1], 2) for s in (star_b, alt_b)] == [50.72, 162.88]
    assert [round(s.leader_cost, 1) for s in (star_b, alt_b)] == [1493.9, 1390.6]
    assert [round(float(s.x[3, 0]), 2) for s in (star_b, alt_b)] == [1.22, 2.13]
    assert [round(s.leader_cost, 1) for s in (star_c, alt_c)] == [347.2, 299.4]
    assert [round(s.segment_costs[0], 2) for s in (star_b, alt_b)] != [1443.18, 1227.72]
