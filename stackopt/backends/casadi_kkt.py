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
(:func:`stackopt.play.realize_convex`) plays, checks and grades it with the
``tol`` option, as for every backend.  A schedule stopping at a large
:math:`\varepsilon` leaves the belief's complementarity at about that
:math:`\varepsilon`: graded, never a silent success.  Exceptions raised by
casadi (a misspelled IPOPT option, say) are re-raised as
:class:`~stackopt.BackendError`.

The KKT conditions characterize the follower's best response exactly when
its problem is convex in its OWN decision :math:`u^F` (for the given
:math:`x_0` and leader plan; strict convexity is not needed: an LP follower's
KKT conditions are necessary and sufficient too, and a non-unique response
follows the optimistic convention of :mod:`stackopt.play`).  The check is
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
:mod:`stackopt.play`).

Several followers.  An open-loop game with k followers (an
:class:`~stackopt.LQGame`, a :class:`~stackopt.ConvexGame` or a
:class:`~stackopt.NonlinearGame`) is solved by
:mod:`~stackopt.backends.casadi_followers` (every believed follower's KKT
system stacked, built by :func:`_follower_system` with its own controls, and
the leader graded by :func:`leader_kkt_residuals` as here).
"""

from __future__ import annotations

import time
import warnings
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..bilevel import Bilevel
from ..convex import ConvexGame, PlayerModel, as_convex
from ..exceptions import BackendError, GameError
from ..game import LQGame, check_int, require_single_follower
from ..nonlinear import NonlinearGame, as_nonlinear
from ..play import (
    DEFAULT_TOL,
    Responder,
    Strategy,
    check_tol,
    relative,
    warn,
)
from ..result import Result, SolverStats, Status
from ..starts import sample_start
from ..symbolic import call_on_symbols, column, scalar
from .base import (
    check_options,
    check_warm_start,
    lq_beliefs,
    lq_followers_game,
    plan_lq_followers,
)

FloatArray = NDArray[np.float64]

OPEN_LOOP = "open_loop"

#: The games whose open-loop problem this backend builds (others are converted).
OLGame = ConvexGame | NonlinearGame

#: Every IPOPT ``return_status`` -> the status the solver claims (fallback: solver_error).
#: A claimed ``optimal`` or ``optimal_inaccurate`` is then graded by the shared checks
#: (:func:`stackopt.play.grade`): a point IPOPT stopped at for lack of progress
#: (``Search_Direction_Becomes_Too_Small``) is kept when its residuals hold.
STATUS_MAP: dict[str, Status] = {
    "Solve_Succeeded": Status.OPTIMAL,
    "Solved_To_Acceptable_Level": Status.OPTIMAL_INACCURATE,
    "Feasible_Point_Found": Status.OPTIMAL_INACCURATE,
    "Search_Direction_Becomes_Too_Small": Status.OPTIMAL_INACCURATE,
    "Infeasible_Problem_Detected": Status.INFEASIBLE,
    "Diverging_Iterates": Status.UNBOUNDED,
    "Maximum_Iterations_Exceeded": Status.USER_LIMIT,
    "Maximum_CpuTime_Exceeded": Status.USER_LIMIT,
    "Maximum_WallTime_Exceeded": Status.USER_LIMIT,
    "User_Requested_Stop": Status.USER_LIMIT,
    "Restoration_Failed": Status.SOLVER_ERROR,
    "Error_In_Step_Computation": Status.SOLVER_ERROR,
    "Not_Enough_Degrees_Of_Freedom": Status.SOLVER_ERROR,
    "Invalid_Problem_Definition": Status.SOLVER_ERROR,
    "Invalid_Option": Status.SOLVER_ERROR,
    "Invalid_Number_Detected": Status.SOLVER_ERROR,
    "Unrecoverable_Exception": Status.SOLVER_ERROR,
    "NonIpopt_Exception_Thrown": Status.SOLVER_ERROR,
    "Insufficient_Memory": Status.SOLVER_ERROR,
    "Internal_Error": Status.SOLVER_ERROR,
}

#: Default Scholtes relaxation schedule (eps of lambda_i g_i >= -eps).  Five warm-started
#: steps reach the same solutions as eight decades (1e-1, ..., 1e-8) in ~25% fewer IPOPT
#: iterations on random limited-follower LQ games; pass ``schedule=`` for a gentler one.
DEFAULT_SCHEDULE: tuple[float, ...] = (1e-1, 1e-2, 1e-4, 1e-6, 1e-8)

#: IPOPT defaults: silent, and tight enough for 1e-6 agreement with the closed form and
#: the QP backend.  IPOPT relaxes every bound by ``bound_relax_factor`` (1e-8) by default,
#: which leaves active constraints violated at that level: switched off.
IPOPT_DEFAULTS: dict[str, Any] = {"print_level": 0, "sb": "yes", "tol": 1e-12,
                                  "max_iter": 1000, "bound_relax_factor": 0.0}

#: Relative tolerance of the convexity check (:class:`_Convexity`).
CONVEXITY_RTOL = 1e-8

#: Seeded points around the first solution where the follower's convexity is checked.
CONVEXITY_SAMPLES = 16

_CACHE_SIZE = 32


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
    from .casadi_followers import bounds_only

    return (isinstance(game, ConvexGame) and game.has_follower_sequence
            and not game.time_varying and bounds_only(game.leader)
            and all(bounds_only(f) for f in game.followers))


def map_status(raw: str) -> Status:
    """IPOPT's ``return_status`` through :data:`STATUS_MAP` (solver_error fallback)."""
    return STATUS_MAP.get(raw, Status.SOLVER_ERROR)


# --------------------------------------------------------------------------
# Symbolic pieces
# --------------------------------------------------------------------------

@dataclass
class _Params:
    """Symbolic quadratic cost parameters of a belief (None when not parametric)."""

    Q: Any = None
    R: Any = None
    QT: Any = None

    def vector(self, ca: Any) -> Any:
        if self.Q is None:
            return ca.SX(0, 1)
        return ca.vertcat(ca.vec(self.Q), ca.vec(self.R), ca.vec(self.QT))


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


