"""The LQ closed forms (numpy/scipy), k followers as the general case.

:mod:`.ops` (information structures, cost types, the small stacked
operations, the lifted form of linear and cross terms, the per-backend cache
helper), :mod:`.algebra` (factorizations with their conditioning),
:mod:`.rollout` (trajectories and residual checks), :mod:`.response` (the
followers' open-loop best responses: one follower, k in Nash), :mod:`.tpbvp`
(the OLSE's boundary value problem: sweep, sparse solve, check),
:mod:`.olse` (the leader's OLSE against one or k followers), :mod:`.fse` (the
FSE and the followers' feedback responses), :mod:`.affine` (the affine
k-follower FSE, also of the iterated LQ steps) and :mod:`.reference` (the
independent reference, imported only by tests and certificates).
"""
