r"""The belief search with k followers: every pair of joint beliefs from finite sets.

With k followers the leader's belief is a tuple :math:`b = (b_1, \dots, b_k)`,
one model per follower, and the search is over pairs of such tuples,

.. math::

    \min_{(b^1, b^2) \in (\mathcal F_1 \times \dots \times \mathcal F_k)^2}
    J^L_{0:\tau-1}(b^1) + J^L_{\tau:T}(b^2),

the followers always playing the Nash equilibrium of their TRUE costs in
response to the announced strategy (:func:`stackopt.simulate_belief_update`).
Each :math:`\mathcal F_j` is a finite set of follower j's models; all
:math:`(\prod_j |\mathcal F_j|)^2` pairs are evaluated (only the
:math:`\prod_j |\mathcal F_j|` diagonal ones when :math:`\tau = T`: ``b2`` is
then unused).  The first path is the numpy one of
:mod:`stackopt.lq` (the O(T) sweeps, through ``simulate_belief_update``);
the certificate's second path is :func:`~stackopt.search.followers_second_cost`
(the sparse KKT and rollout references of :mod:`stackopt.lq.reference`).  In
open loop the lower bound :func:`~stackopt.search.ol_lower_bound` is computed for k
followers too.  Continuous families (CasADi gradients through the
k-follower recursions) and the FB gain NLPs are for one follower only.
"""

from __future__ import annotations

import itertools
import math
import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..exceptions import GameError
from ..games.lqgame import LQGame
from ..games.quadratic import QuadraticCost
from ..lq.ops import OPEN_LOOP
from ..result import Status
from ..simulate import simulate_belief_update
from .bounds import ol_lower_bound
from .certificate import certify, followers_second_cost
from .families import FiniteFamily
from .results import Evaluation, SearchResult

FloatArray = NDArray[np.float64]

FollowerModels = Sequence[Mapping[str, QuadraticCost] | Sequence[QuadraticCost]]


def joint_beliefs(game: LQGame, models: Any) -> tuple[list[str], list[tuple[QuadraticCost, ...]]]:
    """Every joint belief of per-follower model sets: names (``"T,A"``) and model tuples.

    Parameters
    ----------
    game : LQGame
        With a sequence of k followers.
    models : sequence of k mappings (or sequences) of QuadraticCost
        ``models[j]``: follower j's candidate models.

    Returns
    -------
    names : list of str
        Follower names joined by commas, in :func:`itertools.product` order.
    beliefs : list of tuple of QuadraticCost
        The checked model tuples in the same order.

    Raises
    ------
    GameError
        If ``models`` does not hold one non-empty set per follower, or a model
        does not fit its follower (the message names ``models[j]``).
    """
    k = game.n_followers
    if models is None or isinstance(models, Mapping) or len(models) != k:
        raise GameError(f"models must be a sequence of one finite set of models per follower "
                        f"({k}) for a game with {k} followers")
    families = [FiniteFamily(m) for m in models]
    names, beliefs = [], []
    for combo in itertools.product(*[range(len(f)) for f in families]):
        names.append(",".join(f.names[i] for f, i in zip(families, combo)))
        tup = tuple(f.models[i] for f, i in zip(families, combo))
        try:
            beliefs.append(game.check_beliefs(list(tup)))
        except GameError as exc:
            raise GameError(f"models: {exc}") from exc
    return names, beliefs


