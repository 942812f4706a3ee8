"""The general game definition (stackopt.games.convex): validation, conversion, numeric costs."""

from __future__ import annotations

import sys

import numpy as np
import pytest
from strategies import random_game

import stackopt as so
from stackopt.games.convex import ConvexGame, as_convex
from stackopt.games.player import LinearConstraint, PlayerModel


@pytest.fixture
def lq() -> so.LQGame:
    return random_game(3, 3, 2, 1, 6, 1.2)[0]


def _general_model() -> PlayerModel:
    import casadi as ca

    return PlayerModel(stage_cost=lambda x, uL, uF, t: ca.sumsqr(x) + (1 + t) * ca.sumsqr(uF)
                       + ca.dot(uL, uL) * 0.5,
                       terminal_cost=lambda x: 3 * ca.sumsqr(x))


# -- construction and validation ---------------------------------------------------

def test_from_lq_is_exact_and_converts_back(lq: so.LQGame) -> None:
    game = ConvexGame.from_lq(lq)
    assert (game.n, game.m_leader, game.m_follower, game.horizon) == (3, 2, 1, 6)
    assert game.is_lq and not game.time_varying
    back = game.to_lq()
    np.testing.assert_array_equal(back.A, lq.A)
    assert back.leader is lq.leader and back.follower is lq.follower
    rng = np.random.default_rng(1)
    uL, uF = rng.standard_normal((6, 2)), rng.standard_normal((6, 1))
    x = game.rollout(rng.standard_normal(3), uL, uF)
    for a, b in ((0, 6), (0, 3), (3, 6), (2, 2)):
        assert game.leader_cost(x, uL, uF, a, b) == pytest.approx(lq.leader.segment(x, uL, a, b),
                                                                  rel=1e-14)
        assert game.follower_cost(x, uL, uF, a, b) == pytest.approx(
            lq.follower.segment(x, uF, a, b), rel=1e-14)
    assert game.dynamics_residual(x, uL, uF) < 1e-12


def test_import_stackopt_does_not_import_solvers(lq: so.LQGame) -> None:
    # A quadratic game evaluates its costs in numpy: no casadi needed.
    ConvexGame.from_lq(lq, follower=dict(u_upper=[1.0]))
    code = ("import sys, stackopt, stackopt.games.convex; "
            "assert not {'casadi', 'cvxpy'} & set(sys.modules), sorted(sys.modules)")
    import subprocess

    subprocess.run([sys.executable, "-c", code], check=True)


def test_constrained_game_is_not_lq(lq: so.LQGame) -> None:
    game = ConvexGame.from_lq(lq, follower=dict(u_lower=[-1.0], u_upper=[np.inf]))
    assert game.follower.has_inequalities and game.follower.has_bounds
    assert not game.follower.has_equalities
    assert not game.is_lq
    with pytest.raises(so.GameError, match="to_lq"):
        game.to_lq()


def test_time_varying_shapes_and_remaining(lq: so.LQGame) -> None:
    T = lq.horizon
    A = np.stack([lq.A * (1 + 0.1 * t) for t in range(T)])
    game = ConvexGame(A, lq.B_leader, np.stack([lq.B_follower] * T),
                      PlayerModel.from_quadratic(lq.leader, "leader"),
                      PlayerModel.from_quadratic(lq.follower, "follower"), T)
    assert game.time_varying and not game.is_lq
    np.testing.assert_array_equal(game.A_at(2), A[2])
    np.testing.assert_array_equal(game.B_leader_at(4), lq.B_leader)
    tail = game.remaining(2)
    assert (tail.horizon, tail.time_offset) == (T - 2, 2)
    np.testing.assert_array_equal(tail.A_at(0), A[2])
    assert tail.remaining(1).time_offset == 3
    with pytest.raises(so.GameError, match="start must be in 0..5"):
        game.remaining(T)


@pytest.mark.parametrize(("kwargs", "match"), [
    (dict(A=np.ones((2, 3))), "A must be square"),
    (dict(A=np.full((2, 2), np.nan)), "A has non-finite"),
    (dict(A=np.ones((5, 3, 3))), "A is time-varying with 5 matrices, expected one per step"),
    (dict(B_leader=np.ones((2, 1))), "B_leader has 2 rows, expected n = 3"),
    (dict(B_follower=np.array([[0.0], [np.inf], [1.0]])), "B_follower has non-finite"),
    (dict(horizon=0), "horizon must be an integer >= 1"),
    (dict(horizon=2.5), "horizon must be an integer >= 1"),
    (dict(time_offset=-1), "time_offset must be an integer >= 0"),
    (dict(leader="cost"), "leader must be a PlayerModel"),
])
def test_game_rejects_bad_data(lq: so.LQGame, kwargs: dict, match: str) -> None:
    base = dict(A=lq.A, B_leader=lq.B_leader, B_follower=lq.B_follower,
                leader=PlayerModel.from_quadratic(lq.leader, "leader"),
                follower=PlayerModel.from_quadratic(lq.follower, "follower"),
                horizon=lq.horizon)
    base.update(kwargs)
    with pytest.raises(so.GameError, match=match):
        ConvexGame(**base)


