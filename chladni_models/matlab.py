"""Import of the lab's MATLAB plate maps (``mapGrid`` with ``gU``, ``gV``, ``STD``; ``modeInfo``)."""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import scipy.io

from .errors import InputError
from .fileio import provenance
from .notes import DEFAULT_DURATION_MS, chromatic_notes, notes_table
from .plate_model import PlateModel

__all__ = ["read_mat_maps", "read_mode_info"]

logger = logging.getLogger(__name__)


def _loadmat(path: Path) -> dict[str, Any]:
    if not path.exists():
        raise InputError(path, "no such file")
    if path.is_dir():
        raise InputError(path, "is a folder, expected a MATLAB .mat file")
    try:
        return scipy.io.loadmat(path, squeeze_me=False, struct_as_record=True)
    except NotImplementedError:
        raise InputError(path, "MATLAB v7.3 (HDF5) files are not supported; save with -v7 in MATLAB") from None
    except Exception as exc:  # scipy raises ValueError, TypeError, OSError, MatReadError... on bad bytes
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise InputError(path, f"not a readable MATLAB .mat file ({reason})") from None


def _struct_entries(value: Any, name: str, path: Path) -> list[np.void]:
    if not isinstance(value, np.ndarray) or value.dtype.names is None:
        raise InputError(path, f"'{name}' is not a MATLAB struct array")
    return list(value.reshape(-1, order="F"))


def _field(entry: np.void, field: str, struct: str, index: int, path: Path) -> np.ndarray:
    if field not in (entry.dtype.names or ()):
        raise InputError(path, f"'{struct}' has no field '{field}'")
    value = entry[field]
    try:
        return np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise InputError(path, f"{struct}({index + 1}).{field} is not numeric") from None


def read_mode_info(path: str | os.PathLike[str], mat: dict[str, Any] | None = None) -> pd.DataFrame | None:
    """Read ``modeInfo`` (``freq`` in Hz, ``amp``, ``duration`` in ms) into a note table.

    Parameters
    ----------
    path : path-like
        The ``.mat`` file holding ``modeInfo``.
    mat : dict, optional
        Already-loaded contents of ``path``.

    Returns
    -------
    DataFrame or None
        Note table, or ``None`` when the file has no ``modeInfo``.
    """
    path = Path(path)
    mat = _loadmat(path) if mat is None else mat
    if "modeInfo" not in mat:
        return None
    entries = _struct_entries(mat["modeInfo"], "modeInfo", path)
    if len(entries) == 1:
        # One struct holding per-note arrays (the lab's layout).
        entry = entries[0]
        freq = _field(entry, "freq", "modeInfo", 0, path).ravel()
        amp = (_field(entry, "amp", "modeInfo", 0, path).ravel() if "amp" in entry.dtype.names
               else np.full(freq.size, np.nan))
        dur = (_field(entry, "duration", "modeInfo", 0, path).ravel() if "duration" in entry.dtype.names
               else np.full(freq.size, DEFAULT_DURATION_MS))
    else:
        # A struct array with one element per note.
        freq = np.array([_field(e, "freq", "modeInfo", i, path).item() for i, e in enumerate(entries)])
        amp = np.array([_field(e, "amp", "modeInfo", i, path).item() if "amp" in e.dtype.names else np.nan
                        for i, e in enumerate(entries)])
        dur = np.array([_field(e, "duration", "modeInfo", i, path).item() if "duration" in e.dtype.names
                        else DEFAULT_DURATION_MS for i, e in enumerate(entries)])
    if dur.size == 1:
        dur = np.full(freq.size, dur.item())
    if not (amp.size == freq.size == dur.size) or freq.size == 0:
        raise InputError(path, f"modeInfo fields disagree in length (freq {freq.size}, amp {amp.size}, "
                               f"duration {dur.size})")
    if not np.all(np.isfinite(freq) & (freq > 0)):
        raise InputError(path, "modeInfo.freq must be positive frequencies in Hz")
    return notes_table(freq, amp, dur)


