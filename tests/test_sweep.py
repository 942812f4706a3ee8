"""The sweep: chunking, executors bit for bit, resume, folder safety, bad input."""

from __future__ import annotations

import io
import json
import os
import signal
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest

import stackopt
from stackopt import montecarlo, sweep
from stackopt.cli.reproduce import default_problem, reproduce
from stackopt.exceptions import GameError, StackoptError
from stackopt.montecarlo import ChunkResult, StudyConfig, StudyProblem
from stackopt.sweep import (
    CHUNK_DIR,
    CODE_MODULES,
    _progress_bar,
    chunk_bounds,
    chunk_path,
    default_chunk_size,
    run_sweep,
    runs_csv,
)

RUNS = 6
#: No bar, no PNGs (drawing them is tested where the files are the point).
QUIET = {"progress": False, "figures": False}


def fake_kernel(config: StudyConfig, runs: Sequence[int],
                problem: StudyProblem | None = None) -> ChunkResult:
    """Stand-in kernel: the real sampler, deterministic made-up costs (same signature)."""
    idx = np.asarray(runs, dtype=int)
    draws = [montecarlo.sample_run(config, int(r)) for r in idx]
    sigma = np.array([d[0] for d in draws])
    x0 = np.array([d[1] for d in draws])
    shape = (len(montecarlo.INFOS), len(config.taus), len(montecarlo.TRUTHS),
             len(montecarlo.POLICIES))
    base = np.arange(np.prod(shape), dtype=float).reshape(shape) % 7 + 1.0
    cost = base[None] * (1.0 + sigma[:, None, None, None, None]) + idx[:, None, None, None, None]
    return ChunkResult(run=idx, sigma=sigma, x0=x0, leader_cost=cost)


def slow_kernel(config: StudyConfig, runs: Sequence[int], problem: StudyProblem) -> ChunkResult:
    """The real kernel, slowed down so that a test can interrupt a sweep mid-way."""
    time.sleep(0.4)
    return montecarlo.compute_chunk(config, runs, problem)


class Interrupt:
    """A kernel that presses Ctrl-C after ``after`` chunks (serial executor only)."""

    def __init__(self, after: int) -> None:
        self.after, self.calls = after, 0

    def __call__(self, config: StudyConfig, runs: Sequence[int],
                 problem: StudyProblem) -> ChunkResult:
        if self.calls == self.after:
            raise KeyboardInterrupt
        self.calls += 1
        return montecarlo.compute_chunk(config, runs, problem)


