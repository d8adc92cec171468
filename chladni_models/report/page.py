"""The report's page: numbers in words, the opening summary, tables, the provenance section and the HTML."""

from __future__ import annotations

import base64
import html
import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from .._version import __version__
from ..fileio import json_safe
from .inputs import CONTROLLER_NAMES, CONTROLLER_WHAT, DIVERGENCE_FACTOR, PAPER, TRAJECTORY_EPISODES, Inputs

__all__ = ["fit_table", "note_html", "page_html", "summary_html"]


def _pct(value: float | None) -> str:
    return "-" if value is None or not math.isfinite(value) else f"{100 * value:.0f} %"


def _plays(value: float | None) -> str:
    """Plays as a reader writes them: 93, 90.5."""
    if value is None or not math.isfinite(value):
        return "-"
    return f"{value:.0f}" if float(value).is_integer() else f"{value:.1f}"


def _quartiles(summary: Mapping[str, Any]) -> str:
    low, high = summary["plays_q25"], summary["plays_q75"]
    ok = low is not None and high is not None and math.isfinite(low) and math.isfinite(high)
    return f"{_plays(low)}\u2013{_plays(high)}" if ok else "-"


def _ci(summary: Mapping[str, Any]) -> str:
    low, high = summary["success_rate_ci95"]
    return f"{100 * low:.0f}\u2013{100 * high:.0f} %"


def positions(xy: Any) -> str:
    pts = np.asarray(xy, float).reshape(-1, 2)
    return ", ".join(f"({x:g}, {y:g})" for x, y in pts) + " mm"


def summary_html(ev: Mapping[str, Any], inputs: Inputs, diverged: dict[str, Any] | None) -> tuple[str, str]:
    """The opening paragraph (HTML) and its plain-text headline."""
    base = ev.get("baselines", {})
    dp, greedy = base.get("dp"), base.get("greedy")
    p = inputs.n_particles
    who = "the particle" if p == 1 else f"the {p} particles"
    n, limit = int(ev["rollouts"]), int(ev["max_plays"])
    ratio = ev.get("median_plays_over_dp")
    if ev["success_rate"] > 0:
        headline = f"{_pct(ev['success_rate'])} success in a median of {_plays(ev['median_plays'])} plays"
        if ratio is not None and math.isfinite(ratio):
            headline += f", {ratio:.2f}x the DP optimum"
        elif greedy is not None and greedy["success_rate"] > 0 and greedy["median_plays"] > 0:
            headline += f", {ev['median_plays'] / greedy['median_plays']:.2f}x the greedy controller"
        detail = (f"After {inputs.doc['episodes']} training episodes, the learnt {html.escape(ev['algo'])} policy "
                  f"brought {who} from {positions(ev['start_mm'])} to within {ev['tolerance_mm']:g} mm of "
                  f"{'its target' if p == 1 else 'their targets'} {positions(ev['target_mm'])} in "
                  f"{_pct(ev['success_rate'])} of {n} simulated rollouts (95 % CI {_ci(ev)}), in a median of "
                  f"{_plays(ev['median_plays'])} plays (quartiles {_quartiles(ev)}) of at most {limit}.")
    else:
        headline = f"no success in {n} rollouts"
        detail = (f"After {inputs.doc['episodes']} training episodes, the learnt {html.escape(ev['algo'])} policy "
                  f"did not bring {who} from {positions(ev['start_mm'])} to within {ev['tolerance_mm']:g} mm of "
                  f"{positions(ev['target_mm'])} in any of {n} simulated rollouts of at most {limit} plays "
                  f"(95 % CI of the success rate {_ci(ev)}).")
    compare = []
    if dp is not None:
        compare.append(f"the DP optimum for this plate model succeeds in {_pct(dp['success_rate'])} in a median of "
                       f"{_plays(dp['median_plays'])} plays")
    if greedy is not None:
        compare.append(f"the greedy controller in {_pct(greedy['success_rate'])}"
                       + (f" in {_plays(greedy['median_plays'])} plays" if greedy["success_rate"] > 0 else ""))
    if compare:
        detail += " For comparison, " + "; ".join(compare) + "."
    if dp is None and p > 1:
        detail += " (The DP optimum is computed for one particle only.)"
    model = html.escape(str(inputs.model_path or "the given plate model"))
    detail += f" Simulated on the plate model <code>{model}</code>."
    if diverged is not None:
        headline = "training diverged; " + headline
    text = headline[0].upper() + headline[1:] + "."
    return f'<p class="lead"><strong>{html.escape(text)}</strong> {detail}</p>', text


