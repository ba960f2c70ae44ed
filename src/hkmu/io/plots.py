"""Figures (PNG, matplotlib with the Agg backend): analogues of the paper's figures.

Each function takes computed results (arrays in, a file out) and returns the path it
wrote.  Files are written to a temporary name first and renamed, so an interrupted run
never leaves a half-written figure.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, cast

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from hkmu import paper  # noqa: E402
from hkmu.geometry.machine import Machine  # noqa: E402
from hkmu.geometry.workspace import (  # noqa: E402
    ORIENTATION_PLANES_M,
    PAPER_RANGES,
    WorkspaceScan,
    orientation_slice,
    serial_corners,
)

if TYPE_CHECKING:
    from mpl_toolkits.mplot3d.axes3d import Axes3D

PNG_COMPRESS_LEVEL = 1
"""zlib level of the PNG files (1 fastest .. 9 smallest)."""
CHAR_WIDTH_EM = 0.62
"""Width of a character of the labels' font in ems, on the wide side (DejaVu Sans averages ~0.55):
what a margin needs per character of the labels it holds."""


def subplots(nrows: int = 1, ncols: int = 1, *, figsize: tuple[float, float], left: float = 0.8,
             right: float = 0.25, bottom: float = 0.6, top: float = 0.45, wgap: float = 0.8, hgap: float = 0.8,
             **kwargs):
    """``plt.subplots`` with the grid placed by fixed margins and gaps, inches.

    The figures are laid out by these numbers, not by a layout engine: constrained layout (or a
    ``bbox_inches="tight"`` crop) measures every label of the figure before it is drawn, which
    costs as much CPU as drawing it.  ``left``/``right``/``bottom``/``top``: figure edge to the
    grid (room for tick labels, axis labels, titles and a suptitle); ``wgap``/``hgap``: between
    neighbouring axes.  ``gridspec_kw`` entries other than the spacing are passed on.
    """
    W, H = figsize
    width = (W - left - right - (ncols - 1) * wgap) / ncols  # of an average axes
    height = (H - bottom - top - (nrows - 1) * hgap) / nrows
    grid = {"left": left / W, "right": 1.0 - right / W, "bottom": bottom / H, "top": 1.0 - top / H,
            "wspace": wgap / width, "hspace": hgap / height}
    grid.update(kwargs.pop("gridspec_kw", {}))
    with matplotlib.rc_context({"axes.titley": 1.0}):  # the height matplotlib's automatic placement
        # gives a title when no tick labels are on top (none of these figures has any): the same
        # pixels, without measuring the top of every axes at each draw (~6 % of the saving time)
        return plt.subplots(nrows, ncols, figsize=figsize, gridspec_kw=grid, **kwargs)


def text_width(labels, fontsize: float = 10.0) -> float:
    """Width (inches, generous) of the longest of ``labels`` set at ``fontsize`` points."""
    return max((len(str(t)) for t in labels), default=0) * CHAR_WIDTH_EM * fontsize / 72.0


def plain_log_ticks(ax, axis: str = "both") -> None:
    """Tick labels of a log axis as plain numbers (no mixed ``6 x 10^0`` and ``1.0``): at 1, 2, 5 x 10^k
    over up to three decades, at the powers of ten beyond."""
    fmt = matplotlib.ticker.FuncFormatter(lambda v, _: f"{v:g}")
    for which in ("x", "y") if axis == "both" else (axis,):
        a = ax.xaxis if which == "x" else ax.yaxis
        if (ax.get_xscale() if which == "x" else ax.get_yscale()) != "log":
            continue
        lo, hi = sorted(ax.get_xlim() if which == "x" else ax.get_ylim())
        decades = np.log10(hi / lo) if lo > 0 else np.inf
        a.set_major_locator(matplotlib.ticker.LogLocator(base=10.0, subs=(1.0, 2.0, 5.0) if decades <= 3 else (1.0,)))
        a.set_major_formatter(fmt)
        a.set_minor_formatter(matplotlib.ticker.NullFormatter())


def _log_scale_if_positive(ax, values) -> None:
    """A log y axis where the data (arrays, None for a missing value) have a positive finite value;
    else it stays linear (a machine without errors: every value 0, which a log axis cannot show)."""
    v = np.array([np.nan if x is None else x for a in values for x in np.ravel(a)], float)
    if np.any(np.isfinite(v) & (v > 0)):
        ax.set_yscale("log")
        plain_log_ticks(ax, "y")


def save_figure(fig, path: str | Path, dpi: int = 130) -> Path:
    """Save ``fig`` atomically to ``path`` (PNG) and close it.

    The figure is saved as laid out (see :func:`subplots`): no crop, which would draw it twice.
    PNG compression level 1 (of 9): the study's figures are 10 % larger than at the default 6 and
    encoded in 30 % less time.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}.png")
    try:
        fig.savefig(tmp, dpi=dpi, pil_kwargs={"compress_level": PNG_COMPRESS_LEVEL})
        os.replace(tmp, path)
    finally:
        plt.close(fig)
        if tmp.exists():
            tmp.unlink()
    return path


