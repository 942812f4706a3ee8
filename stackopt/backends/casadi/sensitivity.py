r"""The casadi backend's sensitivities: exact derivatives of its NLP solutions.

:meth:`~stackopt.backends.casadi.CasadiKKTBackend.realized_cost_sensitivity`
is the public entry point; the NLPs differentiated here are the backend's own,
solved by its own methods (:meth:`~stackopt.backends.casadi.CasadiKKTBackend.leader_solution`,
``response_solution``).

Implicit differentiation at a solution.  For a parametric NLP

.. math::

    \min_w f(w, p) \quad \text{s.t.} \quad \underline g \le g(w, p) \le \overline g,
    \qquad \underline w \le w \le \overline w,

solved by IPOPT (Lagrangian :math:`\mathcal L = f + \lambda^\top g + \mu^\top w`), let
:math:`\mathcal A` be the active constraint rows (equalities, and inequalities
with a nonzero multiplier) and :math:`\mathcal F` the variables not held at a
bound.  When the active set is locally constant (strict complementarity: no
constraint sits at its bound with a zero multiplier) and the reduced KKT matrix
is nonsingular (LICQ and second-order sufficiency), the solution is a smooth
function of :math:`p` with

.. math::

    \begin{bmatrix} \nabla^2_{w_\mathcal F w_\mathcal F}\mathcal L & \nabla_{w_\mathcal F}
    g_\mathcal A^\top \\ \nabla_{w_\mathcal F} g_\mathcal A & 0 \end{bmatrix}
    \begin{bmatrix} \partial w_\mathcal F / \partial p \\ \partial \lambda_\mathcal A /
    \partial p \end{bmatrix}
    = - \begin{bmatrix} \nabla^2_{w_\mathcal F p}\mathcal L \\ \nabla_p g_\mathcal A
    \end{bmatrix}, \qquad \partial w_{\mathcal B} / \partial p = 0,

(:math:`\mathcal B` the variables at a bound).  :class:`NLPSensitivity` forms
every block by CasADi algorithmic differentiation of the solver's own NLP
(``nlpsol.oracle()``: nothing is rebuilt, nothing is approximated) and solves
the (symmetric) system once per reverse sweep (a vector-Jacobian product
:math:`\bar w \mapsto \bar p`).  A constraint at its bound with a zero
multiplier (slack and multiplier both small, neither dominating) makes the point
degenerate: the solution map has a kink there, no gradient exists, and the
caller is told (never a silent number).

Why not CasADi's own derivative of an ``nlpsol`` call: it decides the active
set from the solver's multipliers and bound flags by its internal rules, and
the previous attempt through the casadi backend saw zero Jacobians with
present but inactive leader bounds and failures with follower bounds.  Here
the active set is decided explicitly by a documented strict-complementarity
test (``COMPLEMENTARITY_RATIO``), degeneracy is reported, and the
derivative is one sparse LU solve.

The realized cost of an open-loop belief update in a
:class:`~stackopt.games.convex.ConvexGame` (:class:`RealizedCostSensitivity`)

.. math::

    J(b^1, b^2) = J^L_{0:\tau-1}\big(x_0, u^{L,1}, u^{F,1}\big) +
    J^L_{\tau:T}\big(x_\tau, u^{L,2}, u^{F,2}\big)

is a chain of four NLP solutions of the casadi backend: the leader's plan
:math:`u^{L,1}(x_0, \beta_1)` against the belief :math:`\beta_1 = (Q, R, Q_T)`
(KKT-substituted follower, a smooth NLP when the belief has no inequalities),
the TRUE follower's response :math:`u^{F,1}(x_0, u^{L,1})` (its own convex
problem, inequalities allowed), the state :math:`x_\tau` (linear in both), and
the same two solutions from :math:`x_\tau` under :math:`\beta_2`.  The reverse
sweep runs through them in the opposite order; the costs and the rollout are
differentiated by CasADi.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ...exceptions import GameError
from ...games.convex import ConvexGame
from ...games.player import PlayerModel
from ...games.quadratic import QuadraticCost, require_plain
from ...result import Status

FloatArray = NDArray[np.float64]

#: Strict complementarity: a constraint at a solution is active when its multiplier exceeds
#: its slack by this factor, inactive when its slack exceeds its multiplier by it, and
#: degenerate otherwise.  IPOPT's barrier leaves slack * multiplier ~ mu (~1e-11 at tol
#: 1e-12): a strictly complementary pair has one of them many decades above the other,
#: a degenerate one (on the bound with a zero multiplier) has both ~ sqrt(mu).
COMPLEMENTARITY_RATIO = 1e2
#: A pair with BOTH the slack (relative to 1 + |value|) and the multiplier (relative to the
#: problem's gradient scale) above this is no KKT point at all: also reported.
KKT_RTOL = 1e-6


@dataclass
class ActiveSet:
    """The active set of a solution and its strict-complementarity verdict.

    Attributes
    ----------
    rows : ndarray of int
        Active constraint rows: equalities, and inequalities whose multiplier
        exceeds their slack by ``COMPLEMENTARITY_RATIO``.
    fixed : ndarray of int
        Variables held at a bound (same test on their bound multipliers).
    degenerate : int
        Inequalities and bounds that are neither clearly active nor clearly
        inactive (no strict complementarity), or carry a multiplier far from
        their bound (no KKT point): where this is nonzero there is no gradient.
    active_inequalities : int
        Inequality rows and variable bounds in the active set.
    """

    rows: NDArray[np.int_]
    fixed: NDArray[np.int_]
    degenerate: int
    active_inequalities: int


def classify(value: FloatArray, lower: FloatArray, upper: FloatArray, mult: FloatArray,
              mult_scale: float) -> tuple[FloatArray, FloatArray, int]:
    """Active / degenerate masks of ``lower <= value <= upper`` with multipliers ``mult``."""
    equality = lower == upper
    finite = np.isfinite(lower) | np.isfinite(upper)
    with np.errstate(invalid="ignore"):
        slack = np.maximum(np.minimum(value - lower, upper - value), 0.0)  # inf: unbounded
    size = np.abs(mult)
    ineq = finite & ~equality
    active = ineq & (size > COMPLEMENTARITY_RATIO * slack)
    inactive = ineq & (slack > COMPLEMENTARITY_RATIO * size)
    degenerate = ineq & ~active & ~inactive
    with np.errstate(invalid="ignore"):
        degenerate |= ineq & (slack > KKT_RTOL * (1.0 + np.abs(value))) \
            & (size > KKT_RTOL * mult_scale)
    return equality | active, degenerate, int(np.count_nonzero(active))


class NLPSensitivity:
    r"""Reverse-mode derivative of an ``nlpsol`` solution with respect to its parameters.

    Parameters
    ----------
    solver : casadi.Function
        An ``nlpsol`` instance; its NLP is read from ``solver.oracle()``.

    Notes
    -----
    The blocks :math:`\nabla^2_{ww}\mathcal L`, :math:`\nabla^2_{wp}\mathcal L`,
    :math:`\nabla_w g`, :math:`\nabla_p g` are CasADi functions built once.
    """

    def __init__(self, solver: Any) -> None:
        import casadi as ca

        oracle = solver.oracle()
        self.nw, self.np = int(oracle.size1_in(0)), int(oracle.size1_in(1))
        self.ng = int(oracle.size1_out(1))
        w = ca.SX.sym("w", self.nw)
        p = ca.SX.sym("p", self.np)
        lam = ca.SX.sym("lam", self.ng)
        f, g = oracle(w, p)
        grad = ca.gradient(f + ca.dot(lam, g), w)
        self.blocks = ca.Function("kkt_blocks", [w, p, lam],
                                  [ca.jacobian(grad, w), ca.jacobian(grad, p),
                                   ca.jacobian(g, w), ca.jacobian(g, p), ca.gradient(f, w), g])

    def active_set(self, w: FloatArray, p: FloatArray, lam_g: FloatArray, lam_x: FloatArray,
                   bounds: tuple[FloatArray, FloatArray, FloatArray, FloatArray]) -> ActiveSet:
        """Classify constraints and bounds at a solution (see the module docstring).

        Parameters
        ----------
        w, p : ndarray
            Primal solution and parameters.
        lam_g, lam_x : ndarray
            Multipliers of the constraints and of the variable bounds.
        bounds : tuple of ndarray
            ``(lbx, ubx, lbg, ubg)``.

        Returns
        -------
        ActiveSet
            Active rows and fixed variables, the degenerate count, and the
            number of inequalities.
        """
        lbx, ubx, lbg, ubg = bounds
        _, _, _, _, grad_dm, g_dm = self.blocks(w, p, lam_g)
        grad_f = np.asarray(grad_dm, dtype=float).ravel()
        g = np.asarray(g_dm, dtype=float).ravel()
        # The no-KKT-point check compares multipliers with the objective's gradient.
        mscale = max(1.0, float(np.max(np.abs(grad_f), initial=0.0)),
                     float(np.max(np.abs(lam_g), initial=0.0)),
                     float(np.max(np.abs(lam_x), initial=0.0)))
        act_g, deg_g, ineq_g = classify(g, lbg, ubg, lam_g, mscale)
        act_x, deg_x, ineq_x = classify(w, lbx, ubx, lam_x, mscale)
        return ActiveSet(np.flatnonzero(act_g), np.flatnonzero(act_x),
                         int(np.count_nonzero(deg_g) + np.count_nonzero(deg_x)),
                         ineq_g + ineq_x)

    def vjp(self, w: FloatArray, p: FloatArray, lam_g: FloatArray, active: ActiveSet,
            bar_w: FloatArray) -> FloatArray:
        r""":math:`\bar p = (\partial w / \partial p)^\top \bar w` on the active set ``active``.

        Parameters
        ----------
        w, p : ndarray
            Primal solution and parameters.
        lam_g : ndarray
            Constraint multipliers (those of inactive rows are dropped).
        active : ActiveSet
            From :meth:`active_set`.
        bar_w : ndarray, shape (nw,)
            The adjoint seed :math:`\bar w`.

        Returns
        -------
        ndarray, shape (np,)
            :math:`\bar p`.

        Raises
        ------
        numpy.linalg.LinAlgError
            When the reduced KKT matrix is singular (no LICQ / second-order sufficiency).
        """
        import scipy.sparse as sp
        import scipy.sparse.linalg as spla

        lam = np.zeros(self.ng)
        lam[active.rows] = lam_g[active.rows]  # inactive multipliers are round-off: drop them
        H, Hp, Jg, Jgp, _, _ = self.blocks(w, p, lam)
        free = np.setdiff1d(np.arange(self.nw), active.fixed)
        rows = active.rows
        H = _csc(H)[free][:, free]
        J = _csc(Jg)[rows][:, free]
        K = sp.bmat([[H, J.T], [J, None]], format="csc")
        rhs = np.concatenate([np.asarray(bar_w, dtype=float)[free], np.zeros(rows.size)])
        try:
            y = spla.splu(K).solve(rhs)
        except RuntimeError as exc:  # "Factor is exactly singular"
            raise np.linalg.LinAlgError(f"singular KKT matrix: {exc}") from exc
        if not np.all(np.isfinite(y)) or \
                np.linalg.norm(K @ y - rhs) > 1e-8 * max(1.0, float(np.linalg.norm(rhs))):
            raise np.linalg.LinAlgError("the reduced KKT matrix is numerically singular")
        Hp = _csc(Hp)[free]
        Jp = _csc(Jgp)[rows]
        return np.asarray(-(Hp.T @ y[:free.size] + Jp.T @ y[free.size:])).ravel()


def _csc(m: Any) -> Any:
    """A casadi DM (sparse) as a scipy CSC matrix."""
    import scipy.sparse as sp

    return sp.csc_matrix(m.sparse()) if hasattr(m, "sparse") else sp.csc_matrix(m)


# --------------------------------------------------------------------------
# The realized cost of an OL belief update in a convex game
# --------------------------------------------------------------------------

@dataclass
class Realized:
    r"""The realized cost of one belief pair and, if asked, its exact gradient.

    Attributes
    ----------
    cost : float
        :math:`J(b^1, b^2)` (NaN when a solve failed).
    grad_beta1, grad_beta2 : ndarray or None
        :math:`\partial J / \partial \beta_k`, :math:`\beta = (\mathrm{vec}\,Q,
        \mathrm{vec}\,R, \mathrm{vec}\,Q_T)` (column-major), None when there is
        no exact gradient (see ``reason``).
    status : Status
        Worst status of the solves.
    reason : str
        Empty when the gradient is exact; otherwise why not (``"degenerate"``:
        a constraint at its bound with a zero multiplier; ``"singular"``: the
        reduced KKT matrix; ``"failed"``: a solve).
    degenerate : int
        Degenerate constraints found over the four solutions.
    active_inequalities : int
        Active inequalities and bounds over the four solutions.
    segments : tuple of float
        :math:`(J^L_{0:\tau-1}, J^L_{\tau:T})`.
    """

    cost: float
    grad_beta1: FloatArray | None = None
    grad_beta2: FloatArray | None = None
    status: Status = Status.OPTIMAL
    reason: str = ""
    degenerate: int = 0
    active_inequalities: int = 0
    segments: tuple[float, float] = (float("nan"), float("nan"))


@dataclass
class _Solved:
    """One NLP solution with what its reverse sweep needs."""

    sens: NLPSensitivity
    w: FloatArray
    p: FloatArray
    lam_g: FloatArray
    active: ActiveSet
    block: slice  # the output block of the decision vector (UL or UF)

    def pull(self, bar: FloatArray) -> FloatArray:
        r""":math:`\bar p` from the adjoint ``bar`` of the output block."""
        bar_w = np.zeros(self.sens.nw)
        bar_w[self.block] = bar
        return self.sens.vjp(self.w, self.p, self.lam_g, self.active, bar_w)


def _segment_function(ca: Any, game: ConvexGame, stop: int) -> Any:
    r"""CasADi ``(x_start, vec U^L, vec U^F) -> (J^L_{0:stop}, x_{stop})`` and its derivatives."""
    from ...symbolic import call_on_symbols, scalar

    T, n, mL, mF = game.horizon, game.n, game.m_leader, game.m_follower
    x0 = ca.SX.sym("x0", n)
    uL = ca.SX.sym("uL", mL * T)
    uF = ca.SX.sym("uF", mF * T)
    UL, UF = ca.reshape(uL, mL, T), ca.reshape(uF, mF, T)
    x = x0
    cost = ca.SX(0)
    x_stop = x0
    for t in range(T):
        if t < stop:
            tt = t + game.time_offset
            value = call_on_symbols(game.leader.stage_cost, "leader.stage_cost",
                                    x, UL[:, t], UF[:, t], tt)
            cost += scalar(value, f"leader.stage_cost (stage t={tt})")
        x = (ca.mtimes(game.A_at(t), x) + ca.mtimes(game.B_leader_at(t), UL[:, t])
             + ca.mtimes(game.B_follower_at(t), UF[:, t]))
        if t + 1 == stop:
            x_stop = x
    if stop == T:
        value = call_on_symbols(game.leader.terminal_cost, "leader.terminal_cost", x)
        cost += scalar(value, "leader.terminal_cost")
    grads = ca.gradient(cost, ca.vertcat(x0, uL, uF))
    jac = ca.jacobian(x_stop, ca.vertcat(uL, uF))
    return ca.Function("segment", [x0, uL, uF], [cost, x_stop, grads, jac])


class RealizedCostSensitivity:
    r"""The realized cost :math:`J(b^1, b^2)` of an OL convex game with its exact gradient.

    The leader plans with the casadi backend's KKT-substitution NLP against a
    quadratic belief (the constraints of ``belief_model``, its cost replaced by
    the belief's :math:`Q, R, Q_T`); the TRUE follower responds by its own
    convex NLP; this class solves the same NLPs as
    :func:`stackopt.simulate_belief_update` with ``backend="casadi"`` (the
    backend's cached problems, the same start points) and differentiates the
    chain in reverse (see the module docstring).

    Parameters
    ----------
    game : ConvexGame
    x0 : array_like, shape (n,)
    tau : int
        Update time in ``1..T`` (``T``: no update, the second belief unused).
    belief_model : PlayerModel, optional
        Whose constraints the beliefs keep (default: the true follower).
    backend : CasadiKKTBackend, optional
        Default: the registry's casadi instance (its NLP cache is shared).
    check_convexity : bool
        As in the backend.
    solver_options : dict, optional
        IPOPT options, as in the backend.
    """

    def __init__(self, game: ConvexGame, x0: ArrayLike, tau: int,
                 belief_model: PlayerModel | None = None, backend: Any = None,
                 check_convexity: bool = True,
                 solver_options: dict[str, Any] | None = None) -> None:
        import casadi as ca

        from .. import get_backend

        if not isinstance(game, ConvexGame):
            raise GameError(f"game must be a ConvexGame, got {type(game).__name__}")
        T = game.horizon
        if isinstance(tau, bool) or not isinstance(tau, (int, np.integer)) or not 1 <= tau <= T:
            raise GameError(f"tau must be an integer in 1..{T} (T = no update), got {tau!r}")
        self.game, self.tau = game, int(tau)
        self.x0 = game.check_x0(x0)
        self.template = game.check_belief(belief_model, "belief_model")
        if self.template.role != "follower":
            raise GameError("belief_model needs role='follower' (PlayerModel.from_quadratic)")
        self.backend: Any = get_backend("casadi") if backend is None else backend
        self.check_convexity = check_convexity
        self.options = dict(solver_options or {})
        self.second = game.remaining(self.tau) if self.tau < T else None
        self.seg1 = _segment_function(ca, game, self.tau)
        self.seg2 = _segment_function(ca, self.second, self.second.horizon) \
            if self.second is not None else None
        self._sens: dict[int, tuple[Any, NLPSensitivity]] = {}

    @property
    def smooth(self) -> bool:
        """Whether the leader's problem under a belief is a smooth NLP (no belief inequalities)."""
        return not self.template.has_inequalities

    def _sensitivity(self, prob: Any) -> NLPSensitivity:
        # Keyed by the built problem (kept alive here, so its id is never reused).
        entry = self._sens.get(id(prob))
        if entry is None:
            entry = (prob, NLPSensitivity(prob.solver))
            self._sens[id(prob)] = entry
        return entry[1]

    def _leader(self, game: ConvexGame, belief: PlayerModel, x_start: FloatArray,
                want: bool) -> tuple[FloatArray, Status, _Solved | None]:
        """The leader's plan against ``belief`` (the backend's smooth-NLP solve)."""
        prob, w, pval, lam_g, lam_x, status = self.backend.leader_solution(
            game, belief, x_start, check_convexity=self.check_convexity,
            solver_options=self.options)
        uL = prob.layout.unpack(w)["UL"]
        if not status.ok or not want:
            return uL, status, None
        sens = self._sensitivity(prob)
        active = sens.active_set(w, pval, lam_g, lam_x, (prob.lbx, prob.ubx, prob.lbg, prob.ubg))
        return uL, status, _Solved(sens, w, pval, lam_g, active, prob.layout.slices()["UL"])

    def _response(self, game: ConvexGame, uL: FloatArray, x_start: FloatArray,
                  want: bool) -> tuple[FloatArray, Status, _Solved | None]:
        """The TRUE follower's response to the whole plan ``uL`` (the backend's own NLP)."""
        prob, w, pval, lam_g, lam_x, status = self.backend.response_solution(
            game, uL, x_start, check_convexity=self.check_convexity,
            solver_options=self.options)
        uF = prob.layout.unpack(w)["UF"]
        if not status.ok or not want:
            return uF, status, None
        sens = self._sensitivity(prob)
        nw = prob.layout.total
        bounds = (np.full(nw, -np.inf), np.full(nw, np.inf), prob.lbg, prob.ubg)
        active = sens.active_set(w, pval, lam_g, lam_x, bounds)
        return uF, status, _Solved(sens, w, pval, lam_g, active, prob.layout.slices()["UF"])

    def evaluate(self, b1: QuadraticCost, b2: QuadraticCost, gradient: bool = True) -> Realized:
        r"""The realized cost of ``(b1, b2)`` and (``gradient``) its exact gradient in ``beta``.

        ``b2`` is unused when ``tau == T`` (its gradient is then zero).

        Parameters
        ----------
        b1, b2 : QuadraticCost
            The beliefs before and from :math:`\tau`.
        gradient : bool
            Also compute the exact gradients in the belief data.

        Returns
        -------
        Realized
            The cost, the gradients (None where none exists, with a reason) and the status.
        """
        # The derivatives are in the belief's (Q, R, Q_T), the NLP's parameters.
        require_plain(b1, "b1", "the belief sensitivities")
        require_plain(b2, "b2", "the belief sensitivities")
        if not self.smooth:
            raise GameError("belief_model has follower inequalities: the leader's problem is an "
                            "MPCC (Scholtes homotopy in the backend), not the smooth NLP this "
                            "class solves and differentiates; evaluate it with "
                            "simulate_belief_update")
        game, T, n, mL = self.game, self.game.horizon, self.game.n, self.game.m_leader
        worst = Status.OPTIMAL
        rank = list(Status).index
        m1 = self.template.with_quadratic(b1)
        uL1, s, L1 = self._leader(game, m1, self.x0, gradient)
        uF1, r, F1 = self._response(game, uL1, self.x0, gradient) if s.ok else (uL1, s, None)
        if not (s.ok and r.ok):
            return Realized(float("nan"), status=max(s, r, key=rank), reason="failed")
        worst = max(worst, s, r, key=rank)
        J1, x_tau, g1, jx1 = self.seg1(self.x0, uL1.ravel(), uF1.ravel())
        x_tau = np.asarray(x_tau).ravel()
        solved = [L1, F1]
        J2, g2 = 0.0, None
        if self.second is not None:
            assert self.seg2 is not None
            m2 = self.template.with_quadratic(b2)
            uL2, s, L2 = self._leader(self.second, m2, x_tau, gradient)
            uF2, r, F2 = (self._response(self.second, uL2, x_tau, gradient) if s.ok
                          else (uL2, s, None))
            if not (s.ok and r.ok):
                return Realized(float("nan"), status=max(s, r, key=rank), reason="failed")
            worst = max(worst, s, r, key=rank)
            J2v, _, g2, _ = self.seg2(x_tau, uL2.ravel(), uF2.ravel())
            J2 = float(J2v)
            solved += [L2, F2]
        out = Realized(float(J1) + J2, status=worst, segments=(float(J1), J2))
        if not gradient:
            return out
        sols = [x for x in solved if x is not None]
        out.degenerate = sum(x.active.degenerate for x in sols)
        out.active_inequalities = sum(x.active.active_inequalities for x in sols)
        if out.degenerate:
            out.reason = "degenerate"
            return out
        assert L1 is not None and F1 is not None
        try:
            grad2 = np.zeros(L1.p.size - n)
            bar_x = np.zeros(n)
            if g2 is not None:
                assert self.second is not None and L2 is not None and F2 is not None
                k = mL * self.second.horizon
                g2 = np.asarray(g2).ravel()
                bar_x = g2[:n].copy()
                bar_uL2 = g2[n:n + k].copy()
                bp = F2.pull(g2[n + k:])             # u^F,2 = BR(x_tau, u^L,2)
                bar_x += bp[:n]
                bar_uL2 += bp[n:n + k]
                bp = L2.pull(bar_uL2)                # u^L,2 = plan(x_tau, beta_2)
                bar_x += bp[:n]
                grad2 = bp[n:]
            g1 = np.asarray(g1).ravel()
            bar_u = g1[n:] + np.asarray(_csc(jx1).T @ bar_x).ravel()  # x_tau(u^L,1, u^F,1)
            bar_uL1 = bar_u[:mL * T].copy()
            bar_uL1 += F1.pull(bar_u[mL * T:])[n:n + mL * T]          # u^F,1 = BR(x0, u^L,1)
            grad1 = L1.pull(bar_uL1)[n:]                              # u^L,1 = plan(x0, beta_1)
        except np.linalg.LinAlgError as exc:
            out.reason = f"singular ({exc})"
            return out
        out.grad_beta1, out.grad_beta2 = grad1, grad2
        return out


__all__ = ["ActiveSet", "NLPSensitivity", "Realized", "RealizedCostSensitivity", "classify"]
