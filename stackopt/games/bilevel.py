r"""Static bilevel problems: the one-stage case of the convex Stackelberg game.

A :class:`Bilevel` problem is

.. math::

    \min_{x, y}\ F(x, y) \quad \text{s.t.}\quad G(x, y) \le 0,\ H(x, y) = 0,\
    \underline x \le x \le \overline x,\quad
    y \in \arg\min_{y'} \{ f(x, y') : g(x, y') \le 0,\ h(x, y') = 0,\
    \underline y \le y' \le \overline y \},

with the leader's decision :math:`x` and the follower's :math:`y`.  The lower
level must be convex in :math:`y` for each :math:`x` (:math:`f`, :math:`g`
convex, :math:`h` affine in :math:`y`; nonlinear in :math:`x` is fine); it
need not be strictly convex (an LP lower level is accepted: its KKT
conditions are still necessary and sufficient, and a non-unique response
follows the optimistic convention: the follower plays, among its optimal
responses, the one the leader planned for).

The leader's functions may take the follower's multipliers as a third
argument, ``F(x, y, duals)`` (pricing problems: the price of a market is
the multiplier of its balance), ``duals`` by the groups of
:data:`~stackopt.games.pricing.DUAL_GROUPS` with the signs of
:class:`~stackopt.games.pricing.Pricing`; non-unique
multipliers follow the optimistic convention too (the leader's problem
ranges over them).  :class:`~stackopt.games.pricing.PricedFunction` carries
such a function in the one-stage game, where a backend binds the multipliers
of its formulation (:meth:`~stackopt.games.pricing.Pricing.bind`), and the
realization checks the reported ones
against the TRUE follower (:mod:`stackopt.pipeline.priced`).

There is no second formulation: :meth:`Bilevel.game <stackopt.Bilevel.game>` is the same problem
as a one-stage :class:`~stackopt.ConvexGame` (a dummy state fixed at 0, the
leader's decision as its stage-0 control, the follower's as its own, the
constraints as joint stage constraints that see both), and every backend
solves that game through its one formulation and the shared play-and-check
pipeline (:mod:`stackopt.pipeline.realize`).  :func:`stackopt.solve` takes a
:class:`Bilevel` without ``x0`` and returns a :class:`BilevelResult`.

This module only defines and validates problems; casadi is imported lazily,
to check the functions on symbols.
"""

from __future__ import annotations

import importlib.util
import inspect
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..exceptions import GameError
from ..result import Outcome, Problem, Result, SolverStats, Status, jsonable, stats_dict
from ..symbolic import call_on_symbols, check_affine, column, cone_pair, scalar
from .cones import check_cones
from .convex import ConvexGame
from .parametric import bind, check_parameters, takes_parameters
from .player import PlayerModel
from .pricing import Duals, PricedFunction, Pricing, stacked
from .validation import as_array, check_int, check_magnitude, run_game_check, suggest_keywords

FloatArray = NDArray[np.float64]

#: ``fn(x, y)`` of CasADi symbols: a scalar (objectives) or a vector / list (constraints).
BilevelFunction = Callable[[Any, Any], Any]

_FUNCTIONS = ("leader_objective", "follower_objective", "leader_constraints",
              "follower_constraints", "leader_equalities", "follower_equalities")

#: Names of the game's pieces as the user wrote them (for messages of the backends).
GAME_NAMES = {
    "follower.stage_cost": "follower_objective", "belief.stage_cost": "follower_objective",
    "leader.stage_cost": "leader_objective",
    "follower.joint_inequalities": "follower_constraints",
    "follower.joint_equalities": "follower_equalities",
    "leader.joint_inequalities": "leader_constraints",
    "leader.joint_equalities": "leader_equalities",
    "initial_guess (u_leader)": "initial_guess (x)",
    "initial_guess (u_follower)": "initial_guess (y)",
    "u_leader": "x", "u_follower": "y", " (stage t=0, row": " (row", " (stage t=0)": "",
    "follower's own controls": "follower's decision y",
    "follower's own control": "follower's decision y",
    "the follower's cost in y": "follower_objective in y",
    "follower.follower_cones": "follower_cones",
}