def plot_workspace(machine: Machine, scan: WorkspaceScan, path: str | Path,
                   planes=ORIENTATION_PLANES_M + (0.45, 0.52)) -> Path:
    """Figure 3 analogue: orientation workspace slices, extents against height, position workspace.

    (a) reachable (psi, theta) region at several heights z0 with the paper's ranges;
    (b) extreme psi and theta against z0; (c) reachable (x0, y0) region, level platform
    and union over all reachable orientations.  The slices of (a) are sampled at half the
    scan's angular step, at least 0.5 deg (a coarse scan, ``--quick``, gets coarse slices).
    """
    fig, axes = subplots(1, 3, figsize=(16, 6.2), left=0.75, right=0.25, bottom=1.6, top=0.75, wgap=0.9)
    ax = axes[0]
    cmap = plt.get_cmap("viridis")
    styles = ["-", "--", "-.", ":", (0, (1, 3))]
    scan_step = float(np.degrees(np.abs(scan.psi[1] - scan.psi[0]))) if len(scan.psi) > 1 else 1.0
    slice_step = max(0.5, round(scan_step / 2.0, 6))
    for k, z in enumerate(planes):
        psi, theta, ok = orientation_slice(machine, z, step_deg=slice_step)
        color = cmap(k / max(len(planes) - 1, 1))
        if ok.any():
            ax.contourf(psi, theta, ok.T.astype(float), levels=[0.5, 1.5], colors=[color], alpha=0.08)
            ax.contour(psi, theta, ok.T.astype(float), levels=[0.5], colors=[color],
                       linewidths=3.0 - 0.45 * k, linestyles=[styles[k % len(styles)]])
            ax.plot([], [], color=color, ls=styles[k % len(styles)], lw=3.0 - 0.45 * k, label=f"z0 = {z:.2f} m")
    p, t = PAPER_RANGES["psi_deg"], PAPER_RANGES["theta_deg"]
    ax.plot([p[0], p[1], p[1], p[0], p[0]], [t[0], t[0], t[1], t[1], t[0]], "k--", lw=1, label="paper's ranges")
    g = paper.ORIENTATION_GRID_DEG
    ax.plot([-g, g, g, -g, -g], [-g, -g, g, g, -g], ":", color="gray", lw=1, label="paper's accuracy grid")
    ax.set_xlabel("psi (deg)")
    ax.set_ylabel("theta (deg)")
    ax.set_title("(a) reachable orientations (boundary)")
    ax.set_aspect("equal")
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=2, frameon=False)
    ax.grid(alpha=0.3)

    ax = axes[1]
    R = scan.reachable
    psi_d, th_d = np.degrees(scan.psi), np.degrees(scan.theta)
    any_z = R.any(axis=(0, 1))
    z = scan.z0[any_z]
    psi_max = np.array([psi_d[R[:, :, k].any(axis=1)].max() for k in np.flatnonzero(any_z)])
    psi_min = np.array([psi_d[R[:, :, k].any(axis=1)].min() for k in np.flatnonzero(any_z)])
    th_max = np.array([th_d[R[:, :, k].any(axis=0)].max() for k in np.flatnonzero(any_z)])
    th_min = np.array([th_d[R[:, :, k].any(axis=0)].min() for k in np.flatnonzero(any_z)])
    ax.fill_betweenx(z, psi_min, psi_max, alpha=0.25, color="C0", label="psi extent")
    ax.fill_betweenx(z, th_min, th_max, alpha=0.2, color="C1", label="theta extent")
    for v in PAPER_RANGES["psi_deg"]:
        ax.axvline(v, color="C0", ls="--", lw=1)
    for v in PAPER_RANGES["theta_deg"]:
        ax.axvline(v, color="C1", ls="--", lw=1)
    for v in PAPER_RANGES["z_m"]:
        ax.axhline(v, color="k", ls=":", lw=1)
    ax.set_xlabel("angle (deg); dashed: paper's ranges")
    ax.set_ylabel("z0 (m)")
    ax.set_title("(b) tilt extents against height")
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=2, frameon=False)
    ax.grid(alpha=0.3)

    ax = axes[2]
    corners = serial_corners(machine)
    hull = corners[[0, 1, 3, 2, 0]]
    ax.fill(hull[:, 0], hull[:, 1], alpha=0.35, color="C2", label="level platform (psi = theta = 0)")
    xy = scan.parasitic_xy[R]
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    env = np.array([[corners[:, 0].min() + lo[0], corners[:, 1].min() + lo[1]],
                    [corners[:, 0].max() + hi[0], corners[:, 1].min() + lo[1]],
                    [corners[:, 0].max() + hi[0], corners[:, 1].max() + hi[1]],
                    [corners[:, 0].min() + lo[0], corners[:, 1].max() + hi[1]]])
    env = np.vstack([env, env[:1]])
    ax.plot(env[:, 0], env[:, 1], color="C2", lw=2, label="any reachable orientation")
    x, y = PAPER_RANGES["x_m"], PAPER_RANGES["y_m"]
    ax.plot([x[0], x[1], x[1], x[0], x[0]], [y[0], y[0], y[1], y[1], y[0]], "k--", lw=1, label="paper's ranges")
    ax.set_xlabel("x0 (m)")
    ax.set_ylabel("y0 (m)")
    ax.set_title(f"(c) position workspace, z0 {scan.ranges['z_m'][0]:.3f}..{scan.ranges['z_m'][1]:.3f} m")
    ax.set_aspect("equal")
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=2, frameon=False)
    ax.grid(alpha=0.3)
    fig.suptitle(f"Workspace of {machine.name}", fontsize=11)
    return save_figure(fig, path)


