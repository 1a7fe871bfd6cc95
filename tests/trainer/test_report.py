"""Evaluation artifacts: the start marker and titles of the trajectory and error plots."""

from __future__ import annotations

import matplotlib
import numpy as np
from figures import captured_figures

from trainer.metrics import SequenceResult
from trainer.report import plot_sequence

matplotlib.use("Agg")


def test_evaluation_plots_mark_the_start_and_name_sequence_and_model(tmp_path, monkeypatch):
    steps = 150
    gt = np.tile(np.eye(4), (steps + 1, 1, 1))
    gt[:, 2, 3] = np.arange(steps + 1)  # 1 m per pair along z: segments up to 150 m
    gt[:, 0, 3] = 5.0  # the start is not at the origin of the plot
    est = gt.copy()
    est[:, 0, 3] += 0.01 * np.arange(steps + 1)
    result = SequenceResult("09", np.arange(steps + 1, dtype=np.int64), {"gt": gt, "deepvio": est})
    saved = captured_figures(monkeypatch)
    top, errors = plot_sequence(tmp_path, result, "VIO-U")
    assert top.is_file() and errors.is_file()
    (ax,) = saved[0].axes
    assert ax.get_title() == "sequence 09, model VIO-U"
    start = next(line for line in ax.get_lines() if line.get_label() == "start")
    assert (start.get_xdata()[0], start.get_ydata()[0]) == (5.0, 0.0)
    assert saved[1]._suptitle.get_text().startswith("sequence 09, model VIO-U")
