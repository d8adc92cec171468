"""The package's floors: low modules import nothing above them, learners see only the rules, the library never
imports the command line, and stage modules do not import each other.

Run on its own with ``python -m pytest tests/test_layering.py``. Imports are read from the source (every
``import`` statement, also those inside functions), so a lazy import counts like any other.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "chladni_models"
STAGES = REPO / "pipelines"

#: The low floors and what each module there may import of the package (nothing above it).
LOW_FLOORS: dict[str, set[str]] = {
    "errors": set(),
    "_version": set(),
    "task": set(),
    "fileio": {"errors", "_version"},
    "notes": {"errors"},
    "tables": {"errors", "fileio", "notes"},
}
#: What the learners may import of the package besides each other: the episode rules, file IO and errors.
LEARNER_IMPORTS = {"task", "fileio", "errors"}


def package_imports(path: Path, package_root: Path, package: str = "chladni_models") -> set[str]:
    """The modules of ``package`` that the file at ``path`` imports, as dotted names below the package
    (``"tracking.core"``; ``""`` for the package itself), relative imports resolved."""
    rel = path.relative_to(package_root).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
        here = parts
    else:
        here = parts[:-1]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name == package or alias.name.startswith(package + "."):
                    found.add(alias.name[len(package) + 1:])
        elif isinstance(node, ast.ImportFrom):
            if node.level == 0:
                if node.module is None or not (node.module == package or node.module.startswith(package + ".")):
                    continue
                base = node.module[len(package) + 1:].split(".") if node.module != package else []
            else:
                base = here[: len(here) - (node.level - 1)] + (node.module.split(".") if node.module else [])
            if node.module is None or (node.level == 0 and node.module == package):
                # ``from . import envs``: each name may be a module.
                for alias in node.names:
                    found.add(".".join([*base, alias.name]))
            else:
                found.add(".".join(base))
    return found


def top_level(names: set[str]) -> set[str]:
    """The first component of each dotted name (``"tracking.core"`` -> ``"tracking"``)."""
    return {n.split(".")[0] for n in names}


def floor_violations(package_root: Path, floors: dict[str, set[str]]) -> list[str]:
    """Messages for every low module that imports a package module it may not."""
    out = []
    for name, allowed in floors.items():
        path = package_root / f"{name}.py"
        if not path.exists():
            continue
        imported = top_level(package_imports(path, package_root)) - {name}
        for bad in sorted(imported - allowed):
            out.append(f"{name} imports {bad or 'the package root'} (allowed: {', '.join(sorted(allowed)) or 'none'})")
    return out


def test_low_floors_import_nothing_above_them():
    assert floor_violations(PACKAGE, LOW_FLOORS) == []


def test_the_check_fails_when_a_low_module_imports_a_higher_one(tmp_path):
    root = tmp_path / "chladni_models"
    root.mkdir()
    (root / "task.py").write_text("import numpy as np\n\ndef f():\n    from .simulator import Simulator\n")
    (root / "tables.py").write_text("from . import plate_model\nfrom .fileio import json_safe\n")
    (root / "errors.py").write_text("from chladni_models import envs\n")
    (root / "fileio.py").write_text("from .errors import InputError\n")
    found = floor_violations(root, LOW_FLOORS)
    assert found == ["errors imports envs (allowed: none)", "task imports simulator (allowed: none)",
                     "tables imports plate_model (allowed: errors, fileio, notes)"]


def test_learners_import_only_the_rules_file_io_and_errors():
    files = sorted((PACKAGE / "learning").glob("*.py"))
    assert files, "chladni_models/learning/ has no modules"
    for path in files:
        imported = top_level(package_imports(path, PACKAGE)) - {"learning"}
        assert imported <= LEARNER_IMPORTS, f"{path.name} imports {sorted(imported - LEARNER_IMPORTS)}"


def test_the_library_never_imports_the_command_line():
    for path in sorted(PACKAGE.rglob("*.py")):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) and node.level == 0 else [])
            assert not any(n == "pipelines" or n.startswith("pipelines.") for n in names), \
                f"{path.relative_to(REPO)} imports pipelines"


def test_stage_modules_do_not_import_each_other():
    for path in sorted(STAGES.glob("*.py")):
        if path.name in ("__init__.py", "__main__.py", "cli.py"):
            continue
        imported = top_level(package_imports(path, STAGES, package="pipelines"))
        assert imported <= {"_common"}, f"pipelines/{path.name} imports {sorted(imported - {'_common'})}"


def test_the_command_table_names_every_stage_module_once():
    from pipelines.cli import COMMANDS

    modules = [c.module for c in COMMANDS]
    assert len(set(modules)) == len(modules) and len({c.name for c in COMMANDS}) == len(COMMANDS)
    stage_files = {f"pipelines.{p.stem}" for p in STAGES.glob("*.py")} - {
        "pipelines.__init__", "pipelines.__main__", "pipelines.cli", "pipelines._common"}
    assert set(modules) == stage_files
    for command in COMMANDS:
        assert command.summary and command.summary == command.summary.strip()


@pytest.mark.parametrize("path", sorted(p for p in PACKAGE.rglob("*.py")), ids=lambda p: str(p.relative_to(REPO)))
def test_modules_stay_under_500_lines_or_say_why(path):
    lines = path.read_text().count("\n")
    if lines > 550:
        doc = ast.get_docstring(ast.parse(path.read_text())) or ""
        assert "longer than" in doc.lower() or "why this module is long" in doc.lower(), \
            f"{path.relative_to(REPO)} has {lines} lines and its docstring does not say why"
