# ruff: noqa
# Frozen copy of src/hkmu/compensation.py at commit 55d592e (before issue 14): the baseline of the
# benchmarks and of the tests that check the fast paths give the same results. Do not edit.
"""Error compensation and the comparison of the identification methods (paper Sec 4.3, Tables VIII-IX).

Compensating a set S of known errors means correcting the actuator commands, at each pose,
so that their terminal twist is cancelled as well as the actuators allow (weighted least
squares, rotations times ``L``):

.. math:: \\Delta d = -A_W^{+}\\, J_S\\,\\delta_S,\\qquad
          r = J\\delta + A\\Delta d = (J - A A_W^{+} J_S)\\,\\delta = R\\,\\delta

with ``A`` the actuators' terminal twists (6 x 5).  The residual map ``R`` (6 x n) is linear
in the errors, so its composite indices have the same exact and Monte Carlo statistics as
the uncompensated map (:mod:`hkmu.statistics.accuracy`); all methods are evaluated on the same sampled
machines.  Methods:

* ``none``: no compensation (``R = J``);
* ``projection``, ``modified``: S = the method's compensable errors (for ``modified`` both
  members of a partner pair, whose common mode is then cancelled and the differential mode
  stays);
* ``machine``: S = all source errors, ``A`` extended by the free rotation about the spindle
  axis (docs/architecture.md, section 4), which is discounted from the residual.

For a like-for-like comparison every method's table also gives ``sigma_R_cut``: the
angular index with the rotation about the spindle axis discounted (exact statistics).

Each with or without the zero offsets in S (calibrated actuator offsets).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from scipy.stats import norm

from .accuracy import PERCENTILE, exact_stats, monte_carlo, study_grid
from .errors import ErrorModel
from .identification import Identification
from .kinematics import inverse_kinematics

METHODS = ("none", "projection", "modified", "machine")
WORKSPACES = ("orientation", "position")


def compensated_sets(model: ErrorModel, ident: dict[str, Identification], zero_offsets: bool = True
                     ) -> dict[str, np.ndarray]:
    """Boolean masks (n,) of the errors each method compensates.

    ``ident`` maps ``"projection"`` and ``"modified"`` to their results.
    """
    names = model.names
    col = {n: k for k, n in enumerate(names)}
    zero = np.array([e.kind == "zero_offset" for e in model.errors])
    src = ~zero
    out = {"none": np.zeros(len(names), bool)}
    for method in ("projection", "modified"):
        mask = np.zeros(len(names), bool)
        res = ident[method]
        for n in res.compensable:
            mask[col[n]] = True
        for info in res.extra.get("transformable", {}).values():
            if info.get("via") == "partner":
                mask[col[info["partner"]]] = True  # both members are known; the common mode is cancelled
        out[method] = mask
    out["machine"] = src.copy()
    if zero_offsets:
        for k in out:
            if k != "none":
                out[k] = out[k] | zero
    return out


def _weighted_pinv(A, w):
    """W-weighted pseudo-inverse: x = A_W^+ t minimises |w (A x - t)|; A (..., 6, a) -> (..., a, 6)."""
    Aw = A * w[:, None]
    return np.linalg.pinv(Aw) * w[None, :]


@dataclass(frozen=True, eq=False)
class ResidualMaps:
    """Residual maps of every method at a batch of poses.

    ``R[method]`` (P, 6, n): terminal twist left per unit error after compensation;
    ``D[method]`` (P, 5, n): actuator corrections per unit error (m per m or rad).
    """

    R: dict
    D: dict
    spindle: np.ndarray  # (P, 3) spindle axis in the fixed frame

    def roll_discounted(self, method: str) -> np.ndarray:
        """``R[method]`` with the rotation about the spindle axis removed (the cut does not see it)."""
        R = self.R[method]
        s = self.spindle[..., :, None]
        return np.concatenate([R[..., :3, :] - s * np.einsum("...i,...in->...n", self.spindle, R[..., :3, :])[..., None, :],
                               R[..., 3:, :]], axis=-2)


def residual_maps(model: ErrorModel, ik, sets: dict[str, np.ndarray]) -> ResidualMaps:
    """Residual and correction maps (first order) for the compensated sets at the poses of ``ik``.

    Parameters
    ----------
    ik : IKResult
        Poses, batch shape (P,).
    sets : dict
        method -> boolean mask (n,) of the compensated errors (:func:`compensated_sets`).

    Returns
    -------
    ResidualMaps
        ``R[method]`` (P, 6, n) rows (omega, v) at the tool point, per unit error;
        ``D[method]`` (P, 5, n) actuator corrections, m per unit error.
    """
    emap = model.from_state(ik)
    J = emap.J
    A = J[..., model.actuator_columns]  # (P, 6, 5)
    w = model.twist_weights
    s_w = model.spindle_roll(ik.state.R)[..., None]
    spindle = s_w[..., :3, 0]
    R, D = {}, {}
    for method, mask in sets.items():
        if not mask.any():
            R[method] = J
            D[method] = np.zeros(J.shape[:-2] + (A.shape[-1], J.shape[-1]))
            continue
        Aext = np.concatenate([A, s_w], axis=-1) if method == "machine" else A
        X = -np.einsum("...ai,...in->...an", _weighted_pinv(Aext, w), J * mask)  # corrections per unit error
        resid = J + np.einsum("...ia,...an->...in", Aext, X)
        if method == "machine":  # the roll about the spindle axis does not change the cut
            resid = resid - s_w * np.einsum("...i,...in->...n", spindle, resid[..., :3, :])[..., None, :]
            X = X[..., :-1, :]
        R[method] = resid
        D[method] = X
    return ResidualMaps(R=R, D=D, spindle=spindle)


def stroke_exceedance(model: ErrorModel, ik, D: np.ndarray, k_sigma: float = 3.0) -> np.ndarray:
    """Poses where a k-sigma actuator correction leaves the stroke, (P,) bool.

    The correction of actuator a is Gaussian with standard deviation
    ``sqrt(sum_k D_ak^2 sigma_k^2)``; it is compared with the distance of ``d_a`` to the
    nearer end of its stroke.
    """
    sd = np.sqrt(np.einsum("...ak,k->...a", D**2, model.sigmas**2))
    s = model.machine.strokes
    margin = np.minimum(ik.d - s[:, 0], s[:, 1] - ik.d)
    return np.any(k_sigma * sd > margin + 1e-15, axis=-1)


@dataclass(frozen=True, eq=False)
class CompensationResult:
    """Residual statistics per method over one workspace grid (arrays shaped like the grid)."""

    workspace: str
    method: str
    samples: int | None
    grid: object
    stats: dict  # method -> {"sigma_T": {...}, "sigma_R": {...}, "sigma_R_cut": {...}} grid-shaped
    stroke_limited: dict  # method -> grid-shaped bool (reachable poses only)
    timings: dict = field(default_factory=dict)

    def table(self) -> dict:
        """Tables VIII-IX analogue: mean and max of the per-pose mean residual, reductions, improvements."""
        out = {}
        reach = self.grid.reachable
        for method, st in self.stats.items():
            row = {}
            for name, scale, unit in (("sigma_T", 1e6, "um"), ("sigma_R", 180 / math.pi, "deg")):
                v = st[name]["mean"][reach]
                row[f"{name}_{unit}"] = {"mean": float(v.mean() * scale), "max": float(v.max() * scale),
                                         f"p{PERCENTILE:g}_max": float(st[name]["p"][reach].max() * scale)}
            v = st["sigma_R_cut"]["mean"][reach] * 180 / math.pi
            row["sigma_R_cut_deg"] = {"mean": float(v.mean()), "max": float(v.max())}
            row["stroke_limited_poses"] = int(self.stroke_limited[method][reach].sum())
            out[method] = row
        base = out["none"]
        proj = out.get("projection")
        for row in out.values():
            for key in ("sigma_T_um", "sigma_R_deg", "sigma_R_cut_deg"):
                for stat in ("mean", "max"):
                    row[key][f"reduction_{stat}"] = base[key][stat] - row[key][stat]
                    if proj is not None and proj[key][stat] > 0:
                        row[key][f"improvement_over_projection_{stat}_pct"] = 100.0 * (
                            proj[key][stat] - row[key][stat]) / proj[key][stat]
        return out


def compensation_study(model: ErrorModel, ident: dict[str, Identification], workspace: str, *,
                       method: str = "mc", samples: int = 100_000, seed: int = 0, n: int = 21,
                       zero_offsets: bool = True, progress: Callable[[int, int], None] | None = None
                       ) -> CompensationResult:
    """Residual composite error indices after compensation (Tables VIII-IX analogue).

    Every method is evaluated on the same machines (one Monte Carlo run over the stacked
    residual maps) or with exact statistics.

    Parameters
    ----------
    model : ErrorModel
    ident : dict
        ``{"projection": Identification, "modified": Identification}``.
    workspace : {"orientation", "position"}
    method : {"mc", "exact"}
    samples, seed, n : Monte Carlo size and seed, grid points per axis.
    zero_offsets : bool
        Count the actuator zero offsets as calibrated (compensated by every method).

    Returns
    -------
    CompensationResult
        Grid-shaped statistics per method of sigma_T (m), sigma_R and sigma_R_cut (rad), and
        the stroke-limited poses; :meth:`CompensationResult.table` summarises them.
    """
    if method not in ("mc", "exact"):
        raise ValueError(f"method must be mc or exact, got {method!r}")
    t0 = time.perf_counter()
    g = study_grid(model.machine, workspace, n)
    if not g.reachable.any():
        raise ValueError(f"{model.machine.source}: no pose of the {workspace} grid is reachable")
    poses = g.poses[g.reachable]
    ik = inverse_kinematics(model.machine, poses, check=False)
    sets = compensated_sets(model, ident, zero_offsets)
    maps = residual_maps(model, ik, sets)
    methods = list(maps.R)
    stacked = np.concatenate([maps.R[m] for m in methods], axis=0)  # (M*P, 6, n)
    t1 = time.perf_counter()
    if method == "mc":
        flat = monte_carlo(stacked, model.sigmas, samples, seed, progress=progress)
    else:
        flat = exact_stats(stacked, model.sigmas)
    cut = np.concatenate([maps.roll_discounted(m) for m in methods], axis=0)
    flat["sigma_R_cut"] = exact_stats(cut, model.sigmas)["sigma_R"]  # exact: cheap, and a like-for-like sigma_R
    P = len(poses)
    stats, limited = {}, {}
    for k, m in enumerate(methods):
        stats[m] = {name: {key: g.fill(vals[k * P:(k + 1) * P]) for key, vals in d.items()} for name, d in flat.items()}
        limited[m] = g.fill(stroke_exceedance(model, ik, maps.D[m])) == 1.0
    return CompensationResult(workspace=workspace, method=method, samples=samples if method == "mc" else None,
                              grid=g, stats=stats, stroke_limited=limited,
                              timings={"maps_s": t1 - t0, "statistics_s": time.perf_counter() - t1})


def exact_machine_compensation(model: ErrorModel, poses, n_machines: int = 20, seed: int = 1,
                               iterations: int = 3) -> dict:
    """Whole-machine compensation in the exact nonlinear model (not only to first order).

    For ``n_machines`` random machines (``N(0, sigma^2)``) at each pose: the exact terminal
    error; after the first-order correction ``dd = -A^+ t`` (with the free spindle roll);
    and after ``iterations`` Newton steps on the exact residual.  The roll about the spindle
    axis is discounted.  Returns the largest sigma_T (um) and sigma_R (deg) of each stage.
    """
    from hkmu.model.exact import terminal_error

    m = model.machine
    poses = np.atleast_2d(np.asarray(poses, float))
    rng = np.random.default_rng(seed)
    P = len(poses)
    pose_idx = np.repeat(np.arange(P), n_machines)
    delta = rng.standard_normal((len(pose_idx), len(model.errors))) * model.sigmas
    ik = inverse_kinematics(m, poses[pose_idx], check=False)
    J = model.from_state(ik).J
    A = J[..., model.actuator_columns]
    w = model.twist_weights
    s_w = model.spindle_roll(ik.state.R)[..., None]
    spindle = s_w[..., :3, 0]
    pinv = _weighted_pinv(np.concatenate([A, s_w], axis=-1), w)  # (N, 6, 6)

    def measure(t):
        t = t.copy()
        t[:, :3] -= np.einsum("ni,ni->n", t[:, :3], spindle)[:, None] * spindle
        return float(np.linalg.norm(t[:, 3:], axis=1).max() * 1e6), float(np.degrees(np.linalg.norm(t[:, :3], axis=1).max()))

    before, _ = terminal_error(model, poses[pose_idx], delta)
    out = {"n_cases": int(len(pose_idx)), "uncompensated": measure(before)}
    lin = np.einsum("nij,nj->ni", J, delta)
    corr = delta.copy()
    dd = -np.einsum("nai,ni->na", pinv, lin)[:, :5]
    corr[:, model.actuator_columns] += dd
    after, _ = terminal_error(model, poses[pose_idx], corr)
    out["first_order_correction"] = measure(after)
    for _ in range(iterations):
        step = -np.einsum("nai,ni->na", pinv, after)[:, :5]
        corr[:, model.actuator_columns] += step
        after, _ = terminal_error(model, poses[pose_idx], corr)
    out["iterated_correction"] = measure(after)
    out["iterations"] = iterations
    out["units"] = "[max sigma_T (um), max sigma_R (deg)], the roll about the spindle axis discounted"
    return out


def stroke_probability(sd: np.ndarray, margin: np.ndarray) -> np.ndarray:
    """Probability that a N(0, sd^2) correction exceeds ``margin`` in magnitude."""
    return 2.0 * norm.sf(margin / np.maximum(sd, 1e-300))
