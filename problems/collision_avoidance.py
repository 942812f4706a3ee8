r"""The paper's Sec. V game: collision avoidance between two double integrators.

Dynamics (NOTES.md "Monte Carlo", exactly).  The state is
:math:`x = [x^L; x^F; r^L; r^F] \in \mathbb{R}^8` with :math:`x^i = [p^i; v^i]`
(position, velocity) and references :math:`r^i_{t+1} = \sigma r^i_t`:

.. math::

    A = \mathrm{blkdiag}(D, D, \sigma I_2, \sigma I_2), \quad
    D = \begin{bmatrix} 1 & 1 \\ 0 & 1 \end{bmatrix}, \quad
    B^L = [0.5, 1, 0, 0, 0, 0, 0, 0]^\top, \quad B^F = [0, 0, 0.5, 1, 0, 0, 0, 0]^\top.

Cost matrices.  The paper gives only block patterns and signs; the values
below are ours.  Every 2x2 block is diagonal, weighting position and velocity
separately, with a tracking weight :math:`W = \mathrm{diag}(1, 0.1)` (positions
matter ten times more than velocities, both in the same units as the state):

* Leader (track its reference, keep away from the follower):

  .. math::

      Q^L = \begin{bmatrix} Q^{L1} & Q^{L2} & Q^{L3} & 0 \\ Q^{L2} & \varepsilon I & 0 & 0 \\
      Q^{L3} & 0 & Q^{L4} & 0 \\ 0 & 0 & 0 & 0 \end{bmatrix},\quad
      Q^{L3} = -W \prec 0,\ Q^{L4} = W,\ Q^{L2} = C_L = \mathrm{diag}(0.8, 0.2) \succ 0,
      \ \varepsilon = 0.8,

  :math:`Q^{L1} = W + C_L^2/\varepsilon + \delta_L` with
  :math:`\delta_L = \mathrm{diag}(0.1, 0.025)`.
  The part :math:`(x^L - r^L)^\top W (x^L - r^L)` is the tracking term
  (it makes :math:`Q^{L3} = -W`), and :math:`2 x^{L\top} C_L x^F` penalizes the
  two players being on the same side (the avoidance term of the pattern,
  :math:`Q^{L2} \succ 0`).  Per coordinate the 3x3 matrix on
  :math:`(x^L, x^F, r^L)` is PSD iff :math:`Q^{L1} \ge C_L^2/\varepsilon + W`
  (Schur complement); :math:`\delta_L > 0` makes it strictly so on that block.
* Follower (T), tracking the leader: :math:`(x^F - x^L)^\top W (x^F - x^L)`, i.e.
  :math:`Q^{F1}(T) = Q^{F2}(T) = W`, :math:`Q^{F3}(T) = -W \prec 0` (PSD, rank 2).
* Follower (I), indifferent to the leader, tracking its own reference:
  :math:`(x^F - r^F)^\top W (x^F - r^F)`, i.e. :math:`Q^{F2}(I) = Q^{F5}(I) = W`,
  :math:`Q^{F4}(I) = -W \prec 0`.
* Follower (A), avoiding the leader while tracking its reference:
  :math:`\alpha = 0.6`, :math:`Q^{F3}(A) = C_F = \mathrm{diag}(0.6, 0.1)` (same-side
  penalty), :math:`Q^{F4}(A) = -W \prec 0`, :math:`Q^{F5}(A) = W`,
  :math:`Q^{F2}(A) = W + C_F^2/\alpha + \delta_F`, :math:`\delta_F = \mathrm{diag}(0.02, 0.005)`
  (PSD by the same Schur complement argument).
* :math:`R^L = R^F = 1` for every model; terminal weights equal the stage
  weights (the paper's convention).

Why these numbers: the tracking weights set the scale; the interaction
terms are of the same order (:math:`C_L` is 0.8 of :math:`W` in position,
:math:`C_F` 0.6), so the follower's intention changes the leader's cost by
several percent (a weaker coupling, e.g. :math:`C_L = \mathrm{diag}(0.2, 0.05)`,
left every belief within about 1% of the best and the study uninformative);
the :math:`\delta` margins keep each interacting block strictly inside the
PSD cone, and the velocity weights are small so the double integrators are
not over-damped.  With these values the O(T) OLSE recursion is well
conditioned for every :math:`\sigma \in (0, 1]` and horizon up to 20 (its
TPBVP residual stays near 1e-15, and the batch formula agrees to about
1e-12).  A test checks every sign condition and that every matrix is PSD.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from stackopt import LQGame, QuadraticCost
from stackopt.exceptions import GameError

from . import Problem

if TYPE_CHECKING:  # imported lazily: the game definition does not need the study kernel
    from stackopt.montecarlo import StudyProblem

FloatArray = NDArray[np.float64]

#: Follower intentions in the paper's order: tracking, indifferent, avoiding.
MODEL_NAMES = ("T", "I", "A")
HORIZON = 20

W = np.diag([1.0, 0.1])            # tracking weight (position, velocity)
C_LEADER = np.diag([0.8, 0.2])     # Q^{L2}: leader's same-side penalty
EPSILON = 0.8                      # the leader's weight on x^F
DELTA_LEADER = np.diag([0.1, 0.025])
ALPHA = 0.6                        # follower (A)'s weight on x^L
C_FOLLOWER = np.diag([0.6, 0.1])   # Q^{F3}(A): follower (A)'s same-side penalty
DELTA_FOLLOWER = np.diag([0.02, 0.005])
R_LEADER = 1.0
R_FOLLOWER = 1.0

_D = np.array([[1.0, 1.0], [0.0, 1.0]])
_Z = np.zeros((2, 2))
_I2 = np.eye(2)


def _blocks(rows: list[list[FloatArray]]) -> FloatArray:
    return np.block(rows)


def check_sigma(sigma: float) -> float:
    """``sigma`` as a float if it is a finite number in (0, 1], else a GameError.

    Parameters
    ----------
    sigma : float
        The references' decay.

    Returns
    -------
    float
    """
    s = float(sigma)
    if not (np.isfinite(s) and 0.0 < s <= 1.0):
        raise GameError(f"sigma must be in (0, 1], got {sigma!r}")
    return s


def dynamics(sigma: float) -> tuple[FloatArray, FloatArray, FloatArray]:
    r"""``(A, B_leader, B_follower)`` for the reference decay ``sigma`` in (0, 1].

    Parameters
    ----------
    sigma : float
        The references' decay :math:`r_{t+1} = \sigma r_t`.

    Returns
    -------
    A : ndarray, shape (8, 8)
    B_leader, B_follower : ndarray, shape (8, 1)
        Independent of ``sigma``.

    Raises
    ------
    GameError
        If ``sigma`` is not a finite number in (0, 1].
    """
    s = check_sigma(sigma)
    # blkdiag(D, D, s I, s I) filled in place: the study calls this once a run, and
    # np.block's generality costs ten times the fill.
    A = np.zeros((8, 8))
    A[0:2, 0:2] = _D
    A[2:4, 2:4] = _D
    A[[4, 5, 6, 7], [4, 5, 6, 7]] = s
    BL = np.array([[0.5], [1.0], [0], [0], [0], [0], [0], [0]])
    BF = np.array([[0], [0], [0.5], [1.0], [0], [0], [0], [0]])
    return A, BL, BF


def leader_blocks() -> dict[str, FloatArray]:
    """The named 2x2 blocks of :math:`Q^L` (``Q_L1`` ... ``Q_L4``, ``eps``).

    Returns
    -------
    dict of str to ndarray
    """
    return {"Q_L1": W + C_LEADER @ C_LEADER / EPSILON + DELTA_LEADER, "Q_L2": C_LEADER,
            "Q_L3": -W, "Q_L4": W, "eps": EPSILON * _I2}


def follower_blocks(name: str) -> dict[str, FloatArray]:
    """The named nonzero 2x2 blocks of :math:`Q^F(name)` for ``name`` in T, I, A.

    Parameters
    ----------
    name : {"T", "I", "A"}

    Returns
    -------
    dict of str to ndarray

    Raises
    ------
    GameError
        For another name.
    """
    if name == "T":
        return {"Q_F1": W, "Q_F2": W, "Q_F3": -W}
    if name == "I":
        return {"Q_F2": W, "Q_F4": -W, "Q_F5": W}
    if name == "A":
        return {"alpha": ALPHA * _I2, "Q_F2": W + C_FOLLOWER @ C_FOLLOWER / ALPHA + DELTA_FOLLOWER,
                "Q_F3": C_FOLLOWER, "Q_F4": -W, "Q_F5": W}
    raise GameError(f"follower model must be one of {MODEL_NAMES}, got {name!r}")


def leader_cost() -> QuadraticCost:
    """The leader's cost :math:`(Q^L, R^L)` of the paper's block pattern.

    Returns
    -------
    QuadraticCost
    """
    b = leader_blocks()
    QL = _blocks([[b["Q_L1"], b["Q_L2"], b["Q_L3"], _Z], [b["Q_L2"].T, b["eps"], _Z, _Z],
                  [b["Q_L3"].T, _Z, b["Q_L4"], _Z], [_Z, _Z, _Z, _Z]])
    return QuadraticCost(QL, R_LEADER)


def follower_cost(name: str) -> QuadraticCost:
    """The follower model :math:`(Q^F(name), R^F)` for ``name`` in ``MODEL_NAMES``.

    Parameters
    ----------
    name : {"T", "I", "A"}

    Returns
    -------
    QuadraticCost
    """
    b = follower_blocks(name)
    g = {key: b.get(key, _Z) for key in ("alpha", "Q_F1", "Q_F2", "Q_F3", "Q_F4", "Q_F5")}
    top_left = g["alpha"] if name == "A" else g["Q_F1"]
    QF = _blocks([[top_left, g["Q_F3"], _Z, _Z], [g["Q_F3"].T, g["Q_F2"], _Z, g["Q_F4"]],
                  [_Z, _Z, _Z, _Z], [_Z, g["Q_F4"].T, _Z, g["Q_F5"]]])
    return QuadraticCost(QF, R_FOLLOWER)


def follower_models() -> dict[str, QuadraticCost]:
    """The three follower intentions ``{"T": ..., "I": ..., "A": ...}`` in the paper's order.

    Returns
    -------
    dict of str to QuadraticCost
    """
    return {name: follower_cost(name) for name in MODEL_NAMES}


def game(sigma: float, truth: str = "A", horizon: int = HORIZON) -> LQGame:
    """The collision-avoidance game for ``sigma`` with the TRUE follower ``truth``.

    Parameters
    ----------
    sigma : float
        In (0, 1].
    truth : {"T", "I", "A"}
    horizon : int

    Returns
    -------
    LQGame
    """
    A, BL, BF = dynamics(sigma)
    return LQGame(A, BL, BF, leader_cost(), follower_cost(truth), horizon)


def study_problem() -> StudyProblem:
    """The Sec. V Monte Carlo study's game, for :mod:`stackopt.montecarlo` and the sweep.

    Returns
    -------
    StudyProblem
        The dynamics :func:`dynamics`, the leader's cost, the three follower
        models in the order T, I, A, and the blocks and state names that
        problem.json records.
    """
    from stackopt.montecarlo import StudyProblem

    return StudyProblem(
        name="collision_avoidance", dynamics=dynamics, leader=leader_cost(),
        models=follower_models(),
        dynamics_info={"state": ["p_L", "v_L", "p_F", "v_F", "rp_L", "rv_L", "rp_F", "rv_F"],
                       "A": "blkdiag(D, D, sigma I_2, sigma I_2), sigma ~ U(0, 1] per run",
                       "D": _D.copy()},
        leader_blocks=leader_blocks(),
        model_blocks={name: follower_blocks(name) for name in MODEL_NAMES})


def problem(sigma: float = 0.5, truth: str = "A") -> Problem:
    """The Sec. V game for one ``sigma``; ``extras`` holds the models and the leader cost.

    The example state ``x0`` is a fixed point of the sampling box [-20, 20]^8:
    the leader and the follower on the same side, references on the other.
    ``alternative`` is the tracking model (T), the paper's usual winner against
    an avoiding truth.

    Parameters
    ----------
    sigma : float
        In (0, 1].
    truth : {"T", "I", "A"}
        The true follower.

    Returns
    -------
    Problem
    """
    models = follower_models()
    x0 = np.array([10.0, 0.0, 5.0, 0.0, -10.0, 0.0, -5.0, 0.0])
    return Problem(
        name="collision_avoidance", game=game(sigma, truth), x0=x0, info="open_loop", tau=1,
        alternative=models["T"],
        description=f"Paper Sec. V: collision avoidance, sigma = {sigma:g}, true follower "
                    f"{truth}.",
        extras={"models": models, "leader": leader_cost(), "sigma": float(sigma),
                "truth": truth, "horizon": HORIZON, "leader_blocks": leader_blocks(),
                "follower_blocks": {n: follower_blocks(n) for n in MODEL_NAMES}})
