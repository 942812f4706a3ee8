"""Exact derivatives of NLP solutions and of the convex-game realized cost (issue 5, item 2).

Expected values: closed-form derivatives of small NLPs, central finite
differences of the PUBLIC realized cost (``simulate_belief_update`` with the
casadi backend, a separate code path from the implicit differentiation), and
the LQ search's own exact gradient (CasADi AD through the closed-form OLSE
recursion) for a converted LQ game.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
import pytest
from stackopt.problems import get
from strategies import random_game
from tolerances import SENSITIVITY

import stackopt as so

pytestmark = pytest.mark.casadi

ca = pytest.importorskip("casadi")


def _modules() -> tuple[Any, Any, Any]:
    from stackopt import search
    from stackopt.backends.casadi import sensitivity as sensitivity
    from stackopt.games import convex as convex

    return convex, search, sensitivity


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b)) / max(1.0, float(np.max(np.abs(b)))))


def _fd_of_public_path(game: Any, x0: np.ndarray, tau: int, fam: Any, template: Any,
                       z: np.ndarray, step: float = SENSITIVITY["fd_step"]) -> np.ndarray:
    """Central differences of the realized cost as simulate_belief_update plays it."""
    d = fam.dim

    def J(v: np.ndarray) -> float:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            sim = so.simulate_belief_update(
                game, x0, "open_loop", template.with_quadratic(fam.belief(v[:d])),
                template.with_quadratic(fam.belief(v[d:])), tau, backend="casadi")
        assert sim.status.ok
        return float(sim.leader_cost)

    out = np.zeros(z.size)
    for i in range(z.size):
        e = np.zeros(z.size)
        e[i] = step
        out[i] = (J(z + e) - J(z - e)) / (2 * step)
    return out


def _exact(game: Any, x0: np.ndarray, tau: int, fam: Any, template: Any,
           z: np.ndarray) -> tuple[float, np.ndarray, str, Any]:
    """The search's exact objective at z: cost, gradient, its label, and the raw evaluation."""
    _, S, sens_mod = _modules()
    sens = sens_mod.RealizedCostSensitivity(game, x0, tau, template)
    obj = S.ConvexObjective(fam, lambda b1, b2: np.nan, sens, penalty=np.inf)
    cost, grad = obj(z)
    d = fam.dim
    raw = sens.evaluate(fam.belief(z[:d]), fam.belief(z[d:]))
    return cost, grad, obj.evaluations[-1].gradient, raw


# --------------------------------------------------------------------------
# NLPSensitivity on problems with closed-form derivatives
# --------------------------------------------------------------------------

def _solve(solver: Any, p: float, **bounds: Any) -> dict[str, np.ndarray]:
    sol = solver(x0=0.0, p=p, **bounds)
    return {k: np.asarray(v, dtype=float).ravel() for k, v in sol.items()}


@pytest.mark.parametrize("as_bound", [False, True])
def test_projection_derivative_and_degeneracy(as_bound: bool) -> None:
    """w*(p) = min(p, 1): dw/dp = 1 below the bound, 0 above it, no derivative at p = 1."""
    *_, sens_mod = _modules()
    w, p = ca.SX.sym("w"), ca.SX.sym("p")
    nlp = {"x": w, "p": p, "f": (w - p) ** 2, "g": ca.SX(0, 1) if as_bound else w}
    solver = ca.nlpsol("proj", "ipopt", nlp, {"ipopt": {"print_level": 0, "tol": 1e-12,
                                                        "bound_relax_factor": 0.0},
                                              "print_time": False})
    sens = sens_mod.NLPSensitivity(solver)
    if as_bound:
        kw = {"lbx": -np.inf, "ubx": 1.0}
        box = (np.array([-np.inf]), np.array([1.0]), np.zeros(0), np.zeros(0))
    else:
        kw = {"lbg": -np.inf, "ubg": 1.0}
        box = (np.array([-np.inf]), np.array([np.inf]), np.array([-np.inf]), np.array([1.0]))
    for pv, expected in ((0.3, 1.0), (1.7, 0.0)):
        sol = _solve(solver, pv, **kw)
        active = sens.active_set(sol["x"], np.array([pv]), sol["lam_g"], sol["lam_x"], box)
        assert active.degenerate == 0
        assert active.active_inequalities == (1 if pv > 1 else 0)
        dp = sens.vjp(sol["x"], np.array([pv]), sol["lam_g"], active, np.ones(1))
        assert dp == pytest.approx([expected], abs=SENSITIVITY["closed_form"])
    sol = _solve(solver, 1.0, **kw)
    active = sens.active_set(sol["x"], np.array([1.0]), sol["lam_g"], sol["lam_x"], box)
    assert active.degenerate == 1


