r"""QP backend, compiled problems: the DPP cvxpy problems, cached per structure, and their solve.

The cvxpy side of :mod:`stackopt.backends.qp.backend` (public API only: Parameters,
``Problem.solve(solver=CLARABEL)``): the leader's and the follower's QPs built
once per structure with every datum a Parameter, re-solved with new values,
and ``run_polished`` (screening pass, polish, full-settings fallback).
"""

from __future__ import annotations

import threading
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ...exceptions import BackendError
from ...games.player import PlayerModel
from ...games.quadratic import QuadraticCost
from ...result import Status
from .system import Dynamics, QPCaches, psd_sqrt, quadratic_of

FloatArray = NDArray[np.float64]

#: cvxpy's status strings onto stackopt's; anything else is ``solver_error``.
STATUS_MAP: dict[str, Status] = {
    "optimal": Status.OPTIMAL,
    "optimal_inaccurate": Status.OPTIMAL_INACCURATE,
    "infeasible": Status.INFEASIBLE,
    "infeasible_inaccurate": Status.INFEASIBLE,
    "unbounded": Status.UNBOUNDED,
    "unbounded_inaccurate": Status.UNBOUNDED,
    # Our objectives are sums of squares (bounded below): this can only be infeasible.
    "infeasible_or_unbounded": Status.INFEASIBLE,
    "user_limit": Status.USER_LIMIT,
    "solver_error": Status.SOLVER_ERROR,
}

#: Clarabel settings used unless the caller passes its own.  Tolerances tighter
#: than Clarabel's 1e-8 defaults: with active bounds the interior-point solution
#: is then close enough for the active-set polish to find the exact one.  The
#: static regularization is raised from 1e-8: the follower's stationarity rows
#: leave many zero diagonal blocks in the KKT matrix, and at 1e-8 Clarabel's
#: first factorization fails (NumericalError) on about a quarter of random
#: constrained games.
DEFAULT_SOLVER_OPTIONS: dict[str, Any] = {
    "tol_gap_abs": 1e-12,
    "tol_gap_rel": 1e-12,
    "tol_feas": 1e-12,
    "static_regularization_constant": 1e-7,
}

#: Clarabel settings of the screening pass, used on top of
#: :data:`DEFAULT_SOLVER_OPTIONS` when the exact active-set polish follows (a
#: constrained QP with ``polish=True``): the interior-point method then only has
#: to identify the active set, so its default 1e-8 tolerances without iterative
#: refinement of the KKT solves suffice; this about halves Clarabel's time.  The
#: polish is verified (feasible, multipliers of the right sign, not worse); if the
#: screening status is not ``optimal`` or the polish does not verify, the QP is
#: solved again at the full settings, so accuracy never depends on the looser pass.
SCREENING_SOLVER_OPTIONS: dict[str, Any] = {
    "tol_gap_abs": 1e-8,
    "tol_gap_rel": 1e-8,
    "tol_feas": 1e-8,
    "iterative_refinement_enable": False,
}

def map_status(raw: str) -> Status:
    """Map a cvxpy status string through :data:`STATUS_MAP` (fallback ``solver_error``)."""
    return STATUS_MAP.get(str(raw), Status.SOLVER_ERROR)


# --------------------------------------------------------------------------
# Compiled cvxpy problems (DPP), cached per structure
# --------------------------------------------------------------------------

@dataclass
class CompiledQP:
    """A DPP cvxpy problem with named parameters and variables, re-solved in place.

    Attributes
    ----------
    problem : cvxpy.Problem
    params : dict of str to cvxpy.Parameter
    variables : dict of str to cvxpy.Variable
    solves : int
        How many times it has been solved (0: the next solve compiles).
    lock : threading.Lock
        Serializes parameter assignment and solve (threaded executors).
    assigned : dict of str to ndarray
        The values last assigned (copies), so that unchanged ones are skipped.
    """

    problem: Any
    params: dict[str, Any]
    variables: dict[str, Any]
    solves: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)
    assigned: dict[str, FloatArray] = field(default_factory=dict)

    def set(self, **values: ArrayLike) -> None:
        """Assign parameter values by name, skipping those equal to the last assignment.

        cvxpy validates every assigned value (a noticeable share of a small
        re-solve); a re-solve usually changes only a few (e.g. ``x0``).
        """
        for key, value in values.items():
            array = np.asarray(value, dtype=float)
            last = self.assigned.get(key)
            if last is not None and last.shape == array.shape and np.array_equal(last, array):
                continue
            self.params[key].value = array
            self.assigned[key] = array.copy()


