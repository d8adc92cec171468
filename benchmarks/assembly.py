"""Benchmark of programmable assembly (issue 15): the project's planner beside the published method, same run.

Run with ``.venv/bin/python benchmarks/assembly.py [options]``. Each case (plate, particle count, shape, seed)
runs both controllers on the same start, the same plate noise and the same random-note stream
(:func:`chladni_models.assembly.run_assembly` spawns them from the one seed), one process per case, one thread
each. Per run it records the issue's measures: final RMS distance to the assigned targets after optimal
alignment (mm), fraction of particles within 1 mm, particles dropped or lost, plays until the RMS first falls
to 1 mm, planning time per play. It prints a table per particle count and controller and the goal checks:

- the planner's median final RMS at most half the baseline's (medians over the cases of that count);
- its median plays to RMS <= 1 mm at most half the baseline's (a run that never gets there counts as
  ``max_plays``, which flatters the baseline, so the check is conservative);
- no more particles dropped in total than the baseline;
- its median planning time per play <= 100 ms for 100 particles on one core.

The full matrix of the issue (2020 real plate and reference plates 0-2; 10/25/50/100 particles; L, Z, ring;
10 seeds; 1,500 plays)::

    .venv/bin/python benchmarks/assembly.py --plates real2020,ref0,ref1,ref2 --particles 10,25,50,100 \\
        --shapes letter_l,letter_z,ring --seeds 0-9 --max-plays 1500 --jobs 2

Subsets: ``--plates``, ``--particles``, ``--shapes``, ``--seeds`` (``0-9`` or ``0,3``), ``--max-plays``.
``--csv FILE`` appends every run as it finishes (a re-run skips the cases already there), ``--markdown FILE``
writes the tables.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import numpy as np

SHARED = Path(__file__).resolve().parents[2] / "shared" / "real_plates"
FIELDS = ("plate", "particles", "shape", "seed", "controller", "final_rms_mm", "within_1mm_fraction", "dropped",
          "lost", "plays_to_1mm", "plan_ms_median", "plan_ms_mean", "plan_cpu_ms_median", "plays", "wall_s")


def load_plate(name: str):
    """``real2020`` (the lab's 2020 maps, from ../shared/real_plates) or ``refN`` (reference plate of seed N)."""
    if name == "real2020":
        from chladni_models.plates.matlab import read_mat_maps

        path = SHARED / "maps-2020-5.mat"
        if not path.exists():
            raise SystemExit(f"{path}: missing (the 2020 real plate lives outside the repository)")
        return read_mat_maps(path)
    if name.startswith("ref") and name[3:].isdigit():
        from chladni_models.plates.reference import reference_plate

        return reference_plate(int(name[3:]))
    raise SystemExit(f"unknown plate {name!r}: use real2020 or refN")


_PLATES: dict = {}


def run_case(case: tuple) -> list[dict]:
    """Both controllers on one (plate, particles, shape, seed, max_plays, planner options); one row each."""
    import logging

    from threadpoolctl import threadpool_limits

    from chladni_models.assembly import assembly_summary, run_assembly

    logging.getLogger("chladni_models").setLevel(logging.WARNING)
    plate_name, n, shape, seed, max_plays, options = case
    if plate_name not in _PLATES:
        _PLATES[plate_name] = load_plate(plate_name)
    rows = []
    with threadpool_limits(1):
        for controller in ("acoshape", "planner"):
            t0 = time.perf_counter()
            run = run_assembly(_PLATES[plate_name], shape, n, controller=controller, max_plays=max_plays, seed=seed,
                               options=options if controller == "planner" else None)
            s = assembly_summary(run)
            rows.append({"plate": plate_name, "particles": n, "shape": shape, "seed": seed, "controller": controller,
                         **{k: s[k] for k in FIELDS if k in s}, "wall_s": round(time.perf_counter() - t0, 2)})
    return rows


def timing(plate_name: str, n: int, shape: str, options: dict, plays: int = 40) -> int:
    """Planning time per play of both controllers in this process, one thread: CPU time (what one core of its
    own would take) and wall time (inflated on a shared machine)."""
    from threadpoolctl import threadpool_limits

    from chladni_models.assembly import run_assembly

    plate = load_plate(plate_name)
    with threadpool_limits(1):
        for controller in ("acoshape", "planner"):
            r = run_assembly(plate, shape, n, controller=controller, max_plays=plays, seed=0,
                             options=options if controller == "planner" else None).result
            print(f"{controller}: {n} particles, {plays} plays on {plate_name}: planning CPU time per play median "
                  f"{np.median(r.plan_cpu_ms):.1f} ms (mean {np.mean(r.plan_cpu_ms):.1f}, "
                  f"max {r.plan_cpu_ms.max():.1f}); wall median {np.median(r.plan_ms):.1f} ms")
    return 0


def seeds_arg(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        if "-" in part:
            a, b = part.split("-")
            out.extend(range(int(a), int(b) + 1))
        elif part:
            out.append(int(part))
    return out


def _median(values: list[float]) -> float:
    return float(np.median(values)) if values else float("nan")


def tables(rows: list[dict], max_plays: int) -> tuple[str, list[str]]:
    """The markdown table per particle count and controller, and the goal checks (lines)."""
    lines = ["| particles | controller | runs | final RMS (mm), median [IQR] | within 1 mm | dropped (total) | "
             "lost (total) | reached 1 mm | plays to 1 mm, median | planning ms/play, median |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    checks = []
    for n in sorted({r["particles"] for r in rows}):
        stats = {}
        for controller in ("acoshape", "planner"):
            sel = [r for r in rows if r["particles"] == n and r["controller"] == controller]
            if not sel:
                continue
            rms = [float(r["final_rms_mm"]) for r in sel]
            plays = [float(max_plays if r["plays_to_1mm"] in (None, "") else r["plays_to_1mm"]) for r in sel]
            reached = sum(r["plays_to_1mm"] not in (None, "") for r in sel)
            st = {"rms": _median(rms), "plays": _median(plays), "dropped": sum(int(r["dropped"]) for r in sel),
                  "lost": sum(int(r["lost"]) for r in sel), "ms": _median([float(r["plan_ms_median"]) for r in sel])}
            stats[controller] = st
            q1, q3 = np.percentile(rms, [25, 75])
            plays_text = f"{st['plays']:.0f}" if reached * 2 > len(sel) else f">= {st['plays']:.0f} (censored)"
            lines.append(f"| {n} | {controller} | {len(sel)} | {st['rms']:.2f} [{q1:.2f}-{q3:.2f}] | "
                         f"{_median([float(r['within_1mm_fraction']) for r in sel]):.0%} | {st['dropped']} | "
                         f"{st['lost']} | {reached}/{len(sel)} | {plays_text} | {st['ms']:.1f} |")
        if len(stats) == 2:
            b, p = stats["acoshape"], stats["planner"]
            checks.append(f"{n} particles: final RMS {p['rms']:.2f} vs {b['rms']:.2f} mm "
                          f"(ratio {p['rms'] / b['rms']:.2f}, "
                          f"goal <= 0.5: {'holds' if p['rms'] <= 0.5 * b['rms'] else 'fails'}); plays to 1 mm "
                          f"{p['plays']:.0f} vs {b['plays']:.0f} (ratio {p['plays'] / b['plays']:.2f}, goal <= 0.5: "
                          f"{'holds' if p['plays'] <= 0.5 * b['plays'] else 'fails'}); dropped {p['dropped']} vs "
                          f"{b['dropped']} ({'holds' if p['dropped'] <= b['dropped'] else 'fails'})"
                          + (f"; planning {p['ms']:.1f} ms/play (goal <= 100: "
                             f"{'holds' if p['ms'] <= 100 else 'fails'})" if n == 100 else ""))
    return "\n".join(lines), checks


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--plates", default="real2020,ref0,ref1,ref2")
    parser.add_argument("--particles", default="10,25,50,100")
    parser.add_argument("--shapes", default="letter_l,letter_z,ring")
    parser.add_argument("--seeds", type=seeds_arg, default=seeds_arg("0-9"))
    parser.add_argument("--max-plays", type=int, default=1500)
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--planner-options", type=json.loads, default={},
                        help="JSON keyword arguments of AssemblyPlanner (e.g. '{\"depth\": 3}')")
    parser.add_argument("--csv", help="append each run here as it finishes; cases already there are skipped")
    parser.add_argument("--markdown", help="write the tables and checks here")
    parser.add_argument("--timing", type=int, metavar="N",
                        help="instead: the planning time per play of both controllers for N particles (40 plays "
                             "each, on the first plate and shape, one process), CPU and wall time")
    args = parser.parse_args(argv)
    if args.timing:
        return timing(args.plates.split(",")[0], args.timing, args.shapes.split(",")[0], args.planner_options)

    from tqdm import tqdm

    from chladni_models.core.workers import process_pool

    cases = [(pl, int(n), sh, s, args.max_plays, args.planner_options) for pl in args.plates.split(",")
             for n in args.particles.split(",") for sh in args.shapes.split(",") for s in args.seeds]
    rows: list[dict] = []
    if args.csv and Path(args.csv).exists():
        with open(args.csv, newline="") as fh:
            rows = [r for r in csv.DictReader(fh) if int(r["plays"]) == args.max_plays]
        for r in rows:
            # Read back as strings; the new rows are ints, and the tables sort and compare the two together.
            r["particles"], r["seed"] = int(r["particles"]), int(r["seed"])
        done = {(r["plate"], int(r["particles"]), r["shape"], int(r["seed"])) for r in rows}
        cases = [c for c in cases if c[:4] not in done]
    # The largest cases first, so the two workers finish together.
    cases.sort(key=lambda c: -c[1])
    t0 = time.perf_counter()
    writer = None
    fh = open(args.csv, "a", newline="") if args.csv else None
    try:
        if fh is not None:
            writer = csv.DictWriter(fh, fieldnames=FIELDS)
            if fh.tell() == 0:
                writer.writeheader()
        with process_pool(max(1, args.jobs), "spawn") as pool:
            for case_rows in tqdm(pool.imap_unordered(run_case, cases), total=len(cases), disable=None,
                                  desc="assembly cases"):
                rows.extend(case_rows)
                if writer is not None:
                    writer.writerows(case_rows)
                    fh.flush()
    finally:
        if fh is not None:
            fh.close()
    for r in rows:
        r["plays_to_1mm"] = None if r["plays_to_1mm"] in (None, "") else int(float(r["plays_to_1mm"]))
    table, checks = tables(rows, args.max_plays)
    wall = time.perf_counter() - t0
    text = (f"{len({(r['plate'], r['particles'], r['shape'], r['seed']) for r in rows})} cases, "
            f"{args.max_plays} plays, plates {args.plates}, shapes {args.shapes}, seeds "
            f"{','.join(map(str, args.seeds))}; {wall:.0f} s on {args.jobs} worker(s)\n\n{table}\n\n"
            + "\n".join(f"- {c}" for c in checks) + "\n")
    print(text)
    if args.markdown:
        Path(args.markdown).write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
