r"""The one independent second path for the LQ core: sparse KKT solves and FB from rollouts.

Certificates and tests compare the closed forms (:mod:`stackopt.lq.olse`,
:mod:`stackopt.lq.fse`, :mod:`stackopt.lq.response`) against these; none of
them shares a recursion with it:

* :func:`follower_open_loop_sparse`: the follower's OL best response from the
  sparse KKT system of its own problem (stationarity, costate, dynamics);
* :func:`fse_reference` and :func:`follower_feedback_reference`: the FSE and
  the follower's FB best response by backward induction in which every
  value matrix is summed from forward rollouts of the unit initial states
  (no value recursion) and every stage problem is a dense least-squares
  solve of square-root factors (no normal equations).

They cost more than the core (one sparse solve, or :math:`O(T^2)` rollouts)
and are meant for checks, not for solving.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.sparse
import scipy.sparse.linalg
from numpy.typing import NDArray

from ..games.lqgame import LQGame
from ..games.quadratic import QuadraticCost
from .rollout import feedback_rollout

FloatArray = NDArray[np.float64]


def _per_step(M: FloatArray, T: int) -> FloatArray:
    return M if M.ndim == 3 else np.broadcast_to(M, (T, *M.shape))


def follower_open_loop_sparse(A: FloatArray, B_follower: FloatArray, cost: QuadraticCost,
                              drive: FloatArray, X0: FloatArray
                              ) -> tuple[FloatArray, FloatArray, FloatArray]:
    r"""The follower's OL best response from the sparse KKT system of its problem.

    :math:`\min \sum_{t<T} x_t^\top Q x_t + u_t^\top R u_t + x_T^\top Q_T x_T` s.t.
    :math:`x_{t+1} = A_t x_t + d_t + B_t u_t`; with :math:`p_t` half the
    multiplier of the dynamics row into :math:`x_t`:

    .. math::

        R u_t + B_t^\top p_{t+1} = 0, \quad
        Q x_t + A_t^\top p_{t+1} - p_t = 0\ (1 \le t < T), \quad Q_T x_T - p_T = 0,

    all solved at once by a sparse LU (necessary and sufficient: convex, :math:`R \succ 0`).

    Parameters
    ----------
    A : ndarray, shape (n, n) or per step (T, n, n)
        State matrix.
    B_follower : ndarray, shape (n, m) or per step (T, n, m)
        Follower input matrix.
    cost : QuadraticCost
        The responding cost.
    drive : ndarray, shape (T, n, k)
        The known drive :math:`d_t` (e.g. :math:`B^L u^L_t`), one column per case.
    X0 : ndarray, shape (n, k)
        Initial states, one per column.

    Returns
    -------
    u : ndarray, shape (T, m, k)
    x : ndarray, shape (T+1, n, k)
    p : ndarray, shape (T+1, n, k)
        Costates, :math:`p_0 = Q x_0 + A_0^\top p_1`.
    """
    T, n, k = drive.shape
    As, Bs = _per_step(A, T), _per_step(B_follower, T)
    m = Bs.shape[2]
    # Unknowns per step t = 0..T-1: [u_t, x_{t+1}, p_{t+1}], block size m + 2n.
    size = m + 2 * n

    def u_(t: int) -> int:
        return t * size

    def x_(t: int) -> int:  # x_t, t >= 1
        return (t - 1) * size + m

    def p_(t: int) -> int:  # p_t, t >= 1
        return (t - 1) * size + m + n

    rows_i: list[NDArray[np.int_]] = []
    cols_i: list[NDArray[np.int_]] = []
    vals: list[FloatArray] = []

    def put(r: int, c: int, block: FloatArray) -> None:
        ii, jj = np.nonzero(np.ones(block.shape, dtype=bool))
        rows_i.append(r + ii)
        cols_i.append(c + jj)
        vals.append(block[ii, jj])

    rhs = np.zeros((T * size, k))
    eye = np.eye(n)
    for t in range(T):
        base = t * size
        put(base, u_(t), cost.R)                          # R u_t + B_t' p_{t+1} = 0
        put(base, p_(t + 1), Bs[t].T)
        r = base + m                                      # x_{t+1} - A_t x_t - B_t u_t = d_t
        put(r, x_(t + 1), eye)
        put(r, u_(t), -Bs[t])
        if t >= 1:
            put(r, x_(t), -As[t])
            rhs[r:r + n] = drive[t]
        else:
            rhs[r:r + n] = As[0] @ X0 + drive[0]
        r = base + m + n                                  # costate row of x_{t+1}
        if t + 1 < T:
            put(r, x_(t + 1), cost.Q)
            put(r, p_(t + 2), As[t + 1].T)
            put(r, p_(t + 1), -eye)
        else:
            put(r, x_(T), cost.Q_terminal)
            put(r, p_(T), -eye)
    K = scipy.sparse.csc_matrix((np.concatenate(vals), (np.concatenate(rows_i),
                                                        np.concatenate(cols_i))),
                                shape=(T * size, T * size))
    w = scipy.sparse.linalg.splu(K).solve(rhs).reshape(T, size, k)
    u = w[:, :m]
    x = np.concatenate([X0[None], w[:, m:m + n]])
    p_next = w[:, m + n:]
    p0 = cost.Q @ X0 + As[0].T @ p_next[0] if T else cost.Q_terminal @ X0
    return u, x, np.concatenate([p0[None], p_next])


def _factor(M: FloatArray) -> FloatArray:
    r"""A square factor :math:`S` with :math:`S^\top S = M` for symmetric PSD ``M``."""
    w, V = np.linalg.eigh(0.5 * (M + M.T))
    return np.sqrt(np.clip(w, 0.0, None))[:, None] * V.T


def _stage_lstsq(V: FloatArray, B: FloatArray, R: FloatArray, target: FloatArray) -> FloatArray:
    r""":math:`\arg\min_K \|S_V (Y - B K)\|_F^2 + \|S_R K\|_F^2`, Y = ``target``."""
    SV, SR = _factor(V), _factor(R)
    lhs = np.vstack([SV @ B, SR])
    rhs = np.vstack([SV @ target, np.zeros((R.shape[0], target.shape[1]))])
    K, *_ = np.linalg.lstsq(lhs, rhs, rcond=None)
    return np.asarray(K)


def _cost_to_go(game: LQGame, K_leader: FloatArray, K_follower: FloatArray,
                leader: QuadraticCost, follower: QuadraticCost) -> tuple[FloatArray, FloatArray]:
    r"""Both players' :math:`V` with :math:`J^i = x^\top V^i x` under the gains, by rollouts."""
    n = game.n
    x, uL, uF = feedback_rollout(game, np.eye(n), K_leader, K_follower)

    def value(cost: QuadraticCost, u: FloatArray) -> FloatArray:
        V = x[-1].T @ cost.Q_terminal @ x[-1]
        for t in range(u.shape[0]):
            V = V + x[t].T @ cost.Q @ x[t] + u[t].T @ cost.R @ u[t]
        return np.asarray(0.5 * (V + V.T))

    return value(leader, uL), value(follower, uF)


