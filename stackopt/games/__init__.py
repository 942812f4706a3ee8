"""The games a user defines: :mod:`.lqgame`, :mod:`.convex`, :mod:`.nonlinear`, :mod:`.bilevel`.

The lowest layer of the library: the game types and their validation, no solver.
"""
