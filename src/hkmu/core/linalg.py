"""Small linear algebra shared by the pipeline stages, batched over leading axes.

* :func:`unit_normal`: the closed-form orthogonal complement of the span of two 3-vectors
  (the reciprocal wrenches of the limbs and of the gantries, :mod:`hkmu.geometry.kinematics`);
* :func:`weighted_pinv`, :func:`weighted_lstsq`: least squares with rows weighted so that
  rotations count as lengths (identification and compensation);
* :func:`stacked_rank`: the numerical rank of an error map stacked over poses (minimality
  and identifiability);
* :func:`single_threaded_blas`: the BLAS thread setting of these small problems;
  :func:`run_chunks`: a batch cut into chunks, the chunks on ``THREADS`` threads (each with
  one BLAS thread);
* :func:`inv3`, :func:`sym_eig3`, :func:`matvec`, :func:`solve_small`: closed forms and
  vectorised elimination for batches of small systems (no LAPACK call per system; the exact
  model and the forward kinematics solve millions of them).

Every function takes leading batch axes and never loops over them in Python.
"""

from __future__ import annotations

import contextlib
import contextvars
import functools
import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from hkmu.core.screws import cross


@functools.cache
def _blas_controller():
    """The BLAS libraries of this process (numpy's and scipy's), found once: finding them scans
    every loaded library, 1-4 ms, which the statistics' inner calls must not pay each time."""
    from threadpoolctl import ThreadpoolController  # on first use: the command line starts faster

    return ThreadpoolController()


def single_threaded_blas():
    """Context in which BLAS runs on one thread.

    The products and decompositions here are small or many small ones: BLAS threads only add
    synchronisation, and on a busy machine they wait for each other (a 1200 x 94 SVD took
    100 times longer with two threads than with one on a loaded 2-core machine).
    """
    return _blas_controller().limit(limits=1, user_api="blas")


