r"""General convex games: linear (time-varying) dynamics, convex costs, constraints.

A :class:`ConvexGame` is the open-loop Stackelberg game

.. math::

    x_{t+1} = A_t x_t + B^L_t u^L_t + B^F_t u^F_t, \qquad t = 0, \dots, T-1,

    J^i = \phi^i(x_T) + \sum_{t=0}^{T-1} \ell^i_t(x_t, u^L_t, u^F_t),

where each player ``i`` has a :class:`PlayerModel`: a stage cost
:math:`\ell^i_t` and a terminal cost :math:`\phi^i` written as Python
functions of CasADi symbols, and optional constraints on its OWN control
at every stage :math:`t = 0, \dots, T-1`:

.. math::

    \underline u^i \le u^i_t \le \overline u^i, \qquad
    C_x x_t + C_u u^i_t \le d \ (\text{or} = d), \qquad
    g^i(x_t, u^i_t, t) \le 0, \qquad
    h^i(x_t, u^i_t, t) = 0,

and joint stage constraints :math:`g^i(x_t, u^L_t, u^F_t, t) \le 0`,
:math:`h^i(\cdot) = 0` that see both controls of the stage (a leader's may
involve the follower's response; a follower's are parametrized by the
leader's control).  The follower's problem must be convex in its OWN
decision for the given :math:`x_0` and leader plan: its cost and
inequalities convex, its equalities affine in :math:`u^F` (the states it
moves included); it need not be strictly convex.

Constraints are stage constraints only: they hold at :math:`t = 0, \dots, T-1`
on :math:`(x_t, u^i_t)`.  There is no terminal state constraint on :math:`x_T`
(penalize :math:`x_T` in the terminal cost :math:`\phi^i` instead), and a row with
a state term at :math:`t = 0` involves the GIVEN :math:`x_0`: a row that no
:math:`u^i_0` can satisfy at that :math:`x_0` makes the game infeasible.

The follower minimizes :math:`J^F` over its controls given the leader's
whole announced plan; the leader minimizes :math:`J^L` anticipating that
best response (computed under a *belief*: another :class:`PlayerModel`
of the same kind as the true follower).

This module only defines and validates games; it never imports a solver.
Numeric cost evaluation of a non-quadratic model calls its functions with
:class:`casadi.DM` arguments (casadi is imported lazily, only then).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..exceptions import GameError
from .lqgame import (
    Followers,
    LQGame,
    QuadraticCost,
    as_array,
    as_matrix,
    as_vector,
    check_int,
    check_magnitude,
    check_start,
    per_follower,
    require_single_follower,
)

FloatArray = NDArray[np.float64]

#: ``stage_cost(x_t, u_leader_t, u_follower_t, t) -> scalar``.
StageCost = Callable[[Any, Any, Any, int], Any]
#: ``terminal_cost(x_T) -> scalar``.
TerminalCost = Callable[[Any], Any]
#: ``g(x_t, u_own_t, t) -> vector`` (``<= 0``) or ``h(...) -> vector`` (``== 0``).
ConstraintFunction = Callable[[Any, Any, int], Any]
#: ``g(x_t, u_leader_t, u_follower_t, t) -> vector``: a stage constraint seeing both controls.
JointConstraintFunction = Callable[[Any, Any, Any, int], Any]

ROLES = ("leader", "follower")
_CONSTRAINT_ARGS = ("u_lower", "u_upper", "linear_constraints", "inequalities", "equalities",
                    "joint_inequalities", "joint_equalities")


def _constraint_args(constraints: Any, name: str) -> dict[str, Any]:
    """``constraints`` as PlayerModel constraint keyword arguments, or raise naming ``name``."""
    if constraints is None:
        return {}
    if not isinstance(constraints, Mapping):
        raise GameError(f"{name} must be a dict of constraint arguments, got "
                        f"{type(constraints).__name__}")
    unknown = sorted(str(k) for k in constraints if k not in _CONSTRAINT_ARGS)
    if unknown:
        raise GameError(f"{name} has unknown constraint argument(s) {unknown}; "
                        f"allowed: {sorted(_CONSTRAINT_ARGS)}")
    return dict(constraints)


def _frozen(arr: FloatArray) -> FloatArray:
    """``arr`` made read-only: a frozen game's data must not change under a cached solver."""
    arr.flags.writeable = False
    return arr


def _bound_vector(value: Any, name: str, sign: float) -> Any:
    """A bound: a vector, a (T, m) per-stage array or a function of t.

    ``sign * inf`` entries mean "no bound"; NaN and ``-sign * inf`` are faults.
    A function is checked when its model is attached to a game (it needs the stages).
    """
    if value is None or callable(value):
        return value
    arr = as_array(value, name)
    if arr.ndim > 2:
        raise GameError(f"{name} must be a vector, a (T, m) per-stage array or a function "
                        f"of t, got {arr.ndim} dimensions")
    arr = arr.reshape(-1) if arr.ndim < 2 else arr
    _check_bound_entries(arr, name, sign)
    return _frozen(arr)


def _check_bound_entries(arr: FloatArray, name: str, sign: float) -> None:
    if np.any(np.isnan(arr)):
        raise GameError(f"{name} has NaN entries")
    if np.any(arr == -sign * np.inf):
        side = "lower" if sign < 0 else "upper"
        raise GameError(f"{name} has {'+' if sign < 0 else '-'}inf entries (an infeasible "
                        f"{side} bound); use {'-' if sign < 0 else '+'}inf for 'no bound'")


def _per_stage(value: Any, name: str, size: int, T: int, offset: int) -> FloatArray:
    """A constant, per-stage (indexed by absolute t) or callable datum as a (T, size) array."""
    if callable(value):
        rows = []
        for t in range(offset, offset + T):
            try:
                v = as_array(value(t), f"{name}({t})").reshape(-1)
            except GameError:
                raise
            except Exception as exc:  # a user function failing is a game fault
                raise GameError(f"{name}({t}) failed: {type(exc).__name__}: {exc}") from exc
            if v.size != size:
                raise GameError(f"{name}({t}) has {v.size} entries, expected {size}")
            rows.append(v)
        return np.array(rows)
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 2:
        if arr.shape[0] < offset + T or arr.shape[1] != size:
            raise GameError(f"{name} has shape {arr.shape}, expected ({offset + T}, {size}): "
                            f"one row per stage t = 0..{offset + T - 1}")
        return np.asarray(arr[offset:offset + T])
    return np.tile(arr, (T, 1))


