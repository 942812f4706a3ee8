"""Rollouts with belief updates (paper Sec. III-B)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from .backends import Backend
from .exceptions import GameError
from .game import require_single_follower
from .result import Result, SimulationResult, Status
from .solving import INFOS, solve

_STATUS_RANK = {s: i for i, s in enumerate(Status)}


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
    times = np.asarray(update_times)
    if times.ndim != 1 or times.size == 0:
        raise GameError("update_times must be a non-empty 1-D sequence of integers")
    if times.dtype == bool:
        raise GameError(f"update_times must be integers, got booleans {times.tolist()}")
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
        of that cost).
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
        status; the costs are NaN unless it is ok.

    Raises
    ------
    GameError
        If ``info``, ``x0`` or ``update_times`` is malformed, ``beliefs`` and
        ``update_times`` differ in length, or a segment solve rejects its
        arguments (see :func:`stackopt.solve`).
    BackendNotFound
        If ``backend`` is unknown or not installed.
    """
    require_single_follower(game, "simulate")
    if info not in INFOS:
        raise GameError(f"info must be one of {INFOS}, got {info!r}")
    T = game.horizon
    times = check_update_times(update_times, T)
    beliefs = list(beliefs)
    if len(beliefs) != times.size:
        raise GameError(f"beliefs has {len(beliefs)} entries but update_times has {times.size}")
    x_now = game.check_x0(x0)
    x, uL, uF, KL, KF = _empty_play(game, info, x_now)
    bounds = list(times) + [T]
    segments: list[Result] = []
    status = Status.OPTIMAL
    for k, (start, stop) in enumerate(zip(bounds[:-1], bounds[1:])):
        seg = solve(game.remaining(start), x_now, info=info, backend=backend,
                    belief=_as_model(game, beliefs[k]), **options)
        segments.append(seg)
        if _STATUS_RANK[seg.status] > _STATUS_RANK[status]:
            status = seg.status
        if not seg.status.ok:
            break
        _record_segment(seg, start, stop, x, uL, uF, KL, KF)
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
                           backend: str | Backend | None = None,
                           **options: Any) -> SimulationResult:
    r"""The paper's two-belief case: ``b1`` on :math:`[0, \tau)`, ``b2`` from ``tau`` on.

    ``simulate(game, x0, info, [b1, b2], [0, tau], ...)``, or
    ``simulate(game, x0, info, [b1], [0], ...)`` when ``tau == T``.

    Parameters
    ----------
    game : LQGame, ConvexGame or NonlinearGame
        The game; its ``follower`` is the TRUE follower cost (see :func:`simulate`).
    x0 : array_like, shape (n,)
        Initial state.
    info : {"open_loop", "feedback"}
        Information structure.
    b1, b2 : follower model or None
        The beliefs before and from ``tau`` on (None: the true follower).
    tau : int
        Update time in ``1..T``; ``tau == T`` means no update (``b2`` unused).
    backend : str or Backend
        Passed to :func:`stackopt.solve`; default None (the first installed
        backend that accepts the game).
    **options
        Passed to the backend unchanged.

    Returns
    -------
    SimulationResult
        With ``segment_costs`` :math:`[J^L_{0:\tau-1}, J^L_{\tau:T}]` (one
        entry, :math:`J^L_{0:T}`, when ``tau == T``).

    Raises
    ------
    GameError
        If ``tau`` is not an integer in ``1..T``, or as :func:`simulate`.
    BackendNotFound
        If ``backend`` is unknown or not installed.

    See Also
    --------
    simulate : the general case.
    """
    require_single_follower(game, "simulate_belief_update")
    T = game.horizon
    if isinstance(tau, bool) or not isinstance(tau, (int, np.integer)) or not 1 <= tau <= T:
        raise GameError(f"tau must be an integer in 1..{T} (T = no update), got {tau!r}")
    if tau == T:
        return simulate(game, x0, info, [b1], [0], backend=backend, **options)
    return simulate(game, x0, info, [b1, b2], [0, int(tau)], backend=backend, **options)


