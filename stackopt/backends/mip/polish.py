r"""SCIP's answer refined on its own piece: the exact solve of the fixed complementarity branch.

SCIP stops within its gap limits (relative 1e-6): on a quadratic leader the
point is that close in cost, and only about :math:`\sqrt{10^{-6}}` close in
the variables.  Its branch is read off the point: for each follower row
:math:`i` either the row is active (:math:`s_i \le \lambda_i`, then
:math:`s_i = 0`) or its multiplier vanishes; the leader's rows and bounds
active at the point are kept as equalities.  On that piece every condition
is an equality; when they are all affine (the followers' rows and the
leader's active rows without quadratic terms) the leader's objective over
the piece is an equality-constrained QP in :math:`w = (v, \lambda, \nu)`,
solved by its KKT system

.. math::

    \begin{bmatrix} P_w & C^\top \\ C & 0 \end{bmatrix}
    \begin{bmatrix} w \\ \mu \end{bmatrix} = \begin{bmatrix} -q_w \\ d \end{bmatrix}

(least squares: a face of an LP has many solutions, any of them will do).
The refined point is kept only when it is feasible for every row left out
(to :data:`POLISH_TOL`) and its multipliers have the right sign: then it is
a point of the program.  It replaces SCIP's when its cost is not above
SCIP's, or when it is within SCIP's gap limits
(:data:`~stackopt.backends.mip.scip.SCIP_DEFAULTS`) of the proved bound:
SCIP's point satisfies the rows only to its feasibility tolerance (1e-8), so
it may be cheaper than every exactly feasible point by about that much,
while the refined point keeps the certificate the status claims.
"""

from __future__ import annotations

import numpy as np

from .scip import SCIP_DEFAULTS, Solved
from .structure import FloatArray, GameProgram, Quadratic

#: Feasibility of the refined point, relative to max(1, \|w\|).
POLISH_TOL = 1e-10


def _affine(q: Quadratic, rows: np.ndarray) -> bool:
    return not np.any(q.H[rows])


def polish(program: GameProgram, solved: Solved) -> Solved | None:
    """SCIP's point refined on its piece (module docstring), or None when it does not verify."""
    v = solved.v
    if v is None:
        return None
    N = program.size
    blocks = []  # per follower: (active rows, lambda offset, nu offset)
    size = N
    for f, (lam, nu) in zip(program.followers, solved.duals):
        slack = -f.ineq.value(v)
        active = np.flatnonzero(slack <= lam)
        if not (_affine(f.ineq, active) and _affine(f.eq, np.arange(f.eq.rows))):
            return None
        blocks.append((active, size, size + active.size))
        size += active.size + f.eq.rows
    scale = max(1.0, float(np.max(np.abs(v), initial=0.0)))
    g = program.ineq.value(v)
    lead = np.flatnonzero(g >= -1e-7 * scale)
    if not (_affine(program.ineq, lead) and _affine(program.eq, np.arange(program.eq.rows))):
        return None
    rows: list[FloatArray] = []
    rhs: list[float] = []

    def add(coef: FloatArray, value: float) -> None:
        rows.append(coef)
        rhs.append(value)

    for group, index in ((program.ineq, lead), (program.eq, np.arange(program.eq.rows))):
        for i in index:
            add(np.concatenate([group.c[i], np.zeros(size - N)]), -float(group.d[i]))
    for bound in (program.lower, program.upper):
        for i in np.flatnonzero(np.isfinite(bound) & (np.abs(v - bound) <= 1e-7 * scale)):
            unit = np.zeros(size)
            unit[i] = 1.0
            add(unit, float(bound[i]))
    for f, (active, lam0, nu0) in zip(program.followers, blocks):
        for a in active:
            add(np.concatenate([f.ineq.c[a], np.zeros(size - N)]), -float(f.ineq.d[a]))
        for e in range(f.eq.rows):
            add(np.concatenate([f.eq.c[e], np.zeros(size - N)]), -float(f.eq.d[e]))
        H, c = f.objective.H[0], f.objective.c[0]
        for k in f.own:
            row = np.zeros(size)
            row[:N] = H[k]
            row[lam0:lam0 + active.size] = f.ineq.c[active, k]
            row[nu0:nu0 + f.eq.rows] = f.eq.c[:, k]
            add(row, -float(c[k]))
    C = np.array(rows).reshape(-1, size)
    P = np.zeros((size, size))
    P[:N, :N] = program.objective.H[0]
    q = np.zeros(size)
    q[:N] = program.objective.c[0]
    K = np.block([[P, C.T], [C, np.zeros((C.shape[0], C.shape[0]))]])
    sol = np.linalg.lstsq(K, np.concatenate([-q, np.array(rhs)]), rcond=None)[0]
    w = sol[:size]
    point = w[:N]
    wscale = max(1.0, float(np.max(np.abs(w), initial=0.0)))
    limit = POLISH_TOL * wscale
    if float(np.max(np.abs(C @ w - np.array(rhs)), initial=0.0)) > limit:
        return None  # the piece's equalities have no solution near the point
    worst = max(float(np.max(program.ineq.value(point), initial=0.0)),
                float(np.max(program.lower - point, initial=0.0)),
                float(np.max(point - program.upper, initial=0.0)))
    duals = []
    for f, (active, lam0, nu0) in zip(program.followers, blocks):
        lam = np.zeros(f.ineq.rows)
        lam[active] = w[lam0:lam0 + active.size]
        worst = max(worst, float(np.max(f.ineq.value(point), initial=0.0)),
                    float(np.max(-lam, initial=0.0)))
        duals.append((lam, w[nu0:nu0 + f.eq.rows].copy()))
    cost = float(program.objective.value(point)[0])
    bound = solved.lower_bound
    ceiling = max(solved.objective, bound + max(SCIP_DEFAULTS["limits/absgap"],
                                                SCIP_DEFAULTS["limits/gap"] * abs(bound)))
    if worst > limit or cost > ceiling + limit * max(1.0, abs(solved.objective)):
        return None
    return Solved(solved.status, solved.raw, point, duals, cost, solved.lower_bound,
                  solved.gap, {**solved.info, "polished": True})


__all__ = ["POLISH_TOL", "polish"]
