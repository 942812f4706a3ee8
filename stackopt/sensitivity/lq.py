r"""Exact derivatives of an LQ game's realized play (the ``lq`` backend's results).

The equilibrium is recomputed on :class:`~stackopt.sensitivity.tangent.Tangent`
arrays, so that every step carries its exact derivative along the seeded
parameter directions (forward mode, the implicit function theorem applied to
each linear solve: :math:`d(M^{-1}b) = M^{-1}(db - dM\,M^{-1}b)`).  Both stages
of a result are followed: the leader's strategy from the leader's data and its
BELIEF, then the TRUE followers' response to it and the realized play.  The
recomputed values must agree with the result (``tangent.check_agreement``),
otherwise no derivative is returned.

Open loop: the leader's KKT system against its believed followers and the
TRUE followers' conditions at the plan, stage by stage, each one sparse
linear system whose blocks are the game's data
(:mod:`stackopt.sensitivity.stagewise`): one sparse LU factorization and p
right-hand sides, O(T), no power of :math:`A` formed, so long unstable
horizons keep the accuracy of the sparse TPBVP solve.

Feedback.  The state is augmented with a constant, :math:`z = (x, 1)`, so that
the linear terms become quadratic ones: :math:`\hat A = \mathrm{diag}(A, 1)`,
:math:`\hat B = (B; 0)`, :math:`\hat Q = [[Q, q], [q^\top, 0]]`,
:math:`\hat S = (S; r^\top)`, :math:`\hat Q_T = [[Q_T, q_T], [q_T^\top, 0]]`.
At each stage, from the value matrices :math:`V_{t+1}`, the followers see
:math:`y = \hat A z + \hat B^L u^L` and solve
:math:`\sum_i (\delta_{ji} R^j + B^{j\top} V^j B^i) u^i = -(B^{j\top} V^j y + \hat S^{j\top} z)`,
i.e. :math:`u^F = -K^F y - D z`; with :math:`E = I - B^F K^F` the leader's gain is
:math:`K^L = (R^L + \tilde B^\top V^L \tilde B)^{-1}(\hat S^{L\top} + \tilde B^\top V^L
(E \hat A - B^F D))`, :math:`\tilde B = E \hat B^L`; the closed loop
:math:`\Pi = E(\hat A - \hat B^L K^L) - B^F D`, the follower actions
:math:`u^j = -U^j z`, :math:`U^j = K^j (\hat A - \hat B^L K^L) + D^j`, and

.. math::

    V_t = \hat Q + K^\top R K - \hat S K - K^\top \hat S^\top + \Pi^\top V_{t+1} \Pi

for each player (its own gain K: :math:`K^L` or :math:`U^j`), :math:`V_T = \hat Q_T`:
the FSE recursion of :mod:`stackopt.lq.fse` (and of :mod:`stackopt.lq.affine`
with linear and cross terms).  The realization runs the same stage with the
announced :math:`K^L` fixed and the TRUE followers' costs.  O(T) per direction.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from ..exceptions import GameError
from ..games.lqgame import LQGame
from .parameters import COST_FIELDS, SYMMETRIC, belief_given, beliefs, lq_parameters, role
from .stagewise import cost, open_loop
from .tangent import Tangent, check_agreement, concat, seeded, solve, stack


class Cost(NamedTuple):
    """A quadratic cost's fields as tangents (:class:`~stackopt.QuadraticCost`'s names)."""

    Q: Tangent
    R: Tangent
    Q_terminal: Tangent
    S: Tangent
    q: Tangent
    r: Tangent
    q_terminal: Tangent


@dataclass
class Data:
    """A game's data as tangents: dynamics, x0, the leader, the true followers, the beliefs."""

    x0: Tangent
    A: Tangent
    B_leader: Tangent
    B_followers: list[Tangent]
    leader: Cost
    truths: list[Cost]
    beliefs: list[Cost]
    T: int