@dataclass(frozen=True, eq=False)
class LinearConstraint:
    r"""Affine stage constraint on a player's own control, at every stage.

    .. math::

        C_x x_t + C_u u_t \le d \quad (\text{or } = d \text{ when } \mathtt{equality}),
        \qquad t = 0, \dots, T-1.

    The rows never constrain the terminal state :math:`x_T` (stage constraints
    only, see :mod:`stackopt.games.convex`); at :math:`t = 0` they involve the given
    :math:`x_0`.

    Parameters
    ----------
    C_u : array_like, shape (p, m_own)
        Coefficients of the player's own control (a 1-D sequence is one row).
    d : array_like or callable
        Right-hand side: (p,) at every stage, or per stage a (T, p) array
        (row t for the absolute stage t) or a function ``t -> (p,)``; a
        ``+inf`` entry of an inequality row means no row at that stage.
    C_x : array_like, shape (p, n), optional
        Coefficients of the state (default: none).
    equality : bool
        Equality rows instead of inequalities.
    """

    C_u: FloatArray
    d: FloatArray
    C_x: FloatArray | None = None
    equality: bool = False

    def __post_init__(self) -> None:
        # The owner (leader.linear_constraints[k], ...) is not known yet: the class names it.
        C_u = _frozen(as_matrix(self.C_u, "LinearConstraint.C_u"))
        object.__setattr__(self, "C_u", C_u)
        d = self.d
        if not callable(d):
            arr = as_array(d, "LinearConstraint.d")
            if arr.ndim == 2:  # one right-hand side per stage
                if arr.shape[1] != C_u.shape[0]:
                    raise GameError(f"LinearConstraint.d has shape {arr.shape}, expected "
                                    f"(T, {C_u.shape[0]}) (one row per stage)")
                if np.any(np.isnan(arr)) or np.any(arr == -np.inf):
                    raise GameError("LinearConstraint.d has NaN or -inf entries (+inf: no row "
                                    "at that stage)")
                d = _frozen(arr)
            else:
                d = _frozen(as_vector(d, "LinearConstraint.d", C_u.shape[0]))
        object.__setattr__(self, "d", d)
        if self.C_x is not None:
            C_x = _frozen(as_matrix(self.C_x, "LinearConstraint.C_x"))
            if C_x.shape[0] != C_u.shape[0]:  # residual() would broadcast them silently
                raise GameError(f"LinearConstraint.C_x has {C_x.shape[0]} rows, expected "
                                f"p = {C_u.shape[0]} (rows of C_u)")
            object.__setattr__(self, "C_x", C_x)
        if not isinstance(self.equality, (bool, np.bool_)):
            raise GameError(f"LinearConstraint.equality must be a bool, got {self.equality!r}")
        object.__setattr__(self, "equality", bool(self.equality))
        if self.equality and isinstance(self.d, np.ndarray) and np.any(np.isinf(self.d)):
            raise GameError("LinearConstraint.d has inf entries in equality rows")

    @property
    def stage_varying(self) -> bool:
        """Whether the right-hand side is given per stage (an array or a function of t)."""
        return callable(self.d) or np.ndim(self.d) == 2

    def rhs_over(self, T: int, offset: int = 0) -> FloatArray:
        """The right-hand sides of the stages ``offset..offset+T-1``, shape (T, p).

        ``+inf`` means that the row does not hold at that stage.
        """
        d = _per_stage(self.d, "LinearConstraint.d", self.rows, T, offset)
        if np.any(np.isnan(d)) or np.any(d == -np.inf) or (self.equality
                                                           and np.any(np.isinf(d))):
            raise GameError("LinearConstraint.d has NaN, -inf (or, in equality rows, inf) "
                            "entries")
        return d

    @property
    def rows(self) -> int:
        """Number of rows p."""
        return int(self.C_u.shape[0])

    def validate(self, name: str, n: int, m: int) -> None:
        """Check the shapes against state ``n`` and own control ``m``, and the magnitudes."""
        if self.C_u.shape[1] != m:
            raise GameError(f"{name}.C_u has shape {self.C_u.shape}, expected ({self.rows}, {m})")
        if self.C_x is not None and self.C_x.shape != (self.rows, n):
            raise GameError(f"{name}.C_x has shape {self.C_x.shape}, expected ({self.rows}, {n})")
        for attr in ("C_u", "C_x", "d"):
            value = getattr(self, attr)
            if value is not None and not callable(value):
                check_magnitude(value, f"{name}.{attr}")

    def state_matrix(self, n: int) -> FloatArray:
        """``C_x``, or zeros (p, n) when the constraint has no state term."""
        return np.zeros((self.rows, n)) if self.C_x is None else self.C_x

    def residual(self, x: FloatArray, u: FloatArray, offset: int = 0) -> FloatArray:
        r"""Stage-wise :math:`C_x x_t + C_u u_t - d_t`, shape (T, p), for x (>= T, n), u (T, m).

        ``offset`` is the absolute index of stage 0 (for per-stage right-hand
        sides); a row absent at a stage (``d_t = +inf``) has residual ``-inf``.
        """
        T = u.shape[0]
        return x[:T] @ self.state_matrix(x.shape[1]).T + u @ self.C_u.T - self.rhs_over(T, offset)


def _quadratic_stage(cost: QuadraticCost, role: str) -> StageCost:
    """Stage cost :math:`x^T Q x + u^T R u + 2 x^T S u + 2 q^T x + 2 r^T u`, own control only."""
    own = 1 if role == "leader" else 2

    def stage(x: Any, u_leader: Any, u_follower: Any, t: int) -> Any:
        import casadi as ca  # lazily: `import stackopt` never imports casadi

        u = (x, u_leader, u_follower)[own]
        value = ca.bilin(cost.Q, x, x) + ca.bilin(cost.R, u, u)
        if cost.is_plain:
            return value
        return value + 2 * (ca.bilin(cost.S, x, u) + ca.dot(cost.q, x) + ca.dot(cost.r, u))

    return stage


