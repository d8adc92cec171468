"""The rig behind :class:`chladni_models.simulation.env.Rig`: a camera, a signal output and the live tracker.

:class:`CameraRig` implements the environment's ``Rig`` seam (``n_notes``, ``plate_size_mm``, ``reset``,
``play``) on a real plate. A play sends the note, waits the settle time, grabs a frame and tracks the controlled
particles in it (grabbing more frames while one is unseen, up to the safety limit ``max_lost_frames``, after
which it is lost: the play reports it off the plate, which ends the episode). ``reset`` cannot place particles
on a real plate: it homes them to the start with a greedy controller on a plate model when one is given, else
asks the operator to place them and waits; it returns where they are.

:class:`VirtualRig` is the same rig with a virtual camera and a virtual plate (:mod:`chladni_models.rig.virtual`):
the plate model of ``camera.plate_model`` (or the reference plate of ``camera.reference_plate``) advanced by the
simulator with its own seeded noise, drawn by the synthetic camera, tracked by the same live tracker. Its
``reset`` is the operator who places the balls exactly where asked.

Every session is a recording (:class:`~chladni_models.rig.session.SessionWriter`): each play's frames, its row of
``plays.csv`` and what the tracker saw. A play is written when the next note has been chosen (so the writing is
not in the loop's latency) and before that note is played, and at :meth:`CameraRig.close`: an error or an
interrupt keeps everything up to the last play; only a hard kill loses the last one.

:func:`open_rig` builds either from a :class:`~chladni_models.rig.config.RigConfig`.
"""

from __future__ import annotations

import logging
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any

import numpy as np

from chladni_models.core.errors import InputError
from chladni_models.core.task import TOLERANCE_MM, reached
from chladni_models.rig.camera import Camera, open_camera
from chladni_models.rig.live import DEFAULT_GATE_MM, LiveTracker, TrackState
from chladni_models.rig.session import SessionWriter
from chladni_models.rig.signal import SignalOutput, open_signal_output

if TYPE_CHECKING:
    from chladni_models.plates.model import PlateModel
    from chladni_models.rig.config import RigConfig

__all__ = ["CameraRig", "VirtualRig", "ask_operator", "open_rig", "rig_plate_model"]

logger = logging.getLogger(__name__)

_SCHEDSTAT = Path("/proc/thread-self/schedstat")


def runqueue_wait_ms() -> float:
    """How long this thread has waited for a CPU so far (runnable, not running), ms; NaN where unknown.

    Linux's ``/proc/thread-self/schedstat`` (its second field, ns). The difference over the loop's window is the
    part of its wall time that belongs to other processes on a busy machine, not to the loop: the loop's own
    time is the wall time less this wait. Reading it costs little beside the loop's latency (``docs/rig.md``,
    "``CameraRig`` and ``VirtualRig``").
    """
    try:
        return int(_SCHEDSTAT.read_bytes().split()[1]) / 1e6
    except (OSError, IndexError, ValueError):
        return float("nan")


def ask_operator(message: str) -> None:
    """Show ``message`` on stderr and wait for the operator to press Enter.

    Raises
    ------
    InputError
        When there is no operator at a terminal (stdin is not a TTY).
    """
    if not sys.stdin or not sys.stdin.isatty():
        raise InputError(None, f"the rig needs an operator ({message}), but stdin is not a terminal; give a plate "
                               f"model to home the particles with")
    sys.stderr.write(f"\n{message}; press Enter when done ")
    sys.stderr.flush()
    sys.stdin.readline()



def _sha256_or_none(path: Any) -> str | None:
    """The sha256 of the file at ``path``, or None for a configuration not read from a file."""
    from chladni_models.core.fileio import sha256_file

    return sha256_file(path) if path is not None and os.path.isfile(path) else None

