"""``stackopt reproduce`` end to end: every output file, bad input, kill / Ctrl-C and resume."""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from stackopt import plotting
from stackopt.cli import main
from stackopt.cli.reproduce import reproduce_cli
from stackopt.exceptions import GameError
from stackopt.montecarlo import INFOS, POLICIES, TAUS, TRUTHS
from stackopt.sweep import CHUNK_DIR

RUNS = 24  # default chunk size for 24 runs: 3, so 8 chunks

# The real CLI in a subprocess, its kernel slowed down so that it can be stopped mid-sweep.
SLOW_CLI = """
import sys, time
from stackopt import montecarlo
real = montecarlo.compute_chunk
def slow(config, runs, problem):
    time.sleep(0.3)
    return real(config, runs, problem)
montecarlo.compute_chunk = slow
from stackopt import plotting
from stackopt.cli import main
sys.exit(main(sys.argv[1:]))
"""

FIGURES = ("fig2_ol_lowest_cost.png", "fig3_ol_update_time.png",
           "fig3_ol_update_time_all_truths.png", "fig4_fb_lowest_cost.png",
           "fig5_fb_update_time.png", "fig5_fb_update_time_all_truths.png",
           "fig6_cost_excess.png")


def chunks(out: Path) -> dict[str, tuple[int, int]]:
    return {p.name: (p.stat().st_ino, p.stat().st_mtime_ns)
            for p in (out / CHUNK_DIR).glob("chunk_*.npz")}


def _no_figures(summary: object, out: object) -> list[str]:
    return []


