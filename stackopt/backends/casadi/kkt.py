r"""CasADi backend: the open-loop Stackelberg game with the follower replaced by its KKT system.

Formulation (multiple shooting).  The decision variables are the states
:math:`x_1, \dots, x_T`, both players' controls, and the follower's
multipliers: costates :math:`p_{t+1}` of the dynamics, :math:`\lambda_t \ge 0`
of its inequalities :math:`g_t(x_t, u^F_t) \le 0` (control bounds, affine rows,
convex callables) and :math:`\nu_t` of its affine equalities :math:`h_t = 0`.
With the follower's Lagrangian

.. math::

    \mathcal L^F = \phi^F(x_T) + \sum_{t=0}^{T-1} \Big[\ell^F_t(x_t, u^L_t, u^F_t)
    + p_{t+1}^\top (A_t x_t + B^L_t u^L_t + B^F_t u^F_t - x_{t+1})
    + \lambda_t^\top g_t + \nu_t^\top h_t\Big],

the leader solves

.. math::

    \min\ J^L \quad \text{s.t.}\quad \text{dynamics},\quad
    \nabla_{u^F_t} \mathcal L^F = 0,\ \nabla_{x_{t}} \mathcal L^F = 0\ (t = 1..T),\quad
    g_t \le 0,\ h_t = 0,\ \lambda_t \ge 0,\ \lambda_{t,i}\, g_{t,i} \ge -\varepsilon,

plus its own constraints.  Without follower inequalities this is a smooth
NLP (one IPOPT solve; for LQ data a convex equality-constrained QP).  With
them it is an MPCC, solved by Scholtes' relaxation: IPOPT solves it for a
decreasing schedule of :math:`\varepsilon` (default :data:`DEFAULT_SCHEDULE`, from
:math:`10^{-1}` to :math:`10^{-8}`), each solve warm-started from the previous one.

Status.  IPOPT's ``return_status`` goes through :data:`STATUS_MAP` (the claim);
the backend returns the leader's plan with the leader NLP's KKT residuals
(:meth:`CasadiKKTBackend.solve`), and the shared pipeline
(:func:`stackopt.pipeline.realize.realize_convex`) plays, checks and grades it with the
``tol`` option, as for every backend.  A schedule stopping at a large
:math:`\varepsilon` leaves the belief's complementarity at about that
:math:`\varepsilon`: graded, never a silent success.  Exceptions raised by
casadi (a misspelled IPOPT option, say) are re-raised as
:class:`~stackopt.BackendError`.

The KKT conditions characterize the follower's best response exactly when
its problem is convex in its OWN decision :math:`u^F` (for the given
:math:`x_0` and leader plan; strict convexity is not needed: an LP follower's
KKT conditions are necessary and sufficient too, and a non-unique response
follows the optimistic convention of :mod:`stackopt.pipeline.realize`).  The check is
exact for a quadratic follower with affine constraints (:math:`Q^F, Q^F_T
\succeq 0`, :math:`R^F \succ 0`: Assumption 1 of the paper, validated with
the model); otherwise the Hessians of its cost and nonlinear constraint rows,
composed with the affine map from :math:`u^F` to the states, are checked at
the solution and at seeded points around it (:class:`_Convexity`).  A
non-convex follower raises :class:`~stackopt.GameError` naming the function
and the point, unless ``check_convexity=False``.

Caching.  The NLP (and the IPOPT instance) is built once per game structure
(dynamics, horizon, the leader, the belief's constraint pattern) and re-solved
with :math:`x_0` and, for a quadratic belief, its :math:`Q, R, Q_T` as CasADi
parameters.  A general (non-quadratic) belief is cached per model object.

Nonlinear dynamics.  A :class:`~stackopt.NonlinearGame` is formulated the
same way with its own dynamics :math:`x_{t+1} = f_t(x_t, u^L_t, u^F_t)` in
place of :math:`A_t x_t + B^L_t u^L_t + B^F_t u^F_t` (in the Lagrangian and
the dynamics rows).  Its follower's problem is not convex, so the KKT
conditions only make the anticipated response stationary: the solution is a
local Stackelberg equilibrium, and the convexity check is replaced by a
second-order check of the follower's response (:class:`_SecondOrder`: the
reduced Hessian of its Lagrangian positive definite on the null space of the
dynamics and its active constraints), reported as ``belief_second_order``
(the anticipated response) and ``follower_second_order`` (the TRUE
follower's realized one) and graded with the other residuals.  The TRUE
follower's response is its own NLP solved from the anticipated play (a local
minimum near it; no global check).

The follower in the result.  The TRUE follower's response to the plan is its
own convex problem at fixed :math:`u^L`, solved as a plain NLP by IPOPT (built
once and cached; :meth:`CasadiKKTBackend.responder`), or in closed form for an
unconstrained quadratic follower; the anticipated response is played when it
is optimal for the TRUE follower too (the optimistic convention, see
:mod:`stackopt.pipeline.realize`).

Several followers.  An open-loop game with k followers (an
:class:`~stackopt.LQGame`, a :class:`~stackopt.ConvexGame` or a
:class:`~stackopt.NonlinearGame`) is solved by
:mod:`~stackopt.backends.casadi.followers` (every believed follower's KKT
system stacked, built by :func:`follower_system` with its own controls, and
the leader graded by :func:`leader_kkt_residuals` as here).
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ...cache import LRUCache
from ...exceptions import GameError
from ...games.bilevel import Bilevel
from ...games.convex import ConvexGame, PlayerModel, as_convex
from ...games.lqgame import LQGame, check_int, require_single_follower
from ...games.nonlinear import NonlinearGame, as_nonlinear
from ...residuals import DEFAULT_TOL, check_tol
from ...result import Result, SolverStats, Status
from ...strategy import Responder, Strategy, warn
from ..base import (
    check_options,
    check_warm_start,
    lq_beliefs,
    lq_followers_game,
    plan_lq_followers,
    sample_start,
)
from .nlp import (
    CACHE_SIZE,
    DEFAULT_SCHEDULE,
    IPOPT_DEFAULTS,
    KKT_RESIDUALS,
    OPEN_LOOP,
    STATUS_MAP,
    FloatArray,
    Layout,
    LeaderProblem,
    OLGame,
    Symbols,
    array_key,
    build_nlpsol,
    exact_convexity,
    follower_system,
    leader_kkt_residuals,
    map_status,
    max_abs,
    model_key,
    run_solver,
)

#: A follower response whose second-order residual exceeds this is a saddle (or a
#: maximum) to leave: the residual is exactly 0 at a strict local minimum, and of
#: the order of rounding on a flat direction.
SADDLE = 1e-8
#: Escapes from a saddle of the follower's problem, and the step along its direction
#: of negative curvature, relative to max(1, |u^F|) (see follower_response).
ESCAPES = 3
ESCAPE_STEP = 0.1
#: NonlinearGame: the multistart (seeded, see ``CasadiKKTBackend.solve``) a solve falls
#: back to when its warm and cold starts both end non-ok.
FALLBACK_STARTS = 6


@dataclass
class _Start:
    """A multistart point: a plan, the believed follower's response and its multipliers."""

    u_leader: FloatArray
    u_follower: FloatArray
    multipliers: FloatArray
