"""The page comparing a sweep's cells (``OUT/index.html``): one self-contained HTML file.

Sections: the success of each group of cells that differ only by seed (plate, task, algorithm, setting,
episodes), pooled over the seeds' rollouts with its 95 % Wilson interval, beside each seed's, the median plays
and their ratio to the DP controller's; the learning curves (greedy success during training, per group: each
seed faint, their mean bold); failed cells with their error; every cell. The figure is a PNG embedded as base64;
style, skeleton, tables and numbers are those of every page (:mod:`chladni_models.report.kit`).
"""

from __future__ import annotations

import html
import io
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

# Named as a module, so that tests/test_layering.py sees this page depend on the kit alone (imports of the
# core only), not on the report package and its writer.
import chladni_models.report.kit as kit
from chladni_models.core.fileio import atomic_path, interrupts_deferred
from chladni_models.sweep.spec import Sweep

__all__ = []

#: What a group of cells (the seeds of one combination) is keyed by.
GROUP_KEYS = ("plate", "task", "algo", "setting", "episodes")


def group_summary(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per group of cells that differ only by seed (:data:`GROUP_KEYS`, finished cells only): the pooled
    success (successes over rollouts of every seed) with its 95 % Wilson interval, each seed's success rate and
    median plays, the median over seeds of the median plays and of their ratio to DP's."""
    import numpy as np

    from chladni_models.runs.evaluation import wilson_interval

    groups: dict[tuple, list[dict[str, Any]]] = {}
    for row in rows:
        if row.get("status") == "ok":
            groups.setdefault(tuple(row[k] for k in GROUP_KEYS), []).append(row)
    out = []
    for key, members in groups.items():
        members = sorted(members, key=lambda r: r["seed"])
        successes = sum(int(r["successes"]) for r in members)
        trials = sum(int(r["rollouts"]) for r in members)
        plays = [r["median_plays"] for r in members if r["success_rate"] and math.isfinite(r["median_plays"])]
        ratios = [r["median_plays_over_dp"] for r in members
                  if r.get("median_plays_over_dp") is not None and math.isfinite(r["median_plays_over_dp"])]
        low, high = wilson_interval(successes, trials)
        out.append({**dict(zip(GROUP_KEYS, key, strict=True)), "seeds": [r["seed"] for r in members],
                    "per_seed": [(r["success_rate"], r["median_plays"]) for r in members],
                    "success_rate": successes / trials if trials else math.nan, "success_low": low,
                    "success_high": high, "min_success": min(r["success_rate"] for r in members),
                    "median_plays": float(np.median(plays)) if plays else math.nan,
                    "plays_over_dp": float(np.median(ratios)) if ratios else math.nan,
                    "greedy": (members[0].get("greedy_success_rate"), members[0].get("greedy_median_plays")),
                    "dp": (members[0].get("dp_success_rate"), members[0].get("dp_median_plays")),
                    "train_s": float(np.mean([r.get("train_s") or 0.0 for r in members]))})
    return out


def _curves_png(rows: Sequence[dict[str, Any]]) -> bytes | None:
    """Greedy success during training against episodes, one panel per plate and task, one colour per group."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    ok = [r for r in rows if r.get("status") == "ok" and len(r.get("curve_episodes") or [])]
    if not ok:
        return None
    panels = sorted({(r["plate"], r["task"]) for r in ok})
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.2), squeeze=False, sharey=True)
    for ax, (plate, task) in zip(axes[0], panels, strict=True):
        members = [r for r in ok if (r["plate"], r["task"]) == (plate, task)]
        labels = sorted({(r["algo"], r["setting"], r["episodes"]) for r in members})
        for i, label in enumerate(labels):
            colour = f"C{i % 10}"
            curves = [r for r in members if (r["algo"], r["setting"], r["episodes"]) == label]
            for r in curves:
                ax.plot(r["curve_episodes"], r["curve_success"], color=colour, alpha=0.25, lw=1)
            episodes = sorted({int(e) for r in curves for e in r["curve_episodes"]})
            mean = [np.mean([s for r in curves for e2, s in zip(r["curve_episodes"], r["curve_success"],
                                                                  strict=True) if e2 == e]) for e in episodes]
            ax.plot(episodes, mean, color=colour, lw=2, label=f"{label[0]}, {label[1]}, {label[2]} ep.")
        ax.set_title(f"{plate}, {task}")
        ax.set_xlabel("episode")
        ax.set_ylim(-0.03, 1.03)
        ax.legend(fontsize=7, loc="lower right")
    axes[0][0].set_ylabel("greedy success during training")
    fig.tight_layout()
    buffer = io.BytesIO()
    with interrupts_deferred():  # not inside matplotlib's writer
        fig.savefig(buffer, format="png", dpi=90)
    plt.close(fig)
    return buffer.getvalue()


def page_html(sweep: Sweep, rows: Sequence[dict[str, Any]]) -> str:
    """The page's HTML (see the module's description)."""
    groups = group_summary(rows)
    failed = [r for r in rows if r.get("status") != "ok"]
    e = html.escape
    pct, num = kit.percent, kit.fixed
    summary = kit.table_html(
        [[e(g["plate"]), e(g["task"]), e(g["algo"]), e(g["setting"]), str(g["episodes"]),
          f"{pct(g['success_rate'])} ({pct(g['success_low'])}-{pct(g['success_high'])})",
          "; ".join(f"s{s}: {pct(a)}, {num(b)}" for s, (a, b) in zip(g["seeds"], g["per_seed"], strict=True)),
          pct(g["min_success"]), num(g["median_plays"]), num(g["plays_over_dp"], 2),
          f"{pct(g['greedy'][0])}, {num(g['greedy'][1])}", f"{pct(g['dp'][0])}, {num(g['dp'][1])}",
          num(g["train_s"], 1)] for g in groups],
        ["plate", "task", "algorithm", "setting", "episodes", "success (all seeds, 95 % CI)", "per seed (success, "
         "median plays)", "min success", "median plays", "plays / DP", "greedy", "DP", "train s (mean)"])
    png = _curves_png(rows)
    curves = (kit.embed_image(png, "learning curves") if png
              else "<p>No learning curves (no finished cell evaluated during training).</p>")
    failures = (kit.table_html([[e(r["cell"]), e(str(r.get("error")))] for r in failed], ["cell", "error"])
                if failed else "<p>None.</p>")
    cells = kit.table_html(
        [[e(r["cell"]), e(r.get("status", "")),
          f"{pct(r.get('success_rate'))} ({pct(r.get('success_low'))}-{pct(r.get('success_high'))})",
          num(r.get("median_plays")), num(r.get("median_plays_over_dp"), 2), num(r.get("train_s"), 1),
          num(r.get("evaluate_s"), 1), e(str(r.get("worker", ""))), str(r.get("attempts", ""))] for r in rows],
        ["cell", "status", "success (95 % CI)", "median plays", "plays / DP", "train s", "evaluate s", "worker",
         "attempts"])
    ok = len(rows) - len(failed)
    body = f"""
<p>{len(sweep.cells)} cells from <code>{e(str(sweep.path))}</code> (sha256 {sweep.sha256[:16]}...): {ok} finished,
{len(failed)} failed, {len(sweep.cells) - len(rows)} not run. Success is pooled over the seeds' evaluation rollouts
with its 95 % Wilson interval; plays are medians over the successful rollouts.</p>
<h2>Success per setting and plate</h2>
{summary}
<h2>Learning curves</h2>
{curves}
<h2>Failed cells</h2>
{failures}
<h2>Every cell</h2>
{cells}"""
    return kit.page(f"chladni sweep: {sweep.name}", body, heading=f"Sweep {sweep.name}")


def write_page(path: str | Path, sweep: Sweep, rows: Sequence[dict[str, Any]]) -> Path:
    """Write the page of ``rows`` to ``path`` (atomically); returns it."""
    with atomic_path(path) as tmp:
        tmp.write_text(page_html(sweep, rows))
    return Path(path)
