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
        """Whether this backend can solve ``game`` under information ``info``."""
        ...

    def solve(
        self, game: Any, x0: ArrayLike, *, info: str, belief: Any = None, **options: Any
    ) -> Result:
        """Solve the game from ``x0``; the follower plays its true BR."""
        ...
