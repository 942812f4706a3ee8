r"""The realized leader cost of a belief pair as a CasADi expression (exact AD)."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..exceptions import GameError
from ..games.lqgame import LQGame
from ..games.quadratic import QuadraticCost
from ..lq.ops import INFOS, OPEN_LOOP
from ..lq.response import follower_riccati
from .families import Matrices, ParametricFamily, import_casadi
from .results import Evaluation

FloatArray = NDArray[np.float64]

# --------------------------------------------------------------------------
# The realized cost as a CasADi expression
# --------------------------------------------------------------------------

@dataclass
class _RiccatiMaps:
    r"""The TRUE follower's OL Riccati recursion on one horizon (plan-independent numbers).

    :math:`u^F_t = -K_t x_t - k_t` with :math:`k_t = N_t (P_{t+1} d_t + s_{t+1})`,
    :math:`N_t = M_t^{-1} B^{F\top}`, :math:`M_t = R^F + B^{F\top} P_{t+1} B^F`,
    and :math:`s_t = A_t^{cl\top} (P_{t+1} d_t + s_{t+1})`, :math:`A^{cl}_t = A - B^F K_t`,
    for the drive :math:`d_t = B^L u^L_t`: only :math:`k_t, s_t` depend on the plan.
    """

    P_next: list[FloatArray]
    N: list[FloatArray]
    A_cl: list[FloatArray]


class Realized:
    r"""The realized leader cost of a two-phase play, written symbolically in CasADi.

    Phase 1: the leader's strategy over the whole horizon :math:`[0, T]` is
    announced at 0; the TRUE follower best-responds to ALL of it; the first
    :math:`\tau` steps run.  Phase 2: the strategy announced at :math:`\tau`
    over :math:`[\tau, T]`; the true follower responds.  A strategy is an OL
    plan (a vector) or an FB gain list.

    Every state is propagated by a STABLE closed-loop map, never by re-rolling
    a fixed plan through :math:`x_{t+1} = A x_t + \dots` (which multiplies
    rounding by :math:`|A|^T` on an unstable game): the OLSE plan comes from
    the forward map :math:`z_{t+1} = F_t z_t` of the belief's TPBVP sweep
    (NOTES.md), and the true follower's OL response is its Riccati
    feedback-plus-feedforward law :math:`u^F_t = -K_t x_t - k_t` with
    :math:`x` propagated under it (``_RiccatiMaps``).  FB plays are
    closed loop by construction.  All of it is written here, a separate code
    path from :func:`stackopt.simulate_belief_update`.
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
        self.ca = import_casadi()
        # MX keeps the OL sweep's 2n x 2n solves as LAPACK nodes (SX would expand
        # them into scalar graphs: 6x slower); the FB recursion is n x n and
        # m x m solves, where SX is faster.
        self.sym = self.ca.MX if info == OPEN_LOOP else self.ca.SX
        self._maps: dict[int, _RiccatiMaps] = {}

    def riccati(self, horizon: int) -> _RiccatiMaps:
        """The true follower's OL Riccati recursion on ``horizon`` (cached; lq.response)."""
        if horizon not in self._maps:
            g = self.game
            ric = follower_riccati(g.A, g.B_follower, g.follower, horizon)
            N = [np.linalg.solve(ric.M[t], g.B_follower.T) for t in range(horizon)]
            self._maps[horizon] = _RiccatiMaps(list(ric.P[1:]), N, list(ric.A_cl))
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
        m = self.riccati(horizon)
        BL, BF = ca.DM(g.B_leader), ca.DM(g.B_follower)
        drive = [ca.mtimes(BL, plan[t * mL:(t + 1) * mL]) for t in range(horizon)]
        # Feedforward k_t by the backward sweep of s_t (stable: A_cl transposed);
        # only the first `steps` stages are played.
        s: Any = ca.DM.zeros(n)
        k: list[Any] = [None] * horizon
        for t in range(horizon - 1, -1, -1):
            w = ca.mtimes(ca.DM(m.P_next[t]), drive[t]) + s
            k[t] = ca.mtimes(ca.DM(m.N[t]), w)
            s = ca.mtimes(ca.DM(m.A_cl[t].T), w)
        QL, RL = ca.DM(g.leader.Q), ca.DM(g.leader.R)
        x, cost = x_start, 0
        for t in range(steps):
            ut = plan[t * mL:(t + 1) * mL]
            cost += ca.bilin(QL, x, x) + ca.bilin(RL, ut, ut)
            x = ca.mtimes(ca.DM(m.A_cl[t]), x) + drive[t] - ca.mtimes(BF, k[t])
        if steps == horizon:
            cost += ca.bilin(ca.DM(g.leader.Q_terminal), x, x)
        return cost, x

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


class Objective:
    """The CasADi objective of a continuous family, with a record of every evaluation."""

    def __init__(self, realized: Realized, family: ParametricFamily) -> None:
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
        """The objective and its gradient at ``z`` (the stacked belief parameters)."""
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