def follower_feedback_reference(game: LQGame, K_leader: FloatArray,
                                cost: QuadraticCost | None = None
                                ) -> tuple[FloatArray, FloatArray]:
    r"""The follower's FB best response to announced leader gains, by backward induction.

    At each stage t, from the end: :math:`V^F_{t+1}` is summed from a rollout
    of the unit initial states under the gains already found for
    :math:`t+1, \dots, T-1`, and the follower's stage problem, in the
    post-leader state :math:`y = (A - B^L K^L_t) x_t`,

    .. math::

        K^F_t = \arg\min_K \|S_V (I - B^F K)\|_F^2 + \|S_R K\|_F^2,
        \quad S_V^\top S_V = V^F_{t+1},\ S_R^\top S_R = R^F,

    is a dense least-squares solve.  :math:`O(T^2)` rollouts.

    Parameters
    ----------
    game : LQGame
        The dynamics (and, by default, the follower cost).
    K_leader : ndarray, shape (T', m_L, n)
        The announced gains.
    cost : QuadraticCost, optional
        Follower cost; default ``game.follower``.

    Returns
    -------
    K_follower : ndarray, shape (T', m_F, n)
    V_follower : ndarray, shape (T'+1, n, n)
    """
    cost = game.follower if cost is None else cost
    T, n = K_leader.shape[0], game.n
    KF = np.zeros((T, game.m_follower, n))
    VF = np.empty((T + 1, n, n))
    VF[T] = cost.Q_terminal
    for t in range(T - 1, -1, -1):
        KF[t] = _stage_lstsq(VF[t + 1], game.B_follower, cost.R, np.eye(n))
        _, VF[t] = _cost_to_go(game, K_leader[t:], KF[t:], game.leader, cost)
    return KF, VF


