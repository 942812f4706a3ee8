"""The shared play-and-check pipeline: every backend graded the same way, never a silent number.

References are independent: the sparse KKT solves of ``tests/reference.py``
(no stackopt numerics), the definitions of the grading rules, and the paper's
semantics of a feedback Stackelberg equilibrium.
"""

from __future__ import annotations

import json
import warnings
from typing import Any

import numpy as np
import pytest
import reference as ref
from hypothesis import given, settings
from hypothesis import strategies as st
from strategies import random_game
from tolerances import PIPELINE

import stackopt as so
from stackopt.games.convex import ConvexGame
from stackopt.games.player import LinearConstraint, PlayerModel
from stackopt.lq.ops import ConditioningWarning
from stackopt.pipeline.grading import grade
from stackopt.residuals import DEFAULT_TOL, GROSS_TOL, relative
from stackopt.result import Status

BACKENDS = ("lq", "casadi", "qp")


def rel_err(a: Any, b: Any) -> float:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


# --------------------------------------------------------------------------
# The grading rules
# --------------------------------------------------------------------------

def test_grade_maps_residuals_to_statuses() -> None:
    tol = 1e-7
    assert grade({"tpbvp": 1e-9, "leader_stationarity": 0.0}, tol) == (Status.OPTIMAL, "")
    status, message = grade({"tpbvp": 1e-9, "follower_stationarity": 3e-6}, tol)
    assert status is Status.OPTIMAL_INACCURATE and "follower_stationarity = 3e-06" in message
    assert grade({"dynamics": 10 * GROSS_TOL}, tol)[0] is Status.SOLVER_ERROR
    assert grade({"leader_feasibility": 10 * GROSS_TOL}, tol)[0] is Status.INFEASIBLE
    assert grade({"follower_feasibility": 10 * GROSS_TOL}, tol)[0] is Status.INFEASIBLE
    # an outcome of the game (the realized play breaking the leader's rows) is reported
    assert grade({"leader_realized_feasibility": 1.0}, tol)[0] is Status.OPTIMAL_INACCURATE
    assert grade({"tpbvp": float("nan")}, tol)[0] is Status.SOLVER_ERROR
    assert grade({"tpbvp": float("inf")}, tol)[0] is Status.SOLVER_ERROR
    # the solver's failure stands; a claimed inaccuracy is lifted when every check holds
    assert grade({"tpbvp": 0.0}, tol, Status.USER_LIMIT)[0] is Status.USER_LIMIT
    assert grade({"tpbvp": 0.0}, tol, Status.OPTIMAL_INACCURATE)[0] is Status.OPTIMAL


def test_relative_residual_is_scale_free() -> None:
    e, a, b = np.array([1e-12, -2e-12]), np.array([3.0, 1.0]), np.array([-4.0])
    r = relative(e, a, b)
    assert r == pytest.approx(2e-12 / 4.0)
    assert relative(1e6 * e, 1e6 * a, 1e6 * b) == pytest.approx(r)
    assert relative(np.zeros(0), a) == 0.0
    assert relative(np.zeros(3), np.zeros(3)) == 0.0  # an exactly zero play
    assert relative(np.array([np.nan]), a) == float("inf")


# --------------------------------------------------------------------------
# Unstable games: every backend matches an independent stable solve, or says not optimal
# --------------------------------------------------------------------------

UNSTABLE = [(0, 1, 40, 3.0), (1, 2, 20, 2.0), (2, 3, 120, 3.5), (3, 2, 300, 3.5),
            (4, 3, 300, 1.5), (5, 1, 300, 2.5)]


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), T=st.integers(1, 25), costate=st.booleans(),
       bad=st.sampled_from([None, np.nan, np.inf]))
