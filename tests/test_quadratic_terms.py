"""Quadratic costs with linear and cross terms: x'Qx + u'Ru + 2x'Su + 2q'x + 2r'u.

Expected values come from a hand derivation (a 1-state, one-stage game), from
the sparse KKT reference of ``tests/reference.py`` (the whole open-loop
bilevel problem in multiple-shooting form, no recursion), from the definition
of the feedback equilibrium checked by simulation (``feedback_stage_gradients``)
and from the other backends.
"""

from __future__ import annotations

import re
import warnings

import numpy as np
import pytest
import reference
from hypothesis import given, settings
from strategies import games, random_affine_cost, random_affine_game, random_game
from tolerances import CASADI, FOLLOWERS, ILQ, LQCORE, MONTECARLO, QP, TERMS

import stackopt as so
from stackopt.lq.fse import _fse_affine, fse
from stackopt.lq.olse import _olse_maps_affine, olse_maps
from stackopt.lq.ops import ConditioningWarning
from stackopt.lq.response import nash_open_loop

# (seed, n, m_L, m_F, T, spectral radius): unstable games and long horizons included.
CASES = [(0, 3, 1, 1, 20, 0.9), (1, 4, 2, 1, 60, 1.5), (2, 3, 1, 2, 100, 3.5),
         (3, 2, 1, 1, 120, 3.5), (4, 5, 2, 2, 40, 2.5)]


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(np.asarray(a) - np.asarray(b)).max() / max(np.abs(b).max(), 1e-300))


def _hand_game() -> so.LQGame:
    return so.LQGame(1.0, 1.0, 1.0,
                     so.QuadraticCost(1.0, 1.0, 1.0, S=0.5, q_terminal=-2.0),
                     so.QuadraticCost(0.0, 1.0, 1.0, r=1.0), horizon=1)


# --------------------------------------------------------------------------
# A game solved by hand
# --------------------------------------------------------------------------

@pytest.mark.parametrize("info", ["open_loop", "feedback"])
def test_one_stage_game_solved_by_hand(info: str) -> None:
    r"""x_1 = x_0 + u^L + u^F, x_0 = 1, T = 1.

    Follower: :math:`J^F = (u^F)^2 + 2 u^F + x_1^2` (R = 1, r = 1, Q_T = 1).
    :math:`\partial_{u^F}`: :math:`2u^F + 2 + 2x_1 = 0`, so
    :math:`u^F = -(x_0 + u^L + 1)/2` and :math:`x_1 = (x_0 + u^L - 1)/2`.
    Leader: :math:`J^L = x_0^2 + (u^L)^2 + x_0 u^L + x_1^2 - 4 x_1`
    (Q = 1, R = 1, S = 0.5, Q_T = 1, q_T = -2).  Substituting,
    :math:`\partial_{u^L} J^L = 2u^L + x_0 + x_1 - 2 = 2.5 u^L + 1.5 x_0 - 2.5`,
    so :math:`u^L = 1 - 0.6 x_0`: at :math:`x_0 = 1`, :math:`u^L = 0.4`,
    :math:`u^F = -1.2`, :math:`x_1 = 0.2`, :math:`J^L = 1 + 1.25 \cdot 0.16 - 0.4 = 0.8`,
    :math:`J^F = 1.44 - 2.4 + 0.04 = -0.92`.  One stage: OL and FB coincide;
    the FB policies are :math:`u^L = 1 - 0.6 x` and
    :math:`u^F = -0.5 - 0.5 (x + u^L)` (:math:`k^L = 1, K^L = 0.6, k^F = -0.5, K^F = 0.5`).
    """
    r = so.solve(_hand_game(), 1.0, info=info)
    assert r.status == so.Status.OPTIMAL
    tol = TERMS["hand_abs"]
    assert r.u_leader[0, 0] == pytest.approx(0.4, abs=tol)
    assert r.u_follower[0, 0] == pytest.approx(-1.2, abs=tol)
    assert r.x[1, 0] == pytest.approx(0.2, abs=tol)
    assert r.leader_cost == pytest.approx(0.8, abs=tol)
    assert r.follower_cost == pytest.approx(-0.92, abs=tol)
    if info == "feedback":
        assert r.leader_policy(0, [3.0])[0] == pytest.approx(1 - 0.6 * 3.0, abs=tol)
        assert r.follower_policy(0, [3.0], [2.0])[0] == pytest.approx(-0.5 - 0.5 * 5.0,
                                                                      abs=tol)


