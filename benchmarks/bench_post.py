"""Benchmark: ``hkmu post`` of a large CL program.

100,000 CL points (target: posted in <= 20 s on 2 cores): a five-axis raster over a plane tilted
15 deg, points 0.4 mm apart with the lead angle swinging +-10 deg along each pass, read from
APT text, corrected on a drawn machine (seed 3) with the exact model, the path controlled to
2 um / 0.01 deg, G-code written (to memory).  The baseline, in the same process: the same
stages one CL block at a time (two-point programs), extrapolated from 100 blocks.

Run: ``python benchmarks/bench_post.py [n_points]``.
"""

from __future__ import annotations

import math
import sys
import time

from _common import Row, best_time, table

TARGET_S = 20.0
LOOPED = 100


def program_text(n: int) -> str:
    """APT text of ``n`` GOTO points of the tilted-plane raster (mm)."""
    per_pass = 201
    t = math.tan(math.radians(15.0))
    lines = ["UNITS/MM", "MULTAX", "FEDRAT/3000,MMPM"]
    for k in range(n):
        p, j = divmod(k, per_pass)
        x = -40.0 + 0.4 * (j if p % 2 == 0 else per_pass - 1 - j)
        y = -40.0 + 0.5 * (p % 161)
        lead = math.radians(10.0) * math.sin(math.pi * x / 40.0)
        n_ = (math.sin(lead), -math.sin(math.radians(15)) * math.cos(lead), math.cos(math.radians(15)) * math.cos(lead))
        if j == 0:
            lines.append("RAPID")
        lines.append(f"GOTO/{x:.4f},{y:.4f},{y * t:.4f},{n_[0]:.7f},{n_[1]:.7f},{n_[2]:.7f}")
    return "\n".join(lines + ["FINI"]) + "\n"


def run(n: int = 100_000) -> list[Row]:
    from hkmu.calibration.built import draw
    from hkmu.geometry.machine_file import load_machine
    from hkmu.post.apt import parse_cl
    from hkmu.post.program import PostSettings, post
    from hkmu.post.writers import gcode_text

    built = draw(load_machine(None), seed=3)
    text = program_text(n)
    settings = PostSettings(offset=0.0)

    def whole(text=text):
        posted = post(built, parse_cl(text, "bench.cl", origin=(0, 0, 0.2)), settings)
        gcode_text(posted)
        return posted

    posted = whole(program_text(2000))  # warm up the caches
    t = best_time(whole, repeat=1)
    posted = whole()
    lines = program_text(LOOPED + 1).splitlines()
    head, gotos = lines[:3], [ln for ln in lines if ln.startswith("GOTO")]
    t0 = time.perf_counter()
    for a, b in zip(gotos[:-1], gotos[1:], strict=True):
        gcode_text(post(built, parse_cl("\n".join(head + ["RAPID", a, b, "FINI"]), "one.cl", origin=(0, 0, 0.2)),
                        settings))
    looped = (time.perf_counter() - t0) / LOOPED * n
    s = posted.summary()
    return [Row(f"post {n:,} CL points (read, correct, path control, G-code)", t, looped, "s", TARGET_S,
                note=f"{s['points_inserted']:,} points inserted, deviation {s['deviation_before']['max_um']:.3g} -> "
                     f"{s['deviation_after']['max_um']:.3g} um; baseline: one CL block per call, extrapolated from "
                     f"{LOOPED}")]


def rows(opts) -> list[Row]:
    """The rows of ``run_all.py``."""
    return run()


if __name__ == "__main__":
    print(table(run(int(sys.argv[1]) if len(sys.argv) > 1 else 100_000)))
