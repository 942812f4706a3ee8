r"""The paper's Monte Carlo study (Sec. V): the study definition and its computational kernel.

One *run* draws :math:`\sigma \sim U(0, 1]` and :math:`x_0 \sim U[-b, b]^8`
from its own random stream ``np.random.default_rng([seed, run])`` and plays
the study's game, a :class:`StudyProblem` passed in by the caller (the
paper's is ``stackopt.problems.collision_avoidance.study_problem()``, which
:mod:`stackopt.sweep` uses by default: this module never imports a problem
definition, so data flows one way), for every combination of

* information structure ``INFOS`` = open loop, feedback,
* re-planning period :math:`\tau` in ``config.taus`` (updates at
  :math:`0, \tau, 2\tau, \dots < T`),
* true follower intention ``TRUTHS`` = T, I, A,
* leader policy ``POLICIES`` = a fixed belief T, I, A, or Ad (the MMAE of
  :mod:`stackopt.estimation`, its argmax used at every update; at
  :math:`t = 0` the uniform prior ties and the documented tie-break, the
  first model in the order T, I, A, makes Ad start with T),

recording the leader's total cost :math:`J^L_{0:T}`.  The follower always
plays its TRUE best response to the announced remainder.

Two code paths compute the same numbers (both take ``(config, runs, problem)``):

* :func:`compute_chunk_naive`: :func:`stackopt.simulate_periodic`
  per run x info x tau x truth x policy, every re-plan solved from scratch
  (OL with the paper's batch formula).
* :func:`compute_chunk`: the fast kernel (see its docstring), batched over
  runs with stacked per-item operations only, so a run's numbers never
  depend on which other runs share its chunk (bit-reproducible sweeps).

The same study on a game without a closed form (nonlinear dynamics,
constraints) is :mod:`stackopt.study`.
"""

from __future__ import annotations

import numbers
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from . import batched
from .estimation import (
    DEFAULT_TEMPERATURE,
    MMAE,
    check_temperature,
)
from .exceptions import GameError, StackoptError
from .games.lqgame import LQGame
from .games.quadratic import QuadraticCost, require_plain

FloatArray = NDArray[np.float64]

TRUTHS = ("T", "I", "A")
POLICIES = ("T", "I", "A", "Ad")
TAUS = (1, 2, 5, 10, 20)
INFOS = ("open_loop", "feedback")
STATE_DIM = 8
_BLOCK = 200  # runs per internal block of the fast kernel
#: Modules whose source determines the LQ study's numbers, besides the problem's own
#: module (the module of ``StudyProblem.dynamics``): the kernel, the estimator, the LQ
#: closed form.
CODE_MODULES = ("stackopt.montecarlo", "stackopt.batched", "stackopt.estimation",
                "stackopt.lq.ops", "stackopt.lq.tpbvp", "stackopt.lq.response", "stackopt.lq.fse")


