r"""Receding-horizon control: re-plan a window of the game at every step, warm.

A :class:`RecedingHorizon` controller holds the game over a window of
``horizon`` stages, :math:`H`, built once (``game.with_horizon(H)``).  At
every call of :meth:`~stackopt.RecedingHorizon.step` with the current state
:math:`x_t` it solves the window from :math:`x_t`,

.. math::

    \min_{\text{leader's strategy}} J^L_{0:H}(x_t) \quad \text{against the
    follower's best response to it (under the leader's belief)},

commits to the plan (OL: the control sequence; FB: the policies) and applies
its first control, :math:`u^L_t = u^L_0` (FB: :math:`\pi^L_0(x_t)`).  The
window slides with time: the next step solves the same :math:`H`-stage game
from :math:`x_{t+1}`, warm-started from the previous plan shifted by one
stage, its last stage repeated (:func:`~stackopt.receding.shifted`).

The window is the same game at every step, so the game must be stationary:
its dynamics and costs the same at every stage (a game with per-stage
dynamics matrices is refused by ``with_horizon``; a NonlinearGame's
``dynamics`` and a PlayerModel's costs receive the stage index of the
window, ``time_offset`` to ``time_offset + H - 1``, at every re-plan).
"""

from __future__ import annotations

import time
import warnings
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .backends import Backend
from .exceptions import GameError, ReplanFailed, StackoptWarning
from .games.validation import as_vector, check_int
from .periodic import model_predictions, model_responses
from .result import Result, Status
from .segments import as_model
from .solving import INFOS, solve

FloatArray = NDArray[np.float64]


def _shift_rows(a: Any, steps: int) -> Any:
    """``a[steps:]`` with its last row repeated ``steps`` times (per item of a list)."""
    if a is None:
        return None
    if isinstance(a, list):
        return [_shift_rows(item, steps) for item in a]
    return np.concatenate([a[steps:], np.repeat(a[-1:], steps, axis=0)])


def _last_stage(result: Result, x: FloatArray) -> tuple[FloatArray, FloatArray]:
    """The controls of one more stage at ``x``: the last stage's policies (FB) or controls (OL).

    The followers' controls are stacked (a sequence of followers carries lists).
    """
    T = result.u_leader.shape[0]
    stacked = (np.concatenate([u[-1] for u in result.u_follower])
               if isinstance(result.u_follower, list) else result.u_follower[-1])
    if result.K_leader is None or result.policy_dynamics is None:
        return result.u_leader[-1], stacked
    with np.errstate(all="ignore"):
        u_leader = result.leader_policy(T - 1, x)
        followers = range(len(result.K_follower)) if isinstance(result.K_follower, list) \
            else (None,)
        u_follower = np.concatenate([result.follower_policy(T - 1, x, u_leader, j)
                                     for j in followers])
    if not (np.all(np.isfinite(u_leader)) and np.all(np.isfinite(u_follower))):
        return result.u_leader[-1], stacked
    return u_leader, u_follower