def test_the_fused_play_check_is_the_separate_equations(seed: int, T: int, costate: bool,
                                                         bad: float | None) -> None:
    """PlayCheck's one product gives the residuals of the separate functions and the costs.

    On arbitrary (non-solution) plays, so that every residual is O(1) and each
    error and term is exercised; the second path is the separate residual
    functions and the cost methods (no shared product).  A non-finite entry
    never passes a check.
    """
    from stackopt.residuals.lq import PlayCheck, dynamics_residual, follower_open_loop_residuals

    rng = np.random.default_rng(seed)
    game, _, _ = random_game(seed, int(rng.integers(1, 5)), int(rng.integers(1, 3)),
                             int(rng.integers(1, 3)), T, float(rng.uniform(0.5, 3.5)))
    x = rng.standard_normal((T + 1, game.n))
    uL = rng.standard_normal((T, game.m_leader))
    uF = rng.standard_normal((T, game.m_follower))
    p = rng.standard_normal((T + 1, game.n))
    if bad is not None:
        used = [x, uL, uF] + ([p[1:]] if costate else [])   # p_0 is not part of the check
        used[int(rng.integers(len(used)))].flat[0] = bad
    with np.errstate(all="ignore"):
        fused, costs = PlayCheck(game, costate)(x, uL, uF, p if costate else None)
        separate = {"dynamics": dynamics_residual(game.A, game.B_leader, game.B_follower, x,
                                                  uL, uF)}
        if costate:
            separate.update(follower_open_loop_residuals(game.A, game.B_follower,
                                                         game.follower, x, uF, p))
        expected = (game.leader_cost(x, uL, uF), game.follower_cost(x, uL, uF))
    assert fused.keys() == separate.keys()
    if bad is not None:
        # never a pass: what the separate equations find non-finite is infinite here
        # too, and the rest is either the same number or (conservatively) infinite
        assert any(value == np.inf for value in fused.values())
        for key, value in separate.items():
            assert fused[key] == np.inf or (np.isfinite(value) and fused[key] == pytest.approx(
                value, rel=PIPELINE["fused_check"])), key
        return
    for key, value in separate.items():
        assert fused[key] == pytest.approx(value, rel=PIPELINE["fused_check"]), key
    assert costs == pytest.approx(expected, rel=PIPELINE["fused_check"])


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), T=st.integers(1, 25),
       bad=st.sampled_from([None, np.nan, np.inf]))
