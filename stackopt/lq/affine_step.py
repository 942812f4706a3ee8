r"""The iterated-LQ step: the one-follower FSE recursion in fewer array operations.

:func:`one_follower_fse` is :func:`stackopt.lq.affine.fse_affine`'s recursion
(that module's docstring for the game and the symbols) for one follower and
without the tangent, written for :mod:`stackopt.backends.ilq`, which solves it
at every iteration on small matrices (n = 12 on the collision problems),
where each numpy call costs more in dispatch than in arithmetic.
:func:`~stackopt.lq.affine.fse_affine` stays the library's one reference
recursion: the LQ paths and the pipeline's fixed-point checks call it, and
its numbers are not touched by this module.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import lapack

from .affine import AffineFSE, LQApproximation

FloatArray = NDArray[np.float64]


def one_follower_fse(approx: LQApproximation, K_leader: FloatArray | None,
                     k_leader: FloatArray | None, regularization: float) -> AffineFSE | None:
    r"""``fse_affine`` with one follower and no tangent, in fewer array operations.

    The same recursion (:func:`~stackopt.lq.affine.fse_affine`'s docstring and Notes), written
    for the iterated-LQ step, where a stage costs more in numpy calls than in
    arithmetic (n = 12: some fifty calls a stage in the general loop, twenty
    here, each a 2-D product or a LAPACK call).  What differs:

    * the follower's stage system is solved for the right-hand side
      :math:`Q^F_{F,\cdot}` (its own rows of its stage Q-function), which gives
      the total reaction :math:`[P^x, P^L]` and :math:`-k^F` at once
      (:math:`M^{-1} (H^F_{Fw} + B^{F\top} S^F [A, B^L]) = K^F [A, B^L] + [D^x, D^L]`);
      its split into :math:`K^F` and :math:`D` is solved for all stages at once
      after the loop, with the same matrices :math:`M_t`;
    * the leader's system is solved for its whole row block of
      :math:`[G^L, h^L]` (the columns of its own control give the identity);
    * each player's value :math:`\bar C^\top \bar H \bar C + \bar P^\top \bar V \bar P`
      is one form :math:`X^\top B X` with :math:`X = [\bar C; \bar P]
      = [I; \bar F] \bar C` and :math:`B = \mathrm{diag}(\bar H, \bar V_{t+1})`:
      the same sum of semidefinite terms;
    * the Cholesky ``posv`` reads the upper triangle of the (symmetric to
      rounding) stage matrices, which are not symmetrized, and their
      finiteness is checked once for all stages after the loop.

    The results agree with :func:`~stackopt.lq.affine.fse_affine`'s to rounding (not bit for bit:
    :func:`~stackopt.lq.affine.fse_affine` stays the library's one reference recursion, which the
    LQ paths and the pipeline's fixed-point checks call).  Returns None when a
    stage matrix is not positive definite or not finite: the caller then runs
    :func:`~stackopt.lq.affine.fse_affine`, which raises the error of the first stage that fails
    (or, at the margin of definiteness, solves the symmetrized matrices).

    Parameters
    ----------
    approx : LQApproximation
        With one follower model.
    K_leader, k_leader : ndarray or None
        A given leader policy (as for :func:`~stackopt.lq.affine.fse_affine`).
    regularization : float
        As for :func:`~stackopt.lq.affine.fse_affine`.

    Returns
    -------
    AffineFSE or None
        ``rcond``, ``sensitivity`` and ``dK_leader`` are None.
    """
    A, BL, BF, c = approx.A, approx.B_leader, approx.B_follower, approx.c
    T, n = A.shape[0], A.shape[1]
    mL, mF = BL.shape[2], BF.shape[2]
    N = n + mL + mF
    nw = n + mL
    Np, nv = N + 1, n + 1
    nb = Np + nv        # the block form's size: (z, 1) then (x_{t+1}, 1)
    iF = slice(nw, N)
    given = K_leader is not None
    KL = np.empty((T, mL, n)) if K_leader is None else np.asarray(K_leader, dtype=float)
    kL = np.zeros((T, mL)) if k_leader is None else np.asarray(k_leader, dtype=float)
    models = (approx.leader, approx.follower_models[0])
    Hh = np.zeros((T, 2, Np, Np))
    for i, model in enumerate(models):
        Hh[:, i, :N, :N] = model.H
        Hh[:, i, :N, N] = model.g
        Hh[:, i, N, :N] = model.g
    Fh = np.zeros((T, nv, Np))
    Fh[:, :n, :n], Fh[:, :n, n:nw], Fh[:, :n, nw:N], Fh[:, :n, N] = A, BL, BF, c
    Fh[:, n, N] = 1.0
    FhT = Fh.transpose(0, 2, 1)
    FhTF = np.ascontiguousarray(FhT[:, iF])
    FhTLF = np.ascontiguousarray(FhT[:, n:N])
    H0LF = np.ascontiguousarray(Hh[:, 0, n:N])
    H1F = np.ascontiguousarray(Hh[:, 1, iF])
    V = np.zeros((T + 1, 2, nv, nv))
    for i, model in enumerate(models):
        V[T, i, :n, :n] = 0.5 * (model.H_terminal + model.H_terminal.T)
        V[T, i, :n, n] = V[T, i, n, :n] = model.g_terminal
    Vflat = V.reshape(T + 1, 2 * nv, nv)
    Ms = np.empty((T, mF, mF))
    GLLs = np.zeros((T, mL, mL))
    reg_F = regularization * np.eye(mF) if regularization else None
    reg_L = regularization * np.eye(mL) if regularization else None
    # z = Zh w, w = (x, u^L, 1): the followers' rows [-P, k^F] written at each stage
    Zh = np.zeros((Np, nw + 1))
    Zh[:nw, :nw] = np.eye(nw)
    Zh[N, nw] = 1.0
    ZhF, z0F, ZLF = Zh[iF, :nw], Zh[iF, nw], Zh[n:N, n:nw].T
    # X = [Cbar; Pbar] (z and x_{t+1} as affine functions of x): the state rows of Cbar
    # are the identity and its last row the homogeneous one, both written once
    X = np.zeros((nb, nv))
    X[:n, :n] = np.eye(n)
    X[N, n] = 1.0
    C, CW, CL, kLrow, CF, CP = X[:Np], X[:nw], X[n:nw, :n], X[n:nw, n], X[iF], X[Np:]
    BX = np.empty((2, nb, nv))   # [Hbar Cbar; Vbar Pbar] per player
    reactions: list[Any] = [None] * T
    stages = list(zip(Fh, FhTF, FhTLF, Hh[:, 0], Hh[:, 1], H0LF, H1F, Ms, GLLs, KL, kL,
                      Vflat[1:], V[1:], V[:-1]))
    HC0, HC1, VP0, VP1 = BX[0, :Np], BX[1, :Np], BX[0, Np:], BX[1, Np:]
    posv, dot = lapack.dposv, np.dot
    for t in range(T - 1, -1, -1):
        (Ft, FTFt, FTLFt, H0t, H1t, H0LFt, H1Ft, Mt, GLt, KLt, kLt, Vn, Vn3,
         Vt) = stages[t]
        U = Vn.dot(Ft)              # both players' Vbar Fbar, stacked rows
        QF = FTFt.dot(U[nv:])       # the follower's rows of its stage Q-function
        QF += H1Ft
        if reg_F is None:
            Mt[...] = QF[:, iF]
        else:
            np.add(QF[:, iF], reg_F, out=Mt)
        # [P^x, P^L, (M^-1 M), -k^F]: the total reaction and the feedforward at once
        sol, info = posv(Mt, QF, lower=False, overwrite_a=False, overwrite_b=False)[1:]
        if info:
            return None
        reactions[t] = sol
        np.negative(sol[:, :nw], out=ZhF)
        np.negative(sol[:, N], out=z0F)
        if not given:   # the leader's rows [G_L, h_L] of its stage Q-function in (x, u^L, 1)
            QLF = FTLFt.dot(U[:nv])
            QLF += H0LFt            # its rows (u^L, u^F) of its stage Q-function
            GLa = ZLF.dot(QLF).dot(Zh)
            if reg_L is None:
                GLt[...] = GLa[:, n:nw]
            else:
                np.add(GLa[:, n:nw], reg_L, out=GLt)
            sol, info = posv(GLt, GLa, lower=False, overwrite_a=False, overwrite_b=False)[1:]
            if info:
                return None
            KLt[...] = sol[:, :n]
            np.negative(sol[:, nw], out=kLt)
        np.negative(KLt, out=CL)
        kLrow[...] = kLt
        dot(ZhF, CW, out=CF)        # the followers' rows of Cbar = Zh Wa
        CF[:, n] += z0F
        dot(Ft, C, out=CP)
        dot(H0t, C, out=HC0)
        dot(H1t, C, out=HC1)
        dot(Vn3[0], CP, out=VP0)
        dot(Vn3[1], CP, out=VP1)
        Va = X.T @ BX               # Cbar' Hbar Cbar + Pbar' Vbar Pbar, both players
        np.add(Va, Va.transpose(0, 2, 1), out=Vt)
        Vt *= 0.5
    if not (np.isfinite(Ms).all() and np.isfinite(GLLs).all()):
        return None
    R = np.stack(reactions)
    S, s = V[:, :, :n, :n], V[:, :, :n, n]
    # the follower's policy split: M^-1 [B^F' S^F_{t+1}, H^F_{Fx}, H^F_{FL}] at all stages
    split = np.linalg.solve(0.5 * (Ms + Ms.transpose(0, 2, 1)), np.concatenate(
        [BF.transpose(0, 2, 1) @ S[1:, 1], H1F[:, :, :nw]], axis=2))
    if not np.all(np.isfinite(split)):
        return None
    Sf, sf = S[:, 1].copy(), s[:, 1].copy()
    return AffineFSE(KL, kL, split[:, :, :n].copy(), split[:, :, n:2 * n].copy(),
                     split[:, :, 2 * n:].copy(), -R[:, :, N], S[:, 0].copy(), s[:, 0].copy(),
                     Sf, sf, R[:, :, :n].copy(), R[:, :, n:nw].copy(), (Sf,), (sf,))


__all__ = ["one_follower_fse"]
