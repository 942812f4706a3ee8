"""The README's usage example runs as written."""

from __future__ import annotations

import re
from pathlib import Path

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
