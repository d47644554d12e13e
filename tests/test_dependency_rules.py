"""The import graph keeps the architecture's rules: no cycles, no CLI or test double in the library.

Every import statement counts, those inside functions and under ``TYPE_CHECKING`` too:
each is a dependency a reader has to follow.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"


def _graph() -> tuple[dict[str, set[str]], set[str]]:
    files = {}
    for path in sorted((SRC / "dilu").rglob("*.py")):
        parts = list(path.relative_to(SRC).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        files[".".join(parts)] = path
    packages = {m for m, p in files.items() if p.name == "__init__.py"}

    def resolve(name: str) -> str | None:
        while name and name not in files:
            name = name.rpartition(".")[0]
        return name or None

    edges: dict[str, set[str]] = {m: set() for m in files}
    for module, path in files.items():
        base = module if module in packages else module.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            names: list[str] = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                origin = node.module or ""
                if node.level:
                    pkg = base.split(".")[: len(base.split(".")) - node.level + 1]
                    origin = ".".join(pkg + ([node.module] if node.module else []))
                names = [origin] + [f"{origin}.{a.name}" for a in node.names]
            for name in names:
                target = resolve(name) if name.startswith("dilu") else None
                # A package importing its own modules is how it re-exports them.
                own = module in packages and target is not None and target.startswith(module + ".")
                if target is not None and target != module and not own:
                    edges[module].add(target)
    return edges, packages


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in sorted(edges[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = []
            while True:
                w = stack.pop()
                group.append(w)
                if w == v:
                    break
            if len(group) > 1:
                found.append(sorted(group))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return found


@pytest.fixture(scope="module")
def graph() -> tuple[dict[str, set[str]], set[str]]:
    return _graph()


def test_no_import_cycles(graph: tuple[dict[str, set[str]], set[str]]) -> None:
    assert _cycles(graph[0]) == []


def test_the_library_never_imports_the_cli_or_a_test_double(
    graph: tuple[dict[str, set[str]], set[str]],
) -> None:
    edges, _ = graph
    bad = [
        (a, b)
        for a, targets in edges.items()
        for b in targets
        if (b.startswith("dilu.cli") and not a.startswith("dilu.cli"))
        or (b.startswith("dilu.testing") and not a.startswith("dilu.testing"))
    ]
    assert bad == []


def test_no_module_imports_another_packages_private_module(
    graph: tuple[dict[str, set[str]], set[str]],
) -> None:
    edges, packages = graph
    bad = []
    for a, targets in edges.items():
        home = a if a in packages else a.rpartition(".")[0]
        for b in targets:
            parts = b.split(".")
            private = [i for i, p in enumerate(parts) if p.startswith("_")]
            if not private:
                continue
            owner = ".".join(parts[: private[0]])
            # Top-level private modules (dilu._io) are the shared plumbing.
            if owner != "dilu" and not (home == owner or home.startswith(owner + ".")):
                bad.append((a, b))
    assert bad == []
