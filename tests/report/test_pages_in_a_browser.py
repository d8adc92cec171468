"""The three HTML pages (a run's report, an assembly run, a sweep) in a real browser, headless Chromium, at a phone's
420 px and a desktop's 1400 px: nothing wider than the window (wide tables scroll inside their own box), every
figure embedded and shown. Skipped where Chromium is not installed (``.ci/run`` installs Debian's)."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from pipelines.cli import main

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="Chromium is not installed (.ci/run installs Debian's)")

SWEEP = """
name = "page"
algorithms = ["nfq"]
episodes = [2]
seeds = [0]

[plates]
ref = {{ model = "{plate}" }}

[tasks.one]
start = [[10, 10]]
target = [[20, 10]]

[training]
max_plays = 20
eval_every = 1
eval_rollouts = 2
eval_max_plays = 20

[evaluation]
rollouts = 3
max_plays = 40
baselines = ["random", "greedy"]
"""

#: Read in the page's frame once it has loaded: its width against the frame's, and its images.
PROBE = """<html><body><iframe id="f" src="{page}" width="{width}" height="900"></iframe><script>
document.getElementById('f').onload = function () {{
  var d = this.contentDocument, images = Array.from(d.images);
  document.body.setAttribute('data-probe', JSON.stringify({{
    scroll_width: d.documentElement.scrollWidth, client_width: d.documentElement.clientWidth,
    images: images.length, shown: images.filter(function (i) {{ return i.complete && i.naturalWidth > 0 &&
      i.getBoundingClientRect().width <= d.documentElement.clientWidth + 1; }}).length,
    viewport: !!d.querySelector('meta[name=viewport]')}}));
}};
</script></body></html>"""


@pytest.fixture(scope="module")
def pages(tmp_path_factory):
    """The report of a small run, the page of a small assembly run and of a one-cell sweep."""
    from chladni_models.plates.reference import reference_plate

    home = tmp_path_factory.mktemp("pages")
    plate = home / "plate.parquet"
    reference_plate(0, grid=26, n_notes=12).write(plate)
    assert main(["train", "--model", str(plate), "--start", "10,10", "--target", "15,15", "--episodes", "3",
                 "--max-plays", "20", "--eval-every", "1", "--eval-rollouts", "2", "--out", str(home / "run"),
                 "-q"]) == 0
    assert main(["report", str(home / "run"), "--rollouts", "3", "--max-plays", "40", "--dp-grid", "31",
                 "--out", str(home / "report"), "-q"]) == 0
    assert main(["assemble", "--model", str(plate), "--shape", "letter_l", "--particles", "6", "--plays", "4",
                 "--frames", "3", "--out", str(home / "assembly"), "-q"]) == 0
    (home / "sweep.toml").write_text(SWEEP.format(plate=plate))
    assert main(["sweep", str(home / "sweep.toml"), "--out", str(home / "sweep"), "--workers", "1", "-q"]) == 0
    return {"report": home / "report" / "index.html", "assembly": home / "assembly" / "index.html",
            "sweep": home / "sweep" / "index.html"}


def _probe(page: Path, width: int, folder: Path) -> dict:
    wrapper = page.parent / f"probe-{width}.html"
    wrapper.write_text(PROBE.format(page=page.name, width=width))
    done = subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                           "--no-first-run", "--disable-background-networking", "--disable-component-update",
                           "--disable-sync", "--allow-file-access-from-files", f"--user-data-dir={folder}",
                           "--window-size=1500,1000", "--virtual-time-budget=5000", "--dump-dom",
                           wrapper.as_uri()], capture_output=True, text=True, timeout=120)
    wrapper.unlink()
    found = re.search(r'data-probe="([^"]*)"', done.stdout)
    assert found, done.stderr[-2000:]
    return json.loads(found.group(1).replace("&quot;", '"'))


@pytest.mark.parametrize("width", [420, 1400])
@pytest.mark.parametrize("name", ["report", "assembly", "sweep"])
def test_a_page_fits_the_window_and_shows_every_figure(pages, tmp_path, name, width):
    seen = _probe(pages[name], width, tmp_path / "profile")
    assert seen["viewport"], seen
    assert seen["scroll_width"] <= seen["client_width"] + 1, seen  # nothing wider than the window
    assert seen["images"] > 0 and seen["shown"] == seen["images"], seen
