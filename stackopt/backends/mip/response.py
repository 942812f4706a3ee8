r"""The TRUE follower's response to a fixed plan when its problem is an LP: HiGHS, exactly.

At the leader's fixed variables :math:`r` the follower's problem of
:class:`~stackopt.backends.mip.structure.FollowerData` is, in its own
decisions :math:`d` (states and controls),

.. math::

    \min_d\ (c_d + H_{dr} r)^\top d \quad\text{s.t.}\quad
    A_d d \le -(A_r r + b + \tfrac12 r^\top H^A r),\ E_d d = -(E_r r + e + \dots),

an LP when :math:`H_{dd} = 0`, solved by scipy's HiGHS (``linprog``): a
vertex with its multipliers, exact where an interior-point solve started
at a degenerate vertex (SCIP's answers often are) may stall.  HiGHS shares
no numerics with SCIP (whose LPs are SoPlex's).  A quadratic follower is
left to the casadi backend's convex solve (its solution is interior-ish in
general, where IPOPT is accurate).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ...residuals import relative
from ...result import Status
from ...strategy import Responder
from .structure import FloatArray, FollowerData, GameProgram

#: scipy's linprog status -> Status.
LINPROG_STATUS = {0: Status.OPTIMAL, 1: Status.USER_LIMIT, 2: Status.INFEASIBLE,
                  3: Status.UNBOUNDED}


def is_lp(follower: FollowerData) -> bool:
    """Whether the follower's objective is linear in its own decisions."""
    own = follower.own
    return not np.any(follower.objective.H[0][np.ix_(own, own)])


def lp_responder(program: GameProgram, follower: FollowerData) -> Responder:
    """The responder of an LP follower (module docstring), for the convex realization.

    ``program`` is a two-player game's (its follower's controls ``u_follower[0]``).
    """
    own = follower.own
    off = program.offsets

    def respond(u_leader: FloatArray, x0: FloatArray, guess: FloatArray | None
                ) -> tuple[FloatArray, FloatArray, Status, dict[str, float], dict[str, Any]]:
        from scipy.optimize import linprog

        T = u_leader.shape[0]
        base = np.zeros(program.size)
        base[off["u_leader"]] = np.asarray(u_leader, dtype=float).ravel()
        obj = follower.objective
        cost = (obj.H[0] @ base + obj.c[0])[own]

        def rows(q: Any) -> tuple[FloatArray, FloatArray]:
            return q.c[:, own], -q.value(base)

        A, b = rows(follower.ineq)
        E, e = rows(follower.eq)
        out = linprog(cost, A_ub=A if A.size else None, b_ub=b if A.size else None,
                      A_eq=E if E.size else None, b_eq=e if E.size else None,
                      bounds=(None, None), method="highs")
        status = LINPROG_STATUS.get(int(out.status), Status.SOLVER_ERROR)
        report: dict[str, Any] = {"raw_status": str(out.message), "method": "highs_lp"}
        if not status.ok or out.x is None:
            width = off["u_follower[0]"].stop - off["u_follower[0]"].start
            return np.zeros(0), np.full((T, width // T), np.nan), status, {}, report
        v = base.copy()
        v[own] = out.x
        lam = -np.asarray(out.ineqlin.marginals) if A.size else np.zeros(0)
        nu = -np.asarray(out.eqlin.marginals) if E.size else np.zeros(0)
        J = float(obj.value(v)[0])
        scale = max(1.0, abs(J))
        g = follower.ineq.value(v)
        terms = [cost, A.T @ lam, E.T @ nu]
        checked = {
            "follower_stationarity": relative(sum(terms), *terms),
            "complementarity": float(np.max(np.abs(lam * g), initial=0.0)) / scale,
            "follower_feasibility": max(float(np.max(g, initial=0.0)), float(np.max(
                np.abs(follower.eq.value(v)), initial=0.0))) / scale,
            "dual_feasibility": float(np.max(-lam, initial=0.0)) / scale}
        x = np.vstack([x0, v[off["x"]].reshape(T, x0.size)])
        return x, v[off["u_follower[0]"]].reshape(T, -1), status, checked, report

    return respond


__all__ = ["LINPROG_STATUS", "is_lp", "lp_responder"]
