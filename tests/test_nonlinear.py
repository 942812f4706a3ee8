"""NonlinearGame and feedback Stackelberg equilibria of nonlinear games (ilq backend).

Independent checks:

* the fixed-point certificate: the returned policies against the LQ feedback
  Stackelberg solution of the game's own LQ approximation around the
  returned trajectory, computed here by a second code path (derivatives
  built here with CasADi, and a dense per-stage solve of the stage
  Q-functions :math:`\\tfrac12 z^\\top (H + J^\\top S J) z + \\dots`, not
  stackopt.lq.affine);
* dynamic programming for a scalar nonlinear game whose nonlinearity is
  scaled by eps: the iterated-LQ fixed point drops the dynamics' second
  derivatives, so its gap to the exact feedback equilibrium must vanish at
  least linearly in eps, and at eps = 0 be within the DP's own error (bounded
  against the closed-form FSE and by two resolutions);
* constraints hold on the returned play; contradictory ones give a non-ok status.
"""

from __future__ import annotations

import warnings
from typing import Any

import casadi as ca
import numpy as np
import pytest
from stackopt.problems import collision_unicycle as cu
from tolerances import ILQ

import stackopt as so
from stackopt.games.nonlinear import BufferedFunction, NonlinearGame
from stackopt.games.player import LinearConstraint
from stackopt.residuals import DEFAULT_TOL

pytestmark = pytest.mark.casadi

DT = 0.2


def rel(a: Any, b: Any) -> float:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return float(np.max(np.abs(a - b)) / max(float(np.max(np.abs(b))), 1e-300))


def pendulum_dynamics(x: Any, uL: Any, uF: Any, t: int) -> Any:
    return ca.vertcat(x[0] + DT * x[1],
                      x[1] + DT * (-ca.sin(x[0]) + uL[0] + uF[0] * ca.cos(x[0])))


def pendulum(follower_weight: float = 1.0, T: int = 15) -> NonlinearGame:
    """A nonlinear game with cross terms between the controls and between x and u^F."""
    leader = so.PlayerModel(
        stage_cost=lambda x, uL, uF, t: x[0] ** 2 + 0.1 * x[1] ** 2 + uL[0] ** 2
        + 0.2 * uL[0] * uF[0],
        terminal_cost=lambda x: 5 * x[0] ** 2 + x[1] ** 2)
    follower = so.PlayerModel(
        stage_cost=lambda x, uL, uF, t: follower_weight * (x[0] - 1) ** 2
        + 0.5 * (uF[0] - 0.5 * uL[0]) ** 2 + 0.1 * x[1] * uF[0] + 0.5 * uF[0] ** 2
        + 0.05 * ca.log(ca.cosh(x[1])),
        terminal_cost=lambda x: 5 * follower_weight * (x[0] - 1) ** 2)
    return NonlinearGame(pendulum_dynamics, 2, 1, 1, leader, follower, T)


# --------------------------------------------------------------------------
# The second code path: derivatives and a dense per-stage LQ-FSE
# --------------------------------------------------------------------------

def _derivatives(game: NonlinearGame, model: so.PlayerModel, x: np.ndarray, uL: np.ndarray,
                 uF: np.ndarray) -> dict[str, Any]:
    n, mL, mF = game.n, game.m_leader, game.m_follower
    xs, a, b = ca.SX.sym("x", n), ca.SX.sym("a", mL), ca.SX.sym("b", mF)
    z = ca.vertcat(xs, a, b)
    out: dict[str, Any] = {"J": [], "f": [], "H": [], "g": []}
    for t in range(game.horizon):
        f = ca.vec(game.dynamics(xs, a, b, t + game.time_offset))
        ell = model.stage_cost(xs, a, b, t + game.time_offset)
        fn = ca.Function("d", [xs, a, b], [f, ca.jacobian(f, z), ca.hessian(ell, z)[0],
                                           ca.gradient(ell, z)])
        fv, J, H, g = (np.asarray(v, dtype=float) for v in fn(x[t], uL[t], uF[t]))
        out["f"].append(fv.ravel())
        out["J"].append(J)
        out["H"].append(H)
        out["g"].append(g.ravel())
    phi = model.terminal_cost(xs)
    HT, gT = ca.Function("t", [xs], list(ca.hessian(phi, xs)))(x[-1])
    out["HT"], out["gT"] = np.asarray(HT, dtype=float), np.asarray(gT, dtype=float).ravel()
    return out


