"""cdmodels reaches gtrefine only through gtrefine.api, and the layers of gtrefine point one way."""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).parents[1]
# A module of each layer may import only from the layers listed for it (and the standard library,
# third-party packages, and gtrefine's base modules: errors, config, __init__).
ALLOWED = {
    "core": {"core"},
    "datasets": {"datasets", "io"},
    "io": {"io", "core"},
    "pipeline": {"pipeline", "core", "datasets", "io"},
    "report": {"report", "pipeline", "core", "datasets", "io"},
    "synth": {"synth", "core", "datasets", "io"},
}
BASE = {"gtrefine", "gtrefine.errors", "gtrefine.config"}


def _imports(path: Path) -> list[str]:
    names = []
    for node in ast.walk(ast.parse(path.read_text())):  # inside functions too
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.append(node.module)
        elif isinstance(node, ast.Import):
            names += [alias.name for alias in node.names]
    return names


def test_cdmodels_uses_only_gtrefines_public_surface():
    offenders = [
        f"{path.relative_to(REPO)}: {name}"
        for path in sorted((REPO / "cdmodels").rglob("*.py"))
        for name in _imports(path)
        if name.startswith("gtrefine") and name != "gtrefine.api"
    ]
    assert offenders == []


def test_gtrefine_layers_point_one_way():
    offenders = []
    for layer, allowed in ALLOWED.items():
        for path in sorted((REPO / "gtrefine" / layer).rglob("*.py")):
            for name in _imports(path):
                if not name.startswith("gtrefine") or name in BASE:
                    continue
                target = name.split(".")[1]
                if target not in allowed:
                    offenders.append(f"{path.relative_to(REPO)} imports {name}")
    assert offenders == []


def test_the_base_modules_import_nothing_above_them():
    for module in ("errors.py", "config.py"):
        names = [n for n in _imports(REPO / "gtrefine" / module) if n.startswith("gtrefine")]
        assert set(names) <= {"gtrefine.errors"}, (module, names)
