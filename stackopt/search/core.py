r"""The belief search over a family, with its certificate and bounds."""

from __future__ import annotations

import importlib.util
import math
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..exceptions import GameError
from ..games.lqgame import LQGame
from ..games.quadratic import QuadraticCost, require_plain
from ..lq.ops import FEEDBACK, INFOS, OPEN_LOOP
from ..result import Status
from ..simulate import simulate_belief_update
from .bounds import fb_best_gains, markov_perfect_check, ol_lower_bound
from .certificate import certify, finite_second_cost, simulated_cost
from .families import FiniteFamily, ParametricFamily, make_family
from .inverse import inverse_belief
from .objective import Objective, Realized
from .results import Certificate, Evaluation, SearchResult

FloatArray = NDArray[np.float64]

# --------------------------------------------------------------------------
# The search
# --------------------------------------------------------------------------

Progress = Callable[[int], None]
SecondPath = Callable[[QuadraticCost, QuadraticCost], float]


def check_info_tau(game: Any, info: str, tau: Any) -> None:
    """Raise a :class:`~stackopt.GameError` naming ``info`` or ``tau`` when either is invalid.

    Parameters
    ----------
    game : LQGame or ConvexGame
        The game (its ``horizon`` bounds ``tau``).
    info : str
        Must be one of ``"open_loop"``, ``"feedback"``.
    tau : int
        Must be an integer in ``1..T``.
    """
    if info not in INFOS:
        raise GameError(f"info must be one of {INFOS}, got {info!r}")
    T = game.horizon
    if isinstance(tau, bool) or not isinstance(tau, (int, np.integer)) or not 1 <= tau <= T:
        raise GameError(f"tau must be an integer in 1..{T} (T = no update), got {tau!r}")


@dataclass
class _Candidate:
    """A pair in line for the certificate: parameters (or indices), beliefs (lazy), cost."""

    theta1: Any
    theta2: Any
    belief1: Any
    belief2: Any
    cost: float


#: Candidates certified before falling back to the truth pair (each costs one numpy solve).
MAX_CERTIFY = 20


def _certified_choice(candidates: list[_Candidate],
                      family: FiniteFamily | ParametricFamily | None,
                      true_cost: float, first_path: str,
                      second_of: Callable[[QuadraticCost, QuadraticCost], tuple[float, str]],
                      *, finite: bool) -> tuple[_Candidate | None, Certificate | None, int]:
    """The cheapest candidate whose certificate passes, and how many better ones failed.

    Candidates are tried in order of cost (non-finite costs skipped, repeated
    points once); a continuous family accepts only a pair strictly below
    ``true_cost`` (else the truth pair is the answer: ``None``), a finite one
    any pair.  At most :data:`MAX_CERTIFY` are tried.
    """
    seen: set[bytes] = set()
    order = sorted((c for c in candidates if np.isfinite(c.cost)), key=lambda c: c.cost)
    rejected = 0
    for cand in order:
        if not finite and not cand.cost < true_cost:
            break
        key = np.asarray([cand.theta1, cand.theta2], dtype=float).tobytes()
        if key in seen:
            continue
        seen.add(key)
        if rejected >= MAX_CERTIFY:
            break
        if cand.belief1 is None:
            assert isinstance(family, ParametricFamily)
            cand.belief1, cand.belief2 = family.belief(cand.theta1), family.belief(cand.theta2)
        second, label = second_of(cand.belief1, cand.belief2)
        cert = certify(cand.cost, second, first_path, label)
        if cert.passed:
            return cand, cert, rejected
        rejected += 1
    return None, None, rejected


def _truth_theta(family: FiniteFamily | ParametricFamily, truth: QuadraticCost
                 ) -> tuple[Any, Any]:
    """Parameters of the truth pair: 0 for a family built around it, else None."""
    base = getattr(family, "base", None)
    if isinstance(family, ParametricFamily) and base is truth:
        return np.zeros(family.dim), np.zeros(family.dim)
    return None, None


