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
  axis (a rotation of the tool about its own axis leaves the cut unchanged, so it is free),
  which is discounted from the residual.

For a like-for-like comparison every method's table also gives ``sigma_R_cut``: the
angular index with the rotation about the spindle axis discounted (exact statistics).

Each with or without the zero offsets in S (calibrated actuator offsets).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hkmu.core.distributions import normal_sf
from hkmu.core.linalg import weighted_pinv
from hkmu.geometry.kinematics import inverse_kinematics
from hkmu.geometry.poses import stroke_margin
from hkmu.model.errors import ErrorModel
from hkmu.model.exact import terminal_error
from hkmu.statistics.accuracy import (
    PERCENTILE,
    Grid,
    concentrate_columns,
    monte_carlo,
    study_grid,
)
from hkmu.statistics.gaussian_norm import exact_norm_stats, exact_stats, twist_covariance
from hkmu.statistics.identification import Identification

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


def discount_spindle_roll(R: np.ndarray, spindle: np.ndarray) -> np.ndarray:
    """Terminal twists (..., 6, k) as columns with the rotation about the spindle axis removed.

    A rotation of the tool about its own axis does not change the cut, so it is free: the
    angular part loses its component along ``spindle`` (..., 3), a unit vector in the fixed
    frame.  For twists as rows pass ``t[..., None]``.
    """
    s = spindle[..., :, None]
    out = np.array(R, dtype=float)
    out[..., :3, :] -= s * np.einsum("...i,...in->...n", spindle, out[..., :3, :])[..., None, :]
    return out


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
        return discount_spindle_roll(self.R[method], self.spindle)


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
    J = model.from_state(ik).J
    A = J[..., model.actuator_columns]  # (P, 6, 5)
    w = model.twist_weights
    s_w = model.spindle_roll(ik.state.R)[..., None]
    spindle = s_w[..., :3, 0]
    directions = {"actuators": A, "machine": np.concatenate([A, s_w], axis=-1)}  # the machine adds the free roll
    pinv: dict[str, np.ndarray] = {}
    R, D = {}, {}
    for method, mask in sets.items():
        if not mask.any():
            R[method] = J
            D[method] = np.zeros(J.shape[:-2] + (A.shape[-1], J.shape[-1]))
            continue
        kind = "machine" if method == "machine" else "actuators"
        if kind not in pinv:
            pinv[kind] = weighted_pinv(directions[kind], w)
        X = -(pinv[kind] @ (J * mask))  # corrections per unit error
        resid = J + directions[kind] @ X
        if method == "machine":  # the roll about the spindle axis does not change the cut
            resid = discount_spindle_roll(resid, spindle)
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
    return np.any(k_sigma * sd > stroke_margin(model.machine, ik.d) + 1e-15, axis=-1)


@dataclass(frozen=True, eq=False)
class CompensationResult:
    """Residual statistics per method over one workspace grid (arrays shaped like the grid)."""

    workspace: str
    method: str
    samples: int | None
    grid: Grid
    stats: dict  # method -> {"sigma_T": {...}, "sigma_R": {...}, "sigma_R_cut": {...}} grid-shaped
    stroke_limited: dict  # method -> grid-shaped bool (reachable poses only)
    timings: dict = field(default_factory=dict)

    def table(self) -> dict:
        """Tables VIII-IX analogue: mean and max of the per-pose mean residual, reductions, improvements."""
        out = {}
        reach = self.grid.reachable
        for method, st in self.stats.items():
            row: dict[str, Any] = {}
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

    Every method is evaluated on the same machines (Monte Carlo, the same seed for every
    residual map; a residual that vanishes to round-off has zero statistics, unsampled) or
    with exact statistics.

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
    ik = inverse_kinematics(model.machine, g.poses[g.reachable], check=False)
    sets = compensated_sets(model, ident, zero_offsets)
    maps = residual_maps(model, ik, sets)
    t1 = time.perf_counter()
    stats, limited = {}, {}
    for k, m in enumerate(maps.R):  # method by method: a map met before gives its stored statistics
        sub = _progress_part(progress, k, len(maps.R))
        flat = (_monte_carlo_residual(maps.R[m], maps.R["none"], sets[m], model.sigmas, samples, seed, sub)
                if method == "mc" else exact_stats(maps.R[m], model.sigmas))
        # exact: cheap, and a like-for-like sigma_R (the discount changes only the angular part)
        flat["sigma_R_cut"] = exact_norm_stats(twist_covariance(maps.roll_discounted(m), model.sigmas)[..., :3, :3])
        stats[m] = {name: {key: g.fill(vals) for key, vals in d.items()} for name, d in flat.items()}
        limited[m] = g.fill(stroke_exceedance(model, ik, maps.D[m])) == 1.0
    return CompensationResult(workspace=workspace, method=method, samples=samples if method == "mc" else None,
                              grid=g, stats=stats, stroke_limited=limited,
                              timings={"maps_s": t1 - t0, "statistics_s": time.perf_counter() - t1})


