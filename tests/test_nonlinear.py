"""NonlinearGame and feedback Stackelberg equilibria of nonlinear games (ilq backend).

Independent checks:

* the fixed-point certificate: the returned policies against the LQ feedback
  Stackelberg solution of the game's own LQ approximation around the
  returned trajectory, computed here by a second code path (derivatives
  built here with CasADi, and a dense per-stage solve of the stage
  Q-functions :math:`\\tfrac12 z^\\top (H + J^\\top S J) z + \\dots`, not
  stackopt.lqaffine);
* dynamic programming on a fine grid for a scalar nonlinear game (the
  iterated-LQ fixed point approximates the exact feedback equilibrium: the
  gap is bounded and printed, not required to vanish);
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
from stackopt.convex import LinearConstraint
from stackopt.nonlinear import NonlinearGame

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


# --------------------------------------------------------------------------
# Dynamic programming on a grid (scalar game)
# --------------------------------------------------------------------------

#: The scalar game's nonlinearity: mild enough that both players' stage problems stay
#: convex on the grid (a stronger one gives the follower two local responses, and the
#: iterated-LQ fixed point is then a local equilibrium that DP need not find).
SINE = 0.2


def scalar_dynamics(x: Any, uL: Any, uF: Any) -> Any:
    """The scalar game's dynamics on numpy grids (the game writes the same in CasADi)."""
    return x + SINE * np.sin(x) + uL + 0.5 * uF


def _argmin_parabolic(values: np.ndarray, grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Minimizer and minimum along the last axis, refined by a parabola through 3 points."""
    i = np.clip(np.argmin(values, axis=-1), 1, grid.size - 2)
    take = np.take_along_axis
    lo, mid, hi = (take(values, (i + d)[..., None], axis=-1)[..., 0] for d in (-1, 0, 1))
    h = grid[1] - grid[0]
    curv = lo - 2 * mid + hi
    shift = np.where(curv > 0, 0.5 * (lo - hi) / np.where(curv > 0, curv, 1), 0.0)
    shift = np.clip(shift, -1, 1)
    return grid[i] + shift * h, mid - 0.125 * (lo - hi) * shift


def dp_fse(T: int, xs: np.ndarray, us: np.ndarray) -> tuple[list[Any], list[Any]]:
    """Exact-up-to-grid FSE policies of the scalar game (module docstring of the test)."""
    from scipy.interpolate import CubicSpline

    # cubic splines (exact on the quadratic terminal values), so that the stage
    # objectives are smooth and the parabolic refinements of their minimizers accurate
    lo, hi = xs[0], xs[-1]

    def table(values: np.ndarray) -> Any:
        spline = CubicSpline(xs, values)

        # beyond the grid: the boundary value plus a steep quadratic, never a spurious
        # minimum of the spline's extrapolation
        def value(z: Any, nu: int = 0) -> Any:
            inside = np.clip(z, lo, hi)
            out = z - inside
            return spline(inside, nu) + 100 * (out ** 2 if nu == 0 else
                                               2 * out if nu == 1 else 2.0 * (out != 0))
        return value

    VL = table(5 * xs ** 2)
    VF = table(5 * (xs - 1) ** 2)
    leader_pol, follower_pol = [], []
    UL, UF = np.meshgrid(us, us, indexing="ij")
    for _ in range(T):
        uF_star = np.empty((xs.size, us.size))                       # (x, uL)
        for i, x in enumerate(xs):
            nxt = scalar_dynamics(x, UL, UF)
            qF = (x - 1) ** 2 + UF ** 2 + 0.3 * UL * UF + VF(nxt)
            u = us[np.argmin(qF, axis=1)]
            for _ in range(8):  # Newton on the spline from the grid's best point
                z = scalar_dynamics(x, us, u)
                u = u - (2 * u + 0.3 * us + 0.5 * VF(z, 1)) / (2 + 0.25 * VF(z, 2))
            uF_star[i] = u
        nxt = scalar_dynamics(xs[:, None], us[None, :], uF_star)
        qL = xs[:, None] ** 2 + us[None, :] ** 2 + VL(nxt)
        uL_star, _ = _argmin_parabolic(qL, us)                       # (x,)
        uF_on = np.array([CubicSpline(us, row)(u) for u, row in zip(uL_star, uF_star)])
        nxt = scalar_dynamics(xs, uL_star, uF_on)
        VL = table(xs ** 2 + uL_star ** 2 + VL(nxt))
        VF = table((xs - 1) ** 2 + uF_on ** 2 + 0.3 * uL_star * uF_on + VF(nxt))
        leader_pol.insert(0, uL_star)
        follower_pol.insert(0, uF_star)
    return leader_pol, follower_pol


def test_scalar_nonlinear_game_against_dynamic_programming() -> None:
    T = 5
    leader = so.PlayerModel(stage_cost=lambda x, uL, uF, t: x[0] ** 2 + uL[0] ** 2,
                            terminal_cost=lambda x: 5 * x[0] ** 2)
    follower = so.PlayerModel(
        stage_cost=lambda x, uL, uF, t: (x[0] - 1) ** 2 + uF[0] ** 2 + 0.3 * uL[0] * uF[0],
        terminal_cost=lambda x: 5 * (x[0] - 1) ** 2)
    game = NonlinearGame(lambda x, uL, uF, t: x + SINE * ca.sin(x) + uL + 0.5 * uF, 1, 1, 1,
                         leader, follower, T)
    x0 = 1.5
    res = so.solve(game, [x0], info="feedback")
    assert res.status is so.Status.OPTIMAL
    xs = np.linspace(-5, 5, 401)
    us = np.linspace(-4, 4, 241)
    leader_pol, follower_pol = dp_fse(T, xs, us)
    x, gaps = x0, []
    for t in range(T):
        uL = float(np.interp(x, xs, leader_pol[t]))
        uF = float(np.interp(uL, us, np.array([np.interp(x, xs, follower_pol[t][:, j])
                                               for j in range(us.size)])))
        gaps.append(abs(res.leader_policy(t, [x])[0] - uL) / max(1.0, abs(uL)))
        gaps.append(abs(res.follower_policy(t, [x], [uL])[0] - uF) / max(1.0, abs(uF)))
        x = float(scalar_dynamics(x, uL, uF))
    gap = max(gaps)
    print(f"iterated-LQ fixed point vs DP on a grid: largest policy gap {gap:.3e} "
          "(relative to max(1, |u|), along the DP play)")
    assert gap <= ILQ["dp_gap_rel"]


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


def test_inactive_follower_bounds_change_nothing() -> None:
    game = pendulum()
    free = so.solve(game, [1.0, 0.0], info="feedback")
    wide = 2 * float(np.max(np.abs(free.u_follower)))
    bounded = game.with_follower(game.follower.with_constraints(u_lower=[-wide],
                                                                u_upper=[wide]))
    res = so.solve(bounded, [1.0, 0.0], info="feedback")
    assert res.status is so.Status.OPTIMAL
    assert rel(res.u_leader, free.u_leader) <= 10 * so.play.DEFAULT_TOL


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
    from stackopt import lqcore

    # the same products, summed in another order: equal to rounding
    np.testing.assert_allclose(x, lqcore.rollout(lq.A, lq.B_leader, lq.B_follower,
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