def test_parametric_equality_and_hessian_blocks() -> None:
    r"""min w1^2 + p w2^2 s.t. w1 + w2 = 1: w = (p, 1) / (1 + p), checked by hand."""
    *_, sens_mod = _modules()
    w, p = ca.SX.sym("w", 2), ca.SX.sym("p")
    nlp = {"x": w, "p": p, "f": w[0] ** 2 + p * w[1] ** 2, "g": w[0] + w[1]}
    solver = ca.nlpsol("eq", "ipopt", nlp, {"ipopt": {"print_level": 0, "tol": 1e-12},
                                            "print_time": False})
    sens = sens_mod.NLPSensitivity(solver)
    pv = 2.0
    sol = solver(x0=[0, 0], p=pv, lbg=1.0, ubg=1.0)
    wv, lam_g, lam_x = (np.asarray(sol[k]).ravel() for k in ("x", "lam_g", "lam_x"))
    assert wv == pytest.approx([pv / (1 + pv), 1 / (1 + pv)], rel=SENSITIVITY["closed_form"])
    box = (np.full(2, -np.inf), np.full(2, np.inf), np.ones(1), np.ones(1))
    active = sens.active_set(wv, np.array([pv]), lam_g, lam_x, box)
    # dw/dp = (1, -1) / (1 + p)^2; reverse products with the unit vectors
    for k, expected in ((0, 1 / (1 + pv) ** 2), (1, -1 / (1 + pv) ** 2)):
        bar = np.zeros(2)
        bar[k] = 1.0
        got = sens.vjp(wv, np.array([pv]), lam_g, active, bar)
        assert got == pytest.approx([expected], rel=SENSITIVITY["closed_form"])


# --------------------------------------------------------------------------
# The realized cost of a convex game: exact gradient against FD and the LQ search
# --------------------------------------------------------------------------

def test_lq_game_matches_lq_search_gradient_and_fd() -> None:
    """An LQGame converted with from_lq: the convex gradient IS the LQ search's AD gradient."""
    convex, S, _ = _modules()
    lq, _, x0 = random_game(11, 3, 2, 2, 6, 1.2)
    game = convex.ConvexGame.from_lq(lq)
    fam = S.CholeskyFamily(lq.follower)
    rng = np.random.default_rng(0)
    z = 0.3 * rng.standard_normal(2 * fam.dim)
    tau = 2
    cost, grad, label, _ = _exact(game, x0, tau, fam, game.follower, z)
    assert label == "exact"
    lq_obj = S.Objective(S.Realized(lq, x0, "open_loop", tau), fam)
    J_lq, g_lq = lq_obj.fun(z)
    assert cost == pytest.approx(float(J_lq), rel=SENSITIVITY["value_vs_lq"])
    assert _rel(grad, np.asarray(g_lq).ravel()) <= SENSITIVITY["exact_vs_lq"]
    fd = _fd_of_public_path(game, x0, tau, fam, game.follower, z)
    assert _rel(grad, fd) <= SENSITIVITY["exact_vs_fd"]


def _pseudo_huber(z: Any, delta: float = 0.5) -> Any:
    return ca.sum1(delta ** 2 * (ca.sqrt(1 + (z / delta) ** 2) - 1))


