"""Exact statistics of the norm of a 3-D Gaussian vector: the per-pose statistics of sigma_T and
sigma_R without sampling (paper Eq 25 and Sec 3; not in the paper: it samples).

The terminal twist is Gaussian with covariance ``J Sigma J^T`` (:func:`twist_covariance`), so each
of its 3-D parts ``x ~ N(0, C)`` has, with ``lambda`` the eigenvalues of ``C``:

* ``E|x|^2 = tr C`` and the mean ``E|x|`` a quadrature over the unit sphere in the eigenbasis
  (:func:`norm_mean`, with its gradient in ``lambda`` for the tolerance design);
* its percentiles the root of ``P(|x| <= r) = p`` by Halley's method, the distribution a quadrature
  over the sphere of chi-square tails (:func:`exact_norm_stats`).

Lengths in m, angles in rad; shapes with leading batch axes (``...``).
"""

from __future__ import annotations

import math

import numpy as np

from hkmu.core.distributions import chi2_quantile, special
from hkmu.core.linalg import single_threaded_blas
from hkmu.core.screws import ANGULAR, LINEAR
from hkmu.statistics.memo import MEMO, Memo

PERCENTILE = 99.73
"""The stable high percentile reported per pose (3 sigma of a normal variable)."""




def _sphere_rule(n: int = 20):
    """Gauss-Legendre rule on one octant of the unit sphere, normalised to a mean over directions.

    Returns the squared components of the nodes (k, 3) and weights (k,) summing to 1.
    """
    x, w = np.polynomial.legendre.leggauss(n)
    t = (x + 1) * np.pi / 4  # [0, pi/2]
    wt = w * np.pi / 4
    th, ph = np.meshgrid(t, t, indexing="ij")
    wth, wph = np.meshgrid(wt, wt, indexing="ij")
    u = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1).reshape(-1, 3)
    weights = (wth * wph * np.sin(th)).reshape(-1)
    return u**2, weights / weights.sum()


_U2, _W = _sphere_rule(20)
_COARSE = (_sphere_rule(6), _sphere_rule(12))
_SQRT_2_PI = math.sqrt(2.0 / math.pi)
_SQRT_HALF = math.sqrt(0.5)


def sphere_rule() -> tuple[np.ndarray, np.ndarray]:
    """The rule of :func:`exact_norm_stats`: squared node components (k, 3) and weights (k,), for
    code that differentiates the same quadrature (:mod:`hkmu.design.tolerancing`)."""
    return _U2, _W


def norm_mean(lam) -> np.ndarray:
    r"""Exact :math:`E\lVert x\rVert` of :math:`x \sim N(0, \mathrm{diag}(\lambda))` from the eigenvalues
    ``lam`` (..., 3) >= 0: :math:`2\sqrt{2/\pi}\,R_G(\lambda_1, \lambda_2, \lambda_3)`.

    The mean over directions of :math:`b(w) = (\sum_i \lambda_i w_i^2)^{1/2}` is Carlson's symmetric
    elliptic integral :math:`R_G` (the same integral gives the area of an ellipsoid), exact where
    a quadrature on the sphere loses digits near a rank-1 covariance (a kink of ``b``).
    """
    lam = np.maximum(np.asarray(lam, float), 0.0)
    return 2 * _SQRT_2_PI * special().elliprg(lam[..., 0], lam[..., 1], lam[..., 2])


def norm_mean_gradient(lam) -> np.ndarray:
    r"""Derivatives of :func:`norm_mean` with respect to the eigenvalues, (..., 3).

    .. math:: \frac{\partial R_G(x, y, z)}{\partial z} = \tfrac14\big(R_F(x, y, z)
              - \tfrac{z}{3} R_D(x, y, z)\big)

    (and cyclically).  The derivative is infinite where the other two eigenvalues vanish (a
    rank-1 covariance); they are floored at 1e-12 of the largest, which keeps it finite.  Where
    all three vanish it is reported as infinite (computed at 1, without overflow).
    """
    lam = np.maximum(np.asarray(lam, float), 0.0)
    zero = lam.max(axis=-1, keepdims=True) <= 0.0
    lam = np.where(zero, 1.0, lam)
    floor = 1e-12 * lam.max(axis=-1, keepdims=True)
    lf = np.maximum(lam, floor)
    out = np.empty_like(lf)
    for i, (j, k) in enumerate(((1, 2), (0, 2), (0, 1))):
        x, y, z = lf[..., j], lf[..., k], lf[..., i]
        out[..., i] = 0.25 * (special().elliprf(x, y, z) - z * special().elliprd(x, y, z) / 3.0)
    return np.where(zero, np.inf, 2 * _SQRT_2_PI * out)