def _segments(game: LQGame, x0: FloatArray, info: str, b1: QuadraticCost, b2: QuadraticCost,
              tau: int) -> tuple[float, float]:
    """``(J_{0:tau-1}, J_{tau:T})`` of the pair by the numpy path (sparse OL solve)."""
    options = {"method": "sparse"} if info == OPEN_LOOP else {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        sim = simulate_belief_update(game, x0, info, b1, b2, tau, **options)
    segs = [float(c) for c in sim.segment_costs]
    return (segs[0], segs[1]) if len(segs) > 1 else (segs[0], 0.0)


def _finite_search(game: LQGame, x0: FloatArray, info: str, tau: int, family: FiniteFamily,
                   progress: Progress | None) -> tuple[list[Evaluation], int, int]:
    evals: list[Evaluation] = []
    best, best_cost = (0, 0), math.inf
    for i, bi in enumerate(family.models):
        for j, bj in enumerate(family.models):
            cost = simulated_cost(game, x0, info, bi, bj, tau)
            evals.append(Evaluation(i, j, cost))
            if cost < best_cost:
                best, best_cost = (i, j), cost
            if progress is not None:
                progress(1)
    return evals, best[0], best[1]




def multistart(fun: Callable[[FloatArray], Any], starts: Sequence[FloatArray],
                bounds: list[tuple[float, float]], maxiter: int, progress: Progress | None,
                *, jac: bool) -> tuple[FloatArray | None, float, list[dict[str, Any]]]:
    """L-BFGS-B from every start; the best point, its value and a per-start report."""
    import scipy.optimize

    best_z: FloatArray | None = None
    best_cost = math.inf
    report: list[dict[str, Any]] = []
    for k, z0 in enumerate(starts):
        res = scipy.optimize.minimize(fun, z0, jac=jac, method="L-BFGS-B", bounds=bounds,
                                      options={"maxiter": maxiter, "ftol": 1e-14,
                                               "gtol": 1e-9})
        report.append({"start": k, "cost": float(res.fun), "nit": int(res.nit),
                       "nfev": int(res.nfev), "message": str(res.message)})
        if np.isfinite(res.fun) and res.fun < best_cost:
            best_z, best_cost = np.array(res.x, dtype=float), float(res.fun)
        if progress is not None:
            progress(1)
    return best_z, best_cost, report


def family_start_points(family: ParametricFamily, copies: int, n_starts: int,
                  seed: int) -> list[FloatArray]:
    """Start at theta = 0 (the base model, the truth) and seeded random points."""
    rng = np.random.default_rng(seed)
    return [np.zeros(copies * family.dim)] + [
        np.concatenate([family.random_theta(rng) for _ in range(copies)])
        for _ in range(n_starts - 1)]


def on_bounds(family: ParametricFamily, thetas: Sequence[FloatArray]) -> int:
    """How many coordinates sit on the family's box bounds."""
    span = 1e-9 * (family.upper - family.lower)
    return int(sum(np.sum((t <= family.lower + span) | (t >= family.upper - span))
                   for t in thetas))


def _continuous_search(realized: Realized, family: ParametricFamily, seed: int,
                       n_starts: int, gradient: str, maxiter: int,
                       progress: Progress | None
                       ) -> tuple[Objective, FloatArray, list[dict[str, Any]]]:
    obj = Objective(realized, family)
    copies = 1 if obj.single else 2
    bounds = list(zip(np.tile(family.lower, copies), np.tile(family.upper, copies)))
    zero = np.zeros(copies * family.dim)
    J0, _ = obj(zero)
    obj.penalty = 1e6 * (1.0 + abs(J0))
    exact = gradient == "exact"
    best_z, best_cost, report = multistart(obj if exact else obj.value_only,
                                            family_start_points(family, copies, n_starts, seed),
                                            bounds, maxiter, progress, jac=exact)
    if best_z is None or not best_cost < J0:
        best_z = zero  # the truth is in the family: never report worse than it
    return obj, best_z, report


def search(game: LQGame, x0: ArrayLike, info: str, tau: int,
           family: str | FiniteFamily | ParametricFamily = "diagonal", *,
           models: Mapping[str, QuadraticCost] | Sequence[QuadraticCost] | None = None,
           seed: int = 0, n_starts: int = 8, gradient: str = "exact", maxiter: int = 200,
           bounds: bool = True, inverse: bool = True, nlp_starts: int = 4,
           second_path: SecondPath | None = None,
           progress: Progress | None = None) -> SearchResult:
    r"""Search a belief family for the pair :math:`(b^1, b^2)` of least realized leader cost.

    .. math::

        \min_{(b^1, b^2) \in \mathcal F^2} J^L_{0:\tau-1}(b^1) + J^L_{\tau:T}(b^2),

    the follower always playing its TRUE best response (OL: to the whole plan
    announced at 0, then to the plan re-announced at :math:`\tau`; FB: to the
    announced gains).

    Parameters
    ----------
    game : LQGame
        The game with the TRUE follower.
    x0 : array_like, shape (n,)
    info : {"open_loop", "feedback"}
    tau : int
        Update time in ``1..T`` (``T``: no update, ``b2`` unused).
    family : {"diagonal", "cholesky", "finite"} or a family
        A name (continuous families are built around the true follower;
        ``"finite"`` takes ``models``), a :class:`FiniteFamily` or a
        :class:`ParametricFamily`.
    models : mapping or sequence of QuadraticCost, optional
        The finite set for ``family="finite"``.  For a game with a sequence
        of k followers: a sequence of k such sets, follower j's candidates;
        the search is then over pairs of joint beliefs
        (:func:`~stackopt.search.search_followers`; finite
        families only).
    seed : int
        Seed of the random multi-start points (the search is deterministic
        given the seed).
    n_starts : int
        Starts of the continuous search (the first is :math:`\theta = 0`).
    gradient : {"exact", "finite_difference"}
        ``"exact"``: CasADi AD; ``"finite_difference"``: scipy's 2-point
        differences of the same objective (a baseline for benchmarks).
    maxiter : int
        L-BFGS-B iterations per start.
    bounds : bool
        Compute the bounds (OL QP; FB best-known gains and Markov check).
    inverse : bool
        Run the inverse construction on the bound's plan (OL) or on the
        best-known first gains (FB); continuous families only.
    nlp_starts : int
        IPOPT starts of the FB gain NLPs.
    second_path : callable, optional
        ``second_path(b1, b2) -> float``, the certificate's second
        evaluation; default: the numpy :func:`stackopt.simulate_belief_update`
        path (OL with the sparse TPBVP solve) for continuous families, and for
        finite ones :func:`finite_second_cost` (numpy only: OL recursion or
        batch formula, FB the App. A recursion), so that a finite search needs
        no CasADi.
    progress : callable, optional
        Called with 1 after every start (continuous) or pair (finite).

    Returns
    -------
    SearchResult
        The best CERTIFIED pair: candidates are certified in order of cost and
        a pair whose two paths disagree is never reported as best (the next
        one is tried, the truth pair at worst; ``notes`` and a warning say
        so, and the status is ``solver_error`` only if even the reported pair
        fails).  For the continuous families built around the truth,
        ``improvement >= 0``.
    """
    if not isinstance(game, LQGame):
        raise GameError(f"game must be an LQGame, got {type(game).__name__}; convex games: "
                        "use search_convex")
    require_plain(game.leader, "game.leader", "the belief search")
    if game.has_follower_sequence:
        if family != "finite" or models is None:
            raise GameError(f"family must be 'finite' with models (one finite set per "
                            f"follower) for a game with a sequence of followers, got "
                            f"family={family!r}: continuous families are for one follower")
        check_info_tau(game, info, tau)
        from .followers import search_followers

        for j, cost in enumerate(game.followers):
            require_plain(cost, f"game.follower[{j}]", "the belief search")
        return search_followers(game, x0, info, int(tau), models, bounds=bounds,
                                progress=progress)
    require_plain(game.follower, "game.follower", "the belief search")
    if gradient not in ("exact", "finite_difference"):
        raise GameError(f"gradient must be 'exact' or 'finite_difference', got {gradient!r}")
    if isinstance(n_starts, bool) or not isinstance(n_starts, int) or n_starts < 1:
        raise GameError(f"n_starts must be an integer >= 1, got {n_starts!r}")
    check_info_tau(game, info, tau)
    fam = make_family(family, game.follower, models) if isinstance(family, str) else family
    if not isinstance(fam, (FiniteFamily, ParametricFamily)):
        raise GameError(f"family must be a name or a family object, got {type(fam).__name__}")
    x0v = game.check_x0(x0)
    tau = int(tau)
    true_cost = simulated_cost(game, x0v, info, None, None, tau)
    truth = game.follower
    notes: list[str] = []

    theta1: Any
    theta2: Any
    candidates: list[_Candidate] = []
    if isinstance(fam, FiniteFamily):
        # numpy only: a finite search needs no CasADi (first path: sparse TPBVP / numpy FSE).
        evals, _, _ = _finite_search(game, x0v, info, tau, fam, progress)
        candidates = [_Candidate(e.b1, e.b2, fam.models[e.b1], fam.models[e.b2], e.cost)
                      for e in evals]
        first_path = "numpy simulate_belief_update" + (" (sparse)" if info == OPEN_LOOP
                                                       else "")

        def second_of(b1: QuadraticCost, b2: QuadraticCost) -> tuple[float, str]:
            if second_path is not None:
                return second_path(b1, b2), "user"
            return finite_second_cost(game, x0v, info, b1, b2, tau)

        def truth_first() -> float:
            return true_cost
        starts: list[dict[str, Any]] = []
    else:
        realized = Realized(game, x0v, info, tau)
        obj, z, starts = _continuous_search(realized, fam, seed, n_starts, gradient, maxiter,
                                            progress)
        evals = obj.evaluations
        # The optimizer's end point and every evaluated point, certified in order of cost.
        t1, t2 = obj.split(z)
        candidates = [_Candidate(t1, t2, fam.belief(t1), fam.belief(t2), float(obj.value(z)))]
        candidates += [_Candidate(e.b1, e.b2, None, None, e.cost) for e in evals]
        first_path = "casadi symbolic recursion"
        second_label = ("numpy simulate_belief_update" + (" (sparse)" if info == OPEN_LOOP
                                                          else "")
                        if second_path is None else "user")

        def second_of(b1: QuadraticCost, b2: QuadraticCost) -> tuple[float, str]:
            if second_path is not None:
                return second_path(b1, b2), second_label
            return simulated_cost(game, x0v, info, b1, b2, tau), second_label

        def truth_first() -> float:
            return realized.cost_of(truth, truth)

    chosen, chosen_cert, rejected = _certified_choice(candidates, fam, true_cost, first_path,
                                               second_of, finite=isinstance(fam, FiniteFamily))
    if chosen is None:
        # No candidate certified below the truth: report (b*, b*) itself.
        second, label = second_of(truth, truth)
        cert = certify(truth_first(), second, first_path, label)
        b1 = b2 = truth
        best_cost = true_cost
        theta1, theta2 = _truth_theta(fam, truth)
        if rejected:
            notes.append(f"certificate failed for {rejected} candidate pair(s); no certified "
                         "pair beat (b*, b*), so the truth pair is reported")
    else:
        assert chosen_cert is not None  # a chosen candidate always comes with its certificate
        cert = chosen_cert
        b1, b2, best_cost = chosen.belief1, chosen.belief2, chosen.cost
        theta1, theta2 = chosen.theta1, chosen.theta2
        if rejected:
            notes.append(f"certificate failed for the {rejected} better candidate pair(s); the "
                         "best certified pair is reported")
    at_bounds = 0
    if isinstance(fam, ParametricFamily) and theta1 is not None:
        at_bounds = on_bounds(fam, (theta1,) if tau == game.horizon else (theta1, theta2))
        if at_bounds:
            notes.append(f"best pair on the search box ({at_bounds} parameter(s) on a bound): "
                         "a wider box may go lower")
    segs = _segments(game, x0v, info, b1, b2, tau)
    improvement = true_cost - best_cost
    result = SearchResult(
        info=info, tau=tau, family=fam.name, b1=b1, b2=b2, theta1=theta1, theta2=theta2,
        best_cost=best_cost, best_segments=segs,
        true_cost=true_cost, improvement=improvement,
        improvement_pct=100.0 * improvement / true_cost if true_cost else float("nan"),
        evaluations=evals, certificate=cert, starts=starts, at_bounds=at_bounds,
        status=Status.OPTIMAL if cert.passed else Status.SOLVER_ERROR,
        gradient=gradient if isinstance(fam, ParametricFamily) else "", notes=notes)
    if rejected or not cert.passed:
        what = "the reported pair" if not cert.passed else f"{rejected} candidate pair(s)"
        warnings.warn(f"search certificate failed for {what}: {cert.first_path} vs "
                      f"{cert.second_path}, reported pair {cert.first_cost!r} vs "
                      f"{cert.second_cost!r} (relative difference {cert.rel_diff:.3g}, "
                      f"rtol {cert.rtol:g}); {'; '.join(notes) or 'status solver_error'}",
                      RuntimeWarning, stacklevel=2)
    if bounds and info == OPEN_LOOP:
        lb = ol_lower_bound(game, x0v, tau)
        result.lower_bound = lb
        gap = true_cost - lb.value
        result.gap_closed = improvement / gap if gap > 1e-12 * max(1.0, true_cost) else None
        if inverse and isinstance(fam, ParametricFamily):
            result.inverse = inverse_belief(game, x0v, OPEN_LOOP, lb.plan, fam, seed=seed)
            result.inverse.target = "the lower bound's plan announced at 0"
    elif bounds and importlib.util.find_spec("casadi") is None:
        notes.append("FB best-known gains and the Markov check need casadi (IPOPT): skipped; "
                     "pip install 'stackopt[casadi]'")
    elif bounds:
        result.best_known = fb_best_gains(game, x0v, tau, seed=seed, n_starts=nlp_starts,
                                          extra_starts=[(b1, b2)])
        result.markov = markov_perfect_check(game, x0v, seed=seed, n_starts=nlp_starts)
        if inverse and isinstance(fam, ParametricFamily):
            result.inverse = inverse_belief(game, x0v, FEEDBACK, result.best_known.K_first,
                                            fam, seed=seed)
            result.inverse.target = "the best-known gains announced at 0"
    if result.inverse is not None and result.inverse.uninformative:
        notes.append("inverse construction uninformative: relative residual ~1, no belief "
                     "of the family reproduces the target")
    return result
