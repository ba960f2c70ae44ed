"""What a set of measurements can tell about a machine's errors: the linear algebra of calibration.

Everything here works on the *scaled* Jacobian of a measurement campaign,

.. math:: A = W^{1/2} H \\,\\mathrm{diag}(\\sigma_0),

``H`` (m, n) the derivative of the m measurement equations with respect to the n error
parameters (SI), ``W^{1/2}`` one over each equation's standard deviation and ``sigma_0`` the
prior standard deviation of each parameter (tolerance / 6).  In these units the prior is
``N(0, I)``, the noise is ``N(0, I)``, and singular values, condition numbers and
observability indices mean the same for lengths and angles.  Parameters ``u`` in scaled
units relate to SI by ``theta = sigma_0 * u``.

* :func:`identifiability`: structural rank, the base parameters by QR with column pivoting
  (which errors are identifiable only in combination, as groups with coefficients), the
  condition number of the base-parameter Jacobian, observability indices O1 (Borm & Menq
  1991) and O4 (noise amplification, Nahvi & Hollerbach 1996), each error's status.
* :func:`posterior_covariance`, :func:`effective_parameters`, :func:`residual_variance`: the
  uncertainty of a (MAP or base-parameter) estimate, with the residual variance taken over
  the right degrees of freedom (``sum r^2 / (m - p)``, not the half sum of squares that
  ``scipy.optimize.least_squares`` reports as ``cost``).
* :func:`strong_correlations`: parameter pairs whose posterior correlation exceeds 0.9.
* :func:`outlier_rows`: measurement rows whose normalised residual is too large for the noise.

References: Borm & Menq, "Determination of optimal measurement configurations for robot
calibration based on observability measure", IJRR 10(1), 1991; Nahvi & Hollerbach, "The noise
amplification index for optimal pose selection in robot calibration", ICRA 1996; Khalil &
Dombre, *Modeling, identification and control of robots*, 2002 (base parameters by QR).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import qr

from hkmu.core.distributions import chi2_quantile

RANK_TOLERANCE = 1e-9
"""Singular values below this fraction of the largest count as zero (structural rank)."""

ALONE_TOLERANCE = 1e-6
"""An error is identifiable alone when its unit vector lies in the row space of ``A`` to this
tolerance (the norm of its component in the null space)."""

GROUP_COEFFICIENT_FLOOR = 1e-9
"""Coefficients of a base group smaller than this (scaled units) are dropped from the group."""

CORRELATION_THRESHOLD = 0.9
"""Pairs with a larger absolute posterior correlation are listed."""

OUTLIER_FAMILY_RATE = 0.01
"""Chance that a campaign without outliers lists one (Bonferroni over its rows)."""


@dataclass(frozen=True, eq=False)
class Identifiability:
    """Identifiability of the parameters from one campaign (see :func:`identifiability`).

    Attributes
    ----------
    rank : int
        Structural rank of the scaled Jacobian.
    n_equations, n_parameters : int
    singular_values : ndarray (min(m, n),)
        Of the scaled Jacobian, descending.
    base : ndarray of int (rank,)
        Columns of the base parameters (the first ``rank`` of the QR pivot order).
    status : ndarray of str (n,)
        ``"alone"`` (identifiable by itself), ``"combination"`` (only together with others) or
        ``"none"`` (no first-order effect on these measurements).
    groups : list of dict
        One per base parameter whose estimate absorbs others: ``{"base": j, "members":
        {k: coefficient}}`` in SI per SI: the base estimate identifies
        ``theta_j + sum_k coefficient_k theta_k``.
    condition_number : float
        Of the scaled Jacobian restricted to the base parameters (finite); above ~100 the
        estimates are unreliable.
    O1, O4 : float
        ``(prod s_i)^(1/r) / sqrt(m)`` and ``s_min^2 / s_max`` over the ``r`` nonzero singular
        values.
    """

    rank: int
    n_equations: int
    n_parameters: int
    singular_values: np.ndarray
    base: np.ndarray
    status: np.ndarray
    groups: list = field(default_factory=list)
    condition_number: float = np.inf
    O1: float = 0.0
    O4: float = 0.0

    @property
    def identifiable(self) -> np.ndarray:
        """Whether each parameter is identifiable by itself, (n,) bool."""
        return self.status == "alone"


def structural_rank(singular_values, tol: float = RANK_TOLERANCE) -> int:
    """Number of singular values above ``tol`` times the largest (0 for an all-zero matrix)."""
    s = np.asarray(singular_values, float)
    if s.size == 0 or not s[0] > 0:
        return 0
    return int(np.count_nonzero(s > tol * s[0]))


def observability_indices(singular_values, n_equations: int) -> tuple[float, float]:
    """O1 (Borm & Menq) and O4 (Nahvi & Hollerbach) from the nonzero singular values.

    .. math:: O_1 = \\frac{(\\prod_{i=1}^r s_i)^{1/r}}{\\sqrt{m}}, \\qquad O_4 = \\frac{s_r^2}{s_1}

    Parameters
    ----------
    singular_values : array_like (k,)
        Nonzero singular values of the scaled Jacobian, descending.
    n_equations : int
        ``m``, the number of scalar measurement equations.
    """
    s = np.asarray(singular_values, float)
    if s.size == 0:
        return 0.0, 0.0
    o1 = float(np.exp(np.mean(np.log(s))) / np.sqrt(n_equations))
    return o1, float(s[-1] ** 2 / s[0])


def base_groups(A, rank: int) -> tuple[np.ndarray, list[dict]]:
    """Base parameters by QR with column pivoting and the groups they absorb.

    With ``A P = Q [R11 R12]`` (``R11`` of size rank x rank), the columns outside the base
    are ``A_N = A_B R11^-1 R12``, so the base estimate of column ``j`` identifies
    ``u_j + sum_k (R11^-1 R12)_jk u_k`` (scaled units).

    Parameters
    ----------
    A : ndarray (m, n)
        Scaled Jacobian.
    rank : int

    Returns
    -------
    base : ndarray of int (rank,)
        Base columns, in pivot order.
    groups : list of dict
        ``{"base": j, "members": {k: c_jk}}`` for base columns that absorb others, scaled units.
    """
    n = A.shape[1]
    if rank == 0:
        return np.zeros(0, int), []
    _, R, piv = qr(A, mode="economic", pivoting=True)
    base, rest = piv[:rank], piv[rank:]
    if rest.size == 0:
        return base, []
    coef = np.linalg.solve(R[:rank, :rank], R[:rank, rank:n])  # (rank, n - rank)
    groups = []
    for i, j in enumerate(base):
        members = {int(k): float(c) for k, c in zip(rest, coef[i], strict=True) if abs(c) > GROUP_COEFFICIENT_FLOOR}
        if members:
            groups.append({"base": int(j), "members": members})
    return base, groups


def identifiability(A, prior_sigma=None) -> Identifiability:
    """Identifiability of the parameters of a campaign from its scaled Jacobian.

    Parameters
    ----------
    A : array_like (m, n)
        Scaled Jacobian (module docstring).
    prior_sigma : array_like (n,), optional
        The parameters' scales ``sigma_0`` (SI); with it the group coefficients are converted
        to SI per SI (``c_jk sigma_j / sigma_k``), else they stay in scaled units.

    Returns
    -------
    Identifiability
    """
    A = np.asarray(A, float)
    m, n = A.shape
    _, s, vt = np.linalg.svd(A, full_matrices=m < n)  # the whole null space, without an m x m U
    r = structural_rank(s)
    null = vt[r:]  # (n - r, n) orthonormal basis of the null space
    in_null = np.linalg.norm(null, axis=0) if null.size else np.zeros(n)
    effect = np.linalg.norm(A, axis=0) > RANK_TOLERANCE * max(s[0] if s.size else 0.0, 1e-300)
    status = np.where(~effect, "none", np.where(in_null < ALONE_TOLERANCE, "alone", "combination"))
    base, groups = base_groups(A, r)
    if prior_sigma is not None:
        sig = np.asarray(prior_sigma, float)
        for g in groups:
            g["members"] = {k: c * sig[g["base"]] / sig[k] for k, c in g["members"].items()}
    s_base = np.linalg.svd(A[:, base], compute_uv=False) if r else np.zeros(0)
    cond = float(s_base[0] / s_base[-1]) if r else np.inf
    o1, o4 = observability_indices(s[:r], m)
    return Identifiability(rank=r, n_equations=m, n_parameters=n, singular_values=s, base=base, status=status,
                           groups=groups, condition_number=cond, O1=o1, O4=o4)


def information(A, prior: bool = True, noise_factor: float = 1.0) -> np.ndarray:
    """Information matrix of the scaled parameters, ``A^T A / s^2 (+ I with the prior)``, (n, n)."""
    A = np.asarray(A, float)
    F = A.T @ A / noise_factor
    if prior:
        F[np.diag_indices_from(F)] += 1.0
    return F


def posterior_covariance(A, prior: bool = True, noise_factor: float = 1.0, free=None) -> np.ndarray:
    """Covariance of the estimate in scaled units, (n, n).

    * With the prior (MAP): ``(A^T A / s^2 + I)^-1``, the Bayesian posterior covariance; it is
      also the covariance of the estimation error ``u_hat - u`` over machines drawn from the
      prior.  Computed as ``V diag(s^2 / (s_i^2 + s^2)) V^T`` from the SVD of ``A``, which stays
      exact when ``s^2`` is tiny (noise-free data).
    * Without (``prior=False``): ``s^2 (A_F^T A_F)^-1`` on the free (base) columns ``free`` and
      zero elsewhere (fixed parameters are not estimated; their error is not in this matrix).

    ``noise_factor`` is the residual variance factor ``s^2`` (1 when the stated sigmas hold).
    """
    A = np.asarray(A, float)
    m, n = A.shape
    if prior:
        _, sv, vt = np.linalg.svd(A, full_matrices=m < n)
        s2 = np.zeros(n)
        s2[:sv.size] = sv**2
        return (vt.T * (noise_factor / (s2 + noise_factor))) @ vt if noise_factor > 0 else (vt.T * (s2 == 0)) @ vt
    free = np.arange(n) if free is None else np.asarray(free)
    P = np.zeros((n, n))
    if free.size:
        Af = A[:, free]
        P[np.ix_(free, free)] = noise_factor * np.linalg.inv(Af.T @ Af)
    return P


def effective_parameters(A, prior: bool = True, free=None) -> float:
    """Degrees of freedom the fit uses: the trace of the hat matrix.

    With the prior ``tr(A (A^T A + I)^-1 A^T) = sum s_i^2 / (s_i^2 + 1)`` (each direction counts
    by how much the data, not the prior, determine it); without, the number of free columns.
    """
    A = np.asarray(A, float)
    if not prior:
        return float(A.shape[1] if free is None else len(free))
    s = np.linalg.svd(A, compute_uv=False)
    return float(np.sum(s**2 / (s**2 + 1.0)))


def residual_variance(weighted_residuals, n_equations: int, n_effective: float) -> tuple[float | None, float]:
    """Residual variance factor ``s^2 = sum r^2 / (m - p)`` of weighted residuals.

    Returns
    -------
    s2 : float or None
        ``None`` when no degrees of freedom are left (``m - p <= 0``): then nothing can be said
        about the noise from the residuals, and the stated sigmas must be trusted.
    dof : float
        ``m - p``.
    """
    r = np.asarray(weighted_residuals, float)
    dof = float(n_equations - n_effective)
    if dof <= 1e-9:
        return None, dof
    return float(r @ r / dof), dof


def correlation_matrix(P) -> np.ndarray:
    """Correlations of a covariance matrix; rows of zero variance give zeros, (n, n)."""
    P = np.asarray(P, float)
    sd = np.sqrt(np.clip(np.diag(P), 0.0, None))
    inv = np.where(sd > 0, 1.0 / np.where(sd > 0, sd, 1.0), 0.0)
    return P * inv[:, None] * inv[None, :]


def strong_correlations(P, names, threshold: float = CORRELATION_THRESHOLD) -> list[dict]:
    """Parameter pairs with ``|correlation| > threshold``, strongest first.

    Returns
    -------
    list of dict
        ``{"a": name, "b": name, "correlation": float}``.
    """
    C = correlation_matrix(P)
    i, j = np.triu_indices_from(C, k=1)
    keep = np.abs(C[i, j]) > threshold
    order = np.argsort(-np.abs(C[i, j][keep]), kind="stable")
    return [{"a": names[a], "b": names[b], "correlation": float(C[a, b])}
            for a, b in zip(i[keep][order], j[keep][order], strict=True)]


def outlier_rows(weighted_residuals, row_of_equation, noise_factor: float = 1.0,
                 family_rate: float = OUTLIER_FAMILY_RATE) -> np.ndarray:
    """Rows whose weighted residual is improbably large for the noise.

    The sum of squares of a row's ``k`` weighted residuals is ``s^2 chi^2_k`` without outliers;
    a row is listed when it exceeds the ``1 - family_rate / n_rows`` quantile (so that a clean
    campaign lists none with probability ``1 - family_rate``).

    Parameters
    ----------
    weighted_residuals : array_like (m,)
    row_of_equation : array_like of int (m,)
        Measurement row of each equation (0 .. n_rows - 1).

    Returns
    -------
    ndarray of int
        The outlier rows, ascending.
    """
    r = np.asarray(weighted_residuals, float)
    rows = np.asarray(row_of_equation, int)
    n_rows = int(rows.max()) + 1 if rows.size else 0
    if n_rows == 0:
        return np.zeros(0, int)
    ss = np.bincount(rows, weights=r**2, minlength=n_rows)
    k = np.bincount(rows, minlength=n_rows)
    limit = noise_factor * chi2_quantile(1.0 - family_rate / n_rows, np.maximum(k, 1))
    return np.flatnonzero(ss > limit)
