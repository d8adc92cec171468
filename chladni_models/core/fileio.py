"""Atomic output files, checksums and provenance records shared by every stage."""

from __future__ import annotations

import contextlib
import datetime as _dt
import hashlib
import json
import os
import re
import secrets
import shutil
import signal
import stat
import tempfile
import threading
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from chladni_models._version import __version__, code_identity
from chladni_models.core.errors import InputError

__all__ = [
    "METADATA_KEY",
    "atomic_folder",
    "atomic_path",
    "atomic_paths",
    "check_output_file",
    "check_output_files",
    "check_output_folder",
    "interrupts_deferred",
    "json_safe",
    "provenance",
    "read_parquet_table",
    "sha256_file",
    "source_record",
    "starts_with",
    "write_parquet_table",
]

#: Key of the JSON document stored in the Arrow schema metadata of every table this package writes.
METADATA_KEY = b"chladni_models"


#: How Arrow reports an OS error it met (``... Detail: [errno 27] File too large``).
_ARROW_ERRNO = re.compile(r"\[errno (\d+)\]")


def _reason(exc: OSError) -> str:
    """The OS's words for a failed write, in one line (``No space left on device``)."""
    # Arrow buries the OS's words in its own ("Error writing bytes to file. Detail: [errno 27] File too large").
    found = _ARROW_ERRNO.search(str(exc))
    if found:
        return os.strerror(int(found.group(1)))
    return " ".join(str(exc.strerror or exc).split())


#: The signals that end a run (Ctrl-C, and the SIGTERM that the command line turns into an interrupt).
_INTERRUPTS = frozenset({signal.SIGINT, signal.SIGTERM})


@contextlib.contextmanager
def interrupts_deferred() -> Iterator[None]:
    """Hold ``SIGINT`` and ``SIGTERM`` back while the block runs; one that arrived is delivered when it ends.

    For the few steps that an interrupt must not split: swapping a set of outputs into place, starting a
    worker pool. In the main thread a signal that arrives is noted and raised again at the end of the block,
    for the handler that was in place (the command line's interrupt, or the default: the end of the process).
    The signals are also blocked in the calling thread, so processes started inside the block inherit them
    held (their start-up code must release them).
    """
    noted: list[int] = []
    previous: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for signum in _INTERRUPTS:
            handler = signal.getsignal(signum)
            # Another thread may take the signal even while this one blocks it: the note catches it anyway.
            if handler not in (signal.SIG_IGN, None):
                previous[signum] = signal.signal(signum, lambda number, _frame: noted.append(number))
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, _INTERRUPTS) if hasattr(signal, "pthread_sigmask") else None
    try:
        yield
    finally:
        if mask is not None:
            signal.pthread_sigmask(signal.SIG_SETMASK, mask)  # one pending here is noted now
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        for signum in dict.fromkeys(noted):
            signal.raise_signal(signum)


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
        ``path`` is a folder (or ends with a path separator), its parent is a file, or its folder is not
        writable.
    """
    text = os.fspath(path)
    if not text:
        raise InputError(None, "an output file name is empty")
    path = Path(path)
    if path.is_dir():
        raise InputError(path, "is a folder; give a file name for this output")
    if text.endswith(os.sep) or (os.altsep and text.endswith(os.altsep)):
        raise InputError(text, "ends with a path separator, so names a folder; give a file name for this output")
    if _is_special(path):
        if not os.access(path, os.W_OK):
            raise InputError(path, "cannot write here: not writable")
        return path
    _check_parent(path)
    return path


def check_output_files(paths: Sequence[str | os.PathLike[str] | None]) -> list[Path | None]:
    """:func:`check_output_file` for each of several outputs of one run (``None``: not wanted), which must differ.

    Raises
    ------
    InputError
        As :func:`check_output_file`, or a file given for two of the outputs.
    """
    finals = [None if p is None else check_output_file(p) for p in paths]
    seen: dict[str, Path] = {}
    for final in finals:
        if final is None or _is_special(final):  # /dev/null may take several
            continue
        key = os.path.realpath(final)
        if key in seen:
            also = "" if str(seen[key]) == str(final) else f" (also as {seen[key]})"
            raise InputError(final, f"is given for two outputs{also}")
        seen[key] = final
    return finals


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
    if not os.fspath(path):
        raise InputError(None, "an output folder name is empty")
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
    if _is_special(path):
        # /dev/null, a named pipe: written through (a rename would replace the device node itself).
        try:
            yield path
        except OSError as exc:
            raise InputError(path, f"cannot write ({_reason(exc)})") from None
        return
    tmp_path: Path | None = None
    try:
        tmp_path = _temp_file(path, suffix)
        yield tmp_path
        os.replace(tmp_path, path)
    except OSError as exc:
        raise InputError(path, f"cannot write ({_reason(exc)})") from None
    finally:
        if tmp_path is not None:
            with contextlib.suppress(FileNotFoundError):
                tmp_path.unlink()


def _is_special(path: Path) -> bool:
    """Whether ``path`` exists as something other than a regular file or folder (a device, a pipe)."""
    try:
        mode = path.stat().st_mode
    except OSError:
        return False
    return not (stat.S_ISREG(mode) or stat.S_ISDIR(mode))


def _temp_file(path: Path, suffix: str | None = None) -> Path:
    """A new empty file beside ``path`` (its folder made when missing) with the permissions of a plain open()."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=(path.suffix if suffix is None else suffix) + ".tmp",
                               dir=path.parent)
    os.close(fd)
    # mkstemp creates the file private (0600); give the output the permissions a plain open() would.
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    return Path(tmp)


