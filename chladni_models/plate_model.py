"""The plate model: per-note fields of mean displacement and noise on a grid over the plate.

A plate model is the project's core object. Every stage produces or consumes it, and it is stored as one
Parquet file per plate (see ``docs/plate-model-format.md``), readable with plain pandas or pyarrow.

Coordinates are in millimetres with the origin at the plate's top-left corner as the camera sees it,
x to the right and y down. Field arrays are indexed ``[note, row=y, col=x]``.
"""

from __future__ import annotations

import copy
import logging
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from .errors import InputError
from .fileio import provenance as make_provenance
from .fileio import write_parquet_table
from .notes import as_note_indices, chromatic_notes
from .tables import PLATE_FIELDS, PLATE_MODEL, normalise_notes, read_table, table_metadata

__all__ = ["COLUMNS", "FIELDS", "FORMAT_VERSION", "PlateModel"]

logger = logging.getLogger(__name__)

#: Version of the on-disk format that this package writes and reads.
FORMAT_VERSION = 1
#: Per-node float fields, each an array (n_notes, ny, nx) in mm (alias of :data:`chladni_models.tables.PLATE_FIELDS`).
FIELDS = PLATE_FIELDS
#: Columns of the Parquet table, in order (alias of ``chladni_models.tables.PLATE_MODEL.columns``).
COLUMNS = PLATE_MODEL.columns


def _nan_to_none(value: Any) -> Any:
    if isinstance(value, float) and math.isnan(value):
        return None
    return value


