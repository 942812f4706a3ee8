r"""The casadi backend's starts: where IPOPT starts the leader's NLP, and the multistart.

A start is a leader plan, the believed followers' controls and (when they
are the followers' own response to that plan, :class:`Start`) their
multipliers: a point on the believed followers' KKT manifold, from which
the leader's NLP is feasible at once.  :meth:`LeaderStarts.start_rounds`
gives the rounds of :func:`stackopt.pipeline.starts.solve_from_starts` (the
multistart ``starts``, and a NonlinearGame's fallbacks);
:meth:`LeaderStarts.initial_point` the NLP's start of one solve.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ...exceptions import GameError
from ...games.bilevel import Bilevel
from ...games.lqgame import LQGame
from ...games.nonlinear import NonlinearGame
from ...games.validation import check_int
from ...result import Result
from ..base import check_max_iter, check_warm_start, lq_followers_game, sample_start
from .nlp import Layout, OLGame
from .response import FollowerResponses, OwnProblem
from .solver import OPEN_LOOP, FloatArray

#: IPOPT's default ``acceptable_constr_viol_tol``: no ``ok`` status at a larger violation
#: of a row (``LeaderStarts.infeasible_plans``).
ACCEPTABLE_VIOLATION = 1e-2

#: NonlinearGame: the multistart (seeded, see ``CasadiKKTBackend.solve``) a solve falls
#: back to when its warm and cold starts both end non-ok.
FALLBACK_STARTS = 6


@dataclass
class Start:
    """A multistart point: a plan, the believed follower's response and its multipliers."""

    u_leader: FloatArray
    u_follower: FloatArray
    multipliers: FloatArray


def plans(game: OLGame | LQGame, guess: Any) -> tuple[FloatArray, FloatArray | None]:
    """An initial guess as (u_leader (T, m_L), the followers' controls or None), or a GameError.

    The followers' controls of a pair ``(u_leader, u_follower)`` are one
    array (T, m_F) for one follower; for k followers the sequence of their
    k arrays (T, m_j) or the stacked (T, sum m_j), returned stacked.
    """
    T, mL = game.horizon, game.m_leader
    ms = tuple(game.m_followers)
    mF = sum(ms)
    uF: Any = None
    uL = guess
    if isinstance(guess, tuple):
        if len(guess) != 2:
            raise GameError(f"initial_guess must be a plan or a pair (u_leader, u_follower), "
                            f"got a tuple of length {len(guess)}")
        uL, uF = guess
    if getattr(game, "has_follower_sequence", False) and isinstance(uF, (list, tuple)):
        if len(uF) != len(ms) or any(np.shape(u) != (T, m) for u, m in zip(uF, ms)):
            raise GameError(f"initial_guess (u_follower) must be {len(ms)} arrays of shapes "
                            f"{[(T, m) for m in ms]}, got shapes {[np.shape(u) for u in uF]}")
        uF = np.hstack(uF)
    try:
        a = np.asarray(uL, dtype=float)
        b = None if uF is None else np.asarray(uF, dtype=float)
    except (TypeError, ValueError):
        raise GameError("initial_guess must be numeric arrays") from None
    if a.size != T * mL or not np.all(np.isfinite(a)):
        raise GameError(f"initial_guess (u_leader) must be {T * mL} finite numbers (shape "
                        f"({T}, {mL})), got shape {a.shape}")
    if b is not None and (b.size != T * mF or not np.all(np.isfinite(b))):
        raise GameError(f"initial_guess (u_follower) must be {T * mF} finite numbers (shape "
                        f"({T}, {mF})), got shape {b.shape}")
    return a.reshape(T, mL), None if b is None else b.reshape(T, mF)


