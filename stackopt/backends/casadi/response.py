r"""The casadi backend's follower responses: each follower's own problem at a fixed plan.

One class for 1 and k followers: :class:`OwnProblem` is follower j's
problem given the leader's plan and the other followers' controls, a plain
NLP (not its KKT system), built from the same symbols as the leader's NLP
(:func:`~stackopt.backends.casadi.nlp.follower_system`).  With one follower
(k = 1, no others) it is the TRUE follower's best response to a plan
(:meth:`FollowerResponses.follower_response`, the realized play of
:func:`~stackopt.pipeline.realize_convex.realize_convex` and the sensitivities of
:mod:`~stackopt.backends.casadi.sensitivity`); with k followers it is the
grade's per-follower optimality check, and their joint Nash response at a
plan is the believed followers' stacked KKT system
(:meth:`~stackopt.backends.casadi.nash.NashResponse.respond`).

Why two algorithms at a fixed plan.  One follower's response is an
optimization, :math:`\min_{u^F} J^F` given the plan: IPOPT on that NLP
descends its cost, so it ends at a local minimum (on a NonlinearGame a
stationary point it started at is left along negative curvature,
:meth:`FollowerResponses.follower_response`), in one solve, with IPOPT's
multipliers the follower's costates (the starts and the sensitivities read
them).  k followers' Nash response is an equilibrium: each minimizes its
own cost given the others', and no one objective has the equilibria as its
minima (the sum of the costs does not: its minimizer is the followers'
cooperative optimum), so it is the stacked KKT system solved as equations
with complementarity, an exact penalty, then the smoothed Fischer-Burmeister
system.  With k = 1 that system is the follower's KKT system: solving it
so would not descend the cost (a saddle or a maximum of a non-convex
follower is a root as well, and the escapes have no cost to compare),
would return the polished complementarity point instead of IPOPT's
minimizer (other last digits), and would cost a penalty solve, a polish
and, when the penalty stalls, the Fischer-Burmeister schedule, where the
optimization is one IPOPT solve.  The two problems therefore keep their
own solves; both are built from the same symbols
(:func:`~stackopt.backends.casadi.nlp.follower_system`).

:class:`FollowerResponses` is the backend's part that solves them, with the
compiled-problem caches (:class:`~stackopt.backends.casadi.kkt.CasadiKKTBackend`
derives from it).
"""

from __future__ import annotations

import time
from functools import partial
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ...cache import LRUCache
from ...exceptions import GameError
from ...games.lqgame import LQGame
from ...games.nonlinear import BufferedFunction, NonlinearGame
from ...games.player import PlayerModel
from ...residuals import of_cost
from ...result import Status
from ...strategy import Responder
from .checks import exact_convexity
from .conic_response import ConicResponse
from .followers import FollowersProblem
from .nlp import (
    FollowerSystem,
    Layout,
    OLGame,
    Symbols,
    as_open_loop,
    bounded_followers_game,
    bounds_only,
    follower_system,
    game_key,
    param_values,
    parametric,
)
from .solver import (
    CACHE_SIZE,
    FloatArray,
    build_nlpsol,
    convex_key,
    follower_kkt_residuals,
    general_key,
    map_status,
    max_abs,
    model_key,
    options_key,
    run_solver,
)

#: A TRUE follower's response from the anticipated play whose worst KKT residual is
#: above this is solved again from IPOPT's default start (``FollowerResponses.responder``).
RETRY_RESIDUAL = 1e-9

#: ``OwnProblem.polish``: a follower row within this of 0, relative to max(1, \|w\|),
#: is active.
ACTIVE_ROW = 1e-5
#: ``OwnProblem.polish``: an active row whose multiplier is below this, relative to
#: max(1, \|lambda\|), may be degenerate, and the response is re-solved on its active set.
DEGENERATE_MULTIPLIER = 1e-3
#: ``OwnProblem.polish``: a row whose equality multiplier is below minus this (relative)
#: was not active, and is freed.
SIGN_TOL = 1e-9
#: ``OwnProblem.polish``: the most rounds of freeing rows.
POLISH_ROUNDS = 3

#: A follower response whose second-order residual exceeds this is a saddle (or a
#: maximum) to leave: the residual is exactly 0 at a strict local minimum, and of
#: the order of rounding on a flat direction.
SADDLE = 1e-8
#: Escapes from a saddle of the follower's problem, and the step along its direction
#: of negative curvature, relative to ``max(1, |u^F|)`` (see follower_response).
ESCAPES = 3
ESCAPE_STEP = 0.1

#: The TRUE follower's KKT residuals a response reports (:meth:`FollowerResponses.responder`):
#: ``follower_stationarity`` relative to its terms, the rest of its solve's KKT rows in the
#: "cost" scaling (:data:`~stackopt.residuals.RESIDUALS`).
KKT_RESIDUALS = ("follower_stationarity", "follower_kkt_stationarity",
                 "follower_kkt_feasibility", "complementarity", "dual_feasibility")