@contextlib.contextmanager
def atomic_paths(paths: Sequence[str | os.PathLike[str] | None]) -> Iterator[list[Path | None]]:
    """Yield a temporary path beside each of ``paths``; rename them all into place when the body completes.

    All or nothing: a failure or an interrupt anywhere (in the body or while renaming) leaves every destination
    as it was before, byte for byte, and no temporary file behind. The renames run with interrupts deferred,
    and a pre-existing destination stays reachable (hard-linked aside) until all are in. Errors name the
    destination: an :class:`InputError` raised for one of the temporary paths (say, by
    :func:`write_parquet_table` writing into it) is raised again for its destination.

    Parameters
    ----------
    paths : sequence of path-like or None
        The destinations; ``None`` (an output not wanted) yields ``None`` in its place.

    Raises
    ------
    InputError
        See :func:`check_output_file`; a destination given twice; any OS error while writing or renaming.
    """
    finals = check_output_files(paths)
    temps: list[Path | None] = list(finals)  # a device or a pipe is written through
    by_temp: dict[str, Path] = {}
    failed: Path | None = None  # the destination that an OS error concerns
    try:
        for i, final in enumerate(finals):
            if final is not None and not _is_special(final):
                failed = final
                temps[i] = _temp_file(final)
                by_temp[str(temps[i])] = final
        failed = None
        try:
            yield list(temps)
        except InputError as exc:
            if exc.path in by_temp:
                raise InputError(by_temp[exc.path], exc.problem) from None
            raise
        except OSError as exc:
            failed = by_temp.get(str(exc.filename))
            raise
        _replace_all([(Path(t), f) for t, f in by_temp.items()])
    except OSError as exc:
        where = failed or next((f for f in finals if f is not None), None)
        raise InputError(where, f"cannot write ({_reason(exc)})") from None
    finally:
        for tmp in by_temp:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)


