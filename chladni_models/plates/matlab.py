"""The lab's MATLAB plate maps (``mapGrid`` with ``gU``, ``gV``, ``STD``; ``modeInfo``): import (:func:`read_mat_maps`,
:func:`read_mode_info`) and export (:func:`write_mat_maps`, the same layout)."""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import scipy.io

from chladni_models.core.errors import InputError
from chladni_models.core.fileio import atomic_path, provenance, starts_with
from chladni_models.core.notes import DEFAULT_DURATION_MS, chromatic_notes, notes_table
from chladni_models.plates.model import PlateModel

__all__ = ["read_mat_maps", "read_mode_info", "write_mat_maps"]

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
        if starts_with(path, b"PAR1"):  # a plate model given where the lab's maps are read
            raise InputError(path, "is a Parquet file (a plate model?), not a MATLAB .mat file: chladni info "
                                   "reads a plate model") from None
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
    if np.isinf(amp).any():
        raise InputError(path, "modeInfo.amp holds an infinite amplitude")
    if not np.all(np.isnan(dur) | (np.isfinite(dur) & (dur > 0))):
        raise InputError(path, "modeInfo.duration must be positive durations in ms")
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
        For a missing or unreadable file, no ``mapGrid``, inconsistent grid shapes, an infinite value or a negative
        ``STD``, maps that are NaN at every node (nothing to import), a non-positive plate size, or a note count
        that disagrees with ``modeInfo``.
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
        for field, values in (("gU", u), ("gV", v), ("STD", s)):
            # NaN marks a node without data; the format has no place for an infinite or negative value.
            bad = np.isinf(values) | ((values < 0) if field == "STD" else False)
            if bad.any():
                row, col = (int(c[0]) + 1 for c in np.nonzero(bad))
                rule = "is infinite" if np.isinf(values[row - 1, col - 1]) else "is negative (an RMS length)"
                raise InputError(path, f"mapGrid({i + 1}).{field}({row},{col}) {rule}")
        gu.append(u)
        gv.append(v)
        std.append(s)
    n = len(entries)
    u, v, s = np.stack(gu), np.stack(gv), np.stack(std)
    finite = np.isfinite(u) & np.isfinite(v) & np.isfinite(s)
    if not finite.any():
        # Valid as a plate model, but no use to anything downstream: refused before the caller writes anything.
        raise InputError(path, f"every node of all {n} maps is NaN: no data to import")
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
    sx = s / np.sqrt(2.0) * width
    sy = s / np.sqrt(2.0) * height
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


def _preimage(target: np.ndarray, guess: np.ndarray, forward: Any) -> np.ndarray:
    """``guess`` nudged by a few ulps wherever that makes ``forward(value)`` equal ``target`` bit for bit.

    The reader multiplies what the file holds by the plate size; ``(d / w) * w`` is not always ``d`` in floating
    point, but a neighbour of ``d / w`` is, and writing that one makes a round trip exact.
    """
    out = guess.copy()
    wrong = np.isfinite(target) & (forward(out) != target)
    for ulps in (1, -1, 2, -2, 3, -3, 4, -4):
        if not wrong.any():
            break
        candidate = guess.copy()
        step = np.sign(ulps) * np.inf
        for _ in range(abs(ulps)):
            candidate = np.nextafter(candidate, step)
        hit = wrong & (forward(candidate) == target)
        out[hit] = candidate[hit]
        wrong &= ~hit
    return out


def write_mat_maps(model: PlateModel, path: str | os.PathLike[str]) -> Path:
    """Write a plate model as the lab's MATLAB maps (the layout :func:`read_mat_maps` reads), for MATLAB tools.

    The file holds ``mapGrid(1..n)`` with ``gU``, ``gV`` (mean displacement after one play, in plate units:
    mm divided by the plate's width and height) and ``STD`` (RMS length of the 2-D residual displacement, plate
    units), arrays indexed ``[row=y, col=x]`` on ``meshgrid(linspace(0,1,nx), linspace(0,1,ny))``, and
    ``modeInfo`` (one struct of per-note ``freq`` in Hz, ``amp``, ``duration`` in ms). MATLAB v5 format.

    :func:`read_mat_maps` with the same plate size gives the model's fields back bit for bit where the model
    came from MATLAB maps (isotropic noise, as ``import-mat`` makes it). Not part of the layout, and so not kept:
    per-axis noise (``STD`` is the RMS length ``hypot(std_x / W, std_y / H)``, split evenly on reading), the
    standard errors, the support counts, note names (re-derived from the frequencies) and the provenance.

    Parameters
    ----------
    model : PlateModel
        The model; its grid must be the plate's uniform grid from edge to edge (as the lab's maps are).
    path : path-like
        The ``.mat`` file (written atomically).

    Raises
    ------
    InputError
        A grid that does not span the plate uniformly, or an output that cannot be written.
    """
    path = Path(path)
    width, height = model.plate_size_mm
    ny, nx = model.grid_shape
    for name, axis, size, n in (("x", model.x_mm, width, nx), ("y", model.y_mm, height, ny)):
        if not np.allclose(axis, np.linspace(0.0, size, n), rtol=0, atol=1e-9 * size):
            raise InputError(path, f"the plate model's {name} grid does not run uniformly from 0 to {size:g} mm; "
                                   "the lab's maps need the plate's grid from edge to edge")
    root2 = np.sqrt(2.0)
    u = _preimage(model.dx_mm, model.dx_mm / width, lambda a: a * width)
    v = _preimage(model.dy_mm, model.dy_mm / height, lambda a: a * height)
    sx, sy = model.std_x_mm, model.std_y_mm
    rms = np.hypot(sx / width, sy / height)
    if width == height:
        std = _preimage(sx, rms, lambda a: a / root2 * width)
        std = np.where(sx == sy, std, rms)
    else:
        std = rms
    # Each field as it is: NaN where the model has none (the reader marks a node unsupported when any is NaN).
    grid = np.empty((1, model.n_notes), dtype=[("gU", "O"), ("gV", "O"), ("STD", "O")])
    for i in range(model.n_notes):
        grid[0, i] = (u[i], v[i], std[i])
    notes = model.notes
    info = np.empty((1, 1), dtype=[("freq", "O"), ("amp", "O"), ("duration", "O")])
    info[0, 0] = (notes["frequency_hz"].to_numpy(float)[None, :], notes["amplitude"].to_numpy(float)[None, :],
                  notes["duration_ms"].to_numpy(float)[None, :])
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        scipy.io.savemat(fh, {"mapGrid": grid, "modeInfo": info}, do_compression=True, oned_as="row")
    logger.info("wrote %d maps on a %dx%d grid to %s", model.n_notes, ny, nx, path)
    return path