@pytest.fixture(scope="module")
def serial_csv(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    out = tmp_path_factory.mktemp("serial") / "out"
    reproduce(out, runs=RUNS, chunk_size=2, **QUIET)
    return (out / "runs.csv").read_bytes()


def chunk_stats(out: Path) -> dict[str, tuple[int, int]]:
    return {p.name: (p.stat().st_ino, p.stat().st_mtime_ns)
            for p in (out / CHUNK_DIR).glob("chunk_*.npz")}


# ---------------------------------------------------------------------------- chunks


def test_chunk_bounds_cover_every_run_once() -> None:
    assert chunk_bounds(10, 4) == [(0, 4), (4, 8), (8, 10)]
    assert chunk_bounds(1, 100) == [(0, 1)]
    for runs in (1, 7, 100, 1000):
        for size in (1, 3, default_chunk_size(runs), runs + 5):
            covered = [r for a, b in chunk_bounds(runs, size) for r in range(a, b)]
            assert covered == list(range(runs))
    assert [default_chunk_size(n) for n in (1, 9, 40, 1000, 5000)] == [1, 1, 4, 100, 100]
    with pytest.raises(GameError, match="chunk_size must be >= 1"):
        chunk_bounds(5, 0)


def test_runs_csv_layout_and_exact_floats(tmp_path: Path) -> None:
    config = StudyConfig(runs=3, taus=(1, 20))
    res = fake_kernel(config, [0, 1, 2])
    lines = runs_csv(config, res).splitlines()
    assert lines[0] == ("run,sigma,x0_0,x0_1,x0_2,x0_3,x0_4,x0_5,x0_6,x0_7,info,tau,truth,"
                        "policy,leader_cost")
    assert len(lines) == 1 + 3 * 2 * 2 * 3 * 4
    # rows run by run, then info, tau, truth, policy: run 1, feedback, tau = 20, A, Ad
    row = lines[1 + 48 * 1 + 24 * 1 + 12 * 1 + 4 * 2 + 3].split(",")
    assert row[0] == "1" and row[10:14] == ["feedback", "20", "A", "Ad"]
    # every float reads back exactly
    assert float(row[14]) == res.leader_cost[1, 1, 1, 2, 3]
    assert float(row[1]) == res.sigma[1]
    assert [float(v) for v in row[2:10]] == res.x0[1].tolist()


# ---------------------------------------------------------------------------- executors


def test_serial_matches_the_kernel_and_chunking(tmp_path: Path, serial_csv: bytes) -> None:
    config = StudyConfig(runs=RUNS)
    res, stats = run_sweep(config, tmp_path / "a", chunk_size=5, progress=False,
                           problem=default_problem())
    direct = montecarlo.compute_chunk(config, list(range(RUNS)), default_problem())
    np.testing.assert_array_equal(res.leader_cost, direct.leader_cost)
    np.testing.assert_array_equal(res.run, np.arange(RUNS))
    assert stats["chunks"] == 2 and stats["computed"] == 2
    reproduce(tmp_path / "b", runs=RUNS, chunk_size=1, **QUIET)
    assert (tmp_path / "b" / "runs.csv").read_bytes() == serial_csv


def test_processes_equal_serial(tmp_path: Path, serial_csv: bytes) -> None:
    s = reproduce(tmp_path / "p", runs=RUNS, executor="processes", workers=2, chunk_size=3,
                  **QUIET)
    assert s["sweep"]["computed"] == 2
    assert (tmp_path / "p" / "runs.csv").read_bytes() == serial_csv


def spawned_workers() -> list[int]:
    """Pids of this process's multiprocessing spawn children (Linux /proc)."""
    pids = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat, cmd = (d / "stat").read_text(), (d / "cmdline").read_bytes()
        except OSError:
            continue
        if int(stat.rsplit(")", 1)[1].split()[1]) == os.getpid() and b"spawn_main" in cmd:
            pids.append(int(d.name))
    return pids


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs Linux /proc")
def test_processes_worker_killed_mid_sweep(tmp_path: Path, serial_csv: bytes) -> None:
    """A killed worker breaks the pool; its unfinished chunks go to a fresh pool."""
    out = tmp_path / "pk"
    killed: list[int] = []

    def killer() -> None:
        deadline = time.monotonic() + 60
        while not list((out / CHUNK_DIR).glob("chunk_*.npz")) and time.monotonic() < deadline:
            time.sleep(0.02)
        killed.append(len(list((out / CHUNK_DIR).glob("chunk_*.npz"))))
        os.kill(spawned_workers()[0], signal.SIGKILL)

    thread = threading.Thread(target=killer)
    thread.start()
    with pytest.warns(UserWarning, match="a worker process died; resubmitting"):
        s = reproduce(out, runs=RUNS, executor="processes", workers=2, chunk_size=1,
                      kernel=slow_kernel, **QUIET)
    thread.join(10)
    assert 1 <= killed[0] < RUNS  # killed mid-sweep
    assert s["sweep"]["computed"] == RUNS
    assert (out / "runs.csv").read_bytes() == serial_csv


@pytest.mark.dask
def test_dask_local_cluster_equals_serial(tmp_path: Path, serial_csv: bytes) -> None:
    s = reproduce(tmp_path / "d", runs=RUNS, executor="dask", workers=2, chunk_size=1,
                  progress=False)
    assert s["sweep"]["computed"] == RUNS
    assert (tmp_path / "d" / "runs.csv").read_bytes() == serial_csv
    for name in ("summary.json", "report.md", "problem.json", "fig6_cost_excess.png"):
        assert (tmp_path / "d" / name).exists()


@pytest.mark.dask
def test_dask_worker_killed_mid_sweep(tmp_path: Path, serial_csv: bytes) -> None:
    """Kill one LocalCluster worker process while chunks run: dask reschedules its task."""
    import logging

    from distributed import Client, LocalCluster

    out = tmp_path / "k"
    errors: list[BaseException] = []

    def sweep(address: str) -> None:
        try:
            reproduce(out, runs=RUNS, executor="dask", scheduler=address, chunk_size=1,
                      **QUIET, kernel=slow_kernel)
        except BaseException as exc:  # re-raised in the test thread
            errors.append(exc)

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=None, silence_logs=logging.ERROR) as cluster, \
            Client(cluster) as client:
        pids = list(client.run(os.getpid).values())
        thread = threading.Thread(target=sweep, args=(cluster.scheduler_address,))
        thread.start()
        deadline = time.monotonic() + 60
        while not list((out / CHUNK_DIR).glob("chunk_*.npz")) and time.monotonic() < deadline:
            time.sleep(0.02)
        done_at_kill = len(list((out / CHUNK_DIR).glob("chunk_*.npz")))
        os.kill(pids[0], signal.SIGKILL)
        thread.join(120)
    assert not errors, errors
    assert 1 <= done_at_kill < RUNS  # the worker died mid-sweep
    assert (out / "runs.csv").read_bytes() == serial_csv


