"""An answer graded optimal is at least B-stationary, and its follower response is its own.

- Bilevel problems whose follower has many bounded variables and a kink at a
  point where every bound is bi-active (issue 19): the relaxed-complementarity
  solution there is only C- or weakly stationary.  The expected values come
  from the follower's closed-form response :math:`y = \\mathrm{clip}(x c, 0,
  1)` (a separable box QP), minimized over the leader's one variable by a grid
  and a bounded scalar refinement (numpy / scipy, no stackopt), and local
  optimality of a reported plan is checked on that 1-D function.
- Degenerate lower levels (LICQ fails: the feasible set one point): the
  reported response is that point within tol, or the result is not optimal.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
import pytest

casadi = pytest.importorskip("casadi")
ca = casadi

import stackopt as so  # noqa: E402
from stackopt.backends.casadi import homotopy as casadi_homotopy  # noqa: E402


def boxed(n: int, seed: int, scale: float = 1.0) -> tuple[so.Bilevel, Any]:
    """The issue's problem: c, d uniform in [-1, 1] (c drawn first), and its leader cost."""
    rng = np.random.default_rng(seed)
    c, d = scale * rng.uniform(-1, 1, n), rng.uniform(-1, 1, n)
    problem = so.Bilevel(1, n, lambda x, y: (x[0] - 1) ** 2 + ca.sumsqr(y - d),
                         lambda x, y: ca.sumsqr(y - x[0] * c),
                         follower_bounds=([0] * n, [1] * n), leader_bounds=([-3], [3]))

    def F(x: float) -> float:
        return float((x - 1) ** 2 + np.sum((np.clip(x * c, 0, 1) - d) ** 2))

    return problem, F


def global_min(F: Any) -> tuple[float, float]:
    """The minimum of a piecewise-quadratic F on [-3, 3]: a grid, then a bounded refinement."""
    from scipy.optimize import minimize_scalar

    xs = np.linspace(-3, 3, 60001)
    i = int(np.argmin([F(x) for x in xs]))
    res = minimize_scalar(F, bounds=(xs[max(i - 1, 0)], xs[min(i + 1, xs.size - 1)]),
                          method="bounded", options={"xatol": 1e-12})
    return float(res.x), float(res.fun)


def is_local_min(F: Any, x: float, value: float) -> bool:
    """No decrease of F beyond rounding at steps 1e-5 .. 1e-2 on either side (inside [-3, 3])."""
    for h in (1e-5, 1e-4, 1e-3, 1e-2):
        for s in (-h, h):
            if -3 <= x + s <= 3 and F(x + s) < value - 1e-9 * max(1.0, abs(value)):
                return False
    return True


def quiet(problem: so.Bilevel, **options: Any) -> Any:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return so.solve(problem, **options)


@pytest.mark.parametrize("n", [25, 50])
def test_the_issue_problem_escapes_its_kink_to_the_best_known_value(n: int) -> None:
    problem, F = boxed(n, 0)
    x_star, F_star = global_min(F)
    if n == 50:  # the issue's numbers, from the closed form
        assert F(0.0) == pytest.approx(21.547, abs=1e-3)
        assert (x_star, F_star) == pytest.approx((0.201, 21.139), abs=1e-3)
    r = quiet(problem)
    assert r.x[0] == pytest.approx(x_star, abs=1e-6)
    assert r.leader_cost == pytest.approx(F_star, rel=1e-7)
    assert r.y == pytest.approx(np.clip(r.x[0] * problem_c(n, 0), 0, 1), abs=1e-6)
    assert r.stats.extra["stationarity"]["escapes"] >= 1
    # optimal, or only the anticipated response's distance to the TRUE one fails
    failed = {k for k, v in r.residuals.items() if not v <= r.tol}
    assert r.status is so.Status.OPTIMAL or failed == {"follower_response_error"}


def problem_c(n: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1, 1, n)


