"""Time the FSE recursion's one-follower fast path against the general recursion.

The FSE is one recursion, :func:`stackopt.lq.affine.fse_affine` (k followers,
linear and cross terms, time-varying data); its k = 1 case on the paper's
costs is also written out as :func:`stackopt.lq.fse.fse_sweep` (the Monte
Carlo kernel's, batched).  This script justifies keeping that fast path: on
one random game (n = 8, scalar controls, spectral radius 1.02) for T in
{20, 250} it times, in alternation in this one process (CPU time, medians
of paired batches), ``fse_sweep`` and ``fse_affine`` on the same game (its
:func:`~stackopt.lq.fse.quadratic_lq_approximation` built once, outside
the timing), and reports the ratio and the largest relative difference of
their gains.  With two followers it times ``fse_affine`` with and without
the tangent (the sensitivity the pipeline grades).

Run: ``python benchmarks/bench_fse.py`` (prints its rows; RESULTS.md is not
rewritten).
"""

from __future__ import annotations

import _common
import numpy as np

import stackopt as so

N = 8
HORIZONS = (20, 250)


def make_game(k: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, ...],
                                              so.QuadraticCost, tuple[so.QuadraticCost, ...]]:
    """A, B^L, the followers' B^j, the leader's and the followers' costs."""
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((N, N))
    A *= 1.02 / np.max(np.abs(np.linalg.eigvals(A)))

    def cost() -> so.QuadraticCost:
        X = rng.standard_normal((N, N))
        return so.QuadraticCost(X @ X.T / N + 0.1 * np.eye(N), np.eye(1), np.eye(N))

    BL = rng.standard_normal((N, 1))
    Bs = tuple(rng.standard_normal((N, 1)) for _ in range(k))
    return A, BL, Bs, cost(), tuple(cost() for _ in range(k))


def _terms(c: so.QuadraticCost) -> tuple[np.ndarray, ...]:
    return (c.Q, c.R, c.Q_terminal)


def main() -> None:
    # internal modules imported here: the workloads are the recursions themselves
    from stackopt.lq.affine import fse_affine
    from stackopt.lq.fse import fse_sweep, quadratic_lq_approximation

    print(f"Machine: {_common.machine()}")
    print("| workload | T | fast path (ms) | fse_affine (ms) | fse_affine / fast path "
          "| max rel. gain difference |")
    print("|:---|---:|---:|---:|---:|---:|")
    for T in HORIZONS:
        A, BL, Bs, leader, (belief,) = make_game(1)
        approx = quadratic_lq_approximation(A, BL, Bs[0], _terms(leader), _terms(belief), T)
        fast, general = _common.paired_times(
            lambda: fse_sweep(A, BL, Bs[0], leader, belief, T),
            lambda: fse_affine(approx), rounds=31)
        a, b = fse_sweep(A, BL, Bs[0], leader, belief, T), fse_affine(approx)
        diff = max(float(np.abs(a.K_leader - b.K_leader).max() / np.abs(a.K_leader).max()),
                   float(np.abs(a.K_follower - b.K_follower).max()
                         / np.abs(a.K_follower).max()))
        print(f"| one follower: fse_sweep vs fse_affine | {T} | {fast * 1e3:.3f} | "
              f"{general * 1e3:.3f} | {general / fast:.2f} | {diff:.1e} |")
    for T in HORIZONS:
        A, BL, Bs, leader, costs = make_game(2, seed=1)
        approx = quadratic_lq_approximation(A, BL, Bs, _terms(leader),
                                            tuple(_terms(c) for c in costs), T)
        plain, tangent = _common.paired_times(
            lambda: fse_affine(approx), lambda: fse_affine(approx, tangent=True), rounds=31)
        print(f"| two followers: fse_affine vs with tangent | {T} | {plain * 1e3:.3f} | "
              f"{tangent * 1e3:.3f} | {tangent / plain:.2f} | - |")


if __name__ == "__main__":
    main()
