"""The sweep file (TOML) and its cells: reading, checking (one-line errors naming the file and the key), the product.

A sweep file names plates, tasks, algorithms, settings, episode budgets and seeds; every combination is a cell
(:class:`Cell`), trained and evaluated as ``chladni train`` + ``chladni evaluate`` would. The format is in
docs/sweeps.md; a short example::

    name = "one particle"
    algorithms = ["nfq"]
    episodes = [20]
    seeds = [0, 1, 2]

    [plates]
    ref0 = { reference = 0 }
    fitted = { model = "plate.parquet" }        # relative to the sweep file

    [tasks.one]
    start = [[10, 10]]
    target = [[40, 10]]
    tolerance_mm = 1.5

    [settings]
    default = {}
    ridge = { rbf_ridge = 0.1 }

    [training]
    eval_every = 5

    [evaluation]
    rollouts = 50
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import os
import re
import tomllib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from chladni_models.core.errors import InputError

__all__ = ["Cell", "Sweep", "read_sweep"]

#: Top-level keys of a sweep file.
_TOP = ("name", "plates", "tasks", "algorithms", "settings", "episodes", "seeds", "training", "evaluation")
#: Keys of a plate entry: exactly one source (model, reference or mat) and its options.
_PLATE_KEYS = {"model": (), "reference": ("grid", "n_notes", "plate_size_mm"), "mat": ("mode_info", "plate_size_mm")}
_TASK_KEYS = ("start", "target", "tolerance_mm", "particles")
#: The training options of every cell (``chladni train``'s), with their defaults.
_TRAINING = {"max_plays": None, "start_mode": None, "eval_every": None, "eval_rollouts": None,
             "eval_max_plays": None, "checkpoint_every": None}
#: The evaluation options of every cell (``chladni evaluate``'s), with their defaults.
_EVALUATION = {"rollouts": None, "max_plays": None, "seed": None, "baselines": None, "dp_grid": None}
#: Names of plates, tasks and settings become folder names: letters, digits, ``.``, ``_`` and ``-``.
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")


@dataclass(frozen=True)
class Cell:
    """One combination of a sweep: a plate, a task, an algorithm, a setting, an episode budget and a seed.

    Attributes
    ----------
    id : str
        ``PLATE_TASK_ALGO_SETTING_eEPISODES_sSEED``: the cell's folder name under ``OUT/cells``.
    plate, task, algo, setting : str
        Names from the sweep file.
    settings : dict
        The setting's configuration overrides (``--set``).
    episodes, seed : int
    start, target : list of [x, y]
        The task, mm; ``tolerance_mm`` its arrival radius.
    training, evaluation : dict
        The options of ``chladni train`` and ``chladni evaluate`` for this cell (every one given).
    """

    id: str
    plate: str
    task: str
    algo: str
    setting: str
    settings: dict[str, Any]
    episodes: int
    seed: int
    start: list[list[float]]
    target: list[list[float]]
    tolerance_mm: float
    training: dict[str, Any]
    evaluation: dict[str, Any]

    def parameters(self) -> dict[str, Any]:
        """Everything that decides the cell's numbers besides its plate model's bytes (JSON-ready)."""
        return {"plate": self.plate, "task": self.task, "algo": self.algo, "setting": self.setting,
                "settings": self.settings, "episodes": self.episodes, "seed": self.seed, "start": self.start,
                "target": self.target, "tolerance_mm": self.tolerance_mm, "training": self.training,
                "evaluation": self.evaluation}

    def fingerprint(self, model_sha256: str) -> str:
        """sha256 of the cell's parameters and its plate model's sha256: a finished cell with the same one is
        not run again."""
        text = json.dumps({**self.parameters(), "model_sha256": model_sha256}, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()


@dataclass
class Sweep:
    """A sweep file read and checked.

    Attributes
    ----------
    path : Path
        The sweep file; ``sha256`` its bytes' digest; ``name`` its ``name`` (default: the file's stem).
    plates : dict
        Plate name -> its entry (``{"model": absolute path}``, ``{"reference": seed, ...}`` or ``{"mat": absolute
        path, ...}``).
    cells : list of Cell
        The product, in the order plates x tasks x algorithms x settings x episodes x seeds.
    """

    path: Path
    sha256: str
    name: str
    plates: dict[str, dict[str, Any]]
    cells: list[Cell] = field(default_factory=list)


def _fail(path: Path, key: str, problem: str) -> InputError:
    return InputError(path, f"{key}: {problem}")


def _kind(value: Any) -> str:
    return {bool: "true/false", int: "a whole number", float: "a number", str: "a string", list: "a list",
            dict: "a table"}.get(type(value), type(value).__name__)


def _int(path: Path, key: str, value: Any, least: int, most: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise _fail(path, key, f"must be a whole number, got {_kind(value)} {value!r}")
    if value < least:
        raise _fail(path, key, f"must be at least {least}, got {value}")
    if most is not None and value > most:
        raise _fail(path, key, f"must be at most {most}, got {value}")
    return value


def _number(path: Path, key: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) or value <= 0:
        raise _fail(path, key, f"must be a positive number, got {value!r}")
    return float(value)


def _name(path: Path, key: str, value: Any) -> str:
    if not isinstance(value, str) or not _NAME.match(value):
        raise _fail(path, key, f"names become folder names: use letters, digits, '.', '_' or '-' (got {value!r})")
    return value


def _table(path: Path, key: str, value: Any) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise _fail(path, key, f"must be a table, got {_kind(value)}")
    return value


def _unknown(path: Path, key: str, table: Mapping[str, Any], known: Any) -> None:
    extra = [k for k in table if k not in known]
    if extra:
        where = f"{key}.{extra[0]}" if key else extra[0]
        raise _fail(path, where, f"unknown key (expected one of {', '.join(known)})")


def _list(path: Path, key: str, value: Any, item: Any) -> list[Any]:
    if not isinstance(value, list):
        value = [value]
    if not value:
        raise _fail(path, key, "must not be empty")
    items = [item(f"{key}[{i}]", v) for i, v in enumerate(value)]
    seen = set()
    for i, v in enumerate(items):
        if v in seen:
            raise _fail(path, f"{key}[{i}]", f"{v!r} is given twice")
        seen.add(v)
    return items


def _positions(path: Path, key: str, value: Any) -> list[list[float]]:
    if not isinstance(value, list) or not value:
        raise _fail(path, key, "must be a list of [x, y] positions in mm, e.g. [[10, 10]]")
    if len(value) == 2 and all(isinstance(v, int | float) and not isinstance(v, bool) for v in value):
        value = [value]  # one particle: [x, y] as well as [[x, y]]
    out = []
    for i, p in enumerate(value):
        ok = (isinstance(p, list) and len(p) == 2
              and all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in p))
        if not ok:
            raise _fail(path, f"{key}[{i}]", f"must be [x, y] in mm (two finite numbers), got {p!r}")
        out.append([float(p[0]), float(p[1])])
    return out


def _file(path: Path, key: str, value: Any) -> str:
    if not isinstance(value, str) or not value:
        raise _fail(path, key, "must be a file name (a string)")
    file = (path.parent / value).resolve()
    if not file.is_file():
        raise _fail(path, key, f"no such file {file}")
    return str(file)


def _entries(path: Path, section: str, raw: Any, example: str) -> Iterator[tuple[str, str, dict[str, Any]]]:
    """``(name, key, table)`` of each entry of the section ``section`` (a table of named tables, not empty)."""
    table = _table(path, section, raw)
    if not table:
        raise _fail(path, section, f"must name at least one entry, e.g. {example}")
    for name, entry in table.items():
        key = f"{section}.{_name(path, section, name)}"
        yield name, key, _table(path, key, entry)


def _plates(path: Path, raw: Any) -> dict[str, dict[str, Any]]:
    plates = {}
    for name, key, entry in _entries(path, "plates", raw, "ref0 = { reference = 0 }"):
        sources = [k for k in _PLATE_KEYS if k in entry]
        if len(sources) != 1:
            raise _fail(path, key, "needs exactly one of model (a plate model file), reference (a reference plate's "
                                   "seed) or mat (the lab's MATLAB maps)")
        source = sources[0]
        _unknown(path, key, entry, (source, *_PLATE_KEYS[source]))
        plate: dict[str, Any] = {}
        if source == "reference":
            plate["reference"] = _int(path, f"{key}.reference", entry["reference"], 0)
            if "grid" in entry:
                plate["grid"] = _int(path, f"{key}.grid", entry["grid"], 2)
            if "n_notes" in entry:
                plate["n_notes"] = _int(path, f"{key}.n_notes", entry["n_notes"], 1)
        else:
            plate[source] = _file(path, f"{key}.{source}", entry[source])
            if "mode_info" in entry:
                plate["mode_info"] = _file(path, f"{key}.mode_info", entry["mode_info"])
        if "plate_size_mm" in entry:
            plate["plate_size_mm"] = _number(path, f"{key}.plate_size_mm", entry["plate_size_mm"])
        plates[name] = plate
    return plates


def _tasks(path: Path, raw: Any, tolerance_default: float) -> dict[str, dict[str, Any]]:
    tasks = {}
    for name, key, entry in _entries(path, "tasks", raw, "[tasks.one] start = [[10, 10]] ..."):
        _unknown(path, key, entry, _TASK_KEYS)
        for needed in ("start", "target"):
            if needed not in entry:
                raise _fail(path, f"{key}.{needed}", "missing (a list of [x, y] positions in mm)")
        start = _positions(path, f"{key}.start", entry["start"])
        target = _positions(path, f"{key}.target", entry["target"])
        if len(start) != len(target):
            raise _fail(path, f"{key}.target", f"has {len(target)} positions but start has {len(start)}")
        if "particles" in entry and _int(path, f"{key}.particles", entry["particles"], 1) != len(start):
            raise _fail(path, f"{key}.particles", f"is {entry['particles']} but start has {len(start)} positions")
        tolerance = (_number(path, f"{key}.tolerance_mm", entry["tolerance_mm"]) if "tolerance_mm" in entry
                     else tolerance_default)
        tasks[name] = {"start": start, "target": target, "tolerance_mm": tolerance}
    return tasks


def _options(path: Path, key: str, raw: Any, defaults: dict[str, Any]) -> dict[str, Any]:
    """A ``[training]`` or ``[evaluation]`` table: the given options checked, the others their defaults."""
    from chladni_models.core.task import START_MODES
    from chladni_models.runs.spec import MAX_EVAL_ROLLOUTS, MAX_SEED
    from chladni_models.simulation.controllers import CONTROLLERS

    table = _table(path, key, raw)
    _unknown(path, key, table, tuple(defaults))
    out = dict(defaults)
    for name, value in table.items():
        where = f"{key}.{name}"
        if name == "start_mode":
            if value not in START_MODES:
                raise _fail(path, where, f"must be one of {', '.join(START_MODES)}, got {value!r}")
            out[name] = value
        elif name == "baselines":
            def controller(key: str, v: Any) -> str:
                if v not in CONTROLLERS:
                    raise _fail(path, key, f"unknown controller {v!r}; choose from {', '.join(CONTROLLERS)}")
                return v

            out[name] = _list(path, where, value, controller) if value != [] else []  # [] for none
        else:
            least = {"eval_every": 0, "checkpoint_every": 0, "seed": 0, "dp_grid": 3}.get(name, 1)
            most = {"eval_rollouts": MAX_EVAL_ROLLOUTS, "seed": MAX_SEED}.get(name)
            out[name] = _int(path, where, value, least, most)
    return out


def _defaults() -> tuple[dict[str, Any], dict[str, Any]]:
    """The training and evaluation defaults of ``chladni train`` and ``chladni evaluate`` (from the library)."""
    import inspect

    from chladni_models.runs.evaluation import evaluate_run
    from chladni_models.runs.folder import CHECKPOINT_EVERY
    from chladni_models.runs.spec import RunSpec
    from chladni_models.simulation.dp import DPController

    def default(function: Any, name: str) -> Any:
        return inspect.signature(function).parameters[name].default

    training = {**{key: getattr(RunSpec, key) for key in _TRAINING if key != "checkpoint_every"},
                "checkpoint_every": CHECKPOINT_EVERY}
    evaluation = {**_EVALUATION, "rollouts": default(evaluate_run, "rollouts"),
                  "max_plays": default(evaluate_run, "max_plays"), "seed": default(evaluate_run, "seed"),
                  "baselines": list(default(evaluate_run, "baselines")), "dp_grid": default(DPController, "grid")}
    return training, evaluation


def read_sweep(path: str | os.PathLike[str]) -> Sweep:
    """Read and check a sweep file; returns the :class:`Sweep` with its cells.

    Raises
    ------
    InputError
        Naming the file and the key: a missing or unreadable file, invalid TOML (with its line), an unknown or
        missing key, a value of the wrong kind or out of range, an unknown algorithm or setting, a plate file
        that does not exist. The positions are checked against the plates when the plates are read
        (:func:`chladni_models.sweep.run_sweep`).
    """
    from chladni_models.core.task import TOLERANCE_MM
    from chladni_models.learning import ALGORITHMS, config_from_dict
    from chladni_models.runs.spec import MAX_SEED

    path = Path(path)
    if not path.exists():
        raise InputError(path, "no such file")
    if path.is_dir():
        raise InputError(path, "is a folder, expected a sweep file (TOML)")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise InputError(path, f"cannot read ({exc.strerror or exc})") from None
    try:
        doc = tomllib.loads(data.decode("utf-8"))
    except UnicodeDecodeError:
        raise InputError(path, "not a text file (expected a sweep file in TOML)") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(path, f"not valid TOML ({' '.join(str(exc).split())})") from None
    _unknown(path, "", doc, _TOP)
    for needed in ("plates", "tasks", "algorithms", "seeds"):
        if needed not in doc:
            raise _fail(path, needed, "missing")
    name = doc.get("name", path.stem)
    if not isinstance(name, str):
        raise _fail(path, "name", f"must be a string, got {_kind(name)}")
    plates = _plates(path, doc["plates"])
    tasks = _tasks(path, doc["tasks"], TOLERANCE_MM)

    def algorithm(key: str, value: Any) -> str:
        if value not in ALGORITHMS:
            raise _fail(path, key, f"unknown algorithm {value!r}; choose from {', '.join(ALGORITHMS)}")
        return value

    algos = _list(path, "algorithms", doc["algorithms"], algorithm)
    seeds = _list(path, "seeds", doc["seeds"], lambda k, v: _int(path, k, v, 0, MAX_SEED))
    episodes = (_list(path, "episodes", doc["episodes"], lambda k, v: _int(path, k, v, 1)) if "episodes" in doc
                else [None])
    settings = {}
    for key, where, values in _entries(path, "settings", doc.get("settings", {"default": {}}),
                                       "default = {} for none"):
        for algo in algos:
            try:
                config_from_dict(algo, dict(values))
            except (ValueError, TypeError) as exc:
                raise _fail(path, where, f"{' '.join(str(exc).split())}") from None
        settings[key] = dict(values)
    training_defaults, evaluation_defaults = _defaults()
    training = _options(path, "training", doc.get("training", {}), training_defaults)
    evaluation = _options(path, "evaluation", doc.get("evaluation", {}), evaluation_defaults)
    cells = []
    for plate, task, algo, setting, budget, seed in itertools.product(plates, tasks, algos, settings, episodes,
                                                                      seeds):
        n = ALGORITHMS[algo].default_episodes if budget is None else budget
        t = tasks[task]
        cells.append(Cell(f"{plate}_{task}_{algo}_{setting}_e{n}_s{seed}", plate, task, algo, setting,
                          settings[setting], n, seed, t["start"], t["target"], t["tolerance_mm"], dict(training),
                          dict(evaluation)))
    # Names joined by "_" can meet (plates "a" and "a_b" with tasks "b_c" and "c"): two cells in one folder.
    seen: dict[str, Cell] = {}
    for cell in cells:
        if cell.id in seen:
            first = seen[cell.id]
            raise InputError(path, f"two cells would share the folder {cell.id}: plate {first.plate!r}, task "
                                   f"{first.task!r}, setting {first.setting!r} and plate {cell.plate!r}, task "
                                   f"{cell.task!r}, setting {cell.setting!r}: rename one so that the names do "
                                   "not run together")
        seen[cell.id] = cell
    return Sweep(path.resolve(), hashlib.sha256(data).hexdigest(), name, plates, cells)
