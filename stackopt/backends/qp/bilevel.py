r"""QP backend for static bilevel problems: the follower's affine response substituted exactly.

Applies when the lower level is a quadratic program with equality
constraints only and the upper level is quadratic with linear constraints:

.. math::

    f(x, y) = \tfrac12 z^\top H_f z + c_f^\top z, \quad h(x, y) = A_x x + A_y y + b = 0,
    \qquad z = (x, y).

The follower's KKT conditions are then linear,

.. math::

    \begin{bmatrix} H_{yy} & A_y^\top \\ A_y & 0 \end{bmatrix}
    \begin{bmatrix} y \\ \nu \end{bmatrix}
    = - \begin{bmatrix} H_{yx} x + c_y \\ A_x x + b \end{bmatrix},

and when :math:`H_{yy}` is positive definite on the null space of
:math:`A_y` (and :math:`A_y` has full row rank) the response is unique and
affine, :math:`y = K x + k`.  Substituted, the leader's problem is a convex
QP in :math:`x` (when it is convex: its Hessian :math:`[I; K]^\top H_F [I;
K]` PSD), solved by cvxpy (public API) with Clarabel.  The structure is read
from the CasADi functions exactly (constant Hessians, affine constraints); a
problem outside it is not accepted (``backend="casadi"`` solves it).

The play and its grade go through the shared pipeline on the problem's
one-stage game (:func:`stackopt.pipeline.realize_convex.realize_convex`), the follower's
response to the plan being the same linear solve.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ...games.bilevel import Bilevel
from ...residuals import of_cost, relative
from ...result import SolverStats, Status
from ...strategy import Strategy

FloatArray = NDArray[np.float64]

#: Clarabel at tight tolerances: the substituted QP is small, and its solution is graded
#: at the pipeline's ``tol``.
CLARABEL_SETTINGS: dict[str, Any] = {"tol_gap_abs": 1e-12, "tol_gap_rel": 1e-12,
                                     "tol_feas": 1e-12, "tol_ktratio": 1e-10}

#: cvxpy status -> Status (fallback solver_error).
STATUS_MAP: dict[str, Status] = {
    "optimal": Status.OPTIMAL, "optimal_inaccurate": Status.OPTIMAL_INACCURATE,
    "infeasible": Status.INFEASIBLE, "infeasible_inaccurate": Status.INFEASIBLE,
    "unbounded": Status.UNBOUNDED, "unbounded_inaccurate": Status.UNBOUNDED,
    "user_limit": Status.USER_LIMIT,
}

_COND_LIMIT = 1e12


@dataclass(frozen=True)
class QuadraticBilevel:
    """The exact quadratic data of a :class:`~stackopt.Bilevel` problem, response substituted.

    ``y = K x + k`` with multipliers ``nu = Kn x + kn``; the leader's QP is
    ``0.5 x'Px + q'x + r`` subject to ``Gx x <= gx``, ``Ex x = ex`` and its bounds.
    The follower's objective is ``0.5 z'Hf z + cf'z + f0`` and its equality rows
    ``Ah z + bh = 0``, ``z = (x, y)``.
    """

    K: FloatArray
    k: FloatArray
    Kn: FloatArray
    kn: FloatArray
    P: FloatArray
    q: FloatArray
    Gx: FloatArray
    gx: FloatArray
    Ex: FloatArray
    ex: FloatArray
    Hf: FloatArray
    cf: FloatArray
    f0: float
    Ah: FloatArray
    bh: FloatArray


def _vector(ca: Any, value: Any) -> Any:
    if value is None:
        return None
    return ca.vertcat(*value) if isinstance(value, (list, tuple)) else ca.SX(value)


def _quadratic(ca: Any, expr: Any, z: Any) -> tuple[FloatArray, FloatArray, float] | None:
    """(H, c, f0) with expr = 0.5 z'Hz + c'z + f0, or None when expr is not quadratic."""
    H = ca.hessian(expr, z)[0]
    if ca.depends_on(H, z):
        return None
    g = ca.gradient(expr, z)
    fn = ca.Function("q", [z], [H, g, expr])
    Hn, c, f0 = (np.asarray(v, dtype=float) for v in fn(np.zeros(z.numel())))
    return 0.5 * (Hn + Hn.T), c.ravel(), float(f0.item())


def _affine(ca: Any, expr: Any, z: Any) -> tuple[FloatArray, FloatArray] | None:
    """(J, b) with expr = J z + b, or None when expr is not affine in z."""
    n = int(z.numel())
    if expr is None or expr.numel() == 0:
        return np.zeros((0, n)), np.zeros(0)
    if not ca.is_linear(expr, z):
        return None
    fn = ca.Function("a", [z], [ca.jacobian(expr, z), expr])
    J, b = (np.asarray(v, dtype=float) for v in fn(np.zeros(n)))
    return J.reshape(-1, n), b.ravel()


def refusal(problem: Bilevel) -> str:
    """Why ``problem`` is outside the qp backend's class (for the message of a refusal).

    The class: a quadratic lower level with affine equality constraints only
    and a unique response (so that the response is affine in x), and a convex
    quadratic upper level with affine constraints.
    """
    lo, hi = problem.bounds("follower")
    if problem.follower_constraints is not None:
        return ("its follower has inequality constraints (follower_constraints); the qp "
                "backend solves lower levels with equality constraints only")
    if np.any(np.isfinite(lo)) or np.any(np.isfinite(hi)):
        return ("its follower has bounds (follower_bounds); the qp backend solves lower "
                "levels with equality constraints only")
    return ("it is not a quadratic bilevel program with an affine, unique follower "
            "response and a convex leader QP (quadratic objectives, affine constraints)")


def quadratic_structure(problem: Bilevel) -> QuadraticBilevel | None:
    """The substituted QP of ``problem``, or None when it is outside the qp backend's class."""
    import casadi as ca

    nx, ny = problem.n_leader, problem.n_follower
    lo, hi = problem.bounds("follower")
    if problem.follower_constraints is not None or np.any(np.isfinite(lo)) \
            or np.any(np.isfinite(hi)):
        return None
    x, y = ca.SX.sym("x", nx), ca.SX.sym("y", ny)
    z = ca.vertcat(x, y)
    f = _quadratic(ca, ca.SX(problem.follower_objective(x, y)), z)
    F = _quadratic(ca, ca.SX(problem.leader_objective(x, y)), z)
    h = _affine(ca, _vector(ca, None if problem.follower_equalities is None
                            else problem.follower_equalities(x, y)), z)
    G = _affine(ca, _vector(ca, None if problem.leader_constraints is None
                            else problem.leader_constraints(x, y)), z)
    E = _affine(ca, _vector(ca, None if problem.leader_equalities is None
                            else problem.leader_equalities(x, y)), z)
    if f is None or F is None or h is None or G is None or E is None:
        return None
    Hf, cf, f0 = f
    Ah, bh = h
    p = Ah.shape[0]
    M = np.block([[Hf[nx:, nx:], Ah[:, nx:].T], [Ah[:, nx:], np.zeros((p, p))]])
    if not np.all(np.isfinite(M)) or np.linalg.cond(M) > _COND_LIMIT:
        return None
    # Unique response: H_yy positive definite on the null space of A_y.
    _, sv, Vt = np.linalg.svd(Ah[:, nx:]) if p else (None, np.zeros(0), np.eye(ny))
    Z = Vt[int(np.sum(sv > 1e-12 * max(1.0, float(sv[0]) if sv.size else 0.0))):].T
    if Z.size and float(np.linalg.eigvalsh(Z.T @ Hf[nx:, nx:] @ Z)[0]) <= 1e-12 * max(
            1.0, float(np.max(np.abs(Hf)))):
        return None
    rhs_x = -np.vstack([Hf[nx:, :nx], Ah[:, :nx]])
    rhs_c = -np.concatenate([cf[nx:], bh])
    sol = np.linalg.solve(M, np.column_stack([rhs_x, rhs_c]))
    K, k = sol[:ny, :nx], sol[:ny, nx]
    Kn, kn = sol[ny:, :nx], sol[ny:, nx]
    T = np.vstack([np.eye(nx), K])
    t = np.concatenate([np.zeros(nx), k])
    HF, cF, _ = F
    P = T.T @ HF @ T
    P = 0.5 * (P + P.T)
    if float(np.linalg.eigvalsh(P)[0]) < -1e-10 * max(1.0, float(np.max(np.abs(P)))):
        return None  # a non-convex leader QP: the casadi backend's local solve applies
    q = T.T @ (HF @ t + cF)
    (JG, g0), (JE, e0) = G, E
    return QuadraticBilevel(K, k, Kn, kn, P, q, JG @ T, -(JG @ t + g0), JE @ T,
                            -(JE @ t + e0), Hf, cf, f0, Ah, bh)


