"""The LQ closed forms (numpy/scipy): the followers' responses, the OLSE and FSE recursions.

:mod:`.ops` (information structures, cost types, the small stacked
operations, the lifted form of linear and cross terms), :mod:`.algebra`
(factorizations with their conditioning), :mod:`.rollout` (trajectories and
residual checks), :mod:`.response` (one follower's best responses),
:mod:`.nash` (k followers' Nash response), :mod:`.open_loop` (the OLSE: the
TPBVP, its sweep and solves), :mod:`.feedback` (the FSE with one follower),
:mod:`.followers` (the OLSE and FSE with k followers), :mod:`.affine` (the
affine k-follower FSE, also of the iterated LQ steps) and :mod:`.reference`
(the independent reference, imported only by tests and certificates).
"""
