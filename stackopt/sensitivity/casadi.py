r"""Exact derivatives of the casadi backend's open-loop equilibria and static bilevel solutions.

The equilibrium a result was graded on is a solution of one system of
equations, once the active sets are known, and the implicit function theorem
differentiates it.  With the followers' models under the leader's belief
(anticipated play :math:`z`) and the TRUE followers (realized play :math:`y`):

* follower j's KKT conditions, in its own controls :math:`u^j`, the states
  :math:`x_1, \dots, x_T` and its multipliers (costates :math:`p^j`,
  :math:`\lambda^j` of its inequalities :math:`g^j \le 0`, :math:`\nu^j` of its
  equalities :math:`h^j = 0`), with its Lagrangian :math:`\mathcal L^j` of
  :func:`stackopt.backends.casadi.nlp.follower_system`:

  .. math::

      c^j = \big(\nabla \mathcal L^j,\ h^j,\ e^j\big) = 0, \qquad
      e^j_i = g^j_i \ (i \text{ active}), \quad e^j_i = \lambda^j_i \ (i \text{ inactive}),

  and the dynamics :math:`d = f(x_t, u^L_t, u^F_t) - x_{t+1} = 0`;
* the leader's problem against its belief, an MPCC whose branch at the
  solution (the followers' active sets) is the smooth NLP
  :math:`\min J^L` s.t. :math:`C(z) = (d, c^1, \dots, c^k, H^L, G^L_\mathcal A) = 0`
  over :math:`z = (u^L, x, u^F, p, \lambda, \nu)`, :math:`G^L_\mathcal A` its
  active inequalities (bounds included), stationary with multipliers
  :math:`\mu`: :math:`\nabla_z (J^L + \mu^\top C) = 0`;
* the TRUE followers' KKT conditions and the dynamics at the leader's
  :math:`u^L` (the realized play :math:`y`).

A ConvexGame differentiated along its matrices (``"A"``, ``"B_leader"``,
``"B_follower"``) is its exact NonlinearGame whose dynamics
(:func:`linear_dynamics`) hold those matrices as symbols.

Together :math:`F(w, \theta) = 0` with :math:`w = (z, \mu, y)` and the
parameters :math:`\theta`, so :math:`\partial w / \partial \theta = -F_w^{-1}
F_\theta`, every block by CasADi's symbolic Jacobians of the user's functions
traced on parameter symbols (:meth:`~stackopt.PlayerModel.bound_to`), and an
output :math:`o(w, \theta)` (states, controls, costs) moves by
:math:`o_w\,\partial w/\partial\theta + o_\theta`.

The point.  The realized play and the leader's plan are the result's; the
anticipated play is the realized one when the leader knows the followers,
otherwise the believed followers' response to the plan, solved here (their
joint KKT conditions as an NLP, complementarity as its objective).
Multipliers are the least-squares solutions of the stationarity conditions
at the point; the system is then solved by Newton's method from there (the
result holds to its tolerance, the derivative needs the point to round-off),
and the polished point must agree with the result to 1e-6 relative.

The algebra is sparse (:mod:`stackopt.sensitivity.sparse`): a few dozen
nonzeros per row of :math:`F_w` whatever the horizon, so the multipliers'
least squares, each Newton step and the derivative are sparse solves, and
:math:`F_w` is factored once (a sparse LU, its rows equilibrated) for its
condition estimate and every parameter column; no dense matrix of the size
of the system is formed.

The active set.  A row is active when its multiplier dominates its slack,
inactive when the slack dominates (the strict-complementarity test
:func:`stackopt.backends.casadi.sensitivity.classify` of the backend's own
sensitivities); a row at its bound whose multiplier is about zero
(both below :data:`WEAK` on their scales) is WEAKLY active: the solution map
has a kink there and only one-sided derivatives exist, so the derivative is
refused (a GameError naming the row), as for a negative multiplier (no
optimal point), a singular :math:`F_w` (a non-unique response, no LICQ or no
second-order sufficiency) or a polished point away from the result.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any, TypeGuard

import numpy as np
import scipy.sparse
from numpy.typing import NDArray

from ..backends.casadi.nlp import (
    StageBounds,
    SymbolicParams,
    Symbols,
    follower_system,
    leader_rows,
)
from ..backends.casadi.sensitivity import classify
from ..exceptions import GameError
from ..games.bilevel import Bilevel
from ..games.convex import ConvexGame
from ..games.nonlinear import NonlinearGame, to_nonlinear
from ..games.parametric import Bound
from .parameters import belief_given, general_parameters, role
from .sparse import SparseFactor, csc, lstsq
from .tangent import Tangent, check_agreement

FloatArray = NDArray[np.float64]

#: A row whose slack (relative to 1 + the size of the point) and multiplier (relative to
#: the size of the cost's gradient) are both below this is weakly active: refused.
WEAK = 1e-6
#: Beyond this condition number of :math:`F_w` (its rows equilibrated, the 1-norm
#: estimate of its sparse LU: :class:`~stackopt.sensitivity.sparse.SparseFactor`) no
#: derivative is returned.
MAX_CONDITION = 1e12


# --------------------------------------------------------------------------
# Parameters as symbols, and the models traced on them
# --------------------------------------------------------------------------

def _symbol(ca: Any, name: str, value: FloatArray) -> tuple[Any, Any]:
    """A symbol shaped as ``value`` and its entries as one column, in C order.

    A matrix of shape (r, c) is one SX matrix; a stack of shape (T, r, c)
    (a time-varying dynamics matrix) the list of its T matrices.
    """
    shape = np.shape(value)
    flat = ca.SX.sym(name, max(int(np.prod(shape, dtype=int)), 1))
    if len(shape) == 3:
        size = shape[1] * shape[2]
        return [ca.reshape(flat[t * size:(t + 1) * size], shape[2], shape[1]).T
                for t in range(shape[0])], flat
    return (ca.reshape(flat, shape[1], shape[0]).T if len(shape) == 2 else flat), flat


class Parameters:
    """The parameters of one differentiation: symbols for ``wrt``, values for the others."""

    def __init__(self, ca: Any, values: dict[str, FloatArray], wrt: list[str]) -> None:
        self.values, self.wrt = values, wrt
        self.flat: dict[str, Any] = {}
        self.shaped: dict[str, Any] = {}
        for name in wrt:
            self.shaped[name], self.flat[name] = _symbol(ca, name, values[name])
        self.theta = ca.vertcat(*[self.flat[name] for name in wrt])
        self.theta_value = np.concatenate([np.ravel(values[name]) for name in wrt])

    def of(self, who: str, model_values: Any) -> dict[str, Any]:
        """The dict a model's functions receive: symbols for the names in ``wrt``."""
        return {key: self.shaped.get(f"{who}.{key}", value)
                for key, value in (model_values or {}).items()}

    def where(self) -> dict[str, slice]:
        """Each name's slice of the directions (its entries in C order)."""
        out, at = {}, 0
        for name in self.wrt:
            size = int(np.size(self.values[name]))
            out[name] = slice(at, at + size)
            at += size
        return out


