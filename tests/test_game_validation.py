"""Every validation fault of the game model raises a GameError naming the argument."""

from __future__ import annotations

import numpy as np
import pytest

import stackopt as so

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
