r"""Counterexample search: belief pairs :math:`(b^1, b^2)` that beat the true BR :math:`b^\star`.

The paper's Problem 1 asks whether believing the true follower best response
gives the leader its least realized cost

.. math::

    J(b^1, b^2) = J^L_{0:\tau-1}(b^1) + J^L_{\tau:T}(b^2),

the follower always playing its TRUE best response (the semantics of
:func:`stackopt.simulate_belief_update`).  This module searches a *belief
family* for the pair that minimizes :math:`J`:

* a :class:`FiniteFamily` (a list of follower models): all pairs;
* a continuous family :math:`\theta \mapsto (Q^F(\theta), R^F(\theta))`,
  positive (semi)definite by construction (:class:`DiagonalFamily`,
  :class:`CholeskyFamily`, or a user-defined :class:`ParametricFamily`):
  multi-start L-BFGS-B with EXACT gradients, obtained by CasADi algorithmic
  differentiation through a symbolic copy of the LQ solution maps (the OLSE
  recursion or the FSE recursion, and the true follower's responses).

It reports the best pair with a :class:`Certificate` (the pair re-simulated by
a second, independent code path), lower bounds (OL: :func:`ol_lower_bound`,
an exact convex QP over ALL leader plans with an update at :math:`\tau`; FB:
:func:`fb_best_gains`, a best-known local optimum over gain sequences, and the
Markov-perfectness check :func:`markov_perfect_check` of Def. 3), and the
inverse construction of Prop. 2 (:func:`inverse_belief`).  Open-loop convex
games (:class:`~stackopt.convex.ConvexGame`) are searched through a backend by
:func:`search_convex`, with exact gradients by implicit differentiation of the
backend's NLP solutions (:mod:`stackopt.sensitivity`).

CasADi is imported lazily: ``import stackopt`` never loads it.
"""

from __future__ import annotations

import json
import math
import sys
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .backends.lq import (
    FEEDBACK,
    INFOS,
    OPEN_LOOP,
    fse_gains,
    olse_maps,
    prediction_matrices,
)
from .exceptions import GameError, StackoptError
from .game import LQGame, QuadraticCost
from .result import Status
from .simulate import simulate_belief_update

FloatArray = NDArray[np.float64]

#: Relative agreement the certificate demands between the two code paths.
CERTIFICATE_RTOL = 1e-8

#: Matrices of one follower model: (Q, R, Q_terminal), numpy or CasADi.
Matrices = tuple[Any, Any, Any]


def _casadi() -> Any:
    """Import casadi lazily, with an error that names the extra."""
    try:
        import casadi
    except ImportError as exc:  # pragma: no cover - exercised only without casadi
        from .exceptions import BackendNotFound

        raise BackendNotFound("the continuous belief search needs casadi: "
                              "pip install 'stackopt[casadi]'") from exc
    return casadi


# --------------------------------------------------------------------------
# Belief families
# --------------------------------------------------------------------------

class FiniteFamily:
    """A finite set of follower models; the search tries all ordered pairs.

    Parameters
    ----------
    models : mapping of name to QuadraticCost, or sequence of QuadraticCost
        The candidate beliefs.
    """

    kind = "finite"

    def __init__(self, models: Mapping[str, QuadraticCost] | Sequence[QuadraticCost]) -> None:
        if isinstance(models, Mapping):
            names, costs = [str(k) for k in models], list(models.values())
        else:
            costs = list(models)
            names = [f"model{i}" for i in range(len(costs))]
        if not costs:
            raise GameError("models is empty: a finite family needs at least one model")
        for name, cost in zip(names, costs):
            if not isinstance(cost, QuadraticCost):
                raise GameError(f"models[{name!r}] must be a QuadraticCost, "
                                f"got {type(cost).__name__}")
        self.names: list[str] = names
        self.models: list[QuadraticCost] = costs
        self.name = "finite"

    def __len__(self) -> int:
        return len(self.models)


class ParametricFamily:
    r"""A continuous family :math:`\theta \mapsto (Q^F(\theta), R^F(\theta), Q^F_T(\theta))`.

    Parameters
    ----------
    dim : int
        Number of parameters.
    matrices : callable
        ``matrices(theta) -> (Q, R)`` or ``(Q, R, Q_terminal)`` where ``theta``
        is a CasADi column (``casadi.SX``) of length ``dim``; it must use
        CasADi-compatible operations (``casadi.exp``, ``casadi.mtimes``, ``@``,
        indexing).  It is responsible for symmetric PSD ``Q`` and PD ``R``;
        :meth:`belief` checks that at every numeric point.
    lower, upper : array_like, optional
        Box bounds of the search (default :math:`\pm 8` in every coordinate).
    start_scale : float
        Standard deviation of the random multi-start points around 0.
    names : sequence of str, optional
        Parameter names (for tables and plots).
    name : str
        Family name.
    """

    kind = "continuous"

    def __init__(self, dim: int, matrices: Callable[[Any], Sequence[Any]], *,
                 lower: ArrayLike | None = None, upper: ArrayLike | None = None,
                 start_scale: float = 1.0, names: Sequence[str] | None = None,
                 name: str = "custom") -> None:
        if isinstance(dim, bool) or not isinstance(dim, (int, np.integer)) or dim < 1:
            raise GameError(f"dim must be an integer >= 1, got {dim!r}")
        self.dim = int(dim)
        self._matrices = matrices
        self.lower = np.full(self.dim, -8.0) if lower is None else \
            np.asarray(lower, dtype=float).reshape(-1)
        self.upper = np.full(self.dim, 8.0) if upper is None else \
            np.asarray(upper, dtype=float).reshape(-1)
        for label, arr in (("lower", self.lower), ("upper", self.upper)):
            if arr.shape != (self.dim,):
                raise GameError(f"{label} has {arr.size} entries, expected dim = {self.dim}")
        if np.any(self.lower >= self.upper):
            raise GameError("lower must be < upper in every coordinate")
        if not start_scale > 0:
            raise GameError(f"start_scale must be > 0, got {start_scale}")
        self.start_scale = float(start_scale)
        self.names = [f"theta[{i}]" for i in range(self.dim)] if names is None else \
            [str(s) for s in names]
        if len(self.names) != self.dim:
            raise GameError(f"names has {len(self.names)} entries, expected dim = {self.dim}")
        self.name = name

    def casadi_matrices(self, theta: Any) -> Matrices:
        """``(Q, R, Q_terminal)`` as CasADi expressions of the symbol ``theta``."""
        out = tuple(self._matrices(theta))
        if len(out) == 2:
            return out[0], out[1], out[0]
        if len(out) == 3:
            return out[0], out[1], out[2]
        raise GameError(f"matrices(theta) must return (Q, R) or (Q, R, Q_terminal), "
                        f"got {len(out)} items")

    @cached_property
    def function(self) -> Any:
        """CasADi function ``theta -> (Q, R, Q_terminal)`` (callable on SX or MX symbols)."""
        ca = _casadi()
        th = ca.SX.sym("theta", self.dim)
        return ca.Function("family", [th], list(self.casadi_matrices(th)))

    def belief(self, theta: ArrayLike) -> QuadraticCost:
        """The follower model at ``theta`` (numeric)."""
        th = np.asarray(theta, dtype=float).reshape(-1)
        if th.shape != (self.dim,):
            raise GameError(f"theta has {th.size} entries, expected dim = {self.dim}")
        Q, R, QT = (np.array(m, dtype=float) for m in self.function(th))
        return QuadraticCost(0.5 * (Q + Q.T), 0.5 * (R + R.T), 0.5 * (QT + QT.T))

    def random_theta(self, rng: np.random.Generator) -> FloatArray:
        """A random start point, clipped to the bounds."""
        return np.clip(rng.normal(0.0, self.start_scale, self.dim), self.lower, self.upper)


def _psd_cholesky(mat: FloatArray) -> FloatArray:
    r"""Lower-triangular :math:`L` with :math:`L L^\top = M` for a PSD ``M`` (zero pivots kept).

    The outer-product Cholesky; a pivot at round-off level zeroes its column,
    which is exact for a PSD matrix (a zero diagonal entry forces a zero row).
    """
    a = np.array(mat, dtype=float)
    n = a.shape[0]
    L = np.zeros_like(a)
    tol = 1e-12 * max(1.0, float(np.max(np.abs(a))))
    for j in range(n):
        pivot = a[j, j] - L[j, :j] @ L[j, :j]
        if pivot <= tol:
            continue
        L[j, j] = math.sqrt(pivot)
        L[j + 1:, j] = (a[j + 1:, j] - L[j + 1:, :j] @ L[j, :j]) / L[j, j]
    return L


class _Block:
    """One matrix of a structured family: its base, its parameter slice, PD or PSD."""

    def __init__(self, label: str, base: FloatArray, strict: bool) -> None:
        self.label, self.base, self.strict = label, base, strict


