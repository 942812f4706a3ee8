r"""QP backend: the belief's affine best response substituted, the leader's QP by cvxpy/Clarabel.

Formulation.  A quadratic follower model (the belief) without inequality
constraints has an affine best response to the leader's whole plan, and it is
characterized exactly by linear equations: its first-order conditions, which
are necessary and sufficient (convex, :math:`R \succ 0`).  With
:math:`\lambda_{t+1}` the multiplier of the dynamics at step t and
:math:`\nu_t` that of the belief's equality rows :math:`C_x x_t + C_u u^F_t = d`:

.. math::

    2 R u^F_t + B^{F\top}_t \lambda_{t+1} + C_u^\top \nu_t = 0, \quad
    2 Q x_t - \lambda_t + A_t^\top \lambda_{t+1} + C_x^\top \nu_t = 0\ (1 \le t < T),
    \quad 2 Q_T x_T = \lambda_T.

Substituting the BR thus means adding these rows to the leader's convex QP,
written in multiple-shooting form (states are variables, the dynamics are
equality constraints), its own bounds and linear rows included:

.. math::

    \min\ \|S_{Q_T} x_T\|^2 + \sum_{t=0}^{T-1} \|S_Q x_t\|^2 + \|S_R u^L_t\|^2
    \quad \text{s.t.}\quad x_0 = \xi,\ x_{t+1} = A_t x_t + B^L_t u^L_t + B^F_t u^F_t,\
    \text{the rows above},\ \text{leader constraints},

with :math:`S^\top S` the leader's weights.  Why this and not the dense map
:math:`\mathbf u^F = \hat G \mathbf u^L + \hat H x_0` of the paper as a
Parameter: the map is a nonlinear function of the belief's (Q, R) (so it
would have to be recomputed in numpy, :math:`O(T^3)`, at every re-solve) and
dense (a :math:`m_F T \times m_L T` block in the KKT matrix), and its
prediction matrices :math:`A^k` are badly conditioned for unstable A.  The
rows above are linear in the belief's data, so (Q, R, Q_T) are themselves
Parameters, every product is ``Parameter @ Variable`` and the problem is DPP
(asserted); everything stays sparse and :math:`O(T)`.  It is compiled once
per structure (sizes, horizon, time-variation, constraint pattern) and
re-solved for new :math:`x_0`, belief, dynamics or weights without
recompiling.

Accuracy.  Clarabel runs at 1e-12 tolerances; when a constrained QP has
inequality rows its interior-point solution is then polished on its active
set (:func:`~stackopt.backends.qp.polish.polish_system`: a sparse KKT solve, with a few active-set
corrections if needed, kept only if feasible, with multipliers of the right
sign and not worse), which makes active bounds exact even when the controls
are tiny at the scale of the states (where an interior-point method with
absolute tolerances cannot resolve them).  Since the polish then decides the
answer, such QPs are first solved by a cheaper screening pass
(:data:`~stackopt.backends.qp.compile.SCREENING_SOLVER_OPTIONS`) that only has
to find the active set; the full-tolerance solve runs only when that pass or
its polish fails.  A
re-solve of the same system (another :math:`x_0`) first tries the active set
of its previous verified polish without any interior-point pass
(:func:`~stackopt.backends.qp.polish.warm_polish`: kept only when feasible with
multipliers of the right sign, i.e. at the QP's KKT point).  Re-solves
of the same system polish by a Schur complement on a factorization kept
across calls (:class:`~stackopt.backends.qp.polish.SchurPolish`) instead of one
sparse LU per active set.

Modules, one concern each: :mod:`~stackopt.backends.qp.system` (the game's
data in numpy, the substituted KKT systems), :mod:`~stackopt.backends.qp.polish`
(their exact solves on an active set),
:mod:`~stackopt.backends.qp.compile` (the DPP cvxpy problems, cached per
structure, solved by cvxpy's public CLARABEL interface),
:mod:`~stackopt.backends.qp.bilevel` (static bilevel problems) and this one
(the follower's response, the backend).

The reported ``u_follower`` is the TRUE follower's best response to the
leader's plan: the closed-form Riccati response for an unconstrained
follower (:func:`response_map`, cached), else the follower's own QP of
:func:`follower_response_qp` (bounds, inequality and equality rows).

Several followers (an open-loop game with a sequence of them that is exactly
LQ): :func:`~stackopt.backends.qp.backend.plan_qp` substitutes the believed
followers' stacked stationarity rows jointly
(:func:`~stackopt.backends.qp.system.leader_system` with a sequence of beliefs,
:func:`~stackopt.backends.qp.backend.followers_plan`) and solves the resulting
equality-constrained QP by its KKT system; the TRUE followers' Nash response
is played (:func:`stackopt.pipeline.realize.realize_lq`).  Why not the
compiled problem and Clarabel, as for one follower: the QP then has no
inequality row, so the interior-point method only approximates what one
sparse LU (kept per game data, a re-solve from another :math:`x_0` one
back-substitution) gives exactly; measured on bench_followers' games (n = 8,
k = 2), a Clarabel solve of the smaller one-follower QP with the two
followers' inputs stacked already takes 5.1 ms at T = 10 and 16.4 ms at
T = 100, against 0.84 ms and 3.4 ms for the whole k-follower solve (plan,
realization and grade).  And the realization: the k followers' sweep
(:func:`stackopt.pipeline.realize.realize_lq`) grades how sensitive their
Nash response is to the plan (``followers_sensitivity``,
``followers_anticipation``), which the convex realization does not.
"""

