"""The former names of modules and functions, kept importable with a warning.

``import stackopt.lqcore`` (or ``from stackopt.play import realize``) still
works: a finder on :data:`sys.meta_path` answers for each former name with a
module that forwards every attribute to the module(s) now holding it, and
warns with a :class:`DeprecationWarning` naming the new place.  Nothing in the
library imports a former name.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import sys
import types
import warnings
from typing import Any

#: Former module -> the module(s) that now hold its names, searched in order.
MOVED: dict[str, tuple[str, ...]] = {
    "stackopt.game": ("stackopt.games.lqgame",),
    "stackopt.convex": ("stackopt.games.convex",),
    "stackopt.nonlinear": ("stackopt.games.nonlinear",),
    "stackopt.bilevel": ("stackopt.games.bilevel",),
    "stackopt.lqalgebra": ("stackopt.lq.algebra",),
    "stackopt.lqcore": ("stackopt.lq.ops", "stackopt.lq.rollout", "stackopt.lq.response",
                        "stackopt.lq.tpbvp", "stackopt.lq.olse", "stackopt.lq.fse"),
    "stackopt.lqfollowers": ("stackopt.lq.response", "stackopt.lq.olse", "stackopt.lq.fse",
                             "stackopt.lq.ops", "stackopt.lq.algebra"),
    "stackopt.lqaffine": ("stackopt.lq.affine", "stackopt.lq.fse"),
    "stackopt.lq.affine_step": ("stackopt.lq.affine",),
    "stackopt.lqreference": ("stackopt.lq.reference",),
    "stackopt.play": ("stackopt.pipeline.realize", "stackopt.pipeline.realize_convex",
                      "stackopt.pipeline.realize_feedback", "stackopt.pipeline.grading",
                      "stackopt.residuals", "stackopt.residuals.lq",
                      "stackopt.residuals.general", "stackopt.strategy"),
    "stackopt.play_convex": ("stackopt.pipeline.realize_convex",),
    "stackopt.play_feedback": ("stackopt.pipeline.realize_feedback",),
    "stackopt.grading": ("stackopt.pipeline.grading",),
    "stackopt.follower_checks": ("stackopt.pipeline.follower_checks",),
    "stackopt.starts": ("stackopt.pipeline.starts",),
    "stackopt.backends.casadi_kkt": ("stackopt.backends.casadi.kkt",
                                     "stackopt.backends.casadi.starts",
                                     "stackopt.backends.casadi.response",
                                     "stackopt.backends.casadi.solver"),
    "stackopt.backends.casadi_nlp": ("stackopt.backends.casadi.nlp",
                                     "stackopt.backends.casadi.checks",
                                     "stackopt.backends.casadi.solver"),
    "stackopt.backends.casadi_followers": ("stackopt.backends.casadi.followers",
                                           "stackopt.backends.casadi.nash",
                                           "stackopt.backends.casadi.response"),
    "stackopt.backends.casadi_sensitivity": ("stackopt.backends.casadi.sensitivity",),
    "stackopt.backends.ilq_iteration": ("stackopt.backends.ilq.iteration",
                                        "stackopt.backends.ilq.derivatives",
                                        "stackopt.backends.ilq.starts"),
    "stackopt.backends.ilq_followers": ("stackopt.backends.ilq.backend",),
    "stackopt.backends.qp_system": ("stackopt.backends.qp.system", "stackopt.backends.qp.polish"),
    "stackopt.backends.qp_compile": ("stackopt.backends.qp.compile",),
    "stackopt.backends.qp_bilevel": ("stackopt.backends.qp.bilevel",),
}


#: Names moved out of a module that still exists: module -> {name: its new module}.
MOVED_NAMES: dict[str, dict[str, str]] = {
    "stackopt.sweep": {name: "stackopt.cli.reproduce" for name in (
        "default_problem", "reproduce", "reproduce_cli", "study_problem", "write_outputs")},
    "stackopt.search": {"search_cli": "stackopt.cli.search"},
}


def moved_attribute(module: str, name: str) -> Any:
    """A module's ``__getattr__`` for the names it no longer holds (:data:`MOVED_NAMES`).

    Raises
    ------
    AttributeError
        For a name that never was there.
    """
    target = MOVED_NAMES.get(module, {}).get(name)
    if target is None:
        raise AttributeError(f"module {module!r} has no attribute {name!r}")
    warnings.warn(f"{module}.{name} is now {target}.{name}; the former name will be removed",
                  DeprecationWarning, stacklevel=3)
    return getattr(importlib.import_module(target), name)


class _Forward(types.ModuleType):
    """A former module: every attribute is looked up in the modules now holding it."""

    _targets: tuple[str, ...]

    def __getattr__(self, name: str) -> Any:
        for target in self._targets:
            module = importlib.import_module(target)
            if hasattr(module, name):
                return getattr(module, name)
        raise AttributeError(f"module {self.__name__!r} (now {', '.join(self._targets)}) "
                             f"has no attribute {name!r}")

    def __dir__(self) -> list[str]:
        return sorted({n for t in self._targets for n in dir(importlib.import_module(t))})


class _Loader(importlib.abc.Loader):
    def create_module(self, spec: importlib.machinery.ModuleSpec) -> types.ModuleType:
        module = _Forward(spec.name)
        module._targets = MOVED[spec.name]
        return module

    def exec_module(self, module: types.ModuleType) -> None:
        warnings.warn(f"{module.__name__} is now {' and '.join(MOVED[module.__name__])}; "
                      "the former name will be removed", DeprecationWarning, stacklevel=2)


class _Finder(importlib.abc.MetaPathFinder):
    def find_spec(self, fullname: str, path: Any = None,
                  target: Any = None) -> importlib.machinery.ModuleSpec | None:
        if fullname in MOVED:
            return importlib.machinery.ModuleSpec(fullname, _Loader())
        return None


def install() -> None:
    """Put the finder on :data:`sys.meta_path` (once)."""
    if not any(isinstance(f, _Finder) for f in sys.meta_path):
        sys.meta_path.append(_Finder())
