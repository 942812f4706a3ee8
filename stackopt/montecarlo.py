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

* :func:`compute_chunk_naive`: :func:`stackopt.simulate.simulate_periodic`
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
from typing import Any, ClassVar, NamedTuple

import numpy as np
from numpy.typing import NDArray

from .estimation import (
    DEFAULT_TEMPERATURE,
    MMAE,
    bayes_update,
    check_temperature,
)
from .exceptions import GameError, StackoptError
from .games.lqgame import LQGame
from .games.quadratic import QuadraticCost, require_plain
from .lq.fse import follower_feedback_sweep, fse_sweep
from .lq.ops import Weights, control_input
from .lq.response import follower_feedforward, follower_riccati
from .lq.tpbvp import olse_sweep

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
CODE_MODULES = ("stackopt.montecarlo", "stackopt.estimation", "stackopt.lq.ops",
                "stackopt.lq.tpbvp", "stackopt.lq.response", "stackopt.lq.fse")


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
    """The straightforward path: one :func:`~stackopt.simulate.simulate_periodic` per cell.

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
# The fast kernel
# --------------------------------------------------------------------------
# Bit-reproducibility: every operation below is elementwise, a gather, or a
# np.matmul / np.linalg.solve on stacks whose last two axes hold ONE run's
# matrices (columns: that run's (truth, tau) trajectories), so each run's
# numbers come out of the same per-item kernel calls whatever the chunk
# holds.  Sums over rows and models run one term at a time in a fixed order
# (_colsum, estimation.log_normalize), never through a shape-dependent reduction.

@dataclass
class _Maps:
    """Per-run maps indexed by time t (the re-plans all end at T: time-to-go T - t)."""

    A: FloatArray        # (R, n, n)
    F: FloatArray        # (T, R, B, d, d)   OLSE forward map under belief b
    ell: FloatArray      # (T, R, B, mL, d)  u^L = ell z (OL plan generator)
    K: FloatArray        # (T, R, M, mF, n)  follower model m's OL feedback part
    kappa: FloatArray    # (T, R, B, M, mF, d)  model m's affine part vs belief b's plan
    KL: FloatArray       # (T, R, B, mL, n)  FSE leader gains under belief b
    KF: FloatArray       # (T, R, B, M, mF, n)  model m's FB response to b's gains


def _build_maps(A: FloatArray, BL: FloatArray, BF: FloatArray, leader: QuadraticCost,
                models: Sequence[QuadraticCost], T: int) -> _Maps:
    r"""Every map of the study for a stack of dynamics ``A`` (R, n, n), by :mod:`stackopt.lq`.

    Batch axes (run, belief b, model m).  OL: the OLSE sweep under each belief
    (:func:`~stackopt.lq.tpbvp.olse_sweep`); a plan announced at :math:`s` from
    :math:`z_s = [x_s; 0]` is generated by :math:`z_{t+1} = F_t z_t`,
    :math:`u^L_t = \ell_t z_t` (the sweep's plan generator).
    Every remaining horizon is a tail of the full one, since every re-plan
    ends at T.  A follower model's OL best response to that plan is
    :math:`u^F_t = -K_t x_t - \kappa_t z_t`: its Riccati feedback part
    (:func:`~stackopt.lq.response.follower_riccati`) plus the affine part of the
    drive, linear in :math:`z` (:func:`~stackopt.lq.response.follower_feedforward`
    with the plan's generator).  FB: the FSE gains under each belief
    (:func:`~stackopt.lq.fse.fse_sweep`) and every model's FB best response to
    them (:func:`~stackopt.lq.fse.follower_feedback_sweep`).
    """
    models_w = Weights(np.array([m.Q for m in models]), np.array([m.R for m in models]),
                       np.array([m.Q_terminal for m in models]))
    A_rb = A[:, None]                                   # (R, 1, n, n): per run, every belief
    sweep = olse_sweep(A_rb, BL, BF, leader, models_w, T, generator=True, history=False)
    ell = sweep.ell                                     # (T, R, B, mL, d)
    assert ell is not None
    ric = follower_riccati(A[:, None, None], BF, models_w, T)          # batch (R, 1, M)
    kappa, _ = follower_feedforward(ric, BL, BF, ell[:, :, :, None],
                                    generator=sweep.F[:, :, :, None])  # batch (R, B, M)
    fse = fse_sweep(A_rb, BL, BF, leader, models_w, T, history=False)  # batch (R, B)
    KF, _ = follower_feedback_sweep(A[:, None, None], BL, BF, fse.K_leader[:, :, :, None],
                                    models_w, history=False)           # batch (R, B, M)
    return _Maps(A=A, F=sweep.F, ell=ell, K=ric.K[:, :, 0], kappa=kappa, KL=fse.K_leader,
                 KF=KF)


def _replan_masks(taus: Sequence[int], T: int) -> NDArray[np.bool_]:
    """``mask[t, k]``: t is an update time (0, tau, 2 tau, ...) of ``taus[k]``."""
    return np.array([[t % tau == 0 for tau in taus] for t in range(T)])


# The forward passes keep one run's trajectories as the COLUMNS of a matrix
# (columns = (truth, tau) pairs or truths), so one small matmul per run
# advances all of them.  The column count is fixed by the configuration, not
# by the chunk, so the per-run kernel calls are the same in every chunk.

def _colsum(a: FloatArray) -> FloatArray:
    """Sum over axis -2, row by row in a fixed order (no shape-dependent reduction)."""
    total = a[..., 0, :]
    for i in range(1, a.shape[-2]):
        total = total + a[..., i, :]
    return total


def _stage_cost(leader: Any, x: FloatArray, uL: FloatArray) -> FloatArray:
    r"""Column-wise :math:`x^\top Q^L x + u^{L\top} R^L u^L`, x (..., n, k), uL (..., mL, k)."""
    return _colsum(x * np.matmul(leader.Q, x)) + _colsum(uL * control_input(leader.R, uL))


def _terminal_cost(leader: Any, x: FloatArray) -> FloatArray:
    return _colsum(x * np.matmul(leader.Q_terminal, x))


class _Layout(NamedTuple):
    """The sizes of a forward pass and its column layout (truth-major (truth, tau) pairs)."""

    T: int                   # horizon
    R: int                   # runs in the block
    nb: int                  # beliefs = models = truths
    NT: int                  # taus
    n: int                   # state dimension
    mF: int                  # follower inputs
    c_col: NDArray[np.int_]  # truth index of each column
    k_col: NDArray[np.int_]  # tau index of each column
    cols: NDArray[np.int_]   # position of each column


def _layout(maps: _Maps, masks: NDArray[np.bool_]) -> _Layout:
    """The layout shared by the forward passes (the OL and FB maps have the same leading axes)."""
    T, R, nb = maps.F.shape[:3]
    NT = masks.shape[1]
    return _Layout(T=T, R=R, nb=nb, NT=NT, n=maps.A.shape[1], mF=maps.K.shape[-2],
                   c_col=np.repeat(np.arange(nb), NT), k_col=np.tile(np.arange(NT), nb),
                   cols=np.arange(nb * NT))


def _pick(stack: FloatArray, index: NDArray[np.int_], axis: int) -> FloatArray:
    """``stack`` indexed per (run, column) along ``axis`` (index has the run and column axes)."""
    return np.ascontiguousarray(np.take_along_axis(stack, index, axis=axis))


def _ol_fixed(maps: _Maps, x0: FloatArray, BL: FloatArray, BF: FloatArray, leader: Any,
              masks: NDArray[np.bool_]) -> FloatArray:
    r"""OL, fixed belief b, every truth c and tau at once: leader costs (R, B, C, NT).

    State :math:`(x_t, z_t)`; at an update :math:`z_t \leftarrow [x_t; 0]` (the
    new plan starts from the current state with :math:`\mu = 0`); in between
    :math:`u^L_t = \ell_{b,t} z_t`, :math:`u^F_t = -K_{c,t} x_t - \kappa_{bc,t} z_t`,
    :math:`z_{t+1} = F_{b,t} z_t`.
    """
    T, R, nb, NT, n, mF, c_col, k_col, cols = _layout(maps, masks)
    A = maps.A[:, None]
    x = np.ascontiguousarray(np.broadcast_to(x0[:, None, :, None], (R, nb, n, cols.size)))
    z = np.zeros((R, nb, 2 * n, cols.size))
    cost = np.zeros((R, nb, cols.size))
    for t in range(T):
        z = np.where(masks[t][k_col], np.concatenate([x, np.zeros_like(x)], axis=-2), z)
        uL = np.matmul(maps.ell[t], z)                                    # (R, B, mL, k)
        Kx = np.matmul(maps.K[t].reshape(R, 1, nb * mF, n), x)            # rows (c', f)
        kz = np.matmul(maps.kappa[t].reshape(R, nb, nb * mF, 2 * n), z)
        rows = (c_col[:, None] * mF + np.arange(mF)[None, :]).T          # (mF, k)
        uF = -(Kx[..., rows, cols] + kz[..., rows, cols])                 # (R, B, mF, k)
        cost = cost + _stage_cost(leader, x, uL)
        x = np.matmul(A, x) + control_input(BL, uL) + control_input(BF, uF)
        z = np.matmul(maps.F[t], z)
    cost = cost + _terminal_cost(leader, x)
    return cost.reshape(R, nb, nb, NT)


def _adaptive_start(x0: FloatArray, lay: _Layout
                    ) -> tuple[FloatArray, FloatArray, NDArray[np.int64], FloatArray]:
    """Initial (x, log-probabilities, belief index, cost) of the MMAE branch, per column.

    Every column starts at its run's x0 with the uniform prior, whose argmax
    ties; ``np.argmax`` takes the first model (the documented tie-break).
    """
    R, n = x0.shape
    ncol = lay.cols.size
    x = np.ascontiguousarray(np.broadcast_to(x0[:, :, None], (R, n, ncol)))
    log_p = np.full((R, ncol, lay.nb), np.log(1.0 / lay.nb))
    belief: NDArray[np.int64] = np.zeros((R, ncol), dtype=np.int64)
    return x, log_p, belief, np.zeros((R, ncol))


def _pick_pairs(stack: FloatArray, belief: NDArray[np.int64], nb: int) -> FloatArray:
    """Rows ``(belief b, model m)`` of ``stack`` (R, B * M, ..., k), every m, b per column."""
    model_rows = np.arange(nb)[None, :, None]
    return _pick(stack, (belief[:, None, :] * nb + model_rows)[..., None, :], axis=1)


def _mmae_step(log_p: FloatArray, x_next: FloatArray, pred: FloatArray,
               temperature: float) -> FloatArray:
    """Bayes update from each model's residual ``x_next - pred[:, m]`` (R, M, n, k)."""
    e = x_next[:, None] - pred
    norms = np.sqrt(_colsum(e * e))                                     # (R, M, k)
    return bayes_update(log_p, np.ascontiguousarray(np.swapaxes(norms, 1, 2)), temperature)


def _ol_adaptive(maps: _Maps, x0: FloatArray, BL: FloatArray, BF: FloatArray, leader: Any,
                 masks: NDArray[np.bool_], temperature: float) -> FloatArray:
    r"""OL, MMAE policy, every truth c and tau: leader costs (R, C, NT).

    Besides :math:`(x_t, z_t)` it carries each model's own predicted trajectory
    :math:`\tilde x^m_t` since the last update (model m's OL best response is
    a control sequence computed along it); the one-step prediction is
    :math:`\hat x_{t+1}(m) = A x_t + B^L u^L_t - B^F (K_{m,t} \tilde x^m_t
    + \kappa_{bm,t} z_t)`.  The products are taken for every belief and
    the current one is picked per column (beliefs differ between columns).
    """
    lay = _layout(maps, masks)
    T, R, nb, NT, n, mF, c_col, k_col, cols = lay
    A = maps.A[:, None]
    x, log_p, belief, cost = _adaptive_start(x0, lay)
    xm = np.ascontiguousarray(np.broadcast_to(x[:, None], (R, nb, n, cols.size)))
    z = np.zeros((R, 2 * n, cols.size))
    for t in range(T):
        reset = masks[t][k_col]
        belief = np.where(reset, np.argmax(log_p, axis=-1), belief)
        z = np.where(reset, np.concatenate([x, np.zeros_like(x)], axis=-2), z)
        xm = np.where(reset, x[:, None], xm)
        b_idx = belief[:, None, None, :]
        uL = _pick(np.matmul(maps.ell[t], z[:, None]), b_idx, axis=1)[:, 0]   # (R, mL, k)
        kz = np.matmul(maps.kappa[t].reshape(R, nb * nb, mF, 2 * n), z[:, None])
        kz_m = _pick_pairs(kz, belief, nb)
        Kxm = np.matmul(maps.K[t], xm)                                  # (R, M, mF, k)
        u_model = -(Kxm + kz_m)                                         # (R, M, mF, k)
        Kx = np.matmul(maps.K[t], x[:, None])                           # (R, M, mF, k)
        uF = -(Kx[:, c_col, :, cols] + kz_m[:, c_col, :, cols])         # (k, R, mF)
        uF = np.ascontiguousarray(np.moveaxis(uF, 0, -1))               # (R, mF, k)
        cost = cost + _stage_cost(leader, x, uL)
        drive = np.matmul(A[:, 0], x) + control_input(BL, uL)
        x_next = drive + control_input(BF, uF)
        pred = drive[:, None] + control_input(BF, u_model)                        # (R, M, n, k)
        xm = np.matmul(A, xm) + control_input(BL, uL)[:, None] + control_input(BF, u_model)
        log_p = _mmae_step(log_p, x_next, pred, temperature)
        z = _pick(np.matmul(maps.F[t], z[:, None]), b_idx, axis=1)[:, 0]
        x = x_next
    cost = cost + _terminal_cost(leader, x)
    return cost.reshape(R, nb, NT)


def _fb_fixed(maps: _Maps, x0: FloatArray, BL: FloatArray, BF: FloatArray,
              leader: Any) -> FloatArray:
    r"""FB, fixed belief b, every truth c: leader costs (R, B, C), the same for every tau.

    FB under a fixed belief is time-consistent (NOTES.md): a re-solve at any
    update reproduces the remaining gains, and the true follower's response
    at t depends only on the gains announced for t..T-1, so one rollout of
    :math:`x_{t+1} = (I - B^F K^F_{bc,t})(A - B^L K^L_{b,t}) x_t` serves every tau.
    """
    T, R, nb = maps.KL.shape[:3]
    n = maps.A.shape[1]
    mF = maps.KF.shape[-2]
    cols = np.arange(nb)
    rows = (cols[:, None] * mF + np.arange(mF)[None, :]).T              # (mF, C)
    A = maps.A[:, None]
    x = np.ascontiguousarray(np.broadcast_to(x0[:, None, :, None], (R, nb, n, nb)))
    cost = np.zeros((R, nb, nb))
    for t in range(T):
        uL = -np.matmul(maps.KL[t], x)                                  # (R, B, mL, C)
        pre = np.matmul(A, x) + control_input(BL, uL)
        KFp = np.matmul(maps.KF[t].reshape(R, nb, nb * mF, n), pre)     # rows (c', f)
        uF = -KFp[..., rows, cols]                                      # (R, B, mF, C)
        cost = cost + _stage_cost(leader, x, uL)
        x = pre + control_input(BF, uF)
    return cost + _terminal_cost(leader, x)


def _fb_adaptive(maps: _Maps, x0: FloatArray, BL: FloatArray, BF: FloatArray, leader: Any,
                 masks: NDArray[np.bool_], temperature: float) -> FloatArray:
    r"""FB, MMAE policy, every truth c and tau: leader costs (R, C, NT).

    At an update the belief becomes the argmax; until the next one the
    leader plays :math:`K^L_b` and model m's prediction is
    :math:`\hat x_{t+1}(m) = (I - B^F K^F_{bm,t})(A x_t + B^L u^L_t)`.
    """
    lay = _layout(maps, masks)
    T, R, nb, NT, n, mF, c_col, k_col, cols = lay
    A = maps.A
    x, log_p, belief, cost = _adaptive_start(x0, lay)
    for t in range(T):
        belief = np.where(masks[t][k_col], np.argmax(log_p, axis=-1), belief)
        uL = -_pick(np.matmul(maps.KL[t], x[:, None]), belief[:, None, None, :], axis=1)[:, 0]
        cost = cost + _stage_cost(leader, x, uL)
        pre = np.matmul(A, x) + control_input(BL, uL)                             # (R, n, k)
        KFp = np.matmul(maps.KF[t].reshape(R, nb * nb, mF, n), pre[:, None])
        u_model = -_pick_pairs(KFp, belief, nb)
        pred = pre[:, None] + control_input(BF, u_model)                          # (R, M, n, k)
        x_next = np.ascontiguousarray(np.moveaxis(pred[:, c_col, :, cols], 0, -1))
        log_p = _mmae_step(log_p, x_next, pred, temperature)
        x = x_next
    cost = cost + _terminal_cost(leader, x)
    return cost.reshape(R, nb, NT)


def compute_chunk(config: StudyConfig, runs: Sequence[int], problem: StudyProblem) -> ChunkResult:
    r"""The fast kernel: the same numbers as :func:`compute_chunk_naive`, batched over runs.

    The maps depend only on (sigma, model, time) and are linear in the
    state (:func:`_build_maps`): one backward sweep per run gives every
    remaining horizon, because every re-plan ends at the same T.  Then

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
    masks = _replan_masks(config.taus, T)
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
                maps = _build_maps(A[blk], BL, BF, leader, models, T)
                ol_fixed[blk] = _ol_fixed(maps, x0[blk], BL, BF, leader, masks)
                ol_ad[blk] = _ol_adaptive(maps, x0[blk], BL, BF, leader, masks, temp)
                fb_fixed[blk] = _fb_fixed(maps, x0[blk], BL, BF, leader)
                fb_ad[blk] = _fb_adaptive(maps, x0[blk], BL, BF, leader, masks, temp)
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
