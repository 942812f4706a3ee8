r"""Realizing an open-loop strategy on a convex or nonlinear game: the TRUE followers' play.

The TRUE follower's response to the announced plan is its own problem at the
fixed plan, solved by the backend's responder; the play the leader
anticipated is kept where it is optimal for the TRUE follower too (the
optimistic convention), and the response is checked against independent
re-solves from several starts (``follower_global_gap``).  With k followers,
their Nash response.  Graded by :mod:`stackopt.pipeline.grading`.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import numpy as np

from ..games.lqgame import LQGame
from ..lq.olse import olse_controls
from ..lq.ops import ConditioningWarning
from ..lq.response import nash_open_loop
from ..lq.rollout import follower_gradient
from ..residuals import follower_key, of_cost, of_play, relative, worst
from ..residuals.general import nonlinear_dynamics_residual
from ..residuals.lq import dynamics_residual, follower_open_loop_residuals
from ..result import Result, Status
from ..strategy import (
    OPEN_LOOP,
    FloatArray,
    Responder,
    Strategy,
    verification_starts,
)
from .grading import (
    failed,
    finish,
)


def violation(model: Any, x: FloatArray, u_own: FloatArray, time_offset: int = 0, *,
              u_leader: FloatArray | None = None, u_follower: FloatArray | None = None) -> float:
    r"""A player's constraint violation, "play" scaling (:func:`~stackopt.residuals.of_play`).

    ``u_leader`` and ``u_follower`` (the whole play) are needed by a model
    with joint constraints.
    """
    return of_play(model.violation(x, u_own, time_offset, u_leader=u_leader,
                                   u_follower=u_follower), x, u_own)


def lq_reducible(game: Any, belief: Any) -> bool:
    """Whether the leader's problem against ``belief`` is an unconstrained LQ OLSE."""
    return (not game.time_varying and game.leader.quadratic is not None
            and not game.leader.has_constraints and belief.quadratic is not None
            and not belief.has_constraints)


#: A responder's name of its solve's constraint rows -> the residual's name (the rows
#: are a KKT residual in the "cost" scaling, not the play's "feasibility").
_KKT_ROWS = {"follower_feasibility": "follower_kkt_feasibility"}


def _global_gap(game: Any, respond: Responder, u_leader: FloatArray, x0: FloatArray,
                x: FloatArray, u_follower: FloatArray) -> float:
    r"""How much better than the reported response the follower does from other starts.

    The follower's problem is re-solved from :data:`VERIFY_STARTS` seeded
    starting points spread over scales :math:`10^{0..3} \max(1, |u^F|)` (inside
    finite bounds); the gap is :math:`(J^F - \min_k J^F_k)^+ / \max(|J^F|, 1)`.
    A convex follower has gap 0 up to the solver's accuracy; a non-convex one
    whose reported response is only a local minimum has a positive gap.
    """
    m = game.m_follower
    lo, hi = game.follower.bounds_over(m, game.horizon, game.time_offset)
    J = float(game.follower_cost(x, u_leader, u_follower))
    best = J
    for guess in verification_starts(u_follower, lo, hi):
        xk, uk, status, _, _ = respond(u_leader, x0, guess)
        if status.ok:
            best = min(best, float(game.follower_cost(xk, u_leader, uk)))
    return of_cost(max(J - best, 0.0), J)


def realize_convex(game: Any, x0: FloatArray, strategy: Strategy, *, tol: float,
                   **responses: Any) -> Result:
    r"""Realize an open-loop plan on a convex or nonlinear game (the TRUE follower(s) respond).

    One follower: ``_realize_convex_follower`` (``belief`` and
    ``respond``: the believed model and the TRUE follower's solve, with the
    optimistic convention between its anticipated and solved responses and
    the global check of a non-quadratic follower); a sequence of k followers:
    ``_realize_convex_followers`` (``nash`` and ``best``: the TRUE
    followers' Nash response, whose leader-cost objective is the optimistic
    convention, and each follower's best response to the others).  The
    backends respond with different solves for the two, so the
    realizations take different callbacks; their checks are named and
    scaled alike (:data:`~stackopt.residuals.RESIDUALS`).

    Parameters
    ----------
    game : ConvexGame or NonlinearGame
    x0 : ndarray, shape (n,)
    strategy : Strategy
        Open loop, with the anticipated play when the backend has it
        (follower fields stacked with k followers).
    tol : float
    **responses
        ``belief`` and ``respond`` for one follower, ``nash`` and ``best``
        for a sequence.

    Returns
    -------
    Result
    """
    if game.has_follower_sequence:
        return _realize_convex_followers(game, x0, strategy, tol=tol, **responses)
    return _realize_convex_follower(game, x0, strategy, tol=tol, **responses)


