"""The page kit: what every HTML page chladni-models writes is made of.

Three pages share it: the report of a training run (:mod:`chladni_models.report.page`), the page of an assembly
run (:mod:`chladni_models.assembly.report`) and the page of a sweep (:mod:`chladni_models.sweep.page`). Each is
one self-contained file, so the kit gives

- :data:`STYLE`, the one stylesheet (its first line holds :data:`STYLE_MARKER`), made for screens from a phone's
  (420 px) to a desktop's: images shrink to the column, tables scroll sideways inside their own box
  (:func:`table_html`) instead of widening the page, no width is fixed beyond the viewport's;
- :func:`page`, the skeleton: doctype, head with charset, :data:`VIEWPORT`, title and style, then the body;
- :func:`embed_image`, an image file or its bytes as an ``<img>`` with a base64 data URI and alt text, and
  :func:`figure` around it;
- the number formatters, each writing a missing value (None, NaN, infinite) as :data:`MISSING`:
  :func:`percent`, :func:`percent_range`, :func:`plays`, :func:`plays_range`, :func:`mm`, :func:`fixed`,
  :func:`ratio` and :func:`sig` (significant digits);
- the provenance block: :func:`package_line` (version and time), :func:`source_html` (a file with its sha256),
  :func:`parameters_html`, :func:`record_html` (a provenance record of :func:`chladni_models.core.fileio.provenance`,
  with its upstream records) and :func:`provenance_section`.

The kit imports nothing of the package but :mod:`chladni_models._version` and :mod:`chladni_models.core`, so that
every stage that writes a page can import it without an import cycle.
"""

from __future__ import annotations

import base64
import datetime as _dt
import html
import json
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from chladni_models._version import code_line
from chladni_models.core.fileio import json_safe

# The kit serves the package's own page writers; it is no public API, and chladni_models.report re-exports each of
# its modules' __all__, so the names stay out of it.
__all__: list[str] = []

# ---------------------------------------------------------------------------------------------- style, skeleton
#: A string in :data:`STYLE` (and so in every page written with it), by which tests find the kit's stylesheet.
STYLE_MARKER = "chladni-page-kit"

#: The viewport declaration: without it a phone lays the page out 980 px wide and shrinks it to illegibility.
VIEWPORT = '<meta name="viewport" content="width=device-width, initial-scale=1">'

#: The one stylesheet of every page. Widths are maxima, never fixed widths, so a narrow screen gets the whole page.
STYLE = f"""
/* {STYLE_MARKER}: the stylesheet of every page chladni-models writes (chladni_models/report/kit.py) */
*, *::before, *::after {{ box-sizing: border-box; }}
html {{ -webkit-text-size-adjust: 100%; text-size-adjust: 100%; }}
body {{
  font-family: system-ui, -apple-system, "Segoe UI", sans-serif;
  max-width: 1150px;
  margin: 0 auto;
  padding: 1em 1.5em;
  color: #1a1a1a;
  line-height: 1.45;
  overflow-wrap: break-word;
}}
h1 {{ font-size: 1.6em; margin-bottom: .2em; }}
h2 {{ border-bottom: 1px solid #ddd; padding-bottom: .15em; margin-top: 1.6em; }}
p.lead {{ font-size: 1.1em; }}
.sub {{ color: #555; margin-top: 0; }}

/* A table scrolls sideways inside its box: a wide table must not widen the page on a phone. */
.table-scroll {{ max-width: 100%; overflow-x: auto; margin: .6em 0; }}
table {{ border-collapse: collapse; }}
td, th {{ border: 1px solid #ccc; padding: 4px 8px; vertical-align: top; text-align: left; }}
th {{ background: #f3f3f3; font-weight: 600; }}
td small {{ color: #555; }}

/* Images shrink to the column (never beyond their own size); figures side by side wrap below each other. */
img {{ max-width: 100%; height: auto; }}
figure {{ margin: 1em 0; }}
figure img {{ display: block; }}
figcaption {{ color: #333; font-size: .93em; max-width: 60em; }}
.row {{ display: flex; flex-wrap: wrap; gap: 1.5em; }}
.row figure {{ flex: 1 1 min(480px, 100%); min-width: 0; margin: 0; }}

.warning {{ border-left: 5px solid #c62828; background: #fdecea; padding: .6em 1em; font-weight: 500; }}
.note {{ border-left: 5px solid #888; background: #f4f4f4; padding: .5em 1em; }}

/* Paths and sha256 digests are long words: they break anywhere rather than run off the screen. */
code {{ font-size: .9em; overflow-wrap: anywhere; }}
ul.prov li {{ margin: .3em 0; }}
details pre {{ white-space: pre-wrap; overflow-wrap: anywhere; font-size: .8em; background: #f8f8f8; padding: .5em; }}

/* A phone: less margin; table columns keep a readable width and the table scrolls, rather than being squeezed
   to a word per line. */
@media (max-width: 600px) {{
  body {{ padding: .5em .75em; }}
  h1 {{ font-size: 1.3em; }}
  ul {{ padding-left: 1.2em; }}
  td, th {{ min-width: 5.5em; }}
  td:first-child, th:first-child {{ min-width: 10em; }}
}}
"""


