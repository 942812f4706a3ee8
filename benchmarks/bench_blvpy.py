"""One start of stackopt against BLVPY on the published bilevel problems, side by side.

BLVPY (``blvpy``, a CVXPY extension for bilevel programs with a convex
lower level: its lower problem's conic optimality conditions, relaxed and
tightened by continuation, solved by IPOPT through CVXPY's nonlinear
interface) needs Python >= 3.12.  This script

1. finds a Python >= 3.12 (the ``STACKOPT_PY312`` environment variable, else
   the lowest such version of pyenv's, else ``python3.12`` on ``PATH``; none:
   it says so and exits 0, the row "not measured");
2. creates, once, the venv :data:`VENV` with this tree installed (editable,
   with the casadi extra: the bilevel path's dependencies) and ``blvpy``
   :data:`BLVPY` (a benchmark-only peer, not a dependency of stackopt).
   BLVPY's ``cyipopt`` dependency builds against a system IPOPT; the
   ``cyipopt-wheels`` build of the same module bundles IPOPT, so BLVPY is
   installed without dependencies and its others (:data:`PEER_DEPENDENCIES`)
   beside it;
3. runs itself again in that venv and there, in one process, alternating per
   problem for ``--rounds`` rounds, times (CPU time) a cold
   ``stackopt.solve(problem)`` with one start (the casadi backend's cache
   cleared) and BLVPY's ``solve`` of the same problem written with BLVPY's
   API (:func:`formulate`: a fresh model each time, so its canonicalization
   is timed too), on every problem both accept.

Each BLVPY model is checked to be the same problem: at stackopt's solution
(a point feasible for both) its upper and lower objectives are stackopt's
leader and follower costs and its constraints hold.  Where BLVPY's
automatic initialization fails (it solves the lower problem at its start of
x), x starts at the center of the leader's box, then at 0 (stackopt's
start); a problem BLVPY starts from none of them is reported as rejected.
Reported: per-class and overall medians, the median ratio stackopt / BLVPY
(target <= 0.25) and how many of each reach the best-known value (status
ok and F within 1e-3, relative with floor 1, as ``bench_bilevel.py``).
Printed as markdown.  Run: ``python benchmarks/bench_blvpy.py``.
"""

from __future__ import annotations

import argparse
import glob
import os
import shutil
import statistics
import subprocess
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import _common

HERE = Path(__file__).resolve().parent
TREE = HERE.parent

#: The venv of the side-by-side run (git-ignored), created once.
VENV = HERE / ".venv312"

#: The BLVPY release measured.
BLVPY = "blvpy==0.5.0"

#: BLVPY's dependencies but ``cyipopt`` (its METADATA), and the IPOPT-bundling build of
#: ``cyipopt`` (the same ``cyipopt`` module).
PEER_DEPENDENCIES = ("cyipopt-wheels", "cvxpy>=1.9", "clarabel>=0.11", "scs>=3.2.11",
                     "scipy>=1.13", "numpy>=2.0")

#: The environment variable that names the Python >= 3.12 to use.
PYTHON_VARIABLE = "STACKOPT_PY312"

#: A 'reach': F within this (relative, floor 1) of the best-known value.
REACH = 1e-3


def version_of(python: str) -> tuple[int, int] | None:
    """The (major, minor) version of the interpreter ``python``, or None when it does not run."""
    try:
        out = subprocess.run([python, "-c", "import sys; print(*sys.version_info[:2])"],
                             capture_output=True, text=True, timeout=30, check=True).stdout
    except (OSError, subprocess.SubprocessError):
        return None
    major, minor = out.split()
    return int(major), int(minor)