def fse_reference(game: LQGame, belief: QuadraticCost | None = None
                  ) -> tuple[FloatArray, FloatArray]:
    r"""The FSE under ``belief`` by backward induction on rollout values.

    At each stage t, from the end: both players' :math:`V_{t+1}` are summed
    from a rollout of the unit initial states under the equilibrium gains
    already found for :math:`t+1, \dots, T-1`; the follower reacts as in
    :func:`follower_feedback_reference` and the leader, anticipating it
    (:math:`E = I - B^F K^F_t`), solves

    .. math::

        K^L_t = \arg\min_K \|S_{V^L} E (A - B^L K)\|_F^2 + \|S_{R^L} K\|_F^2

    as a dense least-squares problem.  :math:`O(T^2)` rollouts.

    Parameters
    ----------
    game : LQGame
        The game (its ``follower`` is ignored: the equilibrium is against ``belief``).
    belief : QuadraticCost, optional
        The follower model; default the true follower.

    Returns
    -------
    K_leader : ndarray, shape (T, m_L, n)
    K_follower : ndarray, shape (T, m_F, n)
        The belief-follower's equilibrium gains.
    """
    belief = game.follower if belief is None else belief
    T, n = game.horizon, game.n
    KL = np.zeros((T, game.m_leader, n))
    KF = np.zeros((T, game.m_follower, n))
    VL, VF = game.leader.Q_terminal, belief.Q_terminal
    for t in range(T - 1, -1, -1):
        KF[t] = _stage_lstsq(VF, game.B_follower, belief.R, np.eye(n))
        E = np.eye(n) - game.B_follower @ KF[t]
        # ||S (E A - E B^L K)||: the leader's least squares with V^L's factor.
        SE = _factor(VL) @ E
        lhs = np.vstack([SE @ game.B_leader, _factor(game.leader.R)])
        rhs = np.vstack([SE @ game.A, np.zeros((game.m_leader, n))])
        KL[t] = np.linalg.lstsq(lhs, rhs, rcond=None)[0]
        VL, VF = _cost_to_go(game, KL[t:], KF[t:], game.leader, belief)
    return KL, KF


__all__ = ["follower_feedback_reference", "follower_open_loop_sparse", "fse_reference"]


# --------------------------------------------------------------------------
# Several followers in Nash among themselves
# --------------------------------------------------------------------------

