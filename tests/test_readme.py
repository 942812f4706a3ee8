"""The README's usage example runs as written."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

import stackopt as so
from stackopt import available_backends

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_usage_example_runs() -> None:
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)
    assert blocks, "README has no python example"
    for code in blocks:
        exec(compile(code, str(README), "exec"), {})


def test_readme_links_the_docs_notebooks_and_backends() -> None:
    text = README.read_text()
    links = re.findall(r"\]\(([^)]+)\)", text)
    root = README.parent
    for link in links:
        assert (root / link).exists(), link
    notebooks = sorted(p.relative_to(root).as_posix() for p in (root / "notebooks").glob("*.py"))
    assert set(notebooks) <= set(links)
    assert "docs/user_guide/backends.md" in links and "make docs" in text
    assert "PlayerModel(" in text and "stage_cost=lambda x, u_leader, u_follower, t" in text


@pytest.mark.casadi
def test_readme_backend_table_is_the_registrys() -> None:
    """The README's table of which backend solves which game is capability_table()'s."""
    from stackopt.backends import REGISTRY, capability_table

    text = README.read_text()
    assert set(available_backends()) == set(REGISTRY), "the table needs every backend"
    table = "".join(f"  {line}\n" for line in capability_table().splitlines())
    assert table in text


def test_solve_states_the_registry_order() -> None:
    """``solve``'s docstring and the backends guide name ``backend=None``'s order."""
    from stackopt.backends import REGISTRY

    order = ", ".join(f"``{name}``" for name in REGISTRY)
    assert order in " ".join(so.solve.__doc__.split())
    guide = (README.parent / "docs" / "user_guide" / "backends.md").read_text()
    assert "in registry order (" + ", ".join(f"`{name}`" for name in REGISTRY) + ")" in guide
