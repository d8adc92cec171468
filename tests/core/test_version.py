"""The code's identity in provenance: the version names many programs, the commit and the dirty flag name one."""

from __future__ import annotations

import importlib.util
import shutil
import subprocess
from pathlib import Path

import pytest

from chladni_models._version import __version__, code_identity, code_line
from chladni_models.core.fileio import provenance

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.skipif(not (REPO / ".git").exists() or shutil.which("git") is None,
                    reason="the package does not run from a git checkout here")
def test_provenance_names_the_commit_and_whether_the_checkout_had_changes():
    code_identity.cache_clear()  # asked of git once per process: ask it now, beside the test's own git calls
    head = subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True, text=True,
                          check=True).stdout.strip()
    dirty = bool(subprocess.run(["git", "-C", str(REPO), "status", "--porcelain", "--untracked-files=no"],
                                capture_output=True, text=True, check=True).stdout.strip())
    record = provenance("test")
    assert record["package_version"] == __version__
    assert record["package_commit"] == head and record["package_dirty"] is dirty
    assert code_line().startswith(f"{__version__} (commit {head[:12]}")
    assert ("with uncommitted changes" in code_line()) is dirty


def test_outside_a_checkout_the_version_alone(tmp_path):
    # The same module, installed where there is no git checkout (as from a wheel).
    copy = tmp_path / "site" / "chladni_models" / "_version.py"
    copy.parent.mkdir(parents=True)
    shutil.copy(REPO / "chladni_models" / "_version.py", copy)
    spec = importlib.util.spec_from_file_location("installed_version", copy)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.code_identity() == {"version": __version__, "commit": None, "dirty": None}
    assert module.code_line() == __version__
    assert code_identity()["version"] == __version__
