r"""Conic lower levels: ``follower_cones`` on Bilevel problems and on a game's follower.

Every expected value here is derived by hand (the docstrings) or from a
second formulation written in this file with cvxpy from the game's own
matrices (sharing nothing with the backend's symbols).  The projection
onto the second-order cone :math:`\mathcal K = \{(s, w): \|w\| \le s\}`
used in the derivations (e.g. Boyd and Vandenberghe, Convex Optimization,
exercise 8.3): for :math:`(s, w)` with :math:`\|w\| \le s` it is the point
itself, with :math:`\|w\| \le -s` the apex, otherwise
:math:`\tfrac{s + \|w\|}{2} (1, w / \|w\|)`.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import stackopt as so
from stackopt.result import Status

ca = pytest.importorskip("casadi")
cp = pytest.importorskip("cvxpy")
pytestmark = [pytest.mark.casadi, pytest.mark.qp]

TOL = 1e-6
INF = float("inf")


def cone(x: object, y: object) -> tuple[object, object]:
    """The 3-D cone :math:`\\|(y_2, y_3)\\| \\le y_1`."""
    return y[0], y[1:3]  # type: ignore[index]


def projection_problem(**kwargs: object) -> so.Bilevel:
    r"""The follower projects :math:`(x, 1, 0)` onto the cone; the leader pays :math:`\|y\|^2`.

    .. math::

        \min_x (x - 1)^2 + \|y\|^2,\quad
        y = \arg\min_{y \in \mathcal K} (y_1 - x)^2 + (y_2 - 1)^2 + y_3^2,
        \quad -3 \le x \le 3.

    By the projection: :math:`y = 0` for :math:`x \le -1` (F >= 4), :math:`y
    = (x, 1, 0)` for :math:`x \ge 1` (F >= 2), and :math:`y = \tfrac{1 +
    x}{2}(1, 1, 0)` between, where :math:`F = (x - 1)^2 + (1 + x)^2 / 2` is
    least at :math:`x = 1/3`: the optimum :math:`F^* = 4/3`,
    :math:`y^* = (2/3, 2/3, 0)`.
    """
    return so.Bilevel(1, 3, lambda x, y: (x[0] - 1) ** 2 + ca.sumsqr(y),
                      lambda x, y: (y[0] - x[0]) ** 2 + (y[1] - 1) ** 2 + y[2] ** 2,
                      leader_bounds=([-3], [3]), **kwargs)


def apex_problem(**kwargs: object) -> so.Bilevel:
    r"""The follower's optimum is the cone's apex at the leader's optimum.

    .. math::

        \min_x (x - 1/2)^2 + 10 y_1,\quad
        y = \arg\min_{y \in \mathcal K} \tfrac12 \|y - (-1, x, 0)\|^2 .

    :math:`(-1, x, 0)` is in the polar cone :math:`-\mathcal K` for
    :math:`|x| \le 1`: the projection is the apex :math:`y = 0` and :math:`F
    = (x - 1/2)^2`; for :math:`|x| > 1`, :math:`y_1 = (|x| - 1)/2 > 0` and
    :math:`F > 1/4`.  The optimum: :math:`x^* = 1/2`, :math:`y^* = 0`,
    :math:`F^* = 0`, the follower's dual :math:`(1, -1/2, 0)` inside the cone.
    """
    return so.Bilevel(1, 3, lambda x, y: (x[0] - 0.5) ** 2 + 10 * y[0],
                      lambda x, y: 0.5 * ((y[0] + 1) ** 2 + (y[1] - x[0]) ** 2 + y[2] ** 2),
                      leader_bounds=([-3], [3]), **kwargs)


def disc_problem() -> so.Bilevel:
    r"""A linear follower on a disc whose radius is the leader's decision.

    .. math::

        \min_{0 \le x \le 2} (x - 3)^2 + 2 (y_1 + y_2),\quad
        y = \arg\min \{-y_1 - y_2 : \|(y_1, y_2)\| \le x\}.

    The follower's unique optimum is :math:`y = \tfrac{x}{\sqrt 2}(1, 1)`,
    so :math:`F = (x - 3)^2 + 2\sqrt 2 x`, least at :math:`x^* = 3 - \sqrt 2`:
    :math:`F^* = 6\sqrt 2 - 2`, :math:`y^*_i = 3/\sqrt 2 - 1`.
    """
    return so.Bilevel(1, 2, lambda x, y: (x[0] - 3) ** 2 + 2 * (y[0] + y[1]),
                      lambda x, y: -y[0] - y[1],
                      follower_cones=[lambda x, y: (x[0], y)], leader_bounds=([0], [2]))


def test_projection_follower_reaches_the_derived_optimum() -> None:
    res = so.solve(projection_problem(follower_cones=[cone]), tol=TOL)
    assert res.status is Status.OPTIMAL
    np.testing.assert_allclose(res.x, [1 / 3], atol=1e-6)
    np.testing.assert_allclose(res.y, [2 / 3, 2 / 3, 0.0], atol=1e-6)
    assert res.leader_cost == pytest.approx(4 / 3, abs=1e-7)
    # the follower was re-solved as a conic program, not by the leader's KKT system
    assert res.stats.extra["follower_response"]["solver"] == "clarabel"


def test_follower_at_the_apex_of_a_3d_cone() -> None:
    with warnings.catch_warnings():
        # the anticipated response and the re-solved one, both ~1e-11, are one response
        warnings.simplefilter("error")
        res = so.solve(apex_problem(follower_cones=[cone]), tol=TOL)
    assert res.status is Status.OPTIMAL
    np.testing.assert_allclose(res.x, [0.5], atol=1e-6)
    np.testing.assert_allclose(res.y, 0.0, atol=1e-8)
    assert res.leader_cost == pytest.approx(0.0, abs=1e-7)
    assert res.follower_unique is not False


def test_cone_whose_radius_is_the_leader_decision() -> None:
    res = so.solve(disc_problem(), tol=TOL)
    assert res.status is Status.OPTIMAL
    np.testing.assert_allclose(res.x, [3 - np.sqrt(2)], atol=1e-6)
    np.testing.assert_allclose(res.y, [3 / np.sqrt(2) - 1] * 2, atol=1e-6)
    assert res.leader_cost == pytest.approx(6 * np.sqrt(2) - 2, abs=1e-6)


def test_a_cone_and_a_bound_together() -> None:
    r"""The disc problem with the bound :math:`y_1 \le 1/2` (scalar and conic pairs).

    For :math:`x > 1/\sqrt 2` the disc's optimum :math:`\tfrac{x}{\sqrt 2}(1, 1)`
    violates the bound: :math:`y = (1/2, \sqrt{x^2 - 1/4})` and
    :math:`F = (x - 3)^2 + 1 + 2\sqrt{x^2 - 1/4}`, stationary where
    :math:`(3 - x)\sqrt{x^2 - 1/4} = x` (a root in (1.5, 2), found here by
    bisection; F there is about 5.9, below the other branch's least value
    :math:`F(1/\sqrt 2) = 7.24`).
    """
    def gap(x: float) -> float:
        return (3 - x) * np.sqrt(x * x - 0.25) - x

    lo, hi = 1.5, 2.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if gap(mid) > 0 else (lo, mid)
    x = 0.5 * (lo + hi)
    problem = so.Bilevel(1, 2, lambda x, y: (x[0] - 3) ** 2 + 2 * (y[0] + y[1]),
                         lambda x, y: -y[0] - y[1],
                         follower_cones=[lambda x, y: (x[0], y)], leader_bounds=([0], [2]),
                         follower_bounds=([-INF, -INF], [0.5, INF]))
    res = so.solve(problem, tol=TOL)
    assert res.status is Status.OPTIMAL
    np.testing.assert_allclose(res.x, [x], atol=1e-6)
    np.testing.assert_allclose(res.y, [0.5, np.sqrt(x * x - 0.25)], atol=1e-6)
    assert res.leader_cost == pytest.approx((x - 3) ** 2 + 1 + 2 * np.sqrt(x * x - 0.25),
                                            abs=1e-7)


def test_issue_example_as_a_cone_and_as_a_square_root() -> None:
    """Issue 19's ``sqrt(y2**2 + y3**2) - y1 <= 0`` solves as a cone.

    As the old constraint the NLP's gradient is NaN at the apex: it fails
    (a status, never a wrong number graded optimal).
    """
    res = so.solve(apex_problem(follower_cones=[lambda x, y: (y[0], [y[1], y[2]])]), tol=TOL)
    assert res.status is Status.OPTIMAL and res.leader_cost == pytest.approx(0.0, abs=1e-7)
    old = apex_problem(follower_constraints=lambda x, y: [
        ca.sqrt(y[1] ** 2 + y[2] ** 2) - y[0]])
    with pytest.warns(so.InaccurateSolutionWarning):
        failed = so.solve(old, tol=TOL)
    assert failed.status is not Status.OPTIMAL or failed.leader_cost == pytest.approx(
        0.0, abs=1e-7)


def test_multistart_keeps_the_optimum() -> None:
    res = so.solve(projection_problem(follower_cones=[cone]), tol=TOL, starts=4)
    assert res.status is Status.OPTIMAL
    assert res.leader_cost == pytest.approx(4 / 3, abs=1e-7)


def _cone_game(seed: int, radius: float, T: int = 3) -> tuple[so.ConvexGame, np.ndarray]:
    """A random game whose follower's controls keep :math:`\\|u^F_t\\| \\le 1`."""
    rng = np.random.default_rng(seed)
    n, mL, mF = 2, 1, 2
    A = rng.normal(size=(n, n))
    A *= radius / max(abs(np.linalg.eigvals(A)))
    BL, BF = rng.normal(size=(n, mL)), rng.normal(size=(n, mF))
    leader = so.PlayerModel.from_quadratic(
        so.QuadraticCost(np.eye(n), np.eye(mL), np.eye(n)), "leader")
    follower = so.PlayerModel.from_quadratic(
        so.QuadraticCost(np.diag([2.0, 1.0]), 0.5 * np.eye(mF), np.eye(n)), "follower",
        follower_cones=[lambda x, u_leader, u_follower, t: (1, u_follower)])
    return (so.ConvexGame(A, BL, BF, leader, follower, horizon=T),
            rng.normal(size=n) * 3)


