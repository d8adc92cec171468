"""The table contracts (chladni_models.core.tables): columns, metadata, note tables, and readers that refuse a table
of another kind, through the library and the command line."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from chladni_models.core.errors import InputError
from chladni_models.core.fileio import METADATA_KEY, write_parquet_table
from chladni_models.core.notes import chromatic_notes
from chladni_models.core.tables import (
    KINDS,
    NOTES,
    PLATE_FIELDS,
    PLATE_MODEL,
    PLAYS,
    SAMPLES,
    TRACKS,
    TRUTH_TRACKS,
    normalise_notes,
    notes_records,
    read_table,
    table_metadata,
)
from chladni_models.fitting.samples import SAMPLE_COLUMNS, pool_samples
from chladni_models.fitting.synthetic import SAMPLES_TABLE_COLUMNS, draw_samples, samples_metadata
from chladni_models.plates.model import COLUMNS, FIELDS, PlateModel
from chladni_models.plates.reference import reference_plate
from chladni_models.recordings.folder import PLAYS_COLUMNS
from chladni_models.tracking import TRACK_COLUMNS
from pipelines.cli import main


# ------------------------------------------------------------------------------------- the contracts
def test_old_names_are_aliases_of_the_kinds():
    assert SAMPLE_COLUMNS == list(SAMPLES.columns)
    assert SAMPLES_TABLE_COLUMNS == SAMPLES.columns
    assert TRACK_COLUMNS == list(TRACKS.columns)
    assert PLAYS_COLUMNS == list(PLAYS.columns)
    assert COLUMNS == PLATE_MODEL.columns and FIELDS == PLATE_FIELDS
    assert TRUTH_TRACKS.required == TRACKS.required
    assert set(KINDS) == {"tracks", "truth_tracks", "samples", "plays", "notes", "plate_model", "trajectories",
                          "learning_log", "assembly_trajectories"}


def test_writers_follow_the_contracts(tmp_path):
    model = reference_plate(0, grid=6, n_notes=2)
    assert tuple(model.to_frame().columns) == PLATE_MODEL.columns
    meta = model.metadata()
    assert meta["table"] == "plate_model" and meta["format_version"] == 1 and meta["columns"] == list(COLUMNS)
    assert meta["grid"] == {"ny": 6, "nx": 6} and meta["plate"] == {"width_mm": 50.0, "height_mm": 50.0}
    frame = draw_samples(model, 10, seed=1)
    assert tuple(frame.columns) == SAMPLES.columns
    smeta = samples_metadata(model, frame)
    assert smeta["table"] == "samples" and smeta["notes"] == meta["notes"] and smeta["counts"] == {"kept": 20}
    path = model.write(tmp_path / "plate.parquet")
    stored = json.loads(pq.read_schema(path).metadata[METADATA_KEY])
    assert stored["table"] == "plate_model"


def test_table_metadata_order_and_contents():
    notes = chromatic_notes(2)
    meta = table_metadata(SAMPLES, plate_size_mm=(50, 40), notes=notes, counts={"kept": 3},
                          provenance={"producer": "test"}, recording="r", gap=float("nan"))
    assert list(meta) == ["table", "columns", "plate", "notes", "counts", "recording", "gap", "provenance"]
    assert meta["plate"] == {"width_mm": 50.0, "height_mm": 40.0} and meta["gap"] is None
    assert meta["notes"][0] == {"note": 0, "name": "C6", "frequency_hz": pytest.approx(1046.502), "amplitude": None,
                                "duration_ms": 500.0}
    assert table_metadata(TRACKS) == {"table": "tracks", "columns": list(TRACKS.columns)}


def test_normalise_notes_canonical_form_and_refusals():
    records = notes_records(chromatic_notes(3))
    shuffled = [records[2], records[0], records[1]]
    notes = normalise_notes(shuffled)
    assert list(notes.columns) == list(NOTES.columns) and notes["note"].tolist() == [0, 1, 2]
    assert notes["note"].dtype == np.int64 and notes["amplitude"].isna().all()
    assert notes_records(notes) == records
    for bad, message in [([{"note": 0, "name": "C6"}], "lacks column"),
                         ([{**records[0], "note": 1}], "0..n-1"),
                         ([records[0], {**records[1], "name": "C6"}], "unique"),
                         ([{**records[0], "frequency_hz": "loud"}], "not a number")]:
        with pytest.raises(InputError, match=message):
            normalise_notes(bad, "notes.json")
    with pytest.raises(InputError, match="3 rows for 2 notes"):
        normalise_notes(records, n_notes=2)


# ------------------------------------------------------------------------------------- reading
@pytest.fixture(scope="module")
def tables(tmp_path_factory) -> dict[str, Path]:
    """One file of each kind the command line reads, and a table from another tool."""
    folder = tmp_path_factory.mktemp("tables")
    model = reference_plate(1, grid=6, n_notes=2)
    paths = {"plate": model.write(folder / "plate.parquet")}
    samples = draw_samples(model, 100, seed=2)
    paths["samples"] = folder / "samples.parquet"
    write_parquet_table(samples, paths["samples"], samples_metadata(model, samples))
    tracks = pd.DataFrame({"frame": [0, 1], "particle": [0, 0], "x_px": [1.0, 2.0], "y_px": [1.0, 2.0],
                           "x_mm": [1.0, 2.0], "y_mm": [1.0, 2.0], "mass": [9.0, 9.0], "size": [2.0, 2.0],
                           "recording": "r"})
    paths["tracks"] = folder / "tracks.parquet"
    write_parquet_table(tracks, paths["tracks"], table_metadata(TRACKS, plate_size_mm=(50, 50)))
    paths["log"] = folder / "log.parquet"
    write_parquet_table(pd.DataFrame({"episode": [0]}), paths["log"], {"table": "learning_log"})
    paths["foreign"] = folder / "foreign.parquet"
    pd.DataFrame({"a": [1]}).to_parquet(paths["foreign"])
    return paths


@pytest.mark.parametrize("name, kind, message", [
    ("plate", SAMPLES, "is a plate model, expected a samples table"),
    ("tracks", PLATE_MODEL, "is a tracks table, expected a plate model"),
    ("samples", TRACKS, "is a samples table, expected a tracks table"),
    ("log", SAMPLES, "is a learning log, expected a samples table"),
    ("foreign", SAMPLES, "samples table lacks column(s) note"),
    ("foreign", PLATE_MODEL, "not a chladni plate model"),
])
def test_read_table_refuses_other_kinds(tables, name, kind, message):
    with pytest.raises(InputError) as err:
        read_table(tables[name], kind)
    assert str(err.value).startswith(f"{tables[name]}: ") and message in str(err.value)


def test_read_table_reads_its_kind_and_accepted_ones(tables):
    frame, meta = read_table(tables["samples"], SAMPLES)
    assert len(frame) == 200 and meta["table"] == "samples"
    tracks, _ = read_table(tables["tracks"], TRACKS)
    assert len(tracks) == 2
    # A plate model written before the "table" entry (format_version only) is still a plate model.
    table = pq.read_table(tables["plate"])
    meta = json.loads(table.schema.metadata[METADATA_KEY])
    del meta["table"], meta["columns"]
    old = tables["plate"].with_name("old.parquet")
    pq.write_table(table.replace_schema_metadata({METADATA_KEY: json.dumps(meta).encode()}), old)
    assert PlateModel.read(old).equals(PlateModel.read(tables["plate"]))
    with pytest.raises(InputError, match="is a plate model, expected a samples table"):
        read_table(old, SAMPLES)
    truth = tables["tracks"].with_name("truth.parquet")
    write_parquet_table(pd.read_parquet(tables["tracks"]), truth, table_metadata(TRUTH_TRACKS))
    assert len(read_table(truth, TRACKS, also=(TRUTH_TRACKS,))[0]) == 2
    with pytest.raises(InputError, match="is a truth tracks table, expected a tracks table"):
        read_table(truth, TRACKS)


def test_pool_samples(tables, tmp_path):
    frame, meta, upstream = pool_samples([tables["samples"], tables["samples"]])
    assert len(frame) == 400 and set(meta) == {"plate", "notes"} and len(upstream) == 2
    other = tmp_path / "other.parquet"
    smeta = json.loads(pq.read_schema(tables["samples"]).metadata[METADATA_KEY])
    smeta["notes"][0]["name"] = "X"
    write_parquet_table(pd.read_parquet(tables["samples"]), other, smeta)
    with pytest.raises(InputError, match="note table differs"):
        pool_samples([tables["samples"], other])
    with pytest.raises(InputError, match="is a plate model"):
        pool_samples([tables["samples"], tables["plate"]])


# ------------------------------------------------------------------------------------- through the command line
@pytest.mark.parametrize("command, name, message", [
    (["info", "{path}"], "tracks", "is a tracks table, expected a plate model"),
    (["info", "{path}"], "samples", "is a samples table, expected a plate model"),
    (["compare", "{path}", "{plate}"], "tracks", "is a tracks table, expected a plate model"),
    (["fit", "{path}", "--out", "{out}"], "plate", "is a plate model, expected a samples table"),
    (["fit", "{samples}", "{path}", "--out", "{out}"], "tracks", "is a tracks table, expected a samples table"),
    (["samples", "{path}", "--recording", "{folder}", "--out", "{out}"], "plate",
     "is a plate model, expected a tracks table"),
    (["samples", "{path}", "--recording", "{folder}", "--out", "{out}"], "samples",
     "is a samples table, expected a tracks table"),
    (["synth-recording", "--truth", "{path}", "--out", "{folder}/rec"], "samples",
     "is a samples table, expected a plate model"),
])
def test_cli_refuses_a_table_of_another_kind(tables, tmp_path, capsys, command, name, message):
    out = tmp_path / "out.parquet"
    fields = {"path": tables[name], "plate": tables["plate"], "samples": tables["samples"], "out": out,
              "folder": tmp_path}
    code = main([word.format(**fields) for word in command])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and err[0] == f"chladni {command[0]}: error: {tables[name]}: {message}"
    assert not out.exists() and not (tmp_path / "rec").exists()
