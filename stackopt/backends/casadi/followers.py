r"""CasADi backend, k followers: the leader's NLP with every believed follower's KKT system.

Formulation (multiple shooting, open loop, an :class:`~stackopt.LQGame` with
a sequence of followers).  The decision variables are the states
:math:`x_1, \dots, x_T`, the leader's plan, every follower's controls
:math:`u^j_t` and its own costates :math:`p^j_{t+1}`.  Follower j's
Lagrangian, given the others' controls (they enter through the shared
dynamics),

.. math::

    \mathcal L^j = x_T^\top Q^j_T x_T + \sum_{t=0}^{T-1} \Big[x_t^\top Q^j x_t
    + u^{j\top}_t R^j u^j_t + p^{j\top}_{t+1} \big(A x_t + B^L u^L_t
    + \textstyle\sum_i B^i u^i_t - x_{t+1}\big)\Big],

and the leader solves

.. math::

    \min\ J^L \quad \text{s.t.}\quad \text{dynamics},\quad
    \nabla_{u^j} \mathcal L^j = 0,\ \nabla_{x} \mathcal L^j = 0\quad (j = 1..k):

the stacked KKT system of the followers' open-loop Nash equilibrium over
whole control sequences (necessary and sufficient: each follower's problem is
a convex QP in its own controls, :math:`R^j \succ 0`).  It is an
equality-constrained QP, solved exactly by its KKT system
(:class:`~stackopt.backends.casadi.solver.EqualityQP`: one sparse LU per
belief, kept, so a re-solve from another :math:`x_0` is one
back-substitution), IPOPT only when that system is singular.  The believed
followers' :math:`(Q^j, R^j, Q^j_T)` are NLP parameters: the NLP is built once
per game structure (dynamics, horizon, leader) and re-solved for new
:math:`x_0` and beliefs.

The realized play is the TRUE followers' Nash response to the plan
(:func:`stackopt.pipeline.realize.realize_lq`: their stacked KKT system at the fixed
plan, by the O(T) sweep of :mod:`stackopt.lq.response`; unique or refused with
:class:`~stackopt.NashNotUnique`, so no optimistic selection is needed),
checked per follower and graded there, as for the lq and qp backends.

Bounded followers (a :class:`~stackopt.ConvexGame` of quadratic players
with constant control bounds, time-invariant dynamics): each believed
follower's bounds add multipliers, rows and Scholtes' relaxed
complementarity to its KKT system (:class:`FollowersProblem`, its weights
still parameters), solved by IPOPT along
:data:`~stackopt.backends.casadi.solver.DEFAULT_SCHEDULE`.

General followers (:meth:`FollowersProblem.general`, the one formulation
of 1 and k followers: the two-player leader NLP is its k = 1 case; any other
:class:`~stackopt.ConvexGame` or a :class:`~stackopt.NonlinearGame`): every
follower's problem is :func:`~stackopt.backends.casadi.nlp.follower_system`
(its cost, bounds (per stage too), :class:`~stackopt.LinearConstraint` rows, convex callables,
its Lagrangian and gradient), in its own controls and the shared states, the
others' controls entering through the dynamics; time-varying matrices and
nonlinear dynamics stage by stage; the same homotopy.  On a NonlinearGame
each follower's conditions are first order and its second-order check
(:class:`~stackopt.backends.casadi.checks.SecondOrder`, per follower) is
graded: a local equilibrium, as with one follower.

The leader's grade is the one of the two-player backend
(:func:`~stackopt.backends.casadi.solver.leader_kkt_residuals`:
``leader_stationarity``, ``leader_constraints``, ``belief_complementarity``,
one scaling), plus each believed follower's KKT residuals
(``belief[j]_stationarity``, ...), so ``optimal`` means the same with k
followers.  The realized play is the anticipated one when the leader planned
against the TRUE followers, else their Nash response at the plan
(:meth:`~stackopt.backends.casadi.nash.NashResponse.respond`: an exact
penalty of the complementarity, the smoothed Fischer-Burmeister equations
when it stalls); each follower is checked on its own problem
(:func:`stackopt.pipeline.realize_convex.realize_convex`: its KKT residuals,
and its optimality gap against
:func:`~stackopt.backends.casadi.response.best_response_cost` or
:class:`~stackopt.backends.casadi.response.OwnProblem`, a plain solve of its
problem given the others, from the play and from seeded starts for a
non-quadratic follower).  A non-quadratic follower's convexity in its own
controls is checked as with one follower
(:meth:`FollowersProblem.check_convexity`; ``check_convexity=False`` skips
it).  Starts, warm starts and initial guesses are those of one
follower (:mod:`~stackopt.backends.casadi.starts`).
"""

