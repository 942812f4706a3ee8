"""stackopt.sensitivity of the ilq backend, against central finite differences of solve.

The results differentiated are feedback equilibria of backend ``ilq`` (the
iterated-LQ fixed point of the leader's plan against its belief, then of the
TRUE followers' response): random ConvexGames with smooth non-quadratic
costs (unstable dynamics up to spectral radius 3.5 on short horizons, with
and without a belief, one and two followers) and a pendulum-like
NonlinearGame with parameters of its dynamics.  The expected derivatives are
central differences of :func:`stackopt.solve` re-solved with each parameter
entry moved by ``h = 1e-5 (1 + |value|)`` at ``tol=1e-12`` (a code path
sharing no numerics with the implicit function theorem of
:mod:`stackopt.sensitivity.ilq`).  A second check: on an LQ game written as
a ConvexGame the ilq derivatives are the ``lq`` differentiator's on the
equivalent LQGame (the closed-form FSE recursion on tangents).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import central_differences
import numpy as np
import pytest
from central_differences import (
    RTOL,
    convex_values,
    solve_convex,
    stage_leader,
    terminal_leader,
)

import stackopt as so

ca = pytest.importorskip("casadi")
pytestmark = pytest.mark.casadi

OPTIONS = {"info": "feedback", "backend": "ilq", "tol": 1e-12}
OUTPUTS = ("x", "u_leader", "u_follower", "leader_cost", "follower_cost", "K_leader",
           "K_follower")


def check_fd(solve: Callable[[dict[str, Any]], Any], values: dict[str, Any], wrt: list[str],
             names: dict[str, str] | None = None) -> float:
    """:func:`central_differences.check_fd` on the feedback outputs."""
    return central_differences.check_fd(solve, values, wrt, OUTPUTS, names)


# --------------------------------------------------------------------------
# Random convex games with non-quadratic costs
# --------------------------------------------------------------------------

def stage_follower(x: Any, u_leader: Any, u_follower: Any, t: int, p: Any) -> Any:
    return ca.bilin(p["W"], x, x) + p["r"] * ca.sumsqr(u_follower) \
        + ca.dot(p["c"], u_follower) + 0.2 * ca.sum1(ca.exp(0.5 * u_follower)) \
        + 0.1 * ca.sumsqr(x[0] - u_follower[0]) ** 2


def terminal_follower(x: Any, p: Any) -> Any:
    return ca.bilin(p["W"], x, x) + 0.1 * ca.sum1(ca.log(ca.cosh(x)))


def params(values: dict[str, Any], who: str) -> dict[str, Any]:
    return {key.split(".", 1)[1]: v for key, v in values.items()
            if key.split(".", 1)[0] == who}


def convex_game(rng: np.random.Generator, n: int, ms: list[int], T: int, radius: float
                ) -> Callable[[dict[str, Any]], Any]:
    """A solve of a random game from its parameter values (two-player when one m).

    Keys ``"belief.<name>"`` give the leader a belief of its own; keys
    ``"shift.<name>"`` (the no-belief case) displace the leader's model of
    the follower from the truth, none when all are zero.
    """
    A = rng.standard_normal((n, n))
    A *= radius / np.max(np.abs(np.linalg.eigvals(A)))
    BL = rng.standard_normal((n, 1))
    BF = [rng.standard_normal((n, m)) for m in ms]
    k = len(ms)
    roles = ["follower"] if k == 1 else [f"follower[{j}]" for j in range(k)]

    def follower(p: dict[str, Any]) -> so.PlayerModel:
        return so.PlayerModel(stage_follower, terminal_follower, parameters=p)

    def model(values: dict[str, Any], who: str) -> so.PlayerModel | None:
        belief = who.replace("follower", "belief")
        if f"{belief}.W" in values:
            return follower(params(values, belief))
        shift = params(values, who.replace("follower", "shift"))
        if not any(np.any(v != 0) for v in shift.values()):
            return None
        base = params(values, who)
        return follower({key: base[key] + shift.get(key, 0.0) for key in base})

    def solve(values: dict[str, Any]) -> Any:
        leader = so.PlayerModel(stage_leader, terminal_leader,
                                parameters=params(values, "leader"))
        truths = [follower(params(values, who)) for who in roles]
        beliefs = [model(values, who) for who in roles]
        return solve_convex(A, BL, BF, leader, truths, beliefs, T, values["x0"], OPTIONS)

    return solve


@pytest.mark.parametrize("seed, radius, T", [(0, 0.8, 5), (1, 2.0, 4), (2, 3.5, 3)])
def test_convex_feedback_one_follower(seed: int, radius: float, T: int) -> None:
    rng = np.random.default_rng(seed)
    solve = convex_game(rng, 2, [1], T, radius)
    values = convex_values(rng, 2, [1], belief=False)
    values["shift.r"] = 0.0  # "belief.r": the leader's model moved away from the truth
    result = solve(values)
    assert so.parameter_names(result) == ["x0", "A", "B_leader", "B_follower"] + [
        k for k in values if k != "x0" and not k.startswith("shift")] + [
        "belief.W", "belief.r", "belief.c"]
    worst = check_fd(solve, values, list(values), {"shift.r": "belief.r"})
    assert worst <= RTOL


def test_convex_feedback_with_a_belief() -> None:
    rng = np.random.default_rng(11)
    solve = convex_game(rng, 2, [1], 4, 2.5)
    values = convex_values(rng, 2, [1], belief=True)
    result = solve(values)
    # the leader's model is far from the truth: its anticipated play is not the realized one
    anticipated = result.stats.extra["anticipated"]["x"]
    assert np.max(np.abs(anticipated - result.x)) > 1e-2
    check_fd(solve, values, list(values))


@pytest.mark.parametrize("seed, belief", [(22, False), (26, True)])
def test_convex_feedback_two_followers(seed: int, belief: bool) -> None:
    rng = np.random.default_rng(seed)
    solve = convex_game(rng, 2, [1, 1], 3, 3.5)
    values = convex_values(rng, 2, [1, 1], belief=belief)
    names = list(values)
    assert "follower[1].W" in names and ("belief[0].c" in names) == belief
    result = solve(values)
    assert isinstance(result.u_follower, list) and len(result.K_follower) == 2
    wrt = ["x0", "leader.goal", "follower[0].r", "follower[1].c"]
    wrt += ["belief[1].r", "belief[0].W"] if belief else []
    check_fd(solve, values, wrt)


def test_convex_feedback_two_followers_one_belief() -> None:
    # follower 0 has a belief of its own, follower 1 is planned for by its truth:
    # "belief[1].r" moves the leader's model of follower 1 alone
    rng = np.random.default_rng(26)
    solve = convex_game(rng, 2, [1, 1], 3, 3.5)
    values = convex_values(rng, 2, [1, 1], belief=True)
    values = {k: v for k, v in values.items() if not k.startswith("belief[1]")}
    values["shift[1].r"] = 0.0
    result = solve(values)
    assert "belief[1].r" in so.parameter_names(result)
    check_fd(solve, values, ["follower[1].r", "belief[0].c", "shift[1].r"],
             {"shift[1].r": "belief[1].r"})


# --------------------------------------------------------------------------
# A nonlinear game
# --------------------------------------------------------------------------

def nonlinear_solve(values: dict[str, Any]) -> Any:
    """The pendulum of :func:`central_differences.pendulum_solve`, unconstrained."""
    return central_differences.pendulum_solve(values, OPTIONS)


@pytest.mark.parametrize("belief", [False, True])
def test_nonlinear_feedback_dynamics_parameters(belief: bool) -> None:
    values = central_differences.pendulum_values(belief)
    result = nonlinear_solve(values)
    assert so.parameter_names(result) == list(values) + ([] if belief else ["belief.w"])
    check_fd(nonlinear_solve, values, list(values))


def two_driver_solve(values: dict[str, Any]) -> Any:
    """A unicycle-like leader and two followers on a lane (n = 4), the followers in Nash."""
    def dynamics(x: Any, u_leader: Any, u_follower: list[Any], t: int, p: Any) -> Any:
        return ca.vertcat(x[0] + 0.2 * x[2] * ca.cos(x[1]),
                          x[1] + 0.2 * p["turn"] * u_leader[0],
                          x[2] + 0.2 * (u_follower[0][0] - 0.1 * x[2] ** 2),
                          x[3] + 0.2 * (u_follower[1][0] + ca.sin(x[1])))

    leader = so.PlayerModel(lambda x, uL, uF, t: ca.sumsqr(x[:2] - 0.5) + ca.sumsqr(uL)
                            + 0.1 * ca.sumsqr(uF),
                            lambda x: ca.sumsqr(x[:2] - 0.5))

    def follower(i: int, w: Any) -> so.PlayerModel:
        return so.PlayerModel(lambda x, uL, uF, t, p: p["w"] * (x[2 + i] - 1.0) ** 2
                              + ca.sumsqr(uF) + 0.05 * ca.sumsqr(x[2] - x[3]),
                              lambda x, p: p["w"] * (x[2 + i] - 1.0) ** 2, parameters={"w": w})

    truths = [follower(i, values[f"follower[{i}].w"]) for i in range(2)]
    game = so.NonlinearGame(dynamics, 4, 1, [1, 1], leader, truths, horizon=4,
                            parameters={"turn": values["dynamics.turn"]})
    belief = None
    if "belief[1].w" in values:
        belief = [None, follower(1, values["belief[1].w"])]
    return so.solve(game, values["x0"], belief=belief, **OPTIONS)


@pytest.mark.parametrize("belief", [False, True])
def test_nonlinear_feedback_two_followers(belief: bool) -> None:
    values = {"x0": np.array([0.1, 0.2, 0.5, 0.8]), "dynamics.turn": 1.3,
              "follower[0].w": 2.0, "follower[1].w": 1.0}
    if belief:
        values["belief[1].w"] = 3.0
    result = two_driver_solve(values)
    assert len(result.u_follower) == 2
    check_fd(two_driver_solve, values, list(values))


# --------------------------------------------------------------------------
# A second code path: the lq differentiator on the same LQ game
# --------------------------------------------------------------------------

def test_lq_game_as_convex_game_agrees_with_the_lq_differentiator() -> None:
    rng = np.random.default_rng(5)
    n, T = 3, 6
    A = rng.standard_normal((n, n))
    A *= 1.8 / np.max(np.abs(np.linalg.eigvals(A)))
    BL, BF = rng.standard_normal((n, 1)), rng.standard_normal((n, 2))
    M = rng.standard_normal((n, n))
    QL, QF = np.eye(n), M @ M.T / n + 0.5 * np.eye(n)
    RL, RF = np.array([[0.7]]), np.array([[1.0, 0.2], [0.2, 0.6]])
    QFb = QF + 0.3 * np.eye(n)  # the leader's belief about the follower
    x0 = rng.standard_normal(n)

    def player(Q: Any, R: Any, own: int) -> so.PlayerModel:
        def stage(x: Any, uL: Any, uF: Any, t: int, p: Any) -> Any:
            return ca.bilin(p["Q"], x, x) + ca.bilin(p["R"], (x, uL, uF)[own],
                                                     (x, uL, uF)[own])

        return so.PlayerModel(stage, lambda x, p: ca.bilin(p["Q"], x, x),
                              parameters={"Q": Q, "R": R})

    # the terminal weight is Q itself in the ConvexGame: compare the LQGame's "Q" and
    # "Q_terminal" derivatives summed
    game = so.ConvexGame(A, BL, BF, player(QL, RL, 1), player(QF, RF, 2), horizon=T)
    mine = so.solve(game, x0, belief=player(QFb, RF, 2), **OPTIONS)
    lqg = so.LQGame(A, BL, BF, so.QuadraticCost(QL, RL), so.QuadraticCost(QF, RF), horizon=T)
    ref = so.solve(lqg, x0, info="feedback", backend="lq", belief=so.QuadraticCost(QFb, RF))
    assert mine.status is so.Status.OPTIMAL and ref.status is so.Status.OPTIMAL
    d = so.sensitivity(mine, ["x0", "leader.Q", "follower.Q", "follower.R", "belief.Q",
                              "belief.R"])
    e = so.sensitivity(ref, ["x0", "leader.Q", "leader.Q_terminal", "follower.Q",
                             "follower.Q_terminal", "follower.R", "belief.Q",
                             "belief.Q_terminal", "belief.R"])
    for name in ("x0", "leader.Q", "follower.Q", "follower.R", "belief.Q", "belief.R"):
        for key in OUTPUTS:
            expected = np.asarray(e[name][key])
            if name.endswith(".Q"):
                expected = expected + np.asarray(e[name + "_terminal"][key])
            got = np.asarray(d[name][key])
            size = max(1.0, float(np.max(np.abs(expected))))
            assert np.max(np.abs(got - expected)) <= 1e-8 * size, (name, key)


# --------------------------------------------------------------------------
# Refusals
# --------------------------------------------------------------------------

def test_refusals() -> None:
    rng = np.random.default_rng(3)
    A, BL, BF = 0.9 * np.eye(2), rng.standard_normal((2, 1)), rng.standard_normal((2, 1))
    leader = so.PlayerModel(lambda x, uL, uF, t: ca.sumsqr(x) + ca.sumsqr(uL))
    # two LQ solves do not reach the fixed point of a non-quadratic game
    bent = so.PlayerModel(lambda x, uL, uF, t: ca.sumsqr(x - 1) + ca.sumsqr(uF)
                          + ca.sum1(ca.exp(uF)))
    free = so.ConvexGame(A, BL, BF, leader, bent, horizon=4)
    with pytest.warns(so.InaccurateSolutionWarning, match="max_iter"):
        capped = so.solve(free, [1.0, -1.0], info="feedback", backend="ilq", max_iter=2)
    assert capped.status is not so.Status.OPTIMAL
    with pytest.raises(so.GameError, match="only an optimal result is differentiated"):
        so.sensitivity(capped, "x0")
    # an LQGame solved by ilq is differentiated by its LQ conditions, as by lq
    lq_game = so.LQGame(A, BL, BF, so.QuadraticCost(np.eye(2), 1.0),
                        so.QuadraticCost(np.eye(2), 1.0), horizon=4)
    by_ilq = so.solve(lq_game, [1.0, -1.0], info="feedback", backend="ilq")
    assert by_ilq.status is so.Status.OPTIMAL
    np.testing.assert_allclose(
        so.sensitivity(by_ilq, "follower.R")["K_leader"],
        so.sensitivity(so.solve(lq_game, [1.0, -1.0], info="feedback", backend="lq"),
                       "follower.R")["K_leader"], rtol=1e-6, atol=1e-9)
    # a result whose play is not its game's fixed point (moved by 1e-3): Newton's method
    # finds the fixed point, which differs from the recorded play
    plain = so.solve(free, [1.0, -1.0], **OPTIONS)
    assert plain.status is so.Status.OPTIMAL
    assert np.all(np.isfinite(so.sensitivity(plain, "x0")["u_leader"]))
    moved_play = dataclasses.replace(plain, u_leader=plain.u_leader + 1e-3)
    with pytest.raises(so.GameError, match="differs from the result in u_leader"):
        so.sensitivity(moved_play, "x0")
