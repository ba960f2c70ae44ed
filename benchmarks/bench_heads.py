"""Benchmark: the heads solved from their joint chains.

* Inverse kinematics (target: >= 50,000 poses/s on 2 cores), against the same solver called one pose
  at a time (the plain baseline, in the same process, extrapolated from 200 poses).
* The calibration study (``--quick`` sizes, in one process) and the tolerance allocation (40 um /
  0.01 deg, the default Monte Carlo check) of each head against the paper machine's, in the same
  process (target: within 2x).

Poses: psi, theta uniform in +-25 deg, z0 in 0.25..0.40 m, x0 = y0 = 0 (the shipped heads' study
box).  Run: ``python benchmarks/bench_heads.py [n_poses]``.
"""

from __future__ import annotations

import sys
import time

import numpy as np

from _common import Row, best_time, table

TARGET = 50_000
HEADS = ("tricept_xy", "exechon_xy", "prs3_xy")
LOOPED = 200
"""Poses solved one at a time for the baseline."""


def box(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.column_stack([np.radians(rng.uniform(-25, 25, (n, 2))), np.zeros((n, 2)), rng.uniform(0.25, 0.40, n)])


def run(n: int = 50_000) -> list[Row]:
    from hkmu.geometry.kinematics import inverse_kinematics
    from hkmu.geometry.machine_file import load_machine

    out = []
    for name in HEADS:
        m = load_machine(name)
        poses = box(n)
        inverse_kinematics(m, poses[:100])  # warm up the caches
        t = best_time(lambda m=m, poses=poses: inverse_kinematics(m, poses), repeat=3)
        t0 = time.perf_counter()
        for p in poses[:LOOPED]:
            inverse_kinematics(m, p)
        looped = (time.perf_counter() - t0) / LOOPED * n
        reach = float(inverse_kinematics(m, poses).reachable.mean())
        out.append(Row(f"IK with reachability, {name} ({n:,} poses)", n / t, n / looped, "poses/s", TARGET,
                       higher_is_better=True, note=f"{100 * reach:.1f} % reachable; baseline: one pose per call"))
    return out


def studies() -> list[Row]:
    """The calibration study and the tolerance allocation of each head against the paper machine's."""
    import math

    from hkmu import ErrorModel, load_machine
    from hkmu.calibration.study import StudySettings, calibration_study
    from hkmu.design.tolerancing import default_costs, design_tolerances, tool_error_map

    spec = {"sigma_T": 40e-6, "sigma_R": math.radians(0.01)}

    def calibration(name):
        return best_time(lambda: calibration_study(load_machine(name), StudySettings.quick(), processes=0), repeat=1)

    def allocation(name):
        model = ErrorModel(load_machine(name))
        tmap = tool_error_map(model, "none", n=21)
        return best_time(lambda: design_tolerances(model, tmap, default_costs(model.errors), spec, "mean"), repeat=1)

    out = []
    for figure, work in (("calibration study --quick", calibration), ("tolerance allocation", allocation)):
        base = work("hkmu_2pru_prs_xy")
        for name in HEADS:
            t = work(name)
            out.append(Row(f"{figure}, {name}", t, base, "s", 2 * base,
                           note="baseline: the paper machine's, in the same process; target: within 2x of it"))
    return out


def rows(opts) -> list[Row]:
    """The rows of ``run_all.py``."""
    return run() + studies()


if __name__ == "__main__":
    print(table(run(int(sys.argv[1]) if len(sys.argv) > 1 else 50_000) + studies()))
