"""Stage 0: plate models, the per-note fields of mean displacement and noise that every later stage reads.

:mod:`.model` (the format, :class:`PlateModel`), :mod:`.matlab` (the lab's MATLAB maps),
:mod:`.reference` (a physically grounded synthetic plate: the known truth), :mod:`.compare` (a model
against a reference), :mod:`.realism` (does a model look like a real plate) and :mod:`.plotting` (field
figures and the conventions every plate figure shares).
"""

from __future__ import annotations

from .compare import compare_models, weighted_median
from .matlab import read_mat_maps, read_mode_info, write_mat_maps
from .model import COLUMNS, FIELDS, FORMAT_VERSION, MAX_GRID, MIN_NODE_SPACING_FRACTION, PlateModel
from .plotting import FIGURE_FORMATS, check_figure_path, note_label, plate_axes, plot_fields, save_figure
from .realism import REAL_PLATE_RANGES, plate_statistics
from .reference import ReferencePlateParameters, draw_parameters, reference_plate

__all__ = [
    "COLUMNS",
    "FIELDS",
    "FIGURE_FORMATS",
    "FORMAT_VERSION",
    "MAX_GRID",
    "MIN_NODE_SPACING_FRACTION",
    "REAL_PLATE_RANGES",
    "PlateModel",
    "ReferencePlateParameters",
    "check_figure_path",
    "compare_models",
    "draw_parameters",
    "note_label",
    "plate_axes",
    "plate_statistics",
    "plot_fields",
    "read_mat_maps",
    "read_mode_info",
    "reference_plate",
    "save_figure",
    "weighted_median",
    "write_mat_maps",
]
