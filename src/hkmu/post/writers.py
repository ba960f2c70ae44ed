"""What ``hkmu post`` writes: a joint-space G-code program, pre-compensated CL data, or a CSV.

* :func:`gcode_text`: ``G21 G90 G93``, then one ``G0`` / ``G1`` block per output point with the
  five actuator words in mm (names and decimals from the machine's ``[post]`` table) and, on
  feed blocks, the inverse-time feed ``F = 1 / t`` (1/min, :mod:`hkmu.post.program`); spindle,
  coolant, tool and stop records as ``S M3/M4/M5``, ``M7/M8/M9``, ``T M6``, ``M0/M1``; every
  other record as a comment; a header comment block and ``M30``.
* :func:`cl_text`: APT CL data for a controller running its own nominal kinematics: each point
  is the nominal machine's tool point and axis at the corrected commands, in the part frame
  (the program's origin subtracted), mm, the axis in the CAM sense.
* :func:`csv_rows`: one row per output point (:data:`CSV_COLUMNS`).
"""

from __future__ import annotations

import math

import numpy as np

CSV_COLUMNS = ("line", "move", "d1_m", "d2_m", "d3_m", "d4_m", "d5_m", "x_m", "y_m", "z_m", "i", "j", "k",
               "feed_m_per_min", "correction_um", "deviation_before_um", "deviation_after_um", "point",
               "axis_deviation_before_deg", "axis_deviation_after_deg", "time_min", "feed_reduced")
"""Columns of ``--format csv``: ``x_m..k`` the target (worktable frame, CL sense); ``feed_m_per_min``
the feed along the intended path; ``correction_um`` the largest change of an actuator from the
nominal inverse kinematics; ``deviation_before_um`` of the CL block before subdivision,
``deviation_after_um`` of the written block; ``point``: ``cl``, ``arc`` (from a CIRCLE) or ``inserted``."""

_SPINDLE_WORDS = {"CLW": "M3", "CCLW": "M4", "OFF": "M5", "ON": "M3"}
_COOLANT_WORDS = {"ON": "M8", "FLOOD": "M8", "MIST": "M7", "OFF": "M9", "THRU": "M8", "AIR": "M7"}


def _comment(text: str) -> str:
    return "(" + " ".join(text.replace("(", "[").replace(")", "]").split()) + ")"


def _event_words(ev) -> list[str]:
    """G-code lines of a program event (a :class:`hkmu.post.apt.Event`)."""
    kind, values = ev.kind, tuple(ev.values)
    if kind == "spindle":
        rpm, direction = (values + (None, None))[:2]
        words = [f"S{float(rpm):g}"] if rpm is not None else []
        return [" ".join(words + [_SPINDLE_WORDS.get(str(direction).upper(), "M3")])]
    if kind == "coolant":
        mode = str(values[0]).upper() if values else "ON"
        return [_COOLANT_WORDS.get(mode, "M8")]
    if kind == "tool" and values:
        return [_comment(ev.text), f"T{int(values[0])} M6"]
    if kind == "comment":
        return [_comment(ev.text.lstrip("$ ").strip() or "-")]
    if kind == "stop":
        return ["M1" if ev.text.strip().upper().startswith("OPSTOP") else "M0"]
    return [_comment(ev.text)]


def _between(posted) -> list[list[str]]:
    """For each output row, the lines that go before it (events and carried records); one more list after the last."""
    rows = posted.rows
    ev_index, line = rows["event_index"], rows["line"]
    out: list[list[str]] = [[] for _ in range(len(ev_index) + 1)]
    items = [(int(np.searchsorted(ev_index, e.index, "left")), e.line, "event", e) for e in posted.program.events]
    items += [(int(np.searchsorted(line, ln, "right")), ln, "carried", text) for ln, text in posted.program.carried]
    for pos, _, what, item in sorted(items, key=lambda t: (t[0], t[1])):
        out[pos].extend(_event_words(item) if what == "event" else [_comment(item)])
    return out


def _mm(values: np.ndarray, decimals: int) -> list[str]:
    return [f"{v * 1e3:.{decimals}f}" for v in values]


def _inverse_time(f: float) -> str:
    """An inverse-time feed with six significant digits, no exponent."""
    return np.format_float_positional(f, precision=6, unique=False, fractional=False, trim="-")


