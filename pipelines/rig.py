"""Check a rig before using it: grab frames, find the particles and the plate outline, play a test tone.

`chladni rig check RIG.json` opens the camera and the signal output of rig.json (docs/rig.md), grabs --frames
frames and reports the camera's frame rate, finds the balls on the plate in the last frame and draws them with
the plate's outline into --out (a PNG: check that the outline sits on the plate's edges and every ball is
circled), measures the live tracker's latency (frame to particle positions, the part of the loop's latency the
camera side adds), and plays one test tone (--note). A virtual rig (camera backend "virtual") puts balls at
--particles on its virtual plate first; the shipped docs/examples/virtual-rig.json runs without any hardware.
"""

from __future__ import annotations

import argparse
import logging

from ._common import check_minimums, positions, show_progress

logger = logging.getLogger(__name__)

#: Balls the virtual operator puts on a virtual plate for the check, mm: the paper's start and two more.
_VIRTUAL_BALLS = [(10.0, 10.0), (25.0, 25.0), (40.0, 10.0)]
#: Frames a check grabs at most: it keeps them all, to measure the frame rate and to track the balls over them
#: (4 MB a 1024 x 1024 frame).
MAX_CHECK_FRAMES = 1000


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("action", choices=("check",), help="check: frames, detections, plate outline, test tone")
    parser.add_argument("rig", metavar="RIG.json", help="the rig's configuration (docs/rig.md)")
    parser.add_argument("--out", default="rig-check.png", metavar="CHECK.png",
                        help="the frame with the plate outline and the detected balls (default: rig-check.png)")
    parser.add_argument("--frames", type=int, default=30, help=f"frames to grab, 2-{MAX_CHECK_FRAMES} (default: 30)")
    parser.add_argument("--note", default=None, metavar="NAME",
                        help="the test tone's note, a name such as A7 or an index (default: the middle note)")
    parser.add_argument("--no-tone", action="store_true", help="play no test tone")
    parser.add_argument("--particles", type=positions, default=None, metavar="X,Y[;X,Y...]",
                        help="virtual rig only: where to put balls on the virtual plate, mm (default: "
                             + "; ".join(f"{x:g},{y:g}" for x, y in _VIRTUAL_BALLS) + ")")
    parser.add_argument("--json", action="store_true", help="print the report as JSON")


def _draw(frame, corners_px, balls_px, radius_px: float):
    """The frame in colour with the plate's outline (green) and a numbered circle (red) around every ball."""
    import cv2
    import numpy as np

    image = cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
    cv2.polylines(image, [np.round(corners_px * 16).astype(np.int32)], True, (0, 200, 0), 2, cv2.LINE_AA, shift=4)
    for k, (x, y) in enumerate(balls_px):
        centre = (round(float(x) * 16), round(float(y) * 16))
        cv2.circle(image, centre, round(radius_px * 16), (0, 0, 255), 1, cv2.LINE_AA, shift=4)
        cv2.putText(image, str(k), (int(x + radius_px + 2), int(y - radius_px - 2)), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    (0, 0, 255), 1, cv2.LINE_AA)
    return image


