r"""The Sec. V collision-avoidance scenario with unicycle dynamics for both agents.

State :math:`x = [p^L, \theta^L, v^L, p^F, \theta^F, v^F, g^L, g^F] \in \mathbb{R}^{12}`
(planar positions, headings, speeds and each agent's goal, constant in time);
each agent steers with :math:`u^i = [\omega^i, a^i]` (turn rate, acceleration):

.. math::

    p^i_{t+1} = p^i_t + \Delta t\, v^i_t [\cos\theta^i_t, \sin\theta^i_t]^\top, \quad
    \theta^i_{t+1} = \theta^i_t + \Delta t\, \omega^i_t, \quad
    v^i_{t+1} = v^i_t + \Delta t\, a^i_t, \quad g_{t+1} = g_t .

The goals are states (as the references of the LQ version, with
:math:`\sigma = 1`), so that every intention is a quadratic form of the state
(a :class:`~stackopt.QuadraticCost`, positive semidefinite): the beliefs and the
MMAE estimator are those of the LQ study; only the dynamics are nonlinear.

* Leader: reach its goal, :math:`|p^L - g^L|^2`, keep away from the follower by
  the same-side penalty of the LQ version, :math:`c_L |p^L + p^F|^2`
  (:math:`2 c_L p^{L\top} p^F` plus squares), small speed weight.
* Follower (T), tracking the leader: :math:`|p^F - p^L|^2`.
* Follower (I), indifferent to the leader: :math:`|p^F - g^F|^2`.
* Follower (A), avoiding the leader: :math:`|p^F - g^F|^2 + c_F |p^F + p^L|^2`.
* :math:`R = \mathrm{diag}(1, 1)` for every model; terminal weights 5 times
  the stage weights.

Initial states (:func:`random_x0`): positions and goals uniform on
:math:`[-5, 5]^2`, headings uniform on :math:`[-\pi, \pi)`, speeds on
:math:`[0, 1]`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from stackopt import NonlinearGame, PlayerModel, QuadraticCost

from . import Problem

if TYPE_CHECKING:  # imported lazily: the game definition does not need the study kernel
    from stackopt.study import GeneralStudyProblem

FloatArray = NDArray[np.float64]

#: Follower intentions in the paper's order: tracking, indifferent, avoiding.
MODEL_NAMES = ("T", "I", "A")
HORIZON = 20
DT = 0.25
N = 12
#: Index of each block of the state.
P_L, TH_L, V_L = slice(0, 2), 2, 3
P_F, TH_F, V_F = slice(4, 6), 6, 7
G_L, G_F = slice(8, 10), slice(10, 12)
C_LEADER, C_FOLLOWER = 0.3, 0.2
SPEED_WEIGHT = 0.1
TERMINAL_FACTOR = 5.0


def dynamics(x: Any, u_leader: Any, u_follower: Any, t: int) -> Any:
    """Both unicycles one step of DT ahead; the goals stay."""
    import casadi as ca

    def agent(p: Any, th: Any, v: Any, u: Any) -> list[Any]:
        return [p[0] + DT * v * ca.cos(th), p[1] + DT * v * ca.sin(th), th + DT * u[0],
                v + DT * u[1]]

    return ca.vertcat(*agent(x[0:2], x[2], x[3], u_leader),
                      *agent(x[4:6], x[6], x[7], u_follower), x[8:12])


def _square(*terms: tuple[float, slice | int]) -> FloatArray:
    r""":math:`M^\top M` for the linear map :math:`M x = \sum_k c_k x[\mathrm{block}_k]`."""
    M = np.zeros((2, N))
    for coef, block in terms:
        idx = range(N)[block] if isinstance(block, slice) else [block]
        for row, i in enumerate(idx):
            M[row % 2, i] += coef
    return M.T @ M


def _speed(index: int) -> FloatArray:
    Q = np.zeros((N, N))
    Q[index, index] = SPEED_WEIGHT
    return Q


def _cost(Q: FloatArray) -> QuadraticCost:
    return QuadraticCost(Q, np.eye(2), Q_terminal=TERMINAL_FACTOR * Q)


def leader_cost() -> QuadraticCost:
    """Goal, same-side penalty and speed of the leader."""
    return _cost(_square((1.0, P_L), (-1.0, G_L))
                 + C_LEADER * _square((1.0, P_L), (1.0, P_F)) + _speed(V_L))


def follower_cost(name: str) -> QuadraticCost:
    """The follower intention ``name`` in :data:`MODEL_NAMES`."""
    if name == "T":
        Q = _square((1.0, P_F), (-1.0, P_L))
    elif name == "I":
        Q = _square((1.0, P_F), (-1.0, G_F))
    elif name == "A":
        Q = _square((1.0, P_F), (-1.0, G_F)) + C_FOLLOWER * _square((1.0, P_F), (1.0, P_L))
    else:
        raise ValueError(f"unknown follower model {name!r}; use one of {MODEL_NAMES}")
    return _cost(Q + _speed(V_F))


def follower_models() -> dict[str, QuadraticCost]:
    """The three intentions, by name."""
    return {name: follower_cost(name) for name in MODEL_NAMES}


def game(truth: str = "A", horizon: int = HORIZON) -> NonlinearGame:
    """The game with the TRUE follower ``truth``."""
    return NonlinearGame(dynamics, N, 2, 2, PlayerModel.from_quadratic(leader_cost(), "leader"),
                         PlayerModel.from_quadratic(follower_cost(truth), "follower"), horizon)


def random_x0(rng: np.random.Generator) -> FloatArray:
    """A random initial state (module docstring)."""
    x0 = np.zeros(N)
    for p, th, v, g in ((P_L, TH_L, V_L, G_L), (P_F, TH_F, V_F, G_F)):
        x0[p] = rng.uniform(-5, 5, 2)
        x0[th] = rng.uniform(-np.pi, np.pi)
        x0[v] = rng.uniform(0, 1)
        x0[g] = rng.uniform(-5, 5, 2)
    return x0


#: The study's defaults (``stackopt reproduce --problem collision_unicycle``): each cell is
#: a simulation with T / tau solves, open loop (casadi) and feedback (ilq); 5 to 10 s of
#: CPU a run at T = 10 (the first run of a process builds the solvers, about 3 s), so a
#: shorter horizon and far fewer runs than the LQ study.
STUDY_RUNS = 2
STUDY_HORIZON = 10
STUDY_TAUS = (1, 2, 5, 10)


def study_game(truth: str, horizon: int) -> NonlinearGame:
    """The study's game of the TRUE follower ``truth`` (:func:`game`, positional)."""
    return game(truth, horizon)


