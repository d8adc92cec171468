import json

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from chladni_models import InputError, PlateModel
from chladni_models.core.fileio import METADATA_KEY
from chladni_models.core.notes import chromatic_notes, resolve_notes


def linear_model(n_notes: int = 3) -> PlateModel:
    """Fields linear in x and y so bilinear interpolation is exact."""
    x = np.linspace(0, 50, 11)
    y = np.linspace(0, 40, 9)
    gx, gy = np.meshgrid(x, y)
    k = np.arange(n_notes)[:, None, None]
    dx = 0.01 * gx[None] + 0.1 * k
    dy = -0.02 * gy[None] + 0.003 * gx[None] - 0.05 * k
    sx = 0.01 + 0.001 * gx[None] + 0 * k
    sy = 0.02 + 0.001 * gy[None] + 0 * k
    return PlateModel(x, y, dx, dy, sx, sy, n_samples=np.full(dx.shape, 7), plate_size_mm=(50, 40),
                      notes=chromatic_notes(n_notes))


def test_default_notes_are_the_labs_chromatic_scale():
    notes = chromatic_notes()
    assert len(notes) == 52
    assert notes["name"].iloc[0] == "C6" and notes["name"].iloc[-1] == "D#10"
    assert notes["frequency_hz"].iloc[0] == pytest.approx(1046.50, abs=0.005)
    assert notes["frequency_hz"].iloc[-1] == pytest.approx(19912.13, abs=0.005)
    assert notes["name"].iloc[33] == "A8" and notes["frequency_hz"].iloc[33] == pytest.approx(7040.0)
    assert (notes["duration_ms"] == 500).all()


def test_resolve_notes_by_name_and_index():
    notes = chromatic_notes()
    assert resolve_notes(["C6", "a8", 3, "51"], notes).tolist() == [0, 33, 3, 51]
    with pytest.raises(InputError, match="plays.csv: unknown note 'H7'"):
        resolve_notes(["H7"], notes, source="plays.csv")
    with pytest.raises(InputError, match="unknown note '52'"):
        resolve_notes([52], notes)


def test_round_trip_is_identical(tmp_path):
    model = linear_model()
    path = model.write(tmp_path / "plate.parquet")
    again = PlateModel.read(path)
    assert again.equals(model)
    assert again.provenance == model.provenance
    # Readable with plain pandas: the documented columns, one row per (note, node).
    frame = pd.read_parquet(path)
    assert list(frame.columns[:11]) == ["note", "frequency_hz", "x_mm", "y_mm", "dx_mm", "dy_mm", "std_x_mm",
                                        "std_y_mm", "se_dx_mm", "se_dy_mm", "n_samples"]
    assert len(frame) == 3 * 11 * 9
    meta = json.loads(pq.read_schema(path).metadata[METADATA_KEY])
    assert meta["format_version"] == 1
    assert meta["plate"] == {"width_mm": 50.0, "height_mm": 40.0}
    assert meta["grid"] == {"ny": 9, "nx": 11}
    assert [n["name"] for n in meta["notes"]] == ["C6", "C#6", "D6"]
    assert {"producer", "package_version", "created_utc", "parameters", "sources"} <= set(meta["provenance"])
    # The frame's rows agree with the arrays (row = y, col = x).
    row = frame[(frame.note == 2) & (frame.x_mm == 15.0) & (frame.y_mm == 10.0)].iloc[0]
    j, i = list(model.y_mm).index(10.0), list(model.x_mm).index(15.0)
    assert row.dx_mm == model.dx_mm[2, j, i] and row.dy_mm == model.dy_mm[2, j, i]


def test_interpolation_is_exact_for_linear_fields_and_vectorised():
    model = linear_model()
    rng = np.random.default_rng(1)
    xy = rng.uniform([0, 0], [50, 40], size=(200, 2))
    notes = rng.integers(0, 3, 200)
    d = model.displacement(notes, xy)
    assert d.shape == (200, 2)
    np.testing.assert_allclose(d[:, 0], 0.01 * xy[:, 0] + 0.1 * notes, atol=1e-12)
    np.testing.assert_allclose(d[:, 1], -0.02 * xy[:, 1] + 0.003 * xy[:, 0] - 0.05 * notes, atol=1e-12)
    s = model.noise_std(1, xy.reshape(10, 20, 2))
    assert s.shape == (10, 20, 2)
    np.testing.assert_allclose(s[..., 0], 0.01 + 0.001 * xy.reshape(10, 20, 2)[..., 0], atol=1e-12)
    # Off the plate: NaN, not an extrapolation.
    off = model.displacement(0, [[-0.1, 5.0], [25.0, 40.5], [np.nan, 1.0]])
    assert np.isnan(off).all()
    with pytest.raises(ValueError, match="out of range"):
        model.displacement(3, [[1.0, 1.0]])


