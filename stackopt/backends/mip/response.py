r"""The TRUE follower's exact response to a fixed plan: HiGHS for an LP, an active-set QP solve.

At the leader's fixed variables :math:`r` the follower's problem of
:class:`~stackopt.backends.mip.structure.FollowerData` is, in its own
decisions :math:`d` (states and controls),

.. math::

    \min_d\ (c_d + H_{dr} r)^\top d \quad\text{s.t.}\quad
    A_d d \le -(A_r r + b + \tfrac12 r^\top H^A r),\ E_d d = -(E_r r + e + \dots),

an LP when :math:`H_{dd} = 0`, solved by scipy's HiGHS (``linprog``): a
vertex with its multipliers, exact where an interior-point solve started
at a degenerate vertex (SCIP's answers often are) may stall.  HiGHS shares
no numerics with SCIP (whose LPs are SoPlex's).  A convex QP follower is
solved by the casadi backend's convex solve (IPOPT) and refined on the
active set of its answer: the equality-constrained QP of the active rows
by its KKT system, the multipliers of the active inequality rows by
nonnegative least squares (unique or not: a degenerate vertex has many),
kept when every row holds (:data:`REFINE_TOL`).  The residuals of either
are the follower's KKT conditions at the response, computed here.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ...residuals import follower_key, of_cost, relative
from ...result import Status
from ...strategy import Responder
from .structure import FloatArray, FollowerData, GameProgram, Quadratic

#: A refined QP response must satisfy every row and its stationarity to this, relative.
REFINE_TOL = 1e-10

#: scipy's linprog status -> Status.
LINPROG_STATUS = {0: Status.OPTIMAL, 1: Status.USER_LIMIT, 2: Status.INFEASIBLE,
                  3: Status.UNBOUNDED}


def is_lp(follower: FollowerData) -> bool:
    """Whether the follower's objective is linear in its own decisions."""
    own = follower.own
    return not np.any(follower.objective.H[0][np.ix_(own, own)])


def _checked(f: FollowerData, v: FloatArray, lam: FloatArray, nu: FloatArray
             ) -> dict[str, float]:
    """The follower's KKT residuals at ``v`` (the responders' names and scalings)."""
    own = f.own
    J = float(f.objective.value(v)[0])
    scale = max(1.0, abs(J))
    g = f.ineq.value(v)
    # the gradient's own two terms count in the scale: at a plan where they cancel
    # (an indifferent LP follower) the residual is their rounding, not 100%
    terms = [(f.objective.H[0] @ v)[own], f.objective.c[0][own], f.ineq.c[:, own].T @ lam,
             f.eq.c[:, own].T @ nu]
    return {"follower_stationarity": relative(sum(terms), *terms),
            "complementarity": float(np.max(np.abs(lam * g), initial=0.0)) / scale,
            "follower_feasibility": max(float(np.max(g, initial=0.0)), float(np.max(
                np.abs(f.eq.value(v)), initial=0.0))) / scale,
            "dual_feasibility": float(np.max(-lam, initial=0.0)) / scale}


def _refine(f: FollowerData, v: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray] | None:
    """``(v, lambda, nu)`` exact on the active set of ``v`` (module docstring), or None."""
    from scipy.optimize import nnls

    own = f.own
    scale = max(1.0, float(np.max(np.abs(v), initial=0.0)))
    active = np.flatnonzero(f.ineq.value(v) >= -1e-7 * scale)
    H = f.objective.H[0]
    A, E = f.ineq.c[np.ix_(active, own)], f.eq.c[:, own]
    rest = v.copy()
    rest[own] = 0.0
    q = (H @ rest + f.objective.c[0])[own]
    rows = np.vstack([A, E])
    rhs = -np.concatenate([f.ineq.value(rest)[active], f.eq.value(rest)])
    k = rows.shape[0]
    K = np.block([[H[np.ix_(own, own)], rows.T], [rows, np.zeros((k, k))]])
    d = np.linalg.lstsq(K, np.concatenate([-q, rhs]), rcond=None)[0][:own.size]
    w = rest.copy()
    w[own] = d
    grad = (H @ w + f.objective.c[0])[own]
    # multipliers: A' lam + E' (nu+ - nu-) = -grad with lam, nu+, nu- >= 0
    M = np.hstack([A.T, E.T, -E.T])
    mult, _ = nnls(M, -grad) if M.shape[1] else (np.zeros(0), 0.0)
    lam = np.zeros(f.ineq.rows)
    lam[active] = mult[:active.size]
    nu = mult[active.size:active.size + E.shape[0]] - mult[active.size + E.shape[0]:]
    checked = _checked(f, w, lam, nu)
    if max(checked.values()) > REFINE_TOL:
        return None
    return w, lam, nu


