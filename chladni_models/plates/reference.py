"""A physically grounded synthetic plate: the known truth that lets the pipeline be checked without a lab.

Physics
-------
The plate is a free square plate of side ``L`` driven at a point near its centre. Its out-of-plane
response at wavenumber ``k`` is the modal superposition of Tuan et al., J. Acoust. Soc. Am. 137 (2015) 2113,

.. math:: \\psi(x, y) = \\sum_n \\frac{\\phi_n(x, y)\\, \\phi_n(x_0, y_0)}{k^2 - k_n^2 + 2 i \\gamma k},
          \\qquad \\phi_n = 2 \\cos(n_1 \\pi x) \\cos(n_2 \\pi y),

in coordinates normalised by ``L``. ``k`` follows from the frequency through the flexural dispersion relation
``k ~ sqrt(f)`` (``kL/pi`` about 1.2 at 1 kHz and 5.3 at 20 kHz for a 0.5 mm silicon plate 50 mm wide).
With the drive exactly at the centre only modes with even ``n1, n2`` are excited and the response is
symmetric, so a particle on a symmetry line could never cross it; a real drive sits a few per cent off
centre, which excites the odd modes too.

Bouncing particles drift down the gradient of the vibration energy ``W = |psi|^2`` towards the nodal lines.
The drift saturates where the gradient is steep (a particle hops a bounded distance per play) and needs
vibration to happen at all (its mobility grows with ``W``). Its scatter grows with the vibration amplitude
and with the drift itself.

Seeded imperfections make each seed a different plate: drive offset, anisotropy of the bending stiffness,
per-mode detuning (thickness and clamping irregularities), damping, the dispersion constant and the
per-note drive gain a lab tunes by hand.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass

import numpy as np

from chladni_models.core.fileio import provenance
from chladni_models.core.notes import chromatic_notes
from chladni_models.plates.model import MAX_GRID, PlateModel

__all__ = ["ReferencePlateParameters", "draw_parameters", "reference_plate"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class ReferencePlateParameters:
    """Physical parameters of one reference plate (normalised plate units unless a unit is named)."""

    drive_x: float
    """Drive point x, fraction of the width (0.5 is the centre)."""
    drive_y: float
    """Drive point y, fraction of the height."""
    anisotropy: float
    """Relative stiffness difference between x and y: ``k_n^2 ~ n1^2 (1 + a) + n2^2 (1 - a)``."""
    dispersion: float
    """``kL/pi`` at 1 kHz; ``k`` scales with ``sqrt(f)``."""
    damping: float
    """Modal damping ``gamma`` in units of ``pi / L``."""
    mode_detuning: tuple[float, ...]
    """Relative detuning of each mode's ``k_n^2`` (one value per mode, row-major over ``(n1, n2)``)."""
    note_gain: tuple[float, ...]
    """Per-note drive gain (the lab tunes each note's amplitude so particles move)."""
    n_modes: int = 14
    """Modes per axis: ``n1, n2`` in ``0 .. n_modes - 1``."""
    max_drift_mm: float = 1.2
    """Drift of a particle at an antinode-flank with saturated gradient and unit gain, mm per play."""
    gradient_scale: float = 2.0
    """Gradient of normalised ``W`` (per plate length) at which the drift saturates."""
    mobility_floor: float = 0.03
    """Share of the mobility that needs little vibration (``W ** 0.25``) rather than ``W ** 0.8``."""
    noise_floor_mm: float = 0.006
    """Scatter (RMS 2-D length) of a particle on a weakly vibrating spot at unit gain, mm."""
    noise_vibration_mm: float = 0.05
    """Extra scatter at the strongest vibration at unit gain, mm."""
    noise_drift_ratio: float = 0.13
    """Extra scatter per mm of mean drift."""


def draw_parameters(seed: int, n_notes: int = 52, n_modes: int = 14) -> ReferencePlateParameters:
    """Draw the seeded imperfections of one plate."""
    rng = np.random.default_rng(seed)
    offset = rng.uniform(0.03, 0.07, 2) * rng.choice([-1.0, 1.0], 2)
    return ReferencePlateParameters(
        drive_x=float(0.5 + offset[0]),
        drive_y=float(0.5 + offset[1]),
        anisotropy=float(rng.uniform(-0.04, 0.04)),
        dispersion=float(1.2 * rng.uniform(0.95, 1.05)),
        damping=float(rng.uniform(0.01, 0.025)),
        mode_detuning=tuple(float(v) for v in rng.normal(0.0, 0.03, n_modes * n_modes)),
        note_gain=tuple(float(v) for v in np.exp(rng.normal(0.0, 0.35, n_notes))),
        n_modes=n_modes,
    )


