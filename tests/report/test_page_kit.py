"""The page kit (chladni_models/report/kit.py): the skeleton carries the viewport and the one stylesheet, the
stylesheet fits a 420 px screen, an embedded image decodes to the file's bytes, the formatters write the strings the
pages print, the provenance block names versions, sources with sha256 and parameters; and each of the three page
writers (report, assembly, sweep) writes its page with the kit."""

from __future__ import annotations

import base64
import html
import math
import re
from pathlib import Path

import numpy as np
import pytest

import chladni_models.report.kit as kit
from chladni_models._version import code_line
from pipelines.cli import main

IMG = re.compile(r'<img alt="([^"]*)" src="data:([^;"]+);base64,([^"]+)">')


def _png(path: Path, size: tuple[int, int] = (3, 2)) -> Path:
    from PIL import Image

    Image.new("RGB", size, (200, 30, 30)).save(path)
    return path


def _assert_kit_page(page: str) -> None:
    """What every page written with the kit has: doctype, charset, viewport, the stylesheet, one heading."""
    assert page.startswith("<!DOCTYPE html>")
    head = page[:page.index("</head>")]
    assert '<meta charset="utf-8">' in head and kit.VIEWPORT in head
    assert '<meta name="viewport" content="width=device-width, initial-scale=1">' in head
    assert kit.STYLE_MARKER in head and f"<style>{kit.STYLE}</style>" in head
    assert page.count("<h1>") == 1 and page.rstrip().endswith("</html>")


# ---------------------------------------------------------------------------------------------- skeleton, style
def test_the_skeleton_escapes_the_title_and_holds_viewport_and_style():
    page = kit.page('Run "a" <b> & c', "<p>body</p>")
    _assert_kit_page(page)
    assert "<title>Run &quot;a&quot; &lt;b&gt; &amp; c</title>" in page
    assert "<h1>Run &quot;a&quot; &lt;b&gt; &amp; c</h1>\n<p>body</p>" in page
    other = kit.page("chladni sweep: s", "", heading="Sweep s")
    assert "<title>chladni sweep: s</title>" in other and "<h1>Sweep s</h1>" in other


def test_the_stylesheet_fits_a_narrow_screen():
    css = kit.STYLE
    assert re.search(r"img\s*\{[^}]*max-width:\s*100%", css)
    assert re.search(r"\.table-scroll\s*\{[^}]*overflow-x:\s*auto", css)
    # No width (nor minimum width) fixed beyond a 420 px viewport; the body's 1150 px is a maximum.
    for prop, value in re.findall(r"(?<![\w-])((?:min-)?width)\s*:\s*(\d+)px", css):
        assert int(value) <= 420, (prop, value)
    assert re.search(r"body\s*\{[^}]*max-width:\s*1150px", css)
    assert "@media (max-width: 600px)" in css


def test_a_table_sits_in_its_scrolling_box_and_its_header_is_escaped():
    table = kit.table_html([["<b>x</b>", 1], ["y", 2.5]], ["name", "a < b"])
    assert table.startswith('<div class="table-scroll"><table>') and table.endswith("</table></div>")
    assert "<th>a &lt; b</th>" in table and "<td><b>x</b></td><td>1</td>" in table
    rows = kit.table_html([("k", "v")], row_headers=True)
    assert "<tr><th>k</th><td>v</td></tr>" in rows


# ---------------------------------------------------------------------------------------------- images
def test_an_embedded_file_is_a_data_uri_of_its_bytes(tmp_path):
    path = _png(tmp_path / "figure.png")
    tag = kit.embed_image(path, 'delta "Q" <1>')
    alt, mime, data = IMG.fullmatch(tag).groups()
    assert mime == "image/png" and base64.b64decode(data, validate=True) == path.read_bytes()
    assert html.unescape(alt) == 'delta "Q" <1>' and "<1>" not in alt


def test_bytes_are_recognised_by_their_first_bytes_and_other_types_refused(tmp_path):
    gif = tmp_path / "anim.gif"
    from PIL import Image

    Image.new("P", (4, 4)).save(gif)
    for source, expected in ((gif, "image/gif"), (gif.read_bytes(), "image/gif"),
                             (_png(tmp_path / "a.png").read_bytes(), "image/png")):
        _, mime, data = IMG.fullmatch(kit.embed_image(source, "x")).groups()
        raw = source if isinstance(source, bytes) else source.read_bytes()
        assert mime == expected and base64.b64decode(data) == raw
    video = tmp_path / "animation.mp4"
    video.write_bytes(b"\x00\x00\x00\x18ftypmp42")
    with pytest.raises(ValueError, match="animation.mp4: not an image type"):
        kit.embed_image(video, "x")
    with pytest.raises(ValueError, match="not an image type"):
        kit.embed_image(b"plain text", "x")
    assert 'src="data:text/plain;base64,' in kit.embed_image(b"plain text", "x", mime="text/plain")