def _quadratic_terminal(cost: QuadraticCost) -> TerminalCost:
    def terminal(x: Any) -> Any:
        import casadi as ca

        value = ca.bilin(cost.Q_terminal, x, x)
        return value if cost.is_plain else value + 2 * ca.dot(cost.q_terminal, x)

    return terminal


@dataclass(frozen=True, eq=False)
class PlayerModel:
    r"""One player's cost and constraints (a true player or a belief about the follower).

    .. math::

        J = \phi(x_T) + \sum_{t=0}^{T-1} \ell_t(x_t, u^L_t, u^F_t)

    subject to, at every stage :math:`t = 0, \dots, T-1` and with :math:`u_t`
    the player's OWN control,

    .. math::

        \underline u \le u_t \le \overline u, \quad
        C_x x_t + C_u u_t \le d \ (= d), \quad g(x_t, u_t, t) \le 0, \quad h(x_t, u_t, t) = 0.

    Parameters
    ----------
    stage_cost : callable
        ``stage_cost(x, u_leader, u_follower, t)``: a scalar CasADi
        expression of the symbols ``x`` (n,), ``u_leader`` (m_L,),
        ``u_follower`` (m_F,); ``t`` is the absolute stage index (an int,
        ``ConvexGame.time_offset`` included) for time-varying costs.
        A follower's stage cost must be convex in (x, u_follower).
    terminal_cost : callable
        ``terminal_cost(x_T)``, a scalar CasADi expression.
    u_lower, u_upper : array_like or callable, optional
        Bounds on the player's own control; ``-inf`` / ``+inf`` entries mean
        no bound.  A vector (m_own,) holds at every stage; a (T, m_own) array
        (row t for the absolute stage t) or a function ``t -> (m_own,)`` gives
        one bound per stage.
    linear_constraints : sequence of LinearConstraint
        Affine stage constraints.
    inequalities : callable, optional
        ``g(x, u_own, t)`` returning a vector; the constraint is ``g <= 0``,
        and ``g`` must be convex (for a follower).
    equalities : callable, optional
        ``h(x, u_own, t)`` returning a vector; the constraint is ``h == 0``.
        A follower's ``h`` must be affine in its own controls for the fixed
        initial state and leader plan (checked by the casadi backend): it may
        be nonlinear in the leader's control and in the states the follower
        cannot move.
    joint_inequalities, joint_equalities : callable, optional
        ``g(x, u_leader, u_follower, t)``: stage constraints that see BOTH
        controls of stage ``t`` (``<= 0`` and ``== 0``).  A leader's may
        involve the follower's response at the same stage (they are imposed
        on the play the leader anticipates and checked on the realized one);
        a follower's are parametrized by the leader's control, with the same
        convexity (inequalities) and affinity (equalities) requirement in the
        follower's own controls as ``inequalities`` and ``equalities``.
    quadratic : QuadraticCost, optional
        Set when the cost is EXACTLY :math:`x^\top Q x + u^\top R u` of the own
        control (terminal :math:`x^\top Q_T x`).  Backends then use its matrices
        directly (and as re-solve parameters of a belief).  Build such a model
        with :meth:`from_quadratic`.
    role : {"leader", "follower"}, optional
        Whose control is "own" in ``quadratic``; set by :meth:`from_quadratic`
        and checked when the model is attached to a game.  ``None`` for a
        general model (its functions receive both controls anyway).

    Notes
    -----
    Every constraint is a stage constraint, imposed at :math:`t = 0, \dots, T-1`
    only (``inequalities`` and ``equalities`` are called with ``x_t`` for those
    stages, never with :math:`x_T`): there is no terminal state constraint, and
    :math:`x_T` enters only ``terminal_cost``.

    Entries are converted and checked for finiteness at construction; the
    shape checks run when the model is attached to a game (:class:`ConvexGame`
    for ``leader``/``follower``, ``check_belief`` for a belief), so that the
    messages name the role.  Whether a cost really returns a scalar is checked
    when a backend first builds its problem.
    """

    stage_cost: StageCost
    terminal_cost: TerminalCost
    u_lower: FloatArray | None = None
    u_upper: FloatArray | None = None
    linear_constraints: tuple[LinearConstraint, ...] = ()
    inequalities: ConstraintFunction | None = None
    equalities: ConstraintFunction | None = None
    quadratic: QuadraticCost | None = None
    role: str | None = None
    joint_inequalities: JointConstraintFunction | None = None
    joint_equalities: JointConstraintFunction | None = None

    def __post_init__(self) -> None:
        if self.role is not None and (not isinstance(self.role, str) or self.role not in ROLES):
            raise GameError(f"PlayerModel.role must be one of {ROLES} or None, got {self.role!r}")
        # A model built for a role (from_quadratic) names it; a general one, the class.
        who = f"{self.role}." if self.role else "PlayerModel."
        for attr in ("stage_cost", "terminal_cost"):
            if not callable(getattr(self, attr)):
                kind = type(getattr(self, attr)).__name__
                raise GameError(f"{who}{attr} must be callable, got {kind}")
        for attr in ("inequalities", "equalities", "joint_inequalities", "joint_equalities"):
            fn = getattr(self, attr)
            if fn is not None and not callable(fn):
                raise GameError(f"{who}{attr} must be callable or None, got {type(fn).__name__}")
        lo = _bound_vector(self.u_lower, f"{who}u_lower", -1.0)
        hi = _bound_vector(self.u_upper, f"{who}u_upper", +1.0)
        object.__setattr__(self, "u_lower", lo)
        object.__setattr__(self, "u_upper", hi)
        if isinstance(lo, np.ndarray) and isinstance(hi, np.ndarray) and lo.ndim == 1 \
                and lo.shape == hi.shape and np.any(lo > hi):
            i = int(np.argmax(lo > hi))
            raise GameError(f"{who}u_lower[{i}] = {lo[i]:g} > u_upper[{i}] = {hi[i]:g}: "
                            "the bounds admit no control")
        cons = self.linear_constraints
        if isinstance(cons, LinearConstraint):
            cons = (cons,)
        try:
            cons = tuple(cons)
        except TypeError:
            raise GameError(f"{who}linear_constraints must be a sequence of LinearConstraint, "
                            f"got {type(cons).__name__}") from None
        for k, con in enumerate(cons):
            if not isinstance(con, LinearConstraint):
                raise GameError(f"{who}linear_constraints[{k}] must be a LinearConstraint, got "
                                f"{type(con).__name__}")
        object.__setattr__(self, "linear_constraints", cons)
        if self.quadratic is not None and not isinstance(self.quadratic, QuadraticCost):
            raise GameError(f"{who}quadratic must be a QuadraticCost, got "
                            f"{type(self.quadratic).__name__}")
        if self.quadratic is not None and self.role is None:
            raise GameError("a model with `quadratic` needs role='leader' or 'follower' "
                            "(whose control the cost holds); use PlayerModel.from_quadratic")

    @classmethod
    def from_quadratic(cls, cost: QuadraticCost, role: str, **constraints: Any) -> PlayerModel:
        r"""The model of the quadratic cost :math:`x^\top Q x + u^\top R u`, own control only.

        Parameters
        ----------
        cost : QuadraticCost
        role : {"leader", "follower"}
            Whose control ``u`` is.
        **constraints
            ``u_lower``, ``u_upper``, ``linear_constraints``, ``inequalities``,
            ``equalities`` (see the class).
        """
        if not isinstance(cost, QuadraticCost):
            raise GameError(f"cost must be a QuadraticCost, got {type(cost).__name__}")
        if not isinstance(role, str) or role not in ROLES:
            raise GameError(f"role must be one of {ROLES}, got {role!r}")
        return cls(stage_cost=_quadratic_stage(cost, role),
                   terminal_cost=_quadratic_terminal(cost), quadratic=cost, role=role,
                   **_constraint_args(constraints, role))

    def with_quadratic(self, cost: QuadraticCost) -> PlayerModel:
        """The same constraints with another quadratic cost (e.g. a belief about the follower)."""
        if self.role is None:
            raise GameError("with_quadratic needs a model with a role (from_quadratic)")
        return PlayerModel.from_quadratic(cost, self.role, **self.constraint_kwargs())

    def with_constraints(self, **constraints: Any) -> PlayerModel:
        """The same cost with other constraints (keyword arguments as in the class)."""
        return replace(self, **_constraint_args(constraints, self.role or "PlayerModel"))

    def constraint_kwargs(self) -> dict[str, Any]:
        """The constraint fields, as keyword arguments for the constructor."""
        return {"u_lower": self.u_lower, "u_upper": self.u_upper,
                "linear_constraints": self.linear_constraints,
                "inequalities": self.inequalities, "equalities": self.equalities,
                "joint_inequalities": self.joint_inequalities,
                "joint_equalities": self.joint_equalities}

    # -- structure -----------------------------------------------------------

    def lower(self, m: int) -> FloatArray:
        """The lower bound as a length-``m`` vector (``-inf`` where unbounded).

        Per-stage bounds have no single vector: use :meth:`bounds_over`.
        """
        if self.bounds_vary:
            raise GameError("the bounds are given per stage: use bounds_over(m, T, offset)")
        return np.full(m, -np.inf) if self.u_lower is None else self.u_lower

    def upper(self, m: int) -> FloatArray:
        """The upper bound as a length-``m`` vector (``+inf`` where unbounded)."""
        if self.bounds_vary:
            raise GameError("the bounds are given per stage: use bounds_over(m, T, offset)")
        return np.full(m, np.inf) if self.u_upper is None else self.u_upper

    def bounds_over(self, m: int, T: int, offset: int = 0) -> tuple[FloatArray, FloatArray]:
        """Lower and upper bounds of the stages ``offset..offset+T-1``, each (T, m)."""
        who = f"{self.role}." if self.role else ""
        out = []
        for attr, sign in (("u_lower", -1.0), ("u_upper", 1.0)):
            value = getattr(self, attr)
            if value is None:
                out.append(np.full((T, m), sign * np.inf))
                continue
            arr = _per_stage(value, f"{who}{attr}", m, T, offset)
            _check_bound_entries(arr, f"{who}{attr}", sign)
            out.append(arr)
        lo, hi = out
        if np.any(lo > hi):
            t, i = (int(v) for v in np.argwhere(lo > hi)[0])
            raise GameError(f"{who}u_lower > u_upper at stage t={t + offset}, entry {i}: the "
                            "bounds admit no control")
        return lo, hi

    @property
    def bounds_vary(self) -> bool:
        """Whether a bound is given per stage (a (T, m) array or a function of t)."""
        return any(callable(b) or np.ndim(b) == 2 for b in (self.u_lower, self.u_upper)
                   if b is not None)

    @property
    def stage_varying(self) -> bool:
        """Whether a bound or a row's right-hand side is given per stage."""
        return self.bounds_vary or any(c.stage_varying for c in self.linear_constraints)

    @property
    def has_bounds(self) -> bool:
        """Whether some control bound is finite (a function of t counts as one)."""
        return any(b is not None and (callable(b) or bool(np.any(np.isfinite(b))))
                   for b in (self.u_lower, self.u_upper))

    @property
    def has_inequalities(self) -> bool:
        """Whether the model has any inequality (finite bound, inequality row, callable ``g``)."""
        return (self.has_bounds or self.inequalities is not None
                or self.joint_inequalities is not None
                or any(not c.equality for c in self.linear_constraints))

    @property
    def has_equalities(self) -> bool:
        """Whether the model has any equality constraint."""
        return (self.equalities is not None or self.joint_equalities is not None
                or any(c.equality for c in self.linear_constraints))

    @property
    def has_constraints(self) -> bool:
        """Whether the model has any constraint at all."""
        return self.has_inequalities or self.has_equalities

    @property
    def is_quadratic(self) -> bool:
        """Whether the cost is exactly the quadratic ``self.quadratic``."""
        return self.quadratic is not None

    @property
    def has_only_linear_constraints(self) -> bool:
        """Whether every constraint is a bound or a :class:`LinearConstraint` (no callables)."""
        return all(fn is None for fn in (self.inequalities, self.equalities,
                                         self.joint_inequalities, self.joint_equalities))

    def validate(self, name: str, n: int, m: int, role: str | None = None) -> None:
        """Check shapes against the game (state ``n``, own control ``m``) and the role.

        Raises
        ------
        GameError
            Naming ``name.<field>`` and the fault.
        """
        if role is not None and self.role is not None and self.role != role:
            raise GameError(f"{name} was built for the {self.role}'s control "
                            f"(role={self.role!r}) but is used as the {role}")
        for attr in ("u_lower", "u_upper"):
            b = getattr(self, attr)
            if b is None or callable(b):
                continue
            if b.ndim == 1 and b.shape != (m,):
                raise GameError(f"{name}.{attr} has {b.size} entries, expected {m}")
            if b.ndim == 2 and b.shape[1] != m:
                raise GameError(f"{name}.{attr} has shape {b.shape}, expected (T, {m}) (one "
                                f"row per stage)")
            check_magnitude(b, f"{name}.{attr}")
        for k, con in enumerate(self.linear_constraints):
            con.validate(f"{name}.linear_constraints[{k}]", n, m)
        if self.quadratic is not None:
            self.quadratic.validate(f"{name}.quadratic", n, m)

    def check_stages(self, name: str, m: int, T: int, offset: int = 0) -> None:
        """Check per-stage bounds and rows cover the stages ``offset..offset+T-1``."""
        if self.stage_varying:
            try:
                self.bounds_over(m, T, offset)
                for con in self.linear_constraints:
                    con.rhs_over(T, offset)
            except GameError as exc:
                raise GameError(f"{name}: {exc}") from None

    # -- numeric costs ---------------------------------------------------------

    def stage_value(self, x: FloatArray, u_leader: FloatArray, u_follower: FloatArray,
                    t: int) -> float:
        r"""Numeric stage cost :math:`\ell_t` at one stage (``t`` absolute)."""
        if self.quadratic is not None:
            u = u_leader if self.role == "leader" else u_follower
            c = self.quadratic
            value = float(x @ c.Q @ x + u @ c.R @ u)
            return value if c.is_plain else value + 2.0 * float(x @ c.S @ u + c.q @ x + c.r @ u)
        import casadi as ca  # a general model is written in CasADi

        value = self.stage_cost(ca.DM(x), ca.DM(u_leader), ca.DM(u_follower), t)
        return _as_float(value, "stage_cost")

    def terminal_value(self, x: FloatArray) -> float:
        r"""Numeric terminal cost :math:`\phi(x_T)`."""
        if self.quadratic is not None:
            c = self.quadratic
            return float(x @ c.Q_terminal @ x) + (0.0 if c.is_plain
                                                  else 2.0 * float(c.q_terminal @ x))
        import casadi as ca

        return _as_float(self.terminal_cost(ca.DM(x)), "terminal_cost")

    def segment(self, x: ArrayLike, u_leader: ArrayLike, u_follower: ArrayLike,
                start: int = 0, stop: int | None = None, time_offset: int = 0) -> float:
        r"""Segment cost :math:`J_{a:b}`: stages ``start..stop-1``, terminal iff ``stop == T``.

        Parameters
        ----------
        x : array_like, shape (T+1, n)
        u_leader, u_follower : array_like, shape (T, m_L) and (T, m_F)
        start, stop : int
            ``0 <= start <= stop <= T``; ``stop`` defaults to T.
        time_offset : int
            Added to the stage index passed to ``stage_cost``.
        """
        xa = np.asarray(x, dtype=float)
        T = xa.shape[0] - 1
        uL = np.asarray(u_leader, dtype=float).reshape(T, -1)
        uF = np.asarray(u_follower, dtype=float).reshape(T, -1)
        stop = T if stop is None else stop
        if not 0 <= start <= stop <= T:
            raise GameError(f"segment bounds must satisfy 0 <= start <= stop <= {T}, got "
                            f"start={start}, stop={stop}")
        if self.quadratic is not None:
            own = uL if self.role == "leader" else uF
            return self.quadratic.segment(xa, own, start, stop)
        total = sum(self.stage_value(xa[t], uL[t], uF[t], t + time_offset)
                    for t in range(start, stop))
        if stop == T:
            total += self.terminal_value(xa[T])
        return float(total)

    def violation(self, x: FloatArray, u_own: FloatArray, time_offset: int = 0, *,
                  u_leader: FloatArray | None = None,
                  u_follower: FloatArray | None = None) -> float:
        """Largest constraint violation over the stages (0 when feasible).

        Parameters
        ----------
        x : ndarray, shape (T+1, n) (or (T, n))
            States; stage ``t`` uses ``x[t]``.
        u_own : ndarray, shape (T, m)
            The player's own controls.
        time_offset : int
            Added to the stage index passed to the constraint functions.
        u_leader, u_follower : ndarray, optional
            Both players' controls, needed by ``joint_inequalities`` and
            ``joint_equalities`` (a GameError when those exist and these are missing).
        """
        T, m = u_own.shape
        lo, hi = self.bounds_over(m, T, time_offset)
        worst = max(float(np.max(lo - u_own, initial=0.0)),
                    float(np.max(u_own - hi, initial=0.0)))
        for con in self.linear_constraints:
            r = con.residual(x, u_own, time_offset)
            worst = max(worst, float(np.max(np.abs(r) if con.equality else r, initial=0.0)))
        joint = self.joint_inequalities is not None or self.joint_equalities is not None
        if self.inequalities is None and self.equalities is None and not joint:
            return worst
        if joint and (u_leader is None or u_follower is None):
            raise GameError("the violation of joint constraints needs u_leader and u_follower")
        import casadi as ca  # callables are written in CasADi

        def worst_of(fn: Any, args: tuple[Any, ...], equality: bool) -> float:
            v = np.asarray(ca.DM(fn(*args)), dtype=float).ravel()
            return float(np.max(np.abs(v) if equality else v, initial=0.0))

        for t in range(T):
            args = (ca.DM(x[t]), ca.DM(u_own[t]), t + time_offset)
            if self.inequalities is not None:
                worst = max(worst, worst_of(self.inequalities, args, False))
            if self.equalities is not None:
                worst = max(worst, worst_of(self.equalities, args, True))
            if joint:
                assert u_leader is not None and u_follower is not None
                both = (ca.DM(x[t]), ca.DM(u_leader[t]), ca.DM(u_follower[t]), t + time_offset)
                if self.joint_inequalities is not None:
                    worst = max(worst, worst_of(self.joint_inequalities, both, False))
                if self.joint_equalities is not None:
                    worst = max(worst, worst_of(self.joint_equalities, both, True))
        return worst


