import json
import subprocess
import sys

import numpy as np
import pytest
import scipy.io

from chladni_models import PlateModel
from pipelines.cli import main


def run_cli(*args, cwd=None):
    """Run the real console entry point in a subprocess (as a user would)."""
    return subprocess.run([sys.executable, "-m", "pipelines", *map(str, args)], capture_output=True,
                          text=True, cwd=cwd)


def test_help_lists_the_commands():
    out = run_cli("--help")
    assert out.returncode == 0
    for command in ("import-mat", "synth-plate", "info", "compare", "report", "export"):
        assert command in out.stdout
    for command in ("import-mat", "synth-plate", "info", "compare", "export"):
        assert run_cli(command, "--help").returncode == 0
    # export comes right after report, the last stage it exports from.
    names = [c.name for c in __import__("pipelines.cli", fromlist=["COMMANDS"]).COMMANDS]
    assert names.index("export") == names.index("report") + 1


def test_synth_info_compare_round_trip(tmp_path, capsys):
    ref = tmp_path / "ref.parquet"
    assert main(["synth-plate", "--seed", "2", "--grid", "21", "--out", str(ref)]) == 0
    again = tmp_path / "again.parquet"
    assert main(["synth-plate", "--seed", "2", "--grid", "21", "--out", str(again)]) == 0
    a, b = PlateModel.read(ref), PlateModel.read(again)
    np.testing.assert_array_equal(a.dx_mm, b.dx_mm)
    capsys.readouterr()
    assert main(["compare", str(ref), str(ref), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["median_relative_rmse"] == 0.0 and result["rmse_mm"] == 0.0
    assert len(result["per_note"]) == 52 and all(p["rmse_mm"] == 0.0 for p in result["per_note"])
    assert result["median_noise_std_ratio"] == 1.0
    # A different plate on a different grid is resampled and differs.
    other = tmp_path / "other.parquet"
    assert main(["synth-plate", "--seed", "3", "--grid", "31", "--out", str(other)]) == 0
    capsys.readouterr()
    assert main(["compare", str(other), str(ref), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["resampled"] and result["median_relative_rmse"] > 0.5
    png = tmp_path / "fields.png"
    assert main(["info", str(ref), "--plot", str(png), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["n_notes"] == 52 and info["grid_shape"] == [21, 21]
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_compare_resampling_small_error_for_same_plate(tmp_path, capsys):
    fine, coarse = tmp_path / "fine.parquet", tmp_path / "coarse.parquet"
    main(["synth-plate", "--seed", "1", "--grid", "61", "--out", str(fine)])
    main(["synth-plate", "--seed", "1", "--grid", "21", "--out", str(coarse)])
    capsys.readouterr()
    main(["compare", str(fine), str(coarse), "--json"])
    result = json.loads(capsys.readouterr().out)
    assert result["resampled"] and 0 < result["median_relative_rmse"] < 0.05


@pytest.fixture()
def bad_files(tmp_path):
    (tmp_path / "text.mat").write_text("not matlab at all")
    scipy.io.savemat(tmp_path / "nogrid.mat", {"x": np.zeros(2)})
    main(["synth-plate", "--seed", "0", "--grid", "5", "--notes", "3", "--out", str(tmp_path / "ok.parquet")])
    data = (tmp_path / "ok.parquet").read_bytes()
    (tmp_path / "cut.parquet").write_bytes(data[:100])
    (tmp_path / "foreign.parquet").write_bytes(b"PAR1" + b"\0" * 50 + b"PAR1")
    return tmp_path


@pytest.mark.parametrize("args, message", [
    (["import-mat", "{d}/text.mat", "--out", "{d}/out.parquet"], "text.mat: not a readable MATLAB"),
    (["import-mat", "{d}/nogrid.mat", "--out", "{d}/out.parquet"], "nogrid.mat: no 'mapGrid'"),
    (["import-mat", "{d}/absent.mat", "--out", "{d}/out.parquet"], "absent.mat: no such file"),
    (["info", "{d}/cut.parquet"], "cut.parquet: not a readable Parquet plate model"),
    (["info", "{d}/foreign.parquet"], "foreign.parquet: not a readable Parquet"),
    # The lab's maps where a plate model is read, a plate model where the maps are, and an existing output.
    (["info", "{d}/nogrid.mat"], "nogrid.mat: is a MATLAB .mat file, not a Parquet plate model: chladni import-mat"),
    (["import-mat", "{d}/ok.parquet", "--out", "{d}/out.parquet"], "ok.parquet: is a Parquet file (a plate model?), "
                                                                   "not a MATLAB .mat file"),
    (["compare", "{d}/ok.parquet", "{d}/absent.parquet"], "absent.parquet: no such file"),
    (["info", "{d}/ok.parquet", "--plot", "{d}/fields.jpg"], "fields.jpg: unsupported figure format ('.jpg')"),
    (["info", "{d}/absent.parquet", "--plot", "{d}/fields"], "fields: unsupported figure format (no suffix)"),
])
def test_bad_input_one_line_exit_2_no_output(bad_files, args, message):
    out = run_cli(*[a.format(d=bad_files) for a in args])
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0] and "Traceback" not in out.stderr
    assert not (bad_files / "out.parquet").exists()
    assert not list(bad_files.glob(".*.tmp"))


def test_non_positive_plate_size_is_rejected(bad_files):
    out = run_cli("import-mat", bad_files / "nogrid.mat", "--plate-size-mm", "-5", "--out", bad_files / "o.parquet")
    assert out.returncode == 2 and "must be positive" in out.stderr
    assert not (bad_files / "o.parquet").exists()


@pytest.mark.parametrize("suffix, magic", [(".pdf", b"%PDF-"), (".svg", b"<?xml"), (".PNG", b"\x89PNG")])
def test_info_plot_writes_the_format_of_its_suffix(bad_files, suffix, magic):
    plot = bad_files / f"fields{suffix}"
    assert main(["info", str(bad_files / "ok.parquet"), "--plot", str(plot)]) == 0
    assert plot.read_bytes()[:len(magic)] == magic


def test_a_mistyped_option_is_one_line_with_a_suggestion(capsys):
    # Unknown beside the required options, and in place of a required one: both name the option meant.
    assert main_exit(["simulate", "--model", "x", "--start", "1,1", "--target", "2,2", "--rolouts", "3"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown option --rolouts: did you mean --rollouts?" in err[0]
    assert main_exit(["simulate", "--mdoel", "x", "--start", "1,1", "--target", "2,2"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "did you mean --model?" in err[0] and err[0].startswith("chladni simulate: error:")


def test_quiet_and_verbose_work_after_the_command_too():
    from pipelines.cli import build_parser

    words = ["synth-plate", "--out", "x.parquet"]
    parse = build_parser("synth-plate").parse_args
    after = parse([*words, "-q"])
    assert after.quiet and not after.verbose
    before = parse(["-q", *words])          # a global one is kept (the command's own default does not reset it)
    assert before.quiet
    assert parse([*words, "-vv"]).verbose == 2 and parse(["-v", *words]).verbose == 1
    assert not parse(words).quiet and not parse(words).verbose


def main_exit(argv):
    """``main(argv)``'s exit code, also when argparse exits (bad options)."""
    try:
        return main(argv)
    except SystemExit as exc:
        return exc.code


def test_an_input_error_survives_pickling():
    """Raised in a worker process (a Dask worker, a process pool), it reaches the command line as it was."""
    import pickle

    from chladni_models.core.errors import InputError

    for error in (InputError("rec/plays.csv", "row 3: unknown note"), InputError(None, "--jobs must be at least 1")):
        back = pickle.loads(pickle.dumps(error))
        assert type(back) is InputError and (back.path, back.problem, str(back)) == (error.path, error.problem,
                                                                                      str(error))
