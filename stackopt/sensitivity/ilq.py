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

The point.  The result holds its fixed points to its tolerance; they are
polished by Newton's method on :math:`G` (the same Jacobian) and must agree
with the result to :data:`~stackopt.sensitivity.tangent.AGREEMENT` (relative),
else no derivative is returned.

Refusals (GameError naming the cause): a game with constraints (the
iteration's augmented Lagrangian with smoothed multipliers is not a
differentiable KKT system: constrained ilq games are not differentiated),
a singular :math:`G_w` (reciprocal condition below 1 / :data:`MAX_CONDITION`:
a fixed point that is not locally unique), a singular stage system (the
followers' stage Nash or the leader's stage problem) and a polished point
away from the result.

Cost.  Every stage's feedforward depends on the data of all later stages, so
:math:`G_w` is dense: the recursion carries :math:`2T(n + m_L + m_F)` directions
(the anticipated block half of them), O(T^2) in all, and one dense solve.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..exceptions import GameError
from ..games.convex import ConvexGame
from ..games.nonlinear import NonlinearGame, to_nonlinear
from ..games.parametric import Bound
from ..lq.algebra import factor_with_rcond
from ..symbolic import call_on_symbols, column, scalar
from .casadi import Parameters, belief_values, linear_dynamics, moves_matrices, traced
from .parameters import belief_given, general_parameters, role
from .tangent import Tangent, check_agreement, concat, solve, stack

FloatArray = NDArray[np.float64]

#: Beyond this condition number of :math:`G_w` no derivative is returned.
MAX_CONDITION = 1e12
#: Newton steps polishing the result's fixed points before differentiating.
NEWTON_STEPS = 8


# --------------------------------------------------------------------------
# Stage data and their derivatives, from the traced models
# --------------------------------------------------------------------------

def _sizes(game: NonlinearGame) -> tuple[int, int, int, int]:
    return game.n, game.m_leader, sum(game.m_followers), game.horizon


class Layout:
    r"""Where each variable lives among the directions :math:`(\theta, \tau^a, \tau^r)`.

    A block's unknowns are :math:`x_1, \dots, x_T` (rows of n), then
    :math:`u^L_0, \dots`, then :math:`u^F_0, \dots`; :math:`x_0` is the
    parameter ``"x0"`` (when differentiated) or a constant.
    """

    def __init__(self, game: NonlinearGame, params: Parameters) -> None:
        self.n, self.mL, self.mF, self.T = _sizes(game)
        self.block = self.T * (self.n + self.mL + self.mF)
        self.ntheta = int(params.theta_value.size)
        self.p = self.ntheta + 2 * self.block
        where = params.where()
        self.x0 = np.arange(where["x0"].start, where["x0"].stop) if "x0" in where \
            else np.full(self.n, -1)

    def directions(self, which: int) -> int:
        r"""The directions a block's quantities carry: θ and the blocks up to ``which``.

        The anticipated play does not depend on the realized one, so its
        tangents carry only :math:`(\theta, \tau^a)` (:func:`pad` lifts them).
        """
        return self.ntheta + (which + 1) * self.block

    def offset(self, which: int) -> int:
        """The first direction of block 0 (anticipated) or 1 (realized)."""
        return self.ntheta + which * self.block

    def stage(self, which: int, t: int) -> NDArray[np.int_]:
        """The directions of :math:`z_t = (x_t, u^L_t, u^F_t)` (-1: a constant)."""
        n, mL, mF, T = self.n, self.mL, self.mF, self.T
        o = self.offset(which)
        x = self.x0 if t == 0 else o + (t - 1) * n + np.arange(n)
        uL = o + T * n + t * mL + np.arange(mL)
        uF = o + T * (n + mL) + t * mF + np.arange(mF)
        return np.concatenate([x, uL, uF]).astype(int)

    def terminal(self, which: int) -> NDArray[np.int_]:
        """The directions of :math:`x_T`."""
        return self.stage(which, self.T)[:self.n] if self.T > 0 else self.x0


