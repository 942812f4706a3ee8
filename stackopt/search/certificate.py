r"""The numpy evaluations of a belief pair and the certificate that compares two paths.

No CasADi here: a finite-family search is evaluated and certified with the
core dependencies only.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..games.lqgame import LQGame
from ..games.quadratic import QuadraticCost
from ..lq.ops import FEEDBACK, OPEN_LOOP, ConditioningWarning
from ..lq.reference import (
    follower_feedback_reference,
    followers_fse_reference,
    followers_olse_kkt,
    followers_open_loop_sparse,
    fse_reference,
)
from ..lq.rollout import feedback_rollout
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


def _fb_segment_reference(game: LQGame, gains: FloatArray, x_start: FloatArray,
                          steps: int) -> tuple[float, FloatArray]:
    """Leader cost of ``steps`` stages of announced gains against the TRUE follower, and x_steps.

    The follower's response by :func:`stackopt.lq.reference.follower_feedback_reference`.
    """
    KF, _ = follower_feedback_reference(game, gains)
    x, uL, _ = feedback_rollout(game, x_start, gains, KF)
    return game.leader.segment(x, uL, 0, steps), x[steps]


def finite_second_cost(game: LQGame, x0: ArrayLike, info: str, b1: QuadraticCost | None,
                       b2: QuadraticCost | None, tau: int) -> tuple[float, str]:
    r"""The certificate's second path for a finite family, numpy only (no CasADi).

    OL: :func:`stackopt.simulate_belief_update` with the :math:`O(T)` OLSE
    recursion (:func:`simulated_cost` uses the sparse TPBVP solve); if the
    recursion falls back to the sparse solve (ill-conditioned), the paper's
    batch formula is used instead so that the two paths stay different.  FB:
    the independent path of :mod:`stackopt.lq.reference` (the FSE and the true
    follower's response by backward induction on rollout values with
    least-squares stage problems), which shares no recursion with the
    :mod:`stackopt.lq.fse` FSE that :func:`simulated_cost` uses.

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
            first, x_tau = _fb_segment_reference(game, fse_reference(game, b1c)[0], x0v, tau)
            if tau < T:
                K2 = fse_reference(game.remaining(tau), b2c)[0]
                second, _ = _fb_segment_reference(game, K2, x_tau, T - tau)
                first += second
        return first, "lqreference FSE and true FB response (rollout values, least squares)"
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


# --------------------------------------------------------------------------
# k followers: the second path through the independent references
# --------------------------------------------------------------------------

def _followers_segment(game: LQGame, info: str, beliefs: tuple[QuadraticCost, ...],
                       x_start: FloatArray, steps: int) -> tuple[float, FloatArray]:
    """Leader cost of the first ``steps`` stages of the strategy under ``beliefs``, and x_steps.

    The strategy by :mod:`stackopt.lq.reference` (OL: the OLSE as one sparse
    KKT solve; FB: the FSE by backward induction on rollout values), the TRUE
    followers' Nash response to it by the same module (OL: their stacked
    sparse KKT system; FB: their stage Nash by the dense vec-form solve), the
    play rolled out here.
    """
    if info == FEEDBACK:
        KL = followers_fse_reference(game, beliefs)[0]
        KF = followers_fse_reference(game, K_leader=KL)[1]
        BF = np.hstack(game.B_followers)
        x = np.empty((game.horizon + 1, game.n))
        uL = np.empty((game.horizon, game.m_leader))
        x[0] = x_start
        for t in range(game.horizon):
            uL[t] = -KL[t] @ x[t]
            pre = game.A @ x[t] + game.B_leader @ uL[t]
            x[t + 1] = pre - BF @ (KF[t] @ pre)
    else:
        uL = followers_olse_kkt(game, beliefs, x_start)[0]
        _, x, _, _ = followers_open_loop_sparse(game.A, game.B_leader, game.B_followers,
                                                game.followers, uL, x_start)
    return game.leader.segment(x, uL, 0, steps), x[steps]


def followers_second_cost(game: LQGame, x0: ArrayLike, info: str, b1: Any, b2: Any,
                          tau: int) -> tuple[float, str]:
    r"""The certificate's second path with k followers, through :mod:`stackopt.lq.reference`.

    The same two-phase play as :func:`stackopt.simulate_belief_update` (the
    strategy under ``b1`` announced at 0, the TRUE followers' Nash response
    to all of it, the first :math:`\tau` steps; then the strategy under
    ``b2`` on :math:`[\tau, T]` from :math:`x_\tau`), every piece by the
    independent references: no step is shared with the :mod:`stackopt.lq`
    sweeps of the first path.

    Parameters
    ----------
    game : LQGame
        With a sequence of followers (the TRUE ones).
    x0 : array_like, shape (n,)
    info : {"open_loop", "feedback"}
    b1, b2 : sequence of (QuadraticCost or None), or None
        The belief tuples (None entries: that follower's truth).
    tau : int
        Update time in ``1..T``.

    Returns
    -------
    cost : float
        The realized :math:`J^L_{0:\tau-1}(b^1) + J^L_{\tau:T}(b^2)` (NaN if a
        reference solve fails).
    path : str
    """
    x0v = game.check_x0(x0)
    first_beliefs, second_beliefs = game.check_beliefs(b1), game.check_beliefs(b2)
    T = game.horizon
    path = ("lqreference: OLSE and the followers' Nash response as sparse KKT solves"
            if info == OPEN_LOOP else
            "lqreference: FSE and the followers' stage Nash from rollout values")
    with np.errstate(all="ignore"):
        try:
            cost, x_tau = _followers_segment(game, info, first_beliefs, x0v, tau)
            if tau < T:
                second, _ = _followers_segment(game.remaining(tau), info, second_beliefs,
                                               x_tau, T - tau)
                cost += second
        except (np.linalg.LinAlgError, RuntimeError):  # a singular reference system
            return float("nan"), path
    return float(cost), path