class OwnProblem:
    r"""Follower j's own problem at a fixed plan and the others' controls, built once.

    .. math::

        \min_{u^j, x}\ J^j \quad \text{s.t.}\quad x_{t+1} = f_t(x_t, u^L_t, u^1_t,
        \dots, u^k_t),\ g^j_t \le 0,\ h^j_t = 0,

    the plan and the others' controls parameters: a plain NLP (IPOPT), NOT
    the follower's KKT system.  Its cost, rows and dynamics are those of
    :func:`~stackopt.backends.casadi.nlp.follower_system`; IPOPT's multipliers
    of these rows are exactly :math:`p_{t+1}`, :math:`\lambda_t` and
    :math:`\nu_t` of its Lagrangian.  Convex followers: the global optimum;
    on a NonlinearGame a local one, near the start.

    Parameters
    ----------
    game : ConvexGame or NonlinearGame
    j : int
        Which follower (0 with one follower).
    model : PlayerModel
        The responding model.
    name : str
        Its name in error messages.
    parametric : bool
        Its quadratic weights as NLP parameters
        (:func:`~stackopt.backends.casadi.nlp.parametric`).
    check_hessian : bool
        Build its convexity check (:class:`~stackopt.backends.casadi.checks.Convexity`).
    solver_options : dict
        IPOPT options.
    built : (Symbols, FollowerSystem), optional
        With one follower, its symbols and system already built with these
        ``parametric`` and ``check_hessian``
        (:meth:`FollowerResponses.follower_system_of`).
    """

    def __init__(self, game: OLGame, j: int, model: PlayerModel, name: str, parametric: bool,
                 check_hessian: bool, solver_options: dict[str, Any],
                 built: tuple[Symbols, FollowerSystem] | None = None) -> None:
        import casadi as ca

        start = time.perf_counter()
        T, n, mL, ms = game.horizon, game.n, game.m_leader, game.m_followers
        self.models = (model,)
        if built is None:
            sym = Symbols.of(ca, game, [parametric and i == j for i in range(len(ms))])
            fs = follower_system(ca, game, model, name, sym, check_hessian, own=j)
        else:
            sym, fs = built[0], built[1].named(name)
        self.ng, self.nh = fs.ng, fs.nh
        self.layout = Layout({"X": (n, T), "UF": (ms[j], T)})
        w = ca.vertcat(ca.vec(sym.X), ca.vec(sym.controls[j]))
        others = [ca.vec(U) for i, U in enumerate(sym.controls) if i != j]
        p = ca.vertcat(sym.x0, ca.vec(sym.UL), *others, sym.parameters(ca))
        g_all = ca.vertcat(ca.vec(fs.dyn), ca.vec(fs.g), ca.vec(fs.h))
        self.nd = n * T
        self.solver = build_nlpsol(ca, f"stackopt_follower_{j}", {"x": w, "p": p, "f": fs.cost,
                                                                 "g": g_all},
                                   solver_options, warm=False)
        mult = ca.vertcat(ca.vec(fs.P), ca.vec(fs.LAM), ca.vec(fs.NU))
        self._rows = (w, p, g_all)
        self._affine: Any = None
        # buffered: read after every response, where ``Function.__call__``'s conversions
        # cost more than the evaluations
        self.kkt = BufferedFunction("follower_kkt", [w, p, mult],
                                    [fs.grad, ca.vec(fs.g), ca.vec(fs.h), *fs.terms(ca)])
        self.cost_function = BufferedFunction("follower_cost", [w, p], [fs.cost])
        self.last_run: dict[str, Any] = {}
        self.convexity = fs.convexity
        self.second_order = fs.second_order
        self.curvature = fs.curvature
        self.lbg = np.concatenate([np.zeros(self.nd), np.full(self.ng * T, -np.inf),
                                   np.zeros(self.nh * T)])
        self.ubg = np.zeros(self.lbg.size)
        self.j, self.ms, self.parametric = j, ms, parametric
        self.n, self.mL, self.T = n, mL, T
        #: where the model's weights start in the parameters (after x0, the plan, the others)
        self.weights_at = n + T * (mL + sum(ms) - ms[j])
        self.build_time = time.perf_counter() - start

    def infeasibility(self, pvals: list[FloatArray]) -> list[float] | None:
        r"""The least violation of the rows at each of ``pvals``, by one LP; None where not affine.

        Where the rows :math:`r(w) = A_k w + b_k` at parameters :math:`p_k`
        (dynamics, :math:`g \le 0`, :math:`h = 0`, bounds
        :math:`\ell \le r \le u`) are affine in the problem's variables
        :math:`w` (states and the follower's controls), the LP

        .. math::

            \min_{w_k,\ t_k \ge 0}\ \sum_k t_k \quad\text{s.t.}\quad
            \ell - t_k \le A_k w_k + b_k \le u + t_k

        (HiGHS, exact up to its tolerances; its blocks are independent, so
        each :math:`t_k^\star` is that block's own minimum) gives the least
        largest violation of any play at each :math:`p_k`: 0 exactly when the
        response problem there is feasible.  One LP for all: its setup costs
        more than its solve at this size.  None where the rows are not affine
        (the test and the function of :math:`(A, b)` are built when first asked
        for) or the LP fails.
        """
        import casadi as ca
        from scipy.linalg import block_diag
        from scipy.optimize import linprog

        if self._affine is None:
            w, p, g = self._rows
            self._affine = ca.Function(
                "follower_rows_affine", [p],
                [ca.densify(ca.jacobian(g, w)), ca.substitute(g, w, ca.DM.zeros(w.shape))]) \
                if ca.is_linear(g, w) else False
        if self._affine is False:
            return None
        up, lo = np.isfinite(self.ubg), np.isfinite(self.lbg)
        blocks, rhs = [], []
        for pval in pvals:
            A, b = (np.asarray(v, dtype=float) for v in self._affine(pval))
            b = b.ravel()
            # [w_k, t_k]: A w - t <= u - b on the finite upper bounds, -A w - t <= b - l
            blocks.append(np.block([[A[up], -np.ones((int(up.sum()), 1))],
                                    [-A[lo], -np.ones((int(lo.sum()), 1))]]))
            rhs.append(np.concatenate([self.ubg[up] - b[up], b[lo] - self.lbg[lo]]))
        nw = blocks[0].shape[1]
        cost = np.tile(np.r_[np.zeros(nw - 1), 1.0], len(pvals))
        bounds = ([(None, None)] * (nw - 1) + [(0.0, None)]) * len(pvals)
        lp = linprog(cost, A_ub=block_diag(*blocks), b_ub=np.concatenate(rhs), bounds=bounds,
                     method="highs")
        return [float(t) for t in lp.x[nw - 1::nw]] if lp.status == 0 else None

    def polish(self, w: FloatArray, pval: FloatArray, lam_g: FloatArray
               ) -> tuple[FloatArray, FloatArray]:
        r"""IPOPT's response re-solved on its active set where complementarity is degenerate.

        At a row both active and with a small multiplier an interior point
        ends about :math:`\sqrt{\mu}` off (1e-6 in the variables at IPOPT's
        tol 1e-12), where a strictly complementary row is exact to the
        tolerance.  Only there (an active row, :math:`-g_i \le`
        :data:`ACTIVE_ROW` :math:`\max(1, |w|)`, whose multiplier is below
        :data:`DEGENERATE_MULTIPLIER` :math:`\max(1, |\lambda|)`) the active
        rows are re-solved as equalities and the others left out (an
        interior point's barrier would keep a row near its bound
        :math:`\sqrt{\mu}` off again), warm, a primal-dual active-set step:
        a row whose equality multiplier has the wrong sign (:math:`< -`
        :data:`SIGN_TOL` :math:`\max(1, |\lambda|)`) was not active and is
        freed, at most :data:`POLISH_ROUNDS` times.  The point is kept when
        IPOPT succeeds, every row holds, the signs are right and the
        complementarity is no worse than the interior point's (redundant
        active rows leave the multipliers free); else IPOPT's point stays.
        """
        ng = self.ng * self.T
        if not ng:
            return w, lam_g
        rows = slice(self.nd, self.nd + ng)
        g = np.asarray(self.kkt(w, pval, lam_g)[1], dtype=float).ravel()
        lam = lam_g[rows]
        scale = max(1.0, float(np.max(np.abs(w), initial=0.0)))
        lam_scale = max(1.0, float(np.max(np.abs(lam), initial=0.0)))
        active = -g <= ACTIVE_ROW * scale
        if not np.any(active & (lam <= DEGENERATE_MULTIPLIER * lam_scale)):
            return w, lam_g
        for _ in range(POLISH_ROUNDS):
            # the active rows as equalities, the others left out (checked after)
            lbg, ubg = self.lbg.copy(), self.ubg.copy()
            lbg[rows] = np.where(active, 0.0, -np.inf)
            ubg[rows] = np.where(active, 0.0, np.inf)
            sol = run_solver(self.solver, "the follower's response (polish)", x0=w, p=pval,
                              lam_g0=lam_g, lbg=lbg, ubg=ubg)
            if not map_status(str(self.solver.stats().get("return_status"))).ok:
                break
            wp, lp = np.asarray(sol["x"]).ravel(), np.asarray(sol["lam_g"]).ravel()
            wrong = active & (lp[rows] < -SIGN_TOL * lam_scale)
            if not np.any(wrong):
                gp = np.asarray(self.kkt(wp, pval, lp)[1], dtype=float).ravel()
                # more active rows than the point needs (LICQ fails) leave the equality
                # multipliers undetermined, and IPOPT's can be huge: kept only when the
                # complementarity is no worse than the interior point's
                if float(np.max(gp, initial=0.0)) <= 1e-12 * scale and \
                        max_abs(lp[rows] * gp) <= max(max_abs(lam * g), 1e-14 * lam_scale):
                    return wp, lp
                break
            active &= ~wrong
        return w, lam_g

    def parameters(self, x0: FloatArray, u_leader: FloatArray, model: PlayerModel,
                   controls: Any = ()) -> FloatArray:
        """The NLP's parameters: x0, the plan, the others' controls (row by row), the weights.

        ``model``: the responding model (its weights, when parametric: a cached
        problem serves every model of its structure); ``controls``: every
        follower's (T, m_i) controls (follower j's own entry is not read; none
        with one follower).
        """
        others = [np.asarray(u, dtype=float).ravel() for i, u in enumerate(controls)
                  if i != self.j]
        return np.concatenate([x0, np.asarray(u_leader, dtype=float).ravel(), *others,
                               param_values(model, self.parametric)])

    def _stacked(self, w: FloatArray, pval: FloatArray) -> FloatArray:
        """Every follower's controls at ``w`` (this one's) and ``pval`` (the others'), vec'ed."""
        T, at = self.T, self.n + self.T * self.mL
        blocks = []
        for i, m in enumerate(self.ms):
            if i == self.j:
                blocks.append(w[self.layout.slices()["UF"]].reshape(T, m))
            else:
                blocks.append(pval[at:at + T * m].reshape(T, m))
                at += T * m
        return np.hstack(blocks).ravel()

    def check_convexity(self, w: FloatArray, pval: FloatArray) -> None:
        """Check the follower's convexity around the solution ``w`` (no-op when exact)."""
        if self.convexity is not None:
            b = self.layout.unpack(w)
            k = self.n + self.T * self.mL
            self.convexity.check(pval[:self.n], b["X"], pval[self.n:k].reshape(self.T, self.mL),
                                 b["UF"], pval[self.weights_at:])

    def second_order_residual(self, w: FloatArray, pval: FloatArray,
                              mult: FloatArray) -> dict[str, Any]:
        r"""``follower_second_order`` of a response (nonlinear dynamics only).

        See :class:`~stackopt.backends.casadi.checks.SecondOrder`;
        :math:`\lambda_{\min}` is reported as ``follower_min_curvature`` and
        its direction in :math:`u^F` as ``follower_descent`` (in the response
        report, not graded).
        """
        if self.second_order is None:
            return {}
        r, low, down = self.second_order.evaluate(*self._curvature_args(w, pval, mult))
        return {"follower_second_order": r, "follower_min_curvature": low,
                "follower_descent": down.reshape(self.T, -1)}

    def unique(self, w: FloatArray, pval: FloatArray, mult: FloatArray) -> bool:
        """Whether the response ``w`` is a strict local minimum (the only one if convex).

        :meth:`~stackopt.backends.casadi.checks.SecondOrder.strict` on the
        Hessian of the follower's Lagrangian, its multipliers ``mult``.
        """
        assert self.curvature is not None
        return self.curvature.strict(*self._curvature_args(w, pval, mult))

    def _curvature_args(self, w: FloatArray, pval: FloatArray, mult: FloatArray
                        ) -> tuple[FloatArray, ...]:
        sl = self.layout.slices()
        k, ng = self.n + self.T * self.mL, self.ng * self.T
        return (pval[:self.n], w[sl["X"]], pval[self.n:k], self._stacked(w, pval),
                pval[self.weights_at:], mult[:self.nd], mult[self.nd:self.nd + ng],
                mult[self.nd + ng:])

    def best_cost(self, x0: FloatArray, u_leader: FloatArray, controls: Any,
                  states: FloatArray, guesses: Any = ()) -> tuple[float, str]:
        """The optimal cost and IPOPT's status, started from the play (``states``, controls).

        ``guesses``: more starts (each (states, follower j's controls)); the
        lowest cost of the successful solves is returned (a non-convex
        follower's better local minimum shows as an optimality gap).
        """
        j = self.j
        pval = self.parameters(x0, u_leader, self.models[0], controls)
        best, raw = float("inf"), "not_run"
        for k, (xs, u) in enumerate([(states, controls[j]), *guesses]):
            start = np.concatenate([np.asarray(xs)[1:].ravel(), np.asarray(u).ravel()])
            if not np.all(np.isfinite(start)):
                start = np.zeros(start.size)
            out = run_solver(self.solver, f"follower[{j}]'s best response", x0=start, p=pval,
                              lbg=self.lbg, ubg=self.ubg)
            status = str(self.solver.stats().get("return_status", "unknown"))
            if k == 0:
                raw = status   # the solve from the play decides the status
            if map_status(status).ok:
                best = min(best, float(out["f"]))
        return best, raw