class _FollowersKKT:
    r"""The followers' OL optimality conditions as sparse rows, the leader's plan a variable.

    Unknowns :math:`w = [u^L_0..u^L_{T-1} \mid (u^1_t, \dots, u^k_t, x_{t+1},
    p^1_{t+1}, \dots, p^k_{t+1})_{t=0..T-1}]`; rows per stage: every follower's
    stationarity :math:`R^j u^j_t + B^{j\top} p^j_{t+1} = 0`, the dynamics
    :math:`x_{t+1} - A x_t - B^L u^L_t - \sum_j B^j u^j_t = [t = 0] A x_0`, every
    follower's costate row of :math:`x_{t+1}`,
    :math:`Q^j x_{t+1} + A^\top p^j_{t+2} - p^j_{t+1} = 0`
    (:math:`Q^j_T x_T - p^j_T = 0` at the end).
    """

    def __init__(self, A: FloatArray, B_leader: FloatArray, Bs: tuple[FloatArray, ...],
                 costs: tuple[QuadraticCost, ...], T: int) -> None:
        n, k, mL = A.shape[0], len(Bs), B_leader.shape[1]
        ms = [B.shape[1] for B in Bs]
        self.n, self.k, self.T, self.mL, self.ms = n, k, T, mL, ms
        self.block = sum(ms) + n + k * n
        self.lead = T * mL
        size = self.lead + T * self.block
        rows: list[NDArray[np.int_]] = []
        cols: list[NDArray[np.int_]] = []
        vals: list[FloatArray] = []

        def put(r: int, c: int, M: FloatArray) -> None:
            ii, jj = np.nonzero(M)
            rows.append(r + ii)
            cols.append(c + jj)
            vals.append(M[ii, jj])

        eye = np.eye(n)
        for t in range(T):
            r = t * self.block
            for j, (B, cost) in enumerate(zip(Bs, costs)):
                put(r, self.u(t, j), cost.R)
                put(r, self.p(t + 1, j), B.T)
                r += ms[j]
            put(r, self.x(t + 1), eye)
            put(r, t * mL, -B_leader)
            for j, B in enumerate(Bs):
                put(r, self.u(t, j), -B)
            if t >= 1:
                put(r, self.x(t), -A)
            r += n
            for j, cost in enumerate(costs):
                put(r, self.p(t + 1, j), -eye)
                if t + 1 < T:
                    put(r, self.x(t + 1), cost.Q)
                    put(r, self.p(t + 2, j), A.T)
                else:
                    put(r, self.x(T), cost.Q_terminal)
                r += n
        self.C = scipy.sparse.csc_matrix(
            (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
            shape=(T * self.block, size))
        self.A = A
        self.size = size

    def u(self, t: int, j: int) -> int:
        return self.lead + t * self.block + sum(self.ms[:j])

    def x(self, t: int) -> int:  # t >= 1
        return self.lead + (t - 1) * self.block + sum(self.ms)

    def p(self, t: int, j: int) -> int:  # t >= 1
        return self.x(t) + (j + 1) * self.n

    def rhs(self, x0: FloatArray) -> FloatArray:
        b = np.zeros(self.T * self.block)
        b[sum(self.ms):sum(self.ms) + self.n] = self.A @ x0
        return b

    def unpack(self, w: FloatArray, x0: FloatArray, costs: tuple[QuadraticCost, ...]
               ) -> tuple[tuple[FloatArray, ...], FloatArray, tuple[FloatArray, ...]]:
        T, n = self.T, self.n
        W = w[self.lead:].reshape(T, self.block)
        offs = np.cumsum([0] + self.ms)
        us = tuple(W[:, offs[j]:offs[j + 1]] for j in range(self.k))
        x = np.vstack([x0, W[:, offs[-1]:offs[-1] + n]])
        ps = []
        for j, cost in enumerate(costs):
            pj = W[:, offs[-1] + (j + 1) * n:offs[-1] + (j + 2) * n]
            p0 = cost.Q @ x0 + self.A.T @ pj[0]
            ps.append(np.vstack([p0, pj]))
        return us, x, tuple(ps)


def _sparse_rcond(K: Any) -> tuple[Any, float]:
    """A sparse LU of row-equilibrated ``K`` and its 1-norm reciprocal condition estimate."""
    rows = np.asarray(abs(K).max(axis=1).todense()).ravel()
    D = scipy.sparse.diags(1.0 / np.where(rows > 0, rows, 1.0))
    Ks = scipy.sparse.csc_matrix(D @ K)
    try:
        lu = scipy.sparse.linalg.splu(Ks)
    except RuntimeError:  # exactly singular
        return None, 0.0
    d = Ks.shape[0]
    inv = scipy.sparse.linalg.LinearOperator(
        (d, d), matvec=lu.solve, rmatvec=lambda v: lu.solve(v, trans="T"), dtype=float)
    norm_inv = scipy.sparse.linalg.onenormest(inv)
    norm = float(abs(Ks).sum(axis=0).max())
    rcond = 1.0 / (norm * norm_inv) if np.isfinite(norm_inv) and norm_inv > 0 else 0.0
    return (lu, D), float(rcond)


def followers_open_loop_sparse(A: FloatArray, B_leader: FloatArray, Bs: tuple[FloatArray, ...],
                               costs: tuple[QuadraticCost, ...], u_leader: FloatArray,
                               x0: FloatArray) -> tuple[tuple[FloatArray, ...], FloatArray,
                                                        tuple[FloatArray, ...], float]:
    r"""The followers' OL Nash response to a plan from their stacked sparse KKT system.

    Every follower's stationarity and costate rows and the dynamics
    (``_FollowersKKT``), the plan moved to the right-hand side, solved
    by one sparse LU: each follower's problem is strictly convex, so a
    solution is a Nash equilibrium, and it is unique iff the system is nonsingular.

    Parameters
    ----------
    A, B_leader : ndarray
    Bs : tuple of ndarray
        The followers' input matrices.
    costs : tuple of QuadraticCost
        The responding costs.
    u_leader : ndarray, shape (T, m_L)
    x0 : ndarray, shape (n,)

    Returns
    -------
    u : tuple of ndarray, shapes (T, m_j)
    x : ndarray, shape (T+1, n)
    p : tuple of ndarray, shapes (T+1, n)
    rcond : float
        The 1-norm reciprocal condition estimate of the row-equilibrated
        system (0 when exactly singular; the solution is NaN then).
    """
    T = u_leader.shape[0]
    kkt = _FollowersKKT(A, B_leader, Bs, costs, T)
    K = kkt.C[:, kkt.lead:]
    b = kkt.rhs(x0) - kkt.C[:, :kkt.lead] @ np.asarray(u_leader, dtype=float).ravel()
    factor, rcond = _sparse_rcond(K)
    if factor is None:
        w = np.full(kkt.size, np.nan)
    else:
        lu, D = factor
        w = np.concatenate([np.ravel(u_leader), lu.solve(D @ b)])
    us, x, ps = kkt.unpack(w, x0, costs)
    return us, x, ps, rcond


def followers_olse_kkt(game: LQGame, beliefs: tuple[QuadraticCost, ...], x0: FloatArray
                       ) -> tuple[FloatArray, tuple[FloatArray, ...], FloatArray]:
    r"""The OLSE with k followers as the leader's equality-constrained QP, one sparse KKT solve.

    .. math::

        \min_{w}\ \sum_t u^{L\top}_t R^L u^L_t + \sum_{t=1}^{T-1} x_t^\top Q^L x_t
        + x_T^\top Q^L_T x_T \quad \text{s.t.}\ C w = b,

    :math:`C w = b` the believed followers' stacked KKT system and the
    dynamics (``_FollowersKKT``): the Lagrangian system
    :math:`[[2H, C^\top], [C, 0]] [w; \nu] = [0; b]` in the original variables,
    sharing nothing with the augmented TPBVP.

    Parameters
    ----------
    game : LQGame
        With a sequence of followers (their costs ignored: ``beliefs`` are used).
    beliefs : tuple of QuadraticCost
    x0 : ndarray, shape (n,)

    Returns
    -------
    u_leader : ndarray, shape (T, m_L)
    u_followers : tuple of ndarray
        The believed followers' Nash response.
    x : ndarray, shape (T+1, n)
    """
    T, n, mL = game.horizon, game.n, game.m_leader
    kkt = _FollowersKKT(game.A, game.B_leader, game.B_followers, beliefs, T)
    H = scipy.sparse.lil_matrix((kkt.size, kkt.size))
    for t in range(T):
        H[t * mL:(t + 1) * mL, t * mL:(t + 1) * mL] = game.leader.R
        if t >= 1:
            i = kkt.x(t)
            H[i:i + n, i:i + n] = game.leader.Q
    i = kkt.x(T)
    H[i:i + n, i:i + n] = game.leader.Q_terminal
    rows = kkt.C.shape[0]
    K = scipy.sparse.bmat([[2.0 * H.tocsc(), kkt.C.T], [kkt.C, None]], format="csc")
    rhs = np.concatenate([np.zeros(kkt.size), kkt.rhs(x0)])
    assert K.shape[0] == kkt.size + rows
    w = scipy.sparse.linalg.splu(K).solve(rhs)[:kkt.size]
    us, x, _ = kkt.unpack(w, x0, beliefs)
    return w[:kkt.lead].reshape(T, mL), us, x


def _followers_rollout(game: LQGame, X0: FloatArray, K_leader: FloatArray,
                       K_followers: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    r"""The play by definition: :math:`u^L = -K^L x`, :math:`u^F = -K^F (A x + B^L u^L)`."""
    BF = np.hstack(game.B_followers)
    xs, uLs, uFs = [X0], [], []
    for t in range(K_leader.shape[0]):
        uL = -K_leader[t] @ xs[t]
        y = game.A @ xs[t] + game.B_leader @ uL
        uF = -K_followers[t] @ y
        xs.append(y + BF @ uF)
        uLs.append(uL)
        uFs.append(uF)
    return np.array(xs), np.array(uLs), np.array(uFs)


def _followers_values(game: LQGame, K_leader: FloatArray, K_followers: FloatArray,
                      costs: tuple[QuadraticCost, ...]) -> tuple[FloatArray, list[FloatArray]]:
    r"""Every player's :math:`V` with :math:`J = x_0^\top V x_0` under the gains, by rollouts."""
    n = game.n
    x, uL, uF = _followers_rollout(game, np.eye(n), K_leader, K_followers)
    offs = np.cumsum([0] + list(game.m_followers))

    def value(cost: QuadraticCost, u: FloatArray) -> FloatArray:
        V = x[-1].T @ cost.Q_terminal @ x[-1]
        for t in range(u.shape[0]):
            V = V + x[t].T @ cost.Q @ x[t] + u[t].T @ cost.R @ u[t]
        return np.asarray(0.5 * (V + V.T))

    return value(game.leader, uL), [value(c, uF[:, offs[j]:offs[j + 1]])
                                    for j, c in enumerate(costs)]


def _stage_nash(game: LQGame, VF: list[FloatArray], costs: tuple[QuadraticCost, ...]
                ) -> FloatArray:
    r"""The followers' stage Nash gains from each one's first-order condition, in vec form.

    Follower j's stage cost :math:`\|S_{V^j} (I - \sum_i B^i K^i)\|^2 + \|S_{R^j} K^j\|^2`
    (per column of y) is minimized over :math:`K^j` when
    :math:`R^j K^j - B^{j\top} V^j (I - \sum_i B^i K^i) = 0`; all of them as one
    dense linear system in :math:`\mathrm{vec}(K^1), \dots, \mathrm{vec}(K^k)`.
    """
    n = game.n
    Bs, ms = game.B_followers, game.m_followers
    offs = np.cumsum([0] + [m * n for m in ms])
    big = np.zeros((offs[-1], offs[-1]))
    rhs = np.zeros(offs[-1])
    eye = np.eye(n)
    for j, (Bj, cost) in enumerate(zip(Bs, costs)):
        # vec(R K) = (I (x) R) vec K; vec(B' V B_i K_i) = (I (x) B' V B_i) vec K_i (column-major)
        big[offs[j]:offs[j + 1], offs[j]:offs[j + 1]] += np.kron(eye, cost.R)
        for i, Bi in enumerate(Bs):
            big[offs[j]:offs[j + 1], offs[i]:offs[i + 1]] += np.kron(eye, Bj.T @ VF[j] @ Bi)
        rhs[offs[j]:offs[j + 1]] = (Bj.T @ VF[j]).ravel(order="F")
    vec = np.linalg.solve(big, rhs)
    return np.vstack([vec[offs[j]:offs[j + 1]].reshape(ms[j], n, order="F")
                      for j in range(len(ms))])


def followers_fse_reference(game: LQGame, beliefs: tuple[QuadraticCost, ...] | None = None,
                            K_leader: FloatArray | None = None
                            ) -> tuple[FloatArray, FloatArray]:
    r"""The FSE with k followers (or their FB Nash response to ``K_leader``), from the definition.

    Backward induction: at each stage, every player's :math:`V_{t+1}` is summed
    from rollouts of the unit initial states under the gains already found
    for the later stages (no value recursion); the followers' stage Nash is
    the dense vec-form solve of their first-order conditions
    (``_stage_nash``), and the leader, anticipating it
    (:math:`E = I - \sum_j B^j K^j_t`), solves the least-squares problem
    :math:`\min_K \|S_{V^L} E (A - B^L K)\|_F^2 + \|S_{R^L} K\|_F^2`.

    Parameters
    ----------
    game : LQGame
        With a sequence of followers.
    beliefs : tuple of QuadraticCost, optional
        The followers' costs; default the TRUE ones.
    K_leader : ndarray, shape (T', m_L, n), optional
        Announced leader gains: the followers' response to them instead.

    Returns
    -------
    K_leader : ndarray, shape (T, m_L, n)
    K_followers : ndarray, shape (T, sum m_j, n)
    """
    costs = game.followers if beliefs is None else beliefs
    n, mL = game.n, game.m_leader
    T = game.horizon if K_leader is None else K_leader.shape[0]
    KL = np.zeros((T, mL, n)) if K_leader is None else np.array(K_leader, dtype=float)
    KF = np.zeros((T, sum(game.m_followers), n))
    VL, VF = game.leader.Q_terminal, [c.Q_terminal for c in costs]
    BF = np.hstack(game.B_followers)
    for t in range(T - 1, -1, -1):
        KF[t] = _stage_nash(game, VF, costs)
        if K_leader is None:
            SE = _factor(VL) @ (np.eye(n) - BF @ KF[t])
            lhs = np.vstack([SE @ game.B_leader, _factor(game.leader.R)])
            rhs = np.vstack([SE @ game.A, np.zeros((mL, n))])
            KL[t] = np.linalg.lstsq(lhs, rhs, rcond=None)[0]
        VL, VF = _followers_values(game, KL[t:], KF[t:], costs)
    return KL, KF


__all__ += ["followers_fse_reference", "followers_olse_kkt", "followers_open_loop_sparse"]
