"""Static bilevel problems and the dynamic backend games, before and after the Bilevel layer.

1. The published static problems of ``tests/bilevel_problems.py`` (at most 10
   variables each): the median wall time of one ``stackopt.solve(problem)``
   (cold: the backend's cache cleared, so the NLP build is included) with a
   single start and with ``starts=8``, per lower-level class, and how many
   reach the best-known value.
2. The dynamic games of ``bench_backends.py`` (LQ games, n in {2, 8}, T in
   {20, 100}, with and without leader bounds): the casadi and qp backends'
   cached re-solves, timed on this tree and on the tree before the Bilevel layer
   (``--before PATH``: a source tree of commit a698957, e.g. from
   ``git archive a698957``), each in its own process, the two interleaved for
   :data:`ROUNDS` rounds and the fastest round kept (the machine is shared:
   one round's medians vary by up to 2x).  Target: no regression beyond 10 %.

Every timed call is a whole ``stackopt.solve``.  BLAS threads pinned to 1.
Run: ``python benchmarks/bench_bilevel.py --before /tmp/stackopt-a698957``
(about 3 min).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import _common
import bench_backends

import stackopt as so

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from bilevel_problems import PROBLEMS  # noqa: E402

ROUNDS = 3

REPEATS = 5


def static_rows() -> list[dict[str, Any]]:
    """Per problem: median cold solve time with 1 and 8 starts, and whether F* is reached."""
    backend = so.backends.get_backend("casadi")
    rows = []
    for p in PROBLEMS:
        row: dict[str, Any] = {"name": p.name, "kind": p.kind}
        for starts in (1, 8):
            times, res = [], None
            for _ in range(REPEATS):
                backend.clear_cache()  # type: ignore[attr-defined]
                problem = p.build()
                start = time.perf_counter()
                res = so.solve(problem, starts=starts)
                times.append(time.perf_counter() - start)
            assert res is not None
            row[f"t{starts}"] = statistics.median(times)
            row[f"hit{starts}"] = bool(res.status.ok and abs(res.leader_cost - p.best)
                                       <= 1e-3 * max(1.0, abs(p.best)))
        rows.append(row)
        print(row, flush=True)
    return rows


BACKENDS = ("casadi", "qp")


def dynamic_times() -> dict[str, float]:
    """Cached re-solves (s) of each backend on the games of bench_backends.py, in this process."""
    warnings.simplefilter("ignore", so.InaccurateSolutionWarning)
    bench_backends.warm_up(list(BACKENDS))
    out = {}
    for name in BACKENDS:
        for constrained in (False, True):
            for n in bench_backends.SIZES:
                for T in bench_backends.HORIZONS:
                    game, belief, _, x0s = bench_backends.make_case(n, T, constrained)
                    out[f"{name},{n},{T},{constrained}"] = bench_backends.resolve(
                        name, game, belief, x0s)
    return out


def dynamic_rows(before: Path) -> list[dict[str, Any]]:
    """Both trees, interleaved for ROUNDS rounds; the fastest round of each configuration."""
    here = Path(__file__).resolve().parents[1]
    best: dict[str, dict[str, float]] = {"before": {}, "after": {}}
    for _ in range(ROUNDS):
        for label, src in (("before", before), ("after", here)):
            for key, value in _common.timed_in_tree(__file__, src).items():
                best[label][key] = min(value, best[label].get(key, float("inf")))
    rows = []
    for key in best["after"]:
        name, n, T, constrained = key.split(",")
        rows.append({"backend": name, "n": int(n), "T": int(T),
                     "constrained": constrained == "True",
                     "before": best["before"][key], "after": best["after"][key]})
        print(rows[-1], flush=True)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--before", type=Path, required=True,
                        help="a source tree of the code before the Bilevel layer")
    args = parser.parse_args()
    warnings.simplefilter("ignore", so.InaccurateSolutionWarning)
    bench_backends.warm_up(["casadi"])
    static = static_rows()
    dynamic = dynamic_rows(args.before)
    lines = ["## Static bilevel problems and dynamic games (`benchmarks/bench_bilevel.py`)", "",
             f"Static: the {len(PROBLEMS)} published problems of `tests/bilevel_problems.py` "
             "(1-8 variables a level), one cold `stackopt.solve(problem)` each (the casadi "
             f"backend's cache cleared: NLP build included), median of {REPEATS}. 'reach': "
             "status ok and F within 1e-3 (relative, floor 1) of the best-known value.",
             f"Machine: {_common.machine()}",
             f"Measured: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}", "",
             "| lower level | problems | median time, 1 start (ms) | reach, 1 start | "
             "median time, starts=8 (ms) | reach, starts=8 |",
             "|:---|---:|---:|---:|---:|---:|"]
    for kind in ("LP", "QP", "NLP", "all"):
        sel = [r for r in static if kind in ("all", r["kind"])]
        lines.append(f"| {kind} | {len(sel)} | "
                     f"{statistics.median(r['t1'] for r in sel) * 1e3:.1f} | "
                     f"{sum(r['hit1'] for r in sel)}/{len(sel)} | "
                     f"{statistics.median(r['t8'] for r in sel) * 1e3:.1f} | "
                     f"{sum(r['hit8'] for r in sel)}/{len(sel)} |")
    lines += ["", "Dynamic games of `bench_backends.py`: cached re-solves (ms) of each "
              "backend, on the tree before the Bilevel layer (a698957) and now, each in its own "
              f"process, interleaved for {ROUNDS} rounds, the fastest round kept.", "",
              "| backend | n | T | leader bounds | before (ms) | now (ms) | now / before |",
              "|:---|---:|---:|:---|---:|---:|---:|"]
    for r in dynamic:
        r["ratio"] = r["after"] / r["before"]
        lines.append(f"| {r['backend']} | {r['n']} | {r['T']} | "
                     f"{'yes' if r['constrained'] else 'no'} | {r['before'] * 1e3:.2f} | "
                     f"{r['after'] * 1e3:.2f} | {r['ratio']:.2f} |")
    lines.append("")
    for name in BACKENDS:
        ratios = [r["ratio"] for r in dynamic if r["backend"] == name]
        median = statistics.median(ratios)
        lines.append(f"- {'PASS' if median <= 1.1 else 'FAIL'}: {name}, median now / before "
                     f"= {median:.2f} (target <= 1.10); worst configuration {max(ratios):.2f}.")
    md = "\n".join(lines)
    _common.write_section("bilevel", md)
    print(md)


if __name__ == "__main__" and not _common.answer_as_child(dynamic_times):
    main()
