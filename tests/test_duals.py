"""The follower's multipliers in the leader's problem: pricing problems (issue 19, item 3).

Expected values are derived by hand below (each problem's lower level is a
small merit-order dispatch whose multipliers follow from its active rows) or
published (Conejo et al.'s investment example, as BilevelJuMP's test states
it); the reported multipliers are checked against the follower's KKT rows
written out by hand here, against Clarabel's duals of the follower's LP
where they are unique (cvxpy, no IPOPT and no SCIP), and against an LP over
the set of the follower's multipliers where they are not (the optimistic
convention).
"""

from __future__ import annotations

import warnings

import cvxpy as cp
import numpy as np
import pytest
from scipy.optimize import linprog
from tolerances import DUALS, GRADED

import stackopt as so
from stackopt.exceptions import GameError
from stackopt.pipeline.realize import realize

pytestmark = [pytest.mark.casadi]
needs_global = getattr(pytest.mark, "global")

INF = float("inf")

#: Conejo, Baringo, Kazempour and Siddiqui, "Investment in Electricity Generation and
#: Transmission" (Springer, 2016), the strategic investment example as BilevelJuMP states
#: it (docs example IEGT_example1: x = 50, y = (50, 150, 0), lambda = 15, F = -190000):
#: the producer builds x MW of a unit of marginal cost 10 at 40000 per MW; the market
#: clears 200 MW of demand against the rival units of costs 12 (150 MW) and 15 (100 MW),
#: and the price lambda is the multiplier of the balance, written demand - supply = 0.
#: The producer's profit over 8760 hours is 8760 (lambda - 10) y_1.
COSTS = np.array([10.0, 12.0, 15.0])
DEMAND = 200.0


def investment() -> so.Bilevel:
    return so.Bilevel(
        1, 3,
        lambda x, y, duals: 40000 * x[0] + 8760 * (10 * y[0] - duals["equalities"][0] * y[0]),
        lambda x, y: 10 * y[0] + 12 * y[1] + 15 * y[2],
        follower_constraints=lambda x, y: [y[0] - x[0], y[1] - 150, y[2] - 100],
        follower_equalities=lambda x, y: DEMAND - y[0] - y[1] - y[2],
        follower_bounds=([0, 0, 0], [INF, INF, INF]), leader_bounds=([0], [250]))


# By hand: for x < 50 the dispatch is y = (x, 150, 50 - x), the unit of cost 15 is
# marginal, lambda = 15 and F = 40000 x - 8760 * 5 x = -3800 x; for 50 < x < 200 the
# unit of cost 12 is marginal, lambda = 12 and F = 40000 x - 17520 x > 0; above 200
# lambda = 10 and F = 40000 x.  At x = 50 the dispatch (50, 150, 0) is degenerate: every
# lambda in [12, 15] is a multiplier (the rows y_2 <= 150 and y_3 >= 0 both active), the
# optimistic convention takes lambda = 15, and F = 2e6 - 8760 * 5 * 50 = -190000.
INVESTMENT = {"x": 50.0, "y": [50.0, 150.0, 0.0], "price": 15.0, "F": -190000.0}


def bidding(price_cap: float | None = None) -> so.Bilevel:
    """A producer of marginal cost 10 and 80 MW offers its energy at a price x <= 40.

    The market clears 100 MW against a rival of cost 20 and 50 MW; the producer's
    profit is (lambda - 10) y_1.  ``price_cap``: the leader's own constraint that the
    clearing price stays below it (a constraint of the duals).
    """
    return so.Bilevel(
        1, 2, lambda x, y, duals: (10 - duals["equalities"][0]) * y[0],
        lambda x, y: x[0] * y[0] + 20 * y[1],
        follower_equalities=lambda x, y: 100 - y[0] - y[1],
        follower_bounds=([0, 0], [80, 50]), leader_bounds=([0], [40]),
        leader_constraints=None if price_cap is None
        else (lambda x, y, duals: duals["equalities"][0] - price_cap))