def read_mat_maps(path: str | os.PathLike[str], plate_size_mm: float | tuple[float, float] = 50.0,
                  mode_info: str | os.PathLike[str] | None = None) -> PlateModel:
    """Read the lab's MATLAB maps into a :class:`PlateModel`.

    The ``.mat`` holds ``mapGrid(1..n)`` structs with ``gU``, ``gV`` (mean displacement after one play) and
    ``STD`` (RMS length of the 2-D residual displacement) on a grid
    ``meshgrid(linspace(0,1,nx), linspace(0,1,ny))`` in normalised plate units, x right, y down, arrays
    indexed ``[row=y, col=x]``. Displacements are scaled by the plate size to mm, and the per-axis noise
    standard deviation is ``STD / sqrt(2)`` (an isotropic split of the RMS length).

    Parameters
    ----------
    path : path-like
        The maps file (e.g. ``maps-2020-5.mat``).
    plate_size_mm : float or (float, float)
        Plate width (and height) in mm; the lab's plate is 50 mm.
    mode_info : path-like, optional
        A separate ``.mat`` with ``modeInfo``; otherwise ``modeInfo`` is taken from ``path`` when present,
        else the default chromatic notes (C6 up) played for 500 ms are assumed.

    Raises
    ------
    InputError
        For a missing or unreadable file, no ``mapGrid``, inconsistent grid shapes, a non-positive plate size,
        or a note count that disagrees with ``modeInfo``.
    """
    path = Path(path)
    size = np.broadcast_to(np.asarray(plate_size_mm, dtype=float), (2,))
    if not np.all(np.isfinite(size) & (size > 0)):
        raise InputError(None, f"plate size must be positive, got {plate_size_mm!r} mm")
    width, height = float(size[0]), float(size[1])
    mat = _loadmat(path)
    if "mapGrid" not in mat:
        found = ", ".join(k for k in mat if not k.startswith("__")) or "nothing"
        raise InputError(path, f"no 'mapGrid' variable (found: {found})")
    entries = _struct_entries(mat["mapGrid"], "mapGrid", path)
    if not entries:
        raise InputError(path, "'mapGrid' is empty")
    gu, gv, std = [], [], []
    shape = None
    for i, entry in enumerate(entries):
        u, v, s = (_field(entry, f, "mapGrid", i, path) for f in ("gU", "gV", "STD"))
        if shape is None:
            shape = u.shape
        if u.ndim != 2 or min(u.shape) < 2 or not (u.shape == v.shape == s.shape == shape):
            raise InputError(path, f"mapGrid({i + 1}) grids have shapes gU {u.shape}, gV {v.shape}, "
                                   f"STD {s.shape}; expected matching 2-D grids like those of mapGrid(1) "
                                   f"{shape}")
        gu.append(u)
        gv.append(v)
        std.append(s)
    n = len(entries)
    notes = None
    info_source = None
    if mode_info is not None:
        info_source = Path(mode_info)
        notes = read_mode_info(info_source)
        if notes is None:
            raise InputError(info_source, "no 'modeInfo' variable")
    elif "modeInfo" in mat:
        info_source = path
        notes = read_mode_info(path, mat)
    if notes is None:
        logger.warning("%s: no modeInfo; assuming the chromatic scale from C6, 500 ms per play", path)
        notes = chromatic_notes(n)
    elif len(notes) != n:
        raise InputError(info_source, f"modeInfo lists {len(notes)} notes but {path} has {n} maps")
    ny, nx = shape
    u, v, s = np.stack(gu), np.stack(gv), np.stack(std)
    sx = s / np.sqrt(2.0) * width
    sy = s / np.sqrt(2.0) * height
    finite = np.isfinite(u) & np.isfinite(v) & np.isfinite(s)
    n_samples = np.where(finite, -1, 0)
    sources: list[str | os.PathLike[str]] = [path]
    if info_source is not None and info_source != path:
        sources.append(info_source)
    prov = provenance("chladni import-mat", {"plate_size_mm": [width, height],
                                             "mode_info": None if mode_info is None else str(mode_info),
                                             "std_split": "per-axis std = STD / sqrt(2)"}, sources)
    model = PlateModel(np.linspace(0.0, width, nx), np.linspace(0.0, height, ny), u * width, v * height,
                       np.where(finite, sx, np.nan), np.where(finite, sy, np.nan), n_samples=n_samples,
                       notes=notes, plate_size_mm=(width, height), provenance=prov)
    logger.info("imported %d maps on a %dx%d grid from %s", n, ny, nx, path)
    return model