def shifted(result: Result, game: Any, steps: int = 1) -> Result:
    r"""A plan of ``game``'s horizon moved ``steps`` stages on: a warm start for the window.

    Stage :math:`s` of the shifted plan is stage :math:`s + \text{steps}` of
    ``result``; the ``steps`` new last stages repeat the last one: its gains,
    and its controls (OL) or its policies applied at the new states (FB),
    whose states follow ``game``'s dynamics.

    .. math::

        \tilde z_s = z_{s + k} \ (s < T - k), \qquad \tilde z_s = z_{T-1} \ (s \ge T - k),
        \qquad \tilde x_{s+1} = f(\tilde x_s, \tilde u^L_s, \tilde u^F_s) \ (s \ge T - k).

    Parameters
    ----------
    result : Result
        An ok result of ``game`` (horizon T).
    game : LQGame, ConvexGame or NonlinearGame
        The game ``result`` was solved on (its ``step`` extends the states).
    steps : int
        The stages elapsed, ``1 <= steps <= T``.

    Returns
    -------
    Result
        Horizon T again; costs NaN (not computed), the same status, info,
        tolerance and solver report.

    Raises
    ------
    GameError
        If ``steps`` is not an integer in ``1..T``.
    """
    T = result.u_leader.shape[0]
    steps = check_int(steps, "steps", 1)
    if steps > T:
        raise GameError(f"steps must be at most the horizon T = {T}, got {steps}")
    x, u_leader, u_follower = list(result.x[steps:]), [], []
    for _ in range(steps):
        uL, uF = _last_stage(result, x[-1])
        with np.errstate(all="ignore"):
            x.append(game.step(x[-1], uL, uF, T - 1))
        u_leader.append(uL)
        u_follower.append(uF)
    played: Any = np.concatenate([result.u_follower[steps:] if not isinstance(
        result.u_follower, list) else np.concatenate(result.u_follower, axis=1)[steps:],
        np.array(u_follower)])
    if isinstance(result.u_follower, list):  # one array per follower, as the result's
        played = np.split(played, np.cumsum([u.shape[1] for u in result.u_follower])[:-1],
                          axis=1)
    dynamics = result.policy_dynamics
    if dynamics is not None:
        dynamics = (_shift_rows(dynamics[0], steps) if dynamics[0].ndim == 3 else dynamics[0],
                    _shift_rows(dynamics[1], steps) if dynamics[1].ndim == 3 else dynamics[1])
    return Result(x=np.array(x),
                  u_leader=np.concatenate([result.u_leader[steps:], np.array(u_leader)]),
                  u_follower=played,
                  leader_cost=float("nan"),
                  follower_cost=([float("nan")] * len(result.follower_cost)
                                 if isinstance(result.follower_cost, list) else float("nan")),
                  status=result.status, info=result.info,
                  K_leader=_shift_rows(result.K_leader, steps),
                  K_follower=_shift_rows(result.K_follower, steps),
                  stats=result.stats, follower_unique=result.follower_unique, tol=result.tol,
                  follower_optimality=result.follower_optimality,
                  leader_optimality=result.leader_optimality,
                  k_leader=_shift_rows(result.k_leader, steps),
                  k_follower=_shift_rows(result.k_follower, steps), policy_dynamics=dynamics,
                  follower_cross=None if result.follower_cross is None else (
                      _shift_rows(result.follower_cross[0], steps),
                      _shift_rows(result.follower_cross[1], steps)))


def _is_estimator(belief: Any) -> bool:
    """Whether ``belief`` follows the estimator protocol of :class:`~stackopt.MMAE`."""
    return all(callable(getattr(belief, name, None)) for name in ("update", "reset")) \
        and hasattr(belief, "belief_model") and hasattr(belief, "models")


