r"""A play assembled from segment solves: the loop of every simulation with re-planning.

The leader re-plans at update times :math:`t_0 = 0 < t_1 < \dots < t_K < T`:
on each segment :math:`[t_k, t_{k+1})` it solves the remaining game from the
state reached, under the belief of that update, and the first
:math:`t_{k+1} - t_k` steps of the realized play are kept.  :func:`play_segments`
runs that loop for :func:`stackopt.simulate` and
:func:`stackopt.simulate_periodic` (which adds warm starts and an estimator's
observations through its ``observe`` hook).
"""

from __future__ import annotations

from collections.abc import Callable, Hashable, MutableMapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .backends import Backend
from .result import Result, Status
from .solving import solve

#: The rank of each status, worst last (the order of :class:`~stackopt.Status`).
STATUS_RANK = {s: i for i, s in enumerate(Status)}


def as_model(game: Any, belief: Any) -> Any:
    """A QuadraticCost belief of a general game as a follower PlayerModel (no constraints).

    A sequence (one belief per follower) is mapped entry by entry; on an
    LQGame, and for any other belief, ``belief`` itself.

    Parameters
    ----------
    game : LQGame, ConvexGame or NonlinearGame
        The game the belief is for.
    belief : Any
        A follower model, None, or a sequence of them.

    Returns
    -------
    Any
        The belief as :func:`stackopt.solve` takes it on ``game``.
    """
    from .games.lqgame import LQGame
    from .games.player import PlayerModel
    from .games.quadratic import QuadraticCost

    if isinstance(game, LQGame):
        return belief
    if isinstance(belief, (tuple, list)):   # one model per follower
        return [as_model(game, b) for b in belief]
    if isinstance(belief, QuadraticCost):
        return PlayerModel.from_quadratic(belief, "follower")
    return belief


def empty_play(game: Any, info: str, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray, Any,
                                                                np.ndarray | None, Any]:
    """NaN-filled x, u_leader, u_follower (and FB gains) for a play of ``game`` from ``x0``.

    NaN, not zeros: a segment that fails leaves the rest of the play visibly
    unknown.  With a sequence of followers ``u_follower`` and ``K_follower``
    are lists, one array per follower (the layout of a k-follower Result).
    """
    T, n, mL = game.horizon, game.n, game.m_leader
    x = np.full((T + 1, n), np.nan)
    x[0] = x0
    feedback = info == "feedback"
    KL = np.full((T, mL, n), np.nan) if feedback else None
    if getattr(game, "has_follower_sequence", False):
        sizes = game.m_followers
        return (x, np.full((T, mL), np.nan), [np.full((T, m), np.nan) for m in sizes], KL,
                [np.full((T, m, n), np.nan) for m in sizes] if feedback else None)
    mF = game.m_follower
    return (x, np.full((T, mL), np.nan), np.full((T, mF), np.nan), KL,
            np.full((T, mF, n), np.nan) if feedback else None)


def _copy_rows(dest: Any, src: Any, start: int, stop: int) -> None:
    """``dest[start:stop] = src[:stop - start]``, per follower when both are lists."""
    if isinstance(dest, list):
        for d, s_ in zip(dest, src):
            d[start:stop] = s_[:stop - start]
    else:
        dest[start:stop] = src[:stop - start]


@dataclass
class Play:
    """The play of :func:`play_segments`: the arrays, the segments and their outcome.

    Attributes
    ----------
    x, u_leader, u_follower, K_leader, K_follower
        As in :class:`~stackopt.SimulationResult` (NaN after a failed segment).
    segments : list of Result
        The segment solves, in order (the last one the failed one, if any).
    beliefs : list
        The belief of each segment solve, as passed to :func:`stackopt.solve`.
    status : Status
        The worst segment status.
    segment_costs : ndarray, shape (K+1,)
        The leader's cost of each segment (NaN unless ``status`` is ok).
    follower_cost : float or list of float
        The TRUE followers' costs of the whole play (NaN unless ``status`` is ok).
    """

    x: np.ndarray
    u_leader: np.ndarray
    u_follower: Any
    K_leader: np.ndarray | None
    K_follower: Any
    segments: list[Result]
    beliefs: list[Any]
    status: Status
    segment_costs: np.ndarray
    follower_cost: Any

    def fields(self) -> dict[str, Any]:
        """The keyword arguments of a :class:`~stackopt.SimulationResult` of this play."""
        return dict(x=self.x, u_leader=self.u_leader, u_follower=self.u_follower,
                    leader_cost=float(self.segment_costs.sum()),
                    follower_cost=self.follower_cost, segment_costs=self.segment_costs,
                    status=self.status, K_leader=self.K_leader, K_follower=self.K_follower,
                    segments=self.segments)