def test_interpolation_matches_nodes_exactly_next_to_unsupported_nodes():
    model = linear_model(1)
    model.fields["dx_mm"][0, 4, 5] = np.nan
    node = [model.x_mm[6], model.y_mm[4]]
    assert model.displacement(0, [node])[0, 0] == model.dx_mm[0, 4, 6]
    assert np.isnan(model.displacement(0, [[model.x_mm[5] + 1, model.y_mm[4]]])[0, 0])


def test_constructor_rejects_inconsistent_input():
    x = np.linspace(0, 50, 5)
    f = np.zeros((2, 5, 5))
    with pytest.raises(ValueError, match="plate size"):
        PlateModel(x, x, f, f, f, f, plate_size_mm=(0, 50))
    with pytest.raises(ValueError, match="shape"):
        PlateModel(x, x, f, f[:, :4], f, f)
    with pytest.raises(ValueError, match="on the plate"):
        PlateModel(x * 2, x, f, f, f, f)


def test_constructor_normalises_the_note_table():
    x = np.linspace(0, 50, 5)
    f = np.zeros((2, 5, 5))
    notes = chromatic_notes(2).iloc[::-1].assign(amplitude=[1, 2])  # any row order, ints
    model = PlateModel(x, x, f, f, f, f, notes=notes)
    assert model.notes["note"].tolist() == [0, 1] and model.notes["name"].tolist() == ["C6", "C#6"]
    assert model.notes["amplitude"].dtype == float and model.notes["amplitude"].tolist() == [2.0, 1.0]
    for bad, message in [(chromatic_notes(3), "3 rows for 2 notes"),
                         (chromatic_notes(2).assign(name="C6"), "unique"),
                         (chromatic_notes(2).drop(columns="duration_ms"), "lacks column")]:
        with pytest.raises(ValueError, match=message):
            PlateModel(x, x, f, f, f, f, notes=bad)


def test_read_rejects_bad_files(tmp_path):
    model = linear_model()
    good = model.write(tmp_path / "good.parquet")
    data = good.read_bytes()
    (tmp_path / "truncated.parquet").write_bytes(data[: len(data) // 2])
    (tmp_path / "text.parquet").write_text("note,x_mm\n1,2\n")
    pd.DataFrame({"a": [1]}).to_parquet(tmp_path / "foreign.parquet")
    for name, message in [("truncated.parquet", "not a readable Parquet plate model"),
                          ("text.parquet", "not a readable Parquet plate model"),
                          ("foreign.parquet", "not a chladni plate model"),
                          ("missing.parquet", "no such file")]:
        with pytest.raises(InputError, match=message) as err:
            PlateModel.read(tmp_path / name)
        assert str(err.value).startswith(str(tmp_path / name))
        assert "\n" not in str(err.value)
    # Unknown format version.
    table = pq.read_table(good)
    meta = json.loads(table.schema.metadata[METADATA_KEY])
    meta["format_version"] = 99
    pq.write_table(table.replace_schema_metadata({METADATA_KEY: json.dumps(meta).encode()}),
                   tmp_path / "future.parquet")
    with pytest.raises(InputError, match="unknown plate-model format_version 99"):
        PlateModel.read(tmp_path / "future.parquet")
    # A missing row makes the grid incomplete.
    frame = pd.read_parquet(good).iloc[1:]
    from chladni_models.core.fileio import write_parquet_table

    write_parquet_table(frame, tmp_path / "holey.parquet", model.metadata())
    with pytest.raises(InputError, match="grid is incomplete"):
        PlateModel.read(tmp_path / "holey.parquet")


def test_write_is_atomic(tmp_path, monkeypatch):
    model = linear_model()
    target = tmp_path / "plate.parquet"
    model.write(target)
    before = target.read_bytes()
    import chladni_models.core.fileio as fileio

    def boom(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(fileio.pq, "write_table", boom)
    with pytest.raises(fileio.InputError, match=r"plate\.parquet: cannot write \(disk full\)"):
        model.write(target)
    assert target.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["plate.parquet"]


def test_resampled_on_same_nodes_is_identity_and_summary():
    model = linear_model()
    again = model.resampled(model.x_mm, model.y_mm)
    for name in ("dx_mm", "dy_mm", "std_x_mm", "std_y_mm"):
        np.testing.assert_array_equal(again.fields[name], model.fields[name])
    s = model.summary()
    assert s["n_notes"] == 3 and s["grid_shape"] == [9, 11] and len(s["per_note"]) == 3
    assert s["max_displacement_mm"] == pytest.approx(np.hypot(model.dx_mm, model.dy_mm).max())


def test_written_files_get_ordinary_permissions(tmp_path):
    import os
    import stat

    path = linear_model().write(tmp_path / "plate.parquet")
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask
