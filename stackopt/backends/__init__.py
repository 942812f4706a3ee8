"""Backend registry, in preference order (cvxpy ``defines.py`` style), and what each solves.

Entries name their module lazily so that ``import stackopt`` never imports
casadi or cvxpy; availability is checked with :func:`importlib.util.find_spec`.
:func:`capabilities` asks every backend's
:meth:`~stackopt.backends.Backend.accepts` which game it solves under
which information structure, on a probe game of every kind.
"""

from __future__ import annotations

import importlib
import importlib.util
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..exceptions import BackendNotFound, did_you_mean
from .base import Backend


@dataclass(frozen=True)
class BackendEntry:
    """Where a backend lives and what it needs."""

    module: str
    cls: str
    required_modules: tuple[str, ...]
    extra: str

    def installed(self) -> bool:
        """Whether every required module can be imported (see :func:`_found`)."""
        return all(_found(mod) for mod in self.required_modules)

    def load(self) -> Backend:
        """Import the backend's module and return a fresh instance."""
        module = importlib.import_module(self.module)
        backend: Backend = getattr(module, self.cls)()
        return backend


_FOUND: set[str] = set()


def _found(module: str) -> bool:
    """Whether ``module`` can be imported.

    A module found is remembered (``solve`` asks on every call); one not found
    is looked up again next time, since it may have been installed meanwhile
    (``pip install`` in a running notebook).
    """
    if module in _FOUND:
        return True
    if importlib.util.find_spec(module) is None:
        return False
    _FOUND.add(module)
    return True


#: The backends by name, in preference order: ``solve(..., backend=None)`` takes the
#: first installed one that accepts the game.
REGISTRY: dict[str, BackendEntry] = {
    "lq": BackendEntry("stackopt.backends.lq", "LQBackend", (), ""),
    "ilq": BackendEntry("stackopt.backends.ilq", "ILQBackend", ("casadi",), "casadi"),
    "casadi": BackendEntry("stackopt.backends.casadi", "CasadiKKTBackend", ("casadi",),
                           "casadi"),
    "qp": BackendEntry("stackopt.backends.qp", "QPBackend", ("cvxpy", "clarabel"), "qp"),
    # last: a certified global solve can take exponential time (backend="global" asks for it)
    "global": BackendEntry("stackopt.backends.mip", "GlobalBackend", ("pyscipopt", "casadi"),
                           "global"),
}

_INSTANCES: dict[str, Backend] = {}


def available_backends() -> list[str]:
    """Names of the backends whose optional packages are installed, in preference order."""
    return [name for name, entry in REGISTRY.items() if entry.installed()]


def get_backend(backend: str | Backend) -> Backend:
    """Resolve a backend name (or pass an instance through).

    Instances loaded from the registry are cached: one per name.

    Parameters
    ----------
    backend : str or Backend
        A registry name (a key of :data:`REGISTRY`) or a backend instance,
        which is returned unchanged.

    Returns
    -------
    Backend
        The backend instance.

    Raises
    ------
    BackendNotFound
        For an unknown name, or a known one whose package is missing; the
        message lists the installed backends and the pip extra to install.
        Also for an argument that is neither a name nor a Backend instance.
    """
    if not isinstance(backend, str):
        if isinstance(backend, Backend):
            return backend
        raise BackendNotFound(
            f"backend must be a name or a Backend instance, got {type(backend).__name__}"
        )
    if backend in _INSTANCES:
        return _INSTANCES[backend]
    installed = ", ".join(available_backends())
    entry = REGISTRY.get(backend)
    if entry is None:
        raise BackendNotFound(
            f"unknown backend {backend!r}{did_you_mean(backend, REGISTRY)}; installed "
            f"backends: {installed}; "
            f"known backends: {', '.join(REGISTRY)}"
        )
    if not entry.installed():
        missing = [m for m in entry.required_modules if importlib.util.find_spec(m) is None]
        raise BackendNotFound(
            f"backend {backend!r} needs {', '.join(missing)}, which is not installed: "
            f"pip install 'stackopt[{entry.extra}]'; installed backends: {installed}"
        )
    if backend not in _INSTANCES:
        _INSTANCES[backend] = entry.load()
    return _INSTANCES[backend]


