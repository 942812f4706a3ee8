r"""Realizing a feedback strategy on a general game: affine policies and their fixed point.

The announced leader policy is played against the TRUE follower's (or the k
TRUE followers') own iterated-LQ feedback response, and the play is checked
as the fixed point of its LQ approximation (``leader_fixed_point``,
``follower_fixed_point``) and against the plan the leader anticipated.
Graded by :mod:`stackopt.pipeline.grading`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from ..games.lqgame import LQGame
from ..lq.fse import affine_feedback_rollout, feedback_sweep, fse
from ..lq.ops import is_affine
from ..lq.rollout import closed_loop, feedback_rollout
from ..residuals import follower_keys, relative, worst
from ..residuals.general import (
    AffinePolicies,
    fixed_point_residuals,
    nonlinear_dynamics_residual,
)
from ..result import Result
from ..strategy import (
    FEEDBACK,
    FloatArray,
    Strategy,
)
from .grading import (
    failed,
    finish,
)
from .realize_convex import (
    violation,
)

#: ``approximate(x, u_leader, u_follower, which)``: the LQ approximation of the
#: game around a trajectory, with the believed follower (``which="belief"``) or the
#: TRUE one (``"truth"``), constraints entered as the solver's augmented Lagrangian.
Approximator = Callable[[FloatArray, FloatArray, FloatArray, str], Any]


#: ``respond(policies) -> (x, u_leader, u_follower, follower policies, status, report)``:
#: the TRUE follower's feedback best response to the announced leader policy, rolled out.
FeedbackResponder = Callable[[AffinePolicies], tuple[Any, ...]]


def _feedback_plan_gap(game: Any, beliefs: tuple[Any, ...], x0: FloatArray,
                       policies: AffinePolicies, u_leader: FloatArray) -> float:
    r"""A feedback plan's distance to the LQ closed form, on a game that is exactly LQ.

    :math:`\max(\mathrm{rel}(K^L - K^{L\star}), \mathrm{rel}(u^L - u^{L\star}))`
    with the FSE against the believed followers and its anticipated play from
    ``x0`` (the offsets enter through the play): the k-follower recursion
    :func:`stackopt.lq.fse.feedback_sweep` (one follower is k = 1), or, where a
    cost has linear or cross terms (one follower: k followers' costs have
    none), :func:`stackopt.lq.fse.fse` with its offsets.
    """
    A, BL, BF = game.linear
    Bs = tuple(np.split(BF, np.cumsum(game.m_followers)[:-1], axis=1))
    leader, costs = game.leader.quadratic, tuple(b.quadratic for b in beliefs)
    sequence = game.has_follower_sequence
    # sequences where the annotations say one follower
    inputs: Any = list(Bs) if sequence else BF
    followers: Any = list(costs) if sequence else costs[0]
    lqg = LQGame(A, BL, inputs, leader, followers, game.horizon)
    if is_affine(leader, *costs):
        sol = fse(lqg)
        _, uL, _ = affine_feedback_rollout(lqg, x0, sol)
        K_leader = sol.K_leader
    else:
        swept = feedback_sweep(A, BL, Bs, leader, costs, game.horizon)
        _, uL, _ = feedback_rollout(
            lqg, x0, swept.K_leader, swept.K_followers,
            closed_loop(A, BL, BF, swept.K_leader, swept.K_followers))
        K_leader = swept.K_leader
    return max(relative(policies.K_leader - K_leader, K_leader), relative(u_leader - uL, uL))


def _unplayable(game: Any, strategy: Strategy,
                policies: AffinePolicies | None) -> Result | None:
    """The failed Result of feedback policies that cannot be realized, else None."""
    if policies is None or strategy.x is None or strategy.u_leader is None \
            or strategy.u_follower is None:
        return failed(game, FEEDBACK, strategy, "the solver computed no policy")
    if not strategy.status.ok:
        why = f"the iteration ended with {strategy.stats.raw_status}"
        reg = float(strategy.stats.extra.get("regularization", 0.0))
        if reg > 0.0:
            # the stage problems of the last iterate were not convex: name the likely cause
            why += (f": its stage problems needed regularization {reg:.3g} to be convex, so "
                    f"a player's cost is not convex in its own controls along the iterates")
        return failed(game, FEEDBACK, strategy, why)
    return None


def realize_feedback(game: Any, x0: FloatArray, strategy: Strategy,
                     policies: AffinePolicies | None, beliefs: tuple[Any, ...],
                     approximate: Approximator, respond: FeedbackResponder, *,
                     belief_is_truth: bool, tol: float) -> Result:
    r"""Realize affine feedback policies on a general game (the TRUE followers respond).

    The leader's policy was computed against ``beliefs`` (one per follower)
    around the anticipated play (``strategy.x``, ``u_leader``,
    ``u_follower``; with k followers their fields are stacked,
    :math:`u^F = (u^1, \dots, u^k)`, and so are the policies' follower rows).
    When ``belief_is_truth`` the anticipated play and follower policies are
    the realized ones; otherwise ``respond`` computes the TRUE followers'
    feedback response to the announced leader policy (one follower's best
    response, or k followers' stage-wise Nash response) and its play.

    Checks: ``leader_fixed_point`` (the leader's policy against the LQ FSE
    of the belief game's approximation around the anticipated play),
    ``follower_fixed_point`` (each TRUE follower's policy against the TRUE
    followers' LQ response to the leader's policy around the realized play;
    see :func:`~stackopt.residuals.general.fixed_point_residuals`), ``leader_feasibility`` (on the
    anticipated play), ``leader_realized_feasibility`` (on the realized one,
    when they differ), ``follower_feasibility`` (``violation``) and
    ``dynamics`` (:math:`x_{t+1} = f_t(x_t, u^L_t, u^F_t)`); follower ``j``
    of a sequence reports ``follower[j]_...``.  On a game that is exactly LQ
    (``is_lq``) with quadratic
    unconstrained beliefs, also ``leader_plan``: the leader's gains and
    anticipated controls against the closed form (``_feedback_plan_gap``),
    which does not trust the backend's approximation.

    Parameters
    ----------
    game : NonlinearGame
    x0 : ndarray, shape (n,)
    strategy : Strategy
        With the anticipated play; its status is the iteration's outcome.
    policies : AffinePolicies or None
        The leader's policy and the believed followers' (None: none computed).
    beliefs : tuple of PlayerModel
        One per follower.
    approximate : Approximator
        With one quadratic model per follower.
    respond : FeedbackResponder
    belief_is_truth : bool
    tol : float

    Returns
    -------
    Result
        For a sequence of followers ``u_follower``, ``follower_cost`` and
        ``K_follower`` are lists, one entry per follower; ``k_follower`` and
        ``follower_cross`` stacked (read through
        :meth:`~stackopt.Result.follower_policy` with the follower's index).
    """
    from ..lq.fse import split_rows

    if (refused := _unplayable(game, strategy, policies)) is not None:
        return refused
    xa, uLa, uFa = strategy.x, strategy.u_leader, strategy.u_follower
    assert policies is not None and xa is not None and uLa is not None and uFa is not None
    ms, sequence = game.m_followers, game.has_follower_sequence
    residuals = dict(strategy.leader_residuals)
    with np.errstate(all="ignore"):
        residuals.update(fixed_point_residuals(approximate(xa, uLa, uFa, "belief"), xa, uLa,
                                               uFa, policies, leader=True))
        if game.is_lq and all(b.quadratic is not None and not b.has_constraints
                              for b in beliefs):
            # The fixed point is graded on the backend's own approximation; on an LQ game
            # the closed form is a second path that catches a wrong approximation too.
            residuals["leader_plan"] = _feedback_plan_gap(game, beliefs, x0, policies, uLa)
        x, uL, uF, follower = xa, uLa, uFa, policies
        if not belief_is_truth:
            x, uL, uF, response, status, report = respond(policies)
            strategy.stats.extra["follower_response"] = report
            if not status.ok or response is None:
                strategy.status = worst(strategy.status, status)
                whose = "followers'" if sequence else "follower's"
                return failed(game, FEEDBACK, strategy, f"the TRUE {whose} response failed "
                                                        f"({report.get('raw_status')})")
            follower = response
        played = AffinePolicies(policies.K_leader, policies.k_leader, follower.K_follower,
                                follower.D_state, follower.D_leader, follower.k_follower,
                                follower.A, follower.B_leader)
        residuals.update(fixed_point_residuals(
            approximate(x, uL, uF, "truth"), x, uL, uF, played, leader=False,
            followers=tuple(zip(follower_keys(game, "follower_fixed_point"), ms))))
        offset = game.time_offset
        residuals["leader_feasibility"] = violation(game.leader, xa, uLa, offset)
        if x is not xa:
            residuals["leader_realized_feasibility"] = violation(game.leader, x, uL, offset)
        us = split_rows(uF, ms, axis=1)
        for key, model, u in zip(follower_keys(game, "follower_feasibility"), game.followers,
                                 us):
            residuals[key] = violation(model, x, u, offset)
        residuals["dynamics"] = nonlinear_dynamics_residual(game, x, uL, uF)
    K_follower = follower.K_follower
    return finish(game, FEEDBACK, strategy, x, uL, us if sequence else uF, residuals, tol,
                  K_leader=policies.K_leader,
                  K_follower=split_rows(K_follower, ms) if sequence else K_follower,
                  policy_dynamics=(follower.A, follower.B_leader), k_leader=policies.k_leader,
                  k_follower=follower.k_follower,
                  follower_cross=(follower.D_state, follower.D_leader))


__all__ = ["Approximator", "FeedbackResponder", "realize_feedback"]
