"""``stackopt reproduce --problem NAME`` on a nonlinear game: outputs, resume, reproducibility."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pytest
from stackopt.problems import collision_unicycle as cu
from tolerances import ILQ, NONLINEAR_OL

import stackopt as so
from stackopt import plotting
from stackopt.cli import main
from stackopt.cli.reproduce import default_problem, study_problem, write_outputs
from stackopt.montecarlo import POLICIES, TRUTHS, ChunkResult, StudyConfig
from stackopt.sweep import CHUNK_DIR

pytestmark = pytest.mark.casadi

# The smallest study that still re-plans: T = 2, taus 1 (re-plan at t = 1) and 2 (never).
ARGS = ["--problem", "collision_unicycle", "--runs", "2", "--horizon", "2", "--taus", "1",
        "2", "--seed", "5", "--no-progress"]


def chunks(out: Path) -> dict[str, tuple[int, int]]:
    return {p.name: (p.stat().st_ino, p.stat().st_mtime_ns)
            for p in (out / CHUNK_DIR).glob("chunk_*.npz")}


@pytest.fixture(autouse=True)
def no_drawing(monkeypatch: pytest.MonkeyPatch) -> None:
    """Drawing takes seconds and is tested with the LQ study; the data files are tested here."""
    monkeypatch.setattr(plotting, "save_figures", lambda summary, out: [])


@pytest.fixture(scope="module")
def first(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("unicycle") / "a"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(plotting, "save_figures", lambda summary, out: [])
        assert main(["reproduce", "--out", str(out), *ARGS]) == 0
    return out


def test_the_outputs_of_a_nonlinear_study(first: Path) -> None:
    for name in ("runs.csv", "problem.json", "summary.json", "report.md", "manifest.json"):
        assert (first / name).stat().st_size > 0, name
    study = study_problem("collision_unicycle")
    rows = (first / "runs.csv").read_text().splitlines()
    infos = study.infos
    assert infos == ("open_loop", "feedback")
    assert len(rows) == 1 + 2 * len(infos) * 2 * len(TRUTHS) * len(POLICIES)
    header = rows[0].split(",")
    # no sigma column: a run draws only its initial state
    assert header[:2] == ["run", "x0_0"] and header[12] == "x0_11"
    problem = json.loads((first / "problem.json").read_text())
    assert problem["problem"] == "collision_unicycle"
    assert problem["solvers"] == {"open_loop": "casadi", "feedback": "ilq"}
    assert problem["infos"] == list(infos)
    summary = json.loads((first / "summary.json").read_text())
    assert summary["problem"] == "collision_unicycle"
    assert summary["config"]["horizon"] == 2 and summary["config"]["taus"] == [1, 2]
    assert summary["runs"] + len(summary["excluded_runs"]) == 2


def test_a_cell_is_the_play_it_names(first: Path) -> None:
    """The x0 of run 0 is the problem's sampler on default_rng([seed, 0]); with tau = T and
    the true belief the cell is one feedback solve of the game (another route than the
    study's re-planning simulation)."""
    rows = [line.split(",") for line in (first / "runs.csv").read_text().splitlines()[1:]]
    row = next(r for r in rows if r[0] == "0" and r[13:17] == ["feedback", "2", "A", "A"])
    x0 = cu.random_x0(np.random.default_rng([5, 0]))
    assert [float(v) for v in row[1:13]] == x0.tolist()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", so.InaccurateSolutionWarning)
        res = so.solve(cu.game("A", 2), x0, info="feedback")
    if res.status.ok:
        assert float(row[17]) == pytest.approx(res.leader_cost, rel=ILQ["belief_copy_rel"])
    else:  # the solver failed on this state: the study must not report a number for it
        assert row[17] == "nan"


def test_the_open_loop_cells_are_there_and_finite(first: Path) -> None:
    """Every open-loop cell of the tiny study is a number (no failed solve), and the cell
    with tau = T and the true model as the belief is one open-loop solve of the game."""
    rows = [line.split(",") for line in (first / "runs.csv").read_text().splitlines()[1:]]
    ol = [r for r in rows if r[13] == "open_loop"]
    assert len(ol) == 2 * 2 * len(TRUTHS) * len(POLICIES)
    assert all(np.isfinite(float(r[17])) for r in ol)
    row = next(r for r in ol if r[0] == "1" and r[14:17] == ["2", "T", "T"])
    x0 = cu.random_x0(np.random.default_rng([5, 1]))
    model = so.PlayerModel.from_quadratic(cu.follower_cost("T"), "follower")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", so.InaccurateSolutionWarning)
        res = so.solve(cu.game("T", 2), x0, info="open_loop", belief=model)
    assert res.status.ok
    assert float(row[17]) == pytest.approx(res.leader_cost, rel=NONLINEAR_OL["study_cell_rel"])


def test_resume_does_no_work_and_a_second_sweep_is_identical(
        first: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    before = chunks(first)
    csv = (first / "runs.csv").read_bytes()
    capsys.readouterr()
    assert main(["reproduce", "--out", str(first), *ARGS]) == 0
    assert "(0 of 2 chunks computed, 2 reused" in capsys.readouterr().out
    assert chunks(first) == before and (first / "runs.csv").read_bytes() == csv
    # the same seed in another folder, on two worker processes: the same bytes (the
    # problem pickles to spawned workers, and a run's numbers do not depend on where it ran)
    other = tmp_path / "b"
    assert main(["reproduce", "--out", str(other), *ARGS, "--executor", "processes",
                 "--workers", "2"]) == 0
    for name in ("runs.csv", "summary.json", "problem.json", "report.md"):
        assert (other / name).read_bytes() == (first / name).read_bytes(), name


@pytest.mark.parametrize("name, fault", [("nope", "is not a problem"),
                                         ("appendix_b", "defines no Sec. V study")])
def test_a_problem_without_a_study_exits_2_with_one_line(
        tmp_path: Path, name: str, fault: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["reproduce", "--out", str(tmp_path / "o"), "--problem", name]) == 2
    err = capsys.readouterr().err
    assert err == (f"stackopt reproduce: error: problem {name!r} {fault}; problems with a "
                   f"study: collision_avoidance, collision_unicycle\n")
    assert not (tmp_path / "o").exists()


def test_runs_with_a_failed_cell_are_left_out_of_the_summary(tmp_path: Path) -> None:
    """A NaN cell (a failed simulation) removes its run from every metric, and says so."""
    config = StudyConfig(runs=3, taus=(1, 20))
    rng = np.random.default_rng(0)
    cost = rng.uniform(1.0, 2.0, (3, 2, 2, len(TRUTHS), len(POLICIES)))
    cost[1, 1, 0, 2, 3] = np.nan
    res = ChunkResult(run=np.arange(3), sigma=np.full(3, 0.5), x0=np.zeros((3, 8)),
                      leader_cost=cost)
    summary = write_outputs(config, res, tmp_path, figures=False, problem=default_problem())
    assert summary["excluded_runs"] == [1] and summary["failed_cells"] == 1
    assert "are left out: runs 1." in (tmp_path / "report.md").read_text()
    kept = ChunkResult(run=np.array([0, 2]), sigma=np.full(2, 0.5), x0=np.zeros((2, 8)),
                       leader_cost=cost[[0, 2]])
    (tmp_path / "kept").mkdir()
    again = write_outputs(config, kept, tmp_path / "kept", figures=False,
                          problem=default_problem())
    assert summary["runs"] == again["runs"] == 2
    assert summary["feedback"] == again["feedback"]
    assert summary["open_loop"] == again["open_loop"]


def test_the_help_states_the_nonlinear_defaults_the_study_uses() -> None:
    from stackopt.cli import build_parser

    config = study_problem("collision_unicycle").config()
    assert (config.runs, config.horizon, config.taus) == (cu.STUDY_RUNS, cu.STUDY_HORIZON,
                                                          cu.STUDY_TAUS)
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    text = " ".join(sub.choices["reproduce"].format_help().split())  # type: ignore[attr-defined]
    assert f"{cu.STUDY_RUNS} for collision_unicycle" in text
    assert f"{cu.STUDY_HORIZON} for collision_unicycle" in text
    assert (f"{cu.STUDY_RUNS} runs at T = {cu.STUDY_HORIZON} with taus "
            f"{' '.join(map(str, cu.STUDY_TAUS))}") in text
    # a horizon without --taus: the default periods below it and the horizon itself
    assert study_problem("collision_unicycle").config(horizon=4).taus == (1, 2, 4)


def test_a_problem_restricts_its_information_structures() -> None:
    """``only`` picks the study's information structures; a wrong name is refused."""
    import dataclasses

    problem = cu.study_problem()
    assert problem.infos == ("open_loop", "feedback")
    assert problem.backends == ("casadi", "ilq")
    only = dataclasses.replace(problem, only=("feedback",))
    assert only.infos == ("feedback",) and only.backends == ("ilq",)
    with pytest.raises(so.GameError, match="only must name information structures"):
        dataclasses.replace(problem, only=("closed_loop",))
