"""The solving layer's seam: the leader chooses by its belief, the followers are checked.

Two defects a user found, and their classes of input:

* a multistart kept the start with the lowest REALIZED cost (against the true
  follower the leader cannot know); now plans are ranked by the leader's
  anticipated cost, ``result.planned_leader_cost``.  Expected values: the
  one-stage game's anticipated cost is a quartic whose stationary points are
  the roots of a cubic, found here by ``numpy.roots``;
* followers not convex in their own control were graded optimal under some
  backends and game types; now :class:`stackopt.pipeline.follower_checks.FollowerChecks`
  refuses them with one message under every backend, information structure,
  game type and number of followers, and ``follower_optimality`` says how far a
  response is certified.
"""

from __future__ import annotations

import re
import warnings
from collections.abc import Callable
from typing import Any

import casadi as ca
import numpy as np
import pytest
from strategies import random_game

import stackopt as so
from stackopt import ConvexGame, NonlinearGame, PlayerModel

pytestmark = pytest.mark.casadi

# -- item 1: the leader chooses among its plans by what it believes --------------------------


def _one_stage(sign_true: float, kind: str) -> tuple[Any, PlayerModel]:
    """T = 1, A = B^L = B^F = 1, leader (u_L^2 - 1)^2 + u_F / 2.

    The TRUE follower is ``(u_F - sign_true u_L)^2``, the belief the other sign.
    """
    leader = PlayerModel(stage_cost=lambda x, uL, uF, t: (uL[0] ** 2 - 1) ** 2 + 0.5 * uF[0],
                         terminal_cost=lambda x: 0)
    true = PlayerModel(stage_cost=lambda x, uL, uF, t: (uF[0] - sign_true * uL[0]) ** 2,
                       terminal_cost=lambda x: 0)
    belief = PlayerModel(stage_cost=lambda x, uL, uF, t: (uF[0] + sign_true * uL[0]) ** 2,
                         terminal_cost=lambda x: 0)
    if kind == "convex":
        return ConvexGame([[1.0]], [[1.0]], [[1.0]], leader, true, 1), belief
    return NonlinearGame(lambda x, uL, uF, t: x + uL + uF, 1, 1, 1, leader, true, 1), belief


def _anticipated(s: float) -> tuple[Callable[[float], float], list[float]]:
    r"""The leader's anticipated cost and its local minimizers, by hand.

    The belief responds :math:`u_F = -s u_L`, so the leader expects
    :math:`a(u) = (u^2 - 1)^2 - s u / 2`, stationary where
    :math:`4u^3 - 4u - s/2 = 0` and minimal where :math:`a'' = 12u^2 - 4 > 0`.
    """
    def a(u: float) -> float:
        return (u ** 2 - 1) ** 2 - 0.5 * s * u

    roots = np.roots([4.0, 0.0, -4.0, -0.5 * s])
    minima = [float(r.real) for r in roots if abs(r.imag) < 1e-12 and 12 * r.real ** 2 > 4]
    return a, minima