def test_a_figure_holds_its_content_caption_and_id():
    assert kit.figure("<img>", "<b>Figure 2.</b> c", "fig2") == (
        '<figure id="fig2"><img><figcaption><b>Figure 2.</b> c</figcaption></figure>')
    assert kit.figure("x", "y") == "<figure>x<figcaption>y</figcaption></figure>"


# ---------------------------------------------------------------------------------------------- numbers
@pytest.mark.parametrize("written, expected", [
    (kit.percent(0.42), "42 %"), (kit.percent(1), "100 %"), (kit.percent(0.1234, 1), "12.3 %"),
    (kit.percent(0.4, space=False), "40%"), (kit.percent(None), "-"), (kit.percent(math.nan), "-"),
    (kit.percent(math.inf), "-"), (kit.percent(np.float64(0.07)), "7 %"),
    (kit.percent_range(0.31, 0.58), "31\u201358 %"), (kit.percent_range(0.0, None), "-"),
    (kit.plays(93.0), "93"), (kit.plays(90.5), "90.5"), (kit.plays(np.int64(12)), "12"), (kit.plays(math.nan), "-"),
    # Quartiles in whole plays, as `chladni evaluate` prints them.
    (kit.plays_range(80.3, 104.5), "80\u2013104"), (kit.plays_range(80, math.nan), "-"),
    (kit.mm(1.5), "1.5 mm"), (kit.mm(50.0), "50 mm"), (kit.mm(0.012345, 4), "0.0123 mm"), (kit.mm(None), "-"),
    (kit.fixed(1.25, 1), "1.2"), (kit.fixed(7), "7"), (kit.fixed(0.5, 1, "\u00b0"), "0.5\u00b0"),
    (kit.fixed(math.inf, 2), "-"), (kit.ratio(1.234), "1.23x"), (kit.ratio(None), "-"),
    (kit.sig(123456), "1.23e+05"), (kit.sig(1e18), "1e+18"), (kit.sig(0.0291), "0.0291"),
    (kit.sig(math.inf), "inf"), (kit.sig(None), "-"),
])
def test_the_formatters_write_what_the_pages_print(written, expected):
    assert written == expected


def test_the_formatters_agree_with_the_format_strings_the_pages_used():
    rng = np.random.default_rng(0)
    for value in [*rng.random(300), *(rng.integers(0, 600, 100) / 2)]:
        assert kit.percent(value) == f"{100 * value:.0f} %" and kit.percent(value, space=False) == f"{value:.0%}"
        assert kit.fixed(value, 2) == f"{value:.2f}" and kit.mm(value) == f"{value:g} mm"
        assert kit.plays(value) == (f"{value:.0f}" if float(value).is_integer() else f"{value:.1f}")


# ---------------------------------------------------------------------------------------------- provenance
def test_the_provenance_block_names_version_sources_with_sha256_and_parameters():
    record = {"producer": "chladni fit", "package_version": "0.1.0", "created_utc": "2025-01-31T12:00:00+00:00",
              "parameters": {"span": math.nan, "grid": 21, "name": "<a>"},
              "sources": [{"path": "samples.parquet", "sha256": "ab" * 32}],
              "upstream": [{"producer": "chladni samples", "sources": [{"path": "t.parquet", "sha256": "cd" * 32}]}]}
    item = kit.record_html(record)
    assert item.startswith("<li><b>chladni fit</b>, chladni-models 0.1.0, 2025-01-31T12:00:00+00:00")
    assert f"source <code>samples.parquet</code>, sha256 <code>{'ab' * 32}</code>" in item
    assert "span: null" in item and "grid: 21" in item and "&lt;a&gt;" in item and "<a>" not in item
    assert "<li><b>chladni samples</b>" in item and f"<code>{'cd' * 32}</code>" in item
    assert kit.record_html({}) == "<li>no provenance record</li>"
    assert kit.source_html("m.parquet") == "<code>m.parquet</code>"
    assert kit.package_line("T") == f"chladni-models {code_line()}, T"
    # A record made from a checkout names its commit, and says when the checkout had changes.
    made = kit.record_html({**record, "package_commit": "1234567890abcdef", "package_dirty": True})
    assert made.startswith("<li><b>chladni fit</b>, chladni-models 0.1.0 (commit 1234567890ab, with uncommitted "
                           "changes), 2025-01-31")
    assert re.fullmatch(rf"chladni-models {re.escape(code_line())}, \d{{4}}-\d\d-\d\dT\d\d:\d\d:\d\d\+00:00",
                        kit.package_line())
    section = kit.provenance_section(["a", "b"])
    assert section == '<h2>Provenance</h2><ul class="prov"><li>a</li><li>b</li></ul>'