def plot_accuracy_maps(result, path: str | Path, key: str = "mean") -> Path:
    """Figures 4-5 analogue: sigma_T (um) and sigma_R (deg) over each plane of a workspace grid.

    Masked (unreachable) poses are left blank; each row shares one colour scale.
    """
    g = result.grid
    n_planes = len(g.planes)
    fig, axes = subplots(2, n_planes, figsize=(4.8 * n_planes, 8.6), squeeze=False, left=0.7, right=0.95,
                         bottom=0.55, top=0.75, wgap=1.05, hgap=0.85)
    rows = (("sigma_T", 1e6, "sigma_T (um)"), ("sigma_R", 180.0 / np.pi, "sigma_R (deg)"))
    label = {"mean": "mean", "rms": "RMS", "p": "99.73th percentile"}[key]
    for r, (name, scale, title) in enumerate(rows):
        data = result.stats[name][key] * scale
        vmin, vmax = np.nanmin(data), np.nanmax(data)
        for c in range(n_planes):
            ax = axes[r, c]
            im = ax.pcolormesh(g.a, g.b, np.ma.masked_invalid(data[c]).T, shading="nearest", cmap="viridis",
                               vmin=vmin, vmax=vmax)
            plane = data[c][np.isfinite(data[c])]
            if plane.size and np.ptp(plane) > 1e-9 * max(abs(plane).max(), 1e-300):
                cs = ax.contour(g.a, g.b, np.ma.masked_invalid(data[c]).T, levels=6, colors="w", linewidths=0.6)
                ax.clabel(cs, fontsize=7, fmt="%.3g")
            elif plane.size:
                ax.text(0.5, 0.5, f"{plane.mean():.4g} (uniform)", transform=ax.transAxes, ha="center", color="w")
            ax.set_title(f"{title}, z0 = {g.planes[c]:.2f} m")
            ax.set_xlabel(g.a_label)
            ax.set_ylabel(g.b_label)
            if g.workspace == "orientation":
                ax.set_aspect("equal")
        fig.colorbar(im, ax=axes[r, :].tolist(), shrink=0.9, pad=0.03, label=f"{title}, {label}")
    how = f"Monte Carlo, {result.samples:,} machines" if result.method == "mc" else "exact Gaussian statistics"
    fig.suptitle(f"{label} of the composite error indices over the {g.workspace} workspace ({how}); "
                 f"blank: unreachable ({int((~g.reachable).sum())} of {g.reachable.size})", fontsize=11)
    return save_figure(fig, path)


def plot_contributions(result, path: str | Path, top: int = 15) -> Path:
    """Bar charts of the largest contributors to E sigma_T^2 and E sigma_R^2 over a grid, with limb shares."""
    from hkmu.statistics.accuracy import grouped_shares

    names_width = text_width(result.names) + 0.2
    fig, axes = subplots(1, 3, figsize=(16, 5.5), gridspec_kw={"width_ratios": [3, 3, 1.6]}, left=names_width,
                         right=0.2, bottom=0.65, top=0.45, wgap=max(names_width, 0.85))
    colors = {"1": "C0", "2": "C1", "3": "C2", "4": "C3"}
    limb_of = {e.name: e.limb for e in result.errors}
    for ax, name, title in ((axes[0], "sigma_T", "share of E sigma_T^2"), (axes[1], "sigma_R", "share of E sigma_R^2")):
        s = result.shares[name]
        order = np.argsort(s)[::-1][:top][::-1]
        names = [result.names[k] for k in order]
        ax.barh(names, s[order] * 100, color=[colors.get(limb_of[n], "C7") for n in names])
        ax.set_xlabel(f"{title} (%)")
        ax.set_title(f"largest {top} contributors ({result.grid.workspace} workspace)")
        ax.grid(axis="x", alpha=0.3)
    ax = axes[2]
    limbs = sorted({e.limb for e in result.errors})
    width = 0.38
    for k, name in enumerate(("sigma_T", "sigma_R")):
        g = grouped_shares(result.errors, result.shares[name])["limb"]
        ax.bar(np.arange(len(limbs)) + (k - 0.5) * width, [100 * g.get(lb, 0.0) for lb in limbs], width,
               label=name)
    ax.set_xticks(np.arange(len(limbs)), [f"limb {lb}" if lb != limbs[-1] else "gantries" for lb in limbs])
    ax.set_ylabel("share of the variance (%)")
    ax.set_title("by limb / module")
    ax.legend()
    ax.grid(axis="y", alpha=0.3)
    from matplotlib.patches import Patch

    handles = [Patch(color=c, label=f"limb {lb}" if lb != "4" else "gantries") for lb, c in colors.items()]
    axes[0].legend(handles=handles, fontsize=8, loc="lower right")
    return save_figure(fig, path)


