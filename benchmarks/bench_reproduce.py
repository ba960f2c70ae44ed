"""Benchmark: ``hkmu reproduce`` end to end (targets: default <= 25 s, ``--quick`` <= 6 s).

Each run in its own process, the current code and the baseline (the code at commit
``BASELINE_COMMIT``, ``_worktree.py``; ``--baseline COMMIT`` or ``$HKMU_BASELINE`` for another)
alternated: the command with only the study's first six stages (:data:`CORE_STAGES`: workspace
to compensation), ``rounds`` times each, then the whole command once each.  Their
``summary.json`` must hold the same numbers where both have them (``compare_summaries.py``:
timings aside, to round-off).  The figure is the best wall time of the process that runs the
six stages (start-up, imports, every figure of those stages and the report included: figures
are drawn while later stages compute, so the stages' own times no longer add up to it); the
note gives every stage's best time and the whole command's wall time, both for the current
code and the baseline.  Run: ``python benchmarks/bench_reproduce.py [--quick] [--rounds N]
[--baseline COMMIT]``.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import _worktree
from _common import Row, table
from compare_summaries import differences, max_relative_difference

TARGETS = {"quick": 6.0, "default": 25.0}
ROUNDS = 2
"""Runs of the six stages per implementation, alternated."""
CORE_STAGES = ("workspace", "error model", "validation", "accuracy", "identification", "compensation")
"""The stages timed by the figure, by name: the paper's study; the later ones (corrected motion,
calibration, tolerance design) are timed by the whole command."""
STAGE = "stage: "


def reproduce(out: str, quick: bool, stages: list[str] | None = None) -> dict:
    """In the child process: ``hkmu reproduce --out OUT --quiet [--quick]``, with only the stages
    named in ``stages`` (``None``: all); returns the summary and its stages' times."""
    report = _worktree.hkmu_module("io.report")
    main = _worktree.hkmu_module("cli.app").main
    if stages is not None:
        study = getattr(report, "study", report)  # where the runner reads them (a module before the split)
        study.STAGES = tuple(s for s in study.STAGES if s.name in stages)
    folder = Path(out) / "report"
    code = main(["reproduce", "--out", str(folder), "--quiet"] + (["--quick"] if quick else []))
    if code:
        raise SystemExit(code)
    summary = json.loads((folder / "summary.json").read_text())
    return {"summary": summary, "times": {STAGE + k: v for k, v in summary["timings_s"].items()}}


def _agreement(pairs: list[tuple[dict, dict]]) -> str:
    diffs = [d for old, new in pairs for d in differences(old, new, rtol=1e-9, atol=1e-9, allow_new=True)]
    if diffs:
        return f"summary.json: {len(diffs)} values differ, e.g. {diffs[0][0]}: {diffs[0][1]}"
    worst = max(max_relative_difference(old, new, 1e-9) for old, new in pairs)
    return f"summary.json numbers the same (largest relative difference above round-off {worst:.1e})"


def _stage_times(side: _worktree.Side) -> dict[str, float]:
    return {k[len(STAGE):]: v for k, v in side.times.items() if k.startswith(STAGE)}


def run(quick: bool = False, rounds: int = ROUNDS) -> list[Row]:
    kind = "quick" if quick else "default"
    with tempfile.TemporaryDirectory(prefix="hkmu-bench-") as tmp:
        cur, base = _worktree.alternate("bench_reproduce:reproduce", {"quick": quick, "stages": list(CORE_STAGES)},
                                        rounds, Path(tmp) / "stages")
        cur_all, base_all = _worktree.alternate("bench_reproduce:reproduce", {"quick": quick}, 1, Path(tmp) / "all")
    same = _agreement([(base.result["summary"], cur.result["summary"]),
                       (base_all.result["summary"], cur_all.result["summary"])])
    new_t, old_t = _stage_times(cur), _stage_times(base)
    stages = ", ".join(f"{k} {v:.1f}/{old_t.get(k, float('nan')):.1f}" for k, v in new_t.items())
    new_all, old_all = _stage_times(cur_all), _stage_times(base_all)
    whole = ", ".join(f"{k} {v:.1f}/{old_all.get(k, float('nan')):.1f}" for k, v in new_all.items())
    wall = "process wall"
    return [Row(f"hkmu reproduce{' --quick' if quick else ''}, the first six stages (wall)", cur.times[wall],
                base.times[wall], "s", TARGETS[kind],
                note=f"{same}; {_worktree.rounds_note(rounds)}; their stages current/baseline (s): {stages}; the whole "
                     f"command {cur_all.times[wall]:.1f}/{base_all.times[wall]:.1f} s (one run each: {whole})")]


def rows(opts) -> list[Row]:
    """The rows of ``run_all.py`` (none with ``--no-reproduce``)."""
    if opts.no_reproduce:
        return []
    rounds = opts.rounds or ROUNDS
    return run(quick=True, rounds=rounds) + run(quick=False, rounds=rounds)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="hkmu reproduce --quick")
    _worktree.add_arguments(ap, ROUNDS)
    opts = ap.parse_args(argv)
    print(f"baseline: {_worktree.use_options(opts)}")
    print(table(run(opts.quick, opts.rounds)))


if __name__ == "__main__":
    main(sys.argv[1:])
