"""Backend registry, in preference order (cvxpy ``defines.py`` style).

Entries name their module lazily so that ``import stackopt`` never imports
casadi or cvxpy; availability is checked with :func:`importlib.util.find_spec`.
"""

from __future__ import annotations

import importlib
import importlib.util
from dataclasses import dataclass
from typing import Any

from ..exceptions import BackendNotFound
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
            f"unknown backend {backend!r}; installed backends: {installed}; "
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


__all__ = ["REGISTRY", "Backend", "available_backends", "backend_info", "get_backend"]
