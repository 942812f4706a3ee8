"""Receding-horizon feedback control of the unicycle game: time per step, warm vs cold.

``collision_unicycle`` (n = 12, follower A), the ilq backend, feedback, a
window of T = 20 stages: :class:`stackopt.RecedingHorizon` in closed loop
(each step the leader re-plans the window from the state reached; the TRUE
follower plays its best response to the committed plan) from random initial
states, warm (``shift=True``: each re-plan from the previous plan shifted by
one stage) and cold (``shift=False``), the two alternated run by run in this
one process so that a load change hits both alike.  Per step (the first
re-plan of a run, cold in both, left out): the median and p90 of the wall
time and of the process's CPU time (the machine is shared: CPU time leaves
out the time other processes take the core), the median iterations, and the
share of re-plans with an ``optimal`` status.

Run: ``python benchmarks/bench_receding.py [--runs N] [--steps S]`` (prints
its rows; RESULTS.md is not rewritten).
"""

from __future__ import annotations

import argparse
import statistics
import time
import warnings

import _common
import numpy as np
from stackopt.problems import collision_unicycle as cu

import stackopt as so

HORIZON = 20


def closed_loop(x0: np.ndarray, steps: int, shift: bool) -> tuple[list[float], list[float],
                                                                   list[int], int]:
    """Wall and CPU seconds, iterations and optimal count of the steps after the first."""
    leader = so.RecedingHorizon(cu.game("A", HORIZON), "feedback", HORIZON, shift=shift,
                                backend="ilq")
    wall, cpu = [], []
    x = x0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for _ in range(steps):
            start = time.process_time()
            leader.step(x)
            cpu.append(time.process_time() - start)
            assert leader.last is not None
            x = leader.last.x[1]
    wall = leader.timings[1:]
    optimal = sum(s is so.Status.OPTIMAL for s in leader.statuses[1:])
    return wall, cpu[1:], [int(i or 0) for i in leader.iterations[1:]], optimal


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=6, help="random initial states")
    parser.add_argument("--steps", type=int, default=25, help="steps of each closed loop")
    args = parser.parse_args()
    rng = np.random.default_rng(HORIZON)
    closed_loop(cu.random_x0(rng), 2, True)   # builds the CasADi functions once
    rows: dict[bool, tuple[list[float], list[float], list[int], int]] = {
        True: ([], [], [], 0), False: ([], [], [], 0)}
    for _ in range(args.runs):
        x0 = cu.random_x0(rng)
        for shift in (True, False):
            wall, cpu, iters, ok = closed_loop(x0, args.steps, shift)
            w, c, i, o = rows[shift]
            rows[shift] = (w + wall, c + cpu, i + iters, o + ok)
    lines = ["## Receding-horizon control of the unicycle game (bench_receding)", "",
             f"`collision_unicycle` (n = 12, follower A), ilq backend, feedback, window T = "
             f"{HORIZON}; {args.runs} closed loops of {args.steps} steps from random initial "
             "states, warm (shift=True) and cold (shift=False) alternated; per step after "
             "the first.", "",
             "| re-plan | wall median | wall p90 | CPU median | CPU p90 | iterations (median) "
             "| optimal |", "|---|---|---|---|---|---|---|"]
    medians = {}
    for shift, (wall, cpu, iters, ok) in rows.items():
        qw, qc = np.quantile(wall, [0.5, 0.9]), np.quantile(cpu, [0.5, 0.9])
        medians[shift] = qc[0]
        lines.append(f"| {'warm (shifted)' if shift else 'cold'} | {qw[0] * 1e3:.1f} ms | "
                     f"{qw[1] * 1e3:.1f} ms | {qc[0] * 1e3:.1f} ms | {qc[1] * 1e3:.1f} ms | "
                     f"{statistics.median(iters)} | {ok}/{len(wall)} |")
    lines += ["", f"CPU median warm / cold: {medians[True] / medians[False]:.2f}", "",
              f"Machine: {_common.machine()}"]
    print("\n".join(lines))


if __name__ == "__main__":
    main()
