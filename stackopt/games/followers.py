"""What every game type shares about its followers: one follower is k = 1.

:class:`Followers` gives ``game.followers`` (always a tuple), ``n_followers``
and ``has_follower_sequence`` (whether results carry lists), and
``check()``, the checks of the followers a solve runs; :func:`per_follower`
reads a belief per follower.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from ..exceptions import GameError
from .validation import run_game_check


def per_follower(game: Any, belief: Any, entry: Callable[[Any, str, int], Any]
                 ) -> tuple[Any, ...]:
    """The per-follower beliefs of ``game`` (any kind), each checked by ``entry``.

    The checks every game shares: None is every TRUE follower; a two-player
    game also takes a single model; otherwise ``belief`` is a list or tuple
    with one entry per follower, None standing for that TRUE follower.
    ``entry(model, name, m_j)`` checks one given model (``name`` is
    ``"belief[j]"``) and returns it.
    """
    if belief is None:
        return tuple(game.followers)
    if not game.has_follower_sequence and not isinstance(belief, (list, tuple)):
        return (game.check_belief(belief),)
    if not isinstance(belief, (list, tuple)):
        raise GameError(f"belief must be a sequence with one entry per follower "
                        f"({game.n_followers}; None for a true follower), got "
                        f"{type(belief).__name__}")
    if len(belief) != game.n_followers:
        raise GameError(f"belief has {len(belief)} entries, expected one per follower "
                        f"({game.n_followers})")
    return tuple(truth if b is None else entry(b, f"belief[{j}]", m)
                 for j, (b, truth, m) in enumerate(zip(belief, game.followers,
                                                       game.m_followers)))


class Followers:
    """The follower accessors every game shares (the two-player game is k = 1).

    A game sets ``_sequence`` (whether ``follower`` was given as a sequence)
    at construction; ``follower`` is then the tuple of the followers' models.
    """

    follower: Any

    def _record_followers(self) -> int:
        """At construction: note whether ``follower`` is a sequence and store it as a tuple.

        Returns
        -------
        int
            k for a sequence of followers, 0 for the two-player game.

        Raises
        ------
        GameError
            For an empty sequence.
        """
        sequence = isinstance(self.follower, (list, tuple))
        object.__setattr__(self, "_sequence", sequence)
        if not sequence:
            return 0
        if not self.follower:
            raise GameError("follower is an empty sequence: a game needs at least one follower")
        object.__setattr__(self, "follower", tuple(self.follower))
        return len(self.follower)

    def _follower_name(self, j: int) -> str:
        """``"follower"`` for the single follower, ``"follower[j]"`` in a sequence."""
        return f"follower[{j}]" if self.has_follower_sequence else "follower"

    def check(self, x0: Any = None, belief: Any = None) -> Any:
        """Run the checks :func:`stackopt.solve` runs on the game, without solving.

        The game's data were validated at construction; this adds the checks
        that need the whole game: every follower model the solve would use
        (the TRUE followers and ``belief``) tested convex in its own controls
        at sampled points (:class:`~stackopt.pipeline.follower_checks.FollowerChecks`;
        exact quadratic data need no sampling), and for an LQ game with
        several followers the uniqueness of their Nash response.

        Parameters
        ----------
        x0 : array_like, shape (n,), optional
            The initial state the sampled states are centred on; default zeros.
        belief : optional
            The leader's belief, as for :func:`stackopt.solve`; default None (the truth).

        Returns
        -------
        GameCheck
            What was checked and what a solve can promise
            (:class:`stackopt.solving.GameCheck`).

        Raises
        ------
        GameError
            The error :func:`stackopt.solve` would raise for this game, ``x0``
            or ``belief`` before any backend runs.
        """
        return run_game_check(self, x0, belief)

    @property
    def has_follower_sequence(self) -> bool:
        """Whether the followers were given as sequences (results then carry lists)."""
        return bool(self._sequence)  # type: ignore[attr-defined]

    @property
    def n_followers(self) -> int:
        """The number k of followers (1 for the two-player game)."""
        return len(self.follower) if self.has_follower_sequence else 1

    @property
    def followers(self) -> tuple[Any, ...]:
        """The TRUE followers' models, one per follower (a 1-tuple for the two-player game)."""
        if self.has_follower_sequence:
            return tuple(self.follower)
        return (self.follower,)


def require_single_follower(game: Any, what: str) -> None:
    """Raise a GameError if ``game`` has its followers as a sequence of more than one.

    Parameters
    ----------
    game : object
        Any game; only :class:`~stackopt.LQGame` can have several followers.
    what : str
        The refusing function or backend, for the message.

    Raises
    ------
    GameError
        For a game given with a sequence of followers that ``what`` cannot take.
    """
    k = getattr(game, "n_followers", 1)
    if getattr(game, "has_follower_sequence", False) and k > 1:
        raise GameError(f"{what} does not take games with several followers yet (this game "
                        f"has {k}): solve it with backend='lq'")
    if getattr(game, "has_follower_sequence", False):
        raise GameError(f"{what} takes a single follower directly, not a one-element "
                        "sequence: pass game.single_follower()")
