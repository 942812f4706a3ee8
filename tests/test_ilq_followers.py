"""The iterated-LQ feedback solver with k followers (ilq backend), against second paths.

Independent checks:

* the LQ step (:func:`stackopt.lqaffine.fse_affine` with k follower models)
  against :func:`stackopt.lqfollowers.feedback_sweep` on LQ games, and, with
  affine and cross terms, against dynamic programming by simulated
  costs-to-go and central differences
  (:func:`reference.affine_feedback_followers`, no recursion formula);
* on LQ games with 2 and 3 followers (random, unstable ones included), the
  ilq result against the lq backend's closed form (trajectory, costs, gains),
  with and without beliefs differing from the truth;
* on a nonlinear game with two followers, the fixed-point certificate: the
  returned policies against the k-follower LQ FSE of the game's LQ
  approximation around the returned play, derivatives built here by CasADi
  and the FSE by the simulation reference;
* constraints hold on the returned play; contradictory ones give a non-ok status.
"""

from __future__ import annotations

import warnings
from typing import Any

import casadi as ca
import numpy as np
import pytest
import reference as ref
from strategies import random_followers_game
from tolerances import ILQ, ILQ_FOLLOWERS

import stackopt as so
from stackopt import lqaffine, lqfollowers
from stackopt.convex import ConvexGame
from stackopt.nonlinear import NonlinearGame

pytestmark = pytest.mark.casadi


def rel(a: Any, b: Any) -> float:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return float(np.max(np.abs(a - b)) / max(float(np.max(np.abs(b))), 1e-300))


# --------------------------------------------------------------------------
# The LQ step
# --------------------------------------------------------------------------

def _random_psd(rng: np.random.Generator, size: int, floor: float) -> np.ndarray:
    X = rng.standard_normal((size, size))
    return X @ X.T / size + floor * np.eye(size)


def random_affine_approximation(seed: int, n: int, sizes: tuple[int, ...], T: int,
                                radius: float) -> lqaffine.LQApproximation:
    """Time-varying affine dynamics of spectral radius ``radius``; every player's stage
    Hessian a full PSD matrix in z (cross terms between all controls and the state) with
    its own control block made definite, random gradients and offsets."""
    rng = np.random.default_rng(seed)
    mL, mF = 1, sum(sizes)
    N = n + mL + mF
    A = rng.standard_normal((T, n, n))
    for t in range(T):
        A[t] *= radius / max(np.max(np.abs(np.linalg.eigvals(A[t]))), 1e-9)
    cuts = np.cumsum((0, *sizes))
    owns = [slice(n, n + mL)] + [slice(n + mL + cuts[j], n + mL + cuts[j + 1])
                                 for j in range(len(sizes))]

    def model(own: slice) -> lqaffine.QuadraticModel:
        H = np.stack([0.3 * _random_psd(rng, N, 0.0) for _ in range(T)])
        H[:, own, own] += np.eye(own.stop - own.start)
        return lqaffine.QuadraticModel(H, rng.standard_normal((T, N)),
                                       _random_psd(rng, n, 0.1), rng.standard_normal(n))

    models = [model(own) for own in owns]
    return lqaffine.LQApproximation(A, rng.standard_normal((T, n, mL)),
                                    rng.standard_normal((T, n, mF)),
                                    rng.standard_normal((T, n)), models[0], models[1],
                                    tuple(models[1:]), sizes)


def _reference(approx: lqaffine.LQApproximation, leader: Any = None) -> dict[str, Any]:
    models = (approx.leader, *approx.followers)
    return ref.affine_feedback_followers(
        approx.A, approx.B_leader, approx.B_follower, approx.c, [m.H for m in models],
        [m.g for m in models], [m.H_terminal for m in models], [m.g_terminal for m in models],
        approx.follower_sizes, leader)


AFFINE_CASES = [(0, 2, (1, 1), 6, 0.9), (1, 3, (1, 2), 8, 1.5), (2, 3, (2, 1, 1), 6, 3.5),
                (3, 2, (1, 1, 1), 10, 2.5), (4, 4, (2, 2), 12, 1.2)]


