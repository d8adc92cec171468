"""The report's figures of a run: learning curves, trajectories, Q-value maps and the DP optimum (each after a
figure of the lab's paper where there is one), on the plate conventions of :mod:`chladni_models.plates.plotting`."""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from chladni_models.plates.model import PlateModel
from chladni_models.report.inputs import CONTROLLER_NAMES, CONTROLLER_STYLE, POLICY_COLOUR

__all__ = []


def _plt() -> Any:
    from chladni_models.plates.plotting import pyplot

    return pyplot()


def _legend_below(ax: Any) -> None:
    """The legend under the axes, clear of every curve (a legend inside covered the baselines' lines)."""
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=2, frameon=False)


def _save(fig: Any, path: Path) -> Path:
    from chladni_models.plates.plotting import save_figure

    return save_figure(fig, path, dpi=110, bbox_inches="tight")


def _mark_task(ax: Any, start: np.ndarray, target: np.ndarray, tolerance_mm: float, *, label: bool = True,
               colours: list[str] | None = None) -> None:
    """Start markers (circles) and targets (+ with the arrival circle) of every particle."""
    plt = _plt()
    for p, ((sx, sy), (tx, ty)) in enumerate(zip(start, target, strict=True)):
        colour = "black" if colours is None else colours[p]
        ax.plot(sx, sy, "o", ms=7, mfc="white", mec=colour, mew=1.5, zorder=5,
                label="start" if label and p == 0 else None)
        ax.add_patch(plt.Circle((tx, ty), tolerance_mm, fill=False, color=colour, lw=1.2, zorder=5))
        ax.plot(tx, ty, "+", ms=9, color=colour, mew=1.5, zorder=5,
                label=f"target (circle: {tolerance_mm:g} mm tolerance)" if label and p == 0 else None)


def _episode_axis(ax: Any, log: pd.DataFrame) -> None:
    """Training episodes on the x axis: whole numbers, over the episodes of the log."""
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    first, last = int(log["episode"].min()), int(log["episode"].max())
    pad = max(0.5, 0.03 * (last - first))
    ax.set_xlim(first - pad, last + pad)


def _baseline_lines(ax: Any, ev: Mapping[str, Any], key: str, scale: float = 1.0) -> None:
    """Horizontal lines of each reference controller's ``key`` in the evaluation (its style and name)."""
    for name, s in ev.get("baselines", {}).items():
        value = s.get(key)
        if value is None or not math.isfinite(value):
            continue
        ax.axhline(scale * value, lw=1.3, **CONTROLLER_STYLE[name],
                   label=f"{CONTROLLER_NAMES[name]} controller ({scale * value:.3g})")


def fig_delta_q(log: pd.DataFrame, diverged: dict[str, Any] | None, path: Path) -> Path:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3.6))
    dq = log["delta_q"].to_numpy(float)
    shown = np.where(np.isfinite(dq), np.clip(dq, 1e-12, None), np.nan)
    ax.semilogy(log["episode"], shown, lw=1, color=POLICY_COLOUR, label="delta_Q after each episode")
    ax.set(xlabel="training episode", ylabel="delta_Q: RMS change of Q\non fixed probe states (mm)",
           title="Convergence of Q (after Fig. 4b)")
    _episode_axis(ax, log)
    if diverged is not None:
        ax.axhline(diverged["limit"], color="tab:red", lw=1, ls="--", label="divergence limit")
        ax.axvline(diverged["episode"], color="tab:red", lw=1, alpha=0.6)
        ax.text(0.02, 0.95, f"diverged from episode {diverged['episode']}", transform=ax.transAxes, va="top",
                color="tab:red", fontweight="bold")
    ax.legend(fontsize=8, loc="upper right")
    ax.grid(alpha=0.3, which="both")
    return _save(fig, path)


