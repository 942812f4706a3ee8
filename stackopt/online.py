r"""Continuous intention estimation: the follower's parameters refitted at each re-plan.

The MMAE (:mod:`stackopt.estimation`) chooses among a few fixed follower
models.  :class:`~stackopt.online.ContinuousEstimator` estimates named parameters of the
follower instead, by :func:`stackopt.fit_follower` on the play observed so
far, and the leader plans against the estimate: the estimate is the leader's
belief.  On an :class:`~stackopt.LQGame` the parameters are the fields of the
follower's cost (``"follower.Q"``, ``"follower.R"``, ``"follower.q"``, ...);
on a :class:`~stackopt.ConvexGame` or :class:`~stackopt.NonlinearGame` those
the follower's :class:`~stackopt.PlayerModel` declares
(``parameters={name: value}``: ``"follower.<name>"``).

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

On a general game the same holds with the follower's best response to
the announced plan (open loop) given by its KKT conditions instead of the
LQ optimality conditions: the seen steps are the first steps of the
response of the model :math:`\vartheta` to the plan the leader computed
against :math:`\hat\theta_k`, solved and differentiated by the ``casadi``
backend.

The fit is that of :func:`~stackopt.fit_follower`, so the estimator works for
the games it fits, with one follower: an :class:`~stackopt.LQGame` (open loop
and feedback), a ConvexGame or NonlinearGame under open-loop information
(``casadi``) and, without constraints, under feedback (``ilq``, whose fixed
point ``stackopt.sensitivity.ilq`` differentiates;
:func:`stackopt.inverse.fit_backend`).
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .exceptions import GameError, StackoptWarning
from .games.convex import ConvexGame
from .games.lqgame import LQGame
from .games.nonlinear import NonlinearGame
from .games.player import PlayerModel
from .games.quadratic import QuadraticCost
from .inverse import FollowerFit, fit_backend, fit_follower
from .result import Status
from .sensitivity.parameters import COST_FIELDS, check_names

FloatArray = NDArray[np.float64]

#: The names the estimator fits on an LQGame: the fields of the follower's cost.
FOLLOWER_NAMES = tuple(f"follower.{f}" for f in COST_FIELDS)


class ContinuousEstimator:
    r"""The follower's parameters, refitted on the play so far at every re-plan.

    A policy of :func:`stackopt.simulate_periodic`: at each update the leader
    plans against the current estimate
    (:meth:`~stackopt.ContinuousEstimator.next_belief`); after each
    segment the estimator observes the segment's states (and, without
    noise, the leader's controls) and refits at the next update,
    warm-started from the previous estimate:

    .. math::

        \hat\theta_{k+1} = \arg\min_\vartheta \sum_{j \le k}
        \sum_{t = t_j + 1}^{t_{j+1}} \big\| x_t(\vartheta; x_{t_j}, \hat\theta_j)
        - x_t \big\|^2 / \sigma^2,

    with :math:`x_t(\vartheta; x_{t_j}, \hat\theta_j)` the realized play of the
    remaining game from :math:`x_{t_j}` when the leader plans against
    :math:`\hat\theta_j` and the follower is :math:`\vartheta`
    (:func:`~stackopt.fit_follower`, started at :math:`\hat\theta_k`; see the
    module docstring for what a segment tells under each information
    structure).

    Parameters
    ----------
    model : QuadraticCost or PlayerModel
        The leader's initial model of the follower: the belief of the first
        segment, the starting point of the first fit, and the values of the
        parameters not in ``wrt``.  A QuadraticCost for an
        :class:`~stackopt.LQGame`; a PlayerModel with ``parameters=`` for a
        ConvexGame or NonlinearGame (its functions and constraints are the
        leader's structural model of the follower, its parameter values the
        estimate).
    wrt : str or sequence of str
        The fitted parameters: for a QuadraticCost names of
        :data:`~stackopt.online.FOLLOWER_NAMES` (e.g. ``"follower.R"`` or
        ``["follower.Q", "follower.q"]``); for a PlayerModel
        ``"follower.<name>"`` for names of its ``parameters``.
    noise : float, optional
        The standard deviation :math:`\sigma` of the observed states (the
        fits are then maximum-likelihood, the covariances absolute); None
        (default): exact observations, the covariance scaled by the
        residual variance.
    max_nfev : int
        The evaluation limit of each fit (:func:`~stackopt.fit_follower`).
    **options
        Passed unchanged to the model solves of each fit (``fit_follower``'s
        ``**options``, e.g. ``tol`` of the casadi backend); give the play's
        solves (``simulate_periodic``'s options) the same accuracy, or the
        fit sees the gap between the two as noise.

    Attributes
    ----------
    estimates : list of QuadraticCost or PlayerModel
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
        If ``model`` is not a QuadraticCost or a PlayerModel with
        parameters, ``wrt`` names none of its parameters, ``noise`` is not a
        positive number or ``max_nfev`` not a positive integer.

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

    def __init__(self, model: QuadraticCost | PlayerModel, wrt: str | Sequence[str], *,
                 noise: float | None = None, max_nfev: int = 50, **options: Any) -> None:
        if isinstance(model, QuadraticCost):
            known: Sequence[str] = FOLLOWER_NAMES
        elif isinstance(model, PlayerModel):
            known = [f"follower.{name}" for name in model.parameters or {}]
            if not known:
                raise GameError("model (the leader's initial model of the follower) is a "
                                "PlayerModel without parameters: declare the estimated ones "
                                "with parameters={name: value}")
        else:
            raise GameError(f"model (the leader's initial model of the follower) must be a "
                            f"QuadraticCost or a PlayerModel, got {type(model).__name__}")
        self.model = model
        self.wrt = check_names(wrt, known)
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
        self.options = dict(options)
        self._game: Any = None
        self._info = "open_loop"
        self.reset()

    def reset(self) -> None:
        """Forget the play: back to the initial model, no observation."""
        self._current = self.model
        self._stale = False
        self.estimates: list[Any] = []
        self.fits: list[FollowerFit] = []
        self.pieces: list[dict[str, Any]] = []

    def start(self, game: Any, info: str) -> None:
        """Reset, and take the structure of ``game`` (its follower replaced by the model).

        Parameters
        ----------
        game : LQGame, ConvexGame or NonlinearGame
            The played game, with one follower; its TRUE follower is dropped
            here, never read.
        info : {"open_loop", "feedback"}

        Raises
        ------
        GameError
            For a game :func:`~stackopt.fit_follower` does not fit (another
            kind, several followers, or feedback on a general game without a
            differentiator of its feedback results), a model of the other
            kind (a QuadraticCost for a general game, a PlayerModel for an
            LQGame) or that does not fit the game, or an unknown ``info``.
        """
        if not isinstance(game, (LQGame, ConvexGame, NonlinearGame)):
            raise GameError(f"ContinuousEstimator needs an LQGame, ConvexGame or "
                            f"NonlinearGame, got {type(game).__name__}")
        if game.has_follower_sequence:
            raise GameError("ContinuousEstimator estimates one follower; the game has a "
                            f"sequence of {game.n_followers}")
        fit_backend(game, info)  # refuses what a fit would refuse, before the play starts
        lq = isinstance(game, LQGame)
        if lq != isinstance(self.model, QuadraticCost):
            want = "QuadraticCost" if lq else "PlayerModel with parameters"
            raise GameError(f"model (the leader's initial model of the follower) must be a "
                            f"{want} for a {type(game).__name__}, got "
                            f"{type(self.model).__name__}")
        try:
            self._game = dataclasses.replace(game, follower=self.model)  # type: ignore[arg-type]
        except GameError as exc:
            raise GameError(f"model (the leader's initial model of the follower) does not "
                            f"fit the game: {exc}") from None
        self._info = info
        self.reset()

    @property
    def current(self) -> Any:
        """The current estimate (the initial model before any fit)."""
        return self._current

    def next_belief(self) -> Any:
        """The belief of the next update: refit on the pieces observed since the last one.

        Returns
        -------
        QuadraticCost or PlayerModel
            The estimate, also appended to ``estimates``.
        """
        if self._stale:
            self._refit()
        self.estimates.append(self._current)
        return self._current

    def observe(self, start: int, x: FloatArray, u_leader: FloatArray, belief: Any) -> None:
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
        belief : QuadraticCost or PlayerModel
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
                               max_nfev=self.max_nfev, **self.options)
        self.fits.append(fit)
        if fit.status in (Status.OPTIMAL, Status.USER_LIMIT):
            self._current = fit.game.follower
        self._stale = False

    def settings(self) -> dict[str, Any]:
        """JSON-safe settings (for a study's problem.json)."""
        out: dict[str, Any] = {"estimator": "continuous", "wrt": list(self.wrt),
                               "noise": self.noise, "max_nfev": self.max_nfev}
        if self.options:
            out["options"] = {key: list(v) if isinstance(v, tuple) else v
                              for key, v in self.options.items()}
        return out


__all__ = ["FOLLOWER_NAMES", "ContinuousEstimator"]