def _as_float(value: Any, what: str) -> float:
    arr = np.asarray(value, dtype=float)
    if arr.size != 1:
        raise GameError(f"{what} must return a scalar, got shape {arr.shape}")
    return float(arr.reshape(()))


def _dynamics_matrix(value: ArrayLike, name: str, rows: int | None, horizon: int,
                     column: bool) -> FloatArray:
    """A (r, c) or (T, r, c) matrix, finite, at most ``MAX_ENTRY``, with ``rows`` rows if given."""
    arr = as_array(value, name)
    if arr.ndim == 3:
        if arr.shape[0] != horizon:
            raise GameError(f"{name} is time-varying with {arr.shape[0]} matrices, expected "
                            f"one per step (horizon T = {horizon})")
        if arr.size == 0:
            raise GameError(f"{name} is empty")
        if not np.all(np.isfinite(arr)):
            t = int(np.argmax(~np.all(np.isfinite(arr), axis=(1, 2))))
            raise GameError(f"{name}[{t}] has non-finite entries (NaN or inf)")
    elif arr.ndim <= 2:
        arr = as_matrix(arr, name, column=column)
    else:
        raise GameError(f"{name} must be a matrix or a (T, rows, cols) stack, got "
                        f"{arr.ndim} dimensions")
    if rows is not None and arr.shape[-2] != rows:
        raise GameError(f"{name} has {arr.shape[-2]} rows, expected n = {rows} (rows of A)")
    return _frozen(check_magnitude(arr, name))