class LeaderStarts(FollowerResponses):
    """The starts of the casadi backend's leader NLP (a base of the backend)."""

    @staticmethod
    def ipopt_options(max_iter: Any, verbose: bool,
                       solver_options: dict[str, Any] | None) -> dict[str, Any]:
        """IPOPT's options of a solve: ``max_iter`` (checked), the log, ``solver_options``."""
        opts: dict[str, Any] = {}
        if max_iter is not None:
            opts["max_iter"] = check_max_iter(max_iter)
        if verbose:
            opts.update(print_level=5, sb="no")
        opts.update(solver_options or {})
        return opts

    def start_rounds(self, game: Any, x0: ArrayLike, *, info: str = OPEN_LOOP,
                     belief: Any = None, starts: int = 1, seed: int = 0,
                     **options: Any) -> list[list[Callable[[], dict[str, Any]]]] | None:
        r"""The starts of a solve, in rounds (:func:`stackopt.pipeline.starts.solve_from_starts`).

        ``starts > 1``: one round, the multistart: ``initial_guess`` (on a
        NonlinearGame without one, the cold start below) and ``starts - 1``
        seeded points (uniform within the leader's and the believed
        followers' bounds where both are finite, in a box of
        half-width :data:`~stackopt.backends.base.START_RADIUS`
        ``* max(1, |guess|)`` around the guess elsewhere), each put on the
        believed followers' response to its plan (:meth:`believed_response`:
        one follower's best response, k followers' Nash response).  A
        NonlinearGame without ``initial_guess``: the fallbacks, one round
        each, taken only when the rounds before end with no ``ok`` result:
        the believed followers' response to the warm plan
        (:meth:`response_start`; the warm play itself when that response
        fails), the same at the zero plan (the cold start), and
        :data:`FALLBACK_STARTS` points of the seeded multistart around the
        cold one.  Why: the leader's NLP holds only the follower's KKT rows,
        so near a start it can converge to a plan whose believed response is
        a saddle, and the second-order restarts from the follower's local
        minimum near it return to the same plan; measured on the unicycle
        study (T = 10), such re-plans were solved from the cold start, and the
        cold solves that failed so from another multistart point.  None
        (one plan, as given) otherwise, and for an open-loop LQ game with k
        followers (an equality QP: one solution, whatever the start).  Only
        the leader's data enter a start: its bounds and its belief.
        """
        starts = check_int(starts, "starts", 1)
        seed = check_int(seed, "seed", 0)
        guess = options.get("initial_guess")
        several = getattr(game, "has_follower_sequence", False)
        nonlinear = isinstance(game, NonlinearGame) and guess is None
        if starts == 1 and not nonlinear:
            return None
        if info != OPEN_LOOP or isinstance(game, Bilevel) or (
                several and lq_followers_game(game) is not None):
            return None  # plan() names the fault, or solves exactly
        cgame, models = self.believed(game, belief)
        x0v = cgame.check_x0(x0)
        if guess is not None:
            plans(cgame, guess)  # a malformed guess is named before any solve
        opts = self.ipopt_options(options.get("max_iter"), bool(options.get("verbose")),
                                   options.get("solver_options"))
        # The flag keys the built response problem: k followers' Nash response shares
        # the plan's; one follower's seeded responses share the realization's (the same
        # NLP: built once a solve, not once for the starts and once for the play).
        keyed = {"check_convexity": bool(options.get("check_convexity", True))} \
            if several else {}
        responding = {"check_convexity": bool(options.get("check_convexity", True)),
                      "checked": False}
        cold: list[Any] = []

        def cold_start() -> Any:
            if not cold:
                point = self.response_start(cgame, models, x0v, None, opts, **keyed)
                cold.append(np.zeros((cgame.horizon, cgame.m_leader)) if point is None
                            else point)
            return cold[0]

        def center() -> Any:
            # the multistart's first point is the cold plan and response without multipliers
            c = cold_start()
            return (c.u_leader, c.u_follower) if isinstance(c, Start) else c

        if starts > 1:
            first = (lambda: {"initial_guess": cold_start()}) if nonlinear else (
                lambda: {"initial_guess": guess})
            return [[first, *self._seeded(cgame, models, x0v, starts - 1, seed,
                                          center if nonlinear else (lambda: guess), opts,
                                          responding)]]
        rounds: list[list[Callable[[], dict[str, Any]]]] = []
        warm = check_warm_start(options.get("warm_start"), cgame, OPEN_LOOP)
        if warm is not None:
            def warm_start() -> dict[str, Any]:
                point: Any = self.response_start(cgame, models, x0v, warm, opts, **keyed)
                if point is None:  # the warm play itself (its states are its rollout)
                    point = (warm.u_leader, warm.u_follower)
                return {"initial_guess": point}
            rounds.append([warm_start])
        rounds.append([lambda: {"initial_guess": cold_start(), "warm_start": None}])
        rounds.append([lambda: {"initial_guess": center(), "warm_start": None},
                       *self._seeded(cgame, models, x0v, FALLBACK_STARTS - 1, seed, center,
                                     opts, responding, warm_start=None)])
        return rounds

    def believed(self, game: Any, belief: Any) -> tuple[OLGame, Any]:
        """The open-loop game and the believed followers: one model, or k of them (checked)."""
        if getattr(game, "has_follower_sequence", False):
            return game, tuple(game.check_beliefs(belief))
        return self.open_loop(game, belief)

    def believed_response(self, game: OLGame, models: Any, x0: FloatArray, u_leader: FloatArray,
                          opts: dict[str, Any], *, checked: bool = True,
                          **options: Any) -> Start | None:
        """The believed followers' response to a plan, with its multipliers (None: failed).

        One follower: its best response
        (:meth:`~stackopt.backends.casadi.response.FollowerResponses.follower_response`, with its
        saddle escapes); k followers: their Nash response at the plan
        (:meth:`~stackopt.backends.casadi.nash.NashResponse.respond`).
        The multipliers are the leader NLP's entries after the controls (see
        :meth:`initial_point`).  A response not ``checked`` at its point (a
        seeded start's) of one follower whose response problem has no
        second-order check (it is checked convex: no saddle to escape) is
        the same solve and polish, without the report a start does not read
        (its KKT residuals, its convexity there).
        """
        prob = self.unchecked_problem(game, models, opts, checked, **options)
        if prob is not None:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                prob, w, pval, mult, _, status = self.response_solution(
                    game, u_leader, x0, models,
                    check_convexity=bool(options.get("check_convexity", True)),
                    solver_options=opts, initial_guess=options.get("initial_guess"),
                    cost_only=True)
            if not status.ok:
                return None
            w, mult = prob.polish(w, pval, mult)  # as follower_response's solve
            return Start(u_leader, prob.layout.unpack(w)["UF"], mult)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            uF, status, report = self.follower_response(game, u_leader, x0, models,
                                                        solver_options=opts, **options)
        return Start(u_leader, uF, report["multipliers"]) if status.ok else None

    def unchecked_problem(self, game: OLGame, models: Any, opts: dict[str, Any],
                          checked: bool, **options: Any) -> OwnProblem | None:
        """The response problem of a response not ``checked`` (:meth:`believed_response`), or None.

        One follower without cones whose response problem has no
        second-order check; None where the response is the full one.
        """
        if checked or isinstance(models, tuple) or models.follower_cones:
            return None
        check = bool(options.get("check_convexity", True))
        prob, _ = self.response_problem(game, models, check, opts)
        return prob if prob.second_order is None else None

    def infeasible_plans(self, game: OLGame, models: Any, x0: FloatArray,
                         plans: list[FloatArray], opts: dict[str, Any], *,
                         checked: bool = True, **options: Any) -> list[bool]:
        r"""Per plan, whether its believed response is one IPOPT cannot accept (not solved then).

        Where the response is not ``checked`` (:meth:`unchecked_problem`) and
        its rows are affine, one LP for all the plans
        (:meth:`~stackopt.backends.casadi.response.OwnProblem.infeasibility`)
        gives each one's least violation :math:`t^\star`; above IPOPT's
        loosest constraint tolerance of an ``ok`` status
        (``acceptable_constr_viol_tol``, default :data:`ACCEPTABLE_VIOLATION`,
        and ``constr_viol_tol``, absolute) every point violates a row by more
        than that, so IPOPT's solve ends non-ok (``Infeasible_Problem_Detected``,
        after a restoration phase) and the start falls back as it would.
        False where it cannot be decided so.
        """
        prob = self.unchecked_problem(game, models, opts, checked, **options)
        least = None if prob is None or not plans else prob.infeasibility(
            [prob.parameters(x0, plan, models) for plan in plans])
        if least is None:
            return [False] * len(plans)
        limit = max(ACCEPTABLE_VIOLATION, float(opts.get("acceptable_constr_viol_tol", 0.0)),
                    float(opts.get("constr_viol_tol", 0.0)))
        return [t > limit for t in least]

    def _seeded(self, cgame: OLGame, models: Any, x0v: FloatArray, count: int,
                seed: int, center: Callable[[], Any], opts: dict[str, Any],
                responding: dict[str, Any], **extra: Any
                ) -> list[Callable[[], dict[str, Any]]]:
        """``count`` seeded starts around ``center()``, each on the believed followers' response.

        The points are drawn in order from one generator (``seed``), when the
        first of them is asked for, in the leader's bounds and the believed
        followers' (``models``: one model, or k); ``responding``: the options
        of their response (:meth:`believed_response`).
        """
        drawn: list[dict[str, Any]] = []
        T, off = cgame.horizon, cgame.time_offset
        believed = models if isinstance(models, tuple) else (models,)
        mF = sum(cgame.m_followers)

        def draw() -> None:
            guess = center()
            rng = np.random.default_rng(seed)
            uL0, uF0 = plans(cgame, guess) if guess is not None else (
                np.zeros((T, cgame.m_leader)), None)
            uF_center = np.zeros((T, mF)) if uF0 is None else uF0
            lower, upper = zip(*(model.bounds_over(m, T, off)
                                 for model, m in zip(believed, cgame.m_followers)))
            boxes = ((uL0, *cgame.leader.bounds_over(cgame.m_leader, T, off)),
                     (uF_center, np.hstack(lower), np.hstack(upper)))
            samples = [[sample_start(rng, *box) for box in boxes] for _ in range(count)]
            skip = self.infeasible_plans(cgame, models, x0v, [uL for uL, _ in samples],
                                         opts, **responding)
            for (uL, uF), infeasible in zip(samples, skip):
                # Start on the believed followers' response to the sampled plan: a
                # point the leader's problem can move from (random followers' controls
                # mostly land in the basin of the same local solution, whatever the plan).
                point = None if infeasible else self.believed_response(
                    cgame, models, x0v, uL, opts, **responding)
                drawn.append({"initial_guess": (uL, uF) if point is None else point,
                              **extra})

        def start(k: int) -> dict[str, Any]:
            if not drawn:
                draw()
            return drawn[k]

        return [lambda k=k: start(k) for k in range(count)]  # type: ignore[misc]

    def response_start(self, game: OLGame, belief: Any, x0: FloatArray,
                        warm: Result | None, opts: dict[str, Any], **options: Any
                        ) -> Start | None:
        r"""A start on the believed follower's KKT manifold: its response to the start plan.

        ``belief``: one model, or k followers' (their Nash response);
        ``options``: those of :meth:`believed_response`.

        The plan is the warm start's (its tail after a re-plan) or zero.  On a
        NonlinearGame the KKT rows of the leader's NLP are nonlinear in
        :math:`(x, u^F, p)`: from the rolled-out states with the follower's
        controls and multipliers at zero (or at the TRUE follower's realized
        controls of a warm start, which the belief's rows do not hold) IPOPT's
        restoration phase can end at a local minimum of the infeasibility
        (``Infeasible_Problem_Detected`` on the unicycle study), while a
        point that satisfies the dynamics and the belief's KKT system (the
        multipliers are the response NLP's own) is feasible from the start.
        None (the default start) when that response fails.
        """
        uL = (np.zeros((game.horizon, game.m_leader)) if warm is None
              else np.asarray(warm.u_leader, dtype=float))
        guess = None if warm is None else warm.u_follower
        if not np.all(np.isfinite(uL)):
            return None
        return self.believed_response(game, belief, x0, uL, opts, initial_guess=guess,
                                      **options)

    @staticmethod
    def initial_point(layout: Layout, game: OLGame, x0: FloatArray,
                       warm: Result | None, guess: Any) -> FloatArray:
        """IPOPT's start: the guess (plans, states rolled out), else the warm start, else 0.

        The leader NLP's variables (the ``layout`` of
        :class:`~stackopt.backends.casadi.followers.FollowersProblem`) are
        the states, the plan, every follower's controls ``U0..``, then
        the multipliers (each follower's costates, then its inequalities' and
        equalities'): a :class:`Start`'s multipliers fill that tail.
        """
        w0 = np.zeros(layout.total)
        sl = layout.slices()
        ms = tuple(game.m_followers)
        controls = [sl[f"U{j}"] for j in range(len(ms))]
        if isinstance(guess, Start):
            # The multipliers are the followers' own at (u_leader, u_follower): the start
            # satisfies the believed followers' KKT systems.
            at = sl["P0"].start
            w0[at:at + guess.multipliers.size] = guess.multipliers
            guess = (guess.u_leader, guess.u_follower)
        if guess is not None:
            uL, uF = plans(game, guess)
            with np.errstate(all="ignore"):
                xs = game.rollout(x0, uL, np.zeros((game.horizon, sum(ms)))
                                  if uF is None else uF)
            w0[sl["UL"]] = uL.ravel()
            if uF is not None:
                for part, u in zip(controls, np.split(uF, np.cumsum(ms)[:-1], axis=1)):
                    w0[part] = u.ravel()
            if np.all(np.isfinite(xs)):
                w0[sl["X"]] = xs[1:].ravel()
        elif warm is not None:
            w0[sl["X"]] = warm.x[1:].ravel()
            w0[sl["UL"]] = warm.u_leader.ravel()
            played = warm.u_follower if isinstance(warm.u_follower, list) \
                else [warm.u_follower]
            for part, u in zip(controls, played):
                w0[part] = np.asarray(u).ravel()
        elif isinstance(game, NonlinearGame):
            # zero plans, and their states: a start on the dynamics' manifold (zero
            # states can be a poor start, e.g. a unicycle's speed and heading)
            with np.errstate(all="ignore"):
                xs = game.rollout(x0, np.zeros((game.horizon, game.m_leader)),
                                  np.zeros((game.horizon, sum(ms))))
            if np.all(np.isfinite(xs)):
                w0[sl["X"]] = xs[1:].ravel()
        return w0


__all__ = ["ACCEPTABLE_VIOLATION", "FALLBACK_STARTS", "LeaderStarts", "Start", "plans"]
