"""The ilq backend: feedback Stackelberg equilibria of nonlinear games by iterated LQ steps.

:mod:`.backend` plans (:class:`~stackopt.backends.ilq.backend.ILQBackend`),
:mod:`.iteration` is the fixed-point iteration and its line search,
:mod:`.derivatives` the linearized dynamics and quadratized costs, and
:mod:`.starts` where the iteration starts (warm starts, guessed plans); k
followers are the general case, their controls stacked.
"""

from .backend import ILQBackend

__all__ = ["ILQBackend"]
