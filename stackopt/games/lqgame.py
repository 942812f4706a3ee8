"""Game definitions: linear dynamics, quadratic costs, LQ games (no solving).

Validation follows one rule: every fault raises :class:`~stackopt.GameError`
(a ``ValueError``) with a one-line message that names the argument, its role
once the role is known, and the fault, e.g.
``"follower.R is not positive definite (smallest eigenvalue -0.3)"``.  Game
data is real, rectangular, finite and of magnitude at most
:data:`~stackopt.games.validation.MAX_ENTRY`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..exceptions import GameError
from .followers import Followers, per_follower, require_single_follower
from .quadratic import QuadraticCost, require_plain
from .validation import (
    as_matrix,
    as_vector,
    check_int,
    check_magnitude,
    check_rows,
    check_start,
    suggest_keywords,
)

if TYPE_CHECKING:
    from .convex import ConvexGame

FloatArray = NDArray[np.float64]


@suggest_keywords
@dataclass(frozen=True, eq=False)
class LQGame(Followers):
    r"""An LQ Stackelberg game (one leader, one or k followers), time-invariant dynamics.

    .. math::

        x_{t+1} = A x_t + B^L u^L_t + \sum_{j=1}^{k} B^j u^j_t, \qquad t = 0, \dots, T-1.

    With several followers (``B_follower`` and ``follower`` sequences, one
    entry per follower) the followers play a Nash equilibrium among
    themselves in response to the leader's announced strategy: over whole
    control sequences under open loop, stage by stage under feedback (every
    follower sees :math:`x_t` and :math:`u^L_t`, not the other followers'
    controls of the stage).  Each follower's cost holds its own control only
    and depends on the others' through the shared state.

    Parameters
    ----------
    A : array_like, shape (n, n)
        State matrix (may be unstable).
    B_leader : array_like, shape (n, m_L)
        Leader input matrix; a 1-D sequence is read as a column.  Entries of
        ``A`` and ``B`` are finite reals of magnitude at most
        :data:`~stackopt.games.validation.MAX_ENTRY`.
    B_follower : array_like, shape (n, m_F), or a sequence of k of them
        The follower's input matrix; with a sequence of followers, one input
        matrix :math:`B^j` (n, m_j) per follower, in the order of ``follower``.
    leader : QuadraticCost
        The leader's cost.
    follower : QuadraticCost, or a sequence of k of them
        The follower's TRUE cost: the follower always plays its best
        response with it, whatever the leader believes.  A list or tuple
        makes a game with ``len(follower)`` followers (``B_follower`` must be
        a sequence of the same length); it is stored as a tuple.  A single
        cost (not a sequence) is the two-player game.
    horizon : int
        :math:`T \ge 1`.

    Raises
    ------
    GameError
        On any malformed argument, naming it (``follower[1].R``,
        ``B_follower[0]``) and the fault.
    """

    A: FloatArray
    B_leader: FloatArray
    B_follower: FloatArray
    leader: QuadraticCost
    follower: QuadraticCost
    horizon: int

    def __post_init__(self) -> None:
        A = check_magnitude(as_matrix(self.A, "A"), "A")
        if A.shape[0] != A.shape[1]:
            raise GameError(f"A must be square, got shape {A.shape}")
        n = A.shape[0]
        A.flags.writeable = False
        object.__setattr__(self, "A", A)
        object.__setattr__(self, "B_leader", _input_matrix(self.B_leader, "B_leader", n))
        k = self._record_followers()
        if k:
            # Several followers: one cost and one input matrix each.  The annotations
            # keep the two-player types, which every single-follower caller relies on;
            # code for k followers reads the tuples through `followers`/`B_followers`.
            object.__setattr__(self, "B_follower", _follower_inputs(self.B_follower, k, n))
        else:
            object.__setattr__(self, "B_follower",
                               _input_matrix(self.B_follower, "B_follower", n))
        roles = [("leader", self.leader, self.m_leader)]
        roles += [(self._follower_name(j), cost, B.shape[1])
                  for j, (cost, B) in enumerate(zip(self.followers, self.B_followers))]
        for role, cost, m in roles:
            if not isinstance(cost, QuadraticCost):
                raise GameError(f"{role} must be a QuadraticCost, got {type(cost).__name__}")
            cost.validate(role, n, m)
            if self.n_followers > 1:
                require_plain(cost, role, "a game with several followers")
        object.__setattr__(self, "horizon", check_int(self.horizon, "horizon", 1))

    @property
    def n(self) -> int:
        """State dimension."""
        return int(self.A.shape[0])

    @property
    def m_leader(self) -> int:
        """Leader control dimension."""
        return int(self.B_leader.shape[1])

    @property
    def m_follower(self) -> int:
        """Follower control dimension (of the only follower).

        Raises
        ------
        GameError
            For a game with several followers (use :attr:`m_followers`).
        """
        if self.has_follower_sequence:
            if self.n_followers > 1:
                raise GameError(f"m_follower is ambiguous in a game with {self.n_followers} "
                                "followers: use m_followers (one entry per follower)")
            return int(self.B_followers[0].shape[1])
        return int(self.B_follower.shape[1])

    @property
    def B_followers(self) -> tuple[FloatArray, ...]:
        """The followers' input matrices :math:`B^j`, one per follower."""
        if self.has_follower_sequence:
            return tuple(self.B_follower)
        return (self.B_follower,)

    @property
    def m_followers(self) -> tuple[int, ...]:
        """The followers' control dimensions :math:`m_j`."""
        return tuple(int(B.shape[1]) for B in self.B_followers)

    def single_follower(self) -> LQGame:
        """The two-player game of a one-element follower sequence (same numbers).

        Returns
        -------
        LQGame
            ``self`` with ``B_follower[0]`` and ``follower[0]`` given directly.

        Raises
        ------
        GameError
            If the game has more than one follower.
        """
        if self.n_followers != 1:
            raise GameError(f"this game has {self.n_followers} followers, not one")
        if not self.has_follower_sequence:
            return self
        return LQGame(self.A, self.B_leader, self.B_followers[0], self.leader,
                      self.followers[0], self.horizon)

    def with_horizon(self, horizon: int) -> LQGame:
        """The same game over another horizon (e.g. the remainder after an update).

        Parameters
        ----------
        horizon : int
            The new horizon, an integer >= 1.

        Returns
        -------
        LQGame
            A new game with the same dynamics and costs.

        Raises
        ------
        GameError
            If ``horizon`` is not an integer >= 1.
        """
        return LQGame(self.A, self.B_leader, self.B_follower, self.leader, self.follower, horizon)

    def remaining(self, start: int) -> LQGame:
        """The game on the remaining horizon ``[start, T]`` (re-planning at ``start``).

        Parameters
        ----------
        start : int
            The re-planning time, ``0 <= start < T``.

        Returns
        -------
        LQGame
            The same game over the horizon ``T - start``; its time 0 is the
            original time ``start`` (the game is time-invariant).

        Raises
        ------
        GameError
            If ``start`` is not in ``0..T-1``.
        """
        return self.with_horizon(self.horizon - check_start(start, self.horizon))

    #: The class :meth:`to_convex` builds, set by :mod:`stackopt.games.convex` (which builds
    #: on this module, so this one does not import it back).
    convex_type: ClassVar[type[ConvexGame] | None] = None

    def to_convex(self, **constraints: Any) -> ConvexGame:
        """The exact :class:`~stackopt.ConvexGame` (``leader=``/``follower=`` constraint dicts).

        Parameters
        ----------
        **constraints
            ``leader`` and/or ``follower``: a dict of constraint keyword
            arguments for that player (``u_lower``, ``u_upper``,
            ``linear_constraints``, ``inequalities``, ``equalities``); none
            given: the unconstrained, exactly equivalent game.  With a sequence
            of followers ``follower`` is a sequence of such dicts (or None), one
            per follower, and the result has the followers as a sequence too.
            Passed to :meth:`~stackopt.ConvexGame.from_lq` unchanged.

        Returns
        -------
        ConvexGame
            The same dynamics, costs and horizon as a convex game.
        """
        convex = type(self).convex_type
        if convex is None:  # stackopt.games.convex not imported (importing stackopt imports it)
            raise GameError("to_convex needs stackopt.games.convex: import stackopt first")
        return convex.from_lq(self, **constraints)

    def with_follower(self, follower: QuadraticCost) -> LQGame:
        """The same game with another follower cost (e.g. a belief taken as truth).

        Parameters
        ----------
        follower : QuadraticCost
            The new TRUE follower cost.

        Returns
        -------
        LQGame
            A new game; dynamics, leader cost and horizon unchanged.

        Raises
        ------
        GameError
            If ``follower`` is not a QuadraticCost or does not fit the game.
        """
        return LQGame(self.A, self.B_leader, self.B_follower, self.leader, follower, self.horizon)

    def step(self, x: FloatArray, u_leader: FloatArray, u_follower: FloatArray,
             t: int = 0) -> FloatArray:
        r""":math:`x_{t+1} = A x + B^L u^L + B^F u^F` (k followers: ``u_follower`` stacked)."""
        B = self.B_followers[0] if len(self.B_followers) == 1 else np.hstack(self.B_followers)
        return np.asarray(self.A @ x + self.B_leader @ u_leader + B @ u_follower)

    def leader_cost(self, x: ArrayLike, u_leader: ArrayLike, u_follower: ArrayLike,
                    start: int = 0, stop: int | None = None) -> float:
        r"""Leader segment cost :math:`J^L_{start:stop}` (``u_follower`` unused).

        .. math::

            J^L_{a:b} = \sum_{t=a}^{b-1} \left(x_t^\top Q^L x_t + u^{L\top}_t R^L u^L_t\right)
                        + [b = T]\, x_T^\top Q^L_T x_T

        (plus the cost's linear and cross terms, if any: :meth:`QuadraticCost.segment`).

        Parameters
        ----------
        x : array_like, shape (T+1, n)
            State trajectory.
        u_leader : array_like, shape (T, m_L)
            Leader controls.
        u_follower : array_like, shape (T, m_F)
            Follower controls; unused (a player's cost holds its own control
            only), kept so that both cost methods share one signature.
        start, stop : int, optional
            Segment bounds, ``0 <= start <= stop <= T``; default 0 and T.

        Returns
        -------
        float
            :math:`J^L_{start:stop}`, see :meth:`QuadraticCost.segment`.

        Raises
        ------
        GameError
            If the bounds are out of range.
        """
        if start == 0 and stop is None:
            return self.leader.total(x, u_leader)
        return self.leader.segment(x, u_leader, start, stop)

    def follower_cost(self, x: ArrayLike, u_leader: ArrayLike, u_follower: ArrayLike,
                      start: int = 0, stop: int | None = None) -> float:
        r"""TRUE follower segment cost :math:`J^F_{start:stop}` (``u_leader`` unused).

        .. math::

            J^F_{a:b} = \sum_{t=a}^{b-1} \left(x_t^\top Q^F x_t + u^{F\top}_t R^F u^F_t\right)
                        + [b = T]\, x_T^\top Q^F_T x_T

        (plus the cost's linear and cross terms, if any: :meth:`QuadraticCost.segment`).

        Parameters
        ----------
        x : array_like, shape (T+1, n)
            State trajectory.
        u_leader : array_like, shape (T, m_L)
            Leader controls; unused (a player's cost holds its own control only).
        u_follower : array_like, shape (T, m_F)
            Follower controls.
        start, stop : int, optional
            Segment bounds, ``0 <= start <= stop <= T``; default 0 and T.

        Returns
        -------
        float, or list of float
            :math:`J^F_{start:stop}` with the game's (TRUE) follower cost; with
            a sequence of followers (``u_follower`` a sequence too) one cost per
            follower, :math:`J^j_{start:stop}`.

        Raises
        ------
        GameError
            If the bounds are out of range.
        """
        if self.has_follower_sequence:
            return [self._segment(cost, x, u, start, stop)  # type: ignore[return-value]
                    for cost, u in zip(self.followers, u_follower)]  # type: ignore[arg-type]
        return self._segment(self.follower, x, u_follower, start, stop)

    @staticmethod
    def _segment(cost: QuadraticCost, x: ArrayLike, u: ArrayLike, start: int,
                 stop: int | None) -> float:
        if start == 0 and stop is None:
            return cost.total(x, u)
        return cost.segment(x, u, start, stop)

    def check_belief(self, belief: QuadraticCost | None, name: str = "belief") -> QuadraticCost:
        """Return ``belief`` (default: the true follower) after checking it fits the game.

        Parameters
        ----------
        belief : QuadraticCost or None
            A follower model; None stands for the true follower ``self.follower``.
        name : str, optional
            The argument's name in error messages; default ``"belief"``.

        Returns
        -------
        QuadraticCost
            ``belief``, or ``self.follower`` when it is None.

        Raises
        ------
        GameError
            If ``belief`` is not a QuadraticCost, or its shapes or
            definiteness do not fit the game (n, m_F); the message names ``name``.
        """
        require_single_follower(self, "check_belief (use check_beliefs)")
        if belief is None:
            return self.follower
        if not isinstance(belief, QuadraticCost):
            raise GameError(f"{name} must be a QuadraticCost, got {type(belief).__name__}")
        belief.validate(name, self.n, self.m_follower)
        return belief

    def check_beliefs(self, belief: Any) -> tuple[QuadraticCost, ...]:
        """The followers' models the leader plans against, one per follower, checked.

        Parameters
        ----------
        belief : sequence of (QuadraticCost or None), or None
            One entry per follower, None standing for that TRUE follower;
            None altogether: every follower's truth.  For the two-player game
            a single QuadraticCost (or None) is accepted too.

        Returns
        -------
        tuple of QuadraticCost
            One per follower.

        Raises
        ------
        GameError
            If ``belief`` is not a sequence of k entries, or an entry does not
            fit its follower; the message names ``belief[j]``.
        """
        def entry(b: Any, name: str, m: int) -> QuadraticCost:
            if not isinstance(b, QuadraticCost):
                raise GameError(f"{name} must be a QuadraticCost or None, got "
                                f"{type(b).__name__}")
            b.validate(name, self.n, m)
            if self.n_followers > 1:
                require_plain(b, name, "a game with several followers")
            return b

        return per_follower(self, belief, entry)

    def check_x0(self, x0: ArrayLike) -> FloatArray:
        """Return ``x0`` as a finite vector of length n, or raise naming ``x0``.

        Parameters
        ----------
        x0 : array_like, shape (n,)
            Initial state; a scalar is accepted when n = 1.

        Returns
        -------
        ndarray, shape (n,)
            A new float64 vector.

        Raises
        ------
        GameError
            If ``x0`` is not numeric, has another number of entries than n, or
            has non-finite entries.
        """
        return as_vector(x0, "x0", self.n)


def _input_matrix(value: Any, name: str, n: int) -> FloatArray:
    """An input matrix of n rows (a 1-D sequence read as a column), read-only."""
    B = check_magnitude(as_matrix(value, name, column=True), name)
    check_rows(B, name, n)
    B.flags.writeable = False
    return B


def _follower_inputs(value: Any, k: int, n: int) -> tuple[FloatArray, ...]:
    """The followers' input matrices, one per follower, each of n rows."""
    if not isinstance(value, (list, tuple)):
        raise GameError(f"B_follower must be a sequence of {k} input matrices (one per "
                        f"follower, as follower is a sequence), got {type(value).__name__}")
    if len(value) != k:
        raise GameError(f"B_follower has {len(value)} entries but follower has {k}: one input "
                        "matrix per follower")
    return tuple(_input_matrix(B, f"B_follower[{j}]", n) for j, B in enumerate(value))