# --------------------------------------------------------------------------
# Periodic re-planning with a fixed belief or an intention estimator (Sec. V)
# --------------------------------------------------------------------------

@dataclass(repr=False)
class PeriodicSimulationResult(SimulationResult):
    r"""A :class:`SimulationResult` of :func:`simulate_periodic`, with the estimator's record.

    Attributes
    ----------
    belief_names : list of str
        The model name used at each update (``"truth"`` / ``"fixed"`` for a
        fixed policy).
    model_names : tuple of str
        The estimator's models in order (empty for a fixed policy).
    probabilities : ndarray or None, shape (T+1, M)
        The estimator's probabilities after observing :math:`x_0, \dots, x_T`
        (row 0 is the prior); None for a fixed policy.
    residuals : ndarray or None, shape (T, M)
        The residual norms :math:`\|e_t(b)\|` of each observation.
    """

    belief_names: list[str] = field(default_factory=list)
    model_names: tuple[str, ...] = ()
    probabilities: np.ndarray | None = None
    residuals: np.ndarray | None = None


def _check_tau(tau: Any, T: int) -> int:
    if isinstance(tau, bool) or not isinstance(tau, (int, np.integer)) or not 1 <= tau <= T:
        raise GameError(f"tau must be an integer in 1..{T} (the re-planning period), got "
                        f"{tau!r}")
    return int(tau)


def _model_responses(game: Any, info: str, seg: Result, x_start: np.ndarray,
                     models: Sequence[Any]) -> Any:
    """Each model's response to the announced remainder: OL sequences or FB gains, stacked.

    For a general game: a list of each model's feedback policies (FB), or an
    array of each model's open-loop response (OL, NaN where it failed).
    """
    from . import lqcore as lq
    from .game import LQGame

    if not isinstance(game, LQGame):
        if info == "open_loop":
            return _general_open_loop_responses(game, seg, x_start, models)
        return _general_responses(game, seg, x_start, models)
    if info == "open_loop":
        return np.array([lq.follower_response_open_loop(game.A, game.B_leader, game.B_follower,
                                                        m, seg.u_leader, x_start)
                         for m in models])
    if seg.K_leader is None:
        raise GameError("a feedback solve returned no leader gains")
    if seg.k_leader is not None or not all(m.is_plain for m in models):
        # Linear or cross terms: affine responses, predicted as a general game's are.
        return [_affine_response(game, seg, m) for m in models]
    return np.array([lq.follower_response_feedback(game, seg.K_leader, cost=m) for m in models])


def _affine_response(game: Any, seg: Result, model: Any) -> Any:
    """A model's affine FB response to the announced (affine) leader policy of an LQ game."""
    from . import lqcore as lq
    from .play import AffinePolicies

    assert seg.K_leader is not None
    sol = lq.follower_feedback_affine(game, seg.K_leader, seg.k_leader, model)
    assert sol.k_leader is not None and sol.k_follower is not None \
        and sol.D_follower is not None
    T = seg.K_leader.shape[0]
    return AffinePolicies(sol.K_leader, sol.k_leader, sol.K_follower, sol.D_follower,
                          np.zeros((T, game.m_follower, game.m_leader)), sol.k_follower,
                          np.broadcast_to(game.A, (T,) + game.A.shape),
                          np.broadcast_to(game.B_leader, (T,) + game.B_leader.shape))


def _general_responses(game: Any, seg: Result, x_start: np.ndarray,
                       models: Sequence[Any]) -> list[Any]:
    """Each model's feedback best response to the announced policy of a general game.

    Each model's iterated-LQ best response
    (:meth:`~stackopt.backends.ilq.ILQBackend.response`); a model without
    any response predicts no motion of the state (it then explains little).
    """
    from .backends import get_backend

    ilq: Any = get_backend("ilq")
    return [ilq.response(game, x_start, seg, _as_model(game, m)) for m in models]