class GameMethods(Followers):
    """What every game made of :class:`PlayerModel` players shares (ConvexGame, NonlinearGame).

    Needs the attributes ``leader``, ``follower``, ``n``, ``m_follower`` and
    ``time_offset`` of a frozen dataclass.
    """

    leader: PlayerModel
    follower: PlayerModel
    time_offset: int

    if TYPE_CHECKING:  # fields or properties of the games
        @property
        def n(self) -> int: ...

        @property
        def m_follower(self) -> int: ...

        @property
        def m_followers(self) -> tuple[int, ...]: ...

    def with_follower(self, follower: PlayerModel) -> Any:
        """The same game with another follower model (e.g. a belief taken as truth)."""
        return replace(self, follower=follower)  # type: ignore[type-var]

    def with_leader(self, leader: PlayerModel) -> Any:
        """The same game with another leader model."""
        return replace(self, leader=leader)  # type: ignore[type-var]

    def check_belief(self, belief: PlayerModel | None, name: str = "belief") -> PlayerModel:
        """Return ``belief`` (default: the true follower) after checking it fits the game.

        Two-player games only; with a sequence of followers use ``check_beliefs``.
        """
        require_single_follower(self, "check_belief (use check_beliefs)")
        if belief is None:
            return self.follower
        if not isinstance(belief, PlayerModel):
            hint = ""
            if isinstance(belief, QuadraticCost):
                hint = ("; wrap it: game.follower.with_quadratic(cost) keeps the follower's "
                        "constraints, PlayerModel.from_quadratic(cost, 'follower') drops them")
            raise GameError(f"{name} must be a PlayerModel, got {type(belief).__name__}{hint}")
        belief.validate(name, self.n, self.m_follower, "follower")
        return belief

    def check_beliefs(self, belief: Any) -> tuple[PlayerModel, ...]:
        """The followers' models the leader plans against, one per follower, checked.

        Parameters
        ----------
        belief : sequence of (PlayerModel or None), or None
            One entry per follower, None standing for that TRUE follower;
            None altogether: every follower's truth.  For the two-player game
            a single PlayerModel (or None) is accepted too.

        Raises
        ------
        GameError
            If ``belief`` is not a sequence of k entries, or an entry does not
            fit its follower; the message names ``belief[j]``.
        """
        return per_follower(self, belief,
                            lambda b, name, m: _checked_model(b, name, self.n, m))

    def check_x0(self, x0: ArrayLike) -> FloatArray:
        """Return ``x0`` as a finite vector of length n, or raise naming ``x0``."""
        return as_vector(x0, "x0", self.n)

    def _stacked(self, u_follower: Any) -> Any:
        """The followers' controls as one (T, sum m_j) array (a list is stacked)."""
        if isinstance(u_follower, (list, tuple)):
            return np.hstack([np.asarray(u, dtype=float) for u in u_follower])
        return u_follower

    def leader_cost(self, x: ArrayLike, u_leader: ArrayLike, u_follower: ArrayLike,
                    start: int = 0, stop: int | None = None) -> float:
        """Leader segment cost :math:`J^L_{start:stop}` (terminal term iff ``stop == T``).

        With several followers ``u_follower`` is a list (one array per
        follower) or their stacked controls; the leader's functions receive
        the stacked controls, shape (sum m_j,) per stage.
        """
        return self.leader.segment(x, u_leader, self._stacked(u_follower), start, stop,
                                   self.time_offset)

    def follower_cost(self, x: ArrayLike, u_leader: ArrayLike, u_follower: ArrayLike,
                      start: int = 0, stop: int | None = None) -> float:
        """TRUE follower segment cost :math:`J^F_{start:stop}`.

        With several followers: a list, follower j's cost :math:`J^j_{start:stop}`
        on its own controls (``u_follower`` a list, one array per follower, or
        their stacked controls).
        """
        if not self.has_follower_sequence:
            return self.follower.segment(x, u_leader, u_follower, start, stop,
                                         self.time_offset)
        stacked = np.asarray(self._stacked(u_follower), dtype=float)
        cuts = np.cumsum(self.m_followers)[:-1]
        return [model.segment(x, u_leader, u, start, stop,  # type: ignore[return-value]
                              self.time_offset)
                for model, u in zip(self.followers, np.split(stacked, cuts, axis=-1))]


