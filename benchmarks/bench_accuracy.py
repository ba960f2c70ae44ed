"""Benchmark: the paper-size accuracy study (issue 14: exact <= 0.3 s, Monte Carlo <= 4.5 s).

Both workspaces, 3 planes, 21 x 21 grids (2646 poses, reachable or not), 10^5 Monte Carlo
machines, timed for ``exact_stats`` and ``monte_carlo`` against the pre-issue-14
implementation (``baseline.accuracy``) on the same error maps in the same process.  The
Monte Carlo statistics must be bit for bit the same; the exact ones the same to 1e-12.
Run: ``python benchmarks/bench_accuracy.py [samples]``.
"""

from __future__ import annotations

import sys
import time

import numpy as np

import baseline.accuracy as old
from _common import Row, best_time, table
from hkmu.accuracy import clear_cache, exact_stats, monte_carlo, study_grid
from hkmu.errors import ErrorModel
from hkmu.machine import load_machine


def study_maps() -> tuple[np.ndarray, np.ndarray]:
    """Error maps of the 2646 poses of both study grids and the sigmas."""
    machine = load_machine()
    model = ErrorModel(machine)
    grids = [study_grid(machine, ws, 21) for ws in ("orientation", "position")]
    poses = np.concatenate([g.poses.reshape(-1, 5) for g in grids])
    return model(poses).J, model.sigmas


def largest_relative_difference(a: dict, b: dict) -> float:
    return max(float(np.max(np.abs(a[n][k] - b[n][k]) / np.maximum(np.abs(b[n][k]), 1e-300)))
               for n in a for k in a[n])


def run(samples: int = 100_000) -> list[Row]:
    J, sig = study_maps()
    P = len(J)
    ex_new, ex_old = exact_stats(J, sig), old.exact_stats(J, sig)
    t_ex = best_time(lambda: (clear_cache(), exact_stats(J, sig)))  # the computation, not the stored result
    t_ex_old = best_time(lambda: old.exact_stats(J, sig))
    monte_carlo(J[:64], sig, 2 * 4096, seed=1)  # warm both up (threads, allocator) before timing
    old.monte_carlo(J[:64], sig, 2 * 4096, seed=1)
    clear_cache()
    t0 = time.perf_counter()
    mc_new = monte_carlo(J, sig, samples, seed=0)
    t_mc = time.perf_counter() - t0
    t0 = time.perf_counter()
    mc_old = old.monte_carlo(J, sig, samples, seed=0)
    t_mc_old = time.perf_counter() - t0
    same = all(np.array_equal(mc_new[n][k], mc_old[n][k]) for n in mc_old for k in mc_old[n])
    d_exact = largest_relative_difference(ex_new, ex_old)
    return [Row(f"exact study ({P} poses)", t_ex, t_ex_old, "s", 0.3,
                note=f"largest relative difference from the baseline {d_exact:.1e}"),
            Row(f"Monte Carlo study ({P} poses x {samples:,} machines)", t_mc, t_mc_old, "s", 4.5,
                note="statistics bit for bit those of the baseline" if same else "STATISTICS DIFFER FROM THE BASELINE")]


def rows(opts) -> list[Row]:
    """The rows of ``run_all.py``."""
    return run(opts.samples)


if __name__ == "__main__":
    print(table(run(*(int(a) for a in sys.argv[1:]))))
