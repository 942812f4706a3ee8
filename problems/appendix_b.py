"""The paper's App. B: a scalar OL game where the wrong belief b' beats b*."""

from __future__ import annotations

import numpy as np

from stackopt import LQGame, QuadraticCost

from . import Problem


def problem() -> Problem:
    """``x_{t+1} = 1.7 x_t + 1.4 u^L_t + 0.5 u^F_t``, T = 5, tau = 3, x0 = 7.6.

    Leader (Q, R) = (16, 17); true follower (7, 19); alternative belief
    b' = (8, 9), used on both segments (b1 = b2 = b').
    """
    game = LQGame(A=1.7, B_leader=1.4, B_follower=0.5, leader=QuadraticCost(16, 17),
                  follower=QuadraticCost(7, 19), horizon=5)
    return Problem(name="appendix_b", game=game, x0=np.array([7.6]), info="open_loop", tau=3,
                   alternative=QuadraticCost(8, 9),
                   description="Paper App. B: OLSE, b' = (Q^F, R^F) = (8, 9) beats b*.")