def test_the_one_pass_feedback_check_is_the_textbook_equations(seed: int, T: int,
                                                               bad: float | None) -> None:
    """feedback_residuals gives relative() of the FB equations as written in the paper.

    On arbitrary (non-solution, non-symmetric) gains and values, so that every
    residual is O(1): the second path forms :math:`E_t = I - B^F K^F_t`,
    :math:`W_t = (E_t B^L)^\top V^L_{t+1} E_t` and the closed loops literally
    and scales each equation with relative() (no shared buffer, no reordered
    products).  A non-finite entry never passes.
    """
    from stackopt.residuals.lq import feedback_residuals

    rng = np.random.default_rng(seed)
    game, belief, _ = random_game(seed, int(rng.integers(1, 5)), int(rng.integers(1, 3)),
                                  int(rng.integers(1, 3)), T, float(rng.uniform(0.5, 3.5)))
    A, BL, BF, L, n = game.A, game.B_leader, game.B_follower, game.leader, game.n
    KL = rng.standard_normal((T, game.m_leader, n))
    K_believed, K_played = (rng.standard_normal((T, game.m_follower, n)) for _ in range(2))
    VL, VF = (rng.standard_normal((T + 1, n, n)) for _ in range(2))
    if bad is not None:
        arrays = [KL, K_believed, K_played, VL, VF]
        arrays[int(rng.integers(len(arrays)))].flat[int(rng.integers(T * n))] = bad

    def closed(K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pre = np.stack([A - BL @ KL[t] for t in range(T)])
        return np.stack([(np.eye(n) - BF @ K[t]) @ pre[t] for t in range(T)]), K @ pre

    def value(V: np.ndarray, cost: so.QuadraticCost, P: np.ndarray, G: np.ndarray) -> float:
        PVP = np.stack([P[t].T @ V[t + 1] @ P[t] for t in range(T)])
        GRG = np.stack([G[t].T @ cost.R @ G[t] for t in range(T)])
        return relative((V[:-1] - cost.Q - PVP - GRG, V[-1] - cost.Q_terminal),
                        V, cost.Q, PVP, GRG)

    with np.errstate(all="ignore"):
        P_believed, _ = closed(K_believed)
        P, U = closed(K_played)
        E = [np.eye(n) - BF @ K_believed[t] for t in range(T)]
        W = np.stack([(E[t] @ BL).T @ VL[t + 1] @ E[t] for t in range(T)])
        lhs, WA = (W @ BL + L.R) @ KL, W @ A
        BtV = np.stack([BF.T @ VF[t + 1] for t in range(T)])
        MK = (belief.R + BtV @ BF) @ K_played
        expected = {"leader_stationarity": relative(lhs - WA, lhs, WA),
                    "leader_value": value(VL, L, P_believed, KL),
                    "follower_stationarity": relative(MK - BtV, MK, BtV),
                    "follower_value": value(VF, belief, P, U)}
        got = feedback_residuals(game, KL, leader=(K_believed, VL, P_believed),
                                 follower=(belief, K_played, VF, (P, U)))
    assert got.keys() == expected.keys()
    if bad is not None:
        assert any(value == np.inf for value in got.values())
    for key, value in expected.items():
        assert got[key] == np.inf if not np.isfinite(value) else got[key] == pytest.approx(
            value, rel=PIPELINE["fused_check"]), key


@pytest.mark.casadi
@pytest.mark.qp
@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize(("seed", "n", "T", "radius"), UNSTABLE)
@pytest.mark.parametrize("with_belief", [False, True])
def test_unstable_games_match_the_reference_or_are_flagged(backend: str, seed: int, n: int,
                                                           T: int, radius: float,
                                                           with_belief: bool) -> None:
    game, belief, x0 = random_game(seed, n, 1, 1, T, radius)
    b = belief if with_belief else None
    expected = ref.realized_leader_cost(game, b, x0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = so.solve(game, x0, backend=backend, belief=b)
    if res.status is Status.OPTIMAL:
        assert abs(res.leader_cost - expected) <= PIPELINE["optimal_vs_reference"] * abs(expected)
        x, uF = ref.follower_response(game, game.follower, res.u_leader, x0)
        assert rel_err(res.u_follower, uF) <= PIPELINE["optimal_vs_reference"]
    else:
        assert not np.isfinite(res.leader_cost) or res.status is Status.OPTIMAL_INACCURATE


@settings(max_examples=25)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 4), T=st.integers(1, 300),
       radius=st.floats(0.3, 3.5), with_belief=st.booleans(), info=st.sampled_from(
           ["open_loop", "feedback"]))
def test_lq_backend_on_random_unstable_games(seed: int, n: int, T: int, radius: float,
                                             with_belief: bool, info: str) -> None:
    game, belief, x0 = random_game(seed, n, 1, 1, T, radius)
    b = belief if with_belief else None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = so.solve(game, x0, info=info, belief=b)
    if res.status is not Status.OPTIMAL:
        return
    if info == "open_loop":
        expected = ref.realized_leader_cost(game, b, x0)
        assert abs(res.leader_cost - expected) <= PIPELINE["optimal_vs_reference"] * abs(expected)
    else:  # the reported play is the closed-loop play of the reported gains
        x = np.empty_like(res.x)
        x[0] = x0
        for t in range(T):
            pre = game.A @ x[t] - game.B_leader @ res.K_leader[t] @ x[t]
            x[t + 1] = pre - game.B_follower @ res.K_follower[t] @ pre
        assert rel_err(res.x, x) <= PIPELINE["optimal_vs_reference"]


