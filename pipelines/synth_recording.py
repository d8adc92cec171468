"""Write a synthetic camera recording of a truth plate, with the true ball positions beside it.

What the lab's camera would see: the plate from above with uneven LED lighting, surface texture and a slight
perspective tilt; anti-aliased solder balls at sub-pixel positions with a spread of sizes; sensor noise,
motion blur while a note plays and lossy compression. Balls follow the truth plate's mean field plus its
noise during each play and rest between plays; balls that leave the plate are gone, fresh ones are
sprinkled between plays, and the plate is swept and re-sprinkled every --reset-every plays. The true
positions of every frame go to truth_tracks.parquet in the recording folder.

The defaults (600 balls, 6 plays per note, 512 px video, swept every 4 plays) give 187,000 samples (3,600 per
note) in 7,490 frames: a LOESS fit of them recovers reference plate 0 with a median relative RMSE of 0.13, while
`make demo` stays fast (about 1-2 min to write, 1 min to track on 2 cores).
"""

from __future__ import annotations

import argparse

from ._common import check_minimums, default_of


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from chladni_models.synth_recording import SynthRecordingParameters

    def default(name: str):
        return default_of(SynthRecordingParameters, name)

    parser.add_argument("--truth", required=True, metavar="PLATE.parquet", help="truth plate model")
    parser.add_argument("--out", required=True, metavar="DIR", help="recording folder to create "
                                                                   "(e.g. raw_videos/NAME; must not exist unless "
                                                                   "--force)")
    parser.add_argument("--particles", type=int, default=default("n_particles"),
                        help=f"balls on the plate (default: {default('n_particles')})")
    parser.add_argument("--plays-per-note", type=int, default=default("plays_per_note"),
                        help=f"plays of each note (default: {default('plays_per_note')})")
    parser.add_argument("--seed", type=int, default=default("seed"), help=f"random seed (default: {default('seed')})")
    parser.add_argument("--size", type=int, default=default("size_px"), metavar="PX",
                        help=f"frame side in pixels (default: {default('size_px')})")
    parser.add_argument("--layout", choices=("video", "images", "pairs"), default=default("layout"),
                        help="MPEG-4 video with plays.csv, a JPEG image sequence, or the lab's before/after image "
                             f"pairs (default: {default('layout')})")
    parser.add_argument("--reset-every", type=int, default=default("reset_every"), metavar="PLAYS",
                        help="sweep the plate and sprinkle fresh balls every this many plays (0: never; "
                             f"default: {default('reset_every')})")
    parser.add_argument("--fps", type=float, default=default("fps"), help=f"frame rate (default: {default('fps'):g})")
    parser.add_argument("--force", action="store_true",
                        help="replace --out if it exists (only once the new recording is complete)")


def run(args: argparse.Namespace) -> int:
    import sys

    from chladni_models.errors import InputError
    from chladni_models.fileio import check_output_folder
    from chladni_models.plate_model import PlateModel
    from chladni_models.synth_recording import SynthRecordingParameters, synth_recording

    check_minimums(("--particles", args.particles, 1), ("--plays-per-note", args.plays_per_note, 1))
    if not 64 <= args.size <= 8192:
        raise InputError(None, f"--size must be 64-8192 px, got {args.size}")
    if args.reset_every < 0:
        raise InputError(None, f"--reset-every must be 0 or more, got {args.reset_every}")
    if not 1 <= args.fps <= 10000:
        raise InputError(None, f"--fps must be 1-10000, got {args.fps}")
    out = check_output_folder(args.out, force=args.force)
    truth = PlateModel.read(args.truth)
    params = SynthRecordingParameters(n_particles=args.particles, plays_per_note=args.plays_per_note,
                                      size_px=args.size, layout=args.layout, seed=args.seed,
                                      reset_every=args.reset_every, fps=args.fps)
    s = synth_recording(truth, out, params, progress=sys.stderr.isatty(), truth_source=args.truth, force=args.force)
    print(f"{out}: {s['layout']} recording, {s['n_plays']} plays, {s['n_frames']} frames "
          f"{args.size}x{args.size} px ({s['px_per_mm']:.2f} px/mm), {s['n_particles_total']} balls sprinkled, "
          f"{s['n_fallen']} fell off, {s['n_collisions']} pushed apart; truth in {out / 'truth_tracks.parquet'}")
    return 0