from __future__ import annotations

import functools
import importlib.util
import time
import warnings
import weakref
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ...cache import digest
from ...exceptions import GameError
from ...games.bilevel import Bilevel
from ...games.cones import cone_refusal
from ...games.convex import ConvexGame, as_convex
from ...games.lqgame import LQGame
from ...games.player import PlayerModel
from ...games.quadratic import QuadraticCost
from ...lq.response import nash_open_loop
from ...residuals import DEFAULT_TOL, check_tol
from ...result import SolverStats, Status
from ...strategy import Strategy
from ..base import (
    check_max_iter,
    check_options,
    check_warm_start,
    lq_beliefs,
    lq_followers_game,
    plan_lq_followers,
)
from .compile import (
    Solved,
    belief_equality_pattern,
    belief_values,
    build_follower,
    build_leader,
    cached_compiled,
    constraint_pattern,
    cost_values,
    dynamics_values,
    own_values,
    run_polished,
)
from .polish import equality_solve, polish_system, warm_polish
from .system import (
    Dynamics,
    QPCaches,
    cached_leader_system,
    check_substitutable,
    follower_stationarity,
    follower_system,
    leader_system,
    quadratic_of,
)

FloatArray = NDArray[np.float64]

OPEN_LOOP = "open_loop"


def clear_cache() -> None:
    """Empty the caches of the registry's qp backend (:meth:`QPBackend.clear_cache`)."""
    _registry_caches().clear()


def _registry_caches() -> QPCaches:
    """The caches of the registry's qp backend, for the functions called without one."""
    from .. import get_backend

    backend = get_backend("qp")
    assert isinstance(backend, QPBackend)
    return backend.caches


# --------------------------------------------------------------------------
# The follower's constrained best response
# --------------------------------------------------------------------------

def _leader_plan(game: ConvexGame, u_leader: ArrayLike) -> FloatArray:
    try:
        uL = np.array(u_leader, dtype=float)
    except (TypeError, ValueError) as exc:
        raise GameError(f"u_leader must be numeric ({exc})") from None
    shape = (game.horizon, game.m_leader)
    if uL.size != shape[0] * shape[1] or uL.ndim > 2:
        raise GameError(f"u_leader has shape {uL.shape}, expected {shape}")
    uL = uL.reshape(shape)
    if not np.all(np.isfinite(uL)):
        raise GameError("u_leader has non-finite entries (NaN or inf)")
    return uL


def _follower_model(game: ConvexGame, follower: Any) -> PlayerModel:
    if isinstance(follower, QuadraticCost):
        follower = PlayerModel.from_quadratic(follower, "follower")
    model = game.check_belief(follower, "follower")
    quadratic_of(model, "follower")
    return model


