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

Feedback.  The affine FSE recursion of :mod:`stackopt.lq.affine` (the
feedback Stackelberg recursion of :mod:`stackopt.lq.fse` with linear and
cross terms), on tangents, is the one of the iterated LQ's derivatives
(:func:`~stackopt.sensitivity.fse.fse_tangent`), here around the zero play:
an LQ game is its own quadratic model there, each cost's Hessian
:math:`2[[Q, S], [S^\top, R]]` and gradient :math:`2(q, r)` in
:math:`z_t = (x_t, u^L_t, u^F_t)`, the dynamics' Jacobian :math:`[A, B^L, B^F]`
and no defect, so the recursion's deviations are the play.  The leader's
policies :math:`u^L_t = k^L_t - K^L_t x_t` are planned against the beliefs;
the TRUE followers' response to them is the same recursion with those
policies given; the play is rolled out from :math:`x_0`.  O(T) per direction.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from ..games.lqgame import LQGame
from .fse import StageData, fse_tangent
from .parameters import COST_FIELDS, SYMMETRIC, belief_given, beliefs, lq_parameters, role
from .stagewise import cost, open_loop
from .tangent import Tangent, check_agreement, concat, seeded, stack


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


#: A stage system of a larger condition number is refused (the closed forms' own
#: limit: long unstable horizons keep well-posed stages well below it).
CONDITION = 1e14



# --------------------------------------------------------------------------
# Feedback: the affine FSE recursion around the zero play
# --------------------------------------------------------------------------

def _cost_model(c: Cost, n: int, sizes: list[int], own: int, T: int
                ) -> tuple[list[StageData], StageData]:
    r"""A cost's stage and terminal models in :math:`z = (x, u^L, u^F_1, \ldots)`.

    ``sizes`` are the controls' sizes in that order, ``own`` the player's
    among them; the stage cost
    :math:`x^\top Q x + u^\top R u + 2 x^\top S u + 2 q^\top x + 2 r^\top u`
    has Hessian :math:`2[[Q, S], [S^\top, R]]` on (x, its own u), gradient
    :math:`2(q, r)` and value 0 at 0.
    """
    dims = [n, *sizes]
    mine = own + 1

    def block(i: int, j: int) -> Any:
        if (i, j) == (0, 0):
            return 2.0 * c.Q
        if (i, j) == (0, mine):
            return 2.0 * c.S
        if (i, j) == (mine, 0):
            return 2.0 * c.S.T
        if i == j == mine:
            return 2.0 * c.R
        return Tangent(np.zeros((dims[i], dims[j])))

    H = concat([concat([block(i, j) for j in range(len(dims))], 1) for i in range(len(dims))], 0)
    g = concat([2.0 * c.q if i == 0 else 2.0 * c.r if i == mine else Tangent(np.zeros(d))
                for i, d in enumerate(dims)], 0)
    zero = Tangent(np.zeros(()))
    return [StageData(g, H, zero)] * T, StageData(2.0 * c.q_terminal, 2.0 * c.Q_terminal, zero)


def feedback(data: Data) -> dict[str, Any]:
    r"""The realized feedback play as tangents, with the gains ``K_leader``, ``K_follower``.

    The affine FSE of :func:`~stackopt.sensitivity.fse.fse_tangent` around
    the zero play (its deviations are the play): the leader's policies
    against the beliefs, then the TRUE followers' response to them, rolled
    out from :math:`x_0`.
    """
    T, n = data.T, data.A.shape[0]
    mL = data.B_leader.shape[1]
    sizes = [B.shape[1] for B in data.B_followers]
    cuts = [int(c) for c in np.cumsum([0, *sizes])]
    zero = [Tangent(np.zeros(n))] * T  # the play's states and the dynamics there
    dyn = [StageData(concat([data.A, data.B_leader, *data.B_followers], 1), zero[0],
                     zero[0])] * T
    every = [mL, *sizes]

    def models(costs: list[Cost]) -> list[tuple[list[StageData], StageData]]:
        return [_cost_model(c, n, every, j + 1, T) for j, c in enumerate(costs)]

    plan = fse_tangent(dyn, zero, _cost_model(data.leader, n, every, 0, T),
                       models(data.beliefs), cuts, n, mL, condition=CONDITION, backend="lq")
    resp = fse_tangent(dyn, zero, None, models(data.truths), cuts, n, mL,
                       given=(plan.K_leader, plan.k_leader), condition=CONDITION,
                       backend="lq")
    AB = concat([data.A, data.B_leader], 1)
    BF = concat(data.B_followers, 1)
    x, uL, uF = [data.x0.reshape(-1, 1)], [], []  # columns
    for t in range(T):
        u = plan.k_leader[t].reshape(-1, 1) - plan.K_leader[t] @ x[t]
        w = concat([x[t], u], 0)
        v = (resp.k_follower[t].reshape(-1, 1)
             - (resp.K_follower[t] @ AB + resp.D_follower[t]) @ w)
        uL.append(u[:, 0])
        uF.append(v[:, 0])
        x.append(data.A @ x[t] + data.B_leader @ u + BF @ v)
    X, UL, UF = stack([xt[:, 0] for xt in x]), stack(uL), stack(uF)
    us = [UF[:, a:b] for a, b in zip(cuts, cuts[1:])]
    return {"x": X, "u_leader": UL, "u_follower": us,
            "leader_cost": cost(data.leader, X, UL),
            "follower_cost": [cost(f, X, u) for f, u in zip(data.truths, us)],
            "K_leader": stack(plan.K_leader),
            "K_follower": [stack([K[a:b] for K in resp.K_follower])
                           for a, b in zip(cuts, cuts[1:])]}


def differentiate(result: Any, wrt: list[str]) -> tuple[dict[str, Any], dict[str, slice]]:
    """The realized play of ``result`` recomputed as tangents along ``wrt``, checked."""
    problem = result.problem
    data, where = seed(problem.game, problem.x0, problem.belief, wrt)
    play = open_loop(data) if problem.info == "open_loop" else feedback(data)
    check_agreement(result, play, "equilibrium recomputed for its derivatives",
                    "the conditions are too ill-conditioned to differentiate here (backend lq)")
    return play, where

