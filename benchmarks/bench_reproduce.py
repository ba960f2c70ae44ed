"""Benchmark: ``hkmu reproduce`` end to end (issue 14: default <= 25 s, ``--quick`` <= 6 s).

Each run in its own process: today's command and the same command with the numerical core of
before issue 14 (``_baseline_cli.py``, which runs the stages of that time), one after the other.
Their ``summary.json`` must hold the same numbers where both have them (``compare_summaries.py``:
timings aside, to round-off).  The figure is the time of the stages both ran; the note gives
every stage's time and the wall time of the whole command.  Run:
``python benchmarks/bench_reproduce.py [--quick]``.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _common import HERE, Row, table
from compare_summaries import differences, max_relative_difference

TARGETS = {"quick": 6.0, "default": 25.0}


def reproduce(out: Path, quick: bool, baseline: bool) -> tuple[float, dict]:
    """Wall time of one ``hkmu reproduce`` in a fresh process, and its summary."""
    entry = [str(HERE / "_baseline_cli.py")] if baseline else ["-m", "hkmu.cli"]
    cmd = [sys.executable, *entry, "reproduce", "--out", str(out), "--quiet"] + (["--quick"] if quick else [])
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    return wall, json.loads((out / "summary.json").read_text())


def run(quick: bool = False) -> list[Row]:
    kind = "quick" if quick else "default"
    with tempfile.TemporaryDirectory() as tmp:
        t_new, s_new = reproduce(Path(tmp) / "new", quick, baseline=False)
        t_old, s_old = reproduce(Path(tmp) / "old", quick, baseline=True)
    diffs = list(differences(s_old, s_new, rtol=1e-9, atol=1e-9, allow_new=True))
    old_t, new_t = s_old["timings_s"], s_new["timings_s"]
    common = [k for k in new_t if k in old_t]
    stages = ", ".join(f"{k} {v:.1f}/{old_t.get(k, float('nan')):.1f}" for k, v in new_t.items())
    same = ("summary.json numbers the same (largest relative difference above round-off "
            f"{max_relative_difference(s_old, s_new, 1e-9):.1e})" if not diffs else
            f"summary.json: {len(diffs)} values differ, e.g. {diffs[0][0]}: {diffs[0][1]}")
    return [Row(f"hkmu reproduce{' --quick' if quick else ''}, the stages of issue 14",
                sum(new_t[k] for k in common), sum(old_t[k] for k in common), "s", TARGETS[kind],
                note=f"{same}; stages new/baseline (s): {stages}; wall time of the command {t_new:.1f} / "
                     f"{t_old:.1f} s")]


def rows(opts) -> list[Row]:
    """The rows of ``run_all.py`` (none with ``--no-reproduce``)."""
    return [] if opts.no_reproduce else run(quick=True) + run(quick=False)


if __name__ == "__main__":
    print(table(run(quick="--quick" in sys.argv[1:])))
