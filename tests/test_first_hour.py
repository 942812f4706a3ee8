"""A new user's first hour (issue 22): results that read naturally, errors that name the fault.

Expected values come from independent arguments: the published optimum of
Liu and Hart's bilevel program (x = y = 4, F = -16), the FSE gains not
depending on x0 (a rollout from x0' is the solve from x0'), and the principle
of optimality for the follower's own problem (an open-loop re-plan at tau
costs the leader at most the plan made at 0).
"""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
from general_games import pendulum_game

import stackopt as so
from stackopt.exceptions import did_you_mean

pytestmark = pytest.mark.casadi


def lq_game(horizon: int = 10) -> so.LQGame:
    return so.LQGame(A=[[1.0, 0.1], [0.0, 1.0]], B_leader=[[0.0], [0.1]],
                     B_follower=[[0.0], [0.1]], leader=so.QuadraticCost(np.eye(2), 1.0),
                     follower=so.QuadraticCost(np.diag([2.0, 1.0]), 3.0), horizon=horizon)


def random_lq(rng: np.random.Generator, n: int, radius: float, horizon: int) -> so.LQGame:
    A = rng.standard_normal((n, n))
    A *= radius / max(abs(np.linalg.eigvals(A)))
    Q = rng.standard_normal((n, n))
    return so.LQGame(A=A, B_leader=rng.standard_normal((n, 1)),
                     B_follower=rng.standard_normal((n, 1)),
                     leader=so.QuadraticCost(Q @ Q.T + np.eye(n), 1.0 + rng.random()),
                     follower=so.QuadraticCost(np.eye(n), 1.0 + rng.random()), horizon=horizon)


def liu_hart() -> so.Bilevel:
    return so.Bilevel(
        1, 1, lambda x, y: -x[0] - 3 * y[0], lambda x, y: y[0],
        follower_constraints=lambda x, y: [-x[0] + y[0] - 3, x[0] + 2 * y[0] - 12,
                                           4 * x[0] - y[0] - 12],
        leader_bounds=([0], [float("inf")]), follower_bounds=([0], [float("inf")]))


# -- item 1: the static result ----------------------------------------------------------

def test_bilevel_result_x_and_y_are_the_decisions() -> None:
    res = so.solve(liu_hart(), starts=8)
    # Liu and Hart (1994): x = y = 4, F = -16, f = 4
    assert res.x == pytest.approx([4.0], abs=1e-6) and res.y == pytest.approx([4.0], abs=1e-6)
    assert res.u_leader is res.x and res.u_follower is res.y  # the documented names
    assert res.leader_cost == pytest.approx(-16.0, abs=1e-6)
    text = res.summary()
    data = res.to_dict()
    for absent in ("K_leader", "leader_policy", "tail", "dynamics", "info"):
        assert absent not in text and absent not in data
        assert not hasattr(res, absent)
    assert data["x"] == pytest.approx([4.0], abs=1e-6) and data["success"] is True
    json.dumps(data)


def test_qp_refuses_follower_inequalities_naming_them() -> None:
    with pytest.raises(so.GameError, match="follower has inequality constraints") as err:
        so.solve(liu_hart(), backend="qp")
    assert "info=" not in str(err.value) and "\n" not in str(err.value)


def test_warm_start_with_the_problems_own_result() -> None:
    problem = liu_hart()
    first = so.solve(problem, starts=8)
    again = so.solve(problem, warm_start=first)
    assert again.status.ok and again.leader_cost == pytest.approx(-16.0, abs=1e-6)
    with pytest.raises(so.GameError, match=r"warm_start \(a previous solution"):
        so.solve(problem, warm_start=so.solve(lq_game(), [1.0, 0.0]))


# -- item 4: the simulation's summary and data --------------------------------------------

