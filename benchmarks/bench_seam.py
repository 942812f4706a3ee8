"""The workloads of five benchmarks, before and after the one-seam restructuring (issue 18).

Each timed call is a whole public ``stackopt.solve`` (or ``simulate``), so the
same code runs on both trees: the rows of

* ``bench_pipeline``: ``solve`` of an LQ game by ``lq`` (open loop and
  feedback, n = 8, T in {20, 250}) and a casadi warm re-solve (T = 20);
* ``bench_backends``: cached re-solves of the casadi and qp backends on its
  LQ games (n = 8, T in {20, 100}, with and without leader bounds);
* ``bench_feedback``: ilq feedback solves of ``collision_unicycle`` (T = 20)
  from random states, cold and warm-started;
* ``bench_followers``: a game with two followers by lq, casadi and qp
  (T in {10, 100});
* ``bench_bilevel``: the published static problems of
  ``tests/bilevel_problems.py``, solved cold with one start and with
  ``starts=8``.

The trees (``--before PATH``: a source tree of the code before, e.g. from
``git worktree add /tmp/before b9513e6``; and this one) are timed each in its
own process, the two interleaved for :data:`ROUNDS` rounds; each row keeps
its fastest round (CPU time of the process: the machine is shared).  BLAS
threads pinned to 1.  Target: no row more than 5 % slower.
Run: ``python benchmarks/bench_seam.py --before /tmp/before`` (about 15 min).

``--instructions`` counts instead of timing: every row's calls under
callgrind (``valgrind --tool=callgrind``), the two trees' children side by
side, the count of each row bracketed by :data:`MARKER` and dumped after it.
A count does not move with the machine's load, so one run decides; it weighs
every instruction alike (no cache misses).  ``--rows REGEX`` keeps the rows
whose name matches (the bilevel rows take most of an hour under callgrind).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
import warnings
from collections.abc import Callable
from itertools import cycle
from pathlib import Path

import _common
import numpy as np

import stackopt as so

ROUNDS = 5
TARGET = 1.05


def cpu_per_call(fn: Callable[[], object], *, repeat: int = 5, min_time: float = 0.05
                 ) -> float:
    """The fastest of ``repeat`` batches (each >= ``min_time`` CPU s): CPU s per call."""
    clock = time.process_time
    fn()
    start = clock()
    fn()
    number = max(1, int(min_time / max(clock() - start, 1e-7)))
    best = float("inf")
    for _ in range(repeat):
        start = clock()
        for _ in range(number):
            fn()
        best = min(best, (clock() - start) / number)
    return best


def _quiet(fn: Callable[[], object]) -> Callable[[], object]:
    def run() -> object:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return fn()
    return run


#: A row's workload: the call timed, and the ``repeat`` and ``min_time`` of
#: :func:`cpu_per_call` for it.
Workload = tuple[Callable[[], object], int, float]


#: The row names of one backend in :func:`backends_rows`, after its name.
ROWS_OF_BACKEND = tuple(f", n = 8, T = {T}{bounds}" for bounds in ("", ", leader bounds")
                        for T in (20, 100))


def _row(fn: Callable[[], object], repeat: int = 5, min_time: float = 0.05) -> Workload:
    return _quiet(fn), repeat, min_time


def _every(key: str) -> bool:
    return True


#: Which rows a group builds (the others' set-up, e.g. a first solve, is skipped).
Wanted = Callable[[str], bool]


def pipeline_rows(wanted: Wanted = _every) -> dict[str, Workload]:
    from bench_lq import make_game

    out = {}
    for T in (20, 250):
        game, _, x0 = make_game(T)
        for info in ("open_loop", "feedback"):
            out[f"pipeline: lq {info}, T = {T}"] = _row(
                lambda g=game, x=x0, i=info: so.solve(g, x, info=i, backend="lq"))
    key = "pipeline: casadi warm re-solve, T = 20"
    if wanted(key):
        game, _, x0 = make_game(20)
        first = so.solve(game, x0, backend="casadi")
        out[key] = _row(lambda: so.solve(game, 0.9 * x0, backend="casadi", warm_start=first))
    return out


def backends_rows(wanted: Wanted = _every) -> dict[str, Workload]:
    import bench_backends

    out = {}
    for name in ("casadi", "qp"):
        if any(wanted(f"backends: {name} re-solve{rest}") for rest in ROWS_OF_BACKEND):
            bench_backends.warm_up([name])
        for constrained in (False, True):
            for T in (20, 100):
                key = (f"backends: {name} re-solve, n = 8, T = {T}"
                       f"{', leader bounds' if constrained else ''}")
                if not wanted(key):
                    continue
                game, belief, _, x0s = bench_backends.make_case(8, T, constrained)
                states = cycle(x0s)
                out[key] = _row(
                        lambda g=game, b=belief, s=states, n=name: so.solve(
                            g, next(s), backend=n, belief=b))
    return out


def feedback_rows(wanted: Wanted = _every) -> dict[str, Workload]:
    # the problem of the tree being timed (stackopt.problems is the installed tree's)
    sys.path.insert(0, str(Path(so.__file__).resolve().parents[1]))
    from problems import collision_unicycle as cu

    game = cu.game("A", 20)
    rng = np.random.default_rng(20)
    x0s = [cu.random_x0(rng) for _ in range(4)]
    run = _quiet(lambda: so.solve(game, x0s[0], info="feedback"))
    first = run()
    states = cycle(x0s)
    out = {"feedback: ilq cold solves, collision_unicycle T = 20": _row(
        lambda: so.solve(game, next(states), info="feedback"), repeat=3, min_time=0.5)}
    moved = x0s[0] + 1e-2
    out["feedback: ilq warm re-solve, collision_unicycle T = 20"] = _row(
        lambda: so.solve(game, moved, info="feedback", warm_start=first), repeat=3)
    return out


def followers_rows(wanted: Wanted = _every) -> dict[str, Workload]:
    from bench_followers import make_game

    out = {}
    for T in (10, 100):
        game, _, x0, _ = make_game(T)
        xs = cycle([x0 * (1.0 + 0.01 * i) for i in range(4)])
        for name in ("lq", "casadi", "qp"):
            out[f"followers: {name}, k = 2, T = {T}"] = _row(
                lambda g=game, n=name: so.solve(g, next(xs), backend=n))
    return out


def bilevel_rows(wanted: Wanted = _every) -> dict[str, Workload]:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from bilevel_problems import PROBLEMS

    backend = so.backends.get_backend("casadi")
    out = {}
    for starts in (1, 8):
        def all_problems(s: int = starts) -> None:
            for p in PROBLEMS:
                backend.clear_cache()  # type: ignore[attr-defined]
                so.solve(p.build(), starts=s)
        out[f"bilevel: {len(PROBLEMS)} problems cold, starts = {starts}"] = _row(
            all_problems, repeat=2, min_time=0.0)
    return out


#: Each group of rows by the prefix of its keys.
GROUPS = {"pipeline": pipeline_rows, "backends": backends_rows, "feedback": feedback_rows,
          "followers": followers_rows, "bilevel": bilevel_rows}
ROWS = tuple(GROUPS.values())

#: The CPython function that brackets each row's counted calls under callgrind
#: (``--toggle-collect``, and a dump after it): itertools.filterfalse's ``next``,
#: which loops over all of a row's calls at once and which none of the libraries
#: call (``map``, used inside stackopt, would toggle the count off in nested calls).
MARKER = "filterfalse_next"
#: Counted calls per row (after two uncounted ones that fill the caches); the
#: bilevel rows (seconds each) are counted once.
COUNTED = 10


def count_child(calls: int, pattern: str) -> None:
    """Under callgrind: each row's workload ``calls`` times inside one :data:`MARKER` call.

    Only the rows whose name matches the regular expression ``pattern``.
    Prints the row keys in the order of their dumps (JSON).
    """
    import itertools
    import json
    import re

    warnings.simplefilter("ignore", so.InaccurateSolutionWarning)
    keys = []
    for rows in ROWS:
        for key, (fn, _, _) in rows(lambda k: re.search(pattern, k) is not None).items():
            if not re.search(pattern, key):
                continue
            fn(), fn()
            n = 1 if key.startswith("bilevel") else calls
            list(itertools.filterfalse(lambda _: (fn(), True)[1], range(n)))
            keys.append([key, n])
            print(f"{key} counted", file=sys.stderr, flush=True)
    print(json.dumps(keys))


def instructions(src: Path, calls: int, where: Path, pattern: str) -> dict[str, float]:
    """Instructions per call of every row on the tree ``src``, counted by callgrind."""
    import json
    import subprocess

    env = dict(os.environ, PYTHONPATH=str(src), PYTHONHASHSEED="0")
    out = where / "callgrind.out"
    run = subprocess.run(
        ["valgrind", "--tool=callgrind", "--collect-atstart=no",
         f"--toggle-collect={MARKER}", f"--dump-after={MARKER}",
         f"--callgrind-out-file={out}", sys.executable, __file__, "--count", str(calls), pattern],
        check=True, capture_output=True, text=True, env=env, cwd="/")
    keys = json.loads(run.stdout.strip().splitlines()[-1])
    totals = []
    for k in range(1, len(keys) + 1):
        text = Path(f"{out}.{k}").read_text()
        totals.append(int(text.split("\nsummary: ")[1].split()[0]))
    assert not Path(f"{out}.{len(keys) + 1}").exists(), "a library called the marker"
    return {key: total / n for (key, n), total in zip(keys, totals)}


def timings() -> dict[str, float]:
    """Every row's CPU seconds per call, in this process (this tree's stackopt)."""
    warnings.simplefilter("ignore", so.InaccurateSolutionWarning)
    out: dict[str, float] = {}
    for rows in ROWS:
        for key, (fn, repeat, min_time) in rows().items():
            out[key] = cpu_per_call(fn, repeat=repeat, min_time=min_time)
        print(f"{rows.__name__} done", file=sys.stderr, flush=True)
    return out


def counted_rows(before: Path, here: Path, pattern: str) -> None:
    """Both trees' instruction counts (``--instructions``): one child per tree, every row."""
    import concurrent.futures
    import tempfile

    with tempfile.TemporaryDirectory() as tmp, concurrent.futures.ThreadPoolExecutor(2) as pool:
        dirs = [Path(tmp) / label for label in ("before", "now")]
        for d in dirs:
            d.mkdir()
        # the two trees' children run side by side (a count does not depend on the load)
        before_counts, now_counts = pool.map(instructions, (before, here), (COUNTED,) * 2,
                                             dirs, (pattern,) * 2)
    lines = ["## Before and after the one seam, in instructions "
             "(`benchmarks/bench_seam.py --instructions`)", "",
             f"Instructions per call counted by callgrind ({COUNTED} calls after two "
             "uncounted ones, each tree in its own process, the same script): unlike CPU "
             "time, the count does not move with the machine's load, so one run decides.  "
             "It weighs every instruction alike (no cache misses, no BLAS threads).  "
             f"Target: now / before <= {TARGET:.2f}.",
             f"Machine: {_common.machine()}",
             f"Measured: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}", "",
             "| workload | before (10^6 instr.) | now (10^6 instr.) | now / before |",
             "|:---|---:|---:|---:|"]
    worst = 0.0
    for key, a in now_counts.items():
        b = before_counts[key]
        worst = max(worst, a / b)
        lines.append(f"| {key} | {b / 1e6:.2f} | {a / 1e6:.2f} | {a / b:.3f} |")
        print(lines[-1], flush=True)
    lines += ["", f"- {'PASS' if worst <= TARGET else 'FAIL'}: worst now / before = "
              f"{worst:.3f} (target <= {TARGET:.2f})."]
    md = "\n".join(lines)
    _common.write_section("seam-instructions", md)
    print(md)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--before", type=Path, required=True,
                        help="a source tree of the code before the restructuring")
    parser.add_argument("--rounds", type=int, default=ROUNDS, help="interleaved rounds")
    parser.add_argument("--instructions", action="store_true",
                        help="count instructions with callgrind instead of timing")
    parser.add_argument("--rows", default="", metavar="REGEX",
                        help="with --instructions: only the rows whose name matches")
    args = parser.parse_args()
    here = Path(__file__).resolve().parents[1]
    if args.instructions:
        counted_rows(args.before, here, args.rows)
        return
    best: dict[str, dict[str, float]] = {"before": {}, "after": {}}
    ratios: dict[str, list[float]] = {}
    for k in range(args.rounds):
        # the order alternates between rounds: neither tree always runs first
        order = [("before", args.before), ("after", here)]
        if k % 2:
            order.reverse()
        times = {label: _common.timed_in_tree(__file__, src) for label, src in order}
        for key, after in times["after"].items():
            before = times["before"][key]
            ratios.setdefault(key, []).append(after / before)
            for label, value in (("before", before), ("after", after)):
                best[label][key] = min(value, best[label].get(key, float("inf")))
        print(f"round {k + 1} done", flush=True)
    lines = ["## Before and after the one seam (`benchmarks/bench_seam.py`)", "",
             "The workloads of bench_pipeline, bench_backends, bench_feedback, "
             "bench_followers and bench_bilevel, each a whole public `stackopt.solve`, on the "
             f"tree before issue 18 (`{args.before}`) and now, each tree in its own process, "
             f"for {args.rounds} rounds in alternating order.  Per row: the fastest round's "
             "CPU time per call of each tree, and the median over the rounds of the ratio "
             "now / before measured in the same round (the machine is shared: one round's "
             f"times drift by tens of percent).  Target: now / before <= {TARGET:.2f}.",
             f"Machine: {_common.machine()}",
             f"Measured: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}", "",
             "| workload | before (ms) | now (ms) | median now / before | range over rounds |",
             "|:---|---:|---:|---:|:---|"]
    worst = 0.0
    for key, after in best["after"].items():
        median = statistics.median(ratios[key])
        worst = max(worst, median)
        lines.append(f"| {key} | {best['before'][key] * 1e3:.3f} | {after * 1e3:.3f} | "
                     f"{median:.2f} | {min(ratios[key]):.2f} - {max(ratios[key]):.2f} |")
    lines += ["", f"- {'PASS' if worst <= TARGET else 'FAIL'}: worst median now / before = "
              f"{worst:.2f} (target <= {TARGET:.2f})."]
    md = "\n".join(lines)
    _common.write_section("seam", md)
    print(md)


if __name__ == "__main__" and len(sys.argv) == 4 and sys.argv[1] == "--count":
    count_child(int(sys.argv[2]), sys.argv[3])
elif __name__ == "__main__" and not _common.answer_as_child(timings):
    main()
