"""Periodic re-planning with a fixed belief or an intention estimator (paper Sec. V)."""

from __future__ import annotations

from collections.abc import Mapping, MutableMapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from .backends import Backend
from .exceptions import GameError
from .games.validation import check_flag
from .lq.fse import follower_feedback_affine
from .result import Result, SimulationResult
from .segments import SharedSegments, as_model, play_segments, shared_entry
from .solving import INFOS


@dataclass(repr=False)
class PeriodicSimulationResult(SimulationResult):
    r"""A :class:`~stackopt.SimulationResult` of :func:`~stackopt.simulate_periodic`, and more.

    The estimator's record beside the play.

    Attributes
    ----------
    belief_names : list of str
        The model name used at each update (``"truth"`` / ``"fixed"`` for a
        fixed policy, ``"estimate"`` for a
        :class:`~stackopt.online.ContinuousEstimator`, whose ``estimates``
        hold the models).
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


def model_responses(game: Any, info: str, seg: Result, x_start: np.ndarray,
                     models: Sequence[Any]) -> Any:
    """Each model's response to the announced remainder: OL sequences or FB gains, stacked.

    What an estimator's one-step predictions are made of
    (:func:`model_predictions`), shared by :func:`~stackopt.simulate_periodic` and
    :class:`~stackopt.RecedingHorizon`.

    Parameters
    ----------
    game : LQGame, ConvexGame or NonlinearGame
        The game ``seg`` was solved on (the remainder, or the window).
    info : {"open_loop", "feedback"}
        Its information structure.
    seg : Result
        An ok result: the announced plan (``u_leader``) or leader policy.
    x_start : ndarray, shape (n,)
        The state the plan starts from.
    models : sequence
        The follower models (with k followers, one tuple of k models each).

    Returns
    -------
    ndarray or list
        On an LQGame: the models' OL responses (M, T, m_F) or FB gains
        (M, T, m_F, n) (a list of affine policies when the costs have linear
        or cross terms); on a general game: a list of each model's feedback
        policies (FB), or an array of each model's open-loop response (OL,
        NaN where it failed).
    """
    from .games.lqgame import LQGame
    from .lq.fse import follower_response_feedback
    from .lq.response import nash_open_loop

    if not isinstance(game, LQGame):
        if info == "open_loop":
            return _general_open_loop_responses(game, seg, x_start, models)
        return _general_responses(game, seg, x_start, models)
    if game.has_follower_sequence:
        return _followers_responses(game, info, seg, x_start, models)
    if info == "open_loop":
        return np.array([nash_open_loop(game.A, game.B_leader, (game.B_follower,), (m,),
                                        seg.u_leader, x_start).u_stacked for m in models])
    if seg.K_leader is None:
        raise GameError("a feedback solve returned no leader gains")
    if seg.k_leader is not None or not all(m.is_plain for m in models):
        # Linear or cross terms: affine responses, predicted as a general game's are.
        return [_affine_response(game, seg, m) for m in models]
    return np.array([follower_response_feedback(game, seg.K_leader, cost=m) for m in models])


def _followers_responses(game: Any, info: str, seg: Result, x_start: np.ndarray,
                         hypotheses: Sequence[tuple[Any, ...]]) -> np.ndarray:
    r"""Each joint hypothesis's Nash response, stacked over the followers.

    OL: the followers' Nash response of the tuple to the announced plan
    (:func:`~stackopt.lq.response.nash_open_loop`), shape (M, T, sum m_j);
    FB: their stage-wise Nash gains to the announced leader gains
    (:func:`~stackopt.lq.fse.feedback_sweep`), shape (M, T, sum m_j, n).
    A hypothesis whose Nash response is not unique raises
    :class:`~stackopt.NashNotUnique`.
    """
    from .lq.fse import feedback_sweep
    from .lq.response import nash_open_loop

    if info == "open_loop":
        return np.array([np.hstack(nash_open_loop(
            game.A, game.B_leader, game.B_followers, tuple(h), seg.u_leader, x_start,
            who="hypothesized").u) for h in hypotheses])
    if seg.K_leader is None:
        raise GameError("a feedback solve returned no leader gains")
    return np.array([feedback_sweep(game.A, game.B_leader, game.B_followers, game.leader,
                                    tuple(h), game.horizon, K_leader=seg.K_leader,
                                    who="hypothesized").K_followers for h in hypotheses])


def _affine_response(game: Any, seg: Result, model: Any) -> Any:
    """A model's affine FB response to the announced (affine) leader policy of an LQ game."""
    from .residuals.general import AffinePolicies

    assert seg.K_leader is not None
    sol = follower_feedback_affine(game, seg.K_leader, seg.k_leader, model)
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
    (:meth:`~stackopt.backends.ilq.backend.ILQBackend.response`), with the
    segment's own ``tol``, ``max_iter`` and ``penalty`` when ``ilq`` solved it
    (the models answer as the leader's plan was made); a model without any
    response predicts no motion of the state (it then explains little).
    """
    from .backends import get_backend

    ilq: Any = get_backend("ilq")
    given = seg.problem.options if seg.problem is not None and seg.problem.backend == "ilq" \
        else {}
    options = {k: given[k] for k in ("tol", "max_iter", "penalty") if k in given}
    return [ilq.response(game, x_start, seg, as_model(game, m), **options) for m in models]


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

    With k followers each model is a tuple (one model per follower) and its
    response the followers' Nash response, (M, T, sum m_j).

    The plan ``seg.u_leader`` is announced over the remaining horizon; model
    m answers with its own open-loop best response (a convex problem in its
    own controls, solved by the backend's ``follower_response``), as the LQ
    path does with :func:`~stackopt.lq.response.nash_open_loop`.  A
    model whose response fails is NaN: it then predicts no motion of the state.
    """
    responder = _open_loop_responder(game, seg)
    # with k followers: one model per follower, their Nash response stacked
    out = np.full((len(models), game.horizon, sum(game.m_followers)), np.nan)
    for i, m in enumerate(models):
        u_f, status, _ = responder.follower_response(game, seg.u_leader, x_start,
                                                     as_model(game, m))
        if status.ok:
            out[i] = u_f
    return out


def _general_predictions(game: Any, responses: list[Any], t: int, x_prev: np.ndarray,
                         u_leader: np.ndarray) -> np.ndarray:
    r"""One-step predictions of general-game models from their feedback policies."""
    from .games.nonlinear import to_nonlinear

    nl = to_nonlinear(game)
    out = np.tile(x_prev, (len(responses), 1))
    for i, pol in enumerate(responses):
        if pol is None:
            continue
        u_f = pol.k_follower[t] - pol.K_follower[t] @ (pol.A[t] @ x_prev + pol.B_leader[t]
                                                       @ u_leader) \
            - pol.D_state[t] @ x_prev - pol.D_leader[t] @ u_leader
        out[i] = nl.step(x_prev, u_leader, u_f, t)
    return out


def model_predictions(game: Any, info: str, responses: Any, k: int, x_prev: np.ndarray,
                      u_leader: np.ndarray) -> np.ndarray:
    r"""One-step predictions :math:`\hat x_t(b)` of every model, shape (M, n).

    .. math::

        \hat x_{t+1}(b) = f_k(x_t, u^L_t, \hat u^F_k(b)),

    with :math:`\hat u^F_k(b)` model b's response at stage ``k`` of the
    announced plan (:func:`model_responses`): its control (OL) or its policy
    at :math:`(x_t, u^L_t)` (FB).

    Parameters
    ----------
    game : LQGame, ConvexGame or NonlinearGame
        The game whose dynamics step the predictions.
    info : {"open_loop", "feedback"}
        The information structure of the responses.
    responses : ndarray or list
        What :func:`model_responses` returned.
    k : int
        The stage of the announced plan.
    x_prev, u_leader : ndarray, shapes (n,) and (m_L,)
        The state and the leader's control of that stage.

    Returns
    -------
    ndarray, shape (M, n)
    """
    from .games.lqgame import LQGame

    if isinstance(responses, list):
        return _general_predictions(game, responses, k, x_prev, u_leader)
    if not isinstance(game, LQGame):  # open-loop responses of a general game
        from .games.nonlinear import to_nonlinear

        nl = to_nonlinear(game)
        return np.array([x_prev if np.any(np.isnan(u_f[k])) else
                         nl.step(x_prev, u_leader, u_f[k], k) for u_f in responses])
    pre = game.A @ x_prev + game.B_leader @ u_leader
    if info == "open_loop":
        u_f = responses[:, k]                                   # (M, m_F)
    else:
        u_f = -np.einsum("mij,j->mi", responses[:, k], pre)     # -K^F(b) (A x + B^L u^L)
    B_follower = np.hstack(game.B_followers)   # the followers' stacked inputs
    return np.asarray(pre[None, :] + u_f @ B_follower.T)


def simulate_periodic(game: Any, x0: ArrayLike, info: str, tau: int, policy: Any = None, *,
                      models: Any = None, temperature: float | None = None,
                      backend: str | Backend | None = None,
                      first_solves: MutableMapping[Any, Any] | None = None,
                      observe_last: bool = True,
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
    policy : None, QuadraticCost, PlayerModel, MMAE, ContinuousEstimator or "adaptive"
        ``None``: the truth; a QuadraticCost or PlayerModel (for a general
        game a QuadraticCost is an unconstrained quadratic follower): that
        fixed belief at every
        update; an :class:`~stackopt.estimation.MMAE`: it is reset to its
        prior and drives the belief (its ``history`` then holds this run);
        ``"adaptive"``: a new MMAE over ``models``; a
        :class:`~stackopt.online.ContinuousEstimator` (one follower; an LQGame,
        or a ConvexGame or NonlinearGame with the follower's ``parameters=``):
        it is started on the game and its estimate, refitted on
        the play so far at every update, is the belief (``belief_names``
        ``"estimate"``; its ``estimates`` and ``fits`` then hold this run).
        Default None.  With a
        sequence of k followers (LQGame): None; a sequence of k fixed models
        (None entries: that follower's truth); a
        :class:`~stackopt.estimation.JointMMAE` over k followers; or
        ``"adaptive"``: a new JointMMAE over ``models``.
    models : mapping of str to QuadraticCost, optional
        The candidate models for ``policy="adaptive"``; with k followers a
        sequence of k mappings, follower j's candidates.  The estimator is
        then one JOINT estimator over every combination of one model per
        follower (:class:`~stackopt.estimation.JointMMAE`: the followers'
        Nash response couples them, so only a hypothesis on all of them at
        once predicts the state exactly; see its docstring), and
        ``belief_names`` holds the joint names (``"A,I"``).
    temperature : float, optional
        Softmin temperature for ``policy="adaptive"`` (default
        :data:`~stackopt.estimation.DEFAULT_TEMPERATURE`).
    backend : str or Backend
        Passed to :func:`stackopt.solve`; default None (the first installed
        backend that accepts the game; the estimator needs the LQ model
        responses, so it requires an :class:`~stackopt.LQGame`).
    first_solves : mutable mapping, optional
        A mapping of the caller's (e.g. one per run of a study, empty at
        first) in which the segment solves are kept, and reused by another
        call on the same game object, ``x0``, ``info``, backend and option
        values (the same objects) whose update times and beliefs (the same
        model objects: a fixed policy's, or an MMAE's ``belief_model``)
        agree with this one's up to that segment
        (:class:`~stackopt.segments.SharedSegments`), with its estimator's
        model responses to them: the plays that differ only in ``tau`` start
        with the same solve, and an MMAE whose belief is still a fixed
        policy's plays that policy's segments; each is then solved once (a
        pure function of those inputs, so every number is the same, but the
        warnings of a shared solve are raised only the first time).  Not
        with a :class:`~stackopt.online.ContinuousEstimator` (its beliefs
        are fitted anew).  The results then share those segments'
        :class:`~stackopt.Result` objects (``segments``).  Default None:
        every solve is made.
    observe_last : bool
        Whether an estimator observes the steps after the last update
        (default True: its history covers :math:`x_1, \dots, x_T`).  No
        belief the play uses depends on them; False leaves out their model
        responses (for a caller that reads the play only, as the study's
        kernel does), and ``probabilities`` and ``residuals`` then end at the
        last update (``probabilities`` has :math:`t_K + 1` rows).
    **options
        Passed to the backend unchanged (e.g. ``method="batch"``).  Each
        re-plan is warm-started from the tail of the previous one
        (``warm_start``, see :meth:`~stackopt.Result.tail`) unless
        ``warm_start`` is given.  An estimator's feedback model responses on
        a general game take the ``ilq`` options ``tol``, ``max_iter`` and
        ``penalty`` from them too.

    Returns
    -------
    PeriodicSimulationResult
        The realized play, ``belief_names`` per update and, with an
        estimator, its probability and residual history.  ``update_times``
        is :math:`0, \tau, 2\tau, \dots < T`; as in :func:`~stackopt.simulate`, a
        failed segment solve leaves the rest NaN and the costs NaN.

    Raises
    ------
    GameError
        If ``info``, ``tau``, ``x0`` or ``policy`` is malformed, ``models`` or
        ``temperature`` is given without ``policy="adaptive"``,
        ``policy="adaptive"`` lacks ``models``, an estimator is used with a
        general game under open-loop information and no installed backend
        gives the follower's open-loop response on it, a
        ContinuousEstimator is used on a game it cannot fit
        (:meth:`~stackopt.ContinuousEstimator.start`), or a segment solve
        rejects its arguments.  With
        k followers: ``policy`` is an MMAE that
        is not a JointMMAE over k followers (or a JointMMAE on a
        single-follower game), or ``models`` is not one mapping per follower.
    NashNotUnique
        With k followers and an estimator: a hypothesis's Nash response to
        the announced strategy is not unique (it predicts nothing).
    BackendNotFound
        If ``backend`` is unknown or not installed.
    """
    from .estimation import DEFAULT_TEMPERATURE, MMAE, JointMMAE
    from .games.lqgame import LQGame
    from .games.player import PlayerModel
    from .games.quadratic import QuadraticCost
    from .online import ContinuousEstimator

    if info not in INFOS:
        raise GameError(f"info must be one of {INFOS}, got {info!r}")
    T = game.horizon
    tau = _check_tau(tau, T)
    several = bool(getattr(game, "has_follower_sequence", False))
    estimator: MMAE | None = None
    online: ContinuousEstimator | None = None
    if isinstance(policy, str):
        if policy != "adaptive":
            raise GameError(f"policy must be None, a QuadraticCost, an MMAE or 'adaptive', got "
                            f"{policy!r}")
        if models is None:
            raise GameError("policy='adaptive' needs models (a mapping name -> QuadraticCost; "
                            "with k followers a sequence of k such mappings)")
        theta = DEFAULT_TEMPERATURE if temperature is None else temperature
        if several:
            if isinstance(models, Mapping) or len(models) != game.n_followers:
                raise GameError(f"models must be a sequence of one mapping name -> "
                                f"QuadraticCost per follower ({game.n_followers}) for a game "
                                "with a sequence of followers")
            estimator = JointMMAE(models, theta)
        else:
            estimator = MMAE(models, theta)
    elif isinstance(policy, MMAE):
        joint = isinstance(policy, JointMMAE)
        if several != joint or (isinstance(policy, JointMMAE)
                                and len(policy.follower_names) != game.n_followers):
            raise GameError("policy: a game with a sequence of k followers takes a JointMMAE "
                            "over k followers, a single-follower game a plain MMAE")
        estimator = policy
        estimator.reset()
    elif isinstance(policy, ContinuousEstimator):
        online = policy
        online.start(game, info)
    elif several and policy is not None:
        game.check_beliefs(policy)  # one fixed model per follower (None: that truth)
    elif policy is not None and not isinstance(policy, (QuadraticCost, PlayerModel)):
        raise GameError(f"policy must be None, a QuadraticCost, a PlayerModel, an MMAE or "
                        f"'adaptive', got {type(policy).__name__}")
    observe_last = check_flag(observe_last, "observe_last",
                              "whether an estimator observes the steps after the last update")
    if not isinstance(policy, str) and (models is not None or temperature is not None):
        raise GameError("models and temperature apply only to policy='adaptive' (an MMAE "
                        "instance carries its own)")
    times = np.arange(0, T, tau)
    bounds = [*times.tolist(), T]
    names: list[str] = []
    raw: list[Any] = []  # the belief objects before as_model (first_solves' keys)

    def belief_at(k: int) -> Any:
        if estimator is not None:
            raw.append(estimator.belief_model)
            belief, label = as_model(game, raw[-1]), estimator.belief
        elif online is not None:
            belief, label = online.next_belief(), "estimate"
        else:
            raw.append(policy)
            belief, label = as_model(game, policy), ("truth" if policy is None else "fixed")
        names.append(label)
        return belief

    def observe(remaining: Any, seg: Result, belief: Any, start: int, stop: int,
                x: np.ndarray, uL: np.ndarray) -> None:
        if stop == T and not observe_last:
            return  # after the last update: no belief of the play depends on these steps
        if online is not None:
            online.observe(start, x[start:stop + 1], uL[start:stop], belief)
        if estimator is not None:
            listed = list(estimator.models.values())
            # a pure function of the (shared) segment: shared with it
            responses = shared_entry(
                None if shared is None else shared.store, (remaining, seg, *listed),
                ("model_responses", info, x[start].tobytes()),
                lambda: model_responses(remaining, info, seg, x[start], listed))
            stepper = game if isinstance(game, LQGame) else remaining
            for t in range(start, stop):
                estimator.update(x[t + 1], model_predictions(stepper, info, responses,
                                                             t - start, x[t], uL[t]))

    shared = (None if first_solves is None or online is not None else
              SharedSegments(first_solves, tuple(options.values()), tuple(options),
                             raw.__getitem__))
    play = play_segments(game, game.check_x0(x0), info, bounds, belief_at, backend, options,
                         warm=True, observe=observe, shared=shared)
    return PeriodicSimulationResult(
        **play.fields(), beliefs=play.beliefs, update_times=times, info=info,
        belief_names=names,
        model_names=estimator.names if estimator is not None else (),
        probabilities=estimator.history if estimator is not None else None,
        residuals=estimator.residual_history if estimator is not None else None)
