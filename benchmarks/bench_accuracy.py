"""Benchmark: the paper-size accuracy study (issue 4).

Both workspaces, 3 planes, 21 x 21 grids (2646 poses), 10^5 Monte Carlo machines, timed for
``mc`` and ``exact``; each printed as a ratio against a plain per-sample Python loop (every
sample a machine evaluated at all poses with one matrix-vector product) measured in the same
run on a subsample and extrapolated.  Targets on a 2-core machine: mc < 10 s, exact < 0.5 s.
Run: ``python benchmarks/bench_accuracy.py [samples]``.
"""

import sys
import time

import numpy as np

from hkmu.accuracy import draw_samples, exact_stats, monte_carlo, study_grid
from hkmu.errors import ErrorModel
from hkmu.machine import load_machine


def main(samples: int = 100_000, baseline_samples: int = 300) -> None:
    machine = load_machine()
    model = ErrorModel(machine)
    t0 = time.perf_counter()
    grids = [study_grid(machine, ws, 21) for ws in ("orientation", "position")]
    poses = np.concatenate([g.poses.reshape(-1, 5) for g in grids])  # all 2646, reachable or not
    J = model(poses).J
    t_model = time.perf_counter() - t0
    sig = model.sigmas
    print(f"{len(poses)} poses; grids + error maps: {t_model:.3f} s")

    t0 = time.perf_counter()
    monte_carlo(J, sig, samples, seed=0)
    t_mc = time.perf_counter() - t0

    t0 = time.perf_counter()
    exact_stats(J, sig)
    t_exact = time.perf_counter() - t0

    # baseline: a per-sample Python loop (one machine at a time, all poses vectorised)
    D = draw_samples(sig, baseline_samples, seed=0)
    t0 = time.perf_counter()
    acc_T = np.zeros(len(poses))
    acc_R = np.zeros(len(poses))
    for k in range(baseline_samples):
        t = J @ D[k]  # (P, 6)
        acc_T += np.linalg.norm(t[:, 3:], axis=1)
        acc_R += np.linalg.norm(t[:, :3], axis=1)
    t_loop = (time.perf_counter() - t0) / baseline_samples * samples
    print(f"mc    ({samples:,} machines): {t_mc:7.2f} s   per-sample loop (extrapolated) {t_loop:8.1f} s   "
          f"ratio {t_loop / t_mc:6.1f}x   target < 10 s: {'ok' if t_mc < 10 else 'MISSED'}")
    print(f"exact (no sampling)      : {t_exact:7.3f} s   per-sample loop (extrapolated) {t_loop:8.1f} s   "
          f"ratio {t_loop / t_exact:6.0f}x   target < 0.5 s: {'ok' if t_exact < 0.5 else 'MISSED'}")


if __name__ == "__main__":
    main(*(int(a) for a in sys.argv[1:]))
