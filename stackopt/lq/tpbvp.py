r"""The OLSE's two-point boundary value problem (TPBVP): its O(T) sweep, sparse solve, check.

Open loop (paper App. A/B and NOTES.md).  The follower's first-order
conditions are a costate recursion; the leader minimizes its cost subject to
the dynamics and that recursion.  Its optimality conditions form a two-point
boundary value problem (TPBVP) on the augmented state
:math:`z_t = [x_t; \mu_t]` and costates :math:`q_t = [\lambda_t; p_t]`:

.. math::

    z_{t+1} = A_c z_t - S_c q_{t+1}, \quad q_t = Q_c z_t + A_c^\top q_{t+1},
    \quad q_T = P_T z_T, \quad \mu_0 = 0,

The blocks may be of any size d: 2n for one follower, (k+1)n for k of them
(:func:`tpbvp_blocks` builds them, for stacks of games too); a coupling
:math:`S_c = G H G^\top` of low rank (:func:`low_rank_coupling`) takes the
Woodbury step.  :func:`olse_sweep` is the batched sweep
of the Monte Carlo kernel (stacks of one-follower games).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from .algebra import lapack
from .ops import (
    ConditioningWarning,
    Cost,
    Steps,
    Xb,
    arrow,
    at,
    block_diagonal,
    control_input,
    inv_R_Bt,
    mT,
    solve_stack,
    tB,
)

FloatArray = NDArray[np.float64]

_maximum = np.maximum.reduce


#: Relative TPBVP residual above which the O(T) recursion is deemed
#: ill-conditioned and the sparse solve takes over (with a warning).
RECURSION_RTOL = 1e-9


def tpbvp_residual(blocks: tuple[FloatArray, ...], z: FloatArray, q: FloatArray) -> float:
    """Relative residual of the TPBVP at stacks z, q of shape (T+1, 2n, k) (q[0] unused).

    This is the recursion's conditioning check: a backward-stable solve of a
    well-conditioned system leaves a residual near machine precision.
    """
    Ac, Sc, Qc, PT = blocks
    r1 = z[1:] - Ac @ z[:-1] + Sc @ q[1:]
    r2 = q[1:-1] - Qc @ z[1:-1] - Ac.T @ q[2:]
    r3 = q[-1] - PT @ z[-1]

    def peak(a: FloatArray) -> np.float64:
        # the reduction itself: ndarray.max's Python wrapper costs more than these maxima
        return _maximum(np.abs(a), axis=None)

    worst = max(peak(r1), peak(r2) if r2.size else 0.0, peak(r3))
    scale = max(peak(z), peak(q[1:]), 1e-300)
    mat_scale = max(1.0, peak(Ac), peak(Sc), peak(Qc), peak(PT))
    return float(worst / (scale * mat_scale))


class OLSESweep(NamedTuple):
    r"""The OLSE sweep of :func:`olse_sweep`: :math:`q_t = P_t z_t`, :math:`z_{t+1} = F_t z_t`.

    Attributes
    ----------
    P : ndarray, shape (T+1, ..., 2n, 2n)
        :math:`P_t` (``P[T]`` is :math:`P_T`).
    F : ndarray, shape (T, ..., 2n, 2n)
        :math:`F_t = (I + S_c P_{t+1})^{-1} A_c`.
    ell : ndarray, shape (T, ..., m_L, 2n), or None
        The plan generator :math:`\ell_t = -(R^L)^{-1} B^{L\top} [P_{t+1} F_t]_{\lambda}`
        (the :math:`\lambda` rows, the first n), when asked for: a plan
        announced at :math:`s` from :math:`z_s = [x_s; 0]` is
        :math:`u^L_t = \ell_t z_t`, :math:`z_{t+1} = F_t z_t`.
    """

    P: FloatArray
    F: FloatArray
    ell: FloatArray | None = None


def tpbvp_blocks(A: FloatArray, B_leader: FloatArray, B_followers: Sequence[FloatArray],
                 leader: Cost, beliefs: Sequence[Cost]) -> tuple[FloatArray, ...]:
    r"""The TPBVP blocks :math:`(A_c, S_c, Q_c, P_T)` against k followers (k = 1: one).

    .. math::

        A_c = I_{k+1} \otimes A, \quad
        S_c = \mathrm{arrow}(S_L; S_1, \dots, S_k), \quad
        Q_c = \mathrm{arrow}(Q^L; Q^1, \dots, Q^k), \quad
        P_T = \mathrm{arrow}(Q^L_T; Q^1_T, \dots, Q^k_T)

    (:func:`~stackopt.lq.ops.arrow`), :math:`S_i = B^i ((R^i)^{-1} B^{i\top})`
    multiplied in that order (the one-follower numbers of the paper).  Stacks
    of games (and per-step dynamics) broadcast along the leading axes.

    Parameters
    ----------
    A : ndarray, shape (..., n, n)
    B_leader : ndarray, shape (..., n, m_L)
    B_followers : sequence of ndarray, shapes (..., n, m_j)
    leader : QuadraticCost or Weights
    beliefs : sequence of QuadraticCost or Weights
        One follower model per entry of ``B_followers``.

    Returns
    -------
    tuple of ndarray
        Each of shape (..., (k+1) n, (k+1) n).
    """
    A = np.asarray(A, dtype=float)
    S = [B @ inv_R_Bt(c, B) for B, c in zip((B_leader, *B_followers), (leader, *beliefs))]
    return (block_diagonal([A] * (len(beliefs) + 1)), arrow(S[0], S[1:]),
            arrow(leader.Q, [b.Q for b in beliefs]),
            arrow(leader.Q_terminal, [b.Q_terminal for b in beliefs]))


def low_rank_coupling(B_leader: FloatArray, B_followers: Sequence[FloatArray],
                      R_leader: FloatArray, R_beliefs: Sequence[FloatArray]
                      ) -> tuple[FloatArray, FloatArray]:
    r"""The factors :math:`(G, H^{-1})` of :math:`S_c = G H G^\top` (rank m_L + 2 sum m_j).

    :math:`G` has the columns :math:`[B^L; 0]`, :math:`[B^j; 0]` (follower j
    acting on the state) and :math:`B^j` in block j+1 (on :math:`\mu^j`);
    :math:`H` pairs the last two with :math:`(R^j)^{-1}`, so that
    :math:`H^{-1} = \mathrm{blkdiag}(R^L, [[0, D], [D, 0]])`,
    :math:`D = \mathrm{blkdiag}_j(R^j)`.  One follower:
    :math:`G = [[B^L, B^F, 0], [0, 0, B^F]]`.  Stacks broadcast along the
    leading axes.
    """
    n, mL = B_leader.shape[-2:]
    bounds = np.cumsum([0] + [B.shape[-1] for B in B_followers])
    m, k = int(bounds[-1]), len(B_followers)
    lead = np.broadcast_shapes(*(np.shape(M)[:-2] for M in (B_leader, *B_followers)))
    R_lead = np.broadcast_shapes(*(np.shape(R)[:-2] for R in (R_leader, *R_beliefs)))
    G = np.zeros(lead + ((k + 1) * n, mL + 2 * m))
    G[..., :n, :mL] = B_leader
    Hinv = np.zeros(R_lead + (mL + 2 * m, mL + 2 * m))
    Hinv[..., :mL, :mL] = R_leader
    for j, (B, R) in enumerate(zip(B_followers, R_beliefs)):
        acts = slice(mL + bounds[j], mL + bounds[j + 1])           # on the state
        own = slice(mL + m + bounds[j], mL + m + bounds[j + 1])     # on mu^j
        G[..., :n, acts] = B
        G[..., (j + 1) * n:(j + 2) * n, own] = B
        Hinv[..., acts, own] = R
        Hinv[..., own, acts] = R
    return G, Hinv


def olse_sweep(A: FloatArray, B_leader: FloatArray, B_follower: FloatArray, leader: Cost,
               belief: Cost, T: int, *, time_varying: bool = False,
               generator: bool = False, history: bool = True) -> OLSESweep:
    r"""The :math:`O(T)` OLSE sweep of the module docstring, for stacks of games.

    .. math::

        F_t = (I + S_c P_{t+1})^{-1} A_c, \qquad P_t = Q_c + A_c^\top P_{t+1} F_t,
        \qquad P_T = [[Q^L_T, Q^F_T], [Q^F_T, 0]].

    A single game solves :math:`(I + S_c P_{t+1}) F_t = A_c` by LAPACK ``gesv``.
    A stack uses the low rank of :math:`S_c = G H G^\top`
    (:math:`G = [[B^L, B^F, 0], [0, 0, B^F]]`,
    :math:`H = [[R_L^{-1}, 0, 0], [0, 0, R_F^{-1}], [0, R_F^{-1}, 0]]`): by Woodbury

    .. math::

        F_t = A_c - G (H^{-1} + G^\top P_{t+1} G)^{-1} G^\top P_{t+1} A_c,

    an :math:`(m_L + 2 m_F)`-sized solve per item instead of a :math:`2n` one
    (both invertible together).  :math:`P_t` is not re-symmetrized; the
    callers' TPBVP residual (:func:`~stackopt.lq.olse.olse_maps`) checks the outcome.

    Parameters
    ----------
    A : ndarray, shape (..., n, n), or (T, ..., n, n) with ``time_varying``
        State matrix.
    B_leader, B_follower : ndarray, shapes (..., n, m_L) and (..., n, m_F), or per step
        Input matrices.
    leader, belief : QuadraticCost or Weights
        The leader's cost and the follower model it optimizes against,
        possibly stacked.
    T : int
        Horizon.
    time_varying : bool
        Whether the dynamics carry a leading step axis.
    generator : bool
        Whether to also form the plan generator :math:`\ell_t` (from the
        products :math:`P_{t+1} F_t` the sweep forms anyway).
    history : bool
        Whether to keep every :math:`P_t`; False keeps :math:`P_0` only (``P``
        of shape (1, ...)), sparing the memory when only :math:`F` is needed.

    Returns
    -------
    OLSESweep
        :math:`P_t`, :math:`F_t` (and :math:`\ell_t`) as stacks over time
        (batch axes broadcast).
    """
    Ac, Sc, Qc, PT = tpbvp_blocks(A, B_leader, (B_follower,), leader, (belief,))
    single = not time_varying and all(np.ndim(M) == 2 for M in (
        A, B_leader, B_follower, leader.Q, leader.R, leader.Q_terminal, belief.Q, belief.R,
        belief.Q_terminal))
    lam_gain = -mT(inv_R_Bt(leader, B_leader)) if generator else None   # (..., n, m_L)
    if single:
        return _sweep(_gesv_step(Ac, Sc), Ac, Qc, PT, T, False, lam_gain, history)
    step = _woodbury_step(Ac, np.asarray(B_leader, dtype=float),
                          np.asarray(B_follower, dtype=float), leader.R, belief.R, time_varying)
    return _sweep(step, Ac, Qc, PT, T, time_varying, lam_gain, history)


class _Step(NamedTuple):
    """How to get :math:`F_t` from :math:`P_{t+1}`.

    A single game: ``Sc`` given, LAPACK ``gesv`` on :math:`(I + S_c P_{t+1})`,
    inline in :func:`_sweep` (a call per step would cost 10% at n = 8).  A
    stack: ``solve(P_next, t, out)`` writes :math:`F_t`.
    """

    solve: Callable[[FloatArray, int, FloatArray], None] | None
    shape: tuple[int, ...]      # of one step's F_t (batch axes included)
    Sc: FloatArray | None = None


def _gesv_step(Ac: FloatArray, Sc: FloatArray) -> _Step:
    r"""A single game's :math:`F_t = (I + S_c P_{t+1})^{-1} A_c` by LAPACK ``gesv``.

    At n = 8, numpy.linalg.solve's overhead would double the cost of the
    2n x 2n solve.  Both operands are handed over in Fortran order so that
    f2py copies nothing and the solution lands in :math:`F_t` itself:
    :math:`M^\top = P^\top S_c` is formed in C order (:math:`S_c` is symmetric).
    """
    return _Step(None, Ac.shape, Sc)


def _woodbury_step(Ac: FloatArray, B_leader: FloatArray, B_follower: FloatArray,
                   R_leader: FloatArray, R_belief: FloatArray, time_varying: bool) -> _Step:
    r"""A stack's :math:`F_t = A_c - G (H^{-1} + G^\top P_{t+1} G)^{-1} G^\top P_{t+1} A_c`."""
    G, Hinv = low_rank_coupling(B_leader, (B_follower,), R_leader, (R_belief,))

    def solve(P_next: FloatArray, t: int, out: FloatArray) -> None:
        G_t, Ac_t = at(G, t, time_varying), at(Ac, t, time_varying)
        GtP = tB(G_t, P_next)
        inner = Hinv + Xb(GtP, G_t)
        correction = solve_stack(inner, np.matmul(GtP, Ac_t), adjugate=True)
        np.subtract(Ac_t, control_input(G_t, correction), out=out)

    d = Ac.shape[-1]
    step_lead = Ac.shape[1 if time_varying else 0:-2]
    shape = np.broadcast_shapes(step_lead + (d, d), Hinv.shape[:-2] + (d, d),
                                G.shape[1 if time_varying else 0:-2] + (d, d))
    return _Step(solve, shape)


