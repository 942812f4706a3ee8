"""The paper's App. C: a scalar FB game where the wrong belief b' beats b*."""

from __future__ import annotations

import numpy as np

from stackopt import LQGame, QuadraticCost

from . import Problem


def problem() -> Problem:
    """``x_{t+1} = 1.4 x_t + 1.7 u^L_t + 1.7 u^F_t``, T = 8, tau = 3, x0 = -5.6.

    Leader (Q, R) = (7, 16); true follower (4, 24); alternative belief
    b' = (29, 12), used on both segments.
    """
    game = LQGame(A=1.4, B_leader=1.7, B_follower=1.7, leader=QuadraticCost(7, 16),
                  follower=QuadraticCost(4, 24), horizon=8)
    return Problem(name="appendix_c", game=game, x0=np.array([-5.6]), info="feedback", tau=3,
                   alternative=QuadraticCost(29, 12),
                   description="Paper App. C: FSE, b' = (Q^F, R^F) = (29, 12) beats b*.")
