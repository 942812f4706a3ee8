"""The search's command: ``stackopt search PROBLEM --info ... --tau K``."""

from __future__ import annotations

import json
import sys
from collections.abc import Mapping
from typing import Any

from ..games.lqgame import LQGame
from ..games.quadratic import QuadraticCost
from ..search import FiniteFamily, format_table, search, search_convex
from ..search.core import check_info_tau
from ..search.report import finite_or_null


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



def search_cli(args: Any) -> None:
    """``stackopt search PROBLEM --info ... --tau K [--family ...] [--seed S] [--json]``.

    Parameters
    ----------
    args : argparse.Namespace
        ``problem``, ``info``, ``tau``, ``family``, ``seed``, ``json`` (see
        :mod:`stackopt.cli`).  ``info`` and ``tau`` are validated before the
        progress bar starts; an invalid one raises :class:`~stackopt.GameError`.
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
        print(json.dumps(finite_or_null(res.to_dict()), allow_nan=False))
    else:
        print(format_table(res))


__all__ = ["search_cli"]
