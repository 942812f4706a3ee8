"""The Sec. V study's throughput on the nonlinear unicycle game, by executor.

Runs ``stackopt.sweep.run_sweep`` on ``stackopt.problems.collision_unicycle``
(each cell a ``simulate_periodic``, feedback re-plans by the ilq backend) into
a fresh temporary folder per executor: serially, on local worker processes and
on a dask LocalCluster, with one run per chunk so that the parallel executors
have work to share.  Prints runs per second (wall clock, start-up of the pool
or cluster included) and checks that every executor wrote the same costs
(bit for bit: a run's numbers do not depend on where it ran).

Usage: ``python benchmarks/bench_study.py [--runs N] [--horizon T] [--workers K]
[--record]``; ``--record`` writes the section ``study`` of RESULTS.md.
"""

from __future__ import annotations

# isort: off
from _common import machine, write_section  # first: pins BLAS threads
# isort: on

import argparse  # noqa: E402
import importlib.util  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from stackopt.cli.reproduce import study_problem  # noqa: E402
from stackopt.sweep import run_sweep  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print the table; 0 iff every executor gave the same costs."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=4, help="runs of the study (default 4)")
    parser.add_argument("--horizon", type=int, default=4, help="horizon T (default 4)")
    parser.add_argument("--workers", type=int, default=2,
                        help="processes of the parallel executors (default 2)")
    parser.add_argument("--record", action="store_true", help="write RESULTS.md's section")
    args = parser.parse_args(argv)
    problem = study_problem("collision_unicycle")
    config = problem.config(runs=args.runs, horizon=args.horizon)
    cells = args.runs * len(problem.infos) * len(config.taus) * 3 * 4
    executors = [("serial", None), ("processes", args.workers)]
    if importlib.util.find_spec("distributed") is not None:
        executors.append(("dask", args.workers))
    rows, costs = [], []
    for name, workers in executors:
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            res, stats = run_sweep(config, Path(tmp) / "out", executor=name, workers=workers,
                                   chunk_size=1, progress=False, problem=problem)
            wall = time.perf_counter() - t0
        costs.append(res.leader_cost)
        failed = int(np.sum(~np.isfinite(res.leader_cost)))
        rows.append(f"| {name} | {workers or 1} | {args.runs} | {wall:.1f} | "
                    f"{args.runs / wall:.4f} | {cells / wall:.2f} | {failed} |")
        print(rows[-1], flush=True)
    same = all(np.array_equal(c, costs[0], equal_nan=True) for c in costs)
    table = "\n".join([
        "## Study throughput on a nonlinear game (`bench_study.py`)", "",
        f"`stackopt.problems.collision_unicycle`, {args.runs} runs, T = {config.horizon}, "
        f"taus {list(config.taus)}, infos {list(problem.infos)} ({cells} cells, each a "
        f"`simulate_periodic`), one run per chunk; wall clock including the start of the "
        f"pool / cluster. Same costs on every executor: {same}.", "",
        f"Machine: {machine()}", "",
        "| executor | workers | runs | seconds | runs/s | cells/s | failed cells |",
        "|---|---|---|---|---|---|---|", *rows])
    print(table)
    if args.record:
        write_section("study", table)
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())
