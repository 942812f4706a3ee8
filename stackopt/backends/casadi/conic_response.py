r"""The TRUE follower with second-order cones, re-solved at a plan as a conic program.

A follower with ``follower_cones`` is never graded by the KKT system the
leader's NLP solved (:mod:`stackopt.backends.casadi.cones`): at the
leader's plan its own problem is posed again, from the same symbols
(:func:`~stackopt.backends.casadi.nlp.follower_system`), as a second-order
cone program in :math:`z = (u^F_0..u^F_{T-1}, x_1..x_T)`,

.. math::

    \min_z\ \tfrac12 z^\top P z + q^\top z \quad\text{s.t.}\quad
    D z + d = 0\ \text{(dynamics)},\quad g(z) \le 0,\quad H z + h = 0,\quad
    (a_k^\top z + b_k,\ C_k z + c_k) \in \mathcal K_{q_k + 1},

and solved by Clarabel through cvxpy (``cp.SOC``): an interior-point conic
solver sharing no numerics with IPOPT.  The data are read exactly from the
symbols at the plan: the cost's Hessian :math:`P` and the rows' Jacobians
must be constant in :math:`z` (a cost quadratic in the follower's
variables, rows affine, or quadratic and convex for inequalities, cones
affine), else a GameError names the piece.  Its KKT residuals are
recomputed from Clarabel's duals (cvxpy's signs: :math:`f + \lambda^\top
g + \nu^\top (\cdot)` for the rows, :math:`-(\mu_0 t + \mu^\top v)` for a
cone), in the schema's scalings as the IPOPT response's
(:data:`~stackopt.backends.casadi.response.KKT_RESIDUALS`).
"""

from __future__ import annotations

import importlib.util
import time
from typing import Any

import numpy as np

from ...exceptions import GameError
from ...games.player import PlayerModel
from ...residuals import of_cost
from ...result import Status
from .nlp import OLGame, Symbols, follower_system
from .solver import FloatArray, follower_kkt_residuals, max_abs

#: Clarabel's tolerances for the re-solve: ten times its defaults' (1e-8), so that the
#: grade's ``tol`` (1e-7 by default) measures the plan, not the re-solve; at 1e-10 it
#: ends "almost solved" on unstable games (spectral radius 2, T = 3).
CLARABEL_OPTIONS = {"tol_gap_abs": 1e-9, "tol_gap_rel": 1e-9, "tol_feas": 1e-9}

#: cvxpy's statuses as stackopt's (the same vocabulary; anything else a solver error).
STATUS_MAP = {"optimal": Status.OPTIMAL, "optimal_inaccurate": Status.OPTIMAL_INACCURATE,
              "infeasible": Status.INFEASIBLE, "infeasible_inaccurate": Status.INFEASIBLE,
              "unbounded": Status.UNBOUNDED, "unbounded_inaccurate": Status.UNBOUNDED,
              "user_limit": Status.USER_LIMIT}


