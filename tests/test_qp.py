"""The cvxpy/Clarabel QP backend: closed-form agreement, DPP caching, constraints, statuses.

Reference values come from independent code paths: the LQ closed form
(``stackopt.backends.lq``), scipy's bounded least squares (``lsq_linear``,
an exact active-set method) on the condensed problems built from the paper's
prediction matrices, and KKT systems assembled here in numpy.
"""

from __future__ import annotations

import warnings
from typing import Any
from unittest import mock

import numpy as np
import pytest
import scipy.linalg
import scipy.optimize
from hypothesis import given, settings
from strategies import games, random_game
from tolerances import QP

import stackopt as so
from stackopt.games.convex import ConvexGame
from stackopt.games.player import LinearConstraint, PlayerModel
from stackopt.lq.response import follower_response_map, nash_open_loop
from stackopt.lq.rollout import follower_gradient, prediction_matrices, rollout

cp = pytest.importorskip("cvxpy")
qp = pytest.importorskip("stackopt.backends.qp.backend")
qp_compile = pytest.importorskip("stackopt.backends.qp.compile")
qp_polish = pytest.importorskip("stackopt.backends.qp.polish")
qp_system = pytest.importorskip("stackopt.backends.qp.system")

pytestmark = pytest.mark.qp

PROPS = settings(max_examples=40, deadline=None)


def rel_err(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b)))
                 / max(float(np.max(np.abs(b))), 1e-300))


def sym_sqrt(M: np.ndarray) -> np.ndarray:
    """The symmetric square root (not the backend's factor)."""
    w, V = np.linalg.eigh(0.5 * (M + M.T))
    return (V * np.sqrt(np.clip(w, 0.0, None))) @ V.T


def condensed(game: so.LQGame, cost: so.QuadraticCost) -> tuple[np.ndarray, ...]:
    """Paper's H, G^L, G^F and the stacked weights of ``cost``."""
    T = game.horizon
    H, GL = prediction_matrices(game.A, game.B_leader, T)
    _, GF = prediction_matrices(game.A, game.B_follower, T)
    Qbar = scipy.linalg.block_diag(*([cost.Q] * T + [cost.Q_terminal]))
    Rbar = scipy.linalg.block_diag(*([cost.R] * T))
    return H, GL, GF, Qbar, Rbar


