"""Fit a plate model from displacement samples: robust 2-D LOESS per note of dx, dy and the noise fields.

:class:`PlateFitter` is the estimator, in scikit-learn's convention: keyword-only ``__init__`` that only
stores its parameters, :meth:`~PlateFitter.get_params` / :meth:`~PlateFitter.set_params` read their names from
that signature, :meth:`~PlateFitter.fit` validates them (:class:`InvalidParameterError`, a ``ValueError``),
learns attributes ending in ``_`` and returns ``self``. It checks and splits the samples by note, runs the
per-note fit of :mod:`chladni_models.fitting.loess` (the method: LOESS engine, robustness, noise fields, standard
errors, support, ``span="auto"``; see ``docs/fitting.md``) in worker processes, and assembles the model.

Missing-data policy
-------------------
Rows with a NaN or infinite ``x_mm, y_mm, dx_mm, dy_mm`` (or a missing ``note``) are dropped and counted
(``counts_["non_finite"]``); rows outside the plate are dropped and counted (``counts_["off_plate"]``); a
note with fewer than ``min_samples`` usable samples is not fitted (all its nodes unsupported, a warning naming
it); a note with no samples at all is treated the same way. Nothing NaN is ever propagated into a fit. Input
that cannot be fitted at all (missing column, non-integer or unknown note, no usable sample) raises
:class:`InputError`; a bad parameter raises :class:`InvalidParameterError`.
"""

from __future__ import annotations

import inspect
import logging
import multiprocessing
import numbers
import os
import sys
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np
import pandas as pd

from chladni_models.core.errors import InputError, InvalidParameterError
from chladni_models.core.fileio import provenance as make_provenance
from chladni_models.core.notes import DEFAULT_N_NOTES, chromatic_notes
from chladni_models.core.tables import PLATE_FIELDS, SAMPLES, normalise_notes
from chladni_models.core.workers import process_pool
from chladni_models.fitting.loess import AUTO_SPANS, ROBUST_CUTOFF, FitSettings, NoteFit, engine_version, fit_note
from chladni_models.plates.model import MAX_GRID, PlateModel

__all__ = [
    "AUTO_SPANS",
    "InvalidParameterError",
    "NotFittedError",
    "PlateFitter",
]

logger = logging.getLogger(__name__)


class NotFittedError(RuntimeError):
    """Raised by :meth:`PlateFitter.predict` and :meth:`PlateFitter.to_model` before :meth:`PlateFitter.fit`."""


def _is_int(value: Any) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and bool(np.isfinite(value))


class _NoteJob(NamedTuple):
    """One note's samples and where to fit them, for a worker process."""

    note: int
    xy: np.ndarray
    dx: np.ndarray
    dy: np.ndarray
    nodes: np.ndarray
    plate_area_mm2: float
    settings: FitSettings


def _fit_note_job(job: _NoteJob) -> tuple[int, NoteFit]:
    return job.note, fit_note(job.xy, job.dx, job.dy, job.nodes, job.plate_area_mm2, job.settings)


class _Usable(NamedTuple):
    """The samples that enter the fit (finite, on the plate), with the note table and the plate size."""

    notes: pd.DataFrame
    plate: tuple[float, float]
    xy: np.ndarray
    dx: np.ndarray
    dy: np.ndarray
    note: np.ndarray
    counts: dict[str, Any]


# ---------------------------------------------------------------------------------------------- estimator

def _first(items: list[str], sep: str, n: int = 3) -> str:
    """The first ``n`` of ``items`` joined by ``sep``, and how many more (``-v`` lists them all)."""
    more = f"{sep}... and {len(items) - n} more (-v lists them)" if len(items) > n else ""
    return sep.join(items[:n]) + more

