"""Property tests of the closed-form LQ backend on random games (unstable A included)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from strategies import games, random_game
from tolerances import LQ

import stackopt as so
from stackopt.lq import tpbvp as lqtpbvp
from stackopt.lq.fse import fse_gains
from stackopt.lq.olse import olse_maps
from stackopt.lq.ops import ConditioningWarning
from stackopt.lq.response import (
    follower_response_map,
    nash_open_loop,
)
from stackopt.lq.rollout import follower_gradient, rollout

PROPS = settings(max_examples=60, deadline=None)


def rel_err(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


def perturbation_directions(rng: np.random.Generator, shape: tuple[int, ...]) -> list:
    """Both signs of random directions and of every coordinate direction."""
    dirs = [rng.standard_normal(shape) for _ in range(4)]
    for i in range(int(np.prod(shape))):
        e = np.zeros(int(np.prod(shape)))
        e[i] = 1.0
        dirs.append(e.reshape(shape))
    return [s * d for d in dirs for s in (1.0, -1.0)]


@PROPS
@given(games())
def test_follower_br_is_stationary_and_minimal(case: tuple) -> None:
    game, _, x0 = case
    rng = np.random.default_rng(0)
    uL = rng.standard_normal((game.horizon, game.m_leader))
    args = (game.A, game.B_leader, game.B_follower)
    uF = nash_open_loop(game.A, game.B_leader, (game.B_follower,), (game.follower,),
                        uL, x0).u_stacked
    x = rollout(*args, x0, uL, uF)
    grad = follower_gradient(game.A, game.B_follower, game.follower, x, uF)
    J = game.follower.total(x, uF)
    scale = max(1.0, np.max(np.abs(uF))) * max(1.0, J)
    assert np.max(np.abs(grad)) <= LQ["stationarity_rel"] * scale
    for d in perturbation_directions(rng, uF.shape):
        for h in (1e-3, 1e-1):
            up = uF + h * d
            assert game.follower.total(rollout(*args, x0, uL, up), up) >= J * (1 - 1e-12)


@PROPS
@given(games())
def test_follower_br_matches_paper_affine_map(case: tuple) -> None:
    # Second code path: the batch map b(u) = G^ u + H^ x0 of the paper (stable-ish games).
    game, _, x0 = case
    uL = np.random.default_rng(1).standard_normal((game.horizon, game.m_leader))
    args = (game.A, game.B_leader, game.B_follower, game.follower)
    G_hat, H_hat = follower_response_map(*args, game.horizon)
    batch = (G_hat @ uL.ravel() + H_hat @ x0).reshape(game.horizon, -1)
    play = nash_open_loop(game.A, game.B_leader, (game.B_follower,), (game.follower,), uL, x0)
    np.testing.assert_allclose(play.u_stacked, batch,
                               rtol=1e-6, atol=1e-8 * max(1.0, np.max(np.abs(batch))))


@PROPS
@given(games())
def test_olse_not_improved_by_any_perturbation(case: tuple) -> None:
    """The OLSE under b: no perturbation of u^L lowers J^L when the follower responds as b."""
    game, belief, x0 = case
    args = (game.A, game.B_leader, game.B_follower)
    uL = np.einsum("tmn,n->tm", olse_maps(game, belief).L, x0)

    def leader_cost(u: np.ndarray) -> float:
        uF = nash_open_loop(game.A, game.B_leader, (game.B_follower,), (belief,),
                            u, x0).u_stacked
        return game.leader.total(rollout(*args, x0, u, uF), u)

    J = leader_cost(uL)
    rng = np.random.default_rng(2)
    for d in perturbation_directions(rng, uL.shape):
        for h in (1e-4, 1e-2, 1.0):
            assert leader_cost(uL + h * d * max(1.0, np.max(np.abs(uL)))) >= J * (1 - 1e-11)


@PROPS
@given(games(max_radius=1.5))
def test_recursion_equals_sparse_solve(case: tuple) -> None:
    game, belief, _ = case
    rec = olse_maps(game, belief, method="recursion")
    sparse = olse_maps(game, belief, method="sparse")
    assert rec.method == "recursion"
    assert rel_err(rec.L, sparse.L) <= LQ["recursion_vs_sparse"]
    assert rel_err(rec.F, sparse.F) <= LQ["recursion_vs_sparse"]


@PROPS
@given(games(max_n=4, max_T=10, max_radius=0.95))
def test_batch_formula_agrees_on_stable_games(case: tuple) -> None:
    game, belief, _ = case
    rec = olse_maps(game, belief)
    batch = olse_maps(game, belief, method="batch")
    assert rel_err(batch.L, rec.L) <= LQ["batch_vs_recursion"]


@settings(max_examples=30, deadline=None)
@given(games())
def test_simulate_with_single_belief_equals_solve(case: tuple) -> None:
    game, belief, x0 = case
    for info in ("open_loop", "feedback"):
        ref = so.solve(game, x0, info=info, belief=belief)
        sim = so.simulate(game, x0, info, [belief], [0])
        np.testing.assert_array_equal(sim.x, ref.x)
        np.testing.assert_array_equal(sim.u_follower, ref.u_follower)
        assert sim.leader_cost == pytest.approx(ref.leader_cost, rel=1e-13)
        assert sim.segment_costs.shape == (1,)


@settings(max_examples=30, deadline=None)
@given(games())
def test_fse_is_time_consistent(case: tuple) -> None:
    """Re-solving the FSE at any t from x_t reproduces the tail gains."""
    game, belief, x0 = case
    full = so.solve(game, x0, info="feedback", belief=belief)
    for t in range(game.horizon):
        KL, _ = fse_gains(game.remaining(t), belief)
        np.testing.assert_allclose(KL, full.K_leader[t:], rtol=1e-12, atol=1e-14)
    times = list(range(0, game.horizon, 2))
    sim = so.simulate(game, x0, "feedback", [belief] * len(times), times)
    assert sim.leader_cost == pytest.approx(full.leader_cost, rel=1e-10)
    assert sim.segment_costs.sum() == pytest.approx(sim.leader_cost, rel=1e-13)


@settings(max_examples=30, deadline=None)
@given(games(max_n=4, max_T=10))
def test_feedback_br_is_optimal_among_all_follower_sequences(case: tuple) -> None:
    """Independent check: the follower's open-loop optimum against the leader's law.

    With the leader's feedback law fixed, the follower's problem from x0 is an
    LQ problem in its control sequence; its least-squares optimum (dense, built
    here) must equal what the FB best-response gains play.
    """
    game, belief, x0 = case
    res = so.solve(game, x0, info="feedback", belief=belief)
    T, n, mF = game.horizon, game.n, game.m_follower
    Acl = [game.A - game.B_leader @ K for K in res.K_leader]
    # x_t = Phi_t x0 + sum_s Gam_{t,s} u_s with the closed-loop leader.
    Phi = [np.eye(n)]
    Gam = [np.zeros((n, mF * T))]
    for t in range(T):
        Phi.append(Acl[t] @ Phi[t])
        g = Acl[t] @ Gam[t]
        g[:, t * mF:(t + 1) * mF] += game.B_follower
        Gam.append(g)
    F = game.follower
    H = np.kron(np.eye(T), F.R)
    b = np.zeros(mF * T)
    for t in range(T + 1):
        Q = F.Q_terminal if t == T else F.Q
        H += Gam[t].T @ Q @ Gam[t]
        b += Gam[t].T @ Q @ Phi[t] @ x0
    u_opt = -np.linalg.solve(H, b).reshape(T, mF)

    def follower_cost(u: np.ndarray) -> float:  # the follower's J^F against the leader's law
        x = np.empty((T + 1, n))
        x[0] = x0
        for t in range(T):
            x[t + 1] = Acl[t] @ x[t] + game.B_follower @ u[t]
        return F.total(x, u)

    # Optimality is the claim: no sequence (the dense optimum included) does better.
    J_lib, J_ref = follower_cost(res.u_follower), follower_cost(u_opt)
    assert J_lib <= J_ref + 1e-9 * max(1.0, abs(J_ref))
    # The controls themselves are compared where the dense reference is well
    # conditioned (the closed-loop leader can make cond(H) reach 1e13).
    if np.linalg.cond(H) < 1e8:
        np.testing.assert_allclose(res.u_follower, u_opt, rtol=1e-6,
                                   atol=1e-7 * max(1.0, np.max(np.abs(u_opt))))


def test_recursion_falls_back_to_sparse_with_warning(monkeypatch: pytest.MonkeyPatch) -> None:
    game, belief, x0 = random_game(7, 4, 2, 1, 12, 1.3)
    expected = olse_maps(game, belief, method="sparse")
    monkeypatch.setattr(lqtpbvp, "RECURSION_RTOL", 0.0)  # every residual now "fails" the check
    with pytest.warns(ConditioningWarning, match="falling back to the sparse solve"):
        maps = olse_maps(game, belief)
    assert maps.method == "sparse"
    np.testing.assert_array_equal(maps.L, expected.L)


def test_unstable_long_horizon_recursion_needs_no_fallback() -> None:
    game, belief, x0 = random_game(3, 6, 2, 2, 15, 1.4)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ConditioningWarning)
        res = so.solve(game, x0, belief=belief)
    assert res.status is so.Status.OPTIMAL
    assert res.residuals["tpbvp"] < 1e-12


@pytest.mark.parametrize("a, T", [(1.5, 120), (3.0, 60), (50.0, 200)])
def test_strongly_unstable_open_loop_is_accurate(a: float, T: int) -> None:
    """|A|^T up to 1e340: the realized play must stay accurate (closed-loop states).

    Independent checks: the sparse solve of the TPBVP, and optimality against the
    plan u^L = 0 (the follower best-responding to it in its own closed-loop form).
    """
    game = so.LQGame(a, 1.0, 0.5, so.QuadraticCost(1.0, 1.0), so.QuadraticCost(2.0, 1.0), T)
    res = so.solve(game, [1.0])
    sparse = so.solve(game, [1.0], method="sparse")
    assert res.status is so.Status.OPTIMAL and sparse.status is so.Status.OPTIMAL
    assert max(res.residuals.values()) < 1e-10
    np.testing.assert_allclose(res.u_leader, sparse.u_leader, rtol=1e-9, atol=1e-12)
    idle = np.zeros((T, 1))
    play = nash_open_loop(game.A, game.B_leader, (game.B_follower,), (game.follower,),
                          idle, np.array([1.0]))
    assert res.leader_cost <= game.leader.total(play.x, idle) * (1 + 1e-12)


def test_overflow_gives_solver_error_not_numbers() -> None:
    game = so.LQGame(1.0, 1.0, 1.0, so.QuadraticCost(1.0, 1.0), so.QuadraticCost(1.0, 1.0), 3)
    for info in ("open_loop", "feedback"):
        with pytest.warns(so.InaccurateSolutionWarning, match="solver_error"):
            res = so.solve(game, [1e200], info=info)
        assert res.status is so.Status.SOLVER_ERROR
        assert np.isnan(res.leader_cost) and np.all(np.isnan(res.x))