def test_time_varying_nan_names_the_step(lq: so.LQGame) -> None:
    A = np.stack([lq.A] * lq.horizon)
    A[4, 0, 0] = np.nan
    with pytest.raises(so.GameError, match=r"A\[4\] has non-finite"):
        ConvexGame(A, lq.B_leader, lq.B_follower, PlayerModel.from_quadratic(lq.leader, "leader"),
                   PlayerModel.from_quadratic(lq.follower, "follower"), lq.horizon)


@pytest.mark.parametrize(("role", "kwargs", "match"), [
    ("follower", dict(u_lower=[0.0, 0.0]), "follower.u_lower has 2 entries, expected 1"),
    ("leader", dict(u_upper=[1.0]), "leader.u_upper has 1 entries, expected 2"),
    ("follower", dict(u_lower=[np.nan]), "u_lower has NaN"),
    ("follower", dict(u_lower=[np.inf]), r"u_lower has \+inf"),
    ("follower", dict(u_upper=[-np.inf]), "u_upper has -inf"),
    ("follower", dict(u_lower=[2.0], u_upper=[1.0]), r"u_lower\[0\] = 2 > u_upper\[0\] = 1"),
    ("leader", dict(linear_constraints=(LinearConstraint(C_u=[[1.0]], d=[1.0]),)),
     r"leader.linear_constraints\[0\].C_u has shape \(1, 1\), expected \(1, 2\)"),
    ("follower", dict(linear_constraints=(LinearConstraint(C_u=[1.0], d=1.0, C_x=[1.0, 2.0]),)),
     r"follower.linear_constraints\[0\].C_x has shape \(1, 2\), expected \(1, 3\)"),
    ("follower", dict(linear_constraints=("row",)), r"linear_constraints\[0\] must be a Line"),
    ("follower", dict(inequalities=3), "inequalities must be callable"),
])
def test_model_rejects_bad_constraints(lq: so.LQGame, role: str, kwargs: dict,
                                       match: str) -> None:
    with pytest.raises(so.GameError, match=match):
        ConvexGame.from_lq(lq, **{role: kwargs})


def test_linear_constraint_validation() -> None:
    with pytest.raises(so.GameError, match="d has 1 entries, expected 2"):
        LinearConstraint(C_u=np.eye(2), d=[1.0])
    with pytest.raises(so.GameError, match="C_u has non-finite"):
        LinearConstraint(C_u=[[np.nan]], d=[1.0])
    with pytest.raises(so.GameError, match="equality must be a bool"):
        LinearConstraint(C_u=[[1.0]], d=[1.0], equality="yes")  # type: ignore[arg-type]
    con = LinearConstraint(C_u=[[1.0, 0.0]], d=[0.5], C_x=[[0.0, 2.0]])
    x, u = np.array([[1.0, 1.0], [0.0, 0.0]]), np.array([[1.0, 5.0]])
    np.testing.assert_allclose(con.residual(x, u), [[1.0 + 2.0 - 0.5]])


def test_role_mismatch_and_quadratic_needs_role(lq: so.LQGame) -> None:
    leader_model = PlayerModel.from_quadratic(lq.leader, "leader")
    with pytest.raises(so.GameError, match="built for the leader's control"):
        ConvexGame.from_lq(lq).with_follower(leader_model)
    with pytest.raises(so.GameError, match="needs role"):
        PlayerModel(stage_cost=lambda *a: 0, terminal_cost=lambda x: 0, quadratic=lq.leader)
    with pytest.raises(so.GameError, match="unknown constraint argument"):
        PlayerModel.from_quadratic(lq.leader, "leader", bounds=[1])
    with pytest.raises(so.GameError, match="stage_cost must be callable"):
        PlayerModel(stage_cost=1.0, terminal_cost=lambda x: 0)  # type: ignore[arg-type]


def test_beliefs(lq: so.LQGame) -> None:
    game = ConvexGame.from_lq(lq, follower=dict(u_upper=[0.3]))
    assert game.check_belief(None) is game.follower
    cost = so.QuadraticCost(np.eye(3), 2.0)
    belief = game.follower.with_quadratic(cost)
    assert belief.quadratic is cost and belief.u_upper is not None
    assert game.check_belief(belief) is belief
    with pytest.raises(so.GameError, match="belief must be a PlayerModel.*with_quadratic"):
        game.check_belief(cost)  # type: ignore[arg-type]
    bad = PlayerModel.from_quadratic(so.QuadraticCost(np.eye(3), -1.0), "follower")
    with pytest.raises(so.GameError, match="b2.quadratic.R is not positive definite"):
        game.check_belief(bad, "b2")
    with pytest.raises(so.GameError, match="b.quadratic.Q has shape"):
        game.check_belief(PlayerModel.from_quadratic(so.QuadraticCost(1.0, 1.0), "follower"), "b")
    # An LQGame and its QuadraticCost belief convert exactly.
    cgame, model = as_convex(lq, cost)
    assert model.quadratic is cost and cgame.is_lq
    with pytest.raises(so.GameError, match="must be an LQGame or a ConvexGame"):
        as_convex("game")  # type: ignore[arg-type]


