"""Atomic output files, checksums and provenance records shared by every stage."""

from __future__ import annotations

import contextlib
import datetime as _dt
import hashlib
import json
import os
import tempfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from ._version import __version__
from .errors import InputError

__all__ = [
    "METADATA_KEY",
    "atomic_path",
    "json_safe",
    "provenance",
    "read_parquet_table",
    "sha256_file",
    "source_record",
    "write_parquet_table",
]

#: Key of the JSON document stored in the Arrow schema metadata of every table this package writes.
METADATA_KEY = b"chladni_models"


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str], suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` and rename it into place only on success.

    Nothing is left behind when the body raises: a half-written output never replaces a good one.

    Parameters
    ----------
    path : path-like
        Final destination. Its parent folder is created when missing.
    suffix : str, optional
        Suffix of the temporary file (some writers pick the format from it); default: that of ``path``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=(path.suffix if suffix is None else suffix) + ".tmp",
                               dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    # mkstemp creates the file private (0600); give the output the permissions a plain open() would.
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp_path, 0o666 & ~umask)
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()


def json_safe(data: Any) -> Any:
    """``data`` with every float NaN replaced by ``None``, so ``json.dumps`` writes standard JSON (null)."""
    if isinstance(data, dict):
        return {k: json_safe(v) for k, v in data.items()}
    if isinstance(data, list | tuple):
        return [json_safe(v) for v in data]
    if isinstance(data, float) and data != data:
        return None
    return data


def sha256_file(path: str | os.PathLike[str], chunk_bytes: int = 1 << 20) -> str:
    """Hex sha256 digest of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk_bytes):
            digest.update(block)
    return digest.hexdigest()


def source_record(path: str | os.PathLike[str]) -> dict[str, str]:
    """Provenance entry for an input file: its path as given and its sha256."""
    return {"path": str(path), "sha256": sha256_file(path)}


def provenance(producer: str, parameters: Mapping[str, Any] | None = None,
               sources: list[str | os.PathLike[str]] | None = None,
               upstream: list[Mapping[str, Any]] | None = None) -> dict[str, Any]:
    """Build the provenance record that every output table carries.

    Parameters
    ----------
    producer : str
        What made the output, e.g. ``"chladni import-mat"`` or ``"PlateModel.from_arrays"``.
    parameters : mapping, optional
        Every parameter of the producing step (JSON-serialisable).
    sources : list of path-like, optional
        Input files; each is recorded with its sha256.
    upstream : list of mapping, optional
        Provenance records of the inputs, kept so a plate model can be traced back to its recording.
    """
    record: dict[str, Any] = {
        "producer": producer,
        "package": "chladni-models",
        "package_version": __version__,
        "created_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "parameters": dict(parameters or {}),
        "sources": [source_record(p) for p in (sources or [])],
    }
    if upstream:
        record["upstream"] = [dict(u) for u in upstream]
    return record


def write_parquet_table(frame: pd.DataFrame, path: str | os.PathLike[str], metadata: Mapping[str, Any]) -> None:
    """Write ``frame`` to Parquet atomically with ``metadata`` as JSON in the Arrow schema metadata."""
    table = pa.Table.from_pandas(frame, preserve_index=False)
    meta = dict(table.schema.metadata or {})
    meta[METADATA_KEY] = json.dumps(metadata, sort_keys=True, allow_nan=True).encode()
    table = table.replace_schema_metadata(meta)
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, compression="zstd")


def read_parquet_table(path: str | os.PathLike[str], required: list[str] | None = None,
                       what: str = "table") -> tuple[pd.DataFrame, dict[str, Any]]:
    """Read a Parquet table and its metadata, failing with :class:`InputError` on anything unreadable.

    Parameters
    ----------
    path : path-like
        The Parquet file.
    required : list of str, optional
        Columns that must be present.
    what : str
        What the file should be, used in error messages (``"plate model"``, ``"samples table"``).

    Returns
    -------
    frame : DataFrame
    metadata : dict
        The package's metadata document (empty when the file was written by another tool).
    """
    path = Path(path)
    if not path.exists():
        raise InputError(path, "no such file")
    if path.is_dir():
        raise InputError(path, f"is a folder, expected a Parquet {what}")
    try:
        table = pq.read_table(path)
    except (pa.ArrowException, OSError, ValueError) as exc:
        raise InputError(path, f"not a readable Parquet {what} ({exc})") from None
    raw = (table.schema.metadata or {}).get(METADATA_KEY)
    try:
        metadata = json.loads(raw) if raw else {}
    except ValueError:
        raise InputError(path, f"corrupt {what} metadata (invalid JSON)") from None
    frame = table.to_pandas()
    missing = [c for c in (required or []) if c not in frame.columns]
    if missing:
        raise InputError(path, f"{what} lacks column(s) {', '.join(missing)}")
    return frame, metadata
