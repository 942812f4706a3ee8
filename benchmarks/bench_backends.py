"""Compare the backends on the same LQ games: closed form, casadi and qp (issue 3, item 7).

n in {2, 8}, T in {20, 100}, m_L = m_F = 1, spectral radius 1.02, a belief
different from the truth; each game with and without leader input bounds
(|u^L_t| <= half the largest control of the unconstrained plan, so they bind).
All backends run side by side in this one process on the same games:

- closed form (``backend="lq"``, unconstrained games only);
- casadi: build (NLP construction, reported by the backend), first solve, and
  re-solve of the cached NLP with new parameters (x0);
- qp: compile + first solve (cvxpy canonicalization of the DPP problem) and
  the cached re-solve with new parameters (x0).

Every timed call is a whole ``stackopt.solve`` (true follower response and
residuals included), each re-solve with another x0.  Cold timings are the
median of ``COLD_REPEATS`` runs after clearing the backend's cache; re-solves
are medians of batches (``_common.median_time``).  Imports and one-time
initialization are warmed up first.  RESULTS.md gets the table, the targets
and the machine.  Run: ``python benchmarks/bench_backends.py`` (about 1-2 min).
"""

from __future__ import annotations

import statistics
import time
import warnings
from collections.abc import Callable, Iterator
from itertools import cycle
from typing import Any

import _common
import numpy as np

import stackopt as so
from stackopt import ConvexGame, PlayerModel

SIZES = (2, 8)
HORIZONS = (20, 100)
RADIUS = 1.02
COLD_REPEATS = 5  # medians of 5: a 2-core machine shared with other jobs is noisy


def make_case(n: int, T: int, constrained: bool) -> tuple[Any, Any, so.LQGame, list[np.ndarray]]:
    """(game, belief, the unconstrained LQGame, initial states) for one configuration."""
    rng = np.random.default_rng(1000 * n + T)
    A = rng.standard_normal((n, n))
    A *= RADIUS / np.max(np.abs(np.linalg.eigvals(A)))

    def cost() -> so.QuadraticCost:
        M = rng.standard_normal((n, n))
        return so.QuadraticCost(M @ M.T / n + 0.1 * np.eye(n), [[1.0 + rng.random()]])

    lq_game = so.LQGame(A, rng.standard_normal((n, 1)), rng.standard_normal((n, 1)), cost(),
                        cost(), T)
    belief = cost()
    x0s = [rng.standard_normal(n) for _ in range(4)]
    if not constrained:
        return lq_game, belief, lq_game, x0s
    free = so.solve(lq_game, x0s[0], belief=belief).u_leader
    lim = 0.5 * float(np.max(np.abs(free)))
    game = ConvexGame.from_lq(lq_game, leader=dict(u_lower=[-lim], u_upper=[lim]))
    return game, PlayerModel.from_quadratic(belief, "follower"), lq_game, x0s


def cold(run: Callable[[], so.Result], clear: Callable[[], None]) -> tuple[float, so.Result]:
    """Median wall time of ``run`` right after ``clear`` (the backend's cache emptied)."""
    times, res = [], None
    for _ in range(COLD_REPEATS):
        clear()
        start = time.perf_counter()
        res = run()
        times.append(time.perf_counter() - start)
    assert res is not None
    return statistics.median(times), res


def resolve(name: str, game: Any, belief: Any, x0s: list[np.ndarray]) -> float:
    """Median time of a cached re-solve, each call with the next initial state."""
    states: Iterator[np.ndarray] = cycle(x0s)
    return _common.median_time(lambda: so.solve(game, next(states), backend=name,
                                                belief=belief))


def rel_diff(a: so.Result, b: so.Result) -> float:
    return float(np.max(np.abs(a.u_leader - b.u_leader)) / np.max(np.abs(b.u_leader)))


def warm_up(names: list[str]) -> None:
    """Import and initialize every backend once (not part of any timing)."""
    game, belief, _, x0s = make_case(2, 5, True)
    for name in names:
        so.solve(game, x0s[0], backend=name, belief=belief)


