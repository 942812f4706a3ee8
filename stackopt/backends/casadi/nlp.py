r"""The open-loop KKT formulation of the casadi backend in symbols, and the leader's NLP.

The formulation is described in :mod:`stackopt.backends.casadi.kkt` (the
backend).  Here: a follower's problem in symbols (:func:`follower_system`:
its cost, rows, Lagrangian and gradient, in its own controls with the
others' entering the shared dynamics: one follower is the k = 1 case), the
leader's rows (:func:`leader_rows`) and the two-player leader NLP
(``LeaderProblem``); the k-follower NLP is
:class:`~stackopt.backends.casadi.followers.FollowersProblem`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ...exceptions import GameError
from ...games.convex import ConvexGame, as_convex
from ...games.nonlinear import NonlinearGame, as_nonlinear
from ...games.player import PlayerModel
from ...games.pricing import Pricing
from ...symbolic import call_on_symbols, column, next_state, scalar
from .checks import Convexity, SecondOrder, exact_convexity
from .cones import ConeBlock, cone_block
from .solver import FloatArray, array_key

#: The games whose open-loop problem this backend builds (others are converted).
OLGame = ConvexGame | NonlinearGame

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
class FollowerSystem:
    """The follower's problem in symbols: cost, constraints, Lagrangian gradient, Hessians."""

    cost: Any
    g: Any  # (ng, T)
    h: Any  # (nh, T)
    P: Any  # (n, T) costates p_1..p_T
    LAM: Any  # (ng, T)
    NU: Any  # (nh, T)
    grad: Any  # gradient of the Lagrangian in [vec(UF); vec(X)]
    dyn: Any  # (n, T): f_t(x_t, u^L_t, u^F_t) - x_{t+1}
    variables: Any = None  # [vec(UF); vec(X)]
    ahead: Any = None  # (n, T): f_t(x_t, u^L_t, u^F_t)
    convexity: Convexity | None = None
    #: graded on a follower whose convexity is not certified (``follower_second_order``)
    second_order: SecondOrder | None = None
    #: the same conditions, built on first use: a response's uniqueness
    curvature: SecondOrder | None = None
    cones: ConeBlock | None = None  # its second-order cones and their duals

    def named(self, name: str) -> FollowerSystem:
        """The same system, its convexity check's messages naming the model ``name``."""
        if self.convexity is None or self.convexity.name == name:
            return self
        return replace(self, convexity=self.convexity.named(name))

    @property
    def ng(self) -> int:
        """Inequality rows per stage."""
        return int(self.g.size1())

    @property
    def nh(self) -> int:
        """Equality rows per stage."""
        return int(self.h.size1())

    def terms(self, ca: Any) -> list[Any]:
        r"""The terms that ``grad`` sums: the scale of its "relative" residual.

        The cost's gradient split by its quadratic model at the point,
        :math:`H v` and :math:`\nabla J - H v` (for a quadratic cost the
        split :math:`H v + c` of every backend's quadratic followers), and the
        multipliers' terms: :math:`p_{t+1}` through the dynamics,
        :math:`-p_t`, and the rows' :math:`J_g^\top \lambda`,
        :math:`J_h^\top \nu` (built when a check needs them).
        """
        v = self.variables
        own = ca.gradient(self.cost, v)
        curved = ca.jtimes(own, v, v)
        terms = [curved, own - curved, ca.gradient(ca.dot(self.P, self.ahead), v),
                 ca.vertcat(ca.SX(v.numel() - self.P.numel(), 1), -ca.vec(self.P))]
        if self.ng:
            terms.append(ca.gradient(ca.dot(self.LAM, self.g), v))
        if self.nh:
            terms.append(ca.gradient(ca.dot(self.NU, self.h), v))
        if self.cones is not None:
            terms.append(ca.gradient(self.cones.lagrangian(ca), v))
        return terms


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