class RecedingHorizon:
    r"""A receding-horizon Stackelberg leader: re-plan a window of the game at every step.

    At each :meth:`step` from the state :math:`x_t` the leader solves the
    game over the window of ``horizon`` stages from :math:`x_t`
    (:func:`stackopt.solve` on ``game.with_horizon(horizon)``), commits to
    the plan (open loop: its controls; feedback: its policies) and applies
    the first control.  The plan is warm-started from the previous one
    shifted by the stages elapsed (:func:`~stackopt.receding.shifted`) when ``shift``
    is set.

    Parameters
    ----------
    game : LQGame, ConvexGame or NonlinearGame
        The game; its horizon is ignored (the window has ``horizon``
        stages), its dynamics and costs must be stationary (see the module
        docstring).  Its ``follower`` is the follower each plan is realized
        against, as for :func:`stackopt.solve`: with ``belief=None`` the
        leader's model of the follower (the plan's play is then the play the
        leader predicts); with a belief, the TRUE follower of a simulation
        (the play of ``last`` is what that follower does).
    info : {"open_loop", "feedback"}
        The information structure of every re-plan.
    horizon : int
        The window's length :math:`H \ge 1`.
    belief : follower model, estimator or None
        What the leader plans against: None (the game's follower), a fixed
        follower model (a QuadraticCost or PlayerModel, as ``belief`` of
        :func:`stackopt.solve`), or an estimator: an
        :class:`~stackopt.MMAE` (a :class:`~stackopt.JointMMAE` with k
        followers) or any object with its protocol (``models``, a mapping
        name -> model; ``belief_model``, the current estimate; ``update(x,
        predictions)``; ``reset()``).  The leader then plans against the
        estimator's current ``belief_model``, and each :meth:`step` first
        shows the estimator the state it is given against every model's
        one-step prediction under the plan applied at the previous step
        (each model's response to that plan, as in
        :func:`stackopt.simulate_periodic`).  The estimator is used as
        given (not reset).
    shift : bool
        Warm-start each re-plan from the previous plan shifted (default
        True); False: every re-plan is a cold solve.
    backend : str or Backend, optional
        Passed to :func:`stackopt.solve` (default: the first installed
        backend that accepts the game under ``info``).
    **solve_options
        Passed to :func:`stackopt.solve` at every re-plan (``tol``,
        ``max_iter``, backend options); ``warm_start`` is the controller's.

    Attributes
    ----------
    window : game
        The game over the window, ``game.with_horizon(horizon)``.
    last : Result or None
        The latest re-plan (whatever its status); None before the first step.
    plan : Result or None
        The plan in force: the latest re-plan whose status is ok.
    timings : list of float
        Wall-clock seconds of each step (the re-plan, the estimator's update
        and its predictions).
    statuses : list of Status
        The status of every re-plan.
    iterations : list of int or None
        The solver's iteration count of every re-plan.
    fallbacks : list of bool
        Whether each step applied the shifted previous plan because its
        re-plan failed.

    Notes
    -----
    A re-plan that fails (its status is not ok) is never applied: the step
    warns (:class:`~stackopt.StackoptWarning`), records the status, and
    applies the plan in force moved on by the stages elapsed since it was
    made, :math:`k` (open loop: its control :math:`u^L_k`; feedback: its
    policy :math:`\pi^L_k(x_t)`).  The next re-plan is warm-started from that
    plan shifted by :math:`k + 1`.  When no plan is in force (the first
    re-plan failed, or the plan in force has run out after ``horizon``
    failed steps) the step raises :class:`~stackopt.ReplanFailed`.

    Examples
    --------
    >>> import numpy as np
    >>> from stackopt import LQGame, QuadraticCost, RecedingHorizon
    >>> game = LQGame(1.2, 1.0, 0.5, QuadraticCost(1, 1), QuadraticCost(2, 1), horizon=10)
    >>> leader = RecedingHorizon(game, "feedback", horizon=5)
    >>> u = leader.step(np.array([1.0]))
    >>> u.shape, leader.statuses[-1].value
    ((1,), 'optimal')
    """

    def __init__(self, game: Any, info: str, horizon: int, belief: Any = None, *,
                 shift: bool = True, backend: str | Backend | None = None,
                 **solve_options: Any) -> None:
        if info not in INFOS:
            raise GameError(f"info must be one of {INFOS}, got {info!r}")
        if not callable(getattr(game, "with_horizon", None)):
            raise GameError(f"game must be an LQGame, ConvexGame or NonlinearGame (a dynamic "
                            f"game), got {type(game).__name__}")
        if "warm_start" in solve_options:
            raise GameError("warm_start is not an option of RecedingHorizon: each re-plan is "
                            "warm-started from the previous plan (shift=True) or cold")
        if not isinstance(shift, (bool, np.bool_)):
            raise GameError(f"shift must be True or False, got {shift!r}")
        self.horizon = check_int(horizon, "horizon (the window's length, in stages)", 1)
        self.window = game.with_horizon(self.horizon)
        self.info = info
        self.shift = bool(shift)
        self.backend = backend
        self.solve_options = solve_options
        self.estimator: Any = belief if _is_estimator(belief) else None
        self.belief = None if self.estimator is not None else as_model(game, belief)
        self.last: Result | None = None
        self.plan: Result | None = None
        self.timings: list[float] = []
        self.statuses: list[Status] = []
        self.iterations: list[int | None] = []
        self.fallbacks: list[bool] = []
        self._age = 0               # stages since the plan in force was made
        self._applied: tuple[FloatArray, FloatArray, Any] | None = None

    def reset(self) -> None:
        """Forget the plans and the previous step (the next re-plan is cold).

        The records (``timings``, ``statuses``, ...) and the estimator are kept;
        reset the estimator itself to forget its observations.
        """
        self.last = self.plan = None
        self._age = 0
        self._applied = None

    def step(self, x: ArrayLike) -> FloatArray:
        r"""Re-plan from the state ``x`` and return the leader's control to apply now.

        Parameters
        ----------
        x : array_like, shape (n,)
            The current state :math:`x_t`; with an estimator, the state
            reached by the previous step's play (the estimator observes it).

        Returns
        -------
        ndarray, shape (m_L,)
            :math:`u^L_t`: the first control of the new plan, or of the plan
            in force moved on when the re-plan failed (see the Notes of the
            class).

        Raises
        ------
        GameError
            If ``x`` is not a finite vector of n entries, or a re-plan rejects
            its arguments (see :func:`stackopt.solve`).
        ReplanFailed
            If the re-plan failed and no plan is in force to fall back on.
        """
        xv = as_vector(x, "x (the current state)", self.window.n)
        start = time.perf_counter()
        if self.estimator is not None and self._applied is not None:
            x_prev, u_prev, responses = self._applied
            self.estimator.update(xv, model_predictions(self.window, self.info, responses, 0,
                                                        x_prev, u_prev))
        belief = (as_model(self.window, self.estimator.belief_model)
                  if self.estimator is not None else self.belief)
        warm = shifted(self.plan, self.window, self._age + 1) \
            if self.shift and self.plan is not None and self._age < self.horizon else None
        result = solve(self.window, xv, info=self.info, backend=self.backend, belief=belief,
                       warm_start=warm, **self.solve_options)
        self.last = result
        self.statuses.append(result.status)
        self.iterations.append(result.stats.iterations)
        if result.status.ok:
            self.plan, self._age = result, 0
            announced = result
        else:
            self._age += 1
            if self.plan is None or self._age >= self.horizon:
                self.timings.append(time.perf_counter() - start)
                self.fallbacks.append(False)
                raise ReplanFailed(f"the re-plan from x failed ({result.status.value}) and no "
                                   "plan is in force to fall back on"
                                   + ("" if self.plan is None else
                                      f" (the last one ran out after {self.horizon} stages)"))
            warnings.warn(f"RecedingHorizon: the re-plan failed ({result.status.value}); "
                          f"applying the previous plan moved on by {self._age} stage(s)",
                          StackoptWarning, stacklevel=2)
            announced = shifted(self.plan, self.window, self._age)
        self.fallbacks.append(announced is not result)
        # a fresh plan starts at x; a plan moved on plays its policy at x (FB)
        u = (announced.leader_policy(0, xv) if announced is not result
             and announced.K_leader is not None and announced.policy_dynamics is not None
             else announced.u_leader[0].copy())
        if self.estimator is not None:
            self._applied = (xv, u, model_responses(self.window, self.info, announced, xv,
                                                    list(self.estimator.models.values())))
        self.timings.append(time.perf_counter() - start)
        return np.asarray(u)

    def __repr__(self) -> str:
        last = "none" if self.last is None else self.last.status.value
        return (f"RecedingHorizon(info={self.info!r}, horizon={self.horizon}, "
                f"steps={len(self.statuses)}, last={last})")


__all__ = ["RecedingHorizon", "shifted"]
