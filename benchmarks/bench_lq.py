"""Time the closed-form LQ solvers: OLSE (recursion, batch, dense kron port) and FSE.

n = 8, scalar controls (as in the paper's collision-avoidance game), T in
{20, 100, 500, 1000}, BLAS pinned to one thread.  All variants run side by
side in this one process on the same games; RESULTS.md gets medians, ratios,
the fitted exponent in T and the machine.  Run: ``python benchmarks/bench_lq.py``.
"""

from __future__ import annotations

import time

import _common  # noqa: F401  (pins BLAS threads before numpy loads)
import numpy as np

import stackopt as so

N = 8
HORIZONS = (20, 100, 500, 1000)


def make_game(T: int) -> tuple[so.LQGame, so.QuadraticCost, np.ndarray]:
    """A mildly unstable random game (spectral radius 1.02) with Q_T = Q."""
    rng = np.random.default_rng(42)
    A = rng.standard_normal((N, N))
    A *= 1.02 / np.max(np.abs(np.linalg.eigvals(A)))

    def cost(m: int) -> so.QuadraticCost:
        M = rng.standard_normal((N, N))
        return so.QuadraticCost(M @ M.T / N, np.eye(m))

    game = so.LQGame(A, rng.standard_normal((N, 1)), rng.standard_normal((N, 1)),
                     cost(1), cost(1), T)
    return game, cost(1), rng.standard_normal(N)


def dense_port(game: so.LQGame, belief: so.QuadraticCost, x0: np.ndarray) -> np.ndarray:
    """The paper's App. A formula verbatim: kron-built block matrices and inverses."""
    A, BL, BF, T, n = game.A, game.B_leader, game.B_follower, game.horizon, game.n
    H = np.vstack([np.linalg.matrix_power(A, k) for k in range(T + 1)])

    def G(B: np.ndarray) -> np.ndarray:
        out = np.zeros((n * (T + 1), B.shape[1] * T))
        for k in range(1, T + 1):  # k-th sub-diagonal block A^{k-1} B
            shift = np.eye(T + 1, T, -k)
            out += np.kron(shift, np.linalg.matrix_power(A, k - 1) @ B)
        return out

    GL, GF = G(BL), G(BF)
    QF, RF = np.kron(np.eye(T + 1), belief.Q), np.kron(np.eye(T), belief.R)
    QL, RL = np.kron(np.eye(T + 1), game.leader.Q), np.kron(np.eye(T), game.leader.R)
    inv_F = np.linalg.inv(GF.T @ QF @ GF + RF)
    G_hat, H_hat = -inv_F @ GF.T @ QF @ GL, -inv_F @ GF.T @ QF @ H
    Geff = GF @ G_hat + GL
    uL: np.ndarray = -np.linalg.inv(Geff.T @ QL @ Geff + RL) @ Geff.T @ QL @ (H + GF @ H_hat) @ x0
    return uL


def timed_once(fn) -> float:  # type: ignore[no-untyped-def]
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def main() -> None:
    # internal modules are imported here, not at module level: bench_seam imports this
    # module's workloads into the tree it times (the public API only)
    from stackopt.lq.fse import fse_gains
    from stackopt.lq.olse import olse_controls

    rows, rec_times = [], []
    for T in HORIZONS:
        game, belief, x0 = make_game(T)
        ref, _ = olse_controls(game, x0, belief)
        sparse, _ = olse_controls(game, x0, belief, method="sparse")
        t_rec = _common.median_time(lambda: olse_controls(game, x0, belief), repeat=15,
                                    min_time=0.1)
        t_sparse = _common.median_time(lambda: olse_controls(game, x0, belief,
                                                                 method="sparse"), repeat=5)
        heavy = T >= 500  # seconds per call: time once instead of a median of batches
        t_batch = (timed_once(lambda: olse_controls(game, x0, belief, method="batch"))
                   if heavy else _common.median_time(
                       lambda: olse_controls(game, x0, belief, method="batch"), repeat=5))
        dense = dense_port(game, belief, x0)
        t_dense = timed_once(lambda: dense_port(game, belief, x0)) if heavy else \
            _common.median_time(lambda: dense_port(game, belief, x0), repeat=5)
        t_fse = _common.median_time(lambda: fse_gains(game, belief))
        rec_times.append(t_rec)
        scale = np.max(np.abs(ref))
        rows.append((T, t_rec, t_sparse, t_batch, t_dense, t_fse, t_dense / t_rec,
                     np.max(np.abs(sparse - ref)) / scale,
                     np.max(np.abs(dense - ref.ravel())) / scale))
        print(f"T={T:5d} recursion {t_rec * 1e3:9.3f} ms  sparse {t_sparse * 1e3:9.3f} ms  "
              f"batch {t_batch * 1e3:10.2f} ms  dense {t_dense * 1e3:10.2f} ms  "
              f"fse {t_fse * 1e3:8.3f} ms  dense/rec {t_dense / t_rec:9.0f}x", flush=True)
    idx = [HORIZONS.index(T) for T in (100, 500, 1000)]
    exponent = _common.fitted_exponent([HORIZONS[i] for i in idx], [rec_times[i] for i in idx])
    t20 = rows[0][1]
    ratio1000 = rows[-1][6]
    checks = [
        (f"recursion exponent in T over 100..1000 = {exponent:.3f} (target <= 1.1)",
         exponent <= 1.1),
        (f"recursion vs dense port at T = 1000: {ratio1000:.0f}x faster (target >= 50x)",
         ratio1000 >= 50),
        (f"recursion at T = 20, n = 8: {t20 * 1e3:.3f} ms (target < 0.3 ms)", t20 < 3e-4),
    ]
    table = ["| T | recursion (ms) | sparse (ms) | batch (ms) | dense kron port (ms) | FSE (ms) "
             "| dense / recursion | rel. diff sparse | rel. diff dense |",
             "|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for T, tr, ts, tb, td, tf, ratio, ds, dd in rows:
        table.append(f"| {T} | {tr * 1e3:.3f} | {ts * 1e3:.3f} | {tb * 1e3:.2f} | "
                     f"{td * 1e3:.1f} | {tf * 1e3:.3f} | {ratio:.0f}x | {ds:.1e} | {dd:.1e} |")
    md = "\n".join([
        "## Closed-form LQ solvers (`benchmarks/bench_lq.py`)",
        "",
        f"n = {N}, m_L = m_F = 1, spectral radius 1.02, one x0; medians of repeated batches "
        "(T >= 500: batch and dense port timed once). BLAS threads pinned to 1. "
        "'recursion', 'sparse' and 'batch' time `olse_controls` (the leader's OLSE plan "
        "from one x0, TPBVP residual check included); a whole `stackopt.solve` adds the true "
        "follower's response, residuals and costs.",
        f"Machine: {_common.machine()}",
        f"Measured: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}",
        "",
        *table,
        "",
        *[f"- {'PASS' if ok else 'FAIL'}: {text}" for text, ok in checks],
    ])
    _common.write_section("lq", md)
    print(md)


if __name__ == "__main__":
    main()