def test_simulation_summary_and_to_dict_per_segment() -> None:
    game = lq_game()
    wrong = so.QuadraticCost(np.eye(2), 9.0)
    sim = so.simulate(game, [1.0, 0.0], "open_loop", [wrong, None], [0, 4])
    data = sim.to_dict()
    json.dumps(data)
    rows = data["segments"]
    assert [(r["start"], r["stop"]) for r in rows] == [(0, 4), (4, 10)]
    assert rows[1]["belief"] == "truth" and rows[0]["belief"]["R"] == [[9.0]]
    assert sum(r["leader_cost"] for r in rows) == pytest.approx(sim.leader_cost)
    assert [r["status"] for r in rows] == [s.status.value for s in sim.segments]
    text = sim.summary()
    assert len([line for line in text.splitlines() if line.lstrip().startswith(("0 ", "1 "))]) == 2
    assert sim.success is (sim.status is so.Status.OPTIMAL)


@pytest.mark.parametrize("seed", range(4))
def test_open_loop_replanning_never_costs_the_leader_more(seed: int) -> None:
    rng = np.random.default_rng(seed)
    game = random_lq(rng, 3, radius=[0.5, 1.2, 2.5, 3.5][seed], horizon=12)
    x0 = rng.standard_normal(3)
    planned = so.solve(game, x0)
    truth = so.simulate_belief_update(game, x0, "open_loop", None, None, tau=5)
    scale = max(1.0, abs(planned.leader_cost))
    # the plan made at 0 is a candidate of the re-plan at tau, the follower's reply to it
    # the tail of its reply (principle of optimality): the re-plan is no worse
    assert truth.leader_cost <= planned.leader_cost + 1e-8 * scale
    fb = so.simulate_belief_update(game, x0, "feedback", None, None, tau=5)
    fb_solve = so.solve(game, x0, info="feedback")
    assert fb.leader_cost == pytest.approx(fb_solve.leader_cost, rel=1e-8)  # time-consistent


# -- item 6: did you mean ---------------------------------------------------------------

def test_did_you_mean() -> None:
    assert did_you_mean("max_iters", ["tol", "max_iter"]) == " (did you mean 'max_iter'?)"
    assert did_you_mean("zzz", ["tol", "max_iter"]) == ""


@pytest.mark.parametrize("backend", ["lq", "qp", "casadi"])
def test_misspelt_option_suggests_the_option(backend: str) -> None:
    with pytest.raises(so.GameError, match=r"'max_iters'.*did you mean 'max_iter'\?"):
        so.solve(lq_game(), [1.0, 0.0], backend=backend, max_iters=5)


def test_misspelt_option_on_ilq_and_solve_keywords() -> None:
    game = pendulum_game(8)
    with pytest.raises(so.GameError, match=r"did you mean 'max_iter'\?"):
        so.solve(game, [0.3, 0.0], info="feedback", backend="ilq", max_iters=5)
    with pytest.raises(so.GameError, match=r"did you mean 'belief'\?"):
        so.solve(lq_game(), [1.0, 0.0], belif=None)
    with pytest.raises(so.BackendNotFound, match=r"did you mean 'casadi'\?"):
        so.solve(lq_game(), [1.0, 0.0], backend="casadl")


def test_misspelt_keyword_of_a_game_class() -> None:
    with pytest.raises(so.GameError, match=r"'u_lowr' \(did you mean 'u_lower'\?\)"):
        so.PlayerModel(stage_cost=lambda x, uL, uF, t: uL[0] ** 2, u_lowr=[1.0])
    with pytest.raises(so.GameError, match=r"did you mean 'horizon'\?"):
        so.LQGame(A=1.0, B_leader=1.0, B_follower=1.0, leader=so.QuadraticCost(1, 1),
                  follower=so.QuadraticCost(1, 1), horizn=3)


