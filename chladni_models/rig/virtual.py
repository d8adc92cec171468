"""The virtual rig's parts: a plate advanced by the simulator, the synthetic camera drawing it, and the output
that plays the notes on it.

:class:`VirtualPlate` holds the balls of the virtual plate and moves them with a
:class:`~chladni_models.simulation.simulator.Simulator` of its plate model (mean field plus its own seeded noise) on
every play; a ball whose move ends off the plate falls off and is gone. :class:`VirtualCamera` draws the plate's balls
with :class:`chladni_models.recordings.camera.SyntheticCamera` (texture, light, noise; the balls are still when a
frame is taken after the settle time). :class:`VirtualOutput` is the signal output: a play moves the plate.

The virtual plate's model may differ from the model a controller plans on: that is the sim-to-real gap the
virtual rig lets one measure. In real time (``camera.realtime``) a play takes its duration and a frame waits for
the camera's next frame; otherwise everything runs as fast as it can.
"""

from __future__ import annotations

import logging
import time
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from chladni_models.rig.signal import NullOutput
from chladni_models.simulation.simulator import Simulator

if TYPE_CHECKING:
    from chladni_models.plates.model import PlateModel
    from chladni_models.recordings.camera import SyntheticCamera
    from chladni_models.rig.config import SignalConfig

__all__ = ["VirtualCamera", "VirtualOutput", "VirtualPlate"]

logger = logging.getLogger(__name__)


class VirtualPlate:
    """Balls on a simulated plate.

    Parameters
    ----------
    model : PlateModel
        The plate the balls follow (the "truth").
    seed : int or numpy Generator
        Seed of the plate's noise.
    noise : str
        The simulator's noise model (``"gaussian"``: the model's per-axis std).
    particle_diameter_mm : float
        The balls' diameter: balls closer than that after a play (or where they are placed) are pushed apart to
        contact, as they collide on the real plate (the simulator moves each alone; without it two balls sent to
        the same place overlap, and the camera sees one).

    Attributes
    ----------
    xy_mm : array (n, 2)
        Every ball ever placed, mm (a fallen ball keeps the position where it left).
    on_plate : bool array (n,)
        Which are still on the plate.
    ids : int array (n,)
        The balls' identities for the camera (a ball's looks and roll follow its id).
    """

    def __init__(self, model: PlateModel, seed: int | np.random.Generator = 0, noise: str = "gaussian", *,
                 particle_diameter_mm: float = 0.6) -> None:
        if not particle_diameter_mm > 0:
            raise ValueError(f"particle_diameter_mm must be positive, got {particle_diameter_mm}")
        self.simulator = Simulator(model, seed=seed, noise=noise, dtype=np.float64)
        self.model = model
        self.particle_diameter_mm = float(particle_diameter_mm)
        self.plate_size_mm = model.plate_size_mm
        self.xy_mm = np.empty((0, 2))
        self.on_plate = np.empty(0, bool)
        self.ids = np.empty(0, np.int64)

    def reseed(self, rng: np.random.Generator) -> None:
        """Draw the plate's noise from ``rng`` from now on."""
        self.simulator.rng = rng

    def place(self, xy_mm: np.ndarray, first_id: int = 0) -> None:
        """Sweep the plate and put balls at ``xy_mm`` (n, 2), with ids ``first_id, first_id + 1, ...``."""
        self.xy_mm = np.array(xy_mm, dtype=float).reshape(-1, 2)
        self.on_plate = np.ones(len(self.xy_mm), bool)
        self.ids = int(first_id) + np.arange(len(self.xy_mm), dtype=np.int64)
        self._collide()

    def _collide(self) -> None:
        """Push the balls on the plate that overlap apart to contact."""
        from chladni_models.recordings.clusters import separate_balls

        on = np.flatnonzero(self.on_plate)
        if len(on) > 1:
            # Rounds until no pair overlaps (a chain of balls needs several; it stops as soon as none does).
            self.xy_mm[on] = separate_balls(self.xy_mm[on], self.particle_diameter_mm, iterations=100)

    def play(self, note: int) -> None:
        """Move every ball on the plate by one play of ``note``; balls that leave the plate fall off, and balls
        that overlap are pushed apart."""
        on = np.flatnonzero(self.on_plate)
        if not len(on):
            return
        new, off = self.simulator.step(self.xy_mm[on], int(note))
        self.xy_mm[on] = new
        self.on_plate[on[off]] = False
        self._collide()

    def visible(self) -> tuple[np.ndarray, np.ndarray]:
        """Positions (m, 2) mm and ids (m,) of the balls on the plate."""
        on = self.on_plate
        return self.xy_mm[on], self.ids[on]


class VirtualCamera:
    """The synthetic camera over a :class:`VirtualPlate`.

    Parameters
    ----------
    plate : VirtualPlate
    camera : SyntheticCamera
        Its ``corners_px`` are the plate's corners in the frames.
    fps : float
        Frame rate, frames/s.
    realtime : bool
        A grab waits for the next frame time, as a real camera does.
    seed : int
        Seed of the frames' noise (:meth:`reseed` replaces it).
    """

    def __init__(self, plate: VirtualPlate, camera: SyntheticCamera, fps: float, *, realtime: bool = False,
                 seed: int = 0) -> None:
        self.plate = plate
        self.camera = camera
        self.corners_px = camera.corners_px
        self.fps = float(fps)
        self.realtime = realtime
        self.rng = np.random.default_rng(seed)
        self._next = 0.0
        self.frames = 0

    def reseed(self, rng: np.random.Generator) -> None:
        """Draw the frames' noise from ``rng`` from now on."""
        self.rng = rng

    def grab(self) -> tuple[np.ndarray, float]:
        """A frame of the plate as it is now, and its time (``time.perf_counter`` s)."""
        if self.realtime:
            now = time.perf_counter()
            if self._next > now:
                time.sleep(self._next - now)
            self._next = max(now, self._next) + 1.0 / self.fps
        xy, ids = self.plate.visible()
        frame = self.camera.render(xy, rng=self.rng, ids=ids)
        self.frames += 1
        return frame, time.perf_counter()

    def close(self) -> None:
        """Nothing to release."""


class VirtualOutput(NullOutput):
    """The signal output of the virtual rig: each play moves the :class:`VirtualPlate` (and is logged as
    :class:`~chladni_models.rig.signal.NullOutput` logs it).

    Parameters
    ----------
    config : SignalConfig
    notes : DataFrame
        The note table with each note's amplitude and duration.
    plate : VirtualPlate
    realtime : bool
        A play takes its duration.
    """

    def __init__(self, config: SignalConfig, notes: pd.DataFrame, *, plate: VirtualPlate,
                 realtime: bool = False) -> None:
        super().__init__(config, notes)
        self.plate = plate
        self.realtime = realtime

    def play(self, note_index: int) -> None:
        """Play note ``note_index`` on the virtual plate."""
        t0 = time.perf_counter()
        super().play(note_index)
        self.plate.play(int(note_index))
        if self.realtime:
            wait = self.played[-1].duration_ms / 1000.0 - (time.perf_counter() - t0)
            if wait > 0:
                time.sleep(wait)