def _img(path: Path, alt: str) -> str:
    data = base64.b64encode(path.read_bytes()).decode()
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{data}">'


def figure_html(number: int, path: Path, caption: str) -> str:
    """A numbered figure: the image (embedded; a click opens the PNG of the report folder) and its caption."""
    return (f'<figure id="fig{number}"><a href="{html.escape(path.name)}">{_img(path, caption.split(".")[0])}</a>'
            f"<figcaption><b>Figure {number}.</b> {caption}</figcaption></figure>")


def note_html(text: str) -> str:
    return f'<p class="note">{text}</p>'


# ---------------------------------------------------------------------------------------------- tables
def results_table(ev: Mapping[str, Any]) -> str:
    rows = [("policy", f"learnt policy ({html.escape(ev['algo'])}, {ev['episodes']} episodes)", ev),
            *((k, CONTROLLER_NAMES[k] + " controller", v) for k, v in ev.get("baselines", {}).items())]
    dp = ev.get("baselines", {}).get("dp")
    body = []
    for key, label, s in rows:
        ratio = ("-" if dp is None or not (dp["median_plays"] and math.isfinite(dp["median_plays"]))
                 or not math.isfinite(s["median_plays"]) else f"{s['median_plays'] / dp['median_plays']:.2f}x")
        what = "greedy rollouts of the learnt Q (sees only the environment)" if key == "policy" else \
            CONTROLLER_WHAT[key]
        body.append(f"<tr><td><b>{label}</b><br><small>{html.escape(what)}</small></td>"
                    f"<td>{_pct(s['success_rate'])}</td><td>{_ci(s)}</td><td>{_pct(s['lost_rate'])}</td>"
                    f"<td>{_plays(s['median_plays'])}</td><td>{_quartiles(s)}</td><td>{ratio}</td>"
                    f"<td>{s['return_60']:.1f} \u00b1 {s['return_60_std']:.1f}</td></tr>")
    head = ("<tr><th>controller</th><th>success</th><th>95 % interval</th><th>lost off the plate</th>"
            "<th>median plays to the target</th><th>quartiles</th><th>median plays, x DP's</th>"
            "<th>return over 60 plays (mm, mean \u00b1 std)</th></tr>")
    return f"<table>{head}{''.join(body)}</table>"


def fit_table(cmp: Mapping[str, Any], notes: pd.DataFrame) -> str:
    rows = [("RMSE of the mean displacement, all notes", f"{cmp['rmse_mm']:.4f} mm"),
            ("median over notes of the relative RMSE (RMSE / RMS of the truth)", f"{cmp['median_relative_rmse']:.3f}"),
            ("90th percentile over notes of the relative RMSE", f"{cmp['p90_relative_rmse']:.3f}"),
            ("median angle error of the displacement", f"{cmp['median_angle_error_deg']:.1f}\u00b0"
             if cmp.get("median_angle_error_deg") is not None else "-"),
            ("median ratio of the noise std, model / truth", f"{cmp['median_noise_std_ratio']:.2f}"
             if cmp.get("median_noise_std_ratio") is not None else "-")]
    worst = sorted((p for p in cmp["per_note"] if p["relative_rmse"] is not None),
                   key=lambda p: -p["relative_rmse"])[:3]
    if worst:
        rows.append(("worst notes (relative RMSE)", ", ".join(
            f"{html.escape(p['name'])} {notes['frequency_hz'].iloc[p['note']] / 1000:.2f} kHz "
            f"({p['relative_rmse']:.2f})" for p in worst)))
    body = "".join(f"<tr><td>{k}</td><td>{v}</td></tr>" for k, v in rows)
    return f"<table>{body}</table>"


# ---------------------------------------------------------------------------------------------- provenance
def _params_html(params: Mapping[str, Any]) -> str:
    lines = [f"{html.escape(str(k))}: {html.escape(json.dumps(json_safe(v)))}" for k, v in params.items()]
    return f"<details><summary>parameters</summary><pre>{chr(10).join(lines)}</pre></details>" if lines else ""