@pytest.mark.parametrize("case", AFFINE_CASES)
def test_affine_step_matches_dynamic_programming_by_simulation(case: tuple[Any, ...]) -> None:
    approx = random_affine_approximation(*case)
    sol = lqaffine.fse_affine(approx)
    dp = _reference(approx)
    assert rel(sol.K_leader, np.stack(dp["KL"])) <= ILQ_FOLLOWERS["vs_dp_rel"]
    assert rel(sol.k_leader, np.stack(dp["kL"])) <= ILQ_FOLLOWERS["vs_dp_rel"]
    assert rel(sol.P_state, np.stack(dp["Rx"])) <= ILQ_FOLLOWERS["vs_dp_rel"]
    assert rel(sol.P_leader, np.stack(dp["RL"])) <= ILQ_FOLLOWERS["vs_dp_rel"]
    assert rel(sol.k_follower, np.stack(dp["r"])) <= ILQ_FOLLOWERS["vs_dp_rel"]
    # the followers' Nash response to another leader policy
    rng = np.random.default_rng(case[0] + 100)
    K = rng.standard_normal(sol.K_leader.shape)
    k = rng.standard_normal(sol.k_leader.shape)
    br = lqaffine.fse_affine(approx, K_leader=K, k_leader=k)
    dp = _reference(approx, (K, k))
    assert rel(br.P_state, np.stack(dp["Rx"])) <= ILQ_FOLLOWERS["vs_dp_rel"]
    assert rel(br.k_follower, np.stack(dp["r"])) <= ILQ_FOLLOWERS["vs_dp_rel"]


def lq_approximation(game: so.LQGame,
                     beliefs: list[so.QuadraticCost] | None = None) -> lqaffine.LQApproximation:
    """The k-follower LQ game as an affine approximation around 0 (costs 1/2 z'Hz: H = 2Q)."""
    T, n, mL = game.horizon, game.n, game.B_leader.shape[1]
    sizes = game.m_followers
    N = n + mL + sum(sizes)
    cuts = np.cumsum((0, *sizes))

    def model(cost: so.QuadraticCost, own: slice) -> lqaffine.QuadraticModel:
        H = np.zeros((N, N))
        H[:n, :n], H[own, own] = 2 * cost.Q, 2 * cost.R
        return lqaffine.QuadraticModel(np.broadcast_to(H, (T, N, N)), np.zeros((T, N)),
                                       2 * cost.Q_terminal, np.zeros(n))

    costs = beliefs if beliefs is not None else list(game.followers)
    fm = tuple(model(c, slice(n + mL + cuts[j], n + mL + cuts[j + 1]))
               for j, c in enumerate(costs))
    BF = np.hstack(game.B_followers)
    return lqaffine.LQApproximation(np.broadcast_to(game.A, (T, n, n)),
                                    np.broadcast_to(game.B_leader, (T, n, mL)),
                                    np.broadcast_to(BF, (T, *BF.shape)), np.zeros((T, n)),
                                    model(game.leader, slice(n, n + mL)), fm[0], fm, sizes)


#: (seed, n, k, horizon, spectral radius): unstable games and long horizons included.
LQ_CASES = [(0, 3, 2, 10, 0.8), (1, 4, 3, 30, 1.6), (2, 3, 2, 60, 3.5), (3, 5, 3, 100, 1.1),
            (4, 2, 2, 40, 2.5)]


@pytest.mark.parametrize("case", LQ_CASES)
def test_affine_step_on_lq_games_is_the_closed_form_feedback_sweep(case: tuple[Any, ...]) -> None:
    game, _, _ = random_followers_game(*case)
    sol = lqaffine.fse_affine(lq_approximation(game))
    fb = lqfollowers.feedback_sweep(game.A, game.B_leader, game.B_followers, game.leader,
                                    game.followers, game.horizon)
    assert rel(sol.K_leader, fb.K_leader) <= ILQ["vs_fse_rel"]
    assert rel(sol.K_follower, fb.K_followers) <= ILQ["vs_fse_rel"]
    assert np.max(np.abs(sol.D_state)) == 0.0 and np.max(np.abs(sol.k_follower)) == 0.0
    for j in range(game.n_followers):  # the values are twice the paper's
        assert rel(sol.S_followers[j][0] / 2, fb.V_followers[0, j]) <= ILQ["vs_fse_rel"]
