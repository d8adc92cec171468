"""Tracking benchmark on the realistic look: rings with an uneven, turning brightness, dust, touching balls.

Beside trackpy in the same process. For each scale (10 and 16 px/mm, 0.6 mm balls):

1. a realistic synthetic recording (``look="realistic"``, 5 % of the balls touching a neighbour, the camera's
   default dust) is written to a temporary folder;
2. its first ``--frames`` rest frames are decoded into memory and both detectors run on them ``--repeats``
   times (the fastest pass of each is timed: a pass of 30 frames is short enough for one busy moment of the
   machine to move it by a quarter): frames per second, recall, false detections and RMS error at rest against
   the truth (trackpy's ``locate`` with its minimum mass tuned on the truth, the best it can do, untimed; chladni
   calibrated on four frames of the recording as ``chladni track`` does, timed apart: the detection rate is over
   the frames alone, and the rate with the calibration is given both within these frames and spread over the
   whole recording, as ``track`` pays it once);
3. ``track`` runs end to end (one core, decoding included) and ``samples`` on its tracks: the share of true
   samples recovered, of displacements within 0.01 mm of the truth, the p99 error and the spurious samples;
   then ``chladni track`` as a command (start-up, decoding, linking and writing included) with ``--jobs 1``
   and ``--jobs 2``.

Then the dense clusters (50 balls packed in a 6 mm disc, shadowed by their neighbours): recall and RMS error;
and, when ``../shared/real_footage`` is present, the ball count per frame of the real GIF.

Run: ``.venv/bin/python benchmarks/track_real.py [--frames N] [--particles N] [--notes N]``
"""

from __future__ import annotations

import argparse
import importlib.util
import logging
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.spatial import cKDTree

REAL_GIF = Path(__file__).resolve().parents[2] / "shared" / "real_footage" / "assembly_experiment.gif"


def _score(found: list[np.ndarray], truth: list[np.ndarray], match_px: float) -> dict[str, float]:
    """Recall, false detections per frame and RMS error (px) of per-frame detections against the truth."""
    n_true = n_match = n_found = 0
    errors = []
    for fxy, txy in zip(found, truth, strict=True):
        n_true += len(txy)
        n_found += len(fxy)
        if not len(fxy):
            continue
        d, i = cKDTree(fxy).query(txy)
        ok = d < match_px
        _, first = np.unique(i[ok], return_index=True)
        keep = np.flatnonzero(ok)[first]
        n_match += len(keep)
        errors.append(fxy[i[keep]] - txy[keep])
    e = np.vstack(errors) if errors else np.zeros((0, 2))
    return {"recall": n_match / max(n_true, 1), "false_per_frame": (n_found - n_match) / max(len(found), 1),
            "rms_px": float(np.sqrt((e**2).sum(1).mean())) if len(e) else float("nan")}


def _sample_figures(samples: pd.DataFrame, true_samples: pd.DataFrame, dust_mm: np.ndarray) -> dict[str, float]:
    from chladni_models.fitting.samples import displacement_errors

    err = displacement_errors(samples, true_samples, match_radius_mm=0.05)
    # The errors come in the order of samples.groupby("play"); a spurious sample is "at dust" within 0.1 mm of a speck.
    ordered = pd.concat([g for _, g in samples.groupby("play")]) if len(samples) else samples
    wrong = ordered[~np.isfinite(err)][["x_mm", "y_mm"]].to_numpy()
    at_dust = int((cKDTree(dust_mm).query(wrong)[0] < 0.1).sum()) if len(dust_mm) and len(wrong) else 0
    recovered = 0
    for play, t in true_samples.groupby("play"):
        s = samples[samples["play"] == play]
        if len(s):
            d, _ = cKDTree(s[["x_mm", "y_mm"]].to_numpy()).query(t[["x_mm", "y_mm"]].to_numpy())
            recovered += int((d < 0.05).sum())
    finite = err[np.isfinite(err)]
    return {"true": len(true_samples), "recovered": recovered / max(len(true_samples), 1),
            "within_10um": float(np.mean(err <= 0.01)) if len(err) else float("nan"),
            "p99_um": 1000 * float(np.percentile(finite, 99)) if len(finite) else float("nan"),
            "spurious": int((~np.isfinite(err)).sum()), "at_dust": at_dust, "samples": len(samples)}


