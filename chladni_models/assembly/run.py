"""One assembly run on a simulated plate: the start, the controller, the rollout, its table and its measures.

:func:`run_assembly` is what ``chladni assemble`` and ``benchmarks/assembly.py`` call: the same seed gives the
same start, the same plate noise and the same random notes for either controller, so ``acoshape`` and
``planner`` are compared on identical draws. :func:`assembly_frame` is the trajectories table (one row per
particle and time) and :func:`assembly_summary` the measures of issue 15: final RMS distance to the aligned
targets, the fraction within 1 mm, particles dropped or lost, plays until the RMS first falls to 1 mm, planning
time per play. With ``rig=`` the plays go to a rig (:mod:`chladni_models.rig`, a virtual one or a camera and a
signal output) instead of the simulator: the controller plans on the model as before and sees the tracked
positions after each play.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from chladni_models.assembly.baseline import AcoShapeController, AssemblyResult, rollout_assembly
from chladni_models.assembly.planner import AssemblyPlanner
from chladni_models.assembly.shapes import target_points
from chladni_models.core.errors import InputError
from chladni_models.core.task import RIG_LOST_PLAYS
from chladni_models.plates.model import PlateModel
from chladni_models.recordings.folder import DEFAULT_PARTICLE_DIAMETER_MM
from chladni_models.simulation.env import SimulatedRig
from chladni_models.simulation.rollout import ROLLOUT_MAX_BYTES
from chladni_models.simulation.simulator import Simulator, load_model

__all__ = [
    "ASSEMBLY_CONTROLLERS",
    "ASSEMBLY_MAX_PARTICLES",
    "DEFAULT_SIZE_MM",
    "INNER_FRACTION",
    "AssemblyRun",
    "assembly_frame",
    "assembly_summary",
    "check_assembly",
    "make_assembly_controller",
    "run_assembly",
    "uniform_start",
]

logger = logging.getLogger(__name__)

#: Controllers of ``chladni assemble --controller``: the published method and the project's planner.
ASSEMBLY_CONTROLLERS = ("acoshape", "planner")
#: Default size of a shape on the plate (the larger side of its bounding box), mm.
DEFAULT_SIZE_MM = 20.0
#: Starts are drawn uniformly over this central fraction of the plate's width and height (issue 15: 80 %).
INNER_FRACTION = 0.8
#: Particles of one run at most (the planner's assignment grows as their square).
ASSEMBLY_MAX_PARTICLES = 1000
#: The RMS distance that counts as assembled, mm (the issue's "plays until the RMS first falls below 1 mm").
ASSEMBLED_RMS_MM = 1.0




def uniform_start(n_particles: int, plate_size_mm: tuple[float, float], rng: Any,
                  inner_fraction: float = INNER_FRACTION) -> np.ndarray:
    """Start positions drawn uniformly over the central ``inner_fraction`` of the plate, array (n, 2) mm."""
    w, h = (float(v) for v in plate_size_mm)
    margin = (1.0 - float(inner_fraction)) / 2.0
    rng = np.random.default_rng(rng)
    return rng.uniform([margin * w, margin * h], [(1 - margin) * w, (1 - margin) * h], (int(n_particles), 2))


def make_assembly_controller(name: str, model: PlateModel | Simulator, targets_mm: np.ndarray, shape: Any,
                             size_mm: float, seed: int = 0, **options: Any) -> AcoShapeController | AssemblyPlanner:
    """A fresh controller by name (:data:`ASSEMBLY_CONTROLLERS`); ``options`` go to its constructor."""
    if name == "acoshape":
        return AcoShapeController(model=model, targets_mm=targets_mm, shape=shape, size_mm=size_mm, seed=seed,
                                  **options)
    if name == "planner":
        return AssemblyPlanner(model=model, targets_mm=targets_mm, **options)
    raise ValueError(f"unknown controller {name!r}; choose one of {', '.join(ASSEMBLY_CONTROLLERS)}")


@dataclass
class AssemblyRun:
    """An assembly run: its inputs, :class:`AssemblyResult` and the target points it assembled.

    Attributes
    ----------
    result : AssemblyResult
        Positions, notes, costs, drops and planning times.
    targets_mm : array (n, 2)
        The target points of the shape (centred at the origin), mm.
    parameters : dict
        Everything that defines the run (JSON-ready).
    """

    result: AssemblyResult
    targets_mm: np.ndarray
    parameters: dict[str, Any] = field(default_factory=dict)




def check_assembly(plate_size_mm: tuple[float, float], targets_mm: np.ndarray, max_plays: int, *,
                   size_mm: float | None = None,
                   particle_diameter_mm: float = DEFAULT_PARTICLE_DIAMETER_MM) -> None:
    """Refuse a run that cannot be made before anything is played: more than :data:`ASSEMBLY_MAX_PARTICLES`
    particles; a shape (its target points ``targets_mm``, (N, 2) mm, centred anywhere, or ``size_mm``, the larger
    side of its bounding box) larger than the plate; targets packed closer than a ball's diameter (the median
    distance to the nearest other target); or more plays than memory can keep the trajectories of (34 bytes a play
    and particle, at most :data:`~chladni_models.simulation.rollout.ROLLOUT_MAX_BYTES`).

    Raises
    ------
    InputError
        Naming what cannot be made and what would do.
    """
    targets = np.asarray(targets_mm, float).reshape(-1, 2)
    if len(targets) > ASSEMBLY_MAX_PARTICLES:
        raise InputError(None, f"{len(targets)} particles: at most {ASSEMBLY_MAX_PARTICLES}")
    extent = targets.max(axis=0) - targets.min(axis=0)
    width, height = plate_size_mm
    if size_mm is not None and size_mm > max(width, height):
        raise InputError(None, f"the shape is {size_mm:g} mm across, more than the {width:g} x {height:g} mm "
                               "plate: a smaller size")
    if len(targets) > 1:
        from scipy.spatial import cKDTree

        spacing = float(np.median(cKDTree(targets).query(targets, k=2)[0][:, 1]))
        if spacing < particle_diameter_mm:
            raise InputError(None, f"the shape packs its {len(targets)} targets {spacing:.2f} mm apart (median "
                                   f"nearest neighbour), closer than a ball's {particle_diameter_mm:g} mm: fewer "
                                   "particles or a larger size")
    if extent[0] > width or extent[1] > height:
        raise InputError(None, f"the shape spans {extent[0]:.1f} x {extent[1]:.1f} mm, more than the {width:g} x "
                               f"{height:g} mm plate: a smaller size")
    need = (max_plays + 1) * (34 * len(targets) + 32)
    if need > ROLLOUT_MAX_BYTES:
        raise InputError(None, f"{max_plays} plays of {len(targets)} particles would keep {need / 1e9:.1f} GB of "
                               f"trajectories (at most {ROLLOUT_MAX_BYTES / 1e9:g} GB): fewer plays")


def run_assembly(model: PlateModel | str | os.PathLike[str], shape: Any, n_particles: int, *, controller: str,
                 max_plays: int, seed: int = 0, size_mm: float = DEFAULT_SIZE_MM, start_xy: Any = None,
                 noise: str = "gaussian", progress: Any = None, options: dict[str, Any] | None = None,
                 shape_name: str | None = None, rig: Any = None) -> AssemblyRun:
    """Assemble ``n_particles`` into ``shape`` on a simulated plate (or on a rig) with one controller.

    Parameters
    ----------
    model : PlateModel or path
        The plate model simulated (mean field plus noise per play) and predicted (its mean field).
    shape : str, path or array
        Anything :func:`.shapes.target_points` takes.
    n_particles : int
        Particles (>= 2 for an alignment with a rotation to mean anything; 1 is allowed).
    controller : {"acoshape", "planner"}
        Who chooses the notes.
    max_plays : int
        Plays of the run (>= 1).
    seed : int
        One seed for the start draw, the plate's noise, the target points and the controller's random notes
        (independent streams spawned from it): the same seed gives the same run, and both controllers the same
        start and noise draws.
    size_mm : float
        Larger side of the shape's bounding box, mm (a point set: None keeps its own scale).
    start_xy : array (n_particles, 2), optional
        Start positions, mm; default: uniform over the inner 80 % of the plate (:func:`uniform_start`).
    noise : {"gaussian", "none", "residuals"}
        The simulator's noise.
    progress : callable, optional
        Called after each play.
    options : dict, optional
        Keyword arguments of the controller.
    shape_name : str, optional
        How the parameters name the shape (default: ``str(shape)``).
    rig : chladni_models.simulation.env.Rig, optional
        Play on this rig (its ``reset`` places or homes the particles at the start, its ``play`` returns the
        tracked positions) instead of simulating ``model``; ``noise`` is then not used. The rig's




    Raises
    ------
    InputError
        A shape larger than the plate, or more plays than memory can keep (:func:`check_assembly`).
    """
    plate = load_model(model)
    start_seed, sim_seed, ctrl_seed, shape_seed = np.random.SeedSequence(int(seed)).spawn(4)
    targets = target_points(shape, int(n_particles), size_mm, np.random.default_rng(shape_seed))
    check_assembly(plate.plate_size_mm, targets, max_plays, size_mm=size_mm)
    if start_xy is None:
        start = uniform_start(n_particles, plate.plate_size_mm, np.random.default_rng(start_seed))
    else:
        start = np.asarray(start_xy, dtype=float).reshape(-1, 2)
        if start.shape[0] != int(n_particles):
            raise ValueError(f"start_xy has {start.shape[0]} positions for {n_particles} particles")
    predictor = Simulator(plate, noise="none", dtype=np.float64)
    ctrl = make_assembly_controller(controller, predictor, targets, shape, size_mm,
                                    seed=int(np.random.default_rng(ctrl_seed).integers(2**31)),
                                    **(options or {}))
    seam = SimulatedRig(Simulator(plate, noise=noise)) if rig is None else rig
    # Where the plate could put the particles (a real rig homes them, or the operator places them) is the start;
    # a simulated plate draws its noise from the stream given here.
    start = np.asarray(seam.reset(start, np.random.default_rng(sim_seed)), float).reshape(-1, 2)
    result = rollout_assembly(seam, ctrl, start, max_plays, np.random.default_rng(ctrl_seed), progress,
                              gone_after=1 if rig is None else RIG_LOST_PLAYS)
    parameters = {"controller": controller, "shape": shape_name or str(shape), "particles": int(n_particles),
                  "size_mm": size_mm, "max_plays": int(max_plays), "seed": int(seed),
                  "noise": noise if rig is None else "the rig's",
                  "start": "given" if start_xy is not None else f"uniform over the inner {INNER_FRACTION:.0%}",
                  "controller_options": {k: list(v) if isinstance(v, tuple) else v
                                         for k, v in (options or {}).items()}}
    return AssemblyRun(result, targets, parameters)


def assembly_frame(result: AssemblyResult) -> pd.DataFrame:
    """The trajectories table of a run (:data:`ASSEMBLY_TRAJECTORIES`): one row per (play, particle)."""
    t1, p = result.positions_mm.shape[:2]
    positions = result.positions_mm
    return pd.DataFrame({
        "play": np.repeat(np.arange(t1), p).astype(np.int64), "particle": np.tile(np.arange(p), t1).astype(np.int64),
        "x_mm": positions[..., 0].ravel(), "y_mm": positions[..., 1].ravel(),
        "note": np.repeat(np.append(result.notes, -1), p).astype(np.int64),
        "in_shape": result.in_shape_mask.ravel(), "off_plate": result.lost_mask.ravel(),
        "target_x_mm": result.placed_mm[..., 0].ravel(), "target_y_mm": result.placed_mm[..., 1].ravel(),
        "cost_mm2": np.repeat(result.cost_mm2, p)})


def assembly_summary(run: AssemblyRun, assembled_rms_mm: float = ASSEMBLED_RMS_MM) -> dict[str, Any]:
    """The measures of a run (JSON-ready).

    Keys: ``final_rms_mm`` (particles in the shape, after optimal alignment), ``start_rms_mm``,
    ``within_1mm_fraction`` (of all particles; a dropped one is not within), ``dropped`` (left the shape, any
    reason), ``lost`` (left the plate), ``plays_to_1mm`` (None: never), ``plays``, ``plan_ms_mean``,
    ``plan_ms_median``, ``plan_ms_p95`` (wall time of choosing a play's note) and ``plan_cpu_ms_median``,
    ``plan_cpu_ms_mean`` (its CPU time on the one thread, what a core of its own would take).
    """
    r = run.result
    distance = np.hypot(*(r.positions_mm[-1] - r.placed_mm[-1]).T)  # NaN (not within) out of the shape
    return {
        "final_rms_mm": float(r.rms_mm[-1]),
        "start_rms_mm": float(r.rms_mm[0]),
        "within_1mm_fraction": float(np.sum(distance <= 1.0) / distance.size),
        "dropped": int(r.dropped.sum()),
        "lost": int(r.off_plate.sum()),
        "plays_to_1mm": r.plays_to(assembled_rms_mm),
        "plays": int(r.notes.size),
        "plan_ms_mean": float(np.mean(r.plan_ms)),
        "plan_ms_median": float(np.median(r.plan_ms)),
        "plan_ms_p95": float(np.percentile(r.plan_ms, 95)),
        "plan_cpu_ms_median": float(np.median(r.plan_cpu_ms)),
        "plan_cpu_ms_mean": float(np.mean(r.plan_cpu_ms)),
    }