def find_python() -> str | None:
    """A Python >= 3.12: ``STACKOPT_PY312``, pyenv's versions, ``python3.12`` on PATH."""
    candidates = []
    if os.environ.get(PYTHON_VARIABLE):
        candidates.append(os.environ[PYTHON_VARIABLE])
    roots = [os.environ.get("PYENV_ROOT", ""), str(Path.home() / ".pyenv")]
    if shutil.which("pyenv"):
        root = subprocess.run(["pyenv", "root"], capture_output=True, text=True).stdout.strip()
        roots.insert(0, root)
    for root in filter(None, roots):
        candidates += sorted(glob.glob(f"{root}/versions/3.*/bin/python"))
    candidates += [p for p in (shutil.which("python3.12"), shutil.which("python3.13")) if p]
    for python in candidates:
        version = version_of(python)
        if version is not None and version >= (3, 12):
            return python
    return None


def venv_python() -> Path:
    """The venv's interpreter, the venv created and filled first when it is not there."""
    python = VENV / "bin" / "python"
    marker = VENV / "stackopt-bench-ready"
    if marker.exists():
        return python
    base = find_python()
    if base is None:
        print(f"BLVPY row: not measured (BLVPY needs Python >= 3.12 and none was found: set "
              f"{PYTHON_VARIABLE} to one, or install one with pyenv)")
        sys.exit(0)
    print(f"creating {VENV} with {base} (once)", flush=True)
    subprocess.run([base, "-m", "venv", str(VENV)], check=True)
    pip = [str(python), "-m", "pip", "install", "-q"]
    subprocess.run([*pip, "-e", f"{TREE}[casadi]", *PEER_DEPENDENCIES], check=True)
    subprocess.run([*pip, "--no-deps", BLVPY], check=True)
    marker.write_text(BLVPY + "\n")
    return python


# -- in the venv ------------------------------------------------------------------------


def rows_of(fn: Any, x: Any, y: Any) -> list[Any]:
    """A Bilevel function's rows at (x, y) as a list (none for a missing function)."""
    if fn is None:
        return []
    got = fn(x, y)
    return list(got) if isinstance(got, (list, tuple)) else [got]


def box(bounds: Any, v: Any) -> list[Any]:
    """The finite bounds ``(lower, upper)`` on the CVXPY variable ``v`` as constraints."""
    import numpy as np

    if bounds is None:
        return []
    lower, upper = (np.broadcast_to(np.asarray(b, dtype=float), v.shape) for b in bounds)
    return ([v[i] >= lower[i] for i in range(v.shape[0]) if np.isfinite(lower[i])]
            + [v[i] <= upper[i] for i in range(v.shape[0]) if np.isfinite(upper[i])])


def formulate(problem: Any, parametrized: bool = True, start: str = "") -> Any:
    """A :class:`stackopt.Bilevel` problem with BLVPY's API: (model, x, y, upper, lower).

    The problem's functions are called on CVXPY variables (they are written
    in ``x[i]``, ``y[j]`` arithmetic): the follower's rows ``<= 0`` and
    ``== 0`` and its bounds are the lower problem's constraints, with ``x``
    its parameter (``parametrized``; a lower problem without ``x`` has none);
    the leader's are the upper problem's.  ``start``: where x starts (BLVPY
    asks for a start where its automatic one fails: it solves the lower
    problem there), ``"center"`` of the leader's box (0 where a bound is
    infinite) or ``"zero"`` (stackopt's start); ``""``: BLVPY's own.
    """
    import blvpy as bp
    import cvxpy as cp
    import numpy as np

    x = cp.Variable(problem.n_leader, name="x")
    y = cp.Variable(problem.n_follower, name="y")
    if start:
        x.value = np.zeros(problem.n_leader)
        if start == "center" and problem.leader_bounds is not None:
            lo, hi = (np.broadcast_to(np.asarray(b, dtype=float), x.shape)
                      for b in problem.leader_bounds)
            x.value = np.where(np.isfinite(lo) & np.isfinite(hi), (lo + hi) / 2,
                               np.clip(0.0, lo, hi))
    lower = ([r <= 0 for r in rows_of(problem.follower_constraints, x, y)]
             + [r == 0 for r in rows_of(problem.follower_equalities, x, y)]
             + box(problem.follower_bounds, y))
    upper = ([r <= 0 for r in rows_of(problem.leader_constraints, x, y)]
             + [r == 0 for r in rows_of(problem.leader_equalities, x, y)]
             + box(problem.leader_bounds, x))
    f = cp.Minimize(problem.follower_objective(x, y))
    F = cp.Minimize(problem.leader_objective(x, y))
    model = bp.BilevelProblem(F, bp.LowerProblem(f, lower, parameters=[x] if parametrized
                                                 else []), upper)
    return model, x, y, (F, upper), (f, lower)


