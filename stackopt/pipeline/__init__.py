"""What :func:`stackopt.solve` does with a plan: check, choose among starts, realize, grade.

:mod:`.follower_checks` (the game-level checks), :mod:`.starts` (multistart
ranked by the leader's anticipated cost), :mod:`.realize` and its
per-game-type modules (the TRUE followers' play) and :mod:`.grading`.
"""
