"""The LQ closed forms (numpy/scipy): the followers' responses, the OLSE and FSE recursions.

:mod:`.algebra` (factorizations with their conditioning), :mod:`.core` (one
follower), :mod:`.followers` (k followers), :mod:`.affine` (the affine FSE of
the iterated LQ steps) and :mod:`.reference` (the independent reference,
imported only by tests and certificates).
"""
