r"""The residual schema: every residual's name, kind and scaling, the tolerances.

Every residual a result carries is listed in :data:`RESIDUALS` with its kind
(what the grading does with it) and its scaling (how its number is made
scale-free), and the grading (:func:`stackopt.pipeline.grading.grade`), the
guide's table and the tests read that one table.  The scalings
(:data:`SCALINGS`) are :func:`relative` for an equation (its error over the
size of its terms, floored at the smallest normal number, so 0 for an exact
solution), :func:`of_play` for a constraint violation (in the user's units,
over the size of the play with a floor of 1), :func:`of_cost` for a gap of
costs (over the size of the cost with a floor of 1), and the few measures
that are relative by construction (a curvature ratio, a rounding bound).
:data:`DEFAULT_TOL` is the grading tolerance, :data:`GROSS_TOL` the level
above which a result's numbers are withheld (``infeasible`` or
``solver_error``).  Residual names of kind "feasibility" (:data:`FEASIBILITY`)
grade a violated constraint as ``infeasible``; "outcome" residuals
(:data:`OUTCOMES`) report what the TRUE follower's play does to the leader's
own constraints and never withhold the numbers.

The formulas live below the schema: the conditions of LQ play
(:mod:`stackopt.residuals.lq`) and the checks of general games
(:mod:`stackopt.residuals.general`).
"""

from __future__ import annotations

import math
import re
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from ..exceptions import GameError
from ..result import Status

FloatArray = NDArray[np.float64]


#: Default of the ``tol`` option: the largest relative residual of an ``optimal`` result.
DEFAULT_TOL = 1e-7


#: A relative residual beyond this is not an inaccuracy but a failed solve.
GROSS_TOL = 1e-3


_TINY = float(np.finfo(float).tiny)


_RANK = {s: i for i, s in enumerate(Status)}


#: The scalings of :data:`RESIDUALS`: how each residual's number is made scale-free.
SCALINGS: dict[str, str] = {
    "relative": "an equation's error over its largest term (relative)",
    "play": "a constraint violation, in the user's units, over max(1, |x|, |u|) of the "
            "player's play (of_play)",
    "cost": "a cost difference over max(1, |J|) of the cost it is taken against (of_cost)",
    "variables": "a constraint violation over max(1, |w|) of the solved problem's "
                 "variables",
    "multipliers": "a complementarity product over max(1, |lambda| |g|)",
    "curvature": "max(0, -lambda_min) over max |lambda| of a Hessian in the player's own "
                 "controls",
    "rounding": "kappa eps: a condition number times the unit roundoff",
    "descent": "a linearized descent -min grad f' d over |d|_inf <= 1, over "
               "max(1, |grad f|_inf)",
    "response": "a distance in the follower's variables over max(1, |u^F|)",
    "duals": "the largest of a KKT system's stationarity (relative), its complementarity "
             "over max(1, |lambda| |g|) and its multipliers' signs over max(1, |lambda|)",
}


class Residual(NamedTuple):
    """A row of :data:`RESIDUALS`."""

    #: What the grading does with it (one of :data:`KINDS`).
    kind: str
    #: How its number is made scale-free (a key of :data:`SCALINGS`).
    scaling: str
    #: What it checks.
    meaning: str