def plot_validation(result: dict, path: str | Path) -> Path:
    """Linear vs exact model: worst relative disagreement per error against the error size (log-log)."""
    sizes = np.array(result["sizes"])
    fig, ax = subplots(figsize=(6.4, 4.6), left=0.85, right=0.2, bottom=0.6, top=0.4)
    for vals in result["per_error"].values():
        if vals is not None:
            ax.loglog(sizes, vals, color="C0", alpha=0.25, lw=0.8)
    ax.loglog(sizes, result["max_rel_disagreement"], "o-", color="C3", lw=2, label="worst over all errors")
    ref = result["max_rel_disagreement"][0] * sizes / sizes[0]
    ax.loglog(sizes, ref, "k--", lw=1, label="slope 1 (first order)")
    ax.set_xlabel("error size (m or rad)")
    ax.set_ylabel("relative disagreement |t_exact - J delta| / |J delta|")
    ax.set_title(f"Linear error model vs exact nonlinear model ({result['n_poses']} poses)")
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    return save_figure(fig, path)


def plot_identification(counts: dict, path: str | Path, paper_counts: dict | None = None) -> Path:
    """Figures 6-7 analogue: how many of the source errors each step finds compensable."""
    fig, ax = subplots(figsize=(9, 4.2), left=0.7, right=0.2, bottom=0.45, top=0.4)
    labels = list(counts)
    comp = [counts[k]["compensable"] for k in labels]
    non = [counts[k]["noncompensable"] for k in labels]
    x = np.arange(len(labels))
    ax.bar(x, comp, color="C2", label="compensable")
    ax.bar(x, non, bottom=comp, color="C3", alpha=0.75, label="noncompensable")
    for k, c in enumerate(comp):
        if c:
            ax.text(k, c / 2, str(c), ha="center", va="center", color="w", fontweight="bold")
        if non[k]:
            ax.text(k, c + non[k] / 2, str(non[k]), ha="center", va="center", color="w")
    if paper_counts:
        for k, lab in enumerate(labels):
            if lab in paper_counts:
                ax.plot([k - 0.4, k + 0.4], [paper_counts[lab]] * 2, "k--", lw=1.5)
        ax.plot([], [], "k--", label="paper's compensable count")
    ax.set_xticks(x, labels)
    ax.set_ylabel("source errors")
    ax.set_title("Source error identification: compensable / noncompensable by method")
    ax.legend(loc="upper left", fontsize=8)
    return save_figure(fig, path)


def plot_compensation(tables: dict, path: str | Path) -> Path:
    """Tables VIII-IX analogue: residual sigma_T and sigma_R (mean and max over the grid) per method."""
    workspaces = list(tables)
    fig, axes = subplots(1, 2 * len(workspaces), figsize=(4.2 * 2 * len(workspaces), 4.4), left=0.75, right=0.2,
                         bottom=0.8, top=0.75, wgap=0.8)
    axes = np.atleast_1d(axes)
    for w, ws in enumerate(workspaces):
        methods = list(tables[ws])
        for j, (key, unit) in enumerate((("sigma_T_um", "um"), ("sigma_R_deg", "deg"))):
            ax = axes[2 * w + j]
            mean = [tables[ws][m][key]["mean"] for m in methods]
            mx = [tables[ws][m][key]["max"] for m in methods]
            x = np.arange(len(methods))
            b1 = ax.bar(x - 0.2, mean, 0.4, label="average", color="C0")
            b2 = ax.bar(x + 0.2, mx, 0.4, label="maximum", color="C1")
            top = max(max(mean), max(mx), 1e-300)
            for bars, vals in ((b1, mean), (b2, mx)):
                ax.bar_label(bars, labels=["~0" if v < 1e-6 * top else f"{v:.3g}" for v in vals], fontsize=7,
                             padding=1)
            ax.set_xticks(x, methods, rotation=20)
            ax.set_ylabel(f"{key.split('_')[0]}_{key.split('_')[1]} after compensation ({unit})")
            ax.set_title(f"{ws} workspace")
            ax.grid(axis="y", alpha=0.3)
            ax.set_ylim(0, 1.3 * top)  # headroom: the bar labels and the legend stay above the bars
            if w == 0 and j == 0:
                ax.legend(fontsize=8, loc="upper right", ncol=2)
    fig.suptitle("Residual composite error indices after compensating each method's compensable errors")
    return save_figure(fig, path)


