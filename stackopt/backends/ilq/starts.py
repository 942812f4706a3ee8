r"""Where the iterated LQ starts: the default starts, warm starts and guessed leader plans.

:func:`iterate_from_starts` runs the iteration of
:mod:`stackopt.backends.ilq.iteration` from each start in turn until one
converges; a warm start (a previous result) is replayed from the new initial
state (:func:`replay_warm_start`) and its augmented-Lagrangian state
reused (:func:`warm_multipliers`); a guessed leader plan is rolled out
(:func:`guessed_start`).  The followers' controls are stacked throughout
(:class:`~stackopt.backends.ilq.derivatives.StackedGame`).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from ...exceptions import GameError
from ...residuals import DEFAULT_TOL, check_tol
from ...result import Result
from ..base import IterationLog, check_max_iter, check_options
from .derivatives import PENALTY, Multipliers, Problem, StackedGame
from .iteration import DEFAULT_MAX_ITER, IterationReport, Secants, iterate

FloatArray = NDArray[np.float64]


def iterate_from_starts(problem: Problem, game: StackedGame, x0: FloatArray,
                        warm: tuple[FloatArray, FloatArray, FloatArray] | None, *,
                        tol: float, max_iter: int,
                        multipliers: dict[str, Multipliers] | None = None,
                        penalty: tuple[float, float, float] = PENALTY,
                        secants: Secants | None = None,
                        log: IterationLog | None = None
                        ) -> tuple[IterationReport, list[str]]:
    """:func:`~.iteration.iterate` from each start in turn until one converges, within one budget.

    The starts: ``warm`` (a warm start's trajectory) when given; the initial
    state held (a consistent rollout can overflow on unstable games); the
    rollout of zero controls; the held state with the ``"steps"`` merit (the
    fixed point an iteration reaches depends on where it starts).  ``game``'s
    follower controls stack the followers' (``m_follower`` their total).
    ``multipliers`` (a warm start's augmented-Lagrangian state) start the
    iteration from ``warm``, as do ``secants`` (its solve's secant pairs, which
    start the mixing); the other starts begin with none, at the initial
    penalty of ``penalty`` (the schedule of every start).  ``log`` gets a
    note at each start and the lines of its iterations
    (:func:`~stackopt.backends.ilq.iteration.iterate`).

    Returns
    -------
    report : IterationReport
        The last iteration's, ``iterations`` the LQ solves of all of them.
    tried : list of str
        Each start's outcome.
    """
    T = game.horizon
    zeros = np.zeros((T, game.m_leader)), np.zeros((T, game.m_follower))
    hold = (np.tile(x0, (T + 1, 1)), *zeros)

    def rolled() -> tuple[FloatArray, ...] | None:
        with np.errstate(all="ignore"):
            x = game.rollout(x0, *zeros)
        return (x, *zeros) if np.all(np.isfinite(x)) and float(np.max(np.abs(x))) < 1e8 \
            else None

    # each start is built only when the ones before it did not converge
    starts: list[tuple[Any, str, Any, str]] = [
        (lambda: hold, "costs", None, "the initial state held"),
        (rolled, "costs", None, "the rollout of zero controls"),
        (lambda: hold, "steps", None, "the initial state held")]
    if warm is not None:
        starts.insert(0, (lambda w=warm: w, "costs", multipliers, "the warm start"))
    spent, tried = 0, []
    for number, (build, merit, previous, what) in enumerate(starts):
        begin = build()
        if begin is None:
            continue
        x, uL, uF = begin
        if log is not None:
            log.note(f"start from {what}, merit {merit!r}")
        report = iterate(problem, game, x0, x, uL, uF, tol=tol,
                         max_iter=max_iter - spent, merit=merit, multipliers=previous,
                         penalty=penalty,
                         secants=secants if warm is not None and number == 0 else None,
                         log=log)
        spent += report.iterations
        tried.append(report.outcome)
        if log is not None:
            log.note(f"{report.outcome} after {report.iterations} iterations, "
                     f"measure {report.last.measure:.3e}")
        if report.outcome == "converged" or spent >= max_iter:
            break
    report.iterations = spent
    return report, tried


def stacked_rows(parts: Any) -> FloatArray:
    r"""A result's follower field with the followers' rows stacked (a list is joined).

    A result of a sequence of followers carries one array per follower
    (``u_follower`` (T, m_j), ``K_follower`` (T, m_j, n)); the iteration
    stacks their rows, :math:`\sum_j m_j`.
    """
    return np.concatenate(parts, axis=1) if isinstance(parts, list) else np.asarray(parts)


def replay_warm_start(game: StackedGame, x0: FloatArray, warm: Result,
                      roller: Any = None) -> tuple[FloatArray, FloatArray, FloatArray]:
    r"""A warm start's trajectory: its policies played from ``x0`` (its plays, without them).

    The followers' controls stacked (a result of a sequence of followers
    carries lists).  With ``roller`` (nonlinear dynamics) the policies are
    written around the warm start's own play,
    :math:`u^L = (k^L - K^L \bar x) - K^L (x - \bar x)` and likewise for the
    followers, and played by the iteration's one rollout call (a
    stage-by-stage loop of CasADi calls cost several LQ solves).
    """
    played = stacked_rows(warm.u_follower)
    x, uL, uF = warm.x.copy(), warm.u_leader.copy(), played.copy()
    x[0] = x0
    if warm.K_leader is None or warm.K_follower is None or warm.policy_dynamics is None:
        return x, uL, uF
    followers = range(len(warm.K_follower)) if isinstance(warm.K_follower, list) else (None,)
    with np.errstate(all="ignore"):
        if roller is not None:
            x, uL, uF = _replay_rolled(warm, x0, played, roller)
        else:
            for t in range(game.horizon):
                uL[t] = warm.leader_policy(t, x[t])
                uF[t] = np.concatenate([warm.follower_policy(t, x[t], uL[t], j)
                                        for j in followers])
                x[t + 1] = game.step(x[t], uL[t], uF[t], t)
    if not np.all(np.isfinite(x)):
        x, uL, uF = warm.x.copy(), warm.u_leader.copy(), played.copy()
        x[0] = x0
    return x, uL, uF


def _replay_rolled(warm: Result, x0: FloatArray, uFb: FloatArray,
                   roller: Any) -> tuple[FloatArray, FloatArray, FloatArray]:
    r"""A feedback result's affine policies from ``x0`` by the rollout function.

    :math:`u^F = k^F - P^x x - P^L u^L` with :math:`P^x = K^F A + D^x`,
    :math:`P^L = K^F B^L + D^L` (:meth:`~stackopt.Result.follower_policy`),
    the followers' rows stacked (``uFb`` their stacked play).
    """
    assert warm.K_leader is not None and warm.policy_dynamics is not None
    xb, uLb = warm.x, warm.u_leader
    T = uLb.shape[0]
    KL, KF = warm.K_leader, stacked_rows(warm.K_follower)
    A, BL = (np.broadcast_to(M, (T, *M.shape)) if M.ndim == 2 else M
             for M in warm.policy_dynamics)
    Px, PL = KF @ A, KF @ BL
    if warm.follower_cross is not None:
        Px, PL = Px + warm.follower_cross[0], PL + warm.follower_cross[1]
    kL = np.zeros(uLb.shape) if warm.k_leader is None else warm.k_leader
    kF = np.zeros(uFb.shape) if warm.k_follower is None else warm.k_follower
    base = kL - np.einsum("tij,tj->ti", KL, xb[:-1])
    dkF = kF - np.einsum("tij,tj->ti", Px, xb[:-1]) - np.einsum("tij,tj->ti", PL, uLb) - uFb
    X, UL, UF = roller(x0, xb.T, uLb.T, uFb.T, base.T, KL.reshape(T, -1).T, np.zeros(kL.T.shape),
                       Px.reshape(T, -1).T, PL.reshape(T, -1).T, dkF.T, 1.0)
    return np.asarray(X).T, np.asarray(UL).T, np.asarray(UF).T


def warm_multipliers(warm: Result, problem: Problem,
                     penalty: tuple[float, float, float] = PENALTY
                     ) -> dict[str, Multipliers] | None:
    """A warm start's augmented-Lagrangian state, when it fits ``problem``.

    The last ``T`` stages of its multipliers (a :meth:`~stackopt.Result.tail`
    keeps the full plan's solver report), its penalty (within the new solve's
    ``penalty`` schedule: at least its initial value, at most its largest)
    and smoothing, and the new schedule; the rows held as equalities are not
    kept (they were the previous stall's).  None when the warm start has no
    multipliers of these shapes.
    """
    previous = warm.stats.extra.get("multipliers")
    if not isinstance(previous, dict):
        return None
    out: dict[str, Multipliers] = {}
    for role, d in problem.players.items():
        mult = previous.get(role)
        T = d.sizes[3]
        if not isinstance(mult, Multipliers) or mult.lam.shape[0] != d.p \
                or mult.nu.shape[0] != d.q or mult.lam.shape[1] < T \
                or mult.lam.shape[1] != mult.nu.shape[1]:
            return None
        if d.p or d.q:
            out[role] = Multipliers(mult.lam[:, -T:].copy(), mult.nu[:, -T:].copy(),
                                    min(max(mult.rho, penalty[0]), penalty[2]), mult.eps,
                                    schedule=penalty)
    return out


def warm_secants(warm: Result, game: StackedGame) -> Secants | None:
    r"""A warm start's secant pairs (``stats.extra["secants"]`` of an ilq solve), if they fit.

    The pairs are used only for the play they were taken around: the warm
    start's leader controls must be those they record (a result of a wrong
    belief, whose realized play is the TRUE followers', or a plan moved on by
    :func:`stackopt.receding.shifted`, has other controls: no pairs), or
    their last T stages for a :meth:`~stackopt.Result.tail` of the plan on a
    remaining game of horizon T.  The pairs of a tail keep their rows of those
    stages (of each block of the packed trajectory :math:`(x_{1..T}, u^L, u^F)`).
    """
    secants = warm.stats.extra.get("secants")
    if not isinstance(secants, Secants) or secants.u_leader is None:
        return None
    T, n, mL, mF = game.horizon, game.n, game.m_leader, game.m_follower
    full = secants.u_leader.shape[0]
    k = full - T
    uL = warm.u_leader
    if k < 0 or uL is None or uL.shape != (T, mL) \
            or not np.array_equal(uL, secants.u_leader[k:]):
        return None
    if k == 0:
        return secants
    if secants.dF.shape[0] != full * (n + mL + mF):
        return None
    rows = np.concatenate([np.arange(k * n, full * n),
                           full * n + np.arange(k * mL, full * mL),
                           full * (n + mL) + np.arange(k * mF, full * mF)])
    return Secants(secants.dF[rows], secants.dG[rows], uL)


def checked_options(backend: str, options: dict[str, Any]
                    ) -> tuple[float, int, tuple[float, float, float]]:
    """``tol``, ``max_iter`` and ``penalty`` of a solve (defaults filled in); unknown refused.

    Raises
    ------
    GameError
        For an option the backend does not know, a bad ``tol``, a
        ``max_iter`` that is not a non-negative integer, or a bad ``penalty``
        (:func:`check_penalty`).
    """
    check_options(backend, options, ("initial_guess", "penalty"))
    max_iter = check_max_iter(options.get("max_iter"))
    return check_tol(options.get("tol", DEFAULT_TOL)), \
        DEFAULT_MAX_ITER if max_iter is None else max_iter, \
        check_penalty(options.get("penalty"))


def check_penalty(value: Any) -> tuple[float, float, float]:
    """The ``penalty`` option (initial, growth, largest); None: the default schedule.

    The default is :data:`~stackopt.backends.ilq.derivatives.PENALTY`.

    Raises
    ------
    GameError
        Unless ``value`` is None or three finite numbers with
        ``0 < initial <= largest`` and ``growth > 1``.
    """
    if value is None:
        return PENALTY
    what = ("penalty (the augmented Lagrangian's schedule: initial, growth, largest; "
            f"default {PENALTY})")
    try:
        schedule = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise GameError(f"{what} must be three numbers, got {value!r}") from None
    if schedule.shape != (3,) or not np.all(np.isfinite(schedule)):
        raise GameError(f"{what} must be three finite numbers, got {value!r}")
    initial, growth, largest = map(float, schedule)
    if not 0.0 < initial <= largest:
        raise GameError(f"{what} must have 0 < initial <= largest, got {value!r}")
    if not growth > 1.0:
        raise GameError(f"{what} must have growth > 1 (the penalty grows and the "
                        f"smoothing shrinks with it), got {value!r}")
    return initial, growth, largest


def guessed_start(game: StackedGame, x0: FloatArray, initial_guess: Any
                  ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The first nominal of a guessed leader plan: its rollout with the followers at zero.

    ``game`` is the iteration's game (its ``m_follower`` stacks every
    follower's controls).  Where the rollout overflows (an unstable game and a
    large guess), the initial state is held instead.

    Raises
    ------
    GameError
        If ``initial_guess`` is not ``T * m_L`` finite numbers.
    """
    T, mL = game.horizon, game.m_leader
    try:
        uL = np.array(initial_guess, dtype=float)
    except (TypeError, ValueError):
        raise GameError("initial_guess (the leader's plan, the first nominal of the "
                        "iteration) must be a numeric array") from None
    if uL.size != T * mL or not np.all(np.isfinite(uL)):
        raise GameError(f"initial_guess (the leader's plan, the first nominal of the "
                        f"iteration) must be {T * mL} finite numbers (shape ({T}, {mL})), "
                        f"got shape {uL.shape}")
    uL = uL.reshape(T, mL)
    uF = np.zeros((T, game.m_follower))
    with np.errstate(all="ignore"):
        x = game.rollout(x0, uL, uF)
    if not (np.all(np.isfinite(x)) and float(np.max(np.abs(x))) < 1e8):
        x = np.tile(x0, (T + 1, 1))
    return x, uL, uF


__all__ = ["check_penalty", "checked_options", "guessed_start", "iterate_from_starts",
           "replay_warm_start", "stacked_rows", "warm_multipliers", "warm_secants"]
