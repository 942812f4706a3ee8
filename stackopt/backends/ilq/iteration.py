r"""The iterated-LQ iteration: feedback Stackelberg equilibria of convex and nonlinear games.

The algorithm (iterative LQ games, in the feedback Stackelberg pattern of the
paper): around the current trajectory :math:`(\bar x, \bar u^L, \bar u^F)`

1. linearize the dynamics (first order: their second derivatives are not
   used) and quadratize both players' costs (the full Hessian in
   :math:`(x, u^L, u^F)`, cross terms included) -- by CasADi, once per game;
2. solve the LQ feedback Stackelberg game of that approximation with affine
   terms (:func:`stackopt.lq.affine.fse_affine`, the leader anticipating the
   follower's affine response);
3. roll the new policies out through the true dynamics, the feedforward
   terms scaled by a step :math:`\alpha \in \{1, 1/2, \dots\}` (a backtracking
   line search on the fixed-point measure below);
4. repeat until the fixed-point measure -- the feedforward terms
   :math:`\max(|k^L|, |k^F|) / \max(1, |\bar u|)` of the LQ solution around
   the current trajectory, i.e. how far that trajectory is from the rollout
   of its own LQ equilibrium -- is below ``tol / 10``.

A Levenberg-Marquardt term on the two inverted stage Hessians is used only
when an approximation is not strictly convex; an iterate with a non-zero
term is never returned as converged.  Constraints (input bounds, affine and
convex stage constraints of either player) enter each player's cost as an
augmented Lagrangian (PHR): an outer loop updates the multipliers and the
penalty until the violation is below ``tol``; the returned policies are the
fixed point of the game augmented with the final multipliers.  A bound the
equilibrium sits exactly on, with a vanishing multiplier (the leader placing
the follower at the switch of its response, common with binding follower
bounds), is a kink of the penalty where the LQ models flip between the row
on and off and the iteration cycles; when the iteration stalls, the rows at
or beyond their bounds are held as equalities of the augmented Lagrangian
(an active-set step, :func:`_clamped`), and a held row is released at a
multiplier update when its multiplier turns negative (a held row with a
negative multiplier is not converged).

A warm start (a previous result, e.g. the last plan when re-planning) replays
its policies from the new initial state and starts the outer loop from its
multipliers and penalty.  Near the fixed point each iteration costs one LQ
solve: the Anderson-mixed step is solved first and taken when it decreases
the measure, the full step only when it does not.

The backend (:class:`stackopt.backends.ilq.backend.ILQBackend`) computes the leader's
strategy against the belief by this iteration; the shared pipeline
(:func:`stackopt.pipeline.realize.realize_feedback`) realizes the TRUE follower's response
-- its own iterated-LQ feedback best response to the announced affine leader
policy -- and checks the fixed point independently.
Games with a sequence of followers go to :mod:`stackopt.backends.ilq.followers`
(the same iteration, the followers' controls stacked).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ...exceptions import GameError
from ...games.convex import PlayerModel
from ...games.nonlinear import BufferedFunction, NonlinearGame
from ...lq.affine import AffineFSE, LQApproximation, NotConvexError, QuadraticModel, fse_affine
from ...residuals import DEFAULT_TOL, check_tol, relative
from ...residuals.general import AffinePolicies
from ...result import Result, Status
from ..base import COMMON_OPTIONS, check_options

FloatArray = NDArray[np.float64]

#: Raw outcomes of the iteration -> Status.
STATUS_MAP = {"converged": Status.OPTIMAL, "max_iter": Status.USER_LIMIT,
              "stalled": Status.SOLVER_ERROR, "diverged": Status.SOLVER_ERROR,
              "not_convex": Status.SOLVER_ERROR}

#: Iterations without a 10% decrease of the best fixed-point measure before giving up:
#: the iteration is a fixed-point iteration, not a descent method, and its fixed point
#: can repel (e.g. where a penalty's curvature changes fast along the leader's choices).
STALL_ITERATIONS = 25

DEFAULT_MAX_ITER = 200
#: Step halvings of the line search before the smallest step is taken anyway.
LINE_SEARCH_STEPS = 12
#: Augmented-Lagrangian penalty: initial value, growth, largest value.
PENALTY = (10.0, 10.0, 1e8)
SMOOTHING = 1.0


def _smooth_max(s: Any, eps: Any) -> Any:
    r""":math:`(s + \sqrt{s^2 + \epsilon^2}) / 2`, a smooth :math:`\max(0, s)`."""
    return (s + (s * s + eps * eps) ** 0.5) / 2


# --------------------------------------------------------------------------
# Derivatives: CasADi functions of all stages at once, built once per game
# --------------------------------------------------------------------------

def _constraint_rows(model: PlayerModel, x: Any, u: Any, t: int,
                     m: int) -> tuple[list[Any], list[Any]]:
    """The player's stage constraints as CasADi rows ``g <= 0`` and ``h == 0``."""
    import casadi as ca

    ineq: list[Any] = []
    eq: list[Any] = []
    lo, hi = model.lower(m), model.upper(m)
    for i in range(m):
        if np.isfinite(lo[i]):
            ineq.append(lo[i] - u[i])
        if np.isfinite(hi[i]):
            ineq.append(u[i] - hi[i])
    n = x.shape[0]
    for con in model.linear_constraints:
        rows = ca.mtimes(ca.DM(con.state_matrix(n)), x) + ca.mtimes(ca.DM(con.C_u), u) \
            - ca.DM(con.d)
        (eq if con.equality else ineq).extend(ca.vertsplit(rows))
    if model.inequalities is not None:
        ineq.extend(ca.vertsplit(ca.vec(ca.SX(model.inequalities(x, u, t)))))
    if model.equalities is not None:
        eq.extend(ca.vertsplit(ca.vec(ca.SX(model.equalities(x, u, t)))))
    return ineq, eq


