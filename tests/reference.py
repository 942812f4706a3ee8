"""An independent reference for LQ open-loop plays: sparse KKT solves written here.

It shares no code with stackopt's numerics (no recursion, no TPBVP blocks):
both problems are equality-constrained QPs in multiple-shooting form, whose
KKT systems are assembled from the game's matrices and solved by one sparse LU
factorization.  Multiple shooting keeps every state a variable, so unstable
dynamics do not amplify rounding the way an open-loop re-roll would.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

import stackopt as so


class _Index:
    """Offsets of named blocks of one stacked variable vector."""

    def __init__(self, **sizes: int) -> None:
        self.offsets: dict[str, int] = {}
        self.size = 0
        for name, size in sizes.items():
            self.offsets[name] = self.size
            self.size += size

    def __call__(self, name: str, t: int, width: int) -> slice:
        start = self.offsets[name] + t * width
        return slice(start, start + width)


def _solve_eqp(H: sp.spmatrix, c: np.ndarray, E: sp.spmatrix, b: np.ndarray) -> np.ndarray:
    """argmin 1/2 w'Hw + c'w s.t. E w = b, by the KKT system [[H, E'], [E, 0]]."""
    K = sp.bmat([[H, E.T], [E, None]], format="csc")
    rhs = np.concatenate([-c, b])
    return spla.splu(K).solve(rhs)[:H.shape[0]]


def _linear_terms(H: sp.lil_matrix, idx: _Index, u: str, cost: so.QuadraticCost,
                  x0: np.ndarray, T: int, n: int, m: int) -> np.ndarray:
    """Add a cost's cross terms 2 x_t' S u_t to H (t >= 1); return its linear part c.

    The objective is 1/2 w'Hw + c'w, so the cost's 2 q'x_t, 2 r'u_t, 2 q_T'x_T
    and the cross term with the fixed x_0 (2 x_0' S u_0) enter c doubled.
    """
    c = np.zeros(idx.size)
    for t in range(T):
        if t >= 1:
            H[idx("x", t - 1, n), idx(u, t, m)] = 2 * cost.S
            H[idx(u, t, m), idx("x", t - 1, n)] = 2 * cost.S.T
            c[idx("x", t - 1, n)] += 2 * cost.q
        c[idx(u, t, m)] += 2 * cost.r
    c[idx(u, 0, m)] += 2 * cost.S.T @ x0
    c[idx("x", T - 1, n)] += 2 * cost.q_terminal
    return c


def follower_response(game: so.LQGame, cost: so.QuadraticCost, u_leader: np.ndarray,
                      x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The follower's OL best response to a plan: (x (T+1, n), u_follower (T, m_F))."""
    T = game.horizon
    return follower_response_tv(*(np.broadcast_to(M, (T,) + M.shape) for M in (
        game.A, game.B_leader, game.B_follower)), cost, u_leader, x0)


def follower_response_tv(A: np.ndarray, B_leader: np.ndarray, B_follower: np.ndarray,
                         cost: so.QuadraticCost, u_leader: np.ndarray,
                         x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`follower_response` with per-step dynamics A (T, n, n), B (T, n, m)."""
    T, n = A.shape[0], A.shape[1]
    mF = B_follower.shape[2]
    idx = _Index(x=n * T, u=mF * T)
    H = sp.lil_matrix((idx.size, idx.size))
    for t in range(T):
        if t >= 1:
            H[idx("x", t - 1, n), idx("x", t - 1, n)] = 2 * cost.Q
        H[idx("u", t, mF), idx("u", t, mF)] = 2 * cost.R
    H[idx("x", T - 1, n), idx("x", T - 1, n)] = 2 * cost.Q_terminal
    c = _linear_terms(H, idx, "u", cost, x0, T, n, mF)
    E = sp.lil_matrix((n * T, idx.size))
    b = np.zeros(n * T)
    for t in range(T):  # x_{t+1} - A_t x_t - B^F_t u_t = B^L_t u^L_t
        rows = slice(t * n, (t + 1) * n)
        E[rows, idx("x", t, n)] = np.eye(n)
        if t >= 1:
            E[rows, idx("x", t - 1, n)] = -A[t]
        E[rows, idx("u", t, mF)] = -B_follower[t]
        b[rows] = B_leader[t] @ u_leader[t] + (A[0] @ x0 if t == 0 else 0.0)
    w = _solve_eqp(H.tocsc(), c, E.tocsc(), b)
    x = np.vstack([x0, w[:n * T].reshape(T, n)])
    return x, w[n * T:].reshape(T, mF)


def olse(game: so.LQGame, belief: so.QuadraticCost, x0: np.ndarray) -> np.ndarray:
    """The leader's OLSE plan against ``belief``: its QP with the belief's KKT conditions.

    Variables x_1..x_T, u^L, u^F, p_1..p_T; constraints: the dynamics, the
    belief's stationarity R u^F_t + S' x_t + r + B^F' p_{t+1} = 0, costates
    p_t = Q x_t + S u^F_t + q + A' p_{t+1} (t = 1..T-1) and p_T = Q_T x_T + q_T
    (the terms S, q, r, q_T of the costs, zero for the paper's).
    """
    T, n, mL, mF = game.horizon, game.n, game.m_leader, game.m_follower
    idx = _Index(x=n * T, uL=mL * T, uF=mF * T, p=n * T)
    L = game.leader
    H = sp.lil_matrix((idx.size, idx.size))
    for t in range(1, T):
        H[idx("x", t - 1, n), idx("x", t - 1, n)] = 2 * L.Q
    H[idx("x", T - 1, n), idx("x", T - 1, n)] = 2 * L.Q_terminal
    for t in range(T):
        H[idx("uL", t, mL), idx("uL", t, mL)] = 2 * L.R
    c = _linear_terms(H, idx, "uL", L, x0, T, n, mL)
    rows = n * T + mF * T + n * T
    E = sp.lil_matrix((rows, idx.size))
    b = np.zeros(rows)
    r = 0
    for t in range(T):  # dynamics
        E[r:r + n, idx("x", t, n)] = np.eye(n)
        if t >= 1:
            E[r:r + n, idx("x", t - 1, n)] = -game.A
        else:
            b[r:r + n] = game.A @ x0
        E[r:r + n, idx("uL", t, mL)] = -game.B_leader
        E[r:r + n, idx("uF", t, mF)] = -game.B_follower
        r += n
    for t in range(T):  # R u_t + S' x_t + B' p_{t+1} = -r (p_{t+1} is block t)
        E[r:r + mF, idx("uF", t, mF)] = belief.R
        E[r:r + mF, idx("p", t, n)] = game.B_follower.T
        if t >= 1:
            E[r:r + mF, idx("x", t - 1, n)] = belief.S.T
            b[r:r + mF] = -belief.r
        else:
            b[r:r + mF] = -belief.r - belief.S.T @ x0
        r += mF
    for t in range(1, T):  # p_t - Q x_t - S u_t - A' p_{t+1} = q
        E[r:r + n, idx("p", t - 1, n)] = np.eye(n)
        E[r:r + n, idx("x", t - 1, n)] = -belief.Q
        E[r:r + n, idx("uF", t, mF)] = -belief.S
        E[r:r + n, idx("p", t, n)] = -game.A.T
        b[r:r + n] = belief.q
        r += n
    E[r:r + n, idx("p", T - 1, n)] = np.eye(n)  # p_T - Q_T x_T = q_T
    E[r:r + n, idx("x", T - 1, n)] = -belief.Q_terminal
    b[r:r + n] = belief.q_terminal
    w = _solve_eqp(H.tocsc(), c, E.tocsc(), b)
    start = idx.offsets["uL"]
    return w[start:start + mL * T].reshape(T, mL)


def realized_leader_cost(game: so.LQGame, belief: so.QuadraticCost | None,
                         x0: np.ndarray) -> float:
    """The leader's cost when it plans against ``belief`` and the TRUE follower responds."""
    plan = olse(game, game.follower if belief is None else belief, x0)
    x, _ = follower_response(game, game.follower, plan, x0)
    return game.leader.total(x, plan)


def feedback_stage_gradients(game: so.LQGame, leader_policy, follower_policy,
                             follower: so.QuadraticCost, t: int, x: np.ndarray,
                             u_leader: np.ndarray) -> tuple[float, float]:
    """The FB Stackelberg conditions at stage t by simulation only (no recursion).

    ``leader_policy(s, x)`` and ``follower_policy(s, x, uL)`` are played from
    stage t on.  The follower's cost-to-go from (t, x) with the leader's action
    ``u_leader`` fixed, as a function of its own action u^F_t, and the leader's
    cost-to-go from (t, x) as a function of u^L_t (the follower reacting by its
    policy), are quadratics; their gradients at the policies' actions are
    central differences with unit steps, exact for quadratics up to rounding.
    Returns both gradients' max-abs, each relative to the cost-to-go values.
    """
    T = game.horizon
    A, BL, BF = game.A, game.B_leader, game.B_follower

    def play(uL_t: np.ndarray, uF_t: np.ndarray | None) -> tuple[float, float]:
        xs, uLs, uFs = [x], [uL_t], []
        uFs.append(follower_policy(t, x, uL_t) if uF_t is None else uF_t)
        for s in range(t, T):
            if s > t:
                uLs.append(leader_policy(s, xs[-1]))
                uFs.append(follower_policy(s, xs[-1], uLs[-1]))
            xs.append(A @ xs[-1] + BL @ uLs[-1] + BF @ uFs[-1])
        X, UL, UF = np.array(xs), np.array(uLs), np.array(uFs)
        return game.leader.total(X, UL), follower.total(X, UF)

    def gradient(f, u: np.ndarray) -> tuple[float, float]:
        g, scale = np.zeros(u.size), abs(f(u))
        for i in range(u.size):
            e = np.zeros(u.size)
            e[i] = 1.0
            hi, lo = f(u + e), f(u - e)
            g[i] = 0.5 * (hi - lo)
            scale = max(scale, abs(hi), abs(lo))
        return float(np.abs(g).max()), scale

    uF_t = follower_policy(t, x, u_leader)
    gF, sF = gradient(lambda v: play(u_leader, v)[1], uF_t)
    uL_t = leader_policy(t, x)
    gL, sL = gradient(lambda v: play(v, None)[0], uL_t)
    return gF / max(sF, 1e-300), gL / max(sL, 1e-300)


# --------------------------------------------------------------------------
# Feedback with k followers and affine terms: dynamic programming by simulation
# --------------------------------------------------------------------------

def _quadratic_fit(value, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Hessian S and gradient s at 0 of a quadratic ``value(X)`` (columns are points).

    By central differences with unit steps:

    :math:`S_{ab} = [V(e_a + e_b) - V(e_a - e_b) - V(-e_a + e_b) + V(-e_a - e_b)] / 4`
    and :math:`s_a = [V(e_a) - V(-e_a)] / 2`: exact on a quadratic (up to rounding).
    """
    eye = np.eye(n)
    points = [eye[:, [a]] * sa + eye[:, [b]] * sb for a in range(n) for b in range(n)
              for sa, sb in ((1, 1), (1, -1), (-1, 1), (-1, -1))]
    points += [eye[:, [a]] * sign for a in range(n) for sign in (1, -1)]
    v = value(np.hstack(points))
    quad = v[:4 * n * n].reshape(n, n, 4) @ np.array([1.0, -1.0, -1.0, 1.0]) / 4
    lin = v[4 * n * n:].reshape(n, 2) @ np.array([0.5, -0.5])
    return 0.5 * (quad + quad.T), lin


def affine_feedback_followers(A: np.ndarray, B_leader: np.ndarray, B_follower: np.ndarray,
                              c: np.ndarray, H: list[np.ndarray], g: list[np.ndarray],
                              H_terminal: list[np.ndarray], g_terminal: list[np.ndarray],
                              sizes: tuple[int, ...], leader_policy=None) -> dict[str, list]:
    r"""The FB Stackelberg equilibrium with k followers of an affine LQ game, by simulation.

    Players 0 (leader) and 1..k (followers), each with stage cost
    :math:`\tfrac12 z^\top H^p_t z + g^{p\top}_t z`, :math:`z = (x, u^L, u^1..u^k)`,
    terminal :math:`\tfrac12 x^\top H^p_T x + g^{p\top}_T x`, dynamics
    :math:`x_{t+1} = A_t x + B^L_t u^L + B^F_t u^F + c_t` (all per stage).  Backwards
    in t: each player's cost-to-go from t+1 under the policies already found is
    SIMULATED (the affine play from many states, its costs summed) and fitted by
    central differences (exact on quadratics); the stage Q-functions are then
    differentiated by central differences too, the followers' Nash is the stacked
    solve of their own rows of stationarity, and the leader minimizes its
    Q-function with that response substituted.  No recursion formula is used.

    ``leader_policy = (K, k)``, :math:`u^L = k - K x`, fixes the leader (the
    followers' Nash response to it).  Returns the stage policies
    ``KL, kL`` (:math:`u^L = kL - KL\,x`) and ``Rx, RL, r`` (:math:`u^F = r - R^x x - R^L u^L`).
    """
    T, n = A.shape[0], A.shape[1]
    mL, mF = B_leader.shape[2], B_follower.shape[2]
    N = n + mL + mF
    k = len(sizes)
    cuts = np.cumsum((0, *sizes))
    out: dict[str, list] = {key: [None] * T for key in ("KL", "kL", "Rx", "RL", "r")}

    def cost_to_go(p: int, start: int, X: np.ndarray) -> np.ndarray:
        """Player p's cost from stage ``start`` on, from the states X (columns)."""
        total = np.zeros(X.shape[1])
        for t in range(start, T):
            uL = out["kL"][t][:, None] - out["KL"][t] @ X
            uF = out["r"][t][:, None] - out["Rx"][t] @ X - out["RL"][t] @ uL
            Z = np.vstack([X, uL, uF])
            total += 0.5 * np.sum(Z * (H[p][t] @ Z), axis=0) + g[p][t] @ Z
            X = A[t] @ X + B_leader[t] @ uL + B_follower[t] @ uF + c[t][:, None]
        return total + 0.5 * np.sum(X * (H_terminal[p] @ X), axis=0) + g_terminal[p] @ X

    for t in range(T - 1, -1, -1):
        values = [_quadratic_fit(lambda X, p=p: cost_to_go(p, t + 1, X), n)
                  for p in range(k + 1)]

        def q(p: int, Z: np.ndarray) -> np.ndarray:
            S, s = values[p]
            Y = A[t] @ Z[:n] + B_leader[t] @ Z[n:n + mL] + B_follower[t] @ Z[n + mL:] \
                + c[t][:, None]
            return 0.5 * np.sum(Z * (H[p][t] @ Z), axis=0) + g[p][t] @ Z \
                + 0.5 * np.sum(Y * (S @ Y), axis=0) + s @ Y

        derivs = [_quadratic_fit(lambda Z, p=p: q(p, Z), N) for p in range(k + 1)]
        # followers: their own rows of stationarity, stacked, for every (x, u^L)
        rows = [derivs[j + 1][0][n + mL + cuts[j]:n + mL + cuts[j + 1]] for j in range(k)]
        grads = [derivs[j + 1][1][n + mL + cuts[j]:n + mL + cuts[j + 1]] for j in range(k)]
        Hs, gs = np.vstack(rows), np.concatenate(grads)
        react = np.linalg.solve(Hs[:, n + mL:], np.hstack([Hs[:, :n + mL], gs[:, None]]))
        Rx, RL, r = react[:, :n], react[:, n:n + mL], -react[:, -1]
        out["Rx"][t], out["RL"][t], out["r"][t] = Rx, RL, r
        if leader_policy is None:
            # the leader's Q-function with the response substituted: z = M w + m0
            M = np.vstack([np.eye(n + mL), -np.hstack([Rx, RL])])
            m0 = np.concatenate([np.zeros(n + mL), r])
            HL, gL = derivs[0]
            G, h = M.T @ HL @ M, M.T @ (HL @ m0 + gL)
            sol = np.linalg.solve(G[n:, n:], np.hstack([G[n:, :n], h[n:, None]]))
            out["KL"][t], out["kL"][t] = sol[:, :n], -sol[:, -1]
        else:
            out["KL"][t], out["kL"][t] = leader_policy[0][t], leader_policy[1][t]
    return out