@dataclass(frozen=True, eq=False)
class ConvexGame(GameMethods):
    r"""A two-player open-loop Stackelberg game with linear dynamics and convex players.

    .. math::

        x_{t+1} = A_t x_t + B^L_t u^L_t + B^F_t u^F_t, \qquad t = 0, \dots, T-1,

    with costs and constraints of the two :class:`PlayerModel`.  The stage
    index passed to the players' functions is ``t + time_offset`` (so that
    :meth:`remaining` keeps time-varying costs aligned).  Constraints hold at
    the stages :math:`t = 0, \dots, T-1`; the terminal state :math:`x_T` is
    unconstrained (it enters only the terminal costs).

    Parameters
    ----------
    A : array_like, shape (n, n) or (T, n, n)
        State matrix, time-invariant or one per step.
    B_leader, B_follower : array_like, shape (n, m) or (T, n, m)
        Input matrices (a 1-D sequence is a column).  With a sequence of
        followers ``B_follower`` is a sequence too: one input matrix
        :math:`B^j` (n, m_j) or (T, n, m_j) per follower, in the order of
        ``follower``.
    leader : PlayerModel
        The leader.
    follower : PlayerModel, or a sequence of k of them
        The follower's TRUE model: it always plays its best response with it.
        A list or tuple makes a game with ``len(follower)`` followers in Nash
        among themselves (over whole control sequences, each given the
        others' controls, as for :class:`~stackopt.LQGame`); stored as a
        tuple, read through :attr:`followers`, :attr:`B_followers`,
        :attr:`m_followers`.  Each follower's functions receive its OWN
        controls as ``u_follower``.  A single model (not a sequence) is the
        two-player game, unchanged.
    horizon : int
        :math:`T \ge 1`.
    time_offset : int
        Absolute index of stage 0 (default 0).

    Raises
    ------
    GameError
        On any malformed argument, naming it and the fault.

    See Also
    --------
    ConvexGame.from_lq : the exact conversion of an :class:`~stackopt.LQGame`.
    """

    A: FloatArray
    B_leader: FloatArray
    B_follower: FloatArray
    leader: PlayerModel
    follower: PlayerModel
    horizon: int
    time_offset: int = 0

    def __post_init__(self) -> None:
        T = check_int(self.horizon, "horizon", 1)
        object.__setattr__(self, "horizon", T)
        object.__setattr__(self, "time_offset", check_int(self.time_offset, "time_offset", 0))
        A = _dynamics_matrix(self.A, "A", None, T, column=False)
        if A.shape[-1] != A.shape[-2]:
            raise GameError(f"A must be square, got shape {A.shape}")
        object.__setattr__(self, "A", A)
        n = A.shape[-1]
        object.__setattr__(self, "B_leader",
                           _dynamics_matrix(self.B_leader, "B_leader", n, T, column=True))
        k = self._record_followers()
        if k:
            # The annotations keep the two-player types (as LQGame): code for k
            # followers reads the tuples through `followers` / `B_followers`.
            if not isinstance(self.B_follower, (list, tuple)) or len(self.B_follower) != k:
                raise GameError(f"B_follower must be a sequence of {k} input matrices (one "
                                f"per follower, as follower is a sequence), got "
                                f"{type(self.B_follower).__name__}"
                                + (f" of {len(self.B_follower)}"
                                   if isinstance(self.B_follower, (list, tuple)) else ""))
            object.__setattr__(self, "B_follower", tuple(
                _dynamics_matrix(B, f"B_follower[{j}]", n, T, column=True)
                for j, B in enumerate(self.B_follower)))
        else:
            object.__setattr__(self, "B_follower",
                               _dynamics_matrix(self.B_follower, "B_follower", n, T,
                                                column=True))
        roles = [("leader", self.leader, self.m_leader, "leader")]
        roles += [(self._follower_name(j), model, m, "follower")
                  for j, (model, m) in enumerate(zip(self.followers, self.m_followers))]
        for name, model, m, role in roles:
            if not isinstance(model, PlayerModel):
                raise GameError(f"{name} must be a PlayerModel, got {type(model).__name__}")
            model.validate(name, self.n, m, role)
            model.check_stages(name, m, T, self.time_offset)

    # -- sizes and matrices ----------------------------------------------------

    @property
    def n(self) -> int:
        """State dimension."""
        return int(self.A.shape[-1])

    @property
    def m_leader(self) -> int:
        """Leader control dimension."""
        return int(self.B_leader.shape[-1])

    @property
    def m_follower(self) -> int:
        """Follower control dimension (of the only follower).

        Raises
        ------
        GameError
            For a game with several followers (use :attr:`m_followers`).
        """
        if self.n_followers > 1:
            raise GameError(f"m_follower is ambiguous in a game with {self.n_followers} "
                            "followers: use m_followers (one entry per follower)")
        return int(self.B_followers[0].shape[-1])

    @property
    def B_followers(self) -> tuple[FloatArray, ...]:
        """The followers' input matrices :math:`B^j` ((n, m_j) or (T, n, m_j)), one each."""
        if self.has_follower_sequence:
            return tuple(self.B_follower)
        return (self.B_follower,)

    @property
    def m_followers(self) -> tuple[int, ...]:
        """The followers' control dimensions :math:`m_j`."""
        return tuple(int(B.shape[-1]) for B in self.B_followers)

    def single_follower(self) -> ConvexGame:
        """The two-player game of a one-element follower sequence (same numbers).

        Raises
        ------
        GameError
            If the game has more than one follower.
        """
        if self.n_followers != 1:
            raise GameError(f"this game has {self.n_followers} followers, not one")
        if not self.has_follower_sequence:
            return self
        return replace(self, B_follower=self.B_followers[0], follower=self.followers[0])

    @property
    def time_varying(self) -> bool:
        """Whether some dynamics matrix is given per step."""
        return any(M.ndim == 3 for M in (self.A, self.B_leader, *self.B_followers))

    def A_at(self, t: int) -> FloatArray:
        """:math:`A_t` (local stage index ``t = 0..T-1``)."""
        return self.A[t] if self.A.ndim == 3 else self.A

    def B_leader_at(self, t: int) -> FloatArray:
        """:math:`B^L_t`."""
        return self.B_leader[t] if self.B_leader.ndim == 3 else self.B_leader

    def B_follower_at(self, t: int) -> FloatArray:
        r""":math:`B^F_t`; with k followers :math:`[B^1_t, \dots, B^k_t]` (stacked controls)."""
        Bs = [B[t] if B.ndim == 3 else B for B in self.B_followers]
        return Bs[0] if len(Bs) == 1 else np.hstack(Bs)

    # -- derived games -----------------------------------------------------------

    def remaining(self, start: int) -> ConvexGame:
        """The game on the remaining horizon ``[start, T]`` (re-planning at ``start``)."""
        start = check_start(start, self.horizon)

        def tail(M: FloatArray) -> FloatArray:
            return M[start:] if M.ndim == 3 else M

        B_follower: Any = ([tail(B) for B in self.B_followers] if self.has_follower_sequence
                           else tail(self.B_follower))
        return ConvexGame(tail(self.A), tail(self.B_leader), B_follower, self.leader,
                          self.follower, self.horizon - start, self.time_offset + start)

    # -- numeric costs and trajectories ------------------------------------------

    def rollout(self, x0: ArrayLike, u_leader: ArrayLike, u_follower: ArrayLike) -> FloatArray:
        """States of the dynamics from ``x0`` under both plans, shape (T+1, n).

        With several followers ``u_follower`` stacks their controls, (T, sum m_j).
        """
        T = self.horizon
        uL = np.asarray(u_leader, dtype=float).reshape(T, self.m_leader)
        uF = np.asarray(u_follower, dtype=float).reshape(T, sum(self.m_followers))
        x = np.empty((T + 1, self.n))
        x[0] = self.check_x0(x0)
        for t in range(T):
            x[t + 1] = (self.A_at(t) @ x[t] + self.B_leader_at(t) @ uL[t]
                        + self.B_follower_at(t) @ uF[t])
        return x

    def dynamics_residual(self, x: FloatArray, u_leader: FloatArray,
                          u_follower: FloatArray) -> float:
        """Max-abs residual of :math:`x_{t+1} - A_t x_t - B^L_t u^L_t - B^F_t u^F_t`."""
        worst = 0.0
        for t in range(self.horizon):
            r = (x[t + 1] - self.A_at(t) @ x[t] - self.B_leader_at(t) @ u_leader[t]
                 - self.B_follower_at(t) @ u_follower[t])
            worst = max(worst, float(np.max(np.abs(r))))
        return worst


    # -- conversions -----------------------------------------------------------------

    @classmethod
    def from_lq(cls, game: LQGame, *, leader: dict[str, Any] | None = None,
                follower: dict[str, Any] | None = None) -> ConvexGame:
        """The exact :class:`ConvexGame` of an :class:`~stackopt.LQGame`, optionally constrained.

        Parameters
        ----------
        game : LQGame
        leader, follower : dict, optional
            Constraint keyword arguments for each player (``u_lower``,
            ``u_upper``, ``linear_constraints``, ``inequalities``, ``equalities``).

        Examples
        --------
        >>> import stackopt as so
        >>> from stackopt.games.convex import ConvexGame
        >>> lq = so.LQGame(A=1.7, B_leader=1.4, B_follower=0.5, leader=so.QuadraticCost(16, 17),
        ...                follower=so.QuadraticCost(7, 19), horizon=5)
        >>> game = ConvexGame.from_lq(lq, follower=dict(u_lower=[-1.0], u_upper=[1.0]))
        >>> game.follower.has_inequalities, game.leader.is_quadratic
        (True, True)
        """
        if not isinstance(game, LQGame):
            raise GameError(f"game must be an LQGame, got {type(game).__name__}")
        lead = PlayerModel.from_quadratic(game.leader, "leader",
                                          **_constraint_args(leader, "leader"))
        if not game.has_follower_sequence:
            return cls(game.A, game.B_leader, game.B_follower, lead,
                       PlayerModel.from_quadratic(game.follower, "follower",
                                                  **_constraint_args(follower, "follower")),
                       game.horizon)
        # k followers: ``follower`` is None or a sequence with one dict (or None) each
        k = game.n_followers
        if follower is not None and (not isinstance(follower, (list, tuple))
                                     or len(follower) != k):
            raise GameError(f"follower must be a sequence of {k} constraint dicts (or None), "
                            f"one per follower, got {follower!r}")
        per = follower if follower is not None else [None] * k
        # sequences where the annotations say one follower (see __post_init__)
        Bs: Any = list(game.B_followers)
        models: Any = [PlayerModel.from_quadratic(c, "follower",
                                                  **_constraint_args(d, f"follower[{j}]"))
                       for j, (c, d) in enumerate(zip(game.followers, per))]
        return cls(game.A, game.B_leader, Bs, lead, models, game.horizon)

    @property
    def is_lq(self) -> bool:
        """Whether the game is an unconstrained time-invariant LQ game (see :meth:`to_lq`)."""
        return (not self.time_varying
                and all(p.quadratic is not None and not p.has_constraints
                        for p in (self.leader, *self.followers)))

    def to_lq(self) -> LQGame:
        """The equivalent :class:`~stackopt.LQGame`; raises unless :attr:`is_lq`."""
        if not self.is_lq:
            raise GameError("to_lq needs time-invariant dynamics and unconstrained quadratic "
                            "players (PlayerModel.from_quadratic without constraints)")
        assert self.leader.quadratic is not None
        if self.has_follower_sequence:
            Bs: Any = list(self.B_followers)
            costs: Any = [f.quadratic for f in self.followers]
            return LQGame(self.A, self.B_leader, Bs, self.leader.quadratic, costs, self.horizon)
        assert self.follower.quadratic is not None
        return LQGame(self.A, self.B_leader, self.B_follower, self.leader.quadratic,
                      self.follower.quadratic, self.horizon)


def _checked_model(model: Any, name: str, n: int, m: int) -> PlayerModel:
    """``model`` as a follower model of n states and m controls, or a GameError naming it."""
    if not isinstance(model, PlayerModel):
        raise GameError(f"{name} must be a PlayerModel or None, got {type(model).__name__}")
    model.validate(name, n, m, "follower")
    return model


LQGame.convex_type = ConvexGame


def as_convex(game: LQGame | ConvexGame, belief: Any = None,
              name: str = "belief") -> tuple[ConvexGame, PlayerModel]:
    """A :class:`ConvexGame` and a checked belief model from either kind of game.

    An :class:`~stackopt.LQGame` belief (a :class:`~stackopt.QuadraticCost`)
    becomes an unconstrained quadratic follower model.
    """
    if isinstance(game, LQGame):
        if belief is not None:
            belief = game.check_belief(belief, name)
            belief = PlayerModel.from_quadratic(belief, "follower")
        game = ConvexGame.from_lq(game)
    if not isinstance(game, ConvexGame):
        raise GameError(f"game must be an LQGame or a ConvexGame, got {type(game).__name__}")
    return game, game.check_belief(belief, name)


__all__ = ["ConvexGame", "LinearConstraint", "PlayerModel", "as_convex"]
