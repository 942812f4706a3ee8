"""Derivatives of solved plays against central differences of ``solve`` (the tests' second path).

``check_fd`` re-solves the game at each parameter entry moved by +-h and
compares :func:`stackopt.sensitivity` with the central difference of every
output; it shares no numerics with the differentiators.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

import stackopt as so

#: Agreement with the central differences: |fd - d| <= RTOL * max(1, |d|) per output
#: (infinity norms over the output's entries).
RTOL = 1e-6


def moved(values: dict[str, Any], name: str, i: int, h: float) -> dict[str, Any]:
    """``values`` with entry i (C order) of parameter ``name`` moved by h."""
    out = {key: np.array(value, dtype=float) for key, value in values.items()}
    flat = out[name].reshape(-1)
    flat[i] += h
    return out


def as_list(value: Any) -> list[np.ndarray]:
    """An output as a list of arrays (one per follower for the k-follower outputs)."""
    return [np.asarray(v, dtype=float) for v in value] if isinstance(value, list) \
        else [np.asarray(value, dtype=float)]


def convex_values(rng: np.random.Generator, n: int, ms: list[int], belief: bool
                  ) -> dict[str, Any]:
    """Random parameter values of the tests' parametric convex games (k = len(ms) followers).

    The leader's goal, control weight and terminal weight, each follower's (and,
    with ``belief``, each belief's) state weight W (positive definite), control
    weight r and offset c.
    """
    values: dict[str, Any] = {"x0": rng.standard_normal(n), "leader.goal": rng.standard_normal(n),
                              "leader.r": 0.5 + rng.random(), "leader.qT": 1.0 + rng.random()}
    k = len(ms)
    roles = ["follower"] if k == 1 else [f"follower[{j}]" for j in range(k)]
    kinds = roles + ([r.replace("follower", "belief") for r in roles] if belief else [])
    for who in kinds:
        j = kinds.index(who) % k
        M = rng.standard_normal((n, n))
        values[f"{who}.W"] = M @ M.T / n + np.eye(n)
        values[f"{who}.r"] = 0.5 + rng.random()
        values[f"{who}.c"] = rng.standard_normal(ms[j])
    return values


def stage_leader(x: Any, u_leader: Any, u_follower: Any, t: int, p: Any) -> Any:
    """The tests' smooth non-quadratic leader: a goal tracked with a log-cosh term."""
    import casadi as ca

    e = x - p["goal"]
    return ca.sumsqr(e) + 0.3 * ca.sum1(ca.log(ca.cosh(e))) + p["r"] * ca.sumsqr(u_leader) \
        + 0.1 * ca.sumsqr(u_follower)


def terminal_leader(x: Any, p: Any) -> Any:
    """The tests' leader's terminal cost, its goal weighted by ``qT``."""
    import casadi as ca

    return p["qT"] * ca.sumsqr(x - p["goal"])


def pendulum_values(belief: bool = False) -> dict[str, Any]:
    """The parameters of :func:`pendulum_solve` at the tests' point (``"belief.w"`` too)."""
    values = {"x0": np.array([0.8, -0.3, 0.2]), "dynamics.g": 2.0, "dynamics.b": 1.5,
              "leader.goal": np.array([0.2, 0.0]), "follower.w": 3.0}
    if belief:
        values["belief.w"] = 1.0
    return values


def pendulum_solve(values: dict[str, Any], options: dict[str, Any],
                   leader_bounds: dict[str, Any] | None = None,
                   follower_constraints: dict[str, Any] | None = None) -> Any:
    """``solve`` of a damped pendulum on a cart (n = 3), a NonlinearGame with parameters.

    Of its dynamics (``"dynamics.g"``, ``"dynamics.b"``), the leader's goal
    and the follower's weight ``"follower.w"`` (and ``"belief.w"``, a belief);
    ``leader_bounds`` and ``follower_constraints``: the players' constraint
    arguments of :class:`~stackopt.PlayerModel`.
    """
    import casadi as ca

    def dynamics(x: Any, u_leader: Any, u_follower: Any, t: int, p: Any) -> Any:
        return ca.vertcat(x[0] + 0.2 * x[1],
                          x[1] + 0.2 * (-p["g"] * ca.sin(x[0]) - 0.3 * x[1]
                                        + p["b"] * u_leader[0] + ca.cos(x[0]) * x[2]),
                          0.9 * x[2] + 0.5 * u_follower[0])

    leader = so.PlayerModel(lambda x, uL, uF, t, p: ca.sumsqr(x[:2] - p["goal"]) + ca.sumsqr(uL),
                            lambda x, p: 2 * ca.sumsqr(x[:2] - p["goal"]),
                            parameters={"goal": values["leader.goal"]}, **(leader_bounds or {}))

    def follower(w: Any) -> so.PlayerModel:
        return so.PlayerModel(lambda x, uL, uF, t, p: p["w"] * (1 - ca.cos(x[0]))
                              + 0.5 * x[2] ** 2 + ca.sumsqr(uF),
                              lambda x, p: p["w"] * x[0] ** 2, parameters={"w": w},
                              **(follower_constraints or {}))

    game = so.NonlinearGame(dynamics, 3, 1, 1, leader, follower(values["follower.w"]),
                            horizon=6,
                            parameters={"g": values["dynamics.g"], "b": values["dynamics.b"]})
    belief = None if "belief.w" not in values else follower(values["belief.w"])
    return so.solve(game, values["x0"], belief=belief, **options)


def solve_convex(A: Any, B_leader: Any, B_followers: list[Any], leader: Any, truths: list[Any],
                 beliefs: list[Any], T: int, x0: Any, options: dict[str, Any]) -> Any:
    """``solve`` of the ConvexGame of k followers (one: the two-player game), with beliefs.

    ``beliefs``: one per follower, None for the truth (all None: no belief).
    """
    if len(truths) == 1:
        game = so.ConvexGame(A, B_leader, B_followers[0], leader, truths[0], horizon=T)
        return so.solve(game, x0, belief=beliefs[0], **options)
    game = so.ConvexGame(A, B_leader, B_followers, leader, truths, horizon=T)
    return so.solve(game, x0, belief=None if all(b is None for b in beliefs) else beliefs,
                    **options)


def central(solve: Callable[[dict[str, Any]], Any], values: dict[str, Any], key_: str, i: int,
            h: float, outputs: tuple[str, ...]) -> dict[str, list[np.ndarray]]:
    """The central differences of every output along entry i of ``values[key_]``, step h."""
    plus, minus = solve(moved(values, key_, i, h)), solve(moved(values, key_, i, -h))
    assert plus.status is so.Status.OPTIMAL and minus.status is so.Status.OPTIMAL
    return {key: [(a - b) / (2 * h) for a, b in zip(as_list(getattr(plus, key)),
                                                   as_list(getattr(minus, key)))]
            for key in outputs}


def check_fd(solve: Callable[[dict[str, Any]], Any], values: dict[str, Any], wrt: list[str],
             outputs: tuple[str, ...], names: dict[str, str] | None = None,
             step: float = 1e-5, richardson: bool = False, result: Any = None) -> float:
    """The worst relative gap of ``sensitivity`` to central differences; asserts :data:`RTOL`.

    ``solve(values)`` solves the game built from ``values`` (parameter name ->
    value); ``names`` maps a key of ``values`` to its parameter name where they
    differ (e.g. a belief's displacement).  The step is ``step (1 + |value|)``;
    with ``richardson`` the differences at h and h/2 are extrapolated,
    :math:`(4 D(h/2) - D(h)) / 3` (error :math:`O(h^4)`: a larger step for a
    solve whose answer carries rounding noise).  ``result``: the result to
    differentiate, when it is not ``solve(values)`` (a ``solve`` that
    extrapolates several results).
    """
    names = names or {}
    result = solve(values) if result is None else result
    assert result.status is so.Status.OPTIMAL, result.status
    d = so.sensitivity(result, [names.get(w, w) for w in wrt])
    worst = 0.0
    for key_ in wrt:
        name = names.get(key_, key_)
        value = np.asarray(values[key_], dtype=float)
        for i in range(max(value.size, 1)):
            h = step * (1.0 + abs(float(value.reshape(-1)[i])))
            diffs = central(solve, values, key_, i, h, outputs)
            if richardson:
                half = central(solve, values, key_, i, h / 2, outputs)
                diffs = {key: [(4 * b - a) / 3 for a, b in zip(diffs[key], half[key])]
                         for key in outputs}
            for key in outputs:
                for fd, mine in zip(diffs[key], as_list(d[name][key])):
                    got = mine.reshape(fd.shape + (-1,))[..., i] if value.ndim else mine
                    gap = float(np.max(np.abs(fd - got), initial=0.0))
                    size = max(1.0, float(np.max(np.abs(got), initial=0.0)))
                    worst = max(worst, gap / size)
                    assert gap <= RTOL * size, (name, i, key, gap, size)
    return worst
