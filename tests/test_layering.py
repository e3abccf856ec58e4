"""The code is layered (#30): no module imports one that imports it back, in Python or in
Rust. Read from the source, not by importing: an import inside a function counts too."""

from __future__ import annotations

import ast
import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Every cycle of ``graph`` found by depth-first search (each reported once per entry)."""
    found, state, path = [], {}, []

    def visit(node: str) -> None:
        state[node] = "open"
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == "open":
                found.append(path[path.index(nxt) :] + [nxt])
            elif nxt not in state:
                visit(nxt)
        path.pop()
        state[node] = "done"

    for node in sorted(graph):
        if node not in state:
            visit(node)
    return found


def python_imports() -> dict[str, set[str]]:
    """Module -> the clfd modules it imports explicitly (``from clfd import data`` names the
    module ``clfd.data``). A package's implicit import of its parents is not an edge."""
    package = ROOT / "python"
    files = {
        ".".join(p.relative_to(package).with_suffix("").parts).removesuffix(".__init__"): p
        for p in package.rglob("*.py")
    }
    graph: dict[str, set[str]] = {}
    for module, path in files.items():
        edges = set()
        is_package = path.name == "__init__.py"
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                edges |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:  # relative: from its package
                    parts = module.split(".")[: len(module.split(".")) - node.level + is_package]
                    base = ".".join(parts + ([base] if base else []))
                for alias in node.names:
                    name = f"{base}.{alias.name}"
                    edges.add(name if name in files else base)
        graph[module] = {e for e in edges if e in files and e != module}
    return graph


def rust_uses(crate: pathlib.Path) -> dict[str, set[str]]:
    """Module -> the modules of the same crate it uses (``use crate::a::b`` and ``super::x``
    name the module ``a``, or ``a::b`` where that is a module file)."""
    src = crate / "src"
    modules = {}
    for path in src.rglob("*.rs"):
        parts = list(path.relative_to(src).with_suffix("").parts)
        if parts[-1] in ("mod", "lib", "main"):
            parts = parts[:-1]
        if "bin" in parts:
            continue
        modules["::".join(parts)] = path
    graph: dict[str, set[str]] = {}
    for module, path in modules.items():
        text = re.sub(r"//[^\n]*", "", path.read_text())
        text = text.split("#[cfg(test)]")[0]  # unit tests may reach anywhere
        parent = module.rsplit("::", 1)[0] if "::" in module else ""
        edges = set()
        for kind, tail in re.findall(r"\b(crate|super)::((?:\w+::)*\w+)", text):
            base = parent if kind == "super" else ""
            names = tail.split("::")
            target = None
            for k in range(len(names), 0, -1):  # the longest prefix that is a module
                candidate = "::".join(([base] if base else []) + names[:k])
                if candidate in modules:
                    target = candidate
                    break
            if target is None and kind == "super":
                target = parent
            if target is not None and target != module and not module.startswith(target):
                edges.add(target)
        graph[module] = edges
    return graph


def test_no_python_module_imports_one_that_imports_it_back():
    graph = python_imports()
    assert "clfd.reproduce.stages" in graph and "clfd.methods.cmc" in graph  # it read them
    assert "clfd.methods" in graph["clfd.config"]  # and their imports
    assert _cycles(graph) == []


def test_no_rust_module_uses_one_that_uses_it_back():
    crates = sorted((ROOT / "crates").iterdir())
    assert len(crates) >= 4
    for crate in crates:
        graph = rust_uses(crate)
        assert _cycles(graph) == [], crate.name


def test_the_cycle_finder_finds_cycles():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == [["a", "b", "c", "a"]]
    assert _cycles({"a": {"b"}, "b": set(), "c": {"a", "b"}}) == []