#: The leader's functions that may take the follower's multipliers as a third argument.
PRICED = ("leader_objective", "leader_constraints", "leader_equalities")

def rename(message: str) -> str:
    """A backend's message on the game of a :class:`Bilevel`, in the problem's own names."""
    for old, new in GAME_NAMES.items():
        message = message.replace(old, new)
    return message


def _bounds(value: Any, name: str, size: int) -> tuple[FloatArray, FloatArray] | None:
    """``(lower, upper)`` as two checked vectors of ``size``, or a GameError naming ``name``."""
    if value is None:
        return None
    if not isinstance(value, (tuple, list)) or len(value) != 2:
        raise GameError(f"{name} must be a (lower, upper) pair of arrays, got "
                        f"{type(value).__name__}"
                        + (f" of length {len(value)}" if isinstance(value, (tuple, list))
                           else ""))
    out = []
    for k, side in enumerate(("lower", "upper")):
        arr = as_array(value[k], f"{name}[{k}] ({side})").reshape(-1)
        if arr.size == 1 and size > 1:
            arr = np.full(size, arr[0])
        if arr.size != size:
            raise GameError(f"{name}[{k}] ({side}) has {arr.size} entries, expected {size}")
        if np.any(np.isnan(arr)):
            raise GameError(f"{name}[{k}] ({side}) has NaN entries")
        bad = np.inf if side == "lower" else -np.inf
        if np.any(arr == bad):
            raise GameError(f"{name}[{k}] ({side}) has {'+' if bad > 0 else '-'}inf entries "
                            f"(an empty range); use {'-' if bad > 0 else '+'}inf for 'no bound'")
        check_magnitude(arr, f"{name}[{k}]")
        arr.flags.writeable = False
        out.append(arr)
    lo, hi = out
    if np.any(lo > hi):
        i = int(np.argmax(lo > hi))
        raise GameError(f"{name}: lower[{i}] = {lo[i]:g} > upper[{i}] = {hi[i]:g}, the bounds "
                        f"admit no point")
    return lo, hi


def _arity(fn: Any, attr: str, parametrized: bool = False) -> int:
    """How many arguments ``fn`` takes: 2 ``(x, y)``, or 3 ``(x, y, duals)`` for a leader's.

    On a side with ``parameters`` (``parametrized``) a third argument is the
    parameter dict (:mod:`stackopt.games.parametric`), and a function of the
    duals is refused: the two do not combine yet.

    Raises
    ------
    GameError
        Naming ``attr`` when ``fn`` cannot be called with 2 (or, a leader's
        function, 3) positional arguments.
    """
    try:
        signature = inspect.signature(fn)
    except (TypeError, ValueError):  # a builtin without a signature: called as (x, y)
        return 2
    if parametrized:
        for count in (2, 3):
            try:
                signature.bind(*range(count))
            except TypeError:
                continue
            return 2  # (x, y) or (x, y, parameters): bound by _bound
        raise GameError(f"{attr} must take (x, y) or (x, y, p), p the dict of its side's "
                        f"parameters (the follower's duals and parameters= do not combine); "
                        f"got a function of signature {signature}")
    allowed = (2, 3) if attr in PRICED else (2,)
    for count in allowed:
        try:
            signature.bind(*range(count))
        except TypeError:
            continue
        return count
    takes = ("(x, y) or (x, y, duals), duals the follower's multipliers" if attr in PRICED
             else "(x, y): the follower's own functions do not take multipliers")
    raise GameError(f"{attr} must take {takes}; got a function of signature {signature}")