def _tangent(value: FloatArray, local: FloatArray, idx: NDArray[np.int_],
             dtheta: FloatArray, layout: Layout, which: int, vec: bool = False) -> Tangent:
    """A stage quantity with its local Jacobian (columns ``idx``) and its θ-Jacobian.

    The Jacobians' rows are the entries of ``value`` in C order, or with
    ``vec`` in column-major order (CasADi's ``vec`` of a matrix).
    """
    p = layout.directions(which)
    dot = np.zeros((p, value.size))
    keep = idx >= 0
    np.add.at(dot, idx[keep], local[:, keep].T)
    dot[:layout.ntheta] += dtheta.T
    if vec and value.ndim == 2:
        return Tangent(value, np.swapaxes(dot.reshape((p,) + value.shape[::-1]), -1, -2))
    return Tangent(value, dot.reshape((p,) + value.shape))


@dataclass
class StageData:
    """One stage's quadratic model of a cost, or linearization of the dynamics, as tangents."""

    first: Tangent   # g (cost) or the Jacobian [A, B^L, B^F] (dynamics)
    second: Tangent  # H (cost) or f (dynamics)
    value: Tangent   # the cost (a scalar) or f (dynamics)


class ModelFunctions:
    r"""A cost's value, gradient, Hessian and their derivatives at every stage (one call).

    Per stage, in :math:`z_t` and :math:`\theta`: :math:`\ell`, :math:`g = \nabla\ell`,
    :math:`H = \nabla^2\ell`, :math:`\partial\,\mathrm{vec} H/\partial z`,
    :math:`\partial\,\mathrm{vec} H/\partial\theta`, :math:`\partial g/\partial\theta`,
    :math:`\partial\ell/\partial\theta`; the same of the terminal cost in :math:`x_T`.
    """

    def __init__(self, ca: Any, game: NonlinearGame, model: Any, who: str, own: slice | None,
                 theta: Any) -> None:
        n, mL, mF, T = _sizes(game)
        N = n + mL + mF
        self.sizes = (n, N, T)
        Z = ca.SX.sym("z", N, T)
        xT = ca.SX.sym("xT", n)
        outs: list[list[Any]] = [[] for _ in range(7)]
        for t in range(T):
            z = Z[:, t]
            x, uL, uF = z[:n], z[n:n + mL], z[n + mL:]
            u_own = uF if own is None else uF[own]
            cost = scalar(call_on_symbols(model.stage_cost, f"{who}.stage_cost", x, uL, u_own,
                                          t + game.time_offset), f"{who}.stage_cost")
            H, g = ca.hessian(cost, z)
            for out, e in zip(outs, (cost, g, ca.vec(H), ca.jacobian(ca.vec(H), z),
                                     ca.jacobian(ca.vec(H), theta), ca.jacobian(g, theta),
                                     ca.jacobian(cost, theta))):
                out.append(ca.vec(e))
        phi = scalar(call_on_symbols(model.terminal_cost, f"{who}.terminal_cost", xT),
                     f"{who}.terminal_cost")
        HT, gT = ca.hessian(phi, xT)
        terminal = [phi, gT, ca.vec(HT), ca.jacobian(ca.vec(HT), xT),
                    ca.jacobian(ca.vec(HT), theta), ca.jacobian(gT, theta),
                    ca.jacobian(phi, theta)]
        name = "".join(ch if ch.isalnum() else "_" for ch in who).strip("_")
        self.fn = ca.Function(f"ilq_sensitivity_{name}", [Z, xT, theta],
                              [ca.horzcat(*o) if o else ca.SX(0, T) for o in outs]
                              + [ca.vec(e) for e in terminal])

    def at(self, z: FloatArray, xT: FloatArray, theta: FloatArray, layout: Layout,
           which: int) -> tuple[list[StageData], StageData]:
        """The stage models (and the terminal one) at the stage points ``z`` (T, N)."""
        n, N, T = self.sizes
        nt = layout.ntheta
        out = [np.asarray(v, dtype=float) for v in self.fn(z.T, xT, theta)]
        stages = []
        for t in range(T):
            idx = layout.stage(which, t)
            cost, g, H, dH, dHt, dgt, dct = (o[:, t] for o in out[:7])
            g_t = _tangent(g, H.reshape(N, N, order="F"), idx, dgt.reshape(N, nt, order="F"),
                           layout, which)
            H_t = _tangent(H.reshape(N, N, order="F"), dH.reshape(N * N, N, order="F"), idx,
                           dHt.reshape(N * N, nt, order="F"), layout, which, vec=True)
            c_t = _tangent(cost.reshape(()), g.reshape(1, N), idx, dct.reshape(1, nt), layout,
                           which)
            stages.append(StageData(g_t, H_t, c_t))
        phi, gT, HT, dHT, dHTt, dgTt, dphit = (o.ravel() for o in out[7:])
        idx = layout.terminal(which)
        HTm = HT.reshape(n, n, order="F")
        term = StageData(_tangent(gT, HTm, idx, dgTt.reshape(n, nt, order="F"), layout, which),
                         _tangent(HTm, dHT.reshape(n * n, n, order="F"), idx,
                                  dHTt.reshape(n * n, nt, order="F"), layout, which, vec=True),
                         _tangent(phi.reshape(()), gT.reshape(1, n), idx, dphit.reshape(1, nt),
                                  layout, which))
        return stages, term