def _plans(game: OLGame, guess: Any) -> tuple[FloatArray, FloatArray | None]:
    """An initial guess as (u_leader (T, m_L), u_follower (T, m_F) or None), or a GameError."""
    T, mL, mF = game.horizon, game.m_leader, game.m_follower
    uF: Any = None
    uL = guess
    if isinstance(guess, tuple):
        if len(guess) != 2:
            raise GameError(f"initial_guess must be a plan or a pair (u_leader, u_follower), "
                            f"got a tuple of length {len(guess)}")
        uL, uF = guess
    try:
        a = np.asarray(uL, dtype=float)
        b = None if uF is None else np.asarray(uF, dtype=float)
    except (TypeError, ValueError):
        raise GameError("initial_guess must be numeric arrays") from None
    if a.size != T * mL or not np.all(np.isfinite(a)):
        raise GameError(f"initial_guess (u_leader) must be {T * mL} finite numbers (shape "
                        f"({T}, {mL})), got shape {a.shape}")
    if b is not None and (b.size != T * mF or not np.all(np.isfinite(b))):
        raise GameError(f"initial_guess (u_follower) must be {T * mF} finite numbers (shape "
                        f"({T}, {mF})), got shape {b.shape}")
    return a.reshape(T, mL), None if b is None else b.reshape(T, mF)
def _as_game(game: Any, belief: Any) -> tuple[OLGame, PlayerModel]:
    """A NonlinearGame as it is, any other game as a ConvexGame; the checked belief."""
    if isinstance(game, NonlinearGame):
        return as_nonlinear(game, belief)
    return as_convex(game, belief)
def _bounded_followers_game(game: Any) -> bool:
    """A ConvexGame with k followers for casadi_followers (bounds-only quadratic players)."""
    from .followers import bounds_only

    return (isinstance(game, ConvexGame) and game.has_follower_sequence
            and not game.time_varying and bounds_only(game.leader)
            and all(bounds_only(f) for f in game.followers))
def _parametric(model: PlayerModel) -> bool:
    """Whether a model's cost data are NLP parameters: a quadratic cost of the paper's form.

    One built NLP then serves every such belief.  A cost with linear or cross
    terms is a constant of its NLP (keyed by all its arrays), through the
    model's stage functions.
    """
    return model.quadratic is not None and model.quadratic.is_plain
def _param_values(model: PlayerModel, parametric: bool) -> FloatArray:
    if not parametric:
        return np.zeros(0)
    cost = model.quadratic
    assert cost is not None
    return np.concatenate([cost.Q.ravel(order="F"), cost.R.ravel(order="F"),
                           cost.Q_terminal.ravel(order="F")])
class _ResponseProblem:
    r"""The TRUE follower's own problem at a fixed leader plan, as a plain NLP (built once).

    .. math::

        \min_{u^F, x}\ J^F \quad \text{s.t.}\quad
        A_t x_t + B^L_t u^L_t + B^F_t u^F_t - x_{t+1} = 0,\ g_t \le 0,\ h_t = 0.

    IPOPT's multipliers of these rows are exactly :math:`p_{t+1}`,
    :math:`\lambda_t` and :math:`\nu_t` of the follower's Lagrangian.
    """

    def __init__(self, game: OLGame, follower: PlayerModel, parametric: bool,
                 check_hessian: bool, solver_options: dict[str, Any]) -> None:
        import casadi as ca

        start = time.perf_counter()
        T, n, mF = game.horizon, game.n, game.m_follower
        self.models = (follower,)
        sym = Symbols.of(ca, game, parametric)
        x0, X, UL, UF, params = sym.x0, sym.X, sym.UL, sym.UF, sym.params
        fs = follower_system(ca, game, follower, "follower", sym, check_hessian)
        self.ng, self.nh = fs.ng, fs.nh
        self.layout = Layout({"X": (n, T), "UF": (mF, T)})
        w = ca.vertcat(ca.vec(X), ca.vec(UF))
        p = ca.vertcat(x0, ca.vec(UL), params.vector(ca))
        g_all = ca.vertcat(ca.vec(fs.dyn), ca.vec(fs.g), ca.vec(fs.h))
        self.nd = n * T
        self.solver = build_nlpsol(ca, "stackopt_follower", {"x": w, "p": p, "f": fs.cost,
                                                         "g": g_all}, solver_options, warm=False)
        mult = ca.vertcat(ca.vec(fs.P), ca.vec(fs.LAM), ca.vec(fs.NU))
        self.kkt = ca.Function("follower_kkt", [w, p, mult], [fs.grad, ca.vec(fs.g),
                                                               ca.vec(fs.h)])
        self.cost = ca.Function("follower_cost", [w, p], [fs.cost])
        self.last_run: dict[str, Any] = {}
        self.convexity = fs.convexity
        self.second_order = fs.second_order
        self.lbg = np.concatenate([np.zeros(self.nd), np.full(self.ng * T, -np.inf),
                                   np.zeros(self.nh * T)])
        self.ubg = np.zeros(self.lbg.size)
        self.n, self.mL, self.T = n, game.m_leader, T
        self.build_time = time.perf_counter() - start

    def check_convexity(self, w: FloatArray, pval: FloatArray) -> None:
        """Check the follower's convexity around the solution ``w`` (no-op when exact)."""
        if self.convexity is not None:
            b = self.layout.unpack(w)
            T = b["UF"].shape[0]
            k = self.n + T * self.mL
            self.convexity.check(pval[:self.n], b["X"], pval[self.n:k].reshape(T, self.mL),
                                 b["UF"], pval[k:])

    def second_order_residual(self, w: FloatArray, pval: FloatArray,
                              mult: FloatArray) -> dict[str, Any]:
        r"""``follower_second_order`` of a response (nonlinear dynamics only).

        See :class:`_SecondOrder`; :math:`\lambda_{\min}` is reported as
        ``follower_min_curvature`` and its direction in :math:`u^F` as
        ``follower_descent`` (in the response report, not graded).
        """
        if self.second_order is None:
            return {}
        sl = self.layout.slices()
        k, ng = self.n + self.T * self.mL, self.ng * self.T
        r, low, down = self.second_order.evaluate(
            pval[:self.n], w[sl["X"]], pval[self.n:k], w[sl["UF"]], pval[k:],
            mult[:self.nd], mult[self.nd:self.nd + ng], mult[self.nd + ng:])
        return {"follower_second_order": r, "follower_min_curvature": low,
                "follower_descent": down.reshape(self.T, -1)}
def _game_key(game: OLGame, *models: PlayerModel) -> tuple[Any, ...]:
    if isinstance(game, NonlinearGame):  # the dynamics are a function of the stage
        return ("nonlinear", id(game.dynamics), game.n, game.m_leader, game.m_follower,
                game.horizon, game.time_offset)
    # The stage index only matters to user functions; quadratic models ignore it.
    timed = any(m.quadratic is None or not m.has_only_linear_constraints for m in models)
    return (array_key(game.A), array_key(game.B_leader), array_key(game.B_follower),
            game.horizon, game.time_offset if timed else None)
def _options_key(options: dict[str, Any]) -> tuple[Any, ...]:
    return tuple(sorted((k, repr(v)) for k, v in options.items()))
def _kkt_residuals(stat: Any, g: Any, h: Any, lam: Any) -> dict[str, float]:
    """Max-abs follower KKT residuals from the stationarity, constraints and multipliers."""
    g = np.asarray(g, dtype=float).ravel()
    lam = np.asarray(lam, dtype=float).ravel()
    return {
        "follower_stationarity": max_abs(stat),
        "complementarity": max_abs(lam * g) if g.size else 0.0,
        "follower_feasibility": max(float(np.max(g, initial=0.0)), max_abs(h)),
        "dual_feasibility": float(np.max(-lam, initial=0.0)),
    }


