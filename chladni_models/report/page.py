"""The report's page: numbers in words, the opening summary, tables, the provenance section and the HTML.

Style, skeleton, images, number formats and the provenance records come from :mod:`.kit`, which the assembly
and sweep pages share; what is here is what only the report says."""

from __future__ import annotations

import html
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

# Named as a module: `from chladni_models.report import kit` counts as an import of the report package, whose
# __init__ imports the writer and this page: an import cycle for tests/test_layering.py.
import chladni_models.report.kit as kit
from chladni_models.report.inputs import (
    CONTROLLER_NAMES,
    CONTROLLER_WHAT,
    DIVERGENCE_FACTOR,
    PAPER,
    TRAJECTORY_EPISODES,
    Inputs,
)

__all__ = []


def _quartiles(summary: Mapping[str, Any]) -> str:
    return kit.plays_range(summary["plays_q25"], summary["plays_q75"])


def _ci(summary: Mapping[str, Any]) -> str:
    return kit.percent_range(*summary["success_rate_ci95"])


def positions(xy: Any) -> str:
    """Positions as the page writes them: ``(10, 10), (30, 30) mm``."""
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
        headline = f"{kit.percent(ev['success_rate'])} success in a median of {kit.plays(ev['median_plays'])} plays"
        if ratio is not None and math.isfinite(ratio):
            headline += f", {kit.ratio(ratio)} the DP optimum's plays"
        elif greedy is not None and greedy["success_rate"] > 0 and greedy["median_plays"] > 0:
            headline += f", {kit.ratio(ev['median_plays'] / greedy['median_plays'])} the greedy controller's plays"
        detail = (f"After {inputs.doc['episodes']} training episodes, the learnt {html.escape(ev['algo'])} policy "
                  f"brought {who} from {positions(ev['start_mm'])} to within {kit.mm(ev['tolerance_mm'])} of "
                  f"{'its target' if p == 1 else 'their targets'} {positions(ev['target_mm'])} in "
                  f"{kit.percent(ev['success_rate'])} of {n} simulated rollouts (95 % CI {_ci(ev)}), in a median of "
                  f"{kit.plays(ev['median_plays'])} plays (quartiles {_quartiles(ev)}) of at most {limit}.")
    else:
        headline = f"no success in {n} rollouts"
        detail = (f"After {inputs.doc['episodes']} training episodes, the learnt {html.escape(ev['algo'])} policy "
                  f"did not bring {who} from {positions(ev['start_mm'])} to within {kit.mm(ev['tolerance_mm'])} of "
                  f"{positions(ev['target_mm'])} in any of {n} simulated rollouts of at most {limit} plays "
                  f"(95 % CI of the success rate {_ci(ev)}).")
    compare = []
    if dp is not None:
        compare.append(f"the DP optimum for this plate model succeeds in {kit.percent(dp['success_rate'])} in a "
                       f"median of {kit.plays(dp['median_plays'])} plays")
    if greedy is not None:
        compare.append(f"the greedy controller in {kit.percent(greedy['success_rate'])}"
                       + (f" in {kit.plays(greedy['median_plays'])} plays" if greedy["success_rate"] > 0 else ""))
    if compare:
        detail += " For comparison, " + "; ".join(compare) + "."
    if dp is None and p > 1:
        detail += " (The DP optimum is computed for one particle only.)"
    model = html.escape(str(inputs.model_path or "the given plate model"))
    detail += f" Simulated on the plate model <code>{model}</code>."
    # The headline names the plate: a figure is the policy on this plate model, not on any other.
    headline += f" on {inputs.model_path.name if inputs.model_path is not None else 'the given plate model'}"
    if diverged is not None:
        headline = "training diverged; " + headline
    text = headline[0].upper() + headline[1:] + "."
    return f'<p class="lead"><strong>{html.escape(text)}</strong> {detail}</p>', text


