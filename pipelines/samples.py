"""Turn tracks into per-play displacement samples: one row per (play, ball seen before and after it).

Reads the tracks table (or a synthetic recording's truth_tracks.parquet; another kind of table is refused) and the
recording's plays; writes the samples table (note, frequency_hz, x_mm, y_mm, dx_mm, dy_mm, recording, play,
particle) that `chladni fit` reads. Balls not seen both before and after a play, and plays touched by damaged
frames, are dropped and counted in the summary and the file's metadata.
"""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("tracks", metavar="TRACKS.parquet", help="tracks table from `chladni track`")
    parser.add_argument("--recording", required=True, metavar="RECORDING_DIR", help="the recording folder")
    parser.add_argument("--out", required=True, metavar="SAMPLES.parquet", help="output samples table")
    parser.add_argument("--no-rest-average", action="store_true",
                        help="use the single frames start_frame/end_frame instead of averaging the silent "
                             "frames where a ball rests")


def run(args: argparse.Namespace) -> int:
    from chladni_models.core.fileio import check_output_file, provenance, write_parquet_table
    from chladni_models.core.tables import TRACKS, TRUTH_TRACKS, read_table
    from chladni_models.fitting.samples import samples_from_recording
    from chladni_models.recordings.folder import open_recording

    check_output_file(args.out)
    # The true positions of a synthetic recording give its true samples.
    tracks, tmeta = read_table(args.tracks, TRACKS, also=(TRUTH_TRACKS,))
    recording = open_recording(args.recording, require_corners=False)
    samples, meta = samples_from_recording(tracks, recording, average_rest=not args.no_rest_average,
                                           tracks_source=args.tracks)
    upstream = [tmeta["provenance"]] if "provenance" in tmeta else None
    meta["provenance"] = provenance("chladni samples", {"tracks": args.tracks, "recording": args.recording,
                                                        "average_rest": not args.no_rest_average},
                                    sources=[args.tracks, *recording.sources], upstream=upstream)
    write_parquet_table(samples, args.out, meta)
    c = meta["counts"]
    per_note = samples.groupby("note").size()
    print(f"{args.out}: {c['kept']} samples from {c['plays_kept']} of {c['plays']} plays "
          f"({c['plays_damaged']} dropped: damaged frames); dropped balls: {c['lost']} seen only before "
          f"(left the plate or lost), {c['appeared']} seen only after; "
          f"{c['stuck_particles']} track(s) that never moved (dust or stuck balls) dropped; "
          f"{per_note.min() if len(per_note) else 0}-{per_note.max() if len(per_note) else 0} samples per note "
          f"over {len(per_note)} notes")
    return 0
