"""Benchmark: ``hkmu design`` per candidate and on two workers.

* One candidate of the paper machine (a new geometry each time, so no cache helps): without a
  spec (workspace share, exact accuracy, identification, conditioning) and with the tolerance
  design (40 um / 0.01 deg), the mean of 16 candidates.
* 200 candidates (a Sobol' sweep of r_a, r_b, a with the spec) on two local worker processes and on
  a two-worker Dask LocalCluster started for the run (target: the Dask run within 15 % of the local
  one's time; both produce the same results file, checked).

Run: ``python benchmarks/bench_design.py``.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from _common import Row, table

FIELDS = ["--vary", "base_radius_m=0.16:0.24", "--vary", "platform_radius_m=0.10:0.18", "--vary",
          "limbs.*.link_length_m=0.28:0.36"]
SPEC = ["--spec-um", "40", "--spec-deg", "0.01"]


def per_candidate(with_spec: bool, n: int = 16) -> float:
    from hkmu.design.sweep import (
        SweepSettings,
        candidate_values,
        default_requirement,
        evaluate_candidate,
        parse_vary,
    )
    from hkmu.geometry.machine_file import load_machine

    m = load_machine(None)
    varies = [parse_vary(FIELDS[k + 1]) for k in range(0, len(FIELDS), 2)]
    values = candidate_values(varies, "sobol", n, seed=11 + with_spec)
    st = SweepSettings(requirement=default_requirement(m), spec={"sigma_T": 40e-6, "sigma_R": 1.7453292519943295e-4}
                       if with_spec else None)
    t0 = time.perf_counter()
    for v in values:
        evaluate_candidate(m.raw, str(m.source), varies, v, st)
    return (time.perf_counter() - t0) / n


def sweep(engine: list[str], out: Path) -> float:
    from hkmu.cli.app import main

    t0 = time.perf_counter()
    code = main(["design", *FIELDS, *SPEC, "--sample", "sobol", "--n", "200", "--out", str(out), "--quiet", "--json",
                 *engine])
    assert code == 0
    return time.perf_counter() - t0


def run() -> list[Row]:
    rows = [Row("design: one candidate, no spec", per_candidate(False), None, "s", 0.5,
                note="workspace share, exact accuracy, identification (modified, machine), conditioning"),
            Row("design: one candidate, with --spec", per_candidate(True), None, "s", 1.0,
                note="the above and the least tolerance cost (40 um / 0.01 deg)")]
    with tempfile.TemporaryDirectory() as tmp:
        local = sweep(["--processes", "2"], Path(tmp) / "local")
        dask = sweep(["--engine", "dask", "--workers", "2"], Path(tmp) / "dask")
        same = (Path(tmp) / "local" / "results.csv").read_bytes() == (Path(tmp) / "dask" / "results.csv").read_bytes()
    rows.append(Row("design: 200 candidates, Dask LocalCluster of 2 workers", dask, local, "s", 1.15 * local,
                    note=f"baseline: two local worker processes; results file {'identical' if same else 'DIFFERENT'}; "
                         "target: Dask within 15 % of the local time"))
    return rows


def rows(opts) -> list[Row]:
    """The rows of ``run_all.py``."""
    return run()


if __name__ == "__main__":
    print(table(run()))
