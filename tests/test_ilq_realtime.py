"""Real-time re-solves of the ilq backend: the warm start's secant pairs.

A converged ilq solve keeps the last secant pairs of its Anderson mixing
(``stats.extra["secants"]``); a warm re-solve from a moved initial state starts
its mixing from them (a tail of the plan: their rows of its stages).  The pairs
only choose the iterates: the re-solve reaches the fixed point of a cold solve
from the same state (a second path that sees no pairs), with the same grade,
and a warm start whose play is not the one they were taken around gets none.
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

import stackopt as so

pytest.importorskip("casadi")

from stackopt.problems import collision_unicycle as cu  # noqa: E402

from stackopt.backends.ilq import ILQBackend  # noqa: E402
from stackopt.backends.ilq.backend import follower_models  # noqa: E402
from stackopt.backends.ilq.derivatives import StackedGame  # noqa: E402
from stackopt.backends.ilq.iteration import Secants  # noqa: E402
from stackopt.backends.ilq.starts import warm_secants  # noqa: E402
from stackopt.receding import shifted  # noqa: E402


def _solve(game, x0, backend, **options):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return so.solve(game, x0, info="feedback", backend=backend, **options)


def _agree(a, b, tol=1e-6):
    """Two plays equal to the fixed-point tolerance (relative to max(1, |.|))."""
    for u, v in ((a.x, b.x), (a.u_leader, b.u_leader), (a.u_follower, b.u_follower)):
        assert np.max(np.abs(u - v)) <= tol * max(1.0, float(np.max(np.abs(v))))


def _without_secants(result):
    extra = {k: v for k, v in result.stats.extra.items() if k != "secants"}
    return dataclasses.replace(result, stats=dataclasses.replace(result.stats, extra=extra))


@pytest.mark.parametrize("seed", [5, 6])
def test_warm_resolve_from_secants_reaches_the_cold_fixed_point(seed):
    T = 20
    game = cu.game("A", T)
    backend = ILQBackend()
    rng = np.random.default_rng(seed)
    x0 = cu.random_x0(rng)
    first = _solve(game, x0, backend)
    assert first.status is so.Status.OPTIMAL
    secants = first.stats.extra["secants"]
    assert isinstance(secants, Secants)
    size = T * (cu.N + 2 + 2)   # x_1..x_T, u^L, u^F packed
    assert secants.dF.shape == secants.dG.shape
    assert secants.dF.shape[0] == size and 1 <= secants.dF.shape[1] <= 15
    moved = x0 + 1e-2 * rng.standard_normal(x0.shape)
    cold = _solve(game, moved, backend)
    warm = _solve(game, moved, backend, warm_start=first)
    plain = _solve(game, moved, backend, warm_start=_without_secants(first))
    assert cold.status is warm.status is plain.status is so.Status.OPTIMAL
    _agree(warm, cold)
    _agree(plain, cold)
    for key in ("leader_fixed_point", "follower_fixed_point"):
        assert warm.residuals[key] <= warm.tol


def test_secants_follow_the_play_they_were_taken_around():
    """The pairs of a tail are the rows of its stages (the re-solve on the remaining game
    reaches the cold fixed point); a plan moved on by receding.shifted, or a result whose
    leader controls are not the recorded ones, gets none."""
    T, k = 12, 3
    game = cu.game("A", T)
    backend = ILQBackend()
    first = _solve(game, cu.random_x0(np.random.default_rng(7)), backend)
    assert first.status is so.Status.OPTIMAL
    full = first.stats.extra["secants"]
    stacked = StackedGame(follower_models(game, None)[0])
    assert warm_secants(first, stacked) is full
    later = game.remaining(k)
    tail = warm_secants(first.tail(k), StackedGame(follower_models(later, None)[0]))
    assert tail is not None
    width = cu.N + 2 + 2
    assert tail.dF.shape == ((T - k) * width, full.dF.shape[1])
    # the state block of the tail's pairs: stages k+1..T of x_1..x_T
    assert np.array_equal(tail.dF[:(T - k) * cu.N], full.dF[k * cu.N:T * cu.N])
    assert np.array_equal(tail.dG[-(T - k) * 2:], full.dG[-(T - k) * 2:])
    assert warm_secants(shifted(first, game, 1), stacked) is None
    moved = dataclasses.replace(first, u_leader=first.u_leader + 1e-9)
    assert warm_secants(moved, stacked) is None
    warm = _solve(later, first.x[k], backend, warm_start=first.tail(k))
    cold = _solve(later, first.x[k], backend)
    assert warm.status is cold.status is so.Status.OPTIMAL
    _agree(warm, cold)