def linear_dynamics(game: ConvexGame, params: Parameters) -> Any:
    r"""A ConvexGame's dynamics :math:`A_t x + B^L_t u^L + \sum_j B^j_t u^j` on its symbols.

    The function ``(x, u_leader, u_follower, t)`` of a NonlinearGame (``t``
    absolute; with k followers ``u_follower`` is the list of their
    controls), in which each matrix named in ``params.wrt`` (``"A"``,
    ``"B_leader"``, ``"B_follower"``, ``"B_follower[j]"``) is its symbol and
    the others their values.
    """
    import casadi as ca

    k = game.n_followers if game.has_follower_sequence else None
    names = ["B_follower" if k is None else f"B_follower[{j}]"
             for j in range(len(game.B_followers))]
    offset = game.time_offset

    def matrix(name: str, value: FloatArray, t: int) -> Any:
        symbol = params.shaped.get(name)
        if symbol is None:
            return ca.DM(value[t] if value.ndim == 3 else value)
        return symbol[t] if value.ndim == 3 else symbol

    def dynamics(x: Any, u_leader: Any, u_follower: Any, t: int) -> Any:
        s = t - offset
        controls = u_follower if k is not None else [u_follower]
        out = ca.mtimes(matrix("A", game.A, s), x) \
            + ca.mtimes(matrix("B_leader", game.B_leader, s), u_leader)
        for name, B, u in zip(names, game.B_followers, controls):
            out += ca.mtimes(matrix(name, B, s), u)
        return out

    return dynamics


