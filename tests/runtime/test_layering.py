"""The runtime layer imports nothing from builders/ or commands/, and builders/memory has no import cycle."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

import workbench

PKG = Path(workbench.__file__).parent


def _imports(path: Path, *, top_level_only: bool = False) -> list[tuple[str, int]]:
    """(imported module, line) of every import in a file (relative imports resolved against its package)."""
    tree = ast.parse(path.read_text())
    nodes = tree.body if top_level_only else list(ast.walk(tree))
    pkg = ".".join(path.relative_to(PKG.parent).with_suffix("").parts[:-1])
    out = []
    for node in nodes:
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(pkg.split(".")[: len(pkg.split(".")) - node.level + 1] + ([base] if base else []))
            out.append((base, node.lineno))
    return out


def test_runtime_imports_nothing_from_builders_or_commands():
    files = sorted((PKG / "runtime").glob("*.py"))
    assert {f.name for f in files} >= {"__init__.py", "vocabulary.py", "prompts.py", "memory.py", "retrieval.py",
                                       "scene.py", "scene_text.py"}
    bad = [f"{f.name}:{line} imports {mod}" for f in files for mod, line in _imports(f)
           if mod.startswith(("workbench.builders", "workbench.commands"))]
    assert bad == []


def test_import_walker_sees_function_level_imports():
    # The test above can fail: a lazy import inside a function is found too.
    f = PKG / "runtime" / "memory.py"
    assert any(mod == "datasets" for mod, _ in _imports(f))  # imported inside to_hf_dataset
    assert not any(mod == "datasets" for mod, _ in _imports(f, top_level_only=True))


def test_runtime_loads_without_builders():
    code = ("import sys, workbench.runtime.memory, workbench.runtime.retrieval, workbench.runtime.scene_text, "
            "workbench.runtime.prompts; "
            "print(sorted(m for m in sys.modules if m.startswith(('workbench.builders', 'workbench.commands'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=PKG.parent).stdout.strip()
    assert out == "[]"


MEMORY = sorted(p.stem for p in (PKG / "builders" / "memory").glob("*.py") if p.stem != "__init__")


@pytest.mark.parametrize("name", MEMORY)
def test_each_memory_module_imports_alone(name):
    subprocess.run([sys.executable, "-c", f"import workbench.builders.memory.{name}"], check=True, cwd=PKG.parent)


def test_memory_modules_have_no_cycle_and_no_lazy_sibling_imports():
    graph = {}
    lazy = []
    for name in MEMORY:
        f = PKG / "builders" / "memory" / f"{name}.py"
        top = {m for m, _ in _imports(f, top_level_only=True)}
        every = _imports(f)
        sib = {m.rsplit(".", 1)[-1] for m in top if m.startswith("workbench.builders.memory.")}
        graph[name] = sib
        lazy += [f"{name}:{line} {m}" for m, line in every
                 if m.startswith("workbench.builders.memory.") and m not in top]
    assert lazy == []  # a function-level sibling import would hide a cycle
    # teachers -> teacher_llm is a plugin registry by name (importlib), not an import: not in the graph.
    seen: dict[str, int] = {}

    def visit(n: str, stack: tuple[str, ...]) -> None:
        assert n not in stack, f"import cycle {' -> '.join((*stack, n))}"
        if seen.get(n):
            return
        for m in sorted(graph.get(n, ())):
            visit(m, (*stack, n))
        seen[n] = 1

    for n in graph:
        visit(n, ())
    assert graph["bank"] >= {"config", "experiences", "fewshot", "reflection"}
    assert "bank" not in graph["fewshot"] | graph["reflection"]