class ConicResponse:
    """The follower's own problem as a second-order cone program, its data in symbols.

    Built once per game and model; :meth:`respond` evaluates the data at a
    plan and solves with Clarabel.

    Raises
    ------
    GameError
        When cvxpy or Clarabel is missing, or a piece is not of the class
        (a cost not quadratic in the follower's variables, an equality or
        dynamics row not affine, an inequality not quadratic).
    """

    def __init__(self, game: OLGame, model: PlayerModel, name: str = "follower") -> None:
        missing = [m for m in ("cvxpy", "clarabel") if importlib.util.find_spec(m) is None]
        if missing:
            raise GameError(f"{name}.follower_cones: the follower's independent conic "
                            f"re-solve needs {' and '.join(missing)} (pip install "
                            f"'stackopt[qp]')")
        import casadi as ca

        sym = Symbols.of(ca, game)
        fs = follower_system(ca, game, model, name, sym, False)
        assert fs.cones is not None
        z = fs.variables
        p = ca.vertcat(sym.x0, ca.vec(sym.UL))
        cost, dyn, h = fs.cost, ca.vec(fs.dyn), ca.vec(fs.h)
        g, s = ca.vec(fs.g), ca.vec(fs.cones.S)
        P = ca.hessian(cost, z)[0]
        if ca.depends_on(P, z):
            raise GameError(f"{name}.stage_cost: with follower_cones the follower's cost must "
                            f"be quadratic in its own controls and the states (its "
                            f"independent re-solve is a second-order cone program)")
        for what, rows in (("the dynamics", dyn), (f"{name}.equalities", h),
                           (f"{name}.follower_cones", s)):
            if rows.numel() and ca.depends_on(ca.jacobian(rows, z), z):
                raise GameError(f"{what}: with follower_cones it must be affine in the "
                                f"follower's own controls and the states")
        Jg = ca.jacobian(g, z)
        curved = [i for i in range(int(g.numel())) if ca.depends_on(Jg[i, :], z)]
        hessians = [ca.hessian(g[i], z)[0] for i in curved]
        if any(ca.depends_on(Hi, z) for Hi in hessians):
            raise GameError(f"{name}: with follower_cones an inequality must be affine or "
                            f"quadratic in the follower's own controls and the states")
        outs = [P, ca.gradient(cost, z), cost, ca.jacobian(dyn, z), dyn, Jg, g,
                ca.jacobian(h, z), h, ca.jacobian(s, z), s, *hessians]
        self._data = ca.Function("conic_data", [z, p], outs)
        self.nz, self.curved = int(z.numel()), curved
        self.sizes, self.T, self.n = fs.cones.sizes, game.horizon, game.n
        self.mF, self.name = int(sym.controls[0].size1()), name
        self.ng, self.nh = int(g.numel()), int(h.numel())

    def respond(self, x0: FloatArray, u_leader: FloatArray
                ) -> tuple[FloatArray, Status, dict[str, Any]]:
        """The follower's optimal controls at the plan, the status and the report.

        The report holds ``raw_status``, ``iterations``, ``solve_time``, ``x``
        (T+1, n), ``cost``, ``multipliers`` (empty: Clarabel's are not the
        leader NLP's, whose start they would be) and the KKT residuals of
        :data:`~stackopt.backends.casadi.response.KKT_RESIDUALS`.
        """
        import cvxpy as cp

        T, n, mF = self.T, self.n, self.mF
        pval = np.concatenate([x0, np.asarray(u_leader, dtype=float).ravel()])
        P, q, c, D, d, G, g0, H, h0, C, s0, *curves = (
            np.asarray(v, dtype=float) for v in self._data(np.zeros(self.nz), pval))
        q, d, g0, h0, s0 = (v.ravel() for v in (q, d, g0, h0, s0))
        z = cp.Variable(self.nz)
        sym_P = 0.5 * (P + P.T)
        if np.min(np.linalg.eigvalsh(sym_P), initial=0.0) < -1e-9 * max(1.0, max_abs(sym_P)):
            raise GameError(f"{self.name}.stage_cost: the follower's cost is not convex in "
                            f"its own controls and the states at this plan (its Hessian has "
                            f"a negative eigenvalue)")
        objective = 0.5 * cp.quad_form(z, cp.psd_wrap(sym_P)) + q @ z + float(c.reshape(()))
        dynamics = D @ z + d == 0
        constraints: list[Any] = [dynamics]
        affine = np.setdiff1d(np.arange(self.ng), self.curved)
        rows: list[Any] = []
        if affine.size:
            rows.append(G[affine] @ z + g0[affine] <= 0)
        for i, Hi in zip(self.curved, curves):
            Hs = 0.5 * (Hi + Hi.T)
            if np.min(np.linalg.eigvalsh(Hs)) < -1e-9 * max(1.0, max_abs(Hs)):
                raise GameError(f"{self.name}: inequality row {i} is not convex in the "
                                f"follower's variables")
            rows.append(0.5 * cp.quad_form(z, cp.psd_wrap(Hs)) + G[i] @ z + g0[i] <= 0)
        constraints += rows
        if self.nh:
            constraints.append(H @ z + h0 == 0)
        cones, blocks = [], []
        for t in range(T):
            at = t * sum(self.sizes)
            for size in self.sizes:
                block = slice(at, at + size)
                at += size
                blocks.append(block)
                cones.append(cp.SOC(C[block.start] @ z + s0[block.start],
                                    C[block.start + 1:block.stop] @ z
                                    + s0[block.start + 1:block.stop]))
        constraints += cones
        problem = cp.Problem(cp.Minimize(objective), constraints)
        start = time.perf_counter()
        try:
            problem.solve(solver=cp.CLARABEL, **CLARABEL_OPTIONS)
        except cp.error.SolverError as exc:
            raw = f"solver_error: {exc}"
        else:
            raw = str(problem.status)
        report: dict[str, Any] = {"raw_status": raw, "solver": "clarabel",
                                  "solve_time": time.perf_counter() - start,
                                  "iterations": getattr(problem.solver_stats, "num_iters", None),
                                  "multipliers": np.zeros(0)}
        status = STATUS_MAP.get(raw, Status.SOLVER_ERROR)
        if not status.ok or z.value is None:
            return np.full((T, mF), np.nan), status, report
        zv = np.asarray(z.value, dtype=float)
        # The Lagrangian's gradient from Clarabel's duals, term by term (cvxpy's signs).
        terms = [sym_P @ zv, q, D.T @ np.asarray(dynamics.dual_value, dtype=float).ravel()]
        lam = np.zeros(self.ng)
        values = G @ zv + g0
        if affine.size:
            lam[affine] = np.asarray(rows[0].dual_value, dtype=float).ravel()
        for k, (i, Hi) in enumerate(zip(self.curved, curves)):
            lam[i] = float(np.asarray(rows[k + bool(affine.size)].dual_value).ravel()[0])
            Hs = 0.5 * (Hi + Hi.T)
            values[i] = 0.5 * zv @ Hs @ zv + G[i] @ zv + g0[i]
            terms.append(lam[i] * (Hs @ zv))
        terms.append(G.T @ lam)
        if self.nh:
            terms.append(H.T @ np.asarray(constraints[-len(cones) - 1].dual_value,
                                          dtype=float).ravel())
        mu = np.concatenate([np.concatenate([np.atleast_1d(np.asarray(part, dtype=float)
                                                           ).ravel()
                                             for part in cone.dual_value])
                             for cone in cones])
        slack = C @ zv + s0
        terms.append(-(C.T @ mu))
        grad = np.sum(terms, axis=0)
        outside = [float(np.linalg.norm(slack[b.start + 1:b.stop]) - slack[b.start])
                   for b in blocks]
        dual_out = [float(np.linalg.norm(mu[b.start + 1:b.stop]) - mu[b.start])
                    for b in blocks]
        cost = float(problem.value)
        hval = H @ zv + h0 if self.nh else np.zeros(0)
        report.update(follower_kkt_residuals(grad, terms, np.concatenate([values, outside]),
                                             hval, cost))
        pairs = [abs(float(mu[b] @ slack[b])) for b in blocks]
        report["complementarity"] = of_cost(max(max_abs(lam * values), max(pairs)), cost)
        report["dual_feasibility"] = of_cost(max(float(np.max(-lam, initial=0.0)),
                                                 max(dual_out), 0.0), cost)
        report["cost"] = cost
        uF = zv[:T * mF].reshape(T, mF)
        report["x"] = np.vstack([x0, zv[T * mF:].reshape(T, n)])
        return uF, status, report


__all__ = ["CLARABEL_OPTIONS", "STATUS_MAP", "ConicResponse"]
