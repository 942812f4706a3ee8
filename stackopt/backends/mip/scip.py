r"""The followers' KKT conditions as an exact mixed-integer program, solved by SCIP.

For each follower :math:`j` of a :class:`~stackopt.backends.mip.structure.GameProgram`,
with multipliers :math:`\lambda_j \ge 0` of its inequality rows and
:math:`\nu_j` of its equality rows:

.. math::

    (H_j v + c_j)_{D_j} + A_{j,D_j}^\top \lambda_j + E_{j,D_j}^\top \nu_j = 0, \quad
    s_j = -(A_j v + b_j) \ge 0, \quad E_j v + e_j = 0, \quad
    \{\lambda_{ji}, s_{ji}\}\ \text{SOS1 for every row } i,

the last being complementarity :math:`\lambda_{ji} s_{ji} = 0` exactly: an SOS1
set allows at most one nonzero member, and SCIP branches on it without any
bound on the variables (no big-M, hence nothing guessed).  For a convex
follower these conditions are necessary and sufficient (its rows are affine:
no constraint qualification is needed), so the program's feasible set is
exactly the leader's bilevel feasible set, the followers in Nash among
themselves when k > 1.  The leader's quadratic objective is a sum of
univariate epigraphs when it is convex, one epigraph :math:`\tau \ge F(v)`
otherwise (``_set_objective``); its quadratic rows are SCIP nonlinear
constraints, which SCIP solves to global optimality by spatial
branch-and-bound.

The multipliers are variables of the program (``Solved.duals``), so a
leader's objective or constraint in them (a pricing problem, a
:class:`~stackopt.Bilevel` leader of the follower's ``duals``) is more rows of
the same program: its price-times-quantity terms :math:`\nu\, y` are
non-convex (bilinear) quadratics, which SCIP's spatial branch-and-bound
handles as any other.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ...result import Status
from .structure import FloatArray, GameProgram, Quadratic

#: SCIP's gap limits of an ``optimal`` answer: stop when
#: :math:`|F_{best} - F_{bound}| \le` ``absgap`` or ``gap`` :math:`\cdot \min(|F_{best}|,
#: |F_{bound}|)`, and its feasibility tolerance (tighter than SCIP's 1e-6
#: default, since the play is graded at ``tol``).
SCIP_DEFAULTS: dict[str, float] = {"limits/gap": 1e-6, "limits/absgap": 1e-6,
                                   "numerics/feastol": 1e-8}

#: SCIP's status -> Status (fallback solver_error).  ``gaplimit`` is optimality
#: proved within the gap limits.
STATUS_MAP: dict[str, Status] = {
    "optimal": Status.OPTIMAL, "gaplimit": Status.OPTIMAL,
    "infeasible": Status.INFEASIBLE, "unbounded": Status.UNBOUNDED,
    "inforunbd": Status.UNBOUNDED, "timelimit": Status.USER_LIMIT,
    "nodelimit": Status.USER_LIMIT, "totalnodelimit": Status.USER_LIMIT,
    "stallnodelimit": Status.USER_LIMIT, "memlimit": Status.USER_LIMIT,
    "sollimit": Status.USER_LIMIT, "bestsollimit": Status.USER_LIMIT,
    "userinterrupt": Status.USER_LIMIT,
}


#: Eigenvalues of the leader's Hessian this small, relative to the largest, are rounding
#: (``_set_objective``).
EIGEN_TOL = 1e-12


@dataclass
class Solved:
    """What SCIP found: the status, the best point and the proved bound.

    ``v`` is None when no feasible point was found; ``duals`` holds each
    follower's ``(lambda, nu)``; ``lower_bound`` is SCIP's global dual bound
    on the leader's objective (``-inf`` when none was proved).
    """

    status: Status
    raw: str
    v: FloatArray | None
    duals: list[tuple[FloatArray, FloatArray]]
    objective: float
    lower_bound: float
    gap: float
    info: dict[str, Any] = field(default_factory=dict)


def _row(coef: Any, c: FloatArray, d: float, H: FloatArray | None, v: list[Any]) -> Any:
    r"""The SCIP expression :math:`\tfrac12 v^\top H v + c^\top v + d` (sparse terms only)."""
    expr = coef.Expr() + float(d)
    for i in np.flatnonzero(c):
        expr += float(c[i]) * v[i]
    if H is not None:
        rows, cols = np.nonzero(np.triu(H))
        for i, j in zip(rows, cols):
            w = float(H[i, j]) * (0.5 if i == j else 1.0)
            expr += w * v[i] * v[j]
    return expr


def _rows(coef: Any, q: Quadratic, v: list[Any]) -> list[Any]:
    return [_row(coef, q.c[i], float(q.d[i]), q.H[i] if np.any(q.H[i]) else None, v)
            for i in range(q.rows)]


def _bound(value: float) -> float | None:
    return float(value) if math.isfinite(value) else None


def _set_objective(model: Any, scip: Any, objective: Quadratic, v: list[Any]) -> None:
    r"""The leader's objective :math:`F(v) = \tfrac12 v^\top H v + c^\top v + d` on ``model``.

    Linear: SCIP's objective.  Convex (:math:`H \succeq 0`): separable
    epigraphs over the eigenvectors of :math:`H = \sum_i e_i q_i q_i^\top`,

    .. math::

        \min\ \textstyle\sum_i t_i + c^\top v + d \quad\text{s.t.}\quad
        w_i = \sqrt{e_i}\, q_i^\top v,\ \tfrac12 w_i^2 \le t_i,

    the same value at every point.  SCIP bounds a node by an LP with
    gradient cuts of the nonlinear rows; on one epigraph
    :math:`\tau \ge F(v)` in all of :math:`v` each cut shaves one face of a
    many-dimensional paraboloid, and on a leader-constrained LQ game (72
    variables) the root bound does not move in thousands of rounds; on
    univariate rows every cut is exact along its own direction, and the same
    games close at the root.  Eigenvalues of magnitude at most
    :data:`EIGEN_TOL` :math:`\cdot \max(1, \max_i |e_i|)` are rounding and
    dropped.  Otherwise (:math:`F` not convex) one epigraph row
    :math:`F(v) \le \tau`, which SCIP relaxes by spatial branch-and-bound.
    """
    linear = _row(scip, objective.c[0], float(objective.d[0]), None, v)
    if objective.linear:
        model.setObjective(linear, "minimize")
        return
    H = objective.H[0]
    e, Q = np.linalg.eigh(H)
    small = EIGEN_TOL * max(1.0, float(np.max(np.abs(e))))
    if e[0] < -small:
        tau = model.addVar("tau", lb=None, ub=None)
        model.addCons(_row(scip, objective.c[0], float(objective.d[0]), H, v) - tau <= 0,
                      name="epigraph")
        model.setObjective(tau, "minimize")
        return
    for i in np.flatnonzero(e > small):
        w = model.addVar(f"w{i}", lb=None, ub=None)
        model.addCons(w == _row(scip, np.sqrt(e[i]) * Q[:, i], 0.0, None, v), name=f"eigen{i}")
        t = model.addVar(f"t{i}", lb=0.0, ub=None)
        model.addCons(0.5 * w * w - t <= 0, name=f"epigraph{i}")
        linear += t
    model.setObjective(linear, "minimize")


def solve_program(program: GameProgram, *, time_limit: float | None = None,
                  verbose: bool = False, params: dict[str, Any] | None = None) -> Solved:
    """Build the program's SCIP model (module docstring) and solve it to global optimality.

    Parameters
    ----------
    program : GameProgram
    time_limit : float, optional
        Seconds (SCIP's ``limits/time``); default none.
    verbose : bool
        SCIP's log.
    params : dict, optional
        SCIP parameters, over :data:`SCIP_DEFAULTS` (passed through unchanged).

    Returns
    -------
    Solved
    """
    import pyscipopt as scip

    start = time.perf_counter()
    model = scip.Model("stackopt_global")
    if not verbose:
        model.hideOutput()
    for key, value in {**SCIP_DEFAULTS, **(params or {})}.items():
        model.setParam(key, value)
    if time_limit is not None:
        model.setParam("limits/time", float(time_limit))
    N = program.size
    v = [model.addVar(f"v{i}", lb=_bound(program.lower[i]), ub=_bound(program.upper[i]))
         for i in range(N)]

    def leader_rows(lead: list[Any]) -> None:
        for i, expr in enumerate(_rows(scip, program.ineq, lead)):
            model.addCons(expr <= 0, name=f"leader_ineq{i}")
        for i, expr in enumerate(_rows(scip, program.eq, lead)):
            model.addCons(expr == 0, name=f"leader_eq{i}")

    if program.named_duals is None:
        leader_rows(v)
    duals: list[tuple[list[Any], list[Any]]] = []
    for j, f in enumerate(program.followers):
        lam = [model.addVar(f"lam{j}_{i}", lb=0.0, ub=None) for i in range(f.ineq.rows)]
        nu = [model.addVar(f"nu{j}_{i}", lb=None, ub=None) for i in range(f.eq.rows)]
        duals.append((lam, nu))
        grad_H = f.objective.H[0]
        grad_c = f.objective.c[0]
        for i in f.own:
            expr = scip.Expr() + float(grad_c[i])
            for k in np.flatnonzero(grad_H[i]):
                expr += float(grad_H[i, k]) * v[k]
            for a in np.flatnonzero(f.ineq.c[:, i]):
                expr += float(f.ineq.c[a, i]) * lam[a]
            for e in np.flatnonzero(f.eq.c[:, i]):
                expr += float(f.eq.c[e, i]) * nu[e]
            model.addCons(expr == 0, name=f"stationarity{j}_{i}")
        for r, expr in enumerate(_rows(scip, f.ineq, v)):
            slack = model.addVar(f"s{j}_{r}", lb=0.0, ub=None)
            model.addCons(slack + expr == 0, name=f"slack{j}_{r}")
            model.addConsSOS1([lam[r], slack], name=f"complementarity{j}_{r}")
        for r, expr in enumerate(_rows(scip, f.eq, v)):
            model.addCons(expr == 0, name=f"follower_eq{j}_{r}")
    lead = v
    if program.named_duals is not None:  # rows in v and the follower's multipliers
        lead = [*v, *duals[0][0], *duals[0][1]]
        leader_rows(lead)
    _set_objective(model, scip, program.objective, lead)
    build = time.perf_counter() - start
    model.optimize()
    raw = str(model.getStatus())
    status = STATUS_MAP.get(raw, Status.SOLVER_ERROR)
    bound = float(model.getDualbound())
    if abs(bound) >= model.infinity():  # SCIP's infinity (1e20): no bound proved yet
        bound = -math.inf
    info: dict[str, Any] = {"build_time": build, "nodes": int(model.getNNodes()),
                            "scip_time": float(model.getSolvingTime()),
                            "pairs": program.pairs, "variables": N}
    if model.getNSols() == 0:
        if status.ok:
            status = Status.SOLVER_ERROR
        return Solved(status, raw, None, [], math.nan,
                      bound if math.isfinite(bound) else -math.inf, math.inf, info)
    sol = model.getBestSol()
    point = np.array([model.getSolVal(sol, var) for var in v], dtype=float)
    values = [(np.array([model.getSolVal(sol, x) for x in lam], dtype=float),
               np.array([model.getSolVal(sol, x) for x in nu], dtype=float))
              for lam, nu in duals]
    best = float(program.objective.value(program.leader_point(point, values))[0])
    gap = float(model.getGap())
    return Solved(status, raw, point, values, best,
                  bound if math.isfinite(bound) else -math.inf, gap, info)


__all__ = ["EIGEN_TOL", "SCIP_DEFAULTS", "STATUS_MAP", "Solved", "solve_program"]
