"""The CasADi KKT backend: constrained and non-quadratic games checked independently.

Independent checks: the follower's own convex program solved by cvxpy/Clarabel
at the leader's plan reproduces ``u_follower``, and no feasible perturbation
of ``u_leader`` (the follower re-solving by cvxpy) lowers the leader's cost.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from strategies import random_game
from tolerances import CASADI

import stackopt as so
from stackopt.games.convex import ConvexGame, as_convex
from stackopt.games.player import LinearConstraint, PlayerModel
from stackopt.lq.ops import ConditioningWarning
from stackopt.lq.response import nash_open_loop

ca = pytest.importorskip("casadi")
pytestmark = pytest.mark.casadi

from stackopt.backends.casadi.homotopy import remaining  # noqa: E402
from stackopt.backends.casadi.kkt import CasadiKKTBackend  # noqa: E402
from stackopt.backends.casadi.solver import (  # noqa: E402
    DEFAULT_SCHEDULE,
    REFINE_SCHEDULE,
    STATUS_MAP,
    map_status,
)


def rel_err(a: Any, b: Any) -> float:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return float(np.max(np.abs(a - b)) / max(float(np.max(np.abs(b))), 1e-300))


def psd_root(M: np.ndarray) -> np.ndarray:
    w, V = np.linalg.eigh(0.5 * (M + M.T))
    return (V * np.sqrt(np.clip(w, 0.0, None))) @ V.T


# -- an independent follower: its own convex program in cvxpy ---------------------------

def follower_cvxpy(game: ConvexGame, uL: np.ndarray, x0: np.ndarray,
                   model: PlayerModel | None = None,
                   cost: Callable[[Any, Any, Any], Any] | None = None,
                   extra: Callable[[Any, Any], list] | None = None) -> np.ndarray:
    """The follower's best response by cvxpy: quadratic ``model`` or a cvxpy ``cost(x, u, uL)``."""
    import cvxpy as cp

    model = game.follower if model is None else model
    T, n, mF = game.horizon, game.n, game.m_follower
    x, u = cp.Variable((T + 1, n)), cp.Variable((T, mF))
    cons = [x[0] == x0]
    for t in range(T):
        cons.append(x[t + 1] == game.A_at(t) @ x[t] + game.B_leader_at(t) @ uL[t]
                    + game.B_follower_at(t) @ u[t])
    lo, hi = model.lower(mF), model.upper(mF)
    for i in range(mF):
        if np.isfinite(lo[i]):
            cons.append(u[:, i] >= lo[i])
        if np.isfinite(hi[i]):
            cons.append(u[:, i] <= hi[i])
    for con in model.linear_constraints:
        for t in range(T):
            row = con.state_matrix(n) @ x[t] + con.C_u @ u[t]
            cons.append(row == con.d if con.equality else row <= con.d)
    if extra is not None:
        cons += extra(x, u)
    if cost is None:
        q = model.quadratic
        assert q is not None
        SQ, SR, ST = psd_root(q.Q), psd_root(q.R), psd_root(q.Q_terminal)
        obj = sum(cp.sum_squares(SQ @ x[t]) + cp.sum_squares(SR @ u[t]) for t in range(T))
        obj += cp.sum_squares(ST @ x[T])
    else:
        obj = cost(x, u, uL)
    prob = cp.Problem(cp.Minimize(obj), cons)
    # Tight first; at a degenerate (weakly active) bound Clarabel may stop "inaccurate" there,
    # then its 1e-10 run is the reference.
    for tol in (1e-12, 1e-10):
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", "Solution may be inaccurate", UserWarning)
            prob.solve(solver="CLARABEL", tol_gap_abs=tol, tol_gap_rel=tol, tol_feas=tol)
        if prob.status == "optimal":
            break
    assert prob.status == "optimal", prob.status
    return np.asarray(u.value)


def assert_no_cheaper_plan(game: ConvexGame, res: so.Result, x0: np.ndarray,
                           br: Callable[[np.ndarray], np.ndarray], seed: int = 0,
                           directions: int = 4) -> None:
    """No random feasible perturbation of u_leader, the follower re-solving, is cheaper."""
    rng = np.random.default_rng(seed)
    mL = game.m_leader
    lo, hi = game.leader.lower(mL), game.leader.upper(mL)

    def leader_cost(uL: np.ndarray) -> float:
        uF = br(uL)
        return game.leader_cost(game.rollout(x0, uL, uF), uL, uF)

    base = leader_cost(res.u_leader)
    assert base == pytest.approx(res.leader_cost, rel=1e-6)
    scale = max(1.0, float(np.max(np.abs(res.u_leader))))
    for size in (1e-2, 1e-3):
        for _ in range(directions):
            d = rng.standard_normal(res.u_leader.shape)
            uL = np.clip(res.u_leader + size * scale * d / np.max(np.abs(d)), lo, hi)
            assert leader_cost(uL) >= base - CASADI["perturbation_rel"] * max(1.0, abs(base))


