"""The documentation: its Python examples run as written, every page is reachable.

The site itself is built by ``make docs`` (part of ``make test``) with warnings
as errors; these tests keep the pages' code honest without a Sphinx build.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

DOCS = Path(__file__).resolve().parents[1] / "docs"
PAGES = sorted(p for p in DOCS.rglob("*.md") if "_build" not in p.parts)


def python_blocks(page: Path) -> list[str]:
    return re.findall(r"```python\n(.*?)```", page.read_text(), re.S)


@pytest.mark.casadi
@pytest.mark.parametrize("page", [p for p in PAGES if python_blocks(p)],
                         ids=lambda p: str(p.relative_to(DOCS)))
def test_python_examples_run(page: Path) -> None:
    scope: dict[str, object] = {}
    for code in python_blocks(page):  # one page's blocks share their names, as in a session
        exec(compile(code, str(page), "exec"), scope)


def test_every_page_is_in_a_toctree() -> None:
    listed = set()
    for page in PAGES:
        for block in re.findall(r"```\{toctree\}\n(.*?)```", page.read_text(), re.S):
            for line in block.splitlines():
                if line.strip() and not line.startswith(":"):
                    listed.add((page.parent / line.strip()).resolve())
    listed.add((DOCS / "index").resolve())
    listed.add((DOCS / "api").resolve())
    for page in PAGES:
        assert page.with_suffix("").resolve() in listed, f"{page} is in no toctree"
    assert (DOCS / "api.rst").exists()


def test_every_notebook_is_on_the_examples_page() -> None:
    notebooks = sorted(p.stem for p in (DOCS.parent / "notebooks").glob("*.py"))
    text = (DOCS / "examples" / "index.md").read_text()
    assert notebooks and all(name in text for name in notebooks)


def test_the_docs_build_needs_no_network() -> None:
    conf = (DOCS / "conf.py").read_text()
    assert "sphinx.ext.intersphinx" not in conf
    assert "nb_execution_raise_on_error = True" in conf
