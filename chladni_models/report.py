"""The evaluation report of a training run: PNG figures, ``metrics.json`` and one self-contained HTML page.

Figures follow the lab's paper: the plate's fields as a quiver grid (Fig. 7), Q-value maps of one note after
several episodes (Fig. 4a), delta_Q (Fig. 4b) and the greedy 60-step return (Fig. 4c) against episodes,
trajectories of the policy after several episodes (Fig. 5), and a table against the reference controllers.
Images are embedded in the HTML as base64, so ``index.html`` opens on its own.
"""

from __future__ import annotations

import base64
import html
import json
import logging
import os
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from .fileio import atomic_path, json_safe
from .task import EVAL_MAX_PLAYS

__all__ = ["write_report"]

logger = logging.getLogger(__name__)


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, path: Path) -> Path:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight", format="png")
    _plt().close(fig)
    return path


def _learning_curves(log: pd.DataFrame, out: Path) -> list[Path]:
    plt = _plt()
    paths = []
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.semilogy(log["episode"], log["delta_q"].clip(lower=1e-12), lw=1)
    ax.set(xlabel="episode", ylabel="delta_Q (RMS change of Q)", title="Convergence of Q (Fig. 4b)")
    paths.append(_save(fig, out / "delta_q.png"))
    ev = log.dropna(subset=["eval_return_60"])
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.plot(ev["episode"], ev["eval_return_60"], "o-", label="greedy 60-play return (mm)")
    ax.set(xlabel="episode", ylabel="return over 60 plays, mm", title="60-play return (Fig. 4c)")
    ax2 = ax.twinx()
    ax2.plot(ev["episode"], 100 * ev["eval_success_rate"], "s--", color="tab:green", label="success %")
    ax2.set_ylabel("greedy success, %")
    ax2.set_ylim(-5, 105)
    paths.append(_save(fig, out / "return_60.png"))
    return paths


def _q_maps(learner: Any, snapshots: dict[int, Any], note: int, plate_size_mm: tuple[float, float],
            out: Path) -> Path | None:
    plt = _plt()
    episodes = [e for e in (10, 50, 100, 150, 200) if e in snapshots] or sorted(snapshots)[-5:]
    if not episodes or learner.task.n_particles != 1:
        return None
    w, h = plate_size_mm
    gx, gy = np.meshgrid(np.linspace(0, w, 51), np.linspace(0, h, 51))
    xy = np.stack([gx.ravel(), gy.ravel()], -1)[:, None, :]
    fig, axes = plt.subplots(1, len(episodes), figsize=(3 * len(episodes), 3), squeeze=False)
    for ax, ep in zip(axes[0], episodes, strict=True):
        learner.load_state_dict(snapshots[ep])
        q = learner.q_values(xy)[:, note].reshape(gx.shape)
        im = ax.imshow(q, extent=(0, w, h, 0), cmap="viridis")
        ax.set_title(f"after {ep} episodes")
        fig.colorbar(im, ax=ax, shrink=0.8)
    fig.suptitle(f"Q of note {note} over the plate (Fig. 4a)")
    return _save(fig, out / "q_maps.png")


def _trajectories(learner: Any, snapshots: dict[int, Any], final_state: Any, env: Any, max_plays: int,
                  plate_size_mm: tuple[float, float], out: Path, seed: int) -> Path:
    from .learning import run_episode

    plt = _plt()
    picks = [e for e in (10, 50, 200) if e in snapshots]
    states = [(f"after {e} episodes", snapshots[e]) for e in picks] + [("final policy", final_state)]
    fig, ax = plt.subplots(figsize=(5, 5))
    task = learner.task
    for k, (label, state) in enumerate(states):
        learner.load_state_dict(state)
        batch, ok = run_episode(env, lambda xy: learner.act(xy, explore=False), task, max_plays, seed=seed + k)
        xy = np.concatenate([batch.state_mm, batch.next_state_mm[-1:]])
        for p in range(task.n_particles):
            ax.plot(xy[:, p, 0], xy[:, p, 1], lw=1, label=f"{label}: {len(batch)} plays"
                    f"{' (arrived)' if ok else ''}" if p == 0 else None, color=f"C{k}")
    target = np.asarray(task.target_mm).reshape(-1, 2)
    for p, (tx, ty) in enumerate(target):
        ax.add_patch(plt.Circle((tx, ty), task.tolerance_mm, fill=False, color="k"))
        ax.plot(tx, ty, "k+", label="target" if p == 0 else None)
    ax.set(xlim=(0, plate_size_mm[0]), ylim=(plate_size_mm[1], 0), aspect="equal", xlabel="x, mm",
           ylabel="y, mm (down)", title="Greedy trajectories (Fig. 5)")
    ax.legend(fontsize=7, loc="lower left")
    learner.load_state_dict(final_state)
    return _save(fig, out / "trajectories.png")


def _img(path: Path) -> str:
    data = base64.b64encode(path.read_bytes()).decode()
    return f'<img alt="{html.escape(path.stem)}" src="data:image/png;base64,{data}" style="max-width:100%">'


def _table(evaluation: dict[str, Any]) -> str:
    rows = [(f"learnt policy ({evaluation['algo']}, {evaluation['episodes']} episodes)", evaluation),
            *evaluation.get("baselines", {}).items()]

    def fmt(v: Any, pct: bool = False) -> str:
        if v is None or (isinstance(v, float) and v != v):
            return "-"
        return f"{100 * v:.0f} %" if pct else f"{v:.1f}"

    body = "".join(f"<tr><td>{html.escape(name)}</td><td>{fmt(s['success_rate'], True)}</td>"
                   f"<td>{fmt(s['median_plays'])}</td><td>{fmt(s['plays_q25'])}-{fmt(s['plays_q75'])}</td>"
                   f"<td>{fmt(s['return_60'])}</td></tr>" for name, s in rows)
    return ("<table><tr><th>controller</th><th>success</th><th>median plays</th><th>quartiles</th>"
            f"<th>return over 60 plays (mm)</th></tr>{body}</table>")