def fig_return(log: pd.DataFrame, ev: Mapping[str, Any], eval_rollouts: int, path: Path) -> Path:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3.6))
    points = log.dropna(subset=["eval_return_60"])
    ax.plot(points["episode"], points["eval_return_60"], "o-", ms=3, lw=1, color=POLICY_COLOUR,
            label=f"learnt policy during training (mean of {eval_rollouts} rollouts)")
    _baseline_lines(ax, ev, "return_60")
    ax.set(xlabel="training episode", ylabel="return over the first 60 plays (mm)",
           title="Return of greedy rollouts from the start (after Fig. 4c)")
    _episode_axis(ax, log)
    _legend_below(ax)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def fig_success(log: pd.DataFrame, ev: Mapping[str, Any], eval_rollouts: int, path: Path) -> Path:
    from chladni_models.runs.evaluation import wilson_interval

    plt = _plt()
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 3.6), layout="constrained")
    points = log.dropna(subset=["eval_success_rate"])
    rate = points["eval_success_rate"].to_numpy(float)
    ci = np.array([wilson_interval(round(r * eval_rollouts), eval_rollouts) for r in rate]).reshape(-1, 2)
    a1.fill_between(points["episode"], 100 * ci[:, 0], 100 * ci[:, 1], color=POLICY_COLOUR, alpha=0.2, lw=0,
                    label="95 % Wilson interval")
    a1.plot(points["episode"], 100 * rate, "o-", ms=3, lw=1, color=POLICY_COLOUR,
            label=f"learnt policy ({eval_rollouts} rollouts each)")
    _baseline_lines(a1, ev, "success_rate", scale=100)
    a1.set(xlabel="training episode", ylabel="success rate (%)", ylim=(-3, 103),
           title="Success of greedy rollouts during training")
    _episode_axis(a1, log)
    _legend_below(a1)
    a1.grid(alpha=0.3)
    plays = log.dropna(subset=["eval_median_plays"])
    a2.plot(plays["episode"], plays["eval_median_plays"], "o-", ms=3, lw=1, color=POLICY_COLOUR,
            label="learnt policy (successful rollouts)")
    _baseline_lines(a2, ev, "median_plays")
    a2.set(xlabel="training episode", ylabel="median plays to the target", title="Plays to the target during "
           "training", ylim=(0, None))
    _episode_axis(a2, log)
    if plays.empty:
        a2.text(0.5, 0.5, "no successful rollout during training", transform=a2.transAxes, ha="center")
    _legend_below(a2)
    a2.grid(alpha=0.3)
    return _save(fig, path)


def policy_trajectory(learner: Any, state: Any, env: Any, max_plays: int, seed: int) -> tuple[np.ndarray, bool]:
    from chladni_models.learning import run_episode

    learner.load_state_dict(state)
    batch, ok = run_episode(env, lambda xy: learner.act(xy, explore=False), learner.task, max_plays, seed=seed)
    return np.concatenate([batch.state_mm, batch.next_state_mm[-1:]]), bool(ok)


def controller_trajectory(name: str, controller: Any, model: PlateModel, start: np.ndarray, target: np.ndarray,
                           tolerance: float, max_plays: int, seed: int) -> tuple[np.ndarray, bool]:
    from chladni_models.simulation.rollout import rollout
    from chladni_models.simulation.simulator import Simulator

    sim_seed, ctrl_seed = np.random.SeedSequence([seed, 99, len(name)]).spawn(2)
    res = rollout(Simulator(model, seed=np.random.default_rng(sim_seed)), controller, start[None].copy(), target,
                  tolerance, max_plays, rng=np.random.default_rng(ctrl_seed))
    return res.positions_mm[: int(res.plays[0]) + 1, 0], bool(res.success[0])


def _view(points: np.ndarray, plate_size_mm: tuple[float, float], margin_mm: float = 4.0
          ) -> tuple[float, float, float, float]:
    """The part of the plate around ``points`` (..., 2) mm, widened by ``margin_mm`` and clipped to the plate."""
    xy = np.asarray(points, float).reshape(-1, 2)
    xy = xy[np.isfinite(xy).all(1)]
    w, h = plate_size_mm
    lo = np.clip(xy.min(0) - margin_mm, 0, (w, h))
    hi = np.clip(xy.max(0) + margin_mm, 0, (w, h))
    return float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1])