def cached_compiled(caches: QPCaches, key: tuple[Any, ...],
                    build: Callable[[], CompiledQP]) -> tuple[CompiledQP, bool]:
    """The compiled problem for ``key`` (built on a miss) and whether it was cached."""
    def checked() -> CompiledQP:
        compiled = build()
        if not compiled.problem.is_dpp():
            raise BackendError(f"internal error: the qp problem {key[0]!r} is not DPP")
        return compiled

    compiled: CompiledQP
    compiled, hit = caches.compiled.get_or_build(key, checked)
    return compiled, hit


def constraint_pattern(model: PlayerModel, m: int) -> tuple[Any, ...]:
    """The constraint structure of a model: which bounds are finite, which rows exist."""
    lo, hi = model.lower(m), model.upper(m)
    rows = tuple((c.rows, c.C_x is not None, c.equality) for c in model.linear_constraints)
    return (tuple(np.flatnonzero(np.isfinite(lo))), tuple(np.flatnonzero(np.isfinite(hi))), rows)


def _dynamics_constraints(cp: Any, params: dict[str, Any], X: Any, T: int, n: int,
                          time_varying: bool, inputs: list[tuple[str, Any]],
                          drive: Any = None) -> list[Any]:
    """``X[:, t+1] == A_t X[:, t] + sum B_t U[:, t] (+ drive)`` with Parameter matrices."""
    def param(name: str, shape: tuple[int, int]) -> Any:
        params[name] = cp.Parameter(shape, name=name)
        return params[name]

    if not time_varying:
        rhs = param("A", (n, n)) @ X[:, :T]
        for name, U in inputs:
            rhs = rhs + param(name, (n, U.shape[0])) @ U
        if drive is not None:
            rhs = rhs + drive
        return [X[:, 1:] == rhs]
    cons = []
    for t in range(T):
        rhs_t = param(f"A{t}", (n, n)) @ X[:, t]
        for name, U in inputs:
            rhs_t = rhs_t + param(f"{name}{t}", (n, U.shape[0])) @ U[:, t]
        if drive is not None:
            rhs_t = rhs_t + drive[:, t]
        cons.append(X[:, t + 1] == rhs_t)
    return cons


def dynamics_values(dyn: Dynamics, names: dict[str, FloatArray]) -> dict[str, FloatArray]:
    """Parameter values of :func:`_dynamics_constraints` (``names``: input name -> (T, n, m))."""
    if not dyn.time_varying:
        return {"A": dyn.A[0], **{k: v[0] for k, v in names.items()}}
    values: dict[str, FloatArray] = {}
    for t in range(dyn.horizon):
        values[f"A{t}"] = dyn.A[t]
        values.update({f"{k}{t}": v[t] for k, v in names.items()})
    return values


def _own_constraints(cp: Any, params: dict[str, Any], X: Any, U: Any, T: int,
                     pattern: tuple[Any, ...], prefix: str) -> list[Any]:
    """Bounds on the finite entries and the linear rows, all with Parameter data."""
    lo_idx, hi_idx, rows = pattern
    cons = []
    if lo_idx:
        params[f"{prefix}lb"] = cp.Parameter((len(lo_idx), T), name=f"{prefix}lb")
        cons.append(U[list(lo_idx), :] >= params[f"{prefix}lb"])
    if hi_idx:
        params[f"{prefix}ub"] = cp.Parameter((len(hi_idx), T), name=f"{prefix}ub")
        cons.append(U[list(hi_idx), :] <= params[f"{prefix}ub"])
    for k, (p, has_cx, equality) in enumerate(rows):
        Cu = params[f"{prefix}Cu{k}"] = cp.Parameter((p, U.shape[0]), name=f"{prefix}Cu{k}")
        d = params[f"{prefix}d{k}"] = cp.Parameter((p, T), name=f"{prefix}d{k}")
        lhs = Cu @ U
        if has_cx:
            Cx = params[f"{prefix}Cx{k}"] = cp.Parameter((p, X.shape[0]), name=f"{prefix}Cx{k}")
            lhs = lhs + Cx @ X[:, :T]
        cons.append(lhs == d if equality else lhs <= d)
    return cons


