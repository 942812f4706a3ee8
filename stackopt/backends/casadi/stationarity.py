r"""CasADi backend: the leader's MPCC stationarity at bi-active follower rows, and the escape.

The leader's NLP (:class:`~stackopt.backends.casadi.followers.FollowersProblem`)
is an MPCC: each follower row :math:`g_i \le 0` and its multiplier
:math:`\lambda_i \ge 0` are complementary, :math:`\lambda_i g_i = 0`.
Scholtes' relaxation converges to a C-stationary point at best; where a pair
is bi-active (:math:`\lambda_i = 0` and :math:`s_i = -g_i = 0`, both within
:data:`BIACTIVE`) such a point need not be a local minimum: the leader can
descend on one of the MPCC's pieces (for each bi-active pair, "row active"
:math:`g_i = 0,\ \lambda_i \ge 0` or "multiplier zero" :math:`\lambda_i = 0,\
g_i \le 0`).

The test is the linearized MPCC at :math:`w`: with the leader's gradient
:math:`\nabla f` and the rows' Jacobian :math:`J`, a direction :math:`d` in
the box :math:`\|d\|_\infty \le 1` that keeps the equalities, the active
rows (the leader's, its bounds; a strictly active pair's :math:`g_i = 0`, an
inactive pair's :math:`\lambda_i = 0`) and, at bi-active pairs,

.. math::

    J_i d \le 0,\quad d_{\lambda_i} \ge 0,\quad (J_i d)\, d_{\lambda_i} = 0 .

The point is B-stationary iff :math:`\min \nabla f^\top d = 0` over that
cone.  Without the last (complementarity) condition the cone is the relaxed
NLP's and its problem one LP (HiGHS, ``scipy.optimize.linprog``): value
0 there is S-stationarity (the relaxed NLP's KKT conditions, by LP duality),
which implies B-stationarity with no constraint qualification.  Otherwise
the union of the :math:`2^m` branches is one MILP (:meth:`Linearization.branches`:
a binary per bi-active pair, its big-M the bound the box proves), whatever
:math:`m`: a negative value is a descent branch (the point is not
B-stationary, proved), value 0 proves B-stationarity, and a MILP stopped at
:data:`TIME_LIMIT` without a descent leaves the verdict ``"unverified"``.

Where the point is not B-stationary its kind is read from the tightened
NLP's least-norm multipliers (:math:`\gamma_i` of :math:`g_i = 0`,
:math:`\eta_i` of :math:`\lambda_i \ge 0`): ``"C"`` when
:math:`\gamma_i \eta_i \ge 0` at every bi-active pair, else ``"weak"``.
The residual ``leader_mpcc_stationarity`` is the best branch's descent
:math:`-\min \nabla f^\top d / \max(1, \|\nabla f\|_\infty)` (the relaxed
LP's for ``"unverified"``), graded as every residual.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp
from scipy.optimize import Bounds, LinearConstraint, linprog, milp
from scipy.sparse.linalg import lsqr

from .sensitivity import COMPLEMENTARITY_RATIO
from .solver import FloatArray

#: A pair is bi-active when its multiplier and its slack are both at most this, relative
#: to max(1, the largest multiplier) and max(1, the largest slack); a leader row or bound
#: is active within this relative to max(1, \|bound\|).
BIACTIVE = 1e-6

#: ... or when both are at most this and neither exceeds the other by
#: ``sensitivity.COMPLEMENTARITY_RATIO``: a Scholtes step
#: ending at epsilon leaves a bi-active pair on :math:`\lambda_i s_i = \varepsilon`
#: (1.4e-4 and 7e-5 at epsilon = 1e-8), not at 0.
DEGENERATE = 1e-2

#: The branch MILP's time limit (seconds): beyond it the verdict is "unverified".
TIME_LIMIT = 10.0

#: Branch kinds of a bi-active pair.
ROW_ACTIVE, MULTIPLIER_ZERO = True, False


@dataclass
class Verdict:
    """The MPCC stationarity of a point of the leader's NLP.

    Attributes
    ----------
    kind : str
        ``"S"``, ``"B"``, ``"C"``, ``"weak"`` or ``"unverified"`` (see the
        module docstring); ``"strict"`` without bi-active pairs (strict
        complementarity: the NLP's own KKT conditions are the test);
        ``"cone"`` where a second-order cone pair is bi-active (not tested,
        :func:`~stackopt.backends.casadi.cones.biactive_cones`: ``descent`` 1).
    biactive : ndarray of int
        The bi-active pairs (indices of the followers' stacked rows).
    descent : float
        ``leader_mpcc_stationarity``: 0 when B-stationary.
    branch : ndarray of bool, or None
        The descent branch (``ROW_ACTIVE`` / ``MULTIPLIER_ZERO`` per bi-active pair).
    direction : ndarray, or None
        Its descent direction in the NLP's variables.
    test : str
        Which test decided: ``"relaxed LP"`` or ``"MILP"`` (and the branch's
        NLP, :meth:`within_tol`).
    """

    kind: str
    biactive: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    descent: float = 0.0
    branch: np.ndarray | None = None
    direction: FloatArray | None = None
    test: str = ""

    @property
    def stationary(self) -> bool:
        """Whether the point is proved B-stationary (or has no bi-active pair)."""
        return self.kind in ("strict", "S", "B")

    def within_tol(self) -> Verdict:
        """B-stationary to tol: the descent branch's own NLP solution does not lower the cost."""
        return Verdict("B", self.biactive, 0.0, test=f"{self.test}; its descent branch's NLP "
                                                     f"solution no better by tol")

    def report(self) -> dict[str, Any]:
        """What ``stats.extra["stationarity"]`` holds."""
        return {"kind": self.kind, "biactive": self.biactive.tolist(), "test": self.test,
                "descent": self.descent}

    def message(self, backend: str) -> str:
        """The warning of a point that is not proved B-stationary."""
        if self.kind == "cone":
            return (f"{backend} backend: the leader's plan is not proved B-stationary: the "
                    f"follower's cone pairs {self.biactive.tolist()} (stage by stage) have "
                    f"both (t, v) and its dual at the apex, where the conic pieces are not "
                    f"tested")
        what = {"C": "only C-stationary", "weak": "only weakly stationary",
                "unverified": "not proved B-stationary (its branch MILP stopped at "
                              "the time limit)"}[self.kind]
        return (f"{backend} backend: the leader's plan is {what} for its MPCC at the "
                f"bi-active follower rows {self.biactive.tolist()} (a descent of "
                f"{self.descent:.3g} on a branch, {self.test})")


@dataclass
class Linearization:
    r"""The leader's NLP linearized at ``w``: gradient, row Jacobian, rows, pairs' classes."""

    grad: FloatArray
    J: sp.csr_matrix
    w: FloatArray
    g: FloatArray
    problem: Any  # the FollowersProblem: its row slices and bounds
    biactive: np.ndarray
    active: np.ndarray    # strictly active pairs (g_i = 0 kept)
    inactive: np.ndarray  # inactive pairs (lambda_i = 0 kept)

    def cone(self) -> tuple[sp.csr_matrix, sp.csr_matrix, FloatArray, FloatArray]:
        r"""The relaxed cone: ``A_eq d = 0``, ``A_ub d <= 0``, ``lo <= d <= hi`` (the box in it).

        The bi-active pairs' rows :math:`J_i d \le 0` are the last rows of
        ``A_ub``, in the order of ``biactive``.
        """
        prob, J = self.problem, self.J
        nw = self.w.size
        lo, hi = -np.ones(nw), np.ones(nw)
        rows0 = prob.rows.start
        mus = np.arange(nw)[prob.mus]
        lo[mus[self.inactive]] = hi[mus[self.inactive]] = 0.0
        lo[mus[self.biactive]] = 0.0
        # the leader's rows after the complementarity rows, and its variable bounds
        rest = np.arange(prob.comp.stop, prob.ncon)
        scale = BIACTIVE * np.maximum(1.0, np.abs(np.where(np.isfinite(prob.ubg[rest]),
                                                           prob.ubg[rest], prob.lbg[rest])))
        equal = prob.lbg[rest] == prob.ubg[rest]
        at_upper = ~equal & (self.g[rest] >= prob.ubg[rest] - scale)
        at_lower = ~equal & (self.g[rest] <= prob.lbg[rest] + scale)
        free = np.ones(nw, dtype=bool)
        free[mus] = False
        near = BIACTIVE * np.maximum(1.0, np.abs(self.w))
        lo[free & (self.w <= prob.lbx + near)] = 0.0
        hi[free & (self.w >= prob.ubx - near)] = 0.0
        A_eq = J[np.concatenate([np.arange(prob.neq), rows0 + self.active, rest[equal]])]
        A_ub = sp.vstack([J[rest[at_upper]], -J[rest[at_lower]],
                          J[rows0 + self.biactive]]).tocsr()
        return A_eq, A_ub, lo, hi

    def relaxed(self) -> float:
        r"""Min :math:`\nabla f^\top d` on the relaxed cone (HiGHS LP): 0 iff S-stationary."""
        A_eq, A_ub, lo, hi = self.cone()
        res = linprog(self.grad, A_ub=A_ub, b_ub=np.zeros(A_ub.shape[0]), A_eq=A_eq,
                      b_eq=np.zeros(A_eq.shape[0]), bounds=np.column_stack([lo, hi]),
                      method="highs")
        return float(res.fun) if res.status == 0 else 0.0

    def branches(self, time_limit: float) -> tuple[float, np.ndarray | None,
                                                    FloatArray | None, bool]:
        r"""Min :math:`\nabla f^\top d` on the MPCC's linearized cone (HiGHS MILP).

        A binary :math:`z_i` per bi-active pair chooses its branch: "row
        active" :math:`J_i d = 0` (:math:`z_i = 1`) or "multiplier zero"
        :math:`d_{\lambda_i} = 0`, exactly as :math:`-M_i (1 - z_i) \le J_i d`
        and :math:`d_{\lambda_i} \le z_i`, with :math:`M_i = \|J_i\|_1`, the
        bound of :math:`|J_i d|` over the box (proved, not guessed).  Returns
        the value, the branch (``ROW_ACTIVE`` where :math:`z_i = 1`), the
        direction, and whether the value is proved (not stopped by ``time_limit``).
        """
        A_eq, A_ub, lo, hi = self.cone()
        nw, m = self.w.size, self.biactive.size
        Jb = self.J[self.problem.rows.start + self.biactive]
        M = np.maximum(np.asarray(abs(Jb).sum(axis=1)).ravel(), 1.0)
        mus = np.arange(nw)[self.problem.mus][self.biactive]
        pick = sp.csr_matrix((np.ones(m), (np.arange(m), mus)), shape=(m, nw))
        Z = sp.identity(m, format="csr")
        A = sp.vstack([sp.hstack([A_eq, sp.csr_matrix((A_eq.shape[0], m))]),
                       sp.hstack([A_ub, sp.csr_matrix((A_ub.shape[0], m))]),
                       sp.hstack([Jb, -sp.diags(M)]),
                       sp.hstack([pick, -Z])]).tocsr()
        lower = np.concatenate([np.zeros(A_eq.shape[0]), np.full(A_ub.shape[0], -np.inf),
                                -M, np.full(m, -np.inf)])
        upper = np.concatenate([np.zeros(A_eq.shape[0]), np.zeros(A_ub.shape[0]),
                                np.full(m, np.inf), np.zeros(m)])
        res = milp(np.concatenate([self.grad, np.zeros(m)]),
                   constraints=LinearConstraint(A, lower, upper),
                   integrality=np.concatenate([np.zeros(nw), np.ones(m)]),
                   bounds=Bounds(np.concatenate([lo, np.zeros(m)]),
                                 np.concatenate([hi, np.ones(m)])),
                   options={"time_limit": time_limit})
        if res.x is None:
            return 0.0, None, None, False
        return (float(res.fun), np.asarray(res.x[nw:]) > 0.5, np.asarray(res.x[:nw]),
                res.status == 0)

    def multipliers(self) -> tuple[FloatArray, FloatArray]:
        r"""Least-norm :math:`(\gamma, \eta)` at the bi-active pairs of the tightened NLP.

        :math:`\nabla f + J_E^\top \nu + \sum \gamma_i \nabla g_i - \sum \eta_i
        e_{\lambda_i} = 0` over the equalities, the active rows and both
        conditions of every bi-active pair (``lsqr``).
        """
        prob, J, bi = self.problem, self.J, self.biactive
        nw = self.w.size
        mus = np.arange(nw)[prob.mus]
        rows0 = prob.rows.start
        fixed = np.concatenate([mus[self.inactive], mus[bi]])
        E = sp.vstack([J[np.arange(prob.neq)], J[rows0 + self.active], J[rows0 + bi],
                       -sp.identity(nw, format="csr")[fixed]]).tocsr()
        coef = lsqr(E.T, -self.grad, atol=1e-14, btol=1e-14)[0]
        at = prob.neq + self.active.size
        return coef[at:at + bi.size], coef[at + bi.size + self.inactive.size:]


def linearize(prob: Any, w: FloatArray, pval: FloatArray) -> Linearization | None:
    """The linearization at ``w`` when it has bi-active pairs (None otherwise)."""
    g = np.asarray(prob.constraints(w, pval), dtype=float).ravel()
    mu, slack = w[prob.mus], -g[prob.rows]
    mu = mu / max(1.0, float(np.max(np.abs(mu), initial=0.0)))
    slack = slack / max(1.0, float(np.max(np.abs(slack), initial=0.0)))
    both = (np.maximum(mu, slack) <= BIACTIVE) | (
        (np.maximum(mu, slack) <= DEGENERATE)
        & (np.maximum(mu, slack) <= COMPLEMENTARITY_RATIO * np.minimum(mu, slack)))
    biactive = np.flatnonzero(both)
    if not biactive.size:
        return None
    grad, J, _ = prob.linearization(w, pval)
    J = sp.csr_matrix(J)
    rest = ~both
    # a pair not bi-active keeps the condition of its smaller member (relative)
    active = np.flatnonzero(rest & (slack <= mu))
    inactive = np.flatnonzero(rest & (slack > mu))
    return Linearization(np.asarray(grad, dtype=float).ravel(), J, w, g, prob, biactive,
                         active, inactive)


def verdict(prob: Any, w: FloatArray, pval: FloatArray, tol: float,
            time_limit: float = TIME_LIMIT) -> Verdict:
    """The MPCC stationarity of ``w`` (see the module docstring); ``tol`` on the descent."""
    lin = linearize(prob, w, pval)
    if lin is None:
        return Verdict("strict")
    scale = max(1.0, float(np.max(np.abs(lin.grad), initial=0.0)))
    relaxed = -lin.relaxed() / scale
    if relaxed <= tol:
        return Verdict("S", lin.biactive, 0.0, test="relaxed LP")
    value, branch, direction, proved = lin.branches(time_limit)
    descent = -value / scale
    if descent <= tol:
        if proved:
            return Verdict("B", lin.biactive, 0.0, test="MILP")
        return Verdict("unverified", lin.biactive, relaxed, test="MILP stopped at its "
                                                                 "time limit")
    gamma, eta = lin.multipliers()
    kind = "C" if np.all(gamma * eta >= -tol * scale * scale) else "weak"
    return Verdict(kind, lin.biactive, descent, branch, direction, "MILP")


def branch_bounds(prob: Any, v: Verdict, lbg: FloatArray, ubx: FloatArray
                  ) -> tuple[FloatArray, FloatArray]:
    r"""The NLP's bounds with ``v``'s branch fixed: :math:`g_i = 0` or :math:`\lambda_i = 0`."""
    assert v.branch is not None
    lbg, ubx = lbg.copy(), ubx.copy()
    lbg[prob.rows.start + v.biactive[v.branch == ROW_ACTIVE]] = 0.0
    mus = np.arange(ubx.size)[prob.mus]
    ubx[mus[v.biactive[v.branch == MULTIPLIER_ZERO]]] = 0.0
    return lbg, ubx


__all__ = ["BIACTIVE", "DEGENERATE", "TIME_LIMIT", "Linearization", "Verdict", "branch_bounds",
           "linearize", "verdict"]
