"""One-way layers for the closed-loop parts: evaluate -> export -> runner, never back."""

from __future__ import annotations

import ast
from pathlib import Path

import workbench

PKG = Path(workbench.__file__).parent


def _modules(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
    return out


def _bad(folder: str, forbidden: tuple[str, ...]) -> list[str]:
    return [f"{f.name} imports {m}" for f in sorted((PKG / folder).glob("*.py")) for m in _modules(f)
            if m.startswith(forbidden)]


def test_export_and_evaluate_do_not_import_the_runner():
    assert _bad("export", ("workbench.runner", "workbench.commands")) == []
    assert _bad("evaluate", ("workbench.runner", "workbench.export", "workbench.commands")) == []


def test_runner_does_not_import_commands_and_stays_small():
    assert _bad("runner", ("workbench.commands",)) == []
    assert any("workbench.builders.memory.fewshot" in _modules(f) for f in (PKG / "runner").glob("*.py"))
    sizes = {f.name: len(f.read_text().splitlines()) for f in (PKG / "runner").glob("*.py")}
    assert max(sizes.values()) <= 400, sizes