def own_values(model: PlayerModel, m: int, T: int, prefix: str) -> dict[str, FloatArray]:
    """Parameter values of :func:`_own_constraints`."""
    values: dict[str, FloatArray] = {}
    for key, bound in (("lb", model.lower(m)), ("ub", model.upper(m))):
        finite = bound[np.isfinite(bound)]
        if finite.size:
            values[prefix + key] = np.repeat(finite[:, None], T, axis=1)
    for k, con in enumerate(model.linear_constraints):
        values[f"{prefix}Cu{k}"] = con.C_u
        values[f"{prefix}d{k}"] = np.repeat(con.d[:, None], T, axis=1)
        if con.C_x is not None:
            values[f"{prefix}Cx{k}"] = con.C_x
    return values


def _cost_objective(cp: Any, params: dict[str, Any], X: Any, U: Any, T: int, n: int,
                    affine: bool = False) -> Any:
    r"""``sum_squares(S_Q X[:, :T]) + sum_squares(S_R U) + sum_squares(S_QT x_T)`` (DPP).

    With ``affine`` (costs with linear or cross terms): the stage term is
    ``sum_squares(S_Z [X[:, :T]; U])`` with :math:`S_Z^\top S_Z = [[Q, S], [S^\top, R]]`,
    plus :math:`2 \sum_t (q^\top x_t + r^\top u_t) + 2 q_T^\top x_T`.
    """
    params["SQT"] = cp.Parameter((n, n), name="SQT")
    terminal = cp.sum_squares(params["SQT"] @ X[:, T])
    if affine:
        m = U.shape[0]
        params["SZ"] = cp.Parameter((n + m, n + m), name="SZ")
        params["cq"] = cp.Parameter(n, name="cq")
        params["cr"] = cp.Parameter(m, name="cr")
        params["cqT"] = cp.Parameter(n, name="cqT")
        stages = cp.sum_squares(params["SZ"] @ cp.vstack([X[:, :T], U]))
        linear = 2.0 * (cp.sum(params["cq"] @ X[:, :T]) + cp.sum(params["cr"] @ U)
                        + params["cqT"] @ X[:, T])
        return stages + linear + terminal
    params["SQ"] = cp.Parameter((n, n), name="SQ")
    params["SR"] = cp.Parameter((U.shape[0], U.shape[0]), name="SR")
    return cp.sum_squares(params["SQ"] @ X[:, :T]) + cp.sum_squares(params["SR"] @ U) + terminal


def cost_values(cost: QuadraticCost, affine: bool = False) -> dict[str, FloatArray]:
    if affine:
        block = np.block([[cost.Q, cost.S], [cost.S.T, cost.R]])
        return {"SZ": psd_sqrt(block), "cq": cost.q, "cr": cost.r, "cqT": cost.q_terminal,
                "SQT": psd_sqrt(cost.Q_terminal)}
    return {"SQ": psd_sqrt(cost.Q), "SR": psd_sqrt(cost.R), "SQT": psd_sqrt(cost.Q_terminal)}


def belief_equality_pattern(model: PlayerModel) -> tuple[tuple[int, bool], ...]:
    """The equality rows of a belief: (rows, has a state term) per LinearConstraint."""
    return tuple((c.rows, c.C_x is not None) for c in model.linear_constraints if c.equality)