def _follower_residuals(qb: QuadraticBilevel, x: FloatArray, y: FloatArray,
                        nu: FloatArray) -> dict[str, float]:
    r"""The follower's KKT residuals at (x, y, nu), each in its scaling of the schema.

    ``follower_stationarity`` (relative): :math:`H_{yz} z + c_y + A_y^\top \nu`
    over its three terms; ``follower_kkt_feasibility`` ("cost"): the
    equality rows :math:`\max |A_h z + b_h|` over :math:`\max(1, |f(x, y)|)`
    (:func:`~stackopt.residuals.of_cost`), as every backend's responder
    reports the rows of its follower's solve (the play's own violation,
    ``follower_feasibility``, is the solving layer's).
    """
    nx = x.size
    z = np.concatenate([x, y])
    Hz = qb.Hf[nx:] @ z
    Aν = qb.Ah[:, nx:].T @ nu
    c = qb.cf[nx:]
    h = qb.Ah @ z + qb.bh
    cost = 0.5 * float(z @ qb.Hf @ z) + float(qb.cf @ z) + qb.f0
    return {"follower_stationarity": relative(Hz + c + Aν, Hz, c, Aν),
            "follower_kkt_feasibility": of_cost(float(np.max(np.abs(h), initial=0.0)), cost)}


