"""A follower whose functions are polynomials of degree two is checked convex exactly.

:func:`stackopt.symbolic.polynomial_degrees` reads the degree off the
expression graph; expected degrees below are counted by hand.  Where every
cost and row of the follower has degree two at most in its own variables, the
casadi backend's convexity check at the response is exact (constant
Hessians) and the realization needs no re-solves from other starts; the
played response is checked here against an independent solve instead
(scipy's L-BFGS-B from several starts on the follower's cost written out in
numpy).  A follower that is
convex but not a polynomial keeps the re-solves (``follower_global_gap``), and
a degree-two follower that is not convex is refused at the one point.
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np
import pytest
from scipy.optimize import minimize

import stackopt as so
from stackopt import ConvexGame, PlayerModel
from stackopt.symbolic import polynomial_degrees

pytestmark = pytest.mark.casadi

u = ca.SX.sym("u", 2)
x = ca.SX.sym("x", 2)
p = ca.SX.sym("p")

#: (expression, its degree in u): by hand.
DEGREES = [
    (p * u[0] ** 2 + x[0] * u[1] - 3, 2.0),
    (u[0] * u[1] * x[0], 2.0),             # x is a constant here
    (ca.sin(p) * u[0] ** 2, 2.0),          # a function of the constants only
    (u[0] / p + 0.5 * u[1] / 2, 1.0),      # division by a constant
    (ca.mtimes(u.T, ca.mtimes(ca.DM([[1, 2], [3, 4]]), u)), 2.0),
    (u[0] ** 3, 3.0),
    (ca.exp(x[0]) * u[0] - x[1] ** 4, 1.0),
    (ca.SX(3.0), 0.0),
    (u[0] / u[1], float("inf")),           # division by a decision
    (ca.sin(u[0]), float("inf")),
    (ca.if_else(u[0] > 0, 1, 0), float("inf")),   # zero second derivatives, a step
    (ca.floor(u[0]), float("inf")),
    (ca.fabs(u[0]), float("inf")),
    (ca.if_else(u[0] > 0, u[0] ** 2, 2 * u[0] ** 2), float("inf")),
    (ca.sqrt(u[0] ** 2 + 1), float("inf")),
]


@pytest.mark.parametrize(("expr", "degree"), DEGREES, ids=[str(e)[:30] for e, _ in DEGREES])
def test_polynomial_degrees_by_hand(expr: Any, degree: float) -> None:
    assert polynomial_degrees(expr, u) == [degree]


def test_polynomial_degrees_entry_by_entry() -> None:
    got = polynomial_degrees(ca.vertcat(u[0] ** 2, x[0], 3, ca.floor(u[1]), u[1]), u)
    assert got == [2.0, 0.0, 0.0, float("inf"), 1.0]


def _game(follower_cost: Any, T: int = 4, upper: float = 0.4) -> ConvexGame:
    """A scalar game, x+ = 0.9 x + u^L + u^F, the follower bounded above by ``upper``."""
    leader = PlayerModel(stage_cost=lambda x, uL, uF, t: (x[0] - 1.0) ** 2 + 0.5 * uL[0] ** 2,
                         terminal_cost=lambda x: 2.0 * (x[0] - 1.0) ** 2)
    follower = PlayerModel(stage_cost=follower_cost, terminal_cost=lambda x: 0.5 * x[0] ** 2,
                           u_upper=[upper])
    return ConvexGame([[0.9]], [[1.0]], [[1.0]], leader, follower, T)


def _scipy_best(x0: float, uL: np.ndarray) -> float:
    r"""The follower's best cost at the plan, by L-BFGS-B from several starts.

    Its cost and the dynamics of :func:`_game` written out in numpy (no
    CasADi, no IPOPT): :math:`\sum_t (u^F_t - 0.3 u^L_t - 1)^2 + 0.2 x_t u^F_t +
    0.1 x_t^2 + 0.5 x_T^2`, :math:`x_{t+1} = 0.9 x_t + u^L_t + u^F_t`,
    :math:`u^F_t \le 0.4`.
    """
    def cost(uF: np.ndarray) -> float:
        x, total = x0, 0.0
        for t, v in enumerate(uF):
            total += (v - 0.3 * uL[t] - 1.0) ** 2 + 0.2 * x * v + 0.1 * x ** 2
            x = 0.9 * x + uL[t] + v
        return total + 0.5 * x ** 2

    T = uL.size
    starts = [np.full(T, c) for c in (-3.0, -1.0, 0.0, 0.4)]
    return min(minimize(cost, s, method="L-BFGS-B", bounds=[(None, 0.4)] * T,
                        options={"ftol": 1e-15, "gtol": 1e-12}).fun for s in starts)


def test_degree_two_follower_is_exact_and_globally_optimal() -> None:
    game = _game(lambda x, uL, uF, t: (uF[0] - 0.3 * uL[0] - 1.0) ** 2 + 0.2 * x[0] * uF[0]
                 + 0.1 * x[0] ** 2)
    x0 = np.array([0.5])
    res = so.solve(game, x0, backend="casadi")
    assert res.status is so.Status.OPTIMAL
    assert res.stats.extra["follower_response"]["convexity"] == "exact"
    assert "follower_global_gap" not in res.residuals  # nothing to re-solve
    assert np.all(res.u_follower <= 0.4 + 1e-9)
    best = _scipy_best(0.5, res.u_leader[:, 0])
    assert res.follower_cost == pytest.approx(best, rel=1e-8, abs=1e-10)


def test_convex_follower_off_polynomials_keeps_the_global_check() -> None:
    game = _game(lambda x, uL, uF, t: ca.exp(uF[0] + 0.3 * uL[0]) - uF[0] + 0.1 * x[0] ** 2)
    res = so.solve(game, np.array([0.5]), backend="casadi")
    assert res.status is so.Status.OPTIMAL
    assert res.stats.extra["follower_response"].get("convexity") != "exact"
    assert 0.0 <= res.residuals["follower_global_gap"] <= res.tol


def test_piecewise_follower_keeps_the_global_check() -> None:
    # convex, with a kink in its curvature at 0 that no one Hessian shows
    game = _game(lambda x, uL, uF, t: ca.if_else(uF[0] > 0, uF[0] ** 2, 3 * uF[0] ** 2)
                 + uL[0] * uF[0] + 0.1 * x[0] ** 2)
    res = so.solve(game, np.array([0.5]), backend="casadi")
    assert res.stats.extra["follower_response"].get("convexity") != "exact"
    assert "follower_global_gap" in res.residuals


def test_degree_two_follower_that_is_not_convex_is_refused() -> None:
    # concave in its own control; the stage-wise check and the whole-problem Hessian
    # both see it at any one point
    game = _game(lambda x, uL, uF, t: -(uF[0] ** 2) + uL[0] * uF[0] + x[0] ** 2)
    with pytest.raises(so.GameError, match="convex"):
        so.solve(game, np.array([0.5]), backend="casadi")
