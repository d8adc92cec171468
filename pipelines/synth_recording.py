"""Write a synthetic camera recording of a truth plate, with the true ball positions beside it.

What the lab's camera would see: the plate from above with a slight perspective tilt, sensor noise, motion
blur while a note plays and lossy compression; the balls as the lab's camera shows them (--look realistic, the
default: rings with a dark centre and an uneven side that turns as they roll, shadowed balls in clusters, dust
specks that never move, a dark textured plate with a gradient of light; calibrated to real footage, see
docs/recording-format.md; made for 8-16 px/mm), or --look clean, the former default: sphere-shaded filled discs
on a grey plate.
--touching-fraction keeps a share of the balls touching a neighbour. Balls follow the truth plate's mean
field plus its noise during each play and rest between plays; balls that leave the plate are gone, fresh ones
are sprinkled between plays, and the plate is swept and re-sprinkled every --reset-every plays. The true
positions of every frame go to truth_tracks.parquet in the recording folder (with whether each ball touches
another and whether it is shadowed), the dust specks to truth_dust.csv.

The defaults (600 balls, 6 plays per note, 512 px video, swept every 4 plays) give 187,000 samples (3,600 per
note) in 7,490 frames: a LOESS fit of them recovers reference plate 0 with a median relative RMSE of 0.13, while
`make demo` stays within a few minutes (docs/benchmarks.md has the time of each stage).
"""

from __future__ import annotations

import argparse

from ._common import check_minimums, default_of, disk_size, random_seed, show_progress


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from chladni_models.recordings.look import LOOKS, POLARITIES
    from chladni_models.recordings.synthetic import DEFAULT_DUST, SynthRecordingParameters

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
    parser.add_argument("--seed", type=random_seed, default=default("seed"),
                        help=f"random seed (default: {default('seed')})")
    scale = parser.add_mutually_exclusive_group()
    scale.add_argument("--size", type=int, default=None, metavar="PX",
                       help=f"frame side in pixels (default: {default('size_px')})")
    scale.add_argument("--px-per-mm", type=float, default=None, metavar="SCALE",
                       help="camera scale instead of --size: the frame side that puts this many pixels on a mm "
                            "of the plate (the lab's camera: about 16, 0.6 mm balls 9.5 px across; downscaled "
                            "copies: about 10)")
    parser.add_argument("--look", choices=LOOKS, default=default("look"),
                        help="realistic: balls as rings with an uneven side that turns as they roll, dust, "
                             "plate texture, an illumination gradient, shadowed balls in clusters, calibrated "
                             "to real footage (docs/recording-format.md); clean: the former filled discs on a "
                             f"grey plate (default: {default('look')})")
    parser.add_argument("--touching-fraction", type=float, default=default("touching_fraction"), metavar="SHARE",
                        help="share of the balls kept touching a neighbour, 0-0.5 (pairs that move together; "
                             f"default: {default('touching_fraction'):g})")
    parser.add_argument("--dust", type=int, default=None, metavar="N",
                        help=f"dust specks on the plate, realistic look only (default: {DEFAULT_DUST}); their "
                             "places go to truth_dust.csv")
    parser.add_argument("--polarity", choices=POLARITIES, default=default("polarity"),
                        help="realistic look: bright balls on a dark plate (the lab's camera) or dark balls on a "
                             f"bright plate (default: {default('polarity')})")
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

    from chladni_models.core.errors import InputError
    from chladni_models.core.fileio import check_output_folder
    from chladni_models.plates.model import PlateModel
    from chladni_models.recordings.synthetic import (
        MAX_DUST,
        SynthRecordingParameters,
        frame_size_px,
        max_particles,
        synth_recording,
    )

    check_minimums(("--particles", args.particles, 1), ("--plays-per-note", args.plays_per_note, 1),
                   ("--dust", args.dust, 0))
    if args.dust is not None and args.dust > MAX_DUST:
        raise InputError(None, f"--dust must be 0-{MAX_DUST}, got {args.dust}")
    size = args.size
    if args.px_per_mm is not None:
        if not 1 <= args.px_per_mm <= 100:
            raise InputError(None, f"--px-per-mm must be 1-100, got {args.px_per_mm:g}")
        size = None
    elif size is None:
        size = default_of(SynthRecordingParameters, "size_px")
    if size is not None and not 64 <= size <= 8192:
        raise InputError(None, f"--size must be 64-8192 px, got {size}")
    if not 0 <= args.touching_fraction <= 0.5:
        raise InputError(None, f"--touching-fraction must be 0-0.5, got {args.touching_fraction:g}")
    if args.look == "clean" and args.dust:
        raise InputError(None, "--dust needs --look realistic (the clean look has no dust)")
    if args.look == "clean" and args.polarity != "bright":
        raise InputError(None, "--polarity dark needs --look realistic")
    if args.reset_every < 0:
        raise InputError(None, f"--reset-every must be 0 or more, got {args.reset_every}")
    if not 1 <= args.fps <= 10000:
        raise InputError(None, f"--fps must be 1-10000, got {args.fps}")
    out = check_output_folder(args.out, force=args.force)
    truth = PlateModel.read(args.truth)
    if size is None:
        size = frame_size_px(args.px_per_mm, truth.plate_size_mm, default_of(SynthRecordingParameters, "plate_fill"))
        if not 64 <= size <= 8192:
            raise InputError(None, f"--px-per-mm {args.px_per_mm:g} gives a {size} px frame for this plate; "
                                   "the frame must be 64-8192 px")
    params = SynthRecordingParameters(n_particles=args.particles, plays_per_note=args.plays_per_note,
                                      size_px=size, layout=args.layout, seed=args.seed,
                                      reset_every=args.reset_every, fps=args.fps, look=args.look,
                                      polarity=args.polarity, dust=args.dust,
                                      touching_fraction=args.touching_fraction)
    most = max_particles(truth.plate_size_mm, params)
    if args.particles > most:
        width, height = truth.plate_size_mm
        raise InputError(args.truth, f"--particles {args.particles}: at most {most} balls of "
                                     f"{params.particle_diameter_mm:g} mm, {params.min_separation_diameters:g} "
                                     f"diameters apart, fit on its {width:g} x {height:g} mm plate")
    s = synth_recording(truth, out, params, progress=show_progress(args), truth_source=args.truth, force=args.force)
    print(f"{out}: {s['layout']} recording, {args.look} look, {s['n_plays']} plays, {s['n_frames']} frames "
          f"{size}x{size} px ({s['px_per_mm']:.2f} px/mm), {s['n_particles_total']} balls sprinkled, "
          f"{s['n_fallen']} fell off, {s['n_collisions']} pushed apart, {s['touching_share']:.1%} of balls "
          f"touching, {s['n_dust']} dust specks; truth in {out / 'truth_tracks.parquet'}; {disk_size(out)} on disk")
    return 0