def plan_bilevel_qp(problem: Bilevel, qb: QuadraticBilevel, tol: float,
                     settings: dict[str, Any]) -> Strategy:
    """Plan the substituted leader QP by cvxpy/Clarabel (realized by the solving layer)."""
    import cvxpy as cp

    start = time.perf_counter()
    nx = problem.n_leader
    lo, hi = problem.bounds("leader")
    x = cp.Variable(nx)
    cons: list[Any] = []
    if qb.Gx.shape[0]:
        cons.append(qb.Gx @ x <= qb.gx)
    if qb.Ex.shape[0]:
        cons.append(qb.Ex @ x == qb.ex)
    lo_rows, hi_rows = np.flatnonzero(np.isfinite(lo)), np.flatnonzero(np.isfinite(hi))
    if lo_rows.size:
        cons.append(x[lo_rows] >= lo[lo_rows])
    if hi_rows.size:
        cons.append(x[hi_rows] <= hi[hi_rows])
    objective = 0.5 * cp.quad_form(x, cp.psd_wrap(qb.P)) + qb.q @ x
    prob = cp.Problem(cp.Minimize(objective), cons)
    opts = dict(CLARABEL_SETTINGS)
    opts.update(settings)
    prob.solve(solver=cp.CLARABEL, **opts)
    status = STATUS_MAP.get(str(prob.status), Status.SOLVER_ERROR)
    stats = SolverStats("qp", method="bilevel_affine_response", raw_status=str(prob.status),
                        iterations=prob.solver_stats.num_iters,
                        solve_time=time.perf_counter() - start)
    game = problem.game
    strategy = Strategy("open_loop", stats, status=status)
    if not status.ok or x.value is None:
        return strategy.failed_on(game, f"Clarabel: {prob.status}")
    xv = np.asarray(x.value, dtype=float)
    yv = qb.K @ xv + qb.k
    # The leader QP's KKT residuals: stationarity with Clarabel's multipliers, and the
    # violation of its rows.
    grad = [qb.P @ xv, qb.q]
    k = 0
    violation = 0.0
    for rows, sign in ((qb.Gx, 1.0), (qb.Ex, 1.0)):
        if rows.shape[0]:
            grad.append(rows.T @ (sign * np.asarray(cons[k].dual_value, dtype=float)))
            k += 1
    for idx, sign in ((lo_rows, -1.0), (hi_rows, 1.0)):
        if idx.size:
            g = np.zeros(nx)
            g[idx] = sign * np.asarray(cons[k].dual_value, dtype=float)
            grad.append(g)
            k += 1
    if qb.Gx.shape[0]:
        violation = max(violation, float(np.max(qb.Gx @ xv - qb.gx, initial=0.0)))
    if qb.Ex.shape[0]:
        violation = max(violation, float(np.max(np.abs(qb.Ex @ xv - qb.ex))))
    violation = max(violation, float(np.max(lo - xv, initial=0.0)),
                    float(np.max(xv - hi, initial=0.0)))
    strategy.u_leader = xv.reshape(1, nx)
    strategy.u_follower = yv.reshape(1, -1)
    strategy.x = np.zeros((2, 1))
    # leader_constraints in the "variables" scaling: the solved QP's variables are x alone.
    strategy.leader_residuals = {
        "leader_stationarity": relative(sum(grad), *grad),
        "leader_constraints": violation / max(1.0, float(np.max(np.abs(xv))))}

    def respond(u_leader: FloatArray, x0: FloatArray, guess: FloatArray | None
                ) -> tuple[FloatArray, FloatArray, Status, dict[str, float], dict[str, Any]]:
        xl = np.asarray(u_leader, dtype=float).ravel()
        y = qb.K @ xl + qb.k
        nu = qb.Kn @ xl + qb.kn
        return (np.zeros((2, 1)), y.reshape(1, -1), Status.OPTIMAL,
                _follower_residuals(qb, xl, y, nu), {"raw_status": "linear solve"})

    strategy.follower_unique = True  # H_yy is positive definite on the null space of A_y
    return strategy.realized_by("convex", game, problem.x0, beliefs=(game.follower,),
                                respond=respond)


__all__ = ["CLARABEL_SETTINGS", "QuadraticBilevel", "quadratic_structure", "plan_bilevel_qp"]
