"""The casadi backend: the followers' problems replaced by their KKT conditions, solved by IPOPT.

:mod:`.kkt` plans (:class:`~stackopt.backends.casadi.kkt.CasadiKKTBackend`,
with its starts, :mod:`.starts`, and the followers' responses at a fixed
plan, :mod:`.response`); :mod:`.nlp` builds a follower's system in symbols
and the two-player leader NLP, :mod:`.followers` the k-follower NLP,
:mod:`.checks` the convexity and second-order checks, :mod:`.solver` IPOPT's
calls, status and residuals, and :mod:`.sensitivity` the realized-cost
derivatives.
"""

from .kkt import CasadiKKTBackend

__all__ = ["CasadiKKTBackend"]
