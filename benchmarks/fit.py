"""Benchmark of `chladni fit` (PlateFitter) against scikit-misc's netlib LOESS used directly.

Run: ``.venv/bin/python benchmarks/fit.py [--quick] [--jobs 2] [--seeds 0 1] [--no-real]``

For each truth plate (reference plates by seed, and the lab's real 2020 plate from ../shared when present) and
each data budget (7,500 and 1,000 samples per note; positions uniform, displacement = field + Gaussian noise),
it prints, in one run:

- the wall time to fit all 52 notes (robust dx and dy plus the noise fields) with PlateFitter at a fixed span,
  and with ``--span auto``;
- the same work done with scikit-misc's ``loess`` as the reference implementation, the way one would call it
  directly: ``family="symmetric"`` (netlib's built-in robust iterations, global scale) for dx and dy and a
  ``family="gaussian"`` LOESS of the squared residuals for each axis, same span, degree and kd-tree cell, same
  number of worker processes;
- the ratio of the two times, and the error of both against the truth (median and 90th percentile over notes
  of the relative RMSE of the mean field on the inner 80% of the plate; median ratio of fitted to true noise).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from chladni_models.fitting.fitter import PlateFitter  # noqa: E402
from chladni_models.fitting.loess import loess_predict, skmisc_points  # noqa: E402
from chladni_models.fitting.synthetic import draw_samples  # noqa: E402
from chladni_models.plates.compare import compare_models  # noqa: E402
from chladni_models.plates.model import PlateModel  # noqa: E402
from chladni_models.plates.reference import reference_plate  # noqa: E402

REAL = REPO.parent / "shared" / "real_plates"


def _netlib_note(args: tuple) -> tuple[int, np.ndarray]:
    """Direct scikit-misc: robust (symmetric) dx, dy and gaussian LOESS of squared residuals, at the nodes."""
    from skmisc.loess import loess

    k, xy, dx, dy, nodes, span, degree, cell = args
    out = np.full((4, len(nodes)), np.nan)
    pts = np.clip(nodes, xy.min(axis=0), xy.max(axis=0))
    for axis, z in enumerate((dx, dy)):
        try:
            lo = loess(skmisc_points(xy), z, span=span, degree=degree, family="symmetric", normalize=False,
                       cell=cell, iterations=4)
            lo.fit()
            out[axis] = loess_predict(lo, pts)
            noise = loess(skmisc_points(xy), lo.outputs.fitted_residuals ** 2, span=min(1.0, 2 * span),
                          degree=1, family="gaussian", normalize=False, cell=cell)
            noise.fit()
            out[2 + axis] = np.sqrt(np.maximum(loess_predict(noise, pts), 0.0))
        except ValueError:  # netlib gives up on an ill-conditioned local fit: the note stays NaN
            out[[axis, 2 + axis]] = np.nan
    return k, out


def netlib_fit(truth: PlateModel, samples, span: float, degree: int, grid: int, jobs: int) -> PlateModel:
    """The reference: 52 notes fitted with scikit-misc's loess directly (timed by the caller)."""
    w, h = truth.plate_size_mm
    xs, ys = np.linspace(0, w, grid), np.linspace(0, h, grid)
    gx, gy = np.meshgrid(xs, ys)
    nodes = np.stack([gx.ravel(), gy.ravel()], axis=1)
    tasks = []
    for k in range(truth.n_notes):
        s = samples[samples["note"].to_numpy() == k]
        n = len(s)
        tasks.append((k, s[["x_mm", "y_mm"]].to_numpy(), s["dx_mm"].to_numpy(), s["dy_mm"].to_numpy(), nodes,
                      max(span, 40 / n), degree, 0.2))
    fields = np.full((4, truth.n_notes, grid, grid), np.nan)
    if jobs > 1:
        import multiprocessing

        with ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("fork")) as pool:
            results = list(pool.map(_netlib_note, tasks))
    else:
        results = [_netlib_note(t) for t in tasks]
    for k, out in results:
        fields[:, k] = out.reshape(4, grid, grid)
    return PlateModel(xs, ys, *fields, notes=truth.notes, plate_size_mm=truth.plate_size_mm)


