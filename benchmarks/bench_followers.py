"""Time the lq backend on one leader and two followers (open loop, n = 8, T = 10 and 100).

The issue's anchor: a Julia mixed-hierarchy solver reports 465 microseconds
per solve of a three-player LQ chain at T = 10 after a 6.7 s build; the
target is below that per solve with under 0.1 s of setup.  Setup is the
game's construction plus its first solve in a process that has imported
stackopt and solved once (nothing is compiled; the process's very first
solve, which imports what a solve loads lazily, is reported apart).  The
first solve of a game against given beliefs computes what does not depend
on x0 (the followers' Nash Riccati sweep, the OLSE's TPBVP maps from
Z0 = [I; 0]: the TPBVP is linear in x0) and keeps it in the lq backend's cache
(``stackopt.lq.response.followers_riccati``, ``olse``).  A solve is a whole
``stackopt.solve`` of such a game from an x0 (four initial states in turn):
the plan from x0 and its TPBVP residual, the TRUE followers' Nash response
to it (their backward and forward sweeps), every residual and the grade;
"nothing cached" times the same solves with the backend's cache cleared before
each (the sweeps recomputed, as for a game solved once).  Wall times are
medians of batches; CPU times are timed in alternation with the two-player
solve of the same game with the second follower removed, so that their
ratio survives a loaded machine.  The last column is the largest relative
difference of the plan to the leader's sparse KKT solve
(:func:`stackopt.lq.reference.followers_olse_kkt`).

The casadi and qp backends (their k-follower formulation: the believed
followers' stacked KKT systems substituted into the leader's problem, one
sparse KKT solve) are timed on the same games: the build (casadi: the NLP's
symbols, its Hessian and Jacobian, i.e. ``stats.extra["build_time"]`` of a
first solve after the backend's cache is cleared; qp: the first solve, whose
sparse system assembly and LU are cached) and the warm re-solve (the same
game from another x0: one back-substitution, then the pipeline's grade), a
median of batches; the target is a casadi build under 1 s.

Run: ``python benchmarks/bench_followers.py`` (``--print-only``: do not
rewrite its section of RESULTS.md).
"""

from __future__ import annotations

import sys
import time

import _common  # noqa: F401  (pins BLAS threads before numpy loads)
import numpy as np

import stackopt as so
from stackopt.backends import get_backend
from stackopt.backends.qp import clear_cache as clear_qp_cache

N = 8
HORIZONS = (10, 100)
TARGET_SOLVE = 465e-6
TARGET_SETUP = 0.1
TARGET_BUILD = 1.0


def make_game(T: int) -> tuple[so.LQGame, so.LQGame, np.ndarray, float]:
    """Two followers, spectral radius 1.02, scalar controls; the two-player game; x0; setup."""
    rng = np.random.default_rng(42)
    A = rng.standard_normal((N, N))
    A *= 1.02 / np.max(np.abs(np.linalg.eigvals(A)))

    def cost() -> so.QuadraticCost:
        M = rng.standard_normal((N, N))
        return so.QuadraticCost(M @ M.T / N, np.eye(1))

    BL, B1, B2 = (rng.standard_normal((N, 1)) for _ in range(3))
    leader, f1, f2 = cost(), cost(), cost()
    x0 = rng.standard_normal(N)
    start = time.perf_counter()
    game = so.LQGame(A, BL, [B1, B2], leader, [f1, f2], T)
    first = so.solve(game, x0)
    setup = time.perf_counter() - start
    assert first.status is so.Status.OPTIMAL, first.stats.extra["accuracy"]
    return game, so.LQGame(A, BL, B1, leader, f1, T), x0, setup