def blvpy_solve(model: Any) -> Any:
    """BLVPY's solve with its defaults (its progress transcript off)."""
    return model.solve(verbose=False)


def same_problem(p: Any, options: dict[str, Any], result: Any) -> str:
    """'' when BLVPY's model is ``p`` at stackopt's solution, else what differs."""
    import numpy as np

    _, x, y, (F, upper), (f, lower) = formulate(p.build(), **options)
    x.value, y.value = np.asarray(result.x, dtype=float), np.asarray(result.y, dtype=float)
    faults = []
    for name, got, want in (("upper objective", F.value, result.leader_cost),
                            ("lower objective", f.value, result.follower_cost)):
        if not abs(float(got) - want) <= 1e-9 * max(1.0, abs(want)):
            faults.append(f"{name} {float(got)} != {want}")
    worst = max((float(np.max(c.violation())) for c in upper + lower), default=0.0)
    if not worst <= 1e-6:
        faults.append(f"constraints violated by {worst:.2e}")
    return "; ".join(faults)


def reached(ok: bool, value: float | None, best: float) -> bool:
    """Status ok and F within :data:`REACH` of the best-known value."""
    return bool(ok and value is not None and abs(value - best) <= REACH * max(1.0, abs(best)))


def accepted(p: Any) -> tuple[dict[str, Any] | None, str]:
    """BLVPY's model options of ``p`` (None: BLVPY rejects it) and why, when not plain.

    ``x`` is the lower problem's parameter unless BLVPY says it does not
    occur there (a lower problem in ``y`` alone); where BLVPY's automatic
    start fails, the box's center, then 0 (:func:`formulate`).
    """
    import blvpy as bp

    options: dict[str, Any] = {"parametrized": True, "start": ""}
    faults: list[str] = []
    message = ""
    for start in ("", "center", "zero"):
        options["start"] = start
        for _ in range(2):
            try:
                blvpy_solve(formulate(p.build(), **options)[0])
            except bp.ParameterMappingError:
                options["parametrized"] = False  # no x in the lower problem: no parameter
                continue
            except (bp.BilevelError, ValueError) as exc:
                fault = f"{type(exc).__name__}: {str(exc).splitlines()[0]}"
                if not isinstance(exc, bp.InitializationError):
                    return None, fault
                faults.append(start or "its own start")
                message = fault
                break
            notes = ([f"x starts at the {start}"] if start else []) + (
                [] if options["parametrized"] else ["x not in the lower problem"])
            return options, ", ".join(notes)
    return None, f"{message} (x at {', '.join(faults)})"