class DynamicsFunctions:
    """The dynamics, their Jacobian and its derivatives at every stage (one call)."""

    def __init__(self, ca: Any, game: NonlinearGame, dynamics: Any, theta: Any) -> None:
        n, mL, mF, T = _sizes(game)
        N = n + mL + mF
        self.sizes = (n, N, T)
        Z = ca.SX.sym("z", N, T)
        cuts = np.cumsum((0, *game.m_followers))
        sequence = game.has_follower_sequence
        outs: list[list[Any]] = [[] for _ in range(4)]
        for t in range(T):
            z = Z[:, t]
            x, uL, uF = z[:n], z[n:n + mL], z[n + mL:]
            controls = [uF[int(a):int(b)] for a, b in zip(cuts[:-1], cuts[1:])] \
                if sequence else uF
            f = column(call_on_symbols(dynamics, "dynamics", x, uL, controls,
                                       t + game.time_offset), "dynamics")
            J = ca.jacobian(f, z)
            by_theta = ca.vertcat(ca.jacobian(f, theta), ca.jacobian(ca.vec(J), theta))
            for out, e in zip(outs, (f, J, ca.jacobian(ca.vec(J), z), by_theta)):
                out.append(ca.vec(e))
        self.fn = ca.Function("ilq_sens_dynamics", [Z, theta], [ca.horzcat(*o) for o in outs])

    def at(self, z: FloatArray, theta: FloatArray, layout: Layout,
           which: int) -> list[StageData]:
        """The linearized dynamics at the stage points ``z`` (T, N): Jacobian and f."""
        n, N, T = self.sizes
        nt = layout.ntheta
        f, J, dJ, dth = (np.asarray(v, dtype=float) for v in self.fn(z.T, theta))
        out = []
        for t in range(T):
            idx = layout.stage(which, t)
            Jt = J[:, t].reshape(n, N, order="F")
            theta_part = dth[:, t].reshape(-1, nt, order="F") if nt else np.zeros((n + n * N, 0))
            f_t = _tangent(f[:, t], Jt, idx, theta_part[:n], layout, which)
            J_t = _tangent(Jt, dJ[:, t].reshape(n * N, N, order="F"), idx, theta_part[n:],
                           layout, which, vec=True)
            out.append(StageData(J_t, f_t, f_t))
        return out


# --------------------------------------------------------------------------
# The affine FSE recursion on tangents (stackopt.lq.affine's module docstring)
# --------------------------------------------------------------------------

@dataclass
class Recursion:
    """Policies of the recursion, per stage, as tangents."""

    K_leader: list[Tangent]
    k_leader: list[Tangent]
    K_follower: list[Tangent]
    k_follower: list[Tangent]


