"""Stochastic one-play transitions of particles on a plate, drawn from a plate model.

A play of note ``k`` moves a particle at ``p`` to ``p + d_k(p) + e`` where ``d_k`` is the model's mean
displacement field (bilinear between grid nodes) and ``e`` is noise with the model's per-axis standard
deviation at ``p``: independent Gaussian along x and y (``noise="gaussian"``), none (``noise="none"``), or
resampled standardised empirical residuals (``noise="residuals"``).

The step is vectorised over any batch of independent plates with ``P`` particles each; every particle on one
plate hears the same note, as on the real rig. For speed the fields are held as per-note tables of bilinear
coefficients in float32 (one row of 4 coefficients per grid cell and field), so a step is a handful of
gathers and array operations with no Python loop over particles or plates.

Coordinates are mm, origin at the plate's top-left corner, x right, y down.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from typing import Any

import numpy as np

from chladni_models.core.errors import InputError
from chladni_models.core.notes import as_note_indices
from chladni_models.plates.model import PlateModel

__all__ = ["MAX_TABLE_BYTES", "NOISE_MODES", "Simulator", "load_model"]

logger = logging.getLogger(__name__)

#: Particles per call up to which :meth:`Simulator.step` takes the path of a few particles (the same numbers).
_SMALL_PARTICLES = 16

#: Noise models accepted by :class:`Simulator`.
NOISE_MODES = ("gaussian", "none", "residuals")

_F32 = np.float32
#: Memory the tables of a model on a non-uniform grid may take once resampled onto a uniform grid, bytes.
MAX_TABLE_BYTES = 2 << 30


def load_model(model: PlateModel | str | os.PathLike[str]) -> PlateModel:
    """A :class:`PlateModel` given itself or the path of its Parquet file (read with :meth:`PlateModel.read`)."""
    if isinstance(model, PlateModel):
        return model
    return PlateModel.read(model)


def _uniform_axis(axis: np.ndarray) -> bool:
    steps = np.diff(axis)
    return bool(np.allclose(steps, steps[0], rtol=1e-9, atol=1e-12))


class Simulator:
    """Draw particle positions after one play of a note, from a plate model.

    Parameters
    ----------
    model : PlateModel or path
        The plate model (or the path of its Parquet file).
    seed : int, numpy Generator or None
        Seed of the random stream (``numpy.random.default_rng(seed)``); a Generator is used as is. The same seed
        and the same sequence of calls give the same positions.
    noise : {"gaussian", "none", "residuals"}
        ``"gaussian"``: independent normal noise along x and y with the model's per-axis std at the particle's
        position (drawn by Box-Muller from float32 uniforms, so tails are cut at about 5.8 std).
        ``"none"``: the mean field only (deterministic). ``"residuals"``: standardised empirical residuals
        (residual divided by the local per-axis std) resampled with replacement for the played note and scaled
        by the local std; they come from ``residuals`` or, when that is None, from a ``residuals``
        attribute of the model.
    residuals : array (n_notes, R, 2) or (R, 2), optional
        Standardised residual samples per note (or one pool for every note), dimensionless; finite.
    dtype : numpy float dtype
        Precision of the tables and of the returned positions (default float32, which resolves positions
        to about 4 nm on a 50 mm plate).

    Notes
    -----
    The tables need a uniform grid; a model on a non-uniform grid is first resampled (bilinearly) onto a
    uniform grid with its smallest node spacing (refused when the tables would exceed :data:`MAX_TABLE_BYTES`).
    A model without any node with data (:attr:`PlateModel.supported`) is refused with an :class:`InputError`
    naming its file. Positions beyond the outermost nodes but on the plate use the edge values (as
    :meth:`PlateModel.displacement` does). A cell with a NaN node (unsupported by data)
    gives NaN positions, which are flagged like positions off the plate.
    """

    def __init__(self, model: PlateModel | str | os.PathLike[str], seed: Any = 0, noise: str = "gaussian", *,
                 residuals: np.ndarray | None = None, dtype: Any = np.float32) -> None:
        model = load_model(model)
        if noise not in NOISE_MODES:
            raise ValueError(f"noise must be one of {', '.join(NOISE_MODES)}, got {noise!r}")
        if not model.supported.any():
            # Valid as a file (a fit of too few samples), but every play would lose every particle.
            raise InputError(model.source, "the plate model has no node with data (every field NaN, n_samples 0): "
                                           "nothing to simulate")
        self.model = model
        self.noise = noise
        self.dtype = np.dtype(dtype)
        if self.dtype.kind != "f":
            raise ValueError(f"dtype must be a float type, got {self.dtype}")
        self.rng = np.random.default_rng(seed)
        self.n_notes = model.n_notes
        self.plate_size_mm = model.plate_size_mm
        grid = model
        if not (_uniform_axis(model.x_mm) and _uniform_axis(model.y_mm)):
            h = min(np.diff(model.x_mm).min(), np.diff(model.y_mm).min())
            nx = int(np.ceil((model.x_mm[-1] - model.x_mm[0]) / h)) + 1
            ny = int(np.ceil((model.y_mm[-1] - model.y_mm[0]) / h)) + 1
            table_bytes = 16 * self.n_notes * (nx - 1) * (ny - 1) * self.dtype.itemsize
            if table_bytes > MAX_TABLE_BYTES:
                # A few closely spaced nodes in an otherwise coarse grid would make the tables huge.
                raise InputError(model.source, f"the non-uniform grid (smallest spacing {h:.3g} mm) would need "
                                               f"{ny}x{nx} uniform nodes, {table_bytes / 2**30:.1f} GiB of "
                                               f"simulator tables (at most {MAX_TABLE_BYTES / 2**30:g} GiB)")
            grid = model.resampled(np.linspace(model.x_mm[0], model.x_mm[-1], nx),
                                   np.linspace(model.y_mm[0], model.y_mm[-1], ny))
            logger.info("resampled the non-uniform model grid onto %dx%d nodes for the simulator tables", ny, nx)
        self._x0, self._y0 = float(grid.x_mm[0]), float(grid.y_mm[0])
        self._nx, self._ny = grid.x_mm.size, grid.y_mm.size
        self._inv_hx = (self._nx - 1) / float(grid.x_mm[-1] - grid.x_mm[0])
        self._inv_hy = (self._ny - 1) / float(grid.y_mm[-1] - grid.y_mm[0])
        self._cells = (self._ny - 1) * (self._nx - 1)
        fields = np.stack([grid.dx_mm, grid.dy_mm, grid.std_x_mm, grid.std_y_mm])  # (4, K, ny, nx)
        f00, f10 = fields[:, :, :-1, :-1], fields[:, :, :-1, 1:]
        f01, f11 = fields[:, :, 1:, :-1], fields[:, :, 1:, 1:]
        # Field value in a cell: a + b t + c s + d t s, with (t, s) the position within the cell.
        coef = np.stack([f00, f10 - f00, f01 - f00, f11 - f10 - f01 + f00], axis=1)  # (4 fields, 4 coef, K, ...)
        # One (16, cells) table whose rows are the 16 coefficient arrays: a few particles gather all of theirs
        # in one call (:meth:`_run_small`), many go row by row.
        self._coef_table = np.ascontiguousarray(coef.reshape(16, -1), dtype=self.dtype)
        self._coef = list(self._coef_table)
        self._coef_flat = self._coef_table.reshape(-1)
        self._coef_rows = (np.arange(16, dtype=np.intp) * self._coef_table.shape[1])[:, None]
        self._max_fx = np.nextafter(self.dtype.type(self._nx - 1), self.dtype.type(0))
        self._max_fy = np.nextafter(self.dtype.type(self._ny - 1), self.dtype.type(0))
        self._residuals: np.ndarray | None = None
        if noise == "residuals":
            pool = residuals if residuals is not None else getattr(model, "residuals", None)
            if pool is None:
                raise ValueError("noise='residuals' needs residual samples: pass residuals= or use a model "
                                 "that carries a 'residuals' attribute")
            pool = np.asarray(pool, dtype=float)
            if pool.ndim == 2:
                pool = np.broadcast_to(pool, (self.n_notes, *pool.shape))
            if pool.ndim != 3 or pool.shape[0] != self.n_notes or pool.shape[2] != 2 or pool.shape[1] < 1:
                raise ValueError(f"residuals must have shape (n_notes, R, 2) or (R, 2), got {pool.shape}")
            if not np.all(np.isfinite(pool)):
                raise ValueError("residuals must be finite")
            self._residuals = np.ascontiguousarray(pool, dtype=self.dtype)
        # Isotropic noise (std_x == std_y, as in the lab's maps and the reference plates) needs one table less.
        self._isotropic = bool(np.array_equal(grid.std_x_mm, grid.std_y_mm, equal_nan=True))
        self._ws: dict[str, np.ndarray] = {}
        self._views: dict[int, dict[str, np.ndarray]] = {}
        ftype = self.dtype.type
        self._zero, self._width, self._height = ftype(0), ftype(self.plate_size_mm[0]), ftype(self.plate_size_mm[1])
        self._x0f, self._y0f = ftype(self._x0), ftype(self._y0)
        self._inv_hxf, self._inv_hyf = ftype(self._inv_hx), ftype(self._inv_hy)
        self._float_cells = self.n_notes * self._cells < 2 ** (np.finfo(self.dtype).nmant + 1)
        self._inv_f = np.array([self._inv_hxf, self._inv_hyf], dtype=self.dtype)
        self._origin_f = np.array([self._x0f, self._y0f], dtype=self.dtype)
        self._max_f = np.array([self._max_fx, self._max_fy], dtype=self.dtype)
        self._size_f = np.array([self._width, self._height], dtype=self.dtype)
        #: Particles per block of work (whole plates): bounds the scratch memory for huge batches.
        self.block_particles = 1 << 18

    # ------------------------------------------------------------------ helpers
    def reseed(self, seed: Any) -> None:
        """Restart the random stream from ``seed`` (an int, a Generator, or None)."""
        self.rng = np.random.default_rng(seed)

    def _prepare(self, xy_mm: Any, notes: Any) -> tuple[np.ndarray, np.ndarray, tuple[int, ...]]:
        xy = np.asarray(xy_mm)
        if xy.ndim < 2 or xy.shape[-1] != 2:
            raise ValueError(f"xy_mm must have shape (..., P, 2), got {xy.shape}")
        batch = xy.shape[:-2]
        k = as_note_indices(notes, self.n_notes)
        if k.shape != batch:
            try:
                k = np.broadcast_to(k, batch)
            except ValueError:
                raise ValueError(f"notes must have the batch shape {batch} of xy_mm {xy.shape}, "
                                 f"got {k.shape}") from None
        return xy, k, batch

    def _workspace(self, n: int) -> dict[str, np.ndarray]:
        """Scratch arrays for blocks of up to ``n`` particles, reused across calls.

        Fresh large arrays would cost page faults on every step.
        """
        ws = self._ws
        if ws.get("n") is None or ws["n"].size < n:
            f, i = self.dtype, np.intp
            ws.clear()
            self._views.clear()
            ws["n"] = np.empty(n, dtype=np.int8)
            for name in ("x", "y", "t", "s", "a", "b", "c", "d", "f0", "f1", "f2", "f3"):
                ws[name] = np.empty(n, dtype=f)
            for name in ("i", "j", "base"):
                ws[name] = np.empty(n, dtype=i)
            ws["u"] = np.empty(2 * n, dtype=_F32)
            ws["z"] = np.empty(n, dtype=_F32)
            ws["on"] = np.empty(n, dtype=bool)
            ws["tmp"] = np.empty(n, dtype=bool)
        return ws

    def _blocks(self, xy_mm: Any, notes: Any) -> tuple[np.ndarray, np.ndarray, tuple[int, ...], list[slice]]:
        """Positions (B, P, 2), notes (B,), the original shape, and slices of whole plates per block."""
        xy, k, _ = self._prepare(xy_mm, notes)
        shape = xy.shape
        plates = xy.reshape(-1, shape[-2], 2)
        per = max(1, self.block_particles // max(1, shape[-2]))
        self._workspace(min(per, plates.shape[0]) * shape[-2])
        blocks = [slice(b, b + per) for b in range(0, plates.shape[0], per)]
        return plates, k.reshape(-1), shape, blocks

    def _evaluate(self, plates: np.ndarray, k: np.ndarray, which: tuple[int, ...]) -> tuple[list[np.ndarray],
                                                                                          dict[str, np.ndarray]]:
        """Fields ``which`` (0 dx, 1 dy, 2 std_x, 3 std_y) at the particles of a block of plates (B, P, 2).

        Returns views into the workspace, which also holds the positions (``x``, ``y``) and whether each is on
        the plate (``on``), all of length ``B * P``.
        """
        n_particles = plates.shape[1]
        flat = plates.reshape(-1, 2)
        n = flat.shape[0]
        ws = self._views.get(n)
        if ws is None:
            full = self._workspace(n)
            ws = {name: arr[:2 * n] if name == "u" else arr[:n] for name, arr in full.items()}
            if len(self._views) > 8:
                self._views.clear()
            self._views[n] = ws
        x, y, t, s, i, j = ws["x"], ws["y"], ws["t"], ws["s"], ws["i"], ws["j"]
        x[...] = flat[:, 0]
        y[...] = flat[:, 1]
        if self._all_on_plate(x, y):  # the usual case: 4 reductions instead of 7 passes
            ws["on"].fill(True)
            ws["all_on"] = True
        else:
            self._on_plate(x, y, ws["on"], ws["tmp"])
            ws["all_on"] = False
        if self._x0 == 0.0 and self._y0 == 0.0:  # the usual grid, from the plate's corner
            np.multiply(x, self._inv_hxf, out=t)
            np.multiply(y, self._inv_hyf, out=s)
        else:
            np.subtract(x, self._x0f, out=t)
            np.subtract(y, self._y0f, out=s)
            t *= self._inv_hxf
            s *= self._inv_hyf
        # Clamp into the grid (NaN stays NaN: its cell index is arbitrary, clipped into the table by the gathers
        # below, whose mode "wrap" would loop for ever on it; its fields come out NaN or meaningless, and it is
        # off the plate).
        np.maximum(t, self._zero, out=t)
        np.minimum(t, self._max_fx, out=t)
        np.maximum(s, self._zero, out=s)
        np.minimum(s, self._max_fy, out=s)
        a, b, c, d = ws["a"], ws["b"], ws["c"], ws["d"]
        np.floor(t, out=a)
        np.floor(s, out=b)
        t -= a
        s -= b
        if self._float_cells:  # the table row in float arithmetic (exact: fewer than 2**24 rows)
            b *= self._nx - 1
            b += a
            c.reshape(-1, n_particles)[...] = (k * self._cells).astype(self.dtype)[:, None]
            b += c
            np.copyto(j, b, casting="unsafe")
        else:
            np.copyto(i, a, casting="unsafe")
            np.copyto(j, b, casting="unsafe")
            j *= self._nx - 1
            j += i
            base = ws["base"].reshape(-1, n_particles)
            base[...] = (k.astype(np.intp) * self._cells)[:, None]
            j += ws["base"]
        out = []
        for w in which:
            coef = self._coef[4 * w: 4 * w + 4]
            coef[0].take(j, out=a, mode="clip")
            coef[1].take(j, out=b, mode="clip")
            coef[2].take(j, out=c, mode="clip")
            coef[3].take(j, out=d, mode="clip")
            c *= s
            d *= s
            b += d
            b *= t
            res = ws[f"f{w}"]
            np.add(a, c, out=res)
            res += b
            out.append(res)
        return out, ws

    def _all_on_plate(self, x: np.ndarray, y: np.ndarray) -> bool:
        """True when every ``(x, y)`` lies on the plate (False for any NaN, and for no positions)."""
        if x.size == 0:
            return False
        return bool(x.min() >= self._zero and x.max() <= self._width and y.min() >= self._zero
                    and y.max() <= self._height)

    def _on_plate(self, x: np.ndarray, y: np.ndarray, out: np.ndarray | None = None,
                  tmp: np.ndarray | None = None) -> np.ndarray:
        """True where ``(x, y)`` lies on the plate ``[0, W] x [0, H]`` (False for NaN)."""
        out = np.greater_equal(x, self._zero, out=out)
        tmp = np.less_equal(x, self._width, out=tmp)
        out &= tmp
        np.greater_equal(y, self._zero, out=tmp)
        out &= tmp
        np.less_equal(y, self._height, out=tmp)
        out &= tmp
        return out

    # ------------------------------------------------------------------ public
    def mean_displacement(self, xy_mm: Any, notes: Any) -> np.ndarray:
        """Mean displacement ``(dx_mm, dy_mm)`` of one play, array (..., P, 2) in mm (bilinear, as the model).

        Parameters
        ----------
        xy_mm : array (..., P, 2)
            Positions in mm.
        notes : int array of the batch shape ``xy_mm.shape[:-2]`` (or broadcastable to it)
            The note played on each plate.

        Returns
        -------
        array (..., P, 2) of ``dtype``
            NaN for positions off the plate.
        """
        return self._pair(xy_mm, notes, (0, 1))

    def noise_std(self, xy_mm: Any, notes: Any) -> np.ndarray:
        """Per-axis noise std ``(std_x_mm, std_y_mm)``, array (..., P, 2) in mm; see :meth:`mean_displacement`."""
        return self._pair(xy_mm, notes, (2, 3))

    def _pair(self, xy_mm: Any, notes: Any, which: tuple[int, int]) -> np.ndarray:
        plates, k, shape, blocks = self._blocks(xy_mm, notes)
        out = np.empty(plates.shape, dtype=self.dtype)
        for blk in blocks:
            (fx, fy), ws = self._evaluate(plates[blk], k[blk], which)
            o = out[blk].reshape(-1, 2)
            o[:, 0] = fx
            o[:, 1] = fy
            o[~ws["on"]] = np.nan
        return out.reshape(shape)

    def expected_positions(self, xy_mm: Any, notes: Any) -> tuple[np.ndarray, np.ndarray]:
        """Mean positions after one play and whether they are off the plate: ``(xy (..., P, 2), off (..., P))``.

        Same arguments as :meth:`step`, without noise.
        """
        return self._run(xy_mm, notes, noise=False)

    def step(self, xy_mm: Any, notes: Any,
             rngs: Sequence[np.random.Generator] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Positions after one play of ``notes`` (one note per plate).

        Parameters
        ----------
        xy_mm : array (..., P, 2)
            Particle positions in mm: any batch of independent plates with ``P`` particles each.
        notes : int array of the batch shape ``xy_mm.shape[:-2]`` (or broadcastable to it, e.g. an int)
            0-based index of the note played on each plate.
        rngs : sequence of numpy Generators, optional
            One per plate of the batch (in C order of the batch shape): each plate draws its noise from its own
            generator, so the positions are those of separate calls, one plate each with ``rng`` set to its
            generator, bit for bit (the batched evaluation of several episodes at once,
            :class:`~chladni_models.simulation.env.PlateVectorEnv`). Default: every plate draws from ``rng``.

        Returns
        -------
        new_xy_mm : array (..., P, 2) of ``dtype``
            Positions after the play, mm. A particle that was already off the plate gets a meaningless
            (edge-extrapolated) position; keep it out of further steps.
        off_plate : bool array (..., P)
            True for a particle off the plate ``[0, W] x [0, H]`` after the play (or before it), or whose
            position is NaN (a cell the model has no data for).
        """
        return self._run(xy_mm, notes, noise=self.noise != "none", rngs=rngs)

    def _run(self, xy_mm: Any, notes: Any, noise: bool,
             rngs: Sequence[np.random.Generator] | None = None) -> tuple[np.ndarray, np.ndarray]:
        xy = np.asarray(xy_mm)
        if (xy.ndim >= 2 and 0 < xy.size <= 2 * _SMALL_PARTICLES and self._float_cells
                and (not noise or self.noise == "gaussian")):
            return self._run_small(xy, notes, noise, rngs)
        plates, k, shape, blocks = self._blocks(xy_mm, notes)
        if rngs is not None and len(rngs) != plates.shape[0]:
            raise ValueError(f"rngs: {len(rngs)} generators for {plates.shape[0]} plates")
        new = np.empty(plates.shape, dtype=self.dtype)
        off = np.empty(plates.shape[:2], dtype=bool)
        which = ((0, 1, 2) if self._isotropic else (0, 1, 2, 3)) if noise else (0, 1)
        for blk in blocks:
            fields, ws = self._evaluate(plates[blk], k[blk], which)
            dx, dy = fields[0], fields[1]
            if noise:
                self._add_noise(dx, dy, fields[2], None if self._isotropic else fields[3], k[blk],
                                plates.shape[1], ws, None if rngs is None else rngs[blk])
            x, y = ws["x"], ws["y"]
            x += dx
            y += dy
            if ws["all_on"] and self._all_on_plate(x, y):
                off[blk] = False
            else:
                on_after = self._on_plate(x, y, tmp=ws["tmp"])
                on_after &= ws["on"]
                np.logical_not(on_after, out=off[blk].reshape(-1))
            o = new[blk].reshape(-1, 2)
            o[:, 0] = x
            o[:, 1] = y
        return new.reshape(shape), off.reshape(shape[:-1])

    def _run_small(self, xy_mm: np.ndarray, notes: Any, noise: bool,
                   rngs: Sequence[np.random.Generator] | None) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`_run` for a few particles (one play of an environment): the same operations on the same
        numbers, bit for bit (element-wise arithmetic does not depend on how many elements share a call), in a
        third of the numpy calls, since for a few particles numpy's per-call overhead is the whole cost.
        Gaussian noise or none, and the table row in float arithmetic (see :meth:`_evaluate`)."""
        plates_xy, k, _ = self._prepare(xy_mm, notes)
        shape = plates_xy.shape
        plates = plates_xy.reshape(-1, shape[-2], 2)
        k = k.reshape(-1)
        n_plates, n_particles = plates.shape[:2]
        if rngs is not None and len(rngs) != n_plates:
            raise ValueError(f"rngs: {len(rngs)} generators for {n_plates} plates")
        n = n_plates * n_particles
        xy = plates.reshape(n, 2).astype(self.dtype)                        # (n, 2): x, y
        on = ((xy >= self._zero) & (xy <= self._size_f)).all(axis=1)       # False for NaN
        if self._x0 == 0.0 and self._y0 == 0.0:
            u = xy * self._inv_f
        else:
            u = xy - self._origin_f
            u *= self._inv_f
        np.maximum(u, self._zero, out=u)
        np.minimum(u, self._max_f, out=u)
        cell = np.floor(u)
        u -= cell                                                            # (t, s): within the cell
        row = cell[:, 1] * (self._nx - 1)
        row += cell[:, 0]
        row += np.repeat((k * self._cells).astype(self.dtype), n_particles)
        j = row.astype(np.intp)
        # Every coefficient of every particle in one gather from the flat table (a take along its second axis
        # would copy the table).
        g = self._coef_flat.take(j + self._coef_rows, mode="clip").reshape(4, 4, n)   # (field, coefficient, n)
        t, s_ = u[:, 0], u[:, 1]
        fields = g[:, 0] + g[:, 2] * s_                                      # a + c s
        fields += (g[:, 1] + g[:, 3] * s_) * t                                # + (b + d s) t
        move = fields[:2].T.copy()                                           # (n, 2): dx, dy
        if noise:
            if rngs is None:
                draw = self.rng.random(2 * n, dtype=_F32)
            else:
                parts = [rng.random(2 * n_particles, dtype=_F32) for rng in rngs]
                draw = np.concatenate([q[:n_particles] for q in parts] + [q[n_particles:] for q in parts])
            radius = np.subtract(_F32(1), draw[:n])                          # (0, 1]
            np.log(radius, out=radius)
            radius *= _F32(-2.0)
            np.sqrt(radius, out=radius)
            angle = draw[n:] * _F32(2.0 * np.pi)
            z = np.cos(angle)
            w = np.sin(angle)
            z *= radius
            w *= radius
            std = fields[2:4].T.copy() if not self._isotropic else np.repeat(fields[2][:, None], 2, axis=1)
            std[:, 0] *= z
            std[:, 1] *= w
            move += std
        new = xy + move
        on_after = ((new >= self._zero) & (new <= self._size_f)).all(axis=1)
        off = ~(on_after & on)
        return new.reshape(shape), off.reshape(shape[:-1])

    def _add_noise(self, dx: np.ndarray, dy: np.ndarray, sx: np.ndarray, sy: np.ndarray | None, k: np.ndarray,
                   n_particles: int, ws: dict[str, np.ndarray],
                   rngs: Sequence[np.random.Generator] | None = None) -> None:
        """Add the noise to the mean displacement in place; ``sy`` None means ``std_y = std_x`` (isotropic);
        ``rngs``: one generator per plate of the block (see :meth:`step`)."""
        n = dx.size
        if sy is None:
            sy = ws["f3"]
            sy[...] = sx
        if self.noise == "gaussian":
            u = ws["u"][:2 * n]
            if rngs is None:
                self.rng.random(2 * n, dtype=_F32, out=u)
            else:
                # A plate alone draws 2 P uniforms, its radii then its angles: placed where the batch's are.
                for b, rng in enumerate(rngs):
                    draw = rng.random(2 * n_particles, dtype=_F32)
                    u[b * n_particles:(b + 1) * n_particles] = draw[:n_particles]
                    u[n + b * n_particles:n + (b + 1) * n_particles] = draw[n_particles:]
            radius, angle = u[:n], u[n:]
            np.subtract(_F32(1), radius, out=radius)  # (0, 1]
            np.log(radius, out=radius)
            radius *= _F32(-2.0)
            np.sqrt(radius, out=radius)
            angle *= _F32(2.0 * np.pi)
            z = ws["z"]
            np.cos(angle, out=z)
            np.sin(angle, out=angle)
            z *= radius
            angle *= radius
            sx *= z
            sy *= angle
        else:
            assert self._residuals is not None
            r = self._residuals.shape[1]
            pick = (self.rng.integers(0, r, n) if rngs is None
                    else np.concatenate([rng.integers(0, r, n_particles) for rng in rngs]))
            pick += np.repeat(k.astype(np.int64) * r, n_particles)
            pool = self._residuals.reshape(-1, 2)
            sx *= pool[:, 0].take(pick)
            sy *= pool[:, 1].take(pick)
        dx += sx
        dy += sy

    def __repr__(self) -> str:
        return f"Simulator({self.model!r}, noise={self.noise!r})"
