"""The package's layers (docs/architecture.md): every import, at module level or inside a function, points down
the layer list or stays in its layer, and the import graph has no cycle."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
DOC = Path(__file__).resolve().parents[1] / "docs" / "architecture.md"

# Top to bottom; a module may import from its own layer and the layers below it. A name ending in `.` is a package
# prefix (`apclab.agents.` covers its modules); the longest match wins.
LAYERS: list[tuple[str, tuple[str, ...]]] = [
    ("entry points", ("apclab.cli", "apclab.__main__", "apclab.demo", "apclab.vision.cli")),
    ("reproduce", ("apclab.reproduce", "apclab.reproduce.")),
    ("experiments", ("apclab.experiments", "apclab.experiments.")),
    ("agents", ("apclab.agents", "apclab.agents.", "apclab.wrappers")),
    ("trainers and evaluation", ("apclab.training", "apclab.vision.training", "apclab.evaluation",
                                 "apclab.vision.evaluation", "apclab.analysis", "apclab.bayes", "apclab.plots")),
    ("run loop", ("apclab.runloop", "apclab.checkpoint", "apclab.distributed", "apclab.inference")),
    ("models", ("apclab.models", "apclab.models.", "apclab.vision.model", "apclab.vision.batchnorm",
                "apclab.kernels", "apclab.online_kernels")),
    ("collection", ("apclab.collect",)),
    ("data formats", ("apclab.data", "apclab.vision.frames")),
    ("environments", ("apclab.envs", "apclab.envs.")),
    ("base", ("apclab", "apclab.config", "apclab.errors", "apclab.fileio", "apclab.assets", "apclab.vision")),
]


def module_name(path: Path) -> str:
    parts = list(path.relative_to(SRC).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def modules() -> dict[str, Path]:
    return {module_name(p): p for p in sorted((SRC / "apclab").rglob("*.py"))}


def imports(name: str, path: Path, known: set[str]) -> set[str]:
    """The apclab modules `name` imports, anywhere in its file (`from apclab import x` counts as apclab.x when
    x is a module)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.startswith("apclab")}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package.split(".")[: len(package.split(".")) - node.level + 1] + [base]).strip(".")
            if not base.startswith("apclab"):
                continue
            for a in node.names:
                found.add(f"{base}.{a.name}" if f"{base}.{a.name}" in known else base)
    return {m for m in found if m in known and m != name}


def layer_of(name: str) -> int:
    best, layer = -1, None
    for i, (_, members) in enumerate(LAYERS):
        for m in members:
            if (m.endswith(".") and name.startswith(m) and len(m) > best) or (name == m and len(m) + 1 > best):
                best, layer = len(m) + (0 if m.endswith(".") else 1), i
    if layer is None:
        pytest.fail(f"{name} is in no layer of tests/test_architecture.py (and docs/architecture.md)")
    return layer


def graph() -> dict[str, set[str]]:
    mods = modules()
    return {n: imports(n, p, set(mods)) for n, p in mods.items()}


def test_every_module_has_a_layer():
    for name in modules():
        layer_of(name)


def test_no_import_points_up_the_layer_list():
    up = [f"{a} ({LAYERS[layer_of(a)][0]}) imports {b} ({LAYERS[layer_of(b)][0]})"
          for a, deps in graph().items() for b in sorted(deps) if layer_of(b) < layer_of(a)]
    assert not up, "\n".join(up)


def test_no_import_cycle():
    g = graph()
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    cycles: list[list[str]] = []

    def visit(n: str, path: list[str]) -> None:
        state[n] = 1
        for m in sorted(g[n]):
            if state.get(m) == 1:
                cycles.append(path[path.index(m):] + [m] if m in path else [n, m])
            elif m not in state:
                visit(m, path + [m])
        state[n] = 2

    for n in sorted(g):
        if n not in state:
            visit(n, [n])
    assert not cycles, "\n".join(" -> ".join(c) for c in cycles)


def test_a_cycle_and_an_upward_import_are_found(tmp_path):
    """The checks themselves: a module that imports the CLI, and two that import each other, are caught."""
    (tmp_path / "apclab").mkdir()
    (tmp_path / "apclab" / "__init__.py").write_text("")
    (tmp_path / "apclab" / "data.py").write_text("from apclab import cli\nimport apclab.collect\n")
    (tmp_path / "apclab" / "collect.py").write_text("def f():\n    from apclab.data import x\n")
    (tmp_path / "apclab" / "cli.py").write_text("")
    known = {"apclab", "apclab.data", "apclab.collect", "apclab.cli"}
    data_imports = imports("apclab.data", tmp_path / "apclab" / "data.py", known)
    assert data_imports == {"apclab.cli", "apclab.collect"}
    assert layer_of("apclab.cli") < layer_of("apclab.data")  # data -> cli points up
    assert imports("apclab.collect", tmp_path / "apclab" / "collect.py", known) == {"apclab.data"}


def test_docs_list_the_layers():
    text = DOC.read_text(encoding="utf-8")
    for title, members in LAYERS:
        assert f"**{title}**" in text, title
        for m in members:
            assert f"`{m.rstrip('.')}" in text, m