def assert_kkt_residuals(res: so.Result, scale: float) -> None:
    r = res.residuals
    assert r["follower_stationarity"] <= CASADI["kkt_rel"] * scale
    assert r["complementarity"] <= CASADI["kkt_rel"] * scale
    assert max(r["leader_feasibility"], r["follower_feasibility"]) <= CASADI["feasibility_abs"]
    assert r["dual_feasibility"] <= CASADI["feasibility_abs"]
    assert r["dynamics"] <= 1e-10 * max(1.0, float(np.max(np.abs(res.x))))


def limited_game(seed: int, frac: float = 0.5, **follower: Any) -> tuple[ConvexGame, Any,
                                                                         np.ndarray]:
    """An LQ game whose follower has input limits at ``frac`` of its free maximum (binding)."""
    lq, belief, x0 = random_game(seed, 3, 1, 2, 8, 1.1)
    free = so.solve(lq, x0)
    x0 = x0 / float(np.max(np.abs(free.u_follower)))  # free follower: max |u| = 1
    game = ConvexGame.from_lq(lq, follower=dict(u_lower=[-frac] * 2, u_upper=[frac] * 2,
                                                **follower))
    return game, belief, x0


# -- follower constraints active ----------------------------------------------------------

@pytest.mark.qp
@pytest.mark.parametrize("seed", range(3))
def test_follower_limits_active_verified_by_cvxpy(seed: int) -> None:
    game, belief, x0 = limited_game(seed)
    res = so.solve(game, x0, backend="casadi")
    assert res.status.ok and res.stats.method == "kkt_mpcc_scholtes"
    assert np.any(np.isclose(np.abs(res.u_follower), 0.5, atol=1e-7))  # binding
    uF = follower_cvxpy(game, res.u_leader, x0)
    assert rel_err(res.u_follower, uF) <= CASADI["follower_br_rel"]
    assert_kkt_residuals(res, max(1.0, abs(res.follower_cost)))
    assert_no_cheaper_plan(game, res, x0, lambda uL: follower_cvxpy(game, uL, x0), seed)
    # A belief != truth: the reported follower is the TRUE follower's response to the plan.
    bres = so.solve(game, x0, backend="casadi", belief=game.follower.with_quadratic(belief))
    assert bres.status.ok and not bres.stats.extra["belief_is_truth"]
    assert rel_err(bres.u_follower, follower_cvxpy(game, bres.u_leader, x0)) \
        <= CASADI["follower_br_rel"]
    # and the leader's plan is optimal against the belief's (constrained) response
    bmodel = game.follower.with_quadratic(belief)
    planned = so.solve(game.with_follower(bmodel), x0, backend="casadi")
    assert rel_err(bres.u_leader, planned.u_leader) <= 1e-9


@pytest.mark.qp
def test_follower_state_equality_and_nonlinear_constraints_verified_by_cvxpy() -> None:
    import cvxpy as cp

    lq, _, x0 = random_game(7, 3, 1, 2, 8, 1.1)
    x0 = 3 * x0
    # a state constraint on the follower's stage rows, an equality row, and a disc g(u) <= 0
    state_row = LinearConstraint(C_u=[[0.0, 0.0]], C_x=[[1.0, 0.0, 0.0]], d=[1.0])
    free = so.solve(lq, x0)
    r2 = 0.5 * float(np.max(np.sum(free.u_follower ** 2, axis=1)))
    game = ConvexGame.from_lq(lq, follower=dict(
        linear_constraints=(LinearConstraint(C_u=[[1.0, -1.0]], d=[0.1], equality=True),),
        inequalities=lambda x, u, t: ca.sumsqr(u) - r2))
    res = so.solve(game, x0, backend="casadi")
    assert res.status.ok
    assert np.max(np.sum(res.u_follower ** 2, axis=1)) == pytest.approx(r2, rel=1e-6)
    np.testing.assert_allclose(res.u_follower @ [1.0, -1.0], 0.1, atol=1e-9)

    def disc(x: Any, u: Any) -> list:
        return [cp.sum_squares(u[t]) <= r2 for t in range(game.horizon)]

    uF = follower_cvxpy(game, res.u_leader, x0, extra=disc)
    assert rel_err(res.u_follower, uF) <= CASADI["follower_br_rel"]
    assert_no_cheaper_plan(game, res, x0, lambda uL: follower_cvxpy(game, uL, x0, extra=disc),
                           directions=3)
    # the state row: the follower keeps x_t[0] <= 1 where it can (t >= 1; x_0 is given)
    x0s = x0.copy()
    x0s[0] = min(x0s[0], 0.5)
    sgame = ConvexGame.from_lq(lq, follower=dict(linear_constraints=(state_row,)))
    sres = so.solve(sgame, x0s, backend="casadi")
    assert sres.status.ok
    assert np.all(sres.x[:-1, 0] <= 1.0 + 1e-8)
    assert rel_err(sres.u_follower, follower_cvxpy(sgame, sres.u_leader, x0s)) \
        <= CASADI["follower_br_rel"]


