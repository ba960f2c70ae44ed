"""Composite error indices and their statistics over the workspaces (paper Sec 3, Eq 25).

* :func:`cei`: ``sigma_T`` and ``sigma_R``, the norms of the linear and angular parts of
  the terminal error twist (Eq 25).
* Source errors are independent, ``N(0, sigma_k^2)`` with ``sigma_k = tol_k / 6``; a Monte
  Carlo sample is one built machine, its error vector the same at every pose.
* :func:`monte_carlo`: the samples are drawn once (fixed seed, in fixed blocks) and every
  pose is evaluated against all of them with one matrix product per chunk of poses
  (two worker threads with single-threaded BLAS); results do not depend on the chunking.  One
  index alone multiplies only its rows of the maps (the same floats).
* :func:`hkmu.statistics.largest.largest_estimate` (its own module): the largest estimate of the
  mean or RMS of one index over poses, the poses that cannot hold it dropped block by block of
  samples (the same float as the full run's).
* :func:`hkmu.statistics.gaussian_norm.exact_norm_stats` (its own module): the twist is Gaussian
  with covariance ``J Sigma J^T``, so the mean, RMS and percentiles of the norm of its 3-D parts
  follow without sampling (a quadrature over the sphere in the eigenbasis of the 3 x 3 covariance).
* :func:`variance_shares`: each error's, limb's and module's share of ``E sigma^2``.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from hkmu import paper
from hkmu.core.limits import MAX_SAMPLES  # noqa: F401  (re-exported: the bound of a study)
from hkmu.core.linalg import THREADS, run_chunks, single_threaded_blas
from hkmu.core.screws import ANGULAR, LINEAR
from hkmu.geometry.kinematics import inverse_kinematics
from hkmu.model.errors import ErrorModel
from hkmu.statistics.gaussian_norm import PERCENTILE, coarse_norm_percentile, exact_stats, twist_covariance
from hkmu.statistics.memo import MEMO, Memo

SAMPLE_BLOCK = 4096
"""Samples are drawn in blocks of this size, block k from the seed (seed, k)."""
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


def _span(interval: tuple[float, float], n: int) -> np.ndarray:
    """``n`` evenly spaced points over ``(min, max)``."""
    low, high = interval
    return np.linspace(low, high, n)


def study_grid(machine, workspace: str, n: int = 21, planes=None) -> Grid:
    """The study's grids, ``n x n`` points per plane: the machine file's ``[study]`` ranges, or for a
    file without one the paper's, orientation psi, theta in [-40, 40] deg, or position x0 in
    [-0.10, 0.10], y0 in [-0.17, 0.17] m, each at the planes z0 = 0.15, 0.25, 0.35 m.  ``planes``
    (m) replaces the heights."""
    if not 2 <= n <= 401:
        raise ValueError(f"grid resolution must be in [2, 401] points per axis, got {n}")
    study = getattr(machine, "study", None)
    if workspace not in ("orientation", "position"):
        raise ValueError(f"workspace must be orientation or position, got {workspace!r}")
    if study is not None:
        g = study.orientation if workspace == "orientation" else study.position
        planes = np.asarray(g["z0"] if planes is None else planes, float)
        if workspace == "orientation":
            a, b = _span(g["psi_deg"], n), _span(g["theta_deg"], n)  # deg, as the paper's grid (same bits)
        else:
            a, b = _span(g["x0"], n), _span(g["y0"], n)
    else:
        planes = np.asarray(paper.WORKING_PLANES_M if planes is None else planes, float)
        if workspace == "orientation":
            a = b = np.linspace(-paper.ORIENTATION_GRID_DEG, paper.ORIENTATION_GRID_DEG, n)
        else:
            a, b = np.linspace(*paper.WORKSPACE_RANGES["x_m"], n), np.linspace(*paper.WORKSPACE_RANGES["y_m"], n)
    if workspace == "orientation":
        A, B, Z = np.meshgrid(np.radians(a), np.radians(b), planes, indexing="ij")
        poses = np.stack([A, B, 0 * A, 0 * A, Z], -1)
        labels = ("psi (deg)", "theta (deg)")
    else:
        A, B, Z = np.meshgrid(a, b, planes, indexing="ij")
        tilt = (study.position["psi"], study.position["theta"]) if study is not None else (0.0, 0.0)
        poses = np.stack([0 * A + tilt[0], 0 * A + tilt[1], A, B, Z], -1)
        labels = ("x0 (m)", "y0 (m)")
    poses = np.moveaxis(poses, 2, 0)  # (n_planes, n, n, 5)
    reachable = inverse_kinematics(machine, poses).reachable
    return Grid(workspace=workspace, planes=planes, a=a, b=b, poses=poses, reachable=reachable,
                a_label=labels[0], b_label=labels[1])


def clear_cache() -> None:
    """Forget the stored statistics (see :class:`Memo`) and the kept standard normal draws
    (:func:`standard_normals`); for timing the computations themselves."""
    MEMO.clear()
    with _NORMALS_LOCK:
        _NORMALS.clear()
        _SCALED.clear()


# ---------------------------------------------------------------------------------------
# Monte Carlo
# ---------------------------------------------------------------------------------------


def draw_samples(sigmas, n_samples: int, seed: int = 0, *, workers: int = 1, order: np.ndarray | None = None
                 ) -> np.ndarray:
    """Error vectors, shape (n_samples, n_errors): block k of SAMPLE_BLOCK samples from seed (seed, k).

    The same seed gives the same machines whatever is evaluated with them (and however many
    ``workers`` threads draw the blocks): the standard normal draws scaled by ``sigmas``
    (:func:`standard_normals`, kept for the next call with the same sizes and seed); with
    ``order`` (n_errors,), their columns in that order (the same numbers).
    """
    sigmas = np.asarray(sigmas, float)
    if not 1 <= n_samples <= MAX_SAMPLES:
        raise ValueError(f"samples must be in [1, {MAX_SAMPLES}] (use the exact method for exact statistics), "
                         f"got {n_samples}")
    Z = standard_normals(n_samples, len(sigmas), seed, workers=workers)
    if order is None:
        return Z * sigmas
    D = np.take(Z, order, axis=-1)  # one new array, scaled in place (np.take: 1.7x Z[:, order] here)
    D *= sigmas[order]
    return D


NORMALS_KEPT_BYTES = 256 * 2**20
"""The last standard normal draws are kept up to this size (10^5 machines x 94 errors: 75 MB): a
study's Monte Carlo runs (both workspaces, the compensation's methods, the tolerance checks) draw
the same machines from the same seed.  So are the last scaled samples (:func:`_kept_samples`)."""
_NORMALS: dict = {}
_SCALED: dict = {}
_NORMALS_LOCK = threading.Lock()


def standard_normals(n_samples: int, n_errors: int, seed: int = 0, *, workers: int = 1) -> np.ndarray:
    """Standard normal draws (n_samples, n_errors), block k of SAMPLE_BLOCK rows from the seed (seed, k);
    read-only, the last ones kept (:data:`NORMALS_KEPT_BYTES`)."""
    key = (int(n_samples), int(n_errors), seed)
    with _NORMALS_LOCK:
        hit = _NORMALS.get(key)
    if hit is not None:
        return hit
    n_blocks = -(-n_samples // SAMPLE_BLOCK)
    Z = np.empty((n_blocks * SAMPLE_BLOCK, n_errors))

    def draw(rows: slice) -> None:
        np.random.default_rng([seed, rows.start // SAMPLE_BLOCK]).standard_normal(out=Z[rows])

    run_chunks(len(Z), SAMPLE_BLOCK, draw, workers)
    Z = Z[:n_samples]
    Z.flags.writeable = False
    _keep(_NORMALS, key, Z)
    return Z


def _keep(cache: dict, key, value: np.ndarray) -> None:
    """Keep ``value`` (read-only) as the one entry of ``cache`` when it is at most :data:`NORMALS_KEPT_BYTES`."""
    if value.nbytes <= NORMALS_KEPT_BYTES:
        with _NORMALS_LOCK:
            cache.clear()
            cache[key] = value


def _kept_samples(sigmas, n_samples: int, seed: int, workers: int, order: np.ndarray | None) -> np.ndarray:
    """:func:`draw_samples` (n_samples, n_errors), read-only, the last ones kept (up to
    :data:`NORMALS_KEPT_BYTES`): the Monte Carlo runs of one design's check (each index, each
    workspace) use the same sigmas, and scaling the draws is a pass over all of them."""
    sigmas = np.asarray(sigmas, float)
    key = (int(n_samples), seed, sigmas.tobytes(), None if order is None else np.asarray(order).tobytes())
    with _NORMALS_LOCK:
        hit = _SCALED.get(key)
    if hit is not None:
        return hit
    D = draw_samples(sigmas, n_samples, seed, workers=workers, order=order)
    D.flags.writeable = False
    _keep(_SCALED, key, D)
    return D


def monte_carlo(J, sigmas, n_samples: int = 100_000, seed: int = 0, *, percentile: float = PERCENTILE,
                chunk: int = 32, workers: int = THREADS, progress: Callable[[int, int], None] | None = None,
                support: np.ndarray | None = None, indices: tuple[str, ...] = ("sigma_T", "sigma_R")
                ) -> dict[str, dict[str, np.ndarray]]:
    """Monte Carlo statistics of sigma_T and sigma_R at every pose against the same machines.

    Every chunk of poses is multiplied with the samples block by block (one GEMM per block
    of ``SAMPLE_BLOCK`` samples, then the squares and sums).  The percentile is the order
    statistic of all samples (numpy's linear interpolation); to avoid sorting, only the
    values above a threshold below it are kept (:class:`_Tally`).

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
    support : ndarray (6, n) of bool, optional
        The columns in which each row of the maps may be non-zero, the same at every pose (the
        others are exactly 0 at every pose: checked).  Rows with fewer columns cost fewer
        products when the supports are nested (:func:`row_plan`; :func:`concentrate_columns`
        makes them so).  None: every column of every row, the products of the plain maps.
    indices : tuple of str
        The indices to compute, ``sigma_T`` (the linear rows 3-5) and/or ``sigma_R`` (the angular
        rows 0-2): only their rows are multiplied (:meth:`RowPlan.restricted`), and each one's
        statistics are those of the run of both, bit for bit.

    Returns
    -------
    dict
        ``indices`` -> ``mean``, ``rms``, ``p``, ``max``, ``sem`` (standard error of the mean),
        each (P,), in m (``sigma_T``) and rad (``sigma_R``).  The last results are kept by the
        content of ``J`` and ``sigmas`` and the settings (:class:`Memo`); one index is also
        taken from a kept run of both.

    Raises
    ------
    ValueError
        For maps not zero outside ``support``, or no or unknown ``indices``.
    """
    J = np.ascontiguousarray(J, dtype=float)
    if not indices or not set(indices) <= set(INDICES):
        raise ValueError(f"indices must be some of {', '.join(INDICES)}, got {indices!r}")
    indices = tuple(name for name in INDICES if name in indices)
    plan = row_plan(np.ones(J.shape[-2:], bool) if support is None else support)
    if support is not None and np.any(J[:, ~np.asarray(support, bool)]):
        raise ValueError("the error maps are not zero outside the given support")
    settings = dict(kind="mc", n_samples=n_samples, seed=seed, percentile=percentile,
                    **({} if plan.dense else {"plan": repr(plan)}))
    key = Memo.key(J, sigmas, **settings)
    both = MEMO.peek(key) if indices != INDICES else None
    if both is not None:  # a kept run of both indices
        out = {name: both[name] for name in indices}
    else:
        def compute() -> dict:
            with single_threaded_blas():  # the workers are the threads
                return _monte_carlo(J, sigmas, n_samples, seed, percentile, chunk, workers, progress,
                                    plan.restricted(indices), indices)

        out = MEMO.get(key if indices == INDICES else Memo.key(J, sigmas, indices=indices, **settings), compute)
    if progress is not None:
        progress(J.shape[0], J.shape[0])
    return out


def _monte_carlo(J: np.ndarray, sigmas, n_samples: int, seed: int, percentile: float, chunk: int, workers: int,
                 progress: Callable[[int, int], None] | None, plan: RowPlan, indices: tuple[str, ...]
                 ) -> dict[str, dict[str, np.ndarray]]:
    P = J.shape[0]
    thresholds = _tail_thresholds(J, sigmas, percentile, indices)
    D = _kept_samples(sigmas, n_samples, seed, workers, plan.order)
    if plan.order is not None:  # the columns that most rows use first
        J = np.take(J, plan.order, axis=-1)
    order = OrderStatistic.of(n_samples, percentile / 100.0)
    out = {name: {k: np.empty(P) for k in ("mean", "rms", "p", "max", "sem")} for name in indices}
    done = [0]

    def run(rows: slice) -> None:
        tallies = _sample_chunk(plan.split(J[rows]), D, {name: thresholds[name][rows] for name in indices}, plan)
        for name, tally in tallies.items():
            def all_values(i: int, name: str = name) -> np.ndarray:
                return _all_values(plan.split(J[rows][i:i + 1]), D, name, plan)

            for key, value in tally.statistics(order, all_values).items():
                out[name][key][rows] = value
        done[0] += rows.stop - rows.start
        if progress is not None:
            progress(done[0], P)

    run_chunks(P, chunk, run, workers)
    return out


INDICES = ("sigma_T", "sigma_R")
INDEX_ROWS = {"sigma_T": (3, 4, 5), "sigma_R": (0, 1, 2)}
"""The rows of the error maps (omega, v) whose twist part is each index's (Eq 25)."""


@dataclass(frozen=True)
class OrderStatistic:
    """The sample percentile as numpy's linear interpolation between two order statistics."""

    n: int
    k_lo: int
    k_hi: int
    frac: float

    @classmethod
    def of(cls, n: int, p: float) -> OrderStatistic:
        h = (n - 1) * p
        k_lo = int(math.floor(h))
        return cls(n=n, k_lo=k_lo, k_hi=min(k_lo + 1, n - 1), frac=h - k_lo)

    def of_values(self, values: np.ndarray) -> np.ndarray:
        """The percentile of ``values`` (..., n) along the last axis."""
        part = np.partition(values, [self.k_lo, self.k_hi], axis=-1)
        return part[..., self.k_lo] + self.frac * (part[..., self.k_hi] - part[..., self.k_lo])


def _tail_thresholds(J, sigmas, percentile: float, indices: tuple[str, ...] = INDICES) -> dict[str, np.ndarray]:
    """Per pose, a value below the percentile: the exact (Gaussian) quantile at the level that
    leaves 4x the needed tail, on the coarsest rule of the sphere.  Only how many values are
    kept depends on it, not the result, so an approximate quantile does."""
    p = percentile / 100.0
    level = max(1.0 - 4.0 * (1.0 - p), 0.5)
    C = twist_covariance(J, sigmas)
    out = {}
    for name, part in (("sigma_T", LINEAR), ("sigma_R", ANGULAR)):
        if name not in indices:
            continue
        lam = np.maximum(np.linalg.eigvalsh(C[..., part, part]), 0.0)
        out[name] = coarse_norm_percentile(lam, level)
    return out


@dataclass(frozen=True)
class RowPlan:
    """How the rows of the error maps meet the samples: ``groups`` of (rows, columns), each
    group's rows multiplied with the samples' first ``columns`` columns in one product, after
    the maps' and the samples' columns are put in ``order`` (None: as they are).  ``pad``: the
    one product of the plain maps cut to some rows (:meth:`restricted`), padded with a zero row
    to an even number of rows."""

    order: np.ndarray | None
    groups: tuple[tuple[tuple[int, ...], int], ...]
    pad: bool = False

    @property
    def dense(self) -> bool:
        return self.order is None and not self.pad

    def split(self, Jc: np.ndarray) -> list[np.ndarray]:
        """The groups' rows of the maps Jc (k, 6, n) (columns in ``order``): (k * rows, columns) each
        (one more zero row where ``pad`` makes the count even)."""
        if self.dense:
            return [Jc.reshape(-1, Jc.shape[-1])]
        parts = [np.ascontiguousarray(Jc[:, list(rows), :m]).reshape(len(Jc) * len(rows), m) for rows, m in self.groups]
        if self.pad and len(parts[0]) % 2:
            parts[0] = np.vstack([parts[0], np.zeros((1, parts[0].shape[1]))])
        return parts

    def restricted(self, indices: tuple[str, ...]) -> RowPlan:
        """The products of the rows of ``indices`` only (:data:`INDEX_ROWS`), each row's products the same
        floats as in this plan's.

        The groups with none of those rows are left out (the others are the same products).  The one
        product of all rows of the plain maps is cut to those rows, padded to an even number of rows:
        every product of the full run has an even number (six per pose), and OpenBLAS rounds the last
        row of an odd one differently (another kernel; seen up to 3e-14 relative), not an even one's.
        """
        wanted = {r for name in indices for r in INDEX_ROWS[name]}
        if wanted >= {r for rows, _ in self.groups for r in rows}:
            return self
        if self.dense:
            return RowPlan(order=None, groups=((tuple(sorted(wanted)), self.groups[0][1]),), pad=True)
        return RowPlan(order=self.order, groups=tuple(g for g in self.groups if wanted & set(g[0])))

    def __repr__(self) -> str:
        order = None if self.order is None else self.order.tolist()
        return f"RowPlan(order={order}, groups={self.groups}{', pad=True' if self.pad else ''})"


def row_plan(support: np.ndarray) -> RowPlan:
    """The products of maps whose rows are non-zero only in ``support`` (6, n) bool.

    When the supports are nested (each row's columns include those of every row with fewer),
    putting the columns of more rows first makes every row's support a leading block; rows with
    the same support then form one product over those columns.  Otherwise (or when every row
    uses every column) one product of all rows and columns.
    """
    support = np.asarray(support, bool)
    n = support.shape[-1]
    dense = RowPlan(order=None, groups=((tuple(range(support.shape[0])), n),))
    if support.all():
        return dense
    order = np.argsort(-support.sum(axis=0), kind="stable")
    s = support[:, order]
    lengths = s.sum(axis=1)
    if not all(s[r, :m].all() for r, m in enumerate(lengths)):
        return dense
    groups = tuple((tuple(int(r) for r in np.flatnonzero(lengths == m)), int(m))
                   for m in sorted(set(lengths.tolist()), reverse=True))
    return RowPlan(order=order, groups=groups)


def concentrate_columns(J: np.ndarray, columns: np.ndarray, atol: float) -> tuple[np.ndarray, np.ndarray | None]:
    """The maps J (P, 6, n) with each 3-row block (omega, v) rotated so that the ``columns`` (n,)
    bool fill its first rows, and the support of the result for :func:`monte_carlo`.

    In each block, the left singular vectors of the ``columns`` part become the rows, so its
    rank (at most 3; 1 for a residual map projected off five actuator directions) is the number
    of rows that use those columns: the others' entries there (singular values at or below
    ``atol``, round-off) are set to 0.  A rotation within a block keeps the norms of the block's
    twist parts, sigma_R and sigma_T (Eq 25), so the statistics are those of J to round-off.

    Returns
    -------
    J : ndarray (P, 6, n)
        The rotated maps (J itself when no column is named or there is no pose).
    support : ndarray (6, n) of bool or None
        The columns each row may use; None when every row uses every column.
    """
    J, columns = np.asarray(J, float), np.asarray(columns, bool)
    if not columns.any() or J.shape[0] == 0:
        return J, None
    out = np.empty_like(J)
    support = np.ones(J.shape[-2:], bool)
    for block in (ANGULAR, LINEAR):
        U, s, _ = np.linalg.svd(J[:, block][..., columns])
        rank = int((s > atol).sum(axis=-1).max())
        out[:, block] = np.swapaxes(U, -1, -2) @ J[:, block]
        below = slice(block.start + rank, block.stop)
        out[:, below, :] *= ~columns  # round-off of the columns' rank, exactly 0
        support[below] = ~columns
    return out, None if support.all() else support


def _squared_norms(parts: list[np.ndarray], D: np.ndarray, plan: RowPlan, k: int, indices: tuple[str, ...]
                   ) -> dict[str, np.ndarray]:
    """Squared norms of the linear and/or angular parts (``indices``) of the twists of k poses (the
    maps' groups of rows, :meth:`RowPlan.split`) for samples D (m, n): ``{name: (k, m)}``.

    One sample is multiplied as two (the second dropped): BLAS's matrix-vector product rounds
    differently with the number of rows, its matrix product does not, so a pose's values stay the
    same whichever poses share the product."""
    if D.shape[0] == 1:
        twice = _squared_norms(parts, np.repeat(D, 2, axis=0), plan, k, indices)
        return {name: v[:, :1] for name, v in twice.items()}
    rows: dict[int, np.ndarray] = {}
    for A, (group, columns) in zip(parts, plan.groups, strict=True):
        T = (A @ D[:, :columns].T)[:k * len(group)].reshape(k, len(group), D.shape[0])  # without a padding row
        T *= T
        rows.update((r, T[:, j]) for j, r in enumerate(group))
    out = {}
    for name in indices:
        a, b, c = (rows[r] for r in INDEX_ROWS[name])
        s = a + b
        s += c
        out[name] = s
    return out


def _sample_chunk(parts: list[np.ndarray], D: np.ndarray, thresholds: dict[str, np.ndarray], plan: RowPlan
                  ) -> dict[str, _Tally]:
    """Tallies of the indices of ``thresholds`` (k,) each over all samples for a chunk of k poses (their
    groups of rows), block by block."""
    N, indices = D.shape[0], tuple(thresholds)
    k = len(thresholds[indices[0]])
    tallies = {name: _Tally(k, N, thresholds[name]) for name in indices}
    for b in range(0, N, SAMPLE_BLOCK):
        for name, sq in _squared_norms(parts, D[b:b + SAMPLE_BLOCK], plan, k, indices).items():
            tallies[name].add(sq, b)
    return tallies


def _all_values(parts: list[np.ndarray], D: np.ndarray, name: str, plan: RowPlan) -> np.ndarray:
    """All samples of one index at one pose (its groups of rows), block by block as in the tallies, (N,)."""
    return np.sqrt(np.concatenate([_squared_norms(parts, D[b:b + SAMPLE_BLOCK], plan, 1, (name,))[name][0]
                                   for b in range(0, D.shape[0], SAMPLE_BLOCK)]))


class _Tally:
    """Running sums and upper tail of one index over the samples, for a chunk of poses.

    Up to ``FULL_SORT_SAMPLES`` samples every value is kept; above, only those over
    ``threshold`` (k,), with their count (the maximum is among them).
    """

    def __init__(self, k: int, n_samples: int, threshold: np.ndarray):
        self.n = n_samples
        self.sq, self.s = np.zeros(k), np.zeros(k)
        self.count = np.zeros(k, dtype=int)
        self.threshold = threshold[:, None]
        self.full = np.empty((k, n_samples)) if n_samples <= FULL_SORT_SAMPLES else None
        self.tail: list[tuple[np.ndarray, np.ndarray]] = []

    def add(self, sq: np.ndarray, offset: int) -> None:
        """Squared values (k, m) of samples ``offset .. offset + m`` (overwritten by their roots)."""
        self.sq += sq.sum(-1)
        np.sqrt(sq, out=sq)
        self.s += sq.sum(-1)
        if self.full is not None:
            self.full[:, offset:offset + sq.shape[1]] = sq
        else:
            idx = np.flatnonzero(sq > self.threshold)
            r_idx = idx // sq.shape[1]
            self.tail.append((r_idx, sq.ravel()[idx]))
            self.count += np.bincount(r_idx, minlength=len(self.count))

    def statistics(self, order: OrderStatistic, all_values: Callable[[int], np.ndarray]) -> dict[str, np.ndarray]:
        """``mean``, ``rms``, ``max``, ``sem`` and ``p``; ``all_values(i)`` gives every sample of
        pose ``i`` where too few values passed the threshold."""
        N = self.n
        mean_sq, mean = self.sq / N, self.s / N
        var = np.maximum(mean_sq - mean**2, 0.0) * (N / (N - 1) if N > 1 else np.nan)
        if self.full is not None:
            p, top = order.of_values(self.full), self.full.max(axis=-1)
        else:
            p, top = self._tail_statistics(order, all_values)
        return {"mean": mean, "rms": np.sqrt(mean_sq), "max": top, "sem": np.sqrt(var / N), "p": p}

    def _tail_statistics(self, order: OrderStatistic, all_values: Callable[[int], np.ndarray]
                         ) -> tuple[np.ndarray, np.ndarray]:
        """The percentile and the maximum from the kept tail (the maximum is in it)."""
        below = self.n - self.count
        ok = below <= order.k_lo  # both order statistics lie above the threshold
        r_idx = np.concatenate([t[0] for t in self.tail])
        vals = np.concatenate([t[1] for t in self.tail])
        vals = vals[np.lexsort((vals, r_idx))]  # by pose, ascending
        ends = np.cumsum(self.count)
        offsets = ends - self.count
        p, top = np.empty(len(self.count)), np.empty(len(self.count))
        lo = vals[np.minimum(offsets[ok] + (order.k_lo - below[ok]), len(vals) - 1)]
        hi = vals[np.minimum(offsets[ok] + (order.k_hi - below[ok]), len(vals) - 1)]
        p[ok] = lo + order.frac * (hi - lo)
        top[ok] = vals[ends[ok] - 1]
        for i in np.flatnonzero(~ok):  # rare: too few values above the threshold; all of this pose's
            values = all_values(int(i))
            p[i], top[i] = order.of_values(values), values.max()
        return p, top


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


def _ranking(shares: np.ndarray) -> np.ndarray:
    """Indices by descending share; shares equal to 1e-12 in the order of the errors (the
    mirror-symmetric errors of limbs 1 and 2 have equal shares but for round-off, which must
    not decide their order)."""
    return np.lexsort((np.arange(len(shares)), -np.round(shares, 12)))


def grouped_shares(errors, shares: np.ndarray) -> dict[str, dict[str, float]]:
    """Shares (n,) summed by module and by limb: ``{"module": {...}, "limb": {...}}``."""
    by_module: dict[str, float] = {}
    by_limb: dict[str, float] = {}
    for e, s in zip(errors, shares, strict=True):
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
            order = _ranking(s)[:top]
            contrib[name] = {"parallel": grouped["module"].get("parallel", 0.0),
                             "serial": grouped["module"].get("serial", 0.0), "limbs": grouped["limb"],
                             "top": [[self.names[k], float(s[k])] for k in order]}
        out["contributions"] = {"parallel": contrib["sigma_T"]["parallel"], "serial": contrib["sigma_T"]["serial"],
                                "top": contrib["sigma_T"]["top"], "sigma_T": contrib["sigma_T"],
                                "sigma_R": contrib["sigma_R"]}
        out["timings_s"] = dict(self.timings)
        return out


MC_TASK_POSES = 256
"""Poses per task of :func:`mapped_monte_carlo` (each task draws the machines again: it needs no state)."""


def _monte_carlo_task(task: tuple) -> dict:
    J, sigmas, n_samples, seed = task
    return monte_carlo(J, sigmas, n_samples, seed, workers=1)


def mapped_monte_carlo(J, sigmas, n_samples: int, seed: int, mapper: Callable,
                       progress: Callable[[int, int], None] | None = None) -> dict[str, dict[str, np.ndarray]]:
    """:func:`monte_carlo` with the poses cut into tasks of :data:`MC_TASK_POSES` run by ``mapper``
    (``mapper(f, tasks) -> list`` in order: an engine's map, e.g. Dask's), the same statistics bit for
    bit: a pose's statistics depend only on its map and the machines of ``seed``."""
    J = np.ascontiguousarray(J, dtype=float)
    tasks = [(J[lo:lo + MC_TASK_POSES], np.asarray(sigmas, float), n_samples, seed)
             for lo in range(0, len(J), MC_TASK_POSES)]
    parts = mapper(_monte_carlo_task, tasks)
    if progress is not None:
        progress(len(J), len(J))
    return {i: {k: np.concatenate([p[i][k] for p in parts]) for k in parts[0][i]} for i in parts[0]}


def accuracy_study(model: ErrorModel, workspace: str, *, method: str = "mc", samples: int = 100_000,
                   seed: int = 0, n: int = 21, planes=None, chunk: int = 32, workers: int = THREADS,
                   progress: Callable[[int, int], None] | None = None, grid: Grid | None = None,
                   mapper: Callable | None = None) -> AccuracyResult:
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
        Heights z0, m (default: the study grid's, see :func:`study_grid`).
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
    if method == "mc" and mapper is not None:
        flat = mapped_monte_carlo(J, sig, samples, seed, mapper, progress=progress)
    elif method == "mc":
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