def build_leader(n: int, mL: int, mF: int, T: int, time_varying: bool,
                  pattern: tuple[Any, ...], belief_pattern: tuple[Any, ...],
                  affine: bool = False) -> CompiledQP:
    r"""The leader's QP with the belief's optimality conditions as constraints (module doc).

    With ``affine`` the costs' linear and cross terms are Parameters too: the
    belief's rows gain :math:`2 S^\top x_t + 2 r` (stationarity),
    :math:`2 S u^F_t + 2 q` (costates) and :math:`2 q_T` (terminal).
    """
    import cvxpy as cp

    X = cp.Variable((n, T + 1), name="x")
    UL = cp.Variable((mL, T), name="u_leader")
    UF = cp.Variable((mF, T), name="u_follower")
    # Lam[:, t] is the follower's dynamics multiplier lambda_{t+1}.
    Lam = cp.Variable((n, T), name="lam")
    params: dict[str, Any] = {"x0": cp.Parameter(n, name="x0"),
                              "Qb": cp.Parameter((n, n), name="Qb"),
                              "Rb": cp.Parameter((mF, mF), name="Rb"),
                              "QTb": cp.Parameter((n, n), name="QTb")}
    cons = [X[:, 0] == params["x0"]]
    cons += _dynamics_constraints(cp, params, X, T, n, time_varying,
                                  [("BL", UL), ("BF", UF)])
    variables = {"x": X, "u_leader": UL, "u_follower": UF, "lam": Lam}
    # The belief's equality rows C_x x_t + C_u u^F_t = d and their multipliers.
    stat_u = 2.0 * params["Rb"] @ UF
    stat_x = 2.0 * params["Qb"] @ X[:, 1:T] - Lam[:, :T - 1] if T >= 2 else None
    terminal = 2.0 * params["QTb"] @ X[:, T] - Lam[:, T - 1]
    if affine:
        # The constant terms as (rows, T) Parameters: a Parameter vector broadcast
        # against a matrix expression is not DPP-affine in cvxpy's sense.
        Sb = params["Sb"] = cp.Parameter((n, mF), name="Sb")
        params["rb"] = cp.Parameter((mF, T), name="rb")
        params["qTb"] = cp.Parameter(n, name="qTb")
        stat_u = stat_u + 2.0 * Sb.T @ X[:, :T] + 2.0 * params["rb"]
        if stat_x is not None:
            params["qb"] = cp.Parameter((n, T - 1), name="qb")
            stat_x = stat_x + 2.0 * Sb @ UF[:, 1:T] + 2.0 * params["qb"]
        terminal = terminal + 2.0 * params["qTb"]
    for k, (p, has_cx) in enumerate(belief_pattern):
        Nu = variables[f"nu{k}"] = cp.Variable((p, T), name=f"nu{k}")
        Cu = params[f"bCu{k}"] = cp.Parameter((p, mF), name=f"bCu{k}")
        lhs = Cu @ UF
        stat_u = stat_u + Cu.T @ Nu
        if has_cx:
            Cx = params[f"bCx{k}"] = cp.Parameter((p, n), name=f"bCx{k}")
            lhs = lhs + Cx @ X[:, :T]
            if stat_x is not None:
                stat_x = stat_x + Cx.T @ Nu[:, 1:T]
        params[f"bd{k}"] = cp.Parameter((p, T), name=f"bd{k}")
        cons.append(lhs == params[f"bd{k}"])
    # Stationarity of the follower's Lagrangian in u^F_t and x_t (t >= 1), with
    # lambda_{t+1} multiplying x_{t+1} - A_t x_t - B^L_t u^L_t - B^F_t u^F_t.
    if time_varying:
        for t in range(T):
            cons.append(stat_u[:, t] + params[f"BF{t}"].T @ Lam[:, t] == 0)
        for t in range(1, T):
            assert stat_x is not None
            cons.append(stat_x[:, t - 1] + params[f"A{t}"].T @ Lam[:, t] == 0)
    else:
        cons.append(stat_u + params["BF"].T @ Lam == 0)
        if stat_x is not None:
            cons.append(stat_x + params["A"].T @ Lam[:, 1:] == 0)
    cons.append(terminal == 0)
    cons += _own_constraints(cp, params, X, UL, T, pattern, "L")
    objective = _cost_objective(cp, params, X, UL, T, n, affine)
    problem = cp.Problem(cp.Minimize(objective), cons)
    return CompiledQP(problem, params, variables)


def belief_values(model: PlayerModel, T: int, affine: bool = False) -> dict[str, FloatArray]:
    """Parameter values of the belief in :func:`build_leader`."""
    cost = quadratic_of(model, "belief")
    values = {"Qb": cost.Q, "Rb": cost.R, "QTb": cost.Q_terminal}
    if affine:
        values.update(Sb=cost.S, rb=np.repeat(cost.r[:, None], T, axis=1), qTb=cost.q_terminal)
        if T >= 2:
            values["qb"] = np.repeat(cost.q[:, None], T - 1, axis=1)
    eqs = [c for c in model.linear_constraints if c.equality]
    for k, con in enumerate(eqs):
        values[f"bCu{k}"] = con.C_u
        values[f"bd{k}"] = np.repeat(con.d[:, None], T, axis=1)
        if con.C_x is not None:
            values[f"bCx{k}"] = con.C_x
    return values