def _open_loop_responder(game: Any, seg: Result) -> Any:
    """The backend that gives the follower's OL best response to a plan on ``game``.

    The segment's own backend when it has ``follower_response`` (the casadi
    backend), else the first installed backend that accepts the game in open
    loop and has one.
    """
    from .backends import REGISTRY, available_backends, get_backend

    names = [seg.stats.backend, *available_backends()]
    for name in names:
        if name not in REGISTRY:  # a custom backend instance: not looked up by name
            continue
        impl: Any = get_backend(name)
        if callable(getattr(impl, "follower_response", None)) and impl.accepts(game,
                                                                               "open_loop"):
            return impl
    raise GameError(f"an estimator on a {type(game).__name__} under open-loop information "
                    "needs a backend with the follower's open-loop best response "
                    "(follower_response, the casadi backend); none installed accepts it")


def _general_open_loop_responses(game: Any, seg: Result, x_start: np.ndarray,
                                 models: Sequence[Any]) -> np.ndarray:
    r"""Each model's OL best response to the announced plan of a general game, (M, T, m_F).

    The plan ``seg.u_leader`` is announced over the remaining horizon; model
    m answers with its own open-loop best response (a convex problem in its
    own controls, solved by the backend's ``follower_response``), as the LQ
    path does with :func:`~stackopt.lqcore.follower_response_open_loop`.  A
    model whose response fails is NaN: it then predicts no motion of the state.
    """
    responder = _open_loop_responder(game, seg)
    out = np.full((len(models), game.horizon, game.m_follower), np.nan)
    for i, m in enumerate(models):
        u_f, status, _ = responder.follower_response(game, seg.u_leader, x_start,
                                                     _as_model(game, m))
        if status.ok:
            out[i] = u_f
    return out


def _as_model(game: Any, belief: Any) -> Any:
    """A QuadraticCost belief of a general game as a follower PlayerModel (no constraints)."""
    from .convex import PlayerModel
    from .game import LQGame, QuadraticCost

    if isinstance(belief, QuadraticCost) and not isinstance(game, LQGame):
        return PlayerModel.from_quadratic(belief, "follower")
    return belief


def _general_predictions(game: Any, responses: list[Any], t: int, x_prev: np.ndarray,
                         u_leader: np.ndarray) -> np.ndarray:
    r"""One-step predictions of general-game models from their feedback policies."""
    from .nonlinear import NonlinearGame, as_nonlinear

    nl = game if isinstance(game, NonlinearGame) else as_nonlinear(game)[0]
    out = np.tile(x_prev, (len(responses), 1))
    for i, pol in enumerate(responses):
        if pol is None:
            continue
        u_f = pol.k_follower[t] - pol.K_follower[t] @ (pol.A[t] @ x_prev + pol.B_leader[t]
                                                       @ u_leader) \
            - pol.D_state[t] @ x_prev - pol.D_leader[t] @ u_leader
        out[i] = nl.step(x_prev, u_leader, u_f, t)
    return out


def _predictions(game: Any, info: str, responses: Any, k: int, x_prev: np.ndarray,
                 u_leader: np.ndarray) -> np.ndarray:
    r"""One-step predictions :math:`\hat x_t(b)` of every model, shape (M, n)."""
    from .game import LQGame

    if isinstance(responses, list):
        return _general_predictions(game, responses, k, x_prev, u_leader)
    if not isinstance(game, LQGame):  # open-loop responses of a general game
        from .nonlinear import NonlinearGame, as_nonlinear

        nl = game if isinstance(game, NonlinearGame) else as_nonlinear(game)[0]
        return np.array([x_prev if np.any(np.isnan(u_f[k])) else
                         nl.step(x_prev, u_leader, u_f[k], k) for u_f in responses])
    pre = game.A @ x_prev + game.B_leader @ u_leader
    if info == "open_loop":
        u_f = responses[:, k]                                   # (M, m_F)
    else:
        u_f = -np.einsum("mij,j->mi", responses[:, k], pre)     # -K^F(b) (A x + B^L u^L)
    return np.asarray(pre[None, :] + u_f @ game.B_follower.T)


