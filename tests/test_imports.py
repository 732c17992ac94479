"""The package's import graph: no circle, and nothing imports the command line;
and no module over ~600 lines without a reason in its docstring.

The graph is read from the source with :mod:`ast` (nothing is imported), and
every ``import`` counts, the ones inside functions too: a late import hides a
circle from Python, not from the design. An edge ``a -> b`` means module ``a``
names module ``b`` in an import (``from . import b``, ``from .b import x``,
``import ibvs_jax.b``; ``from ibvs_jax import x`` where ``x`` is not a
submodule is an edge to the package's ``__init__``). The implicit import of a
parent package when a submodule loads is not an edge (else every module would
sit in a circle with ``ibvs_jax/__init__.py``, which imports them all).

The finder is tested on small synthetic graphs and packages first, so a
broken finder cannot pass the real check by finding nothing.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "ibvs_jax"


# --------------------------------------------------------------------------- the finder


def _modules(root: Path, name: str) -> dict[str, Path]:
    """Dotted module name -> file, for every ``.py`` under the package ``root``."""
    out = {}
    for p in sorted(root.rglob("*.py")):
        parts = [name, *p.relative_to(root).with_suffix("").parts]
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    return out


def import_graph(root: Path, name: str) -> dict[str, set[str]]:
    """Module -> the package's modules it imports (top-level and inside functions)."""
    mods = _modules(root, name)
    packages = {m for m, p in mods.items() if p.name == "__init__.py"}
    graph: dict[str, set[str]] = {m: set() for m in mods}

    def target(dotted: str) -> str | None:
        # the longest prefix that is one of our modules ("ibvs_jax.sim.Scenario" -> "ibvs_jax.sim")
        parts = dotted.split(".")
        for k in range(len(parts), 0, -1):
            if ".".join(parts[:k]) in mods:
                return ".".join(parts[:k])
        return None

    for mod, path in mods.items():
        here = mod if mod in packages else mod.rpartition(".")[0]  # the package relative imports start from
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                found = [target(a.name) for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = here.split(".")
                    base = base[:len(base) - (node.level - 1)]
                    src = ".".join(base + ([node.module] if node.module else []))
                else:
                    src = node.module or ""
                if target(src) is None:
                    continue
                # "from pkg import sub" imports the submodule; "from pkg import attr" the package (or module)
                found = [f"{src}.{a.name}" if f"{src}.{a.name}" in mods else target(src) for a in node.names]
            else:
                continue
            graph[mod].update(t for t in found if t is not None and t != mod)
    return graph


def find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Every strongly connected component with more than one module (Tarjan),
    each as a sorted list; a module importing itself is not counted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(out)


def _path(graph: dict[str, set[str]], a: str, b: str) -> list[str]:
    """A shortest import chain a -> ... -> b (for the failure message)."""
    prev = {a: None}
    todo = [a]
    while todo:
        v = todo.pop(0)
        for w in sorted(graph[v]):
            if w not in prev:
                prev[w] = v
                todo.append(w)
    chain = [b]
    while chain[-1] != a:
        chain.append(prev[chain[-1]])
    return chain[::-1]


# --------------------------------------------------------------------------- the finder, tested


def test_find_cycles_on_synthetic_graphs():
    assert find_cycles({"a": {"b"}, "b": {"c"}, "c": set()}) == []
    assert find_cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    two = find_cycles({"a": {"b"}, "b": {"a"}, "c": {"d"}, "d": {"e"}, "e": {"c"}, "f": {"a", "c"}})
    assert two == [["a", "b"], ["c", "d", "e"]]
    assert find_cycles({"a": {"a"}}) == []  # not produced by import_graph, which drops self-edges


def test_import_graph_sees_late_and_relative_imports(tmp_path):
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("from . import a\n")
    (pkg / "a.py").write_text("import os\nfrom .b import thing\n")
    (pkg / "b.py").write_text("def f():\n    from . import a  # late: still an edge\n    return a\n")
    (pkg / "c.py").write_text("from pkg import b\nimport pkg.sub.d\nfrom pkg import version\n")
    (pkg / "sub" / "__init__.py").write_text("from .d import x\n")
    (pkg / "sub" / "d.py").write_text("from .. import b\nfrom ..a import y\n")
    g = import_graph(pkg, "pkg")
    assert g == {"pkg": {"pkg.a"}, "pkg.a": {"pkg.b"}, "pkg.b": {"pkg.a"}, "pkg.c": {"pkg.b", "pkg.sub.d", "pkg"},
                 "pkg.sub": {"pkg.sub.d"}, "pkg.sub.d": {"pkg.b", "pkg.a"}}
    assert find_cycles(g) == [["pkg.a", "pkg.b"]]
    assert _path(g, "pkg.sub.d", "pkg.a") == ["pkg.sub.d", "pkg.a"]


# --------------------------------------------------------------------------- ibvs_jax


@pytest.fixture(scope="module")
def graph():
    return import_graph(PKG, "ibvs_jax")


def test_graph_is_read(graph):
    # a sanity floor, so an empty graph cannot pass: these edges exist (two of them late imports)
    assert "ibvs_jax.sim" in graph["ibvs_jax.batch"]
    assert "ibvs_jax.checks" in graph["ibvs_jax.sim"]  # inside validate_scenario
    assert "ibvs_jax.reproduce" in graph["ibvs_jax.cli"]  # inside cmd_reproduce


def test_no_import_cycle(graph):
    cycles = find_cycles(graph)
    msg = "; ".join(" -> ".join(_path(graph, c[0], c[1]) + _path(graph, c[1], c[0])[1:]) for c in cycles)
    assert not cycles, f"import cycles in ibvs_jax: {cycles}; e.g. {msg}"


def test_nothing_imports_the_cli(graph):
    bad = sorted(m for m, deps in graph.items() if "ibvs_jax.cli" in deps)
    assert not bad, f"modules importing ibvs_jax.cli (the command line is the top layer): {bad}"


def test_checks_imports_nothing_above_the_loop(graph):
    # validation is below the simulator: sim, metrics and batch call it
    above = {"ibvs_jax.batch", "ibvs_jax.tuning", "ibvs_jax.reproduce", "ibvs_jax.cli", "ibvs_jax.sim",
             "ibvs_jax.metrics"}
    assert not (graph["ibvs_jax.checks"] & above), graph["ibvs_jax.checks"]
    assert not any(d.startswith("ibvs_jax.studies") for d in graph["ibvs_jax.checks"])


#: Lines above which a module's docstring must say why it is one module (a paragraph "Size ...").
MAX_LINES = 600
#: Over the limit, reason still to be written by the owners of work in progress there
#: (issue 13 did not edit them: the speed work of issue 12 is in sim.py and robot.py).
SIZE_PENDING: set = set()  # modules allowed to owe their reason (none now)


def test_long_modules_say_why():
    long = {}
    for path in sorted(PKG.rglob("*.py")):
        n = len(path.read_text().splitlines())
        if n > MAX_LINES:
            doc = ast.get_docstring(ast.parse(path.read_text())) or ""
            name = path.relative_to(PKG.parent).as_posix()
            if not any(line.startswith("Size") for line in doc.splitlines()) and name not in SIZE_PENDING:
                long[name] = n
    assert not long, f"modules over {MAX_LINES} lines without a 'Size ...' paragraph in the docstring: {long}"