class PlateFitter:
    """Fit a :class:`~chladni_models.plates.model.PlateModel` from displacement samples (scikit-learn style).

    ``__init__`` only stores the parameters; :meth:`fit` validates them, learns (attributes ending in ``_``) and
    returns ``self``; :meth:`to_model` and :meth:`predict` need a fitted estimator.

    Parameters
    ----------
    span : float or "auto"
        Fraction of a note's samples in each local fit (0 < span <= 1), or ``"auto"`` to choose it per note
        by generalised cross-validation among :data:`AUTO_SPANS`. Raised per note to the minimum that leaves
        20 neighbours in each local fit (10 for ``degree=1``).
    degree : int
        Local polynomial degree, 1 (linear) or 2 (quadratic).
    grid : int
        Nodes per axis of the output grid (covering the plate, edges included), at least 2.
    iterations : int
        Robustness (bisquare) iterations, 0-10; 0 gives a least-squares fit.
    noise_span_factor : float
        Span of the noise (squared-residual) fits relative to ``span`` (0 < factor <= 100).
    support_fraction : float
        A node is unsupported when fewer than this fraction (0-1) of a local fit's samples lie within the local
        fit's radius at mean density.
    min_samples : int
        Notes with fewer usable samples are not fitted (all nodes unsupported, with a warning).
    plate_size_mm : float or (float, float), optional
        Plate width and height in mm; default: from the samples' metadata (see :meth:`fit`).
    notes : DataFrame, optional
        Note table (:data:`chladni_models.core.tables.NOTES`); default: from the samples' metadata, else the chromatic
        scale from C6 (52 notes).
    jobs : int
        Worker processes for the notes.
    cell : float
        netlib kd-tree cell size (accuracy of the interpolated LOESS surface), > 0.
    progress : bool
        Show a progress bar (stderr) over the notes.

    Attributes
    ----------
    model_ : PlateModel
        The fitted model.
    spans_ : ndarray (n_notes,)
        Span used per note (NaN when the note was not fitted).
    counts_ : dict
        Rows read, dropped (``non_finite``, ``off_plate``) and used, and per-note sample counts.
    per_note_ : list of dict
        Per note: ``note, name, n_samples, span, n_outliers, supported_nodes, unstable_nodes`` (left
        unsupported by the variance-inflation rule), ``unfitted_reason``
        (and ``gcv`` scores per candidate span with ``span="auto"``).
    unfitted_notes_ : list of int
        Notes left without any supported node.
    """

    def __init__(self, *, span: float | str = 0.01, degree: int = 2, grid: int = 21, iterations: int = 2,
                 noise_span_factor: float = 2.0, support_fraction: float = 0.1, min_samples: int = 50,
                 plate_size_mm: float | tuple[float, float] | None = None, notes: pd.DataFrame | None = None,
                 jobs: int = 1, cell: float = 0.2, progress: bool = False) -> None:
        self.span = span
        self.degree = degree
        self.grid = grid
        self.iterations = iterations
        self.noise_span_factor = noise_span_factor
        self.support_fraction = support_fraction
        self.min_samples = min_samples
        self.plate_size_mm = plate_size_mm
        self.notes = notes
        self.jobs = jobs
        self.cell = cell
        self.progress = progress

    # ------------------------------------------------------------------ parameters
    @classmethod
    def _get_param_names(cls) -> list[str]:
        """The parameter names: those of ``__init__``'s signature, sorted (scikit-learn's rule)."""
        params = [p for p in inspect.signature(cls.__init__).parameters.values() if p.name != "self"]
        for p in params:
            if p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD):
                raise RuntimeError(f"{cls.__name__}.__init__ must list its parameters explicitly (no *args, "
                                   f"**kwargs): found {p}")
        return sorted(p.name for p in params)

    def get_params(self, deep: bool = True) -> dict[str, Any]:
        """The parameters of this estimator (scikit-learn's convention).

        Parameters
        ----------
        deep : bool
            Also return the parameters of parameters that are estimators themselves, as ``name__param``.
        """
        out: dict[str, Any] = {}
        for name in self._get_param_names():
            value = getattr(self, name)
            if deep and hasattr(value, "get_params") and not isinstance(value, type):
                out.update((f"{name}__{k}", v) for k, v in value.get_params().items())
            out[name] = value
        return out

    def set_params(self, **params: Any) -> PlateFitter:
        """Set parameters (``name=value``, or ``name__param=value`` for a nested estimator); returns ``self``.

        Raises
        ------
        ValueError
            For a name that is not a parameter.
        """
        valid = self.get_params(deep=True)
        nested: dict[str, dict[str, Any]] = {}
        for key, value in params.items():
            name, _, sub = key.partition("__")
            if name not in valid:
                raise ValueError(f"invalid parameter {name!r} for {type(self).__name__}; valid parameters: "
                                 f"{', '.join(self._get_param_names())}")
            if sub:
                nested.setdefault(name, {})[sub] = value
            else:
                setattr(self, name, value)
                valid[name] = value
        for name, sub_params in nested.items():
            valid[name].set_params(**sub_params)
        return self

    def _validate_params(self) -> None:
        """Raise :class:`InvalidParameterError` for a parameter outside its range (called by :meth:`fit`)."""
        span = self.span
        if not (span == "auto" if isinstance(span, str) else _is_number(span) and 0 < float(span) <= 1):
            raise InvalidParameterError("span", f"must be a fraction in (0, 1] or 'auto', got {span!r}")
        checks = (
            ("degree", _is_int(self.degree) and self.degree in (1, 2), "must be 1 or 2"),
            ("grid", _is_int(self.grid) and 2 <= self.grid <= MAX_GRID, f"must be an integer 2-{MAX_GRID}"),
            ("iterations", _is_int(self.iterations) and 0 <= self.iterations <= 10, "must be an integer 0-10"),
            ("noise_span_factor", _is_number(self.noise_span_factor) and 0 < self.noise_span_factor <= 100,
             "must be positive (at most 100)"),
            ("support_fraction", _is_number(self.support_fraction) and 0 <= self.support_fraction <= 1,
             "must be a fraction in [0, 1]"),
            ("min_samples", _is_int(self.min_samples) and self.min_samples >= 0, "must be a non-negative integer"),
            ("jobs", _is_int(self.jobs) and self.jobs >= 1, "must be a positive integer"),
            ("cell", _is_number(self.cell) and self.cell > 0, "must be positive"),
        )
        for name, ok, problem in checks:
            if not ok:
                raise InvalidParameterError(name, f"{problem}, got {getattr(self, name)!r}")
        size = self.plate_size_mm
        if size is not None:
            sizes = [size, size] if np.isscalar(size) else list(size) if isinstance(size, Sequence | np.ndarray) else []
            if len(sizes) != 2 or not all(_is_number(v) and v > 0 for v in sizes):
                raise InvalidParameterError("plate_size_mm", f"must be W or (W, H) in positive mm, got {size!r}")

    def check_params(self) -> PlateFitter:
        """Validate the parameters now, as :meth:`fit` will (the command line does it before reading any input);
        returns ``self``.

        Raises
        ------
        InvalidParameterError
            For a parameter outside its range.
        """
        self._validate_params()
        return self

    def _settings(self) -> FitSettings:
        return FitSettings(span=self.span if self.span == "auto" else float(self.span), degree=int(self.degree),
                           iterations=int(self.iterations), cell=float(self.cell),
                           noise_span_factor=float(self.noise_span_factor),
                           support_fraction=float(self.support_fraction), min_samples=int(self.min_samples))

    # ------------------------------------------------------------------ fit
    def fit(self, samples: pd.DataFrame, metadata: Mapping[str, Any] | None = None, *,
            source: str | None = None, sources: Sequence[str | os.PathLike[str]] | None = None,
            upstream: Sequence[Mapping[str, Any]] | None = None,
            producer: str = "chladni_models.fitting.fitter.PlateFitter") -> PlateFitter:
        """Fit every note's fields.

        Parameters
        ----------
        samples : DataFrame
            Samples table with at least the required :data:`chladni_models.core.tables.SAMPLES` columns (mm; ``note``
            0-based int).
        metadata : mapping, optional
            The samples table's metadata (``plate``, ``notes``, ``provenance``); supplies the plate size
            and notes unless given to the constructor.
        source : str, optional
            File name used in error messages.
        sources, upstream : optional
            Input files (recorded with their sha256) and their provenance, for the model's provenance.
        producer : str
            Producer named in the model's provenance (the CLI passes ``"chladni fit"``).

        Returns
        -------
        self

        Raises
        ------
        InvalidParameterError
            A parameter outside its range.
        InputError
            Missing columns, non-integer or unknown notes, unknown plate size, no usable sample.
        """
        self._validate_params()
        usable = self._usable_samples(samples, dict(metadata or {}), source)
        notes, (w, h), counts = usable.notes, usable.plate, usable.counts
        n_notes = len(notes)
        xs = np.linspace(0.0, w, self.grid)
        ys = np.linspace(0.0, h, self.grid)
        gx, gy = np.meshgrid(xs, ys)
        nodes = np.stack([gx.ravel(), gy.ravel()], axis=1)
        order = np.argsort(usable.note, kind="stable")
        bounds = np.searchsorted(usable.note[order], np.arange(n_notes + 1))
        settings = self._settings()
        jobs = []
        for k in range(n_notes):
            sel = order[bounds[k]:bounds[k + 1]]
            jobs.append(_NoteJob(k, usable.xy[sel], usable.dx[sel], usable.dy[sel], nodes, w * h, settings))
        counts["per_note"] = [int(bounds[k + 1] - bounds[k]) for k in range(n_notes)]
        results = self._run_jobs(jobs)
        shape = (n_notes, self.grid, self.grid)
        arrays = {key: np.full(shape, np.nan) for key in PLATE_FIELDS}
        support = np.zeros(shape, dtype=np.int64)
        per_note = []
        spans = np.full(n_notes, np.nan)
        unfitted = []
        partial: list[str] = []
        unfitted_text: list[str] = []
        for k in range(n_notes):
            res = results[k]
            for key in arrays:
                arrays[key][k] = res.fields[key].reshape(self.grid, self.grid)
            support[k] = res.n_samples.reshape(self.grid, self.grid)
            name = str(notes["name"].iloc[k])
            n_supported = int((support[k] > 0).sum())
            if res.span is not None:
                spans[k] = res.span
            if n_supported == 0:
                unfitted.append(k)
                unfitted_text.append(f"note {k} ({name}) not fitted ({res.reason or 'no supported node'})")
            elif n_supported < support[k].size:
                partial.append(f"{name} {support[k].size - n_supported}")
            entry = {"note": k, "name": name, "n_samples": int(res.n),
                     "span": None if res.span is None else float(res.span),
                     "n_outliers": int(res.n_outliers), "supported_nodes": n_supported,
                     "unstable_nodes": int(res.unstable_nodes),
                     "unfitted_reason": res.reason if n_supported == 0 else None}
            if res.gcv:
                entry["gcv"] = res.gcv
            per_note.append(entry)
        # A warning is one line: the first notes and a count; every note at -v (INFO).
        if unfitted_text:
            logger.warning("%d note(s) left unsupported (NaN, n_samples 0): %s", len(unfitted_text),
                           _first(unfitted_text, "; "))
            logger.info("unsupported notes: %s", "; ".join(unfitted_text))
        if partial:
            logger.warning("%d note(s) have grid nodes outside the samples' support, left unsupported (NaN, "
                           "n_samples 0) of %d per note: %s", len(partial), self.grid**2, _first(partial, ", "))
            logger.info("unsupported nodes per note: %s", ", ".join(partial))
        params = {k: v for k, v in self.get_params(deep=False).items() if k not in ("notes", "progress", "jobs")}
        params.update(plate_size_mm=[w, h], engine=engine_version(),
                      method="robust 2-D LOESS (netlib via scikit-misc, least squares with bisquare "
                             "robustness weights shared by dx and dy, local noise scale); noise field: "
                             "degree-1 LOESS of delta-corrected squared residuals; se: equivalent kernel",
                      robust_cutoff=ROBUST_CUTOFF,
                      span_selection=("per note by generalised cross-validation (GCV) over "
                                      f"{list(AUTO_SPANS)}" if self.span == "auto" else "fixed"),
                      spans_used=[None if not np.isfinite(s) else float(s) for s in spans],
                      counts=dict(counts), unfitted_notes=[int(k) for k in unfitted])
        prov = make_provenance(producer, params, sources=list(sources or []),
                               upstream=list(upstream) if upstream else None)
        self.model_ = PlateModel(xs, ys, arrays["dx_mm"], arrays["dy_mm"], arrays["std_x_mm"],
                                 arrays["std_y_mm"], n_samples=support, se_dx_mm=arrays["se_dx_mm"],
                                 se_dy_mm=arrays["se_dy_mm"], notes=notes, plate_size_mm=(w, h),
                                 provenance=prov)
        self.spans_ = spans
        self.counts_ = counts
        self.per_note_ = per_note
        self.unfitted_notes_ = unfitted
        return self

    def _usable_samples(self, samples: pd.DataFrame, metadata: Mapping[str, Any], source: str | None) -> _Usable:
        """Check the samples against the contract and the note table; drop (and count) what cannot be fitted."""
        missing = [c for c in SAMPLES.required if c not in samples.columns]
        if missing:
            raise InputError(source, f"samples table lacks column(s) {', '.join(missing)}")
        plate = self._plate_size(metadata, source)
        frame = samples.loc[:, list(SAMPLES.required)]
        n_rows = len(frame)
        if n_rows == 0:
            raise InputError(source, "samples table is empty")
        if not (pd.api.types.is_numeric_dtype(frame["note"]) or frame["note"].isna().all()):
            raise InputError(source, "column note must hold whole 0-based note indices")
        note_values = pd.to_numeric(frame["note"], errors="coerce").to_numpy(float)
        note_ok = np.isfinite(note_values)
        if not np.all(note_values[note_ok] == np.round(note_values[note_ok])):
            raise InputError(source, "column note must hold whole 0-based note indices")
        note_idx = np.where(note_ok, note_values, -1).astype(np.int64)
        notes = self._notes_table(metadata, source)
        n_notes = len(notes)
        bad_note = note_ok & ((note_idx < 0) | (note_idx >= n_notes))
        if bad_note.any():
            raise InputError(source, f"unknown note {note_idx[bad_note][0]} (the note table has notes "
                                     f"0-{n_notes - 1})")
        values = {col: pd.to_numeric(frame[col], errors="coerce").to_numpy(float)
                  for col in ("x_mm", "y_mm", "dx_mm", "dy_mm")}
        finite = np.logical_and.reduce([note_ok, *(np.isfinite(v) for v in values.values())])
        w, h = plate
        on_plate = (values["x_mm"] >= 0) & (values["x_mm"] <= w) & (values["y_mm"] >= 0) & (values["y_mm"] <= h)
        keep = finite & on_plate
        counts: dict[str, Any] = {"rows": int(n_rows), "non_finite": int((~finite).sum()),
                                  "off_plate": int((finite & ~on_plate).sum()), "used": int(keep.sum())}
        if counts["non_finite"]:
            logger.warning("dropped %d sample(s) with NaN or infinite values", counts["non_finite"])
        if counts["off_plate"]:
            logger.warning("dropped %d sample(s) outside the %gx%g mm plate", counts["off_plate"], w, h)
        if counts["used"] == 0:
            raise InputError(source, f"no usable samples ({counts['non_finite']} non-finite, "
                                     f"{counts['off_plate']} off the plate of {n_rows})")
        self._check_frequencies(frame["frequency_hz"].to_numpy()[keep], note_idx[keep], notes, source)
        xy = np.stack([values["x_mm"][keep], values["y_mm"][keep]], axis=1)
        return _Usable(notes, plate, xy, values["dx_mm"][keep], values["dy_mm"][keep], note_idx[keep], counts)

    def _run_jobs(self, jobs: list[_NoteJob]) -> dict[int, NoteFit]:
        from chladni_models.core.progress import progress_bar

        bar = progress_bar(total=len(jobs), desc="fit notes", unit="note", disable=not self.progress or None,
                           leave=False)
        results: dict[int, NoteFit] = {}
        try:
            if self.jobs <= 1 or len(jobs) <= 1:
                for job in jobs:
                    k, res = _fit_note_job(job)
                    results[k] = res
                    bar.update()
            else:
                # fork is fast; spawn is safe when torch (whose threads do not survive a fork) is loaded.
                methods = multiprocessing.get_all_start_methods()
                use_fork = "fork" in methods and "torch" not in sys.modules
                method = "fork" if use_fork else "spawn"
                # Largest notes first so the workers finish together.
                ordered = sorted(jobs, key=lambda job: -len(job.xy))
                with process_pool(min(self.jobs, len(jobs)), method) as pool:
                    for k, res in pool.imap(_fit_note_job, ordered, chunksize=1):
                        results[k] = res
                        bar.update()
        finally:
            bar.close()
        return results

    def _plate_size(self, metadata: Mapping[str, Any], source: str | None) -> tuple[float, float]:
        if self.plate_size_mm is not None:
            size = self.plate_size_mm
            if np.isscalar(size):
                size = (size, size)
            w, h = (float(v) for v in size)
        else:
            plate = metadata.get("plate")
            if not plate:
                raise InputError(source, "plate size unknown: the samples carry no plate metadata "
                                         "(give --plate-size-mm)")
            try:
                w, h = float(plate["width_mm"]), float(plate["height_mm"])
            except (KeyError, TypeError, ValueError):
                raise InputError(source, f"samples metadata has an invalid plate entry {plate!r}") from None
        if not (np.isfinite(w) and np.isfinite(h) and w > 0 and h > 0):
            raise InputError(source, f"plate size must be positive, got {w}x{h} mm")
        return (w, h)

    def _notes_table(self, metadata: Mapping[str, Any], source: str | None) -> pd.DataFrame:
        if self.notes is not None:
            return normalise_notes(self.notes, source)
        if metadata.get("notes"):
            return normalise_notes(metadata["notes"], source)
        return chromatic_notes(DEFAULT_N_NOTES)

    @staticmethod
    def _check_frequencies(freq: np.ndarray, notes_idx: np.ndarray, notes: pd.DataFrame,
                           source: str | None) -> None:
        f = pd.to_numeric(pd.Series(freq), errors="coerce").to_numpy(float)
        table = notes["frequency_hz"].to_numpy(float)[notes_idx]
        ok = np.isfinite(f) & np.isfinite(table)
        bad = ok & (np.abs(f - table) > 0.01 * table)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise InputError(source, f"note {int(notes_idx[i])} has frequency_hz {f[i]:g} in the samples but "
                                     f"{table[i]:g} in the note table (wrong note table?)")

    # ------------------------------------------------------------------ use
    def _check_fitted(self) -> None:
        if not hasattr(self, "model_"):
            raise NotFittedError("this PlateFitter is not fitted yet: call fit(samples) first")

    def to_model(self) -> PlateModel:
        """The fitted plate model (a copy)."""
        self._check_fitted()
        return self.model_.copy()

    def predict(self, note: Any, xy_mm: Any) -> np.ndarray:
        """Fitted mean displacement at ``xy_mm`` (..., 2), mm, bilinear between the grid nodes.

        NaN off the plate and near unsupported nodes (see :meth:`PlateModel.displacement`).
        """
        self._check_fitted()
        return self.model_.displacement(note, xy_mm)

    def predict_noise(self, note: Any, xy_mm: Any) -> np.ndarray:
        """Fitted per-axis noise std at ``xy_mm`` (..., 2), mm."""
        self._check_fitted()
        return self.model_.noise_std(note, xy_mm)