def figure_html(number: int, path: Path, caption: str) -> str:
    """A numbered figure: the image (embedded; a click opens the PNG of the report folder) and its caption."""
    image = kit.embed_image(path, caption.split(".")[0])
    return kit.figure(f'<a href="{html.escape(path.name)}">{image}</a>', f"<b>Figure {number}.</b> {caption}",
                      f"fig{number}")


def note_html(text: str) -> str:
    """A note (HTML) in place of what the page leaves out, saying why."""
    return f'<p class="note">{text}</p>'


# ---------------------------------------------------------------------------------------------- tables
def results_table(ev: Mapping[str, Any]) -> str:
    """The learnt policy and each reference controller: success, losses, plays and return, one row each."""
    rows = [("policy", f"learnt policy ({html.escape(ev['algo'])}, {ev['episodes']} episodes)", ev),
            *((k, CONTROLLER_NAMES[k] + " controller", v) for k, v in ev.get("baselines", {}).items())]
    dp = ev.get("baselines", {}).get("dp")
    dp_plays = dp["median_plays"] if dp is not None else None
    body = []
    for key, label, s in rows:
        # A ratio to DP's plays only where DP arrived (a finite, non-zero median).
        ratio = (kit.ratio(s["median_plays"] / dp_plays) if dp_plays and math.isfinite(dp_plays) else kit.MISSING)
        what = "greedy rollouts of the learnt Q (sees only the environment)" if key == "policy" else \
            CONTROLLER_WHAT[key]
        body.append([f"<b>{label}</b><br><small>{html.escape(what)}</small>", kit.percent(s["success_rate"]), _ci(s),
                     kit.percent(s["lost_rate"]), kit.plays(s["median_plays"]), _quartiles(s), ratio,
                     f"{kit.fixed(s['return_60'], 1)} \u00b1 {kit.fixed(s['return_60_std'], 1)}"])
    head = ["controller", "success", "95 % interval", "lost off the plate", "median plays to the target", "quartiles",
            "median plays, x DP's", "return over 60 plays (mm, mean \u00b1 std)"]
    return kit.table_html(body, head)


def fit_table(cmp: Mapping[str, Any], notes: pd.DataFrame) -> str:
    """How well the plate model fits the ground truth (:func:`chladni_models.plates.compare.compare_models`)."""
    rows = [("RMSE of the mean displacement, all notes", kit.mm(cmp["rmse_mm"], 4)),
            ("median over notes of the relative RMSE (RMSE / RMS of the truth)", kit.fixed(cmp["median_relative_rmse"],
                                                                                            3)),
            ("90th percentile over notes of the relative RMSE", kit.fixed(cmp["p90_relative_rmse"], 3)),
            ("median angle error of the displacement", kit.fixed(cmp.get("median_angle_error_deg"), 1, "\u00b0")),
            ("median ratio of the noise std, model / truth", kit.fixed(cmp.get("median_noise_std_ratio"), 2))]
    worst = sorted((p for p in cmp["per_note"] if p["relative_rmse"] is not None),
                   key=lambda p: -p["relative_rmse"])[:3]
    if worst:
        rows.append(("worst notes (relative RMSE)", ", ".join(
            f"{html.escape(p['name'])} {kit.fixed(notes['frequency_hz'].iloc[p['note']] / 1000, 2, ' kHz')} "
            f"({kit.fixed(p['relative_rmse'], 2)})" for p in worst)))
    return kit.table_html(rows)


