"""stackopt: dynamic Stackelberg games under follower-intention (belief) updates."""

import sys as _sys
import types as _types
from typing import TYPE_CHECKING
from typing import Any as _Any

from . import _moved

if TYPE_CHECKING:  # the names below are imported when first used (a command, say the
    # Monte Carlo study, then loads only the modules it needs)
    from .backends import available_backends
    from .estimation import MMAE, JointMMAE
    from .exceptions import (
        BackendError,
        BackendNotFound,
        GameError,
        InaccurateSolutionWarning,
        NashNotUnique,
        ReplanFailed,
        StackoptError,
        StackoptWarning,
    )
    from .games.bilevel import Bilevel
    from .games.convex import ConvexGame
    from .games.lqgame import LQGame
    from .games.nonlinear import NonlinearGame
    from .games.player import LinearConstraint, PlayerModel
    from .games.quadratic import QuadraticCost
    from .inverse import FollowerFit, fit_follower
    from .online import ContinuousEstimator
    from .receding import RecedingHorizon
    from .result import Problem, Result, SimulationResult, SolverStats, Status
    from .sensitivity import parameter_names, sensitivity
    from .simulate import simulate, simulate_belief_update, simulate_periodic
    from .solving import solve

__version__ = "0.1.0"

#: Where each public name lives: imported by ``__getattr__`` when first used.
_EXPORTS: dict[str, str] = {
    "available_backends": ".backends",
    "MMAE": ".estimation",
    "JointMMAE": ".estimation",
    "BackendError": ".exceptions",
    "BackendNotFound": ".exceptions",
    "GameError": ".exceptions",
    "InaccurateSolutionWarning": ".exceptions",
    "NashNotUnique": ".exceptions",
    "ReplanFailed": ".exceptions",
    "StackoptError": ".exceptions",
    "StackoptWarning": ".exceptions",
    "Bilevel": ".games.bilevel",
    "ConvexGame": ".games.convex",
    "LQGame": ".games.lqgame",
    "NonlinearGame": ".games.nonlinear",
    "LinearConstraint": ".games.player",
    "PlayerModel": ".games.player",
    "QuadraticCost": ".games.quadratic",
    "FollowerFit": ".inverse",
    "fit_follower": ".inverse",
    "ContinuousEstimator": ".online",
    "RecedingHorizon": ".receding",
    "Problem": ".result",
    "Result": ".result",
    "SimulationResult": ".result",
    "SolverStats": ".result",
    "Status": ".result",
    "parameter_names": ".sensitivity",
    "sensitivity": ".sensitivity",
    "simulate": ".simulate",
    "simulate_belief_update": ".simulate",
    "simulate_periodic": ".simulate",
    "solve": ".solving",
}

_moved.install()


class _Package(_types.ModuleType):
    """The package module: a public function keeps its name over a submodule of that name.

    Importing ``stackopt.simulate`` (the module) would bind the package attribute
    ``simulate`` to it; the public name is the function ``simulate`` (and
    ``sensitivity`` likewise), as the eager imports used to leave it.
    """

    def __setattr__(self, name: str, value: _Any) -> None:
        if name in _EXPORTS and isinstance(value, _types.ModuleType):
            return
        super().__setattr__(name, value)


_sys.modules[__name__].__class__ = _Package


def __getattr__(name: str) -> _Any:
    """A public name (or a submodule) of the package, imported when first used."""
    import importlib

    module = _EXPORTS.get(name)
    if module is None:
        try:
            return importlib.import_module(f"{__name__}.{name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"{__name__}.{name}":
                raise
            raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None
    value = getattr(importlib.import_module(module, __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    """The public names with the ones already loaded."""
    return sorted(set(globals()) | set(__all__))


__all__ = [
    "BackendError",
    "BackendNotFound",
    "Bilevel",
    "ContinuousEstimator",
    "ConvexGame",
    "FollowerFit",
    "GameError",
    "InaccurateSolutionWarning",
    "JointMMAE",
    "LQGame",
    "LinearConstraint",
    "MMAE",
    "NashNotUnique",
    "NonlinearGame",
    "PlayerModel",
    "Problem",
    "QuadraticCost",
    "RecedingHorizon",
    "ReplanFailed",
    "Result",
    "SimulationResult",
    "SolverStats",
    "StackoptError",
    "StackoptWarning",
    "Status",
    "available_backends",
    "fit_follower",
    "parameter_names",
    "sensitivity",
    "simulate",
    "simulate_belief_update",
    "simulate_periodic",
    "solve",
]
