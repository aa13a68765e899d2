"""The project's import rules, checked over the source with ``ast`` (no module is imported).

- ``app/bandit`` (the core) imports only itself, the standard library, numpy, scipy and pydantic;
- nothing in ``app/`` imports ``sim`` or ``tests``;
- ``sim/`` imports of ``app`` only the core, ``app.bandit`` (the service runs as a subprocess);
- ``scripts/`` and ``docs/scripts/`` import no ``tests`` module;
- a leading-underscore name is private to its package: no module imports one (``from m import
  _x``, ``import m._x``, or ``m._x`` on an imported module) from outside the package it lives in.
"""

from __future__ import annotations

import ast
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

__all__ = ["CORE_LIBRARIES", "Violation", "check_file", "check_tree", "module_name"]

CORE_LIBRARIES = ("numpy", "scipy", "pydantic")
CHECKED = ("app", "sim", "tests", "scripts", "migrations", "docs/scripts")


@dataclass(frozen=True)
class Violation:
    path: str
    line: int
    rule: str
    imported: str

    def __str__(self) -> str:
        return f"{self.path}:{self.line}: {self.rule}: {self.imported}"


def module_name(root: Path, path: Path) -> str:
    """``app/bandit/policy.py`` -> ``app.bandit.policy``; a package's ``__init__`` is the package."""
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _package(module: str, is_package: bool) -> str:
    return module if is_package else module.rpartition(".")[0]


def _is_module(root: Path, dotted: str) -> bool:
    base = root.joinpath(*dotted.split("."))
    return base.with_suffix(".py").exists() or (base / "__init__.py").exists()


def _imports(tree: ast.AST, module: str, is_package: bool) -> Iterator[tuple[int, str, list[str]]]:
    """(line, imported module, names taken from it) of every import, relative ones resolved."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name, []
        elif isinstance(node, ast.ImportFrom):
            target = node.module or ""
            if node.level:
                base = _package(module, is_package).split(".")
                base = base[: len(base) - (node.level - 1)] if node.level > 1 else base
                target = ".".join([*base, target] if target else base)
            yield node.lineno, target, [a.name for a in node.names]


def _private_part(dotted: str) -> str | None:
    """The first private component of a dotted name and what precedes it, e.g. ``a._b.c`` -> ``a``."""
    parts = dotted.split(".")
    for i, part in enumerate(parts):
        if _private(part):
            return ".".join(parts[:i])
    return None


def _owner_ok(importer_module: str, importer_is_package: bool, owner_package: str) -> bool:
    """A private name of package ``owner_package`` may be used inside that package only."""
    inside = _package(importer_module, importer_is_package)
    return inside == owner_package or inside.startswith(owner_package + ".")


def _boundary_rules(rel: str, target: str) -> list[str]:
    top = target.split(".")[0]
    rules = []
    if rel.startswith("app/bandit/"):
        project = top in ("app", "sim", "tests", "scripts", "migrations", "docs")
        if project and not (target == "app.bandit" or target.startswith("app.bandit.")):
            rules.append("app/bandit imports only itself")
        elif not project and top not in CORE_LIBRARIES and top not in sys.stdlib_module_names:
            rules.append("app/bandit imports only the standard library, numpy, scipy and pydantic")
    if rel.startswith("app/") and top in ("sim", "tests"):
        rules.append("app imports neither sim nor tests")
    if rel.startswith("sim/") and top == "app" and not (target == "app.bandit" or target.startswith("app.bandit.")):
        rules.append("sim imports of app only the core, app.bandit")
    if rel.startswith(("scripts/", "docs/scripts/")) and top == "tests":
        rules.append("scripts import no test module")
    return rules


def check_file(root: Path, path: Path) -> list[Violation]:
    """Every violation of the rules in one source file under ``root``."""
    rel = path.relative_to(root).as_posix()
    module = module_name(root, path)
    is_package = path.name == "__init__.py"
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=rel)
    out: list[Violation] = []
    modules_bound: dict[str, str] = {}  # local name -> the project module it refers to
    for line, target, names in _imports(tree, module, is_package):
        if target == "__future__":
            continue
        out += [Violation(rel, line, rule, target) for rule in _boundary_rules(rel, target)]
        owner = _private_part(target)
        if owner is not None and not _owner_ok(module, is_package, owner):
            out.append(Violation(rel, line, "a private module is imported from outside its package", target))
        for name in names:
            if _private(name) and not _owner_ok(module, is_package, target if _is_module(root, target + "." + name)
                                                   or _is_package(root, target) else target.rpartition(".")[0]):
                out.append(Violation(rel, line, "a private name is imported from outside its package",
                                     f"{target}.{name}"))
            elif _is_module(root, f"{target}.{name}"):
                modules_bound[name] = f"{target}.{name}"
        if not names and _is_module(root, target):
            modules_bound[target.split(".")[0]] = target.split(".")[0]
    out += _private_attributes(root, tree, rel, module, is_package, modules_bound)
    return out


def _is_package(root: Path, dotted: str) -> bool:
    return (root.joinpath(*dotted.split(".")) / "__init__.py").exists()


def _private_attributes(root: Path, tree: ast.AST, rel: str, module: str, is_package: bool,
                        bound: dict[str, str]) -> list[Violation]:
    """``m._x`` where ``m`` names an imported project module outside the importer's package."""
    aliases: dict[str, str] = dict(bound)
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.asname and _is_module(root, alias.name):
                    aliases[alias.asname] = alias.name
        elif isinstance(node, ast.ImportFrom):
            for alias in node.names:
                if alias.asname and alias.name in bound:
                    aliases[alias.asname] = bound[alias.name]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and _private(node.attr):
            target = aliases.get(node.value.id)
            if target is not None and not _owner_ok(module, is_package, _package(target, _is_package(root, target))):
                out.append(Violation(rel, node.lineno, "a private name is used from outside its package",
                                     f"{target}.{node.attr}"))
    return out


def check_tree(root: Path) -> list[Violation]:
    """Every violation in the checked folders of the project at ``root``."""
    out: list[Violation] = []
    for folder in CHECKED:
        for path in sorted((root / folder).rglob("*.py")):
            if ".venv" in path.parts:
                continue
            out += check_file(root, path)
    return out
