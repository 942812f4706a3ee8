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

3. The global backend (``backend="global"``, SCIP): on the published
   problems it accepts, its median cold time beside casadi's with 1 and 8
   starts (one process, the same problems); on open-loop LQ games with a
   box on the follower's input (n = 2, T = 5, 10, 20) its time and value
   beside casadi's; how its time grows with the number of complementarity
   pairs (the box's 2 T rows); and its proved gap against a time limit on
   the largest of them.

4. The multistart (``--multistart``, issue 21 item 4): per published
   problem, alternating, the cold solve with 1 start, with ``starts=8`` and
   with ``starts=8, workers=2`` (the starts on two spawned processes, the
   same result: checked here too); the median over the problems of the
   ratio starts=8 / 1 start (target 2.5) and the medians, in CPU time (the
   solve on workers in wall time); then the LQ games of part 3 (T = 5, 10,
   20) with 1 start and starts=8.  Printed, and with ``--record`` written to
   RESULTS.md's ``multistart`` section.

5. The multistart in instructions (``--instructions``): part 4's serial
   solves (1 start, starts=8) of every published problem, one each, in one
   process under callgrind, which counts each solve's instructions apart
   (:func:`instruction_rows`); the median over the problems of the ratio.
   Deterministic, so one round and no load in the numbers (about 10 min).

Every timed call is a whole ``stackopt.solve``.  BLAS threads pinned to 1.
Run: ``python benchmarks/bench_bilevel.py --before /tmp/stackopt-a698957``
(about 3 min), or ``--global`` for part 3 alone (about 3 min).
"""

from __future__ import annotations

import argparse
import os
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


#: Published problems outside the global backend's class (a follower row quadratic in y).
NOT_GLOBAL = ("d_1992_01",)


def global_static_rows() -> list[dict[str, Any]]:
    """Per accepted published problem: median cold times of global, casadi 1 and 8 starts."""
    rows = []
    for p in PROBLEMS:
        if p.name in NOT_GLOBAL:
            continue
        row: dict[str, Any] = {"name": p.name, "kind": p.kind}
        for label, backend, starts in (("global", "global", 1), ("c1", "casadi", 1),
                                       ("c8", "casadi", 8)):
            times, res = [], None
            for _ in range(REPEATS):
                so.backends.get_backend(backend).clear_cache()  # type: ignore[attr-defined]
                problem = p.build()
                start = time.perf_counter()
                res = so.solve(problem, backend=backend, starts=starts)
                times.append(time.perf_counter() - start)
            assert res is not None
            row[f"t_{label}"] = statistics.median(times)
            row[f"hit_{label}"] = bool(res.status.ok and abs(res.leader_cost - p.best)
                                       <= 1e-3 * max(1.0, abs(p.best)))
        rows.append(row)
        print(row, flush=True)
    return rows


def bounded_game(T: int, seed: int = 0) -> tuple[Any, Any]:
    """An open-loop LQ game (n = 2, spectral radius 1.2) with |u_follower| <= 0.3."""
    import numpy as np

    from stackopt.games.convex import ConvexGame

    rng = np.random.default_rng(seed)
    A = rng.normal(size=(2, 2))
    A *= 1.2 / max(abs(np.linalg.eigvals(A)))
    lq = so.LQGame(A=A, B_leader=rng.normal(size=(2, 1)), B_follower=rng.normal(size=(2, 1)),
                   leader=so.QuadraticCost(np.eye(2), np.eye(1)),
                   follower=so.QuadraticCost(2 * np.eye(2), np.eye(1)), horizon=T)
    game = ConvexGame.from_lq(lq, follower=dict(u_lower=[-0.3], u_upper=[0.3]))
    return game, np.array([3.0, -2.0])


def global_game_rows(horizons: tuple[int, ...]) -> list[dict[str, Any]]:
    """Per horizon: one solve each of global, casadi 1 and 8 starts (s) and their costs."""
    rows = []
    for T in horizons:
        game, x0 = bounded_game(T)
        row: dict[str, Any] = {"T": T, "pairs": 2 * T}
        for label, backend, starts in (("global", "global", 1), ("c1", "casadi", 1),
                                       ("c8", "casadi", 8)):
            so.backends.get_backend(backend).clear_cache()  # type: ignore[attr-defined]
            start = time.perf_counter()
            res = so.solve(game, x0, backend=backend, starts=starts)
            row[f"t_{label}"] = time.perf_counter() - start
            row[f"F_{label}"] = res.leader_cost
            if label == "global":
                row["bound"] = res.lower_bound
                row["nodes"] = res.stats.extra.get("nodes")
        rows.append(row)
        print(row, flush=True)
    return rows


def gap_over_time(T: int, limits: tuple[float, ...]) -> list[dict[str, Any]]:
    """The global backend on the T-stage game stopped at each time limit: its bound and gap."""
    game, x0 = bounded_game(T)
    rows = []
    for limit in limits:
        res = so.solve(game, x0, backend="global", time_limit=limit)
        extra = res.stats.extra
        rows.append({"limit": limit, "status": res.status.value, "bound": res.lower_bound,
                     "best": extra.get("incumbent_leader_cost", res.leader_cost),
                     "gap": extra.get("gap"), "nodes": extra.get("nodes")})
        print(rows[-1], flush=True)
    return rows


def global_section() -> str:
    """Part 3 of the module docstring, as a RESULTS.md section."""
    warnings.simplefilter("ignore")
    bench_backends.warm_up(["casadi"])
    static = global_static_rows()
    games = global_game_rows((5, 10, 20))
    pairs = global_game_rows((2, 4, 6, 8, 12, 16, 20, 24))
    gaps = gap_over_time(24, (0.25, 0.5, 1.0, 2.0, 4.0, 8.0))
    lines = ["## The global backend (`benchmarks/bench_bilevel.py --global`)", "",
             f"Machine: {_common.machine()}",
             f"Measured: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}", "",
             f"Published problems the global backend accepts ({len(static)} of "
             f"{len(PROBLEMS)}), cold solves, median of {REPEATS}; 'reach' as above.", "",
             "| lower level | problems | global (ms) | reach | casadi 1 start (ms) | reach | "
             "casadi starts=8 (ms) | reach | global / casadi 8 |",
             "|:---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for kind in ("LP", "QP", "NLP", "all"):
        sel = [r for r in static if kind in ("all", r["kind"])]
        if not sel:
            continue
        med = {k: statistics.median(r[f"t_{k}"] for r in sel) for k in ("global", "c1", "c8")}
        lines.append(f"| {kind} | {len(sel)} | {med['global'] * 1e3:.1f} | "
                     f"{sum(r['hit_global'] for r in sel)}/{len(sel)} | "
                     f"{med['c1'] * 1e3:.1f} | {sum(r['hit_c1'] for r in sel)}/{len(sel)} | "
                     f"{med['c8'] * 1e3:.1f} | {sum(r['hit_c8'] for r in sel)}/{len(sel)} | "
                     f"{statistics.median(r['t_global'] / r['t_c8'] for r in sel):.2f} |")
    lines += ["", "Open-loop LQ games, n = 2, |u_follower| <= 0.3 (one solve each, s):", "",
              "| T | pairs | global (s) | nodes | casadi 1 (s) | casadi 8 (s) | F global | "
              "lower bound | F casadi 8 |", "|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in games:
        lines.append(f"| {r['T']} | {r['pairs']} | {r['t_global']:.2f} | {r['nodes']} | "
                     f"{r['t_c1']:.2f} | {r['t_c8']:.2f} | {r['F_global']:.8g} | "
                     f"{r['bound']:.8g} | {r['F_c8']:.8g} |")
    lines += ["", "Time against the number of complementarity pairs (the same games, T = "
              "pairs / 2):", "", "| pairs | global (s) | nodes | global / casadi 8 |",
              "|---:|---:|---:|---:|"]
    for r in pairs:
        lines.append(f"| {r['pairs']} | {r['t_global']:.2f} | {r['nodes']} | "
                     f"{r['t_global'] / r['t_c8']:.1f} |")
    lines += ["", "The proved gap against a time limit (T = 24, 48 pairs):", "",
              "| time limit (s) | status | best plan found | lower bound | gap | nodes |",
              "|---:|:---|---:|---:|---:|---:|"]
    for r in gaps:
        gap = r["gap"] if r["gap"] is not None else float("nan")
        lines.append(f"| {r['limit']:g} | {r['status']} | {r['best']:.8g} | "
                     f"{r['bound']:.8g} | {gap:.2e} | {r['nodes']} |")
    return "\n".join(lines)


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


def multistart_rows(rounds: int) -> str:
    """Part 4: 1 start, starts=8 and starts=8 on 2 workers, per problem, as a markdown table.

    The serial solves are timed in CPU time (``time.process_time``: what other
    processes take of the shared cores is left out), the solve on workers in
    wall time (its planning runs in other processes).
    """
    backend = so.backends.get_backend("casadi")
    modes = {"1 start": {}, "starts=8": {"starts": 8}, "starts=8, workers=2": {"starts": 8,
                                                                             "workers": 2}}
    clocks = {mode: time.perf_counter if "workers" in options else time.process_time
              for mode, options in modes.items()}
    times: dict[str, dict[str, list[float]]] = {m: {p.name: [] for p in PROBLEMS} for m in modes}
    same = True
    for _ in range(rounds):
        for p in PROBLEMS:
            got = {}
            for mode, options in modes.items():
                backend.clear_cache()  # type: ignore[attr-defined]
                problem = p.build()
                clock = clocks[mode]
                start = clock()
                got[mode] = so.solve(problem, **options)
                times[mode][p.name].append(clock() - start)
            a, b = got["starts=8"], got["starts=8, workers=2"]
            same &= bool(a.leader_cost == b.leader_cost and (a.x == b.x).all()
                         and a.stats.extra["starts"] == b.stats.extra["starts"])
    med = {m: {name: statistics.median(v) for name, v in t.items()} for m, t in times.items()}
    ratios = {m: sorted(med[m][p.name] / med["1 start"][p.name] for p in PROBLEMS)
              for m in modes}
    lines = [f"Multistart, {len(PROBLEMS)} published problems, cold solves (cache cleared), "
             f"median of {rounds} alternating rounds per problem; CPU time (wall time for "
             f"workers=2); machine: {_common.machine()}; load average "
             f"{os.getloadavg()[0]:.1f}", "",
             "| solve | median time (ms) | p90 (ms) | median ratio to 1 start | "
             "ratio quartiles | target |", "|:---|---:|---:|---:|---:|---:|"]
    for mode in modes:
        values = sorted(med[mode].values())
        r = ratios[mode]
        lines.append(f"| {mode} | {statistics.median(values) * 1e3:.1f} | "
                     f"{percentile(values, 0.9) * 1e3:.1f} | {statistics.median(r):.2f} | "
                     f"{percentile(r, 0.25):.2f} - {percentile(r, 0.75):.2f} | "
                     f"{'2.5' if mode == 'starts=8' else ''} |")
    lines += ["", f"workers=2 gives the serial result on every problem: {same}", "",
              dynamic_multistart_rows(rounds)]
    return "\n".join(lines)


def percentile(values: list[float], q: float) -> float:
    """The ``q`` quantile of sorted ``values`` (the nearest rank)."""
    return values[min(len(values) - 1, round(q * (len(values) - 1)))]


#: The horizons of the dynamic games of the multistart rows (``bounded_game``).
MULTISTART_HORIZONS = (5, 10, 20)


def dynamic_multistart_rows(rounds: int) -> str:
    """Part 4 on the open-loop LQ games of part 3: 1 start and starts=8, cold, alternating."""
    backend = so.backends.get_backend("casadi")
    lines = [f"Open-loop LQ games of part 3 (n = 2, |u_follower| <= 0.3), cold solves, CPU "
             f"time, median of {rounds} alternating rounds:", "",
             "| T | 1 start (ms) | starts=8 (ms) | ratio | starts pruned | starts same plan |",
             "|---:|---:|---:|---:|---:|---:|"]
    for T in MULTISTART_HORIZONS:
        game, x0 = bounded_game(T)
        times: dict[int, list[float]] = {1: [], 8: []}
        report: dict[str, Any] = {}
        for _ in range(rounds):
            for starts in (1, 8):
                backend.clear_cache()  # type: ignore[attr-defined]
                start = time.process_time()
                res = so.solve(game, x0, backend="casadi", starts=starts)
                times[starts].append(time.process_time() - start)
                if starts == 8:
                    report = res.stats.extra["starts"]
        one, eight = (statistics.median(times[s]) for s in (1, 8))
        lines.append(f"| {T} | {one * 1e3:.1f} | {eight * 1e3:.1f} | {eight / one:.2f} | "
                     f"{len(report.get('pruned', []))} | {len(report.get('same_plan', {}))} |")
    return "\n".join(lines)


#: The flag of the process that callgrind runs (:func:`instruction_rows`).
INSTRUCTIONS_CHILD = "--instructions-child"


def mark() -> None:
    """A dump point of the callgrind run: it dumps its counts before each ``nanosleep``."""
    time.sleep(1e-4)


def instruction_child() -> None:
    """Under callgrind: each problem's 1-start and 8-start cold solves between two marks.

    Prints the solves' labels, in order, as the last line (JSON).
    """
    import json

    warnings.simplefilter("ignore")
    backend = so.backends.get_backend("casadi")
    for starts in (1, 8):  # imports and first-call costs before the first mark
        so.solve(PROBLEMS[0].build(), starts=starts)
    labels = []
    for p in PROBLEMS:
        for starts in (1, 8):
            backend.clear_cache()  # type: ignore[attr-defined]
            problem = p.build()
            mark()
            so.solve(problem, starts=starts)
            mark()
            labels.append([p.name, starts])
    print(json.dumps(labels))


def instruction_rows() -> str:
    """Part 5: the instructions of each solve (callgrind), and the median ratio.

    Callgrind dumps its counters before every ``nanosleep`` (:func:`mark`):
    dump ``k`` holds what ran since dump ``k - 1``, so the solve between the
    marks ``2i + 1`` and ``2i + 2`` is dump ``2i + 2`` (dump 1: the imports
    and the warm-up).
    """
    import json
    import re
    import subprocess
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        out = subprocess.run(
            ["valgrind", "--tool=callgrind", "--dump-before=*nanosleep*",
             f"--callgrind-out-file={tmp}/cg.out", sys.executable, __file__,
             INSTRUCTIONS_CHILD], check=True, capture_output=True, text=True).stdout
        labels = json.loads(out.strip().splitlines()[-1])
        counts = {}
        for f in Path(tmp).glob("cg.out.*"):
            found = re.search(r"^summary: (\d+)", f.read_text(errors="replace"), re.M)
            counts[int(f.suffix[1:])] = int(found.group(1)) if found else 0
    assert len(counts) == 2 * len(labels), (len(counts), len(labels))  # one dump a mark
    by: dict[str, dict[int, int]] = {}
    for i, (name, starts) in enumerate(labels):
        by.setdefault(name, {})[starts] = counts[2 * i + 2]
    ratios = sorted(v[8] / v[1] for v in by.values())
    lines = [f"Multistart in instructions (callgrind), {len(by)} published problems, one "
             f"cold solve each (cache cleared); Python {sys.version.split()[0]}", "",
             "| solve | median instructions (M) | median ratio to 1 start | ratio quartiles | "
             "target |", "|:---|---:|---:|---:|---:|",
             f"| 1 start | {statistics.median(v[1] for v in by.values()) / 1e6:.0f} | 1.00 | "
             f"1.00 - 1.00 |  |",
             f"| starts=8 | {statistics.median(v[8] for v in by.values()) / 1e6:.0f} | "
             f"{statistics.median(ratios):.2f} | {percentile(ratios, 0.25):.2f} - "
             f"{percentile(ratios, 0.75):.2f} | 2.5 |", "",
             "| problem | 1 start (M) | starts=8 (M) | ratio |", "|:---|---:|---:|---:|"]
    lines += [f"| {name} | {v[1] / 1e6:.0f} | {v[8] / 1e6:.0f} | {v[8] / v[1]:.2f} |"
              for name, v in by.items()]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--before", type=Path,
                        help="a source tree of the code before the Bilevel layer")
    parser.add_argument("--global", dest="global_only", action="store_true",
                        help="only the global backend's rows (part 3)")
    parser.add_argument("--multistart", type=int, metavar="ROUNDS", default=0,
                        help="only the multistart rows (part 4), printed, over ROUNDS rounds")
    parser.add_argument("--record", action="store_true",
                        help="with --multistart: also write its section of RESULTS.md")
    parser.add_argument("--instructions", action="store_true",
                        help="only the multistart in instructions (part 5, callgrind)")
    args = parser.parse_args()
    if args.instructions:
        print(instruction_rows())
        return
    if args.multistart:
        warnings.simplefilter("ignore", so.InaccurateSolutionWarning)
        bench_backends.warm_up(["casadi"])
        md = "\n".join(["## The multistart (`benchmarks/bench_bilevel.py --multistart`)", "",
                        f"Measured: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}", "",
                        multistart_rows(args.multistart)])
        if args.record:
            _common.write_section("multistart", md)
        print(md)
        return
    if args.global_only or args.before is None:
        if not args.global_only:
            parser.error("--before is required (or --global)")
        md = global_section()
        _common.write_section("bilevel_global", md)
        print(md)
        return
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


if __name__ == "__main__" and sys.argv[1:] == [INSTRUCTIONS_CHILD]:
    instruction_child()
elif __name__ == "__main__" and not _common.answer_as_child(dynamic_times):
    main()
