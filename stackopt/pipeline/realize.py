r"""Realize a leader strategy, check it and grade it: the pipeline every backend shares.

This module holds the entry point (:func:`realize`, :data:`REALIZERS`) and
the realizations of LQ games; the residual formulas are in
:mod:`stackopt.residuals`, the grading in :mod:`stackopt.pipeline.grading`, the
realizations of general games in :mod:`stackopt.pipeline.realize_convex` (open loop) and
:mod:`stackopt.pipeline.realize_feedback` (feedback).

A backend computes the leader's strategy only
(:class:`~stackopt.strategy.Strategy`): an
open-loop plan or feedback gains, the follower response it anticipated (under
its belief) and the residuals of the leader's own optimality conditions
against that belief.  :func:`realize` turns it into the :class:`~stackopt.Result`
the same way for every backend:

1. **The play.**  The TRUE follower's response to the announced strategy,
   the states and both costs, in a numerically stable form: the follower's
   Riccati closed-loop law for a quadratic follower (never an open-loop
   re-roll of the plans, which multiplies rounding by :math:`|A|^T` on
   unstable dynamics), the shooting states of a convex solve otherwise.
2. **The checks**, one set of residuals with one scaling
   (:func:`~stackopt.residuals.relative`):

   .. math::

       r = \frac{\max_i |e_i|}{\max(\max_j \max_i |a^{(j)}_i|,\ \mathrm{tiny})}

   for an equation :math:`e = \sum_j a^{(j)}` whose terms are :math:`a^{(j)}`
   (maxima over all stages), so that :math:`r \approx 10^{-16}` means exact to
   rounding, whatever the units.  They are the leader's conditions against
   its belief (from the backend), the TRUE follower's optimality at the
   realized play, every player's constraint violation and the dynamics.
3. **The grade** (:func:`~stackopt.pipeline.grading.grade`): ``optimal`` iff every residual
   is at most ``tol`` (:data:`~stackopt.residuals.DEFAULT_TOL`, the ``tol`` option of
   every backend);
   a residual above ``tol`` gives ``optimal_inaccurate``, above
   :data:`~stackopt.residuals.GROSS_TOL` ``infeasible`` (a constraint) or ``solver_error``
   (anything else but the :data:`~stackopt.residuals.OUTCOMES`); each with an
   :class:`~stackopt.InaccurateSolutionWarning` naming the residual and its
   value.  Non-finite numbers are ``solver_error``.  Only ``ok`` results
   carry numbers; the others carry NaN (the rejected play is kept in
   ``stats.extra["rejected"]``).

Non-unique follower responses follow the optimistic convention of bilevel
programming: among its optimal responses the follower plays the one the
leader planned for.  So when the anticipated response is optimal for the TRUE
follower (feasible, and as good as its best response to tolerance) it is the
reported play, and ``Result.follower_unique`` says whether another optimal
response exists (with a warning when it does).  The reported ``leader_cost``
is always the cost of the reported play.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from ..exceptions import GameError
from ..games.lqgame import LQGame
from ..games.quadratic import QuadraticCost
from ..lq.algebra import NASH_RCOND
from ..lq.fse import affine_feedback_rollout, feedback_sweep, follower_feedback_affine, split_rows
from ..lq.response import NashRiccati, followers_riccati, nash_open_loop
from ..lq.rollout import closed_loop, feedback_rollout
from ..residuals import follower_key, relative
from ..residuals.lq import (
    dynamics_residual,
    feedback_residuals,
    follower_feedback_residuals_affine,
    followers_feedback_residuals,
    followers_open_loop_residuals,
    play_check,
)
from ..result import Result
from ..strategy import FEEDBACK, OPEN_LOOP, FloatArray, Strategy
from .grading import failed, finish
from .realize_convex import realize_convex
from .realize_feedback import realize_feedback

_TINY = float(np.finfo(float).tiny)
_MAX = np.maximum.reduce
_EPS = float(np.finfo(float).eps)


# --------------------------------------------------------------------------
# LQ games: the play in closed-loop form
# --------------------------------------------------------------------------


def realize_lq(game: LQGame, x0: FloatArray, strategy: Strategy, *, belief_is_truth: bool,
               tol: float, nash_rcond: float | None = None,
               beliefs: tuple[QuadraticCost, ...] | None = None,
               riccati: NashRiccati | None = None, believed_riccati: NashRiccati | None = None,
               plan_tangent: tuple[float, FloatArray] | None = None) -> Result:
    r"""Realize a strategy on an :class:`~stackopt.LQGame`: the TRUE followers respond.

    One body for k followers (their Nash equilibrium among themselves); one
    follower is k = 1.  The strategy's follower fields stack the followers:
    ``u_follower`` (T, sum m_j), ``costate`` (T+1, k n), ``K_follower``
    (T, sum m_j, n), ``V_follower`` (T+1, n, n) for one follower and
    (T+1, k, n, n) for k.

    Open loop: the TRUE followers' response to the plan
    (:func:`stackopt.lq.response.nash_open_loop`), checked by every
    follower's KKT conditions (:class:`~stackopt.residuals.lq.PlayCheck`
    for one follower, which also costs the play;
    :func:`~stackopt.residuals.lq.followers_open_loop_residuals` for k).
    Feedback: the TRUE followers' response to the announced gains
    (:func:`stackopt.lq.fse.feedback_sweep`, whose k = 1 case is the
    follower's Riccati recursion) rolled out in closed loop, checked by
    every follower's DP equations; a strategy with ``V_leader`` has the
    leader's conditions checked in the same pass
    (:func:`~stackopt.residuals.lq.feedback_residuals`).  Costs with linear
    or cross terms (one follower): ``_realize_lq_feedback_affine``.

    The anticipated play (the planned gains) is the play when the leader
    planned against the truth and it passes the TRUE followers' checks, and
    the checks certify it: one follower's problem is strictly convex and its
    response map well conditioned, while with k >= 2 followers their
    response map can amplify rounding by :math:`10^{10}` and more, so the
    open-loop play is then always the followers' stable sweep, and the
    feedback gains are kept only with the stage systems' conditioning and
    the plan's sensitivity that the backend found (``nash_rcond``,
    ``plan_tangent``).  The rounding amplification of a Nash response,
    ``followers_sensitivity``, and the leader's anticipation of it,
    ``followers_anticipation``, are graded where the followers play a Nash
    game (k >= 2): one follower's response moves by at most a few unit
    roundoffs (:math:`\kappa\varepsilon \le 6 \cdot 10^{-15}` under either
    information structure on 300 random games with :math:`\rho(A)` up to
    3.5 and T up to 200), so the residual could not fail there.

    Parameters
    ----------
    game : LQGame
    x0 : ndarray, shape (n,)
    strategy : Strategy
    belief_is_truth : bool
        Whether the leader planned against every TRUE follower.
    tol : float
    nash_rcond : float, optional
        Feedback with ``belief_is_truth`` and k >= 2: the smallest reciprocal
        condition of the followers' stage systems the backend found while
        planning against them (:attr:`~stackopt.lq.fse.FollowersFSE.rcond`);
        None: the response is swept here, which checks them.
    beliefs : tuple of QuadraticCost, optional
        Open loop, k >= 2: the followers the leader planned against; with
        them and the anticipated controls, ``followers_anticipation`` is the
        anticipated controls' relative distance to those followers' Nash
        response to the plan.
    riccati : NashRiccati, optional
        Open loop, k >= 2: :func:`~stackopt.lq.response.nash_riccati` of the
        TRUE followers, when the caller has it.
    believed_riccati : NashRiccati, optional
        Open loop, k >= 2: that of the followers in ``beliefs``, when the caller has it.
    plan_tangent : tuple (float, ndarray), optional
        Feedback, k >= 2: the plan's sensitivity and leader-gain derivative
        (``sensitivity``, ``dK_leader`` of
        :func:`stackopt.lq.fse.feedback_sweep` with ``tangent``), which
        spares the response's sweep when the planned followers are the TRUE
        ones and carries the plan's sensitivity into the response's
        otherwise; None: the response's alone (the announced gains held fixed).

    Returns
    -------
    Result
        For a sequence of followers ``u_follower``, ``follower_cost`` and
        (feedback) ``K_follower`` are lists, one entry per follower, and the
        followers' residuals are named ``follower[j]_...``.  With k >= 2
        followers both information structures carry
        ``followers_sensitivity`` :math:`= \kappa\,\varepsilon`
        (:math:`\varepsilon` the unit roundoff), graded like every residual:
        OL :math:`\kappa` the gain of the plan -> play map (``_sensitivity``),
        FB the relative condition of the gains with respect to :math:`A`
        (``sensitivity`` of :func:`stackopt.lq.fse.feedback_sweep`),
        so that gains a rounding error of the data would move by more than
        ``tol`` are not ``optimal``.

    Raises
    ------
    stackopt.NashNotUnique
        If the TRUE followers' Nash response is not unique.
    """
    residuals = dict(strategy.leader_residuals)
    with np.errstate(all="ignore"):
        if strategy.info == OPEN_LOOP:
            return _realize_lq_open_loop(game, x0, strategy, residuals, belief_is_truth, tol,
                                         beliefs, riccati, believed_riccati)
        if strategy.affine is not None or not all(f.is_plain for f in game.followers):
            return _realize_lq_feedback_affine(game, x0, strategy, residuals,
                                               belief_is_truth, tol)
        return _realize_lq_feedback(game, x0, strategy, residuals, belief_is_truth, tol,
                                    nash_rcond, plan_tangent)


def _followers_output(game: LQGame, stacked: FloatArray, axis: int) -> Any:
    """The followers' stacked rows as the result carries them: a list for a sequence."""
    if game.has_follower_sequence:
        return split_rows(stacked, game.m_followers, axis=axis)
    return stacked