def backend_info(name: str) -> dict[str, Any]:
    """Registry facts of one backend (for error messages and docs).

    Parameters
    ----------
    name : str
        A registry name (a key of :data:`REGISTRY`).

    Returns
    -------
    dict
        ``"module"`` (str, where the backend class lives), ``"requires"``
        (tuple of str, its required modules), ``"extra"`` (str, the pip
        extra) and ``"installed"`` (bool, whether the modules are importable).

    Raises
    ------
    KeyError
        For a name that is not in the registry.
    """
    entry = REGISTRY[name]
    return {"module": entry.module, "requires": entry.required_modules, "extra": entry.extra,
            "installed": entry.installed()}


# -- which backend solves which game: the table asked of the backends themselves.
# One small probe game of every kind the library defines (the structure a
# backend's ``accepts`` looks at) is offered to every registered backend under
# each information structure; the README, the backends guide and the error of
# ``solve`` when no backend accepts a game all read this one table.

INFOS = ("open_loop", "feedback")


@dataclass(frozen=True)
class Capability:
    """One row of :func:`capabilities`: a kind of game and the backends that accept it.

    Attributes
    ----------
    game : str
        The game's class name (``"LQGame"``, ``"ConvexGame"``,
        ``"NonlinearGame"`` or ``"Bilevel"``).
    structure : str
        What the probe game of the row has that the backends look at (its
        players' costs and constraints), in words.
    followers : str
        ``"1"`` or ``"k"`` (a sequence of followers in Nash among themselves).
    open_loop, feedback : tuple of str
        The registered backends that accept the game under that information
        structure, in registry order: ``solve(..., backend=None)`` picks the
        first one installed.  A static :class:`~stackopt.Bilevel` problem is
        solved under ``"open_loop"`` (its one stage).
    """

    game: str
    structure: str
    followers: str
    open_loop: tuple[str, ...]
    feedback: tuple[str, ...]

    def backends(self, info: str) -> tuple[str, ...]:
        """The backends of this row under ``info`` (``"open_loop"`` or ``"feedback"``)."""
        return self.open_loop if info == "open_loop" else self.feedback


def _lq(k: int) -> Any:
    """A stable scalar LQ game of horizon 2 with ``k`` followers (k = 1: a plain one)."""
    from ..games.lqgame import LQGame
    from ..games.quadratic import QuadraticCost

    cost = QuadraticCost(np.eye(1), np.eye(1))
    one = np.ones((1, 1))
    followers: dict[str, Any] = ({"B_follower": one, "follower": cost} if k == 1
                                 else {"B_follower": [one] * k, "follower": [cost] * k})
    return LQGame(A=0.5 * np.eye(1), B_leader=one, leader=cost, horizon=2,
                  **followers)


def _bounded(k: int) -> Any:
    """The LQ game as a ConvexGame whose leader has input bounds."""
    return _lq(k).to_convex(leader={"u_lower": [-1.0], "u_upper": [1.0]})


def _general(k: int) -> Any:
    """The LQ game as a ConvexGame whose follower(s) have a convex callable inequality."""
    def disc(x: Any, u: Any, t: int) -> Any:
        return u[0] ** 2 - 1.0

    rows = {"inequalities": disc}
    return _lq(k).to_convex(follower=rows if k == 1 else [rows] * k)


def _nonlinear(k: int) -> Any:
    """The convex game with callable inequalities as a NonlinearGame."""
    from ..games.nonlinear import NonlinearGame

    return NonlinearGame.from_convex(_general(k))


def _bilevel_qp(k: int) -> Any:
    """A Bilevel problem with a quadratic lower level and one affine equality."""
    from ..games.bilevel import Bilevel

    return Bilevel(1, 1, lambda x, y: (x[0] - 1) ** 2 + y[0] ** 2, lambda x, y: y[0] ** 2,
                   follower_equalities=lambda x, y: y[0] - x[0])


def _bilevel_general(k: int) -> Any:
    """A Bilevel problem whose lower level has an inequality."""
    from ..games.bilevel import Bilevel

    return Bilevel(1, 1, lambda x, y: (x[0] - 1) ** 2 + y[0] ** 2, lambda x, y: y[0] ** 2,
                   follower_constraints=lambda x, y: x[0] - y[0])