def seed(game: LQGame, x0: Any, belief: Any, wrt: list[str]) -> tuple[Data, dict[str, slice]]:
    """The game's data with the directions of ``wrt`` seeded, and each name's directions.

    A follower without a belief of its own is planned for by its true cost:
    its model shares the true fields' tangents (``"follower.F"`` moves both)
    except those named ``"belief.F"``.
    """
    values = lq_parameters(game, x0, belief)
    sizes = [values[name].size for name in wrt]
    p = int(sum(sizes))
    offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(int)
    where = {name: slice(int(a), int(b)) for name, a, b in zip(wrt, offsets, offsets[1:])}

    def param(name: str) -> Tangent:
        value = values[name]
        if name not in where:
            return Tangent(value)
        return seeded(value, where[name].start, p, symmetric=name.rsplit(".", 1)[-1]
                      in SYMMETRIC and "." in name)

    def cost(name: str, given: Any, fallback: Cost | None = None) -> Cost:
        # a field that is not a parameter (k followers: S, q, r, q_terminal) is a constant
        return Cost(*(getattr(fallback, f) if fallback is not None and f"{name}.{f}" not in where
                      else param(f"{name}.{f}") if f"{name}.{f}" in values
                      else Tangent(getattr(given, f)) for f in COST_FIELDS))

    k = game.n_followers if game.has_follower_sequence else None
    truths = [cost(role("follower", j, k), f) for j, f in enumerate(game.followers)]
    models = [cost(role("belief", j, k), b, None if belief_given(game, belief, j) else truths[j])
              for j, b in enumerate(beliefs(game, belief))]
    BF = [param("B_follower" if k is None else f"B_follower[{j}]") for j in range(len(truths))]
    return Data(param("x0"), param("A"), param("B_leader"), BF, cost("leader", game.leader),
                truths, models,
                game.horizon), where


def _require_nonsingular(M: np.ndarray, what: str) -> None:
    if np.linalg.cond(M) > 1e14:
        raise GameError(f"sensitivity: {what} is singular or too ill-conditioned to "
                        f"differentiate (condition {np.linalg.cond(M):.2g}); no derivative is "
                        "returned (backend lq)")



# --------------------------------------------------------------------------
# Feedback: the stage recursion on the augmented state
# --------------------------------------------------------------------------

class Augmented(NamedTuple):
    r"""A cost on the augmented state :math:`z = (x, 1)`: :math:`\hat Q, R, \hat S, \hat Q_T`."""

    Q: Tangent
    R: Tangent
    S: Tangent
    Q_terminal: Tangent


def _augment(cost: Cost) -> Augmented:
    def square(M: Tangent, v: Tangent) -> Tangent:
        col = v.reshape(-1, 1)
        return concat([concat([M, col], 1), concat([col.T, Tangent(np.zeros((1, 1)))], 1)], 0)

    return Augmented(square(cost.Q, cost.q), cost.R,
                     concat([cost.S, cost.r.reshape(1, -1)], 0),
                     square(cost.Q_terminal, cost.q_terminal))


def _stage(A: Tangent, BL: Tangent, BF: list[Tangent], followers: list[Augmented],
           V: list[Tangent], leader: Augmented | None, VL: Tangent | None,
           KL: Tangent | None) -> tuple[Tangent, list[Tangent], list[Tangent], list[Tangent]]:
    """One stage: the leader's gain (given ``KL`` or planned), the followers' K, U; new values.

    Returns ``(K_L, K_F list, U list, the closed loop)`` packed as ``(KL, KF, U, [Pi])``.
    """
    H = concat([concat([(fj.R if i == j else Tangent(np.zeros((Bj.shape[1], Bi.shape[1]))))
                        + Bj.T @ V[j] @ Bi for i, Bi in enumerate(BF)], 1)
                for j, (fj, Bj) in enumerate(zip(followers, BF))], 0)
    _require_nonsingular(H.val, "a stage of the followers' feedback Nash response")
    BtV = concat([Bj.T @ V[j] for j, Bj in enumerate(BF)], 0)
    KD = solve(H, concat([BtV, concat([fj.S.T for fj in followers], 0)], 1))
    size = A.shape[0]
    KF_all, D_all = KD[:, :size], KD[:, size:]
    B_F = concat(BF, 1)
    E = Tangent(np.eye(size)) - B_F @ KF_all
    if KL is None:
        assert leader is not None and VL is not None
        Bt = E @ BL
        M = leader.R + Bt.T @ VL @ Bt
        _require_nonsingular(M.val, "a stage of the leader's feedback problem")
        KL = solve(M, leader.S.T + Bt.T @ VL @ (E @ A - B_F @ D_all))
    Acl = A - BL @ KL
    Pi = E @ Acl - B_F @ D_all
    sizes = np.cumsum([0] + [B.shape[1] for B in BF])
    KF = [KF_all[int(a):int(b)] for a, b in zip(sizes, sizes[1:])]
    U = [KF[j] @ Acl + D_all[int(a):int(b)] for j, (a, b) in enumerate(zip(sizes, sizes[1:]))]
    return KL, KF, U, [Pi]


