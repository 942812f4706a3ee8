"""The study's command: ``stackopt reproduce`` and its Python face :func:`reproduce`.

It resolves a study problem by name among the example problems
(``stackopt.problems``; the paper's Sec. V game by default), runs the sweep
(:func:`stackopt.sweep.run_sweep`: chunked, resumable, on any executor) and
writes the outputs: ``runs.csv``, ``problem.json``, ``summary.json``, the
figures (``fig*.png``, :mod:`stackopt.plotting`) and ``report.md``.  It lives
with the command line because it is the one part of the library that imports
an example problem and the figures.
"""

from __future__ import annotations

import argparse
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .. import metrics
from ..exceptions import GameError, StackoptError, did_you_mean
from ..executors import AnyProblem, Kernel, check_executor
from ..montecarlo import POLICIES, TRUTHS, ChunkResult, StudyConfig, StudyProblem
from ..sweep import log, run_sweep, runs_csv, sync_folder, write_text


def default_problem() -> StudyProblem:
    """The paper's Sec. V game.

    Returns
    -------
    StudyProblem
        ``stackopt.problems.collision_avoidance.study_problem()``.
    """
    from ..problems.collision_avoidance import study_problem

    return study_problem()



def write_outputs(config: StudyConfig, res: ChunkResult, out: str | os.PathLike[str],
                  *, figures: bool = True, problem: AnyProblem | None = None) -> dict[str, Any]:
    """Write runs.csv, problem.json, summary.json, the figures and report.md.

    Parameters
    ----------
    config : StudyConfig
    res : ChunkResult
        Every run, in run order.
    out : path
        The output folder.
    figures : bool
        Draw the PNGs (needs matplotlib).
    problem : StudyProblem or GeneralStudyProblem, optional
        For problem.json and the information structures; default :func:`default_problem`.

    Returns
    -------
    dict
        The content of summary.json.
    """
    problem = default_problem() if problem is None else problem
    path = Path(out)
    axes: dict[str, Any] = {"infos": problem.infos, "taus": config.taus, "truths": TRUTHS,
                            "policies": POLICIES}
    # A general game's failed cells are NaN (stackopt.study.compute_chunk): the metrics
    # compare the policies of a run with each other, so a run with any failed cell is
    # left out whole, and the summary says which (the LQ study never has one).
    complete = np.all(np.isfinite(res.leader_cost.reshape(len(res.run), -1)), axis=1)
    if not np.any(complete):
        raise StackoptError(f"every run of the sweep in {str(path)!r} has a failed "
                            f"simulation (NaN cost in runs.csv): no summary to write")
    costs = res.leader_cost[complete]
    summary = metrics.summarize(costs, **axes)
    claims = metrics.check_claims(costs, **axes)
    failed = res.leader_cost.size - int(np.isfinite(res.leader_cost).sum())
    summary = {"config": config.to_dict(), "problem": problem.name, **summary,
               "failed_cells": failed,
               "excluded_runs": res.run[~complete].tolist(), "claims": claims}
    # one fsync of the folder after the last file, not one per file (atomic_write)
    write_text(path / "runs.csv", runs_csv(config, res, problem.infos, problem.parameter),
               sync=False)
    description = problem.describe(config)
    write_text(path / "problem.json", json.dumps(description, indent=2) + "\n",
               sync=False)
    write_text(path / "summary.json", json.dumps(summary, indent=2) + "\n", sync=False)
    pngs: list[str] = []
    if figures:
        from .. import plotting

        pngs = plotting.save_figures(summary, path)
    report = metrics.report_markdown(summary, claims, figures=pngs)
    write_text(path / "report.md", report, sync=False)
    sync_folder(path)
    return summary


def study_problem(problem: str | AnyProblem | None) -> AnyProblem:
    """A study problem from a name in ``stackopt.problems`` (or the problem itself).

    Parameters
    ----------
    problem : str, StudyProblem, GeneralStudyProblem or None
        None: :func:`default_problem`; a name: the ``study_problem()`` of that
        module of ``stackopt.problems``.

    Returns
    -------
    StudyProblem or GeneralStudyProblem

    Raises
    ------
    GameError
        One line for a name that is no problem, or a problem without a study,
        listing the problems that have one.
    """
    if problem is None:
        return default_problem()
    if not isinstance(problem, str):
        return problem
    import importlib

    from ..problems import NAMES

    studied = [name for name in NAMES
               if callable(getattr(importlib.import_module(f"stackopt.problems.{name}"),
                                   "study_problem", None))]
    if problem not in studied:
        what = "defines no Sec. V study" if problem in NAMES else "is not a problem"
        raise GameError(f"problem {problem!r} {what}{did_you_mean(problem, studied)}; "
                        f"problems with a study: {', '.join(studied)}")
    built: AnyProblem = importlib.import_module(f"stackopt.problems.{problem}").study_problem()
    return built