CHI3_PDF_ZERO_ABOVE = 40.0
"""``x^2 exp(-x^2/2)`` is below the smallest double from about x = 38.9: :func:`chi3_pdf` evaluates
larger arguments at this one (0.0) instead of overflowing ``x * x``."""


def chi3_pdf(x) -> np.ndarray:
    r"""Density of the :math:`\chi_3` law, :math:`\sqrt{2/\pi}\,x^2 e^{-x^2/2}`."""
    x = np.minimum(np.asarray(x, float), CHI3_PDF_ZERO_ABOVE)  # beyond it the density is 0.0 in doubles
    return _SQRT_2_PI * x * x * np.exp(-0.5 * x * x)


def exact_norm_stats(C, percentile: float = PERCENTILE, rtol: float = 1e-12) -> dict[str, np.ndarray]:
    r"""Mean, RMS and a percentile of :math:`\lVert x \rVert`, :math:`x \sim N(0, C)`, C (..., 3, 3).

    Write :math:`x = \Lambda^{1/2} z` in the eigenbasis of C with :math:`z = \rho\,w`
    standard normal (:math:`\rho \sim \chi_3`, direction :math:`w` uniform on the sphere).
    Then :math:`\lVert x\rVert = \rho\,b(w)` with :math:`b(w)^2 = \sum_i \lambda_i w_i^2`, so

    .. math::
        P(\lVert x\rVert \le r) = \overline{F_{\chi_3}(r / b(w))},\qquad
        E\lVert x\rVert = 2\sqrt{2/\pi}\;\overline{b(w)},

    the mean exactly (:func:`norm_mean`, Carlson's :math:`R_G`), the distribution's mean
    over directions by a Gauss rule on the sphere; smooth even for a singular C.  The
    percentile by Halley's method (:func:`_norm_percentile`), started from the moment-matched
    :math:`c\,\chi^2_\nu` approximation of :math:`\lVert x\rVert^2`, to the relative tolerance
    ``rtol`` of the rule's equation; the rule itself is exact to round-off for an isotropic C and
    within 1.2e-11 (rank 2) and 9.2e-10 (rank 1) of the closed forms of singular ones (tested).
    ``RMS = sqrt(tr C)``.  The last results are kept by the content of ``C``
    (:class:`hkmu.statistics.memo.Memo`).

    Returns
    -------
    dict with ``mean``, ``rms``, ``p`` (the percentile), each shape (...); same unit as sqrt(C).
    """
    C = np.asarray(C, float)

    def compute() -> dict:
        with single_threaded_blas():
            lam = np.maximum(np.linalg.eigvalsh(C), 0.0)
            batch = lam.shape[:-1]
            lam = lam.reshape(-1, 3)
            b = np.sqrt(lam @ _U2.T)  # (P, k): b(w) at the nodes
            mean = norm_mean(lam)
            p = _norm_percentile(lam, b, percentile / 100.0, rtol).reshape(batch)
        return {"stats": {"mean": mean.reshape(batch), "rms": np.sqrt(np.trace(C, axis1=-2, axis2=-1)), "p": p}}

    return MEMO.get(Memo.key(C, kind="exact", percentile=percentile, rtol=rtol), compute)["stats"]


