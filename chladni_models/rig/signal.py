"""Signal output: the tone of a note and the backends that play it through the piezo's amplifier.

:func:`tone` is the one waveform every backend plays: a sine at the note's frequency with a raised-cosine ramp in
and out (against clicks, which would shake the particles at frequencies other than the note's). The backends are
small classes behind the :class:`SignalOutput` protocol; their driver libraries are optional and imported only
when a backend is opened:

``null``
    :class:`NullOutput` only logs and records what it would play (for dry runs and tests).
``sounddevice``
    :class:`SoundDeviceOutput`, an audio interface driving the piezo amplifier (``pip install chladni-models[audio]``).
``nidaqmx``
    :class:`NidaqmxOutput`, a National Instruments analog output (an AWG/DAQ feeding a linear amplifier;
    ``pip install chladni-models[daq]``).

Nothing here has run on hardware yet: the waveform and the calls into the driver libraries are tested against fake
modules only (``tests/rig/test_rig.py``, ``docs/rig.md``).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from types import ModuleType, TracebackType
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np
import pandas as pd

from chladni_models.core.errors import InputError

if TYPE_CHECKING:
    from chladni_models.rig.config import SignalConfig

__all__ = [
    "MIN_SAMPLES_PER_CYCLE",
    "SIGNAL_BACKENDS",
    "NidaqmxOutput",
    "NullOutput",
    "PlayRecord",
    "SignalOutput",
    "SoundDeviceOutput",
    "open_signal_output",
    "tone",
]

logger = logging.getLogger(__name__)

#: Samples per cycle of the highest note at the least: Nyquist's 2 plus a margin, because the ramp spreads the
#: tone's spectrum around its frequency and the output's anti-imaging filter rolls off before half the sample rate.
MIN_SAMPLES_PER_CYCLE = 2.5
#: The signal backends by name (``signal.backend`` of ``rig.json``).
SIGNAL_BACKENDS = ("null", "sounddevice", "nidaqmx")
#: Extra seconds granted to a finite DAQ generation beyond its own length before ``wait_until_done`` gives up.
_DAQ_TIMEOUT_MARGIN_S = 5.0


def tone(frequency_hz: float, amplitude: float, duration_ms: float, sample_rate_hz: float,
         ramp_ms: float = 0.0) -> np.ndarray:
    """The samples of one play: a sine with a raised-cosine ramp in and out.

    Parameters
    ----------
    frequency_hz : float
        The note's frequency, Hz; at most ``sample_rate_hz / MIN_SAMPLES_PER_CYCLE``.
    amplitude : float
        The sine's amplitude (its peak) in the backend's output unit (full scale for an audio interface, V for a
        DAQ), >= 0. The samples never exceed it; between samples the reconstructed sine reaches it.
    duration_ms : float
        Length of the play, ms, > 0.
    sample_rate_hz : float
        Output sample rate, Hz.
    ramp_ms : float
        Length of each of the two ramps, ms, from 0 to less than half the play.

    Returns
    -------
    array (n,) float32
        ``n = round(duration_ms * sample_rate_hz / 1000)`` samples; the first is 0 and the envelope reaches
        ``amplitude`` at ``round(ramp_ms * sample_rate_hz / 1000)`` samples.

    Raises
    ------
    ValueError
        For a non-finite or out-of-range parameter, or a frequency too high for the sample rate.
    """
    values = {"frequency_hz": frequency_hz, "amplitude": amplitude, "duration_ms": duration_ms,
              "sample_rate_hz": sample_rate_hz, "ramp_ms": ramp_ms}
    for name, value in values.items():
        if not math.isfinite(value):
            raise ValueError(f"{name} must be finite, got {value!r}")
    if frequency_hz <= 0 or duration_ms <= 0 or sample_rate_hz <= 0:
        raise ValueError("frequency_hz, duration_ms and sample_rate_hz must be positive")
    if amplitude < 0 or ramp_ms < 0:
        raise ValueError("amplitude and ramp_ms must not be negative")
    if sample_rate_hz < MIN_SAMPLES_PER_CYCLE * frequency_hz:
        raise ValueError(f"sample_rate_hz {sample_rate_hz:g} is below {MIN_SAMPLES_PER_CYCLE:g} x the frequency "
                         f"{frequency_hz:g} Hz")
    if ramp_ms >= duration_ms / 2:
        raise ValueError(f"ramp_ms {ramp_ms:g} must be shorter than half the play ({duration_ms:g} ms)")
    n = round(duration_ms * sample_rate_hz / 1000.0)
    # The phase in float64: at 192 kHz a float32 sample index loses whole cycles within seconds.
    wave = amplitude * np.sin(2.0 * np.pi * frequency_hz * (np.arange(n) / sample_rate_hz))
    n_ramp = round(ramp_ms * sample_rate_hz / 1000.0)
    if n_ramp > 0:
        ramp = 0.5 - 0.5 * np.cos(np.pi * np.arange(n_ramp) / n_ramp)
        wave[:n_ramp] *= ramp
        wave[n - n_ramp:] *= ramp[::-1]
    return wave.astype(np.float32)


@dataclass(frozen=True)
class PlayRecord:
    """What one play sent (or, for :class:`NullOutput`, would have sent).

    Attributes
    ----------
    note : int
        0-based note index.
    name : str
        The note's name.
    frequency_hz, amplitude, duration_ms : float
        The tone's parameters (amplitude in the backend's output unit).
    n_samples : int
        Length of the waveform.
    """

    note: int
    name: str
    frequency_hz: float
    amplitude: float
    duration_ms: float
    n_samples: int


@runtime_checkable
class SignalOutput(Protocol):
    """What the rig needs of a signal output: play a note (blocking until it has been played), then close."""

    def play(self, note_index: int) -> None:
        """Play note ``note_index`` of the note table; returns when the tone has been output."""

    def close(self) -> None:
        """Release the device; further plays raise :class:`RuntimeError`."""

    def __enter__(self) -> SignalOutput: ...

    def __exit__(self, kind: type[BaseException] | None, error: BaseException | None,
                 trace: TracebackType | None) -> None: ...


class _ToneOutput:
    """The shared part of the backends: the note table, the tone of a note, the log of plays, close and ``with``.

    Parameters
    ----------
    config : SignalConfig
        Sample rate, ramp, device and channel.
    notes : DataFrame
        The note table (``chladni_models.core.notes.NOTE_COLUMNS``) with the amplitude and duration of every note
        filled in (as :func:`chladni_models.rig.read_rig_config` resolves them).
    """

    def __init__(self, config: SignalConfig, notes: pd.DataFrame) -> None:
        missing = notes[["frequency_hz", "amplitude", "duration_ms"]].isna().any(axis=1)
        if missing.any():
            raise ValueError(f"note {int(np.flatnonzero(missing)[0])} has no frequency, amplitude or duration")
        self.config = config
        self.notes = notes.reset_index(drop=True)
        self.played: list[PlayRecord] = []
        self.closed = False

    def record(self, note_index: int) -> PlayRecord:
        """The parameters of note ``note_index``, appended to :attr:`played`."""
        if self.closed:
            raise RuntimeError(f"{type(self).__name__} is closed")
        if isinstance(note_index, bool) or not isinstance(note_index, int | np.integer) \
                or not 0 <= note_index < len(self.notes):
            raise ValueError(f"note index must be an integer 0-{len(self.notes) - 1}, got {note_index!r}")
        row = self.notes.iloc[int(note_index)]
        duration_ms = float(row["duration_ms"])
        play = PlayRecord(note=int(note_index), name=str(row["name"]), frequency_hz=float(row["frequency_hz"]),
                          amplitude=float(row["amplitude"]), duration_ms=duration_ms,
                          n_samples=round(duration_ms * self.config.sample_rate_hz / 1000.0))
        self.played.append(play)
        return play

    def wave(self, play: PlayRecord) -> np.ndarray:
        """The samples of ``play`` (:func:`tone`)."""
        return tone(play.frequency_hz, play.amplitude, play.duration_ms, self.config.sample_rate_hz,
                    self.config.ramp_ms)

    def close(self) -> None:
        """Mark the output closed (backends release their device first)."""
        self.closed = True

    def __enter__(self) -> _ToneOutput:
        return self

    def __exit__(self, kind: type[BaseException] | None, error: BaseException | None,
                 trace: TracebackType | None) -> None:
        self.close()


class NullOutput(_ToneOutput):
    """A signal output that plays nothing: it logs each play and records it in :attr:`played`."""

    def play(self, note_index: int) -> None:
        """Log and record note ``note_index`` (returns at once)."""
        play = self.record(note_index)
        logger.info("null output: note %d (%s) %.2f Hz, amplitude %g, %g ms, %d samples", play.note, play.name,
                    play.frequency_hz, play.amplitude, play.duration_ms, play.n_samples)


def _import_driver(module: str, extra: str) -> ModuleType:
    """Import an optional driver library, or say which extra installs it."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:
        package = module.split(".")[0]
        raise InputError(None, f"the {package} backend needs the '{package}' package: "
                               f"pip install chladni-models[{extra}]") from None


