"""Feedback Stackelberg solves of the nonlinear collision-avoidance problem (ilq backend).

On ``collision_unicycle`` (Sec. V with unicycle agents, n = 12, two 2-D
controls, the avoiding follower as truth) at T = 20 and T = 50, side by side
in this one process: cold feedback solves from random initial states, the
success rate over 100 of them (an ``optimal`` status within ``max_iter``),
warm-started re-solves (the previous result as ``warm_start``, the initial
state moved by 1e-2), cold open-loop solves by the casadi backend (the
follower's KKT conditions with the second-order check), and the throughput
of the Sec. V run on this problem (a feedback play re-planned every 5 steps
with the MMAE estimator over the three intentions) serially, on 2 local
processes and on a dask LocalCluster of 2 workers.
Run: ``python benchmarks/bench_feedback.py [--runs N]``.
"""

from __future__ import annotations

import argparse
import statistics
import time
import warnings
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import _common
import numpy as np
from stackopt.problems import collision_unicycle as cu

import stackopt as so

HORIZONS = (20, 50)
PERIOD = 5


def _cold(T: int, runs: int, **solve: Any) -> tuple[list[float], list[int], int, list[Any]]:
    """Cold solves from random initial states (``solve``: the options, feedback default)."""
    solve = solve or {"info": "feedback"}
    game = cu.game("A", T)
    rng = np.random.default_rng(T)
    times, iters, ok, results = [], [], 0, []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        so.solve(game, cu.random_x0(rng), **solve)  # builds the CasADi functions once
    for _ in range(runs):
        x0 = cu.random_x0(rng)
        start = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = so.solve(game, x0, **solve)
        times.append(time.perf_counter() - start)
        iters.append(int(res.stats.iterations or 0))
        ok += res.status is so.Status.OPTIMAL
        results.append((x0, res))
    return times, iters, ok, results


def _warm(T: int, results: list[Any]) -> tuple[list[float], int]:
    game = cu.game("A", T)
    rng = np.random.default_rng(1)
    times, ok = [], 0
    for x0, res in results:
        if not res.status.ok:
            continue
        moved = x0 + 1e-2 * rng.standard_normal(x0.shape)
        start = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            again = so.solve(game, moved, info="feedback", warm_start=res)
        times.append(time.perf_counter() - start)
        ok += again.status is so.Status.OPTIMAL
    return times, ok


def study_run(seed: int) -> float:
    """One run of the Sec. V play on the unicycle problem: the leader's cost (NaN if failed)."""
    game = cu.game("A", cu.HORIZON)
    x0 = cu.random_x0(np.random.default_rng(seed))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sim = so.simulate_periodic(game, x0, "feedback", PERIOD, "adaptive",
                                   models=cu.follower_models())
    return float(sim.leader_cost)


def _throughput(runs: int) -> list[tuple[str, float, int]]:
    seeds = list(range(runs))
    out = []
    start = time.perf_counter()
    costs = [study_run(s) for s in seeds]
    out.append(("serial", runs / (time.perf_counter() - start), int(np.isfinite(costs).sum())))
    with ProcessPoolExecutor(2) as pool:
        list(pool.map(study_run, seeds[:2]))  # start the workers, build their functions
        start = time.perf_counter()
        costs = list(pool.map(study_run, seeds))
        out.append(("2 local processes", runs / (time.perf_counter() - start),
                    int(np.isfinite(costs).sum())))
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError:
        return out
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True) as cluster, \
            Client(cluster) as client:
        client.gather(client.map(study_run, seeds[:2], pure=False))
        start = time.perf_counter()
        costs = client.gather(client.map(study_run, seeds, pure=False))
        out.append(("dask LocalCluster, 2 workers", runs / (time.perf_counter() - start),
                    int(np.isfinite(costs).sum())))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=100, help="random initial states per T")
    parser.add_argument("--study-runs", type=int, default=8, help="study runs per executor")
    parser.add_argument("--open-loop-runs", type=int, default=20,
                        help="random initial states per T of the open-loop casadi solve")
    args = parser.parse_args()
    lines = ["## Feedback solves of the nonlinear collision problem (bench_feedback)", "",
             f"`collision_unicycle` (n = 12, unicycle agents, follower A), ilq backend, "
             f"tol 1e-7, max_iter 200; {args.runs} random initial states per horizon; "
             "warm: the previous result as warm_start, x0 moved by 1e-2; open loop: "
             "casadi backend (follower KKT conditions, IPOPT; iterations are IPOPT's), "
             f"{args.open_loop_runs} random initial states.", "",
             "| T | what | median | p90 | max | iterations (median) | success |",
             "|---|---|---|---|---|---|---|"]
    for T in HORIZONS:
        times, iters, ok, results = _cold(T, args.runs)
        wtimes, wok = _warm(T, results)
        # open loop: casadi (follower KKT + second-order check); iterations are IPOPT's
        otimes, oiters, ook, _ = _cold(T, args.open_loop_runs, backend="casadi")
        for what, ts, its, good, total in (("cold solve", times, iters, ok, args.runs),
                                           ("warm re-solve", wtimes, None, wok, len(wtimes)),
                                           ("open-loop casadi solve (cold)", otimes, oiters,
                                            ook, args.open_loop_runs)):
            q = np.quantile(ts, [0.5, 0.9]) if ts else [float("nan")] * 2
            lines.append(f"| {T} | {what} | {q[0] * 1e3:.0f} ms | {q[1] * 1e3:.0f} ms | "
                         f"{max(ts, default=float('nan')) * 1e3:.0f} ms | "
                         f"{statistics.median(its) if its else '-'} | "
                         f"{good}/{total} = {100 * good / max(total, 1):.0f} % |")
    lines += ["", f"Study throughput ({args.study_runs} runs of the feedback play re-planned "
              f"every {PERIOD} steps with the MMAE over T, I, A; T = {cu.HORIZON}):", "",
              "| executor | runs per second | finished runs |", "|---|---|---|"]
    for what, rate, done in _throughput(args.study_runs):
        lines.append(f"| {what} | {rate:.2f} | {done}/{args.study_runs} |")
    lines += ["", f"Machine: {_common.machine()}"]
    text = "\n".join(lines)
    print(text)
    _common.write_section("bench_feedback", text)


if __name__ == "__main__":
    main()