def test_the_batch_formula_is_flagged_where_it_drifts() -> None:
    game = so.LQGame(A=3.0, B_leader=1.0, B_follower=0.5, leader=so.QuadraticCost(1, 1),
                     follower=so.QuadraticCost(2, 1), horizon=20)
    with pytest.warns(so.InaccurateSolutionWarning, match="leader_plan"):
        res = so.solve(game, [1.0], method="batch")
    assert res.status is not Status.OPTIMAL
    stable = so.solve(game, [1.0])
    assert stable.status is Status.OPTIMAL
    assert stable.leader_cost == pytest.approx(ref.realized_leader_cost(game, None,
                                                                        np.array([1.0])),
                                               rel=PIPELINE["optimal_vs_reference"])


@pytest.mark.qp
@pytest.mark.casadi
@pytest.mark.parametrize("backend", BACKENDS)
def test_overflowing_initial_state_is_never_optimal(backend: str) -> None:
    game = so.LQGame(A=[[1.0, 1.0], [0.0, 1.0]], B_leader=[0.5, 1.0], B_follower=[0.0, 1.0],
                     leader=so.QuadraticCost(np.eye(2), 1.0),
                     follower=so.QuadraticCost([[2, 0], [0, 0]], 0.5), horizon=20)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = so.solve(game, [1e300, 0.0], backend=backend)
    assert not res.status.ok and np.isnan(res.leader_cost)


# --------------------------------------------------------------------------
# Constraints, non-unique and non-convex followers (convex games)
# --------------------------------------------------------------------------

def _zero(x: Any) -> float:
    return 0.0


@pytest.mark.casadi
def test_reported_play_satisfies_the_leader_constraint() -> None:
    """The follower's free uF[1] at t = 0 sets x_1; the leader needs x_1 <= 0.2."""
    inf = np.inf
    leader = PlayerModel(lambda x, uL, uF, t: uL[0] ** 2 - uF[1], _zero,
                         linear_constraints=[LinearConstraint(C_u=[[0.0]], d=[0.2],
                                                              C_x=[[1.0]])])
    follower = PlayerModel(
        lambda x, uL, uF, t: (uF[0] - uL[0]) ** 2 + (uF[1] ** 2 if t == 1 else 0.0), _zero,
        u_lower=[-inf, 0.0], u_upper=[inf, 1.0])
    game = ConvexGame([[0.0]], [[0.0]], [[0.0, 1.0]], leader, follower, 2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = so.solve(game, [0.0], backend="casadi", check_convexity=False)
    assert res.status.ok
    assert res.x[1, 0] <= 0.2 + 1e-7  # the row the leader planned on holds on the play
    # the reported leader cost is the cost of the reported play
    assert res.leader_cost == pytest.approx(game.leader_cost(res.x, res.u_leader,
                                                             res.u_follower), rel=1e-12)
    # the best the leader can do: x_1 = 0.2 (uF[1] = 0.2 at t = 0), 0 at t = 1; the
    # Scholtes relaxation (last eps 1e-8) leaves uF[1] at t = 1 near sqrt(eps), a
    # tolerance-optimal response (follower_optimality_gap <= tol)
    assert res.leader_cost == pytest.approx(-0.2, abs=1e-3)
    assert res.residuals["follower_optimality_gap"] <= res.tol


@pytest.mark.casadi
def test_non_unique_follower_plays_the_planned_response() -> None:
    """Optimistic convention: the follower is indifferent in uF[1]; the leader's pick is played."""
    inf = np.inf
    leader = PlayerModel(lambda x, uL, uF, t: uL[0] ** 2 - uF[1], _zero)
    follower = PlayerModel(lambda x, uL, uF, t: (uF[0] - uL[0]) ** 2, _zero,
                           u_lower=[-inf, 0.0], u_upper=[inf, 1.0])
    game = ConvexGame([[1.0]], [[0.0]], [[0.0, 0.0]], leader, follower, 1)
    with pytest.warns(so.InaccurateSolutionWarning, match="not unique"):
        res = so.solve(game, [0.0], backend="casadi", check_convexity=False)
    assert res.status is Status.OPTIMAL
    assert res.follower_unique is False
    assert res.leader_cost == pytest.approx(-1.0, abs=1e-7)  # planned: uL = 0, uF[1] = 1
    assert res.u_follower[0, 1] == pytest.approx(1.0, abs=1e-7)


@pytest.mark.casadi
def test_locally_convex_but_non_convex_follower_is_not_optimal() -> None:
    """-cos(3u) + 0.5u + 0.02u^2 is convex near a local minimum only: never optimal."""
    import casadi as ca

    leader = PlayerModel(lambda x, uL, uF, t: uL[0] ** 2 + (x[0] - uF[0]) ** 2, _zero)
    follower = PlayerModel(
        lambda x, uL, uF, t: -ca.cos(3 * uF[0]) + 0.5 * uF[0] + 0.02 * uF[0] ** 2, _zero)
    game = ConvexGame([[1.0]], [[1.0]], [[1.0]], leader, follower, 2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            res = so.solve(game, [0.0], backend="casadi")
        except so.GameError as exc:  # refused up front is fine too
            assert "convex" in str(exc)
            return
    assert res.status is not Status.OPTIMAL


# --------------------------------------------------------------------------
# Feedback: an independent check of the FSE leader gains
# --------------------------------------------------------------------------

@settings(max_examples=20)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 3), T=st.integers(1, 8),
       radius=st.floats(0.3, 2.0))
