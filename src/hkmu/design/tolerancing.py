r"""Tolerance design: sensitivities, least-cost allocation for an accuracy spec, the paper's numbers.

The paper sorts the source errors into compensable and noncompensable ones and stops
there; this module says *which* tolerances to choose.

The model
---------
A tolerance ``t_k`` (full width, SI) gives the error ``delta_k ~ N(0, sigma_k^2)``,
``sigma_k = t_k * sigma_fraction`` (1/6), independently.  At a pose the tool's error twist
left over *after* compensation or calibration is Gaussian with covariance

.. math:: C(v) = \sum_k v_k\, G_k G_k^T,\qquad v_k = \sigma_k^2,

where ``G`` is the error map ``J`` (nothing removed) or the residual map ``R`` of a
compensation method (:func:`hkmu.statistics.compensation.residual_maps`).  So ``E sigma_T^2 = tr C_T`` is
linear in ``v``, and every statistic of the composite indices (Eq 25) comes from the
eigenvalues of the 3 x 3 blocks of ``C`` (:func:`hkmu.statistics.accuracy.exact_norm_stats`).  After
calibration the covariance is ``M P(v) M^T`` with the posterior ``P(v)`` of a campaign, which
is not linear in ``v`` (:class:`CalibrationErrorMap`).

Sensitivities (:func:`sensitivities`) are exact derivatives of those statistics: a
perturbation of ``C`` moves its eigenvalues by ``d lambda_i = q_i^T dC q_i``, and the mean and
the percentile of ``exact_norm_stats`` are explicit (mean) or implicit (percentile) functions
of the eigenvalues on the same quadrature rule, so their derivatives follow in closed form
(:func:`norm_stat_gradient`).  All three statistics (mean, percentile, RMS) are
1-homogeneous in the tolerances, so the *elasticities* ``(t_k / S) dS/dt_k`` add up to 1:
they are each error's share of the statistic.

Allocation (:func:`allocate`) minimises ``sum_k c_k(t_k)`` subject to the statistic being at
most the spec at every pose of both study grids, within per-error bounds.  The costs
``a + b/t`` (reciprocal) and ``a exp(-b t)`` (exponential) are convex in ``t``.  The
per-pose mean ``E|x| = 2 sqrt(2/pi) mean_u |diag(u . G_k) sigma|`` is a mean of norms of
``sigma``, hence convex in the tolerances; the RMS is a norm; the 99.73th percentile is
1-homogeneous and convex on every segment we have sampled (the tests check random
segments).  The problem is therefore solved in the tolerances themselves, on the stated
statistic, by SLSQP with analytic gradients over an active set of poses that grows until no
pose of the grids violates the spec; the result is checked by a KKT certificate
(:func:`kkt_check`) and by Monte Carlo (:func:`design_tolerances`).

Costs
-----
Five classes, each with a reference tolerance ``t_ref`` (the precision the shipped machine
file assumes), a weight ``w`` (cost of a feature at its reference precision, relative to a
head joint feature) and bounds (tightest manufacturable, loosest sensible).  Reciprocal cost
``w + w t_ref / t`` (the precision-dependent part equals the fixed part at ``t_ref``);
exponential cost ``a exp(-b t)`` with the same value and slope at ``t_ref``
(``a = 2 w e^{1/2}``, ``b = 1 / (2 t_ref)``).  The numbers are engineering choices, not
measured costs; override them in a ``--bounds`` TOML file (:func:`load_costs`).

================== ================================================ ========= ===== =================
class              errors                                            t_ref     w     bounds
================== ================================================ ========= ===== =================
joint_position     translations of the head's joint frames           50 um     1     5 um .. 200 um
joint_orientation  rotations of the head's joint frames              0.05 deg  1     0.005 .. 0.2 deg
gantry_straightness translations of the gantry frames (straightness) 20 um     2     3 um .. 100 um
gantry_angle       rotations of the gantry frames (pitch, yaw, roll) 0.02 deg  2     0.002 .. 0.1 deg
zero_offset        actuator zero offsets (homing, calibration)       20 um     0.2   1 um .. 100 um
================== ================================================ ========= ===== =================

Where they come from: the references are the shipped machine file's tolerances; 5 um and
0.005 deg are what jig boring / grinding and careful assembly of bearing seats of this size
reach; 3 um and 0.002 deg per guideway are precision-grade linear guides over a 0.2 m stroke;
1 um is an encoder's homing repeatability; the loosest values are those beyond which a
machine of this class is no longer sensibly built.  Gantry features weigh 2 (long ground or
scraped guideways, laser alignment), zero offsets 0.2 (a setting found by calibration, not a
machined feature).
"""

from __future__ import annotations

import math
import time
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hkmu import paper
from hkmu.core import distributions
from hkmu.core.choices import AFTER, COMPENSATION_METHODS, COST_MODELS, GROUPINGS, STATISTICS
from hkmu.core.exceptions import DataFileError, UsageError
from hkmu.core.linalg import single_threaded_blas
from hkmu.core.screws import ANGULAR, LINEAR
from hkmu.design.drawing import RULE as DRAWING_RULE
from hkmu.design.drawing import drawing_values
from hkmu.statistics.accuracy import (
    PERCENTILE,
    SAMPLE_BLOCK,
    OrderStatistic,
    chi3_pdf,
    exact_norm_stats,
    largest_estimate,
    monte_carlo,
    norm_mean,
    norm_mean_gradient,
    sphere_rule,
    study_grid,
)

_U2, _W = sphere_rule()  # the quadrature of exact_norm_stats, differentiated here

INDICES = ("sigma_T", "sigma_R")
"""The composite error indices of Eq 25: tool-point position (m) and tool orientation (rad)."""
P_KEY = f"p{PERCENTILE:g}"
"""Name of the high percentile statistic (``p99.73``)."""
SCOPES = ("orientation", "position", "both")
"""The study grids, and both pooled."""
WORKSPACES = ("orientation", "position")
SPEC_RTOL = 1e-9
"""Relative excess over a spec within which a design meets it: the allocation's active set
counts a pose as violated above it, and the Monte Carlo check stops tightening below it (a
further round would only chase the solver's round-off)."""
_STAT_KEY = {"mean": "mean", P_KEY: "p", "rms": "rms"}  # keys of exact_norm_stats / monte_carlo
_SQRT_2_PI = math.sqrt(2.0 / math.pi)
_DEG = math.pi / 180.0


# ---------------------------------------------------------------------------------------
# The tool's error after compensation or calibration
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class ToolErrorMap:
    """The tool's error twist as a function of the error variances, at the poses of both study grids.

    The covariance is ``C(v) = sum_k v_k G_k G_k^T``: for the linear cases (nothing removed,
    compensation) ``G = M`` does not depend on ``v``.  A calibration map (posterior
    covariance, see :func:`tool_error_map`) overrides :meth:`covariance` and :meth:`columns`.

    Attributes
    ----------
    after : str            ``none``, ``compensation`` or ``calibration``.
    method : str or None   the compensation method.
    M : ndarray (P, 6, n)  rows (omega, v) at the tool point per unit error.
    workspace : ndarray (P,) of int   0 orientation grid, 1 position grid.
    poses : ndarray (P, 5)  (psi, theta, x0, y0, z0), rad and m.
    grids : tuple of :class:`~hkmu.statistics.accuracy.Grid`   the two grids (for maps of the results).
    """

    after: str
    method: str | None
    M: np.ndarray
    workspace: np.ndarray
    poses: np.ndarray
    grids: tuple

    homogeneous = True
    """Whether every statistic is 1-homogeneous in the tolerances (a map linear in the variances)."""
    sampled_as_is = True
    """Whether :meth:`monte_carlo` samples ``M`` itself with the sigmas (the check may then drop poses
    block by block, :func:`hkmu.statistics.accuracy.largest_estimate`)."""

    @property
    def n_poses(self) -> int:
        return self.M.shape[0]

    def covariance(self, v, rows=None) -> np.ndarray:
        """``C`` (P, 6, 6) for variances ``v`` (n,), SI; ``rows`` selects poses."""
        M = self.M if rows is None else self.M[rows]
        return (M * np.asarray(v, float)) @ np.swapaxes(M, -1, -2)

    def columns(self, v, rows=None) -> np.ndarray:
        """``G`` (P, 6, n) with ``dC/dv_k = G_k G_k^T``."""
        return self.M if rows is None else self.M[rows]

    def scope_masks(self) -> dict[str, np.ndarray]:
        """Boolean masks (P,) of the poses of each scope (orientation, position, both)."""
        return {"orientation": self.workspace == 0, "position": self.workspace == 1,
                "both": np.ones(self.n_poses, bool)}

    def monte_carlo(self, sigmas, samples: int, seed: int = 0, progress=None, rows=None, indices=INDICES) -> dict:
        """Monte Carlo statistics (:func:`hkmu.statistics.accuracy.monte_carlo`) of the linear map over built machines.

        Workspace by workspace, on the same machines: a pose's statistics do not depend on the
        other poses (bit for bit), and the maps are those of the accuracy study's grids, whose
        results :func:`hkmu.statistics.accuracy.monte_carlo` keeps (the shipped tolerances are not sampled
        twice).  ``rows`` (indices): only those poses, NaN at the others.  ``indices``: only those
        of ``sigma_T``, ``sigma_R`` (only their rows of the maps multiplied; the same floats).
        """
        return self._per_workspace(lambda M, sub: monte_carlo(M, sigmas, samples, seed, progress=sub, indices=indices),
                                   self.M, progress, rows, indices)

    def _per_workspace(self, run, M, progress, rows, indices=INDICES) -> dict:
        """``run(M[part], progress)`` for each workspace's part of ``rows`` (default all), gathered into (P,)
        arrays of each of ``indices``."""
        selected = np.arange(self.n_poses) if rows is None else np.asarray(rows, dtype=int)
        parts = [selected[self.workspace[selected] == k] for k in range(len(WORKSPACES))]
        parts = [part for part in parts if part.size]
        results = [run(M[part], None if progress is None else _progress_share(progress, parts, k))
                   for k, part in enumerate(parts)]
        out: dict = {name: {} for name in indices}
        for name in indices:
            for key in (results[0][name] if results else ()):
                vals = np.full(self.n_poses, np.nan)
                for part, res in zip(parts, results, strict=True):
                    vals[part] = res[name][key]
                out[name][key] = vals
        return out


def _progress_share(progress, parts: list, k: int):
    """``progress(done, total)`` of part ``k`` of ``parts`` (index arrays), reported on the whole."""
    before, total = sum(len(p) for p in parts[:k]), sum(len(p) for p in parts)
    return lambda done, _n: progress(before + done, total)


def _ident(model):
    from hkmu.statistics.identification import modified_projection_method, projection_method

    proj = projection_method(model)
    return {"projection": proj, "modified": modified_projection_method(model, projection=proj)}


def _study_poses(model, n: int):
    grids = tuple(study_grid(model.machine, ws, n) for ws in WORKSPACES)
    poses = np.concatenate([g.poses[g.reachable] for g in grids])
    workspace = np.concatenate([np.full(int(g.reachable.sum()), k) for k, g in enumerate(grids)])
    if len(poses) == 0:
        raise UsageError(model.machine.source, "study grids", "no pose of either study grid is reachable")
    return grids, poses, workspace


def tool_error_map(model, after: str = "none", method: str | None = None, n: int = 21, ident=None) -> ToolErrorMap:
    """The tool's error map at the reachable poses of both study grids (unreachable poses are left out).

    Parameters
    ----------
    model : ErrorModel
    after : {"none", "compensation", "calibration"}
        ``none``: ``G = J``; ``compensation``: the residual map of ``method``'s compensated set
        (actuator zero offsets counted as calibrated, as in ``hkmu compensate``);
        ``calibration``: the error left after calibrating with a planned campaign and correcting
        with the estimate (:func:`calibration_map`).
    method : {"projection", "modified", "machine"}
        Compensation method (default ``modified``).
    n : int
        Grid points per axis (the paper's 21).
    ident : dict, optional
        ``{"projection": ..., "modified": ...}`` identification results (computed if omitted).

    Raises
    ------
    UsageError
        For unknown names.
    """
    from hkmu.statistics.compensation import compensated_sets

    if after not in AFTER:
        raise UsageError("--after", f"must be one of {', '.join(AFTER)}, got {after!r}")
    if after == "calibration":
        return calibration_map(model, n)
    if after == "none":
        return compensation_maps(model, {}, n)["none"]
    method = method or "modified"
    if method not in COMPENSATION_METHODS:
        raise UsageError("--method", f"must be one of {', '.join(COMPENSATION_METHODS)}, got {method!r}")
    return compensation_maps(model, {method: compensated_sets(model, ident or _ident(model))[method]}, n)[method]


CALIBRATION_CAMPAIGN = {"n_commands": 40, "kind": "point", "offsets": (0.0, 0.1), "noise_m": 5e-6}
"""The campaign of ``--after calibration``: the main case of the calibration study (issue 12)."""


