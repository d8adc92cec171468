"""`chladni report` and `chladni evaluate` agree; the report's inputs are checked before anything is written; the
page a scientist reads (summary, warnings, notes for left-out sections, figures after the paper); the figures'
axes and formats; the Wilson interval; and (slow) the page rendered by a real browser."""

from __future__ import annotations

import base64
import json
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from chladni_models.core.errors import InputError
from chladni_models.core.fileio import read_parquet_table, write_parquet_table
from chladni_models.runs.evaluation import evaluate_run, read_evaluation, wilson_interval
from pipelines._common import default_of
from pipelines.cli import build_parser, main

#: Small settings that keep the report's own rollouts and its DP fast.
FAST = ["--rollouts", "4", "--max-plays", "60", "--dp-grid", "31"]


@pytest.fixture(scope="module")
def plate(tmp_path_factory):
    """A reference plate of 12 notes (C6-B6) on a coarse grid: every figure of the report, drawn fast."""
    from chladni_models.plates.reference import reference_plate

    path = tmp_path_factory.mktemp("plate") / "ref.parquet"
    reference_plate(0, grid=26, n_notes=12).write(path)
    return path


def _train(plate, out, start="10,10", target="15,15", episodes=12):
    assert main(["train", "--model", str(plate), "--start", start, "--target", target, "--episodes", str(episodes),
                 "--max-plays", "30", "--eval-every", "2", "--eval-rollouts", "4", "--eval-max-plays", "40",
                 "--out", str(out)]) == 0


@pytest.fixture(scope="module")
def run1(plate, tmp_path_factory):
    """One particle, 12 episodes (snapshots after 1, 5 and 10 episodes) and its evaluation file."""
    home = tmp_path_factory.mktemp("run1")
    _train(plate, home / "run")
    assert main(["evaluate", str(home / "run"), "--model", str(plate), "--rollouts", "4", "--max-plays", "60",
                 "--dp-grid", "31", "--seed", "2", "--out", str(home / "evaluation.json")]) == 0
    return home / "run", home / "evaluation.json"


@pytest.fixture(scope="module")
def run2(plate, tmp_path_factory):
    """Two particles, 3 episodes."""
    home = tmp_path_factory.mktemp("run2")
    _train(plate, home / "run", start="10,10;30,30", target="15,15;35,20", episodes=3)
    return home / "run"


def _report(run, out, *extra):
    return main(["report", str(run), *extra, "--out", str(out)])


def _no_leftovers(folder: Path) -> None:
    assert not [p.name for p in folder.parent.iterdir() if p.name.startswith(f".{folder.name}.")]


@pytest.fixture(scope="module")
def report1(plate, run1, tmp_path_factory):
    """The report of run1 with its evaluation file and the plate as truth, and what the command printed."""
    import contextlib
    import io

    run, evaluation = run1
    out = tmp_path_factory.mktemp("report1") / "report"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert _report(run, out, "--model", str(plate), "--truth", str(plate), "--evaluation", str(evaluation)) == 0
    return out, printed.getvalue()


def test_report_shows_exactly_the_evaluation_file(run1, report1):
    _, evaluation = run1
    out, printed = report1
    assert printed.strip() == str((out / "index.html").resolve())
    doc = read_evaluation(evaluation)
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["evaluation"] == json.loads(json.dumps(doc).replace("NaN", "null"))
    page = (out / "index.html").read_text()
    lead = re.search(r'<p class="lead">(.*?)</p>', page, re.S).group(1)
    pct = f"{100 * doc['success_rate']:.0f} %"
    assert f"{pct} success" in lead and f"of {doc['rollouts']} simulated rollouts" in lead
    ratio = doc["median_plays"] / doc["baselines"]["dp"]["median_plays"]
    assert f"{ratio:.2f}x the DP optimum" in lead and metrics["summary"].startswith(f"{pct} success")
    assert metrics["summary"].endswith(" on ref.parquet.")  # the headline names the plate it was made on
    low, high = doc["success_rate_ci95"]
    assert f"{100 * low:.0f}\u2013{100 * high:.0f} %" in page
    # The figures named after the paper, every one embedded, and the provenance and citation.
    for fig in ("Fig. 4a", "Fig. 4b", "Fig. 4c", "Fig. 5", "Fig. 7"):
        assert fig in page, fig
    assert page.count("data:image/png;base64,") == len(list(out.glob("*.png"))) == 7
    assert "Latifi" in page and "IEEE Access" in page
    assert doc["seed"] == 2 and "seed 2" in page
    assert str(evaluation) in page and "sha256" in page and "chladni train" in page
    assert metrics["fit_vs_truth"]["median_relative_rmse"] == 0.0
    assert metrics["sections_left_out"] == [] and metrics["diverged"] is None
    assert 'class="warning"' not in page  # a healthy run that reaches its target: no warning


