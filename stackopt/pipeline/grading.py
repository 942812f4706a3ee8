r"""Grading a realized play: the residuals to a status, the costs, the Result.

:func:`grade` maps the residuals to a :class:`~stackopt.Status` (every
residual at most ``tol``: ``optimal``; at most :data:`~stackopt.residuals.GROSS_TOL`:
``optimal_inaccurate``; above it ``infeasible`` for a feasibility residual and
``solver_error`` otherwise, its numbers withheld), :func:`finish` builds the
graded :class:`~stackopt.Result` of a realized play (costs, status, warning),
and :func:`failed` the Result of a strategy that could not be realized.
Every realization of :mod:`stackopt.pipeline.realize` ends in one of them, so every
backend's result is graded the same way.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from ..residuals import (
    GROSS_TOL,
    residual_kind,
    worst,
)
from ..result import Result, Status
from ..strategy import (
    FEEDBACK,
    FloatArray,
    Strategy,
    warn,
)


def failed(game: Any, info: str, strategy: Strategy, why: str) -> Result:
    """The Result of a strategy the backend could not compute (status non-ok, NaN numbers)."""
    status = strategy.status if not strategy.status.ok else Status.SOLVER_ERROR
    warn(f"{strategy.stats.backend} backend: status {status.value}: {why}")
    T, n = game.horizon, game.n
    nan = float("nan")
    strategy.stats.extra["accuracy"] = why
    K = np.full((T, game.m_leader, n), nan) if info == FEEDBACK else None
    if getattr(game, "has_follower_sequence", False):
        ms = game.m_followers
        KFs = [np.full((T, m, n), nan) for m in ms] if info == FEEDBACK else None
        return Result(x=np.full((T + 1, n), nan), u_leader=np.full((T, game.m_leader), nan),
                      u_follower=[np.full((T, m), nan) for m in ms],  # type: ignore[arg-type]
                      leader_cost=nan, follower_cost=[nan] * len(ms),  # type: ignore[arg-type]
                      status=status, info=info, K_leader=K,
                      K_follower=KFs, stats=strategy.stats,  # type: ignore[arg-type]
                      follower_unique=None)
    KF = np.full((T, game.m_follower, n), nan) if info == FEEDBACK else None
    return Result(x=np.full((T + 1, n), nan), u_leader=np.full((T, game.m_leader), nan),
                  u_follower=np.full((T, game.m_follower), nan), leader_cost=nan,
                  follower_cost=nan, status=status, info=info, K_leader=K, K_follower=KF,
                  stats=strategy.stats, follower_unique=None)


def grade(residuals: Mapping[str, float], tol: float,
          claimed: Status = Status.OPTIMAL) -> tuple[Status, str]:
    """Map residuals to a status: the one grading function of every backend.

    Parameters
    ----------
    residuals : mapping of str to float
        Relative residuals (:func:`~stackopt.residuals.relative`).
    tol : float
        The largest residual of an ``optimal`` result.
    claimed : Status
        The solver's own outcome.  A non-ok one stands; an ok one is replaced
        by what the residuals say (the checks are what "optimal" promises).

    Returns
    -------
    status : Status
    message : str
        Which residuals failed and by how much ("" when optimal).
    """
    if not claimed.ok:
        return claimed, f"the solver reported {claimed.value}"
    bad = {k: v for k, v in residuals.items() if not v <= tol}
    if not bad:
        return Status.OPTIMAL, ""
    status = Status.OPTIMAL_INACCURATE
    for key, value in bad.items():
        kind = residual_kind(key)
        if kind != "outcome" and not value <= GROSS_TOL:
            status = worst(status, Status.INFEASIBLE if kind == "feasibility"
                           else Status.SOLVER_ERROR)
    text = ", ".join(f"{k} = {v:.3g}" for k, v in sorted(bad.items(), key=lambda kv: -kv[1]))
    return status, f"{text} > tol = {tol:g}"


def _costs(game: Any, x: FloatArray, u_leader: FloatArray, u_follower: Any,
           many: bool) -> tuple[float, Any]:
    """:math:`(J^L, J^F)` of a play by the game's cost methods (inf on overflow)."""
    with np.errstate(all="ignore"):
        try:
            follower = game.follower_cost(x, u_leader, u_follower)
            return (float(game.leader_cost(x, u_leader, u_follower)),
                    [float(c) for c in follower] if many else float(follower))
        except (FloatingPointError, OverflowError):
            return float("inf"), [float("inf")] * len(u_follower) if many else float("inf")


