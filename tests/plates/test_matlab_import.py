import numpy as np
import pytest
import scipy.io

from chladni_models import InputError, PlateModel
from chladni_models.plates.matlab import read_mat_maps


def write_maps(path, n=3, shape=(5, 4), mode_info=True, bad_note=None):
    rng = np.random.default_rng(0)
    dtype = [("gU", "O"), ("gV", "O"), ("STD", "O"), ("SE", "O")]
    grid = np.empty((1, n), dtype=dtype)
    for i in range(n):
        s = (shape[0], shape[1] - 1) if i == bad_note else shape
        grid[0, i] = (rng.normal(0, 0.01, s), rng.normal(0, 0.01, s), rng.uniform(0, 0.01, s), np.zeros((0, 0)))
    content = {"mapGrid": grid}
    if mode_info:
        info = np.empty((1, 1), dtype=[("freq", "O"), ("amp", "O"), ("duration", "O")])
        info[0, 0] = (np.array([[1046.52, 1108.72, 1174.64][:n]]), np.array([[0.5, 0.6, 0.7][:n]]),
                      np.array([[500, 400, 300][:n]], dtype=np.uint16))
        content["modeInfo"] = info
    scipy.io.savemat(path, content)
    return grid


def test_import_synthetic_mat_orientation_and_units(tmp_path):
    grid = write_maps(tmp_path / "maps.mat")
    model = read_mat_maps(tmp_path / "maps.mat", plate_size_mm=50)
    assert model.n_notes == 3 and model.grid_shape == (5, 4)
    np.testing.assert_allclose(model.x_mm, np.linspace(0, 50, 4))
    np.testing.assert_allclose(model.y_mm, np.linspace(0, 50, 5))
    g = grid[0, 1]
    np.testing.assert_allclose(model.dx_mm[1], g["gU"] * 50)
    np.testing.assert_allclose(model.dy_mm[1], g["gV"] * 50)
    np.testing.assert_allclose(model.std_x_mm[1], g["STD"] * 50 / np.sqrt(2))
    # Node (row 3, col 2) is at x = col spacing * 2, y = row spacing * 3, y down.
    d = model.displacement(1, [[model.x_mm[2], model.y_mm[3]]])[0]
    np.testing.assert_allclose(d, [g["gU"][3, 2] * 50, g["gV"][3, 2] * 50])
    assert model.notes["duration_ms"].tolist() == [500, 400, 300]
    assert model.notes["amplitude"].tolist() == [0.5, 0.6, 0.7]
    assert model.notes["name"].tolist() == ["C6", "C#6", "D6"]
    assert (model.n_samples == -1).all()
    assert model.provenance["sources"][0]["sha256"]


def test_import_without_mode_info_assumes_chromatic_500ms(tmp_path):
    write_maps(tmp_path / "maps.mat", mode_info=False)
    model = read_mat_maps(tmp_path / "maps.mat")
    assert model.notes["frequency_hz"].iloc[0] == pytest.approx(1046.50, abs=0.01)
    assert (model.notes["duration_ms"] == 500).all()


