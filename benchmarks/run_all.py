"""Every benchmark, one table: figure, value, baseline, ratio, target, ok (issue 14).

Each figure is timed against its baseline -- the implementation before issue 14, frozen in
``benchmarks/baseline`` -- in the same process (or, for ``hkmu reproduce``, in two processes
run one after the other); the ratio is the speed-up.  The machine is shared, so values vary
from run to run; the ratios vary less.  Every ``bench_*.py`` with a ``rows(options)``
function adds its rows to the table; the others run as scripts, their output below it.

Run: ``python benchmarks/run_all.py [--samples N] [--no-reproduce] [--tests]``
(``--tests`` also times the test suite, which has no baseline).
"""

from __future__ import annotations

import argparse
import importlib
import resource
import subprocess
import sys
import time

from _common import HERE, Row, table


def _children_cpu() -> float:
    """User and system CPU time of the finished child processes (and theirs), s."""
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def test_suite() -> Row:
    """Wall time of the whole test suite (target 40 s), and the CPU time of its processes (which
    varies less with the load of a shared machine)."""
    t0, cpu0 = time.perf_counter(), _children_cpu()
    done = subprocess.run([sys.executable, "-m", "pytest", "-p", "no:cacheprovider"], cwd=HERE.parent,
                          stdout=subprocess.PIPE, text=True)
    wall, cpu = time.perf_counter() - t0, _children_cpu() - cpu0
    lines = done.stdout.strip().splitlines()
    failed = [line for line in lines if line.startswith(("FAILED", "ERROR"))]
    note = (f"{len(failed)} failed, the first: {failed[0]}" if failed else (lines[-1] if lines else "")) \
        + f" (exit code {done.returncode}); {cpu:.0f} s of CPU ({cpu / wall:.2f} cores busy)"
    return Row("test suite", wall, None, "s", 40.0, note=note)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=100_000, help="Monte Carlo machines (default 100,000)")
    ap.add_argument("--no-reproduce", action="store_true", help="skip the end-to-end runs of hkmu reproduce")
    ap.add_argument("--tests", action="store_true", help="also time the test suite")
    opts = ap.parse_args(argv)
    rows: list[Row] = []
    others: list[str] = []
    for path in sorted(HERE.glob("bench_*.py")):
        print(f"... {path.name}", file=sys.stderr, flush=True)
        module = importlib.import_module(path.stem)
        if hasattr(module, "rows"):
            rows += module.rows(opts)
        else:
            done = subprocess.run([sys.executable, str(path)], stdout=subprocess.PIPE, text=True, cwd=HERE.parent)
            others.append(f"{path.name}:\n{done.stdout.rstrip()}")
    if opts.tests:
        print("... test suite", file=sys.stderr, flush=True)
        rows.append(test_suite())
    print(table(rows))
    for text in others:
        print("\n" + text)
    return 0 if all(r.ok for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