class _StructuredFamily(ParametricFamily):
    """Families built matrix by matrix around a base model (Q, R, and Q_T if it differs)."""

    def __init__(self, base: QuadraticCost, name: str, start_scale: float) -> None:
        if not isinstance(base, QuadraticCost):
            raise GameError(f"base must be a QuadraticCost, got {type(base).__name__}")
        self.base = base
        self.tied_terminal = bool(np.array_equal(base.Q, base.Q_terminal))
        blocks = [_Block("Q", base.Q, False), _Block("R", base.R, True)]
        if not self.tied_terminal:
            blocks.append(_Block("QT", base.Q_terminal, False))
        self.blocks = blocks
        self.slices: list[slice] = []
        names: list[str] = []
        lower: list[float] = []
        upper: list[float] = []
        for block in blocks:
            b_names, b_lo, b_hi = self._layout(block)
            self.slices.append(slice(len(names), len(names) + len(b_names)))
            names += b_names
            lower += b_lo
            upper += b_hi
        super().__init__(len(names), self._build, lower=lower, upper=upper,
                         start_scale=start_scale, names=names, name=name)

    def _layout(self, block: _Block) -> tuple[list[str], list[float], list[float]]:
        raise NotImplementedError

    def _matrix(self, block: _Block, theta: Any) -> Any:
        raise NotImplementedError

    def _build(self, theta: Any) -> tuple[Any, Any, Any]:
        mats = [self._matrix(b, theta[s]) for b, s in zip(self.blocks, self.slices)]
        return (mats[0], mats[1], mats[0] if self.tied_terminal else mats[2])


class DiagonalFamily(_StructuredFamily):
    r"""Log-diagonal scaling around a base model.

    .. math::

        Q(\theta) = S_Q Q_0 S_Q, \quad R(\theta) = S_R R_0 S_R,
        \quad S = \mathrm{diag}(e^{\theta/2}),

    a congruence, so PSD/PD by construction; :math:`\theta = 0` is the base.
    The diagonal of the result is :math:`e^{\theta_i} (M_0)_{ii}`.  Only
    coordinates with a positive base diagonal get a parameter (a zero diagonal
    entry of a PSD matrix means a zero row: scaling it changes nothing).
    ``Q_T`` follows ``Q`` when the base has ``Q_T == Q`` (the paper), else it
    has its own parameters.
    """

    def __init__(self, base: QuadraticCost, *, bound: float = 8.0,
                 start_scale: float = 1.5) -> None:
        self.bound = float(bound)
        super().__init__(base, "diagonal", start_scale)

    def _active(self, block: _Block) -> list[int]:
        diag = np.diag(block.base)
        return [i for i in range(diag.size) if diag[i] > 0]

    def _layout(self, block: _Block) -> tuple[list[str], list[float], list[float]]:
        idx = self._active(block)
        return ([f"log{block.label}[{i}]" for i in idx], [-self.bound] * len(idx),
                [self.bound] * len(idx))

    def _matrix(self, block: _Block, theta: Any) -> Any:
        ca = _casadi()
        n = block.base.shape[0]
        scale = [ca.SX(1.0)] * n
        for k, i in enumerate(self._active(block)):
            scale[i] = ca.exp(0.5 * theta[k])
        S = ca.diag(ca.vertcat(*scale))
        return ca.mtimes([S, ca.DM(block.base), S])


class CholeskyFamily(_StructuredFamily):
    r"""Cholesky factors around a base model.

    .. math::

        Q(\theta) = (L_{Q,0} + \Delta_Q(\theta))(L_{Q,0} + \Delta_Q(\theta))^\top, \qquad
        R(\theta) = L_R(\theta) L_R(\theta)^\top,

    with :math:`\Delta_Q` a free lower-triangular matrix (PSD by construction)
    and :math:`L_R` lower-triangular with diagonal :math:`(L_{R,0})_{ii} e^{\theta_{ii}}`
    and free off-diagonal :math:`(L_{R,0})_{ij} + \theta_{ij}` (PD by
    construction).  :math:`L_0` is the (semidefinite) Cholesky factor of the
    base; :math:`\theta = 0` is the base.
    """

    def __init__(self, base: QuadraticCost, *, bound: float = 8.0,
                 start_scale: float = 0.5) -> None:
        self.bound = float(bound)
        self.factors = {"Q": _psd_cholesky(base.Q), "R": np.linalg.cholesky(base.R),
                        "QT": _psd_cholesky(base.Q_terminal)}
        super().__init__(base, "cholesky", start_scale)

    def _layout(self, block: _Block) -> tuple[list[str], list[float], list[float]]:
        n = block.base.shape[0]
        L0 = self.factors[block.label]
        width = self.bound * (1.0 + float(np.max(np.abs(L0))))
        names, lo, hi = [], [], []
        for i in range(n):
            for j in range(i + 1):
                log_diag = block.strict and i == j
                names.append(f"{'log' if log_diag else ''}L{block.label}[{i},{j}]")
                lo.append(-self.bound if log_diag else -width)
                hi.append(self.bound if log_diag else width)
        return names, lo, hi

    def _matrix(self, block: _Block, theta: Any) -> Any:
        ca = _casadi()
        n = block.base.shape[0]
        L0 = self.factors[block.label]
        L = ca.SX.zeros(n, n)
        k = 0
        for i in range(n):
            for j in range(i + 1):
                if block.strict and i == j:
                    L[i, j] = L0[i, j] * ca.exp(theta[k])
                else:
                    L[i, j] = L0[i, j] + theta[k]
                k += 1
        return ca.mtimes(L, L.T)


FAMILIES = ("finite", "diagonal", "cholesky")


def make_family(kind: str, base: QuadraticCost,
                models: Mapping[str, QuadraticCost] | Sequence[QuadraticCost] | None = None
                ) -> FiniteFamily | ParametricFamily:
    """A family by name: ``"finite"`` (needs ``models``), ``"diagonal"`` or ``"cholesky"``."""
    if kind == "finite":
        if models is None:
            raise GameError("family 'finite' needs models")
        return FiniteFamily(models)
    if kind == "diagonal":
        return DiagonalFamily(base)
    if kind == "cholesky":
        return CholeskyFamily(base)
    raise GameError(f"family must be one of {FAMILIES}, got {kind!r}")


# --------------------------------------------------------------------------
# The realized cost as a CasADi expression
# --------------------------------------------------------------------------

@dataclass
class _BatchMaps:
    """Constant maps of the TRUE follower's OL response on one horizon (numpy)."""

    H: FloatArray
    GL: FloatArray
    GF: FloatArray
    G_hat: FloatArray
    H_hat: FloatArray


