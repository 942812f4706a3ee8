"""The LQ core's batched and time-varying recursions against single games and lqreference.

Expected values come from another path each time: the single-game call of the
same function (batched vs unbatched), the constant-matrix call (time-varying
vs time-invariant), or :mod:`stackopt.lq.reference` (sparse KKT solves, FB
equilibria from rollout values and least squares), on random games with
spectral radius up to 3.5 and horizons up to 300 where the numbers stay finite.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from strategies import random_game
from tolerances import LQCORE

import stackopt as so
from stackopt.lq import fse as lqfse
from stackopt.lq import reference as ref
from stackopt.lq import rollout as lqrollout
from stackopt.lq.fse import follower_feedback, follower_feedback_sweep
from stackopt.lq.olse import olse_blocks, olse_maps
from stackopt.lq.ops import ConditioningWarning, Weights
from stackopt.lq.response import follower_feedforward, follower_riccati, nash_open_loop
from stackopt.lq.tpbvp import olse_sweep, tpbvp_sparse

PROPS = settings(max_examples=40, deadline=None)


def rel_err(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


@st.composite
def game_stacks(draw: st.DrawFn, max_T: int = 30, max_radius: float = 3.5
                ) -> list[tuple[so.LQGame, so.QuadraticCost, np.ndarray]]:
    """Three random games of the same sizes (a batch), unstable ones included."""
    n, mL, mF = draw(st.integers(1, 5)), draw(st.integers(1, 2)), draw(st.integers(1, 2))
    T = draw(st.integers(1, max_T))
    return [random_game(draw(st.integers(0, 2**32 - 1)), n, mL, mF, T,
                        draw(st.floats(0.3, max_radius))) for _ in range(3)]


def _stack(cases: list) -> tuple[np.ndarray, np.ndarray, np.ndarray, Weights, Weights,
                                 Weights]:
    games = [g for g, _, _ in cases]
    A = np.stack([g.A for g in games])
    BL = np.stack([g.B_leader for g in games])
    BF = np.stack([g.B_follower for g in games])

    def weights(costs: list[so.QuadraticCost]) -> Weights:
        return Weights(np.stack([c.Q for c in costs]), np.stack([c.R for c in costs]),
                       np.stack([c.Q_terminal for c in costs]))

    return (A, BL, BF, weights([g.leader for g in games]), weights([g.follower for g in games]),
            weights([b for _, b, _ in cases]))


# ---------------------------------------------------------------- batched vs single game

@PROPS
@given(game_stacks())
def test_batched_olse_sweep_equals_single_games(cases: list) -> None:
    # The stack takes the Woodbury step, the single game LAPACK gesv on I + S_c P.
    A, BL, BF, leader, _, belief = _stack(cases)
    T = cases[0][0].horizon
    sweep = olse_sweep(A, BL, BF, leader, belief, T)
    for i, (game, b, x0) in enumerate(cases):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConditioningWarning)
            single = olse_maps(game, b)
        if single.method != "recursion":       # ill-conditioned: no recursion to compare
            continue
        one = olse_sweep(game.A, game.B_leader, game.B_follower, game.leader, b, T)
        assert rel_err(sweep.F[:, i], one.F) <= LQCORE["batched_vs_single"]
        assert rel_err(sweep.P[:, i], one.P) <= LQCORE["batched_vs_single"]
        Z0 = np.vstack([np.eye(game.n), np.zeros((game.n, game.n))])
        z = [Z0]
        for t in range(T):
            z.append(sweep.F[t, i] @ z[-1])
        uL = np.stack([-np.linalg.solve(game.leader.R, game.B_leader.T)
                       @ (sweep.P[t + 1, i] @ z[t + 1])[:game.n] for t in range(T)])
        assert rel_err(uL, single.L) <= LQCORE["batched_vs_single"]


@PROPS
@given(game_stacks())
def test_batched_fse_and_fb_response_equal_single_games(cases: list) -> None:
    A, BL, BF, leader, truth, belief = _stack(cases)
    T = cases[0][0].horizon
    with np.errstate(all="ignore"):
        sol = lqfse.fse_sweep(A, BL, BF, leader, belief, T)
        KF, VF = follower_feedback_sweep(A, BL, BF, sol.K_leader, truth)
    for i, (game, b, _) in enumerate(cases):
        one = lqfse.fse(game, b)
        if not all(np.all(np.isfinite(a)) for a in (one.V_leader, one.V_follower)):
            continue
        for got, want in ((sol.K_leader[:, i], one.K_leader), (sol.K_follower[:, i],
                                                                 one.K_follower),
                          (sol.V_leader[:, i], one.V_leader), (sol.V_follower[:, i],
                                                                 one.V_follower)):
            assert rel_err(got, want) <= LQCORE["batched_vs_single"]
        KF1, VF1 = follower_feedback(game, one.K_leader)
        assert rel_err(KF[:, i], KF1) <= LQCORE["batched_vs_single"]
        assert rel_err(VF[:, i], VF1) <= LQCORE["batched_vs_single"]


@PROPS
@given(game_stacks())
def test_batched_follower_open_loop_equals_single_games(cases: list) -> None:
    """The k = 1 fast path for stacks (the Monte Carlo kernel's) against single games."""
    A, BL, BF, _, truth, _ = _stack(cases)
    T = cases[0][0].horizon
    rng = np.random.default_rng(T)
    U = rng.standard_normal((T, 3, BL.shape[-1], 2))
    X0 = rng.standard_normal((3, A.shape[-1], 2))
    with np.errstate(all="ignore"):
        # u_t = -K_t x_t - kappa_t under the closed-loop law, p_t = P_t x_t + N_t
        ric = follower_riccati(A, BF, truth, T)
        kappa, N = follower_feedforward(ric, BL, BF, U, costates=True)
        xs, us = [X0], []
        for t in range(T):
            us.append(-(ric.K[t] @ xs[t]) - kappa[t])
            xs.append(A @ xs[t] + BL @ U[t] + BF @ us[t])
        u, x = np.array(us), np.array(xs)
        p = ric.P @ x + N
    for i, (game, _, _) in enumerate(cases):
        for j in range(2):
            play = nash_open_loop(game.A, game.B_leader, (game.B_follower,),
                                  (game.follower,), U[:, i, :, j], X0[i, :, j])
            if not np.all(np.isfinite(play.p_stacked)):
                continue
            assert rel_err(u[:, i, :, j], play.u_stacked) <= LQCORE["batched_vs_single"]
            assert rel_err(x[:, i, :, j], play.x) <= LQCORE["batched_vs_single"]
            assert rel_err(p[:, i, :, j], play.p_stacked) <= LQCORE["batched_vs_single"]


def test_rollout_and_gradient_broadcast_over_a_batch() -> None:
    game, _, x0 = random_game(5, 4, 2, 1, 12, 1.3)
    rng = np.random.default_rng(0)
    uL, uF = rng.standard_normal((12, 3, 2)), rng.standard_normal((12, 3, 1))
    X0 = np.stack([x0, -x0, 2 * x0])
    x = lqrollout.rollout(game.A, game.B_leader, game.B_follower, X0, uL, uF)
    g = lqrollout.follower_gradient(game.A, game.B_follower, game.follower, x, uF)
    for i in range(3):
        xi = lqrollout.rollout(game.A, game.B_leader, game.B_follower, X0[i], uL[:, i], uF[:, i])
        assert rel_err(x[:, i], xi) <= LQCORE["same_operations"]
        gi = lqrollout.follower_gradient(game.A, game.B_follower, game.follower, xi, uF[:, i])
        assert rel_err(g[:, i], gi) <= LQCORE["same_operations"]


# ---------------------------------------------------------------- time-varying vs invariant

def _per_step(M: np.ndarray, T: int) -> np.ndarray:
    return np.ascontiguousarray(np.broadcast_to(M, (T, *M.shape)))


@PROPS
@given(game_stacks(max_T=20, max_radius=1.5))
def test_time_varying_path_with_constant_matrices_is_the_invariant_one(cases: list) -> None:
    game, belief, x0 = cases[0]
    T = game.horizon
    A, BL, BF = (_per_step(M, T) for M in (game.A, game.B_leader, game.B_follower))
    rng = np.random.default_rng(1)
    uL = rng.standard_normal((T, game.m_leader))
    uF = rng.standard_normal((T, game.m_follower))
    ti = lqrollout.rollout(game.A, game.B_leader, game.B_follower, x0, uL, uF)
    tv = lqrollout.rollout(A, BL, BF, x0, uL, uF, time_varying=True)
    assert rel_err(tv, ti) <= LQCORE["same_operations"]
    assert rel_err(lqrollout.follower_gradient(A, BF, game.follower, tv, uF, time_varying=True),
                   lqrollout.follower_gradient(game.A, game.B_follower, game.follower, ti, uF)) \
        <= LQCORE["same_operations"]
    for B, Bs in ((game.B_leader, BL), (game.B_follower, BF)):
        for got, want in zip(lqrollout.prediction_matrices(A, Bs, T, time_varying=True),
                             lqrollout.prediction_matrices(game.A, B, T)):
            assert rel_err(got, want) <= LQCORE["same_operations"]
    play = nash_open_loop(game.A, game.B_leader, (game.B_follower,), (game.follower,), uL, x0)
    tv_play = nash_open_loop(A, BL, (BF,), (game.follower,), uL, x0)
    assert rel_err(tv_play.u_stacked, play.u_stacked) <= LQCORE["same_operations"]
    fse = lqfse.fse(game, belief)
    tv_fse = lqfse.fse_sweep(A, BL, BF, game.leader, belief, T, time_varying=True)
    assert rel_err(tv_fse.K_leader, fse.K_leader) <= LQCORE["same_operations"]
    # the time-varying OLSE sweep takes the Woodbury step: agreement, not identity
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConditioningWarning)
        single = olse_maps(game, belief)
    if single.method == "recursion":
        tv_sweep = olse_sweep(A, BL, BF, game.leader, belief, T, time_varying=True)
        one = olse_sweep(game.A, game.B_leader, game.B_follower, game.leader, belief, T)
        assert rel_err(tv_sweep.P, one.P) <= LQCORE["batched_vs_single"]


