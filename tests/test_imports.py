"""The package's import graph has no cycle and no import goes up a layer (docs/architecture.md, Layers).

Every module of ``src/sufleca`` is parsed (``ast``, nothing is imported) and every import of a
``sufleca`` module is an edge, wherever it stands: at module level, inside a function, under
``if TYPE_CHECKING:``. A function-level import is a dependency all the same (it only runs later),
so it counts. ``from package import name`` is an edge to the submodule ``package.name`` when that
is a module, else to the package's ``__init__``. Importing ``a.b.c`` is an edge to ``a.b.c`` only,
not to the packages above it (Python runs their ``__init__`` too, but a package that re-exports
its own submodules would otherwise be a cycle with each of them). A string handed to
``importlib.import_module`` (the command table of ``sufleca.cli``) is not an import statement and
is not seen.
"""

from __future__ import annotations

import ast
import re
from collections.abc import Iterable, Mapping
from pathlib import Path

SRC = Path(__file__).resolve().parent.parent / "src"
PACKAGE = "sufleca"


def package_modules(src: Path = SRC, package: str = PACKAGE) -> dict[str, tuple[Path, bool]]:
    """Dotted module name -> (file, is_package) for every ``.py`` file of the package."""
    out: dict[str, tuple[Path, bool]] = {}
    for path in sorted((src / package).rglob("*.py")):
        parts = list(path.relative_to(src).with_suffix("").parts)
        is_pkg = parts[-1] == "__init__"
        if is_pkg:
            parts = parts[:-1]
        out[".".join(parts)] = (path, is_pkg)
    return out


def _owner(name: str, modules: Mapping[str, object]) -> str | None:
    """The longest prefix of dotted ``name`` that is a module of the package."""
    while name and name not in modules:
        name = name.rpartition(".")[0]
    return name or None


def module_imports(name: str, path: Path, is_pkg: bool, modules: Mapping[str, object],
                   package: str = PACKAGE) -> set[str]:
    """The package modules that module ``name`` imports anywhere in its body."""
    here = name if is_pkg else name.rpartition(".")[0]
    deps: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] == package and (dep := _owner(alias.name, modules)):
                    deps.add(dep)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = here.split(".")
                base = base[:len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target.split(".")[0] != package:
                continue
            for alias in node.names:
                full = f"{target}.{alias.name}"
                dep = full if full in modules else _owner(target, modules)
                if dep:
                    deps.add(dep)
    deps.discard(name)
    return deps


def import_graph(src: Path = SRC, package: str = PACKAGE) -> dict[str, set[str]]:
    modules = package_modules(src, package)
    return {name: module_imports(name, path, is_pkg, modules, package) for name, (path, is_pkg) in modules.items()}


def find_cycles(graph: Mapping[str, Iterable[str]]) -> list[list[str]]:
    """One cycle ``[a, b, ..., a]`` per strongly connected component of more than one module
    (Tarjan's algorithm, iterative), shortest through the component's first module."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components: list[list[str]] = []
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph.get(root, ()))))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            v, children = work[-1]
            for w in children:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph.get(w, ())))))
                    break
                if w in on_stack:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on_stack.discard(w)
                        comp.append(w)
                        if w == v:
                            break
                    if len(comp) > 1:
                        components.append(sorted(comp))
    return [_cycle_in(comp, graph) for comp in components]


def _cycle_in(component: list[str], graph: Mapping[str, Iterable[str]]) -> list[str]:
    """The shortest cycle through ``component[0]`` inside the component (breadth-first)."""
    inside = set(component)
    start = component[0]
    parent: dict[str, str] = {}
    frontier = [start]
    while frontier:
        nxt = []
        for v in frontier:
            for w in sorted(graph.get(v, ())):
                if w not in inside:
                    continue
                if w == start:
                    path = [v]
                    while path[-1] != start:
                        path.append(parent[path[-1]])
                    return [start, *reversed(path[:-1]), start]
                if w not in parent:
                    parent[w] = v
                    nxt.append(w)
        frontier = nxt
    return component  # unreachable for a strongly connected component


def test_the_graph_finder_sees_a_cycle():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": set()}
    assert find_cycles(graph) == [["a", "b", "c", "a"]]
    assert find_cycles({"a": {"b"}, "b": set()}) == []


def test_the_graph_counts_function_level_and_relative_imports(tmp_path):
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("from .a import f\n")
    (pkg / "sub" / "a.py").write_text("def f():\n    from ..b import g\n    return g\n")
    (pkg / "b.py").write_text("import pkg.sub.a\nfrom pkg import sub\nfrom . import b\n")
    graph = import_graph(tmp_path, "pkg")
    assert graph["pkg.sub"] == {"pkg.sub.a"}
    assert graph["pkg.sub.a"] == {"pkg.b"}
    assert graph["pkg.b"] == {"pkg.sub.a", "pkg.sub"}
    assert find_cycles(graph) == [["pkg.b", "pkg.sub.a", "pkg.b"]]


def test_no_import_cycle_in_the_package():
    graph = import_graph()
    assert len(graph) > 50 and "sufleca.pipeline" in graph  # it did read the package
    cycles = find_cycles(graph)
    assert not cycles, "import cycles (a module-level or function-level import each):\n" + "\n".join(
        " -> ".join(c) for c in cycles)


# ------------------------------------------------------------------------------------ layers
ARCHITECTURE = SRC.parent / "docs" / "architecture.md"
# Imports that go up a layer today, each with the reason it is left; remove an entry when it is fixed.
KNOWN_UPWARD: dict[tuple[str, str], str] = {}


def documented_layers(path: Path = ARCHITECTURE) -> dict[str, int]:
    """Module or package prefix (dotted) -> layer number, read from the table of docs/architecture.md,
    section Layers: a row ``| N. name | `a.py`, `b/`, `c/d.py` ... | ... |``."""
    text = path.read_text()
    section = text[text.index("## Layers"):text.index("\n## ", text.index("## Layers") + 1)]
    out: dict[str, int] = {}
    for line in section.splitlines():
        m = re.match(r"\|\s*(\d+)\.\s[^|]*\|([^|]*)\|", line)
        if not m:
            continue
        for name in re.findall(r"`([\w/]+(?:\.py|/))`", m.group(2)):
            out[f"{PACKAGE}." + name.removesuffix("/").removesuffix(".py").replace("/", ".")] = int(m.group(1))
    return out


def layer_of(module: str, layers: Mapping[str, int]) -> int | None:
    """The layer of the most specific documented prefix of ``module`` (None: not documented)."""
    name = module
    while name:
        if name in layers:
            return layers[name]
        name = name.rpartition(".")[0]
    return None


def test_every_module_has_a_documented_layer():
    layers = documented_layers()
    assert len(layers) > 20
    missing = sorted(m for m in import_graph() if m not in (PACKAGE, f"{PACKAGE}.__main__")
                     and layer_of(m, layers) is None)
    assert not missing, ("modules in no layer of docs/architecture.md (add them to its table):\n"
                         + "\n".join(missing))


def test_no_import_goes_up_a_layer():
    """docs/architecture.md, Layers: each layer imports only its own and the layers below."""
    layers = documented_layers()
    up = []
    for a, deps in sorted(import_graph().items()):
        la = layer_of(a, layers)
        if la is None:
            continue  # the package's own __init__ and __main__ (the top), or reported above
        for b in sorted(deps):
            lb = layer_of(b, layers)
            if lb is not None and lb > la and (a, b) not in KNOWN_UPWARD:
                up.append(f"{a} (layer {la}) imports {b} (layer {lb})")
    assert not up, "imports that go up a layer:\n" + "\n".join(up)