@dataclass(frozen=True, eq=False)
class CalibrationErrorMap(ToolErrorMap):
    r"""The tool's error after calibration and correction, as a function of the error variances.

    A machine calibrated from a campaign with information ``F = A^T A`` (``A`` the measurement
    Jacobian over the noise, SI) and the tolerance prior ``V = diag(v)`` has the estimation error
    covariance ``P(v) = (F + V^-1)^-1 = S (S F S + I)^-1 S`` (``S = V^(1/2)``); correcting with the
    estimate leaves the tool with ``M (theta - theta_hat)``, so

    .. math:: C(v) = M P(v) M^T, \qquad \frac{\partial C}{\partial v_k} = G_k G_k^T,\quad
              G_k = M P e_k / v_k

    (from ``dP/dv_k = P V^-1 e_k e_k^T V^-1 P``).  ``M`` is the error map at the tool point with
    the rotation about the spindle axis left out of its angular rows (the correction does not
    control it and it does not change the cut).  ``C`` is not linear in ``v``: the allocation
    solves it with SLSQP (a local optimum, then checked with the exact statistics and Monte
    Carlo), not with the linearisation that is exact for the linear maps.
    """

    F: np.ndarray | None = None  # (n, n) information of the campaign, SI (always given)
    homogeneous = False  # the measurement noise sets a floor that no tolerance changes
    sampled_as_is = False  # the maps sampled are M L, workspace by workspace

    def _factors(self, v):
        assert self.F is not None
        s = np.sqrt(np.clip(np.asarray(v, float), 1e-300, None))
        K = np.linalg.inv(s[:, None] * self.F * s[None, :] + np.eye(len(s)))
        return s, K

    def posterior(self, v) -> np.ndarray:
        """``P(v)`` (n, n), SI."""
        s, K = self._factors(v)
        return s[:, None] * K * s[None, :]

    def covariance(self, v, rows=None) -> np.ndarray:
        M = self.M if rows is None else self.M[rows]
        return M @ self.posterior(v) @ np.swapaxes(M, -1, -2)

    def columns(self, v, rows=None) -> np.ndarray:
        M = self.M if rows is None else self.M[rows]
        s, K = self._factors(v)
        return M @ (s[:, None] * K / s[None, :])  # M P diag(1/v) = M S K S^-1

    def monte_carlo(self, sigmas, samples: int, seed: int = 0, progress=None, rows=None, indices=INDICES) -> dict:
        """Monte Carlo over calibrated machines: estimation errors drawn from ``N(0, P)``; ``rows`` and
        ``indices`` as :meth:`ToolErrorMap.monte_carlo`."""
        P = self.posterior(np.asarray(sigmas, float) ** 2)
        w, U = np.linalg.eigh(P)
        L = U * np.sqrt(np.clip(w, 0.0, None))
        ones = np.ones(L.shape[1])
        return self._per_workspace(lambda M, sub: monte_carlo(M @ L, ones, samples, seed, progress=sub,
                                                              indices=indices), self.M, progress, rows, indices)


def calibration_map(model, n: int = 21, campaign: dict | None = None) -> CalibrationErrorMap:
    """The tool's error map after calibration (:class:`CalibrationErrorMap`) on both study grids.

    The campaign (default :data:`CALIBRATION_CAMPAIGN`) is planned once, D-optimal under the
    machine's own tolerances (:func:`hkmu.calibration.planning.plan_campaign`); changing the tolerances then
    changes the prior of the fit, not the commands.
    """
    from hkmu.calibration.planning import candidate_blocks, plan_campaign
    from hkmu.geometry.kinematics import inverse_kinematics
    from hkmu.model.errors import ErrorModel

    c = {**CALIBRATION_CAMPAIGN, **(campaign or {})}
    machine = model.machine
    planned = plan_campaign(machine, c["n_commands"], c["kind"], c["offsets"], closure=model.closure,
                            noise_m=c["noise_m"])
    model0 = ErrorModel(machine, model.closure, tool_offset=0.0)
    blocks, _ = candidate_blocks(model0, planned.poses, c["kind"], c["offsets"], noise_m=c["noise_m"])
    A = blocks.reshape(-1, blocks.shape[-1]) / model0.sigmas  # over the noise, per SI error
    grids, poses, workspace = _study_poses(model, n)
    ik = inverse_kinematics(machine, poses, check=False)
    M = model.from_state(ik).J.copy()
    axis = ik.state.R @ machine.spindle_axis
    M[:, :3] -= axis[:, :, None] * np.einsum("pi,pin->pn", axis, M[:, :3])[:, None, :]
    return CalibrationErrorMap("calibration", None, M, workspace, poses, grids, F=A.T @ A)


def compensation_maps(model, sets: dict, n: int = 21) -> dict[str, ToolErrorMap]:
    """``{"none": J, name: residual map of compensating the set}`` on both study grids.

    ``sets`` maps names to boolean masks (n,) of the compensated errors
    (:func:`hkmu.statistics.compensation.residual_maps`; ``machine`` also frees the spindle roll).
    """
    from hkmu.geometry.kinematics import inverse_kinematics
    from hkmu.statistics.compensation import residual_maps

    grids, poses, workspace = _study_poses(model, n)
    ik = inverse_kinematics(model.machine, poses, check=False)
    out = {"none": ToolErrorMap("none", None, model.from_state(ik).J, workspace, poses, grids)}
    if sets:
        maps = residual_maps(model, ik, sets)
        out.update({name: ToolErrorMap("compensation", name, maps.R[name], workspace, poses, grids) for name in sets})
    return out


# ---------------------------------------------------------------------------------------
# Statistics of the indices and their exact gradients
# ---------------------------------------------------------------------------------------


def _check_statistic(statistic: str) -> None:
    if statistic not in STATISTICS:
        raise UsageError("--statistic", f"must be one of {', '.join(STATISTICS)}, got {statistic!r}")


P_OVER_RMS = (2.1722, 3.0)
"""Bounds of ``p99.73 / RMS`` of the norm of a 3-D Gaussian: the isotropic and the one-dimensional
case (Szekely & Bakirov 2003: above ~1.54 times its mean a Gaussian quadratic form is most likely
exceeded when it has one term, least likely when its terms are equal); used to skip poses that
cannot reach a limit."""


def norm_values(C, statistic: str = "mean", threshold=None) -> np.ndarray:
    """The statistic of ``|x|``, ``x ~ N(0, C)``, C (P, 3, 3): the values of
    :func:`hkmu.statistics.accuracy.exact_norm_stats` (the mean and the RMS without the percentile's
    Newton iteration).

    With ``threshold`` (scalar or (P,)) the percentile is computed only where its upper bound
    ``3 RMS`` (:data:`P_OVER_RMS`) exceeds it; elsewhere the bound is returned, so the
    comparison with the threshold and the maximum above it stay exact.
    """
    _check_statistic(statistic)
    C = np.asarray(C, float)
    if statistic == "rms":
        return np.sqrt(np.maximum(np.trace(C, axis1=-2, axis2=-1), 0.0))
    if statistic == "mean":
        return norm_mean(np.linalg.eigvalsh(C))
    if threshold is None:
        return exact_norm_stats(C)["p"]
    upper = P_OVER_RMS[1] * np.sqrt(np.maximum(np.trace(C, axis1=-2, axis2=-1), 0.0))
    need = upper > threshold
    out = upper.copy()
    if need.any():
        out[need] = exact_norm_stats(C[need])["p"]
    return out


def norm_stat_gradient(C, G, statistic: str = "mean") -> tuple[np.ndarray, np.ndarray]:
    r"""A statistic of ``|x|``, ``x ~ N(0, C)``, and its derivatives with respect to the variances.

    ``C = sum_k v_k G_k G_k^T`` (P, 3, 3) with columns ``G`` (P, 3, n).  With the
    eigen-decomposition ``C = Q diag(lambda) Q^T`` and ``b(w)^2 = sum_i lambda_i w_i^2`` on the
    sphere rule of :func:`hkmu.statistics.accuracy.exact_norm_stats` (the mean exactly,
    :func:`hkmu.statistics.accuracy.norm_mean_gradient`):

    .. math::
        \frac{\partial\lambda_i}{\partial v_k} = (q_i\cdot G_k)^2,\qquad
        \frac{\partial E|x|}{\partial\lambda_i} = \sqrt{2/\pi}\;\overline{w_i^2 / b},\qquad
        \frac{\partial r}{\partial\lambda_i} = \frac{r}{2}\,
            \frac{\overline{f_{\chi_3}(r/b)\, w_i^2 / b^3}}{\overline{f_{\chi_3}(r/b) / b}}

    (the percentile ``r`` from the implicit equation ``mean F_chi3(r/b) = p``), and
    ``d RMS / d v_k = |G_k|^2 / (2 RMS)``.  The derivative is that of the quadrature the
    statistic is computed with, so it agrees with finite differences of
    ``exact_norm_stats`` to the rounding of its Newton iteration.  Where the statistic
    vanishes the derivative is reported as 0.

    Parameters
    ----------
    C : ndarray (P, 3, 3)
    G : ndarray (P, 3, n)
    statistic : {"mean", "p99.73", "rms"}

    Returns
    -------
    value : ndarray (P,)   same unit as sqrt(C).
    grad : ndarray (P, n)  d value / d v_k.
    """
    value, Q, dlam = _norm_stat_eigen_gradient(C, statistic)
    A = np.einsum("pij,pik->pjk", Q, G) ** 2  # (P, 3, n): d lambda_j / d v_k
    return value, np.einsum("pj,pjk->pk", dlam, A)


def norm_stat_group_gradient(C, C_groups, statistic: str = "mean") -> tuple[np.ndarray, np.ndarray]:
    r""":func:`norm_stat_gradient` for variances that are equal within groups of errors.

    ``C = sum_g v_g C_g`` with the group covariances ``C_g = sum_{k in g} G_k G_k^T``
    (P, n_groups, 3, 3): ``d lambda_i / d v_g = q_i^T C_g q_i`` (the sum over the group of
    :func:`norm_stat_gradient`'s ``(q_i . G_k)^2``), at a cost that does not grow with the
    number of errors.

    Returns
    -------
    value : ndarray (P,)   same unit as sqrt(C).
    grad : ndarray (P, n_groups)  d value / d v_g.
    """
    value, Q, dlam = _norm_stat_eigen_gradient(C, statistic)
    P, n_groups = C_groups.shape[:2]
    QQ = (Q[:, :, None, :] * Q[:, None, :, :]).reshape(P, 9, 3)  # [p, (i, k), j] = Q_ij Q_kj
    A = C_groups.reshape(P, n_groups, 9) @ QQ  # (P, n_groups, 3): d lambda_j / d v_g = q_j^T C_g q_j
    return value, (A * dlam[:, None, :]).sum(axis=-1)


