"""Rig benchmark: the closed loop on the virtual rig beside pure simulation, its latency, and tracking over 1,000 plays.

The virtual rig's plate is the lab's 2020 real plate model (``../shared/real_plates/maps-2020-5.mat``, imported as
``chladni import-mat`` does), drawn by the synthetic camera (realistic look) at --frame-px (1024) and tracked by the
live tracker; the controller sees only the tracked positions.

1. ``policy``: a policy trained in simulation on the same model (``chladni train``, --run or trained here) on the
   paper's task (start (10, 10) mm, target (40, 10) mm, tolerance 1.5 mm): --runs closed-loop runs on the virtual
   rig beside the same number of rollouts in pure simulation (``PlateEnv(model=...)``, the same seeds).
   ``policy3`` (needs --run3): the same for a three-particle policy trained in simulation on the real plate
   (``chladni train --start "15,15;15,25;15,35" --target "35,15;35,25;35,35" --tolerance-mm 2``, e.g. a cell
   of ``benchmarks/sweeps/three_particles.toml``), on its own task (policy.json); --run3 may be repeated.
2. ``greedy3``: the greedy controller on three particles ((10, 10), (10, 25), (10, 40) -> (40, 10), (40, 25),
   (40, 40)), on the rig and in simulation (greedy knows the model: the rig's tracking is all that differs).
3. ``latency``: the loop's latency, frame grabbed -> note chosen (the tracker in its window, the environment's step,
   the chooser), for 1, 3 and 10 particles, in wall time, in the thread's CPU time (its cost on one core) and, of
   the wall time, the part the thread waited for a CPU while other processes ran (``CameraRig.wait_latencies_ms``);
   wall less that wait is the loop's own time (see ``latency_summary``). The virtual camera draws each frame in
   the loop's thread before the frame's time is taken (as a real camera's driver delivers a finished frame), so
   the drawing is in none of the figures.
4. ``plays``: --plays plays of greedy on three particles from random starts, counting tracking losses (a particle
   the tracker lost while the virtual plate still holds it) and the tracking error against the plate's truth.
5. ``gap`` (needs --truth, --fitted and --fitted-samples: the demo's truth plate, the model ``chladni fit-video``
   fitted from the demo recording and its samples): the sim-to-real gap. The virtual rig's plate is the truth; the
   greedy controller and a policy trained (``chladni train``) on the fitted model run on it, beside greedy on the
   truth and the policy in simulation on its own (fitted) model. Then the rig sessions' own footage is tracked
   (``chladni fit-video --samples-out``), refitted together with the demo's samples (``chladni fit``), and greedy
   and a policy retrained on the refit run on the rig again.
6. ``train``: the model-free learner on the virtual rig, as ``chladni train --rig`` runs it: ``learning.loop.train``
   on ``PlateEnv(rig=open_rig(...), start_mode="box")``, nfq, 20 episodes of at most 110 plays, for seeds 0-4
   (frames of --train-frame-px, 512 by default: 10,000 plays at 1024 px did not fit the session), then its greedy
   policy in 100 simulated rollouts and 5 runs on the rig; the seeds of --resume-seeds (0) are also interrupted
   after 10 episodes and resumed on a new rig from the checkpoint, and must give the same learning log and weights.
7. ``train-cli``: the same through the command, for the seeds of --resume-seeds: ``chladni train --rig`` (nfq, 20
   episodes, frames of --train-frame-px) left alone, its policy evaluated as in 6, and the same run stopped by
   SIGTERM after its checkpoint of episode 10 and continued with ``chladni train --resume RUN --rig``: the
   learning log and the weights must be the same.

    .venv/bin/python benchmarks/rig.py --run /tmp/run --out /tmp/bench_rig.json      # all four
    .venv/bin/python benchmarks/rig.py --parts latency,plays --frame-px 512             # a quick look
    .venv/bin/python benchmarks/rig.py --parts policy3 --run3 /tmp/three/cells/real_three_nfq_default_e5000_s0/run
    .venv/bin/python benchmarks/rig.py --parts gap --truth ref0.parquet --fitted demo_fit.parquet \
        --fitted-samples demo_samples.parquet

Prints one JSON document (and writes it to --out).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "real_plates"
START, TARGET = [(10.0, 10.0)], [(40.0, 10.0)]
START3, TARGET3 = [(10.0, 10.0), (10.0, 25.0), (10.0, 40.0)], [(40.0, 10.0), (40.0, 25.0), (40.0, 40.0)]


def rig_config(folder: Path, model: Path, frame_px: int):
    from chladni_models.rig import read_rig_config

    doc = json.loads((REPO / "docs" / "examples" / "virtual-rig.json").read_text())
    doc["camera"].pop("reference_plate")
    doc["camera"].update({"plate_model": str(model), "frame_px": frame_px})
    path = folder / "rig.json"
    path.write_text(json.dumps(doc))
    return read_rig_config(path)


def closed_loop(env, choose, runs: int, max_plays: int) -> dict:
    """``runs`` episodes of ``choose(xy) -> note`` in ``env`` (seeds 0..runs-1, the toolkit's episode loop,
    ``core.episodes.evaluate``): success and plays per episode."""
    from chladni_models.core.episodes import evaluate

    result = evaluate(env, choose, env.unwrapped.task, runs, max_plays, seed=0)
    ok = result.plays[result.success]
    return {"runs": runs, "success_rate": float(np.mean(result.success)),
            "median_plays": float(np.median(ok)) if ok.size else None,
            "mean_plays": float(np.mean(ok)) if ok.size else None, "plays": result.plays.tolist()}


def latency_summary(rig) -> dict:
    """The loop's latency (frame grabbed -> note chosen) over the rig's control plays, ms.

    ``wall``: the clock; ``cpu``: the loop thread's CPU time (its cost on one core); ``wait``: the time the thread
    waited for a CPU while other processes ran (Linux's schedstat); ``own`` = wall - wait, the loop's own wall
    time; ``other`` = wall - cpu - wait, what the thread spent neither running nor waiting for a CPU in this
    machine: sleeping, I/O or a lock (none for a loop that never blocks), or the virtual machine's CPU taken by
    its host ("steal", which neither clock of the guest counts).
    """
    wall, cpu = np.asarray(rig.latencies_ms), np.asarray(rig.cpu_latencies_ms)
    wait = np.asarray(rig.wait_latencies_ms)
    own, other = wall - wait, wall - cpu - wait
    out = {"plays": int(wall.size)}
    for name, values in (("wall", wall), ("cpu", cpu), ("wait", wait), ("own", own), ("other", other)):
        out.update({f"{name}_ms_median": float(np.median(values)), f"{name}_ms_p99": float(np.percentile(values, 99)),
                    f"{name}_ms_max": float(values.max())})
    out["plays_waiting_for_a_cpu"] = int((wait > 0.05).sum())
    return out


def on_rig(config, model, session: Path, start, target, choose_for, runs: int, max_plays: int,
           tolerance_mm: float = 1.5) -> tuple[dict, dict]:
    from chladni_models.rig import open_rig
    from chladni_models.simulation.env import PlateEnv

    with open_rig(config, session=session, plate_model=model) as rig:
        env = PlateEnv(rig=rig, start=start, target=target, tolerance_mm=tolerance_mm)
        result = closed_loop(env, choose_for(), runs, max_plays)
        return result, latency_summary(rig)


def policy_on_rig(run: Path, model, config, session: Path, runs: int, max_plays: int = 300,
                  particles: int | None = None) -> dict:
    """A policy trained in simulation: ``runs`` rollouts in simulation and closed-loop runs on the rig, same seeds.

    The task (start, target, tolerance) is the run's own (``policy.json``); the plate of both is ``model`` (the
    2020 real plate), and the run must have been trained on that plate: its model's mean fields must equal it.
    """
    from chladni_models.plates.model import PlateModel
    from chladni_models.runs.folder import RunFolder
    from chladni_models.simulation.env import PlateEnv

    folder = RunFolder(run)
    learner, task = folder.learner, folder.task
    start, target = task.start_mm.tolist(), task.target_mm.tolist()
    tolerance_mm = float(task.tolerance_mm)
    if particles is not None and len(start) != particles:
        raise SystemExit(f"{run}: a policy for {len(start)} particle(s), not {particles}")
    trained_on = PlateModel.read(folder.model_path())
    same_plate = all(np.array_equal(trained_on.fields[k], model.fields[k])
                     for k in ("dx_mm", "dy_mm", "std_x_mm", "std_y_mm"))
    if not same_plate:
        raise SystemExit(f"{run}: trained on {folder.model_name()}, not on the 2020 real plate")

    def choose_for():
        return lambda xy: learner.act(np.asarray(xy, float), explore=False)

    sim = closed_loop(PlateEnv(model=model, start=start, target=target, tolerance_mm=tolerance_mm), choose_for(),
                      runs, max_plays)
    t0 = time.perf_counter()
    rig, latency = on_rig(config, model, session, start, target, choose_for, runs, max_plays, tolerance_mm)
    ratio = (rig["mean_plays"] / sim["mean_plays"]) if rig["mean_plays"] and sim["mean_plays"] else None
    return {"run": str(run), "algo": folder.spec.algo, "episodes": folder.spec.episodes, "seed": folder.spec.seed,
            "start_mm": start, "target_mm": target, "tolerance_mm": tolerance_mm, "max_plays": max_plays,
            "simulation": sim, "virtual_rig": rig, "rig_mean_plays_over_simulation": ratio,
            "seeds_with_the_same_plays": int(sum(a == b for a, b in zip(sim["plays"], rig["plays"], strict=True))),
            "rig_s": round(time.perf_counter() - t0, 1), "latency": latency}


def chladni(*argv: str) -> None:
    """Run a ``chladni`` command in a subprocess (its own output to the log)."""
    subprocess.run([sys.executable, "-m", "pipelines", *map(str, argv)], check=True, cwd=REPO,
                   stdout=subprocess.DEVNULL)


def session_result(folder: Path, target, tolerance_mm: float) -> dict:
    """Success and plays per episode of a finished session, from its ``tracker.csv``."""
    log = pd.read_csv(folder / "tracker.csv")
    log = log[log["phase"] == "control"]
    success, plays = [], []
    for _, episode in log.groupby("episode"):
        last = episode[episode["play"] == episode["play"].max()]
        xy = last[["x_mm", "y_mm"]].to_numpy()
        success.append(bool(np.all(np.hypot(*(xy - np.asarray(target)).T) <= tolerance_mm)
                            and not last["lost"].any()))
        plays.append(int(episode["play"].nunique()))
    ok = np.asarray(plays)[np.asarray(success)]
    return {"runs": len(plays), "success_rate": float(np.mean(success)),
            "median_plays": float(np.median(ok)) if ok.size else None,
            "mean_plays": float(np.mean(ok)) if ok.size else None, "plays": plays, "from": "tracker.csv"}


def refit_model(demo_samples: Path, session_samples: list[Path]):
    """The demo's samples and the sessions' refitted together (``chladni fit``'s fitter and options).

    ``chladni fit`` refuses tables whose note tables differ, and they do in the amplitudes logged (the demo drew its
    own; the virtual rig played 0.5 full scale): the virtual plate's response does not depend on the amplitude,
    so the rows are pooled under the demo's note table.
    """
    from chladni_models.core.fileio import read_parquet_table
    from chladni_models.fitting.fitter import PlateFitter

    frame, meta = read_parquet_table(demo_samples)
    frames = [frame] + [pd.read_parquet(p) for p in session_samples]
    pooled = pd.concat(frames, ignore_index=True)
    return PlateFitter(span=0.01, grid=51, jobs=1).fit(pooled, meta).model_


def gap(args: argparse.Namespace, work: Path) -> dict:
    """The sim-to-real gap on the virtual rig whose plate is the demo's truth; see the module's notes."""
    from chladni_models.plates.model import PlateModel
    from chladni_models.runs.folder import load_policy
    from chladni_models.simulation.controllers import GreedyController
    from chladni_models.simulation.env import PlateEnv

    truth = PlateModel.read(args.truth)
    config = rig_config(work, Path(args.truth).resolve(), args.frame_px)
    out: dict = {"truth": args.truth, "fitted": args.fitted}

    def greedy_for(model):
        controller = GreedyController(model, TARGET)
        return lambda: (lambda xy: int(controller.act(np.asarray(xy)[None])[0]))

    def policy_for(model_path: Path, name: str):
        run = work / f"run-{name}"
        if not run.exists():  # a re-run with --work reuses what is done
            chladni("train", "--model", model_path, "--start", "10,10", "--target", "40,10", "--out", run, "--seed",
                    "0")
        learner, _ = load_policy(run)
        return lambda: (lambda xy: learner.act(np.asarray(xy, float), explore=False))

    def on_truth(name: str, choose_for) -> dict:
        session = work / f"s-gap-{name}"
        if session.exists():
            return session_result(session, TARGET, 1.5)
        result, latency = on_rig(config, truth, session, START, TARGET, choose_for, args.runs, 300)
        return {**result, "latency_cpu_ms_p99": latency["cpu_ms_p99"]}

    fitted_path = Path(args.fitted).resolve()
    fitted = PlateModel.read(fitted_path)
    out["greedy_on_truth"] = on_truth("greedy-truth", greedy_for(truth))
    out["greedy_on_fitted"] = on_truth("greedy-fitted", greedy_for(fitted))
    policy = policy_for(fitted_path, "fitted")
    out["policy_on_fitted_in_simulation"] = closed_loop(
        PlateEnv(model=fitted, start=START, target=TARGET, tolerance_mm=1.5), policy(), args.runs, 300)
    out["policy_on_fitted"] = on_truth("policy-fitted", policy)
    # Refit: the sessions' own footage (tracked as the lab's pairs) with the demo's samples.
    session_samples = []
    for name in ("greedy-fitted", "policy-fitted"):
        samples = work / f"samples-{name}.parquet"
        if not samples.exists():
            chladni("fit-video", work / f"s-gap-{name}", "--out", work / f"fit-{name}.parquet", "--samples-out",
                    samples, "--jobs", "1", "--min-samples", "1")
        session_samples.append(samples)
    refit_path = work / "refit.parquet"
    if not refit_path.exists():
        refit_model(Path(args.fitted_samples), session_samples).write(refit_path)
    refit = PlateModel.read(refit_path)
    out["refit_samples_added"] = int(sum(len(pd.read_parquet(p)) for p in session_samples))
    out["greedy_on_refit"] = on_truth("greedy-refit", greedy_for(refit))
    out["policy_on_refit"] = on_truth("policy-refit", policy_for(refit_path, "refit"))
    return out


def greedy_policy_results(learner, task, config, model, session: Path) -> dict:
    """A learner's greedy policy on the paper's task: 100 rollouts in simulation (``learning.loop.evaluate``, seeds
    from 1000) and 5 closed-loop runs on the rig of ``config``."""
    from chladni_models.core.episodes import evaluate
    from chladni_models.rig import open_rig
    from chladni_models.simulation.env import PlateEnv

    def act(xy):
        return learner.act(np.asarray(xy, float), explore=False)

    sim = evaluate(PlateEnv(model=model, start=START, target=TARGET, tolerance_mm=1.5), act, task, 100, 300,
                   1000).summary()
    with open_rig(config, session=session, plate_model=model) as rig:
        on_rig_eval = closed_loop(PlateEnv(rig=rig, start=START, target=TARGET, tolerance_mm=1.5), act, 5, 300)
    return {"simulated_success": sim.success_rate, "simulated_median_plays": sim.median_plays,
            "rig_success": on_rig_eval["success_rate"], "rig_median_plays": on_rig_eval["median_plays"]}


def train_on_rig(config, model, work: Path, seeds: tuple[int, ...] = (0, 1, 2, 3, 4),
                 resume_seeds: tuple[int, ...] = (0,)) -> dict:
    """The learner on the virtual rig for ``seeds``, and for ``resume_seeds`` an interrupted and resumed run; see the
    module's notes."""
    import copy

    import torch

    from chladni_models.core.task import Task
    from chladni_models.learning import config_from_dict
    from chladni_models.learning.loop import train
    from chladni_models.rig import open_rig
    from chladni_models.simulation.env import PlateEnv

    def run(seed: int, name: str, episodes: int = 20, resume=None, keep=None):
        with open_rig(config, session=work / f"s-train-{name}", plate_model=model) as rig:
            env = PlateEnv(rig=rig, start=START, target=TARGET, tolerance_mm=1.5, start_mode="box")
            task = Task.from_env(env, TARGET, 1.5, START)
            t0 = time.perf_counter()
            result = train(env, task, config_from_dict("nfq"), episodes=episodes, seed=seed, max_plays=110,
                           eval_every=0, checkpoint_every=10 if keep is not None else 0,
                           on_checkpoint=None if keep is None else (lambda s: keep.setdefault(s.episode,
                                                                                               copy.deepcopy(s))),
                           resume=resume)
            return result, task, rig.plays, time.perf_counter() - t0

    out: dict = {"seeds": {}}
    for seed in seeds:
        states: dict = {}
        result, task, plays, seconds = run(seed, str(seed), keep=states if seed in resume_seeds else None)

        row = out["seeds"][str(seed)] = {"training_plays": plays, "training_s": round(seconds, 1),
                                         **greedy_policy_results(result.learner, task, config, model,
                                                                 work / f"s-train-eval-{seed}")}
        if seed in resume_seeds:
            resumed, _, _, _ = run(seed, f"resumed-{seed}", resume=states[10])
            same_log = [tuple(r) for r in resumed.log] == [tuple(r) for r in result.log]
            a, b = result.learner.state_dict(), resumed.learner.state_dict()
            same_weights = all(torch.equal(torch.as_tensor(a[k]), torch.as_tensor(b[k])) for k in a)
            row["resumed_after_10_same_log"] = bool(same_log)
            row["resumed_after_10_same_weights"] = bool(same_weights)
    return out


def train_cli(config, model, model_path: Path, work: Path, seeds: tuple[int, ...]) -> dict:
    """``chladni train --rig`` itself, per seed: a run left alone, and the same run stopped by SIGTERM after its
    checkpoint of episode 10 and continued by ``chladni train --resume``; the two must be the same run."""
    import signal

    import torch

    from chladni_models.core.task import Task
    from chladni_models.runs.folder import load_policy

    rig_json = config.path
    options = ["--rig", rig_json, "--model", model_path, "--start", "10,10", "--target", "40,10", "--episodes", "20",
               "--eval-every", "0", "--checkpoint-every", "5", "-q"]

    def train(*argv) -> subprocess.Popen:
        return subprocess.Popen([sys.executable, "-m", "pipelines", "train", *map(str, argv)], cwd=REPO,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    def episodes_played(session: Path) -> int:
        try:
            return int(pd.read_csv(session / "tracker.csv", usecols=["episode"])["episode"].max()) + 1
        except (OSError, ValueError, pd.errors.EmptyDataError):
            return 0

    out: dict = {}
    for seed in seeds:
        whole, cut = work / f"cli-run-{seed}", work / f"cli-run-{seed}-resumed"
        t0 = time.perf_counter()
        if train(*options, "--seed", seed, "--out", whole, "--session", work / f"s-cli-{seed}").wait():
            raise SystemExit(f"chladni train --rig failed for seed {seed}")
        seconds = time.perf_counter() - t0
        session = work / f"s-cli-{seed}-cut"
        job = train(*options, "--seed", seed, "--out", cut, "--session", session)
        # Episode 12 under way: the checkpoint of episode 10 is on disk (checkpoints every 5 episodes).
        while job.poll() is None and episodes_played(session) < 13:
            time.sleep(0.2)
        job.send_signal(signal.SIGTERM)
        stopped_rc = job.wait()
        stopped_after = episodes_played(session)
        rc = train("--resume", cut, "--rig", rig_json, "--session", work / f"s-cli-{seed}-rest", "-q").wait()
        a = pd.read_parquet(whole / "learning_log.parquet")
        b = pd.read_parquet(cut / "learning_log.parquet") if rc == 0 else None
        wa = torch.load(whole / "policy.pt", weights_only=True)
        wb = torch.load(cut / "policy.pt", weights_only=True) if rc == 0 else {}
        learner, doc = load_policy(whole)
        out[str(seed)] = {"training_s": round(seconds, 1), "training_plays": int(a["plays"].sum()),
                          "training_episodes_successful": int(a["success"].sum()),
                          **greedy_policy_results(learner, Task.from_dict(doc["task"]), config, model,
                                                  work / f"s-cli-eval-{seed}"),
                          "stopped_rc": stopped_rc, "stopped_in_episode": stopped_after, "resumed_rc": rc,
                          "same_learning_log": bool(b is not None and a.equals(b)),
                          "same_weights": bool(wb and wa.keys() == wb.keys()
                                               and all(torch.equal(torch.as_tensor(wa[k]), torch.as_tensor(wb[k]))
                                                       for k in wa))}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", help="a policy trained by `chladni train` on the real plate (default: train one)")
    parser.add_argument("--run3", action="append", default=[],
                        help="policy3: a three-particle policy trained by `chladni train` on the real plate (repeat "
                             "for several seeds)")
    parser.add_argument("--parts", default="policy,greedy3,latency,plays")
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--plays", type=int, default=1000)
    parser.add_argument("--latency-plays", type=int, default=100, help="latency: plays per number of particles")
    parser.add_argument("--frame-px", type=int, default=1024)
    parser.add_argument("--truth", help="gap: the demo recording's truth plate")
    parser.add_argument("--fitted", help="gap: the model fitted from the demo recording")
    parser.add_argument("--fitted-samples", help="gap: the samples of the demo recording")
    parser.add_argument("--train-frame-px", type=int, default=512)
    parser.add_argument("--work", help="the working folder (default: a new one; an old one's finished parts are "
                                       "reused)")
    parser.add_argument("--train-seeds", default="0,1,2,3,4")
    parser.add_argument("--resume-seeds", default="0", help="train: the seeds also interrupted and resumed")
    parser.add_argument("--out", help="also write the JSON here")
    args = parser.parse_args()

    import cv2
    import torch

    from chladni_models.plates.matlab import read_mat_maps
    from chladni_models.simulation.controllers import GreedyController
    from chladni_models.simulation.env import PlateEnv

    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    parts = args.parts.split(",")
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="bench-rig-"))
    work.mkdir(parents=True, exist_ok=True)
    model = read_mat_maps(SHARED / "maps-2020-5.mat", plate_size_mm=50.0, mode_info=SHARED / "modeInfo.mat")
    model_path = work / "real2020.parquet"
    model.write(model_path)
    config = rig_config(work, model_path, args.frame_px)
    report: dict = {"plate": "2020 real plate (maps-2020-5.mat)", "frame_px": args.frame_px,
                    "train_frame_px": args.train_frame_px, "cpus": os.cpu_count(),
                    "load_average_1min": {"start": os.getloadavg()[0]}}

    def greedy_for(target):
        controller = GreedyController(model, target)
        return lambda: (lambda xy: int(controller.act(np.asarray(xy)[None])[0]))

    if "policy" in parts:
        run = args.run
        if run is None:
            run = str(work / "run")
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "pipelines", "train", "--model", str(model_path), "--start",
                            "10,10", "--target", "40,10", "--out", run, "--seed", "0"], check=True, cwd=REPO)
            report["train_s"] = round(time.perf_counter() - t0, 1)
        report["policy"] = policy_on_rig(Path(run), model, config, work / "s-policy", args.runs)
    if "policy3" in parts:
        if not args.run3:
            parser.error("policy3 needs --run3 RUN (a three-particle policy trained by `chladni train`)")
        report["policy3"] = {}
        for k, run in enumerate(args.run3):
            report["policy3"][run] = policy_on_rig(Path(run), model, config, work / f"s-policy3-{k}", args.runs,
                                                   particles=3)
    if "greedy3" in parts:
        sim = closed_loop(PlateEnv(model=model, start=START3, target=TARGET3, tolerance_mm=1.5),
                          greedy_for(TARGET3)(), args.runs, 300)
        rig, latency = on_rig(config, model, work / "s-greedy3", START3, TARGET3, greedy_for(TARGET3), args.runs, 300)
        report["greedy3"] = {"simulation": sim, "virtual_rig": rig, "latency": latency}
    if "latency" in parts:
        from chladni_models.rig import open_rig

        out = {}
        rng = np.random.default_rng(7)
        for p in (1, 3, 10):
            start = rng.uniform(12, 38, (p, 2))
            target = np.clip(start + np.array([8.0, 0.0]), 0, 50)
            choose = greedy_for(target)()
            with open_rig(config, session=work / f"s-latency-{p}", plate_model=model) as rig:
                env = PlateEnv(rig=rig, start=start.tolist(), target=target.tolist(), tolerance_mm=0.2)
                plays = 0
                while plays < args.latency_plays:
                    _, info = env.reset(seed=plays)
                    xy = info["positions_mm"]
                    for _ in range(25):
                        _, _, terminated, _, info = env.step(int(choose(xy)))
                        xy, plays = info["positions_mm"], plays + 1
                        if terminated:
                            break
                out[str(p)] = latency_summary(rig)
        report["latency"] = out
    if "plays" in parts:
        from chladni_models.rig import open_rig

        rng = np.random.default_rng(11)
        losses = errors = 0
        worst = 0.0
        fallen = 0
        with open_rig(config, session=work / "s-plays", plate_model=model) as rig:
            while rig.plays < args.plays:
                start = rng.uniform(10, 40, (3, 2))
                target = rng.uniform(10, 40, (3, 2))
                choose = greedy_for(target)()
                xy = rig.reset(start, rng)
                for _ in range(60):
                    xy, off = rig.play(choose(xy))
                    on = rig.plate.on_plate
                    state = rig.state
                    lost_but_there = state.lost & on
                    losses += int(lost_but_there.sum())
                    fallen += int((~on).sum())
                    if on.all():
                        err = float(np.abs(xy - rig.plate.xy_mm).max())
                        worst = max(worst, err)
                        errors += err > 0.1
                    if off.any() or rig.plays >= args.plays:
                        break
            report["plays"] = {"plays": rig.plays, "particles": 3, "tracking_losses": losses,
                               "particles_fallen_off": fallen, "plays_with_error_over_0.1_mm": int(errors),
                               "max_tracking_error_mm": worst, "latency": latency_summary(rig)}
    if "gap" in parts:
        report["gap"] = gap(args, work)
    if "train-cli" in parts:
        train_config = rig_config(work, model_path, args.train_frame_px)
        report["train_cli"] = train_cli(train_config, model, model_path, work,
                                        tuple(int(v) for v in args.resume_seeds.split(",") if v))
    if "train" in parts:
        report["train"] = train_on_rig(rig_config(work, model_path, args.train_frame_px), model, work,
                                       tuple(int(v) for v in args.train_seeds.split(",")),
                                       tuple(int(v) for v in args.resume_seeds.split(",") if v))
    report["load_average_1min"]["end"] = os.getloadavg()[0]
    text = json.dumps(report, indent=2)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")


if __name__ == "__main__":
    main()
