r"""The iterated-LQ iteration: feedback Stackelberg equilibria of convex and nonlinear games.

The algorithm (iterative LQ games, in the feedback Stackelberg pattern of the
paper): around the current trajectory :math:`(\bar x, \bar u^L, \bar u^F)`

1. linearize the dynamics (first order: their second derivatives are not
   used) and quadratize every player's cost (the full Hessian in
   :math:`(x, u^L, u^F)`, cross terms included) -- by CasADi functions built
   once per game (:mod:`stackopt.backends.ilq.derivatives`);
2. solve the LQ feedback Stackelberg game of that approximation with affine
   terms (:func:`stackopt.lq.affine.fse_affine`, the leader anticipating the
   follower's affine response);
3. roll the new policies out through the true dynamics, the feedforward
   terms scaled by a step :math:`\alpha \in \{1, 1/2, \dots\}` (a backtracking
   line search on the fixed-point measure below);
4. repeat until the fixed-point measure -- the feedforward terms
   :math:`\max(|k^L|, |k^F|) / \max(1, |\bar u|)` of the LQ solution around
   the current trajectory, i.e. how far that trajectory is from the rollout
   of its own LQ equilibrium -- is below ``tol / 10``.

A Levenberg-Marquardt term on the two inverted stage Hessians is used only
when an approximation is not strictly convex; an iterate with a non-zero
term is never returned as converged.  Constraints (input bounds, affine and
convex stage constraints of either player) enter each player's cost as an
augmented Lagrangian (PHR): an outer loop updates the multipliers and the
penalty until the violation is below ``tol``; the returned policies are the
fixed point of the game augmented with the final multipliers.  A bound the
equilibrium sits exactly on, with a vanishing multiplier (the leader placing
the follower at the switch of its response, common with binding follower
bounds), is a kink of the penalty where the LQ models flip between the row
on and off and the iteration cycles; when the iteration stalls, the rows at
or beyond their bounds are held as equalities of the augmented Lagrangian
(an active-set step, ``_clamped``), and a held row is released at a
multiplier update when its multiplier turns negative (a held row with a
negative multiplier is not converged).

Near the fixed point each iteration costs one LQ solve: the Anderson-mixed
step is solved first and taken when it decreases the measure, the full step
only when it does not.

The followers' controls are stacked, :math:`u^F = (u^1, \dots, u^k)`, the
two-player game being k = 1: the LQ step is :func:`~stackopt.lq.affine.fse_affine`
with one quadratic model per follower, in which the followers play a
simultaneous Nash at each stage, each seeing :math:`x_t` and :math:`u^L_t`
but not the others' controls of the stage (the information pattern of
:func:`stackopt.lq.fse.feedback_sweep`).  The derivatives are those of
:mod:`stackopt.backends.ilq.derivatives`, the starts (warm starts among them)
those of :mod:`stackopt.backends.ilq.starts`; the backend
(:class:`stackopt.backends.ilq.backend.ILQBackend`) computes the leader's
strategy against the believed followers by this iteration, and the shared
pipeline realizes the TRUE followers' response -- their own iterated-LQ
feedback response to the announced affine leader policy -- and checks the
fixed point independently.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ...lq.affine import (
    AffineFSE,
    LQApproximation,
    NotConvexError,
    fse_affine,
    one_follower_fse,
)
from ...residuals import relative
from ...residuals.general import AffinePolicies
from ...result import Status
from ..base import IterationLog
from .derivatives import PENALTY, Multipliers, Problem, StackedGame

FloatArray = NDArray[np.float64]

#: Raw outcomes of the iteration -> Status.
STATUS_MAP = {"converged": Status.OPTIMAL, "max_iter": Status.USER_LIMIT,
              "stalled": Status.SOLVER_ERROR, "diverged": Status.SOLVER_ERROR,
              "not_convex": Status.SOLVER_ERROR}

#: Iterations without a 10% decrease of the best fixed-point measure before giving up:
#: the iteration is a fixed-point iteration, not a descent method, and its fixed point
#: can repel (e.g. where a penalty's curvature changes fast along the leader's choices).
STALL_ITERATIONS = 25

DEFAULT_MAX_ITER = 200
#: The columns of an iteration's log line (:func:`iterate`).
LOG_COLUMNS = ("iter", "measure", "merit", "step", "regularization")
#: Trial steps of the line search (1, 1/2, ..., 1/32) before the trial of the smallest
#: measure is taken anyway: each trial costs an LQ solve, and on cold solves of the
#: collision problem (n = 12, 100 states at T = 20) twelve took a quarter more LQ solves
#: than six, with as many successes.
LINE_SEARCH_STEPS = 6

@dataclass
class Iterate:
    """A trajectory, the LQ solution around it and its fixed-point measure."""

    x: FloatArray
    u_leader: FloatArray
    u_follower: FloatArray
    approx: LQApproximation
    solution: AffineFSE
    measure: float
    regularization: float
    consistent: bool = True


@dataclass
class IterationReport:
    """How an iteration ended: the last iterate, its raw outcome and counts."""

    last: Iterate
    outcome: str
    iterations: int
    multipliers: dict[str, Multipliers] = field(default_factory=dict)
    violation: float = 0.0
    history: list[float] = field(default_factory=list)
    #: The mixing's last secant pairs at convergence (``Secants``; None otherwise).
    secants: Secants | None = None



def _solve_lq(approx: LQApproximation, leader: tuple[FloatArray, FloatArray] | None,
              reg: float) -> tuple[AffineFSE, float]:
    """:func:`fse_affine`, raising the regularization until the stage problems are convex.

    One follower: :func:`~stackopt.lq.affine.one_follower_fse` (the same recursion in
    fewer array operations), :func:`fse_affine` only where a stage fails (it raises
    the error of the first stage that does).
    """
    one = len(approx.follower_models) == 1
    while True:
        if one:
            fast = one_follower_fse(approx, None if leader is None else leader[0],
                                    None if leader is None else leader[1], reg)
            if fast is not None:
                return fast, reg
        try:
            if leader is None:
                return fse_affine(approx, regularization=reg), reg
            return fse_affine(approx, K_leader=leader[0], k_leader=leader[1],
                              regularization=reg), reg
        except NotConvexError:
            reg = max(1e-6, 10.0 * reg)
            if reg > 1e10:
                raise


def _measure(sol: AffineFSE, uL: FloatArray, uF: FloatArray, leader_fixed: bool) -> float:
    """The fixed-point measure: the feedforward terms relative to the controls (floor 1)."""
    scale = max(1.0, float(np.max(np.abs(uL), initial=0.0)),
                float(np.max(np.abs(uF), initial=0.0)))
    k = float(np.max(np.abs(sol.k_follower), initial=0.0))
    if not leader_fixed:
        k = max(k, float(np.max(np.abs(sol.k_leader), initial=0.0)))
    return k / scale


#: Below this fixed-point measure the line search asks for a decrease of the measure
#: itself; above, for a decrease of the players' summed costs.  (3e-2 took a third fewer
#: LQ solves on cold solves of the collision problem, but stalled the TRUE followers'
#: response on the three-unicycle game of the tests.)
LOCAL_MEASURE = 1e-2
#: Relative defect below which a starting trajectory counts as a rollout of the dynamics.
CONSISTENT = 1e-13


def _cost(it: Iterate, leader_fixed: bool) -> float:
    """The merit far from the fixed point: the players' summed (augmented) costs."""
    v = sum(m.value for m in it.approx.follower_models)
    return v if leader_fixed else v + it.approx.leader.value


