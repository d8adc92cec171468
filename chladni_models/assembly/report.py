"""The report of an assembly run: the configurations over the plate, the cost curve, an animation and the page.

:func:`write_assembly_outputs` fills a folder (``chladni assemble --out RUN``; the caller builds it aside and
swaps it in, :func:`chladni_models.fileio.atomic_folder`) with

- ``trajectories.parquet``: :data:`.run.ASSEMBLY_TRAJECTORIES`, with the run's parameters, measures and
  provenance in its metadata (:func:`chladni_models.tables.table_metadata`);
- ``cost.csv``: one row per time (``play`` 0 .. T): the note played next, the aligned cost (mm^2), the RMS
  distance (mm), the particles in the shape and the planning time of that play (ms, wall and CPU);
- ``summary.json``: the parameters and measures (:func:`.run.assembly_summary`);
- ``configurations.png`` (start, intermediate, final configuration over the plate with the aligned targets),
  ``cost.png`` (the RMS per play) and ``animation.gif`` (matplotlib's PillowWriter; ``animation.mp4`` by OpenCV
  when Pillow is missing);
- ``index.html``: the page with the measures and every figure embedded, so it opens on its own.

Figures follow the plate conventions of :mod:`chladni_models.plotting`: axes in mm, origin at the plate's
top-left corner, y down.
"""

from __future__ import annotations

import base64
import datetime as _dt
import html
import json
import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from .._version import __version__
from ..fileio import json_safe, provenance, write_parquet_table
from ..plate_model import PlateModel
from ..tables import ASSEMBLY_TRAJECTORIES, table_metadata
from .run import ASSEMBLED_RMS_MM, AssemblyRun, assembly_frame, assembly_summary

__all__ = ["ANIMATION_FRAMES", "write_assembly_outputs"]

logger = logging.getLogger(__name__)

#: Frames of the animation at most (the plays are sampled evenly; the last frame is the final configuration).
ANIMATION_FRAMES = 80


def _plt() -> Any:
    from ..plotting import pyplot

    return pyplot()


def _draw_configuration(ax: Any, run: AssemblyRun, t: int, plate_size_mm: tuple[float, float],
                        title: str, legend: bool) -> None:
    from ..plotting import plate_axes

    r = run.result
    kept, lost = r.in_shape_mask[t], r.lost_mask[t]
    xy = r.positions_mm[t]
    placed = r.placed_mm[t][kept]
    stray = ~kept & ~lost
    ax.plot(placed[:, 0], placed[:, 1], "+", color="tab:orange", ms=7, mew=1.3, label="aligned targets")
    ax.plot(xy[kept, 0], xy[kept, 1], "o", ms=4, color="tab:blue", label="particles in the shape")
    if stray.any():
        ax.plot(xy[stray, 0], xy[stray, 1], "x", ms=5, color="0.45", label="dropped from the shape")
    if lost.any():
        ax.plot(xy[lost, 0], xy[lost, 1], "s", ms=4, mfc="none", color="tab:red", label="left the plate")
    plate_axes(ax, plate_size_mm)
    ax.set_title(f"{title}: play {t}, RMS {r.rms_mm[t]:.2f} mm", fontsize=10)
    if legend:
        ax.legend(fontsize=7, loc="upper right", framealpha=0.85)


def fig_configurations(run: AssemblyRun, times: list[int],
                       plate_size_mm: tuple[float, float], path: Path) -> Path:
    """Start, intermediate and final configuration over the plate, side by side."""
    from ..plotting import save_figure

    plt = _plt()
    fig, axes = plt.subplots(1, len(times), figsize=(4.2 * len(times), 4.4))
    names = ["start"] + ["intermediate"] * (len(times) - 2) + ["final"]
    for i, (ax, t) in enumerate(zip(np.atleast_1d(axes), times, strict=True)):
        _draw_configuration(ax, run, t, plate_size_mm, names[i], legend=i == 0)
    fig.tight_layout()
    return save_figure(fig, path, dpi=100)


def fig_cost(run: AssemblyRun, path: Path) -> Path:
    """RMS distance to the aligned targets after each play (log scale), with the 1 mm line."""
    from ..plotting import save_figure

    plt = _plt()
    r = run.result
    fig, ax = plt.subplots(figsize=(7, 3.6))
    rms = np.clip(r.rms_mm, 1e-3, None)
    ax.semilogy(np.arange(rms.size), rms, lw=1.2, color="tab:blue", label=f"{run.parameters['controller']}")
    ax.axhline(ASSEMBLED_RMS_MM, color="0.4", ls="--", lw=1, label=f"{ASSEMBLED_RMS_MM:g} mm")
    reached = r.plays_to(ASSEMBLED_RMS_MM)
    if reached is not None:
        ax.axvline(reached, color="tab:green", lw=1, alpha=0.7, label=f"first at {ASSEMBLED_RMS_MM:g} mm: play "
                                                                      f"{reached}")
    ax.set(xlabel="play", ylabel="RMS distance to the\naligned targets (mm)",
           title="Cost per play (optimal assignment, rotation and translation)")
    ax.legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    return save_figure(fig, path, dpi=100)