#: What :func:`play_segments` calls after each solved segment: ``observe(remaining,
#: seg, belief, start, stop, x, u_leader)`` with the remaining game, the segment's
#: solve and belief, its bounds and the play's arrays (filled up to ``stop``).
Observer = Callable[[Any, Result, Any, int, int, np.ndarray, np.ndarray], None]


def shared_entry(shared: MutableMapping[Any, Any] | None, anchors: tuple[Any, ...],
                 values: tuple[Hashable, ...], compute: Callable[[], Any]) -> Any:
    """``compute()``, kept in ``shared`` and returned again for the same inputs.

    The entry is keyed by the identities of ``anchors`` (objects the result
    depends on: a game, a belief, a backend, a solve) and by ``values``
    (hashable data: a state's bytes, the information structure), and holds
    the anchors themselves, so that a key is never matched by other objects
    that reuse a freed object's id.  No mapping (None): ``compute()``.

    Parameters
    ----------
    shared : mutable mapping or None
        The caller's mapping (e.g. one per chunk of a study); never a module's.
    anchors : tuple
        The objects the result depends on, compared by identity.
    values : tuple of hashable
        The rest of what it depends on, compared by equality.
    compute : callable
        Computes the result (a pure function of the anchors and values).

    Returns
    -------
    Any
        The result of ``compute()`` for these inputs.
    """
    if shared is None:
        return compute()
    key = (tuple(map(id, anchors)), values)
    entry = shared.get(key)
    if entry is not None and all(a is b for a, b in zip(entry[0], anchors)):
        return entry[1]
    result = compute()
    shared[key] = (anchors, result)
    return result


@dataclass
class SharedSegments:
    """What :func:`play_segments` needs to share segment solves between plays.

    Attributes
    ----------
    store : mutable mapping
        The caller's mapping (e.g. one per run of a study; never a module's).
    anchors : tuple
        Objects the solves depend on besides the game, backend and beliefs
        (the option values), compared by identity.
    values : tuple of hashable
        Data they depend on besides ``x0``, ``info`` and the update times (the
        option names), compared by equality.
    belief_key : callable
        ``belief_key(k)``: the object segment k's belief was made from
        (before :func:`as_model`), called just after ``belief_at(k)``;
        compared by identity.
    """

    store: MutableMapping[Any, Any]
    anchors: tuple[Any, ...]
    values: tuple[Hashable, ...]
    belief_key: Callable[[int], Any]


