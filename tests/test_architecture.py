"""The import graph keeps DESIGN's one-way order (docs/PLUGINS.md "Layers").

core <- simulator, renderers <- pipeline <- benchmark <- baselines; the CLI on top; the leaderboard reads
result files and the core only (the dataset module, the errors, the provenance, the scene format and the
images). Every module of every package is parsed (ast, function-local imports included): an import of a
package of a higher layer, or of a peer of the same rank (simulator <-> renderers), fails.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("panoscan", "simulator", "renderers", "benchmark", "baselines", "leaderboard")

#: layer -> rank; a module may import only layers of a lower rank, or its own layer.
RANK = {"core": 0, "simulator": 1, "renderers": 1, "pipeline": 2, "benchmark": 3, "baselines": 4,
        "leaderboard": 4, "cli": 5}
#: what the leaderboard may import besides itself (it reads result files, not the benchmark's code)
LEADERBOARD_ALLOWED = ("core",)


def layer(module: str) -> str:
    """The layer of a dotted module name."""
    parts = module.split(".")
    if parts[0] == "panoscan":
        if len(parts) > 1 and parts[1] in ("cli", "__main__"):
            return "cli"
        if len(parts) > 1 and parts[1] == "pipeline":
            return "pipeline"
        return "core"
    return parts[0]


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def imports(path: Path) -> list[tuple[str, int]]:
    """Every first-party module ``path`` imports (top level and inside functions), with its line."""
    name = module_name(path)
    package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[:len(package) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            out.append((target, node.lineno))
    return [(t, ln) for t, ln in out if t.split(".")[0] in PACKAGES]


def allowed(src: str, dst: str) -> bool:
    """Whether a module of layer ``src`` may import one of layer ``dst``."""
    if src == dst:
        return True
    if src == "leaderboard":
        return dst in LEADERBOARD_ALLOWED
    return RANK[dst] < RANK[src]


def modules() -> list[Path]:
    return sorted(p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py"))


def test_layers_are_known():
    for path in modules():
        assert layer(module_name(path)) in RANK, path


def test_imports_run_one_way():
    bad = []
    n = 0
    for path in modules():
        src = layer(module_name(path))
        for target, line in imports(path):
            n += 1
            dst = layer(target)
            if not allowed(src, dst):
                bad.append(f"{path.relative_to(ROOT)}:{line}: {src} -> {dst} ({target})")
    assert n > 100  # the walk sees the imports
    assert not bad, "imports against core <- simulator/renderers <- pipeline <- benchmark <- baselines " \
                    "(cli on top; leaderboard: core only):\n" + "\n".join(bad)


@pytest.mark.parametrize("src,dst,ok", [("core", "pipeline", False), ("pipeline", "benchmark", False),
                                        ("benchmark", "baselines", False), ("leaderboard", "benchmark", False),
                                        ("simulator", "renderers", False), ("cli", "baselines", True),
                                        ("baselines", "core", True), ("leaderboard", "core", True)])
def test_the_rule_can_fail(src, dst, ok):
    assert allowed(src, dst) is ok


def test_function_local_imports_are_seen(tmp_path):
    f = ROOT / "panoscan" / "registry.py"
    assert any(t == "panoscan.errors" for t, _ in imports(f))
    src = "def f():\n    from benchmark.harness import run\n"
    probe = tmp_path / "probe.py"
    probe.write_text(src)
    tree = ast.parse(probe.read_text())
    assert [n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)] == ["benchmark.harness"]