#: The probe games, one per row: (class name, structure in words, k values, builder).
PROBES: tuple[tuple[str, str, tuple[int, ...], Callable[[int], Any]], ...] = (
    ("LQGame", "QuadraticCost players, unconstrained", (1, 2), _lq),
    ("ConvexGame", "quadratic players, the leader's bounds or LinearConstraint rows", (1, 2),
     _bounded),
    ("ConvexGame", "convex costs, callable inequalities or equalities", (1, 2), _general),
    ("NonlinearGame", "nonlinear dynamics", (1, 2), _nonlinear),
    ("Bilevel", "static; quadratic lower level with equalities only", (1,), _bilevel_qp),
    ("Bilevel", "static; convex lower level with inequalities", (1,), _bilevel_general),
)


def capabilities(backends: list[str] | None = None) -> list[Capability]:
    """Which backend accepts which game under which information structure.

    Every probe game of :data:`PROBES` (each kind of game, with one follower
    and with a sequence of followers) is offered to each backend's
    :meth:`~stackopt.backends.Backend.accepts` under ``"open_loop"``
    and ``"feedback"``.  The probes are built with CasADi, so the table
    needs it (``stackopt[casadi]``).

    Parameters
    ----------
    backends : list of str, optional
        Registry names to ask, in registry order; default None: every
        installed backend (:func:`~stackopt.available_backends`).

    Returns
    -------
    list of Capability
        One row per probe game, in the order of :data:`PROBES`.

    Raises
    ------
    BackendNotFound
        If a name is unknown or its package is missing.

    Examples
    --------
    >>> from stackopt.backends import capabilities
    >>> row = capabilities()[0]
    >>> row.game, row.followers, row.open_loop[0], row.feedback[0]
    ('LQGame', '1', 'lq', 'lq')
    """
    names = available_backends() if backends is None else [b for b in REGISTRY if b in backends]
    impls = [(name, get_backend(name)) for name in names]
    rows = []
    for game_name, structure, ks, build in PROBES:
        for k in ks:
            game = build(k)
            able = {info: tuple(name for name, impl in impls if impl.accepts(game, info))
                    for info in INFOS}
            rows.append(Capability(game_name, structure, "1" if k == 1 else "k",
                                   able["open_loop"], able["feedback"]))
    return rows


def capability_table(rows: list[Capability] | None = None) -> str:
    """The rows of :func:`capabilities` as a Markdown table (the README's, the guide's).

    Parameters
    ----------
    rows : list of Capability, optional
        Default None: :func:`capabilities` of every installed backend.

    Returns
    -------
    str
        A Markdown table, one line per row, ending with a newline; a cell
        lists the accepting backends in registry order (``backend=None``
        picks the first), ``-`` when none does.
    """
    rows = capabilities() if rows is None else rows
    lines = ["| game | structure | followers | open loop | feedback |", "|---|---|---|---|---|"]
    for row in rows:
        cells = [", ".join(f"`{b}`" for b in row.backends(info)) or "-" for info in INFOS]
        lines.append(f"| `{row.game}` | {row.structure} | {row.followers} | "
                     f"{cells[0]} | {cells[1]} |")
    return "\n".join(lines) + "\n"


def solvers_of(game: Any, rows: list[Capability] | None = None) -> str:
    """Which backends solve a game of this class, by information structure, in words.

    For the error of :func:`stackopt.solve` when the backend asked for (or
    every installed one) does not accept a game.

    Parameters
    ----------
    game : object
        The game that was refused.
    rows : list of Capability, optional
        Default None: :func:`capabilities` of every installed backend.

    Returns
    -------
    str
        E.g. ``"a NonlinearGame is solved by casadi (open loop), ilq
        (feedback)"``, by the number of followers of ``game``; empty for a
        class no row describes.
    """
    if rows is None:
        if importlib.util.find_spec("casadi") is None:  # the probes need it: no table, no hint
            return ""
        rows = capabilities()
    name = type(game).__name__
    k = "k" if getattr(game, "has_follower_sequence", False) else "1"
    parts = []
    for info in INFOS:
        able = {b for row in rows if row.game == name and row.followers == k
                for b in row.backends(info)}
        if able:
            parts.append(f"{', '.join(b for b in REGISTRY if b in able)} "
                         f"({info.replace('_', ' ')})")
    if not parts:
        return ""
    article = "an" if name[0] in "AEIOU" else "a"
    return f"{article} {name} is solved by {'; '.join(parts)}"


__all__ = ["PROBES", "REGISTRY", "Backend", "Capability", "available_backends", "backend_info",
           "capabilities", "capability_table", "get_backend", "solvers_of"]