# ---------------------------------------------------------------------------------------------- provenance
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
    """The provenance section: this report, the run, the plate models with their lineage, the evaluation."""
    doc = inputs.doc
    items = [f"<b>This report</b>: {kit.package_line(created)}"
             + (f", command <code>{html.escape(command)}</code>" if command else "")]
    weights = doc.get("weights", {})
    train = dict(doc.get("provenance", {}))
    trained_on = [s.get("sha256") for s in train.get("sources", [])]
    if inputs.model_path is not None and inputs.hashes.get("model") in trained_on and train.get("upstream"):
        # Trained on the plate model simulated here: its lineage is shown once, below.
        train["upstream"] = [{"producer": "the plate model simulated, below (same sha256)"}]
    items.append(f"<b>Run</b> <code>{html.escape(str(inputs.run_dir))}</code>: {html.escape(doc['algo'])}, "
                 f"{doc['episodes']} episodes, training seed {doc.get('seed')}; policy.json sha256 "
                 f"<code>{inputs.hashes.get('policy', '-')}</code>, weights {html.escape(str(weights.get('file')))} "
                 f"sha256 <code>{html.escape(str(weights.get('sha256')))}</code>"
                 f"<ul>{kit.record_html(train)}</ul>")
    for label, model, path, key in (("Plate model simulated", inputs.model, inputs.model_path, "model"),
                                    ("Ground truth", inputs.truth, inputs.truth_path, "truth")):
        if model is None:
            continue
        where = kit.source_html(path, inputs.hashes[key]) if path else "given in memory"
        items.append(f"<b>{label}</b> {where}: {model.n_notes} notes, grid {model.grid_shape[0]} x "
                     f"{model.grid_shape[1]}, plate {model.plate_size_mm[0]:g} x {model.plate_size_mm[1]:g} mm. "
                     f"Lineage: {_lineage(model.provenance)}<ul>{kit.record_html(model.provenance)}</ul>")
    items.append(f"<b>Evaluation</b>: {evaluation_origin}")
    return kit.provenance_section(items)


# ---------------------------------------------------------------------------------------------- the page
def page_html(inputs: Inputs, ev: Mapping[str, Any], figs: dict[str, Path], lead: str,
          diverged: dict[str, Any] | None, note_chosen: bool, q_left_out: str | None, fit_html: str, origin: str,
          command: str | None, created: str, seed: int, q_label: str) -> str:
    """The whole page (:func:`.kit.page`): summary, warnings, the sections in the paper's order, provenance."""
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
            f'<p class="warning">Training diverged: delta_Q reached {kit.sig(diverged["delta_q"])} at episode '
            f'{diverged["episode"]}' + (f" (at most {kit.sig(worst)})" if math.isfinite(worst) else "")
            + (", and became not a number" if diverged["non_finite"] else "")
            + f", beyond the limit of {kit.sig(diverged['limit'])} ({DIVERGENCE_FACTOR:g} plate diagonals, mm). The "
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
    task = doc["task"]  # the task as policy.json stores it (start_mm, target_mm, tolerance_mm)
    task_text = (f"start {positions(task['start_mm'])}, target {positions(task['target_mm'])}, tolerance "
                 f"{kit.mm(float(task['tolerance_mm']))}")
    sections = []
    sections.append(f"<h2>Against the reference controllers</h2><p>{ev['rollouts']} simulated rollouts each from "
                    f"the start, at most {ev['max_plays']} plays, evaluation seed {ev['seed']}. Success: every "
                    f"particle within {kit.mm(float(ev['tolerance_mm']))} of its target; plays are counted over the "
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
    sections.append(provenance_html(inputs, command, origin, created))
    sections.append(f'<h2>Reference</h2><p id="paper">Figures are numbered after {html.escape(PAPER)}.</p>')
    title = f"Learnt control of particles on a Chladni plate: {doc['algo']}"
    sub = (f"Run <code>{html.escape(str(inputs.run_dir))}</code>: {html.escape(doc['algo'])}, {doc['episodes']} "
           f"training episodes, seed {doc.get('seed')}; task: {task_text}; {inputs.n_particles} "
           f"particle{'s' if inputs.n_particles > 1 else ''}. Coordinates in mm from the plate's top-left corner "
           "as the camera sees it, y down.")
    return kit.page(title, f'<p class="sub">{sub}</p>{lead}' + "".join(warnings) + "".join(sections))