# -- a non-quadratic convex game ------------------------------------------------------------

def _pseudo_huber(z: Any, delta: float = 0.5) -> Any:
    return ca.sum1(delta ** 2 * (ca.sqrt(1 + (z / delta) ** 2) - 1))


def _lse(*terms: Any) -> Any:
    return ca.log(sum(ca.exp(t) for t in terms))


def nonquadratic_game() -> ConvexGame:
    """Pseudo-Huber tracking leader; log-sum-exp follower coupled to u_leader, input limits."""
    A = np.array([[1.0, 0.3], [0.0, 1.0]])

    def ref(t: int) -> np.ndarray:
        return np.array([np.sin(0.5 * t), 0.0])

    leader = PlayerModel(
        stage_cost=lambda x, uL, uF, t: _pseudo_huber(x - ref(t)) + 0.5 * ca.sumsqr(uL),
        terminal_cost=lambda x: 5 * _pseudo_huber(x))
    follower = PlayerModel(
        stage_cost=lambda x, uL, uF, t: (_lse(x[0] - 1, -x[0] - 1, 0) + 2 * ca.sumsqr(uF)
                                         + 0.5 * ca.sumsqr(uF - 0.5 * uL)),
        terminal_cost=lambda x: _lse(x[1], -x[1]),
        u_lower=[-0.15], u_upper=[0.15])
    return ConvexGame(A, [[0.05], [0.3]], [[0.3], [0.1]], leader, follower, horizon=10)


def follower_cvxpy_nonquadratic(game: ConvexGame, uL: np.ndarray, x0: np.ndarray) -> np.ndarray:
    import cvxpy as cp

    def cost(x: Any, u: Any, uL: np.ndarray) -> Any:
        T = game.horizon
        total = sum(cp.log_sum_exp(cp.hstack([x[t, 0] - 1, -x[t, 0] - 1, 0]))
                    + 2 * cp.sum_squares(u[t]) + 0.5 * cp.sum_squares(u[t] - 0.5 * uL[t])
                    for t in range(T))
        return total + cp.log_sum_exp(cp.hstack([x[T, 1], -x[T, 1]]))

    return follower_cvxpy(game, uL, x0, cost=cost)


@pytest.mark.qp
def test_nonquadratic_game_residuals_and_perturbations() -> None:
    game = nonquadratic_game()
    x0 = np.array([2.0, -1.0])
    res = so.solve(game, x0, backend="casadi")
    assert res.status.ok
    assert np.any(np.isclose(np.abs(res.u_follower), 0.15, atol=1e-7))  # limits bind
    assert_kkt_residuals(res, max(1.0, abs(res.follower_cost)))
    uF = follower_cvxpy_nonquadratic(game, res.u_leader, x0)
    assert rel_err(res.u_follower, uF) <= CASADI["follower_br_rel"]
    assert_no_cheaper_plan(game, res, x0,
                           lambda uL: follower_cvxpy_nonquadratic(game, uL, x0), directions=3)
    # numeric costs of the result are the game's own functions along the realized play
    assert res.leader_cost == pytest.approx(game.leader_cost(res.x, res.u_leader,
                                                             res.u_follower), rel=1e-12)


# -- bad input: a clear answer ----------------------------------------------------------------

_INFEASIBLE = (LinearConstraint(C_u=[[1.0], [-1.0]], d=[-1.0, -1.0]),)  # u <= -1 and u >= 1