def reproduce(out: str | os.PathLike[str], runs: int | None = None, seed: int = 0,
              executor: str = "serial", scheduler: str | None = None,
              workers: int | None = None, chunk_size: int | None = None,
              progress: bool = True, *, taus: Sequence[int] | None = None,
              horizon: int | None = None, kernel: Kernel | None = None,
              figures: bool = True,
              problem: str | AnyProblem | None = None, intentions: str = "paper",
              spread: float | None = None) -> dict[str, Any]:
    """Run the Sec. V study into ``out`` (the Python API of ``stackopt reproduce``).

    Parameters
    ----------
    out : path
        Output folder; an interrupted call re-run with the same arguments resumes.
    runs, seed : int
        Monte Carlo runs (>= 1; default the problem's: 1000 for the paper's LQ game,
        fewer for a nonlinear one, see its ``study_problem()``) and seed; run ``r``
        draws from ``default_rng([seed, r])``.
    executor, scheduler, workers, chunk_size, progress, kernel
        See :func:`stackopt.sweep.run_sweep`.
    taus : sequence of int, optional
        Re-planning periods (each in 1..T); default the problem's (the paper's
        1, 2, 5, 10, 20 for T = 20).
    horizon : int, optional
        T; default the problem's (20 for the paper's game).
    figures : bool
        Draw the PNGs (needs matplotlib); report.md links those drawn.
    problem : str, StudyProblem or GeneralStudyProblem, optional
        A name in ``stackopt.problems`` (:func:`study_problem`) or a study
        problem; default the paper's (:func:`default_problem`).
    intentions : {"paper", "continuous"}
        ``"paper"`` (default): the paper's study, the TRUE follower one of
        its models; ``"continuous"``: :func:`reproduce_continuous` (the true
        follower drawn around them), with its own outputs.
    spread : float, optional
        For ``intentions="continuous"`` only: the largest factor of the
        follower's weights (default :data:`stackopt.intentions.SPREAD`).

    Returns
    -------
    dict
        The content of summary.json plus ``"sweep"`` (chunk statistics of this call);
        for ``intentions="continuous"`` that of continuous.json.
    """
    if intentions not in INTENTIONS:
        raise GameError(f"intentions must be one of {', '.join(INTENTIONS)}, got "
                        f"{intentions!r}{did_you_mean(str(intentions), INTENTIONS)}")
    if intentions == "continuous":
        if executor != "serial" or chunk_size is not None or kernel is not None:
            raise GameError("executor, chunk_size and kernel: the continuous-intentions study "
                            "runs serially in one call (no sweep); leave them at their "
                            "defaults")
        return reproduce_continuous(out, runs=runs, seed=seed, taus=taus, horizon=horizon,
                                    spread=spread, figures=figures, problem=problem)
    if spread is not None:
        raise GameError("spread (the factor range of the follower's weights) applies only to "
                        "intentions='continuous'")
    check_executor(executor, scheduler, workers)
    study = study_problem(problem)
    config = study.config(runs=runs, seed=seed, horizon=horizon, taus=taus)
    res, stats = run_sweep(config, out, executor=executor, scheduler=scheduler,
                           workers=workers, chunk_size=chunk_size, progress=progress,
                           kernel=kernel, problem=study)
    summary = write_outputs(config, res, out, figures=figures, problem=study)
    log(Path(out), f"outputs written ({stats['computed']} chunks computed, "
                    f"{stats['reused']} reused)")
    return {**summary, "sweep": stats}


#: The follower intentions of the study: the paper's models, or drawn around them.
INTENTIONS = ("paper", "continuous")