def dense_fse(game: NonlinearGame, leader: so.PlayerModel, follower: so.PlayerModel,
              x: np.ndarray, uL: np.ndarray, uF: np.ndarray,
              leader_policy: tuple[np.ndarray, np.ndarray] | None = None) -> dict[str, Any]:
    """The LQ FSE around (x, uL, uF), in deviations: dense stage Q-functions, one solve each.

    With ``leader_policy`` (absolute ``(K, k)``, u = k - K x) the leader does not optimize:
    the follower's best response to it.
    """
    n, mL, mF, T = game.n, game.m_leader, game.m_follower, game.horizon
    dL = _derivatives(game, leader, x, uL, uF)
    dF = _derivatives(game, follower, x, uL, uF)
    S = {"L": dL["HT"], "F": dF["HT"]}
    s = {"L": dL["gT"], "F": dF["gT"]}
    out = {k: [None] * T for k in ("KL", "kL", "Px", "PL", "kF")}
    iF = slice(n + mL, n + mL + mF)
    for t in range(T - 1, -1, -1):
        J, c = dL["J"][t], dL["f"][t] - x[t + 1]
        Q, q = {}, {}
        for p, d in (("L", dL), ("F", dF)):
            Q[p] = d["H"][t] + J.T @ S[p] @ J
            q[p] = d["g"][t] + J.T @ (S[p] @ c + s[p])
        # follower: d/du^F of its Q-function = 0 for every (dx, du^L)
        QF = Q["F"]
        react = np.linalg.solve(QF[iF, iF], np.hstack([QF[iF, :n + mL], q["F"][iF, None]]))
        Px, PL, kF = react[:, :n], react[:, n:n + mL], -react[:, -1]
        # [z; 1] = M [dx; du^L; 1]
        M = np.zeros((n + mL + mF + 1, n + mL + 1))
        M[:n + mL, :n + mL] = np.eye(n + mL)
        M[iF, :n], M[iF, n:n + mL], M[iF, -1] = -Px, -PL, kF
        M[-1, -1] = 1.0
        red = {p: M.T @ np.block([[Q[p], q[p][:, None]], [q[p][None, :], np.zeros((1, 1))]]) @ M
               for p in Q}
        if leader_policy is None:
            RL = red["L"]
            sol = np.linalg.solve(RL[n:n + mL, n:n + mL], np.hstack([RL[n:n + mL, :n],
                                                                     RL[n:n + mL, -1:]]))
            KL, kL = sol[:, :n], -sol[:, -1]
        else:
            KL = leader_policy[0][t]
            kL = leader_policy[1][t] - KL @ x[t] - uL[t]
        W = np.zeros((n + mL + 1, n + 1))
        W[:n, :n] = np.eye(n)
        W[n:n + mL, :n], W[n:n + mL, -1] = -KL, kL
        W[-1, -1] = 1.0
        for p in red:
            V = W.T @ red[p] @ W
            S[p], s[p] = V[:n, :n], V[:n, -1]
        for k, v in (("KL", KL), ("kL", kL), ("Px", Px), ("PL", PL), ("kF", kF)):
            out[k][t] = v
    return {k: np.array(v) for k, v in out.items()}