#: Every residual a result can carry: its kind, its scaling and what it checks.  Follower
#: ``j`` of a sequence reports ``follower[j]_...`` and its belief ``belief[j]_...`` (the
#: same kind and scaling).  Kinds: "stationarity" (an optimality condition of the leader
#: against its belief, or of the TRUE follower at the realized play, first or second
#: order, or its gap to the best response), "feasibility" (a violated constraint:
#: ``infeasible`` when gross), "outcome" (what the TRUE follower's play does to the
#: leader's own constraints, which a wrong belief can break: at worst
#: ``optimal_inaccurate``, the play reported) and "dynamics" (the states against the
#: dynamics).  Every residual is scale-free (:data:`SCALINGS`), so one ``tol`` grades them
#: all.
RESIDUALS: dict[str, Residual] = {
    "tpbvp": Residual("stationarity", "relative",
                      "the leader's OLSE two-point boundary-value problem (LQ)"),
    "leader_stationarity": Residual("stationarity", "relative",
                                    "the leader's KKT stationarity against its belief"),
    "leader_value": Residual("stationarity", "relative",
                             "the leader's feedback value recursion against its belief"),
    "leader_constraints": Residual("stationarity", "variables",
                                   "the leader's problem's constraint rows at its solution"),
    "leader_plan": Residual("stationarity", "relative",
                            "the leader's plan against the closed-form OLSE of its "
                            "unconstrained problem"),
    "leader_fixed_point": Residual("stationarity", "relative",
                                   "the leader's policy against the LQ FSE of the "
                                   "approximation around the play (iterated LQ)"),
    "belief_stationarity": Residual("stationarity", "cost",
                                    "the believed follower's KKT stationarity in the "
                                    "leader's problem"),
    "belief_complementarity": Residual("stationarity", "multipliers",
                                       "the believed follower's complementarity in the "
                                       "leader's problem"),
    "belief_kkt_feasibility": Residual("stationarity", "cost",
                                       "the believed follower's constraint rows in the "
                                       "leader's problem"),
    "belief_second_order": Residual("stationarity", "curvature",
                                    "the believed follower's second-order condition "
                                    "(nonlinear dynamics)"),
    "follower_stationarity": Residual("stationarity", "relative",
                                      "the TRUE follower's stationarity at the realized "
                                      "play, over the terms of its gradient"),
    "follower_kkt_stationarity": Residual("stationarity", "cost",
                                          "the gradient of the TRUE follower's Lagrangian "
                                          "in the backend's solve of its problem"),
    "follower_costate": Residual("stationarity", "relative",
                                 "the TRUE follower's costate equations"),
    "follower_value": Residual("stationarity", "relative",
                               "the TRUE follower's feedback value recursion"),
    "follower_complementarity": Residual("stationarity", "multipliers",
                                         "the TRUE follower's complementarity"),
    "follower_kkt_feasibility": Residual("stationarity", "cost",
                                         "the TRUE follower's constraint rows in the "
                                         "backend's solve of its problem"),
    "complementarity": Residual("stationarity", "cost",
                                "the TRUE follower's complementarity"),
    "dual_feasibility": Residual("stationarity", "cost",
                                 "the sign of the TRUE follower's multipliers"),
    "follower_dual_feasibility": Residual("stationarity", "duals",
                                          "the reported multipliers of the TRUE follower "
                                          "(a leader's function of them) as KKT "
                                          "multipliers at the realized play"),
    "follower_second_order": Residual("stationarity", "curvature",
                                      "the TRUE follower's second-order condition "
                                      "(nonlinear dynamics, or uncertified convexity)"),
    "follower_fixed_point": Residual("stationarity", "relative",
                                     "the TRUE follower's policy against its LQ response "
                                     "around the play (iterated LQ)"),
    "follower_optimality_gap": Residual("stationarity", "cost",
                                        "the played response's cost against the "
                                        "follower's best (optimistic convention)"),
    "follower_global_gap": Residual("stationarity", "cost",
                                    "the played response against re-solves of the "
                                    "follower's problem from several starts"),
    "followers_anticipation": Residual("stationarity", "relative",
                                       "the k believed followers' Nash response the "
                                       "leader planned on"),
    "followers_complementarity": Residual("stationarity", "multipliers",
                                          "the k believed followers' complementarity"),
    "followers_sensitivity": Residual("stationarity", "rounding",
                                      "the rounding amplification of the k followers' "
                                      "Nash response"),
    "leader_feasibility": Residual("feasibility", "play",
                                   "the leader's constraints on its plan"),
    "follower_feasibility": Residual("feasibility", "play",
                                     "the TRUE follower's constraints at the realized play"),
    "leader_realized_feasibility": Residual("outcome", "play",
                                            "the leader's constraints on the REALIZED play"),
    "leader_mpcc_stationarity": Residual("outcome", "descent",
                                         "the leader's descent on a branch of its MPCC at "
                                         "bi-active follower rows (0: B-stationary)"),
    "follower_response_error": Residual("outcome", "response",
                                        "the anticipated response against the TRUE "
                                        "follower's independent solve, where it is "
                                        "cheaper than the TRUE best"),
    "dynamics": Residual("dynamics", "relative", "the states against the dynamics"),
}

#: The kinds of :data:`RESIDUALS`.
KINDS = ("stationarity", "feasibility", "outcome", "dynamics")

#: Residual names that measure constraint violation (graded ``infeasible`` when gross).
FEASIBILITY = tuple(k for k, row in RESIDUALS.items() if row.kind == "feasibility")

#: Residuals that measure an outcome of the game rather than the solve.
OUTCOMES = tuple(k for k, row in RESIDUALS.items() if row.kind == "outcome")


