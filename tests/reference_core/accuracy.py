# ruff: noqa
# Frozen copy of src/hkmu/accuracy.py at commit 55d592e (before issue 14): the baseline of the
# benchmarks and of the tests that check the fast paths give the same results. Do not edit.
"""Composite error indices and their statistics over the workspaces (paper Sec 3, Eq 25).

* :func:`cei`: ``sigma_T`` and ``sigma_R``, the norms of the linear and angular parts of
  the terminal error twist (Eq 25).
* Source errors are independent, ``N(0, sigma_k^2)`` with ``sigma_k = tol_k / 6``; a Monte
  Carlo sample is one built machine, its error vector the same at every pose.
* :func:`monte_carlo`: the samples are drawn once (fixed seed, in fixed blocks) and every
  pose is evaluated against all of them with one matrix product per chunk of poses
  (two worker threads with single-threaded BLAS); results do not depend on the chunking.
* :func:`exact_norm_stats`: the twist is Gaussian with covariance ``J Sigma J^T``, so the
  mean, RMS and percentiles of the norm of its 3-D parts follow without sampling (a
  quadrature over the sphere in the eigenbasis of the 3 x 3 covariance).
* :func:`variance_shares`: each error's, limb's and module's share of ``E sigma^2``.
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from scipy.special import erf
from scipy.stats import chi2

from hkmu import paper
from .errors import ErrorModel
from .kinematics import inverse_kinematics
from .screws import ANGULAR, LINEAR

PERCENTILE = 99.73
"""The stable high percentile reported per pose (3 sigma of a normal variable)."""
SAMPLE_BLOCK = 4096
"""Samples are drawn in blocks of this size, block k from the seed (seed, k)."""
MAX_SAMPLES = 2_000_000
FULL_SORT_SAMPLES = 20_000
"""Up to this many samples the percentile comes from a full partition of all values."""


def cei(twist) -> tuple[np.ndarray, np.ndarray]:
    r"""Composite error indices of Eq (25) of terminal twists ``(omega, v)`` (..., 6).

    .. math:: \sigma_T = \lVert v \rVert,\qquad \sigma_R = \lVert \omega \rVert

    Returns ``(sigma_T, sigma_R)`` in m and rad, each shape (...).
    """
    t = np.asarray(twist, float)
    return np.linalg.norm(t[..., LINEAR], axis=-1), np.linalg.norm(t[..., ANGULAR], axis=-1)


# ---------------------------------------------------------------------------------------
# Grids
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Grid:
    """A workspace study grid: one (a, b) plane per height z0.

    Attributes
    ----------
    workspace : str
        ``"orientation"`` (a = psi, b = theta, deg; x0 = y0 = 0) or ``"position"``
        (a = x0, b = y0, m; psi = theta = 0).
    planes : ndarray (n_planes,)   z0, m.
    a, b : ndarray (n,), (m,)   the two grid coordinates (deg or m).
    poses : ndarray (n_planes, n, m, 5)   (psi, theta, x0, y0, z0), rad and m.
    reachable : ndarray of bool (n_planes, n, m)
    """

    workspace: str
    planes: np.ndarray
    a: np.ndarray
    b: np.ndarray
    poses: np.ndarray
    reachable: np.ndarray
    a_label: str
    b_label: str

    @property
    def shape(self):
        return self.reachable.shape

    def fill(self, values) -> np.ndarray:
        """Grid-shaped array from values at the reachable poses (in ``poses[reachable]`` order), NaN elsewhere."""
        arr = np.full(self.shape, np.nan)
        arr[self.reachable] = values
        return arr


def study_grid(machine, workspace: str, n: int = 21, planes=paper.WORKING_PLANES_M) -> Grid:
    """The paper's grids: orientation psi, theta in [-40, 40] deg, or position x0 in [-0.10, 0.10],
    y0 in [-0.17, 0.17] m, each at the planes z0 = 0.15, 0.25, 0.35 m, ``n x n`` points."""
    if not 2 <= n <= 401:
        raise ValueError(f"grid resolution must be in [2, 401] points per axis, got {n}")
    planes = np.asarray(planes, float)
    if workspace == "orientation":
        lim = paper.ORIENTATION_GRID_DEG
        a = b = np.linspace(-lim, lim, n)
        A, B, Z = np.meshgrid(np.radians(a), np.radians(b), planes, indexing="ij")
        poses = np.stack([A, B, 0 * A, 0 * A, Z], -1)
        labels = ("psi (deg)", "theta (deg)")
    elif workspace == "position":
        a = np.linspace(*paper.WORKSPACE_RANGES["x_m"], n)
        b = np.linspace(*paper.WORKSPACE_RANGES["y_m"], n)
        A, B, Z = np.meshgrid(a, b, planes, indexing="ij")
        poses = np.stack([0 * A, 0 * A, A, B, Z], -1)
        labels = ("x0 (m)", "y0 (m)")
    else:
        raise ValueError(f"workspace must be orientation or position, got {workspace!r}")
    poses = np.moveaxis(poses, 2, 0)  # (n_planes, n, n, 5)
    reachable = inverse_kinematics(machine, poses).reachable
    return Grid(workspace=workspace, planes=planes, a=a, b=b, poses=poses, reachable=reachable,
                a_label=labels[0], b_label=labels[1])


# ---------------------------------------------------------------------------------------
# Exact statistics of the norm of a 3-D Gaussian
# ---------------------------------------------------------------------------------------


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
_SQRT_2_PI = math.sqrt(2.0 / math.pi)


def _chi3_cdf(x):
    return erf(x / math.sqrt(2.0)) - _SQRT_2_PI * x * np.exp(-0.5 * x**2)


def _chi3_pdf(x):
    return _SQRT_2_PI * x**2 * np.exp(-0.5 * x**2)


def exact_norm_stats(C, percentile: float = PERCENTILE) -> dict[str, np.ndarray]:
    r"""Mean, RMS and a percentile of :math:`\lVert x \rVert`, :math:`x \sim N(0, C)`, C (..., 3, 3).

    Write :math:`x = \Lambda^{1/2} z` in the eigenbasis of C with :math:`z = \rho\,w`
    standard normal (:math:`\rho \sim \chi_3`, direction :math:`w` uniform on the sphere).
    Then :math:`\lVert x\rVert = \rho\,b(w)` with :math:`b(w)^2 = \sum_i \lambda_i w_i^2`, so

    .. math::
        P(\lVert x\rVert \le r) = \overline{F_{\chi_3}(r / b(w))},\qquad
        E\lVert x\rVert = 2\sqrt{2/\pi}\;\overline{b(w)},

    means over directions taken by a Gauss rule on the sphere; smooth even for a singular
    C.  The percentile by Newton's method, started from the moment-matched
    :math:`c\,\chi^2_\nu` approximation of :math:`\lVert x\rVert^2`.  ``RMS = sqrt(tr C)``.

    Returns
    -------
    dict with ``mean``, ``rms``, ``p`` (the percentile), each shape (...); same unit as sqrt(C).
    """
    C = np.asarray(C, float)
    lam = np.maximum(np.linalg.eigvalsh(C), 0.0)
    batch = lam.shape[:-1]
    lam = lam.reshape(-1, 3)
    b = np.sqrt(lam @ _U2.T)  # (P, k): b(w) at the nodes
    mean = 2 * _SQRT_2_PI * (b @ _W)
    p = percentile / 100.0
    s1, s2 = lam.sum(-1), (lam**2).sum(-1)
    pos = s1 > 0
    r = np.zeros(len(lam))
    c = np.where(pos, s2 / np.where(pos, s1, 1.0), 1.0)
    nu = np.where(pos, s1**2 / np.where(pos, s2, 1.0), 1.0)
    r[pos] = np.sqrt(c[pos] * chi2.ppf(p, nu[pos]))
    lo = np.sqrt(lam[:, 0] * chi2.ppf(p, 3))
    hi = np.sqrt(lam[:, 2] * chi2.ppf(p, 3))
    active = np.flatnonzero(pos)
    inv_b = 1.0 / np.maximum(b, 1e-300)
    for _ in range(30):
        rr = r[active]
        xb = rr[:, None] * inv_b[active]
        F = _chi3_cdf(xb) @ _W
        f = (_chi3_pdf(xb) * inv_b[active]) @ _W
        new = np.clip(rr - (F - p) / np.where(f > 0, f, np.inf), lo[active], hi[active])
        r[active] = new
        active = active[np.abs(new - rr) > 1e-12 * rr]
        if active.size == 0:
            break
    return {"mean": mean.reshape(batch), "rms": np.sqrt(np.trace(C, axis1=-2, axis2=-1)),
            "p": r.reshape(batch)}


def twist_covariance(J, sigmas) -> np.ndarray:
    """Covariance ``J diag(sigma^2) J^T`` of the terminal twist, (..., 6, 6)."""
    J = np.asarray(J, float)
    return np.einsum("...ik,k,...jk->...ij", J, np.asarray(sigmas, float) ** 2, J)


def exact_stats(J, sigmas, percentile: float = PERCENTILE) -> dict[str, dict[str, np.ndarray]]:
    """Exact per-pose statistics of sigma_T (m) and sigma_R (rad) for maps J (..., 6, n)."""
    C = twist_covariance(J, sigmas)
    return {"sigma_T": exact_norm_stats(C[..., LINEAR, LINEAR], percentile),
            "sigma_R": exact_norm_stats(C[..., ANGULAR, ANGULAR], percentile)}


# ---------------------------------------------------------------------------------------
# Monte Carlo
# ---------------------------------------------------------------------------------------


def draw_samples(sigmas, n_samples: int, seed: int = 0) -> np.ndarray:
    """Error vectors, shape (n_samples, n_errors): block k of SAMPLE_BLOCK samples from seed (seed, k).

    The same seed gives the same machines whatever is evaluated with them.
    """
    sigmas = np.asarray(sigmas, float)
    if not 1 <= n_samples <= MAX_SAMPLES:
        raise ValueError(f"samples must be in [1, {MAX_SAMPLES}] (use the exact method for exact statistics), "
                         f"got {n_samples}")
    n_blocks = -(-n_samples // SAMPLE_BLOCK)
    D = np.empty((n_blocks * SAMPLE_BLOCK, len(sigmas)))
    for k in range(n_blocks):
        np.random.default_rng([seed, k]).standard_normal(out=D[k * SAMPLE_BLOCK:(k + 1) * SAMPLE_BLOCK])
    D = D[:n_samples]
    D *= sigmas
    return D


def monte_carlo(J, sigmas, n_samples: int = 100_000, seed: int = 0, *, percentile: float = PERCENTILE,
                chunk: int = 32, workers: int = 2, progress: Callable[[int, int], None] | None = None
                ) -> dict[str, dict[str, np.ndarray]]:
    """Monte Carlo statistics of sigma_T and sigma_R at every pose against the same machines.

    Every chunk of poses is multiplied with the samples block by block (one GEMM per
    block, the squares and sums in cache).  The percentile is the order statistic of all
    samples (numpy's linear interpolation); to avoid sorting, only the values above the
    exact (Gaussian) quantile at a lower level are sorted, and a pose falls back to a full
    partition when too few values pass.

    Parameters
    ----------
    J : ndarray (P, 6, n)
        Error maps of the poses.
    sigmas : ndarray (n,)
        Standard deviations of the errors, SI.
    n_samples, seed : int
        Number of machines and the seed (see :func:`draw_samples`).
    chunk : int
        Poses per matrix product; results do not depend on it.
    workers : int
        Threads, each with single-threaded BLAS.

    Returns
    -------
    dict
        ``sigma_T``, ``sigma_R`` -> ``mean``, ``rms``, ``p``, ``max``, ``sem`` (standard error
        of the mean), each (P,), in m and rad.
    """
    J = np.asarray(J, float)
    P, _, n = J.shape
    D = draw_samples(sigmas, n_samples, seed)
    p = percentile / 100.0
    N = n_samples
    h = (N - 1) * p
    k_lo = int(math.floor(h))
    frac = h - k_lo
    k_hi = min(k_lo + 1, N - 1)
    # thresholds: exact quantile at the level that leaves 4x the needed tail
    exact = exact_stats(J, sigmas, percentile=100.0 * max(1.0 - 4.0 * (1.0 - p), 0.5))
    thresholds = {"sigma_T": exact["sigma_T"]["p"], "sigma_R": exact["sigma_R"]["p"]}
    keys = ("mean", "rms", "p", "max", "sem")
    out = {name: {k: np.empty(P) for k in keys} for name in ("sigma_T", "sigma_R")}
    starts = list(range(0, P, max(int(chunk), 1)))
    done = [0]

    store_all = N <= FULL_SORT_SAMPLES

    def indices(rows, start, stop):
        # squared norms of the two parts for poses rows, samples [start, stop)
        T = (J[rows].reshape(-1, n) @ D[start:stop].T).reshape(len(rows), 6, -1)
        T *= T
        sR = T[:, 0] + T[:, 1]
        sR += T[:, 2]
        sT = T[:, 3] + T[:, 4]
        sT += T[:, 5]
        return {"sigma_T": sT, "sigma_R": sR}

    def run(start):
        stop = min(start + chunk, P)
        rows = np.arange(start, stop)
        k = stop - start
        acc = {name: {"sq": np.zeros(k), "s": np.zeros(k), "max": np.zeros(k), "count": np.zeros(k, int),
                      "tail": [], "full": np.empty((k, N)) if store_all else None}
               for name in ("sigma_T", "sigma_R")}
        for b in range(0, N, SAMPLE_BLOCK):
            for name, sq in indices(rows, b, b + SAMPLE_BLOCK).items():
                a = acc[name]
                a["sq"] += sq.sum(-1)
                np.maximum(a["max"], sq.max(-1), out=a["max"])
                np.sqrt(sq, out=sq)
                a["s"] += sq.sum(-1)
                if store_all:
                    a["full"][:, b:b + SAMPLE_BLOCK] = sq
                else:  # keep only the tail above the threshold
                    idx = np.flatnonzero(sq > thresholds[name][start:stop, None])
                    r_idx = idx // sq.shape[1]
                    a["tail"].append((r_idx, sq.ravel()[idx]))
                    a["count"] += np.bincount(r_idx, minlength=k)
        for name, a in acc.items():
            o = out[name]
            mean_sq, mean = a["sq"] / N, a["s"] / N
            o["rms"][start:stop] = np.sqrt(mean_sq)
            o["mean"][start:stop] = mean
            o["max"][start:stop] = np.sqrt(a["max"])
            var = np.maximum(mean_sq - mean**2, 0.0) * (N / (N - 1) if N > 1 else np.nan)
            o["sem"][start:stop] = np.sqrt(var / N)
            if store_all:
                part = np.partition(a["full"], [k_lo, k_hi], axis=-1)
                o["p"][start:stop] = part[:, k_lo] + frac * (part[:, k_hi] - part[:, k_lo])
                continue
            below = N - a["count"]
            ok = below <= k_lo  # both order statistics lie above the threshold
            r_idx = np.concatenate([t[0] for t in a["tail"]])
            vals = np.concatenate([t[1] for t in a["tail"]])
            order = np.lexsort((vals, r_idx))
            vals = vals[order]
            offsets = np.concatenate([[0], np.cumsum(a["count"])[:-1]])
            res = np.empty(k)
            lo = vals[np.minimum(offsets[ok] + (k_lo - below[ok]), len(vals) - 1)]
            hi = vals[np.minimum(offsets[ok] + (k_hi - below[ok]), len(vals) - 1)]
            res[ok] = lo + frac * (hi - lo)
            for i in np.flatnonzero(~ok):  # rare: too few values above the threshold; redo this pose
                full = np.sqrt(np.concatenate([indices(rows[i:i + 1], bb, bb + SAMPLE_BLOCK)[name][0]
                                               for bb in range(0, N, SAMPLE_BLOCK)]))
                part = np.partition(full, [k_lo, k_hi])
                res[i] = part[k_lo] + frac * (part[k_hi] - part[k_lo])
            o["p"][start:stop] = res
        done[0] += stop - start
        if progress is not None:
            progress(done[0], P)

    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        if workers <= 1 or len(starts) == 1:
            for s in starts:
                run(s)
        else:
            with ThreadPoolExecutor(max_workers=workers) as ex:
                list(ex.map(run, starts))
    return out


# ---------------------------------------------------------------------------------------
# Variance shares
# ---------------------------------------------------------------------------------------


def variance_shares(J, sigmas) -> dict[str, np.ndarray]:
    r"""Each error's share of :math:`E\,\sigma_T^2` and :math:`E\,\sigma_R^2` at every pose.

    With independent errors :math:`E\,\sigma_T^2 = \sum_k \sigma_k^2 \lVert J_{T,k}\rVert^2`,
    so the shares add up to 1 exactly.

    Returns ``{"sigma_T": (..., n), "sigma_R": (..., n)}`` (zeros where the total is zero)
    and the totals ``"var_T"``, ``"var_R"`` (...), m^2 and rad^2.
    """
    J = np.asarray(J, float)
    s2 = np.asarray(sigmas, float) ** 2
    vT = np.einsum("...ik,...ik->...k", J[..., LINEAR, :], J[..., LINEAR, :]) * s2
    vR = np.einsum("...ik,...ik->...k", J[..., ANGULAR, :], J[..., ANGULAR, :]) * s2
    tT, tR = vT.sum(-1), vR.sum(-1)
    return {"sigma_T": vT / np.where(tT > 0, tT, 1.0)[..., None], "sigma_R": vR / np.where(tR > 0, tR, 1.0)[..., None],
            "var_T": tT, "var_R": tR}


def grouped_shares(errors, shares: np.ndarray) -> dict[str, dict[str, float]]:
    """Shares (n,) summed by module and by limb: ``{"module": {...}, "limb": {...}}``."""
    by_module: dict[str, float] = {}
    by_limb: dict[str, float] = {}
    for e, s in zip(errors, shares):
        by_module[e.module] = by_module.get(e.module, 0.0) + float(s)
        by_limb[e.limb] = by_limb.get(e.limb, 0.0) + float(s)
    return {"module": by_module, "limb": by_limb}


# ---------------------------------------------------------------------------------------
# The study
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class AccuracyResult:
    """Statistics of the composite error indices over one workspace grid.

    ``stats[name][key]`` are arrays shaped like the grid (n_planes, n, m), NaN where the
    pose is unreachable; ``name`` is ``sigma_T`` (m) or ``sigma_R`` (rad) and ``key``
    ``mean``, ``rms``, ``p`` and, for Monte Carlo, ``max`` and ``sem``.
    """

    grid: Grid
    method: str
    samples: int | None
    seed: int | None
    stats: dict
    shares: dict  # per-error shares of the grid's summed variance, (n,) for sigma_T and sigma_R
    names: list
    errors: tuple
    closure: str
    timings: dict = field(default_factory=dict)

    def summary(self, top: int = 10) -> dict:
        """JSON-ready summary (the output contract of ``hkmu accuracy --json``)."""
        g = self.grid
        st = self.stats

        def block(mask):
            T = st["sigma_T"]["mean"][mask]
            R = st["sigma_R"]["mean"][mask]
            T, R = T[np.isfinite(T)], R[np.isfinite(R)]
            if T.size == 0:
                return {"sigma_T_um": None, "sigma_R_deg": None}
            out = {"sigma_T_um": {"mean": float(T.mean() * 1e6), "max": float(T.max() * 1e6)},
                   "sigma_R_deg": {"mean": float(np.degrees(R.mean())), "max": float(np.degrees(R.max()))}}
            pT, pR = st["sigma_T"]["p"][mask], st["sigma_R"]["p"][mask]
            out["sigma_T_um"][f"p{PERCENTILE:g}_max"] = float(np.nanmax(pT) * 1e6)
            out["sigma_R_deg"][f"p{PERCENTILE:g}_max"] = float(np.degrees(np.nanmax(pR)))
            if "max" in st["sigma_T"]:
                out["sigma_T_um"]["sample_max"] = float(np.nanmax(st["sigma_T"]["max"][mask]) * 1e6)
                out["sigma_R_deg"]["sample_max"] = float(np.degrees(np.nanmax(st["sigma_R"]["max"][mask])))
            return out

        every = np.ones(g.shape, bool)
        out = {"workspace": g.workspace, "method": self.method, "samples": self.samples, "seed": self.seed,
               "closure": self.closure, "percentile": PERCENTILE, **block(every),
               "planes": {f"{z:.2f}": block(np.broadcast_to(np.arange(len(g.planes))[:, None, None] == k, g.shape))
                          for k, z in enumerate(g.planes)},
               "masked": int((~g.reachable).sum()), "evaluated": int(g.reachable.sum()),
               "grid": {"n": [len(g.a), len(g.b)], "a": g.a_label, "b": g.b_label,
                        "a_range": [float(g.a[0]), float(g.a[-1])], "b_range": [float(g.b[0]), float(g.b[-1])]},
               "paper": paper.CEI[g.workspace]}
        contrib = {}
        for name in ("sigma_T", "sigma_R"):
            s = self.shares[name]
            grouped = grouped_shares(self.errors, s)
            order = np.argsort(s)[::-1][:top]
            contrib[name] = {"parallel": grouped["module"].get("parallel", 0.0),
                             "serial": grouped["module"].get("serial", 0.0), "limbs": grouped["limb"],
                             "top": [[self.names[k], float(s[k])] for k in order]}
        out["contributions"] = {"parallel": contrib["sigma_T"]["parallel"], "serial": contrib["sigma_T"]["serial"],
                                "top": contrib["sigma_T"]["top"], "sigma_T": contrib["sigma_T"],
                                "sigma_R": contrib["sigma_R"]}
        out["timings_s"] = dict(self.timings)
        return out


def accuracy_study(model: ErrorModel, workspace: str, *, method: str = "mc", samples: int = 100_000,
                   seed: int = 0, n: int = 21, planes=paper.WORKING_PLANES_M, chunk: int = 32, workers: int = 2,
                   progress: Callable[[int, int], None] | None = None, grid: Grid | None = None) -> AccuracyResult:
    """Statistics of the composite error indices (Eq 25) over the paper's orientation or position
    workspace grid (Figures 4-5 analogues).

    Parameters
    ----------
    model : ErrorModel
        The error model (its machine's tolerances give the sigmas, tol/6 by default).
    workspace : {"orientation", "position"}
    method : {"mc", "exact"}
        Monte Carlo over built machines (:func:`monte_carlo`) or exact Gaussian statistics
        (:func:`exact_stats`).
    samples, seed : int
        Monte Carlo size and seed.
    n : int
        Grid points per axis and plane (the paper: 21).
    planes : sequence of float
        Heights z0, m.
    chunk, workers : int
        Monte Carlo batching (results do not depend on them).
    progress : callable(done, total), optional
    grid : Grid, optional
        A grid already built (to evaluate several methods on the same one).

    Returns
    -------
    AccuracyResult
        Per-pose statistics of sigma_T (m) and sigma_R (rad), grid-shaped ``(n_planes, n, n)``
        with NaN at unreachable poses, and the variance shares.

    Raises
    ------
    ValueError
        When no pose of the grid is reachable.
    """
    import time

    if method not in ("mc", "exact"):
        raise ValueError(f"method must be mc or exact, got {method!r}")
    t0 = time.perf_counter()
    g = grid if grid is not None else study_grid(model.machine, workspace, n, planes)
    if not g.reachable.any():
        raise ValueError(f"{model.machine.source}: no pose of the {workspace} grid is reachable")
    poses = g.poses[g.reachable]
    J = model(poses).J
    t1 = time.perf_counter()
    sig = model.sigmas
    if method == "mc":
        flat = monte_carlo(J, sig, samples, seed, chunk=chunk, workers=workers, progress=progress)
    else:
        flat = exact_stats(J, sig)
        if progress is not None:
            progress(len(poses), len(poses))
    t2 = time.perf_counter()
    stats = {name: {key: g.fill(vals) for key, vals in d.items()} for name, d in flat.items()}
    sh = variance_shares(J, sig)
    shares = {"sigma_T": (sh["sigma_T"] * sh["var_T"][:, None]).sum(0) / max(sh["var_T"].sum(), 1e-300),
              "sigma_R": (sh["sigma_R"] * sh["var_R"][:, None]).sum(0) / max(sh["var_R"].sum(), 1e-300)}
    return AccuracyResult(grid=g, method=method, samples=samples if method == "mc" else None,
                          seed=seed if method == "mc" else None, stats=stats, shares=shares, names=model.names,
                          errors=model.errors, closure=model.closure,
                          timings={"model_s": t1 - t0, "statistics_s": t2 - t1})