def test_no_perturbation_of_an_fse_leader_gain_lowers_its_cost_to_go(seed: int, n: int,
                                                                    T: int,
                                                                    radius: float) -> None:
    """At each t, K^L_t minimizes the leader's cost-to-go given the later equilibrium play.

    The cost-to-go is simulated here from random states (the follower plays its FSE
    gain, which depends only on the future), with one stage's gain perturbed.
    """
    game, _, _ = random_game(seed, n, 1, 1, T, radius)
    res = so.solve(game, np.ones(n), info="feedback")
    assert res.status is Status.OPTIMAL
    KL, KF = res.K_leader, res.K_follower
    rng = np.random.default_rng(seed % 1000)

    def cost_to_go(t: int, x: np.ndarray, gains: np.ndarray) -> float:
        total = 0.0
        for s in range(t, T):
            u = -gains[s] @ x
            pre = game.A @ x + game.B_leader @ u
            total += float(x @ game.leader.Q @ x + u @ game.leader.R @ u)
            x = pre - game.B_follower @ KF[s] @ pre
        return total + float(x @ game.leader.Q_terminal @ x)

    for t in range(T):
        x = rng.standard_normal(n)
        base = cost_to_go(t, x, KL)
        for _ in range(4):
            bumped = KL.copy()
            bumped[t] += 1e-3 * rng.standard_normal(KL[t].shape)
            assert cost_to_go(t, x, bumped) >= base * (1 - PIPELINE["fse_perturbation_rel"])


# --------------------------------------------------------------------------
# solve(): backend choice, options, results
# --------------------------------------------------------------------------

def _lq() -> tuple[so.LQGame, np.ndarray]:
    game, _, x0 = random_game(7, 2, 1, 1, 10, 1.2)
    return game, x0


@pytest.mark.casadi
def test_backend_none_picks_the_first_backend_that_accepts_the_game() -> None:
    game, x0 = _lq()
    assert so.solve(game, x0).stats.backend == "lq"
    assert so.solve(game, x0, info="feedback").stats.backend == "lq"
    limited = game.to_convex(leader=dict(u_lower=[-0.1], u_upper=[0.1]))
    assert so.solve(limited, x0).stats.backend == "casadi"
    assert so.solve(limited, x0, info="feedback").stats.backend == "ilq"
    with pytest.raises(so.GameError, match="no installed backend can solve"):
        so.solve(object(), x0, info="feedback")


@pytest.mark.casadi
@pytest.mark.qp
@pytest.mark.parametrize("backend", BACKENDS)
def test_unknown_option_names_the_backends_options(backend: str) -> None:
    game, x0 = _lq()
    with pytest.raises(so.GameError, match=rf"unknown option.*'nosuch'.*'{backend}'.*tol, "
                                           r"max_iter, verbose, warm_start"):
        so.solve(game, x0, backend=backend, nosuch=1)