def test_report_without_an_evaluation_uses_evaluate_run_s_defaults(plate, run1, tmp_path, monkeypatch):
    run, _ = run1
    # chladni evaluate's defaults are evaluate_run's (one constant each) ...
    args = build_parser("evaluate").parse_args(["evaluate", "RUN", "--model", "M"])
    assert (args.rollouts, args.max_plays, args.seed) == tuple(evaluate_run.__kwdefaults__[k]
                                                               for k in ("rollouts", "max_plays", "seed"))
    # ... and the report passes none of its own: change evaluate_run's, and the report follows.
    monkeypatch.setitem(evaluate_run.__kwdefaults__, "rollouts", 3)
    monkeypatch.setitem(evaluate_run.__kwdefaults__, "max_plays", 40)
    monkeypatch.setitem(evaluate_run.__kwdefaults__, "seed", 5)
    out = tmp_path / "report"
    assert _report(run, out, "--model", str(plate), "--dp-grid", "31") == 0
    shown = json.loads((out / "metrics.json").read_text())["evaluation"]
    assert (shown["rollouts"], shown["max_plays"], shown["seed"]) == (3, 40, 5)
    # And the numbers are those chladni evaluate gives with the same options.
    again = evaluate_run(run, plate, dp_grid=31).as_dict()
    assert json.loads(json.dumps(again).replace("NaN", "null")) == shown


def test_report_options_default_to_nothing_so_that_evaluate_run_decides():
    args = build_parser("report").parse_args(["report", "RUN", "--out", "O"])
    assert args.rollouts is args.max_plays is args.seed is args.dp_grid is args.evaluation is None
    help_text = build_parser("report").commands["report"].format_help()
    assert f"default: {default_of(evaluate_run, 'rollouts')}" in help_text


