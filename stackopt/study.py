r"""The Sec. V study on any game: a :class:`~stackopt.study.GeneralStudyProblem` and its kernel.

The LQ study (:mod:`stackopt.montecarlo`) has a batched closed-form kernel.
A game with nonlinear dynamics or constraints has none: here every cell

.. math::

    (\text{run}, \text{info}, \tau, \text{truth}, \text{policy})

is one :func:`stackopt.simulate_periodic` (each re-plan through
:func:`stackopt.solve`, the backend chosen automatically, warm-started from
the previous plan's tail), with the same axes, policies (fixed beliefs T, I,
A and the MMAE ``Ad``), re-planning semantics and output layout
(:class:`~stackopt.montecarlo.ChunkResult`) as the LQ study, so that
:func:`stackopt.sweep.run_sweep` and ``stackopt reproduce --problem NAME``
run both.

Information structures: only those some installed backend accepts for the
problem's game (:attr:`GeneralStudyProblem.infos`, recorded in problem.json);
e.g. the unicycle game of ``stackopt.problems.collision_unicycle`` has
feedback (the ``ilq`` backend) and open loop (the ``casadi`` backend: the
believed follower replaced by its first-order conditions, a local
Stackelberg equilibrium with a second-order check).

Reproducibility: run ``r`` draws its initial state from
``np.random.default_rng([seed, r])`` through the problem's sampler, and its
cells depend on nothing else (no state is shared between runs but the
backends' caches of derivative functions, which do not change a number), so
a run's costs do not depend on the chunk that holds it.  Within a run, the
plays share the segment solves they have in common (the first update's of
every tau under a belief, and an MMAE's while it picks a fixed policy's
belief: :func:`stackopt.simulate_periodic`'s ``first_solves``), each a pure
function of its inputs, made once; an MMAE observes no step after its last
update (``observe_last=False``: no belief of the play depends on them, and a
cell's cost is all the kernel keeps).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .estimation import MMAE
from .exceptions import GameError, InaccurateSolutionWarning
from .games.quadratic import QuadraticCost
from .montecarlo import (
    INFOS,
    POLICIES,
    TRUTHS,
    ChunkResult,
    StudyConfig,
    check_bounded_int,
    check_runs,
    study_config,
)

FloatArray = NDArray[np.float64]

#: The library modules whose source determines a general study's numbers (besides the
#: problem's own module and the modules of the backends that solve it).
CODE_MODULES = ("stackopt.study", "stackopt.simulate", "stackopt.segments",
                "stackopt.periodic", "stackopt.estimation",
                "stackopt.pipeline.realize", "stackopt.lq.ops", "stackopt.lq.rollout",
                "stackopt.lq.response", "stackopt.lq.tpbvp", "stackopt.lq.olse",
                "stackopt.lq.fse", "stackopt.lq.affine",
                "stackopt.games.nonlinear", "stackopt.games.convex", "stackopt.games.lqgame")


def _quadratic(model: Any) -> QuadraticCost | None:
    """The quadratic cost of a model (a QuadraticCost or a quadratic PlayerModel), else None."""
    if isinstance(model, QuadraticCost):
        return model
    quadratic = getattr(model, "quadratic", None)
    return quadratic if isinstance(quadratic, QuadraticCost) else None


def _matrices(cost: QuadraticCost | None) -> dict[str, Any]:
    if cost is None:
        return {"quadratic": False}
    return {"Q": np.asarray(cost.Q).tolist(), "R": np.asarray(cost.R).tolist(),
            "Q_terminal": np.asarray(cost.Q_terminal).tolist()}


@dataclass(frozen=True, eq=False)
class GeneralStudyProblem:
    r"""A game the Sec. V study plays through :func:`stackopt.simulate_periodic`.

    Every field is picklable (module-level functions are pickled by
    reference), so the problem travels to worker processes and dask workers.

    Parameters
    ----------
    name : str
        The problem's name (problem.json ``"problem"``).
    game : callable
        ``game(truth, horizon)``: the game (an LQGame, ConvexGame or
        NonlinearGame) with the TRUE follower ``models[truth]``; a
        module-level function.
    models : mapping of str to QuadraticCost
        The follower intentions, keys exactly ``TRUTHS`` in that order (the
        MMAE's tie-break order); a general game's belief is the unconstrained
        follower model of the cost.
    sample : callable
        ``sample(rng) -> x0``: a run's initial state from its own
        ``numpy.random.Generator``; a module-level function.
    default_runs, default_horizon : int
        The run count and horizon of ``stackopt reproduce --problem NAME``
        without ``--runs`` / ``--horizon``.
    default_taus : tuple of int
        Its re-planning periods without ``--taus`` (each in 1..default_horizon).
    description : str
        One line for problem.json.
    options : mapping
        Passed to every :func:`stackopt.simulate_periodic` (backend options).
    info : mapping
        JSON-safe facts of the problem for problem.json (state names, units).
    only : tuple of str, optional
        The information structures the study runs (default: every one some
        installed backend accepts); a problem restricts it when a solver that
        accepts the game is not yet reliable enough on it for a study.

    Raises
    ------
    GameError
        If ``models`` is not keyed by ``TRUTHS`` in order, a model is not a
        QuadraticCost, a default is out of range, or no installed backend
        accepts the game under any information structure.
    """

    name: str
    game: Callable[[str, int], Any]
    models: Mapping[str, QuadraticCost]
    sample: Callable[[np.random.Generator], Any]
    default_runs: int
    default_horizon: int
    default_taus: tuple[int, ...]
    description: str = ""
    options: Mapping[str, Any] = field(default_factory=dict)
    info: Mapping[str, Any] = field(default_factory=dict)
    only: tuple[str, ...] | None = None
    #: The information structures some installed backend accepts (set at construction).
    infos: tuple[str, ...] = field(init=False, default=())
    #: The backend chosen for each of them.
    backends: tuple[str, ...] = field(init=False, default=())
    #: Name of a run's scalar random parameter in runs.csv (none: x0 is all that is drawn).
    parameter: str | None = field(init=False, default=None)

    def __post_init__(self) -> None:
        from .backends import available_backends, get_backend

        if tuple(self.models) != TRUTHS:
            raise GameError(f"models must be keyed by {', '.join(TRUTHS)} in that order, got "
                            f"{', '.join(map(str, self.models))}")
        for key, cost in self.models.items():
            if not isinstance(cost, QuadraticCost):
                raise GameError(f"models[{key!r}] must be a QuadraticCost, got "
                                f"{type(cost).__name__}")
        check_bounded_int(self.default_runs, "default_runs", 1)
        T = check_bounded_int(self.default_horizon, "default_horizon", 1)
        StudyConfig(runs=1, horizon=T, taus=tuple(self.default_taus))  # validates the taus
        probe = self.game(TRUTHS[0], T)
        infos, backends = [], []
        if self.only is not None and not set(self.only) <= set(INFOS):
            raise GameError(f"only must name information structures of {INFOS}, got "
                            f"{self.only!r}")
        for info in INFOS if self.only is None else tuple(self.only):
            able = [b for b in available_backends() if get_backend(b).accepts(probe, info)]
            if able:
                infos.append(info)
                backends.append(able[0])
        if not infos:
            raise GameError(f"problem {self.name!r}: no installed backend accepts its "
                            f"{type(probe).__name__} (installed: "
                            f"{', '.join(available_backends())})")
        object.__setattr__(self, "infos", tuple(infos))
        object.__setattr__(self, "backends", tuple(backends))

    # -- what the sweep needs of a study problem ---------------------------------------

    def config(self, runs: int | None = None, seed: int = 0, horizon: int | None = None,
               taus: Sequence[int] | None = None) -> StudyConfig:
        """The study settings, this problem's defaults where an argument is None.

        Parameters
        ----------
        runs, seed, horizon, taus
            As for :class:`~stackopt.montecarlo.StudyConfig`.  Without
            ``taus``: the default periods for the default horizon, and for
            another horizon T those of them below T and T itself.

        Returns
        -------
        StudyConfig
        """
        return study_config(self, runs, seed, horizon, taus)

    def kernel(self) -> Callable[[StudyConfig, Sequence[int], Any], ChunkResult]:
        """The chunk kernel of this problem: :func:`compute_chunk`."""
        return compute_chunk

    def code_modules(self) -> list[str]:
        """The modules whose source determines the numbers (the sweep's code fingerprint)."""
        from .backends import REGISTRY

        names = [*CODE_MODULES, *(REGISTRY[b].module for b in self.backends),
                 self.game.__module__, self.sample.__module__]
        return list(dict.fromkeys(names))  # each once, in order

    def describe(self, config: StudyConfig) -> dict[str, Any]:
        """JSON-safe: the game, the players' costs, the solvers, the estimator settings.

        Parameters
        ----------
        config : StudyConfig

        Returns
        -------
        dict
            The content of problem.json (its SHA-256 is the sweep's problem fingerprint).
        """
        game = self.game(TRUTHS[0], config.horizon)
        where = f"{self.sample.__module__}.{self.sample.__qualname__}"
        return {
            "problem": self.name,
            "description": self.description,
            "study": config.to_dict(),
            "infos": list(self.infos), "truths": list(TRUTHS), "policies": list(POLICIES),
            "solvers": dict(zip(self.infos, self.backends)),
            "options": {k: repr(v) for k, v in self.options.items()},
            "game": {"type": type(game).__name__, "n": game.n, "m_leader": game.m_leader,
                     "m_follower": game.m_follower, "horizon": config.horizon,
                     "factory": f"{self.game.__module__}.{self.game.__qualname__}",
                     **dict(self.info)},
            "x0": f"{where}(default_rng([seed, run])) per run (x0_bound unused)",
            "leader": _matrices(_quadratic(game.leader)),
            "followers": {name: _matrices(m) for name, m in self.models.items()},
            "estimator": MMAE(self.models, config.temperature).settings(),
            "replanning": "updates at t = 0, tau, 2 tau, ... < T, each a solve warm-started "
                          "from the previous plan's tail; the follower plays its TRUE best "
                          "response to the announced remainder",
        }

    def sample_run(self, config: StudyConfig, run: int) -> FloatArray:
        """Run ``run``'s initial state, from ``default_rng([config.seed, run])``.

        Parameters
        ----------
        config : StudyConfig
        run : int

        Returns
        -------
        ndarray, shape (n,)
        """
        rng = np.random.default_rng([config.seed, check_bounded_int(run, "run", 0)])
        return np.asarray(self.sample(rng), dtype=float).reshape(-1)


def compute_chunk(config: StudyConfig, runs: Sequence[int],
                  problem: GeneralStudyProblem) -> ChunkResult:
    r"""Every cell of ``runs``: one :func:`stackopt.simulate_periodic` each.

    Parameters
    ----------
    config : StudyConfig
    runs : sequence of int
        Run indices in ``0..config.runs - 1``.
    problem : GeneralStudyProblem

    Returns
    -------
    ChunkResult
        ``sigma`` is NaN (no scalar parameter is drawn); ``leader_cost[r, i, k,
        c, p]`` over ``problem.infos`` (not every info of the LQ study).  A
        cell whose simulation does not end ok (a segment solve failed: the
        iterated-LQ solver can stall on a nonlinear game) is NaN, never a
        number of a failed play; :func:`stackopt.cli.reproduce.write_outputs` leaves
        such runs out of the summary and says how many.
    """
    from .simulate import simulate_periodic

    idx = check_runs(config, runs)
    x0 = np.array([problem.sample_run(config, int(r)) for r in idx])
    # one game per truth for the whole chunk: the backends cache their derivative
    # functions per game object, and a game does not depend on the run
    games = {truth: problem.game(truth, config.horizon) for truth in TRUTHS}
    models = dict(problem.models)
    out = np.empty((idx.size, len(problem.infos), len(config.taus), len(TRUTHS),
                    len(POLICIES)))
    for r in range(idx.size):
        # the cells of a run that differ in tau alone start with the same solve, and
        # the MMAE's play is a fixed belief's while it picks that belief: each solve
        # made once (simulate_periodic's first_solves), kept for the run
        first: dict[Any, Any] = {}
        for c, truth in enumerate(TRUTHS):
            for i, info in enumerate(problem.infos):
                for k, tau in enumerate(config.taus):
                    for p, name in enumerate(POLICIES):
                        policy: Any = (MMAE(models, config.temperature) if name == "Ad"
                                       else models[name])
                        with warnings.catch_warnings():
                            # a failed cell is recorded as NaN and counted in the summary
                            warnings.simplefilter("ignore", InaccurateSolutionWarning)
                            res = simulate_periodic(games[truth], x0[r], info, tau, policy,
                                                    first_solves=first, observe_last=False,
                                                    **problem.options)
                        out[r, i, k, c, p] = res.leader_cost if res.status.ok else np.nan
    return ChunkResult(run=idx, sigma=np.full(idx.size, np.nan), x0=x0, leader_cost=out)


__all__ = ["CODE_MODULES", "GeneralStudyProblem", "compute_chunk"]