from __future__ import annotations

import functools
import time
from typing import Any

import numpy as np

from ...games.lqgame import LQGame
from ...games.nonlinear import NonlinearGame
from ...games.player import PlayerModel
from ...games.pricing import pricing_of
from ...lq.response import not_unique
from ...residuals import DEFAULT_TOL
from ...result import SolverStats
from ...strategy import Strategy
from ..base import IterationLog
from .checks import exact_convexity
from .cones import cone_complementarity, conic_pieces
from .homotopy import homotopy
from .nash import NashResponse
from .nlp import (
    FollowerSystem,
    Layout,
    Symbols,
    follower_duals,
    follower_system,
    leader_rows,
    plain_quadratic,
)
from .solver import (
    ADAPTIVE_ABOVE,
    DEFAULT_SCHEDULE,
    OPEN_LOOP,
    REFINE_SCHEDULE,
    EqualityQP,
    FloatArray,
    build_nlpsol,
    follower_kkt_residuals,
    leader_kkt_residuals,
    map_status,
    max_abs,
)


def bound_rows(lower: FloatArray, upper: FloatArray) -> tuple[FloatArray, FloatArray]:
    r"""Finite bounds :math:`l \le u \le h` as rows :math:`E u - e \le 0` (E of +-unit rows)."""
    m = lower.size
    iu, il = np.flatnonzero(np.isfinite(upper)), np.flatnonzero(np.isfinite(lower))
    eye = np.eye(m)
    return np.vstack([eye[iu], -eye[il]]), np.concatenate([upper[iu], -lower[il]])