def usable_cores() -> int:
    """The processor cores this process may run on (its affinity; all cores where it is unknown)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


THREADS = min(2, usable_cores())
"""Threads of the batched computations (:func:`run_chunks`): two where two cores are there (more
gain little: the threads share the interpreter between numpy calls)."""


def run_chunks(n: int, chunk: int, work: Callable[[slice], object], workers: int = 1) -> None:
    """Call ``work(rows)`` for the consecutive slices ``rows`` of ``chunk`` items of ``range(n)``.

    With ``workers`` > 1 and more than one chunk the calls share that many threads, with BLAS on
    one thread (numpy releases the interpreter lock inside its loops and LAPACK, so the threads
    overlap there).  Each call runs in a copy of the caller's context, so the caller's
    ``np.errstate`` holds in the threads too.  ``work`` must write only its own rows; the order
    of the calls is then irrelevant and the results do not depend on ``workers``.  An exception
    raised by a call is raised here.
    """
    chunk = max(int(chunk), 1)
    slices = [slice(start, min(start + chunk, n)) for start in range(0, n, chunk)]
    if workers <= 1 or len(slices) <= 1:
        for rows in slices:
            work(rows)
        return
    contexts = [contextvars.copy_context() for _ in slices]  # one each: a context runs in one thread at a time
    with single_threaded_blas(), ThreadPoolExecutor(max_workers=min(workers, len(slices))) as ex:
        for _ in ex.map(lambda context, rows: context.run(work, rows), contexts, slices):
            pass


class ChunkPool:
    """:func:`run_chunks` with one pool of ``workers`` threads kept over many calls (a loop of small
    batches, where starting threads for each would cost more than the work); BLAS on one thread while
    it is open.  Use as a context manager: ``with ChunkPool(2) as pool: pool.run(n, chunk, work)``."""

    def __init__(self, workers: int = 1):
        self.workers = max(int(workers), 1)
        self._pool: ThreadPoolExecutor | None = None
        self._stack = contextlib.ExitStack()

    def __enter__(self) -> ChunkPool:
        self._stack.enter_context(single_threaded_blas())
        if self.workers > 1:
            self._pool = self._stack.enter_context(ThreadPoolExecutor(max_workers=self.workers))
        return self

    def __exit__(self, *exc) -> None:
        self._pool = None
        self._stack.close()

    def run(self, n: int, chunk: int, work: Callable[[slice], object]) -> None:
        """``work(rows)`` for the consecutive slices of ``chunk`` items of ``range(n)``, as :func:`run_chunks`."""
        chunk = max(int(chunk), 1)
        slices = [slice(start, min(start + chunk, n)) for start in range(0, n, chunk)]
        if self._pool is None or len(slices) <= 1:
            for rows in slices:
                work(rows)
            return
        contexts = [contextvars.copy_context() for _ in slices]
        for _ in self._pool.map(lambda context, rows: context.run(work, rows), contexts, slices):
            pass


def unit_normal(a: np.ndarray, b: np.ndarray, rtol: float = 1e-12) -> np.ndarray:
    r"""Unit vector along :math:`a \times b`: the normal of the plane the two 3-vectors span.

    The closed-form 1-D orthogonal complement of a span of rank 2 (the complement of the
    line ``a`` is the plane normal to it).  Broadcast over leading axes, shape (..., 3).
    NaN where ``a`` and ``b`` are parallel or zero (:math:`|a \times b| \le` ``rtol``
    :math:`|a||b|`): the plane, and so its normal, is then not defined (a singular
    configuration, which the callers report as such).
    """
    n = cross(a, b)
    norm = np.sqrt(np.einsum("...i,...i->...", n, n))[..., None]
    scale = np.sqrt(np.einsum("...i,...i->...", a, a) * np.einsum("...i,...i->...", b, b))[..., None]
    return n / np.where(norm > rtol * scale, norm, np.nan)


def weighted_pinv(A: np.ndarray, w: np.ndarray) -> np.ndarray:
    r"""Row-weighted pseudo-inverse :math:`A_W^+ = (W A)^+ W`, ``W = diag(w)``.

    ``x = A_W^+ t`` minimises :math:`\lVert w \odot (A x - t) \rVert` (the minimum-norm
    solution where ``A`` is rank deficient), by SVD.

    Parameters
    ----------
    A : ndarray (..., m, a)
    w : ndarray (m,)
        Row weights, e.g. ``(L, L, L, 1, 1, 1)`` so that rotations count as lengths.

    Returns
    -------
    ndarray (..., a, m)
    """
    return np.linalg.pinv(A * w[:, None]) * w


def weighted_lstsq(A: np.ndarray, t: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    r"""Weighted least squares :math:`\min_x \lVert w \odot (t + A x) \rVert`: relative residual and ``x``.

    Parameters
    ----------
    A : ndarray (..., m, a)
        Directions, e.g. the actuators' terminal twists per unit displacement.
    t : ndarray (..., m, k)
        Right-hand sides (twists to cancel), ``k`` of them.
    w : ndarray (m,)
        Row weights.

    Returns
    -------
    rel : ndarray (..., k)
        :math:`\lVert w \odot r \rVert / \lVert w \odot t \rVert` with ``r = t + A x``
        (0 where ``t = 0``).
    x : ndarray (..., a, k)
        The minimiser (minimum norm where ``A`` is rank deficient).
    """
    Aw = A * w[:, None]
    tw = t * w[:, None]
    x = -np.linalg.lstsq(Aw, tw, rcond=None)[0] if Aw.ndim == 2 else -(np.linalg.pinv(Aw) @ tw)
    r = tw + Aw @ x
    nt = np.linalg.norm(tw, axis=-2)
    rel = np.linalg.norm(r, axis=-2) / np.where(nt > 0, nt, 1.0)
    return np.where(nt > 0, rel, 0.0), x


def stacked_rank(A: np.ndarray, columns: np.ndarray | None = None, rtol: float = 1e-9, *, vectors: bool = False
                 ) -> tuple[int, np.ndarray, np.ndarray | None]:
    """Numerical rank of the columns of a map stacked over poses, each column scaled to unit norm.

    Parameters
    ----------
    A : ndarray (rows, n)
        E.g. weighted error maps ``(P, 6, n)`` reshaped to ``(6 P, n)``.
    columns : ndarray of bool (n,), optional
        The columns to use (default all).
    rtol : float
        Singular values below ``rtol`` times the largest count as zero.
    vectors : bool
        Also return the right singular vectors.

    Returns
    -------
    rank : int
    singular_values : ndarray
        Descending, relative to the largest (empty without columns).
    vt : ndarray (n_used, n_used) or None
        With ``vectors``: right singular vectors of the scaled columns, as rows (those of the
        zero singular values span the combinations of columns without effect).
    """
    B = A if columns is None else A[:, columns]
    if B.shape[1] == 0:
        return 0, np.zeros(0), (np.zeros((0, 0)) if vectors else None)
    B = B / np.linalg.norm(B, axis=0)
    with single_threaded_blas():
        if vectors:
            _, s, vt = np.linalg.svd(B, full_matrices=False)
        else:
            s, vt = np.linalg.svd(B, compute_uv=False), None
    return int((s > rtol * s[0]).sum()), s / s[0], vt


def inv3(A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of (N, 3, 3) matrices by the adjugate, and their determinants (N,)."""
    a, b, c = A[:, 0], A[:, 1], A[:, 2]  # rows
    adj = np.stack([cross(b, c), cross(c, a), cross(a, b)], axis=-1)  # columns of the adjugate
    det = np.einsum("ni,ni->n", a, adj[:, :, 0])
    safe = np.where(det != 0, det, np.nan)
    return adj / safe[:, None, None], det