def study_problem() -> GeneralStudyProblem:
    """The Sec. V study on the unicycle game (:mod:`stackopt.study`).

    Returns
    -------
    GeneralStudyProblem
        The three intentions as beliefs, initial states from :func:`random_x0`,
        :data:`STUDY_RUNS` runs at T = ``STUDY_HORIZON`` by default, under
        both information structures: open loop through the ``casadi``
        backend (the believed follower's first-order conditions, a local
        Stackelberg equilibrium with its second-order check; each re-plan
        starts on the believed follower's response to the previous plan's
        tail, then falls back to the cold start and a seeded multistart) and
        feedback through ``ilq``.  Measured with seed 0, T = 10, 4 runs: no
        open-loop cell failed (192 of 192; in runs 0 and 1, 432 open-loop
        solves, 4 of them solved by a fallback), 13 of 192 feedback cells did.
    """
    from stackopt.study import GeneralStudyProblem

    return GeneralStudyProblem(
        name="collision_unicycle", game=study_game, models=follower_models(),
        sample=random_x0, default_runs=STUDY_RUNS, default_horizon=STUDY_HORIZON,
        default_taus=STUDY_TAUS,
        description="Sec. V collision avoidance with unicycle agents (nonlinear dynamics)",
        info={"state": ["px_L", "py_L", "theta_L", "v_L", "px_F", "py_F", "theta_F", "v_F",
                        "gx_L", "gy_L", "gx_F", "gy_F"],
              "inputs": "u = [turn rate, acceleration] per agent", "dt": DT,
              "c_leader": C_LEADER, "c_follower": C_FOLLOWER, "speed_weight": SPEED_WEIGHT,
              "terminal_factor": TERMINAL_FACTOR})


def problem(truth: str = "A") -> Problem:
    """The unicycle game with the TRUE follower ``truth`` from a fixed initial state."""
    models = follower_models()
    return Problem(name="collision_unicycle", game=game(truth),
                   x0=random_x0(np.random.default_rng(0)), info="feedback", tau=HORIZON,
                   alternative=PlayerModel.from_quadratic(models["T"], "follower"),
                   description="Sec. V collision avoidance with unicycle agents (nonlinear), "
                               "the three follower intentions as beliefs.",
                   extras={"models": models, "model_names": MODEL_NAMES,
                           "random_x0": random_x0})
