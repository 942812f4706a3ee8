r"""IPOPT and what surrounds its solves in the casadi backend.

The status map and the options of every IPOPT instance the backend builds
(:func:`build_nlpsol`, :func:`run_solver`: casadi's exceptions as
:class:`~stackopt.BackendError`; :class:`RememberedSolver`: a repeated run
answered from the solver's last runs, keyed by :func:`inputs_digest`), the equality-QP fast path
(:class:`EqualityQP`: the leader's NLP solved by one sparse LU when it is an
equality-constrained QP), the KKT residuals of a solution (the leader's,
:func:`leader_kkt_residuals`, one scaling for 1 and k followers; a follower's,
:func:`follower_kkt_residuals`) and the keys of the compiled-problem caches.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ...cache import digest
from ...exceptions import BackendError
from ...games.lqgame import LQGame
from ...games.nonlinear import NonlinearGame
from ...games.player import PlayerModel
from ...residuals import of_cost, relative
from ...result import Status

FloatArray = NDArray[np.float64]

OPEN_LOOP = "open_loop"

#: Every IPOPT ``return_status`` -> the status the solver claims (fallback: solver_error).
#: A claimed ``optimal`` or ``optimal_inaccurate`` is then graded by the shared checks
#: (:func:`stackopt.pipeline.grading.grade`): a point IPOPT stopped at for lack of progress
#: (``Search_Direction_Becomes_Too_Small``) is kept when its residuals hold.
STATUS_MAP: dict[str, Status] = {
    "Solve_Succeeded": Status.OPTIMAL,
    "Solved_To_Acceptable_Level": Status.OPTIMAL_INACCURATE,
    "Feasible_Point_Found": Status.OPTIMAL_INACCURATE,
    "Search_Direction_Becomes_Too_Small": Status.OPTIMAL_INACCURATE,
    "Infeasible_Problem_Detected": Status.INFEASIBLE,
    "Diverging_Iterates": Status.UNBOUNDED,
    "Maximum_Iterations_Exceeded": Status.USER_LIMIT,
    "Maximum_CpuTime_Exceeded": Status.USER_LIMIT,
    "Maximum_WallTime_Exceeded": Status.USER_LIMIT,
    "User_Requested_Stop": Status.USER_LIMIT,
    "Restoration_Failed": Status.SOLVER_ERROR,
    "Error_In_Step_Computation": Status.SOLVER_ERROR,
    "Not_Enough_Degrees_Of_Freedom": Status.SOLVER_ERROR,
    "Invalid_Problem_Definition": Status.SOLVER_ERROR,
    "Invalid_Option": Status.SOLVER_ERROR,
    "Invalid_Number_Detected": Status.SOLVER_ERROR,
    "Unrecoverable_Exception": Status.SOLVER_ERROR,
    "NonIpopt_Exception_Thrown": Status.SOLVER_ERROR,
    "Insufficient_Memory": Status.SOLVER_ERROR,
    "Internal_Error": Status.SOLVER_ERROR,
}

#: Default Scholtes relaxation schedule (eps of lambda_i g_i >= -eps), for 1 and k
#: followers.  Five warm-started steps reach the same solutions as eight decades (1e-1,
#: ..., 1e-8) in ~25% fewer IPOPT iterations on random limited-follower LQ games; pass
#: ``schedule=`` for a gentler one.  It is continued along :data:`REFINE_SCHEDULE` while
#: the solution still moves.
DEFAULT_SCHEDULE: tuple[float, ...] = (1e-1, 1e-2, 1e-4, 1e-6, 1e-8)

#: The default schedule's continuation, step by step while the solution is more than tol
#: from its limit by the last two steps (``homotopy.homotopy``, ``homotopy.remaining``):
#: a row active at a small multiplier leaves the response off by about eps / multiplier
#: (3e-6 in the variables at eps = 1e-8 on a 40-variable box QP follower; 1e-5 relative
#: at n = 3, T = 8 with two followers), and every further step costs IPOPT iterations
#: (1.65x over the published bilevel problems if always taken).
REFINE_SCHEDULE: tuple[float, ...] = (1e-10, 1e-12)

#: A warm homotopy step at an eps above this runs IPOPT's adaptive barrier rule, the
#: last refinement (:data:`REFINE_SCHEDULE`'s 1e-12) the monotone one
#: (``FollowersProblem.warm_solver_at``).  A warm step starts where the new eps violates
#: the relaxed rows by the previous eps; the monotone rule from mu_init took 9-90 IPOPT
#: iterations a step on the published bilevel problems, the adaptive one 2-8, to the
#: same solutions (leader costs within 2e-9, relative).  The last refinement stays
#: monotone (its barrier parameter ends at tol / 10): with the adaptive rule there a
#: bounded follower's control ended 3e-11 inside its active bound and a degenerate
#: plan's follower residuals graded it solver_error.
ADAPTIVE_ABOVE = 1e-11

#: IPOPT defaults: silent, and tight enough for 1e-6 agreement with the closed form and
#: the QP backend.  IPOPT relaxes every bound by ``bound_relax_factor`` (1e-8) by default,
#: which leaves active constraints violated at that level: switched off.
IPOPT_DEFAULTS: dict[str, Any] = {"print_level": 0, "sb": "yes", "tol": 1e-12,
                                  "max_iter": 1000, "bound_relax_factor": 0.0}

CACHE_SIZE = 32

#: The IPOPT runs a solver remembers (:class:`RememberedSolver`, its last ones): enough
#: for the unicycle study's repeats (a first plan's runs under the next truth come some
#: ten runs of that solver later), few enough to keep a large NLP's outputs small.
REMEMBERED_RUNS = 16


def map_status(raw: str) -> Status:
    """IPOPT's ``return_status`` through :data:`STATUS_MAP` (solver_error fallback)."""
    return STATUS_MAP.get(raw, Status.SOLVER_ERROR)