@suggest_keywords
@dataclass(frozen=True, eq=False)
class Bilevel:
    r"""A static bilevel problem with a convex lower level (see :mod:`stackopt.games.bilevel`).

    Parameters
    ----------
    n_leader, n_follower : int
        Sizes of the leader's decision :math:`x` and the follower's :math:`y` (>= 1).
    leader_objective, follower_objective : callable
        ``F(x, y)`` and ``f(x, y)``: scalar CasADi expressions of the symbols
        ``x`` (n_leader,) and ``y`` (n_follower,).  ``f`` must be convex in ``y``.
        The leader's functions (``F``, ``G``, ``H``) may take a third
        argument, ``F(x, y, duals)``: the follower's multipliers by the groups
        of :data:`~stackopt.games.pricing.DUAL_GROUPS` (``duals["constraints"]``
        of ``g`` in its rows' order, ``duals["equalities"]`` of ``h``,
        ``duals["lower"]`` and ``duals["upper"]`` of the bounds of ``y``; signs
        in :class:`~stackopt.games.pricing.Pricing`),
        reported in ``follower_duals`` of :class:`~stackopt.games.bilevel.BilevelResult`.
    leader_constraints, follower_constraints : callable, optional
        ``G(x, y) <= 0`` and ``g(x, y) <= 0``: a vector, a list of scalars or a
        scalar.  ``G`` may involve ``y`` (it must hold at the follower's
        response); ``g`` must be convex in ``y`` for each ``x``.
    leader_equalities, follower_equalities : callable, optional
        ``H(x, y) = 0`` and ``h(x, y) = 0``; ``h`` must be affine in ``y`` for each ``x``.
    leader_bounds, follower_bounds : (array_like, array_like), optional
        ``(lower, upper)`` of ``x`` and of ``y``; ``-inf`` / ``+inf`` for no
        bound, a scalar for every entry.
    follower_cones : sequence of callable, optional
        Second-order cones of the lower level: each ``fn(x, y) -> (t, v)``
        means :math:`\|v\|_2 \le t`, with ``t`` a scalar and ``v`` a vector,
        both affine in ``y`` for each ``x`` (:mod:`stackopt.games.cones`).
        Solved through the conic optimality conditions of the lower level
        (the casadi backend; see ``stackopt.backends.casadi.cones``).
    leader_parameters, follower_parameters : dict, optional
        Named numbers or arrays of the leader's functions (``F``, ``G``,
        ``H``) and of the follower's (``f``, ``g``, ``h``): a function
        ``fn(x, y, p)`` (one more argument) receives them as a dict
        ``p[name]`` (:mod:`stackopt.games.parametric`).  They are the
        parameters ``"leader.<name>"`` and ``"follower.<name>"`` of
        :func:`stackopt.sensitivity` (and of the one-stage :attr:`game`'s
        players).

    Raises
    ------
    GameError
        A one-line message naming the argument: a size that is not an integer
        >= 1, a function that is not callable, takes another number of
        arguments than ``(x, y)`` (or a leader's ``(x, y, duals)``), fails on
        symbols (a group of ``duals`` that does not exist) or returns the
        wrong shape (a non-scalar objective), a follower equality that is not
        affine in ``y``, a cone that does not return ``(t, v)`` or is not
        affine in ``y``, bounds of the wrong length, NaN, or lower > upper.

    Examples
    --------
    The linear bilevel program of Liu and Hart (1994), best known F = -16 at
    x = y = 4:

    >>> import stackopt as so
    >>> prob = so.Bilevel(
    ...     1, 1, lambda x, y: -x[0] - 3 * y[0], lambda x, y: y[0],
    ...     follower_constraints=lambda x, y: [-x[0] + y[0] - 3, x[0] + 2 * y[0] - 12,
    ...                                        4 * x[0] - y[0] - 12],
    ...     leader_bounds=([0], [float("inf")]), follower_bounds=([0], [float("inf")]))
    >>> res = so.solve(prob, starts=8)
    >>> res.status.value, round(res.leader_cost, 6), res.u_leader.round(6).tolist()
    ('optimal', -16.0, [4.0])
    """

    n_leader: int
    n_follower: int
    leader_objective: BilevelFunction
    follower_objective: BilevelFunction
    leader_constraints: BilevelFunction | None = None
    follower_constraints: BilevelFunction | None = None
    leader_equalities: BilevelFunction | None = None
    follower_equalities: BilevelFunction | None = None
    leader_bounds: tuple[ArrayLike, ArrayLike] | None = None
    follower_bounds: tuple[ArrayLike, ArrayLike] | None = None
    follower_cones: tuple[BilevelFunction, ...] = ()
    leader_parameters: Mapping[str, Any] | None = None
    follower_parameters: Mapping[str, Any] | None = None

    def __post_init__(self) -> None:
        for side in ("leader", "follower"):
            object.__setattr__(self, f"{side}_parameters", check_parameters(
                getattr(self, f"{side}_parameters"), f"{side}_parameters"))
        object.__setattr__(self, "n_leader", check_int(self.n_leader, "n_leader", 1))
        object.__setattr__(self, "n_follower", check_int(self.n_follower, "n_follower", 1))
        for attr in _FUNCTIONS:
            fn = getattr(self, attr)
            required = attr.endswith("objective")
            if (fn is None and required) or (fn is not None and not callable(fn)):
                raise GameError(f"{attr} must be callable{'' if required else ' or None'}, "
                                f"got {type(fn).__name__}")
        object.__setattr__(self, "_arity", {
            attr: _arity(getattr(self, attr), attr,
                         getattr(self, f"{attr.split('_')[0]}_parameters") is not None)
            for attr in _FUNCTIONS if getattr(self, attr) is not None})
        object.__setattr__(self, "leader_bounds",
                           _bounds(self.leader_bounds, "leader_bounds", self.n_leader))
        object.__setattr__(self, "follower_bounds",
                           _bounds(self.follower_bounds, "follower_bounds", self.n_follower))
        object.__setattr__(self, "follower_cones",
                           check_cones(self.follower_cones, "follower_cones"))
        if importlib.util.find_spec("casadi") is not None:
            self._check_functions()
        object.__setattr__(self, "_game", self._build_game())

    def _check_functions(self) -> None:
        """Call every function on CasADi symbols: shapes, failures, affinity of ``h`` in y."""
        import casadi as ca

        x = ca.SX.sym("x", self.n_leader)
        y = ca.SX.sym("y", self.n_follower)
        sizes: dict[str, int] = {}
        # the follower's functions first: its rows size the duals a leader function takes
        for attr in sorted(_FUNCTIONS, key=lambda a: a.startswith("leader")):
            fn = self._bound(attr)
            if fn is None:
                continue
            priced = self.__dict__["_arity"][attr] == 3
            duals = self._dual_symbols(ca, sizes) if priced else None
            expr = self._symbolic(ca, attr, fn, x, y, duals)
            sizes[attr] = int(expr.numel())
            if attr == "follower_equalities" and expr.numel() and not ca.is_linear(expr, y):
                raise GameError("follower_equalities must be affine in y for each x (the "
                                "follower's KKT conditions need it)")
        for k, fn in enumerate(self.follower_cones):
            t, v = cone_pair(fn, f"follower_cones[{k}]", x, y)
            check_affine(ca, t, v, y, f"follower_cones[{k}]", "y")
        object.__setattr__(self, "_sizes", sizes)

    def _dual_symbols(self, ca: Any, sizes: dict[str, int]) -> Duals:
        """Symbols of the follower's multipliers, by the groups of ``DUAL_GROUPS``."""
        return Duals(constraints=ca.SX.sym("lam", sizes.get("follower_constraints", 0)),
                     equalities=ca.SX.sym("nu", sizes.get("follower_equalities", 0)),
                     lower=ca.SX.sym("mu_lower", self.n_follower),
                     upper=ca.SX.sym("mu_upper", self.n_follower))

    def _bound(self, attr: str) -> Any:
        """The function ``attr`` with its side's parameters bound when it takes them."""
        fn = getattr(self, attr)
        if fn is None:
            return None
        return bind(fn, self.__dict__["_arity"][attr],
                    getattr(self, f"{attr.split('_')[0]}_parameters"), attr)

    @staticmethod
    def _symbolic(ca: Any, attr: str, fn: BilevelFunction, x: Any, y: Any,
                  duals: dict[str, Any] | None = None) -> Any:
        value = call_on_symbols(fn, attr, x, y, *(() if duals is None else (duals,)))
        if isinstance(value, (list, tuple)):
            try:
                value = ca.vertcat(*value)
            except Exception:
                raise GameError(f"{attr} must return a CasADi expression (or a list of them), "
                                f"got a {type(value).__name__} of "
                                f"{', '.join(sorted({type(v).__name__ for v in value}))}"
                                ) from None
        return scalar(value, attr) if attr.endswith("objective") else column(value, attr)

    # -- the one-stage game ------------------------------------------------------

    def _build_game(self) -> ConvexGame:
        pricing = self.pricing

        def column(attr: str) -> Any:
            fn: BilevelFunction | None = getattr(self, attr)
            if fn is None:
                return None
            if pricing is not None and self.__dict__["_arity"][attr] == 3:
                return PricedFunction(fn, attr, pricing)

            def stage(x: Any, u_leader: Any, u_follower: Any, t: int, *p: Any) -> Any:
                return stacked(fn(u_leader, u_follower, *p))

            if takes_parameters(fn, 2, attr):
                # the game's player passes its parameters on (and rebinds them to symbols)
                return lambda x, u_leader, u_follower, t, p: stage(x, u_leader, u_follower,
                                                                  t, p)
            return stage

        def bounds(pair: Any) -> dict[str, Any]:
            return {} if pair is None else {"u_lower": pair[0], "u_upper": pair[1]}

        leader = PlayerModel(stage_cost=column("leader_objective"),
                             joint_inequalities=column("leader_constraints"),
                             joint_equalities=column("leader_equalities"),
                             parameters=self.leader_parameters, **bounds(self.leader_bounds))
        follower = PlayerModel(stage_cost=column("follower_objective"),
                               joint_inequalities=column("follower_constraints"),
                               joint_equalities=column("follower_equalities"),
                               follower_cones=tuple(_stage_cone(fn)
                                                    for fn in self.follower_cones),
                               parameters=self.follower_parameters,
                               **bounds(self.follower_bounds))
        return ConvexGame(np.zeros((1, 1)), np.zeros((1, self.n_leader)),
                          np.zeros((1, self.n_follower)), leader, follower, horizon=1)

    def check(self) -> Any:
        """Run the checks :func:`stackopt.solve` runs on the problem, without solving.

        Its functions were traced on symbols at construction; this adds the
        convexity test of the follower's objective and constraints in ``y``
        at sampled points (:class:`~stackopt.pipeline.follower_checks.FollowerChecks`).

        Returns
        -------
        GameCheck
            What was checked and what a solve can promise
            (:class:`stackopt.solving.GameCheck`).

        Raises
        ------
        GameError
            The error :func:`stackopt.solve` would raise before any backend
            runs (e.g. a follower objective not convex in ``y``).
        """
        return run_game_check(self)

    @property
    def pricing(self) -> Pricing | None:
        """The follower's multipliers the leader's functions take (None: they take none).

        Set when ``leader_objective``, ``leader_constraints`` or
        ``leader_equalities`` takes a third argument
        (:class:`~stackopt.games.pricing.Pricing`).
        """
        if "_pricing" in self.__dict__:
            pricing: Pricing | None = self.__dict__["_pricing"]
            return pricing
        arity = self.__dict__["_arity"]
        pricing = None
        if any(arity.get(attr) == 3 for attr in PRICED):
            if self.follower_parameters is not None:
                raise GameError("a leader function of the follower's duals with "
                                "follower_parameters is not supported: the follower's KKT "
                                "terms are read without its parameters")
            if "_sizes" not in self.__dict__:
                raise GameError("a leader function of the follower's multipliers (duals) "
                                "needs casadi (pip install stackopt[casadi])")
            sizes = self.__dict__["_sizes"]
            pricing = Pricing(self.n_leader, self.n_follower,
                              sizes.get("follower_constraints", 0),
                              sizes.get("follower_equalities", 0), *self.bounds("follower"),
                              self.follower_objective, self.follower_constraints,
                              self.follower_equalities)
        object.__setattr__(self, "_pricing", pricing)
        return pricing

    @property
    def game(self) -> ConvexGame:
        """The same problem as a one-stage :class:`~stackopt.ConvexGame` (state fixed at 0)."""
        game: ConvexGame = self.__dict__["_game"]
        return game

    #: The initial state of :attr:`game`.
    x0 = np.zeros(1)

    def bounds(self, who: str) -> tuple[FloatArray, FloatArray]:
        """``(lower, upper)`` of ``"leader"`` (x) or ``"follower"`` (y); infinite: no bound."""
        n = self.n_leader if who == "leader" else self.n_follower
        pair = self.leader_bounds if who == "leader" else self.follower_bounds
        if pair is None:
            return np.full(n, -np.inf), np.full(n, np.inf)
        return np.asarray(pair[0], dtype=float), np.asarray(pair[1], dtype=float)

    def guess(self, initial_guess: Any) -> Any:
        """``initial_guess`` (x, or a pair (x, y)) as the game's stage-0 plans (1, n).

        The backend checks their sizes (its messages, renamed by
        :func:`~stackopt.games.bilevel.rename`).
        """
        if initial_guess is None:
            return None

        def plan(value: Any) -> FloatArray:
            try:
                return np.asarray(value, dtype=float).reshape(1, -1)
            except (TypeError, ValueError):
                raise GameError("initial_guess must be numbers: x, or a pair (x, y)") from None

        if isinstance(initial_guess, tuple):
            return tuple(plan(v) for v in initial_guess)
        return plan(initial_guess)

    def __repr__(self) -> str:
        parts = [f"n_leader={self.n_leader}", f"n_follower={self.n_follower}"]
        parts += [f.name for f in fields(self)
                  if f.name in _FUNCTIONS[2:] and getattr(self, f.name) is not None]
        if self.follower_cones:
            parts.append(f"follower_cones={len(self.follower_cones)}")
        return f"Bilevel({', '.join(parts)})"