def check_bounded_int(value: Any, name: str, low: int, high: int | None = None) -> int:
    """``value`` as an int in ``low..high``; the study's (and CLI's) messages name the bound."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise GameError(f"{name} must be an integer, got {value!r}")
    value = int(value)
    if value < low or (high is not None and value > high):
        bound = f">= {low}" if high is None else f"in {low}..{high}"
        raise GameError(f"{name} must be {bound}, got {value}")
    return value


@dataclass(frozen=True)
class StudyConfig:
    r"""The Monte Carlo study's settings (paper Sec. V-A defaults).

    Parameters
    ----------
    runs : int
        Number of runs N >= 1 (paper: 1000).
    seed : int
        Base seed >= 0; run ``i`` uses ``np.random.default_rng([seed, i])``.
    horizon : int
        T >= 1 (paper: 20).
    taus : tuple of int
        Re-planning periods, each in 1..T, distinct.
    x0_bound : float
        :math:`x_0 \sim U[-b, b]^8`, b > 0 (paper: 20).
    temperature : float
        The MMAE's softmin temperature :math:`\theta > 0`; default
        :data:`stackopt.estimation.DEFAULT_TEMPERATURE` = 1.0 (state units:
        a residual norm of 1 costs a model a factor e in likelihood).

    Raises
    ------
    GameError
        One line naming the argument, e.g. ``"runs must be >= 1, got 0"``,
        ``"tau 25 is outside 1..20"``.
    """

    runs: int = 1000
    seed: int = 0
    horizon: int = 20
    taus: tuple[int, ...] = TAUS
    x0_bound: float = 20.0
    temperature: float = DEFAULT_TEMPERATURE

    def __post_init__(self) -> None:
        check_bounded_int(self.runs, "runs", 1)
        check_bounded_int(self.seed, "seed", 0)
        T = check_bounded_int(self.horizon, "horizon", 1)
        try:
            taus = tuple(self.taus)
        except TypeError:
            raise GameError(f"taus must be a sequence of integers, got {self.taus!r}") from None
        if not taus:
            raise GameError("taus must hold at least one re-planning period")
        for tau in taus:
            if isinstance(tau, bool) or not isinstance(tau, numbers.Integral):
                raise GameError(f"tau {tau!r} is not an integer")
            if not 1 <= tau <= T:
                raise GameError(f"tau {tau} is outside 1..{T}")
        if len(set(taus)) != len(taus):
            raise GameError(f"taus must be distinct, got {list(taus)}")
        object.__setattr__(self, "taus", tuple(int(t) for t in taus))
        try:
            bound = float(self.x0_bound)
        except (TypeError, ValueError):
            raise GameError(f"x0_bound must be a number > 0, got {self.x0_bound!r}") from None
        if not (np.isfinite(bound) and bound > 0.0):
            raise GameError(f"x0_bound must be a finite number > 0, got {self.x0_bound!r}")
        object.__setattr__(self, "x0_bound", bound)
        object.__setattr__(self, "temperature", check_temperature(self.temperature))

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe settings (the sweep's configuration fingerprint).

        Returns
        -------
        dict
            The fields by name, ``taus`` as a list.
        """
        d = asdict(self)
        d["taus"] = list(self.taus)
        return d


Dynamics = Callable[[float], tuple[FloatArray, FloatArray, FloatArray]]


@dataclass(frozen=True, eq=False)
class StudyProblem:
    r"""The game a study plays: what the kernels need of a problem definition.

    A run with reference decay :math:`\sigma` plays the LQ game
    ``LQGame(*dynamics(sigma), leader, models[truth], T)``.  Passing this in
    (instead of the kernel importing ``stackopt.problems``) keeps the data
    flow one way: problems -> library.  Every field is picklable (``dynamics``
    is a module-level function, pickled by reference), so it travels to
    worker processes and dask workers with the chunk.

    Parameters
    ----------
    name : str
        The problem's name (problem.json ``"problem"``).
    dynamics : callable
        ``dynamics(sigma) -> (A, B_leader, B_follower)`` for :math:`\sigma \in (0, 1]`;
        the input matrices must not depend on :math:`\sigma` (the kernel takes
        them from ``dynamics(1.0)``).
    leader : QuadraticCost
        The leader's cost :math:`(Q^L, R^L)`.
    models : mapping of str to QuadraticCost
        The follower models, keys exactly ``TRUTHS`` in that order (the MMAE's
        tie-break order).
    dynamics_info : mapping
        JSON-safe description of the dynamics for problem.json (placed before
        the input matrices), e.g. the state names and the block structure of A.
    leader_blocks, model_blocks : mapping
        The named blocks of the leader's and each model's :math:`Q` (problem.json).

    Raises
    ------
    GameError
        If ``models`` is not keyed by ``TRUTHS`` in order.
    """

    name: str
    dynamics: Dynamics
    leader: QuadraticCost
    models: Mapping[str, QuadraticCost]
    dynamics_info: Mapping[str, Any] = field(default_factory=dict)
    leader_blocks: Mapping[str, FloatArray] = field(default_factory=dict)
    model_blocks: Mapping[str, Mapping[str, FloatArray]] = field(default_factory=dict)

    #: Both information structures (the closed form solves either).
    infos: ClassVar[tuple[str, ...]] = INFOS
    #: The run's scalar random parameter, a column of runs.csv.
    parameter: ClassVar[str | None] = "sigma"
    #: The paper's run count, horizon and re-planning periods (Sec. V-A).
    default_runs: ClassVar[int] = 1000
    default_horizon: ClassVar[int] = 20
    default_taus: ClassVar[tuple[int, ...]] = TAUS

    def __post_init__(self) -> None:
        if tuple(self.models) != TRUTHS:
            raise GameError(f"models must be keyed by {', '.join(TRUTHS)} in that order, got "
                            f"{', '.join(map(str, self.models))}")
        require_plain(self.leader, "leader", "the Monte Carlo study")
        for key, model in self.models.items():
            require_plain(model, f"models[{key!r}]", "the Monte Carlo study")

    def config(self, runs: int | None = None, seed: int = 0, horizon: int | None = None,
               taus: Sequence[int] | None = None) -> StudyConfig:
        """The study settings, the paper's where an argument is None.

        Parameters
        ----------
        runs, seed, horizon, taus
            As for :class:`StudyConfig`.  Without ``taus``: the paper's periods
            for T = 20, and for another horizon T those of them below T and T.

        Returns
        -------
        StudyConfig
        """
        return study_config(self, runs, seed, horizon, taus)

    def kernel(self) -> Callable[[StudyConfig, Sequence[int], Any], ChunkResult]:
        """The chunk kernel: :func:`compute_chunk`, looked up when called (it can be patched)."""
        return compute_chunk

    def code_modules(self) -> list[str]:
        """The modules whose source determines the numbers (the sweep's code fingerprint).

        The kernel, the estimator, the LQ closed form and the module of ``dynamics``.
        """
        return [*CODE_MODULES, self.dynamics.__module__]

    def describe(self, config: StudyConfig) -> dict[str, Any]:
        """problem.json: :func:`problem_description`."""
        return problem_description(config, self)

    def game(self, sigma: float, truth: str, horizon: int) -> LQGame:
        """The game of one run.

        Parameters
        ----------
        sigma : float
            The run's reference decay.
        truth : str
            The TRUE follower model, one of ``TRUTHS``.
        horizon : int
            T.

        Returns
        -------
        LQGame
        """
        A, BL, BF = self.dynamics(sigma)
        return LQGame(A, BL, BF, self.leader, self.models[truth], horizon)