def leader_rows(ca: Any, game: OLGame, xs: list[Any], UL: Any, UF: Any,
                leader: PlayerModel | None = None) -> tuple[Any, Any, int, Any, int]:
    """The leader's cost and its stacked stage constraints: (J^L, G^L, n_G, H^L, n_H).

    ``leader``: the game's leader with its functions of the follower's
    multipliers bound to their symbols (:func:`follower_duals`).
    """
    n, mL = game.n, game.m_leader
    leader = game.leader if leader is None else leader
    leader_cost = _player_cost(ca, game, leader, "leader", xs, UL, UF, None, "leader")
    gl, hl = [], []
    for t in range(game.horizon):
        g_t, h_t, _, _ = _stage_constraints(ca, leader, "leader", xs[t], UL[:, t],
                                            t + game.time_offset, n, mL, bounds=None,
                                            u_leader=UL[:, t], u_follower=UF[:, t])
        gl.append(g_t)
        hl.append(h_t)
    GL, ngl = _stack_stages(ca, gl, "leader.inequalities")
    HL, nhl = _stack_stages(ca, hl, "leader.equalities")
    return leader_cost, GL, ngl, HL, nhl


@dataclass
class Symbols:
    """The decision symbols of one horizon: x_0 (a parameter), states, controls, cost data.

    ``UF`` stacks every follower's controls (``controls``, one (m_j, T)
    block each, in order): they drive the shared dynamics; ``params`` holds
    each follower's weights as parameters (empty when it is not parametric).
    One follower is the k = 1 case.
    """

    x0: Any
    X: Any  # (n, T): x_1 .. x_T
    UL: Any  # (m_L, T)
    UF: Any  # (sum m_j, T)
    params: list[SymbolicParams]
    controls: list[Any]  # follower j's (m_j, T) block of UF

    @property
    def xs(self) -> list[Any]:
        """[x_0, x_1, ..., x_T] as columns."""
        return [self.x0] + [self.X[:, t] for t in range(self.X.size2())]

    def parameters(self, ca: Any) -> Any:
        """Every follower's weight parameters, one column (empty when none is parametric)."""
        return ca.vertcat(*[p.vector(ca) for p in self.params])

    @classmethod
    def of(cls, ca: Any, game: OLGame, parametric: Sequence[bool] = ()) -> Symbols:
        """The symbols of a game; follower j's Q, R, Q_T parameters where ``parametric[j]``."""
        T, n, ms = game.horizon, game.n, game.m_followers
        flags = list(parametric) + [False] * (len(ms) - len(parametric))
        # a parametric follower's Q, R, Q_T are NLP parameters, not constants
        params = [SymbolicParams(ca.SX.sym("Q", n, n), ca.SX.sym("R", m, m),
                                 ca.SX.sym("QT", n, n)) if flag else SymbolicParams()
                  for m, flag in zip(ms, flags)]
        controls = [ca.SX.sym(f"U{j}", m, T) for j, m in enumerate(ms)]
        return cls(ca.SX.sym("x0", n), ca.SX.sym("X", n, T), ca.SX.sym("UL", game.m_leader, T),
                   ca.vertcat(*controls), params, controls)


def follower_system(ca: Any, game: OLGame, model: PlayerModel, name: str,
                    sym: Symbols, hessians: bool, own: int = 0,
                    own_input: Any = None, checks: bool = True) -> FollowerSystem:
    r"""Follower ``own``'s problem in symbols: its cost, rows, Lagrangian and gradient.

    Its controls are block ``own`` of ``sym.UF`` (``sym.controls[own]``;
    ``sym.UF`` stacks every follower's and drives the shared dynamics): its
    cost and constraints see only its own controls, and its Lagrangian is
    differentiated in its own controls and the states.  One follower is the
    k = 1 case.  ``own_input(t)``: its input matrix :math:`B^j_t` for the
    convexity check (``hessians``; default ``game.B_follower_at``).  Without
    ``checks`` neither check is built (the system alone, e.g. traced on
    symbolic parameters that are no input of the checks' functions).
    """
    T, n = game.horizon, game.n
    xs, X, UL, UF, params = sym.xs, sym.X, sym.UL, sym.UF, sym.params[own]
    stacked, UF = UF, sym.controls[own]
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
    ahead = ca.horzcat(*[next_state(game, xs[t], UL[:, t], stacked[:, t], t)
                         for t in range(T)])
    dyn = ahead - X
    lag = cost + ca.dot(P, dyn)
    if ng:
        lag += ca.dot(LAM, g)
    if nh:
        lag += ca.dot(NU, h)
    cones = cone_block(ca, model, name, xs, UL, UF, game.time_offset)
    if cones is not None:
        lag += cones.lagrangian(ca)
    variables = ca.vertcat(ca.vec(UF), ca.vec(X))
    grad = ca.gradient(lag, variables)
    system = FollowerSystem(cost, g, h, P, LAM, NU, grad, dyn, variables, ahead, cones=cones)
    if not checks:
        return system
    system.curvature = SecondOrder(ca, sym, params.vector(ca), system, variables,
                                   int(UF.numel()))
    if isinstance(game, NonlinearGame) or not (hessians or exact_convexity(model)):
        # a follower whose convexity is not certified (nonlinear dynamics, or a general
        # model with check_convexity=False) is graded on its second-order conditions
        system.second_order = system.curvature
    elif hessians:
        system.convexity = Convexity(ca, game, model, name, sym, params.vector(ca), cost, g, h,
                                     g_src, h_src, UF, own_input)
    return system