def _stage_constraints(ca: Any, model: PlayerModel, name: str, x: Any, u: Any, t: int,
                       n: int, m: int, *, bounds: StageBounds | None, u_leader: Any = None,
                       u_follower: Any = None, affine_in: Any = None
                       ) -> tuple[Any, Any, list[str], list[str]]:
    """Stacked ``g <= 0`` and ``h == 0`` of one stage, and the function each row comes from.

    Bounds are rows when given (:class:`StageBounds`); joint constraints see
    ``u_leader`` and ``u_follower``.  With ``affine_in`` (a follower's own
    control of the stage), an equality must be affine in it (its affinity
    along the states the follower moves is checked numerically with the
    convexity).  A per-stage bound or row absent at this stage (infinite)
    but present at others is the inactive row ``-1 <= 0``, so that every
    stage has the same rows (its multiplier is driven to 0 by complementarity).
    """
    g: list[Any] = []
    h: list[Any] = []
    g_src: list[str] = []
    h_src: list[str] = []

    def add(rows: Any, equality: bool, source: str) -> None:
        # Each row is labelled with its function and its row within what it returned.
        (h if equality else g).append(rows)
        (h_src if equality else g_src).extend(f"{source}, row {i}"
                                              for i in range(int(rows.numel())))

    if bounds is not None:
        for i in np.flatnonzero(bounds.upper_rows):
            hi = bounds.upper[i]
            add(u[int(i)] - hi if np.isfinite(hi) else ca.SX(-1.0), False, f"{name}.u_upper")
        for i in np.flatnonzero(bounds.lower_rows):
            lo = bounds.lower[i]
            add(lo - u[int(i)] if np.isfinite(lo) else ca.SX(-1.0), False, f"{name}.u_lower")
    for k, con in enumerate(model.linear_constraints):
        d = con.rhs_over(1, t)[0]
        lhs = ca.mtimes(con.state_matrix(n), x) + ca.mtimes(con.C_u, u)
        rows = ca.vertcat(*[lhs[i] - d[i] if np.isfinite(d[i]) else ca.SX(-1.0)
                            for i in range(con.rows)])
        add(rows, con.equality, f"{name}.linear_constraints[{k}]")
    own_args = (x, u, t)
    joint_args = (x, u_leader, u_follower, t)
    for attr, args, equality in (("inequalities", own_args, False),
                                 ("equalities", own_args, True),
                                 ("joint_inequalities", joint_args, False),
                                 ("joint_equalities", joint_args, True)):
        fn = getattr(model, attr)
        if fn is None:
            continue
        what = f"{name}.{attr} (stage t={t})"
        rows = column(call_on_symbols(fn, f"{name}.{attr}", *args), what)
        if equality and affine_in is not None and rows.numel() \
                and not ca.is_linear(rows, affine_in):
            raise GameError(f"{what} must be affine in the follower's own control for the "
                            f"KKT substitution")
        add(rows, equality, f"{name}.{attr}")
    return ((ca.vertcat(*g) if g else ca.SX(0, 1)), (ca.vertcat(*h) if h else ca.SX(0, 1)),
            g_src, h_src)


@dataclass
class StageBounds:
    """A player's bounds at one stage, and which bound rows exist at any stage."""

    lower: FloatArray
    upper: FloatArray
    lower_rows: NDArray[np.bool_]
    upper_rows: NDArray[np.bool_]

    @classmethod
    def over(cls, model: PlayerModel, m: int, T: int, offset: int) -> list[StageBounds]:
        lo, hi = model.bounds_over(m, T, offset)
        lo_rows = np.asarray(np.isfinite(lo).any(axis=0), dtype=bool)
        hi_rows = np.asarray(np.isfinite(hi).any(axis=0), dtype=bool)
        return [cls(lo[t], hi[t], lo_rows, hi_rows) for t in range(T)]


def _stack_stages(ca: Any, stages: Sequence[Any], what: str) -> tuple[Any, int]:
    """Stack per-stage vectors as columns; every stage must have the same length."""
    sizes = {int(s.numel()) for s in stages}
    if len(sizes) > 1:
        raise GameError(f"{what} returns vectors of different lengths over the stages: "
                        f"{sorted(sizes)}")
    size = sizes.pop() if sizes else 0
    return (ca.horzcat(*stages) if size else ca.SX(0, len(stages))), size


@dataclass
class _FollowerSystem:
    """The follower's problem in symbols: cost, constraints, Lagrangian gradient, Hessians."""

    cost: Any
    g: Any  # (ng, T)
    h: Any  # (nh, T)
    P: Any  # (n, T) costates p_1..p_T
    LAM: Any  # (ng, T)
    NU: Any  # (nh, T)
    grad: Any  # gradient of the Lagrangian in [vec(UF); vec(X)]
    dyn: Any  # (n, T): f_t(x_t, u^L_t, u^F_t) - x_{t+1}
    convexity: _Convexity | None = None
    second_order: _SecondOrder | None = None

    @property
    def ng(self) -> int:
        return int(self.g.size1())

    @property
    def nh(self) -> int:
        return int(self.h.size1())


def _player_cost(ca: Any, game: OLGame, model: PlayerModel, name: str, xs: list[Any],
                 UL: Any, UF: Any, params: _Params | None, own: str) -> Any:
    r""":math:`J = \phi(x_T) + \sum_t \ell_t` in symbols (parametric quadratic if asked)."""
    T = game.horizon
    total = ca.SX(0)
    if params is not None and params.Q is not None:
        U = UL if own == "leader" else UF
        for t in range(T):
            total += ca.bilin(params.Q, xs[t], xs[t]) + ca.bilin(params.R, U[:, t], U[:, t])
        return total + ca.bilin(params.QT, xs[T], xs[T])
    for t in range(T):
        tt = t + game.time_offset
        value = call_on_symbols(model.stage_cost, f"{name}.stage_cost",
                                xs[t], UL[:, t], UF[:, t], tt)
        total += scalar(value, f"{name}.stage_cost (stage t={tt})")
    value = call_on_symbols(model.terminal_cost, f"{name}.terminal_cost", xs[T])
    return total + scalar(value, f"{name}.terminal_cost")


def _leader_rows(ca: Any, game: OLGame, xs: list[Any], UL: Any, UF: Any
                 ) -> tuple[Any, Any, int, Any, int]:
    """The leader's cost and its stacked stage constraints: (J^L, G^L, n_G, H^L, n_H)."""
    n, mL = game.n, game.m_leader
    leader_cost = _player_cost(ca, game, game.leader, "leader", xs, UL, UF, None, "leader")
    gl, hl = [], []
    for t in range(game.horizon):
        g_t, h_t, _, _ = _stage_constraints(ca, game.leader, "leader", xs[t], UL[:, t],
                                            t + game.time_offset, n, mL, bounds=None,
                                            u_leader=UL[:, t], u_follower=UF[:, t])
        gl.append(g_t)
        hl.append(h_t)
    GL, ngl = _stack_stages(ca, gl, "leader.inequalities")
    HL, nhl = _stack_stages(ca, hl, "leader.equalities")
    return leader_cost, GL, ngl, HL, nhl


@dataclass
class _Symbols:
    """The decision symbols of one horizon: x_0 (a parameter), states, controls, cost data."""

    x0: Any
    X: Any  # (n, T): x_1 .. x_T
    UL: Any  # (m_L, T)
    UF: Any  # (m_F, T)
    params: _Params

    @property
    def xs(self) -> list[Any]:
        """[x_0, x_1, ..., x_T] as columns."""
        return [self.x0] + [self.X[:, t] for t in range(self.X.size2())]

    @classmethod
    def of(cls, ca: Any, game: OLGame, parametric: bool) -> _Symbols:
        T, n, mF = game.horizon, game.n, game.m_follower
        params = _Params()
        if parametric:  # the belief's Q, R, Q_T are NLP parameters, not constants
            params = _Params(ca.SX.sym("Q", n, n), ca.SX.sym("R", mF, mF), ca.SX.sym("QT", n, n))
        return cls(ca.SX.sym("x0", n), ca.SX.sym("X", n, T), ca.SX.sym("UL", game.m_leader, T),
                   ca.SX.sym("UF", mF, T), params)


