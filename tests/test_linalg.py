"""Shared small linear algebra (hkmu.core.linalg) against numpy's general routines."""

import os
import subprocess
import sys
import threading
import warnings

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from hkmu.core import linalg
from hkmu.core.linalg import (
    ChunkPool,
    eliminate_batch_last,
    inv3,
    matvec,
    run_chunks,
    solve_small,
    solve_small_batch_last,
    sym_eig3,
    unit_normal,
    weighted_lstsq,
)


@given(st.integers(0, 2**31))
def test_small_solvers_equal_lapack(seed):
    rng = np.random.default_rng(seed)
    A3 = rng.normal(size=(50, 3, 3))
    inv, det = inv3(A3)
    assert np.allclose(inv, np.linalg.inv(A3), rtol=1e-8, atol=1e-8 * np.abs(np.linalg.inv(A3)).max())
    assert np.allclose(det, np.linalg.det(A3))
    S = A3 + np.swapaxes(A3, -1, -2)
    assert np.allclose(sym_eig3(S), np.linalg.eigvalsh(S), atol=1e-10 * np.abs(S).max())
    n = int(rng.integers(1, 9))
    A = rng.normal(size=(40, n, n)) + 3 * np.eye(n)
    b = rng.normal(size=(40, n))
    assert np.allclose(solve_small(A, b), np.linalg.solve(A, b[..., None])[..., 0], atol=1e-9)
    B = rng.normal(size=(40, n, 2))
    assert np.allclose(solve_small(A, B), np.linalg.solve(A, B), atol=1e-9)
    assert np.allclose(matvec(A, b), (A @ b[..., None])[..., 0])


@pytest.mark.parametrize("N", [1, 2, 7])
def test_solve_small_leaves_its_inputs_alone(N):
    """A batch of one system once was eliminated in the caller's arrays (its batch-last view is
    contiguous, so no copy was made)."""
    rng = np.random.default_rng(N)
    A = rng.normal(size=(N, 4, 4)) + 3 * np.eye(4)
    b = rng.normal(size=(N, 4))
    A0, b0 = A.copy(), b.copy()
    x = solve_small(A, b)
    assert np.array_equal(A, A0) and np.array_equal(b, b0)
    assert np.allclose(x, np.linalg.solve(A0, b0[..., None])[..., 0], atol=1e-12)
    At, Bt = np.ascontiguousarray(np.moveaxis(A, 0, -1)), np.ascontiguousarray(np.moveaxis(b[..., None], 0, -1))
    At0, Bt0 = At.copy(), Bt.copy()
    X = solve_small_batch_last(At, Bt)
    assert np.array_equal(At, At0) and np.array_equal(Bt, Bt0) and np.array_equal(X[:, 0].T, x)
    E = eliminate_batch_last(At, Bt)  # the fallback for batches with a singular system
    assert np.array_equal(At, At0) and np.array_equal(Bt, Bt0) and np.allclose(E, X, rtol=0, atol=1e-12)


def test_singular_systems_give_non_finite_rows_not_an_exception():
    A = np.zeros((2, 3, 3))
    A[1] = np.eye(3)
    x = solve_small(A, np.ones((2, 3)))
    assert not np.isfinite(x[0]).all() and np.allclose(x[1], 1.0)
    A[0] = np.inf  # a non-finite system
    x = solve_small(A, np.ones((2, 3)))
    assert not np.isfinite(x[0]).all() and np.allclose(x[1], 1.0)


def test_singular_systems_that_lapack_misses_give_non_finite_rows_and_leave_the_others_alone():
    """LAPACK finds a round-off pivot in a system with one row twice another and returns ~1e15s;
    such solutions (condition above SINGULAR_CONDITION) are redone by elimination, which finds the
    zero pivot.  A non-finite system gives non-finite rows without touching the others' bits."""
    rng = np.random.default_rng(0)
    A = rng.normal(size=(300, 1, 4, 4))
    A[:, :, 2] = 2 * A[:, :, 0]
    assert not any(np.isfinite(solve_small(a, np.ones((1, 4)))).all() for a in A)  # one at a time: LAPACK
    # raises for a batch with an exact zero pivot (then the whole batch is eliminated)
    A = rng.normal(size=(6, 3, 3)) + 3 * np.eye(3)
    b = rng.normal(size=(6, 3))
    x = solve_small(A, b)
    A[2, 0, 1] = np.nan
    y = solve_small(A, b)
    assert np.isnan(y[2]).all() and np.array_equal(np.delete(y, 2, 0), np.delete(x, 2, 0))