def _realize_lq_open_loop(game: LQGame, x0: FloatArray, strategy: Strategy,
                          residuals: dict[str, float], belief_is_truth: bool, tol: float,
                          beliefs: tuple[QuadraticCost, ...] | None,
                          riccati: NashRiccati | None,
                          believed_riccati: NashRiccati | None) -> Result:
    """:func:`realize_lq` under open loop (k followers, one is k = 1)."""
    A, BL, Bs, truth = game.A, game.B_leader, game.B_followers, game.followers
    nash = len(truth) > 1
    uL = strategy.u_leader
    assert uL is not None
    if nash:
        # The sweep of the TRUE followers gives their blocks for the checks too.
        ric = riccati if riccati is not None else followers_riccati(game, truth)
        blocks = ric.blocks

        def check(x: FloatArray, uF: FloatArray, p: FloatArray
                  ) -> tuple[dict[str, float], Any]:
            checked = followers_open_loop_residuals(blocks, x, uF, p)
            checked["dynamics"] = dynamics_residual(A, BL, blocks.BF, x, uL, uF)
            return checked, None
    else:
        ric, single = None, play_check(game, costate=True)

        def check(x: FloatArray, uF: FloatArray, p: FloatArray
                  ) -> tuple[dict[str, float], Any]:
            return single(x, uL, uF, p)
    x, uF, p = strategy.x, strategy.u_follower, strategy.costate
    checked: dict[str, float] = {}
    costs = None
    # With k >= 2 followers their whole-horizon KKT system is badly conditioned on
    # unstable dynamics (rcond ~ rho^-2T): an anticipated play can pass every KKT check
    # to 1e-13 and still be off by 10% (three followers, n = 5, rho = 2, T = 20), while
    # the sweep, whose pivots are well conditioned, agrees with the sparse KKT solve.
    if not nash and belief_is_truth and x is not None and uF is not None and p is not None:
        checked, costs = check(x, uF, p)
    if not checked or not max(v for k, v in checked.items() if k != "dynamics") <= tol:
        if nash:
            # the plan and a probe plan (see _sensitivity) as two columns of one solve
            plans = np.empty(uL.shape + (2,))
            plans[..., 0] = uL
            np.add(uL, _probe(uL), out=plans[..., 1])
            both = nash_open_loop(A, BL, Bs, truth, plans,
                                  np.repeat(x0[:, None], 2, axis=1), riccati=ric)
            x, uF, p = both.x[..., 0], both.u_stacked[..., 0], both.p_stacked[..., 0]
            residuals["followers_sensitivity"] = _sensitivity(
                both.x[..., 1], both.u_stacked[..., 1], x, uF)
        else:
            play = nash_open_loop(A, BL, Bs, truth, uL, x0)
            x, uF, p = play.x, play.u_stacked, play.p_stacked
        if nash and strategy.u_follower is not None and beliefs is not None:
            # The leader's plan against its belief, checked on the believed followers'
            # own response to it: where that response map is badly conditioned (a gain
            # of 1e13 seen, with pivots fine) a plan accurate to 1e-9 yields another
            # play than the one planned for.
            got, got_x = uF, x
            if not belief_is_truth:
                believed = nash_open_loop(A, BL, Bs, beliefs, uL, x0,
                                          riccati=believed_riccati, who="believed")
                got, got_x = believed.u_stacked, believed.x
            # scaled by the whole play (states too): followers that barely act would
            # make a relative difference of their controls alone noise
            residuals["followers_anticipation"] = relative(
                got - strategy.u_follower, strategy.u_follower, got,
                got_x if strategy.x is None else strategy.x)
        checked, costs = check(x, uF, p)
    assert x is not None and uF is not None
    residuals.update(checked)
    return finish(game, OPEN_LOOP, strategy, x, uL, _followers_output(game, uF, 1),
                  residuals, tol, costs=costs)


