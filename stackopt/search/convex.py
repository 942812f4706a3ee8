r"""The belief search of general games (ConvexGame, NonlinearGame, OL or FB) through a backend."""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..exceptions import GameError, StackoptError
from ..games.followers import require_single_follower
from ..games.quadratic import QuadraticCost
from ..lq.ops import OPEN_LOOP
from ..result import Status
from ..simulate import simulate_belief_update
from .certificate import CERTIFICATE_RTOL, certify
from .core import Progress, check_info_tau, family_start_points, multistart, on_bounds
from .families import FiniteFamily, ParametricFamily, import_casadi, make_family
from .results import Evaluation, SearchResult

FloatArray = NDArray[np.float64]

# --------------------------------------------------------------------------
# General games through a backend (exact gradients: open-loop convex games)
# --------------------------------------------------------------------------

def _belief_jacobian(family: ParametricFamily) -> Any:
    r"""CasADi :math:`\theta \mapsto \partial\beta/\partial\theta` (:math:`\beta`: belief data).

    :math:`\beta = (\mathrm{vec}\,Q, \mathrm{vec}\,R, \mathrm{vec}\,Q_T)`
    (column-major) of the SYMMETRIZED matrices, as :meth:`ParametricFamily.belief`
    builds them: the casadi backend's parameter vector of a quadratic belief.
    """
    ca = import_casadi()
    th = ca.SX.sym("theta", family.dim)
    mats = [0.5 * (M + M.T) for M in family.function(th)]
    beta = ca.vertcat(*[ca.vec(M) for M in mats])
    return ca.Function("dbeta_dtheta", [th], [ca.jacobian(beta, th)])


class ConvexObjective:
    r"""The realized cost of a convex game and its gradient in :math:`(\theta^1, \theta^2)`.

    The value and the exact gradient by implicit differentiation of the
    backend's NLP solutions
    (:class:`~stackopt.backends.casadi.sensitivity.RealizedCostSensitivity`), chained with
    :math:`\partial\beta/\partial\theta` of the family by CasADi AD.  Where no
    exact gradient exists (degenerate active set, singular KKT matrix) or the
    beliefs make the leader's problem an MPCC, the gradient is central finite
    differences of the realized cost, and the point is recorded and counted.
    """

    #: Central-difference step of the fallback (relative to ``max(1, |theta_i|)``): smooth-NLP
    #: values are accurate to ~1e-12 relative; MPCC values only to the Scholtes eps (1e-8).
    FD_STEP = 1e-6
    MPCC_FD_STEP = 1e-4

    def __init__(self, family: ParametricFamily, realized: Callable[[Any, Any], float],
                 sensitivity: Any, penalty: float) -> None:
        self.family, self.realized, self.sens = family, realized, sensitivity
        self.d = family.dim
        self.jac = _belief_jacobian(family)
        self.penalty = penalty
        self.evaluations: list[Evaluation] = []
        self.fallbacks = 0

    def _value(self, z: FloatArray) -> float:
        b1, b2 = self.family.belief(z[:self.d]), self.family.belief(z[self.d:])
        if self.sens.smooth:
            return float(self.sens.evaluate(b1, b2, gradient=False).cost)
        return self.realized(b1, b2)

    def _central(self, z: FloatArray) -> FloatArray:
        g = np.zeros(z.size)
        step = self.FD_STEP if self.sens.smooth else self.MPCC_FD_STEP
        for i in range(z.size):
            h = step * max(1.0, abs(float(z[i])))
            e = np.zeros(z.size)
            e[i] = h
            g[i] = (self._value(z + e) - self._value(z - e)) / (2 * h)
        return g

    def __call__(self, z: FloatArray) -> tuple[float, FloatArray]:
        """The objective and its gradient at ``z`` (the stacked belief parameters)."""
        d = self.d
        t1, t2 = z[:d].copy(), z[d:].copy()
        b1, b2 = self.family.belief(t1), self.family.belief(t2)
        grad: FloatArray | None = None
        if self.sens.smooth:
            out = self.sens.evaluate(b1, b2)
            cost, reason = float(out.cost), out.reason
            if out.grad_beta1 is not None and out.grad_beta2 is not None:
                grad = np.concatenate([np.asarray(self.jac(t1)).T @ out.grad_beta1,
                                       np.asarray(self.jac(t2)).T @ out.grad_beta2])
        else:
            cost, reason = self.realized(b1, b2), "mpcc"
        if not np.isfinite(cost):
            self.evaluations.append(Evaluation(t1, t2, cost, "failed"))
            return self.penalty, np.zeros_like(z)
        label = "exact"
        if grad is None:
            key = reason.split(" ")[0]
            label = f"{key}/fd"
            self.fallbacks += 1
            # A failed solve at a probe point leaves that coordinate without a slope.
            grad = np.nan_to_num(self._central(z), nan=0.0, posinf=0.0, neginf=0.0)
        self.evaluations.append(Evaluation(t1, t2, cost, label))
        return cost, grad