def test_player_model_without_terminal_cost_is_zero() -> None:
    lq = lq_game()
    models = {role: so.PlayerModel(stage_cost=lambda x, uL, uF, t, c=cost, r=role: (
        x.T @ c.Q @ x + (uL if r == "leader" else uF).T @ c.R @ (uL if r == "leader" else uF)))
        for role, cost in (("leader", lq.leader), ("follower", lq.follower))}
    assert models["leader"].terminal_value(np.array([3.0, 4.0])) == 0.0
    general = so.ConvexGame(lq.A, lq.B_leader, lq.B_follower, models["leader"],
                            models["follower"], lq.horizon)
    no_terminal = lq_game()
    no_terminal = so.LQGame(no_terminal.A, no_terminal.B_leader, no_terminal.B_follower,
                            so.QuadraticCost(np.eye(2), 1.0, np.zeros((2, 2))),
                            so.QuadraticCost(np.diag([2.0, 1.0]), 3.0, np.zeros((2, 2))), 10)
    # the same game without terminal terms, solved in closed form by a second code path
    ref = so.solve(no_terminal, [1.0, 0.0])
    res = so.solve(general, [1.0, 0.0], backend="casadi")
    assert res.leader_cost == pytest.approx(ref.leader_cost, rel=1e-6)


def test_a_row_input_matrix_suggests_the_column() -> None:
    with pytest.raises(so.GameError, match=r"B_leader has 1 rows.*transpose, of shape \(2, 1\)"):
        so.LQGame(A=[[1, 0.1], [0, 1]], B_leader=[[0, 0.1]], B_follower=[[0], [0.1]],
                  leader=so.QuadraticCost(np.eye(2), 1), follower=so.QuadraticCost(np.eye(2), 1),
                  horizon=4)


def test_unknown_problem_name_suggests_one() -> None:
    from stackopt.cli.reproduce import study_problem

    with pytest.raises(so.GameError, match=r"did you mean 'collision_avoidance'\?"):
        study_problem("colision_avoidance")


# -- item 10: success, message, rollout, check ------------------------------------------

def test_success_and_message() -> None:
    res = so.solve(lq_game(), [1.0, 0.0])
    assert res.success is True and res.message.startswith("optimal: ")
    with pytest.warns(so.InaccurateSolutionWarning):
        stopped = so.solve(pendulum_game(10), [2.0, 0.0], info="feedback", max_iter=1)
    assert stopped.success is False
    assert stopped.message.startswith(stopped.status.value + ": ")
    assert "\n" not in stopped.message and len(stopped.message) > len(stopped.status.value) + 2


@pytest.mark.parametrize("seed", range(4))
def test_feedback_rollout_from_a_new_state_is_the_solve_from_it(seed: int) -> None:
    rng = np.random.default_rng(10 + seed)
    game = random_lq(rng, 3, radius=[0.7, 1.5, 2.8, 3.5][seed], horizon=15)
    res = so.solve(game, rng.standard_normal(3), info="feedback")
    x1 = rng.standard_normal(3)
    played = res.rollout(x1)
    # the FSE gains do not depend on x0: the policy played from x1 is the FSE from x1
    again = so.solve(game, x1, info="feedback")
    scale = max(1.0, float(np.max(np.abs(again.x))))
    assert np.max(np.abs(played.x - again.x)) <= 1e-8 * scale
    assert played.leader_cost == pytest.approx(again.leader_cost, rel=1e-8)
    assert played.follower_cost == pytest.approx(again.follower_cost, rel=1e-8)


def test_rollout_at_the_solved_state_reproduces_the_play() -> None:
    for game, x0, info in ((pendulum_game(12), [0.4, 0.0], "feedback"),
                           (pendulum_game(12), [0.4, 0.0], "open_loop"),
                           (lq_game(), [1.0, -0.5], "open_loop")):
        res = so.solve(game, x0, info=info)
        played = res.rollout(x0)
        assert np.max(np.abs(played.x - res.x)) <= 1e-6
        assert played.leader_cost == pytest.approx(res.leader_cost, rel=1e-6)
    with pytest.raises(so.GameError, match="x0"):
        res.rollout([1.0])


def test_check_without_solving() -> None:
    report = lq_game().check()
    assert report.follower_optimality == "global" and "lq" in report.backends["feedback"]
    assert pendulum_game(5).check().follower_optimality == "local"
    assert liu_hart().check().backends == {"static": ["casadi", "global"]}  # inequalities: not qp
    concave = so.Bilevel(1, 1, lambda x, y: x[0] ** 2, lambda x, y: -y[0] ** 2,
                         follower_bounds=([-1], [1]))
    with pytest.raises(so.GameError, match="not convex") as checked:
        concave.check()
    with pytest.raises(so.GameError) as solved:
        so.solve(concave)
    assert str(checked.value) == str(solved.value)
    with pytest.raises(so.GameError, match="x0"):
        lq_game().check(x0=[1.0, 2.0, 3.0])


