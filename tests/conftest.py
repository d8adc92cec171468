"""Shared fixtures: the real plate maps in ../shared (skipped when absent) and small plate models."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "real_plates"
REAL_MAPS = SHARED / "maps-2020-5.mat"
REAL_MODE_INFO = SHARED / "modeInfo.mat"


@pytest.fixture(scope="session")
def real_maps() -> tuple[Path, Path]:
    """Paths of the lab's real 2020 maps and mode info; skips when ../shared/real_plates is absent."""
    if not (REAL_MAPS.exists() and REAL_MODE_INFO.exists()):
        pytest.skip(f"real plate maps not available at {SHARED} (validation data lives in ../shared, "
                    "outside the repository)")
    return REAL_MAPS, REAL_MODE_INFO


@pytest.fixture(scope="session")
def real_model(real_maps):
    """The real 2020 plate imported as a PlateModel."""
    from chladni_models.plates.matlab import read_mat_maps

    return read_mat_maps(real_maps[0], plate_size_mm=50.0, mode_info=real_maps[1])


@pytest.fixture(scope="session")
def reference0():
    """Reference plate of seed 0 on a coarse grid (fast)."""
    from chladni_models.plates.reference import reference_plate

    return reference_plate(0, grid=26)
