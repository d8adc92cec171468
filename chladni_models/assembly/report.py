"""The report of an assembly run: the configurations over the plate, the cost curve, an animation and the page.

:func:`write_assembly_outputs` fills a folder (``chladni assemble --out RUN``; the caller builds it aside and
swaps it in, :func:`chladni_models.core.fileio.atomic_folder`) with

- ``trajectories.parquet``: :data:`.run.ASSEMBLY_TRAJECTORIES`, with the run's parameters, measures and
  provenance in its metadata (:func:`chladni_models.core.tables.table_metadata`);
- ``cost.csv``: one row per time (``play`` 0 .. T): the note played next, the aligned cost (mm^2), the RMS
  distance (mm), the particles in the shape and the planning time of that play (ms, wall and CPU);
- ``summary.json``: the parameters and measures (:func:`.run.assembly_summary`);
- ``configurations.png`` (start, intermediate, final configuration over the plate with the aligned targets),
  ``cost.png`` (the RMS per play) and ``animation.gif`` (matplotlib's PillowWriter; ``animation.mp4`` by OpenCV
  when Pillow is missing);
- ``index.html``: the page with the measures and every figure embedded, so it opens on its own (style,
  skeleton, images and numbers from :mod:`chladni_models.report.kit`, as the other pages).

Figures follow the plate conventions of :mod:`chladni_models.plates.plotting`: axes in mm, origin at the plate's
top-left corner, y down.
"""

from __future__ import annotations

import html
import json
import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

# Named as a module, so that tests/test_layering.py sees this page depend on the kit alone (imports of the
# core only), not on the report package and its writer.
import chladni_models.report.kit as kit
from chladni_models.assembly.run import ASSEMBLED_RMS_MM, AssemblyRun, assembly_frame, assembly_summary
from chladni_models.core.fileio import interrupts_deferred, json_safe, provenance, write_parquet_table
from chladni_models.core.tables import ASSEMBLY_TRAJECTORIES, table_metadata
from chladni_models.plates.model import PlateModel

__all__ = ["ANIMATION_FRAMES", "write_assembly_outputs"]

logger = logging.getLogger(__name__)

#: Frames of the animation at most (the plays are sampled evenly; the last frame is the final configuration).
ANIMATION_FRAMES = 80


def _plt() -> Any:
    from chladni_models.plates.plotting import pyplot

    return pyplot()


def _draw_configuration(ax: Any, run: AssemblyRun, t: int, plate_size_mm: tuple[float, float],
                        title: str, legend: bool) -> None:
    from chladni_models.plates.plotting import plate_axes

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
    from chladni_models.plates.plotting import save_figure

    plt = _plt()
    fig, axes = plt.subplots(1, len(times), figsize=(4.2 * len(times), 4.4))
    names = ["start"] + ["intermediate"] * (len(times) - 2) + ["final"]
    for i, (ax, t) in enumerate(zip(np.atleast_1d(axes), times, strict=True)):
        _draw_configuration(ax, run, t, plate_size_mm, names[i], legend=i == 0)
    fig.tight_layout()
    return save_figure(fig, path, dpi=100)


def fig_cost(run: AssemblyRun, path: Path, other: AssemblyRun | None = None) -> Path:
    """RMS distance to the aligned targets after each play (log scale), with the 1 mm line (and ``other``'s, the
    other controller on the same start and plate noise)."""
    from chladni_models.plates.plotting import save_figure

    plt = _plt()
    r = run.result
    fig, ax = plt.subplots(figsize=(7, 3.6))
    rms = np.clip(r.rms_mm, 1e-3, None)
    ax.semilogy(np.arange(rms.size), rms, lw=1.2, color="tab:blue", label=f"{run.parameters['controller']}")
    if other is not None:
        theirs = np.clip(other.result.rms_mm, 1e-3, None)
        ax.semilogy(np.arange(theirs.size), theirs, lw=1.2, color="tab:orange",
                    label=f"{other.parameters['controller']} (same start and noise)")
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
            with interrupts_deferred():  # an interrupt inside the writer is a traceback through matplotlib and Pillow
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