@pytest.mark.parametrize("backend", [pytest.param("casadi", marks=pytest.mark.casadi),
                                     pytest.param("qp", marks=pytest.mark.qp)])
def test_one_stage_game_by_other_backends(backend: str) -> None:
    """The hand-derived plan (u^L = 0.4, J^L = 0.8) by the KKT backends."""
    r = so.solve(_hand_game(), 1.0, backend=backend)
    assert r.status == so.Status.OPTIMAL
    assert r.u_leader[0, 0] == pytest.approx(0.4, abs=CASADI["feasibility_abs"] * 10)
    assert r.leader_cost == pytest.approx(0.8, abs=CASADI["feasibility_abs"] * 10)


# --------------------------------------------------------------------------
# Costs: definition, evaluation, validation
# --------------------------------------------------------------------------

def test_cost_evaluation_sums_every_term() -> None:
    """total and segment against the stage formula written out term by term."""
    rng = np.random.default_rng(5)
    n, m, T = 3, 2, 7
    c = random_affine_cost(rng, n, m)
    x, u = rng.standard_normal((T + 1, n)), rng.standard_normal((T, m))
    stages = [x[t] @ c.Q @ x[t] + u[t] @ c.R @ u[t] + 2 * x[t] @ c.S @ u[t] + 2 * c.q @ x[t]
              + 2 * c.r @ u[t] for t in range(T)]
    terminal = x[T] @ c.Q_terminal @ x[T] + 2 * c.q_terminal @ x[T]
    assert c.total(x, u) == pytest.approx(sum(stages) + terminal, rel=TERMS["cost_rel"])
    assert c.segment(x, u, 0, 3) == pytest.approx(sum(stages[:3]), rel=TERMS["cost_rel"])
    assert c.segment(x, u, 3) == pytest.approx(sum(stages[3:]) + terminal, rel=TERMS["cost_rel"])
    model = so.PlayerModel.from_quadratic(c, "follower")
    assert model.segment(x, np.zeros((T, 1)), u) == pytest.approx(c.total(x, u),
                                                                   rel=TERMS["cost_rel"])
    assert model.stage_value(x[0], np.zeros(1), u[0], 0) == pytest.approx(
        stages[0], rel=TERMS["cost_rel"])


def test_zero_terms_are_the_papers_cost() -> None:
    """Explicit zero terms give exactly the numbers of the cost without them."""
    game, belief, x0 = random_game(7, 3, 1, 1, 30, 1.3)
    zeros = so.QuadraticCost(game.follower.Q, game.follower.R, game.follower.Q_terminal,
                             S=np.zeros((3, 1)), q=np.zeros(3), r=0.0, q_terminal=np.zeros(3))
    assert zeros.is_plain and not zeros.has_affine_terms
    assert repr(zeros) == (f"QuadraticCost(Q={zeros.Q!r}, R={zeros.R!r}, "
                           f"Q_terminal={zeros.Q_terminal!r})")
    assert "q_terminal=" in repr(random_affine_cost(np.random.default_rng(0), 2, 1))
    other = game.with_follower(zeros)
    for info in ("open_loop", "feedback"):
        a, b = so.solve(game, x0, info=info), so.solve(other, x0, info=info)
        assert np.array_equal(a.u_leader, b.u_leader) and a.leader_cost == b.leader_cost
        assert a.stats.method == b.stats.method


def test_lifted_paths_reduce_to_the_papers_recursions() -> None:
    """On costs without the terms, the lifted OLSE and the affine FSE give the paper's."""
    for seed in range(3):
        game, belief, x0 = random_game(seed, 4, 2, 1, 50, 2.0)
        Z0 = np.concatenate([x0, np.zeros(4)])[:, None]
        plain = olse_maps(game, belief, Z0=Z0)
        lifted = _olse_maps_affine(game, belief, "recursion", Z0)
        assert _rel(lifted.L, plain.L) <= LQCORE["core_vs_reference"]
        assert np.abs(lifted.L_offset).max() == 0.0
        ref, aff = fse(game, belief), _fse_affine(game, belief)
        assert _rel(aff.K_leader, ref.K_leader) <= LQCORE["fb_vs_reference"]
        assert _rel(aff.K_follower, ref.K_follower) <= LQCORE["fb_vs_reference"]


