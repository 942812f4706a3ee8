r"""Collision avoidance with two human drivers: one leader, two followers in Nash.

The paper's Sec. V scenario (:mod:`stackopt.problems.collision_avoidance`)
with a second human driver.  The state is
:math:`x = [x^L; x^1; x^2; r^L; r^1; r^2] \in \mathbb{R}^{12}` with
:math:`x^i = [p^i; v^i]` (position, velocity) double integrators and
references :math:`r^i_{t+1} = \sigma r^i_t`:

.. math::

    A = \mathrm{blkdiag}(D, D, D, \sigma I_6), \quad
    D = \begin{bmatrix} 1 & 1 \\ 0 & 1 \end{bmatrix},

each player pushing its own double integrator (:math:`B^i = [0.5, 1]^\top`
in its own block).  Every 2x2 block below is diagonal; W, :math:`C_L`,
:math:`\varepsilon`, :math:`\delta_L`, :math:`C_F`, :math:`\alpha`,
:math:`\delta_F` are the one-driver problem's values.

* Leader: tracks its reference and keeps away from both drivers,
  :math:`(x^L - r^L)^\top W (x^L - r^L) + \sum_{j=1,2} (2 x^{L\top} C_L x^j
  + \varepsilon\, x^{j\top} x^j)`, plus :math:`x^{L\top} \delta_L x^L`.  Per
  coordinate the matrix on :math:`(x^L, x^1, x^2, r^L)` is PSD iff
  :math:`Q^{L1} \ge W + 2 C_L^2/\varepsilon` (Schur complement):
  :math:`Q^{L1} = W + 2 C_L^2/\varepsilon + \delta_L`.
* Driver j, intention T, I or A towards the LEADER, as the one-driver
  follower of that name with :math:`x^F \to x^j`, :math:`r^F \to r^j`; and,
  whatever its intention, a mild wish to stay apart from the other driver
  k: :math:`2 x^{j\top} C_D x^k + \beta\, x^{k\top} x^k`, with
  :math:`C_D = \mathrm{diag}(0.3, 0.05)`, :math:`\beta = 0.6`, and
  :math:`C_D^2/\beta + \delta_D` added to its own block (PSD by the same
  Schur argument, :math:`\delta_D = \mathrm{diag}(0.02, 0.005)`).  This term
  is what couples the drivers' Nash equilibrium: without it each driver's
  best response would not depend on the other's controls.
* :math:`R = 1` for every player; terminal weights equal the stage weights.

Drivers are numbered 1 and 2 here (:func:`driver_cost`, :func:`driver_models`);
in the game they are followers 0 and 1.  The belief experiment
(notebooks/06_two_followers): both drivers avoid (A); the leader may believe
any of T, I, A for each (:func:`belief_pairs`, :func:`beliefs`).  A test
checks every matrix is PSD and that the followers' Nash response is unique
(open loop and feedback, every true pair).
"""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np
from numpy.typing import NDArray

from stackopt import LQGame, QuadraticCost
from stackopt.exceptions import GameError

from . import Problem
from .collision_avoidance import (
    ALPHA,
    C_FOLLOWER,
    C_LEADER,
    DELTA_FOLLOWER,
    DELTA_LEADER,
    EPSILON,
    HORIZON,
    MODEL_NAMES,
    R_FOLLOWER,
    R_LEADER,
    W,
    check_sigma,
)

FloatArray = NDArray[np.float64]

C_DRIVERS = np.diag([0.3, 0.05])   # a driver's same-side penalty towards the other driver
BETA = 0.6                         # its weight on the other driver's state
DELTA_DRIVERS = np.diag([0.02, 0.005])  # margin inside the PSD cone (Schur complement)

_D = np.array([[1.0, 1.0], [0.0, 1.0]])
_B = np.array([[0.5], [1.0]])
#: A name for each of the 12 states, in order.
STATE_NAMES = ("p_L", "v_L", "p_1", "v_1", "p_2", "v_2",
               "rp_L", "rv_L", "rp_1", "rv_1", "rp_2", "rv_2")
