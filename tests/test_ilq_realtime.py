"""Real-time re-solves of the ilq backend: the warm start's secant pairs.

A converged ilq solve keeps the last secant pairs of its Anderson mixing
(``stats.extra["secants"]``); a warm re-solve from a moved initial state starts
its mixing from them.  The pairs only choose the iterates: the re-solve reaches
the fixed point of a cold solve from the same state (a second path that sees no
pairs), with the same grade, and pairs of another horizon are not used.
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
from stackopt.backends.ilq.iteration import Secants  # noqa: E402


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
    assert secants.dF.shape[0] == size and 1 <= secants.dF.shape[1] <= 10
    moved = x0 + 1e-2 * rng.standard_normal(x0.shape)
    cold = _solve(game, moved, backend)
    warm = _solve(game, moved, backend, warm_start=first)
    plain = _solve(game, moved, backend, warm_start=_without_secants(first))
    assert cold.status is warm.status is plain.status is so.Status.OPTIMAL
    _agree(warm, cold)
    _agree(plain, cold)
    for key in ("leader_fixed_point", "follower_fixed_point"):
        assert warm.residuals[key] <= warm.tol


def test_secants_of_another_horizon_are_not_used():
    game = cu.game("A", 12)
    backend = ILQBackend()
    first = _solve(game, cu.random_x0(np.random.default_rng(7)), backend)
    assert first.status is so.Status.OPTIMAL
    later = game.remaining(3)
    warm = _solve(later, first.x[3], backend, warm_start=first.tail(3))
    cold = _solve(later, first.x[3], backend)
    assert warm.status is cold.status is so.Status.OPTIMAL
    _agree(warm, cold)
