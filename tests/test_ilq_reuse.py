"""The ilq backend's reuse across solves: compiled functions shared, warm re-solves.

* The functions compiled for a game serve every game built from the same
  dynamics and players on the same horizon and time offset (the games of a
  re-planning loop, :meth:`~stackopt.NonlinearGame.remaining`), and no other:
  time-varying dynamics at another offset get their own (a solve with a
  backend that has seen the other games equals the solve of a fresh one).
* Quadratic unconstrained players are quadratized in closed form: nothing is
  compiled for them, and their models equal CasADi's derivatives of the same
  cost written as a general stage cost (a second code path).
* A warm re-solve (a moved initial state; the tail of the previous plan at
  re-planning) reaches the cold solve's fixed point to the fixed-point
  tolerance in fewer iterations.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import stackopt as so

pytest.importorskip("casadi")

from stackopt.problems import collision_unicycle as cu  # noqa: E402

from stackopt.backends.ilq import ILQBackend  # noqa: E402
from stackopt.backends.ilq.backend import follower_models  # noqa: E402
from stackopt.backends.ilq.derivatives import (  # noqa: E402
    Multipliers,
    PlayerDerivatives,
    StackedGame,
)


def _solve(game, x0, backend=None, **options):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return so.solve(game, x0, info="feedback", backend=backend or ILQBackend(), **options)


def _drifting(x, u_leader, u_follower, t):
    """Unicycles whose time step grows with the absolute stage t (time-varying dynamics)."""
    import casadi as ca

    dt = cu.DT * (1.0 + 0.2 * t)

    def agent(p, th, v, u):
        return [p[0] + dt * v * ca.cos(th), p[1] + dt * v * ca.sin(th), th + dt * u[0],
                v + dt * u[1]]

    return ca.vertcat(*agent(x[0:2], x[2], x[3], u_leader),
                      *agent(x[4:6], x[6], x[7], u_follower), x[8:12])


def _game(horizon, offset=0):
    leader = so.PlayerModel.from_quadratic(cu.leader_cost(), "leader")
    follower = so.PlayerModel.from_quadratic(cu.follower_cost("A"), "follower")
    return so.NonlinearGame(_drifting, cu.N, 2, 2, leader, follower, horizon, offset)


def _x0(seed=3):
    return cu.random_x0(np.random.default_rng(seed))


def test_replanning_games_share_the_compiled_dynamics():
    game = cu.game("A", 8)
    backend = ILQBackend()
    nl, models = follower_models(game, None)

    def dyn(g):
        return backend.problem(StackedGame(g), models).dyn

    first, again = game.remaining(3), game.remaining(3)
    assert first is not again
    assert dyn(first) is dyn(again)
    assert dyn(first) is not dyn(game.remaining(2))
    # quadratic unconstrained players compile nothing: only the dynamics are kept
    assert len(backend.functions) == 2


def test_time_varying_dynamics_at_another_offset_get_their_own_functions():
    x0 = _x0()
    backend = ILQBackend()
    _solve(_game(5, 0), x0, backend)
    shared = _solve(_game(5, 2), x0, backend)
    fresh = _solve(_game(5, 2), x0)
    assert shared.status is fresh.status is so.Status.OPTIMAL
    for a, b in ((shared.x, fresh.x), (shared.u_leader, fresh.u_leader),
                 (shared.K_leader, fresh.K_leader)):
        np.testing.assert_array_equal(a, b)
    # and the offset changes the game: the two solves differ
    assert not np.allclose(_solve(_game(5, 0), x0).x, shared.x)


def test_closed_form_quadratization_equals_casadi_derivatives():
    T = 4
    game = cu.game("A", T)
    quadratic = so.PlayerModel.from_quadratic(cu.leader_cost(), "leader")
    general = so.PlayerModel(stage_cost=quadratic.stage_cost,
                             terminal_cost=quadratic.terminal_cost)
    stacked = StackedGame(follower_models(game, None)[0])
    closed = PlayerDerivatives(stacked, quadratic, "leader")
    compiled = PlayerDerivatives(stacked, general, "leader")
    assert closed.quad_fn is None and compiled.quad_fn is not None
    rng = np.random.default_rng(0)
    x, uL, uF = (rng.standard_normal((T + 1, cu.N)), rng.standard_normal((T, 2)),
                 rng.standard_normal((T, 2)))
    mult = Multipliers.zero(closed)
    a, b = closed.quadratize(x, uL, uF, mult), compiled.quadratize(x, uL, uF, mult)
    for name in ("H", "g", "H_terminal", "g_terminal"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=1e-12,
                                   atol=1e-12, err_msg=name)
    assert a.value == pytest.approx(b.value, rel=1e-12)


def _agree(a, b, tol=1e-6):
    """Two plays equal to the fixed-point tolerance (relative to max(1, |.|))."""
    for u, v in ((a.x, b.x), (a.u_leader, b.u_leader), (a.u_follower, b.u_follower)):
        assert np.max(np.abs(u - v)) <= tol * max(1.0, float(np.max(np.abs(v))))


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_warm_resolve_reaches_the_cold_fixed_point_in_fewer_iterations(seed):
    game = cu.game("A", 20)
    backend = ILQBackend()
    x0 = _x0(seed)
    first = _solve(game, x0, backend)
    assert first.status is so.Status.OPTIMAL
    moved = x0 + 1e-2 * np.random.default_rng(seed).standard_normal(x0.shape)
    cold = _solve(game, moved, backend)
    warm = _solve(game, moved, backend, warm_start=first)
    assert cold.status is warm.status is so.Status.OPTIMAL
    _agree(warm, cold)
    assert warm.stats.iterations < cold.stats.iterations


def test_replanning_from_the_tail_reaches_the_cold_fixed_point_in_fewer_iterations():
    game = cu.game("A", 20)
    backend = ILQBackend()
    first = _solve(game, _x0(4), backend)
    assert first.status is so.Status.OPTIMAL
    later = game.remaining(2)
    cold = _solve(later, first.x[2], backend)
    warm = _solve(later, first.x[2], backend, warm_start=first.tail(2))
    assert cold.status is warm.status is so.Status.OPTIMAL
    _agree(warm, cold)
    assert warm.stats.iterations < cold.stats.iterations


def test_remaining_games_step_at_their_absolute_stage():
    # the step functions are shared with the remaining games, keyed by the absolute stage
    game = _game(6)
    later = game.remaining(2)
    rng = np.random.default_rng(5)
    x, uL, uF = rng.standard_normal(cu.N), rng.standard_normal(2), rng.standard_normal(2)
    game.step(x, uL, uF, 0)  # built first at the parent's stage 0

    def by_hand(t):
        dt = cu.DT * (1.0 + 0.2 * t)
        out = x.copy()
        for p, th, v, u in ((slice(0, 2), 2, 3, uL), (slice(4, 6), 6, 7, uF)):
            out[p] = x[p] + dt * x[v] * np.array([np.cos(x[th]), np.sin(x[th])])
            out[th], out[v] = x[th] + dt * u[0], x[v] + dt * u[1]
        return out

    for t in range(4):
        np.testing.assert_allclose(later.step(x, uL, uF, t), by_hand(t + 2), rtol=1e-14)
        np.testing.assert_allclose(game.step(x, uL, uF, t), by_hand(t), rtol=1e-14)
