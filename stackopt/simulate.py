"""Rollouts with belief updates (paper Sec. III-B)."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from .backends import Backend
from .exceptions import GameError
from .periodic import PeriodicSimulationResult as PeriodicSimulationResult
from .periodic import model_predictions as model_predictions
from .periodic import model_responses as model_responses
from .periodic import simulate_periodic as simulate_periodic
from .result import SimulationResult
from .segments import as_model, play_segments
from .solving import INFOS


def check_update_times(update_times: ArrayLike, horizon: int) -> np.ndarray:
    """Validate update times: starts at 0, strictly increasing integers, all < T.

    Parameters
    ----------
    update_times : array_like of int, shape (K,)
        The candidate update times; integral floats (``3.0``) are accepted,
        booleans are not.
    horizon : int
        The horizon T.

    Returns
    -------
    ndarray of int, shape (K,)
        The times as an integer array.

    Raises
    ------
    GameError
        If ``update_times`` is empty or not 1-D, not integral, does not start
        at 0, is not strictly increasing or reaches T.
    """
    try:
        times = np.asarray(update_times)
    except ValueError:  # ragged nesting
        raise GameError("update_times (the stages where the leader re-plans) must be a "
                        "non-empty 1-D sequence of integers") from None
    if times.ndim != 1 or times.size == 0:
        raise GameError("update_times (the stages where the leader re-plans) must be a "
                        "non-empty 1-D sequence of integers")
    if times.dtype == bool:
        raise GameError(f"update_times must be integers, got booleans {times.tolist()}")
    if times.dtype.kind not in "iuf" or any(isinstance(t, (bool, np.bool_))
                                            for t in times.tolist()):
        raise GameError(f"update_times (the stages where the leader re-plans) must be "
                        f"integers, got {times.tolist()!r}")
    if not np.issubdtype(times.dtype, np.integer):
        if not np.all(np.equal(np.mod(times, 1), 0)):
            raise GameError(f"update_times must be integers, got {times.tolist()}")
        times = times.astype(int)
    if times[0] != 0:
        raise GameError(f"update_times[0] must be 0, got {int(times[0])}")
    if np.any(np.diff(times) <= 0):
        raise GameError(f"update_times must be strictly increasing, got {times.tolist()}")
    if times[-1] >= horizon:
        raise GameError(f"update_times must be < horizon T = {horizon}, got {times.tolist()}")
    return times.astype(int)


def simulate(game: Any, x0: ArrayLike, info: str, beliefs: Sequence[Any],
             update_times: ArrayLike, backend: str | Backend | None = None,
             **options: Any) -> SimulationResult:
    r"""Play the game with belief updates at ``update_times``.

    At :math:`t_k` = ``update_times[k]`` the leader solves the remaining game
    on :math:`[t_k, T]` from the current state under ``beliefs[k]`` and
    announces its plan (OL) or gains (FB); the follower best-responds with its
    TRUE cost to the announced remainder; the system runs to :math:`t_{k+1}`.

    Parameters
    ----------
    game : LQGame, ConvexGame or NonlinearGame
        The game; its ``follower`` is the TRUE follower cost.  Each segment
        is solved by :func:`stackopt.solve` (by default the first installed
        backend that accepts the game under ``info``: ``lq`` for an LQGame,
        ``casadi`` in open loop and ``ilq`` in feedback for the others); a
        combination no backend accepts raises the GameError of ``solve``.
    x0 : array_like, shape (n,)
        Initial state.
    info : {"open_loop", "feedback"}
        Information structure of every segment solve.
    beliefs : sequence
        One follower model per update (``None`` means the true follower; a
        QuadraticCost on a general game is the unconstrained follower model
        of that cost).  For an LQGame with a sequence of k followers, each
        entry is itself a belief of :func:`stackopt.solve`: a sequence of k
        models (None for a true follower), or None for all the truth; the
        realized play of each segment is the TRUE followers' Nash response
        to the announced remainder.
    update_times : sequence of int
        ``update_times[0] == 0``, strictly increasing, all < T.
    backend : str or Backend, optional
        Passed to :func:`stackopt.solve` for every segment; default None (the
        first installed backend that accepts the game).
    **options
        Passed to the backend unchanged.

    Returns
    -------
    SimulationResult
        ``segment_costs[k]`` is :math:`J^L_{t_k:t_{k+1}-1}` (the last one
        :math:`J^L_{t_K:T}`, with the terminal term); they add up to
        ``leader_cost``.  If a segment solve fails, the status says so and
        the rest of the trajectory is NaN.  ``status`` is the worst segment
        status; the costs are NaN unless it is ok.  With a sequence of
        followers, ``u_follower``, ``follower_cost`` and (FB) ``K_follower``
        are lists with one entry per follower, as in :class:`~stackopt.Result`.

    Raises
    ------
    GameError
        If ``info``, ``x0`` or ``update_times`` is malformed, ``beliefs`` and
        ``update_times`` differ in length, or a segment solve rejects its
        arguments (see :func:`stackopt.solve`).
    BackendNotFound
        If ``backend`` is unknown or not installed.
    """
    if info not in INFOS:
        raise GameError(f"info must be one of {INFOS}, got {info!r}")
    T = game.horizon
    times = check_update_times(update_times, T)
    if isinstance(beliefs, (str, bytes)) or not isinstance(beliefs, Iterable):
        raise GameError(f"beliefs (the follower model of each segment, one per update time) "
                        f"must be a sequence, got {type(beliefs).__name__}; for one model on "
                        f"every segment pass [belief] * len(update_times)")
    beliefs = list(beliefs)
    if len(beliefs) != times.size:
        raise GameError(f"beliefs has {len(beliefs)} entries but update_times has {times.size}")
    bounds = list(times) + [T]
    play = play_segments(game, game.check_x0(x0), info, bounds,
                         lambda k: as_model(game, beliefs[k]), backend, options)
    return SimulationResult(**play.fields(), beliefs=beliefs, update_times=times, info=info)


def simulate_belief_update(game: Any, x0: ArrayLike, info: str, b1: Any, b2: Any,
                           tau: int | Sequence[int], backend: str | Backend | None = None,
                           **options: Any) -> SimulationResult:
    r"""The paper's two-belief case: ``b1`` on :math:`[0, \tau)`, ``b2`` from ``tau`` on.

    ``simulate(game, x0, info, [b1, b2], [0, tau], ...)``, or
    ``simulate(game, x0, info, [b1], [0], ...)`` when ``tau == T``.

    With k followers (an LQGame with a sequence of followers), ``b1`` and
    ``b2`` hold one model per follower and ``tau`` may give one update time
    per follower, :math:`\tau_j`: the leader believes :math:`b^1_j` about
    follower j before :math:`\tau_j` and :math:`b^2_j` from :math:`\tau_j`
    on.  It re-plans at every distinct :math:`\tau_j < T` (and at 0), each
    time under the beliefs current then:

    .. math::

        t_0 = 0 < t_1 < \dots \text{ the distinct } \tau_j < T, \qquad
        b_j(t_i) = b^1_j \text{ if } t_i < \tau_j \text{ else } b^2_j,

    i.e. ``simulate`` with those update times and belief tuples.  A single
    ``tau`` is every follower's update time (one re-plan, two segments).

    Parameters
    ----------
    game : LQGame, ConvexGame or NonlinearGame
        The game; its ``follower`` is the TRUE follower cost (see :func:`simulate`).
    x0 : array_like, shape (n,)
        Initial state.
    info : {"open_loop", "feedback"}
        Information structure.
    b1, b2 : follower model or None; with k followers a sequence of k (or None)
        The beliefs before and from ``tau`` on (None: the true follower; with
        k followers, None for all of them, or None entries for some).
    tau : int, or (k followers) a sequence of k ints
        Update time in ``1..T``; ``tau == T`` means no update (``b2`` unused).
        Per follower with k followers: ``tau[j]`` is follower j's.
    backend : str or Backend
        Passed to :func:`stackopt.solve`; default None (the first installed
        backend that accepts the game).
    **options
        Passed to the backend unchanged.

    Returns
    -------
    SimulationResult
        With ``segment_costs`` :math:`[J^L_{0:\tau-1}, J^L_{\tau:T}]` (one
        entry, :math:`J^L_{0:T}`, when ``tau == T``); with per-follower
        update times one entry per segment between the distinct times.
        ``beliefs`` holds the belief (tuple) of each segment.

    Notes
    -----
    The leader RE-PLANS at ``tau`` even when its belief does not change, so
    under open loop ``simulate_belief_update(game, x0, "open_loop", None,
    None, tau)`` is not the play of ``solve(game, x0)``: an open-loop
    Stackelberg plan is not time-consistent, and the plan made at ``tau``
    from the state reached differs from the tail of the plan made at 0.  The
    old tail is still available to the re-plan, and the TRUE follower's
    response to it on :math:`[\tau, T]` is the tail of its response (the
    principle of optimality for the follower's own problem), so the
    re-planned leader cost is at most ``solve``'s:
    :math:`J^L_{\text{sim}} \le J^L_{\text{solve}}` (the first segment is
    the same).  Under feedback the equilibrium is time-consistent (subgame
    perfect): the re-plan reproduces the tail, and the simulation is the
    play of ``solve`` up to the solver's tolerance.

    Raises
    ------
    GameError
        If ``tau`` is not an integer in ``1..T`` (or, with k followers, not
        such an integer or a sequence of k of them), ``b1`` / ``b2`` do not
        have one entry per follower, or as :func:`simulate`.
    BackendNotFound
        If ``backend`` is unknown or not installed.

    See Also
    --------
    simulate : the general case.
    """
    T = game.horizon
    if getattr(game, "has_follower_sequence", False):
        times, beliefs = _follower_updates(game, b1, b2, tau)
        return simulate(game, x0, info, beliefs, times, backend=backend, **options)
    if isinstance(tau, bool) or not isinstance(tau, (int, np.integer)) or not 1 <= tau <= T:
        raise GameError(f"tau must be an integer in 1..{T} (T = no update), got {tau!r}")
    if tau == T:
        return simulate(game, x0, info, [b1], [0], backend=backend, **options)
    return simulate(game, x0, info, [b1, b2], [0, int(tau)], backend=backend, **options)


def _follower_beliefs(game: Any, belief: Any, name: str) -> list[Any]:
    """``belief`` of a k-follower game as a list of k entries (None: every truth)."""
    k = game.n_followers
    if belief is None:
        return [None] * k
    if not isinstance(belief, (list, tuple)) or len(belief) != k:
        raise GameError(f"{name} must be a sequence with one model per follower ({k}; None "
                        f"for a true follower), or None for all the truth, got {belief!r}")
    return list(belief)


def _follower_updates(game: Any, b1: Any, b2: Any, tau: Any) -> tuple[list[int], list[Any]]:
    r"""Update times and belief tuples of per-follower update times :math:`\tau_j`."""
    T, k = game.horizon, game.n_followers
    first = _follower_beliefs(game, b1, "b1")
    second = _follower_beliefs(game, b2, "b2")
    taus = [tau] * k if not isinstance(tau, (list, tuple, np.ndarray)) else list(tau)
    if len(taus) != k:
        raise GameError(f"tau has {len(taus)} entries, expected an integer or one update "
                        f"time per follower ({k})")
    for j, t in enumerate(taus):
        if isinstance(t, bool) or not isinstance(t, (int, np.integer)) or not 1 <= t <= T:
            raise GameError(f"tau[{j}] must be an integer in 1..{T} (T = no update for "
                            f"follower {j}), got {t!r}")
    times = [0] + sorted({int(t) for t in taus if t < T})
    beliefs = [tuple(first[j] if start < taus[j] else second[j] for j in range(k))
               for start in times]
    return times, beliefs