def _realize_convex_follower(game: Any, x0: FloatArray, strategy: Strategy, *, belief: Any,
                             respond: Responder, tol: float) -> Result:
    r""":func:`realize_convex` with one follower (the TRUE follower responds).

    The TRUE follower's response: for an unconstrained quadratic follower on
    time-invariant dynamics, the anticipated play when the leader planned
    against the truth and that play passes the follower's KKT check (it is
    then THE best response), else its Riccati closed-loop law (stable, exact);
    otherwise ``respond``, the backend's convex solve of the follower's own
    problem (its shooting states are the play).  A quadratic follower's
    response is unique (:math:`R^F \succ 0`).  For any other follower the
    optimistic convention applies: when the anticipated response is feasible
    for the TRUE follower and its TRUE cost is within ``tol`` of the solved
    response's, the anticipated one is played; ``follower_unique`` is False
    when the two differ (and None when they agree: not determined).

    On a :class:`~stackopt.NonlinearGame` the follower's problem is not convex:
    ``respond`` (started from the anticipated response) finds a local minimum
    and its second-order check (``follower_second_order``) is graded; the
    response is not unique in general, so the optimistic convention applies,
    and there is no global check.

    Checks added to the backend's leader residuals: ``leader_plan`` (when the
    leader's problem is an unconstrained LQ OLSE: the plan's distance to the
    closed form of :func:`stackopt.lq.olse.olse_controls`), the follower's
    optimality (its KKT residuals, and
    ``follower_optimality_gap`` when the anticipated response is played,
    ``follower_global_gap`` for a non-quadratic follower: see
    :func:`_global_gap`),
    ``leader_feasibility`` (the plan on the anticipated states),
    ``leader_realized_feasibility`` (on the realized states; see
    :data:`OUTCOMES`), ``follower_feasibility`` (:func:`violation` on the
    play; the responder's own constraint rows are its
    ``follower_kkt_feasibility``) and ``dynamics``.

    Parameters
    ----------
    game : ConvexGame or NonlinearGame
    x0 : ndarray, shape (n,)
    strategy : Strategy
        Open-loop, with the anticipated play when the backend has it.
    belief : PlayerModel
        The follower model the leader planned against.
    respond : Responder
        The TRUE follower's convex solve, for followers that are not
        unconstrained quadratic.
    tol : float

    Returns
    -------
    Result
    """
    from ..games.nonlinear import NonlinearGame

    uL = strategy.u_leader
    assert uL is not None
    truth = game.follower
    residuals = dict(strategy.leader_residuals)
    unique: bool | None = True
    # Nonlinear dynamics: the follower's problem is not convex, its response is local.
    local = isinstance(game, NonlinearGame)
    with np.errstate(all="ignore"):
        if not local and lq_reducible(game, belief):
            lqg = LQGame(game.A, game.B_leader, game.B_follower, game.leader.quadratic,
                         belief.quadratic, game.horizon)
            with warnings.catch_warnings():  # an internal check: its fallback is silent
                warnings.simplefilter("ignore", ConditioningWarning)
                exact, _ = olse_controls(lqg, x0)
            residuals["leader_plan"] = relative(uL - exact, exact)
        if not local and truth.quadratic is not None and not truth.has_constraints \
                and not game.time_varying:
            checked: dict[str, float] = {}
            x, uF, p = strategy.x, strategy.u_follower, strategy.costate
            if belief is truth and x is not None and uF is not None and p is not None:
                checked = follower_open_loop_residuals(game.A, game.B_follower,
                                                       truth.quadratic, x, uF, p)
            if not checked or not max(checked.values()) <= tol:
                play = nash_open_loop(game.A, game.B_leader, (game.B_follower,),
                                      (truth.quadratic,), uL, x0)
                x, uF = play.x, play.u_stacked
                checked = follower_open_loop_residuals(game.A, game.B_follower,
                                                       truth.quadratic, x, uF, play.p_stacked)
            assert x is not None and uF is not None
            residuals.update(checked)
        else:
            guess = strategy.u_follower
            x, uF, status, checked, report = respond(uL, x0, guess)
            strategy.stats.extra["follower_response"] = report
            if not status.ok:
                strategy.status = worst(strategy.status, status)
                return failed(game, OPEN_LOOP, strategy,
                              f"the TRUE follower's response failed ({report.get('raw_status')})")
            # The solve's own constraint rows are a KKT residual in the cost scaling (as
            # each follower's of a sequence): follower_feasibility is the play's violation.
            residuals.update((_KKT_ROWS.get(name, name), value)
                             for name, value in checked.items())
            if truth.quadratic is None and not local:
                residuals["follower_global_gap"] = _global_gap(game, respond, uL, x0, x, uF)
            # A quadratic follower (R positive definite) has one best response: it is
            # played.  Otherwise the anticipated response is played when it is optimal too.
            strict = truth.quadratic is not None and not local
            unique = True if strict else None
            xa, ua = strategy.x, strategy.u_follower
            if not strict and xa is not None and ua is not None:
                Ja = float(game.follower_cost(xa, uL, ua))
                Jr = float(game.follower_cost(x, uL, uF))
                gap = of_cost(Ja - Jr, Jr)
                if violation(truth, xa, ua, game.time_offset, u_leader=uL,
                             u_follower=ua) <= tol and gap <= tol:
                    if relative(ua - uF, ua, uF) > np.sqrt(tol):
                        unique = False
                    x, uF = xa, ua
                    residuals["follower_optimality_gap"] = max(gap, 0.0)
        xa = strategy.x if strategy.x is not None else x
        ua = strategy.u_follower if strategy.u_follower is not None else uF
        residuals["leader_feasibility"] = violation(game.leader, xa, uL, game.time_offset,
                                                    u_leader=uL, u_follower=ua)
        if xa is not x or ua is not uF:
            # The plan can hold on the anticipated play and fail on the real one when
            # the belief is wrong: a real outcome of the game, not a failed solve.
            residuals["leader_realized_feasibility"] = violation(
                game.leader, x, uL, game.time_offset, u_leader=uL, u_follower=uF)
        residuals["follower_feasibility"] = violation(truth, x, uF, game.time_offset,
                                                      u_leader=uL, u_follower=uF)
        residuals["dynamics"] = (nonlinear_dynamics_residual(game, x, uL, uF) if local else
                                 dynamics_residual(game.A, game.B_leader, game.B_follower,
                                                   x, uL, uF))
    return finish(game, OPEN_LOOP, strategy, x, uL, uF, residuals, tol, follower_unique=unique)