#: Block index of each 2-vector in the state: leader, drivers 1 and 2, their references.
_XL, _X1, _X2, _RL, _R1, _R2 = range(6)


def _assemble(blocks: dict[tuple[int, int], FloatArray]) -> FloatArray:
    """A symmetric 12x12 matrix from its upper 2x2 blocks ``{(i, j): block}``, i <= j."""
    Q = np.zeros((12, 12))
    for (i, j), block in blocks.items():
        Q[2 * i:2 * i + 2, 2 * j:2 * j + 2] += block
        if i != j:
            Q[2 * j:2 * j + 2, 2 * i:2 * i + 2] += block.T
    return Q


def dynamics(sigma: float) -> tuple[FloatArray, FloatArray, list[FloatArray]]:
    r"""``(A, B_leader, [B_1, B_2])`` for the reference decay ``sigma`` in (0, 1].

    Parameters
    ----------
    sigma : float
        The references' decay :math:`r_{t+1} = \sigma r_t`.

    Returns
    -------
    A : ndarray, shape (12, 12)
    B_leader : ndarray, shape (12, 1)
    B_followers : list of two ndarray, shape (12, 1)

    Raises
    ------
    GameError
        If ``sigma`` is not a finite number in (0, 1].
    """
    s = check_sigma(sigma)
    A = np.zeros((12, 12))
    for i in (_XL, _X1, _X2):
        A[2 * i:2 * i + 2, 2 * i:2 * i + 2] = _D
    A[6:, 6:] = s * np.eye(6)

    def push(i: int) -> FloatArray:
        B = np.zeros((12, 1))
        B[2 * i:2 * i + 2] = _B
        return B

    return A, push(_XL), [push(_X1), push(_X2)]


def leader_cost() -> QuadraticCost:
    """The leader's cost: track :math:`r^L`, stay apart from both drivers.

    Returns
    -------
    QuadraticCost
    """
    eps = EPSILON * np.eye(2)
    blocks = {(_XL, _XL): W + 2 * C_LEADER @ C_LEADER / EPSILON + DELTA_LEADER,
              (_XL, _RL): -W, (_RL, _RL): W,
              (_XL, _X1): C_LEADER, (_X1, _X1): eps, (_XL, _X2): C_LEADER, (_X2, _X2): eps}
    return QuadraticCost(_assemble(blocks), R_LEADER)


def driver_cost(j: int, name: str) -> QuadraticCost:
    """Driver ``j`` (1 or 2) with intention ``name`` (T, I or A) towards the leader.

    Parameters
    ----------
    j : {1, 2}
    name : {"T", "I", "A"}

    Returns
    -------
    QuadraticCost

    Raises
    ------
    GameError
        For another ``j`` or ``name``.
    """
    if isinstance(j, bool) or j not in (1, 2):
        raise GameError(f"driver j must be 1 or 2, got {j!r}")
    me, other = (_X1, _X2) if j == 1 else (_X2, _X1)
    ref = _R1 if j == 1 else _R2
    apart = {(min(me, other), max(me, other)): C_DRIVERS, (other, other): BETA * np.eye(2),
             (me, me): C_DRIVERS @ C_DRIVERS / BETA + DELTA_DRIVERS}
    if name == "T":        # (x^j - x^L)' W (x^j - x^L)
        own = {(_XL, _XL): W, (me, me): W, (_XL, me): -W}
    elif name == "I":      # (x^j - r^j)' W (x^j - r^j)
        own = {(me, me): W, (me, ref): -W, (ref, ref): W}
    elif name == "A":      # tracks r^j, same-side penalty C_F towards the leader
        own = {(_XL, _XL): ALPHA * np.eye(2), (_XL, me): C_FOLLOWER,
               (me, me): W + C_FOLLOWER @ C_FOLLOWER / ALPHA + DELTA_FOLLOWER,
               (me, ref): -W, (ref, ref): W}
    else:
        raise GameError(f"driver model must be one of {MODEL_NAMES}, got {name!r}")
    blocks: dict[tuple[int, int], FloatArray] = {}
    for part in (own, apart):
        for key, block in part.items():
            blocks[key] = blocks.get(key, np.zeros((2, 2))) + block
    return QuadraticCost(_assemble(blocks), R_FOLLOWER)