def assert_certificate(game: NonlinearGame, res: so.Result, belief: so.PlayerModel) -> float:
    """Policies against the dense LQ-FSE around the anticipated / realized plays; worst gap.

    Each gap is relative to max(1, |u|, the largest control of the play): the scale of
    the fixed-point measure the iteration stops on.
    """
    rng = np.random.default_rng(0)
    ant = res.stats.extra["anticipated"]
    xa, uLa, uFa = ant["x"], ant["u_leader"], ant["u_follower"]
    lead = dense_fse(game, game.leader, belief, xa, uLa, uFa)
    x, uL, uF = res.x, res.u_leader, res.u_follower
    assert res.K_leader is not None and res.k_leader is not None
    follow = dense_fse(game, game.leader, game.follower, x, uL, uF,
                       leader_policy=(res.K_leader, res.k_leader))
    worst = 0.0
    floor = max(1.0, float(np.max(np.abs(uL))), float(np.max(np.abs(uF))),
                float(np.max(np.abs(uLa))), float(np.max(np.abs(uFa))))

    def rel(a: Any, b: Any) -> float:
        return float(np.max(np.abs(np.asarray(a) - b)) / max(floor, float(np.max(np.abs(b)))))

    for t in range(game.horizon):
        for _ in range(3):
            dx = rng.standard_normal(game.n)
            du = rng.standard_normal(game.m_leader)
            # the leader's policy at any state, from its LQ FSE around the anticipated play
            expected = uLa[t] + lead["kL"][t] - lead["KL"][t] @ dx
            worst = max(worst, rel(res.leader_policy(t, xa[t] + dx), expected))
            # the TRUE follower's LQ best response around the realized play
            expected = uF[t] + follow["kF"][t] - follow["Px"][t] @ dx - follow["PL"][t] @ du
            worst = max(worst, rel(res.follower_policy(t, x[t] + dx, uL[t] + du), expected))
    return worst


@pytest.mark.parametrize("belief_weight", [None, 3.0])
def test_fixed_point_certificate_on_a_game_with_cross_terms(belief_weight: float | None) -> None:
    game = pendulum()
    belief = game.follower if belief_weight is None else pendulum(belief_weight).follower
    res = so.solve(game, [1.0, 0.0], info="feedback", belief=belief)
    assert res.stats.backend == "ilq"
    assert res.status is so.Status.OPTIMAL, res.stats.extra.get("accuracy")
    assert res.follower_cross is not None and np.any(res.follower_cross[1] != 0)
    worst = assert_certificate(game, res, belief)
    print(f"fixed-point certificate (pendulum, belief {belief_weight}): {worst:.2e}")
    assert worst <= ILQ["certificate_rel"]


@pytest.mark.parametrize("truth,belief", [("A", "A"), ("A", "T"), ("I", "A")])
def test_fixed_point_certificate_on_the_unicycle_problem(truth: str, belief: str) -> None:
    game = cu.game(truth, 12)
    model = so.PlayerModel.from_quadratic(cu.follower_cost(belief), "follower")
    x0 = cu.random_x0(np.random.default_rng(5))
    res = so.solve(game, x0, info="feedback", belief=model)
    assert res.status is so.Status.OPTIMAL, res.stats.extra.get("accuracy")
    worst = assert_certificate(game, res, model)
    print(f"fixed-point certificate (unicycles, truth {truth}, belief {belief}): {worst:.2e}")
    assert worst <= ILQ["certificate_rel"]


def test_policies_replay_the_returned_play_and_the_dynamics_hold() -> None:
    game = pendulum()
    res = so.solve(game, [1.0, 0.5], info="feedback")
    for t in range(game.horizon):
        assert rel(res.leader_policy(t, res.x[t]), res.u_leader[t]) <= ILQ["replay_rel"]
        assert rel(res.follower_policy(t, res.x[t], res.u_leader[t]),
                   res.u_follower[t]) <= ILQ["replay_rel"]
    x = game.rollout(res.x[0], res.u_leader, res.u_follower)
    assert rel(res.x, x) <= ILQ["replay_rel"]


def test_a_warm_re_solve_from_a_moved_state_is_a_certified_fixed_point() -> None:
    """The warm path (the previous policies replayed from the new state, then one LQ
    solve an iteration with Anderson mixing) ends at a fixed point of the game's own
    approximation: the certificate's second code path, as for a cold solve."""
    game = cu.game("A", 12)
    x0 = cu.random_x0(np.random.default_rng(5))
    cold = so.solve(game, x0, info="feedback")
    assert cold.status is so.Status.OPTIMAL
    moved = x0 + 1e-2 * np.random.default_rng(6).standard_normal(x0.shape)
    warm = so.solve(game, moved, info="feedback", warm_start=cold)
    assert warm.status is so.Status.OPTIMAL, warm.stats.extra.get("accuracy")
    assert warm.stats.extra["iteration_starts"] == ["converged"]  # the warm start, no fallback
    assert np.array_equal(warm.x[0], moved) and warm.stats.iterations >= 1
    worst = assert_certificate(game, warm, game.follower)
    print(f"fixed-point certificate (warm re-solve, unicycles): {worst:.2e}")
    assert worst <= ILQ["certificate_rel"]


