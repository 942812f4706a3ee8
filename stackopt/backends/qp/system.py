r"""QP backend, numerics: the game's data in numpy, the substituted KKT systems, the polish.

The numpy side of :mod:`stackopt.backends.qp.backend`: dynamics and stage rows of a
game, the sparse KKT system of the leader's QP with the belief's first-order
conditions substituted (:func:`leader_system`) and of the follower's own QP
(:func:`follower_system`), and the exact active-set polish of an
interior-point solution (:mod:`~stackopt.backends.qp.polish`).  No
cvxpy here.
"""

from __future__ import annotations

import functools
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.optimize
from numpy.typing import NDArray

from ...cache import LRUCache, digest
from ...exceptions import GameError
from ...games.convex import ConvexGame
from ...games.player import PlayerModel
from ...games.quadratic import QuadraticCost
from ...lq.rollout import follower_gradient, prediction_matrices, rollout
from ...residuals import relative

FloatArray = NDArray[np.float64]

#: How many assembled polish systems and response maps are kept: bounded, since the
#: LU factors a system keeps (:data:`~stackopt.backends.qp.polish.FACTORS_PER_SYSTEM`)
#: of a long horizon take megabytes.
SYSTEM_CACHE_SIZE = 8
#: Compiled DPP problems kept per backend instance (least recently used dropped first).
COMPILED_CACHE_SIZE = 32