def study_config(problem: Any, runs: int | None, seed: int, horizon: int | None,
                 taus: Sequence[int] | None) -> StudyConfig:
    """A study's settings: the arguments given, ``problem``'s defaults for those that are None.

    Parameters
    ----------
    problem : StudyProblem or GeneralStudyProblem
        Its ``default_runs``, ``default_horizon`` and ``default_taus``.
    runs, seed, horizon, taus
        As for :class:`StudyConfig`.  Without ``taus``: the default periods at
        the default horizon; at another horizon T, those of them below T and T.

    Returns
    -------
    StudyConfig
    """
    T = problem.default_horizon if horizon is None else horizon
    if taus is None:
        taus = problem.default_taus if T == problem.default_horizon else \
            sorted({t for t in problem.default_taus if t < T} | {T})
    return StudyConfig(runs=problem.default_runs if runs is None else runs, seed=seed,
                       horizon=T, taus=tuple(taus))


def sample_run(config: StudyConfig, run: int) -> tuple[float, FloatArray]:
    """Draw ``(sigma, x0)``: sigma ~ U(0, 1], x0 ~ U[-b, b]^8 from ``default_rng([seed, run])``.

    ``1 - U[0, 1)`` gives the half-open interval (0, 1] of the paper.

    Parameters
    ----------
    config : StudyConfig
    run : int
        Run index >= 0.

    Returns
    -------
    sigma : float
    x0 : ndarray, shape (8,)
    """
    run = check_bounded_int(run, "run", 0)
    rng = np.random.default_rng([config.seed, run])
    sigma = 1.0 - float(rng.random())
    x0 = rng.uniform(-config.x0_bound, config.x0_bound, STATE_DIM)
    return sigma, x0


@dataclass
class ChunkResult:
    """The leader's costs of a set of runs.

    Attributes
    ----------
    run : ndarray of int, shape (R,)
    sigma : ndarray, shape (R,)
        NaN for a general game (:mod:`stackopt.study`: no scalar parameter is drawn).
    x0 : ndarray, shape (R, n)
    leader_cost : ndarray, shape (R, len(infos), len(config.taus), len(TRUTHS), len(POLICIES))
        ``infos`` the problem's (both for the LQ study).
    """

    run: NDArray[np.int_]
    sigma: FloatArray
    x0: FloatArray
    leader_cost: FloatArray


def check_runs(config: StudyConfig, runs: Sequence[int]) -> NDArray[np.int_]:
    arr = [check_bounded_int(r, "run", 0) for r in runs]
    if not arr:
        raise GameError("runs must hold at least one run index")
    bad = [r for r in arr if r >= config.runs]
    if bad:
        raise GameError(f"run {bad[0]} is outside 0..{config.runs - 1} (config.runs = "
                        f"{config.runs})")
    return np.array(arr, dtype=np.int64)