def test_segment_bounds(lq: so.LQGame) -> None:
    game = ConvexGame.from_lq(lq)
    x, uL, uF = np.zeros((7, 3)), np.zeros((6, 2)), np.zeros((6, 1))
    with pytest.raises(so.GameError, match="segment bounds"):
        game.leader_cost(x, uL, uF, 4, 2)


@pytest.mark.casadi
def test_general_model_numeric_cost_matches_formula(lq: so.LQGame) -> None:
    model = _general_model()
    game = ConvexGame(lq.A, lq.B_leader, lq.B_follower, model, model, lq.horizon, time_offset=2)
    rng = np.random.default_rng(0)
    uL, uF = rng.standard_normal((6, 2)), rng.standard_normal((6, 1))
    x = game.rollout(rng.standard_normal(3), uL, uF)
    expected = sum(x[t] @ x[t] + (1 + t + 2) * uF[t] @ uF[t] + 0.5 * uL[t] @ uL[t]
                   for t in range(1, 6)) + 3 * x[6] @ x[6]
    assert game.leader_cost(x, uL, uF, 1) == pytest.approx(expected, rel=1e-13)
    # the tail keeps the absolute stage index
    tail = game.remaining(1)
    assert tail.follower_cost(x[1:], uL[1:], uF[1:]) == pytest.approx(expected, rel=1e-13)


@pytest.mark.casadi
def test_general_model_violation() -> None:
    import casadi as ca

    model = PlayerModel(stage_cost=lambda x, uL, uF, t: ca.sumsqr(uF),
                        terminal_cost=lambda x: 0.0, u_upper=[1.0],
                        inequalities=lambda x, u, t: ca.vertcat(x[0] + u[0] - 2.0),
                        equalities=lambda x, u, t: u[0] - t)
    x = np.array([[0.5], [0.0], [0.0]])
    u = np.array([[0.0], [1.5]])
    # bound: 1.5 - 1 = 0.5; inequality at t=0: 0.5 - 2 < 0; equality at t=1: 1.5 - 1 = 0.5,
    # at t=0: 0 - 0 = 0
    assert model.violation(x, u) == pytest.approx(0.5)
    assert model.violation(x, np.array([[0.0], [1.0]])) == pytest.approx(0.0)


def test_constraints_are_stage_constraints_without_terminal_state(lq: so.LQGame) -> None:
    """Rows hold at t = 0..T-1 on (x_t, u_t), x_0 included; x_T is never constrained."""
    row = LinearConstraint(C_u=[[0.0]], C_x=[[1.0, 0.0, 0.0]], d=[1.0])  # x_t[0] <= 1
    model = PlayerModel.from_quadratic(lq.follower, "follower", linear_constraints=(row,))
    T = lq.horizon
    x, u = np.zeros((T + 1, 3)), np.zeros((T, 1))
    x[T, 0] = 5.0  # the terminal state breaks the row: not a constraint
    assert model.violation(x, u) == 0.0
    x[0, 0] = 3.0  # the given x_0 is stage 0: it counts
    assert model.violation(x, u) == pytest.approx(2.0)
    assert row.residual(x, u).shape == (T, 1)


@pytest.mark.casadi
def test_constraint_callables_see_the_stages_only(lq: so.LQGame) -> None:
    import casadi as ca

    seen: list[int] = []

    def g(x: ca.SX, u: ca.SX, t: int) -> ca.SX:
        seen.append(t)
        return u - 10.0

    game = ConvexGame.from_lq(lq, follower=dict(inequalities=g)).remaining(2)
    res = so.solve(game, np.ones(3), backend="casadi")
    assert res.status.ok
    T = game.horizon
    # absolute stage indices 2..T+1 of the tail (time_offset 2): T stages, no x_T call
    assert sorted(set(seen)) == list(range(2, 2 + T))


def test_game_data_is_read_only_copies(lq: so.LQGame) -> None:
    A = np.array(lq.A)
    upper = np.array([2.0])
    game = ConvexGame(A, lq.B_leader, lq.B_follower,
                      PlayerModel.from_quadratic(lq.leader, "leader"),
                      PlayerModel.from_quadratic(lq.follower, "follower", u_upper=upper),
                      lq.horizon)
    A[0, 0] += 1.0  # the caller's array is copied, not shared
    upper[0] = -1.0
    assert game.A[0, 0] == lq.A[0, 0] and game.follower.u_upper[0] == 2.0
    with pytest.raises(ValueError):
        game.A[0, 0] = 0.0
    with pytest.raises(ValueError):
        game.follower.u_upper[0] = 0.0
