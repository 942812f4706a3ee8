"""Issue 4 item 8: the full default Monte Carlo sweep, fast kernel vs the naive path.

Times :func:`stackopt.montecarlo.compute_chunk` on the full default study
(1000 runs x 2 infos x 5 taus x 3 truths x 4 policies), runs the naive path
(:func:`~stackopt.montecarlo.compute_chunk_naive`: ``simulate_periodic`` per
cell, every re-plan solved from scratch, OL with the batch formula) on a
subset of runs spread over the sweep, extrapolates it linearly in the number
of runs (each run costs the same work), checks the agreement on the subset
and records everything in RESULTS.md (section ``sweep``).

Usage: ``python benchmarks/bench_sweep.py [--naive-runs K] [--repeat N]``.
"""

from __future__ import annotations

# isort: off
from _common import machine, write_section  # first: pins BLAS threads
# isort: on

import argparse  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from stackopt.problems.collision_avoidance import study_problem  # noqa: E402

from stackopt.montecarlo import StudyConfig, compute_chunk, compute_chunk_naive  # noqa: E402

TARGET_SECONDS = 3.0
TARGET_RATIO = 150.0
TARGET_REL = 1e-9


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark, print the table and record it; 0 iff every target is met."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--naive-runs", type=int, default=6,
                        help="runs of the naive path to time (extrapolated)")
    parser.add_argument("--repeat", type=int, default=5, help="timed repeats of the full sweep")
    args = parser.parse_args(argv)
    config = StudyConfig()
    problem = study_problem()
    runs = list(range(config.runs))
    compute_chunk(config, runs[:50], problem)  # warm-up: imports, allocator
    wall, cpu = [], []
    fast = None
    for _ in range(args.repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        fast = compute_chunk(config, runs, problem)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    assert fast is not None
    fast_wall, fast_cpu = statistics.median(wall), statistics.median(cpu)
    subset = np.unique(np.linspace(0, config.runs - 1, args.naive_runs).astype(int)).tolist()
    t0, c0 = time.perf_counter(), time.process_time()
    naive = compute_chunk_naive(config, subset, problem)
    naive_wall = time.perf_counter() - t0
    naive_cpu = time.process_time() - c0
    naive_full = naive_wall / len(subset) * config.runs
    naive_full_cpu = naive_cpu / len(subset) * config.runs
    ref = naive.leader_cost
    rel = float(np.max(np.abs(fast.leader_cost[subset] - ref) / np.abs(ref)))
    again = compute_chunk(config, subset, problem).leader_cost
    identical = bool(np.array_equal(again, fast.leader_cost[subset]))
    ratio = naive_full / fast_wall
    ratio_cpu = naive_full_cpu / fast_cpu
    cells = fast.leader_cost.size
    ok = fast_wall <= TARGET_SECONDS and ratio >= TARGET_RATIO and rel <= TARGET_REL and identical
    rows = [
        ("fast kernel, full sweep (median wall)", f"{fast_wall:.3f} s",
         f"<= {TARGET_SECONDS:g} s", "yes" if fast_wall <= TARGET_SECONDS else "NO"),
        ("fast kernel, full sweep (median CPU)", f"{fast_cpu:.3f} s", "", ""),
        (f"naive path, {len(subset)} runs (wall)", f"{naive_wall:.2f} s", "", ""),
        ("naive path, extrapolated to the full sweep (wall)", f"{naive_full:.0f} s", "", ""),
        ("speed-up (wall)", f"{ratio:.0f}x", f">= {TARGET_RATIO:g}x",
         "yes" if ratio >= TARGET_RATIO else "NO"),
        ("speed-up (CPU)", f"{ratio_cpu:.0f}x", "", ""),
        ("max relative difference fast vs naive (subset)", f"{rel:.2g}", f"<= {TARGET_REL:g}",
         "yes" if rel <= TARGET_REL else "NO"),
        ("subset recomputed alone is bit-identical", str(identical), "True",
         "yes" if identical else "NO"),
    ]
    table = "\n".join(f"| {a} | {b} | {c} | {d} |" for a, b, c, d in rows)
    md = (
        "## Monte Carlo sweep (issue 4 item 8): `python benchmarks/bench_sweep.py`\n\n"
        f"Full default study: {config.runs} runs x 2 infos x {len(config.taus)} taus x 3 truths "
        f"x 4 policies = {cells} leader costs, `stackopt.montecarlo.compute_chunk` in one "
        f"process, median of {args.repeat}. The naive path (`compute_chunk_naive`: "
        "`simulate_periodic` per cell, every re-plan re-solved, OL by the batch formula) on "
        f"runs {subset}, extrapolated linearly. BLAS threads pinned to 1; the machine is shared,"
        " so wall times are noisy (CPU times shown too).\n\n"
        "| quantity | value | target | met |\n|---|---|---|---|\n" + table + "\n\n"
        f"Machine: {machine()}\n")
    print(md)
    write_section("sweep", md)
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
