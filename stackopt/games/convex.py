r"""General convex games: linear (time-varying) dynamics, convex costs, constraints.

A :class:`ConvexGame` is the open-loop Stackelberg game

.. math::

    x_{t+1} = A_t x_t + B^L_t u^L_t + B^F_t u^F_t, \qquad t = 0, \dots, T-1,

    J^i = \phi^i(x_T) + \sum_{t=0}^{T-1} \ell^i_t(x_t, u^L_t, u^F_t),

where each player ``i`` has a :class:`~stackopt.PlayerModel`: a stage cost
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
best response (computed under a *belief*: another :class:`~stackopt.PlayerModel`
of the same kind as the true follower).

This module only defines and validates games; it never imports a solver.
Numeric cost evaluation of a non-quadratic model calls its functions with
:class:`casadi.DM` arguments (casadi is imported lazily, only then).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..exceptions import GameError
from .followers import Followers, per_follower, require_single_follower
from .lqgame import LQGame
from .player import PlayerModel, constraint_args, frozen
from .quadratic import QuadraticCost
from .validation import (
    as_array,
    as_matrix,
    as_vector,
    check_int,
    check_magnitude,
    check_rows,
    check_start,
    suggest_keywords,
)

FloatArray = NDArray[np.float64]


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
    if rows is not None:
        check_rows(arr, name, rows)
    return frozen(check_magnitude(arr, name))


class GameMethods(Followers):
    """What every game of :class:`~stackopt.PlayerModel` players shares (convex, nonlinear).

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

    def with_horizon(self, horizon: int) -> Any:
        """The same game over another horizon (e.g. a receding window of ``horizon`` stages).

        Parameters
        ----------
        horizon : int
            The new horizon, an integer >= 1.

        Returns
        -------
        ConvexGame or NonlinearGame
            Dynamics, players and ``time_offset`` unchanged.

        Raises
        ------
        GameError
            If ``horizon`` is not an integer >= 1, or the dynamics are given
            per stage (``time_varying``: a matrix per stage of THIS horizon has
            no meaning over another one).
        """
        if getattr(self, "time_varying", False):
            raise GameError("with_horizon needs time-invariant dynamics; this game gives its "
                            "dynamics matrices per stage (time_varying)")
        return replace(self, horizon=check_int(horizon, "horizon", 1))  # type: ignore[type-var]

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


@suggest_keywords
@dataclass(frozen=True, eq=False)
class ConvexGame(GameMethods):
    r"""A Stackelberg game with linear dynamics and convex players (one follower or several).

    .. math::

        x_{t+1} = A_t x_t + B^L_t u^L_t + B^F_t u^F_t, \qquad t = 0, \dots, T-1,

    with costs and constraints of the two :class:`~stackopt.PlayerModel`.  The stage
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
        tuple, read through :attr:`~stackopt.games.followers.Followers.followers`,
        :attr:`B_followers`,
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

    def step(self, x: FloatArray, u_leader: FloatArray, u_follower: FloatArray,
             t: int) -> FloatArray:
        r""":math:`x_{t+1} = A_t x + B^L_t u^L + B^F_t u^F` (``t`` the local stage).

        With several followers ``u_follower`` stacks their controls (sum m_j,).
        """
        return np.asarray(self.A_at(t) @ x + self.B_leader_at(t) @ u_leader
                          + self.B_follower_at(t) @ u_follower)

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
            x[t + 1] = self.step(x[t], uL[t], uF[t], t)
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
                                          **constraint_args(leader, "leader"))
        if not game.has_follower_sequence:
            return cls(game.A, game.B_leader, game.B_follower, lead,
                       PlayerModel.from_quadratic(game.follower, "follower",
                                                  **constraint_args(follower, "follower")),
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
                                                  **constraint_args(d, f"follower[{j}]"))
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


__all__ = ["ConvexGame", "as_convex"]