class SoundDeviceOutput(_ToneOutput):
    """An audio interface through ``sounddevice``: each play is one blocking ``sounddevice.play``.

    ``config.device`` is passed as sounddevice's ``device`` (an index, a name or None for the default output) and
    ``config.channel`` as its 1-based output channel (``mapping=[channel]``); amplitudes are fractions of full scale.

    Raises
    ------
    InputError
        When ``sounddevice`` is not installed.
    """

    def __init__(self, config: SignalConfig, notes: pd.DataFrame) -> None:
        super().__init__(config, notes)
        self.sd = _import_driver("sounddevice", "audio")
        self.channel = 1 if config.channel is None else int(config.channel)

    def play(self, note_index: int) -> None:
        """Play note ``note_index`` and return when it has been output."""
        play = self.record(note_index)
        logger.debug("sounddevice: note %d (%s) %.2f Hz", play.note, play.name, play.frequency_hz)
        self.sd.play(self.wave(play), samplerate=self.config.sample_rate_hz, mapping=[self.channel],
                     device=self.config.device, blocking=True)

    def close(self) -> None:
        """Stop any output still running and mark the backend closed."""
        if not self.closed:
            self.sd.stop()
        super().close()


class NidaqmxOutput(_ToneOutput):
    """A National Instruments analog output through ``nidaqmx``: one finite task per play, closed after it.

    ``config.channel`` is the physical channel (``"Dev1/ao0"``); amplitudes are volts and the channel's range is
    ``+-max_amplitude`` (the safety maximum), so the device refuses anything beyond it.

    Raises
    ------
    InputError
        When ``nidaqmx`` is not installed.
    """

    def __init__(self, config: SignalConfig, notes: pd.DataFrame, *, max_amplitude: float) -> None:
        super().__init__(config, notes)
        if config.channel is None:
            raise ValueError("the nidaqmx backend needs a physical channel such as 'Dev1/ao0'")
        self.max_amplitude = float(max_amplitude)
        self.nidaqmx = _import_driver("nidaqmx", "daq")
        # The constants are a submodule; importing it says so rather than relying on the package's own imports.
        self.acquisition_type = _import_driver("nidaqmx.constants", "daq").AcquisitionType

    def play(self, note_index: int) -> None:
        """Generate note ``note_index`` and return when the generation is done."""
        play = self.record(note_index)
        wave = self.wave(play).astype(np.float64)  # nidaqmx writes float64 voltages
        logger.debug("nidaqmx: note %d (%s) %.2f Hz on %s", play.note, play.name, play.frequency_hz,
                     self.config.channel)
        finite = self.acquisition_type.FINITE
        with self.nidaqmx.Task() as task:
            task.ao_channels.add_ao_voltage_chan(str(self.config.channel), min_val=-self.max_amplitude,
                                                 max_val=self.max_amplitude)
            task.timing.cfg_samp_clk_timing(self.config.sample_rate_hz, sample_mode=finite,
                                            samps_per_chan=wave.size)
            task.write(wave, auto_start=True)
            task.wait_until_done(timeout=wave.size / self.config.sample_rate_hz + _DAQ_TIMEOUT_MARGIN_S)


def open_signal_output(config: SignalConfig, notes: pd.DataFrame, *, max_amplitude: float | None = None
                       ) -> SignalOutput:
    """Open the signal backend named by ``config.backend``.

    Parameters
    ----------
    config : SignalConfig
        The ``signal`` section of ``rig.json``.
    notes : DataFrame
        The note table with every note's amplitude and duration (``RigConfig.notes``).
    max_amplitude : float, optional
        The safety maximum (``RigConfig.safety.max_amplitude``); the nidaqmx backend sets its output range to it.
        Default: the largest amplitude of the note table.

    Raises
    ------
    ValueError
        For an unknown backend.
    InputError
        When the backend's driver library is not installed.
    """
    if config.backend == "null":
        return NullOutput(config, notes)
    if config.backend == "sounddevice":
        return SoundDeviceOutput(config, notes)
    if config.backend == "nidaqmx":
        limit = float(notes["amplitude"].max()) if max_amplitude is None else max_amplitude
        return NidaqmxOutput(config, notes, max_amplitude=limit)
    raise ValueError(f"unknown signal backend {config.backend!r} (known: {', '.join(SIGNAL_BACKENDS)})")
