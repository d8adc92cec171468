"""The package's layout: the stages are the packages, the foundations (``core/``) import nothing above them,
learners see only the rules, no import cycle, no module over 600 lines, the library never imports the command
line, and stage modules do not import each other.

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

#: The stage packages, in pipeline order: what ``ls chladni_models`` shows a newcomer.
STAGE_PACKAGES = ("core", "plates", "recordings", "tracking", "fitting", "simulation", "learning", "runs", "report",
                  "rig", "assembly", "sweep")
#: The foundations (``core/``) and what each module there may import of the package (nothing above it).
LOW_FLOORS: dict[str, set[str]] = {
    "core.errors": set(),
    "core.task": set(),
    "core.episodes": {"core.task"},
    "core.progress": set(),
    "core.value_iteration": {"core.progress"},
    "core.fileio": {"core.errors", "_version"},
    "core.notes": {"core.errors"},
    "core.tables": {"core.errors", "core.fileio", "core.notes"},
    "core.workers": {"core.fileio"},
    "core.cluster": {"core.errors", "core.progress"},
}
#: What the learners may import of the package besides each other: the episode rules and the episode loop, the
#: value iteration, file IO and errors.
LEARNER_IMPORTS = {"core.task", "core.episodes", "core.value_iteration", "core.progress", "core.fileio",
                   "core.errors"}
#: The longest a module may be, lines.
MAX_MODULE_LINES = 600


def package_imports(path: Path, package_root: Path, package: str = "chladni_models",
                    skip_type_checking: bool = False) -> set[str]:
    """The modules of ``package`` that the file at ``path`` imports, as dotted names below the package
    (``"tracking.core"``; ``""`` for the package itself), relative imports resolved; with ``skip_type_checking``,
    not those under ``if TYPE_CHECKING:`` (no run-time edge)."""
    rel = path.relative_to(package_root).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
        here = parts
    else:
        here = parts[:-1]
    found: set[str] = set()
    tree = ast.parse(path.read_text(), filename=str(path))
    hidden: set[int] = set()
    if skip_type_checking:
        for node in ast.walk(tree):
            if isinstance(node, ast.If) and getattr(node.test, "id", getattr(node.test, "attr", "")) == "TYPE_CHECKING":
                hidden.update(id(n) for child in node.body for n in ast.walk(child))
    for node in ast.walk(tree):
        if id(node) in hidden:
            continue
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
    """Messages for every low module that imports a package module it may not (a name inside a module counts as
    the module: ``core.errors.InputError`` is ``core.errors``)."""
    out = []
    for name, allowed in floors.items():
        path = package_root / (name.replace(".", "/") + ".py")
        if not path.exists():
            continue
        imported = {_module_of(i, package_root) for i in package_imports(path, package_root)} - {name}
        for bad in sorted(imported - allowed):
            out.append(f"{name} imports {bad or 'the package root'} (allowed: {', '.join(sorted(allowed)) or 'none'})")
    return out


def _module_of(dotted: str, package_root: Path) -> str:
    """The module or package that a dotted import names (``core.errors.InputError`` -> ``core.errors``)."""
    parts = dotted.split(".") if dotted else []
    while parts:
        base = package_root.joinpath(*parts)
        if base.with_suffix(".py").is_file() or (base / "__init__.py").is_file():
            return ".".join(parts)
        parts = parts[:-1]
    return ""


def import_graph(package_root: Path) -> dict[str, set[str]]:
    """Module -> the package modules it imports at run time (imports under ``if TYPE_CHECKING:`` left out; a
    package stands for its ``__init__``)."""
    graph: dict[str, set[str]] = {}
    for path in sorted(package_root.rglob("*.py")):
        rel = path.relative_to(package_root).with_suffix("")
        parts = list(rel.parts[:-1] if rel.parts[-1] == "__init__" else rel.parts)
        name = ".".join(parts)
        graph[name] = {_module_of(i, package_root) for i in package_imports(path, package_root,
                                                                             skip_type_checking=True)} - {name}
    return graph


def import_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, ()):
            if w not in graph:
                continue
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return cycles


def test_low_floors_import_nothing_above_them():
    assert floor_violations(PACKAGE, LOW_FLOORS) == []


def test_the_check_fails_when_a_low_module_imports_a_higher_one(tmp_path):
    root = tmp_path / "chladni_models"
    (root / "core").mkdir(parents=True)
    (root / "plates").mkdir()
    for name in ("__init__", "errors", "fileio", "notes", "tables", "task"):
        (root / "core" / f"{name}.py").write_text("")
    (root / "plates" / "__init__.py").write_text("")
    (root / "plates" / "model.py").write_text("")
    (root / "simulation.py").write_text("")
    (root / "core" / "task.py").write_text("import numpy as np\n\ndef f():\n    from ..simulation import Simulator\n")
    (root / "core" / "tables.py").write_text("from ..plates import model\nfrom .fileio import json_safe\n")
    (root / "core" / "errors.py").write_text("from chladni_models.plates.model import PlateModel\n")
    (root / "core" / "fileio.py").write_text("from .errors import InputError\n")
    found = floor_violations(root, LOW_FLOORS)
    assert found == ["core.errors imports plates.model (allowed: none)",
                     "core.task imports simulation (allowed: none)",
                     "core.tables imports plates (allowed: core.errors, core.fileio, core.notes)"]


def test_the_foundations_import_no_stage():
    for path in sorted((PACKAGE / "core").glob("*.py")):
        imported = top_level(package_imports(path, PACKAGE)) - {"core", "_version"}
        assert not imported, f"core/{path.name} imports {sorted(imported)}"


def test_learners_import_only_the_rules_the_episode_loop_the_value_iteration_file_io_and_errors():
    files = sorted((PACKAGE / "learning").glob("*.py"))
    assert files, "chladni_models/learning/ has no modules"
    for path in files:
        imported = {_module_of(i, PACKAGE) for i in package_imports(path, PACKAGE)}
        imported = {i for i in imported if i.split(".")[0] != "learning"}
        assert imported <= LEARNER_IMPORTS, f"{path.name} imports {sorted(imported - LEARNER_IMPORTS)}"


def test_the_stages_are_the_packages_a_newcomer_sees():
    entries = {p.name for p in PACKAGE.iterdir() if not p.name.startswith((".", "__pycache__"))}
    packages = {p for p in entries if (PACKAGE / p / "__init__.py").is_file()}
    assert packages == set(STAGE_PACKAGES)
    # Besides the stage packages only the package's own files: the root, the curated API, the version.
    assert {p for p in entries - packages if p.endswith(".py")} == {"__init__.py", "api.py", "_version.py"}
    doc = (PACKAGE / "__init__.py").read_text()
    positions = [doc.index(f"chladni_models.{p}`") for p in STAGE_PACKAGES]
    assert positions == sorted(positions), "the package docstring lists the stages out of pipeline order"


def test_no_import_cycle():
    assert import_cycles(import_graph(PACKAGE)) == []


def test_the_cycle_check_finds_a_cycle_through_a_package_init(tmp_path):
    root = tmp_path / "chladni_models"
    (root / "a").mkdir(parents=True)
    (root / "a" / "__init__.py").write_text("from .x import f\n")
    (root / "a" / "x.py").write_text("def f():\n    from chladni_models.a import g\n")
    (root / "b.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from .a import x\n")
    assert import_cycles(import_graph(root)) == [["a", "a.x"]]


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
def test_no_module_is_longer_than_600_lines(path):
    lines = path.read_text().count("\n")
    assert lines <= MAX_MODULE_LINES, f"{path.relative_to(REPO)} has {lines} lines (at most {MAX_MODULE_LINES})"


def test_the_tests_mirror_the_package_layout():
    tests = REPO / "tests"
    folders = {p.name for p in tests.iterdir() if p.is_dir() and not p.name.startswith((".", "__"))}
    assert folders == set(STAGE_PACKAGES)
    names = [p.name for p in tests.rglob("test_*.py")]
    assert len(names) == len(set(names)), "two test modules share a name (pytest imports them by basename)"