def _norm_stat_eigen_gradient(C, statistic: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The statistic of ``|x|``, x ~ N(0, C) (P, 3, 3), the eigenvectors Q (P, 3, 3) of C and the
    statistic's derivatives with respect to the eigenvalues (P, 3) (see :func:`norm_stat_gradient`)."""
    _check_statistic(statistic)
    lam, Q = np.linalg.eigh(C)
    lam = np.maximum(lam, 0.0)
    if statistic == "rms":
        value = np.sqrt(lam.sum(-1))
    elif statistic == "mean":
        value = norm_mean(lam)
    else:
        value = exact_norm_stats(C)["p"]
    ok = value > 0
    safe = np.where(ok, value, 1.0)
    if statistic == "rms":
        dlam = np.broadcast_to((0.5 / safe)[:, None], lam.shape)
    elif statistic == "mean":
        dlam = norm_mean_gradient(lam)
    else:
        b = np.maximum(np.sqrt(lam @ _U2.T), 1e-300)  # (P, K): b(w) at the nodes of the sphere rule
        f = chi3_pdf(safe[:, None] / b) * _W
        den = (f / b).sum(-1)
        f_b3 = np.where(f > 0, f / np.maximum(b, 1e-100) ** 3, 0.0)  # f vanishes (x > 40) before b**3 underflows
        dlam = 0.5 * safe[:, None] * (f_b3 @ _U2) / np.where(den > 0, den, 1.0)[:, None]
    return value, Q, np.where(ok[:, None], dlam, 0.0)  # where the statistic vanishes: reported as 0


def index_statistics(tmap: ToolErrorMap, v, statistic: str = "mean", rows=None, grad: bool = True,
                     threshold: dict | None = None, indices=INDICES) -> dict:
    """Per-pose statistic of sigma_T (m) and sigma_R (rad) for variances ``v`` (n,).

    Returns ``{"sigma_T": (value (P,), grad (P, n) or None), "sigma_R": ...}`` with
    ``grad = d value / d v`` (:func:`norm_stat_gradient`); ``rows`` selects poses,
    ``indices`` the indices; ``threshold`` {index: limit} lets :func:`norm_values` skip poses
    that cannot reach it (without gradients only).
    """
    _check_statistic(statistic)
    C = tmap.covariance(v, rows)
    G = tmap.columns(v, rows) if grad else None
    out: dict[str, tuple[np.ndarray, np.ndarray | None]] = {}
    for name, sl in (("sigma_T", LINEAR), ("sigma_R", ANGULAR)):
        if name not in indices:
            continue
        if G is not None:  # grad
            out[name] = norm_stat_gradient(C[:, sl, sl], G[:, sl, :], statistic)
        else:
            out[name] = (norm_values(C[:, sl, sl], statistic, (threshold or {}).get(name)), None)
    return out


def variances(tolerances, sigma_fraction: float) -> np.ndarray:
    """``v = (t * sigma_fraction)^2`` (n,)."""
    return (np.asarray(tolerances, float) * sigma_fraction) ** 2


def to_tolerance_gradient(grad_v, tolerances, sigma_fraction: float) -> np.ndarray:
    """``dS/dt = dS/dv * 2 sigma_fraction^2 t`` (chain rule), batch axes kept."""
    return grad_v * (2.0 * sigma_fraction**2 * np.asarray(tolerances, float))


# ---------------------------------------------------------------------------------------
# Sensitivities
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Sensitivity:
    """Study statistics and their derivatives with respect to every tolerance.

    ``values[scope][index][stat][agg]`` (SI: m or rad) and ``gradients[...]`` (n,) SI
    (d statistic / d tolerance) for scope in :data:`SCOPES`, index ``sigma_T`` /
    ``sigma_R``, stat ``mean`` / ``p99.73`` (per pose) and agg ``avg`` / ``max`` (over the
    grid's reachable poses); ``worst[scope][index][stat]`` the pose of the max (row of the
    map); ``shares[scope][index]`` (n,) each error's share of ``sum E sigma^2`` over the scope.
    """

    after: str
    method: str | None
    errors: tuple
    tolerances: np.ndarray
    sigma_fraction: float
    values: dict
    gradients: dict
    worst: dict
    shares: dict
    poses: np.ndarray

    def elasticity(self, scope: str, index: str, stat: str, agg: str) -> np.ndarray:
        """``(t_k / S) dS/dt_k`` (n,): each error's share of the statistic (they add up to 1)."""
        S = self.values[scope][index][stat][agg]
        g = self.gradients[scope][index][stat][agg]
        return self.tolerances * g / S if S > 0 else np.zeros_like(g)

    def order(self, index: str = "sigma_T", scope: str = "both") -> np.ndarray:
        """Errors ranked by the elasticity of the grid average of the per-pose mean of ``index``."""
        return np.argsort(-self.elasticity(scope, index, "mean", "avg"), kind="stable")

    def to_dict(self, top: int | None = None) -> dict:
        """JSON-ready (``hkmu tolerances --sensitivity --json``): statistics, then one record per error, ranked."""
        stats = {scope: {_user_key(i): {s: {a: _user_value(i, self.values[scope][i][s][a]) for a in ("avg", "max")}
                                         for s in ("mean", P_KEY)} for i in INDICES} for scope in SCOPES}
        records = []
        for rank, k in enumerate(self.order()[:top] if top else self.order(), start=1):
            e = self.errors[k]
            rec = {"rank": rank, "name": e.name, "class": error_class(e), **_tolerance_field(e, self.tolerances[k]),
                   "share": {i: float(self.shares["both"][i][k]) for i in INDICES},
                   "elasticity": {}, "derivative": {}}
            for scope in SCOPES:
                rec["elasticity"][scope] = {
                    i: {s: {a: float(self.elasticity(scope, i, s, a)[k]) for a in ("avg", "max")}
                        for s in ("mean", P_KEY)} for i in INDICES}
                rec["derivative"][scope] = {
                    _user_key(i): {s: {a: _user_derivative(i, e, self.gradients[scope][i][s][a][k])
                                       for a in ("avg", "max")} for s in ("mean", P_KEY)} for i in INDICES}
            records.append(rec)
        return {"after": self.after, "method": self.method, "sigma_fraction": self.sigma_fraction,
                "statistics": stats, "ranked_by": "elasticity of the grid average of the per-pose mean sigma_T "
                                                  "over both grids",
                "units": {"derivative": "statistic (sigma_T_um in um, sigma_R_deg in deg) per um of a length "
                                        "tolerance or per deg of an angle tolerance",
                          "elasticity": "(t/S) dS/dt: the error's share of the statistic, adds up to 1",
                          "share": "the error's share of the summed variance E sigma^2 over both grids"},
                "errors": records}


def _user_key(index: str) -> str:
    return "sigma_T_um" if index == "sigma_T" else "sigma_R_deg"


def _user_value(index: str, x: float) -> float:
    return float(x * 1e6) if index == "sigma_T" else float(math.degrees(x))


def _tolerance_field(e, t: float) -> dict:
    return {"tolerance_deg": math.degrees(t)} if e.unit == "rad" else {"tolerance_um": t * 1e6}


def _user_derivative(index: str, e, g: float) -> float:
    """d statistic / d tolerance from SI to (um or deg) per (um or deg)."""
    num = 1e6 if index == "sigma_T" else 180.0 / math.pi
    den = 1e6 if e.unit == "m" else 180.0 / math.pi
    return float(g * num / den)


def _aggregate(tmap: ToolErrorMap, value, grad, tolerances, f):
    """avg and max over each scope of a per-pose statistic and its tolerance gradient."""
    vals: dict[str, dict[str, float]] = {}
    grads: dict[str, dict[str, np.ndarray]] = {}
    worst: dict[str, int] = {}
    for scope, mask in tmap.scope_masks().items():
        idx = np.flatnonzero(mask)
        if idx.size == 0:
            vals[scope] = {"avg": math.nan, "max": math.nan}
            grads[scope] = {"avg": np.zeros(len(tolerances)), "max": np.zeros(len(tolerances))}
            worst[scope] = -1
            continue
        k = int(idx[np.argmax(value[idx])])
        tied = idx[value[idx] >= value[k] * (1 - 1e-9)]  # e.g. mirror poses of a symmetric machine
        vals[scope] = {"avg": float(value[idx].mean()), "max": float(value[k])}
        grads[scope] = {"avg": to_tolerance_gradient(grad[idx].mean(0), tolerances, f),
                        "max": to_tolerance_gradient(grad[tied].max(0), tolerances, f)}
        worst[scope] = k
    return vals, grads, worst


def sensitivities(model, tmap: ToolErrorMap, tolerances=None) -> Sensitivity:
    """Exact derivatives of the study statistics with respect to every tolerance.

    For each scope (orientation grid, position grid, both), index (sigma_T, sigma_R) and
    per-pose statistic (mean, 99.73th percentile): the average and the maximum over the
    reachable poses and their gradients.  The derivative of the maximum is that of the worst
    pose; where poses tie at the maximum (mirror poses of a symmetric machine) it is the
    one-sided derivative for a larger tolerance, the largest over the tied poses (then the
    elasticities of the maximum add up to more than 1).  Shares: each error's share of the
    summed variance ``E sigma^2``.

    Parameters
    ----------
    model : ErrorModel
        Gives the errors and ``sigma_fraction``.
    tmap : ToolErrorMap
    tolerances : ndarray (n,), optional
        Full widths, SI (default: the machine's).
    """
    t = model.tolerances if tolerances is None else np.asarray(tolerances, float)
    f = model.machine.tolerances.sigma_fraction
    v = variances(t, f)
    values: dict[str, dict[str, dict[str, dict[str, float]]]] = {s: {i: {} for i in INDICES} for s in SCOPES}
    gradients: dict[str, dict[str, dict[str, dict[str, np.ndarray]]]] = {s: {i: {} for i in INDICES} for s in SCOPES}
    worst: dict[str, dict[str, dict[str, int]]] = {s: {i: {} for i in INDICES} for s in SCOPES}
    for stat in ("mean", P_KEY):
        for index, (val, grad) in index_statistics(tmap, v, stat).items():
            vals, grads, w = _aggregate(tmap, val, grad, t, f)
            for scope in SCOPES:
                values[scope][index][stat] = vals[scope]
                gradients[scope][index][stat] = grads[scope]
                worst[scope][index][stat] = w[scope]
    G = tmap.columns(v)
    shares: dict[str, dict[str, np.ndarray]] = {}
    for scope, mask in tmap.scope_masks().items():
        shares[scope] = {}
        for index, sl in (("sigma_T", LINEAR), ("sigma_R", ANGULAR)):
            var = (G[mask][:, sl, :] ** 2).sum((0, 1)) * v
            shares[scope][index] = var / var.sum() if var.sum() > 0 else np.zeros_like(var)
    return Sensitivity(after=tmap.after, method=tmap.method, errors=model.errors, tolerances=t, sigma_fraction=f,
                       values=values, gradients=gradients, worst=worst, shares=shares, poses=tmap.poses)


# ---------------------------------------------------------------------------------------
# Costs and bounds
# ---------------------------------------------------------------------------------------




@dataclass(frozen=True)
class CostClass:
    """Cost parameters of a class of errors (SI): reference tolerance, weight, bounds."""

    reference: float
    weight: float
    tightest: float
    loosest: float

    def parameters(self, model: str) -> tuple[float, float]:
        """``(a, b)`` of the cost ``a + b/t`` or ``a exp(-b t)`` (see the module docstring)."""
        if model == "reciprocal":
            return self.weight, self.weight * self.reference
        return 2.0 * self.weight * math.exp(0.5), 0.5 / self.reference


DEFAULT_CLASSES = {
    "joint_position": CostClass(50e-6, 1.0, 5e-6, 200e-6),
    "joint_orientation": CostClass(0.05 * _DEG, 1.0, 0.005 * _DEG, 0.2 * _DEG),
    "gantry_straightness": CostClass(20e-6, 2.0, 3e-6, 100e-6),
    "gantry_angle": CostClass(0.02 * _DEG, 2.0, 0.002 * _DEG, 0.1 * _DEG),
    "zero_offset": CostClass(20e-6, 0.2, 1e-6, 100e-6),
}
"""Default cost classes (engineering choices; see the module docstring)."""


def error_class(e) -> str:
    """Cost class of a :class:`~hkmu.model.errors.SourceError` (a key of :data:`DEFAULT_CLASSES`)."""
    if e.kind == "zero_offset":
        return "zero_offset"
    if e.module == "serial":
        return "gantry_angle" if e.unit == "rad" else "gantry_straightness"
    return "joint_orientation" if e.unit == "rad" else "joint_position"


@dataclass(frozen=True, eq=False)
class Costs:
    """Per-error costs ``c_k(t_k)`` and bounds, SI (``b`` in cost x m or rad, or 1/m or 1/rad).

    ``reference`` (n,) scales the tolerances for the solver (a tolerance of the order of
    its class's reference precision is ``x ~ 1``).
    """

    model: str
    a: np.ndarray
    b: np.ndarray
    tightest: np.ndarray
    loosest: np.ndarray
    reference: np.ndarray
    classes: tuple
    source: str = "defaults"

    def per_error(self, t) -> np.ndarray:
        """``c_k(t_k)`` (n,); a zero (or subnormal) tolerance costs ``inf`` in the reciprocal model."""
        t = np.asarray(t, float)
        if self.model == "reciprocal":
            with np.errstate(over="ignore"):
                return self.a + np.divide(self.b, t, out=np.full(np.broadcast(self.b, t).shape, np.inf), where=t > 0)
        return self.a * np.exp(-self.b * t)

    def value(self, t) -> float:
        """Total cost ``sum_k c_k(t_k)``."""
        return float(self.per_error(t).sum())

    def gradient(self, t) -> np.ndarray:
        """``dc_k / dt_k`` (n,)."""
        t = np.asarray(t, float)
        if self.model == "reciprocal":
            with np.errstate(over="ignore", under="ignore"):
                return -np.divide(self.b, t**2, out=np.full(np.broadcast(self.b, t).shape, np.inf), where=t > 0)
        return -self.a * self.b * np.exp(-self.b * t)

    def in_variances(self, v, sigma_fraction: float) -> tuple[float, np.ndarray, np.ndarray]:
        """Total cost, gradient and (diagonal) Hessian as functions of the variances ``v = (f t)^2``.

        Reciprocal: ``a + b f v^(-1/2)``; exponential: ``a exp(-(b/f) v^(1/2))``; both convex in ``v``.
        """
        v = np.asarray(v, float)
        r = np.sqrt(v)
        if self.model == "reciprocal":
            bf = self.b * sigma_fraction
            return float((self.a + bf / r).sum()), -0.5 * bf / (v * r), 0.75 * bf / (v * v * r)
        beta = self.b / sigma_fraction
        e = self.a * np.exp(-beta * r)
        return float(e.sum()), -0.5 * beta * e / r, e * (0.25 * beta**2 / v + 0.25 * beta / (v * r))


def default_costs(errors, model: str = "reciprocal") -> Costs:
    """The default per-class costs and bounds for ``errors`` (:data:`DEFAULT_CLASSES`)."""
    entries = [_entry_from_class(DEFAULT_CLASSES[error_class(e)]) for e in errors]
    return _costs_from_entries(errors, entries, model, "defaults")


def _entry_from_class(c: CostClass) -> dict:
    return {"reference": c.reference, "weight": c.weight, "tightest": c.tightest, "loosest": c.loosest,
            "reciprocal": None, "exponential": None}


def _costs_from_entries(errors, entries, model: str, source: str) -> Costs:
    if model not in COST_MODELS:
        raise UsageError("--cost", f"must be one of {', '.join(COST_MODELS)}, got {model!r}")
    ab = []
    for en in entries:
        explicit = en[model]
        ab.append(explicit if explicit is not None else CostClass(en["reference"], en["weight"], en["tightest"],
                                                                    en["loosest"]).parameters(model))
    a, b = np.array(ab, float).T
    return Costs(model=model, a=a, b=b, tightest=np.array([en["tightest"] for en in entries]),
                 loosest=np.array([en["loosest"] for en in entries]),
                 reference=np.array([en["reference"] for en in entries]),
                 classes=tuple(error_class(e) for e in errors), source=source)


_ENTRY_KEYS = ("tightest", "loosest", "reference")


def _number(source: str, where: str, value, *, positive: bool) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
            or (value <= 0 if positive else value < 0):
        raise DataFileError(source, where, f"must be a finite number {'> 0' if positive else '>= 0'}, got {value!r}")
    return float(value)


def _read_entry(source: str, where: str, table, angle: bool, base: dict) -> dict:
    """One ``[classes.X]`` or ``[errors.NAME]`` table over ``base`` (SI)."""
    if not isinstance(table, dict):
        raise DataFileError(source, where, "must be a table")
    unit, to_si = ("deg", _DEG) if angle else ("m", 1.0)
    allowed = {f"{k}_{unit}" for k in _ENTRY_KEYS} | {"weight", "reciprocal", "exponential"}
    out = dict(base)
    for key, val in table.items():
        if key not in allowed:
            raise DataFileError(source, f"{where}.{key}", f"unknown key (allowed: {', '.join(sorted(allowed))})")
        if key in COST_MODELS:
            if not isinstance(val, dict) or set(val) != {"a", "b"}:
                raise DataFileError(source, f"{where}.{key}", "must be a table {a = ..., b = ...}")
            a = _number(source, f"{where}.{key}.a", val["a"], positive=False)
            b = _number(source, f"{where}.{key}.b", val["b"], positive=True)
            # reciprocal b: cost x unit -> cost x SI; exponential b: 1/unit -> 1/SI
            out[key] = (a, b * to_si if key == "reciprocal" else b / to_si)
        elif key == "weight":
            out["weight"] = _number(source, f"{where}.weight", val, positive=False)
        else:
            out[key.rsplit("_", 1)[0]] = _number(source, f"{where}.{key}", val, positive=True) * to_si
    if out["tightest"] > out["loosest"]:
        raise DataFileError(source, where, f"tightest must not exceed loosest ({out['tightest']:g} > {out['loosest']:g}"
                                           f" {'rad' if angle else 'm'})")
    return out


def load_costs(path, errors, model: str = "reciprocal") -> Costs:
    """Costs and bounds from a TOML file over the defaults (``hkmu tolerances --bounds FILE``).

    ::

        [classes.joint_position]           # or joint_orientation, gantry_straightness, gantry_angle, zero_offset
        tightest_m = 5e-6                  # angles: tightest_deg, loosest_deg, reference_deg
        loosest_m = 2e-4
        reference_m = 5e-5                 # with weight, gives a and b as in the module docstring
        weight = 1.0
        reciprocal = { a = 1.0, b = 5e-5 } # or give a and b directly: cost a + b/t (b in cost x m)
        exponential = { a = 3.3, b = 1e4 } # cost a exp(-b t) (b in 1/m, or 1/deg)

        [errors.dpsi_3_1]                  # any error by name, same keys
        tightest_deg = 0.01

    Raises
    ------
    DataFileError
        One line naming the file, the field and what is allowed.
    """
    source = str(path)
    try:
        data = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise DataFileError(source, "no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DataFileError(source, f"cannot read ({getattr(exc, 'strerror', None) or exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise DataFileError(source, f"not valid TOML ({exc})") from None
    for key in data:
        if key not in ("classes", "errors"):
            raise DataFileError(source, key, "unknown table (allowed: classes, errors)")
    classes = {name: _entry_from_class(c) for name, c in DEFAULT_CLASSES.items()}
    for name, table in data.get("classes", {}).items():
        if name not in classes:
            raise DataFileError(source, f"classes.{name}", f"unknown class (allowed: {', '.join(DEFAULT_CLASSES)})")
        classes[name] = _read_entry(source, f"classes.{name}", table, name in ("joint_orientation", "gantry_angle"),
                                    classes[name])
    by_name = {e.name: e for e in errors}
    entries = {e.name: classes[error_class(e)] for e in errors}
    for name, table in data.get("errors", {}).items():
        if name not in by_name:
            raise DataFileError(source, f"errors.{name}", "not an error of this machine (see hkmu errors)")
        entries[name] = _read_entry(source, f"errors.{name}", table, by_name[name].unit == "rad", entries[name])
    return _costs_from_entries(errors, [entries[e.name] for e in errors], model, source)


# ---------------------------------------------------------------------------------------
# Allocation
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Allocation:
    """The least-cost tolerances for a spec, or the best achievable figure when there are none.

    Attributes
    ----------
    tolerances : ndarray (n,)   full widths, SI (the tightest bounds when infeasible).
    cost : float
    feasible : bool
    statistic : str             ``mean``, ``p99.73`` or ``rms``.
    spec : dict                 index -> limit, SI (m, rad); indices without a spec are absent.
    values : dict               index -> (P,) the statistic at every pose of both grids.
    worst : dict                index -> the statistic at the worst pose, SI.
    worst_row : dict            index -> that pose's row.
    at_bound : ndarray (n,)     -1 at the tightest bound, +1 at the loosest, 0 between.
    kkt : dict                  :func:`kkt_check` of the solution (empty when infeasible).
    rounds, iterations : int    active-set rounds and SLSQP iterations.
    message : str
    time_s : float
    """

    tolerances: np.ndarray
    cost: float
    feasible: bool
    statistic: str
    spec: dict
    values: dict
    worst: dict
    worst_row: dict
    at_bound: np.ndarray
    kkt: dict = field(default_factory=dict)
    rounds: int = 0
    iterations: int = 0
    message: str = ""
    time_s: float = 0.0


def _all_values(tmap: ToolErrorMap, t, f: float, statistic: str, spec: dict | None = None) -> dict:
    """The statistic at every pose; with ``spec`` only for its indices, and exact only where it can
    exceed the spec (:func:`norm_values`)."""
    out = index_statistics(tmap, variances(t, f), statistic, grad=False, threshold=spec,
                           indices=INDICES if spec is None else tuple(spec))
    return {i: val for i, (val, _) in out.items()}


def _at_bound(t, costs: Costs, rtol: float = 1e-9) -> np.ndarray:
    return np.where(t <= costs.tightest * (1 + rtol), -1, np.where(t >= costs.loosest * (1 - rtol), 1, 0))


def _finish(tmap, costs, t, f, statistic, spec, feasible, **kw) -> Allocation:
    values = _all_values(tmap, t, f, statistic)
    worst_row = {i: int(np.argmax(values[i])) for i in INDICES}
    return Allocation(tolerances=t, cost=costs.value(t), feasible=feasible, statistic=statistic, spec=spec,
                      values=values, worst={i: float(values[i][worst_row[i]]) for i in INDICES},
                      worst_row=worst_row, at_bound=_at_bound(t, costs), **kw)


class _Constraints:
    """``log spec - log stat_p(t) >= 0`` at selected rows in ``y = log(t / reference)``, cached.

    The gradient of ``log stat_p`` in ``y`` is the vector of elasticities: well scaled whatever
    the units and sizes of the tolerances.
    """

    def __init__(self, tmap, costs, spec, statistic, f, rows):
        self.tmap, self.ref, self.spec, self.stat, self.f = tmap, costs.reference, spec, statistic, f
        self.rows = np.asarray(sorted(rows))
        self._y = None

    def _eval(self, y):
        if self._y is None or not np.array_equal(y, self._y):
            t = self.ref * np.exp(y)
            out = index_statistics(self.tmap, variances(t, self.f), self.stat, rows=self.rows, indices=tuple(self.spec))
            g, J = [], []
            for i, s in self.spec.items():
                val, grad = out[i]
                val = np.maximum(val, 1e-300)
                g.append(math.log(s) - np.log(val))
                J.append(-to_tolerance_gradient(grad, t, self.f) * t / val[:, None])
            self._y, self._g, self._J = y.copy(), np.concatenate(g), np.concatenate(J)
        return self._g, self._J

    def fun(self, y):
        return self._eval(y)[0]

    def jac(self, y):
        return self._eval(y)[1]


def _initial_rows(tmap, t, f, statistic, spec, per_index: int) -> set:
    """The worst poses at ``t`` and, per error, the pose where its column is largest."""
    vals = _all_values(tmap, t, f, statistic, {i: s * P_OVER_RMS[0] / P_OVER_RMS[1] for i, s in spec.items()})
    G = tmap.columns(variances(t, f))
    rows = set()
    for i in spec:
        rows.update(np.argsort(-vals[i])[:per_index].tolist())
        sl = LINEAR if i == "sigma_T" else ANGULAR
        norms = (G[:, sl, :] ** 2).sum(1)  # (P, n)
        rows.update(np.argmax(norms, axis=0)[norms.max(0) > 0].tolist())
    return rows


def _solve_rows(costs, cons: _Constraints, y0, lo, hi, maxiter: int):
    ref = costs.reference
    scale = max(costs.value(ref * np.exp(y0)), 1e-300)

    def objective(y):
        t = ref * np.exp(y)
        return costs.value(t) / scale, costs.gradient(t) * t / scale

    from scipy.optimize import minimize  # here: scipy.optimize costs every hkmu command 0.3 s to import

    return minimize(objective, y0, jac=True, method="SLSQP", bounds=list(zip(lo, hi, strict=True)),
                    constraints=[{"type": "ineq", "fun": cons.fun, "jac": cons.jac}],
                    options={"maxiter": maxiter, "ftol": 1e-14})


def _cholesky(H):
    """Cholesky factor of a symmetric positive (semi)definite matrix, with the smallest diagonal
    shift that round-off needs (the reduced KKT matrices mix scales of 1e12 near the end)."""
    from scipy.linalg import LinAlgError, cho_factor

    shift = 0.0
    scale = float(np.abs(H).max())
    while True:
        try:
            return cho_factor(H + shift * np.eye(len(H)) if shift else H)
        except LinAlgError:
            shift = max(10 * shift, 1e-15 * scale)


def _max_step(pairs) -> float:
    """Largest step in [0, 1] keeping every ``value + step * direction`` >= 0."""
    alpha = 1.0
    for val, d in pairs:
        neg = d < 0
        if neg.any():
            alpha = min(alpha, float(np.min(-val[neg] / d[neg])))
    return alpha


def _newton_direction(factor, A, rd, rp, point, comp):
    """Newton direction of the perturbed KKT system for complementarity residuals ``comp``.

    ``point = (x, s, z, sl, zl, su, zu)``; ``comp = (cs, cl, cu)`` are ``s z - ...``,
    ``sl zl - ...`` and ``su zu - ...``.  Returns the steps of the seven variables.
    """
    from scipy.linalg import cho_solve

    _, s, z, sl, zl, su, zu = point
    cs, cl, cu = comp
    D = z / s
    dx = cho_solve(factor, -rd + A.T @ (cs / s - D * rp) - cl / sl + cu / su)
    ds = -rp - A @ dx
    return dx, ds, -(cs + z * ds) / s, dx, -(cl + zl * dx) / sl, -dx, -(cu - zu * dx) / su


def _interior_point(fun, A, lo, hi, x0, tol: float = 1e-12, maxiter: int = 200) -> np.ndarray:
    """``min sum_k f_k(x_k)`` subject to ``A x <= 1`` and ``lo <= x <= hi``: a primal-dual interior-point method.

    ``fun(x) -> (value, gradient (n,), diagonal Hessian (n,))`` of a separable convex function;
    ``x0`` inside the box.  Mehrotra predictor-corrector steps on the perturbed KKT
    conditions, reduced to the ``n x n`` system ``(H + A^T D A + D_box) dx = r`` (one Cholesky
    factorisation per step), fraction-to-the-boundary step lengths and backtracking on the KKT
    residual.  The box slacks are variables of their own, so the iterates stay strictly inside
    the box, where ``f`` is defined.
    """
    m, n = A.shape
    x = np.clip(x0, lo + 1e-9 * (hi - lo), hi - 1e-9 * (hi - lo))
    point = (x, np.maximum(1.0 - A @ x, 1e-3), np.ones(m), x - lo, np.ones(n), hi - x, np.ones(n))
    n_comp = m + 2 * n

    def kkt_norm(pt, target):
        x, s, z, sl, zl, su, zu = pt
        parts = (fun(x)[1] + A.T @ z - zl + zu, A @ x + s - 1.0, s * z - target, sl * zl - target, su * zu - target)
        return math.sqrt(sum(float(r @ r) for r in parts))

    alpha = 1.0
    for _ in range(maxiter):
        x, s, z, sl, zl, su, zu = point
        mu = (s @ z + sl @ zl + su @ zu) / n_comp
        g, h = fun(x)[1:]
        rd, rp = g + A.T @ z - zl + zu, A @ x + s - 1.0
        small = np.abs(rd).max() < 100 * tol * max(1.0, np.abs(g).max()) and np.abs(rp).max() < 100 * tol
        if (mu < tol and small) or alpha < 1e-10:  # converged, or stalled at the round-off floor
            break
        H = (A.T * (z / s)) @ A
        H[np.diag_indices(n)] += h + zl / sl + zu / su
        factor = _cholesky(H)
        aff = _newton_direction(factor, A, rd, rp, point, (s * z, sl * zl, su * zu))  # predictor
        pairs = tuple(zip(point[1:], aff[1:], strict=True))
        a_aff = _max_step(pairs)
        mu_aff = sum(float((v + a_aff * d) @ (w + a_aff * e)) for (v, d), (w, e) in
                     zip(pairs[0::2], pairs[1::2], strict=True)) / n_comp
        target = (mu_aff / mu) ** 3 * mu
        step = _newton_direction(factor, A, rd, rp, point, (s * z + aff[1] * aff[2] - target,
                                                             sl * zl + aff[3] * aff[4] - target,
                                                             su * zu + aff[5] * aff[6] - target))  # corrector
        alpha = min(1.0, 0.995 * _max_step(tuple(zip(point[1:], step[1:], strict=True))))
        r0 = kkt_norm(point, target)
        while alpha > 1e-12 and kkt_norm([p + alpha * d for p, d in zip(point, step, strict=True)], target) \
                > (1 - 1e-4 * alpha) * r0:
            alpha *= 0.5
        point = tuple(p + alpha * d for p, d in zip(point, step, strict=True))
    return np.clip(point[0], lo, hi)


def _tangent_rows(tmap, v, f, statistic, spec, vref):
    """Linear constraints in ``x = v / vref`` approximating ``stat_p(v) <= spec`` at every pose, rows ``A x <= 1``.

    ``rms``: ``sum_k |G_pk|^2 v_k <= spec^2`` (exact).  ``mean`` and the percentile: the
    tangent plane at ``v``; with the 1/2-homogeneity ``stat(v) = 2 grad stat(v) . v`` it reads
    ``grad stat_p(v) . v' <= spec - stat_p(v) / 2``.  The mean is concave in ``v`` (a mean of
    square roots of linear forms), so its tangent plane lies inside the feasible set.
    """
    rows = []
    if statistic == "rms":
        C = tmap.columns(v)
        for i, s in spec.items():
            sl = LINEAR if i == "sigma_T" else ANGULAR
            rows.append((C[:, sl, :] ** 2).sum(1) * vref / s**2)
        return np.concatenate(rows)
    for i, (val, grad) in index_statistics(tmap, v, statistic, indices=tuple(spec)).items():
        rhs = np.maximum(spec[i] - 0.5 * val, 1e-6 * spec[i])
        rows.append(grad * vref / rhs[:, None])
    return np.concatenate(rows)


def _solve_mm(tmap, costs, spec, statistic, f, t0, max_outer: int = 40, rtol: float = 1e-10):
    """Successive linearisation in the variances (majorise-minimise for the mean, exact for the RMS).

    Each step minimises the convex separable cost in ``v`` subject to the linear rows of
    :func:`_tangent_rows` at the current point (:func:`_interior_point`), until the cost
    changes by less than ``rtol``.  Returns ``(t, outer iterations)``.
    """
    vref = variances(costs.reference, f)
    lo, hi = variances(costs.tightest, f) / vref, variances(costs.loosest, f) / vref
    x = variances(t0, f) / vref
    scale = max(costs.in_variances(x * vref, f)[0], 1e-300)

    def fun(x):
        val, g, h = costs.in_variances(x * vref, f)
        return val / scale, g * vref / scale, h * vref**2 / scale

    last, outer = math.inf, 0
    while outer < max_outer:
        outer += 1
        A = _tangent_rows(tmap, x * vref, f, statistic, spec, vref)
        x = _interior_point(fun, A, lo, hi, x)
        cost = fun(x)[0]
        if statistic == "rms" or abs(last - cost) <= rtol * cost:
            break
        last = cost
    x = np.where(x <= lo * (1 + 1e-6), lo, np.where(x >= hi * (1 - 1e-6), hi, x))  # the interior point stops
    return np.sqrt(x * vref) / f, outer                                               # a hair inside the box


def _pull_inside(tmap, costs, t, f, statistic, spec) -> np.ndarray:
    """Move ``t`` towards the tightest bounds until every pose meets the spec.

    The statistics are convex in ``t`` and the tightest bounds are feasible, so on the segment
    ``lo + s (t - lo)`` each pose's statistic is at most ``(1 - s) stat(lo) + s stat(t)``: the
    largest ``s`` that keeps that bound within the spec is feasible (checked again).
    """
    lo = costs.tightest
    for _ in range(5):
        b = _all_values(tmap, t, f, statistic, spec)
        over = {i: np.flatnonzero(b[i] > lim) for i, lim in spec.items()}
        if not any(len(r) for r in over.values()):
            return t
        s = 1.0
        for i, rows in over.items():
            if len(rows):
                a = index_statistics(tmap, variances(lo, f), statistic, rows=rows, grad=False, indices=(i,))[i][0]
                s = min(s, float(np.min((spec[i] - a) / (b[i][rows] - a))))
        t = lo + s * (1.0 - 1e-12) * (t - lo)
    return t


SOLVERS = ("auto", "mm", "slsqp")


def _start(tmap, costs, spec, statistic, f) -> np.ndarray:
    """A feasible start: the reference tolerances scaled to the spec, within the bounds (by
    bisection on the scale when the map is not homogeneous)."""
    t = np.clip(costs.reference, costs.tightest, costs.loosest)
    if tmap.homogeneous:
        worst = max(_all_values(tmap, t, f, statistic, spec)[i].max() / s for i, s in spec.items())
        return _pull_inside(tmap, costs, np.clip(t / worst, costs.tightest, costs.loosest), f, statistic, spec)
    scale = uniform_scale(tmap, t, spec, statistic, f) or 1.0
    return _pull_inside(tmap, costs, np.clip(scale * t, costs.tightest, costs.loosest), f, statistic, spec)


def _solve_slsqp(tmap, costs, spec, statistic, f, t0, rows_per_index: int = 40, max_rounds: int = 12,
                 maxiter: int = 500):
    """SLSQP in ``log t`` on an active set of poses grown by the violated ones. Returns ``(t, rounds, iterations)``."""
    ref = costs.reference
    ylo, yhi = np.log(costs.tightest / ref), np.log(costs.loosest / ref)
    y = np.log(t0 / ref)
    rows = _initial_rows(tmap, t0, f, statistic, spec, rows_per_index)
    iterations, rounds = 0, 0
    while rounds < max_rounds:
        rounds += 1
        res = _solve_rows(costs, _Constraints(tmap, costs, spec, statistic, f, rows), y, ylo, yhi, maxiter)
        y, iterations = np.clip(res.x, ylo, yhi), iterations + res.nit
        vals = _all_values(tmap, ref * np.exp(y), f, statistic, spec)
        new = set()
        for i, s in spec.items():
            over = np.flatnonzero(vals[i] > s * (1 + SPEC_RTOL))
            new.update(over[np.argsort(-vals[i][over])][:rows_per_index].tolist())
        if not new - rows:
            break
        rows |= new
    return ref * np.exp(y), rounds, iterations


def allocate(tmap: ToolErrorMap, costs: Costs, spec: dict, statistic: str = "mean", sigma_fraction: float = 1 / 6,
             *, solver: str = "auto") -> Allocation:
    """Least-cost tolerances with the statistic within the spec at every pose of both grids.

    Minimise ``sum_k c_k(t_k)`` subject to ``stat_p(t) <= spec`` for every pose ``p`` and each
    index with a spec, ``tightest <= t <= loosest``.

    * ``solver="mm"``: successive linearisation in the variances (:func:`_solve_mm`), every
      pose of both grids in every step, each step a convex separable problem with linear
      constraints solved by an interior-point method.  Exact in one step for the RMS; for the
      mean (concave in the variances) every step is feasible and cheaper than the last.
    * ``solver="slsqp"``: SLSQP in ``log t`` with analytic gradients on an active set of poses
      (:func:`_solve_slsqp`).
    * ``solver="auto"`` (default): ``mm`` for the mean and the RMS, ``slsqp`` for the
      percentile (which is not concave in the variances: linearised, it converges slowly from
      outside the feasible set).

    Either result is pulled inside the feasible set if the solver's tolerance left it a hair
    outside (:func:`_pull_inside`), then certified by :func:`kkt_check`.

    Parameters
    ----------
    tmap : ToolErrorMap
    costs : Costs
    spec : dict
        ``{"sigma_T": m, "sigma_R": rad}``; a missing or ``None`` index is not constrained.
    statistic : {"mean", "p99.73", "rms"}
        The per-pose statistic the spec limits.
    sigma_fraction : float
        ``sigma = t * sigma_fraction``.

    Returns
    -------
    Allocation
        ``feasible`` is False when even the tightest bounds miss the spec; ``worst`` is then
        the best achievable figure (every statistic is increasing in every tolerance, so the
        tightest bounds minimise all of them at once).
    """

    _check_statistic(statistic)
    if solver not in SOLVERS:
        raise ValueError(f"solver must be one of {', '.join(SOLVERS)}, got {solver!r}")
    if solver == "auto":  # the linearisation needs a map linear in the variances
        solver = "slsqp" if statistic == P_KEY or isinstance(tmap, CalibrationErrorMap) else "mm"
    with single_threaded_blas():  # small dense products: one thread is fastest and steady
        return _allocate(tmap, costs, spec, statistic, sigma_fraction, solver)


def _allocate(tmap, costs, spec, statistic, sigma_fraction, solver) -> Allocation:
    start = time.perf_counter()
    spec = {i: float(s) for i, s in spec.items() if s is not None}
    if not spec:
        raise UsageError("--spec-um", "give a spec: --spec-um and/or --spec-deg")
    f = sigma_fraction
    best = _all_values(tmap, costs.tightest, f, statistic, spec)
    if any(best[i].max() > s for i, s in spec.items()):
        return _finish(tmap, costs, costs.tightest.copy(), f, statistic, spec, False,
                       message="the spec cannot be met within the tightest bounds", time_s=time.perf_counter() - start)
    loose = _all_values(tmap, costs.loosest, f, statistic, spec)
    if all(loose[i].max() <= s for i, s in spec.items()):
        t, rounds, iterations, message = costs.loosest.copy(), 0, 0, "the loosest bounds meet the spec"
    elif solver == "mm":
        t, rounds = _solve_mm(tmap, costs, spec, statistic, f, _start(tmap, costs, spec, statistic, f))
        iterations, message = rounds, "successive linearisation converged"
    else:
        t, rounds, iterations = _solve_slsqp(tmap, costs, spec, statistic, f, _start(tmap, costs, spec, statistic, f))
        message = "SLSQP on the active set"
    t = _pull_inside(tmap, costs, t, f, statistic, spec)
    alloc = _finish(tmap, costs, t, f, statistic, spec, True, rounds=rounds, iterations=iterations, message=message,
                    time_s=time.perf_counter() - start)
    return _with_kkt(tmap, costs, alloc, f)


def _with_kkt(tmap, costs, alloc: Allocation, f: float) -> Allocation:
    from dataclasses import replace

    return replace(alloc, kkt=kkt_check(tmap, costs, alloc, f))


def kkt_check(tmap: ToolErrorMap, costs: Costs, alloc: Allocation, sigma_fraction: float,
              active_rtol: float = 1e-6) -> dict:
    r"""First-order optimality certificate of an allocation (Karush-Kuhn-Tucker).

    With the constraints ``stat_p(t)/spec - 1 <= 0`` active within ``active_rtol`` and the
    bounds met, find multipliers ``lambda, mu >= 0`` (non-negative least squares) with

    .. math:: \nabla c + \sum_p \lambda_p \nabla(\mathrm{stat}_p/\mathrm{spec}) - \mu_{lo} + \mu_{hi} = 0

    in the variables ``y = log t`` (gradients times ``t``: each term is an elasticity, well
    scaled).  A small relative residual means no small feasible step lowers the cost (the
    problem is convex, so the point is the global optimum).

    Returns
    -------
    dict
        ``residual`` (relative to ``|grad c|``), ``active`` {index: rows}, ``multipliers``
        {index: (m,)} (cost per unit of the normalised constraint), ``marginal_cost``
        {index: cost saved per SI unit the spec is relaxed}, ``n_tightest``, ``n_loosest``.
    """
    t = alloc.tolerances
    gc = costs.gradient(t) * t
    v = variances(t, sigma_fraction)
    cols, active = [], {}
    for i, s in alloc.spec.items():
        rows = np.flatnonzero(alloc.values[i] >= s * (1 - active_rtol))
        active[i] = rows
        if rows.size:
            _, grad = index_statistics(tmap, v, alloc.statistic, rows=rows, indices=(i,))[i]
            cols.append((to_tolerance_gradient(grad, t, sigma_fraction) * t / s).T)
    at = _at_bound(t, costs)
    eye = np.eye(len(t))
    cols += [-eye[:, at == -1], eye[:, at == 1]]
    A = np.concatenate(cols, axis=1) if cols else np.zeros((len(t), 0))
    from scipy.optimize import nnls  # here: see _solve_rows

    y, _ = nnls(A, -gc, maxiter=50 * max(A.shape[1], 1)) if A.shape[1] else (np.zeros(0), 0.0)
    residual = float(np.linalg.norm(A @ y + gc) / max(float(np.linalg.norm(gc)), 1e-300))
    mult, k = {}, 0
    for i in alloc.spec:
        m = len(active[i])
        mult[i] = y[k:k + m]
        k += m
    return {"residual": residual, "active": active, "multipliers": mult,
            "marginal_cost": {i: float(mult[i].sum() / alloc.spec[i]) for i in alloc.spec},
            "n_tightest": int((at == -1).sum()), "n_loosest": int((at == 1).sum())}


def uniform_scale(tmap: ToolErrorMap, tolerances, spec: dict, statistic: str = "mean",
                  sigma_fraction: float = 1 / 6) -> float | None:
    """The largest ``s`` with ``s * tolerances`` within the spec at every pose (the cheapest uniform scaling).

    For a map linear in the variances every statistic is 1-homogeneous in the tolerances, so
    ``s = min_index spec / worst``; otherwise (after calibration) ``s`` is found by bisection,
    the statistics being increasing in ``s`` (0 when no scale meets the spec).  ``None`` when
    the tolerances have no effect (any scale meets the spec).
    """
    vals = _all_values(tmap, tolerances, sigma_fraction, statistic)
    ratio = max(vals[i].max() / s for i, s in spec.items() if s is not None)
    if ratio <= 0:
        return None
    if tmap.homogeneous:
        return 1.0 / ratio
    return _bisect_scale(tmap, np.asarray(tolerances, float), spec, statistic, sigma_fraction, 1.0 / ratio)


def _bisect_scale(tmap, t, spec, statistic, f, s0, rtol: float = 1e-9) -> float:
    """The largest ``s`` with ``s t`` within the spec, for statistics increasing in ``s``."""
    def over(s):
        vals = _all_values(tmap, s * t, f, statistic, spec)
        return max(vals[i].max() / lim for i, lim in spec.items()) > 1.0

    lo, hi = s0, s0
    while over(lo):
        lo /= 2.0
        if lo < 1e-12 * s0:
            return 0.0
    while not over(hi):
        hi *= 2.0
        if hi > 1e12 * s0:
            return hi
    while hi - lo > rtol * hi:
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if over(mid) else (mid, hi)
    return lo


# ---------------------------------------------------------------------------------------
# A tolerance design: allocation, Monte Carlo check, comparison with uniform scaling
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class ToleranceDesign:
    """An allocation checked by Monte Carlo, next to the cheapest uniform scaling of the machine's tolerances.

    Attributes
    ----------
    allocation : Allocation       the final allocation (solved for ``target``).
    spec, target : dict           the spec and the (possibly tightened) limits it was solved for, SI.
    shipped : ndarray (n,)        the machine's tolerances, SI.
    uniform_scale, uniform_cost   the largest ``s`` with ``s * shipped`` within the spec (exact and Monte
                                  Carlo) and its cost; ``None`` when the tolerances have no effect (the
                                  cost also when it is infinite: a zero tolerance, reciprocal costs).
    uniform_within_bounds : bool  whether ``s * shipped`` lies within the bounds.
    monte_carlo : dict or None    ``samples``, ``seed``, ``worst`` and ``uniform_worst`` {index: SI} at the
                                  final designs, ``rounds`` of tightening, ``poses_sampled`` {run: count}
                                  of the ``poses`` (only those that can hold the largest estimate,
                                  :func:`mc_candidate_rows`; for the mean and the RMS some of them are
                                  dropped before any sample, :func:`_mc_worst`).
    """

    allocation: Allocation
    errors: tuple
    costs: Costs
    sigma_fraction: float
    tmap: ToolErrorMap
    spec: dict
    target: dict
    shipped: np.ndarray
    uniform_scale: float | None
    uniform_cost: float | None
    uniform_within_bounds: bool
    monte_carlo: dict | None
    timings: dict = field(default_factory=dict)

    @property
    def feasible(self) -> bool:
        mc_ok = self.monte_carlo is None or all(self.monte_carlo["worst"][i] <= s * (1 + SPEC_RTOL)
                                                 for i, s in self.spec.items())
        return self.allocation.feasible and mc_ok

    @property
    def saving(self) -> float | None:
        """``1 - cost / uniform_cost`` (the allocation's saving against uniform scaling)."""
        if self.uniform_cost is None or not self.feasible:
            return None
        return 1.0 - self.allocation.cost / self.uniform_cost

    def uniform_values(self) -> dict | None:
        """The statistic at every pose for the uniform scaling, {index: (P,)} SI (None without one)."""
        if self.uniform_scale is None:
            return None
        return _all_values(self.tmap, self.uniform_scale * self.shipped, self.sigma_fraction,
                           self.allocation.statistic)

    def ratios(self) -> np.ndarray:
        """Allocated / the machine's tolerance (n,); NaN where that is not a finite number (a machine's
        tolerance of 0, or so small that the ratio overflows)."""
        with np.errstate(over="ignore"):
            ratio = np.divide(self.allocation.tolerances, self.shipped, out=np.full(len(self.shipped), np.nan),
                              where=self.shipped > 0)
        return np.where(np.isfinite(ratio), ratio, np.nan)

    def rows(self) -> list[dict]:
        """One row per error: shipped and allocated tolerance (um or deg), ratio, bound, cost."""
        a = self.allocation
        per = self.costs.per_error(a.tolerances)
        ratio = self.ratios()
        drawn = drawing_values(a.tolerances, self.errors) if self.feasible else a.tolerances
        out = []
        for k, e in enumerate(self.errors):
            conv = math.degrees if e.unit == "rad" else (lambda x: x * 1e6)
            out.append({"name": e.name, "class": self.costs.classes[k], "unit": "deg" if e.unit == "rad" else "um",
                        "shipped": conv(self.shipped[k]), "allocated": conv(a.tolerances[k]),
                        "drawing": conv(drawn[k]),
                        "ratio": _finite_or_none(ratio[k]),
                        "bound": {-1: "tightest", 1: "loosest"}.get(int(a.at_bound[k]), ""), "cost": float(per[k])})
        return out

    def to_dict(self) -> dict:
        """JSON-ready (the output contract of ``hkmu tolerances --spec-um ... --json``)."""
        a = self.allocation
        worst_pose = {}
        for i in INDICES:
            p = self.tmap.poses[a.worst_row[i]]
            worst_pose[_user_key(i)] = {"workspace": WORKSPACES[int(self.tmap.workspace[a.worst_row[i]])],
                                        "psi_deg": math.degrees(p[0]), "theta_deg": math.degrees(p[1]),
                                        "x_m": float(p[2]), "y_m": float(p[3]), "z_m": float(p[4])}
        mc = None
        if self.monte_carlo is not None:
            m = self.monte_carlo
            mc = {"samples": m["samples"], "seed": m["seed"], "rounds": m["rounds"],
                  "worst": {_user_key(i): _user_value(i, v) for i, v in m["worst"].items()},
                  "uniform_worst": {_user_key(i): _user_value(i, v) for i, v in m["uniform_worst"].items()},
                  "poses_sampled": dict(m["poses_sampled"]), "poses": m["poses"]}
        return {
            "spec": {_user_key(i): (_user_value(i, self.spec[i]) if i in self.spec else None) for i in INDICES},
            "target": {_user_key(i): _user_value(i, s) for i, s in self.target.items()},
            "statistic": a.statistic, "after": self.tmap.after, "method": self.tmap.method,
            "cost_model": self.costs.model, "bounds": self.costs.source, "sigma_fraction": self.sigma_fraction,
            "feasible": self.feasible,
            "tolerances": {e.name: (math.degrees(t) if e.unit == "rad" else float(t))
                           for e, t in zip(self.errors, a.tolerances, strict=True)},
            "cost": a.cost, "uniform_cost": self.uniform_cost, "uniform_scale": self.uniform_scale,
            "uniform_within_bounds": self.uniform_within_bounds,
            "saving_pct": None if self.saving is None else 100.0 * self.saving,
            "shipped_cost": _finite_or_none(self.costs.value(self.shipped)),
            "worst": {_user_key(i): _user_value(i, a.worst[i]) for i in INDICES},
            "worst_pose": worst_pose,
            "binding": {e.name: {-1: "tightest", 1: "loosest"}[int(b)]
                        for e, b in zip(self.errors, a.at_bound, strict=True) if b},
            "kkt": {"residual": a.kkt.get("residual"),
                    "active_poses": {i: int(len(r)) for i, r in a.kkt.get("active", {}).items()},
                    "marginal_cost": {("per_um" if i == "sigma_T" else "per_deg"):
                                      v * (1e-6 if i == "sigma_T" else _DEG)
                                      for i, v in a.kkt.get("marginal_cost", {}).items()}},
            "monte_carlo": mc, "message": a.message, "timings_s": dict(self.timings),
            "poses": {"orientation": int((self.tmap.workspace == 0).sum()),
                      "position": int((self.tmap.workspace == 1).sum())},
            "errors": self.rows(),
            "drawing": self._drawing(),
            "cost_unit": COST_UNIT,
        }

    def _drawing(self) -> dict | None:
        """The drawing values (:mod:`hkmu.design.drawing`): cost, worst statistics (um, deg) over every pose
        of the grids, whether they meet the spec, how many are below their class's tightest bound."""
        if not self.feasible:
            return None
        a = self.allocation
        td = drawing_values(a.tolerances, self.errors)
        values = _all_values(self.tmap, td, self.sigma_fraction, a.statistic)
        worst = {i: float(np.max(values[i])) for i in INDICES}
        meets = all(worst[i] <= s * (1 + SPEC_RTOL) for i, s in self.spec.items() if s is not None)
        return {"rule": DRAWING_RULE, "cost": float(self.costs.value(td)),
                "worst": {_user_key(i): _user_value(i, worst[i]) for i in INDICES}, "meets_spec": bool(meets),
                "below_tightest": int(np.sum(td < self.costs.tightest * (1 - 1e-12)))}


COST_UNIT = ("relative units: an error's cost is w (1 + t_ref / t) with its class's weight w and reference t_ref "
             "(reciprocal model; exponential: 2 w e^(1/2 - t / (2 t_ref))), so an error at its class's reference "
             "tolerance costs 2 w")
"""What the tolerance cost's numbers are (the output says it)."""


MC_SCREEN_EPS = 1e-15
"""Probability, per pose and side, that a Monte Carlo estimate falls outside the interval of
:func:`mc_estimate_bounds` (a pose the screening of :func:`_mc_worst` skips could hold the
largest estimate with a probability below ``2 x poses x`` this)."""
MC_SCREEN_MIN_SAMPLES = 1000
"""Fewer machines than this: every pose is sampled (the intervals would cover nearly everything)."""


def mc_estimate_bounds(C, statistic: str, samples: int, eps: float = MC_SCREEN_EPS) -> tuple[np.ndarray, np.ndarray]:
    r"""An interval (lo, hi), each (P,), that the Monte Carlo estimate of ``statistic`` of ``|x|``,
    x ~ N(0, C) (P, 3, 3), over ``samples`` machines leaves with probability below ``eps`` on each side.

    * ``mean`` and ``rms``: the sample mean of ``|x_i|`` and the sample RMS are
      :math:`\sqrt{\lambda_{max}/N}`-Lipschitz functions of the N standard normal vectors
      behind the samples, so by Gaussian concentration they exceed their expectation by ``t``
      (or fall short of it) with probability at most :math:`e^{-N t^2 / (2\lambda_{max})}`; the
      sample mean's expectation is the exact mean, the sample RMS's lies in
      :math:`[\sqrt{RMS^2 - \lambda_{max}/N}, RMS]` (Poincare's inequality, Jensen's).
    * the percentile (numpy's interpolation between the order statistics ``k_lo``, ``k_hi``):
      it exceeds the exact quantile at level ``1 - q`` only if at least ``N - k_hi`` samples
      do, a binomial tail :math:`I_q(N - k_{hi}, k_{hi} + 1)`; ``q`` is where that tail is
      ``eps`` (``scipy.special.betaincinv``), and likewise below.
    """
    _check_statistic(statistic)
    C = np.asarray(C, float)
    N = int(samples)
    if statistic != P_KEY:
        lam = np.maximum(np.linalg.eigvalsh(C), 0.0)
        t = np.sqrt(2.0 * lam[..., -1] * math.log(1.0 / eps) / N)
        if statistic == "mean":
            mean = norm_mean(lam)
            return mean - t, mean + t
        ms = lam.sum(-1)
        return np.sqrt(np.maximum(ms - lam[..., -1] / N, 0.0)) - t, np.sqrt(ms) + t
    order = OrderStatistic.of(N, PERCENTILE / 100.0)
    special = distributions.special()
    m_up, m_lo = N - order.k_hi, N - order.k_lo - 1  # samples above the bound needed / allowed
    level_hi = 1.0 - float(special.betaincinv(m_up, N - m_up + 1, eps))
    level_lo = float(special.betaincinv(N - m_lo, m_lo + 1, eps)) if m_lo < N else 0.0
    hi = exact_norm_stats(C, percentile=100.0 * level_hi)["p"]
    lo = exact_norm_stats(C, percentile=100.0 * level_lo)["p"] if level_lo > 0 else np.zeros(hi.shape)
    return lo, hi


def mc_candidate_sets(tmap: ToolErrorMap, v, statistic: str, samples: int) -> dict[str, np.ndarray]:
    """Per index, the poses (ascending indices into the map's P poses) whose Monte Carlo estimate of
    ``statistic`` can be the largest of that index over all poses (:func:`mc_estimate_bounds`): the
    interval's top reaches the largest bottom.  Every pose for fewer than ``MC_SCREEN_MIN_SAMPLES``
    machines, or for an index without finite bounds.  ``v`` (n,) the variances, SI.

    Returns
    -------
    dict
        ``sigma_T``, ``sigma_R`` -> ndarray of int (k,), the candidates of each index.
    """
    return _candidates(tmap, v, statistic, samples)[0]


def _candidates(tmap: ToolErrorMap, v, statistic: str, samples: int) -> tuple[dict, dict | None]:
    """:func:`mc_candidate_sets` and the covariances (P, 3, 3) of each index (None without screening)."""
    every = np.arange(tmap.n_poses)
    if samples < MC_SCREEN_MIN_SAMPLES:
        return {name: every for name in INDICES}, None
    C = tmap.covariance(v)
    out, parts = {}, {}
    for name, rows in (("sigma_T", LINEAR), ("sigma_R", ANGULAR)):
        parts[name] = C[:, rows, rows]
        lo, hi = mc_estimate_bounds(parts[name], statistic, samples)
        finite = np.isfinite(lo).all() and np.isfinite(hi).all()  # else no bound to screen with: every pose
        out[name] = np.flatnonzero(hi >= np.max(lo)) if finite else every
    return out, parts


def mc_candidate_rows(tmap: ToolErrorMap, v, statistic: str, samples: int) -> np.ndarray:
    """The poses (ascending indices) that can hold the largest Monte Carlo estimate of ``statistic`` of
    either index: the union of :func:`mc_candidate_sets`."""
    sets = mc_candidate_sets(tmap, v, statistic, samples)
    return np.union1d(sets["sigma_T"], sets["sigma_R"])


def _finite_or_none(x: float) -> float | None:
    """``x`` where it is finite, else ``None`` (JSON has no infinity)."""
    x = float(x)
    return x if math.isfinite(x) else None


def _mc_worst(tmap, t, f, statistic, samples, seed, progress) -> tuple[dict, int]:
    """The largest Monte Carlo estimate of each index over all poses, and how many poses were sampled.

    Each index is sampled only at the poses that can hold its largest estimate
    (:func:`mc_candidate_sets`), with only its rows of the maps (the same floats as a run of both
    indices at every pose); both in one run where the two sets are the same.  For the mean and the
    RMS of a map sampled as it is, the poses are further dropped block by block of samples once they
    cannot hold it (:func:`hkmu.statistics.accuracy.largest_estimate`, each block's bounds at
    ``MC_SCREEN_EPS`` over the number of blocks).  The count is that of the union of the sets.
    """
    sets, C = _candidates(tmap, (t * f) ** 2, statistic, samples)
    union = np.union1d(sets["sigma_T"], sets["sigma_R"])
    if C is not None and statistic in ("mean", "rms") and tmap.sampled_as_is and union.size < tmap.n_poses:
        eps = MC_SCREEN_EPS / -(-samples // SAMPLE_BLOCK)
        worst = {}
        for k, i in enumerate(INDICES):
            sub = None if progress is None else (lambda d, n, k=k: progress(k * n + d, 2 * n))
            lam = np.linalg.eigvalsh(C[i][sets[i]])
            worst[i], _ = largest_estimate(tmap.M[sets[i]], t * f, samples, seed, i, statistic, lam, eps=eps,
                                           progress=sub)
        return worst, int(union.size)
    runs = [INDICES] if np.array_equal(sets["sigma_T"], sets["sigma_R"]) else [(i,) for i in INDICES]
    parts = [sets[run[0]] for run in runs]
    worst = {}
    for k, run in enumerate(runs):
        sub = None if progress is None else _progress_share(progress, parts, k)
        mc = tmap.monte_carlo(t * f, samples, seed, progress=sub, rows=parts[k], indices=run)
        worst.update({i: float(np.nanmax(mc[i][_STAT_KEY[statistic]])) for i in run})
    return worst, int(union.size)


def design_tolerances(model, tmap: ToolErrorMap, costs: Costs, spec: dict, statistic: str = "mean", *,
                      samples: int = 100_000, seed: int = 0, solver: str = "auto", max_rounds: int = 4,
                      progress: Callable[[str, int, int], None] | None = None) -> ToleranceDesign:
    """Allocate for a spec, check by Monte Carlo and tighten, and compare with uniform scaling.

    1. :func:`allocate` on the exact statistic.
    2. Monte Carlo (``samples`` machines, fixed ``seed``) of the allocated set, each index at every
       pose that can hold its largest estimate (:func:`mc_candidate_sets`, and for the mean and RMS
       only as long as it can, :func:`_mc_worst`: the largest is that of a full run, the others
       below it but with probability ~1e-12): if
       its estimate exceeds the spec somewhere (by more than ``SPEC_RTOL``), the limits are
       tightened by spec / estimate and the allocation solved again (at most ``max_rounds``
       times), so that the exact statistic and its Monte Carlo estimate both meet the spec.
    3. The cheapest uniform scaling of the machine's tolerances meeting the same spec, by the
       exact statistic and by the same Monte Carlo machines (the statistics are 1-homogeneous,
       so one run at the shipped tolerances gives its scale exactly).

    ``samples=0`` skips the Monte Carlo steps.  ``progress(stage, done, total)``.
    """
    f = model.machine.tolerances.sigma_fraction
    spec = {i: float(s) for i, s in spec.items() if s is not None}
    timings = {}
    t0 = time.perf_counter()
    alloc = allocate(tmap, costs, spec, statistic, f, solver=solver)
    timings["allocation_s"] = time.perf_counter() - t0
    target = dict(spec)
    mc: dict[str, Any] | None = None

    def stage(name):
        return None if progress is None else (lambda d, n: progress(name, d, n))

    if samples and alloc.feasible:
        t1 = time.perf_counter()
        rounds, sampled = 0, {}
        while True:
            worst, sampled["allocation"] = _mc_worst(tmap, alloc.tolerances, f, statistic, samples, seed,
                                                     stage("Monte Carlo check"))
            over = {i: s / worst[i] for i, s in spec.items() if worst[i] > s * (1 + SPEC_RTOL)}
            if not over or rounds >= max_rounds:
                break
            rounds += 1
            target = {i: target[i] * over.get(i, 1.0) for i in target}
            alloc = allocate(tmap, costs, target, statistic, f, solver=solver)
            if not alloc.feasible:
                break
        shipped_worst, sampled["shipped"] = _mc_worst(tmap, model.tolerances, f, statistic, samples, seed,
                                                      stage("Monte Carlo, uniform"))
        mc = {"samples": samples, "seed": seed, "rounds": rounds, "worst": worst, "shipped_worst": shipped_worst,
              "poses_sampled": sampled, "poses": tmap.n_poses}
        timings["monte_carlo_s"] = time.perf_counter() - t1
    scale = uniform_scale(tmap, model.tolerances, spec, statistic, f)
    if scale is not None and mc is not None and tmap.homogeneous:
        scale = min([scale] + [s / mc["shipped_worst"][i] for i, s in spec.items() if mc["shipped_worst"][i] > 0])
    if mc is not None and tmap.homogeneous:
        mc["uniform_worst"] = {i: v * (scale if scale is not None else 1.0) for i, v in mc["shipped_worst"].items()}
    elif mc is not None:  # not homogeneous: the uniform design needs its own Monte Carlo run
        mc["uniform_worst"], sampled["uniform"] = _mc_worst(tmap, (scale if scale is not None else 1.0)
                                                            * model.tolerances, f, statistic, samples, seed,
                                                            stage("Monte Carlo, uniform"))
    uniform = None if scale is None else scale * model.tolerances
    within = uniform is not None and bool(np.all((uniform >= costs.tightest * (1 - 1e-12))
                                                 & (uniform <= costs.loosest * (1 + 1e-12))))
    return ToleranceDesign(allocation=alloc, errors=model.errors, costs=costs, sigma_fraction=f, tmap=tmap,
                           spec=spec, target=target, shipped=model.tolerances.copy(), uniform_scale=scale,
                           uniform_cost=None if uniform is None else _finite_or_none(costs.value(uniform)),
                           uniform_within_bounds=within, monte_carlo=mc, timings=timings)


def allocated_toml(design: ToleranceDesign, machine_source: str = "") -> str:
    """The allocated tolerances as a ``[tolerances]`` table that ``hkmu accuracy --tolerances`` reads.

    Per-error values in ``[tolerances.errors]`` (m for positions and zero offsets, deg for
    orientations, exact to round-trip), with ``sigma_fraction``.
    """
    d = design.to_dict()
    spec = ", ".join(f"{k} <= {v:g}" for k, v in d["spec"].items() if v is not None)
    lines = [
        "# Tolerances allocated by `hkmu tolerances`: the least-cost set meeting the spec at every pose",
        f"# of both study grids. Machine: {machine_source or 'the shipped reference machine'}.",
        f"# Spec: per-pose {d['statistic']} {spec}; after: {d['after']}"
        + (f" ({d['method']})" if d["method"] else "") + f"; cost model: {d['cost_model']}; bounds: {d['bounds']}.",
        f"# Cost {d['cost']:.6g}"
        + (f"; the cheapest uniform scaling of the machine's tolerances meeting the same spec (scale "
           f"{d['uniform_scale']:.4g}) costs {d['uniform_cost']:.6g}." if d["uniform_cost"] is not None else "."),
        "# Read with: hkmu accuracy --tolerances allocated.toml. Values: m (positions, zero offsets), deg (angles).",
        "",
        "[tolerances]",
        f"sigma_fraction = {design.sigma_fraction!r}",
        "",
        "[tolerances.errors]",
    ]
    for e, t in zip(design.errors, design.allocation.tolerances, strict=True):
        value = math.degrees(t) if e.unit == "rad" else float(t)
        lines.append(f"{e.name} = {value!r}")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------
# What the paper's numbers imply
# ---------------------------------------------------------------------------------------


PLAUSIBLE = {"position": (1e-6, 5e-4), "angle": (0.001 * _DEG, 0.5 * _DEG), "zero_offset": (1e-6, 5e-4)}
"""Physically plausible full widths for a machine of this size (SI): 1 um to 0.5 mm, 0.001 to 0.5 deg
(a judgement: tighter is not manufactured, looser is not assembled into a machining unit)."""
FIT_REGULARISATION = 1e-2
"""Weight of ``log(t_g / t_shipped)`` in the fit: among tolerance sets that fit equally well, the one
closest to the shipped set (it barely moves the fit: a factor e costs as much as a 1 % misfit)."""


@dataclass(frozen=True)
class PaperFigure:
    """A figure the paper reports: a CEI statistic (um, deg) or an improvement of the modified over the
    projection method (%).  ``agg`` is ``avg`` or ``max`` over the grid of the per-pose mean."""

    key: str
    kind: str
    workspace: str
    index: str
    agg: str
    paper: float
    source: str


def paper_figures() -> list[PaperFigure]:
    """The figures of :mod:`hkmu.paper` a tolerance set can be fitted to (14: 8 CEI, 6 improvements)."""
    figs = []
    for ws, d in paper.CEI.items():
        for key, vals in d.items():
            index = key.rsplit("_", 1)[0]
            for agg, name in (("avg", "mean"), ("max", "max")):
                figs.append(PaperFigure(f"{ws} {key} {name}", "cei", ws, index, agg, float(vals[name]),
                                        "Sec 3, Figs 4-5"))
    seen = set()
    for ws, d in paper.COMPENSATION_IMPROVEMENT_PCT.items():
        for index, vals in d.items():
            for name, v in vals.items():
                agg = "avg" if name == "mean" else "max"
                seen.add((ws, index, agg))
                figs.append(PaperFigure(f"{ws} {index} improvement {name} (%)", "improvement", ws, index, agg,
                                        float(v), "Sec 4.3, Tables VIII-IX"))
    for ws, means in paper.CONCLUSION_IMPROVEMENT_PCT.items():
        for index, pct in means.items():
            if (ws, index, "avg") not in seen:
                figs.append(PaperFigure(f"{ws} {index} improvement mean (%)", "improvement", ws, index, "avg",
                                        float(pct), "Sec 5, conclusions"))
    return figs


def tolerance_groups(errors, grouping: str = "module") -> tuple[list[str], np.ndarray, list[str]]:
    """Groups of errors sharing one tolerance.

    ``module``: parallel / serial x position / angle, and the zero offsets (5 groups);
    ``frame``: one position and one angle group per local frame, and the zero offsets.

    Returns the group names, the group of each error (n,) and each group's kind
    (``position``, ``angle``, ``zero_offset``: a key of :data:`PLAUSIBLE`).
    """
    if grouping not in GROUPINGS:
        raise UsageError("--groups", f"must be one of {', '.join(GROUPINGS)}, got {grouping!r}")
    names, kinds, index = [], [], []
    for e in errors:
        kind = "zero_offset" if e.kind == "zero_offset" else ("angle" if e.unit == "rad" else "position")
        if kind == "zero_offset":
            name = "zero_offsets"
        elif grouping == "module":
            name = f"{e.module}_{kind}"
        else:
            name = f"frame_{e.limb}_{e.frame}_{kind}"
        if name not in names:
            names.append(name)
            kinds.append(kind)
        index.append(names.index(name))
    return names, np.array(index), kinds


def paper_lists_apply(model) -> bool:
    """Whether every error named in the paper's compensable lists (Eqs 26 and 28) is one of the model's."""
    names = set(model.names)
    listed = set(paper.EQ26_COMPENSABLE) | set(paper.EQ28_COMPENSABLE) | {
        member for name in paper.EQ28_NONCOMPENSABLE if "-" in name or "+" in name
        for member in name.replace("+", "-").split("-")}
    return listed <= names


def paper_sets(model) -> dict[str, np.ndarray]:
    """Masks (n,) of the paper's compensable lists: ``eq26`` (projection) and ``eq28`` (modified).

    A combined noncompensable ``dx_2_1-dx_1_1`` of Eq 28 means both members are known (their
    common mode is compensated, the difference is left), as in
    :func:`hkmu.statistics.compensation.compensated_sets`; the zero offsets are counted as calibrated in both.
    """
    col = {n: k for k, n in enumerate(model.names)}
    listed = {m for name in (*paper.EQ26_COMPENSABLE, *paper.EQ28_COMPENSABLE, *paper.EQ28_NONCOMPENSABLE)
              for m in name.replace("+", "-").split("-")}
    missing = sorted(listed - set(col))
    if missing:
        raise UsageError("--fit-paper", model.machine.source,
                         f"needs the paper's machine (its error names, such as {missing[0]}; "
                         f"{len(missing)} of the paper's names are not errors of this machine)")
    zero = np.array([e.kind == "zero_offset" for e in model.errors])
    out = {}
    for key, comp, non in (("eq26", paper.EQ26_COMPENSABLE, ()), ("eq28", paper.EQ28_COMPENSABLE,
                                                                   paper.EQ28_NONCOMPENSABLE)):
        mask = zero.copy()
        for name in comp:
            mask[col[name]] = True
        for name in non:
            if "-" in name or "+" in name:
                for member in name.replace("+", "-").split("-"):
                    mask[col[member]] = True
        out[key] = mask
    return out


class _PaperModel:
    """The paper's figures as functions of group log-tolerances ``y`` (``t_g = ref_g e^y_g``), with Jacobian.

    The variances are equal within a group, so each map's covariance is ``C = sum_g v_g C_g``
    with the group covariances ``C_g = sum_{k in g} M_k M_k^T`` of its linear and angular rows,
    formed once (:func:`norm_stat_group_gradient`): an evaluation costs the same for 5 groups
    of 94 errors as for 5 errors.
    """

    def __init__(self, maps: dict, figures, group_of, ref, f, lists=("eq26", "eq28")):
        self.maps, self.figures, self.group_of, self.ref, self.f = maps, figures, group_of, ref, f
        self.lists = lists
        self.n_groups = len(ref)
        self.group_covariances = {name: _group_covariances(maps[name].M, group_of, self.n_groups)
                                  for name in ("none",) + tuple(lists)}

    def tolerances(self, y) -> np.ndarray:
        return (self.ref * np.exp(y))[self.group_of]

    def _aggregates(self, y, jac: bool) -> dict:
        """``agg[(map, index, workspace, avg|max)] = (value SI, d value / d v_g (n_groups,))``."""
        v = variances(self.ref * np.exp(y), self.f)
        out = {}
        for name, Cg in self.group_covariances.items():
            workspace = self.maps[name].workspace
            C = np.tensordot(v, Cg, axes=(0, 1))
            for b, index in enumerate(INDICES):
                if jac:
                    val, grad = norm_stat_group_gradient(C[:, b], Cg[:, :, b], "mean")
                else:
                    val, grad = norm_mean(np.linalg.eigvalsh(C[:, b])), None
                for ws, mask in (("orientation", workspace == 0), ("position", workspace == 1)):
                    idx = np.flatnonzero(mask)
                    k = idx[np.argmax(val[idx])]
                    out[(name, index, ws, "avg")] = (val[idx].mean(), grad[idx].mean(0) if grad is not None else None)
                    out[(name, index, ws, "max")] = (val[k], grad[k] if grad is not None else None)
        return out

    def evaluate(self, y, jac: bool = True):
        """Figure values (um, deg or %) and their Jacobian with respect to ``y`` (n_figures, n_groups)."""
        agg = self._aggregates(y, jac)
        vals = np.empty(len(self.figures))
        J = np.zeros((len(self.figures), self.n_groups)) if jac else None
        for r, fig in enumerate(self.figures):
            if fig.kind == "cei":
                val, grad = agg[("none", fig.index, fig.workspace, fig.agg)]
                unit = 1e6 if fig.index == "sigma_T" else 180.0 / math.pi
                vals[r] = val * unit
                if J is not None:  # jac
                    J[r] = grad * unit
                continue
            (a, da), (b, db) = (agg[(m, fig.index, fig.workspace, fig.agg)] for m in self.lists)
            vals[r] = 100.0 * (1.0 - b / a) if a > 0 else 0.0
            if J is not None and a > 0:  # jac
                J[r] = 100.0 * (b * da / a**2 - db / a)
        if J is None:  # not jac
            return vals, None
        return vals, J * (2.0 * variances(self.ref * np.exp(y), self.f))  # v_g = (f ref_g e^y_g)^2


@dataclass(frozen=True, eq=False)
class PaperFitResult:
    """One fit: group tolerances (SI) and every figure's value next to the paper's."""

    bounds: str
    group_tolerances: np.ndarray
    values: np.ndarray
    ours: dict
    cost: float
    nfev: int


@dataclass(frozen=True, eq=False)
class PaperFit:
    """Tolerances that best reproduce the paper's figures with our model and the paper's lists (Eqs 26, 28).

    ``shipped`` holds the figures at the machine's tolerances; ``free`` the fit with any
    non-negative group tolerances; ``plausible`` the fit within :data:`PLAUSIBLE`.  ``ours`` of
    a fit: the improvements with our own compensable sets at the same tolerances.
    """

    grouping: str
    groups: list
    kinds: list
    figures: list
    shipped_groups: np.ndarray
    shipped: PaperFitResult
    free: PaperFitResult
    plausible: PaperFitResult
    timings: dict = field(default_factory=dict)

    def misfits(self, res: PaperFitResult) -> dict:
        """Largest relative misfit of the CEI figures and largest misfit of the improvements (points)."""
        cei = [k for k, fg in enumerate(self.figures) if fg.kind == "cei"]
        imp = [k for k, fg in enumerate(self.figures) if fg.kind == "improvement"]
        paper_vals = np.array([fg.paper for fg in self.figures])
        return {"cei_rel": float(np.max(np.abs(res.values[cei] / paper_vals[cei] - 1.0))),
                "improvement_points": float(np.max(np.abs(res.values[imp] - paper_vals[imp])))}

    def implausible(self, res: PaperFitResult) -> list[str]:
        return [g for g, t, k in zip(self.groups, res.group_tolerances, self.kinds, strict=True)
                if not PLAUSIBLE[k][0] * (1 - 1e-9) <= t <= PLAUSIBLE[k][1] * (1 + 1e-9)]

    def limb_asymmetry(self, res: PaperFitResult) -> float | None:
        """Largest ratio between the tolerances of the same frame of limbs 1 and 2 (identical by design)."""
        tol = dict(zip(self.groups, res.group_tolerances, strict=True))
        ratios = [max(tol[g], tol[h]) / min(tol[g], tol[h]) for g in self.groups if g.startswith("frame_1_")
                  for h in [g.replace("frame_1_", "frame_2_", 1)] if h in tol and min(tol[g], tol[h]) > 0]
        return max(ratios) if ratios else None

    def verdict(self) -> str:
        """What the fits say, computed from the numbers."""
        imp = [k for k, fg in enumerate(self.figures) if fg.kind == "improvement"]
        paper_imp = np.array([self.figures[k].paper for k in imp])
        pl, fr = self.plausible, self.free
        m_pl, m_fr = self.misfits(pl), self.misfits(fr)
        ours = np.array(list(pl.ours.values()))
        out = [f"At the shipped tolerances the paper's own lists (Eqs 26, 28) give improvements of "
               f"{_span(self.shipped.values[imp])} % in our model, against the paper's {_span(paper_imp)} %.",
               f"The best plausible tolerances (groups by {self.grouping}) bring them to {_span(pl.values[imp])} % "
               f"(misfit up to {m_pl['improvement_points']:.0f} points) with the CEI figures within "
               f"{100 * m_pl['cei_rel']:.0f} %."]
        bad = self.implausible(fr)
        if bad:
            out.append(f"Even implausible tolerances ({', '.join(bad)}) do no better: CEI within "
                       f"{100 * m_fr['cei_rel']:.0f} %, improvements within {m_fr['improvement_points']:.0f} points.")
        asym = self.limb_asymmetry(pl)
        if asym is not None and asym > 2:
            out.append(f"That fit gives limbs 1 and 2, identical by design, tolerances up to {asym:.0f} times apart.")
        if ours.size and ours.max() < 0.5 * pl.values[imp].max():
            out.append(f"At the same tolerances our own compensable sets give {_span(ours)} %: the fit works by "
                       "making the errors on which the paper's lists differ from ours dominate.")
        if m_pl["improvement_points"] <= 5.0 and m_pl["cei_rel"] <= 0.10:
            out.append("A plausible tolerance set explains the paper's figures: the gap between our compensation "
                       "ratios and the paper's can be a matter of tolerances.")
        else:
            out.append("No plausible tolerance set reproduces all the paper's figures: tolerances explain part of the "
                       f"gap (the improvements go from {_span(self.shipped.values[imp])} % to "
                       f"{_span(pl.values[imp])} %), "
                       "the rest lies in the method (the lists, and what compensating them does).")
        return " ".join(out)

    def to_dict(self) -> dict:
        """JSON-ready (``hkmu tolerances --fit-paper --json``)."""
        def group_table(res):
            out = {}
            for g, t, k in zip(self.groups, res.group_tolerances, self.kinds, strict=True):
                key = "tolerance_deg" if k == "angle" else "tolerance_um"
                val = math.degrees(t) if k == "angle" else t * 1e6
                out[g] = {key: float(val), "plausible": bool(PLAUSIBLE[k][0] <= t <= PLAUSIBLE[k][1])}
            return out

        fits = {}
        for res in (self.shipped, self.free, self.plausible):
            fits[res.bounds] = {"groups": group_table(res), "cost": None if math.isnan(res.cost) else res.cost,
                                "evaluations": res.nfev, **self.misfits(res), "implausible": self.implausible(res),
                                "limb_asymmetry": self.limb_asymmetry(res),
                                "figures": {fg.key: float(v) for fg, v in zip(self.figures, res.values, strict=True)},
                                "ours": res.ours}
        return {"grouping": self.grouping, "lists": "paper Eq 26 (projection) and Eq 28 (modified); zero offsets "
                "calibrated in both", "plausible": {"position_um": [1.0, 500.0], "angle_deg": [0.001, 0.5],
                                                    "zero_offset_um": [1.0, 500.0]},
                "figures": [{"key": fg.key, "paper": fg.paper, "source": fg.source, "kind": fg.kind,
                             "shipped": float(self.shipped.values[k]), "free": float(self.free.values[k]),
                             "plausible": float(self.plausible.values[k])} for k, fg in enumerate(self.figures)],
                "fits": fits, "verdict": self.verdict(), "timings_s": dict(self.timings)}


def _span(x) -> str:
    x = np.asarray(x, float)
    return f"{x.min():.1f}-{x.max():.1f}"


def _group_covariances(M, group_of, n_groups: int) -> np.ndarray:
    """``C_g = sum_{k in g} M_k M_k^T`` of the linear and the angular rows of a map M (P, 6, n):
    (P, n_groups, 2, 3, 3), in the order of :data:`INDICES`."""
    out = np.empty((M.shape[0], n_groups, 2, 3, 3))
    for g in range(n_groups):
        for b, rows in enumerate((LINEAR, ANGULAR)):
            Mg = M[:, rows][:, :, group_of == g]
            out[:, g, b] = Mg @ np.swapaxes(Mg, -1, -2)
    return out


def _fit_once(pm: _PaperModel, paper_vals, y0, lo, hi):
    def fun(y):
        v = pm.evaluate(y, jac=False)[0]
        return np.concatenate([v / paper_vals - 1.0, FIT_REGULARISATION * y])

    def jac(y):
        J = pm.evaluate(y)[1]
        return np.vstack([J / paper_vals[:, None], FIT_REGULARISATION * np.eye(len(y))])

    from scipy.optimize import least_squares  # here: see _solve_rows

    return least_squares(fun, np.clip(y0, lo, hi), jac=jac, bounds=(lo, hi), method="trf", x_scale=1.0,
                         max_nfev=60, xtol=1e-10, ftol=1e-10)


def _our_improvements(pm: _PaperModel, ours_model: _PaperModel, y) -> dict:
    vals = ours_model.evaluate(y, jac=False)[0]
    return {fg.key: float(v) for fg, v in zip(ours_model.figures, vals, strict=True) if fg.kind == "improvement"}


def fit_paper(model, grouping: str = "module", n: int = 21, starts: int = 4, seed: int = 0,
              progress: Callable[[int, int], None] | None = None) -> PaperFit:
    """Non-negative group tolerances that best reproduce the paper's figures (:func:`paper_figures`).

    Least squares on the relative misfits (``scipy.optimize.least_squares``, analytic Jacobian,
    log-tolerances so that every group stays non-negative, a weak pull towards the shipped set,
    :data:`FIT_REGULARISATION`), from the shipped set and ``starts - 1`` random starts, twice:
    with any tolerances, and within :data:`PLAUSIBLE`.  The improvements use the paper's own
    compensable lists (:func:`paper_sets`); each fit also gives the improvements with our sets.
    """

    from hkmu.statistics.compensation import compensated_sets

    t0 = time.perf_counter()
    groups, group_of, kinds = tolerance_groups(model.errors, grouping)
    ours = compensated_sets(model, _ident(model))
    maps = compensation_maps(model, {**paper_sets(model), "ours_projection": ours["projection"],
                                     "ours_modified": ours["modified"]}, n)
    f = model.machine.tolerances.sigma_fraction
    shipped = np.array([model.tolerances[group_of == g].mean() for g in range(len(groups))])
    # the fit's unit per group: the machine's tolerance, or where the machine holds a group at zero the middle of
    # its plausible range (the log-tolerances have no zero; the shipped set keeps it: y = -inf, t = 0)
    ref = np.where(shipped > 0, shipped, [math.sqrt(PLAUSIBLE[k][0] * PLAUSIBLE[k][1]) for k in kinds])
    y_shipped = np.where(shipped > 0, 0.0, -np.inf)
    figures = paper_figures()
    pm = _PaperModel(maps, figures, group_of, ref, f)
    ours_model = _PaperModel(maps, figures, group_of, ref, f, lists=("ours_projection", "ours_modified"))
    paper_vals = np.array([fg.paper for fg in figures])
    rng = np.random.default_rng(seed)
    y_starts = [np.zeros(len(groups))] + [rng.uniform(-2.0, 2.0, len(groups)) for _ in range(starts - 1)]
    boxes = {"free": (np.full(len(groups), -12.0), np.full(len(groups), 12.0)),
             "plausible": (np.log(np.array([PLAUSIBLE[k][0] for k in kinds]) / ref),
                           np.log(np.array([PLAUSIBLE[k][1] for k in kinds]) / ref))}
    results = {"shipped": PaperFitResult("shipped", shipped, pm.evaluate(y_shipped, jac=False)[0],
                                         _our_improvements(pm, ours_model, y_shipped), math.nan, 1)}
    total, done = len(boxes) * len(y_starts), 0
    with single_threaded_blas():
        for bounds, (lo, hi) in boxes.items():
            best = None
            for y0 in y_starts:
                res = _fit_once(pm, paper_vals, y0, lo, hi)
                best = res if best is None or res.cost < best.cost else best
                done += 1
                if progress is not None:
                    progress(done, total)
            assert best is not None  # y_starts holds the shipped set at least
            results[bounds] = PaperFitResult(bounds, ref * np.exp(best.x), pm.evaluate(best.x, jac=False)[0],
                                             _our_improvements(pm, ours_model, best.x), float(2 * best.cost),
                                             int(best.nfev))
    return PaperFit(grouping=grouping, groups=groups, kinds=kinds, figures=figures, shipped_groups=shipped,
                    shipped=results["shipped"], free=results["free"], plausible=results["plausible"],
                    timings={"fit_s": time.perf_counter() - t0})


# ---------------------------------------------------------------------------------------
# The report piece: sensitivity ranking, one allocation, the paper fit
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class ToleranceReport:
    """Tolerance design for the report: the sensitivity ranking, one allocation for a stated spec
    against uniform scaling, and what the paper's numbers imply (``fit`` is ``None`` for a machine
    without the paper's error names, :func:`paper_lists_apply`)."""

    sensitivity: Sensitivity
    design: ToleranceDesign
    fit: PaperFit | None

    def summary(self, top: int = 10) -> dict:
        """JSON-ready summary: the top of the ranking, the allocation and the paper fit."""
        sens = self.sensitivity.to_dict(top=top)
        alloc = self.design.to_dict()
        alloc.pop("errors")
        return {"sensitivity": {k: sens[k] for k in ("after", "statistics", "ranked_by")} | {
                    "top": [{"name": r["name"], "class": r["class"], "share": r["share"],
                             "elasticity_sigma_T_mean_avg": r["elasticity"]["both"]["sigma_T"]["mean"]["avg"],
                             "elasticity_sigma_R_mean_avg": r["elasticity"]["both"]["sigma_R"]["mean"]["avg"]}
                            for r in sens["errors"]]},
                "allocation": alloc, "paper_fit": None if self.fit is None else self.fit.to_dict()}

    def report_section(self, rep, figures: dict) -> None:
        """Append the section to a :class:`hkmu.io.report.Report`.

        ``figures``: ``{key: path}`` of the figures of :func:`hkmu.io.plots.tolerance_report_figures`.
        """
        d = self.design.to_dict()
        rep.h(1, "Tolerance design")
        rep.p("Which tolerances to hold: each error's share of the study statistics (elasticity: the relative change "
              "of the statistic per relative change of the tolerance; the shares add up to 1), the least-cost "
              "tolerances for a spec at every pose of both grids, and the tolerances the paper's own figures imply.")
        s = self.sensitivity
        el = s.elasticity("both", "sigma_T", "mean", "avg")
        er = s.elasticity("both", "sigma_R", "mean", "avg")
        rows = [[s.errors[k].name, error_class(s.errors[k]), 100 * el[k], 100 * er[k],
                 100 * s.shares["both"]["sigma_T"][k]] for k in s.order()[:15]]
        rep.table(["error", "class", "share of avg sigma_T (%)", "share of avg sigma_R (%)",
                   "share of E sigma_T^2 (%)"], rows, "Sensitivity ranking (both grids, per-pose mean)")
        if "sensitivity" in figures:
            rep.figure(figures["sensitivity"], "Largest shares of the study statistics")
        spec = ", ".join(f"{k} <= {v:g}" for k, v in d["spec"].items() if v is not None)
        uniform = (f"against {d['uniform_cost']:.1f} for the cheapest uniform scaling of the machine's tolerances "
                   f"(scale {d['uniform_scale']:.3f}), a saving of {d['saving_pct']:.1f} %"
                   if d["saving_pct"] is not None else "(no uniform scaling of the machine's tolerances to compare "
                   "with: none meets the spec, or its cost is infinite, a zero tolerance)")
        rep.p(f"Allocation for the per-pose {d['statistic']} {spec} ({d['cost_model']} costs): cost "
              f"{d['cost']:.1f} {uniform}; "
              f"{len(d['binding'])} errors at a bound; KKT residual {d['kkt']['residual']:.1e}."
              if d["feasible"] else f"The spec {spec} cannot be met within the tightest bounds (best achievable: "
              f"{d['worst']}).")
        if "allocation" in figures:
            rep.figure(figures["allocation"], "Allocated tolerances relative to the machine's, and the per-pose "
                                              "statistic against the spec")
        if self.fit is None:
            rep.p("The paper fit is not shown: this machine's errors are not those of the paper's lists (Eqs 26 "
                  "and 28).")
            return
        fit = self.fit.to_dict()
        rep.table(["figure", "paper", "shipped tolerances", "best fit", "best plausible fit"],
                  [[f["key"], f["paper"], f["shipped"], f["free"], f["plausible"]] for f in fit["figures"]],
                  f"The paper's figures with our model and its own lists (tolerance groups by {self.fit.grouping})")
        if "paper_fit" in figures:
            rep.figure(figures["paper_fit"], "The paper's figures against the fits (ratio to the paper's value)")
        rep.note(fit["verdict"])


def tolerance_report(model, *, spec_um: float = 40.0, spec_deg: float | None = 0.01, statistic: str = "mean",
                     n: int = 21, samples: int = 100_000, seed: int = 0, grouping: str = "module", starts: int = 4,
                     progress: Callable[[str, int, int], None] | None = None) -> ToleranceReport:
    """The tolerance-design stage of the report: sensitivities (nothing removed), one allocation for
    ``spec_um`` / ``spec_deg`` with the default costs, and the paper fit."""
    tmap = tool_error_map(model, "none", n=n)
    sens = sensitivities(model, tmap)
    spec = {"sigma_T": spec_um * 1e-6, "sigma_R": None if spec_deg is None else spec_deg * _DEG}
    design = design_tolerances(model, tmap, default_costs(model.errors), spec, statistic, samples=samples, seed=seed,
                               progress=progress)
    fit = fit_paper(model, grouping, n=n, starts=starts,
                    progress=None if progress is None else (lambda d, k: progress("paper fit", d, k))) \
        if paper_lists_apply(model) else None
    return ToleranceReport(sensitivity=sens, design=design, fit=fit)