VANISHING = 1e-12
"""A residual map whose entries are all below this times the largest uncompensated entry is
zero but for round-off (the whole machine at a regular pose)."""


def _monte_carlo_residual(R: np.ndarray, J: np.ndarray, compensated: np.ndarray, sigmas, samples: int, seed: int,
                          progress: Callable[[int, int], None] | None) -> dict[str, dict[str, np.ndarray]]:
    """Monte Carlo statistics of a residual map (P, 6, n) of the ``compensated`` errors (n,) bool;
    at the poses where it vanishes (``VANISHING``) every statistic is 0 without sampling its
    round-off.  The statistics of a pose do not depend on the other poses, so the others are
    those of :func:`monte_carlo`.

    The compensated errors' columns of a residual ``(I - A A^+) J`` span the complement of the
    actuator directions: rank 1 of 6 (0 with the free spindle roll), so after rotating each
    twist part onto it (:func:`concentrate_columns`) one row of each part uses them and the
    others only the uncompensated columns; the products cost that much less."""
    zero = np.abs(R).max(axis=(-2, -1)) <= VANISHING * np.abs(J).max()
    if not zero.any():
        return _monte_carlo_concentrated(R, J, compensated, sigmas, samples, seed, progress)
    keys = ("mean", "rms", "p", "max", "sem")
    out = {name: {k: np.zeros(len(R)) for k in keys} for name in ("sigma_T", "sigma_R")}
    if not zero.all():
        part = _monte_carlo_concentrated(R[~zero], J, compensated, sigmas, samples, seed, progress)
        for name, d in part.items():
            for k, v in d.items():
                out[name][k][~zero] = v
    elif progress is not None:
        progress(len(R), len(R))
    return out


def _monte_carlo_concentrated(R: np.ndarray, J: np.ndarray, compensated: np.ndarray, sigmas, samples: int,
                              seed: int, progress: Callable[[int, int], None] | None
                              ) -> dict[str, dict[str, np.ndarray]]:
    """:func:`monte_carlo` of the residual maps R (P, 6, n) rotated by :func:`concentrate_columns`
    (their round-off below ``VANISHING`` times the largest entry of the uncompensated J dropped)."""
    rotated, support = concentrate_columns(R, compensated, VANISHING * np.abs(J).max())
    return monte_carlo(rotated, sigmas, samples, seed, progress=progress, support=support)


def _progress_part(progress: Callable[[int, int], None] | None, k: int, parts: int
                   ) -> Callable[[int, int], None] | None:
    """Progress of part ``k`` of ``parts`` equal parts, reported on the whole."""
    if progress is None:
        return None
    return lambda done, total: progress(k * total + done, parts * total)


def exact_machine_compensation(model: ErrorModel, poses, n_machines: int = 20, seed: int = 1,
                               iterations: int = 3) -> dict:
    """Whole-machine compensation in the exact nonlinear model (not only to first order).

    For ``n_machines`` random machines (``N(0, sigma^2)``) at each pose: the exact terminal
    error; after the first-order correction ``dd = -A^+ t`` (with the free spindle roll);
    and after ``iterations`` Newton steps on the exact residual.  The roll about the spindle
    axis is discounted.  Returns the largest sigma_T (um) and sigma_R (deg) of each stage.
    """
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
    pinv = weighted_pinv(np.concatenate([A, s_w], axis=-1), w)  # (N, 6, 6)

    def measure(t):
        t = discount_spindle_roll(t[..., None], spindle)[..., 0]
        return (float(np.linalg.norm(t[:, 3:], axis=1).max() * 1e6),
                float(np.degrees(np.linalg.norm(t[:, :3], axis=1).max())))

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
    return 2.0 * normal_sf(margin / np.maximum(sd, 1e-300))