def _empty_play(game: Any, info: str, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                                 np.ndarray, np.ndarray | None,
                                                                 np.ndarray | None]:
    """NaN-filled x, u_leader, u_follower (and FB gains) for a play of ``game`` from ``x0``.

    NaN, not zeros: a segment that fails leaves the rest of the play visibly unknown.
    """
    T, n, mL, mF = game.horizon, game.n, game.m_leader, game.m_follower
    x = np.full((T + 1, n), np.nan)
    x[0] = x0
    feedback = info == "feedback"
    return (x, np.full((T, mL), np.nan), np.full((T, mF), np.nan),
            np.full((T, mL, n), np.nan) if feedback else None,
            np.full((T, mF, n), np.nan) if feedback else None)


def _record_segment(seg: Result, start: int, stop: int, x: np.ndarray, uL: np.ndarray,
                    uF: np.ndarray, KL: np.ndarray | None, KF: np.ndarray | None) -> int:
    """Copy the first ``stop - start`` steps of a segment solve into the full arrays."""
    steps = stop - start
    x[start + 1:stop + 1] = seg.x[1:steps + 1]
    uL[start:stop] = seg.u_leader[:steps]
    uF[start:stop] = seg.u_follower[:steps]
    if KL is not None and KF is not None and seg.K_leader is not None \
            and seg.K_follower is not None:
        KL[start:stop] = seg.K_leader[:steps]
        KF[start:stop] = seg.K_follower[:steps]
    return steps