def search_convex(game: Any, x0: ArrayLike, tau: int,
                  family: str | FiniteFamily | ParametricFamily = "diagonal", *,
                  info: str = OPEN_LOOP,
                  models: Mapping[str, Any] | Sequence[Any] | None = None, seed: int = 0,
                  n_starts: int = 3, maxiter: int = 30, gradient: str | None = None,
                  belief_model: Any = None, backend: str | None = None,
                  certificate_backend: str | None = None, rtol: float = CERTIFICATE_RTOL,
                  solver_options: dict[str, Any] | None = None,
                  progress: Progress | None = None) -> SearchResult:
    r"""The belief search for a general game (ConvexGame, NonlinearGame), through a backend.

    Every pair is evaluated as :func:`stackopt.simulate_belief_update` with
    ``backend`` plays it under ``info``: open loop (default the CasADi KKT
    backend) the leader plans against the belief's KKT system; feedback
    (default the ``ilq`` backend) the leader's policy is the iterated-LQ
    feedback equilibrium against the belief; the TRUE follower (with its
    constraints) responds.  A belief of a family is a follower
    :class:`~stackopt.PlayerModel`: ``belief_model`` (default the
    true follower: same constraints) with the family's quadratic cost
    (:meth:`PlayerModel.with_quadratic <stackopt.PlayerModel.with_quadratic>`), for every game kind
    and
    information structure.

    Parameters
    ----------
    game : ConvexGame or NonlinearGame
        With a quadratic true follower (``game.follower.quadratic``) for the
        continuous families (the family is built around it).  Open loop on a
        NonlinearGame needs a backend that solves it (else a GameError from
        :func:`stackopt.solve` names the backends).
    x0, tau, family, models, seed, n_starts
        As in :func:`search`; a finite family may hold
        :class:`~stackopt.PlayerModel` or QuadraticCost entries.
    info : {"open_loop", "feedback"}
        The information structure (default open loop).
    maxiter : int
        L-BFGS-B iterations per start.
    gradient : {"exact", "fd"}, optional
        Continuous families.  ``"exact"`` (the default for an open-loop
        ConvexGame, needs ``backend="casadi"``): implicit differentiation of
        the backend's NLP solutions (see Notes).  ``"fd"`` (alias
        ``"finite_difference"``; the default, and the only choice, for
        feedback information and for a NonlinearGame, whose solutions have
        no implicit derivative here): scipy's 2-point differences of the
        realized cost through :func:`stackopt.simulate_belief_update`.
    belief_model : PlayerModel, optional
        The follower model whose constraints the beliefs keep (default the
        true follower).  ``PlayerModel.from_quadratic(cost, "follower")`` gives
        unconstrained beliefs: then the leader's problem is a smooth NLP even
        when the true follower has input limits.
    backend : str, optional
        The evaluating backend; default ``"casadi"`` in open loop, ``"ilq"``
        in feedback.
    certificate_backend : str, optional
        The second path.  Open loop (default ``"qp"``): a cvxpy/Clarabel QP of
        the same play, independent of ``backend``.  Feedback: ``"lq"`` (the
        default when the game is exactly an LQ game and the beliefs carry no
        constraints: the closed-form FSE of
        :meth:`NonlinearGame.to_lq <stackopt.NonlinearGame.to_lq>`, no
        iteration in it), else ``"replay"`` (no second feedback solver exists
        for a general game): the reported play's controls re-rolled from
        ``x0`` through the game's own dynamics and the leader's cost
        recomputed on that trajectory (it checks the play and its costs, not
        that the policies are equilibria).  If the second path refuses the game (e.g.
        a belief with inequality constraints is an MPCC in the QP), the
        certificate does not pass and the status is ``optimal_inaccurate``.
    rtol : float
        Agreement demanded of the certificate.
    solver_options : dict, optional
        Passed to ``backend`` (IPOPT options for ``"casadi"``).

    Returns
    -------
    SearchResult
        No lower bound or FB checks (those are LQ results).  ``gradient`` and
        ``gradient_fallbacks`` say how the gradients were obtained.

    Notes
    -----
    The exact gradient (the casadi backend's ``realized_cost_sensitivity``,
    :mod:`stackopt.backends.casadi.sensitivity`): the realized cost is a
    chain of four NLP solutions (leader plan under :math:`b^1`, true follower
    response, leader plan under :math:`b^2` from :math:`x_\tau`, response);
    each is differentiated by the implicit-function theorem on its KKT system
    restricted to the active set, with every Jacobian from CasADi AD, and the
    chain is swept in reverse.  The derivative exists where the active sets
    are locally constant; at a point where a constraint sits at its bound
    with a zero multiplier (strict complementarity fails) it does not, and
    the search uses central differences there: the :class:`Evaluation` is
    labelled ``"degenerate/fd"`` and ``gradient_fallbacks`` counts it.
    Beliefs with follower inequalities make the leader's problem an MPCC
    (Scholtes homotopy): no exact gradient, every gradient is a counted
    fallback (``"mpcc/fd"``) and a warning says so.
    """
    require_single_follower(game, "search_convex")
    from ..backends import get_backend
    from ..games.convex import ConvexGame
    from ..games.nonlinear import NonlinearGame
    from ..games.player import PlayerModel

    if not isinstance(game, (ConvexGame, NonlinearGame)):
        raise GameError(f"game must be a ConvexGame or a NonlinearGame, got "
                        f"{type(game).__name__}; LQGame: use search")
    check_info_tau(game, info, tau)
    x0v = game.check_x0(x0)
    T = game.horizon
    differentiable = info == OPEN_LOOP and isinstance(game, ConvexGame)
    gradient = "fd" if gradient == "finite_difference" else gradient
    if gradient is None:
        gradient = "exact" if differentiable else "fd"
    if gradient not in ("exact", "fd"):
        raise GameError(f"gradient must be 'exact' or 'fd', got {gradient!r}")
    if gradient == "exact" and not differentiable:
        raise GameError(f"gradient='exact' differentiates the casadi backend's open-loop "
                        f"NLPs of a ConvexGame; a {type(game).__name__} with info={info!r} "
                        f"is searched with gradient='fd'")
    if backend is None:
        backend = "casadi" if info == OPEN_LOOP else "ilq"
    if isinstance(n_starts, bool) or not isinstance(n_starts, int) or n_starts < 1:
        raise GameError(f"n_starts must be an integer >= 1, got {n_starts!r}")
    if belief_model is not None and not isinstance(belief_model, PlayerModel):
        raise GameError(f"belief_model must be a PlayerModel, got {type(belief_model).__name__}")
    template = game.check_belief(belief_model, "belief_model")
    if template.role != "follower":
        raise GameError("belief_model needs role='follower' (build it with "
                        "PlayerModel.from_quadratic(cost, 'follower', ...))")

    def model(b: Any) -> Any:
        return template.with_quadratic(b) if isinstance(b, QuadraticCost) else b

    lq_game = _exact_lq(game)
    if certificate_backend is None:
        certificate_backend = "qp" if info == OPEN_LOOP else \
            "lq" if lq_game is not None and not template.has_constraints else "replay"

    base = game.follower.quadratic
    if isinstance(family, str):
        if family != "finite" and base is None:
            raise GameError("continuous families need a quadratic true follower "
                            "(game.follower.quadratic is None)")
        if family == "finite":
            if models is None:
                raise GameError("family 'finite' needs models")
            fam: FiniteFamily | ParametricFamily = _finite_of_models(models)
        else:
            fam = make_family(family, base)  # type: ignore[arg-type]
    else:
        fam = family
    if not isinstance(fam, (FiniteFamily, ParametricFamily)):
        raise GameError(f"family must be a name or a family object, got {type(fam).__name__}")
    exact = gradient == "exact" and isinstance(fam, ParametricFamily)
    if exact and backend != "casadi":
        raise GameError(f"gradient='exact' differentiates the casadi backend's NLPs; got "
                        f"backend={backend!r} (use gradient='fd' with other backends)")
    opts = {} if solver_options is None else {"solver_options": solver_options}

    def play(b1: Any, b2: Any, name: str = backend) -> Any:
        extra = opts if name == backend else {}
        with warnings.catch_warnings():
            # A failed solve is reported by its status (NaN cost), not by a warning per pair.
            warnings.simplefilter("ignore", RuntimeWarning)
            return simulate_belief_update(game, x0v, info, model(b1), model(b2), int(tau),
                                          backend=name, **extra)

    def realized(b1: Any, b2: Any, name: str = backend) -> float:
        sim = play(b1, b2, name)
        return float(sim.leader_cost) if sim.status.ok else float("nan")

    true_cost = realized(None, None)
    evals: list[Evaluation] = []
    at_bounds = 0
    fallbacks = 0
    starts: list[dict[str, Any]] = []
    if isinstance(fam, FiniteFamily):
        best_ij, best_cost = (0, 0), math.inf
        for i, bi in enumerate(fam.models):
            for j, bj in enumerate(fam.models):
                c = realized(bi, bj)
                evals.append(Evaluation(i, j, c))
                if c < best_cost:
                    best_ij, best_cost = (i, j), c
                if progress is not None:
                    progress(1)
        b1, b2 = fam.models[best_ij[0]], fam.models[best_ij[1]]
        theta1: Any = best_ij[0]
        theta2: Any = best_ij[1]
    else:
        d = fam.dim
        penalty = 1e6 * (1.0 + abs(true_cost))
        bounds = list(zip(np.tile(fam.lower, 2), np.tile(fam.upper, 2)))
        start_points = family_start_points(fam, 2, n_starts, seed)
        if exact:
            sens = get_backend(backend).realized_cost_sensitivity(  # type: ignore[attr-defined]
                game, x0v, int(tau), template, solver_options=solver_options)
            if not sens.smooth:
                warnings.warn("search_convex: the beliefs carry follower inequalities, so the "
                              "leader's problem is an MPCC and has no exact gradient; using "
                              "central finite differences at every point (counted in "
                              "gradient_fallbacks; belief_model=PlayerModel.from_quadratic("
                              "..., 'follower') gives smooth beliefs)", RuntimeWarning,
                              stacklevel=2)
            cobj = ConvexObjective(fam, realized, sens, penalty)
            best_z, best, starts = multistart(cobj, start_points, bounds, maxiter, progress,
                                               jac=True)
            evals, fallbacks = cobj.evaluations, cobj.fallbacks
        else:
            def objective(z: FloatArray) -> float:
                c = realized(fam.belief(z[:d]), fam.belief(z[d:]))
                evals.append(Evaluation(z[:d].copy(), z[d:].copy(), c, "fd"))
                return c if np.isfinite(c) else penalty

            best_z, best, starts = multistart(objective, start_points, bounds, maxiter,
                                               progress, jac=False)
        if best_z is None or (not best < true_cost and template is game.follower):
            # theta = 0 is the truth when the beliefs keep its constraints: never worse.
            best_z = np.zeros(2 * d)
        theta1, theta2 = best_z[:d], best_z[d:]
        b1, b2 = fam.belief(theta1), fam.belief(theta2)
        at_bounds = on_bounds(fam, (theta1, theta2))
    best_sim = play(b1, b2)
    best_cost = float(best_sim.leader_cost) if best_sim.status.ok else float("nan")
    segs = tuple(float(c) for c in best_sim.segment_costs) if tau < T else (best_cost, 0.0)
    status = Status.OPTIMAL
    try:
        if certificate_backend == "replay":
            second = _replayed_cost(game, x0v, best_sim)
            label = "the realized controls re-rolled through the dynamics (replay)"
        elif certificate_backend == "lq" and lq_game is not None:
            second = _lq_cost(lq_game, x0v, info, b1, b2, int(tau))
            label = "simulate_belief_update of the equivalent LQGame, backend='lq'"
        else:
            accepts = get_backend(certificate_backend).accepts(game, info)
            second = realized(b1, b2, certificate_backend) if accepts else float("nan")
            label = f"simulate_belief_update backend={certificate_backend!r}"
    except StackoptError as exc:
        second, label = float("nan"), f"{certificate_backend!r} refused the game ({exc})"
    cert = certify(best_cost, second, f"simulate_belief_update backend={backend!r}", label,
                   rtol)
    if not cert.passed:
        status = Status.OPTIMAL_INACCURATE if not np.isfinite(second) else Status.SOLVER_ERROR
        warnings.warn(f"search certificate did not pass: {cert.second_path} gives "
                      f"{cert.second_cost!r} against {cert.first_cost!r}", RuntimeWarning,
                      stacklevel=2)
    improvement = true_cost - best_cost
    cost_b1 = b1 if isinstance(b1, QuadraticCost) else getattr(b1, "quadratic", None)
    cost_b2 = b2 if isinstance(b2, QuadraticCost) else getattr(b2, "quadratic", None)
    if not isinstance(cost_b1, QuadraticCost) or not isinstance(cost_b2, QuadraticCost):
        raise GameError("the beliefs of a convex search must be quadratic models")
    return SearchResult(
        info=info, tau=int(tau), family=fam.name, b1=cost_b1, b2=cost_b2, theta1=theta1,
        theta2=theta2, best_cost=best_cost, best_segments=(segs[0], segs[1]),
        true_cost=true_cost, improvement=improvement,
        improvement_pct=100.0 * improvement / true_cost if true_cost else float("nan"),
        evaluations=evals, certificate=cert, status=status, starts=starts,
        at_bounds=at_bounds, gradient=gradient if isinstance(fam, ParametricFamily) else "",
        gradient_fallbacks=fallbacks)