def reproduce_continuous(out: str | os.PathLike[str], runs: int | None = None, seed: int = 0,
                         *, taus: Sequence[int] | None = None, horizon: int | None = None,
                         spread: float | None = None, figures: bool = True,
                         problem: str | AnyProblem | None = None) -> dict[str, Any]:
    """The study with continuous intentions (:mod:`stackopt.intentions`) into ``out``.

    Writes ``continuous.csv`` (one row per run, intention, info and tau),
    ``continuous.json`` (the summary), ``fig_continuous_excess.png`` and
    ``continuous_report.md``: file names of their own, so that a folder of
    the paper's study is never overwritten.

    Parameters
    ----------
    out : path
        Output folder, created if missing.
    runs, seed : int
        Runs (default :data:`stackopt.intentions.RUNS`) and seed; run ``r``
        draws sigma and x0 as the paper's study does and its factors from
        ``default_rng([seed, r, 1])``.
    taus : sequence of int, optional
        Default ``stackopt.intentions.TAUS`` (those up to T).
    horizon : int, optional
        T; default the problem's (20).
    spread : float, optional
        Default :data:`stackopt.intentions.SPREAD`.
    figures : bool
        Draw the PNG (needs matplotlib).
    problem : str or StudyProblem, optional
        An LQ study problem; default the paper's.

    Returns
    -------
    dict
        The content of continuous.json.

    Raises
    ------
    GameError
        For a problem without the LQ study (a nonlinear game's), or a bad
        runs, taus, horizon or spread.
    """
    from .. import intentions as ci

    study = study_problem(problem)
    if not isinstance(study, StudyProblem):
        raise GameError(f"problem {study.name!r}: the continuous-intentions study needs an LQ "
                        "study problem (collision_avoidance)")
    T = study.default_horizon if horizon is None else horizon
    if taus is None:
        taus = [t for t in ci.TAUS if t <= T] or [T]
    config = StudyConfig(runs=ci.RUNS if runs is None else runs, seed=seed, horizon=T,
                         taus=tuple(taus))
    rho = ci.SPREAD if spread is None else ci.check_spread(spread)
    res = ci.continuous_study(study, config, rho)
    summary = ci.summarize_continuous(res, config, rho)
    summary["problem"] = study.name
    path = Path(out)
    path.mkdir(parents=True, exist_ok=True)
    write_text(path / "continuous.csv", ci.continuous_csv(res, config), sync=False)
    write_text(path / "continuous.json", json.dumps(summary, indent=2) + "\n", sync=False)
    pngs: list[str] = []
    if figures:
        from .. import plotting

        pngs = plotting.save_continuous_figure(summary, path)
    write_text(path / "continuous_report.md", ci.continuous_report(summary, pngs), sync=False)
    sync_folder(path)
    return summary


def reproduce_cli(args: argparse.Namespace) -> None:
    """``stackopt reproduce``: run :func:`reproduce` from the parsed arguments; print a line.

    Parameters
    ----------
    args : argparse.Namespace
        ``out, runs, seed, executor, scheduler, workers`` and optionally ``chunk_size``,
        ``no_progress``, ``taus``, ``horizon``, ``problem``.
    """
    if getattr(args, "intentions", "paper") == "continuous":
        summary = reproduce(args.out, runs=args.runs, seed=args.seed, executor=args.executor,
                            scheduler=args.scheduler, workers=args.workers,
                            chunk_size=getattr(args, "chunk_size", None),
                            taus=getattr(args, "taus", None),
                            horizon=getattr(args, "horizon", None),
                            problem=getattr(args, "problem", None), intentions="continuous",
                            spread=getattr(args, "spread", None))
        print(f"stackopt reproduce: continuous intentions on {summary['problem']}, "
              f"{summary['runs']} runs in {args.out}, see "
              f"{Path(args.out) / 'continuous_report.md'}")
        return
    summary = reproduce(args.out, runs=args.runs, seed=args.seed, executor=args.executor,
                        scheduler=args.scheduler, workers=args.workers,
                        chunk_size=getattr(args, "chunk_size", None),
                        progress=not getattr(args, "no_progress", False),
                        taus=getattr(args, "taus", None), horizon=getattr(args, "horizon", None),
                        problem=getattr(args, "problem", None),
                        spread=getattr(args, "spread", None))
    stats = summary["sweep"]
    held = sum(c["holds"] for c in summary["claims"])
    left = summary["excluded_runs"]
    if left:
        print(f"stackopt reproduce: {len(left)} of {summary['runs'] + len(left)} runs had a "
              f"failed simulation (NaN in runs.csv) and are left out of the summary: runs "
              f"{', '.join(map(str, left[:10]))}{', ...' if len(left) > 10 else ''}")
    print(f"stackopt reproduce: {summary['problem']}, {summary['runs']} runs in {args.out} "
          f"({stats['computed']} of {stats['chunks']} chunks computed, {stats['reused']} "
          f"reused, {stats['seconds']:.2f} s); {held} of {len(summary['claims'])} Sec. V-D "
          f"claims hold, see {Path(args.out) / 'report.md'}")


__all__ = ["INTENTIONS", "default_problem", "reproduce", "reproduce_continuous", "reproduce_cli",
           "study_problem", "write_outputs"]
