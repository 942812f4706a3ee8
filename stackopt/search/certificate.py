r"""The numpy evaluations of a belief pair and the certificate that compares two paths.

No CasADi here: a finite-family search is evaluated and certified with the
core dependencies only.
"""

from __future__ import annotations

import warnings

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..game import LQGame, QuadraticCost
from ..lqcore import FEEDBACK, OPEN_LOOP, ConditioningWarning
from ..simulate import simulate_belief_update
from .results import Certificate

FloatArray = NDArray[np.float64]

#: Relative agreement the certificate demands between the two code paths.
CERTIFICATE_RTOL = 1e-8

# --------------------------------------------------------------------------
# Numpy evaluation (the first path of a finite search, the second of a continuous one)
# --------------------------------------------------------------------------

def simulated_cost(game: LQGame, x0: ArrayLike, info: str, b1: QuadraticCost | None,
                   b2: QuadraticCost | None, tau: int) -> float:
    r"""Realized total by :func:`stackopt.simulate_belief_update` (OL: the sparse TPBVP solve).

    The OL evaluation uses ``method="sparse"`` so that it shares no step of the
    OLSE with the CasADi recursion; FB uses the numpy FSE and BR recursions.

    Parameters
    ----------
    game : LQGame
        The game with the TRUE follower.
    x0 : array_like, shape (n,)
        Initial state.
    info : {"open_loop", "feedback"}
        Information structure.
    b1, b2 : QuadraticCost or None
        Beliefs before and from :math:`\tau` (None: the truth).
    tau : int
        Update time in ``1..T``.

    Returns
    -------
    float
        :math:`J^L_{0:\tau-1}(b^1) + J^L_{\tau:T}(b^2)`; NaN when the solve is not ok.
    """
    options = {"method": "sparse"} if info == OPEN_LOOP else {}
    sim = simulate_belief_update(game, x0, info, b1, b2, tau, **options)
    return float(sim.leader_cost) if sim.status.ok else float("nan")


def certify(first_cost: float, second_cost: float, first_path: str, second_path: str,
            rtol: float = CERTIFICATE_RTOL) -> Certificate:
    r"""Compare two evaluations of the same pair; pass iff they agree to ``rtol`` relative.

    .. math::

        \frac{|J_1 - J_2|}{\max(1, |J_1|)} \le \mathrm{rtol}, \quad J_1, J_2 \text{ finite}.

    Parameters
    ----------
    first_cost, second_cost : float
        The two evaluations.
    first_path, second_path : str
        Their names (kept in the certificate).
    rtol : float
        Required relative agreement.

    Returns
    -------
    Certificate
    """
    diff = abs(first_cost - second_cost) / max(1.0, abs(first_cost))
    passed = bool(np.isfinite(first_cost) and np.isfinite(second_cost) and diff <= rtol)
    return Certificate(first_path, second_path, float(first_cost), float(second_cost),
                       float(diff) if np.isfinite(diff) else float("inf"), rtol, passed)


def _fse_gains_numpy(game: LQGame, belief: QuadraticCost, horizon: int) -> list[FloatArray]:
    r"""FSE leader gains under ``belief`` (App. A), the recursion of :class:`._Realized` in numpy.

    .. math::

        K^F_t = (R^b + B^{F\top} V^F B^F)^{-1} B^{F\top} V^F, \quad E = I - B^F K^F_t,
        \quad K^L_t = (W B^L + R^L)^{-1} W A, \quad W = B^{L\top} E^\top V^L E,

    with the leader and belief value matrices propagated under the closed loop.
    """
    A, BL, BF = game.A, game.B_leader, game.B_follower
    QL, RL = game.leader.Q, game.leader.R
    VL, VF = game.leader.Q_terminal, belief.Q_terminal
    eye = np.eye(game.n)
    gains: list[FloatArray] = [np.zeros(0)] * horizon
    for t in range(horizon - 1, -1, -1):
        KF = np.linalg.solve(belief.R + BF.T @ VF @ BF, BF.T @ VF)
        E = eye - BF @ KF
        W = BL.T @ E.T @ VL @ E
        KL = np.linalg.solve(W @ BL + RL, W @ A)
        P = E @ (A - BL @ KL)
        U = KF @ (A - BL @ KL)
        VL = QL + P.T @ VL @ P + KL.T @ RL @ KL
        VF = belief.Q + P.T @ VF @ P + U.T @ belief.R @ U
        VL, VF = 0.5 * (VL + VL.T), 0.5 * (VF + VF.T)
        gains[t] = KL
    return gains