def page(title: str, body: str, *, heading: str | None = None) -> str:
    """A whole self-contained page: doctype, head (charset, viewport, title, :data:`STYLE`), heading and body.

    Parameters
    ----------
    title : str
        The page's title (plain text; escaped here), also its ``<h1>`` unless ``heading`` is given.
    body : str
        The HTML after the heading.
    heading : str, optional
        Plain text of the ``<h1>`` when it differs from the title.

    Returns
    -------
    str
        The page, ending with a newline.
    """
    h1 = html.escape(title if heading is None else heading)
    return (f'<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n{VIEWPORT}\n'
            f"<title>{html.escape(title)}</title>\n<style>{STYLE}</style>\n</head>\n<body>\n<h1>{h1}</h1>\n"
            f"{body}\n</body>\n</html>\n")


def table_html(rows: Iterable[Sequence[Any]], header: Sequence[str] | None = None, *,
               row_headers: bool = False) -> str:
    """A table in its sideways-scrolling box (``<div class="table-scroll">``).

    Parameters
    ----------
    rows : iterable of sequences
        The body's cells, as HTML (the caller escapes what it took from outside); non-strings are written with
        ``str``.
    header : sequence of str, optional
        The header row, plain text (escaped here).
    row_headers : bool
        Write each row's first cell as ``<th>`` (a table of name / value rows).

    Returns
    -------
    str
        The HTML.
    """
    head = "<tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in header) + "</tr>" if header else ""
    body = []
    for row in rows:
        cells = []
        for i, cell in enumerate(row):
            tag = "th" if row_headers and i == 0 else "td"
            cells.append(f"<{tag}>{cell}</{tag}>")
        body.append("<tr>" + "".join(cells) + "</tr>")
    return f'<div class="table-scroll"><table>{head}{"".join(body)}</table></div>'


# ---------------------------------------------------------------------------------------------- images
#: The image types a page embeds, by file suffix (lower case).
IMAGE_TYPES = {".png": "image/png", ".gif": "image/gif", ".jpg": "image/jpeg", ".jpeg": "image/jpeg",
               ".webp": "image/webp", ".svg": "image/svg+xml"}
#: Leading bytes of the types of :data:`IMAGE_TYPES` that bytes given without a type are recognised by.
_MAGIC = ((b"\x89PNG\r\n\x1a\n", "image/png"), (b"GIF87a", "image/gif"), (b"GIF89a", "image/gif"),
          (b"\xff\xd8\xff", "image/jpeg"))


def data_uri(data: bytes, mime: str) -> str:
    """``data:MIME;base64,...``: the bytes inside the page, so that it opens on its own (mailed, archived)."""
    return f"data:{mime};base64,{base64.b64encode(data).decode('ascii')}"


def embed_image(source: str | os.PathLike[str] | bytes, alt: str, *, mime: str | None = None) -> str:
    """An ``<img>`` whose ``src`` is the image itself, base64-encoded.

    Parameters
    ----------
    source : path-like or bytes
        An image file (its type from its suffix, :data:`IMAGE_TYPES`) or its bytes (PNG, GIF or JPEG recognised
        by their first bytes).
    alt : str
        The alternative text (plain text; escaped here).
    mime : str, optional
        The media type, when the suffix or the bytes do not tell it.

    Returns
    -------
    str
        ``<img alt="..." src="data:...">``.

    Raises
    ------
    ValueError
        The type is neither given nor known (a video, say: link it instead).
    """
    if isinstance(source, bytes | bytearray):
        data = bytes(source)
        kind = mime or next((m for magic, m in _MAGIC if data.startswith(magic)), None)
        what = "the bytes given"
    else:
        path = Path(source)
        kind = mime or IMAGE_TYPES.get(path.suffix.lower())
        data = path.read_bytes() if kind else b""
        what = str(path)
    if kind is None:
        raise ValueError(f"{what}: not an image type the pages embed ({', '.join(sorted(IMAGE_TYPES))})")
    return f'<img alt="{html.escape(alt)}" src="{data_uri(data, kind)}">'


def figure(content: str, caption: str, figure_id: str | None = None) -> str:
    """``<figure>`` of ``content`` (an image, or an image in a link) and its caption (both HTML)."""
    ident = f' id="{html.escape(figure_id)}"' if figure_id else ""
    return f"<figure{ident}>{content}<figcaption>{caption}</figcaption></figure>"


# ---------------------------------------------------------------------------------------------- numbers
#: How a page writes a number that is not there (None, NaN, infinite).
MISSING = "-"


def _missing(value: Any) -> bool:
    return value is None or not math.isfinite(value)