@pytest.fixture(autouse=True)
def skip_drawing(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> None:
    """Drawing takes seconds; only the test of the output files (marked plot) draws."""
    if "plot" not in request.keywords:
        monkeypatch.setattr(plotting, "save_figures", _no_figures)


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    out = tmp_path_factory.mktemp("ref") / "out"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(plotting, "save_figures", _no_figures)
        assert main(["reproduce", "--out", str(out), "--runs", str(RUNS)]) == 0
    return (out / "runs.csv").read_bytes()


def start_slow(out: Path) -> subprocess.Popen[bytes]:
    env = {**os.environ, "MPLBACKEND": "Agg"}
    return subprocess.Popen([sys.executable, "-c", SLOW_CLI, "reproduce", "--out", str(out),
                             "--runs", str(RUNS)], env=env, stderr=subprocess.PIPE)


def wait_for_chunks(out: Path, proc: subprocess.Popen[bytes], count: int) -> None:
    deadline = time.monotonic() + 60
    while len(chunks(out)) < count:
        assert proc.poll() is None, "the sweep ended before it could be interrupted"
        assert time.monotonic() < deadline
        time.sleep(0.02)


def resume_and_compare(out: Path, before: dict[str, tuple[int, int]],
                       uninterrupted: bytes) -> None:
    assert 1 <= len(before) < 8  # stopped mid-sweep
    assert main(["reproduce", "--out", str(out), "--runs", str(RUNS)]) == 0
    after = chunks(out)
    assert len(after) == 8
    assert {k: after[k] for k in before} == before  # the written chunks were not recomputed
    # the log of both processes: no chunk written twice, and the resume wrote every chunk
    # the interrupted process had not (an interrupt between a chunk's rename and its log
    # line can drop that one line: the inode check above covers those chunks)
    written = [line.split()[-1] for line in (out / "sweep.log").read_text().splitlines()
               if "wrote chunk" in line]
    assert len(written) == len(set(written))
    missing = {"-".join(str(int(v)) for v in name[6:-4].split("_")) for name in after
               if name not in before}
    assert missing <= set(written) and len(missing) == 8 - len(before)
    assert (out / "runs.csv").read_bytes() == uninterrupted


@pytest.mark.plot
def test_reproduce_writes_every_file(tmp_path: Path, uninterrupted: bytes,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "all"
    assert main(["reproduce", "--out", str(out), "--runs", "5", "--seed", "3"]) == 0
    assert "5 runs in" in capsys.readouterr().out
    for name in ("runs.csv", "problem.json", "summary.json", "report.md", *FIGURES):
        assert (out / name).stat().st_size > 0, name
    rows = (out / "runs.csv").read_text().splitlines()
    assert len(rows) == 1 + 5 * len(INFOS) * len(TAUS) * len(TRUTHS) * len(POLICIES)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["config"]["seed"] == 3 and summary["runs"] == 5
    for info in INFOS:
        block = summary[info]
        assert set(block["lowest_cost_share"]) == set(TRUTHS)
        assert set(block["update_time"]) == {str(t) for t in TAUS}
        assert set(block["excess_cost_pct"]["A"]) == set(POLICIES)
        assert set(block["ties"]["1"]) == set(TRUTHS)
    problem = json.loads((out / "problem.json").read_text())
    assert {"dynamics", "leader", "followers", "estimator"} <= set(problem)
    report = (out / "report.md").read_text()
    verdicts = [line for line in report.splitlines()
                if line.startswith(("- **holds**", "- **does not hold**"))]
    assert len(verdicts) == len(summary["claims"]) == 6
    # the same command again: nothing recomputed, the same bytes
    before = chunks(out)
    csv = (out / "runs.csv").read_bytes()
    assert main(["reproduce", "--out", str(out), "--runs", "5", "--seed", "3"]) == 0
    assert chunks(out) == before and (out / "runs.csv").read_bytes() == csv


@pytest.mark.parametrize("argv, message", [
    (["--runs", "0"], "runs must be >= 1, got 0"),
    (["--runs", "-3"], "runs must be >= 1, got -3"),
    (["--executor", "spark"], "executor must be one of serial, processes, dask, got 'spark'"),
    (["--workers", "0"], "workers must be >= 1, got 0"),
    (["--workers", "2"], "workers is only used by the processes and dask executors, got "
                         "executor 'serial'"),
    (["--executor", "serial", "--scheduler", "tcp://127.0.0.1:1"],
     "scheduler is only used by the dask executor, got executor 'serial'"),
])
def test_bad_input_exits_2_with_one_line(tmp_path: Path, argv: list[str], message: str,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["reproduce", "--out", str(tmp_path / "o"), *argv]) == 2
    err = capsys.readouterr().err
    assert err == f"stackopt reproduce: error: {message}\n"
    assert not (tmp_path / "o").exists()


def test_reproduce_cli_reads_the_optional_options(tmp_path: Path) -> None:
    """--chunk-size, --taus and --no-progress, once cli.py has them (read with getattr)."""
    args = argparse.Namespace(out=str(tmp_path / "o"), runs=4, seed=0, executor="serial",
                              scheduler=None, workers=None, chunk_size=2, taus=[1, 25],
                              no_progress=True)
    with pytest.raises(GameError, match="tau 25 is outside 1..20"):
        reproduce_cli(args)
    args.taus = [1, 20]
    reproduce_cli(args)
    manifest = json.loads((tmp_path / "o" / "manifest.json").read_text())
    assert manifest["chunk_size"] == 2 and manifest["config"]["taus"] == [1, 20]


def test_a_folder_with_another_configuration_exits_2(tmp_path: Path, uninterrupted: bytes,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "o"
    assert main(["reproduce", "--out", str(out), "--runs", "3"]) == 0
    csv = (out / "runs.csv").read_bytes()
    capsys.readouterr()
    assert main(["reproduce", "--out", str(out), "--runs", "4"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert "holds a different configuration (runs: 3 there, 4 asked)" in err
    assert (out / "runs.csv").read_bytes() == csv


def test_a_folder_of_other_code_exits_2(tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    # `make run` after an edit of the kernel: the folder's chunks are stale, refuse to reuse
    out = tmp_path / "stale"
    assert main(["reproduce", "--out", str(out), "--runs", "3"]) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    manifest["code_version"]["sources_sha256"] = "0" * 64  # computed by other code
    (out / "manifest.json").write_text(json.dumps(manifest))
    csv = (out / "runs.csv").read_bytes()
    capsys.readouterr()
    assert main(["reproduce", "--out", str(out), "--runs", "3"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and repr(str(out)) in err
    assert "holds chunks computed by other code" in err and "sources sha256 000000000000" in err
    assert "use another --out or delete the folder to recompute" in err
    assert (out / "runs.csv").read_bytes() == csv


@pytest.mark.dask
def test_unreachable_scheduler_fails_fast(tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    tic = time.monotonic()
    assert main(["reproduce", "--out", str(tmp_path / "s"), "--runs", "2", "--executor", "dask",
                 "--scheduler", "tcp://127.0.0.1:1"]) == 2
    assert time.monotonic() - tic < 30  # the 5 s connect timeout, not dask's retries
    assert capsys.readouterr().err == ("stackopt reproduce: error: cannot reach the dask "
                                       "scheduler at 'tcp://127.0.0.1:1' within 5 s "
                                       "(OSError)\n")
    assert not (tmp_path / "s").exists()


def test_killed_process_resumes(tmp_path: Path, uninterrupted: bytes) -> None:
    out = tmp_path / "kill"
    proc = start_slow(out)
    wait_for_chunks(out, proc, 2)
    proc.kill()  # SIGKILL: no clean-up of any kind
    proc.wait(30)
    resume_and_compare(out, chunks(out), uninterrupted)


def test_ctrl_c_resumes(tmp_path: Path, uninterrupted: bytes) -> None:
    out = tmp_path / "sigint"
    proc = start_slow(out)
    wait_for_chunks(out, proc, 1)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 130
    assert b"interrupted; re-run the same command to resume" in err
    resume_and_compare(out, chunks(out), uninterrupted)
