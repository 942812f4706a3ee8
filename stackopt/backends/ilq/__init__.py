"""The ilq backend: feedback Stackelberg equilibria of nonlinear games by iterated LQ steps.

:mod:`.backend` plans (:class:`~stackopt.backends.ilq.backend.ILQBackend`),
:mod:`.iteration` is the fixed-point iteration and :mod:`.followers` the
k-follower stage responses.
"""

from .backend import ILQBackend

__all__ = ["ILQBackend"]
