"""The package's layers import downward only, and ``tools/`` holds command-line programs only.

Layers, lowest first (README, "Layout"): a module may import from its own layer and the ones below,
never from one above. The import graph is read from the source with ``ast`` (imports inside
functions included), so nothing is imported to check it.
"""

from __future__ import annotations

import ast
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SRC = REPO / "src"
PACKAGE = "lerobot_dsvla"

LAYERS: tuple[tuple[str, ...], ...] = (
    ("neurons", "presets"),
    ("policies", "data"),
    ("envs", "experts", ""),  # "" is the package root: registration of the policy and env types
    ("analysis",),
    ("benchmark",),
    ("tools",),
)
"""Top-level parts of ``lerobot_dsvla``, by layer."""

RANK = {part: rank for rank, parts in enumerate(LAYERS) for part in parts}


def module_name(path: Path) -> str:
    """Dotted module name of a source file under ``src/``."""
    parts = list(path.relative_to(SRC).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def is_module(name: str) -> bool:
    """Whether dotted ``name`` is a module or package of the source tree."""
    path = SRC.joinpath(*name.split("."))
    return path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()


def imported_modules(source: str, module: str, is_package: bool) -> set[str]:
    """The ``lerobot_dsvla`` modules that ``source`` (module ``module``) imports, anywhere in it."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".") if is_package else module.split(".")[:-1]
                base = base[: len(base) - node.level + 1]
                name = ".".join([*base, node.module] if node.module else base)
            else:
                name = node.module or ""
            # `from a import b` imports the module `a.b` where there is one, else names of `a`.
            found.update(
                f"{name}.{alias.name}" if is_module(f"{name}.{alias.name}") else name for alias in node.names
            )
        elif (
            isinstance(node, ast.Call)
            and getattr(node.func, "attr", getattr(node.func, "id", None)) == "import_module"
            and node.args
            and isinstance(node.args[0], ast.Constant)
            and isinstance(node.args[0].value, str)
        ):
            found.add(node.args[0].value)
    return {name for name in found if name == PACKAGE or name.startswith(PACKAGE + ".")}


def part_of(module: str) -> str:
    """Top-level part of a ``lerobot_dsvla`` module: ``lerobot_dsvla.envs.timing`` -> ``envs``."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def upward_imports(source: str, module: str, is_package: bool = False) -> list[str]:
    """Imports of ``module`` that reach a layer above its own, as readable lines."""
    rank = RANK[part_of(module)]
    return [
        f"{module} imports {target} ({part_of(target) or 'package root'} is above "
        f"{part_of(module) or 'package root'})"
        for target in sorted(imported_modules(source, module, is_package))
        if RANK.get(part_of(target), -1) > rank
    ]


def source_files() -> list[Path]:
    return sorted((SRC / PACKAGE).rglob("*.py"))


def test_every_part_of_the_package_has_a_layer():
    parts = {part_of(module_name(path)) for path in source_files()}
    unplaced = sorted(parts - RANK.keys())
    assert not unplaced, f"place {unplaced} in LAYERS (and in the README's Layout section)"


def test_no_module_imports_from_a_layer_above_it():
    violations = []
    for path in source_files():
        module = module_name(path)
        violations += upward_imports(path.read_text(), module, path.name == "__init__.py")
    assert not violations, "\n".join(violations)


@pytest.mark.parametrize(
    ("module", "source", "is_package", "expected"),
    [
        ("lerobot_dsvla.envs.recording", "from lerobot_dsvla.benchmark import timing", False, 1),
        ("lerobot_dsvla.benchmark.run", "def f():\n    from lerobot_dsvla.tools import record", False, 1),
        ("lerobot_dsvla.neurons.dhlif", "from ..policies.dsvla import action_heads", False, 1),
        ("lerobot_dsvla.neurons", "from .dhlif import DHLIFLayer", True, 0),
        ("lerobot_dsvla.neurons.dhlif", "import lerobot_dsvla", False, 1),
        ("lerobot_dsvla.policies.dsvla", "from lerobot_dsvla import envs", True, 1),
        ("lerobot_dsvla.envs.configs", "importlib.import_module('lerobot_dsvla.analysis.report')", False, 1),
        ("lerobot_dsvla.tools.record", "from lerobot_dsvla.experts import ScriptedExpert", False, 0),
    ],
)
def test_the_checker_sees_upward_imports(module, source, is_package, expected):
    assert len(upward_imports(source, module, is_package)) == expected


def test_tools_hold_command_line_programs_only():
    scripts = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"].values()
    entry_modules = {target.split(":")[0] for target in scripts}
    tools = {module_name(path) for path in (SRC / PACKAGE / "tools").glob("*.py")}
    libraries = sorted(tools - entry_modules - {f"{PACKAGE}.tools"})
    assert not libraries, f"{libraries} in tools/ are not command-line programs: move them to a library layer"
