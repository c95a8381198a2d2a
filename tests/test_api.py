"""cdmodels reaches gtrefine only through gtrefine.api, and the layers of gtrefine point one way."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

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


def _exception_classes(path: Path, known: set[str]) -> list[str]:
    """Classes of the module deriving (by name) from an exception class: a built-in one, or one in
    ``known``."""
    import builtins

    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if not isinstance(node, ast.ClassDef):
            continue
        bases = {
            base.attr if isinstance(base, ast.Attribute) else getattr(base, "id", "")
            for base in node.bases
        }
        builtin = {
            name
            for name in bases
            if isinstance(getattr(builtins, name, None), type)
            and issubclass(getattr(builtins, name), BaseException)
        }
        if builtin or bases & known or "ClickException" in bases:
            found.append(node.name)
    return found


def test_every_error_class_lives_in_its_packages_errors_module():
    import cdmodels.errors
    import gtrefine.errors

    known = {
        name
        for module in (gtrefine.errors, cdmodels.errors)
        for name, value in vars(module).items()
        if isinstance(value, type) and issubclass(value, BaseException)
    }
    assert {"UserError", "QualityError", "DamagedFile", "CloudError"} <= known
    offenders = [
        f"{path.relative_to(REPO)}: {name}"
        for package in ("gtrefine", "cdmodels")
        for path in sorted((REPO / package).rglob("*.py"))
        if path.name != "errors.py"
        for name in _exception_classes(path, known)
    ]
    assert offenders == []


def test_the_cdmodels_command_line_converts_no_builtin_error_wholesale():
    """A ValueError or OSError raised by a bug keeps its traceback: no command catches them all."""
    tree = ast.parse((REPO / "cdmodels" / "cli.py").read_text())
    caught = [
        ast.unparse(handler.type)
        for handler in ast.walk(tree)
        if isinstance(handler, ast.ExceptHandler) and handler.type is not None
    ]
    assert not [text for text in caught if "ValueError" in text or "OSError" in text], caught


@pytest.mark.parametrize("package", ["gtrefine", "cdmodels"])
def test_functions_are_short_and_take_few_parameters(package):
    """At most 60 lines and 8 parameters (self aside) a function; click commands are exempt."""
    offenders = []
    for path in sorted((REPO / package).rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                continue
            if any(".command" in ast.unparse(d) for d in node.decorator_list):
                continue
            args = node.args
            names = [a.arg for a in args.posonlyargs + args.args + args.kwonlyargs]
            count = (
                len([n for n in names if n not in ("self", "cls")])
                + bool(args.vararg)
                + bool(args.kwarg)
            )
            length = node.end_lineno - node.lineno + 1
            if length > 60 or count > 8:
                offenders.append(
                    f"{path.relative_to(REPO)}:{node.lineno} {node.name}: {length} lines, {count} "
                    "parameters"
                )
    assert offenders == []


def test_the_readme_layout_names_every_module():
    """Each module of both packages is named in the README's layout (by its file name)."""
    readme = (REPO / "README.md").read_text()
    layout = readme[readme.index("## Layout") :]
    missing = [
        path.relative_to(REPO).as_posix()
        for package in ("gtrefine", "cdmodels")
        for path in sorted((REPO / package).rglob("*.py"))
        if path.name != "__init__.py" and path.name not in layout
    ]
    assert missing == []
