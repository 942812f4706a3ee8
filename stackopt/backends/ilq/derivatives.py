r"""The iterated LQ's derivatives: the dynamics linearized, every player's cost quadratized.

Around a trajectory :math:`(\bar x, \bar u^L, \bar u^F)` the dynamics are
linearized (first order: their second derivatives are not used) and each
player's augmented cost quadratized (the full Hessian in
:math:`z = (x, u^L, u^F)`, cross terms included), at all stages by one CasADi
call, the functions built once per game.  The followers' controls are
stacked, :math:`u^F = (u^1, \dots, u^k)` (the two-player game is k = 1): the
iteration sees the game through :class:`StackedGame`, one follower whose
controls stack theirs, and the followers through :class:`FollowersDerivatives`,
one quadratic model per follower in the whole :math:`z`.  Constraints enter
each player's cost as an augmented Lagrangian (PHR) with the state of
:class:`Multipliers`.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ...exceptions import GameError
from ...games.nonlinear import BufferedFunction, NonlinearGame
from ...games.player import PlayerModel
from ...lq.affine import LQApproximation, QuadraticModel
from ...symbolic import call_on_symbols, column, scalar

FloatArray = NDArray[np.float64]

#: Augmented-Lagrangian penalty schedule, the default of the backend's ``penalty``
#: option: initial value, growth at each multiplier update, largest value.
PENALTY = (10.0, 10.0, 1e8)
#: A schedule whose constrained results :func:`stackopt.sensitivity` accepts: the final
#: penalty at least 1e9, so the gains are within about 1e-7 of the penalty's limit
#: (the backend's module docstring).
SENSITIVITY_PENALTY = (1e9, 10.0, 1e12)
#: The smooth max's initial smoothing (divided by the growth at each multiplier update).
SMOOTHING = 1.0


def _smooth_max(s: Any, eps: Any) -> Any:
    r""":math:`(s + \sqrt{s^2 + \epsilon^2}) / 2`, a smooth :math:`\max(0, s)`."""
    return (s + (s * s + eps * eps) ** 0.5) / 2


class StackedGame:
    r"""A NonlinearGame seen with one follower whose controls stack the k followers'.

    What the iteration reads of a game: sizes (``m_follower`` the stacked
    :math:`\sum_j m_j`), ``dynamics`` (on the stacked controls), ``step``,
    ``rollout`` and ``linear`` (its ``B_follower`` already stacked).  With
    one follower the game's own dynamics, unchanged.
    """

    def __init__(self, game: NonlinearGame) -> None:
        self.game = game
        self.n, self.m_leader, self.horizon = game.n, game.m_leader, game.horizon
        self.m_follower = sum(game.m_followers)
        self.m_followers = game.m_followers
        self.time_offset, self.linear = game.time_offset, game.linear
        # the game's own methods take the stacked controls: bound once, no forwarding call
        self.step = game.step
        self.rollout = game.rollout
        self.dynamics = game.dynamics if not game.has_follower_sequence else self._split

    def _split(self, x: Any, u_leader: Any, u_follower: Any, t: int) -> Any:
        """The game's dynamics, the stacked controls split into the followers' list."""
        return self.game.dynamics(x, u_leader, self.game._controls(u_follower), t)


def constraint_rows(model: PlayerModel, role: str, x: Any, u: Any, t: int,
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
    for attr, rows in (("inequalities", ineq), ("equalities", eq)):
        fn = getattr(model, attr)
        if fn is not None:
            what = f"{role}.{attr}"
            rows.extend(ca.vertsplit(column(call_on_symbols(fn, what, x, u, t), what)))
    return ineq, eq


def closed_form(model: PlayerModel) -> bool:
    """Whether a player's cost is quadratized in closed form: quadratic, unconstrained.

    Nothing is compiled for such a player (:class:`PlayerDerivatives`).
    """
    return model.quadratic is not None and not model.has_constraints


class PlayerDerivatives:
    r"""A player's augmented stage costs, quadratized at all stages by one CasADi call.

    The augmented Lagrangian of the player's own constraints at multipliers
    :math:`(\lambda, \nu)` and penalty :math:`\rho` is added to its cost:
    :math:`\frac{1}{2\rho} \sum (\max(0, \lambda + \rho g)^2 - \lambda^2)
    + \nu^\top h + \frac\rho2 |h|^2`.  ``control``: a follower's own rows of
    the stacked :math:`u^F` (all of them by default, as the leader's functions get).
    """

    def __init__(self, game: StackedGame, model: PlayerModel, role: str,
                 control: slice = slice(None)) -> None:
        import casadi as ca

        n, mL, mF, T = game.n, game.m_leader, game.m_follower, game.horizon
        first, last, _ = control.indices(mF)
        m = mL if role == "leader" else last - first
        self.quadratic = model.quadratic if closed_form(model) else None
        self.own = slice(n, n + mL) if role == "leader" else \
            slice(n + mL + first, n + mL + last)
        self.sizes = (n, mL, mF, T)
        self.p = self.q = 0
        self.quad_fn: BufferedFunction | None = None
        self.cons_fn: BufferedFunction | None = None
        if self.quadratic is not None:  # quadratized in closed form, nothing to build
            self.closed = self._closed_form(self.quadratic)
            return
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
            rows.append(constraint_rows(model, role, X[:, t], u, t + game.time_offset, m))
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
            cost = scalar(call_on_symbols(model.stage_cost, f"{role}.stage_cost", X[:, t],
                                          UL[:, t],
                                          UF[:, t] if role == "leader" else UF_own[:, t],
                                          t + game.time_offset), f"{role}.stage_cost")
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
        terminal = scalar(call_on_symbols(model.terminal_cost, f"{role}.terminal_cost", xT),
                          f"{role}.terminal_cost")
        HT, gT = ca.hessian(terminal, xT)
        outs = [ca.horzcat(*Hs), ca.horzcat(*gs), HT, gT, total + terminal]
        self.quad_fn = BufferedFunction("quad", [X, UL, UF, LAM, NU, rho, eps, CL], outs)
        self.cons_fn = BufferedFunction("cons", [X, UL, UF],
                                        [ca.horzcat(*G) if G else ca.SX(0, T),
                                         ca.horzcat(*Hc) if Hc else ca.SX(0, T)])

    def _closed_form(self, c: Any) -> tuple[Any, ...]:
        r"""The constant Hessians of a quadratic cost (built once: they do not move).

        :math:`H = 2 [[Q, S], [S^\top, R]]` on the state and the player's own
        control (symmetrized), its stages as one read-only broadcast, the
        terminal :math:`Q_T + Q_T^\top`, and the linear terms :math:`2 (q, r)`,
        :math:`2 q_T` (None for a cost without cross or linear terms).
        """
        n, mL, mF, T = self.sizes
        N = n + mL + mF
        own = self.own
        H = np.zeros((N, N))
        H[:n, :n] = c.Q + c.Q.T
        H[own, own] = c.R + c.R.T
        HT = c.Q_terminal + c.Q_terminal.T
        lin = linT = None
        if not c.is_plain:  # the cost's cross and linear terms (2x'Su + 2q'x + 2r'u)
            H[:n, own], H[own, :n] = 2.0 * c.S, 2.0 * c.S.T
            lin = np.zeros(N)
            lin[:n], lin[own] = 2.0 * c.q, 2.0 * c.r
            linT = 2.0 * c.q_terminal
        return H, np.broadcast_to(H, (T, N, N)), HT, lin, linT

    def quadratize(self, x: FloatArray, uL: FloatArray, uF: FloatArray,
                   mult: Multipliers) -> QuadraticModel:
        """The quadratic model at a trajectory (z-gradient and Hessian at every stage)."""
        n, mL, mF, T = self.sizes
        N = n + mL + mF
        if self.quadratic is not None:  # exact and cheap: no CasADi call
            H, Hs, HT, lin, linT = self.closed
            z = np.concatenate([x[:-1], uL, uF], axis=1)
            g, gT = z @ H.T, HT @ x[-1]
            value = 0.5 * (float(np.sum(g * z)) + float(gT @ x[-1]))
            if lin is None:
                return QuadraticModel(Hs, g, HT, gT, value)
            # the cost's linear terms (2q'x + 2r'u, 2q_T'x_T)
            value = value + float(np.sum(z @ lin)) + float(linT @ x[-1])
            return QuadraticModel(Hs, g + lin, HT, gT + linT, value)
        assert self.quad_fn is not None
        H, g, HT, gT, total = self.quad_fn(x.T, uL.T, uF.T, mult.lam, mult.nu, mult.rho,
                                           mult.eps, mult.clamp_mask)
        H = np.asarray(H).reshape(N, T, N).transpose(1, 0, 2)
        return QuadraticModel(H, np.asarray(g).T, np.asarray(HT), np.asarray(gT).ravel(),
                              float(total.item()))

    def constraints(self, x: FloatArray, uL: FloatArray,
                    uF: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Constraint values ``g`` (p, T) and ``h`` (q, T) at a trajectory."""
        T = self.sizes[3]
        if self.cons_fn is None or not (self.p or self.q):
            return np.zeros((0, T)), np.zeros((0, T))
        g, h = self.cons_fn(x.T, uL.T, uF.T)
        return np.asarray(g).reshape(self.p, T), np.asarray(h).reshape(self.q, T)


@dataclass
class Multipliers:
    """Augmented-Lagrangian state of one player: multipliers, penalty, held rows.

    ``clamp`` (p, T), when set, marks the inequality rows held as equalities
    (the active-set step of :func:`~stackopt.backends.ilq.iteration.iterate`).
    ``schedule``: the penalty's (initial, growth, largest), :data:`PENALTY`
    by default (the backend's ``penalty`` option).
    """

    lam: FloatArray
    nu: FloatArray
    rho: float
    eps: float = 1.0
    clamp: NDArray[np.bool_] | None = None
    schedule: tuple[float, float, float] = PENALTY

    @property
    def clamp_mask(self) -> FloatArray:
        """The clamped rows as 0/1 (p, T): held as equalities (see :func:`~.iteration.iterate`)."""
        return np.zeros(self.lam.shape) if self.clamp is None else self.clamp.astype(float)

    def estimate(self, g: FloatArray) -> FloatArray:
        """The multipliers' next estimate: PHR, and the equality step on clamped rows."""
        free = _smooth_max(self.lam + self.rho * g, self.eps)
        if self.clamp is None:
            return np.asarray(free)
        return np.where(self.clamp, self.lam + self.rho * g, free)

    @classmethod
    def zero(cls, d: PlayerDerivatives | FollowersDerivatives,
             schedule: tuple[float, float, float] = PENALTY) -> Multipliers:
        """No multipliers yet, the schedule's initial penalty and the initial smoothing."""
        T = d.sizes[3]
        return cls(np.zeros((d.p, T)), np.zeros((d.q, T)), schedule[0], SMOOTHING,
                   schedule=schedule)

    def update(self, g: FloatArray, h: FloatArray) -> Multipliers:
        """The PHR multiplier step; the penalty grows and the smoothing shrinks with it."""
        _, growth, largest = self.schedule
        return Multipliers(self.estimate(g), self.nu + self.rho * h,
                           min(self.rho * growth, largest),
                           max(self.eps / growth, 1e-14), self.clamp, self.schedule)


class DynamicsDerivatives:
    """The dynamics and their Jacobians at all stages (matrices of linear games as given)."""

    def __init__(self, game: StackedGame) -> None:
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
            f = column(call_on_symbols(game.dynamics, "dynamics", X[:, t], UL[:, t], UF[:, t],
                                       t + game.time_offset), "dynamics")
            F.append(f)
            J.append(ca.jacobian(f, z))
        self.fn = BufferedFunction("lin", [X, UL, UF], [ca.horzcat(*F), ca.horzcat(*J)])
        self.roller = self._roller(game)

    @staticmethod
    def _roller(game: StackedGame) -> Any:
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
            xs.append(column(call_on_symbols(game.dynamics, "dynamics", xs[-1], uL, uF,
                                             t + game.time_offset), "dynamics"))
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


class FollowersDerivatives:
    """The k followers as the iteration's one follower: models, constraints, multipliers.

    Follower j's augmented cost is quadratized by its own
    :class:`PlayerDerivatives` (its functions get its own controls, its
    constraints are on them); their constraint rows, and so the multipliers,
    are stacked in follower order.
    """

    def __init__(self, game: StackedGame, models: tuple[PlayerModel, ...]) -> None:
        cuts = np.cumsum((0, *game.m_followers))
        self.parts = [PlayerDerivatives(game, model, "follower",
                                        slice(int(cuts[j]), int(cuts[j + 1])))
                      for j, model in enumerate(models)]
        self.p = sum(d.p for d in self.parts)
        self.q = sum(d.q for d in self.parts)
        self.sizes = self.parts[0].sizes
        self._rows = (np.cumsum((0, *(d.p for d in self.parts))),
                      np.cumsum((0, *(d.q for d in self.parts))))

    def _split(self, mult: Multipliers, j: int) -> Multipliers:
        """Follower j's rows of the stacked multipliers (one penalty for all)."""
        g, h = self._rows
        rows = slice(int(g[j]), int(g[j + 1]))
        return replace(mult, lam=mult.lam[rows], nu=mult.nu[int(h[j]):int(h[j + 1])],
                       clamp=None if mult.clamp is None else mult.clamp[rows])

    def quadratize(self, x: FloatArray, uL: FloatArray, uF: FloatArray,
                   mult: Multipliers) -> tuple[QuadraticModel, ...]:
        """Every follower's quadratic model at a trajectory."""
        return tuple(d.quadratize(x, uL, uF, self._split(mult, j))
                     for j, d in enumerate(self.parts))

    def constraints(self, x: FloatArray, uL: FloatArray,
                    uF: FloatArray) -> tuple[FloatArray, FloatArray]:
        """The followers' constraint values, stacked: ``g`` (p, T) and ``h`` (q, T)."""
        values = [d.constraints(x, uL, uF) for d in self.parts]
        return np.vstack([g for g, _ in values]), np.vstack([h for _, h in values])


class Problem:
    """One game with a leader model and k follower models: approximations and constraints."""

    def __init__(self, dynamics: DynamicsDerivatives, leader: PlayerDerivatives,
                 followers: FollowersDerivatives) -> None:
        self.dyn = dynamics
        self.leader, self.followers = leader, followers
        #: by role, for what every player has (constraints, multipliers)
        self.players: dict[str, PlayerDerivatives | FollowersDerivatives] = {
            "leader": leader, "follower": followers}
        self.sizes = dynamics.game.m_followers

    def approximate(self, x: FloatArray, uL: FloatArray, uF: FloatArray,
                    mults: dict[str, Multipliers]) -> LQApproximation:
        """The LQ approximation of the (augmented) game around a trajectory.

        One quadratic model per follower (``followers``, ``follower_sizes``);
        with one follower :func:`~stackopt.lq.affine.fse_affine` solves it as
        the two-player game.
        """
        A, BL, BF, f = self.dyn.linearize(x, uL, uF)
        lead = self.leader.quadratize(x, uL, uF, mults["leader"])
        followers = self.followers.quadratize(x, uL, uF, mults["follower"])
        return LQApproximation(A, BL, BF, f - x[1:], lead, followers[0], followers, self.sizes)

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


__all__ = ["PENALTY", "SENSITIVITY_PENALTY", "SMOOTHING", "DynamicsDerivatives",
           "FollowersDerivatives", "Multipliers", "PlayerDerivatives", "Problem", "StackedGame",
           "closed_form", "constraint_rows"]