def _case(name: str) -> tuple[Any, np.ndarray, int, Any, Any, np.ndarray, bool]:
    """(game, x0, tau, family, belief template, theta, active inequalities expected)."""
    convex, S, _ = _modules()
    p = get("appendix_b")
    unconstrained = convex.PlayerModel.from_quadratic(p.game.follower, "follower")
    z = np.array([0.4, -0.3, -0.2, 0.5])
    fam = S.DiagonalFamily(p.game.follower)
    if name == "leader_bounds_active":  # the free plans reach -2.66 and -1.81
        g = convex.ConvexGame.from_lq(p.game, leader=dict(u_lower=[-1.5], u_upper=[1.5]))
        return g, p.x0, 3, fam, g.follower, z, True
    if name == "leader_bounds_inactive":
        g = convex.ConvexGame.from_lq(p.game, leader=dict(u_lower=[-300.0], u_upper=[300.0]))
        return g, p.x0, 3, fam, g.follower, z, False
    if name == "follower_limits_active":
        g = convex.ConvexGame.from_lq(p.game, follower=dict(u_lower=[-1.0], u_upper=[1.0]))
        return g, p.x0, 3, fam, unconstrained, z, True
    if name == "follower_limits_inactive":
        g = convex.ConvexGame.from_lq(p.game, follower=dict(u_lower=[-100.0], u_upper=[100.0]))
        return g, p.x0, 3, fam, unconstrained, z, False
    lq, _, x0 = random_game(5, 2, 1, 1, 8, 1.1)
    fam = S.DiagonalFamily(lq.follower)
    rng = np.random.default_rng(3)
    z = 0.3 * rng.standard_normal(2 * fam.dim)
    if name == "huber_leader_with_bounds":
        leader = convex.PlayerModel(
            stage_cost=lambda x, uL, uF, t: _pseudo_huber(x - 0.5) + 0.5 * ca.sumsqr(uL),
            terminal_cost=lambda x: 3 * _pseudo_huber(x), u_lower=[-0.4], u_upper=[0.4])
        follower = convex.PlayerModel.from_quadratic(lq.follower, "follower",
                                                     u_lower=[-0.5], u_upper=[0.5])
        g = convex.ConvexGame(lq.A, lq.B_leader, lq.B_follower, leader, follower, 8)
        unc = convex.PlayerModel.from_quadratic(lq.follower, "follower")
        return g, 3 * x0, 4, fam, unc, z, True
    raise AssertionError(name)


CASES = ["leader_bounds_active", "leader_bounds_inactive", "follower_limits_active",
         "follower_limits_inactive", "huber_leader_with_bounds"]


@pytest.mark.parametrize("name", CASES)
def test_exact_gradient_matches_fd_of_the_realized_cost(name: str) -> None:
    game, x0, tau, fam, template, z, expect_active = _case(name)
    cost, grad, label, raw = _exact(game, x0, tau, fam, template, z)
    assert label == "exact" and raw.degenerate == 0
    assert (raw.active_inequalities > 0) == expect_active
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        sim = so.simulate_belief_update(game, x0, "open_loop",
                                        template.with_quadratic(fam.belief(z[:fam.dim])),
                                        template.with_quadratic(fam.belief(z[fam.dim:])), tau,
                                        backend="casadi")
    assert cost == pytest.approx(sim.leader_cost, rel=SENSITIVITY["value_vs_simulate"])
    fd = _fd_of_public_path(game, x0, tau, fam, template, z)
    assert _rel(grad, fd) <= SENSITIVITY["exact_vs_fd"]
    assert np.max(np.abs(grad)) > 0  # a zero Jacobian (the earlier failure) would fail here


def test_nonquadratic_true_follower_with_limits() -> None:
    """Log-sum-exp true follower with input limits, pseudo-Huber leader (tests/test_casadi)."""
    convex, S, _ = _modules()
    A = np.array([[1.0, 0.3], [0.0, 1.0]])
    leader = convex.PlayerModel(
        stage_cost=lambda x, uL, uF, t: _pseudo_huber(x - np.array([np.sin(0.5 * t), 0.0]))
        + 0.5 * ca.sumsqr(uL), terminal_cost=lambda x: 5 * _pseudo_huber(x))
    follower = convex.PlayerModel(
        stage_cost=lambda x, uL, uF, t: (ca.log(ca.exp(x[0] - 1) + ca.exp(-x[0] - 1) + 1)
                                         + 2 * ca.sumsqr(uF) + 0.5 * ca.sumsqr(uF - 0.5 * uL)),
        terminal_cost=lambda x: ca.log(ca.exp(x[1]) + ca.exp(-x[1])),
        u_lower=[-0.15], u_upper=[0.15])
    game = convex.ConvexGame(A, [[0.05], [0.3]], [[0.3], [0.1]], leader, follower, horizon=10)
    x0 = np.array([2.0, -1.0])
    base = so.QuadraticCost(np.diag([0.5, 0.2]), [[2.5]])
    fam = S.DiagonalFamily(base)
    template = convex.PlayerModel.from_quadratic(base, "follower")
    z = np.array([0.2, -0.4, 0.3, 0.1, 0.5, -0.2])
    cost, grad, label, raw = _exact(game, x0, 4, fam, template, z)
    assert label == "exact" and raw.active_inequalities > 0
    fd = _fd_of_public_path(game, x0, 4, fam, template, z)
    assert _rel(grad, fd) <= SENSITIVITY["exact_vs_fd"]