def residual_kind(name: str) -> str:
    """The kind of a residual (:data:`RESIDUALS`), follower indices ``[j]`` removed.

    Raises
    ------
    KeyError
        For a name that is not in :data:`RESIDUALS` (a residual must be documented).
    """
    return RESIDUALS[re.sub(r"\[\d+\]", "", name)].kind


_MAX = np.maximum.reduce


def relative(error: Any, *terms: Any) -> float:
    r"""The shared residual scaling: :math:`\max|e| / \max(\max_j \max|a^{(j)}|, \mathrm{tiny})`.

    Parameters
    ----------
    error : array_like, or tuple of ndarray
        The equation's residual :math:`e` (any shape; all stages at once), or
        its pieces (e.g. the stages and the terminal condition).
    *terms : array_like
        The terms :math:`a^{(j)}` the equation sums (any shapes).

    Returns
    -------
    float
        The relative residual; ``inf`` if anything is non-finite, 0 for an
        empty ``error``.
    """
    pieces = error if isinstance(error, tuple) else (error,)
    worst, size = 0.0, 0
    for piece in pieces:
        err = piece if isinstance(piece, np.ndarray) else np.asarray(piece, dtype=float)
        if err.size:
            # The reductions are called directly: on the small arrays of a single game
            # the wrappers of ndarray.max cost more than the arithmetic.
            largest = float(_MAX(np.abs(err), axis=None))
            if not math.isfinite(largest):
                return float("inf")
            worst = max(worst, largest)
            size += err.size
    if size == 0:
        return 0.0
    # The scale is the largest entry of all the terms: one reduction over them together.
    flat = [(term if isinstance(term, np.ndarray) else np.asarray(term, dtype=float)).ravel()
            for term in terms]
    joined = np.concatenate(flat) if len(flat) > 1 else flat[0] if flat else flat
    scale = float(_MAX(np.abs(joined), axis=None)) if len(joined) else 0.0
    if not (math.isfinite(scale) and math.isfinite(worst)):
        return float("inf")
    return worst / max(scale, _TINY)


def of_play(violation: float, x: FloatArray, u: FloatArray) -> float:
    r"""The "play" scaling: a constraint violation over :math:`\max(1, |x|, |u|)`.

    Constraints are in the user's units, so their violation is measured
    against the size of the play (the states and the player's own controls)
    with a floor of 1: an absolute violation for plays of size below 1.
    """
    scale = max(1.0, float(np.max(np.abs(x))), float(np.max(np.abs(u), initial=0.0)))
    return float(violation) / scale


def of_cost(difference: float, cost: float) -> float:
    r"""The "cost" scaling: a cost difference over :math:`\max(1, |J|)`.

    ``cost`` is the cost the difference is taken against (the best
    response's, or the reported one's), with a floor of 1: costs are in the
    user's units and may vanish at an optimum.
    """
    return float(difference) / max(1.0, abs(float(cost)))


def check_tol(tol: Any) -> float:
    """Return ``tol`` as a float in (0, 1), or raise a GameError naming it."""
    if isinstance(tol, bool) or not isinstance(tol, (int, float, np.floating)) \
            or not math.isfinite(tol) or not 0 < tol < 1:
        raise GameError(f"tol (the largest relative residual of an optimal result) must be "
                        f"a number in (0, 1), got {tol!r}")
    return float(tol)



def worst(*statuses: Status) -> Status:
    """The worst of some statuses, in :class:`~stackopt.Status` order."""
    return max(statuses, key=lambda s: _RANK[s])


def follower_key(j: int, name: str) -> str:
    """Follower j's residual name: ``follower_stationarity`` -> ``follower[j]_stationarity``."""
    return name.replace("follower", f"follower[{j}]", 1)


def follower_keys(game: Any, name: str) -> list[str]:
    """The residual ``name`` of each of a game's followers, in order.

    ``[name]`` for a bare follower, ``[follower[0]_..., follower[1]_..., ...]``
    for a sequence (``game.has_follower_sequence``), so that one realization
    for k followers reports the names a bare follower's result always had.
    """
    if not game.has_follower_sequence:
        return [name]
    return [follower_key(j, name) for j in range(game.n_followers)]


__all__ = ["DEFAULT_TOL", "FEASIBILITY", "GROSS_TOL", "KINDS", "OUTCOMES", "RESIDUALS",
           "SCALINGS", "FloatArray", "Residual", "check_tol", "follower_key", "follower_keys",
           "of_cost", "of_play", "relative", "residual_kind", "worst"]