def _exact_lq(game: Any) -> Any:
    """The :class:`~stackopt.LQGame` a general game is exactly, else None.

    Exactly: time-invariant linear dynamics, unconstrained quadratic players.
    """
    from ..games.nonlinear import as_nonlinear

    nl = as_nonlinear(game)[0]
    return nl.to_lq() if nl.is_lq else None


def _lq_cost(lq_game: Any, x0: FloatArray, info: str, b1: Any, b2: Any, tau: int) -> float:
    """The pair's realized leader cost on the equivalent LQ game, by the closed form."""
    costs = [b if isinstance(b, QuadraticCost) or b is None else b.quadratic for b in (b1, b2)]
    if any(not isinstance(c, QuadraticCost) for c in costs):
        return float("nan")
    sim = simulate_belief_update(lq_game, x0, info, costs[0], costs[1], tau, backend="lq")
    return float(sim.leader_cost) if sim.status.ok else float("nan")


def _replayed_cost(game: Any, x0: FloatArray, sim: Any) -> float:
    r"""The leader's cost of a play's controls re-rolled from ``x0`` through the dynamics.

    :math:`x_{t+1} = f_t(x_t, u^L_t, u^F_t)` by :meth:`NonlinearGame.rollout`
    (matrix products for a linear game), then :math:`J^L` on that
    trajectory: a check of the simulation's bookkeeping (segments joined at
    the update, costs summed), with no solver in it.  NaN for a failed play.
    """
    from ..games.nonlinear import as_nonlinear

    if not sim.status.ok:
        return float("nan")
    nl = as_nonlinear(game)[0]
    x = nl.rollout(x0, sim.u_leader, sim.u_follower)
    return float(game.leader_cost(x, sim.u_leader, sim.u_follower))


def _finite_of_models(models: Mapping[str, Any] | Sequence[Any]) -> FiniteFamily:
    """A finite family whose entries may be PlayerModels (their quadratic cost is kept)."""
    from ..games.player import PlayerModel

    items = list(models.items()) if isinstance(models, Mapping) else \
        [(f"model{i}", m) for i, m in enumerate(models)]
    costs: dict[str, QuadraticCost] = {}
    for k, m in items:
        c = m.quadratic if isinstance(m, PlayerModel) else m
        if not isinstance(c, QuadraticCost):
            raise GameError(f"models[{k!r}] must be a QuadraticCost or a quadratic PlayerModel")
        costs[k] = c
    return FiniteFamily(costs)