def _recording(px_per_mm: float, args: argparse.Namespace, tmp: Path) -> tuple[dict, dict]:
    import cv2
    import trackpy

    from chladni_models.fitting.samples import samples_from_recording
    from chladni_models.plates.reference import reference_plate
    from chladni_models.recordings.folder import open_recording
    from chladni_models.recordings.synthetic import DUST_FILE, TRUTH_FILE, SynthRecordingParameters, synth_recording
    from chladni_models.tracking import calibrate, detection_parameters, track
    from chladni_models.tracking.detect import make_detector
    from chladni_models.tracking.detection import _plate_mask

    size = round(50 * px_per_mm / 0.86)
    size += size % 2
    folder = tmp / f"realistic_{px_per_mm:g}"
    synth_recording(reference_plate(args.seed, n_notes=args.notes), folder,
                    SynthRecordingParameters(n_particles=args.particles, plays_per_note=args.plays, size_px=size,
                                             seed=args.seed, look="realistic", touching_fraction=0.05),
                    progress=False)
    rec = open_recording(folder)
    truth = pd.read_parquet(folder / TRUTH_FILE)
    d_px = rec.particle_diameter_mm * rec.px_per_mm
    rest = sorted(set(truth.loc[~truth["moving"], "frame"]))[: args.frames]
    wanted = set(rest)
    images = {k: img for k, img in rec.frames.iter_frames(0, max(rest) + 1) if k in wanted}
    true_xy = [truth.loc[truth["frame"] == k, ["x_px", "y_px"]].to_numpy() for k in rest]

    p = detection_parameters(rec)
    mask, roi = _plate_mask(rec, p)
    n = rec.frames.n_frames
    probe = [img for k, img in rec.frames.iter_frames(0, n) if k in {0, n // 3, (2 * n) // 3, n - 1}]
    cv2.setNumThreads(1)
    t0 = time.perf_counter()
    p = calibrate(probe, p, mask, roi)
    det = make_detector(p, mask, roi)
    calibration_s = time.perf_counter() - t0
    detect_s = np.inf
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        ours = [np.column_stack(det.detect(images[k])[:2]) for k in rest]
        detect_s = min(detect_s, time.perf_counter() - t0)
    ours_fps = len(rest) / detect_s
    ours_score = _score(ours, true_xy, d_px / 2)

    trackpy.quiet()
    engine = "numba" if importlib.util.find_spec("numba") else "python"
    tp_d = int(np.ceil(d_px + 2)) | 1
    first = trackpy.locate(images[rest[0]], tp_d, minmass=0, engine=engine)
    top = np.sort(first["mass"].to_numpy())[::-1]
    n0 = len(true_xy[0])
    # Tuned with the truth: halfway (geometric) between the dimmest ball and the brightest non-ball.
    minmass = float(np.sqrt(top[n0 - 1] * top[n0])) if len(top) > n0 else 0.0
    tp_s = np.inf
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        tp = [trackpy.locate(images[k], tp_d, minmass=minmass, engine=engine)[["x", "y"]].to_numpy() for k in rest]
        tp_s = min(tp_s, time.perf_counter() - t0)
    tp_fps = len(rest) / tp_s
    tp_score = _score(tp, true_xy, d_px / 2)

    t0 = time.perf_counter()
    tracks, meta = track(rec, jobs=1, progress=False)
    e2e_fps = n / (time.perf_counter() - t0)
    command_fps = {}
    for jobs in (1, 2):
        # The command as a user runs it: a fresh interpreter, its imports, decoding, linking, the Parquet file.
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "pipelines.cli", "track", str(folder), "--jobs", str(jobs), "--out",
                        str(tmp / f"tracks_{px_per_mm:g}_{jobs}.parquet"), "-q"], check=True,
                       cwd=Path(__file__).resolve().parents[1], stdout=subprocess.DEVNULL)
        command_fps[jobs] = n / (time.perf_counter() - t0)
    samples, smeta = samples_from_recording(tracks, rec)
    true_samples, _ = samples_from_recording(truth, rec, average_rest=False)
    dust = pd.read_csv(folder / DUST_FILE)[["x_mm", "y_mm"]].to_numpy()
    figures = _sample_figures(samples, true_samples, dust)
    figures.update(e2e_fps=e2e_fps, frames=n, stuck=smeta["counts"]["stuck_particles"], command_fps=command_fps,
                   locate="geometry" if meta["detection"]["profile"] else "centroid")
    return ({"px_per_mm": px_per_mm, "d_px": d_px, "ours_fps": ours_fps, "tp_fps": tp_fps, "engine": engine,
             "ours": ours_score, "tp": tp_score, "frames": len(rest), "calibration_s": calibration_s,
             "with_calibration_fps": len(rest) / (calibration_s + detect_s),
             "amortised_fps": n / (calibration_s + n / ours_fps), "recording_frames": n}, figures)