@pytest.mark.parametrize("kind", ["convex", "nonlinear"])
@pytest.mark.parametrize("info", ["open_loop", "feedback"])
@pytest.mark.parametrize("sign", [1.0, -1.0])
@pytest.mark.parametrize("starts", [1, 3, 8])
def test_the_leader_keeps_the_plan_best_under_its_belief(kind: str, info: str, sign: float,
                                                          starts: int) -> None:
    game, belief = _one_stage(sign, kind)
    a, minima = _anticipated(sign)
    best = min(minima, key=a)
    other = max(minima, key=a)
    assert a(other) > a(best) + 0.5  # two local plans the belief ranks clearly
    res = so.solve(game, [0.0], info=info, belief=belief, starts=starts)
    assert res.status is so.Status.OPTIMAL
    uL = float(res.u_leader[0, 0])
    # the plan is a local minimizer of the anticipated cost, and reports that cost
    assert min(abs(uL - m) for m in minima) <= 1e-6
    assert res.planned_leader_cost == pytest.approx(a(uL), abs=1e-9)
    # realized against the TRUE follower, u_F = s u_L
    assert float(res.u_follower[0, 0]) == pytest.approx(sign * uL, abs=1e-6)
    assert res.leader_cost == pytest.approx((uL ** 2 - 1) ** 2 + 0.5 * sign * uL, abs=1e-9)
    if starts > 1:
        # the multistart keeps the plan best under the belief, whatever it costs realized
        assert uL == pytest.approx(best, abs=1e-6)
        report = res.stats.extra["starts"]
        assert report["tried"] == starts
        finite = [c for c in report["planned_leader_costs"] if np.isfinite(c)]
        assert res.planned_leader_cost == pytest.approx(min(finite), abs=1e-9)
        # the truth prefers the other plan: the realized cost there is lower
        assert (other ** 2 - 1) ** 2 + 0.5 * sign * other < res.leader_cost


def _twin_truths(seed: int) -> tuple[Any, Any, Any, np.ndarray]:
    """One LQ game under two different TRUE followers, and a belief that is neither."""
    game, belief, x0 = random_game(seed, 3, 1, 1, 6, 1.2 + seed % 3)
    rng = np.random.default_rng(100 + seed)
    other = so.QuadraticCost(np.diag(rng.uniform(0.5, 2.0, 3)), float(rng.uniform(0.5, 2.0)))
    return game, game.with_follower(other), belief, x0


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("backend,info,starts", [
    ("lq", "open_loop", 1), ("lq", "feedback", 1), ("qp", "open_loop", 1),
    ("casadi", "open_loop", 1), ("casadi", "open_loop", 4), ("ilq", "feedback", 3)])
def test_nothing_the_leader_chooses_depends_on_the_true_follower(
        seed: int, backend: str, info: str, starts: int) -> None:
    one, two, belief, x0 = _twin_truths(seed)
    if backend in ("casadi", "ilq"):
        one, two = ConvexGame.from_lq(one), ConvexGame.from_lq(two)
        belief = one.follower.with_quadratic(belief)
    options = {} if starts == 1 else {"starts": starts}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        a = so.solve(one, x0, info=info, backend=backend, belief=belief, **options)
        b = so.solve(two, x0, info=info, backend=backend, belief=belief, **options)
    assert a.status.ok and b.status.ok
    strategy = "K_leader" if info == "feedback" else "u_leader"
    np.testing.assert_allclose(getattr(a, strategy), getattr(b, strategy), rtol=1e-8,
                               atol=1e-10)
    assert a.planned_leader_cost == pytest.approx(b.planned_leader_cost, rel=1e-8)
    assert not np.allclose(a.u_follower, b.u_follower, rtol=1e-3)  # the truths do differ


@pytest.mark.parametrize("radius", [0.5, 1.5, 3.5])
@pytest.mark.parametrize("backend,info", [("lq", "open_loop"), ("lq", "feedback"),
                                          ("qp", "open_loop"), ("casadi", "open_loop")])
def test_for_the_truth_as_belief_the_planned_cost_is_the_realized_one(
        radius: float, backend: str, info: str) -> None:
    horizon = 20 if backend == "lq" else 8
    game, _, x0 = random_game(7, 3, 2, 1, horizon, radius)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = so.solve(game, x0, info=info, backend=backend)
    assert res.status.ok
    assert res.planned_leader_cost == pytest.approx(res.leader_cost, rel=1e-8)


def test_a_failed_solve_plans_nothing() -> None:
    game, belief = _one_stage(1.0, "convex")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = so.solve(game, [0.0], belief=belief, max_iter=1)
    assert not res.status.ok
    assert np.isnan(res.planned_leader_cost) and res.follower_optimality is None


# -- item 2: followers not convex in their own control ------------------------------------