def test_unit_normal_and_weighted_lstsq():
    a, b = np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]])
    assert np.allclose(np.abs(unit_normal(a, b)), [[0, 0, 1.0]])
    rng = np.random.default_rng(1)
    A, t, w = rng.normal(size=(6, 4)), rng.normal(size=(6, 2)), np.array([2.0, 2, 2, 1, 1, 1])
    rel, x = weighted_lstsq(A, t, w)
    ref = -np.linalg.lstsq(A * w[:, None], t * w[:, None], rcond=None)[0]  # min |w (t + A x)|
    assert np.allclose(x, ref)
    r = (t + A @ x) * w[:, None]
    assert np.allclose(rel, np.linalg.norm(r, axis=0) / np.linalg.norm(t * w[:, None], axis=0))
    assert np.allclose((A * w[:, None]).T @ r, 0.0, atol=1e-12)  # normal equations: the residual is orthogonal


def test_single_threaded_blas_limits_every_blas_and_restores_it():
    """numpy's and scipy's BLAS both run on one thread inside, and as before outside (the
    controller is found once and reused)."""
    from threadpoolctl import threadpool_info

    from hkmu.core.linalg import single_threaded_blas

    def blas_threads():
        return {d["filepath"]: d["num_threads"] for d in threadpool_info() if d["user_api"] == "blas"}

    before = blas_threads()
    assert before, "no BLAS library found"
    for _ in range(2):
        with single_threaded_blas():
            inside = blas_threads()
        assert set(inside) == set(before) and set(inside.values()) == {1}
        assert blas_threads() == before


@pytest.mark.parametrize("workers", [1, 2, 3])
def test_run_chunks_covers_every_row_once_in_the_callers_errstate(workers):
    """Every row once whatever the threads; the caller's ``np.errstate`` holds in them (a 0/0 in a
    chunk warns nowhere), and an exception raised in a chunk is raised to the caller."""
    seen = np.zeros(1000, int)
    threads = set()

    def work(rows):
        threads.add(threading.get_ident())
        seen[rows] += 1
        np.zeros(2)[rows.start % 2:] / 0.0  # 0/0: invalid, silenced by the caller only

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with np.errstate(all="ignore"):
            run_chunks(1000, 64, work, workers)
    assert (seen == 1).all() and len(threads) <= workers

    def fail(rows):
        if rows.start == 128:
            raise ValueError("chunk 3")

    with pytest.raises(ValueError, match="chunk 3"):
        run_chunks(1000, 64, fail, workers)


@pytest.mark.parametrize("workers", [1, 2])
def test_a_chunk_pool_keeps_its_threads_over_calls(workers):
    """Every row once per call, the same threads over many calls, BLAS on one thread while open,
    exceptions raised to the caller."""
    from threadpoolctl import threadpool_info

    def blas_threads():
        return {d["filepath"]: d["num_threads"] for d in threadpool_info() if d["user_api"] == "blas"}

    seen = np.zeros(300, int)
    threads = set()

    def work(rows):
        threads.add(threading.get_ident())
        seen[rows] += 1

    before = blas_threads()
    with ChunkPool(workers) as pool:
        assert set(blas_threads().values()) == {1}
        for _ in range(20):
            pool.run(300, 16, work)
        with pytest.raises(ValueError, match="no"):
            pool.run(300, 16, lambda rows: (_ for _ in ()).throw(ValueError("no")))
    assert (seen == 20).all() and len(threads) <= workers and blas_threads() == before


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="processor affinity (Linux)")
def test_threads_follow_the_cores_the_process_may_use():
    code = ("import os; os.sched_setaffinity(0, {min(os.sched_getaffinity(0))}); "
            "from hkmu.core import linalg; from hkmu.model import errors; "
            "print(linalg.usable_cores(), linalg.THREADS, errors.MAP_WORKERS)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["1", "1", "1"]
    assert linalg.THREADS == min(2, len(os.sched_getaffinity(0)))