#: A row counts as active in the follower's KKT check when its slack is below
#: this, relative to the scale of the row's data.
ACTIVE_RTOL = 1e-6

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
        """States (T+1, n) from ``x0`` under both plans (T, m), by lq.rollout."""
        return rollout(self.A, self.B_leader, self.B_follower, x0, u_leader, u_follower,
                       time_varying=True)

    def residual(self, x: FloatArray, u_leader: FloatArray, u_follower: FloatArray) -> float:
        r"""Max-abs of :math:`x_{t+1} - A_t x_t - B^L_t u^L_t - B^F_t u^F_t`, x (T+1, n)."""
        r = (x[1:] - np.einsum("tij,tj->ti", self.A, x[:-1])
             - np.einsum("tij,tj->ti", self.B_leader, u_leader)
             - np.einsum("tij,tj->ti", self.B_follower, u_follower))
        return float(np.max(np.abs(r)))

    def follower_gradient(self, cost: QuadraticCost, x: FloatArray,
                          u_follower: FloatArray) -> FloatArray:
        r"""Gradient of :math:`J^F` in the follower's controls, by the adjoint (lq.rollout).

        .. math::

            \partial J / \partial u^F_t = 2 (R u^F_t + B^{F\top}_t p_{t+1}),\quad
            p_t = Q x_t + A_t^\top p_{t+1},\ p_T = Q_T x_T.
        """
        return follower_gradient(self.A, self.B_follower, cost, x, u_follower,
                                 time_varying=True)

    @functools.cached_property
    def prediction(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        r"""Stacked :math:`\mathbf x = H x_0 + G^L \mathbf u^L + G^F \mathbf u^F`.

        Returns
        -------
        H : ndarray, shape (n(T+1), n)
        G_leader, G_follower : ndarray, shapes (n(T+1), m_L T) and (n(T+1), m_F T)
        """
        T = self.horizon
        H, GL = prediction_matrices(self.A, self.B_leader, T, time_varying=True)
        _, GF = prediction_matrices(self.A, self.B_follower, T, time_varying=True)
        return H, GL, GF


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


def quadratic_of(model: PlayerModel, name: str) -> QuadraticCost:
    """The quadratic cost of ``model``; a GameError naming ``name`` outside the qp class."""
    if model.quadratic is None:
        raise GameError(f"the qp backend needs a quadratic {name} (PlayerModel.from_quadratic); "
                        f"use backend='casadi' for general convex costs")
    if not model.has_only_linear_constraints:
        raise GameError(f"the qp backend accepts only bounds and LinearConstraint rows for the "
                        f"{name}, not callable inequalities/equalities; use backend='casadi'")
    return model.quadratic


def check_substitutable(model: PlayerModel, name: str) -> None:
    """Raise unless ``model`` is quadratic without inequalities (its BR is affine)."""
    quadratic_of(model, name)
    if model.has_inequalities:
        raise GameError(f"{name} has inequality constraints (bounds or rows): its best response "
                        f"is not affine; the qp backend substitutes only unconstrained or "
                        f"equality-constrained followers (use backend='casadi')")


def follower_stationarity(dynamics: Dynamics, model: PlayerModel, x0: FloatArray,
                          u_leader: FloatArray, u_follower: FloatArray) -> float:
    r"""A follower's first-order optimality at its response, re-checked in numpy, relative.

    The reduced gradient (by the adjoint, :meth:`Dynamics.follower_gradient`)
    is the sum of the follower's own term and the term through the states,

    .. math::

        g = 2 \bar R \mathbf u^F + 2 G^{F\top} \bar Q \mathbf x,

    and with the constraint Jacobian :math:`J = C_x G^F + C_u` the residual is
    :math:`e = g + J_{\mathcal A}^\top \lambda`, the multipliers of the active
    rows :math:`\mathcal A` (equalities free, inequalities :math:`\lambda \ge
    0`) found by bounded least squares: independent of the solver's own
    duals.  It is reported :func:`~stackopt.residuals.relative` to the three
    terms :math:`2 \bar R \mathbf u^F`, :math:`2 G^{F\top} \bar Q \mathbf x`
    and :math:`J_{\mathcal A}^\top \lambda` kept apart (the "relative" scaling
    of ``follower_stationarity``, as the LQ path's
    :func:`~stackopt.residuals.lq.follower_open_loop_residuals`), so an
    exact optimum, where they cancel, gives about the unit roundoff.

    Returns
    -------
    float
        :math:`\max|e|` over the largest entry of the terms.
    """
    cost = quadratic_of(model, "follower")
    T, n = dynamics.horizon, dynamics.A.shape[1]
    mF = dynamics.B_follower.shape[2]
    xs = dynamics.rollout(x0, u_leader, u_follower)
    grad = dynamics.follower_gradient(cost, xs, u_follower).reshape(-1)
    own = 2.0 * (u_follower @ cost.R.T).reshape(-1)
    through_states = grad - own
    if not model.has_constraints:
        return relative(grad, own, through_states)
    x, uFv = xs.reshape(-1), u_follower.reshape(-1)
    GF = dynamics.prediction[2]
    rows = StageRows.of(model, n, mF, T)
    g = rows.C_x @ x + rows.C_u @ uFv - rows.d
    J = rows.C_x @ GF + rows.C_u
    scale = 1.0 + np.abs(rows.d) + np.abs(rows.C_u).sum(axis=1) * float(np.abs(uFv).max())
    active = rows.equality | (g >= -ACTIVE_RTOL * scale)
    if not np.any(active):
        return relative(grad, own, through_states)
    Ja = J[active].T
    lower = np.where(rows.equality[active], -np.inf, 0.0)
    multiplier_term = Ja @ scipy.optimize.lsq_linear(Ja, -grad, bounds=(lower, np.inf)).x
    return relative(grad + multiplier_term, own, through_states, multiplier_term)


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
        ``"polish"``: the :class:`~stackopt.backends.qp.polish.SchurPolish` of a
        re-used system (or None when it does not apply), shared like ``factors``.
    base_solution : ndarray or None
        :math:`z` of the equality-only QP for this right-hand side (per instance).
    warm : dict
        ``"active"``: the active set of the last verified polish of this system
        (shared like ``factors``), where
        :func:`~stackopt.backends.qp.polish.warm_polish` starts.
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
    warm: dict[str, Any] = field(default_factory=dict)

    def with_x0(self, x0: FloatArray) -> QPSystem:
        """The same system from another initial state (factors shared)."""
        e = self.e.copy()
        e[:x0.size] = x0
        return QPSystem(self.P, self.E, e, self.G, self.h, self.offsets, self.factors,
                        self.schur, warm=self.warm)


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


def leader_system(dyn: Dynamics, leader: PlayerModel,
                  belief: PlayerModel | Sequence[PlayerModel], x0: FloatArray) -> QPSystem:
    r"""Assemble the leader's QP (belief KKT substituted) as a :class:`QPSystem`.

    Follower stationarity with :math:`\lambda_{t+1}` the multiplier of the
    dynamics at step t and :math:`\nu_t` of its equality rows:

    .. math::

        2 R u^F_t + B^{F\top}_t \lambda_{t+1} + C_u^\top \nu_t = 0,\quad
        2 Q x_t - \lambda_t + A_t^\top \lambda_{t+1} + C_x^\top \nu_t = 0\ (t \ge 1),\quad
        2 Q_T x_T - \lambda_T = 0.

    With a sequence of k believed followers, ``dyn.B_follower`` stacks their
    inputs (columns in the order of ``belief``) and every follower j has its
    own multipliers :math:`\lambda^j, \nu^j` and these rows with its own
    :math:`(Q^j, R^j, Q^j_T)` and :math:`B^j`, given the others' controls
    (they enter through the shared dynamics): the stacked KKT system of the
    followers' open-loop Nash equilibrium, linear in the plan and
    :math:`x_0`.  ``lam`` then holds :math:`\lambda^1, \dots, \lambda^k`
    one after the other (each t-major), ``nu`` likewise.
    """
    beliefs = tuple(belief) if isinstance(belief, Sequence) else (belief,)
    lcost = quadratic_of(leader, "leader")
    costs = [quadratic_of(b, "belief" if len(beliefs) == 1 else f"belief[{j}]")
             for j, b in enumerate(beliefs)]
    T, n = dyn.horizon, dyn.A.shape[1]
    mL, mF = dyn.B_leader.shape[2], dyn.B_follower.shape[2]
    ms = [c.R.shape[0] for c in costs]
    rows = [_equality_rows(b, n, m) for b, m in zip(beliefs, ms)]
    qs = [Cu.shape[0] for _, Cu, _ in rows]
    offsets, total = _layout({"x": n * (T + 1), "u_leader": mL * T, "u_follower": mF * T,
                              "lam": n * T * len(beliefs), "nu": sum(qs) * T})
    ox, oL, oF = offsets["x"].start, offsets["u_leader"].start, offsets["u_follower"].start
    E = _Triplets()
    _add_dynamics(E, dyn, x0, ox, [(oL, dyn.B_leader), (oF, dyn.B_follower)], None)
    col, olam, onu = 0, offsets["lam"].start, offsets["nu"].start
    for cost, (Cx, Cu, d), m, q in zip(costs, rows, ms, qs):
        B = dyn.B_follower[:, :, col:col + m]
        _add_stationarity(E, dyn.A, B, cost, (Cx, Cu, d), ox, oF + col, mF, olam, onu)
        col, olam, onu = col + m, olam + n * T, onu + q * T
    return _finish_system(E, leader, lcost, n, T, ox, oL, total, offsets)


def _equality_rows(model: PlayerModel, n: int, m: int
                   ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """A follower's equality rows :math:`C_x x_t + C_u u_t = d` (every stage), stacked."""
    eqs = [c for c in model.linear_constraints if c.equality]
    Cx = np.vstack([c.state_matrix(n) for c in eqs]) if eqs else np.zeros((0, n))
    Cu = np.vstack([c.C_u for c in eqs]) if eqs else np.zeros((0, m))
    d = np.concatenate([c.d for c in eqs]) if eqs else np.zeros(0)
    return Cx, Cu, d


def _add_stationarity(E: _Triplets, A: FloatArray, B: FloatArray, cost: QuadraticCost,
                      equalities: tuple[FloatArray, FloatArray, FloatArray], ox: int, ou: int,
                      stride: int, olam: int, onu: int) -> None:
    r"""One follower's equality rows and Lagrangian stationarity (:func:`leader_system`).

    Its control at step t sits at ``ou + t * stride`` (the stacked followers'
    controls have stride :math:`\sum_j m_j`), its multipliers
    :math:`\lambda_{t+1}, \nu_t` at ``olam + t n``, ``onu + t q``.
    """
    T, n, m = A.shape[0], A.shape[1], B.shape[2]
    Cx, Cu, d = equalities
    q = Cu.shape[0]
    steps = np.arange(T)

    def stack(block: FloatArray, count: int = T) -> FloatArray:
        return np.broadcast_to(block, (count, *block.shape))

    if q:
        r = E.rows_per_step(T, q, np.tile(d, T))
        E.add_many(r, ox + steps * n, stack(Cx))
        E.add_many(r, ou + steps * stride, stack(Cu))
    r = E.rows_per_step(T, m)  # stationarity in u_t
    E.add_many(r, ou + steps * stride, stack(2.0 * cost.R))
    E.add_many(r, olam + steps * n, np.transpose(B, (0, 2, 1)))
    if q:
        E.add_many(r, onu + steps * q, stack(Cu.T))
    if T >= 2:  # stationarity in x_t, t = 1..T-1
        later = steps[1:]
        r = E.rows_per_step(T - 1, n)
        E.add_many(r, ox + later * n, stack(2.0 * cost.Q, T - 1))
        E.add_many(r, olam + (later - 1) * n, stack(-np.eye(n), T - 1))
        E.add_many(r, olam + later * n, np.transpose(A[1:], (0, 2, 1)))
        if q:
            E.add_many(r, onu + later * q, stack(Cx.T, T - 1))
    r0 = E.row(n)
    E.add(r0, ox + T * n, 2.0 * cost.Q_terminal)
    E.add(r0, olam + (T - 1) * n, -np.eye(n))


def follower_system(dyn: Dynamics, follower: PlayerModel, u_leader: FloatArray,
                    x0: FloatArray) -> QPSystem:
    """Assemble the follower's QP at a fixed leader plan as a :class:`QPSystem`."""
    cost = quadratic_of(follower, "follower")
    T, n, mF = dyn.horizon, dyn.A.shape[1], dyn.B_follower.shape[2]
    offsets, total = _layout({"x": n * (T + 1), "u_follower": mF * T})
    E = _Triplets()
    drive = np.einsum("tij,tj->ti", dyn.B_leader, u_leader)
    _add_dynamics(E, dyn, x0, 0, [(offsets["u_follower"].start, dyn.B_follower)], drive)
    return _finish_system(E, follower, cost, n, T, 0, offsets["u_follower"].start, total,
                          offsets)


class QPCaches:
    """The qp backend's caches, owned by a backend instance (``QPBackend.caches``).

    ``compiled``: the DPP problems by structure (:data:`COMPILED_CACHE_SIZE`);
    ``systems``: the leaders' KKT systems with their factors, by data; and
    ``response_maps``: the unconstrained followers' response maps, by data
    (:data:`SYSTEM_CACHE_SIZE` each).  One lock guards the three.
    """

    def __init__(self) -> None:
        lock = threading.RLock()
        self.compiled: LRUCache[Any] = LRUCache(COMPILED_CACHE_SIZE, lock)
        self.systems: LRUCache[QPSystem] = LRUCache(SYSTEM_CACHE_SIZE, lock)
        self.response_maps: LRUCache[FloatArray] = LRUCache(SYSTEM_CACHE_SIZE, lock)
        self.lock = lock

    def clear(self) -> None:
        """Forget every compiled problem, system and response map."""
        with self.lock:
            for cache in (self.compiled, self.systems, self.response_maps):
                cache.clear()




def _model_data(model: PlayerModel) -> list[Any]:
    cost = quadratic_of(model, "model")
    parts: list[Any] = [cost.Q, cost.R, cost.Q_terminal, model.u_lower, model.u_upper]
    for c in model.linear_constraints:
        parts += [c.C_u, c.d, c.C_x, c.equality]
    return parts


def cached_leader_system(caches: QPCaches, dyn: Dynamics, leader: PlayerModel,
                         belief: PlayerModel, x0: FloatArray) -> QPSystem:
    """:func:`leader_system`, reused (with its LU factors) while the data are unchanged."""
    key = digest(dyn.A, dyn.B_leader, dyn.B_follower, *_model_data(leader),
                    *_model_data(belief))
    with caches.lock:
        system, _ = caches.systems.get_or_build(
            key, lambda: leader_system(dyn, leader, belief, x0))
        return system.with_x0(x0)


__all__ = ["ACTIVE_RTOL", "COMPILED_CACHE_SIZE", "Dynamics", "QPCaches", "QPSystem",
           "SYSTEM_CACHE_SIZE", "StageRows", "cached_leader_system", "check_substitutable",
           "follower_stationarity", "follower_system", "leader_system",
           "psd_sqrt", "quadratic_of"]