def fig_trajectories(paths: list[tuple[str, str, np.ndarray, bool]], start: np.ndarray, target: np.ndarray,
                      tolerance: float, plate_size_mm: tuple[float, float], out: Path) -> Path:
    """One panel for one particle (a colour per policy, the controllers dashed); several particles: a panel per
    policy or controller, a colour per particle."""
    from chladni_models.plates.plotting import plate_axes

    plt = _plt()
    p = start.shape[0]
    view = _view(np.concatenate([start, target, *(xy.reshape(-1, 2) for *_, xy, _ in paths)]), plate_size_mm)
    if p == 1:
        x0, x1, y0, y1 = view
        width = 6.5
        fig, ax = plt.subplots(figsize=(width + 3.4, max(3.0, width * (y1 - y0) / (x1 - x0)) + 0.8),
                               layout="constrained")
        stages = [k for k in paths if k[0] == "policy"]
        shades = plt.get_cmap("Blues")(np.linspace(0.45, 1.0, len(stages)))
        k = 0
        for kind, label, xy, ok in paths:
            end = "arrived" if ok else "did not arrive"
            text = f"{label}: {len(xy) - 1} plays, {end}"
            if kind == "policy":
                ax.plot(xy[:, 0, 0], xy[:, 0, 1], lw=1.4, color=shades[k], label=text)
                k += 1
            else:
                ax.plot(xy[:, 0, 0], xy[:, 0, 1], lw=1.2, label=text, **CONTROLLER_STYLE[kind])
            if not ok:
                ax.plot(xy[-1, 0, 0], xy[-1, 0, 1], "x", ms=7, color="tab:red", zorder=6)
        _mark_task(ax, start, target, tolerance)
        plate_axes(ax, plate_size_mm, view_mm=view)
        ax.grid(alpha=0.25)
        ax.set_title("Greedy trajectories from the start (after Fig. 5)")
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0)
        return _save(fig, out)
    colours = [f"C{i % 10}" for i in range(p)]
    cols = min(3, len(paths))
    rows = math.ceil(len(paths) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.3 * cols, 4.4 * rows + 0.4), squeeze=False,
                             layout="constrained")
    for i, ax in enumerate(axes.ravel()):
        if i >= len(paths):
            ax.axis("off")
            continue
        kind, label, xy, ok = paths[i]
        for j in range(p):
            ax.plot(xy[:, j, 0], xy[:, j, 1], lw=1.2, color=colours[j], label=f"particle {j + 1}")
            if not ok and np.hypot(*(xy[-1, j] - target[j])) > tolerance:  # where a particle short of its target ended
                ax.plot(xy[-1, j, 0], xy[-1, j, 1], "x", ms=7, color="tab:red", zorder=6)
        _mark_task(ax, start, target, tolerance, label=False, colours=colours)
        plate_axes(ax, plate_size_mm, fontsize=8, view_mm=view)
        ax.grid(alpha=0.25)
        ax.set_title(f"{label}\n{len(xy) - 1} plays, {'arrived' if ok else 'did not arrive'}", fontsize=9)
    handles = axes[0, 0].get_legend_handles_labels()[0]
    marker = plt.Line2D([], [], marker="o", mfc="white", mec="k", ls="none", label="start")
    goal = plt.Line2D([], [], marker="+", color="k", ls="none", label=f"target ({tolerance:g} mm circle)")
    fig.legend(handles=[*handles, marker, goal], loc="lower center", ncol=p + 2, bbox_to_anchor=(0.5, -0.04))
    fig.suptitle("Greedy trajectories from the start, one colour per particle (after Fig. 5)")
    return _save(fig, out)


