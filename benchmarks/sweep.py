"""Sweep benchmark: a sweep of small cells on a local Dask cluster of 1 and of 2 workers, and the engine's overhead
per cell beside the cell's own time.

    .venv/bin/python benchmarks/sweep.py                        # 20 cells, 1 and 2 workers, 2 repeats each
    .venv/bin/python benchmarks/sweep.py --cells 20 --episodes 10 --repeats 3

Each cell is the one-particle task ((10, 10) -> (40, 10) mm) on reference plate 0, nfq, --episodes episodes,
its own seed, evaluated by --rollouts greedy rollouts beside the greedy controller. The runs alternate between 1
and 2 workers (1, 2, 1, 2, ...) so that a change of the machine's load falls on both. Per run:

- wall: from the first submission to the last result (the cluster's start and stop not included);
- busy: the sum over cells of the cell's own time (training + evaluation, measured inside the cell);
- overhead per cell: (wall x workers - busy) / cells, the time a worker spends per cell outside it (scheduling,
  sending the cell and its row, the results table rewritten after each cell, the wait for the last cell);
- CPU share: the cells' CPU seconds over their wall seconds (below 100 % when a worker waits for a core: the
  machine is busy with other work);
- dispatch gap: the median time between a cell's end and the start of the next cell on the same worker (the
  engine's steady-state cost per cell: the result sent back, the next cell sent and started);
- delivery: the median time from a cell's end on its worker to its row in the driver (submission to result is
  queue wait + the cell + this).

The load average before and after is printed: the machine may be shared.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

SWEEP = """
name = "scaling"
algorithms = ["nfq"]
episodes = [{episodes}]
seeds = {seeds}

[plates]
ref0 = {{ model = "ref0.parquet" }}

[tasks.one]
start = [[10, 10]]
target = [[40, 10]]

[training]
eval_every = 0
checkpoint_every = 0

[evaluation]
rollouts = {rollouts}
baselines = ["greedy"]
"""


def _run(sweep_file: Path, out: Path, workers: int) -> dict:
    import pandas as pd

    from chladni_models.sweep import read_sweep, run_sweep

    t0 = time.perf_counter()
    outcome = run_sweep(read_sweep(sweep_file), out, workers=workers)
    total = time.perf_counter() - t0
    table = pd.read_parquet(outcome.table)
    assert (table["status"] == "ok").all(), table["error"].tolist()
    busy = float(table["cell_s"].sum())
    gaps = []
    for _, rows in table.sort_values("started_unix").groupby("worker"):
        starts, ends = rows["started_unix"].to_numpy(), rows["finished_unix"].to_numpy()
        gaps += list(starts[1:] - ends[:-1])
    return {"workers": workers, "wall_s": outcome.wall_s, "total_s": total, "busy_s": busy,
            "cell_s": float(table["cell_s"].median()), "cpu_share": float(table["cpu_s"].sum()) / busy,
            "overhead_s": (outcome.wall_s * workers - busy) / len(table),
            "gap_s": statistics.median(gaps) if gaps else float("nan"),
            "delivery_s": float((table["received_unix"] - table["finished_unix"]).median()), "table": table}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cells", type=int, default=20)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--rollouts", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()
    from chladni_models.plates.reference import reference_plate

    folder = Path(tempfile.mkdtemp(prefix="chladni-sweep-bench-"))
    reference_plate(0).write(folder / "ref0.parquet")
    sweep_file = folder / "scaling.toml"
    sweep_file.write_text(SWEEP.format(episodes=args.episodes, seeds=list(range(args.cells)), rollouts=args.rollouts))
    print(f"load average before: {', '.join(f'{v:.2f}' for v in os.getloadavg())} on {os.cpu_count()} cores")
    runs = []
    for repeat in range(args.repeats):
        for workers in (1, 2):
            result = _run(sweep_file, folder / f"out-{workers}-{repeat}", workers)
            runs.append(result)
            print(f"  run {repeat + 1}, {workers} worker(s): wall {result['wall_s']:.1f} s (with the cluster's start "
                  f"and stop {result['total_s']:.1f} s), cells {result['busy_s']:.1f} s in all, median cell "
                  f"{result['cell_s']:.2f} s ({result['cpu_share']:.0%} of it on a core), overhead "
                  f"{result['overhead_s']:.3f} s per cell, dispatch gap "
                  f"{result['gap_s'] * 1000:.0f} ms, delivery {result['delivery_s'] * 1000:.0f} ms", flush=True)
    print(f"load average after: {', '.join(f'{v:.2f}' for v in os.getloadavg())}")
    first = runs[0]["table"].set_index("cell")
    numbers = ["success_rate", "median_plays", "return_60", "transitions", "policy_sha256", "evaluation_sha256"]
    same = all(r["table"].set_index("cell")[numbers].equals(first[numbers]) for r in runs[1:])
    print(f"\nthe same numbers per cell in every run: {same}")
    print(f"\n{args.cells} cells (nfq, {args.episodes} episodes, {args.rollouts} greedy rollouts each), "
          f"{args.repeats} repeat(s):\n")
    print("| workers | wall s (runs) | speed-up | median cell s | CPU share | overhead per cell s | dispatch gap ms "
          "| delivery ms |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    by = {w: [r for r in runs if r["workers"] == w] for w in (1, 2)}
    best1 = min(r["wall_s"] for r in by[1])
    for w in (1, 2):
        walls = [r["wall_s"] for r in by[w]]
        pairs = [a["wall_s"] / b["wall_s"] for a, b in zip(by[1], by[2], strict=True)] if w == 2 else []
        speedup = (f"{best1 / min(walls):.2f} (best runs); per repeat {', '.join(f'{p:.2f}' for p in pairs)}"
                   if w == 2 else "1")
        print(f"| {w} | {', '.join(f'{v:.1f}' for v in walls)} | {speedup} | "
              f"{statistics.median(r['cell_s'] for r in by[w]):.2f} | "
              f"{statistics.median(r['cpu_share'] for r in by[w]):.0%} | "
              f"{statistics.median(r['overhead_s'] for r in by[w]):.3f} | "
              f"{statistics.median(r['gap_s'] for r in by[w]) * 1000:.0f} | "
              f"{statistics.median(r['delivery_s'] for r in by[w]) * 1000:.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