DT = 0.1
A2, B2 = [[1.0, DT], [0.0, 1.0]], [[0.0], [DT]]
LEADER = PlayerModel(stage_cost=lambda x, uL, uF, t: ca.sumsqr(x) + ca.sumsqr(uL),
                     terminal_cost=lambda x: ca.sumsqr(x))
CONVEX = PlayerModel(stage_cost=lambda x, uL, uF, t: uF[0] ** 2 + x[0] ** 2,
                     terminal_cost=lambda x: x[0] ** 2)


def _stage(cost: Callable[[Any], Any]) -> PlayerModel:
    return PlayerModel(stage_cost=lambda x, uL, uF, t: cost(uF[0]) + 0.1 * x[0] ** 2,
                       terminal_cost=lambda x: 0.1 * x[0] ** 2)


#: Follower costs that are not convex in the follower's own control, each a class the
#: issue names: smooth with two minima, concave, convex only near zero, a smooth bump,
#: a step (no curvature where evaluated), a floor, and a concave terminal cost.
NOT_CONVEX = {
    "cosine": _stage(lambda u: ca.cos(3 * u)),
    "concave": PlayerModel(stage_cost=lambda x, uL, uF, t: -uF[0] ** 2 + x[0] ** 2,
                           terminal_cost=lambda x: x[0] ** 2),
    "locally_convex": _stage(lambda u: u ** 2 - 0.01 * u ** 4),
    "bump": _stage(lambda u: 0.5 * u ** 2 - 10 * ca.exp(-(u - 3) ** 2)),
    "step": _stage(lambda u: ca.if_else(u > 0.5, 0, 1) + 0.1 * u ** 2),
    "floor": _stage(lambda u: ca.floor(u) + 0.1 * u ** 2),
    "terminal": PlayerModel(stage_cost=lambda x, uL, uF, t: uF[0] ** 2,
                            terminal_cost=lambda x: -10 * x[1] ** 2),
}


def _pendulum(x: Any, uL: Any, uF: Any, t: int) -> Any:
    push = uF[0] if not isinstance(uF, list) else uF[0][0] + uF[1][0]
    return ca.vertcat(x[0] + DT * x[1], x[1] + DT * (-ca.sin(x[0]) + uL[0] + push))


def _game(kind: str, followers: list[PlayerModel]) -> Any:
    single = len(followers) == 1
    follower = followers[0] if single else followers
    if kind == "convex":
        return ConvexGame(A2, B2, B2 if single else [B2] * len(followers), LEADER, follower, 6)
    return NonlinearGame(_pendulum, 2, 1, 1 if single else [1] * len(followers), LEADER,
                         follower, 6)


FUNCTION = {"terminal": "terminal_cost"}


@pytest.mark.parametrize("case", sorted(NOT_CONVEX))
@pytest.mark.parametrize("kind", ["convex", "nonlinear"])
@pytest.mark.parametrize("info", ["open_loop", "feedback"])
@pytest.mark.parametrize("k", [1, 2])
def test_a_follower_not_convex_in_its_control_is_refused_everywhere(
        case: str, kind: str, info: str, k: int) -> None:
    bad = NOT_CONVEX[case]
    game = _game(kind, [bad] if k == 1 else [CONVEX, bad])
    name = "follower" if k == 1 else r"follower\[1\]"
    function = FUNCTION.get(case, "stage_cost")
    with pytest.raises(so.GameError, match=rf"^{name}\.{function} is not convex in the "
                                           rf"follower's own controls at .*check_convexity"):
        so.solve(game, [1.0, 0.0], info=info)


@pytest.mark.parametrize("kind", ["convex", "nonlinear"])
@pytest.mark.parametrize("k", [1, 2])
def test_a_belief_not_convex_in_the_follower_s_control_is_refused(kind: str, k: int) -> None:
    game = _game(kind, [CONVEX] * k)
    belief = NOT_CONVEX["cosine"] if k == 1 else [None, NOT_CONVEX["cosine"]]
    name = "belief" if k == 1 else r"belief\[1\]"
    for info in ("open_loop", "feedback"):
        with pytest.raises(so.GameError, match=rf"^{name}\.stage_cost is not convex"):
            so.solve(game, [1.0, 0.0], info=info, belief=belief)


