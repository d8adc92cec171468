import numpy as np
import pytest
import scipy.io

from chladni_models import InputError
from chladni_models.matlab import read_mat_maps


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
