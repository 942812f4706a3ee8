r"""The Sec. V study with continuous intentions: the true follower drawn around the paper's models.

The paper's study (:mod:`stackopt.montecarlo`) plays a TRUE follower that is
exactly one of its models T, I, A.  Here run ``r`` draws, besides its
:math:`\sigma` and :math:`x_0` (the same draws as the paper's study,
:func:`~stackopt.montecarlo.sample_run`), one factor per intention
:math:`c \in \{T, I, A\}`,

.. math::

    s_c = \rho^{u_c}, \qquad u_c \sim U[-1, 1] \ \text{from}\
    \texttt{default\_rng([seed, r, 1])},

log-uniform in :math:`[1/\rho, \rho]` (the spread :math:`\rho \ge 1`,
default :data:`~stackopt.intentions.SPREAD` = 2: the weights at most halved or doubled), and the
TRUE follower of intention c is the model with its state weights scaled,
:math:`(s_c Q^F(c), s_c Q^F_T(c), R^F(c))`.  For every information
structure, re-planning period :math:`\tau` and intention, three leaders
play against it (:data:`~stackopt.intentions.POLICIES`):

* ``Ad``: the MMAE over the paper's models T, I, A (none of them is the
  truth unless :math:`s_c = 1`);
* ``Ct``: the :class:`~stackopt.ContinuousEstimator` started from the
  intention's model :math:`Q^F(c), R^F(c)`, fitting ``"follower.R"``: it knows
  the intention, not the weights.  A follower with :math:`s Q` and
  :math:`R` has the cost of one with :math:`Q` and :math:`R/s` times
  :math:`s`, so the same best responses: the one-dimensional continuum of an
  intention is exactly the family the estimator fits, and noiseless play
  identifies :math:`\hat R = R^F(c) / s_c` after the first segment;
* ``Or``: the oracle, the leader that knows the truth (``policy=None``).

The leader's cost excess over the oracle, :math:`E = (J_p - J_{Or}) /
|J_{Or}|`, and the share of cells where a policy's (wrong) estimate beats
the truth, :math:`J_p < J_{Or} (1 - 10^{-9})` (:data:`~stackopt.intentions.BEAT_RTOL`: equal costs
to rounding do not count), are the paper's question in the continuum.

Cost: a cell of ``Ct`` refits on every segment so far at every re-plan;
with the defaults (:data:`~stackopt.intentions.RUNS` runs,
``TAUS``, T = 20, both information structures) the
study takes about 15 s of one core.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .estimation import MMAE
from .exceptions import GameError, InaccurateSolutionWarning
from .montecarlo import INFOS, TRUTHS, StudyConfig, StudyProblem, sample_run
from .online import ContinuousEstimator

FloatArray = NDArray[np.float64]

#: The default spread :math:`\rho`: each intention's weights scaled by a factor in [1/2, 2].
SPREAD = 2.0
#: The default run count and re-planning periods (T = 20): well under a minute.
RUNS = 5
TAUS = (5, 10)
#: The leaders compared: the MMAE, the continuous estimator, the oracle.
POLICIES = ("Ad", "Ct", "Or")
#: A policy beats the oracle when its cost is lower by more than this fraction.
BEAT_RTOL = 1e-9


def check_spread(spread: Any) -> float:
    """``spread`` as a float >= 1, or a GameError naming it."""
    try:
        value = float(spread)
    except (TypeError, ValueError):
        raise GameError(f"spread (the largest factor of the follower's weights) must be a "
                        f"number >= 1, got {spread!r}") from None
    if isinstance(spread, bool) or not (np.isfinite(value) and value >= 1.0):
        raise GameError(f"spread (the largest factor of the follower's weights) must be a "
                        f"finite number >= 1, got {spread!r}")
    return value


def intention_factors(config: StudyConfig, run: int, spread: float) -> FloatArray:
    r"""Run ``run``'s factors :math:`s_c = \rho^{u_c}`, one per intention of ``TRUTHS``.

    Parameters
    ----------
    config : StudyConfig
    run : int
    spread : float
        :math:`\rho \ge 1`.

    Returns
    -------
    ndarray, shape (3,)
    """
    rng = np.random.default_rng([config.seed, run, 1])
    return np.asarray(check_spread(spread) ** rng.uniform(-1.0, 1.0, len(TRUTHS)))


@dataclass
class ContinuousStudyResult:
    r"""The leader's costs of the continuous study.

    Attributes
    ----------
    run, sigma : ndarray, shape (R,)
    factor : ndarray, shape (R, 3)
        :math:`s_c` per run and intention (``TRUTHS`` order).
    leader_cost : ndarray, shape (R, len(infos), len(taus), 3, len(POLICIES))
        NaN where a simulation did not end ok.
    estimated_factor : ndarray, shape (R, len(infos), len(taus), 3)
        The continuous estimator's last estimate as a factor,
        :math:`R^F(c) / \hat R`.
    infos : tuple of str
    """

    run: NDArray[np.int_]
    sigma: FloatArray
    factor: FloatArray
    leader_cost: FloatArray
    estimated_factor: FloatArray
    infos: tuple[str, ...]


def true_follower(problem: StudyProblem, truth: str, factor: float) -> Any:
    """The intention's model with its state weights (Q, Q_terminal) scaled by ``factor``."""
    model = problem.models[truth]
    return dataclasses.replace(model, Q=factor * np.asarray(model.Q),
                               Q_terminal=factor * np.asarray(model.Q_terminal))


