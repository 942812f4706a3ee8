r"""The residuals of general games: the fixed point of an iterated-LQ play, the dynamics.

A feedback play of a convex or nonlinear game is certified as the fixed point
of its LQ approximation (:func:`fixed_point_residuals`, with the policies in
the absolute form of :class:`AffinePolicies`), and its states against the
nonlinear dynamics (:func:`nonlinear_dynamics_residual`); each scaled by
:func:`~stackopt.residuals.relative`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from . import FloatArray, relative


@dataclass
class AffinePolicies:
    r"""Feedback policies of a general game, in absolute form.

    .. math::

        u^L_t = k^L_t - K^L_t x, \qquad
        u^F_t = k^F_t - K^F_t (A_t x + B^L_t u^L) - D^x_t x - D^L_t u^L,

    with :math:`(A_t, B^L_t)` the dynamics' linearization at the nominal
    trajectory: :math:`K^F_t` acts on the post-leader state as in the paper,
    :math:`D` is the direct reaction to cross terms of the follower's stage
    cost (zero on the paper's games), and the offsets absorb the nominal point.

    Attributes
    ----------
    K_leader, k_leader : ndarray, shapes (T, m_L, n) and (T, m_L)
    K_follower, D_state, D_leader, k_follower : ndarray
        Shapes (T, m_F, n), (T, m_F, n), (T, m_F, m_L), (T, m_F).
    A, B_leader : ndarray, shapes (T, n, n) and (T, n, m_L)
    """

    K_leader: FloatArray
    k_leader: FloatArray
    K_follower: FloatArray
    D_state: FloatArray
    D_leader: FloatArray
    k_follower: FloatArray
    A: FloatArray
    B_leader: FloatArray


def nonlinear_dynamics_residual(game: Any, x: FloatArray, u_leader: FloatArray,
                                u_follower: FloatArray) -> float:
    r""":math:`x_{t+1} = f_t(x_t, u^L_t, u^F_t)` on a NonlinearGame's play (:func:`~.relative`)."""
    f = np.array([game.step(x[t], u_leader[t], u_follower[t], t) for t in range(game.horizon)])
    return relative(x[1:] - f, x[1:], f)


def _times(M: FloatArray, v: FloatArray) -> FloatArray:
    return np.einsum("tij,tj->ti", M, v)


def fixed_point_residuals(approx: Any, x: FloatArray, u_leader: FloatArray,
                          u_follower: FloatArray, policies: AffinePolicies, *,
                          leader: bool, followers: Sequence[tuple[str, int]] = ()
                          ) -> dict[str, float]:
    r"""How far policies are from the LQ feedback Stackelberg solution around a trajectory.

    The LQ game ``approx`` (of :mod:`stackopt.lq.affine`, around
    :math:`(x, u^L, u^F)`) is solved without regularization: its FSE when
    ``leader`` (``leader_fixed_point``), else the follower's best response
    to ``policies``' leader part (``follower_fixed_point``).  Its policies in
    absolute form (offsets :math:`\bar u + K \bar x + k`) are compared with
    ``policies``, gains and offsets each by :func:`~stackopt.residuals.relative`.  A stage
    problem that is not strictly convex gives ``inf``.  The followers' part
    is checked per follower on its own rows (``approx`` with one model per
    follower, follower fields stacked).

    Parameters
    ----------
    followers : sequence of (str, int)
        Without ``leader``: each follower's residual name
        (``follower_fixed_point``, or ``follower[j]_fixed_point`` in a
        sequence) and its number of controls, in the stacking order.

    Returns
    -------
    dict
        ``leader_fixed_point``, or one entry per follower.
    """
    from ..lq.affine import NotConvexError, fse_affine

    xs = x[:-1]
    key = "leader_fixed_point"
    try:
        if leader:
            sol = fse_affine(approx)
        else:
            K = policies.K_leader
            sol = fse_affine(approx, K_leader=K,
                             k_leader=policies.k_leader - _times(K, xs) - u_leader)
    except NotConvexError:
        return {key: float("inf")} if leader else {name: float("inf") for name, _ in followers}
    if leader:
        KLx = _times(sol.K_leader, xs)
        offset = u_leader + sol.k_leader + KLx
        return {key: max(relative(policies.K_leader - sol.K_leader, sol.K_leader),
                         relative(policies.k_leader - offset, offset, u_leader, KLx))}
    reaction = _times(sol.P_state, xs) + _times(sol.P_leader, u_leader)
    offset = u_follower + sol.k_follower + reaction
    cuts = np.cumsum((0, *(m for _, m in followers)))
    return {name: _follower_gap(policies, sol, offset, u_follower, reaction,
                                slice(int(cuts[j]), int(cuts[j + 1])))
            for j, (name, _) in enumerate(followers)}


def _follower_gap(policies: AffinePolicies, sol: Any, offset: FloatArray,
                  u_follower: FloatArray, reaction: FloatArray, rows: slice) -> float:
    """The follower fixed-point gap of :func:`fixed_point_residuals` on some rows."""
    K = sol.K_follower[:, rows]
    return max(relative(policies.K_follower[:, rows] - K, K),
               relative(policies.D_state[:, rows] - sol.D_state[:, rows], sol.D_state[:, rows],
                        K),
               relative(policies.D_leader[:, rows] - sol.D_leader[:, rows],
                        sol.D_leader[:, rows], K),
               relative(policies.k_follower[:, rows] - offset[:, rows], offset[:, rows],
                        u_follower[:, rows], reaction[:, rows]))



__all__ = ["AffinePolicies", "fixed_point_residuals", "nonlinear_dynamics_residual"]