@pytest.mark.parametrize("role", ["leader", "follower"])
def test_infeasible_constraints_give_status_infeasible(role: str) -> None:
    lq, _, x0 = random_game(0, 2, 1, 1, 6, 1.1)
    game = ConvexGame.from_lq(lq, **{role: dict(linear_constraints=_INFEASIBLE)})
    with pytest.warns(RuntimeWarning, match="infeasible"):
        res = so.solve(game, x0, backend="casadi")
    assert res.status is so.Status.INFEASIBLE and not res.status.ok
    assert res.stats.raw_status == "Infeasible_Problem_Detected"
    assert np.all(np.isnan(res.u_leader)) and np.isnan(res.leader_cost)


def _general(stage: Callable[..., Any], terminal: Callable[..., Any] = ca.sumsqr,
             **kw: Any) -> PlayerModel:
    return PlayerModel(stage_cost=stage, terminal_cost=terminal, **kw)


@pytest.mark.parametrize(("role", "model", "match"), [
    ("leader", _general(lambda x, uL, uF, t: ca.vertcat(uL, uL)),
     r"leader.stage_cost \(stage t=0\) must return a scalar, got shape \(2, 1\)"),
    ("follower", _general(lambda x, uL, uF, t: ca.sumsqr(uF), lambda x: x),
     r"follower.terminal_cost must return a scalar, got shape \(2, 1\)"),
    ("follower", _general(lambda x, uL, uF, t: "cost"),
     r"follower.stage_cost \(stage t=0\) must return a scalar CasADi expression, got str"),
    ("follower", _general(lambda x, uL, uF, t: x @ np.ones((3, 3)) @ x),
     "follower.stage_cost failed on CasADi symbols"),
    ("follower", _general(lambda x, uL, uF, t: -ca.sumsqr(x) + ca.sumsqr(uF)),
     r"follower.stage_cost is not convex in the follower's own controls at a sampled play"),
    ("follower", _general(lambda x, uL, uF, t: -ca.cos(3 * uF[0]) + 0.5 * uF[0]
                          + 0.02 * uF[0] ** 2 + ca.sumsqr(x)),
     r"follower.stage_cost is not convex .* eigenvalue"),
    ("follower", _general(lambda x, uL, uF, t: ca.sumsqr(uF),
                          inequalities=lambda x, u, t: 1 - u[0] ** 2),
     r"follower.inequalities \(stage t=0, row 0\) is not convex in the follower's own"),
    ("follower", _general(lambda x, uL, uF, t: ca.sumsqr(uF),
                          equalities=lambda x, u, t: x[0] * x[1] + u[0]),
     r"follower.equalities \(stage t=1, row 0\) is not affine in the follower's own"),
    ("follower", _general(lambda x, uL, uF, t: ca.sumsqr(uF),
                          equalities=lambda x, u, t: u[0] ** 2 - 0.1),
     r"follower.equalities \(stage t=0\) must be affine"),
    ("follower", _general(lambda x, uL, uF, t: ca.sumsqr(uF),
                          inequalities=lambda x, u, t: ca.vertcat(*([u[0]] * (1 + t % 2)))),
     "follower.inequalities returns vectors of different lengths"),
])
def test_bad_games_raise_naming_the_culprit(role: str, model: PlayerModel, match: str) -> None:
    lq, _, x0 = random_game(1, 2, 1, 1, 5, 1.1)
    game = ConvexGame.from_lq(lq)
    game = game.with_leader(model) if role == "leader" else game.with_follower(model)
    with pytest.raises(so.GameError, match=match):
        so.solve(game, x0, backend="casadi")


def test_nonconvex_belief_is_named_and_opt_out_solves() -> None:
    lq, _, x0 = random_game(1, 2, 1, 1, 5, 1.1)
    game = ConvexGame.from_lq(lq)
    # Convex in the state it moves but not in its own control: the check is in u_follower.
    concave = _general(lambda x, uL, uF, t: ca.sumsqr(x) - ca.cos(3 * uF[0]) + 0.02 * uF[0] ** 2)
    with pytest.raises(so.GameError, match="belief.stage_cost is not convex"):
        so.solve(game, x0, backend="casadi", belief=concave)
    res = so.solve(game, x0, backend="casadi", belief=concave, check_convexity=False)
    assert res.status.ok  # the true (quadratic) follower still best-responds
    uF = nash_open_loop(lq.A, lq.B_leader, (lq.B_follower,), (lq.follower,), res.u_leader,
                        x0).u_stacked
    assert rel_err(res.u_follower, uF) <= 1e-8


