"""Helpers shared by the rig's test files (no tests here): small virtual rigs and their plate models."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

#: A virtual rig small enough for the suite: reference plate 0 at 384 x 384 px (7.7 px/mm, 4.6 px balls).
VIRTUAL_RIG: dict[str, Any] = {
    "format_version": 1,
    "description": "test virtual rig",
    "camera": {"backend": "virtual", "reference_plate": 0, "fps": 42.0, "frame_px": 384, "look": "realistic",
               "seed": 3},
    "plate_size_mm": [50.0, 50.0],
    "particle_diameter_mm": 0.6,
    "signal": {"backend": "null", "sample_rate_hz": 96000, "amplitude": 0.5, "duration_ms": 500, "ramp_ms": 10},
    "settle_ms": 200,
    "safety": {"max_amplitude": 0.8, "max_plays_per_episode": 300, "max_lost_frames": 3},
}


def rig_doc(**changes: Any) -> dict[str, Any]:
    """:data:`VIRTUAL_RIG` with dotted keys changed (None: removed)."""
    doc = json.loads(json.dumps(VIRTUAL_RIG))
    for dotted, value in changes.items():
        *parents, last = dotted.split(".")
        target = doc
        for key in parents:
            target = target.setdefault(key, {})
        if value is None:
            target.pop(last, None)
        else:
            target[last] = value
    return doc


def write_rig(folder: Path, doc: dict[str, Any] | None = None, name: str = "rig.json") -> Path:
    """Write ``doc`` (default :data:`VIRTUAL_RIG`) as ``folder/name``."""
    path = Path(folder) / name
    path.write_text(json.dumps(rig_doc() if doc is None else doc))
    return path


def plate_file(folder: Path, seed: int = 0, name: str = "plate.parquet") -> Path:
    """The reference plate of ``seed`` (the virtual rig's plate for seed 0) written as a plate model."""
    from chladni_models.plates.reference import reference_plate

    path = Path(folder) / name
    reference_plate(seed).write(path)
    return path
