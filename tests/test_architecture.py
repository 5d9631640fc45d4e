"""The import rule of docs/architecture.md, kept by reading every module's imports.

Every module under ``toolkit/``, ``viz/`` and ``tools/`` is parsed (``ast``, nothing is imported);
its imports — relative ones resolved, those inside functions included — become edges of one
graph. The test fails on (a) any import circle, package ↔ submodule circles included, and (b)
any import from a lower layer into a higher one, the layers being the table in the section
"Import rule" of docs/architecture.md (read here, so the document and the test cannot drift).
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("toolkit", "viz", "tools")
DOC = ROOT / "docs" / "architecture.md"


def module_files() -> dict[str, Path]:
    """Dotted module name -> file, for every ``.py`` file of the project's packages."""
    out = {}
    for top in PACKAGES:
        for path in sorted((ROOT / top).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


def _resolve(module: str, is_package: bool, level: int, target: str | None) -> str:
    """The absolute name of ``from <level dots><target> import ...`` inside ``module``."""
    if level == 0:
        return target or ""
    base = module.split(".") if is_package else module.split(".")[:-1]
    base = base[: len(base) - (level - 1)]
    return ".".join(base + ([target] if target else []))


def _known(name: str, modules) -> str | None:
    """The longest prefix of ``name`` that is one of our modules (None: a third-party import)."""
    parts = name.split(".")
    for i in range(len(parts), 0, -1):
        candidate = ".".join(parts[:i])
        if candidate in modules:
            return candidate
    return None


def import_edges(modules: dict[str, Path]) -> dict[str, dict[str, int]]:
    """importer -> {imported module: first line}, over every import statement of every module."""
    edges: dict[str, dict[str, int]] = {}
    for name, path in modules.items():
        is_package = path.name == "__init__.py"
        found: dict[str, int] = {}
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
            targets = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = _resolve(name, is_package, node.level, node.module)
                # ``from pkg import x`` runs pkg's __init__ and reads x from it, so it imports pkg — and
                # the submodule pkg.x too when there is one. (``from . import scene`` in a submodule
                # therefore ties it to its package's __init__, which is a circle when that imports it.)
                targets = [base] + [f"{base}.{a.name}" for a in node.names if f"{base}.{a.name}" in modules]
            for target in targets:
                known = _known(target, modules)
                if known is not None and known != name:
                    found.setdefault(known, node.lineno)
        edges[name] = found
    return edges


def layer_table(doc: Path = DOC) -> list[tuple[int, str, tuple[str, ...]]]:
    """(layer number, layer name, module prefixes) rows of the table under "## Import rule"."""
    text = doc.read_text(encoding="utf-8")
    match = re.search(r"^## Import rule\n(.*?)(?=^## |\Z)", text, flags=re.M | re.S)
    assert match, f"{doc}: no section '## Import rule'"
    rows = []
    for line in match.group(1).splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) >= 3 and re.fullmatch(r"\d+", cells[0]):
            names = tuple(re.findall(r"`([\w.]+)`", cells[2]))
            assert names, f"{doc}: layer {cells[0]} lists no modules"
            rows.append((int(cells[0]), cells[1], names))
    assert rows, f"{doc}: the section 'Import rule' holds no layer table"
    return rows


def layer_of(module: str, table) -> tuple[int, str, str] | None:
    """(layer, layer name, the table entry that matched): the longest entry that is ``module`` or a
    package above it."""
    best = None
    for number, title, names in table:
        for entry in names:
            if entry.endswith(".__init__"):                       # that package's __init__.py alone
                hit = module == entry.removesuffix(".__init__")
            else:
                hit = module == entry or module.startswith(entry + ".")
            if hit and (best is None or len(entry) > len(best[2])):
                best = (number, title, entry)
    return best