@PROPS
@given(st.integers(0, 2**32 - 1), st.integers(1, 5), st.integers(1, 60))
def test_time_varying_follower_response_is_its_sparse_kkt_solution(seed: int, n: int,
                                                                   T: int) -> None:
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((T, n, n)) * 1.2 / np.sqrt(n)
    BL, BF = rng.standard_normal((T, n, 1)), rng.standard_normal((T, n, 2))
    game, _, x0 = random_game(seed, n, 1, 2, T, 1.0)
    cost = game.follower
    uL = rng.standard_normal((T, 1))
    with np.errstate(all="ignore"):
        play = nash_open_loop(A, BL, (BF,), (cost,), uL, x0)
        play_u, play_x, play_p = play.u_stacked, play.x, play.p_stacked
    drive = np.einsum("tij,tj->ti", BL, uL)[..., None]
    u, x, p = ref.follower_open_loop_sparse(A, BF, cost, drive, x0[:, None])
    if not np.all(np.isfinite(play_x)):
        return
    assert rel_err(play_u, u[..., 0]) <= LQCORE["core_vs_reference"]
    assert rel_err(play_x, x[..., 0]) <= LQCORE["core_vs_reference"]
    assert rel_err(play_p, p[..., 0]) <= LQCORE["core_vs_reference"]
    # and the adjoint gradient of J^F vanishes at the response
    grad = lqrollout.follower_gradient(A, BF, cost, play_x, play_u, time_varying=True)
    scale = np.max(np.abs(cost.R @ play_u.T)) + np.max(np.abs(play_p))
    assert np.max(np.abs(grad)) <= LQCORE["core_vs_reference"] * max(scale, 1e-300)