@pytest.mark.parametrize("kwargs, role, message", [
    ({"S": np.ones((2, 1))}, "follower", "follower.S has shape (2, 1), expected (3, 1)"),
    ({"q": [1.0, 2.0]}, "follower", "follower.q has 2 entries, expected 3"),
    ({"r": [1.0, 2.0]}, "leader", "leader.r has 2 entries, expected 1"),
    ({"q_terminal": np.ones(4)}, "leader", "leader.q_terminal has 4 entries, expected 3"),
    ({"S": [[3.0], [0.0], [0.0]]}, "follower",
     "follower: the stage block [[Q, S], [S^T, R]] is not positive semidefinite"),
    ({"q": [1e200, 0.0, 0.0]}, "leader", "leader.q has an entry of magnitude 1e+200"),
])
def test_validation_names_the_role(kwargs: dict, role: str, message: str) -> None:
    base = so.QuadraticCost(np.eye(3), 1.0, **kwargs)
    plain = so.QuadraticCost(np.eye(3), 1.0)
    costs = {"leader": plain, "follower": plain, role: base}
    with pytest.raises(so.GameError, match=re.escape(message)):
        so.LQGame(np.eye(3), np.ones(3), np.ones(3), costs["leader"], costs["follower"], 5)


def test_non_convex_belief_and_bad_entries() -> None:
    game, _, x0 = random_game(0, 3, 1, 1, 5, 1.0)
    bad = so.QuadraticCost(np.eye(3), 1.0, S=[[2.0], [0.0], [0.0]])
    with pytest.raises(so.GameError, match=r"belief: the stage block"):
        so.solve(game, x0, belief=bad)
    with pytest.raises(so.GameError, match=r"QuadraticCost.S has non-finite"):
        so.QuadraticCost(np.eye(3), 1.0, S=[np.nan, 0.0, 0.0])
    with pytest.raises(so.GameError, match=r"QuadraticCost.r must be numeric"):
        so.QuadraticCost(np.eye(3), 1.0, r="1")


def test_batch_formula_refuses_the_terms() -> None:
    game, belief, x0 = random_affine_game(0, 3, 1, 1, 5, 1.0)
    with pytest.raises(so.GameError, match="method='batch'"):
        so.solve(game, x0, method="batch")


# --------------------------------------------------------------------------
# The closed form against the independent references
# --------------------------------------------------------------------------

@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("with_belief", [False, True])
def test_open_loop_matches_sparse_kkt_reference(case: tuple, with_belief: bool) -> None:
    game, belief, x0 = random_affine_game(*case)
    b = belief if with_belief else None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConditioningWarning)
        r = so.solve(game, x0, belief=b)
    assert r.status == so.Status.OPTIMAL, r.residuals
    plan = reference.olse(game, belief if with_belief else game.follower, x0)
    assert _rel(r.u_leader, plan) <= LQCORE["core_vs_reference"]
    x, uF = reference.follower_response(game, game.follower, plan, x0)
    assert _rel(r.u_follower, uF) <= LQCORE["core_vs_reference"]
    assert r.leader_cost == pytest.approx(game.leader.total(x, plan),
                                          rel=LQCORE["core_vs_reference"], abs=1e-9)
    assert r.follower_cost == pytest.approx(game.follower.total(x, uF),
                                            rel=LQCORE["core_vs_reference"], abs=1e-9)


@settings(max_examples=25, deadline=None)
@given(games(max_n=5, max_T=40, max_radius=3.5, make=random_affine_game))
def test_open_loop_property_against_the_reference(drawn: tuple) -> None:
    """Random games (1..5 states, horizons up to 40, spectral radius up to 3.5), any belief."""
    game, belief, x0 = drawn
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConditioningWarning)
        r = so.solve(game, x0, belief=belief)
    assert r.status == so.Status.OPTIMAL, r.residuals
    plan = reference.olse(game, belief, x0)
    assert _rel(r.u_leader, plan) <= LQCORE["core_vs_reference"]