# By hand: an offer x < 20 is dispatched first, y = (80, 20), the rival is marginal,
# lambda = 20 and F = -(20 - 10) 80 = -800; an offer x > 20 is marginal itself,
# y = (50, 50), lambda = x and F = -(x - 10) 50, best at the cap x = 40: F = -1500.  There
# the producer's quantity is strictly inside its bounds, so lambda = x = 40 is the unique
# multiplier of the balance, and the rival's upper bound carries 40 - 20 = 20.  With the
# price capped at 30: x = 30, F = -1000 (above -800).
BIDDING = {"x": 40.0, "y": [50.0, 50.0], "price": 40.0, "upper": [0.0, 20.0], "F": -1500.0}
CAPPED = {"x": 30.0, "y": [50.0, 50.0], "price": 30.0, "F": -1000.0}


def _solve(problem: so.Bilevel, backend: str, **options: object) -> so.BilevelResult:
    if backend == "casadi":
        options.setdefault("starts", 8)  # one start ends in the local optimum of x < 20
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return so.solve(problem, backend=backend, **options)


def _close(value: object, expected: object) -> bool:
    return bool(np.allclose(value, expected, rtol=DUALS["vs_published_rel"],
                            atol=DUALS["vs_published_rel"]
                            * max(1.0, float(np.max(np.abs(expected), initial=0.0)))))


def _investment_kkt(x: float, y: np.ndarray, duals: dict[str, np.ndarray]) -> float:
    """The investment follower's KKT rows with the reported multipliers, written by hand.

    Stationarity c + lambda_g - nu 1 - mu_lower = 0, complementarity of
    y_1 <= x, y_2 <= 150, y_3 <= 100 and y >= 0, the signs; relative to 15.
    """
    lam, nu, mu = duals["constraints"], duals["equalities"][0], duals["lower"]
    g = np.array([y[0] - x, y[1] - 150.0, y[2] - 100.0])
    rows = [COSTS + lam - nu - mu, lam * g, mu * y, np.minimum(lam, 0), np.minimum(mu, 0),
            duals["upper"]]
    return max(float(np.max(np.abs(r))) for r in rows) / 15.0


params = pytest.mark.parametrize("backend", ["casadi", pytest.param("global",
                                                                    marks=needs_global)])


@params
def test_investment_reaches_the_published_optimum_with_the_optimistic_price(backend: str
                                                                              ) -> None:
    res = _solve(investment(), backend)
    assert res.status.value == "optimal"
    assert _close(res.x, [INVESTMENT["x"]]) and _close(res.y, INVESTMENT["y"])
    assert _close(res.leader_cost, INVESTMENT["F"])
    duals = res.follower_duals
    assert duals is not None and _close(duals["equalities"], [INVESTMENT["price"]])
    assert _investment_kkt(res.x[0], res.y, duals) <= DUALS["kkt_rel"]
    assert res.residuals["follower_dual_feasibility"] <= GRADED["follower_dual_feasibility"]