def test_options_and_information_are_checked() -> None:
    lq, _, x0 = random_game(1, 2, 1, 1, 5, 1.1)
    with pytest.raises(so.GameError, match="feedback.*backend='lq'"):
        so.solve(lq, x0, info="feedback", backend="casadi")
    with pytest.raises(so.GameError, match="feedback.*backend='lq'"):
        so.solve(lq, x0, info="feedback", backend=CasadiKKTBackend())
    with pytest.raises(so.GameError, match="unknown option"):
        so.solve(lq, x0, backend="casadi", method="sparse")
    with pytest.raises(so.GameError, match="schedule must be non-increasing"):
        so.solve(lq, x0, backend="casadi", schedule=[1e-3, 1e-1])
    with pytest.raises(so.GameError, match="x0 has 3 entries, expected 2"):
        so.solve(lq, np.ones(3), backend="casadi")
    with pytest.raises(so.GameError, match="x0 has non-finite"):
        so.solve(lq, [np.nan, 0.0], backend="casadi")
    with pytest.raises(so.GameError, match="belief.R is not positive definite"):
        so.solve(lq, x0, backend="casadi", belief=so.QuadraticCost(np.eye(2), -1.0))


# -- status mapping, homotopy, caching -----------------------------------------------------

def test_status_map() -> None:
    assert map_status("Solve_Succeeded") is so.Status.OPTIMAL
    assert map_status("Solved_To_Acceptable_Level") is so.Status.OPTIMAL_INACCURATE
    assert map_status("Infeasible_Problem_Detected") is so.Status.INFEASIBLE
    assert map_status("Maximum_Iterations_Exceeded") is so.Status.USER_LIMIT
    assert map_status("Maximum_CpuTime_Exceeded") is so.Status.USER_LIMIT
    assert map_status("Invalid_Number_Detected") is so.Status.SOLVER_ERROR  # fallback
    assert set(STATUS_MAP.values()) <= set(so.Status)


def test_iteration_limit_is_user_limit_not_silent_numbers() -> None:
    game, _, x0 = limited_game(0)
    with pytest.warns(RuntimeWarning, match="user_limit"):
        res = so.solve(game, x0, backend="casadi", solver_options={"max_iter": 2})
    assert res.status is so.Status.USER_LIMIT
    assert res.stats.raw_status == "Maximum_Iterations_Exceeded"
    assert np.all(np.isnan(res.u_follower))


def test_homotopy_schedule_is_an_option() -> None:
    game, _, x0 = limited_game(1)
    res = so.solve(game, x0, backend="casadi", schedule=[1e-1, 1e-4, 1e-8])
    assert res.status.ok
    assert [h["eps"] for h in res.stats.extra["homotopy"]] == [1e-1, 1e-4, 1e-8]
    ref = so.solve(game, x0, backend="casadi")
    # the default schedule, continued along the refinement while the solution moves
    eps = [h["eps"] for h in ref.stats.extra["homotopy"]]
    assert eps[:len(DEFAULT_SCHEDULE)] == list(DEFAULT_SCHEDULE)
    assert eps[len(DEFAULT_SCHEDULE):] == list(REFINE_SCHEDULE[:len(eps) - len(DEFAULT_SCHEDULE)])
    assert rel_err(res.u_leader, ref.u_leader) <= 1e-6
    # a smooth problem (no follower inequalities) is one NLP solve
    smooth = so.solve(game.with_follower(game.follower.with_constraints(
        u_lower=None, u_upper=None)), x0, backend="casadi")
    # (an LQ-like smooth problem is an equality QP: one exact KKT solve)
    assert smooth.stats.method in ("kkt_nlp", "kkt_equality_qp")
    assert len(smooth.stats.extra["homotopy"]) == 1


def test_refinement_predicts_the_rest_of_the_way() -> None:
    # steps shrinking by r: the rest is the geometric tail m r / (1 - r) (by hand)
    assert remaining(1e-6, 1e-4) == pytest.approx(1e-6 * 0.01 / 0.99, rel=1e-12)
    assert remaining(1e-5, 1e-4) == pytest.approx(1e-5 * 0.1 / 0.9, rel=1e-12)  # sqrt(eps)
    assert remaining(3e-6, 4e-6) == 3e-6  # barely shrinking: no more than the last step
    assert remaining(2e-6, 1e-6) == 2e-6  # growing
    assert remaining(2e-6, float("inf")) == 2e-6  # one step measured


