"""Programmable assembly: moving 50-100 particles into a shape by playing notes (a first step; more to come).

The baseline is the published method (Kopitca, Latifi and Zhou, "Programmable assembly of particles on a Chladni
plate", Science Advances 2021), written from its description:

:mod:`.shapes`
    Target points from a shape: a binary mask (array or PNG), a CSV of ``x_mm,y_mm`` points or a built-in shape
    (:data:`BUILTIN_SHAPES`), spread at uniform density and centred at the origin (:func:`target_points`).
:mod:`.alignment`
    Placing the targets on the particles: the Hungarian assignment (:func:`assign`), the 2-D Kabsch alignment
    (:func:`kabsch`), one placement from a starting rotation (:func:`aligned_cost`, :class:`Placement`) and the
    16-rotation rule (:func:`feasible_rotations`).
:mod:`.baseline`
    :class:`AcoShapeController` (the note choice by the mean field over the kept placements), the drop rule
    (:func:`drop_strays`) and :func:`rollout_assembly` (:class:`AssemblyResult`).

Conventions: mm, origin at the plate's top-left corner as the camera sees it, x right, y down; costs are sums of
squared distances in mm^2; every random choice comes from an explicit seed or Generator. These modules import
numpy, scipy, OpenCV and the package's errors, plate model and simulator only.

Still to come: the ``chladni`` command (``--controller acoshape``), the planner, the report and the Gymnasium
environment of the assembly task, and the benchmark against the published figures.
"""

from __future__ import annotations

from .alignment import Placement, aligned_cost, assign, feasible_rotations, kabsch, kabsch_fit, rotation_matrix
from .baseline import AcoShapeController, AssemblyResult, drop_strays, rollout_assembly
from .shapes import BUILTIN_SHAPES, builtin_mask, read_mask, read_points_csv, target_points

__all__ = [
    "BUILTIN_SHAPES",
    "AcoShapeController",
    "AssemblyResult",
    "Placement",
    "aligned_cost",
    "assign",
    "builtin_mask",
    "drop_strays",
    "feasible_rotations",
    "kabsch",
    "kabsch_fit",
    "read_mask",
    "read_points_csv",
    "rollout_assembly",
    "rotation_matrix",
    "target_points",
]