def _solve_follower(caches: QPCaches, game: ConvexGame, dyn: Dynamics, model: PlayerModel,
                    uL: FloatArray, x0: FloatArray, options: dict[str, Any],
                    polish: bool = True) -> tuple[FloatArray, Status, str]:
    """The follower's QP at the plan ``uL``: (u_follower (T, m_F), status, raw status)."""
    cost = quadratic_of(model, "follower")
    n, mF, T = game.n, game.m_follower, game.horizon
    pattern = constraint_pattern(model, mF)
    affine = not cost.is_plain
    compiled, _ = cached_compiled(
        caches, ("follower", n, mF, T, dyn.time_varying, pattern, affine),
        lambda: build_follower(n, mF, T, dyn.time_varying, pattern, affine))
    drive = np.einsum("tij,tj->it", dyn.B_leader, uL)
    refine = None
    # The polish systems (qp.system) hold the paper's costs only: with linear or
    # cross terms the interior-point solution at 1e-12 stands on its own.
    if polish and model.has_inequalities and not affine:
        system = follower_system(dyn, model, uL, x0)

        def refine(values: dict[str, Any]) -> FloatArray | None:
            return polish_system(system, np.concatenate(
                [np.asarray(values[k], dtype=float).T.ravel() for k in ("x", "u_follower")]))

    with compiled.lock:
        compiled.set(x0=x0, drive=drive, **dynamics_values(dyn, {"BF": dyn.B_follower}),
                     **cost_values(cost, affine), **own_values(model, mF, T, "F"))
        out = run_polished(compiled, options, refine)
    value = out.values["u_follower"]
    if not out.status.ok or value is None:
        return (np.full((T, mF), np.nan),
                out.status if not out.status.ok else Status.SOLVER_ERROR, out.raw)
    uF = np.asarray(value, dtype=float).T.copy()
    if out.polished is not None:
        uF = out.polished[system.offsets["u_follower"]].reshape(T, mF)
    return uF, out.status, out.raw


def follower_response_qp(game: LQGame | ConvexGame, u_leader: ArrayLike, x0: ArrayLike,
                         follower: PlayerModel | QuadraticCost | None = None, *,
                         polish: bool = True, caches: QPCaches | None = None,
                         **options: Any) -> tuple[FloatArray, Status]:
    r"""The best response of a constrained quadratic follower to a whole leader plan.

    .. math::

        \min_{u^F}\ x_T^\top Q_T x_T + \sum_{t=0}^{T-1} x_t^\top Q x_t + u^{F\top}_t R u^F_t
        \quad\text{s.t.}\quad x_{t+1} = A_t x_t + B^L_t u^L_t + B^F_t u^F_t,\
        \underline u \le u^F_t \le \overline u,\ C_x x_t + C_u u^F_t \le d\ (= d),

    solved by cvxpy/Clarabel; DPP, with :math:`x_0`, the plan's drive
    :math:`B^L_t u^L_t`, the dynamics, weights and constraint data as
    Parameters, compiled once per structure and cached.

    Parameters
    ----------
    game : LQGame or ConvexGame
        Supplies the dynamics (and the default follower).
    u_leader : array_like, shape (T, m_L)
        The announced leader plan.
    x0 : array_like, shape (n,)
    follower : PlayerModel or QuadraticCost, optional
        The responding model; default the game's TRUE follower.  It needs
        ``quadratic`` set and only bounds / :class:`~stackopt.LinearConstraint` rows.
    polish : bool
        Refine the interior-point solution on its active set (:func:`~.polish.polish_system`).
    **options
        Clarabel settings, passed through (see
        :data:`~stackopt.backends.qp.compile.DEFAULT_SOLVER_OPTIONS`).

    Returns
    -------
    u_follower : ndarray, shape (T, m_F)
        NaN unless ``status.ok``.
    status : Status
        ``infeasible`` if the follower's constraints cannot be met (no exception).
    """
    convex, _ = as_convex(game)
    model = _follower_model(convex, follower)
    uL = _leader_plan(convex, u_leader)
    x0v = convex.check_x0(x0)
    uF, status, raw = _solve_follower(_registry_caches() if caches is None else caches,
                                      convex, Dynamics.of(convex), model, uL, x0v, options,
                                      polish)
    if not status.ok:
        warnings.warn(f"follower_response_qp: cvxpy/Clarabel status {raw!r}; returning NaNs",
                      RuntimeWarning, stacklevel=2)
    return uF, status


