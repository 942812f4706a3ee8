"""The Monte Carlo sweep of Sec. V: chunked, resumable, on serial / processes / dask executors.

A sweep of ``N`` runs is cut into chunks ``[0, c), [c, 2c), ...`` whose
boundaries depend only on ``(N, c)``. Each chunk is computed by the problem's
kernel (:func:`stackopt.montecarlo.compute_chunk` for the LQ study; per-run
independent: a run's numbers do not depend on which runs share its chunk) and
written to ``DIR/chunks/`` as soon
as it completes, atomically (temporary file, fsync, rename). ``DIR/manifest.json``
holds the configuration fingerprint
(:meth:`StudyConfig.to_dict <stackopt.montecarlo.StudyConfig.to_dict>`), a digest of
the problem definition (its ``describe(config)``, problem.json: the
dynamics, every cost matrix, the solvers, the estimator settings), the code version that
computed the chunks (:func:`code_version`: ``stackopt.__version__`` and a
SHA-256 of the source of the modules that determine the numbers) and the
chunk size, so that

* an interrupted sweep (Ctrl-C, a killed process) re-run with the same command
  recomputes only the missing chunks, and loses or duplicates no run (the full
  arrays are assembled by run index, and only the driver writes chunks);
* a killed worker does not stop the sweep: dask reschedules its tasks, the
  processes executor resubmits the unfinished chunks to a fresh pool;
* a resume asked with another chunk size keeps the manifest's chunk size (the
  chunk boundaries of a folder never change; a warning says so);
* a folder that holds a different configuration or problem definition, chunks
  computed by other code (a changed kernel, estimator or problem module: its
  chunks would be stale), or files that are not a sweep, is never overwritten
  nor resumed: a one-line :class:`~stackopt.GameError` naming the folder.

The game is a :class:`~stackopt.montecarlo.StudyProblem` (the LQ study, its
batched closed-form kernel) or a :class:`~stackopt.study.GeneralStudyProblem`
(any game, a :func:`~stackopt.simulate_periodic` per cell, the information
structures its installed backends accept), always given by the caller: the
library never imports an example problem (:mod:`stackopt.cli.reproduce` finds
one by name, the paper's by default, and writes the outputs: ``runs.csv``,
``problem.json``, ``summary.json``, the figures and ``report.md``).

One sweep writes to a folder at a time.
"""

from __future__ import annotations

import json
import operator
import os
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np

from . import _moved
from .exceptions import GameError, StackoptError
from .executors import AnyProblem, Kernel, check_executor, make_executor
from .montecarlo import (
    CODE_MODULES,
    INFOS,
    POLICIES,
    TRUTHS,
    ChunkResult,
    StudyConfig,
)
from .study import CODE_MODULES as GENERAL_CODE_MODULES

#: Largest default chunk (runs); the default aims at about 10 chunks a sweep.
MAX_DEFAULT_CHUNK = 100
MANIFEST = "manifest.json"
CHUNK_DIR = "chunks"
_FORMAT = 1


#: SHA-256 of each fingerprinted module's source file, taken once per process: for the
#: library modules loaded when this module is imported, then; for the others (the general
#: study's, which the LQ study never loads) and a problem's module at their first sweep,
#: which imports them. So the fingerprint describes the code this process RUNS, even if a
#: file is edited afterwards (an interactive session that has not reloaded it).
_DIGESTS: dict[str, str] = {}


def _source_digest(name: str) -> str:
    import hashlib
    import importlib

    if name not in _DIGESTS:
        source = getattr(importlib.import_module(name), "__file__", None)
        if source is None:
            raise StackoptError(f"cannot fingerprint the code of a sweep: module {name} has "
                                "no source file")
        _DIGESTS[name] = hashlib.sha256(Path(source).read_bytes()).hexdigest()
    return _DIGESTS[name]


for _name in (*CODE_MODULES, *GENERAL_CODE_MODULES):
    if _name in sys.modules:
        _source_digest(_name)


