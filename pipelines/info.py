"""Summarise a plate model: notes, plate size, grid, displacement and noise; optionally plot every field.

With --plot, writes a quiver grid of all notes' mean-displacement fields (the lab paper's Fig. 7: axes in mm,
notes by name and frequency, one colour scale) in the format of the file's suffix: .png, .pdf or .svg.
"""

from __future__ import annotations

import argparse

from ._common import print_json


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("plate", metavar="PLATE.parquet", help="plate model")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    parser.add_argument("--plot", metavar="FIELDS.png|.pdf|.svg",
                        help="write a quiver grid of all fields (format from the suffix: .png, .pdf or .svg)")


def run(args: argparse.Namespace) -> int:
    from chladni_models.core.fileio import check_output_file
    from chladni_models.plates.model import PlateModel
    from chladni_models.plates.realism import plate_statistics

    if args.plot:
        from chladni_models.plates.plotting import check_figure_path

        check_output_file(args.plot)  # as given: "fields.png/" names a folder (a Path would drop the slash)
        check_figure_path(args.plot)  # before any work: an unsupported suffix or an unwritable place
    model = PlateModel.read(args.plate)
    summary = model.summary()
    summary["realism"] = plate_statistics(model)
    if args.plot:
        from chladni_models.plates.plotting import plot_fields

        plot_fields(model, args.plot, title=f"{args.plate}: mean displacement per play of each of the "
                                            f"{model.n_notes} notes")
        summary["plot"] = args.plot
    if args.json:
        print_json(summary)
        return 0
    w, h = summary["plate_size_mm"]
    lo, hi = summary["frequency_range_hz"]
    print(f"{args.plate}")
    print(f"  plate {w:g} x {h:g} mm, grid {summary['grid_shape'][0]} x {summary['grid_shape'][1]}, "
          f"{summary['n_notes']} notes {lo:.2f}-{hi:.2f} Hz, produced by {summary['producer']}")
    print(f"  |displacement| median {summary['median_displacement_mm']:.3f} mm, max "
          f"{summary['max_displacement_mm']:.3f} mm; noise (RMS length) median {summary['median_noise_mm']:.3f} mm; "
          f"supported nodes {100 * summary['supported_fraction']:.1f}%")
    r = summary["realism"]
    print(f"  realism: p95 best-note |d| {r['p95_best_displacement_mm']:.2f} mm, noise/|d| "
          f"{r['median_noise_ratio']:.2f}, median |corr| {r['median_abs_correlation']:.2f}, controllable "
          f"{100 * r['controllable_fraction']:.1f}% of inner nodes")
    print(f"  {'note':>4} {'name':>5} {'freq_hz':>9} {'amp':>6} {'dur_ms':>6} {'med|d|_mm':>9} {'max|d|_mm':>9} "
          f"{'noise_mm':>8}")
    for p in summary["per_note"]:
        amp = "nan" if p["amplitude"] is None else f"{p['amplitude']:.3f}"
        dur = "nan" if p["duration_ms"] is None else f"{p['duration_ms']:.0f}"

        def f(v: float | None, spec: str = ".3f") -> str:
            return "nan" if v is None else format(v, spec)

        print(f"  {p['note']:>4} {p['name']:>5} {p['frequency_hz']:>9.2f} {amp:>6} {dur:>6} "
              f"{f(p['median_displacement_mm']):>9} {f(p['max_displacement_mm']):>9} {f(p['median_noise_mm']):>8}")
    if args.plot:
        print(f"  fields plotted to {args.plot}")
    return 0
