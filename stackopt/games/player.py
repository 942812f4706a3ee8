r"""A player of a general game: :class:`~stackopt.PlayerModel` (its costs and constraints).

A model's stage cost :math:`\ell_t(x_t, u^L_t, u^F_t)` and terminal cost
:math:`\phi(x_T)` are Python functions of CasADi symbols (or the quadratic
weights of a :class:`~stackopt.QuadraticCost`); its constraints are bounds,
:class:`LinearConstraint` rows and general stage functions on its OWN control
(and joint ones seeing both controls of the stage); see
:mod:`stackopt.games.convex` for the game they make.

This module only defines and validates models; it never imports a solver.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..exceptions import GameError
from .cones import ConeFunction, check_cones, cone_violation
from .parametric import Bound, bind, bound_values, check_parameters, with_values
from .quadratic import QuadraticCost
from .validation import as_array, as_matrix, as_vector, check_magnitude, suggest_keywords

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


#: The model's functions and the number of arguments each takes before the parameter dict.
FUNCTIONS = (("stage_cost", 4), ("terminal_cost", 1), ("inequalities", 3), ("equalities", 3),
             ("joint_inequalities", 4), ("joint_equalities", 4))


_CONSTRAINT_ARGS = ("u_lower", "u_upper", "linear_constraints", "inequalities", "equalities",
                    "joint_inequalities", "joint_equalities", "follower_cones")


def constraint_args(constraints: Any, name: str) -> dict[str, Any]:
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


def frozen(arr: FloatArray) -> FloatArray:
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
    return frozen(arr)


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


@suggest_keywords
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
        C_u = frozen(as_matrix(self.C_u, "LinearConstraint.C_u"))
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
                d = frozen(arr)
            else:
                d = frozen(as_vector(d, "LinearConstraint.d", C_u.shape[0]))
        object.__setattr__(self, "d", d)
        if self.C_x is not None:
            C_x = frozen(as_matrix(self.C_x, "LinearConstraint.C_x"))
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


def zero_terminal_cost(x: Any) -> float:
    r"""The terminal cost of a model given none: :math:`\phi(x_T) = 0`."""
    return 0.0


@suggest_keywords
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
    terminal_cost : callable, optional
        ``terminal_cost(x_T)``, a scalar CasADi expression; default
        ``zero_terminal_cost`` (no terminal term, :math:`\phi = 0`).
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
    follower_cones : sequence of callable, optional
        A follower's second-order cones, stage by stage:
        ``fn(x, u_leader, u_follower, t) -> (t_expr, v)`` meaning
        :math:`\|v\|_2 \le t_{expr}` at stage ``t``, with ``t_expr`` a scalar
        and ``v`` a vector, both affine in the follower's own controls and the
        states (checked by the casadi backend; see :mod:`stackopt.games.cones`).
        Solved through their conic optimality conditions (the casadi backend
        only).
    quadratic : QuadraticCost, optional
        Set when the cost is EXACTLY :math:`x^\top Q x + u^\top R u` of the own
        control (terminal :math:`x^\top Q_T x`).  Backends then use its matrices
        directly (and as re-solve parameters of a belief).  Build such a model
        with :meth:`from_quadratic`.
    role : {"leader", "follower"}, optional
        Whose control is "own" in ``quadratic``; set by :meth:`from_quadratic`
        and checked when the model is attached to a game.  ``None`` for a
        general model (its functions receive both controls anyway).
    parameters : dict, optional
        Named numbers or arrays (at most two dimensions) the functions depend
        on: a function that takes one more positional argument than above
        (``stage_cost(x, u_leader, u_follower, t, p)``, ``terminal_cost(x, p)``,
        ``inequalities(x, u, t, p)``, ...) receives them as a dict
        ``p[name]``; the others are called as before
        (:mod:`stackopt.games.parametric`).  They are the model's parameters
        ``"leader.<name>"``, ``"follower.<name>"``, ``"belief.<name>"`` of
        :func:`stackopt.sensitivity`, which calls the functions with CasADi
        symbols in their place.  Change them with :meth:`with_parameters`.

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
    terminal_cost: TerminalCost = field(default_factory=lambda: zero_terminal_cost)
    u_lower: FloatArray | None = None
    u_upper: FloatArray | None = None
    linear_constraints: tuple[LinearConstraint, ...] = ()
    inequalities: ConstraintFunction | None = None
    equalities: ConstraintFunction | None = None
    quadratic: QuadraticCost | None = None
    role: str | None = None
    joint_inequalities: JointConstraintFunction | None = None
    joint_equalities: JointConstraintFunction | None = None
    follower_cones: tuple[ConeFunction, ...] = ()
    parameters: Mapping[str, Any] | None = None

    def __post_init__(self) -> None:
        self._bind_parameters()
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
        object.__setattr__(self, "follower_cones",
                           check_cones(self.follower_cones, f"{who}follower_cones"))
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

    def _bind_parameters(self) -> None:
        """Validate ``parameters`` and pass them to the functions that take them.

        A model rebuilt from another's bound functions without ``parameters``
        (``PlayerModel(stage_cost=model.stage_cost)``) keeps their values.
        """
        who = f"{self.role}." if self.role else "PlayerModel."
        fns = [getattr(self, attr) for attr, _ in FUNCTIONS]
        values = check_parameters(self.parameters, f"{who}parameters")
        if values is None:
            values = bound_values(*fns)
        object.__setattr__(self, "parameters", values)
        takers = []
        for (attr, base), fn in zip(FUNCTIONS, fns):
            if fn is not None and callable(fn):
                fn = bind(fn, base, values, f"{who}{attr}")
                object.__setattr__(self, attr, fn)
                takers.append(isinstance(fn, Bound))
        if values and not any(takers):
            raise GameError(f"{who}parameters are given but no function of the model takes "
                            "them (a last positional argument, the dict of the parameters)")

    def with_parameters(self, **values: Any) -> PlayerModel:
        """The same model with the named parameters set to ``values`` (the others kept).

        Raises
        ------
        GameError
            For a name the model does not have.
        """
        return with_values(self, values, "the model", "it has")

    def bound_to(self, values: Mapping[str, Any]) -> PlayerModel:
        """A copy whose functions receive ``values`` (e.g. CasADi symbols), unchecked.

        For tracing the functions on symbolic parameters: the copy is not
        validated again (its bounds and rows are this model's).
        """
        out = copy.copy(self)
        for attr, base in FUNCTIONS:
            fn = getattr(self, attr)
            if isinstance(fn, Bound):
                object.__setattr__(out, attr, bind(fn, base, values, attr))
        object.__setattr__(out, "parameters", values)
        return out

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
                   **constraint_args(constraints, role))

    def with_quadratic(self, cost: QuadraticCost) -> PlayerModel:
        """The same constraints with another quadratic cost (e.g. a belief about the follower)."""
        if self.role is None:
            raise GameError("with_quadratic needs a model with a role (from_quadratic)")
        return PlayerModel.from_quadratic(cost, self.role, **self.constraint_kwargs())

    def with_constraints(self, **constraints: Any) -> PlayerModel:
        """The same cost with other constraints (keyword arguments as in the class)."""
        return replace(self, **constraint_args(constraints, self.role or "PlayerModel"))

    def constraint_kwargs(self) -> dict[str, Any]:
        """The constraint fields, as keyword arguments for the constructor."""
        return {"u_lower": self.u_lower, "u_upper": self.u_upper,
                "linear_constraints": self.linear_constraints,
                "inequalities": self.inequalities, "equalities": self.equalities,
                "joint_inequalities": self.joint_inequalities,
                "joint_equalities": self.joint_equalities,
                "follower_cones": self.follower_cones}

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
                or self.joint_inequalities is not None or bool(self.follower_cones)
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
        return not self.follower_cones and all(
            fn is None for fn in (self.inequalities, self.equalities,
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
        joint = (self.joint_inequalities is not None or self.joint_equalities is not None
                 or bool(self.follower_cones))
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
                worst = max(worst, self._cone_violation(both))
        return worst

    def _cone_violation(self, args: tuple[Any, ...]) -> float:
        r"""The worst :math:`\max(\|v\|_2 - t, 0)` of ``follower_cones`` at one stage."""
        import casadi as ca

        worst = 0.0
        for fn in self.follower_cones:
            t, v = fn(*args)
            v = ca.vertcat(*v) if isinstance(v, (list, tuple)) else v
            worst = max(worst, cone_violation(float(ca.DM(t)), np.asarray(ca.DM(v))))
        return worst


def _as_float(value: Any, what: str) -> float:
    arr = np.asarray(value, dtype=float)
    if arr.size != 1:
        raise GameError(f"{what} must return a scalar, got shape {arr.shape}")
    return float(arr.reshape(()))


__all__ = ["ROLES", "ConstraintFunction", "JointConstraintFunction", "LinearConstraint",
           "PlayerModel", "StageCost", "TerminalCost", "constraint_args", "frozen"]
