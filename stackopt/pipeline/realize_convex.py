r"""Realizing an open-loop strategy on a convex or nonlinear game: the TRUE followers' play.

One realization for k >= 1 followers (one follower is k = 1): the TRUE
followers' response to the announced plan (their Nash response; one
follower's own problem), in closed form where their problem is LQ, else by
the backend's responder; the play the leader anticipated is kept where it is
optimal for every TRUE follower too (the optimistic convention); each
follower is checked on its own problem, a non-quadratic one against
re-solves from several starts (the global check).  Graded by
:mod:`stackopt.pipeline.grading`.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np

from ..exceptions import GameError
from ..games.lqgame import LQGame
from ..games.pricing import pricing_of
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
    BestResponseCost,
    FloatArray,
    Responder,
    Strategy,
    best_from_starts,
)
from .grading import (
    failed,
    finish,
)
from .priced import dual_feasibility, played_game


def violation(model: Any, x: FloatArray, u_own: FloatArray, time_offset: int = 0, *,
              u_leader: FloatArray | None = None, u_follower: FloatArray | None = None) -> float:
    r"""A player's constraint violation, "play" scaling (:func:`~stackopt.residuals.of_play`).

    ``u_leader`` and ``u_follower`` (the whole play) are needed by a model
    with joint constraints.
    """
    return of_play(model.violation(x, u_own, time_offset, u_leader=u_leader,
                                   u_follower=u_follower), x, u_own)


def lq_reducible(game: Any, beliefs: tuple[Any, ...]) -> bool:
    """Whether the leader's problem against ``beliefs`` is one follower's unconstrained LQ OLSE."""
    return (len(beliefs) == 1 and not game.time_varying and game.leader.quadratic is not None
            and not game.leader.has_constraints and beliefs[0].quadratic is not None
            and not beliefs[0].has_constraints)


def realize_convex(game: Any, x0: FloatArray, strategy: Strategy, *, beliefs: tuple[Any, ...],
                   respond: Responder, best: BestResponseCost | None = None,
                   tol: float) -> Result:
    r"""Realize an open-loop plan on a convex or nonlinear game: the TRUE followers respond.

    One body for k >= 1 followers, one follower being k = 1.  The play is the
    TRUE followers' response to the plan:

    - where their problem is LQ (every TRUE follower quadratic and
      unconstrained, time-invariant linear dynamics): the anticipated play
      when the leader planned against the truth and it passes each
      follower's KKT check (it is then THE response), else their Nash
      response in closed form (:func:`stackopt.lq.response.nash_open_loop`,
      unique); each follower's ``follower_stationarity`` and
      ``follower_costate`` (:func:`~stackopt.residuals.lq.follower_open_loop_residuals`);
    - otherwise ``respond``, the backend's solve of the TRUE followers'
      problems at the fixed plan (their stacked KKT system for k >= 2, with
      the leader's cost as the objective; one follower's own problem), from
      the anticipated controls, and its residuals.

    Each follower j is then checked on its own problem (residuals named by
    :func:`~stackopt.residuals.follower_key` with k >= 2, plain with one
    follower):

    - ``follower_stationarity``: ``respond``'s, else
      :func:`projected_gradient` (a bounded quadratic follower on fixed matrices);
    - the optimistic convention: the anticipated play is played instead of
      the solved one when it is feasible for every TRUE follower and each
      follower's TRUE cost on it is within ``tol`` of its best response to
      the others' anticipated controls (with one follower: the solved
      response), ``follower_optimality_gap``
      :math:`(J^j - J^{j*})^+ / \max(1, |J^{j*}|)`; ``follower_unique`` is
      then False when the two plays differ.  An anticipated cost below the
      solved one by more than ``tol`` is an impossible response (an
      infeasible point its rows' values do not show, as a degenerate
      ``y**2 <= 0``): the solved response is played, and the anticipated
      one's distance to it in the follower's variables graded,
      ``follower_response_error``
      :math:`\|u^j - u^{j*}\|_\infty / \max(1, \|u^j\|_\infty)`.  With one
      follower whose solved response is a strict minimum (the responder's
      ``report["unique"]``: its Lagrangian's Hessian positive definite on its
      active rows, so on a convex problem its only minimum) there is no
      second response: the solved one is played, ``follower_unique`` is
      True, and with the truth as belief the anticipated play's distance is
      ``follower_response_error`` (a cost within ``tol`` allows
      :math:`\sqrt{tol}` in the variables, and the leader's cost moves with
      them);
    - with k >= 2, whose response is their joint solve and not each one's
      own problem: ``follower_optimality_gap`` of the played control against
      ``best`` (infinite if that solve fails);
    - the global check of a non-quadratic follower of a convex game, whose
      convexity is only sampled: with one follower ``follower_global_gap``
      :math:`(J^F - \min_k J^F_k)^+ / \max(|J^F|, 1)` over re-solves from
      several starts (:func:`~stackopt.strategy.best_from_starts`; a convex
      follower has gap 0 up to the solver's accuracy, a local minimum a positive one), with k >= 2
      inside ``best`` (from the same starts); none where the responder
      checked the convexity exactly (its report's ``"convexity"`` is
      ``"exact"``: functions of degree two at most in the follower's
      variables, whose Hessians are constant);
    - ``follower_feasibility``: :func:`violation` on the play (a responder's
      own constraint rows are its ``follower_kkt_feasibility``);
    - a :class:`~stackopt.Bilevel` leader of the follower's multipliers
      (:func:`~stackopt.games.pricing.pricing_of`): its functions evaluated at
      the multipliers the backend planned with
      (:func:`~stackopt.pipeline.priced.played_game`), and those graded as
      KKT multipliers of the TRUE follower at the realized play,
      ``follower_dual_feasibility``
      (:func:`~stackopt.pipeline.priced.dual_feasibility`).

    One follower's quadratic response is unique (:math:`R^F \succ 0`):
    ``follower_unique`` True and no optimistic convention; otherwise it is
    None (not determined) unless the convention played another response.
    On a :class:`~stackopt.NonlinearGame` the followers' problems are not
    convex: ``respond`` finds a local response whose second-order check
    (``follower_second_order``) is graded, there is no global check and
    ``best`` is a local solve from the realized play.

    The leader's checks added to the backend's: ``leader_plan`` (one
    follower, the leader's problem an unconstrained LQ OLSE: the plan's
    distance to :func:`stackopt.lq.olse.olse_controls`),
    ``leader_feasibility`` (the plan on the anticipated play),
    ``leader_realized_feasibility`` (on the realized play when it differs;
    see :data:`~stackopt.residuals.OUTCOMES`) and ``dynamics``.

    Parameters
    ----------
    game : ConvexGame or NonlinearGame
    x0 : ndarray, shape (n,)
    strategy : Strategy
        Open loop, with the anticipated play when the backend has it
        (follower fields stacked with k followers).
    beliefs : tuple of PlayerModel
        The follower models the leader planned against, one per follower
        (the TRUE model itself where it planned against the truth).
    respond : Responder
        The TRUE followers' response ``(u_leader, x0, guess) -> (x, u_follower
        stacked, status, residuals, report)``.
    best : BestResponseCost, optional
        Follower j's best response cost; required with k >= 2 (with one
        follower its own problem is ``respond``'s: :func:`~stackopt.strategy.best_from_starts`).
    tol : float

    Returns
    -------
    Result
        ``u_follower`` and ``follower_cost`` lists with a sequence of followers.
    """
    from ..games.nonlinear import NonlinearGame

    uL = strategy.u_leader
    assert uL is not None
    pricing = pricing_of(game)
    if pricing is not None:  # the leader's functions at the multipliers it planned with
        game, duals = played_game(pricing, game, strategy)
    # Nonlinear dynamics: the followers' problems are not convex, their responses local.
    local = isinstance(game, NonlinearGame)
    truths, ms = game.followers, game.m_followers
    # the followers' input matrices (linear dynamics only)
    Bs: tuple[Any, ...] = (None,) * len(truths) if local else game.B_followers
    sequence = game.has_follower_sequence
    joint = len(truths) > 1  # the response is the followers' joint solve

    def key(j: int, name: str) -> str:
        return follower_key(j, name) if sequence else name

    def split(stacked: FloatArray) -> list[FloatArray]:
        return np.split(stacked, np.cumsum(ms)[:-1], axis=1) if joint else [stacked]

    if best is None:
        if joint:
            raise GameError("realize_convex needs the followers' best responses (best) "
                            "with several followers")
        best = best_from_starts(game, respond)
    residuals = dict(strategy.leader_residuals)
    unique: bool | None = True
    xa, ua = strategy.x, strategy.u_follower
    with np.errstate(all="ignore"):
        if not local and lq_reducible(game, beliefs):
            lqg = LQGame(game.A, game.B_leader, game.B_follower, game.leader.quadratic,
                         beliefs[0].quadratic, game.horizon)
            with warnings.catch_warnings():  # an internal check: its fallback is silent
                warnings.simplefilter("ignore", ConditioningWarning)
                exact, _ = olse_controls(lqg, x0)
            residuals["leader_plan"] = relative(uL - exact, exact)
        if not local and not game.time_varying and all(
                t.quadratic is not None and not t.has_constraints for t in truths):
            costs = tuple(t.quadratic for t in truths)

            def kkt(x: FloatArray, us: list[FloatArray], ps: list[FloatArray]
                    ) -> dict[str, float]:
                return {key(j, name): value
                        for j, (B, c, u, p) in enumerate(zip(Bs, costs, us, ps))
                        for name, value in follower_open_loop_residuals(
                            game.A, B, c, x, u, p).items()}

            checked: dict[str, float] = {}
            x, uF, p = xa, ua, strategy.costate
            if all(b is t for b, t in zip(beliefs, truths)) and x is not None \
                    and uF is not None and p is not None:
                checked = kkt(x, split(uF), np.split(p, len(truths), axis=1))
            if not checked or not max(checked.values()) <= tol:
                play = nash_open_loop(game.A, game.B_leader, Bs, costs, uL, x0)
                x, uF = play.x, play.u_stacked
                checked = kkt(x, list(play.u), list(play.p))
            assert x is not None and uF is not None
            residuals.update(checked)
            us = split(uF)
        else:
            x, uF, status, checked, report = respond(uL, x0, ua)
            # () -> whether the solved response is a strict minimum (one follower)
            strict_minimum = report.pop("unique", None)
            strategy.stats.extra["followers_response" if joint
                                 else "follower_response"] = report
            if not status.ok:
                strategy.status = worst(strategy.status, status)
                who = "followers' Nash response" if joint else "follower's response"
                return failed(game, OPEN_LOOP, strategy,
                              f"the TRUE {who} failed ({report.get('raw_status')})")
            residuals.update(checked)
            us = split(uF)
            for j, (model, B, u) in enumerate(zip(truths, Bs, us)):
                if key(j, "follower_stationarity") not in residuals:
                    # a bounded quadratic follower on fixed matrices
                    residuals[key(j, "follower_stationarity")] = projected_gradient(
                        game.A, B, model, x, u)
            # One quadratic follower (R positive definite) has one best response: it is
            # played.  Otherwise the anticipated play is played when it is optimal too.
            strict = not joint and truths[0].quadratic is not None and not local
            unique = True if strict else None
            if not joint and truths[0].quadratic is None and not local \
                    and report.get("convexity") != "exact":
                # the global check, on the solved response (its convexity is only sampled)
                own = float(game.follower_cost(x, uL, uF))
                optimal, _ = best(0, uL, us, x0)
                residuals["follower_global_gap"] = of_cost(max(own - optimal, 0.0), own)
            played = False  # the anticipated play, by the optimistic convention
            if not strict and xa is not None and ua is not None and xa is not x:
                anticipated, gaps = split(ua), []
                solved = split(uF)
                for j, (model, u) in enumerate(zip(truths, anticipated)):
                    own = float(model.segment(xa, uL, u, 0, None, game.time_offset))
                    # with one follower its best response is the solved one
                    optimal, br_status = (best(j, uL, anticipated, x0) if joint else (
                        float(model.segment(x, uL, uF, 0, None, game.time_offset)),
                        Status.OPTIMAL))
                    gap = of_cost(own - optimal, optimal) if br_status.ok else float("inf")
                    if not (violation(model, xa, u, game.time_offset, u_leader=uL,
                                      u_follower=u) <= tol and gap <= tol):
                        break
                    error = of_cost(float(np.max(np.abs(u - solved[j]), initial=0.0)),
                                    float(np.max(np.abs(u), initial=0.0)))
                    if gap < -tol:
                        # cheaper than the TRUE follower's best: the leader planned on an
                        # impossible response; the solved one is played
                        residuals[key(j, "follower_response_error")] = error
                        break
                    if not joint and strict_minimum is not None and strict_minimum():
                        # The TRUE response is the one minimum: it is played.  A play only
                        # within tol of it in cost is not a second response (a cost gap of
                        # tol allows sqrt(tol) in the variables, and the leader's cost moves
                        # with them); its distance is the plan's error when the leader
                        # believed the truth.
                        unique = True
                        if beliefs[0] is truths[0]:
                            residuals["follower_response_error"] = error
                        break
                    gaps.append(max(gap, 0.0))
                else:
                    # floored at 1, as the play scaling: two responses near 0 (at a
                    # cone's apex, ~1e-11 and ~1e-10) agree to the solvers' accuracy
                    if relative(ua - uF, ua, uF, 1.0) > np.sqrt(tol):
                        unique = False
                    x, uF, us, played = xa, ua, anticipated, True
                    residuals.update((key(j, "follower_optimality_gap"), gap)
                                     for j, gap in enumerate(gaps))
            for j, (model, u) in enumerate(zip(truths, us)):
                if joint and not played:
                    # the joint solve is not each follower's own problem: its best response
                    own = float(model.segment(x, uL, u, 0, None, game.time_offset))
                    optimal, br_status = best(j, uL, us, x0)
                    gap = of_cost(own - optimal, optimal) if br_status.ok else float("inf")
                    residuals[key(j, "follower_optimality_gap")] = max(gap, 0.0)
        xp = xa if xa is not None else x
        up = ua if ua is not None else uF
        residuals["leader_feasibility"] = violation(game.leader, xp, uL, game.time_offset,
                                                    u_leader=uL, u_follower=up)
        if xp is not x or up is not uF:
            # The plan can hold on the anticipated play and fail on the real one when
            # the belief is wrong: a real outcome of the game, not a failed solve.
            residuals["leader_realized_feasibility"] = violation(
                game.leader, x, uL, game.time_offset, u_leader=uL, u_follower=uF)
        for j, (model, u) in enumerate(zip(truths, us)):
            residuals[key(j, "follower_feasibility")] = violation(
                model, x, u, game.time_offset, u_leader=uL, u_follower=u)
        residuals["dynamics"] = (nonlinear_dynamics_residual(game, x, uL, uF) if local else
                                 dynamics_residual(game.A, game.B_leader,
                                                   np.concatenate(Bs, axis=-1), x, uL, uF))
        if pricing is not None:
            residuals["follower_dual_feasibility"] = dual_feasibility(pricing, uL[0], uF[0],
                                                                      duals)
    return finish(game, OPEN_LOOP, strategy, x, uL, us if sequence else uF, residuals, tol,
                  follower_unique=unique if not joint else (False if unique is False else None))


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


__all__ = ["BOUND_RTOL", "lq_reducible",
           "projected_gradient", "realize_convex", "violation"]
