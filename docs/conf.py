"""Sphinx configuration of the stackopt documentation (``make docs``)."""

from __future__ import annotations

import importlib
import os
import pkgutil
import re
import sys
import types
from pathlib import Path
from typing import Any

import jupytext

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))

import stackopt  # noqa: E402
from stackopt.backends import capability_table  # noqa: E402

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

# Which backend solves which game, asked of the backends (stackopt.backends.capability_table):
# the backends guide includes it, tests/test_readme.py holds the README's copy to it.
(HERE / "generated").mkdir(exist_ok=True)
(HERE / "generated" / "capabilities.md").write_text(capability_table())

exclude_patterns = ["_build", "Thumbs.db", ".DS_Store", "jupyter_execute", "generated/*.md"]
templates_path = ["_templates"]
source_suffix = {".rst": "restructuredtext", ".md": "myst-nb", ".ipynb": "myst-nb"}

# -- API reference: autosummary walks the package, so a new function gets a page
autosummary_generate = True


def _canonical_names() -> dict[str, str]:
    """``module.name`` -> canonical name of every public object also listed elsewhere.

    A class or function exported by several modules' ``__all__`` (``stackopt.Bilevel``,
    defined in ``stackopt.games.bilevel``) gets one page, under the shortest public
    name that exports it; the other listings are skipped by the module template.
    """
    homes: dict[int, list[str]] = {}
    modules = ["stackopt"] + [m.name for m in pkgutil.walk_packages(stackopt.__path__, "stackopt.")
                              if not any(p.startswith("_") for p in m.name.split("."))]
    for modname in modules:
        module = importlib.import_module(modname)
        defined = [name for name, obj in vars(module).items()
                   if not name.startswith("_") and getattr(obj, "__module__", None) == modname]
        for name in dict.fromkeys([*getattr(module, "__all__", ()), *defined]):
            obj = getattr(module, name)
            if callable(obj):
                homes.setdefault(id(obj), []).append(f"{modname}.{name}")
    canonical = {}
    for names in homes.values():
        names.sort(key=lambda full: (full.count("."), full))
        canonical.update({name: names[0] for name in names[1:]})
    return canonical


def _generic_aliases() -> set[str]:
    """``module.name`` of the module-level ``X = tuple[...]`` aliases.

    autodoc fails to format a signature for such a ``types.GenericAlias`` (it
    looks like a class), so the module template leaves them out.
    """
    names = set()
    for modname in [m.name for m in pkgutil.walk_packages(stackopt.__path__, "stackopt.")]:
        module = importlib.import_module(modname)
        names.update(f"{modname}.{name}" for name, value in vars(module).items()
                     if isinstance(value, types.GenericAlias) and value.__origin__ is tuple)
    return names


# the module template lists an object on its canonical page only, and links it elsewhere
autosummary_context = {"canonical": _canonical_names(), "aliases": _generic_aliases()}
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

# -- nitpicky: every cross-reference must resolve (``make docs`` also passes -n -W).
# The build needs no network, so there is no intersphinx inventory of Python, numpy
# or scipy to resolve against; these are the external names the API pages refer to
# (type aliases' targets, base classes, a "see also"), each left unlinked on purpose.
nitpicky = True
nitpick_ignore = [
    ("py:class", "numpy.ndarray"),             # FloatArray and the other array aliases
    ("py:class", "numpy.float64"),
    ("py:class", "numpy.dtype"),
    ("py:class", "collections.abc.Callable"),  # the callable type aliases
    ("py:class", "enum.Enum"),                 # Status's base class
    ("py:func", "itertools.product"),          # the finite search family's order
    ("py:class", "matplotlib.figure.Figure"),  # what the plotting functions return
    ("py:func", "importlib.util.find_spec"),   # how the registry finds a backend
    ("py:class", "casadi.DM"),                 # CasADi's dense matrix
    # bases that are internal by design: a TypeVar and two undocumented mixins
    ("py:obj", "stackopt.cache.V"),
    ("py:class", "stackopt.search.families._StructuredFamily"),
    ("py:class", "stackopt.games.convex.GameMethods"),
]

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


# -- autosummary cuts a docstring's summary at the first ". " that leaves valid
# markup (it knows only "e.g.", "i.e." and "et al."): after the paper's
# abbreviations ("App. B", "Sec. V-D", "Figs. 2") and inside an inline literal
# (``start .. stop-1``) that cut is wrong.  A word joiner after such a period
# (invisible, not a space) keeps the sentence whole; only the first paragraph,
# the summary, changes.
_LITERAL = re.compile(r"``.+?``")
_ABBREVIATION = re.compile(r"(?<![\w.])(App|Sec|Secs|Def|Prop|Fig|Figs|eq|Eq|s\.t)\.(?=\s|$)")


def _keep_summary_whole(app: object, what: str, name: str, obj: object, options: object,
                        lines: list[str]) -> None:
    first = next((i for i, line in enumerate(lines) if line.strip()), None)
    if first is None:
        return
    end = next((i for i in range(first, len(lines)) if not lines[i].strip()), len(lines))
    for i in range(first, end):
        line = _LITERAL.sub(lambda m: re.sub(r"\.(?=\s|$)", ".\u2060", m.group(0)), lines[i])
        lines[i] = _ABBREVIATION.sub("\\1.\u2060", line)


# -- viewcode keeps one anchor prefix per source module (the module of the first
# object documented from it): the source page of stackopt.estimation links
# ``stackopt.check_temperature`` when stackopt.MMAE (the top-level name) came first,
# though the function's page says ``stackopt.estimation.check_temperature``.  Each
# signature also gets the id that viewcode's backlink uses.
def _viewcode_ids(app: Any, doctree: Any) -> None:
    from sphinx import addnodes
    from sphinx.ext.viewcode import _get_full_modname

    modules = getattr(app.env, "_viewcode_modules", {})
    for signature in doctree.findall(addnodes.desc_signature):
        modname, fullname = signature.get("module"), signature.get("fullname")
        if not modname or not fullname:
            continue
        entry = modules.get(_get_full_modname(modname, fullname))
        if entry and entry[3] != modname:
            alias = f"{entry[3]}.{fullname}"
            if alias not in signature["ids"]:
                signature["ids"].append(alias)


def setup(app: Any) -> None:  # noqa: D103
    # before numpydoc (priority 500) reshapes the docstring
    app.connect("autodoc-process-docstring", _keep_summary_whole, priority=400)
    app.connect("doctree-read", _viewcode_ids, priority=600)  # after viewcode's (500)