class _Realized:
    r"""The realized leader cost of a two-phase play, written symbolically in CasADi.

    Phase 1: the leader's strategy over the whole horizon :math:`[0, T]` is
    announced at 0; the TRUE follower best-responds to ALL of it; the first
    :math:`\tau` steps run.  Phase 2: the strategy announced at :math:`\tau`
    over :math:`[\tau, T]`; the true follower responds.  A strategy is an OL
    plan (a vector) or an FB gain list.  For OL the true follower's response
    is the constant affine map of the paper's batch formula
    (:math:`\hat G, \hat H`) and the states come from the stacked prediction
    matrices; the OLSE itself is the O(T) recursion of NOTES.md -- all of it a
    separate code path from :func:`stackopt.simulate_belief_update`.
    """

    def __init__(self, game: LQGame, x0: FloatArray, info: str, tau: int) -> None:
        if not isinstance(game, LQGame):
            raise GameError(f"game must be an LQGame here, got {type(game).__name__}")
        if info not in INFOS:
            raise GameError(f"info must be one of {INFOS}, got {info!r}")
        T = game.horizon
        if isinstance(tau, bool) or not isinstance(tau, (int, np.integer)) or not 1 <= tau <= T:
            raise GameError(f"tau must be an integer in 1..{T} (T = no update), got {tau!r}")
        self.game, self.x0, self.info, self.tau = game, game.check_x0(x0), info, int(tau)
        self.ca = _casadi()
        # MX keeps the OL sweep's 2n x 2n solves as LAPACK nodes (SX would expand
        # them into scalar graphs: 6x slower); the FB recursion is n x n and
        # m x m solves, where SX is faster.
        self.sym = self.ca.MX if info == OPEN_LOOP else self.ca.SX
        self._maps: dict[int, _BatchMaps] = {}

    def batch(self, horizon: int) -> _BatchMaps:
        """Prediction and true-BR matrices on ``horizon`` (cached)."""
        if horizon not in self._maps:
            g = self.game
            H, GL = prediction_matrices(g.A, g.B_leader, horizon)
            _, GF = prediction_matrices(g.A, g.B_follower, horizon)
            f = g.follower
            Qbar = np.kron(np.eye(horizon + 1), f.Q)
            Qbar[-g.n:, -g.n:] = f.Q_terminal
            Rbar = np.kron(np.eye(horizon), f.R)
            lhs = GF.T @ Qbar @ GF + Rbar
            sol = -np.linalg.solve(lhs, GF.T @ Qbar @ np.hstack([GL, H]))
            self._maps[horizon] = _BatchMaps(H, GL, GF, sol[:, :GL.shape[1]],
                                             sol[:, GL.shape[1]:])
        return self._maps[horizon]

    # -- strategies from beliefs ------------------------------------------------
    def olse_plan(self, mats: Matrices, horizon: int, x_start: Any) -> Any:
        r"""The OLSE plan under a belief, by the sweep :math:`P_t`, from ``x_start``."""
        ca, g = self.ca, self.game
        n = g.n
        Qf, Rf, QfT = mats
        A, BF = ca.DM(g.A), ca.DM(g.B_follower)
        SL = ca.DM(g.B_leader @ np.linalg.solve(g.leader.R, g.B_leader.T))
        SF = ca.mtimes(BF, ca.solve(Rf, BF.T))
        Z = ca.DM.zeros(n, n)
        Ac = ca.blockcat([[A, Z], [Z, A]])
        Sc = ca.blockcat([[SL, SF], [SF, Z]])
        Qc = ca.blockcat([[ca.DM(g.leader.Q), Qf], [Qf, Z]])
        P = ca.blockcat([[ca.DM(g.leader.Q_terminal), QfT], [QfT, Z]])
        eye = ca.DM.eye(2 * n)
        Ps: list[Any] = [None] * (horizon + 1)
        Fs: list[Any] = [None] * horizon
        Ps[horizon] = P
        for t in range(horizon - 1, -1, -1):
            Fs[t] = ca.solve(eye + ca.mtimes(Sc, Ps[t + 1]), Ac)
            Pt = Qc + ca.mtimes([Ac.T, Ps[t + 1], Fs[t]])
            Ps[t] = 0.5 * (Pt + Pt.T)
        KL = ca.DM(np.linalg.solve(g.leader.R, g.B_leader.T))
        z = ca.vertcat(x_start, ca.DM.zeros(n))
        plan = []
        for t in range(horizon):
            z = ca.mtimes(Fs[t], z)
            lam = ca.mtimes(Ps[t + 1], z)[:n]
            plan.append(-ca.mtimes(KL, lam))
        return ca.vertcat(*plan)

    def fse_gains(self, mats: Matrices, horizon: int) -> list[Any]:
        """FSE leader gains under a belief (App. A, corrected leader value recursion)."""
        ca, g = self.ca, self.game
        Qf, Rf, QfT = mats
        A, BL, BF = ca.DM(g.A), ca.DM(g.B_leader), ca.DM(g.B_follower)
        QL, RL = ca.DM(g.leader.Q), ca.DM(g.leader.R)
        eye = ca.DM.eye(g.n)
        VL, VF = ca.DM(g.leader.Q_terminal), QfT
        gains: list[Any] = [None] * horizon
        for t in range(horizon - 1, -1, -1):
            KF = ca.solve(Rf + ca.mtimes([BF.T, VF, BF]), ca.mtimes(BF.T, VF))
            E = eye - ca.mtimes(BF, KF)
            W = ca.mtimes([BL.T, E.T, VL, E])
            KLt = ca.solve(ca.mtimes(W, BL) + RL, ca.mtimes(W, A))
            Acl = A - ca.mtimes(BL, KLt)
            P = ca.mtimes(E, Acl)
            U = ca.mtimes(KF, Acl)
            VL = QL + ca.mtimes([P.T, VL, P]) + ca.mtimes([KLt.T, RL, KLt])
            VF = Qf + ca.mtimes([P.T, VF, P]) + ca.mtimes([U.T, Rf, U])
            VL, VF = 0.5 * (VL + VL.T), 0.5 * (VF + VF.T)
            gains[t] = KLt
        return gains

    def strategy(self, mats: Matrices, horizon: int, x_start: Any) -> Any:
        """The leader's announced strategy under a belief (OL plan or FB gain list)."""
        if self.info == OPEN_LOOP:
            return self.olse_plan(mats, horizon, x_start)
        return self.fse_gains(mats, horizon)

    # -- what really happens ------------------------------------------------------
    def segment(self, strategy: Any, x_start: Any, steps: int) -> tuple[Any, Any]:
        """Leader cost of the first ``steps`` stages (+ terminal if they end at T), and x_end."""
        if self.info == OPEN_LOOP:
            return self._ol_segment(strategy, x_start, steps)
        return self._fb_segment(strategy, x_start, steps)

    def _ol_segment(self, plan: Any, x_start: Any, steps: int) -> tuple[Any, Any]:
        ca, g = self.ca, self.game
        n, mL = g.n, g.m_leader
        horizon = plan.shape[0] // mL
        m = self.batch(horizon)
        uF = ca.mtimes(ca.DM(m.G_hat), plan) + ca.mtimes(ca.DM(m.H_hat), x_start)
        x = (ca.mtimes(ca.DM(m.H), x_start) + ca.mtimes(ca.DM(m.GL), plan)
             + ca.mtimes(ca.DM(m.GF), uF))
        QL, RL = ca.DM(g.leader.Q), ca.DM(g.leader.R)
        cost = 0
        for t in range(steps):
            xt, ut = x[t * n:(t + 1) * n], plan[t * mL:(t + 1) * mL]
            cost += ca.bilin(QL, xt, xt) + ca.bilin(RL, ut, ut)
        x_end = x[steps * n:(steps + 1) * n]
        if steps == horizon:
            cost += ca.bilin(ca.DM(g.leader.Q_terminal), x_end, x_end)
        return cost, x_end

    def follower_gains(self, gains: list[Any]) -> list[Any]:
        """The TRUE follower's FB best response to an announced leader gain list."""
        ca, g = self.ca, self.game
        f = g.follower
        A, BL, BF = ca.DM(g.A), ca.DM(g.B_leader), ca.DM(g.B_follower)
        QF, RF = ca.DM(f.Q), ca.DM(f.R)
        eye = ca.DM.eye(g.n)
        VF: Any = ca.DM(f.Q_terminal)
        out: list[Any] = [None] * len(gains)
        for t in range(len(gains) - 1, -1, -1):
            KF = ca.solve(RF + ca.mtimes([BF.T, VF, BF]), ca.mtimes(BF.T, VF))
            Acl = A - ca.mtimes(BL, gains[t])
            P = ca.mtimes(eye - ca.mtimes(BF, KF), Acl)
            U = ca.mtimes(KF, Acl)
            VF = QF + ca.mtimes([P.T, VF, P]) + ca.mtimes([U.T, RF, U])
            VF = 0.5 * (VF + VF.T)
            out[t] = KF
        return out

    def _fb_segment(self, gains: list[Any], x_start: Any, steps: int) -> tuple[Any, Any]:
        ca, g = self.ca, self.game
        A, BL, BF = ca.DM(g.A), ca.DM(g.B_leader), ca.DM(g.B_follower)
        QL, RL = ca.DM(g.leader.Q), ca.DM(g.leader.R)
        KF = self.follower_gains(gains)
        x, cost = x_start, 0
        for t in range(steps):
            u = -ca.mtimes(gains[t], x)
            pre = ca.mtimes(A, x) + ca.mtimes(BL, u)
            cost += ca.bilin(QL, x, x) + ca.bilin(RL, u, u)
            x = pre - ca.mtimes([BF, KF[t], pre])
        if steps == len(gains):
            cost += ca.bilin(ca.DM(g.leader.Q_terminal), x, x)
        return cost, x

    # -- the two-phase play -------------------------------------------------------
    def play(self, strategy1: Any, strategy2: Callable[[Any], Any]) -> tuple[Any, Any]:
        r"""``(J_{0:\tau-1}, J_{\tau:T})``; ``strategy2(x_tau)`` gives the phase-2 strategy."""
        T, tau = self.game.horizon, self.tau
        x0 = self.ca.DM(self.x0)
        first, x_tau = self.segment(strategy1, x0, tau)
        if tau == T:
            return first, 0.0
        second, _ = self.segment(strategy2(x_tau), x_tau, T - tau)
        return first, second

    def belief_pair(self, mats1: Matrices, mats2: Matrices) -> tuple[Any, Any]:
        """The realized segment costs of the belief pair (b1, b2)."""
        T, tau = self.game.horizon, self.tau
        s1 = self.strategy(mats1, T, self.ca.DM(self.x0))
        return self.play(s1, lambda x_tau: self.strategy(mats2, T - tau, x_tau))

    @cached_property
    def matrix_function(self) -> Any:
        """CasADi function ``(Q1, R1, QT1, Q2, R2, QT2) -> (J, J_first, J_second)``."""
        ca, g = self.ca, self.game
        n, m = g.n, g.m_follower
        syms = [self.sym.sym(s, *shape) for s, shape in
                (("Q1", (n, n)), ("R1", (m, m)), ("QT1", (n, n)),
                 ("Q2", (n, n)), ("R2", (m, m)), ("QT2", (n, n)))]
        first, second = self.belief_pair(tuple(syms[:3]), tuple(syms[3:]))
        return ca.Function("realized", syms, [first + second, first, second])

    def cost_of(self, b1: QuadraticCost, b2: QuadraticCost) -> float:
        """The realized total cost of (b1, b2), evaluated through the CasADi path."""
        out = self.matrix_function(b1.Q, b1.R, b1.Q_terminal, b2.Q, b2.R, b2.Q_terminal)
        return float(out[0])


# --------------------------------------------------------------------------
# Result types
# --------------------------------------------------------------------------

@dataclass
class Evaluation:
    """One evaluated pair: indices (finite) or parameters (continuous), and its cost.

    ``gradient`` says how the search differentiated at this point: ``"exact"``
    (algorithmic / implicit differentiation), ``"fd"`` (a value of the
    finite-difference mode: scipy differences such values), ``"<reason>/fd"``
    (the exact mode found no exact gradient there, e.g. ``"degenerate/fd"``,
    and used central differences instead, counted in
    :attr:`SearchResult.gradient_fallbacks`), ``"failed"`` (a solve failed);
    empty for a finite family (no gradient).
    """

    b1: Any
    b2: Any
    cost: float
    gradient: str = ""