#: Iterations back over which the non-monotone line search compares the merit.
NONMONOTONE = 5


def _merit(it: Iterate) -> float:
    sol = it.solution
    scale = max(1.0, float(np.max(np.abs(it.u_leader), initial=0.0)),
                float(np.max(np.abs(it.u_follower), initial=0.0)))
    return float(np.sqrt(np.sum(sol.k_leader ** 2) + np.sum(sol.k_follower ** 2))) / scale


def _accept(it: Iterate, cand: Iterate, alpha: float, target: float, leader_fixed: bool,
            local: bool, merits: list[float], merit: str) -> bool:
    r"""Whether the line search takes a trial step.

    The iteration is a fixed-point iteration, not a descent method: no single
    function decreases along it.  Far from the fixed point the merit is
    ``"costs"``, the players' summed costs (the iterated-LQ step is a
    descent direction of each player's own cost), or ``"steps"``, the
    2-norm of the feedforward terms, non-monotone over the last
    :data:`NONMONOTONE` iterations; near it, the fixed-point measure (which
    the iteration contracts there when the fixed point attracts).
    """
    if cand.measure <= target:
        return True
    if local:
        return bool(cand.measure < it.measure * (1 - 1e-4 * alpha))
    if merit == "steps":
        return _merit(cand) < max(merits[-NONMONOTONE:]) * (1 - 1e-4 * alpha)
    return _cost(cand, leader_fixed) < _cost(it, leader_fixed)