def build_nlpsol(ca: Any, name: str, nlp: dict[str, Any], solver_options: dict[str, Any],
                 warm: bool, adaptive: bool = False) -> Any:
    """IPOPT on ``nlp`` with the defaults, ``solver_options``, and a warm start's settings.

    ``adaptive``: a warm start with IPOPT's adaptive barrier rule
    (``mu_strategy="adaptive"``, capped at the warm ``mu_init``), for the
    homotopy's steps above :data:`ADAPTIVE_ABOVE`.  A :class:`RememberedSolver`:
    a repeated run is answered from its last runs.
    """
    ipopt = dict(IPOPT_DEFAULTS)
    if warm:
        # A warm start from the previous homotopy solution: keep its multipliers and
        # start with a small barrier parameter so IPOPT does not walk away from it.
        ipopt.update(warm_start_init_point="yes", mu_init=1e-4, warm_start_bound_push=1e-9,
                     warm_start_mult_bound_push=1e-9, warm_start_slack_bound_push=1e-9)
        if adaptive:
            # never above mu_init: a larger barrier parameter would let a step leave the
            # path of local solutions it follows (the multistart's screen relies on it)
            ipopt.update(mu_strategy="adaptive", mu_max=1e-4)
    ipopt.update(solver_options)
    try:
        # Evaluation errors (log of 0 at a start, say) are IPOPT's to handle by
        # backtracking; casadi's per-evaluation warnings would only be noise.
        solver = ca.nlpsol(name, "ipopt", nlp, {"ipopt": ipopt, "print_time": False,
                                                "error_on_fail": False,
                                                "show_eval_warnings": False})
    except Exception as exc:  # casadi reports bad options as RuntimeError/TypeError/...
        raise BackendError(
            f"casadi could not create the IPOPT solver {name!r} with solver_options="
            f"{solver_options!r}: {type(exc).__name__}: {first_lines(exc)}. solver_options "
            f"are IPOPT options under their IPOPT names and types (e.g. {{'max_iter': 100, "
            f"'tol': 1e-10}}, no 'ipopt.' prefix)") from exc
    # with IPOPT's log asked for, every run is made (and logged)
    return RememberedSolver(solver) if not ipopt.get("print_level") else solver