def simulate_periodic(game: Any, x0: ArrayLike, info: str, tau: int, policy: Any = None, *,
                      models: Any = None, temperature: float | None = None,
                      backend: str | Backend | None = None,
                      **options: Any) -> PeriodicSimulationResult:
    r"""Play the game with re-planning every ``tau`` steps under a belief policy (Sec. V).

    Update times are :math:`0, \tau, 2\tau, \dots < T`.  At each, the leader
    solves the remaining game on :math:`[t_k, T]` from the current state under
    its current belief and announces the plan (OL) or gains (FB); the follower
    plays its TRUE best response to the announced remainder.  With an
    estimator, the belief at an update is the estimator's current argmax
    (:class:`~stackopt.estimation.MMAE`), and the estimator observes every
    step :math:`x_1, \dots, x_T` against each model's response to the
    strategy announced at the last update: on a general game its
    iterated-LQ feedback best response (FB, the ilq backend's ``response``)
    or its open-loop best response to the plan (OL, a backend's
    ``follower_response``), stepped through the game's dynamics.

    Parameters
    ----------
    game : LQGame, ConvexGame or NonlinearGame
        The game with the TRUE follower.
    x0 : array_like, shape (n,)
        Initial state.
    info : {"open_loop", "feedback"}
        Information structure of every segment solve.
    tau : int
        Re-planning period in ``1..T``; ``tau == T`` never re-plans.
    policy : None, QuadraticCost, PlayerModel, MMAE or "adaptive"
        ``None``: the truth; a QuadraticCost or PlayerModel (for a general
        game a QuadraticCost is an unconstrained quadratic follower): that
        fixed belief at every
        update; an :class:`~stackopt.estimation.MMAE`: it is reset to its
        prior and drives the belief (its ``history`` then holds this run);
        ``"adaptive"``: a new MMAE over ``models``.  Default None.
    models : mapping of str to QuadraticCost, optional
        The candidate models for ``policy="adaptive"``.
    temperature : float, optional
        Softmin temperature for ``policy="adaptive"`` (default
        :data:`~stackopt.estimation.DEFAULT_TEMPERATURE`).
    backend : str or Backend
        Passed to :func:`stackopt.solve`; default None (the first installed
        backend that accepts the game; the estimator needs the LQ model
        responses, so it requires an :class:`~stackopt.LQGame`).
    **options
        Passed to the backend unchanged (e.g. ``method="batch"``).  Each
        re-plan is warm-started from the tail of the previous one
        (``warm_start``, see :meth:`~stackopt.Result.tail`) unless
        ``warm_start`` is given.

    Returns
    -------
    PeriodicSimulationResult
        The realized play, ``belief_names`` per update and, with an
        estimator, its probability and residual history.  ``update_times``
        is :math:`0, \tau, 2\tau, \dots < T`; as in :func:`simulate`, a
        failed segment solve leaves the rest NaN and the costs NaN.

    Raises
    ------
    GameError
        If ``info``, ``tau``, ``x0`` or ``policy`` is malformed, ``models`` or
        ``temperature`` is given without ``policy="adaptive"``,
        ``policy="adaptive"`` lacks ``models``, an estimator is used with a
        general game under open-loop information and no installed backend
        gives the follower's open-loop response on it, or a segment solve
        rejects its arguments.
    BackendNotFound
        If ``backend`` is unknown or not installed.
    """
    require_single_follower(game, "simulate_periodic")
    from .convex import PlayerModel
    from .estimation import DEFAULT_TEMPERATURE, MMAE
    from .game import LQGame, QuadraticCost

    if info not in INFOS:
        raise GameError(f"info must be one of {INFOS}, got {info!r}")
    T = game.horizon
    tau = _check_tau(tau, T)
    estimator: MMAE | None = None
    if isinstance(policy, str):
        if policy != "adaptive":
            raise GameError(f"policy must be None, a QuadraticCost, an MMAE or 'adaptive', got "
                            f"{policy!r}")
        if models is None:
            raise GameError("policy='adaptive' needs models (a mapping name -> QuadraticCost)")
        estimator = MMAE(models, DEFAULT_TEMPERATURE if temperature is None else temperature)
    elif isinstance(policy, MMAE):
        estimator = policy
        estimator.reset()
    elif policy is not None and not isinstance(policy, (QuadraticCost, PlayerModel)):
        raise GameError(f"policy must be None, a QuadraticCost, a PlayerModel, an MMAE or "
                        f"'adaptive', got {type(policy).__name__}")
    if not isinstance(policy, str) and (models is not None or temperature is not None):
        raise GameError("models and temperature apply only to policy='adaptive' (an MMAE "
                        "instance carries its own)")
    times = np.arange(0, T, tau)
    bounds = [*times.tolist(), T]
    x_now = game.check_x0(x0)
    x, uL, uF, KL, KF = _empty_play(game, info, x_now)
    segments: list[Result] = []
    beliefs: list[Any] = []
    names: list[str] = []
    status = Status.OPTIMAL
    previous = 0
    for start, stop in zip(bounds[:-1], bounds[1:]):
        if estimator is not None:
            belief, label = _as_model(game, estimator.belief_model), estimator.belief
        else:
            belief, label = _as_model(game, policy), ("truth" if policy is None else "fixed")
        beliefs.append(belief)
        names.append(label)
        remaining = game.remaining(start)
        if segments and "warm_start" not in options:  # from the previous plan's tail
            seg = solve(remaining, x_now, info=info, backend=backend, belief=belief,
                        warm_start=segments[-1].tail(start - previous), **options)
        else:
            seg = solve(remaining, x_now, info=info, backend=backend, belief=belief, **options)
        previous = start
        segments.append(seg)
        status = max(status, seg.status, key=_STATUS_RANK.__getitem__)
        if not seg.status.ok:
            break
        steps = _record_segment(seg, start, stop, x, uL, uF, KL, KF)
        if estimator is not None:
            responses = _model_responses(remaining, info, seg, x_now,
                                         list(estimator.models.values()))
            stepper = game if isinstance(game, LQGame) else remaining
            for k in range(steps):
                t = start + k
                estimator.update(x[t + 1], _predictions(stepper, info, responses, k, x[t],
                                                        uL[t]))
        x_now = x[stop]
    done = status.ok
    seg_costs = np.array([game.leader_cost(x, uL, uF, a, b) if done else np.nan
                          for a, b in zip(bounds[:-1], bounds[1:])])
    return PeriodicSimulationResult(
        x=x, u_leader=uL, u_follower=uF, leader_cost=float(seg_costs.sum()),
        follower_cost=game.follower_cost(x, uL, uF) if done else float("nan"),
        segment_costs=seg_costs, beliefs=beliefs, update_times=times, status=status,
        info=info, K_leader=KL, K_follower=KF, segments=segments, belief_names=names,
        model_names=estimator.names if estimator is not None else (),
        probabilities=estimator.history if estimator is not None else None,
        residuals=estimator.residual_history if estimator is not None else None)