def test_random_constrained_games_exact_or_flagged() -> None:
    """Random LQ games with active leader and/or follower limits (unstable A included).

    Limits at 60 % of the unconstrained play's peak make them active.  Every point
    is either exact and agrees with central differences, or flagged degenerate
    (never a silent wrong number); flags are rare.
    """
    convex, S, _ = _modules()
    exact = 0
    seeds = range(12)
    for seed in seeds:
        rng = np.random.default_rng(100 + seed)
        n, mL, mF, T = (int(rng.integers(1, 4)), int(rng.integers(1, 3)),
                        int(rng.integers(1, 3)), int(rng.integers(2, 9)))
        lq, _, x0 = random_game(seed, n, mL, mF, T, float(rng.uniform(0.5, 1.3)))
        tau = int(rng.integers(1, T + 1))
        fam = S.DiagonalFamily(lq.follower)
        z = 0.4 * rng.standard_normal(2 * fam.dim)
        free = so.simulate_belief_update(lq, x0, "open_loop", fam.belief(z[:fam.dim]),
                                         fam.belief(z[fam.dim:]), tau)
        bl, bf = (0.6 * float(np.max(np.abs(u))) for u in (free.u_leader, free.u_follower))
        limits: dict[str, Any] = {}
        if seed % 3 != 1:
            limits["leader"] = dict(u_lower=[-bl] * mL, u_upper=[bl] * mL)
        if seed % 3 != 0:
            limits["follower"] = dict(u_lower=[-bf] * mF, u_upper=[bf] * mF)
        game = convex.ConvexGame.from_lq(lq, **limits)
        template = convex.PlayerModel.from_quadratic(lq.follower, "follower")
        _, grad, label, raw = _exact(game, x0, tau, fam, template, z)
        assert label in ("exact", "degenerate/fd"), (seed, label)
        if label == "exact":
            exact += 1
            assert raw.active_inequalities > 0, seed
            fd = _fd_of_public_path(game, x0, tau, fam, template, z)
            assert _rel(grad, fd) <= SENSITIVITY["exact_vs_fd"], seed
        else:
            assert raw.degenerate > 0 and raw.grad_beta1 is None
    assert exact >= len(seeds) - 2


def test_degenerate_active_set_is_detected_and_falls_back() -> None:
    """A leader bound exactly at the unconstrained plan's peak: zero multiplier, on the bound."""
    convex, S, sens_mod = _modules()
    p = get("appendix_b")
    fam = S.DiagonalFamily(p.game.follower)
    z = np.array([0.4, -0.3, -0.2, 0.5])
    free = so.solve(p.game, p.x0, belief=fam.belief(z[:2]))
    peak = float(np.max(free.u_leader))
    game = convex.ConvexGame.from_lq(p.game, leader=dict(u_upper=[peak]))
    sens = sens_mod.RealizedCostSensitivity(game, p.x0, 3)
    raw = sens.evaluate(fam.belief(z[:2]), fam.belief(z[2:]))
    assert raw.reason == "degenerate" and raw.degenerate >= 1 and raw.grad_beta1 is None
    obj = S.ConvexObjective(fam, lambda b1, b2: np.nan, sens, penalty=np.inf)
    cost, grad = obj(z)
    assert obj.evaluations[-1].gradient == "degenerate/fd" and obj.fallbacks == 1
    assert np.all(np.isfinite(grad))
    assert cost == pytest.approx(raw.cost, rel=SENSITIVITY["value_vs_simulate"])
    # Moving the bound off the peak restores strict complementarity and the exact gradient.
    for bound in (1.05 * peak, 0.95 * peak):
        g2 = convex.ConvexGame.from_lq(p.game, leader=dict(u_upper=[bound]))
        out = sens_mod.RealizedCostSensitivity(g2, p.x0, 3).evaluate(fam.belief(z[:2]),
                                                                     fam.belief(z[2:]))
        assert out.reason == "" and out.grad_beta1 is not None


