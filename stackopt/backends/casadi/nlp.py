r"""The open-loop KKT formulation of the casadi backend: symbols, NLPs, checks, keys.

The formulation, its status, convexity check, caching and nonlinear
dynamics are described in :mod:`stackopt.backends.casadi.kkt` (the backend);
this module holds the pieces the two-player problem and the k-follower
problem (:mod:`stackopt.backends.casadi.followers`) both build on: a
follower's KKT system in symbols (:func:`follower_system`), the leader's
rows, the second-order and convexity checks, the IPOPT solver and its
wrapped calls, the equality-QP fast path, and the cache keys.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ...exceptions import BackendError, GameError
from ...games.convex import ConvexGame, PlayerModel
from ...games.nonlinear import NonlinearGame
from ...residuals import relative
from ...result import Status
from ...symbolic import call_on_symbols, column, next_state, scalar, short

FloatArray = NDArray[np.float64]

OPEN_LOOP = "open_loop"

#: The games whose open-loop problem this backend builds (others are converted).
OLGame = ConvexGame | NonlinearGame

#: Every IPOPT ``return_status`` -> the status the solver claims (fallback: solver_error).
#: A claimed ``optimal`` or ``optimal_inaccurate`` is then graded by the shared checks
#: (:func:`stackopt.pipeline.realize.grade`): a point IPOPT stopped at for lack of progress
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

CACHE_SIZE = 32













def map_status(raw: str) -> Status:
    """IPOPT's ``return_status`` through :data:`STATUS_MAP` (solver_error fallback)."""
    return STATUS_MAP.get(raw, Status.SOLVER_ERROR)


# --------------------------------------------------------------------------
# Symbolic pieces
# --------------------------------------------------------------------------

@dataclass
class SymbolicParams:
    """Symbolic quadratic cost parameters of a belief (None when not parametric)."""

    Q: Any = None
    R: Any = None
    QT: Any = None

    def vector(self, ca: Any) -> Any:
        """The parameters as one column (empty when not parametric)."""
        if self.Q is None:
            return ca.SX(0, 1)
        return ca.vertcat(ca.vec(self.Q), ca.vec(self.R), ca.vec(self.QT))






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
        """The bounds of each of ``T`` stages from ``offset`` on."""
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
                 UL: Any, UF: Any, params: SymbolicParams | None, own: str) -> Any:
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


