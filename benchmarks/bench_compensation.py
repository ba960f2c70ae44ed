"""Benchmark: the identification and compensation stages of ``hkmu reproduce`` (targets: 5 s each).

Both stages as the report runs them at the default sizes (identification on 7 x 7 grids;
compensation on 21 x 21 grids, 10^5 machines, after the accuracy stage, untimed, as in
reproduce) on the current code and on the baseline, the code at commit ``BASELINE_COMMIT``
(``_worktree.py``; ``--baseline COMMIT`` or ``$HKMU_BASELINE`` for another), each in its own
process, alternated (current, baseline, current, baseline, ...: the best of each).  The
identified sets must be the same and the tables agree (compared to 1e-9).
Run: ``python benchmarks/bench_compensation.py [samples] [--rounds N] [--baseline COMMIT]``.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import _worktree
from _common import Row, table

ROUNDS = 2
"""Processes per implementation, alternated (each runs the accuracy and compensation stages: ~15 s)."""
METHODS = ("projection", "modified", "machine")


def identification_stage(model, grid: int = 7) -> dict:
    """The report's identification calls: the three methods, the rule variant, Tables V-VII."""
    ident = _worktree.hkmu_module("statistics.identification")

    poses = ident.sample_poses(model.machine, grid)
    proj = ident.projection_method(model, poses)
    mod = ident.modified_projection_method(model, poses, projection=proj)
    mod_a = ident.modified_projection_method(model, poses, projection=proj, parallel_rule="actuators")
    mach = ident.machine_method(model, poses)
    tables = ident.correction_tables(model, mod)
    return {"projection": proj, "modified": mod, "modified_actuators": mod_a, "machine": mach, "tables": tables}


def compensation_stage(model, ids: dict, samples: int, n: int = 21, seed: int = 0) -> dict:
    """The report's compensation calls for both workspaces and the exact nonlinear check."""
    random_reachable_poses = _worktree.hkmu_module("model.validation").random_reachable_poses
    comp = _worktree.hkmu_module("statistics.compensation")

    ident = {"projection": ids["projection"], "modified": ids["modified"]}
    ident_a = {"projection": ids["projection"], "modified": ids["modified_actuators"]}
    out = {}
    for ws in ("orientation", "position"):
        study = comp.compensation_study
        out[ws] = {"mc": study(model, ident, ws, method="mc", samples=samples, seed=seed, n=n).table(),
                   "no_zero": study(model, ident, ws, method="exact", n=n, zero_offsets=False).table(),
                   "alt": study(model, ident_a, ws, method="exact", n=n).table(),
                   "exact": study(model, ident, ws, method="exact", n=n).table()}
    poses = random_reachable_poses(model.machine, 10, seed=seed + 5)
    out["nonlinear"] = comp.exact_machine_compensation(model, poses, n_machines=20, seed=seed + 1)
    return out


def measure(samples: int, out: str) -> dict:
    """In the child process: both stages timed, their results written to ``out/results.json``."""
    from hkmu import ErrorModel, load_machine

    accuracy = _worktree.hkmu_module("statistics.accuracy")
    accuracy_study, clear_cache = accuracy.accuracy_study, accuracy.clear_cache

    model = ErrorModel(load_machine())
    t0 = time.perf_counter()
    ids = identification_stage(model)
    t_id = time.perf_counter() - t0
    clear_cache()
    for ws in ("orientation", "position"):  # as in reproduce: the accuracy stage has run (untimed)
        accuracy_study(model, ws, method="mc", samples=samples, seed=0, n=21)
    t0 = time.perf_counter()
    comp = compensation_stage(model, ids, samples)
    t_comp = time.perf_counter() - t0
    results = {"sets": {k: list(ids[k].compensable) for k in METHODS}, "tables": ids["tables"], "compensation": comp}
    (Path(out) / "results.json").write_text(json.dumps(_worktree.plain(results)))
    return {"times": {"identification": t_id, "compensation": t_comp}}


def largest_difference(a, b, atol: float = 1e-9) -> float:
    """Largest relative difference between two nested results (dicts, lists, numbers); values
    both below ``atol`` (round-off of zero: um, deg, relative residuals) count as equal."""
    if isinstance(a, dict):
        return max((largest_difference(a[k], b[k], atol) for k in a), default=0.0)
    if isinstance(a, (list, tuple)):
        return max((largest_difference(x, y, atol) for x, y in zip(a, b, strict=True)), default=0.0)
    if isinstance(a, float):
        if a == b or max(abs(a), abs(b)) < atol:
            return 0.0
        return abs(a - b) / max(abs(a), abs(b))
    return 0.0 if a == b else float("inf")


def run(samples: int = 100_000, rounds: int = ROUNDS) -> list[Row]:
    with tempfile.TemporaryDirectory(prefix="hkmu-bench-") as tmp:
        cur, base = _worktree.alternate("bench_compensation:measure", {"samples": samples}, rounds, Path(tmp))
        new, old = (json.loads((side.outs[0] / "results.json").read_text()) for side in (cur, base))
    same_sets = all(new["sets"][k] == old["sets"][k] for k in METHODS)
    d_tables = largest_difference(new["tables"], old["tables"])
    each = _worktree.rounds_note(rounds)
    return [Row("identification stage of reproduce", cur.times["identification"], base.times["identification"], "s",
                5.0, note=f"same sets: {same_sets}; Tables V-VII differ by {d_tables:.1e} ({each})"),
            Row(f"compensation stage of reproduce ({samples:,} machines)", cur.times["compensation"],
                base.times["compensation"], "s", 5.0,
                note=f"tables differ by {largest_difference(new['compensation'], old['compensation']):.1e}; after "
                     "the accuracy stage, as in reproduce (no compensation is the accuracy study: its statistics "
                     f"are reused) ({each})")]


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