def _follower_system(ca: Any, game: OLGame, model: PlayerModel, name: str,
                     sym: _Symbols, hessians: bool, own_controls: Any = None,
                     own_input: Any = None) -> _FollowerSystem:
    r"""One follower's problem in symbols: its cost, rows, Lagrangian and gradient.

    ``own_controls``: with k followers, this follower's controls (a block of
    rows of ``sym.UF``, which stacks every follower's and drives the shared
    dynamics); its cost and constraints see only its own controls, and its
    Lagrangian is differentiated in its own controls and the states.  Default
    ``sym.UF`` (the two-player game).  ``own_input(t)``: then its input matrix
    :math:`B^j_t` (for the convexity check, ``hessians``).
    """
    T, n = game.horizon, game.n
    xs, X, UL, UF, params = sym.xs, sym.X, sym.UL, sym.UF, sym.params
    stacked = UF
    if own_controls is not None:
        UF = own_controls
    mF = int(UF.size1())
    cost = _player_cost(ca, game, model, name, xs, UL, UF, params, "follower")
    gs, hs = [], []
    g_src: list[str] = []
    h_src: list[str] = []
    stage_bounds = StageBounds.over(model, mF, T, game.time_offset)
    for t in range(T):
        g_t, h_t, g_src, h_src = _stage_constraints(
            ca, model, name, xs[t], UF[:, t], t + game.time_offset, n, mF,
            bounds=stage_bounds[t], u_leader=UL[:, t], u_follower=UF[:, t], affine_in=UF[:, t])
        gs.append(g_t)
        hs.append(h_t)
    g, ng = _stack_stages(ca, gs, f"{name}.inequalities")
    h, nh = _stack_stages(ca, hs, f"{name}.equalities")
    P = ca.SX.sym("P", n, T)
    LAM = ca.SX.sym("LAM", ng, T)
    NU = ca.SX.sym("NU", nh, T)
    dyn = ca.horzcat(*[_next_state(ca, game, xs[t], UL[:, t], stacked[:, t], t) - xs[t + 1]
                       for t in range(T)])
    lag = cost + ca.dot(P, dyn)
    if ng:
        lag += ca.dot(LAM, g)
    if nh:
        lag += ca.dot(NU, h)
    own = ca.vertcat(ca.vec(UF), ca.vec(X))
    grad = ca.gradient(lag, own)
    system = _FollowerSystem(cost, g, h, P, LAM, NU, grad, dyn)
    if isinstance(game, NonlinearGame) or not (hessians or _exact_convexity(model)):
        # a follower whose convexity is not certified (nonlinear dynamics, or a general
        # model with check_convexity=False) is graded on its second-order conditions
        system.second_order = _SecondOrder(ca, sym, system, own, int(UF.numel()))
    elif hessians:
        system.convexity = _Convexity(ca, game, model, name, sym, cost, g, h, g_src, h_src,
                                      None if own_controls is None else UF, own_input)
    return system


def _next_state(ca: Any, game: OLGame, x: Any, u_leader: Any,
                u_follower: Any, t: int) -> Any:
    r""":math:`x_{t+1}` in symbols: the game's own dynamics, or its matrices (``t`` local)."""
    if isinstance(game, NonlinearGame):
        # with k followers the dynamics receive the list of the followers' controls
        return column(call_on_symbols(game.dynamics, "dynamics", x, u_leader,
                                 game._controls(u_follower), t + game.time_offset),
                       "dynamics")
    return (ca.mtimes(game.A_at(t), x) + ca.mtimes(game.B_leader_at(t), u_leader)
            + ca.mtimes(game.B_follower_at(t), u_follower))


#: A follower inequality is strongly active in the second-order check when its
#: multiplier exceeds this, relative to max(1, the largest multiplier).
ACTIVE_MULTIPLIER = 1e-6


class _SecondOrder:
    r"""The second-order check of a follower's stationary response (nonlinear dynamics).

    With nonlinear dynamics the follower's problem at a fixed leader plan is no
    longer convex, and its KKT conditions only say that the response is
    stationary.  It is a strict local minimum when the Hessian of the
    follower's Lagrangian in its own variables :math:`w = (u^F, x_{1..T})`,
    :math:`H = \nabla^2_{ww} \mathcal L^F`, is positive definite on the null
    space :math:`Z` of the Jacobian of its equality rows (the dynamics, its
    equalities) and of its strongly active inequalities (multiplier above
    :data:`ACTIVE_MULTIPLIER`, relative): the second-order sufficient
    condition (conservative at a degenerate active row, which it leaves out).
    The residual

    .. math::

        r = \frac{\max(0, -\lambda_{\min}(Z^\top H Z))}
                 {\max(\max_i |\lambda_i(Z^\top H Z)|,\ \mathrm{tiny})}

    is 0 at a strict local minimum (and on a flat direction) and 1 at a
    saddle or a maximum whose most negative curvature is the largest one.
    """

    def __init__(self, ca: Any, sym: _Symbols, fs: _FollowerSystem, own: Any,
                 n_controls: int) -> None:
        self.n_controls = n_controls  # the follower's own controls lead ``own``
        eq = ca.vertcat(ca.vec(fs.dyn), ca.vec(fs.h))
        self.fn = ca.Function(
            "follower_second_order",
            [sym.x0, ca.vec(sym.X), ca.vec(sym.UL), ca.vec(sym.UF), sym.params.vector(ca),
             ca.vec(fs.P), ca.vec(fs.LAM), ca.vec(fs.NU)],
            [ca.densify(ca.jacobian(fs.grad, own)), ca.densify(ca.jacobian(eq, own)),
             ca.densify(ca.jacobian(ca.vec(fs.g), own))])

    def evaluate(self, x0: FloatArray, X: FloatArray, UL: FloatArray, UF: FloatArray,
                 params: FloatArray, P: FloatArray, LAM: FloatArray,
                 NU: FloatArray) -> tuple[float, float, FloatArray]:
        r"""The residual :math:`r`, :math:`\lambda_{\min}` and its direction in :math:`u^F`.

        The arguments are vec'ed.  The direction is the :math:`u^F` part of
        :math:`Z v` for the eigenvector :math:`v` of :math:`\lambda_{\min}` (the
        way down from a saddle), in the layout of ``UF``.
        """
        import scipy.linalg as sla

        H, Je, Jg = (np.asarray(v, dtype=float) for v in
                     self.fn(x0, X, UL, UF, params, P, LAM, NU))
        lam = np.asarray(LAM, dtype=float).ravel()
        active = lam > ACTIVE_MULTIPLIER * max(1.0, float(np.max(np.abs(lam), initial=0.0)))
        J = np.vstack([Je, Jg[active]]) if lam.size else Je
        Z = sla.null_space(J) if J.shape[0] else np.eye(H.shape[0])
        nu = self.n_controls
        if Z.shape[1] == 0:  # no freedom left: the response is the only feasible point
            return 0.0, float("inf"), np.zeros(nu)
        eig, vec = np.linalg.eigh(Z.T @ (0.5 * (H + H.T)) @ Z)
        if not np.all(np.isfinite(eig)):
            return float("inf"), float("nan"), np.zeros(nu)
        scale = max(float(np.max(np.abs(eig))), float(np.finfo(float).tiny))
        return max(0.0, -float(eig[0])) / scale, float(eig[0]), (Z @ vec[:, 0])[:nu]


