"""Import layering, read from the source with `ast` (nothing is imported).

- `mjx_envs` (the env) and `s2p_jax` (the learner) never import each other;
  `experiments/` wires them together.
- No module reaches into another module's `_private` names: neither
  `from m import _x` nor `m._x` on an imported project module. A package's own
  modules may import its private modules (`pkg._impl` inside `pkg`).

Instance attributes (`obj._x`) are out of reach of a syntax check; third-party
privates (`mjx._src`) are not the project's to rename.
"""
from __future__ import annotations

import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGES = ("mjx_envs", "s2p_jax", "experiments", "tools", "tests")
# (package, package it must never import)
FORBIDDEN = (("mjx_envs", "s2p_jax"), ("s2p_jax", "mjx_envs"))


def module_name(path: pathlib.Path) -> str:
    """Dotted name of a source file under ROOT (a package's __init__ is the package)."""
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def project_modules() -> dict[str, pathlib.Path]:
    return {module_name(p): p for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))}


def _is_private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _top(name: str) -> str:
    return name.split(".")[0]


def _absolute(module: str, is_package: bool, node: ast.ImportFrom) -> str:
    """The absolute module a `from ... import` names (relative imports resolved)."""
    if not node.level:
        return node.module or ""
    base = module.split(".") if is_package else module.split(".")[:-1]
    base = base[:len(base) - node.level + 1]
    return ".".join(base + ([node.module] if node.module else []))


def _may_use_private(module: str, owner: str) -> bool:
    """Privates of `owner` are for `owner` itself and, for a package, the modules inside it."""
    return module == owner or module.startswith(owner + ".")


def violations(module: str, source: str, is_package: bool = False,
               project: frozenset = frozenset(PACKAGES)) -> list[str]:
    """Every layering break in one module's source, one line each ("module:line: what")."""
    tree = ast.parse(source)
    found: list[str] = []
    modules: dict[str, str] = {}     # local name -> project module it is bound to
    forbidden = [bad for pkg, bad in FORBIDDEN if _top(module) == pkg]

    def imported(node, target: str):
        if _top(target) in forbidden:
            found.append(f"{module}:{node.lineno}: imports {target} ({_top(module)} never imports {_top(target)})")

    def private(node, target: str):
        owner = target.rsplit(".", 1)[0]
        if not _may_use_private(module, owner):
            found.append(f"{module}:{node.lineno}: uses {target}, private to {owner}")

    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                imported(node, alias.name)
                if _top(alias.name) in project:
                    for part in alias.name.split(".")[1:]:
                        if _is_private(part):
                            private(node, alias.name[:alias.name.index(part) + len(part)])
                    local = alias.asname or _top(alias.name)
                    modules[local] = alias.name if alias.asname else _top(alias.name)
        elif isinstance(node, ast.ImportFrom):
            source_module = _absolute(module, is_package, node)
            imported(node, source_module)
            if _top(source_module) not in project:
                continue
            for alias in node.names:
                if _is_private(alias.name):
                    private(node, f"{source_module}.{alias.name}")
                modules[alias.asname or alias.name] = f"{source_module}.{alias.name}"
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant) \
                and isinstance(node.args[0].value, str):
            fn = node.func
            name = fn.attr if isinstance(fn, ast.Attribute) else getattr(fn, "id", "")
            if name in ("import_module", "__import__"):
                imported(node, node.args[0].value)
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and _is_private(node.attr) and isinstance(node.value, ast.Name) \
                and node.value.id in modules:
            private(node, f"{modules[node.value.id]}.{node.attr}")
    return found


def test_checker_catches_each_kind_of_break():
    bad = ("from s2p_jax.agents import sac\n"
           "import s2p_jax.replay as R\n"
           "def f():\n"
           "    import importlib\n"
           "    return importlib.import_module('s2p_jax.train')\n")
    assert len(violations("mjx_envs.env", bad)) == 3
    assert violations("s2p_jax.train", "from mjx_envs import env\n") == [
        "s2p_jax.train:1: imports mjx_envs (s2p_jax never imports mjx_envs)"]
    assert violations("experiments.run", "from mjx_envs import env\nfrom s2p_jax import train\n") == []
    privates = ("from mjx_envs.shapes import _rect\n"
                "from mjx_envs import shapes as S\n"
                "x = S._simplify(1)\n"
                "y = S.TASKS\n")
    assert violations("experiments.oracle", privates) == [
        "experiments.oracle:1: uses mjx_envs.shapes._rect, private to mjx_envs.shapes",
        "experiments.oracle:3: uses mjx_envs.shapes._simplify, private to mjx_envs.shapes"]
    assert violations("mjx_envs.shapes", "from mjx_envs import shapes\nshapes._rect\n") == []
    # a package's own private modules are its own; others' are not
    assert violations("mjx_envs", "from mjx_envs import _impl\n", is_package=True) == []
    assert violations("mjx_envs.env", "from mjx_envs import _impl\n") == []
    assert violations("experiments.run", "from mjx_envs import _impl\n") == [
        "experiments.run:1: uses mjx_envs._impl, private to mjx_envs"]
    # third-party privates are not checked
    assert violations("mjx_envs.env", "from mujoco import mjx\nmjx._src\n") == []


@pytest.mark.parametrize("module", sorted(project_modules()))
def test_module_keeps_the_layering(module):
    path = project_modules()[module]
    assert violations(module, path.read_text(), is_package=path.name == "__init__.py") == []
