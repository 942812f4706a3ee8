r"""CasADi backend, k followers: the leader's NLP with every believed follower's KKT system.

Formulation (multiple shooting, open loop, an :class:`~stackopt.LQGame` with
a sequence of followers).  The decision variables are the states
:math:`x_1, \dots, x_T`, the leader's plan, every follower's controls
:math:`u^j_t` and its own costates :math:`p^j_{t+1}`.  Follower j's
Lagrangian, given the others' controls (they enter through the shared
dynamics),

.. math::

    \mathcal L^j = x_T^\top Q^j_T x_T + \sum_{t=0}^{T-1} \Big[x_t^\top Q^j x_t
    + u^{j\top}_t R^j u^j_t + p^{j\top}_{t+1} \big(A x_t + B^L u^L_t
    + \textstyle\sum_i B^i u^i_t - x_{t+1}\big)\Big],

and the leader solves

.. math::

    \min\ J^L \quad \text{s.t.}\quad \text{dynamics},\quad
    \nabla_{u^j} \mathcal L^j = 0,\ \nabla_{x} \mathcal L^j = 0\quad (j = 1..k):

the stacked KKT system of the followers' open-loop Nash equilibrium over
whole control sequences (necessary and sufficient: each follower's problem is
a convex QP in its own controls, :math:`R^j \succ 0`).  It is an
equality-constrained QP, solved exactly by its KKT system
(:class:`~stackopt.backends.casadi_kkt._EqualityQP`: one sparse LU per
belief, kept, so a re-solve from another :math:`x_0` is one
back-substitution), IPOPT only when that system is singular.  The believed
followers' :math:`(Q^j, R^j, Q^j_T)` are NLP parameters: the NLP is built once
per game structure (dynamics, horizon, leader) and re-solved for new
:math:`x_0` and beliefs.

The realized play is the TRUE followers' Nash response to the plan
(:func:`stackopt.play.realize_lq_followers`: their stacked KKT system at the
fixed plan, a square linear system, by the O(T) sweep of
:mod:`stackopt.lqfollowers`; unique or refused with
:class:`~stackopt.NashNotUnique`, so no optimistic selection is needed),
checked per follower and graded there, as for the lq and qp backends.
General convex games with several followers (constraints, the MPCC
homotopy) are not handled yet.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..game import LQGame, QuadraticCost
from ..lqfollowers import not_unique
from ..play import Strategy
from ..result import SolverStats

FloatArray = NDArray[np.float64]

OPEN_LOOP = "open_loop"


class FollowersProblem:
    """The leader's NLP against k quadratic followers' stacked KKT systems, built once."""

    def __init__(self, game: LQGame, solver_options: dict[str, Any]) -> None:
        import casadi as ca

        from .casadi_kkt import _EqualityQP

        start = time.perf_counter()
        SYM = ca.MX.sym  # see below why MX
        T, n, mL = game.horizon, game.n, game.m_leader
        ms, Bs = game.m_followers, game.B_followers
        x0 = SYM("x0", n)
        X = SYM("X", n, T)
        UL = SYM("UL", mL, T)
        Us = [SYM(f"U{j}", m, T) for j, m in enumerate(ms)]
        Ps = [SYM(f"P{j}", n, T) for j in range(len(ms))]
        # the believed followers' weights: parameters, so a new belief needs no rebuild
        Qs = [SYM(f"Q{j}", n, n) for j in range(len(ms))]
        Rs = [SYM(f"R{j}", m, m) for j, m in enumerate(ms)]
        QTs = [SYM(f"QT{j}", n, n) for j in range(len(ms))]
        # Whole-horizon matrix expressions (columns are stages) in MX, not stage loops in
        # SX: the graph has a few dozen nodes whatever T, and casadi's Jacobian of it
        # takes 0.05 s at n = 8, T = 100, two followers (1 s with SX stage loops).
        before = ca.horzcat(x0, X[:, :T - 1])            # x_0 .. x_{T-1}
        dyn = (ca.mtimes(game.A, before) + ca.mtimes(game.B_leader, UL)
               + sum(ca.mtimes(B, U) for B, U in zip(Bs, Us)) - X)
        stationarity = []
        for B, U, P, Q, R, QT in zip(Bs, Us, Ps, Qs, Rs, QTs):
            # the gradient of follower j's Lagrangian in (u^j, x_1..x_T), P[:, t] = p_{t+1}
            grad_u = 2.0 * ca.mtimes(R, U) + ca.mtimes(B.T, P)
            grad_x = ca.horzcat(2.0 * ca.mtimes(Q, X[:, :T - 1]) + ca.mtimes(game.A.T, P[:, 1:])
                                - P[:, :T - 1],
                                2.0 * ca.mtimes(QT, X[:, T - 1]) - P[:, T - 1])
            stationarity += [ca.vec(grad_u), ca.vec(grad_x)]
        L = game.leader
        leader_cost = (ca.dot(before, ca.mtimes(L.Q, before)) + ca.dot(UL, ca.mtimes(L.R, UL))
                       + ca.bilin(L.Q_terminal, X[:, T - 1], X[:, T - 1]))
        self.sizes = {"X": n * T, "UL": mL * T, **{f"U{j}": m * T for j, m in enumerate(ms)}}
        w = ca.vertcat(ca.vec(X), ca.vec(UL), *[ca.vec(U) for U in Us],
                       *[ca.vec(P) for P in Ps])
        p = ca.vertcat(x0, *[ca.vertcat(ca.vec(Q), ca.vec(R), ca.vec(QT))
                             for Q, R, QT in zip(Qs, Rs, QTs)])
        g = ca.vertcat(ca.vec(dyn), *stationarity)
        self.ncon, self.nw = int(g.numel()), int(w.numel())
        # the leader's weights are validated PSD (R > 0): its Hessian is convex
        self.equality_qp = _EqualityQP.build(ca, w, p, leader_cost, g, n, convex=True)
        self._nlp = {"x": w, "p": p, "f": leader_cost, "g": g}
        self._options = solver_options
        self._solver: Any = None  # IPOPT, built only if the KKT system is singular
        self.shape = (T, n, mL, ms)
        self.build_time = time.perf_counter() - start

    @staticmethod
    def parameters(x0: FloatArray, beliefs: tuple[QuadraticCost, ...]) -> FloatArray:
        """The NLP's parameter vector: x0, then each belief's vec(Q), vec(R), vec(Q_T)."""
        # casadi's vec is column-major
        return np.concatenate([x0] + [np.concatenate([b.Q.ravel("F"), b.R.ravel("F"),
                                                      b.Q_terminal.ravel("F")])
                                      for b in beliefs])

    def plan(self, x0: FloatArray, beliefs: tuple[QuadraticCost, ...],
             cached: bool) -> Strategy:
        """The leader's plan and the anticipated play, as a stacked :class:`Strategy`."""
        from .casadi_kkt import _nlpsol, _run_solver, map_status

        start = time.perf_counter()
        pval = self.parameters(x0, beliefs)
        solved = None if self.equality_qp is None else self.equality_qp.solve(pval)
        if solved is not None:
            w, _, residuals = solved
            raw, method = "kkt_solve", "followers_kkt_lu"
            status = map_status("Solve_Succeeded")
        else:
            if self._solver is None:
                import casadi as ca

                self._solver = _nlpsol(ca, "stackopt_followers_kkt", self._nlp, self._options,
                                       warm=False)
            out = _run_solver(self._solver, "the followers' KKT NLP", x0=np.zeros(self.nw),
                              p=pval, lbg=np.zeros(self.ncon), ubg=np.zeros(self.ncon))
            raw = str(self._solver.stats().get("return_status", "unknown"))
            status, method = map_status(raw), "followers_kkt_ipopt"
            w = np.asarray(out["x"], dtype=float).ravel()
            if raw == "Invalid_Number_Detected" or not np.all(np.isfinite(w)):
                raise not_unique("believed", "(the casadi backend's stacked KKT system)", 0.0)
            residuals = {}
        T, n, mL, ms = self.shape
        blocks, k = {}, 0
        for key, size in self.sizes.items():
            blocks[key] = w[k:k + size]
            k += size
        x = np.vstack([x0, blocks["X"].reshape(T, n)])
        uF = np.hstack([blocks[f"U{j}"].reshape(T, m) for j, m in enumerate(ms)])
        stats = SolverStats("casadi", method=method, raw_status=raw,
                            extra={"build_time": 0.0 if cached else self.build_time,
                                   "cached": cached})
        stats.solve_time = time.perf_counter() - start
        return Strategy(OPEN_LOOP, stats, u_leader=blocks["UL"].reshape(T, mL), x=x,
                        u_follower=uF, leader_residuals=residuals, status=status)


def structure_key(game: LQGame) -> tuple[Any, ...]:
    """What a built :class:`FollowersProblem` depends on (not x0, not the followers' weights)."""
    L = game.leader
    return ("followers", game.horizon, game.m_followers,
            *(np.ascontiguousarray(M).tobytes() for M in
              (game.A, game.B_leader, *game.B_followers, L.Q, L.R, L.Q_terminal)),
            game.A.shape, game.B_leader.shape)


__all__ = ["FollowersProblem", "structure_key"]
