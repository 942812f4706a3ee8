"""Shared benchmark plumbing: thread pinning, timing, machine facts, RESULTS.md sections.

Each benchmark script owns one section of ``benchmarks/RESULTS.md``, delimited
by ``<!-- BEGIN name -->`` / ``<!-- END name -->``, and rewrites only that.
Import this module FIRST in a script: it pins BLAS threads to 1 before numpy
loads (timings of small dense algebra are dominated by thread overhead else).
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import platform  # noqa: E402
import re  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

RESULTS = Path(__file__).with_name("RESULTS.md")


def median_time(fn: Callable[[], object], *, repeat: int = 7, min_time: float = 0.05,
                clock: Callable[[], float] = time.perf_counter) -> float:
    """Median seconds per call of ``fn`` over ``repeat`` batches of >= ``min_time`` s each.

    ``clock``: wall time by default; ``time.process_time`` for CPU time (a shared machine).
    """
    fn()  # warm-up: imports, caches
    start = clock()
    fn()
    once = max(clock() - start, 1e-7)
    number = max(1, int(min_time / once))
    samples = []
    for _ in range(repeat):
        start = clock()
        for _ in range(number):
            fn()
        samples.append((clock() - start) / number)
    return statistics.median(samples)


def paired_samples(first: Callable[[], object], second: Callable[[], object], *,
                   rounds: int = 201, min_time: float = 0.01) -> tuple[list[float], list[float]]:
    """CPU seconds per call of two functions timed in alternation, one sample per round.

    Each round times a batch of ``first`` then a batch of ``second`` (batches of
    at least ``min_time`` s), so a load change on a shared machine hits both
    alike; the process's CPU time (not wall time) leaves out the time other
    processes take the core away.
    """
    clock = time.process_time
    first(), second()
    start = clock()
    for _ in range(10):
        first()
    number = max(1, int(10 * min_time / max(clock() - start, 1e-7)))
    a, b = [], []
    for _ in range(rounds):
        for fn, out in ((first, a), (second, b)):
            start = clock()
            for _ in range(number):
                fn()
            out.append((clock() - start) / number)
    return a, b


def paired_times(first: Callable[[], object], second: Callable[[], object], *,
                 rounds: int = 201, min_time: float = 0.01) -> tuple[float, float]:
    """Median CPU seconds per call of two functions timed in alternation (robust ratios).

    The medians of :func:`paired_samples`.
    """
    a, b = paired_samples(first, second, rounds=rounds, min_time=min_time)
    return statistics.median(a), statistics.median(b)


def fitted_exponent(sizes: list[int], times: list[float]) -> float:
    """Least-squares slope of log(time) against log(size)."""
    slope, _ = np.polyfit(np.log(sizes), np.log(times), 1)
    return float(slope)


def machine() -> str:
    """One line of machine facts for the record."""
    try:
        from threadpoolctl import threadpool_info

        blas = ", ".join(f"{i.get('internal_api')} {i.get('version')} x{i.get('num_threads')}"
                         for i in threadpool_info())
    except ImportError:
        blas = "threadpoolctl not installed"
    return (f"{platform.node()} | {platform.machine()} | {os.cpu_count()} cores | "
            f"Python {platform.python_version()} | numpy {np.__version__} | BLAS: {blas}")


def write_section(name: str, markdown: str) -> None:
    """Replace (or append) this benchmark's section of RESULTS.md."""
    text = RESULTS.read_text() if RESULTS.exists() else "# Benchmark results\n"
    block = f"<!-- BEGIN {name} -->\n{markdown.strip()}\n<!-- END {name} -->"
    pattern = re.compile(rf"<!-- BEGIN {re.escape(name)} -->.*?<!-- END {re.escape(name)} -->",
                         re.S)
    text = pattern.sub(lambda _: block, text) if pattern.search(text) else \
        text.rstrip() + "\n\n" + block + "\n"
    RESULTS.write_text(text)


#: The command-line flag of a benchmark's child process (:func:`timed_in_tree`).
CHILD_FLAG = "--child"


def timed_in_tree(script: str, src: Path) -> dict[str, float]:
    """Run ``script`` as a child on the stackopt package under ``src``; its timings.

    ``PYTHONPATH`` puts the tree's package ahead of the installed one, so two
    trees (the code before a change and after it) are timed with the same
    script; the child answers with :func:`answer_as_child`.
    """
    import json
    import subprocess
    import sys

    env = dict(os.environ, PYTHONPATH=str(src))
    out = subprocess.run([sys.executable, script, CHILD_FLAG, str(src)], check=True,
                         capture_output=True, text=True, env=env, cwd="/").stdout
    return dict(json.loads(out.strip().splitlines()[-1]))


def answer_as_child(timings: Callable[[], dict[str, float]]) -> bool:
    """In a child of :func:`timed_in_tree`: print ``timings()`` as JSON and return True."""
    import json
    import sys

    if len(sys.argv) != 3 or sys.argv[1] != CHILD_FLAG:
        return False
    import stackopt

    # the tree's package, not the installed one, is the one timed
    tree = Path(sys.argv[2]).resolve()
    assert Path(stackopt.__file__).resolve().is_relative_to(tree)
    result = timings()
    # ... and no module of another tree was mixed in (a workload importing a module the
    # tree does not have would otherwise get the installed package's)
    mixed = sorted(name for name, mod in list(sys.modules.items())
                   if name.startswith("stackopt.") and getattr(mod, "__file__", None)
                   and not name.startswith("stackopt.problems")
                   and not Path(mod.__file__).resolve().is_relative_to(tree))
    assert not mixed, f"modules from outside {tree}: {mixed}"
    print(json.dumps(result))
    return True
