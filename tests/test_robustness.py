"""Output faults and kills over every command: one line, exit code 2 (143/130 for a kill), nothing lost.

The matrix (:data:`CASES`) gives each command its outputs' faults: a file output that is a folder, that names
a folder (trailing separator), whose parent is a file, in a read-only folder (skipped as root, who ignores
permissions), on a full disk (``RLIMIT_FSIZE`` in the child: writes past the limit fail with ``File too
large``, also for root); a folder output that is a file, whose parent is a file, that exists without
``--force``, in a read-only folder, on a full disk. Every case checks exit code 2, exactly one line on stderr
naming the path, no traceback, the case's folder unchanged byte for byte (a pre-existing output survives) and
no temporary file left (``.*.tmp``, ``.*.partial-*``, ``.*.old-*``). The faults found before any work run in
this process (fast); the full disk runs the real command in a subprocess.

The kill tests start a command with ``--jobs 2`` as a subprocess, wait for its worker processes, signal it and
check that the whole process tree is gone, the exit code and the one line, and that a pre-existing output is
untouched. One small one (SIGTERM to ``chladni fit``) runs by default; the rest are ``slow``.
"""

from __future__ import annotations

import hashlib
import json
import os
import resource
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import scipy.io
from test_rig_support import rig_doc

from pipelines.cli import COMMANDS, main

#: The file-size limit of a full-disk case: below every output, above nothing the commands need to write.
FULL_DISK_BYTES = 512
#: Leftovers that a failed or killed run must not leave beside its outputs.
LEFTOVERS = (".*.tmp", ".*.partial-*", ".*.old-*")
#: What a pre-existing output holds in the cases that have one.
PREVIOUS = b"the previous output, which must survive\n"


# ------------------------------------------------------------------------------------------------ inputs
@pytest.fixture(scope="session")
def inputs(tmp_path_factory) -> dict[str, Path]:
    """One small input of every kind the commands read: a plate model, lab maps, a recording, its tracks and
    samples, a trained run and its evaluation (about 10 s)."""
    from chladni_models.plates.reference import reference_plate
    from chladni_models.recordings.synthetic import SynthRecordingParameters, synth_recording

    d = tmp_path_factory.mktemp("inputs")
    plate = reference_plate(0, grid=11, n_notes=3)
    plate.write(d / "plate.parquet")
    _write_maps(d / "maps.mat")
    synth_recording(plate, d / "rec", SynthRecordingParameters(n_particles=30, plays_per_note=1, size_px=256, seed=1),
                    progress=False)
    steps = [
        ["track", d / "rec", "--out", d / "tracks.parquet"],
        ["samples", d / "tracks.parquet", "--recording", d / "rec", "--out", d / "samples.parquet"],
        ["train", "--model", d / "plate.parquet", "--start", "10,10", "--target", "20,10", "--episodes", "2",
         "--max-plays", "20", "--eval-every", "1", "--eval-rollouts", "2", "--eval-max-plays", "20", "--out",
         d / "run"],
        ["evaluate", d / "run", "--model", d / "plate.parquet", "--rollouts", "2", "--max-plays", "20",
         "--baselines", "random", "--out", d / "evaluation.json"],
    ]
    for step in steps:
        assert main([str(a) for a in step]) == 0, step
    reference_plate(0).write(d / "rig_plate.parquet")
    (d / "rig.json").write_text(json.dumps(SMALL_VIRTUAL_RIG))
    (d / "sweep.toml").write_text(SMALL_SWEEP.format(plate=d / "plate.parquet"))
    return {"plate": d / "plate.parquet", "maps": d / "maps.mat", "recording": d / "rec",
            "tracks": d / "tracks.parquet", "samples": d / "samples.parquet", "run": d / "run",
            "evaluation": d / "evaluation.json", "rig": d / "rig.json", "rig_plate": d / "rig_plate.parquet",
            "sweep": d / "sweep.toml"}