def test_investment_price_is_the_leaders_best_of_the_followers_multipliers() -> None:
    """At x = 50 the follower's multipliers are a segment; the reported price minimizes F.

    The set {(lambda, nu, mu) >= 0 : KKT at (x, y)} is an LP's feasible set here;
    F is affine in nu at fixed (x, y): linprog (HiGHS) over that set gives the
    optimistic value, and Clarabel's own dual of the balance is some other point
    of the set (the multipliers are not unique).
    """
    res = _solve(investment(), "casadi")
    x, y = res.x[0], res.y
    # variables (lambda_1..3, nu, mu_1..3): c + lambda - nu - mu = 0, lambda_i g_i = 0 and
    # mu_i y_i = 0 as bounds 0 on the inactive rows' multipliers
    g = np.array([y[0] - x, y[1] - 150.0, y[2] - 100.0])
    active = np.concatenate([np.abs(g) <= 1e-6, np.abs(y) <= 1e-6])
    A_eq = np.hstack([np.eye(3), -np.ones((3, 1)), -np.eye(3)])
    bounds = ([(0, None) if a else (0, 0) for a in active[:3]] + [(None, None)]
              + [(0, None) if a else (0, 0) for a in active[3:]])
    # F = 40000 x + 8760 (10 - nu) y_1: minimizing F over the set is maximizing nu
    lo = linprog(np.eye(7)[3], A_eq=A_eq, b_eq=-COSTS, bounds=bounds, method="highs")
    hi = linprog(-np.eye(7)[3], A_eq=A_eq, b_eq=-COSTS, bounds=bounds, method="highs")
    assert lo.status == 0 and hi.status == 0
    assert lo.x[3] < hi.x[3] - 1.0  # a segment of prices: [12, 15]
    assert np.isclose(lo.x[3], 12.0) and np.isclose(hi.x[3], 15.0)
    assert _close(res.follower_duals["equalities"], [hi.x[3]])
    assert _close(res.leader_cost, 40000 * x + 8760 * (10 - hi.x[3]) * y[0])
    # Clarabel's dual of the balance at the realized x: a valid multiplier, in the segment
    q = cp.Variable(3)
    balance = DEMAND - cp.sum(q) == 0
    cp.Problem(cp.Minimize(COSTS @ q), [balance, q[0] <= x, q[1] <= 150, q[2] <= 100,
                                        q >= 0]).solve(solver=cp.CLARABEL)
    assert 12.0 - 1e-6 <= float(balance.dual_value) <= 15.0 + 1e-6


def _clarabel_bidding(x: float) -> tuple[np.ndarray, float, np.ndarray]:
    """The bidding follower's LP at the offer x in cvxpy: dispatch, price, upper-bound duals."""
    q = cp.Variable(2)
    balance = 100 - cp.sum(q) == 0
    upper = q <= np.array([80.0, 50.0])
    cp.Problem(cp.Minimize(np.array([x, 20.0]) @ q),
               [balance, upper, q >= 0]).solve(solver=cp.CLARABEL)
    # cvxpy's dual of an equality is the multiplier of its Lagrangian term + nu (lhs - rhs),
    # the convention of stackopt's duals["equalities"] for the row 100 - q1 - q2
    return np.asarray(q.value), float(balance.dual_value), np.asarray(upper.dual_value)


@params
def test_bidding_unique_multipliers_agree_with_clarabel(backend: str) -> None:
    res = _solve(bidding(), backend)
    assert res.status.value == "optimal"
    assert _close(res.x, [BIDDING["x"]]) and _close(res.y, BIDDING["y"])
    assert _close(res.leader_cost, BIDDING["F"])
    duals = res.follower_duals
    assert _close(duals["equalities"], [BIDDING["price"]])
    assert _close(duals["upper"], BIDDING["upper"]) and _close(duals["lower"], [0.0, 0.0])
    q, price, upper = _clarabel_bidding(res.x[0])
    tol = DUALS["vs_clarabel_rel"] * BIDDING["price"]
    assert np.allclose(q, res.y, atol=tol)
    assert abs(price - duals["equalities"][0]) <= tol
    assert np.allclose(upper, duals["upper"], atol=tol)


@params
def test_a_leader_constraint_on_the_price(backend: str) -> None:
    res = _solve(bidding(price_cap=30.0), backend)
    assert res.status.value == "optimal"
    assert _close(res.x, [CAPPED["x"]]) and _close(res.leader_cost, CAPPED["F"])
    assert _close(res.follower_duals["equalities"], [CAPPED["price"]])


@needs_global
@pytest.mark.parametrize("make", [investment, bidding])
def test_casadi_and_global_agree(make: object) -> None:
    local, best = _solve(make(), "casadi"), _solve(make(), "global")  # type: ignore[operator]
    assert local.status.value == best.status.value == "optimal"
    assert _close(local.leader_cost, best.leader_cost)
    assert best.lower_bound <= best.leader_cost + DUALS["vs_published_rel"] * abs(
        best.leader_cost)
    for key in best.follower_duals:
        assert _close(local.follower_duals[key], best.follower_duals[key])