def _follower_by_cvxpy(game: so.ConvexGame, x0: np.ndarray, u_leader: np.ndarray,
                       ball: bool = True) -> tuple[np.ndarray, float]:
    """The follower's problem at the plan, written from the game's matrices.

    An interior-point solve ends at a duality gap: its cost is accurate to
    about the gap (1e-9 relative), its controls to about the square root of
    the absolute gap over the curvature (1e-4 here, with costs ~100).
    """
    T, n, mF = game.horizon, game.n, game.m_follower
    cost = game.follower.quadratic
    U, X = cp.Variable((T, mF)), cp.Variable((T + 1, n))
    rows = [X[0] == x0]
    rows += [X[t + 1] == game.A @ X[t] + game.B_leader @ u_leader[t] + game.B_follower @ U[t]
             for t in range(T)]
    rows += [cp.norm(U[t]) <= 1 for t in range(T) if ball]
    J = sum(cp.quad_form(X[t], cost.Q) + cp.quad_form(U[t], cost.R) for t in range(T))
    problem = cp.Problem(cp.Minimize(J + cp.quad_form(X[T], cost.Q_terminal)), rows)
    problem.solve(solver=cp.CLARABEL, tol_gap_abs=1e-9, tol_gap_rel=1e-9, tol_feas=1e-9)
    assert problem.status == "optimal"
    return np.asarray(U.value), float(problem.value)