def header_lines(posted, what: str) -> list[str]:
    """The facts of a posted program, one per line (machine, calibration, tolerances, counts)."""
    s = posted.summary()
    m = posted.built.machine
    lines = [f"hkmu post: {what} for {m.name}", f"machine file: {m.source}",
             f"calibration: {s['calibration'] or 'actual errors of the machine file'}"
             + ("" if s["corrected"] else " - commands are the nominal inverse kinematics"),
             f"program: {s['program']} ({s['points_read']} CL points, units {s['units']})",
             f"tool point at {s['offset_m']:g} m from O' along the spindle",
             f"path tolerance {s['path_tol_um']:g} um, axis {s['axis_tol_deg']:g} deg "
             f"({s['controller']} interpolation of the controller)",
             f"{s['blocks_written']} blocks, {s['points_inserted']} points inserted, "
             f"{s['feed_reductions']} feeds lowered to the actuator speed limits"]
    if s["stopped_at_line"] is not None:
        lines.append(f"stopped before CL line {s['stopped_at_line']}: {posted.stopped['reason']}")
    return lines


def gcode_text(posted) -> str:
    """The joint-space G-code program (see the module docstring)."""
    table = posted.built.machine.post
    names, dec = table.names, table.decimals
    rows, wp = posted.rows, posted.waypoints
    d = wp.d[rows["waypoint"]]
    extra = _between(posted)
    out = ["%"] + [_comment(t) for t in header_lines(posted, "joint-space program")]
    out.append(_comment("words " + " ".join(f"{n}=d{k + 1}" for k, n in enumerate(names))
                        + " in mm; F in inverse time (1/min: one over the block's minutes)"))
    out += ["G21", "G90", "G93"]
    cols = [_mm(d[:, k], dec) for k in range(5)]
    for r in range(len(d)):
        out.extend(extra[r])
        words = " ".join(f"{names[k]}{cols[k][r]}" for k in range(5))
        if rows["rapid"][r]:
            out.append(f"G0 {words}")
        else:
            out.append(f"G1 {words} F{_inverse_time(rows['inverse_time'][r])}")
    out.extend(extra[-1])
    out += ["M30", "%"]
    return "\n".join(out) + "\n"


def _num(v: float, decimals: int) -> str:
    t = f"{v:.{decimals}f}"
    return "0." + "0" * decimals if t.lstrip("-") == "0." + "0" * decimals else t


def cl_text(posted, origin) -> str:
    """Pre-compensated APT CL data (mm, part frame, CAM axis sense; see the module docstring)."""
    rows, wp = posted.rows, posted.waypoints
    w = rows["waypoint"]
    point = (wp.cl_point[w] - np.asarray(origin, float)) * 1e3
    axis = -wp.cl_axis[w]
    extra = _between(posted)
    out = [f"$$ {t}" for t in header_lines(posted, "pre-compensated CL data (for a nominal controller)")]
    if posted.program.partno:
        out.append(f"PARTNO {posted.program.partno}")
    out += ["UNITS/MM", "MULTAX"]
    feed = None
    for r in range(len(w)):
        out.extend(f"$$ {line[1:-1]}" if line.startswith("(") else f"$$ {line}" for line in extra[r])
        if rows["rapid"][r]:
            out.append("RAPID")
        else:
            f = _num(rows["feed_m_per_min"][r] * 1e3, 4)
            if f != feed:
                out.append(f"FEDRAT/{f},MMPM")
                feed = f
        out.append("GOTO/" + ",".join([_num(v, 6) for v in point[r]] + [_num(v, 9) for v in axis[r]]))
    out.extend(f"$$ {line[1:-1]}" if line.startswith("(") else f"$$ {line}" for line in extra[-1])
    out.append("FINI")
    return "\n".join(out) + "\n"


def csv_rows(posted) -> tuple[tuple[str, ...], list[list[object]]]:
    """Header and rows of ``--format csv`` (:data:`CSV_COLUMNS`); SI units but for um and deg columns."""
    rows, wp = posted.rows, posted.waypoints
    w = rows["waypoint"]
    kind = np.where(rows["inserted"], "inserted", np.where(rows["arc"], "arc", "cl"))
    cl_axis = -wp.axis[w]
    table = []
    for r in range(len(w)):
        table.append([int(rows["line"][r]), "rapid" if rows["rapid"][r] else "feed", *wp.d[w[r]], *wp.point[w[r]],
                      *cl_axis[r], rows["feed_m_per_min"][r], rows["correction_m"][r] * 1e6,
                      rows["deviation_before_m"][r] * 1e6, rows["deviation_after_m"][r] * 1e6, str(kind[r]),
                      math.degrees(rows["axis_deviation_before_rad"][r]),
                      math.degrees(rows["axis_deviation_after_rad"][r]), rows["time_min"][r],
                      int(rows["feed_reduced"][r])])
    return CSV_COLUMNS, table
