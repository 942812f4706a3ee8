r"""The one independent second path for the LQ core: sparse KKT solves and FB from rollouts.

Certificates and tests compare :mod:`stackopt.lqcore` against these; none of
them shares a recursion with it:

* :func:`tpbvp_sparse`: the OLSE's TPBVP (NOTES.md) as one sparse block
  system, solved by a sparse LU (also :func:`stackopt.lqcore.olse_maps`'
  ``method="sparse"`` and its fallback when the sweep is ill-conditioned);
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

from .game import LQGame, QuadraticCost

FloatArray = NDArray[np.float64]


def tpbvp_sparse(blocks: tuple[FloatArray, ...], T: int,
                 Z0: FloatArray) -> tuple[FloatArray, FloatArray]:
    r"""The OLSE TPBVP as one sparse block system in :math:`w = [z_1, q_1, \dots, z_T, q_T]`.

    .. math::

        z_{t+1} + S_c q_{t+1} - A_c z_t = 0, \quad
        q_t - Q_c z_t - A_c^\top q_{t+1} = 0\ (1 \le t < T), \quad q_T - P_T z_T = 0.

    Parameters
    ----------
    blocks : tuple of ndarray
        :math:`(A_c, S_c, Q_c, P_T)`, each (2n, 2n).
    T : int
        Horizon.
    Z0 : ndarray, shape (2n, k)
        Initial augmented states :math:`[x_0; 0]`, one per column.

    Returns
    -------
    z, q : ndarray, shape (T+1, 2n, k)
        Augmented states and costates (``q[0]`` zero, unused).
    """
    Ac, Sc, Qc, PT = blocks
    d = Ac.shape[0]
    eye = scipy.sparse.identity(d, format="csr")
    rows: list[list[Any]] = [[None] * (2 * T) for _ in range(2 * T)]

    # Unknowns w = [z_1, q_1, ..., z_T, q_T]: z_t is block 2(t-1), q_t block 2(t-1)+1.
    def zi(t: int) -> int:
        return 2 * (t - 1)

    def qi(t: int) -> int:
        return 2 * (t - 1) + 1

    for t in range(T):  # dynamics rows: z_{t+1} + Sc q_{t+1} - Ac z_t = 0
        r = 2 * t
        rows[r][zi(t + 1)] = eye
        rows[r][qi(t + 1)] = scipy.sparse.csr_matrix(Sc)
        if t >= 1:
            rows[r][zi(t)] = scipy.sparse.csr_matrix(-Ac)
    for t in range(1, T):  # costate rows: q_t - Qc z_t - Ac^T q_{t+1} = 0
        r = 2 * t - 1
        rows[r][qi(t)] = eye
        rows[r][zi(t)] = scipy.sparse.csr_matrix(-Qc)
        rows[r][qi(t + 1)] = scipy.sparse.csr_matrix(-Ac.T)
    r = 2 * T - 1  # terminal: q_T - P_T z_T = 0
    rows[r][qi(T)] = eye
    rows[r][zi(T)] = scipy.sparse.csr_matrix(-PT)
    K = scipy.sparse.bmat(rows, format="csc")
    rhs = np.zeros((2 * T * d, Z0.shape[1]))
    rhs[:d] = Ac @ Z0
    w = scipy.sparse.linalg.splu(K).solve(rhs).reshape(T, 2, d, Z0.shape[1])
    z = np.concatenate([Z0[None], w[:, 0]])
    q = np.concatenate([np.zeros_like(Z0)[None], w[:, 1]])
    return z, q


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
    from .lqcore import feedback_rollout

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


__all__ = ["follower_feedback_reference", "follower_open_loop_sparse", "fse_reference",
           "tpbvp_sparse"]