def matvec(A, x):
    """Batched matrix-vector product (N, m, k) @ (N, k) -> (N, m)."""
    return np.einsum("nij,nj->ni", A, x)


def sym_eig3(S: np.ndarray) -> np.ndarray:
    """Eigenvalues (ascending) of symmetric (N, 3, 3) matrices, closed form (trigonometric)."""
    p1 = S[:, 0, 1] ** 2 + S[:, 0, 2] ** 2 + S[:, 1, 2] ** 2
    q = np.trace(S, axis1=1, axis2=2) / 3
    p2 = (S[:, 0, 0] - q) ** 2 + (S[:, 1, 1] - q) ** 2 + (S[:, 2, 2] - q) ** 2 + 2 * p1
    p = np.sqrt(p2 / 6)
    Bm = (S - q[:, None, None] * np.eye(3)) / np.where(p > 0, p, 1.0)[:, None, None]
    r = np.clip(np.linalg.det(Bm) / 2, -1.0, 1.0)
    phi = np.arccos(r) / 3
    e1 = q + 2 * p * np.cos(phi)
    e3 = q + 2 * p * np.cos(phi + 2 * np.pi / 3)
    return np.sort(np.stack([e3, 3 * q - e1 - e3, e1], axis=-1), axis=-1)


SINGULAR_CONDITION = 1e13
"""A solution that shows a condition number above this (``|A| |x| / |b|``, max norms) is suspect:
LAPACK finds a round-off pivot where elimination finds an exact zero; those systems are solved
again by elimination."""


def solve_small(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Batched ``A x = b`` for small systems: A (N, n, n), b (N, n) or (N, n, k) -> x of b's shape.

    LAPACK's batched solve (numpy loops over the systems in C: for n >= 3 as fast as a
    vectorised elimination at N ~ 400 and up to 10x faster for smaller batches).  Systems with a
    non-finite entry, and those whose solution shows a condition number above
    :data:`SINGULAR_CONDITION`, are solved by :func:`eliminate_batch_last` instead (as is a batch
    that LAPACK finds singular), which gives a singular system non-finite rows, not an exception;
    the other systems' solutions do not depend on them.  ``A`` and ``b`` are not modified.
    """
    A = np.asarray(A, float)
    b = np.asarray(b, float)
    vector = b.ndim == 2
    B = b[..., None] if vector else b
    finite = np.isfinite(A).all(axis=(-2, -1)) & np.isfinite(B).all(axis=(-2, -1))
    every = bool(finite.all())
    X = np.full(np.broadcast_shapes(A.shape[:-1], B.shape[:-2] + (A.shape[-1],)) + B.shape[-1:], np.nan)
    try:
        if every:
            X = np.linalg.solve(A, B)
        else:
            X[finite] = np.linalg.solve(A[finite], B[finite])
    except np.linalg.LinAlgError:  # an exactly singular system among them
        finite[...] = False
    with np.errstate(invalid="ignore"):  # the NaN rows of the systems left out
        suspect = ~finite | (np.abs(A).max(axis=(-2, -1)) * np.abs(X).max(axis=(-2, -1))
                             > SINGULAR_CONDITION * np.abs(B).max(axis=(-2, -1)))
    if suspect.any():
        X[suspect] = np.moveaxis(eliminate_batch_last(np.moveaxis(A[suspect], 0, -1),
                                                      np.moveaxis(B[suspect], 0, -1)), -1, 0)
    return X[..., 0] if vector else X


def solve_small_batch_last(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """:func:`solve_small` with the batch last: A (n, n, N), B (n, k, N) -> X (n, k, N), C-contiguous."""
    X = solve_small(np.moveaxis(A, -1, 0), np.moveaxis(B, -1, 0))
    return np.ascontiguousarray(np.moveaxis(X, 0, -1))


def eliminate_batch_last(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Gaussian elimination with partial pivoting, vectorised over the batch (a loop over the n
    columns, none over the systems): A (n, n, N), B (n, k, N) -> X (n, k, N); a singular system
    gives non-finite rows.

    Works on copies (``A`` and ``B`` are not modified, whatever their layout).
    """
    A = np.array(A, float, order="C")  # always a copy: the elimination works in place
    B = np.array(B, float, order="C")
    n, _, N = B.shape
    cols = np.arange(N)
    with np.errstate(divide="ignore", invalid="ignore"):
        for k in range(n):
            piv = k + np.argmax(np.abs(A[k:, k]), axis=0)
            swap = np.flatnonzero(piv != k)
            if swap.size:
                c, pk = cols[swap], piv[swap]
                for M in (A, B):
                    row_k = M[k][:, c]
                    M[k][:, c] = M[pk, :, c].T
                    M[pk, :, c] = row_k.T
            f = A[k + 1:, k] / A[k, k]  # (n-k-1, N)
            A[k + 1:, k:] -= f[:, None, :] * A[k, k:][None]
            B[k + 1:] -= f[:, None, :] * B[k][None]
        X = np.empty_like(B)
        for k in range(n - 1, -1, -1):
            X[k] = (B[k] - (A[k, k + 1:, None] * X[k + 1:]).sum(axis=0)) / A[k, k]
    return X