def test_without_the_escape_the_kink_is_graded_not_optimal_naming_its_pairs(
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(casadi_homotopy, "ESCAPES", 0)
    problem, F = boxed(50, 0)
    with pytest.warns(so.InaccurateSolutionWarning,
                      match=r"(C-stationary|weakly stationary).*bi-active follower rows \[\d"):
        r = so.solve(problem)
    assert r.status is so.Status.OPTIMAL_INACCURATE
    assert abs(r.x[0]) < 1e-6 and F(1e-3) < F(r.x[0])  # the kink, and F decreases from it
    report = r.stats.extra["stationarity"]
    assert report["kind"] in ("C", "weak") and len(report["biactive"]) >= 25
    assert r.residuals["leader_mpcc_stationarity"] > 1e-3


@pytest.mark.parametrize("seed", range(6))
def test_random_bounded_followers_optimal_only_at_a_local_minimum(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    n = int(rng.integers(25, 61))
    scale = float(rng.uniform(0.5, 2.0))
    problem, F = boxed(n, 100 + seed, scale=scale)
    r = quiet(problem)
    assert r.status.ok
    # whatever the grade, the reported play is what happens: the TRUE response to the
    # plan and its cost (seed 101 was graded optimal at a leader cost 8.6e-5 below it)
    x = float(r.x[0])
    c = scale * np.random.default_rng(100 + seed).uniform(-1, 1, n)
    assert np.asarray(r.y).ravel() == pytest.approx(np.clip(x * c, 0, 1), abs=r.tol)
    assert r.leader_cost == pytest.approx(F(x), rel=r.tol)
    if r.status is so.Status.OPTIMAL:
        assert r.planned_leader_cost == pytest.approx(F(x), rel=r.tol)
        # the plan is a local minimum of the leader's cost under the TRUE response
        assert is_local_min(F, float(r.x[0]), F(float(r.x[0])))
    else:
        failed = {k for k, v in r.residuals.items() if not v <= r.tol}
        assert failed <= {"leader_mpcc_stationarity", "follower_response_error"}
        if "leader_mpcc_stationarity" in failed:
            assert r.stats.extra["stationarity"]["kind"] in ("C", "weak", "unverified")
    many = quiet(problem, starts=4, seed=seed)
    _, F_star = global_min(F)
    assert many.status.ok
    if many.status is so.Status.OPTIMAL:
        assert is_local_min(F, float(many.x[0]), F(float(many.x[0])))
        assert F(float(many.x[0])) >= F_star - 1e-9 * max(1.0, abs(F_star))


DEGENERATE = {
    # y**2 <= 0: y = 0 only (the issue's case: IPOPT ends at y = 1.35e-6)
    "square": (so.Bilevel(1, 1, lambda x, y: (x[0] - 1) ** 2 + (y[0] - 1) ** 2,
                          lambda x, y: (y[0] - x[0]) ** 2,
                          follower_constraints=lambda x, y: [y[0] ** 2]),
               lambda x: np.array([0.0])),
    # (y - x)**2 <= 0: y = x only, the follower pulled towards 2
    "shifted": (so.Bilevel(1, 1, lambda x, y: (x[0] - 1) ** 2 + (y[0] - 3) ** 2,
                           lambda x, y: (y[0] - 2) ** 2,
                           follower_constraints=lambda x, y: [(y[0] - x[0]) ** 2]),
                lambda x: np.array([x[0]])),
    # a disc of radius 0 in two variables
    "disc": (so.Bilevel(1, 2, lambda x, y: (x[0] - 1) ** 2 + ca.sumsqr(y - 1),
                        lambda x, y: ca.sumsqr(y - x[0]),
                        follower_constraints=lambda x, y: [ca.sumsqr(y)]),
             lambda x: np.zeros(2)),
}


@pytest.mark.parametrize("name", sorted(DEGENERATE))
@pytest.mark.parametrize("tol", [1e-7, 1e-6])
def test_degenerate_lower_level_is_its_one_point_or_not_optimal(name: str, tol: float) -> None:
    problem, feasible = DEGENERATE[name]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        r = so.solve(problem, tol=tol)
    if r.status is so.Status.OPTIMAL:
        y = feasible(r.x)
        assert np.max(np.abs(r.y - y)) <= tol * max(1.0, float(np.max(np.abs(y))))
    else:
        assert r.status.ok  # the point is reported, with the residuals that failed
        failed = {k for k, v in r.residuals.items() if not v <= tol}
        # LICQ fails at the one feasible point: either the anticipated response is off
        # in the follower's variables, or the leader's multipliers grow without bound
        assert failed and failed <= {"follower_response_error", "leader_stationarity"}
        assert all(any(k in str(w.message) for w in caught) for k in failed)


def test_the_issue_degenerate_case_is_not_optimal_at_its_wrong_point() -> None:
    problem, _ = DEGENERATE["square"]
    r = quiet(problem, tol=1e-7)
    assert not (r.status is so.Status.OPTIMAL and abs(r.y[0]) > 1e-7)
    # the played response is the TRUE follower's (y = 0 within tol)
    assert abs(r.y[0]) <= 1e-7 and r.follower_cost == pytest.approx(1.0, abs=1e-7)
    # an anticipated y that violates y**2 <= 0 by y**2 only shows in the follower's
    # variables, not in its rows: optimal only if that distance is within tol
    if r.status is so.Status.OPTIMAL:
        assert r.residuals.get("follower_response_error", 0.0) <= r.tol
