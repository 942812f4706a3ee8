"""The games a user defines: LQ, convex, nonlinear and static bilevel, and their validation.

:mod:`.lqgame`, :mod:`.convex` (with :mod:`.player`), :mod:`.nonlinear`, :mod:`.bilevel`;
:mod:`.validation`, :mod:`.quadratic` and :mod:`.followers` are what they share.

The lowest layer of the library: the game types and their validation, no solver.
"""
