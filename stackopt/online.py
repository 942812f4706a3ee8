r"""Continuous intention estimation: the follower's parameters refitted at each re-plan.

The MMAE (:mod:`stackopt.estimation`) chooses among a few fixed follower
models.  :class:`~stackopt.online.ContinuousEstimator` estimates named parameters of the
follower's cost instead (``"follower.Q"``, ``"follower.R"``, ``"follower.q"``,
...), by :func:`stackopt.fit_follower` on the play observed so far, and the
leader plans against the estimate: the estimate is the leader's belief.

With re-planning at :math:`t_0 = 0 < t_1 < \dots < t_K < T`, segment k of the
play starts at :math:`x_{t_k}`, where the leader announced its strategy on
:math:`[t_k, T]` against its belief :math:`\hat\theta_k` and the follower
answered it with its TRUE parameters :math:`\theta`.  The segment is one
observation of :func:`~stackopt.fit_follower`: the play of the remaining
game from :math:`x_{t_k}` under the belief :math:`\hat\theta_k`, of which the
steps :math:`t_k, \dots, t_{k+1}` are seen.  At :math:`t_{k+1}` the
estimate is

.. math::

    \hat\theta_{k+1} = \arg\min_\vartheta \sum_{j \le k}
    \sum_{t = t_j + 1}^{t_{j+1}} \big\| x_t(\vartheta; x_{t_j}, \hat\theta_j)
    - x_t \big\|^2 / \sigma^2,

(plus the leader's controls without noise), solved by Gauss-Newton /
trust-region steps warm-started at :math:`\hat\theta_k`, where
:math:`x_t(\vartheta; x_{t_j}, \hat\theta_j)` is the realized play of
:func:`stackopt.solve` on the remaining game with the follower
:math:`\vartheta` and the leader's model :math:`\hat\theta_j`.  With a
Gaussian noise of standard deviation :math:`\sigma` on the observed states
it is the maximum-likelihood estimate from the play so far, with the
Gauss-Newton covariance of :class:`~stackopt.FollowerFit`.

What a segment tells about the follower depends on the information
structure.  Open loop: the follower's response on :math:`[t_k, T]` is its
best response to the WHOLE announced plan, future steps included; the seen
steps give :math:`B^F u^F_t = x_{t+1} - A x_t - B^L u^L_t` for
:math:`t_k \le t < t_{k+1}`, the first steps of that response, and each
depends on every parameter of the follower's cost through the optimality
conditions of its remaining problem.  The leader's plan was fixed at
:math:`t_k` against its belief, so its controls tell nothing about the
follower.  Feedback: the follower answers the announced leader gains with
its stage gains :math:`K^F_t(\theta)` (the backward sweep of the feedback
equilibrium), :math:`u^F_t = -K^F_t (A x_t + B^L u^L_t)`; a step shows
:math:`K^F_t` along one direction only (the current pre-state), so a gain is
seen whole only over several states, and the parameters are what ties the
gains of all stages together.  The leader's controls
:math:`u^L_t = -K^L_t x_t` are a function of the observed states.  In both
the controls add no information about the follower beyond the states: they
are fitted with the states when the observations are exact, and left out
under noise (they are the leader's own, exact where the states are noisy,
which one noise level per observation cannot weigh).

The estimator never sees the true follower: the game it fits is the played
game with the follower replaced by its current estimate.

The fit is that of :func:`~stackopt.fit_follower`, so the estimator works for
the games it fits: an :class:`~stackopt.LQGame` with one follower.  The
ConvexGame and NonlinearGame are refused: their fit needs
``fit_follower`` to solve and differentiate them (the casadi and ilq
differentiators of :mod:`stackopt.sensitivity` and a model solve by those
backends).
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .exceptions import GameError, StackoptWarning
from .games.lqgame import LQGame
from .games.quadratic import QuadraticCost
from .inverse import FollowerFit, fit_follower
from .result import Status
from .sensitivity.parameters import COST_FIELDS, check_names
from .solving import INFOS

FloatArray = NDArray[np.float64]

#: The names the estimator fits: the fields of the follower's cost.
FOLLOWER_NAMES = tuple(f"follower.{f}" for f in COST_FIELDS)


class ContinuousEstimator:
    r"""The follower's cost parameters, refitted on the play so far at every re-plan.

    A policy of :func:`stackopt.simulate_periodic`: at each update the leader
    plans against the current estimate
    (:meth:`~stackopt.ContinuousEstimator.next_belief`); after each
    segment the estimator observes the segment's states (and, without
    noise, the leader's controls) and refits at the next update, warm-started
    from the previous estimate (see the module docstring for the
    estimate and what a segment tells under each information structure).

    Parameters
    ----------
    model : QuadraticCost
        The leader's initial model of the follower: the belief of the first
        segment, the starting point of the first fit, and the values of the
        fields not in ``wrt``.
    wrt : str or sequence of str
        The fitted fields, names of :data:`~stackopt.online.FOLLOWER_NAMES` (e.g.
        ``"follower.R"`` or ``["follower.Q", "follower.q"]``).
    noise : float, optional
        The standard deviation :math:`\sigma` of the observed states (the
        fits are then maximum-likelihood, the covariances absolute); None
        (default): exact observations, the covariance scaled by the
        residual variance.
    max_nfev : int
        The evaluation limit of each fit (:func:`~stackopt.fit_follower`).

    Attributes
    ----------
    estimates : list of QuadraticCost
        The belief of every update of the last simulation, in order.
    fits : list of FollowerFit
        The fit of every update after the first.  A fit that fails
        (``solver_error``: a model solve failed at the estimate) leaves the
        previous estimate in place; a fit at its evaluation limit
        (``user_limit``) is used (its point is no worse than its start).
    pieces : list of dict
        The observations of the play so far, each an observation of
        :func:`~stackopt.fit_follower` (``x0``, ``x``, ``start``, ``steps``,
        ``belief``, and ``u_leader`` or ``noise``).

    Raises
    ------
    GameError
        If ``model`` is not a QuadraticCost, ``wrt`` names no follower
        field, ``noise`` is not a positive number or ``max_nfev`` not a
        positive integer.

    Examples
    --------
    >>> import stackopt as so
    >>> game = so.LQGame(A=1.2, B_leader=1.0, B_follower=0.5,
    ...                  leader=so.QuadraticCost(1, 1), follower=so.QuadraticCost(2, 1),
    ...                  horizon=6)
    >>> est = so.ContinuousEstimator(so.QuadraticCost(2, 3), wrt="follower.R")
    >>> sim = so.simulate_periodic(game, 1.0, "open_loop", 2, est)
    >>> round(float(est.estimates[-1].R[0, 0]), 6)
    1.0
    """

    def __init__(self, model: QuadraticCost, wrt: str | Sequence[str], *,
                 noise: float | None = None, max_nfev: int = 50) -> None:
        if not isinstance(model, QuadraticCost):
            raise GameError(f"model (the leader's initial model of the follower) must be a "
                            f"QuadraticCost, got {type(model).__name__}")
        self.model = model
        self.wrt = check_names(wrt, FOLLOWER_NAMES)
        if noise is not None and not (isinstance(noise, (int, float, np.floating))
                                      and not isinstance(noise, bool)
                                      and np.isfinite(noise) and noise > 0):
            raise GameError(f"noise (the std of the observed states) must be a positive "
                            f"number or None, got {noise!r}")
        self.noise = None if noise is None else float(noise)
        if isinstance(max_nfev, bool) or not isinstance(max_nfev, (int, np.integer)) \
                or max_nfev < 1:
            raise GameError(f"max_nfev (each fit's evaluation limit) must be a positive "
                            f"integer, got {max_nfev!r}")
        self.max_nfev = int(max_nfev)
        self._game: LQGame | None = None
        self._info = "open_loop"
        self.reset()

    def reset(self) -> None:
        """Forget the play: back to the initial model, no observation."""
        self._current = self.model
        self._stale = False
        self.estimates: list[QuadraticCost] = []
        self.fits: list[FollowerFit] = []
        self.pieces: list[dict[str, Any]] = []

    def start(self, game: Any, info: str) -> None:
        """Reset, and take the structure of ``game`` (its follower replaced by the model).

        Parameters
        ----------
        game : LQGame
            The played game; its TRUE follower is dropped here, never read.
        info : {"open_loop", "feedback"}

        Raises
        ------
        GameError
            For a game :func:`~stackopt.fit_follower` does not fit (not an
            LQGame, or several followers), a model that does not fit the
            game, or an unknown ``info``.
        """
        if not isinstance(game, LQGame):
            raise GameError(f"ContinuousEstimator needs an LQGame, got {type(game).__name__}: "
                            "it refits through stackopt.fit_follower, which solves and "
                            "differentiates LQ games only so far (a ConvexGame or "
                            "NonlinearGame needs the casadi/ilq differentiators of "
                            "stackopt.sensitivity in fit_follower)")
        if game.has_follower_sequence:
            raise GameError("ContinuousEstimator estimates one follower; the game has a "
                            f"sequence of {game.n_followers}")
        if info not in INFOS:
            raise GameError(f"info must be one of {INFOS}, got {info!r}")
        try:
            self._game = dataclasses.replace(game, follower=self.model)
        except GameError as exc:
            raise GameError(f"model (the leader's initial model of the follower) does not "
                            f"fit the game: {exc}") from None
        self._info = info
        self.reset()

    @property
    def current(self) -> QuadraticCost:
        """The current estimate (the initial model before any fit)."""
        return self._current

    def next_belief(self) -> QuadraticCost:
        """The belief of the next update: refit on the pieces observed since the last one.

        Returns
        -------
        QuadraticCost
            The estimate, also appended to ``estimates``.
        """
        if self._stale:
            self._refit()
        self.estimates.append(self._current)
        return self._current

    def observe(self, start: int, x: FloatArray, u_leader: FloatArray,
                belief: QuadraticCost) -> None:
        r"""Record one segment of the play.

        Parameters
        ----------
        start : int
            The stage :math:`t_k` the segment starts at.
        x : ndarray, shape (steps+1, n)
            The observed states :math:`x_{t_k}, \dots, x_{t_{k+1}}`; ``x[0]``
            is where the leader re-planned from.
        u_leader : ndarray, shape (steps, m_L)
            The leader's controls of the segment.
        belief : QuadraticCost
            The model the leader planned the segment against.
        """
        if self._game is None:
            raise GameError("ContinuousEstimator.observe before start(game, info)")
        x = np.asarray(x, dtype=float)
        piece: dict[str, Any] = {"x0": x[0], "x": x, "start": int(start),
                                 "steps": x.shape[0] - 1, "belief": belief}
        if self.noise is None:
            piece["u_leader"] = np.asarray(u_leader, dtype=float)
        else:
            piece["noise"] = self.noise
        self.pieces.append(piece)
        self._stale = True

    def _refit(self) -> None:
        """Fit the pieces so far from the current estimate; keep it if the fit fails."""
        assert self._game is not None
        game = dataclasses.replace(self._game, follower=self._current)
        with warnings.catch_warnings():
            # an unidentified direction early in the play is expected; the fit records it
            warnings.simplefilter("ignore", StackoptWarning)
            fit = fit_follower(game, self.pieces, self.wrt, self._info,
                               max_nfev=self.max_nfev)
        self.fits.append(fit)
        if fit.status in (Status.OPTIMAL, Status.USER_LIMIT):
            self._current = fit.game.follower
        self._stale = False

    def settings(self) -> dict[str, Any]:
        """JSON-safe settings (for a study's problem.json)."""
        return {"estimator": "continuous", "wrt": list(self.wrt), "noise": self.noise,
                "max_nfev": self.max_nfev}


__all__ = ["FOLLOWER_NAMES", "ContinuousEstimator"]