def _low_rank_step(Ac: FloatArray, G: FloatArray, Hinv: FloatArray) -> _Step:
    r"""A single game's :math:`F_t = A_c - G (H^{-1} + G^\top P_{t+1} G)^{-1} G^\top P_{t+1} A_c`.

    Woodbury with :math:`S_c = G H G^\top` given by :math:`(G, H^{-1})`: an
    r-sized LAPACK ``gesv`` a stage instead of a d-sized one (d = (k+1)n
    with k followers, r = m_L + 2 sum m_j).  An exactly singular inner
    system gives NaN, which the TPBVP residual check catches.
    """
    GT = np.ascontiguousarray(G.T)
    dot, gesv = np.dot, lapack("gesv")

    def solve(P_next: FloatArray, t: int, out: FloatArray) -> None:
        GtP = dot(GT, P_next)
        inner = dot(GtP, G)
        inner += Hinv
        _, _, X, info = gesv(inner, dot(GtP, Ac))
        if info != 0:
            out[...] = np.nan
            return
        np.subtract(Ac, dot(G, X), out=out)

    return _Step(solve, Ac.shape)


def _sweep(step: _Step, Ac: FloatArray, Qc: FloatArray, PT: FloatArray, T: int,
           time_varying: bool, lam_gain: FloatArray | None = None,
           history: bool = True) -> OLSESweep:
    r"""The backward recursion itself; ``step`` gives :math:`F_t` from :math:`P_{t+1}`.

    With ``lam_gain`` :math:`= -(B^L (R^L)^{-1})`, also the plan generator
    :math:`\ell_t` = ``lam_gain``:math:`^\top [P_{t+1} F_t]_{\lambda}`.
    """
    AcT = np.ascontiguousarray(mT(Ac))
    shape = np.broadcast_shapes(step.shape, Qc.shape, PT.shape)
    # Without history two alternating slots hold P_{t+1} and P_t.
    P = np.empty((T + 1 if history else 2,) + shape)
    P[T if history else T % 2] = PT
    Sc, solve = step.Sc, step.solve
    if Sc is not None:
        # F_t in Fortran order, preset to the right-hand side A_c: gesv solves in place.
        raw = np.empty((T,) + shape)
        raw[...] = np.ascontiguousarray(mT(Ac))
        F = np.swapaxes(raw, -1, -2)
        eye, MT = np.eye(shape[-1]), np.empty(shape)
        gesv = lapack("gesv")
    else:
        F = np.empty((T,) + shape)
    buf = np.empty(shape)
    # np.dot: the same BLAS gemm as np.matmul on single matrices, at half the call overhead.
    matmul = np.dot if Sc is not None or len(shape) == 2 else np.matmul
    add = np.add
    n = shape[-1] // 2
    ell = Steps(T) if lam_gain is not None else None
    # Views made once: at n = 8 the per-step indexing is a visible share of the work.
    Fs = list(F)
    Ps = list(P) if history else [P[t % 2] for t in range(T + 1)]
    AcTs = list(AcT) if time_varying else [AcT] * T
    P_next = Ps[T]
    for t in range(T - 1, -1, -1):
        Ft, Pt = Fs[t], Ps[t]
        if Sc is not None:
            matmul(P_next.T, Sc, out=MT)
            add(MT, eye, out=MT)
            if gesv(MT.T, Ft, 1, 1)[3] != 0:
                Ft[...] = np.nan  # exactly singular: olse_maps' residual check falls back
        elif solve is not None:
            solve(P_next, t, Ft)
        matmul(P_next, Ft, out=buf)
        if ell is not None and lam_gain is not None:
            ell[t] = tB(at(lam_gain, t, time_varying), buf[..., :n, :])
        matmul(AcTs[t], buf, out=Pt)
        add(Pt, Qc, out=Pt)
        P_next = Pt
    return OLSESweep(P if history else P[:1].copy(), F,
                     None if ell is None else ell.array(empty=(0, 1, 2 * n)))