# ---------------------------------------------------------------------------- resume


def test_interrupted_sweep_resumes_without_recomputing(tmp_path: Path,
                                                       serial_csv: bytes) -> None:
    out = tmp_path / "r"
    with pytest.raises(KeyboardInterrupt):
        reproduce(out, runs=RUNS, chunk_size=2, **QUIET, kernel=Interrupt(after=2))
    before = chunk_stats(out)
    assert len(before) == 2 and not (out / "runs.csv").exists()
    s = reproduce(out, runs=RUNS, **QUIET)  # keeps the folder's chunk size 2
    assert (s["sweep"]["reused"], s["sweep"]["computed"]) == (2, 1)
    after = chunk_stats(out)
    assert {k: after[k] for k in before} == before  # same inode, same mtime: not rewritten
    assert (out / "runs.csv").read_bytes() == serial_csv
    # a complete folder re-run recomputes nothing and rewrites the same outputs
    s = reproduce(out, runs=RUNS, **QUIET)
    assert (s["sweep"]["reused"], s["sweep"]["computed"]) == (3, 0)
    assert chunk_stats(out) == after


def test_resume_with_another_chunk_size_keeps_the_folders(tmp_path: Path,
                                                          serial_csv: bytes) -> None:
    out = tmp_path / "c"
    with pytest.raises(KeyboardInterrupt):
        reproduce(out, runs=RUNS, chunk_size=3, **QUIET, kernel=Interrupt(after=1))
    with pytest.warns(UserWarning, match="chunk_size 3"):
        s = reproduce(out, runs=RUNS, chunk_size=4, **QUIET)
    assert s["sweep"]["chunk_size"] == 3 and s["sweep"]["reused"] == 1
    assert (out / "runs.csv").read_bytes() == serial_csv


def test_stale_temporary_files_are_ignored(tmp_path: Path, serial_csv: bytes) -> None:
    out = tmp_path / "t"
    with pytest.raises(KeyboardInterrupt):
        reproduce(out, runs=RUNS, chunk_size=2, **QUIET, kernel=Interrupt(after=1))
    # what a process killed mid-write leaves: a temporary file, never a partial chunk
    (out / CHUNK_DIR / ".chunk_0000002_0000004.npz.999.tmp").write_bytes(b"partial")
    s = reproduce(out, runs=RUNS, **QUIET)
    assert s["sweep"]["computed"] == 2
    assert (out / "runs.csv").read_bytes() == serial_csv
    assert not list((out / CHUNK_DIR).glob(".*.tmp"))