@pytest.mark.parametrize(("seed", "radius", "T"), [(3, 0.8, 3), (4, 2.0, 3), (5, 3.5, 3),
                                                   (8, 3.5, 10)])
def test_game_follower_with_a_cone_on_its_control(seed: int, radius: float, T: int) -> None:
    game, x0 = _cone_game(seed, radius, T)
    res = so.solve(game, x0, backend="casadi", tol=TOL)
    assert res.status is Status.OPTIMAL
    assert np.all(np.linalg.norm(res.u_follower, axis=1) <= 1 + 1e-9)
    u, value = _follower_by_cvxpy(game, x0, res.u_leader)
    assert res.follower_cost == pytest.approx(value, rel=1e-8)
    np.testing.assert_allclose(res.u_follower, u, atol=1e-3)


def test_non_affine_cones_are_refused() -> None:
    with pytest.raises(so.GameError, match=r"follower_cones\[0\]: t is not affine in y"):
        projection_problem(follower_cones=[lambda x, y: (y[0] ** 2, y[1:3])])
    with pytest.raises(so.GameError, match=r"follower_cones\[1\]: v is not affine in y"):
        projection_problem(follower_cones=[cone, lambda x, y: (y[0], [y[1] * y[2]])])
    # nonlinear in the leader's decision is fine: still a cone in y
    projection_problem(follower_cones=[lambda x, y: (y[0] + x[0] ** 2, y[1:3])])
    game, x0 = _cone_game(3, 0.8)
    bad = game.follower.with_constraints(follower_cones=[
        lambda x, u_leader, u_follower, t: (1, u_follower ** 2)])
    with pytest.raises(so.GameError, match=r"follower\.follower_cones\[0\] \(stage t=0\): v "
                                           r"is not affine"):
        so.solve(game.with_follower(bad), x0, backend="casadi")


