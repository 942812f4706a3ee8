"""Small general games and hand-made plays shared by the tests of simulations and searches."""

from __future__ import annotations

import numpy as np

import stackopt as so
from stackopt import NonlinearGame, PlayerModel


def pendulum_game(horizon: int) -> NonlinearGame:
    """A small nonlinear game: x' = x + 0.1 (v, -sin p + u^L + u^F), quadratic costs."""
    def dynamics(x, u_leader, u_follower, t):  # type: ignore[no-untyped-def]
        import casadi as ca

        return ca.vertcat(x[0] + 0.1 * x[1],
                          x[1] + 0.1 * (-ca.sin(x[0]) + u_leader[0] + u_follower[0]))

    leader = PlayerModel.from_quadratic(so.QuadraticCost(np.diag([2.0, 0.5]), 1.0), "leader")
    follower = PlayerModel.from_quadratic(
        so.QuadraticCost(np.array([[1.0, 0.3], [0.3, 0.4]]), 2.0), "follower")
    return NonlinearGame(dynamics, 2, 1, 1, leader, follower, horizon)


def by_hand(game: object, x0: np.ndarray, info: str, b1: object, b2: object,
            tau: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The play of a belief update at tau, from two solve() calls and the dynamics."""
    first = so.solve(game, x0, info=info, belief=b1)
    x_tau = first.x[tau]
    second = so.solve(game.remaining(tau), x_tau, info=info, belief=b2)  # type: ignore[attr-defined]
    assert first.status.ok and second.status.ok
    x = np.vstack([first.x[:tau + 1], second.x[1:]])
    uL = np.vstack([first.u_leader[:tau], second.u_leader])
    uF = np.vstack([first.u_follower[:tau], second.u_follower])
    return x, uL, uF
