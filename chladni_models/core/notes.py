"""The notes a plate is driven with: names, frequencies, drive amplitude and play duration."""

from __future__ import annotations

import math
import os
from collections.abc import Sequence

import numpy as np
import pandas as pd

from chladni_models.core.errors import InputError

__all__ = [
    "DEFAULT_DURATION_MS",
    "DEFAULT_N_NOTES",
    "NOTE_COLUMNS",
    "SAME_FREQUENCY_RTOL",
    "as_note_indices",
    "check_same_notes",
    "chromatic_notes",
    "frequency_to_name",
    "note_name",
    "notes_table",
    "parse_note",
    "played_notes",
    "resolve_notes",
]

_NAMES = ["C", "C#", "D", "D#", "E", "F", "F#", "G", "G#", "A", "A#", "B"]
#: MIDI number of C6 (1046.50 Hz), the lowest note the lab plays.
_FIRST_MIDI = 84
DEFAULT_N_NOTES = 52
DEFAULT_DURATION_MS = 500.0
#: Columns of a note table, in order.
NOTE_COLUMNS = ["note", "name", "frequency_hz", "amplitude", "duration_ms"]


def note_name(midi: int) -> str:
    """Scientific pitch name of a MIDI note number (69 -> ``"A4"``)."""
    return f"{_NAMES[midi % 12]}{midi // 12 - 1}"


def frequency_to_name(frequency_hz: float) -> str:
    """Name of the equal-tempered note nearest to a frequency (A4 = 440 Hz)."""
    return note_name(round(69 + 12 * math.log2(frequency_hz / 440.0)))


def chromatic_notes(n_notes: int = DEFAULT_N_NOTES, first_midi: int = _FIRST_MIDI,
                    amplitude: float = float("nan"), duration_ms: float = DEFAULT_DURATION_MS) -> pd.DataFrame:
    """The lab's default notes: the equal-tempered chromatic scale from C6 (1046.50 Hz) up.

    With the defaults this is the 52 notes C6 ... D#10 (19912.13 Hz).

    Returns
    -------
    DataFrame
        Columns :data:`NOTE_COLUMNS`; ``note`` is the 0-based index.
    """
    midi = np.arange(first_midi, first_midi + n_notes)
    return pd.DataFrame({
        "note": np.arange(n_notes, dtype=np.int64),
        "name": [note_name(int(m)) for m in midi],
        "frequency_hz": 440.0 * 2.0 ** ((midi - 69) / 12.0),
        "amplitude": np.full(n_notes, amplitude, dtype=float),
        "duration_ms": np.full(n_notes, duration_ms, dtype=float),
    })


def notes_table(frequency_hz: Sequence[float], amplitude: Sequence[float] | None = None,
                duration_ms: Sequence[float] | float = DEFAULT_DURATION_MS,
                names: Sequence[str] | None = None) -> pd.DataFrame:
    """Build a note table from per-note frequencies (Hz), amplitudes and durations (ms).

    Names default to the nearest equal-tempered note; they must be unique, so a name that
    repeats gets its index appended.
    """
    freq = np.asarray(frequency_hz, dtype=float)
    n = freq.size
    amp = np.full(n, np.nan) if amplitude is None else np.asarray(amplitude, dtype=float).reshape(n)
    dur = np.broadcast_to(np.asarray(duration_ms, dtype=float), (n,)).copy()
    labels = list(names) if names is not None else [frequency_to_name(f) for f in freq]
    seen: dict[str, int] = {}
    for i, label in enumerate(labels):
        seen[label] = seen.get(label, 0) + 1
        if seen[label] > 1:
            labels[i] = f"{label}_{i}"
    return pd.DataFrame({"note": np.arange(n, dtype=np.int64), "name": labels, "frequency_hz": freq,
                         "amplitude": amp, "duration_ms": dur})


def _names_text(names: Sequence[str]) -> str:
    """The valid names for a message: all of a short table, else the first two and the last."""
    if len(names) <= 12:
        return ", ".join(names)
    return f"{names[0]}, {names[1]}, ..., {names[-1]}"


#: The flat of each note letter as the sharp the note tables name it by (Cb and Fb are B and E).
_FLATS = {"DB": "C#", "EB": "D#", "GB": "F#", "AB": "G#", "BB": "A#", "FB": "E"}


def _sharp_of(text: str) -> str:
    """``text`` with a flat note name spelled as the tables spell it: ``Db8`` -> ``C#8``, ``Cb7`` -> ``B6``;
    anything else as it is."""
    import re

    match = re.fullmatch(r"([A-Ga-g])[b\u266d](-?\d+)", text)
    if match is None:
        return text
    letter, octave = match.group(1).upper(), int(match.group(2))
    if letter == "C":
        return f"B{octave - 1}"
    return f"{_FLATS[letter + 'B']}{octave}"


class _NoteParser:
    """Parses note names or indices against one note table (the name lookup is built once)."""

    def __init__(self, notes: pd.DataFrame, source: str | os.PathLike[str] | None) -> None:
        self.names = [str(name) for name in notes["name"]]
        self.by_name = {name.upper(): int(i) for i, name in zip(notes["note"], self.names, strict=True)}
        self.source = source

    def __call__(self, value: object) -> int:
        text = str(value).strip()
        index = self.by_name.get(text.upper())
        if index is None:
            index = self.by_name.get(_sharp_of(text).upper())  # a flat: Db8 is C#8
        if index is not None:
            return index
        n = len(self.names)
        try:
            number = float(text)
        except ValueError:
            number = math.nan
        # Whole floats are accepted: a plays.csv column with a gap is read as floats ("3.0").
        if not (number.is_integer() and 0 <= number < n):
            import difflib

            close = difflib.get_close_matches(text.upper(), list(self.by_name), n=1, cutoff=0.6)
            hint = f"did you mean {self.names[self.by_name[close[0]]]}? " if close else ""
            raise InputError(self.source, f"unknown note {text!r} ({hint}expected a name: {_names_text(self.names)}, "
                                          f"case-insensitive, flats as Db8; or a whole index 0-{n - 1})")
        return int(number)


