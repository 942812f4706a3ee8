"""The QP backend: the belief's best response as linear rows of the leader's QP (cvxpy + Clarabel).

:mod:`.backend` plans (:class:`~stackopt.backends.qp.backend.QPBackend`),
:mod:`.system` builds the stacked KKT rows, :mod:`.polish` solves them exactly on
an active set, :mod:`.compile` the compiled cvxpy problems and :mod:`.bilevel`
the quadratic static bilevel problems.
"""

from .backend import QPBackend, clear_cache

__all__ = ["QPBackend", "clear_cache"]