def pad(v: Tangent, p: int) -> Tangent:
    """``v`` with zero derivatives along the directions after its own, up to p."""
    if v.dot is None or v.dot.shape[0] == p:
        return v
    extra = np.zeros((p - v.dot.shape[0],) + v.shape)
    return Tangent(v.val, np.concatenate([v.dot, extra], axis=0))


def _eye(size: int) -> Tangent:
    return Tangent(np.eye(size))


def _zeros(*shape: int) -> Tangent:
    return Tangent(np.zeros(shape))


def fse_tangent(dyn: list[StageData], x_next: list[Tangent], leader: tuple[Any, Any] | None,
                followers: list[tuple[Any, Any]], cuts: list[int], n: int, mL: int,
                given: tuple[list[Tangent], list[Tangent]] | None = None) -> Recursion:
    r"""The affine FSE of the LQ approximation (or the followers' response to a given policy).

    Parameters
    ----------
    dyn : list of StageData
        The linearized dynamics per stage (``first`` the Jacobian, ``value`` f).
    x_next : list of Tangent
        :math:`x_{t+1}`, for the defects :math:`c_t = f_t - x_{t+1}`.
    leader : (stages, terminal) or None
        The leader's cost models (None with ``given``).
    followers : list of (stages, terminal)
        Each follower's cost models in the whole :math:`z`.
    cuts : list of int
        The followers' rows in the stacked :math:`u^F` (k + 1 cut points).
    n, mL : int
    given : (K list, k list), optional
        A given leader policy in deviations, :math:`\delta u^L = k - K \delta x`.

    Returns
    -------
    Recursion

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
    first = 1 if leader is not None else 0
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
        _require_nonsingular(M.val, t)
        sol = solve(M, concat(rhs, 0))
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
            _require_nonsingular(GLL.val, t)
            KL = solve(GLL, GL[:, :n])
            kL = -solve(GLL, hL)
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
        KLs[t], kLs[t], KFs[t], kFs[t] = KL, kL.reshape(-1), KF, kF.reshape(-1)
    return Recursion(KLs, kLs, KFs, kFs)


def _require_nonsingular(M: FloatArray, t: int) -> None:
    if not np.all(np.isfinite(M)) or np.linalg.cond(M) > MAX_CONDITION:
        raise GameError(f"sensitivity: the LQ approximation's stage system at t = {t} is "
                        "singular (a stage problem not strictly convex, or the followers' "
                        "stage Nash not unique); no derivative (backend ilq)")


# --------------------------------------------------------------------------
# The fixed points and their derivatives
# --------------------------------------------------------------------------

def _refuse_constraints(game: NonlinearGame, models: list[Any]) -> None:
    k = game.n_followers if game.has_follower_sequence else None
    named = [("leader", game.leader)] + [(role("follower", j, k), f)
                                         for j, f in enumerate(game.followers)]
    named += [(role("belief", j, k), b) for j, b in enumerate(models)]
    for who, model in named:
        if model.has_constraints:
            raise GameError(f"sensitivity of backend 'ilq' does not differentiate constrained "
                            f"games ({who} has constraints: the iteration's augmented "
                            "Lagrangian is no differentiable KKT system); solve with "
                            "backend='casadi' (open loop) for the derivatives of a "
                            "constrained game")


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
        _refuse_constraints(nl, planned)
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
        self.dyn = DynamicsFunctions(ca, nl, dynamics, theta)
        self.leader = ModelFunctions(ca, nl, leader, "leader", None, theta)
        self.beliefs = [ModelFunctions(ca, nl, m, role("belief", j, k), own, theta)
                        for j, (m, own) in enumerate(zip(models, owns))]
        self.truths = [ModelFunctions(ca, nl, m, role("follower", j, k), own, theta)
                       for j, (m, own) in enumerate(zip(truths, owns))]
        self.layout = Layout(nl, params)
        self.x0 = np.asarray(values["x0"], dtype=float)

    # -- the residual and its Jacobian ----------------------------------------------

    def _seeded(self, w: FloatArray) -> tuple[list[Tangent], list[Tangent]]:
        """Each block's unknowns as seeded tangents: (x_0..x_T, u^L, u^F) per block."""
        lay = self.layout
        n, mL, mF, T = lay.n, lay.mL, lay.mF, lay.T
        out = []
        for which in (0, 1):
            o = which * lay.block
            v = w[o:o + lay.block]
            p = lay.directions(which)
            dot = np.zeros((p, lay.block))
            dot[lay.offset(which) + np.arange(lay.block), np.arange(lay.block)] = 1.0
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

    def _data(self, X: Tangent, UL: Tangent, UF: Tangent, which: int,
              costs: list[ModelFunctions]) -> tuple[list[StageData], list[Any]]:
        z = np.hstack([X.val[:-1], UL.val, UF.val])
        theta = self.params.theta_value
        dyn = self.dyn.at(z, theta, self.layout, which)
        return dyn, [m.at(z, X.val[-1], theta, self.layout, which) for m in costs]

    def residual(self, w: FloatArray) -> tuple[Tangent, dict[str, Any]]:
        r""":math:`G(w, \theta)` as one tangent (all directions), and the play's pieces."""
        lay = self.layout
        n, mL, T = lay.n, lay.mL, lay.T
        (Xa, ULa, UFa), (Xr, ULr, UFr) = self._seeded(w)
        dyn_a, (lead_a, *fol_a) = self._data(Xa, ULa, UFa, 0, [self.leader, *self.beliefs])
        nexts_a = [Xa[t + 1] for t in range(T)]
        plan = fse_tangent(dyn_a, nexts_a, lead_a, fol_a, self.cuts, n, mL)
        p = lay.p
        plan = Recursion(*([pad(q, p) for q in field] for field in
                           (plan.K_leader, plan.k_leader, plan.K_follower, plan.k_follower)))
        Xa, ULa = pad(Xa, p), pad(ULa, p)
        # the announced policy u = kbar - K x, kbar = u^a + K x^a; in deviations around
        # the realized play its offset is kappa = kbar - K x^r - u^r
        kappa = [(ULa[t] - ULr[t]).reshape(-1, 1)
                 + plan.K_leader[t] @ (Xa[t] - Xr[t]).reshape(-1, 1) for t in range(T)]
        dyn_r, (lead_r, *fol_r) = self._data(Xr, ULr, UFr, 1, [self.leader, *self.truths])
        nexts_r = [Xr[t + 1] for t in range(T)]
        resp = fse_tangent(dyn_r, nexts_r, None, fol_r, self.cuts, n, mL,
                           given=(plan.K_leader, kappa))
        parts = [pad(dyn_a[t].value - nexts_a[t], p) for t in range(T)] + plan.k_leader \
            + plan.k_follower + [dyn_r[t].value - nexts_r[t] for t in range(T)] + kappa \
            + resp.k_follower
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

    def start(self) -> FloatArray:
        """The result's fixed points as the unknowns w (anticipated, realized)."""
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
        w = self.start()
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
        # the rows equilibrated (each equation in its own units), the 1-norm estimate
        lu = factor_with_rcond(Jw, equilibrate=True)
        if not lu.rcond * MAX_CONDITION >= 1.0:
            raise GameError(f"sensitivity: the ilq fixed point's Jacobian is singular "
                            f"(reciprocal condition {lu.rcond:.2g}): the fixed point is not "
                            "locally unique, no derivative")
        dw = np.asarray(-lu.solve(Jt), dtype=float) if Jt.size else np.zeros((Jw.shape[0], 0))
        outputs = self._outputs(play)
        check_agreement(self.result, outputs, "fixed point polished for its derivatives",
                        "no derivative (backend ilq)")
        nt = self.layout.ntheta
        out: dict[str, Any] = {}
        for key, value in outputs.items():
            items = value if isinstance(value, list) else [value]
            done = [self._total(v, dw, nt) for v in items]
            out[key] = done if isinstance(value, list) else done[0]
        return out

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


__all__ = ["MAX_CONDITION", "NEWTON_STEPS", "DynamicsFunctions", "FixedPoints",
           "Layout", "ModelFunctions", "Recursion", "StageData", "differentiate",
           "fse_tangent", "pad"]
