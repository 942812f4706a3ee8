"""Cross-backend agreement, parametrized from the backend registry itself.

Every registered backend other than the closed form ("lq") that accepts the
game must (a) agree with the closed form on random LQ games (beliefs != truth,
unstable A included) and (b) pass backend-independent checks computed here:
the TRUE follower's stationarity (numpy adjoint) and the dynamics at the
realized play.  Where no closed form exists (leader constraints, time-varying
dynamics), the backends that accept the game must agree with each other.

A backend that does not accept a kind of game by design is left out of that
test's parametrization up front (its ``accepts`` decides, on a sample game of
the kind); a test is skipped only when a backend's optional package is missing.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from strategies import games, random_game
from tolerances import CASADI, GLOBAL, QP

import stackopt as so
from stackopt.backends import REGISTRY, get_backend
from stackopt.games.convex import ConvexGame
from stackopt.games.player import LinearConstraint, PlayerModel
from stackopt.lq.ops import ConditioningWarning
from stackopt.lq.rollout import follower_gradient, rollout

OL = "open_loop"
_MARKS = {"casadi": (pytest.mark.casadi,), "qp": (pytest.mark.qp,),
          "global": (getattr(pytest.mark, "global"),)}
_TOL = {"casadi": CASADI["vs_lq_rel"], "qp": QP["vs_lq_rel"], "global": GLOBAL["vs_lq_rel"]}
AGREEMENT = settings(max_examples=15, deadline=None)


def _sample_games() -> dict[str, list[Any]]:
    """One game of each kind the tests below draw (the backends' ``accepts`` sees these)."""
    game = random_game(0, 2, 1, 1, 3, 1.1)[0]
    conv = ConvexGame.from_lq(game)
    T = game.horizon
    stacked = ConvexGame(np.stack([game.A] * T), np.stack([game.B_leader] * T),
                         np.stack([game.B_follower] * T), conv.leader, conv.follower, T)
    return {"lq": [game], "convex": [conv, stacked]}


def backends_accepting(kind: str) -> list[Any]:
    """Registry backends except the closed form that accept every sample game of ``kind``.

    Each carries the marker of its extra, so a backend whose package is missing is
    collected and skipped visibly (``-ra``) rather than dropped; an installed backend
    that refuses this kind of game by design is not parametrized at all.
    """
    params = []
    for name, entry in REGISTRY.items():
        if name == "lq":
            continue
        if entry.installed() and not all(get_backend(name).accepts(g, OL)
                                         for g in _sample_games()[kind]):
            continue
        missing = pytest.mark.skipif(not entry.installed(), reason=(
            f"optional package missing: {', '.join(entry.required_modules)} "
            f"(pip install 'stackopt[{entry.extra}]')"))
        params.append(pytest.param(name, marks=(*_MARKS.get(name, ()), missing), id=name))
    return params


def rel_err(a: Any, b: Any) -> float:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return float(np.max(np.abs(a - b)) / max(float(np.max(np.abs(b))), 1e-300))


def closed_form(game: so.LQGame, x0: np.ndarray, belief: Any) -> so.Result:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConditioningWarning)
        return so.solve(game, x0, backend="lq", belief=belief)


def solve_with(name: str, game: Any, x0: np.ndarray, belief: Any = None) -> so.Result:
    # The parametrization was filtered on a sample game of this kind: this one must pass too.
    assert get_backend(name).accepts(game, OL), (name, type(game).__name__)
    return so.solve(game, x0, backend=name, belief=belief)


def assert_independent_checks(game: so.LQGame, res: so.Result) -> None:
    """The TRUE follower is stationary, the states obey the dynamics (numpy, not the backend)."""
    x = rollout(game.A, game.B_leader, game.B_follower, res.x[0], res.u_leader,
                res.u_follower)
    assert rel_err(res.x, x) < 1e-9
    grad = follower_gradient(game.A, game.B_follower, game.follower, res.x, res.u_follower)
    # the gradient 2 (R u + B' p) is a difference of terms of size |R u|
    scale = max(1.0, float(np.max(np.abs(res.u_follower @ game.follower.R))))
    assert float(np.max(np.abs(grad))) <= 10 * CASADI["kkt_rel"] * scale


@pytest.mark.parametrize("name", backends_accepting("lq"))
@AGREEMENT
@given(case=games())
def test_random_lq_games_agree_with_closed_form(name: str, case: tuple) -> None:
    game, belief, x0 = case
    for b in (None, belief):
        ref = closed_form(game, x0, b)
        res = solve_with(name, game, x0, b)
        assert res.status.ok, res.stats.raw_status
        tol = _TOL[name]
        assert rel_err(res.u_leader, ref.u_leader) <= tol
        assert rel_err(res.u_follower, ref.u_follower) <= tol
        assert abs(res.leader_cost - ref.leader_cost) <= tol * max(abs(ref.leader_cost), 1e-12)
        assert_independent_checks(game, res)


