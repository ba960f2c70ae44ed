"""Sensitivities: exact derivatives and elasticities of the index statistics with respect to each
tolerance, aggregated over the poses and ranked (:func:`sensitivities`)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hkmu.core.screws import ANGULAR, LINEAR
from hkmu.design.tolerancing._common import INDICES, P_KEY, SCOPES
from hkmu.design.tolerancing.costs import error_class
from hkmu.design.tolerancing.indices import index_statistics, to_tolerance_gradient, variances
from hkmu.design.tolerancing.maps import ToolErrorMap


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