class _Convexity:
    r"""The follower's convexity in its OWN decision, for a fixed :math:`x_0` and leader plan.

    The follower chooses :math:`u^F = (u^F_0, \dots, u^F_{T-1})`; the states
    follow affinely, :math:`x_t = \bar x_t + S_t u^F`, so each stage function
    :math:`f(x_t, u^F_t)` is a function of :math:`u^F` through the linear map
    :math:`M_t = [S_t; E_t]` and its Hessian in :math:`u^F` is
    :math:`M_t^\top \nabla^2 f\, M_t`.  The check: the cost's Hessian
    :math:`\sum_t M_t^\top \nabla^2 \ell_t M_t + S_T^\top \nabla^2 \phi S_T`
    is PSD, every nonlinear inequality row is convex and every equality row
    affine on the range of its :math:`M_t`; a not strictly convex follower
    (an LP, a cost flat in some direction) passes.  State terms the follower
    cannot move (outside the range of :math:`S_t`) may be anything, and so may
    the dependence on the leader's control.  The Hessians are evaluated at the
    solution and at :data:`CONVEXITY_SAMPLES` seeded points around it (within
    the bounds where both are finite), since convexity is a property of the
    functions, not of one point.
    """

    def __init__(self, ca: Any, game: ConvexGame, model: PlayerModel, name: str,
                 sym: _Symbols, cost: Any, g: Any, h: Any, g_src: list[str],
                 h_src: list[str], own: Any = None, own_input: Any = None) -> None:
        # with k followers: ``own`` the follower's control symbols, ``own_input(t)`` its B^j_t
        T, n = game.horizon, game.n
        xs, UF = sym.xs, (sym.UF if own is None else own)
        mF = int(UF.size1())
        B_at = game.B_follower_at if own_input is None else own_input
        self.name, self.time_offset = name, game.time_offset
        (lo_l, hi_l), (lo_f, hi_f) = (game.leader.bounds_over(game.m_leader, T, self.time_offset),
                                      model.bounds_over(mF, T, self.time_offset))
        self.lower, self.upper = (lo_l, lo_f), (hi_l, hi_f)
        blocks = [ca.vertcat(xs[t], UF[:, t]) for t in range(T)] + [xs[T]]
        # S_t = d x_t / d u^F (x_0 and the leader's plan fixed); M_t maps u^F to block t.
        S = np.zeros((n, T * mF))
        self.maps: list[FloatArray] = []
        for t in range(T):
            E = np.zeros((mF, T * mF))
            E[:, t * mF:(t + 1) * mF] = np.eye(mF)
            self.maps.append(np.vstack([S, E]))
            S = game.A_at(t) @ S + B_at(t) @ E
        self.maps.append(S)
        outputs = [ca.densify(ca.hessian(cost, blk)[0]) for blk in blocks]
        self.rows: list[tuple[str, int, int, bool]] = []  # (function, stage, row, equality)
        for mat, src, equality in ((g, g_src, False), (h, h_src, True)):
            for t in range(T):
                for i in range(int(mat.size1())):
                    if not ca.is_linear(mat[i, t], blocks[t]):
                        outputs.append(ca.densify(ca.hessian(mat[i, t], blocks[t])[0]))
                        self.rows.append((src[i], t, i, equality))
        self.ranges = [_range_basis(M) for M in self.maps]
        self.fn = ca.Function("follower_convexity", [sym.x0, ca.vec(sym.X), ca.vec(sym.UL),
                                                     ca.vec(UF), sym.params.vector(ca)],
                              outputs)
        self.sampled = False

    def check(self, x0: FloatArray, X: FloatArray, UL: FloatArray, UF: FloatArray,
              params: FloatArray, samples: int | None = None) -> None:
        """Raise a GameError naming the function and the point where convexity fails.

        ``X``, ``UL``, ``UF`` are the solution, (T, .) arrays.  The first check of a
        built problem samples around it; later ones check the solution only.
        """
        count = (0 if self.sampled else CONVEXITY_SAMPLES) if samples is None else samples
        self.sampled = True
        rng = np.random.default_rng(0)
        points = [(X, UL, UF)]
        for _ in range(count):
            points.append((X + _spread(X) * rng.standard_normal(X.shape),
                           _sample(rng, UL, self.lower[0], self.upper[0]),
                           _sample(rng, UF, self.lower[1], self.upper[1])))
        for k, (Xk, ULk, UFk) in enumerate(points):
            with np.errstate(all="ignore"):
                values = [np.asarray(v, dtype=float) for v in
                          self.fn(x0, Xk.ravel(), ULk.ravel(), UFk.ravel(), params)]
            if k and not all(np.all(np.isfinite(v)) for v in values):
                continue  # a sampled point outside the functions' domain (log, sqrt, ...)
            T = len(self.maps) - 1
            H = sum(M.T @ Hb @ M for M, Hb in zip(self.maps, values[:T + 1]))
            lam = _min_eig(H)
            if lam < -CONVEXITY_RTOL * max(1.0, float(np.max(np.abs(H), initial=0.0))):
                raise GameError(
                    f"{self.name}.stage_cost is not convex in the follower's own controls "
                    f"{_where(ULk, UFk)}: the Hessian of its cost in u_follower has eigenvalue "
                    f"{lam:.3g} < 0; the KKT substitution would be wrong (pass "
                    f"check_convexity=False to skip this check)")
            for (src, t, i, equality), Hr in zip(self.rows, values[T + 1:]):
                B = self.ranges[t]
                R = B.T @ (0.5 * (Hr + Hr.T)) @ B
                scale = max(1.0, float(np.max(np.abs(Hr), initial=0.0)))
                if equality and float(np.max(np.abs(R), initial=0.0)) > CONVEXITY_RTOL * scale:
                    raise GameError(
                        f"{src.split(', row')[0]} (stage t={t + self.time_offset}"
                        f"{_row(src)}) is not affine in "
                        f"the follower's own controls {_where(ULk, UFk)}: the KKT "
                        f"substitution needs affine follower equalities")
                lam = _min_eig(R)
                if not equality and lam < -CONVEXITY_RTOL * scale:
                    raise GameError(
                        f"{src.split(', row')[0]} (stage t={t + self.time_offset}"
                        f"{_row(src)}) is not convex in "
                        f"the follower's own controls {_where(ULk, UFk)}: its Hessian has "
                        f"eigenvalue {lam:.3g} < 0; the KKT substitution would be wrong (pass "
                        f"check_convexity=False to skip this check)")


def _row(source: str) -> str:
    """", row i" of a row label (the row within the function that returned it)."""
    return source[source.index(", row"):] if ", row" in source else ""


def _range_basis(M: FloatArray) -> FloatArray:
    """An orthonormal basis of the column space of ``M``."""
    if M.size == 0:
        return np.zeros((M.shape[0], 0))
    U, sv, _ = np.linalg.svd(M, full_matrices=False)
    keep = sv > 1e-12 * max(1.0, float(sv[0]) if sv.size else 0.0)
    return np.asarray(U[:, keep])


def _min_eig(H: Any) -> float:
    Hn = np.asarray(H, dtype=float)
    if Hn.size == 0:
        return 0.0
    return float(np.linalg.eigvalsh(0.5 * (Hn + Hn.T))[0])


def _spread(values: FloatArray) -> float:
    """The half-width of the sampling box around a solution: its size, at least 1."""
    return max(1.0, float(np.max(np.abs(values), initial=0.0)))