def test_bad_cone_input_names_the_argument() -> None:
    with pytest.raises(so.GameError, match=r"follower_cones\[0\] must return a pair \(t, v\)"):
        projection_problem(follower_cones=[lambda x, y: y[0]])
    with pytest.raises(so.GameError, match=r"follower_cones\[0\] \(its t\) must return a "
                                           r"scalar"):
        projection_problem(follower_cones=[lambda x, y: (y[0:2], y[1:3])])
    with pytest.raises(so.GameError, match=r"follower_cones\[1\] must be a function"):
        projection_problem(follower_cones=[cone, 3.0])
    with pytest.raises(so.GameError, match=r"follower_cones must be a sequence"):
        projection_problem(follower_cones=3.0)
    with pytest.raises(so.GameError, match=r"PlayerModel\.follower_cones\[0\] must be a "
                                           r"function"):
        so.PlayerModel(stage_cost=lambda x, uL, uF, t: 0, follower_cones=["cone"])


@pytest.mark.parametrize("backend", [pytest.param("qp", marks=pytest.mark.qp),
                                     pytest.param("global", marks=getattr(pytest.mark, "global")),
                                     "ilq"])
def test_backends_without_cones_refuse_them(backend: str) -> None:
    game, x0 = _cone_game(3, 0.8)
    info = "feedback" if backend == "ilq" else "open_loop"
    with pytest.raises(so.GameError, match=rf"follower_cones .* casadi backend only: the "
                                           rf"{backend} backend"):
        so.solve(game, x0, backend=backend, info=info)
    if backend != "ilq":
        with pytest.raises(so.GameError, match="follower_cones"):
            so.solve(projection_problem(follower_cones=[cone]), backend=backend)


def test_cones_on_the_leader_are_refused() -> None:
    game, x0 = _cone_game(3, 0.8)
    leader = game.leader.with_constraints(follower_cones=[
        lambda x, u_leader, u_follower, t: (1, u_leader)])
    with pytest.raises(so.GameError, match=r"leader\.follower_cones"):
        so.solve(game.with_leader(leader), x0, backend="casadi")


def test_cones_on_one_of_several_followers_are_refused() -> None:
    game, x0 = _cone_game(3, 0.8)
    plain = so.PlayerModel.from_quadratic(
        so.QuadraticCost(np.eye(2), np.eye(1), np.eye(2)), "follower")
    several = so.ConvexGame(game.A, game.B_leader, [game.B_follower, np.ones((2, 1))],
                            game.leader, [game.follower, plain], horizon=game.horizon)
    with pytest.raises(so.GameError, match="follower_cones are supported with one follower"):
        so.solve(several, x0, backend="casadi")


def test_a_belief_with_a_cone_against_a_follower_without() -> None:
    """The leader plans against a cone the TRUE follower does not have: the truth plays.

    The realized play is the TRUE follower's unconstrained response (its
    controls leave the unit ball), and the plan is optimal against the belief.
    """
    game, x0 = _cone_game(3, 0.8)
    truth = game.follower.with_constraints(follower_cones=())
    free = game.with_follower(truth)
    res = so.solve(free, x0, backend="casadi", belief=game.follower, tol=TOL)
    assert res.status is Status.OPTIMAL
    planned = so.solve(game, x0, backend="casadi", tol=TOL)
    np.testing.assert_allclose(res.u_leader, planned.u_leader, atol=1e-6)
    u, value = _follower_by_cvxpy(free, x0, res.u_leader, ball=False)
    assert res.follower_cost == pytest.approx(value, rel=1e-8)
    np.testing.assert_allclose(res.u_follower, u, atol=1e-3)


def test_a_plan_at_a_biactive_cone_pair_is_not_graded_optimal() -> None:
    r"""Both the follower's cone and its dual at the apex: B-stationarity is not tested there.

    :math:`y = \mathrm{proj}_{\mathcal K}(x, 0, 0)` is :math:`(x, 0, 0)` for
    :math:`x \ge 0` and the apex for :math:`x \le 0`, so :math:`F = x^2 + y_1`
    is least at :math:`x = 0`, where :math:`y = 0` and the follower's dual
    :math:`y - (x, 0, 0) = 0` too.  The plan is right, but the pair's conic
    pieces are not checked: ``optimal_inaccurate``, with a warning saying why.
    """
    problem = so.Bilevel(1, 3, lambda x, y: x[0] ** 2 + y[0],
                         lambda x, y: 0.5 * ((y[0] - x[0]) ** 2 + y[1] ** 2 + y[2] ** 2),
                         follower_cones=[cone], leader_bounds=([-3], [3]))
    with pytest.warns(so.InaccurateSolutionWarning, match="status optimal_inaccurate"), \
            pytest.warns(so.InaccurateSolutionWarning, match=r"cone pairs \[0\] .* at the apex"):
        res = so.solve(problem, tol=TOL)
    assert res.status is Status.OPTIMAL_INACCURATE
    assert res.residuals["leader_mpcc_stationarity"] == 1.0
    assert abs(res.x[0]) < 1e-5 and res.stats.extra["stationarity"]["kind"] == "cone"
