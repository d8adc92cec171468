"""Track the balls of one or more recordings: sub-pixel detection in every frame, linking, pixels to plate mm.

Writes the tracks table (frame, particle, x_px, y_px, x_mm, y_mm, mass, size, recording; see
docs/recording-format.md). Damaged frames inside a video are reported and skipped; a recording that cannot be
read is an error. A folder of recordings stands for the recordings in it. One recording is detected in --jobs
worker processes over frame chunks; several run on Dask, one task per recording: on a local cluster of --jobs
workers, or on the workers of --scheduler (which must see the recordings at the same paths). Same tracks either
way.
"""

from __future__ import annotations

import argparse

from ._common import add_jobs_argument, check_workers, plate_size, show_progress


def _corners(text: str) -> list[float]:
    parts = text.replace(";", ",").split(",")
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected 8 numbers x,y for TL,TR,BR,BL, got {text!r}") from None
    if len(values) != 8:
        raise argparse.ArgumentTypeError(f"expected 8 numbers x,y for TL,TR,BR,BL, got {len(values)}")
    return values


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recordings", nargs="+", metavar="RECORDING_DIR",
                        help="recording folder(s), or folder(s) of recordings")
    parser.add_argument("--out", required=True, metavar="TRACKS.parquet", help="output tracks table")
    add_jobs_argument(parser)
    parser.add_argument("--corners-px", type=_corners, metavar="X0,Y0,X1,Y1,X2,Y2,X3,Y3",
                        help="plate corners TL,TR,BR,BL in pixels (overrides recording.json; needed for image "
                             "pairs without one)")
    parser.add_argument("--plate-size-mm", type=plate_size, metavar="W[,H]",
                        help="plate size in mm (overrides recording.json)")
    parser.add_argument("--scheduler", metavar="ADDRESS",
                        help="several recordings: run them on this Dask scheduler's workers (default: a local "
                             "cluster of --jobs workers)")


def run(args: argparse.Namespace) -> int:

    import pandas as pd

    from chladni_models.core.cluster import dask_client
    from chladni_models.core.errors import InputError
    from chladni_models.core.fileio import check_output_file, provenance, write_parquet_table
    from chladni_models.core.tables import TRACKS, table_metadata
    from chladni_models.fitting.batch import expand_recordings, track_batch
    from chladni_models.recordings.folder import open_recording
    from chladni_models.tracking import track

    check_workers("--jobs", args.jobs)
    check_output_file(args.out)
    paths = expand_recordings(args.recordings)
    recordings = [open_recording(r, corners_px=args.corners_px, plate_size_mm=args.plate_size_mm) for r in paths]
    names = [r.name for r in recordings]
    if len(set(names)) != len(names):
        raise InputError(None, f"recordings must have distinct names, got {names}")
    sizes = {r.plate_size_mm for r in recordings}
    if len(sizes) > 1:
        raise InputError(None, f"recordings of different plate sizes cannot share a tracks table: {sorted(sizes)}")
    progress = show_progress(args)
    if len(recordings) == 1:
        results = [track(recordings[0], jobs=args.jobs, progress=progress)]
    else:
        with dask_client(args.scheduler, min(args.jobs, len(recordings))) as client:
            results = track_batch(client, paths, corners_px=args.corners_px, plate_size_mm=args.plate_size_mm,
                                  progress=progress)
    parts, metas = [], []
    for rec, (tracks, meta) in zip(recordings, results, strict=True):
        parts.append(tracks)
        metas.append(meta)
        c = meta["counts"]
        damaged = meta["damaged_frames"] + meta["empty_frames"]
        note = f"; {len(damaged)} damaged frame(s) skipped: {damaged[:10]}" if damaged else ""
        print(f"{rec.name}: {c['frames']} frames, {c['detections']} detections, {c['particles']} tracks, median "
              f"{c['median_per_frame']:.0f} balls per frame{note}")
    tracks = pd.concat(parts, ignore_index=True)
    per_recording = ("recording", "detection", "linking", "damaged_frames", "empty_frames")
    extra = {k: metas[0][k] for k in per_recording}
    if len(metas) > 1:
        extra["recordings"] = [{k: m[k] for k in (*per_recording, "counts")} for m in metas]
    sources = [s for r in recordings for s in r.sources]
    sources += [r.frames.path for r in recordings if r.frames.kind == "video"]
    prov = provenance("chladni track", {"recordings": [str(p) for p in paths], "jobs": args.jobs,
                                        "corners_px": args.corners_px, "plate_size_mm": args.plate_size_mm},
                      sources=sources)
    metadata = table_metadata(TRACKS, plate_size_mm=recordings[0].plate_size_mm, counts=metas[0]["counts"],
                              provenance=prov, **extra)
    write_parquet_table(tracks, args.out, metadata)
    print(f"{args.out}: {len(tracks)} rows")
    return 0
