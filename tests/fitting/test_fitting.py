"""PlateFitter and the LOESS engine on synthetic fields with known answers."""

from __future__ import annotations

import inspect
import logging

import numpy as np
import pandas as pd
import pytest

from chladni_models.core.errors import InputError
from chladni_models.core.notes import chromatic_notes
from chladni_models.fitting.fitter import InvalidParameterError, NotFittedError, PlateFitter
from chladni_models.fitting.loess import loess_fit, loess_predict, skmisc_points
from chladni_models.fitting.synthetic import SAMPLES_TABLE_COLUMNS, draw_samples
from chladni_models.plates.model import PlateModel

PLATE = (50.0, 50.0)


def smooth_model(n_notes: int = 2, noise_mm: float = 0.02, grid: int = 51) -> PlateModel:
    """A smooth known field: note k has dx = a sin(2 pi x / 50) cos(pi y / 50), dy = a cos(...) sin(...)."""
    g = np.linspace(0.0, 50.0, grid)
    gx, gy = np.meshgrid(g, g)
    amp = 0.3 * (1 + np.arange(n_notes))[:, None, None]
    dx = amp * np.sin(2 * np.pi * gx / 50) * np.cos(np.pi * gy / 50)
    dy = amp * np.cos(2 * np.pi * gx / 50) * np.sin(np.pi * gy / 50) * 0.5
    std = np.full_like(dx, noise_mm)
    return PlateModel(g, g, dx, dy, std, std * 1.5, notes=chromatic_notes(n_notes), plate_size_mm=PLATE)


def fit(samples: pd.DataFrame, n_notes: int | None = None, **kw) -> PlateFitter:
    """Fit with the test plate; ``n_notes`` chromatic notes (default: as many as the samples use)."""
    if n_notes is None:
        n_notes = int(samples["note"].max()) + 1 if len(samples) else 1
    kw.setdefault("notes", chromatic_notes(n_notes))
    kw.setdefault("plate_size_mm", PLATE)
    kw.setdefault("span", 0.05)
    return PlateFitter(**kw).fit(samples)


def inner(arr: np.ndarray, model: PlateModel, fraction: float = 0.8) -> np.ndarray:
    w, h = model.plate_size_mm
    gx, gy = np.meshgrid(model.x_mm, model.y_mm)
    m = (1 - fraction) / 2
    sel = (gx >= m * w) & (gx <= (1 - m) * w) & (gy >= m * h) & (gy <= (1 - m) * h)
    return arr[..., sel]


# ------------------------------------------------------------------------------------- scikit-misc layout
def test_skmisc_layout_recovers_a_plane_exactly():
    # scikit-misc 0.5.3 reads a 2-D x column by column: without skmisc_points even z = x + 2y goes wrong.
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 50, (2000, 2))
    z = xy[:, 0] + 2 * xy[:, 1]
    pts = np.array([[10.0, 20.0], [30.0, 5.0], [45.0, 45.0], [25.0, 25.0]])
    lo = loess_fit(xy, z, span=0.1, degree=1)
    np.testing.assert_allclose(loess_predict(lo, pts), pts[:, 0] + 2 * pts[:, 1], atol=1e-6)
    np.testing.assert_allclose(lo.outputs.fitted_values, z, atol=1e-6)


def test_skmisc_layout_is_still_needed():
    # Documents the upstream bug the workaround exists for (scikit-misc is pinned to 0.5.3). Should this fail
    # after an upgrade, scikit-misc reads C-ordered x correctly and skmisc_points must become a no-op.
    from skmisc.loess import loess

    rng = np.random.default_rng(1)
    xy = rng.uniform(0, 50, (2000, 2))
    z = xy[:, 0] + 2 * xy[:, 1]
    plain = loess(xy, z, span=0.1, degree=1, normalize=False)
    plain.fit()
    assert np.max(np.abs(plain.outputs.fitted_values - z)) > 1.0
    np.testing.assert_array_equal(skmisc_points(np.array([[1.0, 2.0], [3.0, 4.0]])),
                                  np.array([[1.0, 3.0], [2.0, 4.0]]))


