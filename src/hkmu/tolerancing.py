r"""Tolerance design: sensitivities, least-cost allocation for an accuracy spec, the paper's numbers.

The paper sorts the source errors into compensable and noncompensable ones and stops
there; this module says *which* tolerances to choose.

The model
---------
A tolerance ``t_k`` (full width, SI) gives the error ``delta_k ~ N(0, sigma_k^2)``,
``sigma_k = t_k * sigma_fraction`` (1/6), independently.  At a pose the tool's error twist
left over *after* compensation or calibration is Gaussian with covariance

.. math:: C(v) = \sum_k v_k\, G_k G_k^T,\qquad v_k = \sigma_k^2,

where ``G`` is the error map ``J`` (nothing removed), the residual map ``R`` of a
compensation method (:func:`hkmu.compensation.residual_maps`), or, for calibration, the
posterior map (a hook, :func:`tool_error_map`).  So ``E sigma_T^2 = tr C_T`` is linear in
``v``, and every statistic of the composite indices (Eq 25) comes from the eigenvalues of
the 3 x 3 blocks of ``C`` (:func:`hkmu.accuracy.exact_norm_stats`).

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
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.optimize import minimize, nnls

from .accuracy import _U2, _W, PERCENTILE, _chi3_pdf, exact_norm_stats, monte_carlo, study_grid
from .exceptions import DataFileError, UsageError
from .screws import ANGULAR, LINEAR

INDICES = ("sigma_T", "sigma_R")
"""The composite error indices of Eq 25: tool-point position (m) and tool orientation (rad)."""
P_KEY = f"p{PERCENTILE:g}"
"""Name of the high percentile statistic (``p99.73``)."""
STATISTICS = ("mean", P_KEY, "rms")
"""Per-pose statistics of an index: the mean (Eq 25's CEI), the 99.73th percentile, the RMS."""
AFTER = ("none", "compensation", "calibration")
COMPENSATION_METHODS = ("projection", "modified", "machine")
SCOPES = ("orientation", "position", "both")
"""The study grids, and both pooled."""
WORKSPACES = ("orientation", "position")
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
    grids : tuple of :class:`~hkmu.accuracy.Grid`   the two grids (for maps of the results).
    """

    after: str
    method: str | None
    M: np.ndarray
    workspace: np.ndarray
    poses: np.ndarray
    grids: tuple

    @property
    def n_poses(self) -> int:
        return self.M.shape[0]

    def covariance(self, v, rows=None) -> np.ndarray:
        """``C`` (P, 6, 6) for variances ``v`` (n,), SI; ``rows`` selects poses."""
        M = self.M if rows is None else self.M[rows]
        return np.einsum("pik,k,pjk->pij", M, np.asarray(v, float), M)

    def columns(self, v, rows=None) -> np.ndarray:
        """``G`` (P, 6, n) with ``dC/dv_k = G_k G_k^T``."""
        return self.M if rows is None else self.M[rows]

    def scope_masks(self) -> dict[str, np.ndarray]:
        """Boolean masks (P,) of the poses of each scope (orientation, position, both)."""
        return {"orientation": self.workspace == 0, "position": self.workspace == 1,
                "both": np.ones(self.n_poses, bool)}

    def monte_carlo(self, sigmas, samples: int, seed: int = 0, progress=None) -> dict:
        """Monte Carlo statistics (:func:`hkmu.accuracy.monte_carlo`) of the linear map over built machines."""
        return monte_carlo(self.M, sigmas, samples, seed, progress=progress)


def _ident(model):
    from .identification import modified_projection_method, projection_method

    proj = projection_method(model)
    return {"projection": proj, "modified": modified_projection_method(model, projection=proj)}


def _study_poses(model, n: int):
    grids = tuple(study_grid(model.machine, ws, n) for ws in WORKSPACES)
    poses = np.concatenate([g.poses[g.reachable] for g in grids])
    workspace = np.concatenate([np.full(int(g.reachable.sum()), k) for k, g in enumerate(grids)])
    if len(poses) == 0:
        raise UsageError(model.machine.source, "study grids", "no pose of either study grid is reachable")
    return grids, poses, workspace


def tool_error_map(model, after: str = "none", method: str | None = None, n: int = 21, ident=None,
                   sets: dict | None = None) -> ToolErrorMap:
    """The tool's error map at the reachable poses of both study grids (unreachable poses are left out).

    Parameters
    ----------
    model : ErrorModel
    after : {"none", "compensation", "calibration"}
        ``none``: ``G = J``; ``compensation``: the residual map of ``method``'s compensated set
        (actuator zero offsets counted as calibrated, as in ``hkmu compensate``);
        ``calibration``: the posterior covariance of a planned campaign,
        ``C = J_x P J_x^T`` with ``P = (J_m^T W J_m + Sigma0^-1)^-1`` and
        ``dC/dv_k = (J_x P e_k / v_k)(J_x P e_k / v_k)^T`` -- it needs the calibration
        planner (``hkmu calibrate plan``), which does not exist yet.
    method : {"projection", "modified", "machine"}
        Compensation method (default ``modified``).
    n : int
        Grid points per axis (the paper's 21).
    ident : dict, optional
        ``{"projection": ..., "modified": ...}`` identification results (computed if omitted).
    sets : dict, optional
        ``{name: bool mask (n,)}``: compensate this set instead of a method's (``method`` is
        then the set's name).

    Raises
    ------
    UsageError
        For ``after="calibration"`` (not available yet) and unknown names.
    """
    from .compensation import compensated_sets, residual_maps
    from .kinematics import inverse_kinematics

    if after not in AFTER:
        raise UsageError("--after", f"must be one of {', '.join(AFTER)}, got {after!r}")
    if after == "calibration":
        raise UsageError("--after", "calibration needs the posterior covariance of a planned calibration campaign "
                                    "(hkmu calibrate plan, issue 12; not available yet)")
    grids, poses, workspace = _study_poses(model, n)
    ik = inverse_kinematics(model.machine, poses, check=False)
    if after == "none":
        return ToolErrorMap("none", None, model.from_state(ik).J, workspace, poses, grids)
    if sets is None:
        method = method or "modified"
        if method not in COMPENSATION_METHODS:
            raise UsageError("--method", f"must be one of {', '.join(COMPENSATION_METHODS)}, got {method!r}")
        sets = {method: compensated_sets(model, ident or _ident(model))[method]}
    maps = residual_maps(model, ik, sets)
    M = maps.R[method] if method in maps.R else next(iter(maps.R.values()))
    return ToolErrorMap("compensation", method, M, workspace, poses, grids)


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
    :func:`hkmu.accuracy.exact_norm_stats` (the mean and the RMS without the percentile's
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
        lam = np.maximum(np.linalg.eigvalsh(C), 0.0)
        return 2 * _SQRT_2_PI * (np.sqrt(lam @ _U2.T) @ _W)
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
    sphere rule of :func:`hkmu.accuracy.exact_norm_stats`:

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
    _check_statistic(statistic)
    lam, Q = np.linalg.eigh(C)
    lam = np.maximum(lam, 0.0)
    A = np.einsum("pij,pik->pjk", Q, G) ** 2  # (P, 3, n): d lambda_j / d v_k
    b = np.sqrt(lam @ _U2.T)  # (P, K): b(w) at the nodes of the sphere rule
    if statistic == "rms":
        value = np.sqrt(lam.sum(-1))
    elif statistic == "mean":
        value = 2 * _SQRT_2_PI * (b @ _W)
    else:
        value = exact_norm_stats(C)["p"]
    ok = value > 0
    safe = np.where(ok, value, 1.0)
    b = np.maximum(b, 1e-300)
    if statistic == "rms":
        dlam = np.broadcast_to((0.5 / safe)[:, None], lam.shape)
    elif statistic == "mean":
        dlam = _SQRT_2_PI * ((_W / b) @ _U2)
    else:
        f = _chi3_pdf(safe[:, None] / b) * _W
        den = (f / b).sum(-1)
        dlam = 0.5 * safe[:, None] * ((f / b**3) @ _U2) / np.where(den > 0, den, 1.0)[:, None]
    grad = np.einsum("pj,pjk->pk", dlam, A)
    grad[~ok] = 0.0
    return value, grad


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
    out = {}
    for name, sl in (("sigma_T", LINEAR), ("sigma_R", ANGULAR)):
        if name not in indices:
            continue
        if grad:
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
    vals, grads, worst = {}, {}, {}
    for scope, mask in tmap.scope_masks().items():
        idx = np.flatnonzero(mask)
        if idx.size == 0:
            vals[scope] = {"avg": math.nan, "max": math.nan}
            grads[scope] = {"avg": np.zeros(len(tolerances)), "max": np.zeros(len(tolerances))}
            worst[scope] = -1
            continue
        k = int(idx[np.argmax(value[idx])])
        vals[scope] = {"avg": float(value[idx].mean()), "max": float(value[k])}
        grads[scope] = {"avg": to_tolerance_gradient(grad[idx].mean(0), tolerances, f),
                        "max": to_tolerance_gradient(grad[k], tolerances, f)}
        worst[scope] = k
    return vals, grads, worst


def sensitivities(model, tmap: ToolErrorMap, tolerances=None) -> Sensitivity:
    """Exact derivatives of the study statistics with respect to every tolerance.

    For each scope (orientation grid, position grid, both), index (sigma_T, sigma_R) and
    per-pose statistic (mean, 99.73th percentile): the average and the maximum over the
    reachable poses and their gradients (the gradient of the maximum is that of the worst
    pose).  Shares: each error's share of the summed variance ``E sigma^2``.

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
    values = {s: {i: {} for i in INDICES} for s in SCOPES}
    gradients = {s: {i: {} for i in INDICES} for s in SCOPES}
    worst = {s: {i: {} for i in INDICES} for s in SCOPES}
    for stat in ("mean", P_KEY):
        for index, (val, grad) in index_statistics(tmap, v, stat).items():
            vals, grads, w = _aggregate(tmap, val, grad, t, f)
            for scope in SCOPES:
                values[scope][index][stat] = vals[scope]
                gradients[scope][index][stat] = grads[scope]
                worst[scope][index][stat] = w[scope]
    G = tmap.columns(v)
    shares = {}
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


COST_MODELS = ("reciprocal", "exponential")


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
    """Cost class of a :class:`~hkmu.errors.SourceError` (a key of :data:`DEFAULT_CLASSES`)."""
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
        t = np.asarray(t, float)
        if self.model == "reciprocal":
            return self.a + self.b / t
        return self.a * np.exp(-self.b * t)

    def value(self, t) -> float:
        """Total cost ``sum_k c_k(t_k)``."""
        return float(self.per_error(t).sum())

    def gradient(self, t) -> np.ndarray:
        """``dc_k / dt_k`` (n,)."""
        t = np.asarray(t, float)
        if self.model == "reciprocal":
            return -self.b / t**2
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
        raise DataFileError(source, "<file>", "no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DataFileError(source, "<file>", f"cannot read ({getattr(exc, 'strerror', None) or exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise DataFileError(source, "<toml>", f"not valid TOML ({exc})") from None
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
    """A feasible start: the reference tolerances scaled to the spec, within the bounds."""
    t = np.clip(costs.reference, costs.tightest, costs.loosest)
    worst = max(_all_values(tmap, t, f, statistic, spec)[i].max() / s for i, s in spec.items())
    return _pull_inside(tmap, costs, np.clip(t / worst, costs.tightest, costs.loosest), f, statistic, spec)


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
            over = np.flatnonzero(vals[i] > s * (1 + 1e-9))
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
    from threadpoolctl import threadpool_limits

    _check_statistic(statistic)
    if solver not in SOLVERS:
        raise ValueError(f"solver must be one of {', '.join(SOLVERS)}, got {solver!r}")
    if solver == "auto":
        solver = "slsqp" if statistic == P_KEY else "mm"
    with threadpool_limits(limits=1, user_api="blas"):  # small dense products: one thread is fastest and steady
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
    y, _ = nnls(A, -gc, maxiter=50 * max(A.shape[1], 1)) if A.shape[1] else (np.zeros(0), 0.0)
    residual = float(np.linalg.norm(A @ y + gc) / max(np.linalg.norm(gc), 1e-300))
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

    Every statistic is 1-homogeneous in the tolerances, so ``s = min_index spec / worst``.
    ``None`` when the tolerances have no effect (any scale meets the spec).
    """
    vals = _all_values(tmap, tolerances, sigma_fraction, statistic)
    ratio = max(vals[i].max() / s for i, s in spec.items() if s is not None)
    return 1.0 / ratio if ratio > 0 else None