def _realize_lq_feedback(game: LQGame, x0: FloatArray, strategy: Strategy,
                         residuals: dict[str, float], belief_is_truth: bool, tol: float,
                         nash_rcond: float | None,
                         plan_tangent: tuple[float, FloatArray] | None) -> Result:
    """:func:`realize_lq` under feedback, costs without linear or cross terms."""
    A, BL, Bs, truth = game.A, game.B_leader, game.B_followers, game.followers
    nash = len(truth) > 1
    BF = np.hstack(Bs) if nash else Bs[0]
    KL = strategy.K_leader
    assert KL is not None
    KF, V, maps = strategy.K_follower, strategy.V_follower, strategy.closed_loop
    if KF is not None and maps is None:
        maps = closed_loop(A, BL, BF, KL, KF)
    # The leader's conditions (against the believed gains) are checked in one pass
    # with the follower's (feedback_residuals).
    leader = None
    if strategy.V_leader is not None:
        assert KF is not None and maps is not None
        leader = (KF, strategy.V_leader, maps[0])

    def check(KF: FloatArray, V: FloatArray, maps: tuple[FloatArray, FloatArray],
              leader: Any) -> dict[str, float]:
        if nash:
            return followers_feedback_residuals(game, truth, KF, V, maps)
        return feedback_residuals(game, KL, leader=leader, follower=(truth[0], KF, V, maps))

    # k >= 2: the planned gains are kept only with the stage systems' conditioning and the
    # plan's sensitivity the backend found (the sweep below finds both otherwise).
    kappa = None if plan_tangent is None else plan_tangent[0]
    certified = not nash or (kappa is not None and nash_rcond is not None
                             and nash_rcond >= NASH_RCOND)
    checked: dict[str, float] = {}
    if belief_is_truth and certified and KF is not None and V is not None \
            and maps is not None:
        checked = check(KF, V, maps, leader)
        leader = None
    if not checked or not max(v for k, v in checked.items() if k.startswith("follower")) <= tol:
        # The TRUE followers' response to the announced gains, with the derivative of the
        # plan (when given) carried on: kappa then covers plan and response.
        sol = feedback_sweep(
            A, BL, Bs, game.leader, truth, KL.shape[0], K_leader=KL, who="TRUE",
            tangent=nash, dK_leader=None if plan_tangent is None else plan_tangent[1])
        KF, V, kappa = sol.K_followers, sol.V_followers, sol.sensitivity
        if not nash:
            V = V[:, 0]
        maps = closed_loop(A, BL, BF, KL, KF)
        checked.update(check(KF, V, maps, leader))
    assert KF is not None and maps is not None
    residuals.update(checked)
    if nash:
        # The stage residuals cannot see an expanding backward recursion (they hold to
        # rounding on gains that a 1e-14 change of A moves by O(1)): its condition can.
        assert kappa is not None
        residuals["followers_sensitivity"] = kappa * _EPS
    x, uL, uF = feedback_rollout(game, x0, KL, KF, maps)
    if nash:
        costs = None
        residuals["dynamics"] = dynamics_residual(A, BL, BF, x, uL, uF)
    else:
        played, costs = play_check(game, costate=False)(x, uL, uF)
        residuals.update(played)
    return finish(game, FEEDBACK, strategy, x, uL, _followers_output(game, uF, 1), residuals,
                  tol, K_leader=KL, K_follower=_followers_output(game, KF, -2),
                  policy_dynamics=(A, BL), costs=costs)