def test_a_foreign_chunk_is_refused(tmp_path: Path) -> None:
    out = tmp_path / "f"
    reproduce(out, runs=4, chunk_size=2, **QUIET, kernel=fake_kernel)
    wrong = fake_kernel(StudyConfig(runs=4), [0, 1, 2])  # three runs where two belong
    np.savez(chunk_path(out, 0, 2), run=wrong.run, sigma=wrong.sigma, x0=wrong.x0,
             leader_cost=wrong.leader_cost)
    with pytest.raises(StackoptError, match="does not hold runs 0..1"):
        reproduce(out, runs=4, **QUIET, kernel=fake_kernel)


def test_an_unreadable_chunk_is_named(tmp_path: Path) -> None:
    out = tmp_path / "u"
    reproduce(out, runs=4, chunk_size=2, kernel=fake_kernel, **QUIET)
    chunk_path(out, 2, 4).write_bytes(b"not a zip file")
    with pytest.raises(StackoptError, match="chunk_0000002_0000004.npz is unreadable"):
        reproduce(out, runs=4, kernel=fake_kernel, **QUIET)


def test_progress_bar_only_on_a_terminal(monkeypatch: pytest.MonkeyPatch) -> None:
    class Terminal(io.StringIO):
        def isatty(self) -> bool:
            return True

    assert _progress_bar(10, 0, True) is None  # pytest's stderr is not a terminal
    term = Terminal()
    monkeypatch.setattr(sys, "stderr", term)
    assert _progress_bar(10, 0, False) is None  # asked not to
    bar = _progress_bar(10, 4, True)
    assert bar is not None
    bar.update(6)
    bar.close()
    assert "10/10" in term.getvalue()


# ---------------------------------------------------------------------------- folder safety


def test_a_different_configuration_is_never_overwritten(tmp_path: Path) -> None:
    out = tmp_path / "x"
    reproduce(out, runs=4, chunk_size=2, **QUIET, kernel=fake_kernel)
    manifest = (out / "manifest.json").read_bytes()
    csv = (out / "runs.csv").read_bytes()
    for kwargs, what in (({"runs": 5}, "runs: 4 there, 5 asked"),
                         ({"runs": 4, "seed": 1}, "seed: 0 there, 1 asked")):
        with pytest.raises(GameError, match=what) as err:
            reproduce(out, **QUIET, kernel=fake_kernel, **kwargs)
        assert "\n" not in str(err.value)
    assert (out / "manifest.json").read_bytes() == manifest
    assert (out / "runs.csv").read_bytes() == csv
    assert json.loads(manifest)["config"] == json.loads(json.dumps(StudyConfig(4).to_dict()))