# ------------------------------------------------------------------------------------- known answers
@pytest.fixture(scope="module")
def smooth():
    truth = smooth_model()
    samples = draw_samples(truth, 7500, seed=3)
    return truth, samples, fit(samples)


def test_fits_known_field_noise_and_standard_error(smooth):
    truth, _, fitter = smooth
    model = fitter.to_model()
    ref = truth.resampled(model.x_mm, model.y_mm)
    for k in range(truth.n_notes):
        for field, se in (("dx_mm", "se_dx_mm"), ("dy_mm", "se_dy_mm")):
            err = inner(model.fields[field][k] - ref.fields[field][k], model)
            s = inner(model.fields[se][k], model)
            assert np.all(np.isfinite(err)) and np.all(s > 0)
            # The standard error describes the actual error: z-scores of RMS about 1.
            z_rms = np.sqrt(np.mean((err / s) ** 2))
            assert 0.5 < z_rms < 2.0, (k, field, z_rms)
            rel = np.sqrt(np.mean(err**2)) / np.sqrt(np.mean(inner(ref.fields[field][k], model) ** 2))
            assert rel < 0.05, (k, field, rel)
        for field, true_std in (("std_x_mm", 0.02), ("std_y_mm", 0.03)):
            ratio = np.median(inner(model.fields[field][k], model)) / true_std
            assert 0.9 < ratio < 1.1, (k, field, ratio)


def test_support_counts_and_model_metadata(smooth):
    truth, samples, fitter = smooth
    model = fitter.model_
    assert model.grid_shape == (21, 21)
    assert np.all(model.n_samples > 0)
    # Interior nodes see about span * n samples; corners about a quarter of that.
    q = 0.05 * 7500
    assert 0.8 * q < np.median(model.n_samples[0]) < 1.2 * q
    assert 0.15 * q < model.n_samples[0, 0, 0] < 0.4 * q
    params = model.provenance["parameters"]
    assert params["span"] == 0.05 and params["degree"] == 2 and params["span_selection"] == "fixed"
    assert params["counts"]["used"] == len(samples)
    assert params["engine"].startswith("scikit-misc 0.5.3")
    assert list(model.notes["name"]) == list(truth.notes["name"])


def test_plate_model_round_trip(smooth, tmp_path):
    _, _, fitter = smooth
    path = fitter.to_model().write(tmp_path / "fit.parquet")
    assert PlateModel.read(path).equals(fitter.model_)


def test_estimator_api(smooth):
    truth, samples, fitter = smooth
    fresh = PlateFitter(span=0.05, degree=2, plate_size_mm=PLATE)
    assert not any(k.endswith("_") and not k.startswith("_") for k in vars(fresh))
    assert fresh.get_params()["span"] == 0.05
    with pytest.raises(NotFittedError):
        fresh.predict(0, [[10.0, 10.0]])
    with pytest.raises(NotFittedError):
        fresh.to_model()
    assert fresh.fit(samples) is fresh
    xy = np.array([[12.3, 30.1], [40.0, 7.5]])
    np.testing.assert_array_equal(fresh.predict(1, xy), fitter.model_.displacement(1, xy))
    np.testing.assert_allclose(fresh.predict(1, xy), truth.displacement(1, xy), atol=0.03)
    assert fresh.predict_noise(0, xy).shape == (2, 2)
    assert fresh.to_model() is not fresh.model_


def test_deterministic_and_parallel_equal(smooth):
    _, samples, fitter = smooth
    again = fit(samples, jobs=2)
    for name in ("dx_mm", "std_y_mm", "se_dx_mm"):
        np.testing.assert_array_equal(again.model_.fields[name], fitter.model_.fields[name])
    np.testing.assert_array_equal(again.model_.n_samples, fitter.model_.n_samples)


