"""The documentation: its Python examples run as written, every page is reachable.

The site itself is built by ``make docs`` (part of ``make test``) with warnings
as errors; these tests keep the pages' code honest without a Sphinx build.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

DOCS = Path(__file__).resolve().parents[1] / "docs"
PAGES = sorted(p for p in DOCS.rglob("*.md") if not {"_build", "generated"} & set(p.parts))


def python_blocks(page: Path) -> list[str]:
    """A page's Python: its ``python`` blocks and the code cells myst-nb executes."""
    blocks = re.findall(r"```(?:python|\{code-cell\} ipython3)\n(.*?)```", page.read_text(), re.S)
    # a cell's options and IPython magics (``%matplotlib inline``) are not Python
    return [re.sub(r"(?m)^(?::\w+:|%).*\n", "", block) for block in blocks]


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


@pytest.mark.casadi
@pytest.mark.parametrize("info", ["open_loop", "feedback"])
def test_the_backend_table_is_what_solve_does(info: str) -> None:
    """Every backend a row lists solves its probe game; every other one is refused."""
    import warnings

    import stackopt as so
    from stackopt.backends import PROBES, REGISTRY, capabilities

    rows = iter(capabilities())
    for game_name, _, ks, build in PROBES:
        for k in ks:
            row = next(rows)
            game = build(k)
            x0 = None if game_name == "Bilevel" else [1.0]
            assert type(game).__name__ == row.game
            for name in REGISTRY:
                if name in row.backends(info):
                    with warnings.catch_warnings():
                        warnings.simplefilter("error", so.InaccurateSolutionWarning)
                        res = so.solve(game, x0, info=info, backend=name)
                    assert res.status.value == "optimal", (row, name)
                else:
                    with pytest.raises(so.GameError, match="cannot solve"):
                        so.solve(game, x0, info=info, backend=name)


@pytest.mark.casadi
def test_no_backend_names_the_ones_that_solve_the_kind() -> None:
    """The refusal of a combination nobody solves reads the table."""
    import stackopt as so
    from stackopt.backends import PROBES

    bilevel = PROBES[-1][3](1)
    with pytest.raises(so.GameError,
                       match=r"a Bilevel is solved by casadi, qp, global \(open loop\)$"):
        so.solve(bilevel, info="feedback")
