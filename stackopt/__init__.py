"""stackopt: dynamic Stackelberg games under follower-intention (belief) updates."""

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
from .inverse import FollowerFit, fit_follower
from .online import ContinuousEstimator
from .receding import RecedingHorizon
from .result import Problem, Result, SimulationResult, SolverStats, Status
from .sensitivity import parameter_names, sensitivity
from .simulate import simulate, simulate_belief_update, simulate_periodic
from .solving import solve

__version__ = "0.1.0"

_moved.install()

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
