"""Sphinx configuration of the stackopt documentation (``make docs``)."""

from __future__ import annotations

import os
import re
import sys
from pathlib import Path

import jupytext

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))

import stackopt  # noqa: E402

project = "stackopt"
author = "the stackopt developers"
copyright = "the stackopt developers"
release = version = stackopt.__version__

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.mathjax",
    "sphinx.ext.viewcode",
    "numpydoc",
    "myst_nb",
]

# The notebooks live in notebooks/ as jupytext percent scripts (reviewable diffs);
# the site renders them as .ipynb written here at every build, executed by myst-nb.
EXAMPLES = HERE / "examples"
EXAMPLES.mkdir(exist_ok=True)
for script in sorted((ROOT / "notebooks").glob("*.py")):
    target = EXAMPLES / f"{script.stem}.ipynb"
    jupytext.write(jupytext.read(script), target)

exclude_patterns = ["_build", "Thumbs.db", ".DS_Store", "jupyter_execute"]
templates_path = ["_templates"]
source_suffix = {".rst": "restructuredtext", ".md": "myst-nb", ".ipynb": "myst-nb"}

# -- API reference: autosummary walks the package, so a new function gets a page
autosummary_generate = True
autosummary_imported_members = False
autosummary_ignore_module_all = False  # the top-level page lists stackopt.__all__
autodoc_default_options = {"member-order": "bysource"}
autodoc_typehints = "none"  # the numpydoc sections carry the types, as the style says
numpydoc_show_class_members = False  # members come from the autosummary templates
numpydoc_class_members_toctree = False
numpydoc_xref_param_type = False

# -- notebooks: executed at build time; an error fails the build
nb_execution_mode = "force"
nb_execution_timeout = 600
nb_execution_raise_on_error = True
nb_execution_show_tb = True
nb_merge_streams = True
myst_enable_extensions = ["dollarmath", "amsmath"]
myst_heading_anchors = 3
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

# -- no network at build time: no intersphinx, the theme's assets are local
html_theme = "pydata_sphinx_theme"
html_title = f"stackopt {version}"
html_theme_options = {
    "navigation_with_keys": False,
    "show_toc_level": 2,
    "footer_start": ["copyright"],
    "footer_end": ["sphinx-version"],
}
html_static_path: list[str] = []


# -- autosummary cuts a docstring's summary at the first ". "; inside an inline
# literal of the first line (``start .. stop-1``, ``--info ... --tau``) that cut
# leaves the literal open and docutils warns.  A word joiner after such a period
# (invisible) keeps the sentence whole; only those first-line literals change.
_LITERAL = re.compile(r"``.+?``")


def _keep_literals_whole(app: object, what: str, name: str, obj: object, options: object,
                         lines: list[str]) -> None:
    first = next((i for i, line in enumerate(lines) if line.strip()), None)
    if first is not None:
        lines[first] = _LITERAL.sub(lambda m: re.sub(r"\.(?=\s)", ".\u2060", m.group(0)),
                                    lines[first])


def setup(app: object) -> None:  # noqa: D103
    # before numpydoc (priority 500) reshapes the docstring
    app.connect("autodoc-process-docstring", _keep_literals_whole,  # type: ignore[attr-defined]
                priority=400)