#: A sweep of one small cell on the inputs' plate model.
SMALL_SWEEP = """
name = "tiny"
algorithms = ["nfq"]
episodes = [2]
seeds = [0]
[plates]
p = {{ model = "{plate}" }}
[tasks.one]
start = [[10, 10]]
target = [[20, 10]]
[training]
eval_every = 1
max_plays = 20
[evaluation]
rollouts = 2
max_plays = 20
baselines = ["random"]
"""

#: A virtual rig small enough for the matrix: 256 x 256 px in the clean look (plays of the models' 500 ms).
SMALL_VIRTUAL_RIG = rig_doc(**{"camera.frame_px": 256, "camera.look": "clean", "settle_ms": 1})


def _write_maps(path: Path) -> None:
    """A small file of the lab's MATLAB maps: three notes on a 5 x 4 grid, with their modeInfo."""
    rng = np.random.default_rng(0)
    grid = np.empty((1, 3), dtype=[("gU", "O"), ("gV", "O"), ("STD", "O")])
    for i in range(3):
        grid[0, i] = (rng.normal(0, 0.01, (5, 4)), rng.normal(0, 0.01, (5, 4)), rng.uniform(0, 0.01, (5, 4)))
    info = np.empty((1, 1), dtype=[("freq", "O"), ("amp", "O"), ("duration", "O")])
    info[0, 0] = (np.array([[1046.52, 1108.73, 1174.66]]), np.array([[0.5, 0.6, 0.7]]), np.array([[500, 500, 500]]))
    scipy.io.savemat(path, {"mapGrid": grid, "modeInfo": info})


# ------------------------------------------------------------------------------------------------ the matrix
@dataclass(frozen=True)
class Command:
    """How to run one command on the small inputs with its output at ``out``."""

    name: str
    output: str
    """File name of the output (its suffix picks the format of some)."""
    args: Callable[[dict[str, Path], str], list]
    folder: bool = False
    """Whether the output is a folder (refused when it exists, unless --force)."""
    quiet: bool = False
    """Run with -q: the command logs warnings about the tiny inputs (a fit of 30 samples a note) that would be
    lines on stderr before the one of the fault."""
    exists: str | None = None
    """For a folder output that --force cannot replace, the words refusing an existing folder. A rig session is
    written play by play into a new folder (a crash keeps every play) and a sweep's folder is resumed, not
    replaced, so neither has --force: a foreign folder is refused, and the full disk hits a new folder."""


COMMANDS_UNDER_TEST = (
    Command("synth-plate", "plate.parquet", lambda i, out: ["--grid", "11", "--notes", "3", "--out", out]),
    Command("import-mat", "plate.parquet", lambda i, out: [i["maps"], "--out", out]),
    Command("info", "fields.png", lambda i, out: [i["plate"], "--plot", out]),
    Command("compare", "comparison.json", lambda i, out: [i["plate"], i["plate"], "--out", out]),
    Command("synth-recording", "rec", lambda i, out: ["--truth", i["plate"], "--particles", "30",
                                                      "--plays-per-note", "1", "--size", "256", "--out", out],
            folder=True),
    Command("track", "tracks.parquet", lambda i, out: [i["recording"], "--out", out]),
    Command("samples", "samples.parquet", lambda i, out: [i["tracks"], "--recording", i["recording"], "--out", out]),
    Command("fit", "plate.parquet", lambda i, out: [i["samples"], "--grid", "11", "--min-samples", "5", "--out", out],
            quiet=True),
    Command("fit-video", "plate.parquet", lambda i, out: [i["recording"], "--grid", "11", "--min-samples", "5",
                                                          "--out", out], quiet=True),
    Command("simulate", "trajectories.parquet", lambda i, out: ["--model", i["plate"], "--start", "10,10", "--target",
                                                                "20,10", "--rollouts", "2", "--max-plays", "20",
                                                                "--controller", "random", "--out", out]),
    Command("train", "run", lambda i, out: ["--model", i["plate"], "--start", "10,10", "--target", "20,10",
                                            "--episodes", "2", "--max-plays", "20", "--eval-every", "1",
                                            "--eval-rollouts", "2", "--eval-max-plays", "20", "--out", out],
            folder=True),
    Command("evaluate", "evaluation.json", lambda i, out: [i["run"], "--model", i["plate"], "--rollouts", "2",
                                                           "--max-plays", "20", "--baselines", "random", "--out", out]),
    Command("report", "report", lambda i, out: [i["run"], "--evaluation", i["evaluation"], "--dp-grid", "6", "--out",
                                                out], folder=True, quiet=True),
    Command("export", "plate.mat", lambda i, out: [i["plate"], "--out", out]),
    Command("assemble", "run", lambda i, out: ["--model", i["plate"], "--shape", "ring", "--particles", "4",
                                               "--plays", "3", "--frames", "2", "--out", out], folder=True),
    Command("rig", "check.png", lambda i, out: ["check", i["rig"], "--frames", "2", "--no-tone", "--out", out]),
    Command("control", "session", lambda i, out: ["--rig", i["rig"], "--controller", "greedy", "--model",
                                                  i["rig_plate"], "--start", "10,10", "--target", "12,10",
                                                  "--max-plays", "3", "--session", out],
            folder=True, exists="exists; a session is recorded into a new folder"),
    Command("sweep", "sweep", lambda i, out: [i["sweep"], "--workers", "1", "--out", out], folder=True,
            exists="exists and is not the output of chladni sweep"),
)