def main() -> None:
    available = so.available_backends()
    names = [b for b in ("casadi", "qp") if b in available]
    missing = [b for b in ("casadi", "qp") if b not in available]
    warnings.simplefilter("error", RuntimeWarning)  # a failed solve must not pass as a timing
    warm_up(names)
    backends = {name: so.backends.get_backend(name) for name in names}
    qp_module = None
    if "qp" in names:
        from stackopt.backends.qp import backend as qp_module
    rows: list[dict[str, Any]] = []
    for constrained in (False, True):
        for n in SIZES:
            for T in HORIZONS:
                game, belief, lq_game, x0s = make_case(n, T, constrained)
                row: dict[str, Any] = {"n": n, "T": T, "constrained": constrained}
                results: dict[str, so.Result] = {}
                if not constrained:
                    states = cycle(x0s)
                    row["lq"] = _common.median_time(
                        lambda: so.solve(lq_game, next(states), belief=belief))
                    results["lq"] = so.solve(lq_game, x0s[0], belief=belief)
                if "casadi" in names:
                    cas = backends["casadi"]
                    row["casadi_cold"], first = cold(
                        lambda: so.solve(game, x0s[0], backend="casadi", belief=belief),
                        cas.clear_cache)  # type: ignore[attr-defined]
                    row["casadi_build"] = float(first.stats.extra["build_time"])
                    row["casadi_first"] = row["casadi_cold"] - row["casadi_build"]
                    row["casadi_resolve"] = resolve("casadi", game, belief, x0s)
                    results["casadi"] = first
                if qp_module is not None:
                    row["qp_cold"], first = cold(
                        lambda: so.solve(game, x0s[0], backend="qp", belief=belief),
                        qp_module.clear_cache)
                    row["qp_resolve"] = resolve("qp", game, belief, x0s)
                    results["qp"] = first
                ref = results.get("lq") or results.get("qp")
                row["diff"] = max((rel_diff(r, ref) for k, r in results.items()
                                   if ref is not None and r is not ref), default=float("nan"))
                rows.append(row)
                print(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                               for k, v in row.items()), flush=True)
    write(rows, names, missing)


def ms(row: dict[str, Any], key: str) -> str:
    return f"{row[key] * 1e3:.2f}" if key in row else "n/a"


def ratio(row: dict[str, Any], num: str, den: str, fmt: str = "{:.2f}") -> str:
    return fmt.format(row[num] / row[den]) if num in row and den in row else "n/a"


def write(rows: list[dict[str, Any]], names: list[str], missing: list[str]) -> None:
    checks: list[tuple[str, bool]] = []
    if "casadi" in names:
        for row in rows:
            if row["T"] == 20 and not row["constrained"]:
                r = row["casadi_resolve"] / row["lq"]
                checks.append((f"casadi re-solve at T = 20, n = {row['n']}: {r:.1f}x the closed "
                               f"form (target <= 20x)", r <= 20))
        for constrained in (False, True):
            for n in SIZES:
                sel = [r for r in rows if r["n"] == n and r["constrained"] == constrained]
                exp = _common.fitted_exponent([r["T"] for r in sel],
                                              [r["casadi_resolve"] for r in sel])
                label = "bounds" if constrained else "no constraints"
                checks.append((f"casadi re-solve exponent in T (20 -> 100), n = {n}, {label}: "
                               f"{exp:.2f} (target <= 1, i.e. at most linear; 1.1 allowed for "
                               f"timing noise)", exp <= 1.1))
    if "qp" in names:
        for row in rows:
            r = row["qp_resolve"] / row["qp_cold"]
            label = "bounds" if row["constrained"] else "no constraints"
            checks.append((f"qp cached re-solve / compile+first solve, n = {row['n']}, "
                           f"T = {row['T']}, {label}: {r:.2f} (target <= 0.33)", r <= 1 / 3))
    table = ["| n | T | leader bounds | closed form (ms) | casadi build (ms) | casadi first "
             "solve (ms) | casadi re-solve (ms) | casadi re-solve / closed | qp compile + "
             "first solve (ms) | qp cached re-solve (ms) | qp re-solve / compile | max rel. "
             "diff. u_leader |",
             "|---:|---:|:---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for row in rows:
        table.append(
            f"| {row['n']} | {row['T']} | {'yes' if row['constrained'] else 'no'} | "
            f"{ms(row, 'lq')} | {ms(row, 'casadi_build')} | {ms(row, 'casadi_first')} | "
            f"{ms(row, 'casadi_resolve')} | {ratio(row, 'casadi_resolve', 'lq', '{:.1f}x')} | "
            f"{ms(row, 'qp_cold')} | {ms(row, 'qp_resolve')} | "
            f"{ratio(row, 'qp_resolve', 'qp_cold')} | {row['diff']:.1e} |")
    notes = [f"Not run: {', '.join(missing)} (not installed); re-run when it is."] if missing \
        else []
    md = "\n".join([
        "## Backends on the same LQ games (`benchmarks/bench_backends.py`)",
        "",
        f"m_L = m_F = 1, spectral radius {RADIUS}, belief != truth; 'leader bounds': "
        "|u^L_t| <= half the free plan's largest control (binding). Every time is a whole "
        "`stackopt.solve` (true follower response and residuals included); re-solves use a "
        "new x0 each call. Cold times (casadi build + first solve, qp compile + first solve) "
        f"are medians of {COLD_REPEATS} runs after clearing the cache; re-solves are medians "
        "of batches. Max rel. diff.: u_leader of casadi and qp against the closed form "
        "(unconstrained) or against qp (bounds). BLAS threads pinned to 1.",
        f"Machine: {_common.machine()}",
        f"Measured: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}",
        *notes,
        "",
        *table,
        "",
        *[f"- {'PASS' if ok else 'FAIL'}: {text}" for text, ok in checks],
    ])
    _common.write_section("backends", md)
    print(md)


if __name__ == "__main__":
    main()