def test_the_message_is_the_same_under_every_backend_and_information() -> None:
    game = _game("convex", [NOT_CONVEX["bump"]])
    messages = set()
    for backend, info in (("casadi", "open_loop"), ("ilq", "feedback")):
        with pytest.raises(so.GameError) as caught:
            so.solve(game, [1.0, 0.0], info=info, backend=backend)
        messages.add(str(caught.value))
    assert len(messages) == 1
    # it names the sampled point and the failed test
    (message,) = messages
    assert re.search(r"at stage t=\d+, x = \[.*\], u_leader = \[.*\], u_follower = \[.*\]: "
                     r"its Hessian in u_follower has eigenvalue -?[\d.e+-]+ < 0", message)


def test_a_non_convex_static_follower_is_refused_in_the_problem_s_names() -> None:
    problem = so.Bilevel(1, 1, lambda x, y: (x[0] - 1) ** 2 + y[0] ** 2,
                         lambda x, y: ca.cos(3 * y[0]) + x[0] * y[0])
    with pytest.raises(so.GameError, match=r"follower_objective is not convex in the "
                                           r"follower's decision y"):
        so.solve(problem)


# -- what the result certifies ----------------------------------------------------------


@pytest.mark.parametrize("info", ["open_loop", "feedback"])
def test_a_convex_follower_through_linear_dynamics_is_a_global_optimum(info: str) -> None:
    lq, _, x0 = random_game(3, 2, 1, 1, 6, 2.0)
    assert so.solve(lq, x0, info=info).follower_optimality == "global"
    game = _game("convex", [CONVEX])
    res = so.solve(game, [1.0, 0.0], info=info)
    assert res.status is so.Status.OPTIMAL and res.follower_optimality == "global"


@pytest.mark.parametrize("info", ["open_loop", "feedback"])
def test_a_follower_through_nonlinear_dynamics_is_only_a_local_optimum(info: str) -> None:
    res = so.solve(_game("nonlinear", [CONVEX]), [1.0, 0.0], info=info)
    assert res.status is so.Status.OPTIMAL
    assert res.follower_optimality == "local" and res.follower_unique is not True
    assert "local optimum" in res.summary()
    assert res.to_dict()["follower_optimality"] == "local"


@pytest.mark.parametrize("kind", ["convex", "nonlinear"])
@pytest.mark.parametrize("info", ["open_loop", "feedback"])
def test_opting_out_certifies_only_locally(kind: str, info: str) -> None:
    game = _game(kind, [NOT_CONVEX["cosine"]])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = so.solve(game, [1.0, 0.0], info=info, check_convexity=False)
    if res.status.ok:
        assert res.follower_optimality == "local" and res.follower_unique is not True


def test_a_concave_follower_is_never_optimal_and_the_message_names_convexity() -> None:
    game = _game("convex", [NOT_CONVEX["concave"]])
    # open loop: the stationary response is a maximum, its second-order condition fails
    with pytest.warns(so.InaccurateSolutionWarning, match="second_order"):
        res = so.solve(game, [1.0, 0.0], check_convexity=False)
    assert res.status is not so.Status.OPTIMAL
    # feedback: the iteration's stage problems are not convex, and it says so
    with pytest.warns(so.InaccurateSolutionWarning, match="not convex in its own controls"):
        res = so.solve(game, [1.0, 0.0], info="feedback", check_convexity=False)
    assert not res.status.ok


@pytest.mark.parametrize("value", ["yes", 1, None])
def test_check_convexity_must_be_a_bool(value: Any) -> None:
    with pytest.raises(so.GameError, match="check_convexity .* must be True or False"):
        so.solve(_game("convex", [CONVEX]), [1.0, 0.0], check_convexity=value)
