"""stackopt.sensitivity of the casadi backend, against central finite differences of solve.

The games are general (PlayerModel functions of their ``parameters``): random
convex games under open-loop information (unstable dynamics, spectral radius
up to 3.5, active control bounds, beliefs, one and two followers), a
nonlinear game with parameters of its dynamics, and static bilevel problems
with active constraints.  The expected derivatives are central differences
of :func:`stackopt.solve` re-solved with each parameter entry moved by
``h = 1e-5 (1 + |value|)`` (a code path sharing no numerics with the implicit
function theorem of :mod:`stackopt.sensitivity.casadi`), with tight solver
tolerances (IPOPT's 1e-12, the Scholtes schedule down to 1e-12).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import central_differences
import numpy as np
import pytest
from central_differences import as_list, convex_values, solve_convex, terminal_leader

import stackopt as so

ca = pytest.importorskip("casadi")

OPTIONS = {"backend": "casadi", "tol": 1e-9, "schedule": (1e-1, 1e-2, 1e-4, 1e-6, 1e-8,
                                                          1e-10, 1e-12)}
OUTPUTS = ("x", "u_leader", "u_follower", "leader_cost", "follower_cost")


def check_fd(solve: Callable[[dict[str, Any]], Any], values: dict[str, Any], wrt: list[str],
             outputs: tuple[str, ...] = OUTPUTS) -> float:
    """:func:`central_differences.check_fd` on the open-loop outputs."""
    return central_differences.check_fd(solve, values, wrt, outputs)


# --------------------------------------------------------------------------
# Random convex games, open loop
# --------------------------------------------------------------------------

def stage_leader(x: Any, u_leader: Any, u_follower: Any, t: int, p: Any) -> Any:
    return ca.sumsqr(x - p["goal"]) + p["r"] * ca.sumsqr(u_leader) + 0.1 * ca.sumsqr(u_follower)


def stage_follower(x: Any, u_leader: Any, u_follower: Any, t: int, p: Any) -> Any:
    return ca.bilin(p["W"], x, x) + p["r"] * ca.sumsqr(u_follower) \
        + ca.dot(p["c"], u_follower)


def terminal_follower(x: Any, p: Any) -> Any:
    return ca.bilin(p["W"], x, x)


def convex_game(rng: np.random.Generator, n: int, ms: list[int], T: int, radius: float,
                bound: float) -> Callable[[dict[str, Any]], Any]:
    """A solve of a random game from its parameter values (two-player when one m)."""
    A = rng.standard_normal((n, n))
    A *= radius / np.max(np.abs(np.linalg.eigvals(A)))
    BL = rng.standard_normal((n, 1))
    BF = [rng.standard_normal((n, m)) for m in ms]
    k = len(ms)
    roles = ["follower"] if k == 1 else [f"follower[{j}]" for j in range(k)]

    def params(values: dict[str, Any], who: str) -> dict[str, Any]:
        return {key.split(".", 1)[1]: v for key, v in values.items()
                if key.split(".", 1)[0] == who}

    def follower(values: dict[str, Any], who: str, m: int) -> so.PlayerModel:
        return so.PlayerModel(stage_follower, terminal_follower, parameters=params(values, who),
                              u_lower=-bound * np.ones(m), u_upper=bound * np.ones(m))

    def solve(values: dict[str, Any]) -> Any:
        leader = so.PlayerModel(stage_leader, terminal_leader,
                                parameters=params(values, "leader"),
                                u_lower=[-2 * bound], u_upper=[2 * bound])
        truths = [follower(values, who, m) for who, m in zip(roles, ms)]
        beliefs = [follower(values, who.replace("follower", "belief"), m)
                   if f"{who.replace('follower', 'belief')}.W" in values else None
                   for who, m in zip(roles, ms)]
        return solve_convex(A, BL, BF, leader, truths, beliefs, T, values["x0"], OPTIONS)

    return solve


def active_count(result: Any, bound: float) -> int:
    us = as_list(result.u_follower) + [np.asarray(result.u_leader) / 2]
    return int(sum(np.count_nonzero(np.abs(np.abs(u) - bound) < 1e-7) for u in us))


@pytest.mark.parametrize("seed, radius", [(3, 0.8), (4, 0.8), (0, 2.0), (2, 2.0), (1, 3.5),
                                          (7, 3.5)])
def test_convex_open_loop_one_follower_with_active_bounds(seed: int, radius: float) -> None:
    rng = np.random.default_rng(seed)
    solve = convex_game(rng, 2, [1], 3, radius, 1.0)
    values = convex_values(rng, 2, [1], belief=False)
    check_fd(solve, values, list(values))
    assert active_count(solve(values), 1.0) >= 1  # the derivatives cross active bounds


def test_convex_open_loop_with_a_belief() -> None:
    rng = np.random.default_rng(11)
    solve = convex_game(rng, 2, [1], 3, 2.5, 1.0)
    values = convex_values(rng, 2, [1], belief=True)
    result = solve(values)
    # the leader's model is far from the truth: its anticipated play is not the realized one
    assert result.status is so.Status.OPTIMAL
    check_fd(solve, values, list(values))


@pytest.mark.parametrize("seed, belief", [(22, False), (26, True), (29, True)])
def test_convex_open_loop_two_followers(seed: int, belief: bool) -> None:
    rng = np.random.default_rng(seed)
    solve = convex_game(rng, 2, [1, 1], 2, 3.5, 1.0)
    values = convex_values(rng, 2, [1, 1], belief=belief)
    names = list(values)
    assert "follower[1].W" in names and ("belief[0].c" in names) == belief
    check_fd(solve, values, names)


def nonlinear_solve(values: dict[str, Any]) -> Any:
    """A pendulum-like NonlinearGame with parameters of its dynamics and of both players."""
    def dynamics(x: Any, u_leader: Any, u_follower: Any, t: int, p: Any) -> Any:
        return ca.vertcat(x[0] + 0.2 * x[1],
                          x[1] + 0.2 * (-p["g"] * ca.sin(x[0]) + p["b"] * u_leader[0]
                                        + u_follower[0]))

    leader = so.PlayerModel(lambda x, uL, uF, t, p: ca.sumsqr(x - p["goal"]) + ca.sumsqr(uL),
                            lambda x, p: 2 * ca.sumsqr(x - p["goal"]),
                            parameters={"goal": values["leader.goal"]})
    follower = so.PlayerModel(lambda x, uL, uF, t, p: p["w"] * x[0] ** 2 + ca.sumsqr(uF),
                              lambda x, p: p["w"] * x[0] ** 2,
                              parameters={"w": values["follower.w"]},
                              u_lower=[-0.3], u_upper=[0.3])
    game = so.NonlinearGame(dynamics, 2, 1, 1, leader, follower, horizon=4,
                            parameters={"g": values["dynamics.g"], "b": values["dynamics.b"]})
    return so.solve(game, values["x0"], **OPTIONS)


def test_nonlinear_open_loop_dynamics_parameters() -> None:
    values = {"x0": np.array([0.8, -0.3]), "dynamics.g": 2.0, "dynamics.b": 1.5,
              "leader.goal": np.array([0.2, 0.0]), "follower.w": 3.0}
    result = nonlinear_solve(values)
    # without a belief of its own the leader's model is the truth: "belief.w" moves it alone
    assert so.parameter_names(result) == list(values) + ["belief.w"]
    check_fd(nonlinear_solve, values, list(values))


# --------------------------------------------------------------------------
# Static bilevel problems
# --------------------------------------------------------------------------

def bilevel_solve(values: dict[str, Any]) -> Any:
    """Two-by-two bilevel problem: the follower's capacity and the leader's budget bind."""
    lead = {k.split(".")[1]: v for k, v in values.items() if k.startswith("leader.")}
    foll = {k.split(".")[1]: v for k, v in values.items() if k.startswith("follower.")}
    problem = so.Bilevel(
        2, 2,
        leader_objective=lambda x, y, p: ca.sumsqr(x - p["a"]) - ca.dot(p["v"], y),
        follower_objective=lambda x, y, p: ca.sumsqr(y - ca.mtimes(p["M"], x)) + p["c"] * y[0],
        leader_constraints=lambda x, y, p: [x[0] + x[1] - p["budget"]],
        follower_constraints=lambda x, y, p: [y[0] + y[1] - p["cap"]],
        follower_bounds=([0.0, 0.0], [np.inf, np.inf]),
        leader_parameters=lead, follower_parameters=foll)
    return so.solve(problem, tol=1e-9, starts=1,
                    schedule=OPTIONS["schedule"])


BILEVEL = {"leader.a": np.array([2.0, 1.5]), "leader.v": np.array([1.0, 0.5]),
           "leader.budget": 2.5, "follower.M": np.array([[1.0, 0.3], [-0.2, 0.8]]),
           "follower.c": 0.2, "follower.cap": 1.5}


def test_bilevel_active_constraints() -> None:
    result = bilevel_solve(BILEVEL)
    assert result.status is so.Status.OPTIMAL
    # both the leader's budget and the follower's capacity hold with equality
    assert abs(result.x.sum() - 2.5) < 1e-8 and abs(result.y.sum() - 1.5) < 1e-8
    assert so.parameter_names(result) == list(BILEVEL)
    d = so.sensitivity(result, "follower.M")
    assert set(d) == {"x", "y", "leader_cost", "follower_cost"}
    assert d["x"].shape == (2, 2, 2) and d["leader_cost"].shape == (2, 2)
    check_fd(bilevel_solve, BILEVEL, list(BILEVEL), ("x", "y", "leader_cost", "follower_cost"))


def test_refusal_at_a_weakly_active_constraint() -> None:
    # the leader puts the follower's unconstrained optimum y = x exactly on its bound y <= 1:
    # bound active with a zero multiplier, the response has a kink there
    problem = so.Bilevel(
        1, 1, lambda x, y: (x[0] - 1) ** 2 + (y[0] - 1) ** 2,
        lambda x, y, p: (y[0] - x[0]) ** 2,
        follower_constraints=lambda x, y, p: [y[0] - p["cap"]],
        follower_parameters={"cap": 1.0})
    # at the kink the relaxed MPCC's anticipated y is 2.8e-7 from the TRUE response y = 1
    # (graded as follower_response_error at the default tol 1e-7): tol 1e-6 here
    result = so.solve(problem, tol=1e-6)
    assert result.status is so.Status.OPTIMAL
    with pytest.raises(so.GameError, match="follower's inequality row 0 .* is weakly active"):
        so.sensitivity(result, "follower.cap")
    # indeed no derivative: the one-sided difference quotients of y differ (0 above, 1 below)
    h = 1e-4
    ys = [so.solve(problem.__class__(**{**vars_of(problem), "follower_parameters":
                                        {"cap": 1.0 + s}})).y[0] for s in (h, 0.0, -h)]
    right, left = (ys[0] - ys[1]) / h, (ys[1] - ys[2]) / h
    assert abs(right) < 0.1 and abs(left - 1.0) < 0.1, (left, right)


def vars_of(problem: so.Bilevel) -> dict[str, Any]:
    """The constructor arguments of a Bilevel problem."""
    import dataclasses

    return {f.name: getattr(problem, f.name) for f in dataclasses.fields(problem) if f.init}


# --------------------------------------------------------------------------
# parameters=: the arguments of the functions, and the errors
# --------------------------------------------------------------------------

def test_parameters_reach_the_functions_by_their_signatures() -> None:
    seen = []

    def stage(x: Any, uL: Any, uF: Any, t: int, p: Any) -> Any:
        seen.append(float(p["w"]))
        return p["w"] * ca.sumsqr(x) + ca.sumsqr(uF)

    model = so.PlayerModel(stage, lambda x: 0, parameters={"w": 2.0})
    assert model.stage_value(np.ones(1), np.zeros(1), np.ones(1), 0) == 3.0
    assert model.with_parameters(w=5.0).stage_value(np.ones(1), np.zeros(1), np.ones(1), 0) \
        == 6.0
    assert seen == [2.0, 5.0]
    # a default argument (bound in a loop) is not the parameter dict
    plain = so.PlayerModel(lambda x, uL, uF, t, k=3: k * ca.sumsqr(x))
    assert plain.stage_value(np.ones(1), np.zeros(1), np.zeros(1), 0) == 3.0


@pytest.mark.parametrize("kwargs, match", [
    ({"stage_cost": lambda x, uL, uF: x}, "takes 3 positional arguments, expected 4"),
    ({"stage_cost": lambda x, uL, uF, t, p: x}, "no parameters= were given"),
    ({"stage_cost": lambda x, uL, uF, t: x, "parameters": {"w": 1.0}},
     "no function of the model takes them"),
    ({"stage_cost": lambda x, uL, uF, t, p: x, "parameters": {"a.b": 1.0}}, "without '.'"),
    ({"stage_cost": lambda x, uL, uF, t, p: x, "parameters": {"w": np.ones((2, 2, 2))}},
     "at most 2"),
])
def test_parameter_errors(kwargs: dict[str, Any], match: str) -> None:
    with pytest.raises(so.GameError, match=match):
        so.PlayerModel(**kwargs)


def test_parametric_models_pickle() -> None:
    # the process executors pickle games: a model keeps its functions and its values
    import pickle

    model = so.PlayerModel(stage_follower, terminal_follower,
                           parameters={"W": np.eye(2), "r": 1.0, "c": [0.1]})
    back = pickle.loads(pickle.dumps(model))
    x, u = np.array([1.0, 2.0]), np.array([0.5])
    assert back.stage_value(x, np.zeros(1), u, 0) == model.stage_value(x, np.zeros(1), u, 0)
    with pytest.raises(so.GameError, match="read-only"):
        model.parameters["r"] = 2.0


def test_remaining_keeps_the_binding() -> None:
    game = so.NonlinearGame(lambda x, uL, uF, t, p: p["a"] * x + uL + uF, 1, 1, 1,
                            so.PlayerModel(lambda x, uL, uF, t: ca.sumsqr(x) + ca.sumsqr(uL)),
                            so.PlayerModel(lambda x, uL, uF, t: ca.sumsqr(uF)), horizon=3,
                            parameters={"a": 1.1})
    # the backends cache their problems by the dynamics object
    assert game.remaining(1).dynamics is game.dynamics
    assert float(game.with_parameters(a=2.0).step(np.ones(1), np.zeros(1), np.zeros(1), 0)[0]) \
        == 2.0


def test_unknown_names_and_unsupported_results() -> None:
    result = bilevel_solve(BILEVEL)
    with pytest.raises(so.GameError, match="did you mean 'follower.cap'"):
        so.sensitivity(result, "follower.cup")
    # an LQGame solved by casadi is differentiated by its LQ conditions, as by lq
    lq = so.LQGame(1.2, 1.0, 0.5, so.QuadraticCost(1, 1), so.QuadraticCost(2, 1), horizon=2)
    by_casadi = so.sensitivity(so.solve(lq, 1.0, backend="casadi"), "follower.R")
    by_lq = so.sensitivity(so.solve(lq, 1.0, backend="lq"), "follower.R")
    np.testing.assert_allclose(by_casadi["u_leader"], by_lq["u_leader"], rtol=1e-6, atol=1e-9)
