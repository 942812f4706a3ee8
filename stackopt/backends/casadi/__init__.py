"""The casadi backend: the follower's problem replaced by its KKT conditions, solved by IPOPT.

:mod:`.kkt` plans (:class:`~stackopt.backends.casadi.kkt.CasadiKKTBackend`),
:mod:`.nlp` builds the leader's NLP and the follower's system, :mod:`.followers`
the k-follower formulation and :mod:`.sensitivity` the realized-cost derivatives.
"""

from .kkt import CasadiKKTBackend

__all__ = ["CasadiKKTBackend"]
