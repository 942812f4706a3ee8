"""Every validation fault of the game model raises a GameError naming the argument."""

from __future__ import annotations

from collections.abc import Callable
from fractions import Fraction

import numpy as np
import pytest

import stackopt as so
from stackopt.games.convex import ConvexGame
from stackopt.games.player import LinearConstraint, PlayerModel

GOOD = dict(A=[[1.0, 1.0], [0.0, 1.0]], B_leader=[0.5, 1.0], B_follower=[0.0, 1.0],
            leader=so.QuadraticCost(np.eye(2), 1.0), follower=so.QuadraticCost(np.eye(2), 2.0),
            horizon=4)


def make(**changes: object) -> so.LQGame:
    return so.LQGame(**{**GOOD, **changes})  # type: ignore[arg-type]


def test_good_game_builds_and_reads_scalars_and_lists() -> None:
    game = make()
    assert (game.n, game.m_leader, game.m_follower, game.horizon) == (2, 1, 1, 4)
    assert game.B_leader.shape == (2, 1)
    scalar = so.LQGame(1.7, 1.4, 0.5, so.QuadraticCost(16, 17), so.QuadraticCost(7, 19), 5)
    assert scalar.A.shape == (1, 1) and scalar.leader.R.shape == (1, 1)
    assert np.array_equal(scalar.leader.Q_terminal, scalar.leader.Q)  # defaults to Q


@pytest.mark.parametrize("changes, message", [
    (dict(A=[[1.0, 2.0, 3.0]]), "A must be square"),
    (dict(A=[[1.0, np.nan], [0.0, 1.0]]), "A has non-finite entries"),
    (dict(A="abc"), "A must be numeric"),
    (dict(B_leader=[1.0, 2.0, 3.0]), "B_leader has 3 rows, expected n = 2"),
    (dict(B_follower=[[np.inf], [0.0]]), "B_follower has non-finite entries"),
    (dict(leader=so.QuadraticCost(np.eye(3), 1.0)), r"leader.Q has shape \(3, 3\), expected"),
    (dict(follower=so.QuadraticCost(np.eye(2), np.eye(2))),
     r"follower.R has shape \(2, 2\), expected \(1, 1\)"),
    (dict(leader=so.QuadraticCost([[1.0, 0.5], [0.0, 1.0]], 1.0)), "leader.Q is not symmetric"),
    (dict(follower=so.QuadraticCost([[1.0, 0.0], [0.0, -2.0]], 1.0)),
     r"follower.Q is not positive semidefinite \(smallest eigenvalue -2\)"),
    (dict(follower=so.QuadraticCost(np.eye(2), -0.3)),
     r"follower.R is not positive definite \(smallest eigenvalue -0.3\)"),
    (dict(leader=so.QuadraticCost(np.eye(2), 0.0)), "leader.R is not positive definite"),
    (dict(leader=so.QuadraticCost(np.eye(2), 1.0, Q_terminal=-np.eye(2))),
     "leader.Q_terminal is not positive semidefinite"),
    (dict(follower="not a cost"), "follower must be a QuadraticCost"),
    (dict(horizon=0), "horizon must be an integer >= 1, got 0"),
    (dict(horizon=2.5), "horizon must be an integer >= 1, got 2.5"),
    (dict(horizon=True), "horizon must be an integer >= 1"),
])
def test_validation_messages(changes: dict, message: str) -> None:
    with pytest.raises(so.GameError, match=message):
        make(**changes)


# -- every malformed definition: GameError, one line, the argument and its role named ----------

CGOOD = dict(A=np.eye(2), B_leader=[0.5, 1.0], B_follower=[0.0, 1.0],
             leader=PlayerModel.from_quadratic(GOOD["leader"], "leader"),  # type: ignore[arg-type]
             follower=PlayerModel.from_quadratic(GOOD["follower"], "follower"),  # type: ignore[arg-type]
             horizon=4)