def code_version(problem: AnyProblem) -> dict[str, Any]:
    """The version of the code that computes a sweep's numbers (stored in the manifest).

    Parameters
    ----------
    problem : StudyProblem or GeneralStudyProblem
        Its :meth:`~stackopt.montecarlo.StudyProblem.code_modules` are fingerprinted
        (for the LQ study :data:`~stackopt.study.CODE_MODULES` and the module of its dynamics).

    Returns
    -------
    dict
        ``{"stackopt": __version__, "modules": [...], "sources_sha256": hex}``: one
        SHA-256 over each module's name and the digest of its source file, in order.

    Raises
    ------
    StackoptError
        If a module has no source file to fingerprint.
    """
    import hashlib

    import stackopt

    names = problem.code_modules()
    text = "\n".join(f"{name} {_source_digest(name)}" for name in names)
    return {"stackopt": stackopt.__version__, "modules": names,
            "sources_sha256": hashlib.sha256(text.encode()).hexdigest()}


def default_chunk_size(runs: int) -> int:
    """About ten chunks a sweep, at most :data:`MAX_DEFAULT_CHUNK` runs each.

    Parameters
    ----------
    runs : int

    Returns
    -------
    int
    """
    return max(1, min(MAX_DEFAULT_CHUNK, -(-runs // 10)))


def chunk_bounds(runs: int, chunk_size: int) -> list[tuple[int, int]]:
    """The chunks ``[start, stop)`` of a sweep: a function of ``(runs, chunk_size)`` only.

    Parameters
    ----------
    runs, chunk_size : int
        Both >= 1.

    Returns
    -------
    list of (int, int)

    Raises
    ------
    GameError
        If ``runs`` or ``chunk_size`` is below 1.
    """
    if runs < 1:
        raise GameError(f"runs must be >= 1, got {runs}")
    if chunk_size < 1:
        raise GameError(f"chunk_size must be >= 1, got {chunk_size}")
    return [(a, min(a + chunk_size, runs)) for a in range(0, runs, chunk_size)]


def chunk_path(out: Path, start: int, stop: int) -> Path:
    """Where chunk ``[start, stop)`` lives in the output folder.

    Parameters
    ----------
    out : Path
        The output folder.
    start, stop : int
        The chunk's runs ``start .. stop - 1``.

    Returns
    -------
    Path
    """
    return out / CHUNK_DIR / f"chunk_{start:07d}_{stop:07d}.npz"


# --------------------------------------------------------------------------- files


def sync_folder(path: Path) -> None:
    """Make the renames into the folder ``path`` durable (an fsync of the folder)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write(path: Path, write: Callable[[IO[bytes]], object], *,
                 sync: bool = True) -> None:
    """Write ``path`` all or nothing: a temporary file, fsync, rename, fsync the folder.

    Parameters
    ----------
    path : Path
    write : callable
        ``write(fh)`` writes the content to the open binary file ``fh``.
    sync : bool
        fsync the folder after the rename.  A caller that writes several files
        into one folder may sync it once after the last (:func:`sync_folder`):
        the file's own fsync comes before the rename, so a file under its final
        name is always complete, and a rename lost to a crash before the
        folder's sync only leaves the file missing (a resumed sweep recomputes
        a missing chunk).
    """
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    if sync:
        sync_folder(path.parent)


def write_text(path: Path, text: str, *, sync: bool = True) -> None:
    """Write ``text`` to ``path`` atomically (:func:`atomic_write`)."""
    atomic_write(path, lambda fh: fh.write(text.encode()), sync=sync)


def _json_safe(obj: Any) -> Any:
    """Round-trip through JSON so tuples and lists compare equal."""
    return json.loads(json.dumps(obj))


def save_chunk(out: Path, start: int, stop: int, res: ChunkResult, *,
               sync: bool = True) -> None:
    """Write one computed chunk atomically.

    Parameters
    ----------
    out, start, stop
        As for :func:`chunk_path`.
    res : ChunkResult
        Its runs must be ``start .. stop - 1``.
    sync : bool
        As for :func:`atomic_write`.
    """
    def write(fh: IO[bytes]) -> None:
        np.savez(fh, run=res.run, sigma=res.sigma, x0=res.x0, leader_cost=res.leader_cost)

    atomic_write(chunk_path(out, start, stop), write, sync=sync)


def load_chunk(out: Path, start: int, stop: int, config: StudyConfig,
               infos: Sequence[str] = INFOS) -> ChunkResult:
    """Read chunk ``[start, stop)`` back and check it is the chunk it claims to be.

    Parameters
    ----------
    out, start, stop
        As for :func:`chunk_path`.
    config : StudyConfig
        Gives the expected cost shape, with ``infos``.
    infos : sequence of str
        The information structures of the problem (default both).

    Returns
    -------
    ChunkResult

    Raises
    ------
    StackoptError
        If the file is unreadable or holds other runs or another shape (one line, saying to
        delete it).
    """
    path = chunk_path(out, start, stop)
    try:
        with np.load(path) as data:
            res = ChunkResult(run=data["run"], sigma=data["sigma"], x0=data["x0"],
                              leader_cost=data["leader_cost"])
    except Exception as exc:  # zipfile.BadZipFile, KeyError, ValueError, OSError
        raise StackoptError(f"{path} is unreadable ({exc.__class__.__name__}); delete it to "
                            f"recompute that chunk") from None
    _check_chunk(res, start, stop, config, str(path), infos)
    return res


def _check_chunk(res: ChunkResult, start: int, stop: int, config: StudyConfig,
                 where: str, infos: Sequence[str]) -> None:
    shape = (stop - start, len(infos), len(config.taus), len(TRUTHS), len(POLICIES))
    if (not np.array_equal(res.run, np.arange(start, stop)) or res.leader_cost.shape != shape
            or res.sigma.shape != (stop - start,) or res.x0.shape[0] != stop - start):
        raise StackoptError(f"{where} does not hold runs {start}..{stop - 1} with cost shape "
                            f"{shape}; delete it to recompute that chunk")


# --------------------------------------------------------------------------- output folder


def _describe_difference(old: dict[str, Any], new: dict[str, Any]) -> str:
    keys = sorted(set(old) | set(new))
    diff = [f"{k}: {old.get(k)!r} there, {new.get(k)!r} asked" for k in keys
            if old.get(k) != new.get(k)]
    return "; ".join(diff) if diff else "format differs"


def _describe_code(old: Any, new: dict[str, Any]) -> str:
    if not isinstance(old, dict):
        return "no code version recorded there"
    return (f"stackopt {old.get('stackopt')} there, {new['stackopt']} now; sources sha256 "
            f"{str(old.get('sources_sha256'))[:12]} there, {new['sources_sha256'][:12]} now, "
            f"of {', '.join(new['modules'])}")


def prepare_folder(out: Path, config: StudyConfig, chunk_size: int | None,
                   problem: AnyProblem) -> tuple[int, bool]:
    """Check ``out`` can hold this sweep; return ``(chunk_size, manifest_exists)``.

    Reads only; nothing is written (an unreachable scheduler must not leave a folder).

    Parameters
    ----------
    out : Path
        The output folder.
    config : StudyConfig
    chunk_size : int or None
        The chunk size asked (None: the default, or the folder's own on a resume).
    problem : StudyProblem or GeneralStudyProblem

    Returns
    -------
    chunk_size : int
        The one to use (a resumed folder keeps its own, with a warning if another was asked).
    manifest_exists : bool
        True when resuming.

    Raises
    ------
    GameError
        ``out`` is a file, holds a different configuration, problem definition or code
        version, or is a non-empty folder that is not a sweep.
    """
    fingerprint = _json_safe(config.to_dict())
    if out.exists() and not out.is_dir():
        raise GameError(f"output folder {str(out)!r} is an existing file")
    manifest = out / MANIFEST
    if manifest.exists():
        try:
            stored = json.loads(manifest.read_text())
            old_config, old_chunk = stored["config"], int(stored["chunk_size"])
        except (ValueError, KeyError, TypeError) as exc:
            raise GameError(f"output folder {str(out)!r} has an unreadable {MANIFEST} "
                            f"({exc.__class__.__name__}); use another --out") from None
        if old_config != fingerprint:
            raise GameError(f"output folder {str(out)!r} holds a different configuration ("
                            f"{_describe_difference(old_config, fingerprint)}); use another "
                            f"--out or delete the folder")
        if stored.get("problem_sha256") != problem_digest(config, problem):
            raise GameError(f"output folder {str(out)!r} holds results of another problem "
                            f"definition (cost matrices or estimator settings changed since); "
                            f"use another --out or delete the folder")
        code = _json_safe(code_version(problem))
        if stored.get("code_version") != code:
            raise GameError(f"output folder {str(out)!r} holds chunks computed by other code "
                            f"({_describe_code(stored.get('code_version'), code)}), which "
                            f"would be stale; use another --out or delete the folder to "
                            f"recompute")
        if chunk_size is not None and chunk_size != old_chunk:
            warnings.warn(f"{out} was started with chunk_size {old_chunk}; resuming with it "
                          f"(not {chunk_size}) so that no chunk is recomputed", stacklevel=3)
        return old_chunk, True
    if out.exists() and any(out.iterdir()):
        raise GameError(f"output folder {str(out)!r} is not empty and holds no sweep "
                        f"{MANIFEST}; use a new or empty folder")
    size = default_chunk_size(config.runs) if chunk_size is None else chunk_size
    chunk_bounds(config.runs, size)  # validates chunk_size
    return size, False


def problem_digest(config: StudyConfig, problem: AnyProblem) -> str:
    """SHA-256 of the problem definition as JSON (what the costs depend on besides config).

    Parameters
    ----------
    config : StudyConfig
        The study settings (part of the description).
    problem : StudyProblem or GeneralStudyProblem
        The game whose matrices are described.

    Returns
    -------
    str
        Hex digest of the problem's ``describe(config)`` (problem.json, sorted keys).
    """
    import hashlib

    text = json.dumps(problem.describe(config), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


def _write_manifest(out: Path, config: StudyConfig, chunk_size: int,
                    problem: AnyProblem) -> None:
    # The manifest first: a folder never holds sweep files without one.
    out.mkdir(parents=True, exist_ok=True)
    write_text(out / MANIFEST, json.dumps(
        {"stackopt_sweep": _FORMAT, "config": config.to_dict(), "chunk_size": chunk_size,
         "problem_sha256": problem_digest(config, problem),
         "code_version": code_version(problem)}, indent=2) + "\n")
    (out / CHUNK_DIR).mkdir(exist_ok=True)


def log(out: Path, message: str) -> None:
    """Append one line to DIR/sweep.log (what was computed when; not an output)."""
    stamp = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime())
    with open(out / "sweep.log", "a") as fh:
        fh.write(f"{stamp} pid {os.getpid()} {message}\n")


# --------------------------------------------------------------------------- executors


# --------------------------------------------------------------------------- the sweep


def _progress_bar(total: int, initial: int, enabled: bool) -> Any:
    if not (enabled and sys.stderr.isatty()):
        return None
    try:
        from tqdm import tqdm
    except ImportError:  # tqdm is the optional "progress" extra
        return None
    return tqdm(total=total, initial=initial, unit="run", desc="stackopt reproduce")


def run_sweep(config: StudyConfig, out: str | os.PathLike[str], *, executor: str = "serial",
              scheduler: str | None = None, workers: int | None = None,
              chunk_size: int | None = None, progress: bool = True,
              kernel: Kernel | None = None,
              problem: AnyProblem) -> tuple[ChunkResult, dict[str, Any]]:
    """Compute every chunk of the sweep not yet in ``out``; return the full result.

    Parameters
    ----------
    config : StudyConfig
    out : path
        Output folder (created; resumed when it holds the same configuration).
    executor : {"serial", "processes", "dask"}
    scheduler : str, optional
        dask scheduler address; without it a LocalCluster of ``workers`` processes.
    workers : int, optional
        Worker processes (processes, LocalCluster). Default: the CPU count (dask: <= 4).
        An error with serial or with a scheduler (that cluster has its own workers).
    chunk_size : int, optional
        Runs a chunk; default :func:`default_chunk_size`. A resumed folder keeps its own.
    progress : bool
        Show a tqdm bar (only on a terminal).
    kernel : callable, optional
        ``kernel(config, runs, problem) -> ChunkResult``; default the problem's own
        (``problem.kernel()``). Must be picklable for processes/dask.
    problem : StudyProblem or GeneralStudyProblem
        The game (:func:`stackopt.cli.reproduce.study_problem` finds one by name).

    Returns
    -------
    result : ChunkResult
        All runs, in run order.
    stats : dict
        ``chunks``, ``reused``, ``computed``, ``chunk_size``, ``executor``, ``seconds``.
    """
    check_executor(executor, scheduler, workers)
    path = Path(out)
    size, resumed = prepare_folder(path, config, chunk_size, problem)
    bounds = chunk_bounds(config.runs, size)
    if resumed:
        # Left by a process killed mid-write; never a chunk (one sweep per folder at a time).
        for stale in (path / CHUNK_DIR).glob(".*.tmp"):
            stale.unlink()
    todo = [(a, b) for a, b in bounds if not (resumed and chunk_path(path, a, b).exists())]
    tic = time.perf_counter()
    if todo:
        with make_executor(executor, scheduler, workers) as ex:
            _write_manifest(path, config, size, problem)
            log(path, f"{executor}: {len(todo)} of {len(bounds)} chunks to compute")
            bar = _progress_bar(config.runs, config.runs - sum(b - a for a, b in todo),
                                progress)
            try:
                for a, b, res in ex.map(kernel, config, problem, todo):
                    _check_chunk(res, a, b, config, f"kernel result for runs {a}..{b - 1}",
                                 problem.infos)
                    # the folder is synced once, below (a rename lost before that is a
                    # missing chunk, recomputed on resume)
                    save_chunk(path, a, b, res, sync=False)
                    log(path, f"wrote chunk {a}-{b}")
                    if bar is not None:
                        bar.update(b - a)
            finally:
                if bar is not None:
                    bar.close()
                sync_folder(path / CHUNK_DIR)
    parts = [load_chunk(path, a, b, config, problem.infos) for a, b in bounds]
    full = ChunkResult(run=np.concatenate([p.run for p in parts]),
                       sigma=np.concatenate([p.sigma for p in parts]),
                       x0=np.concatenate([p.x0 for p in parts]),
                       leader_cost=np.concatenate([p.leader_cost for p in parts]))
    stats = {"chunks": len(bounds), "reused": len(bounds) - len(todo), "computed": len(todo),
             "chunk_size": size, "executor": executor,
             "seconds": time.perf_counter() - tic}
    return full, stats


def runs_csv(config: StudyConfig, res: ChunkResult, infos: Sequence[str] = INFOS,
             parameter: str | None = "sigma") -> str:
    """runs.csv: one row per run x info x tau x truth x policy, floats as exact ``repr``.

    Parameters
    ----------
    config : StudyConfig
    res : ChunkResult
        The runs, in run order.
    infos : sequence of str
        The information structures of the cost axis (default both).
    parameter : str or None
        Name of the run's scalar parameter column (``res.sigma``); None: no such column.

    Returns
    -------
    str
        Columns ``run, sigma, x0_0 .. x0_{n-1}, info, tau, truth, policy, leader_cost``
        (without ``sigma`` when ``parameter`` is None).
    """
    n = res.x0.shape[1]
    head = ["run", *([parameter] if parameter else []), *(f"x0_{j}" for j in range(n))]
    header = ",".join([*head, "info", "tau", "truth", "policy", "leader_cost"])
    labels = [f"{info},{tau},{truth},{policy}," for info in infos for tau in config.taus
              for truth in TRUTHS for policy in POLICIES]
    parts = [header]
    sigma, x0 = res.sigma.tolist(), res.x0.tolist()
    costs = res.leader_cost.reshape(len(res.run), -1).tolist()
    for r, run in enumerate(res.run.tolist()):
        first = [str(run), *([repr(sigma[r])] if parameter else [])]
        prefix = ",".join([*first, *map(repr, x0[r])]) + ","
        # a run's rows in one join (map, no per-row Python frame: 120,000 rows a study)
        parts.append("\n".join(map(operator.add, [prefix + lab for lab in labels],
                                    map(repr, costs[r]))))
    return "\n".join(parts) + "\n"


def __getattr__(name: str) -> object:
    """The names that moved to :mod:`stackopt.cli.reproduce`, with a warning."""
    return _moved.moved_attribute(__name__, name)