class RememberedSolver:
    r"""A casadi ``nlpsol`` that gives its last runs' outputs again for the same inputs.

    IPOPT is deterministic: the same inputs (start, parameters, bounds,
    multipliers' start) give the same outputs and statistics, bit for bit.
    A study's plays make the same run more than once (the leader's first plan
    against a belief under each TRUE follower, the believed follower's
    response it starts from, an estimator's model responses to it), so the
    last :data:`REMEMBERED_RUNS` runs are kept with their ``stats()``, keyed
    by a 128-bit BLAKE2 digest of every input's name, shape and bytes (no key
    grows with the NLP), and a repeated run is answered from them.
    ``stats()`` is that of the run last asked for; every other attribute is
    the solver's.
    """

    def __init__(self, solver: Any) -> None:
        self.solver = solver
        self._runs: OrderedDict[bytes, tuple[dict[str, Any], dict[str, Any]]] = OrderedDict()
        self._stats: dict[str, Any] | None = None

    def __call__(self, **args: Any) -> dict[str, Any]:
        """The solver's outputs at ``args`` (IPOPT's inputs by name), run or remembered."""
        key = inputs_digest(sorted(args.items()))
        run = self._runs.get(key)
        if run is None:
            out = self.solver(**args)
            run = (dict(out), self.solver.stats())
            self._runs[key] = run
            if len(self._runs) > REMEMBERED_RUNS:
                self._runs.popitem(last=False)
        else:
            self._runs.move_to_end(key)
        self._stats = run[1]
        return dict(run[0])

    def stats(self) -> dict[str, Any]:
        """The statistics of the run last asked for (IPOPT's ``return_status``, ...)."""
        return self.solver.stats() if self._stats is None else self._stats

    def __getattr__(self, name: str) -> Any:
        if name == "solver":  # not set yet (unpickling): no recursion
            raise AttributeError(name)
        return getattr(self.solver, name)


def inputs_digest(inputs: Iterable[tuple[str, Any]]) -> bytes:
    """The :func:`~stackopt.cache.digest` of named inputs (CasADi matrices as float arrays)."""
    return digest(*(part for name, value in inputs
                    for part in (name, np.asarray(value, dtype=float))))


def first_lines(exc: BaseException, lines: int = 3) -> str:
    """The start of a (possibly long, multi-line) casadi error message, on one line."""
    return " | ".join(str(exc).strip().splitlines()[:lines])


def run_solver(solver: Any, what: str, **args: Any) -> Any:
    """Call a casadi ``nlpsol``; wrap any exception it raises in a BackendError."""
    try:
        return solver(**args)
    except Exception as exc:
        raise BackendError(f"IPOPT (via casadi) raised an exception on {what}: "
                           f"{type(exc).__name__}: {first_lines(exc)}") from exc


