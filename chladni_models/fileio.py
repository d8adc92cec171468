"""Atomic output files, checksums and provenance records shared by every stage."""

from __future__ import annotations

import contextlib
import datetime as _dt
import hashlib
import json
import os
import shutil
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
    "atomic_folder",
    "atomic_path",
    "check_output_file",
    "check_output_folder",
    "json_safe",
    "provenance",
    "read_parquet_table",
    "sha256_file",
    "source_record",
    "write_parquet_table",
]

#: Key of the JSON document stored in the Arrow schema metadata of every table this package writes.
METADATA_KEY = b"chladni_models"


def _reason(exc: OSError) -> str:
    """The OS's words for a failed write, in one line (``No space left on device``)."""
    return " ".join(str(exc.strerror or exc).split())


def _check_parent(path: Path) -> None:
    """The folder ``path`` will be written in exists (or can be made) and is writable; raises InputError."""
    parent = path.parent if str(path.parent) else Path(".")
    ancestor = parent
    while not ancestor.exists():
        if ancestor.parent == ancestor:
            break
        ancestor = ancestor.parent
    if ancestor.exists() and not ancestor.is_dir():
        raise InputError(path, f"cannot write here: {ancestor} is a file, not a folder")
    if ancestor.exists() and not os.access(ancestor, os.W_OK | os.X_OK):
        raise InputError(path, f"cannot write here: folder {ancestor} is not writable")


def check_output_file(path: str | os.PathLike[str]) -> Path:
    """Check, before any work starts, that a file output can be written at ``path``; returns it as a Path.

    Raises
    ------
    InputError
        ``path`` is a folder, its parent is a file, or its folder is not writable.
    """
    path = Path(path)
    if path.is_dir():
        raise InputError(path, "is a folder; give a file name for this output")
    _check_parent(path)
    return path


def check_output_folder(path: str | os.PathLike[str], *, force: bool = False) -> Path:
    """Check, before any work starts, that a folder output can be built at ``path``; returns it as a Path.

    Parameters
    ----------
    path : path-like
        The output folder.
    force : bool
        Whether an existing folder may be replaced (only after the new one is complete: :func:`atomic_folder`).

    Raises
    ------
    InputError
        ``path`` is a file, exists without ``force``, or its parent is not a writable folder.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise InputError(path, "is a file; give a folder for this output")
    if path.exists() and not force:
        raise InputError(path, "exists; use --force to replace it (it is replaced only once the new one is complete)")
    _check_parent(path)
    return path


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str], suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` and rename it into place only on success.

    Nothing is left behind when the body raises: a half-written output never replaces a good one. An OS error
    while writing (a full disk, a read-only folder, ``path`` a folder) becomes an :class:`InputError` naming
    ``path``.

    Parameters
    ----------
    path : path-like
        Final destination. Its parent folder is created when missing.
    suffix : str, optional
        Suffix of the temporary file (some writers pick the format from it); default: that of ``path``.
    """
    path = check_output_file(path)
    tmp_path: Path | None = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.",
                                   suffix=(path.suffix if suffix is None else suffix) + ".tmp", dir=path.parent)
        os.close(fd)
        tmp_path = Path(tmp)
        # mkstemp creates the file private (0600); give the output the permissions a plain open() would.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp_path, 0o666 & ~umask)
        yield tmp_path
        os.replace(tmp_path, path)
    except OSError as exc:
        raise InputError(path, f"cannot write ({_reason(exc)})") from None
    finally:
        if tmp_path is not None:
            with contextlib.suppress(FileNotFoundError):
                tmp_path.unlink()


@contextlib.contextmanager
def atomic_folder(path: str | os.PathLike[str], *, force: bool = False) -> Iterator[Path]:
    """Yield a temporary folder beside ``path``; swap it in for ``path`` only when the body completes.

    A failure or an interrupt removes the temporary folder and leaves an existing ``path`` as it was, byte for
    byte; with ``force`` an existing ``path`` is replaced only after the new folder is complete (moved aside,
    the new one renamed into place, the old one deleted). OS errors become an :class:`InputError` naming
    ``path``.

    Raises
    ------
    InputError
        See :func:`check_output_folder`, and any OS error while building or swapping.
    """
    path = check_output_folder(path, force=force)
    tmp: Path | None = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.partial-", dir=path.parent))
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o777 & ~umask)
        yield tmp
        if path.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{path.name}.old-", dir=path.parent))
            os.replace(path, old / path.name)
            try:
                os.replace(tmp, path)
            except OSError:
                os.replace(old / path.name, path)
                raise
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    except OSError as exc:
        raise InputError(path, f"cannot write ({_reason(exc)})") from None
    finally:
        if tmp is not None and tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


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