#: ``nash(u_leader, x0) -> (x, [u^1, ..., u^k], status, residuals, report)``: the TRUE
#: followers' Nash response to a fixed plan (a backend's solve of their stacked KKT system).
NashResponder = Callable[[FloatArray, FloatArray],
                         tuple[FloatArray, list[FloatArray], Status, dict[str, float],
                               dict[str, Any]]]


#: ``best(j, u_leader, controls, x0) -> (cost, status)``: follower j's optimal cost given
#: the plan and the others' controls, from its own problem (not its KKT system).
BestResponseCost = Callable[[int, FloatArray, list[FloatArray], FloatArray],
                            tuple[float, Status]]


def projected_gradient(A: FloatArray, B: FloatArray, model: Any, x: FloatArray,
                       u: FloatArray) -> float:
    r"""A box-bounded quadratic follower's first-order optimality at its controls, relative.

    With :math:`g_t = \partial J / \partial u_t` (the adjoint of
    :func:`stackopt.lq.rollout.follower_gradient`), optimality is :math:`g = 0`
    off the bounds, :math:`g \le 0` at an upper bound and :math:`g \ge 0`
    at a lower one; the residual is the largest violation relative to the
    gradient's terms :math:`2 R u_t` and :math:`2 B^\top p_{t+1}`.  A control
    counts as at a bound within ``BOUND_RTOL`` of the bound's scale.
    """
    cost = model.quadratic
    m = u.shape[1]
    grad = follower_gradient(A, B, cost, x, u)
    lower, upper = model.lower(m), model.upper(m)
    near = BOUND_RTOL * np.maximum(1.0, np.abs(np.concatenate([lower, upper])))
    at_upper = np.isfinite(upper) & (u >= upper - near[m:])
    at_lower = np.isfinite(lower) & (u <= lower + near[:m])
    violation_ = np.where(at_upper, np.maximum(grad, 0.0),
                          np.where(at_lower, np.maximum(-grad, 0.0), np.abs(grad)))
    own = 2.0 * u @ cost.R
    return relative(violation_, own, grad - own)