def moves_matrices(game: Any, wrt: list[str]) -> TypeGuard[ConvexGame]:
    """Whether ``wrt`` names a dynamics matrix of ``game`` (a ConvexGame)."""
    return isinstance(game, ConvexGame) and any(n == "A" or n.startswith("B_") for n in wrt)


def traced(model: Any, values: dict[str, Any]) -> Any:
    """``model`` with its functions traced on ``values`` (unchanged without parameters)."""
    return model.bound_to(values) if model.parameters else model


def belief_values(params: Parameters, j: int, k: int | None, truth: Any) -> dict[str, Any]:
    """The dict of the leader's model of follower j when it has no belief of its own.

    The model is the truth's functions, moved by ``"follower.<name>"`` (with
    the truth) and by ``"belief.<name>"`` (alone): the truth's values plus the
    belief's displacement from them.
    """
    who = role("belief", j, k)
    truth_values = params.of(role("follower", j, k), truth.parameters)
    return {key: truth_values[key] + (params.shaped[f"{who}.{key}"] - value)
            if f"{who}.{key}" in params.shaped else truth_values[key]
            for key, value in (truth.parameters or {}).items()}


def _with_players(game: Any, leader: Any, followers: list[Any], dynamics: Any) -> Any:
    """A copy of ``game`` with other player models (and dynamics), not validated again."""
    out = copy.copy(game)
    object.__setattr__(out, "leader", leader)
    object.__setattr__(out, "follower", tuple(followers) if game.has_follower_sequence
                       else followers[0])
    if isinstance(game, NonlinearGame):
        object.__setattr__(out, "dynamics", dynamics)
        object.__setattr__(out, "_steps", {})  # the copy's own one-step functions
    return out


# --------------------------------------------------------------------------
# The equilibrium system
# --------------------------------------------------------------------------

@dataclass
class Block:
    """One set of followers' KKT conditions: unknowns, equations and inequality rows."""

    unknowns: Any  # [vec X; vec U^F; (vec P_j; vec LAM_j; vec NU_j)_j]
    equations: list[Any]  # [vec dyn; (grad_j; vec h_j)_j] (the rows e_j are added later)
    g: list[Any]  # vec g_j
    lam: list[Any]  # vec LAM_j
    grads: list[Any]
    mults: list[Any]  # (vec P_j; vec LAM_j; vec NU_j)
    costs: list[Any]
    X: Any
    UF: Any
    controls: list[Any]
    lam_at: list[int]  # where vec LAM_j starts in follower j's multipliers
    h: list[Any]  # vec h_j


