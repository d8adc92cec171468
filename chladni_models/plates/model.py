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
import numbers
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from chladni_models.core.errors import InputError
from chladni_models.core.fileio import provenance as make_provenance
from chladni_models.core.fileio import write_parquet_table
from chladni_models.core.notes import as_note_indices, chromatic_notes
from chladni_models.core.tables import PLATE_FIELDS, PLATE_MODEL, normalise_notes, read_table, table_metadata

__all__ = ["COLUMNS", "FIELDS", "FORMAT_VERSION", "MAX_GRID", "MIN_NODE_SPACING_FRACTION", "PlateModel"]

logger = logging.getLogger(__name__)

#: Version of the on-disk format that this package writes and reads.
FORMAT_VERSION = 1
#: Per-node float fields, each an array (n_notes, ny, nx) in mm (alias of
#: :data:`chladni_models.core.tables.PLATE_FIELDS`).
FIELDS = PLATE_FIELDS
#: Columns of the Parquet table, in order (alias of ``chladni_models.core.tables.PLATE_MODEL.columns``).
COLUMNS = PLATE_MODEL.columns


def _nan_to_none(value: Any) -> Any:
    if isinstance(value, float) and math.isnan(value):
        return None
    return value


def _lerp(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    # Exact at the nodes even when the unused neighbour is NaN (so a model compared with itself gives 0).
    return np.where(t == 0.0, a, np.where(t == 1.0, b, a + t * (b - a)))


#: Smallest spacing of grid nodes a plate model may have, as a fraction of the plate's width (x) or height (y).
#: Nodes this close (0.05 mm on the lab's 50 mm plate, below a particle's size and the tracking precision) carry
#: no measurement of their own, so an axis with them is corrupt (e.g. a node repeated with rounding noise); and the
#: simulator resamples a non-uniform grid onto a uniform one at its smallest spacing, so its tables grow as
#: (plate / spacing)^2 cells per note (what two nearly coincident nodes asked for: docs/plate-model-format.md,
#: "Validation").
MIN_NODE_SPACING_FRACTION = 1e-3
#: Nodes per axis at most of the plate models the library builds (chladni synth-plate, chladni fit): the memory of
#: building a 52-note model grows with its nodes, and this bound keeps it within what a workstation holds (the
#: measured cost per node: docs/plate-model-format.md, "Grid size"); 0.17 mm on the lab's 50 mm plate, finer than
#: the tracking resolves.
MAX_GRID = 301

#: Fields that are NaN exactly where the node has no data (the standard errors may also be NaN: unknown).
_SUPPORT_FIELDS = ("dx_mm", "dy_mm", "std_x_mm", "std_y_mm")


def _text(value: Any) -> str:
    """A value for a message: numbers compactly (``25``, ``nan``, ``inf``), anything else as its repr."""
    return f"{float(value):g}" if isinstance(value, numbers.Real) and not isinstance(value, bool) else repr(value)


def _is_whole(value: Any) -> bool:
    """An int, or a whole float as some JSON writers give (never a bool)."""
    return not isinstance(value, bool) and (isinstance(value, numbers.Integral)
                                            or (isinstance(value, float) and value.is_integer()))


def _checked_metadata(metadata: Mapping[str, Any], source: str | os.PathLike[str] | None
                      ) -> tuple[tuple[float, float], tuple[int, int], pd.DataFrame, dict[str, Any]]:
    """Plate size, grid shape ``(ny, nx)``, note table and provenance of a metadata document, each checked."""
    def fail(problem: str) -> None:
        raise InputError(source, f"plate-model metadata {problem}")

    for key in ("plate", "grid"):
        if key not in metadata:
            fail(f"lacks {key}")
        if not isinstance(metadata[key], Mapping):
            fail(f"{key} must be a JSON object, got {type(metadata[key]).__name__}")
    plate, grid = metadata["plate"], metadata["grid"]
    for key in ("width_mm", "height_mm"):
        v = plate.get(key)
        if isinstance(v, bool) or not isinstance(v, numbers.Real) or not (math.isfinite(v) and v > 0):
            fail(f"plate.{key} must be a positive number, got {_text(v)}")
    for key in ("ny", "nx"):
        if not (_is_whole(grid.get(key)) and grid[key] >= 2):
            fail(f"grid.{key} must be a whole number of nodes >= 2, got {_text(grid.get(key))}")
    records = metadata.get("notes")
    if not (isinstance(records, list) and records and all(isinstance(r, Mapping) for r in records)):
        fail("notes must be a non-empty list of note objects")
    if not all(_is_whole(r.get("note")) for r in records):
        raise InputError(source, "note table: every note index must be a whole number")
    notes = normalise_notes(records, source)
    freq, amp, dur = (notes[c].to_numpy(float) for c in ("frequency_hz", "amplitude", "duration_ms"))
    for col, v, ok, rule in (
            ("frequency_hz", freq, np.isfinite(freq) & (freq > 0), "a positive number of Hz"),
            ("amplitude", amp, ~np.isinf(amp), "a finite number or null (unknown)"),
            ("duration_ms", dur, np.isnan(dur) | (np.isfinite(dur) & (dur > 0)), "a positive number of ms or null")):
        if not ok.all():
            k = int(np.flatnonzero(~ok)[0])
            raise InputError(source, f"note table: {col} of note {k} ({notes['name'].iloc[k]}) is {_text(v[k])}, "
                                     f"expected {rule}")
    provenance = metadata.get("provenance", {})
    if not isinstance(provenance, Mapping):
        fail(f"provenance must be a JSON object, got {type(provenance).__name__}")
    return ((float(plate["width_mm"]), float(plate["height_mm"])), (int(grid["ny"]), int(grid["nx"])), notes,
            dict(provenance))


class _TableCheck:
    """The checks of a plate-model table (see :meth:`PlateModel.from_frame`); a failure names the file, the column
    and the first offending row (its position in the file, note and node).

    ``values`` holds every column as a float array once :meth:`columns` has passed.
    """

    def __init__(self, frame: pd.DataFrame, source: str | os.PathLike[str] | None) -> None:
        self.frame = frame
        self.source = source
        self.values: dict[str, np.ndarray] = {}

    def row(self, mask: np.ndarray) -> str:
        """The first row where ``mask`` holds, for a message, and how many more there are."""
        i = int(np.flatnonzero(mask)[0])
        r = self.frame.iloc[i]
        more = int(np.count_nonzero(mask)) - 1
        return (f"row {i} (note {_text(r['note'])}, x_mm {_text(r['x_mm'])}, y_mm {_text(r['y_mm'])})"
                f"{f' and {more} other row(s)' if more else ''}")

    def refuse(self, name: str, bad: np.ndarray, rule: str) -> None:
        """Raise an InputError when ``bad`` holds anywhere: column ``name``, its first bad value and row, ``rule``."""
        if bad.any():
            raise InputError(self.source, f"column {name} holds {_text(self.values[name][bad][0])} at "
                                          f"{self.row(bad)}: {rule}")

    def columns(self) -> None:
        """Every column holds numbers; ``note`` and ``n_samples`` whole ones."""
        for name in COLUMNS:
            column = self.frame[name]
            if column.dtype.kind not in "fiu":  # bool, strings, objects, dates: not the numbers the format asks for
                given = column.dropna()
                example = f" such as {given.iloc[0]!r}" if len(given) else ""
                raise InputError(self.source, f"column {name} must hold numbers, got {column.dtype} values{example}")
            self.values[name] = column.to_numpy(float)
        for name, hint in (("note", ""), ("n_samples", "; 0 marks a node without data, -1 an unknown count")):
            v = self.values[name]
            self.refuse(name, ~np.isfinite(v) | (v != np.round(v)), f"it must hold whole numbers{hint}")

    def numbers(self, notes: pd.DataFrame) -> None:
        """Finiteness and signs, NaN only at nodes without data, frequencies those of the note table."""
        values, refuse = self.values, self.refuse
        for name in ("frequency_hz", "x_mm", "y_mm"):
            refuse(name, ~np.isfinite(values[name]), "it must be a finite number")
        for name in FIELDS:
            refuse(name, np.isinf(values[name]), "a field is a finite number, or NaN at a node without data")
        for name in ("std_x_mm", "std_y_mm", "se_dx_mm", "se_dy_mm"):
            refuse(name, values[name] < 0, "a standard deviation or error cannot be negative")
        n_samples = values["n_samples"]
        refuse("n_samples", n_samples < -1, "it counts the samples behind a node (0: no data) or is -1 (unknown)")
        for name in _SUPPORT_FIELDS:
            bad = np.isnan(values[name]) & (n_samples != 0)
            if bad.any():
                refuse(name, bad, f"only a node without data (n_samples 0) may be NaN, and this one's n_samples is "
                                  f"{_text(n_samples[bad][0])}")
        note = values["note"]
        known = (note >= 0) & (note < len(notes))
        expected = np.full(note.shape, np.nan)
        expected[known] = notes["frequency_hz"].to_numpy(float)[note[known].astype(np.int64)]
        # The column repeats the note table; a tool that stored it as float32 is still right to 1e-7.
        refuse("frequency_hz", known & ~np.isclose(values["frequency_hz"], expected, rtol=1e-6, atol=0.0),
               "it disagrees with the frequency of that note in the note table (metadata notes)")

    def axes(self, xs: np.ndarray, ys: np.ndarray, plate_size: tuple[float, float]) -> None:
        """Grid nodes on the plate, and at least :data:`MIN_NODE_SPACING_FRACTION` of the plate apart."""
        for name, axis, size in (("x_mm", xs, plate_size[0]), ("y_mm", ys, plate_size[1])):
            column = self.values[name]
            # The constructor's tolerance: nodes computed as k * size / (n - 1) may overshoot the edge by rounding.
            self.refuse(name, (column < -1e-9) | (column > size + 1e-9),
                        f"grid nodes must lie on the plate [0, {size:g}] mm")
            gaps = np.diff(axis)
            spacing = MIN_NODE_SPACING_FRACTION * size
            if gaps.size and gaps.min() < spacing:
                i = int(np.argmin(gaps))
                raise InputError(self.source, f"column {name}: grid nodes {axis[i]:.12g} and {axis[i + 1]:.12g} mm "
                                              f"are only {gaps[i]:.3g} mm apart; nodes must be at least {spacing:g} "
                                              f"mm ({MIN_NODE_SPACING_FRACTION:g} of the {size:g} mm plate) apart")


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
        chromatic scale from C6 (:func:`chladni_models.core.notes.chromatic_notes`).
    plate_size_mm : (float, float)
        Plate width and height in mm.
    provenance : mapping, optional
        Where the model came from (see :func:`chladni_models.core.fileio.provenance`).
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
        #: The file the model was read from (set by :meth:`read`), named in messages of its users; None otherwise.
        self.source: str | None = None

    # ------------------------------------------------------------------ shape and access
    @property
    def n_notes(self) -> int:
        """Number of notes."""
        return self.fields["dx_mm"].shape[0]

    def fingerprint(self) -> str:
        """The sha256 (hex) of what the model says about the plate: its size, grid, fields and notes (frequency
        and duration), not where or when it was written; two files of one model share it, and an evaluation or a
        session records it to name the plate it was made on."""
        import hashlib

        digest = hashlib.sha256()
        digest.update(np.asarray(self.plate_size_mm, "<f8").tobytes())
        for axis in (self.x_mm, self.y_mm):
            digest.update(np.ascontiguousarray(axis, "<f8").tobytes())
        for name in sorted(self.fields):
            digest.update(name.encode())
            digest.update(np.ascontiguousarray(self.fields[name], "<f8").tobytes())
        for column in ("frequency_hz", "duration_ms"):
            digest.update(np.ascontiguousarray(self.notes[column].to_numpy(float), "<f8").tobytes())
        return digest.hexdigest()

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

    @property
    def supported(self) -> np.ndarray:
        """Nodes with data, bool array (n_notes, ny, nx): ``n_samples`` not 0 and every mean and noise field finite.

        A model may have none (every node NaN, ``n_samples`` 0: valid per the format, e.g. a fit of too few
        samples); it can be read and summarised, but not simulated.
        """
        finite = np.logical_and.reduce([np.isfinite(self.fields[name]) for name in _SUPPORT_FIELDS])
        return finite & (self.n_samples != 0)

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
        """The JSON document stored in the Parquet schema metadata (:func:`chladni_models.core.tables.table_metadata`
        of :data:`~chladni_models.core.tables.PLATE_MODEL` with ``format_version`` and ``grid``)."""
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
        """Build a model from its table and metadata, checking both; errors name ``source`` and the column.

        The rules are those of ``docs/plate-model-format.md`` ("Validation"): numeric columns, finite grid
        positions and frequencies, fields finite or NaN (NaN only at a node without data, ``n_samples`` 0; ``inf``
        never), standard deviations and errors ``>= 0``, ``n_samples >= -1``, the same full rectangular grid for
        every note with nodes on the plate at least :data:`MIN_NODE_SPACING_FRACTION` of the plate apart, and
        metadata of the documented types. A valid model is read unchanged (the same arrays).

        Raises
        ------
        InputError
            For a missing or non-numeric column, a value the format does not allow (the message names the column
            and the row), an unknown ``format_version``, an incomplete or irregular grid, or metadata of the wrong
            type.
        """
        if not isinstance(metadata, Mapping):
            raise InputError(source, f"plate model metadata must be a JSON object, got {type(metadata).__name__}")
        if not metadata:
            raise InputError(source, "not a chladni plate model (no chladni_models metadata in the schema)")
        version = metadata.get("format_version")
        if version != FORMAT_VERSION:
            raise InputError(source, f"unknown plate-model format_version {version!r} "
                                     f"(this package reads {FORMAT_VERSION})")
        missing = [c for c in COLUMNS if c not in frame.columns]
        if missing:
            raise InputError(source, f"plate model lacks column(s) {', '.join(missing)}")
        plate_size, (ny, nx), notes, provenance = _checked_metadata(metadata, source)
        check = _TableCheck(frame, source)
        check.columns()
        check.numbers(notes)
        values = check.values
        order = np.lexsort((values["x_mm"], values["y_mm"], values["note"]))  # as a stable sort by note, y, x
        xs, ys = np.unique(values["x_mm"]), np.unique(values["y_mm"])
        check.axes(xs, ys, plate_size)
        n = len(notes)
        if (xs.size, ys.size) != (nx, ny) or len(frame) != n * nx * ny:
            raise InputError(source, f"plate model grid is incomplete: {len(frame)} rows for {n} notes on a "
                                     f"{ny}x{nx} grid")
        if not np.array_equal(np.unique(values["note"]), np.arange(n)):
            raise InputError(source, f"plate model notes must be 0-{n - 1}, matching its note table")
        shape = (n, ny, nx)
        node_note = values["note"][order].reshape(shape)
        node_x = values["x_mm"][order].reshape(shape)
        node_y = values["y_mm"][order].reshape(shape)
        if not (np.array_equal(node_note, np.broadcast_to(np.arange(n)[:, None, None], shape))
                and np.array_equal(node_x, np.broadcast_to(xs[None, None, :], shape))
                and np.array_equal(node_y, np.broadcast_to(ys[None, :, None], shape))):
            raise InputError(source, "plate model rows do not form the same full grid for every note")
        frame = frame.iloc[order]
        arrays = {name: frame[name].to_numpy(float).reshape(shape) for name in FIELDS}
        try:
            model = cls(xs, ys, arrays["dx_mm"], arrays["dy_mm"], arrays["std_x_mm"], arrays["std_y_mm"],
                        n_samples=frame["n_samples"].to_numpy().reshape(shape), se_dx_mm=arrays["se_dx_mm"],
                        se_dy_mm=arrays["se_dy_mm"], notes=notes, plate_size_mm=plate_size,
                        provenance=provenance)
        except ValueError as exc:
            raise InputError(source, f"invalid plate model ({exc})") from None
        model.source = None if source is None else str(source)
        return model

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
        """Plain-data summary: plate, grid, notes and per-note displacement and noise statistics (mm).

        A statistic over no node with data (a note left unfitted, a model without any supported node) is NaN, so a
        printed summary says ``nan`` and a JSON one ``null``.
        """
        def stat(function: Any, values: np.ndarray) -> float:
            return float(function(values)) if values.size else math.nan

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
                "median_displacement_mm": stat(np.median, m),
                "max_displacement_mm": stat(np.max, m),
                "median_noise_mm": stat(np.median, s),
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
            "median_displacement_mm": stat(np.median, finite),
            "max_displacement_mm": stat(np.max, finite),
            "median_noise_mm": stat(np.median, noise_finite),
            "producer": self.provenance.get("producer"),
            "per_note": per_note,
        }

    def __repr__(self) -> str:
        w, h = self.plate_size_mm
        return (f"PlateModel({self.n_notes} notes, grid {self.grid_shape[0]}x{self.grid_shape[1]}, "
                f"plate {w:g}x{h:g} mm)")