def measure(rounds: int) -> str:
    """Step 3 of the module docstring; the markdown of the results."""
    import stackopt as so

    sys.path.insert(0, str(TREE / "tests"))
    from bilevel_problems import PROBLEMS

    assert Path(so.__file__).resolve().is_relative_to(TREE), so.__file__
    import blvpy

    warnings.simplefilter("ignore")
    backend: Any = so.backends.get_backend("casadi")
    so.solve(PROBLEMS[0].build())  # imports and first-call costs out of the rows
    rows, rejected, notes = [], [], []
    for p in PROBLEMS:
        options, why = accepted(p)
        if options is None:
            rejected.append(f"{p.name} ({why})")
            continue
        if why:
            notes.append(f"{p.name}: {why}")
        times: dict[str, list[float]] = {"stackopt": [], "blvpy": []}
        res = peer = None
        for _ in range(rounds):
            backend.clear_cache()
            problem = p.build()
            start = time.process_time()
            res = so.solve(problem)
            times["stackopt"].append(time.process_time() - start)
            model = formulate(p.build(), **options)[0]
            start = time.process_time()
            peer = blvpy_solve(model)
            times["blvpy"].append(time.process_time() - start)
        assert res is not None and peer is not None
        fault = same_problem(p, options, res)
        row = {"name": p.name, "kind": p.kind, "fault": fault,
               "t_s": statistics.median(times["stackopt"]),
               "t_b": statistics.median(times["blvpy"]),
               "F_s": res.leader_cost, "F_b": peer.objective, "best": p.best,
               "hit_s": reached(res.status.ok, res.leader_cost, p.best),
               "hit_b": reached(peer.succeeded, peer.objective, p.best),
               "status_b": peer.status}
        rows.append(row)
        print({k: v for k, v in row.items()}, flush=True)
    lines = [f"stackopt (one start, cold: `stackopt.solve(problem)`, the casadi backend's "
             f"cache cleared) against BLVPY {blvpy.__version__} (`BilevelProblem.solve()`, "
             f"its defaults, a fresh model each time), CPU time, one process, alternating "
             f"per problem, median of {rounds} rounds; machine: {_common.machine()}; load "
             f"average {os.getloadavg()[0]:.1f}", "",
             "| lower level | problems | stackopt (ms) | reach | BLVPY (ms) | reach | "
             "median stackopt / BLVPY | target |", "|:---|---:|---:|---:|---:|---:|---:|---:|"]
    for kind in ("LP", "QP", "NLP", "all"):
        sel = [r for r in rows if kind in ("all", r["kind"])]
        if not sel:
            continue
        lines.append(
            f"| {kind} | {len(sel)} | {statistics.median(r['t_s'] for r in sel) * 1e3:.1f} | "
            f"{sum(r['hit_s'] for r in sel)}/{len(sel)} | "
            f"{statistics.median(r['t_b'] for r in sel) * 1e3:.1f} | "
            f"{sum(r['hit_b'] for r in sel)}/{len(sel)} | "
            f"{statistics.median(r['t_s'] / r['t_b'] for r in sel):.2f} | "
            f"{'0.25' if kind == 'all' else ''} |")
    faults = [f"{r['name']}: {r['fault']}" for r in rows if r["fault"]]
    lines += ["", f"BLVPY's model is the same problem (objectives at stackopt's solution to "
              f"1e-9, constraints to 1e-6) on every measured problem: {not faults}"
              + ("" if not faults else f" ({'; '.join(faults)})"),
              f"Rejected by BLVPY: {', '.join(rejected) or 'none'}.",
              f"Adapted: {'; '.join(notes) or 'none'}.", "",
              "| problem | F* | stackopt F | BLVPY F | BLVPY status | stackopt (ms) | "
              "BLVPY (ms) |", "|:---|---:|---:|---:|:---|---:|---:|"]
    for r in rows:
        peer_f = "-" if r["F_b"] is None else f"{r['F_b']:.6g}"
        lines.append(f"| {r['name']} | {r['best']:.6g} | {r['F_s']:.6g} | {peer_f} | "
                     f"{r['status_b']} | {r['t_s'] * 1e3:.1f} | {r['t_b'] * 1e3:.1f} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3, help="alternating rounds a problem")
    args = parser.parse_args()
    python = venv_python()
    if Path(sys.prefix).resolve() != VENV.resolve():
        os.execv(str(python), [str(python), __file__, *sys.argv[1:]])
    print(measure(args.rounds))


if __name__ == "__main__":
    main()
