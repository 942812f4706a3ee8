"""``Result.leader_optimality``: how far the leader's plan is certified against its belief.

``"global"`` is claimed by the backends whose leader problem is convex (lq, qp),
checked here against the leader's dense reduced problem built in numpy (the
paper's stacked prediction, no stackopt numerics): its Hessian is PSD and its
minimizer is the returned plan.  The casadi backend claims only
``"stationary"``; the global backend and a certificate claim ``"global"``
(tests/test_global.py checks them on a problem solved by hand,
tests/test_bilevel.py a B-stationary point below which the optimum lies).
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from strategies import random_game

import stackopt as so


def dense_reduced_leader(game: so.LQGame, belief: so.QuadraticCost, x0: np.ndarray
                         ) -> tuple[np.ndarray, np.ndarray]:
    r"""The leader's cost against ``belief`` as :math:`u^\top H u + 2 g^\top u + c`: (H, g).

    Stacked states :math:`x = \Phi x_0 + \Gamma_L u^L + \Gamma_F u^F` (t = 0..T),
    the belief's response :math:`u^F = G u^L + k` from its normal equations,
    costs :math:`\sum_{t<T} x_t^\top Q x_t + u_t^\top R u_t + x_T^\top Q_T x_T`.
    """
    A, BL, BF, T = game.A, game.B_leader, game.B_follower, game.horizon
    n, mL, mF = A.shape[0], BL.shape[1], BF.shape[1]
    Phi = np.zeros(((T + 1) * n, n))
    GL, GF = np.zeros(((T + 1) * n, T * mL)), np.zeros(((T + 1) * n, T * mF))
    Phi[:n] = np.eye(n)
    for t in range(T):
        rows, prev = slice((t + 1) * n, (t + 2) * n), slice(t * n, (t + 1) * n)
        Phi[rows] = A @ Phi[prev]
        GL[rows] = A @ GL[prev]
        GF[rows] = A @ GF[prev]
        GL[rows, t * mL:(t + 1) * mL] += BL
        GF[rows, t * mF:(t + 1) * mF] += BF

    def weights(cost: so.QuadraticCost, m: int) -> tuple[np.ndarray, np.ndarray]:
        Qs = np.kron(np.eye(T + 1), cost.Q)
        Qs[T * n:, T * n:] = cost.Q_terminal
        return Qs, np.kron(np.eye(T), cost.R)

    QF, RF = weights(belief, mF)
    HF = GF.T @ QF @ GF + RF
    G = -np.linalg.solve(HF, GF.T @ QF @ GL)
    k = -np.linalg.solve(HF, GF.T @ QF @ Phi @ x0)
    QL, RL = weights(game.leader, mL)
    M, c = GL + GF @ G, Phi @ x0 + GF @ k
    return M.T @ QL @ M + RL, M.T @ QL @ c


RANDOM_GAMES = [(0, 0.9), (1, 2.0), (2, 3.5)]


def _plan_minimizes_the_dense_problem(backend: str, seed: int, radius: float) -> None:
    game, belief, x0 = random_game(seed, 3, 1, 2, 6, radius)
    H, g = dense_reduced_leader(game, belief, x0)
    assert np.linalg.eigvalsh(0.5 * (H + H.T)).min() > 0.0  # convex: stationary is global
    best = -np.linalg.solve(H, g)
    res = so.solve(game, x0, "open_loop", backend=backend, belief=belief)
    assert res.status.value == "optimal" and res.leader_optimality == "global"
    u = np.asarray(res.u_leader).ravel()
    assert np.max(np.abs(u - best)) <= 1e-6 * max(1.0, float(np.max(np.abs(best))))


@pytest.mark.parametrize("seed, radius", RANDOM_GAMES)
def test_an_lq_plan_claimed_global_minimizes_the_dense_reduced_problem(seed: int,
                                                                       radius: float) -> None:
    _plan_minimizes_the_dense_problem("lq", seed, radius)


@pytest.mark.qp
@pytest.mark.parametrize("seed, radius", RANDOM_GAMES)
def test_a_qp_plan_claimed_global_minimizes_the_dense_reduced_problem(seed: int,
                                                                      radius: float) -> None:
    _plan_minimizes_the_dense_problem("qp", seed, radius)


def test_a_feedback_lq_plan_is_global() -> None:
    game, belief, x0 = random_game(3, 3, 1, 1, 5, 1.5)
    fb = so.solve(game, x0, "feedback", backend="lq", belief=belief)
    assert fb.status.value == "optimal" and fb.leader_optimality == "global"


@pytest.mark.casadi
def test_casadi_claims_only_stationary_even_on_a_convex_game() -> None:
    game, belief, x0 = random_game(3, 3, 1, 1, 5, 1.5)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ol = so.solve(game, x0, "open_loop", backend="casadi", belief=belief)
    # the same convex problem: casadi checks first-order conditions only, and says so
    assert ol.status.value == "optimal" and ol.leader_optimality == "stationary"
    assert ol.to_dict()["leader_optimality"] == "stationary"
    assert "stationary plan" in ol.summary()


@pytest.mark.casadi
def test_a_failed_solve_claims_nothing() -> None:
    from bilevel_problems import by_name

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = so.solve(by_name("b_1991_01").build(), solver_options={"max_iter": 1})
    assert not res.status.ok
    assert res.leader_optimality is None and res.follower_optimality is None


def test_a_tail_keeps_the_claim() -> None:
    game, belief, x0 = random_game(5, 3, 1, 1, 6, 1.2)
    res = so.solve(game, x0, "open_loop", backend="lq", belief=belief)
    assert res.tail(2).leader_optimality == "global"
