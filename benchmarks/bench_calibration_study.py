"""Benchmark: ``hkmu calibrate study`` (20 cases, 200 machines in the main case, 50 in each sweep)
in one process against its cases shared among forked processes, one per usable core.

Both runs in this process, one after the other, with the same settings; the case tables must be
identical (the seconds aside).  Run: ``python benchmarks/bench_calibration_study.py [machines]``.
"""

from __future__ import annotations

import sys
import time

from hkmu.calibration.study import StudySettings, calibration_study
from hkmu.core.forked import default_processes
from hkmu.geometry.machine_file import load_machine


def run(machines: int = 200) -> None:
    machine = load_machine()
    s = StudySettings(machines=machines, sweep_machines=min(50, machines))
    processes = max(default_processes(), 2)
    times, tables = {}, {}
    for n in (0, processes):
        t0 = time.perf_counter()
        study = calibration_study(machine, s, processes=n)
        times[n] = time.perf_counter() - t0
        tables[n] = [{k: v for k, v in row.items() if k != "seconds"} for row in study.table()]
    print(f"calibration study ({len(tables[0])} cases, {machines} machines): one process {times[0]:.1f} s, "
          f"{processes} processes {times[processes]:.1f} s, ratio {times[0] / times[processes]:.2f}x; "
          f"tables identical: {tables[0] == tables[processes]}")


if __name__ == "__main__":
    run(*(int(a) for a in sys.argv[1:]))