def _record_html(record: Mapping[str, Any]) -> str:
    if not record:
        return "<li>no provenance record</li>"
    head = f"<b>{html.escape(str(record.get('producer', '?')))}</b>"
    if "package_version" in record or "created_utc" in record:
        head += (f", chladni-models {html.escape(str(record.get('package_version', '?')))}, "
                 f"{html.escape(str(record.get('created_utc', '?')))}")
    sources = "".join(f"<li>source <code>{html.escape(str(s.get('path')))}</code>, sha256 "
                      f"<code>{html.escape(str(s.get('sha256')))}</code></li>" for s in record.get("sources", []))
    upstream = "".join(_record_html(u) for u in record.get("upstream", []))
    inner = f"<ul>{sources}{upstream}</ul>" if sources or upstream else ""
    return f"<li>{head}{_params_html(record.get('parameters', {}))}{inner}</li>"


def _lineage(record: Mapping[str, Any]) -> str:
    """``chladni fit <- chladni samples <- chladni track <- recording raw_videos/default/video.mp4`` (first chain)."""
    steps, recordings = [], []
    node: Mapping[str, Any] | None = record
    while node:
        steps.append(str(node.get("producer", "?")))
        params = node.get("parameters", {})
        for key in ("recording", "recordings"):
            value = params.get(key)
            if value:
                recordings += [str(v) for v in (value if isinstance(value, list) else [value])]
        upstream = node.get("upstream") or []
        if not upstream:
            videos = [s for s in node.get("sources", []) if s.get("path")]
            if node.get("producer") == "chladni track" and videos:
                steps.append("recording " + ", ".join(f"{s['path']} (sha256 {str(s['sha256'])[:12]}\u2026)"
                                                      for s in videos))
        node = upstream[0] if upstream else None
    text = " \u2190 ".join(html.escape(s) for s in steps)
    if recordings and not any(s.startswith("recording") for s in steps):
        text += " \u2190 recording " + html.escape(", ".join(dict.fromkeys(recordings)))
    return text


def provenance_html(inputs: Inputs, command: str | None, evaluation_origin: str, created: str) -> str:
    doc = inputs.doc
    items = [f"<li><b>This report</b>: chladni-models {__version__}, {created}"
             + (f", command <code>{html.escape(command)}</code>" if command else "") + "</li>"]
    weights = doc.get("weights", {})
    train = dict(doc.get("provenance", {}))
    trained_on = [s.get("sha256") for s in train.get("sources", [])]
    if inputs.model_path is not None and inputs.hashes.get("model") in trained_on and train.get("upstream"):
        # Trained on the plate model simulated here: its lineage is shown once, below.
        train["upstream"] = [{"producer": "the plate model simulated, below (same sha256)"}]
    items.append(f"<li><b>Run</b> <code>{html.escape(str(inputs.run_dir))}</code>: {html.escape(doc['algo'])}, "
                 f"{doc['episodes']} episodes, training seed {doc.get('seed')}; policy.json sha256 "
                 f"<code>{inputs.hashes.get('policy', '-')}</code>, weights {html.escape(str(weights.get('file')))} "
                 f"sha256 <code>{html.escape(str(weights.get('sha256')))}</code>"
                 f"<ul>{_record_html(train)}</ul></li>")
    for label, model, path, key in (("Plate model simulated", inputs.model, inputs.model_path, "model"),
                                    ("Ground truth", inputs.truth, inputs.truth_path, "truth")):
        if model is None:
            continue
        where = f"<code>{html.escape(str(path))}</code>, sha256 <code>{inputs.hashes[key]}</code>" if path else \
            "given in memory"
        items.append(f"<li><b>{label}</b> {where}: {model.n_notes} notes, grid {model.grid_shape[0]} x "
                     f"{model.grid_shape[1]}, plate {model.plate_size_mm[0]:g} x {model.plate_size_mm[1]:g} mm. "
                     f"Lineage: {_lineage(model.provenance)}<ul>{_record_html(model.provenance)}</ul></li>")
    items.append(f"<li><b>Evaluation</b>: {evaluation_origin}</li>")
    return "<ul class=\"prov\">" + "".join(items) + "</ul>"


# ---------------------------------------------------------------------------------------------- the page


