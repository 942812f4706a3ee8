"""Named problems: the paper's examples, installed as ``stackopt.problems``.

The folder ``problems/`` of the repository is mapped onto the subpackage
``stackopt.problems`` by ``[tool.setuptools.package-dir]`` in pyproject.toml:
after any install (editable or not) ``from stackopt.problems import get``
works, and no generic top-level name ``problems`` lands in site-packages.

Each problem module defines ``problem() -> Problem``.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from stackopt.exceptions import GameError, did_you_mean

#: Registered problem names -> module (relative to this package).
NAMES = ("appendix_b", "appendix_c", "collision_avoidance", "collision_two_drivers",
         "collision_unicycle")


@dataclass(frozen=True, eq=False)
class Problem:
    """A named game instance.

    Attributes
    ----------
    name : str
    game : LQGame or ConvexGame
        The game with the TRUE follower.
    x0 : ndarray
        Initial state.
    info : str
        The information structure the example is about.
    tau : int
        The update time of the example.
    alternative : Any
        The paper's alternative belief b' (a follower model).
    description : str
    extras : dict
        Anything else the example defines (e.g. the follower models).
    """

    name: str
    game: Any
    x0: Any
    info: str
    tau: int
    alternative: Any
    description: str = ""
    extras: dict[str, Any] = field(default_factory=dict)


def _checked(prob: Any, source: str) -> Problem:
    """``prob`` if it is a :class:`Problem`, else a GameError naming the source."""
    if not isinstance(prob, Problem):
        raise GameError(f"problem {source}: problem() must return stackopt.problems.Problem, "
                        f"got {type(prob).__name__}")
    return prob


def get(name_or_path: str) -> Problem:
    """A registered problem by name, or the ``problem()`` of a Python file at a path.

    Parameters
    ----------
    name_or_path : str
        A name in :data:`NAMES`, or the path of a ``.py`` file that defines
        ``problem() -> Problem`` (the file is imported as a module).

    Returns
    -------
    Problem
        What the module's ``problem()`` returns.

    Raises
    ------
    GameError
        For an unknown name (that is no ``.py`` file either), a file that
        cannot be imported, or a file that defines no ``problem()``.
    """
    if name_or_path in NAMES:
        module = importlib.import_module(f"{__name__}.{name_or_path}")
        return _checked(module.problem(), name_or_path)
    path = Path(name_or_path)
    if path.suffix == ".py" and path.is_file():
        spec = importlib.util.spec_from_file_location(f"_stackopt_user_{path.stem}", path)
        if spec is None or spec.loader is None:
            raise GameError(f"problem file {path} cannot be imported")
        module = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = module
        spec.loader.exec_module(module)
        if not callable(getattr(module, "problem", None)):
            raise GameError(f"problem file {path} defines no function problem()")
        return _checked(module.problem(), str(path))
    raise GameError(f"unknown problem {name_or_path!r}{did_you_mean(name_or_path, NAMES)}: "
                    f"use one of {', '.join(NAMES)} or the path of a .py file that defines "
                    "problem()")


__all__ = ["NAMES", "Problem", "get"]
