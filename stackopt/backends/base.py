"""The backend protocol and what backends share: options, starts, iteration log, progress bar."""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from contextvars import ContextVar
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..cache import LRUCache
from ..exceptions import GameError, did_you_mean
from ..games.lqgame import LQGame
from ..games.validation import check_flag, check_int
from ..lq.algebra import NASH_RCOND
from ..lq.response import followers_riccati, not_unique
from ..residuals import check_tol
from ..result import Result

FloatArray = NDArray[np.float64]

@runtime_checkable
class Backend(Protocol):
    """A solver backend (scipy's callable ``method``, qpsolvers' solver entry).

    Attributes
    ----------
    name : str
        Registry name, e.g. ``"lq"``.
    required_modules : tuple of str
        Importable modules the backend needs (checked with ``find_spec``).
    extra : str
        The pip extra that installs them (``pip install stackopt[extra]``).

    A backend may also set ``leader_optimality``: ``"global"`` when every
    ``ok`` plan it returns is proved optimal against its belief (a convex
    leader problem, or a global solver's bound), else ``"stationary"`` (the
    default: the leader's first-order conditions), the result's
    ``stackopt.Result.leader_optimality``.
    """

    name: str
    required_modules: tuple[str, ...]
    extra: str

    def accepts(self, game: Any, info: str) -> bool:
        """Whether this backend can solve ``game`` under information ``info``.

        Parameters
        ----------
        game : object
            The game (e.g. an :class:`~stackopt.LQGame` or a ``ConvexGame``).
        info : str
            The information structure, ``"open_loop"`` or ``"feedback"``.

        Returns
        -------
        bool
            True iff :meth:`plan` handles this kind of game under ``info``.
        """
        ...

    def plan(
        self, game: Any, x0: ArrayLike | None, *, info: str, belief: Any = None,
        **options: Any
    ) -> Any:
        """The leader's strategy against ``belief``: the backend's whole job.

        A backend never realizes or grades: :func:`stackopt.solve` realizes
        the returned :class:`~stackopt.strategy.Strategy` against the TRUE
        follower(s) (:func:`stackopt.pipeline.realize.realize`), checks and grades it.

        Parameters
        ----------
        game : object
            A game this backend :meth:`accepts`; its ``follower`` is the TRUE
            follower cost.
        x0 : array_like, shape (n,), or None
            Initial state (None for a static :class:`~stackopt.Bilevel` problem).
        info : str
            The information structure, ``"open_loop"`` or ``"feedback"``.
        belief : object, optional
            The follower model the leader optimizes against, of the same kind
            as ``game.follower``; default None: the true follower.
        **options
            Backend-specific options, passed through unchanged.

        Returns
        -------
        Strategy
            The announced plan or policy, the play the leader anticipated,
            its anticipated cost, multipliers and solver stats, and how the
            pipeline realizes it (:meth:`~stackopt.strategy.Strategy.realized_by`);
            a failed solve is a strategy marked failed
            (:meth:`~stackopt.strategy.Strategy.failed_on`), never an exception.

        Raises
        ------
        GameError
            For a malformed game, ``x0``, ``belief`` or option.
        """
        ...


#: Multistart boxes around the guess where a variable is not bounded on both sides:
#: half-width ``START_RADIUS * max(1, |guess|)``.
START_RADIUS = 10.0

def sample_start(rng: np.random.Generator, center: FloatArray, lower: FloatArray,
                 upper: FloatArray) -> FloatArray:
    """A multistart point: uniform in the bounds, or in the box around ``center`` they cut."""
    c = np.clip(center, lower, upper)
    radius = START_RADIUS * max(1.0, float(np.max(np.abs(c), initial=0.0)))
    boxed = np.isfinite(lower) & np.isfinite(upper)
    lo = np.where(boxed, lower, np.maximum(lower, c - radius))
    hi = np.where(boxed, upper, np.minimum(upper, c + radius))
    lo, hi = np.where(np.isfinite(lo), lo, c), np.where(np.isfinite(hi), hi, c)
    return np.asarray(lo + (hi - lo) * rng.random(c.shape))


