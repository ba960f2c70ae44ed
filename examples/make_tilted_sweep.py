"""Write ``tilted_sweep.cl``: a CAM-style five-axis program (APT CL data, mm) for ``hkmu post``.

Two operations on a part whose zero is the worktable point given to ``hkmu post --origin``:

1. a finishing raster over a plane tilted 15 deg about x (161 passes 80 mm long, 0.5 mm
   apart, a point every 10 mm as CAM writes a plane), the tool axis along the plane's normal
   with a lead angle that swings +-10 deg along each pass (a five-axis move on every block);
2. a circle of radius 30 mm at z = 12 mm: a point every 0.5 deg with the tool tilted away from
   the centre by 10..25 deg, changing around the circle, then the same circle once more as
   four ``CIRCLE`` records (the post linearises them) with the tilt changing per quarter.

Run ``python examples/make_tilted_sweep.py`` to regenerate the file (it is shipped).
"""

from __future__ import annotations

import math
from pathlib import Path

TILT_DEG = 15.0
LEAD_DEG = 10.0
RADIUS_MM = 30.0
CIRCLE_Z_MM = 12.0


def _goto(x: float, y: float, z: float, axis: tuple[float, float, float]) -> str:
    i, j, k = axis
    return f"GOTO/{x:.4f},{y:.4f},{z:.4f},{i:.7f},{j:.7f},{k:.7f}"


def _plane_axis(x: float) -> tuple[float, float, float]:
    """The plane's normal turned about the plane's y direction by the lead angle at x."""
    t, lead = math.radians(TILT_DEG), math.radians(LEAD_DEG) * math.sin(math.pi * x / 40.0)
    n = (0.0, -math.sin(t), math.cos(t))
    u = (1.0, 0.0, 0.0)  # in the plane, along the passes
    c, s = math.cos(lead), math.sin(lead)
    return (c * n[0] + s * u[0], c * n[1] + s * u[1], c * n[2] + s * u[2])


def _circle_axis(phi: float, tilt_deg: float) -> tuple[float, float, float]:
    t = math.radians(tilt_deg)
    return (math.sin(t) * math.cos(phi), math.sin(t) * math.sin(phi), math.cos(t))


def _tilt(phi: float) -> float:
    return 17.5 + 7.5 * math.sin(2.0 * phi)


def program() -> list[str]:
    out = ["$$ -------------------------------------------------------------",
           "$$  CAM listing: tilted plane raster + circle with changing tilt",
           "$$ -------------------------------------------------------------",
           "PARTNO TILTED_SWEEP", "UNITS/MM", "MULTAX", "MSYS/0.0,0.0,0.0,1.0,0.0,0.0,0.0,1.0,0.0",
           "CUTTER/10.000000,5.000000", "LOADTL/1", "SPINDL/RPM,12000,CLW", "COOLNT/ON",
           "TOOL PATH/RASTER_TILTED_PLANE,TOOL,BALL_D10"]
    t = math.tan(math.radians(TILT_DEG))
    for p in range(161):
        y = -40.0 + 0.5 * p
        xs = range(-40, 41, 10) if p % 2 == 0 else range(40, -41, -10)
        first = True
        for x in xs:
            z = y * t
            if first:
                out += ["RAPID", _goto(x, y, z + 5.0, _plane_axis(x)), "FEDRAT/800.0000,MMPM",
                        _goto(x, y, z, _plane_axis(x)), "FEDRAT/2000.0000,MMPM"]
                first = False
            else:
                out.append(_goto(x, y, z, _plane_axis(x)))
        out += ["RAPID", _goto(x, y, z + 5.0, _plane_axis(x))]
    out += ["END-OF-PATH", "TOOL PATH/CIRCLE_CHANGING_TILT,TOOL,BALL_D10", "FEDRAT/1500.0000,MMPM"]
    z = CIRCLE_Z_MM
    out += ["RAPID", _goto(RADIUS_MM, 0.0, z + 5.0, _circle_axis(0.0, _tilt(0.0))),
            _goto(RADIUS_MM, 0.0, z, _circle_axis(0.0, _tilt(0.0)))]
    for k in range(1, 721):
        phi = math.radians(0.5 * k)
        out.append(_goto(RADIUS_MM * math.cos(phi), RADIUS_MM * math.sin(phi), z, _circle_axis(phi, _tilt(phi))))
    out.append("$$ the same circle as four arcs, the tilt set at each quarter")
    for q in range(1, 5):
        phi = math.pi / 2 * q
        out.append(f"CIRCLE/0.0000,0.0000,{z:.4f},0.0000000,0.0000000,1.0000000,{RADIUS_MM:.4f},0.0020,0.5000,"
                   f"10.0000,0.0000")
        out.append(_goto(RADIUS_MM * math.cos(phi), RADIUS_MM * math.sin(phi), z,
                         _circle_axis(phi, 10.0 + 15.0 * (q % 2))))
    out += ["RAPID", _goto(RADIUS_MM, 0.0, z + 20.0, (0.0, 0.0, 1.0)), "COOLNT/OFF", "SPINDL/OFF", "END-OF-PATH",
            "FINI"]
    return out


if __name__ == "__main__":
    path = Path(__file__).with_name("tilted_sweep.cl")
    path.write_text("\n".join(program()) + "\n")
    print(f"{path}: {sum(line.startswith('GOTO') for line in program())} GOTO records")