_STYLE = """
body{font-family:system-ui,-apple-system,"Segoe UI",sans-serif;max-width:1150px;margin:auto;padding:1em 1.5em;
color:#1a1a1a;line-height:1.45}
h1{font-size:1.6em;margin-bottom:.2em} h2{border-bottom:1px solid #ddd;padding-bottom:.15em;margin-top:1.6em}
p.lead{font-size:1.1em} .sub{color:#555;margin-top:0}
table{border-collapse:collapse;margin:.6em 0} td,th{border:1px solid #ccc;padding:4px 8px;vertical-align:top}
th{background:#f3f3f3;text-align:left;font-weight:600} td small{color:#555}
figure{margin:1em 0} figure img{max-width:100%;height:auto;display:block}
.row{display:flex;gap:1.5em;flex-wrap:wrap} .row figure{flex:1 1 480px;margin:0} figcaption{color:#333;font-size:.93em;
max-width:60em}
.warning{border-left:5px solid #c62828;background:#fdecea;padding:.6em 1em;font-weight:500}
.note{border-left:5px solid #888;background:#f4f4f4;padding:.5em 1em}
code{font-size:.9em;overflow-wrap:anywhere} ul.prov li{margin:.3em 0} details pre{white-space:pre-wrap;font-size:.8em;
background:#f8f8f8;padding:.5em}
"""


