"""The iterated-LQ feedback solver with k followers (ilq backend), against second paths.

Independent checks:

* the LQ step (:func:`stackopt.lq.affine.fse_affine` with k follower models)
  against :func:`stackopt.lq.fse.feedback_sweep` on LQ games, and, with
  affine and cross terms, against dynamic programming by simulated
  costs-to-go and central differences
  (:func:`reference.affine_feedback_followers`, no recursion formula);
* on LQ games with 2 and 3 followers (random, unstable ones included), the
  ilq result against the lq backend's closed form (trajectory, costs, gains),
  with and without beliefs differing from the truth;
* on a nonlinear game with two followers, the fixed-point certificate: the
  returned policies against the k-follower LQ FSE of the game's LQ
  approximation around the returned play, derivatives built here by CasADi
  and the FSE by the simulation reference;
* constraints hold on the returned play; contradictory ones give a non-ok status.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import casadi as ca
import numpy as np
import pytest
import reference as ref
from strategies import random_followers_game
from tolerances import CONDITIONING, ILQ, ILQ_FOLLOWERS

import stackopt as so
from stackopt.games.convex import ConvexGame
from stackopt.games.nonlinear import NonlinearGame
from stackopt.lq import affine as lqaffine
from stackopt.lq import reference as lqreference
from stackopt.lq.fse import feedback_sweep

pytestmark = pytest.mark.casadi


def rel(a: Any, b: Any) -> float:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return float(np.max(np.abs(a - b)) / max(float(np.max(np.abs(b))), 1e-300))


# --------------------------------------------------------------------------
# The LQ step
# --------------------------------------------------------------------------

def _random_psd(rng: np.random.Generator, size: int, floor: float) -> np.ndarray:
    X = rng.standard_normal((size, size))
    return X @ X.T / size + floor * np.eye(size)


def random_affine_approximation(seed: int, n: int, sizes: tuple[int, ...], T: int,
                                radius: float) -> lqaffine.LQApproximation:
    """Time-varying affine dynamics of spectral radius ``radius``; every player's stage
    Hessian a full PSD matrix in z (cross terms between all controls and the state) with
    its own control block made definite, random gradients and offsets."""
    rng = np.random.default_rng(seed)
    mL, mF = 1, sum(sizes)
    N = n + mL + mF
    A = rng.standard_normal((T, n, n))
    for t in range(T):
        A[t] *= radius / max(np.max(np.abs(np.linalg.eigvals(A[t]))), 1e-9)
    cuts = np.cumsum((0, *sizes))
    owns = [slice(n, n + mL)] + [slice(n + mL + cuts[j], n + mL + cuts[j + 1])
                                 for j in range(len(sizes))]

    def model(own: slice) -> lqaffine.QuadraticModel:
        H = np.stack([0.3 * _random_psd(rng, N, 0.0) for _ in range(T)])
        H[:, own, own] += np.eye(own.stop - own.start)
        return lqaffine.QuadraticModel(H, rng.standard_normal((T, N)),
                                       _random_psd(rng, n, 0.1), rng.standard_normal(n))

    models = [model(own) for own in owns]
    return lqaffine.LQApproximation(A, rng.standard_normal((T, n, mL)),
                                    rng.standard_normal((T, n, mF)),
                                    rng.standard_normal((T, n)), models[0], models[1],
                                    tuple(models[1:]), sizes)


def _reference(approx: lqaffine.LQApproximation, leader: Any = None) -> dict[str, Any]:
    models = (approx.leader, *approx.followers)
    return ref.affine_feedback_followers(
        approx.A, approx.B_leader, approx.B_follower, approx.c, [m.H for m in models],
        [m.g for m in models], [m.H_terminal for m in models], [m.g_terminal for m in models],
        approx.follower_sizes, leader)


AFFINE_CASES = [(0, 2, (1, 1), 6, 0.9), (1, 3, (1, 2), 8, 1.5), (2, 3, (2, 1, 1), 6, 3.5),
                (3, 2, (1, 1, 1), 10, 2.5), (4, 4, (2, 2), 12, 1.2)]


@pytest.mark.parametrize("case", AFFINE_CASES)
def test_affine_step_matches_dynamic_programming_by_simulation(case: tuple[Any, ...]) -> None:
    approx = random_affine_approximation(*case)
    sol = lqaffine.fse_affine(approx)
    dp = _reference(approx)
    assert rel(sol.K_leader, np.stack(dp["KL"])) <= ILQ_FOLLOWERS["vs_dp_rel"]
    assert rel(sol.k_leader, np.stack(dp["kL"])) <= ILQ_FOLLOWERS["vs_dp_rel"]
    assert rel(sol.P_state, np.stack(dp["Rx"])) <= ILQ_FOLLOWERS["vs_dp_rel"]
    assert rel(sol.P_leader, np.stack(dp["RL"])) <= ILQ_FOLLOWERS["vs_dp_rel"]
    assert rel(sol.k_follower, np.stack(dp["r"])) <= ILQ_FOLLOWERS["vs_dp_rel"]
    # the followers' Nash response to another leader policy
    rng = np.random.default_rng(case[0] + 100)
    K = rng.standard_normal(sol.K_leader.shape)
    k = rng.standard_normal(sol.k_leader.shape)
    br = lqaffine.fse_affine(approx, K_leader=K, k_leader=k)
    dp = _reference(approx, (K, k))
    assert rel(br.P_state, np.stack(dp["Rx"])) <= ILQ_FOLLOWERS["vs_dp_rel"]
    assert rel(br.k_follower, np.stack(dp["r"])) <= ILQ_FOLLOWERS["vs_dp_rel"]


def lq_approximation(game: so.LQGame,
                     beliefs: list[so.QuadraticCost] | None = None) -> lqaffine.LQApproximation:
    """The k-follower LQ game as an affine approximation around 0 (costs 1/2 z'Hz: H = 2Q)."""
    T, n, mL = game.horizon, game.n, game.B_leader.shape[1]
    sizes = game.m_followers
    N = n + mL + sum(sizes)
    cuts = np.cumsum((0, *sizes))

    def model(cost: so.QuadraticCost, own: slice) -> lqaffine.QuadraticModel:
        H = np.zeros((N, N))
        H[:n, :n], H[own, own] = 2 * cost.Q, 2 * cost.R
        return lqaffine.QuadraticModel(np.broadcast_to(H, (T, N, N)), np.zeros((T, N)),
                                       2 * cost.Q_terminal, np.zeros(n))

    costs = beliefs if beliefs is not None else list(game.followers)
    fm = tuple(model(c, slice(n + mL + cuts[j], n + mL + cuts[j + 1]))
               for j, c in enumerate(costs))
    BF = np.hstack(game.B_followers)
    return lqaffine.LQApproximation(np.broadcast_to(game.A, (T, n, n)),
                                    np.broadcast_to(game.B_leader, (T, n, mL)),
                                    np.broadcast_to(BF, (T, *BF.shape)), np.zeros((T, n)),
                                    model(game.leader, slice(n, n + mL)), fm[0], fm, sizes)


#: (seed, n, k, horizon, spectral radius): unstable games and long horizons included.
LQ_CASES = [(0, 3, 2, 10, 0.8), (1, 4, 3, 30, 1.6), (2, 3, 2, 60, 3.5), (3, 5, 3, 100, 1.1),
            (4, 2, 2, 40, 2.5)]


@pytest.mark.parametrize("case", LQ_CASES)
def test_affine_step_on_lq_games_is_the_fse_from_the_definition(case: tuple[Any, ...]) -> None:
    """On LQ games the affine step is the k-follower FSE, checked against the reference
    built from the definition (values summed from rollouts, no value recursion)."""
    game, _, _ = random_followers_game(*case)
    sol = lqaffine.fse_affine(lq_approximation(game))
    KL, KF = lqreference.followers_fse_reference(game)
    assert rel(sol.K_leader, KL) <= ILQ["vs_fse_rel"]
    assert rel(sol.K_follower, KF) <= ILQ["vs_fse_rel"]
    assert np.max(np.abs(sol.D_state)) == 0.0 and np.max(np.abs(sol.k_follower)) == 0.0
    # the LQ-game entry point is the same recursion, values halved to the paper's
    fb = feedback_sweep(game.A, game.B_leader, game.B_followers, game.leader,
                        game.followers, game.horizon)
    assert np.array_equal(fb.K_leader, sol.K_leader)
    for j in range(game.n_followers):
        assert np.array_equal(fb.V_followers[:, j], sol.S_followers[j] / 2)


@pytest.mark.parametrize("case", AFFINE_CASES + [(5, 3, (2,), 8, 2.0), (6, 2, (1,), 12, 3.5)])
def test_affine_tangent_against_central_differences(case: tuple[Any, ...]) -> None:
    """The forward-mode tangent of the recursion (time-varying data, cross terms, one
    follower or k) is its derivative along the relative probe of A, by central differences,
    and leaves the recursion's numbers as they are."""
    approx = random_affine_approximation(*case)
    sol = lqaffine.fse_affine(approx, tangent=True)
    plain = lqaffine.fse_affine(approx)
    assert np.array_equal(sol.K_leader, plain.K_leader)
    assert np.array_equal(sol.K_follower, plain.K_follower)
    assert sol.rcond is not None and 0.0 < sol.rcond <= 1.0
    h, D = 1e-7, lqaffine.probe_direction(approx.A.shape[1:])

    def moved(sign: float) -> lqaffine.AffineFSE:
        return lqaffine.fse_affine(dataclasses.replace(approx, A=approx.A * (1 + sign * h * D)))

    up, down = moved(1.0), moved(-1.0)
    fdKL = (up.K_leader - down.K_leader) / (2 * h)
    fdKF = (up.K_follower - down.K_follower) / (2 * h)
    assert sol.dK_leader is not None
    assert rel(sol.dK_leader, fdKL) <= CONDITIONING["tangent_vs_fd"]
    probe = np.abs(approx.A * D).max() / np.abs(approx.A).max()
    kappa = max(np.abs(fdKL).max() / np.abs(sol.K_leader).max(),
                np.abs(fdKF).max() / np.abs(sol.K_follower).max()) / probe
    assert sol.sensitivity == pytest.approx(kappa, rel=CONDITIONING["tangent_vs_fd"])
    # the followers' response to given gains, their derivative carried on
    resp = lqaffine.fse_affine(approx, K_leader=sol.K_leader, k_leader=sol.k_leader,
                               tangent=True, dK_leader=sol.dK_leader)
    assert resp.sensitivity == pytest.approx(sol.sensitivity, rel=1e-10)


# --------------------------------------------------------------------------
# The solver on LQ games: the closed form
# --------------------------------------------------------------------------

def _convert(game: so.LQGame, kind: str) -> Any:
    return {"convex": ConvexGame.from_lq, "nonlinear": NonlinearGame.from_lq,
            "lq": lambda g: g}[kind](game)


def _beliefs(game: Any, beliefs: list[so.QuadraticCost], which: str) -> Any:
    """None (the truth), the first follower wrong, or every follower wrong."""
    if which == "truth":
        return None
    chosen = [beliefs[0]] + [None] * (len(beliefs) - 1) if which == "first" else beliefs
    if isinstance(game, so.LQGame):
        return chosen
    return [None if b is None else so.PlayerModel.from_quadratic(b, "follower") for b in chosen]


#: Unstable games and long horizons; not (8, 3, 3, 100, 3.5): there a relative change of
#: 1e-14 in A moves the closed form's own gains by O(1) (the FSE recursion amplifies
#: rounding), so no two paths agree and ilq reports a non-ok status (leader_plan).
SOLVER_CASES = [(0, 3, 2, 10, 0.8), (1, 4, 3, 20, 1.6), (2, 3, 2, 30, 3.5), (5, 3, 3, 50, 1.2),
                (6, 4, 2, 100, 2.0)]


@pytest.mark.parametrize("case", SOLVER_CASES)
@pytest.mark.parametrize("kind", ["convex", "nonlinear", "lq"])
@pytest.mark.parametrize("which", ["truth", "first", "all"])
def test_ilq_with_followers_matches_the_lq_closed_form(case: tuple[Any, ...], kind: str,
                                                       which: str) -> None:
    lq, beliefs, x0 = random_followers_game(*case)
    game = _convert(lq, kind)
    expected = so.solve(lq, x0, info="feedback", backend="lq",
                        belief=_beliefs(lq, beliefs, which))
    got = so.solve(game, x0, info="feedback", backend="ilq",
                   belief=_beliefs(game, beliefs, which))
    assert expected.status == "optimal" and got.status == "optimal", got.stats.extra["accuracy"]
    tol = ILQ["vs_fse_rel"]
    assert rel(got.x, expected.x) <= tol
    assert rel(got.u_leader, expected.u_leader) <= tol
    assert rel(got.K_leader, expected.K_leader) <= tol
    assert abs(got.leader_cost - expected.leader_cost) <= tol * abs(expected.leader_cost)
    k = lq.n_followers
    assert isinstance(got.u_follower, list) and len(got.u_follower) == k
    assert isinstance(got.K_follower, list) and len(got.K_follower) == k
    for j in range(k):
        assert rel(got.u_follower[j], expected.u_follower[j]) <= tol
        assert rel(got.K_follower[j], expected.K_follower[j]) <= tol
        assert abs(got.follower_cost[j] - expected.follower_cost[j]) \
            <= tol * abs(expected.follower_cost[j])
        assert f"follower[{j}]_fixed_point" in got.residuals
        assert f"follower[{j}]_feasibility" in got.residuals
    assert got.residuals["leader_plan"] <= tol
    # the policies: u^j = -K^j (A x + B^L u^L) on an LQ game, anywhere
    rng = np.random.default_rng(0)
    x, uL = rng.standard_normal(lq.n), rng.standard_normal(lq.B_leader.shape[1])
    for t in (0, lq.horizon - 1):
        assert rel(got.leader_policy(t, x), expected.leader_policy(t, x)) <= tol
        for j in range(k):
            assert rel(got.follower_policy(t, x, uL, j),
                       expected.follower_policy(t, x, uL, j)) <= tol


def test_policies_replay_the_returned_play() -> None:
    lq, beliefs, x0 = random_followers_game(7, 3, 2, 15, 1.3)
    res = so.solve(ConvexGame.from_lq(lq), x0, info="feedback", backend="ilq",
                   belief=_beliefs(ConvexGame.from_lq(lq), beliefs, "first"))
    assert res.status == "optimal"
    for t in range(lq.horizon):
        uL = res.leader_policy(t, res.x[t])
        assert rel(uL, res.u_leader[t]) <= ILQ["replay_rel"]
        for j in range(2):
            assert rel(res.follower_policy(t, res.x[t], uL, j), res.u_follower[j][t]) \
                <= ILQ["replay_rel"]


def test_one_follower_sequence_is_the_two_player_game_with_lists() -> None:
    lq, beliefs, x0 = random_followers_game(3, 3, 1, 12, 1.4)
    single = so.LQGame(lq.A, lq.B_leader, lq.B_followers[0], lq.leader, lq.followers[0],
                       lq.horizon)
    one = so.solve(ConvexGame.from_lq(lq), x0, info="feedback", backend="ilq")
    two = so.solve(ConvexGame.from_lq(single), x0, info="feedback", backend="ilq")
    assert one.status == two.status == "optimal"
    assert np.array_equal(one.x, two.x) and np.array_equal(one.u_follower[0], two.u_follower)
    assert np.array_equal(one.K_follower[0], two.K_follower)
    assert one.follower_cost == [two.follower_cost]


# --------------------------------------------------------------------------
# A nonlinear game with two followers: three unicycles
# --------------------------------------------------------------------------

DT = 0.25
GOALS = (np.array([4.0, 1.0]), np.array([3.0, -2.0]), np.array([-1.0, 3.0]))


def _unicycle(x: Any, u: Any) -> list[Any]:
    return [x[0] + DT * x[3] * ca.cos(x[2]), x[1] + DT * x[3] * ca.sin(x[2]),
            x[2] + DT * u[0], x[3] + DT * u[1]]


def three_unicycles_dynamics(x: Any, uL: Any, uF: list[Any], t: int) -> Any:
    return ca.vertcat(*_unicycle(x[0:4], uL), *_unicycle(x[4:8], uF[0]),
                      *_unicycle(x[8:12], uF[1]))


def _agent_cost(i: int, x: Any, u: Any, near: float, weight: float = 1.0) -> Any:
    p = x[4 * i:4 * i + 2]
    lead = x[0:2]
    # its goal, keeping near the leader (followers) or the followers' mean (leader)
    other = 0.5 * (x[4:6] + x[8:10]) if i == 0 else lead
    return weight * ca.sumsqr(p - GOALS[i]) + near * ca.sumsqr(p - other) \
        + 0.1 * x[4 * i + 3] ** 2 + ca.sumsqr(u)


def _model(i: int, near: float, weight: float = 1.0, **constraints: Any) -> so.PlayerModel:
    def terminal(x: Any) -> Any:
        return 5 * _agent_cost(i, x, ca.DM.zeros(2), near, weight)

    return so.PlayerModel(stage_cost=lambda x, uL, uF, t: _agent_cost(
        i, x, uL if i == 0 else uF, near, weight), terminal_cost=terminal, **constraints)


def three_unicycles(T: int = 12, followers: tuple[so.PlayerModel, ...] | None = None,
                    leader: so.PlayerModel | None = None) -> NonlinearGame:
    models = followers if followers is not None else (_model(1, 0.2), _model(2, 0.3))
    return NonlinearGame(three_unicycles_dynamics, 12, 2, [2, 2],
                         leader if leader is not None else _model(0, 0.1), list(models), T)


X0 = np.array([0.0, 0.0, 0.3, 0.5, 1.0, -1.0, -0.4, 0.8, -1.0, 1.0, 1.2, 0.2])


def _approximation(game: NonlinearGame, models: tuple[so.PlayerModel, ...], x: np.ndarray,
                   uL: np.ndarray, uF: np.ndarray) -> dict[str, Any]:
    """The game's LQ approximation around (x, uL, uF), derivatives built here by CasADi."""
    n, mL, ms = game.n, game.m_leader, game.m_followers
    xs, a = ca.SX.sym("x", n), ca.SX.sym("a", mL)
    us = [ca.SX.sym(f"u{j}", m) for j, m in enumerate(ms)]
    z = ca.vertcat(xs, a, *us)
    f = ca.vec(game.dynamics(xs, a, us, 0))
    costs = [game.leader.stage_cost(xs, a, ca.vertcat(*us), 0)]
    costs += [model.stage_cost(xs, a, us[j], 0) for j, model in enumerate(models)]
    terminal = [game.leader.terminal_cost(xs)] + [m.terminal_cost(xs) for m in models]
    fn = ca.Function("d", [xs, a, *us], [f, ca.jacobian(f, z)]
                     + [v for c in costs for v in ca.hessian(c, z)])
    tn = ca.Function("t", [xs], [v for c in terminal for v in ca.hessian(c, xs)])
    cuts = np.cumsum((0, *ms))
    T, k = game.horizon, len(models)
    out: dict[str, Any] = {"A": [], "BL": [], "BF": [], "c": [], "H": [[] for _ in range(k + 1)],
                           "g": [[] for _ in range(k + 1)]}
    for t in range(T):
        vals = [np.asarray(v, dtype=float) for v in
                fn(x[t], uL[t], *[uF[t, cuts[j]:cuts[j + 1]] for j in range(k)])]
        J = vals[1]
        out["A"].append(J[:, :n])
        out["BL"].append(J[:, n:n + mL])
        out["BF"].append(J[:, n + mL:])
        out["c"].append(vals[0].ravel() - x[t + 1])
        for p in range(k + 1):
            out["H"][p].append(vals[2 + 2 * p])
            out["g"][p].append(vals[3 + 2 * p].ravel())
    tv = [np.asarray(v, dtype=float) for v in tn(x[-1])]
    out["HT"] = [tv[2 * p] for p in range(k + 1)]
    out["gT"] = [tv[2 * p + 1].ravel() for p in range(k + 1)]
    return out


def _lq_fse(game: NonlinearGame, models: tuple[so.PlayerModel, ...], x: np.ndarray,
            uL: np.ndarray, uF: np.ndarray, leader: Any = None) -> dict[str, Any]:
    """The k-follower LQ FSE of the approximation (deviations), by the simulation reference."""
    d = _approximation(game, models, x, uL, uF)
    policy = None
    if leader is not None:  # the announced u = k - K x, written in deviations
        K, k = leader
        policy = (K, k - np.einsum("tij,tj->ti", K, x[:-1]) - uL)
    return ref.affine_feedback_followers(
        np.array(d["A"]), np.array(d["BL"]), np.array(d["BF"]), np.array(d["c"]),
        [np.array(H) for H in d["H"]], [np.array(g) for g in d["g"]], d["HT"], d["gT"],
        game.m_followers, policy)


def certificate(game: NonlinearGame, res: so.Result, beliefs: tuple[so.PlayerModel, ...]
                ) -> float:
    """Policies against the LQ FSE around the anticipated / realized plays; the worst gap.

    Gaps relative to max(1, the largest control of the plays): the scale of the
    iteration's fixed-point measure.
    """
    ant = res.stats.extra["anticipated"]
    xa, uLa, uFa = ant["x"], ant["u_leader"], ant["u_follower"]
    lead = _lq_fse(game, beliefs, xa, uLa, uFa)
    x, uL, uF = res.x, res.u_leader, np.hstack(res.u_follower)
    assert res.K_leader is not None and res.k_leader is not None
    follow = _lq_fse(game, tuple(game.followers), x, uL, uF,
                     leader=(res.K_leader, res.k_leader))
    floor = max(1.0, *(float(np.max(np.abs(v))) for v in (uL, uF, uLa, uFa)))
    rng = np.random.default_rng(0)
    cuts = np.cumsum((0, *game.m_followers))
    worst = 0.0
    for t in range(game.horizon):
        for _ in range(3):
            dx, du = rng.standard_normal(game.n), rng.standard_normal(game.m_leader)
            expected = uLa[t] + lead["kL"][t] - lead["KL"][t] @ dx
            worst = max(worst, float(np.max(np.abs(res.leader_policy(t, xa[t] + dx)
                                                   - expected))) / floor)
            expected = uF[t] + follow["r"][t] - follow["Rx"][t] @ dx - follow["RL"][t] @ du
            for j in range(game.n_followers):
                got = res.follower_policy(t, x[t] + dx, uL[t] + du, j)
                worst = max(worst, float(np.max(np.abs(
                    got - expected[cuts[j]:cuts[j + 1]]))) / floor)
    return worst


def random_x0(seed: int) -> np.ndarray:
    """Positions on [-3, 3]^2, headings on [-pi, pi), speeds on [0, 1]."""
    rng = np.random.default_rng(seed)
    x0 = np.zeros(12)
    for a in range(3):
        x0[4 * a:4 * a + 2] = rng.uniform(-3, 3, 2)
        x0[4 * a + 2] = rng.uniform(-np.pi, np.pi)
        x0[4 * a + 3] = rng.uniform(0, 1)
    return x0


@pytest.mark.parametrize("start,belief", [(None, None), (None, "first"), (1, "both"),
                                          (2, None)])
def test_fixed_point_certificate_on_three_unicycles(start: int | None,
                                                    belief: str | None) -> None:
    game = three_unicycles()
    x0 = X0 if start is None else random_x0(start)
    wrong = (_model(1, 1.0, 0.5), _model(2, 0.0, 2.0))
    beliefs = {None: tuple(game.followers), "first": (wrong[0], game.followers[1]),
               "both": wrong}[belief]
    given = None if belief is None else list(beliefs)
    res = so.solve(game, x0, info="feedback", belief=given)
    assert res.stats.backend == "ilq"
    assert res.status is so.Status.OPTIMAL, res.stats.extra.get("accuracy")
    assert res.stats.raw_status == "converged"
    # the game is nonlinear: the followers' policies react to (x, u^L) through A_t
    assert float(np.max(np.ptp(res.policy_dynamics[0], axis=0))) > 0.1
    worst = certificate(game, res, beliefs)
    print(f"fixed-point certificate (three unicycles, belief {belief}): {worst:.2e}")
    assert worst <= ILQ["certificate_rel"]
    x = game.rollout(x0, res.u_leader, np.hstack(res.u_follower))
    assert rel(res.x, x) <= ILQ["replay_rel"]


def test_a_warm_start_reaches_the_same_play_in_fewer_iterations() -> None:
    game = three_unicycles()
    cold = so.solve(game, X0, info="feedback", backend="ilq")
    warm = so.solve(game, X0, info="feedback", backend="ilq", warm_start=cold)
    assert cold.status == warm.status == "optimal"
    assert warm.stats.iterations < cold.stats.iterations
    assert rel(warm.x, cold.x) <= ILQ["certificate_rel"]


# --------------------------------------------------------------------------
# Constraints and failures
# --------------------------------------------------------------------------

def test_follower_bounds_hold_on_the_returned_play() -> None:
    game = three_unicycles()
    free = so.solve(game, X0, info="feedback", backend="ilq")
    assert free.status == "optimal"
    lim = 0.5 * float(np.max(np.abs(free.u_follower[1][:, 1])))
    bounded = three_unicycles(followers=(game.followers[0], _model(
        2, 0.3, u_lower=[-10.0, -lim], u_upper=[10.0, lim])))
    res = so.solve(bounded, X0, info="feedback", backend="ilq")
    assert res.status is so.Status.OPTIMAL, res.stats.extra.get("accuracy")
    assert np.max(np.abs(res.u_follower[1][:, 1])) <= lim + ILQ["feasibility_abs"]
    assert np.isclose(np.max(np.abs(res.u_follower[1][:, 1])), lim, atol=1e-6)  # it binds
    assert res.residuals["follower[1]_feasibility"] <= ILQ["feasibility_abs"]
    assert rel(bounded.rollout(X0, res.u_leader, np.hstack(res.u_follower)), res.x) \
        <= ILQ["replay_rel"]


def test_a_follower_norm_constraint_holds_on_the_returned_play() -> None:
    # a convex stage constraint on follower 0's own controls, |u^1_t| <= r
    game = three_unicycles()
    free = so.solve(game, X0, info="feedback", backend="ilq")
    r = 0.5 * float(np.max(np.linalg.norm(free.u_follower[0], axis=1)))
    limited = three_unicycles(followers=(_model(
        1, 0.2, inequalities=lambda x, u, t: ca.sumsqr(u) - r ** 2), game.followers[1]))
    res = so.solve(limited, X0, info="feedback", backend="ilq")
    assert res.status is so.Status.OPTIMAL, res.stats.extra.get("accuracy")
    norms = np.linalg.norm(res.u_follower[0], axis=1)
    assert np.max(norms) ** 2 - r ** 2 <= ILQ["feasibility_abs"]
    assert np.isclose(np.max(norms), r, atol=1e-6)  # it binds
    assert res.residuals["follower[0]_feasibility"] <= ILQ["feasibility_abs"]


def test_leader_bounds_hold_on_the_returned_play() -> None:
    game = three_unicycles()
    free = so.solve(game, X0, info="feedback", backend="ilq")
    lim = 0.5 * float(np.max(np.abs(free.u_leader[:, 1])))
    bounded = three_unicycles(leader=_model(0, 0.1, u_lower=[-10.0, -lim],
                                            u_upper=[10.0, lim]))
    res = so.solve(bounded, X0, info="feedback", backend="ilq")
    assert res.status is so.Status.OPTIMAL, res.stats.extra.get("accuracy")
    assert np.max(np.abs(res.u_leader[:, 1])) <= lim + ILQ["feasibility_abs"]
    assert np.isclose(np.max(np.abs(res.u_leader[:, 1])), lim, atol=1e-6)
    assert res.residuals["leader_feasibility"] <= ILQ["feasibility_abs"]


def test_contradictory_constraints_give_a_non_ok_status() -> None:
    rows = (so.LinearConstraint(C_u=[[1.0, 0.0]], d=[-1.0]),
            so.LinearConstraint(C_u=[[-1.0, 0.0]], d=[-1.0]))
    game = three_unicycles(T=6, followers=(_model(1, 0.2), _model(2, 0.3,
                                                                 linear_constraints=rows)))
    with pytest.warns(so.InaccurateSolutionWarning):
        res = so.solve(game, X0, info="feedback", backend="ilq", max_iter=60)
    assert not res.status.ok
    assert all(np.all(np.isnan(u)) for u in res.u_follower)
    assert isinstance(res.K_follower, list) and len(res.K_follower) == 2


@pytest.mark.parametrize("T", [1, 6])
def test_a_non_unique_stage_nash_is_refused(T: int) -> None:
    from test_followers import _singular_game

    lq, beliefs, x0 = _singular_game(T)
    game = ConvexGame.from_lq(lq)
    models = [so.PlayerModel.from_quadratic(b, "follower") for b in beliefs]
    with pytest.raises(so.NashNotUnique, match="believed followers' Nash response is not unique"):
        so.solve(game, x0, "feedback", backend="ilq", max_iter=20)
    with pytest.raises(so.NashNotUnique, match="TRUE followers' Nash response is not unique"):
        so.solve(game, x0, "feedback", backend="ilq", belief=models, max_iter=20)


def test_a_belief_update_simulation_plays_the_first_plan_until_the_update() -> None:
    game = three_unicycles(T=8)
    wrong = [_model(1, 1.0, 0.5), None]
    first = so.solve(game, X0, info="feedback", belief=wrong)
    sim = so.simulate_belief_update(game, X0, "feedback", wrong, None, 3)
    assert first.status == "optimal"
    # until the update the play is the first plan's, realized by the TRUE followers
    assert rel(sim.x[:4], first.x[:4]) <= ILQ["certificate_rel"]
    # after it the leader plans against the truth: another play than the first plan's
    assert rel(sim.x[4:], first.x[4:]) > 1e-3