def _value(cost: Augmented, K: Tangent, Pi: Tangent, V: Tangent) -> Tangent:
    return (cost.Q + K.T @ cost.R @ K - cost.S @ K - K.T @ cost.S.T + Pi.T @ V @ Pi).sym()


def _sweep(A: Tangent, BL: Tangent, BF: list[Tangent], followers: list[Augmented], T: int,
           leader: Augmented | None = None, KL_given: list[Tangent] | None = None
           ) -> tuple[list[Tangent], list[list[Tangent]], list[list[Tangent]], list[Tangent]]:
    """The backward recursion: planned (``leader``) or against announced gains (``KL_given``)."""
    V = [f.Q_terminal for f in followers]
    VL = None if leader is None else leader.Q_terminal
    KLs: list[Any] = [None] * T
    KFs: list[Any] = [None] * T
    Us: list[Any] = [None] * T
    Pis: list[Any] = [None] * T
    for t in range(T - 1, -1, -1):
        KL, KF, U, (Pi,) = _stage(A, BL, BF, followers, V, leader, VL,
                                  None if KL_given is None else KL_given[t])
        if leader is not None and VL is not None:
            VL = _value(leader, KL, Pi, VL)
        V = [_value(f, Uj, Pi, Vj) for f, Uj, Vj in zip(followers, U, V)]
        KLs[t], KFs[t], Us[t], Pis[t] = KL, KF, U, Pi
    return KLs, KFs, Us, Pis


def feedback(data: Data) -> dict[str, Any]:
    """The realized feedback play as tangents, with the gains ``K_leader``, ``K_follower``."""
    T, n = data.T, data.A.shape[0]
    zero_col, zero_row = Tangent(np.zeros((n, 1))), Tangent(np.zeros((1, n)))
    A = concat([concat([data.A, zero_col], 1), concat([zero_row, Tangent(np.ones((1, 1)))], 1)],
               0)

    def tall(B: Tangent) -> Tangent:
        return concat([B, Tangent(np.zeros((1, B.shape[1])))], 0)

    BL, BF = tall(data.B_leader), [tall(B) for B in data.B_followers]
    leader = _augment(data.leader)
    KL, _, _, _ = _sweep(A, BL, BF, [_augment(b) for b in data.beliefs], T, leader)
    _, KF, U, Pi = _sweep(A, BL, BF, [_augment(f) for f in data.truths], T, KL_given=KL)
    z = [concat([data.x0.reshape(-1, 1), Tangent(np.ones((1, 1)))], 0)]
    for t in range(T):
        z.append(Pi[t] @ z[-1])
    x = stack([zt[:n, 0] for zt in z])
    u_L = stack([-(KL[t] @ z[t])[:, 0] for t in range(T)])
    us = [stack([-(U[t][j] @ z[t])[:, 0] for t in range(T)]) for j in range(len(BF))]
    return {"x": x, "u_leader": u_L, "u_follower": us,
            "leader_cost": cost(data.leader, x, u_L),
            "follower_cost": [cost(f, x, u) for f, u in zip(data.truths, us)],
            "K_leader": stack([K[:, :n] for K in KL]),
            "K_follower": [stack([KF[t][j][:, :n] for t in range(T)]) for j in range(len(BF))]}


def differentiate(result: Any, wrt: list[str]) -> tuple[dict[str, Any], dict[str, slice]]:
    """The realized play of ``result`` recomputed as tangents along ``wrt``, checked."""
    problem = result.problem
    data, where = seed(problem.game, problem.x0, problem.belief, wrt)
    play = open_loop(data) if problem.info == "open_loop" else feedback(data)
    check_agreement(result, play, "equilibrium recomputed for its derivatives",
                    "the conditions are too ill-conditioned to differentiate here (backend lq)")
    return play, where