def page_html(inputs: Inputs, ev: Mapping[str, Any], figs: dict[str, Path], lead: str,
          diverged: dict[str, Any] | None, note_chosen: bool, q_left_out: str | None, fit_html: str, origin: str,
          command: str | None, created: str, seed: int, q_label: str) -> str:
    doc, plate = inputs.doc, inputs.model
    one = inputs.n_particles == 1
    n = 0

    def fig(key: str, caption: str) -> str:
        nonlocal n
        n += 1
        return figure_html(n, figs[key], caption)

    warnings = []
    if diverged is not None:
        worst = diverged["max_delta_q"]
        warnings.append(
            f'<p class="warning">Training diverged: delta_Q reached {diverged["delta_q"]:.3g} at episode '
            f'{diverged["episode"]}' + (f" (at most {worst:.3g})" if math.isfinite(worst) else "")
            + (", and became not a number" if diverged["non_finite"] else "")
            + f", beyond the limit of {diverged['limit']:.3g} ({DIVERGENCE_FACTOR:g} plate diagonals, mm). The "
            "Q values of this run are not meaningful; its maps and curves show a learner that failed, whatever "
            "the success rate says.</p>")
    if ev["success_rate"] == 0:
        warnings.append('<p class="warning">The learnt policy never reached the target in the evaluation.</p>')
    trained_on = doc.get("provenance", {}).get("sources", [{}])
    trained_sha = trained_on[0].get("sha256") if trained_on else None
    if inputs.model_path is not None and trained_sha and trained_sha != inputs.hashes.get("model"):
        warnings.append(note_html(f"The policy was trained on another plate model (<code>"
                              f"{html.escape(str(trained_on[0].get('path')))}</code>) than the one simulated here "
                              f"(<code>{html.escape(str(inputs.model_path))}</code>): the evaluation tests it on a "
                              "plate it has not seen."))
    base = ev.get("baselines", {})
    missing = [CONTROLLER_NAMES[k] for k in ("random", "greedy", "dp") if k not in base]
    table_note = ""
    if missing:
        why = " (DP moves one particle)" if "DP optimum" in missing and not one else ""
        table_note = note_html(f"Not evaluated: {', '.join(missing)}{why}.")
    task_text = (f"start {positions(doc['env']['start'])}, target {positions(doc['env']['target'])}, tolerance "
                 f"{float(doc['env']['tolerance_mm']):g} mm")
    sections = []
    sections.append(f"<h2>Against the reference controllers</h2><p>{ev['rollouts']} simulated rollouts each from "
                    f"the start, at most {ev['max_plays']} plays, evaluation seed {ev['seed']}. Success: every "
                    f"particle within {float(ev['tolerance_mm']):g} mm of its target; plays are counted over the "
                    "successful rollouts. The 95 % interval of a success rate is the Wilson score interval.</p>"
                    + results_table(ev) + table_note)
    diverged_text = " <b>Training diverged</b> (red line: first episode beyond the limit)." if diverged else ""
    learning = [fig("delta_q", "delta_Q, the root-mean-square change of the Q values on fixed probe states in the "
                    "manipulation box after each training episode (the paper's Eq. 10 and Fig. 4b): it falls "
                    "towards 0 as Q converges; a sustained rise means the learner diverges." + diverged_text),
                fig("return_60", f"Return (summed progress towards the target, mm) over the first 60 plays of greedy "
                    f"rollouts from the start during training ({inputs.eval_rollouts} rollouts per point; Fig. 4c), "
                    f"beside the reference controllers' mean over {ev['rollouts']} rollouts."),
                fig("learning", f"Left: success rate of those greedy rollouts during training, with its 95 % Wilson "
                    f"interval ({inputs.eval_rollouts} rollouts per point), beside the reference controllers "
                    "(evaluation). Right: median plays to the target of the successful rollouts.")]
    sections.append('<h2>Learning</h2><div class="row">' + "".join(learning[:2]) + "</div>" + learning[2])
    stages = ", ".join(str(e) for e in TRAJECTORY_EPISODES if e in inputs.snapshots and e != doc["episodes"])
    traj = ("One greedy rollout from the start of the policy " + (f"after {stages} episodes and " if stages else "")
            + f"of the final policy (blues, darker is later), of the greedy controller (dashed) and of the DP "
            f"optimum (dotted), on the simulated plate (seed {seed}); a red x marks where a rollout that did not "
            "arrive ended. One rollout each: the table above gives the spread over many." if one else
            "One greedy rollout from the start of each policy and of the greedy controller, one colour per "
            "particle; circles mark the starts, + and circles the targets with their tolerance.")
    sections.append("<h2>Trajectories</h2>" + fig("trajectories", traj + " (After Fig. 5.)"))
    if "q_maps" in figs:
        sections.append("<h2>Q-value maps</h2>" + fig("q_maps", f"The learner's Q of playing {html.escape(q_label)} "
                        "(its estimate of the return, mm) at every position of the particle, after the numbers of "
                        "training episodes shown, on one colour scale for all panels (after Fig. 4a). The note is "
                        + ("the one the final policy plays at the start." if note_chosen else "the one asked for."))
                        + (note_html(html.escape(q_left_out)) if q_left_out else ""))
    else:
        sections.append("<h2>Q-value maps</h2>" + note_html(html.escape(q_left_out or "")))
    if "dp" in figs:
        sections.append("<h2>The DP optimum</h2>" + fig("dp", "Minimum expected number of plays to the target from "
                        "each position, by value iteration on the plate model (noise included; a particle lost over "
                        "an edge counts 1000 plays); white contours in plays, one DP rollout from the start. The DP "
                        "controller of the table plays the note that achieves this."))
    else:
        sections.append("<h2>The DP optimum</h2>" + note_html(
            f"The map of the DP optimum is left out: DP is computed for one particle and this run moves "
            f"{inputs.n_particles}."))
    sections.append("<h2>The plate model</h2>" + fig("fields", f"Mean displacement of a particle after one play of "
                    f"each of the {plate.n_notes} notes of the plate model simulated (after Fig. 7), notes by name "
                    "and frequency. Each panel scales its own arrows (length under its title); the colour gives "
                    "|d| in mm on one log scale for all panels. Click the figure for the full-size image.") + fit_html)
    sections.append("<h2>Provenance</h2>" + provenance_html(inputs, command, origin, created))
    sections.append(f'<h2>Reference</h2><p id="paper">Figures are numbered after {html.escape(PAPER)}.</p>')
    title = f"Learnt control of particles on a Chladni plate: {html.escape(doc['algo'])}"
    sub = (f"Run <code>{html.escape(str(inputs.run_dir))}</code>: {html.escape(doc['algo'])}, {doc['episodes']} "
           f"training episodes, seed {doc.get('seed')}; task: {task_text}; {inputs.n_particles} "
           f"particle{'s' if inputs.n_particles > 1 else ''}. Coordinates in mm from the plate's top-left corner "
           "as the camera sees it, y down.")
    return (f'<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><title>{title}</title>'
            f"<style>{_STYLE}</style></head><body><h1>{title}</h1><p class=\"sub\">{sub}</p>{lead}"
            + "".join(warnings) + "".join(sections) + "</body></html>\n")