def build_follower(n: int, mF: int, T: int, time_varying: bool,
                    pattern: tuple[Any, ...], affine: bool = False) -> CompiledQP:
    """The follower's constrained QP at a fixed leader plan (its drive a Parameter)."""
    import cvxpy as cp

    X = cp.Variable((n, T + 1), name="x")
    UF = cp.Variable((mF, T), name="u_follower")
    # The leader's drive B^L_t u^L_t is one parameter: B^L @ u^L of two
    # parameters would not be DPP.
    params: dict[str, Any] = {"x0": cp.Parameter(n, name="x0"),
                              "drive": cp.Parameter((n, T), name="drive")}
    cons = [X[:, 0] == params["x0"]]
    cons += _dynamics_constraints(cp, params, X, T, n, time_varying, [("BF", UF)],
                                  drive=params["drive"])
    cons += _own_constraints(cp, params, X, UF, T, pattern, "F")
    objective = _cost_objective(cp, params, X, UF, T, n, affine)
    problem = cp.Problem(cp.Minimize(objective), cons)
    return CompiledQP(problem, params, {"x": X, "u_follower": UF})


def _run(compiled: CompiledQP, options: dict[str, Any],
         screening: bool = False) -> tuple[Status, str, dict[str, Any]]:
    """Solve in place with Clarabel; map the status; wrap exceptions that have no status.

    ``screening``: the looser :data:`SCREENING_SOLVER_OPTIONS` (under the caller's
    ``options``) and no warning for an inaccurate status (the caller re-solves).
    """
    import cvxpy as cp

    opts = {**DEFAULT_SOLVER_OPTIONS, **(SCREENING_SOLVER_OPTIONS if screening else {}),
            **options}
    start = time.perf_counter()
    try:
        with warnings.catch_warnings():
            # cvxpy's generic "Solution may be inaccurate" warning: we map the
            # status ourselves and warn with the backend's context instead.
            warnings.filterwarnings("ignore", message="Solution may be inaccurate")
            compiled.problem.solve(solver=cp.CLARABEL, **opts)
        raw = str(compiled.problem.status)
    except cp.error.SolverError as exc:
        # The solver failed numerically: a status, not a malformed game.
        raw = f"solver_error: {exc}"
        compiled.solves += 1
        return Status.SOLVER_ERROR, raw, {"solve_time": time.perf_counter() - start}
    except Exception as exc:  # cvxpy/Clarabel internals (bad option, ...): no status
        raise BackendError(f"cvxpy/Clarabel raised {type(exc).__name__}: {exc}") from exc
    compiled.solves += 1
    if raw == "optimal_inaccurate" and not screening:
        warnings.warn("qp backend: Clarabel stopped at its reduced tolerances (status "
                      "optimal_inaccurate); the result is usable but less accurate",
                      RuntimeWarning, stacklevel=4)
    stats = compiled.problem.solver_stats
    info = {"solve_time": time.perf_counter() - start,
            "iterations": None if stats is None else stats.num_iters,
            "compilation_time": getattr(compiled.problem, "_compilation_time", None)}
    return map_status(raw), raw, info


@dataclass
class Solved:
    """What ``run_polished`` found: status, variable values, the polished z."""

    status: Status
    raw: str
    info: dict[str, Any]
    values: dict[str, Any]
    polished: FloatArray | None


def run_polished(compiled: CompiledQP, options: dict[str, Any],
                  refine: Callable[[dict[str, Any]], FloatArray | None] | None) -> Solved:
    """Solve (the caller holds the lock), then polish with ``refine`` when given.

    With ``refine`` the first pass is a screening solve
    (:data:`SCREENING_SOLVER_OPTIONS`): kept when its status is ``optimal`` and
    ``refine`` verifies an active set from it; otherwise the QP is solved again
    at the full settings and polished from there (``info["screening_fallback"]``).
    ``info`` sums the passes' solve times and iterations.
    """
    passes = (True, False) if refine is not None else (False,)
    total: dict[str, Any] = {"solve_time": 0.0, "iterations": 0}
    for screening in passes:
        status, raw, info = _run(compiled, options, screening=screening)
        values = {k: v.value for k, v in compiled.variables.items()}
        total["solve_time"] += info["solve_time"]
        total["iterations"] = None if info.get("iterations") is None or \
            total["iterations"] is None else total["iterations"] + info["iterations"]
        total["compilation_time"] = info.get("compilation_time")
        solved = status.ok and all(v is not None for v in values.values())
        better = refine(values) if refine is not None and solved else None
        if better is not None or not screening:
            if refine is not None:
                total["screening_fallback"] = not screening
            return Solved(status, raw, total, values, better)
        if raw != "optimal" or not solved:
            continue  # screening failed: solve again at the full settings
    raise AssertionError("unreachable: the last pass always returns")  # pragma: no cover


__all__ = ["CompiledQP", "DEFAULT_SOLVER_OPTIONS", "SCREENING_SOLVER_OPTIONS",
           "STATUS_MAP", "map_status"]
