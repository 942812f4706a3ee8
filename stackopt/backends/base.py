"""The backend protocol: what every solver backend provides."""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

from numpy.typing import ArrayLike

from ..result import Result


@runtime_checkable
class Backend(Protocol):
    """A solver backend (scipy's callable ``method``, qpsolvers' solver entry).

    Attributes
    ----------
    name : str
        Registry name, e.g. ``"lq"``.
    required_modules : tuple of str
        Importable modules the backend needs (checked with ``find_spec``).
    extra : str
        The pip extra that installs them (``pip install stackopt[extra]``).
    """

    name: str
    required_modules: tuple[str, ...]
    extra: str

    def accepts(self, game: Any, info: str) -> bool:
        """Whether this backend can solve ``game`` under information ``info``.

        Parameters
        ----------
        game : object
            The game (e.g. an :class:`~stackopt.LQGame` or a ``ConvexGame``).
        info : str
            The information structure, ``"open_loop"`` or ``"feedback"``.

        Returns
        -------
        bool
            True iff :meth:`solve` handles this kind of game under ``info``.
        """
        ...

    def solve(
        self, game: Any, x0: ArrayLike, *, info: str, belief: Any = None, **options: Any
    ) -> Result:
        """Solve the game from ``x0``; the follower plays its true BR.

        Parameters
        ----------
        game : object
            A game this backend :meth:`accepts`; its ``follower`` is the TRUE
            follower cost.
        x0 : array_like, shape (n,)
            Initial state.
        info : str
            The information structure, ``"open_loop"`` or ``"feedback"``.
        belief : object, optional
            The follower model the leader optimizes against, of the same kind
            as ``game.follower``; default None: the true follower.
        **options
            Backend-specific options, passed through unchanged.

        Returns
        -------
        Result
            The realized play; a failed solve returns a non-ok status (and
            warns) instead of raising.

        Raises
        ------
        GameError
            For a malformed game, ``x0``, ``belief`` or option.
        """
        ...