@pytest.mark.parametrize("seed", range(2))
def test_truncated_schedule_is_not_a_silent_success(seed: int) -> None:
    """Stopping the homotopy at eps = 0.1 leaves the belief's complementarity at 0.1: flagged."""
    game, _, x0 = limited_game(seed)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the full schedule: optimal, no warning
        full = so.solve(game, x0, backend="casadi")
    assert full.status is so.Status.OPTIMAL
    assert full.residuals["belief_complementarity"] <= full.tol
    with pytest.warns(so.InaccurateSolutionWarning, match=r"belief_complementarity = "):
        short = so.solve(game, x0, backend="casadi", schedule=[1e-1])
    assert short.status is not so.Status.OPTIMAL
    assert short.residuals["belief_complementarity"] > short.tol
    # the rejected play is the TRUE follower's exact response to the relaxed plan, and
    # really worse for the leader
    play = short.stats.extra["rejected"]
    uF = follower_cvxpy(game, play["u_leader"], x0)
    assert rel_err(play["u_follower"], uF) <= CASADI["follower_br_rel"]
    worse = game.leader_cost(play["x"], play["u_leader"], play["u_follower"])
    assert worse > full.leader_cost * (1 + 1e-6)
    # the tolerance is an option: a loose tol accepts the relaxed plan as optimal
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        loose = so.solve(game, x0, backend="casadi", schedule=[1e-1], tol=0.5)
    assert loose.status is so.Status.OPTIMAL
    for bad in (0.0, -1e-6, np.nan, "1e-6", True, 1.0):
        with pytest.raises(so.GameError, match="tol .* must be a number in"):
            so.solve(game, x0, backend="casadi", tol=bad)


def test_grossly_violated_kkt_system_is_solver_error() -> None:
    """IPOPT told to stop early "succeeds", but the KKT residuals are far off: solver_error."""
    game, _, x0 = limited_game(0)
    loose = dict(tol=1e2, constr_viol_tol=1e2, dual_inf_tol=1e5, compl_inf_tol=1e2, max_iter=3)
    with pytest.warns(so.InaccurateSolutionWarning, match="solver_error: leader_"):
        res = so.solve(game, x0, backend="casadi", solver_options=loose)
    assert res.status is so.Status.SOLVER_ERROR
    assert res.stats.raw_status.startswith("Solve_Succeeded")
    assert np.all(np.isnan(res.u_leader)) and np.isnan(res.leader_cost)
    assert "u_leader" in res.stats.extra["rejected"]  # the rejected numbers are kept


@pytest.mark.parametrize(("options", "match"), [
    ({"ipopt.max_iter": 2}, r"No such IPOPT option.*no 'ipopt\.' prefix"),
    ({"max_iter": "two"}, "'max_iter': 'two'"),
    ({"no_such_option": 1}, "No such IPOPT option: no_such_option"),
])
def test_bad_solver_options_raise_backend_error(options: dict, match: str) -> None:
    lq, _, x0 = random_game(0, 2, 1, 1, 5, 1.1)
    game, _, gx0 = limited_game(0)
    for g, y0 in ((lq, x0), (game, gx0)):  # smooth NLP, and MPCC (two solvers) + response
        with pytest.raises(so.BackendError, match=match) as info:
            so.solve(g, y0, backend="casadi", solver_options=options)
        assert isinstance(info.value.__cause__, RuntimeError)  # casadi's own, kept
    # the response NLP of a belief != truth is built with the same options
    backend = CasadiKKTBackend()
    with pytest.raises(so.BackendError, match=match):
        backend.follower_response(game, np.zeros((game.horizon, 1)), gx0,
                                  solver_options=options)
    assert backend.cache_size == 0  # nothing half-built is cached


def test_solver_exceptions_are_wrapped(monkeypatch: pytest.MonkeyPatch) -> None:
    """An exception raised by a built solver's call is a BackendError, with the cause kept."""
    backend = CasadiKKTBackend()
    game, _, x0 = limited_game(0)  # follower limits: IPOPT runs (no equality-QP path)
    prob, _ = backend.leader_problem(*as_convex(game))

    def broken(**kwargs: Any) -> Any:
        raise RuntimeError("simulated casadi failure")

    monkeypatch.setattr(prob, "solver", broken)
    with pytest.raises(so.BackendError, match="leader problem.*simulated casadi failure") as info:
        so.solve(game, x0, backend=backend)
    assert str(info.value.__cause__) == "simulated casadi failure"