@pytest.mark.parametrize("case", CASES)
def test_feedback_is_a_stagewise_stackelberg_equilibrium(case: tuple) -> None:
    """At every checked stage and state, neither player gains by a one-stage deviation."""
    game, _, x0 = random_affine_game(*case)
    r = so.solve(game, x0, info="feedback")
    assert r.status == so.Status.OPTIMAL, r.residuals
    rng = np.random.default_rng(case[0])
    T = game.horizon
    for t in (0, T // 2, T - 1):
        x = r.x[t] + rng.standard_normal(game.n)
        uL = r.leader_policy(t, x) + rng.standard_normal(game.m_leader)
        gF, gL = reference.feedback_stage_gradients(game, r.leader_policy, r.follower_policy,
                                                    game.follower, t, x, uL)
        assert gF <= TERMS["stage_gradient_rel"] and gL <= TERMS["stage_gradient_rel"]
    # The policies reproduce the realized play exactly.
    for t in range(T):
        assert np.allclose(r.leader_policy(t, r.x[t]), r.u_leader[t], rtol=1e-12, atol=1e-12)
        assert np.allclose(r.follower_policy(t, r.x[t], r.u_leader[t]), r.u_follower[t],
                           rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("case", CASES[:3])
def test_feedback_under_a_belief(case: tuple) -> None:
    """The leader's policy is the FSE against the belief; the TRUE follower best-responds."""
    game, belief, x0 = random_affine_game(*case)
    r = so.solve(game, x0, info="feedback", belief=belief)
    assert r.status == so.Status.OPTIMAL, r.residuals
    planned = so.solve(game.with_follower(belief), x0, info="feedback")
    assert _rel(r.K_leader, planned.K_leader) <= LQCORE["same_operations"]
    assert _rel(r.k_leader, planned.k_leader) <= LQCORE["same_operations"]
    T = game.horizon
    for t in (0, T // 2, T - 1):
        gF, _ = reference.feedback_stage_gradients(game, r.leader_policy, r.follower_policy,
                                                   game.follower, t, r.x[t], r.u_leader[t])
        assert gF <= TERMS["stage_gradient_rel"]


def test_plain_truth_with_a_belief_that_has_terms_and_back() -> None:
    """Mixed cases: only the belief, or only the TRUE follower, has the terms."""
    game, _, x0 = random_game(3, 3, 1, 1, 25, 1.8)
    belief = random_affine_cost(np.random.default_rng(9), 3, 1)
    for info in ("open_loop", "feedback"):
        r = so.solve(game, x0, info=info, belief=belief)
        assert r.status == so.Status.OPTIMAL, r.residuals
        truth_terms = game.with_follower(belief)
        r2 = so.solve(truth_terms, x0, info=info, belief=game.follower)
        assert r2.status == so.Status.OPTIMAL, r2.residuals
    plan = reference.olse(truth_terms, game.follower, x0)
    r2 = so.solve(truth_terms, x0, belief=game.follower)
    assert _rel(r2.u_leader, plan) <= LQCORE["core_vs_reference"]
    _, uF = reference.follower_response(truth_terms, belief, plan, x0)
    assert _rel(r2.u_follower, uF) <= LQCORE["core_vs_reference"]


def test_a_wrong_affine_play_is_not_optimal() -> None:
    """The pipeline grades the TRUE follower's KKT conditions with its linear terms."""
    game, _, x0 = random_affine_game(1, 3, 1, 1, 10, 1.2)
    from stackopt.backends.lq import lq_strategy
    from stackopt.residuals.lq import follower_open_loop_residuals

    strategy, _ = lq_strategy(game, x0, "open_loop", (game.follower,))
    assert strategy.u_follower is not None
    strategy.u_follower = strategy.u_follower + 1e-3  # not the best response
    res = follower_open_loop_residuals(game.A, game.B_follower, game.follower, strategy.x,
                                       strategy.u_follower, strategy.costate)
    assert res["follower_stationarity"] > 1e-6


# --------------------------------------------------------------------------
# Cross-backend agreement
# --------------------------------------------------------------------------

BACKENDS = [pytest.param("casadi", marks=pytest.mark.casadi),
            pytest.param("qp", marks=pytest.mark.qp)]
_VS_LQ = {"casadi": CASADI["vs_lq_rel"], "qp": QP["vs_lq_rel"]}


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("case", [(10, 3, 1, 1, 8, 1.4), (11, 2, 2, 1, 12, 3.5),
                                  (12, 4, 1, 2, 6, 0.8)])
@pytest.mark.parametrize("with_belief", [False, True])
def test_kkt_backends_agree_with_the_closed_form(backend: str, case: tuple,
                                                 with_belief: bool) -> None:
    game, belief, x0 = random_affine_game(*case)
    b = belief if with_belief else None
    exact = so.solve(game, x0, belief=b)
    r = so.solve(game, x0, belief=b, backend=backend)
    assert r.status == so.Status.OPTIMAL, r.residuals
    tol = _VS_LQ[backend]
    assert _rel(r.u_leader, exact.u_leader) <= tol
    assert _rel(r.u_follower, exact.u_follower) <= tol
    assert r.leader_cost == pytest.approx(exact.leader_cost, rel=tol, abs=tol)


@pytest.mark.casadi
@pytest.mark.qp
def test_constrained_game_with_terms_casadi_vs_qp() -> None:
    """Active leader bounds and a bounded TRUE follower: no closed form, the backends agree."""
    game, belief, x0 = random_affine_game(20, 3, 1, 1, 8, 1.3)
    free = so.solve(game, x0)
    cap = 0.5 * float(np.abs(free.u_leader).max())
    cgame = game.to_convex(leader={"u_lower": -cap, "u_upper": cap})
    rq = so.solve(cgame, x0, backend="qp")
    rc = so.solve(cgame, x0, backend="casadi")
    assert rq.status == so.Status.OPTIMAL and rc.status == so.Status.OPTIMAL
    assert np.isclose(np.abs(rq.u_leader).max(), cap)  # the bounds bind
    assert _rel(rc.u_leader, rq.u_leader) <= CASADI["vs_qp_rel"]
    assert rc.leader_cost == pytest.approx(rq.leader_cost, rel=CASADI["vs_qp_rel"])
    fgame = game.to_convex(follower={"u_lower": -0.1, "u_upper": 0.1})
    rq = so.solve(fgame, x0, backend="qp", belief=so.PlayerModel.from_quadratic(
        game.follower, "follower"))
    rc = so.solve(fgame, x0, backend="casadi", belief=so.PlayerModel.from_quadratic(
        game.follower, "follower"))
    assert rq.status.ok and rc.status.ok
    assert _rel(rc.u_follower, rq.u_follower) <= CASADI["follower_br_rel"]


@pytest.mark.parametrize("info", ["open_loop", "feedback"])
def test_belief_updates_predict_the_true_model_exactly(info: str) -> None:
    """MMAE with affine models: the TRUE model's one-step predictions are the realized states."""
    game, other, x0 = random_affine_game(3, 3, 1, 1, 30, 1.5)
    est = so.MMAE({"truth": game.follower, "other": other})
    r = so.simulate_periodic(game, x0, info, 5, policy=est)
    assert r.status == so.Status.OPTIMAL
    scale = max(1.0, float(np.abs(r.x).max()))
    assert est.residual_history[:, 0].max() <= MONTECARLO["true_residual_abs"] * scale
    assert est.residual_history[:, 1].max() > 1e-6  # the other model is told apart


def test_follower_response_with_terms_on_time_varying_dynamics() -> None:
    """Per-step dynamics: the affine response against the sparse KKT reference."""
    game, _, x0 = random_affine_game(6, 3, 1, 1, 15, 2.0)
    T = game.horizon
    scale = 1.0 + 0.1 * np.arange(T)[:, None, None]
    A = game.A[None] * scale
    BL = np.broadcast_to(game.B_leader, (T, 3, 1))
    BF = np.broadcast_to(game.B_follower, (T, 3, 1))
    plan = np.random.default_rng(1).standard_normal((T, 1))
    play = nash_open_loop(A, BL, (BF,), (game.follower,), plan, x0)
    x, uF = reference.follower_response_tv(A, BL, BF, game.follower, plan, x0)
    assert _rel(play.u_stacked, uF) <= LQCORE["core_vs_reference"]
    assert _rel(play.x, x) <= LQCORE["core_vs_reference"]


@pytest.mark.casadi
@pytest.mark.qp
def test_time_varying_game_with_terms_casadi_vs_qp() -> None:
    """Per-step dynamics (no closed form): the two KKT backends agree."""
    game, belief, x0 = random_affine_game(21, 3, 1, 1, 8, 1.6)
    T = game.horizon
    A = game.A[None] * (1.0 + 0.05 * np.arange(T)[:, None, None])
    cgame = so.ConvexGame(A, np.stack([game.B_leader] * T), np.stack([game.B_follower] * T),
                          so.PlayerModel.from_quadratic(game.leader, "leader"),
                          so.PlayerModel.from_quadratic(game.follower, "follower"), T)
    model = so.PlayerModel.from_quadratic(belief, "follower")
    rq = so.solve(cgame, x0, backend="qp", belief=model)
    rc = so.solve(cgame, x0, backend="casadi", belief=model)
    assert rq.status == so.Status.OPTIMAL and rc.status == so.Status.OPTIMAL
    assert _rel(rc.u_leader, rq.u_leader) <= CASADI["vs_qp_rel"]
    assert _rel(rc.u_follower, rq.u_follower) <= CASADI["vs_qp_rel"]
    # The realized follower is the TRUE one's best response (the reference's sparse KKT).
    _, uF = reference.follower_response_tv(cgame.A, cgame.B_leader, cgame.B_follower,
                                           game.follower, rq.u_leader, x0)
    assert _rel(rq.u_follower, uF) <= QP["vs_independent_rel"]


@pytest.mark.casadi
@pytest.mark.parametrize("case", [(4, 3, 1, 1, 10, 1.5), (5, 2, 2, 1, 15, 3.5)])
def test_iterated_lq_feedback_agrees_with_the_closed_form(case: tuple) -> None:
    """ilq on the game (and on its convex form) reaches the affine FSE of the lq backend."""
    game, belief, x0 = random_affine_game(*case)
    exact = so.solve(game, x0, info="feedback", belief=belief)
    for g in (game, game.to_convex()):
        b = belief if g is game else so.PlayerModel.from_quadratic(belief, "follower")
        r = so.solve(g, x0, info="feedback", backend="ilq", belief=b)
        assert r.status == so.Status.OPTIMAL, r.residuals
        assert _rel(r.u_leader, exact.u_leader) <= ILQ["vs_fse_rel"]
        assert _rel(r.u_follower, exact.u_follower) <= ILQ["vs_fse_rel"]
        assert r.leader_cost == pytest.approx(exact.leader_cost, rel=ILQ["vs_fse_rel"])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_k_followers_with_cross_terms_each_play_their_best_response(seed: int) -> None:
    """The lifted Nash sweep (per-follower costate maps) against each follower's own BR."""
    rng = np.random.default_rng(seed)
    n, T, ms = 3, 12, (1, 2, 1)
    A = rng.standard_normal((n, n))
    A *= 1.3 / np.max(np.abs(np.linalg.eigvals(A)))
    BL, Bs = rng.standard_normal((n, 1)), tuple(rng.standard_normal((n, m)) for m in ms)
    costs = tuple(random_affine_cost(rng, n, m) for m in ms)
    plan, x0 = rng.standard_normal((T, 1)), rng.standard_normal(n)
    play = nash_open_loop(A, BL, Bs, costs, plan, x0)
    for j, (B, cost) in enumerate(zip(Bs, costs)):
        # follower j facing the leader and the other followers as a known drive
        drive_B = np.hstack([BL] + [Bs[i] for i in range(len(ms)) if i != j])
        drive_u = np.hstack([plan] + [play.u[i] for i in range(len(ms)) if i != j])
        best = nash_open_loop(A, drive_B, (B,), (cost,), drive_u, x0)
        assert _rel(play.u[j], best.u_stacked) <= FOLLOWERS["nash_vs_best_response"]
        assert _rel(play.p[j], best.p_stacked) <= FOLLOWERS["nash_vs_best_response"]
        assert _rel(play.x, best.x) <= FOLLOWERS["nash_vs_best_response"]