def _fields(params: ReferencePlateParameters, frequency_hz: np.ndarray, u: np.ndarray, v: np.ndarray,
            duration_scale: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean drift (dx, dy) and scatter (RMS 2-D length), each (n_notes, *u.shape), in mm."""
    m = params.n_modes
    n1, n2 = (a.ravel() for a in np.meshgrid(np.arange(m), np.arange(m), indexing="ij"))
    kn2 = np.pi**2 * (n1**2 * (1 + params.anisotropy) + n2**2 * (1 - params.anisotropy))
    kn2 = kn2 * (1.0 + np.asarray(params.mode_detuning))
    cu, cv = np.cos(np.pi * n1 * u[..., None]), np.cos(np.pi * n2 * v[..., None])
    su, sv = np.sin(np.pi * n1 * u[..., None]), np.sin(np.pi * n2 * v[..., None])
    phi = 2 * cu * cv
    dphi_u = -2 * np.pi * n1 * su * cv
    dphi_v = -2 * np.pi * n2 * cu * sv
    phi0 = 2 * np.cos(np.pi * n1 * params.drive_x) * np.cos(np.pi * n2 * params.drive_y)
    gains = np.asarray(params.note_gain)[:, None]
    dscale = np.asarray(duration_scale)[:, None]
    k = np.pi * params.dispersion * np.sqrt(np.asarray(frequency_hz) / 1000.0)  # (n_notes,)
    h = phi0[:, None] / (k[None] ** 2 - kn2[:, None] + 2j * params.damping * np.pi * k[None])  # (modes, notes)
    pts = u.size

    def response(basis: np.ndarray) -> np.ndarray:
        # Real basis times complex modal weights, as two real products (much faster than a complex matmul).
        b = basis.reshape(pts, -1)
        return (b @ h.real + 1j * (b @ h.imag)).T  # (notes, pts)

    psi, psi_u, psi_v = response(phi), response(dphi_u), response(dphi_v)
    # Normalise per note: the lab sets each note's drive so that particles move, whatever its response.
    energy = np.abs(psi) ** 2
    scale = energy.max(axis=1, keepdims=True)
    w = energy / scale
    wu = 2 * np.real(np.conj(psi) * psi_u) / scale
    wv = 2 * np.real(np.conj(psi) * psi_v) / scale
    grad = np.hypot(wu, wv) + 1e-12
    mobility = (1 - params.mobility_floor) * w**0.8 + params.mobility_floor * w**0.25
    drift = params.max_drift_mm * gains * dscale * np.tanh(grad / params.gradient_scale) * mobility
    shape = (len(frequency_hz), *u.shape)
    dx = (-drift * wu / grad).reshape(shape)
    dy = (-drift * wv / grad).reshape(shape)
    scatter = (gains * np.sqrt(dscale) * (params.noise_floor_mm + params.noise_vibration_mm * mobility)
               + params.noise_drift_ratio * drift).reshape(shape)
    return dx, dy, scatter


def reference_plate(seed: int = 0, grid: int = 51, plate_size_mm: float = 50.0, n_notes: int = 52,
                    duration_ms: float = 500.0) -> PlateModel:
    """A ground-truth plate model from the physics above.

    Parameters
    ----------
    seed : int
        Selects the plate's imperfections; the same seed gives the same plate.
    grid : int
        Nodes per axis of the model grid (the fields are evaluated exactly at the nodes).
    plate_size_mm : float
        Side of the square plate, mm.
    n_notes : int
        Number of chromatic notes from C6.
    duration_ms : float
        Play duration; drift scales linearly with it and scatter with its square root (reference: 500 ms).

    Returns
    -------
    PlateModel
        Fields on a ``grid x grid`` lattice covering the plate, ``n_samples = -1`` (exact, no samples),
        per-axis noise ``std = scatter / sqrt(2)``, standard errors 0.
    """
    if not 2 <= grid <= MAX_GRID:
        raise ValueError(f"grid must be 2-{MAX_GRID} nodes per axis, got {grid}")
    params = draw_parameters(seed, n_notes)
    notes = chromatic_notes(n_notes, duration_ms=duration_ms)
    gain = np.asarray(params.note_gain)
    # Report the drive amplitude a lab would log: the gain relative to the loudest note.
    notes["amplitude"] = gain / gain.max()
    g = np.linspace(0.0, 1.0, grid)
    u, v = np.meshgrid(g, g)
    dscale = np.full(n_notes, duration_ms / 500.0)
    dx, dy, scatter = _fields(params, notes["frequency_hz"].to_numpy(), u, v, dscale)
    # Fields are in mm for a 50 mm plate; a different plate size scales lengths.
    length = plate_size_mm / 50.0
    std = scatter / np.sqrt(2.0) * length
    coords = g * plate_size_mm
    prov = provenance("chladni synth-plate", {"seed": seed, "grid": grid, "plate_size_mm": plate_size_mm,
                                              "n_notes": n_notes, "duration_ms": duration_ms,
                                              "physics": {k: v for k, v in asdict(params).items()
                                                          if k not in ("mode_detuning", "note_gain")}})
    logger.info("reference plate seed %d: drive (%.3f, %.3f), anisotropy %.3f", seed, params.drive_x,
                params.drive_y, params.anisotropy)
    zeros = np.zeros_like(dx)
    return PlateModel(coords, coords, dx * length, dy * length, std, std, se_dx_mm=zeros, se_dy_mm=zeros,
                      notes=notes, plate_size_mm=(plate_size_mm, plate_size_mm), provenance=prov)
