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


#: Branch corrections tried when the piece read off SCIP's point does not verify.
MAX_FLIPS = 4


def polish(program: GameProgram, solved: Solved) -> Solved | None:
    """SCIP's point refined on its piece (module docstring), or None when it does not verify.

    A pair that is bi-active at SCIP's point (slack and multiplier both about
    zero) belongs to two pieces; the one read first (the row active) may give
    its multiplier the wrong sign, or the other one a violated row: such rows
    change sides and the piece is solved again, at most :data:`MAX_FLIPS` times.
    """
    v = solved.v
    if v is None or program.named_duals is not None:
        # a leader of the multipliers: its rows are not over v alone
        return None
    actives = []
    for f, (lam, nu) in zip(program.followers, solved.duals):
        if not _affine(f.eq, np.arange(f.eq.rows)):
            return None
        actives.append(-f.ineq.value(v) <= lam)
    scale = max(1.0, float(np.max(np.abs(v), initial=0.0)))
    lead = np.flatnonzero(program.ineq.value(v) >= -1e-7 * scale)
    if not (_affine(program.ineq, lead) and _affine(program.eq, np.arange(program.eq.rows))):
        return None
    for _ in range(MAX_FLIPS + 1):
        if not all(_affine(f.ineq, np.flatnonzero(a)) for f, a in zip(program.followers,
                                                                      actives)):
            return None
        piece = _piece(program, v, scale, [np.flatnonzero(a) for a in actives], lead)
        if piece is None:
            return None
        point, duals, limit = piece
        flipped = False
        for f, active, (lam, _) in zip(program.followers, actives, duals):
            wrong_sign = active & (lam < -limit)
            violated = ~active & (f.ineq.value(point) > limit)
            active[wrong_sign] = False
            active[violated] = True
            flipped = flipped or bool(np.any(wrong_sign | violated))
        if not flipped:
            break
    worst = max(float(np.max(program.ineq.value(point), initial=0.0)),
                float(np.max(program.lower - point, initial=0.0)),
                float(np.max(point - program.upper, initial=0.0)))
    for f, (lam, _) in zip(program.followers, duals):
        worst = max(worst, float(np.max(f.ineq.value(point), initial=0.0)),
                    float(np.max(-lam, initial=0.0)))
    cost = float(program.objective.value(point)[0])
    bound = solved.lower_bound
    ceiling = max(solved.objective, bound + max(SCIP_DEFAULTS["limits/absgap"],
                                                SCIP_DEFAULTS["limits/gap"] * abs(bound)))
    if worst > limit or cost > ceiling + limit * max(1.0, abs(solved.objective)):
        return None
    return Solved(solved.status, solved.raw, point, duals, cost, solved.lower_bound,
                  solved.gap, {**solved.info, "polished": True})


def _piece(program: GameProgram, v: FloatArray, scale: float, actives: list[np.ndarray],
           lead: np.ndarray) -> tuple[FloatArray, list[tuple[FloatArray, FloatArray]],
                                      float] | None:
    """The leader's objective over one piece: (point, duals, feasibility limit), or None.

    ``actives`` are each follower's active rows (slack zero; the others'
    multipliers zero), ``lead`` the leader's rows kept as equalities; the
    variables' bounds active at ``v`` are kept as equalities too.
    """
    N = program.size
    blocks = []  # per follower: (active rows, lambda offset, nu offset)
    size = N
    for f, active in zip(program.followers, actives):
        blocks.append((active, size, size + active.size))
        size += active.size + f.eq.rows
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
    limit = POLISH_TOL * max(1.0, float(np.max(np.abs(w), initial=0.0)))
    if float(np.max(np.abs(C @ w - np.array(rhs)), initial=0.0)) > limit:
        return None  # the piece's equalities have no solution near the point
    duals = []
    for f, (active, lam0, nu0) in zip(program.followers, blocks):
        lam = np.zeros(f.ineq.rows)
        lam[active] = w[lam0:lam0 + active.size]
        duals.append((lam, w[nu0:nu0 + f.eq.rows].copy()))
    return w[:N], duals, limit


__all__ = ["MAX_FLIPS", "POLISH_TOL", "polish"]