RAGGED = [[1.0, 2.0], [3.0]]
RECT = "must be rectangular numeric data (rows of different lengths)"
BIG = "has an entry of magnitude 1e+200, above the limit 1e+150"


def convex(**changes: object) -> ConvexGame:
    return ConvexGame(**{**CGOOD, **changes})  # type: ignore[arg-type]


def lq_convex(**constraints: object) -> ConvexGame:
    return make().to_convex(**constraints)


def cost(Q: object = np.eye(2), R: object = 1.0, **kw: object) -> so.QuadraticCost:
    return so.QuadraticCost(Q, R, **kw)  # type: ignore[arg-type]


def line(**kw: object) -> LinearConstraint:
    return LinearConstraint(**{"C_u": [[1.0]], "d": [1.0], **kw})  # type: ignore[arg-type]


def model(**kw: object) -> PlayerModel:
    return PlayerModel(**{"stage_cost": lambda x, uL, uF, t: 0.0,  # type: ignore[arg-type]
                          "terminal_cost": lambda x: 0.0, **kw})


# (the call, the argument with its role that the message starts with, the fault)
MALFORMED = [
    # ragged data
    (lambda: make(A=RAGGED), "A", RECT),
    (lambda: make(B_leader=[[1.0], [2.0, 3.0]]), "B_leader", RECT),
    (lambda: make(B_follower=RAGGED), "B_follower", RECT),
    (lambda: cost(Q=RAGGED), "QuadraticCost.Q", RECT),
    (lambda: cost(R=RAGGED), "QuadraticCost.R", RECT),
    (lambda: cost(Q_terminal=RAGGED), "QuadraticCost.Q_terminal", RECT),
    (lambda: so.solve(make(), RAGGED), "x0", RECT),
    (lambda: convex(A=RAGGED), "A", RECT),
    (lambda: convex(B_follower=[np.eye(2), [[1.0]], np.eye(2), np.eye(2)]), "B_follower", RECT),
    (lambda: convex().check_x0(RAGGED), "x0", RECT),
    (lambda: line(C_u=RAGGED), "LinearConstraint.C_u", RECT),
    (lambda: line(C_x=RAGGED), "LinearConstraint.C_x", RECT),
    (lambda: line(d=[[1.0], [2.0, 3.0]]), "LinearConstraint.d", RECT),
    (lambda: lq_convex(follower=dict(u_lower=RAGGED)), "follower.u_lower", RECT),
    (lambda: model(u_upper=RAGGED), "PlayerModel.u_upper", RECT),
    # entries whose pairwise products overflow, named with the role where there is one
    (lambda: make(A=[[1e200, 0.0], [0.0, 1.0]]), "A", BIG),
    (lambda: make(B_leader=[1.0, -1e200]), "B_leader", BIG),
    (lambda: make(B_follower=[1e200, 0.0]), "B_follower", BIG),
    (lambda: make(leader=cost(Q=1e200 * np.eye(2))), "leader.Q", BIG),
    (lambda: make(follower=cost(R=-1e200)), "follower.R", BIG),
    (lambda: make(leader=cost(Q_terminal=1e200 * np.eye(2))), "leader.Q_terminal", BIG),
    (lambda: make().check_belief(cost(Q=1e200 * np.eye(2)), "b1"), "b1.Q", BIG),
    (lambda: convex(A=np.stack([np.eye(2)] * 3 + [1e200 * np.eye(2)])), "A", BIG),
    (lambda: convex(follower=PlayerModel.from_quadratic(cost(R=1e200), "follower")),
     "follower.quadratic.R", BIG),
    (lambda: lq_convex(leader=dict(linear_constraints=[line(C_u=[[1e200]])])),
     "leader.linear_constraints[0].C_u", BIG),
    (lambda: lq_convex(follower=dict(linear_constraints=[line(C_x=[[0.0, 1e200]])])),
     "follower.linear_constraints[0].C_x", BIG),
    (lambda: lq_convex(follower=dict(linear_constraints=[line(d=1e200)])),
     "follower.linear_constraints[0].d", BIG),
    (lambda: lq_convex(follower=dict(u_upper=[1e200])), "follower.u_upper", BIG),
    (lambda: lq_convex().check_belief(
        PlayerModel.from_quadratic(GOOD["follower"], "follower",  # type: ignore[arg-type]
                                   u_lower=[-1e200]), "b2"), "b2.u_lower", BIG),
    (lambda: make(A=10**400), "A", "has an entry too large for a float"),
    # not real numbers
    (lambda: make(A=np.eye(2, dtype=bool)), "A", "must be numeric, got bool entries"),
    (lambda: make(A=[["1", "0"], ["0", "1"]]), "A", "must be numeric, got str entries"),
    (lambda: make(B_leader="1.5"), "B_leader", "must be numeric, got str entries"),
    (lambda: make(A=None), "A", "must be numeric, got None"),
    (lambda: make(A=np.array([[1.0, None], [0.0, 1.0]])), "A", "must be numeric, got None"),
    (lambda: make(A=np.array([[1.0, {}], [0.0, 1.0]], dtype=object)), "A",
     "must be numeric, got an entry of type dict"),
    (lambda: make(B_follower=[0.0, 1j]), "B_follower", "must be real, got complex entries"),
    (lambda: cost(R=True), "QuadraticCost.R", "must be numeric, got bool entries"),
    (lambda: cost(Q=None), "QuadraticCost.Q", "must be numeric, got None"),
    (lambda: cost(Q=[[np.nan]]), "QuadraticCost.Q", "has non-finite entries (NaN or inf)"),
    (lambda: convex(A=None), "A", "must be numeric, got None"),
    (lambda: convex(B_leader=[True, False]), "B_leader", "must be numeric, got bool entries"),
    (lambda: line(d=None), "LinearConstraint.d", "must be numeric, got None"),
    (lambda: line(C_u="x"), "LinearConstraint.C_u", "must be numeric, got str entries"),
    (lambda: lq_convex(follower=dict(u_lower="low")), "follower.u_lower",
     "must be numeric, got str entries"),
    (lambda: lq_convex(follower=dict(u_lower=[1j])), "follower.u_lower", "must be real"),
    (lambda: lq_convex(leader=dict(u_upper=[True])), "leader.u_upper",
     "must be numeric, got bool entries"),
    (lambda: lq_convex(follower=dict(u_lower=[np.nan])), "follower.u_lower", "has NaN entries"),
    # wrong dimensions, empty, n = 0
    (lambda: make(A=np.ones((1, 2, 2))), "A", "must be a matrix, got an array with 3 dimensions"),
    (lambda: cost(R=np.ones((1, 1, 1))), "QuadraticCost.R", "must be a matrix, got an array"),
    (lambda: make(A=[]), "A", "is empty"),
    (lambda: make(A=np.zeros((0, 0)), B_leader=np.zeros((0, 1)), B_follower=np.zeros((0, 1))),
     "A", "is empty"),
    (lambda: cost(Q=np.zeros((0, 0))), "QuadraticCost.Q", "is empty"),
    (lambda: convex(A=np.zeros((4, 0, 0))), "A", "is empty"),
    (lambda: convex(A=np.ones((4, 1, 2, 2))), "A", "must be a matrix or a (T, rows, cols) stack"),
    (lambda: line(C_u=[[1.0]], C_x=[[1.0], [2.0]]), "LinearConstraint.C_x",
     "has 2 rows, expected p = 1 (rows of C_u)"),
    # integers
    (lambda: make(horizon=3.0), "horizon", "must be an integer >= 1, got 3.0"),
    (lambda: make(horizon=np.True_), "horizon", "must be an integer >= 1"),
    (lambda: make(horizon=-1), "horizon", "must be an integer >= 1, got -1"),
    (lambda: make(horizon="4"), "horizon", "must be an integer >= 1, got '4'"),
    (lambda: make(horizon=None), "horizon", "must be an integer >= 1, got None"),
    (lambda: convex(horizon=3.0), "horizon", "must be an integer >= 1, got 3.0"),
    (lambda: convex(time_offset=-1), "time_offset", "must be an integer >= 0, got -1"),
    (lambda: convex(time_offset=True), "time_offset", "must be an integer >= 0"),
    (lambda: make().remaining(1.5), "start", "must be in 0..3, got 1.5"),
    (lambda: convex().remaining("1"), "start", "must be in 0..3, got '1'"),
    # x0
    (lambda: so.solve(make(), [1.0, 2.0, 3.0]), "x0", "has 3 entries, expected 2"),
    (lambda: so.solve(make(), [np.nan, 0.0]), "x0", "has non-finite entries"),
    (lambda: so.solve(make(), [-np.inf, 0.0]), "x0", "has non-finite entries"),
    (lambda: so.solve(make(), None), "x0", "must be numeric, got None"),
    (lambda: convex().check_x0([True, False]), "x0", "must be numeric, got bool entries"),
    # other constructor arguments
    (lambda: make(leader=None), "leader", "must be a QuadraticCost, got NoneType"),
    (lambda: convex(follower=None), "follower", "must be a PlayerModel, got NoneType"),
    (lambda: line(equality="yes"), "LinearConstraint.equality", "must be a bool"),
    (lambda: model(role="boss"), "PlayerModel.role", "must be one of"),
    (lambda: model(stage_cost=None), "PlayerModel.stage_cost", "must be callable"),
    (lambda: model(linear_constraints=5), "PlayerModel.linear_constraints",
     "must be a sequence of LinearConstraint"),
    (lambda: lq_convex(leader=[1.0]), "leader", "must be a dict of constraint arguments"),
    (lambda: lq_convex(follower=dict(bounds=1.0)), "follower",
     "has unknown constraint argument(s) ['bounds']"),
    (lambda: lq_convex().follower.with_constraints(bounds=1.0), "follower",
     "has unknown constraint argument(s)"),
]


