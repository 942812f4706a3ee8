"""verbose=True prints each iterative backend's iteration log; verbose=False prints nothing.

And the progress bar: off when not asked for on a non-terminal (pytest's capture), on
with ``progress=True``, refused when not a bool.
"""

from __future__ import annotations

import numpy as np
import pytest
from general_games import pendulum_game
from stackopt.problems import get

import stackopt as so
from stackopt.backends.base import IterationLog, progress_bar
from stackopt.exceptions import GameError


def test_iteration_log_prints_a_header_then_aligned_lines(capsys: pytest.CaptureFixture[str]
                                                         ) -> None:
    log = IterationLog("demo", ("iter", "residual", "step"), verbose=True)
    log.note("start 1")
    log(1, 0.25, "full")
    log(2, 1e-3, 0.5)
    assert capsys.readouterr().out.splitlines() == [
        "demo", "  start 1", " iter     residual         step",
        "    1    2.500e-01         full", "    2    1.000e-03    5.000e-01"]
    quiet = IterationLog("demo", ("iter",), verbose=False)
    quiet.note("x")
    quiet(1)
    assert capsys.readouterr().out == ""


def ilq_lines(out: str) -> list[list[str]]:
    """The iteration lines of the ilq log: iter, measure, merit, step, regularization."""
    return [line.split() for line in out.splitlines()
            if len(line.split()) == 5 and line.split()[0].isdigit()]


@pytest.mark.casadi
def test_ilq_verbose_prints_each_iteration(capsys: pytest.CaptureFixture[str]) -> None:
    game, x0 = pendulum_game(8), np.array([0.5, 0.0])
    quiet = so.solve(game, x0, backend="ilq", info="feedback")
    assert capsys.readouterr() == ("", "")
    res = so.solve(game, x0, backend="ilq", info="feedback", verbose=True)
    out = capsys.readouterr().out
    assert "ilq: the leader's policy against the belief" in out
    assert " iter      measure        merit         step regularization" in out
    lines = ilq_lines(out)
    # one line per LQ solve of the iteration, numbered 1..iterations, ending at the
    # reported fixed-point measure
    assert [int(row[0]) for row in lines] == list(range(1, res.stats.iterations + 1))
    assert float(lines[-1][1]) == pytest.approx(res.stats.extra["measure"], rel=1e-3)
    assert "converged after" in out and "stackopt result (ilq" in out
    # the log changes nothing solved
    np.testing.assert_array_equal(res.u_leader, quiet.u_leader)


@pytest.mark.casadi
def test_ilq_verbose_logs_the_true_followers_response(capsys: pytest.CaptureFixture[str]
                                                      ) -> None:
    game, x0 = pendulum_game(6), np.array([0.4, 0.0])
    belief = so.PlayerModel.from_quadratic(
        so.QuadraticCost(np.array([[2.0, 0.3], [0.3, 0.4]]), 2.0), "follower")
    so.solve(game, x0, backend="ilq", info="feedback", belief=belief, verbose=True)
    out = capsys.readouterr().out
    assert "ilq: the TRUE followers' response" in out


@pytest.mark.casadi
def test_casadi_verbose_prints_ipopt_and_each_homotopy_step(
        capsys: pytest.CaptureFixture[str]) -> None:
    game, x0 = pendulum_game(6), np.array([0.5, 0.0])
    so.solve(game, x0, backend="casadi", info="open_loop")
    assert capsys.readouterr() == ("", "")
    res = so.solve(game, x0, backend="casadi", info="open_loop", verbose=True)
    out = capsys.readouterr().out
    assert "This is Ipopt version" in out and "iter    objective    inf_pr" in out
    assert "casadi: the leader's KKT problem, by homotopy step" in out
    steps = [line.split() for line in out.splitlines()
             if len(line.split()) == 4 and line.split()[0].isdigit()]
    assert [(row[2], int(row[3])) for row in steps] == [
        (s["raw_status"], s["iterations"]) for s in res.stats.extra["homotopy"]]


@pytest.mark.qp
def test_qp_verbose_prints_clarabel(capsys: pytest.CaptureFixture[str]) -> None:
    prob = get("appendix_b")
    so.solve(prob.game, prob.x0, backend="qp")
    assert capsys.readouterr() == ("", "")
    so.solve(prob.game, prob.x0, backend="qp", verbose=True)
    out = capsys.readouterr().out
    assert "Clarabel" in out and "stackopt result (qp" in out


@pytest.mark.casadi
def test_multistart_progress_bar(capsys: pytest.CaptureFixture[str]) -> None:
    game, x0 = pendulum_game(5), np.array([0.5, 0.0])
    # not a terminal (pytest captures stderr) and not asked: no bar
    so.solve(game, x0, backend="ilq", info="feedback", starts=3)
    assert capsys.readouterr() == ("", "")
    pytest.importorskip("tqdm")
    so.solve(game, x0, backend="ilq", info="feedback", starts=3, progress=True)
    err = capsys.readouterr().err
    assert "ilq solve:" in err and "/3 [" in err  # a bar of the three starts
    so.solve(game, x0, backend="ilq", info="feedback", starts=3, progress=False)
    assert capsys.readouterr() == ("", "")


def test_progress_must_be_a_bool_or_none() -> None:
    prob = get("appendix_b")
    with pytest.raises(GameError, match=r"progress \(whether a progress bar is shown\) "
                                        r"must be True or False, got 'yes'"):
        so.solve(prob.game, prob.x0, progress="yes")
    with pytest.raises(GameError, match="did you mean 'progress'"):
        so.solve(prob.game, prob.x0, progres=True)


def test_progress_bar_is_nothing_when_off() -> None:
    with progress_bar(3, "x", False) as bar:
        assert bar is None


@pytest.mark.casadi
def test_casadi_verbose_on_several_followers(capsys: pytest.CaptureFixture[str]) -> None:
    from test_followers_general import _unicycles

    game, x0, _ = _unicycles()
    so.solve(game, x0, backend="casadi", info="open_loop")
    assert capsys.readouterr() == ("", "")
    res = so.solve(game, x0, backend="casadi", info="open_loop", verbose=True)
    out = capsys.readouterr().out
    assert "This is Ipopt version" in out
    assert "casadi: the leader's KKT problem of the followers, by homotopy step" in out
    steps = [line.split() for line in out.splitlines()
             if len(line.split()) == 4 and line.split()[0].isdigit()]
    assert len(steps) == len(res.stats.extra["homotopy"])