@pytest.mark.casadi
@pytest.mark.qp
@pytest.mark.parametrize("backend", BACKENDS)
def test_common_options_are_accepted_by_every_backend(backend: str,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    game, x0 = _lq()
    first = so.solve(game, x0, backend=backend)
    again = so.solve(game, x0, backend=backend, tol=1e-6, max_iter=500, warm_start=first,
                     verbose=True)
    assert again.status is Status.OPTIMAL and again.tol == 1e-6
    assert "status          optimal" in capsys.readouterr().out
    assert rel_err(again.u_leader, first.u_leader) <= 1e-6
    for bad in (0.0, 1.0, -1e-3, float("nan"), "1e-6", True):
        with pytest.raises(so.GameError, match="tol"):
            so.solve(game, x0, backend=backend, tol=bad)
    other, _, _ = random_game(8, 3, 1, 1, 10, 1.2)
    with pytest.raises(so.GameError, match="warm_start"):
        so.solve(game, x0, backend=backend, warm_start=so.solve(other, np.ones(3)))
    with pytest.raises(so.GameError, match="warm_start"):
        so.solve(game, x0, backend=backend, warm_start="previous")


def test_result_to_dict_is_json_and_summary_reads() -> None:
    game, x0 = _lq()
    for info in ("open_loop", "feedback"):
        res = so.solve(game, x0, info=info)
        data = json.loads(json.dumps(res.to_dict()))
        assert data["status"] == "optimal" and data["info"] == info
        assert np.allclose(data["u_leader"], res.u_leader)
        assert data["leader_cost"] == pytest.approx(res.leader_cost)
        assert set(data["residuals"]) == set(res.residuals)
        text = res.summary()
        assert "optimal" in text and f"{res.leader_cost:.10g}" in text
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        failed = so.solve(game, 1e300 * x0)
    data = json.loads(json.dumps(failed.to_dict()))  # NaN becomes null, still JSON
    assert data["status"] == "solver_error" and data["leader_cost"] is None


def test_warnings_form_a_hierarchy() -> None:
    assert issubclass(so.InaccurateSolutionWarning, so.StackoptWarning)
    assert issubclass(so.StackoptWarning, UserWarning)
    assert issubclass(ConditioningWarning, UserWarning)
    game, x0 = _lq()
    with pytest.warns(so.InaccurateSolutionWarning) as record:
        so.solve(game, 1e300 * x0)
    assert record[0].filename == __file__  # the warning points at the user's call


def test_default_tolerance_is_documented() -> None:
    game, x0 = _lq()
    assert so.solve(game, x0).tol == DEFAULT_TOL


@settings(max_examples=15)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 4), T=st.integers(1, 30),
       radius=st.floats(0.3, 3.5), with_belief=st.booleans())
def test_feedback_policies_are_the_gains_anywhere(seed: int, n: int, T: int, radius: float,
                                                  with_belief: bool) -> None:
    game, belief, x0 = random_game(seed, n, 1, 1, T, radius)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = so.solve(game, x0, info="feedback", belief=belief if with_belief else None)
    if not res.status.ok:
        return
    rng = np.random.default_rng(seed % 1000)
    for t in range(T):
        x, u = rng.standard_normal(n), rng.standard_normal(1)
        np.testing.assert_allclose(res.leader_policy(t, x), -res.K_leader[t] @ x, rtol=0,
                                   atol=0)
        expected = -res.K_follower[t] @ (game.A @ x + game.B_leader @ u)
        np.testing.assert_allclose(res.follower_policy(t, x, u), expected, rtol=1e-14,
                                   atol=1e-14 * max(1.0, float(np.max(np.abs(expected)))))
    # the policies replay the reported trajectory
    for t in range(T):
        assert np.allclose(res.leader_policy(t, res.x[t]), res.u_leader[t], rtol=1e-10,
                           atol=1e-12 * max(1.0, float(np.max(np.abs(res.x)))))


