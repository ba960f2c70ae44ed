"""Benchmark: the full 6 x 94 error map over a batch of poses (targets: >= 1e5 poses/s with the
paper closure, >= 6e4 with lstsq).

``ErrorModel(machine, closure)(poses)`` of the current code against the baseline, the code at
commit ``BASELINE_COMMIT`` (``_worktree.py``; ``--baseline COMMIT`` or ``$HKMU_BASELINE`` for
another), each in its own process, alternated (current, baseline, current, baseline, ...: the
best call of each); both must give the same map of the first 500 poses to 1e-12.
Run: ``python benchmarks/bench_error_map.py [n_poses] [--rounds N] [--baseline COMMIT]``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

import _worktree
from _common import Row, best_time, table

TARGETS = {"paper": 100_000, "lstsq": 60_000}
ROUNDS = 3
"""Processes per implementation, alternated."""
REPEAT = 3
"""Calls timed in each process (the best is kept): one call is ~0.2 s, and on a shared machine
single calls vary by a factor of 1.5."""
COMPARED = 500
"""Poses whose maps are compared."""


def random_poses(n: int, seed: int = 0) -> np.ndarray:
    """Poses inside the reference workspace, (n, 5)."""
    rng = np.random.default_rng(seed)
    return np.column_stack([np.radians(rng.uniform(-30, 30, (n, 2))), rng.uniform(-0.08, 0.08, (n, 2)),
                            rng.uniform(0.15, 0.40, n)])


def measure(n: int, repeat: int, out: str) -> dict:
    """In the child process: the best of ``repeat`` maps of ``n`` poses per closure; the maps of
    the first poses saved to ``out``."""
    from hkmu import ErrorModel, load_machine

    machine = load_machine()
    poses = random_poses(n)
    times = {}
    for closure in TARGETS:
        model = ErrorModel(machine, closure)
        np.save(Path(out) / f"{closure}.npy", model(poses[:COMPARED]).J)  # (and warms the model up)
        times[closure] = best_time(lambda model=model: model(poses), repeat=repeat)
    return {"times": times}


def run(n: int = 20_000, rounds: int = ROUNDS) -> list[Row]:
    with tempfile.TemporaryDirectory(prefix="hkmu-bench-") as tmp:
        cur, base = _worktree.alternate("bench_error_map:measure", {"n": n, "repeat": REPEAT}, rounds, Path(tmp))
        diffs = {c: float(np.abs(np.load(cur.outs[0] / f"{c}.npy") - np.load(base.outs[0] / f"{c}.npy")).max())
                 for c in TARGETS}
    return [Row(f"error map, {closure} closure ({n:,} poses)", n / cur.times[closure], n / base.times[closure],
                "poses/s", target, higher_is_better=True,
                note=f"largest difference from the baseline map {diffs[closure]:.1e} ({_worktree.rounds_note(rounds)}, "
                     f"the best of {REPEAT} calls in each)")
            for closure, target in TARGETS.items()]


def rows(opts) -> list[Row]:
    """The rows of ``run_all.py``."""
    return run(rounds=opts.rounds or ROUNDS)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("n_poses", nargs="?", type=int, default=20_000)
    _worktree.add_arguments(ap, ROUNDS)
    opts = ap.parse_args(argv)
    print(f"baseline: {_worktree.use_options(opts)}")
    print(table(run(opts.n_poses, opts.rounds)))


if __name__ == "__main__":
    main(sys.argv[1:])
