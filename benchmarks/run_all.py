"""Every benchmark, one table: figure, value, baseline, ratio, target, ok.

Each figure of the current code (the working tree) is timed against its baseline -- the code at
commit ``BASELINE_COMMIT`` (``_worktree.py``), checked out into a git worktree outside the
repository -- in the same run: the two run the same benchmark code in their own processes,
alternated (current, baseline, current, baseline, ...), and each keeps its best time, since a
shared machine's speed drifts; the ratio is the speed-up.  Values vary from run to run; the
ratios vary less.  Every ``bench_*.py`` with a ``rows(options)`` function adds its rows to the
table; the others run as scripts (with ``PYTHONPATH`` the working tree's ``src``, like the
current code's processes), their output below it.

Run: ``python benchmarks/run_all.py [--samples N] [--no-reproduce] [--tests] [--rounds N]
[--baseline COMMIT]`` (``--tests`` also times the test suite, which has no baseline;
``--baseline`` or ``$HKMU_BASELINE`` names another baseline commit).
"""

from __future__ import annotations

import argparse
import ast
import importlib
import os
import resource
import subprocess
import sys
import time

import _worktree
from _common import HERE, Row, table


def _children_cpu() -> float:
    """User and system CPU time of the finished child processes (and theirs), s."""
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def _current_env() -> dict[str, str]:
    """The environment of a process that runs the current code (the working tree's ``src``)."""
    return {**os.environ, "PYTHONPATH": str(_worktree.CURRENT_SRC)}


def _has_rows(path) -> bool:
    """Whether the benchmark defines ``rows(options)`` (read, not imported: the others import hkmu)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    return any(isinstance(node, ast.FunctionDef) and node.name == "rows" for node in tree.body)


def test_suite() -> Row:
    """Wall time of the whole test suite (target 40 s), and the CPU time of its processes (which
    varies less with the load of a shared machine)."""
    t0, cpu0 = time.perf_counter(), _children_cpu()
    done = subprocess.run([sys.executable, "-m", "pytest", "-p", "no:cacheprovider"], cwd=HERE.parent,
                          stdout=subprocess.PIPE, text=True, env=_current_env())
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
    _worktree.add_arguments(ap, None)
    opts = ap.parse_args(argv)
    baseline = _worktree.use_options(opts)  # (the benchmarks' children inherit it)
    print(f"... baseline: {baseline}", file=sys.stderr, flush=True)
    rows: list[Row] = []
    others: list[str] = []
    for path in sorted(HERE.glob("bench_*.py")):
        print(f"... {path.name}", file=sys.stderr, flush=True)
        if _has_rows(path):
            rows += importlib.import_module(path.stem).rows(opts)
        else:
            done = subprocess.run([sys.executable, str(path)], stdout=subprocess.PIPE, text=True, cwd=HERE.parent,
                                  env=_current_env())
            others.append(f"{path.name}:\n{done.stdout.rstrip()}")
    if opts.tests:
        print("... test suite", file=sys.stderr, flush=True)
        rows.append(test_suite())
    print(f"Baseline: the code at commit {baseline}\n")
    print(table(rows))
    for text in others:
        print("\n" + text)
    return 0 if all(r.ok for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
