"""The public surface: every stage package declares what it offers in ``__all__``, and ``chladni_models.api`` is a
short list of names, by stage, each the object its module defines and lists."""

from __future__ import annotations

import importlib
import pkgutil

import chladni_models
import chladni_models.api as api

#: Modules that are not part of the public surface (the package root, the API itself, the version holder).
NOT_PUBLIC = {"chladni_models", "chladni_models.api", "chladni_models._version"}
#: The stages, each of which the API reaches.
STAGES = ("core", "plates", "recordings", "tracking", "fitting", "simulation", "learning", "runs", "report", "rig",
          "assembly", "sweep")


def public_modules() -> list[str]:
    """Every module and subpackage below ``chladni_models`` but the private ones."""
    return sorted(m.name for m in pkgutil.walk_packages(chladni_models.__path__, "chladni_models.")
                  if m.name not in NOT_PUBLIC and not m.name.rsplit(".", 1)[-1].startswith("_"))


def test_every_module_declares_its_public_names():
    for name in public_modules():
        module = importlib.import_module(name)
        assert isinstance(getattr(module, "__all__", None), list | tuple), f"{name} has no __all__"
        for public in module.__all__:
            assert hasattr(module, public), f"{name}.__all__ names {public}, which it does not define"
            assert not public.startswith("_"), f"{name}.__all__ names the private {public}"


def test_every_stage_package_re_exports_its_modules_public_names():
    for stage in STAGES:
        package = importlib.import_module(f"chladni_models.{stage}")
        for info in pkgutil.iter_modules(package.__path__, f"chladni_models.{stage}."):
            module = importlib.import_module(info.name)
            missing = [n for n in module.__all__ if getattr(package, n, None) is not getattr(module, n)]
            assert not missing, f"chladni_models.{stage} does not re-export {missing} of {info.name}"


def test_the_api_is_a_short_list_of_names_each_listed_by_its_module():
    assert 30 <= len(api.__all__) <= 70 and len(set(api.__all__)) == len(api.__all__)
    listed = {}
    for name in public_modules():
        module = importlib.import_module(name)
        for public in module.__all__:
            listed.setdefault(public, []).append(getattr(module, public))
    for public in api.__all__:
        assert public in listed, f"api.{public} is listed by no module's __all__"
        assert any(getattr(api, public) is obj for obj in listed[public]), f"api.{public} is not the module's object"


def test_the_api_reaches_every_stage_and_no_internal():
    stages = {getattr(api, n).__module__.split(".")[1] for n in api.__all__ if hasattr(getattr(api, n), "__module__")}
    stages |= {"core"}  # constants (TOLERANCE_MM) have no module; InputError is core's
    assert set(STAGES) <= stages | {"core"}, set(STAGES) - stages
    for internal in ("interrupts_deferred", "pin_threads", "partial_path", "process_pool", "blas_threads"):
        assert internal not in api.__all__
    for name in ("PlateModel", "read_mat_maps", "reference_plate", "track_recording", "samples_from_recording",
                 "PlateFitter", "fit_video", "Task", "Simulator", "PlateEnv", "DPController", "train_run",
                 "evaluate_run", "write_report", "open_rig", "run_assembly", "run_sweep"):
        assert name in api.__all__, name