def driver_models(j: int) -> dict[str, QuadraticCost]:
    """Driver ``j``'s three intentions ``{"T": ..., "I": ..., "A": ...}``.

    Parameters
    ----------
    j : {1, 2}

    Returns
    -------
    dict of str to QuadraticCost
    """
    return {name: driver_cost(j, name) for name in MODEL_NAMES}


def game(sigma: float, truth: tuple[str, str] = ("A", "A"), horizon: int = HORIZON) -> LQGame:
    """The two-driver game for ``sigma`` with the TRUE intentions ``truth``.

    Parameters
    ----------
    sigma : float
        In (0, 1].
    truth : pair of {"T", "I", "A"}
        Driver 1's and driver 2's intentions.
    horizon : int

    Returns
    -------
    LQGame
        With two followers (follower 0 is driver 1, follower 1 driver 2).

    Raises
    ------
    GameError
        If ``truth`` is not a pair of intention names, or as :func:`dynamics`.
    """
    truth = _check_pair(truth, "truth")
    A, BL, Bs = dynamics(sigma)
    return LQGame(A, BL, Bs, leader_cost(),
                  [driver_cost(1, truth[0]), driver_cost(2, truth[1])], horizon)


def _check_pair(pair: Any, name: str) -> tuple[str, str]:
    """``pair`` as a tuple of two intention names, or a GameError naming ``name``."""
    if isinstance(pair, str) or not isinstance(pair, (list, tuple)) or len(pair) != 2 \
            or any(p not in MODEL_NAMES for p in pair):
        raise GameError(f"{name} must be a pair of intentions from {MODEL_NAMES} (driver 1, "
                        f"driver 2), got {pair!r}")
    return (str(pair[0]), str(pair[1]))


def beliefs(pair: tuple[str, str]) -> list[QuadraticCost]:
    """The belief of the pair of intention names ``pair``: one model per driver.

    Parameters
    ----------
    pair : pair of {"T", "I", "A"}

    Returns
    -------
    list of two QuadraticCost
        The ``belief`` argument of :func:`stackopt.solve` for this game.
    """
    first, second = _check_pair(pair, "pair")
    return [driver_cost(1, first), driver_cost(2, second)]


def belief_pairs() -> list[tuple[str, str]]:
    """Every pair of intentions the leader may believe, (driver 1, driver 2).

    Returns
    -------
    list of tuple of str
    """
    return list(itertools.product(MODEL_NAMES, repeat=2))


def problem(sigma: float = 0.5, truth: tuple[str, str] = ("A", "A")) -> Problem:
    """The two-driver game for one ``sigma``; ``extras`` holds the driver models.

    ``x0``: the leader between the two drivers, everyone's reference on the
    other side.  ``alternative`` is the belief "driver 1 tracks (T), driver 2
    as it truly is".

    Parameters
    ----------
    sigma : float
        In (0, 1].
    truth : pair of {"T", "I", "A"}

    Returns
    -------
    Problem
    """
    truth = _check_pair(truth, "truth")
    models = [driver_models(1), driver_models(2)]
    x0 = np.array([10.0, 0.0, 5.0, 0.0, 15.0, 0.0, -10.0, 0.0, -5.0, 0.0, -15.0, 0.0])
    return Problem(
        name="collision_two_drivers", game=game(sigma, truth), x0=x0, info="open_loop",
        tau=1, alternative=[models[0]["T"], None],
        description=f"Sec. V with two human drivers, sigma = {sigma:g}, true intentions "
                    f"{truth[0]}, {truth[1]}.",
        extras={"models": models, "leader": leader_cost(), "sigma": float(sigma),
                "truth": tuple(truth), "horizon": HORIZON})