def _cost(game: LQGame, x0: FloatArray, info: str, b1: Any, b2: Any, tau: int
          ) -> tuple[float, tuple[float, float]]:
    """Realized total and segments of a pair by the numpy path; NaN when a solve is not ok."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        sim = simulate_belief_update(game, x0, info, b1, b2, tau)
    if not sim.status.ok:
        return float("nan"), (float("nan"), float("nan"))
    segs = [float(c) for c in sim.segment_costs]
    return float(sim.leader_cost), ((segs[0], segs[1]) if len(segs) > 1 else (segs[0], 0.0))


def search_followers(game: LQGame, x0: Any, info: str, tau: int, models: Any, *,
                     bounds: bool = True, progress: Any = None) -> SearchResult:
    r"""The best pair of joint beliefs of a k-follower LQ game (module docstring).

    Parameters
    ----------
    game : LQGame
        With a sequence of followers: the TRUE ones.
    x0 : array_like, shape (n,)
    info : {"open_loop", "feedback"}
    tau : int
        The common update time in ``1..T`` (``T``: no update).
    models : sequence of k mappings (or sequences) of QuadraticCost
        Follower j's candidate models ``models[j]``.
    bounds : bool
        OL: compute :func:`~stackopt.search.ol_lower_bound` (k followers).
    progress : callable, optional
        Called with 1 after every pair.

    Returns
    -------
    SearchResult
        ``b1`` and ``b2`` are model tuples, ``theta1``/``theta2`` their
        indices in the joint order of :func:`joint_beliefs` and
        ``belief_names`` their names; ``evaluations`` holds every pair.  The
        best pair whose two paths agree (:func:`~stackopt.search.certify`) is
        reported, as in :func:`~stackopt.search.search`.
    """
    x0v = game.check_x0(x0)
    names, beliefs = joint_beliefs(game, models)
    T = game.horizon
    true_cost, _ = _cost(game, x0v, info, None, None, tau)
    evals: list[Evaluation] = []
    segments: dict[tuple[int, int], tuple[float, float]] = {}
    for i in range(len(beliefs)):
        for j in (range(len(beliefs)) if tau < T else (i,)):
            cost, segs = _cost(game, x0v, info, beliefs[i], beliefs[j], tau)
            evals.append(Evaluation(i, j, cost))
            segments[(i, j)] = segs
            if progress is not None:
                progress(1)
    first_path = "numpy simulate_belief_update (lq.fse sweeps)"
    notes: list[str] = []
    rejected = 0
    chosen = None
    for e in sorted((e for e in evals if math.isfinite(e.cost)), key=lambda e: e.cost):
        second, label = followers_second_cost(game, x0v, info, beliefs[e.b1], beliefs[e.b2],
                                              tau)
        cert = certify(e.cost, second, first_path, label)
        if cert.passed:
            chosen = (e, cert)
            break
        rejected += 1
    if chosen is None:
        truth = game.followers
        second, label = followers_second_cost(game, x0v, info, None, None, tau)
        cert = certify(true_cost, second, first_path, label)
        b1 = b2 = truth
        best_cost, theta1, theta2, pair = true_cost, None, None, ("truth", "truth")
        best_segments = _cost(game, x0v, info, None, None, tau)[1]
        notes.append(f"certificate failed for all {rejected} evaluated pair(s): the truth pair "
                     "is reported")
    else:
        e, cert = chosen
        b1, b2, best_cost = beliefs[e.b1], beliefs[e.b2], e.cost
        theta1, theta2 = e.b1, e.b2
        pair = (names[e.b1], names[e.b2])
        best_segments = segments[(e.b1, e.b2)]
        if rejected:
            notes.append(f"certificate failed for the {rejected} better pair(s); the best "
                         "certified pair is reported")
    improvement = true_cost - best_cost
    result = SearchResult(
        info=info, tau=int(tau), family="finite", b1=b1, b2=b2, theta1=theta1, theta2=theta2,
        best_cost=best_cost, best_segments=best_segments, true_cost=true_cost,
        improvement=improvement,
        improvement_pct=100.0 * improvement / true_cost if true_cost else float("nan"),
        evaluations=evals, certificate=cert,
        status=Status.OPTIMAL if cert.passed else Status.SOLVER_ERROR, notes=notes,
        belief_names=pair)
    if rejected or not cert.passed:
        warnings.warn(f"search certificate failed for {rejected} pair(s) "
                      f"({'; '.join(notes) or 'status solver_error'})", RuntimeWarning,
                      stacklevel=2)
    if bounds and info == OPEN_LOOP:
        lb = ol_lower_bound(game, x0v, int(tau))
        result.lower_bound = lb
        gap = true_cost - lb.value
        result.gap_closed = improvement / gap if gap > 1e-12 * max(1.0, true_cost) else None
    elif bounds:
        notes.append("FB best-known gains and the Markov check are for one follower: skipped")
    return result


__all__ = ["FollowerModels", "joint_beliefs", "search_followers"]