@pytest.mark.parametrize("call, name, fault", MALFORMED,
                         ids=[f"{name}:{fault[:24]}" for _, name, fault in MALFORMED])
def test_malformed_definitions_name_argument_role_and_fault(call: Callable[[], object],
                                                            name: str, fault: str) -> None:
    with pytest.raises(so.GameError) as info:
        call()
    message = str(info.value)
    assert message.startswith(f"{name} "), message
    assert fault in message, message
    assert "\n" not in message
    # no numpy or scipy exception chained behind it
    assert info.value.__context__ is None or info.value.__suppress_context__


def test_large_but_representable_and_exotic_numbers_are_accepted() -> None:
    # the magnitude limit is where products overflow, not where a solve gets hard
    big = make(A=[[1e50, 0.0], [0.0, 1.0]], leader=cost(Q=1e150 * np.eye(2)))
    assert big.A[0, 0] == 1e50 and big.leader.Q[0, 0] == 1e150
    game = make(horizon=np.int64(4), B_leader=[Fraction(1, 2), 1])
    assert type(game.horizon) is int and game.B_leader[0, 0] == 0.5
    assert type(convex(time_offset=np.int32(2)).time_offset) is int
    # an infinite bound means "no bound", not an overflowing entry
    assert lq_convex(follower=dict(u_upper=[np.inf])).follower.u_upper[0] == np.inf


