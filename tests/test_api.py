"""``chladni_models.api`` is complete: it exports exactly the union of the public modules' ``__all__``."""

from __future__ import annotations

import importlib
import pkgutil

import chladni_models
import chladni_models.api as api

#: Modules that are not part of the public surface (the package root, the API itself, the version holder).
NOT_PUBLIC = {"chladni_models", "chladni_models.api", "chladni_models._version"}


def public_modules() -> list[str]:
    """Every module and subpackage directly below ``chladni_models`` (a subpackage's ``__init__`` re-exports)."""
    return sorted(f"chladni_models.{m.name}" for m in pkgutil.iter_modules(chladni_models.__path__)
                  if f"chladni_models.{m.name}" not in NOT_PUBLIC)


def test_every_public_module_declares_its_public_names():
    for name in public_modules():
        module = importlib.import_module(name)
        assert isinstance(getattr(module, "__all__", None), list | tuple), f"{name} has no __all__"
        for public in module.__all__:
            assert hasattr(module, public), f"{name}.__all__ names {public}, which it does not define"


def test_api_exports_exactly_the_union_of_the_modules_public_names():
    union = {}
    for name in public_modules():
        module = importlib.import_module(name)
        for public in module.__all__:
            union.setdefault(public, getattr(module, public))
    assert set(api.__all__) == set(union)
    assert len(api.__all__) == len(set(api.__all__))
    for public, obj in union.items():
        assert getattr(api, public) is obj, f"api.{public} is not the module's object"


def test_api_covers_every_stage():
    for name in ("PlateModel", "read_mat_maps", "reference_plate", "track_recording", "samples_from_recording",
                 "PlateFitter", "Task", "progress_reward", "Simulator", "PlateEnv", "DPController", "train",
                 "make_learner", "load_policy", "evaluate_run", "write_report", "read_table"):
        assert name in api.__all__, name
