"""A ConvexGame's dynamics matrices as parameters: sensitivity and fit_follower.

``"A"``, ``"B_leader"``, ``"B_follower"`` (``"B_follower[j]"``) of a
:class:`stackopt.ConvexGame` with general (non-quadratic) players, under
open-loop information (the casadi differentiator: active control bounds) and
feedback (the ilq differentiator), one and two followers, with and without
beliefs, stable and unstable dynamics (spectral radius up to 3.5 on short
horizons), time-invariant and time-varying matrices (shape (T, n, n)).  The
expected derivatives are central differences of :func:`stackopt.solve`
(:mod:`central_differences`: each entry moved by ``h = 1e-5 (1 + |value|)``
and the game re-solved), a code path sharing no numerics with the implicit
function theorem.  ``fit_follower`` recovers a follower's input matrix from
its noiseless plays.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import central_differences
import numpy as np
import pytest
from central_differences import convex_values, solve_convex, stage_leader, terminal_leader

import stackopt as so

ca = pytest.importorskip("casadi")
pytestmark = pytest.mark.casadi

OL = {"info": "open_loop", "backend": "casadi", "tol": 1e-9,
      "schedule": (1e-1, 1e-2, 1e-4, 1e-6, 1e-8, 1e-10, 1e-12)}
FB = {"info": "feedback", "backend": "ilq", "tol": 1e-12}
OUTPUTS = {"open_loop": ("x", "u_leader", "u_follower", "leader_cost", "follower_cost"),
           "feedback": ("x", "u_leader", "u_follower", "leader_cost", "follower_cost",
                        "K_leader", "K_follower")}


def stage_follower(x: Any, u_leader: Any, u_follower: Any, t: int, p: Any) -> Any:
    return ca.bilin(p["W"], x, x) + p["r"] * ca.sumsqr(u_follower) \
        + ca.dot(p["c"], u_follower) + 0.2 * ca.sum1(ca.exp(0.5 * u_follower))


def terminal_follower(x: Any, p: Any) -> Any:
    return ca.bilin(p["W"], x, x) + 0.1 * ca.sum1(ca.log(ca.cosh(x)))


def of(values: dict[str, Any], who: str) -> dict[str, Any]:
    return {key.split(".", 1)[1]: v for key, v in values.items()
            if key.split(".", 1)[0] == who}


def matrices(rng: np.random.Generator, n: int, ms: list[int], T: int, radius: float,
             varying: bool) -> dict[str, Any]:
    """Random dynamics matrices by parameter name; ``varying``: A per stage (T, n, n)."""
    def scaled() -> np.ndarray:
        A = rng.standard_normal((n, n))
        return A * radius / np.max(np.abs(np.linalg.eigvals(A)))

    out: dict[str, Any] = {"A": np.stack([scaled() for _ in range(T)]) if varying else scaled(),
                           "B_leader": rng.standard_normal((n, 1))}
    for j, m in enumerate(ms):
        out["B_follower" if len(ms) == 1 else f"B_follower[{j}]"] = rng.standard_normal((n, m))
    return out


def solver(ms: list[int], T: int, options: dict[str, Any], bound: float | None
           ) -> Callable[[dict[str, Any]], Any]:
    """A solve of the game built from parameter values (dynamics matrices included)."""
    k = len(ms)
    roles = ["follower"] if k == 1 else [f"follower[{j}]" for j in range(k)]
    limits = {} if bound is None else {"u_lower": [-bound], "u_upper": [bound]}
    lead_limits = {} if bound is None else {"u_lower": [-2 * bound], "u_upper": [2 * bound]}

    def follower(values: dict[str, Any], who: str) -> so.PlayerModel:
        return so.PlayerModel(stage_follower, terminal_follower, parameters=of(values, who),
                              **limits)

    def solve(values: dict[str, Any]) -> Any:
        leader = so.PlayerModel(stage_leader, terminal_leader, parameters=of(values, "leader"),
                                **lead_limits)
        truths = [follower(values, who) for who in roles]
        beliefs = [follower(values, who.replace("follower", "belief"))
                   if f"{who.replace('follower', 'belief')}.W" in values else None
                   for who in roles]
        BF = [values["B_follower"]] if k == 1 else [values[f"B_follower[{j}]"]
                                                     for j in range(k)]
        return solve_convex(values["A"], values["B_leader"], BF, leader, truths, beliefs, T,
                            values["x0"], options)

    return solve


def case(seed: int, ms: list[int], T: int, radius: float, belief: bool, info: str,
         varying: bool = False) -> tuple[Callable[[dict[str, Any]], Any], dict[str, Any]]:
    rng = np.random.default_rng(seed)
    values = {**matrices(rng, 2, ms, T, radius, varying),
              **convex_values(rng, 2, ms, belief=belief)}
    # open loop with active control bounds; the ilq differentiator takes no constraints
    bound = 1.0 if info == "open_loop" else None
    return solver(ms, T, OL if info == "open_loop" else FB, bound), values


@pytest.mark.parametrize("info", ["open_loop", "feedback"])
@pytest.mark.parametrize("seed, radius, T", [(3, 0.8, 4), (1, 3.5, 3)])
def test_one_follower_matrices_and_weights(info: str, seed: int, radius: float,
                                           T: int) -> None:
    solve, values = case(seed, [1], T, radius, False, info)
    result = solve(values)
    names = so.parameter_names(result)
    assert names[:4] == ["x0", "A", "B_leader", "B_follower"]
    d = so.sensitivity(result, "A")
    assert d["x"].shape == (T + 1, 2, 2, 2) and d["leader_cost"].shape == (2, 2)
    wrt = ["A", "B_leader", "B_follower", "follower.W", "leader.goal"]
    central_differences.check_fd(solve, values, wrt, OUTPUTS[info])
    if info == "open_loop":  # the derivatives cross active bounds
        us = [np.asarray(result.u_follower), np.asarray(result.u_leader) / 2]
        assert sum(np.count_nonzero(np.abs(np.abs(u) - 1.0) < 1e-7) for u in us) >= 1


@pytest.mark.parametrize("info", ["open_loop", "feedback"])
def test_with_a_belief(info: str) -> None:
    solve, values = case(11, [1], 3, 2.5, True, info)
    central_differences.check_fd(solve, values, ["A", "B_follower", "belief.W", "follower.r"],
                                 OUTPUTS[info])


@pytest.mark.parametrize("info", ["open_loop", "feedback"])
@pytest.mark.parametrize("seed, belief", [(22, False), (26, True)])
def test_two_followers(info: str, seed: int, belief: bool) -> None:
    solve, values = case(seed, [1, 1], 2 if info == "open_loop" else 3, 3.5, belief, info)
    result = solve(values)
    names = so.parameter_names(result)
    assert names[:5] == ["x0", "A", "B_leader", "B_follower[0]", "B_follower[1]"]
    d = so.sensitivity(result, ["B_follower[1]", "follower[0].r"])
    assert isinstance(d["B_follower[1]"]["u_follower"], list)
    assert d["B_follower[1]"]["u_follower"][0].shape == result.u_follower[0].shape + (2, 1)
    wrt = ["A", "B_leader", "B_follower[0]", "B_follower[1]", "follower[1].c"]
    wrt += ["belief[0].r"] if belief else []
    central_differences.check_fd(solve, values, wrt, OUTPUTS[info])


@pytest.mark.parametrize("info", ["open_loop", "feedback"])
def test_time_varying_matrix_keeps_its_shape(info: str) -> None:
    T = 3
    solve, values = case(5, [1], T, 2.0, False, info, varying=True)
    result = solve(values)
    d = so.sensitivity(result, ["A", "follower.r"])
    assert d["A"]["x"].shape == (T + 1, 2, T, 2, 2)
    assert d["A"]["u_leader"].shape == (T, 1, T, 2, 2)
    # the given x_0 moves with no matrix (later states do with every stage's: the plan
    # anticipates the whole horizon)
    assert np.all(d["A"]["x"][0] == 0.0) and np.any(d["A"]["x"][1, :, T - 1] != 0.0)
    central_differences.check_fd(solve, values, ["A", "B_follower"], OUTPUTS[info])


def test_a_misspelled_matrix_is_named() -> None:
    solve, values = case(3, [1], 3, 0.8, False, "open_loop")
    result = solve(values)
    with pytest.raises(so.GameError, match="'B_folower' is not a parameter of this game; "
                                           "did you mean 'B_follower'"):
        so.sensitivity(result, ["A", "B_folower"])


@pytest.mark.parametrize("info", ["open_loop", "feedback"])
def test_fit_follower_recovers_its_input_matrix(info: str) -> None:
    T = 5
    solve, values = case(3, [1], T, 0.9, False, info)
    truth = solve(values)
    starts = [values["x0"], np.array([0.5, -1.0])]
    plays = [solve({**values, "x0": x0}) for x0 in starts]
    assert truth.status is so.Status.OPTIMAL
    guess = {**values, "B_follower": values["B_follower"] + np.array([[0.2], [-0.15]])}
    game = solve(guess).problem.game
    options = {key: v for key, v in (OL if info == "open_loop" else FB).items()
               if key not in ("info", "backend")}
    fit = so.fit_follower(game, [(x0, p.x) for x0, p in zip(starts, plays)], "B_follower",
                          info, **options)
    assert fit.status is so.Status.OPTIMAL, fit.message
    np.testing.assert_allclose(fit.estimate["B_follower"], values["B_follower"], atol=1e-6)
    np.testing.assert_allclose(fit.game.B_follower, values["B_follower"], atol=1e-6)


def test_fit_a_time_varying_input_matrix_from_plays_of_remaining_games() -> None:
    # B_follower per stage, shape (T, 2, 1); one play observed from stage 2 on: its
    # derivatives along the stages it does not see are zero (fit_follower pads them)
    T = 4
    solve, values = case(3, [1], T, 0.9, False, "open_loop")
    rng = np.random.default_rng(8)
    values["B_follower"] = values["B_follower"] + 0.3 * rng.standard_normal((T, 2, 1))
    game = solve(values).problem.game
    options = {key: v for key, v in OL.items() if key not in ("info", "backend")}
    starts = [np.array([1.0, -0.5]), np.array([0.5, 1.0]), np.array([-1.0, 0.3])]
    observations: list[Any] = [(x0, so.solve(game, x0, **OL).x) for x0 in starts]
    late = so.solve(game.remaining(2), starts[0], **OL)
    assert late.status is so.Status.OPTIMAL
    observations.append({"x0": starts[0], "x": late.x, "start": 2})
    guess = solve({**values, "B_follower": values["B_follower"] + 0.1}).problem.game
    fit = so.fit_follower(guess, observations, "B_follower", **options)
    assert fit.status is so.Status.OPTIMAL, fit.message
    assert fit.estimate["B_follower"].shape == (T, 2, 1)
    np.testing.assert_allclose(fit.estimate["B_follower"], values["B_follower"], atol=1e-6)
