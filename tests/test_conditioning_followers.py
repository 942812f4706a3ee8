"""Ill-conditioned feedback games with k followers: no result graded optimal means nothing.

With two or more followers the backward recursion of the k-follower FSE can
expand at every stage on unstable games: the stage systems are well
conditioned and every residual holds to rounding, yet a relative change of
1e-14 of A moves the gains by O(1).  The lq backend grades the gains'
condition (``followers_sensitivity``, the sweep's tangent along a probe).

Independent checks:

* the perturbation test: every random feedback game (k = 1, 2, 3, spectral
  radius up to 3.5, T up to 100, true and wrong beliefs) whose result is
  graded optimal is solved again with A changed entrywise by a relative 1e-12
  in a random direction (not the probe's), and its gains and costs may move
  by at most the bound the grade implies (tolerances.CONDITIONING); the
  survey must contain both graded-optimal and ill-conditioned games, so that
  it can fail either way;
* the sweep's tangent (the sensitivity's derivative) against central
  differences of the sweep along the same probe;
* the case of the report (seed 8, n = 3, three followers, T = 100, radius
  3.5) is not optimal, with a warning naming the residual.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
import pytest
from strategies import random_followers_game, random_game
from tolerances import CONDITIONING

import stackopt as so
from stackopt.lq.affine import probe_direction
from stackopt.lq.fse import feedback_sweep

EPS = CONDITIONING["perturbation"]


def rel(a: Any, b: Any) -> float:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-300))


def perturbed(game: so.LQGame, seed: int) -> so.LQGame:
    """The game with A changed entrywise by a relative ``EPS`` in a random direction."""
    rng = np.random.default_rng(10_000 + seed)
    A = game.A * (1 + EPS * rng.uniform(-1, 1, game.A.shape))
    if game.has_follower_sequence:
        return so.LQGame(A, game.B_leader, list(game.B_followers), game.leader,
                         list(game.followers), game.horizon)
    return so.LQGame(A, game.B_leader, game.B_follower, game.leader, game.follower,
                     game.horizon)


def solve(game: so.LQGame, x0: Any, belief: Any) -> so.Result | None:
    """The lq feedback solve (None when the followers' Nash is refused as not unique)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            return so.solve(game, x0, info="feedback", backend="lq", belief=belief)
        except so.NashNotUnique:
            return None


def gains(result: so.Result) -> list[np.ndarray]:
    KF = result.K_follower
    return [result.K_leader] + (list(KF) if isinstance(KF, list) else [KF])


def costs(result: so.Result) -> list[float]:
    FC = result.follower_cost
    return [result.leader_cost] + (list(FC) if isinstance(FC, list) else [FC])


def cases(k: int) -> list[tuple[so.LQGame, Any, np.ndarray, int]]:
    """Random feedback games with k followers, true and wrong beliefs, unstable ones included."""
    out = []
    for seed in range(16):
        radius = (0.5, 1.0, 2.0, 3.5)[seed % 4]
        n = (3, 5)[(seed // 4) % 2]
        T = (20, 100)[(seed // 8) % 2]
        if k == 1:
            game, belief, x0 = random_game(seed, n, 1, 1, T, radius)
        else:
            game, beliefs, x0 = random_followers_game(seed, n, k, T, radius)
            belief = list(beliefs)
        out.append((game, None, x0, seed))
        out.append((game, belief, x0, seed))
    return out


@pytest.mark.parametrize("k", [1, 2, 3])
def test_optimal_results_survive_a_perturbation_of_A(k: int) -> None:
    graded_optimal = rejected = 0
    for game, belief, x0, seed in cases(k):
        result = solve(game, x0, belief)
        if result is None:
            continue
        if result.status is not so.Status.OPTIMAL:
            rejected += 1
            continue
        graded_optimal += 1
        moved = solve(perturbed(game, seed), x0, belief)
        assert moved is not None, f"seed {seed}: the perturbed game's Nash is refused"
        # the perturbed game's gains, graded or not (a rejected play is kept in the stats)
        other = moved if moved.status.ok else None
        if other is None:
            kept = moved.stats.extra["rejected"]
            KL, KF = kept["K_leader"], kept["K_follower"]
            moved_gains = [KL] + (list(KF) if isinstance(KF, list) else [KF])
        else:
            moved_gains = gains(other)
        for mine, theirs in zip(gains(result), moved_gains):
            assert rel(theirs, mine) <= CONDITIONING["gains_moved"], \
                (seed, belief is None, result.residuals)
        if other is not None:
            assert rel(costs(other), costs(result)) <= CONDITIONING["costs_moved"], seed
    # the survey must be able to fail both ways: optimal results to perturb, and (k >= 2)
    # ill-conditioned games that are rejected
    assert graded_optimal >= 16
    if k >= 2:
        assert rejected >= 1


def test_reported_case_is_not_optimal() -> None:
    game, beliefs, x0 = random_followers_game(8, 3, 3, 100, 3.5)
    # the ill-conditioning itself, by the perturbation of the report (1e-14 relative)
    KL = feedback_sweep(game.A, game.B_leader, game.B_followers, game.leader,
                        game.followers, 100).K_leader
    A = game.A * (1 + 1e-14 * np.random.default_rng(0).uniform(-1, 1, game.A.shape))
    KL_moved = feedback_sweep(A, game.B_leader, game.B_followers, game.leader,
                              game.followers, 100).K_leader
    assert rel(KL_moved, KL) > 0.1
    with pytest.warns(so.InaccurateSolutionWarning, match="followers_sensitivity"):
        result = so.solve(game, x0, info="feedback", backend="lq")
    assert result.status is not so.Status.OPTIMAL
    assert result.residuals["followers_sensitivity"] > result.tol
    assert np.isnan(result.leader_cost)
    # every stage residual holds to rounding: only the condition says the numbers are void
    assert max(v for key, v in result.residuals.items()
               if key != "followers_sensitivity") < 1e-12
    # a wrong belief: the TRUE followers' stage Nash is refused, or the result is not optimal
    wrong = solve(game, x0, list(beliefs))
    assert wrong is None or wrong.status is not so.Status.OPTIMAL


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_tangent_against_central_differences(seed: int) -> None:
    game, _, _ = random_followers_game(seed, 3, 2, 15, (0.5, 1.0, 2.0, 3.5)[seed])
    args = (game.B_leader, game.B_followers, game.leader, game.followers, 15)
    sol = feedback_sweep(game.A, *args, tangent=True)
    plain = feedback_sweep(game.A, *args)
    # the tangent leaves the recursion's numbers as they are, bit for bit
    assert np.array_equal(sol.K_leader, plain.K_leader)
    assert np.array_equal(sol.K_followers, plain.K_followers)
    h, D = 1e-7, probe_direction(game.A.shape)
    up = feedback_sweep(game.A * (1 + h * D), *args)
    down = feedback_sweep(game.A * (1 - h * D), *args)
    fd = (up.K_leader - down.K_leader) / (2 * h)
    assert sol.dK_leader is not None
    assert rel(sol.dK_leader, fd) <= CONDITIONING["tangent_vs_fd"]
    # the followers' response to the gains, with their derivative carried on
    resp = feedback_sweep(game.A, *args, K_leader=sol.K_leader, tangent=True,
                          dK_leader=sol.dK_leader)
    assert resp.sensitivity == pytest.approx(sol.sensitivity, rel=1e-12)
    fdKF = (up.K_followers - down.K_followers) / (2 * h)
    probe = np.abs(game.A * D).max() / np.abs(game.A).max()
    moved = max(np.abs(fd).max() / np.abs(plain.K_leader).max(),
                np.abs(fdKF).max() / np.abs(plain.K_followers).max()) / probe
    assert sol.sensitivity == pytest.approx(moved, rel=CONDITIONING["tangent_vs_fd"])
