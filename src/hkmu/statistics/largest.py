r"""The largest Monte Carlo estimate of an index over many poses, without sampling every pose in full.

:func:`largest_estimate` returns the same float as the maximum over the poses of
:func:`hkmu.statistics.accuracy.monte_carlo`'s estimate of the mean (or RMS) of ``sigma_T`` or
``sigma_R``.  It samples the poses block by block of ``SAMPLE_BLOCK`` samples and drops, before each
block, every pose whose final estimate is then bounded below the largest one: branch and bound,
each bound failing with a probability below ``eps`` per pose, side and block.  Two upper bounds:

* **alone** (:func:`_final_bounds`): the mean of :math:`\lVert x\rVert` over the ``R`` samples still
  to come is :math:`\sqrt{\lambda_{max}/R}`-Lipschitz in the standard normal draws behind them, so it
  exceeds :math:`E\lVert x\rVert + t`, :math:`t = \sqrt{2\lambda_{max}\ln(1/\epsilon)/R}`, with
  probability below :math:`\epsilon` (Gaussian concentration);
* **against a leader** (:func:`_pair_excess`, mean only): a pose ``p`` and a leader ``q`` (sampled
  in full first) see the same draws, so the sum still to come at ``p`` is the leader's (known) plus
  that of :math:`d = \lVert A_p z\rVert - \lVert A_q z\rVert`, whose mean is the difference of their
  exact means and which is small where the two maps are close: :math:`|d| \le \lVert (A_p - A_q) z
  \rVert`.  A Chernoff bound on its sum (below) is then far tighter than the bound alone where the
  largest estimate is flat over many poses.

The bound on ``d``: with :math:`W = (A_p - A_q) z` (3-D, covariance :math:`E E^T` of largest
eigenvalue :math:`a^2` and trace :math:`T`), :math:`X = d - \mu`, :math:`\mu = E d`:
:math:`e^v \le 1 + v + \tfrac{v^2}{2} e^{|v|}` gives
:math:`E e^{\theta X} \le 1 + \tfrac{\theta^2}{2} E[X^2 e^{\theta |X|}]`, and with :math:`E X^2 \le
E d^2 \le E\lVert W\rVert^2 = T` and :math:`|X| \le \lVert W\rVert + |\mu| \le a G + |\mu|`
(:math:`G \sim \chi_3`, :math:`y^2 (e^{\theta y} - 1)` increasing):

.. math::
    \ln E e^{\theta X} \le \ln\!\Big(1 + \tfrac{u^2}{2}\big(\tau + k(u, \beta)\big)\Big), \quad
    u = \theta a,\ \tau = T / a^2,\ \beta = |\mu| / a,\
    k(u, \beta) = E\big[(G + \beta)^2 (e^{u (G + \beta)} - 1)\big],

so :math:`P(\sum_R X > x) \le \epsilon` for
:math:`x = a \min_u \big(R \ln(1 + \tfrac{u^2}{2}(\tau + k)) + \ln(1/\epsilon)\big) / u`
(``k`` tabulated on a grid of ``u`` and of ``beta`` rounded up).  Where both bounds are used each
has ``eps / 2``.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from hkmu.core.linalg import THREADS, ChunkPool
from hkmu.statistics.accuracy import (
    INDEX_ROWS,
    INDICES,
    SAMPLE_BLOCK,
    _squared_norms,
    row_plan,
    standard_normals,
)
from hkmu.statistics.gaussian_norm import norm_mean

LEADERS = 4
"""Poses of the largest exact statistic that :func:`largest_estimate` samples in full first."""
PAIR_U = np.geomspace(2e-3, 1.0, 56)
"""The ``u = theta a`` at which the Chernoff bound of :func:`_pair_excess` is evaluated (any ``u`` gives a
valid bound; the grid's ratio 1.12 keeps the smallest within 1 % of the optimum)."""
PAIR_BETA_STEP, PAIR_BETA_MAX = 0.05, 4.0
"""``beta = |mu| / a`` is rounded up to this step; above the maximum the pair bound is not used."""


def largest_estimate(J, sigmas, n_samples: int, seed: int, index: str, statistic: str, lam, *, eps: float,
                     chunk: int = 32, workers: int = THREADS, progress: Callable[[int, int], None] | None = None
                     ) -> tuple[float, int]:
    r"""The largest Monte Carlo estimate of ``statistic`` of ``index`` over the poses of J: the same float as
    the maximum of :func:`hkmu.statistics.accuracy.monte_carlo`'s, sampling the poses that can still
    hold it, block by block (see the module docstring).

    The ``LEADERS`` poses of the largest exact statistic are sampled in full first; the largest of
    their estimates bounds the largest from below.  Before each block, a pose whose final estimate is
    then bounded below it, or below another pose's lower bound, is dropped.  The sums are those of
    ``monte_carlo``'s tallies (the same products, see :meth:`RowPlan.restricted`, and block sums), so
    the largest is the same float.

    Parameters
    ----------
    J : ndarray (P, 6, n)
        Error maps of the poses that can hold the largest estimate (P >= 1).
    sigmas : ndarray (n,)
        Standard deviations of the errors, SI.
    n_samples, seed : int
        As ``monte_carlo``.
    index : {"sigma_T", "sigma_R"}
    statistic : {"mean", "rms"}
    lam : ndarray (P, 3)
        Ascending eigenvalues of the index's 3 x 3 covariance at each pose, m^2 or rad^2.
    eps : float
        Probability per pose, side and block that a bound fails.
    chunk, workers : int
        Poses per product and threads (results do not depend on them).
    progress : callable(done, total), optional
        Blocks done of all.

    Returns
    -------
    largest : float
        The largest estimate, m (``sigma_T``) or rad (``sigma_R``).
    pose_blocks : int
        How many (pose, block) products were computed (of P x blocks).
    """
    if statistic not in ("mean", "rms") or index not in INDICES:
        raise ValueError(f"the largest estimate is of the mean or rms of {', '.join(INDICES)}, got {statistic!r}, "
                         f"{index!r}")
    J = np.ascontiguousarray(J, dtype=float)
    lam = np.asarray(lam, float)
    if J.ndim != 3 or J.shape[0] < 1 or lam.shape != (J.shape[0], 3) or not np.isfinite(lam).all():
        raise ValueError(f"need maps (P >= 1, 6, n) and finite eigenvalues (P, 3), got {J.shape} and {lam.shape}")
    if not (0.0 < eps < 1.0 and n_samples >= 1):
        raise ValueError(f"need 0 < eps < 1 and n_samples >= 1, got {eps} and {n_samples}")
    lam = np.maximum(lam, 0.0)
    plan = row_plan(np.ones(J.shape[-2:], bool)).restricted((index,))
    Z, sigmas = standard_normals(n_samples, J.shape[-1], seed, workers=workers), np.asarray(sigmas, float)
    center = norm_mean(lam) if statistic == "mean" else lam.sum(-1)
    total, starts = np.zeros(len(J)), range(0, n_samples, SAMPLE_BLOCK)
    leaders = np.argsort(-center, kind="stable")[:LEADERS]
    active = np.setdiff1d(np.arange(len(J)), leaders)
    pair = None if statistic != "mean" else _Pairs.of(J, sigmas, index, center, leaders, active)
    side_eps = eps if pair is None else eps / 2
    with ChunkPool(workers) as pool:

        def block_sums(rows: np.ndarray, b: int) -> np.ndarray:
            """Sums over block ``b`` of the values (mean) or squares (rms) at the poses ``rows``, (k,)."""
            Ja, Db, part = J[rows], Z[b:b + SAMPLE_BLOCK] * sigmas, np.empty(len(rows))  # draw_samples' floats

            def run(chunk_rows: slice) -> None:
                sq = _squared_norms(plan.split(Ja[chunk_rows]), Db, plan, chunk_rows.stop - chunk_rows.start,
                                    (index,))[index]
                if statistic == "mean":
                    np.sqrt(sq, out=sq)
                part[chunk_rows] = sq.sum(-1)

            pool.run(len(rows), min(chunk, -(-len(rows) // max(workers, 1))), run)
            return part

        leader_blocks = np.empty((len(starts), len(leaders)))
        for k, b in enumerate(starts):  # the leaders in full
            leader_blocks[k] = block_sums(leaders, b)
            total[leaders] += leader_blocks[k]
        leader_rest = np.cumsum(leader_blocks[::-1], axis=0)[::-1]  # (blocks, leaders): their sums from block k on
        best = _final_bounds(total[leaders], center[leaders], lam[leaders, -1], statistic, n_samples, 0, eps)[0].max()
        done = len(leaders) * len(starts)
        for k, b in enumerate(starts):
            lo, hi = _final_bounds(total[active], center[active], lam[active, -1], statistic, n_samples,
                                   n_samples - b, side_eps)
            if pair is not None:
                hi = np.minimum(hi, pair.upper(active, total[active], leader_rest[k], n_samples, n_samples - b,
                                               side_eps))
            top = max(best, lo.max(initial=-np.inf))
            active = active[hi >= top - 1e-12 * abs(top)]  # the slack: round-off of the bounds
            if active.size == 0:
                break
            total[active] += block_sums(active, b)
            done += len(active)
            if progress is not None:
                progress(k + 1, len(starts))
    final = _final_bounds(total[active], center[active], lam[active, -1], statistic, n_samples, 0, eps)[0]
    return float(max(best, final.max(initial=-np.inf))), done


def _final_bounds(total: np.ndarray, center: np.ndarray, lam_max: np.ndarray, statistic: str, n: int, rest: int,
                  eps: float) -> tuple[np.ndarray, np.ndarray]:
    """Bounds (lo, hi), each (k,), of the final estimates of ``statistic`` over ``n`` samples from the sums
    ``total`` (k,) of the first ``n - rest`` (values for the mean, squares for the RMS) and the exact
    ``center`` (k,) (mean; mean square), each pose alone (see the module docstring)."""
    if rest == 0:
        final = total / n
        final = final if statistic == "mean" else np.sqrt(final)
        return final, final
    t = np.sqrt(2.0 * lam_max * math.log(1.0 / eps) / rest)
    if statistic == "mean":
        return (total + rest * (center - t)) / n, (total + rest * (center + t)) / n
    low = np.maximum(np.sqrt(np.maximum(center - lam_max / rest, 0.0)) - t, 0.0)
    return np.sqrt((total + rest * low**2) / n), np.sqrt((total + rest * (np.sqrt(center) + t) ** 2) / n)


@dataclass(frozen=True, eq=False)
class _Pairs:
    """Each pose's nearest leader and the constants of its pair bound (see the module docstring),
    every array (P,) indexed by pose.

    Attributes
    ----------
    leader : ndarray of int   the nearest leader (least ``T``), a position in the leaders.
    mu : ndarray              the exact mean of the pose less the leader's, m or rad.
    a : ndarray               ``sqrt`` of the largest eigenvalue of ``E E^T``, m or rad.
    tau : ndarray             ``T / a^2``, in [1, 3].
    beta_col : ndarray of int the column of :func:`_pair_moments` of ``beta = |mu| / a`` rounded up;
                              -1 where the pair bound is not used.
    """

    leader: np.ndarray
    mu: np.ndarray
    a: np.ndarray
    tau: np.ndarray
    beta_col: np.ndarray

    @classmethod
    def of(cls, J: np.ndarray, sigmas: np.ndarray, index: str, center: np.ndarray, leaders: np.ndarray,
           poses: np.ndarray) -> _Pairs:
        """For ``poses`` (k,) of the maps J (P, 6, n): the leader (a position in ``leaders``) whose map of
        ``index``'s rows, scaled by ``sigmas`` (n,), is nearest (least trace of ``E E^T``), and ``mu``
        (the difference of the exact means ``center``), ``a``, ``tau``, ``beta``'s table column."""
        P = len(J)
        leader = np.zeros(P, int)
        a, tau, mu = np.zeros(P), np.ones(P), np.zeros(P)
        col = np.full(P, -1)  # -1: no pair bound
        if poses.size:
            rows = list(INDEX_ROWS[index])
            A = J[:, rows, :] * sigmas  # (P, 3, n)
            T = np.stack([((A[poses] - A[q]) ** 2).sum(axis=(1, 2)) for q in leaders], axis=1)  # (k, leaders)
            leader[poses] = np.argmin(T, axis=1)
            E = A[poses] - A[leaders[leader[poses]]]
            a2 = np.linalg.eigvalsh(E @ np.swapaxes(E, 1, 2))[:, -1]
            a[poses] = np.sqrt(np.maximum(a2, 0.0))
            mu[poses] = center[poses] - center[leaders[leader[poses]]]
            ok = a[poses] > 0
            sel = poses[ok]
            tau[sel] = T[ok, leader[sel]] / a[sel] ** 2
            beta = np.abs(mu[sel]) / a[sel]
            usable = beta <= PAIR_BETA_MAX
            col[sel[usable]] = np.ceil(beta[usable] / PAIR_BETA_STEP).astype(int)  # rounded up: k grows with beta
        return cls(leader, mu, a, tau, col)

    def upper(self, poses: np.ndarray, total: np.ndarray, leader_rest: np.ndarray, n: int, rest: int,
              eps: float) -> np.ndarray:
        """Upper bounds (k,) of the final mean estimates at ``poses`` from their sums ``total`` (k,) of the
        first ``n - rest`` samples and the leaders' sums ``leader_rest`` (leaders,) of the other ``rest``;
        ``inf`` where the pair bound is not used."""
        col = self.beta_col[poses]
        out = np.full(len(poses), np.inf)
        use = col >= 0
        if rest == 0 or not use.any():
            return out
        p = poses[use]
        excess = self.a[p] * _pair_excess(rest, self.tau[p], col[use], math.log(1.0 / eps))
        out[use] = (total[use] + leader_rest[self.leader[p]] + rest * self.mu[p] + excess) / n
        return out


def _pair_excess(rest: int, tau: np.ndarray, col: np.ndarray, log_inv_eps: float) -> np.ndarray:
    """``min_u (rest ln(1 + u^2 (tau + k(u, beta)) / 2) + ln(1/eps)) / u`` (k,), in units of ``a`` (see
    the module docstring); ``col`` (k,) the rounded-up ``beta``'s column of :func:`_pair_moments`."""
    k = _pair_moments()[:, col]  # (U, k)
    u = PAIR_U[:, None]
    return np.min((rest * np.log1p(0.5 * u**2 * (tau + k)) + log_inv_eps) / u, axis=0)


@functools.cache
def _pair_moments() -> np.ndarray:
    """``k(u, beta) = E[(G + beta)^2 (exp(u (G + beta)) - 1)]``, ``G ~ chi_3``, at ``PAIR_U`` x the
    ``beta`` grid (0 to ``PAIR_BETA_MAX`` by ``PAIR_BETA_STEP``): (U, B).  Simpson's rule on [0, 30]
    (beyond, the integrand is below 1e-170), raised by 1e-6 relative: an upper bound of the integral."""
    g = np.linspace(0.0, 30.0, 1501)
    w = np.full(g.size, 2.0)
    w[1::2], w[0], w[-1] = 4.0, 1.0, 1.0
    w *= (g[1] - g[0]) / 3.0 * math.sqrt(2.0 / math.pi) * g**2 * np.exp(-0.5 * g**2)
    beta = np.arange(0.0, PAIR_BETA_MAX + PAIR_BETA_STEP / 2, PAIR_BETA_STEP)
    y = g[None, :] + beta[:, None]  # (B, G)
    y2w = y**2 * w
    return np.stack([(np.expm1(u * y) * y2w).sum(axis=1) for u in PAIR_U]) * (1.0 + 1e-6)