def circles(edges: dict[str, dict[str, int]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan), each sorted."""
    index, low, on_stack, stack, out = {}, {}, set(), [], []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in edges.get(v, {}):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return sorted(out)


def _file(modules, name) -> str:
    return str(modules[name].relative_to(ROOT))


@pytest.fixture(scope="module")
def graph():
    modules = module_files()
    return modules, import_edges(modules)


def test_the_graph_sees_relative_and_function_level_imports(graph, tmp_path):
    modules, edges = graph
    # toolkit/io/las.py: `from ..records import ...` at the top (a relative import resolved).
    assert "toolkit.records" in edges["toolkit.io.las"]
    # tools/bench.py imports viz.render inside a function.
    assert "viz.render" in edges["tools.bench"]
    assert _resolve("toolkit.io", True, 1, "las") == "toolkit.io.las"
    assert _resolve("toolkit.io.las", False, 2, None) == "toolkit"
    # ``from . import b`` in a submodule imports the package (its __init__) and the submodule b.
    (tmp_path / "pkg").mkdir()
    files = {"pkg": "from . import a\n", "pkg.a": "def f():\n    from . import b\n", "pkg.b": ""}
    paths = {}
    for name, text in files.items():
        path = tmp_path / (name.replace(".", "/") + ".py" if "." in name else "pkg/__init__.py")
        path.write_text(text)
        paths[name] = path
    toy = import_edges(paths)
    assert set(toy["pkg.a"]) == {"pkg", "pkg.b"} and set(toy["pkg"]) == {"pkg.a"}
    assert circles(toy) == [["pkg", "pkg.a"]]
    table = layer_table()
    assert layer_of("toolkit", table)[2] == "toolkit.__init__" and layer_of("toolkit.io.las", table)[2] == "toolkit.io"
    # A circle is found however long it is; a chain without one is not.
    assert circles({"a": {"b": 1}, "b": {"c": 1}, "c": {"a": 1}, "d": {"a": 1}}) == [["a", "b", "c"]]
    assert circles({"a": {"b": 1}, "b": {}}) == []


def test_every_module_has_a_layer(graph):
    modules, _ = graph
    table = layer_table()
    missing = [f"{_file(modules, m)} ({m})" for m in modules if layer_of(m, table) is None]
    assert not missing, ("modules in no row of the layer table in docs/architecture.md (section Import rule); "
                         "add them to the layer they belong to:\n  " + "\n  ".join(missing))


def test_no_import_circles(graph):
    modules, edges = graph
    found = []
    for comp in circles(edges):
        members = set(comp)
        ties = [f"{_file(modules, a)} imports {b} (line {edges[a][b]})"
                for a in comp for b in sorted(edges[a]) if b in members]
        found.append(f"circle of {len(comp)} modules: " + ", ".join(comp) + "\n    " + "\n    ".join(ties))
    assert not found, "import circles (rule: no circles, not even between a package and its submodules):\n  " + \
        "\n  ".join(found)


def test_no_import_against_the_layers(graph):
    modules, edges = graph
    table = layer_table()
    bad = []
    for importer in sorted(edges):
        mine = layer_of(importer, table)
        for imported, line in sorted(edges[importer].items()):
            theirs = layer_of(imported, table)
            if mine is None or theirs is None or theirs[0] <= mine[0]:
                continue
            bad.append(f"{_file(modules, importer)}:{line} imports {imported}: layer {mine[0]} ({mine[1]}) must not "
                       f"import layer {theirs[0]} ({theirs[1]}); rule: lower layers never import higher ones")
    assert not bad, (f"{len(bad)} import(s) against the layer table of docs/architecture.md (Import rule):\n  "
                     + "\n  ".join(bad))


def test_void_and_the_class_count_are_defined_only_in_labels(graph):
    """VOID (255) and the class count (19 classes, 20 bins) have one definition, in toolkit/labels.py;
    every other module imports them, so they cannot drift apart."""
    modules, _ = graph
    found = []
    for name, path in modules.items():
        if name == "toolkit.labels":
            continue
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Assign) and isinstance(node.value, ast.Constant) and node.value.value in (255, 19, 20):
                for target in node.targets:
                    if isinstance(target, ast.Name) and re.search(r"VOID|NUM_(CLASSES|BINS)|^K(_CLASSES)?$", target.id):
                        found.append(f"{_file(modules, name)}:{node.lineno} {target.id} = {node.value.value}")
    assert not found, "define these in toolkit/labels.py and import them:\n  " + "\n  ".join(found)