@dataclass
class Certificate:
    r"""The best pair re-simulated through a second, independent code path.

    Attributes
    ----------
    first_path, second_path : str
        Names of the two evaluations.
    first_cost, second_cost : float
        Their realized totals.
    rel_diff : float
        :math:`|J_1 - J_2| / \max(1, |J_1|)`.
    rtol : float
        Required agreement.
    passed : bool
        ``rel_diff <= rtol`` (false for non-finite numbers).
    """

    first_path: str
    second_path: str
    first_cost: float
    second_cost: float
    rel_diff: float
    rtol: float
    passed: bool


@dataclass
class LowerBound:
    r"""OL lower bound: the least leader cost of ANY plan with an update at :math:`\tau`.

    Attributes
    ----------
    value : float
        The QP's optimal value.
    plan : ndarray, shape (T, m_L)
        The optimal plan announced at 0 (only its first :math:`\tau` steps run;
        the follower responds to all of it).
    x_tau : ndarray, shape (n,)
        The state at :math:`\tau` it leads to.
    resimulated : float
        The plan re-played with the follower's Riccati response and then the
        OLSE under :math:`b^\star` from :math:`x_\tau` via :func:`stackopt.solve`
        (a check of ``value``).
    hessian_rank : int
        Rank of the QP Hessian (the tail of the plan may be free directions).
    """

    value: float
    plan: FloatArray
    x_tau: FloatArray
    resimulated: float
    hessian_rank: int


@dataclass
class GainSearch:
    """Best gain sequences found by a local NLP (IPOPT, multi-start): best-known, not a bound.

    Attributes
    ----------
    cost : float
        Best realized leader cost found.
    K_first : ndarray, shape (T, m_L, n)
        Gains announced at 0.
    K_second : ndarray or None, shape (T - tau, m_L, n)
        Gains announced at tau (None for the Markov check: one sequence).
    starts : int
        Number of IPOPT starts.
    statuses : list of str
        IPOPT return status of every start.
    """

    cost: float
    K_first: FloatArray
    K_second: FloatArray | None
    starts: int
    statuses: list[str]


@dataclass
class MarkovCheck:
    r"""Def. 3 at :math:`t = 0`: the FSE under :math:`b^\star` against all gain sequences.

    Attributes
    ----------
    fse_cost : float
        :math:`J^L_{0:T}` of the FSE under :math:`b^\star` from :math:`x_0`.
    best_cost : float
        The best cost over gain sequences found (true follower BR), local NLP.
    miss : float
        ``fse_cost - best_cost`` (>= 0 up to solver tolerance).
    markov_perfect : bool
        False when the FSE misses by more than ``rtol`` relative: then, by
        Prop. 2, some belief pair beats :math:`b^\star`.
    gains : GainSearch
        The NLP's best gain sequence.
    """

    fse_cost: float
    best_cost: float
    miss: float
    markov_perfect: bool
    gains: GainSearch


@dataclass
class InverseResult:
    r"""The belief in a family whose equilibrium reproduces a target best (least squares).

    Attributes
    ----------
    belief : QuadraticCost
    theta : ndarray or None
        Its parameters (None for a finite family: ``index`` then).
    residual : float
        :math:`\|s(b) - s_{target}\|_2` (plan or stacked gains).
    relative_residual : float
        ``residual / max(||target||, 1e-300)``.
    reproduced : ndarray
        The equilibrium strategy of ``belief`` (same shape as the target).
    target : str
        What the target was (set by :func:`search`; empty when called directly).
    """

    belief: QuadraticCost
    theta: FloatArray | None
    residual: float
    relative_residual: float
    reproduced: FloatArray
    target: str = ""


@dataclass
class SearchResult:
    r"""Outcome of :func:`search`.

    Attributes
    ----------
    info : str
    tau : int
    family : str
    b1, b2 : QuadraticCost
        The best pair found.
    theta1, theta2 : ndarray or None
        Their parameters (continuous families); indices for a finite family.
    best_cost : float
        Realized :math:`J^L_{0:\tau-1}(b^1) + J^L_{\tau:T}(b^2)` of the best pair.
    best_segments : tuple of float
        Its two segment costs.
    true_cost : float
        The realized cost under :math:`(b^\star, b^\star)`.
    improvement : float
        ``true_cost - best_cost``; >= 0 for the continuous families (built
        around the truth, whose point :math:`\theta = 0` is always evaluated),
        possibly negative for a finite family without the truth.
    improvement_pct : float
        ``100 * improvement / true_cost``.
    evaluations : list of Evaluation
        Every pair evaluated, in order.
    certificate : Certificate
    lower_bound : LowerBound or None
        OL only.
    gap_closed : float or None
        OL: ``improvement / (true_cost - lower_bound.value)``.
    best_known : GainSearch or None
        FB: best gains with an update at tau found by the NLP (not a bound).
    markov : MarkovCheck or None
        FB: the Def. 3 check.
    inverse : InverseResult or None
        OL: the belief reproducing the bound's first plan; FB: the one
        reproducing the best-known first gains.
    status : Status
        ``optimal`` when the certificate passed, ``solver_error`` otherwise.
    starts : list of dict
        Per start of a continuous search: final cost, iterations, message.
    at_bounds : int
        Coordinates of the best :math:`(\theta^1, \theta^2)` on the family's
        box bounds (then the family's infimum may lie beyond them).
    gradient : str
        The gradient mode of a continuous search (``"exact"``,
        ``"finite_difference"`` / ``"fd"``); empty for a finite family.
    gradient_fallbacks : int
        Points where the exact mode had no exact gradient (a degenerate active
        set, a singular KKT matrix, an MPCC belief) and used central finite
        differences instead; each such :class:`Evaluation` says so.
    """

    info: str
    tau: int
    family: str
    b1: QuadraticCost
    b2: QuadraticCost
    theta1: Any
    theta2: Any
    best_cost: float
    best_segments: tuple[float, float]
    true_cost: float
    improvement: float
    improvement_pct: float
    evaluations: list[Evaluation]
    certificate: Certificate
    lower_bound: LowerBound | None = None
    gap_closed: float | None = None
    best_known: GainSearch | None = None
    markov: MarkovCheck | None = None
    inverse: InverseResult | None = None
    status: Status = Status.OPTIMAL
    starts: list[dict[str, Any]] = field(default_factory=list)
    at_bounds: int = 0
    gradient: str = ""
    gradient_fallbacks: int = 0

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready summary (every evaluation is counted, not listed)."""
        def cost_dict(c: QuadraticCost) -> dict[str, Any]:
            return {"Q": c.Q.tolist(), "R": c.R.tolist(), "Q_terminal": c.Q_terminal.tolist()}

        def arr(a: Any) -> Any:
            return None if a is None else np.asarray(a).tolist()

        out: dict[str, Any] = {
            "info": self.info, "tau": self.tau, "family": self.family,
            "true_cost": self.true_cost, "best_cost": self.best_cost,
            "best_segments": list(self.best_segments),
            "improvement": self.improvement, "improvement_pct": self.improvement_pct,
            "lower_bound": None if self.lower_bound is None else self.lower_bound.value,
            "gap_closed": self.gap_closed,
            "best_known": None if self.best_known is None else self.best_known.cost,
            "b1": cost_dict(self.b1), "b2": cost_dict(self.b2),
            "theta1": arr(self.theta1), "theta2": arr(self.theta2),
            "n_evaluations": len(self.evaluations), "at_bounds": self.at_bounds,
            "certificate": {"passed": self.certificate.passed,
                            "rel_diff": self.certificate.rel_diff,
                            "first_path": self.certificate.first_path,
                            "second_path": self.certificate.second_path},
            "status": self.status.value,
            "gradient": self.gradient, "gradient_fallbacks": self.gradient_fallbacks,
        }
        if self.markov is not None:
            out["markov"] = {"fse_cost": self.markov.fse_cost,
                             "best_cost": self.markov.best_cost, "miss": self.markov.miss,
                             "markov_perfect": self.markov.markov_perfect}
        if self.inverse is not None:
            out["inverse"] = {"belief": cost_dict(self.inverse.belief),
                              "target": self.inverse.target,
                              "residual": self.inverse.residual,
                              "relative_residual": self.inverse.relative_residual}
        return out


# --------------------------------------------------------------------------
# Numpy evaluation (the independent second path) and the certificate
# --------------------------------------------------------------------------

def simulated_cost(game: LQGame, x0: ArrayLike, info: str, b1: QuadraticCost | None,
                   b2: QuadraticCost | None, tau: int) -> float:
    """Realized total by :func:`stackopt.simulate_belief_update` (OL: the sparse TPBVP solve).

    The OL evaluation uses ``method="sparse"`` so that it shares no step of the
    OLSE with the CasADi recursion; FB uses the numpy FSE and BR recursions.
    """
    options = {"method": "sparse"} if info == OPEN_LOOP else {}
    sim = simulate_belief_update(game, x0, info, b1, b2, tau, **options)
    return float(sim.leader_cost) if sim.status.ok else float("nan")


def certify(first_cost: float, second_cost: float, first_path: str, second_path: str,
            rtol: float = CERTIFICATE_RTOL) -> Certificate:
    """Compare two evaluations of the same pair; pass iff they agree to ``rtol`` relative."""
    diff = abs(first_cost - second_cost) / max(1.0, abs(first_cost))
    passed = bool(np.isfinite(first_cost) and np.isfinite(second_cost) and diff <= rtol)
    return Certificate(first_path, second_path, float(first_cost), float(second_cost),
                       float(diff) if np.isfinite(diff) else float("inf"), rtol, passed)


# --------------------------------------------------------------------------
# The search
# --------------------------------------------------------------------------

Progress = Callable[[int], None]
SecondPath = Callable[[QuadraticCost, QuadraticCost], float]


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


class _Objective:
    """The CasADi objective of a continuous family, with a record of every evaluation."""

    def __init__(self, realized: _Realized, family: ParametricFamily) -> None:
        ca = realized.ca
        d = family.dim
        self.single = realized.tau == realized.game.horizon  # no update: theta2 unused
        self.d = d
        th = realized.sym.sym("theta", d if self.single else 2 * d)
        m1 = family.function(th[:d])
        m2 = m1 if self.single else family.function(th[d:])
        J, _, _ = realized.matrix_function(*m1, *m2)
        self.fun = ca.Function("J", [th], [J, ca.gradient(J, th)])
        self.value = ca.Function("J_value", [th], [J])
        self.evaluations: list[Evaluation] = []
        self.penalty = math.inf

    def split(self, z: FloatArray) -> tuple[FloatArray, FloatArray]:
        """(theta1, theta2) from the optimization vector."""
        return (z[:self.d].copy(), z[:self.d].copy() if self.single else z[self.d:].copy())

    def __call__(self, z: FloatArray) -> tuple[float, FloatArray]:
        J, grad = self.fun(z)
        cost = float(J)
        g = np.array(grad, dtype=float).reshape(-1)
        t1, t2 = self.split(z)
        self.evaluations.append(Evaluation(t1, t2, cost, "exact"))
        if not (np.isfinite(cost) and np.all(np.isfinite(g))):
            # An ill-posed belief (singular TPBVP): a large finite value makes
            # the line search back off instead of aborting the start.
            return self.penalty, np.zeros_like(z)
        return cost, g

    def value_only(self, z: FloatArray) -> float:
        """The objective without its gradient (for the finite-difference baseline)."""
        cost = float(self.value(z))
        t1, t2 = self.split(z)
        self.evaluations.append(Evaluation(t1, t2, cost, "fd"))
        return cost if np.isfinite(cost) else self.penalty


def _multistart(fun: Callable[[FloatArray], Any], starts: Sequence[FloatArray],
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


def _start_points(family: ParametricFamily, copies: int, n_starts: int,
                  seed: int) -> list[FloatArray]:
    """Start at theta = 0 (the base model, the truth) and seeded random points."""
    rng = np.random.default_rng(seed)
    return [np.zeros(copies * family.dim)] + [
        np.concatenate([family.random_theta(rng) for _ in range(copies)])
        for _ in range(n_starts - 1)]


def _on_bounds(family: ParametricFamily, thetas: Sequence[FloatArray]) -> int:
    """How many coordinates sit on the family's box bounds."""
    span = 1e-9 * (family.upper - family.lower)
    return int(sum(np.sum((t <= family.lower + span) | (t >= family.upper - span))
                   for t in thetas))