def _stage_cone(fn: BilevelFunction) -> Any:
    """A cone ``fn(x, y)`` of a Bilevel as its one-stage game's ``fn(x, u_L, u_F, t)``."""
    def stage(x: Any, u_leader: Any, u_follower: Any, t: int) -> Any:
        return fn(u_leader, u_follower)

    return stage


#: Residuals of the one-stage game that say nothing about a static problem: its
#: dummy state is identically zero.
STATIC_OMITTED = ("dynamics",)


@dataclass(repr=False)
class BilevelResult(Outcome):
    r"""The solution of a :class:`Bilevel` problem, in the problem's names.

    Attributes
    ----------
    x : ndarray, shape (n_leader,)
        The leader's decision :math:`x`.
    y : ndarray, shape (n_follower,)
        The follower's response :math:`y`, optimal for its own problem at ``x``.
    leader_cost, follower_cost : float
        :math:`F(x, y)` and :math:`f(x, y)`.
    status : Status
        Graded by the shared pipeline as for any game: ``optimal`` means that
        ``y`` is optimal for the follower's problem at ``x`` (solved
        independently) and every constraint holds, within ``tol``; the numbers
        are NaN unless ``status.ok``.
    residuals : dict of str to float
        The one-stage game's checks (:mod:`stackopt.residuals`), but for the
        dummy state's (``STATIC_OMITTED``).  The ``belief_*`` entries are
        the follower's KKT system inside the leader's problem (the response
        the leader plans for: the follower itself, a static problem has no
        belief).
    stats : SolverStats
        The solver report; ``stats.extra["starts"]`` counts a multistart.
    tol : float
        The tolerance of the residuals.
    follower_unique : bool or None
        Whether the follower's response at ``x`` is unique (None: unknown);
        when it is not, ``y`` is the one the leader planned for.
    follower_optimality : {"global", "local"} or None
        How far ``y`` is certified (see ``stackopt.Result.follower_optimality``).
    leader_optimality : {"global", "stationary"} or None
        How far ``x`` is certified (see ``stackopt.Result.leader_optimality``):
        ``"stationary"`` (``casadi``: a B-stationary point of the MPCC, which
        for a non-convex leader problem need not be a minimum) unless the
        leader's problem is convex (``qp``) or a global solve proved it.
    planned_leader_cost : float
        :math:`F` on the response the leader planned for (equal to
        ``leader_cost`` up to the optimistic convention).
    lower_bound : float
        A proved lower bound on :math:`F` (the global backend's, or the
        certificate's of ``certify=True``); NaN when none was proved.
    certified : bool or None
        ``certify=True`` only: whether the answer is proved globally optimal
        (see ``stackopt.Result.certified``).
    follower_duals : dict of str to ndarray, or None
        The follower's multipliers at ``(x, y)`` by group
        (:data:`~stackopt.games.pricing.DUAL_GROUPS`, the signs of
        :class:`~stackopt.games.pricing.Pricing`) when the leader's functions take them
        (None otherwise): the ones the leader planned with, checked to be
        KKT multipliers of the follower's problem at the realized play
        (``follower_dual_feasibility``).  Where they are not unique, the
        leader's choice among them (the optimistic convention).
    problem : Problem or None
        What it was solved from (set by :func:`stackopt.solve`).

    Notes
    -----
    ``u_leader`` and ``u_follower`` are the same arrays as ``x`` and ``y``
    (the names of the one-stage game, :attr:`Bilevel.game <stackopt.Bilevel.game>`).  A static
    problem has no state trajectory, feedback policy or tail:
    :class:`~stackopt.Result`'s ``K_leader``, ``leader_policy``, ``tail``
    and ``rollout`` do not apply and are not attributes.
    """

    x: FloatArray
    y: FloatArray
    leader_cost: float
    follower_cost: float
    status: Status
    residuals: dict[str, float] = field(default_factory=dict)
    stats: SolverStats = field(default_factory=lambda: SolverStats(backend=""))
    tol: float = float("nan")
    follower_unique: bool | None = True
    follower_optimality: str | None = None
    leader_optimality: str | None = None
    planned_leader_cost: float = float("nan")
    lower_bound: float = float("nan")
    certified: bool | None = None
    follower_duals: dict[str, FloatArray] | None = None
    problem: Problem | None = None

    @property
    def u_leader(self) -> FloatArray:
        """The leader's decision, ``x`` (the one-stage game's name)."""
        return self.x

    @property
    def u_follower(self) -> FloatArray:
        """The follower's decision, ``y`` (the one-stage game's name)."""
        return self.y

    def to_dict(self) -> dict[str, Any]:
        """The result as JSON-serializable data (arrays as lists, NaN as None).

        Returns
        -------
        dict
            ``status``, ``success``, ``message``, ``x``, ``y``, both objectives,
            the residuals, ``tol``, the follower's uniqueness and
            optimality, the leader's optimality, ``lower_bound``,
            ``certified``, ``follower_duals`` and ``stats`` (its
            JSON-serializable ``extra`` entries only).
        """
        return jsonable({
            "status": self.status.value, "success": self.success, "message": self.message,
            "x": self.x, "y": self.y,
            "leader_cost": self.leader_cost, "follower_cost": self.follower_cost,
            "residuals": self.residuals, "tol": self.tol,
            "follower_unique": self.follower_unique,
            "follower_optimality": self.follower_optimality,
            "leader_optimality": self.leader_optimality,
            "lower_bound": self.lower_bound, "certified": self.certified,
            "follower_duals": self.follower_duals, "stats": stats_dict(self.stats)})

    def summary(self) -> str:
        """A short report: status, the decisions, both objectives and the residuals."""
        lines = [f"stackopt bilevel result ({self.stats.backend}, method "
                 f"{self.stats.method or '-'})",
                 f"  status          {self.message}",
                 f"  x (leader)      {_short(self.x)}",
                 f"  y (follower)    {_short(self.y)}",
                 f"  F (leader)      {self.leader_cost:.10g}"
                 + ("" if self.leader_optimality is None
                    else f" ({self.leader_optimality} plan)"),
                 f"  f (follower)    {self.follower_cost:.10g}"]
        if np.isfinite(self.lower_bound):
            lines.append(f"  lower bound     {self.lower_bound:.10g} (proved, F)")
        if self.follower_duals is not None:
            lines += [f"  dual {key:<11} {_short(value)}"
                      for key, value in self.follower_duals.items() if value.size]
        if self.certified is not None:
            verdict = "global optimum" if self.certified else "NOT global"
            lines.append(f"  certified       {verdict}")
        starts = self.stats.extra.get("starts")
        if starts:
            lines.append(f"  starts          {starts['succeeded']} of {starts['tried']} ok")
        if self.residuals:
            lines.append(f"  residuals (relative, tol {self.tol:g}):")
            lines += [f"    {k:<26} {v:.2e}" for k, v in self.residuals.items()]
        return "\n".join(lines)

    def __repr__(self) -> str:
        return (f"BilevelResult(status={self.status.value!r}, leader_cost={self.leader_cost:.6g}, "
                f"follower_cost={self.follower_cost:.6g}, backend={self.stats.backend!r})")


