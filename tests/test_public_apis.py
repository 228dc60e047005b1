"""The service uses only the public APIs of its frameworks: a private name breaks on their next release.

A private name is `_`-prefixed (dunders are public protocol). Imports are checked exactly; for
attributes, a `_name` the service reads (`obj._name`, `getattr(obj, "_name")`) must be one the
service itself defines somewhere, since anything else belongs to a library.
"""

from __future__ import annotations

import ast
from pathlib import Path

SERVICE = Path(__file__).resolve().parent.parent / "service"
FRAMEWORKS = ("fastapi", "starlette", "pydantic", "pydantic_settings", "fastapi_offline")
STANDARD_LIBRARY = {("os", "_exit"), ("argparse", "_SubParsersAction")}
"""Underscored names the standard library documents (os._exit) or types with (argparse's)."""


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _trees() -> dict[Path, ast.Module]:
    return {path: ast.parse(path.read_text(), str(path)) for path in sorted(SERVICE.rglob("*.py"))}


def _framework(module: str) -> bool:
    return module.split(".")[0] in FRAMEWORKS


def test_no_private_module_or_name_of_a_framework_is_imported() -> None:
    found = []
    for path, tree in _trees().items():
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                found += [
                    (path.name, node.lineno, alias.name)
                    for alias in node.names
                    if _framework(alias.name) and any(_private(p) for p in alias.name.split("."))
                ]
            elif isinstance(node, ast.ImportFrom) and node.module and _framework(node.module):
                parts = node.module.split(".")
                found += [
                    (path.name, node.lineno, f"{node.module}.{alias.name}")
                    for alias in node.names
                    if any(_private(p) for p in parts) or _private(alias.name)
                ]
    assert not found, f"private framework names imported: {found}"


def _defined_names(trees: dict[Path, ast.Module]) -> set[str]:
    """Every name the service defines: functions, classes, assigned names and attributes, arguments."""
    names: set[str] = set()
    for tree in trees.values():
        for node in ast.walk(tree):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
                names.add(node.name)
            elif isinstance(node, ast.Name) and isinstance(node.ctx, ast.Store):
                names.add(node.id)
            elif isinstance(node, ast.Attribute) and isinstance(node.ctx, ast.Store):
                names.add(node.attr)
            elif isinstance(node, ast.arg):
                names.add(node.arg)
            elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
                names.add(node.target.id)
    return names


def test_no_private_attribute_of_anything_but_the_service_is_read() -> None:
    trees = _trees()
    ours = _defined_names(trees)
    found = []
    for path, tree in trees.items():
        for node in ast.walk(tree):
            name = None
            if isinstance(node, ast.Attribute) and isinstance(node.ctx, ast.Load):
                base = node.value.id if isinstance(node.value, ast.Name) else None
                name = None if (base, node.attr) in STANDARD_LIBRARY else node.attr
            elif (
                isinstance(node, ast.Call)
                and isinstance(node.func, ast.Name)
                and node.func.id in ("getattr", "hasattr", "setattr")
                and len(node.args) >= 2
                and isinstance(node.args[1], ast.Constant)
                and isinstance(node.args[1].value, str)
            ):
                name = node.args[1].value
            if name is not None and _private(name) and name not in ours:
                found.append((path.relative_to(SERVICE).as_posix(), node.lineno, name))
    assert not found, f"private attributes of libraries read: {found}"


def test_the_walker_finds_what_it_looks_for(tmp_path: Path) -> None:
    """The checks above would see a private import and a foreign private attribute."""
    tree = ast.parse("from starlette._utils import get_route_path\nx = request._body\n")
    imports = [n for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
    assert imports and any(_private(p) for p in (imports[0].module or "").split("."))
    attrs = [n.attr for n in ast.walk(tree) if isinstance(n, ast.Attribute) and isinstance(n.ctx, ast.Load)]
    assert attrs == ["_body"] and "_body" not in _defined_names({tmp_path: tree})
