"""Benchmark: the paper-size accuracy study (targets: exact <= 0.3 s, Monte Carlo <= 4.5 s).

Both workspaces, 3 planes, 21 x 21 grids (2646 poses, reachable or not), 10^5 Monte Carlo
machines: ``hkmu.statistics.accuracy.exact_stats`` and ``monte_carlo`` of the current code against the
baseline, the code at commit ``BASELINE_COMMIT`` (``_worktree.py``; ``--baseline COMMIT`` or
``$HKMU_BASELINE`` for another), each in its own process, alternated (current, baseline,
current, baseline, ...: the best of each), on the same error maps (the current code's, computed
once).  The Monte Carlo statistics must be bit for bit the same; the exact ones the same to 1e-12.
Run: ``python benchmarks/bench_accuracy.py [samples] [--rounds N] [--baseline COMMIT]``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import _worktree
from _common import Row, best_time, table

ROUNDS = 2
"""Processes per implementation, alternated (each runs one Monte Carlo study: ~5 s)."""


def save_study_maps(out: str) -> dict:
    """In the child process: the error maps of the 2646 poses of both study grids and the sigmas,
    saved as ``out/maps.npz``."""
    from hkmu import ErrorModel, load_machine

    study_grid = _worktree.hkmu_module("statistics.accuracy").study_grid
    machine = load_machine()
    model = ErrorModel(machine)
    grids = [study_grid(machine, ws, 21) for ws in ("orientation", "position")]
    poses = np.concatenate([g.poses.reshape(-1, 5) for g in grids])
    np.savez(Path(out) / "maps.npz", J=model(poses).J, sigmas=model.sigmas)
    return {}


def _save_stats(path: Path, stats: dict) -> None:
    np.savez(path, **{f"{name}/{key}": v for name, s in stats.items() for key, v in s.items()})


def measure(maps: str, samples: int, out: str) -> dict:
    """In the child process: the exact statistics (best of three, cache cleared) and one Monte
    Carlo study of the maps in ``maps``, both saved to ``out``."""
    accuracy = _worktree.hkmu_module("statistics.accuracy")
    with np.load(maps) as data:
        J, sig = data["J"], data["sigmas"]
    clear = getattr(accuracy, "clear_cache", lambda: None)
    exact = accuracy.exact_stats(J, sig)
    t_exact = best_time(lambda: (clear(), accuracy.exact_stats(J, sig)))  # the computation, not the stored result
    accuracy.monte_carlo(J[:64], sig, 2 * 4096, seed=1)  # warm up (threads, allocator) before timing
    clear()
    t0 = time.perf_counter()
    mc = accuracy.monte_carlo(J, sig, samples, seed=0)
    t_mc = time.perf_counter() - t0
    _save_stats(Path(out) / "exact.npz", exact)
    _save_stats(Path(out) / "mc.npz", mc)
    return {"times": {"exact": t_exact, "mc": t_mc}, "poses": len(J)}


def largest_relative_difference(a, b) -> float:
    return max(float(np.max(np.abs(a[k] - b[k]) / np.maximum(np.abs(b[k]), 1e-300))) for k in a.files)


def bit_for_bit(a, b) -> bool:
    return sorted(a.files) == sorted(b.files) and all(np.array_equal(a[k], b[k]) for k in a.files)


def run(samples: int = 100_000, rounds: int = ROUNDS) -> list[Row]:
    with tempfile.TemporaryDirectory(prefix="hkmu-bench-") as tmp:
        maps = Path(tmp) / "maps"
        maps.mkdir()
        _worktree.measure(_worktree.CURRENT_SRC, "bench_accuracy:save_study_maps", out=maps)
        cur, base = _worktree.alternate("bench_accuracy:measure", {"maps": str(maps / "maps.npz"),
                                                                   "samples": samples}, rounds, Path(tmp))
        with np.load(cur.outs[0] / "exact.npz") as a, np.load(base.outs[0] / "exact.npz") as b:
            d_exact = largest_relative_difference(a, b)
        with np.load(cur.outs[0] / "mc.npz") as a, np.load(base.outs[0] / "mc.npz") as b:
            same = bit_for_bit(a, b)
    P = cur.result["poses"]
    each = _worktree.rounds_note(rounds)
    return [Row(f"exact study ({P} poses)", cur.times["exact"], base.times["exact"], "s", 0.3,
                note=f"largest relative difference from the baseline {d_exact:.1e} ({each}, 3 calls in each)"),
            Row(f"Monte Carlo study ({P} poses x {samples:,} machines)", cur.times["mc"], base.times["mc"], "s", 4.5,
                note=("statistics bit for bit those of the baseline" if same else
                      "STATISTICS DIFFER FROM THE BASELINE") + f" ({each})")]


def rows(opts) -> list[Row]:
    """The rows of ``run_all.py``."""
    return run(opts.samples, opts.rounds or ROUNDS)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("samples", nargs="?", type=int, default=100_000)
    _worktree.add_arguments(ap, ROUNDS)
    opts = ap.parse_args(argv)
    print(f"baseline: {_worktree.use_options(opts)}")
    print(table(run(opts.samples, opts.rounds)))


if __name__ == "__main__":
    main(sys.argv[1:])