def _short(v: FloatArray) -> str:
    return "[" + ", ".join(f"{float(e):.6g}" for e in np.ravel(v)) + "]"


def bilevel_result(result: Result) -> BilevelResult:
    """The :class:`BilevelResult` of a result of :attr:`Bilevel.game <stackopt.Bilevel.game>`."""
    return BilevelResult(
        x=np.asarray(result.u_leader, dtype=float)[0].copy(),
        y=np.asarray(result.u_follower, dtype=float)[0].copy(),
        leader_cost=result.leader_cost, follower_cost=result.follower_cost,
        status=result.status,
        residuals={k: v for k, v in result.residuals.items() if k not in STATIC_OMITTED},
        stats=result.stats, tol=result.tol, follower_unique=result.follower_unique,
        follower_optimality=result.follower_optimality,
        leader_optimality=result.leader_optimality,
        planned_leader_cost=result.planned_leader_cost, lower_bound=result.lower_bound,
        certified=result.certified, problem=result.problem,
        follower_duals=_played_duals(result))


def _played_duals(result: Result) -> dict[str, FloatArray] | None:
    """The follower's multipliers of a priced problem's result (NaN unless it is ok)."""
    duals = result.stats.extra.get("follower_duals")
    if duals is None:
        return None
    return {key: (np.asarray(value, dtype=float).copy() if result.status.ok
                  else np.full(np.shape(value), np.nan)) for key, value in duals.items()}


