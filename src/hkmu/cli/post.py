"""``hkmu post``: a CAM cutter-location program posted for a built or calibrated machine."""

from __future__ import annotations

import math
from pathlib import Path

from hkmu.cli.common import (
    _check_out,
    _console,
    _m,
    _print_json,
    _progress,
    check_cl_sense,
    parse_numbers,
    say_if_nominal,
)
from hkmu.core.exceptions import UsageError
from hkmu.core.limits import MAX_COORDINATE_M

FORMATS = ("gcode", "cl", "csv")
TOLERANCE_BOUNDS = {"--path-tol-um": (0.01, 1000.0), "--axis-tol-deg": (1e-5, 5.0)}


def _tolerance(args):
    from hkmu.post.path import Tolerance

    for opt, value in (("--path-tol-um", args.path_tol_um), ("--axis-tol-deg", args.axis_tol_deg)):
        lo, hi = TOLERANCE_BOUNDS[opt]
        if not lo <= value <= hi:
            raise UsageError(opt, f"must be in [{lo:g}, {hi:g}] {'um' if opt.endswith('um') else 'deg'}, "
                                  f"got {value:g}")
    return Tolerance(point_m=args.path_tol_um * 1e-6, axis_rad=math.radians(args.axis_tol_deg))


def _origin(args) -> tuple[float, float, float]:
    x, y, z = parse_numbers("--origin", args.origin, 3, "X,Y,Z (m): the part zero in the worktable frame")
    if max(abs(x), abs(y), abs(z)) > MAX_COORDINATE_M:
        raise UsageError("--origin", f"coordinates must be within {MAX_COORDINATE_M:g} m, got {args.origin}")
    return x, y, z


def _read_program(args, origin, tol):
    from hkmu.post.apt import read_cl
    from hkmu.post.program import program_from_targets

    if Path(args.program).suffix.lower() == ".csv":
        if args.feed is None:
            raise UsageError("--feed", "a CL CSV carries no feed rate; give the feed in m/min")
        if not (math.isfinite(args.feed) and 0 < args.feed <= 1000):
            raise UsageError("--feed", f"must be in (0, 1000] m/min, got {args.feed:g}")
        return program_from_targets(args.program, feed_m_per_min=args.feed, origin=origin)
    return read_cl(args.program, units=args.units, origin=origin, chord_tol_m=tol.point_m)


def _settings(args, built, tol):
    from hkmu.post.program import PostSettings

    offset = built.machine.tool_offset if args.offset is None else args.offset
    if not (math.isfinite(offset) and 0 <= offset <= MAX_COORDINATE_M):
        raise UsageError("--offset", f"must be in [0, {MAX_COORDINATE_M:g}] m, got {offset:g}")
    return PostSettings(tolerance=tol, offset=offset, controller="nominal" if args.format == "cl" else "joint",
                        allow_unreachable=args.allow_unreachable,
                        max_speed_m_per_min=built.machine.post.max_speed_m_per_min)


def _write(args, out, posted, origin) -> None:
    from hkmu.core.files import write_csv, write_text
    from hkmu.post.writers import cl_text, csv_rows, gcode_text, header_lines

    if args.format == "gcode":
        write_text(out, gcode_text(posted))
    elif args.format == "cl":
        write_text(out, cl_text(posted, origin))
    else:
        header, rows = csv_rows(posted)
        write_csv(out, header, rows, header_lines(posted, "posted points (commands d1..d5 of the joint-space program)"))


def cmd_post(args) -> int:
    from hkmu.calibration.built import load_built_machine
    from hkmu.post.program import post

    tol = _tolerance(args)
    origin = _origin(args)
    built = load_built_machine(args.machine)
    inputs = [args.program, built.machine.source]
    out = _check_out(args.out, inputs)
    figure = _check_out(args.figure, inputs) if args.figure else None
    if figure is not None and figure.resolve() == out.resolve():
        raise UsageError("--figure", "must differ from --out")
    program = _read_program(args, origin, tol)
    if len(program):
        lines = program.line
        check_cl_sense(program.source, built.machine, program.axis, lambda k: f"line {lines[k]}")
    settings = _settings(args, built, tol)
    with _progress(args, f"posting {len(program)} CL points (exact model)") as update:
        done = [0]

        def progress(k):
            done[0] += k
            update(done[0], 2 * len(program))

        posted = post(built, program, settings, progress)
    say_if_nominal(built, "posting its nominal inverse kinematics, no correction")
    _write(args, out, posted, origin)
    if figure is not None:
        from hkmu.io.post_plots import post_figure

        post_figure(posted, figure)
    s = posted.summary() | {"out": str(out), "format": args.format, "figure": str(figure) if figure else None,
                            "origin_m": list(origin)}
    if args.json:
        _print_json(s)
        return 0
    _print_summary(s)
    return 0