def _packed_disc(rng: np.random.Generator, centre: np.ndarray, n: int = 50, diameter_mm: float = 0.6,
                 gap_mm: float = 0.02) -> np.ndarray:
    """``n`` balls packed about ``centre`` (mm): a hexagonal lattice of ``diameter + gap`` turned and shifted at
    random, its ``n`` sites nearest the centre (a disc of about 6 mm for 50 balls of 0.6 mm), jittered along the
    gaps. Random placement cannot reach this density (it jams at about 55 % cover)."""
    a = diameter_mm + gap_mm
    k = np.arange(-12, 13)
    i, j = np.meshgrid(k, k)
    lattice = np.column_stack([(i + 0.5 * j).ravel() * a, (j * np.sqrt(3) / 2).ravel() * a])
    angle = rng.uniform(0, np.pi)
    rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    lattice = (lattice + rng.uniform(-a / 2, a / 2, 2)) @ rot.T
    near = lattice[np.argsort(np.hypot(*lattice.T))[:n]]
    return centre + near + rng.uniform(-gap_mm / 2, gap_mm / 2, near.shape)


def _clusters(px_per_mm: float, args: argparse.Namespace) -> dict[str, float]:
    """50 balls packed in a 6 mm disc (centres at least one diameter apart), on a camera calibrated beforehand
    on a spread-out frame of the same look."""
    from chladni_models.recordings.camera import SyntheticCamera
    from chladni_models.tracking import DetectionParameters, calibrate
    from chladni_models.tracking.detect import make_detector

    size = round(50 * px_per_mm / 0.86)
    cam = SyntheticCamera(plate_size_mm=(50.0, 50.0), frame_px=size, particle_diameter_mm=0.6, look="realistic",
                          seed=args.seed)
    rng = np.random.default_rng(args.seed)
    spread = rng.uniform(5, 45, (400, 2))
    spread = spread[np.r_[True, cKDTree(spread).query(spread, k=2)[0][1:, 1] > 1.5]]
    d_px = 0.6 * cam.px_per_mm
    p = calibrate([cam.render(spread, rng=rng)], DetectionParameters(diameter_px=d_px))
    det = make_detector(p.resolved())
    from chladni_models.recordings.homography import mm_to_px

    found, truth = [], []
    for _ in range(args.clusters):
        xy = _packed_disc(rng, rng.uniform(15, 35, 2))
        image = cam.render(xy, rng=rng)
        found.append(np.column_stack(det.detect(image)[:2]))
        truth.append(mm_to_px(cam.homography_px_to_mm, xy))
    s = _score(found, truth, d_px / 2)
    return {"recall": s["recall"], "rms_mm": s["rms_px"] / cam.px_per_mm, "false_per_frame": s["false_per_frame"]}


