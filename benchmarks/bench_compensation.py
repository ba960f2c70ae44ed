"""Benchmark: the identification and compensation stages of ``hkmu reproduce`` (issue 14:
compensation <= 5 s).

Both stages as the report runs them at the default sizes (identification on 7 x 7 grids;
compensation on 21 x 21 grids, 10^5 machines), against the pre-issue-14 implementation
(``baseline.identification``, ``baseline.compensation``) in the same process.  The tables
must agree (compared to 1e-9).  Run: ``python benchmarks/bench_compensation.py [samples]``.
"""

from __future__ import annotations

import sys
import time
from types import ModuleType

import numpy as np

import baseline.compensation as old_compensation
import baseline.errors as old_errors
import baseline.identification as old_identification
from _common import Row, table
from hkmu import compensation, identification
from hkmu.accuracy import accuracy_study, clear_cache
from hkmu.errors import ErrorModel
from hkmu.machine import load_machine
from hkmu.validation import random_reachable_poses


def identification_stage(model, ident: ModuleType, grid: int = 7) -> dict:
    """The report's identification calls: the three methods, the rule variant, Tables V-VII."""
    poses = ident.sample_poses(model.machine, grid)
    proj = ident.projection_method(model, poses)
    mod = ident.modified_projection_method(model, poses, projection=proj)
    mod_a = ident.modified_projection_method(model, poses, projection=proj, parallel_rule="actuators")
    mach = ident.machine_method(model, poses)
    tables = ident.correction_tables(model, mod)
    return {"projection": proj, "modified": mod, "modified_actuators": mod_a, "machine": mach, "tables": tables}


def compensation_stage(model, comp: ModuleType, ids: dict, samples: int, n: int = 21, seed: int = 0) -> dict:
    """The report's compensation calls for both workspaces and the exact nonlinear check."""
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


def run(samples: int = 100_000) -> list[Row]:
    machine = load_machine()
    new_model, old_model = ErrorModel(machine), old_errors.ErrorModel(machine)
    t0 = time.perf_counter()
    ids = identification_stage(new_model, identification)
    t_id = time.perf_counter() - t0
    t0 = time.perf_counter()
    ids_old = identification_stage(old_model, old_identification)
    t_id_old = time.perf_counter() - t0
    same_sets = all(ids[k].compensable == ids_old[k].compensable for k in ("projection", "modified", "machine"))
    d_tables = largest_difference(ids["tables"], ids_old["tables"])
    clear_cache()
    for ws in ("orientation", "position"):  # as in reproduce: the accuracy stage has run (untimed)
        accuracy_study(new_model, ws, method="mc", samples=samples, seed=0, n=21)
    t0 = time.perf_counter()
    new = compensation_stage(new_model, compensation, ids, samples)
    t_comp = time.perf_counter() - t0
    t0 = time.perf_counter()
    old = compensation_stage(old_model, old_compensation, ids_old, samples)
    t_comp_old = time.perf_counter() - t0
    return [Row("identification stage of reproduce", t_id, t_id_old, "s", 5.0,
                note=f"same sets: {same_sets}; Tables V-VII differ by {d_tables:.1e}"),
            Row(f"compensation stage of reproduce ({samples:,} machines)", t_comp, t_comp_old, "s", 5.0,
                note=f"tables differ by {largest_difference(new, old):.1e}; after the accuracy stage, as in "
                     "reproduce (no compensation is the accuracy study: its statistics are reused)")]


def rows(opts) -> list[Row]:
    """The rows of ``run_all.py``."""
    return run(opts.samples)


if __name__ == "__main__":
    np.seterr(all="ignore")
    print(table(run(*(int(a) for a in sys.argv[1:]))))