def test_one_start_can_end_in_the_local_optimum_and_is_still_graded_honestly() -> None:
    """From one start casadi may stop at x < 20 (F = -800): a true local optimum, its price
    (the rival's cost 20) a valid multiplier there."""
    res = _solve(bidding(), "casadi", starts=1)
    assert res.status.value == "optimal"
    assert res.leader_cost <= -800.0 + 1e-5
    q, price, _ = _clarabel_bidding(res.x[0])
    assert abs(price - res.follower_duals["equalities"][0]) <= DUALS["vs_clarabel_rel"] * 40


def test_a_wrong_multiplier_fails_the_grade() -> None:
    """The plan's multipliers perturbed: the same play, graded down by the dual check.

    A price off by 1e-4 is ``optimal_inaccurate`` (the numbers reported, the
    leader's cost evaluated at that price: 50 MW less profit per unit of
    price); off by 1, a gross failure whose numbers are withheld.
    """
    problem = bidding()
    backend = so.backends.get_backend("casadi")

    def graded(shift: float) -> so.Result:
        strategy = backend.plan(problem.game, problem.x0, initial_guess=problem.guess(
            ([40.0], [50.0, 50.0])))
        duals = dict(strategy.stats.extra["follower_duals"])
        duals["equalities"] = duals["equalities"] + shift
        strategy.stats.extra["follower_duals"] = duals
        return realize(strategy, 1e-7)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        right, near, far = graded(0.0), graded(1e-4), graded(1.0)
    assert right.status.value == "optimal"
    assert right.residuals["follower_dual_feasibility"] <= 1e-7
    assert near.status.value == "optimal_inaccurate"
    assert 1e-7 < near.residuals["follower_dual_feasibility"] <= 1e-3
    assert np.isclose(near.leader_cost, right.leader_cost - 50 * 1e-4, rtol=0, atol=1e-7)
    assert far.status.value == "solver_error" and np.isnan(far.leader_cost)
    assert far.residuals["follower_dual_feasibility"] > 1e-3


def test_duals_groups_and_sign_convention() -> None:
    """Multipliers of rows <= 0 are >= 0; the balance demand - supply has the price."""
    res = _solve(investment(), "casadi")
    d = res.follower_duals
    assert set(d) == {"constraints", "equalities", "lower", "upper"}
    assert [d[k].size for k in ("constraints", "equalities", "lower", "upper")] == [3, 1, 3, 3]
    assert np.all(d["constraints"] >= 0) and np.all(d["lower"] >= 0)
    assert np.all(d["upper"] == 0)  # infinite upper bounds carry no multiplier
    assert res.to_dict()["follower_duals"]["equalities"] == pytest.approx([15.0])
    # the balance written supply - demand: the same problem, the multiplier's sign flipped
    flipped = so.Bilevel(
        1, 3, lambda x, y, duals: 40000 * x[0] + 8760 * (10 + duals["equalities"][0]) * y[0],
        lambda x, y: 10 * y[0] + 12 * y[1] + 15 * y[2],
        follower_constraints=lambda x, y: [y[0] - x[0], y[1] - 150, y[2] - 100],
        follower_equalities=lambda x, y: y[0] + y[1] + y[2] - DEMAND,
        follower_bounds=([0, 0, 0], [INF, INF, INF]), leader_bounds=([0], [250]))
    res2 = _solve(flipped, "casadi")
    assert _close(res2.follower_duals["equalities"], [-15.0])
    assert _close(res2.leader_cost, INVESTMENT["F"])


def test_no_duals_without_a_leader_of_them() -> None:
    res = _solve(so.Bilevel(1, 1, lambda x, y: (x[0] - 1) ** 2 + y[0] ** 2,
                            lambda x, y: (y[0] - x[0]) ** 2), "casadi")
    assert res.follower_duals is None
    assert "follower_dual_feasibility" not in res.residuals