def test_built_once_and_resolved_with_parameters() -> None:
    backend = CasadiKKTBackend()
    lq, belief, x0 = random_game(4, 3, 1, 1, 10, 1.2)
    first = so.solve(lq, x0, backend=backend)
    assert first.stats.extra["cached"] is False
    prob, _ = backend.leader_problem(*as_convex(lq))
    size = backend.cache_size
    rng = np.random.default_rng(0)
    for b in (belief, so.QuadraticCost(np.eye(3), 0.5), None):
        x0k = rng.standard_normal(3)
        res = so.solve(lq, x0k, belief=b, backend=backend)
        assert res.stats.extra["cached"] is True
        ref = so.solve(lq, x0k, belief=b)
        assert rel_err(res.u_leader, ref.u_leader) <= CASADI["vs_lq_rel"]
    assert backend.leader_problem(*as_convex(lq))[0] is prob
    # an unconstrained quadratic TRUE follower responds in closed form: no response NLP
    assert backend.cache_size == size
    # a general belief: cached per (structure, belief object)
    general = _general(lambda x, uL, uF, t: ca.sumsqr(x) + 2 * ca.sumsqr(uF))
    game = ConvexGame.from_lq(lq)
    assert so.solve(game, x0, belief=general, backend=backend).stats.extra["cached"] is False
    assert so.solve(game, 2 * x0, belief=general, backend=backend).stats.extra["cached"] is True
    # the key is the model's functions: the same functions in a new model share the NLP,
    # new functions get their own
    same = _general(general.stage_cost, general.terminal_cost)
    assert so.solve(game, x0, belief=same, backend=backend).stats.extra["cached"] is True
    other = _general(lambda x, uL, uF, t: ca.sumsqr(x) + 3 * ca.sumsqr(uF))
    res = so.solve(game, x0, belief=other, backend=backend)
    assert res.stats.extra["cached"] is False
    ref = so.solve(lq, x0, belief=so.QuadraticCost(np.eye(3), 3.0))
    assert rel_err(res.u_leader, ref.u_leader) <= CASADI["vs_lq_rel"]


# -- simulate with a constrained true follower ---------------------------------------------

@pytest.mark.qp
def test_simulate_with_constrained_true_follower() -> None:
    game, belief, x0 = limited_game(2)
    b1 = game.follower.with_quadratic(belief)
    beliefs, times = [b1, None], [0, 4]
    sim = so.simulate(game, x0, "open_loop", beliefs, times, backend="casadi")
    assert sim.status.ok
    T = game.horizon
    np.testing.assert_allclose(sim.x, game.rollout(x0, sim.u_leader, sim.u_follower),
                               atol=1e-10)
    assert sim.leader_cost == pytest.approx(float(sim.segment_costs.sum()), rel=1e-12)
    assert sim.leader_cost == pytest.approx(game.leader_cost(sim.x, sim.u_leader,
                                                             sim.u_follower), rel=1e-12)
    for seg, start, stop in zip(sim.segments, times, [*times[1:], T]):
        # each segment: the TRUE follower (limits included) best-responds, by cvxpy, to the
        # remainder of the plan announced at `start` from the state reached then
        tail = game.remaining(start)
        uF = follower_cvxpy(tail, seg.u_leader, sim.x[start])
        assert rel_err(seg.u_follower, uF) <= CASADI["follower_br_rel"]
        np.testing.assert_allclose(sim.u_follower[start:stop], seg.u_follower[:stop - start])
    assert np.all(np.abs(sim.u_follower) <= 0.5 + 1e-9)
    # with limits that never bind, the same simulation is the closed form's
    lq, lq_belief, lx0 = random_game(2, 3, 1, 2, 8, 1.1)
    loose = ConvexGame.from_lq(lq, follower=dict(u_lower=[-1e3] * 2, u_upper=[1e3] * 2))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConditioningWarning)
        ref = so.simulate(lq, lx0, "open_loop", [lq_belief, None], times)
    got = so.simulate(loose, lx0, "open_loop", [loose.follower.with_quadratic(lq_belief), None],
                      times, backend="casadi")
    assert rel_err(got.u_leader, ref.u_leader) <= CASADI["vs_lq_rel"]
    assert rel_err(got.u_follower, ref.u_follower) <= CASADI["vs_lq_rel"]
    assert got.leader_cost == pytest.approx(ref.leader_cost, rel=CASADI["vs_lq_rel"])