def continuous_study(problem: StudyProblem, config: StudyConfig, spread: float = SPREAD,
                     infos: Sequence[str] = INFOS) -> ContinuousStudyResult:
    r"""Every cell of the continuous study (see the module docstring).

    Parameters
    ----------
    problem : StudyProblem
        The LQ study problem (the paper's by default in ``stackopt reproduce``).
    config : StudyConfig
        Runs, seed, horizon, taus and the MMAE's temperature.
    spread : float
        :math:`\rho \ge 1`.
    infos : sequence of str
        The information structures.

    Returns
    -------
    ContinuousStudyResult

    Raises
    ------
    GameError
        If ``problem`` is not a StudyProblem, ``spread`` < 1 or an info is unknown.
    """
    from .simulate import simulate_periodic

    if not isinstance(problem, StudyProblem):
        raise GameError(f"problem: the continuous study needs the LQ study problem "
                        f"(a StudyProblem), got {type(problem).__name__}")
    spread = check_spread(spread)
    infos = tuple(infos)
    if not infos or not set(infos) <= set(INFOS):
        raise GameError(f"infos must name information structures of {INFOS}, got {infos!r}")
    runs = np.arange(config.runs)
    drawn = [sample_run(config, int(r)) for r in runs]
    factors = np.array([intention_factors(config, int(r), spread) for r in runs])
    shape = (runs.size, len(infos), len(config.taus), len(TRUTHS))
    cost = np.full((*shape, len(POLICIES)), np.nan)
    estimated = np.full(shape, np.nan)
    for r, (sigma, x0) in enumerate(drawn):
        for c, truth in enumerate(TRUTHS):
            base = problem.game(sigma, truth, config.horizon)
            game = dataclasses.replace(base, follower=true_follower(problem, truth,
                                                                    factors[r, c]))
            for i, info in enumerate(infos):
                for k, tau in enumerate(config.taus):
                    online = ContinuousEstimator(problem.models[truth], "follower.R")
                    policies: dict[str, Any] = {
                        "Ad": MMAE(problem.models, config.temperature), "Ct": online,
                        "Or": None}
                    for p, name in enumerate(POLICIES):
                        with warnings.catch_warnings():
                            warnings.simplefilter("ignore", InaccurateSolutionWarning)
                            res = simulate_periodic(game, x0, info, tau, policies[name])
                        cost[r, i, k, c, p] = res.leader_cost if res.status.ok else np.nan
                    R0 = float(np.asarray(problem.models[truth].R).ravel()[0])
                    estimated[r, i, k, c] = R0 / float(np.asarray(online.current.R).ravel()[0])
    return ContinuousStudyResult(runs, np.array([s for s, _ in drawn]), factors,
                                 cost, estimated, infos)


def summarize_continuous(res: ContinuousStudyResult, config: StudyConfig,
                         spread: float) -> dict[str, Any]:
    r"""The excess over the oracle and the share of cells beating it, per info, tau, policy.

    Parameters
    ----------
    res : ContinuousStudyResult
    config : StudyConfig
    spread : float

    Returns
    -------
    dict
        JSON-safe: ``config``, ``spread``, ``runs``, ``failed_cells`` and, per
        info and tau (a string), per policy ``Ad`` / ``Ct``: ``mean_excess_pct``,
        ``median_excess_pct``, ``max_excess_pct`` and ``beats_oracle_pct`` over
        the runs and intentions whose three simulations ended ok, and
        ``cells``; for ``Ct`` also ``max_factor_error`` (the largest
        :math:`|\hat s / s - 1|` of its last estimates).
    """
    out: dict[str, Any] = {"config": config.to_dict(), "spread": spread,
                           "runs": int(res.run.size), "policies": list(POLICIES),
                           "failed_cells": int(np.sum(~np.isfinite(res.leader_cost)))}
    for i, info in enumerate(res.infos):
        out[info] = {}
        for k, tau in enumerate(config.taus):
            J = res.leader_cost[:, i, k].reshape(-1, len(POLICIES))
            ok = np.all(np.isfinite(J), axis=1)
            oracle = J[ok, POLICIES.index("Or")]
            cell: dict[str, Any] = {}
            for name in ("Ad", "Ct"):
                Jp = J[ok, POLICIES.index(name)]
                excess = 100.0 * (Jp - oracle) / np.abs(oracle)
                beats = Jp < oracle - BEAT_RTOL * np.abs(oracle)
                cell[name] = {"mean_excess_pct": float(np.mean(excess)) if ok.any() else None,
                              "median_excess_pct": float(np.median(excess)) if ok.any()
                              else None,
                              "max_excess_pct": float(np.max(excess)) if ok.any() else None,
                              "beats_oracle_pct": float(100.0 * np.mean(beats)) if ok.any()
                              else None,
                              "cells": int(ok.sum())}
            error = res.estimated_factor[:, i, k] / res.factor - 1.0
            cell["Ct"]["max_factor_error"] = float(np.nanmax(np.abs(error)))
            out[info][str(tau)] = cell
    return out