@pytest.mark.parametrize("kwargs, match", [
    ({"leader_objective": lambda x, y, d, e: x[0]}, "leader_objective must take"),
    ({"leader_objective": lambda x: x[0]}, "leader_objective must take"),
    ({"follower_objective": lambda x, y, d: y[0] ** 2}, "follower_objective must take"),
    ({"leader_constraints": lambda x, y, d, e: [x[0]]}, "leader_constraints must take"),
    ({"follower_constraints": lambda x, y, d: [y[0]]}, "follower_constraints must take"),
    ({"leader_objective": lambda x, y, d: x[0] + d["price"][0]}, "duals has no group 'price'"),
])
def test_arity_and_group_errors(kwargs: dict[str, object], match: str) -> None:
    args = {"leader_objective": lambda x, y: x[0] ** 2,
            "follower_objective": lambda x, y: (y[0] - x[0]) ** 2}
    args.update(kwargs)
    with pytest.raises(GameError, match=match):
        so.Bilevel(1, 1, **args)  # type: ignore[arg-type]


@pytest.mark.qp
def test_the_qp_backend_refuses_a_leader_of_the_duals() -> None:
    with pytest.raises(GameError, match="takes the follower's multipliers"):
        so.solve(bidding(), backend="qp")
    assert "qp" not in so.Bilevel.check(bidding()).backends["static"]


def _market(rng: np.random.Generator) -> tuple[so.Bilevel, dict[str, object]]:
    """A random merit-order market: the leader (cost c0, capacity Q0) offers at x <= cap."""
    k = 3
    costs = np.round(rng.uniform(5.0, 30.0, k), 2)
    caps = np.round(rng.uniform(10.0, 60.0, k), 1)
    c0, q0, cap = float(np.round(rng.uniform(0.0, 10.0), 2)), float(np.round(
        rng.uniform(20.0, 80.0), 1)), 35.0
    demand = float(np.round(rng.uniform(0.4, 0.9) * (caps.sum() + q0), 1))
    problem = so.Bilevel(
        1, k + 1, lambda x, y, duals: (c0 - duals["equalities"][0]) * y[0],
        lambda x, y: x[0] * y[0] + sum(float(c) * y[i + 1] for i, c in enumerate(costs)),
        follower_equalities=lambda x, y: demand - sum(y[i] for i in range(k + 1)),
        follower_bounds=([0.0] * (k + 1), [q0, *caps]), leader_bounds=([0.0], [cap]))
    return problem, {"costs": costs, "caps": caps, "c0": c0, "q0": q0, "cap": cap,
                     "demand": demand}


def _enumerated_optimum(m: dict[str, object]) -> float:
    """The leader's optimistic optimum by enumeration of its offers (HiGHS only).

    Between consecutive rival costs the dispatch's structure is fixed: the
    leader's quantity is constant and the price is either its own offer
    (increasing profit) or a rival's cost, so the supremum over an interval is
    at its right end, where the leader ties with a rival (or meets its cap).
    At an offer, any optimal dispatch with any optimal price is a KKT pair of
    the LP (its primal and dual optimal sets are independent), so the
    optimistic value is (max price - c0) * max quantity when the margin is
    >= 0: each an LP over the optimal face.
    """
    costs, caps = np.asarray(m["costs"]), np.asarray(m["caps"])
    c0, q0, cap, demand = (float(m[key]) for key in ("c0", "q0", "cap", "demand"))
    upper = np.concatenate([[q0], caps])
    best = 0.0  # an offer at cap above every rival sells nothing: F = 0 is always feasible
    for x in [0.0, cap, *[float(c) for c in costs if c <= cap]]:
        price = np.concatenate([[x], costs])
        primal = linprog(price, A_eq=np.ones((1, upper.size)), b_eq=[demand],
                         bounds=list(zip(np.zeros(upper.size), upper)), method="highs")
        assert primal.status == 0
        slack = 1e-9 * max(1.0, abs(primal.fun))
        # the largest quantity of the leader on the optimal face
        most = linprog(-np.eye(upper.size)[0], A_ub=price[None, :], b_ub=[primal.fun + slack],
                       A_eq=np.ones((1, upper.size)), b_eq=[demand],
                       bounds=list(zip(np.zeros(upper.size), upper)), method="highs")
        # the largest price among the dual optimal solutions: max nu D - sum mu_i u_i s.t.
        # nu - mu_i <= c_i, mu >= 0, at the primal optimum's value
        n = upper.size
        dual = linprog(np.concatenate([[-1.0], np.zeros(n)]),
                       A_ub=np.vstack([np.hstack([np.ones((n, 1)), -np.eye(n)]),
                                       -np.concatenate([[demand], -upper])[None, :]]),
                       b_ub=np.concatenate([price, [-primal.fun + slack]]),
                       bounds=[(None, None)] + [(0, None)] * n, method="highs")
        assert most.status == 0 and dual.status == 0
        best = max(best, (dual.x[0] - c0) * -most.fun)
    return -best