def parse_note(value: object, notes: pd.DataFrame, source: str | os.PathLike[str] | None = None) -> int:
    """The 0-based index of one note given by name (``"D8"``, ``"c#7"``: case-insensitive) or index (``3``, ``"3"``).

    Wherever a note is given (an option, a file), this is the one parser: the names are those of the note table,
    as ``chladni info`` lists them.

    Parameters
    ----------
    value : str or int
        A name from ``notes["name"]`` or a 0-based index.
    notes : DataFrame
        A note table (:data:`NOTE_COLUMNS`).
    source : path-like, optional
        Where the value came from (a file), named in the error; None for an option.

    Raises
    ------
    InputError
        For a value that is neither a known name nor an index in range; the one-line message gives the valid
        names and the index range.
    """
    return _NoteParser(notes, source)(value)


def resolve_notes(values: Sequence[object] | pd.Series, notes: pd.DataFrame,
                  source: str | os.PathLike[str] | None = None) -> np.ndarray:
    """Map note indices or names (``3``, ``"3"``, ``"A7"``) to 0-based note indices (:func:`parse_note` each).

    Parameters
    ----------
    values : sequence
        Indices (ints or digit strings) or names from ``notes["name"]`` (case-insensitive).
    notes : DataFrame
        A note table (:data:`NOTE_COLUMNS`).
    source : path-like, optional
        File the values came from, named in the error.

    Raises
    ------
    InputError
        For a value that is neither a known name nor an index in range.
    """
    parse = _NoteParser(notes, source)
    return np.array([parse(value) for value in values], dtype=np.int64)


def as_note_indices(notes: object, n_notes: int) -> np.ndarray:
    """Check that ``notes`` are whole note indices in ``0 .. n_notes - 1``; returns them as an int array.

    Float arrays holding whole numbers are accepted (a policy network's argmax often comes as float).

    Raises
    ------
    ValueError
        For non-integer values or indices out of range.
    """
    k = np.asarray(notes)
    if k.dtype.kind not in "iu":
        if k.dtype.kind == "f" and np.all(np.isfinite(k)) and np.all(k == np.round(k)):
            k = k.astype(np.int64)
        else:
            raise ValueError("notes must be integer note indices")
    if k.size and (k.min() < 0 or k.max() >= n_notes):
        raise ValueError(f"note index out of range 0-{n_notes - 1}")
    return k


#: Two note tables play the same note when their frequencies agree to this relative tolerance (about 1.7 cents:
#: tables rounded to 0.01 Hz agree, neighbouring semitones, 6 % apart, never do).
SAME_FREQUENCY_RTOL = 1e-3


def played_notes(notes: pd.DataFrame) -> list[dict[str, object]]:
    """What a note table says about the notes played: ``name``, ``frequency_hz`` and ``duration_ms`` of each, in
    order (JSON-ready; NaN as None)."""
    def number(value: object) -> float | None:
        value = float(value)  # type: ignore[arg-type]
        return value if math.isfinite(value) else None

    return [{"name": str(row["name"]), "frequency_hz": number(row["frequency_hz"]),
             "duration_ms": number(row["duration_ms"])} for _, row in notes.iterrows()]


def check_same_notes(ours: pd.DataFrame | Sequence[dict], theirs: pd.DataFrame | Sequence[dict], *,
                     source: str | os.PathLike[str] | None, what: str, other: str) -> None:
    """Refuse two note tables that do not play the same notes, note by note: their number, and each note's
    frequency (within :data:`SAME_FREQUENCY_RTOL`) and duration (when both know them).

    ``what`` names ``ours`` in the message (e.g. "the policy plays"), ``other`` names ``theirs`` ("the rig's").

    Raises
    ------
    InputError
        Naming ``source`` and the first note that differs.
    """
    a, b = (t if isinstance(t, pd.DataFrame) else pd.DataFrame(list(t)) for t in (ours, theirs))
    if len(a) != len(b):
        raise InputError(source, f"{what} {len(a)} notes but {other} {len(b)}")

    def column(table: pd.DataFrame, name: str) -> np.ndarray:
        return pd.to_numeric(table[name], errors="coerce").to_numpy(float)  # None and NaN: not known

    for key, unit, rtol in (("frequency_hz", "Hz", SAME_FREQUENCY_RTOL), ("duration_ms", "ms", 1e-6)):
        va, vb = column(a, key), column(b, key)
        known = np.isfinite(va) & np.isfinite(vb)
        differ = np.flatnonzero(known & ~np.isclose(va, vb, rtol=rtol, atol=0.0))
        if differ.size:
            i = int(differ[0])
            raise InputError(source, f"{what} note {i} ({a['name'].iloc[i]}) at {va[i]:g} {unit} but {other} note "
                                     f"{i} ({b['name'].iloc[i]}) at {vb[i]:g} {unit}: notes are matched by "
                                     f"{'frequency' if key == 'frequency_hz' else 'duration'}")