def _media(path: Path, alt: str) -> str:
    """An image embedded in the page; any other file (the MP4 written without Pillow) linked beside it."""
    if path.suffix.lower() in kit.IMAGE_TYPES:
        return kit.embed_image(path, alt)
    # Not embedded: a video as a data URI would double the page's size and some browsers will not play it.
    return f'<p><a href="{html.escape(path.name)}">{html.escape(path.name)}</a> ({html.escape(alt)})</p>'


def _measures(s: dict[str, Any]) -> list[tuple[str, str]]:
    """A run's measures as its page writes them, ``(label, text)``: the run's table and the side-by-side one."""
    return [("final RMS (mm)", kit.fixed(s["final_rms_mm"], 3)),
            # This page has always written its percentages without the space ("40%"): kept.
            ("within 1 mm", kit.percent(s["within_1mm_fraction"], space=False)),
            ("dropped / lost", f"{s['dropped']} / {s['lost']}"),
            ("plays to RMS <= 1 mm", kit.MISSING if s["plays_to_1mm"] is None else str(s["plays_to_1mm"]))]


def _side_by_side(run: AssemblyRun, summary: dict[str, Any], other: AssemblyRun, theirs: dict[str, Any]) -> str:
    """Both controllers' measures in one table (the other's run is in ``compare/``)."""
    head = ["controller", *(label for label, _ in _measures(summary)), "planning, median (ms)"]
    rows = [[html.escape(str(r.parameters["controller"])), *(text for _, text in _measures(s)),
             kit.fixed(s["plan_ms_median"], 1)] for r, s in ((run, summary), (other, theirs))]
    closer = run if summary["final_rms_mm"] <= theirs["final_rms_mm"] else other
    better = closer.parameters["controller"]
    return (f"<h2>Side by side</h2><p>Both controllers on the same start and the same plate noise (the run's seed): "
            f"<b>{html.escape(str(better))}</b> ends closer to the shape. The other run's page: "
            f'<a href="compare/index.html">compare/index.html</a>.</p>'
            + kit.table_html(rows, head, row_headers=True))