def _followers_block(ca: Any, game: Any, models: list[Any], x0: Any, UL: Any, tag: str
                     ) -> Block:
    """The KKT conditions of ``models`` (the followers of ``game``) at the plan ``UL``."""
    T, n = game.horizon, game.n
    controls = [ca.SX.sym(f"{tag}U{j}", m, T) for j, m in enumerate(game.m_followers)]
    sym = Symbols(x0, ca.SX.sym(f"{tag}X", n, T), UL, ca.vertcat(*controls),
                  [SymbolicParams() for _ in models], controls)
    k = game.n_followers if game.has_follower_sequence else None
    systems = [follower_system(ca, game, model, role("follower", j, k), sym, False, own=j,
                               checks=False)
               for j, model in enumerate(models)]
    mults = [ca.vertcat(ca.vec(s.P), ca.vec(s.LAM), ca.vec(s.NU)) for s in systems]
    equations = [ca.vec(systems[0].dyn)]
    for s in systems:
        equations += [s.grad, ca.vec(s.h)]
    return Block(ca.vertcat(ca.vec(sym.X), ca.vec(sym.UF), *mults), equations,
                 [ca.vec(s.g) for s in systems], [ca.vec(s.LAM) for s in systems],
                 [s.grad for s in systems], mults, [s.cost for s in systems], sym.X, sym.UF,
                 controls, [int(s.P.numel()) for s in systems], [ca.vec(s.h) for s in systems])


def _leader_inequalities(ca: Any, game: Any, UL: Any, GL: Any) -> Any:
    """The leader's inequality rows: its stage rows and its finite control bounds."""
    rows = [ca.vec(GL)]
    for t, b in enumerate(StageBounds.over(game.leader, game.m_leader, game.horizon,
                                           game.time_offset)):
        rows += [UL[i, t] - b.upper[i] for i in range(game.m_leader) if np.isfinite(b.upper[i])]
        rows += [b.lower[i] - UL[i, t] for i in range(game.m_leader) if np.isfinite(b.lower[i])]
    return ca.vertcat(*rows) if rows else ca.SX(0, 1)


def _num(value: Any) -> FloatArray:
    return np.asarray(value, dtype=float).ravel()