@dataclass(frozen=True)
class Fault:
    """One fault of an output: how to set it up in the case's folder (returns the output path to give the
    command) and the words its message must have."""

    name: str
    setup: Callable[[Path, str, bool], str]
    message: str
    for_files: bool = True
    for_folders: bool = True
    force: bool = False
    """Run with --force (folder outputs)."""
    subprocess: bool = False
    """Run the real command in a subprocess with a file-size limit (the full disk)."""


def _is_folder(d: Path, name: str, folder: bool) -> str:
    (d / name).mkdir()
    (d / name / "kept.txt").write_bytes(PREVIOUS)
    return str(d / name)


def _trailing_separator(d: Path, name: str, folder: bool) -> str:
    return str(d / name) + os.sep


def _is_file(d: Path, name: str, folder: bool) -> str:
    (d / name).write_bytes(PREVIOUS)
    return str(d / name)


def _parent_is_file(d: Path, name: str, folder: bool) -> str:
    (d / "parent").write_bytes(PREVIOUS)
    return str(d / "parent" / name)


def _read_only(d: Path, name: str, folder: bool) -> str:
    (d / "ro").mkdir()
    (d / "ro").chmod(0o555)
    return str(d / "ro" / name)


def _existing(d: Path, name: str, folder: bool) -> str:
    """A pre-existing output (for a folder output: a folder, replaced only with --force)."""
    return _is_folder(d, name, folder) if folder else _is_file(d, name, folder)


FAULTS = (
    Fault("out-is-a-folder", _is_folder, "is a folder", for_folders=False),
    Fault("out-names-a-folder", _trailing_separator, "ends with a path separator", for_folders=False),
    Fault("out-is-a-file", _is_file, "is a file; give a folder", for_files=False),
    Fault("parent-is-a-file", _parent_is_file, "is a file, not a folder"),
    Fault("exists-without-force", _is_folder, "exists; use --force", for_files=False),
    Fault("read-only-folder", _read_only, "is not writable"),
    # A pre-existing output that the failed write must keep (a folder output is replaced: --force).
    Fault("full-disk", _existing, "File too large", force=True, subprocess=True),
)


def _new_folder(d: Path, name: str, folder: bool) -> str:
    return str(d / name)


def _for_command(command: Command, fault: Fault) -> Fault:
    """``fault`` as it applies to ``command``: an output that --force cannot replace is refused when it exists,
    and its full disk hits a new folder."""
    if command.exists is None:
        return fault
    if fault.name == "exists-without-force":
        return Fault(fault.name, fault.setup, command.exists, for_files=False)
    if fault.force:
        return Fault(fault.name, _new_folder, fault.message, subprocess=fault.subprocess)
    return fault