class EqualityQP:
    r"""The leader NLP when it is an equality-constrained QP, solved by its KKT system.

    Without inequalities (no follower inequalities, no leader rows or bounds)
    and with a quadratic objective and affine constraints, one Newton step is
    exact: with :math:`H = \nabla^2 f`, :math:`J = \partial g / \partial w`,

    .. math::

        \begin{bmatrix} H & J^\top \\ J & 0 \end{bmatrix}
        \begin{bmatrix} w \\ \lambda \end{bmatrix}
        = -\begin{bmatrix} \nabla f(0) \\ g(0) \end{bmatrix}.

    :math:`H` and :math:`J` depend on the belief's parameters but not on
    :math:`x_0`, so their LU factorization is kept per parameter value and a
    re-solve from another initial state is one back-substitution.  A singular
    system falls back to IPOPT.
    """

    def __init__(self, matrices: Any, rhs: Any, n: int, convex: bool = False) -> None:
        self.matrices = matrices  # p -> (H, J)
        self.rhs = rhs            # p -> (grad f(0), g(0))
        self.n = n                # leading entries of p that are x0
        self.convex = convex      # H >= 0 known by construction: no dense check
        self._lu: OrderedDict[bytes, tuple[Any, Any, Any, Any] | None] = OrderedDict()

    def _factor(self, pval: FloatArray) -> tuple[Any, Any, Any, Any] | None:
        r"""The KKT factorization, or None: singular, or a non-convex objective.

        A KKT point of a QP whose objective is not convex may be a saddle: only a
        convex one (:math:`H \succeq 0`, checked densely once per belief) takes
        this path.
        """
        import scipy.sparse as sp
        import scipy.sparse.linalg as spla

        H, J = (m.sparse() for m in self.matrices(pval))
        dense = H.toarray() if not self.convex else np.zeros((0, 0))
        scale = max(1.0, float(np.max(np.abs(dense), initial=0.0)))
        if dense.size and np.linalg.eigvalsh(0.5 * (dense + dense.T))[0] < -1e-12 * scale:
            return None
        K = sp.bmat([[H, J.T], [J, None]], format="csc")
        try:
            return spla.splu(K), H.tocsr(), J.tocsr(), J.T.tocsr()
        except RuntimeError:  # exactly singular
            return None

    @classmethod
    def build(cls, ca: Any, w: Any, p: Any, f: Any, g: Any, n: int,
              convex: bool = False) -> EqualityQP | None:
        r"""The fast path of :math:`\min f` s.t. :math:`g = 0` (None: not a QP), n = len(x0).

        ``convex``: the objective is known convex (no dense eigenvalue check).
        """
        if not (ca.is_quadratic(f, w) and ca.is_linear(g, w)):
            return None
        zero = ca.DM.zeros(w.shape)
        H = ca.hessian(f, w)[0]
        J = ca.jacobian(g, w)
        grad0 = ca.substitute(ca.gradient(f, w), w, zero)
        g0 = ca.substitute(g, w, zero)
        return cls(ca.Function("eqp_matrices", [p], [H, J]),
                   ca.Function("eqp_rhs", [p], [grad0, g0]), n, convex)

    def solve(self, pval: FloatArray
              ) -> tuple[FloatArray, FloatArray, dict[str, float]] | None:
        r"""Primal ``w``, multipliers ``lam_g`` (casadi's sign) and the KKT residuals.

        The residuals are those of :func:`leader_kkt_residuals`,
        read off the linear system: ``leader_stationarity`` is
        :math:`H w + \nabla f(0) + J^\top \lambda` relative to its terms,
        ``leader_constraints`` :math:`J w + g(0)` relative to :math:`\max(1, |w|)`.
        None when the system is singular.
        """
        key = pval[self.n:].tobytes()
        if key not in self._lu:
            self._lu[key] = self._factor(pval)
            if len(self._lu) > CACHE_SIZE:
                self._lu.popitem(last=False)
        hit = self._lu[key]
        if hit is None:
            return None
        lu, H, J, Jt = hit
        grad0, g0 = (np.asarray(v, dtype=float).ravel() for v in self.rhs(pval))
        sol = lu.solve(-np.concatenate([grad0, g0]))
        if not np.all(np.isfinite(sol)):
            return None
        w, lam = sol[:grad0.size], sol[grad0.size:]
        Hw, Jl, Jw = H @ w, Jt @ lam, J @ w
        scale = max(1.0, float(np.max(np.abs(w), initial=0.0)))
        return w, lam, {"leader_stationarity": relative(Hw + grad0 + Jl, Hw, grad0, Jl),
                        "leader_constraints": float(np.max(np.abs(Jw + g0), initial=0.0))
                        / scale,
                        "belief_complementarity": 0.0}