def leader_rows(ca: Any, game: OLGame, xs: list[Any], UL: Any, UF: Any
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
class Symbols:
    """The decision symbols of one horizon: x_0 (a parameter), states, controls, cost data."""

    x0: Any
    X: Any  # (n, T): x_1 .. x_T
    UL: Any  # (m_L, T)
    UF: Any  # (m_F, T)
    params: SymbolicParams

    @property
    def xs(self) -> list[Any]:
        """[x_0, x_1, ..., x_T] as columns."""
        return [self.x0] + [self.X[:, t] for t in range(self.X.size2())]

    @classmethod
    def of(cls, ca: Any, game: OLGame, parametric: bool) -> Symbols:
        """The symbols of a game (the belief's cost data as parameters when ``parametric``)."""
        T, n, mF = game.horizon, game.n, game.m_follower
        params = SymbolicParams()
        if parametric:  # the belief's Q, R, Q_T are NLP parameters, not constants
            params = SymbolicParams(ca.SX.sym("Q", n, n), ca.SX.sym("R", mF, mF),
                                    ca.SX.sym("QT", n, n))
        return cls(ca.SX.sym("x0", n), ca.SX.sym("X", n, T), ca.SX.sym("UL", game.m_leader, T),
                   ca.SX.sym("UF", mF, T), params)


def follower_system(ca: Any, game: OLGame, model: PlayerModel, name: str,
                     sym: Symbols, hessians: bool, own_controls: Any = None,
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
    dyn = ca.horzcat(*[next_state(game, xs[t], UL[:, t], stacked[:, t], t) - xs[t + 1]
                       for t in range(T)])
    lag = cost + ca.dot(P, dyn)
    if ng:
        lag += ca.dot(LAM, g)
    if nh:
        lag += ca.dot(NU, h)
    own = ca.vertcat(ca.vec(UF), ca.vec(X))
    grad = ca.gradient(lag, own)
    system = _FollowerSystem(cost, g, h, P, LAM, NU, grad, dyn)
    if isinstance(game, NonlinearGame) or not (hessians or exact_convexity(model)):
        # a follower whose convexity is not certified (nonlinear dynamics, or a general
        # model with check_convexity=False) is graded on its second-order conditions
        system.second_order = _SecondOrder(ca, sym, system, own, int(UF.numel()))
    elif hessians:
        system.convexity = _Convexity(ca, game, model, name, sym, cost, g, h, g_src, h_src,
                                      None if own_controls is None else UF, own_input)
    return system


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

    def __init__(self, ca: Any, sym: Symbols, fs: _FollowerSystem, own: Any,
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
                 sym: Symbols, cost: Any, g: Any, h: Any, g_src: list[str],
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
        return f"at u_leader = {short(UL[0])}, u_follower = {short(UF[0])}"
    return (f"at a sampled play with u_leader_0 = {short(UL[0])}, "
            f"u_follower_0 = {short(UF[0])}")


# --------------------------------------------------------------------------
# Built problems (cached)
# --------------------------------------------------------------------------

def build_nlpsol(ca: Any, name: str, nlp: dict[str, Any], solver_options: dict[str, Any],
                 warm: bool) -> Any:
    """IPOPT on ``nlp`` with the defaults, ``solver_options``, and a warm start's settings."""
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


def run_solver(solver: Any, what: str, **args: Any) -> Any:
    """Call a casadi ``nlpsol``; wrap any exception it raises in a BackendError."""
    try:
        return solver(**args)
    except Exception as exc:
        raise BackendError(f"IPOPT (via casadi) raised an exception on {what}: "
                           f"{type(exc).__name__}: {_first_lines(exc)}") from exc


@dataclass
class Layout:
    """Offsets of the blocks of a decision vector, in column-major (time-major) order."""

    sizes: dict[str, tuple[int, int]]

    def slices(self) -> dict[str, slice]:
        """Each block's slice of the decision vector."""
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
        """The length of the decision vector."""
        return sum(r * c for r, c in self.sizes.values())


class LeaderProblem:
    """The leader's NLP with the belief follower's KKT conditions, built once."""

    def __init__(self, game: OLGame, belief: PlayerModel, name: str, parametric: bool,
                 check_hessian: bool, solver_options: dict[str, Any]) -> None:
        import casadi as ca

        start = time.perf_counter()
        T, n, mL, mF = game.horizon, game.n, game.m_leader, game.m_follower
        self.models = (game.leader, belief)  # keep the cached objects (and their ids) alive
        sym = Symbols.of(ca, game, parametric)
        x0, X, UL, UF, xs, params = sym.x0, sym.X, sym.UL, sym.UF, sym.xs, sym.params
        fs = follower_system(ca, game, belief, name, sym, check_hessian)
        self.ng, self.nh = fs.ng, fs.nh
        leader_cost, GL, self.ngl, HL, self.nhl = leader_rows(ca, game, xs, UL, UF)
        self.layout = Layout({"X": (n, T), "UL": (mL, T), "UF": (mF, T), "P": (n, T),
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
        self.solver = build_nlpsol(ca, "stackopt_kkt", nlp, solver_options, warm=False)
        self.warm_solver = (build_nlpsol(ca, "stackopt_kkt_warm", nlp, solver_options, warm=True)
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
        self.equality_qp = EqualityQP.of(ca, w, p, leader_cost, g_all, self)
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


class EqualityQP:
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
           prob: LeaderProblem) -> EqualityQP | None:
        """The fast path of ``prob``, or None when its NLP is not an equality QP."""
        equalities = np.all(prob.lbg == prob.ubg) and not prob.mpcc
        free = not (np.any(np.isfinite(prob.lbx)) or np.any(np.isfinite(prob.ubx)))
        if not (equalities and free):
            return None
        return cls.build(ca, w, p, f, g, int(prob.layout.sizes["X"][0]))

    @classmethod
    def build(cls, ca: Any, w: Any, p: Any, f: Any, g: Any, n: int,
              convex: bool = False) -> EqualityQP | None:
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
            if len(self._lu) > CACHE_SIZE:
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




def array_key(a: Any) -> tuple[Any, ...]:
    """A hashable key of an array's values (None as is)."""
    if a is None:
        return (None,)
    if callable(a):  # a per-stage bound or right-hand side given as a function of t
        return ("function", id(a))
    return (a.shape, a.tobytes())


def model_key(model: PlayerModel, parametric: bool) -> tuple[Any, ...]:
    """What the built NLP depends on: the constraint pattern and (unless parametric) the cost."""
    cons = tuple((array_key(c.C_u), array_key(c.d), array_key(c.C_x), c.equality)
                 for c in model.linear_constraints)
    callables = tuple(None if fn is None else id(fn) for fn in (
        model.inequalities, model.equalities, model.joint_inequalities, model.joint_equalities))
    if model.quadratic is not None:
        cost: tuple[Any, ...] = ("quadratic", model.role)
        if not parametric:
            q = model.quadratic
            cost += (array_key(q.Q), array_key(q.R), array_key(q.Q_terminal),
                     array_key(q.S), array_key(q.q), array_key(q.r),
                     array_key(q.q_terminal))
    else:
        cost = ("general", id(model.stage_cost), id(model.terminal_cost))
    return (cost, array_key(model.u_lower), array_key(model.u_upper), cons, callables)






# --------------------------------------------------------------------------
# Convexity checks
# --------------------------------------------------------------------------

def exact_convexity(model: PlayerModel) -> bool:
    """Quadratic cost with affine constraints: convexity was checked exactly on the data."""
    return model.quadratic is not None and model.has_only_linear_constraints


# --------------------------------------------------------------------------
# The backend
# --------------------------------------------------------------------------

def max_abs(a: Any) -> float:
    """The largest absolute entry (0 for an empty array)."""
    arr = np.asarray(a, dtype=float).ravel()
    return float(np.max(np.abs(arr))) if arr.size else 0.0


#: The follower KKT residuals of :func:`_kkt_residuals`.
KKT_RESIDUALS = ("follower_stationarity", "complementarity", "follower_feasibility",
                 "dual_feasibility")




def leader_kkt_residuals(lagrangian: Any, constraints: Any, w: FloatArray, pval: FloatArray,
                         lam_g: FloatArray, lam_x: FloatArray, lbg: FloatArray,
                         ubg: FloatArray, lbx: FloatArray, ubx: FloatArray, comp: slice,
                         rows: slice, multipliers: slice) -> dict[str, float]:
    r"""The leader NLP's KKT residuals at IPOPT's point: one scaling for 1 and k followers.

    ``leader_stationarity``: the gradient of the NLP's Lagrangian,
    :math:`\nabla f + J^\top \lambda_g + \lambda_x`, relative to its terms
    (:func:`~stackopt.residuals.relative`), at the last relaxation solved (its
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
