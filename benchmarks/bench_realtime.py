"""Real-time feedback re-solves (issue 21, item 1) and the lq k-follower feedback solve.

Two workloads, each timed on two or three source trees, every tree in its own
child process (``PYTHONPATH`` on the tree, :func:`_common.timed_in_tree`),
this script being the same in all of them:

* ``collision_unicycle`` (n = 12, follower A) by the ilq backend at T = 20 and
  T = 50, as in ``bench_feedback``: cold feedback solves from random initial
  states (a generator seeded with T), the success rate (an ``optimal``
  status), and warm re-solves (each ok result as ``warm_start``, the initial
  state moved by 1e-2 with a generator seeded 1).  Per row the median and the
  p90 of the wall time and of the process's CPU time per solve (the machine
  is shared: CPU time leaves out the time other processes take the core),
  and the median iterations (``stats.iterations``: the line search's trial LQ
  solves are not counted).  Targets (T = 20):
  warm 10 ms median and 25 ms p90, cold 40 ms median, success >= 99 %; T = 50:
  warm 25 ms median.
* the lq backend's feedback solve of the game of ``bench_followers`` (two
  followers, n = 8, T = 10 and 100), a whole ``stackopt.solve``: CPU time per
  call, the fastest of batches; also on the tree before the FSE was unified
  (``--pre-unification``, e.g. ``git worktree add /tmp/rt_before e173476``).

Run: ``python benchmarks/bench_realtime.py --before /tmp/rt_base
[--pre-unification /tmp/rt_before] [--runs N]`` (prints its rows; RESULTS.md
is not rewritten).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import warnings
from itertools import cycle
from pathlib import Path
from typing import Any

import _common
import numpy as np

import stackopt as so

HORIZONS = (20, 50)
RUNS = 100
MOVE = 1e-2


def _timed(fn: Any) -> tuple[Any, float, float]:
    """``fn()``, its wall and CPU seconds."""
    wall, cpu = time.perf_counter(), time.process_time()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        out = fn()
    return out, time.perf_counter() - wall, time.process_time() - cpu


def _summary(prefix: str, walls: list[float], cpus: list[float], iters: list[int],
             ok: int, total: int) -> dict[str, float]:
    q_wall, q_cpu = np.quantile(walls, [0.5, 0.9]), np.quantile(cpus, [0.5, 0.9])
    return {f"{prefix} wall median": float(q_wall[0]), f"{prefix} wall p90": float(q_wall[1]),
            f"{prefix} cpu median": float(q_cpu[0]), f"{prefix} cpu p90": float(q_cpu[1]),
            f"{prefix} iterations": float(np.median(iters)),
            f"{prefix} success": ok / max(total, 1)}


def realtime_rows(runs: int) -> dict[str, float]:
    """Cold solves and warm re-solves of ``collision_unicycle`` (module docstring)."""
    from stackopt.problems import collision_unicycle as cu

    out: dict[str, float] = {}
    for T in HORIZONS:
        game = cu.game("A", T)
        rng = np.random.default_rng(T)
        _timed(lambda: so.solve(game, cu.random_x0(rng), info="feedback"))  # builds
        walls, cpus, iters, ok, results = [], [], [], 0, []
        for _ in range(runs):
            x0 = cu.random_x0(rng)
            res, wall, cpu = _timed(lambda x=x0: so.solve(game, x, info="feedback"))
            walls.append(wall)
            cpus.append(cpu)
            iters.append(int(res.stats.iterations or 0))
            ok += res.status is so.Status.OPTIMAL
            results.append((x0, res))
        out.update(_summary(f"T = {T}, cold", walls, cpus, iters, ok, runs))
        move = np.random.default_rng(1)
        walls, cpus, iters, ok = [], [], [], 0
        warm = [(x0, res) for x0, res in results if res.status.ok]
        for x0, res in warm:
            moved = x0 + MOVE * move.standard_normal(x0.shape)
            again, wall, cpu = _timed(lambda x=moved, r=res: so.solve(
                game, x, info="feedback", warm_start=r))
            walls.append(wall)
            cpus.append(cpu)
            iters.append(int(again.stats.iterations or 0))
            ok += again.status is so.Status.OPTIMAL
        out.update(_summary(f"T = {T}, warm", walls, cpus, iters, ok, len(warm)))
    return out


def followers_rows() -> dict[str, float]:
    """CPU seconds per lq feedback solve of the two-follower game (module docstring)."""
    from bench_followers import make_game
    from bench_seam import cpu_per_call

    out = {}
    for T in (10, 100):
        game, _, x0, _ = make_game(T)
        xs = cycle([x0 * (1.0 + 0.01 * i) for i in range(4)])
        out[f"lq feedback, k = 2, T = {T}"] = cpu_per_call(
            lambda g=game: so.solve(g, next(xs), info="feedback", backend="lq"), repeat=7)
    return out


def timings() -> dict[str, float]:
    """The rows of the tree imported (the workloads chosen by ``BENCH_REALTIME``)."""
    warnings.simplefilter("ignore")
    which = os.environ.get("BENCH_REALTIME", "both")
    out: dict[str, float] = {}
    if which in ("both", "followers"):
        out.update(followers_rows())
    if which in ("both", "realtime"):
        out.update(realtime_rows(int(os.environ.get("BENCH_REALTIME_RUNS", RUNS))))
    return out


def _in_tree(src: Path, which: str, runs: int) -> dict[str, float]:
    os.environ["BENCH_REALTIME"], os.environ["BENCH_REALTIME_RUNS"] = which, str(runs)
    return _common.timed_in_tree(__file__, src)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--before", type=Path, required=True,
                        help="a source tree of the code before (the baseline)")
    parser.add_argument("--pre-unification", type=Path, default=None,
                        help="a source tree before the FSE was unified (e173476)")
    parser.add_argument("--runs", type=int, default=RUNS, help="random initial states per T")
    args = parser.parse_args()
    here = Path(__file__).resolve().parents[1]
    trees = {"before": args.before, "now": here}
    times = {label: _in_tree(src, "both", args.runs) for label, src in trees.items()}
    if args.pre_unification is not None:
        times["pre-unification"] = _in_tree(args.pre_unification, "followers", args.runs)
    print(f"Machine: {_common.machine()}; load average {os.getloadavg()[0]:.1f}")
    print(f"collision_unicycle, ilq, {args.runs} random states per T (ms; cpu: the process's "
          "CPU time)")
    print("| T | solve | before median / p90 (wall) | now median / p90 (wall) | "
          "before median / p90 (cpu) | now median / p90 (cpu) | now / before (cpu median) "
          "| iterations before / now | success before / now |")
    print("|---|---|---|---|---|---|---|---|---|")
    b, a = times["before"], times["now"]
    for T in HORIZONS:
        for what in ("cold", "warm"):
            k = f"T = {T}, {what}"
            print(f"| {T} | {what} | {b[k + ' wall median'] * 1e3:.1f} / "
                  f"{b[k + ' wall p90'] * 1e3:.1f} | {a[k + ' wall median'] * 1e3:.1f} / "
                  f"{a[k + ' wall p90'] * 1e3:.1f} | {b[k + ' cpu median'] * 1e3:.1f} / "
                  f"{b[k + ' cpu p90'] * 1e3:.1f} | {a[k + ' cpu median'] * 1e3:.1f} / "
                  f"{a[k + ' cpu p90'] * 1e3:.1f} | "
                  f"{a[k + ' cpu median'] / b[k + ' cpu median']:.2f} | "
                  f"{b[k + ' iterations']:.0f} / {a[k + ' iterations']:.0f} | "
                  f"{100 * b[k + ' success']:.0f} % / {100 * a[k + ' success']:.0f} % |")
    print()
    print("lq backend, feedback, two followers (bench_followers' game), CPU ms per solve")
    pre = times.get("pre-unification")
    print("| workload | pre-unification | before | now | now / before | now / pre-unification |")
    print("|---|---|---|---|---|---|")
    for k in (key for key in a if key.startswith("lq feedback")):
        p = f"{pre[k] * 1e3:.3f}" if pre else "-"
        ratio = f"{a[k] / pre[k]:.2f}" if pre else "-"
        print(f"| {k} | {p} | {b[k] * 1e3:.3f} | {a[k] * 1e3:.3f} | {a[k] / b[k]:.2f} "
              f"| {ratio} |")


if __name__ == "__main__" and not _common.answer_as_child(timings):
    sys.exit(main())
