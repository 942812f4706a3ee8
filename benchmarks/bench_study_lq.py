"""Issue 21 item 5: the paper's study (1000 runs) against a baseline tree, side by side.

Two measurements, each taken on this tree and on a baseline source tree
(``--before DIR``, e.g. ``git worktree add /tmp/mc_before f336799``) in
alternation, every sample in a fresh child process whose ``PYTHONPATH`` is the
tree (:func:`_common.timed_in_tree`):

* compute: :func:`stackopt.sweep.run_sweep` of the full default study into an
  empty folder (serial, the default chunks), its own ``seconds`` (wall) and the
  child's CPU seconds around it;
* end to end: ``python -m stackopt reproduce --out DIR --no-progress`` (what
  ``make run`` runs: imports, the sweep, runs.csv, summary, the figures), the
  wall and CPU (user + system) seconds of the whole child process.

The children's runs.csv and summary.json are compared byte for byte between
the trees.  Medians and p90 over ``--rounds`` rounds; the ratios (now / before)
are what a loaded machine still measures fairly.  Prints the rows; RESULTS.md
is left to the maintainer.

Usage: ``python benchmarks/bench_study_lq.py --before DIR [--rounds N]``.
"""

from __future__ import annotations

# isort: off
from _common import answer_as_child, machine, timed_in_tree  # first: pins BLAS threads
# isort: on

import argparse  # noqa: E402
import os  # noqa: E402
import resource  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

TARGET_COMPUTE = 0.5
TARGET_END_TO_END = 3.0


def child_timings() -> dict[str, float]:
    """In a child: the compute seconds of the full default sweep into an empty folder."""
    from stackopt.cli.reproduce import default_problem
    from stackopt.sweep import run_sweep

    problem = default_problem()
    with tempfile.TemporaryDirectory() as out:
        c0 = time.process_time()
        _, stats = run_sweep(problem.config(), out, progress=False, problem=problem)
        cpu = time.process_time() - c0
    return {"wall": float(stats["seconds"]), "cpu": cpu}


def end_to_end(src: Path, out: Path) -> tuple[float, float]:
    """Wall and CPU seconds of ``python -m stackopt reproduce --out out`` on the tree ``src``."""
    env = dict(os.environ, PYTHONPATH=str(src), MPLBACKEND="Agg")
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "stackopt", "reproduce", "--out", str(out),
                    "--no-progress"], check=True, capture_output=True, env=env, cwd="/")
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def p90(samples: list[float]) -> float:
    """The 90th percentile (nearest rank)."""
    ordered = sorted(samples)
    return ordered[min(len(ordered) - 1, round(0.9 * (len(ordered) - 1)))]


def main(argv: list[str] | None = None) -> int:
    """Run both trees in alternation; print the rows; 0 iff the outputs are byte-identical."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--before", type=Path, required=True, help="the baseline source tree")
    parser.add_argument("--rounds", type=int, default=7, help="alternating rounds")
    args = parser.parse_args(argv)
    trees = {"before": args.before.resolve(), "now": Path(__file__).resolve().parents[1]}
    samples: dict[str, dict[str, list[float]]] = {
        label: {"wall": [], "cpu": [], "end_to_end": [], "end_to_end_cpu": []}
        for label in trees}
    with tempfile.TemporaryDirectory() as tmp:
        outs = {label: Path(tmp) / label for label in trees}
        for _ in range(args.rounds):
            for label, src in trees.items():
                got = timed_in_tree(__file__, src)
                samples[label]["wall"].append(got["wall"])
                samples[label]["cpu"].append(got["cpu"])
                if outs[label].exists():
                    subprocess.run(["rm", "-rf", str(outs[label])], check=True)
                wall, cpu = end_to_end(src, outs[label])
                samples[label]["end_to_end"].append(wall)
                samples[label]["end_to_end_cpu"].append(cpu)
        same = {name: (outs["before"] / name).read_bytes() == (outs["now"] / name).read_bytes()
                for name in ("runs.csv", "summary.json")}
    print(machine())
    print(f"load average {os.getloadavg()[0]:.1f} (1 min); {args.rounds} alternating rounds")
    print("| measure | before median (p90) s | now median (p90) s | now / before | target |")
    print("|---|---|---|---|---|")
    targets = {"wall": TARGET_COMPUTE, "cpu": TARGET_COMPUTE, "end_to_end": TARGET_END_TO_END,
               "end_to_end_cpu": TARGET_END_TO_END}
    for key, what in (("wall", "compute, wall"), ("cpu", "compute, CPU"),
                      ("end_to_end", "`stackopt reproduce` end to end, wall"),
                      ("end_to_end_cpu", "`stackopt reproduce` end to end, CPU")):
        b, n = samples["before"][key], samples["now"][key]
        print(f"| {what} | {statistics.median(b):.3f} ({p90(b):.3f}) | "
              f"{statistics.median(n):.3f} ({p90(n):.3f}) | "
              f"{statistics.median(n) / statistics.median(b):.2f} | {targets[key]:g} s |")
    print(", ".join(f"{name} {'byte-identical' if ok else 'DIFFERS'}"
                    for name, ok in same.items()))
    return 0 if all(same.values()) else 1


if __name__ == "__main__":
    if not answer_as_child(child_timings):
        raise SystemExit(main())