def _real_footage() -> dict | None:
    """Ball counts per frame of the shared GIF: the balls seen (the logo and speed are outside the plate's square;
    the coloured overlays are painted over) and the balls present (seen, or hidden under an overlay:
    ``tracking.footage.ball_counts``); the detections that sit still through every frame (dust would); and the
    pair of frames 132 / 133, the same balls with the outline of the shape and without any overlay."""
    if not REAL_GIF.exists():
        return None
    from chladni_models.tracking import DetectionParameters, calibrate, detect_frame, link_video
    from chladni_models.tracking.footage import ball_counts, read_footage

    frames, overlays = read_footage(REAL_GIF)
    images = [frame[:, 130:468] for frame in frames]
    overlays = [mask[:, 130:468] for mask in overlays]
    p = calibrate([images[0], images[len(images) // 2], images[-1]], DetectionParameters(diameter_px=6.0))
    found = [detect_frame(img, p).assign(frame=k) for k, img in enumerate(images)]
    xy = [f[["x_px", "y_px"]].to_numpy() for f in found]
    counts = ball_counts(xy, overlays, 6.0)
    tracks = link_video(pd.concat(found, ignore_index=True), 3.0)
    per = tracks.groupby("particle").agg(n=("frame", "size"), sx=("x_px", "std"), sy=("y_px", "std"))
    still = per[(per["n"] >= 0.9 * len(images)) & (np.hypot(per["sx"], per["sy"]) < 0.5)]
    pair = {}
    if len(images) > 133:
        a, b = xy[132], xy[133]
        pair = {"with_outline": len(a), "without": len(b), "false": int((cKDTree(b).query(a)[0] >= 1.5).sum()),
                "hidden": int((cKDTree(a).query(b)[0] >= 1.5).sum()), "balls_132": int(counts["balls"][132])}

    def stats(v: pd.Series) -> tuple[float, int, int, float, float]:
        return (float(v.median()), int(v.min()), int(v.max()), float(v.quantile(0.05)), float(v.quantile(0.95)))

    picks = (0, 70, 90, len(images) - 1)
    return {"seen": stats(counts["seen"]), "balls": stats(counts["balls"]),
            "frames": {k: (int(counts["seen"][k]), int(counts["balls"][k])) for k in picks},
            "still_tracks": len(still), "pair": pair, "locate": "geometry" if p.geometry else "centroid"}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=30, help="rest frames both detectors process (default: 30)")
    parser.add_argument("--repeats", type=int, default=3,
                        help="passes of both detectors over those frames; the fastest is timed (default: 3)")
    parser.add_argument("--particles", type=int, default=100, help="balls on the plate (default: 100)")
    parser.add_argument("--notes", type=int, default=12, help="notes of the truth plate (default: 12)")
    parser.add_argument("--plays", type=int, default=2, help="plays per note (default: 2)")
    parser.add_argument("--clusters", type=int, default=10, help="cluster frames per scale (default: 10)")
    parser.add_argument("--scales", default="10,16", help="px per mm, comma separated (default: 10,16)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    with tempfile.TemporaryDirectory() as tmp:
        for px_per_mm in (float(v) for v in args.scales.split(",")):
            det, s = _recording(px_per_mm, args, Path(tmp))
            print(f"\n== realistic look, {px_per_mm:g} px/mm (balls {det['d_px']:.1f} px), {args.particles} balls, "
                  f"5 % touching; {det['frames']} rest frames in memory")
            print(f"{'':34s}{'chladni':>12s}{'trackpy':>12s}")
            print(f"{'detection, frames/s':34s}{det['ours_fps']:12.1f}{det['tp_fps']:12.2f}   ratio "
                  f"{det['ours_fps'] / det['tp_fps']:.1f}x (trackpy engine {det['engine']})")
            print(f"{'  calibration, s (once)':34s}{det['calibration_s']:12.3f}")
            print(f"{'  with it, over these frames':34s}{det['with_calibration_fps']:12.1f}{'':12s}   ratio "
                  f"{det['with_calibration_fps'] / det['tp_fps']:.1f}x")
            print(f"{'  with it, over the recording':34s}{det['amortised_fps']:12.1f}{'':12s}   ratio "
                  f"{det['amortised_fps'] / det['tp_fps']:.1f}x ({det['recording_frames']} frames)")
            print(f"{'RMS error at rest, mm':34s}{det['ours']['rms_px'] / px_per_mm:12.4f}"
                  f"{det['tp']['rms_px'] / px_per_mm:12.4f}")
            print(f"{'recall':34s}{det['ours']['recall']:12.4f}{det['tp']['recall']:12.4f}")
            print(f"{'false detections per frame':34s}{det['ours']['false_per_frame']:12.2f}"
                  f"{det['tp']['false_per_frame']:12.2f}")
            print(f"chladni track end to end ({s['locate']}), 1 core: {s['e2e_fps']:.1f} frames/s over {s['frames']} "
                  f"frames; samples {s['samples']} of {s['true']} true: recovered {100 * s['recovered']:.2f} %, "
                  f"within 0.01 mm {100 * s['within_10um']:.2f} %, p99 {s['p99_um']:.1f} um, spurious "
                  f"{s['spurious']} ({100 * s['spurious'] / max(s['samples'], 1):.3f} %, {s['at_dust']} at dust), "
                  f"stuck tracks {s['stuck']}")
            print("chladni track command (start-up and writing included): "
                  + ", ".join(f"--jobs {j}: {v:.1f} frames/s" for j, v in s["command_fps"].items()))
            c = _clusters(px_per_mm, args)
            print(f"dense clusters (50 balls in a 6 mm disc, {args.clusters} frames): recall "
                  f"{100 * c['recall']:.1f} %, RMS {c['rms_mm']:.4f} mm, false {c['false_per_frame']:.2f} per frame")
    real = _real_footage()
    if real is None:
        print(f"\nreal footage: {REAL_GIF} absent, skipped")
    else:
        for name, label in (("seen", "balls seen per frame"), ("balls", "balls present (seen + under an overlay)")):
            med, lo, hi, p5, p95 = real[name]
            print(f"real footage ({real['locate']}), {label}: median {med:.0f}, min {lo}, max {hi} (5-95 %: "
                  f"{p5:.0f}-{p95:.0f})")
        print(f"  by frame (seen, present): {real['frames']}; tracks that sit still through 90 % of the frames "
              f"(dust would): {real['still_tracks']}")
        if real["pair"]:
            q = real["pair"]
            print(f"  frames 132 / 133 (same balls, outline / none): seen {q['with_outline']} / {q['without']}, "
                  f"{q['false']} in 132 not in 133, {q['hidden']} of 133 hidden in 132; present in 132: "
                  f"{q['balls_132']}")

if __name__ == "__main__":
    main()
