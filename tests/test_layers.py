"""The import layers of the library, read from its source (no import is executed).

Every import a module makes, at module level or inside a function (only the
``if TYPE_CHECKING:`` blocks, which never run, are left out), must go to a
module of its own layer or a lower one, in the order

    games < lq < strategy < backends < pipeline < solving < simulate
          < study/search < sweep < plotting < cli

(``strategy`` is the seam: what a backend returns and the pipeline realizes).
Besides: no import cycle, no private name imported from another module, the
independent LQ reference (``lq.reference``) imported only by the certificates,
and the example problems (``stackopt.problems``) only by the command line.
"""

from __future__ import annotations

import ast
import sys
from collections import defaultdict
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "stackopt"

LAYERS: list[tuple[str, set[str]]] = [
    ("games", {"_moved", "exceptions", "cache", "symbolic", "result", "games"}),
    ("lq", {"lq", "residuals"}),
    ("strategy", {"strategy"}),
    ("backends", {"backends"}),
    ("pipeline", {"pipeline"}),
    ("solving", {"solving"}),
    ("simulate", {"segments", "periodic", "simulate", "estimation", "metrics", "sensitivity",
                  "inverse", "receding", "online"}),
    ("study/search", {"batched", "montecarlo", "study", "search", "intentions"}),
    ("sweep", {"executors", "sweep"}),
    ("plotting", {"plotting"}),
    ("cli", {"cli", "__main__"}),
]



def _name(path: Path) -> str:
    return ".".join(path.relative_to(ROOT.parent).with_suffix("").parts).removesuffix(
        ".__init__")


def _modules() -> dict[str, Path]:
    return {_name(p): p for p in ROOT.rglob("*.py")}


def _imports(modules: dict[str, Path]) -> dict[str, set[tuple[str, str]]]:
    """Per module: ``(imported module, name)`` of every import that can run."""
    out: dict[str, set[tuple[str, str]]] = defaultdict(set)
    for name, path in modules.items():
        tree = ast.parse(path.read_text())
        package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
        never = {id(n) for node in ast.walk(tree) if isinstance(node, ast.If)
                 and "TYPE_CHECKING" in ast.unparse(node.test) for n in ast.walk(node)}
        for node in ast.walk(tree):
            if id(node) in never:
                continue
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    parts = package.split(".")[:len(package.split(".")) - node.level + 1]
                    target = ".".join(parts + ([node.module] if node.module else []))
                else:
                    target = node.module or ""
                for alias in node.names:
                    sub = f"{target}.{alias.name}"
                    if sub in modules or sub == "stackopt.problems":
                        out[name].add((sub, ""))
                    else:
                        out[name].add((target, alias.name))
            elif isinstance(node, ast.Import):
                out[name] |= {(alias.name, "") for alias in node.names}
    return out


def _layer(module: str) -> int | None:
    parts = module.split(".")
    if parts[0] != "stackopt" or len(parts) == 1:
        return None  # the package facade imports everything; outside modules are free
    for k, (_, members) in enumerate(LAYERS):
        if parts[1] in members:
            return k
    return None


def test_every_module_has_a_layer() -> None:
    missing = [m for m in _modules() if m != "stackopt" and _layer(m) is None]
    assert not missing, f"modules without a layer in LAYERS: {missing}"


def _violations() -> set[tuple[str, str, str]]:
    modules = _modules()
    found = set()
    for importer, imports in _imports(modules).items():
        here = _layer(importer)
        for target, name in imports:
            if not target.startswith("stackopt"):
                continue
            if target == "stackopt.problems" or target.startswith("stackopt.problems."):
                if not importer.startswith("stackopt.cli"):
                    found.add((importer, "stackopt.problems", "example problems"))
                continue
            if target not in modules:
                continue
            there = _layer(target)
            if here is not None and there is not None and there > here:
                found.add((importer, target, f"{LAYERS[here][0]} imports {LAYERS[there][0]}"))
            if target == "stackopt.lq.reference" and not importer.startswith(
                    ("stackopt.search.certificate",)):
                found.add((importer, target, "the independent reference"))
            if name.startswith("_") and not name.startswith("__") and target != importer:
                found.add((importer, f"{target}.{name}", "a private name"))
    return found


def test_imports_follow_the_layers() -> None:
    found = sorted(_violations())
    assert not found, "imports against the layers:\n" + "\n".join(map(str, found))


def test_no_import_cycle() -> None:
    modules = _modules()
    graph = {m: {t for t, _ in imps if t in modules and t != m and t != "stackopt"}
             for m, imps in _imports(modules).items()}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    cycles: list[list[str]] = []

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for v in graph:
        if v not in index:
            visit(v)
    assert not cycles, f"import cycles: {cycles}"


@pytest.mark.parametrize("rule", ["layer", "cycle"])
def test_the_checks_find_what_they_look_for(rule: str, tmp_path: Path,
                                            monkeypatch: pytest.MonkeyPatch) -> None:
    """A planted bad import is found: the checks can fail."""
    fake = tmp_path / "stackopt"
    (fake / "backends").mkdir(parents=True)
    (fake / "__init__.py").write_text("")
    (fake / "backends" / "__init__.py").write_text("")
    (fake / "game.py").write_text(
        "def f():\n    from .backends import lq\n" if rule == "cycle" else "")
    (fake / "backends" / "lq.py").write_text(
        "from ..game import x\nfrom ..solving import solve\n" if rule == "layer"
        else "from ..game import f\n")
    (fake / "solving.py").write_text("")
    monkeypatch.setattr(sys.modules[__name__], "ROOT", fake)
    if rule == "layer":
        assert ("stackopt.backends.lq", "stackopt.solving", "backends imports solving") \
            in _violations()
    else:
        with pytest.raises(AssertionError, match="import cycles"):
            test_no_import_cycle()
