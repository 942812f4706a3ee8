r"""Text table, JSON and the ``stackopt search`` command."""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..games.lqgame import LQGame, QuadraticCost
from .convex import search_convex
from .core import check_info_tau, search
from .families import FiniteFamily
from .results import SearchResult

FloatArray = NDArray[np.float64]

# --------------------------------------------------------------------------
# The command line
# --------------------------------------------------------------------------

def _finite_or_null(obj: Any) -> Any:
    """NaN/inf -> None throughout, so that the output is strict JSON."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite_or_null(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_finite_or_null(v) for v in obj]
    return obj


def _problem_models(problem: Any) -> Mapping[str, QuadraticCost]:
    """The finite family of a problem: ``extras["models"]`` or {truth, alternative}."""
    models = problem.extras.get("models") if isinstance(problem.extras, Mapping) else None
    if models:
        return models if isinstance(models, Mapping) else \
            {f"model{i}": m for i, m in enumerate(models)}
    truth = problem.game.follower
    out: dict[str, QuadraticCost] = {
        "truth": truth if isinstance(truth, QuadraticCost) else truth.quadratic}
    if problem.alternative is not None:
        out["alternative"] = problem.alternative
    return out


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


def search_cli(args: Any) -> None:
    """``stackopt search PROBLEM --info ... --tau K [--family ...] [--seed S] [--json]``.

    Parameters
    ----------
    args : argparse.Namespace
        ``problem``, ``info``, ``tau``, ``family``, ``seed``, ``json`` (see
        :mod:`stackopt.cli`).  ``info`` and ``tau`` are validated before the
        progress bar starts; an invalid one raises :class:`GameError`.
    """
    from ..problems import get

    problem = get(args.problem)
    # Validate before the progress bar starts (a bar then a traceback is noise).
    check_info_tau(problem.game, args.info, args.tau)
    n_starts = 8 if isinstance(problem.game, LQGame) else 3
    family: str | FiniteFamily = args.family
    models = _problem_models(problem) if args.family == "finite" else None
    total = len(models) ** 2 if models is not None else n_starts
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm ships with the dev extra
        tqdm = None
    bar = tqdm(total=total, desc=f"search {problem.name}", unit="start" if models is None
               else "pair", file=sys.stderr, leave=False) if tqdm is not None else None
    update = bar.update if bar is not None else None
    try:
        if isinstance(problem.game, LQGame):
            res = search(problem.game, problem.x0, args.info, args.tau, family, models=models,
                         seed=args.seed, n_starts=n_starts, progress=update)
        else:
            res = search_convex(problem.game, problem.x0, args.tau, family, info=args.info,
                                models=models, seed=args.seed, progress=update)
    finally:
        if bar is not None:
            bar.close()
    if args.json:
        print(json.dumps(_finite_or_null(res.to_dict()), allow_nan=False))
    else:
        print(format_table(res))
