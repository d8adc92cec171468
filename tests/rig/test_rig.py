"""The rig's configuration (``rig.json``) and its signal backends, tested exactly without hardware.

The waveform is checked by its spectrum and envelope; the sounddevice and nidaqmx backends through fake modules put
in ``sys.modules``, which record every call, so the test says exactly what would reach the driver.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import re
import sys
import types
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from chladni_models.core.errors import InputError
from chladni_models.core.notes import chromatic_notes
from chladni_models.rig import (
    MIN_SAMPLES_PER_CYCLE,
    NidaqmxOutput,
    NullOutput,
    SignalOutput,
    SoundDeviceOutput,
    open_signal_output,
    read_rig_config,
    tone,
)

CORNERS = {"top_left": [36.2, 30.1], "top_right": [478.0, 27.9], "bottom_right": [481.3, 483.0],
           "bottom_left": [33.0, 479.5]}


def valid_rig(**changes: Any) -> dict[str, Any]:
    """A valid rig.json document (the one of docs/rig.md); ``changes`` maps dotted keys to new values (None: drop)."""
    doc: dict[str, Any] = {
        "format_version": 1,
        "description": "test rig",
        "camera": {"backend": "opencv", "device": 0, "fps": 42.0, "exposure_ms": 5.0},
        "plate_size_mm": [50.0, 50.0],
        "corners_px": CORNERS,
        "particle_diameter_mm": 0.6,
        "particle_polarity": "bright",
        "signal": {"backend": "sounddevice", "device": None, "channel": 1, "sample_rate_hz": 96000,
                   "amplitude": 0.5, "duration_ms": 500, "ramp_ms": 10},
        "settle_ms": 200,
        "notes": None,
        "safety": {"max_amplitude": 0.8, "max_plays_per_episode": 300, "stop_on_particle_off_plate": True,
                   "max_lost_frames": 10},
    }
    for dotted, value in changes.items():
        *parents, last = dotted.split(".")
        target = doc
        for key in parents:
            target = target[key]
        if value is None:
            target.pop(last, None)
        else:
            target[last] = value
    return doc


def write_rig(folder: Path, doc: dict[str, Any]) -> Path:
    path = folder / "rig.json"
    path.write_text(json.dumps(doc))
    return path


# ---------------------------------------------------------------------------------------------- configuration
def test_valid_rig_reads_every_key(tmp_path):
    config = read_rig_config(write_rig(tmp_path, valid_rig()))
    assert config.camera.backend == "opencv" and config.camera.device == 0 and config.camera.fps == 42.0
    assert config.camera.exposure_ms == 5.0
    assert config.plate_size_mm == (50.0, 50.0)
    np.testing.assert_array_equal(config.corners_px, [CORNERS[k] for k in ("top_left", "top_right", "bottom_right",
                                                                            "bottom_left")])
    assert config.particle_diameter_mm == 0.6 and config.particle_polarity == "bright"
    assert config.signal.backend == "sounddevice" and config.signal.channel == 1
    assert config.signal.sample_rate_hz == 96000.0 and config.signal.ramp_ms == 10.0
    assert config.settle_ms == 200.0
    assert config.safety.max_amplitude == 0.8 and config.safety.max_plays_per_episode == 300
    assert config.safety.stop_on_particle_off_plate is True and config.safety.max_lost_frames == 10
    # The default note table, as recording.json reads it, with the one amplitude and duration filled in.
    expected = chromatic_notes(amplitude=0.5, duration_ms=500.0)
    assert list(config.notes["name"]) == list(expected["name"])
    np.testing.assert_allclose(config.notes["frequency_hz"], expected["frequency_hz"])
    assert (config.notes["amplitude"] == 0.5).all() and (config.notes["duration_ms"] == 500.0).all()


def test_per_note_amplitudes_from_the_note_table(tmp_path):
    notes = [{"name": "A6", "frequency_hz": 1760.0, "amplitude": 0.3, "duration_ms": 400},
             {"name": "E7", "frequency_hz": 2637.02, "amplitude": 0.6}]
    doc = valid_rig(**{"notes": notes, "signal.amplitude": None, "signal.duration_ms": None,
                       "signal.sample_rate_hz": 48000})
    config = read_rig_config(write_rig(tmp_path, doc))
    np.testing.assert_array_equal(config.notes["amplitude"], [0.3, 0.6])
    np.testing.assert_array_equal(config.notes["duration_ms"], [400.0, 500.0])  # recording.json's 500 ms default


def test_amplitude_list_one_per_note(tmp_path):
    notes = [{"name": "A6", "frequency_hz": 1760.0}, {"name": "E7", "frequency_hz": 2637.02}]
    config = read_rig_config(write_rig(tmp_path, valid_rig(**{"notes": notes, "signal.amplitude": [0.2, 0.7]})))
    np.testing.assert_array_equal(config.notes["amplitude"], [0.2, 0.7])


def test_virtual_camera_needs_an_existing_plate_model_and_no_corners(tmp_path):
    (tmp_path / "plate.parquet").write_bytes(b"not read yet")
    doc = valid_rig(**{"camera": {"backend": "virtual", "plate_model": "plate.parquet", "fps": 42}, "corners_px": None,
                       "signal.backend": "null"})
    config = read_rig_config(write_rig(tmp_path, doc))
    assert config.camera.plate_model == tmp_path / "plate.parquet"
    assert config.corners_px is None and config.camera.fps == 42.0
    doc["camera"]["plate_model"] = "missing.parquet"
    with pytest.raises(InputError, match=r"key 'camera.plate_model' names no file"):
        read_rig_config(write_rig(tmp_path, doc))


BAD_CASES = [
    ({"signal.sample_rate_hz": "x"}, r"key 'signal.sample_rate_hz' must be a positive number, got 'x'"),
    ({"signal.sample_rate_hz": 48000}, r"key 'signal.sample_rate_hz' must be at least 2.5 x the highest note "
                                       r"\(D#10, 19912.13 Hz\) = 49780 Hz, got 48000"),
    ({"signal.sampel_rate_hz": 96000}, r"unknown key 'signal.sampel_rate_hz' \(did you mean "
                                       r"'signal.sample_rate_hz'\?\)"),
    ({"setle_ms": 10}, r"unknown key 'setle_ms' \(did you mean 'settle_ms'\?\)"),
    ({"signal.amplitude": 0.9}, r"key 'signal.amplitude' gives note 'C6' amplitude 0.9, above "
                                r"'safety.max_amplitude' 0.8"),
    ({"signal.amplitude": None}, r"key 'signal.amplitude' is required: note 'C6' has no amplitude"),
    ({"signal.amplitude": [0.5, 0.5]}, r"key 'signal.amplitude' lists 2 amplitudes for 52 notes"),
    ({"signal.amplitude": [0.5, True]}, r"key 'signal.amplitude\[1\]' must be a positive number, got True"),
    ({"signal.ramp_ms": 250}, r"key 'signal.ramp_ms' must be shorter than half the shortest play \(500 ms\), "
                              r"got 250"),
    ({"signal.ramp_ms": -1}, r"key 'signal.ramp_ms' must be a non-negative number, got -1"),
    ({"signal.backend": "alsa"}, r"key 'signal.backend' must be one of null, sounddevice, nidaqmx, got 'alsa'"),
    ({"signal.channel": 0}, r"key 'signal.channel' must be a 1-based output channel number"),
    ({"signal.backend": "nidaqmx", "signal.channel": None}, r"key 'signal.channel' must be a physical channel"),
    ({"safety.max_amplitude": 2.0}, r"key 'safety.max_amplitude' must be at most 1 for the sounddevice backend"),
    ({"safety.max_amplitude": None}, r"key 'safety.max_amplitude' is required"),
    ({"safety.max_plays_per_episode": 2.5}, r"key 'safety.max_plays_per_episode' must be a positive whole number"),
    ({"safety.stop_on_particle_off_plate": "yes"}, r"key 'safety.stop_on_particle_off_plate' must be true or "
                                                   r"false"),
    ({"camera.fps": 0}, r"key 'camera.fps' must be a positive number, got 0"),
    ({"camera.backend": "webcam"}, r"key 'camera.backend' must be one of opencv, replay, virtual, got 'webcam'"),
    ({"camera.plate_model": "p.parquet"}, r"unknown key 'camera.plate_model' \(known: backend, device, fps, "
                                          r"exposure_ms\)"),
    ({"camera.device": -1}, r"key 'camera.device' must be a camera index"),
    ({"corners_px": None}, r"key 'corners_px' is required"),
    ({"corners_px": [[0, 0], [1, 0], [0, 1], [1, 1]]}, r"key 'corners_px' is wrong: plate corners do not form a "
                                                       r"convex quadrilateral"),
    ({"plate_size_mm": -5}, r"'plate_size_mm' must be W or \[W, H\] positive mm"),
    ({"particle_polarity": "grey"}, r"key 'particle_polarity' must be one of bright, dark, got 'grey'"),
    ({"particle_diameter_mm": "big"}, r"key 'particle_diameter_mm' must be a positive number, got 'big'"),
    ({"format_version": 2}, r"key 'format_version' must be 1"),
    ({"notes": [{"name": "A6"}]}, r"'notes' must be a list of \{name, frequency_hz, \.\.\.\} objects"),
    ({"notes": [{"name": "A6", "frequency_hz": 1760.0, "amplitude": 0.3}]},
     r"key 'signal.amplitude' and the note table's 'amplitude' are both given"),
]


@pytest.mark.parametrize(("changes", "message"), BAD_CASES, ids=[next(iter(c)) + ":" + str(next(iter(c.values())))
                                                               for c, _ in BAD_CASES])
def test_bad_rig_gives_one_line_naming_file_and_key(tmp_path, changes, message):
    path = write_rig(tmp_path, valid_rig(**changes))
    with pytest.raises(InputError) as info:
        read_rig_config(path)
    text = str(info.value)
    assert "\n" not in text
    assert text.startswith(f"{path}: ")
    assert info.value.path == str(path)
    assert re.search(message, text), text


def test_bad_files(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        read_rig_config(tmp_path / "absent.json")
    bad = tmp_path / "rig.json"
    bad.write_text("{not json")
    with pytest.raises(InputError, match="not valid JSON"):
        read_rig_config(bad)
    bad.write_text("[1, 2]")
    with pytest.raises(InputError, match="must hold a JSON object"):
        read_rig_config(bad)


def test_docs_example_is_valid(tmp_path):
    """The example in docs/rig.md is a valid rig.json (and says what this suite's valid example says)."""
    text = (Path(__file__).resolve().parents[2] / "docs" / "rig.md").read_text()
    block = text.split("```json\n", 1)[1].split("```", 1)[0]
    assert json.loads(block) == valid_rig()
    read_rig_config(write_rig(tmp_path, json.loads(block)))


# ---------------------------------------------------------------------------------------------- the waveform
def peak_frequency_hz(wave: np.ndarray, sample_rate_hz: float) -> float:
    """The frequency of the spectrum's peak, refined by a parabola through the log magnitudes of its three bins."""
    spectrum = np.abs(np.fft.rfft(wave.astype(np.float64) * np.hanning(wave.size)))
    k = int(np.argmax(spectrum))
    a, b, c = np.log(spectrum[k - 1:k + 2])
    offset = 0.5 * (a - c) / (a - 2 * b + c)
    return (k + offset) * sample_rate_hz / wave.size


RATES = [(f, fs) for f in (1000.0, 7300.0, 19900.0) for fs in (48000.0, 96000.0, 192000.0)
         if fs >= MIN_SAMPLES_PER_CYCLE * f]


def test_the_nyquist_rule_leaves_out_only_19_9_khz_at_48_khz():
    assert (19900.0, 48000.0) not in RATES and len(RATES) == 8


@pytest.mark.parametrize(("frequency_hz", "sample_rate_hz"), RATES)
def test_tone_frequency_amplitude_length_and_offset(frequency_hz, sample_rate_hz):
    amplitude, duration_ms, ramp_ms = 0.37, 500.0, 10.0
    wave = tone(frequency_hz, amplitude, duration_ms, sample_rate_hz, ramp_ms)
    assert wave.dtype == np.float32
    assert wave.size == round(duration_ms * sample_rate_hz / 1000)
    assert abs(peak_frequency_hz(wave, sample_rate_hz) - frequency_hz) < 1e-3 * frequency_hz
    # The amplitude is the sine's: a least-squares fit at the note's frequency over the full-amplitude middle.
    n_ramp = round(ramp_ms * sample_rate_hz / 1000)
    t = np.arange(wave.size)[n_ramp:-n_ramp] / sample_rate_hz
    basis = np.stack([np.sin(2 * np.pi * frequency_hz * t), np.cos(2 * np.pi * frequency_hz * t)], axis=1)
    coef = np.linalg.lstsq(basis, wave[n_ramp:-n_ramp].astype(np.float64), rcond=None)[0]
    assert np.hypot(*coef) == pytest.approx(amplitude, rel=1e-6)
    # No sample goes beyond it (the safety limit holds sample by sample).
    assert np.max(np.abs(wave)) <= amplitude * (1 + 1e-6)
    assert abs(float(np.mean(wave.astype(np.float64)))) < 1e-4 * amplitude


def test_tone_peak_equals_amplitude_where_samples_hit_the_crest():
    # 48 samples per cycle put a sample on every crest.
    wave = tone(1000.0, 0.8, 500.0, 48000.0, 10.0)
    assert float(np.max(wave)) == pytest.approx(0.8, rel=1e-6)
    assert float(np.min(wave)) == pytest.approx(-0.8, rel=1e-6)


def test_tone_ramp_shape():
    fs, ramp_ms, amplitude = 96000.0, 10.0, 0.5
    wave = tone(1000.0, amplitude, 500.0, fs, ramp_ms).astype(np.float64)
    n_ramp = round(ramp_ms * fs / 1000)
    assert wave[0] == 0.0 and abs(wave[-1]) < 1e-9
    # Dividing out the sine leaves the envelope: a raised cosine over n_ramp samples, then 1, mirrored at the end.
    carrier = np.sin(2 * np.pi * 1000.0 * np.arange(wave.size) / fs)
    usable = np.abs(carrier) > 0.5
    envelope = np.full(wave.size, np.nan)
    envelope[usable] = wave[usable] / (amplitude * carrier[usable])
    k = np.arange(n_ramp)
    expected_ramp = 0.5 - 0.5 * np.cos(np.pi * k / n_ramp)
    np.testing.assert_allclose(envelope[:n_ramp][usable[:n_ramp]], expected_ramp[usable[:n_ramp]], atol=1e-6)
    np.testing.assert_allclose(envelope[n_ramp:-n_ramp][usable[n_ramp:-n_ramp]], 1.0, atol=1e-6)
    np.testing.assert_allclose(envelope[-n_ramp:][usable[-n_ramp:]], expected_ramp[::-1][usable[-n_ramp:]], atol=1e-6)
    assert np.all(np.diff(expected_ramp) > 0)


def test_tone_without_ramp_and_exact_length_rounding():
    wave = tone(1000.0, 1.0, 10.0001, 44100.0, 0.0)
    assert wave.size == round(10.0001 * 44100 / 1000) == 441
    assert float(np.max(np.abs(wave[:45]))) > 0.99  # full amplitude within the first cycle: no ramp


@pytest.mark.parametrize(("args", "message"), [
    ((20000.0, 1.0, 500.0, 48000.0, 10.0), "below 2.5 x the frequency"),
    ((1000.0, 1.0, 500.0, 48000.0, 250.0), "shorter than half the play"),
    ((1000.0, -1.0, 500.0, 48000.0, 10.0), "must not be negative"),
    ((1000.0, 1.0, 0.0, 48000.0, 0.0), "must be positive"),
    ((float("nan"), 1.0, 500.0, 48000.0, 0.0), "frequency_hz must be finite"),
])
def test_tone_refuses_bad_parameters(args, message):
    with pytest.raises(ValueError, match=message):
        tone(*args)


# ---------------------------------------------------------------------------------------------- the backends
def small_config(tmp_path: Path, **changes: Any):
    notes = [{"name": "A6", "frequency_hz": 1760.0}, {"name": "E7", "frequency_hz": 2637.02}]
    doc = valid_rig(**{"notes": notes, "signal.amplitude": [0.2, 0.7], "signal.sample_rate_hz": 48000,
                       "signal.duration_ms": 100, "signal.ramp_ms": 5, **changes})
    return read_rig_config(write_rig(tmp_path, doc))


class FakeSoundDevice(types.ModuleType):
    """Stands in for ``sounddevice``: records each call with its arguments."""

    def __init__(self) -> None:
        super().__init__("sounddevice")
        self.calls: list[tuple[str, tuple, dict]] = []

    def play(self, *args: Any, **kwargs: Any) -> None:
        self.calls.append(("play", args, kwargs))

    def stop(self, *args: Any, **kwargs: Any) -> None:
        self.calls.append(("stop", args, kwargs))


def test_sounddevice_backend_plays_the_tone_blocking(tmp_path, monkeypatch):
    fake = FakeSoundDevice()
    monkeypatch.setitem(sys.modules, "sounddevice", fake)
    config = small_config(tmp_path, **{"signal.device": "Scarlett 2i2", "signal.channel": 2})
    with open_signal_output(config.signal, config.notes) as out:
        assert isinstance(out, SoundDeviceOutput) and isinstance(out, SignalOutput)
        out.play(1)
        out.play(np.int64(0))
    assert [c[0] for c in fake.calls] == ["play", "play", "stop"]
    for (_, args, kwargs), (f, a) in zip(fake.calls[:2], [(2637.02, 0.7), (1760.0, 0.2)], strict=True):
        (wave,) = args
        np.testing.assert_array_equal(wave, tone(f, a, 100.0, 48000.0, 5.0))
        assert wave.dtype == np.float32
        assert kwargs == {"samplerate": 48000.0, "mapping": [2], "device": "Scarlett 2i2", "blocking": True}
    assert [p.note for p in out.played] == [1, 0]
    with pytest.raises(RuntimeError, match="closed"):
        out.play(0)


def make_fake_nidaqmx() -> tuple[types.ModuleType, list[tuple]]:
    """A fake ``nidaqmx`` package: ``Task`` (a context manager with ``ao_channels``, ``timing``, ``write``,
    ``wait_until_done``, ``close``) and ``constants.AcquisitionType.FINITE``; every call is appended to the list."""
    calls: list[tuple] = []

    class AcquisitionType:
        FINITE = "FINITE"
        CONTINUOUS = "CONTINUOUS"

    class Channels:
        def add_ao_voltage_chan(self, *args: Any, **kwargs: Any) -> None:
            calls.append(("add_ao_voltage_chan", args, kwargs))

    class Timing:
        def cfg_samp_clk_timing(self, *args: Any, **kwargs: Any) -> None:
            calls.append(("cfg_samp_clk_timing", args, kwargs))

    class Task:
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            calls.append(("Task", args, kwargs))
            self.ao_channels = Channels()
            self.timing = Timing()

        def write(self, *args: Any, **kwargs: Any) -> None:
            calls.append(("write", args, kwargs))

        def wait_until_done(self, *args: Any, **kwargs: Any) -> None:
            calls.append(("wait_until_done", args, kwargs))

        def close(self) -> None:
            calls.append(("close", (), {}))

        def __enter__(self) -> Task:
            return self

        def __exit__(self, *exc: Any) -> None:
            self.close()

    package = types.ModuleType("nidaqmx")
    constants = types.ModuleType("nidaqmx.constants")
    constants.AcquisitionType = AcquisitionType  # type: ignore[attr-defined]
    package.constants = constants  # type: ignore[attr-defined]
    package.Task = Task  # type: ignore[attr-defined]
    return package, calls


def test_nidaqmx_backend_makes_one_finite_task_per_play(tmp_path, monkeypatch):
    package, calls = make_fake_nidaqmx()
    monkeypatch.setitem(sys.modules, "nidaqmx", package)
    monkeypatch.setitem(sys.modules, "nidaqmx.constants", package.constants)
    config = small_config(tmp_path, **{"signal.backend": "nidaqmx", "signal.channel": "Dev1/ao0",
                                       "safety.max_amplitude": 2.5})
    with open_signal_output(config.signal, config.notes, max_amplitude=config.safety.max_amplitude) as out:
        assert isinstance(out, NidaqmxOutput)
        out.play(1)
    names = [c[0] for c in calls]
    assert names == ["Task", "add_ao_voltage_chan", "cfg_samp_clk_timing", "write", "wait_until_done", "close"]
    assert calls[1][1:] == (("Dev1/ao0",), {"min_val": -2.5, "max_val": 2.5})
    assert calls[2][1:] == ((48000.0,), {"sample_mode": "FINITE", "samps_per_chan": 4800})
    (wave,), kwargs = calls[3][1:]
    assert kwargs == {"auto_start": True}
    assert wave.dtype == np.float64
    np.testing.assert_array_equal(wave, tone(2637.02, 0.7, 100.0, 48000.0, 5.0).astype(np.float64))
    assert calls[4][1:] == ((), {"timeout": pytest.approx(0.1 + 5.0)})


def test_null_backend_logs_and_records(tmp_path, caplog):
    config = small_config(tmp_path, **{"signal.backend": "null"})
    with caplog.at_level(logging.INFO, logger="chladni_models.rig.signal"), \
            open_signal_output(config.signal, config.notes) as out:
        assert isinstance(out, NullOutput)
        out.play(0)
    (play,) = out.played
    assert (play.note, play.name, play.frequency_hz, play.amplitude, play.duration_ms, play.n_samples) == \
        (0, "A6", 1760.0, 0.2, 100.0, 4800)
    assert "note 0 (A6) 1760.00 Hz" in caplog.text
    with pytest.raises(ValueError, match="note index must be an integer 0-1"):
        NullOutput(config.signal, config.notes).play(2)


@pytest.mark.parametrize(("backend", "module", "extra"), [("sounddevice", "sounddevice", "audio"),
                                                          ("nidaqmx", "nidaqmx", "daq")])
def test_missing_driver_says_which_extra_installs_it(tmp_path, monkeypatch, backend, module, extra):
    # None in sys.modules makes the import fail, as when the package is not installed.
    monkeypatch.setitem(sys.modules, module, None)
    config = small_config(tmp_path, **{"signal.backend": backend,
                                       "signal.channel": "Dev1/ao0" if backend == "nidaqmx" else 1})
    with pytest.raises(InputError) as info:
        open_signal_output(config.signal, config.notes)
    assert str(info.value) == (f"the {module} backend needs the '{module}' package: "
                               f"pip install chladni-models[{extra}]")


def test_drivers_are_not_imported_by_the_package():
    import subprocess

    code = ("import sys, chladni_models.rig; "
            "print(any(m in sys.modules for m in ('sounddevice', 'nidaqmx')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


def test_open_signal_output_refuses_unknown_backends_and_unset_amplitudes(tmp_path):
    config = small_config(tmp_path, **{"signal.backend": "null"})
    with pytest.raises(ValueError, match="unknown signal backend 'alsa'"):
        open_signal_output(dataclasses.replace(config.signal, backend="alsa"), config.notes)
    notes = config.notes.assign(amplitude=[0.2, float("nan")])
    with pytest.raises(ValueError, match="note 1 has no frequency, amplitude or duration"):
        open_signal_output(config.signal, notes)


def test_nidaqmx_range_defaults_to_the_loudest_note(tmp_path, monkeypatch):
    package, calls = make_fake_nidaqmx()
    monkeypatch.setitem(sys.modules, "nidaqmx", package)
    monkeypatch.setitem(sys.modules, "nidaqmx.constants", package.constants)
    config = small_config(tmp_path, **{"signal.backend": "nidaqmx", "signal.channel": "Dev1/ao1"})
    with open_signal_output(config.signal, config.notes) as out:
        out.play(0)
    assert calls[1][1:] == (("Dev1/ao1",), {"min_val": -0.7, "max_val": 0.7})
