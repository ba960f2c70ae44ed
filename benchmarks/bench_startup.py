"""Benchmark: start-up of the command line (target: <= 0.25 s each on this 2-core machine).

``hkmu --help``, ``hkmu info`` and ``hkmu ik --pose 10,20,0,0,0.3`` as fresh processes
(``python -m hkmu.cli``), the current code alternated with the baseline commit's
(``_worktree.py``; ``--baseline COMMIT`` in ``run_all.py``), five rounds, the best wall time of each.

Run: ``python benchmarks/bench_startup.py``.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time

import _worktree
from _common import Row, table

COMMANDS = {"hkmu --help": ["--help"], "hkmu info": ["info"], "hkmu ik --pose": ["ik", "--pose", "10,20,0,0,0.3"]}
TARGET_S = 0.25
ROUNDS = 5


def _once(src, argv) -> float:
    env = {**os.environ, "PYTHONPATH": str(src)}
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "hkmu.cli", *argv], env=env, stdout=subprocess.DEVNULL, check=True)
    return time.perf_counter() - t0


def run(baseline: str | None = None) -> list[Row]:
    base_src = _worktree.baseline_src(baseline)
    rows = []
    for name, argv in COMMANDS.items():
        cur, old = float("inf"), float("inf")
        for _ in range(ROUNDS):
            cur = min(cur, _once(_worktree.CURRENT_SRC, argv))
            old = min(old, _once(base_src, argv))
        rows.append(Row(f"start-up: {name}", cur, old, "s", TARGET_S,
                        note="a fresh process; baseline: the baseline commit, alternated"))
    return rows


def rows(opts) -> list[Row]:
    """The rows of ``run_all.py``."""
    return run(getattr(opts, "baseline", None))


if __name__ == "__main__":
    print(table(run()))
