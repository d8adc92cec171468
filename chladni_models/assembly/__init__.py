"""Programmable assembly: moving 10-100 particles into a shape by playing notes (issue 15; docs/assembly.md).

The baseline is the published method (Kopitca, Latifi and Zhou, "Programmable assembly of particles on a Chladni
plate", Science Advances 2021), written from its description; the planner is the project's own:

:mod:`.shapes`
    Target points from a shape: a binary mask (array or PNG), a CSV of ``x_mm,y_mm`` points or a built-in shape
    (:data:`BUILTIN_SHAPES`), spread at uniform density and centred at the origin (:func:`target_points`).
:mod:`.alignment`
    Placing the targets on the particles: the Hungarian assignment (:func:`assign`), the 2-D Kabsch alignment
    (:func:`kabsch`, the closed-form :func:`kabsch_cost`), one placement from a starting rotation
    (:func:`aligned_cost`, :class:`Placement`), the 16-rotation rule (:func:`feasible_rotations`), the ICP
    refinement (:func:`refine_placement`) and the measure of a configuration (:func:`best_placement`).
:mod:`.baseline`
    :class:`AcoShapeController` (the note choice by the mean field over the kept placements), the drop rule
    (:func:`drop_strays`) and :func:`rollout_assembly` (:class:`AssemblyResult`), which measures every
    controller alike.
:mod:`.planner`
    :class:`AssemblyPlanner`: the lookahead over notes, the noise penalty, re-assignment when it pays, no drops;
    :func:`controllability` (how much of an aligned error any mix of plays can remove, to first order) and
    :func:`quiet_placement` (where a mix of notes deforms the shape least).
:mod:`.run`
    One seeded run of either controller (:func:`run_assembly`), its trajectories table
    (:data:`ASSEMBLY_TRAJECTORIES`, :func:`assembly_frame`) and measures (:func:`assembly_summary`).
:mod:`.report`
    The run folder of ``chladni assemble``: tables, figures, the animation and the page
    (:func:`write_assembly_outputs`).
:mod:`.env`
    The Gymnasium environment ``chladni/ShapeAssembly-v0`` (:class:`ShapeAssemblyEnv`).

Conventions: mm, origin at the plate's top-left corner as the camera sees it, x right, y down; costs are sums of
squared distances in mm^2; every random choice comes from an explicit seed or Generator.
"""

from __future__ import annotations

from chladni_models.assembly.alignment import (
    Placement,
    aligned_cost,
    assign,
    best_placement,
    feasible_rotations,
    kabsch,
    kabsch_cost,
    kabsch_fit,
    refine_placement,
    rotation_matrix,
)
from chladni_models.assembly.baseline import AcoShapeController, AssemblyResult, drop_strays, rollout_assembly
from chladni_models.assembly.env import ASSEMBLY_ENV_ID, ASSEMBLY_MAX_PLAYS, ShapeAssemblyEnv
from chladni_models.assembly.planner import AssemblyPlanner, Controllability, controllability, quiet_placement
from chladni_models.assembly.report import ANIMATION_FRAMES, write_assembly_outputs
from chladni_models.assembly.run import (
    ASSEMBLY_CONTROLLERS,
    ASSEMBLY_MAX_PARTICLES,
    DEFAULT_SIZE_MM,
    INNER_FRACTION,
    AssemblyRun,
    assembly_frame,
    assembly_summary,
    check_assembly,
    make_assembly_controller,
    run_assembly,
    uniform_start,
)
from chladni_models.assembly.shapes import (
    BUILTIN_SHAPES,
    MAX_MASK_PIXELS,
    builtin_mask,
    read_mask,
    read_points_csv,
    target_points,
)

__all__ = [
    "ANIMATION_FRAMES",
    "ASSEMBLY_CONTROLLERS",
    "ASSEMBLY_ENV_ID",
    "ASSEMBLY_MAX_PARTICLES",
    "ASSEMBLY_MAX_PLAYS",
    "BUILTIN_SHAPES",
    "DEFAULT_SIZE_MM",
    "INNER_FRACTION",
    "MAX_MASK_PIXELS",
    "AcoShapeController",
    "AssemblyPlanner",
    "AssemblyResult",
    "AssemblyRun",
    "Controllability",
    "Placement",
    "ShapeAssemblyEnv",
    "aligned_cost",
    "assembly_frame",
    "assembly_summary",
    "assign",
    "best_placement",
    "builtin_mask",
    "check_assembly",
    "controllability",
    "drop_strays",
    "feasible_rotations",
    "kabsch",
    "kabsch_cost",
    "kabsch_fit",
    "make_assembly_controller",
    "quiet_placement",
    "read_mask",
    "read_points_csv",
    "refine_placement",
    "rollout_assembly",
    "rotation_matrix",
    "run_assembly",
    "target_points",
    "uniform_start",
    "write_assembly_outputs",
]
