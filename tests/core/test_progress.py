"""Progress on a terminal and in a log: tqdm's bar on a TTY, whole lines every LOG_INTERVAL_S seconds elsewhere."""

from __future__ import annotations

import io
import time

from chladni_models.core import progress


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def _work(stream, monkeypatch, interval_s: float, disable=None) -> str:
    monkeypatch.setattr(progress, "LOG_INTERVAL_S", interval_s)
    with progress.progress_bar(total=20, desc="work", unit="step", file=stream, disable=disable) as bar:
        for _ in range(20):
            time.sleep(0.02)
            bar.update(1)
    return stream.getvalue()


def test_in_a_log_long_work_writes_whole_lines_at_intervals(monkeypatch):
    text = _work(io.StringIO(), monkeypatch, 0.1)
    lines = text.splitlines()
    assert "\r" not in text and text.endswith("\n")
    # 0.4 s of work: none in the first interval, then about one a tenth of a second, and the last state.
    assert 2 <= len(lines) <= 6, lines
    assert all(line.startswith("work: ") for line in lines) and "20/20" in lines[-1]


def test_in_a_log_short_work_writes_nothing(monkeypatch):
    assert _work(io.StringIO(), monkeypatch, 30.0) == ""


def test_on_a_terminal_the_bar_redraws_in_place_and_quiet_shows_nothing(monkeypatch):
    assert "\r" in _work(_Terminal(), monkeypatch, 30.0)
    assert _work(io.StringIO(), monkeypatch, 0.01, disable=True) == ""