def _fb_segment_numpy(game: LQGame, gains: list[FloatArray], x_start: FloatArray,
                      steps: int) -> tuple[float, FloatArray]:
    """Realized leader cost of ``steps`` stages of announced gains against the TRUE follower."""
    A, BL, BF = game.A, game.B_leader, game.B_follower
    f = game.follower
    VF = f.Q_terminal
    KF: list[FloatArray] = [np.zeros(0)] * len(gains)
    for t in range(len(gains) - 1, -1, -1):
        KF[t] = np.linalg.solve(f.R + BF.T @ VF @ BF, BF.T @ VF)
        Acl = A - BL @ gains[t]
        P = (np.eye(game.n) - BF @ KF[t]) @ Acl
        U = KF[t] @ Acl
        VF = f.Q + P.T @ VF @ P + U.T @ f.R @ U
        VF = 0.5 * (VF + VF.T)
    x, cost = x_start, 0.0
    for t in range(steps):
        u = -gains[t] @ x
        pre = A @ x + BL @ u
        cost += float(x @ game.leader.Q @ x + u @ game.leader.R @ u)
        x = pre - BF @ KF[t] @ pre
    if steps == len(gains):
        cost += float(x @ game.leader.Q_terminal @ x)
    return cost, x


def finite_second_cost(game: LQGame, x0: ArrayLike, info: str, b1: QuadraticCost | None,
                       b2: QuadraticCost | None, tau: int) -> tuple[float, str]:
    r"""The certificate's second path for a finite family, numpy only (no CasADi).

    OL: :func:`stackopt.simulate_belief_update` with the :math:`O(T)` OLSE
    recursion (:func:`simulated_cost` uses the sparse TPBVP solve); if the
    recursion falls back to the sparse solve (ill-conditioned), the paper's
    batch formula is used instead so that the two paths stay different.  FB:
    the FSE and true-BR recursions written here in their App. A form
    (:func:`_fse_gains_numpy`), not those of :mod:`stackopt.backends.lq`.

    Parameters
    ----------
    game, x0, info, b1, b2, tau
        As in :func:`simulated_cost`.

    Returns
    -------
    cost : float
        The realized :math:`J^L_{0:\tau-1}(b^1) + J^L_{\tau:T}(b^2)` (NaN on a failed solve).
    path : str
        Which path produced it.
    """
    x0v = game.check_x0(x0)
    b1c, b2c = game.check_belief(b1), game.check_belief(b2)
    T = game.horizon
    if info == FEEDBACK:
        with np.errstate(all="ignore"):
            first, x_tau = _fb_segment_numpy(game, _fse_gains_numpy(game, b1c, T), x0v, tau)
            if tau < T:
                second, _ = _fb_segment_numpy(game, _fse_gains_numpy(game, b2c, T - tau),
                                              x_tau, T - tau)
                first += second
        return first, "numpy App. A FSE recursion"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        warnings.simplefilter("error", ConditioningWarning)
        try:
            sim = simulate_belief_update(game, x0v, OPEN_LOOP, b1c, b2c, tau,
                                         method="recursion")
            path = "numpy simulate_belief_update (recursion)"
        except ConditioningWarning:
            sim = simulate_belief_update(game, x0v, OPEN_LOOP, b1c, b2c, tau, method="batch")
            path = "numpy simulate_belief_update (batch formula)"
    return (float(sim.leader_cost) if sim.status.ok else float("nan")), path
