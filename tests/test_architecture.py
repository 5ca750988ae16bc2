"""The folder layout of ``bridge/`` is a claim (``bridge/__init__.py``): imports between its
groups point one way, and the 5 ms process imports no Zenoh. A scan of every import
statement (by name or relative) checks it, so a shortcut across groups fails here."""

from __future__ import annotations

import ast
import pathlib

ROOT = pathlib.Path(__file__).resolve().parents[1] / "bridge"

#: group -> the groups it may import (itself included). ``wire`` is one module: the
#: API's contract, shared by every group.
ALLOWED = {
    "tools": {"tools", "api", "flight", "backends", "wire"},
    "api": {"api", "flight", "wire"},
    "flight": {"flight", "backends", "wire"},
    "backends": {"backends"},
    "wire": {"wire"},
}
NO_ZENOH = {"flight", "backends", "wire"}


def _group(path: pathlib.Path) -> str:
    rel = path.relative_to(ROOT)
    return rel.parts[0] if len(rel.parts) > 1 else rel.stem


def _imports(path: pathlib.Path) -> list[tuple[int, str]]:
    """Absolute dotted names of every module ``path`` imports, with the line."""
    pkg = ["bridge", *path.relative_to(ROOT).parts[:-1]]
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg[: len(pkg) - node.level + 1]
                mod = ".".join([*base, node.module] if node.module else base)
            else:
                mod = node.module or ""
            out.append((node.lineno, mod))
            # ``from bridge import wire`` names a module, not an attribute
            if mod in ("bridge", *(f"bridge.{g}" for g in ALLOWED)):
                out += [(node.lineno, f"{mod}.{a.name}") for a in node.names]
    return out


def _edges() -> list[tuple[str, str, str]]:
    """(group, imported group or 'zenoh', where) for every import of bridge or zenoh."""
    edges = []
    for path in sorted(ROOT.rglob("*.py")):
        if path.name == "__init__.py" and path.parent == ROOT:
            continue
        for line, mod in _imports(path):
            parts = mod.split(".")
            where = f"{path.relative_to(ROOT.parent)}:{line} imports {mod}"
            if parts[0] == "zenoh":
                edges.append((_group(path), "zenoh", where))
            elif parts[0] == "bridge" and len(parts) > 1 and parts[1] in ALLOWED:
                edges.append((_group(path), parts[1], where))
    return edges


def test_imports_between_bridge_groups_point_one_way():
    edges = _edges()
    # the scan sees the edges the design has (else an empty scan would pass)
    seen = {(a, b) for a, b, _ in edges}
    assert {("api", "flight"), ("flight", "backends"), ("tools", "api"),
            ("flight", "wire"), ("api", "zenoh")} <= seen, sorted(seen)
    wrong = [w for a, b, w in edges if b != "zenoh" and b not in ALLOWED[a]]
    assert wrong == []


def test_the_5ms_process_imports_no_zenoh():
    wrong = [w for a, b, w in _edges() if b == "zenoh" and a in NO_ZENOH]
    assert wrong == []


def test_every_module_is_in_a_group():
    """A module dropped at the top of bridge/ (beside wire) is outside the layout."""
    top = sorted(p.name for p in ROOT.glob("*.py"))
    assert top == ["__init__.py", "wire.py"]
    assert sorted(p.name for p in ROOT.iterdir() if p.is_dir() and p.name != "__pycache__") \
        == sorted(g for g in ALLOWED if g != "wire")