def _f(v, fmt: str) -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, fmt)


def _print_summary(s: dict) -> None:
    from rich.table import Table

    t = Table(title=f"Posted {_m(s['program'])} for {_m(s['machine'])}", title_justify="left")
    t.add_column("")
    t.add_column("value", justify="right")
    rows = [
        ("CL points read (from arcs)", f"{s['points_read']} ({s['arc_points']})"),
        ("blocks written (points inserted)", f"{s['blocks_written']} ({s['points_inserted']})"),
        ("largest correction of an actuator (um)", _f(s["largest_correction_um"], ".2f")),
        ("deviation before subdivision: point (um) / axis (deg)",
         f"{_f(s['deviation_before']['max_um'], '.3g')} / {_f(s['deviation_before']['max_axis_deg'], '.3g')}"),
        ("deviation after: point (um) / axis (deg)",
         f"{_f(s['deviation_after']['max_um'], '.3g')} / {_f(s['deviation_after']['max_axis_deg'], '.3g')}"),
        ("tolerances: point (um) / axis (deg)", f"{s['path_tol_um']:g} / {s['axis_tol_deg']:g}"),
        ("feed path length (m)", f"{s['path_length_m']:.4f}"),
        ("time at the programmed feeds (min, rapid moves not counted)", f"{s['time_min']:.3f}"),
        ("feeds lowered to the actuator speed limits", str(s["feed_reductions"])),
    ]
    for label, value in rows:
        t.add_row(label, value)
    c = _console()
    c.print(t)
    if s["unknown_records"]:
        c.print(f"records carried through as comments: {_m(', '.join(s['unknown_records']))}")
    if s["skipped_lines"]:
        lines = s["skipped_lines"]
        c.print(f"{len(lines)} lines of listing text skipped (lines {_m(_lines_text(lines))})")
    for note in s["notes"]:
        c.print(_m(note))
    if s["unreachable"]:
        u = s["unreachable"]
        c.print(f"[bold]stopped before CL line {u[0]['line']}[/bold]: {_m(u[0]['reason'])}; "
                f"{len(u)} unreachable points or moves in the rest (lines {_m(_lines_text([x['line'] for x in u]))})")
    c.print(f"written to {_m(s['out'])} ({s['format']})" + (f"; figure {_m(s['figure'])}" if s["figure"] else ""))


def _lines_text(lines, limit: int = 8) -> str:
    shown = ", ".join(str(v) for v in lines[:limit])
    return shown + (f", ... ({len(lines)} in all)" if len(lines) > limit else "")


def register(add) -> None:
    """Add ``post`` to the parser (see ``hkmu.cli.app.build_parser``)."""
    p = add("post", cmd_post, "post a CAM cutter-location program (APT CL data) for a built or calibrated machine: "
                              "corrected points, path control between them, a program for the controller")
    p.add_argument("program", metavar="PROGRAM", help="APT CL data (.cl, .apt, .cls, ...) or a CL CSV "
                                                      "(x_m,y_m,z_m,i,j,k, as hkmu correct reads)")
    p.add_argument("--out", required=True, help="output file (never an input file)")
    p.add_argument("--format", choices=FORMATS, default="gcode",
                   help="gcode: joint-space program (G93 inverse-time feeds); cl: pre-compensated CL data for a "
                        "controller running the nominal kinematics; csv: one row per output point")
    p.add_argument("--path-tol-um", type=float, default=2.0,
                   help="largest tool-point deviation from the intended path between points, um (default 2)")
    p.add_argument("--axis-tol-deg", type=float, default=0.01,
                   help="largest tool-axis deviation from the intended axis, deg (default 0.01)")
    p.add_argument("--offset", type=float, default=None,
                   help="CL points are the tool point at this distance from O' along the spindle, m "
                        "(default: the machine's tool offset)")
    p.add_argument("--units", choices=("mm", "inch"), default=None,
                   help="units of a program without a UNITS record")
    p.add_argument("--origin", default="0,0,0", help="X,Y,Z of the part zero in the worktable frame, m "
                                                      "(the program's work offset; default 0,0,0)")
    p.add_argument("--feed", type=float, default=None, help="feed of a CL CSV's moves, m/min")
    p.add_argument("--allow-unreachable", action="store_true",
                   help="write the program up to the first unreachable point or move and list the rest")
    p.add_argument("--figure", default=None, help="also draw the tool path (PNG)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


__all__ = ["cmd_post", "register", "FORMATS"]
