"""Statistics of the composite indices (mean, percentile, RMS) at each pose and their exact gradients
with respect to the error variances and the tolerances."""

from __future__ import annotations

import numpy as np

from hkmu.core.choices import STATISTICS
from hkmu.core.exceptions import UsageError
from hkmu.core.screws import ANGULAR, LINEAR
from hkmu.design.tolerancing._common import INDICES
from hkmu.design.tolerancing.maps import ToolErrorMap
from hkmu.statistics.gaussian_norm import chi3_pdf, exact_norm_stats, norm_mean, norm_mean_gradient, sphere_rule

_U2, _W = sphere_rule()  # the quadrature of exact_norm_stats, differentiated here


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
    :func:`hkmu.statistics.gaussian_norm.exact_norm_stats` (the mean and the RMS without the percentile's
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
    sphere rule of :func:`hkmu.statistics.gaussian_norm.exact_norm_stats` (the mean exactly,
    :func:`hkmu.statistics.gaussian_norm.norm_mean_gradient`):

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