def _norm_percentile(lam: np.ndarray, b: np.ndarray, p: float, rtol: float, rules=None,
                     weights: np.ndarray | None = None) -> np.ndarray:
    r"""The root ``r`` of :math:`\overline{F_{\chi_3}(r / b)} = p` per row, by Halley's method.

    ``lam`` (P, 3) ascending eigenvalues, ``b`` (P, k) the scale at the nodes of the rule
    with ``weights`` (default the fine rule ``_W``); ``rules`` the coarser rules to start from.
    The start: the moment-matched :math:`c\,\chi^2_\nu` quantile, refined on coarser rules
    of the sphere (``_COARSE``: 36, then 144 nodes; their roots are within 2e-4 and 2e-6).
    Halley's error falls as the cube of its step
    (relative error after a step of relative size ``s`` below ``1000 s^3``, safely), so the
    iteration stops for a pose once that bound is below ``rtol``.
    """
    s1, s2 = lam.sum(-1), (lam**2).sum(-1)
    pos = s1 > 0
    r = np.zeros(len(lam))
    c = np.where(pos, s2 / np.where(pos, s1, 1.0), 1.0)
    nu = np.where(pos, s1**2 / np.where(pos, s2, 1.0), 1.0)
    r[pos] = np.sqrt(c[pos] * chi2_quantile(p, nu[pos]))
    q3 = chi2_quantile(p, 3)
    lo, hi = np.sqrt(lam[:, 0] * q3), np.sqrt(lam[:, 2] * q3)
    active = np.flatnonzero(pos)
    lam, lo, hi, ra = lam[active], lo[active], hi[active], r[active]
    for u2, w in (_COARSE if rules is None else rules):  # each rule's root starts the next, finer one
        ra = _halley(ra, 1.0 / np.maximum(np.sqrt(lam @ u2.T), 1e-300), w, p, lo, hi, 1e-6)
    r[active] = _halley(ra, 1.0 / np.maximum(b[active], 1e-300), _W if weights is None else weights, p, lo, hi, rtol)
    return r


def _halley(r: np.ndarray, inv_b: np.ndarray, weights: np.ndarray, p: float, lo: np.ndarray, hi: np.ndarray,
            rtol: float, max_iter: int = 30) -> np.ndarray:
    r"""Halley's iteration for :math:`\sum_k w_k F_{\chi_3}(r\,/\,b_k) = p`, rows (A,), nodes (A, k).

    With :math:`x = r/b`, :math:`e = \exp(-x^2/2)` and :math:`g = \sqrt{2/\pi}\,x\,e`:
    :math:`F_{\chi_3}(x) = \mathrm{erf}(x/\sqrt 2) - g`, :math:`f_{\chi_3}(x) = g\,x` and
    :math:`f_{\chi_3}'(x) = g\,(2 - x^2)`, all from one exponential; the iterates are kept in
    ``[lo, hi]`` (the quantiles of :math:`\sqrt{\lambda_{min}}\,\chi_3` and
    :math:`\sqrt{\lambda_{max}}\,\chi_3`, which bracket the root).
    """
    r = r.copy()
    active = np.arange(len(r))
    stop = (rtol / 1000.0) ** (1.0 / 3.0)
    for _ in range(max_iter):
        if active.size == 0:
            break
        rr, ib = r[active], inv_b[active]
        x = rr[:, None] * ib
        x2 = x * x
        g = _SQRT_2_PI * x * np.exp(-0.5 * x2)
        F = (special().erf(x * _SQRT_HALF) - g) @ weights - p
        gx = g * ib
        f = (gx * x) @ weights
        fp = (gx * ib * (2.0 - x2)) @ weights
        den = 2.0 * f * f - F * fp
        step = np.where(den > 0, 2.0 * F * f / np.where(den > 0, den, 1.0), F / np.where(f > 0, f, np.inf))
        new = np.clip(rr - step, lo[active], hi[active])
        r[active] = new
        active = active[np.abs(new - rr) > stop * rr]
    return r


def twist_covariance(J, sigmas) -> np.ndarray:
    """Covariance ``J diag(sigma^2) J^T`` of the terminal twist, (..., 6, 6)."""
    J = np.asarray(J, float)
    return np.einsum("...ik,k,...jk->...ij", J, np.asarray(sigmas, float) ** 2, J)


def exact_stats(J, sigmas, percentile: float = PERCENTILE, rtol: float = 1e-12) -> dict[str, dict[str, np.ndarray]]:
    """Exact per-pose statistics of sigma_T (m) and sigma_R (rad) for maps J (..., 6, n)
    (the percentile to the relative tolerance ``rtol``, see :func:`exact_norm_stats`)."""
    C = twist_covariance(J, sigmas)
    return {"sigma_T": exact_norm_stats(C[..., LINEAR, LINEAR], percentile, rtol),
            "sigma_R": exact_norm_stats(C[..., ANGULAR, ANGULAR], percentile, rtol)}


def coarse_norm_percentile(lam: np.ndarray, p: float) -> np.ndarray:
    """A quick percentile ``p`` (a fraction) of ``|x|`` per row of ascending eigenvalues ``lam`` (P, 3):
    the coarsest rule of the sphere, to a relative 1e-3 (for bounds that decide work, not results)."""
    u2, weights = _COARSE[0]
    return _norm_percentile(lam, np.sqrt(lam @ u2.T), p, 1e-3, rules=(), weights=weights)
