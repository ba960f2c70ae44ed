"""Benchmark: ``hkmu reproduce`` end to end (issue 14: default <= 25 s, ``--quick`` <= 6 s).

Each run in its own process, one after the other: the stages of the study before issue 14
(``_baseline_cli.py``) with today's core and with the numerical core of that time, then today's
whole command.  Their ``summary.json`` must hold the same numbers where they have them
(``compare_summaries.py``: timings aside, to round-off).  The figure is the wall time of the
command that runs the stages of issue 14 (start-up, imports, every figure of those stages and
the report included: figures are drawn while later stages compute, so the stages' own times
no longer add up to it); the note gives every stage's time and the whole command's wall time.
Run: ``python benchmarks/bench_reproduce.py [--quick]``.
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


def reproduce(out: Path, quick: bool, core: str) -> tuple[float, dict]:
    """Wall time of one ``hkmu reproduce`` in a fresh process, and its summary.

    ``core``: ``"baseline"`` or ``"current"`` (the stages of issue 14 only), ``"whole"`` (today's command).
    """
    entry = {"baseline": [str(HERE / "_baseline_cli.py")], "current": [str(HERE / "_baseline_cli.py"),
             "--current-core"], "whole": ["-m", "hkmu.cli"]}[core]
    cmd = [sys.executable, *entry, "reproduce", "--out", str(out), "--quiet"] + (["--quick"] if quick else [])
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    return wall, json.loads((out / "summary.json").read_text())


def run(quick: bool = False) -> list[Row]:
    kind = "quick" if quick else "default"
    with tempfile.TemporaryDirectory() as tmp:
        t_new, s_new = reproduce(Path(tmp) / "new", quick, "current")
        t_old, s_old = reproduce(Path(tmp) / "old", quick, "baseline")
        t_all, s_all = reproduce(Path(tmp) / "all", quick, "whole")
    diffs = [d for s in (s_new, s_all) for d in differences(s_old, s, rtol=1e-9, atol=1e-9, allow_new=True)]
    old_t, new_t = s_old["timings_s"], s_new["timings_s"]
    stages = ", ".join(f"{k} {v:.1f}/{old_t.get(k, float('nan')):.1f}" for k, v in new_t.items())
    same = ("summary.json numbers the same (largest relative difference above round-off "
            f"{max(max_relative_difference(s_old, s, 1e-9) for s in (s_new, s_all)):.1e})" if not diffs else
            f"summary.json: {len(diffs)} values differ, e.g. {diffs[0][0]}: {diffs[0][1]}")
    whole = ", ".join(f"{k} {v:.1f}" for k, v in s_all["timings_s"].items())
    return [Row(f"hkmu reproduce{' --quick' if quick else ''}, the stages of issue 14 (wall)", t_new, t_old, "s",
                TARGETS[kind], note=f"{same}; their stages today/baseline (s): {stages}; today's whole command "
                                    f"{t_all:.1f} s ({whole})")]


def rows(opts) -> list[Row]:
    """The rows of ``run_all.py`` (none with ``--no-reproduce``)."""
    return [] if opts.no_reproduce else run(quick=True) + run(quick=False)


if __name__ == "__main__":
    print(table(run(quick="--quick" in sys.argv[1:])))
