"""The figure of a posted program: the tool path coloured by the correction and by the deviation
the controller's interpolation would have made before subdivision."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hkmu.io.plots import save_figure, subplots


def _path_panel(ax, fig, xy: np.ndarray, value: np.ndarray, label: str, title: str, log: bool) -> None:
    from matplotlib.collections import LineCollection
    from matplotlib.colors import LogNorm, Normalize

    seg = np.stack([xy[:-1], xy[1:]], axis=1)
    v = value[1:]
    finite = np.isfinite(v)
    positive = v[finite & (v > 0)]
    norm: Normalize
    if log and positive.size:
        lo = max(float(positive.min()), float(positive.max()) * 1e-4)
        norm = LogNorm(vmin=lo, vmax=max(float(positive.max()), lo * 10))
        v = np.where(finite, np.maximum(v, lo), np.nan)
    else:
        top = float(np.nanmax(v)) if finite.any() else 1.0
        norm = Normalize(vmin=0.0, vmax=top if top > 0 else 1.0)
    lc = LineCollection(seg[finite], array=v[finite], cmap="viridis", norm=norm, linewidths=1.2)
    ax.add_collection(lc)
    ax.plot(*xy[~np.isfinite(value)].T, ".", color="0.6", markersize=2, label="rapid / start")
    ax.autoscale_view()
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (mm, worktable)")
    ax.set_ylabel("y (mm, worktable)")
    ax.set_title(title, fontsize=10)
    fig.colorbar(lc, ax=ax, label=label, shrink=0.85)


def post_figure(posted, path: str | Path) -> Path:
    """Two top views of the intended tool path (worktable frame, mm): coloured by the largest
    actuator correction (um) and by the tool-point deviation of the CL block before subdivision
    (um, log scale); rapid moves grey."""
    rows, wp = posted.rows, posted.waypoints
    w = rows["waypoint"]
    xy = wp.point[w, :2] * 1e3
    feed = ~rows["rapid"]
    correction = np.where(feed, rows["correction_m"] * 1e6, np.nan)
    before = np.where(feed, rows["deviation_before_m"] * 1e6, np.nan)
    fig, axes = subplots(1, 2, figsize=(12.0, 5.2), left=0.8, right=0.3, wgap=1.3, top=0.7)
    s = posted.summary()
    _path_panel(axes[0], fig, xy, correction, "largest actuator correction (um)", "correction of each point", False)
    _path_panel(axes[1], fig, xy, before, "deviation before subdivision (um)",
                f"interpolation deviation before subdivision (tolerance {s['path_tol_um']:g} um)", True)
    fig.suptitle(f"{posted.program.source}: {s['blocks_written']} blocks, {s['points_inserted']} points inserted, "
                 f"largest deviation after {s['deviation_after']['max_um'] or 0:.3g} um", fontsize=11)
    return save_figure(fig, path)
