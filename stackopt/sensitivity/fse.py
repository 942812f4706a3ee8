r"""The affine feedback Stackelberg recursion on tangents, written once.

The recursion of :mod:`stackopt.lq.affine` (its module docstring) on
:class:`~stackopt.sensitivity.tangent.Tangent` arrays, in deviations
:math:`\delta z_t = (\delta x_t, \delta u^L_t, \delta u^F_t)` from a nominal
play with the stage models of each player's cost (Hessian and gradient in
:math:`z_t`) and the dynamics' linearization: the LQ approximation of an
iterated-LQ fixed point (:mod:`stackopt.sensitivity.ilq`), and an LQ game
itself around the zero play, where the deviations are the play
(:mod:`stackopt.sensitivity.lq`).  Every solve carries its exact derivative.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..exceptions import GameError
from .tangent import Tangent, concat, solve

FloatArray = NDArray[np.float64]

#: A stage system (and, in :mod:`stackopt.sensitivity.ilq`, a fixed point's Jacobian)
#: of a larger condition number is refused: its derivative is not determined.
MAX_CONDITION = 1e12


@dataclass
class StageData:
    """One stage's quadratic model of a cost, or linearization of the dynamics, as tangents."""

    first: Tangent   # g (cost) or the Jacobian [A, B^L, B^F] (dynamics)
    second: Tangent  # H (cost) or f (dynamics)
    value: Tangent   # the cost (a scalar) or f (dynamics)


@dataclass
class Recursion:
    """Policies of the recursion, per stage, as tangents."""

    K_leader: list[Tangent]
    k_leader: list[Tangent]
    K_follower: list[Tangent]
    k_follower: list[Tangent]
    #: The feedforward of the active rows' multiplier steps, per stage (the leader's
    #: rows, then the followers'; empty without active rows).
    k_multiplier: list[Tangent]
    #: The followers' gains on the leader's stage variables :math:`w = (x, u^L)`
    #: (beside ``K_follower`` on the predicted next state), per stage.
    D_follower: list[Tangent] = field(default_factory=list)


def _eye(size: int) -> Tangent:
    return Tangent(np.eye(size))


def _zeros(*shape: int) -> Tangent:
    return Tangent(np.zeros(shape))


#: A player's active constraint rows at one stage, linearized: their Jacobian in
#: :math:`z_t` (a, N) and their values (a,); None without active rows there.
ActiveRows = tuple[Tangent, Tangent] | None


