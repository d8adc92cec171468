"""``write_report``: read and check every input, evaluate when no evaluation is given, draw, write the page; the
folder built aside and swapped in complete."""

from __future__ import annotations

import dataclasses
import datetime as _dt
import html
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from chladni_models.core.fileio import atomic_folder, atomic_path, check_output_folder, json_safe
from chladni_models.core.task import EVAL_MAX_PLAYS
from chladni_models.plates.model import PlateModel
from chladni_models.report.figures import (
    controller_trajectory,
    fig_delta_q,
    fig_dp,
    fig_q_maps,
    fig_return,
    fig_success,
    fig_trajectories,
    policy_trajectory,
)
from chladni_models.report.inputs import Q_MAP_EPISODES, TRAJECTORY_EPISODES, divergence, read_inputs
from chladni_models.report.page import fit_table, note_html, page_html, summary_html

__all__ = ["write_report"]


def write_report(run_dir: str | os.PathLike[str], out_dir: str | os.PathLike[str], *,
                 model: PlateModel | str | os.PathLike[str] | None = None,
                 truth: PlateModel | str | os.PathLike[str] | None = None,
                 evaluation: Any = None, evaluate_options: Mapping[str, Any] | None = None,
                 seed: int | None = None, dp_grid: int | None = None, note: int | str | None = None,
                 force: bool = False, progress: bool = False, command: str | None = None) -> Path:
    """Write the report of a training run into the folder ``out_dir``; returns the path of its ``index.html``.

    Every input is read and checked before anything is written; the folder is built aside and swapped in only
    when complete (:func:`~chladni_models.core.fileio.atomic_folder`).

    Parameters
    ----------
    run_dir : path-like
        Output folder of ``chladni train``.
    out_dir : path-like
        The report folder: ``index.html``, the PNGs and ``metrics.json``.
    model : PlateModel or path, optional
        The plate model simulated (the fields shown, the environment of every rollout); default: the one the run
        was trained on.
    truth : PlateModel or path, optional
        Ground-truth plate: adds how well ``model`` fits it.
    evaluation : path, dict or RunEvaluation, optional
        The evaluation shown (the JSON of ``chladni evaluate --out``, checked to be of this run); default: one
        made here by :func:`~chladni_models.runs.evaluation.evaluate_run` with its defaults.
    evaluate_options : mapping, optional
        Keyword arguments of that evaluation (``rollouts``, ``max_plays``, ``seed``); only without ``evaluation``.
    seed : int, optional
        Seed of the trajectory rollouts drawn (default: the evaluation's seed).
    dp_grid : int, optional
        Nodes per axis of the DP lattice (the map, the DP trajectory and the report's own evaluation); default:
        the given evaluation's, else :class:`~chladni_models.simulation.dp.DPController`'s.
    note : int or str, optional
        Note of the Q maps, by index or name (default: the note the final policy plays at the start).
    force : bool
        Replace an existing ``out_dir`` (once the new report is complete).
    progress : bool
        A status line naming each step on a terminal (quiet when stderr is not a terminal).
    command : str, optional
        The command line that made the report, for its provenance section.

    Raises
    ------
    InputError
        A bad input (run folder, plate model, truth, evaluation of another run, unknown note) or an output folder
        that exists without ``force`` or cannot be written.
    """
    import gymnasium
    import torch

    from chladni_models.plates.plotting import note_label
    from chladni_models.runs.evaluation import _Status, evaluate_run
    from chladni_models.simulation import env
    from chladni_models.simulation.controllers import make_controller

    out = check_output_folder(out_dir, force=force)
    if evaluation is not None and evaluate_options:
        raise ValueError("evaluate_options apply only to the report's own evaluation, not to a given one")
    inputs = read_inputs(run_dir, model, truth, evaluation, note)
    torch.set_num_threads(1)
    learner, doc, plate = inputs.learner, inputs.doc, inputs.model
    start = np.asarray(learner.task.start_mm, float).reshape(-1, 2)
    target = np.asarray(learner.task.target_mm, float).reshape(-1, 2)
    tolerance = float(learner.task.tolerance_mm)
    final_state = learner.state_dict()
    one = inputs.n_particles == 1
    options = dict(evaluate_options or {})
    ev_given = inputs.evaluation
    dp_grid = (ev_given or {}).get("dp_grid") or dp_grid
    wants_dp = one  # the DP map and trajectory, and the DP row of a report's own evaluation
    last = int(doc["episodes"])
    earlier = sorted(e for e in inputs.snapshots if e < last)
    q_eps = [e for e in Q_MAP_EPISODES if e in earlier] or earlier[-4:]
    q_states = [(f"after {e} episodes", inputs.snapshots[e]) for e in q_eps] + [
        (f"after {last} episodes (final)", final_state)]
    traj_eps = [e for e in TRAJECTORY_EPISODES if e in earlier]
    steps = (int(ev_given is None) + int(wants_dp) + 3 + len(traj_eps) + 1 + 2 + (len(q_states) if one else 0)
             + 1 + 1 + int(inputs.truth is not None) + 1)
    status = _Status("report", steps, progress)
    try:
        dp = None
        if wants_dp:
            import inspect

            from chladni_models.simulation.dp import DPController

            nodes = int(dp_grid or inspect.signature(DPController).parameters["grid"].default)
            status(f"solving for the DP optimum on a {nodes}x{nodes} lattice (value iteration)")
            dp = make_controller("dp", plate, target, tolerance_mm=tolerance, progress=progress,
                                 **({"grid": int(dp_grid)} if dp_grid else {}))
            status.done()
        if ev_given is None:
            status("evaluation: rollouts of the policy and of the random, greedy and DP controllers")
            baselines = ["random", "greedy"] + (["dp"] if one else [])
            made = evaluate_run(run_dir, plate, baselines=baselines, progress=progress, dp_grid=dp_grid,
                                controllers={"dp": dp} if dp is not None else None, **options)
            if inputs.model_path is not None:  # the model was read for the report: name its file, as evaluate does
                made = dataclasses.replace(made, model_name=inputs.model_path.name)
            ev = made.as_dict()
            origin = (f"made by this report with evaluate_run's defaults unless given: {ev['rollouts']} rollouts "
                      f"of at most {ev['max_plays']} plays, seed {ev['seed']}"
                      + (f", DP lattice {ev['dp_grid']}x{ev['dp_grid']}" if ev.get("dp_grid") else ""))
            status.done()
        else:
            ev = ev_given
            origin = (f"<code>{html.escape(str(inputs.evaluation_path))}</code>, sha256 "
                      f"<code>{inputs.hashes['evaluation']}</code>" if inputs.evaluation_path else "given")
            origin += f": {ev['rollouts']} rollouts of at most {ev['max_plays']} plays, seed {ev['seed']}"
        seed = int(ev["seed"] if seed is None else seed)
        max_plays = int(ev.get("max_plays", EVAL_MAX_PLAYS))
        diverged = divergence(inputs.log, plate.plate_size_mm)
        lead, headline = summary_html(ev, inputs, diverged)
        with atomic_folder(out, force=force) as tmp:
            figs: dict[str, Path] = {}
            status("drawing the learning curves")
            figs["delta_q"] = fig_delta_q(inputs.log, diverged, tmp / "delta_q.png")
            status.done()
            figs["return_60"] = fig_return(inputs.log, ev, inputs.eval_rollouts, tmp / "return_60.png")
            status.done()
            figs["learning"] = fig_success(inputs.log, ev, inputs.eval_rollouts, tmp / "learning.png")
            status.done()
            env = gymnasium.make("chladni/PlateManipulation-v0", model=plate, start=start.tolist(),
                                 target=target.tolist(), tolerance_mm=tolerance, start_mode="fixed",
                                 max_episode_steps=max_plays)
            paths = []
            for k, ep in enumerate(traj_eps):
                status(f"rollout of the policy after {ep} episodes")
                xy, ok = policy_trajectory(learner, inputs.snapshots[ep], env, max_plays, seed + k)
                paths.append(("policy", f"policy after {ep} episodes", xy, ok))
                status.done()
            status(f"rollout of the final policy (after {doc['episodes']} episodes)")
            xy, ok = policy_trajectory(learner, final_state, env, max_plays, seed + len(traj_eps))
            paths.append(("policy", f"final policy (after {doc['episodes']} episodes)", xy, ok))
            status.done()
            status("rollouts of the greedy and DP controllers")
            greedy = make_controller("greedy", plate, target, tolerance_mm=tolerance)
            paths.append(("greedy", "greedy controller",
                          *controller_trajectory("greedy", greedy, plate, start, target, tolerance, max_plays, seed)))
            dp_path = None
            if dp is not None:
                dp_xy, dp_ok = controller_trajectory("dp", dp, plate, start, target, tolerance, max_plays, seed)
                paths.append(("dp", "DP optimum", dp_xy, dp_ok))
                dp_path = dp_xy
            status.done()
            figs["trajectories"] = fig_trajectories(paths, start, target, tolerance, plate.plate_size_mm,
                                                     tmp / "trajectories.png")
            status.done()
            learner.load_state_dict(final_state)
            note_chosen = inputs.note is None
            q_note = int(np.argmax(learner.q_values(start[None])[0])) if note_chosen else int(inputs.note)
            q_left_out = None
            if not one:
                q_left_out = (f"Q-value maps (Fig. 4a) are left out: this run moves {inputs.n_particles} particles, "
                              f"so Q is a function of {2 * inputs.n_particles} coordinates and has no map over the "
                              "plate.")
            else:
                if not q_eps:
                    q_left_out = ("Q-value maps after earlier episodes are left out: the run folder has no weights "
                                  "of earlier episodes (q_snapshots.pt, kept by chladni train); only the final "
                                  "policy's map is shown.")
                figs["q_maps"] = fig_q_maps(learner, q_states, q_note, plate.notes, start, target,
                                             tolerance, plate.plate_size_mm, tmp / "q_maps.png", status)
                for _ in q_states:
                    status.done()
                learner.load_state_dict(final_state)
            if dp is not None:
                status("drawing the DP optimum")
                figs["dp"] = fig_dp(dp, dp_path, start, target, tolerance, max_plays, plate.plate_size_mm,
                                     tmp / "dp_value.png")
            status.done()
            status(f"drawing the plate's fields ({plate.n_notes} notes)")
            from chladni_models.plates.plotting import plot_fields

            figs["fields"] = plot_fields(plate, tmp / "fields.png", title=f"Mean displacement per play of each "
                                         f"of the {plate.n_notes} notes (after Fig. 7)")
            status.done()
            metrics: dict[str, Any] = {"summary": headline, "evaluation": ev, "q_map_note": q_note,
                                       "q_map_note_name": str(plate.notes["name"].iloc[q_note]),
                                       "episodes": int(inputs.log["episode"].max()),
                                       "transitions": int(inputs.log["n_transitions"].max())
                                       if inputs.log["n_transitions"].notna().any() else None,
                                       "diverged": diverged, "sections_left_out": []}
            fit_html = ""
            if inputs.truth is not None:
                from chladni_models.plates.compare import compare_models

                status("comparing the plate model with the truth")
                cmp = compare_models(plate, inputs.truth, inner_fraction=0.8)
                metrics["fit_vs_truth"] = {k: cmp[k] for k in ("rmse_mm", "median_relative_rmse",
                                                              "p90_relative_rmse", "median_angle_error_deg",
                                                              "median_noise_std_ratio")}
                fit_html = (f"<h3>How well the plate model fits the ground truth</h3><p>Compared node by node on "
                            f"the truth's grid over the inner 80 % of the plate (<code>"
                            f"{html.escape(str(inputs.truth_path or 'the truth'))}</code>):</p>"
                            + fit_table(cmp, plate.notes))
                status.done()
            else:
                fit_html = note_html("The fit of the plate model against a ground truth is left out: no truth plate "
                                     "was given (<code>--truth</code>).")
                metrics["sections_left_out"].append("fit_vs_truth")
            if q_left_out:
                metrics["sections_left_out"].append("q_maps" if "q_maps" not in figs else "q_maps_before_final")
            if dp is None:
                metrics["sections_left_out"].append("dp_map")
            status("writing index.html")
            created = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
            page = page_html(inputs, ev, figs, lead, diverged, note_chosen, q_left_out, fit_html, origin, command,
                         created, seed, note_label(plate.notes, q_note, index=True))
            with atomic_path(tmp / "metrics.json") as m:
                m.write_text(json.dumps(json_safe(metrics), indent=2) + "\n")
            (tmp / "index.html").write_text(page, encoding="utf-8")
            status.done()
    finally:
        status.close()
        learner.load_state_dict(final_state)
    return out / "index.html"