# -- item 11: the faults of the probe, on every backend ----------------------------------

@pytest.mark.parametrize("backend", ["lq", "qp", "casadi"])
@pytest.mark.parametrize("bad", [-1, 1.5, "x", True])
def test_max_iter_validated_on_every_backend(backend: str, bad: object) -> None:
    with pytest.raises(so.GameError, match=r"max_iter \(the solver's iteration limit\)"):
        so.solve(lq_game(), [1.0, 0.0], backend=backend, max_iter=bad)


@pytest.mark.parametrize("bad", [-1, 1.5, "x"])
def test_max_iter_validated_on_ilq(bad: object) -> None:
    with pytest.raises(so.GameError, match=r"max_iter \(the solver's iteration limit\)"):
        so.solve(pendulum_game(6), [0.3, 0.0], info="feedback", backend="ilq", max_iter=bad)


@pytest.mark.parametrize("backend", ["lq", "qp", "casadi"])
def test_seed_and_verbose_validated_with_one_start(backend: str) -> None:
    for bad in ("x", -1):
        with pytest.raises(so.GameError, match="seed"):
            so.solve(lq_game(), [1.0, 0.0], backend=backend, seed=bad)
    with pytest.raises(so.GameError, match="verbose"):
        so.solve(lq_game(), [1.0, 0.0], backend=backend, verbose="yes")


def _raising(*args: object) -> object:
    raise RuntimeError("line one\n  Possible prototypes are:\n    SX()\n")


@pytest.mark.parametrize("backend,info", [("ilq", "feedback"), ("casadi", "open_loop")])
@pytest.mark.parametrize("fault", ["stage", "terminal", "inequalities", "dynamics"])
def test_user_function_faults_are_one_line_game_errors(backend: str, info: str,
                                                       fault: str) -> None:
    base = pendulum_game(6)
    leader = base.leader
    dynamics = base.dynamics
    if fault == "stage":
        leader = so.PlayerModel(stage_cost=_raising)
    elif fault == "terminal":
        leader = so.PlayerModel(stage_cost=lambda x, uL, uF, t: uL[0] ** 2,
                                terminal_cost=lambda x: "a string")
    elif fault == "inequalities":
        leader = so.PlayerModel(stage_cost=lambda x, uL, uF, t: uL[0] ** 2,
                                inequalities=_raising)
    else:
        dynamics = _raising
    with pytest.raises(so.GameError) as err:
        # dynamics are traced at construction, the costs when the backend builds its problem
        game = so.NonlinearGame(dynamics, 2, 1, 1, leader, base.follower, 6)
        so.solve(game, [0.3, 0.0], info=info, backend=backend, check_convexity=False)
    assert "\n" not in str(err.value)
    assert ("leader." if fault != "dynamics" else "dynamics") in str(err.value)


def test_simulate_arguments_named() -> None:
    game = lq_game()
    with pytest.raises(so.GameError, match="update_times .* must be integers"):
        so.simulate(game, [1.0, 0.0], "open_loop", [None], update_times=["a"])
    with pytest.raises(so.GameError, match="beliefs .* must be a sequence"):
        so.simulate(game, [1.0, 0.0], "open_loop", so.QuadraticCost(np.eye(2), 1.0),
                    update_times=[0])


@pytest.mark.parametrize("x0", [[1e6, 0.0], [0.0, 1e6]])
def test_a_huge_initial_state_reports_a_status_without_numpy_warnings(x0: list[float]) -> None:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = so.solve(pendulum_game(20), x0, info="feedback")
    leaked = [w for w in caught if not issubclass(w.category, so.StackoptWarning)]
    assert leaked == [], {str(w.message) for w in leaked}
    assert isinstance(res.status, so.Status)