def follower_duals(pricing: Pricing, model: PlayerModel, lam: Any, nu: Any,
                   zeros: Callable[[int], Any]) -> dict[str, Any]:
    """A static follower's multipliers by :class:`~stackopt.games.pricing.Pricing`'s groups.

    ``lam`` and ``nu`` are the one stage's multipliers of its rows in the
    order of its system (:func:`follower_system`: the finite upper bounds,
    the finite lower bounds, then its joint inequalities; its joint
    equalities), symbols or numbers of the kind of ``zeros(n)``.
    """
    n = pricing.n_follower
    upper = np.flatnonzero(np.isfinite(model.upper(n)))
    lower = np.flatnonzero(np.isfinite(model.lower(n)))
    return pricing.from_rows(lam, nu, slice(upper.size + lower.size, None),
                             {int(i): upper.size + k for k, i in enumerate(lower)},
                             {int(i): k for k, i in enumerate(upper)}, zeros)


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


def as_open_loop(game: Any, belief: Any) -> tuple[OLGame, PlayerModel]:
    """A NonlinearGame as it is, any other game as a ConvexGame; the checked belief."""
    if isinstance(game, NonlinearGame):
        return as_nonlinear(game, belief)
    return as_convex(game, belief)


def parametric(model: PlayerModel) -> bool:
    """Whether a model's cost data are NLP parameters: a quadratic cost of the paper's form.

    One built NLP then serves every such belief.  A cost with linear or cross
    terms is a constant of its NLP (keyed by all its arrays), through the
    model's stage functions.
    """
    return model.quadratic is not None and model.quadratic.is_plain


def param_values(model: PlayerModel, parametric: bool) -> FloatArray:
    """A parametric model's (vec Q, vec R, vec Q_T), column-major as casadi's vec; else empty."""
    if not parametric:
        return np.zeros(0)
    cost = model.quadratic
    assert cost is not None
    return np.concatenate([cost.Q.ravel(order="F"), cost.R.ravel(order="F"),
                           cost.Q_terminal.ravel(order="F")])


def game_key(game: OLGame, *models: PlayerModel) -> tuple[Any, ...]:
    """What a built two-player NLP depends on in the game: its dynamics and horizon."""
    if isinstance(game, NonlinearGame):  # the dynamics are a function of the stage
        return ("nonlinear", id(game.dynamics), game.n, game.m_leader, game.m_follower,
                game.horizon, game.time_offset)
    # The stage index only matters to user functions; quadratic models ignore it.
    timed = any(m.quadratic is None or not m.has_only_linear_constraints for m in models)
    return (array_key(game.A), array_key(game.B_leader), array_key(game.B_follower),
            game.horizon, game.time_offset if timed else None)


def plain_quadratic(model: Any) -> bool:
    """Whether a player's cost is quadratic of the paper's form (Q, R, Q_T validated PSD)."""
    return model.quadratic is not None and model.quadratic.is_plain


def bounds_only(model: Any) -> bool:
    """Whether a general game's player is quadratic (paper's form) with constant bounds only."""
    return (model.quadratic is not None and model.quadratic.is_plain
            and not model.bounds_vary and not model.linear_constraints
            and not model.follower_cones
            and model.inequalities is None and model.equalities is None
            and model.joint_inequalities is None and model.joint_equalities is None)


def bounded_followers_game(game: Any) -> bool:
    """A ConvexGame with k followers of the MX formulation (bounds-only quadratic players)."""
    return (isinstance(game, ConvexGame) and game.has_follower_sequence
            and not game.time_varying and bounds_only(game.leader)
            and all(bounds_only(f) for f in game.followers))