# ---------------------------------------------------------------------------------------
# Frames and small systems with the batch last: (..., 3, 3, N) frames, (..., 3, N) vectors
# ---------------------------------------------------------------------------------------


def mul_last(A, B):
    """``A @ B`` for frames (..., 3, 3, N) (batch last, broadcast)."""
    return np.einsum("...ijn,...jkn->...ikn", A, B)


def tmul_last(A, B):
    """``A^T @ B`` for frames (..., 3, 3, N)."""
    return np.einsum("...jin,...jkn->...ikn", A, B)


def mul_t_last(A, B):
    """``A @ B^T`` for frames (..., 3, 3, N)."""
    return np.einsum("...ikn,...jkn->...ijn", A, B)


def apply_last(R, v):
    """``R @ v`` for frames (..., 3, 3, N) and vectors (..., 3, N)."""
    return np.einsum("...ijn,...jn->...in", R, v)


def apply_t_last(R, v):
    """``R^T @ v`` for frames (..., 3, 3, N) and vectors (..., 3, N)."""
    return np.einsum("...jin,...jn->...in", R, v)


def take_last(a: np.ndarray, rows) -> np.ndarray:
    """Rows ``rows`` (a slice, indices or a mask) of the batch (the last axis), C-contiguous: fancy
    indexing would put the batch first in memory, and every operation on the result would then
    run several times slower."""
    if isinstance(rows, slice):
        return a[..., rows]
    rows = np.asarray(rows)
    return np.compress(rows, a, axis=-1) if rows.dtype == bool else np.take(a, rows, axis=-1)


def orthonormal_columns_last(J: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Modified Gram-Schmidt of the columns of (6, m, N) matrices (batch last): ``J = Q U``,
    Q (6, m, N) orthonormal columns, U (m, m, N) upper triangular."""
    _, m, N = J.shape
    Q = np.empty(J.shape)
    U = np.zeros((m, m, N))
    for k in range(m):
        v = J[:, k].copy()
        for j in range(k):
            U[j, k] = np.einsum("wn,wn->n", Q[:, j], v)
            v -= U[j, k] * Q[:, j]
        U[k, k] = np.sqrt(np.einsum("wn,wn->n", v, v))
        Q[:, k] = v / U[k, k]
    return Q, U


def back_substitute_last(U: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Solve upper-triangular (m, m, N) systems ``U x = y``, y (m, N) -> (m, N)."""
    x = np.empty_like(y)
    for k in range(y.shape[0] - 1, -1, -1):
        x[k] = (y[k] - (U[k, k + 1:] * x[k + 1:]).sum(axis=0)) / U[k, k]
    return x