def play_segments(game: Any, x0: np.ndarray, info: str, bounds: Sequence[int],
                  belief_at: Callable[[int], Any], backend: str | Backend | None,
                  options: dict[str, Any], *, warm: bool = False,
                  observe: Observer | None = None,
                  shared: SharedSegments | None = None) -> Play:
    r"""Solve and play each segment :math:`[t_k, t_{k+1})` of ``bounds`` in turn.

    Segment k is :func:`stackopt.solve` of ``game.remaining(t_k)`` from the
    state reached, under ``belief_at(k)`` (called just before the solve, so it
    sees what ``observe`` recorded), with ``options``; with ``warm``, each
    solve after the first starts from the previous plan's tail
    (:meth:`~stackopt.Result.tail`) unless ``options`` has a ``warm_start``.
    The first :math:`t_{k+1} - t_k` steps of its realized play are kept; a
    segment whose status is not ok ends the play there.

    Parameters
    ----------
    game : LQGame, ConvexGame or NonlinearGame
    x0 : ndarray, shape (n,)
        The checked initial state.
    info : {"open_loop", "feedback"}
    bounds : sequence of int
        :math:`t_0 = 0, t_1, \dots, t_K, T`.
    belief_at : callable
        ``belief_at(k)``: the belief of segment k, as :func:`stackopt.solve` takes it.
    backend : str or Backend or None
    options : dict
        Passed to every solve.
    warm : bool
        Warm-start from the previous segment's tail; default False.
    observe : callable, optional
        Called after each segment that was ok (:data:`Observer`).
    shared : SharedSegments, optional
        Segment solves shared between plays: segment k's solve is looked up
        (:func:`shared_entry`) by the game, ``x0``, ``info``, ``backend``,
        ``warm``, the update times up to its own, the belief objects of
        segments 0..k (``shared.belief_key``) and
        ``shared.anchors`` / ``shared.values``: everything it depends on, so
        that two plays whose updates and beliefs agree so far (the plays of
        a study that differ in their re-planning period, before the second
        update; an estimator whose beliefs were a fixed policy's) solve it
        once.  The remaining games (:meth:`~stackopt.NonlinearGame.remaining`)
        are kept in ``shared.store`` too.  Default None: every solve is made.

    Returns
    -------
    Play
    """
    x, uL, uF, KL, KF = empty_play(game, info, x0)
    segments: list[Result] = []
    beliefs: list[Any] = []
    status = Status.OPTIMAL
    x_now, previous = x0, 0
    chosen: list[Any] = []  # the belief objects so far (shared's keys)
    for k, (start, stop) in enumerate(zip(bounds[:-1], bounds[1:])):
        belief = belief_at(k)
        beliefs.append(belief)
        # a pure function of the game and start, validated anew at every call (its
        # dynamics traced): shared between the plays of ``shared`` too
        remaining = (game.remaining(start) if shared is None else
                     shared_entry(shared.store, (game,), ("remaining", start),
                                  lambda: game.remaining(start)))
        warm_now = warm and bool(segments) and "warm_start" not in options

        def segment_solve() -> Result:
            if warm_now:
                return solve(remaining, x_now, info=info, backend=backend, belief=belief,
                             warm_start=segments[-1].tail(start - previous), **options)
            return solve(remaining, x_now, info=info, backend=backend, belief=belief,
                         **options)

        if shared is None:
            seg = segment_solve()
        else:
            chosen.append(shared.belief_key(k))
            seg = shared_entry(shared.store, (game, backend, *shared.anchors, *chosen),
                               (np.asarray(x0, dtype=float).tobytes(), np.shape(x0), info,
                                warm, tuple(bounds[:k + 1]), *shared.values), segment_solve)
        previous = start
        segments.append(seg)
        status = max(status, seg.status, key=STATUS_RANK.__getitem__)
        if not seg.status.ok:
            break
        steps = stop - start
        x[start + 1:stop + 1] = seg.x[1:steps + 1]
        uL[start:stop] = seg.u_leader[:steps]
        _copy_rows(uF, seg.u_follower, start, stop)
        if KL is not None and KF is not None and seg.K_leader is not None \
                and seg.K_follower is not None:
            KL[start:stop] = seg.K_leader[:steps]
            _copy_rows(KF, seg.K_follower, start, stop)
        if observe is not None:
            observe(remaining, seg, belief, start, stop, x, uL)
        x_now = x[stop]
    done = status.ok
    seg_costs = np.array([game.leader_cost(x, uL, uF, a, b) if done else np.nan
                          for a, b in zip(bounds[:-1], bounds[1:])])
    if done:
        follower_cost = game.follower_cost(x, uL, uF)
    elif getattr(game, "has_follower_sequence", False):
        follower_cost = [float("nan")] * game.n_followers
    else:
        follower_cost = float("nan")
    return Play(x, uL, uF, KL, KF, segments, beliefs, status, seg_costs, follower_cost)


__all__ = ["STATUS_RANK", "Observer", "Play", "SharedSegments", "as_model", "empty_play",
           "play_segments", "shared_entry"]
