"""Benchmark: built machines -- exact forward kinematics and corrected commands.

* ``fk``: 10,000 commands of a drawn machine (random reachable poses, tilts up to 35 deg):
  nominal forward kinematics plus the exact model.  Baseline: the same function called row by
  row (a subsample, extrapolated).  Target < 1 s.
* ``nominal fk``: the nominal forward kinematics alone (analytic Newton, ``motion.nominal_fk``)
  against the Levenberg-Marquardt solver with finite differences that was there before
  (``kinematics.forward_kinematics_parallel``), both on all rows.
* ``correct``: 10,000 pose targets.  Baseline: the same targets through the iterated solver
  (exact forward kinematics at the nominal pose of the current commands, Newton steps on the
  commands: ``correct(..., method="iterate")``).  Target < 2 s.

Each figure is the best of ``repeats`` runs; the ratio is against a baseline run in the same
process (the machine is shared, absolute times are noisy).
Run: ``python benchmarks/bench_built.py [rows]``.
"""

import sys
import time

import numpy as np

from hkmu.calibration.built import draw
from hkmu.calibration.motion import correct, forward_kinematics, nominal_fk, targets_from_poses
from hkmu.geometry.kinematics import forward_kinematics_parallel, inverse_kinematics
from hkmu.geometry.machine_file import load_machine
from hkmu.model.validation import random_reachable_poses

TARGETS_S = {"fk": 1.0, "nominal fk": None, "correct": 2.0}


def _best(f, repeats: int) -> float:
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        f()
        best = min(best, time.perf_counter() - t0)
    return best


def run(rows: int = 10_000, repeats: int = 3, loop_rows: int = 100) -> list[dict]:
    """The benchmark's figures: ``figure, value_s, baseline_s, ratio, target_s, ok`` per row."""
    machine = load_machine()
    built = draw(machine, 1)
    poses = random_reachable_poses(machine, rows, seed=0)
    d = inverse_kinematics(machine, poses).d
    targets = targets_from_poses(machine, poses)
    forward_kinematics(built, d[:10])  # warm caches
    out = []

    t_fk = _best(lambda: forward_kinematics(built, d), repeats)
    t0 = time.perf_counter()
    for k in range(loop_rows):
        forward_kinematics(built, d[k:k + 1])
    t_loop = (time.perf_counter() - t0) / loop_rows * rows
    out.append({"figure": f"fk, {rows} commands", "value_s": t_fk, "baseline_s": t_loop,
                "baseline": "row-by-row loop (extrapolated)"})

    t_nom = _best(lambda: nominal_fk(machine, d), repeats)
    t0 = time.perf_counter()
    forward_kinematics_parallel(machine, d[:, :3])
    out.append({"figure": f"nominal fk, {rows} commands", "value_s": t_nom, "baseline_s": time.perf_counter() - t0,
                "baseline": "kinematics.forward_kinematics_parallel (LM, finite differences)"})

    t_corr = _best(lambda: correct(built, targets), repeats)
    t0 = time.perf_counter()
    correct(built, targets, method="iterate")
    out.append({"figure": f"correct, {rows} targets", "value_s": t_corr, "baseline_s": time.perf_counter() - t0,
                "baseline": "iterated exact fk + Newton on the commands"})
    for row, target in zip(out, TARGETS_S.values(), strict=True):
        row["ratio"] = row["baseline_s"] / row["value_s"]
        row["target_s"] = target
        row["ok"] = None if target is None else bool(row["value_s"] < target)
    return out


def main(rows: int = 10_000) -> None:
    for r in run(rows):
        target = "" if r["target_s"] is None else f"   target < {r['target_s']:g} s: {'ok' if r['ok'] else 'MISSED'}"
        print(f"{r['figure']:28s} {r['value_s']:7.3f} s   baseline {r['baseline_s']:8.3f} s ({r['baseline']})   "
              f"ratio {r['ratio']:6.1f}x{target}")


if __name__ == "__main__":
    main(*(int(a) for a in sys.argv[1:]))