def percent(value: float | None, digits: int = 0, *, space: bool = True) -> str:
    """A fraction as a percentage: ``0.42`` -> ``"42 %"`` (``"42%"`` without ``space``, the assembly page's)."""
    return MISSING if _missing(value) else f"{100 * value:.{digits}f}{' ' if space else ''}%"


def percent_range(low: float | None, high: float | None) -> str:
    """An interval of fractions: ``"31\u201358 %"`` (en dash, one unit)."""
    return MISSING if _missing(low) or _missing(high) else f"{100 * low:.0f}\u2013{100 * high:.0f} %"


def plays(value: float | None) -> str:
    """Plays as a reader writes them: ``93`` (whole), ``90.5`` (a median of an even count)."""
    if _missing(value):
        return MISSING
    return f"{value:.0f}" if float(value).is_integer() else f"{value:.1f}"


def plays_range(low: float | None, high: float | None) -> str:
    """An interval of plays (quartiles) in whole plays, as the command line rounds them: ``"80\u2013104"``."""
    return MISSING if _missing(low) or _missing(high) else f"{float(low):.0f}\u2013{float(high):.0f}"


def fixed(value: float | None, digits: int = 0, unit: str = "") -> str:
    """``digits`` decimals and a unit written right after (``" kHz"``, ``"\u00b0"``): ``fixed(1.234, 1)`` ->
    ``"1.2"``."""
    return MISSING if _missing(value) else f"{value:.{digits}f}{unit}"


def mm(value: float | None, digits: int | None = None) -> str:
    """Millimetres: ``"1.5 mm"`` (shortest form, ``:g``) or with ``digits`` decimals (``"0.0123 mm"``)."""
    if _missing(value):
        return MISSING
    return f"{value:g} mm" if digits is None else f"{value:.{digits}f} mm"


def ratio(value: float | None, digits: int = 2) -> str:
    """A ratio of plays: ``"1.23x"``."""
    return fixed(value, digits, "x")


def sig(value: float | None, digits: int = 3) -> str:
    """``digits`` significant digits: ``sig(123456)`` -> ``"1.23e+05"``.

    A value that is infinite or not a number is written as Python writes it (``inf``, ``nan``), not as
    :data:`MISSING`: where this formatter is used (a learner's delta_Q) the non-finite value is the finding.
    """
    return MISSING if value is None else f"{value:.{digits}g}"


# ---------------------------------------------------------------------------------------------- provenance
def utc_now() -> str:
    """The time now, UTC, to the second (ISO 8601), as the provenance records write it."""
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


def package_line(created: str | None = None) -> str:
    """``chladni-models 0.1.0, 2025-01-31T12:00:00+00:00``: what wrote the page and when (default: now)."""
    return f"chladni-models {html.escape(code_line())}, {html.escape(created or utc_now())}"


def source_html(path: Any, sha256: str | None = None) -> str:
    """A file as the page names it: ``<code>path</code>, sha256 <code>digest</code>`` (without a digest, the
    path alone)."""
    where = f"<code>{html.escape(str(path))}</code>"
    return where + (f", sha256 <code>{html.escape(str(sha256))}</code>" if sha256 else "")


def parameters_html(params: Mapping[str, Any]) -> str:
    """Every parameter, one ``name: JSON value`` a line, folded (``<details>``) since they are many; empty
    without any."""
    lines = [f"{html.escape(str(k))}: {html.escape(json.dumps(json_safe(v)))}" for k, v in params.items()]
    return f"<details><summary>parameters</summary><pre>{chr(10).join(lines)}</pre></details>" if lines else ""


def record_html(record: Mapping[str, Any]) -> str:
    """A provenance record (:func:`chladni_models.core.fileio.provenance`) as a list item: producer, version and
    time, parameters, each source with its sha256 and, nested, the upstream records it was made from."""
    if not record:
        return "<li>no provenance record</li>"
    head = f"<b>{html.escape(str(record.get('producer', '?')))}</b>"
    if "package_version" in record or "created_utc" in record:
        commit = record.get("package_commit")
        code = f" (commit {str(commit)[:12]}{', with uncommitted changes' if record.get('package_dirty') else ''})"
        head += (f", chladni-models {html.escape(str(record.get('package_version', '?')))}"
                 f"{html.escape(code) if commit else ''}, {html.escape(str(record.get('created_utc', '?')))}")
    sources = "".join(f"<li>source {source_html(s.get('path'), str(s.get('sha256')))}</li>"
                      for s in record.get("sources", []))
    upstream = "".join(record_html(u) for u in record.get("upstream", []))
    inner = f"<ul>{sources}{upstream}</ul>" if sources or upstream else ""
    return f"<li>{head}{parameters_html(record.get('parameters', {}))}{inner}</li>"


def provenance_section(items: Iterable[str]) -> str:
    """The provenance section: its heading and one list item per entry of ``items`` (HTML)."""
    return '<h2>Provenance</h2><ul class="prov">' + "".join(f"<li>{item}</li>" for item in items) + "</ul>"