class CasadiKKTBackend:
    """Open-loop Stackelberg games by KKT substitution of the follower (CasADi + IPOPT).

    Accepts :class:`~stackopt.games.convex.ConvexGame`, :class:`~stackopt.LQGame`
    (converted exactly) and :class:`~stackopt.NonlinearGame` (a local
    equilibrium, second-order checked) under open-loop information.  See the module docstring
    for the formulation; :meth:`plan` for the options.
    """

    name = "casadi"
    required_modules: tuple[str, ...] = ("casadi",)
    extra = "casadi"
    #: Takes ``check_convexity`` itself: it also checks the open-loop problem's whole
    #: Hessian around its solution (:class:`_Convexity`).
    checks_convexity = True

    def __init__(self) -> None:
        self._leader_cache: LRUCache[Any] = LRUCache(CACHE_SIZE)
        self._response_cache: LRUCache[_ResponseProblem] = LRUCache(CACHE_SIZE)

    def accepts(self, game: Any, info: str) -> bool:
        """Open-loop information on an LQGame, a ConvexGame, a NonlinearGame or a Bilevel.

        A game with a sequence of followers too (their stacked KKT systems,
        :mod:`~stackopt.backends.casadi.followers`).
        """
        if getattr(game, "has_follower_sequence", False):
            # k followers: casadi_followers (every open-loop LQ, convex or nonlinear game)
            return info == OPEN_LOOP and (lq_followers_game(game) is not None
                                          or isinstance(game, (ConvexGame, NonlinearGame)))
        return (isinstance(game, (LQGame, ConvexGame, NonlinearGame, Bilevel))
                and info == OPEN_LOOP and not getattr(game, "has_follower_sequence", False))

    def clear_cache(self) -> None:
        """Forget every built NLP, and the solving layer's follower checks kept here."""
        self._leader_cache.clear()
        self._response_cache.clear()
        checks = getattr(self, "follower_checks", None)
        if checks is not None:
            checks.clear_cache()

    @property
    def cache_size(self) -> int:
        """Number of built NLPs held (leader problems and follower responses)."""
        return len(self._leader_cache) + len(self._response_cache)

    def leader_problem(self, game: OLGame, belief: PlayerModel, name: str = "belief",
                       check_convexity: bool = True,
                       solver_options: dict[str, Any] | None = None
                       ) -> tuple[LeaderProblem, bool]:
        """The built (cached) leader NLP of ``game`` against ``belief``, and whether cached."""
        opts = dict(solver_options or {})
        parametric = _parametric(belief)
        check_hessian = check_convexity and not exact_convexity(belief) \
            and not isinstance(game, NonlinearGame)
        key = (_game_key(game, game.leader, belief), model_key(game.leader, False),
               model_key(belief, parametric),
               check_hessian, _options_key(opts))
        return self._leader_cache.get_or_build(key, lambda: LeaderProblem(
            game, belief, name, parametric, check_hessian, opts))

    def response_problem(self, game: OLGame, follower: PlayerModel,
                         check_convexity: bool = True,
                         solver_options: dict[str, Any] | None = None
                         ) -> tuple[_ResponseProblem, bool]:
        """The built (cached) NLP of the follower's best response to a leader plan."""
        opts = dict(solver_options or {})
        parametric = _parametric(follower)
        check_hessian = check_convexity and not exact_convexity(follower) \
            and not isinstance(game, NonlinearGame)
        key = (_game_key(game, follower), model_key(follower, parametric), check_hessian,
               _options_key(opts))
        return self._response_cache.get_or_build(key, lambda: _ResponseProblem(
            game, follower, parametric, check_hessian, opts))

    def response_solution(self, game: OLGame, u_leader: ArrayLike, x0: ArrayLike,
                          follower: PlayerModel | None = None, *, check_convexity: bool = True,
                          solver_options: dict[str, Any] | None = None,
                          initial_guess: ArrayLike | None = None
                          ) -> tuple[_ResponseProblem, FloatArray, FloatArray, FloatArray,
                                     FloatArray, Status]:
        r"""The follower's NLP at a fixed plan, solved: the one solve of every response.

        :meth:`follower_response` and the sensitivities
        (:mod:`stackopt.backends.casadi.sensitivity`) both call it.

        Returns
        -------
        problem : the built (cached) response NLP
        w, p, lam_g, lam_x : ndarray
            IPOPT's solution, the parameter vector and the multipliers.
        status : Status
        """
        follower = game.check_belief(follower, "follower")
        x0v = game.check_x0(x0)
        T, mL, mF = game.horizon, game.m_leader, game.m_follower
        uL = np.asarray(u_leader, dtype=float)
        if uL.shape != (T, mL) or not np.all(np.isfinite(uL)):
            raise GameError(f"u_leader must be a finite array of shape ({T}, {mL}), got "
                            f"shape {uL.shape}")
        prob, cached = self.response_problem(game, follower, check_convexity, solver_options)
        pval = np.concatenate([x0v, uL.ravel(), _param_values(follower, _parametric(follower))])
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
        w = np.asarray(sol["x"]).ravel()
        if status.ok:
            prob.check_convexity(w, pval)
        return (prob, w, pval, np.asarray(sol["lam_g"]).ravel(),
                np.asarray(sol["lam_x"]).ravel(), status)

    def follower_response(self, game: OLGame, u_leader: ArrayLike, x0: ArrayLike,
                          follower: PlayerModel | None = None, *, check_convexity: bool = True,
                          solver_options: dict[str, Any] | None = None,
                          initial_guess: ArrayLike | None = None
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

        Returns
        -------
        u_follower : ndarray, shape (T, m_F)
            NaN unless the status is ok.
        status : Status
        report : dict
            ``raw_status``, ``iterations``, ``build_time``, ``cached``, ``solve_time``,
            ``x`` (the NLP's states, (T+1, n)), ``multipliers`` (IPOPT's, of the
            dynamics, inequality and equality rows), ``cost`` and the KKT residuals
            (``follower_stationarity``, ``complementarity``,
            ``follower_feasibility``, ``dual_feasibility``), max-abs.  On a
            NonlinearGame also ``follower_second_order``, ``follower_min_curvature``
            and ``escapes`` (see below).

        Notes
        -----
        On a NonlinearGame a stationary point that is not a local minimum (a
        solve started at a saddle ends there: its gradient vanishes) is left
        along its direction of negative curvature, both ways, by a step of
        :data:`ESCAPE_STEP` ``* max(1, |u^F|)``, and the follower's problem is
        re-solved from there, at most :data:`ESCAPES` times; the cheapest
        local minimum found is returned.
        """
        if getattr(game, "has_follower_sequence", False):
            return self._followers_response(game, u_leader, x0, follower, check_convexity,
                                            solver_options)
        uF, status, report = self._response_once(game, u_leader, x0, follower,
                                                 check_convexity, solver_options, initial_guess)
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

    def _response_once(self, game: OLGame, u_leader: ArrayLike, x0: ArrayLike,
                       follower: PlayerModel | None, check_convexity: bool,
                       solver_options: dict[str, Any] | None,
                       initial_guess: ArrayLike | None
                       ) -> tuple[FloatArray, Status, dict[str, Any]]:
        """One solve of :meth:`follower_response` from ``initial_guess``."""
        prob, w, pval, mult, _, status = self.response_solution(
            game, u_leader, x0, follower, check_convexity=check_convexity,
            solver_options=solver_options, initial_guess=initial_guess)
        T, mF = game.horizon, game.m_follower
        report: dict[str, Any] = dict(prob.last_run)
        if not status.ok:
            return np.full((T, mF), np.nan), status, report
        stat, g, h = prob.kkt(w, pval, mult)
        lam = mult[prob.nd:prob.nd + prob.ng * T]
        report.update(_kkt_residuals(stat, g, h, lam))
        report.update(prob.second_order_residual(w, pval, mult))
        report["cost"] = float(np.asarray(prob.cost(w, pval)).reshape(()))
        blocks = prob.layout.unpack(w)
        report["x"] = np.vstack([pval[:game.n], blocks["X"]])
        # The multipliers of the dynamics, inequality and equality rows: the costates
        # p_1..p_T, lambda and nu of the follower's Lagrangian (time-major).
        report["multipliers"] = mult
        return blocks["UF"], status, report

    def leader_solution(self, game: ConvexGame, belief: PlayerModel, x0: ArrayLike, *,
                        check_convexity: bool = True,
                        solver_options: dict[str, Any] | None = None
                        ) -> tuple[LeaderProblem, FloatArray, FloatArray, FloatArray,
                                   FloatArray, Status]:
        r"""The leader's KKT-substituted NLP against ``belief``, one IPOPT solve from zero.

        The smooth case of :meth:`solve` (a belief without inequalities: no
        homotopy), used by the sensitivities; returns the built problem,
        IPOPT's solution ``w``, the parameters ``p``, the multipliers and the status.
        """
        prob, _ = self.leader_problem(game, belief, "belief", check_convexity, solver_options)
        pval = np.concatenate([game.check_x0(x0),
                               _param_values(belief, _parametric(belief))])
        zeros_w, zeros_g = np.zeros(prob.layout.total), np.zeros(prob.ncon)
        sol = run_solver(prob.solver, "the leader problem", x0=zeros_w, p=pval, lbx=prob.lbx,
                          ubx=prob.ubx, lbg=prob.lbg, ubg=prob.ubg, lam_x0=zeros_w,
                          lam_g0=zeros_g)
        status = map_status(str(prob.solver.stats().get("return_status", "unknown")))
        return (prob, np.asarray(sol["x"]).ravel(), pval, np.asarray(sol["lam_g"]).ravel(),
                np.asarray(sol["lam_x"]).ravel(), status)

    def realized_cost_sensitivity(self, game: ConvexGame, x0: ArrayLike, tau: int,
                                  belief_model: PlayerModel | None = None, *,
                                  check_convexity: bool = True,
                                  solver_options: dict[str, Any] | None = None) -> Any:
        r"""The realized cost of an OL belief update at :math:`\tau`, with its exact gradient.

        :math:`J(b^1, b^2)` of :func:`stackopt.simulate_belief_update` on a
        :class:`~stackopt.ConvexGame` with this backend, as a function of the
        two quadratic beliefs' data, differentiated exactly through this
        backend's NLP solutions (implicit differentiation,
        :mod:`stackopt.backends.casadi.sensitivity`).

        Parameters
        ----------
        game : ConvexGame
        x0 : array_like, shape (n,)
        tau : int
            Update time in ``1..T`` (``T``: no update).
        belief_model : PlayerModel, optional
            Whose constraints the beliefs keep (default: the true follower).
        check_convexity : bool
        solver_options : dict, optional
            IPOPT options.

        Returns
        -------
        RealizedCostSensitivity
            ``evaluate(b1, b2, gradient=True)`` gives the cost and its gradient.
        """
        from .sensitivity import RealizedCostSensitivity

        return RealizedCostSensitivity(game, x0, tau, belief_model, backend=self,
                                       check_convexity=check_convexity,
                                       solver_options=solver_options)

    def responder(self, game: OLGame, check_convexity: bool,
                  solver_options: dict[str, Any]) -> Responder:
        r"""The TRUE follower's convex solve for :func:`~stackopt.pipeline.realize.realize_convex`.

        Its KKT residuals are reported relative to :math:`\max(1, |J^F|)`.
        """
        def respond(u_leader: FloatArray, x0: FloatArray, guess: FloatArray | None
                    ) -> tuple[FloatArray, FloatArray, Status, dict[str, float], dict[str, Any]]:
            uF, status, report = self.follower_response(
                game, u_leader, x0, check_convexity=check_convexity,
                solver_options=solver_options, initial_guess=guess)
            if not status.ok:
                return np.zeros(0), uF, status, {}, report
            scale = max(1.0, abs(float(report["cost"])))
            checked = {k: float(report[k]) / scale for k in KKT_RESIDUALS}
            if "follower_second_order" in report:  # relative already (_SecondOrder)
                checked["follower_second_order"] = float(report["follower_second_order"])
            return report.pop("x"), uF, status, checked, report

        return respond

    def plan(self, game: Any, x0: ArrayLike, *, info: str = OPEN_LOOP, belief: Any = None,
             tol: float = DEFAULT_TOL, max_iter: int | None = None, verbose: bool = False,
             warm_start: Result | None = None, check_convexity: bool = True,
             schedule: Sequence[float] | None = None,
             solver_options: dict[str, Any] | None = None, initial_guess: Any = None,
             second_order_restarts: int = 2, **options: Any) -> Strategy:
        r"""The leader's open-loop plan from the KKT-substituted NLP, against its belief.

        :func:`stackopt.solve` realizes it against the TRUE follower
        (:func:`stackopt.pipeline.realize.realize_convex`), checks and grades it; its
        starts (``starts``, ``seed`` and the fallbacks of a nonlinear solve)
        are proposed by :meth:`start_rounds`.

        Parameters
        ----------
        game : ConvexGame, LQGame or NonlinearGame
        x0 : array_like, shape (n,)
        info : {"open_loop"}
            Feedback information is not handled here: it is solved in closed
            form for LQ games by ``backend="lq"``.
        belief : PlayerModel, optional
            The follower model the leader optimizes against (a
            :class:`~stackopt.QuadraticCost` for an LQGame); default the truth.
        tol : float
            The largest relative residual of an ``optimal`` result (default
            :data:`~stackopt.residuals.DEFAULT_TOL`).  IPOPT's own convergence
            tolerances are in :data:`IPOPT_DEFAULTS` (``solver_options``).
        max_iter : int, optional
            IPOPT's iteration limit (default 1000), per homotopy step.
        verbose : bool
            IPOPT's log (print_level 5) and the result's summary.
        warm_start : Result, optional
            A previous result of this game: its plan, states and follower
            controls start IPOPT (multipliers from zero).  On a NonlinearGame
            without ``initial_guess``: the believed follower's response to its
            plan, with that response's multipliers, and when that solve is not
            ok the cold start, then a seeded multistart of
            :data:`FALLBACK_STARTS` points (``stats.extra["fallbacks"]``: the
            statuses of the attempts before the returned one).
        check_convexity : bool
            Refuse a non-convex follower (see the module docstring).
        schedule : sequence of float, optional
            Scholtes relaxation parameters :math:`\varepsilon`, decreasing
            (default :data:`DEFAULT_SCHEDULE`); used only when the belief has
            inequality constraints.
        solver_options : dict, optional
            IPOPT options under their IPOPT names, passed through (over
            :data:`IPOPT_DEFAULTS`).  Options casadi or IPOPT reject raise
            :class:`~stackopt.BackendError` (the casadi exception as ``__cause__``).
        initial_guess : array_like or (array_like, array_like), optional
            Where IPOPT starts: the leader's plan (T, m_L), or a pair (plan,
            anticipated follower controls (T, m_F)); the states are rolled out
            from it.  Default zeros (or ``warm_start``); on a NonlinearGame the
            zero plan with the believed follower's response to it and its
            multipliers (a point that satisfies the KKT rows, where the zero
            start can end in IPOPT's restoration failure), with the fallbacks
            of ``warm_start``.
        starts : int
            Multistart: solve from this many points (the first one is
            ``initial_guess``, the others seeded random points: uniform within
            the bounds where both are finite, in a box of half-width
            :data:`~stackopt.backends.base.START_RADIUS` ``* max(1, |guess|)`` around the guess
            elsewhere) and keep the ``optimal`` result of lowest leader cost
            (or the best ``ok`` one when none is optimal).
            ``stats.extra["starts"]`` says how many succeeded.
        seed : int
            Seed of the multistart points.
        second_order_restarts : int
            NonlinearGame: when the anticipated response fails its second-order
            check (the leader's NLP found a plan whose believed response is a
            saddle), the leader's NLP is re-solved, at most this many times,
            from the plan and the believed follower's local minimum near that
            saddle (:meth:`follower_response`); the first restart that gives an
            ok result is returned, else the original one, graded.
            ``stats.extra["second_order_restarts"]`` says how many ran.

        Returns
        -------
        Result
            The leader's checks: ``leader_stationarity`` (the gradient of the
            leader NLP's Lagrangian), ``leader_constraints`` (the NLP's
            constraints: dynamics, the belief's KKT system, the leader's rows,
            relative to :math:`\max(1, |w|)`) and ``belief_complementarity``
            (:math:`\max_i \max(0, -\lambda_i g_i)` relative to
            :math:`\max(1, |\lambda| |g|)`: what a Scholtes schedule stopping at
            :math:`\varepsilon > 0` leaves), ``belief_second_order`` on a
            NonlinearGame (:class:`_SecondOrder`), plus the pipeline's (see
            :func:`~stackopt.pipeline.realize.realize_convex`).  ``stats.extra`` holds
            ``build_time``, ``cached``, the homotopy log and the
            follower-response report.
        """
        check_options(self.name, options, ("check_convexity", "schedule", "solver_options",
                                           "initial_guess", "second_order_restarts"))
        if getattr(game, "has_follower_sequence", False):
            lq = lq_followers_game(game)
            if lq is None and isinstance(game, (ConvexGame, NonlinearGame)):
                if initial_guess is not None:
                    raise GameError("initial_guess and starts are not supported with several "
                                    "followers (the followers' KKT NLP starts from zero)")
                return self._plan_convex_followers(game, x0, info, belief, dict(
                    tol=tol, max_iter=max_iter, schedule=schedule,
                    solver_options=solver_options, warm_start=warm_start,
                    check_convexity=bool(check_convexity)))
            if lq is None:
                raise GameError(f"the casadi backend solves games with several followers "
                                f"given as an LQGame, a ConvexGame or a NonlinearGame, got "
                                f"{type(game).__name__}")
            return self._plan_followers(lq, x0, info, lq_beliefs(game, belief), dict(
                max_iter=max_iter, warm_start=warm_start, solver_options=solver_options))
        require_single_follower(game, "the casadi backend")
        restarts = check_int(second_order_restarts, "second_order_restarts", 0)
        if isinstance(game, Bilevel):
            raise GameError("a Bilevel problem is planned as its one-stage game: "
                            "call stackopt.solve(problem, backend='casadi')")
        tol = check_tol(tol)
        if info != OPEN_LOOP:
            raise GameError(f"the casadi backend solves info='open_loop' only, got {info!r}; "
                            f"feedback information is solved in closed form for LQGame: "
                            f"backend='lq'")
        truth_given = belief is None
        cgame, bmodel = _as_game(game, belief)
        truth = truth_given or bmodel is cgame.follower
        name = "follower" if truth else "belief"
        x0v = cgame.check_x0(x0)
        eps_list = self._schedule(schedule)
        opts = self._ipopt_options(max_iter, verbose, solver_options)
        warm = check_warm_start(warm_start, cgame, OPEN_LOOP)
        prob, cached = self.leader_problem(cgame, bmodel, name, check_convexity, opts)
        pval = np.concatenate([x0v, _param_values(bmodel, _parametric(bmodel))])

        start = time.perf_counter()
        w0 = self._initial_point(prob, cgame, x0v, warm, initial_guess)
        lam_x0 = np.zeros(prob.layout.total)
        lam_g0 = np.zeros(prob.ncon)
        homotopy: list[dict[str, Any]] = []
        iterations = 0
        status = Status.SOLVER_ERROR
        raw = "not_run"
        sol: dict[str, Any] = {}
        exact = prob.equality_qp.solve(pval) if prob.equality_qp is not None else None
        if exact is not None:  # one exact Newton step, graded by its KKT residuals
            w0, lam_g0, leader_residuals = exact
            status, raw, sol = Status.OPTIMAL, "equality_qp_kkt_solve", {"x": w0}
            homotopy.append({"eps": 0.0, "raw_status": raw, "iterations": 1})
        for k, eps in enumerate([] if exact is not None else
                                eps_list if prob.mpcc else [0.0]):
            lbg = prob.lbg.copy()
            lbg[prob.gslices["comp"]] = -eps
            solver = prob.solver if k == 0 or prob.warm_solver is None else prob.warm_solver
            step = run_solver(solver, f"the leader problem (eps={eps:g})", x0=w0, p=pval,
                               lbx=prob.lbx, ubx=prob.ubx, lbg=lbg, ubg=prob.ubg,
                               lam_x0=lam_x0, lam_g0=lam_g0)
            st = solver.stats()
            step_raw = str(st.get("return_status", "unknown"))
            step_status = map_status(step_raw)
            iterations += int(st.get("iter_count", 0))
            homotopy.append({"eps": eps, "raw_status": step_raw,
                             "iterations": st.get("iter_count")})
            if not step_status.ok:
                if k == 0:
                    status, raw = step_status, step_raw
                else:
                    # The previous relaxation was solved: keep it; the checks grade it.
                    raw = f"{raw}; eps={eps:g}: {step_raw}"
                break
            status, raw, sol = step_status, step_raw, step
            w0 = np.asarray(step["x"]).ravel()
            lam_x0 = np.asarray(step["lam_x"]).ravel()
            lam_g0 = np.asarray(step["lam_g"]).ravel()
        method = ("kkt_mpcc_scholtes" if prob.mpcc else
                  "kkt_equality_qp" if exact is not None else "kkt_nlp")
        extra: dict[str, Any] = {"build_time": prob.build_time, "cached": cached,
                                 "homotopy": homotopy, "belief_is_truth": truth}
        stats = SolverStats("casadi", method=method, raw_status=raw, iterations=iterations,
                            solve_time=time.perf_counter() - start, extra=extra)
        strategy = Strategy(OPEN_LOOP, stats, status=status)
        if not sol:
            return strategy.failed_on(cgame, f"IPOPT: {raw}")
        w = w0
        blocks = prob.layout.unpack(w)
        prob.check_convexity(w, pval)
        strategy.u_leader = blocks["UL"]
        strategy.x = np.vstack([x0v, blocks["X"]])
        strategy.u_follower = blocks["UF"]
        if bmodel.quadratic is not None:
            # The belief's Lagrangian multipliers p_{t+1} of its dynamics are twice the
            # costates of the convention R u + B' p = 0 (the cost is not halved).
            strategy.costate = np.vstack([np.zeros(cgame.n), 0.5 * blocks["P"]])
        strategy.leader_residuals = (leader_residuals if exact is not None else
                                     self._leader_residuals(prob, w, pval, lam_g0, lam_x0))
        strategy.leader_residuals.update(prob.second_order_residual(w, pval))
        if restarts and not strategy.leader_residuals.get("belief_second_order", 0.0) <= tol:
            again = self._second_order_restart(
                game, x0, cgame, bmodel, strategy, restarts, opts, dict(
                    info=info, belief=belief, tol=tol, max_iter=max_iter,
                    check_convexity=check_convexity, schedule=schedule,
                    solver_options=solver_options))
            if again is not None:
                return again
            extra["second_order_restarts"] = restarts
        stats.solve_time = time.perf_counter() - start
        return strategy.realized_by("convex", cgame, x0v, belief=bmodel,
                                    respond=self.responder(cgame, check_convexity, opts))

    def _second_order_restart(self, game: Any, x0: ArrayLike, cgame: OLGame,
                              bmodel: PlayerModel, strategy: Strategy, restarts: int,
                              opts: dict[str, Any], options: dict[str, Any]
                              ) -> Strategy | None:
        """Re-plan from the believed follower's local minimum near a saddle (see plan)."""
        uL, uF = strategy.u_leader, strategy.u_follower
        assert uL is not None and uF is not None
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            br, status, report = self.follower_response(
                cgame, uL, cgame.check_x0(x0), bmodel, solver_options=opts, initial_guess=uF,
                check_convexity=options["check_convexity"])
        if not status.ok or not report.get("follower_second_order", 1.0) <= options["tol"]:
            return None
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            again = self.plan(game, x0, initial_guess=_Start(uL, br, report["multipliers"]),
                              second_order_restarts=restarts - 1, **options)
        if again.failure is not None or not again.status.ok:
            return None
        for w in caught:
            warn(str(w.message), w.category)
        done = again.stats.extra.get("second_order_restarts", 0)
        again.stats.extra["second_order_restarts"] = done + 1
        return again

    @staticmethod
    def _ipopt_options(max_iter: Any, verbose: bool,
                       solver_options: dict[str, Any] | None) -> dict[str, Any]:
        """IPOPT's options of a solve: ``max_iter`` (checked), the log, ``solver_options``."""
        opts: dict[str, Any] = {}
        if max_iter is not None:
            if isinstance(max_iter, bool) or not isinstance(max_iter, (int, np.integer)) \
                    or max_iter < 1:
                raise GameError(f"max_iter must be an integer >= 1, got {max_iter!r}")
            opts["max_iter"] = int(max_iter)
        if verbose:
            opts.update(print_level=5, sb="no")
        opts.update(solver_options or {})
        return opts

    def start_rounds(self, game: Any, x0: ArrayLike, *, info: str = OPEN_LOOP,
                     belief: Any = None, starts: int = 1, seed: int = 0,
                     **options: Any) -> list[list[Callable[[], dict[str, Any]]]] | None:
        r"""The starts of a solve, in rounds (:func:`stackopt.pipeline.starts.solve_from_starts`).

        ``starts > 1``: one round, the multistart: ``initial_guess`` (on a
        NonlinearGame without one, the cold start below) and ``starts - 1``
        seeded points (uniform within the bounds where both are finite, in a
        box of half-width :data:`~stackopt.backends.base.START_RADIUS`
        ``* max(1, |guess|)`` around the
        guess elsewhere), each put on the believed follower's response to its
        plan.  A NonlinearGame without ``initial_guess``: the fallbacks, one
        round each, taken only when the rounds before end with no ``ok``
        result: the believed follower's response to the warm plan
        (:meth:`_response_start`; the warm play itself when that response
        fails), the same at the zero plan (the cold start), and
        :data:`FALLBACK_STARTS` points of the seeded multistart around the
        cold one.  Why: the leader's NLP holds only the follower's KKT rows,
        so near a start it can converge to a plan whose believed response is
        a saddle, and the second-order restarts from the follower's local
        minimum near it return to the same plan; measured on the unicycle
        study (T = 10), such re-plans were solved from the cold start, and the
        cold solves that failed so from another multistart point.  None (one
        plan, as given) otherwise.  Only the leader's belief enters a start.
        """
        starts = check_int(starts, "starts", 1)
        seed = check_int(seed, "seed", 0)
        guess = options.get("initial_guess")
        several = getattr(game, "has_follower_sequence", False)
        if several:
            if starts != 1:
                raise GameError("initial_guess and starts are not supported with several "
                                "followers (the followers' KKT NLP starts from zero)")
            return None
        nonlinear = isinstance(game, NonlinearGame) and guess is None
        if starts == 1 and not nonlinear:
            return None
        if info != OPEN_LOOP or isinstance(game, Bilevel):
            return None  # plan() names the fault
        cgame, bmodel = _as_game(game, belief)
        x0v = cgame.check_x0(x0)
        opts = self._ipopt_options(options.get("max_iter"), bool(options.get("verbose")),
                                   options.get("solver_options"))
        cold: list[Any] = []

        def cold_start() -> Any:
            if not cold:
                point = self._response_start(cgame, bmodel, x0v, None, opts)
                cold.append(np.zeros((cgame.horizon, cgame.m_leader)) if point is None
                            else point)
            return cold[0]

        def center() -> Any:
            # the multistart's first point is the cold plan and response without multipliers
            c = cold_start()
            return (c.u_leader, c.u_follower) if isinstance(c, _Start) else c

        if starts > 1:
            first = (lambda: {"initial_guess": cold_start()}) if nonlinear else (
                lambda: {"initial_guess": guess})
            return [[first, *self._seeded(cgame, bmodel, x0v, starts - 1, seed,
                                          center if nonlinear else (lambda: guess), opts)]]
        rounds: list[list[Callable[[], dict[str, Any]]]] = []
        warm = check_warm_start(options.get("warm_start"), cgame, OPEN_LOOP)
        if warm is not None:
            def warm_start() -> dict[str, Any]:
                point: Any = self._response_start(cgame, bmodel, x0v, warm, opts)
                if point is None:  # the warm play itself (its states are its rollout)
                    point = (warm.u_leader, warm.u_follower)
                return {"initial_guess": point}
            rounds.append([warm_start])
        rounds.append([lambda: {"initial_guess": cold_start(), "warm_start": None}])
        rounds.append([lambda: {"initial_guess": center(), "warm_start": None},
                       *self._seeded(cgame, bmodel, x0v, FALLBACK_STARTS - 1, seed, center,
                                     opts, warm_start=None)])
        return rounds

    def _seeded(self, cgame: OLGame, bmodel: PlayerModel, x0v: FloatArray, count: int,
                seed: int, center: Callable[[], Any], opts: dict[str, Any],
                **extra: Any) -> list[Callable[[], dict[str, Any]]]:
        """``count`` seeded starts around ``center()``, each on the believed follower's response.

        The points are drawn in order from one generator (``seed``), when the
        first of them is asked for.
        """
        drawn: list[dict[str, Any]] = []

        def draw() -> None:
            guess = center()
            rng = np.random.default_rng(seed)
            uL0, uF0 = _plans(cgame, guess) if guess is not None else (
                np.zeros((cgame.horizon, cgame.m_leader)), None)
            uF_center = np.zeros((cgame.horizon, cgame.m_follower)) if uF0 is None else uF0
            T, off = cgame.horizon, cgame.time_offset
            boxes = ((uL0, *cgame.leader.bounds_over(cgame.m_leader, T, off)),
                     (uF_center, *cgame.follower.bounds_over(cgame.m_follower, T, off)))
            for _ in range(count):
                uL, uF = (sample_start(rng, *box) for box in boxes)
                # Start on the believed follower's best response to the sampled plan: a
                # point the leader's problem can move from (a random u_follower mostly
                # lands in the basin of the same local solution, whatever the plan).
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    br, status, report = self.follower_response(
                        cgame, uL, x0v, bmodel, check_convexity=False, solver_options=opts)
                point = _Start(uL, br, report["multipliers"]) if status.ok else (uL, uF)
                drawn.append({"initial_guess": point, **extra})

        def start(k: int) -> dict[str, Any]:
            if not drawn:
                draw()
            return drawn[k]

        return [lambda k=k: start(k) for k in range(count)]  # type: ignore[misc]

    def _response_start(self, game: OLGame, belief: PlayerModel, x0: FloatArray,
                        warm: Result | None, opts: dict[str, Any]) -> _Start | None:
        r"""A start on the believed follower's KKT manifold: its response to the start plan.

        The plan is the warm start's (its tail after a re-plan) or zero.  On a
        NonlinearGame the KKT rows of the leader's NLP are nonlinear in
        :math:`(x, u^F, p)`: from the rolled-out states with the follower's
        controls and multipliers at zero (or at the TRUE follower's realized
        controls of a warm start, which the belief's rows do not hold) IPOPT's
        restoration phase can end at a local minimum of the infeasibility
        (``Infeasible_Problem_Detected`` on the unicycle study), while a
        point that satisfies the dynamics and the belief's KKT system (the
        multipliers are the response NLP's own) is feasible from the start.
        None (the default start) when that response fails.
        """
        uL = (np.zeros((game.horizon, game.m_leader)) if warm is None
              else np.asarray(warm.u_leader, dtype=float))
        guess = None if warm is None else warm.u_follower
        if not np.all(np.isfinite(uL)):
            return None
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            uF, status, report = self.follower_response(game, uL, x0, belief,
                                                        solver_options=opts,
                                                        initial_guess=guess)
        return _Start(uL, uF, report["multipliers"]) if status.ok else None

    @staticmethod
    def _initial_point(prob: LeaderProblem, game: OLGame, x0: FloatArray,
                       warm: Result | None, guess: Any) -> FloatArray:
        """IPOPT's start: the guess (plans, states rolled out), else the warm start, else 0."""
        w0 = np.zeros(prob.layout.total)
        sl = prob.layout.slices()
        if isinstance(guess, _Start):
            # The multipliers are the follower's own at (u_leader, u_follower): the start
            # satisfies the believed follower's KKT system.
            nd, nm = sl["P"].stop - sl["P"].start, guess.multipliers.size
            w0[sl["P"]] = guess.multipliers[:nd]
            w0[sl["P"].stop:sl["P"].stop + nm - nd] = guess.multipliers[nd:]
            guess = (guess.u_leader, guess.u_follower)
        if guess is not None:
            uL, uF = _plans(game, guess)
            with np.errstate(all="ignore"):
                xs = game.rollout(x0, uL, np.zeros((game.horizon, game.m_follower))
                                  if uF is None else uF)
            w0[sl["UL"]] = uL.ravel()
            if uF is not None:
                w0[sl["UF"]] = uF.ravel()
            if np.all(np.isfinite(xs)):
                w0[sl["X"]] = xs[1:].ravel()
        elif warm is not None:
            w0[sl["X"]] = warm.x[1:].ravel()
            w0[sl["UL"]] = warm.u_leader.ravel()
            w0[sl["UF"]] = warm.u_follower.ravel()
        elif isinstance(game, NonlinearGame):
            # zero plans, and their states: a start on the dynamics' manifold (zero
            # states can be a poor start, e.g. a unicycle's speed and heading)
            with np.errstate(all="ignore"):
                xs = game.rollout(x0, np.zeros((game.horizon, game.m_leader)),
                                  np.zeros((game.horizon, game.m_follower)))
            if np.all(np.isfinite(xs)):
                w0[sl["X"]] = xs[1:].ravel()
        return w0

    def _plan_followers(self, game: LQGame, x0: ArrayLike, info: str, belief: Any,
                        options: dict[str, Any]) -> Strategy:
        """An open-loop LQ game with k followers (:mod:`~stackopt.backends.casadi.followers`).

        Of the options, ``max_iter`` and ``solver_options`` apply (the NLP is
        an equality QP: there is no homotopy, no start to choose);
        ``warm_start`` is checked and has nothing to do.
        """
        from .followers import FollowersProblem, structure_key

        if info != OPEN_LOOP:
            raise GameError(f"the casadi backend solves info='open_loop' only, got {info!r}; "
                            f"feedback with several followers: backend='lq'")
        check_warm_start(options["warm_start"], game, info)
        opts: dict[str, Any] = {}
        if options["max_iter"] is not None:
            opts["max_iter"] = check_int(options["max_iter"], "max_iter", 1)
        opts.update(options["solver_options"] or {})

        def plan(game: LQGame, x0v: FloatArray, beliefs: tuple[Any, ...]) -> Strategy:
            key = (structure_key(game), _options_key(opts))
            prob, cached = self._leader_cache.get_or_build(key,
                                        lambda: FollowersProblem(game, None, opts))
            return prob.plan(x0v, beliefs, cached)

        return plan_lq_followers(game, x0, belief, plan)

    def _followers_problem(self, game: OLGame, models: tuple[PlayerModel, ...],
                           names: list[str], opts: dict[str, Any], check_convexity: bool,
                           bounded: bool) -> tuple[Any, bool]:
        """The (cached) FollowersProblem of ``models`` on a general k-follower game.

        ``bounded``: quadratic players with constant bounds (the weights are
        parameters); else :meth:`FollowersProblem.general`.  Returns the
        problem and whether it was cached.
        """
        from .followers import FollowersProblem, convex_key, general_key

        if bounded:
            ms = game.m_followers
            key = (convex_key(game, models), _options_key(opts))
            return self._leader_cache.get_or_build(key, lambda: FollowersProblem(
                game, [(mo.lower(m), mo.upper(m)) for mo, m in zip(models, ms)], opts))
        key = (general_key(game, models, names, check_convexity), _options_key(opts))
        return self._leader_cache.get_or_build(key, lambda: FollowersProblem.general(
            game, models, names, opts, check_convexity))

    def _followers_response(self, game: OLGame, u_leader: ArrayLike, x0: ArrayLike,
                            models: Any, check_convexity: bool,
                            solver_options: dict[str, Any] | None
                            ) -> tuple[FloatArray, Status, dict[str, Any]]:
        """:meth:`follower_response` of a game with k followers: the models' Nash response.

        The modelled followers' stacked KKT system at the fixed plan
        (:meth:`~stackopt.backends.casadi.followers.FollowersProblem.respond`);
        ``models`` has one entry per follower (None: that TRUE follower).
        """
        from .followers import bounds_only

        beliefs = tuple(game.check_beliefs(list(models)))
        x0v = game.check_x0(x0)
        plan = np.asarray(u_leader, dtype=float).reshape(game.horizon, game.m_leader)
        opts = dict(solver_options or {})
        bounded = _bounded_followers_game(game) and all(bounds_only(b) for b in beliefs)
        names = [f"follower[{j}]" if b is f else f"belief[{j}]"
                 for j, (b, f) in enumerate(zip(beliefs, game.followers))]
        prob, _ = self._followers_problem(game, beliefs, names, opts, check_convexity, bounded)
        weights = [b.quadratic for b in beliefs] if bounded else list(beliefs)
        with np.errstate(all="ignore"):
            x, uF, raw, comp = prob.respond(x0v, weights, plan)
        status = map_status(raw)
        report = {"raw_status": raw, "x": x, "complementarity": comp}
        if not status.ok:
            return np.full((game.horizon, sum(game.m_followers)), np.nan), status, report
        return np.asarray(uF, dtype=float), status, report

    def _plan_convex_followers(self, game: OLGame, x0: ArrayLike, info: str,
                               belief: Any, options: dict[str, Any]) -> Strategy:
        """A ConvexGame or NonlinearGame with k followers (casadi_followers).

        The leader's NLP with the believed followers' stacked KKT systems and
        the MPCC homotopy (:class:`~stackopt.backends.casadi.followers.FollowersProblem`:
        its MX form with the weights as parameters for quadratic players with
        constant bounds on fixed matrices, else :meth:`FollowersProblem.general`);
        the realized play the TRUE followers' Nash response to the plan (the
        same formulation at the fixed plan), each follower checked on its own
        problem (:func:`~stackopt.backends.casadi.followers.best_response_cost`,
        :class:`~stackopt.backends.casadi.followers.OwnProblem`) and graded by
        :func:`~stackopt.pipeline.realize.realize_convex_followers`.  The Hessian
        convexity check of a non-quadratic follower is the two-player one in its
        own controls (``check_convexity``; :meth:`FollowersProblem.check_convexity`),
        and its independent best response is re-solved from the seeded starts
        of :func:`~stackopt.strategy.verification_starts` too (the optimality gap).
        """
        from ...strategy import verification_starts
        from .followers import FollowersProblem, OwnProblem, best_response_cost, bounds_only

        if info != OPEN_LOOP:
            raise GameError(f"the casadi backend solves info='open_loop' only, got {info!r}")
        beliefs = game.check_beliefs(belief)
        check_warm_start(options["warm_start"], game, info)
        x0v = game.check_x0(x0)
        opts: dict[str, Any] = {}
        if options["max_iter"] is not None:
            opts["max_iter"] = check_int(options["max_iter"], "max_iter", 1)
        opts.update(options["solver_options"] or {})
        # () is casadi_followers.FOLLOWERS_SCHEDULE (longer than the two-player default)
        schedule = (tuple(self._schedule(options["schedule"]))
                    if options["schedule"] is not None else ())
        ms = game.m_followers
        bounded = _bounded_followers_game(game) and all(bounds_only(b) for b in beliefs)

        def problem(models: tuple[PlayerModel, ...], names: list[str]
                    ) -> tuple[FollowersProblem, bool]:
            return self._followers_problem(game, models, names, opts,
                                           options["check_convexity"], bounded)

        def weights(models: Any) -> list[Any]:
            return [m.quadratic for m in models] if bounded else list(models)

        k = len(ms)
        truth_names = [f"follower[{j}]" for j in range(k)]
        start = time.perf_counter()
        prob, cached = problem(beliefs, [f"follower[{j}]" if b is f else f"belief[{j}]"
                                         for j, (b, f) in enumerate(zip(beliefs,
                                                                        game.followers))])
        strategy = prob.plan(x0v, weights(beliefs), cached, schedule)
        planned_truth = all(b is f for b, f in zip(beliefs, game.followers))
        truth, _ = problem(game.followers, truth_names)
        cuts = np.cumsum(ms)[:-1]

        def nash(u_leader: FloatArray, x0: FloatArray) -> Any:
            pval = truth.parameters(x0, weights(game.followers))
            if planned_truth and strategy.x is not None and strategy.u_follower is not None:
                # The leader planned against the TRUE followers: the anticipated play is
                # their Nash response (checked follower by follower by the pipeline).
                return (strategy.x, list(np.split(strategy.u_follower, cuts, axis=1)),
                        strategy.status, truth.follower_residuals(prob.last_plan, pval),
                        {"raw_status": "anticipated"})
            x, uF, raw, comp = truth.respond(x0, weights(game.followers), u_leader,
                                             strategy.u_follower, strategy.x)
            if map_status(raw).ok:
                truth.check_convexity(truth.last_response, x0)
            checked = {"followers_complementarity": comp}
            checked.update(truth.follower_residuals(truth.last_response, pval))
            return (x, list(np.split(uF, cuts, axis=1)), map_status(raw), checked,
                    {"raw_status": raw})

        own = truth.own_problems  # built once per TRUE followers' problem, kept with it

        def best(j: int, u_leader: FloatArray, controls: list[FloatArray],
                 x0: FloatArray) -> tuple[float, Status]:
            if bounded:
                cost, raw = best_response_cost(game, j, u_leader, controls, x0, opts)
                return cost, map_status(raw)
            if j not in own:
                own[j] = OwnProblem(game, j, game.followers[j], truth_names[j], opts)
            with np.errstate(all="ignore"):
                states = game.rollout(x0, u_leader, np.hstack(controls))
                guesses = []
                model = game.followers[j]
                if model.quadratic is None and not isinstance(game, NonlinearGame):
                    # not checked convex (no Hessian check with k followers): re-solved
                    # from the seeded starts of the two-player global check too
                    lo, hi = model.bounds_over(ms[j], game.horizon, game.time_offset)
                    for guess in verification_starts(controls[j], lo, hi):
                        stacked = list(controls)
                        stacked[j] = guess
                        guesses.append((game.rollout(x0, u_leader, np.hstack(stacked)),
                                        guess))
            cost, raw = own[j].cost(x0, u_leader, controls, states, guesses)
            return cost, map_status(raw)

        strategy.stats.solve_time = time.perf_counter() - start
        return strategy.realized_by("convex", game, x0v, nash=nash, best=best)

    @staticmethod
    def _leader_residuals(prob: LeaderProblem, w: FloatArray, pval: FloatArray,
                          lam_g: FloatArray, lam_x: FloatArray) -> dict[str, float]:
        """The leader NLP's KKT residuals (:func:`leader_kkt_residuals`)."""
        return leader_kkt_residuals(prob.lagrangian, prob.constraints, w, pval, lam_g, lam_x,
                                    prob.lbg, prob.ubg, prob.lbx, prob.ubx,
                                    prob.gslices["comp"], prob.gslices["g"],
                                    prob.layout.slices()["LAM"])

    @staticmethod
    def _schedule(schedule: Sequence[float] | None) -> list[float]:
        if schedule is None:
            return list(DEFAULT_SCHEDULE)
        try:
            eps = [float(e) for e in schedule]
        except (TypeError, ValueError):
            raise GameError(f"schedule must be a sequence of positive numbers, got "
                            f"{schedule!r}") from None
        if not eps or any(not np.isfinite(e) or e < 0 for e in eps):
            raise GameError(f"schedule must be a non-empty sequence of finite numbers >= 0, "
                            f"got {eps}")
        if any(b > a for a, b in zip(eps, eps[1:])):
            raise GameError(f"schedule must be non-increasing, got {eps}")
        return eps


__all__ = ["DEFAULT_SCHEDULE", "FALLBACK_STARTS", "IPOPT_DEFAULTS", "STATUS_MAP",
           "leader_kkt_residuals",
           "CasadiKKTBackend", "map_status"]