class Equilibrium:
    """The equilibrium system of a result (see the module docstring), built and solved."""

    def __init__(self, result: Any, wrt: list[str]) -> None:
        import casadi as ca

        self.ca = ca
        problem = result.problem
        self.static = isinstance(problem.game, Bilevel)
        game = problem.game.game if self.static else problem.game
        if problem.info != "open_loop":
            raise GameError("sensitivity of backend 'casadi' differentiates open-loop results "
                            "(its feedback results: not yet)")
        if not isinstance(game, (ConvexGame, NonlinearGame)):
            raise GameError(f"sensitivity of backend 'casadi' needs a ConvexGame, a "
                            f"NonlinearGame or a Bilevel problem, got {type(game).__name__}; "
                            "differentiate an LQGame solved with backend='lq'")
        self.game, self.result = game, result
        values = general_parameters(problem.game, problem.x0, problem.belief)
        if self.static:
            values = {"x0": np.zeros(1), **values}
        self.params = params = Parameters(ca, values, wrt)
        k = game.n_followers if game.has_follower_sequence else None
        belief = None if self.static else problem.belief
        truths = list(game.followers)
        given = [belief_given(game, belief, j) for j in range(len(truths))]
        planned = list(game.check_beliefs(belief))
        leader = traced(game.leader, params.of("leader", game.leader.parameters))
        traced_truths = [traced(f, params.of(role("follower", j, k), f.parameters))
                         for j, f in enumerate(truths)]
        models = [traced(b, params.of(role("belief", j, k), b.parameters) if given[j]
                         else belief_values(params, j, k, b))
                  for j, b in enumerate(planned)]
        dynamics = None
        if moves_matrices(game, wrt):
            # the exact NonlinearGame of the ConvexGame, its matrices symbols where named
            dynamics = linear_dynamics(game, params)
            game = to_nonlinear(game)
        elif isinstance(game, NonlinearGame):
            dynamics = game.dynamics
            if isinstance(dynamics, Bound):
                dynamics = Bound(dynamics.raw, params.of("dynamics", game.parameters))
        self.knows = not any(given)
        anticipated = _with_players(game, leader, models, dynamics)
        realized = _with_players(game, leader, traced_truths, dynamics)
        x0 = params.shaped.get("x0", ca.DM(values["x0"]))
        T = game.horizon
        self.UL = ca.SX.sym("UL", game.m_leader, T)
        self.a = _followers_block(ca, anticipated, models, x0, self.UL, "a")
        self.r = _followers_block(ca, realized, traced_truths, x0, self.UL, "r")
        xs = [x0] + [self.a.X[:, t] for t in range(T)]
        self.JL, GL, _, HL, _ = leader_rows(ca, anticipated, xs, self.UL, self.a.UF)
        self.GL = _leader_inequalities(ca, anticipated, self.UL, GL)
        self.HL = ca.vec(HL)
        xr = [x0] + [self.r.X[:, t] for t in range(T)]
        self.JL_realized = leader_rows(ca, realized, xr, self.UL, self.r.UF)[0]
        self.x0 = x0
        self.z = ca.vertcat(ca.vec(self.UL), self.a.unknowns)

    # -- the point ---------------------------------------------------------------

    def _anticipated_play(self, ul: FloatArray, realized: FloatArray) -> FloatArray:
        r"""The believed followers' response to the plan (states, controls), from the realized.

        Their joint KKT conditions with complementarity as the smoothed
        Fischer-Burmeister equations :math:`\lambda - g - \sqrt{\lambda^2 + g^2 +
        2\varepsilon^2} = 0` (:math:`\lambda \ge 0`, :math:`g \le 0`,
        :math:`\lambda g = -\varepsilon^2`), solved by damped Newton steps for
        :math:`\varepsilon = 10^{-2}, \dots, 0`: one square system for one
        follower or a Nash response of k alike (best responses in turn need not
        converge).
        """
        ca, a = self.ca, self.a
        if self.knows:
            return realized
        eps = ca.SX.sym("eps")
        lam, g = ca.vertcat(*a.lam), ca.vertcat(*a.g)
        fb = lam - g - ca.sqrt(lam ** 2 + g ** 2 + 2 * eps ** 2)
        F = ca.vertcat(*a.equations, fb)
        fn = ca.Function("belief_response", [a.unknowns, ca.vec(self.UL), self.params.theta,
                                               eps], [F, ca.jacobian(F, a.unknowns)])
        v = np.concatenate([realized, np.zeros(int(a.unknowns.numel()) - realized.size)])

        def residual(point: FloatArray, e: float) -> tuple[FloatArray, Any]:
            f, J = fn(point, ul, self.params.theta_value, e)
            return _num(f), J

        for e in (1e-2, 1e-4, 1e-6, 1e-8, 0.0):
            for _ in range(50):
                f, J = residual(v, e)
                norm = float(np.linalg.norm(f))
                if norm <= 1e-13 * (1.0 + float(np.max(np.abs(v), initial=0.0))):
                    break
                lu = SparseFactor(J)
                step = lu.solve(f) if lu.rcond * MAX_CONDITION >= 1.0 else lstsq(J, f)
                t = 1.0
                while t > 1e-8 and not np.linalg.norm(residual(v - t * step, e)[0]) < \
                        (1 - 1e-4 * t) * norm:
                    t /= 2
                if t <= 1e-8:
                    break
                v = v - t * step
        if not np.linalg.norm(residual(v, 0.0)[0]) <= 1e-9 * (1.0 + float(np.max(np.abs(v)))):
            raise GameError("sensitivity: the believed followers' response to the leader's "
                            "plan could not be recomputed (their KKT conditions did not solve)")
        return v[:realized.size]

    def point(self) -> tuple[Any, FloatArray, Any]:
        """The system with its active sets, its solution w (polished) and the unknowns."""
        ca, res, game = self.ca, self.result, self.game
        T = game.horizon
        if self.static:
            ul = np.asarray(res.x, dtype=float).reshape(1, -1)
            uf = [np.asarray(res.y, dtype=float).reshape(1, -1)]
            xr = np.zeros((T, game.n))
        else:
            ul = np.asarray(res.u_leader, dtype=float).reshape(T, -1)
            us = res.u_follower if isinstance(res.u_follower, list) else [res.u_follower]
            uf = [np.asarray(u, dtype=float).reshape(T, -1) for u in us]
            xr = np.asarray(res.x, dtype=float)[1:]
        ul_v = ul.ravel()
        primal_r = np.concatenate([xr.ravel(), np.hstack(uf).ravel()])
        primal_a = self._anticipated_play(ul_v, primal_r)
        theta = self.params.theta_value
        # follower blocks: multipliers and active sets
        eq_a, mult_a = self._follower_point(self.a, ul_v, primal_a, "the leader's model of ")
        eq_r, mult_r = self._follower_point(self.r, ul_v, primal_r, "")
        za = np.concatenate([ul_v, primal_a, mult_a])
        # the leader's branch NLP and its multipliers
        C = ca.vertcat(*eq_a, self.HL)
        rows = self._leader_active(C, za, theta)
        C = ca.vertcat(C, self.GL[rows]) if rows.size else C
        mu = ca.SX.sym("mu", int(C.numel()))
        grad = ca.gradient(self.JL + ca.dot(mu, C), self.z)
        fa = ca.vertcat(grad, C)
        fr = ca.vertcat(*eq_r)
        w = ca.vertcat(self.z, mu, self.r.unknowns)
        F = ca.vertcat(fa, fr)
        stat = ca.Function("stat", [self.z, self.params.theta],
                         [ca.gradient(self.JL, self.z), ca.jacobian(C, self.z)])
        g0, JC = stat(za, theta)
        mu_v = lstsq(csc(JC).T, -_num(g0))
        w0 = np.concatenate([za, mu_v, primal_r, mult_r])
        return F, self._polish(F, w, w0), w

    def _follower_point(self, block: Block, ul: FloatArray, primal: FloatArray, who: str
                        ) -> tuple[list[Any], FloatArray]:
        """The block's equations with its active set, and its multipliers at ``primal``."""
        ca = self.ca
        theta = self.params.theta_value
        prim = ca.vertcat(ca.vec(block.X), ca.vec(block.UF))
        equations = list(block.equations)
        values = []
        for j, (grad, mult, g, lam, start) in enumerate(zip(block.grads, block.mults, block.g,
                                                            block.lam, block.lam_at)):
            fn = ca.Function("mult", [ca.vec(self.UL), prim, mult, self.params.theta],
                           [grad, ca.jacobian(grad, mult), g])
            zero = np.zeros(int(mult.numel()))
            r0, Jm, gv = fn(ul, primal, zero, theta)
            r0, Jm, gv = _num(r0), csc(Jm), _num(gv)
            scale = 1.0 + float(np.max(np.abs(primal), initial=0.0))
            slack = np.maximum(-gv, 0.0)
            nl = int(lam.numel())
            cand = np.flatnonzero(slack <= np.sqrt(WEAK) * scale)
            keep = np.ones(int(mult.numel()), dtype=bool)
            keep[start:start + nl] = False
            keep[start + cand] = True
            m = np.zeros(int(mult.numel()))
            m[keep] = lstsq(Jm[:, np.flatnonzero(keep)], -r0)
            lam_v = m[start:start + nl]
            mscale = max(1.0, float(np.max(np.abs(r0), initial=0.0)))
            k = len(block.g) if self.game.has_follower_sequence else None
            active = self._classify(gv, lam_v, scale, mscale,
                                    f"{who}{role('follower', j, k)}", block.g[j].numel()
                                    // self.game.horizon)
            rows = ca.vertcat(*[g[i] if active[i] else lam[i] for i in range(nl)]) \
                if nl else ca.SX(0, 1)
            equations.append(rows)
            values.append(m)
        return equations, np.concatenate(values) if values else np.zeros(0)

    def _classify(self, g: FloatArray, lam: FloatArray, scale: float, mscale: float,
                  who: str, per_stage: int) -> NDArray[np.bool_]:
        """Active rows of ``g <= 0`` with multipliers ``lam``, or a GameError (weak, negative).

        ``per_stage``: the rows of one stage (row i is row ``i % per_stage`` of
        stage ``i // per_stage``), 0 for rows that are not per stage.
        """
        def row(i: int) -> str:
            if not per_stage:
                return f"inequality row {i}"
            return f"inequality row {i % per_stage} at stage t={i // per_stage}"

        negative = np.flatnonzero(lam < -WEAK * mscale)
        if negative.size:
            i = int(negative[0])
            raise GameError(f"sensitivity: {who}'s {row(i)} has a negative multiplier "
                            f"({lam[i]:.3g}): the result is not an optimal point of its "
                            "conditions, no derivative")
        slack = np.maximum(-g, 0.0)
        weak = np.flatnonzero((slack <= WEAK * scale) & (np.abs(lam) <= WEAK * mscale))
        active, degenerate, _ = classify(g, np.full(g.size, -np.inf), np.zeros(g.size), lam,
                                         mscale)
        bad = np.union1d(weak, np.flatnonzero(degenerate))
        if bad.size:
            i = int(bad[0])
            raise GameError(f"sensitivity: {who}'s {row(i)} is weakly active (value "
                            f"{g[i]:.3g}, multiplier {lam[i]:.3g}): the equilibrium has a kink "
                            "there and only one-sided derivatives exist, none is returned")
        return np.asarray(active, dtype=bool)

    def _leader_active(self, C: Any, za: FloatArray, theta: FloatArray) -> NDArray[np.int_]:
        """The leader's active inequality rows (multipliers by least squares), or a GameError."""
        ca = self.ca
        if not self.GL.numel():
            return np.zeros(0, dtype=int)
        fn = ca.Function("leader", [self.z, self.params.theta],
                       [ca.gradient(self.JL, self.z), ca.jacobian(C, self.z),
                        ca.jacobian(self.GL, self.z), self.GL])
        g0, JC, JG, G = fn(za, theta)
        g0, JC, JG, G = _num(g0), csc(JC), csc(JG), _num(G)
        primal = int(self.UL.numel() + self.a.X.numel() + self.a.UF.numel())
        scale = 1.0 + float(np.max(np.abs(za[:primal]), initial=0.0))  # the slacks' scale
        cand = np.flatnonzero(np.maximum(-G, 0.0) <= np.sqrt(WEAK) * scale)
        A = scipy.sparse.hstack([JC.T, JG[cand].T], format="csc")
        v = lstsq(A, -g0)
        lam = np.zeros(G.size)
        lam[cand] = v[JC.shape[0]:]
        mscale = max(1.0, float(np.max(np.abs(g0), initial=0.0)))
        return np.flatnonzero(self._classify(G, lam, scale, mscale, "the leader", 0))

    def _polish(self, F: Any, w: Any, w0: FloatArray) -> FloatArray:
        """Newton's method on F(w) = 0 from ``w0``; the point must stay the result's."""
        ca = self.ca
        self.Fw = ca.jacobian(F, w)  # once: the derivative's system is the last Newton matrix
        fn = ca.Function("newton", [w, self.params.theta], [F, self.Fw])
        theta = self.params.theta_value
        v = w0.copy()
        for _ in range(20):
            f, J = fn(v, theta)
            f = _num(f)
            if not np.all(np.isfinite(f)):
                break
            if np.max(np.abs(f), initial=0.0) <= 1e-13 * (1.0 + np.max(np.abs(v))):
                break
            lu = SparseFactor(J, condition=False)
            if lu.lu is None:  # exactly singular (refused below, by its condition)
                break
            step = lu.solve(f)
            v -= step
            if np.max(np.abs(step), initial=0.0) <= 1e-15 * (1.0 + np.max(np.abs(v))):
                break
        return v

    # -- the derivative ------------------------------------------------------------

    def differentiate(self) -> dict[str, Any]:
        """The outputs and their derivatives along the directions of ``wrt``."""
        ca = self.ca
        F, w_value, w = self.point()
        theta = self.params.theta
        outputs = self._outputs()
        fn = ca.Function("ift", [w, theta],
                       [F, self.Fw, ca.jacobian(F, theta)]
                       + [o for _, o in outputs] + [ca.jacobian(o, w) for _, o in outputs]
                       + [ca.jacobian(o, theta) for _, o in outputs])
        vals = fn(w_value, self.params.theta_value)
        f, Fw, Ft = _num(vals[0]), vals[1], np.asarray(vals[2], dtype=float)
        scale = 1.0 + float(np.max(np.abs(w_value), initial=0.0))
        if not np.max(np.abs(f), initial=0.0) <= 1e-8 * scale:
            raise GameError(f"sensitivity: the equilibrium conditions do not hold at the result "
                            f"(residual {np.max(np.abs(f)):.2g}): the result is no solution of "
                            "its KKT system with this active set, no derivative")
        # one sparse LU (rows equilibrated) for the condition and every parameter column
        lu = SparseFactor(Fw)
        if not lu.rcond * MAX_CONDITION >= 1.0:
            cond = 1.0 / lu.rcond if lu.rcond > 0 else np.inf
            raise GameError(f"sensitivity: the equilibrium's KKT matrix is singular (condition "
                            f"{cond:.2g}): a non-unique response, or LICQ or second-order "
                            "sufficiency fails at the result; no derivative")
        dw = -lu.solve(Ft) if Ft.size else np.zeros((Fw.size1(), 0))
        q = len(outputs)
        play: dict[str, Any] = {}
        for i, (key, _) in enumerate(outputs):
            value = _num(vals[3 + i])
            dO = csc(vals[3 + q + i]) @ dw + np.asarray(vals[3 + 2 * q + i], dtype=float)
            play.setdefault(key, []).append((value, dO))
        check_agreement(self.result, {key: [value for value, _ in entries]
                                      for key, entries in play.items()},
                        "equilibrium solved for its derivatives",
                        "the result is not the solution of its conditions with this active set, "
                        "no derivative")
        return self._shaped(play)

    def _outputs(self) -> list[tuple[str, Any]]:
        """(key, flat expression) of each output; a follower's entries repeat its key."""
        ca, r = self.ca, self.r
        if self.static:
            return [("x", ca.vec(self.UL)), ("y", ca.vec(r.UF)),
                    ("leader_cost", self.JL_realized), ("follower_cost", r.costs[0])]
        out = [("x", ca.vertcat(self.x0, ca.vec(r.X))), ("u_leader", ca.vec(self.UL))]
        out += [("u_follower", ca.vec(c)) for c in r.controls]
        out += [("leader_cost", self.JL_realized)]
        out += [("follower_cost", c) for c in r.costs]
        return out

    def _shaped(self, play: dict[str, Any]) -> dict[str, Any]:
        """Tangents in the result's shapes (lists for a sequence of followers)."""
        game, T = self.game, self.game.horizon
        shapes = {"x": (T + 1, game.n), "u_leader": (T, game.m_leader),
                  "x_static": (-1,), "leader_cost": (), "follower_cost": ()}
        out: dict[str, Any] = {}
        for key, entries in play.items():
            tangents = []
            for j, (value, dO) in enumerate(entries):
                shape = (-1,) if self.static and key in ("x", "y") else \
                    (T, game.m_followers[j]) if key == "u_follower" else shapes[key]
                val = value.reshape(shape) if shape else value.reshape(())
                tangents.append(Tangent(val, dO.T.reshape((dO.shape[1],) + val.shape)))
            out[key] = tangents if key in ("u_follower", "follower_cost") else tangents[0]
        return out


def differentiate(result: Any, wrt: list[str]) -> tuple[dict[str, Any], dict[str, slice]]:
    """The realized play of a casadi result and its derivatives along ``wrt`` (tangents)."""
    eq = Equilibrium(result, wrt)
    return eq.differentiate(), eq.params.where()


__all__ = ["MAX_CONDITION", "WEAK", "Equilibrium", "Parameters", "belief_values",
           "differentiate", "linear_dynamics", "moves_matrices", "traced"]