def main() -> None:
    # internal modules are imported here, not at module level: bench_seam imports this
    # module's workloads into the tree it times (the public API only)
    from stackopt.lq import reference as lqreference

    # The process's first solve also imports the modules a solve loads lazily
    # (the backend registry, scipy's LAPACK wrappers): timed apart from the setup.
    start = time.perf_counter()
    make_game(2)
    first_cold = time.perf_counter() - start
    print(f"first solve of the process (lazy imports included): {first_cold * 1e3:.1f} ms")
    rows = []
    lq_backend = get_backend("lq")
    for T in HORIZONS:
        game, single, x0, setup = make_game(T)
        starts = [x0 * (1.0 + 0.01 * i) for i in range(4)]
        turn = [0]

        def solve(g: so.LQGame = game, cold: bool = False) -> None:
            turn[0] += 1
            if cold:
                lq_backend.clear_cache()   # its x0-independent sweeps
            so.solve(g, starts[turn[0] % 4])

        wall = _common.median_time(solve, repeat=15, min_time=0.1)
        cpu, cpu_single = _common.paired_times(solve, lambda: solve(single), rounds=51)
        cold, _ = _common.paired_times(lambda: solve(cold=True), lambda: solve(single),
                                       rounds=21)
        res = so.solve(game, x0)
        uL, _, _ = lqreference.followers_olse_kkt(game, game.followers, x0)
        diff = float(np.max(np.abs(res.u_leader - uL)) / np.max(np.abs(uL)))
        rows.append((T, setup, wall, cpu, cpu_single, cold, diff))
        print(f"T={T:4d} setup {setup * 1e3:8.2f} ms  solve {wall * 1e6:9.1f} us (wall)  "
              f"{cpu * 1e6:9.1f} us (cpu)  two-player {cpu_single * 1e6:9.1f} us (cpu)  "
              f"nothing cached {cold * 1e6:9.1f} us (cpu)  diff {diff:.1e}", flush=True)
    backend_rows = []
    for T in HORIZONS:
        game, _, x0, _ = make_game(T)
        for name in ("casadi", "qp"):
            if name not in so.available_backends():
                continue
            backend = get_backend(name)
            if name == "casadi":
                backend.clear_cache()
            else:
                clear_qp_cache()
            start = time.perf_counter()
            first = so.solve(game, x0, backend=name)
            first_time = time.perf_counter() - start
            build = float(first.stats.extra.get("build_time", first_time))
            xs = [x0 * (1.0 + 0.01 * i) for i in range(4)]
            count = [0]

            def resolve(name: str = name, game: so.LQGame = game) -> None:
                count[0] += 1
                so.solve(game, xs[count[0] % 4], backend=name)

            warm = _common.median_time(resolve, repeat=15, min_time=0.1)
            uL, _, _ = lqreference.followers_olse_kkt(game, game.followers, x0)
            diff = float(np.max(np.abs(first.u_leader - uL)) / np.max(np.abs(uL)))
            backend_rows.append((name, T, build, first_time, warm, diff,
                                 first.status.value))
            print(f"{name:6s} T={T:4d} build {build * 1e3:8.1f} ms  first solve "
                  f"{first_time * 1e3:8.1f} ms  warm re-solve {warm * 1e6:9.1f} us  "
                  f"diff {diff:.1e}  {first.status.value}", flush=True)
    t10 = next(r for r in rows if r[0] == 10)
    checks = [
        (f"per solve at T = 10: {t10[2] * 1e6:.0f} us wall, {t10[3] * 1e6:.0f} us CPU "
         f"(target < {TARGET_SOLVE * 1e6:.0f} us; nothing cached: {t10[5] * 1e6:.0f} us CPU)",
         t10[3] < TARGET_SOLVE),
        (f"setup at T = 10: {t10[1] * 1e3:.1f} ms (target < {TARGET_SETUP * 1e3:.0f} ms)",
         t10[1] < TARGET_SETUP),
    ]
    table = ["| T | setup (ms) | solve, wall (us) | solve, CPU (us) | two-player solve, CPU (us) "
             "| CPU ratio | solve, nothing cached, CPU (us) | rel. diff vs sparse KKT |",
             "|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for T, setup, wall, cpu, cpu_single, cold, diff in rows:
        table.append(f"| {T} | {setup * 1e3:.2f} | {wall * 1e6:.0f} | {cpu * 1e6:.0f} | "
                     f"{cpu_single * 1e6:.0f} | {cpu / cpu_single:.2f}x | {cold * 1e6:.0f} | "
                     f"{diff:.1e} |")
    casadi_builds = [r for r in backend_rows if r[0] == "casadi"]
    if casadi_builds:
        worst = max(r[2] for r in casadi_builds)
        checks.append((f"casadi build, worst over T = {', '.join(str(T) for T in HORIZONS)}: "
                       f"{worst:.2f} s (target < {TARGET_BUILD:.0f} s)", worst < TARGET_BUILD))
    backend_table = ["| backend | T | build (ms) | first solve (ms) | warm re-solve (us) "
                     "| rel. diff vs sparse KKT | status |", "|---|---:|---:|---:|---:|---:|---|"]
    for name, T, build, first_time, warm, diff, status in backend_rows:
        backend_table.append(f"| {name} | {T} | {build * 1e3:.1f} | {first_time * 1e3:.1f} | "
                             f"{warm * 1e6:.0f} | {diff:.1e} | {status} |")
    md = "\n".join([
        "## One leader, two followers (`benchmarks/bench_followers.py`)",
        "",
        f"LQ open loop, n = {N}, m_L = m_1 = m_2 = 1, spectral radius 1.02, the "
        "lq backend through `stackopt.solve`. Setup: game construction + first solve, in a "
        "process that has solved once (its very first solve, imports included: "
        f"{first_cold * 1e3:.0f} ms); the first solve keeps in the lq backend's cache what "
        "does not depend on x0 (the followers' Nash Riccati sweep, the OLSE's TPBVP maps). "
        "Solve: the same game from four x0 in turn, each solve computing the plan from x0 "
        "and its TPBVP "
        "residual, the TRUE followers' Nash response (their backward and forward sweeps), "
        "every residual and the grade; 'nothing cached': the backend's cache cleared before "
        "each solve (every sweep recomputed). CPU times alternate with the two-player solve "
        "(second follower removed). BLAS threads pinned to 1.",
        f"Machine: {_common.machine()}",
        f"Measured: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}",
        "",
        *table,
        "",
        "casadi and qp on the same games (stacked KKT systems substituted; build: casadi's "
        "NLP construction, qp's first solve; warm re-solve: another x0, the whole "
        "`stackopt.solve`):",
        "",
        *backend_table,
        "",
        *[f"- {'PASS' if ok else 'FAIL'}: {text}" for text, ok in checks],
    ])
    if "--print-only" not in sys.argv:
        _common.write_section("followers", md)
    print(md)


if __name__ == "__main__":
    main()