def bounded_lsq(M: np.ndarray, b: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> np.ndarray:
    """argmin ||M u - b|| s.t. lb <= u <= ub, by scipy's exact active-set BVLS."""
    return scipy.optimize.lsq_linear(M, b, bounds=(lb, ub), method="bvls", tol=1e-15,
                                     lsmr_tol=None).x


def follower_box_br(game: so.LQGame, cost: so.QuadraticCost, uL: np.ndarray, x0: np.ndarray,
                    lo: float, hi: float) -> np.ndarray:
    """The follower's box-constrained BR as a bounded least-squares problem."""
    T = game.horizon
    H, GL, GF, Qbar, Rbar = condensed(game, cost)
    SQ, SR = sym_sqrt(Qbar), sym_sqrt(Rbar)
    M = np.vstack([SQ @ GF, SR])
    b = -np.concatenate([SQ @ (H @ x0 + GL @ uL.ravel()), np.zeros(Rbar.shape[0])])
    m = game.m_follower * T
    return bounded_lsq(M, b, np.full(m, lo), np.full(m, hi)).reshape(T, -1)


def leader_box_plan(game: so.LQGame, belief: so.QuadraticCost, x0: np.ndarray, lo: float,
                    hi: float) -> np.ndarray:
    """The leader's bound-constrained plan with the paper's batch BR map substituted."""
    T = game.horizon
    G_hat, H_hat = follower_response_map(game.A, game.B_leader, game.B_follower, belief, T)
    H, GL, GF, QL, RL = condensed(game, game.leader)
    SQ, SR = sym_sqrt(QL), sym_sqrt(RL)
    M = np.vstack([SQ @ (GL + GF @ G_hat), SR])
    b = -np.concatenate([SQ @ (H + GF @ H_hat) @ x0, np.zeros(RL.shape[0])])
    m = game.m_leader * T
    return bounded_lsq(M, b, np.full(m, lo), np.full(m, hi)).reshape(T, -1)


def assert_matches_lq(res: so.Result, ref: so.Result) -> None:
    assert res.status.ok, res.stats.raw_status
    assert rel_err(res.u_leader, ref.u_leader) <= QP["vs_lq_rel"]
    assert rel_err(res.u_follower, ref.u_follower) <= QP["vs_lq_rel"]
    assert abs(res.leader_cost - ref.leader_cost) <= QP["vs_lq_rel"] * abs(ref.leader_cost)


def nnls_stationarity(grad: np.ndarray, J: np.ndarray, g: np.ndarray,
                      equality: np.ndarray | None = None) -> float:
    """min ||grad + J_A^T lam|| over lam >= 0 (free on equality rows), A the active rows."""
    equality = np.zeros(g.size, dtype=bool) if equality is None else equality
    active = equality | (g >= -1e-7 * (1.0 + np.abs(g).max()))
    if not np.any(active):
        return float(np.max(np.abs(grad)))
    lower = np.where(equality[active], -np.inf, 0.0)
    lam = scipy.optimize.lsq_linear(J[active].T, -grad, bounds=(lower, np.inf),
                                    method="bvls", tol=1e-15).x
    return float(np.max(np.abs(grad + J[active].T @ lam)))


# --------------------------------------------------------------------------
# Agreement with the closed form; DPP re-solves
# --------------------------------------------------------------------------

@PROPS
@given(games())
def test_qp_matches_closed_form_and_cached_resolve_too(case: tuple) -> None:
    game, belief, x0 = case
    first = so.solve(game, x0, backend="qp", belief=belief)
    assert_matches_lq(first, so.solve(game, x0, belief=belief))
    # Same structure, new x0 and belief: the cached problem must give the new answer.
    x1 = -2.0 * x0 + 1.0
    again = so.solve(game, x1, backend="qp", belief=game.follower)
    assert again.stats.extra["cached"]
    assert_matches_lq(again, so.solve(game, x1))
    scale = 1.0 + np.max(np.abs(again.u_follower))
    assert again.residuals["follower_stationarity"] <= QP["kkt_rel"] * scale * \
        max(1.0, again.follower_cost)
    assert again.residuals["dynamics"] <= QP["vs_lq_rel"] * (1.0 + np.max(np.abs(again.x)))


def test_problems_are_dpp_and_resolves_do_not_recompile() -> None:
    from cvxpy.reductions.solvers.solving_chain import SolvingChain

    game, belief, x0 = random_game(7, 3, 1, 2, 8, 1.2)
    limited = ConvexGame.from_lq(game, leader=dict(u_lower=[-0.3], u_upper=[0.3]),
                                 follower=dict(u_lower=[-0.2, -0.2], u_upper=[0.2, 0.2]))
    bel = PlayerModel.from_quadratic(belief, "follower")
    qp.clear_cache()
    spy = mock.patch.object(SolvingChain, "apply", autospec=True, side_effect=SolvingChain.apply)
    with spy as apply:
        first = so.solve(game, x0, backend="qp", belief=belief)
        assert apply.call_count == 1
        (compiled,) = so.backends.get_backend("qp").caches.compiled.values()
        assert compiled.problem.is_dpp()
        program = compiled.problem._cache.param_prog
        assert program is not None
        for x_new, b_new in [(x0 + 1.0, belief), (-x0, game.follower), (3.0 * x0, belief)]:
            res = so.solve(game, x_new, backend="qp", belief=b_new)
            assert res.stats.extra["cached"]
            assert_matches_lq(res, so.solve(game, x_new, belief=b_new))
        assert apply.call_count == 1  # no recompilation
        assert compiled.problem._cache.param_prog is program
        assert compiled.solves == 4
        assert not first.stats.extra["cached"]
        # Constrained leader (a new structure) and the limited true follower's QP.
        for x_new in (x0, 0.5 * x0, -x0):
            res = so.solve(limited, x_new, backend="qp", belief=bel)
            assert res.status.ok
        assert apply.call_count == 3  # one compile each for the leader's and follower's QP
    assert len(so.backends.get_backend("qp").caches.compiled) == 3
    assert all(c.problem.is_dpp() for c in so.backends.get_backend("qp").caches.compiled.values())


# --------------------------------------------------------------------------
# Leader constraints active
# --------------------------------------------------------------------------

@PROPS
@given(games(max_n=4, max_T=10, max_radius=1.2))
def test_leader_bounds_active_match_bounded_least_squares(case: tuple) -> None:
    game, belief, x0 = case
    free = so.solve(game, x0, belief=belief)
    lim = 0.5 * float(np.max(np.abs(free.u_leader)))
    m = game.m_leader
    limited = ConvexGame.from_lq(game, leader=dict(u_lower=[-lim] * m, u_upper=[lim] * m))
    res = so.solve(limited, x0, backend="qp", belief=PlayerModel.from_quadratic(belief,
                                                                                "follower"))
    assert res.status.ok and res.stats.extra["polished"]
    assert np.max(np.abs(res.u_leader)) <= lim * (1 + 1e-9)
    assert np.any(np.isclose(np.abs(res.u_leader), lim, rtol=1e-7))  # some bound binds
    ref = leader_box_plan(game, belief, x0, -lim, lim)
    assert rel_err(res.u_leader, ref) <= QP["vs_independent_rel"]
    assert res.residuals["leader_feasibility"] <= QP["feasibility_abs"]


def test_tiny_controls_at_active_bounds_are_exact() -> None:
    # A game where the leader's controls are ~1e-7 at a state scale ~0.5: interior-point
    # tolerances cannot resolve the bound (Clarabel alone returned ~0 here); the active-set
    # polish must recover the exact bounded solution (scipy BVLS).
    game = so.LQGame(-1.0, 0.34621697, -1.86637598,
                     so.QuadraticCost(2.60754015, 0.25289553, 9.07268376e-06),
                     so.QuadraticCost(0.00725506, 0.45511875, 0.03784623), 1)
    belief, x0 = so.QuadraticCost(0.3912005, 0.22476525, 0.46612518), np.array([0.52802819])
    lim = 0.5 * float(np.max(np.abs(so.solve(game, x0, belief=belief).u_leader)))
    assert lim < 1e-6
    limited = ConvexGame.from_lq(game, leader=dict(u_lower=[-lim], u_upper=[lim]))
    bel = PlayerModel.from_quadratic(belief, "follower")
    res = so.solve(limited, x0, backend="qp", belief=bel)
    assert res.stats.extra["polished"]
    ref = leader_box_plan(game, belief, x0, -lim, lim)
    assert rel_err(res.u_leader, ref) <= QP["vs_independent_rel"]


# --------------------------------------------------------------------------
# Re-solve speed-ups: screening pass, Schur-complement polish, skipped assignments
# --------------------------------------------------------------------------

def bounded_case(seed: int, n: int = 4, T: int = 12) -> tuple[Any, ...]:
    """(game, belief, x0, lim, the game with binding leader bounds |u^L| <= lim)."""
    game, belief, x0 = random_game(seed, n, 1, 1, T, 1.1)
    lim = 0.5 * float(np.max(np.abs(so.solve(game, x0, belief=belief).u_leader)))
    return game, belief, x0, lim, ConvexGame.from_lq(game, leader=dict(u_lower=[-lim],
                                                                       u_upper=[lim]))


def test_resolves_of_bounded_games_stay_exact_through_the_schur_polish() -> None:
    # Two games of one structure (the cached problem gets all-new data), each
    # re-solved from several x0: the later polishes go through the Schur
    # complement; every plan must match scipy's BVLS on the condensed problem.
    qp.clear_cache()
    for seed in (3, 4):
        game, belief, x0, lim, limited = bounded_case(seed)
        bel = PlayerModel.from_quadratic(belief, "follower")
        rng = np.random.default_rng(seed)
        for k, x in enumerate([x0] + [x0 + 0.8 * rng.standard_normal(x0.size)
                                      for _ in range(5)]):
            res = so.solve(limited, x, backend="qp", belief=bel)
            assert res.status.ok and res.stats.extra["polished"]
            assert res.stats.extra["cached"] == (seed == 4 or k > 0)
            assert not res.stats.extra["screening_fallback"]
            assert np.max(np.abs(res.u_leader)) <= lim * (1 + 1e-9)
            ref = leader_box_plan(game, belief, x, -lim, lim)
            assert rel_err(res.u_leader, ref) <= QP["vs_independent_rel"]
    schurs = [s.schur.get("polish") for s in so.backends.get_backend("qp").caches.systems.values()]
    assert len(schurs) == 2 and all(isinstance(s, qp_polish.SchurPolish) for s in schurs)


def test_resolves_start_from_the_previous_active_set_and_match_clarabel() -> None:
    # A re-solve from a nearby x0 keeps the verified active set: no interior point,
    # the same plan as a cold solve (cache cleared) to the QP tolerance.
    game, belief, x0, lim, limited = bounded_case(7)
    bel = PlayerModel.from_quadratic(belief, "follower")
    qp.clear_cache()
    first = so.solve(limited, x0, backend="qp", belief=bel)
    assert not first.stats.extra.get("warm_active_set", False)
    x1 = x0 * (1 + 1e-3)
    warm = so.solve(limited, x1, backend="qp", belief=bel)
    assert warm.stats.extra["warm_active_set"] and warm.status is so.Status.OPTIMAL
    qp.clear_cache()
    cold = so.solve(limited, x1, backend="qp", belief=bel)
    assert not cold.stats.extra.get("warm_active_set", False)
    assert rel_err(warm.u_leader, cold.u_leader) <= QP["vs_independent_rel"]
    ref = leader_box_plan(game, belief, x1, -lim, lim)
    assert rel_err(warm.u_leader, ref) <= QP["vs_independent_rel"]


def test_schur_polish_equals_a_dense_kkt_solve() -> None:
    game, belief, x0, lim, limited = bounded_case(5, n=3, T=6)
    bel = PlayerModel.from_quadratic(belief, "follower")
    system = qp_system.leader_system(qp_system.Dynamics.of(limited), limited.leader, bel, x0)
    schur = qp_polish.SchurPolish.of(system)
    assert schur is not None
    P, E, G = (M.toarray() for M in (system.P, system.E, system.G))
    nz, nE = P.shape[0], E.shape[0]
    rng = np.random.default_rng(0)
    # Rows 2t and 2t+1 are the lower and upper bound of u^L_t: pick at most one per step.
    for _ in range(6):
        active = np.zeros(G.shape[0], dtype=bool)
        steps = np.flatnonzero(rng.random(6) < 0.5)
        active[2 * steps + rng.integers(0, 2, steps.size)] = True
        GA = G[active]
        K = np.block([[P, E.T, GA.T], [E, np.zeros((nE, nE + GA.shape[0]))],
                      [GA, np.zeros((GA.shape[0], nE + GA.shape[0]))]])
        ref = np.linalg.solve(K, np.concatenate([np.zeros(nz), system.e, system.h[active]]))
        solved = schur.solve(qp_system.QPSystem(system.P, system.E, system.e, system.G,
                                                system.h, system.offsets), active)
        assert solved is not None
        z, mu = solved
        assert rel_err(z, ref[:nz]) <= 1e-9
        if mu.size:
            assert rel_err(mu, ref[nz + nE:]) <= 1e-9
    both = np.zeros(G.shape[0], dtype=bool)
    both[[0, 1]] = True  # both bounds of u^L_0: dependent rows, left to the direct LU
    assert schur.solve(system, both) is None


def test_screening_pass_is_loose_and_a_failed_polish_falls_back_to_full_tolerances() -> None:
    game, belief, x0, lim, limited = bounded_case(6)
    bel = PlayerModel.from_quadratic(belief, "follower")
    ref = leader_box_plan(game, belief, x0, -lim, lim)
    qp.clear_cache()
    calls: list[dict[str, Any]] = []
    solve = cp.Problem.solve

    def spy(problem: Any, *args: Any, **kwargs: Any) -> Any:
        calls.append(kwargs)
        return solve(problem, *args, **kwargs)

    real_polish = qp.polish_system
    refused: list[int] = []

    def refuse_once(system: Any, z: np.ndarray) -> np.ndarray | None:
        if not refused:
            refused.append(1)
            return None
        return real_polish(system, z)

    with mock.patch.object(cp.Problem, "solve", autospec=True, side_effect=spy):
        plain = so.solve(limited, x0, backend="qp", belief=bel)
        assert [c.get("iterative_refinement_enable", True) for c in calls] == [False]
        assert calls[0]["tol_feas"] == qp_compile.SCREENING_SOLVER_OPTIONS["tol_feas"]
        # No warm start from the first solve's active set: Clarabel must run.
        with mock.patch.object(qp, "polish_system", refuse_once), \
                mock.patch.object(qp, "warm_polish", lambda system: None):
            fallback = so.solve(limited, x0, backend="qp", belief=bel)
    assert not plain.stats.extra["screening_fallback"]
    # The second solve: screening, its polish refused, then the full settings.
    assert [c.get("iterative_refinement_enable", True) for c in calls[1:]] == [False, True]
    assert calls[2]["tol_feas"] == qp_compile.DEFAULT_SOLVER_OPTIONS["tol_feas"]
    assert fallback.stats.extra["screening_fallback"] and fallback.stats.extra["polished"]
    for res in (plain, fallback):
        assert res.status.ok
        assert rel_err(res.u_leader, ref) <= QP["vs_independent_rel"]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_leader_state_rows_active_satisfy_kkt(seed: int) -> None:
    # C_x x_t + C_u u^L_t <= d binding: KKT of the condensed QP checked in numpy.  The
    # row holds on the states the leader predicts (belief BR), as in the QP.
    game, belief, x0 = random_game(seed, 3, 1, 1, 8, 1.1)
    T = game.horizon
    G_hat, H_hat = follower_response_map(game.A, game.B_leader, game.B_follower, belief, T)
    H, GL, GF, QL, RL = condensed(game, game.leader)
    Geff, h = GL + GF @ G_hat, (H + GF @ H_hat) @ x0
    free = so.solve(game, x0, belief=belief).u_leader.ravel()
    C_x = np.array([[0.3, -0.2, 0.1]])
    Cx_big = np.hstack([np.kron(np.eye(T), C_x), np.zeros((T, game.n))])
    level = Cx_big @ (Geff @ free + h) + free
    d = 0.5 * float(np.max(level) + np.min(level))  # the free plan violates the row
    row = LinearConstraint(C_u=[[1.0]], d=[d], C_x=C_x)
    limited = ConvexGame.from_lq(game, leader=dict(linear_constraints=(row,)))
    res = so.solve(limited, x0, backend="qp", belief=PlayerModel.from_quadratic(belief,
                                                                                "follower"))
    assert res.status.ok
    u = res.u_leader.ravel()
    grad = 2.0 * (Geff.T @ QL @ (Geff @ u + h) + RL @ u)
    J = Cx_big @ Geff + np.eye(T)
    g = J @ u + Cx_big @ h - d
    assert np.max(g) <= QP["feasibility_abs"]
    assert np.sum(g >= -1e-7) >= 1  # the row binds somewhere
    assert nnls_stationarity(grad, J, g) <= QP["kkt_rel"] * (1.0 + np.max(np.abs(grad)))


@pytest.mark.parametrize("seed", range(12))
def test_random_constrained_games_status_and_kkt(seed: int) -> None:
    # Bounds and a random state row: "infeasible" exactly when scipy's LP (HiGHS)
    # finds the condensed constraints infeasible; otherwise the KKT conditions of
    # the condensed QP hold (numpy), with the row and bounds as inequality rows.
    rng = np.random.default_rng(100 + seed)
    n, T = int(rng.integers(1, 7)), int(rng.choice([5, 10]))
    game, belief, x0 = random_game(100 + seed, n, 1, 1, T, float(rng.uniform(0.5, 1.2)))
    lim = 0.5 * float(np.max(np.abs(so.solve(game, x0, belief=belief).u_leader)))
    C_u, C_x = rng.standard_normal((1, 1)), 0.1 * rng.standard_normal((1, n))
    d = 0.3 * lim
    row = LinearConstraint(C_u=C_u, d=[d], C_x=C_x)
    limited = ConvexGame.from_lq(game, leader=dict(u_lower=[-lim], u_upper=[lim],
                                                   linear_constraints=(row,)))
    G_hat, H_hat = follower_response_map(game.A, game.B_leader, game.B_follower, belief, T)
    H, GL, GF, QL, RL = condensed(game, game.leader)
    Geff, h = GL + GF @ G_hat, (H + GF @ H_hat) @ x0
    Cx_big = np.hstack([np.kron(np.eye(T), C_x), np.zeros((T, n))])
    J = np.vstack([Cx_big @ Geff + np.kron(np.eye(T), C_u), np.eye(T), -np.eye(T)])
    rhs = np.concatenate([d - Cx_big @ h, np.full(2 * T, lim)])
    lp = scipy.optimize.linprog(np.zeros(T), A_ub=J, b_ub=rhs, bounds=[(None, None)] * T,
                                method="highs")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        res = so.solve(limited, x0, backend="qp", belief=PlayerModel.from_quadratic(belief,
                                                                                    "follower"))
    if lp.status == 2:
        assert res.status is so.Status.INFEASIBLE
        return
    assert lp.status == 0 and res.status.ok
    u = res.u_leader.ravel()
    g = J @ u - rhs
    assert np.max(g) <= QP["feasibility_abs"]
    grad = 2.0 * (Geff.T @ QL @ (Geff @ u + h) + RL @ u)
    assert nnls_stationarity(grad, J, g) <= QP["kkt_rel"] * (1.0 + np.max(np.abs(grad)))


# --------------------------------------------------------------------------
# The follower's constrained best response
# --------------------------------------------------------------------------

@PROPS
@given(games())
def test_follower_response_qp_with_inactive_limits_is_the_riccati_br(case: tuple) -> None:
    game, _, x0 = case
    uL = np.random.default_rng(3).standard_normal((game.horizon, game.m_leader))
    ref = nash_open_loop(game.A, game.B_leader, (game.B_follower,), (game.follower,), uL,
                         x0).u_stacked
    wide = 10.0 * (1.0 + float(np.max(np.abs(ref))))
    m = game.m_follower
    model = PlayerModel.from_quadratic(game.follower, "follower", u_lower=[-wide] * m,
                                       u_upper=[wide] * m)
    uF, status = qp.follower_response_qp(game, uL, x0, model)
    assert status is so.Status.OPTIMAL
    assert rel_err(uF, ref) <= QP["follower_vs_lq_rel"]
    unconstrained, status = qp.follower_response_qp(game, uL, x0)  # default: true follower
    assert status.ok and rel_err(unconstrained, ref) <= QP["follower_vs_lq_rel"]


@PROPS
@given(games(max_n=4, max_T=10, max_radius=1.2))
def test_follower_response_qp_with_active_limits_satisfies_kkt(case: tuple) -> None:
    game, _, x0 = case
    uL = np.random.default_rng(4).standard_normal((game.horizon, game.m_leader))
    args = (game.A, game.B_leader, game.B_follower)
    free = nash_open_loop(game.A, game.B_leader, (game.B_follower,), (game.follower,),
                          uL, x0).u_stacked
    lim = 0.5 * float(np.max(np.abs(free)))
    m = game.m_follower
    limited = ConvexGame.from_lq(game, follower=dict(u_lower=[-lim] * m, u_upper=[lim] * m))
    uF, status = qp.follower_response_qp(limited, uL, x0)
    assert status.ok
    # KKT of the box QP as the natural residual u - P(u - grad) (no active-set
    # guessing), the gradient by the adjoint of the lq module.
    x = rollout(*args, x0, uL, uF)
    grad = follower_gradient(game.A, game.B_follower, game.follower, x, uF)
    natural = uF - np.clip(uF - grad, -lim, lim)
    assert np.all(np.abs(uF) <= lim * (1 + 1e-9))
    assert np.max(np.abs(natural)) <= QP["kkt_rel"] * (1.0 + np.max(np.abs(grad)))
    assert np.any(np.isclose(np.abs(uF), lim, rtol=1e-9))  # binds (strict convexity)
    # And the same point as scipy's exact bounded least squares.
    assert rel_err(uF, follower_box_br(game, game.follower, uL, x0, -lim, lim)) \
        <= QP["vs_independent_rel"]


def test_follower_response_qp_with_state_rows_satisfies_kkt() -> None:
    game, _, x0 = random_game(11, 3, 1, 1, 9, 1.2)
    T = game.horizon
    uL = np.random.default_rng(5).standard_normal((T, 1))
    free = nash_open_loop(game.A, game.B_leader, (game.B_follower,), (game.follower,), uL,
                          x0).u_stacked
    x_free = rollout(game.A, game.B_leader, game.B_follower, x0, uL, free)
    C_x = np.array([[0.5, 0.0, -0.4]])
    level = x_free[:-1] @ C_x[0] - free[:, 0]
    d = 0.5 * float(np.max(level))
    row = LinearConstraint(C_u=[[-1.0]], d=[d], C_x=C_x)
    model = PlayerModel.from_quadratic(game.follower, "follower", linear_constraints=(row,))
    uF, status = qp.follower_response_qp(game, uL, x0, model)
    assert status.ok
    H, GL, GF, Qbar, Rbar = condensed(game, game.follower)
    x = H @ x0 + GL @ uL.ravel() + GF @ uF.ravel()
    grad = 2.0 * (GF.T @ Qbar @ x + Rbar @ uF.ravel())
    Cx_big = np.hstack([np.kron(np.eye(T), C_x), np.zeros((T, game.n))])
    J = Cx_big @ GF - np.eye(T)
    g = Cx_big @ x - uF.ravel() - d
    assert np.max(g) <= QP["feasibility_abs"] and np.sum(g >= -1e-7) >= 1
    assert nnls_stationarity(grad, J, g) <= QP["kkt_rel"] * (1.0 + np.max(np.abs(grad)))


def test_equality_constrained_belief_matches_a_numpy_kkt_solve() -> None:
    game, belief, x0 = random_game(21, 3, 1, 2, 7, 1.15)
    T, mF = game.horizon, game.m_follower
    row = LinearConstraint(C_u=[[1.0, -0.5]], d=[0.2], C_x=[[0.1, 0.0, 0.3]], equality=True)
    bel = PlayerModel.from_quadratic(belief, "follower", linear_constraints=(row,))
    truth = PlayerModel.from_quadratic(game.follower, "follower", linear_constraints=(row,))
    convex = ConvexGame(game.A, game.B_leader, game.B_follower,
                        PlayerModel.from_quadratic(game.leader, "leader"), truth, T)
    res = so.solve(convex, x0, backend="qp", belief=bel)
    assert res.status.ok

    def eq_br_map(cost: so.QuadraticCost) -> tuple[np.ndarray, np.ndarray]:
        # KKT [[2(G'QG + R), E'], [E, 0]] [u; nu] = [-2 G'Q (GL uL + H x0); e]; affine in (uL, 1).
        H, GL, GF, Qbar, Rbar = condensed(game, cost)
        Cx_big = np.hstack([np.kron(np.eye(T), row.C_x), np.zeros((T, game.n))])
        E = Cx_big @ GF + np.kron(np.eye(T), row.C_u)
        K = np.block([[2 * (GF.T @ Qbar @ GF + Rbar), E.T], [E, np.zeros((T, T))]])
        rhs = np.vstack([np.hstack([-2 * GF.T @ Qbar @ GL, -2 * GF.T @ Qbar @ H @ x0[:, None]]),
                         np.hstack([-Cx_big @ GL, (row.d[0] - Cx_big @ H @ x0)[:, None]])])
        sol = np.linalg.solve(K, rhs)[:mF * T]
        return sol[:, :-1], sol[:, -1]

    G_b, f_b = eq_br_map(belief)
    H, GL, GF, QL, RL = condensed(game, game.leader)
    Geff, h = GL + GF @ G_b, H @ x0 + GF @ f_b
    uL = -np.linalg.solve(Geff.T @ QL @ Geff + RL, Geff.T @ QL @ h)
    assert rel_err(res.u_leader.ravel(), uL) <= QP["vs_independent_rel"]
    G_t, f_t = eq_br_map(game.follower)
    assert rel_err(res.u_follower.ravel(), G_t @ res.u_leader.ravel() + f_t) \
        <= QP["vs_independent_rel"]
    assert res.residuals["leader_feasibility"] <= QP["feasibility_abs"]
    # Redundant rows (the same row twice over) change nothing; conflicting ones are
    # infeasible for the belief: a status, no exception.
    twice = LinearConstraint(C_u=[[1.0, -0.5], [2.0, -1.0]], d=[0.2, 0.4],
                             C_x=[[0.1, 0.0, 0.3], [0.2, 0.0, 0.6]], equality=True)
    redundant = so.solve(convex.with_follower(truth.with_constraints(
        linear_constraints=(twice,))), x0, backend="qp",
        belief=bel.with_constraints(linear_constraints=(twice,)))
    assert redundant.status.ok
    assert rel_err(redundant.u_leader, res.u_leader) <= QP["vs_independent_rel"]
    assert rel_err(redundant.u_follower, res.u_follower) <= QP["vs_independent_rel"]
    clash = LinearConstraint(C_u=[[1.0, -0.5], [2.0, -1.0]], d=[0.2, 0.5], equality=True)
    with pytest.warns(RuntimeWarning, match="infeasible"):
        bad = so.solve(convex, x0, backend="qp",
                       belief=bel.with_constraints(linear_constraints=(clash,)))
    assert bad.status is so.Status.INFEASIBLE


# --------------------------------------------------------------------------
# Time-varying dynamics
# --------------------------------------------------------------------------

def test_time_varying_game_is_optimal_under_perturbations() -> None:
    # The leader's cost cannot be lowered by perturbing its plan while the true
    # follower re-solves its QP (follower_response_qp: a different code path).
    rng = np.random.default_rng(41)
    T, n = 6, 2
    A = np.array([[[1.0, 0.1 * (1 + t)], [0.0, 1.05]] for t in range(T)])
    BL = rng.standard_normal((T, n, 1))
    BF = rng.standard_normal((T, n, 1))
    leader = PlayerModel.from_quadratic(so.QuadraticCost(np.eye(n), 0.5), "leader")
    follower = PlayerModel.from_quadratic(so.QuadraticCost(np.diag([2.0, 0.1]), 1.0), "follower")
    game = ConvexGame(A, BL, BF, leader, follower, T)
    x0 = np.array([1.0, -0.5])
    res = so.solve(game, x0, backend="qp")
    assert res.status.ok
    # The true response (the backend's Riccati map) is the follower's QP solution.
    uF_qp, status = qp.follower_response_qp(game, res.u_leader, x0)
    assert status.ok and rel_err(res.u_follower, uF_qp) <= QP["vs_independent_rel"]
    best = res.leader_cost
    dirs = [rng.standard_normal((T, 1)) for _ in range(4)] + list(np.eye(T)[:, :, None])
    for d in dirs:
        for h in (1e-2, -1e-2, 0.3, -0.3):
            uL = res.u_leader + h * d
            uF, status = qp.follower_response_qp(game, uL, x0)
            assert status.ok
            x = game.rollout(x0, uL, uF)
            assert game.leader_cost(x, uL, uF) >= best * (1 - 1e-9)


# --------------------------------------------------------------------------
# simulate with the qp backend
# --------------------------------------------------------------------------

def test_simulate_qp_matches_lq_on_an_lq_game() -> None:
    game, belief, x0 = random_game(51, 3, 1, 1, 12, 1.1)
    ref = so.simulate(game, x0, "open_loop", [belief, game.follower], [0, 5])
    res = so.simulate(game, x0, "open_loop", [belief, game.follower], [0, 5], backend="qp")
    assert res.status.ok
    assert rel_err(res.u_leader, ref.u_leader) <= QP["vs_lq_rel"]
    assert rel_err(res.u_follower, ref.u_follower) <= QP["vs_lq_rel"]
    assert abs(res.leader_cost - ref.leader_cost) <= QP["vs_lq_rel"] * abs(ref.leader_cost)


def test_simulate_qp_with_an_input_limited_true_follower() -> None:
    game, belief, x0 = random_game(52, 3, 1, 1, 12, 1.15)
    free = so.solve(game, x0).u_follower
    lim = 0.4 * float(np.max(np.abs(free)))
    limited = ConvexGame.from_lq(game, follower=dict(u_lower=[-lim], u_upper=[lim]))
    beliefs = [PlayerModel.from_quadratic(belief, "follower"),
               PlayerModel.from_quadratic(game.follower, "follower")]
    res = so.simulate(limited, x0, "open_loop", beliefs, [0, 5], backend="qp")
    assert res.status.ok
    assert np.max(np.abs(res.u_follower)) <= lim * (1 + 1e-9)
    assert np.any(np.isclose(np.abs(res.u_follower), lim, rtol=1e-7))
    # Each segment: the follower's controls are its box-constrained BR (scipy BVLS)
    # to the plan announced on that segment, from the segment's start state.
    for seg, start in zip(res.segments, [0, 5]):
        tail = game.remaining(start)
        ref = follower_box_br(tail, game.follower, seg.u_leader, seg.x[0], -lim, lim)
        assert rel_err(seg.u_follower, ref) <= QP["vs_independent_rel"]
        assert np.allclose(seg.x[0], res.x[start])
    np.testing.assert_allclose(res.x, limited.rollout(x0, res.u_leader, res.u_follower),
                               rtol=1e-10, atol=1e-10)


# --------------------------------------------------------------------------
# Statuses and bad input
# --------------------------------------------------------------------------

def test_status_map_covers_cvxpy_statuses() -> None:
    s = cp.settings
    expected = {s.OPTIMAL: so.Status.OPTIMAL, s.OPTIMAL_INACCURATE: so.Status.OPTIMAL_INACCURATE,
                s.INFEASIBLE: so.Status.INFEASIBLE, s.INFEASIBLE_INACCURATE: so.Status.INFEASIBLE,
                s.UNBOUNDED: so.Status.UNBOUNDED, s.UNBOUNDED_INACCURATE: so.Status.UNBOUNDED,
                s.INFEASIBLE_OR_UNBOUNDED: so.Status.INFEASIBLE,
                s.USER_LIMIT: so.Status.USER_LIMIT, s.SOLVER_ERROR: so.Status.SOLVER_ERROR}
    for raw, status in expected.items():
        assert qp_compile.map_status(raw) is status
    assert qp_compile.map_status("something new") is so.Status.SOLVER_ERROR


def _game_and_belief(seed: int = 61) -> tuple[Any, ...]:
    game, belief, x0 = random_game(seed, 2, 1, 1, 6, 1.1)
    return game, PlayerModel.from_quadratic(belief, "follower"), x0


def test_infeasible_constraints_give_status_infeasible_without_exception() -> None:
    game, bel, x0 = _game_and_belief()
    clash = LinearConstraint(C_u=[[1.0], [-1.0]], d=[-1.0, -1.0])  # u <= -1 and u >= 1
    for role in ("leader", "follower"):
        bad = ConvexGame.from_lq(game, **{role: dict(linear_constraints=(clash,))})
        with pytest.warns(RuntimeWarning, match="infeasible"):
            res = so.solve(bad, x0, backend="qp", belief=bel)
        assert res.status is so.Status.INFEASIBLE
        if role == "follower":  # the leader's QP solved; the true follower's QP did not
            assert res.stats.extra["follower_response"]["raw_status"] == "infeasible"
        assert np.all(np.isnan(res.u_leader)) and np.isnan(res.leader_cost)
    with pytest.warns(RuntimeWarning, match="infeasible"):
        uF, status = qp.follower_response_qp(bad, np.zeros((game.horizon, 1)), x0)
    assert status is so.Status.INFEASIBLE and np.all(np.isnan(uF))


def test_iteration_limit_gives_user_limit() -> None:
    game, bel, x0 = _game_and_belief()
    free = so.solve(game, x0).u_leader
    lim = 0.3 * float(np.max(np.abs(free)))
    limited = ConvexGame.from_lq(game, leader=dict(u_lower=[-lim], u_upper=[lim]))
    with pytest.warns(RuntimeWarning, match="user_limit"):
        res = so.solve(limited, x0, backend="qp", belief=bel, max_iter=1)
    assert res.status is so.Status.USER_LIMIT and np.all(np.isnan(res.x))


def test_solver_exceptions_map_to_status_or_backend_error() -> None:
    game, _, x0 = _game_and_belief()
    with mock.patch.object(cp.Problem, "solve", side_effect=cp.error.SolverError("boom")):
        with pytest.warns(RuntimeWarning, match="solver_error"):
            res = so.solve(game, x0, backend="qp")
    assert res.status is so.Status.SOLVER_ERROR and "boom" in res.stats.raw_status
    with mock.patch.object(cp.Problem, "solve", side_effect=RuntimeError("internal")):
        with pytest.raises(so.BackendError, match="internal"):
            so.solve(game, x0, backend="qp")


def test_bad_input_raises_game_error_naming_the_culprit() -> None:
    game, bel, x0 = _game_and_belief()
    backend = so.backends.get_backend("qp")
    limited_bel = bel.with_constraints(u_lower=[-1.0], u_upper=[1.0])
    convex = ConvexGame.from_lq(game)
    with pytest.raises(so.GameError, match="belief has inequality constraints"):
        so.solve(convex, x0, backend="qp", belief=limited_bel)
    with pytest.raises(so.GameError, match=r"by default the true follower\) has inequality"):
        # the default belief is the true follower: with limits it is no affine BR
        so.solve(ConvexGame.from_lq(game, follower=dict(u_upper=[1.0])), x0, backend="qp")
    with pytest.raises(so.GameError, match="x0 has 3 entries"):
        so.solve(game, [1.0, 2.0, 3.0], backend="qp")
    with pytest.raises(so.GameError, match="belief must be a QuadraticCost"):
        so.solve(game, x0, backend="qp", belief=bel)  # an LQGame's belief is a QuadraticCost
    with pytest.raises(so.GameError, match="feedback"):
        so.solve(game, x0, info="feedback", backend="qp")
    general = PlayerModel(stage_cost=lambda x, uL, uF, t: 0.0, terminal_cost=lambda x: 0.0)
    nonquad = convex.with_leader(general)
    assert not backend.accepts(nonquad, "open_loop")
    with pytest.raises(so.GameError, match="cannot solve this ConvexGame"):
        so.solve(nonquad, x0, backend="qp")
    with pytest.raises(so.GameError, match="quadratic players"):
        backend.plan(nonquad, x0, info="open_loop")
    callable_g = convex.with_leader(convex.leader.with_constraints(
        inequalities=lambda x, u, t: u - 1.0))
    assert not backend.accepts(callable_g, "open_loop")
    assert backend.accepts(game, "open_loop") and backend.accepts(convex, "open_loop")
    uL = np.zeros((game.horizon, 1))
    with pytest.raises(so.GameError, match="u_leader has shape"):
        qp.follower_response_qp(game, np.zeros((game.horizon + 1, 1)), x0)
    uL[2, 0] = np.nan
    with pytest.raises(so.GameError, match="u_leader has non-finite"):
        qp.follower_response_qp(game, uL, x0)
    with pytest.raises(so.GameError, match="quadratic"):
        qp.follower_response_qp(game, np.zeros((game.horizon, 1)), x0, general)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a good solve does not warn
        assert so.solve(convex, x0, backend="qp", belief=bel).status.ok