def _cases():
    for command in COMMANDS_UNDER_TEST:
        for fault in (_for_command(command, f) for f in FAULTS):
            if fault.for_folders if command.folder else fault.for_files:
                marks = []
                if fault.name == "read-only-folder" and os.geteuid() == 0:
                    marks.append(pytest.mark.skip(reason="root ignores folder permissions (the full-disk case "
                                                         "covers a write that fails)"))
                yield pytest.param(command, fault, id=f"{command.name}-{fault.name}", marks=marks)


def _tree(root: Path) -> dict[str, str]:
    """Every file and folder under ``root``: its sha256 (a folder: ``"/"``), by relative path."""
    out = {}
    for path in sorted(root.rglob("*")):
        out[str(path.relative_to(root))] = "/" if path.is_dir() else hashlib.sha256(path.read_bytes()).hexdigest()
    return out


def _leftovers(root: Path) -> list[Path]:
    return [p for pattern in LEFTOVERS for p in root.rglob(pattern)]


def _limit_file_size(limit_bytes: int = FULL_DISK_BYTES) -> Callable[[], None]:
    """A ``preexec_fn`` that makes every write past ``limit_bytes`` fail as on a full disk (EFBIG)."""
    def limit() -> None:
        hard = resource.getrlimit(resource.RLIMIT_FSIZE)[1]
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, hard))
    return limit