def _sample(rng: np.random.Generator, center: FloatArray, lower: FloatArray,
            upper: FloatArray) -> FloatArray:
    """Uniform in the bounds where both are finite, around ``center`` (clipped) elsewhere."""
    boxed = np.isfinite(lower) & np.isfinite(upper)
    wide = np.clip(center + _spread(center) * rng.standard_normal(center.shape), lower, upper)
    u = rng.random(center.shape)
    lo, hi = np.where(boxed, lower, 0.0), np.where(boxed, upper, 0.0)
    return np.where(boxed, lo + (hi - lo) * u, wide)


def _where(UL: FloatArray, UF: FloatArray) -> str:
    """A sampled point, short: the stage-0 controls (all of them for a one-stage problem)."""
    if UL.shape[0] == 1:
        return f"at u_leader = {_short(UL[0])}, u_follower = {_short(UF[0])}"
    return (f"at a sampled play with u_leader_0 = {_short(UL[0])}, "
            f"u_follower_0 = {_short(UF[0])}")


def _short(v: FloatArray) -> str:
    return "[" + ", ".join(f"{float(e):.4g}" for e in np.ravel(v)) + "]"


# --------------------------------------------------------------------------
# Built problems (cached)
# --------------------------------------------------------------------------

def _nlpsol(ca: Any, name: str, nlp: dict[str, Any], solver_options: dict[str, Any],
            warm: bool) -> Any:
    ipopt = dict(IPOPT_DEFAULTS)
    if warm:
        # A warm start from the previous homotopy solution: keep its multipliers and
        # start with a small barrier parameter so IPOPT does not walk away from it.
        ipopt.update(warm_start_init_point="yes", mu_init=1e-4, warm_start_bound_push=1e-9,
                     warm_start_mult_bound_push=1e-9, warm_start_slack_bound_push=1e-9)
    ipopt.update(solver_options)
    try:
        # Evaluation errors (log of 0 at a start, say) are IPOPT's to handle by
        # backtracking; casadi's per-evaluation warnings would only be noise.
        return ca.nlpsol(name, "ipopt", nlp, {"ipopt": ipopt, "print_time": False,
                                              "error_on_fail": False,
                                              "show_eval_warnings": False})
    except Exception as exc:  # casadi reports bad options as RuntimeError/TypeError/...
        raise BackendError(
            f"casadi could not create the IPOPT solver {name!r} with solver_options="
            f"{solver_options!r}: {type(exc).__name__}: {_first_lines(exc)}. solver_options "
            f"are IPOPT options under their IPOPT names and types (e.g. {{'max_iter': 100, "
            f"'tol': 1e-10}}, no 'ipopt.' prefix)") from exc


def _first_lines(exc: BaseException, lines: int = 3) -> str:
    """The start of a (possibly long, multi-line) casadi error message, on one line."""
    return " | ".join(str(exc).strip().splitlines()[:lines])


def _run_solver(solver: Any, what: str, **args: Any) -> Any:
    """Call a casadi ``nlpsol``; wrap any exception it raises in a BackendError."""
    try:
        return solver(**args)
    except Exception as exc:
        raise BackendError(f"IPOPT (via casadi) raised an exception on {what}: "
                           f"{type(exc).__name__}: {_first_lines(exc)}") from exc


@dataclass
class _Layout:
    """Offsets of the blocks of a decision vector, in column-major (time-major) order."""

    sizes: dict[str, tuple[int, int]]

    def slices(self) -> dict[str, slice]:
        out, k = {}, 0
        for key, (rows, cols) in self.sizes.items():
            out[key] = slice(k, k + rows * cols)
            k += rows * cols
        return out

    def unpack(self, w: FloatArray) -> dict[str, FloatArray]:
        """Blocks as (T, rows) arrays (the transpose of the CasADi (rows, T) matrices)."""
        sl = self.slices()
        return {key: np.asarray(w[sl[key]]).reshape(cols, rows)
                for key, (rows, cols) in self.sizes.items()}

    @property
    def total(self) -> int:
        return sum(r * c for r, c in self.sizes.values())


class _LeaderProblem:
    """The leader's NLP with the belief follower's KKT conditions, built once."""

    def __init__(self, game: OLGame, belief: PlayerModel, name: str, parametric: bool,
                 check_hessian: bool, solver_options: dict[str, Any]) -> None:
        import casadi as ca

        start = time.perf_counter()
        T, n, mL, mF = game.horizon, game.n, game.m_leader, game.m_follower
        self.models = (game.leader, belief)  # keep the cached objects (and their ids) alive
        sym = _Symbols.of(ca, game, parametric)
        x0, X, UL, UF, xs, params = sym.x0, sym.X, sym.UL, sym.UF, sym.xs, sym.params
        fs = _follower_system(ca, game, belief, name, sym, check_hessian)
        self.ng, self.nh = fs.ng, fs.nh
        leader_cost, GL, self.ngl, HL, self.nhl = _leader_rows(ca, game, xs, UL, UF)
        self.layout = _Layout({"X": (n, T), "UL": (mL, T), "UF": (mF, T), "P": (n, T),
                               "LAM": (self.ng, T), "NU": (self.nh, T)})
        w = ca.vertcat(ca.vec(X), ca.vec(UL), ca.vec(UF), ca.vec(fs.P), ca.vec(fs.LAM),
                       ca.vec(fs.NU))
        p = ca.vertcat(x0, params.vector(ca))
        comp = fs.LAM * fs.g
        blocks = [("dyn", ca.vec(fs.dyn)), ("stat", fs.grad), ("h", ca.vec(fs.h)),
                  ("g", ca.vec(fs.g)), ("comp", ca.vec(comp)), ("gl", ca.vec(GL)),
                  ("hl", ca.vec(HL))]
        self.gslices: dict[str, slice] = {}
        k = 0
        for key, expr in blocks:
            self.gslices[key] = slice(k, k + int(expr.numel()))
            k += int(expr.numel())
        g_all = ca.vertcat(*[expr for _, expr in blocks])
        self.ncon = k
        nlp = {"x": w, "p": p, "f": leader_cost, "g": g_all}
        self.mpcc = self.ng > 0
        self.solver = _nlpsol(ca, "stackopt_kkt", nlp, solver_options, warm=False)
        self.warm_solver = (_nlpsol(ca, "stackopt_kkt_warm", nlp, solver_options, warm=True)
                            if self.mpcc else None)
        self.constraints = ca.Function("kkt_residuals", [w, p], [g_all])
        # The leader NLP's Lagrangian gradient, term by term (the leader's KKT check).
        lam_g, lam_x = ca.SX.sym("lam_g", self.ncon), ca.SX.sym("lam_x", w.numel())
        self.lagrangian = ca.Function(
            "leader_lagrangian", [w, p, lam_g, lam_x],
            [ca.gradient(leader_cost, w), ca.mtimes(ca.jacobian(g_all, w).T, lam_g), lam_x])
        self.convexity = fs.convexity
        self.second_order = fs.second_order
        # Variable bounds: multipliers of inequalities >= 0, leader control bounds.
        sl = self.layout.slices()
        self.lbx = np.full(self.layout.total, -np.inf)
        self.ubx = np.full(self.layout.total, np.inf)
        self.lbx[sl["LAM"]] = 0.0
        lo, hi = game.leader.bounds_over(mL, T, game.time_offset)
        self.lbx[sl["UL"]] = lo.ravel()
        self.ubx[sl["UL"]] = hi.ravel()
        self.lbg = np.zeros(self.ncon)
        self.ubg = np.zeros(self.ncon)
        for key in ("g", "gl"):
            self.lbg[self.gslices[key]] = -np.inf
        self.ubg[self.gslices["comp"]] = np.inf  # lbg of comp is -eps, set per solve
        self.equality_qp = _EqualityQP.of(ca, w, p, leader_cost, g_all, self)
        self.n = n
        self.build_time = time.perf_counter() - start

    def check_convexity(self, w: FloatArray, pval: FloatArray) -> None:
        """Check the belief's convexity around the solution ``w`` (no-op when exact)."""
        if self.convexity is not None:
            b = self.layout.unpack(w)
            self.convexity.check(pval[:self.n], b["X"], b["UL"], b["UF"], pval[self.n:])

    def second_order_residual(self, w: FloatArray, pval: FloatArray) -> dict[str, float]:
        """``belief_second_order`` of the anticipated response (nonlinear dynamics only)."""
        if self.second_order is None:
            return {}
        sl = self.layout.slices()
        r, _, _ = self.second_order.evaluate(pval[:self.n], w[sl["X"]], w[sl["UL"]],
                                             w[sl["UF"]], pval[self.n:], w[sl["P"]],
                                             w[sl["LAM"]], w[sl["NU"]])
        return {"belief_second_order": r}