# --------------------------------------------------------------------------
# The backend
# --------------------------------------------------------------------------

def _true_response(caches: QPCaches, game: ConvexGame, dyn: Dynamics, uL: FloatArray,
                   x0: FloatArray, options: dict[str, Any],
                   polish: bool) -> tuple[FloatArray, Status, str, str]:
    """The TRUE follower's BR to the plan: (u_follower, status, raw, method)."""
    model = game.follower
    if not model.has_constraints and model.quadratic is not None \
            and not model.quadratic.is_plain:
        # Linear or cross terms: the response is affine, not a map of (plan, x0).
        play = nash_open_loop(dyn.A, dyn.B_leader, (dyn.B_follower,), (model.quadratic,),
                              uL, x0)
        return play.u_stacked, Status.OPTIMAL, "closed_form", "riccati"
    if not model.has_constraints and model.quadratic is not None and model.quadratic.is_plain:
        M = cached_response_map(caches, dyn, model.quadratic)
        uF = (M @ np.concatenate([uL.reshape(-1), x0])).reshape(game.horizon, game.m_follower)
        return uF, Status.OPTIMAL, "closed_form", "riccati"
    uF, status, raw = _solve_follower(caches, game, dyn, model, uL, x0, options, polish)
    return uF, status, raw, "qp"


def response_map(dyn: Dynamics, cost: QuadraticCost) -> FloatArray:
    r"""The unconstrained follower's BR as one matrix: :math:`\mathbf u^F = M [\mathbf u^L; x_0]`.

    :func:`stackopt.lq.response.nash_open_loop` (per-step dynamics) run on the unit
    columns of :math:`w = [\mathbf u^L; x_0]` all at once: the plan of column
    :math:`j \le m_L T` is the j-th unit leader input with :math:`x_0 = 0`,
    the last n columns are the unit initial states with a zero plan.  Costs
    one backward and one forward pass; re-solves then need one matrix-vector
    product.

    Returns
    -------
    ndarray, shape (m_F T, m_L T + n)
    """
    T, n = dyn.horizon, dyn.A.shape[1]
    mL, mF = dyn.B_leader.shape[2], dyn.B_follower.shape[2]
    k = mL * T
    U = np.zeros((T, mL, k + n))
    for t in range(T):
        U[t, :, t * mL:(t + 1) * mL] = np.eye(mL)
    X0 = np.hstack([np.zeros((n, k)), np.eye(n)])
    u = nash_open_loop(dyn.A, dyn.B_leader, (dyn.B_follower,), (cost,), U, X0).u_stacked
    return u.reshape(T * mF, k + n)


def cached_response_map(caches: QPCaches, dyn: Dynamics, cost: QuadraticCost) -> FloatArray:
    """:func:`response_map`, reused while the dynamics and the cost are unchanged."""
    key = digest(dyn.A, dyn.B_leader, dyn.B_follower, cost.Q, cost.R, cost.Q_terminal)
    M, _ = caches.response_maps.get_or_build(key, lambda: response_map(dyn, cost))
    return M