class FollowersProblem:
    r"""The leader's NLP against k quadratic followers' stacked KKT systems, built once.

    Follower j's bounds :math:`l^j \le u^j_t \le h^j` (rows :math:`E^j u^j_t
    \le e^j`, multipliers :math:`\mu^j_t \ge 0`) add :math:`E^{j\top}
    \mu^j_t` to its stationarity in :math:`u^j_t`, the rows themselves and
    Scholtes' relaxed complementarity :math:`\mu^j_t \circ (E^j u^j_t -
    e^j) \ge -\varepsilon`, solved by IPOPT for the decreasing schedule of
    :data:`~stackopt.backends.casadi.solver.DEFAULT_SCHEDULE`, each solve warm
    started from the previous (the MPCC homotopy of the two-player backend).
    The leader's bounds are bounds of its variables.  Without any inequality
    the NLP is the equality QP of the module docstring.

    The general formulation (:meth:`general`, also the two-player one) has
    the same attributes and methods.

    Parameters
    ----------
    game : LQGame or ConvexGame
        Time-invariant dynamics; the leader's cost (and, for a ConvexGame,
        its constant bounds) enter the NLP.
    follower_bounds : sequence of (ndarray, ndarray), or None
        Each modelled follower's constant (lower, upper) bounds, ``+-inf``
        where absent (None: none, as in an LQGame); the followers' weights are
        parameters (see :meth:`parameters`).
    solver_options : dict
        IPOPT options over :data:`~stackopt.backends.casadi.solver.IPOPT_DEFAULTS`.
    """

    #: each follower's number of inequality rows (over the horizon), in order
    _lam_sizes: list[int]
    #: the rows mu0 t + mu'v <= eps of the followers' cones (casadi.cones; none by default)
    cone_comp = slice(0, 0)

    def __init__(self, game: Any, follower_bounds: Any, solver_options: dict[str, Any]
                 ) -> None:
        import casadi as ca

        start = time.perf_counter()
        SYM = ca.MX.sym  # see below why MX
        T, n, mL = game.horizon, game.n, game.m_leader
        ms, Bs = game.m_followers, game.B_followers
        A, BL = np.asarray(game.A), np.asarray(game.B_leader)
        x0 = SYM("x0", n)
        X = SYM("X", n, T)
        UL = SYM("UL", mL, T)
        Us = [SYM(f"U{j}", m, T) for j, m in enumerate(ms)]
        Ps = [SYM(f"P{j}", n, T) for j in range(len(ms))]
        if follower_bounds is None:  # an LQGame: no bounds
            follower_bounds = [(np.full(m, -np.inf), np.full(m, np.inf)) for m in ms]
        rows = [bound_rows(np.asarray(lo, dtype=float), np.asarray(hi, dtype=float))
                for lo, hi in follower_bounds]
        MUs = [SYM(f"MU{j}", E.shape[0], T) for j, (E, _) in enumerate(rows)]
        lam_sizes = [E.shape[0] * T for E, _ in rows]
        # the believed followers' weights: parameters, so a new belief needs no rebuild
        Qs = [SYM(f"Q{j}", n, n) for j in range(len(ms))]
        Rs = [SYM(f"R{j}", m, m) for j, m in enumerate(ms)]
        QTs = [SYM(f"QT{j}", n, n) for j in range(len(ms))]
        # Whole-horizon matrix expressions (columns are stages) in MX, not stage loops in
        # SX: the graph has a few dozen nodes whatever T, and casadi's Jacobian of it
        # takes 0.05 s at n = 8, T = 100, two followers (1 s with SX stage loops).
        before = ca.horzcat(x0, X[:, :T - 1])            # x_0 .. x_{T-1}
        dyn = (ca.mtimes(A, before) + ca.mtimes(BL, UL)
               + sum(ca.mtimes(np.asarray(B), U) for B, U in zip(Bs, Us)) - X)
        stationarity, ineq, comp = [], [], []
        for B, U, P, Q, R, QT, (E, e), MU in zip(Bs, Us, Ps, Qs, Rs, QTs, rows, MUs):
            # the gradient of follower j's Lagrangian in (u^j, x_1..x_T), P[:, t] = p_{t+1}
            grad_u = 2.0 * ca.mtimes(R, U) + ca.mtimes(np.asarray(B).T, P)
            if E.shape[0]:
                grad_u += ca.mtimes(E.T, MU)
                g_rows = ca.mtimes(E, U) - ca.repmat(e, 1, T)
                ineq.append(ca.vec(g_rows))
                comp.append(ca.vec(MU * g_rows))
            grad_x = ca.horzcat(2.0 * ca.mtimes(Q, X[:, :T - 1]) + ca.mtimes(A.T, P[:, 1:])
                                - P[:, :T - 1],
                                2.0 * ca.mtimes(QT, X[:, T - 1]) - P[:, T - 1])
            stationarity += [ca.vec(grad_u), ca.vec(grad_x)]
        L = game.leader if isinstance(game, LQGame) else game.leader.quadratic
        leader_cost = (ca.dot(before, ca.mtimes(L.Q, before)) + ca.dot(UL, ca.mtimes(L.R, UL))
                       + ca.bilin(L.Q_terminal, X[:, T - 1], X[:, T - 1]))
        self.layout = Layout({"X": (n, T), "UL": (mL, T),
                              **{f"U{j}": (m, T) for j, m in enumerate(ms)},
                              **{f"P{j}": (n, T) for j in range(len(ms))},
                              **{f"LAM{j}": (E.shape[0], T) for j, (E, _) in enumerate(rows)}})
        w = ca.vertcat(ca.vec(X), ca.vec(UL), *[ca.vec(U) for U in Us],
                       *[ca.vec(P) for P in Ps], *[ca.vec(MU) for MU in MUs])
        p = ca.vertcat(x0, *[ca.vertcat(ca.vec(Q), ca.vec(R), ca.vec(QT))
                             for Q, R, QT in zip(Qs, Rs, QTs)])
        lbx, ubx = np.full(w.numel(), -np.inf), np.full(w.numel(), np.inf)
        if not isinstance(game, LQGame):
            lo, hi = game.leader.lower(mL), game.leader.upper(mL)
            lbx[n * T:(n + mL) * T], ubx[n * T:(n + mL) * T] = np.tile(lo, T), np.tile(hi, T)
        # the leader's weights are validated PSD (R > 0): its Hessian is convex
        self._assemble(ca, game, w, p, leader_cost, ca.vertcat(ca.vec(dyn), *stationarity),
                       ineq, comp, [], [], lbx, ubx, True, solver_options)
        self.parametric = True
        self._weights = (True,) * len(ms)
        self._lam_sizes = lam_sizes
        self.build_time = time.perf_counter() - start

    @classmethod
    def general(cls, game: Any, models: Any, names: Any, solver_options: dict[str, Any],
                check_convexity: bool = True, parametric: Any = (),
                built: tuple[Symbols, FollowerSystem] | None = None) -> FollowersProblem:
        r"""The leader's NLP against k general followers' stacked KKT systems, built once.

        The one formulation of the KKT substitution for 1 and k followers (the
        two-player game is k = 1).  Every follower's problem is
        :func:`~stackopt.backends.casadi.nlp.follower_system` (its cost, bounds,
        :class:`~stackopt.LinearConstraint` rows, convex callables, per-stage
        bounds and right-hand sides, its Lagrangian and gradient), in its own
        controls and the shared states, the others' controls entering through
        the dynamics:

        .. math::

            \nabla_{u^j, x} \mathcal L^j = 0,\quad g^j \le 0,\quad h^j = 0,\quad
            \lambda^j \ge 0,\quad \lambda^j_i g^j_i \ge -\varepsilon
            \qquad (j = 1..k),

        with the leader's own rows and bounds (its functions see the stacked
        followers' controls).  Time-varying matrices and a
        :class:`~stackopt.NonlinearGame`'s dynamics are taken stage by stage
        (SX).  The variables are :math:`(x, u^L, u^1..u^k, p^1..p^k,
        \lambda^1..\lambda^k, \nu^1..\nu^k)` (``layout``), the rows
        :math:`(\text{dynamics}, \nabla \mathcal L^{1..k}, h^{1..k},
        g^{1..k}, \lambda \circ g, \text{leader's})`.

        Parameters
        ----------
        game : ConvexGame or NonlinearGame
        models : sequence of PlayerModel
            The modelled followers (beliefs, or the truth).
        names : sequence of str
            Their names in error messages (``belief[j]``, ``follower[j]``).
        solver_options : dict
        check_convexity : bool
            Build each non-quadratic follower's convexity check in its own
            controls (:class:`~stackopt.backends.casadi.checks.Convexity`, with
            :math:`B^j_t`; see :meth:`check_convexity`).
        parametric : sequence of bool
            Per follower, its quadratic weights as NLP parameters
            (:func:`~stackopt.backends.casadi.nlp.parametric`: one built NLP
            serves every such model; see :meth:`parameters`); default none, the
            models are constants of the NLP (built per model objects).
        built : (Symbols, FollowerSystem), optional
            One follower's symbols and system, as they are built here (its
            ``parametric`` flag, ``check_convexity``), already built
            (:meth:`~stackopt.backends.casadi.response.FollowerResponses.follower_system_of`:
            shared with its response problem).
        """
        import casadi as ca

        start = time.perf_counter()
        self = cls.__new__(cls)
        T, n, mL = game.horizon, game.n, game.m_leader
        flags = tuple(parametric) + (False,) * (len(models) - len(parametric))
        sym = Symbols.of(ca, game, flags) if built is None else built[0]
        X, UL, Us = sym.X, sym.UL, sym.controls

        def own_input(B: FloatArray) -> Any:
            return lambda t: B[t] if B.ndim == 3 else B

        linear = not isinstance(game, NonlinearGame)
        systems = [follower_system(ca, game, model, name, sym,
                                   check_convexity and linear and not exact_convexity(model),
                                   own=j, own_input=own_input(B) if linear else None)
                   for j, (model, name, B) in enumerate(zip(models, names,
                                                            game.B_followers if linear
                                                            else Us))
                   ] if built is None else [built[1].named(names[0])]
        xs, UF = sym.xs, sym.UF
        pricing = pricing_of(game)
        leader = None if pricing is None else pricing.bind(game.leader, follower_duals(
            pricing, models[0], systems[0].LAM[:, 0], systems[0].NU[:, 0], ca.SX.zeros))
        leader_cost, GL, _, HL, _ = leader_rows(ca, game, xs, UL, UF, leader)
        k = len(systems)
        cones = conic_pieces(ca, game, systems)
        self.layout = Layout({"X": (n, T), "UL": (mL, T),
                              **{f"U{j}": (m, T) for j, m in enumerate(game.m_followers)},
                              **{f"P{j}": (n, T) for j in range(k)},
                              **{f"LAM{j}": (fs.ng, T) for j, fs in enumerate(systems)},
                              **{f"NU{j}": (fs.nh, T) for j, fs in enumerate(systems)},
                              **cones.layout})
        w = ca.vertcat(ca.vec(X), ca.vec(UL), *[ca.vec(U) for U in Us],
                       *[ca.vec(fs.P) for fs in systems], *[ca.vec(fs.LAM) for fs in systems],
                       *[ca.vec(fs.NU) for fs in systems], *cones.duals)
        equalities = ca.vertcat(ca.vec(systems[0].dyn), *[fs.grad for fs in systems],
                                *[ca.vec(fs.h) for fs in systems])
        lbx, ubx = np.full(w.numel(), -np.inf), np.full(w.numel(), np.inf)
        lo, hi = game.leader.bounds_over(mL, T, game.time_offset)
        lbx[n * T:(n + mL) * T], ubx[n * T:(n + mL) * T] = lo.ravel(), hi.ravel()
        slices = self.layout.slices()
        self._assemble(ca, game, w, ca.vertcat(sym.x0, sym.parameters(ca)), leader_cost,
                       equalities, [ca.vec(fs.g) for fs in systems],
                       [ca.vec(fs.LAM * fs.g) for fs in systems],
                       [ca.vec(GL), *cones.rows], [ca.vec(HL)],
                       # a plain quadratic leader's weights are validated PSD: no dense check
                       lbx, ubx, plain_quadratic(game.leader), solver_options, systems,
                       slice(slices["LAM0"].start, slices[f"LAM{k - 1}"].stop))
        cones.place(self)
        self.parametric = any(flags)
        self._weights = flags
        self._convexity = [fs.convexity for fs in systems]
        self._lam_slices = [slices[f"LAM{j}"] for j in range(k)]
        self._lam_sizes = [fs.ng * T for fs in systems]
        self.models = (game.leader, *models)  # keep the cached objects (and their ids) alive
        # each follower's second-order check where its convexity is not certified
        self._second_order = [fs.second_order for fs in systems]
        self._multiplier_slices = [(slices[f"P{j}"], slices[f"LAM{j}"], slices[f"NU{j}"])
                                   for j in range(k)]
        self.build_time = time.perf_counter() - start
        return self

    def _assemble(self, ca: Any, game: Any, w: Any, p: Any, leader_cost: Any,
                  equalities: Any, ineq: list[Any], comp: list[Any], lead_ineq: list[Any],
                  lead_eq: list[Any], lbx: FloatArray, ubx: FloatArray, convex: bool,
                  solver_options: dict[str, Any], systems: Any = (),
                  mus: slice | None = None) -> None:
        r"""The NLP of either formulation: rows ``[equalities; ineq; comp; leader's rows]``.

        ``equalities`` (dynamics, the followers' stationarity and equalities)
        are :math:`= 0`, ``ineq`` (the followers' rows :math:`g \le 0`) and
        ``comp`` (:math:`\lambda \circ g \ge -\varepsilon`) in the same order,
        their multipliers :math:`\lambda \ge 0` the entries ``mus`` of ``w``
        (default its last ones); the
        leader's rows :math:`\le 0` and :math:`= 0` last (not in the response
        problem at a fixed plan, which is the followers' alone).  ``systems``:
        the followers' :class:`~stackopt.backends.casadi.nlp.FollowerSystem`
        (general formulation) for :meth:`follower_residuals`.
        """
        T, n, mL, ms = game.horizon, game.n, game.m_leader, game.m_followers
        ineq_rows, comp_rows = ca.vertcat(*ineq), ca.vertcat(*comp)
        gl, hl = ca.vertcat(*lead_ineq), ca.vertcat(*lead_eq)
        g = ca.vertcat(equalities, ineq_rows, comp_rows, gl, hl)
        self.neq = int(equalities.numel())
        self.nineq = int(ineq_rows.numel())
        self.ncon, self.nw = int(g.numel()), int(w.numel())
        at = self.neq + self.nineq
        self.rows = slice(self.neq, at)
        self.comp = slice(at, at + self.nineq)
        self.mus = slice(self.nw - self.nineq, self.nw) if mus is None else mus
        ngl = int(gl.numel())
        self.lbg, self.ubg = np.zeros(self.ncon), np.zeros(self.ncon)
        self.lbg[self.rows] = -np.inf
        self.ubg[self.comp] = np.inf   # lbg of comp is -eps, set per homotopy step
        self.lbg[self.comp.stop:self.comp.stop + ngl] = -np.inf
        self.ul = slice(n * T, (n + mL) * T)
        self.lbx, self.ubx = np.asarray(lbx, dtype=float), np.asarray(ubx, dtype=float)
        self.lbx[self.mus] = 0.0                      # the multipliers lambda >= 0
        self.mpcc = self.nineq > 0
        plain = not self.mpcc and not ngl and not np.any(np.isfinite(self.lbx)) \
            and not np.any(np.isfinite(self.ubx))
        self.equality_qp = (EqualityQP.build(ca, w, p, leader_cost, g, n, convex=convex)
                            if plain else None)
        self._nlp = {"x": w, "p": p, "f": leader_cost, "g": g}
        # the response at a fixed plan: complementarity as an exact penalty (casadi.nash)
        self.response_nlp = {"x": w, "p": p, "g": ca.vertcat(equalities, ineq_rows),
                             "f": -ca.sum1(comp_rows) if self.nineq else ca.MX(0)
                             if isinstance(w, ca.MX) else ca.SX(0)}
        self.constraints = ca.Function("followers_rows", [w, p], [g])
        lam_g, lam_x = type(w).sym("lam_g", self.ncon), type(w).sym("lam_x", self.nw)
        # the leader NLP's Lagrangian gradient, term by term (its KKT check), built lazily
        self._lagrangian_parts = (w, p, leader_cost, g, lam_g, lam_x)
        self._lagrangian: Any = None
        self._linearization: Any = None
        # each follower's KKT check, built when first needed (follower_residuals)
        self._systems = list(systems)
        self._checks: Any = None
        self._check_sizes: list[int] = []
        self._second_order: list[Any] = []
        self._multiplier_slices: list[tuple[slice, slice, slice]] = []
        self._convexity: list[Any] = []
        self._lam_slices: list[slice] = []
        self._lam_sizes = []
        self.models: tuple[Any, ...] = ()
        #: follower j's own problem (response.OwnProblem), built when first needed and kept
        self.own_problems: dict[int, Any] = {}
        self.options = solver_options
        self.shape = (T, n, mL, ms)
        #: the modelled followers' Nash response to a fixed plan, on these rows
        self.nash = NashResponse(self)

    def parameters(self, x0: FloatArray, beliefs: Any) -> FloatArray:
        """The NLP's parameters: x0, then each parametric follower's vec(Q), vec(R), vec(Q_T).

        ``beliefs``: the modelled followers (PlayerModel, or their
        QuadraticCost in the weights-as-parameters formulation), in order.
        """
        parts = [np.asarray(x0, dtype=float)]
        for belief, weights in zip(beliefs, self._weights):
            if weights:  # casadi's vec is column-major
                cost: Any = belief.quadratic if isinstance(belief, PlayerModel) else belief
                parts += [cost.Q.ravel("F"), cost.R.ravel("F"), cost.Q_terminal.ravel("F")]
        return np.concatenate(parts)

    def _own_parameters(self, pval: FloatArray, j: int) -> FloatArray:
        """Follower j's weight parameters in ``pval`` (empty when its weights are constants)."""
        T, n, mL, ms = self.shape
        at = n
        for i, (m, weights) in enumerate(zip(ms, self._weights)):
            size = (2 * n * n + m * m) if weights else 0
            if i == j:
                return pval[at:at + size]
            at += size
        return np.zeros(0)

    def build_solvers(self) -> None:
        """Build the leader NLP's IPOPT instances now (their options are checked here)."""
        start = time.perf_counter()
        # the monotone warm solver is built when a refinement first needs it
        self.built_solvers = (self.solver, self.adaptive_solver)
        self.build_time += time.perf_counter() - start

    @functools.cached_property
    def solver(self) -> Any:
        """IPOPT on the leader's NLP, from a cold start (built when first needed)."""
        import casadi as ca

        return build_nlpsol(ca, "stackopt_kkt", self._nlp, self.options, warm=False)

    @functools.cached_property
    def warm_solver(self) -> Any:
        """IPOPT warm-started from the previous homotopy step (an MPCC only, else None)."""
        import casadi as ca

        return (build_nlpsol(ca, "stackopt_kkt_warm", self._nlp, self.options, warm=True)
                if self.mpcc else None)

    @functools.cached_property
    def adaptive_solver(self) -> Any:
        """The warm solver with IPOPT's adaptive barrier rule (an MPCC only, else None).

        The homotopy's steps above :data:`~stackopt.backends.casadi.solver.ADAPTIVE_ABOVE`
        (:meth:`warm_solver_at`).
        """
        import casadi as ca

        return (build_nlpsol(ca, "stackopt_kkt_adaptive", self._nlp, self.options, warm=True,
                             adaptive=True) if self.mpcc else None)

    def warm_solver_at(self, eps: float) -> Any:
        """The warm solver of a homotopy step at ``eps``: adaptive above ``ADAPTIVE_ABOVE``."""
        return self.adaptive_solver if eps > ADAPTIVE_ABOVE else self.warm_solver

    @property
    def primal(self) -> slice:
        """The play's part of the decision vector: the states and every player's controls.

        The multipliers follow it; at a degenerate solution they are not
        unique, so the homotopy measures its convergence on this part only.
        """
        return slice(0, sum(rows * cols for key, (rows, cols) in self.layout.sizes.items()
                            if key == "X" or key.startswith("U")))

    def linearization(self, w: FloatArray, pval: FloatArray) -> tuple[FloatArray, Any, float]:
        """The leader's gradient, the rows' (sparse) Jacobian and its cost at ``w``.

        The function is built when first needed.
        """
        import casadi as ca

        if self._linearization is None:
            w_, p, f, g = self._lagrangian_parts[:4]
            self._linearization = ca.Function("leader_linearization", [w_, p],
                                              [ca.gradient(f, w_), ca.jacobian(g, w_), f])
        grad, J, f = self._linearization(w, pval)
        return np.asarray(grad, dtype=float).ravel(), J.sparse(), float(f)

    def unpack(self, w: FloatArray, x0: FloatArray
               ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """The states (T+1, n), the plan (T, m_L) and the stacked followers' controls at ``w``."""
        T, n, mL, ms = self.shape
        blocks = self.layout.unpack(w)
        x = np.vstack([x0, blocks["X"]])
        return x, blocks["UL"], np.hstack([blocks[f"U{j}"] for j in range(len(ms))])

    def complementarity(self, w: FloatArray, pval: FloatArray) -> float:
        r"""The worst follower's :math:`\max_i |\mu_i g_i|` relative to :math:`\max(1, |\mu| |g|)`.

        Per follower (``_lam_sizes``: its rows, in order), so that one
        follower's large multipliers do not hide another's complementarity.
        """
        if not self.mpcc:
            return 0.0
        g = np.asarray(self.constraints(w, pval)).ravel()
        mu, rows, comp = w[self.mus], g[self.rows], g[self.comp]
        worst, at = 0.0, 0
        for size in self._lam_sizes or [mu.size]:
            part = slice(at, at + size)
            at += size
            scale = max(1.0, float(np.max(np.abs(mu[part]), initial=0.0))
                        * float(np.max(np.abs(rows[part]), initial=0.0)))
            worst = max(worst, float(np.max(np.abs(comp[part]), initial=0.0)) / scale)
        return worst

    def leader_residuals(self, w: FloatArray, pval: FloatArray, lam_g: FloatArray,
                         lam_x: FloatArray) -> dict[str, float]:
        """The leader NLP's KKT residuals, as for one follower.

        :func:`~stackopt.backends.casadi.solver.leader_kkt_residuals`:
        ``leader_stationarity``, ``leader_constraints``,
        ``belief_complementarity``.
        """
        import casadi as ca

        if self._lagrangian is None:
            w_, p, f, g, lam_g_, lam_x_ = self._lagrangian_parts
            self._lagrangian = ca.Function(
                "followers_leader_lagrangian", [w_, p, lam_g_, lam_x_],
                [ca.gradient(f, w_), ca.mtimes(ca.jacobian(g, w_).T, lam_g_), lam_x_])
        residuals = leader_kkt_residuals(self._lagrangian, self.constraints, w, pval, lam_g,
                                         lam_x, self.lbg, self.ubg, self.lbx, self.ubx,
                                         self.comp, self.rows, self.mus)
        if self.cone_comp.stop > self.cone_comp.start:
            residuals["belief_complementarity"] = max(
                residuals["belief_complementarity"], cone_complementarity(self, w, pval))
        return residuals

    def check_convexity(self, w: FloatArray, pval: FloatArray) -> None:
        """Each non-quadratic follower's convexity in its own controls around ``w``.

        The check of :class:`~stackopt.backends.casadi.checks.Convexity` (its
        Hessians composed with the map from its controls to the states, at the
        point and at seeded points around it): a GameError naming the function
        and the point.  No-op for exact (quadratic, affine) followers.
        """
        if not any(c is not None for c in self._convexity):
            return
        T, n, mL, ms = self.shape
        x, uL, uF = self.unpack(w, pval[:n])
        for j, (check, u) in enumerate(zip(self._convexity,
                                           np.split(uF, np.cumsum(ms)[:-1], axis=1))):
            if check is not None:
                check.check(pval[:n], x[1:], uL, u, self._own_parameters(pval, j))

    def second_order(self, w: FloatArray, pval: FloatArray) -> list[float | None]:
        """Each follower's second-order residual at ``w`` (None where its convexity is certified).

        :class:`~stackopt.backends.casadi.checks.SecondOrder`: built for a
        NonlinearGame, or a model whose convexity is not checked.
        """
        T, n, mL, ms = self.shape
        x, uL, uF = self.unpack(w, pval[:n])
        out: list[float | None] = []
        for j, check in enumerate(self._second_order):
            if check is None:
                out.append(None)
                continue
            P, LAM, NU = (w[part] for part in self._multiplier_slices[j])
            r, _, _ = check.evaluate(pval[:n], x[1:].ravel(), uL.ravel(), uF.ravel(),
                                     self._own_parameters(pval, j), P, LAM, NU)
            out.append(r)
        return out

    def follower_residuals(self, w: FloatArray, pval: FloatArray, prefix: str = "follower"
                           ) -> dict[str, float]:
        r"""Each modelled follower's KKT residuals at ``w`` (general formulation).

        Those of :func:`~stackopt.backends.casadi.solver.follower_kkt_residuals`,
        as the two-player backend's response check: for the TRUE followers
        (``prefix`` "follower") ``follower[j]_stationarity`` relative to its
        terms and ``follower[j]_kkt_stationarity`` over :math:`\max(1, |J^j|)`;
        for the believed ones in the leader's problem only the latter, as
        ``belief[j]_stationarity`` (their "cost" scaling); and
        ``{prefix}[j]_kkt_feasibility`` (its rows over :math:`\max(1, |J^j|)`),
        ``{prefix}[j]_complementarity`` (:math:`\max |\lambda \circ g|`
        relative to :math:`\max(1, |\lambda| |g|)`, as :meth:`complementarity`:
        absolute, it would fail on the large multipliers of unstable games); on
        a NonlinearGame also ``{prefix}[j]_second_order``
        (:class:`~stackopt.backends.casadi.checks.SecondOrder`).
        """
        if not self._systems:
            return {}
        if self._checks is None:
            import casadi as ca

            parts = [(fs.grad, ca.vec(fs.LAM * fs.g), ca.vec(fs.h), ca.vec(fs.g), fs.cost,
                      *fs.terms(ca)) for fs in self._systems]
            w_, p = self._lagrangian_parts[:2]
            self._checks = ca.Function("followers_kkt", [w_, p], [v for c in parts for v in c])
            self._check_sizes = [len(c) for c in parts]
        values = [np.asarray(v, dtype=float).ravel() for v in self._checks(w, pval)]
        out: dict[str, float] = {}
        at = 0
        for j, size in enumerate(self._check_sizes):
            grad, comp, h, g, cost, *terms = values[at:at + size]
            at += size
            name = f"{prefix}[{j}]"
            kkt = follower_kkt_residuals(grad, terms, g, h, float(cost[0]), name)
            if prefix == "belief":
                kkt[f"{name}_stationarity"] = kkt.pop(f"{name}_kkt_stationarity")
            out.update(kkt)
            # relative as the homotopy's (complementarity): max(1, |lambda| |g|)
            lam = w[self._lam_slices[j]]
            out[f"{name}_complementarity"] = max_abs(comp) / max(
                1.0, max_abs(lam) * max_abs(g))
        for j, r in enumerate(self.second_order(w, pval)):
            if r is not None:
                out[f"{prefix}[{j}]_second_order"] = r
        return out

    def plan(self, x0: FloatArray, beliefs: Any, cached: bool,
             schedule: tuple[float, ...] = (), w0: FloatArray | None = None,
             homotopy_log: IterationLog | None = None,
             tol: float = DEFAULT_TOL) -> Strategy:
        """The leader's plan and the anticipated play, as a stacked :class:`~.strategy.Strategy`.

        Its ``leader_residuals`` are the leader NLP's KKT residuals
        (:meth:`leader_residuals`; from the linear system on the equality-QP
        path) and, in the general formulation, the believed followers' own
        (:meth:`follower_residuals`, as ``belief[j]_...``), graded with the
        rest: ``optimal`` means what it means with one follower.  ``w0``:
        IPOPT's start (default 0; the equality-QP path's one solution needs none);
        ``homotopy_log``: the homotopy's log (:func:`~stackopt.backends.casadi.homotopy.homotopy`).
        ``tol``: the B-stationarity test's (:func:`~stackopt.backends.casadi.homotopy.homotopy`).
        """
        start = time.perf_counter()
        pval = self.parameters(x0, beliefs)
        solved = None if self.equality_qp is None else self.equality_qp.solve(pval)
        extra: dict[str, Any] = {"build_time": 0.0 if cached else self.build_time,
                                 "cached": cached}
        if solved is not None:
            w, _, residuals = solved
            raw, method = "kkt_solve", "followers_kkt_lu"
        else:
            # k followers' plans need the whole refinement (their Nash response's
            # multipliers off at eps = 1e-8 on bounded followers, measured): always taken
            run = homotopy(self, pval, tuple(schedule) or DEFAULT_SCHEDULE + REFINE_SCHEDULE,
                           w0, homotopy_log, tol)
            w, lam_g, lam_x, raw, log = run.w, run.lam_g, run.lam_x, run.raw, run.log
            method = "followers_kkt_ipopt"
            if not self.mpcc and self.parametric and (raw == "Invalid_Number_Detected"
                                                      or not np.all(np.isfinite(w))):
                raise not_unique("believed", "(the casadi backend's stacked KKT system)", 0.0)
            with np.errstate(all="ignore"):
                residuals = self.leader_residuals(w, pval, lam_g, lam_x)
                residuals.update(self.follower_residuals(w, pval, "belief"))
            run.record(residuals, extra)
            if map_status(raw.split(";")[0]).ok:
                self.check_convexity(w, pval)
            extra["homotopy"] = log
        self.last_plan = w
        x, uL, uF = self.unpack(w, x0)
        stats = SolverStats("casadi", method=method, raw_status=raw, extra=extra)
        stats.solve_time = time.perf_counter() - start
        return Strategy(OPEN_LOOP, stats, u_leader=uL, x=x, u_follower=uF,
                        leader_residuals=residuals,
                        status=map_status(raw.split(";")[0] if solved is None
                                          else "Solve_Succeeded"))


__all__ = ["FollowersProblem", "bound_rows"]
