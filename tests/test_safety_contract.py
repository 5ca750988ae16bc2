"""The safety contract is complete: every row of docs/lab-guide.md's failsafes table names
tests through real processes (its "Where each row is proved" list), each of which exists
and carries the ``safety`` marker, so ``make test-safety`` runs them all."""

from __future__ import annotations

import ast
import re
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
GUIDE = REPO / "docs" / "lab-guide.md"


def _table_rows(text: str) -> list[str]:
    sec = text.split("## 7. Failsafes, as defined", 1)[1].split("###", 1)[0]
    rows = []
    for line in sec.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if line.startswith("|") and cells[0] not in ("event", "---") and \
                not set(cells[0]) <= {"-"}:
            rows.append(cells[0])
    return rows


def _contract(text: str) -> dict[str, list[str]]:
    block = text.split("<!-- safety-contract: begin -->", 1)[1].split(
        "<!-- safety-contract: end -->", 1)[0]
    out = {}
    for line in block.strip().splitlines():
        name, _, refs = line.lstrip("- ").partition(":")
        out[name.strip()] = re.findall(r"`([^`]+::[^`]+)`", refs)
    return out


def _marked_safety(path: Path, func: str) -> bool:
    """The test function exists and is marked ``safety`` (itself or by ``pytestmark``)."""
    tree = ast.parse(path.read_text())
    module_mark = any(isinstance(n, ast.Assign) and any(
        getattr(t, "id", None) == "pytestmark" for t in n.targets) and
        "safety" in ast.unparse(n.value) for n in tree.body)
    for n in tree.body:
        if isinstance(n, ast.FunctionDef) and n.name == func:
            return module_mark or any("mark.safety" in ast.unparse(d) for d in
                                      n.decorator_list)
    raise AssertionError(f"{path.name}::{func} does not exist")


def test_every_failsafe_row_names_safety_tests_that_exist():
    text = GUIDE.read_text()
    rows = _table_rows(text)
    contract = _contract(text)
    assert len(rows) >= 17, rows
    missing = [r for r in rows if not any(r.startswith(k) or k.startswith(r.split(" (")[0])
                                          for k in contract)]
    assert not missing, f"failsafes rows with no test: {missing}"
    for name, refs in contract.items():
        assert refs, f"{name}: no test named"
        for ref in refs:
            file, func = ref.split("::")
            path = REPO / file
            assert path.exists(), ref
            assert _marked_safety(path, func), f"{ref} is not marked safety"