def plan_qp(game: LQGame | ConvexGame, x0: ArrayLike, *, belief: Any = None,
            polish: bool = True, caches: QPCaches | None = None, **options: Any) -> Strategy:
    r"""The leader's open-loop plan: its QP with the beliefs' BR conditions substituted.

    One entry for k >= 1 followers.  One bare follower: the compiled DPP problem
    solved by Clarabel (and polished on its active set), realized by
    :func:`stackopt.pipeline.realize_convex.realize_convex`.  A sequence of
    believed followers (a game that is exactly LQ, the only one with several
    followers this backend accepts): :func:`followers_plan`, the same
    substituted QP (the stationarity rows of every follower,
    :func:`~stackopt.backends.qp.system.leader_system`) solved exactly by its
    KKT system, realized by the k followers' sweep
    (:func:`~stackopt.backends.base.plan_lq_followers`).

    Parameters
    ----------
    game : LQGame, ConvexGame or NonlinearGame
        Quadratic players; the leader may have bounds and linear rows, the
        TRUE follower too (its response is then :func:`follower_response_qp`).
        With several followers the game must be exactly LQ
        (:func:`~stackopt.backends.base.lq_followers_game`).
    x0 : array_like, shape (n,)
    belief : optional
        The follower model the leader plans against (default: the true
        follower): a QuadraticCost (LQGame) or PlayerModel (ConvexGame),
        quadratic, without inequality constraints; with several followers a
        sequence, one entry per follower (None for a TRUE one).
    polish : bool
        Refine the interior-point solutions of constrained QPs on their active
        sets (:func:`~.polish.polish_system`; kept only when it verifies), default True.
    caches : QPCaches, optional
        Where the compiled problems and systems are kept: the backend
        instance's (default: the registry's qp backend's).
    **options
        Clarabel settings, passed through unchanged.

    Returns
    -------
    Strategy
        Realized, checked and graded by the shared pipeline
        (:func:`stackopt.pipeline.realize_convex.realize_convex`): the leader's
        plan is graded on Clarabel's status and, where the leader's problem is
        an unconstrained LQ OLSE, on ``leader_plan``; the TRUE follower's
        ``follower_stationarity`` is its KKT residual with bounded
        least-squares multipliers, relative to its terms.
        ``stats.extra`` holds ``cached`` (no compilation), ``compilation_time``,
        the method of the true response, ``polished`` and, for a polished
        (constrained) QP, ``screening_fallback`` (the screening pass did not
        verify and the full-tolerance solve ran; ``iterations`` and
        ``solve_time`` then sum both passes) and ``warm_active_set`` (the
        active set of the previous solve of this system verified for this
        :math:`x_0`: the QP solved without Clarabel, see
        :func:`~stackopt.backends.qp.polish.warm_polish`).
    """
    caches = _registry_caches() if caches is None else caches
    if game.has_follower_sequence:
        # The leader's QP against a sequence of believed followers has no inequality
        # row (the game is exactly LQ): its KKT system, solved exactly, is 5-6 times
        # faster than a Clarabel solve (see the module doc), and it is realized by the
        # followers' sweep, which grades the sensitivity of their Nash response.
        # (stackopt.solve gives a one-element sequence to the backend as its bare
        # follower.)
        return plan_lq_followers(lq_followers_game(game), x0, lq_beliefs(game, belief),
                                 functools.partial(followers_plan, caches=caches),
                                 caches.compiled)
    convex, model = as_convex(game, belief)
    leader_cost_q = quadratic_of(convex.leader, "leader")
    quadratic_of(convex.follower, "follower")
    check_substitutable(model, "belief" if belief is not None else
                         "belief (by default the true follower)")
    x0v = convex.check_x0(x0)
    start = time.perf_counter()
    dyn = Dynamics.of(convex)
    n, mL, mF, T = convex.n, convex.m_leader, convex.m_follower, convex.horizon
    pattern, bpattern = constraint_pattern(convex.leader, mL), belief_equality_pattern(model)
    belief_cost = quadratic_of(model, "belief")
    affine = not (leader_cost_q.is_plain and belief_cost.is_plain)
    compiled, cached = cached_compiled(
        caches, ("leader", n, mL, mF, T, dyn.time_varying, pattern, bpattern, affine),
        lambda: build_leader(n, mL, mF, T, dyn.time_varying, pattern, bpattern, affine))
    refine = None
    # The polish systems hold the paper's costs only (see _solve_follower).
    if polish and convex.leader.has_inequalities and not affine:
        system = cached_leader_system(caches, dyn, convex.leader, model, x0v)

        def refine(values: dict[str, Any]) -> FloatArray | None:
            nus = [np.asarray(values[f"nu{k}"]) for k in range(len(bpattern))]
            return polish_system(system, np.concatenate(
                [np.asarray(values[k]).T.ravel() for k in ("x", "u_leader", "u_follower", "lam")]
                + ([np.vstack(nus).T.ravel()] if nus else [])))

    with compiled.lock:  # the system's factor caches are shared, as in the polish
        warm = warm_polish(system) if refine is not None and not options else None
        if warm is not None:
            # The previous solve's active set verified for this x0: the QP's KKT point.
            shapes = {"x": (T + 1, n), "u_leader": (T, mL), "u_follower": (T, mF)}
            plan = {k: warm[system.offsets[k]].reshape(shape).T for k, shape in shapes.items()}
            out = Solved(Status.OPTIMAL, "optimal (verified active set of the previous solve)",
                          {"solve_time": 0.0, "iterations": 0, "warm_active_set": True,
                           "screening_fallback": False}, plan, warm)
        else:
            compiled.set(x0=x0v, **dynamics_values(dyn, {"BL": dyn.B_leader,
                                                          "BF": dyn.B_follower}),
                         **belief_values(model, T, affine),
                         **cost_values(leader_cost_q, affine),
                         **own_values(convex.leader, mL, T, "L"))
            out = run_polished(compiled, options, refine)
    status, raw, values = out.status, out.raw, out.values
    stats = SolverStats("qp", method="belief_kkt_qp", raw_status=raw,
                        iterations=out.info.get("iterations"),
                        extra={"cached": cached, **out.info})
    if not status.ok or any(v is None for v in values.values()):
        stats.solve_time = time.perf_counter() - start
        failure = Strategy(OPEN_LOOP, stats, status=status if not status.ok
                           else Status.SOLVER_ERROR)
        return failure.failed_on(convex, f"leader QP status {raw!r}")
    uL = np.asarray(values["u_leader"], dtype=float).T.copy()
    x_pred = np.asarray(values["x"], dtype=float).T  # the states the leader plans on
    uF_pred = np.asarray(values["u_follower"], dtype=float).T.copy()
    polished = out.polished is not None
    if out.polished is not None:
        uL = out.polished[system.offsets["u_leader"]].reshape(T, mL)
        x_pred = out.polished[system.offsets["x"]].reshape(T + 1, n)
        uF_pred = out.polished[system.offsets["u_follower"]].reshape(T, mF)
    stats.extra.update(polished=polished)
    stats.solve_time = time.perf_counter() - start
    strategy = Strategy(OPEN_LOOP, stats, u_leader=uL, x=x_pred, u_follower=uF_pred,
                        status=status)

    def respond(u_leader: FloatArray, x0: FloatArray, guess: FloatArray | None
                ) -> tuple[FloatArray, FloatArray, Status, dict[str, float], dict[str, Any]]:
        uF, f_status, f_raw, f_method = _true_response(caches, convex, dyn, u_leader, x0,
                                                       options, polish)
        report: dict[str, Any] = {"raw_status": f_raw, "method": f_method}
        if not f_status.ok:
            return np.zeros(0), uF, f_status, {}, report
        with np.errstate(all="ignore"):
            x = dyn.rollout(x0, u_leader, uF)
            stationarity = follower_stationarity(dyn, convex.follower, x0, u_leader, uF)
        return x, uF, f_status, {"follower_stationarity": stationarity}, report

    return strategy.realized_by("convex", convex, x0v, beliefs=(model,), respond=respond)