def finish(game: Any, info: str, strategy: Strategy, x: FloatArray, u_leader: FloatArray,
           u_follower: FloatArray | list[FloatArray], residuals: dict[str, float], tol: float,
           *, K_leader: FloatArray | None = None,
           K_follower: FloatArray | list[FloatArray] | None = None,
           follower_unique: bool | None = True,
           policy_dynamics: tuple[FloatArray, FloatArray] | None = None,
           k_leader: FloatArray | None = None, k_follower: FloatArray | None = None,
           follower_cross: tuple[FloatArray, FloatArray] | None = None,
           costs: tuple[float, Any] | None = None) -> Result:
    """Costs, grade and the Result of a realized play (numbers NaN unless ok).

    Parameters
    ----------
    game : LQGame or ConvexGame
        Provides ``leader_cost`` and ``follower_cost`` (TRUE costs).
    info : str
    strategy : Strategy
        Its ``status`` is the solver's claim and its ``stats`` the report.
    x, u_leader, u_follower : ndarray
        The realized play; with k followers ``u_follower`` is a list, one
        array per follower (and so are the costs and ``K_follower``).
    residuals : dict
        Every check but the costs' finiteness (added here).
    tol : float
    K_leader, K_follower : ndarray (or list of ndarray), optional
        Feedback gains (the TRUE follower's).
    follower_unique : bool or None
        Whether the follower's best response is unique (None: unknown).
    policy_dynamics : tuple of ndarray, optional
        Feedback: :math:`(A_t, B^L_t)`, the map of the follower's policy
        (:meth:`~stackopt.Result.follower_policy`).
    k_leader, k_follower, follower_cross : ndarray, optional
        Feedback policies of a general game: the affine offsets and the
        follower's direct reaction :math:`(D^x_t, D^L_t)` (see
        :class:`~stackopt.residuals.general.AffinePolicies`).
    costs : tuple, optional
        :math:`(J^L, J^F)` of the play when the caller computed them with its
        checks (:class:`~stackopt.residuals.lq.PlayCheck`); default: from the game's cost methods.

    Returns
    -------
    Result
    """
    many = isinstance(u_follower, (list, tuple))
    if costs is None:
        costs = _costs(game, x, u_leader, u_follower, many)
    # A non-finite play makes the dynamics residual non-finite, which grade() rejects;
    # the costs can still overflow on their own.
    finite = math.isfinite(costs[0]) and all(map(math.isfinite,
                                                  costs[1] if many else (costs[1],)))
    status, message = grade(residuals, tol, strategy.status)
    if not finite and status.ok:
        status, message = Status.SOLVER_ERROR, "the play has non-finite numbers (overflow)"
    stats = strategy.stats
    stats.extra["accuracy"] = message or "ok"
    if follower_unique is False and status.ok:
        warn(f"{stats.backend} backend: the follower's best response is not unique; "
             "reporting the one the leader planned for (optimistic convention)")
    if status is not Status.OPTIMAL:
        warn(f"{stats.backend} backend: status {status.value}: {message}")
    if not status.ok:
        stats.extra["rejected"] = {"x": x, "u_leader": u_leader, "u_follower": u_follower,
                                   "K_leader": K_leader, "K_follower": K_follower}
        x, u_leader, u_follower = (_nan_like(a) for a in (x, u_leader, u_follower))
        K_leader, K_follower = _nan_like(K_leader), _nan_like(K_follower)
        costs = (float("nan"), [float("nan")] * len(u_follower) if many else float("nan"))
    return Result(x=x, u_leader=u_leader, u_follower=u_follower,  # type: ignore[arg-type]
                  leader_cost=costs[0],
                  follower_cost=costs[1], status=status, info=info,  # type: ignore[arg-type]
                  K_leader=K_leader, K_follower=K_follower,  # type: ignore[arg-type]
                  residuals=residuals, stats=stats,
                  follower_unique=follower_unique, tol=tol,
                  policy_dynamics=policy_dynamics if status.ok else None,
                  k_leader=k_leader if status.ok else None,
                  k_follower=k_follower if status.ok else None,
                  follower_cross=follower_cross if status.ok else None)


def _nan_like(a: Any) -> Any:
    """NaN arrays of the shapes of ``a`` (an array, a list of them, or None)."""
    if a is None:
        return None
    if isinstance(a, (list, tuple)):
        return [np.full_like(item, np.nan) for item in a]
    return np.full_like(a, np.nan)


__all__ = ["failed", "finish", "grade"]