def game_warm_start(warm_start: Any, problem: Bilevel) -> Result | None:
    """A :class:`BilevelResult` of ``problem`` as a warm start of its one-stage game.

    Raises
    ------
    GameError
        Naming ``warm_start`` when it is not a BilevelResult, or its decisions
        do not have the problem's sizes.
    """
    if warm_start is None:
        return None
    if not isinstance(warm_start, BilevelResult):
        raise GameError(f"warm_start (a previous solution to start from) must be a "
                        f"BilevelResult of this problem, got {type(warm_start).__name__}")
    sizes = (np.size(warm_start.x), np.size(warm_start.y))
    if sizes != (problem.n_leader, problem.n_follower):
        raise GameError(f"warm_start (a previous solution to start from) has x, y of sizes "
                        f"{sizes}, expected ({problem.n_leader}, {problem.n_follower}): not a "
                        f"result of this problem")
    return Result(x=np.zeros((2, 1)), u_leader=np.reshape(warm_start.x, (1, -1)),
                  u_follower=np.reshape(warm_start.y, (1, -1)),
                  leader_cost=warm_start.leader_cost, follower_cost=warm_start.follower_cost,
                  status=warm_start.status, info="open_loop", stats=warm_start.stats,
                  tol=warm_start.tol)


__all__ = ["PRICED", "Bilevel", "BilevelResult", "bilevel_result", "game_warm_start", "rename"]