def followers_plan(game: LQGame, x0: FloatArray, beliefs: tuple[QuadraticCost, ...], *,
                   caches: QPCaches | None = None) -> Strategy:
    r"""The leader's OL plan against k believed quadratic followers in Nash, substituted jointly.

    The followers' stacked stationarity system (every follower's rows of
    :func:`~stackopt.backends.qp.system.leader_system`, each given the
    others' controls through the shared dynamics) is linear in the plan and
    :math:`x_0`: substituted into the leader's QP as equality rows, the QP
    has no inequality (an LQGame's players have no constraints) and is
    solved exactly by its sparse KKT system
    (:func:`~stackopt.backends.qp.polish.equality_solve`, the factor cached
    per game data, so a re-solve from another :math:`x_0` is one
    back-substitution).  Clarabel is not needed for it.

    Returns
    -------
    Strategy
        Stacked follower controls; ``leader_residuals`` the KKT system's
        ``leader_stationarity`` and ``leader_constraints``.

    Raises
    ------
    stackopt.NashNotUnique
        If the KKT matrix is singular (the believed followers' response is
        then not unique; ``solve_lq_followers``
        checks their sweep first).
    """
    from ...lq.response import not_unique

    start = time.perf_counter()
    T, n, mL = game.horizon, game.n, game.m_leader
    BF = np.hstack(game.B_followers)
    A, BL, BFt = (np.broadcast_to(M, (T, *M.shape)) for M in (game.A, game.B_leader, BF))
    dyn = Dynamics(A, BL, BFt, time_varying=False)
    # the time-invariant matrices and T identify the stage-wise ones
    key = digest("followers", T, game.A, game.B_leader, BF,
                   *(M for c in (game.leader, *beliefs) for M in (c.Q, c.R, c.Q_terminal)))

    def build() -> Any:
        leader = PlayerModel.from_quadratic(game.leader, "leader")
        models = tuple(PlayerModel.from_quadratic(b, "follower") for b in beliefs)
        return leader_system(dyn, leader, models, x0)

    caches = _registry_caches() if caches is None else caches
    with caches.lock:
        system, cached = caches.systems.get_or_build(key, build)
        system = system.with_x0(x0)
        solved = equality_solve(system)
    if solved is None:
        raise not_unique("believed", "(the qp backend's stacked KKT matrix)", 0.0)
    z, _, residuals = solved
    stats = SolverStats("qp", method="followers_kkt", raw_status="kkt_solve",
                        extra={"cached": cached})
    stats.solve_time = time.perf_counter() - start
    off = system.offsets
    return Strategy(OPEN_LOOP, stats, u_leader=z[off["u_leader"]].reshape(T, mL),
                    x=z[off["x"]].reshape(T + 1, n),
                    u_follower=z[off["u_follower"]].reshape(T, BF.shape[1]),
                    leader_residuals=residuals)


