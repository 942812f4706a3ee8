r"""Text table, JSON and the ``stackopt search`` command."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..games.quadratic import QuadraticCost
from .results import SearchResult

FloatArray = NDArray[np.float64]

# --------------------------------------------------------------------------
# The command line
# --------------------------------------------------------------------------

def finite_or_null(obj: Any) -> Any:
    """NaN/inf -> None throughout, so that the output is strict JSON."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite_or_null(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [finite_or_null(v) for v in obj]
    return obj


def _fmt_matrix(a: FloatArray) -> str:
    """A matrix on ONE line: a scalar, ``diag(...)`` for a diagonal matrix, else nested lists."""
    a = np.asarray(a, dtype=float) + 0.0  # + 0.0 prints a negative zero as 0
    if a.size == 1:
        return f"{a.reshape(-1)[0]:.6g}"
    if a.ndim == 2 and a.shape[0] == a.shape[1] and np.array_equal(a, np.diag(np.diag(a))):
        return "diag(" + ", ".join(f"{v:.4g}" for v in np.diag(a)) + ")"
    rows = ("[" + ", ".join(f"{v:.4g}" for v in row) + "]" for row in np.atleast_2d(a))
    return "[" + ", ".join(rows) + "]"


def format_cost(c: QuadraticCost) -> str:
    """``Q=..., R=...`` (and ``QT=...`` when it differs from Q), on one line."""
    text = f"Q={_fmt_matrix(c.Q)}, R={_fmt_matrix(c.R)}"
    if not np.array_equal(c.Q, c.Q_terminal):
        text += f", QT={_fmt_matrix(c.Q_terminal)}"
    return text


def format_table(res: SearchResult) -> str:
    """The search outcome as a text table, one ``key  value`` row per line.

    Parameters
    ----------
    res : SearchResult
        A result of :func:`search` or :func:`search_convex`.

    Returns
    -------
    str
        The table; matrices on one line, caveats (``res.notes``) as ``note`` rows.
    """
    rows = [("true pair (b*, b*)", f"{res.true_cost:.6f}"),
            ("best pair", f"{res.best_cost:.6f}"),
            ("  J_0:tau-1 / J_tau:T", f"{res.best_segments[0]:.6f} / {res.best_segments[1]:.6f}"),
            ("  b1", format_cost(res.b1)), ("  b2", format_cost(res.b2)),
            ("improvement", f"{res.improvement:.6f} ({res.improvement_pct:.3f} %)"),
            ("pairs evaluated", str(len(res.evaluations))),
            ("parameters on a box bound", str(res.at_bounds) + (
                " (a wider box may go lower)" if res.at_bounds else "")),
            *([("gradient", f"{res.gradient} ({res.gradient_fallbacks} finite-difference "
                            f"fallbacks)")] if res.gradient else []),
            ("certificate", f"{'passed' if res.certificate.passed else 'FAILED'} "
                            f"(rel diff {res.certificate.rel_diff:.2e}, "
                            f"{res.certificate.second_path})")]
    if res.lower_bound is not None:
        rows.append(("lower bound (any OL plan)", f"{res.lower_bound.value:.6f}"))
        if res.gap_closed is not None:
            rows.append(("gap closed", f"{100 * res.gap_closed:.2f} %"))
    if res.best_known is not None:
        rows.append(("best-known gains (not a bound)", f"{res.best_known.cost:.6f}"))
    if res.markov is not None:
        rows.append(("Markov perfect (Def. 3, t=0)",
                     f"{res.markov.markov_perfect} (FSE misses by {res.markov.miss:.6g})"))
    if res.inverse is not None:
        target = res.inverse.target or "user"
        if res.inverse.uninformative:
            rows.append(("inverse construction", f"uninformative: no belief of the family "
                                                  f"reproduces {target} (relative residual "
                                                  f"{res.inverse.relative_residual:.2f})"))
        else:
            rows.append(("inverse construction residual",
                         f"{res.inverse.residual:.3e} (relative "
                         f"{res.inverse.relative_residual:.3e}; target: {target})"))
    rows += [("note", note) for note in res.notes]
    width = max(len(k) for k, _ in rows)
    head = f"search: info={res.info}, tau={res.tau}, family={res.family}"
    return "\n".join([head] + [f"{k:<{width}}  {v}" for k, v in rows])