def _page(run: AssemblyRun, summary: dict[str, Any], figures: dict[str, Path], model_path: str | None,
          model_sha: str | None, command: str | None, side_by_side: str = "") -> str:
    """The page (:func:`chladni_models.report.kit.page`): the measures in words and as a table, the figures and
    the provenance."""
    p = run.parameters
    s = summary
    reached = (f"did not reach {kit.mm(ASSEMBLED_RMS_MM)}" if s["plays_to_1mm"] is None else
               f"first reached {kit.mm(ASSEMBLED_RMS_MM)} after {s['plays_to_1mm']} plays")
    title = f"Assembly of {p['particles']} particles into {p['shape']}: {p['controller']}"
    within = dict(_measures(s))["within 1 mm"]
    plate = html.escape(Path(model_path).name) if model_path else "the given plate model"
    lead = (f"<p><b>Final RMS distance to the aligned targets {kit.mm(s['final_rms_mm'], 2)} on {plate}</b> (from "
            f"{kit.mm(s['start_rms_mm'], 2)} at the start) after {s['plays']} plays; {within} of "
            f"the particles within 1 mm of their targets; the RMS {reached}; "
            f"{s['dropped']} particle(s) dropped from the shape, {s['lost']} of them off the plate.</p>")
    rows = [("controller", p["controller"]), ("shape", f"{p['shape']}, {kit.mm(p['size_mm'])}"),
            ("particles", p["particles"]), ("start", p["start"]), ("plays", p["max_plays"]), ("seed", p["seed"]),
            ("noise", p["noise"]), *_measures(s),
            ("planning time per play (ms)", f"median {kit.fixed(s['plan_ms_median'], 1)}, mean "
                                            f"{kit.fixed(s['plan_ms_mean'], 1)}, 95th percentile "
                                            f"{kit.fixed(s['plan_ms_p95'], 1)} (wall); CPU median "
                                            f"{kit.fixed(s['plan_cpu_ms_median'], 1)}, mean "
                                            f"{kit.fixed(s['plan_cpu_ms_mean'], 1)}")]
    if p.get("rig"):
        # A run on a rig (chladni assemble --rig): where it played, where its session is, the loop's latency.
        latency = p.get("latency_ms_p99")
        rows[1:1] = [("played on the rig", p["rig"]),
                     ("session", f"{p.get('session')} ({p.get('session_plays', 0)} plays recorded)"),
                     ("loop latency, frame to note (ms)", kit.MISSING if latency is None else
                      f"p99 {kit.fixed(latency, 1)}")]
    table = kit.table_html([(html.escape(str(k)), html.escape(str(v))) for k, v in rows], row_headers=True)
    figs = [("configurations", "Start, intermediate and final configuration over the plate: particles (dots) and "
                               "their targets after optimal assignment, rotation and translation (+)."),
            ("cost", "RMS distance of the particles in the shape to their aligned targets after each play."),
            ("animation", "The run, sampled evenly over the plays.")]
    body = "".join(kit.figure(_media(figures[k], k), c) for k, c in figs if k in figures)
    prov = kit.provenance_section([
        f"command: <code>{html.escape(command or '-')}</code>",
        f"plate model: {kit.source_html(model_path or 'given in memory', model_sha)}",
        kit.package_line(),
        "files: <code>trajectories.parquet</code>, <code>cost.csv</code>, <code>summary.json</code>"])
    return kit.page(title, f"{lead}{table}{side_by_side}{body}{prov}")


def write_assembly_outputs(run: AssemblyRun, plate: PlateModel, folder: str | Path, *,
                           model_path: str | None = None, command: str | None = None,
                           frames: int = ANIMATION_FRAMES, status: Callable[[str], None] | None = None,
                           compare: AssemblyRun | None = None) -> dict[str, Any]:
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
    compare : AssemblyRun, optional
        The other controller's run on the same start and plate noise: written into ``folder/compare`` and shown
        beside this one (its measures in ``summary.json`` under ``compare``).
    """
    folder = Path(folder)
    say = status or (lambda _text: None)
    theirs = None
    if compare is not None:
        (folder / "compare").mkdir()
        theirs = write_assembly_outputs(compare, plate, folder / "compare", model_path=model_path, command=command,
                                        frames=frames, status=status)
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
    document = {"parameters": run.parameters, "summary": summary, "provenance": prov}
    if compare is not None:
        document["compare"] = {"parameters": compare.parameters, "summary": theirs}
    (folder / "summary.json").write_text(json.dumps(json_safe(document), indent=2) + "\n")
    t_last = run.result.cost_mm2.size - 1
    shown = sorted({0, t_last // 2, t_last})
    n_frames = max(2, min(int(frames), t_last + 1))
    anim_times = sorted({int(v) for v in np.rint(np.linspace(0, t_last, n_frames))})
    figures: dict[str, Path] = {}
    say("drawing the configurations and the cost curve")
    figures["configurations"] = fig_configurations(run, shown, plate.plate_size_mm,
                                                   folder / "configurations.png")
    figures["cost"] = fig_cost(run, folder / "cost.png", compare)
    say(f"drawing the animation ({len(anim_times)} frames)")
    figures["animation"] = write_animation(run, anim_times, plate.plate_size_mm, folder)
    say("writing index.html")
    sha = next((s["sha256"] for s in prov["sources"]), None)
    both = "" if compare is None else _side_by_side(run, summary, compare, theirs)
    (folder / "index.html").write_text(_page(run, summary, figures, model_path, sha, command, both), encoding="utf-8")
    return summary