def test_buffered_evaluation_is_casadis_own() -> None:
    """BufferedFunction (numpy memory, no DM conversion) against Function.__call__."""
    X, u, a = ca.SX.sym("X", 3, 4), ca.SX.sym("u", 2), ca.SX.sym("a")
    outs = [ca.sin(X) * a + ca.repmat(u[0], 3, 4),  # dense
            ca.jacobian(ca.vec(ca.cos(X)) * u[1], ca.vec(X)),  # sparse (diagonal)
            ca.sumsqr(u), ca.SX(0, 4)]  # scalar, empty
    fn = BufferedFunction("f", [X, u, a], outs)
    ref = ca.Function("g", [X, u, a], outs)
    rng = np.random.default_rng(0)
    kept = []
    for args in [(rng.standard_normal((3, 4)), rng.standard_normal(2), 0.7),
                 (rng.standard_normal((4, 3)).T, [1.0, -2.0], np.array(3.0))]:  # a view, a list
        got = fn(*args)
        want = [np.asarray(v, dtype=float) for v in ref(*args)]
        assert [g.shape for g in got] == [w.shape for w in want]
        assert all(np.array_equal(g, w) for g, w in zip(got, want))
        kept.append((got, want))
    # each call's results are its own: a later evaluation leaves them as they were
    assert all(np.array_equal(g, w) for got, want in kept for g, w in zip(got, want))
    with pytest.raises(ValueError, match="argument 1"):
        fn(np.ones((3, 4)), np.ones(3), 1.0)
    with pytest.raises(ValueError, match="argument 0"):  # a scalar does not fill X
        fn(1.0, np.ones(2), 1.0)


# --------------------------------------------------------------------------
# Dynamic programming (scalar game): the gap vanishes with the nonlinearity
# --------------------------------------------------------------------------

#: Nonlinearity scales of the scalar game x' = x + eps sin(x) + u^L + u^F / 2.
EPSILONS = (0.2, 0.1, 0.05, 0.025)
#: Chebyshev nodes of the value functions (the fine resolution is twice the coarse).
NODES = 32
#: The value functions live on [-DOMAIN, DOMAIN]; the play stays well inside.
DOMAIN = 6.0
#: The leader's control is searched in [-U_RANGE, U_RANGE] (golden section).
U_RANGE = 4.0