# --------------------------------------------------------------------------
# search_convex with exact gradients
# --------------------------------------------------------------------------

def _search(game: Any, x0: np.ndarray, **kw: Any) -> Any:
    _, S, _ = _modules()
    return S.search_convex(game, x0, 3, "diagonal", **kw)


@pytest.mark.qp
def test_search_convex_exact_is_default_deterministic_and_certified() -> None:
    convex, _, _ = _modules()
    p = get("appendix_b")
    game = convex.ConvexGame.from_lq(p.game, leader=dict(u_lower=[-3.0], u_upper=[3.0]))
    runs = [_search(game, p.x0, n_starts=2, maxiter=15, seed=4) for _ in range(2)]
    res = runs[0]
    assert res.gradient == "exact" and res.gradient_fallbacks == 0
    assert all(e.gradient == "exact" for e in res.evaluations)
    assert res.certificate.passed and res.best_cost <= res.true_cost
    assert [e.cost for e in runs[1].evaluations] == [e.cost for e in res.evaluations]
    assert np.array_equal(runs[1].theta1, res.theta1)
    fd = _search(game, p.x0, n_starts=2, maxiter=15, seed=4, gradient="fd")
    assert fd.gradient == "fd" and fd.certificate.passed
    # The same local optimum from the same starts; exact needs far fewer evaluations.
    assert res.best_cost == pytest.approx(fd.best_cost, rel=SENSITIVITY["search_exact_vs_fd"])
    assert len(res.evaluations) < len(fd.evaluations)


@pytest.mark.qp
def test_search_convex_smooth_beliefs_with_a_limited_true_follower() -> None:
    convex, _, _ = _modules()
    p = get("appendix_b")
    game = convex.ConvexGame.from_lq(p.game, follower=dict(u_lower=[-2.0], u_upper=[2.0]))
    template = convex.PlayerModel.from_quadratic(p.game.follower, "follower")
    res = _search(game, p.x0, n_starts=1, maxiter=15, belief_model=template)
    assert res.gradient == "exact" and res.gradient_fallbacks == 0
    # theta = 0 is the unconstrained base model here (not the truth b*, whose limits make
    # the leader's problem an MPCC): the search improves on its own start point.
    start = res.evaluations[0]
    assert np.all(start.b1 == 0) and res.best_cost < start.cost
    assert res.certificate.passed


def test_search_convex_mpcc_beliefs_fall_back_loudly() -> None:
    convex, _, _ = _modules()
    p = get("appendix_b")
    game = convex.ConvexGame.from_lq(p.game, follower=dict(u_lower=[-5.0], u_upper=[5.0]))
    with pytest.warns(RuntimeWarning, match="MPCC"):
        res = _search(game, p.x0, n_starts=1, maxiter=2, certificate_backend="casadi")
    assert res.gradient_fallbacks > 0
    assert res.gradient_fallbacks == sum(e.gradient == "mpcc/fd" for e in res.evaluations)


def test_search_convex_bad_gradient_arguments() -> None:
    convex, _, _ = _modules()
    p = get("appendix_b")
    game = convex.ConvexGame.from_lq(p.game)
    bad: list[tuple[dict[str, Any], str]] = [
        ({"gradient": "adjoint"}, "gradient must be"),
        ({"backend": "qp"}, "gradient='exact'"),
        ({"belief_model": p.game.follower}, "belief_model must be a PlayerModel"),
    ]
    for kw, match in bad:
        with pytest.raises(so.GameError, match=match):
            _search(game, p.x0, **kw)
    limited = convex.ConvexGame.from_lq(p.game, follower=dict(u_lower=[-5.0], u_upper=[5.0]))
    sens = _modules()[2].RealizedCostSensitivity(limited, p.x0, 3)
    assert not sens.smooth
    with pytest.raises(so.GameError, match="MPCC"):
        sens.evaluate(p.game.follower, p.game.follower)
    with pytest.raises(so.GameError, match="tau"):
        _modules()[2].RealizedCostSensitivity(game, p.x0, 0)