@pytest.mark.parametrize("span", [0.01, 0.05])
def test_gross_outliers_move_the_fit_less_than_its_noise(span):
    truth = smooth_model(n_notes=1)
    clean = draw_samples(truth, 7500, seed=5)
    dirty = clean.copy()
    rng = np.random.default_rng(6)
    bad = rng.random(len(dirty)) < 0.05
    dirty.loc[bad, ["dx_mm", "dy_mm"]] = rng.uniform(-5, 5, (int(bad.sum()), 2))
    a = fit(clean, span=span).model_
    b = fit(dirty, span=span)
    assert b.per_note_[0]["n_outliers"] >= 0.8 * bad.sum()
    b = b.model_
    for field, se in (("dx_mm", "se_dx_mm"), ("dy_mm", "se_dy_mm")):
        shift = inner(b.fields[field] - a.fields[field], a)
        noise = inner(a.fields[se], a)
        assert np.sqrt(np.mean(shift**2)) < np.sqrt(np.mean(noise**2)), field
        assert np.mean(np.abs(shift) < 2 * noise) > 0.95, field
    # Least squares is moved far more than that (the test would catch a robustness that does nothing).
    ls = fit(dirty, span=span, iterations=0).model_
    ls_shift = np.sqrt(np.mean(inner(ls.dx_mm - a.dx_mm, a) ** 2))
    assert ls_shift > 3 * np.sqrt(np.mean(inner(a.fields["se_dx_mm"], a) ** 2))
    # The noise field is not inflated by the outliers either.
    ratio = np.median(inner(b.std_x_mm, b)) / np.median(inner(a.std_x_mm, a))
    assert 0.9 < ratio < 1.15


def test_auto_span_adapts_to_the_field():
    g = np.linspace(0.0, 50.0, 51)
    gx, gy = np.meshgrid(g, g)
    smooth_dx = 0.5 * np.sin(2 * np.pi * gx / 50)
    sharp_dx = 0.5 * np.sin(2 * np.pi * gx / 10) * np.cos(2 * np.pi * gy / 12)
    dx = np.stack([smooth_dx, sharp_dx])
    std = np.full_like(dx, 0.02)
    truth = PlateModel(g, g, dx, np.zeros_like(dx), std, std, notes=chromatic_notes(2), plate_size_mm=PLATE)
    samples = draw_samples(truth, 4000, seed=7)
    fitter = fit(samples, span="auto", grid=51)
    assert fitter.spans_[1] < fitter.spans_[0]
    assert "gcv" in fitter.per_note_[1]
    assert fitter.model_.provenance["parameters"]["span_selection"].startswith("per note by generalised")
    # The chosen span resolves the sharp note far better than the MATLAB default span of 1/20.
    fixed = fit(samples, span=0.05, grid=51).model_
    err_auto = np.sqrt(np.mean(inner(fitter.model_.dx_mm[1] - sharp_dx, truth) ** 2))
    err_fixed = np.sqrt(np.mean(inner(fixed.dx_mm[1] - sharp_dx, truth) ** 2))
    assert err_auto < 0.5 * err_fixed, (fitter.spans_, err_auto, err_fixed)


# ------------------------------------------------------------------------------------- support, bad input
def test_nodes_outside_the_data_are_unsupported_not_extrapolated(caplog):
    truth = smooth_model(n_notes=1)
    samples = draw_samples(truth, 4000, seed=8)
    left = samples[samples["x_mm"] < 25].reset_index(drop=True)
    with caplog.at_level(logging.WARNING, logger="chladni_models.fitting.fitter"):
        model = fit(left).model_
    assert "outside the samples' support" in caplog.text
    assert f"C6 {int((model.n_samples[0] == 0).sum())}" in caplog.text
    gx = np.meshgrid(model.x_mm, model.y_mm)[0]
    far = gx > 30
    # Many notes of it: one short warning line naming the first three; -v (INFO) lists every note.
    notes = chromatic_notes(12)
    many = pd.concat([left.assign(note=k, frequency_hz=notes["frequency_hz"][k]) for k in range(12)],
                     ignore_index=True)
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="chladni_models.fitting.fitter"):
        fit(many, grid=11)
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "\n" not in warnings[0] and len(warnings[0]) < 250, warnings
    assert "12 note(s) have grid nodes outside" in warnings[0] and "... and 9 more (-v lists them)" in warnings[0]
    full = [r.getMessage() for r in caplog.records if r.getMessage().startswith("unsupported nodes per note")]
    assert len(full) == 1 and full[0].count(",") == 11
    assert np.all(model.n_samples[0][far] == 0)
    assert np.all(np.isnan(model.dx_mm[0][far])) and np.all(np.isnan(model.std_x_mm[0][far]))
    assert np.all(np.isnan(model.fields["se_dy_mm"][0][far]))
    near = gx < 20
    assert np.all(model.n_samples[0][near] > 0) and np.all(np.isfinite(model.dx_mm[0][near]))