def test_import_bad_inputs(tmp_path):
    (tmp_path / "text.mat").write_text("hello, not matlab")
    write_maps(tmp_path / "good.mat")
    data = (tmp_path / "good.mat").read_bytes()
    (tmp_path / "truncated.mat").write_bytes(data[: len(data) // 3])
    scipy.io.savemat(tmp_path / "nogrid.mat", {"other": np.zeros(3)})
    write_maps(tmp_path / "shapes.mat", bad_note=2)
    cases = {"text.mat": "not a readable MATLAB", "truncated.mat": "not a readable MATLAB",
             "nogrid.mat": "no 'mapGrid' variable", "shapes.mat": "mapGrid\\(3\\) grids have shapes",
             "absent.mat": "no such file"}
    for name, message in cases.items():
        with pytest.raises(InputError, match=message) as err:
            read_mat_maps(tmp_path / name)
        assert str(err.value).startswith(str(tmp_path / name)) and "\n" not in str(err.value)
    with pytest.raises(InputError, match="plate size must be positive"):
        read_mat_maps(tmp_path / "good.mat", plate_size_mm=0)
    write_maps(tmp_path / "two.mat", n=2, mode_info=False)
    with pytest.raises(InputError, match="modeInfo lists 3 notes"):
        read_mat_maps(tmp_path / "two.mat", mode_info=tmp_path / "good.mat")


@pytest.mark.parametrize(("field", "value", "message"), [
    ("gU", np.inf, r"mapGrid\(2\)\.gU\(4,3\) is infinite"),
    ("gV", -np.inf, r"mapGrid\(2\)\.gV\(4,3\) is infinite"),
    ("STD", -0.01, r"mapGrid\(2\)\.STD\(4,3\) is negative \(an RMS length\)"),
])
def test_import_refuses_values_the_format_cannot_hold(tmp_path, field, value, message):
    grid = write_maps(tmp_path / "maps.mat")
    grid[0, 1][field][3, 2] = value
    scipy.io.savemat(tmp_path / "bad.mat", {"mapGrid": grid})
    with pytest.raises(InputError, match=f"^{tmp_path / 'bad.mat'}: {message}$"):
        read_mat_maps(tmp_path / "bad.mat")


@pytest.mark.parametrize(("amp", "duration", "message"), [
    ([0.5, np.inf, 0.7], [500, 500, 500], "modeInfo.amp holds an infinite amplitude"),
    ([0.5, 0.6, 0.7], [500, 0, 500], "modeInfo.duration must be positive durations in ms"),
    ([0.5, 0.6, 0.7], [500, np.inf, 500], "modeInfo.duration must be positive durations in ms"),
])
def test_import_refuses_a_mode_info_the_format_cannot_hold(tmp_path, amp, duration, message):
    write_maps(tmp_path / "maps.mat", mode_info=False)
    info = np.empty((1, 1), dtype=[("freq", "O"), ("amp", "O"), ("duration", "O")])
    info[0, 0] = (np.array([[1046.52, 1108.72, 1174.64]]), np.array([amp]), np.array([duration], dtype=float))
    scipy.io.savemat(tmp_path / "info.mat", {"modeInfo": info})
    with pytest.raises(InputError, match=f"^{tmp_path / 'info.mat'}: {message}$"):
        read_mat_maps(tmp_path / "maps.mat", mode_info=tmp_path / "info.mat")


def test_import_keeps_nan_nodes_unsupported_and_refuses_maps_without_any_data(tmp_path):
    grid = write_maps(tmp_path / "maps.mat")
    grid[0, 0]["gV"][1, 1] = np.nan
    scipy.io.savemat(tmp_path / "holey.mat", {"mapGrid": grid})
    model = read_mat_maps(tmp_path / "holey.mat")
    assert model.n_samples[0, 1, 1] == 0 and (model.n_samples == -1).sum() == model.n_samples.size - 1
    assert np.isnan(model.std_x_mm[0, 1, 1]) and not model.supported[0, 1, 1] and model.supported.sum() == 59
    assert PlateModel.read(model.write(tmp_path / "holey.parquet")).equals(model)
    for entry in grid[0]:
        for field in ("gU", "gV", "STD"):
            entry[field][:] = np.nan
    scipy.io.savemat(tmp_path / "empty.mat", {"mapGrid": grid})
    with pytest.raises(InputError, match=r"empty\.mat: every node of all 3 maps is NaN: no data to import$"):
        read_mat_maps(tmp_path / "empty.mat")


def test_import_real_2020_maps_node_by_node(real_maps, real_model):
    maps, _ = real_maps
    mat = scipy.io.loadmat(maps)
    grid = mat["mapGrid"][0]
    model = real_model
    assert model.n_notes == 52 and model.grid_shape == (21, 21)
    np.testing.assert_allclose(model.x_mm, np.linspace(0, 50, 21))
    for i in (0, 17, 51):
        np.testing.assert_allclose(model.dx_mm[i], grid[i]["gU"] * 50)
        np.testing.assert_allclose(model.dy_mm[i], grid[i]["gV"] * 50)
        np.testing.assert_allclose(np.hypot(model.std_x_mm[i], model.std_y_mm[i]), grid[i]["STD"] * 50)
    # The matrix's row 3 is y = 7.5 mm, its column 15 is x = 37.5 mm (x right, y down).
    d = model.displacement(26, [[37.5, 7.5]])[0]
    np.testing.assert_allclose(d, [grid[26]["gU"][3, 15] * 50, grid[26]["gV"][3, 15] * 50])
    assert model.notes["frequency_hz"].iloc[0] == pytest.approx(1046.52)
    assert model.notes["name"].iloc[-1] == "D#10"
    assert (model.notes["duration_ms"] == 500).all()
    mag = np.hypot(model.dx_mm, model.dy_mm)
    assert np.median(mag) == pytest.approx(0.096, abs=0.002)
    assert 1.0 <= mag.max() <= 2.2


# ---------------------------------------------------------------------------------------------- export round trips
def _same_fields(a, b):
    """The fields import-mat gives (mean displacement and per-axis noise) are equal bit for bit, NaN included."""
    for name in ("dx_mm", "dy_mm", "std_x_mm", "std_y_mm"):
        np.testing.assert_array_equal(a.fields[name], b.fields[name], err_msg=name, strict=True)
    np.testing.assert_array_equal(a.x_mm, b.x_mm)
    np.testing.assert_array_equal(a.y_mm, b.y_mm)
    np.testing.assert_array_equal(a.n_samples, b.n_samples)
    assert a.plate_size_mm == b.plate_size_mm and a.notes.equals(b.notes)


def test_export_mat_round_trip_gives_identical_fields(tmp_path):
    from chladni_models.plates.matlab import write_mat_maps

    grid = write_maps(tmp_path / "maps.mat", n=3, shape=(5, 4))
    grid[0, 1]["gU"][2, 2] = np.nan  # a node without data stays one
    scipy.io.savemat(tmp_path / "maps.mat", {"mapGrid": grid, **{k: v for k, v in scipy.io.loadmat(
        tmp_path / "maps.mat").items() if k == "modeInfo"}})
    first = read_mat_maps(tmp_path / "maps.mat", plate_size_mm=50)
    write_mat_maps(first, tmp_path / "again.mat")
    second = read_mat_maps(tmp_path / "again.mat", plate_size_mm=50)
    _same_fields(first, second)
    assert second.n_samples[1, 2, 2] == 0
    # The file has the lab's layout: mapGrid(1..n) of gU, gV, STD as [row=y, col=x] grids, and modeInfo.
    mat = scipy.io.loadmat(tmp_path / "again.mat")
    assert mat["mapGrid"].shape == (1, 3) and mat["mapGrid"][0, 0]["gU"].shape == (5, 4)
    np.testing.assert_allclose(mat["mapGrid"][0, 2]["gV"], grid[0, 2]["gV"], rtol=1e-15)
    np.testing.assert_allclose(mat["modeInfo"][0, 0]["freq"].ravel(), [1046.52, 1108.72, 1174.64])
    np.testing.assert_array_equal(mat["modeInfo"][0, 0]["duration"].ravel(), [500, 400, 300])


def test_export_mat_of_a_fitted_like_model_keeps_the_mean_field_and_the_noise_length(reference0, tmp_path):
    from chladni_models.plates.matlab import write_mat_maps

    model = reference0.copy()
    model.fields["std_x_mm"] *= 1.5  # noise that differs between the axes: the layout holds its RMS length
    write_mat_maps(model, tmp_path / "maps.mat")
    back = read_mat_maps(tmp_path / "maps.mat", plate_size_mm=model.plate_size_mm)
    # A value that did not come from MATLAB (mm / 50 * 50) may come back one ulp off, never more.
    np.testing.assert_array_max_ulp(back.dx_mm, model.dx_mm, maxulp=1)
    np.testing.assert_array_max_ulp(back.dy_mm, model.dy_mm, maxulp=1)
    np.testing.assert_allclose(np.hypot(back.std_x_mm, back.std_y_mm), np.hypot(model.std_x_mm, model.std_y_mm),
                               rtol=1e-14)
    np.testing.assert_array_equal(back.std_x_mm, back.std_y_mm)
    assert back.notes[["name", "frequency_hz", "duration_ms"]].equals(model.notes[["name", "frequency_hz",
                                                                                   "duration_ms"]])
    # Once in the layout, further round trips are exact.
    write_mat_maps(back, tmp_path / "again.mat")
    _same_fields(back, read_mat_maps(tmp_path / "again.mat", plate_size_mm=model.plate_size_mm))


def test_export_mat_refuses_a_grid_that_does_not_span_the_plate(reference0, tmp_path):
    from chladni_models.plates.matlab import write_mat_maps

    inner = reference0.resampled(np.linspace(5, 45, 9), np.linspace(5, 45, 9))
    with pytest.raises(InputError, match=r"maps\.mat: the plate model's x grid does not run uniformly from 0 to 50"):
        write_mat_maps(inner, tmp_path / "maps.mat")
    assert not list(tmp_path.iterdir())


def test_export_mat_round_trip_of_the_real_2020_plate(real_maps, real_model, tmp_path):
    from chladni_models.plates.matlab import write_mat_maps

    write_mat_maps(real_model, tmp_path / "maps.mat")
    back = read_mat_maps(tmp_path / "maps.mat", plate_size_mm=50.0)
    _same_fields(real_model, back)
    original = scipy.io.loadmat(real_maps[0])["mapGrid"][0]
    written = scipy.io.loadmat(tmp_path / "maps.mat")["mapGrid"][0]
    for i in (0, 26, 51):
        for field in ("gU", "gV", "STD"):
            np.testing.assert_allclose(written[i][field], original[i][field], rtol=1e-15, atol=0)