def write_animation(run: AssemblyRun, times: list[int],
                    plate_size_mm: tuple[float, float], folder: Path) -> Path:
    """The run as an animation: ``animation.gif`` (Pillow) or, without Pillow, ``animation.mp4`` (OpenCV)."""
    plt = _plt()
    from matplotlib import animation

    fig, ax = plt.subplots(figsize=(4.6, 4.6))

    def draw(i: int) -> None:
        ax.clear()
        _draw_configuration(ax, run, times[i], plate_size_mm, run.parameters["controller"],
                            legend=True)

    try:
        if animation.PillowWriter.isAvailable():
            path = folder / "animation.gif"
            anim = animation.FuncAnimation(fig, draw, frames=len(times))
            anim.save(path, writer=animation.PillowWriter(fps=10), dpi=70)
            return path
        return _write_mp4(fig, draw, len(times), folder / "animation.mp4")
    finally:
        plt.close(fig)


def _write_mp4(fig: Any, draw: Callable[[int], None], n_frames: int, path: Path) -> Path:
    """Frames rendered by matplotlib, written as MP4 by OpenCV (the fallback without Pillow)."""
    import cv2

    writer = None
    try:
        for i in range(n_frames):
            draw(i)
            fig.canvas.draw()
            frame = np.asarray(fig.canvas.buffer_rgba())[..., :3]
            if writer is None:
                h, w = frame.shape[:2]
                writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10, (w, h))
            writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    finally:
        if writer is not None:
            writer.release()
    return path


def _cost_frame(run: AssemblyRun) -> pd.DataFrame:
    r = run.result
    t1 = r.cost_mm2.size
    return pd.DataFrame({"play": np.arange(t1), "note": np.append(r.notes, -1), "cost_mm2": r.cost_mm2,
                         "rms_mm": r.rms_mm, "in_shape": r.in_shape, "plan_ms": np.append(r.plan_ms, np.nan),
                         "plan_cpu_ms": np.append(r.plan_cpu_ms, np.nan)})


def _embed(path: Path, alt: str) -> str:
    mime = {".png": "image/png", ".gif": "image/gif"}.get(path.suffix)
    if mime is None:
        return f'<p><a href="{html.escape(path.name)}">{html.escape(path.name)}</a> ({html.escape(alt)})</p>'
    data = base64.b64encode(path.read_bytes()).decode()
    return f'<img alt="{html.escape(alt)}" src="data:{mime};base64,{data}">'


_STYLE = ("body{font-family:system-ui,sans-serif;max-width:1150px;margin:auto;padding:1em 1.5em;color:#1a1a1a;"
          "line-height:1.45} table{border-collapse:collapse} td,th{border:1px solid #ccc;padding:4px 8px;"
          "text-align:left} th{background:#f3f3f3} figure img{max-width:100%;height:auto} "
          "figcaption{color:#333;font-size:.93em} code{font-size:.9em;overflow-wrap:anywhere}")


