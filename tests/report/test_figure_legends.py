"""The report's learning-curve figures keep their legends clear of the curves: below the axes, not inside them
(inside, a legend covered the random controller's line at 0 %)."""

from __future__ import annotations

import numpy as np
import pandas as pd

from chladni_models.report import figures


def test_learning_curve_legends_sit_outside_the_axes(tmp_path, monkeypatch):
    made = []
    monkeypatch.setattr(figures, "_save", lambda fig, path: made.append(fig) or path)
    episodes = np.arange(1, 41)
    log = pd.DataFrame({"episode": episodes, "eval_return_60": np.linspace(-2, 18, 40),
                        "eval_success_rate": np.clip(np.linspace(0, 1.2, 40), 0, 1),
                        "eval_median_plays": np.linspace(150, 90, 40), "delta_q": np.full(40, 1e-3)})
    summary = {"success_rate": 0.0, "return_60": 2.0, "median_plays": float("nan")}
    ev = {"baselines": {"random": summary, "greedy": {**summary, "success_rate": 1.0, "median_plays": 88.0},
                        "dp": {**summary, "success_rate": 1.0, "median_plays": 48.0}}}
    figures.fig_return(log, ev, 10, tmp_path / "return.png")
    figures.fig_success(log, ev, 10, tmp_path / "learning.png")
    axes = [ax for fig in made for ax in fig.axes if ax.get_legend() is not None]
    assert len(axes) == 3
    for ax in axes:
        fig = ax.figure
        fig.canvas.draw()
        legend, frame = ax.get_legend().get_window_extent(), ax.get_window_extent()
        assert legend.y1 <= frame.y0 and not legend.overlaps(frame), (legend, frame)
