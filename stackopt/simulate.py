"""Rollouts with belief updates (paper Sec. III-B)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from .backends import Backend
from .exceptions import GameError
from .result import Result, SimulationResult, Status
from .solving import INFOS, solve

_STATUS_RANK = {s: i for i, s in enumerate(Status)}


def check_update_times(update_times: ArrayLike, horizon: int) -> np.ndarray:
    """Validate update times: starts at 0, strictly increasing integers, all < T."""
    times = np.asarray(update_times)
    if times.ndim != 1 or times.size == 0:
        raise GameError("update_times must be a non-empty 1-D sequence of integers")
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
             update_times: ArrayLike, backend: str | Backend = "lq",
             **options: Any) -> SimulationResult:
    r"""Play the game with belief updates at ``update_times``.

    At :math:`t_k` = ``update_times[k]`` the leader solves the remaining game
    on :math:`[t_k, T]` from the current state under ``beliefs[k]`` and
    announces its plan (OL) or gains (FB); the follower best-responds with its
    TRUE cost to the announced remainder; the system runs to :math:`t_{k+1}`.

    Parameters
    ----------
    game : LQGame or ConvexGame
    x0 : array_like, shape (n,)
    info : {"open_loop", "feedback"}
    beliefs : sequence
        One follower model per update (``None`` means the true follower).
    update_times : sequence of int
        ``update_times[0] == 0``, strictly increasing, all < T.
    backend : str or Backend
        Passed to :func:`stackopt.solve` for every segment.
    **options
        Passed to the backend unchanged.

    Returns
    -------
    SimulationResult
        ``segment_costs[k]`` is :math:`J^L_{t_k:t_{k+1}-1}` (the last one
        :math:`J^L_{t_K:T}`, with the terminal term); they add up to
        ``leader_cost``.  If a segment solve fails, the status says so and
        the rest of the trajectory is NaN.
    """
    if info not in INFOS:
        raise GameError(f"info must be one of {INFOS}, got {info!r}")
    T = game.horizon
    times = check_update_times(update_times, T)
    beliefs = list(beliefs)
    if len(beliefs) != times.size:
        raise GameError(f"beliefs has {len(beliefs)} entries but update_times has {times.size}")
    x_now = game.check_x0(x0)
    n, mL, mF = game.n, game.m_leader, game.m_follower
    x = np.full((T + 1, n), np.nan)
    uL = np.full((T, mL), np.nan)
    uF = np.full((T, mF), np.nan)
    KL = np.full((T, mL, n), np.nan) if info == "feedback" else None
    KF = np.full((T, mF, n), np.nan) if info == "feedback" else None
    x[0] = x_now
    bounds = list(times) + [T]
    segments: list[Result] = []
    status = Status.OPTIMAL
    for k, (start, stop) in enumerate(zip(bounds[:-1], bounds[1:])):
        seg = solve(game.remaining(start), x_now, info=info, backend=backend,
                    belief=beliefs[k], **options)
        segments.append(seg)
        if _STATUS_RANK[seg.status] > _STATUS_RANK[status]:
            status = seg.status
        if not seg.status.ok:
            break
        steps = stop - start
        x[start + 1:stop + 1] = seg.x[1:steps + 1]
        uL[start:stop] = seg.u_leader[:steps]
        uF[start:stop] = seg.u_follower[:steps]
        if KL is not None and KF is not None and seg.K_leader is not None \
                and seg.K_follower is not None:
            KL[start:stop] = seg.K_leader[:steps]
            KF[start:stop] = seg.K_follower[:steps]
        x_now = x[stop]
    done = status.ok
    seg_costs = np.array([game.leader_cost(x, uL, uF, a, b) if done else np.nan
                          for a, b in zip(bounds[:-1], bounds[1:])])
    return SimulationResult(
        x=x, u_leader=uL, u_follower=uF,
        leader_cost=float(seg_costs.sum()),
        follower_cost=game.follower_cost(x, uL, uF) if done else float("nan"),
        segment_costs=seg_costs, beliefs=beliefs, update_times=times, status=status,
        info=info, K_leader=KL, K_follower=KF, segments=segments)


def simulate_belief_update(game: Any, x0: ArrayLike, info: str, b1: Any, b2: Any, tau: int,
                           backend: str | Backend = "lq", **options: Any) -> SimulationResult:
    r"""The paper's two-belief case: ``b1`` on :math:`[0, \\tau)`, ``b2`` from ``tau`` on.

    Parameters
    ----------
    tau : int
        Update time in ``1..T``; ``tau == T`` means no update (``b2`` unused).

    See Also
    --------
    simulate : the general case.
    """
    T = game.horizon
    if isinstance(tau, bool) or not isinstance(tau, (int, np.integer)) or not 1 <= tau <= T:
        raise GameError(f"tau must be an integer in 1..{T} (T = no update), got {tau!r}")
    if tau == T:
        return simulate(game, x0, info, [b1], [0], backend=backend, **options)
    return simulate(game, x0, info, [b1, b2], [0, int(tau)], backend=backend, **options)