def write_report(run_dir: str | os.PathLike[str], model_path: str | os.PathLike[str], out_dir: str | os.PathLike[str],
                 evaluation: dict[str, Any], truth_path: str | os.PathLike[str] | None = None, rollouts: int = 20,
                 seed: int = 0, note: int | None = None) -> Path:
    """Write ``out_dir/index.html`` with its PNGs and ``metrics.json``; returns the HTML path.

    Parameters
    ----------
    run_dir : path
        Output folder of ``chladni train``.
    model_path : path
        Plate model of the simulator (the fields shown and the environment of the rollouts).
    out_dir : path
        Report folder (created).
    truth_path : path, optional
        Ground-truth plate: adds the fit quality of ``model_path`` against it.
    evaluation : dict
        The document of ``chladni evaluate`` for this run (policy and controllers), shown as the table.
    rollouts, seed : int
        Evaluation rollouts behind ``evaluation`` (for the caption) and the seed of the trajectory rollouts.
    note : int, optional
        Note of the Q maps (default: the note the final policy plays most at the start).
    """
    import gymnasium
    import torch

    from . import envs  # noqa: F401  (registers the environment)
    from .compare import compare_models
    from .fileio import read_parquet_table
    from .plate_model import PlateModel
    from .plotting import plot_fields
    from .policy import load_policy

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    learner, doc = load_policy(run_dir)
    final_state = learner.state_dict()
    model = PlateModel.read(model_path)
    log, _ = read_parquet_table(Path(run_dir) / "learning_log.parquet", required=["episode", "delta_q"],
                                what="learning log")
    snap_path = Path(run_dir) / "q_snapshots.pt"
    snapshots = torch.load(snap_path, weights_only=True) if snap_path.exists() else {}
    figures = {"fields": plot_fields(model, out / "fields.png", title="Mean displacement per note (Fig. 7)")}
    figures["delta_q"], figures["return_60"] = _learning_curves(log, out)
    env_doc = doc["env"]
    env = gymnasium.make("chladni/PlateManipulation-v0", model=model, start=env_doc["start"],
                         target=env_doc["target"], tolerance_mm=env_doc["tolerance_mm"], start_mode="fixed",
                         max_episode_steps=EVAL_MAX_PLAYS)
    if note is None:
        start = np.asarray(env_doc["start"], float).reshape(1, -1, 2)
        note = int(np.argmax(learner.q_values(start)[0]))
    qmap = _q_maps(learner, snapshots, note, model.plate_size_mm, out)
    learner.load_state_dict(final_state)
    if qmap:
        figures["q_maps"] = qmap
    figures["trajectories"] = _trajectories(learner, snapshots, final_state, env, EVAL_MAX_PLAYS,
                                            model.plate_size_mm, out, seed)
    metrics: dict[str, Any] = {"evaluation": evaluation, "q_map_note": note,
                               "episodes": int(log["episode"].max()), "transitions": int(log["n_transitions"].max())}
    fit_html = ""
    if truth_path is not None:
        truth = PlateModel.read(truth_path)
        cmp = compare_models(model, truth, inner_fraction=0.8)
        metrics["fit_vs_truth"] = {k: cmp[k] for k in ("median_relative_rmse", "p90_relative_rmse",
                                                      "median_noise_std_ratio")}
        fit_html = ("<h2>Fit quality against the truth</h2><p>" + ", ".join(
            f"{k.replace('_', ' ')}: {v:.3f}" for k, v in metrics["fit_vs_truth"].items()) + "</p>")
    with atomic_path(out / "metrics.json") as tmp:
        tmp.write_text(json.dumps(json_safe(metrics), indent=2) + "\n")
    task = learner.task
    title = html.escape(str(run_dir))
    max_plays = evaluation.get("max_plays", EVAL_MAX_PLAYS)
    page = f"""<!DOCTYPE html><html><head><meta charset="utf-8"><title>chladni report: {title}</title>
<style>body{{font-family:sans-serif;max-width:1100px;margin:auto;padding:1em}} table{{border-collapse:collapse}}
td,th{{border:1px solid #ccc;padding:4px 8px}}</style></head><body>
<h1>Acoustic manipulation: learnt controller report</h1>
<p>Run <code>{html.escape(str(run_dir))}</code>: {html.escape(doc['algo'])}, {doc['episodes']} training episodes
({metrics['transitions']} transitions), seed {doc['seed']}. Task: start {env_doc['start']} mm, target
{np.asarray(task.target_mm).tolist()} mm, tolerance {task.tolerance_mm} mm. Plate model
<code>{html.escape(str(model_path))}</code>.</p>
<h2>Against the reference controllers ({rollouts} rollouts, at most {max_plays} plays)</h2>{_table(evaluation)}
{fit_html}
<h2>Learning</h2>{_img(figures['delta_q'])}{_img(figures['return_60'])}
{('<h2>Q-value maps</h2>' + _img(figures['q_maps'])) if 'q_maps' in figures else ''}
<h2>Trajectories</h2>{_img(figures['trajectories'])}
<h2>The plate's fields</h2>{_img(figures['fields'])}
</body></html>
"""
    path = out / "index.html"
    with atomic_path(path) as tmp:
        tmp.write_text(page)
    return path
