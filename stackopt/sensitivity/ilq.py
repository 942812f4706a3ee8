r"""Exact derivatives of the ilq backend's feedback equilibria (the iterated-LQ fixed point).

A result of backend ``ilq`` is graded on two fixed points of the iterated
LQ approximation (:mod:`stackopt.backends.ilq.iteration`,
:mod:`stackopt.pipeline.realize_feedback`), and this module differentiates
both by the implicit function theorem.  Around a trajectory
:math:`\tau = (x_{1:T}, u^L, u^F)` from :math:`x_0` the game is approximated
stage by stage: the dynamics linearized (:math:`A_t, B^L_t, B^F_t` the
Jacobians of :math:`f_t` at :math:`\tau_t`, the defect
:math:`c_t = f_t(\tau_t) - x_{t+1}`) and every player's cost quadratized
(:math:`H^i_t, g^i_t` the Hessian and gradient of :math:`\ell^i_t` in
:math:`z_t = (x_t, u^L_t, u^F_t)`, :math:`H^i_T, g^i_T` of the terminal
cost).  The affine FSE of that LQ game (:func:`stackopt.lq.affine.fse_affine`,
the recursion written out in its module docstring and repeated here on
:class:`~stackopt.sensitivity.tangent.Tangent` arrays) gives feedforward
terms :math:`k^L_t(\tau, \theta), k^F_t(\tau, \theta)` and gains
:math:`K^L_t, K^F_t`.

* The anticipated play :math:`\tau^a` (the leader's plan against its
  BELIEF, with the believed followers' models) solves

  .. math:: G^a(\tau^a, \theta) = \big(c_t,\ k^L_t,\ k^F_t\big)_{t=0..T-1} = 0:

  a rollout of the dynamics whose own LQ equilibrium has no feedforward
  (the iteration's fixed-point measure is zero).
* The announced policy is :math:`u^L = \bar k^L_t - K^L_t x` with
  :math:`K^L_t = K^L_t(\tau^a, \theta)` and
  :math:`\bar k^L_t = u^{L,a}_t + K^L_t x^a_t`
  (:func:`~stackopt.backends.ilq.iteration.policies_at`).  The realized play
  :math:`\tau^r` (the TRUE followers' feedback response to it) solves

  .. math::

      G^r(\tau^r, \tau^a, \theta) = \big(c_t,\ \kappa_t,\ k^F_t\big) = 0, \qquad
      \kappa_t = \bar k^L_t - K^L_t x^r_t - u^{L,r}_t,

  with :math:`k^F_t` the feedforward of the TRUE followers' LQ response to
  the given leader policy (in deviations: gain :math:`K^L_t`, offset
  :math:`\kappa_t`) around :math:`\tau^r`.

Together :math:`G(w, \theta) = 0`, :math:`w = (\tau^a, \tau^r)`, square; its
Jacobians :math:`G_w, G_\theta` are carried exactly by forward mode through
the recursion (every direction of :math:`w` and :math:`\theta` seeded at
once), the stage data's own derivatives (the dynamics' second derivatives,
the costs' third) from CasADi functions of the models traced on the
parameter symbols (:func:`stackopt.sensitivity.casadi.traced`; a
ConvexGame's matrices, when differentiated, as symbols of its dynamics:
:func:`stackopt.sensitivity.casadi.linear_dynamics`), and
:math:`\partial w / \partial \theta = -G_w^{-1} G_\theta`.  The outputs
(realized states and controls, TRUE costs of the realized play, the leader's
gains :math:`K^L(\tau^a)` and the TRUE followers' :math:`K^F(\tau^r)`) move by
their chain rule.  Without a belief the truth and the leader's model move
together (``"follower.<name>"``; ``"belief.<name>"`` the model alone), as in
:mod:`stackopt.sensitivity.casadi`.

Constraints.  The iteration enters each player's constraints (input
bounds, affine and convex stage rows, :math:`r^i_t(x_t, u^i_t) \le 0` and
equalities) into its cost as an augmented Lagrangian at a finite penalty
:math:`\rho`, whose fixed point's gains are :math:`O(1/\rho)` from those of
its limit; its multipliers move with :math:`\theta`.  The equilibrium
differentiated here is that limit: at every stage each player's strictly
active rows (those of the result's play within :data:`ACTIVE_GAP` of their
bounds; equalities always) are exact equalities of its stage problem,
linearized, :math:`C^i_t \delta z_t + r^i_t = 0`, with their multipliers
:math:`\mu^i_t` unknowns, and the inactive rows dropped.  Each cost's model
is its Lagrangian's, :math:`\ell^i_t + \mu^{i\top}_t r^i_t` (gradient and
Hessian in :math:`z_t`, the rows' curvature included); the followers' stage
Nash is the KKT system of their constrained stage problems, and the
leader's stage problem anticipates that constrained response under its own
rows (:func:`fse_tangent`).  The multiplier steps' feedforwards
:math:`k^\mu_t` join :math:`G`:

.. math::

    G^a = (c_t,\ k^L_t,\ k^F_t,\ k^{\mu}_t) = 0, \qquad
    G^r = (c_t,\ \kappa_t,\ k^F_t,\ k^{\mu,F}_t) = 0,

the unknowns :math:`w` the plays and the active rows' multipliers (the
planners' rows, the leader's and the believed followers', in the
anticipated play; the TRUE followers' in the realized one; the leader's
rows are not enforced there, its policy being given).  As
:math:`\rho \to \infty` the iteration's fixed point tends to this one (the
gap of the result's gains falls as :math:`1/\rho`: 4e-6 at
:math:`\rho = 10^8`, 4e-9 at :math:`10^{11}` on a test game), so the result
must agree with it to :data:`~stackopt.sensitivity.tangent.AGREEMENT` like
any polished point; a result solved at a small final penalty is refused,
the message naming the backend's ``penalty`` option with
:data:`~stackopt.backends.ilq.derivatives.SENSITIVITY_PENALTY`, whose final
penalty is at least 1e9.
The derivative does not exist where a held row's multiplier vanishes (a
weakly active row, :data:`WEAK`), and the active set is ambiguous where a
held row's multiplier is negative or a dropped row is violated at the
polished point: refused, naming the player, the row and the stage.

The point.  The result holds its fixed points to its tolerance; they are
polished by Newton's method on :math:`G` (the same Jacobian) and must agree
with the result to :data:`~stackopt.sensitivity.tangent.AGREEMENT` (relative),
else no derivative is returned.

Refusals (GameError naming the cause): a weakly active row or an
ambiguous active set (above), a singular :math:`G_w` (reciprocal condition
below 1 / :data:`~stackopt.sensitivity.fse.MAX_CONDITION`: a fixed point that is
not locally unique),
a singular stage system (the followers' stage Nash or the leader's stage
problem, their KKT systems with active rows) and a polished point away from
the result.

Cost.  Every stage's feedforward depends on the data of all later stages, so
:math:`G_w` is dense: the recursion carries :math:`2T(n + m_L + m_F)` directions
(and one per active row)
(the anticipated block half of them), O(T^2) in all, and one dense solve.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..backends.ilq.derivatives import SENSITIVITY_PENALTY
from ..exceptions import GameError
from ..games.convex import ConvexGame
from ..games.nonlinear import NonlinearGame, to_nonlinear
from ..games.parametric import Bound
from ..lq.algebra import factor_with_rcond
from .casadi import Parameters, belief_values, linear_dynamics, moves_matrices, traced
from .fse import MAX_CONDITION, ActiveRows, Recursion, StageData, fse_tangent
from .ilq_stages import (
    Layout,
    ModelFunctions,
    RowFunctions,
    Rows,
    constraint_functions,
    dynamics_functions,
)
from .parameters import belief_given, general_parameters, role
from .tangent import Tangent, check_agreement, concat, stack

FloatArray = NDArray[np.float64]

#: Newton steps polishing the result's fixed points before differentiating.
NEWTON_STEPS = 8


def _schedule(penalty: tuple[float, float, float]) -> str:
    """A penalty schedule as a user writes it: ``(1e9, 10, 1e12)``."""
    return "(" + ", ".join(f"{v:g}".replace("e+0", "e").replace("e+", "e") for v in penalty) + ")"


# --------------------------------------------------------------------------
# Tangent helpers
# --------------------------------------------------------------------------

def pad(v: Tangent, p: int) -> Tangent:
    """``v`` with zero derivatives along the directions after its own, up to p."""
    if v.dot is None or v.dot.shape[0] == p:
        return v
    extra = np.zeros((p - v.dot.shape[0],) + v.shape)
    return Tangent(v.val, np.concatenate([v.dot, extra], axis=0))



# --------------------------------------------------------------------------
# The fixed points and their derivatives
# --------------------------------------------------------------------------

#: A player: its key among the multipliers (``"leader"``, ``("belief", j)``,
#: ``("follower", j)``), its name, its cost's functions, its constraint rows (None
#: without constraints) and their functions.
Player = tuple[Any, str, ModelFunctions, Rows | None, RowFunctions | None]

#: An inequality row within this of its bound in the result's play (relative to
#: :math:`\max(1, |x|, |u|)`) is held as an equality; the others are dropped.
ACTIVE_GAP = 1e-6
#: A held inequality row whose multiplier is below this (relative to the largest
#: multiplier, floor 1) is weakly active: no derivative.
WEAK = 1e-6


def _starting_multipliers(mults: dict[str, Any], players: list[Player],
                          values: dict[Any, FloatArray]) -> dict[Any, FloatArray]:
    """The augmented Lagrangian's multiplier estimates per player (rows, T), where it has some.

    ``mults``: the iteration's state by role (the followers' rows stacked in
    follower order, inequalities and equalities apart); ``values``: each
    constrained player's rows at the play.
    """
    out: dict[Any, FloatArray] = {}
    followers = [(key, rows) for key, _, _, rows, _ in players
                 if key != "leader" and rows is not None]
    if "leader" in values and mults.get("leader") is not None:
        rows = players[0][3]
        assert rows is not None
        m, g = mults["leader"], values["leader"]
        out["leader"] = np.vstack([m.estimate(g[:rows.inequalities]), m.nu])
    if followers and mults.get("follower") is not None:
        m = mults["follower"]
        lam = m.estimate(np.vstack([values[key][:rows.inequalities] for key, rows in followers]))
        p = q = 0
        for key, rows in followers:
            a, b = rows.inequalities, rows.count - rows.inequalities
            out[key] = np.vstack([lam[p:p + a], m.nu[q:q + b]])
            p, q = p + a, q + b
    return out


class FixedPoints:
    """The two fixed points of an ilq result (module docstring), polished and differentiated."""

    def __init__(self, result: Any, wrt: list[str]) -> None:
        import casadi as ca

        problem = result.problem
        game = problem.game
        if problem.info != "feedback" or not isinstance(game, (ConvexGame, NonlinearGame)):
            raise GameError("sensitivity of backend 'ilq' differentiates feedback results of a "
                            "ConvexGame or a NonlinearGame")
        nl = to_nonlinear(game)
        self.result, self.game = result, nl
        values = general_parameters(game, problem.x0, problem.belief)
        self.params = params = Parameters(ca, values, wrt)
        k = game.n_followers if game.has_follower_sequence else None
        belief = problem.belief
        planned = list(game.check_beliefs(belief))
        given = [belief_given(game, belief, j) for j in range(len(planned))]
        theta = params.theta
        leader = traced(nl.leader, params.of("leader", nl.leader.parameters))
        truths = [traced(f, params.of(role("follower", j, k), f.parameters))
                  for j, f in enumerate(nl.followers)]
        models = [traced(b, params.of(role("belief", j, k), b.parameters) if given[j]
                         else belief_values(params, j, k, b))
                  for j, b in enumerate(planned)]
        dynamics = nl.dynamics
        if moves_matrices(game, wrt):  # the ConvexGame's matrices as symbols where named
            dynamics = linear_dynamics(game, params)
        elif isinstance(dynamics, Bound):
            dynamics = Bound(dynamics.raw, params.of("dynamics", nl.parameters))
        self.cuts = [int(c) for c in np.cumsum((0, *nl.m_followers))]
        owns = [slice(a, b) for a, b in zip(self.cuts[:-1], self.cuts[1:])] \
            if game.has_follower_sequence else [None]
        self.dyn = dynamics_functions(ca, nl, dynamics, theta)

        def player(key: Any, model: Any, who: str, own: slice | None, m: int) -> Player:
            rows = Rows(ca, model, who, nl.n, m, key == "leader", own) \
                if model.has_constraints else None
            return (key, who, ModelFunctions(ca, nl, model, who, own, theta, rows), rows,
                    None if rows is None else constraint_functions(ca, nl, rows, theta))

        self.leader = player("leader", leader, "leader", None, nl.m_leader)
        # without a belief of its own the leader plans with the truth: named as the follower
        self.beliefs = [player(("belief", j), m, role("belief" if given[j] else "follower", j, k),
                               own, nl.m_followers[j])
                        for j, (m, own) in enumerate(zip(models, owns))]
        self.truths = [player(("follower", j), m, role("follower", j, k), own,
                              nl.m_followers[j])
                       for j, (m, own) in enumerate(zip(truths, owns))]
        self.x0 = np.asarray(values["x0"], dtype=float)
        self.constrained = any(p[3] is not None for p in (self.leader, *self.beliefs,
                                                          *self.truths))
        self.layout = Layout(nl, params)
        self.mu: list[dict[Any, FloatArray]] = [{}, {}]
        if self.constrained:
            self._active_set()

    # -- the active set ----------------------------------------------------------------

    def _blocks(self) -> tuple[list[Player], list[Player]]:
        """The players whose rows hold in each block: the planners', the TRUE followers'."""
        return [self.leader, *self.beliefs], list(self.truths)

    def _active_set(self) -> None:
        r"""The rows held as equalities, and their multipliers to start Newton's method from.

        Equalities always; an inequality when the result's play has it within
        :data:`ACTIVE_GAP` of its bound (relative to :math:`\max(1, |x|, |u|)`).
        The starting multipliers: the augmented Lagrangian's own estimates
        (``result.stats.extra["multipliers"]``, the TRUE followers' in their
        response's report), zero where there are none.
        """
        res = self.result
        extra = res.stats.extra
        plays = self.plays(self.start())
        planned = extra.get("multipliers") or {}
        response = (extra.get("follower_response") or {}).get("multipliers") or planned
        masks: tuple[dict[Any, NDArray[np.bool_]], ...] = ({}, {})
        for which, (players, mults) in enumerate(zip(self._blocks(), (planned, response))):
            X, UL, UF = plays[which]
            z = np.hstack([X[:-1], UL, UF])
            scale = max(1.0, float(np.max(np.abs(z), initial=0.0)),
                        float(np.max(np.abs(X), initial=0.0)))
            values = {key: fns.values(z, self.params.theta_value)
                      for key, _, _, _, fns in players if fns is not None}
            start = _starting_multipliers(mults, players, values)
            for key, _, _, rows, _ in players:
                if rows is None:
                    continue
                g = values[key]
                mask = np.ones(g.shape, dtype=bool)
                mask[:rows.inequalities] = g[:rows.inequalities] >= -ACTIVE_GAP * scale
                masks[which][key] = mask
                self.mu[which][key] = np.where(mask, start.get(key, np.zeros(g.shape)), 0.0)
        self.layout = Layout(self.game, self.params, masks)

    def plays(self, w: FloatArray) -> list[tuple[FloatArray, FloatArray, FloatArray]]:
        """Each block's play ``(X (T+1, n), UL, UF)`` in the unknowns ``w``."""
        lay = self.layout
        n, mL, mF, T = lay.n, lay.mL, lay.mF, lay.T
        out = []
        for which in (0, 1):
            v = w[lay.offset(which) - lay.ntheta:][:lay.play]
            out.append((np.vstack([self.x0.reshape(1, n), v[:T * n].reshape(T, n)]),
                        v[T * n:T * (n + mL)].reshape(T, mL), v[T * (n + mL):].reshape(T, mF)))
        return out

    def multipliers(self, w: FloatArray, which: int) -> dict[Any, FloatArray]:
        """The multipliers (rows, T) of each constrained player of a block (0: inactive rows)."""
        lay = self.layout
        out = {}
        for key, where in lay.multipliers[which].items():
            rel = lay.multiplier(which, key) - lay.ntheta
            out[key] = np.where(where >= 0, w[np.maximum(rel, 0)], 0.0)
        return out

    def check_active_set(self, w: FloatArray) -> None:
        """Refuse a weakly active row, a held row pulling the wrong way, a dropped row violated.

        Raises
        ------
        GameError
            Naming the player, the row and the stage.
        """
        held = [self.multipliers(w, which) for which in (0, 1)]
        size = max([1.0] + [float(np.max(np.abs(m), initial=0.0)) for h in held
                            for m in h.values()])
        plays = self.plays(w)
        for which, players in enumerate(self._blocks()):
            X, UL, UF = plays[which]
            z = np.hstack([X[:-1], UL, UF])
            scale = max(1.0, float(np.max(np.abs(z), initial=0.0)))
            for key, who, _, rows, fns in players:
                if rows is None or fns is None:
                    continue
                g = fns.values(z, self.params.theta_value)
                mask = self.layout.multipliers[which][key] >= 0
                mu = held[which][key]
                play = "anticipated" if which == 0 else "realized"
                for r, t in zip(*np.nonzero(mask[:rows.inequalities])):
                    where = f"{who}'s {rows.labels[r]} at t = {t} (the {play} play)"
                    if abs(mu[r, t]) <= WEAK * size:
                        raise GameError(f"sensitivity: {where} is weakly active (at its bound, "
                                        f"multiplier {mu[r, t]:.2g}): the equilibrium is not "
                                        "differentiable there, no derivative (backend ilq)")
                    if mu[r, t] < 0:
                        raise GameError(f"sensitivity: {where} is at its bound, but held there "
                                        f"its multiplier is negative ({mu[r, t]:.2g}): weakly "
                                        "active or an ambiguous active set (the equilibrium on "
                                        "a kink of a response), no derivative (backend ilq)")
                free = ~mask[:rows.inequalities]
                if np.any(g[:rows.inequalities][free] >= 0):
                    r, t = np.argwhere(free & (g[:rows.inequalities] >= 0))[0]
                    raise GameError(f"sensitivity: {who}'s {rows.labels[r]} at t = {t} (the "
                                    f"{play} play) is off its bound in the result but not "
                                    f"at the polished point (value {g[r, t]:.2g}, scale "
                                    f"{scale:.2g}): the active set is ambiguous, no "
                                    "derivative (backend ilq)")

    # -- the residual and its Jacobian ----------------------------------------------

    def _seeded(self, w: FloatArray) -> tuple[list[Tangent], list[Tangent]]:
        """Each block's play as seeded tangents: (x_0..x_T, u^L, u^F) per block."""
        lay = self.layout
        n, mL, mF, T = lay.n, lay.mL, lay.mF, lay.T
        out = []
        for which in (0, 1):
            o = lay.offset(which)
            v = w[o - lay.ntheta:][:lay.play]
            p = lay.directions(which)
            dot = np.zeros((p, lay.play))
            dot[o + np.arange(lay.play), np.arange(lay.play)] = 1.0
            x0dot = np.zeros((p, n))
            keep = lay.x0 >= 0
            x0dot[lay.x0[keep], np.arange(n)[keep]] = 1.0
            X = concat([Tangent(self.x0.reshape(1, n), x0dot.reshape(p, 1, n)),
                        Tangent(v[:T * n].reshape(T, n),
                                dot[:, :T * n].reshape(p, T, n))], 0)
            UL = Tangent(v[T * n:T * (n + mL)].reshape(T, mL),
                         dot[:, T * n:T * (n + mL)].reshape(p, T, mL))
            UF = Tangent(v[T * (n + mL):].reshape(T, mF),
                         dot[:, T * (n + mL):].reshape(p, T, mF))
            out.append([X, UL, UF])
        return out[0], out[1]

    def _data(self, X: Tangent, UL: Tangent, UF: Tangent, which: int, players: list[Player],
              mu: dict[Any, FloatArray]) -> tuple[list[StageData], list[Any], list[Any]]:
        """The dynamics', the players' cost models and their active rows around a play.

        The rows per player and stage (:data:`ActiveRows`); a player's multipliers
        and rows enter only in the block where it holds them (``mu``).
        """
        z = np.hstack([X.val[:-1], UL.val, UF.val])
        theta = self.params.theta_value
        lay = self.layout
        dyn = self.dyn.at(z, theta, lay, which)
        costs: list[Any] = []
        active: list[list[ActiveRows]] = []
        for key, _, fns, _, rows in players:
            held = key in mu
            costs.append(fns.at(z, X.val[-1], theta, lay, which,
                                mu[key] if held else None,
                                lay.multiplier(which, key) if held else None))
            if not held or rows is None:
                active.append([None] * lay.T)
                continue
            mask = lay.multipliers[which][key] >= 0
            lin = rows.at(z, theta, lay, which)
            active.append([(lin[t].first[mask[:, t]], lin[t].value[mask[:, t]])
                           if np.any(mask[:, t]) else None for t in range(lay.T)])
        return dyn, costs, active

    def residual(self, w: FloatArray) -> tuple[Tangent, dict[str, Any]]:
        r""":math:`G(w, \theta)` as one tangent (all directions), and the play's pieces."""
        lay = self.layout
        n, mL, T = lay.n, lay.mL, lay.T
        (Xa, ULa, UFa), (Xr, ULr, UFr) = self._seeded(w)
        planners, truths = self._blocks()
        leader_only = [self.leader]
        dyn_a, (lead_a, *fol_a), (rows_La, *rows_Fa) = self._data(
            Xa, ULa, UFa, 0, planners, self.multipliers(w, 0))
        nexts_a = [Xa[t + 1] for t in range(T)]
        plan = fse_tangent(dyn_a, nexts_a, lead_a, fol_a, self.cuts, n, mL,
                           leader_rows=rows_La, follower_rows=rows_Fa)
        p = lay.p
        plan = Recursion(*([pad(q, p) for q in field] for field in
                           (plan.K_leader, plan.k_leader, plan.K_follower, plan.k_follower,
                            plan.k_multiplier)))
        Xa, ULa = pad(Xa, p), pad(ULa, p)
        # the announced policy u = kbar - K x, kbar = u^a + K x^a; in deviations around
        # the realized play its offset is kappa = kbar - K x^r - u^r
        kappa = [(ULa[t] - ULr[t]).reshape(-1, 1)
                 + plan.K_leader[t] @ (Xa[t] - Xr[t]).reshape(-1, 1) for t in range(T)]
        dyn_r, (lead_r, *fol_r), (_, *rows_Fr) = self._data(
            Xr, ULr, UFr, 1, leader_only + truths, self.multipliers(w, 1))
        nexts_r = [Xr[t + 1] for t in range(T)]
        resp = fse_tangent(dyn_r, nexts_r, None, fol_r, self.cuts, n, mL,
                           given=(plan.K_leader, kappa), follower_rows=rows_Fr)
        parts = [pad(dyn_a[t].value - nexts_a[t], p) for t in range(T)] + plan.k_leader \
            + plan.k_follower + plan.k_multiplier \
            + [dyn_r[t].value - nexts_r[t] for t in range(T)] + kappa \
            + resp.k_follower + resp.k_multiplier
        G = concat([q.reshape(-1) for q in parts], 0)
        play = {"X": Xr, "UL": ULr, "UF": UFr, "plan": plan, "response": resp,
                "costs": (lead_r, fol_r)}
        return G, play

    def _jacobians(self, G: Tangent) -> tuple[FloatArray, FloatArray, FloatArray]:
        assert G.dot is not None
        J = G.dot.T
        nt = self.layout.ntheta
        return G.val, J[:, nt:], J[:, :nt]

    # -- the point ---------------------------------------------------------------------

    def initial(self) -> FloatArray:
        """The unknowns w at the result: its two plays, each with its starting multipliers."""
        plays = np.split(self.start(), 2)
        lay = self.layout
        w = np.zeros(lay.p - lay.ntheta)
        for which in (0, 1):
            o = lay.offset(which) - lay.ntheta
            w[o:o + lay.play] = plays[which]
            for key, where in lay.multipliers[which].items():
                held = where >= 0
                w[o + where[held]] = self.mu[which][key][held]
        return w

    def start(self) -> FloatArray:
        """The result's two plays, anticipated then realized (no multipliers)."""
        res = self.result
        T = self.layout.T
        anticipated = res.stats.extra.get("anticipated")
        us = res.u_follower if isinstance(res.u_follower, list) else [res.u_follower]
        uF = np.hstack([np.asarray(u, dtype=float).reshape(T, -1) for u in us])
        real = np.concatenate([np.asarray(res.x, dtype=float)[1:].ravel(),
                               np.asarray(res.u_leader, dtype=float).ravel(), uF.ravel()])
        if anticipated is None:
            raise GameError("sensitivity: the ilq result holds no anticipated play "
                            "(result.stats.extra['anticipated']); differentiate a result "
                            "returned by stackopt.solve")
        ant = np.concatenate([np.asarray(anticipated["x"], dtype=float)[1:].ravel(),
                              np.asarray(anticipated["u_leader"], dtype=float).ravel(),
                              np.asarray(anticipated["u_follower"], dtype=float).ravel()])
        return np.concatenate([ant, real])

    def polish(self) -> tuple[FloatArray, Tangent, dict[str, Any]]:
        """Newton's method on G from the result's point; the point, G and the play there."""
        w = self.initial()
        scale = 1.0 + float(np.max(np.abs(w), initial=0.0))
        G, play = self.residual(w)
        for _ in range(NEWTON_STEPS):
            f, Jw, _ = self._jacobians(G)
            if float(np.max(np.abs(f), initial=0.0)) <= 1e-14 * scale:
                break
            lu = factor_with_rcond(Jw, equilibrate=True)
            if not lu.rcond > 0.0:
                break
            step = lu.solve(f.reshape(-1, 1)).ravel()
            w = w - step
            G, play = self.residual(w)
            if float(np.max(np.abs(step), initial=0.0)) <= 1e-15 * scale:
                break
        return w, G, play

    # -- the derivative ----------------------------------------------------------------

    def differentiate(self) -> dict[str, Any]:
        """The realized play's outputs and their derivatives along ``wrt`` (tangents)."""
        w, G, play = self.polish()
        f, Jw, Jt = self._jacobians(G)
        scale = 1.0 + float(np.max(np.abs(w), initial=0.0))
        if not float(np.max(np.abs(f), initial=0.0)) <= 1e-8 * scale:
            raise GameError(f"sensitivity: the ilq fixed-point conditions do not hold at the "
                            f"result (residual {np.max(np.abs(f)):.2g} after Newton steps): no "
                            "derivative")
        if self.constrained:
            self.check_active_set(w)
        # the rows equilibrated (each equation in its own units), the 1-norm estimate
        lu = factor_with_rcond(Jw, equilibrate=True)
        if not lu.rcond * MAX_CONDITION >= 1.0:
            raise GameError(f"sensitivity: the ilq fixed point's Jacobian is singular "
                            f"(reciprocal condition {lu.rcond:.2g}): the fixed point is not "
                            "locally unique, no derivative")
        dw = np.asarray(-lu.solve(Jt), dtype=float) if Jt.size else np.zeros((Jw.shape[0], 0))
        outputs = self._outputs(play)
        why = "no derivative (backend ilq)"
        if self.constrained:
            why += ("; the derivatives of a constrained game are those of the penalty's limit, "
                    f"from which the result's gains are O(1/rho) at its final penalty rho = "
                    f"{self.final_penalty():.0e}: solve with the ilq option "
                    f"penalty={_schedule(SENSITIVITY_PENALTY)} (initial, growth, largest)")
        check_agreement(self.result, outputs, "fixed point polished for its derivatives", why)
        nt = self.layout.ntheta
        out: dict[str, Any] = {}
        for key, value in outputs.items():
            items = value if isinstance(value, list) else [value]
            done = [self._total(v, dw, nt) for v in items]
            out[key] = done if isinstance(value, list) else done[0]
        return out

    def final_penalty(self) -> float:
        """The smallest final penalty of the result's constrained players (plan and response)."""
        extra = self.result.stats.extra
        blocks = (extra.get("multipliers") or {},
                  (extra.get("follower_response") or {}).get("multipliers") or {})
        return min((m.rho for block in blocks for m in block.values()
                    if m.lam.size or m.nu.size), default=float("nan"))

    @staticmethod
    def _total(v: Tangent, dw: FloatArray, nt: int) -> Tangent:
        r"""The total derivative along θ: :math:`o_\theta + o_w\,\partial w/\partial\theta`."""
        if v.dot is None:
            return Tangent(v.val, np.zeros((nt,) + v.shape))
        flat = v.dot.reshape(v.dot.shape[0], -1)
        total = flat[:nt] + dw.T @ flat[nt:]
        return Tangent(v.val, total.reshape((nt,) + v.shape))

    def _outputs(self, play: dict[str, Any]) -> dict[str, Any]:
        """The outputs as tangents in all directions (the result's shapes)."""
        X, UL, UF = play["X"], play["UL"], play["UF"]
        (lead_stages, lead_term), fol = play["costs"]
        T = self.layout.T

        def total(stages: list[StageData], term: StageData) -> Tangent:
            value = term.value
            for st in stages:
                value = value + st.value
            return value

        cuts = self.cuts
        return {"x": X, "u_leader": UL,
                "u_follower": [UF[:, a:b] for a, b in zip(cuts[:-1], cuts[1:])],
                "leader_cost": total(lead_stages, lead_term),
                "follower_cost": [total(st, term) for st, term in fol],
                "K_leader": stack(play["plan"].K_leader),
                "K_follower": [stack([play["response"].K_follower[t][a:b] for t in range(T)])
                               for a, b in zip(cuts[:-1], cuts[1:])]}


def differentiate(result: Any, wrt: list[str]) -> tuple[dict[str, Any], dict[str, slice]]:
    """The realized play of an ilq result and its derivatives along ``wrt`` (tangents)."""
    points = FixedPoints(result, wrt)
    return points.differentiate(), points.params.where()


__all__ = ["ACTIVE_GAP", "NEWTON_STEPS", "WEAK", "FixedPoints", "differentiate", "pad"]