def array_key(a: Any) -> tuple[Any, ...]:
    """A hashable key of an array's values (None as is)."""
    if a is None:
        return (None,)
    if callable(a):  # a per-stage bound or right-hand side given as a function of t
        return ("function", id(a))
    return (a.shape, a.tobytes())


def model_key(model: PlayerModel, parametric: bool) -> tuple[Any, ...]:
    """What the built NLP depends on: the constraint pattern and (unless parametric) the cost."""
    cons = tuple((array_key(c.C_u), array_key(c.d), array_key(c.C_x), c.equality)
                 for c in model.linear_constraints)
    callables = tuple(None if fn is None else id(fn) for fn in (
        model.inequalities, model.equalities, model.joint_inequalities, model.joint_equalities))
    callables += tuple(id(fn) for fn in model.follower_cones)
    if model.quadratic is not None:
        cost: tuple[Any, ...] = ("quadratic", model.role)
        if not parametric:
            q = model.quadratic
            cost += (array_key(q.Q), array_key(q.R), array_key(q.Q_terminal),
                     array_key(q.S), array_key(q.q), array_key(q.r),
                     array_key(q.q_terminal))
    else:
        cost = ("general", id(model.stage_cost), id(model.terminal_cost))
    return (cost, array_key(model.u_lower), array_key(model.u_upper), cons, callables)






def convex_key(game: Any, models: Any) -> tuple[Any, ...]:
    """What a bounded k-follower NLP (MX) depends on: dynamics, leader, bounds."""
    lead = game.leader
    mL = game.m_leader
    parts = [game.A, game.B_leader, *game.B_followers, lead.quadratic.Q, lead.quadratic.R,
             lead.quadratic.Q_terminal, lead.lower(mL), lead.upper(mL)]
    parts += [b for model, m in zip(models, game.m_followers)
              for b in (model.lower(m), model.upper(m))]
    return ("convex_followers", game.horizon, game.m_followers,
            *(np.ascontiguousarray(M).tobytes() for M in parts))


def general_key(game: Any, models: Any, names: Any, *flags: Any) -> tuple[Any, ...]:
    """What a general k-follower NLP depends on: dynamics, leader, the models."""
    if isinstance(game, NonlinearGame):
        dynamics: tuple[Any, ...] = ("nonlinear", id(game.dynamics), game.n, game.m_leader)
    else:
        dynamics = tuple(array_key(M) for M in (game.A, game.B_leader, *game.B_followers))
    return ("general_followers", dynamics, game.horizon, game.time_offset, game.m_followers,
            model_key(game.leader, False), *(model_key(m, False) for m in models),
            tuple(names), *flags)


def structure_key(game: LQGame) -> tuple[Any, ...]:
    """What a built LQ k-follower NLP depends on (not x0, not the followers' weights)."""
    L = game.leader
    return ("followers", game.horizon, game.m_followers,
            *(np.ascontiguousarray(M).tobytes() for M in
              (game.A, game.B_leader, *game.B_followers, L.Q, L.R, L.Q_terminal)),
            game.A.shape, game.B_leader.shape)


def options_key(options: dict[str, Any]) -> tuple[Any, ...]:
    """A hashable key of IPOPT options (a compiled problem is built per options)."""
    return tuple(sorted((k, repr(v)) for k, v in options.items()))


def max_abs(a: Any) -> float:
    """The largest absolute entry (0 for an empty array)."""
    arr = np.asarray(a, dtype=float).ravel()
    return float(np.max(np.abs(arr))) if arr.size else 0.0


