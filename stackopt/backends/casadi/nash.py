r"""CasADi backend, k followers: the modelled followers' Nash response to a fixed plan.

The followers' stacked KKT system of a
:class:`~stackopt.backends.casadi.followers.FollowersProblem` with the
leader's plan fixed (its rows without the leader's, ``response_nlp``): the
realized play of k TRUE followers, and a warm start's believed response.
Without bounds it is a square linear system; with bounds the
complementarity is an exact penalty, polished on its active set, and where
the penalty stops above 0 the smoothed Fischer-Burmeister equations take
over (:meth:`NashResponse.respond`).  The grade of the response (each
follower's own problem) is the solving layer's.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .solver import FloatArray, build_nlpsol, run_solver

#: A response at a fixed plan counts as complementary (the penalty's answer kept) below
#: this relative complementarity
#: (:meth:`~stackopt.backends.casadi.followers.FollowersProblem.complementarity`).
RESPONSE_COMPLEMENTARITY = 1e-10

#: The smoothing of the Fischer-Burmeister response (mu s = delta), decreasing: started
#: large, where the system is nearly the followers' unconstrained one (from delta = 1e-2
#: or 1 IPOPT reported local infeasibility on plans made against a wrong belief, n = 3,
#: T = 8; from 1e2 the continuation reached mu s ~ 1e-18 there).
FB_SCHEDULE: tuple[float, ...] = (1e2, 1e1, 1.0, 1e-1, 1e-2, 1e-4, 1e-6, 1e-8, 1e-10,
                                  1e-12, 1e-14)


class NashResponse:
    """The Nash response to a fixed plan on a FollowersProblem's rows, with its IPOPT instances.

    Parameters
    ----------
    problem : FollowersProblem
        Read for its response NLP (``response_nlp``: the followers' rows,
        the complementarity penalty), rows (``constraints``, ``neq``,
        ``nineq``, ``rows``, ``mus``, ``ul``), bounds, parameters and
        :meth:`~stackopt.backends.casadi.followers.FollowersProblem.complementarity`.
    """

    def __init__(self, problem: Any) -> None:
        self.problem = problem
        #: IPOPT instances of the response, built when first needed
        self.solvers: dict[str, Any] = {}
        #: the last response's point (the problem's decision vector)
        self.last_response: FloatArray = np.zeros(0)

    def respond(self, x0: FloatArray, followers: Any, u_leader: FloatArray,
                start: Any = None, states: Any = None
                ) -> tuple[FloatArray, FloatArray, str, float]:
        r"""The modelled followers' Nash response to a fixed plan: (x, controls, raw, comp).

        Their stacked KKT system with the plan fixed.  Without bounds it is a
        square linear system (solved by IPOPT in one Newton step); with bounds
        the complementarity :math:`\mu \circ (E u - e) = 0` is the objective,
        :math:`\min \sum -\mu \circ (E u - e) \ge 0` subject to the
        stationarity, the rows and :math:`\mu \ge 0`: zero exactly at a
        Nash response (an exact penalty, more robust at a fixed plan than the
        Scholtes homotopy, which IPOPT reported infeasible there).  A response
        that is not unique is then any of them, not the leader's preferred
        one: ``follower_unique`` is reported None (not determined).
        ``start``: the anticipated stacked controls, where IPOPT starts
        (``states``, (T+1, n): and the anticipated states).  The point is kept
        as :attr:`last_response` (for
        :meth:`~stackopt.backends.casadi.followers.FollowersProblem.follower_residuals`).
        """
        import casadi as ca

        problem = self.problem
        pval = problem.parameters(x0, followers)
        if "response" not in self.solvers:
            self.solvers["response"] = build_nlpsol(ca, "stackopt_followers_nash",
                                                    problem.response_nlp, problem.options,
                                                    warm=False)
        solver = self.solvers["response"]
        lbx, ubx = problem.lbx.copy(), problem.ubx.copy()
        # vec(UL) of the (m_L, T) symbol is the (T, m_L) plan read row by row
        lbx[problem.ul] = ubx[problem.ul] = np.asarray(u_leader, dtype=float).ravel()
        w0 = np.zeros(problem.nw)
        w0[problem.ul] = lbx[problem.ul]
        T, n, mL, ms = problem.shape
        if start is not None:
            at = (n + mL) * T
            for j, u in enumerate(np.split(np.asarray(start), np.cumsum(ms)[:-1], axis=1)):
                w0[at:at + u.size] = u.ravel()
                at += u.size
        if states is not None and np.all(np.isfinite(states)):
            w0[:n * T] = np.asarray(states, dtype=float)[1:].ravel()
        nrow = problem.neq + problem.nineq
        lbg, ubg = np.zeros(nrow), np.zeros(nrow)
        lbg[problem.neq:] = -np.inf
        out = run_solver(solver, "the followers' Nash response", x0=w0, p=pval, lbx=lbx,
                          ubx=ubx, lbg=lbg, ubg=ubg)
        raw = str(solver.stats().get("return_status", "unknown"))
        w = np.asarray(out["x"], dtype=float).ravel()
        if problem.mpcc and raw == "Solve_Succeeded":
            w = self._polish(w, pval, lbx, ubx, lbg, ubg)
        if problem.mpcc and not (raw == "Solve_Succeeded" and problem.complementarity(w, pval)
                                 <= RESPONSE_COMPLEMENTARITY):
            # The penalty stopped at a local minimum above 0 (it is not convex): the
            # smoothed Fischer-Burmeister system instead, a square system Newton solves
            w, raw = self._fischer_burmeister(w0, w, raw, pval, lbx, ubx, lbg, ubg)
        self.last_response = w
        x, _, uF = problem.unpack(w, x0)
        return x, uF, raw, problem.complementarity(w, pval)

    def _polish(self, w: FloatArray, pval: FloatArray, lbx: FloatArray, ubx: FloatArray,
                lbg: FloatArray, ubg: FloatArray) -> FloatArray:
        """Polish a response on its active set (see :meth:`respond`); ``w`` if it fails.

        The interior-point answer is ~1e-7 off at a bound: the active rows as
        equalities, the other rows' multipliers zero, a square system; kept
        only if it solves.
        """
        import casadi as ca

        problem = self.problem
        solver = self.solvers["response"]
        evaluate = ca.Function("rows", [problem.response_nlp["x"], problem.response_nlp["p"]],
                               [problem.response_nlp["g"]])
        g_rows = np.asarray(evaluate(w, pval)).ravel()[problem.neq:]
        active = -g_rows <= 1e-6 * max(1.0, float(np.max(np.abs(g_rows), initial=0.0)))
        lbg2, ubg2, lbx2, ubx2 = lbg.copy(), ubg.copy(), lbx.copy(), ubx.copy()
        lbg2[problem.neq:][active] = 0.0
        ubx2[problem.mus][~active] = 0.0
        polished = run_solver(solver, "the followers' Nash response (polish)", x0=w,
                               p=pval, lbx=lbx2, ubx=ubx2, lbg=lbg2, ubg=ubg2)
        wp = np.asarray(polished["x"], dtype=float).ravel()
        rows = np.asarray(evaluate(wp, pval)).ravel()
        exact = (float(np.max(np.abs(rows[:problem.neq]), initial=0.0)) <= 1e-10
                 * max(1.0, float(np.max(np.abs(wp), initial=0.0)))
                 and float(np.max(rows[problem.neq:], initial=0.0)) <= 1e-12)
        if str(solver.stats().get("return_status")) == "Solve_Succeeded" and exact:
            return wp
        return w

    def _fischer_burmeister(self, w0: FloatArray, w: FloatArray, raw: str, pval: FloatArray,
                            lbx: FloatArray, ubx: FloatArray, lbg: FloatArray,
                            ubg: FloatArray) -> tuple[FloatArray, str]:
        r"""The followers' Nash response by the smoothed Fischer-Burmeister equations.

        The complementarity :math:`\mu \ge 0,\ s = -g \ge 0,\ \mu s = 0` as
        :math:`\mu + s - \sqrt{\mu^2 + s^2 + 2\delta} = 0` (that is,
        :math:`\mu, s > 0,\ \mu s = \delta`): with the stationarity and the
        dynamics a square smooth system at a fixed plan, solved by IPOPT
        (no objective) for :data:`FB_SCHEDULE`, each step from the previous,
        then polished on its active set.  Kept when it is complementary to
        :data:`RESPONSE_COMPLEMENTARITY`, else the previous ``w``.
        """
        import casadi as ca

        problem = self.problem
        if "fischer_burmeister" not in self.solvers:
            x, p = problem.response_nlp["x"], problem.response_nlp["p"]
            delta = type(x).sym("delta")
            g = problem.response_nlp["g"]
            mu, slack = x[problem.mus], -g[problem.neq:]
            fb = mu + slack - ca.sqrt(mu ** 2 + slack ** 2 + 2 * delta)
            self.solvers["fischer_burmeister"] = build_nlpsol(
                ca, "stackopt_followers_nash_fb",
                {"x": x, "p": ca.vertcat(p, delta), "f": 0,
                 "g": ca.vertcat(g[:problem.neq], fb)},
                problem.options, warm=False)
        solver = self.solvers["fischer_burmeister"]
        lbx2 = lbx.copy()
        lbx2[problem.mus] = -np.inf   # the equations keep mu >= 0
        lbg2, ubg2 = np.zeros(lbg.size), np.zeros(ubg.size)
        # delta in the units of mu s: the penalty's point gives their scale
        scale = 1.0
        if np.all(np.isfinite(w)):
            g_rows = np.asarray(problem.constraints(w, pval)).ravel()[problem.rows]
            scale = max(1.0, float(np.max(np.abs(w[problem.mus]), initial=0.0))
                        * float(np.max(np.abs(g_rows), initial=0.0)))
        # from the anticipated play (the penalty's point may be a poor local one), then
        # from the penalty's point
        for v in (w0.copy(), w.copy() if np.all(np.isfinite(w)) else None):
            if v is None:
                continue
            for delta in FB_SCHEDULE:
                out = run_solver(solver, "the followers' Nash response (Fischer-Burmeister)",
                                  x0=v, p=np.concatenate([pval, [delta * scale]]), lbx=lbx2,
                                  ubx=ubx, lbg=lbg2, ubg=ubg2)
                status = str(solver.stats().get("return_status", "unknown"))
                if status not in ("Solve_Succeeded", "Solved_To_Acceptable_Level"):
                    break
                v = np.asarray(out["x"], dtype=float).ravel()
            else:
                break
        else:
            return w, raw
        v = np.maximum(v, lbx)   # mu >= -rounding
        v = self._polish(v, pval, lbx, ubx, lbg, ubg)
        if problem.complementarity(v, pval) <= min(RESPONSE_COMPLEMENTARITY,
                                                   problem.complementarity(w, pval)) \
                or raw != "Solve_Succeeded":
            # the polished point is graded by its residuals, whatever the last step said
            return v, "Solve_Succeeded"
        return w, raw


__all__ = ["FB_SCHEDULE", "RESPONSE_COMPLEMENTARITY", "NashResponse"]