def _lerp(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    # Exact at the nodes even when the unused neighbour is NaN (so a model compared with itself gives 0).
    return np.where(t == 0.0, a, np.where(t == 1.0, b, a + t * (b - a)))


class PlateModel:
    """Per-note mean-displacement and noise fields of one plate, on a rectangular grid.

    Parameters
    ----------
    x_mm : array (nx,)
        Grid node x coordinates in mm, strictly increasing, within ``[0, width]``.
    y_mm : array (ny,)
        Grid node y coordinates in mm (y down), strictly increasing, within ``[0, height]``.
    dx_mm, dy_mm : array (n_notes, ny, nx)
        Mean displacement of a particle after one play of the note, mm.
    std_x_mm, std_y_mm : array (n_notes, ny, nx)
        Standard deviation of the displacement about its mean, per axis, mm.
    n_samples : int array (n_notes, ny, nx), optional
        Support of each node: number of samples behind it; 0 where the node had no data (its fields are
        NaN), -1 where unknown (e.g. maps imported from MATLAB). Default: -1.
    se_dx_mm, se_dy_mm : array (n_notes, ny, nx), optional
        Standard error of the mean field, mm; NaN when unknown (the default).
    notes : DataFrame, optional
        Note table with columns ``note, name, frequency_hz, amplitude, duration_ms``; default: the
        chromatic scale from C6 (:func:`chladni_models.notes.chromatic_notes`).
    plate_size_mm : (float, float)
        Plate width and height in mm.
    provenance : mapping, optional
        Where the model came from (see :func:`chladni_models.fileio.provenance`).
    """

    def __init__(self, x_mm: np.ndarray, y_mm: np.ndarray, dx_mm: np.ndarray, dy_mm: np.ndarray,
                 std_x_mm: np.ndarray, std_y_mm: np.ndarray, *, n_samples: np.ndarray | None = None,
                 se_dx_mm: np.ndarray | None = None, se_dy_mm: np.ndarray | None = None,
                 notes: pd.DataFrame | None = None, plate_size_mm: tuple[float, float] = (50.0, 50.0),
                 provenance: Mapping[str, Any] | None = None) -> None:
        self.x_mm = np.asarray(x_mm, dtype=float).copy()
        self.y_mm = np.asarray(y_mm, dtype=float).copy()
        width, height = (float(v) for v in plate_size_mm)
        if not (np.isfinite(width) and np.isfinite(height) and width > 0 and height > 0):
            raise ValueError(f"plate size must be positive, got {plate_size_mm!r}")
        self.plate_size_mm = (width, height)
        nx, ny = self.x_mm.size, self.y_mm.size
        for name, axis, size in (("x_mm", self.x_mm, width), ("y_mm", self.y_mm, height)):
            if axis.ndim != 1 or axis.size < 2 or not np.all(np.diff(axis) > 0):
                raise ValueError(f"{name} must be a strictly increasing 1-D array of at least 2 nodes")
            if axis[0] < -1e-9 or axis[-1] > size + 1e-9:
                raise ValueError(f"{name} nodes must lie on the plate [0, {size}] mm")
        dx = np.asarray(dx_mm, dtype=float)
        if dx.ndim != 3 or dx.shape[1:] != (ny, nx):
            raise ValueError(f"fields must have shape (n_notes, {ny}, {nx}), got {dx.shape}")
        shape = dx.shape
        nan = np.full(shape, np.nan)
        given = {"dx_mm": dx, "dy_mm": dy_mm, "std_x_mm": std_x_mm, "std_y_mm": std_y_mm,
                 "se_dx_mm": nan if se_dx_mm is None else se_dx_mm,
                 "se_dy_mm": nan if se_dy_mm is None else se_dy_mm}
        self.fields: dict[str, np.ndarray] = {}
        for name in FIELDS:
            arr = np.array(given[name], dtype=float)
            if arr.shape != shape:
                raise ValueError(f"{name} has shape {arr.shape}, expected {shape}")
            self.fields[name] = arr
        self.n_samples = (np.full(shape, -1, dtype=np.int64) if n_samples is None
                          else np.array(n_samples, dtype=np.int64))
        if self.n_samples.shape != shape:
            raise ValueError(f"n_samples has shape {self.n_samples.shape}, expected {shape}")
        # InputError is a ValueError: a bad note table is refused like any other inconsistent argument.
        self.notes = normalise_notes(chromatic_notes(shape[0]) if notes is None else notes, n_notes=shape[0])
        self.provenance = dict(provenance) if provenance is not None else make_provenance("PlateModel")

    # ------------------------------------------------------------------ shape and access
    @property
    def n_notes(self) -> int:
        """Number of notes."""
        return self.fields["dx_mm"].shape[0]

    @property
    def grid_shape(self) -> tuple[int, int]:
        """Grid shape ``(ny, nx)``."""
        return (self.y_mm.size, self.x_mm.size)

    @property
    def dx_mm(self) -> np.ndarray:
        """Mean x displacement, array (n_notes, ny, nx) in mm."""
        return self.fields["dx_mm"]

    @property
    def dy_mm(self) -> np.ndarray:
        """Mean y displacement, array (n_notes, ny, nx) in mm."""
        return self.fields["dy_mm"]

    @property
    def std_x_mm(self) -> np.ndarray:
        """Noise standard deviation along x, array (n_notes, ny, nx) in mm."""
        return self.fields["std_x_mm"]

    @property
    def std_y_mm(self) -> np.ndarray:
        """Noise standard deviation along y, array (n_notes, ny, nx) in mm."""
        return self.fields["std_y_mm"]

    def node_xy_mm(self) -> np.ndarray:
        """Coordinates of the grid nodes, array (ny, nx, 2) in mm."""
        gx, gy = np.meshgrid(self.x_mm, self.y_mm)
        return np.stack([gx, gy], axis=-1)

    def copy(self) -> PlateModel:
        """A deep copy."""
        return copy.deepcopy(self)

    # ------------------------------------------------------------------ interpolation
    def _interpolate(self, names: tuple[str, ...], note: Any, xy_mm: Any) -> np.ndarray:
        xy = np.asarray(xy_mm, dtype=float)
        if xy.shape[-1:] != (2,):
            raise ValueError(f"xy_mm must have shape (..., 2), got {xy.shape}")
        notes = as_note_indices(note, self.n_notes)
        shape = np.broadcast_shapes(xy.shape[:-1], notes.shape)
        x = np.broadcast_to(xy[..., 0], shape)
        y = np.broadcast_to(xy[..., 1], shape)
        k = np.broadcast_to(notes, shape)
        nx, ny = self.x_mm.size, self.y_mm.size
        # NaN positions become node 0 here and are masked as off-plate below.
        fx = np.nan_to_num(np.interp(x, self.x_mm, np.arange(nx, dtype=float)))
        fy = np.nan_to_num(np.interp(y, self.y_mm, np.arange(ny, dtype=float)))
        i0 = np.clip(np.floor(fx).astype(np.int64), 0, nx - 2)
        j0 = np.clip(np.floor(fy).astype(np.int64), 0, ny - 2)
        t = fx - i0
        s = fy - j0
        width, height = self.plate_size_mm
        outside = ~(np.isfinite(x) & np.isfinite(y) & (x >= 0) & (x <= width) & (y >= 0) & (y <= height))
        out = np.empty((*shape, len(names)))
        for c, name in enumerate(names):
            arr = self.fields[name]
            top = _lerp(arr[k, j0, i0], arr[k, j0, i0 + 1], t)
            bottom = _lerp(arr[k, j0 + 1, i0], arr[k, j0 + 1, i0 + 1], t)
            value = _lerp(top, bottom, s)
            value[outside] = np.nan
            out[..., c] = value
        return out

    def displacement(self, note: Any, xy_mm: Any) -> np.ndarray:
        """Mean displacement after one play of ``note`` at positions ``xy_mm``, bilinear between nodes.

        Parameters
        ----------
        note : int or int array
            Note index (0-based), or an array broadcastable with ``xy_mm.shape[:-1]``.
        xy_mm : array (..., 2)
            Positions in mm.

        Returns
        -------
        array (..., 2)
            ``(dx_mm, dy_mm)``; NaN off the plate and where a surrounding node is unsupported.
        """
        return self._interpolate(("dx_mm", "dy_mm"), note, xy_mm)

    def noise_std(self, note: Any, xy_mm: Any) -> np.ndarray:
        """Per-axis noise standard deviation ``(std_x_mm, std_y_mm)``, array (..., 2); see :meth:`displacement`."""
        return self._interpolate(("std_x_mm", "std_y_mm"), note, xy_mm)

    def resampled(self, x_mm: np.ndarray, y_mm: np.ndarray) -> PlateModel:
        """This model interpolated onto another grid (same notes, plate and provenance)."""
        gx, gy = np.meshgrid(np.asarray(x_mm, float), np.asarray(y_mm, float))
        xy = np.stack([gx, gy], axis=-1)
        notes = np.arange(self.n_notes)[:, None, None]
        values = self._interpolate(FIELDS, notes, xy[None])
        support = self.n_samples
        # Support of an interpolated node: that of the nearest original node.
        ix = np.abs(self.x_mm[:, None] - np.asarray(x_mm, float)[None]).argmin(0)
        iy = np.abs(self.y_mm[:, None] - np.asarray(y_mm, float)[None]).argmin(0)
        return PlateModel(x_mm, y_mm, *(values[..., c] for c in range(4)),
                          se_dx_mm=values[..., 4], se_dy_mm=values[..., 5],
                          n_samples=support[:, iy[:, None], ix[None, :]], notes=self.notes,
                          plate_size_mm=self.plate_size_mm, provenance=self.provenance)

    # ------------------------------------------------------------------ table form
    def metadata(self) -> dict[str, Any]:
        """The JSON document stored in the Parquet schema metadata (:func:`chladni_models.tables.table_metadata`
        of :data:`~chladni_models.tables.PLATE_MODEL` with ``format_version`` and ``grid``)."""
        return table_metadata(PLATE_MODEL, plate_size_mm=self.plate_size_mm, notes=self.notes,
                              provenance=self.provenance, format_version=FORMAT_VERSION,
                              grid={"ny": self.grid_shape[0], "nx": self.grid_shape[1]})

    def to_frame(self) -> pd.DataFrame:
        """The model as a long table, one row per (note, grid node), columns :data:`COLUMNS`.

        Rows are ordered by note, then y, then x.
        """
        n, ny, nx = self.fields["dx_mm"].shape
        gx, gy = np.meshgrid(self.x_mm, self.y_mm)
        data: dict[str, np.ndarray] = {
            "note": np.repeat(np.arange(n, dtype=np.int64), ny * nx),
            "frequency_hz": np.repeat(self.notes["frequency_hz"].to_numpy(float), ny * nx),
            "x_mm": np.tile(gx.ravel(), n),
            "y_mm": np.tile(gy.ravel(), n),
        }
        for name in FIELDS:
            data[name] = self.fields[name].reshape(-1)
        data["n_samples"] = self.n_samples.reshape(-1)
        return pd.DataFrame(data, columns=list(COLUMNS))

    def write(self, path: str | os.PathLike[str]) -> Path:
        """Write the model to a Parquet file atomically (temporary file, then rename). Returns the path."""
        path = Path(path)
        write_parquet_table(self.to_frame(), path, self.metadata())
        logger.info("wrote plate model %s (%d notes, grid %dx%d)", path, self.n_notes, *self.grid_shape)
        return path

    @classmethod
    def from_frame(cls, frame: pd.DataFrame, metadata: Mapping[str, Any],
                   source: str | os.PathLike[str] | None = None) -> PlateModel:
        """Build a model from its table and metadata, checking both; errors name ``source``.

        Raises
        ------
        InputError
            For a missing column, an unknown ``format_version``, an incomplete grid or inconsistent metadata.
        """
        if not metadata:
            raise InputError(source, "not a chladni plate model (no chladni_models metadata in the schema)")
        version = metadata.get("format_version")
        if version != FORMAT_VERSION:
            raise InputError(source, f"unknown plate-model format_version {version!r} "
                                     f"(this package reads {FORMAT_VERSION})")
        missing = [c for c in COLUMNS if c not in frame.columns]
        if missing:
            raise InputError(source, f"plate model lacks column(s) {', '.join(missing)}")
        try:
            plate = metadata["plate"]
            plate_size = (float(plate["width_mm"]), float(plate["height_mm"]))
            note_records = metadata["notes"]
            grid = metadata["grid"]
            ny, nx = int(grid["ny"]), int(grid["nx"])
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(source, f"plate-model metadata is incomplete ({exc!r})") from None
        notes = normalise_notes(note_records, source)
        frame = frame.sort_values(["note", "y_mm", "x_mm"], kind="stable")
        xs = np.unique(frame["x_mm"].to_numpy(float))
        ys = np.unique(frame["y_mm"].to_numpy(float))
        n = len(notes)
        if (xs.size, ys.size) != (nx, ny) or len(frame) != n * nx * ny:
            raise InputError(source, f"plate model grid is incomplete: {len(frame)} rows for {n} notes on a "
                                     f"{ny}x{nx} grid")
        if not np.array_equal(np.unique(frame["note"].to_numpy()), np.arange(n)):
            raise InputError(source, f"plate model notes must be 0-{n - 1}, matching its note table")
        shape = (n, ny, nx)
        node_x = frame["x_mm"].to_numpy(float).reshape(shape)
        node_y = frame["y_mm"].to_numpy(float).reshape(shape)
        if not (np.array_equal(node_x, np.broadcast_to(xs[None, None, :], shape))
                and np.array_equal(node_y, np.broadcast_to(ys[None, :, None], shape))):
            raise InputError(source, "plate model rows do not form the same full grid for every note")
        arrays = {name: frame[name].to_numpy(float).reshape(shape) for name in FIELDS}
        try:
            return cls(xs, ys, arrays["dx_mm"], arrays["dy_mm"], arrays["std_x_mm"], arrays["std_y_mm"],
                       n_samples=frame["n_samples"].to_numpy().reshape(shape), se_dx_mm=arrays["se_dx_mm"],
                       se_dy_mm=arrays["se_dy_mm"], notes=notes, plate_size_mm=plate_size,
                       provenance=metadata.get("provenance", {}))
        except ValueError as exc:
            raise InputError(source, f"invalid plate model ({exc})") from None

    @classmethod
    def read(cls, path: str | os.PathLike[str]) -> PlateModel:
        """Read a plate model written by :meth:`write` (or by any tool following the documented format).

        Raises
        ------
        InputError
            When the file is missing, not Parquet, truncated, another kind of table (a tracks or samples table:
            the message names both kinds), or not a valid plate model.
        """
        frame, metadata = read_table(path, PLATE_MODEL)
        return cls.from_frame(frame, metadata, source=path)

    # ------------------------------------------------------------------ comparison and summary
    def equals(self, other: object) -> bool:
        """True when both models hold the same grid, fields (NaN equal to NaN), notes, plate and provenance."""
        if not isinstance(other, PlateModel):
            return False
        return (self.plate_size_mm == other.plate_size_mm
                and np.array_equal(self.x_mm, other.x_mm) and np.array_equal(self.y_mm, other.y_mm)
                and all(np.array_equal(self.fields[f], other.fields[f], equal_nan=True) for f in FIELDS)
                and np.array_equal(self.n_samples, other.n_samples)
                and self.notes.equals(other.notes)
                and self.provenance == other.provenance)

    def summary(self) -> dict[str, Any]:
        """Plain-data summary: plate, grid, notes and per-note displacement and noise statistics (mm)."""
        mag = np.hypot(self.dx_mm, self.dy_mm).reshape(self.n_notes, -1)
        noise = np.hypot(self.std_x_mm, self.std_y_mm).reshape(self.n_notes, -1)
        supported = np.isfinite(mag)
        per_note = []
        for i, row in self.notes.iterrows():
            m = mag[i][supported[i]]
            s = noise[i][supported[i]]
            per_note.append({
                "note": int(row["note"]), "name": row["name"], "frequency_hz": float(row["frequency_hz"]),
                "amplitude": _nan_to_none(float(row["amplitude"])),
                "duration_ms": _nan_to_none(float(row["duration_ms"])),
                "supported_nodes": int(supported[i].sum()),
                "median_displacement_mm": _nan_to_none(float(np.median(m))) if m.size else None,
                "max_displacement_mm": _nan_to_none(float(np.max(m))) if m.size else None,
                "median_noise_mm": _nan_to_none(float(np.median(s))) if s.size else None,
            })
        finite = mag[supported]
        noise_finite = noise[supported]
        return {
            "plate_size_mm": list(self.plate_size_mm),
            "grid_shape": list(self.grid_shape),
            "n_notes": self.n_notes,
            "frequency_range_hz": [float(self.notes["frequency_hz"].min()),
                                   float(self.notes["frequency_hz"].max())],
            "supported_fraction": float(supported.mean()),
            "median_displacement_mm": float(np.median(finite)) if finite.size else None,
            "max_displacement_mm": float(np.max(finite)) if finite.size else None,
            "median_noise_mm": float(np.median(noise_finite)) if noise_finite.size else None,
            "producer": self.provenance.get("producer"),
            "per_note": per_note,
        }

    def __repr__(self) -> str:
        w, h = self.plate_size_mm
        return (f"PlateModel({self.n_notes} notes, grid {self.grid_shape[0]}x{self.grid_shape[1]}, "
                f"plate {w:g}x{h:g} mm)")