# ---------------------------------------------------------------- core vs lqreference

radii = st.one_of(st.tuples(st.floats(0.3, 3.5), st.integers(1, 40)),
                  st.tuples(st.floats(0.3, 1.05), st.integers(40, 300)))


@PROPS
@given(st.integers(0, 2**32 - 1), st.integers(1, 6), st.integers(1, 2), st.integers(1, 2),
       radii)
def test_olse_recursion_is_the_sparse_tpbvp_solution(seed: int, n: int, mL: int, mF: int,
                                                     shape: tuple[float, int]) -> None:
    radius, T = shape
    game, belief, x0 = random_game(seed, n, mL, mF, T, radius)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConditioningWarning)
        rec = olse_maps(game, belief)
    if rec.method != "recursion":
        return
    blocks = olse_blocks(game, (belief,))
    z, q = tpbvp_sparse(blocks, T, np.vstack([np.eye(n), np.zeros((n, n))]))
    assert rec.z is not None and rec.q is not None
    assert rel_err(rec.z, z) <= LQCORE["core_vs_reference"]
    assert rel_err(rec.q[1:], q[1:]) <= LQCORE["core_vs_reference"]


@PROPS
@given(st.integers(0, 2**32 - 1), st.integers(1, 6), st.integers(1, 2), st.integers(1, 2),
       radii)