def plot_machine(machine, path: str | Path, pose=None) -> Path:
    """Figures 1-2 analogue: the unit at a pose -- every limb's joints from the base to the platform,
    the worktable -- with the local frames of the first and last limbs and of the serial module."""
    from hkmu.geometry.kinematics import inverse_kinematics, limb_joint_axes
    from hkmu.geometry.poses import serial_joint_axes
    from hkmu.model.frames import chain_frames

    pose = np.array([0.0, 0.0, 0.0, 0.0, 0.3]) if pose is None else np.asarray(pose, float)
    ik = inverse_kinematics(machine, pose, check=False)
    st = ik.state
    fig = plt.figure(figsize=(9, 8))
    ax = cast("Axes3D", fig.add_axes((0.02, 0.06, 0.96, 0.84), projection="3d"))
    chains = limb_joint_axes(machine, st)
    ends = []
    for lb, chain in zip(machine.head.limbs, chains, strict=True):
        pts = np.array(chain.points)
        centres = pts[np.r_[True, np.linalg.norm(np.diff(pts, axis=0), axis=-1) > 1e-9]]  # one per joint
        ax.plot(*centres.T, color="C0", lw=3, marker="o", ms=3)
        ax.text(*centres[0], f" {lb.name}: {lb.letters}", fontsize=8)
        ends.append(centres[-1])
    ring = np.array(ends + [ends[0]])
    ax.plot(*ring.T, color="C1", lw=2)
    table = st.p - pose[2:5]
    sq = np.array([[-0.15, -0.2, 0], [0.15, -0.2, 0], [0.15, 0.2, 0], [-0.15, 0.2, 0], [-0.15, -0.2, 0]]) + table
    ax.plot(*sq.T, color="C2", lw=2)
    ax.text(*table, " P (worktable)", fontsize=8)
    colors = ("r", "g", "b")
    scale = 0.05
    shown = sorted({0, len(chains) - 1})
    for k in shown:
        R, O = chain_frames(chains[k])
        for j in range(1, R.shape[0] - 1):
            for a in range(3):
                ax.quiver(*O[j], *(R[j][:, a] * scale), color=colors[a], lw=1)
            ax.text(*(O[j] + 0.01), f"{machine.head.limbs[k].name},{j}", fontsize=6)
    schain = serial_joint_axes(machine, ik.d[machine.n_head_actuators:])
    R, O = chain_frames(schain)
    serial = machine.chain_names[-1]
    for j in range(1, R.shape[0]):
        for a in range(3):
            ax.quiver(*O[j], *(R[j][:, a] * scale), color=colors[a], lw=1)
        ax.text(*(O[j] + 0.01), f"{serial},{j}", fontsize=6)
    for a in range(3):
        ax.quiver(0, 0, 0, *(np.eye(3)[a] * 0.08), color=colors[a], lw=2)
    ax.text(0, 0, 0.02, " O", fontsize=9)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.set_box_aspect((1, 1, 1.4))
    ax.set_title(f"The unit at psi = {np.degrees(pose[0]):g} deg, theta = {np.degrees(pose[1]):g} deg, "
                 f"z0 = {pose[4]:.2f} m; local frames (x red, y green, z blue)\n"
                 "labelled limb,frame: error d*_i_j is frame j relative to frame j-1", fontsize=9)
    return save_figure(fig, path)


def plot_stroke_limited(result, path: str | Path, method: str = "machine") -> Path:
    """Map of the grid poses where a 3-sigma correction of ``method`` leaves an actuator's stroke."""
    g = result.grid
    lim = result.stroke_limited[method]
    n_planes = len(g.planes)
    fig, axes = subplots(1, n_planes, figsize=(4.6 * n_planes, 4.4), squeeze=False, left=0.75, right=0.2,
                         bottom=0.55, top=0.75, wgap=0.8)
    A, B = np.meshgrid(g.a, g.b, indexing="ij")
    for c in range(n_planes):
        ax = axes[0, c]
        ok = g.reachable[c] & ~lim[c]
        ax.scatter(A[ok], B[ok], s=12, color="C2", label="correction fits")
        ax.scatter(A[lim[c]], B[lim[c]], s=22, marker="x", color="C3", label="runs out of stroke")
        ax.scatter(A[~g.reachable[c]], B[~g.reachable[c]], s=8, color="0.8", label="unreachable")
        ax.set_title(f"z0 = {g.planes[c]:.2f} m: {int(lim[c].sum())} poses limited")
        ax.locator_params(nbins=5)
        ax.set_xlabel(g.a_label)
        ax.set_ylabel(g.b_label)
    axes[0, 0].legend(fontsize=8, loc="lower left")
    fig.suptitle(f"Where the {method} method's corrections (3 sigma) need more than the remaining stroke, "
                 f"{g.workspace} workspace")
    return save_figure(fig, path)


# ---------------------------------------------------------------------------------------
# built machines (hkmu.calibration.correction_study)
# ---------------------------------------------------------------------------------------