def test_policies_need_a_feedback_result_and_a_valid_stage() -> None:
    game, x0 = _lq()
    ol = so.solve(game, x0)
    with pytest.raises(so.GameError, match="feedback result"):
        ol.leader_policy(0, x0)
    fb = so.solve(game, x0, info="feedback")
    for bad in (-1, game.horizon, 1.5, True):
        with pytest.raises(so.GameError, match="t must be an integer stage"):
            fb.leader_policy(bad, x0)
    with pytest.raises(so.GameError, match="x has 1 entries, expected 2"):
        fb.follower_policy(0, [1.0], [0.0])
    tail = fb.tail(3)
    np.testing.assert_array_equal(tail.leader_policy(0, x0), fb.leader_policy(3, x0))


@pytest.mark.casadi
@pytest.mark.qp
@pytest.mark.parametrize("scale", [(1e120, 1.0), (1.0, 1e140), (1e149, 1e149), (1e60, 1e60),
                                   (1e-200, 1.0), (1.0, 1e-150)])
def test_extreme_but_valid_data_gives_a_status_never_a_traceback(scale: tuple) -> None:
    a, b = scale
    game = so.LQGame(A=[[a, 0.0], [0.0, 1.0]], B_leader=[b, 1.0], B_follower=[0.0, 1.0],
                     leader=so.QuadraticCost(np.eye(2), 1.0),
                     follower=so.QuadraticCost(np.eye(2), 1.0), horizon=10)
    for backend, info in (("lq", "open_loop"), ("lq", "feedback"), ("casadi", "open_loop"),
                          ("qp", "open_loop")):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = so.solve(game, [1.0, 1.0], backend=backend, info=info)
        assert isinstance(res.status, Status)
        if res.status.ok:
            assert np.isfinite(res.leader_cost)
            assert res.leader_cost == pytest.approx(
                game.leader_cost(res.x, res.u_leader, res.u_follower), rel=1e-12)
        else:
            assert np.isnan(res.leader_cost)


@pytest.mark.casadi
def test_a_converged_point_ipopt_stopped_at_is_kept_when_its_checks_hold(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """IPOPT's "search direction too small" at a solved point: graded on the residuals."""
    from stackopt.backends import get_backend
    from stackopt.backends.casadi.solver import STATUS_MAP
    from stackopt.games.convex import as_convex

    for code in ("Search_Direction_Becomes_Too_Small", "Solved_To_Acceptable_Level",
                 "Restoration_Failed", "Error_In_Step_Computation", "Invalid_Number_Detected",
                 "Not_Enough_Degrees_Of_Freedom", "Infeasible_Problem_Detected"):
        assert code in STATUS_MAP
    game, _, x0 = random_game(11, 2, 1, 1, 8, 1.3)
    free = so.solve(game, x0)
    bound = 0.5 * float(np.max(np.abs(free.u_follower)))
    limited = game.to_convex(follower=dict(u_lower=[-bound], u_upper=[bound]))
    backend = get_backend("casadi")
    reference = so.solve(limited, x0, backend=backend)
    assert reference.status is Status.OPTIMAL
    prob, _ = backend.leader_problem(*as_convex(limited))

    class TooSmall:
        def __init__(self, real: Any) -> None:
            self.real = real

        def __call__(self, **kwargs: Any) -> Any:
            return self.real(**kwargs)

        def stats(self) -> dict[str, Any]:
            return dict(self.real.stats(), return_status="Search_Direction_Becomes_Too_Small")

    monkeypatch.setattr(prob, "solver", TooSmall(prob.solver))
    monkeypatch.setattr(prob, "warm_solver", TooSmall(prob.warm_solver))
    monkeypatch.setattr(prob, "adaptive_solver", TooSmall(prob.adaptive_solver))
    res = so.solve(limited, x0, backend=backend)
    assert res.status is Status.OPTIMAL  # the point passes every check: kept, not thrown away
    assert "Search_Direction_Becomes_Too_Small" in res.stats.raw_status
    assert res.leader_cost == pytest.approx(reference.leader_cost, rel=1e-12)
