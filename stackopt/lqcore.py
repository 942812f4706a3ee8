r"""The LQ numerical core: OLSE and FSE recursions, follower best responses, rollouts.

Every LQ computation of stackopt (the ``lq`` backend, the shared play-and-check
pipeline, the Monte Carlo kernel, the belief search, the QP backend) calls
these functions; the sparse TPBVP solve is the one deliberately independent
second path.

Open loop (paper App. A/B and NOTES.md).  The follower's first-order
conditions are a costate recursion; the leader minimizes its cost subject to
the dynamics and that recursion.  Its optimality conditions form a two-point
boundary value problem (TPBVP) on the augmented state
:math:`z_t = [x_t; \mu_t]` and costates :math:`q_t = [\lambda_t; p_t]`:

.. math::

    z_{t+1} = A_c z_t - S_c q_{t+1}, \quad q_t = Q_c z_t + A_c^\top q_{t+1},
    \quad q_T = P_T z_T, \quad \mu_0 = 0,

with :math:`S_i = B^i (R^i)^{-1} B^{i\top}`, :math:`A_c = \mathrm{blkdiag}(A, A)`,
:math:`S_c = [[S_L, S_F], [S_F, 0]]`, :math:`Q_c = [[Q^L, Q^F], [Q^F, 0]]`,
:math:`P_T = [[Q^L_T, Q^F_T], [Q^F_T, 0]]`.  The sweep :math:`q_t = P_t z_t`,

.. math::

    P_t = Q_c + A_c^\top P_{t+1} (I + S_c P_{t+1})^{-1} A_c, \qquad
    z_{t+1} = (I + S_c P_{t+1})^{-1} A_c z_t,

solves it in :math:`O(T)`; :math:`u^L_t = -(R^L)^{-1} B^{L\top} \lambda_{t+1}`.
The same TPBVP is also solved as one sparse block system (the fallback), and
the paper's batch formula is kept as an independent cross-check.

Feedback (App. A/C).  The FSE backward recursion with the corrected leader
value recursion :math:`V^L_t = Q^L + P_t^\top V^L_{t+1} P_t + K^{L\top}_t R^L K^L_t`
(the paper prints :math:`K^F`; NOTES.md), and the follower's FB best
response to announced leader gains.

Every map is linear in the initial state, so the OL functions accept a
matrix of initial states (one per column) and the FB gains do not depend on
it at all.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg
import scipy.linalg.lapack
import scipy.sparse
import scipy.sparse.linalg
from numpy.typing import ArrayLike, NDArray

from .exceptions import GameError
from .game import LQGame, QuadraticCost

FloatArray = NDArray[np.float64]

OPEN_LOOP = "open_loop"
FEEDBACK = "feedback"
INFOS = (OPEN_LOOP, FEEDBACK)
OL_METHODS = ("recursion", "sparse", "batch")

#: Relative TPBVP residual above which the O(T) recursion is deemed
#: ill-conditioned and the sparse solve takes over (with a warning).
RECURSION_RTOL = 1e-9


_gesv = scipy.linalg.lapack.get_lapack_funcs("gesv", dtype=np.float64)


class ConditioningWarning(UserWarning):
    """The O(T) recursion was ill-conditioned; a fallback was used."""


# --------------------------------------------------------------------------
# Trajectory helpers
# --------------------------------------------------------------------------

def rollout(A: FloatArray, B_leader: FloatArray, B_follower: FloatArray, x0: FloatArray,
            u_leader: FloatArray, u_follower: FloatArray) -> FloatArray:
    r"""States of :math:`x_{t+1} = A x_t + B^L u^L_t + B^F u^F_t`, shape (T+1, n).

    Parameters
    ----------
    A : ndarray, shape (n, n)
        State matrix.
    B_leader, B_follower : ndarray, shapes (n, m_L) and (n, m_F)
        Input matrices.
    x0 : ndarray, shape (n,)
        Initial state.
    u_leader, u_follower : ndarray, shapes (T, m_L) and (T, m_F)
        Open-loop controls; T is read from ``u_leader``.

    Returns
    -------
    ndarray, shape (T+1, n)
        The states :math:`x_0, \dots, x_T`, row ``t`` is :math:`x_t`.
    """
    T = u_leader.shape[0]
    x = np.empty((T + 1, A.shape[0]))
    x[0] = x0
    drive = u_leader @ B_leader.T + u_follower @ B_follower.T
    for t in range(T):
        x[t + 1] = A @ x[t] + drive[t]
    return x


def follower_gradient(A: FloatArray, B_follower: FloatArray, cost: QuadraticCost,
                      x: FloatArray, u_follower: FloatArray) -> FloatArray:
    r"""Gradient of :math:`J^F` in the follower's OL controls, by the adjoint.

    .. math::

        \partial J^F / \partial u^F_t = 2 (R^F u^F_t + B^{F\top} p_{t+1}),\quad
        p_t = Q^F x_t + A^\top p_{t+1},\ p_T = Q^F_T x_T.

    Parameters
    ----------
    A : ndarray, shape (n, n)
        State matrix.
    B_follower : ndarray, shape (n, m_F)
        Follower input matrix.
    cost : QuadraticCost
        The follower cost :math:`(Q^F, R^F, Q^F_T)` to differentiate.
    x : ndarray, shape (T+1, n)
        The states produced by ``u_follower`` (and the leader's controls)
        under the dynamics; the gradient is that of :math:`J^F` along them.
    u_follower : ndarray, shape (T, m_F)
        The follower's controls; T is read from it.

    Returns
    -------
    ndarray, shape (T, m_F)
        Row ``t`` is :math:`\partial J^F / \partial u^F_t`.
    """
    T = u_follower.shape[0]
    p = cost.Q_terminal @ x[T]
    grad = np.empty_like(u_follower)
    for t in range(T - 1, -1, -1):
        grad[t] = 2.0 * (cost.R @ u_follower[t] + B_follower.T @ p)
        p = cost.Q @ x[t] + A.T @ p
    return grad


# --------------------------------------------------------------------------
# Open loop: the follower's best response
# --------------------------------------------------------------------------

@dataclass
class FollowerPlay:
    r"""The follower's OL best response to a plan, in closed-loop form.

    Attributes
    ----------
    u : ndarray, shape (T, m_F)
        :math:`u^F_t = -K_t x_t - k_t`.
    x : ndarray, shape (T+1, n)
        States propagated under that law (numerically stable where the plan
        alone, re-rolled open loop, would amplify rounding by :math:`|A|^T`).
    p : ndarray, shape (T+1, n)
        Costates :math:`p_t = P_t x_t + s_t` (half the value gradient).
    """

    u: FloatArray
    x: FloatArray
    p: FloatArray

    def kkt_residuals(self, A: FloatArray, B_follower: FloatArray,
                      cost: QuadraticCost) -> dict[str, float]:
        r"""Local (per-stage) KKT residuals of the follower's problem, relative.

        .. math::

            r^u_t = R u_t + B^\top p_{t+1}, \quad
            r^p_t = p_t - Q x_t - A^\top p_{t+1}, \quad r^p_T = p_T - Q_T x_T,

        each divided by the size of its terms, so that ~1e-15 means exact.

        Parameters
        ----------
        A : ndarray, shape (n, n)
            State matrix.
        B_follower : ndarray, shape (n, m_F)
            Follower input matrix :math:`B`.
        cost : QuadraticCost
            The follower cost :math:`(Q, R, Q_T)` the conditions are checked
            against (normally the TRUE one).

        Returns
        -------
        dict of str to float
            ``"follower_stationarity"``: :math:`\max |r^u|` over
            :math:`\max(|R u|, |B^\top p|)`; ``"follower_costate"``:
            :math:`\max(|r^p|)` over :math:`\max(|p|, |Q x|, |A^\top p|)`.
        """
        Ru, Bp = self.u @ cost.R.T, self.p[1:] @ B_follower
        Qx, Ap = self.x[:-1] @ cost.Q.T, self.p[1:] @ A
        stat = np.abs(Ru + Bp).max() / max(np.abs(Ru).max(), np.abs(Bp).max(), 1e-300)
        terminal = self.p[-1] - cost.Q_terminal @ self.x[-1]
        costate = max(np.abs(self.p[:-1] - Qx - Ap).max(), np.abs(terminal).max()) / max(
            np.abs(self.p).max(), np.abs(Qx).max(), np.abs(Ap).max(), 1e-300)
        return {"follower_stationarity": float(stat), "follower_costate": float(costate)}


def follower_play_open_loop(A: FloatArray, B_leader: FloatArray, B_follower: FloatArray,
                            cost: QuadraticCost, u_leader: FloatArray,
                            x0: FloatArray) -> FollowerPlay:
    r"""The follower's OL best response to a whole announced leader plan.

    Riccati recursion with the known drive :math:`d_t = B^L u^L_t`:

    .. math::

        K_t = M_t^{-1} B^\top P_{t+1} A,\ k_t = M_t^{-1} B^\top (P_{t+1} d_t + s_{t+1}),
        \ M_t = R + B^\top P_{t+1} B, \\
        P_t = Q + A^\top P_{t+1} (A - B K_t),\
        s_t = (A - B K_t)^\top (P_{t+1} d_t + s_{t+1}),

    with :math:`P_T = Q_T`, :math:`s_T = 0` and :math:`u^F_t = -K_t x_t - k_t`.

    Parameters
    ----------
    A, B_leader, B_follower : ndarray
        Dynamics, shapes (n, n), (n, m_L) and (n, m_F).
    cost : QuadraticCost
        The follower cost that responds (the TRUE one, or a belief).
    u_leader : ndarray, shape (T, m_L)
        The announced leader plan; T is read from it.
    x0 : ndarray, shape (n,)
        Initial state.

    Returns
    -------
    FollowerPlay
        Controls, states and costates; the unique minimizer of :math:`J^F`
        (strictly convex: :math:`R^F \succ 0`).
    """
    T = u_leader.shape[0]
    B = B_follower
    n, m = B.shape
    drive = u_leader @ B_leader.T
    P = np.empty((T + 1, n, n))
    s = np.zeros((T + 1, n))
    P[T] = cost.Q_terminal
    K = np.empty((T, m, n))
    k = np.empty((T, m))
    for t in range(T - 1, -1, -1):
        M = cost.R + B.T @ P[t + 1] @ B
        w = P[t + 1] @ drive[t] + s[t + 1]
        sol = np.linalg.solve(M, np.column_stack([B.T @ P[t + 1] @ A, B.T @ w]))
        K[t], k[t] = sol[:, :-1], sol[:, -1]
        Acl = A - B @ K[t]
        s[t] = Acl.T @ w
        Pt = cost.Q + A.T @ P[t + 1] @ Acl
        P[t] = 0.5 * (Pt + Pt.T)
    u = np.empty((T, m))
    x = np.empty((T + 1, n))
    x[0] = x0
    for t in range(T):
        u[t] = -K[t] @ x[t] - k[t]
        x[t + 1] = A @ x[t] + drive[t] + B @ u[t]
    p = np.einsum("tij,tj->ti", P, x) + s
    return FollowerPlay(u, x, p)


def follower_response_open_loop(A: FloatArray, B_leader: FloatArray, B_follower: FloatArray,
                                cost: QuadraticCost, u_leader: FloatArray,
                                x0: FloatArray) -> FloatArray:
    """The follower's OL best-response controls.

    Parameters
    ----------
    A, B_leader, B_follower, cost, u_leader, x0
        As in :func:`follower_play_open_loop`.

    Returns
    -------
    ndarray, shape (T, m_F)
        The unique minimizer :math:`u^F` of :math:`J^F` given ``u_leader``
        (``follower_play_open_loop(...).u``).
    """
    return follower_play_open_loop(A, B_leader, B_follower, cost, u_leader, x0).u


def dynamics_residual(game: LQGame, x: FloatArray, u_leader: FloatArray,
                      u_follower: FloatArray) -> float:
    r"""Relative residual of :math:`x_{t+1} = A x_t + B^L u^L_t + B^F u^F_t` along a play.

    .. math::

        \frac{\max_t |x_{t+1} - (A x_t + B^L u^L_t + B^F u^F_t)|_\infty}
             {\max(\max_t |x_t|_\infty, \max_t |A x_t + B^L u^L_t + B^F u^F_t|_\infty)}.

    Parameters
    ----------
    game : LQGame
        The game whose dynamics are checked.
    x : ndarray, shape (T+1, n)
        State trajectory.
    u_leader, u_follower : ndarray, shapes (T, m_L) and (T, m_F)
        The controls played.

    Returns
    -------
    float
        The relative residual; ~1e-15 means the play satisfies the dynamics exactly.
    """
    rhs = x[:-1] @ game.A.T + u_leader @ game.B_leader.T + u_follower @ game.B_follower.T
    return float(np.abs(x[1:] - rhs).max() / max(np.abs(x).max(), np.abs(rhs).max(), 1e-300))


def prediction_matrices(A: FloatArray, B: FloatArray, T: int) -> tuple[FloatArray, FloatArray]:
    r"""The paper's :math:`H` (n(T+1) x n) and :math:`G` (n(T+1) x mT) of eq. (H_G_matrix).

    The stacked states :math:`\mathbf{x} = [x_0; \dots; x_T]` of
    :math:`x_{t+1} = A x_t + B u_t` are :math:`\mathbf{x} = H x_0 + G \mathbf{u}` with
    :math:`\mathbf{u} = [u_0; \dots; u_{T-1}]`:

    .. math::

        H = \begin{bmatrix} I \\ A \\ \vdots \\ A^T \end{bmatrix}, \qquad
        G_{ij} = A^{i-1-j} B \ (j < i), \quad G_{ij} = 0 \ (j \ge i),

    block rows :math:`i = 0..T`, block columns :math:`j = 0..T-1`.

    Parameters
    ----------
    A : ndarray, shape (n, n)
        State matrix.
    B : ndarray, shape (n, m)
        One player's input matrix.
    T : int
        Horizon.

    Returns
    -------
    H : ndarray, shape (n(T+1), n)
    G : ndarray, shape (n(T+1), mT)
    """
    n, m = B.shape
    powers = [np.eye(n)]
    for _ in range(T):
        powers.append(A @ powers[-1])
    H = np.vstack(powers)
    G = np.zeros((n * (T + 1), m * T))
    for i in range(1, T + 1):
        for j in range(i):
            G[i * n:(i + 1) * n, j * m:(j + 1) * m] = powers[i - 1 - j] @ B
    return H, G


def _stacked_weights(cost: QuadraticCost, T: int) -> tuple[FloatArray, FloatArray]:
    r""":math:`\bar Q = \mathrm{blkdiag}(Q, ..., Q, Q_T)` and :math:`\bar R`."""
    Qbar = scipy.linalg.block_diag(*([cost.Q] * T + [cost.Q_terminal]))
    Rbar = scipy.linalg.block_diag(*([cost.R] * T))
    return Qbar, Rbar


def follower_response_map(A: FloatArray, B_leader: FloatArray, B_follower: FloatArray,
                          cost: QuadraticCost, T: int) -> tuple[FloatArray, FloatArray]:
    r"""The affine BR map :math:`b(u^L) = \hat G u^L + \hat H x_0` (paper eq. br_ol_lq).

    .. math::

        \hat G = -(G^{F\top} \bar Q^F G^F + \bar R^F)^{-1} G^{F\top} \bar Q^F G^L,\quad
        \hat H = -(G^{F\top} \bar Q^F G^F + \bar R^F)^{-1} G^{F\top} \bar Q^F H,

    with :math:`H, G^L, G^F` of :func:`prediction_matrices`,
    :math:`\bar Q^F = \mathrm{blkdiag}(Q^F, \dots, Q^F, Q^F_T)` (T+1 blocks) and
    :math:`\bar R^F = \mathrm{blkdiag}(R^F, \dots, R^F)` (T blocks); the controls
    are stacked in time, :math:`u = [u_0; \dots; u_{T-1}]`.

    Parameters
    ----------
    A, B_leader, B_follower : ndarray
        Dynamics, shapes (n, n), (n, m_L) and (n, m_F).
    cost : QuadraticCost
        The follower cost that responds (the TRUE one, or a belief).
    T : int
        Horizon.

    Returns
    -------
    G_hat : ndarray, shape (m_F T, m_L T)
    H_hat : ndarray, shape (m_F T, n)
    """
    H, GL = prediction_matrices(A, B_leader, T)
    _, GF = prediction_matrices(A, B_follower, T)
    Qbar, Rbar = _stacked_weights(cost, T)
    lhs = GF.T @ Qbar @ GF + Rbar
    sol = -np.linalg.solve(lhs, GF.T @ Qbar @ np.hstack([GL, H]))
    return sol[:, :GL.shape[1]], sol[:, GL.shape[1]:]


# --------------------------------------------------------------------------
# Open loop: the leader's OLSE under a belief
# --------------------------------------------------------------------------

@dataclass
class OLSEMaps:
    r"""OLSE controls as linear maps of the initial state.

    ``u_leader[t] = L[t] @ x0`` and the belief-follower's equilibrium response
    ``u_follower[t] = F[t] @ x0``.

    Attributes
    ----------
    L : ndarray, shape (T, m_L, n)
    F : ndarray, shape (T, m_F, n)
    method : str
        ``"recursion"``, ``"sparse"`` or ``"batch"``.
    residual : float
        Relative TPBVP residual of the solution (NaN for ``"batch"``).
    z, q : ndarray or None, shape (T+1, 2n, k)
        The TPBVP solution: augmented states :math:`z_t = [x_t; \mu_t]` and
        costates :math:`q_t = [\lambda_t; p_t]` (``q[0]`` unused), one column
        per initial state; None for ``"batch"``.
    """

    L: FloatArray
    F: FloatArray
    method: str
    residual: float
    z: FloatArray | None = None
    q: FloatArray | None = None


def _inv_R_Bt(cost: QuadraticCost, B: FloatArray) -> FloatArray:
    r""":math:`R^{-1} B^\top` from the cost's cached inverse."""
    return cost.R_inverse @ B.T


def _tpbvp_blocks(game: LQGame, belief: QuadraticCost) -> tuple[FloatArray, ...]:
    """The TPBVP blocks (A_c, S_c, Q_c, P_T) of the module docstring."""
    n = game.n
    SL = game.B_leader @ _inv_R_Bt(game.leader, game.B_leader)
    SF = game.B_follower @ _inv_R_Bt(belief, game.B_follower)
    Ac = np.zeros((2 * n, 2 * n))
    Ac[:n, :n] = Ac[n:, n:] = game.A
    Sc = np.zeros((2 * n, 2 * n))
    Sc[:n, :n], Sc[:n, n:], Sc[n:, :n] = SL, SF, SF
    Qc = np.zeros((2 * n, 2 * n))
    Qc[:n, :n], Qc[:n, n:], Qc[n:, :n] = game.leader.Q, belief.Q, belief.Q
    PT = np.zeros((2 * n, 2 * n))
    PT[:n, :n], PT[:n, n:], PT[n:, :n] = game.leader.Q_terminal, belief.Q_terminal, \
        belief.Q_terminal
    return Ac, Sc, Qc, PT


def _controls_from_costates(game: LQGame, belief: QuadraticCost,
                            q_next: FloatArray) -> tuple[FloatArray, FloatArray]:
    """u^L_t, u^F_t from q_{t+1} = [lambda; p], for a stack (T, 2n, k)."""
    n = game.n
    KL = _inv_R_Bt(game.leader, game.B_leader)
    KF = _inv_R_Bt(belief, game.B_follower)
    return -(KL @ q_next[:, :n]), -(KF @ q_next[:, n:])


def _tpbvp_residual(blocks: tuple[FloatArray, ...], z: FloatArray, q: FloatArray) -> float:
    """Relative residual of the TPBVP at stacks z, q of shape (T+1, 2n, k) (q[0] unused).

    This is the recursion's conditioning check: a backward-stable solve of a
    well-conditioned system leaves a residual near machine precision.
    """
    Ac, Sc, Qc, PT = blocks
    r1 = z[1:] - Ac @ z[:-1] + Sc @ q[1:]
    r2 = q[1:-1] - Qc @ z[1:-1] - Ac.T @ q[2:]
    r3 = q[-1] - PT @ z[-1]
    worst = max(np.abs(r1).max(), np.abs(r2).max() if r2.size else 0.0, np.abs(r3).max())
    scale = max(np.abs(z).max(), np.abs(q[1:]).max(), 1e-300)
    mat_scale = max(1.0, np.abs(Ac).max(), np.abs(Sc).max(), np.abs(Qc).max(), np.abs(PT).max())
    return float(worst / (scale * mat_scale))


def _olse_recursion(game: LQGame, belief: QuadraticCost, Z0: FloatArray,
                    blocks: tuple[FloatArray, ...]) -> tuple[FloatArray, FloatArray]:
    """Riccati-like sweep of NOTES.md; returns stacks z, q of shape (T+1, 2n, k)."""
    Ac, Sc, Qc, PT = blocks
    T, dim = game.horizon, Ac.shape[0]
    AcT = Ac.T.copy()
    P = np.empty((T + 1, dim, dim))
    P[T] = PT
    # LAPACK gesv directly: at n = 8, numpy.linalg.solve's overhead would double
    # the cost of the 2n x 2n solve.  P_t is symmetric in exact arithmetic; it
    # is not re-symmetrized (the TPBVP residual below checks the outcome).
    # Both gesv operands are handed over in Fortran order so that f2py copies
    # nothing: M^T = P^T Sc is formed in C order (S_c is symmetric).
    eye = np.eye(dim)
    AcF = np.asfortranarray(Ac)
    matmul, add, gesv = np.matmul, np.add, _gesv
    MT = np.empty((dim, dim))
    PF = np.empty((dim, dim))
    Fs: list[FloatArray] = [Ac] * T
    P_next = PT
    for t in range(T - 1, -1, -1):
        matmul(P_next.T, Sc, out=MT)
        add(MT, eye, out=MT)
        _, _, Ft, info = gesv(MT.T, AcF, overwrite_a=1)
        if info != 0:  # exactly singular: the residual check sends us to the fallback
            Ft = np.full_like(Ac, np.nan)
        Fs[t] = Ft
        matmul(P_next, Ft, out=PF)
        P_next = P[t]
        matmul(AcT, PF, out=P_next)
        add(P_next, Qc, out=P_next)
    z = np.empty((T + 1, dim, Z0.shape[1]))
    z[0] = Z0
    for t in range(T):
        matmul(Fs[t], z[t], out=z[t + 1])
    q = P @ z
    return z, q


def _olse_sparse(game: LQGame, Z0: FloatArray,
                 blocks: tuple[FloatArray, ...]) -> tuple[FloatArray, FloatArray]:
    """The same TPBVP as one sparse block system in w = [z_1, q_1, ..., z_T, q_T]."""
    Ac, Sc, Qc, PT = blocks
    T, d = game.horizon, Ac.shape[0]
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


def olse_batch_maps(game: LQGame, belief: QuadraticCost) -> OLSEMaps:
    r"""OLSE by the paper's batch formula (App. A), an independent cross-check.

    .. math::

        u^L = -\left[(G^F \hat G + G^L)^\top \bar Q^L (G^F \hat G + G^L) + \bar R^L\right]^{-1}
        (G^F \hat G + G^L)^\top \bar Q^L (H + G^F \hat H) x_0.

    It squares condition numbers and costs :math:`O(n T^3)`: with an unstable
    ``A`` it drifts already at moderate T.  Use it to check, not to solve.

    Parameters
    ----------
    game : LQGame
        The game (its ``follower`` is ignored: the leader optimizes against
        ``belief``).
    belief : QuadraticCost
        The follower model; required and not validated here (:func:`olse_maps`
        with ``method="batch"`` validates it, and None there means the truth).

    Returns
    -------
    OLSEMaps
        ``L`` of shape (T, m_L, n), ``F`` of shape (T, m_F, n)
        (:math:`u^F = \hat G u^L + \hat H x_0`), method ``"batch"``, residual NaN.
    """
    T, n = game.horizon, game.n
    H, GL = prediction_matrices(game.A, game.B_leader, T)
    _, GF = prediction_matrices(game.A, game.B_follower, T)
    G_hat, H_hat = follower_response_map(game.A, game.B_leader, game.B_follower, belief, T)
    QL, RL = _stacked_weights(game.leader, T)
    Geff = GF @ G_hat + GL
    L = -np.linalg.solve(Geff.T @ QL @ Geff + RL, Geff.T @ QL @ (H + GF @ H_hat))
    F = G_hat @ L + H_hat
    return OLSEMaps(L.reshape(T, game.m_leader, n), F.reshape(T, game.m_follower, n),
                    "batch", float("nan"))


def olse_maps(game: LQGame, belief: QuadraticCost | None = None, *,
              method: str = "recursion", Z0: FloatArray | None = None) -> OLSEMaps:
    r"""The leader's OLSE under ``belief`` as linear maps of :math:`x_0`.

    Solves the TPBVP of the module docstring (with :math:`(Q^F, R^F, Q^F_T)` of
    ``belief``) and reads the controls off the costates
    :math:`q_{t+1} = [\lambda_{t+1}; p_{t+1}]`:

    .. math::

        u^L_t = -(R^L)^{-1} B^{L\top} \lambda_{t+1}, \qquad
        u^F_t = -(R^F)^{-1} B^{F\top} p_{t+1}.

    Parameters
    ----------
    game : LQGame
        The game (its ``follower`` is ignored here: the leader optimizes
        against ``belief``).
    belief : QuadraticCost, optional
        The follower model the leader optimizes against; default the true follower.
    method : {"recursion", "sparse", "batch"}
        ``"recursion"`` (default) is the :math:`O(T)` sweep; when its TPBVP
        residual exceeds :data:`RECURSION_RTOL` it falls back to ``"sparse"``
        with a :class:`ConditioningWarning`.  ``"batch"`` is the paper's formula.
    Z0 : ndarray, shape (2n, k), optional
        Initial augmented states :math:`[x_0; \mu_0 = 0]`, one per column;
        default :math:`[I; 0]`, which yields the maps themselves.  Ignored by
        ``method="batch"`` (which always returns the maps).

    Returns
    -------
    OLSEMaps
        ``L[t] @ x0`` is :math:`u^L_t`; ``F[t] @ x0`` the belief-follower's
        response (with ``Z0`` given: one column per initial state instead).
        ``L`` has shape (T, m_L, n), or (T, m_L, k) with ``Z0``; ``F`` likewise
        with m_F.  ``method`` is the one actually used (``"sparse"`` after a
        fallback).

    Raises
    ------
    GameError
        If ``method`` is unknown or ``belief`` does not fit the game.

    Warns
    -----
    ConditioningWarning
        When the recursion is ill-conditioned and the sparse solve is used.
    """
    belief = game.check_belief(belief)
    if method not in OL_METHODS:
        raise GameError(f"method must be one of {OL_METHODS}, got {method!r}")
    if method == "batch":
        return olse_batch_maps(game, belief)
    n = game.n
    blocks = _tpbvp_blocks(game, belief)
    if Z0 is None:
        Z0 = np.vstack([np.eye(n), np.zeros((n, n))])
    if method == "recursion":
        with np.errstate(all="ignore"):
            z, q = _olse_recursion(game, belief, Z0, blocks)
            residual = _tpbvp_residual(blocks, z, q) if np.all(np.isfinite(q)) else np.inf
        if not residual <= RECURSION_RTOL:
            warnings.warn(
                f"OLSE recursion is ill-conditioned (relative TPBVP residual {residual:.2g} "
                f"> {RECURSION_RTOL:g}); falling back to the sparse solve",
                ConditioningWarning, stacklevel=2)
            method = "sparse"
    if method == "sparse":
        with np.errstate(all="ignore"):
            try:
                z, q = _olse_sparse(game, Z0, blocks)
                residual = _tpbvp_residual(blocks, z, q)
            except RuntimeError:  # SuperLU: exactly singular (overflowing data)
                z = np.full((game.horizon + 1, 2 * n, Z0.shape[1]), np.nan)
                q, residual = z.copy(), float("inf")
    uL, uF = _controls_from_costates(game, belief, q[1:])
    return OLSEMaps(uL, uF, method, residual, z, q)


def olse_controls(game: LQGame, x0: ArrayLike, belief: QuadraticCost | None = None, *,
                  method: str = "recursion") -> tuple[FloatArray, OLSEMaps]:
    r"""The OLSE leader plan from one initial state (cheaper than the full maps).

    :math:`u^L_t = L_t x_0` with :math:`L` of :func:`olse_maps`, computed by
    passing :math:`Z_0 = [x_0; 0]` instead of forming the maps.

    Parameters
    ----------
    game : LQGame
        The game (its ``follower`` is ignored: the leader optimizes against
        ``belief``).
    x0 : array_like, shape (n,)
        Initial state.
    belief : QuadraticCost, optional
        The follower model the leader optimizes against; default the true follower.
    method : {"recursion", "sparse", "batch"}
        As in :func:`olse_maps`; default ``"recursion"``.

    Returns
    -------
    u_leader : ndarray, shape (T, m_L)
    maps : OLSEMaps
        With ``L`` and ``F`` of shape (T, m, 1): the plan and the
        belief-follower's response for this ``x0`` (method and residual as in
        :func:`olse_maps`).  With ``method="batch"``: the full maps, shape
        (T, m, n).

    Raises
    ------
    GameError
        If ``x0``, ``belief`` or ``method`` is malformed.

    Warns
    -----
    ConditioningWarning
        As in :func:`olse_maps`.
    """
    x0v = game.check_x0(x0)
    if method == "batch":
        maps = olse_maps(game, belief, method="batch")
        return np.einsum("tmn,n->tm", maps.L, x0v), maps
    Z0 = np.concatenate([x0v, np.zeros(game.n)])[:, None]
    maps = olse_maps(game, belief, method=method, Z0=Z0)
    return maps.L[:, :, 0], maps


# --------------------------------------------------------------------------
# Feedback
# --------------------------------------------------------------------------

def _follower_gain(B_follower: FloatArray, cost: QuadraticCost, VF: FloatArray) -> FloatArray:
    r""":math:`K^F_t = (R^F + B^{F\top} V^F_{t+1} B^F)^{-1} B^{F\top} V^F_{t+1}`."""
    return np.linalg.solve(cost.R + B_follower.T @ VF @ B_follower, B_follower.T @ VF)


def _value_step(A: FloatArray, B_leader: FloatArray, B_follower: FloatArray,
                cost: QuadraticCost, own_gain: FloatArray, V: FloatArray,
                KL: FloatArray, KF: FloatArray) -> FloatArray:
    r""":math:`V_t = Q + P_t^\top V_{t+1} P_t + G^\top R G` with the player's own gain G."""
    Acl = A - B_leader @ KL
    P = (np.eye(A.shape[0]) - B_follower @ KF) @ Acl
    Vt = cost.Q + P.T @ V @ P + own_gain.T @ cost.R @ own_gain
    return 0.5 * (Vt + Vt.T)


def fse_gains(game: LQGame, belief: QuadraticCost | None = None) -> tuple[FloatArray, FloatArray]:
    r"""The feedback Stackelberg equilibrium under ``belief`` (paper App. A).

    .. math::

        K^F_t = (R^F + B^{F\top} V^F_{t+1} B^F)^{-1} B^{F\top} V^F_{t+1},\quad
        E_t = I - B^F K^F_t, \\
        K^L_t = (B^{L\top} E_t^\top V^L_{t+1} E_t B^L + R^L)^{-1}
                 B^{L\top} E_t^\top V^L_{t+1} E_t A, \\
        V^L_t = Q^L + P_t^\top V^L_{t+1} P_t + K^{L\top}_t R^L K^L_t,\quad
        V^F_t = Q^F + P_t^\top V^F_{t+1} P_t + U_t^\top R^F U_t,

    with :math:`P_t = E_t (A - B^L K^L_t)`, :math:`U_t = K^F_t (A - B^L K^L_t)`,
    :math:`V^L_T = Q^L_T`, :math:`V^F_T = Q^F_T`; :math:`(Q^F, R^F, Q^F_T)` are the
    belief's.  Convention: :math:`u^L_t = -K^L_t x_t`,
    :math:`u^F_t = -K^F_t (A x_t + B^L u^L_t)`.

    Parameters
    ----------
    game : LQGame
        The game (its ``follower`` is ignored: the equilibrium is computed
        against ``belief``).
    belief : QuadraticCost, optional
        The follower model the leader optimizes against; default the true follower.

    Returns
    -------
    K_leader : ndarray, shape (T, m_L, n)
    K_follower : ndarray, shape (T, m_F, n)
        The belief-follower's equilibrium gains.

    Raises
    ------
    GameError
        If ``belief`` does not fit the game.
    """
    sol = fse(game, belief)
    return sol.K_leader, sol.K_follower


@dataclass
class FSESolution:
    r"""The FSE gains and both players' value matrices (:func:`fse`).

    Attributes
    ----------
    K_leader : ndarray, shape (T, m_L, n)
    K_follower : ndarray, shape (T, m_F, n)
        The (believed) follower's equilibrium gains.
    V_leader, V_follower : ndarray, shape (T+1, n, n)
        :math:`V^L_t, V^F_t` of the recursion (``V[T]`` the terminal weights):
        the cost-to-go of each player is :math:`x_t^\top V_t x_t`.
    """

    K_leader: FloatArray
    K_follower: FloatArray
    V_leader: FloatArray
    V_follower: FloatArray


def fse(game: LQGame, belief: QuadraticCost | None = None) -> FSESolution:
    r"""The FSE recursion of :func:`fse_gains`, keeping the value matrices.

    Parameters
    ----------
    game, belief
        As in :func:`fse_gains`.

    Returns
    -------
    FSESolution
        Gains and value matrices; the follower's are the belief's.

    Raises
    ------
    GameError
        If ``belief`` does not fit the game.
    """
    belief = game.check_belief(belief)
    A, BL, BF, T, n = game.A, game.B_leader, game.B_follower, game.horizon, game.n
    KL = np.empty((T, game.m_leader, n))
    KF = np.empty((T, game.m_follower, n))
    VL = np.empty((T + 1, n, n))
    VF = np.empty((T + 1, n, n))
    VL[T], VF[T] = game.leader.Q_terminal, belief.Q_terminal
    eye = np.eye(n)
    for t in range(T - 1, -1, -1):
        KF[t] = _follower_gain(BF, belief, VF[t + 1])
        EB = (eye - BF @ KF[t]) @ BL
        W = EB.T @ VL[t + 1] @ (eye - BF @ KF[t])
        KL[t] = np.linalg.solve(W @ BL + game.leader.R, W @ A)
        U = KF[t] @ (A - BL @ KL[t])
        VL[t] = _value_step(A, BL, BF, game.leader, KL[t], VL[t + 1], KL[t], KF[t])
        VF[t] = _value_step(A, BL, BF, belief, U, VF[t + 1], KL[t], KF[t])
    return FSESolution(KL, KF, VL, VF)


def follower_response_feedback(game: LQGame, K_leader: ArrayLike,
                               cost: QuadraticCost | None = None) -> FloatArray:
    r"""The follower's FB best response to an announced leader gain sequence.

    Its own backward recursion with its cost (the TRUE one by default),
    :math:`V^F_T = Q^F_T`, :math:`K^F_t = (R^F + B^{F\top} V^F_{t+1} B^F)^{-1}
    B^{F\top} V^F_{t+1}`, :math:`V^F_t = Q^F + P_t^\top V^F_{t+1} P_t + U_t^\top R^F U_t`.
    The follower sees the leader's action: :math:`u^F_t = -K^F_t (A x_t + B^L u^L_t)`.
    Here

    .. math::

        P_t = (I - B^F K^F_t)(A - B^L K^L_t), \qquad U_t = K^F_t (A - B^L K^L_t).

    Parameters
    ----------
    game : LQGame
        The dynamics (and, by default, the follower cost).
    K_leader : array_like, shape (T', m_L, n)
        Announced gains over the remaining horizon T' (<= T).
    cost : QuadraticCost, optional
        Follower cost; default ``game.follower``.

    Returns
    -------
    ndarray, shape (T', m_F, n)
        The follower's gains :math:`K^F_0, \dots, K^F_{T'-1}`.

    Raises
    ------
    GameError
        If ``cost`` does not fit the game or ``K_leader`` has the wrong shape.
    """
    return follower_feedback(game, K_leader, cost)[0]


def follower_feedback(game: LQGame, K_leader: ArrayLike,
                      cost: QuadraticCost | None = None) -> tuple[FloatArray, FloatArray]:
    r"""The recursion of :func:`follower_response_feedback`, keeping the value matrices.

    Parameters
    ----------
    game, K_leader, cost
        As in :func:`follower_response_feedback`.

    Returns
    -------
    K_follower : ndarray, shape (T', m_F, n)
    V_follower : ndarray, shape (T'+1, n, n)
        :math:`V^F_t` under the played gains (``V[T']`` the terminal weight).

    Raises
    ------
    GameError
        As :func:`follower_response_feedback`.
    """
    cost = game.check_belief(cost, "cost")
    KL = np.asarray(K_leader, dtype=float)
    if KL.ndim != 3 or KL.shape[1:] != (game.m_leader, game.n):
        raise GameError(f"K_leader has shape {KL.shape}, expected (T, {game.m_leader}, {game.n})")
    A, BL, BF, n = game.A, game.B_leader, game.B_follower, game.n
    T = KL.shape[0]
    KF = np.empty((T, game.m_follower, n))
    VF = np.empty((T + 1, n, n))
    VF[T] = cost.Q_terminal
    for t in range(T - 1, -1, -1):
        KF[t] = _follower_gain(BF, cost, VF[t + 1])
        U = KF[t] @ (A - BL @ KL[t])
        VF[t] = _value_step(A, BL, BF, cost, U, VF[t + 1], KL[t], KF[t])
    return KF, VF


def feedback_rollout(game: LQGame, x0: FloatArray, K_leader: FloatArray,
                     K_follower: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    r"""Play gains from ``x0``: :math:`x_{t+1} = (I - B^F K^F_t)(A - B^L K^L_t) x_t`.

    .. math::

        u^L_t = -K^L_t x_t, \qquad u^F_t = -K^F_t (A x_t + B^L u^L_t), \qquad
        x_{t+1} = A x_t + B^L u^L_t + B^F u^F_t.

    Parameters
    ----------
    game : LQGame
        The dynamics.
    x0 : ndarray, shape (n,)
        Initial state (not validated here).
    K_leader : ndarray, shape (T, m_L, n)
        Leader gains; T is read from them.
    K_follower : ndarray, shape (T, m_F, n)
        Follower gains, applied to the post-leader state :math:`A x_t + B^L u^L_t`.

    Returns
    -------
    x : ndarray, shape (T+1, n)
        States.
    u_leader : ndarray, shape (T, m_L)
    u_follower : ndarray, shape (T, m_F)
    """
    A, BL, BF = game.A, game.B_leader, game.B_follower
    T = K_leader.shape[0]
    # The closed-loop maps of all stages at once; the only sequential part is
    # x_{t+1} = Phi_t x_t, then the controls follow from the states in one go.
    pre_map = A - BL @ K_leader                              # (T, n, n)
    Phi = pre_map - BF @ (K_follower @ pre_map)
    x = np.empty((T + 1, game.n))
    x[0] = x0
    matmul = np.matmul
    for t in range(T):
        matmul(Phi[t], x[t], out=x[t + 1])
    xs = x[:-1, :, None]
    uL = -matmul(K_leader, xs)[..., 0]
    uF = -matmul(K_follower, matmul(pre_map, xs))[..., 0]
    return x, uL, uF