def figures(model: PlateModel, truth: PlateModel) -> str:
    c = compare_models(model, truth, inner_fraction=0.8)
    m = model.resampled(truth.x_mm, truth.y_mm)
    gx, gy = np.meshgrid(truth.x_mm, truth.y_mm)
    w, h = truth.plate_size_mm
    inner = (gx >= 0.1 * w) & (gx <= 0.9 * w) & (gy >= 0.1 * h) & (gy <= 0.9 * h)
    covered = float(np.isfinite(m.dx_mm[:, inner]).mean())
    return (f"rel RMSE median {c['median_relative_rmse']:.3f} p90 {c['p90_relative_rmse']:.3f}, "
            f"noise ratio {c['median_noise_std_ratio']:.3f}, inner nodes supported {100 * covered:.1f}%")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--sizes", type=int, nargs="+", default=[7500, 1000])
    parser.add_argument("--span", type=float, default=0.01, help="fixed span (default: 0.01)")
    parser.add_argument("--degree", type=int, default=2)
    parser.add_argument("--no-real", action="store_true", help="skip the real plate")
    parser.add_argument("--no-auto", action="store_true", help="skip --span auto")
    parser.add_argument("--no-reference", action="store_true", help="skip the direct scikit-misc run")
    args = parser.parse_args()

    truths: list[tuple[str, PlateModel, int]] = []
    if not args.no_real:
        maps, info = REAL / "maps-2020-5.mat", REAL / "modeInfo.mat"
        if maps.exists() and info.exists():
            from chladni_models.plates.matlab import read_mat_maps

            truths.append(("real 2020 plate (21x21 maps)", read_mat_maps(maps, plate_size_mm=50.0, mode_info=info),
                           21))
        else:
            print(f"real plate maps not found in {REAL}: skipped")
    for seed in args.seeds:
        # The reference plates are on a 51x51 grid: fit on the same grid (a 21-node grid cannot hold them).
        truths.append((f"reference plate seed {seed} (51x51)", reference_plate(seed), 51))

    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}; jobs {args.jobs}; "
          f"span {args.span}, degree {args.degree}")
    for label, truth, grid in truths:
        for n in args.sizes:
            samples = draw_samples(truth, n, seed=1)
            head = f"{label}, {n} samples/note, grid {grid}:"
            fitter = PlateFitter(span=args.span, degree=args.degree, grid=grid, jobs=args.jobs,
                                 plate_size_mm=truth.plate_size_mm, notes=truth.notes)
            t0 = time.perf_counter()
            fitter.fit(samples)
            t_ours = time.perf_counter() - t0
            spans = fitter.spans_
            print(f"{head}\n  PlateFitter span {np.nanmedian(spans):g}: {t_ours:6.2f} s  "
                  f"{figures(fitter.model_, truth)}")
            if not args.no_reference:
                t0 = time.perf_counter()
                ref = netlib_fit(truth, samples, args.span, args.degree, grid, args.jobs)
                t_ref = time.perf_counter() - t0
                print(f"  scikit-misc loess directly (symmetric, same span/degree): {t_ref:6.2f} s  "
                      f"{figures(ref, truth)}  (time ratio PlateFitter/scikit-misc {t_ours / t_ref:.2f})")
            if not args.no_auto:
                auto = PlateFitter(span="auto", degree=args.degree, grid=grid, jobs=args.jobs,
                                   plate_size_mm=truth.plate_size_mm, notes=truth.notes)
                t0 = time.perf_counter()
                auto.fit(samples)
                t_auto = time.perf_counter() - t0
                s = auto.spans_[np.isfinite(auto.spans_)]
                print(f"  PlateFitter --span auto (chosen {s.min():g}-{s.max():g}, median {np.median(s):g}): "
                      f"{t_auto:6.2f} s  {figures(auto.model_, truth)}")
            sys.stdout.flush()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