class CameraRig:
    """A plate seen by a camera and driven by a signal output: a :class:`chladni_models.simulation.env.Rig`.

    Parameters
    ----------
    config : RigConfig
        The rig's configuration (geometry, particles, notes, settle time, safety limits).
    camera : Camera
    signal : SignalOutput
    corners_px : array (4, 2), optional
        The plate's corners in the frames (default: ``config.corners_px``, else the camera's ``corners_px``).
    session : str or path-like, optional
        Record the session into this new folder (see :mod:`chladni_models.rig.session`).
    home_model : PlateModel or path, optional
        Home the particles to each episode's start with a greedy controller on this model; None asks the
        operator.
    operator : callable, optional
        ``operator(message)`` asks the operator and returns when done (default :func:`ask_operator`).
    home_tolerance_mm : float
        Homing stops when every particle is this close to its start, mm.
    realtime : bool
        Wait the settle time after each play (a virtual rig in its fast mode does not).
    gate_mm : float
        Largest move of a particle in one play that the tracker follows, mm.

    Attributes
    ----------
    n_notes : int
    plate_size_mm : (float, float)
    tracker : LiveTracker
    latencies_ms : list of float
        Per play, the time from grabbing the frame the note was chosen on to the call that plays it, ms.
    cpu_latencies_ms : list of float
        The same in this thread's CPU time (``time.thread_time``), ms: the latency on one core of its own, without
        the waits for other processes of a shared machine.
    wait_latencies_ms : list of float
        Of each latency, the time this thread waited for a CPU while other processes ran (:func:`runqueue_wait_ms`;
        NaN off Linux), ms: ``latencies_ms - wait_latencies_ms`` is the loop's own wall time.
    plays, episode : int
        Plays so far, in this episode (``plays_in_episode``) and the episode's index (-1 before the first reset).
    state : TrackState or None
        The tracker's last report.
    frame_time_s : float
        When the current frame was taken (``time.perf_counter`` s).
    """

    def __init__(self, config: RigConfig, camera: Camera, signal: SignalOutput, *,
                 corners_px: np.ndarray | None = None, session: str | os.PathLike[str] | None = None,
                 home_model: Any = None, operator: Callable[[str], None] | None = None,
                 home_tolerance_mm: float = TOLERANCE_MM, realtime: bool = True,
                 gate_mm: float = DEFAULT_GATE_MM) -> None:
        self.config = config
        self.camera = camera
        self.signal = signal
        self.n_notes = len(config.notes)
        self.plate_size_mm = (float(config.plate_size_mm[0]), float(config.plate_size_mm[1]))
        corners = corners_px if corners_px is not None else config.corners_px
        if corners is None:
            corners = getattr(camera, "corners_px", None)
        if corners is None:
            raise InputError(config.path, "key 'corners_px' is required (the plate's four corners in pixels)")
        self.corners_px = np.asarray(corners, float).reshape(4, 2)
        self.tracker = LiveTracker(self.corners_px, self.plate_size_mm, config.particle_diameter_mm,
                                   dark=config.particle_polarity == "dark",
                                   max_lost_frames=config.safety.max_lost_frames, gate_mm=gate_mm)
        self.operator = operator or ask_operator
        self.home_tolerance_mm = float(home_tolerance_mm)
        self.realtime = realtime
        self.home_controller_model = home_model
        self.latencies_ms: list[float] = []
        self.cpu_latencies_ms: list[float] = []
        self.wait_latencies_ms: list[float] = []
        self._cpu_frame = 0.0
        self._wait_frame = 0.0
        self.plays = 0
        self.plays_in_episode = 0
        self.episode = -1
        self.state: TrackState | None = None
        self._frame_id = -1
        self._frame: np.ndarray | None = None
        self.frame_time_s = 0.0
        self._pending: dict[str, Any] | None = None
        self.closed = False
        self.session: SessionWriter | None = None
        if session is not None:
            self.session = SessionWriter(session, corners_px=self.corners_px, plate_size_mm=self.plate_size_mm,
                                         particle_diameter_mm=config.particle_diameter_mm,
                                         particle_polarity=config.particle_polarity, fps=float(camera.fps),
                                         notes=config.notes,
                                         info={"rig": str(config.path), "description": config.description,
                                               "rig_sha256": _sha256_or_none(config.path)})

    # ------------------------------------------------------------------ frames
    def grab(self) -> np.ndarray:
        """A new frame from the camera (kept as the rig's current frame)."""
        frame, taken = self.camera.grab()
        self._cpu_frame = time.thread_time()
        self._wait_frame = runqueue_wait_ms()
        self._frame_id += 1
        self._frame, self.frame_time_s = frame, taken
        return frame

    def _track(self, *, start_mm: np.ndarray | None = None, radius_mm: float | None = None) -> TrackState:
        """Grab frames and track until every particle is seen or one is lost."""
        frame = self.grab()
        if start_mm is not None or self.tracker.xy_mm is None:
            if not self.tracker.calibrated:
                self.tracker.calibrate([frame])
            expected = start_mm if start_mm is not None else self.tracker.xy_mm
            state = self.tracker.start(frame, expected, radius_mm=radius_mm)
        else:
            state = self.tracker.update(frame)
        while not state.seen.all() and not state.lost.any():
            state = self.tracker.update(self.grab())
        self.state = state
        return state

    # ------------------------------------------------------------------ the Rig protocol
    def reset(self, xy_mm: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Bring the particles to ``xy_mm`` (P, 2) as near as this rig can, and return where they are (P, 2) mm."""
        self._check_open()
        self._write_pending()
        target = np.asarray(xy_mm, dtype=float).reshape(-1, 2)
        self.episode += 1
        self.plays_in_episode = 0
        self._place(target, rng)
        # A fresh frame for the first note: the frames of the placing carry one-off work (calibration, homing).
        self._track()
        assert self.state is not None
        return self.state.xy_mm.copy()

    def _place(self, xy_mm: np.ndarray, rng: np.random.Generator) -> None:
        """Home the particles (greedy on the home model) or have the operator place them."""
        if self.tracker.xy_mm is None or len(self.tracker.xy_mm) != len(xy_mm):
            state = self._track(start_mm=xy_mm)
            if not state.seen.all():
                self._ask(xy_mm)
        else:
            state = self._track()
        if self.home_controller_model is None:
            if not reached(self.state.xy_mm, xy_mm, self.home_tolerance_mm):
                self._ask(xy_mm)
            return
        from chladni_models.simulation.controllers import GreedyController

        greedy = GreedyController(self.home_controller_model, xy_mm)
        limit = self.config.safety.max_plays_per_episode
        for _ in range(limit):
            assert self.state is not None
            if reached(self.state.xy_mm, xy_mm, self.home_tolerance_mm) or self.state.lost.any():
                break
            self._play(int(greedy.act(self.state.xy_mm[None])[0]), phase="home")
        assert self.state is not None
        if self.state.lost.any() or not reached(self.state.xy_mm, xy_mm, self.home_tolerance_mm):
            where = ", ".join(f"({x:.1f}, {y:.1f})" for x, y in self.state.xy_mm)
            self._ask(xy_mm, f"homing did not bring the particles to the start (they are at {where} mm)")
        self.plays_in_episode = 0

    def _ask(self, xy_mm: np.ndarray, why: str = "") -> None:
        """Ask the operator to place the particles at ``xy_mm``, then find them there."""
        where = "; ".join(f"particle {p} at ({x:.1f}, {y:.1f}) mm" for p, (x, y) in enumerate(xy_mm))
        self.operator(f"{why + ': ' if why else ''}place {where}")
        state = self._track(start_mm=xy_mm, radius_mm=max(3 * self.home_tolerance_mm, 3.0))
        if not state.seen.all():
            missing = ", ".join(str(p) for p in np.flatnonzero(~state.seen))
            raise InputError(self.config.path, f"reset: particle(s) {missing} not found near the start after the "
                                               f"operator placed them")

    def play(self, note: int) -> tuple[np.ndarray, np.ndarray]:
        """Play ``note``; positions (P, 2) mm after it and off-plate flags (P,) (a lost particle is off)."""
        self._check_open()
        if self.state is None:
            raise RuntimeError("reset the rig before playing")
        if self.plays_in_episode >= self.config.safety.max_plays_per_episode:
            raise InputError(self.config.path, f"safety: {self.plays_in_episode} plays in this episode, the limit "
                                               f"of 'safety.max_plays_per_episode'")
        state = self._play(int(note), phase="control")
        off = state.lost.copy()
        if self.config.safety.stop_on_particle_off_plate:
            off |= state.off_plate
        return state.xy_mm.copy(), off

    def _play(self, note: int, phase: str) -> TrackState:
        # The wait and the CPU time are read before the decision's time, as they were read after the frame's: a
        # wait between the reads (a busy machine) is then wall time only, and wait + CPU <= wall holds.
        wait_ms = runqueue_wait_ms() - self._wait_frame
        cpu_ms = (time.thread_time() - self._cpu_frame) * 1000.0
        decided = time.perf_counter()
        latency_ms = (decided - self.frame_time_s) * 1000.0
        if not 0 <= note < self.n_notes:
            raise ValueError(f"note index must be 0-{self.n_notes - 1}, got {note}")
        if phase == "control":
            self.latencies_ms.append(latency_ms)
            self.cpu_latencies_ms.append(cpu_ms)
            self.wait_latencies_ms.append(wait_ms)
        self._write_pending()
        assert self.state is not None and self._frame is not None
        before = (self._frame_id, self._frame)
        xy_before = self.state.xy_mm.copy()
        self.signal.play(note)
        if self.realtime and self.config.settle_ms > 0:
            time.sleep(self.config.settle_ms / 1000.0)
        state = self._track()
        self.plays += 1
        self.plays_in_episode += 1
        self._pending = {"note": note, "before": before, "after": (self._frame_id, self._frame),
                         "xy_before_mm": xy_before, "xy_after_mm": state.xy_mm.copy(), "seen": state.seen.copy(),
                         "lost": state.lost.copy(), "latency_ms": latency_ms, "episode": self.episode,
                         "phase": phase}
        return state

    def _write_pending(self) -> None:
        if self._pending is not None and self.session is not None:
            pending, self._pending = self._pending, None
            self.session.add_play(**pending)
        self._pending = None

    def _check_open(self) -> None:
        if self.closed:
            raise RuntimeError("the rig is closed")

    # ------------------------------------------------------------------ lifetime
    def close(self) -> None:
        """Write the last play, close the session, the camera and the signal output."""
        if self.closed:
            return
        self.closed = True
        try:
            self._write_pending()
        finally:
            if self.session is not None:
                self.session.close()
            self.camera.close()
            self.signal.close()

    def __enter__(self) -> CameraRig:
        return self

    def __exit__(self, kind: type[BaseException] | None, error: BaseException | None,
                 trace: TracebackType | None) -> None:
        self.close()


class VirtualRig(CameraRig):
    """A :class:`CameraRig` on a virtual plate seen by the synthetic camera (``"backend": "virtual"``).

    Parameters
    ----------
    config : RigConfig
        With a ``virtual`` camera.
    plate_model : PlateModel
        The virtual plate (the truth the balls follow).
    session : path-like, optional
        See :class:`CameraRig`.
    gate_mm : float
        See :class:`CameraRig`.

    Notes
    -----
    Each episode's randomness (the plate's noise and the frames' noise) is drawn from a seed sequence of
    ``camera.seed`` and one number drawn from the ``rng`` given to :meth:`reset` (the environment's): the same
    seeds give the same episodes, and a training run resumed from a checkpoint of the environment's generator
    continues with the same numbers.
    """

    def __init__(self, config: RigConfig, plate_model: PlateModel, *, session: str | os.PathLike[str] | None = None,
                 gate_mm: float = DEFAULT_GATE_MM) -> None:
        from chladni_models.recordings.camera import SyntheticCamera
        from chladni_models.rig.virtual import VirtualCamera, VirtualOutput, VirtualPlate

        cam = config.camera
        if config.signal.backend != "null":
            raise InputError(config.path, "key 'signal.backend' must be null for a virtual camera (its notes are "
                                          f"played on the virtual plate), got {config.signal.backend!r}")
        if plate_model.n_notes != len(config.notes):
            raise InputError(config.path, f"the virtual plate has {plate_model.n_notes} notes, the rig's note table "
                                          f"{len(config.notes)}")
        if not np.allclose(plate_model.plate_size_mm, config.plate_size_mm):
            raise InputError(config.path, f"key 'plate_size_mm' is {list(config.plate_size_mm)}, but the virtual "
                                          f"plate is {list(plate_model.plate_size_mm)} mm")
        if cam.look == "clean" and config.particle_polarity == "dark":
            raise InputError(config.path, "key 'camera.look' clean draws bright balls: 'particle_polarity' must be "
                                          "bright")
        options = {"polarity": config.particle_polarity} if cam.look == "realistic" else {}
        synthetic = SyntheticCamera(plate_size_mm=config.plate_size_mm, frame_px=cam.frame_px,
                                    particle_diameter_mm=config.particle_diameter_mm, look=cam.look,
                                    corners_px=config.corners_px, seed=cam.seed, **options)
        self.plate = VirtualPlate(plate_model, seed=cam.seed, particle_diameter_mm=config.particle_diameter_mm)
        assert cam.fps is not None
        camera = VirtualCamera(self.plate, synthetic, cam.fps, realtime=cam.realtime, seed=cam.seed)
        output = VirtualOutput(config.signal, config.notes, plate=self.plate, realtime=cam.realtime)
        super().__init__(config, camera, output, corners_px=synthetic.corners_px, session=session,
                         realtime=cam.realtime, gate_mm=gate_mm)
        self.virtual_camera = camera

    def _place(self, xy_mm: np.ndarray, rng: np.random.Generator) -> None:
        """The virtual operator: sweep the plate, put the balls exactly at ``xy_mm``, find them in a frame."""
        plate_seq, camera_seq, id_seq = np.random.SeedSequence([self.config.camera.seed,
                                                                int(rng.integers(0, 2**63))]).spawn(3)
        self.plate.reseed(np.random.default_rng(plate_seq))
        self.virtual_camera.reseed(np.random.default_rng(camera_seq))
        # New balls each episode: their looks (and the realistic look's rolling ring) start from the episode's seed,
        # not from what earlier episodes did, so an episode is the same whatever ran before it (a resumed run).
        self.plate.place(xy_mm, first_id=int(np.random.default_rng(id_seq).integers(0, 2**40)) * 64)
        # Calibrated afresh on this episode's first frame, for the same reason: thresholds learnt on an earlier
        # episode's frame can add or drop a second maximum of a ball, which moves its refined centre by a hair.
        self.tracker.forget_calibration()
        self._track(start_mm=xy_mm, radius_mm=self.tracker.gate_mm)


def rig_plate_model(config: RigConfig) -> PlateModel:
    """The virtual plate of a ``virtual`` rig: ``camera.plate_model`` read, or the reference plate of
    ``camera.reference_plate`` built in memory."""
    cam = config.camera
    if cam.plate_model is not None:
        from chladni_models.plates.model import PlateModel

        return PlateModel.read(cam.plate_model)
    from chladni_models.plates.reference import reference_plate

    assert cam.reference_plate is not None
    return reference_plate(int(cam.reference_plate), plate_size_mm=float(config.plate_size_mm[0]))


def open_rig(config: RigConfig, *, session: str | os.PathLike[str] | None = None, home_model: Any = None,
             operator: Callable[[str], None] | None = None, plate_model: PlateModel | None = None,
             gate_mm: float = DEFAULT_GATE_MM) -> CameraRig:
    """The rig of ``config``: a :class:`VirtualRig` for a ``virtual`` camera, else a :class:`CameraRig`.

    Parameters
    ----------
    config : RigConfig
        From :func:`chladni_models.rig.read_rig_config`.
    session : path-like, optional
        Record the session into this new folder (every command that runs a rig gives one).
    home_model : PlateModel or path, optional
        A real rig homes its particles with a greedy controller on this model (else it asks the operator).
    operator : callable, optional
        How a real rig asks its operator (default :func:`ask_operator`).
    plate_model : PlateModel, optional
        A virtual rig's plate instead of the one its configuration names (:func:`rig_plate_model`).
    gate_mm : float
        Largest move of a particle in one play that the tracker follows, mm.

    Raises
    ------
    InputError
        A device that cannot be opened, a driver that is not installed, a virtual plate that does not fit the
        configuration, a session folder that exists.
    """
    if config.camera.backend == "virtual":
        model = plate_model if plate_model is not None else rig_plate_model(config)
        return VirtualRig(config, model, session=session, gate_mm=gate_mm)
    camera = open_camera(config.camera, source=config.path)
    try:
        signal = open_signal_output(config.signal, config.notes, max_amplitude=config.safety.max_amplitude)
    except BaseException:
        camera.close()
        raise
    try:
        return CameraRig(config, camera, signal, session=Path(session) if session is not None else None,
                         home_model=home_model, operator=operator, gate_mm=gate_mm)
    except BaseException:
        camera.close()
        signal.close()
        raise
