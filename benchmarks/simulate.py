"""Benchmark of the simulator step, the DP controller and the reference controllers on the lab's task.

Run with ``.venv/bin/python benchmarks/simulate.py [--quick]``. Everything runs on one thread. Prints:

1. Particle-steps per second of :meth:`Simulator.step` on batches of 2,000 plates x 50 particles, beside a
   plain numpy bilinear step (fancy indexing into the (note, y, x) field arrays, float64) and a step built on
   the public ``PlateModel.displacement`` / ``noise_std``, all in this process on the same positions
   (best and median of repeated runs: the machine is shared).
2. Wall time of the DP controller (201x201 lattice, every note) on the real 2020 plate.
3. Random, greedy and DP controllers on the lab's task (start (10, 10) mm, target (40, 10) mm, tolerance
   1.5 mm, 300 plays at most): success rate and plays to target, on the real 2020 plate (when
   ../shared/real_plates is present) and on reference plates.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import numpy as np

from chladni_models.plates.model import PlateModel
from chladni_models.plates.reference import reference_plate
from chladni_models.simulation.controllers import GreedyController, RandomController
from chladni_models.simulation.dp import DPController
from chladni_models.simulation.rollout import rollout
from chladni_models.simulation.simulator import Simulator

SHARED = Path(__file__).resolve().parents[2] / "shared" / "real_plates"
START, TARGET, TOL = (10.0, 10.0), (40.0, 10.0), 1.5


def naive_step(model: PlateModel, xy: np.ndarray, notes: np.ndarray, rng: np.random.Generator):
    """A plain numpy bilinear step: what one writes first (float64, fancy indexing, no tables)."""
    x, y = xy[..., 0], xy[..., 1]
    nx, ny = model.x_mm.size, model.y_mm.size
    fx = (x - model.x_mm[0]) / (model.x_mm[1] - model.x_mm[0])
    fy = (y - model.y_mm[0]) / (model.y_mm[1] - model.y_mm[0])
    i = np.clip(np.floor(fx).astype(np.int64), 0, nx - 2)
    j = np.clip(np.floor(fy).astype(np.int64), 0, ny - 2)
    t, s = fx - i, fy - j
    k = np.broadcast_to(notes[..., None], x.shape)
    values = []
    for arr in (model.dx_mm, model.dy_mm, model.std_x_mm, model.std_y_mm):
        values.append(arr[k, j, i] * (1 - t) * (1 - s) + arr[k, j, i + 1] * t * (1 - s)
                      + arr[k, j + 1, i] * (1 - t) * s + arr[k, j + 1, i + 1] * t * s)
    new_x = x + values[0] + values[2] * rng.standard_normal(x.shape)
    new_y = y + values[1] + values[3] * rng.standard_normal(x.shape)
    width, height = model.plate_size_mm
    off = (new_x < 0) | (new_x > width) | (new_y < 0) | (new_y > height)
    return np.stack([new_x, new_y], axis=-1), off


def api_step(model: PlateModel, xy: np.ndarray, notes: np.ndarray, rng: np.random.Generator):
    """A step through the public PlateModel interpolation (NaN off the plate)."""
    k = notes[..., None]
    new = xy + model.displacement(k, xy) + model.noise_std(k, xy) * rng.standard_normal(xy.shape)
    width, height = model.plate_size_mm
    off = ~((new[..., 0] >= 0) & (new[..., 0] <= width) & (new[..., 1] >= 0) & (new[..., 1] <= height))
    return new, off


def timed(fn, repeats: int) -> tuple[float, float]:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times), float(np.median(times))


def bench_step(name: str, model: PlateModel, repeats: int) -> None:
    plates, particles = 2000, 50
    n = plates * particles
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 50, (plates, particles, 2))
    notes = rng.integers(0, model.n_notes, plates)
    sim = Simulator(model, seed=1)
    xy32 = xy.astype(np.float32)
    rows = [("Simulator.step (float64 in)", lambda: sim.step(xy, notes)),
            ("Simulator.step (float32 in)", lambda: sim.step(xy32, notes)),
            ("naive numpy bilinear", lambda: naive_step(model, xy, notes, rng)),
            ("PlateModel.displacement+noise_std", lambda: api_step(model, xy, notes, rng))]
    print(f"\n{name}: {plates} plates x {particles} particles, grid {model.grid_shape[0]}x{model.grid_shape[1]}, "
          f"{model.n_notes} notes, best / median of {repeats}")
    base = None
    for label, fn in rows:
        best, median = timed(fn, repeats)
        rate = n / best
        if label.startswith("naive"):
            base = rate
        print(f"  {label:36s} {best * 1e3:7.2f} ms  {rate:10.3e} particle-steps/s (median {n / median:.3e})")
    sim_rate = n / timed(lambda: sim.step(xy, notes), repeats)[0]
    print(f"  speed-up over the naive step: {sim_rate / base:.1f}x")


def bench_controllers(name: str, model: PlateModel, rollouts: int, dp: DPController | None) -> None:
    print(f"\n{name}: start {START} mm, target {TARGET} mm, tolerance {TOL} mm, {rollouts} rollouts, "
          f"300 plays at most")
    start = np.tile(START, (rollouts, 1, 1))
    controllers = [("random", RandomController(model.n_notes)), ("greedy", GreedyController(model, [TARGET]))]
    if dp is not None:
        controllers.append(("dp", dp))
    for label, controller in controllers:
        sim = Simulator(model, seed=7)
        result = rollout(sim, controller, start, [TARGET], TOL, 300, rng=np.random.default_rng(8))
        ok = result.plays[result.success]
        steps = (f"median {np.median(ok):5.0f}, quartiles {np.percentile(ok, 25):.0f}-{np.percentile(ok, 75):.0f},"
                 f" mean {ok.mean():6.1f}") if ok.size else "no success"
        extra = f"; DP expected plays from the start {float(dp.value_at(np.array(START))):.1f}" if label == "dp" else ""
        print(f"  {label:7s} success {result.success.mean():6.1%}  lost {result.lost.mean():6.1%}  "
              f"plays to target: {steps}; return over 60 plays {result.rewards[:60].sum(0).mean():6.2f} mm{extra}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats and rollouts")
    args = parser.parse_args()
    repeats = 7 if args.quick else 25
    rollouts = 100 if args.quick else 1000
    print(f"numpy {np.__version__}, python {sys.version.split()[0]}; single-threaded (numpy element-wise work, "
          f"OMP/BLAS threads 1); load average at start {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    real = None
    if (SHARED / "maps-2020-5.mat").exists():
        from chladni_models.plates.matlab import read_mat_maps

        real = read_mat_maps(SHARED / "maps-2020-5.mat", 50.0, SHARED / "modeInfo.mat")
    else:
        print(f"(real plate maps not found at {SHARED}: real-plate figures skipped)")
    bench_step("reference plate seed 0", reference_plate(0), repeats)
    if real is not None:
        bench_step("real 2020 plate", real, repeats)

    if real is not None:
        t0 = time.perf_counter()
        dp = DPController(real, TARGET, TOL, grid=201)
        print(f"\nDP on the real 2020 plate: 201x201 lattice x {real.n_notes} notes, {dp._matrix.nnz} transitions,"
              f" {dp.iterations} Bellman updates, {time.perf_counter() - t0:.1f} s (target <= 30 s)")
        bench_controllers("real 2020 plate", real, rollouts, dp)
    for seed in (0, 1, 2):
        model = reference_plate(seed)
        t0 = time.perf_counter()
        dp = DPController(model, TARGET, TOL, grid=201)
        print(f"\nDP on reference plate seed {seed}: {time.perf_counter() - t0:.1f} s")
        bench_controllers(f"reference plate seed {seed}", model, rollouts, dp)
    return 0


if __name__ == "__main__":
    sys.exit(main())