class _Value:
    r"""A value function of x: a Chebyshev interpolant on the domain, extended beyond it
    by its second-order Taylor polynomial at the boundary (values are near-quadratic)."""

    def __init__(self, nodes: np.ndarray, values: np.ndarray) -> None:
        from numpy.polynomial import chebyshev as C

        self.chebval = C.chebval
        c = C.chebfit(nodes / DOMAIN, values, nodes.size - 1)
        # the value and its two derivatives in one Clenshaw pass (columns)
        self.c = np.zeros((c.size, 3))
        for k in range(3):
            d = C.chebder(c, k) / DOMAIN ** k
            self.c[:d.size, k] = d

    def __call__(self, z: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The value and its first two derivatives at ``z``."""
        s = np.clip(z, -DOMAIN, DOMAIN)
        h = z - s
        v, v1, v2 = self.chebval(s / DOMAIN, self.c)
        return v + v1 * h + 0.5 * v2 * h * h, v1 + v2 * h, v2


def _step(eps: float, x: Any, uL: Any, uF: Any) -> Any:
    return x + eps * np.sin(x) + uL + 0.5 * uF


def _follower_reaction(eps: float, VF: _Value, x: Any, uL: Any, u: Any = 0.0,
                       iterations: int = 8) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    r"""The follower's best response :math:`u^F(x, u^L)`, its slope in :math:`u^L`, and x'.

    Newton on the first-order condition :math:`2u + 0.3u^L + \tfrac12 V_F'(x') = 0`
    (the stage problem is strictly convex); the slope by implicit differentiation,
    :math:`-(0.3 + \tfrac12 V_F'') / (2 + \tfrac14 V_F'')`.
    """
    u = np.broadcast_to(np.asarray(u, dtype=float), np.broadcast(x, uL).shape).copy()
    for _ in range(iterations):
        _, d1, d2 = VF(_step(eps, x, uL, u))
        u = u - (2 * u + 0.3 * uL + 0.5 * d1) / (2 + 0.25 * d2)
    z = _step(eps, x, uL, u)
    d2 = VF(z)[2]
    return u, -(0.3 + 0.5 * d2) / (2 + 0.25 * d2), z


def dp_fse(eps: float, T: int, nodes: int) -> tuple[list[_Value], list[_Value]]:
    r"""The exact feedback Stackelberg equilibrium of the scalar game, by DP on Chebyshev nodes.

    Backwards from :math:`V^L_T = 5x^2`, :math:`V^F_T = 5(x-1)^2`: at each node
    the follower's reaction to a leader control is the root of its
    first-order condition (:func:`_follower_reaction`), and the leader's
    control the root of the derivative of its cost through that reaction,
    :math:`2u^L + V_L'(x')(1 + \tfrac12\, du^F/du^L)`, by bisection on
    :math:`[-4, 4]` (to rounding: a minimizer found from cost values alone is
    only accurate to the square root of the rounding); both values are then
    updated along the equilibrium.  Returns the leader's policy and the
    follower's next value at each stage (its reaction at stage t is
    :func:`_follower_reaction` with ``VF[t]``).
    """
    xs = DOMAIN * np.cos(np.pi * (np.arange(nodes) + 0.5) / nodes)[::-1]
    VL, VF = _Value(xs, 5 * xs ** 2), _Value(xs, 5 * (xs - 1) ** 2)
    leader_pol: list[_Value] = []
    follower_next: list[_Value] = []
    for _ in range(T):
        lo, hi = np.full(nodes, -U_RANGE), np.full(nodes, U_RANGE)
        uF = np.zeros(nodes)
        for _ in range(42):  # the bracket ends at 8 / 2^42 ~ 2e-12
            mid = 0.5 * (lo + hi)
            # Newton from the previous bisection step's reaction: quadratic, 4 steps
            uF, slope, z = _follower_reaction(eps, VF, xs, mid, uF, 4)
            rising = 2 * mid + VL(z)[1] * (1 + 0.5 * slope) > 0
            lo, hi = np.where(rising, lo, mid), np.where(rising, mid, hi)
        uL = 0.5 * (lo + hi)
        uF, _, z = _follower_reaction(eps, VF, xs, uL, uF)
        follower_next.insert(0, VF)
        leader_pol.insert(0, _Value(xs, uL))
        VL, VF = (_Value(xs, xs ** 2 + uL ** 2 + VL(z)[0]),
                  _Value(xs, (xs - 1) ** 2 + uF ** 2 + 0.3 * uL * uF + VF(z)[0]))
    return leader_pol, follower_next


def scalar_game(eps: float, T: int = 5) -> NonlinearGame:
    """The scalar game of :func:`dp_fse` (a cross term 0.3 u^L u^F in the follower's cost)."""
    leader = so.PlayerModel(stage_cost=lambda x, uL, uF, t: x[0] ** 2 + uL[0] ** 2,
                            terminal_cost=lambda x: 5 * x[0] ** 2)
    follower = so.PlayerModel(
        stage_cost=lambda x, uL, uF, t: (x[0] - 1) ** 2 + uF[0] ** 2 + 0.3 * uL[0] * uF[0],
        terminal_cost=lambda x: 5 * (x[0] - 1) ** 2)
    return NonlinearGame(lambda x, uL, uF, t: x + eps * ca.sin(x) + uL + 0.5 * uF, 1, 1, 1,
                         leader, follower, T)


def policies_along_dp_play(eps: float, dp: tuple[list[_Value], list[_Value]], x0: float,
                           others: list[Any]) -> float:
    r"""Largest gap between the DP policies and each of ``others`` along the DP play.

    ``others`` are ``(leader(t, x), follower(t, x, u^L))`` callables; the gaps
    are relative to :math:`\max(1, |u|)`.
    """
    leader_pol, follower_next = dp
    x, gap = x0, 0.0
    for t in range(len(leader_pol)):
        assert abs(x) <= DOMAIN / 2  # the play is where the values are interpolated
        uL = float(leader_pol[t](x)[0])
        uF = float(_follower_reaction(eps, follower_next[t], x, uL)[0])
        for lead, follow in others:
            gap = max(gap, abs(lead(t, x) - uL) / max(1.0, abs(uL)),
                      abs(follow(t, x, uL) - uF) / max(1.0, abs(uF)))
        x = float(_step(eps, x, uL, uF))
    return gap


def dp_policies(eps: float, dp: tuple[list[_Value], list[_Value]]) -> tuple[Any, Any]:
    leader_pol, follower_next = dp
    return (lambda t, x: float(leader_pol[t](x)[0]),
            lambda t, x, uL: float(_follower_reaction(eps, follower_next[t], x, uL)[0]))


def ilq_policies(res: so.Result) -> tuple[Any, Any]:
    return (lambda t, x: float(res.leader_policy(t, [x])[0]),
            lambda t, x, uL: float(res.follower_policy(t, [x], [uL])[0]))


def test_iterated_lq_gap_to_dynamic_programming_vanishes_with_the_nonlinearity() -> None:
    # The iterated-LQ fixed point drops the dynamics' second derivative, eps sin(x) here,
    # from the LQ approximations: its policies differ from the exact feedback equilibrium
    # by O(eps).  The grid's own error is bounded first: on the linear game (eps = 0) DP at
    # both resolutions against the closed-form FSE (dense_fse, the second code path), and
    # at every eps the two resolutions against each other.
    x0, T = 1.5, 5
    lin = so.solve(scalar_game(0.0, T), [x0], info="feedback")
    assert lin.status is so.Status.OPTIMAL
    game = scalar_game(0.0, T)
    exact = dense_fse(game, game.leader, game.follower, lin.x, lin.u_leader, lin.u_follower)

    def closed_form_leader(t: int, x: float) -> float:
        return float(lin.u_leader[t, 0] + exact["kL"][t, 0] - exact["KL"][t, 0, 0]
                     * (x - lin.x[t, 0]))

    def closed_form_follower(t: int, x: float, uL: float) -> float:
        return float(lin.u_follower[t, 0] + exact["kF"][t, 0]
                     - exact["Px"][t, 0, 0] * (x - lin.x[t, 0])
                     - exact["PL"][t, 0, 0] * (uL - lin.u_leader[t, 0]))

    grid_error = 0.0
    linear = {nodes: dp_fse(0.0, T, nodes) for nodes in (NODES, 2 * NODES)}
    for dp in linear.values():
        grid_error = max(grid_error, policies_along_dp_play(
            0.0, dp, x0, [(closed_form_leader, closed_form_follower)]))
    fine = {}
    for eps in EPSILONS:
        fine[eps] = dp_fse(eps, T, 2 * NODES)
        grid_error = max(grid_error, policies_along_dp_play(
            eps, fine[eps], x0, [dp_policies(eps, dp_fse(eps, T, NODES))]))
    gaps = []
    for eps in EPSILONS:
        res = so.solve(scalar_game(eps, T), [x0], info="feedback")
        assert res.status is so.Status.OPTIMAL
        gaps.append(policies_along_dp_play(eps, fine[eps], x0, [ilq_policies(res)]))
    order = float(np.polyfit(np.log(EPSILONS), np.log(gaps), 1)[0])
    gap0 = policies_along_dp_play(0.0, linear[2 * NODES], x0, [ilq_policies(lin)])
    print(f"iterated-LQ vs DP: gaps {dict(zip(EPSILONS, np.round(gaps, 6)))}, fitted order "
          f"{order:.2f}; eps = 0 gap {gap0:.1e}; grid error bound {grid_error:.1e}")
    # the DP resolves the smallest gap: the fitted order is the solver's, not the grid's
    assert grid_error <= ILQ["dp_grid_fraction"] * min(gaps)
    assert order >= ILQ["dp_order_min"]
    # and at eps = 0 the fixed point is the exact equilibrium, within the grid's error
    assert gap0 <= grid_error + ILQ["vs_fse_rel"]


# --------------------------------------------------------------------------
# Constraints and failures
# --------------------------------------------------------------------------

def test_leader_constraints_hold_on_the_returned_play() -> None:
    game = pendulum()
    free = so.solve(game, [1.0, 0.0], info="feedback")
    lim = 0.5 * float(np.max(np.abs(free.u_leader)))
    limited = game.with_leader(game.leader.with_constraints(u_lower=[-lim], u_upper=[lim]))
    res = so.solve(limited, [1.0, 0.0], info="feedback")
    assert res.status is so.Status.OPTIMAL, res.stats.extra.get("accuracy")
    assert np.max(np.abs(res.u_leader)) <= lim + ILQ["feasibility_abs"]
    assert np.isclose(np.max(np.abs(res.u_leader)), lim, atol=1e-6)  # the bound binds
    assert res.residuals["leader_feasibility"] <= ILQ["feasibility_abs"]


def test_a_warm_start_of_a_constrained_game_keeps_its_multipliers() -> None:
    """The warm start's multipliers and penalty start the outer loop: the re-solve from a
    moved state needs a fraction of the cold solve's iterations, and lands where a cold
    solve from that state does, with the bound binding."""
    game = pendulum()
    free = so.solve(game, [1.0, 0.0], info="feedback")
    lim = 0.5 * float(np.max(np.abs(free.u_leader)))
    limited = game.with_leader(game.leader.with_constraints(u_lower=[-lim], u_upper=[lim]))
    first = so.solve(limited, [1.0, 0.0], info="feedback")
    moved = np.array([1.01, 0.01])
    warm = so.solve(limited, moved, info="feedback", warm_start=first)
    cold = so.solve(limited, moved, info="feedback")
    assert warm.status is so.Status.OPTIMAL and cold.status is so.Status.OPTIMAL
    assert warm.stats.extra["iteration_starts"] == ["converged"]
    assert warm.stats.iterations <= cold.stats.iterations / 2, \
        (warm.stats.iterations, cold.stats.iterations)
    assert warm.residuals["leader_feasibility"] <= ILQ["feasibility_abs"]
    assert np.isclose(np.max(np.abs(warm.u_leader)), lim, atol=1e-6)  # the bound binds
    assert rel(warm.u_leader, cold.u_leader) <= ILQ["warm_vs_cold_rel"]


def test_inactive_follower_bounds_change_nothing() -> None:
    game = pendulum()
    free = so.solve(game, [1.0, 0.0], info="feedback")
    wide = 2 * float(np.max(np.abs(free.u_follower)))
    bounded = game.with_follower(game.follower.with_constraints(u_lower=[-wide],
                                                                u_upper=[wide]))
    res = so.solve(bounded, [1.0, 0.0], info="feedback")
    assert res.status is so.Status.OPTIMAL
    assert rel(res.u_leader, free.u_leader) <= 10 * DEFAULT_TOL


@pytest.mark.parametrize("weight,draw", [(1.0, 1), (1.0, 8)])
def test_binding_follower_bounds_converge_to_optimal(weight: float, draw: int) -> None:
    # bounds at half the free follower's largest control: they bind at several stages,
    # some with a vanishing multiplier (the leader places the follower on its bound)
    game = pendulum(weight)
    x0 = np.random.default_rng(1).uniform(-2, 2, (draw + 1, 2))[draw]
    free = so.solve(game, x0, info="feedback")
    lim = 0.5 * float(np.max(np.abs(free.u_follower)))
    bounded = game.with_follower(game.follower.with_constraints(u_lower=[-lim], u_upper=[lim]))
    res = so.solve(bounded, x0, info="feedback")
    assert res.status is so.Status.OPTIMAL, res.stats.extra.get("accuracy")
    assert np.max(np.abs(res.u_follower)) <= lim + ILQ["feasibility_abs"]
    assert np.isclose(np.max(np.abs(res.u_follower)), lim, atol=1e-6)  # the bound binds
    assert res.residuals["follower_feasibility"] <= ILQ["feasibility_abs"]
    # the play is the policies' rollout through the dynamics
    for t in range(game.horizon):
        assert rel(res.follower_policy(t, res.x[t], res.u_leader[t]),
                   res.u_follower[t]) <= ILQ["replay_rel"]
    assert rel(bounded.rollout(x0, res.u_leader, res.u_follower), res.x) <= ILQ["replay_rel"]


def test_contradictory_constraints_give_a_non_ok_status() -> None:
    game = pendulum(T=8)
    rows = (LinearConstraint(C_u=[[1.0]], d=[-1.0]), LinearConstraint(C_u=[[-1.0]], d=[-1.0]))
    impossible = game.with_leader(game.leader.with_constraints(linear_constraints=rows))
    with pytest.warns(so.InaccurateSolutionWarning):
        res = so.solve(impossible, [1.0, 0.0], info="feedback", max_iter=60)
    assert not res.status.ok
    assert np.all(np.isnan(res.u_leader))


# --------------------------------------------------------------------------
# The game itself, conversions, simulations
# --------------------------------------------------------------------------

def test_nonlinear_game_validation_names_the_fault() -> None:
    model = pendulum().leader
    with pytest.raises(so.GameError, match="dynamics must be callable"):
        NonlinearGame(3, 2, 1, 1, model, model, 5)  # type: ignore[arg-type]
    with pytest.raises(so.GameError, match="n = 2 entries"):
        NonlinearGame(lambda x, a, b, t: x[0], 2, 1, 1, model, model, 5)
    with pytest.raises(so.GameError, match="follower must be a PlayerModel"):
        NonlinearGame(pendulum_dynamics, 2, 1, 1, model, "x", 5)  # type: ignore[arg-type]
    with pytest.raises(so.GameError, match="horizon"):
        NonlinearGame(pendulum_dynamics, 2, 1, 1, model, model, 0)


def test_conversions_are_exact() -> None:
    lq = so.LQGame(A=[[1.0, 0.5], [0.0, 1.2]], B_leader=[0.0, 1.0], B_follower=[1.0, 0.3],
                   leader=so.QuadraticCost(np.eye(2), 1.0),
                   follower=so.QuadraticCost(np.diag([2.0, 0.0]), 0.5), horizon=6)
    nl = NonlinearGame.from_lq(lq)
    assert nl.is_lq and nl.to_lq().horizon == 6
    rng = np.random.default_rng(0)
    uL, uF = rng.standard_normal((6, 1)), rng.standard_normal((6, 1))
    x = nl.rollout([1.0, -1.0], uL, uF)
    from stackopt.lq import rollout as lqrollout

    # the same products, summed in another order: equal to rounding
    np.testing.assert_allclose(x, lqrollout.rollout(lq.A, lq.B_leader, lq.B_follower,
                                                 np.array([1.0, -1.0]), uL, uF), rtol=1e-14)
    assert nl.leader_cost(x, uL, uF) == pytest.approx(lq.leader_cost(x, uL, uF), rel=1e-15)
    # the symbolic dynamics of a converted game are the matrices too
    sym = NonlinearGame(nl.dynamics, 2, 1, 1, nl.leader, nl.follower, 6)
    np.testing.assert_allclose(sym.rollout([1.0, -1.0], uL, uF), x, rtol=1e-14)
    tail = nl.remaining(2)
    assert tail.horizon == 4 and tail.time_offset == 2


def test_simulations_of_a_nonlinear_game_under_feedback() -> None:
    game = cu.game("A", 10)
    x0 = cu.random_x0(np.random.default_rng(2))
    models = cu.follower_models()
    with warnings.catch_warnings():
        warnings.simplefilter("error", so.InaccurateSolutionWarning)
        once = so.solve(game, x0, info="feedback")
        # a feedback equilibrium is time-consistent: re-planning with the truth changes nothing
        again = so.simulate_periodic(game, x0, "feedback", 3, None)
        assert again.status.ok
        assert rel(again.x, once.x) <= 1e-6
        wrong = so.simulate_belief_update(game, x0, "feedback", models["T"], None, 4)
        assert wrong.status.ok and np.isfinite(wrong.leader_cost)
        adaptive = so.simulate_periodic(game, x0, "feedback", 5, "adaptive", models=models)
    assert adaptive.status.ok
    assert adaptive.probabilities is not None and adaptive.probabilities.shape == (11, 3)
    # the TRUE follower (A) explains the play best once observed
    assert adaptive.model_names[int(np.argmax(adaptive.probabilities[-1]))] == "A"
