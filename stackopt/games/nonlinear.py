r"""Games with nonlinear dynamics: :class:`~stackopt.NonlinearGame`.

.. math::

    x_{t+1} = f_t(x_t, u^L_t, u^F_t), \qquad t = 0, \dots, T-1,

    J^i = \phi^i(x_T) + \sum_{t=0}^{T-1} \ell^i_t(x_t, u^L_t, u^F_t),

with ``dynamics(x, u_leader, u_follower, t)`` written in CasADi symbols and
each player a :class:`~stackopt.PlayerModel` (costs, bounds, constraints) as
for a :class:`~stackopt.ConvexGame`.  :meth:`~stackopt.NonlinearGame.from_lq` and
:meth:`~stackopt.NonlinearGame.from_convex` convert the other games
exactly; such a
game keeps its matrices (``linear``), so that its rollouts are plain matrix
products.  Beliefs are follower :class:`~stackopt.PlayerModel`\ s.

The definition only validates; CasADi is imported when the dynamics are first
evaluated (at construction, once, to check the shape they return).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..exceptions import GameError, one_line
from .convex import ConvexGame, GameMethods
from .lqgame import LQGame
from .parametric import Bound, bind, bound_values, check_parameters, with_values
from .player import PlayerModel
from .validation import check_int, check_start, suggest_keywords

FloatArray = NDArray[np.float64]

#: ``dynamics(x_t, u_leader_t, u_follower_t, t) -> x_{t+1}`` (CasADi expressions).
Dynamics = Callable[[Any, Any, Any, int], Any]


class BufferedFunction:
    """A CasADi function evaluated through its buffer interface.

    ``Function.__call__`` converts each numpy argument to a DM and each result
    back element by element, which cost ten times the evaluation itself on
    the iterated-LQ solver's functions (all stages at once, a few thousand
    entries) and most of a one-step evaluation; the buffer interface reads
    and writes numpy memory directly.  Called like the function (arguments in
    CasADi's shapes); returns dense numpy arrays in the results' shapes.  One
    buffer per thread, with the input arrays it points at (each call copies its
    arguments there): a buffer holds the pointers of one evaluation.
    """

    def __init__(self, name: str, inputs: list[Any], outputs: list[Any]) -> None:
        import casadi as ca

        # dense results: the buffer holds every entry, structural zeros included
        fn = ca.Function(name, inputs, [ca.densify(o) for o in outputs])
        self.fn: Any = fn
        self.shapes = [(fn.size1_out(i), fn.size2_out(i)) for i in range(fn.n_out())]
        self.sizes = [fn.nnz_in(i) for i in range(fn.n_in())]
        self.local = threading.local()

    def __getstate__(self) -> dict[str, Any]:
        """Without the thread's buffer (rebuilt on the first call after unpickling)."""
        return {k: v for k, v in self.__dict__.items() if k != "local"}

    def __setstate__(self, state: dict[str, Any]) -> None:
        """Restore the function; the buffer is rebuilt on the first call."""
        self.__dict__.update(state)
        self.local = threading.local()

    def __call__(self, *args: Any) -> list[FloatArray]:
        """Evaluate at ``args`` (numpy arrays in the inputs' CasADi shapes)."""
        buffer = getattr(self.local, "buffer", None)
        if buffer is None:
            buf, evaluate = self.fn.buffer()
            # the arguments are copied into arrays the buffer points at from the start:
            # a copy costs less than ``set_arg``'s conversion at every call
            ins = [np.empty(size) for size in self.sizes]
            for i, a in enumerate(ins):
                buf.set_arg(i, a.data)
            buffer = self.local.buffer = (buf, evaluate, ins)
        buf, evaluate, ins = buffer
        # CasADi is column-major: a matrix's memory is its transpose's C order
        for i, (a, into) in enumerate(zip(args, ins)):
            flat = np.asarray(a, dtype=float).ravel(order="F")
            if flat.size != into.size:  # a scalar would fill the whole argument
                raise ValueError(f"argument {i} of {self.fn.name()} has {flat.size} entries, "
                                 f"expected {into.size}")
            into[:] = flat
        # fresh results: a caller keeps them
        outs = [np.empty(r * c) for r, c in self.shapes]
        for i, o in enumerate(outs):
            buf.set_res(i, o.data)
        evaluate()
        return [o.reshape(shape, order="F") for o, shape in zip(outs, self.shapes)]



@suggest_keywords
@dataclass(frozen=True, eq=False)
class NonlinearGame(GameMethods):
    r"""A Stackelberg game with nonlinear dynamics :math:`x_{t+1} = f_t(x_t, u^L_t, u^F_t)`.

    Parameters
    ----------
    dynamics : callable
        ``dynamics(x, u_leader, u_follower, t)`` returns :math:`x_{t+1}`, a
        CasADi expression of the symbols ``x`` (n,), ``u_leader`` (m_L,),
        ``u_follower`` (m_F,); ``t`` is the absolute stage (``time_offset``
        included).  Twice differentiable where the solvers use it.
    n, m_leader, m_follower : int
        State and control dimensions.  With a sequence of followers
        ``m_follower`` is a sequence of k sizes :math:`m_j` (stored as a tuple,
        read through :attr:`m_followers`), and ``dynamics`` receives the
        followers' controls as a list ``[u^1, ..., u^k]`` of symbols (m_j,).
    leader, follower : PlayerModel
        The leader and the TRUE follower; ``follower`` may be a sequence of k
        models (one per follower, in Nash among themselves as for
        :class:`~stackopt.ConvexGame`), each receiving its own controls as
        ``u_follower``.
    horizon : int
        :math:`T \ge 1`.
    time_offset : int
        Absolute index of stage 0 (default 0; :meth:`remaining` shifts it).
    linear : tuple of ndarray, optional
        ``(A, B_leader, B_follower)`` (each (rows, cols) or (T, rows, cols))
        when the dynamics are exactly linear (set by the conversions).
    parameters : dict, optional
        Named numbers or arrays of the dynamics: ``dynamics(x, u_leader,
        u_follower, t, p)`` (one more argument) receives them as a dict
        ``p[name]`` (:mod:`stackopt.games.parametric`); the parameters
        ``"dynamics.<name>"`` of :func:`stackopt.sensitivity`.

    Raises
    ------
    GameError
        On a malformed argument, naming it.
    """

    dynamics: Dynamics
    n: int
    m_leader: int
    m_follower: int
    leader: PlayerModel
    follower: PlayerModel
    horizon: int
    time_offset: int = 0
    linear: tuple[FloatArray, FloatArray, FloatArray] | None = None
    parameters: Mapping[str, Any] | None = None
    _steps: dict[int, Any] = field(default_factory=dict, init=False, repr=False)

    def __post_init__(self) -> None:
        for attr in ("n", "m_leader", "horizon"):
            object.__setattr__(self, attr, check_int(getattr(self, attr), attr, 1))
        k = self._record_followers()
        if k:
            if not isinstance(self.m_follower, (list, tuple)) or len(self.m_follower) != k:
                raise GameError(f"m_follower must be a sequence of {k} control sizes (one "
                                f"per follower, as follower is a sequence), got "
                                f"{self.m_follower!r}")
            object.__setattr__(self, "m_follower", tuple(
                check_int(m, f"m_follower[{j}]", 1) for j, m in enumerate(self.m_follower)))
        else:
            object.__setattr__(self, "m_follower", check_int(self.m_follower, "m_follower", 1))
        object.__setattr__(self, "time_offset", check_int(self.time_offset, "time_offset", 0))
        if not callable(self.dynamics):
            raise GameError(f"dynamics must be callable, got {type(self.dynamics).__name__}")
        self._bind_parameters()
        roles = [("leader", self.leader, self.m_leader, "leader")]
        roles += [(self._follower_name(j), model, m, "follower")
                  for j, (model, m) in enumerate(zip(self.followers, self.m_followers))]
        for name, model, m, role in roles:
            if not isinstance(model, PlayerModel):
                raise GameError(f"{name} must be a PlayerModel, got {type(model).__name__}")
            model.validate(name, self.n, m, role)
        if self.linear is None:
            self._check_dynamics()

    # -- the followers ---------------------------------------------------------------

    @property
    def m_followers(self) -> tuple[int, ...]:
        """The followers' control dimensions :math:`m_j`."""
        if self.has_follower_sequence:
            return tuple(self.m_follower)  # type: ignore[arg-type]
        return (self.m_follower,)

    def single_follower(self) -> NonlinearGame:
        """The two-player game of a one-element follower sequence (same numbers).

        Its dynamics receive the follower's controls directly (the one-element
        list unwrapped).

        Raises
        ------
        GameError
            If the game has more than one follower.
        """
        if self.n_followers != 1:
            raise GameError(f"this game has {self.n_followers} followers, not one")
        if not self.has_follower_sequence:
            return self
        dynamics = self.dynamics

        def single(x: Any, u_leader: Any, u_follower: Any, t: int) -> Any:
            return dynamics(x, u_leader, [u_follower], t)

        return NonlinearGame(single, self.n, self.m_leader, self.m_followers[0], self.leader,
                             self.followers[0], self.horizon, self.time_offset, self.linear)

    def _controls(self, u_follower: Any) -> Any:
        """What ``dynamics`` receives: the control, or the list of the followers' parts."""
        if not self.has_follower_sequence:
            return u_follower
        parts, at = [], 0
        for m in self.m_followers:
            parts.append(u_follower[at:at + m])
            at += m
        return parts

    def _bind_parameters(self) -> None:
        """Validate ``parameters`` and pass them to the dynamics when it takes them."""
        values = check_parameters(self.parameters, "parameters")
        if values is None:
            values = bound_values(self.dynamics)
        object.__setattr__(self, "parameters", values)
        dynamics = bind(self.dynamics, 4, values, "dynamics")
        if values and not isinstance(dynamics, Bound):
            raise GameError("parameters are given but dynamics does not take them (a last "
                            "positional argument, the dict of the parameters)")
        object.__setattr__(self, "dynamics", dynamics)

    def with_parameters(self, **values: Any) -> NonlinearGame:
        """The same game with the named dynamics parameters set to ``values``.

        Raises
        ------
        GameError
            For a name the dynamics do not have.
        """
        return with_values(self, values, "the dynamics", "they have")

    def _check_dynamics(self) -> None:
        import casadi as ca

        x, uL = ca.SX.sym("x", self.n), ca.SX.sym("uL", self.m_leader)
        uF = ca.SX.sym("uF", sum(self.m_followers))
        try:
            out = ca.SX(self.dynamics(x, uL, self._controls(uF), self.time_offset))
        except Exception as exc:  # a user callable: say which argument failed
            raise GameError(f"dynamics(x, u_leader, u_follower, t) failed on CasADi symbols: "
                            f"{one_line(exc)}") from exc
        if out.shape not in ((self.n, 1), (1, self.n)):
            raise GameError(f"dynamics must return a vector of n = {self.n} entries, got shape "
                            f"{out.shape}")

    # -- derived games -----------------------------------------------------------

    @property
    def time_varying(self) -> bool:
        """Whether the game's exact linear dynamics (``linear``) give a matrix per stage."""
        return self.linear is not None and any(M.ndim == 3 for M in self.linear)

    def remaining(self, start: int) -> NonlinearGame:
        """The game on the remaining horizon ``[start, T]`` (re-planning at ``start``)."""
        start = check_start(start, self.horizon)
        linear = self.linear
        if linear is not None:
            linear = tuple(M[start:] if M.ndim == 3 else M for M in linear)  # type: ignore
        m_follower: Any = list(self.m_followers) if self.has_follower_sequence \
            else self.m_follower
        game = NonlinearGame(self.dynamics, self.n, self.m_leader, m_follower, self.leader,
                             self.follower, self.horizon - start, self.time_offset + start,
                             linear, self.parameters)
        # the same dynamics: the step functions (keyed by the absolute stage) are shared
        object.__setattr__(game, "_steps", self._steps)
        return game

    # -- numeric dynamics and costs ------------------------------------------------

    def step(self, x: FloatArray, u_leader: FloatArray, u_follower: FloatArray,
             t: int) -> FloatArray:
        r""":math:`x_{t+1} = f_t(x, u^L, u^F)` numerically (``t`` the local stage).

        With several followers ``u_follower`` stacks their controls (sum m_j,).
        """
        if self.linear is not None:
            A, BL, BF = (M[t] if M.ndim == 3 else M for M in self.linear)
            return np.asarray(A @ x + BL @ u_leader + BF @ u_follower)
        fn = self._steps.get(t + self.time_offset)
        if fn is None:
            import casadi as ca

            xs, uL = ca.SX.sym("x", self.n), ca.SX.sym("uL", self.m_leader)
            uF = ca.SX.sym("uF", sum(self.m_followers))
            fn = BufferedFunction("f", [xs, uL, uF], [ca.vec(self.dynamics(
                xs, uL, self._controls(uF), t + self.time_offset))])
            self._steps[t + self.time_offset] = fn
        return fn(x, u_leader, u_follower)[0].ravel()

    def rollout(self, x0: ArrayLike, u_leader: ArrayLike, u_follower: ArrayLike) -> FloatArray:
        """States from ``x0`` under both open-loop plans, shape (T+1, n)."""
        T = self.horizon
        uL = np.asarray(u_leader, dtype=float).reshape(T, self.m_leader)
        uF = np.asarray(u_follower, dtype=float).reshape(T, sum(self.m_followers))
        x = np.empty((T + 1, self.n))
        x[0] = self.check_x0(x0)
        for t in range(T):
            x[t + 1] = self.step(x[t], uL[t], uF[t], t)
        return x

    def defects(self, x: FloatArray, u_leader: FloatArray, u_follower: FloatArray) -> FloatArray:
        r""":math:`x_{t+1} - f_t(x_t, u^L_t, u^F_t)` for every stage, shape (T, n)."""
        return np.array([x[t + 1] - self.step(x[t], u_leader[t], u_follower[t], t)
                         for t in range(self.horizon)])

    # -- conversions -------------------------------------------------------------------

    @classmethod
    def from_convex(cls, game: ConvexGame) -> NonlinearGame:
        """The exact :class:`NonlinearGame` of a :class:`~stackopt.ConvexGame`."""
        if not isinstance(game, ConvexGame):
            raise GameError(f"game must be a ConvexGame, got {type(game).__name__}")
        A, BL, T = game.A, game.B_leader, game.horizon
        Bs = game.B_followers
        if any(B.ndim == 3 for B in Bs):  # the stacked inputs, per step
            BF = np.concatenate([np.broadcast_to(B, (T, *B.shape[-2:])) for B in Bs], axis=-1)
        else:
            BF = np.hstack(Bs)
        offset = game.time_offset
        sequence = game.has_follower_sequence

        def dynamics(x: Any, u_leader: Any, u_follower: Any, t: int) -> Any:
            import casadi as ca

            k = t - offset
            uF = ca.vertcat(*u_follower) if sequence else u_follower
            return (ca.mtimes(ca.DM(game.A_at(k)), x)
                    + ca.mtimes(ca.DM(game.B_leader_at(k)), u_leader)
                    + ca.mtimes(ca.DM(game.B_follower_at(k)), uF))

        m_follower: Any = list(game.m_followers) if sequence else game.m_follower
        return cls(dynamics, game.n, game.m_leader, m_follower, game.leader, game.follower,
                   game.horizon, offset, (A, BL, BF))

    @classmethod
    def from_lq(cls, game: LQGame, **constraints: Any) -> NonlinearGame:
        """The exact :class:`NonlinearGame` of an :class:`~stackopt.LQGame`.

        ``constraints`` (``leader=dict(...)``, ``follower=dict(...)``) as in
        :meth:`~stackopt.ConvexGame.from_lq`.
        """
        return cls.from_convex(ConvexGame.from_lq(game, **constraints))

    @property
    def is_lq(self) -> bool:
        """Whether the game is an unconstrained time-invariant LQ game (see :meth:`to_lq`)."""
        return (self.linear is not None and all(M.ndim == 2 for M in self.linear)
                and all(p.quadratic is not None and not p.has_constraints
                        for p in (self.leader, *self.followers)))

    def to_lq(self) -> LQGame:
        """The equivalent :class:`~stackopt.LQGame`; raises unless :attr:`is_lq`."""
        if not self.is_lq:
            raise GameError("to_lq needs time-invariant linear dynamics and unconstrained "
                            "quadratic players")
        assert self.linear is not None and self.leader.quadratic is not None
        if self.has_follower_sequence:
            A, BL, BF = self.linear
            cuts = np.cumsum(self.m_followers)[:-1]
            Bs: Any = np.split(BF, cuts, axis=1)
            costs: Any = [f.quadratic for f in self.followers]
            return LQGame(A, BL, Bs, self.leader.quadratic, costs, self.horizon)
        assert self.follower.quadratic is not None
        return LQGame(*self.linear, self.leader.quadratic, self.follower.quadratic,
                      self.horizon)


def as_nonlinear(game: Any, belief: Any = None,
                 name: str = "belief") -> tuple[NonlinearGame, PlayerModel]:
    """A :class:`NonlinearGame` and a checked belief model from any kind of game.

    An :class:`~stackopt.LQGame` belief (a :class:`~stackopt.QuadraticCost`)
    becomes an unconstrained quadratic follower model.
    """
    if isinstance(game, LQGame):
        if belief is not None:
            belief = PlayerModel.from_quadratic(game.check_belief(belief, name), "follower")
    elif isinstance(game, ConvexGame):
        belief = game.check_belief(belief, name)
    nl = to_nonlinear(game)
    return nl, nl.check_belief(belief, name)


def to_nonlinear(game: Any) -> NonlinearGame:
    """The :class:`NonlinearGame` of any game (one follower or a sequence of them).

    Raises
    ------
    GameError
        If ``game`` is not an LQGame, a ConvexGame or a NonlinearGame.
    """
    if isinstance(game, LQGame):
        return NonlinearGame.from_lq(game)
    if isinstance(game, ConvexGame):
        return NonlinearGame.from_convex(game)
    if not isinstance(game, NonlinearGame):
        raise GameError(f"game must be an LQGame, a ConvexGame or a NonlinearGame, got "
                        f"{type(game).__name__}")
    return game


__all__ = ["NonlinearGame", "as_nonlinear", "to_nonlinear"]