class IterationLog:
    """The iteration log of an iterative backend: a header, then one line per iteration.

    Printed to ``sys.stdout`` (where IPOPT and Clarabel print theirs) only when
    ``verbose``; with a progress bar on the terminal the lines go through
    ``tqdm.write`` so that the two do not garble each other.  Each line also
    updates the running progress bar's postfix (:func:`progress_bar`), so a
    long single solve shows its iterations on the bar even when not verbose.

    Parameters
    ----------
    title : str
        What is iterated, e.g. ``"ilq: the leader's plan"``.
    columns : sequence of str
        The names of the values of a line, in order.
    verbose : bool
        Print; False only updates the progress bar.

    Examples
    --------
    >>> log = IterationLog("demo", ("iter", "residual"), verbose=True)
    >>> log(1, 0.25)
    demo
     iter     residual
        1    2.500e-01
    """

    def __init__(self, title: str, columns: Sequence[str], verbose: bool) -> None:
        self.title, self.columns, self.verbose = title, tuple(columns), bool(verbose)
        self._titled = self._headed = False

    def _cell(self, value: Any, column: str) -> str:
        width = max(12, len(column))
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.number)):
            return f"{value!s:>{width}}"
        if isinstance(value, (int, np.integer)):
            return f"{int(value):>{max(5, len(column))}d}"
        return f"{float(value):>{width}.3e}"

    def note(self, text: str) -> None:
        """A line of its own (a new start, a multiplier update), under the title."""
        self._write(f"  {text}")

    def __call__(self, *values: Any) -> None:
        """One iteration's line: ``values`` in the order of ``columns``."""
        cells = [self._cell(v, c) for v, c in zip(values, self.columns)]
        bar = _BAR.get()
        if bar is not None:
            bar.set_postfix_str(", ".join(f"{c} {v.strip()}" for c, v in
                                          zip(self.columns, cells)), refresh=False)
            bar.update(0)  # redraws, once the bar's delay has passed
        if not self._headed:
            self._headed = True
            self._write(" ".join(f"{c:>{len(cell)}}" for c, cell in zip(self.columns, cells)))
        self._write(" ".join(cells))

    def _write(self, line: str) -> None:
        if not self.verbose:
            return
        if not self._titled:
            self._titled = True
            self._write(self.title)
        bar = _BAR.get()
        if bar is not None and not bar.disable:
            bar.write(line, file=sys.stdout)
        else:
            print(line)


#: The progress bar of the running solve (None: none), for :class:`IterationLog`.
_BAR: ContextVar[Any] = ContextVar("stackopt_progress_bar", default=None)
#: Seconds a solve runs before its progress bar appears: short solves show none.
PROGRESS_DELAY = 2.0


def bar_wanted(progress: bool | None) -> bool:
    """Whether :func:`progress_bar` may show a bar: ``progress`` True, or None on a terminal.

    tqdm's ``disable=None`` (no bar off a terminal), decided before building
    one: a solve in a script or a loop pays nothing for its bar.
    """
    if progress is None:
        return hasattr(sys.stderr, "isatty") and sys.stderr.isatty()
    return bool(progress)


@contextmanager
def progress_bar(total: int, description: str, progress: bool | None) -> Iterator[Any]:
    """A tqdm bar over ``total`` units (a solve's starts), or None.

    ``progress``: None shows the bar only on a terminal (tqdm's
    ``disable=None``) and only once the solve has run
    :data:`PROGRESS_DELAY` seconds; True always; False never.  Without tqdm
    (the ``progress`` extra) there is no bar.  While it runs, the
    :class:`IterationLog` lines of the backends update its postfix.
    """
    try:
        from tqdm import tqdm
    except ImportError:  # the optional "progress" extra
        tqdm = None
    if tqdm is None or not bar_wanted(progress):
        yield None
        return
    bar = tqdm(total=total, desc=description, unit="start", leave=False,
               disable=None if progress is None else False, file=sys.stderr,
               delay=PROGRESS_DELAY if progress is None else 0.0)
    token = _BAR.set(bar)
    try:
        yield bar
    finally:
        _BAR.reset(token)
        bar.close()