class PlayerDerivatives:
    r"""A player's augmented stage costs, quadratized at all stages by one CasADi call.

    The augmented Lagrangian of the player's own constraints at multipliers
    :math:`(\lambda, \nu)` and penalty :math:`\rho` is added to its cost:
    :math:`\frac{1}{2\rho} \sum (\max(0, \lambda + \rho g)^2 - \lambda^2)
    + \nu^\top h + \frac\rho2 |h|^2`.  ``control``: a follower's own rows of
    :math:`u^F` when it stacks several followers' controls (all of them by default).
    """

    def __init__(self, game: NonlinearGame, model: PlayerModel, role: str,
                 control: slice = slice(None)) -> None:
        import casadi as ca

        n, mL, mF, T = game.n, game.m_leader, game.m_follower, game.horizon
        first, last, _ = control.indices(mF)
        m = mL if role == "leader" else last - first
        self.quadratic = model.quadratic if not model.has_constraints else None
        self.role = role
        self.own = slice(n, n + mL) if role == "leader" else \
            slice(n + mL + first, n + mL + last)
        X = ca.SX.sym("X", n, T + 1)
        UL = ca.SX.sym("UL", mL, T)
        UF = ca.SX.sym("UF", mF, T)
        # a follower's functions receive its own controls
        UF_own = UF if control == slice(None) else UF[first:last, :]
        rho = ca.SX.sym("rho")
        eps = ca.SX.sym("eps")
        rows = []
        for t in range(T):
            u = UL[:, t] if role == "leader" else UF_own[:, t]
            rows.append(_constraint_rows(model, X[:, t], u, t + game.time_offset, m))
        self.p = len(rows[0][0]) if rows else 0
        self.q = len(rows[0][1]) if rows else 0
        if any(len(g) != self.p or len(h) != self.q for g, h in rows):
            raise GameError(f"{role}'s constraints must have the same number of rows at "
                            "every stage")
        LAM = ca.SX.sym("lam", self.p, T)
        CL = ca.SX.sym("clamp", self.p, T)
        NU = ca.SX.sym("nu", self.q, T)
        Hs, gs, G, Hc = [], [], [], []
        total = ca.SX(0)
        for t in range(T):
            z = ca.vertcat(X[:, t], UL[:, t], UF[:, t])
            cost = ca.SX(model.stage_cost(X[:, t], UL[:, t],
                                          UF[:, t] if role == "leader" else UF_own[:, t],
                                          t + game.time_offset))
            if cost.numel() != 1:
                raise GameError(f"{role}.stage_cost must return a scalar, got shape "
                                f"{cost.shape}")
            g_rows, h_rows = rows[t]
            if self.p:
                gv = ca.vertcat(*g_rows)
                lam, clamp = LAM[:, t], CL[:, t]
                # a clamped row is an equality of the augmented Lagrangian (no kink)
                free = (_smooth_max(lam + rho * gv, eps) ** 2 - lam ** 2) / (2 * rho)
                fixed = lam * gv + rho / 2 * gv ** 2
                cost += ca.sum1((1 - clamp) * free + clamp * fixed)
                G.append(gv)
            if self.q:
                hv = ca.vertcat(*h_rows)
                cost += ca.dot(NU[:, t], hv) + rho / 2 * ca.sumsqr(hv)
                Hc.append(hv)
            H, g = ca.hessian(cost, z)
            total += cost
            Hs.append(H)
            gs.append(g)
        xT = X[:, T]
        terminal = ca.SX(model.terminal_cost(xT))
        if terminal.numel() != 1:
            raise GameError(f"{role}.terminal_cost must return a scalar, got shape "
                            f"{terminal.shape}")
        HT, gT = ca.hessian(terminal, xT)
        outs = [ca.horzcat(*Hs), ca.horzcat(*gs), HT, gT, total + terminal]
        self.quad_fn = BufferedFunction("quad", [X, UL, UF, LAM, NU, rho, eps, CL], outs)
        self.cons_fn = BufferedFunction("cons", [X, UL, UF],
                                        [ca.horzcat(*G) if G else ca.SX(0, T),
                                         ca.horzcat(*Hc) if Hc else ca.SX(0, T)])
        self.sizes = (n, mL, mF, T)

    def quadratize(self, x: FloatArray, uL: FloatArray, uF: FloatArray,
                   mult: Multipliers) -> QuadraticModel:
        """The quadratic model at a trajectory (z-gradient and Hessian at every stage)."""
        n, mL, mF, T = self.sizes
        N = n + mL + mF
        if self.quadratic is not None:  # exact and cheap: no CasADi call
            c = self.quadratic
            own = self.own
            H = np.zeros((N, N))
            H[:n, :n] = c.Q + c.Q.T
            H[own, own] = c.R + c.R.T
            z = np.concatenate([x[:-1], uL, uF], axis=1)
            HT = c.Q_terminal + c.Q_terminal.T
            if not c.is_plain:  # the cost's cross and linear terms (2x'Su + 2q'x + 2r'u)
                H[:n, own], H[own, :n] = 2.0 * c.S, 2.0 * c.S.T
                lin = np.zeros(N)
                lin[:n], lin[own] = 2.0 * c.q, 2.0 * c.r
                gq, gTq = z @ H.T, HT @ x[-1]
                value = (0.5 * (float(np.sum(gq * z)) + float(gTq @ x[-1]))
                         + float(np.sum(z @ lin)) + 2.0 * float(c.q_terminal @ x[-1]))
                return QuadraticModel(np.broadcast_to(H, (T, N, N)), gq + lin, HT,
                                      gTq + 2.0 * c.q_terminal, value)
            g = z @ H.T
            gT = HT @ x[-1]
            return QuadraticModel(np.broadcast_to(H, (T, N, N)), g, HT, gT,
                                  0.5 * (float(np.sum(g * z)) + float(gT @ x[-1])))
        H, g, HT, gT, total = self.quad_fn(x.T, uL.T, uF.T, mult.lam, mult.nu, mult.rho,
                                           mult.eps, mult.clamp_mask)
        H = np.asarray(H).reshape(N, T, N).transpose(1, 0, 2)
        return QuadraticModel(H, np.asarray(g).T, np.asarray(HT), np.asarray(gT).ravel(),
                              float(total.item()))

    def constraints(self, x: FloatArray, uL: FloatArray,
                    uF: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Constraint values ``g`` (p, T) and ``h`` (q, T) at a trajectory."""
        T = self.sizes[3]
        if not (self.p or self.q):
            return np.zeros((0, T)), np.zeros((0, T))
        g, h = self.cons_fn(x.T, uL.T, uF.T)
        return np.asarray(g).reshape(self.p, T), np.asarray(h).reshape(self.q, T)


@dataclass
class Multipliers:
    """Augmented-Lagrangian state of one player: multipliers, penalty, held rows.

    ``clamp`` (p, T), when set, marks the inequality rows held as equalities
    (the active-set step of :func:`iterate`).
    """

    lam: FloatArray
    nu: FloatArray
    rho: float
    eps: float = 1.0
    clamp: NDArray[np.bool_] | None = None

    @property
    def clamp_mask(self) -> FloatArray:
        """The clamped rows as 0/1 (p, T): held as equalities (see :func:`iterate`)."""
        return np.zeros(self.lam.shape) if self.clamp is None else self.clamp.astype(float)

    def estimate(self, g: FloatArray) -> FloatArray:
        """The multipliers' next estimate: PHR, and the equality step on clamped rows."""
        free = _smooth_max(self.lam + self.rho * g, self.eps)
        if self.clamp is None:
            return np.asarray(free)
        return np.where(self.clamp, self.lam + self.rho * g, free)

    @classmethod
    def zero(cls, d: PlayerDerivatives) -> Multipliers:
        """No multipliers yet, the initial penalty and smoothing."""
        T = d.sizes[3]
        return cls(np.zeros((d.p, T)), np.zeros((d.q, T)), PENALTY[0], SMOOTHING)

    def update(self, g: FloatArray, h: FloatArray) -> Multipliers:
        """The PHR multiplier step; the penalty grows and the smoothing shrinks with it."""
        return Multipliers(self.estimate(g), self.nu + self.rho * h,
                           min(self.rho * PENALTY[1], PENALTY[2]),
                           max(self.eps / PENALTY[1], 1e-14), self.clamp)


class DynamicsDerivatives:
    """The dynamics and their Jacobians at all stages (matrices of linear games as given)."""

    def __init__(self, game: NonlinearGame) -> None:
        self.game = game
        n, mL, mF, T = game.n, game.m_leader, game.m_follower, game.horizon
        self.sizes = (n, mL, mF, T)
        self.fn = None
        self.roller: Any = None
        if game.linear is not None:
            return
        import casadi as ca

        X = ca.SX.sym("X", n, T)
        UL = ca.SX.sym("UL", mL, T)
        UF = ca.SX.sym("UF", mF, T)
        F, J = [], []
        for t in range(T):
            z = ca.vertcat(X[:, t], UL[:, t], UF[:, t])
            f = ca.vec(ca.SX(game.dynamics(X[:, t], UL[:, t], UF[:, t], t + game.time_offset)))
            F.append(f)
            J.append(ca.jacobian(f, z))
        self.fn = BufferedFunction("lin", [X, UL, UF], [ca.horzcat(*F), ca.horzcat(*J)])
        self.roller = self._roller(game)

    @staticmethod
    def _roller(game: NonlinearGame) -> Any:
        """One CasADi function for the closed-loop rollout of affine policies (see _rollout)."""
        import casadi as ca

        n, mL, mF, T = game.n, game.m_leader, game.m_follower, game.horizon
        x0 = ca.SX.sym("x0", n)
        Xb, ULb, UFb, base = (ca.SX.sym(k, r, c) for k, r, c in
                              (("Xb", n, T + 1), ("ULb", mL, T), ("UFb", mF, T),
                               ("base", mL, T)))
        KL, kL = ca.SX.sym("KL", mL * n, T), ca.SX.sym("kL", mL, T)
        Px, PL = ca.SX.sym("Px", mF * n, T), ca.SX.sym("PL", mF * mL, T)
        kF, alpha = ca.SX.sym("kF", mF, T), ca.SX.sym("alpha")
        xs, uLs, uFs = [x0], [], []
        for t in range(T):
            dx = xs[-1] - Xb[:, t]
            # the gains were flattened row-major by numpy: reshape(m, n) row by row
            K = ca.reshape(KL[:, t], n, mL).T
            uL = base[:, t] + alpha * kL[:, t] - ca.mtimes(K, dx)
            duL = uL - ULb[:, t]
            uF = UFb[:, t] + alpha * kF[:, t] - ca.mtimes(ca.reshape(Px[:, t], n, mF).T, dx) \
                - ca.mtimes(ca.reshape(PL[:, t], mL, mF).T, duL)
            xs.append(ca.vec(ca.SX(game.dynamics(xs[-1], uL, uF, t + game.time_offset))))
            uLs.append(uL)
            uFs.append(uF)
        return BufferedFunction("rollout", [x0, Xb, ULb, UFb, base, KL, kL, Px, PL, kF, alpha],
                         [ca.horzcat(*xs), ca.horzcat(*uLs), ca.horzcat(*uFs)])

    def linearize(self, x: FloatArray, uL: FloatArray,
                  uF: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        r"""``A, B_leader, B_follower`` (stacked per stage) and :math:`f_t(\bar z_t)` (T, n)."""
        n, mL, mF, T = self.sizes
        if self.fn is None:
            assert self.game.linear is not None
            A, BL, BF = (np.broadcast_to(M, (T, *M.shape)) if M.ndim == 2 else M
                         for M in self.game.linear)
            f = (np.einsum("tij,tj->ti", A, x[:-1]) + np.einsum("tij,tj->ti", BL, uL)
                 + np.einsum("tij,tj->ti", BF, uF))
            return A, BL, BF, f
        F, J = self.fn(x[:-1].T, uL.T, uF.T)
        J = np.asarray(J).reshape(n, T, n + mL + mF).transpose(1, 0, 2)
        return (np.ascontiguousarray(J[:, :, :n]), np.ascontiguousarray(J[:, :, n:n + mL]),
                np.ascontiguousarray(J[:, :, n + mL:]), np.asarray(F).T)


# --------------------------------------------------------------------------
# The iteration
# --------------------------------------------------------------------------

@dataclass
class Iterate:
    """A trajectory, the LQ solution around it and its fixed-point measure."""

    x: FloatArray
    u_leader: FloatArray
    u_follower: FloatArray
    approx: LQApproximation
    solution: AffineFSE
    measure: float
    regularization: float
    consistent: bool = True


@dataclass
class IterationReport:
    """How an iteration ended: the last iterate, its raw outcome and counts."""

    last: Iterate
    outcome: str
    iterations: int
    multipliers: dict[str, Multipliers] = field(default_factory=dict)
    violation: float = 0.0
    history: list[float] = field(default_factory=list)


class Problem:
    """One game with a leader model and a follower model: approximations and rollouts."""

    def __init__(self, dynamics: DynamicsDerivatives, leader: PlayerDerivatives,
                 follower: PlayerDerivatives) -> None:
        self.dyn = dynamics
        self.players = {"leader": leader, "follower": follower}

    def approximate(self, x: FloatArray, uL: FloatArray, uF: FloatArray,
                    mults: dict[str, Multipliers]) -> LQApproximation:
        """The LQ approximation of the (augmented) game around a trajectory."""
        A, BL, BF, f = self.dyn.linearize(x, uL, uF)
        quads = [self.players[r].quadratize(x, uL, uF, mults[r]) for r in ("leader", "follower")]
        return LQApproximation(A, BL, BF, f - x[1:], quads[0], quads[1])

    def complementarity(self, x: FloatArray, uL: FloatArray, uF: FloatArray, role: str,
                        mult: Multipliers) -> float:
        r"""The multipliers' complementarity :math:`\max |\lambda_i g_i|` (cost units, floor 1).

        The smoothed multipliers of inactive constraints are small but not 0;
        the outer loop runs until their bias on the costs is below tolerance.
        """
        g, _ = self.players[role].constraints(x, uL, uF)
        lam = mult.estimate(g)
        # a clamped row with a negative multiplier is not a KKT point: not converged
        wrong = 0.0 if mult.clamp is None else float(np.max(-lam[mult.clamp], initial=0.0))
        return max(float(np.max(np.abs(lam * g), initial=0.0)), wrong)

    def violation(self, x: FloatArray, uL: FloatArray, uF: FloatArray, role: str) -> float:
        """Largest violation of a player's constraints on a trajectory."""
        g, h = self.players[role].constraints(x, uL, uF)
        return max(float(np.max(g, initial=0.0)), float(np.max(np.abs(h), initial=0.0)))


def _solve_lq(approx: LQApproximation, leader: tuple[FloatArray, FloatArray] | None,
              reg: float) -> tuple[AffineFSE, float]:
    """:func:`fse_affine`, raising the regularization until the stage problems are convex."""
    while True:
        try:
            if leader is None:
                return fse_affine(approx, regularization=reg), reg
            return fse_affine(approx, K_leader=leader[0], k_leader=leader[1],
                              regularization=reg), reg
        except NotConvexError:
            reg = max(1e-6, 10.0 * reg)
            if reg > 1e10:
                raise


def _measure(sol: AffineFSE, uL: FloatArray, uF: FloatArray, leader_fixed: bool) -> float:
    """The fixed-point measure: the feedforward terms relative to the controls (floor 1)."""
    scale = max(1.0, float(np.max(np.abs(uL), initial=0.0)),
                float(np.max(np.abs(uF), initial=0.0)))
    k = float(np.max(np.abs(sol.k_follower), initial=0.0))
    if not leader_fixed:
        k = max(k, float(np.max(np.abs(sol.k_leader), initial=0.0)))
    return k / scale


#: Below this fixed-point measure the line search asks for a decrease of the measure
#: itself; above, for a decrease of the players' summed costs.
LOCAL_MEASURE = 1e-2
#: Relative defect below which a starting trajectory counts as a rollout of the dynamics.
CONSISTENT = 1e-13


def _cost(it: Iterate, leader_fixed: bool) -> float:
    """The merit far from the fixed point: the players' summed (augmented) costs."""
    models = it.approx.followers
    v = it.approx.follower.value if not models else sum(m.value for m in models)
    return v if leader_fixed else v + it.approx.leader.value


#: Iterations back over which the non-monotone line search compares the merit.
NONMONOTONE = 5


def _merit(it: Iterate) -> float:
    sol = it.solution
    scale = max(1.0, float(np.max(np.abs(it.u_leader), initial=0.0)),
                float(np.max(np.abs(it.u_follower), initial=0.0)))
    return float(np.sqrt(np.sum(sol.k_leader ** 2) + np.sum(sol.k_follower ** 2))) / scale


def _accept(it: Iterate, cand: Iterate, alpha: float, target: float, leader_fixed: bool,
            local: bool, merits: list[float], merit: str) -> bool:
    r"""Whether the line search takes a trial step.

    The iteration is a fixed-point iteration, not a descent method: no single
    function decreases along it.  Far from the fixed point the merit is
    ``"costs"``, the players' summed costs (the iterated-LQ step is a
    descent direction of each player's own cost), or ``"steps"``, the
    2-norm of the feedforward terms, non-monotone over the last
    :data:`NONMONOTONE` iterations; near it, the fixed-point measure (which
    the iteration contracts there when the fixed point attracts).
    """
    if cand.measure <= target:
        return True
    if local:
        return bool(cand.measure < it.measure * (1 - 1e-4 * alpha))
    if merit == "steps":
        return _merit(cand) < max(merits[-NONMONOTONE:]) * (1 - 1e-4 * alpha)
    return _cost(cand, leader_fixed) < _cost(it, leader_fixed)


def deviation_leader(policy: tuple[FloatArray, FloatArray], x: FloatArray,
                      uL: FloatArray) -> tuple[FloatArray, FloatArray]:
    r"""An absolute leader policy :math:`u = k - K x` in deviations from a nominal."""
    K, k = policy
    return K, k - np.einsum("tij,tj->ti", K, x[:-1]) - uL


def _rollout(game: NonlinearGame, x0: FloatArray, it: Iterate, alpha: float,
             leader: tuple[FloatArray, FloatArray] | None, roller: Any = None
             ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The policies of an iterate through the true dynamics, feedforward scaled by ``alpha``."""
    sol = it.solution
    T = game.horizon
    if roller is not None:
        if leader is None:
            base, K, kL = it.u_leader, sol.K_leader, sol.k_leader
        else:  # the announced policy u = k - K x, written around the nominal
            K = leader[0]
            base, kL = leader[1] - np.einsum("tij,tj->ti", K, it.x[:-1]), 0 * sol.k_leader
        args = [x0, it.x.T, it.u_leader.T, it.u_follower.T, base.T, K.reshape(T, -1).T, kL.T,
                sol.P_state.reshape(T, -1).T, sol.P_leader.reshape(T, -1).T, sol.k_follower.T,
                alpha]
        X, UL, UF = roller(*args)
        return np.asarray(X).T, np.asarray(UL).T, np.asarray(UF).T
    x = np.empty_like(it.x)
    uL = np.empty_like(it.u_leader)
    uF = np.empty_like(it.u_follower)
    x[0] = x0
    for t in range(T):
        dx = x[t] - it.x[t]
        if leader is None:
            uL[t] = it.u_leader[t] + alpha * sol.k_leader[t] - sol.K_leader[t] @ dx
        else:  # the announced policy itself, not a step towards it
            uL[t] = leader[1][t] - leader[0][t] @ x[t]
        duL = uL[t] - it.u_leader[t]
        uF[t] = it.u_follower[t] + alpha * sol.k_follower[t] - sol.P_state[t] @ dx \
            - sol.P_leader[t] @ duL
        x[t + 1] = game.step(x[t], uL[t], uF[t], t)
    return x, uL, uF


def iterate(problem: Problem, game: NonlinearGame, x0: FloatArray, x: FloatArray,
            uL: FloatArray, uF: FloatArray, *, tol: float, max_iter: int,
            leader: tuple[FloatArray, FloatArray] | None = None,
            roles: tuple[str, ...] = ("leader", "follower"),
            merit: str = "costs",
            multipliers: dict[str, Multipliers] | None = None) -> IterationReport:
    """Iterated LQ to the fixed point, inside an augmented-Lagrangian loop on the constraints.

    Parameters
    ----------
    problem : Problem
    game : NonlinearGame
    x0 : ndarray
    x, uL, uF : ndarray
        The initial trajectory (need not satisfy the dynamics: the first
        approximation carries the defects).
    tol : float
        The pipeline's tolerance; the iteration stops at ``tol / 10``.
    max_iter : int
        Total LQ solves (iterations) over all outer loops.
    leader : tuple of ndarray, optional
        A fixed announced leader policy ``(K, k)`` (:math:`u^L = k - K x`):
        then the iteration is the follower's feedback best response to it.
    roles : tuple of str
        Whose constraints are enforced (the follower's only for a best response).
    merit : {"costs", "steps"}
        The line search's merit far from the fixed point (see :func:`_accept`).
    multipliers : dict, optional
        The augmented-Lagrangian state to start from (a warm start's: its
        multipliers and penalty); default none and the initial penalty.

    Returns
    -------
    IterationReport
    """
    target = tol / 10
    mults = {r: Multipliers.zero(problem.players[r]) for r in ("leader", "follower")}
    mults.update(multipliers or {})
    active = [r for r in roles if problem.players[r].p or problem.players[r].q]
    count, reg, clamps = 0, 0.0, 0
    history: list[float] = []
    record, since = float("inf"), 0

    def solve_at(x: FloatArray, uL: FloatArray, uF: FloatArray, reg: float) -> Iterate:
        approx = problem.approximate(x, uL, uF, mults)
        lead = None if leader is None else deviation_leader(leader, x, uL)
        sol, used = _solve_lq(approx, lead, reg)
        return Iterate(x, uL, uF, approx, sol, _measure(sol, uL, uF, leader is not None), used)

    try:
        it = solve_at(x, uL, uF, reg)
    except NotConvexError:
        return IterationReport(_empty_iterate(x, uL, uF), "not_convex", 0)
    # a warm start that is a rollout (to rounding) may be returned as it is
    it.consistent = bool(np.array_equal(x[0], x0)) and \
        relative(it.approx.c, x) <= CONSISTENT
    violation = 0.0
    mixing = _Anderson()
    merits = [_merit(it)]
    while True:
        # inner loop: the fixed point of the current (augmented) game
        while True:
            history.append(it.measure)
            if it.regularization == 0.0 and it.measure <= target and it.consistent:
                outcome = "converged"
                break
            if count >= max_iter:
                return IterationReport(it, "max_iter", count, mults, violation, history)
            if it.measure < 0.9 * record:
                record, since = it.measure, 0
            elif since >= STALL_ITERATIONS:
                if not active or clamps >= CLAMPS:
                    return IterationReport(it, "stalled", count, mults, violation, history)
                # The fixed point sits at the kink of a penalty (a row at its bound with a
                # vanishing multiplier: the leader places the follower at its regime switch),
                # where the LQ models flip between the row on and off.  Active-set step: hold
                # the rows at (or beyond) their bounds as equalities; a held row whose
                # multiplier turns negative is released at the next multiplier update.
                clamps += 1
                for r in active:
                    mults[r] = _clamped(problem, it, r, mults[r])
                record, since = float("inf"), 0
                mixing.reset()
                try:
                    it = solve_at(it.x, it.u_leader, it.u_follower, 0.0)
                except NotConvexError:
                    return IterationReport(it, "not_convex", count, mults, violation, history)
                continue
            since += 1
            count += 1
            alpha, best = 1.0, None
            local = it.measure <= LOCAL_MEASURE and it.regularization == 0.0
            full = None
            if local:
                step, full = _accelerated_step(game, x0, it, leader, mixing, solve_at,
                                               problem.dyn.roller, target)
                if step is not None:
                    it = step
                    continue
            else:
                # the mixing history holds pairs (trajectory, its full step) of the local
                # phase; it stays valid across the local phase's damped steps
                mixing.reset()
            accepted = None
            for _ in range(LINE_SEARCH_STEPS):
                if full is not None and alpha == 1.0:
                    # the full step, solved just above
                    cand, trial = full, (full.x, full.u_leader, full.u_follower)
                else:
                    with np.errstate(all="ignore"):
                        trial = _rollout(game, x0, it, alpha, leader, problem.dyn.roller)
                    cand = None
                if cand is None and np.all(np.isfinite(trial[0])):
                    try:
                        cand = solve_at(*trial, max(0.0, it.regularization / 10)
                                        if it.regularization > 1e-6 else 0.0)
                    except NotConvexError:
                        cand = None
                    if cand is not None and np.isfinite(cand.measure):
                        if best is None or cand.measure < best.measure:
                            best = cand
                        if _accept(it, cand, alpha, target, leader is not None, local,
                                   merits, merit):
                            accepted = cand
                            break
                alpha /= 2
            if best is None:
                return IterationReport(it, "diverged", count, mults, violation, history)
            it = accepted if accepted is not None else best
            merits.append(_merit(it))
        if not active:
            return IterationReport(it, outcome, count, mults, 0.0, history)
        violation = max(problem.violation(it.x, it.u_leader, it.u_follower, r) for r in active)
        slack = max(problem.complementarity(it.x, it.u_leader, it.u_follower, r, mults[r])
                    for r in active)
        scale = max(1.0, float(np.max(np.abs(it.x))),
                    float(np.max(np.abs(it.u_leader), initial=0.0)),
                    float(np.max(np.abs(it.u_follower), initial=0.0)))
        if violation / scale <= target and slack <= target:
            return IterationReport(it, "converged", count, mults, violation, history)
        for r in active:
            g, h = problem.players[r].constraints(it.x, it.u_leader, it.u_follower)
            mults[r] = mults[r].update(g, h)
            held = mults[r].clamp
            if held is not None:  # release held rows that pull the wrong way
                mults[r] = replace(mults[r], clamp=held & (mults[r].lam >= -target))
        record, since = float("inf"), 0
        mixing.reset()
        count += 1  # a multiplier update counts as an iteration: the outer loop ends too
        if count >= max_iter:
            return IterationReport(it, "max_iter", count, mults, violation, history)
        try:
            it = solve_at(it.x, it.u_leader, it.u_follower, 0.0)
        except NotConvexError:
            return IterationReport(it, "not_convex", count, mults, violation, history)


#: Active-set steps (rows held as equalities) an iteration may take after stalls.
CLAMPS = 4
#: A row within this of its bound (relative to max(1, |u|)) is held at a stall.
CLAMP_NEAR = 1e-3


def _clamped(problem: Problem, it: Iterate, role: str, mult: Multipliers) -> Multipliers:
    """``mult`` with the rows at (or near, or beyond) their bounds held as equalities.

    Near: within :data:`CLAMP_NEAR` of the bound, or within 0.1 with a positive
    multiplier (relative to max(1, |u|)).
    """
    g, _ = problem.players[role].constraints(it.x, it.u_leader, it.u_follower)
    scale = max(1.0, float(np.max(np.abs(it.u_leader), initial=0.0)),
                float(np.max(np.abs(it.u_follower), initial=0.0)))
    near = (g > -CLAMP_NEAR * scale) | (mult.lam > 0) & (g > -0.1 * scale)
    held = near if mult.clamp is None else np.asarray(mult.clamp | near)
    return replace(mult, clamp=held, lam=np.maximum(mult.lam, 0.0))


class _Anderson:
    r"""Anderson mixing of the fixed-point map :math:`\tau \mapsto \Phi(\tau)` on trajectories.

    Near the fixed point the iterated-LQ map contracts only linearly (its LQ
    approximations drop the dynamics' curvature), at rates near 1 on some
    games; mixing the last few rollouts removes the slow modes.  The mixed
    trajectory need not satisfy the dynamics (its LQ approximation carries
    the defects); only rollouts are returned as converged.
    """

    #: Pairs kept: 10 took fewer LQ solves than 5 or 3 on warm re-solves of the
    #: collision problem (the lstsq over the history costs little at these sizes).
    depth = 10

    def __init__(self) -> None:
        self.values: list[FloatArray] = []
        self.residuals: list[FloatArray] = []

    def reset(self) -> None:
        """Forget the history (after a line-search step or a multiplier update)."""
        self.values.clear()
        self.residuals.clear()

    def mix(self, tau: FloatArray, image: FloatArray) -> FloatArray | None:
        r"""Record :math:`\Phi(\tau)`; the mixed next point, or None without history."""
        self.values.append(image)
        self.residuals.append(image - tau)
        if len(self.values) > self.depth + 1:
            self.values.pop(0)
            self.residuals.pop(0)
        if len(self.values) < 2:
            return None
        dF = np.diff(np.array(self.residuals), axis=0).T
        dG = np.diff(np.array(self.values), axis=0).T
        gamma = np.linalg.lstsq(dF, self.residuals[-1], rcond=None)[0]
        mixed = image - dG @ gamma
        return mixed if np.all(np.isfinite(mixed)) else None


def _pack(x: FloatArray, uL: FloatArray, uF: FloatArray) -> FloatArray:
    return np.concatenate([x[1:].ravel(), uL.ravel(), uF.ravel()])


def _unpack(v: FloatArray, like: Iterate) -> tuple[FloatArray, FloatArray, FloatArray]:
    x = like.x.copy()
    nx, nL = x[1:].size, like.u_leader.size
    x[1:] = v[:nx].reshape(x[1:].shape)
    return x, v[nx:nx + nL].reshape(like.u_leader.shape), \
        v[nx + nL:].reshape(like.u_follower.shape)


#: The mixed step alone is taken when it at least halves the measure; a smaller
#: decrease solves the full step too (mixed points that barely decrease the measure,
#: taken one after another, stalled a constrained game with three unicycles).
MIXED_DECREASE = 0.5


def _accelerated_step(game: NonlinearGame, x0: FloatArray, it: Iterate,
                      leader: tuple[FloatArray, FloatArray] | None, mixing: _Anderson,
                      solve_at: Any, roller: Any,
                      target: float) -> tuple[Iterate | None, Iterate | None]:
    """The Anderson-mixed step, or the full one when it is better; None if neither decreases.

    Each candidate costs one LQ solve, so the mixed step is tried first and
    taken when it brings the measure below :data:`MIXED_DECREASE` times the
    current one (as near a fixed point that attracts: one LQ solve an
    iteration).  The full step is solved when it does not, or first when the
    iterate is a mixed point already below the target (the full step, a
    rollout, can then be returned as converged), and the better one taken.
    Also returns the solved full step (None when it was not solved), which
    the line search takes as its first trial.
    """
    with np.errstate(all="ignore"):
        trial = _rollout(game, x0, it, 1.0, leader, roller)
    if not np.all(np.isfinite(trial[0])):
        return None, None
    mixed = mixing.mix(_pack(it.x, it.u_leader, it.u_follower), _pack(*trial))

    def solve_mixed() -> Iterate | None:
        if mixed is None:
            return None
        try:
            cand = solve_at(*_unpack(mixed, it), 0.0)
        except NotConvexError:
            return None
        cand.consistent = False
        return cand if np.isfinite(cand.measure) else None

    cand = None
    if it.measure > target:
        cand = solve_mixed()
        if cand is not None and cand.measure < MIXED_DECREASE * it.measure:
            return cand, None
    try:
        plain = solve_at(*trial, 0.0)
    except NotConvexError:
        return None, None
    if plain.measure <= target:
        return plain, plain  # a converged rollout: nothing to mix
    best = plain
    if it.measure <= target:
        cand = solve_mixed()
    if cand is not None and cand.measure < plain.measure:
        best = cand
    if not best.measure < it.measure * (1 - 1e-4):
        return None, plain if np.isfinite(plain.measure) else None
    return best, plain


def _empty_iterate(x: FloatArray, uL: FloatArray, uF: FloatArray) -> Iterate:
    nan = float("nan")
    T, n = uL.shape[0], x.shape[1]
    z = np.zeros
    sol = AffineFSE(z((T, uL.shape[1], n)), z(uL.shape), z((T, uF.shape[1], n)),
                    z((T, uF.shape[1], n)), z((T, uF.shape[1], uL.shape[1])), z(uF.shape),
                    z((T + 1, n, n)), z((T + 1, n)), z((T + 1, n, n)), z((T + 1, n)),
                    z((T, uF.shape[1], n)), z((T, uF.shape[1], uL.shape[1])))
    return Iterate(x, uL, uF, None, sol, nan, 0.0)  # type: ignore[arg-type]


def response_play(rep: IterationReport) -> tuple[Any, ...]:
    """A best-response iteration as a ``FeedbackResponder``'s answer.

    ``(x, u_leader, u_follower, policies or None, status, report)``.
    """
    last = rep.last
    return (last.x, last.u_leader, last.u_follower,
            policies_at(last) if last.approx is not None else None,
            STATUS_MAP.get(rep.outcome, Status.SOLVER_ERROR),
            {"raw_status": rep.outcome, "iterations": rep.iterations, "measure": last.measure})


def policies_at(it: Iterate) -> AffinePolicies:
    r"""The iterate's LQ-equilibrium policies in absolute form, around its trajectory.

    :math:`u^L = \bar k^L - K^L x` with :math:`\bar k^L = \bar u^L + K^L \bar x`, and
    :math:`u^F = \bar k^F - K^F (A x + B^L u^L) - D^x x - D^L u^L` with
    :math:`\bar k^F = \bar u^F + P^x \bar x + P^L \bar u^L`: the offsets
    absorb the nominal point, and the feedforward terms (below the
    tolerance at a fixed point) are left out, so that the policies replay the
    trajectory exactly.
    """
    sol, x = it.solution, it.x[:-1]
    kL = it.u_leader + np.einsum("tij,tj->ti", sol.K_leader, x)
    kF = it.u_follower + np.einsum("tij,tj->ti", sol.P_state, x) \
        + np.einsum("tij,tj->ti", sol.P_leader, it.u_leader)
    return AffinePolicies(K_leader=sol.K_leader, k_leader=kL, K_follower=sol.K_follower,
                          D_state=sol.D_state, D_leader=sol.D_leader, k_follower=kF,
                          A=it.approx.A, B_leader=it.approx.B_leader)


def iterate_from_starts(problem: Problem, game: NonlinearGame, x0: FloatArray,
                        warm: tuple[FloatArray, FloatArray, FloatArray] | None, *,
                        tol: float, max_iter: int,
                        multipliers: dict[str, Multipliers] | None = None
                        ) -> tuple[IterationReport, list[str]]:
    """:func:`iterate` from each start in turn until one converges, within one budget.

    The starts: ``warm`` (a warm start's trajectory) when given; the initial
    state held (a consistent rollout can overflow on unstable games); the
    rollout of zero controls; the held state with the ``"steps"`` merit (the
    fixed point an iteration reaches depends on where it starts).  ``game``'s
    follower controls may stack several followers' (``m_follower`` their total).
    ``multipliers`` (a warm start's augmented-Lagrangian state) start the
    iteration from ``warm``; the other starts begin with none.

    Returns
    -------
    report : IterationReport
        The last iteration's, ``iterations`` the LQ solves of all of them.
    tried : list of str
        Each start's outcome.
    """
    T = game.horizon
    zeros = np.zeros((T, game.m_leader)), np.zeros((T, game.m_follower))
    hold = (np.tile(x0, (T + 1, 1)), *zeros)

    def rolled() -> tuple[FloatArray, ...] | None:
        with np.errstate(all="ignore"):
            x = game.rollout(x0, *zeros)
        return (x, *zeros) if np.all(np.isfinite(x)) and float(np.max(np.abs(x))) < 1e8 \
            else None

    # each start is built only when the ones before it did not converge
    starts: list[tuple[Any, str, Any]] = [(lambda: hold, "costs", None),
                                          (rolled, "costs", None),
                                          (lambda: hold, "steps", None)]
    if warm is not None:
        starts.insert(0, (lambda w=warm: w, "costs", multipliers))
    spent, tried = 0, []
    for build, merit, previous in starts:
        begin = build()
        if begin is None:
            continue
        x, uL, uF = begin
        report = iterate(problem, game, x0, x, uL, uF, tol=tol,
                         max_iter=max_iter - spent, merit=merit, multipliers=previous)
        spent += report.iterations
        tried.append(report.outcome)
        if report.outcome == "converged" or spent >= max_iter:
            break
    report.iterations = spent
    return report, tried


def replay_warm_start(game: NonlinearGame, x0: FloatArray, warm: Result,
            roller: Any = None) -> tuple[FloatArray, FloatArray, FloatArray]:
    r"""A warm start's trajectory: its policies played from ``x0`` (its plays, without them).

    With ``roller`` (nonlinear dynamics) the policies are written around the
    warm start's own play, :math:`u^L = (k^L - K^L \bar x) - K^L (x - \bar x)`
    and likewise for the follower, and played by the iteration's one rollout
    call (a stage-by-stage loop of CasADi calls cost several LQ solves).
    """
    x, uL, uF = warm.x.copy(), warm.u_leader.copy(), warm.u_follower.copy()
    x[0] = x0
    if warm.K_leader is None or warm.K_follower is None or warm.policy_dynamics is None:
        return x, uL, uF
    with np.errstate(all="ignore"):
        if roller is not None:
            x, uL, uF = _replay_rolled(warm, x0, roller)
        else:
            for t in range(game.horizon):
                uL[t] = warm.leader_policy(t, x[t])
                uF[t] = warm.follower_policy(t, x[t], uL[t])
                x[t + 1] = game.step(x[t], uL[t], uF[t], t)
    if not np.all(np.isfinite(x)):
        x, uL, uF = warm.x.copy(), warm.u_leader.copy(), warm.u_follower.copy()
        x[0] = x0
    return x, uL, uF


def _replay_rolled(warm: Result, x0: FloatArray,
                   roller: Any) -> tuple[FloatArray, FloatArray, FloatArray]:
    r"""A feedback result's affine policies from ``x0`` by the rollout function.

    :math:`u^F = k^F - P^x x - P^L u^L` with :math:`P^x = K^F A + D^x`,
    :math:`P^L = K^F B^L + D^L` (:meth:`~stackopt.Result.follower_policy`).
    """
    assert warm.K_leader is not None and warm.policy_dynamics is not None
    xb, uLb, uFb = warm.x, warm.u_leader, warm.u_follower
    T = uLb.shape[0]
    KL, KF = warm.K_leader, np.asarray(warm.K_follower)
    A, BL = (np.broadcast_to(M, (T, *M.shape)) if M.ndim == 2 else M
             for M in warm.policy_dynamics)
    Px, PL = KF @ A, KF @ BL
    if warm.follower_cross is not None:
        Px, PL = Px + warm.follower_cross[0], PL + warm.follower_cross[1]
    kL = np.zeros(uLb.shape) if warm.k_leader is None else warm.k_leader
    kF = np.zeros(uFb.shape) if warm.k_follower is None else warm.k_follower
    base = kL - np.einsum("tij,tj->ti", KL, xb[:-1])
    dkF = kF - np.einsum("tij,tj->ti", Px, xb[:-1]) - np.einsum("tij,tj->ti", PL, uLb) - uFb
    X, UL, UF = roller(x0, xb.T, uLb.T, uFb.T, base.T, KL.reshape(T, -1).T, np.zeros(kL.T.shape),
                       Px.reshape(T, -1).T, PL.reshape(T, -1).T, dkF.T, 1.0)
    return np.asarray(X).T, np.asarray(UL).T, np.asarray(UF).T


def warm_multipliers(warm: Result, problem: Problem) -> dict[str, Multipliers] | None:
    """A warm start's augmented-Lagrangian state, when it fits ``problem``.

    The last ``T`` stages of its multipliers (a :meth:`~stackopt.Result.tail`
    keeps the full plan's solver report), its penalty and smoothing; the rows
    held as equalities are not kept (they were the previous stall's).  None
    when the warm start has no multipliers of these shapes.
    """
    previous = warm.stats.extra.get("multipliers")
    if not isinstance(previous, dict):
        return None
    out: dict[str, Multipliers] = {}
    for role, d in problem.players.items():
        mult = previous.get(role)
        T = d.sizes[3]
        if not isinstance(mult, Multipliers) or mult.lam.shape[0] != d.p \
                or mult.nu.shape[0] != d.q or mult.lam.shape[1] < T \
                or mult.lam.shape[1] != mult.nu.shape[1]:
            return None
        if d.p or d.q:
            out[role] = Multipliers(mult.lam[:, -T:].copy(), mult.nu[:, -T:].copy(),
                                    mult.rho, mult.eps)
    return out


# --------------------------------------------------------------------------
# The backend
# --------------------------------------------------------------------------

def checked_options(backend: str, options: dict[str, Any]) -> tuple[float, int]:
    """``tol`` and ``max_iter`` of a solve (defaults filled in); unknown options refused.

    Raises
    ------
    GameError
        For an option the backend does not know, a bad ``tol``, or a
        ``max_iter`` that is not a non-negative integer.
    """
    check_options(backend, {k: v for k, v in options.items() if k not in COMMON_OPTIONS},
                  ("initial_guess",))
    tol = check_tol(options.get("tol", DEFAULT_TOL))
    max_iter = options.get("max_iter")
    max_iter = DEFAULT_MAX_ITER if max_iter is None else max_iter
    if isinstance(max_iter, bool) or not isinstance(max_iter, (int, np.integer)) \
            or max_iter < 0:
        raise GameError(f"max_iter must be a non-negative integer, got {max_iter!r}")
    return tol, int(max_iter)


def guessed_start(game: Any, x0: FloatArray, initial_guess: Any
                  ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The first nominal of a guessed leader plan: its rollout with the followers at zero.

    ``game`` is the iteration's game (its ``m_follower`` stacks every
    follower's controls).  Where the rollout overflows (an unstable game and a
    large guess), the initial state is held instead.

    Raises
    ------
    GameError
        If ``initial_guess`` is not ``T * m_L`` finite numbers.
    """
    T, mL = game.horizon, game.m_leader
    try:
        uL = np.array(initial_guess, dtype=float)
    except (TypeError, ValueError):
        raise GameError("initial_guess (the leader's plan, the first nominal of the "
                        "iteration) must be a numeric array") from None
    if uL.size != T * mL or not np.all(np.isfinite(uL)):
        raise GameError(f"initial_guess (the leader's plan, the first nominal of the "
                        f"iteration) must be {T * mL} finite numbers (shape ({T}, {mL})), "
                        f"got shape {uL.shape}")
    uL = uL.reshape(T, mL)
    uF = np.zeros((T, game.m_follower))
    with np.errstate(all="ignore"):
        x = game.rollout(x0, uL, uF)
    if not (np.all(np.isfinite(x)) and float(np.max(np.abs(x))) < 1e8):
        x = np.tile(x0, (T + 1, 1))
    return x, uL, uF


__all__ = ["STATUS_MAP", "DynamicsDerivatives", "Iterate", "IterationReport", "Multipliers",
           "PlayerDerivatives", "Problem", "checked_options", "guessed_start", "iterate",
           "iterate_from_starts", "policies_at", "replay_warm_start", "response_play",
           "warm_multipliers"]