def test_note_with_too_few_samples_is_unsupported_with_a_warning(caplog):
    truth = smooth_model(n_notes=3)
    samples = draw_samples(truth, 3000, seed=9)
    samples = pd.concat([samples[samples.note != 1], samples[samples.note == 1].head(20)], ignore_index=True)
    with caplog.at_level(logging.WARNING, logger="chladni_models.fitting.fitter"):
        fitter = fit(samples)
    assert "note 1 (C#6) not fitted" in caplog.text
    assert fitter.unfitted_notes_ == [1]
    assert np.all(fitter.model_.n_samples[1] == 0) and np.all(np.isnan(fitter.model_.dx_mm[1]))
    assert np.all(fitter.model_.n_samples[[0, 2]] > 0)
    assert fitter.counts_["per_note"] == [3000, 20, 3000]


def test_non_finite_and_off_plate_rows_are_dropped_and_counted():
    truth = smooth_model(n_notes=1)
    samples = draw_samples(truth, 3000, seed=10)
    reference = fit(samples)
    extra = samples.head(7).copy()
    extra.loc[extra.index[:3], "dx_mm"] = [np.nan, np.inf, -np.inf]
    extra.loc[extra.index[3], "y_mm"] = np.nan
    extra.loc[extra.index[4:], "x_mm"] = [-1.0, 50.5, 80.0]
    no_note = samples.head(1).assign(note=np.nan)
    dirty = pd.concat([samples, extra, no_note], ignore_index=True)
    fitter = fit(dirty, n_notes=1)
    assert fitter.counts_["non_finite"] == 5 and fitter.counts_["off_plate"] == 3
    assert fitter.counts_["used"] == len(samples)
    np.testing.assert_array_equal(fitter.model_.dx_mm, reference.model_.dx_mm)


@pytest.mark.parametrize("change, message", [
    (lambda s: s.drop(columns=["dy_mm"]), "lacks column(s) dy_mm"),
    (lambda s: s.iloc[:0], "empty"),
    (lambda s: s.assign(note=s["note"] + 0.5), "whole 0-based note indices"),
    (lambda s: s.assign(note="C6"), "whole 0-based note indices"),
    (lambda s: s.assign(note=np.where(s.index == 0, 60, s["note"])), "unknown note 60"),
    (lambda s: s.assign(note=np.where(s.index == 0, -1, s["note"])), "unknown note -1"),
    (lambda s: s.assign(dx_mm=np.nan), "no usable samples"),
    (lambda s: s.assign(frequency_hz=s["frequency_hz"] * 1.5), "frequency_hz"),
])
def test_bad_input_raises_input_error(change, message):
    samples = draw_samples(smooth_model(n_notes=1), 500, seed=11)
    with pytest.raises(InputError, match=message.replace("(", r"\(").replace(")", r"\)")):
        fit(change(samples), n_notes=1)


