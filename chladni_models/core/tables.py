"""Table contracts: the columns of every table the toolkit reads or writes, its metadata, and a checked reader.

Every stage boundary is a DataFrame stored as Parquet (``plays.csv`` is CSV) with a JSON document in the
Arrow schema metadata (:data:`chladni_models.core.fileio.METADATA_KEY`). This module is the one place that says

- which columns each kind of table has, required and optional (:class:`TableKind`: :data:`TRACKS`,
  :data:`TRUTH_TRACKS`, :data:`SAMPLES`, :data:`PLAYS`, :data:`NOTES`, :data:`PLATE_MODEL`,
  :data:`TRAJECTORIES`, :data:`LEARNING_LOG`);
- what the metadata document holds (:func:`table_metadata`: ``table`` (the kind), ``columns``, ``plate``,
  ``notes``, ``counts``, whatever the producer adds, and ``provenance``);
- how a note table is normalised (:func:`normalise_notes`, :func:`notes_records`);
- how a table is read and its declared kind checked (:func:`read_table`): a plate model handed to ``fit`` as
  samples is refused with a message naming both kinds.

Columns carry their unit in the name (``_mm``, ``_px``, ``_hz``, ``_ms``); positions are mm from the plate's
top-left corner as the camera sees it, x right, y down (pixels: x right, y down from the image's top-left
pixel centre). This module sits on a low floor: it imports only :mod:`chladni_models.core.errors`,
:mod:`chladni_models.core.fileio` and :mod:`chladni_models.core.notes`.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from chladni_models.core.errors import InputError
from chladni_models.core.fileio import json_safe, read_parquet_table
from chladni_models.core.notes import NOTE_COLUMNS

__all__ = [
    "ASSEMBLY_TRAJECTORIES",
    "KINDS",
    "LEARNING_LOG",
    "NOTES",
    "PLATE_FIELDS",
    "PLATE_MODEL",
    "PLAYS",
    "SAMPLES",
    "TRACKS",
    "TRAJECTORIES",
    "TRAJECTORY_COLUMNS",
    "TRUTH_TRACKS",
    "TableKind",
    "normalise_notes",
    "notes_records",
    "read_table",
    "table_metadata",
]


@dataclass(frozen=True)
class TableKind:
    """The contract of one kind of table.

    Attributes
    ----------
    name : str
        The kind, as declared in the metadata's ``table`` entry (``"samples"``).
    required : tuple of str
        Columns a reader needs.
    optional : tuple of str
        Columns a writer of this package adds after the required ones (readers accept their absence).
    description : str
        One line, used in messages (``"samples table"``).
    needs_metadata : bool
        The table cannot be used without this package's metadata document (a plate model: its grid, plate and
        notes live there); :func:`read_table` refuses a file without one.
    """

    name: str
    required: tuple[str, ...]
    optional: tuple[str, ...] = ()
    description: str = ""
    needs_metadata: bool = False

    @property
    def columns(self) -> tuple[str, ...]:
        """Every column in the order this package writes them: required, then optional."""
        return self.required + self.optional

    @property
    def what(self) -> str:
        """How messages name this kind of table."""
        return self.description or f"{self.name} table"


#: Tracks (``chladni track``): one row per (frame, particle); pixels and plate mm of the particle's centre.
TRACKS = TableKind("tracks", ("frame", "particle", "x_px", "y_px", "x_mm", "y_mm"), ("mass", "size", "recording"),
                   "tracks table")
#: True ball positions of a synthetic recording (``truth_tracks.parquet`` beside its frames).
#: Its columns are those of :data:`TRACKS` that the samples stage needs, then the ball's diameter, whether it
#: is moving in that frame (a note plays) and the play index (-1 between plays), the recording's name, whether
#: the ball touches another in that frame and whether its neighbours shadow it (a dim, partial ring).
TRUTH_TRACKS = TableKind("truth_tracks", TRACKS.required,
                         ("diameter_mm", "moving", "play", "recording", "touching", "shadowed"),
                         "truth tracks table")
#: Displacement samples (``chladni samples``): one row per (play, particle), position before the play and
#: displacement after minus before, mm; ``note`` the 0-based note index.
SAMPLES = TableKind("samples", ("note", "frequency_hz", "x_mm", "y_mm", "dx_mm", "dy_mm"),
                    ("recording", "play", "particle"), "samples table")
#: Plays of a recording (``plays.csv``): the note of each play and the frames before and after it.
PLAYS = TableKind("plays", ("play", "note", "frequency_hz", "amplitude", "duration_ms", "start_frame", "end_frame"),
                  (), "plays table")
#: The note table of a plate model or recording: 0-based index, name, frequency, amplitude, play duration.
NOTES = TableKind("notes", tuple(NOTE_COLUMNS), (), "note table")
#: Per-node float fields of a plate model, mm: mean displacement, noise std per axis, standard error of the mean.
PLATE_FIELDS = ("dx_mm", "dy_mm", "std_x_mm", "std_y_mm", "se_dx_mm", "se_dy_mm")
#: A plate model in its long form (one row per note and grid node); see docs/plate-model-format.md. Its grid,
#: plate and notes are in the metadata, so a file without it is no plate model.
PLATE_MODEL = TableKind("plate_model", ("note", "frequency_hz", "x_mm", "y_mm", *PLATE_FIELDS, "n_samples"), (),
                        "plate model", needs_metadata=True)
#: Trajectories of rollouts (``chladni simulate --out``): one row per (rollout, step, particle); positions before
#: play ``step + 1``, its note and reward (the final row of a rollout: note -1, reward NaN).
TRAJECTORIES = TableKind("trajectories", ("rollout", "step", "particle", "x_mm", "y_mm", "note", "reward",
                                          "success", "lost"), (), "trajectories table")
#: The learning log of a training run (``RUN_DIR/learning_log.parquet``): one row per episode.
LEARNING_LOG = TableKind("learning_log", ("episode", "return_mm", "plays", "success", "n_transitions", "delta_q",
                                          "epsilon", "eval_success_rate", "eval_return_60", "eval_median_plays"),
                         (), "learning log")

#: The trajectories of an assembly run (``chladni assemble``: ``RUN/trajectories.parquet``): one row per (play,
#: particle), the positions before play ``play + 1`` (the last rows: after the last play, note -1), whether the
#: particle is in the shape then, whether it has left the plate, its target, and the aligned cost (mm^2).
ASSEMBLY_TRAJECTORIES = TableKind("assembly_trajectories", ("play", "particle", "x_mm", "y_mm", "note", "in_shape",
                                                            "off_plate", "target_x_mm", "target_y_mm", "cost_mm2"),
                                  (), "assembly trajectories table")
#: Every kind by name.
KINDS: dict[str, TableKind] = {k.name: k for k in (TRACKS, TRUTH_TRACKS, SAMPLES, PLAYS, NOTES, PLATE_MODEL,
                                                    TRAJECTORIES, LEARNING_LOG, ASSEMBLY_TRAJECTORIES)}
#: Columns of a trajectories table (:data:`TRAJECTORIES`).
TRAJECTORY_COLUMNS = TRAJECTORIES.columns


def _plain(value: Any) -> Any:
    """A JSON-ready scalar: numpy scalars unwrapped, non-finite floats as None."""
    value = value.item() if hasattr(value, "item") else value
    return None if isinstance(value, float) and not math.isfinite(value) else value


def notes_records(notes: pd.DataFrame) -> list[dict[str, Any]]:
    """A note table (:data:`NOTES`) as the ``notes`` entry of a metadata document (list of dicts, NaN as None)."""
    return [{k: _plain(v) for k, v in row.items()} for row in notes[list(NOTES.columns)].to_dict(orient="records")]


def normalise_notes(notes: Any, source: str | os.PathLike[str] | None = None, *,
                    n_notes: int | None = None) -> pd.DataFrame:
    """A note table in its canonical form: the :data:`NOTES` columns, sorted by ``note`` numbered 0..n-1, names as
    unique strings, numbers as floats.

    Parameters
    ----------
    notes : DataFrame or list of dicts
        The table (e.g. a metadata document's ``notes`` entry).
    source : path-like, optional
        Named in error messages.
    n_notes : int, optional
        The number of notes the table must have.

    Raises
    ------
    InputError
        A missing column, notes not numbered 0..n-1, the wrong number of rows, duplicate names, or a value that is
        not a number; the message names ``source``.
    """
    try:
        frame = pd.DataFrame(notes).reset_index(drop=True)
    except (TypeError, ValueError) as exc:
        raise InputError(source, f"invalid note table ({exc})") from None
    missing = [c for c in NOTES.columns if c not in frame.columns]
    if missing:
        raise InputError(source, f"note table lacks column(s) {', '.join(missing)}")
    frame = frame[list(NOTES.columns)].copy()
    index = pd.to_numeric(frame["note"], errors="coerce")
    if index.isna().any():
        raise InputError(source, "note table has a non-numeric note index")
    frame["note"] = index.astype(np.int64)
    frame = frame.sort_values("note", kind="stable").reset_index(drop=True)
    if not np.array_equal(frame["note"].to_numpy(), np.arange(len(frame))):
        raise InputError(source, "note table must number its notes 0..n-1")
    if n_notes is not None and len(frame) != n_notes:
        raise InputError(source, f"note table has {len(frame)} rows for {n_notes} notes")
    frame["name"] = frame["name"].astype(str)
    if frame["name"].duplicated().any():
        raise InputError(source, "note names must be unique")
    for col in ("frequency_hz", "amplitude", "duration_ms"):
        values = pd.to_numeric(frame[col], errors="coerce")
        if (values.isna() & frame[col].notna()).any():
            raise InputError(source, f"note table column {col} holds a value that is not a number")
        frame[col] = values.astype(float)
    return frame


def table_metadata(kind: TableKind, *, plate_size_mm: tuple[float, float] | None = None,
                   notes: pd.DataFrame | list[dict[str, Any]] | None = None, counts: Mapping[str, Any] | None = None,
                   provenance: Mapping[str, Any] | None = None, **extra: Any) -> dict[str, Any]:
    """The metadata document of a table of ``kind``.

    Keys, in this order: ``table`` (the kind's name), ``columns`` (its columns), ``plate`` (``width_mm``,
    ``height_mm``) and ``notes`` (:func:`notes_records`) when given, ``counts`` when given, then ``extra``, and
    ``provenance`` last when given.
    """
    meta: dict[str, Any] = {"table": kind.name, "columns": list(kind.columns)}
    if plate_size_mm is not None:
        meta["plate"] = {"width_mm": float(plate_size_mm[0]), "height_mm": float(plate_size_mm[1])}
    if notes is not None:
        meta["notes"] = notes_records(notes) if isinstance(notes, pd.DataFrame) else list(notes)
    if counts is not None:
        meta["counts"] = dict(counts)
    meta.update(json_safe(extra))
    if provenance is not None:
        meta["provenance"] = dict(provenance)
    return meta


def read_table(path: str | os.PathLike[str], kind: TableKind, *,
               also: tuple[TableKind, ...] = ()) -> tuple[pd.DataFrame, dict[str, Any]]:
    """Read a Parquet table of ``kind`` and its metadata, checking the declared kind and the required columns.

    A table that declares another kind (its metadata's ``table`` entry, or a plate model's ``format_version``) is
    refused with a message naming both; a table that declares none (written by another tool) is checked by its
    columns alone, unless ``kind`` needs its metadata (:attr:`TableKind.needs_metadata`).

    Parameters
    ----------
    path : path-like
        The Parquet file.
    kind : TableKind
        What the file should be.
    also : tuple of TableKind
        Other kinds accepted in its place (e.g. :data:`TRUTH_TRACKS` where :data:`TRACKS` are read); the
        required columns checked are those of ``kind``.

    Raises
    ------
    InputError
        The file is missing, unreadable, of another kind, or lacks a required column.
    """
    frame, meta = read_parquet_table(path, what=kind.what)
    if not isinstance(meta, dict):
        raise InputError(path, f"{kind.what} metadata must be a JSON object, got {type(meta).__name__}")
    if kind.needs_metadata and not meta:
        raise InputError(path, f"not a chladni {kind.what} (no chladni_models metadata in the schema)")
    declared = meta.get("table", PLATE_MODEL.name if "format_version" in meta else None)
    if declared is not None and declared not in {kind.name, *(k.name for k in also)}:
        other = KINDS[declared].what if declared in KINDS else f"{declared!r} table"
        raise InputError(path, f"is a {other}, expected a {kind.what}")
    missing = [c for c in kind.required if c not in frame.columns]
    if missing:
        raise InputError(path, f"{kind.what} lacks column(s) {', '.join(missing)}")
    return frame, meta
