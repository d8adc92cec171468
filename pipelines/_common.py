"""Helpers shared by the stage modules: argument types and output."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from chladni_models.fileio import json_safe


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be positive, got {text}")
    return value


def plate_size(text: str) -> tuple[float, float]:
    """argparse type: ``W`` or ``W,H`` in mm, both positive."""
    parts = text.split(",")
    if len(parts) not in (1, 2):
        raise argparse.ArgumentTypeError(f"expected W or W,H in mm, got {text!r}")
    values = [positive_float(p) for p in parts]
    return (values[0], values[-1])


def print_json(data: Any) -> None:
    """Print ``data`` as indented JSON (NaN written as null) on stdout."""
    json.dump(json_safe(data), sys.stdout, indent=2, sort_keys=False)
    sys.stdout.write("\n")
