r"""What a backend returns: the leader's strategy, and how the pipeline realizes it.

A backend's :meth:`~stackopt.backends.Backend.plan` returns a
:class:`Strategy`: the announced open-loop plan or feedback policy, the play
the leader anticipated against its belief and its anticipated cost,
multipliers and solver statistics, and a :class:`Realization` (which
realization of :mod:`stackopt.pipeline.realize` plays it against the TRUE follower, with
what).  The backend never grades: :func:`stackopt.pipeline.realize.realize` does.
"""

from __future__ import annotations

import sys
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .exceptions import InaccurateSolutionWarning
from .lq import fse as lqfse
from .result import SolverStats, Status

FloatArray = NDArray[np.float64]


OPEN_LOOP = "open_loop"


FEEDBACK = "feedback"


@dataclass
class Strategy:
    r"""What a backend computes: the leader's announced strategy and what it anticipated.

    Attributes
    ----------
    info : {"open_loop", "feedback"}
    u_leader : ndarray or None, shape (T, m_L)
        The announced open-loop plan.
    K_leader : ndarray or None, shape (T, m_L, n)
        The announced feedback gains, :math:`u^L_t = -K^L_t x_t`.
    x, u_follower : ndarray or None, shapes (T+1, n) and (T, m_F)
        The play the leader planned on: its belief's response (states from the
        backend's stable solve, e.g. its shooting states).
    costate : ndarray or None, shape (T+1, n)
        The anticipated follower's costates :math:`p_t` (quadratic followers:
        :math:`R u^F_t + B^{F\top} p_{t+1} = 0`), when the backend has them.
    K_follower, V_follower : ndarray or None
        Feedback: the believed follower's gains (T, m_F, n) and value matrices
        (T+1, n, n).  With k followers the follower fields stack them:
        ``u_follower`` (T, sum m_j), ``costate`` (T+1, k n), ``K_follower``
        (T, sum m_j, n), ``V_follower`` (T+1, k, n, n)
        (:func:`~stackopt.pipeline.realize.realize_lq`).
    closed_loop : tuple of ndarray or None
        Feedback: :func:`~stackopt.lq.rollout.closed_loop` of ``K_leader`` and
        ``K_follower``, when the backend has it.
    V_leader : ndarray or None, shape (T+1, n, n)
        Feedback on an LQ game: the leader's value matrices, for the pipeline
        to check the leader's conditions (:func:`~stackopt.residuals.lq.leader_feedback_residuals`)
        in one pass with the follower's (:func:`~stackopt.residuals.lq.feedback_residuals`); None
        when ``leader_residuals`` holds them.
    leader_residuals : dict of str to float
        The leader's optimality conditions against its belief, each scaled by
        :func:`~stackopt.residuals.relative`.
    affine : FSESolution or None
        Feedback with linear or cross cost terms: the affine policies (the
        leader's announced one and the believed follower's, with values).
    status : Status
        The numerical solver's own outcome (through the backend's
        ``STATUS_MAP``); :func:`~stackopt.pipeline.realize.realize` grades on top of it.
    stats : SolverStats
        The solver report.
    realization : Realization or None
        How the pipeline realizes it (:meth:`realized_by`).
    failure : str or None
        Why the backend could not compute it (:meth:`failed_on`); None if it did.
    planned_leader_cost : float
        The leader's anticipated cost, when the backend computed it (NaN:
        :func:`~stackopt.pipeline.realize.planned_leader_cost` computes it from the anticipated
        play).
    follower_unique : bool or None
        The backend's own proof that the follower's response is unique (e.g.
        a positive-definite reduced Hessian), which the realized result then
        reports; None: the pipeline's finding stands.
    """

    info: str
    stats: SolverStats
    u_leader: FloatArray | None = None
    K_leader: FloatArray | None = None
    x: FloatArray | None = None
    u_follower: FloatArray | None = None
    costate: FloatArray | None = None
    K_follower: FloatArray | None = None
    V_follower: FloatArray | None = None
    closed_loop: tuple[FloatArray, FloatArray] | None = None
    V_leader: FloatArray | None = None
    leader_residuals: dict[str, float] = field(default_factory=dict)
    status: Status = Status.OPTIMAL
    affine: lqfse.FSESolution | None = None
    realization: Realization | None = None
    failure: str | None = None
    planned_leader_cost: float = float("nan")
    follower_unique: bool | None = None

    def realized_by(self, kind: str, game: Any, x0: FloatArray, **arguments: Any) -> Strategy:
        """Mark this strategy for the pipeline's ``kind`` realizer (:func:`~.realize`).

        Parameters
        ----------
        kind : str
            A key of :data:`~stackopt.pipeline.realize.REALIZERS` (``"lq"``, ``"convex"``,
            ``"feedback"``: one per game type, for one follower or k).
        game : object
            The game the realizer plays (the backend's own form of it, e.g.
            the ConvexGame of an LQGame).
        x0 : ndarray, shape (n,)
            The checked initial state.
        **arguments
            The realizer's other keyword arguments: the backend's responders
            (the TRUE follower's solve) and what it knows of the belief.

        Returns
        -------
        Strategy
            ``self``.
        """
        self.realization = Realization(kind, game, x0, arguments)
        return self

    def failed_on(self, game: Any, why: str) -> Strategy:
        """Mark this strategy as not computed (the pipeline returns a failed Result).

        Parameters
        ----------
        game : object
            The game, for the shapes of the NaN result.
        why : str
            What went wrong, for the warning and ``stats.extra["accuracy"]``.

        Returns
        -------
        Strategy
            ``self``.
        """
        self.failure = why
        self.realization = Realization("failed", game, np.zeros(0), {})
        return self