def deviation_leader(policy: tuple[FloatArray, FloatArray], x: FloatArray,
                      uL: FloatArray) -> tuple[FloatArray, FloatArray]:
    r"""An absolute leader policy :math:`u = k - K x` in deviations from a nominal."""
    K, k = policy
    return K, k - np.einsum("tij,tj->ti", K, x[:-1]) - uL


def _rollout(game: StackedGame, x0: FloatArray, it: Iterate, alpha: float,
             leader: tuple[FloatArray, FloatArray] | None, roller: Any = None
             ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The policies of an iterate through the true dynamics, feedforward scaled by ``alpha``."""
    sol = it.solution
    T = game.horizon
    if roller is not None:
        if leader is None:
            base, K, kL = it.u_leader, sol.K_leader, sol.k_leader
        else:  # the announced policy u = k - K x, written around the nominal
            K = leader[0]
            base, kL = leader[1] - np.einsum("tij,tj->ti", K, it.x[:-1]), 0 * sol.k_leader
        args = [x0, it.x.T, it.u_leader.T, it.u_follower.T, base.T, K.reshape(T, -1).T, kL.T,
                sol.P_state.reshape(T, -1).T, sol.P_leader.reshape(T, -1).T, sol.k_follower.T,
                alpha]
        X, UL, UF = roller(*args)
        return np.asarray(X).T, np.asarray(UL).T, np.asarray(UF).T
    x = np.empty_like(it.x)
    uL = np.empty_like(it.u_leader)
    uF = np.empty_like(it.u_follower)
    x[0] = x0
    for t in range(T):
        dx = x[t] - it.x[t]
        if leader is None:
            uL[t] = it.u_leader[t] + alpha * sol.k_leader[t] - sol.K_leader[t] @ dx
        else:  # the announced policy itself, not a step towards it
            uL[t] = leader[1][t] - leader[0][t] @ x[t]
        duL = uL[t] - it.u_leader[t]
        uF[t] = it.u_follower[t] + alpha * sol.k_follower[t] - sol.P_state[t] @ dx \
            - sol.P_leader[t] @ duL
        x[t + 1] = game.step(x[t], uL[t], uF[t], t)
    return x, uL, uF


def iterate(problem: Problem, game: StackedGame, x0: FloatArray, x: FloatArray,
            uL: FloatArray, uF: FloatArray, *, tol: float, max_iter: int,
            leader: tuple[FloatArray, FloatArray] | None = None,
            roles: tuple[str, ...] = ("leader", "follower"),
            merit: str = "costs",
            multipliers: dict[str, Multipliers] | None = None,
            penalty: tuple[float, float, float] = PENALTY,
            secants: Secants | None = None,
            log: IterationLog | None = None) -> IterationReport:
    """Iterated LQ to the fixed point, inside an augmented-Lagrangian loop on the constraints.

    Parameters
    ----------
    problem : Problem
    game : StackedGame
    x0 : ndarray
    x, uL, uF : ndarray
        The initial trajectory (need not satisfy the dynamics: the first
        approximation carries the defects).
    tol : float
        The pipeline's tolerance; the iteration stops at ``tol / 10``.
    max_iter : int
        Total LQ solves (iterations) over all outer loops.
    leader : tuple of ndarray, optional
        A fixed announced leader policy ``(K, k)`` (:math:`u^L = k - K x`):
        then the iteration is the follower's feedback best response to it.
    roles : tuple of str
        Whose constraints are enforced (the follower's only for a best response).
    merit : {"costs", "steps"}
        The line search's merit far from the fixed point (see ``_accept``).
    multipliers : dict, optional
        The augmented-Lagrangian state to start from (a warm start's: its
        multipliers and penalty); default none and the initial penalty.
    penalty : tuple of float
        The penalty's schedule (initial, growth, largest) of the multipliers
        started here (the backend's ``penalty`` option; ``multipliers`` carry
        their own).
    secants : Secants, optional
        A warm start's secant pairs (the report's ``secants`` of the solve
        it came from, on the same trajectory shapes): the Anderson mixing starts
        with them until the first line-search step or multiplier update.
    log : IterationLog, optional
        Gets a line per iteration (``LOG_COLUMNS``: the LQ solves so far,
        the fixed-point measure, the line search's steps merit, the step taken
        -- ``alpha``, or ``"accel"`` for the Anderson-mixed step -- and the
        regularization) and a note at each active-set step and multiplier update.

    Returns
    -------
    IterationReport
    """
    target = tol / 10
    mults = {r: Multipliers.zero(problem.players[r], penalty) for r in ("leader", "follower")}
    mults.update(multipliers or {})
    active = [r for r in roles if problem.players[r].p or problem.players[r].q]
    count, reg, clamps = 0, 0.0, 0
    history: list[float] = []
    record, since = float("inf"), 0

    def solve_at(x: FloatArray, uL: FloatArray, uF: FloatArray, reg: float) -> Iterate:
        approx = problem.approximate(x, uL, uF, mults)
        lead = None if leader is None else deviation_leader(leader, x, uL)
        sol, used = _solve_lq(approx, lead, reg)
        return Iterate(x, uL, uF, approx, sol, _measure(sol, uL, uF, leader is not None), used)

    try:
        it = solve_at(x, uL, uF, reg)
    except NotConvexError:
        return IterationReport(_empty_iterate(x, uL, uF), "not_convex", 0)
    # a warm start that is a rollout (to rounding) may be returned as it is
    it.consistent = bool(np.array_equal(x[0], x0)) and \
        relative(it.approx.c, x) <= CONSISTENT
    violation = 0.0
    mixing = _Anderson(secants)
    merits = [_merit(it)]
    while True:
        # inner loop: the fixed point of the current (augmented) game
        while True:
            history.append(it.measure)
            if it.regularization == 0.0 and it.measure <= target and it.consistent:
                outcome = "converged"
                break
            if count >= max_iter:
                return IterationReport(it, "max_iter", count, mults, violation, history)
            if it.measure < 0.9 * record:
                record, since = it.measure, 0
            elif since >= STALL_ITERATIONS:
                if not active or clamps >= CLAMPS:
                    return IterationReport(it, "stalled", count, mults, violation, history)
                # The fixed point sits at the kink of a penalty (a row at its bound with a
                # vanishing multiplier: the leader places the follower at its regime switch),
                # where the LQ models flip between the row on and off.  Active-set step: hold
                # the rows at (or beyond) their bounds as equalities; a held row whose
                # multiplier turns negative is released at the next multiplier update.
                clamps += 1
                for r in active:
                    mults[r] = _clamped(problem, it, r, mults[r])
                if log is not None:
                    log.note("stalled: the rows at their bounds held (active-set step)")
                record, since = float("inf"), 0
                mixing.reset()
                try:
                    it = solve_at(it.x, it.u_leader, it.u_follower, 0.0)
                except NotConvexError:
                    return IterationReport(it, "not_convex", count, mults, violation, history)
                continue
            since += 1
            count += 1
            alpha, best = 1.0, None
            local = it.measure <= LOCAL_MEASURE and it.regularization == 0.0
            full = None
            if local:
                step, full = _accelerated_step(game, x0, it, leader, mixing, solve_at,
                                               problem.dyn.roller, target)
                if step is not None:
                    it = step
                    if log is not None:
                        log(count, it.measure, _merit(it), "accel", it.regularization)
                    continue
            else:
                # the mixing history holds pairs (trajectory, its full step) of the local
                # phase; it stays valid across the local phase's damped steps
                mixing.reset()
            accepted = None
            for _ in range(LINE_SEARCH_STEPS):
                if full is not None and alpha == 1.0:
                    # the full step, solved just above
                    cand, trial = full, (full.x, full.u_leader, full.u_follower)
                else:
                    with np.errstate(all="ignore"):
                        trial = _rollout(game, x0, it, alpha, leader, problem.dyn.roller)
                    cand = None
                if cand is None and np.all(np.isfinite(trial[0])):
                    try:
                        cand = solve_at(*trial, max(0.0, it.regularization / 10)
                                        if it.regularization > 1e-6 else 0.0)
                    except NotConvexError:
                        cand = None
                    if cand is not None and np.isfinite(cand.measure):
                        if best is None or cand.measure < best.measure:
                            best = cand
                        if _accept(it, cand, alpha, target, leader is not None, local,
                                   merits, merit):
                            accepted = cand
                            break
                alpha /= 2
            if best is None:
                return IterationReport(it, "diverged", count, mults, violation, history)
            it = accepted if accepted is not None else best
            merits.append(_merit(it))
            if log is not None:
                log(count, it.measure, merits[-1], alpha if accepted is not None else "best",
                    it.regularization)
        if not active:
            return IterationReport(it, outcome, count, mults, 0.0, history, mixing.secants())
        violation = max(problem.violation(it.x, it.u_leader, it.u_follower, r) for r in active)
        slack = max(problem.complementarity(it.x, it.u_leader, it.u_follower, r, mults[r])
                    for r in active)
        scale = max(1.0, float(np.max(np.abs(it.x))),
                    float(np.max(np.abs(it.u_leader), initial=0.0)),
                    float(np.max(np.abs(it.u_follower), initial=0.0)))
        if violation / scale <= target and slack <= target:
            return IterationReport(it, "converged", count, mults, violation, history,
                                   mixing.secants())
        if log is not None:
            log.note(f"multipliers updated: violation {violation:.3e}, "
                     f"complementarity {slack:.3e}")
        for r in active:
            g, h = problem.players[r].constraints(it.x, it.u_leader, it.u_follower)
            mults[r] = mults[r].update(g, h)
            held = mults[r].clamp
            if held is not None:  # release held rows that pull the wrong way
                mults[r] = replace(mults[r], clamp=held & (mults[r].lam >= -target))
        record, since = float("inf"), 0
        mixing.reset()
        count += 1  # a multiplier update counts as an iteration: the outer loop ends too
        if count >= max_iter:
            return IterationReport(it, "max_iter", count, mults, violation, history)
        try:
            it = solve_at(it.x, it.u_leader, it.u_follower, 0.0)
        except NotConvexError:
            return IterationReport(it, "not_convex", count, mults, violation, history)


#: Active-set steps (rows held as equalities) an iteration may take after stalls.
CLAMPS = 4
#: A row within this of its bound (relative to max(1, |u|)) is held at a stall.
CLAMP_NEAR = 1e-3


def _clamped(problem: Problem, it: Iterate, role: str, mult: Multipliers) -> Multipliers:
    """``mult`` with the rows at (or near, or beyond) their bounds held as equalities.

    Near: within :data:`CLAMP_NEAR` of the bound, or within 0.1 with a positive
    multiplier (relative to max(1, |u|)).
    """
    g, _ = problem.players[role].constraints(it.x, it.u_leader, it.u_follower)
    scale = max(1.0, float(np.max(np.abs(it.u_leader), initial=0.0)),
                float(np.max(np.abs(it.u_follower), initial=0.0)))
    near = (g > -CLAMP_NEAR * scale) | (mult.lam > 0) & (g > -0.1 * scale)
    held = near if mult.clamp is None else np.asarray(mult.clamp | near)
    return replace(mult, clamp=held, lam=np.maximum(mult.lam, 0.0))


@dataclass(frozen=True)
class Secants:
    r"""Secant pairs of the fixed-point map: differences of iterates and of their images.

    Columns :math:`\Delta r_i = r_{i+1} - r_i` of the residuals
    :math:`r = \Phi(\tau) - \tau` and :math:`\Delta g_i` of the images
    :math:`\Phi(\tau)`, on the packed trajectories (``_pack``).  A converged
    solve's pairs describe the map near its fixed point; a re-solve from a
    moved initial state has nearly the same map (the state enters its
    rollouts only), so its mixing can start from them.  ``u_leader``: the
    leader's controls of the play they were taken around, by which a warm
    start is matched to them (:func:`~stackopt.backends.ilq.starts.warm_secants`).
    """

    dF: FloatArray
    dG: FloatArray
    u_leader: FloatArray | None = None


class _Anderson:
    r"""Anderson mixing of the fixed-point map :math:`\tau \mapsto \Phi(\tau)` on trajectories.

    Near the fixed point the iterated-LQ map contracts only linearly (its LQ
    approximations drop the dynamics' curvature), at rates near 1 on some
    games; mixing the last few rollouts removes the slow modes.  The mixed
    trajectory need not satisfy the dynamics: :func:`_accelerated_step` plays
    it through them (a rollout around it), as only rollouts are returned as
    converged.  ``seed``: a previous solve's secant pairs, used (oldest
    first dropped) alongside the new ones until the first :meth:`reset`.
    """

    #: Pairs kept: 10 took fewer LQ solves than 5 or 3 on warm re-solves of the
    #: collision problem (the lstsq over the history costs little at these sizes);
    #: with a warm start's secant pairs, 15 took a seventh fewer than 10 at T = 50.
    depth = 15

    def __init__(self, seed: Secants | None = None) -> None:
        self.values: list[FloatArray] = []
        self.residuals: list[FloatArray] = []
        self.seed = seed

    def reset(self) -> None:
        """Forget the history (after a line-search step or a multiplier update)."""
        self.values.clear()
        self.residuals.clear()
        self.seed = None

    def secants(self) -> Secants | None:
        """The current history's secant pairs (None with fewer than two points)."""
        if len(self.values) < 2:
            return None
        return Secants(np.diff(np.array(self.residuals), axis=0).T,
                       np.diff(np.array(self.values), axis=0).T)

    def mix(self, tau: FloatArray, image: FloatArray) -> FloatArray | None:
        r"""Record :math:`\Phi(\tau)`; the mixed next point, or None without history."""
        self.values.append(image)
        self.residuals.append(image - tau)
        if len(self.values) > self.depth + 1:
            self.values.pop(0)
            self.residuals.pop(0)
        seed = self.seed
        if seed is not None and seed.dF.shape[0] != tau.size:
            seed = self.seed = None
        if len(self.values) < 2 and seed is None:
            return None
        dF = np.diff(np.array(self.residuals), axis=0).T
        dG = np.diff(np.array(self.values), axis=0).T
        if seed is not None:
            keep = max(0, self.depth - dF.shape[1])
            if keep == 0:
                self.seed = None
            else:
                dF = np.hstack([seed.dF[:, -keep:], dF])
                dG = np.hstack([seed.dG[:, -keep:], dG])
        gamma = np.linalg.lstsq(dF, self.residuals[-1], rcond=None)[0]
        mixed = image - dG @ gamma
        return mixed if np.all(np.isfinite(mixed)) else None


def _pack(x: FloatArray, uL: FloatArray, uF: FloatArray) -> FloatArray:
    return np.concatenate([x[1:].ravel(), uL.ravel(), uF.ravel()])


def _unpack(v: FloatArray, like: Iterate) -> tuple[FloatArray, FloatArray, FloatArray]:
    x = like.x.copy()
    nx, nL = x[1:].size, like.u_leader.size
    x[1:] = v[:nx].reshape(x[1:].shape)
    return x, v[nx:nx + nL].reshape(like.u_leader.shape), \
        v[nx + nL:].reshape(like.u_follower.shape)


#: The mixed step alone is taken when it at least halves the measure; a smaller
#: decrease solves the full step too (mixed points that barely decrease the measure,
#: taken one after another, stalled a constrained game with three unicycles).
MIXED_DECREASE = 0.5


def _accelerated_step(game: StackedGame, x0: FloatArray, it: Iterate,
                      leader: tuple[FloatArray, FloatArray] | None, mixing: _Anderson,
                      solve_at: Any, roller: Any,
                      target: float) -> tuple[Iterate | None, Iterate | None]:
    """The Anderson-mixed step, or the full one when it is better; None if neither decreases.

    Each candidate costs one LQ solve, so the mixed step is tried first and
    taken when it brings the measure below :data:`MIXED_DECREASE` times the
    current one (as near a fixed point that attracts: one LQ solve an
    iteration).  The mixed point is played through the dynamics around it
    (a rollout, which can be returned as converged).  The full step is solved
    when the mixed one does not decrease enough, or first when the iterate is
    below the target but no rollout (a warm start's trajectory: the full step
    can then be returned as converged), and the better one taken.
    Also returns the solved full step (None when it was not solved), which
    the line search takes as its first trial.
    """
    with np.errstate(all="ignore"):
        trial = _rollout(game, x0, it, 1.0, leader, roller)
    if not np.all(np.isfinite(trial[0])):
        return None, None
    mixed = mixing.mix(_pack(it.x, it.u_leader, it.u_follower), _pack(*trial))

    def solve_mixed() -> Iterate | None:
        if mixed is None:
            return None
        # the mixed point projected onto the rollouts: played through the true dynamics
        # by the current policies written around it (no feedforward), so that a mixed
        # step can be returned as converged (no last LQ solve of its full step)
        x, uL, uF = _unpack(mixed, it)
        with np.errstate(all="ignore"):
            point = _rollout(game, x0, replace(it, x=x, u_leader=uL, u_follower=uF), 0.0,
                             leader, roller)
        if not np.all(np.isfinite(point[0])):
            return None
        try:
            cand = solve_at(*point, 0.0)
        except NotConvexError:
            return None
        return cand if np.isfinite(cand.measure) else None

    cand = None
    if it.measure > target:
        cand = solve_mixed()
        if cand is not None and cand.measure < MIXED_DECREASE * it.measure:
            return cand, None
    try:
        plain = solve_at(*trial, 0.0)
    except NotConvexError:
        return None, None
    if plain.measure <= target:
        return plain, plain  # a converged rollout: nothing to mix
    best = plain
    if it.measure <= target:
        cand = solve_mixed()
    if cand is not None and cand.measure < plain.measure:
        best = cand
    if not best.measure < it.measure * (1 - 1e-4):
        return None, plain if np.isfinite(plain.measure) else None
    return best, plain


def _empty_iterate(x: FloatArray, uL: FloatArray, uF: FloatArray) -> Iterate:
    nan = float("nan")
    T, n = uL.shape[0], x.shape[1]
    z = np.zeros
    sol = AffineFSE(z((T, uL.shape[1], n)), z(uL.shape), z((T, uF.shape[1], n)),
                    z((T, uF.shape[1], n)), z((T, uF.shape[1], uL.shape[1])), z(uF.shape),
                    z((T + 1, n, n)), z((T + 1, n)), z((T + 1, n, n)), z((T + 1, n)),
                    z((T, uF.shape[1], n)), z((T, uF.shape[1], uL.shape[1])))
    return Iterate(x, uL, uF, None, sol, nan, 0.0)  # type: ignore[arg-type]


def response_play(rep: IterationReport) -> tuple[Any, ...]:
    """A best-response iteration as a ``FeedbackResponder``'s answer.

    ``(x, u_leader, u_follower, policies or None, status, report)``; the report's
    ``multipliers`` the augmented-Lagrangian state the response ended with (its
    constraints' multipliers, read by ``stackopt.sensitivity.ilq``).
    """
    last = rep.last
    return (last.x, last.u_leader, last.u_follower,
            policies_at(last) if last.approx is not None else None,
            STATUS_MAP.get(rep.outcome, Status.SOLVER_ERROR),
            {"raw_status": rep.outcome, "iterations": rep.iterations, "measure": last.measure,
             "multipliers": rep.multipliers})


def policies_at(it: Iterate) -> AffinePolicies:
    r"""The iterate's LQ-equilibrium policies in absolute form, around its trajectory.

    :math:`u^L = \bar k^L - K^L x` with :math:`\bar k^L = \bar u^L + K^L \bar x`, and
    :math:`u^F = \bar k^F - K^F (A x + B^L u^L) - D^x x - D^L u^L` with
    :math:`\bar k^F = \bar u^F + P^x \bar x + P^L \bar u^L`: the offsets
    absorb the nominal point, and the feedforward terms (below the
    tolerance at a fixed point) are left out, so that the policies replay the
    trajectory exactly.
    """
    sol, x = it.solution, it.x[:-1]
    kL = it.u_leader + np.einsum("tij,tj->ti", sol.K_leader, x)
    kF = it.u_follower + np.einsum("tij,tj->ti", sol.P_state, x) \
        + np.einsum("tij,tj->ti", sol.P_leader, it.u_leader)
    return AffinePolicies(K_leader=sol.K_leader, k_leader=kL, K_follower=sol.K_follower,
                          D_state=sol.D_state, D_leader=sol.D_leader, k_follower=kF,
                          A=it.approx.A, B_leader=it.approx.B_leader)


__all__ = ["DEFAULT_MAX_ITER", "STATUS_MAP", "Iterate", "IterationReport", "Secants",
           "deviation_leader", "iterate", "policies_at", "response_play"]
