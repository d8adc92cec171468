"""Displacement samples drawn from a known plate model: the ground truth for testing and benchmarking a fit.

Positions are uniform on the plate; each displacement is the model's mean field at the position plus
Gaussian noise with the model's per-axis standard deviation (both bilinear between the model's nodes).
Optionally a fraction of the samples are replaced by gross errors (e.g. a tracker swapping particles).
The output follows the samples-table contract of ``chladni samples`` (``docs/fitting.md``).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd

from chladni_models.core.fileio import provenance
from chladni_models.core.tables import SAMPLES, table_metadata
from chladni_models.plates.model import PlateModel

__all__ = ["SAMPLES_TABLE_COLUMNS", "draw_samples", "samples_metadata"]

logger = logging.getLogger(__name__)

#: Columns of a samples table, in order (the contract shared by ``chladni samples`` and ``chladni fit``): an alias
#: of ``chladni_models.core.tables.SAMPLES.columns``, kept for old imports.
SAMPLES_TABLE_COLUMNS = SAMPLES.columns


def draw_samples(model: PlateModel, n_per_note: int = 7500, *, seed: int = 0,
                 notes: Sequence[int] | None = None, particles_per_play: int = 10,
                 outlier_fraction: float = 0.0, outlier_scale_mm: float = 5.0,
                 recording: str = "synthetic") -> pd.DataFrame:
    """Draw displacement samples from ``model``.

    Parameters
    ----------
    model : PlateModel
        The truth.
    n_per_note : int
        Samples per note.
    seed : int
        Random seed; the same seed gives the same samples.
    notes : sequence of int, optional
        Notes to draw (0-based); default: all.
    particles_per_play : int
        Samples sharing one ``play`` number (only used to fill the ``play`` and ``particle`` columns).
    outlier_fraction : float
        Fraction of samples whose displacement is replaced by a gross error, uniform in
        ``[-outlier_scale_mm, outlier_scale_mm]`` per axis.
    outlier_scale_mm : float
        Half-width of the gross errors, mm.
    recording : str
        Value of the ``recording`` column.

    Returns
    -------
    DataFrame
        Columns :data:`SAMPLES_TABLE_COLUMNS`, one row per sample; positions before the play and
        displacements in mm. Samples whose truth is NaN (unsupported node nearby) are left out.
    """
    if n_per_note < 0:
        raise ValueError("n_per_note must be non-negative")
    if not 0 <= outlier_fraction <= 1:
        raise ValueError("outlier_fraction must be in [0, 1]")
    rng = np.random.default_rng(seed)
    w, h = model.plate_size_mm
    note_list = list(range(model.n_notes)) if notes is None else [int(k) for k in notes]
    parts = []
    play0 = 0
    for k in note_list:
        xy = rng.uniform(0.0, 1.0, (n_per_note, 2)) * np.array([w, h])
        mean = model.displacement(k, xy)
        std = model.noise_std(k, xy)
        d = mean + rng.standard_normal((n_per_note, 2)) * std
        bad = rng.random(n_per_note) < outlier_fraction
        d[bad] = rng.uniform(-outlier_scale_mm, outlier_scale_mm, (int(bad.sum()), 2))
        ok = np.all(np.isfinite(d), axis=1)
        idx = np.arange(n_per_note)
        parts.append(pd.DataFrame({
            "note": np.full(n_per_note, k, dtype=np.int64),
            "frequency_hz": np.full(n_per_note, float(model.notes["frequency_hz"].iloc[k])),
            "x_mm": xy[:, 0], "y_mm": xy[:, 1], "dx_mm": d[:, 0], "dy_mm": d[:, 1],
            "recording": recording,
            "play": (play0 + idx // max(particles_per_play, 1)).astype(np.int64),
            "particle": (idx % max(particles_per_play, 1)).astype(np.int64),
        })[ok])
        play0 += -(-n_per_note // max(particles_per_play, 1))
    if not parts:
        return pd.DataFrame({c: pd.Series(dtype=t) for c, t in zip(
            SAMPLES_TABLE_COLUMNS, ("int64", "float64", "float64", "float64", "float64", "float64", "object",
                                    "int64", "int64"), strict=True)})
    frame = pd.concat(parts, ignore_index=True)
    logger.info("drew %d samples over %d notes (seed %d)", len(frame), len(note_list), seed)
    return frame[list(SAMPLES_TABLE_COLUMNS)]


def samples_metadata(model: PlateModel, frame: pd.DataFrame, **parameters: Any) -> dict[str, Any]:
    """Metadata of a synthetic samples table (:func:`chladni_models.core.tables.table_metadata` of
    :data:`~chladni_models.core.tables.SAMPLES`: ``table, columns, plate, notes, counts, provenance``)."""
    return table_metadata(SAMPLES, plate_size_mm=model.plate_size_mm, notes=model.notes,
                          counts={"kept": len(frame)},
                          provenance=provenance("chladni_models.fitting.synthetic.draw_samples", parameters,
                                                upstream=[model.provenance]))
