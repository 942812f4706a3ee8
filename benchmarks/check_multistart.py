"""The multistart's chosen plans against those of a tree before it stopped starts (issue 21).

On the published problems of ``tests/bilevel_problems.py``, ``stackopt.solve(problem,
starts=8)`` on this tree and on a source tree ``--before PATH`` (e.g.
``git archive fa906c4 | tar -x -C /tmp/before``; the before tree in a child
process): the selected plan's status must be the same, its leader cost and
its play (x, y) the same to 1e-7 relative (:data:`REL`).  The per-start
report may differ (stopped starts report ``pruned`` or ``same_plan``).
Prints one line per problem and exits 1 on a mismatch.

Run: ``python benchmarks/check_multistart.py --before /tmp/before`` (about 20 s).
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path
from typing import Any

import _common
import numpy as np

import stackopt as so

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from bilevel_problems import PROBLEMS  # noqa: E402

#: The agreement asked of the chosen plans: relative to max(1, |before|).
REL = 1e-7


def chosen_plans() -> dict[str, Any]:
    """Per problem: the status, leader cost and play of the starts=8 solve, in this process."""
    warnings.simplefilter("ignore")
    backend = so.backends.get_backend("casadi")
    out = {}
    for p in PROBLEMS:
        backend.clear_cache()  # type: ignore[attr-defined]
        res = so.solve(p.build(), starts=8)
        out[p.name] = [res.status.value, float(res.leader_cost),
                       np.concatenate([np.ravel(res.x), np.ravel(res.y)]).tolist()]
    return out


def close(a: Any, b: Any) -> bool:
    """``a`` within :data:`REL` of ``b``, relative to max(1, max |b|)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    scale = max(1.0, float(np.max(np.abs(b), initial=0.0)))
    return a.shape == b.shape and bool(np.max(np.abs(a - b), initial=0.0) <= REL * scale)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--before", type=Path, required=True,
                        help="a source tree of the code before the change")
    args = parser.parse_args()
    before = _common.timed_in_tree(__file__, args.before.resolve())
    after = chosen_plans()
    bad = []
    for name, (status, cost, play) in after.items():
        s0, c0, p0 = before[name]
        ok = status == s0 and close(cost, c0) and close(play, p0)
        bad += [] if ok else [name]
        print(f"{name:14s} {'same' if ok else 'DIFFERENT':9s} status {status} ({s0}), "
              f"F = {cost:.12g} ({c0:.12g})")
    print(f"{len(after) - len(bad)} of {len(after)} problems: the same status, leader cost "
          f"and play to {REL:g} relative" + (f"; different: {bad}" if bad else ""))
    sys.exit(1 if bad else 0)


if __name__ == "__main__" and not _common.answer_as_child(chosen_plans):
    main()