def _ignore_sigint() -> None:
    """Worker initializer: Ctrl-C is the parent's to handle (it stops the pool)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


def spawn_pool(workers: int) -> Any:
    """A pool of ``workers`` local processes (``ProcessPoolExecutor``, spawn).

    The one way the library starts worker processes: a sweep's chunks
    (:class:`stackopt.executors.ProcessExecutor`) and a solve's starts
    (``workers=``, :func:`stackopt.pipeline.starts.solve_from_starts`).
    Spawned, not forked: the parent may run threads (tqdm, dask), which fork
    does not copy safely; Ctrl-C is left to the parent.
    """
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    return ProcessPoolExecutor(max_workers=workers, initializer=_ignore_sigint,
                               mp_context=multiprocessing.get_context("spawn"))


#: Options every backend accepts (:func:`stackopt.solve`).
COMMON_OPTIONS = ("tol", "max_iter", "verbose", "warm_start")

#: The keywords :func:`stackopt.solve` itself takes: a misspelling of one of them
#: arrives among the options, and the message suggests the keyword.
SOLVE_KEYWORDS = ("x0", "info", "backend", "belief", "starts", "seed", "workers",
                  "check_convexity", "progress", "certify")


def check_max_iter(value: Any) -> int | None:
    """``max_iter`` (iterations of an iterative solver) as an int, None for the default.

    The one check of the option on every backend: a non-negative integer
    (0 stops at the start, where a solver allows it), never a bool.

    Raises
    ------
    GameError
        Naming ``max_iter`` and its role, for anything else.
    """
    if value is None:
        return None
    return check_int(value, "max_iter (the solver's iteration limit)", 0)


def check_options(backend: str, options: dict[str, Any], known: tuple[str, ...]) -> None:
    """Refuse an option the backend does not know; check the common options' values.

    Parameters
    ----------
    backend : str
        The backend's name, for the message.
    options : dict
        Every keyword argument the backend received (the common ones
        included).
    known : tuple of str
        The backend-specific options it understands.

    Raises
    ------
    GameError
        For any key of ``options`` not in :data:`COMMON_OPTIONS` or ``known``
        (the message suggests the closest name, :func:`~stackopt.exceptions.did_you_mean`,
        and lists the backend's options); for a ``tol``
        (:func:`~stackopt.residuals.check_tol`), ``max_iter``
        (:func:`check_max_iter`) or ``verbose`` (True or False) of the wrong kind.
    """
    unknown = sorted(set(options) - set(COMMON_OPTIONS) - set(known))
    if unknown:
        allowed = COMMON_OPTIONS + known
        hint = did_you_mean(unknown[0], allowed + SOLVE_KEYWORDS)
        raise GameError(
            f"unknown option(s) {', '.join(map(repr, unknown))} for the {backend!r} backend"
            f"{hint}; its options: {', '.join(allowed)}")
    if "tol" in options:
        check_tol(options["tol"])
    check_max_iter(options.get("max_iter"))
    if "verbose" in options:
        check_flag(options["verbose"], "verbose", "whether the solver's log is printed")


def check_warm_start(warm_start: Any, game: Any, info: str) -> Result | None:
    """Return ``warm_start`` (a Result of the same game and ``info``) or raise a GameError.

    Parameters
    ----------
    warm_start : Result or None
        A previous result to start from.
    game : object
        The game being solved (its horizon and sizes must match).
    info : str
        The information structure being solved.

    Returns
    -------
    Result or None
        ``warm_start`` when it is usable: an ok result of matching shapes;
        None when it is None or not ok (nothing to start from).

    Raises
    ------
    GameError
        If ``warm_start`` is not a Result, or its shapes or ``info`` differ.
    """
    if warm_start is None:
        return None
    if not isinstance(warm_start, Result):
        raise GameError(f"warm_start must be a Result of a previous solve of this game, got "
                        f"{type(warm_start).__name__}")
    expected = (game.horizon, game.m_leader)
    if getattr(game, "has_follower_sequence", False):
        followers_fit = isinstance(warm_start.u_follower, list) and [
            u.shape[1] for u in warm_start.u_follower] == list(game.m_followers)
    else:
        followers_fit = not isinstance(warm_start.u_follower, list) \
            and warm_start.u_follower.shape[1] == game.m_follower
    if warm_start.u_leader.shape != expected or warm_start.x.shape[1] != game.n \
            or not followers_fit:
        raise GameError(f"warm_start has u_leader of shape {warm_start.u_leader.shape} and "
                        f"{warm_start.x.shape[1]} states, expected {expected} and {game.n}: "
                        f"not a result of this game")
    if warm_start.info != info:
        raise GameError(f"warm_start was solved with info={warm_start.info!r}, not {info!r}")
    return warm_start if warm_start.status.ok else None


#: ``plan(game, x0, beliefs) -> Strategy``: a backend's open-loop plan against k
#: believed followers (follower fields stacked, see
#: :func:`stackopt.pipeline.realize.realize_lq`).
FollowersPlanner = Callable[[Any, Any, tuple[Any, ...]], Any]


def plan_lq_followers(game: Any, x0: ArrayLike, belief: Any, plan: FollowersPlanner,
                      cache: LRUCache[Any] | None = None) -> Any:
    r"""An open-loop LQ game with k >= 2 followers, planned by a backend's own ``plan``.

    The frame every non-closed-form backend shares for such games: the
    beliefs checked (one per follower, None for the truth); the believed
    followers' Nash response checked to be unique (their O(T) sweep
    :func:`~stackopt.lq.response.nash_riccati`: its pivots are the
    followers' stacked stationarity system eliminated stage by stage, so a
    singular pivot is a non-unique response and the leader's problem is not
    defined); then the backend's plan against them, to be realized by
    :func:`~stackopt.pipeline.realize.realize_lq` (the TRUE followers' Nash
    response to the plan, their uniqueness checked too).  The followers'
    sweeps do not depend on x0: they are kept in ``cache`` (the calling
    backend instance's) when one is given.

    Returns
    -------
    Strategy
        With its realization.

    Raises
    ------
    stackopt.NashNotUnique
        If the believed followers' Nash response is not unique.
    """
    beliefs = game.check_beliefs(belief)
    x0v = game.check_x0(x0)
    ric = followers_riccati(game, beliefs, cache)
    if not ric.rcond >= NASH_RCOND:
        raise not_unique("believed", f"at stage {ric.worst} (open loop)", ric.rcond)
    strategy = plan(game, x0v, beliefs)
    truth = all(b is t for b, t in zip(beliefs, game.followers))
    true_ric = ric if truth else followers_riccati(game, game.followers, cache)
    return strategy.realized_by("lq", game, x0v, belief_is_truth=truth,
                                beliefs=beliefs, riccati=true_ric, believed_riccati=ric)


def lq_followers_game(game: Any) -> Any:
    """The :class:`~stackopt.LQGame` of a general game with k followers that is exactly LQ.

    A :class:`~stackopt.ConvexGame` or :class:`~stackopt.NonlinearGame`
    with a sequence of followers, time-invariant linear dynamics and
    unconstrained quadratic players (``game.is_lq``) is the LQ game of its
    ``to_lq()``; None for any other game (an LQGame is returned as is).
    """
    if isinstance(game, LQGame):
        return game
    if getattr(game, "has_follower_sequence", False) and getattr(game, "is_lq", False):
        return game.to_lq()
    return None


def lq_beliefs(game: Any, belief: Any) -> Any:
    """Beliefs of a general game's followers as the QuadraticCost entries of its LQ game.

    ``belief`` is None or a sequence of (PlayerModel or None); each model must
    be an unconstrained quadratic one (its ``quadratic`` cost is used).

    Raises
    ------
    GameError
        Naming ``belief[j]`` when an entry is constrained or not quadratic.
    """
    if isinstance(game, LQGame) or belief is None:
        return belief
    checked = game.check_beliefs(belief)
    out: list[Any] = []
    for j, (b, truth) in enumerate(zip(checked, game.followers)):
        if b is truth:
            out.append(None)
            continue
        if b.quadratic is None or b.has_constraints:
            raise GameError(f"belief[{j}] must be an unconstrained quadratic PlayerModel in a "
                            f"general game with several followers (solved as its LQ game)")
        out.append(b.quadratic)
    return out