def test_game_error_is_value_error() -> None:
    with pytest.raises(ValueError):
        make(horizon=-1)


def test_nonfinite_cost_entries_are_named() -> None:
    with pytest.raises(so.GameError, match="R has non-finite entries"):
        so.QuadraticCost(1.0, np.nan)


def test_bad_solve_arguments() -> None:
    game = make()
    with pytest.raises(so.GameError, match="x0 has 3 entries, expected 2"):
        so.solve(game, [1.0, 2.0, 3.0])
    with pytest.raises(so.GameError, match="x0 has non-finite entries"):
        so.solve(game, [1.0, np.inf])
    with pytest.raises(so.GameError, match="info must be one of"):
        so.solve(game, [1.0, 0.0], info="closed_loop")
    with pytest.raises(so.GameError, match="belief.R is not positive definite"):
        so.solve(game, [1.0, 0.0], belief=so.QuadraticCost(np.eye(2), -1.0))
    with pytest.raises(so.BackendNotFound, match="unknown backend 'nope'; installed backends: lq"):
        so.solve(game, [1.0, 0.0], backend="nope")


def test_a_backend_installed_after_a_failed_lookup_is_found(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A package missing at one lookup and present at the next (pip install in a session)."""
    import sys

    from stackopt import backends

    monkeypatch.setattr(backends, "_FOUND", backends._FOUND - {"casadi"})   # never looked up
    with monkeypatch.context() as hidden:
        hidden.setitem(sys.modules, "casadi", None)                     # not installed
        hidden.setattr(backends, "_INSTANCES", {})                      # nor loaded
        assert "casadi" not in so.available_backends()
        with pytest.raises(so.BackendNotFound, match="backend 'casadi' needs casadi"):
            so.solve(make(), [1.0, 0.0], backend="casadi")
    assert "casadi" not in backends._FOUND
    assert "casadi" in so.available_backends()                           # installed now
    assert so.solve(make(), [1.0, 0.0], backend="casadi").status is so.Status.OPTIMAL


def test_bad_simulate_arguments() -> None:
    game = make()
    x0 = [1.0, 0.0]
    with pytest.raises(so.GameError, match=r"update_times\[0\] must be 0"):
        so.simulate(game, x0, "open_loop", [None], [1])
    with pytest.raises(so.GameError, match="strictly increasing"):
        so.simulate(game, x0, "open_loop", [None, None], [0, 0])
    with pytest.raises(so.GameError, match="must be < horizon T = 4"):
        so.simulate(game, x0, "open_loop", [None, None], [0, 4])
    with pytest.raises(so.GameError, match="beliefs has 1 entries but update_times has 2"):
        so.simulate(game, x0, "open_loop", [None], [0, 2])
    with pytest.raises(so.GameError, match=r"tau must be an integer in 1..4"):
        so.simulate_belief_update(game, x0, "feedback", None, None, 0)
    with pytest.raises(so.GameError, match="segment bounds"):
        game.leader.segment(np.zeros((5, 2)), np.zeros((4, 1)), 3, 2)


def test_complex_entries_are_refused() -> None:
    with pytest.raises(so.GameError, match="A must be real, got complex entries"):
        make(A=1j * np.eye(2))
    with pytest.raises(so.GameError, match="x0 must be real"):
        so.solve(make(), [1j, 0.0])


def test_problem_file_must_return_a_problem(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from stackopt.problems import get

    path = tmp_path / "mine.py"
    path.write_text("import stackopt as so\n"
                    "def problem():\n"
                    "    return so.LQGame(1.0, 1.0, 1.0, so.QuadraticCost(1, 1),"
                    " so.QuadraticCost(1, 1), 3)\n")
    with pytest.raises(so.GameError, match="problem\\(\\) must return stackopt.problems.Problem, "
                                           "got LQGame"):
        get(str(path))
    with pytest.raises(so.GameError, match="unknown problem 'nope'"):
        get("nope")


def test_search_cli_refuses_a_negative_seed(capsys: pytest.CaptureFixture[str]) -> None:
    from stackopt.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["search", "appendix_b", "--info", "open_loop", "--tau", "3", "--seed", "-1"])
    assert exc.value.code == 2
    assert "--seed: must be an integer >= 0, got -1" in capsys.readouterr().err