class _EqualityQP:
    r"""The leader NLP when it is an equality-constrained QP, solved by its KKT system.

    Without inequalities (no follower inequalities, no leader rows or bounds)
    and with a quadratic objective and affine constraints, one Newton step is
    exact: with :math:`H = \nabla^2 f`, :math:`J = \partial g / \partial w`,

    .. math::

        \begin{bmatrix} H & J^\top \\ J & 0 \end{bmatrix}
        \begin{bmatrix} w \\ \lambda \end{bmatrix}
        = -\begin{bmatrix} \nabla f(0) \\ g(0) \end{bmatrix}.

    :math:`H` and :math:`J` depend on the belief's parameters but not on
    :math:`x_0`, so their LU factorization is kept per parameter value and a
    re-solve from another initial state is one back-substitution.  A singular
    system falls back to IPOPT.
    """

    def __init__(self, matrices: Any, rhs: Any, n: int, convex: bool = False) -> None:
        self.matrices = matrices  # p -> (H, J)
        self.rhs = rhs            # p -> (grad f(0), g(0))
        self.n = n                # leading entries of p that are x0
        self.convex = convex      # H >= 0 known by construction: no dense check
        self._lu: OrderedDict[bytes, tuple[Any, Any, Any, Any] | None] = OrderedDict()

    def _factor(self, pval: FloatArray) -> tuple[Any, Any, Any, Any] | None:
        r"""The KKT factorization, or None: singular, or a non-convex objective.

        A KKT point of a QP whose objective is not convex may be a saddle: only a
        convex one (:math:`H \succeq 0`, checked densely once per belief) takes
        this path.
        """
        import scipy.sparse as sp
        import scipy.sparse.linalg as spla

        H, J = (m.sparse() for m in self.matrices(pval))
        dense = H.toarray() if not self.convex else np.zeros((0, 0))
        scale = max(1.0, float(np.max(np.abs(dense), initial=0.0)))
        if dense.size and np.linalg.eigvalsh(0.5 * (dense + dense.T))[0] < -1e-12 * scale:
            return None
        K = sp.bmat([[H, J.T], [J, None]], format="csc")
        try:
            return spla.splu(K), H.tocsr(), J.tocsr(), J.T.tocsr()
        except RuntimeError:  # exactly singular
            return None

    @classmethod
    def of(cls, ca: Any, w: Any, p: Any, f: Any, g: Any,
           prob: _LeaderProblem) -> _EqualityQP | None:
        """The fast path of ``prob``, or None when its NLP is not an equality QP."""
        equalities = np.all(prob.lbg == prob.ubg) and not prob.mpcc
        free = not (np.any(np.isfinite(prob.lbx)) or np.any(np.isfinite(prob.ubx)))
        if not (equalities and free):
            return None
        return cls.build(ca, w, p, f, g, int(prob.layout.sizes["X"][0]))

    @classmethod
    def build(cls, ca: Any, w: Any, p: Any, f: Any, g: Any, n: int,
              convex: bool = False) -> _EqualityQP | None:
        r"""The fast path of :math:`\min f` s.t. :math:`g = 0` (None: not a QP), n = len(x0).

        ``convex``: the objective is known convex (no dense eigenvalue check).
        """
        if not (ca.is_quadratic(f, w) and ca.is_linear(g, w)):
            return None
        zero = ca.DM.zeros(w.shape)
        H = ca.hessian(f, w)[0]
        J = ca.jacobian(g, w)
        grad0 = ca.substitute(ca.gradient(f, w), w, zero)
        g0 = ca.substitute(g, w, zero)
        return cls(ca.Function("eqp_matrices", [p], [H, J]),
                   ca.Function("eqp_rhs", [p], [grad0, g0]), n, convex)

    def solve(self, pval: FloatArray
              ) -> tuple[FloatArray, FloatArray, dict[str, float]] | None:
        r"""Primal ``w``, multipliers ``lam_g`` (casadi's sign) and the KKT residuals.

        The residuals are those of :meth:`CasadiKKTBackend._leader_residuals`,
        read off the linear system: ``leader_stationarity`` is
        :math:`H w + \nabla f(0) + J^\top \lambda` relative to its terms,
        ``leader_constraints`` :math:`J w + g(0)` relative to :math:`\max(1, |w|)`.
        None when the system is singular.
        """
        key = pval[self.n:].tobytes()
        if key not in self._lu:
            self._lu[key] = self._factor(pval)
            if len(self._lu) > _CACHE_SIZE:
                self._lu.popitem(last=False)
        hit = self._lu[key]
        if hit is None:
            return None
        lu, H, J, Jt = hit
        grad0, g0 = (np.asarray(v, dtype=float).ravel() for v in self.rhs(pval))
        sol = lu.solve(-np.concatenate([grad0, g0]))
        if not np.all(np.isfinite(sol)):
            return None
        w, lam = sol[:grad0.size], sol[grad0.size:]
        Hw, Jl, Jw = H @ w, Jt @ lam, J @ w
        scale = max(1.0, float(np.max(np.abs(w), initial=0.0)))
        return w, lam, {"leader_stationarity": relative(Hw + grad0 + Jl, Hw, grad0, Jl),
                        "leader_constraints": float(np.max(np.abs(Jw + g0), initial=0.0))
                        / scale,
                        "belief_complementarity": 0.0}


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
        sym = _Symbols.of(ca, game, parametric)
        x0, X, UL, UF, params = sym.x0, sym.X, sym.UL, sym.UF, sym.params
        fs = _follower_system(ca, game, follower, "follower", sym, check_hessian)
        self.ng, self.nh = fs.ng, fs.nh
        self.layout = _Layout({"X": (n, T), "UF": (mF, T)})
        w = ca.vertcat(ca.vec(X), ca.vec(UF))
        p = ca.vertcat(x0, ca.vec(UL), params.vector(ca))
        g_all = ca.vertcat(ca.vec(fs.dyn), ca.vec(fs.g), ca.vec(fs.h))
        self.nd = n * T
        self.solver = _nlpsol(ca, "stackopt_follower", {"x": w, "p": p, "f": fs.cost,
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


def _array_key(a: Any) -> tuple[Any, ...]:
    if a is None:
        return (None,)
    if callable(a):  # a per-stage bound or right-hand side given as a function of t
        return ("function", id(a))
    return (a.shape, a.tobytes())


def _model_key(model: PlayerModel, parametric: bool) -> tuple[Any, ...]:
    """What the built NLP depends on: the constraint pattern and (unless parametric) the cost."""
    cons = tuple((_array_key(c.C_u), _array_key(c.d), _array_key(c.C_x), c.equality)
                 for c in model.linear_constraints)
    callables = tuple(None if fn is None else id(fn) for fn in (
        model.inequalities, model.equalities, model.joint_inequalities, model.joint_equalities))
    if model.quadratic is not None:
        cost: tuple[Any, ...] = ("quadratic", model.role)
        if not parametric:
            q = model.quadratic
            cost += (_array_key(q.Q), _array_key(q.R), _array_key(q.Q_terminal),
                     _array_key(q.S), _array_key(q.q), _array_key(q.r),
                     _array_key(q.q_terminal))
    else:
        cost = ("general", id(model.stage_cost), id(model.terminal_cost))
    return (cost, _array_key(model.u_lower), _array_key(model.u_upper), cons, callables)


def _game_key(game: OLGame, *models: PlayerModel) -> tuple[Any, ...]:
    if isinstance(game, NonlinearGame):  # the dynamics are a function of the stage
        return ("nonlinear", id(game.dynamics), game.n, game.m_leader, game.m_follower,
                game.horizon, game.time_offset)
    # The stage index only matters to user functions; quadratic models ignore it.
    timed = any(m.quadratic is None or not m.has_only_linear_constraints for m in models)
    return (_array_key(game.A), _array_key(game.B_leader), _array_key(game.B_follower),
            game.horizon, game.time_offset if timed else None)


def _options_key(options: dict[str, Any]) -> tuple[Any, ...]:
    return tuple(sorted((k, repr(v)) for k, v in options.items()))


# --------------------------------------------------------------------------
# Convexity checks
# --------------------------------------------------------------------------

def _exact_convexity(model: PlayerModel) -> bool:
    """Quadratic cost with affine constraints: convexity was checked exactly on the data."""
    return model.quadratic is not None and model.has_only_linear_constraints


# --------------------------------------------------------------------------
# The backend
# --------------------------------------------------------------------------

def _max_abs(a: Any) -> float:
    arr = np.asarray(a, dtype=float).ravel()
    return float(np.max(np.abs(arr))) if arr.size else 0.0


#: The follower KKT residuals of :func:`_kkt_residuals`.
KKT_RESIDUALS = ("follower_stationarity", "complementarity", "follower_feasibility",
                 "dual_feasibility")


def _kkt_residuals(stat: Any, g: Any, h: Any, lam: Any) -> dict[str, float]:
    """Max-abs follower KKT residuals from the stationarity, constraints and multipliers."""
    g = np.asarray(g, dtype=float).ravel()
    lam = np.asarray(lam, dtype=float).ravel()
    return {
        "follower_stationarity": _max_abs(stat),
        "complementarity": _max_abs(lam * g) if g.size else 0.0,
        "follower_feasibility": max(float(np.max(g, initial=0.0)), _max_abs(h)),
        "dual_feasibility": float(np.max(-lam, initial=0.0)),
    }


def leader_kkt_residuals(lagrangian: Any, constraints: Any, w: FloatArray, pval: FloatArray,
                         lam_g: FloatArray, lam_x: FloatArray, lbg: FloatArray,
                         ubg: FloatArray, lbx: FloatArray, ubx: FloatArray, comp: slice,
                         rows: slice, multipliers: slice) -> dict[str, float]:
    r"""The leader NLP's KKT residuals at IPOPT's point: one scaling for 1 and k followers.

    ``leader_stationarity``: the gradient of the NLP's Lagrangian,
    :math:`\nabla f + J^\top \lambda_g + \lambda_x`, relative to its terms
    (:func:`~stackopt.play.relative`), at the last relaxation solved (its
    complementarity rows :math:`\lambda_i g_i \ge -\varepsilon` included);
    ``leader_constraints``: the violation of every row but the relaxed
    complementarity, and of the variable bounds, relative to
    :math:`\max(1, |w|)`; ``belief_complementarity``: :math:`\max_i \max(0,
    -\lambda_i g_i)` at :math:`\varepsilon = 0`, relative to
    :math:`\max(1, |\lambda| |g|)`.

    Parameters
    ----------
    lagrangian : casadi.Function
        ``(w, p, lam_g, lam_x) -> (grad f, J^T lam_g, lam_x)``.
    constraints : casadi.Function
        ``(w, p) -> g``.
    w, pval, lam_g, lam_x : ndarray
        IPOPT's primal point, the parameters and its multipliers.
    lbg, ubg, lbx, ubx : ndarray
        The rows' and the variables' bounds (the complementarity rows' lower
        bound is not read).
    comp, rows, multipliers : slice
        The complementarity rows :math:`\lambda_i g_i` in ``g``, the
        followers' inequality rows :math:`g_i` in ``g`` and their multipliers
        :math:`\lambda_i` in ``w`` (in the same order).
    """
    df, jl, lx = (np.asarray(v, dtype=float).ravel()
                  for v in lagrangian(w, pval, lam_g, lam_x))
    g_all = np.asarray(constraints(w, pval), dtype=float).ravel()
    excess = np.maximum(np.maximum(lbg - g_all, g_all - ubg), 0.0)
    excess[comp] = 0.0
    bounds = np.maximum(np.maximum(lbx - w, w - ubx), 0.0)
    scale = max(1.0, float(np.max(np.abs(w), initial=0.0)))
    lam, g = w[multipliers], g_all[rows]
    product = max(float(np.max(np.abs(lam), initial=0.0))
                  * float(np.max(np.abs(g), initial=0.0)), 1.0)
    return {"leader_stationarity": relative(df + jl + lx, df, jl, lx),
            "leader_constraints": max(float(np.max(excess, initial=0.0)),
                                      float(np.max(bounds, initial=0.0))) / scale,
            "belief_complementarity": float(np.max(np.maximum(-g_all[comp], 0.0),
                                                   initial=0.0)) / product}


class CasadiKKTBackend:
    """Open-loop Stackelberg games by KKT substitution of the follower (CasADi + IPOPT).

    Accepts :class:`~stackopt.convex.ConvexGame`, :class:`~stackopt.LQGame`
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
        self._leader_cache: OrderedDict[tuple[Any, ...], _LeaderProblem] = OrderedDict()
        self._response_cache: OrderedDict[tuple[Any, ...], _ResponseProblem] = OrderedDict()

    def accepts(self, game: Any, info: str) -> bool:
        """Open-loop information on an LQGame, a ConvexGame, a NonlinearGame or a Bilevel.

        A game with a sequence of followers too (their stacked KKT systems,
        :mod:`~stackopt.backends.casadi_followers`).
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

    @staticmethod
    def _lookup(cache: OrderedDict[tuple[Any, ...], Any], key: tuple[Any, ...],
                build: Any) -> tuple[Any, bool]:
        if key in cache:
            cache.move_to_end(key)
            return cache[key], True
        cache[key] = build()
        if len(cache) > _CACHE_SIZE:
            cache.popitem(last=False)
        return cache[key], False

    def leader_problem(self, game: OLGame, belief: PlayerModel, name: str = "belief",
                       check_convexity: bool = True,
                       solver_options: dict[str, Any] | None = None
                       ) -> tuple[_LeaderProblem, bool]:
        """The built (cached) leader NLP of ``game`` against ``belief``, and whether cached."""
        opts = dict(solver_options or {})
        parametric = _parametric(belief)
        check_hessian = check_convexity and not _exact_convexity(belief) \
            and not isinstance(game, NonlinearGame)
        key = (_game_key(game, game.leader, belief), _model_key(game.leader, False),
               _model_key(belief, parametric),
               check_hessian, _options_key(opts))
        return self._lookup(self._leader_cache, key, lambda: _LeaderProblem(
            game, belief, name, parametric, check_hessian, opts))

    def response_problem(self, game: OLGame, follower: PlayerModel,
                         check_convexity: bool = True,
                         solver_options: dict[str, Any] | None = None
                         ) -> tuple[_ResponseProblem, bool]:
        """The built (cached) NLP of the follower's best response to a leader plan."""
        opts = dict(solver_options or {})
        parametric = _parametric(follower)
        check_hessian = check_convexity and not _exact_convexity(follower) \
            and not isinstance(game, NonlinearGame)
        key = (_game_key(game, follower), _model_key(follower, parametric), check_hessian,
               _options_key(opts))
        return self._lookup(self._response_cache, key, lambda: _ResponseProblem(
            game, follower, parametric, check_hessian, opts))

    def response_solution(self, game: OLGame, u_leader: ArrayLike, x0: ArrayLike,
                          follower: PlayerModel | None = None, *, check_convexity: bool = True,
                          solver_options: dict[str, Any] | None = None,
                          initial_guess: ArrayLike | None = None
                          ) -> tuple[_ResponseProblem, FloatArray, FloatArray, FloatArray,
                                     FloatArray, Status]:
        r"""The follower's NLP at a fixed plan, solved: the one solve of every response.

        :meth:`follower_response` and the sensitivities
        (:mod:`stackopt.backends.casadi_sensitivity`) both call it.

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
        sol = _run_solver(prob.solver, "the follower's response", x0=w_init,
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
                        ) -> tuple[_LeaderProblem, FloatArray, FloatArray, FloatArray,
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
        sol = _run_solver(prob.solver, "the leader problem", x0=zeros_w, p=pval, lbx=prob.lbx,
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
        :mod:`stackopt.backends.casadi_sensitivity`).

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
        from .casadi_sensitivity import RealizedCostSensitivity

        return RealizedCostSensitivity(game, x0, tau, belief_model, backend=self,
                                       check_convexity=check_convexity,
                                       solver_options=solver_options)

    def responder(self, game: OLGame, check_convexity: bool,
                  solver_options: dict[str, Any]) -> Responder:
        r"""The TRUE follower's convex solve for :func:`~stackopt.play.realize_convex`.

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
        (:func:`stackopt.play.realize_convex`), checks and grades it; its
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
            :data:`~stackopt.play.DEFAULT_TOL`).  IPOPT's own convergence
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
            :data:`~stackopt.starts.START_RADIUS` ``* max(1, |guess|)`` around the guess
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
            :func:`~stackopt.play.realize_convex`).  ``stats.extra`` holds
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
            step = _run_solver(solver, f"the leader problem (eps={eps:g})", x0=w0, p=pval,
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
        r"""The starts of a solve, in rounds (:func:`stackopt.starts.solve_from_starts`).

        ``starts > 1``: one round, the multistart: ``initial_guess`` (on a
        NonlinearGame without one, the cold start below) and ``starts - 1``
        seeded points (uniform within the bounds where both are finite, in a
        box of half-width :data:`~stackopt.starts.START_RADIUS` ``* max(1, |guess|)`` around the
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
    def _initial_point(prob: _LeaderProblem, game: OLGame, x0: FloatArray,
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
        """An open-loop LQ game with k followers (:mod:`~stackopt.backends.casadi_followers`).

        Of the options, ``max_iter`` and ``solver_options`` apply (the NLP is
        an equality QP: there is no homotopy, no start to choose);
        ``warm_start`` is checked and has nothing to do.
        """
        from .casadi_followers import FollowersProblem, structure_key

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
            prob, cached = self._lookup(self._leader_cache, key,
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
        from .casadi_followers import FollowersProblem, convex_key, general_key

        if bounded:
            ms = game.m_followers
            key = (convex_key(game, models), _options_key(opts))
            return self._lookup(self._leader_cache, key, lambda: FollowersProblem(
                game, [(mo.lower(m), mo.upper(m)) for mo, m in zip(models, ms)], opts))
        key = (general_key(game, models, names, check_convexity), _options_key(opts))
        return self._lookup(self._leader_cache, key, lambda: FollowersProblem.general(
            game, models, names, opts, check_convexity))

    def _followers_response(self, game: OLGame, u_leader: ArrayLike, x0: ArrayLike,
                            models: Any, check_convexity: bool,
                            solver_options: dict[str, Any] | None
                            ) -> tuple[FloatArray, Status, dict[str, Any]]:
        """:meth:`follower_response` of a game with k followers: the models' Nash response.

        The modelled followers' stacked KKT system at the fixed plan
        (:meth:`~stackopt.backends.casadi_followers.FollowersProblem.respond`);
        ``models`` has one entry per follower (None: that TRUE follower).
        """
        from .casadi_followers import bounds_only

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
        the MPCC homotopy (:class:`~stackopt.backends.casadi_followers.FollowersProblem`:
        its MX form with the weights as parameters for quadratic players with
        constant bounds on fixed matrices, else :meth:`FollowersProblem.general`);
        the realized play the TRUE followers' Nash response to the plan (the
        same formulation at the fixed plan), each follower checked on its own
        problem (:func:`~stackopt.backends.casadi_followers.best_response_cost`,
        :class:`~stackopt.backends.casadi_followers.OwnProblem`) and graded by
        :func:`~stackopt.play.realize_convex_followers`.  The Hessian
        convexity check of a non-quadratic follower is the two-player one in its
        own controls (``check_convexity``; :meth:`FollowersProblem.check_convexity`),
        and its independent best response is re-solved from the seeded starts
        of :func:`~stackopt.play.verification_starts` too (the optimality gap).
        """
        from ..play import verification_starts
        from .casadi_followers import FollowersProblem, OwnProblem, best_response_cost, bounds_only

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
        return strategy.realized_by("convex_followers", game, x0v, nash=nash, best=best)

    @staticmethod
    def _leader_residuals(prob: _LeaderProblem, w: FloatArray, pval: FloatArray,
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
