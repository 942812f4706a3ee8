"""An independent global optimum of small bilevel programs: every active set of the follower.

A follower with affine rows ``G_x x + G_y y + g_0 <= 0`` and objective
``0.5 y'Q y + (C x + c)'y`` (Q positive semidefinite) responds with the
solutions of its KKT system; for a fixed active set S the system is affine in
``(x, y, lambda_S)``:

    G_S (x, y) + g_S = 0,  G_rest (x, y) + g_rest <= 0,  lambda_S >= 0,
    Q y + C x + c + G_{y,S}' lambda_S = 0,

so the leader's convex objective over that piece is an LP (scipy's HiGHS)
or a convex QP (cvxpy with Clarabel), and the bilevel optimum (optimistic:
the leader picks among the follower's optima) is the least of the pieces'.
This path shares no numerics with SCIP or IPOPT: it is exhaustive
enumeration with other solvers, for problems of up to ~8 rows.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

import stackopt as so


@dataclass(frozen=True)
class LinearBilevel:
    """``min 0.5 z'P z + p'z`` over x in its box, y the follower's response (module doc)."""

    P: np.ndarray  # (nx + ny, nx + ny), positive semidefinite
    p: np.ndarray
    Q: np.ndarray  # (ny, ny)
    C: np.ndarray  # (ny, nx)
    c: np.ndarray
    Gx: np.ndarray  # (m, nx): the follower's rows, its bounds included
    Gy: np.ndarray
    g0: np.ndarray
    x_box: tuple[np.ndarray, np.ndarray]

    @property
    def nx(self) -> int:
        return self.Gx.shape[1]

    @property
    def ny(self) -> int:
        return self.Gy.shape[1]

    def problem(self) -> so.Bilevel:
        """The same problem as a :class:`stackopt.Bilevel` (CasADi callables)."""
        import casadi as ca

        nx = self.nx

        def leader(x: object, y: object) -> object:
            z = ca.vertcat(x, y)
            return 0.5 * ca.mtimes([z.T, ca.DM(self.P), z]) + ca.mtimes(ca.DM(self.p).T, z)

        def follower(x: object, y: object) -> object:
            return 0.5 * ca.mtimes([y.T, ca.DM(self.Q), y]) + ca.mtimes(
                (ca.mtimes(ca.DM(self.C), x) + ca.DM(self.c)).T, y)

        def rows(x: object, y: object) -> object:
            return ca.mtimes(ca.DM(self.Gx), x) + ca.mtimes(ca.DM(self.Gy), y) + ca.DM(self.g0)

        return so.Bilevel(nx, self.ny, leader, follower, follower_constraints=rows,
                          leader_bounds=self.x_box)

    def enumerate(self) -> float:
        """The optimistic bilevel optimum: the least leader cost over every active set."""
        best = np.inf
        for size in range(self.Gx.shape[0] + 1):
            for active in itertools.combinations(range(self.Gx.shape[0]), size):
                best = min(best, self._piece(np.array(active, dtype=int)))
        return best

    def _piece(self, active: np.ndarray) -> float:
        nx, ny, k = self.nx, self.ny, active.size
        G = np.hstack([self.Gx, self.Gy])
        rest = np.setdiff1d(np.arange(G.shape[0]), active)
        # variables w = (x, y, lambda_S)
        A_eq = np.vstack([np.hstack([G[active], np.zeros((k, k))]),
                          np.hstack([self.C, self.Q, self.Gy[active].T])])
        b_eq = np.concatenate([-self.g0[active], -self.c])
        A_ub = np.hstack([G[rest], np.zeros((rest.size, k))])
        b_ub = -self.g0[rest]
        lo = list(self.x_box[0]) + [None] * ny + [0.0] * k
        hi = list(self.x_box[1]) + [None] * ny + [None] * k
        if not np.any(self.P):
            from scipy.optimize import linprog

            cost = np.concatenate([self.p, np.zeros(k)])
            out = linprog(cost, A_ub=A_ub if rest.size else None,
                          b_ub=b_ub if rest.size else None, A_eq=A_eq, b_eq=b_eq,
                          bounds=list(zip(lo, hi)), method="highs")
            return float(out.fun) if out.status == 0 else np.inf
        import cvxpy as cp

        w = cp.Variable(nx + ny + k)
        z = w[:nx + ny]
        cons = [A_eq @ w == b_eq, w[:nx] >= self.x_box[0], w[:nx] <= self.x_box[1]]
        if rest.size:
            cons.append(A_ub @ w <= b_ub)
        if k:
            cons.append(w[nx + ny:] >= 0)
        prob = cp.Problem(cp.Minimize(0.5 * cp.quad_form(z, cp.psd_wrap(self.P)) + self.p @ z),
                          cons)
        prob.solve(solver=cp.CLARABEL)
        return float(prob.value) if prob.status == "optimal" else np.inf


def random_linear_bilevel(seed: int, kind: str, nx: int = 1, ny: int = 2,
                          rows: int = 2) -> LinearBilevel:
    """A random LP-LP, QP-LP or QP-QP bilevel program with boxes on x and y.

    The follower's rows are drawn through an interior point of the boxes, so
    its feasible set is not empty for some x; its bounds 0 <= y <= 10 are rows.
    """
    rng = np.random.default_rng(seed)
    n = nx + ny
    if kind == "LP-LP":
        P = np.zeros((n, n))
    else:
        M = rng.normal(size=(n, n))
        P = M @ M.T / n
    p = rng.normal(size=n) * 3
    if kind == "QP-QP":
        M = rng.normal(size=(ny, ny))
        Q = M @ M.T / ny + 0.5 * np.eye(ny)
    else:
        Q = np.zeros((ny, ny))
    C = rng.normal(size=(ny, nx))
    c = rng.normal(size=ny) * 3
    Gx = rng.normal(size=(rows, nx))
    Gy = rng.normal(size=(rows, ny))
    centre = np.concatenate([rng.uniform(2, 8, nx), rng.uniform(2, 8, ny)])
    g0 = -(np.hstack([Gx, Gy]) @ centre) - rng.uniform(0.5, 3, rows)
    # the bounds 0 <= y <= 10 as the follower's rows
    Gx = np.vstack([Gx, np.zeros((2 * ny, nx))])
    Gy = np.vstack([Gy, -np.eye(ny), np.eye(ny)])
    g0 = np.concatenate([g0, np.zeros(ny), -10 * np.ones(ny)])
    return LinearBilevel(P, p, Q, C, c, Gx, Gy, g0, (np.zeros(nx), 10 * np.ones(nx)))