def _realize_lq_feedback_affine(game: LQGame, x0: FloatArray, strategy: Strategy,
                                residuals: dict[str, float], belief_is_truth: bool,
                                tol: float) -> Result:
    """:func:`realize_lq` under feedback with affine policies (linear or cross cost terms).

    One follower (the costs of k followers have no such terms).
    """
    truth = game.follower
    KL = strategy.K_leader
    assert KL is not None
    planned = strategy.affine
    checked: dict[str, float] = {}
    if belief_is_truth and planned is not None:
        checked = follower_feedback_residuals_affine(game, truth, planned)
    if planned is not None and checked and max(checked.values()) <= tol:
        sol = planned
    else:
        sol = follower_feedback_affine(
            game, KL, None if planned is None else planned.k_leader, truth)
        checked = follower_feedback_residuals_affine(game, truth, sol)
    residuals.update(checked)
    x, uL, uF = affine_feedback_rollout(game, x0, sol)
    residuals["dynamics"] = dynamics_residual(game.A, game.B_leader, game.B_follower,
                                              x, uL, uF)
    assert sol.D_follower is not None
    return finish(game, FEEDBACK, strategy, x, uL, uF, residuals, tol, K_leader=KL,
                  K_follower=sol.K_follower, policy_dynamics=(game.A, game.B_leader),
                  k_leader=sol.k_leader, k_follower=sol.k_follower,
                  follower_cross=(sol.D_follower,
                                  np.zeros(sol.D_follower.shape[:2] + (game.m_leader,))))


