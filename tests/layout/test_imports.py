"""The package's layout rules, read from its imports: no circles, no private names across packages.

A *package* here is a stage or concern: a subpackage of ``scanrig`` (``scanrig.align``) or a
top-level module (``scanrig.rig``).  Every import of a ``scanrig`` name counts, at module level
or inside a function.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[2] / "src" / "scanrig"


def _modules() -> dict[str, Path]:
    mods = {}
    for path in PACKAGE.rglob("*.py"):
        parts = ("scanrig",) + path.relative_to(PACKAGE).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        mods[".".join(parts)] = path
    return mods


MODULES = _modules()


def _target(module: str, node: ast.ImportFrom) -> str:
    if node.level == 0:
        return node.module or ""
    base = module.split(".")
    if MODULES[module].name != "__init__.py":
        base = base[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _imports():
    """(importer, imported module, name or None) for every scanrig import."""
    out = []
    for module, path in MODULES.items():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                target = _target(module, node)
                if target == "scanrig" or target.startswith("scanrig."):
                    for alias in node.names:
                        sub = f"{target}.{alias.name}"
                        out.append((module, sub, None) if sub in MODULES else (module, target, alias.name))
            elif isinstance(node, ast.Import):
                out += [(module, a.name, None) for a in node.names if a.name.startswith("scanrig.")]
    return out


def unit(module: str) -> str:
    """The stage or concern a module belongs to: ``scanrig.align.rigid`` -> ``scanrig.align``."""
    parts = module.split(".")
    return ".".join(parts[:2]) if len(parts) > 1 else module


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Every strongly connected component of more than one node (Tarjan)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in edges.get(v, ()):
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

    for v in list(edges):
        if v not in index:
            visit(v)
    return out


def test_the_walk_sees_the_package():
    units = {unit(m) for m in MODULES}
    assert {"scanrig.core", "scanrig.landmarks", "scanrig.align", "scanrig.correspond", "scanrig.pipeline"} <= units
    assert len(_imports()) > 200


def test_no_circles_between_packages():
    edges: dict[str, set[str]] = {}
    for importer, target, _ in _imports():
        a, b = unit(importer), unit(target)
        if a != b and a != "scanrig" and b != "scanrig":
            edges.setdefault(a, set()).add(b)
    assert _cycles(edges) == []


#: ARCHITECTURE.md's layers, lowest first: a package imports only from packages before it.
LAYERS = ["scanrig._version", "scanrig.core", "scanrig.scans", "scanrig.landmarks", "scanrig.align", "scanrig.unwrap",
          "scanrig.correspond", "scanrig.mesh", "scanrig.extract", "scanrig.masks", "scanrig.rig", "scanrig.export",
          "scanrig.pipeline", "scanrig.batch", "scanrig.capture", "scanrig.viewer", "scanrig.editor", "scanrig.puppet",
          "scanrig.synth", "scanrig.bench", "scanrig.cli"]


def test_every_package_has_a_layer():
    assert {unit(m) for m in MODULES} - {"scanrig"} == set(LAYERS)


def test_imports_go_down_the_layers():
    upward = sorted({(unit(i), unit(t)) for i, t, _ in _imports()
                     if unit(i) in LAYERS and unit(t) in LAYERS and LAYERS.index(unit(t)) > LAYERS.index(unit(i))})
    assert upward == []


def test_no_circles_between_modules_of_a_package():
    edges: dict[str, set[str]] = {}
    for importer, target, _ in _imports():
        if unit(importer) == unit(target) and importer != target and not MODULES[importer].name == "__init__.py":
            if MODULES.get(target, Path()).name == "__init__.py":
                continue  # a package importing its own interface: a submodule of a kept package's runner
            edges.setdefault(importer, set()).add(target)
    assert _cycles(edges) == []


def test_no_private_name_crosses_a_package():
    crossing = [(i, t, n) for i, t, n in _imports()
                if n and n.startswith("_") and not n.startswith("__") and unit(i) != unit(t)]
    assert crossing == []


@pytest.mark.parametrize("package", sorted({unit(m) for m in MODULES if m.count(".") >= 2}))
def test_other_packages_import_a_package_through_its_interface(package):
    """``from scanrig.align import x``, not ``from scanrig.align.rigid import x``, from outside."""
    reaching_in = sorted({(i, t) for i, t, n in _imports()
                          if unit(t) == package and t != package and unit(i) != package and n is not None})
    assert reaching_in == []
