"""The release artefacts: sdist and wheel build, the wheel installs and runs on its own.

Slow (two isolated builds and a fresh virtual environment, about a minute), and
run by ``make test``: it is the only test that sees stackopt as a user who
installs the wheel does, without the repository on the path.
"""

from __future__ import annotations

import re
import subprocess
import sys
import tarfile
import venv
import zipfile
from pathlib import Path

import pytest

import stackopt

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.slow


def run(*cmd: str | Path, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(c) for c in cmd], cwd=cwd, capture_output=True, text=True,
                          check=True, timeout=600)


@pytest.fixture(scope="module")
def dist(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("dist")
    run(sys.executable, "-m", "build", "--outdir", out, ROOT)
    return out


def test_version_is_single_sourced() -> None:
    pyproject = (ROOT / "pyproject.toml").read_text()
    assert re.search(r'^dynamic = \["version"\]', pyproject, re.M)
    assert 'version = {attr = "stackopt.__version__"}' in pyproject
    assert not re.search(r'^version = "', pyproject, re.M)
    assert f"## {stackopt.__version__}" in (ROOT / "CHANGELOG.md").read_text()


def test_sdist_and_wheel_hold_the_package(dist: Path) -> None:
    version = stackopt.__version__
    wheel = dist / f"stackopt-{version}-py3-none-any.whl"
    sdist = dist / f"stackopt-{version}.tar.gz"
    names = set(zipfile.ZipFile(wheel).namelist())
    # every module of every subpackage (a subpackage missing from pyproject's list is lost)
    modules = {p.relative_to(ROOT).as_posix() for p in (ROOT / "stackopt").rglob("*.py")}
    for member in sorted(modules) + ["stackopt/py.typed", "stackopt/problems/appendix_b.py"]:
        assert member in names, member
    assert not any(n.startswith(("tests/", "docs/", "problems/")) for n in names)
    with tarfile.open(sdist) as tar:
        members = {n.split("/", 1)[1] for n in tar.getnames() if "/" in n}
    assert {"pyproject.toml", "README.md", "problems/appendix_b.py"} <= members
    assert modules <= members


def test_the_wheel_runs_from_a_fresh_environment(dist: Path, tmp_path: Path) -> None:
    env = tmp_path / "env"
    venv.create(env, with_pip=True)
    python = env / "bin" / "python"
    wheel = next(dist.glob("stackopt-*.whl"))
    run(python, "-m", "pip", "install", "--quiet", wheel)
    # from an empty folder, so that the repository's stackopt/ cannot be imported
    out = run(env / "bin" / "stackopt", "appendix", cwd=tmp_path)
    assert "appendix_b" in out.stdout and "appendix_c" in out.stdout
    assert "1493.941" in out.stdout and "1390.579" in out.stdout  # NOTES.md, App. B
    version = run(python, "-m", "stackopt", "--version", cwd=tmp_path)
    assert version.stdout == f"stackopt {stackopt.__version__}\n"
    where = run(python, "-c", "import stackopt; print(stackopt.__file__)", cwd=tmp_path)
    assert where.stdout.startswith(str(env))