# ---------------------------------------------------------------------------------------------- the three pages
def _embedded_match_their_files(page: str, folder: Path) -> int:
    """Every image of a page links or names a file of its folder whose bytes it embeds; returns how many."""
    found = re.findall(r'<a href="([^"]+)">' + IMG.pattern, page)
    for name, _, _, data in found:
        assert base64.b64decode(data) == (folder / name).read_bytes(), name
    return len(found)


@pytest.fixture(scope="module")
def plate(tmp_path_factory) -> Path:
    from chladni_models.plates.reference import reference_plate

    path = tmp_path_factory.mktemp("kit") / "plate.parquet"
    reference_plate(2, grid=21, n_notes=10).write(path)
    return path


def test_the_report_is_written_with_the_kit(plate, tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["train", "--model", str(plate), "--start", "10,10", "--target", "15,15", "--episodes", "2",
                 "--max-plays", "20", "--eval-every", "1", "--eval-rollouts", "2", "--eval-max-plays", "20",
                 "--out", str(run)]) == 0
    out = tmp_path / "report"
    assert main(["report", str(run), "--model", str(plate), "--rollouts", "2", "--max-plays", "30",
                 "--dp-grid", "21", "--out", str(out)]) == 0
    capsys.readouterr()
    page = (out / "index.html").read_text()
    _assert_kit_page(page)
    # Every figure embedded from its PNG, every table in its scrolling box, the provenance block of the kit.
    assert _embedded_match_their_files(page, out) == len(list(out.glob("*.png"))) == 7
    assert page.count("<table>") == page.count('<div class="table-scroll"><table>') >= 1
    assert '<h2>Provenance</h2><ul class="prov"><li><b>This report</b>: chladni-models ' in page


def test_the_assembly_page_is_written_with_the_kit(plate, tmp_path, capsys):
    out = tmp_path / "asm"
    assert main(["assemble", "--model", str(plate), "--shape", "letter_l", "--particles", "6", "--plays", "4",
                 "--frames", "3", "--out", str(out)]) == 0
    capsys.readouterr()
    page = (out / "index.html").read_text()
    _assert_kit_page(page)
    images = {name: base64.b64decode(data) for name, _, data in IMG.findall(page)}
    assert images == {name: (out / f"{name}.{ext}").read_bytes()
                      for name, ext in (("configurations", "png"), ("cost", "png"), ("animation", "gif"))}
    assert '<div class="table-scroll"><table><tr><th>controller</th>' in page
    assert f"plate model: <code>{plate}</code>, sha256 <code>" in page and "<h2>Provenance</h2>" in page


def test_the_sweep_page_is_written_with_the_kit(tmp_path):
    from chladni_models.sweep.page import write_page
    from chladni_models.sweep.spec import read_sweep

    path = tmp_path / "sweep.toml"
    path.write_text('name = "kit"\nalgorithms = ["nfq"]\nepisodes = [2]\nseeds = [0, 1]\n'
                    "[plates]\nref = { reference = 0 }\n"
                    "[tasks.one]\nstart = [[10, 10]]\ntarget = [[20, 10]]\n")
    sweep = read_sweep(path)
    common = {"plate": "ref", "task": "one", "algo": "nfq", "setting": "default", "episodes": 2, "rollouts": 4,
              "greedy_success_rate": 1.0, "greedy_median_plays": 12.0, "dp_success_rate": None,
              "dp_median_plays": None, "median_plays_over_dp": None, "train_s": 1.25, "evaluate_s": 0.5,
              "worker": "w<1>", "attempts": 1, "curve_episodes": [1, 2]}
    rows = [{**common, "cell": "ref_one_nfq_default_e2_s0", "seed": 0, "status": "ok", "successes": 2,
             "success_rate": 0.5, "success_low": 0.15, "success_high": 0.85, "median_plays": 20.5,
             "curve_success": [0.0, 0.5]},
            {**common, "cell": "ref_one_nfq_default_e2_s1", "seed": 1, "status": "ok", "successes": 4,
             "success_rate": 1.0, "success_low": 0.51, "success_high": 1.0, "median_plays": 18.0,
             "curve_success": [0.5, 1.0]},
            {"cell": "ref_one_nfq_default_e2_s2", "status": "failed", "error": "boom <here>"}]
    page = write_page(tmp_path / "index.html", sweep, rows).read_text()
    _assert_kit_page(page)
    assert "<title>chladni sweep: kit</title>" in page and "<h1>Sweep kit</h1>" in page
    (curves,) = IMG.findall(page)
    assert curves[0] == "learning curves" and base64.b64decode(curves[2])[:8] == b"\x89PNG\r\n\x1a\n"
    assert page.count("<table>") == page.count('<div class="table-scroll"><table>') == 3
    # The numbers as the sweep page writes them: pooled success 6/8, each seed's, plays to 0 decimals, seconds to 1.
    assert "75 % (" in page and "s0: 50 %, 20; s1: 100 %, 18" in page and "<td>1.2</td>" in page
    assert "boom &lt;here&gt;" in page and "w&lt;1&gt;" in page
