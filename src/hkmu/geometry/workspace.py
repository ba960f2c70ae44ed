"""Reachable workspace of the unit (paper Sec 3, Figure 3).

The parallel module's reachability depends on ``(psi, theta, z0)`` only; the serial
module adds the gantry strokes, shifted by the parasitic motion ``(x, y)``.  The
reachable set is scanned on a grid (batched, in chunks, with an optional progress
callback) and its extreme values are refined by bisection along each coordinate.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hkmu import paper
from hkmu.core.linalg import THREADS, run_chunks
from hkmu.geometry.kinematics import inverse_kinematics
from hkmu.geometry.machine import Machine
from hkmu.geometry.poses import REASON_SERIAL_STROKE

MAX_GRID_POINTS = 20_000_000
"""Largest workspace scan accepted (poses)."""
PAPER_RANGES = paper.WORKSPACE_RANGES
ORIENTATION_PLANES_M = paper.WORKING_PLANES_M


@dataclass(frozen=True, eq=False)
class WorkspaceScan:
    """Reachability of the parallel module on a grid of ``(psi, theta, z0)``.

    Attributes
    ----------
    psi, theta : ndarray (n_psi,), (n_theta,)   rad.
    z0 : ndarray (n_z,)   platform height over the worktable, m.
    reachable : ndarray of bool (n_psi, n_theta, n_z)
        Parallel module reachable (strokes d1..d3, link closure, joint limits).
    reasons : ndarray of int (n_psi, n_theta, n_z)   ``kinematics.REASON_*`` flags.
    parasitic_xy : ndarray (n_psi, n_theta, n_z, 2)   ``(x, y)`` of O', m.
    ranges : dict  name -> (min, max), refined; ``psi_deg``, ``theta_deg`` in degrees,
        ``x_m``, ``y_m``, ``z_m`` in m.
    at_grid_edge : list of str   ranges that touch the scanned grid (widen the grid).
    """

    psi: np.ndarray
    theta: np.ndarray
    z0: np.ndarray
    reachable: np.ndarray
    reasons: np.ndarray
    parasitic_xy: np.ndarray
    ranges: dict = field(default_factory=dict)
    at_grid_edge: list = field(default_factory=list)


def _parallel_reachable(machine: Machine, psi, theta, z0):
    """Reachability of the parallel module (serial strokes ignored), batched."""
    pose = np.stack(np.broadcast_arrays(psi, theta, 0.0 * psi, 0.0 * psi, z0), axis=-1)
    res = inverse_kinematics(machine, pose)
    reasons = res.reasons & ~REASON_SERIAL_STROKE
    return reasons == 0, reasons, res.state.p[..., :2]


def serial_corners(machine: Machine) -> np.ndarray:
    """Offsets ``sum_k d_k s_k`` (horizontal) at the four stroke corners, shape (4, 2), m."""
    (lo0, hi0), (lo1, hi1) = (a.stroke for a in machine.serial_axes)
    S = np.array([a.direction[:2] for a in machine.serial_axes])
    corners = np.array([[lo0, lo1], [lo0, hi1], [hi0, lo1], [hi0, hi1]])
    return corners @ S


def scan_size(*, psi_deg=(-60.0, 60.0), theta_deg=(-70.0, 70.0), z0_m=(0.0, 0.6), step_deg: float = 1.0,
              step_m: float = 0.02) -> int:
    """Number of poses :func:`scan_workspace` evaluates with these ranges and steps (> 0)."""
    return (int((psi_deg[1] - psi_deg[0]) / step_deg) + 1) * (int((theta_deg[1] - theta_deg[0]) / step_deg) + 1) \
        * (int((z0_m[1] - z0_m[0]) / step_m) + 1)


SCAN_CHUNK = 20_000
"""Poses per batch of :func:`scan_workspace`: a batch's arrays stay in the processor's cache (1.3x
faster than batches of 200,000 on one thread), and two threads share the batches (2.2x in all)."""


def scan_workspace(machine: Machine, *, psi_deg=(-60.0, 60.0), theta_deg=(-70.0, 70.0), z0_m=(0.0, 0.6),
                   step_deg: float = 1.0, step_m: float = 0.02, chunk: int = SCAN_CHUNK, workers: int = THREADS,
                   progress: Callable[[int, int], None] | None = None, refine: bool = True) -> WorkspaceScan:
    """Scan the reachable workspace on a grid and compute its ranges.

    Parameters
    ----------
    psi_deg, theta_deg : (min, max)
        Scanned tilt ranges, degrees.
    z0_m : (min, max)
        Scanned heights of O' over the worktable, m.
    step_deg, step_m : float
        Grid steps, degrees and m.
    chunk, workers : int
        Poses evaluated per batch, and the threads that share the batches (:func:`hkmu.core.linalg.run_chunks`;
        the results do not depend on either).
    progress : callable(done, total), optional
        Called after every chunk (from the thread that evaluated it).
    refine : bool
        Refine the extreme values by bisection between the last reachable and the first
        unreachable grid point (30 halvings).

    Returns
    -------
    WorkspaceScan
        The reachability grid and the ranges (``psi_deg``, ``theta_deg`` in degrees;
        ``x_m``, ``y_m``, ``z_m`` in m).

    Raises
    ------
    ValueError
        For non-positive or non-finite steps, or a grid of more than ``MAX_GRID_POINTS``.
    """
    if not (np.isfinite(step_deg) and np.isfinite(step_m) and step_deg > 0 and step_m > 0):
        raise ValueError(f"workspace grid steps must be finite and > 0, got {step_deg} deg and {step_m} m")
    n_points = scan_size(psi_deg=psi_deg, theta_deg=theta_deg, z0_m=z0_m, step_deg=step_deg, step_m=step_m)
    if n_points > MAX_GRID_POINTS:
        raise ValueError(f"workspace grid of {n_points:,} poses is too fine (at most {MAX_GRID_POINTS:,}); "
                         "use larger steps")
    psi = np.radians(np.arange(psi_deg[0], psi_deg[1] + 1e-9, step_deg))
    theta = np.radians(np.arange(theta_deg[0], theta_deg[1] + 1e-9, step_deg))
    z0 = np.arange(z0_m[0], z0_m[1] + 1e-12, step_m)
    P, T, Z = np.meshgrid(psi, theta, z0, indexing="ij")
    flat = [a.ravel() for a in (P, T, Z)]
    n = flat[0].size
    reachable = np.empty(n, dtype=bool)
    reasons = np.empty(n, dtype=np.int64)
    xy = np.empty((n, 2))
    done, lock = [0], threading.Lock()

    def evaluate(sl: slice) -> None:
        reachable[sl], reasons[sl], xy[sl] = _parallel_reachable(machine, flat[0][sl], flat[1][sl], flat[2][sl])
        with lock:
            done[0] += sl.stop - sl.start
            if progress is not None:
                progress(done[0], n)

    run_chunks(n, chunk, evaluate, workers)
    shape = P.shape
    scan = WorkspaceScan(psi=psi, theta=theta, z0=z0, reachable=reachable.reshape(shape),
                         reasons=reasons.reshape(shape), parasitic_xy=xy.reshape(shape + (2,)))
    if reachable.any():
        ranges, edges = _ranges(machine, scan, refine)
        scan.ranges.update(ranges)
        scan.at_grid_edge.extend(edges)
    return scan


def _bisect_extremes(machine: Machine, extremes: list[tuple[np.ndarray, int, float]]) -> list[float]:
    """Largest reachable value of coordinate ``axis`` between ``start`` (reachable) and ``start + step``,
    for each ``(start, axis, step)`` of ``extremes``: ``start`` (k, 3) of (psi, theta, z0) candidates, all
    reachable, ``step`` signed.  The candidates of every extreme are halved 30 times in one batch (one
    inverse kinematics per halving); each returns the extreme over its candidates.  The candidates of
    an extreme share their start along ``axis``, so the extreme is that of the largest reached fraction
    ``lo``: a candidate whose ``hi`` is no more than the best ``lo`` of its extreme cannot reach beyond
    it and is dropped (the others' halvings are their own, so the result is that of halving all)."""
    starts = np.concatenate([start for start, _, _ in extremes])
    axis = np.concatenate([np.full(len(start), a) for start, a, _ in extremes])
    step = np.concatenate([np.full(len(start), st) for start, _, st in extremes])
    group = np.concatenate([np.full(len(start), k) for k, (start, _, _) in enumerate(extremes)])
    lo, hi = np.zeros(len(starts)), np.ones(len(starts))
    alive = np.arange(len(starts))
    for _ in range(30):
        mid = 0.5 * (lo[alive] + hi[alive])
        pts = starts[alive].copy()
        pts[np.arange(alive.size), axis[alive]] += mid * step[alive]
        ok, _, _ = _parallel_reachable(machine, pts[:, 0], pts[:, 1], pts[:, 2])
        lo[alive] = np.where(ok, mid, lo[alive])
        hi[alive] = np.where(ok, hi[alive], mid)
        best = np.full(len(extremes), -np.inf)
        np.maximum.at(best, group[alive], lo[alive])
        alive = alive[hi[alive] > best[group[alive]]]
    reached = starts[np.arange(len(starts)), axis] + lo * step
    out, first = [], 0
    for start, _, st in extremes:
        part = reached[first:first + len(start)]
        out.append(float(part.max() if st > 0 else part.min()))
        first += len(start)
    return out


def _ranges(machine: Machine, scan: WorkspaceScan, refine: bool):
    grids = (scan.psi, scan.theta, scan.z0)
    R = scan.reachable
    idx = np.argwhere(R)
    out = {}
    edges = []
    names = ("psi_deg", "theta_deg", "z_m")
    vals: dict[str, list] = {name: [] for name in names}
    to_refine = []  # (name, slot, (start, axis, signed step))
    for axis, name in enumerate(names):
        g = grids[axis]
        step = g[1] - g[0] if len(g) > 1 else 0.0
        for sign in (-1, +1):
            k = idx[:, axis].min() if sign < 0 else idx[:, axis].max()
            if k in (0, len(g) - 1):
                edges.append(f"{name} {'min' if sign < 0 else 'max'}")
            sel = idx[idx[:, axis] == k]
            start = np.stack([grids[a][sel[:, a]] for a in range(3)], axis=-1)
            if refine and step > 0 and 0 < k < len(g) - 1:
                to_refine.append((name, len(vals[name]), (start, axis, sign * step)))
            vals[name].append(float(g[k]))
    if to_refine:
        for (name, slot, _), value in zip(to_refine, _bisect_extremes(machine, [r[2] for r in to_refine]),
                                          strict=True):
            vals[name][slot] = value
    for name in names:
        out[name] = (min(vals[name]), max(vals[name]))
    out["psi_deg"] = (float(np.degrees(out["psi_deg"][0])), float(np.degrees(out["psi_deg"][1])))
    out["theta_deg"] = (float(np.degrees(out["theta_deg"][0])), float(np.degrees(out["theta_deg"][1])))
    corners = serial_corners(machine)
    xy = scan.parasitic_xy[R]
    out["x_m"] = (float(xy[:, 0].min() + corners[:, 0].min()), float(xy[:, 0].max() + corners[:, 0].max()))
    out["y_m"] = (float(xy[:, 1].min() + corners[:, 1].min()), float(xy[:, 1].max() + corners[:, 1].max()))
    order = ("psi_deg", "theta_deg", "x_m", "y_m", "z_m")
    return {k: out[k] for k in order}, edges


def orientation_slice(machine: Machine, z0: float, *, limit_deg: float = 60.0, theta_limit_deg: float = 70.0,
                      step_deg: float = 0.5):
    """Reachability of the parallel module on a (psi, theta) grid at one height z0.

    Returns
    -------
    psi_deg : ndarray (n_psi,)
    theta_deg : ndarray (n_theta,)
    reachable : ndarray of bool (n_psi, n_theta)
    """
    psi = np.arange(-limit_deg, limit_deg + 1e-9, step_deg)
    theta = np.arange(-theta_limit_deg, theta_limit_deg + 1e-9, step_deg)
    P, T = np.meshgrid(np.radians(psi), np.radians(theta), indexing="ij")
    ok, _, _ = _parallel_reachable(machine, P, T, np.full_like(P, z0))
    return psi, theta, ok


def plane_coverage(machine: Machine, planes=None, limit_deg: float | None = None,
                   step_deg: float = 1.0) -> dict[str, float]:
    """Reachable fraction of the study's orientation grid per plane z0: |psi|, |theta| <= the limits of
    the machine file's ``[study]``, or the paper's (+-40 deg at z0 = 0.15, 0.25, 0.35 m)."""
    study = machine.study
    if study is not None:
        o = study.orientation
        planes = o["z0"] if planes is None else planes
        psi_lim = max(abs(v) for v in o["psi_deg"]) if limit_deg is None else limit_deg
        theta_lim = max(abs(v) for v in o["theta_deg"]) if limit_deg is None else limit_deg
    else:
        planes = ORIENTATION_PLANES_M if planes is None else planes
        psi_lim = theta_lim = 40.0 if limit_deg is None else limit_deg
    out = {}
    for z in planes:
        _, _, ok = orientation_slice(machine, z, limit_deg=psi_lim, theta_limit_deg=theta_lim, step_deg=step_deg)
        out[f"{z:.2f}"] = float(ok.mean())
    return out


def summary(machine: Machine, scan: WorkspaceScan) -> dict:
    """JSON-ready summary: the five ranges (output contract), the paper's, and extras."""
    out: dict[str, Any] = {k: [round(v, 6) for v in scan.ranges[k]] for k in ("psi_deg", "theta_deg", "x_m", "y_m",
                                                                                  "z_m")}
    out["paper"] = {k: list(v) for k, v in PAPER_RANGES.items()}
    out["grid"] = {
        "psi_deg": [float(np.degrees(scan.psi[0])), float(np.degrees(scan.psi[-1])), len(scan.psi)],
        "theta_deg": [float(np.degrees(scan.theta[0])), float(np.degrees(scan.theta[-1])), len(scan.theta)],
        "z_m": [float(scan.z0[0]), float(scan.z0[-1]), len(scan.z0)],
        "reachable_fraction": float(scan.reachable.mean()),
    }
    out["orientation_grid_coverage"] = plane_coverage(machine)
    out["at_grid_edge"] = list(scan.at_grid_edge)
    out["machine"] = machine.name
    return out