@dataclass
class Realization:
    """How the pipeline realizes a strategy: the realizer and the backend's callbacks.

    Attributes
    ----------
    kind : str
        A key of :data:`~stackopt.pipeline.realize.REALIZERS`, or ``"failed"``.
    game : object
        The game the realizer plays.
    x0 : ndarray
        The checked initial state.
    arguments : dict
        The realizer's keyword arguments besides ``tol``.
    """

    kind: str
    game: Any
    x0: FloatArray
    arguments: dict[str, Any]


def warn(message: str, category: type[Warning] = InaccurateSolutionWarning) -> None:
    """Warn with the location of the first caller outside stackopt (the user's call)."""
    level, frame = 2, sys._getframe(1)
    while frame is not None and frame.f_globals.get("__name__", "").startswith("stackopt"):
        frame = frame.f_back  # type: ignore[assignment]
        level += 1
    warnings.warn(message, category, stacklevel=level)


#: ``respond(u_leader, x0, initial_guess) -> (x, u_follower, status, residuals, report)``:
#: a backend's convex solve of the TRUE follower's problem at a fixed plan.
Responder = Callable[[FloatArray, FloatArray, "FloatArray | None"],
                     tuple[FloatArray, FloatArray, Status, dict[str, float], dict[str, Any]]]


#: ``best(j, u_leader, controls, x0) -> (cost, status)``: follower j's optimal cost given
#: the plan and the others' controls, from its own problem (not the followers' joint
#: solve), re-solved from several starts where its convexity is not certified.
BestResponseCost = Callable[[int, FloatArray, list[FloatArray], FloatArray],
                            tuple[float, Status]]


#: Extra starts of the TRUE follower's solve that check a non-quadratic follower's
#: response (its convexity is checked only at sampled points).
VERIFY_STARTS = 6


def verification_starts(u_follower: FloatArray, lower: FloatArray, upper: FloatArray
                        ) -> list[FloatArray]:
    r"""The :data:`VERIFY_STARTS` seeded starts of a follower's re-solves (``_global_gap``).

    Spread over scales :math:`10^{0..3} \max(1, |u^F|)` around the response,
    uniform inside the bounds where both are finite, clipped to them elsewhere.
    """
    rng = np.random.default_rng(0)
    base = max(1.0, float(np.max(np.abs(u_follower))))
    finite = np.isfinite(lower) & np.isfinite(upper)
    starts = []
    for k in range(VERIFY_STARTS):
        spread = base * 10.0 ** (3.0 * k / max(VERIFY_STARTS - 1, 1))
        guess = u_follower + spread * rng.standard_normal(u_follower.shape)
        box = lower + (upper - lower) * rng.uniform(size=u_follower.shape)
        starts.append(np.where(finite, box, np.clip(guess, lower, upper)))
    return starts


def best_from_starts(game: Any, respond: Responder) -> BestResponseCost:
    r"""One follower's best cost from re-solves of its own problem (the global check).

    With one follower the response ``respond`` solves is the follower's own
    problem: it is re-solved from the :data:`VERIFY_STARTS` seeded starts of
    :func:`verification_starts` (spread over scales :math:`10^{0..3}
    \max(1, |u^F|)` around the response, inside finite bounds); the best is
    the least TRUE cost of the starts that solved (infinite if none did:
    nothing better was found).  The default ``best`` of
    :func:`~stackopt.pipeline.realize_convex.realize_convex` with one
    follower; a backend passes its own with a ``respond`` that skips what only
    a played response needs.
    """
    def best(j: int, u_leader: FloatArray, controls: list[FloatArray],
             x0: FloatArray) -> tuple[float, Status]:
        lo, hi = game.follower.bounds_over(game.m_follower, game.horizon, game.time_offset)
        optimal = float("inf")
        for guess in verification_starts(controls[j], lo, hi):
            xk, uk, status, _, _ = respond(u_leader, x0, guess)
            if status.ok:
                optimal = min(optimal, float(game.follower_cost(xk, u_leader, uk)))
        return optimal, Status.OPTIMAL

    return best


__all__ = ["FEEDBACK", "OPEN_LOOP", "VERIFY_STARTS", "BestResponseCost", "Realization",
           "Responder", "Strategy", "best_from_starts", "verification_starts", "warn"]