#: Relative size of the plan perturbation that measures the OL response's sensitivity.
_PROBE = 1e-6


def _probe(u_leader: FloatArray) -> FloatArray:
    """A fixed plan perturbation of relative size :data:`_PROBE`."""
    scale = max(float(_MAX(np.abs(u_leader), axis=None, initial=0.0)), _TINY)
    return _PROBE * scale * np.cos(np.arange(u_leader.size) + 0.5).reshape(u_leader.shape)


def _sensitivity(x_moved: FloatArray, u_moved: FloatArray, x: FloatArray,
                 u_followers: FloatArray) -> float:
    r"""How far the followers' OL Nash play moves when the plan moves by a rounding error.

    :math:`\kappa\,\varepsilon` with :math:`\kappa` the relative gain of the
    response map measured along the perturbation :func:`_probe` (``x_moved``,
    ``u_moved``: the play against the perturbed plan; the map is affine, so
    the difference is exact up to rounding), the change of the states and
    the followers' controls over the size of the play (:func:`relative`), and
    :math:`\varepsilon` the unit roundoff.  With
    k >= 2 followers the map can amplify by :math:`10^{10}` to :math:`10^{54}`
    (measured on random games, mostly unstable ones; the sparse KKT solve of
    :mod:`stackopt.lq.reference` sees the same gains), and then no computed
    play is determined to ``tol``: this residual says so.
    """
    change = np.concatenate([(x_moved - x).ravel(), (u_moved - u_followers).ravel()])
    gain = relative(change, x, u_followers) / _PROBE
    return gain * _EPS if math.isfinite(gain) else float("inf")


def follower_lists(result: Result) -> Result:
    """The result of a two-player game as that of its one-element follower sequence.

    ``u_follower``, ``follower_cost`` and ``K_follower`` become one-element
    lists and the follower's residuals are named ``follower[0]_*``; every
    number is the same.
    """
    residuals = {(follower_key(0, k) if k.startswith("follower") else k): v
                 for k, v in result.residuals.items()}
    result.u_follower = [result.u_follower]  # type: ignore[assignment]
    result.follower_cost = [result.follower_cost]  # type: ignore[assignment]
    if result.K_follower is not None:
        result.K_follower = [result.K_follower]  # type: ignore[assignment]
    result.residuals = residuals
    return result


# --------------------------------------------------------------------------
# The one entry point: a strategy in, a graded Result out
# --------------------------------------------------------------------------

#: The realizers, by the ``kind`` a backend names in
#: :meth:`Strategy.realized_by <stackopt.strategy.Strategy.realized_by>`. One per game
#: type and information structure, for one follower or k alike.
REALIZERS: dict[str, Callable[..., Result]] = {
    "lq": realize_lq, "convex": realize_convex, "feedback": realize_feedback}


