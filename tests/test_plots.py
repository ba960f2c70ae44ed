"""The fixed figure layout: margins where they are asked for, and margins wide enough for the labels."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
import pytest
from matplotlib.font_manager import FontProperties

from hkmu.geometry.machine_file import load_machine
from hkmu.io.plots import subplots, text_width
from hkmu.model.errors import ErrorModel


def test_the_grid_has_the_margins_and_gaps_asked_for():
    W, H = 10.0, 6.0
    fig, axes = subplots(2, 3, figsize=(W, H), left=1.0, right=0.5, bottom=0.7, top=0.9, wgap=0.8, hgap=0.6)
    try:
        box = np.array([[ax.get_position().bounds for ax in row] for row in axes])  # (2, 3, [x, y, w, h])
        x0, y0, w, h = (box[..., k] for k in range(4))
        assert np.allclose(x0[:, 0] * W, 1.0) and np.allclose((x0[:, -1] + w[:, -1]) * W, W - 0.5)
        assert np.allclose(y0[-1] * H, 0.7) and np.allclose((y0[0] + h[0]) * H, H - 0.9)
        assert np.allclose((x0[:, 1:] - (x0[:, :-1] + w[:, :-1])) * W, 0.8)  # between columns
        assert np.allclose((y0[0] - (y0[1] + h[1])) * H, 0.6)  # between rows
    finally:
        plt.close(fig)


@pytest.mark.parametrize("fontsize", [6, 8, 10])
def test_the_label_margin_holds_the_drawn_labels(fontsize):
    """Margins for error names (bar charts, rotated ticks) come from ``text_width``: it must not be
    narrower than what the renderer draws, for every name of the shipped machine."""
    names = ErrorModel(load_machine()).names + ["drawn paper, calibrated lstsq", "no prior (base parameters)"]
    fig = plt.figure()
    try:
        renderer = fig.canvas.get_renderer()
        prop = FontProperties(size=fontsize)
        drawn = max(renderer.get_text_width_height_descent(n, prop, ismath=False)[0] for n in names) / fig.dpi
        assert drawn <= text_width(names, fontsize) <= 1.5 * drawn
    finally:
        plt.close(fig)


def test_the_calibration_figures_of_a_machine_without_errors(tmp_path):
    """Every error zero (a machine whose tolerances are all 0): the log-scale figures fall back to
    what they can show, without a warning (warnings fail the tests)."""
    from types import SimpleNamespace

    from hkmu.io.plots import plot_calibration_errors, plot_calibration_study

    zeros = np.zeros((3, 40))
    result = SimpleNamespace(before_m=zeros, after_m=zeros, axis_before_rad=zeros, axis_after_rad=zeros,
                             case=SimpleNamespace(n_commands=40, noise_um=5.0))
    row = {"n_commands": 40, "noise_um": 5.0, "tool_before_um": {"median": 0.0},
           "tool_after_um": {"median": 0.0, "rms": 0.0}, "predicted_floor_um": 0.0}
    table = [{**row, "case": "main"}, {**row, "case": "planned N=20", "n_commands": 20},
             {**row, "case": "random N=20", "n_commands": 20}, {**row, "case": "noise 1 um", "noise_um": 1.0},
             {**row, "case": "pose targets"}]
    for path in (plot_calibration_errors(result, tmp_path / "errors.png"),
                 plot_calibration_study(table, tmp_path / "study.png")):
        assert path.stat().st_size > 10_000