def plot_correction_maps(study, path: str | Path) -> Path:
    """A drawn machine's tool-point error over both study grids with the nominal commands (colour, um), and
    the largest error left after ``hkmu correct`` in each panel's title (exact model both times)."""
    workspaces = list(study.grids)
    n_planes = max(len(study.grids[ws].planes) for ws in workspaces)
    fig, axes = subplots(len(workspaces), n_planes, figsize=(4.8 * n_planes, 4.4 * len(workspaces)), squeeze=False,
                         left=0.7, right=0.95, bottom=0.55, top=0.85, wgap=1.05, hgap=1.0)
    for r, ws in enumerate(workspaces):
        g = study.grids[ws]
        before, after = study.before_um[ws], study.after_um[ws]
        vmin, vmax = np.nanmin(before), np.nanmax(before)
        for c in range(len(g.planes)):
            ax = axes[r, c]
            im = ax.pcolormesh(g.a, g.b, np.ma.masked_invalid(before[c]).T, shading="nearest", cmap="viridis",
                               vmin=vmin, vmax=vmax)
            left = after[c][np.isfinite(after[c])]
            shown = f"after correct: max {left.max():.2g} um" if left.size else "after correct: -"
            ax.set_title(f"{ws}, z0 = {g.planes[c]:.2f} m\n{shown}", fontsize=9)
            ax.set_xlabel(g.a_label)
            ax.set_ylabel(g.b_label)
            if ws == "orientation":
                ax.set_aspect("equal")
        fig.colorbar(im, ax=axes[r, :].tolist(), shrink=0.9, pad=0.03, label="tool-point error, nominal commands (um)")
    fig.suptitle(f"Drawn machine (seed {study.seed}, {study.built.closure} closure): tool-point error before "
                 "correction (colour) and after (titles); blank: unreachable", fontsize=11)
    return save_figure(fig, path)


def plot_correction_distribution(study, path: str | Path) -> Path:
    """Tool-point error of machines corrected with their own errors, before and after (log scale, um)."""
    fig, ax = subplots(figsize=(8, 4.6), left=0.7, right=0.2, bottom=0.55, top=0.4)
    for data, label, color in ((study.sample_before_um, "nominal commands", "C3"),
                               (study.sample_after_um, "corrected commands", "C0")):
        v = data[np.isfinite(data) & (data > 0)]
        if v.size:
            ax.hist(np.log10(v), bins=40, color=color, alpha=0.75,
                    label=f"{label}: median {np.median(v):.3g} um, max {v.max():.3g} um")
    ax.set_xlabel("log10 tool-point error (um)")
    ax.set_ylabel("cases")
    ax.legend(fontsize=8)
    ax.set_title(f"{study.n_machines} machines drawn from the tolerances, each corrected with its own errors "
                 f"({study.sample_after_um.size} cases, exact model)", fontsize=10)
    return save_figure(fig, path)


def plot_calibration_study(table: list[dict], path: str | Path) -> Path:
    """Calibration study: tool-point error after calibration and correction against the number of
    commands (planned / random), the noise, and by campaign design, each with its predicted floor.

    ``table`` is :meth:`hkmu.calibration.study.CalibrationStudy.table` (um)."""
    main = table[0]
    designs = [main] + [r for r in table if not r["case"].startswith(("planned N=", "random N=", "noise "))][1:]
    design_labels = ["point (main)"] + [r["case"] for r in designs[1:]]
    fig, axes = subplots(1, 3, figsize=(15, 5.6), left=0.85, right=0.2, top=0.75, wgap=1.1,
                         bottom=max(1.7, 0.5 + 0.45 * text_width(design_labels, 8)))
    below = {"loc": "upper center", "bbox_to_anchor": (0.5, -0.17), "ncol": 2, "frameon": False}

    def series(rows, key):
        rows = sorted(rows, key=lambda r: r[key])
        return ([r[key] for r in rows], [r["tool_after_um"]["median"] for r in rows],
                [r["tool_after_um"]["rms"] for r in rows], [r["predicted_floor_um"] for r in rows])

    ax = axes[0]
    for planned, color in ((True, "C0"), (False, "C1")):
        rows = [r for r in table if r["case"].startswith("planned N=" if planned else "random N=")]
        if rows:
            n, med, rms, floor = series(rows, "n_commands")
            label = "planned (D-optimal)" if planned else "random"
            ax.plot(n, med, "o-", color=color, label=f"{label}: median")
            ax.plot(n, rms, "s:", color=color, label=f"{label}: RMS")
            ax.plot(n, floor, "--", color=color, alpha=0.6, label=f"{label}: predicted floor (RMS)")
    ax.set(xscale="log", xlabel="commands (point targets at 2 offsets)",
           ylabel="tool-point error after calibration (um)",
           title=f"(a) by commands, {main['noise_um']:g} um noise")
    _log_scale_if_positive(ax, [line.get_ydata() for line in ax.get_lines()])
    ax.legend(fontsize=7, **below)
    plain_log_ticks(ax)
    ax = axes[1]
    rows = [main] + [r for r in table if r["case"].startswith("noise ")]
    noise, med, rms, floor = series(rows, "noise_um")
    ax.plot(noise, med, "o-", label="median")
    ax.plot(noise, rms, "s:", label="RMS")
    ax.plot(noise, floor, "--", label="predicted floor (RMS)")
    ax.set(xscale="log", xlabel="measurement noise (um)", ylabel="tool-point error after calibration (um)",
           title=f"(b) by noise, {main['n_commands']} planned commands")
    _log_scale_if_positive(ax, [med, rms, floor])
    plain_log_ticks(ax)
    ax.legend(fontsize=8, **below)
    ax = axes[2]
    x = np.arange(len(designs))
    ax.bar(x - 0.2, [r["tool_after_um"]["median"] for r in designs], 0.4, label="median after")
    ax.bar(x + 0.2, [r["predicted_floor_um"] for r in designs], 0.4, label="predicted floor (RMS)")
    ax.set_xticks(x, design_labels, rotation=25, ha="right", fontsize=8)
    ax.set(ylabel="tool-point error after calibration (um)", ylim=(0, 1.3 * max(
        [r["tool_after_um"]["median"] for r in designs] + [r["predicted_floor_um"] for r in designs] + [1e-300])),
           title=f"(c) by campaign; before: median {main['tool_before_um']['median']:.0f} um")
    ax.legend(fontsize=8, loc="upper right", ncol=2)
    ax.grid(axis="y", alpha=0.3)
    fig.suptitle("Calibration and correction of machines drawn from the tolerances (both study workspaces)")
    return save_figure(fig, path)