@pytest.mark.parametrize("seed", range(6))
def test_random_markets_casadi_never_beats_the_enumeration(seed: int) -> None:
    problem, market = _market(np.random.default_rng(seed))
    expected = _enumerated_optimum(market)
    local = _solve(problem, "casadi")
    assert local.status.value == "optimal"
    assert local.leader_cost >= expected - DUALS["vs_published_rel"] * max(1.0, abs(expected))
    assert local.residuals["follower_dual_feasibility"] <= GRADED["follower_dual_feasibility"]


@needs_global
@pytest.mark.parametrize("seed", range(6))
def test_random_markets_global_reaches_the_enumeration(seed: int) -> None:
    problem, market = _market(np.random.default_rng(seed))
    expected = _enumerated_optimum(market)
    scale = max(1.0, abs(expected))
    best = _solve(problem, "global")
    assert best.status.value == "optimal"
    assert abs(best.leader_cost - expected) <= DUALS["vs_published_rel"] * scale
    assert best.lower_bound <= expected + DUALS["vs_published_rel"] * scale


@params
def test_a_smooth_leader_of_an_equality_multiplier(backend: str) -> None:
    """No inequality anywhere: casadi's one equality-QP solve, SCIP's bilinear program.

    By hand: the follower min (y_1 - x)^2 + y_2^2 s.t. 1 - y_1 - y_2 = 0 has
    2 (y_1 - x) - nu = 0 and 2 y_2 - nu = 0, so nu = 1 - x and y_1 = (1 + x) / 2;
    the leader's F = (x - 1)^2 + nu^2 + y_1 = 2 (x - 1)^2 + (1 + x) / 2 is least
    at x = 7/8: F = 31/32, nu = 1/8.
    """
    problem = so.Bilevel(1, 2, lambda x, y, d: (x[0] - 1) ** 2 + d["equalities"][0] ** 2 + y[0],
                         lambda x, y: (y[0] - x[0]) ** 2 + y[1] ** 2,
                         follower_equalities=lambda x, y: 1 - y[0] - y[1])
    res = _solve(problem, backend)
    assert res.status.value == "optimal"
    # SCIP's point is feasible to its 1e-8 and its cost within its gap
    rel = DUALS["vs_published_rel"] if backend == "casadi" else 1e-6
    assert np.allclose(res.x, [7 / 8], atol=rel * 10) and abs(res.leader_cost - 31 / 32) <= rel
    assert np.allclose(res.follower_duals["equalities"], [1 / 8], atol=rel * 10)


@needs_global
def test_the_global_backend_refuses_a_leader_not_quadratic_in_the_duals() -> None:
    problem = so.Bilevel(1, 1, lambda x, y, d: d["lower"][0] ** 3 + x[0],
                         lambda x, y: (y[0] - x[0]) ** 2, follower_bounds=([0], [1]))
    with pytest.raises(GameError, match="leader_objective is not quadratic"):
        so.solve(problem, backend="global")


@needs_global
def test_certify_refutes_the_local_offer() -> None:
    """casadi from one start stops at F = -800 (an offer below the rival's cost); the
    global bound -1500 (by hand above) refutes it."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = so.solve(bidding(), backend="casadi", starts=1, certify=True)
    assert res.certified is False
    assert abs(res.lower_bound - BIDDING["F"]) <= DUALS["vs_published_rel"] * 1500