def test_plate_size_comes_from_metadata_or_is_required():
    truth = smooth_model(n_notes=1)
    samples = draw_samples(truth, 1000, seed=12)
    with pytest.raises(InputError, match="plate size unknown"):
        PlateFitter(span=0.1).fit(samples)
    meta = {"plate": {"width_mm": 50.0, "height_mm": 50.0}, "notes": truth.metadata()["notes"]}
    fitter = PlateFitter(span=0.1).fit(samples, meta)
    assert fitter.model_.plate_size_mm == PLATE and fitter.model_.n_notes == 1
    # Without note metadata the default chromatic scale (52 notes) is assumed.
    assert PlateFitter(span=0.1, plate_size_mm=PLATE).fit(samples).model_.n_notes == 52


@pytest.mark.parametrize("kw", [{"span": 0.0}, {"span": 1.5}, {"span": "best"}, {"span": float("nan")},
                                {"degree": 3}, {"grid": 1}, {"grid": 2.5}, {"iterations": -1}, {"iterations": 11},
                                {"jobs": 0}, {"min_samples": -1}, {"noise_span_factor": 0}, {"support_fraction": 2},
                                {"cell": 0}, {"plate_size_mm": (50, -1)}, {"plate_size_mm": "big"}])
def test_bad_parameters_raise_value_error_in_fit_not_input_error(kw):
    samples = draw_samples(smooth_model(n_notes=1), 200, seed=13)
    fitter = PlateFitter(**{"plate_size_mm": PLATE, **kw})  # the constructor only stores
    (name, value), = kw.items()
    assert getattr(fitter, name) is value
    with pytest.raises(InvalidParameterError) as err:
        fitter.fit(samples)
    assert isinstance(err.value, ValueError) and not isinstance(err.value, InputError)
    assert err.value.parameter == name and str(err.value).startswith(f"{name} ")
    assert not hasattr(fitter, "model_")


# ------------------------------------------------------------------------------------- scikit-learn convention
def test_parameters_come_from_the_signature():
    init = inspect.signature(PlateFitter.__init__).parameters
    names = [n for n in init if n != "self"]
    assert all(init[n].kind is inspect.Parameter.KEYWORD_ONLY for n in names)
    with pytest.raises(TypeError):
        PlateFitter(0.05)  # keyword-only
    fitter = PlateFitter()
    params = fitter.get_params()
    assert list(params) == sorted(names)
    assert params == {n: init[n].default for n in names}
    assert fitter.get_params(deep=False) == params


def test_set_params_round_trip_and_refusal():
    fitter = PlateFitter(span=0.05)
    assert fitter.set_params(span="auto", grid=31) is fitter
    assert fitter.span == "auto" and fitter.grid == 31
    clone = PlateFitter(**fitter.get_params())
    assert clone.get_params() == fitter.get_params()
    with pytest.raises(ValueError, match="invalid parameter 'spam'"):
        fitter.set_params(spam=1)
    with pytest.raises(ValueError, match="invalid parameter"):
        fitter.set_params(model_=None)


def test_check_params_validates_early():
    assert PlateFitter(grid=5).check_params().grid == 5
    with pytest.raises(InvalidParameterError, match="grid must be an integer 2-301, got 1"):
        PlateFitter(grid=1).check_params()


def test_synthetic_samples_contract_and_seed():
    truth = smooth_model(n_notes=2)
    a = draw_samples(truth, 100, seed=1)
    b = draw_samples(truth, 100, seed=1)
    pd.testing.assert_frame_equal(a, b)
    assert tuple(a.columns) == SAMPLES_TABLE_COLUMNS
    assert not draw_samples(truth, 100, seed=2).equals(a)
    assert a["note"].tolist() == [0] * 100 + [1] * 100
    assert a[["x_mm", "y_mm"]].min().min() >= 0 and a[["x_mm", "y_mm"]].max().max() <= 50
    dirty = draw_samples(truth, 2000, seed=1, outlier_fraction=0.1)
    resid = dirty[["dx_mm", "dy_mm"]].to_numpy() - truth.displacement(dirty["note"].to_numpy(),
                                                                     dirty[["x_mm", "y_mm"]].to_numpy())
    assert 0.07 < np.mean(np.hypot(*resid.T) > 0.5) < 0.13