@pytest.mark.parametrize("extra, message", [
    (["--truth", "{d}/absent.parquet"], "absent.parquet: no such file"),
    (["--model", "{d}/absent.parquet"], "absent.parquet: no such file"),
    (["--evaluation", "{d}/absent.json"], "absent.json: no such file"),
    (["--evaluation", "{d}/broken.json"], "broken.json: not a readable JSON evaluation"),
    (["--evaluation", "{d}/other.json"], "other.json: is the evaluation of another run: train_seed 7"),
    (["--evaluation", "{d}/unrecorded.json"], "unrecorded.json: does not record the plate model and policy it was "
                                              "made on"),
    (["--evaluation", "{d}/retrained.json"], "retrained.json: is the evaluation of another policy"),
    (["--model", "{d}/plate_b.parquet", "--evaluation", "{e}"],
     "evaluation.json: was made on another plate model (ref.parquet) than the report's plate_b.parquet"),
    (["--evaluation", "{e}", "--rollouts", "9"], "--rollouts is for the report's own evaluation"),
    (["--evaluation", "{e}", "--seed", "9"], "--seed 9 differs from the seed 2"),
    (["--note", "Z9"], "unknown note 'Z9'"),
    (["--rollouts", "0"], "--rollouts must be at least 1"),
])
def test_bad_inputs_are_refused_before_anything_is_written(run1, tmp_path, capsys, extra, message):
    run, evaluation = run1
    (tmp_path / "broken.json").write_text("{not json")
    other = json.loads(evaluation.read_text())
    other["train_seed"] = 7
    (tmp_path / "other.json").write_text(json.dumps(other))
    # An evaluation of an older chladni evaluate (no record of what it was made of), one of another policy, and
    # another plate with the same notes that the evaluation was not made on.
    unrecorded = {k: v for k, v in json.loads(evaluation.read_text()).items() if not k.endswith("_sha256")}
    (tmp_path / "unrecorded.json").write_text(json.dumps(unrecorded))
    (tmp_path / "retrained.json").write_text(json.dumps({**json.loads(evaluation.read_text()),
                                                         "policy_sha256": "0" * 64}))
    if "plate_b" in " ".join(extra):
        from chladni_models.plates.reference import reference_plate

        reference_plate(1, grid=26, n_notes=12).write(tmp_path / "plate_b.parquet")
    out = tmp_path / "report"
    args = [a.format(d=tmp_path, e=evaluation) for a in extra]
    assert _report(run, out, *args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert not out.exists()
    _no_leftovers(out)


def test_an_existing_report_is_kept_without_force_and_replaced_with_it(plate, run1, tmp_path, capsys):
    run, evaluation = run1
    out = tmp_path / "report"
    out.mkdir()
    (out / "index.html").write_text("the old report")
    args = ["--model", str(plate), "--evaluation", str(evaluation)]
    assert _report(run, out, *args) == 2
    assert "exists; use --force" in capsys.readouterr().err
    assert (out / "index.html").read_text() == "the old report"
    # A failure with --force leaves the old report as it was.
    assert _report(run, out, *args, "--truth", str(tmp_path / "absent.parquet"), "--force") == 2
    assert (out / "index.html").read_text() == "the old report"
    assert _report(run, out, *args, "--force") == 0
    assert "the old report" not in (out / "index.html").read_text()
    _no_leftovers(out)


def test_note_by_name(plate, run1, report1, tmp_path):
    run, evaluation = run1
    out = tmp_path / "report"
    assert _report(run, out, "--model", str(plate), "--evaluation", str(evaluation), "--note", "a6") == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["q_map_note_name"] == "A6"
    assert "Q of playing A6, 1.76 kHz (note 9)" in (out / "index.html").read_text()
    # By default: the note the final policy plays at the start.
    default = json.loads((report1[0] / "metrics.json").read_text())
    assert "the one the final policy plays at the start" in (report1[0] / "index.html").read_text()
    assert default["q_map_note_name"] != "" and isinstance(default["q_map_note"], int)


def test_several_particles_say_which_sections_are_left_out(plate, run2, tmp_path):
    out = tmp_path / "report"
    assert _report(run2, out, "--model", str(plate), *FAST[:4]) == 0
    page = (out / "index.html").read_text()
    metrics = json.loads((out / "metrics.json").read_text())
    assert {"q_maps", "dp_map", "fit_vs_truth"} <= set(metrics["sections_left_out"])
    assert "Q-value maps (Fig. 4a) are left out: this run moves 2 particles" in page
    assert "The map of the DP optimum is left out" in page
    assert "Not evaluated: DP optimum (DP moves one particle)" in page
    assert "dp" not in metrics["evaluation"]["baselines"]
    assert "the 2 particles" in re.search(r'<p class="lead">(.*?)</p>', page, re.S).group(1)


def test_a_diverged_run_is_flagged(plate, run1, tmp_path):
    run, evaluation = run1
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    log, meta = read_parquet_table(copy / "learning_log.parquet")
    log.loc[log["episode"] >= 7, "delta_q"] = 1e18
    write_parquet_table(log, copy / "learning_log.parquet", meta)
    out = tmp_path / "report"
    assert _report(copy, out, "--model", str(plate), "--evaluation", str(evaluation)) == 0
    page = (out / "index.html").read_text()
    assert '<p class="warning">Training diverged: delta_Q reached 1e+18 at episode 7' in page
    assert "Training diverged" in re.search(r"<strong>(.*?)</strong>", page).group(1)
    assert json.loads((out / "metrics.json").read_text())["diverged"]["episode"] == 7


def test_evaluate_refuses_a_folder_as_out_before_any_rollout(plate, run1, tmp_path, capsys):
    run, _ = run1
    assert main(["evaluate", str(run), "--model", str(plate), "--out", str(tmp_path)]) == 2
    assert f"{tmp_path}: is a folder" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


def test_evaluation_reads_documents_written_before_plays_were_plays(run1, tmp_path):
    _, evaluation = run1
    doc = json.loads(evaluation.read_text())
    old = {k.replace("plays", "steps") if k in ("median_plays", "max_plays") else k: v for k, v in doc.items()}
    old["baselines"] = {k: {kk.replace("plays", "steps"): vv for kk, vv in v.items()}
                        for k, v in doc["baselines"].items()}
    for key in ("success_rate_ci95", "dp_grid"):
        old.pop(key, None)
    (tmp_path / "old.json").write_text(json.dumps(old))
    again, now = read_evaluation(tmp_path / "old.json"), read_evaluation(evaluation)
    assert json.dumps(again, sort_keys=True) == json.dumps({k: v for k, v in now.items() if k != "dp_grid"},
                                                           sort_keys=True)
    (tmp_path / "half.json").write_text(json.dumps({k: v for k, v in doc.items() if k != "success_rate"}))
    with pytest.raises(InputError, match="half.json: the policy's summary lacks success_rate"):
        read_evaluation(tmp_path / "half.json")


def test_wilson_interval_matches_statsmodels_and_ends_exactly_at_0_and_1():
    from statsmodels.stats.proportion import proportion_confint

    for k, n in ((0, 10), (3, 10), (95, 100), (100, 100), (1, 1)):
        assert wilson_interval(k, n) == pytest.approx(proportion_confint(k, n, method="wilson"), abs=1e-12)
    assert wilson_interval(0, 20)[0] == 0.0 and wilson_interval(20, 20)[1] == 1.0
    assert wilson_interval(20, 20)[0] == pytest.approx(0.8389, abs=1e-4)
    assert wilson_interval(0, 0) == (0.0, 1.0)


def test_fields_plot_has_mm_axes_note_names_and_a_labelled_colour_bar(reference0, tmp_path, monkeypatch):
    import chladni_models.plates.plotting as plotting

    shown = {}

    def keep(fig, path, **options):
        shown["fig"] = fig
        return Path(path)

    monkeypatch.setattr(plotting, "save_figure", keep)
    plotting.plot_fields(reference0, tmp_path / "fields.png")
    fig = shown["fig"]
    panels = [ax for ax in fig.axes if ax.get_title()]
    assert len(panels) == reference0.n_notes
    for ax, (_, note) in zip(panels, reference0.notes.iterrows(), strict=True):
        assert ax.get_title().startswith(f"{note['name']}, {note['frequency_hz'] / 1000:.2f} kHz")
        assert ax.get_xlim() == (0, 50) and ax.get_ylim() == (50, 0)  # mm, y down
        assert [t.get_text() for t in ax.get_xticklabels()] == ["0", "25", "50"]
    assert {ax.get_xlabel() for ax in panels} == {"x (mm)", ""} and "y (mm, down)" in {ax.get_ylabel() for ax in panels}
    bar = [ax for ax in fig.axes if not ax.get_title()][-1]
    assert "(mm)" in bar.get_ylabel()


@pytest.mark.parametrize("suffix, magic", [(".png", b"\x89PNG"), (".pdf", b"%PDF"), (".svg", b"<?xml")])
def test_fields_plot_writes_the_format_of_its_suffix(reference0, tmp_path, suffix, magic):
    from chladni_models.plates.plotting import plot_fields
    from chladni_models.plates.reference import reference_plate

    path = plot_fields(reference_plate(0, grid=6, n_notes=3), tmp_path / f"fields{suffix}")
    assert path.read_bytes()[:len(magic)] == magic


def test_fields_plot_refuses_other_formats_before_drawing(reference0, tmp_path):
    from chladni_models.plates.plotting import plot_fields

    message = r"fields\.jpg: unsupported figure format \('\.jpg'\); use \.png, \.pdf, \.svg"
    with pytest.raises(InputError, match=message):
        plot_fields(reference0, tmp_path / "fields.jpg")
    assert not list(tmp_path.iterdir())


# ---------------------------------------------------------------------------------------------- in a real browser
def _dom(browser: str, page: Path, tmp_path: Path) -> str:
    profile = tmp_path / "profile"
    profile.mkdir()
    out = subprocess.run([browser, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                          "--disable-component-update", "--disable-sync", "--no-first-run",
                          f"--user-data-dir={profile}", "--dump-dom", page.resolve().as_uri()],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout


@pytest.mark.slow
def test_report_renders_in_a_real_browser_with_every_image(report1, tmp_path):
    browser = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")
    if browser is None:
        pytest.skip("no Chromium on PATH (apt-get install chromium) to render the report in")
    out, _ = report1
    dom = _dom(browser, out / "index.html", tmp_path)
    sources = re.findall(r'<img[^>]*\ssrc="([^"]+)"', dom)
    assert len(sources) == 7, sources[:3]
    for src in sources:
        if src.startswith("data:"):
            head, data = src.split(",", 1)
            assert head == "data:image/png;base64" and base64.b64decode(data)[:4] == b"\x89PNG"
        else:
            assert (out / src).is_file(), src
    # Every link to a figure file points at one that exists.
    for href in re.findall(r'<a href="([^"]+)"', dom):
        assert (out / href).is_file(), href
    lead = re.search(r'<p class="lead">(.*?)</p>', dom, re.S)
    assert lead and "success" in lead.group(1) and "simulated rollouts" in lead.group(1)
    assert dom.count("<figcaption>") == 7 and "Provenance" in dom