def fse_tangent(dyn: Sequence[StageData], x_next: Sequence[Tangent],
                leader: tuple[Sequence[StageData], StageData] | None,
                followers: Sequence[tuple[Sequence[StageData], StageData]],
                cuts: Sequence[int], n: int, mL: int,
                given: tuple[list[Tangent], list[Tangent]] | None = None,
                leader_rows: list[ActiveRows] | None = None,
                follower_rows: list[list[ActiveRows]] | None = None, *,
                condition: float = MAX_CONDITION, backend: str = "ilq") -> Recursion:
    r"""The affine FSE of the LQ approximation (or the followers' response to a given policy).

    With active constraint rows (``leader_rows`` per stage, ``follower_rows``
    per follower and stage) each player's stage problem holds its rows as
    linearized equalities :math:`C_t \delta z_t + r_t = 0`, its multiplier step
    :math:`\nu_t` an unknown of the stage KKT system: the followers'

    .. math::

        \begin{bmatrix} M & E^\top \\ E & 0 \end{bmatrix}
        \begin{bmatrix} \delta u^F \\ \nu^F \end{bmatrix} =
        \begin{bmatrix} \text{(the Nash rows' right-hand side)} \\
        -C_w w - r \end{bmatrix}, \qquad E = C_{u^F},\ w = (\delta x, \delta u^L),

    and the leader's, against that constrained response,
    :math:`[[G_{LL}, C_{u^L}^\top], [C_{u^L}, 0]]\,(\delta u^L, \nu^L) =
    -(G_{Lx} \delta x + h_L,\ C_x \delta x + r)`.  The costs' models are the
    Lagrangians' (:class:`ModelFunctions`), so at the fixed point the
    multiplier steps' feedforwards vanish.

    Parameters
    ----------
    dyn : sequence of StageData
        The linearized dynamics per stage (``first`` the Jacobian
        :math:`[A, B^L, B^F]`, ``value`` f).
    x_next : list of Tangent
        :math:`x_{t+1}`, for the defects :math:`c_t = f_t - x_{t+1}`.
    leader : (stages, terminal) or None
        The leader's cost models (None with ``given``).
    followers : sequence of (stages, terminal)
        Each follower's cost models in the whole :math:`z` (per stage
        ``second`` the Hessian, ``first`` the gradient; the terminal's in
        :math:`x`).
    cuts : list of int
        The followers' rows in the stacked :math:`u^F` (k + 1 cut points).
    n, mL : int
    given : (K list, k list), optional
        A given leader policy in deviations, :math:`\delta u^L = k - K \delta x`.
    leader_rows, follower_rows : optional
        The players' active rows per stage (:data:`ActiveRows`).
    condition, backend
        A stage system of a larger condition number is refused, naming ``backend``.

    Returns
    -------
    Recursion
        The policies: the followers' :math:`\delta u^F = k^F - K^F (A \delta x +
        B^L \delta u^L) - D^F w`, the leader's
        :math:`\delta u^L = k^L - K^L \delta x`.

    Raises
    ------
    GameError
        When a stage system is singular (not strictly convex, not a unique Nash).
    """
    T = len(dyn)
    nw = n + mL
    players = ([leader] if leader is not None else []) + list(followers)
    S = [m[1].second.sym() for m in players]
    s = [m[1].first for m in players]
    KLs: list[Any] = [None] * T
    kLs: list[Any] = [None] * T
    KFs: list[Any] = [None] * T
    kFs: list[Any] = [None] * T
    kMs: list[Any] = [None] * T
    Ds: list[Any] = [None] * T
    first = 1 if leader is not None else 0
    mF = cuts[-1]
    for t in range(T - 1, -1, -1):
        J = dyn[t].first
        BF = J[:, nw:]
        N = J.shape[1]
        c = (dyn[t].value - x_next[t]).reshape(-1, 1)
        rows, rhs = [], []
        for j, (stages, _) in enumerate(followers):
            own = slice(nw + cuts[j], nw + cuts[j + 1])
            Bj = BF[:, cuts[j]:cuts[j + 1]]
            Sj, sj = S[first + j], s[first + j].reshape(-1, 1)
            H, g = stages[t].second, stages[t].first
            BtS = Bj.T @ Sj
            rows.append(H[own, nw:N] + BtS @ BF)
            rhs.append(concat([BtS, H[own, :nw],
                               -(g[own].reshape(-1, 1) + BtS @ c + Bj.T @ sj)], 1))
        M = concat(rows, 0)
        held: list[tuple[Tangent, Tangent]] = [
            at for at in (rows_j[t] for rows_j in follower_rows or []) if at is not None]
        if held:  # the followers' active rows: E du^F = -C_w w - r
            E = concat([C[:, nw:N] for C, _ in held], 0)
            a = E.shape[0]
            M = concat([concat([M, E.T], 1), concat([E, _zeros(a, a)], 1)], 0)
            rhs += [concat([_zeros(C.shape[0], n), C[:, :nw], -r.reshape(-1, 1)], 1)
                    for C, r in held]
        _require_nonsingular(M.val, t, condition, backend)
        sol = solve(M, concat(rhs, 0))
        steps = [sol[mF:, n + nw:].reshape(-1)] if held else []
        sol = sol[:mF]
        KF, D, kF = sol[:, :n], sol[:, n:n + nw], sol[:, n + nw:]
        AB = J[:, :nw]
        P = KF @ AB + D  # [P^x, P^L]
        Z = concat([_eye(nw), -P], 0)
        z0 = concat([_zeros(nw, 1), kF], 0)
        Y = AB - BF @ P
        y0 = BF @ kF + c
        if given is None:
            assert leader is not None
            HL, gL = leader[0][t].second, leader[0][t].first.reshape(-1, 1)
            SL, sL = S[0], s[0].reshape(-1, 1)
            # only the leader's rows of its stage Q-function: [G_Lx, G_LL], h_L
            ZL, YL = Z[:, n:nw], Y[:, n:nw]
            GL = ZL.T @ (HL @ Z) + YL.T @ (SL @ Y)
            hL = ZL.T @ (HL @ z0 + gL) + YL.T @ (SL @ y0 + sL)
            GLL = GL[:, n:nw]
            mine = None if leader_rows is None else leader_rows[t]
            if mine is None:
                _require_nonsingular(GLL.val, t, condition, backend)
                KL = solve(GLL, GL[:, :n])
                kL = -solve(GLL, hL)
            else:  # the leader's active rows: C_x dx + C_u du^L + r = 0
                CL, rL = mine
                a = CL.shape[0]
                KKT = concat([concat([GLL, CL[:, n:nw].T], 1),
                              concat([CL[:, n:nw], _zeros(a, a)], 1)], 0)
                _require_nonsingular(KKT.val, t, condition, backend)
                sol = solve(KKT, concat([concat([GL[:, :n], -hL], 1),
                                         concat([CL[:, :n], -rL.reshape(-1, 1)], 1)], 0))
                KL, kL = sol[:mL, :n], sol[:mL, n:]
                steps.insert(0, sol[mL:, n:].reshape(-1))
        else:
            KL, kL = given[0][t], given[1][t].reshape(-1, 1)
        W = concat([_eye(n), -KL], 0)
        w0 = concat([_zeros(n, 1), kL], 0)
        C, c0 = Z @ W, Z @ w0 + z0
        Pc, p0 = Y @ W, Y @ w0 + y0
        for i, (stages, _) in enumerate(players):
            H, g = stages[t].second, stages[t].first.reshape(-1, 1)
            Si, si = S[i], s[i].reshape(-1, 1)
            S[i] = (C.T @ H @ C + Pc.T @ Si @ Pc).sym()
            s[i] = (C.T @ (H @ c0 + g) + Pc.T @ (Si @ p0 + si)).reshape(-1)
        KLs[t], kLs[t], KFs[t], kFs[t], Ds[t] = KL, kL.reshape(-1), KF, kF.reshape(-1), D
        kMs[t] = concat(steps, 0) if steps else Tangent(np.zeros(0))
    return Recursion(KLs, kLs, KFs, kFs, kMs, Ds)


def _require_nonsingular(M: FloatArray, t: int, condition: float, backend: str) -> None:
    if not np.all(np.isfinite(M)) or np.linalg.cond(M) > condition:
        raise GameError(f"sensitivity: the stage system at t = {t} of the feedback recursion "
                        "is singular or too ill-conditioned (a stage problem not strictly "
                        "convex, the followers' stage Nash not unique, or active constraint "
                        f"rows linearly dependent); no derivative (backend {backend})")


__all__ = ["MAX_CONDITION", "ActiveRows", "Recursion", "StageData", "fse_tangent"]
