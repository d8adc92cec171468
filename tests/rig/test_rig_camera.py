"""Camera backends and their configuration: OpenCV through a fake ``cv2.VideoCapture``, replay of a recording,
the virtual camera's keys."""

from __future__ import annotations

import sys
import types
from typing import Any, ClassVar

import cv2
import numpy as np
import pytest
from test_rig_support import rig_doc, write_rig

from chladni_models.core.errors import InputError
from chladni_models.rig import (
    Camera,
    OpenCVCamera,
    ReplayCamera,
    SessionWriter,
    open_camera,
    read_rig_config,
)
from chladni_models.rig.config import CameraConfig

CORNERS = [[10.0, 12.0], [300.0, 10.0], [302.0, 298.0], [8.0, 300.0]]


class FakeCapture:
    """Stands in for ``cv2.VideoCapture``: records every call; ``read`` hands out the queued frames."""

    instances: ClassVar[list[FakeCapture]] = []

    def __init__(self, device: Any, *, opened: bool = True, frames: list[np.ndarray] | None = None,
                 fps: float = 0.0) -> None:
        self.device = device
        self.calls: list[tuple] = [("VideoCapture", device)]
        self.opened = opened
        self.frames = list(frames or [])
        self.fps = fps
        FakeCapture.instances.append(self)

    def isOpened(self) -> bool:
        return self.opened

    def set(self, prop: int, value: float) -> bool:
        self.calls.append(("set", prop, value))
        return True

    def get(self, prop: int) -> float:
        return self.fps if prop == cv2.CAP_PROP_FPS else 0.0

    def grab(self) -> bool:
        self.calls.append(("grab",))
        return True

    def read(self) -> tuple[bool, np.ndarray | None]:
        self.calls.append(("read",))
        if not self.frames:
            return False, None
        return True, self.frames.pop(0)

    def release(self) -> None:
        self.calls.append(("release",))


def fake_cv2(monkeypatch, **capture: Any) -> types.ModuleType:
    """A ``cv2`` module whose ``VideoCapture`` is :class:`FakeCapture` (everything else is OpenCV's)."""
    FakeCapture.instances = []
    module = types.ModuleType("cv2")
    module.__dict__.update({k: getattr(cv2, k) for k in dir(cv2) if not k.startswith("__")})
    module.VideoCapture = lambda device: FakeCapture(device, **capture)  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "cv2", module)
    return module


def test_opencv_camera_sets_the_live_camera_up_and_reads_fresh_gray_frames(monkeypatch):
    colour = np.zeros((4, 6, 3), np.uint8)
    colour[..., 2] = 200  # red in BGR
    fake_cv2(monkeypatch, frames=[colour], fps=30.0)
    camera = open_camera(CameraConfig(backend="opencv", device=2, fps=42.0, exposure_ms=5.0))
    assert isinstance(camera, OpenCVCamera) and isinstance(camera, Camera)
    frame, taken = camera.grab()
    capture = FakeCapture.instances[0]
    assert capture.calls == [("VideoCapture", 2), ("set", cv2.CAP_PROP_BUFFERSIZE, 1), ("set", cv2.CAP_PROP_FPS, 42.0),
                             ("set", cv2.CAP_PROP_AUTO_EXPOSURE, 1), ("set", cv2.CAP_PROP_EXPOSURE, 5.0),
                             ("grab",), ("read",)]
    assert frame.dtype == np.uint8 and frame.shape == (4, 6)
    assert int(frame[0, 0]) == int(cv2.cvtColor(colour, cv2.COLOR_BGR2GRAY)[0, 0]) > 0
    assert camera.fps == 30.0  # what the camera reports
    assert taken > 0
    camera.close()
    assert capture.calls[-1] == ("release",)


def test_opencv_file_or_stream_keeps_its_own_settings(monkeypatch):
    fake_cv2(monkeypatch, frames=[np.full((3, 3), 7, np.uint8)])
    camera = OpenCVCamera("rtsp://lab-camera/stream", 42.0, 5.0)
    frame, _ = camera.grab()
    assert FakeCapture.instances[0].calls == [("VideoCapture", "rtsp://lab-camera/stream"), ("read",)]
    assert camera.fps == 42.0 and int(frame[1, 1]) == 7


def test_opencv_camera_that_cannot_open_or_delivers_nothing(monkeypatch, tmp_path):
    fake_cv2(monkeypatch, opened=False)
    with pytest.raises(InputError, match=r"rig.json: camera 3: OpenCV cannot open it"):
        OpenCVCamera(3, 42.0, source=tmp_path / "rig.json")
    assert FakeCapture.instances[0].calls[-1] == ("release",)
    fake_cv2(monkeypatch, frames=[])
    camera = OpenCVCamera("video.avi", 42.0)
    with pytest.raises(InputError, match=r"camera 'video.avi' delivers no frame"):
        camera.grab()
    assert FakeCapture.instances[0].calls.count(("read",)) == 5


def test_opencv_camera_on_a_real_video_file(tmp_path):
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (32, 24), isColor=False)
    for k in range(3):
        writer.write(np.full((24, 32), 40 * (k + 1), np.uint8))
    writer.release()
    with OpenCVCamera(str(path), 42.0) as camera:
        levels = [int(camera.grab()[0].mean()) for _ in range(3)]
        with pytest.raises(InputError, match="delivers no frame"):
            camera.grab()
    assert levels == pytest.approx([40, 80, 120], abs=3)