def best_response_cost(game: Any, j: int, u_leader: FloatArray, controls: Any,
                       x0: FloatArray, solver_options: dict[str, Any]) -> tuple[float, str]:
    r"""Follower j's optimal cost given the plan and the others' controls: (cost, raw status).

    Its own convex QP (bounds as variable bounds), NOT its KKT system: the
    states and its controls as IPOPT's variables, the others' inputs a fixed
    drive :math:`d_t = B^L u^L_t + \sum_{i \ne j} B^i u^i_t`.  The grade's
    per-follower check (:func:`stackopt.pipeline.realize_convex.realize_convex`).
    """
    import casadi as ca

    T, n = game.horizon, game.n
    model, m = game.followers[j], game.m_followers[j]
    cost = model.quadratic
    drive = u_leader @ np.asarray(game.B_leader).T + sum(
        u @ np.asarray(B).T for i, (B, u) in enumerate(zip(game.B_followers, controls))
        if i != j)
    X, U = ca.MX.sym("X", n, T), ca.MX.sym("U", m, T)
    before = ca.horzcat(ca.DM(x0), X[:, :T - 1])
    dyn = ca.mtimes(np.asarray(game.A), before) + ca.mtimes(
        np.asarray(game.B_followers[j]), U) + ca.DM(drive.T) - X
    f = (ca.dot(before, ca.mtimes(cost.Q, before)) + ca.dot(U, ca.mtimes(cost.R, U))
         + ca.bilin(cost.Q_terminal, X[:, T - 1], X[:, T - 1]))
    w = ca.vertcat(ca.vec(X), ca.vec(U))
    solver = build_nlpsol(ca, "stackopt_follower_best_response",
                     {"x": w, "f": f, "g": ca.vec(dyn)}, solver_options, warm=False)
    lbx, ubx = np.full(w.numel(), -np.inf), np.full(w.numel(), np.inf)
    lbx[n * T:], ubx[n * T:] = np.tile(model.lower(m), T), np.tile(model.upper(m), T)
    out = run_solver(solver, f"follower[{j}]'s best response", x0=np.zeros(w.numel()),
                      lbx=lbx, ubx=ubx, lbg=0.0, ubg=0.0)
    return float(out["f"]), str(solver.stats().get("return_status", "unknown"))


