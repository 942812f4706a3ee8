"""stackopt.sensitivity of constrained ilq feedback equilibria, against central differences.

The results differentiated are feedback equilibria of backend ``ilq`` with
constraints: input bounds of the leader and the followers and an affine
state-input constraint of each follower, strictly active at some stages
and inactive at others (asserted), on random ConvexGames (spectral radius
up to 3.5, one and two followers, with and without a belief) and a
pendulum-like NonlinearGame.  :mod:`stackopt.sensitivity.ilq` differentiates
the limit of the iteration's penalty (each strictly active row an exact
equality of its player's stage problem); ``solve`` returns the fixed point
of the augmented Lagrangian at its final penalty, whose gains are
:math:`O(1/\\rho)` from that limit.  So the second code path is ``solve`` at a
much larger penalty than its default (the backend's ``penalty`` option: the
cap raised from 1e8 to 1e12, ``TIGHT``; ``STARTING`` also starts it higher
where the TRUE followers' response would stop at a small one): central
differences of it with each
parameter entry moved by ``h = 1e-5 (1 + |value|)`` at ``tol=1e-12``, and with
a belief (where the large penalty's rounding noise in the gains, about 1e-9,
would dominate such a step) Richardson-extrapolated differences at a step of
1e-3 to 6e-3.  A curved (convex) row's derivatives are farther from the
limit at a finite penalty: there the second path is Richardson in the
penalty, solves at two final penalties extrapolated to :math:`1/\rho = 0`.
Also the refusal at a weakly active row (a bound the unconstrained
equilibrium already sits on), and the ``penalty`` option itself: its
validation, the default schedule's results unchanged by it, and the
refusal of a result at the default schedule naming the option.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from types import SimpleNamespace
from typing import Any

import central_differences
import numpy as np
import pytest
from central_differences import RTOL, convex_values, solve_convex, stage_leader, terminal_leader
from strategies import random_game

import stackopt as so
from stackopt.backends import get_backend
from stackopt.backends.ilq.derivatives import PENALTY, SENSITIVITY_PENALTY

ca = pytest.importorskip("casadi")
pytestmark = pytest.mark.casadi

OPTIONS = {"info": "feedback", "backend": "ilq", "tol": 1e-12}
OUTPUTS = ("x", "u_leader", "u_follower", "leader_cost", "follower_cost", "K_leader",
           "K_follower")
#: The augmented Lagrangian's penalty of the second code path: initial, growth, cap.
TIGHT = {**OPTIONS, "penalty": (10.0, 10.0, 1e12)}
#: The same, started higher (the TRUE followers' response with a belief).
STARTING = {**OPTIONS, "penalty": (1e5, 10.0, 1e12)}


def held_rows(result: Any) -> dict[Any, np.ndarray]:
    """The rows the differentiator holds as equalities, per block and player (rows, T)."""
    from stackopt.sensitivity.ilq import FixedPoints

    points = FixedPoints(result, ["x0"])
    return {(which, key): mask >= 0 for which in (0, 1)
            for key, mask in points.layout.multipliers[which].items()}


# --------------------------------------------------------------------------
# Random convex games
# --------------------------------------------------------------------------

def stage_follower(x: Any, u_leader: Any, u_follower: Any, t: int, p: Any) -> Any:
    return ca.bilin(p["W"], x, x) + p["r"] * ca.sumsqr(u_follower) \
        + ca.dot(p["c"], u_follower) + 0.2 * ca.sum1(ca.exp(0.5 * u_follower))


def terminal_follower(x: Any, p: Any) -> Any:
    return ca.bilin(p["W"], x, x)


def params(values: dict[str, Any], who: str) -> dict[str, Any]:
    return {key.split(".", 1)[1]: v for key, v in values.items()
            if key.split(".", 1)[0] == who}


def convex_game(rng: np.random.Generator, n: int, ms: list[int], T: int, radius: float,
                options: dict[str, Any]) -> Callable[[dict[str, Any]], Any]:
    """A solve (with ``options``) of a random constrained game from its parameter values.

    The leader's input within [-1, 1]; each follower's within [-0.6, 0.6] and
    :math:`\\sum u_j + 0.3\\,c^\\top x \\le 0.4` (an affine state-input row).
    Keys ``"belief[...]"`` give the leader a belief (with the truth's constraints).
    """
    A = rng.standard_normal((n, n))
    A *= radius / np.max(np.abs(np.linalg.eigvals(A)))
    BL = rng.standard_normal((n, 1))
    BF = [rng.standard_normal((n, m)) for m in ms]
    Cx = 0.3 * rng.standard_normal((1, n))
    roles = ["follower"] if len(ms) == 1 else [f"follower[{j}]" for j in range(len(ms))]

    def follower(p: dict[str, Any], m: int) -> so.PlayerModel:
        row = so.LinearConstraint(C_u=np.ones((1, m)), d=[0.4], C_x=Cx)
        return so.PlayerModel(stage_follower, terminal_follower, parameters=p,
                              u_lower=[-0.6] * m, u_upper=[0.6] * m, linear_constraints=[row])

    def solve(values: dict[str, Any]) -> Any:
        leader = so.PlayerModel(stage_leader, terminal_leader,
                                parameters=params(values, "leader"), u_lower=[-1.0],
                                u_upper=[1.0])
        truths = [follower(params(values, who), m) for who, m in zip(roles, ms)]
        beliefs = [follower(params(values, who.replace("follower", "belief")), m)
                   if f"{who.replace('follower', 'belief')}.W" in values else None
                   for who, m in zip(roles, ms)]
        return solve_convex(A, BL, BF, leader, truths, beliefs, T, values["x0"], options)

    return solve


def check_fd(solve: Callable[[dict[str, Any]], Any], values: dict[str, Any],
             wrt: list[str], richardson: float | None = None) -> float:
    """:func:`central_differences.check_fd` on the feedback outputs.

    ``richardson``: the step h of differences extrapolated from h and h/2 (a
    large penalty leaves rounding noise of about 1e-9 in the gains of
    ``solve``, which steps of 1e-5 would amplify past the tolerance).
    """
    if richardson is not None:
        return central_differences.check_fd(solve, values, wrt, OUTPUTS, step=richardson,
                                            richardson=True)
    return central_differences.check_fd(solve, values, wrt, OUTPUTS)


def assert_strictly_active_somewhere(result: Any) -> None:
    """Each constrained follower holds a bound row and its affine row at some stage, not all."""
    held = held_rows(result)
    followers = [mask for (which, key), mask in held.items() if which == 1]
    assert any(mask[:2].any() and not mask[:2].all() for mask in followers)  # a bound
    assert any(mask[2].any() for mask in followers)  # the affine state-input row


@pytest.mark.parametrize("seed, ms, radius, T", [(1, [1], 3.5, 3), (0, [1], 2.0, 4),
                                                 (2, [1, 1], 3.5, 3)])
def test_constrained_convex_feedback(seed: int, ms: list[int], radius: float, T: int) -> None:
    rng = np.random.default_rng(seed)
    solve = convex_game(rng, 2, ms, T, radius, TIGHT)
    values = convex_values(rng, 2, ms, belief=False)
    result = solve(values)
    assert result.status is so.Status.OPTIMAL
    assert_strictly_active_somewhere(result)
    wrt = list(values) if len(ms) == 1 else ["x0", "leader.goal", "follower[0].r",
                                             "follower[1].c"]
    assert check_fd(solve, values, wrt) <= RTOL


def test_constrained_convex_feedback_with_a_belief() -> None:
    rng = np.random.default_rng(15)
    solve = convex_game(rng, 2, [1], 4, 2.0, STARTING)
    values = convex_values(rng, 2, [1], belief=True)
    result = solve(values)
    assert result.status is so.Status.OPTIMAL
    anticipated = result.stats.extra["anticipated"]["x"]
    assert np.max(np.abs(anticipated - result.x)) > 1e-2
    assert_strictly_active_somewhere(result)
    assert check_fd(solve, values, list(values), richardson=6e-3) <= RTOL


def test_constrained_convex_feedback_two_followers_with_beliefs() -> None:
    rng = np.random.default_rng(13)
    solve = convex_game(rng, 2, [1, 1], 3, 3.5, STARTING)
    values = convex_values(rng, 2, [1, 1], belief=True)
    result = solve(values)
    assert result.status is so.Status.OPTIMAL
    anticipated = result.stats.extra["anticipated"]["x"]
    assert np.max(np.abs(anticipated - result.x)) > 1e-2
    assert_strictly_active_somewhere(result)
    wrt = ["x0", "leader.goal", "follower[0].r", "follower[1].c", "belief[1].r", "belief[0].W"]
    assert check_fd(solve, values, wrt, richardson=4e-3) <= RTOL


# --------------------------------------------------------------------------
# A nonlinear game
# --------------------------------------------------------------------------

def nonlinear_solve(values: dict[str, Any]) -> Any:
    r"""The pendulum of :func:`central_differences.pendulum_solve` with constraints.

    Solved with ``STARTING`` given a belief, ``TIGHT`` without.

    The leader's input within [-0.5, 0.5] (without a belief: with one the
    leader's gains at a finite penalty would move its realized controls off a
    held bound), the follower's within [-0.1, 0.1] and :math:`u^F + x_2/2
    \le 0.002` (an affine state-input row).
    """
    bound = 10.0 if "belief.w" in values else 0.5
    row = so.LinearConstraint(C_u=[[1.0]], d=[0.002], C_x=[[0.0, 0.0, 0.5]])
    return central_differences.pendulum_solve(
        values, STARTING if "belief.w" in values else TIGHT,
        {"u_lower": [-bound], "u_upper": [bound]},
        {"u_lower": [-0.1], "u_upper": [0.1], "linear_constraints": [row]})


@pytest.mark.parametrize("belief", [False, True])
def test_constrained_nonlinear_feedback(belief: bool) -> None:
    values = central_differences.pendulum_values(belief)
    result = nonlinear_solve(values)
    assert result.status is so.Status.OPTIMAL
    assert_strictly_active_somewhere(result)
    if not belief:  # the leader's bound held at some stages
        leader = held_rows(result)[(0, "leader")]
        assert leader.any() and not leader.all()
    assert check_fd(nonlinear_solve, values, list(values),
                    richardson=1e-3 if belief else None) <= RTOL


# --------------------------------------------------------------------------
# Refusals at a weakly active row
# --------------------------------------------------------------------------

def weak_game(leader_bound: bool) -> tuple[Any, Any]:
    """A game whose bound is the peak of the unconstrained equilibrium's controls.

    ``leader_bound``: the leader's upper bound at its peak (held, its multiplier
    vanishes); else the follower's at its peak (the leader then places the
    follower at the switch of its response: a kink).
    """
    rng = np.random.default_rng(5)
    n, T = 2, 4
    A = rng.standard_normal((n, n))
    A *= 2.0 / np.max(np.abs(np.linalg.eigvals(A)))
    BL, BF = rng.standard_normal((n, 1)), rng.standard_normal((n, 1))
    values = convex_values(rng, n, [1], belief=False)

    def models(**bounds: Any) -> tuple[so.PlayerModel, so.PlayerModel]:
        lead = bounds.pop("leader", {})
        return (so.PlayerModel(stage_leader, terminal_leader,
                               parameters=params(values, "leader"), **lead),
                so.PlayerModel(stage_follower, terminal_follower,
                               parameters=params(values, "follower"), **bounds))

    free = so.solve(so.ConvexGame(A, BL, BF, *models(), horizon=T), values["x0"], **OPTIONS)
    assert free.status is so.Status.OPTIMAL
    if leader_bound:
        bound = models(leader={"u_upper": [float(np.max(free.u_leader))]})
    else:
        bound = models(u_upper=[float(np.max(free.u_follower))])
    return so.ConvexGame(A, BL, BF, *bound, horizon=T), values["x0"]


def test_refusal_at_a_weakly_active_leader_bound() -> None:
    game, x0 = weak_game(leader_bound=True)
    result = so.solve(game, x0, **OPTIONS)
    assert result.status is so.Status.OPTIMAL
    with pytest.raises(so.GameError, match=r"leader's u_upper\[0\] at t = 0 \(the anticipated "
                                           r"play\) is weakly active"):
        so.sensitivity(result, ["x0"])


def test_refusal_at_a_follower_bound_on_the_switch_of_its_response() -> None:
    game, x0 = weak_game(leader_bound=False)
    result = so.solve(game, x0, **OPTIONS)
    assert result.status is so.Status.OPTIMAL
    # the follower sits on its bound with a vanishing multiplier in the result
    g = np.asarray(result.u_follower).ravel() - game.follower.upper(1)[0]
    t = int(np.argmax(g))
    assert abs(g[t]) < 1e-6
    assert result.stats.extra["multipliers"]["follower"].lam[0, t] < 1e-4
    with pytest.raises(so.GameError, match=rf"follower's u_upper\[0\] at t = {t} \(the "
                                           "anticipated play\\) is at its bound, but held there "
                                           "its multiplier is negative"):
        so.sensitivity(result, ["x0"])


# --------------------------------------------------------------------------
# A convex (curved) stage constraint: Richardson in the penalty
# --------------------------------------------------------------------------

#: Two penalty schedules ending at 1e8 and at 1e9 (asserted), for the extrapolation.
SCHEDULES = (((10.0, 10.0, 1e8), 1e8), ((1e5, 10.0, 1e12), 1e9))


def curved_solve(values: dict[str, Any], penalty: tuple[float, float, float]) -> Any:
    """The pendulum with the follower's row :math:`u_F^2 + x_2^2/4 \\le 0.012` (curved)."""
    return central_differences.pendulum_solve(
        values, {**OPTIONS, "penalty": penalty}, None,
        {"inequalities": lambda x, u, t: u[0] ** 2 + 0.25 * x[2] ** 2 - 0.012})


def extrapolated(values: dict[str, Any]) -> Any:
    r"""``curved_solve`` extrapolated in the penalty: :math:`(10\,o(10^9) - o(10^8)) / 9`.

    The gains of the iteration's fixed point, and their derivatives, are
    :math:`O(1/\rho)` from the penalty's limit (the gap of the central
    differences falls tenfold per decade of :math:`\rho` on this game: 1.5e-3,
    1.5e-4, 1.4e-5 at 1e7, 1e8, 1e9), so one Richardson step in
    :math:`1/\rho` removes the first order.
    """
    outs = []
    for schedule, final in SCHEDULES:
        result = curved_solve(values, schedule)
        assert result.status is so.Status.OPTIMAL
        assert result.stats.extra["multipliers"]["follower"].rho == final
        outs.append(result)
    coarse, fine = outs
    return SimpleNamespace(status=fine.status, **{
        key: (10 * np.asarray(getattr(fine, key)) - np.asarray(getattr(coarse, key))) / 9
        for key in OUTPUTS})


def test_constrained_nonlinear_feedback_with_a_curved_row() -> None:
    values = central_differences.pendulum_values()
    result = curved_solve(values, SCHEDULES[1][0])
    assert result.status is so.Status.OPTIMAL
    held = held_rows(result)[(1, ("follower", 0))]
    assert held.any() and not held.all()
    worst = central_differences.check_fd(extrapolated, values, list(values),
                                         OUTPUTS, result=result)
    assert worst <= RTOL


# --------------------------------------------------------------------------
# The penalty option
# --------------------------------------------------------------------------

def bounded_game(seed: int, belief: bool = False) -> tuple[Any, Any, Any]:
    """A random LQ game (n = 2, T = 8, radius 1.5) with bounds on both players' inputs.

    Returns the game, x0 and the belief (the random belief's cost with the
    follower's bound; None without ``belief``).
    """
    lq, cost, x0 = random_game(seed, 2, 1, 1, 8, 1.5)
    game = so.ConvexGame.from_lq(lq, follower={"u_upper": [0.6]}, leader={"u_lower": [-0.8]})
    model = so.PlayerModel.from_quadratic(cost, "follower", u_upper=[0.6]) if belief else None
    return game, x0, model


@pytest.mark.parametrize("penalty, fault", [
    ("large", "three numbers"), ((10.0, 10.0), "three finite numbers"),
    ((10.0, 10.0, np.inf), "three finite numbers"), ((0.0, 10.0, 1e8), "0 < initial"),
    ((1e9, 10.0, 1e8), "initial <= largest"), ((10.0, 1.0, 1e8), "growth > 1")])
def test_the_penalty_option_is_validated(penalty: Any, fault: str) -> None:
    game, x0, _ = bounded_game(1)
    with pytest.raises(so.GameError, match=rf"penalty \(the augmented Lagrangian's schedule.*"
                                           rf"{re.escape(fault)}"):
        so.solve(game, x0, info="feedback", backend="ilq", penalty=penalty)
    result = so.solve(game, x0, info="feedback", backend="ilq")
    with pytest.raises(so.GameError, match=re.escape(fault)):
        get_backend("ilq").response(game, x0, result, None, penalty=penalty)


def test_the_default_penalty_is_unchanged_by_the_option() -> None:
    game, x0, belief = bounded_game(1, belief=True)
    plain = so.solve(game, x0, info="feedback", backend="ilq", belief=belief)
    given = so.solve(game, x0, info="feedback", backend="ilq", belief=belief,
                     penalty=(10, 10, 100_000_000))
    assert plain.status is so.Status.OPTIMAL
    for key in OUTPUTS:
        assert np.array_equal(getattr(plain, key), getattr(given, key)), key
    assert plain.stats.iterations == given.stats.iterations
    assert given.stats.extra["multipliers"]["follower"].schedule == PENALTY


def test_the_penalty_option_reaches_the_response_and_warm_starts() -> None:
    game, x0, belief = bounded_game(1, belief=True)
    plain = so.solve(game, x0, info="feedback", backend="ilq", belief=belief)
    raised = so.solve(game, x0, info="feedback", backend="ilq", belief=belief,
                      penalty=SENSITIVITY_PENALTY)
    assert raised.status is so.Status.OPTIMAL
    for extra in (raised.stats.extra, raised.stats.extra["follower_response"]):
        assert extra["multipliers"]["follower"].rho >= SENSITIVITY_PENALTY[0]
    # a warm start from the default result keeps the new schedule, its penalty raised into it
    warm = so.solve(game, x0, info="feedback", backend="ilq", belief=belief,
                    penalty=SENSITIVITY_PENALTY, warm_start=plain)
    assert warm.status is so.Status.OPTIMAL
    assert warm.stats.extra["multipliers"]["follower"].rho >= SENSITIVITY_PENALTY[0]
    assert plain.stats.extra["multipliers"]["follower"].rho < SENSITIVITY_PENALTY[0]


def test_a_default_result_is_refused_naming_the_option_that_is_accepted() -> None:
    game, x0, _ = bounded_game(1)
    held = so.solve(game, x0, info="feedback", backend="ilq")
    assert held.status is so.Status.OPTIMAL
    assert np.any(np.asarray(held.u_follower) >= 0.6 - 1e-6)  # the follower's bound held
    with pytest.raises(so.GameError, match=r"final penalty rho = 1e\+05: solve with the ilq "
                                           r"option penalty=\(1e9, 10, 1e12\)"):
        so.sensitivity(held, ["x0"])

    def solve(values: dict[str, Any]) -> Any:
        return so.solve(game, values["x0"], info="feedback", backend="ilq", tol=1e-12,
                        penalty=SENSITIVITY_PENALTY)

    # the result at the default tol with the option, against central differences at tol=1e-12
    result = so.solve(game, x0, info="feedback", backend="ilq", penalty=SENSITIVITY_PENALTY)
    assert central_differences.check_fd(solve, {"x0": x0}, ["x0"], OUTPUTS,
                                        result=result) <= RTOL