def continuous_report(summary: dict[str, Any], figures: Sequence[str] = ()) -> str:
    """The Markdown report of a continuous study (continuous_report.md).

    Parameters
    ----------
    summary : dict
        :func:`~stackopt.intentions.summarize_continuous` output.
    figures : sequence of str
        PNG file names to link.

    Returns
    -------
    str
    """
    names = {"Ad": "MMAE over T/I/A", "Ct": "continuous estimator"}
    lines = ["# The Sec. V study with continuous intentions", "",
             f"{summary['runs']} runs x {len(TRUTHS)} intentions; the TRUE follower of "
             f"intention c has the weights of model c scaled by a factor log-uniform in "
             f"[1/{summary['spread']:g}, {summary['spread']:g}] (seed "
             f"{summary['config']['seed']}, horizon {summary['config']['horizon']}). "
             "Excess: the leader's cost over the oracle's (the leader that knows the "
             "truth), in % of the oracle's; 'beats' is the % of cells where the estimate "
             "(wrong unless exact) gives the leader a LOWER cost than the truth.", ""]
    if summary["failed_cells"]:
        lines += [f"{summary['failed_cells']} simulations did not end ok; their cells are "
                  "left out.", ""]
    lines += ["| info | tau | leader | mean excess % | median % | max % | beats % | cells |",
              "|---|---|---|---|---|---|---|---|"]
    for info in (i for i in INFOS if i in summary):
        for tau, cell in summary[info].items():
            for name in ("Ad", "Ct"):
                c = cell[name]
                if c["cells"] == 0:
                    lines.append(f"| {info} | {tau} | {names[name]} | - | - | - | - | 0 |")
                    continue
                lines.append(f"| {info} | {tau} | {names[name]} | "
                             f"{c['mean_excess_pct']:.4g} | {c['median_excess_pct']:.4g} | "
                             f"{c['max_excess_pct']:.4g} | {c['beats_oracle_pct']:.1f} | "
                             f"{c['cells']} |")
    lines += ["", "The continuous estimator's largest relative error of the weight factor "
              "at its last estimate: " + ", ".join(
                  f"{info} tau {tau}: {cell['Ct']['max_factor_error']:.1e}"
                  for info in INFOS if info in summary
                  for tau, cell in summary[info].items()) + "."]
    lines += [""] + [f"![{name}]({name})" for name in figures]
    return "\n".join(lines) + "\n"


def continuous_csv(res: ContinuousStudyResult, config: StudyConfig) -> str:
    """continuous.csv: one row per run, intention, info and tau."""
    rows = ["run,sigma,truth,factor,info,tau," + ",".join(f"J_{p}" for p in POLICIES)
            + ",Ct_factor"]
    for r in range(res.run.size):
        for c, truth in enumerate(TRUTHS):
            for i, info in enumerate(res.infos):
                for k, tau in enumerate(config.taus):
                    costs = ",".join(repr(float(v)) for v in res.leader_cost[r, i, k, c])
                    rows.append(f"{int(res.run[r])},{float(res.sigma[r])!r},{truth},"
                                f"{float(res.factor[r, c])!r},{info},{tau},{costs},"
                                f"{float(res.estimated_factor[r, i, k, c])!r}")
    return "\n".join(rows) + "\n"


__all__ = ["BEAT_RTOL", "POLICIES", "RUNS", "SPREAD", "TAUS", "ContinuousStudyResult",
           "check_spread", "continuous_csv", "continuous_report", "continuous_study",
           "intention_factors", "summarize_continuous", "true_follower"]