def test_follower_open_loop_is_the_sparse_kkt_solution(seed: int, n: int, mL: int, mF: int,
                                                       shape: tuple[float, int]) -> None:
    radius, T = shape
    game, _, x0 = random_game(seed, n, mL, mF, T, radius)
    uL = np.random.default_rng(seed).standard_normal((T, mL))
    with np.errstate(all="ignore"):
        play = nash_open_loop(game.A, game.B_leader, (game.B_follower,), (game.follower,),
                              uL, x0)
    if not np.all(np.isfinite(play.p_stacked)):
        return
    u, x, p = ref.follower_open_loop_sparse(game.A, game.B_follower, game.follower,
                                            (uL @ game.B_leader.T)[..., None], x0[:, None])
    assert rel_err(play.u_stacked, u[..., 0]) <= LQCORE["core_vs_reference"]
    assert rel_err(play.x, x[..., 0]) <= LQCORE["core_vs_reference"]


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 5), st.integers(1, 2), st.integers(1, 2),
       st.floats(0.3, 3.5), st.integers(1, 20))
def test_fse_and_fb_response_are_the_rollout_references(seed: int, n: int, mL: int, mF: int,
                                                        radius: float, T: int) -> None:
    game, belief, _ = random_game(seed, n, mL, mF, T, radius)
    sol = lqfse.fse(game, belief)
    KL, KF = ref.fse_reference(game, belief)
    assert rel_err(sol.K_leader, KL) <= LQCORE["fb_vs_reference"]
    assert rel_err(sol.K_follower, KF) <= LQCORE["fb_vs_reference"]
    KF_true, VF_true = follower_feedback(game, sol.K_leader)
    KF_ref, VF_ref = ref.follower_feedback_reference(game, sol.K_leader)
    assert rel_err(KF_true, KF_ref) <= LQCORE["fb_vs_reference"]
    assert rel_err(VF_true, VF_ref) <= LQCORE["fb_vs_reference"]


def test_reference_paths_reject_nothing_silently() -> None:
    """The reference FB response is optimal: no perturbed gain does better for the follower."""
    game, belief, x0 = random_game(11, 3, 1, 1, 8, 1.3)
    KL = lqfse.fse(game, belief).K_leader
    KF, _ = ref.follower_feedback_reference(game, KL)

    def follower_cost(gains: np.ndarray) -> float:
        x, uL, uF = lqrollout.feedback_rollout(game, x0, KL, gains)
        return game.follower_cost(x, uL, uF)

    best = follower_cost(KF)
    rng = np.random.default_rng(0)
    for _ in range(20):
        assert follower_cost(KF + 1e-3 * rng.standard_normal(KF.shape)) >= best * (1 - 1e-12)


@pytest.mark.parametrize("T", [0, 1])
def test_short_horizons(T: int) -> None:
    game, belief, x0 = random_game(2, 3, 1, 2, max(T, 1), 1.2)
    sweep = olse_sweep(game.A, game.B_leader, game.B_follower, game.leader, belief, T)
    assert sweep.P.shape == (T + 1, 6, 6) and sweep.F.shape == (T, 6, 6)
    play = nash_open_loop(game.A, game.B_leader, (game.B_follower,), (game.follower,),
                          np.zeros((T, 1, 2)), np.ones((3, 2)))
    u, x, p = play.u_stacked, play.x, play.p_stacked
    assert u.shape == (T, 2, 2) and x.shape == (T + 1, 3, 2) and p.shape == (T + 1, 3, 2)
    sol = lqfse.fse_sweep(game.A, game.B_leader, game.B_follower, game.leader, belief, T)
    assert sol.K_leader.shape == (T, 1, 3) and sol.V_leader.shape == (T + 1, 3, 3)