def test_time_dependent_costs_are_cached_per_time_offset() -> None:
    """A general cost sees the absolute stage index: the tail of a game is not its head."""
    game = nonquadratic_game()
    x0 = np.array([0.5, 0.2])
    head = ConvexGame(game.A, game.B_leader, game.B_follower, game.leader, game.follower, 5)
    tail = game.remaining(5)  # same structure and horizon, time_offset 5
    backend = CasadiKKTBackend()
    r_head, r_tail = so.solve(head, x0, backend=backend), so.solve(tail, x0, backend=backend)
    assert not r_tail.stats.extra["cached"]
    assert rel_err(r_head.u_leader, r_tail.u_leader) > 1e-3  # the references differ
    fresh = so.solve(tail, x0, backend=CasadiKKTBackend())
    np.testing.assert_allclose(r_tail.u_leader, fresh.u_leader, rtol=1e-10, atol=1e-12)
    assert r_tail.leader_cost == pytest.approx(
        game.leader.segment(r_tail.x, r_tail.u_leader, r_tail.u_follower, time_offset=5))


def test_equality_qp_path_matches_ipopt_and_the_closed_form() -> None:
    """The exact KKT solve of an equality QP against IPOPT on the same NLP (forced)."""
    lq, belief, x0 = random_game(3, 3, 1, 2, 12, 1.4)
    backend = CasadiKKTBackend()
    for b in (None, belief):
        fast = so.solve(lq, x0, belief=b, backend=backend)
        assert fast.stats.method == "kkt_equality_qp" and fast.status is so.Status.OPTIMAL
        prob, _ = backend.leader_problem(*as_convex(lq, b))
        saved, prob.equality_qp = prob.equality_qp, None
        try:
            slow = so.solve(lq, x0, belief=b, backend=backend)
        finally:
            prob.equality_qp = saved
        assert slow.stats.method == "kkt_nlp"
        assert rel_err(fast.u_leader, slow.u_leader) <= CASADI["vs_lq_rel"]
        assert rel_err(fast.u_leader, so.solve(lq, x0, belief=b).u_leader) <= CASADI["vs_lq_rel"]


def test_follower_stationarity_scale_is_the_terms_of_the_gradient() -> None:
    """``follower_stationarity``'s terms sum to the follower's Lagrangian gradient and, for a
    quadratic follower, are its closed forms: 2 R u_t, 2 Q x_t, 2 Q_T x_T, B'p, A'p, -p."""
    from stackopt.backends.casadi.nlp import Symbols, follower_system

    lq, _, _ = random_game(11, 3, 1, 2, 6, 2.5)
    row = LinearConstraint(C_u=[[1.0, -1.0]], C_x=[[1.0, 0.0, 0.0]], d=[0.5])
    game = ConvexGame.from_lq(lq, follower=dict(linear_constraints=(row,),
                                                u_lower=[-1.0, -1.0], u_upper=[1.0, 1.0]))
    sym = Symbols.of(ca, game, [False])
    fs = follower_system(ca, game, game.follower, "follower", sym, False)
    inputs = [sym.x0, sym.X, sym.UL, sym.controls[0], fs.P, fs.LAM, fs.NU]
    evaluate = ca.Function("terms", inputs, [fs.grad, *fs.terms(ca)])
    rng = np.random.default_rng(5)
    values = [rng.standard_normal(v.shape) for v in inputs]
    grad, *terms = (np.asarray(v, dtype=float).ravel() for v in evaluate(*values))
    scale = max(float(np.max(np.abs(t))) for t in terms)
    assert len(terms) == 5 and fs.ng > 0  # the rows' term: bounds and the linear row
    assert np.max(np.abs(sum(terms) - grad)) <= 1e-13 * scale
    T, n, mF = game.horizon, game.n, game.m_follower
    _, X, _, U, P = values[:5]
    cost = lq.follower
    A, B = np.asarray(game.A), np.asarray(game.B_follower)
    last = np.zeros((n, 1))
    expected = [
        np.concatenate([(2 * cost.R @ U).ravel("F"),
                        np.hstack([2 * cost.Q @ X[:, :T - 1],
                                   2 * cost.Q_terminal @ X[:, T - 1:]]).ravel("F")]),
        np.zeros(grad.size),
        np.concatenate([(B.T @ P).ravel("F"), np.hstack([A.T @ P[:, 1:], last]).ravel("F")]),
        np.concatenate([np.zeros(mF * T), -P.ravel("F")]),
    ]
    for k, (got, want) in enumerate(zip(terms, expected)):
        assert np.max(np.abs(got - want)) <= 1e-13 * scale, k