class QPBackend:
    """cvxpy/Clarabel backend: open-loop games with quadratic players (see the module doc)."""

    name = "qp"
    required_modules: tuple[str, ...] = ("cvxpy", "clarabel")
    extra = "qp"
    #: The leader's problem with the belief's affine response substituted is a convex QP.
    leader_optimality = "global"

    def accepts(self, game: Any, info: str) -> bool:
        """Open loop; an LQGame, or a ConvexGame of quadratic players with linear constraints.

        The players may have bounds and :class:`~stackopt.LinearConstraint`
        rows, no callables.  The leader plans against the belief's affine BR, so
        a belief with inequality constraints is refused at solve time
        (GameError), while a TRUE follower with input limits is fine (its
        response is a QP).  A :class:`~stackopt.Bilevel` problem is accepted
        when its lower level is a QP with equality constraints only and a
        unique response, and its upper level a convex QP with linear
        constraints (:mod:`stackopt.backends.qp.bilevel`).  An LQGame with a
        sequence of followers is accepted under open loop
        (:func:`~stackopt.backends.qp.backend.followers_plan`),
        and so is a ConvexGame with several followers that is exactly LQ
        (``is_lq``: solved as its ``to_lq()``); other general games with
        several followers are not (yet).
        """
        if info != OPEN_LOOP or self._cones(game) is not None:
            return False
        if isinstance(game, Bilevel):  # a leader of the follower's duals: casadi, global
            return game.pricing is None and self._bilevel_structure(game) is not None
        if lq_followers_game(game) is not None:  # an LQGame, or exactly LQ with k followers
            return True
        # one bare follower: the TRUE followers' joint response to a plan under
        # constraints is not a QP this backend solves
        return isinstance(game, ConvexGame) and not game.has_follower_sequence and all(
            p.quadratic is not None and p.has_only_linear_constraints and not p.stage_varying
            for p in (game.leader, game.follower))

    def __init__(self) -> None:
        self._structures: weakref.WeakKeyDictionary[Bilevel, Any] = weakref.WeakKeyDictionary()
        #: The compiled problems, systems and response maps of this instance.
        self.caches = QPCaches()

    def clear_cache(self) -> None:
        """Forget the compiled problems, systems and response maps, and the follower checks."""
        self.caches.clear()
        checks = getattr(self, "follower_checks", None)
        if checks is not None:
            checks.clear_cache()

    def _bilevel_structure(self, problem: Bilevel) -> Any:
        """The substituted QP of a Bilevel problem (None outside the class), cached."""
        if problem not in self._structures:
            from . import bilevel as qp_bilevel

            self._structures[problem] = (qp_bilevel.quadratic_structure(problem)
                                         if importlib.util.find_spec("casadi") else None)
        return self._structures[problem]

    @staticmethod
    def _cones(game: Any) -> str | None:
        return cone_refusal(game, "qp", "substitutes the follower's affine best response, "
                                        "which a cone's does not have")

    #: A Bilevel problem is planned here as one QP, not as its one-stage game.
    plans_bilevel = True

    def refusal(self, game: Any, info: str) -> str | None:
        """Why a Bilevel problem or a game with cones is refused (None: info and kind say it)."""
        cones = self._cones(game)
        if cones is not None:
            return cones
        if not isinstance(game, Bilevel) or self.accepts(game, info):
            return None
        if game.pricing is not None:
            return ("its leader takes the follower's multipliers (duals): backend='casadi' "
                    "or 'global' writes them into the leader's problem")
        from . import bilevel as qp_bilevel

        return qp_bilevel.refusal(game)

    def plan(self, game: Any, x0: ArrayLike | None, *, info: str = OPEN_LOOP,
             belief: Any = None, **options: Any) -> Strategy:
        """See :func:`~.backend.plan_qp`; ``options``: ``polish`` and Clarabel settings.

        A :class:`~stackopt.Bilevel` problem is one convex QP: ``initial_guess``
        is accepted and has nothing to do.
        """
        if isinstance(game, Bilevel) and self.accepts(game, info):
            return self._plan_bilevel(game, x0, belief, options)
        if not self.accepts(game, info):
            raise GameError(self._refused(game, info))
        settings = self.clarabel_settings
        check_options(self.name, options, ("polish", *settings))
        # Clarabel has no warm start; max_iter and verbose are Clarabel settings too.
        check_warm_start(options.pop("warm_start", None), game, info)
        options.pop("tol", None)
        if (max_iter := check_max_iter(options.pop("max_iter", None))) is not None:
            options["max_iter"] = max_iter
        if x0 is None:
            raise GameError(f"x0 must be numeric, got None (the initial state is required "
                            f"to solve a {type(game).__name__})")
        return plan_qp(game, x0, belief=belief, caches=self.caches, **options)

    @functools.cached_property
    def clarabel_settings(self) -> tuple[str, ...]:
        """The names of Clarabel's settings (passed through as options), read once."""
        import clarabel

        return tuple(k for k in dir(clarabel.DefaultSettings()) if not k.startswith("_"))

    @staticmethod
    def _refused(game: Any, info: str) -> str:
        """Why a game outside :meth:`accepts` is refused (the one-line GameError)."""
        if getattr(game, "has_follower_sequence", False):
            return (f"the qp backend solves a {type(game).__name__} with several followers "
                    f"only when it is exactly LQ (time-invariant linear dynamics, "
                    f"unconstrained quadratic players); general games with several "
                    f"followers are not supported yet")
        return (f"the qp backend solves open-loop games with quadratic players and only "
                f"bounds / LinearConstraint rows; got a {type(game).__name__} with "
                f"info={info!r} (use backend='casadi' for general convex games, "
                f"backend='lq' for feedback)")

    def _plan_bilevel(self, problem: Bilevel, x0: Any, belief: Any,
                      options: dict[str, Any]) -> Strategy:
        from . import bilevel as qp_bilevel

        if x0 is not None or belief is not None:
            raise GameError("a Bilevel problem has no x0 and no belief")
        settings = self.clarabel_settings
        known = ("initial_guess", *settings)
        check_options(self.name, options, known)
        tol = check_tol(options.pop("tol", DEFAULT_TOL))
        verbose = bool(options.pop("verbose", False))
        if (max_iter := check_max_iter(options.pop("max_iter", None))) is not None:
            options["max_iter"] = max_iter
        clarabel_opts = {k: v for k, v in options.items() if k in settings}
        if verbose:
            clarabel_opts["verbose"] = True
        return qp_bilevel.plan_bilevel_qp(problem, self._bilevel_structure(problem), tol,
                                          clarabel_opts)


__all__ = ["QPBackend", "cached_response_map", "clear_cache", "follower_response_qp",
           "followers_plan", "plan_qp", "response_map"]