def fig_q_maps(learner: Any, states: list[tuple[str, Any]], note: int, notes: pd.DataFrame,
                start: np.ndarray, target: np.ndarray, tolerance: float, plate_size_mm: tuple[float, float],
                out: Path, status: Any) -> Path:
    from matplotlib.colors import Normalize

    from chladni_models.plates.plotting import note_label, plate_axes

    plt = _plt()
    w, h = plate_size_mm
    gx, gy = np.meshgrid(np.linspace(0, w, 61), np.linspace(0, h, 61))
    xy = np.stack([gx.ravel(), gy.ravel()], -1)[:, None, :]
    maps = []
    for label, state in states:
        status(f"Q map of {notes['name'].iloc[note]} {label}")
        learner.load_state_dict(state)
        maps.append(np.asarray(learner.q_values(xy), float)[:, note].reshape(gx.shape))
    stack = np.stack(maps)
    finite = stack[np.isfinite(stack)]
    bound = float(np.max(np.abs(finite))) if finite.size else 1.0
    norm = Normalize(vmin=-bound, vmax=bound) if finite.size and finite.min() < 0 < finite.max() else \
        Normalize(vmin=float(finite.min()) if finite.size else 0.0, vmax=float(finite.max()) if finite.size else 1.0)
    cmap = "RdBu_r" if norm.vmin < 0 < norm.vmax else "viridis"
    cols = min(3, len(states))
    rows = math.ceil(len(states) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols + 1.4, 3.7 * rows + 0.8), squeeze=False,
                             layout="constrained")
    image = None
    for i, ax in enumerate(axes.ravel()):
        if i >= len(states):
            ax.axis("off")
            continue
        image = ax.imshow(maps[i], extent=(0, w, h, 0), cmap=cmap, norm=norm, interpolation="nearest")
        _mark_task(ax, start, target, tolerance, label=i == 0)
        plate_axes(ax, plate_size_mm, ylabel=i % cols == 0, xlabel=i + cols >= len(states), fontsize=8)
        ax.set_title(states[i][0], fontsize=10)
    cbar = fig.colorbar(image, ax=axes.ravel().tolist(), shrink=0.8, pad=0.02)
    cbar.set_label(f"Q(position, {notes['name'].iloc[note]}) (mm), one scale for all panels")
    spare = axes.ravel()[-1] if len(states) < rows * cols else None
    handles, labels = axes[0, 0].get_legend_handles_labels()
    if spare is not None:
        spare.legend(handles, labels, loc="center", fontsize=9, frameon=False)
    else:
        fig.legend(handles, labels, loc="outside lower center", ncol=2, fontsize=8)
    fig.suptitle(f"Q of playing {note_label(notes, note, index=True)} at each position of the particle "
                 "(after Fig. 4a)")
    return _save(fig, out)


def fig_dp(dp: Any, trajectory: np.ndarray | None, start: np.ndarray, target: np.ndarray, tolerance: float,
            max_plays: int, plate_size_mm: tuple[float, float], out: Path) -> Path:
    from chladni_models.plates.plotting import plate_axes

    plt = _plt()
    value = np.asarray(dp.value, float)
    at_start = float(dp.value_at(start[0]))
    cap = float(max_plays)
    finite = value[np.isfinite(value)]
    if finite.size:
        cap = min(cap, max(float(np.percentile(finite, 90)), 2 * at_start if math.isfinite(at_start) else 0.0))
    fig, ax = plt.subplots(figsize=(7.2, 6), layout="constrained")
    w, h = plate_size_mm
    image = ax.imshow(np.clip(value, 0, cap), extent=(0, w, h, 0), cmap="magma_r", vmin=0, vmax=cap,
                      interpolation="nearest")
    levels = [v for v in (10, 25, 50, 100, 200) if v < cap]
    if levels:
        contours = ax.contour(dp.x_mm, dp.y_mm, value, levels=levels, colors="white", linewidths=0.7)
        ax.clabel(contours, fmt="%d plays", fontsize=7)
    if trajectory is not None:
        ax.plot(trajectory[:, 0, 0], trajectory[:, 0, 1], color="tab:cyan", lw=1.3,
                label=f"a DP rollout ({len(trajectory) - 1} plays)")
    _mark_task(ax, start, target, tolerance)
    plate_axes(ax, plate_size_mm)
    cbar = fig.colorbar(image, ax=ax, shrink=0.85, extend="max")
    cbar.set_label(f"expected plays to the target (DP optimum), capped at {cap:.0f}")
    ax.set_title(f"DP optimum: expected plays from each position ({at_start:.1f} from the start)")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(0.0, -0.09), ncol=3)
    return _save(fig, out)