def _default_sigint() -> None:
    """In a child before it starts: SIGINT back to the default, so Python installs its handler even when this
    suite runs in the background (where a non-interactive shell starts jobs with SIGINT ignored)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _run(argv: list, cwd: Path, capsys, caplog, limit_bytes: int | None = None) -> tuple[int, list[str]]:
    """Run ``chladni ARGV``: in this process, or with ``limit_bytes`` as a subprocess on a "full disk"; returns
    the exit code and the lines of stderr (log records included)."""
    words = [str(a) for a in argv]
    if limit_bytes is not None:
        done = subprocess.run([sys.executable, "-m", "pipelines", *words], capture_output=True, text=True, cwd=cwd,
                              preexec_fn=_limit_file_size(limit_bytes), timeout=120)
        code, err = done.returncode, done.stderr
    else:
        code = main(words)
        err = capsys.readouterr().err
        # Log records would be lines on a user's stderr (pytest holds them here).
        err += "".join(f"{r.levelname} {r.getMessage()}\n" for r in caplog.records if r.levelno >= 30)
    assert "Traceback" not in err, err
    return code, err.strip().splitlines()


def test_every_command_has_matrix_cases():
    assert [c.name for c in COMMANDS] == [c.name for c in COMMANDS_UNDER_TEST]


@pytest.mark.parametrize("command, fault", list(_cases()))
def test_output_fault(inputs, tmp_path, capsys, caplog, command, fault):
    case = tmp_path / "case"
    case.mkdir()
    out = fault.setup(case, command.output, command.folder)
    argv = [command.name, *command.args(inputs, out), *(["--force"] if fault.force and command.folder else []),
            *(["-q"] if command.quiet else [])]
    before = _tree(case)
    try:
        code, lines = _run(argv, tmp_path, capsys, caplog, FULL_DISK_BYTES if fault.subprocess else None)
    finally:
        if (case / "ro").exists():
            (case / "ro").chmod(0o755)
    assert code == 2 and len(lines) == 1, lines
    assert lines[0].startswith(f"chladni {command.name}: error: "), lines[0]
    assert fault.message in lines[0], lines[0]
    # The message names the output (or, for a folder output, the file in it that failed).
    assert out.rstrip(os.sep) in lines[0], lines[0]
    # Nothing is left, RUN_DIR.partial included: a fresh run that failed before its first checkpoint has nothing
    # to resume (an interrupted one keeps it, tested in tests/runs/test_resume.py).
    assert _tree(case) == before
    assert not _leftovers(tmp_path)


@pytest.mark.parametrize("existing", [False, True], ids=["new", "pre-existing"])
def test_fit_video_writes_its_three_outputs_all_or_none(inputs, tmp_path, capsys, caplog, existing):
    """The tracks table (about 100 kB) hits the limit; the plate model and the samples would fit under it."""
    outs = [tmp_path / name for name in ("plate.parquet", "tracks.parquet", "samples.parquet")]
    if existing:
        for path in outs:
            path.write_bytes(PREVIOUS)
    before = _tree(tmp_path)
    argv = ["fit-video", inputs["recording"], "--grid", "11", "--min-samples", "5", "--out", outs[0],
            "--tracks-out", outs[1], "--samples-out", outs[2], "-q"]
    code, lines = _run(argv, tmp_path, capsys, caplog, limit_bytes=60_000)
    assert code == 2 and len(lines) == 1 and f"{outs[1]}: cannot write (File too large)" in lines[0], lines
    assert _tree(tmp_path) == before and not _leftovers(tmp_path)


def test_fit_video_checks_every_output_before_tracking(inputs, tmp_path, capsys, caplog):
    (tmp_path / "samples.parquet").mkdir()
    argv = ["fit-video", inputs["recording"], "--out", tmp_path / "plate.parquet", "--samples-out",
            tmp_path / "samples.parquet"]
    start = time.perf_counter()
    code, lines = _run(argv, tmp_path, capsys, caplog)
    assert code == 2 and lines == [f"chladni fit-video: error: {tmp_path / 'samples.parquet'}: is a folder; give a "
                                   f"file name for this output"]
    assert time.perf_counter() - start < 1.0  # refused before the recording is tracked
    same = ["fit-video", inputs["recording"], "--out", tmp_path / "p.parquet", "--tracks-out", tmp_path / "p.parquet"]
    code, lines = _run(same, tmp_path, capsys, caplog)
    assert code == 2 and lines == [f"chladni fit-video: error: {tmp_path / 'p.parquet'}: is given for two outputs"]


# ------------------------------------------------------------------------------------------------ primitives
def test_a_rename_that_fails_puts_back_the_outputs_already_renamed(tmp_path):
    from chladni_models.core.errors import InputError
    from chladni_models.core.fileio import atomic_paths

    first, fresh, second = tmp_path / "a.parquet", tmp_path / "new.parquet", tmp_path / "b.parquet"
    first.write_bytes(PREVIOUS)
    with pytest.raises(InputError, match=f"{second}: cannot write"):
        with atomic_paths([first, None, fresh, second]) as (tmp_a, nothing, tmp_new, tmp_b):
            assert nothing is None
            for tmp in (tmp_a, tmp_new, tmp_b):
                tmp.write_bytes(b"new")
            second.mkdir()  # appears meanwhile: the last rename fails after the others succeeded
    assert first.read_bytes() == PREVIOUS and not fresh.exists() and second.is_dir()
    assert not _leftovers(tmp_path)
    with atomic_paths([first, tmp_path / "c.parquet"]) as (tmp_a, tmp_c):
        tmp_a.write_bytes(b"new a")
        tmp_c.write_bytes(b"new c")
    assert first.read_bytes() == b"new a" and (tmp_path / "c.parquet").read_bytes() == b"new c"
    assert not _leftovers(tmp_path)


def test_interrupts_deferred_delivers_a_signal_when_the_block_ends():
    from chladni_models.core.fileio import interrupts_deferred

    reached = []
    # A run started in the background (CI) may have SIGINT ignored: give it Python's handler for this test.
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):
            with interrupts_deferred():
                signal.raise_signal(signal.SIGINT)
                reached.append("the rest of the block")
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    finally:
        signal.signal(signal.SIGINT, previous)
    assert reached == ["the rest of the block"]


@pytest.mark.skipif(os.geteuid() != 0, reason="making a device node needs root")
def test_a_device_output_is_written_through_not_replaced(tmp_path, capsys):
    """``--out /dev/null``: renaming a temporary file onto it would replace the device (as root: the system's)."""
    import stat

    device = tmp_path / "null"
    os.mknod(device, stat.S_IFCHR | 0o666, os.makedev(1, 3))
    assert main(["synth-plate", "--grid", "5", "--notes", "3", "--out", str(device)]) == 0
    assert stat.S_ISCHR(device.stat().st_mode) and not _leftovers(tmp_path)
    assert [p.name for p in tmp_path.iterdir()] == ["null"]


# ------------------------------------------------------------------------------------------------ kills
def _processes() -> dict[int, int]:
    """Every process on the machine: its parent's pid, by pid (from /proc; a process that ends meanwhile is
    skipped)."""
    out = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = Path(f"/proc/{entry}/stat").read_text()
            except OSError:
                continue
            out[int(entry)] = int(stat.rsplit(")", 1)[1].split()[1])
    return out


def _descendants(pid: int) -> set[int]:
    parents = _processes()
    found, todo = set(), [pid]
    while todo:
        parent = todo.pop()
        for child, ppid in parents.items():
            if ppid == parent and child not in found:
                found.add(child)
                todo.append(child)
    return found


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _size(path: Path) -> int:
    try:
        return path.stat().st_size
    except FileNotFoundError:  # gone meanwhile
        return 0


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def _workers(pid: int) -> set[int]:
    """The pool workers under ``pid``: the processes of its tree without children of their own, except the
    resource tracker."""
    tree = _descendants(pid)
    parents = _processes()
    return {p for p in tree if not any(parents.get(c) == p for c in tree) and "resource_tracker" not in _cmdline(p)}


def _two_workers(pid: int) -> bool:
    return len(_workers(pid)) >= 2


def _kill_while_working(argv: list, cwd: Path, signum: int,
                        ready: Callable[[int], bool] = _two_workers) -> tuple[int, str, set[int]]:
    """Start ``chladni ARGV``, wait until ``ready(pid)`` (two workers exist), send ``signum`` to the parent alone,
    wait for it to end.

    Returns the exit code, stderr and the pids of the tree as it was when the signal went; every one of them is
    checked gone within a few seconds (and ended by this test if not, before the assertion fails).
    """
    stderr_path = cwd / "stderr.txt"
    with open(stderr_path, "w") as stderr:  # a file: orphans holding a pipe would block reading it
        proc = subprocess.Popen([sys.executable, "-m", "pipelines", *map(str, argv)], cwd=cwd,
                                stdout=subprocess.DEVNULL, stderr=stderr, start_new_session=True,
                                preexec_fn=_default_sigint)
    tree: set[int] = set()
    try:
        deadline = time.monotonic() + 60
        while not ready(proc.pid):
            assert proc.poll() is None, f"ended before it was ready: {stderr_path.read_text()}"
            assert time.monotonic() < deadline, "not ready after 60 s"
            time.sleep(0.02)
        tree = _descendants(proc.pid)
        proc.send_signal(signum)
        code = proc.wait(timeout=60)
        deadline = time.monotonic() + 10
        while any(_alive(p) for p in tree) and time.monotonic() < deadline:
            time.sleep(0.05)
        left = {p: _cmdline(p) for p in tree if _alive(p)}
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for p in tree:
            if _alive(p):
                os.kill(p, signal.SIGKILL)
    assert not left, f"processes left after {signal.Signals(signum).name}: {left}"
    return code, stderr_path.read_text(), tree


@pytest.fixture(scope="module")
def big_samples(tmp_path_factory) -> Path:
    """Samples that take `chladni fit --jobs 2 --span auto` several seconds (16 notes, 3,000 samples each)."""
    from chladni_models.core.fileio import write_parquet_table
    from chladni_models.fitting.synthetic import draw_samples, samples_metadata
    from chladni_models.plates.reference import reference_plate

    truth = reference_plate(1, grid=21, n_notes=16)
    frame = draw_samples(truth, 3000, seed=1)
    path = tmp_path_factory.mktemp("big") / "samples.parquet"
    write_parquet_table(frame, path, samples_metadata(truth, frame, seed=1))
    return path


def _fit_argv(samples: Path, out: Path) -> list:
    return ["fit", samples, "--jobs", "2", "--span", "auto", "--grid", "21", "--out", out]


def _check_killed(code: int, err: str, expected_code: int, word: str, command: str, out: Path) -> None:
    assert code == expected_code, err
    assert err.strip().splitlines() == [f"chladni {command}: {word}"], err
    assert out.read_bytes() == PREVIOUS
    assert not _leftovers(out.parent), _leftovers(out.parent)


pytestmark_linux = pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs Linux /proc")


#: Each signal, the exit code it gives and the one word the command says (SIGKILL: none, it is not asked).
SIGNALS = [(signal.SIGTERM, 143, "terminated"),
           pytest.param(signal.SIGINT, 130, "interrupted", marks=pytest.mark.slow),
           pytest.param(signal.SIGKILL, -signal.SIGKILL, None, marks=pytest.mark.slow)]


def _check_signalled(argv: list, command: str, out: Path, signum: int, code: int, word: str | None,
                     ready: Callable[[int], bool] = _two_workers) -> set[int]:
    """Kill ``chladni ARGV`` as :func:`_kill_while_working` does and check the outcome; returns the tree."""
    out.write_bytes(PREVIOUS)
    got, err, tree = _kill_while_working(argv, out.parent, signum, ready)
    if word is None:  # SIGKILL: the process says nothing, its workers must end all the same
        assert got == code and out.read_bytes() == PREVIOUS
    else:
        _check_killed(got, err, code, word, command, out)
    return tree


@pytestmark_linux
@pytest.mark.parametrize("signum, code, word", SIGNALS)
def test_signal_to_fit_ends_its_workers_and_keeps_the_output(big_samples, tmp_path, signum, code, word):
    out = tmp_path / "plate.parquet"
    tree = _check_signalled(_fit_argv(big_samples, out), "fit", out, signum, code, word)
    assert len(tree) >= 2


@pytest.fixture(scope="module")
def big_recording(tmp_path_factory) -> Path:
    """A recording that takes `chladni track --jobs 2` several seconds (866 frames of 384 px)."""
    from chladni_models.plates.reference import reference_plate
    from chladni_models.recordings.synthetic import SynthRecordingParameters, synth_recording

    folder = tmp_path_factory.mktemp("bigrec") / "rec"
    synth_recording(reference_plate(0, grid=11, n_notes=6), folder,
                    SynthRecordingParameters(n_particles=60, plays_per_note=6, size_px=384, seed=2), progress=False)
    return folder


@pytest.mark.slow
@pytestmark_linux
@pytest.mark.parametrize("signum, code, word", SIGNALS)
def test_signal_to_track_ends_its_workers_and_keeps_the_output(big_recording, tmp_path, signum, code, word):
    out = tmp_path / "tracks.parquet"
    tree = _check_signalled(["track", big_recording, "--jobs", "2", "--out", out], "track", out, signum, code, word)
    assert len(tree) >= 3  # the fork server and its two workers (and the resource tracker)
    assert not _leftovers(tmp_path)


def _fork_server_starting(pid: int) -> bool:
    """The fork server runs (importing its preload, about a second) and no worker exists yet."""
    tree = _descendants(pid)
    servers = [p for p in tree if "multiprocessing.forkserver" in _cmdline(p)]
    return len(servers) == 1 and not _descendants(servers[0])


@pytest.mark.slow
@pytestmark_linux
def test_sigterm_while_the_pool_starts_gives_one_line(big_recording, tmp_path):
    """The signal is held until every worker exists, then the pool is ended: before, a worker still starting
    found the parent's queues gone and printed a traceback."""
    out = tmp_path / "tracks.parquet"
    _check_signalled(["track", big_recording, "--jobs", "2", "--out", out], "track", out, signal.SIGTERM, 143,
                     "terminated", ready=_fork_server_starting)


#: A parent that starts a pool, keeps one worker busy (a long sleep) and the other idle, and waits.
POOL_PARENT = """
import sys, time
from chladni_models.core.workers import process_pool
pool = process_pool(2, sys.argv[1])
pool.apply_async(time.sleep, (60,))
print("ready", flush=True)
time.sleep(60)
"""


@pytest.mark.slow
@pytestmark_linux
@pytest.mark.parametrize("method", ["fork", "spawn", "forkserver"])
def test_workers_busy_or_idle_die_with_a_killed_parent(tmp_path, method):
    """Busy or idle, every worker ends within seconds of its parent's SIGKILL, also those of a fork server
    (which lives as long as its workers do, and they would wait for tasks forever)."""
    def ready(pid: int) -> bool:
        return len(_workers(pid)) >= 2 and "ready" in (tmp_path / "out.txt").read_text()

    with open(tmp_path / "out.txt", "w") as out, open(tmp_path / "stderr.txt", "w") as err:
        proc = subprocess.Popen([sys.executable, "-c", POOL_PARENT, method], cwd=tmp_path, stdout=out, stderr=err,
                                start_new_session=True, preexec_fn=_default_sigint)
    tree: set[int] = set()
    try:
        deadline = time.monotonic() + 60
        while not ready(proc.pid):
            assert proc.poll() is None and time.monotonic() < deadline, (tmp_path / "stderr.txt").read_text()
            time.sleep(0.02)
        tree = _descendants(proc.pid)
        proc.kill()
        proc.wait(timeout=10)
        deadline = time.monotonic() + 5
        while any(_alive(p) for p in tree) and time.monotonic() < deadline:
            time.sleep(0.05)
        left = {p: _cmdline(p) for p in tree if _alive(p)}
    finally:
        for p in tree:
            if _alive(p):
                os.kill(p, signal.SIGKILL)
    assert not left


@pytest.mark.slow
@pytestmark_linux
def test_sigterm_to_fit_video_keeps_all_three_outputs(big_recording, tmp_path):
    outs = [tmp_path / name for name in ("plate.parquet", "tracks.parquet", "samples.parquet")]
    for path in outs:
        path.write_bytes(PREVIOUS)
    argv = ["fit-video", big_recording, "--jobs", "2", "--grid", "11", "--out", outs[0], "--tracks-out", outs[1],
            "--samples-out", outs[2]]
    code, err, _ = _kill_while_working(argv, tmp_path, signal.SIGTERM)
    _check_killed(code, err, 143, "terminated", "fit-video", outs[0])
    assert all(path.read_bytes() == PREVIOUS for path in outs)


@pytest.mark.slow
@pytestmark_linux
def test_interrupted_synth_recording_force_keeps_the_old_recording(inputs, tmp_path):
    old = tmp_path / "rec"
    old.mkdir()
    (old / "kept.txt").write_bytes(PREVIOUS)
    before = _tree(tmp_path)
    with open(tmp_path / "stderr.txt", "w") as stderr:
        proc = subprocess.Popen([sys.executable, "-m", "pipelines", "synth-recording", "--truth", str(inputs["plate"]),
                                 "--plays-per-note", "40", "--size", "384", "--force", "--out", str(old)],
                                cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=stderr, preexec_fn=_default_sigint)
    try:
        deadline = time.monotonic() + 60
        # Frames are being drawn (past the lazy imports: CPython reports an interrupt that lands in an import's
        # eval() as unhandled, and exits by SIGINT after the one line, status -2).
        while sum(_size(p) for p in tmp_path.glob(".rec.partial-*/video.mp4")) < 20_000:
            assert proc.poll() is None and time.monotonic() < deadline, (tmp_path / "stderr.txt").read_text()
            time.sleep(0.02)
        proc.send_signal(signal.SIGINT)
        code = proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    err = (tmp_path / "stderr.txt").read_text()
    assert code == 130 and err.strip().splitlines() == ["chladni synth-recording: interrupted"], err
    (tmp_path / "stderr.txt").unlink()
    assert _tree(tmp_path) == before and not _leftovers(tmp_path)


def test_a_full_disk_at_a_training_checkpoint_is_one_line_naming_the_checkpoint(inputs, tmp_path, capsys, caplog):
    # Big enough for the run's options (training.json), too small for its first checkpoint.
    out = tmp_path / "run"
    argv = ["train", "--model", inputs["plate"], "--start", "10,10", "--target", "20,10", "--episodes", "3",
            "--max-plays", "10", "--eval-every", "0", "--checkpoint-every", "1", "--out", out]
    code, lines = _run(argv, tmp_path, capsys, caplog, limit_bytes=20_000)
    assert code == 2 and len(lines) == 1, lines
    assert lines[0].startswith("chladni train: error: ") and "checkpoint.pt: cannot write (File too large)" in lines[0]
    assert not out.exists() and not _leftovers(tmp_path)