def plot_calibration_errors(result, path: str | Path) -> Path:
    """Main case of a calibration study: distribution of the tool-point and tool-axis error over
    machines and poses, before and after calibration and correction (log scale)."""
    fig, axes = subplots(1, 2, figsize=(11, 4.2), left=0.8, right=0.2, bottom=0.55, top=0.5, wgap=0.85)
    for ax, (before, after, unit, scale, name) in zip(axes, (
            (result.before_m, result.after_m, "um", 1e6, "tool point"),
            (result.axis_before_rad, result.axis_after_rad, "deg", 180 / np.pi, "tool axis")), strict=True):
        b, a = before.ravel() * scale, after.ravel() * scale
        top = max(b.max(), a.max())
        if not top > 0:  # a machine without errors (every tolerance zero): nothing on a log scale
            ax.text(0.5, 0.5, f"every {name} error is 0", transform=ax.transAxes, ha="center")
            continue
        lo = 0.5 * min(np.percentile(a, 0.1), np.percentile(b, 0.1))
        bins = np.geomspace(max(lo, 1e-6 * top), top, 60)
        ax.hist(b, bins=bins, alpha=0.6, label=f"before (median {np.median(b):.3g} {unit})")
        ax.hist(a, bins=bins, alpha=0.6, label=f"after (median {np.median(a):.3g} {unit})")
        ax.set(xscale="log", xlabel=f"{name} error ({unit})", ylabel="machines x poses",
               title=f"{name} error before and after calibration and correction")
        ax.legend(fontsize=8)
    fig.suptitle(f"{result.before_m.shape[0]} machines, {result.case.n_commands} planned commands, "
                 f"{result.case.noise_um:g} um noise: error over both study workspaces")
    return save_figure(fig, path)


# ---------------------------------------------------------------------------------------
# Tolerance design
# ---------------------------------------------------------------------------------------

_CLASS_COLORS = {"joint_position": "C0", "joint_orientation": "C1", "gantry_straightness": "C2",
                 "gantry_angle": "C3", "zero_offset": "C4"}


def plot_sensitivities(sens, path: str | Path, top: int = 20) -> Path:
    """The errors with the largest shares (elasticities) of the study statistics over both grids.

    (a) sigma_T, (b) sigma_R: the share of the grid average of the per-pose mean and of the
    maximum of the per-pose 99.73th percentile, colored by cost class.
    """
    from hkmu.design.tolerancing import P_KEY, error_class

    names_width = text_width([e.name for e in sens.errors], 8) + 0.2
    fig, axes = subplots(1, 2, figsize=(14, 0.32 * top + 1.8), left=names_width, right=0.2, bottom=0.6, top=0.75,
                         wgap=names_width + 0.1)
    for ax, index, label in ((axes[0], "sigma_T", "sigma_T"), (axes[1], "sigma_R", "sigma_R")):
        avg = sens.elasticity("both", index, "mean", "avg")
        mx = sens.elasticity("both", index, P_KEY, "max")
        order = sens.order(index)[:top][::-1]
        y = np.arange(len(order))
        colors = [_CLASS_COLORS[error_class(sens.errors[k])] for k in order]
        ax.barh(y + 0.2, 100 * avg[order], 0.4, color=colors, label="average of the per-pose mean")
        ax.barh(y - 0.2, 100 * mx[order], 0.4, color=colors, alpha=0.45, hatch="//",
                label=f"maximum of the per-pose {P_KEY}")
        ax.set_yticks(y, [sens.errors[k].name for k in order], fontsize=8)
        ax.set_xlabel(f"share of the {label} statistic over both grids (%)  [(t/S) dS/dt]")
        ax.set_title(f"{label}: largest {top} shares")
        ax.grid(axis="x", alpha=0.3)
        ax.legend(fontsize=8, loc="lower right")
    from matplotlib.patches import Patch

    axes[0].legend(handles=[Patch(color=c, label=k) for k, c in _CLASS_COLORS.items()]
                   + [Patch(facecolor="w", edgecolor="k", hatch="//", label=f"max of {P_KEY}")],
                   fontsize=8, loc="lower right")
    fig.suptitle(f"Sensitivity of the study statistics to each tolerance (after: {sens.after})")
    return save_figure(fig, path)