def _replace_all(pairs: list[tuple[Path, Path]]) -> None:
    """Rename each temporary file onto its destination, all or none; raises InputError naming the one that failed."""
    done: list[tuple[Path, Path | None]] = []
    with interrupts_deferred():
        try:
            for tmp, final in pairs:
                backup = None
                if final.exists():
                    # Hard-linked aside, the old file can be put back if a later rename fails.
                    backup = final.parent / f".{final.name}.{secrets.token_hex(4)}.old.tmp"
                    try:
                        os.link(final, backup)
                    except OSError:  # no hard links on this file system: replaced without a way back
                        backup = None
                done.append((final, backup))
                try:
                    os.replace(tmp, final)
                except OSError as exc:
                    done.pop()
                    if backup is not None:
                        backup.unlink()
                    for put_back, old in reversed(done):
                        with contextlib.suppress(OSError):
                            if old is not None:
                                os.replace(old, put_back)
                            else:
                                put_back.unlink()
                    raise InputError(final, f"cannot write ({_reason(exc)})") from None
        finally:
            for _final, old in done:
                if old is not None:
                    with contextlib.suppress(FileNotFoundError):
                        old.unlink()


@contextlib.contextmanager
def atomic_folder(path: str | os.PathLike[str], *, force: bool = False) -> Iterator[Path]:
    """Yield a temporary folder beside ``path``; swap it in for ``path`` only when the body completes.

    A failure or an interrupt removes the temporary folder and leaves an existing ``path`` as it was, byte for
    byte; with ``force`` an existing ``path`` is replaced only after the new folder is complete (moved aside,
    the new one renamed into place, the old one deleted; interrupts deferred meanwhile). OS errors become an
    :class:`InputError` naming ``path`` (or the file in it); an :class:`InputError` raised for a file in the
    temporary folder is raised again for that file in ``path``.

    Raises
    ------
    InputError
        See :func:`check_output_folder`, and any OS error while building or swapping.
    """
    path = check_output_folder(path, force=force)
    tmp: Path | None = None
    failed: Path | None = None  # the file inside the output that an OS error concerns
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.partial-", dir=path.parent))
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o777 & ~umask)
        try:
            yield tmp
        except InputError as exc:
            # Named where the user will look for it, not in the temporary folder that is gone.
            moved = _moved(exc.path, tmp, path)
            if moved is None:
                raise
            raise InputError(moved, exc.problem) from None
        except OSError as exc:
            failed = _moved(exc.filename, tmp, path)
            raise
        # An interrupt between the two renames would leave neither folder in place.
        with interrupts_deferred():
            if path.exists():
                old = Path(tempfile.mkdtemp(prefix=f".{path.name}.old-", dir=path.parent))
                os.replace(path, old / path.name)
                try:
                    os.replace(tmp, path)
                except OSError:
                    os.replace(old / path.name, path)
                    shutil.rmtree(old, ignore_errors=True)
                    raise
                shutil.rmtree(old, ignore_errors=True)
            else:
                os.replace(tmp, path)
    except OSError as exc:
        raise InputError(failed or path, f"cannot write ({_reason(exc)})") from None
    finally:
        if tmp is not None and tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def _moved(name: str | os.PathLike[str] | None, tmp: Path, path: Path) -> Path | None:
    """Where ``name``, inside the temporary folder ``tmp``, lies in the finished output ``path`` (None: not in it)."""
    if name is None or isinstance(name, int):
        return None
    try:
        return path / Path(name).relative_to(tmp)
    except ValueError:
        return None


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
        # The version alone names many programs: the commit (and whether the checkout had changes) names one.
        "package_commit": code_identity()["commit"],
        "package_dirty": code_identity()["dirty"],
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


def starts_with(path: str | os.PathLike[str], magic: bytes) -> bool:
    """Whether the file at ``path`` begins with ``magic`` (False when it cannot be read)."""
    try:
        with open(path, "rb") as handle:
            return handle.read(len(magic)) == magic
    except OSError:
        return False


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
        if starts_with(path, b"MATLAB"):  # the lab's maps given where a plate model is read
            raise InputError(path, f"is a MATLAB .mat file, not a Parquet {what}: chladni import-mat MAPS.mat "
                                   "--out plate.parquet turns the lab's maps into a plate model") from None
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
