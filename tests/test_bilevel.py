"""Static bilevel problems: published problems reach their best-known values, checked apart.

The independent check of a returned ``(x, y)``: the follower's own convex
problem at ``x`` solved here by a fresh IPOPT instance (not the backend's
cached NLPs), and every constraint evaluated at ``(x, y)``.  A result graded
``optimal`` must pass it: ``y`` optimal for the follower, every constraint
within tolerance.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
import pytest
from bilevel_problems import PROBLEMS, Published, by_name
from tolerances import BILEVEL

import stackopt as so
from stackopt.games.convex import ConvexGame
from stackopt.games.player import LinearConstraint, PlayerModel

ca = pytest.importorskip("casadi")
pytestmark = pytest.mark.casadi

INF = float("inf")


def _vector(value: Any) -> np.ndarray:
    if isinstance(value, (list, tuple)):
        value = ca.vertcat(*value)
    return np.asarray(ca.DM(value), dtype=float).ravel()


def follower_optimum(problem: so.Bilevel, x: np.ndarray, start: np.ndarray) -> float:
    """The follower's optimal value at ``x``: its convex problem by a fresh IPOPT.

    Convex: any start gives the optimum; ``start`` (inside the functions' domain) is one.
    """
    y = ca.SX.sym("y", problem.n_follower)
    xd = ca.DM(x)
    g = [ca.SX(0, 1)]
    lbg: list[float] = []
    ubg: list[float] = []
    for fn, equality in ((problem.follower_constraints, False),
                         (problem.follower_equalities, True)):
        if fn is not None:
            value = fn(xd, y)
            rows = ca.vertcat(*value) if isinstance(value, (list, tuple)) else ca.SX(value)
            g.append(rows)
            lbg += [0.0 if equality else -INF] * int(rows.numel())
            ubg += [0.0] * int(rows.numel())
    lo, hi = problem.bounds("follower")
    solver = ca.nlpsol("check", "ipopt", {"x": y, "f": problem.follower_objective(xd, y),
                                          "g": ca.vertcat(*g)},
                       {"ipopt": {"print_level": 0, "sb": "yes", "tol": BILEVEL["ipopt"],
                                 "bound_relax_factor": 0.0},
                        "print_time": False})
    sol = solver(x0=np.clip(start, lo, hi), lbx=lo, ubx=hi, lbg=lbg, ubg=ubg)
    assert solver.stats()["success"]
    return float(sol["f"])


def bilevel_violation(problem: so.Bilevel, x: np.ndarray, y: np.ndarray) -> float:
    """The largest violation of any constraint at (x, y), relative to max(1, |x|, |y|)."""
    worst = 0.0
    for fn, equality in ((problem.leader_constraints, False), (problem.leader_equalities, True),
                         (problem.follower_constraints, False),
                         (problem.follower_equalities, True)):
        if fn is not None:
            v = _vector(fn(ca.DM(x), ca.DM(y)))
            worst = max(worst, float(np.max(np.abs(v) if equality else v, initial=0.0)))
    for who, z in (("leader", x), ("follower", y)):
        lo, hi = problem.bounds(who)
        worst = max(worst, float(np.max(lo - z, initial=0.0)), float(np.max(z - hi, initial=0.0)))
    return worst / max(1.0, float(np.max(np.abs(np.concatenate([x, y])))))


def bilevel_feasible(problem: so.Bilevel, res: Any) -> bool:
    """The independent check: y optimal for the follower at x, every constraint holds."""
    x, y = res.u_leader, res.u_follower
    f = float(np.asarray(ca.DM(problem.follower_objective(ca.DM(x), ca.DM(y)))).reshape(()))
    best = follower_optimum(problem, x, y + 0.5)
    gap = (f - best) / max(1.0, abs(best))
    return bool(gap <= BILEVEL["follower_gap_rel"]
                and bilevel_violation(problem, x, y) <= BILEVEL["feasibility_abs"])


def reaches(p: Published, res: Any) -> bool:
    return bool(res.status.ok and abs(res.leader_cost - p.best)
                <= BILEVEL["best_rel"] * max(1.0, abs(p.best)))


def solve_quietly(problem: so.Bilevel, **options: Any) -> Any:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", so.InaccurateSolutionWarning)
        return so.solve(problem, **options)


# -- the published set ----------------------------------------------------------------------

@pytest.fixture(scope="module")
def multistart_results() -> dict[str, Any]:
    return {p.name: (p, p.build(), solve_quietly(p.build(), starts=8)) for p in PROBLEMS}


def test_the_published_set_is_broad() -> None:
    kinds = {p.kind for p in PROBLEMS}
    assert len(PROBLEMS) >= 20 and kinds == {"LP", "QP", "NLP"}
    assert len({p.name for p in PROBLEMS}) == len(PROBLEMS)


def test_multistart_reaches_the_best_known_values(multistart_results: dict[str, Any]) -> None:
    hits = [name for name, (p, _, res) in multistart_results.items() if reaches(p, res)]
    missed = sorted(set(multistart_results) - set(hits))
    assert len(hits) >= BILEVEL["reach_fraction"] * len(PROBLEMS), f"missed: {missed}"


@pytest.mark.parametrize("name", [p.name for p in PROBLEMS])
def test_no_result_is_optimal_unless_bilevel_feasible(
        name: str, multistart_results: dict[str, Any]) -> None:
    _, problem, res = multistart_results[name]
    if res.status is so.Status.OPTIMAL:
        assert bilevel_feasible(problem, res)
    starts = res.stats.extra["starts"]
    assert starts["tried"] == 8 and 0 <= starts["succeeded"] <= 8


def test_dempe_1992_value_is_the_optimum_not_the_kkt_point() -> None:
    # The recorded F* of d_1992_01, checked by brute force with no KKT conditions: the
    # follower's problem min (y - 3)^2 s.t. y^2 <= x solved by a bounded scalar search
    # on a grid of x; its optimum (x = 0, F = 28.25) lies where the follower's row has
    # no multiplier, so the casadi backend's KKT point (x = 1, the published 31.25)
    # is above it.
    from scipy.optimize import minimize_scalar

    p = by_name("d_1992_01")

    def leader_value(x: float) -> float:
        r = np.sqrt(x)
        y = minimize_scalar(lambda y: (y - 3) ** 2, bounds=(-r, r), method="bounded",
                            options={"xatol": 1e-12}).x if r > 0 else 0.0
        return (x - 3.5) ** 2 + (y + 4) ** 2

    grid = np.linspace(0.0, 10.0, 2001)
    values = np.array([leader_value(x) for x in grid])
    assert grid[np.argmin(values)] == 0.0
    assert values.min() == pytest.approx(p.best, abs=1e-9)
    assert leader_value(1.0) == pytest.approx(31.25, abs=1e-6)
    res = solve_quietly(p.build())
    assert res.status.ok and res.leader_cost >= p.best
    assert res.leader_cost == pytest.approx(31.25, rel=1e-6)
    assert res.leader_optimality == "stationary"  # B-stationary, not the minimum: said so


def test_multistart_keeps_the_best_optimal_start() -> None:
    problem = by_name("cw_1990_02").build()
    one = solve_quietly(problem)
    many = solve_quietly(problem, starts=8, seed=3)
    starts = many.stats.extra["starts"]
    assert many.leader_cost <= one.leader_cost + BILEVEL["not_worse_abs"]
    # ranked by the leader's anticipated cost; for the truth as belief the realized cost
    # is the anticipated one within tol (the follower's unique response is played, the
    # anticipated one graded by its distance to it)
    costs = [c for c, s in zip(starts["planned_leader_costs"], starts["statuses"])
             if s == "optimal"]
    assert many.planned_leader_cost == min(costs) and starts["seed"] == 3
    assert many.status is so.Status.OPTIMAL
    assert many.residuals.get("follower_response_error", 0.0) <= many.tol
    assert many.leader_cost == pytest.approx(many.planned_leader_cost, rel=many.tol)


@pytest.mark.parametrize("name", ["cw_1990_02", "aw_1990_01", "bf_1982_02"])
def test_multistart_on_worker_processes_is_the_same_solve(
        name: str, multistart_results: dict[str, Any]) -> None:
    # workers=2 plans the starts in two spawned processes and re-plans the chosen one
    # here: every number of the result is that of the serial multistart
    _, _, serial = multistart_results[name]
    parallel = solve_quietly(by_name(name).build(), starts=8, workers=2)
    assert parallel.status is serial.status
    assert parallel.stats.extra["starts"] == serial.stats.extra["starts"]
    for field in ("x", "y", "leader_cost", "follower_cost", "planned_leader_cost"):
        assert np.array_equal(np.asarray(getattr(parallel, field)),
                              np.asarray(getattr(serial, field))), field
    assert parallel.residuals == serial.residuals


def test_workers_is_checked() -> None:
    problem = by_name("lh_1994_01").build()
    with pytest.raises(so.GameError, match="workers .* must be an integer >= 1"):
        so.solve(problem, starts=2, workers=0)


def test_initial_guess_for_x_or_for_x_and_y() -> None:
    problem = by_name("cw_1990_02").build()
    guessed = solve_quietly(problem, initial_guess=([1.0], [3.0]))
    assert abs(guessed.leader_cost - 5) < BILEVEL["value_abs"]
    assert solve_quietly(problem, initial_guess=[3.0]).status.ok
    with pytest.raises(so.GameError, match=r"initial_guess \(x\) must be 1 finite numbers"):
        so.solve(problem, initial_guess=[1.0, 2.0])


def test_optimistic_convention_for_an_indifferent_follower() -> None:
    # At x = 1 every y in [0, 1] is optimal for the follower; the leader's y = 0 is played.
    p = by_name("lmp_1987_01")
    res = solve_quietly(p.build(), initial_guess=([1.0], [0.0]))
    assert res.status is so.Status.OPTIMAL and abs(res.leader_cost) < BILEVEL["value_abs"]
    assert res.follower_unique is False


def test_the_docstring_example_runs() -> None:
    import doctest

    from stackopt.games import bilevel as bilevel

    assert doctest.testmod(bilevel).failed == 0


def test_result_reads_in_the_problems_names() -> None:
    res = solve_quietly(by_name("lh_1994_01").build(), starts=2)
    assert res.u_leader.shape == (1,) and res.u_follower.shape == (1,)
    text = res.summary()
    assert "x (leader)" in text and "starts          2 of 2 ok" in text
    assert "BilevelResult(status='optimal'" in repr(res)
    # the static result's x and y are the two decisions (Liu and Hart 1994: x = y = 4)
    assert res.to_dict()["x"] == pytest.approx([4.0])
    assert res.to_dict()["y"] == pytest.approx([4.0])


# -- convexity in the follower's own decision -------------------------------------------------

def test_nonconvex_follower_is_refused_naming_the_function_and_point() -> None:
    problem = so.Bilevel(1, 1, lambda x, y: (x[0] - 1) ** 2 + y[0] ** 2,
                         lambda x, y: -ca.cos(3 * y[0]) + 0.5 * y[0] + 0.02 * y[0] ** 2,
                         leader_bounds=([-2], [2]), follower_bounds=([-3], [3]))
    with pytest.raises(so.GameError, match=r"follower_objective is not convex in the "
                                           r"follower's decision y at x = \[.*\], y = \[.*\]"):
        so.solve(problem)


def test_nonconvex_follower_constraint_is_refused() -> None:
    problem = so.Bilevel(1, 1, lambda x, y: x[0] ** 2 + y[0], lambda x, y: y[0],
                         follower_constraints=lambda x, y: [x[0] - y[0], 1 - y[0] ** 2],
                         leader_bounds=([0], [2]), follower_bounds=([-3], [3]))
    with pytest.raises(so.GameError, match=r"follower_constraints \(row 1\) is not convex"):
        so.solve(problem)


def test_nonconvex_in_x_is_fine() -> None:
    # f and g nonlinear (even concave) in x, convex in y: accepted.
    problem = so.Bilevel(1, 1, lambda x, y: (x[0] - 1) ** 2 + (y[0] - 2) ** 2,
                         lambda x, y: (y[0] - ca.sin(x[0])) ** 2 - x[0] ** 4,
                         follower_constraints=lambda x, y: y[0] - 1 + x[0] ** 2,
                         follower_equalities=None, leader_bounds=([-1], [1]))
    res = solve_quietly(problem, starts=4)
    assert res.status is so.Status.OPTIMAL and bilevel_feasible(problem, res)


def test_equality_nonlinear_in_x_affine_in_y() -> None:
    # h = x y - 1: affine in y for each x; the optimum of F = x^2 + y^2 is x = y = 1.
    problem = so.Bilevel(1, 1, lambda x, y: x[0] ** 2 + y[0] ** 2, lambda x, y: y[0] ** 2,
                         follower_equalities=lambda x, y: x[0] * y[0] - 1,
                         leader_bounds=([0.5], [3]))
    res = solve_quietly(problem, initial_guess=[2.0])
    assert res.status is so.Status.OPTIMAL and abs(res.leader_cost - 2) < BILEVEL["value_abs"]


# -- malformed problems ----------------------------------------------------------------------

def _ok(**kw: Any) -> dict[str, Any]:
    base: dict[str, Any] = dict(n_leader=1, n_follower=1,
                                leader_objective=lambda x, y: x[0] + y[0],
                                follower_objective=lambda x, y: y[0] ** 2)
    base.update(kw)
    return base


@pytest.mark.parametrize(("kwargs", "match"), [
    (_ok(n_leader=0), "n_leader must be an integer >= 1"),
    (_ok(n_follower=1.5), "n_follower must be an integer"),
    (_ok(leader_objective=3.0), "leader_objective must be callable, got float"),
    (_ok(follower_constraints="g"), "follower_constraints must be callable or None, got str"),
    (_ok(leader_objective=lambda x, y: ca.vertcat(x, y)),
     r"leader_objective must return a scalar, got shape \(2, 1\)"),
    (_ok(follower_objective=lambda x, y: x[3]),
     "follower_objective failed on CasADi symbols"),
    (_ok(follower_objective=lambda x, y: "cost"),
     "follower_objective must return a scalar CasADi expression, got str"),
    (_ok(follower_constraints=lambda x, y: ca.SX.zeros(2, 2)),
     r"follower_constraints must return a vector, got shape \(2, 2\)"),
    (_ok(follower_equalities=lambda x, y: y[0] ** 2 - x[0]),
     "follower_equalities must be affine in y"),
    (_ok(leader_bounds=([1.0], [0.0])), r"leader_bounds: lower\[0\] = 1 > upper\[0\] = 0"),
    (_ok(follower_bounds=([0.0, 0.0], [1.0, 1.0])),
     r"follower_bounds\[0\] \(lower\) has 2 entries, expected 1"),
    (_ok(follower_bounds=([np.nan], [1.0])), r"follower_bounds\[0\] \(lower\) has NaN"),
    (_ok(leader_bounds=[0.0, 1.0, 2.0]), "leader_bounds must be a \\(lower, upper\\) pair"),
    (_ok(leader_bounds=([INF], [INF])), r"leader_bounds\[0\] \(lower\) has \+inf entries"),
])
def test_malformed_problems_raise_naming_the_argument(kwargs: dict[str, Any], match: str) -> None:
    with pytest.raises(so.GameError, match=match) as err:
        so.Bilevel(**kwargs)
    assert "\n" not in str(err.value)


def test_solve_arguments_are_checked() -> None:
    problem = so.Bilevel(**_ok(leader_bounds=([0], [1])))
    with pytest.raises(so.GameError, match="a Bilevel problem has no x0"):
        so.solve(problem, [0.0])
    with pytest.raises(so.GameError, match="has no belief"):
        so.solve(problem, belief=so.QuadraticCost(1, 1))
    with pytest.raises(so.GameError, match="starts must be an integer >= 1"):
        so.solve(problem, starts=0)
    game = so.LQGame(1.0, 1.0, 1.0, so.QuadraticCost(1, 1), so.QuadraticCost(1, 1), 3)
    with pytest.raises(so.GameError, match="x0 must be numeric, got None .* required"):
        so.solve(game)


# -- dynamic games gain the same modelling ----------------------------------------------------

def _two_state_game(follower: PlayerModel, leader: PlayerModel | None = None) -> ConvexGame:
    # x[1] is a state the follower cannot move (B_follower has no entry in its row).
    A = np.array([[1.0, 0.0], [0.0, 0.9]])
    leader = leader or PlayerModel(lambda x, uL, uF, t: ca.sumsqr(x) + ca.sumsqr(uL),
                                   lambda x: ca.sumsqr(x))
    return ConvexGame(A, [[0.5], [1.0]], [[1.0], [0.0]], leader, follower, horizon=4)


def test_game_follower_with_a_cross_term_in_a_state_it_cannot_move() -> None:
    follower = PlayerModel(lambda x, uL, uF, t: uF[0] ** 2 - 3 * x[1] * uF[0],
                           lambda x: x[0] ** 2)
    res = solve_quietly(_two_state_game(follower), x0=[1.0, 2.0], backend="casadi")
    assert res.status is so.Status.OPTIMAL


def test_game_lp_follower_and_equality_affine_in_its_own_control() -> None:
    # Linear in u_follower (not strictly convex), an equality x[1] * u = x[1] ** 2.
    follower = PlayerModel(lambda x, uL, uF, t: uF[0] + x[0] ** 2, lambda x: 0.0,
                           u_lower=[-1.0], u_upper=[1.0],
                           equalities=lambda x, u, t: x[1] * u[0] - x[1] ** 2 / 4)
    res = solve_quietly(_two_state_game(follower), x0=[1.0, 2.0], backend="casadi")
    assert res.status.ok


def test_game_leader_constraint_on_the_followers_control_at_the_same_stage() -> None:
    follower = PlayerModel(lambda x, uL, uF, t: (uF[0] - uL[0]) ** 2, lambda x: 0.0)
    # The leader wants a large follower control: its constraint on it binds.
    leader = PlayerModel(lambda x, uL, uF, t: 0.01 * ca.sumsqr(x) + ca.sumsqr(uL) - uF[0],
                         lambda x: 0.0,
                         joint_inequalities=lambda x, uL, uF, t: uF[0] - 0.2)
    res = solve_quietly(_two_state_game(follower, leader), x0=[1.0, 2.0], backend="casadi")
    assert res.status is so.Status.OPTIMAL
    assert np.all(res.u_follower <= 0.2 + BILEVEL["feasibility_abs"])
    assert np.max(res.u_follower) > 0.2 - BILEVEL["plan_abs"]


def test_game_multistart_and_initial_guess() -> None:
    follower = PlayerModel(lambda x, uL, uF, t: (uF[0] - uL[0]) ** 2, lambda x: 0.0,
                           u_lower=[-0.5], u_upper=[0.5])
    game = _two_state_game(follower)
    one = solve_quietly(game, x0=[1.0, 2.0], backend="casadi")
    many = solve_quietly(game, x0=[1.0, 2.0], backend="casadi", starts=3,
                         initial_guess=one.u_leader)
    assert many.stats.extra["starts"]["tried"] == 3
    assert many.leader_cost <= one.leader_cost + BILEVEL["not_worse_abs"]
    with pytest.raises(so.GameError, match=r"initial_guess \(u_leader\) must be 4 finite"):
        so.solve(game, [1.0, 2.0], backend="casadi", initial_guess=np.zeros(3))


def test_linear_constraint_still_binds_the_game() -> None:
    follower = PlayerModel(lambda x, uL, uF, t: (uF[0] - 1) ** 2, lambda x: 0.0,
                           linear_constraints=[LinearConstraint([[1.0]], [0.3])])
    res = solve_quietly(_two_state_game(follower), x0=[1.0, 2.0], backend="casadi")
    assert res.status is so.Status.OPTIMAL
    assert np.all(res.u_follower <= 0.3 + BILEVEL["feasibility_abs"])


# -- the qp backend: equality-only QP lower levels --------------------------------------------

def _equality_qp(case: str) -> so.Bilevel:
    # A unique affine response y(x); the leader's row binds, or an equality fixes x.
    return so.Bilevel(
        1, 2, lambda x, y: (x[0] - 1) ** 2 + y[0] ** 2 + y[1] + x[0] * y[0],
        lambda x, y: (y[0] - x[0]) ** 2 + y[1] ** 2 + x[0] * y[1],
        leader_constraints=lambda x, y: [x[0] + y[0] - (0.2 if case == "binding" else 3)],
        leader_equalities=(lambda x, y: x[0] + y[1] - 0.1) if case == "equality" else None,
        follower_equalities=lambda x, y: y[0] + y[1] - x[0], leader_bounds=([-5], [5]))


@pytest.mark.qp
@pytest.mark.parametrize("case", ["free", "binding", "equality"])
def test_qp_and_casadi_agree_on_an_equality_qp_lower_level(case: str) -> None:
    problem = _equality_qp(case)
    assert so.backends.get_backend("qp").accepts(problem, "open_loop")
    qp = solve_quietly(problem, backend="qp")
    kkt = solve_quietly(problem, backend="casadi")
    assert qp.status is so.Status.OPTIMAL and kkt.status is so.Status.OPTIMAL
    assert qp.stats.backend == "qp" and qp.follower_unique is True
    scale = max(1.0, abs(kkt.leader_cost))
    assert abs(qp.leader_cost - kkt.leader_cost) <= BILEVEL["qp_vs_casadi_rel"] * scale
    assert np.max(np.abs(qp.u_leader - kkt.u_leader)) <= BILEVEL["plan_abs"]
    assert bilevel_feasible(problem, qp)


@pytest.mark.qp
def test_qp_backend_refuses_what_is_not_an_equality_qp() -> None:
    qp = so.backends.get_backend("qp")
    for name in ("lh_1994_01", "cw_1990_02", "a_1999_01"):  # inequalities in the lower level
        assert not qp.accepts(by_name(name).build(), "open_loop")
    lp = so.Bilevel(1, 1, lambda x, y: x[0] ** 2 + y[0] ** 2, lambda x, y: x[0] * y[0],
                    follower_equalities=lambda x, y: y[0] - x[0])  # unique: y = x
    flat = so.Bilevel(1, 2, lambda x, y: x[0] ** 2 + y[0] ** 2, lambda x, y: y[0],
                      follower_equalities=lambda x, y: y[0] + y[1] - x[0])  # unbounded
    assert qp.accepts(lp, "open_loop") and not qp.accepts(flat, "open_loop")
    with pytest.raises(so.GameError, match="backend 'qp' cannot solve this Bilevel"):
        so.solve(by_name("lh_1994_01").build(), backend="qp")


# -- per-stage bounds and rows -----------------------------------------------------------------

def _tracking_follower(**constraints: Any) -> PlayerModel:
    # Unconstrained, the follower plays u_follower = 1 at every stage.
    return PlayerModel(lambda x, uL, uF, t: (uF[0] - 1) ** 2, lambda x: 0.0, **constraints)


def test_per_stage_bounds_hold_at_their_stages_only() -> None:
    upper = np.array([[0.2], [INF], [0.5], [INF]])  # row t: the bound at stage t
    game = _two_state_game(_tracking_follower(u_upper=upper))
    res = solve_quietly(game, x0=[1.0, 2.0], backend="casadi")
    assert res.status is so.Status.OPTIMAL
    expected = np.array([0.2, 1.0, 0.5, 1.0])
    assert np.max(np.abs(res.u_follower[:, 0] - expected)) <= BILEVEL["plan_abs"]


def test_bounds_as_functions_of_t_and_rows_at_some_stages() -> None:
    # The leader's bound tightens over time; the follower's row holds only at t >= 2.
    leader = PlayerModel(lambda x, uL, uF, t: ca.sumsqr(x) + 0.01 * ca.sumsqr(uL),
                         lambda x: ca.sumsqr(x),
                         u_lower=lambda t: [-1.0 / (1 + t)], u_upper=lambda t: [1.0 / (1 + t)])
    row = LinearConstraint([[1.0]], np.array([[INF], [INF], [0.1], [0.1]]))
    game = _two_state_game(_tracking_follower(linear_constraints=[row]), leader)
    res = solve_quietly(game, x0=[1.0, 2.0], backend="casadi")
    assert res.status is so.Status.OPTIMAL
    bound = 1.0 / (1 + np.arange(4))
    assert np.all(np.abs(res.u_leader[:, 0]) <= bound + BILEVEL["feasibility_abs"])
    expected = np.array([1.0, 1.0, 0.1, 0.1])
    assert np.max(np.abs(res.u_follower[:, 0] - expected)) <= BILEVEL["plan_abs"]
    assert not so.backends.get_backend("qp").accepts(
        ConvexGame.from_lq(so.LQGame(1.0, 1.0, 1.0, so.QuadraticCost(1, 1),
                                     so.QuadraticCost(1, 1), 4),
                           follower=dict(u_upper=np.ones((4, 1)))), "open_loop")


@pytest.mark.parametrize(("constraints", "match"), [
    (dict(u_upper=np.ones((3, 1))), r"follower: follower.u_upper has shape \(3, 1\), "
                                    r"expected \(4, 1\)"),
    (dict(u_upper=np.ones((4, 2))), r"u_upper has shape \(4, 2\), expected \(T, 1\)"),
    (dict(u_lower=lambda t: [0.0, 0.0]), r"u_lower\(0\) has 2 entries, expected 1"),
    (dict(u_lower=np.zeros((4, 1)), u_upper=np.array([[1.0], [1.0], [-1.0], [1.0]])),
     "u_lower > u_upper at stage t=2"),
    (dict(linear_constraints=[LinearConstraint([[1.0]], np.ones((2, 1)))]),
     r"LinearConstraint.d has shape \(2, 1\), expected \(4, 1\)"),
])
def test_malformed_per_stage_data_is_named(constraints: dict[str, Any], match: str) -> None:
    follower = PlayerModel.from_quadratic(so.QuadraticCost(np.eye(2), 1.0), "follower",
                                          **constraints)
    with pytest.raises(so.GameError, match=match):
        _two_state_game(follower)


def test_a_follower_undefined_outside_its_domain() -> None:
    # f = -log(y) + x y: convex in y on y > 0; the response is y = 1/x, the optimum
    # solves (x - 2) - (1/x - 1) / x^2 = 0.  Sampled points outside the log's domain
    # are skipped by the convexity check.
    problem = so.Bilevel(1, 1, lambda x, y: (x[0] - 2) ** 2 + (y[0] - 1) ** 2,
                         lambda x, y: -ca.log(y[0]) + x[0] * y[0],
                         follower_constraints=lambda x, y: 0.1 - y[0],
                         leader_bounds=([0.2], [5]))
    res = solve_quietly(problem, starts=4)
    x = float(res.u_leader[0])
    assert res.status is so.Status.OPTIMAL and bilevel_feasible(problem, res)
    assert abs((x - 2) - (1 / x - 1) / x ** 2) <= BILEVEL["plan_abs"]