class FollowerResponses:
    """The casadi backend's follower responses at a fixed plan, and its compiled-problem caches.

    ``_leader_cache`` holds the leaders' NLPs (two-player and k-follower),
    ``_response_cache`` the followers' own problems (:class:`OwnProblem`).
    """

    def __init__(self) -> None:
        self._leader_cache: LRUCache[Any] = LRUCache(CACHE_SIZE)
        self._response_cache: LRUCache[OwnProblem] = LRUCache(CACHE_SIZE)
        self._game_cache: LRUCache[tuple[Any, Any, tuple[OLGame, PlayerModel]]] = \
            LRUCache(CACHE_SIZE)
        self._system_cache: LRUCache[tuple[Any, Any, Symbols, FollowerSystem]] = \
            LRUCache(CACHE_SIZE)

    def follower_system_of(self, game: OLGame, model: PlayerModel, name: str,
                           hessians: bool) -> tuple[Symbols, FollowerSystem]:
        """One follower's symbols and system, built once for its leader NLP and its response.

        :func:`~stackopt.backends.casadi.nlp.follower_system` of ``model`` in
        ``game`` (one follower; its weights parameters where
        :func:`~stackopt.backends.casadi.nlp.parametric`; its convexity check
        built where ``hessians``), kept by what it depends on: the leader's NLP
        against a belief and the response problem of the TRUE follower that
        is that very model share one symbolic build.  Its convexity check's
        messages name ``name``.
        """
        import casadi as ca

        weights = parametric(model)
        key = (game_key(game, game.leader, model), model_key(game.leader, False),
               model_key(model, weights), hessians)

        def build() -> tuple[Any, Any, Symbols, FollowerSystem]:
            sym = Symbols.of(ca, game, (weights,))
            # the model and the game held: the ids in the key stay theirs
            return (model, game, sym, follower_system(ca, game, model, name, sym, hessians))

        (_, _, sym, fs), _ = self._system_cache.get_or_build(key, build)
        return sym, fs.named(name)

    def open_loop(self, game: Any, belief: Any) -> tuple[OLGame, PlayerModel]:
        """:func:`~stackopt.backends.casadi.nlp.as_open_loop`, kept for an LQGame.

        An LQGame's exact ConvexGame (its models validated and bound, a
        fifth of a small re-solve) is built once per game and belief; the
        entry holds both, so their ids, its key, stay theirs.
        """
        if not isinstance(game, LQGame):
            return as_open_loop(game, belief)
        entry, _ = self._game_cache.get_or_build(
            (id(game), id(belief)), lambda: (game, belief, as_open_loop(game, belief)))
        return entry[2]

    def response_problem(self, game: OLGame, follower: PlayerModel,
                         check_convexity: bool = True,
                         solver_options: dict[str, Any] | None = None
                         ) -> tuple[OwnProblem, bool]:
        """The built (cached) NLP of the follower's best response to a leader plan."""
        opts = dict(solver_options or {})
        weights = parametric(follower)
        check_hessian = check_convexity and not exact_convexity(follower) \
            and not isinstance(game, NonlinearGame)
        key = (game_key(game, follower), model_key(follower, weights), check_hessian,
               options_key(opts))
        return self._response_cache.get_or_build(key, lambda: OwnProblem(
            game, 0, follower, "follower", weights, check_hessian, opts,
            self.follower_system_of(game, follower, "follower", check_hessian)))

    def response_solution(self, game: OLGame, u_leader: ArrayLike, x0: ArrayLike,
                          follower: PlayerModel | None = None, *, check_convexity: bool = True,
                          solver_options: dict[str, Any] | None = None,
                          initial_guess: ArrayLike | None = None, cost_only: bool = False
                          ) -> tuple[OwnProblem, FloatArray, FloatArray, FloatArray,
                                     FloatArray, Status]:
        r"""The follower's NLP at a fixed plan, solved: the one solve of every response.

        :meth:`follower_response` and the sensitivities
        (:mod:`stackopt.backends.casadi.sensitivity`) both call it.  A solve
        read for its cost only (``cost_only``, a re-solve of the global check)
        is neither polished (:meth:`OwnProblem.polish` moves the cost by far
        less than the tolerance) nor checked for convexity at its point (the
        played response is).

        Returns
        -------
        problem : the built (cached) response NLP
        w, p, lam_g, lam_x : ndarray
            IPOPT's solution, the parameter vector and the multipliers.
        status : Status
        """
        follower = game.check_belief(follower, "follower")
        if follower.follower_cones:
            raise GameError("the follower's NLP at a fixed plan (and the sensitivities) does "
                            "not take follower_cones: its response is a conic program "
                            "(follower_response)")
        x0v = game.check_x0(x0)
        T, mL, mF = game.horizon, game.m_leader, game.m_follower
        uL = np.asarray(u_leader, dtype=float)
        if uL.shape != (T, mL) or not np.all(np.isfinite(uL)):
            raise GameError(f"u_leader must be a finite array of shape ({T}, {mL}), got "
                            f"shape {uL.shape}")
        prob, cached = self.response_problem(game, follower, check_convexity, solver_options)
        pval = prob.parameters(x0v, uL, follower)
        w_init = np.zeros(prob.layout.total)
        if initial_guess is not None:
            guess = np.asarray(initial_guess, dtype=float).reshape(T, mF)
            if np.all(np.isfinite(guess)):
                with np.errstate(all="ignore"):
                    xs = game.rollout(x0v, uL, guess)[1:]
                if np.all(np.isfinite(xs)):
                    w_init = np.concatenate([xs.ravel(), guess.ravel()])
        start = time.perf_counter()
        sol = run_solver(prob.solver, "the follower's response", x0=w_init,
                          p=pval, lbg=prob.lbg, ubg=prob.ubg)
        stats = prob.solver.stats()
        prob.last_run = {"raw_status": str(stats.get("return_status", "unknown")),
                         "iterations": stats.get("iter_count"), "build_time": prob.build_time,
                         "cached": cached, "solve_time": time.perf_counter() - start}
        status = map_status(prob.last_run["raw_status"])
        w, lam_g = np.asarray(sol["x"]).ravel(), np.asarray(sol["lam_g"]).ravel()
        if status.ok and not cost_only:
            w, lam_g = prob.polish(w, pval, lam_g)
            prob.check_convexity(w, pval)
        return prob, w, pval, lam_g, np.asarray(sol["lam_x"]).ravel(), status

    def follower_response(self, game: OLGame, u_leader: ArrayLike, x0: ArrayLike,
                          follower: PlayerModel | None = None, *, check_convexity: bool = True,
                          solver_options: dict[str, Any] | None = None,
                          initial_guess: ArrayLike | None = None, cost_only: bool = False
                          ) -> tuple[FloatArray, Status, dict[str, Any]]:
        r"""The follower's best response to a whole leader plan (its own convex NLP).

        Parameters
        ----------
        game : ConvexGame
        u_leader : array_like, shape (T, m_L)
            The announced plan.
        x0 : array_like, shape (n,)
        follower : PlayerModel, optional
            The responding model; default the TRUE follower ``game.follower``.
            With a sequence of followers: one model per follower (None: that
            TRUE follower), and the response is their Nash response to the
            plan, stacked (T, sum m_j) (no saddle escapes; ``initial_guess``
            is not used).
        check_convexity : bool
            Check the follower's convexity in its own controls (non-quadratic followers).
        solver_options : dict, optional
            IPOPT options.
        initial_guess : array_like, shape (T, m_F), optional
            Where IPOPT starts (its states rolled out from it); default zeros.
        cost_only : bool
            A response read for its cost only (see :meth:`response_solution`);
            default False.

        Returns
        -------
        u_follower : ndarray, shape (T, m_F)
            NaN unless the status is ok.
        status : Status
        report : dict
            ``raw_status``, ``iterations``, ``build_time``, ``cached``, ``solve_time``,
            ``x`` (the NLP's states, (T+1, n)), ``multipliers`` (IPOPT's, of the
            dynamics, inequality and equality rows), ``cost`` and the KKT residuals
            of :data:`KKT_RESIDUALS` (``follower_stationarity`` relative to its
            terms, the others over :math:`\max(1, |J^F|)`:
            :func:`~stackopt.backends.casadi.solver.follower_kkt_residuals`).  On a
            NonlinearGame also ``follower_second_order``, ``follower_min_curvature``
            and ``escapes`` (see below).

        Notes
        -----
        On a NonlinearGame a stationary point that is not a local minimum (a
        solve started at a saddle ends there: its gradient vanishes) is left
        along its direction of negative curvature, both ways, by a step of
        ``ESCAPE_STEP`` ``* max(1, |u^F|)``, and the follower's problem is
        re-solved from there, at most :data:`ESCAPES` times; the cheapest
        local minimum found is returned.
        """
        if getattr(game, "has_follower_sequence", False):
            return self._followers_response(game, u_leader, x0, follower, check_convexity,
                                            solver_options)
        model = game.check_belief(follower, "follower")
        if model.follower_cones:
            return self._conic_response(game, u_leader, x0, model)
        uF, status, report = self._response_once(game, u_leader, x0, follower,
                                                 check_convexity, solver_options, initial_guess,
                                                 cost_only)
        escapes = 0
        while status.ok and report.get("follower_second_order", 0.0) > SADDLE \
                and escapes < ESCAPES:
            escapes += 1
            down = report["follower_descent"]
            step = ESCAPE_STEP * max(1.0, float(np.max(np.abs(uF)))) \
                / max(float(np.max(np.abs(down))), float(np.finfo(float).tiny))
            tried = [self._response_once(game, u_leader, x0, follower, check_convexity,
                                         solver_options, uF + sign * step * down)
                     for sign in (1.0, -1.0)]
            ok = [r for r in tried if r[1].ok]
            if not ok:
                break
            uF, status, report = min(ok, key=lambda r: float(r[2]["cost"]))
        report["escapes"] = escapes
        return uF, status, report

    def _conic_response(self, game: OLGame, u_leader: ArrayLike, x0: ArrayLike,
                        model: PlayerModel) -> tuple[FloatArray, Status, dict[str, Any]]:
        """:meth:`follower_response` of a follower with cones: its conic program by Clarabel.

        :class:`~stackopt.backends.casadi.conic_response.ConicResponse`, built
        once per game and model (kept with the leaders' NLPs).
        """
        T, mL = game.horizon, game.m_leader
        uL = np.asarray(u_leader, dtype=float)
        if uL.shape != (T, mL) or not np.all(np.isfinite(uL)):
            raise GameError(f"u_leader must be a finite array of shape ({T}, {mL}), got "
                            f"shape {uL.shape}")
        key = ("conic_response", game_key(game, model), model_key(model, False))
        prob, cached = self._leader_cache.get_or_build(key, lambda: ConicResponse(game, model))
        uF, status, report = prob.respond(game.check_x0(x0), uL)
        report["cached"] = cached
        return uF, status, report

    def _response_once(self, game: OLGame, u_leader: ArrayLike, x0: ArrayLike,
                       follower: PlayerModel | None, check_convexity: bool,
                       solver_options: dict[str, Any] | None,
                       initial_guess: ArrayLike | None, cost_only: bool = False
                       ) -> tuple[FloatArray, Status, dict[str, Any]]:
        """One solve of :meth:`follower_response` from ``initial_guess``."""
        prob, w, pval, mult, _, status = self.response_solution(
            game, u_leader, x0, follower, check_convexity=check_convexity,
            solver_options=solver_options, initial_guess=initial_guess, cost_only=cost_only)
        T, mF = game.horizon, game.m_follower
        report: dict[str, Any] = dict(prob.last_run)
        if not status.ok:
            return np.full((T, mF), np.nan), status, report
        stat, g, h, *terms = (np.asarray(v, dtype=float).ravel()
                              for v in prob.kkt(w, pval, mult))
        lam = mult[prob.nd:prob.nd + prob.ng * T]
        cost = float(prob.cost_function(w, pval)[0].reshape(()))
        report.update(follower_kkt_residuals(stat, terms, g, h, cost))
        report["complementarity"] = of_cost(max_abs(lam * g), cost)
        report["dual_feasibility"] = of_cost(float(np.max(-lam, initial=0.0)), cost)
        report.update(prob.second_order_residual(w, pval, mult))
        report["cost"] = cost
        blocks = prob.layout.unpack(w)
        report["x"] = np.vstack([pval[:game.n], blocks["X"]])
        # The multipliers of the dynamics, inequality and equality rows: the costates
        # p_1..p_T, lambda and nu of the follower's Lagrangian (time-major).
        report["multipliers"] = mult
        if prob.convexity is not None and prob.convexity.exact and not cost_only:
            # checked on constant Hessians: the response is the follower's global minimum
            report["convexity"] = "exact"
        if prob.curvature is not None:
            # evaluated (a Hessian) only where the response's uniqueness decides the play
            report["unique"] = partial(prob.unique, w, pval, mult)
        return blocks["UF"], status, report

    def responder(self, game: OLGame, check_convexity: bool,
                  solver_options: dict[str, Any], cost_only: bool = False) -> Responder:
        r"""The TRUE follower's convex solve for :func:`~.realize_convex.realize_convex`.

        Its KKT residuals are those of :data:`KKT_RESIDUALS`, each in its
        scaling of the schema (:meth:`follower_response`).  ``cost_only``: the
        re-solves of the global check (:func:`~stackopt.strategy.best_from_starts`), read
        for their costs: not polished, not checked at their points and not
        retried (a failed start is left out of the minimum).
        """
        def solve(u_leader: FloatArray, x0: FloatArray, guess: FloatArray | None
                  ) -> tuple[FloatArray, Status, dict[str, Any], dict[str, float]]:
            uF, status, report = self.follower_response(
                game, u_leader, x0, check_convexity=check_convexity,
                solver_options=solver_options, initial_guess=guess, cost_only=cost_only)
            checked = {k: float(report[k]) for k in KKT_RESIDUALS} if status.ok else {}
            if "follower_second_order" in report:  # relative already (SecondOrder)
                checked["follower_second_order"] = float(report["follower_second_order"])
            return uF, status, report, checked

        def respond(u_leader: FloatArray, x0: FloatArray, guess: FloatArray | None
                    ) -> tuple[FloatArray, FloatArray, Status, dict[str, float], dict[str, Any]]:
            uF, status, report, checked = solve(u_leader, x0, guess)
            worst = max(checked.values(), default=0.0)
            if guess is not None and not cost_only and (not status.ok or
                                                        worst > RETRY_RESIDUAL):
                # From the anticipated play IPOPT can fail or end with diverging multipliers
                # (an exact degenerate vertex: its restoration phase stalls, or redundant
                # active rows); its default start is tried, the smaller worst residual kept.
                again = solve(u_leader, x0, None)
                if again[1].ok and (not status.ok or max(again[3].values(), default=0.0)
                                    < worst):
                    uF, status, report, checked = again
            if not status.ok:
                return np.zeros(0), uF, status, {}, report
            return report.pop("x"), uF, status, checked, report

        return respond

    def _followers_problem(self, game: OLGame, models: tuple[PlayerModel, ...],
                           names: list[str], opts: dict[str, Any], check_convexity: bool,
                           bounded: bool) -> tuple[Any, bool]:
        """The (cached) FollowersProblem of ``models`` on a general k-follower game.

        ``bounded``: quadratic players with constant bounds (the weights are
        parameters); else :meth:`FollowersProblem.general`.  Returns the
        problem and whether it was cached.
        """
        if bounded:
            ms = game.m_followers
            key = (convex_key(game, models), options_key(opts))
            return self._leader_cache.get_or_build(key, lambda: FollowersProblem(
                game, [(mo.lower(m), mo.upper(m)) for mo, m in zip(models, ms)], opts))
        key = (general_key(game, models, names, check_convexity), options_key(opts))
        return self._leader_cache.get_or_build(key, lambda: FollowersProblem.general(
            game, models, names, opts, check_convexity))

    def _followers_response(self, game: OLGame, u_leader: ArrayLike, x0: ArrayLike,
                            models: Any, check_convexity: bool,
                            solver_options: dict[str, Any] | None
                            ) -> tuple[FloatArray, Status, dict[str, Any]]:
        """:meth:`follower_response` of a game with k followers: the models' Nash response.

        The modelled followers' stacked KKT system at the fixed plan
        (:meth:`~stackopt.backends.casadi.nash.NashResponse.respond`);
        ``models`` has one entry per follower (None: that TRUE follower).
        """
        beliefs = tuple(game.check_beliefs(list(models)))
        x0v = game.check_x0(x0)
        plan = np.asarray(u_leader, dtype=float).reshape(game.horizon, game.m_leader)
        opts = dict(solver_options or {})
        bounded = bounded_followers_game(game) and all(bounds_only(b) for b in beliefs)
        names = [f"follower[{j}]" if b is f else f"belief[{j}]"
                 for j, (b, f) in enumerate(zip(beliefs, game.followers))]
        prob, _ = self._followers_problem(game, beliefs, names, opts, check_convexity, bounded)
        weights = [b.quadratic for b in beliefs] if bounded else list(beliefs)
        with np.errstate(all="ignore"):
            x, uF, raw, comp = prob.nash.respond(x0v, weights, plan)
        status = map_status(raw)
        report = {"raw_status": raw, "x": x, "complementarity": comp}
        if not status.ok:
            return np.full((game.horizon, sum(game.m_followers)), np.nan), status, report
        # the followers' costates and multipliers, in the leader NLP's order (its start)
        report["multipliers"] = prob.nash.last_response[prob.layout.slices()["P0"].start:]
        return np.asarray(uF, dtype=float), status, report


__all__ = ["ACTIVE_ROW", "DEGENERATE_MULTIPLIER", "ESCAPES", "ESCAPE_STEP", "KKT_RESIDUALS",
           "POLISH_ROUNDS", "RETRY_RESIDUAL", "SADDLE", "SIGN_TOL", "FollowerResponses",
           "OwnProblem", "best_response_cost"]
