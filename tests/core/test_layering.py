"""The layers of ``addon/``: the core and the segmenters never reach up into the bridge or UI.

``addon/core`` and ``addon/segmenters`` are pure computation (numpy arrays in, arrays out):
they import neither ``bpy`` nor ``addon.blender`` / ``addon.ui``, so they run and test
without Blender. Benchmark-only code lives in ``headless/benchmark`` and ``tests/``.
"""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PURE = ("core", "segmenters")
UPPER = ("blender", "ui")


def _imports(path: Path):
    """(module, level) of every import statement in ``path``, wherever it stands."""
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, 0
        elif isinstance(node, ast.ImportFrom):
            yield node.module or "", node.level


def _resolve(path: Path, module: str, level: int) -> str:
    """The absolute dotted name an import in ``path`` refers to."""
    if level == 0:
        return module
    package = path.relative_to(ROOT).with_suffix("").parts[:-1]
    base = package[: len(package) - (level - 1)]
    return ".".join((*base, module) if module else base)


def test_pure_layers_never_import_bpy_the_bridge_or_the_ui():
    offenders = []
    for layer in PURE:
        for path in sorted((ROOT / "addon" / layer).rglob("*.py")):
            for module, level in _imports(path):
                name = _resolve(path, module, level)
                top = name.split(".")
                if top[0] in ("bpy", "mathutils", "bmesh") or (top[0] == "addon" and len(top) > 1 and top[1] in UPPER):
                    offenders.append(f"{path.relative_to(ROOT)}: {name}")
    assert offenders == []


def test_resolver_sees_relative_imports_into_the_bridge():
    """The check above can fail: a relative import of the bridge resolves to addon.blender."""
    path = ROOT / "addon" / "core" / "rendering.py"
    assert _resolve(path, "blender.render_cycles", 2) == "addon.blender.render_cycles"
    assert _resolve(path, "scan", 1) == "addon.core.scan"


def test_no_benchmark_code_in_the_addon():
    names = {p.name for p in (ROOT / "addon").rglob("*.py")}
    assert not names & {"synth_rooms.py", "rooms.py", "evaluate.py", "fuzz.py", "tune.py"}
