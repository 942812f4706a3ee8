"""Issue 21 item 3: the unicycle study (``collision_unicycle``) against a baseline tree.

The study's default run (T = 10, both information structures, the taus 1, 2,
5, 10, the three truths and the four policies: 96 simulations) on this tree
and on a baseline source tree (``--before DIR``, e.g. ``git archive <commit> |
tar -x -C DIR``), every tree in its own child process whose ``PYTHONPATH`` is
the tree (:func:`_common.timed_in_tree`):

* compute: :func:`stackopt.study.compute_chunk` of each run in turn in one
  process (the first run pays the backends' builds), the process's CPU
  seconds per run (the machine is shared: CPU time leaves out the time other
  processes take the core), and a digest of the leader costs compared
  between the trees (the costs are the study's output);
* executors (this tree only, ``--executors``): :func:`stackopt.sweep.run_sweep`
  of ``--executor-runs`` runs into an empty folder with each executor
  (serial; local processes and a dask LocalCluster, 2 workers), the runs per
  second of wall time and a digest of each ``runs.csv`` (byte-identical
  across executors).

Target: one run within 5 s of CPU.  Prints the rows; RESULTS.md is left to the
maintainer.

Usage: ``python benchmarks/bench_study_nonlinear.py --before DIR [--runs N]
[--executors] [--executor-runs N]``.
"""

from __future__ import annotations

# isort: off
from _common import answer_as_child, machine, timed_in_tree  # first: pins BLAS threads
# isort: on

import argparse  # noqa: E402
import hashlib  # noqa: E402
import os  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

TARGET_CPU = 5.0
PROBLEM = "collision_unicycle"
EXECUTORS = ("serial", "processes", "dask")


def _digest(data: bytes) -> float:
    """The first 52 bits of the SHA-256 of ``data`` (exact as a JSON float)."""
    return float(int(hashlib.sha256(data).hexdigest()[:13], 16))


def compute_timings(runs: int) -> dict[str, float]:
    """CPU seconds of each run's chunk, and the digest of all leader costs."""
    import numpy as np

    from stackopt.cli.reproduce import study_problem
    from stackopt.study import compute_chunk

    problem = study_problem(PROBLEM)
    config = problem.config(runs=runs)
    out: dict[str, float] = {}
    costs = []
    for r in range(runs):
        start = time.process_time()
        res = compute_chunk(config, [r], problem)
        out[f"run {r}"] = time.process_time() - start
        costs.append(res.leader_cost)
    out["digest"] = _digest(np.ascontiguousarray(np.concatenate(costs)).tobytes())
    out["failed cells"] = float(np.isnan(np.concatenate(costs)).sum())
    return out


def executor_timings(runs: int) -> dict[str, float]:
    """Runs per second of wall time of a sweep on each executor; each runs.csv's digest."""
    from stackopt.cli.reproduce import study_problem, write_outputs
    from stackopt.sweep import run_sweep

    problem = study_problem(PROBLEM)
    config = problem.config(runs=runs)
    out: dict[str, float] = {}
    for executor in EXECUTORS:
        with tempfile.TemporaryDirectory() as folder:
            start = time.perf_counter()
            res, _ = run_sweep(config, folder, executor=executor, progress=False,
                               problem=problem, chunk_size=1,
                               workers=None if executor == "serial" else 2)
            out[f"{executor} runs per s"] = runs / (time.perf_counter() - start)
            write_outputs(config, res, folder, figures=False, problem=problem)
            out[f"{executor} digest"] = _digest((Path(folder) / "runs.csv").read_bytes())
    return out


def child() -> dict[str, float]:
    """In a child: the workload chosen by ``BENCH_STUDY_NL`` (module docstring)."""
    warnings.simplefilter("ignore")
    runs = int(os.environ["BENCH_STUDY_NL_RUNS"])
    if os.environ["BENCH_STUDY_NL"] == "executors":
        return executor_timings(runs)
    return compute_timings(runs)


def _in_tree(src: Path, which: str, runs: int) -> dict[str, float]:
    os.environ["BENCH_STUDY_NL"], os.environ["BENCH_STUDY_NL_RUNS"] = which, str(runs)
    return timed_in_tree(__file__, src)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--before", type=Path, required=True,
                        help="a source tree of the code before (the baseline)")
    parser.add_argument("--runs", type=int, default=2, help="runs timed per tree")
    parser.add_argument("--executors", action="store_true",
                        help="also the runs per second of each executor (this tree)")
    parser.add_argument("--executor-runs", type=int, default=8,
                        help="runs of each executor's sweep")
    args = parser.parse_args()
    here = Path(__file__).resolve().parents[1]
    times = {label: _in_tree(src, "compute", args.runs)
             for label, src in (("before", args.before), ("now", here))}
    print(f"Machine: {machine()}; load average {os.getloadavg()[0]:.1f}")
    print(f"{PROBLEM} study, T = 10, both information structures, CPU s per run "
          f"(target {TARGET_CPU:.0f} s)")
    print("| run | before | now | now / before |")
    print("|---|---|---|---|")
    b, a = times["before"], times["now"]
    for r in range(args.runs):
        k = f"run {r}"
        print(f"| {r} | {b[k]:.2f} | {a[k]:.2f} | {a[k] / b[k]:.3f} |")
    mb = statistics.median(b[f"run {r}"] for r in range(args.runs))
    ma = statistics.median(a[f"run {r}"] for r in range(args.runs))
    print(f"| median | {mb:.2f} | {ma:.2f} | {ma / mb:.3f} |")
    same = "identical" if a["digest"] == b["digest"] else "DIFFERENT"
    print(f"leader costs before / now: {same}; failed cells {b['failed cells']:.0f} / "
          f"{a['failed cells']:.0f}")
    if args.executors:
        ex = _in_tree(here, "executors", args.executor_runs)
        print(f"\nexecutors, {args.executor_runs} runs, chunks of 1 run, 2 workers")
        print("| executor | runs per s (wall) | runs.csv digest |")
        print("|---|---|---|")
        for e in EXECUTORS:
            print(f"| {e} | {ex[e + ' runs per s']:.3f} | {int(ex[e + ' digest']):013x} |")
        digests = {ex[e + " digest"] for e in EXECUTORS}
        print("runs.csv byte-identical on every executor" if len(digests) == 1 else
              "runs.csv DIFFERS between executors")


if __name__ == "__main__" and not answer_as_child(child):
    sys.exit(main())