def _samples(config: StudyConfig, runs: NDArray[np.int_]) -> tuple[FloatArray, FloatArray]:
    pairs = [sample_run(config, int(r)) for r in runs]
    return np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])


def compute_chunk_naive(config: StudyConfig, runs: Sequence[int],
                        problem: StudyProblem) -> ChunkResult:
    """The straightforward path: one :func:`~stackopt.simulate_periodic` per cell.

    Every re-plan is solved from scratch through :func:`stackopt.solve` (OL with
    ``method="batch"``, the paper's formula); the adaptive policy is a fresh
    :class:`~stackopt.estimation.MMAE` per cell.  Slow (minutes for the full
    sweep); it is the reference the fast kernel is checked against.

    Parameters
    ----------
    config : StudyConfig
    runs : sequence of int
        Run indices in ``0..config.runs - 1``.
    problem : StudyProblem
        The game played.

    Returns
    -------
    ChunkResult
        The runs in the order given.
    """
    from .simulate import simulate_periodic

    idx = check_runs(config, runs)
    sigma, x0 = _samples(config, idx)
    models = problem.models
    out = np.empty((idx.size, len(INFOS), len(config.taus), len(TRUTHS), len(POLICIES)))
    for r in range(idx.size):
        for c, truth in enumerate(TRUTHS):
            game = problem.game(sigma[r], truth, config.horizon)
            for i, info in enumerate(INFOS):
                for k, tau in enumerate(config.taus):
                    for p, name in enumerate(POLICIES):
                        policy: Any = (MMAE(models, config.temperature) if name == "Ad"
                                       else models[name])
                        res = simulate_periodic(game, x0[r], info, tau, policy, method="batch")
                        out[r, i, k, c, p] = res.leader_cost
    return ChunkResult(run=idx, sigma=sigma, x0=x0, leader_cost=out)


# --------------------------------------------------------------------------
# The fast kernel (its batched pieces: stackopt.batched)
# --------------------------------------------------------------------------

def compute_chunk(config: StudyConfig, runs: Sequence[int], problem: StudyProblem) -> ChunkResult:
    r"""The fast kernel: the same numbers as :func:`compute_chunk_naive`, batched over runs.

    The maps depend only on (sigma, model, time) and are linear in the
    state (:func:`stackopt.batched.build_maps`): one backward sweep per run gives
    every remaining horizon, because every re-plan ends at the same T.  Then

    * OL, fixed belief: one forward pass per (belief, truth) for all taus
      at once, the plan generator :math:`z` restarting at each update;
    * FB, fixed belief: one rollout per (belief, truth), shared by every tau
      (time-consistent, no re-solves);
    * Ad (both infos): the only state-dependent branch; the MMAE runs
      vectorized over (run, truth, tau), picking the maps of its argmax.

    Within a run, the trajectories of all (truth, tau) pairs are the columns
    of one small matrix, so a single stacked matmul per run advances them;
    the column layout is fixed by the configuration, never by the chunk.
    Runs are processed in internal blocks of ``_BLOCK`` (cache locality).

    Parameters
    ----------
    config : StudyConfig
    runs : sequence of int
        Run indices in ``0..config.runs - 1``, any order.
    problem : StudyProblem
        The game played (e.g. ``stackopt.problems.collision_avoidance.study_problem()``).

    Returns
    -------
    ChunkResult
        The runs in the order given; ``leader_cost[r, info, tau, truth, policy]``.

    Raises
    ------
    GameError
        For a run index outside ``0..config.runs - 1``.
    StackoptError
        If a map overflows or turns NaN (an ill-conditioned game; not seen for
        :math:`\sigma \in (0, 1]`), instead of returning silent numbers.

    Every operation acts per run (stacked matmul / solve on C-contiguous
    stacks, elementwise ops, gathers), so a run's numbers do not depend on
    which other runs share its chunk.
    """
    idx = check_runs(config, runs)
    sigma, x0 = _samples(config, idx)
    T = config.horizon
    A = np.array([problem.dynamics(s)[0] for s in sigma])
    _, BL, BF = problem.dynamics(1.0)
    leader = problem.leader
    models = [problem.models[name] for name in TRUTHS]
    masks = batched.replan_masks(config.taus, T)
    NT = len(config.taus)
    temp = config.temperature
    ol_fixed = np.empty((idx.size, len(TRUTHS), len(TRUTHS), NT))
    ol_ad = np.empty((idx.size, len(TRUTHS), NT))
    fb_fixed = np.empty((idx.size, len(TRUTHS), len(TRUTHS)))
    fb_ad = np.empty((idx.size, len(TRUTHS), NT))
    # Blocks of runs keep the working set in cache (about 2x faster than one
    # big block); the results do not depend on the blocking (per-run kernels).
    # Overflow or NaN would mean an ill-conditioned map (never seen for sigma in (0, 1]):
    # fail loudly rather than return silent numbers.  Underflow is harmless (the
    # MMAE's exp of very negative log-probabilities) and stays quiet.
    try:
        with np.errstate(over="raise", invalid="raise", divide="raise", under="ignore"):
            for lo in range(0, idx.size, _BLOCK):
                blk = slice(lo, lo + _BLOCK)
                maps = batched.build_maps(A[blk], BL, BF, leader, models, T)
                ol_fixed[blk] = batched.ol_fixed(maps, x0[blk], BL, BF, leader, masks)
                ol_ad[blk] = batched.ol_adaptive(maps, x0[blk], BL, BF, leader, masks, temp)
                fb_fixed[blk] = batched.fb_fixed(maps, x0[blk], BL, BF, leader)
                fb_ad[blk] = batched.fb_adaptive(maps, x0[blk], BL, BF, leader, masks, temp)
    except FloatingPointError as exc:
        raise StackoptError(f"the fast kernel hit a floating-point fault ({exc}) in runs "
                            f"{idx.tolist()[:5]}...; compute_chunk_naive handles "
                            "ill-conditioned cases") from None
    out = np.empty((idx.size, len(INFOS), NT, len(TRUTHS), len(POLICIES)))
    out[:, 0, :, :, :3] = np.transpose(ol_fixed, (0, 3, 2, 1))
    out[:, 0, :, :, 3] = np.transpose(ol_ad, (0, 2, 1))
    out[:, 1, :, :, :3] = np.transpose(fb_fixed, (0, 2, 1))[:, None]
    out[:, 1, :, :, 3] = np.transpose(fb_ad, (0, 2, 1))
    return ChunkResult(run=idx, sigma=sigma, x0=x0, leader_cost=out)


