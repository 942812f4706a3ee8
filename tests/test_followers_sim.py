"""Simulations, the estimator and the search with k followers (LQ games).

Expected values are independent of the path tested: a belief update is
checked against the solves it is made of, concatenated here by hand, with the
leader's cost summed here from its definition; the estimator against the
fact that the true hypothesis predicts every step exactly; the search's best
cost against a re-simulation through another OL method (the sparse TPBVP
solve) and the search's own evaluations of every pair; the OL lower bound
against the realized cost of random belief pairs.  Random games include
unstable ones (spectral radius up to 3.5) and long horizons.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from stackopt.problems import collision_two_drivers as c2
from strategies import random_followers_game
from tolerances import FOLLOWERS, TWO_DRIVERS

import stackopt as so
from stackopt.search import joint_beliefs, ol_lower_bound, search

# (seed, n, k, T, radius)
CASES = [(11, 3, 2, 8, 0.9), (12, 4, 2, 12, 2.0), (13, 3, 3, 10, 3.5), (14, 4, 2, 40, 1.05)]
INFOS = ("open_loop", "feedback")


def rel(a: object, b: object) -> float:
    a_, b_ = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return float(np.max(np.abs(a_ - b_)) / max(float(np.max(np.abs(b_))), 1e-300))


def leader_cost_by_hand(game: so.LQGame, x: np.ndarray, uL: np.ndarray) -> float:
    L = game.leader
    stages = sum(x[t] @ L.Q @ x[t] + uL[t] @ np.atleast_2d(L.R) @ uL[t]
                 for t in range(game.horizon))
    return float(stages + x[-1] @ L.Q_terminal @ x[-1])


def concatenated(game: so.LQGame, x0: np.ndarray, info: str, beliefs: list[object],
                 times: list[int]) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """The solves of each segment glued together here: states, leader's and followers' controls."""
    T = game.horizon
    xs, uLs, uFs = [x0[None, :]], [], [[] for _ in range(game.n_followers)]
    x_now = x0
    for start, stop in zip(times, times[1:] + [T]):
        seg = so.solve(game.remaining(start), x_now, info=info, belief=beliefs[times.index(start)])
        assert seg.status.ok
        steps = stop - start
        xs.append(seg.x[1:steps + 1])
        uLs.append(seg.u_leader[:steps])
        for j, u in enumerate(seg.u_follower):
            uFs[j].append(u[:steps])
        x_now = seg.x[steps]
    return np.vstack(xs), np.vstack(uLs), [np.vstack(u) for u in uFs]


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("info", INFOS)
def test_a_belief_update_is_the_two_solves_concatenated(case: tuple[int, ...],
                                                        info: str) -> None:
    game, wrong, x0 = random_followers_game(*case)
    k, T = game.n_followers, game.horizon
    b1 = list(wrong)
    b2 = [None] + list(wrong[1:])
    tau = T // 2
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", so.InaccurateSolutionWarning)
        sim = so.simulate_belief_update(game, x0, info, b1, b2, tau)
        x, uL, uF = concatenated(game, x0, info, [b1, b2], [0, tau])
    assert sim.status.ok, sim.status  # the fixed cases are solvable: a failure is a defect
    tol = TWO_DRIVERS["concatenated_rel"]
    assert rel(sim.x, x) <= tol and rel(sim.u_leader, uL) <= tol
    assert isinstance(sim.u_follower, list) and len(sim.u_follower) == k
    for j in range(k):
        assert rel(sim.u_follower[j], uF[j]) <= tol
    assert sim.leader_cost == pytest.approx(leader_cost_by_hand(game, x, uL),
                                            rel=TWO_DRIVERS["cost_by_hand_rel"])
    assert sum(sim.segment_costs) == pytest.approx(sim.leader_cost,
                                                   rel=TWO_DRIVERS["cost_by_hand_rel"])
    assert list(sim.update_times) == [0, tau]
    if info == "feedback":
        assert isinstance(sim.K_follower, list) and sim.K_follower[0].shape[0] == T


@pytest.mark.parametrize("info", INFOS)
def test_per_follower_update_times_replan_at_each_one(info: str) -> None:
    game, wrong, x0 = random_followers_game(*CASES[2])   # three followers, unstable
    T = game.horizon
    b1, b2 = list(wrong), [None, None, None]
    taus = [7, 3, T]                                      # follower 2 never updated
    sim = so.simulate_belief_update(game, x0, info, b1, b2, taus)
    expected_beliefs = [(wrong[0], wrong[1], wrong[2]), (wrong[0], None, wrong[2]),
                        (None, None, wrong[2])]
    assert list(sim.update_times) == [0, 3, 7]
    assert [tuple(b) for b in sim.beliefs] == expected_beliefs
    x, uL, uF = concatenated(game, x0, info, expected_beliefs, [0, 3, 7])
    assert rel(sim.x, x) <= TWO_DRIVERS["concatenated_rel"]
    assert sim.leader_cost == pytest.approx(leader_cost_by_hand(game, x, uL),
                                            rel=TWO_DRIVERS["cost_by_hand_rel"])
    # the same as simulate with those times and belief tuples
    direct = so.simulate(game, x0, info, expected_beliefs, [0, 3, 7])
    np.testing.assert_array_equal(direct.x, sim.x)


@pytest.mark.parametrize("case", CASES)
def test_feedback_with_the_truth_before_and_after_is_one_solve(case: tuple[int, ...]) -> None:
    # the FSE is time consistent: re-solving under the same (true) beliefs changes nothing
    game, _, x0 = random_followers_game(*case)
    one = so.solve(game, x0, info="feedback")
    sim = so.simulate_belief_update(game, x0, "feedback", None, [None] * game.n_followers,
                                    game.horizon // 2)
    assert one.status.ok and sim.status.ok, (one.status, sim.status)
    tol = TWO_DRIVERS["fb_time_consistent_rel"]
    assert rel(sim.x, one.x) <= tol and rel(sim.u_leader, one.u_leader) <= tol
    assert sim.leader_cost == pytest.approx(one.leader_cost, rel=tol)
    for a, b in zip(sim.follower_cost, one.follower_cost):
        assert a == pytest.approx(b, rel=tol)


@pytest.mark.parametrize("info", INFOS)
def test_no_update_is_a_single_solve(info: str) -> None:
    game, wrong, x0 = random_followers_game(*CASES[1])
    T = game.horizon
    one = so.solve(game, x0, info=info, belief=list(wrong))
    for tau in (T, [T, T]):
        sim = so.simulate_belief_update(game, x0, info, list(wrong), None, tau)
        np.testing.assert_array_equal(sim.x, one.x)
        assert sim.leader_cost == pytest.approx(one.leader_cost,
                                                rel=TWO_DRIVERS["concatenated_rel"])
        assert list(sim.update_times) == [0]


def test_single_follower_simulations_keep_their_arrays() -> None:
    from stackopt.problems import get

    prob = get("appendix_b")
    sim = so.simulate_belief_update(prob.game, prob.x0, "open_loop", prob.alternative, None, 3)
    assert isinstance(sim.u_follower, np.ndarray) and isinstance(sim.follower_cost, float)


def test_malformed_per_follower_arguments_are_refused_by_name() -> None:
    game, wrong, x0 = random_followers_game(*CASES[0])
    T = game.horizon
    for tau, message in (([2], r"tau has 1 entries, expected an integer or one update time"),
                         ([2, 0], r"tau\[1\] must be an integer in 1\.\.8"),
                         ([2, True], r"tau\[1\] must be an integer"),
                         (T + 1, r"tau\[0\] must be an integer in 1\.\.8")):
        with pytest.raises(so.GameError, match=message):
            so.simulate_belief_update(game, x0, "open_loop", None, None, tau)
    with pytest.raises(so.GameError, match="b1 must be a sequence with one model per follower"):
        so.simulate_belief_update(game, x0, "open_loop", [wrong[0]], None, 2)
    with pytest.raises(so.GameError, match=r"belief\[1\] must be a QuadraticCost or None"):
        so.simulate(game, x0, "open_loop", [[None, "x"]], [0])
    with pytest.raises(so.GameError, match="a sequence of one mapping name -> QuadraticCost "
                                           "per follower"):
        so.simulate_periodic(game, x0, "feedback", 2, "adaptive", models={"a": wrong[0]})
    with pytest.raises(so.GameError, match="takes a JointMMAE over k followers"):
        so.simulate_periodic(game, x0, "feedback", 2, so.MMAE({"a": game.followers[0]}))


# --------------------------------------------------------------------------
# The joint estimator
# --------------------------------------------------------------------------

@pytest.mark.parametrize("info", INFOS)
def test_joint_mmae_with_the_truth_among_the_hypotheses_finds_it(info: str) -> None:
    # Well excited: the drivers start far from their references and the leader
    # re-plans every step; the intentions differ in how each driver reacts.
    truth = ("T", "I")
    game = c2.game(0.8, truth, horizon=12)
    x0 = c2.problem().x0
    play = so.simulate_periodic(game, x0, info, 1, "adaptive",
                                models=[c2.driver_models(1), c2.driver_models(2)])
    assert play.status.ok
    est_names = play.model_names
    true_index = est_names.index("T,I")
    # the true hypothesis predicts every step exactly (its residual is rounding only)
    assert np.max(play.residuals[:, true_index]) <= TWO_DRIVERS["true_prediction_rel"] * np.max(
        np.abs(play.x))
    assert play.probabilities[-1, true_index] > 0.99
    assert play.belief_names[-1] == "T,I"
    # the prior ties: the first hypothesis is the first belief (documented tie-break)
    assert play.belief_names[0] == est_names[0] == "T,T"


@pytest.mark.parametrize(("info", "backend"), [("feedback", "ilq"), ("open_loop", "casadi")])
@pytest.mark.parametrize("kind", ["nonlinear", "convex"])
def test_joint_mmae_on_a_general_game_is_the_lq_estimator(info: str, backend: str,
                                                          kind: str) -> None:
    """An LQ game posed as a general one: the same play and probabilities as the lq path.

    The general path predicts each joint hypothesis by the ilq followers' Nash
    response (feedback) or casadi's stacked KKT response (open loop); the
    second path is the closed forms of stackopt.lq.
    """
    game, other, x0 = random_followers_game(21, 3, 2, 6, 1.3)
    models = [{"true": f, "other": o} for f, o in zip(game.followers, other)]
    general = (so.NonlinearGame.from_lq(game) if kind == "nonlinear"
               else so.ConvexGame.from_lq(game))
    lq_play = so.simulate_periodic(game, x0, info, 2, "adaptive", models=models, backend="lq")
    play = so.simulate_periodic(general, x0, info, 2, "adaptive", models=models,
                                backend=backend)
    assert play.status.ok and lq_play.status.ok
    assert play.belief_names == lq_play.belief_names
    assert rel(play.x, lq_play.x) <= FOLLOWERS["general_estimator"]
    assert np.max(np.abs(play.probabilities - lq_play.probabilities)) <= \
        FOLLOWERS["general_estimator"]


def test_joint_mmae_marginals_and_names() -> None:
    a, b, c = (so.QuadraticCost(np.eye(2) * s, 1.0) for s in (1.0, 2.0, 3.0))
    est = so.JointMMAE([{"a": a, "b": b}, {"a": a, "c": c}])
    assert est.names == ("a,a", "a,c", "b,a", "b,c")
    assert est.belief_model == (a, a) and est.belief_names == ("a", "a")
    est.update(np.zeros(2), np.array([[1.0, 0], [2.0, 0], [0.0, 0], [3.0, 0]]))
    assert est.belief == "b,a"
    p = est.probabilities
    np.testing.assert_array_equal(est.marginals(0), [p[0] + p[1], p[2] + p[3]])
    np.testing.assert_array_equal(est.marginals(1), [p[0] + p[2], p[1] + p[3]])
    assert est.settings()["estimator"] == "JointMMAE"
    with pytest.raises(so.GameError, match="one mapping of name -> QuadraticCost per follower"):
        so.JointMMAE({"a": a})  # type: ignore[arg-type]
    with pytest.raises(so.GameError, match=r"models\[1\]\['x'\] must be a QuadraticCost"):
        so.JointMMAE([{"a": a}, {"x": 1}])  # type: ignore[dict-item]


@pytest.mark.parametrize("info", INFOS)
def test_periodic_with_fixed_per_follower_beliefs_is_simulate(info: str) -> None:
    game, wrong, x0 = random_followers_game(*CASES[0])
    belief = [wrong[0], None]
    play = so.simulate_periodic(game, x0, info, 3, belief)
    sim = so.simulate(game, x0, info, [belief] * 3, [0, 3, 6])
    assert rel(play.x, sim.x) <= TWO_DRIVERS["concatenated_rel"]
    assert play.belief_names == ["fixed"] * 3


# --------------------------------------------------------------------------
# The search and its lower bound
# --------------------------------------------------------------------------

@pytest.mark.parametrize("info", INFOS)
def test_search_best_pair_resimulated_and_minimal(info: str) -> None:
    game, wrong, x0 = random_followers_game(*CASES[0])
    models = [{"true": game.followers[j], "wrong": wrong[j]} for j in range(2)]
    tau = 3
    res = search(game, x0, info, tau, "finite", models=models)
    names, beliefs = joint_beliefs(game, models)
    assert len(res.evaluations) == len(beliefs) ** 2
    assert res.certificate.passed and res.status.ok
    assert res.best_cost == min(e.cost for e in res.evaluations)
    options = {"method": "sparse"} if info == "open_loop" else {}
    again = so.simulate_belief_update(game, x0, info, list(res.b1), list(res.b2), tau,
                                      **options)
    tol = TWO_DRIVERS["search_resimulated_rel"]
    assert again.leader_cost == pytest.approx(res.best_cost, rel=tol)
    assert res.belief_names == (names[res.theta1], names[res.theta2])
    truth = so.simulate_belief_update(game, x0, info, None, None, tau, **options)
    assert res.true_cost == pytest.approx(truth.leader_cost, rel=tol)
    assert res.improvement >= 0.0            # the truth pair is among the evaluated ones
    if info == "open_loop":
        assert res.lower_bound is not None
        assert res.lower_bound.value <= res.best_cost * (1 + TWO_DRIVERS["bound_below_rel"])
    assert res.to_dict()["belief_names"] == list(res.belief_names)


def test_search_refuses_continuous_families_with_several_followers() -> None:
    game, _, x0 = random_followers_game(*CASES[0])
    with pytest.raises(so.GameError, match="family must be 'finite' with models"):
        search(game, x0, "open_loop", 2, "diagonal")
    with pytest.raises(so.GameError, match="one finite set of models per follower"):
        search(game, x0, "open_loop", 2, "finite", models=[{"a": game.followers[0]}])


BOUND_CASES = [(21, 3, 2, 6, 0.9), (22, 4, 2, 10, 2.5), (23, 3, 3, 8, 3.5), (24, 3, 2, 30, 1.1),
               (25, 2, 2, 25, 3.5)]


@pytest.mark.parametrize("case", BOUND_CASES)
def test_ol_lower_bound_is_below_every_belief_pair(case: tuple[int, ...]) -> None:
    game, wrong, x0 = random_followers_game(*case)
    rng = np.random.default_rng(case[0])
    T, k = game.horizon, game.n_followers
    for tau in sorted({1, T // 2, T}):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            lb = ol_lower_bound(game, x0, tau)
        scale = max(1.0, abs(lb.value))
        assert lb.resimulated == pytest.approx(lb.value, rel=TWO_DRIVERS["bound_resimulated"],
                                               abs=TWO_DRIVERS["bound_resimulated"] * scale)
        pairs = [(None, None), (list(wrong), None), (list(wrong), list(wrong))]
        pairs += [([wrong[j] if rng.random() < 0.5 else None for j in range(k)],
                   [wrong[j] if rng.random() < 0.5 else None for j in range(k)])
                  for _ in range(3)]
        compared = 0
        for b1, b2 in pairs:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                sim = so.simulate_belief_update(game, x0, "open_loop", b1, b2, tau)
            if not sim.status.ok:
                continue        # an ill-determined play has no cost to compare
            compared += 1
            assert lb.value <= sim.leader_cost + TWO_DRIVERS["bound_below_rel"] * max(
                1.0, abs(sim.leader_cost))
        assert compared > 0


def test_ol_lower_bound_reaches_the_truth_without_update() -> None:
    # tau = T: the bound is the OLSE against the true followers (Prop. 1 for k followers)
    game, _, x0 = random_followers_game(*BOUND_CASES[0])
    lb = ol_lower_bound(game, x0, game.horizon)
    assert lb.value == pytest.approx(so.solve(game, x0).leader_cost,
                                     rel=TWO_DRIVERS["bound_resimulated"])


@pytest.mark.parametrize("info", INFOS)
def test_one_element_sequence_simulates_the_two_player_numbers(info: str) -> None:
    from stackopt.problems import get

    prob = get("appendix_b" if info == "open_loop" else "appendix_c")
    g = prob.game
    seq = so.LQGame(g.A, g.B_leader, [g.B_follower], g.leader, [g.follower], g.horizon)
    two = so.simulate_belief_update(g, prob.x0, info, prob.alternative, None, 2)
    one = so.simulate_belief_update(seq, prob.x0, info, [prob.alternative], None, 2)
    tol = FOLLOWERS["k1_vs_lqcore"]
    assert rel(one.x, two.x) <= tol
    assert one.leader_cost == pytest.approx(two.leader_cost, rel=tol)
    assert isinstance(one.u_follower, list) and rel(one.u_follower[0], two.u_follower) <= tol
    assert one.follower_cost[0] == pytest.approx(two.follower_cost, rel=tol)
