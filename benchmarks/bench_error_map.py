"""Benchmark: the full 6 x 94 error mapping over a batch of poses (issue 3 target >= 1e4 poses/s).

Prints poses per second of the batched model and the ratio against a baseline measured in
the same process: the same model called pose by pose in a Python loop, on a subsample,
extrapolated.  Run: ``python benchmarks/bench_error_map.py [n_poses]``.
"""

import sys
import time

import numpy as np

from hkmu.errors import ErrorModel
from hkmu.machine import load_machine


def main(n: int = 20_000, baseline_n: int = 200) -> None:
    machine = load_machine()
    rng = np.random.default_rng(0)
    poses = np.column_stack([np.radians(rng.uniform(-30, 30, (n, 2))), rng.uniform(-0.08, 0.08, (n, 2)),
                             rng.uniform(0.15, 0.40, n)])
    for closure in ("paper", "lstsq"):
        model = ErrorModel(machine, closure)
        model(poses[:10])  # warm caches
        best = np.inf
        for _ in range(3):
            t0 = time.perf_counter()
            model(poses)
            best = min(best, time.perf_counter() - t0)
        t0 = time.perf_counter()
        for p in poses[:baseline_n]:
            model(p)
        loop = (time.perf_counter() - t0) / baseline_n * n
        print(f"{closure:5s}: batched {n / best:10.0f} poses/s ({best * 1e3:.1f} ms for {n}); "
              f"per-pose loop {n / loop:8.0f} poses/s; speed-up {loop / best:6.1f}x")


if __name__ == "__main__":
    main(*(int(a) for a in sys.argv[1:]))