def _matrix(a: FloatArray) -> list[list[float]]:
    out: list[list[float]] = np.asarray(a, dtype=float).tolist()
    return out


def _json(value: Any) -> Any:
    """Arrays (also inside mappings) as nested lists, the rest unchanged."""
    if isinstance(value, Mapping):
        return {k: _json(v) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        return _matrix(value)
    return value


def problem_description(config: StudyConfig, problem: StudyProblem) -> dict[str, Any]:
    """JSON-safe: the dynamics blocks, every cost matrix by name, the estimator settings.

    Parameters
    ----------
    config : StudyConfig
    problem : StudyProblem

    Returns
    -------
    dict
        The content of problem.json (its SHA-256 is the sweep's problem fingerprint).
    """
    leader = problem.leader
    models = problem.models
    _, BL, BF = problem.dynamics(1.0)
    return {
        "problem": problem.name,
        "study": config.to_dict(),
        "infos": list(INFOS), "truths": list(TRUTHS), "policies": list(POLICIES),
        "dynamics": {
            **_json(problem.dynamics_info),
            "B_leader": _matrix(BL), "B_follower": _matrix(BF),
            "x0": f"U[-{config.x0_bound:g}, {config.x0_bound:g}]^8 per run",
            "horizon": config.horizon,
        },
        "leader": {"Q": _matrix(leader.Q), "R": _matrix(leader.R),
                   "Q_terminal": _matrix(leader.Q_terminal),
                   "blocks": _json(problem.leader_blocks)},
        "followers": {name: {"Q": _matrix(m.Q), "R": _matrix(m.R),
                             "Q_terminal": _matrix(m.Q_terminal),
                             "blocks": _json(problem.model_blocks.get(name, {}))}
                      for name, m in models.items()},
        "estimator": MMAE(models, config.temperature).settings(),
        "replanning": "updates at t = 0, tau, 2 tau, ... < T; the follower plays its TRUE "
                      "best response to the announced remainder",
    }


__all__ = ["INFOS", "POLICIES", "TAUS", "TRUTHS", "ChunkResult", "StudyConfig", "StudyProblem",
           "compute_chunk", "compute_chunk_naive", "problem_description", "sample_run"]