def plot_allocation(design, path: str | Path) -> Path:
    """(a) allocated tolerance / the machine's, per error (log scale, bounds marked); (b) the per-pose
    statistic of the allocated set and of the uniform scaling against the spec, poses sorted."""
    from hkmu.design.tolerancing import INDICES

    a = design.allocation
    fig, axes = subplots(1, 2, figsize=(17, 5.2), gridspec_kw={"width_ratios": [3, 1.3]}, left=0.8, right=0.2,
                         bottom=0.5 + text_width([e.name for e in design.errors], 6), top=0.4, wgap=0.8)
    ax = axes[0]
    ratio = design.ratios()
    x = np.arange(len(ratio))
    colors = [_CLASS_COLORS[c] for c in design.costs.classes]
    ax.bar(x, ratio, color=colors, edgecolor=["k" if b else c for b, c in zip(a.at_bound, colors, strict=True)],
           linewidth=[1.2 if b else 0 for b in a.at_bound])
    if design.uniform_scale is not None:
        ax.axhline(design.uniform_scale, color="k", ls="--", lw=1)
    _log_scale_if_positive(ax, [ratio])
    ax.set_xticks(x, [e.name for e in design.errors], rotation=90, fontsize=6)
    ax.set_ylabel("allocated / machine's tolerance")
    uniform_cost = design.uniform_cost if design.uniform_cost is not None else float("nan")
    ax.set_title(f"Allocated tolerances (cost {a.cost:.1f}; uniform scaling {uniform_cost:.1f}); "
                 "black edge: at a bound")
    from matplotlib.patches import Patch

    fig.legend(handles=[Patch(color=c, label=k) for k, c in _CLASS_COLORS.items()]
               + ([plt.Line2D([], [], color="k", ls="--", label=f"uniform scale {design.uniform_scale:.3f}")]
                  if design.uniform_scale is not None else []), fontsize=8, ncol=6, loc="lower center",
               bbox_to_anchor=(0.5, 0.0), frameon=False)
    ax.grid(axis="y", alpha=0.3, which="both")
    ax = axes[1]
    uniform = design.uniform_values()
    for k, index in enumerate(i for i in INDICES if i in design.spec):
        ax.plot(np.sort(a.values[index])[::-1] / design.spec[index], color=f"C{k}", label=f"{index}, allocated")
        if uniform is not None:
            ax.plot(np.sort(uniform[index])[::-1] / design.spec[index], color=f"C{k}", ls="--",
                    label=f"{index}, uniform scaling")
    ax.axhline(1.0, color="k", lw=1)
    ax.set_xlabel("poses of both grids, sorted")
    ax.set_ylabel(f"per-pose {a.statistic} / spec")
    ax.set_title("the spec at every pose")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return save_figure(fig, path)


def plot_paper_fit(fit, path: str | Path) -> Path:
    """The paper's figures (ratio 1) against our model at the shipped tolerances and at the fits."""
    figs = fit.figures
    labels = [f.key.replace(" improvement", "\nimprovement") for f in figs]
    fig, ax = subplots(figsize=(13, 5), left=0.8, right=0.2, top=0.4,
                       bottom=0.3 + 0.87 * text_width([w for t in labels for w in t.split("\n")], 7))
    x = np.arange(len(figs))
    paper_vals = np.array([f.paper for f in figs])
    series = (("shipped tolerances", fit.shipped.values, "C7"), ("best fit", fit.free.values, "C0"),
              ("best plausible fit", fit.plausible.values, "C2"),
              ("plausible fit, our lists", np.array([fit.plausible.ours.get(f.key, np.nan) for f in figs]), "C3"))
    for k, (label, vals, color) in enumerate(series):
        ax.bar(x + (k - 1.5) * 0.2, vals / paper_vals, 0.2, color=color, label=label)
    ax.axhline(1.0, color="k", lw=1, label="paper")
    ax.set_xticks(x, labels, rotation=60, ha="right", fontsize=7)
    ax.set_ylabel("our value / the paper's")
    ax.set_title(f"What the paper's numbers imply (tolerance groups by {fit.grouping}; improvements with the "
                 "paper's lists, Eqs 26 and 28)")
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    return save_figure(fig, path)


def tolerance_report_figures(report) -> dict:
    """The figures of :class:`hkmu.design.tolerancing.ToleranceReport`, to be drawn: ``{key: (file name,
    draw(path))}`` for the keys ``"sensitivity"``, ``"allocation"`` (a feasible one), ``"paper_fit"``."""
    out = {"sensitivity": ("tolerance_sensitivity.png", lambda p: plot_sensitivities(report.sensitivity, p))}
    if report.fit is not None:
        out["paper_fit"] = ("tolerance_paper_fit.png", lambda p: plot_paper_fit(report.fit, p))
    if report.design.allocation.feasible:
        out["allocation"] = ("tolerance_allocation.png", lambda p: plot_allocation(report.design, p))
    return out
