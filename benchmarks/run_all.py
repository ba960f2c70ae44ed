"""Every benchmark, one table: figure, value, baseline, ratio, target, ok (issue 14).

Each figure is timed against its baseline -- the implementation before issue 14, frozen in
``benchmarks/baseline`` -- in the same process (or, for ``hkmu reproduce``, in two processes
run one after the other); the ratio is the speed-up.  The machine is shared, so values vary
from run to run; the ratios vary less.

Run: ``python benchmarks/run_all.py [--samples N] [--no-reproduce] [--tests]``
(``--tests`` also times the test suite, which has no baseline).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time

import bench_accuracy
import bench_compensation
import bench_error_map
import bench_reproduce
from _common import HERE, Row, table


def test_suite() -> Row:
    """Wall time of the whole test suite (target 40 s)."""
    t0 = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider"], cwd=HERE.parent,
                          stdout=subprocess.PIPE, text=True)
    wall = time.perf_counter() - t0
    last = done.stdout.strip().splitlines()[-1] if done.stdout.strip() else ""
    return Row("test suite", wall, None, "s", 40.0, note=last)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=100_000, help="Monte Carlo machines (default 100,000)")
    ap.add_argument("--no-reproduce", action="store_true", help="skip the two end-to-end runs")
    ap.add_argument("--tests", action="store_true", help="also time the test suite")
    args = ap.parse_args(argv)
    rows: list[Row] = []
    for name, run in (("error map", bench_error_map.run),
                      ("accuracy", lambda: bench_accuracy.run(args.samples)),
                      ("stages", lambda: bench_compensation.run(args.samples))):
        print(f"... {name}", file=sys.stderr, flush=True)
        rows += run()
    if not args.no_reproduce:
        for quick in (True, False):
            print(f"... hkmu reproduce{' --quick' if quick else ''}", file=sys.stderr, flush=True)
            rows += bench_reproduce.run(quick)
    if args.tests:
        print("... test suite", file=sys.stderr, flush=True)
        rows.append(test_suite())
    print(table(rows))
    return 0 if all(r.ok for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
