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


@dataclass(frozen=True)
class BoxedFollowersGame:
    """An open-loop game (x_{t+1} = A x_t + B_L uL_t + sum_j B_j u^j_t, one input each) with
    stage costs x'Qx + u'Ru (t < T) and x_T' Q x_T, each follower's input in [-box, box].

    :meth:`enumerate` is the leader's optimum over the followers' Nash responses
    (optimistic), by every pattern of their inputs (at the lower bound, at the
    upper one, free): on a pattern the responses are affine conditions on the
    condensed plan z = (uL, u^1, ..., u^k) (free inputs stationary and inside
    the box, bound ones with the gradient's sign), and the leader's convex QP
    over them is solved by cvxpy/Clarabel.
    """

    A: np.ndarray
    B_leader: np.ndarray
    B_followers: tuple[np.ndarray, ...]
    Q_leader: np.ndarray
    Q_followers: tuple[np.ndarray, ...]
    horizon: int
    box: float
    x0: np.ndarray

    def game(self) -> object:
        """The same game as a :class:`stackopt.games.convex.ConvexGame`."""
        from stackopt.games.convex import ConvexGame
        from stackopt.games.player import PlayerModel

        leader = PlayerModel.from_quadratic(so.QuadraticCost(self.Q_leader, np.eye(1)),
                                            "leader")
        followers = [PlayerModel.from_quadratic(so.QuadraticCost(Q, np.eye(1)), "follower",
                                                u_lower=[-self.box], u_upper=[self.box])
                     for Q in self.Q_followers]
        return ConvexGame(self.A, self.B_leader, list(self.B_followers), leader, followers,
                          horizon=self.horizon)

    def _condensed(self) -> tuple[np.ndarray, list[np.ndarray]]:
        """States (x_1..x_T stacked) = c + sum_b G_b z_b for the blocks b = leader, followers."""
        T, n = self.horizon, self.A.shape[0]
        powers = [np.linalg.matrix_power(self.A, k) for k in range(T + 1)]
        c = np.concatenate([powers[t + 1] @ self.x0 for t in range(T)])
        blocks = []
        for B in (self.B_leader, *self.B_followers):
            G = np.zeros((T * n, T))
            for t in range(T):
                for s in range(t + 1):
                    G[t * n:(t + 1) * n, s] = (powers[t - s] @ B).ravel()
            blocks.append(G)
        return c, blocks

    def cost(self, Q: np.ndarray, x: np.ndarray, u: np.ndarray) -> float:
        """sum_t x_t'Q x_t + u_t^2 (t < T) + x_T'Q x_T, x of shape (T + 1, n)."""
        return float(sum(x[t] @ Q @ x[t] for t in range(self.horizon + 1)) + u @ u)

    def enumerate(self) -> tuple[float, np.ndarray]:
        """The least leader cost over every pattern, and its plan uL (T,)."""
        import cvxpy as cp

        T, k = self.horizon, len(self.B_followers)
        c, G = self._condensed()
        z = [cp.Variable(T) for _ in range(k + 1)]
        x = c + sum(Gb @ zb for Gb, zb in zip(G, z))
        best, plan = np.inf, np.zeros(T)
        for pattern in itertools.product((-1, 0, 1), repeat=k * T):
            cons = []
            for j in range(k):
                Qbar = np.kron(np.eye(T), self.Q_followers[j])
                grad = 2 * G[j + 1].T @ Qbar @ x + 2 * z[j + 1]
                for t in range(T):
                    side = pattern[j * T + t]
                    if side == 0:
                        cons += [grad[t] == 0, cp.abs(z[j + 1][t]) <= self.box]
                    else:  # at the bound side * box: the gradient pushes outwards
                        cons += [z[j + 1][t] == side * self.box, side * grad[t] <= 0]
            Qbar = np.kron(np.eye(T), self.Q_leader)
            objective = cp.quad_form(x, cp.psd_wrap(Qbar)) + cp.sum_squares(z[0])
            prob = cp.Problem(cp.Minimize(objective), cons)
            prob.solve(solver=cp.CLARABEL)
            if prob.status == "optimal" and prob.value < best:
                best, plan = float(prob.value), np.asarray(z[0].value, dtype=float)
        return best + float(self.x0 @ self.Q_leader @ self.x0), plan


def random_boxed_followers(seed: int, horizon: int, k: int = 2) -> BoxedFollowersGame:
    """A random two-state game with k boxed followers (spectral radius 1.1)."""
    rng = np.random.default_rng(seed)
    n = 2
    A = rng.normal(size=(n, n))
    A *= 1.1 / max(abs(np.linalg.eigvals(A)))
    Bs = tuple(rng.normal(size=(n, 1)) for _ in range(k))
    Qs = []
    for _ in range(k):
        M = rng.normal(size=(n, n))
        Qs.append(M @ M.T / n + np.eye(n))
    return BoxedFollowersGame(A, rng.normal(size=(n, 1)), Bs, np.eye(n), tuple(Qs), horizon,
                              0.3, rng.normal(size=n) * 2)