def test_a_changed_problem_definition_is_refused(tmp_path: Path,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "pd"
    reproduce(out, runs=2, kernel=fake_kernel, **QUIET)
    real = montecarlo.problem_description

    def changed(config: StudyConfig, problem: StudyProblem) -> dict:
        return {**real(config, problem), "estimator": {"temperature": 2.0}}

    monkeypatch.setattr(montecarlo, "problem_description", changed)
    with pytest.raises(GameError, match="holds results of another problem definition"):
        reproduce(out, runs=2, kernel=fake_kernel, **QUIET)


PROBLEM_MODULE = """
from stackopt.problems.collision_avoidance import dynamics as _dynamics


def dynamics(sigma):
    return _dynamics(sigma)
"""


def test_chunks_of_other_code_are_refused(tmp_path: Path,
                                          monkeypatch: pytest.MonkeyPatch) -> None:
    # A problem whose dynamics live in a module of our own, so that the test can change
    # the source of a module the numbers depend on, as an edit of the kernel would.
    import dataclasses
    import importlib

    monkeypatch.syspath_prepend(str(tmp_path))
    source = tmp_path / "stackopt_test_problem_mod.py"
    source.write_text(PROBLEM_MODULE)
    module = importlib.import_module("stackopt_test_problem_mod")
    problem = dataclasses.replace(default_problem(), dynamics=module.dynamics)
    out = tmp_path / "cv"
    reproduce(out, runs=4, chunk_size=2, kernel=fake_kernel, problem=problem, **QUIET)
    stored = json.loads((out / "manifest.json").read_text())["code_version"]
    assert stored["modules"] == [*CODE_MODULES, "stackopt_test_problem_mod"]
    assert stored["stackopt"] == stackopt.__version__
    # the same code resumes (nothing to recompute)
    s = reproduce(out, runs=4, kernel=fake_kernel, problem=problem, **QUIET)
    assert s["sweep"]["computed"] == 0
    manifest = (out / "manifest.json").read_bytes()
    csv = (out / "runs.csv").read_bytes()
    source.write_text(PROBLEM_MODULE + "# a changed line\n")
    # this process still runs the code it imported: its fingerprint has not changed
    assert reproduce(out, runs=4, kernel=fake_kernel, problem=problem,
                     **QUIET)["sweep"]["reused"] == 2
    # the next process (a fingerprint is taken once per process, of the code it runs)
    monkeypatch.delitem(sweep._DIGESTS, "stackopt_test_problem_mod")
    with pytest.raises(GameError) as err:
        reproduce(out, runs=4, kernel=fake_kernel, problem=problem, **QUIET)
    message = str(err.value)
    assert "\n" not in message and repr(str(out)) in message
    assert "computed by other code" in message and "stackopt_test_problem_mod" in message
    assert "use another --out or delete the folder" in message
    assert (out / "manifest.json").read_bytes() == manifest  # nothing touched
    assert (out / "runs.csv").read_bytes() == csv
    source.write_text(PROBLEM_MODULE)  # the code it was computed with: resumes again
    monkeypatch.delitem(sweep._DIGESTS, "stackopt_test_problem_mod")
    assert reproduce(out, runs=4, kernel=fake_kernel, problem=problem,
                     **QUIET)["sweep"]["reused"] == 2


def test_another_version_or_an_unversioned_folder_is_refused(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "v"
    reproduce(out, runs=2, kernel=fake_kernel, **QUIET)
    monkeypatch.setattr(stackopt, "__version__", "99.0")
    with pytest.raises(GameError, match=r"other code \(stackopt 0\.1\.0 there, 99\.0 now"):
        reproduce(out, runs=2, kernel=fake_kernel, **QUIET)
    monkeypatch.undo()
    # a folder written before code versions were recorded: its chunks' code is unknown
    manifest = json.loads((out / "manifest.json").read_text())
    del manifest["code_version"]
    (out / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(GameError, match="no code version recorded there"):
        reproduce(out, runs=2, kernel=fake_kernel, **QUIET)


def test_a_folder_that_is_not_a_sweep_is_refused(tmp_path: Path) -> None:
    out = tmp_path / "y"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    with pytest.raises(GameError, match="not empty and holds no sweep manifest"):
        reproduce(out, runs=2, **QUIET, kernel=fake_kernel)
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]
    (tmp_path / "file").write_text("")
    with pytest.raises(GameError, match="is an existing file"):
        reproduce(tmp_path / "file", runs=2, **QUIET, kernel=fake_kernel)


# ---------------------------------------------------------------------------- bad input


@pytest.mark.parametrize("kwargs, message", [
    ({"runs": 0}, "runs must be >= 1, got 0"),
    ({"taus": (1, 25)}, "tau 25 is outside 1..20"),
    ({"taus": (0,)}, "tau 0 is outside 1..20"),
    ({"executor": "threads"}, "executor must be one of serial, processes, dask, got 'threads'"),
    ({"workers": 0}, "workers must be >= 1, got 0"),
    ({"chunk_size": 0}, "chunk_size must be >= 1, got 0"),
    ({"scheduler": "tcp://127.0.0.1:1"}, "scheduler is only used by the dask executor"),
    ({"workers": 2}, "workers is only used by the processes and dask executors, got executor "
                     "'serial'"),
    ({"executor": "dask", "scheduler": "tcp://127.0.0.1:1", "workers": 2},
     "workers sizes a dask LocalCluster and is not used with a scheduler"),
])
def test_bad_input_is_one_clear_line(tmp_path: Path, kwargs: dict, message: str) -> None:
    args = {"runs": 3, "progress": False, "kernel": fake_kernel, **kwargs}
    with pytest.raises(GameError) as err:
        reproduce(tmp_path / "bad", **args)
    assert message in str(err.value) and "\n" not in str(err.value)
    assert not (tmp_path / "bad").exists()
