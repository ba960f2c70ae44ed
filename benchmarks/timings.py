"""The README's one table of timings: wall time of the commands a user runs, measured here.

Each command runs as a fresh process (the installed ``hkmu`` of this working tree) in a temporary
folder, best of ``--rounds`` (default 1; the start-up rows 5); the table says the machine and the
date.  Run: ``python benchmarks/timings.py [--rounds N] [--no-tests]``.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
EXAMPLE = REPO / "examples" / "tilted_sweep.cl"
COMMANDS = [
    ("hkmu --help", ["--help"], 5),
    ("hkmu ik --pose 10,20,0,0,0.3", ["ik", "--pose", "10,20,0,0,0.3"], 5),
    ("hkmu reproduce --quick", ["reproduce", "--quick", "--out", "{tmp}/q"], 1),
    ("hkmu reproduce", ["reproduce", "--out", "{tmp}/full"], 1),
    ("hkmu reproduce tricept_xy --quick", ["reproduce", "tricept_xy", "--quick", "--out", "{tmp}/t"], 1),
    ("hkmu compare (the four shipped heads)", ["compare", "hkmu_2pru_prs_xy", "tricept_xy", "exechon_xy", "prs3_xy",
                                              "--out", "{tmp}/c"], 1),
    ("hkmu calibrate study --quick", ["calibrate", "study", "--quick", "--out", "{tmp}/cs", "--quiet"], 1),
    ("hkmu tolerances --spec-um 40 --spec-deg 0.01", ["tolerances", "--spec-um", "40", "--spec-deg", "0.01",
                                                     "--out", "{tmp}/a.toml", "--quiet"], 1),
    ("hkmu post (the shipped example, 2770 CL points)", ["post", "{tmp}/b.toml", str(EXAMPLE), "--origin", "0,0,0.2",
                                                         "--out", "{tmp}/s.nc", "--quiet"], 1),
    ("hkmu design (1024 candidates, 2 worker processes)",
     ["design", "--vary", "base_radius_m=0.16:0.24", "--vary", "platform_radius_m=0.10:0.18", "--vary",
      "limbs.*.link_length_m=0.28:0.36", "--sample", "sobol", "--n", "1024", "--spec-um", "40", "--spec-deg", "0.01",
      "--processes", "2", "--out", "{tmp}/d", "--quiet"], 1),
]


def _wall(argv: list[str], tmp: str, rounds: int) -> float:
    best = float("inf")
    for k in range(rounds):
        args = [a.replace("{tmp}", f"{tmp}/{k}") for a in argv]
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "hkmu.cli", *args], cwd=tmp, stdout=subprocess.DEVNULL,
                       stderr=subprocess.DEVNULL, check=True, env={**os.environ, "PYTHONPATH": str(REPO / "src")})
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--no-tests", action="store_true")
    opts = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(max(5, opts.rounds)):
            os.makedirs(f"{tmp}/{k}", exist_ok=True)
            subprocess.run([sys.executable, "-m", "hkmu.cli", "draw", "--seed", "3", "--out", f"{tmp}/{k}/b.toml"],
                           check=True, stdout=subprocess.DEVNULL, env={**os.environ, "PYTHONPATH": str(REPO / "src")})
        for name, argv, rounds in COMMANDS:
            rows.append((name, _wall(argv, tmp, max(rounds, opts.rounds))))
    if not opts.no_tests:
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "pytest", "-p", "no:cacheprovider"], cwd=REPO, check=False,
                       stdout=subprocess.DEVNULL)
        rows.append(("the test suite (python -m pytest)", time.perf_counter() - t0))
    when = datetime.date.today().isoformat()
    print(f"Measured {when} on {os.cpu_count()} cores ({platform.machine()}, Python {platform.python_version()}):\n")
    print("| what | wall time |\n| --- | --- |")
    for name, t in rows:
        print(f"| `{name}` | {t:.2f} s |" if t < 10 else f"| `{name}` | {t:.0f} s |")


if __name__ == "__main__":
    main()
