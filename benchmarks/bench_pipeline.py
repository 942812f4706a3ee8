"""Time ``solve()`` end to end against the bare recursions of the plan alone.

``solve()`` on an LQ game computes the leader's strategy and then runs the
shared pipeline (:mod:`stackopt.pipeline.realize`): the TRUE follower's play, the costs,
every residual and the grade.  The baseline is the bare closed form of the
strategy alone (:func:`stackopt.lq.olse.olse_controls` for OL,
:func:`stackopt.lq.fse.fse` for FB), run side by side in this one process on
the same games (n = 8, scalar controls, T in {20, 250}, BLAS on one thread).
Also the casadi backend's re-solve of a cached NLP against the closed form.
Run: ``python benchmarks/bench_pipeline.py``.
"""

from __future__ import annotations

import statistics
import warnings

import _common  # noqa: F401  (pins BLAS threads before numpy loads)
from bench_lq import N, make_game

import stackopt as so
from stackopt.lq.fse import fse
from stackopt.lq.olse import olse_controls

HORIZONS = (20, 250)


def main() -> None:
    rows = []
    for T in HORIZONS:
        game, _, x0 = make_game(T)
        for info in ("open_loop", "feedback"):
            if info == "open_loop":
                def bare() -> object:
                    return olse_controls(game, x0)
            else:
                def bare() -> object:
                    return fse(game)

            def full() -> object:
                return so.solve(game, x0, info=info, backend="lq")

            assert full().status is so.Status.OPTIMAL
            rows.append((f"lq {info}", T,
                         *_common.paired_samples(bare, full, rounds=101 if T < 100 else 31)))
    game, _, x0 = make_game(20)
    casadi = so.solve(game, x0, backend="casadi")
    assert casadi.status is so.Status.OPTIMAL

    def closed() -> object:
        return so.solve(game, x0, backend="lq")

    def resolve() -> object:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return so.solve(game, 0.9 * x0, backend="casadi", warm_start=casadi)

    rows.append(("casadi warm re-solve vs lq solve()", 20,
                 *_common.paired_samples(closed, resolve, rounds=51)))
    lines = ["## solve() end to end vs the bare closed form (bench_pipeline)", "",
             f"n = {N}, scalar controls; median CPU times of batches timed in alternation; the "
             "ratio is the pipeline's overhead (target: at most 1.3 for lq, 3 for the "
             "casadi re-solve), with the 10th to 90th percentiles of the ratios of the "
             "paired batches (the spread of one run on this shared machine).", "",
             "| what | T | baseline | solve() | ratio | p10-p90 |", "|---|---|---|---|---|---|"]
    for what, T, base_samples, full_samples in rows:
        base, full = statistics.median(base_samples), statistics.median(full_samples)
        low, *_, high = statistics.quantiles(
            [f / b for b, f in zip(base_samples, full_samples)], n=10)
        lines.append(f"| {what} | {T} | {base * 1e3:.3f} ms | {full * 1e3:.3f} ms "
                     f"| {full / base:.2f} | {low:.2f}-{high:.2f} |")
    lines += ["", f"Machine: {_common.machine()}"]
    text = "\n".join(lines)
    print(text)
    _common.write_section("bench_pipeline", text)


if __name__ == "__main__":
    main()