def small_session(folder, plays: int = 3):
    """A session of ``plays`` plays whose frame k is filled with grey level 10 k."""
    from chladni_models.core.notes import chromatic_notes

    notes = chromatic_notes()
    notes["amplitude"] = 0.5
    writer = SessionWriter(folder, corners_px=np.array(CORNERS), plate_size_mm=(50.0, 50.0), particle_diameter_mm=0.6,
                           particle_polarity="bright", fps=42.0, notes=notes)
    frame = [np.full((320, 320), 10 * k, np.uint8) for k in range(plays + 1)]
    for k in range(plays):
        writer.add_play(note=k, before=(k, frame[k]), after=(k + 1, frame[k + 1]), xy_before_mm=[[1.0, 2.0]],
                        xy_after_mm=[[1.5, 2.5]], seen=[True], lost=[False], latency_ms=1.0, episode=0,
                        phase="control")
    writer.close()
    return folder


def test_replay_plays_a_recording_back_in_order_and_ends(tmp_path):
    small_session(tmp_path / "session")
    config = read_rig_config(write_rig(tmp_path, rig_doc(camera={"backend": "replay", "recording": "session"})))
    assert config.camera.recording == tmp_path / "session" and config.camera.fps is None
    assert config.corners_px is None
    camera = open_camera(config.camera)
    assert isinstance(camera, ReplayCamera)
    np.testing.assert_array_equal(camera.corners_px, CORNERS)
    assert camera.fps == 42.0
    # The pairs of a session: in, out of each play (the JPEG's grey levels survive within a level).
    levels = [float(camera.grab()[0].mean()) for _ in range(6)]
    np.testing.assert_allclose(levels, [0, 10, 10, 20, 20, 30], atol=1)
    with pytest.raises(InputError, match="end of the recording after 6 frames"):
        camera.grab()


def test_replay_in_real_time_waits_for_the_frame_interval(tmp_path):
    import time

    camera = ReplayCamera(small_session(tmp_path / "session", plays=1), fps=20.0, realtime=True)
    t0 = time.perf_counter()
    camera.grab()
    camera.grab()
    assert time.perf_counter() - t0 >= 0.045


@pytest.mark.parametrize(("camera", "message"), [
    ({"backend": "replay"}, r"key 'camera.recording' must be the path of a recording folder, got None"),
    ({"backend": "replay", "recording": "absent"}, r"key 'camera.recording' names no folder"),
    ({"backend": "virtual", "fps": 42}, r"key 'camera.plate_model' or 'camera.reference_plate' \(a seed\) must be"),
    ({"backend": "virtual", "fps": 42, "reference_plate": 0, "plate_model": "p.parquet"},
     r"key 'camera.plate_model' and 'camera.reference_plate' are both given"),
    ({"backend": "virtual", "fps": 42, "reference_plate": -1}, r"key 'camera.reference_plate' must be a seed"),
    ({"backend": "virtual", "fps": 42, "reference_plate": 0, "frame_px": 32}, r"key 'camera.frame_px' must be "
                                                                              r"64-8192 px .*, got 32"),
    ({"backend": "virtual", "fps": 42, "reference_plate": 0, "look": "shiny"}, r"key 'camera.look' must be one of "
                                                                              r"realistic, clean, got 'shiny'"),
    ({"backend": "virtual", "fps": 42, "reference_plate": 0, "realtime": "yes"}, r"key 'camera.realtime' must be "
                                                                                r"true or false"),
    ({"backend": "virtual", "fps": 42, "reference_plate": 0, "seed": 1.5}, r"key 'camera.seed' must be a whole"),
    ({"backend": "virtual", "fps": 42, "reference_plate": 0, "device": 0}, r"unknown key 'camera.device'"),
    ({"backend": "virtual", "reference_plate": 0}, r"key 'camera.fps' is required"),
])
def test_camera_keys_are_checked(tmp_path, camera, message):
    path = write_rig(tmp_path, rig_doc(camera=camera))
    with pytest.raises(InputError, match=message) as info:
        read_rig_config(path)
    assert str(info.value).startswith(f"{path}: ")


def test_virtual_camera_keys_read(tmp_path):
    config = read_rig_config(write_rig(tmp_path))
    cam = config.camera
    assert (cam.backend, cam.reference_plate, cam.plate_model, cam.frame_px, cam.look, cam.seed, cam.realtime) == \
        ("virtual", 0, None, 384, "realistic", 3, False)
    doc = rig_doc(**{"camera.reference_plate": None, "camera.plate_model": "sub/plate.parquet"})
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "plate.parquet").write_bytes(b"")
    assert read_rig_config(write_rig(tmp_path, doc)).camera.plate_model == tmp_path / "sub" / "plate.parquet"


def test_the_shipped_virtual_rig_is_valid():
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "docs" / "examples" / "virtual-rig.json"
    config = read_rig_config(path)
    assert config.camera.backend == "virtual" and config.camera.reference_plate == 0
    assert config.camera.frame_px == 1024 and config.signal.backend == "null"
