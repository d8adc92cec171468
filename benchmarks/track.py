"""Tracking benchmark: chladni's detection + linking against trackpy's batch + link on the same frames.

A synthetic 1024 x 1024 recording with 40 balls (truth plate seed 0, one play per note; the clean look of
filled discs unless ``--look realistic``, which ``benchmarks/track_real.py`` measures in full) is written to a
temporary folder; its frames are decoded once into memory, then both trackers run on the same frames in
this process. Printed for each: frames per second of detection + linking, RMS localisation error, recall
and false-positive rate against the truth (at rest and during plays). Then ``chladni track`` runs end to
end on the video on one core (decoding included) and ``chladni samples`` on its tracks, giving the share
of per-play displacements within 0.01 mm of the truth.

Run: ``.venv/bin/python benchmarks/track.py [--frames N] [--size PX] [--particles N] [--look clean|realistic]``
"""

from __future__ import annotations

import argparse
import importlib.util
import logging
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.spatial import cKDTree


def score(found: pd.DataFrame, truth: pd.DataFrame, match_px: float) -> dict[str, float]:
    """Recall, false-positive rate and RMS error (2-D and per axis, px) of detections against the truth."""
    errors = {"rest": [], "moving": []}
    n_true = n_found = n_matched = 0
    found_by_frame = dict(tuple(found.groupby("frame")))
    for frame, t in truth.groupby("frame"):
        txy = t[["x_px", "y_px"]].to_numpy()
        n_true += len(txy)
        f = found_by_frame.get(frame)
        if f is None or f.empty:
            continue
        fxy = f[["x_px", "y_px"]].to_numpy()
        n_found += len(fxy)
        d, i = cKDTree(fxy).query(txy)
        ok = d < match_px
        # One detection may serve one true ball only.
        _, first = np.unique(i[ok], return_index=True)
        keep = np.flatnonzero(ok)[first]
        n_matched += len(keep)
        errors["moving" if bool(t["moving"].iloc[0]) else "rest"].append(fxy[i[keep]] - txy[keep])
    out = {"recall": n_matched / max(n_true, 1), "false_positive_rate": (n_found - n_matched) / max(n_found, 1)}
    for key, parts in errors.items():
        e = np.vstack(parts) if parts else np.zeros((0, 2))
        out[f"rms_{key}_px"] = float(np.sqrt((e**2).sum(1).mean())) if len(e) else float("nan")
        out[f"rms_axis_{key}_px"] = float(np.sqrt((e**2).mean())) if len(e) else float("nan")
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300, help="frames both trackers process (default: 300)")
    parser.add_argument("--size", type=int, default=1024, help="frame side, px (default: 1024)")
    parser.add_argument("--particles", type=int, default=40, help="balls on the plate (default: 40)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--look", choices=("clean", "realistic"), default="clean",
                        help="the synthetic camera's look (default: clean, the figures of docs/benchmarks.md's "
                             "clean-look table; the realistic look is benchmarks/track_real.py's)")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)

    import cv2
    import trackpy

    from chladni_models.fitting.samples import displacement_errors, samples_from_recording
    from chladni_models.plates.reference import reference_plate
    from chladni_models.recordings.folder import open_recording
    from chladni_models.recordings.synthetic import TRUTH_FILE, SynthRecordingParameters, synth_recording
    from chladni_models.tracking import calibrate, detection_parameters, link_video, track
    from chladni_models.tracking.detect import make_detector
    from chladni_models.tracking.detection import _plate_mask

    trackpy.quiet()
    cv2.setNumThreads(1)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "bench"
        t0 = time.perf_counter()
        synth_recording(reference_plate(args.seed), folder,
                        SynthRecordingParameters(n_particles=args.particles, plays_per_note=1, size_px=args.size,
                                                 seed=args.seed, look=args.look), progress=False)
        print(f"synthetic recording {args.size}x{args.size}, {args.particles} balls: "
              f"{time.perf_counter() - t0:.1f} s to write")
        rec = open_recording(folder)
        truth = pd.read_parquet(folder / TRUTH_FILE)
        n = min(args.frames, rec.frames.n_frames)
        t0 = time.perf_counter()
        images = [img for _, img in rec.frames.iter_frames(0, n)]
        decode_fps = n / (time.perf_counter() - t0)
        truth_n = truth[truth["frame"] < n]
        diameter_px = rec.particle_diameter_mm * rec.px_per_mm
        match_px = diameter_px / 2
        search_px = 0.6 * diameter_px
        print(f"{n} frames in memory (decoding the mp4: {decode_fps:.0f} frames/s); balls {diameter_px:.1f} px "
              f"across; {len(truth_n)} true positions ({int((~truth_n['moving']).sum())} at rest)")

        # --- chladni: calibrated band-pass + vectorised centroid refinement, then trackpy's linker.
        p = detection_parameters(rec)
        mask, roi = _plate_mask(rec, p)
        t0 = time.perf_counter()
        p = calibrate([images[0]], p, mask, roi)
        det = make_detector(p, mask, roi)
        rows = []
        for k, img in enumerate(images):
            x, y, mass, size, _ = det.detect(img)
            rows.append(pd.DataFrame({"frame": k, "x_px": x, "y_px": y, "mass": mass, "size": size}))
        ours = pd.concat(rows, ignore_index=True)
        t1 = time.perf_counter()
        link_video(ours, search_px)
        t2 = time.perf_counter()
        ours_fps = n / (t2 - t0)
        ours_score = score(ours, truth_n, match_px)

        # --- trackpy: locate every frame (numba engine when available), parameters set to find every ball.
        engine = "numba" if importlib.util.find_spec("numba") else "python"
        tp_diameter = int(np.ceil(diameter_px + 2)) | 1
        probe = trackpy.locate(images[0], tp_diameter, minmass=0, engine=engine)
        top = np.sort(probe["mass"].to_numpy())[::-1]
        n_true0 = int((truth_n["frame"] == 0).sum())
        # Tuned with the truth: halfway (geometric) between the dimmest ball and the brightest non-ball.
        minmass = float(np.sqrt(top[n_true0 - 1] * top[n_true0])) if len(top) > n_true0 else 0.0
        t0 = time.perf_counter()
        tp_found = trackpy.batch(images, tp_diameter, minmass=minmass, engine=engine, processes=1)
        t1 = time.perf_counter()
        trackpy.link(tp_found, search_px, memory=3)
        t2 = time.perf_counter()
        tp_fps = n / (t2 - t0)
        tp_link_fps = n / (t2 - t1)
        tp_score = score(tp_found.rename(columns={"x": "x_px", "y": "y_px"}), truth_n, match_px)

        print()
        print(f"{'':34s}{'chladni':>12s}{'trackpy':>12s}")
        print(f"{'detection + linking, frames/s':34s}{ours_fps:12.1f}{tp_fps:12.1f}   ratio {ours_fps / tp_fps:.1f}x")
        for key, label in (("rms_rest_px", "RMS error at rest, px (2-D)"),
                           ("rms_axis_rest_px", "RMS error at rest, px (per axis)"),
                           ("rms_moving_px", "RMS error during plays, px (2-D)"),
                           ("recall", "recall"), ("false_positive_rate", "false-positive rate")):
            fmt = "12.4f" if "rms" in key else "12.5f"
            print(f"{label:34s}{ours_score[key]:{fmt}}{tp_score[key]:{fmt}}")
        print(f"trackpy engine {engine}, diameter {tp_diameter}, minmass {minmass:.0f}; its linking alone "
              f"{tp_link_fps:.0f} frames/s")

        # --- End to end on the video, one core, decoding included; then the per-play displacements.
        t0 = time.perf_counter()
        tracks, _meta = track(rec, jobs=1, progress=False)
        e2e = rec.frames.n_frames / (time.perf_counter() - t0)
        samples, _smeta = samples_from_recording(tracks, rec)
        true_samples, _ = samples_from_recording(truth, rec, average_rest=False)
        err = displacement_errors(samples, true_samples, match_radius_mm=0.1)
        print()
        print(f"chladni track end to end on the mp4, 1 core: {e2e:.0f} frames/s over {rec.frames.n_frames} frames "
              f"(camera: {rec.fps:g} frames/s)")
        print(f"samples: {len(samples)} of {len(true_samples)} true; |displacement error| <= 0.01 mm for "
              f"{100 * np.mean(err <= 0.01):.2f}% (median {np.median(err) * 1000:.2f} um, p99 "
              f"{np.percentile(err, 99) * 1000:.2f} um)")


if __name__ == "__main__":
    main()