def realize(strategy: Strategy, tol: float) -> Result:
    r"""Realize a backend's strategy against the TRUE follower(s), check and grade it.

    Parameters
    ----------
    strategy : Strategy
        A backend's :meth:`~stackopt.backends.Backend.plan`, with its
        :class:`~stackopt.strategy.Realization` (or its failure).
    tol : float
        The largest relative residual of an ``optimal`` result.

    Returns
    -------
    Result
        The realized play; ``planned_leader_cost`` the leader's cost on the
        play it anticipated (:func:`planned_leader_cost`; on an LQ game
        planned against the TRUE followers, whose response is unique and is
        what the leader anticipated, the realized cost).
    """
    how = strategy.realization
    if how is None:
        raise GameError("a backend's plan must name its realization (Strategy.realized_by)")
    if how.kind == "failed":
        return failed(how.game, strategy.info, strategy, strategy.failure or "not computed")
    result = REALIZERS[how.kind](how.game, how.x0, strategy, tol=tol, **how.arguments)
    if result.status.ok:
        anticipated = (strategy.x, strategy.u_leader, strategy.u_follower)
        played = (result.x, result.u_leader, result.u_follower)
        if math.isfinite(strategy.planned_leader_cost):
            result.planned_leader_cost = strategy.planned_leader_cost
        elif (how.kind == "lq" and how.arguments["belief_is_truth"]) or all(
                isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and np.array_equal(a, b)
                for a, b in zip(anticipated, played)):
            # the play the leader anticipated is the one realized: the TRUE followers' unique
            # response of an LQ game, graded against the anticipated one when it was not kept
            result.planned_leader_cost = result.leader_cost
        else:
            result.planned_leader_cost = planned_leader_cost(how.game, how.x0, strategy)
        if strategy.follower_unique is not None:
            result.follower_unique = strategy.follower_unique
    return result


def anticipated_feedback_play(game: Any, x0: FloatArray, strategy: Strategy
                              ) -> tuple[FloatArray, FloatArray, FloatArray]:
    r"""The play an LQ feedback strategy anticipated: its policies against the believed follower.

    .. math::

        u^L_t = k^L_t - K^L_t x_t, \qquad
        u^F_t = k^F_t - K^F_t (A x_t + B^L u^L_t) - D^F_t x_t, \qquad
        x_{t+1} = A x_t + B^L u^L_t + B^F u^F_t

    (offsets and :math:`D^F` zero without linear or cross terms; with k
    followers :math:`B^F` and :math:`u^F` stack theirs).
    """
    A, BL = game.A, game.B_leader
    BF = np.hstack(game.B_followers) if getattr(game, "has_follower_sequence", False) \
        else game.B_follower
    KL, KF = strategy.K_leader, strategy.K_follower
    assert KL is not None and KF is not None
    aff = strategy.affine
    T = KL.shape[0]
    x = np.empty((T + 1, A.shape[0]))
    uL = np.empty((T, KL.shape[1]))
    uF = np.empty((T, KF.shape[1]))
    x[0] = x0
    for t in range(T):
        uL[t] = -KL[t] @ x[t]
        if aff is not None and aff.k_leader is not None:
            uL[t] += aff.k_leader[t]
        seen = A @ x[t] + BL @ uL[t]
        uF[t] = -KF[t] @ seen
        if aff is not None and aff.k_follower is not None:
            uF[t] += aff.k_follower[t]
        if aff is not None and aff.D_follower is not None:
            uF[t] -= aff.D_follower[t] @ x[t]
        x[t + 1] = seen + BF @ uF[t]
    return x, uL, uF


def planned_leader_cost(game: Any, x0: FloatArray, strategy: Strategy) -> float:
    r"""The leader's ANTICIPATED cost of a strategy: its own cost on the play it planned for.

    The backend's ``strategy.planned_leader_cost`` when it set one, else the
    leader's cost :math:`J^L_{0:T}` on the anticipated play (``strategy.x``,
    ``u_leader``, ``u_follower``); an LQ feedback strategy without one is
    rolled out against the believed follower (:func:`anticipated_feedback_play`).
    NaN when nothing was anticipated.
    """
    if math.isfinite(strategy.planned_leader_cost):
        return strategy.planned_leader_cost
    x, uL, uF = strategy.x, strategy.u_leader, strategy.u_follower
    if strategy.info == FEEDBACK and x is None and strategy.K_follower is not None:
        with np.errstate(all="ignore"):
            x, uL, uF = anticipated_feedback_play(game, x0, strategy)
    if x is None or uL is None or uF is None or len(x) != len(uL) + 1:
        return float("nan")
    with np.errstate(all="ignore"):
        try:
            return float(game.leader_cost(x, uL, uF))
        except (FloatingPointError, OverflowError):
            return float("inf")


__all__ = ["REALIZERS", "anticipated_feedback_play", "follower_lists", "planned_leader_cost",
           "realize", "realize_lq"]