def follower_kkt_residuals(grad: Any, terms: Sequence[Any], g: Any, h: Any, cost: float,
                           name: str = "follower") -> dict[str, float]:
    r"""A follower's KKT residuals at a point of its problem, each in its scaling of the schema.

    ``{name}_stationarity`` ("relative", :func:`~stackopt.residuals.relative`):
    the gradient of its Lagrangian in its own controls and the states,
    :math:`\nabla J + J_f^\top p + J_g^\top \lambda + J_h^\top \nu`, over the
    largest of the ``terms`` it sums (the cost's gradient split by its quadratic
    model at the point, :math:`H v` and :math:`\nabla J - H v`, and the
    multipliers' terms: :func:`~stackopt.backends.casadi.nlp.follower_system`),
    so that at a quadratic follower's optimum it is the rounding of the terms
    that cancel, as every backend reports it; ``{name}_kkt_stationarity`` and
    ``{name}_kkt_feasibility`` ("cost", :func:`~stackopt.residuals.of_cost`):
    the same gradient's and the rows' :math:`\max(g^+, |h|)` largest entries
    over :math:`\max(1, |J|)`, ``cost`` being :math:`J` at the point.
    """
    return {f"{name}_stationarity": relative(grad, *terms),
            f"{name}_kkt_stationarity": of_cost(max_abs(grad), cost),
            f"{name}_kkt_feasibility": of_cost(
                max(float(np.max(np.asarray(g, dtype=float), initial=0.0)), max_abs(h)), cost)}


def leader_kkt_residuals(lagrangian: Any, constraints: Any, w: FloatArray, pval: FloatArray,
                         lam_g: FloatArray, lam_x: FloatArray, lbg: FloatArray,
                         ubg: FloatArray, lbx: FloatArray, ubx: FloatArray, comp: slice,
                         rows: slice, multipliers: slice) -> dict[str, float]:
    r"""The leader NLP's KKT residuals at IPOPT's point: one scaling for 1 and k followers.

    ``leader_stationarity``: the gradient of the NLP's Lagrangian,
    :math:`\nabla f + J^\top \lambda_g + \lambda_x`, relative to its terms
    (:func:`~stackopt.residuals.relative`), at the last relaxation solved (its
    complementarity rows :math:`\lambda_i g_i \ge -\varepsilon` included);
    ``leader_constraints``: the violation of every row but the relaxed
    complementarity, and of the variable bounds, relative to
    :math:`\max(1, |w|)`; ``belief_complementarity``: :math:`\max_i \max(0,
    -\lambda_i g_i)` at :math:`\varepsilon = 0`, relative to
    :math:`\max(1, |\lambda| |g|)`.

    Parameters
    ----------
    lagrangian : casadi.Function
        ``(w, p, lam_g, lam_x) -> (grad f, J^T lam_g, lam_x)``.
    constraints : casadi.Function
        ``(w, p) -> g``.
    w, pval, lam_g, lam_x : ndarray
        IPOPT's primal point, the parameters and its multipliers.
    lbg, ubg, lbx, ubx : ndarray
        The rows' and the variables' bounds (the complementarity rows' lower
        bound is not read).
    comp, rows, multipliers : slice
        The complementarity rows :math:`\lambda_i g_i` in ``g``, the
        followers' inequality rows :math:`g_i` in ``g`` and their multipliers
        :math:`\lambda_i` in ``w`` (in the same order).
    """
    df, jl, lx = (np.asarray(v, dtype=float).ravel()
                  for v in lagrangian(w, pval, lam_g, lam_x))
    g_all = np.asarray(constraints(w, pval), dtype=float).ravel()
    excess = np.maximum(np.maximum(lbg - g_all, g_all - ubg), 0.0)
    excess[comp] = 0.0
    bounds = np.maximum(np.maximum(lbx - w, w - ubx), 0.0)
    scale = max(1.0, float(np.max(np.abs(w), initial=0.0)))
    lam, g = w[multipliers], g_all[rows]
    product = max(float(np.max(np.abs(lam), initial=0.0))
                  * float(np.max(np.abs(g), initial=0.0)), 1.0)
    return {"leader_stationarity": relative(df + jl + lx, df, jl, lx),
            "leader_constraints": max(float(np.max(excess, initial=0.0)),
                                      float(np.max(bounds, initial=0.0))) / scale,
            "belief_complementarity": float(np.max(np.maximum(-g_all[comp], 0.0),
                                                   initial=0.0)) / product}
