"""Hypothesis strategies for random LQ games (unstable ones included)."""

from __future__ import annotations

from typing import Any

import numpy as np
from hypothesis import strategies as st

import stackopt as so


def _psd(rng: np.random.Generator, n: int, rank: int) -> np.ndarray:
    M = rng.standard_normal((n, rank))
    return M @ M.T


def _pd(rng: np.random.Generator, m: int) -> np.ndarray:
    return _psd(rng, m, m) + 0.2 * np.eye(m)


def random_cost(rng: np.random.Generator, n: int, m: int) -> so.QuadraticCost:
    """A random cost: Q PSD of random rank (possibly singular), R PD, its own Q_T."""
    return so.QuadraticCost(_psd(rng, n, int(rng.integers(1, n + 1))), _pd(rng, m),
                            Q_terminal=_psd(rng, n, int(rng.integers(1, n + 1))))


def random_game(seed: int, n: int, m_leader: int, m_follower: int, horizon: int,
                radius: float, cost: Any = None) -> tuple[so.LQGame, so.QuadraticCost, np.ndarray]:
    """A game with spectral radius ``radius`` (> 1: unstable), a belief != truth, and x0.

    ``cost(rng, n, m)`` draws each cost; default :func:`random_cost`.
    """
    cost = random_cost if cost is None else cost
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((n, n))
    A *= radius / max(np.max(np.abs(np.linalg.eigvals(A))), 1e-9)
    game = so.LQGame(A, rng.standard_normal((n, m_leader)), rng.standard_normal((n, m_follower)),
                     cost(rng, n, m_leader), cost(rng, n, m_follower), horizon)
    return game, cost(rng, n, m_follower), rng.standard_normal(n)


@st.composite
def games(draw: st.DrawFn, max_n: int = 6, max_T: int = 15, min_radius: float = 0.3,
          max_radius: float = 1.4, make: Any = None
          ) -> tuple[so.LQGame, so.QuadraticCost, np.ndarray]:
    """Random (game, belief, x0): n <= max_n, T <= max_T, 2-D controls included.

    ``make`` builds the game from (seed, n, m_L, m_F, T, radius); default
    :func:`random_game` (:func:`random_affine_game`: costs with linear and cross terms).
    """
    build = random_game if make is None else make
    return build(draw(st.integers(0, 2**32 - 1)), draw(st.integers(1, max_n)),
                 draw(st.integers(1, 2)), draw(st.integers(1, 2)),
                 draw(st.integers(1, max_T)),
                 draw(st.floats(min_radius, max_radius)))


def random_affine_cost(rng: np.random.Generator, n: int, m: int) -> so.QuadraticCost:
    """A random cost with cross and linear terms: [[Q, S], [S', R]] PSD of random rank, R PD."""
    H = _psd(rng, n + m, int(rng.integers(1, n + m + 1)))
    H[n:, n:] += 0.2 * np.eye(m)
    return so.QuadraticCost(H[:n, :n], H[n:, n:],
                            Q_terminal=_psd(rng, n, int(rng.integers(1, n + 1))),
                            S=H[:n, n:], q=rng.standard_normal(n), r=rng.standard_normal(m),
                            q_terminal=rng.standard_normal(n))


def random_affine_game(seed: int, n: int, m_leader: int, m_follower: int, horizon: int,
                       radius: float) -> tuple[so.LQGame, so.QuadraticCost, np.ndarray]:
    """:func:`random_game` with linear and cross terms in every cost (the belief's too)."""
    return random_game(seed, n, m_leader, m_follower, horizon, radius, random_affine_cost)


def random_followers_game(seed: int, n: int, k: int, horizon: int, radius: float
                          ) -> tuple[so.LQGame, list[so.QuadraticCost], np.ndarray]:
    """A game with k followers (controls of size 1 or 2), spectral radius ``radius``,
    one belief per follower (each != its truth) and x0."""
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((n, n))
    A *= radius / max(np.max(np.abs(np.linalg.eigvals(A))), 1e-9)
    ms = [int(rng.integers(1, 3)) for _ in range(k)]
    game = so.LQGame(A, rng.standard_normal((n, 1)), [rng.standard_normal((n, m)) for m in ms],
                     random_cost(rng, n, 1), [random_cost(rng, n, m) for m in ms], horizon)
    return game, [random_cost(rng, n, m) for m in ms], rng.standard_normal(n)
