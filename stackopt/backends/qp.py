r"""QP backend: the belief's affine best response substituted, the leader's QP by cvxpy/Clarabel.

Formulation.  A quadratic follower model (the belief) without inequality
constraints has an affine best response to the leader's whole plan, and it is
characterized exactly by linear equations: its first-order conditions, which
are necessary and sufficient (convex, :math:`R \succ 0`).  With
:math:`\lambda_{t+1}` the multiplier of the dynamics at step t and
:math:`\nu_t` that of the belief's equality rows :math:`C_x x_t + C_u u^F_t = d`:

.. math::

    2 R u^F_t + B^{F\top}_t \lambda_{t+1} + C_u^\top \nu_t = 0, \quad
    2 Q x_t - \lambda_t + A_t^\top \lambda_{t+1} + C_x^\top \nu_t = 0\ (1 \le t < T),
    \quad 2 Q_T x_T = \lambda_T.

Substituting the BR thus means adding these rows to the leader's convex QP,
written in multiple-shooting form (states are variables, the dynamics are
equality constraints), its own bounds and linear rows included:

.. math::

    \min\ \|S_{Q_T} x_T\|^2 + \sum_{t=0}^{T-1} \|S_Q x_t\|^2 + \|S_R u^L_t\|^2
    \quad \text{s.t.}\quad x_0 = \xi,\ x_{t+1} = A_t x_t + B^L_t u^L_t + B^F_t u^F_t,\
    \text{the rows above},\ \text{leader constraints},

with :math:`S^\top S` the leader's weights.  Why this and not the dense map
:math:`\mathbf u^F = \hat G \mathbf u^L + \hat H x_0` of the paper as a
Parameter: the map is a nonlinear function of the belief's (Q, R) (so it
would have to be recomputed in numpy, :math:`O(T^3)`, at every re-solve) and
dense (a :math:`m_F T \times m_L T` block in the KKT matrix), and its
prediction matrices :math:`A^k` are badly conditioned for unstable A.  The
rows above are linear in the belief's data, so (Q, R, Q_T) are themselves
Parameters, every product is ``Parameter @ Variable`` and the problem is DPP
(asserted); everything stays sparse and :math:`O(T)`.  It is compiled once
per structure (sizes, horizon, time-variation, constraint pattern) and
re-solved for new :math:`x_0`, belief, dynamics or weights without
recompiling.

Accuracy.  Clarabel runs at 1e-12 tolerances; when a constrained QP has
inequality rows its interior-point solution is then polished on its active
set (:func:`polish_system`: a sparse KKT solve, with a few active-set
corrections if needed, kept only if feasible, with multipliers of the right
sign and not worse), which makes active bounds exact even when the controls
are tiny at the scale of the states (where an interior-point method with
absolute tolerances cannot resolve them).  Since the polish then decides the
answer, such QPs are first solved by a cheaper screening pass
(:data:`SCREENING_SOLVER_OPTIONS`) that only has to find the active set; the
full-tolerance solve runs only when that pass or its polish fails.  Re-solves
of the same system polish by a Schur complement on a factorization kept
across calls (:class:`SchurPolish`) instead of one sparse LU per active set.

The reported ``u_follower`` is the TRUE follower's best response to the
leader's plan: the closed-form Riccati response for an unconstrained
follower (:func:`response_map`, cached), else the follower's own QP of
:func:`follower_response_qp` (bounds, inequality and equality rows).
"""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import threading
import time
import warnings
import weakref
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.optimize
from numpy.typing import ArrayLike, NDArray

from ..bilevel import Bilevel
from ..convex import ConvexGame, PlayerModel, as_convex
from ..exceptions import BackendError, GameError
from ..game import LQGame, QuadraticCost
from ..play import DEFAULT_TOL, Strategy, check_tol, realize_convex
from ..result import Result, SolverStats, Status
from .base import COMMON_OPTIONS, check_options

FloatArray = NDArray[np.float64]

OPEN_LOOP = "open_loop"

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

#: How many compiled problems are kept (least recently used dropped first).
CACHE_SIZE = 32

#: How many assembled polish systems and response maps are kept, and how many
#: LU factors (active sets) per system: bounded, since the factors of a long
#: horizon take megabytes.
SYSTEM_CACHE_SIZE = 8
FACTORS_PER_SYSTEM = 2

#: Polish of a re-used system by the Schur complement on its active rows (see
#: :class:`SchurPolish`) only while the cached columns
#: :math:`K_0^{-1} [G^\top; 0]` (restricted to z) have at most this many entries
#: (8 MB; at most SYSTEM_CACHE_SIZE systems are kept); larger systems keep one
#: sparse LU per active set.
SCHUR_MAX_ENTRIES = 2**20

#: Below this ratio of Cholesky pivots of the Schur complement (condition about
#: 1e12 or worse) the active set is solved by the direct LU instead.
SCHUR_MIN_PIVOT = 1e-6

#: A row counts as active in the follower's KKT check when its slack is below
#: this, relative to the scale of the row's data.
ACTIVE_RTOL = 1e-6

#: Polish: a row is guessed active when its slack at the interior-point
#: solution is below this, relative to the row's scale.
POLISH_ACTIVE_RTOL = 1e-7

#: Polish: at most this many active-set corrections of the initial guess.
POLISH_ITERATIONS = 8


def map_status(raw: str) -> Status:
    """Map a cvxpy status string through :data:`STATUS_MAP` (fallback ``solver_error``)."""
    return STATUS_MAP.get(str(raw), Status.SOLVER_ERROR)


# --------------------------------------------------------------------------
# Numeric data of a game (numpy only)
# --------------------------------------------------------------------------

