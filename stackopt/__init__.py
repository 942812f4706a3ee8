"""stackopt: dynamic Stackelberg games under follower-intention (belief) updates.

The names of :mod:`stackopt.inverse`, :mod:`stackopt.online`,
:mod:`stackopt.receding` and :mod:`stackopt.sensitivity` are imported when first
used (:pep:`562`): they bring in the CasADi layers of the backends, which
``stackopt reproduce`` and most sessions never need (a third of the import
time of ``stackopt``).
"""

import importlib
import sys
import types
from typing import TYPE_CHECKING, Any

from . import _moved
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
from .result import Problem, Result, SimulationResult, SolverStats, Status
from .simulate import simulate, simulate_belief_update, simulate_periodic
from .solving import solve

__version__ = "0.1.0"

if TYPE_CHECKING:
    from .inverse import FollowerFit, fit_follower
    from .online import ContinuousEstimator
    from .receding import RecedingHorizon
    from .sensitivity import parameter_names, sensitivity

_moved.install()

#: The names imported on first use, by the module that holds each.
LAZY = {"FollowerFit": "stackopt.inverse", "fit_follower": "stackopt.inverse",
        "ContinuousEstimator": "stackopt.online", "RecedingHorizon": "stackopt.receding",
        "parameter_names": "stackopt.sensitivity", "sensitivity": "stackopt.sensitivity"}


def __getattr__(name: str) -> Any:
    """A name of :data:`LAZY`, from its module (imported at the first access)."""
    module = LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'stackopt' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)


def __dir__() -> list[str]:
    """The package's names, the lazy ones included."""
    return sorted(set(globals()) | set(LAZY))


class _Package(types.ModuleType):
    """The package, whose ``sensitivity`` is always the function.

    Importing the subpackage :mod:`stackopt.sensitivity` binds it as the
    package's attribute of that name; this property keeps the function there
    (as the eager ``from .sensitivity import sensitivity`` did).
    """

    @property
    def sensitivity(self) -> Any:
        return importlib.import_module("stackopt.sensitivity").sensitivity

    @sensitivity.setter
    def sensitivity(self, value: Any) -> None:
        pass  # the import system binding the subpackage: the function stays


sys.modules[__name__].__class__ = _Package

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