def run(args: argparse.Namespace) -> int:
    import time
    from pathlib import Path

    import cv2
    import numpy as np

    from chladni_models.core.errors import InputError
    from chladni_models.core.fileio import atomic_path, check_output_file
    from chladni_models.core.notes import resolve_notes
    from chladni_models.core.progress import progress_bar
    from chladni_models.recordings.homography import mm_to_px
    from chladni_models.rig import VirtualRig, open_rig, read_rig_config

    from ._common import print_json

    check_minimums(("--frames", args.frames, 2))
    if args.frames > MAX_CHECK_FRAMES:
        raise InputError(None, f"--frames must be at most {MAX_CHECK_FRAMES} (the check keeps every frame), got "
                               f"{args.frames}")
    out = check_output_file(args.out)
    if out.suffix.lower() != ".png":
        raise InputError(out, "the check image is a PNG: give a file name ending in .png")
    config = read_rig_config(args.rig)
    if args.particles is not None and config.camera.backend != "virtual":
        raise InputError(None, "--particles places balls on a virtual plate; this rig's camera is "
                               f"{config.camera.backend!r}")
    note = None
    if not args.no_tone:
        try:
            note = len(config.notes) // 2 if args.note is None else int(resolve_notes([args.note], config.notes)[0])
        except InputError as exc:  # the option is wrong, not rig.json
            raise InputError(None, f"--note: {exc.problem} (the notes of {config.path})") from None
    cv2.setNumThreads(1)  # the latency of one core, as the loop's
    with open_rig(config) as rig:
        if isinstance(rig, VirtualRig):
            balls = np.asarray(args.particles if args.particles is not None else _VIRTUAL_BALLS, float)
            off = ~np.all((balls >= 0) & (balls <= rig.plate_size_mm), axis=1)
            if off.any():
                raise InputError(None, f"--particles: ({balls[off][0][0]:g}, {balls[off][0][1]:g}) is off the "
                                       f"{rig.plate_size_mm[0]:g}x{rig.plate_size_mm[1]:g} mm plate")
            rig.plate.place(balls)
        frames, times = [], []
        for _ in progress_bar(range(args.frames), desc="rig check: frames", unit="frame", leave=False,
                              disable=None if show_progress(args) else True):
            frame = rig.grab()
            frames.append(frame)
            times.append(rig.frame_time_s)
        fps = (len(times) - 1) / (times[-1] - times[0]) if times[-1] > times[0] else float("inf")
        tracker = rig.tracker
        tracker.calibrate(frames[:3])
        found = tracker.detect(frames[-1], None)
        if len(found):
            tracker.tune(frames[-1], found, config.particle_diameter_mm)
        detect_ms = []
        for frame in frames:
            t0 = time.perf_counter()
            found = tracker.detect(frame, None)
            detect_ms.append((time.perf_counter() - t0) * 1000.0)
        track_ms = []
        if len(found):
            tracker.start(frames[-1], found[:10])
            for frame in frames:
                t0 = time.perf_counter()
                tracker.update(frame)
                track_ms.append((time.perf_counter() - t0) * 1000.0)
        tone_s = None
        if note is not None:
            t0 = time.perf_counter()
            rig.signal.play(note)
            tone_s = time.perf_counter() - t0
        radius_px = config.particle_diameter_mm / 2 * tracker.px_per_mm + 4
        image = _draw(frames[-1], rig.corners_px, mm_to_px(tracker.h_px_to_mm, found) if len(found) else [], radius_px)
        ok, png = cv2.imencode(".png", image)
        if not ok:
            raise InputError(out, "cannot encode the PNG")
        with atomic_path(out) as tmp:
            tmp.write_bytes(png.tobytes())
    height, width = frames[-1].shape

    def pct(values: list[float], q: float) -> float | None:
        return float(np.percentile(values, q)) if values else None

    report = {"rig": str(Path(args.rig)), "camera": config.camera.backend, "signal": config.signal.backend,
              "frames": len(frames), "frame_px": [int(width), int(height)], "fps": float(fps),
              "configured_fps": config.camera.fps, "particles_found": len(found),
              "particles_mm": np.round(found, 3).tolist(), "px_per_mm": tracker.px_per_mm,
              "detect_ms_median": pct(detect_ms, 50), "detect_ms_p99": pct(detect_ms, 99),
              "track_ms_median": pct(track_ms, 50), "track_ms_p99": pct(track_ms, 99),
              "tone": None if note is None else str(config.notes["name"].iloc[note]),
              "tone_s": tone_s, "image": str(out)}
    if args.json:
        print_json(report)
        return 0
    print(f"{args.rig}: {config.camera.backend} camera, {width}x{height} px, {fps:.1f} frames/s over "
          f"{len(frames)} frames (configured: {config.camera.fps or 'the recording'}), {tracker.px_per_mm:.2f} px/mm")
    where = "; ".join(f"({x:.2f}, {y:.2f})" for x, y in found[:10]) + (" ..." if len(found) > 10 else "")
    print(f"particles on the plate: {len(found)}{': ' + where + ' mm' if len(found) else ''}")
    tracking = (f"; live tracking of {min(len(found), 10)} particle(s): median {report['track_ms_median']:.2f} ms, "
                f"p99 {report['track_ms_p99']:.2f} ms" if track_ms else "")
    print(f"detection on the whole plate: median {report['detect_ms_median']:.2f} ms, p99 "
          f"{report['detect_ms_p99']:.2f} ms{tracking}")
    if note is not None:
        print(f"test tone {report['tone']} ({config.notes['frequency_hz'].iloc[note]:.2f} Hz) on the "
              f"{config.signal.backend} output: {tone_s:.3f} s")
    print(f"wrote {out} (plate outline green, detected balls red)")
    return 0