#: A bounded control counts as at its bound within this, relative to ``max(1, |bound|)``.
BOUND_RTOL = 1e-9


def _realize_convex_followers(game: Any, x0: FloatArray, strategy: Strategy, *,
                              nash: NashResponder, best: BestResponseCost,
                              tol: float) -> Result:
    r""":func:`realize_convex` with k followers (the TRUE followers respond).

    The play is the TRUE followers' Nash response to the plan from ``nash``
    (their stacked KKT system at the fixed plan, with the leader's cost as
    the objective, so that a non-unique response is the one best for the
    leader: the optimistic convention; ``follower_unique`` is None, not
    determined).  Each follower's optimality is then checked on its own
    problem given the plan and the others' realized controls:
    ``follower[j]_stationarity`` (:func:`projected_gradient` for a bounded
    quadratic follower on fixed matrices, else ``nash``'s own, with its other
    per-follower KKT residuals),
    ``follower[j]_optimality_gap`` is :math:`(J^j - J^{j*}) / \max(1, |J^{j*}|)`
    with :math:`J^{j*}` from ``best`` (infinite if that solve fails), and
    ``follower[j]_feasibility`` its constraint violation; plus
    ``leader_feasibility`` on the realized play and ``dynamics``.

    Parameters
    ----------
    game : ConvexGame or NonlinearGame
        With a sequence of followers (on a NonlinearGame each check is local:
        ``best`` is a local solve from the realized play).
    x0 : ndarray, shape (n,)
    strategy : Strategy
        Open loop, follower fields stacked.
    nash : NashResponder
    best : BestResponseCost
    tol : float

    Returns
    -------
    Result
        ``u_follower`` and ``follower_cost`` lists, one entry per follower.
    """
    from ..games.nonlinear import NonlinearGame

    uL = strategy.u_leader
    assert uL is not None
    residuals = dict(strategy.leader_residuals)
    with np.errstate(all="ignore"):
        x, us, status, checked, report = nash(uL, x0)
        strategy.stats.extra["followers_response"] = report
        if not status.ok:
            strategy.status = worst(strategy.status, status)
            return failed(game, OPEN_LOOP, strategy, f"the TRUE followers' Nash response "
                                                     f"failed ({report.get('raw_status')})")
        residuals.update(checked)
        for j, (model, u) in enumerate(zip(game.followers, us)):
            key = follower_key(j, "follower_stationarity")
            if key not in checked:  # a bounded quadratic follower on fixed matrices
                residuals[key] = projected_gradient(game.A, game.B_followers[j], model, x, u)
            own = float(model.segment(x, uL, u, 0, None, game.time_offset))
            optimal, br_status = best(j, uL, us, x0)
            gap = of_cost(own - optimal, optimal) if br_status.ok else float("inf")
            residuals[follower_key(j, "follower_optimality_gap")] = max(gap, 0.0)
            residuals[follower_key(j, "follower_feasibility")] = violation(
                model, x, u, game.time_offset, u_leader=uL, u_follower=u)
        stacked = np.hstack(us)
        residuals["leader_feasibility"] = violation(game.leader, x, uL, game.time_offset,
                                                    u_leader=uL, u_follower=stacked)
        residuals["dynamics"] = (nonlinear_dynamics_residual(game, x, uL, stacked)
                                 if isinstance(game, NonlinearGame)
                                 else game.dynamics_residual(x, uL, stacked))
    return finish(game, OPEN_LOOP, strategy, x, uL, us, residuals, tol, follower_unique=None)


__all__ = ["BOUND_RTOL", "BestResponseCost", "NashResponder", "lq_reducible",
           "projected_gradient", "realize_convex", "violation"]