def exact_responder(program: GameProgram, follower: FollowerData,
                    fallback: Responder) -> Responder:
    """The TRUE follower's responder (module docstring) for the convex realization.

    ``program`` is a two-player game's (its follower's controls
    ``u_follower[0]``); ``fallback`` solves a QP follower (the casadi
    backend's convex solve), whose answer is then refined.
    """
    off = program.offsets
    lp = is_lp(follower)

    def respond(u_leader: FloatArray, x0: FloatArray, guess: FloatArray | None
                ) -> tuple[FloatArray, FloatArray, Status, dict[str, float], dict[str, Any]]:
        T = u_leader.shape[0]
        base = np.zeros(program.size)
        base[off["u_leader"]] = np.asarray(u_leader, dtype=float).ravel()
        if lp:
            v, lam, nu, status, report = _highs(follower, base)
        else:
            x, uF, status, checked, report = fallback(u_leader, x0, guess)
            v = base.copy()
            if status.ok:
                v[off["x"]] = x[1:].ravel()
                v[off["u_follower[0]"]] = uF.ravel()
                refined = _refine(follower, v)
                report["refined"] = refined is not None
                if refined is None:
                    return x, uF, status, checked, report
                v, lam, nu = refined
        if not status.ok:
            width = off["u_follower[0]"].stop - off["u_follower[0]"].start
            return np.zeros(0), np.full((T, width // T), np.nan), status, {}, report
        x = np.vstack([x0, v[off["x"]].reshape(T, x0.size)])
        return (x, v[off["u_follower[0]"]].reshape(T, -1), status,
                _checked(follower, v, lam, nu), report)

    return respond


def _highs(f: FollowerData, base: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray,
                                                       Status, dict[str, Any]]:
    """The LP follower's vertex and multipliers at the leader's fixed variables ``base``."""
    from scipy.optimize import linprog

    own = f.own
    cost = (f.objective.H[0] @ base + f.objective.c[0])[own]
    A, b = f.ineq.c[:, own], -f.ineq.value(base)
    E, e = f.eq.c[:, own], -f.eq.value(base)
    out = linprog(cost, A_ub=A if A.size else None, b_ub=b if A.size else None,
                  A_eq=E if E.size else None, b_eq=e if E.size else None,
                  bounds=(None, None), method="highs")
    status = LINPROG_STATUS.get(int(out.status), Status.SOLVER_ERROR)
    report: dict[str, Any] = {"raw_status": str(out.message), "method": "highs_lp"}
    v = base.copy()
    if not status.ok or out.x is None:
        return v, np.zeros(0), np.zeros(0), status, report
    v[own] = out.x
    lam = -np.asarray(out.ineqlin.marginals) if A.size else np.zeros(0)
    nu = -np.asarray(out.eqlin.marginals) if E.size else np.zeros(0)
    return v, lam, nu, status, report


def fixed_plan(program: GameProgram, u_leader: FloatArray) -> GameProgram:
    """``program`` with the leader's controls fixed to ``u_leader`` and without its rows.

    What remains is the followers' KKT conditions (their rows hold the
    dynamics): the TRUE followers' Nash responses to the plan, among which
    the leader's objective picks (the optimistic convention).
    """
    from dataclasses import replace

    N = program.size
    lower, upper = program.lower.copy(), program.upper.copy()
    s = program.offsets["u_leader"]
    lower[s] = upper[s] = np.asarray(u_leader, dtype=float).ravel()
    empty = Quadratic(np.zeros((0, N, N)), np.zeros((0, N)), np.zeros(0))
    return replace(program, lower=lower, upper=upper, ineq=empty, eq=empty)


def followers_checked(program: GameProgram, v: FloatArray,
                      duals: list[tuple[FloatArray, FloatArray]]) -> dict[str, float]:
    r"""Each TRUE follower's KKT residuals at ``v`` with its multipliers (k >= 2 names).

    ``follower[j]_stationarity`` relative to its gradient's terms,
    ``follower[j]_complementarity`` (:math:`\max_i |\lambda_i g_i|` over
    :math:`\max(1, \max|\lambda| \max|g|)`) and ``follower[j]_kkt_feasibility``
    (its rows' violation and a negative multiplier over :math:`\max(1, |J^j|)`).
    """
    out: dict[str, float] = {}
    for j, (f, (lam, nu)) in enumerate(zip(program.followers, duals)):
        checked = _checked(f, v, lam, nu)
        g = f.ineq.value(v)
        cost = float(f.objective.value(v)[0])
        out[follower_key(j, "follower_stationarity")] = checked["follower_stationarity"]
        out[follower_key(j, "follower_complementarity")] = float(
            np.max(np.abs(lam * g), initial=0.0)) / max(
            1.0, float(np.max(np.abs(lam), initial=0.0)) * float(np.max(np.abs(g), initial=0.0)))
        bad = max(float(np.max(g, initial=0.0)), float(np.max(np.abs(f.eq.value(v)),
                                                               initial=0.0)),
                  float(np.max(-lam, initial=0.0)))
        out[follower_key(j, "follower_kkt_feasibility")] = of_cost(bad, cost)
    return out


def own_best(program: GameProgram, j: int, play: FloatArray, fallback: Any
             ) -> tuple[float, Status]:
    r"""Follower j's optimal cost at the others' fixed variables in ``play`` (its own problem).

    Not the followers' joint solve: follower j alone, the leader's and the
    other followers' controls fixed.  An LP by HiGHS; a QP exactly on the
    active set of ``play`` (``_refine``: kept when its KKT conditions
    hold, which for a convex QP is optimality), else by ``fallback(f, play)``
    (the global solve of the follower's own convex QP).
    """
    f = program.followers[j]
    if is_lp(f):
        v, _, _, status, _ = _highs(f, play)
        return (float(f.objective.value(v)[0]), status) if status.ok else (np.inf, status)
    refined = _refine(f, play)
    if refined is not None:
        return float(f.objective.value(refined[0])[0]), Status.OPTIMAL
    return fallback(f, play)


__all__ = ["LINPROG_STATUS", "REFINE_TOL", "exact_responder", "fixed_plan",
           "followers_checked", "is_lp", "own_best"]