def _olse_states(F: FloatArray, Z0: FloatArray) -> FloatArray:
    """:math:`z_{t+1} = F_t z_t` from ``Z0`` (2n, k): the stack (T+1, 2n, k)."""
    z = np.empty((F.shape[0] + 1,) + Z0.shape)
    z[0] = Z0
    zs, Fs, dot = list(z), list(F), np.dot    # single matrices: np.dot's lower call overhead
    for t in range(len(Fs)):
        dot(Fs[t], zs[t], out=zs[t + 1])
    return z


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
    import scipy.sparse
    import scipy.sparse.linalg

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


def solve_tpbvp(blocks: tuple[FloatArray, ...], T: int, Z0: FloatArray,
                method: str = "recursion",
                low_rank: tuple[FloatArray, FloatArray] | None = None
                ) -> tuple[FloatArray, FloatArray, float, str]:
    r"""The OLSE's TPBVP from :math:`z_0` = ``Z0``: the sweep, or the sparse solve.

    The blocks may be of any size d (2n for one follower, (k+1)n for k of
    them, :mod:`stackopt.lq.olse`).  ``"recursion"`` falls back to
    ``"sparse"`` (with a :class:`~stackopt.lq.ops.ConditioningWarning`) when its relative
    residual exceeds :data:`RECURSION_RTOL`.

    Parameters
    ----------
    blocks : tuple of ndarray
        :math:`(A_c, S_c, Q_c, P_T)`, each (d, d).
    T : int
        Horizon.
    Z0 : ndarray, shape (d, k)
        Initial augmented states, one per column.
    method : {"recursion", "sparse"}
    low_rank : tuple of ndarray, optional
        :math:`(G, H^{-1})` with :math:`S_c = G H G^\top` of low rank r:
        the recursion then solves r-sized systems (``_low_rank_step``);
        default: LAPACK ``gesv`` on :math:`I + S_c P_{t+1}`.

    Returns
    -------
    z, q : ndarray, shape (T+1, d, k)
    residual : float
        Relative TPBVP residual (:func:`tpbvp_residual`; inf if singular).
    method : str
        The method actually used.
    """
    if method == "recursion":
        with np.errstate(all="ignore"):
            Ac, Sc, Qc, PT = blocks
            step = _gesv_step(Ac, Sc) if low_rank is None else _low_rank_step(Ac, *low_rank)
            sweep = _sweep(step, Ac, Qc, PT, T, False)
            z = _olse_states(sweep.F, Z0)
            q = sweep.P @ z
            residual = tpbvp_residual(blocks, z, q) if np.all(np.isfinite(q)) else np.inf
        if not residual <= RECURSION_RTOL:
            warnings.warn(
                f"OLSE recursion is ill-conditioned (relative TPBVP residual {residual:.2g} "
                f"> {RECURSION_RTOL:g}); falling back to the sparse solve",
                ConditioningWarning, stacklevel=3)
            method = "sparse"
    if method == "sparse":
        with np.errstate(all="ignore"):
            try:
                z, q = tpbvp_sparse(blocks, T, Z0)
                residual = tpbvp_residual(blocks, z, q)
            except RuntimeError:  # SuperLU: exactly singular (overflowing data)
                z = np.full((T + 1,) + Z0.shape, np.nan)
                q, residual = z.copy(), float("inf")
    return z, q, residual, method