@pytest.mark.parametrize("name", backends_accepting("convex"))
@pytest.mark.parametrize("seed", range(3))
def test_convex_form_and_time_varying_stack_agree_with_closed_form(name: str, seed: int) -> None:
    """The same LQ game as a ConvexGame (belief a PlayerModel), also with A, B given per step."""
    game, belief, x0 = random_game(seed, 3, 2, 1, 9, 1.3)
    ref = closed_form(game, x0, belief)
    T = game.horizon
    as_convex = ConvexGame.from_lq(game)
    stacked = ConvexGame(np.stack([game.A] * T), np.stack([game.B_leader] * T),
                         np.stack([game.B_follower] * T), as_convex.leader, as_convex.follower, T)
    model = PlayerModel.from_quadratic(belief, "follower")
    for cgame in (as_convex, stacked):
        res = solve_with(name, cgame, x0, model)
        assert res.status.ok
        assert rel_err(res.u_leader, ref.u_leader) <= _TOL[name]
        assert rel_err(res.u_follower, ref.u_follower) <= _TOL[name]


def _accepting(game: Any, x0: np.ndarray, belief: Any) -> dict[str, so.Result]:
    """Solve with every installed backend that accepts ``game`` (the registry decides)."""
    out = {}
    for name in so.available_backends():
        if get_backend(name).accepts(game, OL):
            out[name] = so.solve(game, x0, backend=name, belief=belief)
    return out


def _assert_pairwise(results: dict[str, so.Result], tol: float) -> float:
    assert len(results) >= 2, f"only {sorted(results)} accept this game: nothing to compare"
    names = sorted(results)
    worst = 0.0
    for other in names[1:]:
        a, b = results[names[0]], results[other]
        assert a.status.ok and b.status.ok, (a.status, b.status)
        errs = (rel_err(a.u_leader, b.u_leader), rel_err(a.u_follower, b.u_follower),
                abs(a.leader_cost - b.leader_cost) / max(abs(b.leader_cost), 1e-12))
        worst = max(worst, *errs)
        assert max(errs) <= tol, (names[0], other, errs)
    return worst


@pytest.mark.casadi
@pytest.mark.qp
@pytest.mark.parametrize("seed", range(4))
def test_leader_constraints_active_backends_agree(seed: int) -> None:
    base, belief, x0 = random_game(seed, 3, 2, 1, 12, 1.2)
    free = closed_form(base, x0, None)
    lim = 0.4 * float(np.max(np.abs(free.u_leader)))
    row = LinearConstraint(C_u=[[1.0, 1.0]], d=[lim])
    game = ConvexGame.from_lq(base, leader=dict(u_lower=[-lim, -lim], u_upper=[lim, lim],
                                                linear_constraints=(row,)))
    for b in (None, game.follower.with_quadratic(belief)):
        results = _accepting(game, x0, b)
        assert {"casadi", "qp"} <= set(results)
        _assert_pairwise(results, min(CASADI["vs_qp_rel"], QP["vs_lq_rel"]))
        res = results["casadi"]
        # the constraints really bind, and hold
        uL = res.u_leader
        assert np.any(np.isclose(np.abs(uL), lim, rtol=0, atol=1e-7)) or \
            np.any(np.isclose(uL.sum(axis=1), lim, rtol=0, atol=1e-7))
        assert np.all(np.abs(uL) <= lim + CASADI["feasibility_abs"])
        assert np.all(uL.sum(axis=1) <= lim + CASADI["feasibility_abs"])


@pytest.mark.casadi
@pytest.mark.qp
@pytest.mark.parametrize("seed", range(2))
def test_time_varying_constrained_backends_agree(seed: int) -> None:
    base, belief, x0 = random_game(seed + 10, 2, 1, 1, 10, 1.1)
    T = base.horizon
    rng = np.random.default_rng(seed)
    A = np.stack([base.A + 0.2 * rng.standard_normal((2, 2)) for _ in range(T)])
    BL = np.stack([base.B_leader * (1 + 0.5 * np.sin(t)) for t in range(T)])
    conv = ConvexGame.from_lq(base)
    free = ConvexGame(A, BL, base.B_follower, conv.leader, conv.follower, T)
    # Scale x0 so the free plan has max |u| = 1: solvers' absolute tolerances then mean the
    # same as relative ones (with |u| ~ 1e-5 both backends agree only to their tolerances).
    x0 = x0 / float(np.max(np.abs(so.solve(free, x0, backend="casadi").u_leader)))
    lim = 0.5
    game = free.with_leader(conv.leader.with_constraints(u_lower=[-lim], u_upper=[lim]))
    results = _accepting(game, x0, game.follower.with_quadratic(belief))
    assert np.any(np.isclose(np.abs(results["casadi"].u_leader), lim, rtol=0, atol=1e-8))
    assert {"casadi", "qp"} <= set(results)
    _assert_pairwise(results, min(CASADI["vs_qp_rel"], QP["vs_lq_rel"]))


@pytest.mark.casadi
@pytest.mark.qp
@pytest.mark.parametrize("seed", range(2))
def test_equality_constrained_follower_backends_agree(seed: int) -> None:
    """A follower with an affine equality row (qp: the KKT system's affine BR)."""
    base, belief, x0 = random_game(seed + 20, 3, 1, 2, 10, 1.2)
    row = LinearConstraint(C_u=[[1.0, -1.0]], d=[0.1], equality=True)
    game = ConvexGame.from_lq(base, follower=dict(linear_constraints=(row,)))
    for b in (None, game.follower.with_quadratic(belief)):
        results = _accepting(game, x0, b)
        assert {"casadi", "qp"} <= set(results)
        _assert_pairwise(results, min(CASADI["vs_qp_rel"], QP["vs_lq_rel"]))
        np.testing.assert_allclose(results["casadi"].u_follower @ [1.0, -1.0], 0.1, atol=1e-9)
