"""The figure of a design sweep: accuracy against tolerance cost (or reachable share), the Pareto front."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from hkmu.io.plots import save_figure, subplots


def _values(rows: list[dict], key: str) -> np.ndarray:
    return np.array([math.nan if r.get(key) is None else float(r[key]) for r in rows], float)


def plot_pareto(rows: list[dict], front: list[int], best: int | None, with_cost: bool, path: str | Path) -> Path:
    """Every candidate's mean sigma_T (um) against its tolerance cost (with a spec) or its reachable
    share, coloured by the reachable share of the required workspace; the front ringed, the best starred."""
    x_key = "cost" if with_cost else "reachable_pct"
    x, y, c = _values(rows, x_key), _values(rows, "sigma_T_mean_um"), _values(rows, "reachable_pct")
    fig, ax = subplots(1, 1, figsize=(7.5, 5.2), left=0.9, right=0.3, top=0.5)
    ok = np.isfinite(x) & np.isfinite(y)
    sc = ax.scatter(x[ok], y[ok], c=c[ok], cmap="viridis", s=14, label="candidates")
    fig.colorbar(sc, ax=ax, label="reachable share of the required workspace (%)")
    if front:
        f = np.array(front)
        ax.scatter(x[f], y[f], facecolors="none", edgecolors="crimson", s=60, linewidths=1.2, label="Pareto front")
    if best is not None and ok[best]:
        ax.scatter([x[best]], [y[best]], marker="*", color="black", s=160, label="best")
    ax.set_xlabel("least tolerance cost meeting the spec" if with_cost else "reachable share (%)")
    ax.set_ylabel("mean sigma_T over the required workspace (um)")
    ax.set_title(f"{len(rows)} candidates, {len(front)} on the Pareto front", fontsize=10)
    ax.legend(loc="best", fontsize=8, framealpha=0.8)
    return save_figure(fig, path)
