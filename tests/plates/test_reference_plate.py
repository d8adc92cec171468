import numpy as np
import pytest

from chladni_models.plates.realism import REAL_PLATE_RANGES, plate_statistics
from chladni_models.plates.reference import reference_plate


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4, 5, 6, 7])
def test_reference_plates_look_like_real_plates(seed):
    stats = plate_statistics(reference_plate(seed, grid=21))
    for key, (lo, hi) in REAL_PLATE_RANGES.items():
        assert lo <= stats[key] <= hi, f"seed {seed}: {key} = {stats[key]:.3f} outside [{lo}, {hi}]"


def test_real_plate_passes_the_same_ranges(real_model):
    stats = plate_statistics(real_model)
    assert stats["median_displacement_mm"] == pytest.approx(0.096, abs=0.002)
    assert stats["median_noise_ratio"] == pytest.approx(0.26, abs=0.01)
    assert stats["median_abs_correlation"] == pytest.approx(0.15, abs=0.01)
    for key, (lo, hi) in REAL_PLATE_RANGES.items():
        assert lo <= stats[key] <= hi, key


def test_seed_determines_the_plate():
    a, b, c = reference_plate(3, grid=11), reference_plate(3, grid=11), reference_plate(4, grid=11)
    np.testing.assert_array_equal(a.dx_mm, b.dx_mm)
    assert not np.allclose(a.dx_mm, c.dx_mm)
    assert a.provenance["parameters"]["seed"] == 3


def test_centred_drive_would_be_symmetric_but_reference_plates_are_not():
    # Particles on the plate's symmetry lines of a centrally driven plate could never cross them; the seeded
    # drive offset breaks the symmetry, as on a real plate.
    model = reference_plate(0, grid=21)
    mirrored = -model.dx_mm[:, :, ::-1]
    rel = np.linalg.norm(model.dx_mm - mirrored) / np.linalg.norm(model.dx_mm)
    assert rel > 0.2


def test_particles_following_the_drift_settle_where_the_plate_is_still(reference0):
    # Particles drift to the nodal lines: after repeated plays of one note they sit where that note
    # hardly moves them, far less than where they started.
    model = reference0
    rng = np.random.default_rng(0)
    ratios = []
    for note in range(0, model.n_notes, 4):
        xy = rng.uniform(5, 45, size=(400, 2))
        start = np.nanmean(np.hypot(*model.displacement(note, xy).T))
        for _ in range(40):
            xy = np.clip(xy + np.nan_to_num(model.displacement(note, xy)), 0, 50)
        end = np.nanmean(np.hypot(*model.displacement(note, xy).T))
        ratios.append(end / start)
    assert np.median(ratios) < 0.3


def test_noise_grows_with_vibration(reference0):
    mag = np.hypot(reference0.dx_mm, reference0.dy_mm).ravel()
    noise = np.hypot(reference0.std_x_mm, reference0.std_y_mm).ravel()
    assert np.corrcoef(mag, noise)[0, 1] > 0.5
    assert (noise > 0).all()