def _continuous_search(realized: _Realized, family: ParametricFamily, seed: int,
                       n_starts: int, gradient: str, maxiter: int,
                       progress: Progress | None
                       ) -> tuple[_Objective, FloatArray, list[dict[str, Any]]]:
    obj = _Objective(realized, family)
    copies = 1 if obj.single else 2
    bounds = list(zip(np.tile(family.lower, copies), np.tile(family.upper, copies)))
    zero = np.zeros(copies * family.dim)
    J0, _ = obj(zero)
    obj.penalty = 1e6 * (1.0 + abs(J0))
    exact = gradient == "exact"
    best_z, best_cost, report = _multistart(obj if exact else obj.value_only,
                                            _start_points(family, copies, n_starts, seed),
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
        The finite set for ``family="finite"``.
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
        path (OL with the sparse TPBVP solve) for continuous families and the
        CasADi path for finite ones.
    progress : callable, optional
        Called with 1 after every start (continuous) or pair (finite).

    Returns
    -------
    SearchResult
    """
    if not isinstance(game, LQGame):
        raise GameError(f"game must be an LQGame, got {type(game).__name__}; convex games: "
                        "use search_convex")
    if gradient not in ("exact", "finite_difference"):
        raise GameError(f"gradient must be 'exact' or 'finite_difference', got {gradient!r}")
    if isinstance(n_starts, bool) or not isinstance(n_starts, int) or n_starts < 1:
        raise GameError(f"n_starts must be an integer >= 1, got {n_starts!r}")
    fam = make_family(family, game.follower, models) if isinstance(family, str) else family
    if not isinstance(fam, (FiniteFamily, ParametricFamily)):
        raise GameError(f"family must be a name or a family object, got {type(fam).__name__}")
    realized = _Realized(game, np.asarray(x0, dtype=float).reshape(-1), info, tau)
    x0v = realized.x0
    true_cost = simulated_cost(game, x0v, info, None, None, tau)

    theta1: Any
    theta2: Any
    if isinstance(fam, FiniteFamily):
        evals, i, j = _finite_search(game, x0v, info, tau, fam, progress)
        at_bounds = 0
        b1, b2, theta1, theta2 = fam.models[i], fam.models[j], i, j
        best_cost = evals[i * len(fam) + j].cost
        starts: list[dict[str, Any]] = []
        second = second_path or realized.cost_of
        cert = certify(best_cost, second(b1, b2), "numpy simulate_belief_update",
                       "casadi symbolic recursion" if second_path is None else "user")
    else:
        obj, z, starts = _continuous_search(realized, fam, seed, n_starts, gradient, maxiter,
                                            progress)
        evals = obj.evaluations
        theta1, theta2 = obj.split(z)
        at_bounds = _on_bounds(fam, (theta1,) if obj.single else (theta1, theta2))
        b1, b2 = fam.belief(theta1), fam.belief(theta2)
        best_cost = float(obj.value(z))
        second = second_path or (lambda p, q: simulated_cost(game, x0v, info, p, q, tau))
        cert = certify(best_cost, second(b1, b2), "casadi symbolic recursion",
                       "numpy simulate_belief_update" + (" (sparse)" if info == OPEN_LOOP
                                                         else "")
                       if second_path is None else "user")
    segs = realized.matrix_function(b1.Q, b1.R, b1.Q_terminal, b2.Q, b2.R, b2.Q_terminal)
    improvement = true_cost - best_cost
    result = SearchResult(
        info=info, tau=int(tau), family=fam.name, b1=b1, b2=b2, theta1=theta1, theta2=theta2,
        best_cost=best_cost, best_segments=(float(segs[1]), float(segs[2])),
        true_cost=true_cost, improvement=improvement,
        improvement_pct=100.0 * improvement / true_cost if true_cost else float("nan"),
        evaluations=evals, certificate=cert, starts=starts, at_bounds=at_bounds,
        status=Status.OPTIMAL if cert.passed else Status.SOLVER_ERROR,
        gradient=gradient if isinstance(fam, ParametricFamily) else "")
    if not cert.passed:
        warnings.warn(f"search certificate failed: {cert.first_path} gives {cert.first_cost!r}, "
                      f"{cert.second_path} gives {cert.second_cost!r} (relative difference "
                      f"{cert.rel_diff:.3g} > {cert.rtol:g})", RuntimeWarning, stacklevel=2)
    if bounds and info == OPEN_LOOP:
        lb = ol_lower_bound(game, x0v, tau)
        result.lower_bound = lb
        gap = true_cost - lb.value
        result.gap_closed = improvement / gap if gap > 1e-12 * max(1.0, true_cost) else None
        if inverse and isinstance(fam, ParametricFamily):
            result.inverse = inverse_belief(game, x0v, OPEN_LOOP, lb.plan, fam, seed=seed)
            result.inverse.target = "the lower bound's plan announced at 0"
    elif bounds:
        result.best_known = fb_best_gains(game, x0v, tau, seed=seed, n_starts=nlp_starts,
                                          extra_starts=[(b1, b2)])
        result.markov = markov_perfect_check(game, x0v, seed=seed, n_starts=nlp_starts)
        if inverse and isinstance(fam, ParametricFamily):
            result.inverse = inverse_belief(game, x0v, FEEDBACK, result.best_known.K_first,
                                            fam, seed=seed)
            result.inverse.target = "the best-known gains announced at 0"
    return result


# --------------------------------------------------------------------------
# Convex games (open loop) through a NLP backend
# --------------------------------------------------------------------------

def _belief_jacobian(family: ParametricFamily) -> Any:
    r"""CasADi :math:`\theta \mapsto \partial\beta/\partial\theta` (:math:`\beta`: belief data).

    :math:`\beta = (\mathrm{vec}\,Q, \mathrm{vec}\,R, \mathrm{vec}\,Q_T)`
    (column-major) of the SYMMETRIZED matrices, as :meth:`ParametricFamily.belief`
    builds them: the casadi backend's parameter vector of a quadratic belief.
    """
    ca = _casadi()
    th = ca.SX.sym("theta", family.dim)
    mats = [0.5 * (M + M.T) for M in family.function(th)]
    beta = ca.vertcat(*[ca.vec(M) for M in mats])
    return ca.Function("dbeta_dtheta", [th], [ca.jacobian(beta, th)])


class _ConvexObjective:
    r"""The realized cost of a convex game and its gradient in :math:`(\theta^1, \theta^2)`.

    The value and the exact gradient by implicit differentiation of the
    backend's NLP solutions
    (:class:`~stackopt.sensitivity.RealizedCostSensitivity`), chained with
    :math:`\partial\beta/\partial\theta` of the family by CasADi AD.  Where no
    exact gradient exists (degenerate active set, singular KKT matrix) or the
    beliefs make the leader's problem an MPCC, the gradient is central finite
    differences of the realized cost, and the point is recorded and counted.
    """

    #: Central-difference step of the fallback (relative to max(1, |theta_i|)): smooth-NLP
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
                  models: Mapping[str, Any] | Sequence[Any] | None = None, seed: int = 0,
                  n_starts: int = 3, maxiter: int = 30, gradient: str = "exact",
                  belief_model: Any = None, backend: str = "casadi",
                  certificate_backend: str = "qp", rtol: float = CERTIFICATE_RTOL,
                  solver_options: dict[str, Any] | None = None,
                  progress: Progress | None = None) -> SearchResult:
    r"""The belief search for an OL :class:`~stackopt.convex.ConvexGame`, through a backend.

    Every pair is evaluated as :func:`stackopt.simulate_belief_update` with
    ``backend`` (default the CasADi KKT backend) plays it: the leader plans
    against the belief's KKT system, the TRUE follower (with its constraints)
    responds.  A belief of a family is ``belief_model`` (default the true
    follower: same constraints) with the family's quadratic cost
    (:meth:`PlayerModel.with_quadratic`).

    Parameters
    ----------
    game : ConvexGame
        With a quadratic true follower (``game.follower.quadratic``) for the
        continuous families (the family is built around it).
    x0, tau, family, models, seed, n_starts
        As in :func:`search`; a finite family may hold
        :class:`~stackopt.convex.PlayerModel` or QuadraticCost entries.
    maxiter : int
        L-BFGS-B iterations per start.
    gradient : {"exact", "fd"}
        Continuous families.  ``"exact"`` (default, needs ``backend="casadi"``):
        implicit differentiation of the backend's NLP solutions (see Notes).
        ``"fd"`` (alias ``"finite_difference"``): scipy's 2-point differences
        of the realized cost through :func:`stackopt.simulate_belief_update`
        (the baseline).
    belief_model : PlayerModel, optional
        The follower model whose constraints the beliefs keep (default the
        true follower).  ``PlayerModel.from_quadratic(cost, "follower")`` gives
        unconstrained beliefs: then the leader's problem is a smooth NLP even
        when the true follower has input limits.
    backend : str
        The evaluating backend.
    certificate_backend : str
        The second, independent path (default ``"qp"``: a cvxpy/Clarabel QP of
        the same play).  If it refuses the game (e.g. a belief with inequality
        constraints is an MPCC there), the certificate does not pass and the
        status is ``optimal_inaccurate``.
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
    The exact gradient (:mod:`stackopt.sensitivity`): the realized cost is a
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
    from .backends import get_backend
    from .convex import ConvexGame, PlayerModel
    from .sensitivity import RealizedCostSensitivity

    if not isinstance(game, ConvexGame):
        raise GameError(f"game must be a ConvexGame, got {type(game).__name__}; LQGame: "
                        "use search")
    x0v = game.check_x0(x0)
    T = game.horizon
    if isinstance(tau, bool) or not isinstance(tau, (int, np.integer)) or not 1 <= tau <= T:
        raise GameError(f"tau must be an integer in 1..{T} (T = no update), got {tau!r}")
    gradient = "fd" if gradient == "finite_difference" else gradient
    if gradient not in ("exact", "fd"):
        raise GameError(f"gradient must be 'exact' or 'fd', got {gradient!r}")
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
            return simulate_belief_update(game, x0v, OPEN_LOOP, model(b1), model(b2), int(tau),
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
        start_points = _start_points(fam, 2, n_starts, seed)
        if exact:
            sens = RealizedCostSensitivity(game, x0v, int(tau), template,
                                           backend=get_backend(backend),
                                           solver_options=solver_options)
            if not sens.smooth:
                warnings.warn("search_convex: the beliefs carry follower inequalities, so the "
                              "leader's problem is an MPCC and has no exact gradient; using "
                              "central finite differences at every point (counted in "
                              "gradient_fallbacks; belief_model=PlayerModel.from_quadratic("
                              "..., 'follower') gives smooth beliefs)", RuntimeWarning,
                              stacklevel=2)
            cobj = _ConvexObjective(fam, realized, sens, penalty)
            best_z, best, starts = _multistart(cobj, start_points, bounds, maxiter, progress,
                                               jac=True)
            evals, fallbacks = cobj.evaluations, cobj.fallbacks
        else:
            def objective(z: FloatArray) -> float:
                c = realized(fam.belief(z[:d]), fam.belief(z[d:]))
                evals.append(Evaluation(z[:d].copy(), z[d:].copy(), c, "fd"))
                return c if np.isfinite(c) else penalty

            best_z, best, starts = _multistart(objective, start_points, bounds, maxiter,
                                               progress, jac=False)
        if best_z is None or (not best < true_cost and template is game.follower):
            # theta = 0 is the truth when the beliefs keep its constraints: never worse.
            best_z = np.zeros(2 * d)
        theta1, theta2 = best_z[:d], best_z[d:]
        b1, b2 = fam.belief(theta1), fam.belief(theta2)
        at_bounds = _on_bounds(fam, (theta1, theta2))
    best_sim = play(b1, b2)
    best_cost = float(best_sim.leader_cost) if best_sim.status.ok else float("nan")
    segs = tuple(float(c) for c in best_sim.segment_costs) if tau < T else (best_cost, 0.0)
    status = Status.OPTIMAL
    try:
        accepts = get_backend(certificate_backend).accepts(game, OPEN_LOOP)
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
        info=OPEN_LOOP, tau=int(tau), family=fam.name, b1=cost_b1, b2=cost_b2, theta1=theta1,
        theta2=theta2, best_cost=best_cost, best_segments=(segs[0], segs[1]),
        true_cost=true_cost, improvement=improvement,
        improvement_pct=100.0 * improvement / true_cost if true_cost else float("nan"),
        evaluations=evals, certificate=cert, status=status, starts=starts,
        at_bounds=at_bounds, gradient=gradient if isinstance(fam, ParametricFamily) else "",
        gradient_fallbacks=fallbacks)


def _finite_of_models(models: Mapping[str, Any] | Sequence[Any]) -> FiniteFamily:
    """A finite family whose entries may be PlayerModels (their quadratic cost is kept)."""
    from .convex import PlayerModel

    items = list(models.items()) if isinstance(models, Mapping) else \
        [(f"model{i}", m) for i, m in enumerate(models)]
    costs: dict[str, QuadraticCost] = {}
    for k, m in items:
        c = m.quadratic if isinstance(m, PlayerModel) else m
        if not isinstance(c, QuadraticCost):
            raise GameError(f"models[{k!r}] must be a QuadraticCost or a quadratic PlayerModel")
        costs[k] = c
    return FiniteFamily(costs)


# --------------------------------------------------------------------------
# Lower bound (OL): an exact convex QP
# --------------------------------------------------------------------------

def ol_bound_qp(game: LQGame, x0: ArrayLike, tau: int
                ) -> tuple[FloatArray, FloatArray, float, FloatArray, FloatArray]:
    r"""The OL bound's QP :math:`\min_v v^\top H v + 2 g^\top v + c` and the map to :math:`x_\tau`.

    With the TRUE follower's response :math:`u^F = \hat G v + \hat H x_0` to the
    whole plan :math:`v` (paper eq. br_ol_lq) the states are affine,
    :math:`x = a + M v`; after :math:`\tau` the OLSE under :math:`b^\star` from
    :math:`x_\tau` is optimal (Prop. 1) and its realized cost is a quadratic
    form :math:`x_\tau^\top W x_\tau`:

    .. math::

        f(v) = \sum_{t<\tau} (a_t + M_t v)^\top Q^L (a_t + M_t v) + v_t^\top R^L v_t
               + (a_\tau + M_\tau v)^\top W (a_\tau + M_\tau v).

    Returns
    -------
    H, g, c : the QP data
    a_tau, M_tau : ``x_tau = a_tau + M_tau @ v``
    """
    x0v = game.check_x0(x0)
    T, n, mL = game.horizon, game.n, game.m_leader
    if isinstance(tau, bool) or not isinstance(tau, (int, np.integer)) or not 1 <= tau <= T:
        raise GameError(f"tau must be an integer in 1..{T} (T = no update), got {tau!r}")
    Hp, GL = prediction_matrices(game.A, game.B_leader, T)
    _, GF = prediction_matrices(game.A, game.B_follower, T)
    G_hat, H_hat = _true_br_maps(game, T)
    a = (Hp + GF @ H_hat) @ x0v
    M = GL + GF @ G_hat
    QL, RL = game.leader.Q, game.leader.R
    H = np.zeros((mL * T, mL * T))
    g = np.zeros(mL * T)
    c = 0.0
    for t in range(tau):
        Mt, at = M[t * n:(t + 1) * n], a[t * n:(t + 1) * n]
        H += Mt.T @ QL @ Mt
        g += Mt.T @ QL @ at
        c += float(at @ QL @ at)
        H[t * mL:(t + 1) * mL, t * mL:(t + 1) * mL] += RL
    W = game.leader.Q_terminal if tau == T else _olse_cost_form(game.remaining(tau))
    Mt, at = M[tau * n:(tau + 1) * n], a[tau * n:(tau + 1) * n]
    H += Mt.T @ W @ Mt
    g += Mt.T @ W @ at
    c += float(at @ W @ at)
    return 0.5 * (H + H.T), g, c, at, Mt


def _true_br_maps(game: LQGame, T: int) -> tuple[FloatArray, FloatArray]:
    """The TRUE follower's affine OL response on horizon T: columns of the Riccati response.

    The response is linear in ``(u_leader, x0)``; applying the (stable) Riccati
    recursion to unit inputs avoids the batch formula's squared conditioning.
    """
    from .backends.lq import follower_response_open_loop

    n, mL, mF = game.n, game.m_leader, game.m_follower
    G_hat = np.empty((mF * T, mL * T))
    H_hat = np.empty((mF * T, n))
    zero_x, zero_u = np.zeros(n), np.zeros((T, mL))
    for k in range(mL * T):
        u = np.zeros(mL * T)
        u[k] = 1.0
        G_hat[:, k] = follower_response_open_loop(game.A, game.B_leader, game.B_follower,
                                                  game.follower, u.reshape(T, mL),
                                                  zero_x).reshape(-1)
    for k in range(n):
        H_hat[:, k] = follower_response_open_loop(game.A, game.B_leader, game.B_follower,
                                                  game.follower, zero_u,
                                                  np.eye(n)[k]).reshape(-1)
    return G_hat, H_hat


def _olse_cost_form(game: LQGame) -> FloatArray:
    r""":math:`W` with realized :math:`J^L_{0:T}(b^\star, x) = x^\top W x` (OLSE vs true BR)."""
    T, n, mL = game.horizon, game.n, game.m_leader
    Lbar = olse_maps(game).L.reshape(T * mL, n)
    Hp, GL = prediction_matrices(game.A, game.B_leader, T)
    _, GF = prediction_matrices(game.A, game.B_follower, T)
    G_hat, H_hat = _true_br_maps(game, T)
    N = Hp + GL @ Lbar + GF @ (G_hat @ Lbar + H_hat)
    Qbar = np.kron(np.eye(T + 1), game.leader.Q)
    Qbar[-n:, -n:] = game.leader.Q_terminal
    Rbar = np.kron(np.eye(T), game.leader.R)
    W = N.T @ Qbar @ N + Lbar.T @ Rbar @ Lbar
    return 0.5 * (W + W.T)


def ol_lower_bound(game: LQGame, x0: ArrayLike, tau: int) -> LowerBound:
    r"""The least realized leader cost of ANY OL strategy with an update at :math:`\tau`.

    Any plan :math:`v` announced at 0 (the true follower responds to all of
    it), then the OLSE under :math:`b^\star` from :math:`x_\tau` (optimal there
    by Prop. 1).  Every belief pair is such a strategy, so the value bounds the
    search from below.  The QP of :func:`ol_bound_qp` is convex (its Hessian is
    a sum of PSD terms); it is solved exactly by least squares (the tail of the
    plan may leave free directions: the minimum-norm minimizer is returned).

    Returns
    -------
    LowerBound
    """
    from .solving import solve

    x0v = game.check_x0(x0)
    H, g, c, a_tau, M_tau = ol_bound_qp(game, x0v, tau)
    v, *_ = np.linalg.lstsq(H, -g, rcond=None)
    value = float(v @ H @ v + 2.0 * g @ v + c)
    rank = int(np.linalg.matrix_rank(H))
    T, mL = game.horizon, game.m_leader
    plan: FloatArray = np.asarray(v, dtype=float).reshape(T, mL)
    x_tau = a_tau + M_tau @ v
    # Re-play with the independent numpy pieces: Riccati BR, rollout, solve().
    from .backends.lq import follower_response_open_loop, rollout

    uF = follower_response_open_loop(game.A, game.B_leader, game.B_follower, game.follower,
                                     plan, x0v)
    x = rollout(game.A, game.B_leader, game.B_follower, x0v, plan, uF)
    first = game.leader.segment(x, plan, 0, tau)
    if tau == game.horizon:
        resim = first
    else:
        second = solve(game.remaining(tau), x[tau], info=OPEN_LOOP)
        resim = first + second.leader_cost
    return LowerBound(value=value, plan=plan, x_tau=x_tau, resimulated=float(resim),
                      hessian_rank=rank)


# --------------------------------------------------------------------------
# FB: best-known gains (IPOPT) and the Markov-perfectness check
# --------------------------------------------------------------------------

def _gain_nlp(realized: _Realized, split: bool, starts: list[FloatArray]
              ) -> tuple[float, FloatArray, list[str]]:
    """Minimize the realized FB cost over gains with IPOPT from several starts."""
    ca, g = realized.ca, realized.game
    T, tau, mL, n = g.horizon, realized.tau, g.m_leader, g.n
    k1 = T * mL * n
    k2 = (T - tau) * mL * n if split else 0
    z = ca.SX.sym("K", k1 + k2)

    def gains(vec: Any, count: int) -> list[Any]:
        return [ca.reshape(vec[t * mL * n:(t + 1) * mL * n], mL, n) for t in range(count)]

    K1 = gains(z[:k1], T)
    if split:
        K2 = gains(z[k1:], T - tau)
        first, second = realized.play(K1, lambda _x: K2)
        J = first + second
    else:
        J, _ = realized.segment(K1, ca.DM(realized.x0), T)
    solver = ca.nlpsol("gains", "ipopt", {"x": z, "f": J},
                       {"print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes",
                        "ipopt.max_iter": 500, "ipopt.tol": 1e-10})
    value = ca.Function("J", [z], [J])
    best_cost, best_z, statuses = math.inf, starts[0], []
    for z0 in starts:
        sol = solver(x0=z0)
        statuses.append(str(solver.stats()["return_status"]))
        zs = np.array(sol["x"], dtype=float).reshape(-1)
        cost = float(value(zs))
        if np.isfinite(cost) and cost < best_cost:
            best_cost, best_z = cost, zs
    return best_cost, best_z, statuses


def _gain_vector(K: FloatArray) -> FloatArray:
    # CasADi reshapes column-major: store each gain (m_L x n) column-major.
    return np.concatenate([k.reshape(-1, order="F") for k in K] + [np.zeros(0)])


def _gain_array(vec: FloatArray, count: int, mL: int, n: int) -> FloatArray:
    return np.stack([vec[t * mL * n:(t + 1) * mL * n].reshape(mL, n, order="F")
                     for t in range(count)])


def _perturbed(rng: np.random.Generator, vec: FloatArray) -> FloatArray:
    return vec + rng.normal(0.0, 1.0, vec.shape) * (0.3 * np.abs(vec) + 0.05)


def fb_best_gains(game: LQGame, x0: ArrayLike, tau: int, *, seed: int = 0, n_starts: int = 4,
                  extra_starts: Sequence[tuple[QuadraticCost, QuadraticCost]] = ()
                  ) -> GainSearch:
    r"""Best-known FB leader gains with an update at :math:`\tau` (local NLP, NOT a bound).

    Decision variables: the gains :math:`K^1_{0:T-1}` announced at 0 (the true
    follower responds to all of them, so the never-played tail matters) and
    :math:`K^2_{\tau:T-1}` announced at :math:`\tau`; objective: the realized
    :math:`J^L_{0:\tau-1} + J^L_{\tau:T}`.  IPOPT from the FSE under
    :math:`b^\star`, from the FSE gains of every pair in ``extra_starts`` (so
    the result is never worse than a belief pair found by :func:`search`), and
    from seeded random perturbations.
    """
    realized = _Realized(game, np.asarray(x0, dtype=float).reshape(-1), FEEDBACK, tau)
    T, mL, n = game.horizon, game.m_leader, game.n
    rng = np.random.default_rng(seed)

    def start_of(b1: QuadraticCost | None, b2: QuadraticCost | None) -> FloatArray:
        K1, _ = fse_gains(game, b1)
        K2, _ = fse_gains(game.remaining(tau), b2) if tau < T else (np.zeros((0, mL, n)), None)
        return np.concatenate([_gain_vector(K1), _gain_vector(K2)])

    base = start_of(None, None)
    starts = [base] + [start_of(p, q) for p, q in extra_starts]
    starts += [_perturbed(rng, base) for _ in range(max(0, n_starts - 1))]
    cost, z, statuses = _gain_nlp(realized, tau < T, starts)
    k1 = T * mL * n
    return GainSearch(cost=cost, K_first=_gain_array(z[:k1], T, mL, n),
                      K_second=_gain_array(z[k1:], T - tau, mL, n) if tau < T else None,
                      starts=len(starts), statuses=statuses)


def markov_perfect_check(game: LQGame, x0: ArrayLike, *, seed: int = 0, n_starts: int = 4,
                         rtol: float = 1e-8) -> MarkovCheck:
    r"""Def. 3 at :math:`t = 0`: the FSE under :math:`b^\star` against all gain sequences.

    .. math::

        \text{miss} = J^L_{0:T}(K^{L\star}, b^\star(K^{L\star}))
          - \min_{K^L_{0:T-1}} J^L_{0:T}(K^L, b^\star(K^L)),

    the minimum by IPOPT (multi-start, local): a positive miss proves the FSE
    is not Markov perfect (a gain sequence that does better is exhibited);
    a zero miss is evidence, not proof, of Markov perfectness.
    """
    T, mL, n = game.horizon, game.m_leader, game.n
    realized = _Realized(game, np.asarray(x0, dtype=float).reshape(-1), FEEDBACK, T)
    rng = np.random.default_rng(seed)
    base = _gain_vector(fse_gains(game)[0])
    starts = [base] + [_perturbed(rng, base) for _ in range(max(0, n_starts - 1))]
    best, z, statuses = _gain_nlp(realized, False, starts)
    fse_cost = simulated_cost(game, realized.x0, FEEDBACK, None, None, T)
    miss = fse_cost - best
    gains = GainSearch(cost=best, K_first=_gain_array(z, T, mL, n), K_second=None,
                       starts=len(starts), statuses=statuses)
    return MarkovCheck(fse_cost=fse_cost, best_cost=best, miss=miss,
                       markov_perfect=bool(miss <= rtol * max(1.0, abs(fse_cost))),
                       gains=gains)


# --------------------------------------------------------------------------
# Inverse construction (proof of Prop. 2)
# --------------------------------------------------------------------------

def inverse_belief(game: LQGame, x0: ArrayLike, info: str, target: ArrayLike,
                   family: ParametricFamily | FiniteFamily, *, seed: int = 0,
                   n_starts: int = 4) -> InverseResult:
    r"""The belief whose equilibrium reproduces a target leader strategy best.

    .. math::

        \min_{b \in \mathcal F} \| s(b) - s_{target} \|_2^2,

    with :math:`s(b)` the OLSE plan from ``x0`` (OL, target shape (T', m_L))
    or the FSE leader gains (FB, target shape (T', m_L, n)) on the horizon
    :math:`T'` of the target (the game's last :math:`T'` steps).  Continuous
    families: scipy ``least_squares`` with the CasADi Jacobian, multi-start;
    finite: every model.  As in the proof of Prop. 2, a zero residual means
    the target strategy is an equilibrium for some belief.
    """
    import scipy.optimize

    if info not in INFOS:
        raise GameError(f"info must be one of {INFOS}, got {info!r}")
    tgt = np.asarray(target, dtype=float)
    mL, n = game.m_leader, game.n
    expect = (mL,) if info == OPEN_LOOP else (mL, n)
    if tgt.ndim != 1 + len(expect) or tgt.shape[1:] != expect or \
            not 1 <= tgt.shape[0] <= game.horizon:
        dims = ", ".join(map(str, expect))
        raise GameError(f"target has shape {tgt.shape}, expected (T', {dims}) "
                        f"with 1 <= T' <= {game.horizon}")
    horizon = tgt.shape[0]
    sub = game.with_horizon(horizon)
    x0v = game.check_x0(x0)
    norm = max(float(np.linalg.norm(tgt)), 1e-300)

    def strategy_np(b: QuadraticCost) -> FloatArray:
        if info == OPEN_LOOP:
            return np.einsum("tmn,n->tm", olse_maps(sub, b).L, x0v)
        return fse_gains(sub, b)[0]

    if isinstance(family, FiniteFamily):
        res = [float(np.linalg.norm(strategy_np(b) - tgt)) for b in family.models]
        k = int(np.argmin(res))
        return InverseResult(family.models[k], None, res[k], res[k] / norm,
                             strategy_np(family.models[k]))
    realized = _Realized(sub, x0v, info, horizon)
    ca = realized.ca
    th = realized.sym.sym("theta", family.dim)
    mats = tuple(family.function(th))
    if info == OPEN_LOOP:
        s = realized.olse_plan(mats, horizon, ca.DM(x0v))
        flat_target = tgt.reshape(-1)
    else:
        s = ca.vertcat(*[ca.vec(K) for K in realized.fse_gains(mats, horizon)])
        flat_target = _gain_vector(tgt)
    r = s - ca.DM(flat_target)
    fr = ca.Function("r", [th], [r])
    fj = ca.Function("J", [th], [ca.jacobian(r, th)])

    def resid(z: FloatArray) -> FloatArray:
        out = np.array(fr(z), dtype=float).reshape(-1)
        return np.where(np.isfinite(out), out, 1e6 * norm)

    def jac(z: FloatArray) -> FloatArray:
        out = np.array(fj(z), dtype=float)
        return np.where(np.isfinite(out), out, 0.0)

    rng = np.random.default_rng(seed)
    starts = [np.zeros(family.dim)] + [family.random_theta(rng) for _ in range(n_starts - 1)]
    best_z, best = starts[0], math.inf
    for z0 in starts:
        sol = scipy.optimize.least_squares(resid, z0, jac=jac, bounds=(family.lower,
                                                                        family.upper),
                                           xtol=1e-14, ftol=1e-14, gtol=1e-14, max_nfev=500)
        val = float(np.linalg.norm(resid(sol.x)))
        if val < best:
            best_z, best = np.array(sol.x, dtype=float), val
    belief = family.belief(best_z)
    reproduced = strategy_np(belief)
    residual = float(np.linalg.norm(reproduced - tgt))
    return InverseResult(belief, best_z, residual, residual / norm, reproduced)


# --------------------------------------------------------------------------
# The command line
# --------------------------------------------------------------------------

def _finite_or_null(obj: Any) -> Any:
    """NaN/inf -> None throughout, so that the output is strict JSON."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite_or_null(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_finite_or_null(v) for v in obj]
    return obj


def _problem_models(problem: Any) -> Mapping[str, QuadraticCost]:
    """The finite family of a problem: ``extras["models"]`` or {truth, alternative}."""
    models = problem.extras.get("models") if isinstance(problem.extras, Mapping) else None
    if models:
        return models if isinstance(models, Mapping) else \
            {f"model{i}": m for i, m in enumerate(models)}
    truth = problem.game.follower
    out: dict[str, QuadraticCost] = {
        "truth": truth if isinstance(truth, QuadraticCost) else truth.quadratic}
    if problem.alternative is not None:
        out["alternative"] = problem.alternative
    return out


def _fmt_cost(c: QuadraticCost) -> str:
    def mat(a: FloatArray) -> str:
        return f"{a[0, 0]:.6g}" if a.size == 1 else np.array2string(a, precision=4,
                                                                    suppress_small=True)
    return f"Q={mat(c.Q)}, R={mat(c.R)}"


def format_table(res: SearchResult) -> str:
    """The search outcome as a text table."""
    rows = [("true pair (b*, b*)", f"{res.true_cost:.6f}"),
            ("best pair", f"{res.best_cost:.6f}"),
            ("  J_0:tau-1 / J_tau:T", f"{res.best_segments[0]:.6f} / {res.best_segments[1]:.6f}"),
            ("  b1", _fmt_cost(res.b1)), ("  b2", _fmt_cost(res.b2)),
            ("improvement", f"{res.improvement:.6f} ({res.improvement_pct:.3f} %)"),
            ("pairs evaluated", str(len(res.evaluations))),
            ("parameters on a box bound", str(res.at_bounds)),
            *([("gradient", f"{res.gradient} ({res.gradient_fallbacks} finite-difference "
                            f"fallbacks)")] if res.gradient else []),
            ("certificate", f"{'passed' if res.certificate.passed else 'FAILED'} "
                            f"(rel diff {res.certificate.rel_diff:.2e}, "
                            f"{res.certificate.second_path})")]
    if res.lower_bound is not None:
        rows.append(("lower bound (any OL plan)", f"{res.lower_bound.value:.6f}"))
        if res.gap_closed is not None:
            rows.append(("gap closed", f"{100 * res.gap_closed:.2f} %"))
    if res.best_known is not None:
        rows.append(("best-known gains (not a bound)", f"{res.best_known.cost:.6f}"))
    if res.markov is not None:
        rows.append(("Markov perfect (Def. 3, t=0)",
                     f"{res.markov.markov_perfect} (FSE misses by {res.markov.miss:.6g})"))
    if res.inverse is not None:
        rows.append(("inverse construction residual",
                     f"{res.inverse.residual:.3e} (relative {res.inverse.relative_residual:.3e};"
                     f" target: {res.inverse.target or 'user'})"))
    width = max(len(k) for k, _ in rows)
    head = f"search: info={res.info}, tau={res.tau}, family={res.family}"
    return "\n".join([head] + [f"{k:<{width}}  {v}" for k, v in rows])


def search_cli(args: Any) -> None:
    """``stackopt search PROBLEM --info ... --tau K [--family ...] [--seed S] [--json]``."""
    from .problems import get

    problem = get(args.problem)
    n_starts = 8 if isinstance(problem.game, LQGame) else 3
    family: str | FiniteFamily = args.family
    models = _problem_models(problem) if args.family == "finite" else None
    total = len(models) ** 2 if models is not None else n_starts
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm ships with the dev extra
        tqdm = None
    bar = tqdm(total=total, desc=f"search {problem.name}", unit="start" if models is None
               else "pair", file=sys.stderr, leave=False) if tqdm is not None else None
    update = bar.update if bar is not None else None
    try:
        if isinstance(problem.game, LQGame):
            res = search(problem.game, problem.x0, args.info, args.tau, family, models=models,
                         seed=args.seed, n_starts=n_starts, progress=update)
        else:
            if args.info != OPEN_LOOP:
                raise GameError(f"{type(problem.game).__name__} problems are searched in "
                                f"open loop only (the casadi backend), got --info {args.info}")
            res = search_convex(problem.game, problem.x0, args.tau, family, models=models,
                                seed=args.seed, progress=update)
    finally:
        if bar is not None:
            bar.close()
    if args.json:
        print(json.dumps(_finite_or_null(res.to_dict()), allow_nan=False))
    else:
        print(format_table(res))