def _page(run: AssemblyRun, summary: dict[str, Any], figures: dict[str, Path], model_path: str | None,
          model_sha: str | None, command: str | None) -> str:
    p = run.parameters
    s = summary
    reached = (f"did not reach {ASSEMBLED_RMS_MM:g} mm" if s["plays_to_1mm"] is None else
               f"first reached {ASSEMBLED_RMS_MM:g} mm after {s['plays_to_1mm']} plays")
    title = f"Assembly of {p['particles']} particles into {html.escape(str(p['shape']))}: {p['controller']}"
    lead = (f"<p><b>Final RMS distance to the aligned targets {s['final_rms_mm']:.2f} mm</b> (from "
            f"{s['start_rms_mm']:.2f} mm at the start) after {s['plays']} plays; {s['within_1mm_fraction']:.0%} of "
            f"the particles within 1 mm of their targets; the RMS {reached}; "
            f"{s['dropped']} particle(s) dropped from the shape, {s['lost']} of them off the plate.</p>")
    rows = [("controller", p["controller"]), ("shape", f"{p['shape']}, {p['size_mm']:g} mm"),
            ("particles", p["particles"]), ("start", p["start"]), ("plays", p["max_plays"]), ("seed", p["seed"]),
            ("noise", p["noise"]), ("final RMS (mm)", f"{s['final_rms_mm']:.3f}"),
            ("within 1 mm", f"{s['within_1mm_fraction']:.0%}"), ("dropped / lost", f"{s['dropped']} / {s['lost']}"),
            ("plays to RMS <= 1 mm", "-" if s["plays_to_1mm"] is None else s["plays_to_1mm"]),
            ("planning time per play (ms)", f"median {s['plan_ms_median']:.1f}, mean {s['plan_ms_mean']:.1f}, "
                                            f"95th percentile {s['plan_ms_p95']:.1f} (wall); CPU median "
                                            f"{s['plan_cpu_ms_median']:.1f}, mean {s['plan_cpu_ms_mean']:.1f}")]
    if p.get("rig"):
        # A run on a rig (chladni assemble --rig): where it played, where its session is, the loop's latency.
        latency = p.get("latency_ms_p99")
        rows[1:1] = [("played on the rig", p["rig"]),
                     ("session", f"{p.get('session')} ({p.get('session_plays', 0)} plays recorded)"),
                     ("loop latency, frame to note (ms)", "-" if latency is None else f"p99 {latency:.1f}")]
    table = "<table>" + "".join(f"<tr><th>{html.escape(str(k))}</th><td>{html.escape(str(v))}</td></tr>"
                                for k, v in rows) + "</table>"
    figs = [("configurations", "Start, intermediate and final configuration over the plate: particles (dots) and "
                               "their targets after optimal assignment, rotation and translation (+)."),
            ("cost", "RMS distance of the particles in the shape to their aligned targets after each play."),
            ("animation", "The run, sampled evenly over the plays.")]
    body = "".join(f"<figure>{_embed(figures[k], k)}<figcaption>{c}</figcaption></figure>" for k, c in figs
                   if k in figures)
    created = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
    prov = (f"<h2>Provenance</h2><ul><li>command: <code>{html.escape(command or '-')}</code></li>"
            f"<li>plate model: <code>{html.escape(str(model_path or 'given in memory'))}</code>"
            + (f", sha256 <code>{model_sha}</code>" if model_sha else "") + "</li>"
            f"<li>chladni-models {html.escape(__version__)}, {created}</li>"
            "<li>files: <code>trajectories.parquet</code>, <code>cost.csv</code>, <code>summary.json</code></li>"
            "</ul>")
    return (f'<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><title>{title}</title><style>{_STYLE}'
            f"</style></head><body><h1>{title}</h1>{lead}{table}{body}{prov}</body></html>\n")


def write_assembly_outputs(run: AssemblyRun, plate: PlateModel, folder: str | Path, *,
                           model_path: str | None = None, command: str | None = None,
                           frames: int = ANIMATION_FRAMES, status: Callable[[str], None] | None = None
                           ) -> dict[str, Any]:
    """Write the tables, figures and page of ``run`` into ``folder`` (which exists); returns the summary.

    Parameters
    ----------
    run : AssemblyRun
        The run (:func:`.run.run_assembly`).
    plate : PlateModel
        Its plate model (size of the plate; provenance).
    folder : path
        The output folder, built aside by the caller.
    model_path : str, optional
        The plate model's file, recorded with its sha256.
    command : str, optional
        The command line, for the page.
    frames : int
        Frames of the animation at most (>= 2).
    status : callable, optional
        Told the name of each step.
    """
    folder = Path(folder)
    say = status or (lambda _text: None)
    summary = assembly_summary(run)
    sources = [model_path] if model_path else []
    upstream = [plate.provenance] if getattr(plate, "provenance", None) else None
    prov = provenance("chladni assemble", run.parameters, sources, upstream)
    say("writing the trajectories")
    meta = table_metadata(ASSEMBLY_TRAJECTORIES, plate_size_mm=plate.plate_size_mm, notes=plate.notes,
                          summary=summary, parameters=run.parameters, target_points_mm=run.targets_mm.tolist(),
                          provenance=prov)
    write_parquet_table(assembly_frame(run.result), folder / "trajectories.parquet", meta)
    _cost_frame(run).to_csv(folder / "cost.csv", index=False)
    (folder / "summary.json").write_text(json.dumps(json_safe({"parameters": run.parameters, "summary": summary,
                                                               "provenance": prov}), indent=2) + "\n")
    t_last = run.result.cost_mm2.size - 1
    shown = sorted({0, t_last // 2, t_last})
    n_frames = max(2, min(int(frames), t_last + 1))
    anim_times = sorted({int(v) for v in np.rint(np.linspace(0, t_last, n_frames))})
    figures: dict[str, Path] = {}
    say("drawing the configurations and the cost curve")
    figures["configurations"] = fig_configurations(run, shown, plate.plate_size_mm,
                                                   folder / "configurations.png")
    figures["cost"] = fig_cost(run, folder / "cost.png")
    say(f"drawing the animation ({len(anim_times)} frames)")
    figures["animation"] = write_animation(run, anim_times, plate.plate_size_mm, folder)
    say("writing index.html")
    sha = next((s["sha256"] for s in prov["sources"]), None)
    (folder / "index.html").write_text(_page(run, summary, figures, model_path, sha, command), encoding="utf-8")
    return summary