@dataclass(frozen=True)
class Dynamics:
    r"""Per-step dynamics :math:`x_{t+1} = A_t x_t + B^L_t u^L_t + B^F_t u^F_t`.

    Attributes
    ----------
    A, B_leader, B_follower : ndarray, shapes (T, n, n), (T, n, m_L), (T, n, m_F)
    time_varying : bool
        Whether the game gave matrices per step (the compiled problems differ).
    """

    A: FloatArray
    B_leader: FloatArray
    B_follower: FloatArray
    time_varying: bool

    @classmethod
    def of(cls, game: ConvexGame) -> Dynamics:
        """The per-step matrices of ``game``."""
        T = game.horizon
        stack = [M if M.ndim == 3 else np.broadcast_to(M, (T, *M.shape))
                 for M in (game.A, game.B_leader, game.B_follower)]
        return cls(stack[0], stack[1], stack[2], game.time_varying)

    @property
    def horizon(self) -> int:
        """T."""
        return int(self.A.shape[0])

    def rollout(self, x0: FloatArray, u_leader: FloatArray,
                u_follower: FloatArray) -> FloatArray:
        """States (T+1, n) from ``x0`` under both plans (T, m)."""
        x = np.empty((self.horizon + 1, self.A.shape[1]))
        x[0] = x0
        drive = (np.einsum("tij,tj->ti", self.B_leader, u_leader)
                 + np.einsum("tij,tj->ti", self.B_follower, u_follower))
        for t in range(self.horizon):
            x[t + 1] = self.A[t] @ x[t] + drive[t]
        return x

    def residual(self, x: FloatArray, u_leader: FloatArray, u_follower: FloatArray) -> float:
        r"""Max-abs of :math:`x_{t+1} - A_t x_t - B^L_t u^L_t - B^F_t u^F_t`, x (T+1, n)."""
        r = (x[1:] - np.einsum("tij,tj->ti", self.A, x[:-1])
             - np.einsum("tij,tj->ti", self.B_leader, u_leader)
             - np.einsum("tij,tj->ti", self.B_follower, u_follower))
        return float(np.max(np.abs(r)))

    def follower_gradient(self, cost: QuadraticCost, x: FloatArray,
                          u_follower: FloatArray) -> FloatArray:
        r"""Gradient of :math:`J^F` in the follower's controls, by the adjoint.

        .. math::

            \partial J / \partial u^F_t = 2 (R u^F_t + B^{F\top}_t p_{t+1}),\quad
            p_t = Q x_t + A_t^\top p_{t+1},\ p_T = Q_T x_T.
        """
        T = self.horizon
        p = cost.Q_terminal @ x[T]
        grad = np.empty_like(u_follower)
        for t in range(T - 1, -1, -1):
            grad[t] = 2.0 * (cost.R @ u_follower[t] + self.B_follower[t].T @ p)
            p = cost.Q @ x[t] + self.A[t].T @ p
        return grad

    @functools.cached_property
    def prediction(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        r"""Stacked :math:`\mathbf x = H x_0 + G^L \mathbf u^L + G^F \mathbf u^F`.

        Returns
        -------
        H : ndarray, shape (n(T+1), n)
        G_leader, G_follower : ndarray, shapes (n(T+1), m_L T) and (n(T+1), m_F T)
        """
        T, n = self.horizon, self.A.shape[1]
        mats = []
        for B in (None, self.B_leader, self.B_follower):
            cols = n if B is None else B.shape[2] * T
            G = np.zeros((n * (T + 1), cols))
            if B is None:
                G[:n] = np.eye(n)
            for t in range(T):
                rows, nxt = slice(t * n, (t + 1) * n), slice((t + 1) * n, (t + 2) * n)
                G[nxt] = self.A[t] @ G[rows]
                if B is not None:
                    m = B.shape[2]
                    G[nxt, t * m:(t + 1) * m] += B[t]
            mats.append(G)
        return mats[0], mats[1], mats[2]


def psd_sqrt(M: FloatArray) -> FloatArray:
    r"""A square factor :math:`S` with :math:`S^\top S = M` for symmetric PSD ``M``."""
    w, V = np.linalg.eigh(0.5 * (M + M.T))
    return np.sqrt(np.clip(w, 0.0, None))[:, None] * V.T


@dataclass(frozen=True)
class StageRows:
    r"""A player's constraints stacked over the horizon, bounds as rows too.

    :math:`C_x \mathbf x + C_u \mathbf u \le d`, ``= d`` on rows with ``equality``.
    Shapes: ``C_x`` (r, n(T+1)), ``C_u`` (r, m T), ``d`` and ``equality`` (r,).
    """

    C_x: FloatArray
    C_u: FloatArray
    d: FloatArray
    equality: NDArray[np.bool_]

    @classmethod
    def of(cls, model: PlayerModel, n: int, m: int, T: int) -> StageRows:
        """Stack bounds and linear rows of ``model`` for stages 0..T-1 (t-major order)."""
        blocks: list[tuple[FloatArray, FloatArray, FloatArray, bool]] = []
        eye = np.eye(m)
        for sign, bound in ((-1.0, model.lower(m)), (1.0, model.upper(m))):
            idx = np.flatnonzero(np.isfinite(bound))
            if idx.size:
                blocks.append((np.zeros((idx.size, n)), sign * eye[idx], sign * bound[idx], False))
        for con in model.linear_constraints:
            blocks.append((con.state_matrix(n), con.C_u, con.d, con.equality))
        rows = sum(b[1].shape[0] for b in blocks)
        Cx = np.zeros((rows * T, n * (T + 1)))
        Cu = np.zeros((rows * T, m * T))
        d = np.zeros(rows * T)
        eq = np.zeros(rows * T, dtype=bool)
        r = 0
        for t in range(T):
            for bx, bu, bd, beq in blocks:
                p = bu.shape[0]
                Cx[r:r + p, t * n:(t + 1) * n] = bx
                Cu[r:r + p, t * m:(t + 1) * m] = bu
                d[r:r + p] = bd
                eq[r:r + p] = beq
                r += p
        return cls(Cx, Cu, d, eq)


def _quadratic_of(model: PlayerModel, name: str) -> QuadraticCost:
    if model.quadratic is None:
        raise GameError(f"the qp backend needs a quadratic {name} (PlayerModel.from_quadratic); "
                        f"use backend='casadi' for general convex costs")
    if not model.has_only_linear_constraints:
        raise GameError(f"the qp backend accepts only bounds and LinearConstraint rows for the "
                        f"{name}, not callable inequalities/equalities; use backend='casadi'")
    return model.quadratic


def _check_substitutable(model: PlayerModel, name: str) -> None:
    """Raise unless ``model`` is quadratic without inequalities (its BR is affine)."""
    _quadratic_of(model, name)
    if model.has_inequalities:
        raise GameError(f"{name} has inequality constraints (bounds or rows): its best response "
                        f"is not affine; the qp backend substitutes only unconstrained or "
                        f"equality-constrained followers (use backend='casadi')")


def follower_kkt_residual(dynamics: Dynamics, model: PlayerModel, x0: FloatArray,
                          u_leader: FloatArray, u_follower: FloatArray) -> tuple[float, float]:
    r"""Stationarity and feasibility of a follower's response, re-checked in numpy.

    The reduced gradient :math:`g = 2 G^{F\top} \bar Q \mathbf x + 2 \bar R \mathbf u^F`
    (by the adjoint, :meth:`Dynamics.follower_gradient`) and the constraint
    Jacobian :math:`J = C_x G^F + C_u` give the residual
    :math:`\min \|g + J_{\mathcal A}^\top \lambda\|_\infty`-ish over multipliers of
    the active rows :math:`\mathcal A` (equalities free, inequalities
    :math:`\lambda \ge 0`), found by bounded least squares; independent of the
    solver's own duals.

    Returns
    -------
    stationarity : float
        Max-abs of :math:`g + J_{\mathcal A}^\top \lambda`.
    feasibility : float
        Max violation of the model's constraints.
    """
    cost = _quadratic_of(model, "follower")
    T, n = dynamics.horizon, dynamics.A.shape[1]
    mF = dynamics.B_follower.shape[2]
    xs = dynamics.rollout(x0, u_leader, u_follower)
    grad = dynamics.follower_gradient(cost, xs, u_follower).reshape(-1)
    if not model.has_constraints:
        return float(np.max(np.abs(grad))), 0.0
    x, uFv = xs.reshape(-1), u_follower.reshape(-1)
    GF = dynamics.prediction[2]
    rows = StageRows.of(model, n, mF, T)
    g = rows.C_x @ x + rows.C_u @ uFv - rows.d
    feas = float(np.max(np.where(rows.equality, np.abs(g), np.maximum(g, 0.0)), initial=0.0))
    J = rows.C_x @ GF + rows.C_u
    scale = 1.0 + np.abs(rows.d) + np.abs(rows.C_u).sum(axis=1) * float(np.abs(uFv).max())
    active = rows.equality | (g >= -ACTIVE_RTOL * scale)
    if not np.any(active):
        return float(np.max(np.abs(grad))), feas
    Ja = J[active].T
    lower = np.where(rows.equality[active], -np.inf, 0.0)
    lam = scipy.optimize.lsq_linear(Ja, -grad, bounds=(lower, np.inf)).x
    return float(np.max(np.abs(grad + Ja @ lam))), feas


@dataclass
class QPSystem:
    r"""A player's QP in stacked sparse form (numpy/scipy), for polishing and checks.

    .. math::

        \min_z \tfrac12 z^\top P z \quad\text{s.t.}\quad E z = e,\ G z \le h,

    for the leader (:func:`leader_system`) over
    :math:`z = [\mathbf x; \mathbf u^L; \mathbf u^F; \boldsymbol\lambda; \boldsymbol\nu]`
    (t-major blocks): the dynamics, the belief's equality rows and the
    stationarity of its Lagrangian are in :math:`E z = e`, the leader's rows
    in :math:`G z \le h` (its equality rows in :math:`E`); for the follower
    (:func:`follower_system`) over :math:`z = [\mathbf x; \mathbf u^F]`.
    The first n rows of :math:`E z = e` are :math:`x_0 = \xi`.

    Attributes
    ----------
    P, E, G : scipy.sparse matrix
    e, h : ndarray
    offsets : dict of str to slice
        Where ``x``, ``u_leader``, ``u_follower``, ``lam``, ``nu`` sit in ``z``.
    factors : dict
        Sparse LU factors of the KKT matrices already met, by active set
        (re-solves of the same system reuse them).
    schur : dict
        ``"polish"``: the :class:`SchurPolish` of a re-used system (or None when
        it does not apply), shared like ``factors``.
    base_solution : ndarray or None
        :math:`z` of the equality-only QP for this right-hand side (per instance).
    """

    P: Any
    E: Any
    e: FloatArray
    G: Any
    h: FloatArray
    offsets: dict[str, slice]
    factors: dict[bytes, Any] = field(default_factory=dict)
    schur: dict[str, Any] = field(default_factory=dict)
    base_solution: FloatArray | None = None

    def with_x0(self, x0: FloatArray) -> QPSystem:
        """The same system from another initial state (factors shared)."""
        e = self.e.copy()
        e[:x0.size] = x0
        return QPSystem(self.P, self.E, e, self.G, self.h, self.offsets, self.factors,
                        self.schur)


class _Triplets:
    """COO triplets of a sparse matrix assembled block by block (rows counted for E)."""

    def __init__(self) -> None:
        self.rows: list[NDArray[np.int_]] = []
        self.cols: list[NDArray[np.int_]] = []
        self.vals: list[FloatArray] = []
        self.count = 0
        self.rhs: list[FloatArray] = []

    def row(self, count: int, rhs: FloatArray | None = None) -> int:
        """Open ``count`` new rows with right-hand side ``rhs`` (zeros); return the first."""
        first = self.count
        self.count += count
        self.rhs.append(np.zeros(count) if rhs is None else np.asarray(rhs, dtype=float))
        return first

    def add(self, r: int, c: int, block: FloatArray) -> None:
        """Place ``block`` with its top-left corner at (r, c)."""
        self.add_many(np.array([r]), np.array([c]), np.atleast_2d(block)[None])

    def add_many(self, r: NDArray[np.int_], c: NDArray[np.int_], blocks: FloatArray) -> None:
        """Place ``blocks[k]`` (K, a, b) at (r[k], c[k]) for every k, vectorized."""
        K, a, b = blocks.shape
        rows = np.broadcast_to(r[:, None, None] + np.arange(a)[None, :, None], blocks.shape)
        cols = np.broadcast_to(c[:, None, None] + np.arange(b)[None, None, :], blocks.shape)
        keep = blocks != 0
        self.rows.append(rows[keep])
        self.cols.append(cols[keep])
        self.vals.append(blocks[keep])

    def rows_per_step(self, T: int, count: int, rhs: FloatArray | None = None
                      ) -> NDArray[np.int_]:
        """Open ``count`` rows for each of T steps (rhs (T, count) or zeros); first rows."""
        first = self.row(T * count, None if rhs is None else np.asarray(rhs).reshape(-1))
        return first + count * np.arange(T)

    def matrix(self, cols: int, rows: int | None = None) -> Any:
        import scipy.sparse

        shape = (self.count if rows is None else rows, cols)
        if not self.vals:
            return scipy.sparse.csc_matrix(shape)
        return scipy.sparse.csc_matrix(
            (np.concatenate(self.vals), (np.concatenate(self.rows), np.concatenate(self.cols))),
            shape=shape)


def _layout(sizes: dict[str, int]) -> tuple[dict[str, slice], int]:
    offsets, at = {}, 0
    for key, size in sizes.items():
        offsets[key] = slice(at, at + size)
        at += size
    return offsets, at


def _finish_system(E: _Triplets, model: PlayerModel, cost: QuadraticCost, n: int, T: int,
                   ox: int, ou: int, total: int, offsets: dict[str, slice]) -> QPSystem:
    """Add a player's own rows (equalities to E, inequalities to G) and its cost as P."""
    m = cost.R.shape[0]
    rows = StageRows.of(model, n, m, T)
    G = _Triplets()
    eq, ineq = rows.equality, ~rows.equality
    if np.any(eq):
        first = E.row(int(eq.sum()), rows.d[eq])
        E.add(first, ox, rows.C_x[eq])
        E.add(first, ou, rows.C_u[eq])
    if np.any(ineq):
        G.add(0, ox, rows.C_x[ineq])
        G.add(0, ou, rows.C_u[ineq])
    P = _Triplets()
    steps = np.arange(T)
    P.add_many(ox + steps * n, ox + steps * n, np.broadcast_to(2.0 * cost.Q, (T, n, n)))
    P.add_many(ou + steps * m, ou + steps * m, np.broadcast_to(2.0 * cost.R, (T, m, m)))
    P.add(ox + T * n, ox + T * n, 2.0 * cost.Q_terminal)
    return QPSystem(P=P.matrix(total, total), E=E.matrix(total), e=np.concatenate(E.rhs),
                    G=G.matrix(total, int(ineq.sum())), h=rows.d[ineq], offsets=offsets)


def _add_dynamics(E: _Triplets, dyn: Dynamics, x0: FloatArray, ox: int,
                  inputs: list[tuple[int, FloatArray]], drive: FloatArray | None) -> None:
    r""":math:`x_0 = \xi` and :math:`x_{t+1} - A_t x_t - \sum B_t u_t = \mathrm{drive}_t`."""
    T, n = dyn.horizon, dyn.A.shape[1]
    steps = np.arange(T)
    eyes = np.broadcast_to(np.eye(n), (T, n, n))
    E.add(E.row(n, x0), ox, np.eye(n))
    r = E.rows_per_step(T, n, drive)
    E.add_many(r, ox + (steps + 1) * n, eyes)
    E.add_many(r, ox + steps * n, -dyn.A)
    for ou, B in inputs:
        E.add_many(r, ou + steps * B.shape[2], -B)


def leader_system(dyn: Dynamics, leader: PlayerModel, belief: PlayerModel,
                  x0: FloatArray) -> QPSystem:
    r"""Assemble the leader's QP (belief KKT substituted) as a :class:`QPSystem`.

    Follower stationarity with :math:`\lambda_{t+1}` the multiplier of the
    dynamics at step t and :math:`\nu_t` of its equality rows:

    .. math::

        2 R u^F_t + B^{F\top}_t \lambda_{t+1} + C_u^\top \nu_t = 0,\quad
        2 Q x_t - \lambda_t + A_t^\top \lambda_{t+1} + C_x^\top \nu_t = 0\ (t \ge 1),\quad
        2 Q_T x_T - \lambda_T = 0.
    """
    lcost, bcost = _quadratic_of(leader, "leader"), _quadratic_of(belief, "belief")
    T, n = dyn.horizon, dyn.A.shape[1]
    mL, mF = dyn.B_leader.shape[2], dyn.B_follower.shape[2]
    eqs = [c for c in belief.linear_constraints if c.equality]
    Cx = np.vstack([c.state_matrix(n) for c in eqs]) if eqs else np.zeros((0, n))
    Cu = np.vstack([c.C_u for c in eqs]) if eqs else np.zeros((0, mF))
    d = np.concatenate([c.d for c in eqs]) if eqs else np.zeros(0)
    q = Cu.shape[0]
    offsets, total = _layout({"x": n * (T + 1), "u_leader": mL * T, "u_follower": mF * T,
                              "lam": n * T, "nu": q * T})
    ox, oL, oF = offsets["x"].start, offsets["u_leader"].start, offsets["u_follower"].start
    olam, onu = offsets["lam"].start, offsets["nu"].start
    E = _Triplets()
    _add_dynamics(E, dyn, x0, ox, [(oL, dyn.B_leader), (oF, dyn.B_follower)], None)
    steps = np.arange(T)

    def stack(block: FloatArray, count: int = T) -> FloatArray:
        return np.broadcast_to(block, (count, *block.shape))

    if q:
        r = E.rows_per_step(T, q, np.tile(d, T))
        E.add_many(r, ox + steps * n, stack(Cx))
        E.add_many(r, oF + steps * mF, stack(Cu))
    r = E.rows_per_step(T, mF)  # stationarity in u^F_t
    E.add_many(r, oF + steps * mF, stack(2.0 * bcost.R))
    E.add_many(r, olam + steps * n, np.transpose(dyn.B_follower, (0, 2, 1)))
    if q:
        E.add_many(r, onu + steps * q, stack(Cu.T))
    if T >= 2:  # stationarity in x_t, t = 1..T-1
        later = steps[1:]
        r = E.rows_per_step(T - 1, n)
        E.add_many(r, ox + later * n, stack(2.0 * bcost.Q, T - 1))
        E.add_many(r, olam + (later - 1) * n, stack(-np.eye(n), T - 1))
        E.add_many(r, olam + later * n, np.transpose(dyn.A[1:], (0, 2, 1)))
        if q:
            E.add_many(r, onu + later * q, stack(Cx.T, T - 1))
    r0 = E.row(n)
    E.add(r0, ox + T * n, 2.0 * bcost.Q_terminal)
    E.add(r0, olam + (T - 1) * n, -np.eye(n))
    return _finish_system(E, leader, lcost, n, T, ox, oL, total, offsets)


def follower_system(dyn: Dynamics, follower: PlayerModel, u_leader: FloatArray,
                    x0: FloatArray) -> QPSystem:
    """Assemble the follower's QP at a fixed leader plan as a :class:`QPSystem`."""
    cost = _quadratic_of(follower, "follower")
    T, n, mF = dyn.horizon, dyn.A.shape[1], dyn.B_follower.shape[2]
    offsets, total = _layout({"x": n * (T + 1), "u_follower": mF * T})
    E = _Triplets()
    drive = np.einsum("tij,tj->ti", dyn.B_leader, u_leader)
    _add_dynamics(E, dyn, x0, 0, [(offsets["u_follower"].start, dyn.B_follower)], drive)
    return _finish_system(E, follower, cost, n, T, 0, offsets["u_follower"].start, total,
                          offsets)


class SchurPolish:
    r"""Equality-constrained solves of one system by a Schur complement on the active rows.

    With :math:`K_0 = [[P, E^\top], [E, 0]]` (factorized once) and
    :math:`\hat G = [G, 0]`, the KKT system of the active set :math:`\mathcal A`,
    :math:`[[K_0, \hat G_{\mathcal A}^\top], [\hat G_{\mathcal A}, 0]]`, is solved as

    .. math::

        w_0 = K_0^{-1} [0; e],\quad W = K_0^{-1} \hat G^\top,\quad
        (\hat G_{\mathcal A} W_{\mathcal A})\, \mu = \hat G_{\mathcal A} w_0 - h_{\mathcal A},
        \quad z = w_0 - W_{\mathcal A} \mu,

    a dense :math:`|\mathcal A| \times |\mathcal A|` solve (the Schur
    complement is symmetric positive definite for independent active rows).
    The columns of W (their z part) are computed on first use and kept, so a
    re-solve from a new :math:`x_0` with a new active set costs one
    back-substitution plus the columns of rows never active before, instead of a
    new sparse LU of the whole KKT matrix.  Exact linear algebra: the same
    solution as the direct LU of :func:`_equality_qp` up to rounding.
    """

    def __init__(self, system: QPSystem, lu: Any) -> None:
        self.lu = lu
        self.nz = system.P.shape[0]
        self.size = self.nz + system.E.shape[0]
        self.G = system.G.tocsr()
        self.columns = np.empty((self.nz, self.G.shape[0]))
        self.known = np.zeros(self.G.shape[0], dtype=bool)

    @classmethod
    def of(cls, system: QPSystem) -> SchurPolish | None:
        """Factorize :math:`K_0` of ``system``; None if too large or singular."""
        import scipy.sparse
        import scipy.sparse.linalg

        if system.P.shape[0] * system.G.shape[0] > SCHUR_MAX_ENTRIES:
            return None
        K0 = scipy.sparse.bmat([[system.P, system.E.T], [system.E, None]], format="csc")
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", scipy.sparse.linalg.MatrixRankWarning)
                return cls(system, scipy.sparse.linalg.splu(K0))
        except RuntimeError:  # singular K0 (dependent equality rows): keep the direct LU
            return None

    def solve(self, system: QPSystem, active: NDArray[np.bool_]
              ) -> tuple[FloatArray, FloatArray] | None:
        """(z, multipliers of the active rows), or None for a doubtful Schur complement.

        None when it is singular or ill-conditioned (Cholesky pivot ratio below
        :data:`SCHUR_MIN_PIVOT`); the caller then factorizes the KKT matrix directly.
        """
        import scipy.linalg

        if system.base_solution is None:
            w0 = self.lu.solve(np.concatenate([np.zeros(self.nz), system.e]))
            system.base_solution = w0[:self.nz]
        z0 = system.base_solution
        rows = np.flatnonzero(active)
        if rows.size == 0:
            return z0.copy(), np.zeros(0)
        new = rows[~self.known[rows]]
        if new.size:
            rhs = np.zeros((self.size, new.size))
            rhs[:self.nz] = self.G[new].T.toarray()
            self.columns[:, new] = self.lu.solve(rhs)[:self.nz]
            self.known[new] = True
        W = self.columns[:, rows]
        GA = self.G[rows]
        S = GA @ W
        try:
            factor = scipy.linalg.cho_factor(0.5 * (S + S.T))
        except np.linalg.LinAlgError:  # dependent active rows: a degenerate active set
            return None
        pivots = np.abs(np.diag(factor[0]))
        if pivots.min() <= SCHUR_MIN_PIVOT * pivots.max():
            return None  # nearly dependent rows: leave it to the direct LU
        mu = scipy.linalg.cho_solve(factor, GA @ z0 - system.h[rows])
        z = z0 - W @ mu
        if not (np.all(np.isfinite(z)) and np.all(np.isfinite(mu))):
            return None
        return z, mu


def _schur_polish(system: QPSystem) -> SchurPolish | None:
    """The system's :class:`SchurPolish`, built once it is re-used (one LU met before).

    A system polished only once keeps the single direct LU of its active set
    (what a first solve costs); from the second active set on, factorizing
    :math:`K_0` once is cheaper than one LU per active set.
    """
    if "polish" not in system.schur and system.factors:
        system.schur["polish"] = SchurPolish.of(system)
    return system.schur.get("polish")


def _equality_qp(system: QPSystem, active: NDArray[np.bool_]
                 ) -> tuple[FloatArray, FloatArray] | None:
    """Solve the QP with the rows ``active`` of G as equalities: (z, their multipliers)."""
    import scipy.sparse
    import scipy.sparse.linalg

    nE, nz = system.E.shape[0], system.P.shape[0]
    key = np.packbits(active).tobytes() + active.size.to_bytes(8, "little")
    if key not in system.factors:
        schur = _schur_polish(system)
        solved = None if schur is None else schur.solve(system, active)
        if solved is not None:
            return solved
        # The direct LU: a system's first active set, or a doubtful Schur complement.
        GA = system.G[np.flatnonzero(active)]
        K = scipy.sparse.bmat([[system.P, system.E.T, GA.T], [system.E, None, None],
                               [GA, None, None]], format="csc")
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", scipy.sparse.linalg.MatrixRankWarning)
                factor = scipy.sparse.linalg.splu(K)
        except RuntimeError:  # singular KKT matrix: a degenerate active set
            factor = None
        if len(system.factors) >= FACTORS_PER_SYSTEM:
            system.factors.pop(next(iter(system.factors)))
        system.factors[key] = factor
    factor = system.factors[key]
    if factor is None:
        return None
    sol = factor.solve(np.concatenate([np.zeros(nz), system.e, system.h[active]]))
    if not np.all(np.isfinite(sol)):
        return None
    return sol[:nz], sol[nz + nE:]


def _active_set_loop(system: QPSystem, active: NDArray[np.bool_],
                     tol: FloatArray) -> FloatArray | None:
    r"""Primal active-set corrections from ``active``: the verified solution, or None.

    ``tol``: the violation each row of :math:`G z \le h` may show, per row.
    """
    for _ in range(POLISH_ITERATIONS):
        solved = _equality_qp(system, active)
        if solved is None:
            return None
        zp, mu = solved
        violated = system.G @ zp - system.h > tol
        negative = np.zeros_like(active)
        negative[np.flatnonzero(active)] = mu < -1e-8 * (1.0 + float(np.abs(mu).max(initial=0)))
        if not violated.any() and not negative.any():
            return zp
        active = (active | violated) & ~negative
    return None


_SYSTEMS: OrderedDict[bytes, QPSystem] = OrderedDict()


def _data_key(*parts: Any) -> bytes:
    """A digest of arrays (and hashable structure) that identifies a system's data."""
    h = hashlib.blake2b(digest_size=20)
    for part in parts:
        if isinstance(part, np.ndarray):
            h.update(repr((part.shape, part.dtype.str)).encode())
            h.update(np.ascontiguousarray(part).tobytes())
        else:
            h.update(repr(part).encode())
    return h.digest()


def _model_data(model: PlayerModel) -> list[Any]:
    cost = _quadratic_of(model, "model")
    parts: list[Any] = [cost.Q, cost.R, cost.Q_terminal, model.u_lower, model.u_upper]
    for c in model.linear_constraints:
        parts += [c.C_u, c.d, c.C_x, c.equality]
    return parts


def cached_leader_system(dyn: Dynamics, leader: PlayerModel, belief: PlayerModel,
                         x0: FloatArray) -> QPSystem:
    """:func:`leader_system`, reused (with its LU factors) while the data are unchanged."""
    key = _data_key(dyn.A, dyn.B_leader, dyn.B_follower, *_model_data(leader),
                    *_model_data(belief))
    with _CACHE_LOCK:
        system = _SYSTEMS.get(key)
        if system is None:
            system = _SYSTEMS[key] = leader_system(dyn, leader, belief, x0)
            while len(_SYSTEMS) > SYSTEM_CACHE_SIZE:
                _SYSTEMS.popitem(last=False)
        _SYSTEMS.move_to_end(key)
    return system.with_x0(x0)


def polish_system(system: QPSystem, z: FloatArray) -> FloatArray | None:
    r"""Active-set refinement of an interior-point solution ``z`` (as OSQP's polish).

    The rows of :math:`G z \le h` whose slack is below :data:`POLISH_ACTIVE_RTOL`
    (relative) are taken as active and the equality-constrained QP is solved
    exactly by a sparse LU of its KKT matrix
    :math:`[[P, E^\top, G_A^\top], [E, 0, 0], [G_A, 0, 0]]`.  A few primal
    active-set corrections follow when the guess is off (violated rows join the
    set, rows with negative multipliers leave it; :data:`POLISH_ITERATIONS` at
    most), so that even an interior-point solution that could not resolve a
    tiny bound is corrected.  The result is kept only if it is feasible, the
    multipliers of the active rows are :math:`\ge 0` and the objective is not
    worse than at ``z``.

    Returns
    -------
    ndarray or None
        The polished ``z``, or None when no verified active set was found.
    """
    if system.G.shape[0] == 0:
        return None
    row_scale = np.abs(system.h) + abs(system.G) @ np.abs(z)
    scale = 1.0 + row_scale
    tol = 1e-9 * float(scale.max())
    # Violations are judged per row, relative to the row's own size (with a
    # floor of 1e-15 of the largest): one absolute tolerance would accept a
    # point outside a box much smaller than it (bounds ~1e-10 on the controls of
    # a unit-scale state).
    row_tol = 1e-9 * row_scale + 1e-15 * float(scale.max())
    guess = system.h - system.G @ z <= POLISH_ACTIVE_RTOL * scale
    # From the slack-based guess, else (a degenerate guess, e.g. both sides of a
    # tiny box) from the empty set.
    for start in (guess, np.zeros_like(guess)):
        found = _active_set_loop(system, start, row_tol)
        if found is not None:
            break
    else:
        return None
    zp = found
    if np.max(np.abs(system.E @ zp - system.e), initial=0.0) > tol:
        return None
    before, after = float(z @ (system.P @ z)), float(zp @ (system.P @ zp))
    return zp if after <= before * (1.0 + 1e-9) + 1e-12 * tol else None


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


_CACHE: OrderedDict[tuple[Any, ...], CompiledQP] = OrderedDict()
_CACHE_LOCK = threading.Lock()


def _cached(key: tuple[Any, ...], build: Callable[[], CompiledQP]) -> tuple[CompiledQP, bool]:
    """The compiled problem for ``key`` (built on a miss) and whether it was cached."""
    with _CACHE_LOCK:
        hit = _CACHE.get(key)
        if hit is not None:
            _CACHE.move_to_end(key)
            return hit, True
        compiled = build()
        if not compiled.problem.is_dpp():
            raise BackendError(f"internal error: the qp problem {key[0]!r} is not DPP")
        _CACHE[key] = compiled
        while len(_CACHE) > CACHE_SIZE:
            _CACHE.popitem(last=False)
        return compiled, False


def clear_cache() -> None:
    """Drop every compiled problem and assembled system (the next solves recompile)."""
    with _CACHE_LOCK:
        _CACHE.clear()
        _SYSTEMS.clear()
        _RESPONSE_MAPS.clear()


def _pattern(model: PlayerModel, m: int) -> tuple[Any, ...]:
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


def _dynamics_values(dyn: Dynamics, names: dict[str, FloatArray]) -> dict[str, FloatArray]:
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


def _own_values(model: PlayerModel, m: int, T: int, prefix: str) -> dict[str, FloatArray]:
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


def _cost_objective(cp: Any, params: dict[str, Any], X: Any, U: Any, T: int, n: int) -> Any:
    r"""``sum_squares(S_Q X[:, :T]) + sum_squares(S_R U) + sum_squares(S_QT x_T)`` (DPP)."""
    params["SQ"] = cp.Parameter((n, n), name="SQ")
    params["SR"] = cp.Parameter((U.shape[0], U.shape[0]), name="SR")
    params["SQT"] = cp.Parameter((n, n), name="SQT")
    return (cp.sum_squares(params["SQ"] @ X[:, :T]) + cp.sum_squares(params["SR"] @ U)
            + cp.sum_squares(params["SQT"] @ X[:, T]))


def _cost_values(cost: QuadraticCost) -> dict[str, FloatArray]:
    return {"SQ": psd_sqrt(cost.Q), "SR": psd_sqrt(cost.R), "SQT": psd_sqrt(cost.Q_terminal)}


def _belief_pattern(model: PlayerModel) -> tuple[tuple[int, bool], ...]:
    """The equality rows of a belief: (rows, has a state term) per LinearConstraint."""
    return tuple((c.rows, c.C_x is not None) for c in model.linear_constraints if c.equality)


def _build_leader(n: int, mL: int, mF: int, T: int, time_varying: bool,
                  pattern: tuple[Any, ...], belief_pattern: tuple[Any, ...]) -> CompiledQP:
    """The leader's QP with the belief's optimality conditions as constraints (module doc)."""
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
    cons.append(2.0 * params["QTb"] @ X[:, T] - Lam[:, T - 1] == 0)
    cons += _own_constraints(cp, params, X, UL, T, pattern, "L")
    objective = _cost_objective(cp, params, X, UL, T, n)
    problem = cp.Problem(cp.Minimize(objective), cons)
    return CompiledQP(problem, params, variables)


def _belief_values(model: PlayerModel, T: int) -> dict[str, FloatArray]:
    """Parameter values of the belief in :func:`_build_leader`."""
    cost = _quadratic_of(model, "belief")
    values = {"Qb": cost.Q, "Rb": cost.R, "QTb": cost.Q_terminal}
    eqs = [c for c in model.linear_constraints if c.equality]
    for k, con in enumerate(eqs):
        values[f"bCu{k}"] = con.C_u
        values[f"bd{k}"] = np.repeat(con.d[:, None], T, axis=1)
        if con.C_x is not None:
            values[f"bCx{k}"] = con.C_x
    return values


def _build_follower(n: int, mF: int, T: int, time_varying: bool,
                    pattern: tuple[Any, ...]) -> CompiledQP:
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
    objective = _cost_objective(cp, params, X, UF, T, n)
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
class _Solved:
    """What :func:`_run_polished` found: status, variable values, the polished z."""

    status: Status
    raw: str
    info: dict[str, Any]
    values: dict[str, Any]
    polished: FloatArray | None


def _run_polished(compiled: CompiledQP, options: dict[str, Any],
                  refine: Callable[[dict[str, Any]], FloatArray | None] | None) -> _Solved:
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
            return _Solved(status, raw, total, values, better)
        if raw != "optimal" or not solved:
            continue  # screening failed: solve again at the full settings
    raise AssertionError("unreachable: the last pass always returns")  # pragma: no cover


# --------------------------------------------------------------------------
# The follower's constrained best response
# --------------------------------------------------------------------------

def _leader_plan(game: ConvexGame, u_leader: ArrayLike) -> FloatArray:
    try:
        uL = np.array(u_leader, dtype=float)
    except (TypeError, ValueError) as exc:
        raise GameError(f"u_leader must be numeric ({exc})") from None
    shape = (game.horizon, game.m_leader)
    if uL.size != shape[0] * shape[1] or uL.ndim > 2:
        raise GameError(f"u_leader has shape {uL.shape}, expected {shape}")
    uL = uL.reshape(shape)
    if not np.all(np.isfinite(uL)):
        raise GameError("u_leader has non-finite entries (NaN or inf)")
    return uL


def _follower_model(game: ConvexGame, follower: Any) -> PlayerModel:
    if isinstance(follower, QuadraticCost):
        follower = PlayerModel.from_quadratic(follower, "follower")
    model = game.check_belief(follower, "follower")
    _quadratic_of(model, "follower")
    return model


def _solve_follower(game: ConvexGame, dyn: Dynamics, model: PlayerModel, uL: FloatArray,
                    x0: FloatArray, options: dict[str, Any],
                    polish: bool = True) -> tuple[FloatArray, Status, str]:
    """The follower's QP at the plan ``uL``: (u_follower (T, m_F), status, raw status)."""
    cost = _quadratic_of(model, "follower")
    n, mF, T = game.n, game.m_follower, game.horizon
    pattern = _pattern(model, mF)
    compiled, _ = _cached(("follower", n, mF, T, dyn.time_varying, pattern),
                          lambda: _build_follower(n, mF, T, dyn.time_varying, pattern))
    drive = np.einsum("tij,tj->it", dyn.B_leader, uL)
    refine = None
    if polish and model.has_inequalities:
        system = follower_system(dyn, model, uL, x0)

        def refine(values: dict[str, Any]) -> FloatArray | None:
            return polish_system(system, np.concatenate(
                [np.asarray(values[k], dtype=float).T.ravel() for k in ("x", "u_follower")]))

    with compiled.lock:
        compiled.set(x0=x0, drive=drive, **_dynamics_values(dyn, {"BF": dyn.B_follower}),
                     **_cost_values(cost), **_own_values(model, mF, T, "F"))
        out = _run_polished(compiled, options, refine)
    value = out.values["u_follower"]
    if not out.status.ok or value is None:
        return (np.full((T, mF), np.nan),
                out.status if not out.status.ok else Status.SOLVER_ERROR, out.raw)
    uF = np.asarray(value, dtype=float).T.copy()
    if out.polished is not None:
        uF = out.polished[system.offsets["u_follower"]].reshape(T, mF)
    return uF, out.status, out.raw


def follower_response_qp(game: LQGame | ConvexGame, u_leader: ArrayLike, x0: ArrayLike,
                         follower: PlayerModel | QuadraticCost | None = None, *,
                         polish: bool = True, **options: Any) -> tuple[FloatArray, Status]:
    r"""The best response of a constrained quadratic follower to a whole leader plan.

    .. math::

        \min_{u^F}\ x_T^\top Q_T x_T + \sum_{t=0}^{T-1} x_t^\top Q x_t + u^{F\top}_t R u^F_t
        \quad\text{s.t.}\quad x_{t+1} = A_t x_t + B^L_t u^L_t + B^F_t u^F_t,\
        \underline u \le u^F_t \le \overline u,\ C_x x_t + C_u u^F_t \le d\ (= d),

    solved by cvxpy/Clarabel; DPP, with :math:`x_0`, the plan's drive
    :math:`B^L_t u^L_t`, the dynamics, weights and constraint data as
    Parameters, compiled once per structure and cached.

    Parameters
    ----------
    game : LQGame or ConvexGame
        Supplies the dynamics (and the default follower).
    u_leader : array_like, shape (T, m_L)
        The announced leader plan.
    x0 : array_like, shape (n,)
    follower : PlayerModel or QuadraticCost, optional
        The responding model; default the game's TRUE follower.  It needs
        ``quadratic`` set and only bounds / :class:`LinearConstraint` rows.
    polish : bool
        Refine the interior-point solution on its active set (:func:`polish_system`).
    **options
        Clarabel settings, passed through (see :data:`DEFAULT_SOLVER_OPTIONS`).

    Returns
    -------
    u_follower : ndarray, shape (T, m_F)
        NaN unless ``status.ok``.
    status : Status
        ``infeasible`` if the follower's constraints cannot be met (no exception).
    """
    convex, _ = as_convex(game)
    model = _follower_model(convex, follower)
    uL = _leader_plan(convex, u_leader)
    x0v = convex.check_x0(x0)
    uF, status, raw = _solve_follower(convex, Dynamics.of(convex), model, uL, x0v, options,
                                      polish)
    if not status.ok:
        warnings.warn(f"follower_response_qp: cvxpy/Clarabel status {raw!r}; returning NaNs",
                      RuntimeWarning, stacklevel=2)
    return uF, status


# --------------------------------------------------------------------------
# The backend
# --------------------------------------------------------------------------

def _true_response(game: ConvexGame, dyn: Dynamics, uL: FloatArray, x0: FloatArray,
                   options: dict[str, Any],
                   polish: bool) -> tuple[FloatArray, Status, str, str]:
    """The TRUE follower's BR to the plan: (u_follower, status, raw, method)."""
    model = game.follower
    if not model.has_constraints:
        assert model.quadratic is not None
        M = cached_response_map(dyn, model.quadratic)
        uF = (M @ np.concatenate([uL.reshape(-1), x0])).reshape(game.horizon, game.m_follower)
        return uF, Status.OPTIMAL, "closed_form", "riccati"
    uF, status, raw = _solve_follower(game, dyn, model, uL, x0, options, polish)
    return uF, status, raw, "qp"


def response_map(dyn: Dynamics, cost: QuadraticCost) -> FloatArray:
    r"""The unconstrained follower's BR as one matrix: :math:`\mathbf u^F = M [\mathbf u^L; x_0]`.

    The Riccati recursion of :func:`stackopt.backends.lq.follower_response_open_loop`
    (time-varying here) run on all of :math:`w = [\mathbf u^L; x_0]` at once: with
    the drive :math:`d_t = B^L_t u^L_t = D_t w` and :math:`s_t`, :math:`k_t` now
    matrices acting on :math:`w`,

    .. math::

        K_t = M_t^{-1} B_t^\top P_{t+1} A_t,\ M_t = R + B_t^\top P_{t+1} B_t,\
        k_t = M_t^{-1} B_t^\top (P_{t+1} D_t + s_{t+1}),\
        s_t = (A_t - B_t K_t)^\top (P_{t+1} D_t + s_{t+1}),

    :math:`P_t = Q + A_t^\top P_{t+1} (A_t - B_t K_t)`, :math:`P_T = Q_T`,
    :math:`s_T = 0`, and :math:`u^F_t = -K_t x_t - k_t`.  Costs one backward
    and one forward pass; re-solves then need one matrix-vector product.

    Returns
    -------
    ndarray, shape (m_F T, m_L T + n)
    """
    T, n = dyn.horizon, dyn.A.shape[1]
    mL, mF = dyn.B_leader.shape[2], dyn.B_follower.shape[2]
    N = mL * T + n
    D = np.zeros((T, n, N))
    for t in range(T):
        D[t, :, t * mL:(t + 1) * mL] = dyn.B_leader[t]
    P, s = cost.Q_terminal, np.zeros((n, N))
    K = np.empty((T, mF, n))
    k = np.empty((T, mF, N))
    for t in range(T - 1, -1, -1):
        A, B = dyn.A[t], dyn.B_follower[t]
        w = P @ D[t] + s
        sol = np.linalg.solve(cost.R + B.T @ P @ B, np.hstack([B.T @ P @ A, B.T @ w]))
        K[t], k[t] = sol[:, :n], sol[:, n:]
        closed = A - B @ K[t]
        s = closed.T @ w
        P = cost.Q + A.T @ P @ closed
        P = 0.5 * (P + P.T)
    out = np.empty((T, mF, N))
    x = np.zeros((n, N))
    x[:, mL * T:] = np.eye(n)
    for t in range(T):
        out[t] = -K[t] @ x - k[t]
        x = dyn.A[t] @ x + D[t] + dyn.B_follower[t] @ out[t]
    return out.reshape(T * mF, N)


_RESPONSE_MAPS: OrderedDict[bytes, FloatArray] = OrderedDict()


def cached_response_map(dyn: Dynamics, cost: QuadraticCost) -> FloatArray:
    """:func:`response_map`, reused while the dynamics and the cost are unchanged."""
    key = _data_key(dyn.A, dyn.B_leader, dyn.B_follower, cost.Q, cost.R, cost.Q_terminal)
    with _CACHE_LOCK:
        hit = _RESPONSE_MAPS.get(key)
        if hit is not None:
            _RESPONSE_MAPS.move_to_end(key)
            return hit
    M = response_map(dyn, cost)
    with _CACHE_LOCK:
        _RESPONSE_MAPS[key] = M
        while len(_RESPONSE_MAPS) > SYSTEM_CACHE_SIZE:
            _RESPONSE_MAPS.popitem(last=False)
    return M


def _failed(game: ConvexGame, status: Status, stats: SolverStats, why: str) -> Result:
    warnings.warn(f"qp backend: {why}; status {status.value}, returning NaNs",
                  RuntimeWarning, stacklevel=3)
    T, n = game.horizon, game.n
    nan = float("nan")
    return Result(x=np.full((T + 1, n), nan), u_leader=np.full((T, game.m_leader), nan),
                  u_follower=np.full((T, game.m_follower), nan), leader_cost=nan,
                  follower_cost=nan, status=status, info=OPEN_LOOP, stats=stats)


def solve_qp(game: LQGame | ConvexGame, x0: ArrayLike, *, belief: Any = None,
             polish: bool = True, tol: float = DEFAULT_TOL, **options: Any) -> Result:
    r"""Solve the open-loop game: the leader's QP with the belief's BR conditions substituted.

    Parameters
    ----------
    game : LQGame or ConvexGame
        Quadratic players; the leader may have bounds and linear rows, the
        TRUE follower too (its response is then :func:`follower_response_qp`).
    x0 : array_like, shape (n,)
    belief : QuadraticCost (LQGame) or PlayerModel (ConvexGame), optional
        The follower model the leader plans against (default: the true
        follower); quadratic, without inequality constraints.
    polish : bool
        Refine the interior-point solutions of constrained QPs on their active
        sets (:func:`polish_system`; kept only when it verifies), default True.
    **options
        Clarabel settings, passed through unchanged.

    Returns
    -------
    Result
        Realized, checked and graded by the shared pipeline
        (:func:`stackopt.play.realize_convex`, with ``tol``): the leader's
        plan is graded on Clarabel's status and, where the leader's problem is
        an unconstrained LQ OLSE, on ``leader_plan``; the TRUE follower's
        ``follower_stationarity`` is its KKT residual with bounded
        least-squares multipliers, relative to :math:`\max(1, |J^F|)`.
        ``stats.extra`` holds ``cached`` (no compilation), ``compilation_time``,
        the method of the true response, ``polished`` and, for a polished
        (constrained) QP, ``screening_fallback`` (the screening pass did not
        verify and the full-tolerance solve ran; ``iterations`` and
        ``solve_time`` then sum both passes).
    """
    convex, model = as_convex(game, belief)
    leader_cost_q = _quadratic_of(convex.leader, "leader")
    _quadratic_of(convex.follower, "follower")
    _check_substitutable(model, "belief" if belief is not None else
                         "belief (by default the true follower)")
    x0v = convex.check_x0(x0)
    start = time.perf_counter()
    dyn = Dynamics.of(convex)
    n, mL, mF, T = convex.n, convex.m_leader, convex.m_follower, convex.horizon
    pattern, bpattern = _pattern(convex.leader, mL), _belief_pattern(model)
    compiled, cached = _cached(
        ("leader", n, mL, mF, T, dyn.time_varying, pattern, bpattern),
        lambda: _build_leader(n, mL, mF, T, dyn.time_varying, pattern, bpattern))
    refine = None
    if polish and convex.leader.has_inequalities:
        system = cached_leader_system(dyn, convex.leader, model, x0v)

        def refine(values: dict[str, Any]) -> FloatArray | None:
            nus = [np.asarray(values[f"nu{k}"]) for k in range(len(bpattern))]
            return polish_system(system, np.concatenate(
                [np.asarray(values[k]).T.ravel() for k in ("x", "u_leader", "u_follower", "lam")]
                + ([np.vstack(nus).T.ravel()] if nus else [])))

    with compiled.lock:
        compiled.set(x0=x0v, **_dynamics_values(dyn, {"BL": dyn.B_leader, "BF": dyn.B_follower}),
                     **_belief_values(model, T), **_cost_values(leader_cost_q),
                     **_own_values(convex.leader, mL, T, "L"))
        out = _run_polished(compiled, options, refine)
    status, raw, values = out.status, out.raw, out.values
    stats = SolverStats("qp", method="belief_kkt_qp", raw_status=raw,
                        iterations=out.info.get("iterations"),
                        extra={"cached": cached, **out.info})
    if not status.ok or any(v is None for v in values.values()):
        stats.solve_time = time.perf_counter() - start
        return _failed(convex, status if not status.ok else Status.SOLVER_ERROR, stats,
                       f"leader QP status {raw!r}")
    uL = np.asarray(values["u_leader"], dtype=float).T.copy()
    x_pred = np.asarray(values["x"], dtype=float).T  # the states the leader plans on
    uF_pred = np.asarray(values["u_follower"], dtype=float).T.copy()
    polished = out.polished is not None
    if out.polished is not None:
        uL = out.polished[system.offsets["u_leader"]].reshape(T, mL)
        x_pred = out.polished[system.offsets["x"]].reshape(T + 1, n)
        uF_pred = out.polished[system.offsets["u_follower"]].reshape(T, mF)
    stats.extra.update(polished=polished)
    stats.solve_time = time.perf_counter() - start
    strategy = Strategy(OPEN_LOOP, stats, u_leader=uL, x=x_pred, u_follower=uF_pred,
                        status=status)

    def respond(u_leader: FloatArray, x0: FloatArray, guess: FloatArray | None
                ) -> tuple[FloatArray, FloatArray, Status, dict[str, float], dict[str, Any]]:
        uF, f_status, f_raw, f_method = _true_response(convex, dyn, u_leader, x0, options,
                                                       polish)
        report: dict[str, Any] = {"raw_status": f_raw, "method": f_method}
        if not f_status.ok:
            return np.zeros(0), uF, f_status, {}, report
        with np.errstate(all="ignore"):
            x = dyn.rollout(x0, u_leader, uF)
            stationarity, _ = follower_kkt_residual(dyn, convex.follower, x0, u_leader, uF)
            cost = abs(convex.follower_cost(x, u_leader, uF))
        return x, uF, f_status, {"follower_stationarity": stationarity / max(1.0, cost)}, report

    result = realize_convex(convex, x0v, strategy, model, respond, tol)
    result.stats.solve_time = time.perf_counter() - start
    return result


class QPBackend:
    """cvxpy/Clarabel backend: open-loop games with quadratic players (see the module doc)."""

    name = "qp"
    required_modules: tuple[str, ...] = ("cvxpy", "clarabel")
    extra = "qp"

    def accepts(self, game: Any, info: str) -> bool:
        """Open loop; an LQGame, or a ConvexGame of quadratic players with linear constraints.

        The players may have bounds and :class:`~stackopt.convex.LinearConstraint`
        rows, no callables.  The leader plans against the belief's affine BR, so
        a belief with inequality constraints is refused at solve time
        (GameError), while a TRUE follower with input limits is fine (its
        response is a QP).  A :class:`~stackopt.Bilevel` problem is accepted
        when its lower level is a QP with equality constraints only and a
        unique response, and its upper level a convex QP with linear
        constraints (:mod:`stackopt.backends.qp_bilevel`).
        """
        if info != OPEN_LOOP:
            return False
        if isinstance(game, LQGame):
            return True
        if isinstance(game, Bilevel):
            return self._bilevel_structure(game) is not None
        return isinstance(game, ConvexGame) and all(
            p.quadratic is not None and p.has_only_linear_constraints and not p.stage_varying
            for p in (game.leader, game.follower))

    def __init__(self) -> None:
        self._structures: weakref.WeakKeyDictionary[Bilevel, Any] = weakref.WeakKeyDictionary()

    def _bilevel_structure(self, problem: Bilevel) -> Any:
        """The substituted QP of a Bilevel problem (None outside the class), cached."""
        if problem not in self._structures:
            from . import qp_bilevel

            self._structures[problem] = (qp_bilevel.quadratic_structure(problem)
                                         if importlib.util.find_spec("casadi") else None)
        return self._structures[problem]

    def solve(self, game: Any, x0: ArrayLike | None, *, info: str = OPEN_LOOP,
              belief: Any = None, **options: Any) -> Result:
        """See :func:`solve_qp`; ``options``: ``polish`` and Clarabel settings.

        A :class:`~stackopt.Bilevel` problem is one convex QP: ``initial_guess``,
        ``starts`` and ``seed`` are accepted and have nothing to do.
        """
        if isinstance(game, Bilevel) and self.accepts(game, info):
            return self._solve_bilevel(game, x0, belief, options)
        if not self.accepts(game, info):
            raise GameError(
                f"the qp backend solves open-loop games with quadratic players and only "
                f"bounds / LinearConstraint rows; got a {type(game).__name__} with "
                f"info={info!r} (use backend='casadi' for general convex games, "
                f"backend='lq' for feedback)")
        import clarabel

        settings = tuple(k for k in dir(clarabel.DefaultSettings()) if not k.startswith("_"))
        check_options(self.name, {k: v for k, v in options.items() if k not in COMMON_OPTIONS},
                      ("polish", *settings))
        # Clarabel has no warm start; max_iter and verbose are Clarabel settings too.
        options.pop("warm_start", None)
        tol = check_tol(options.pop("tol", DEFAULT_TOL))
        if options.get("max_iter") is None:
            options.pop("max_iter", None)
        verbose = bool(options.get("verbose", False))
        if x0 is None:
            raise GameError(f"x0 must be numeric, got None (the initial state is required "
                            f"to solve a {type(game).__name__})")
        result = solve_qp(game, x0, belief=belief, tol=tol, **options)
        if verbose:
            print(result.summary())
        return result

    def _solve_bilevel(self, problem: Bilevel, x0: Any, belief: Any,
                       options: dict[str, Any]) -> Result:
        from . import qp_bilevel

        if x0 is not None or belief is not None:
            raise GameError("a Bilevel problem has no x0 and no belief")
        import clarabel

        settings = tuple(k for k in dir(clarabel.DefaultSettings()) if not k.startswith("_"))
        known = ("initial_guess", "starts", "seed", *settings)
        check_options(self.name, {k: v for k, v in options.items() if k not in COMMON_OPTIONS},
                      known)
        tol = check_tol(options.pop("tol", DEFAULT_TOL))
        verbose = bool(options.pop("verbose", False))
        if options.get("max_iter") is None:
            options.pop("max_iter", None)
        clarabel_opts = {k: v for k, v in options.items() if k in settings}
        if verbose:
            clarabel_opts["verbose"] = True
        result = qp_bilevel.solve_bilevel_qp(problem, self._bilevel_structure(problem), tol,
                                             clarabel_opts)
        if verbose:
            print(result.summary())
        return result


__all__ = ["STATUS_MAP", "CompiledQP", "Dynamics", "QPBackend", "QPSystem", "StageRows",
           "clear_cache", "follower_kkt_residual", "follower_response_qp", "follower_system",
           "leader_system", "map_status", "polish_system", "response_map", "solve_qp"]
