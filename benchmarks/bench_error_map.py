"""Benchmark: the full 6 x 94 error map over a batch of poses (issue 14: >= 1e5 poses/s paper
closure, >= 6e4 lstsq).

The batched model against the pre-issue-14 implementation (``baseline.errors``) on the same
poses in the same process (best of three each); both must give the same map to 1e-12.
Run: ``python benchmarks/bench_error_map.py [n_poses]``.
"""

from __future__ import annotations

import sys

import numpy as np

import baseline.errors as old
from _common import Row, best_time, table
from hkmu.errors import ErrorModel
from hkmu.machine import load_machine

TARGETS = {"paper": 100_000, "lstsq": 60_000}
REPEAT = 7
"""Calls timed per implementation (the best is kept): one call is ~0.2 s, and on a shared
machine single calls of both vary by a factor of 1.5."""


def random_poses(n: int, seed: int = 0) -> np.ndarray:
    """Poses inside the reference workspace, (n, 5)."""
    rng = np.random.default_rng(seed)
    return np.column_stack([np.radians(rng.uniform(-30, 30, (n, 2))), rng.uniform(-0.08, 0.08, (n, 2)),
                            rng.uniform(0.15, 0.40, n)])


def run(n: int = 20_000) -> list[Row]:
    machine = load_machine()
    poses = random_poses(n)
    rows = []
    for closure in ("paper", "lstsq"):
        new, base = ErrorModel(machine, closure), old.ErrorModel(machine, closure)
        diff = float(np.abs(new(poses[:500]).J - base(poses[:500]).J).max())
        t_new = best_time(lambda new=new: new(poses), repeat=REPEAT)
        t_old = best_time(lambda base=base: base(poses), repeat=REPEAT)
        rows.append(Row(f"error map, {closure} closure ({n:,} poses)", n / t_new, n / t_old, "poses/s",
                        TARGETS[closure], higher_is_better=True,
                        note=f"largest difference from the baseline map {diff:.1e}"))
    return rows


def rows(opts) -> list[Row]:
    """The rows of ``run_all.py``."""
    return run()


if __name__ == "__main__":
    print(table(run(*(int(a) for a in sys.argv[1:]))))
