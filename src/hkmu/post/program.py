"""Posting a CL program for a built machine: corrected points, controlled path, feeds.

:func:`post` runs the stages in order:

1. **correct** every CL point with the built machine's exact model
   (:func:`hkmu.post.path.corrected_waypoints`; a machine without actual errors gets its
   nominal inverse kinematics);
2. **control the path** of every feed move (:func:`hkmu.post.path.control_path`): points are
   inserted on the intended motion until the machine's motion stays within the tolerances;
   rapid moves are not cut but checked for reachability at :data:`RAPID_SAMPLES`;
3. **stop** at the first point or move that cannot be reached (strokes, joint limits, a
   singularity: condition number above :data:`hkmu.head.chains.SINGULAR_CONDITION`) -- an
   error naming its CL line, or with ``allow_unreachable`` the program up to it;
4. **feeds**: each feed block takes the time the intended path needs at the programmed feed,
   ``t = |q_b - q_a| / F`` (a block without tool-point motion: its largest actuator travel over
   ``F``), lengthened where an actuator would exceed its speed limit; the block's inverse-time
   feed is ``1 / t`` (1/min).

Lengths in m, feeds in m/min, times in min; points in the worktable frame.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hkmu.core.exceptions import DataFileError
from hkmu.post.path import (
    ControlledPath,
    Tolerance,
    Waypoints,
    block_deviation,
    control_path,
    corrected_waypoints,
    joint_motion,
    motion_model,
)

RAPID_SAMPLES = np.linspace(0.0, 1.0, 9)[1:-1]
"""Where on a rapid move (its joint-space parameter) reachability is checked."""
CHUNK = 8192
"""Program points corrected, and feed moves controlled, per batch (memory and progress)."""
MIN_LENGTH_M = 1e-9
"""A block whose intended tool point moves less than this is timed by its actuator travel."""


@dataclass(frozen=True)
class PostSettings:
    """How to post: tolerances, tool offset (m), controller model, speed limits (m/min, per actuator)."""

    tolerance: Tolerance = field(default_factory=Tolerance)
    offset: float = 0.0
    controller: str = "joint"
    allow_unreachable: bool = False
    max_speed_m_per_min: tuple[float, ...] | None = None


@dataclass(frozen=True, eq=False)
class PostedProgram:
    """A posted program: one row per output point, in program order.

    Attributes
    ----------
    waypoints : Waypoints  every corrected point (program points first, then inserted ones).
    rows : dict of (R,) arrays
        ``waypoint`` (index into ``waypoints``), ``line`` (CL line), ``rapid``, ``inserted``,
        ``arc`` (from a linearised CIRCLE), ``event_index`` (the program point it is, or that
        follows it: events before that point go before the row), ``feed_m_per_min`` (the feed
        along the intended path, NaN for rapid moves), ``programmed_feed_m_per_min``,
        ``time_min``, ``inverse_time`` (1/min), ``feed_reduced``, ``deviation_before_m`` /
        ``axis_deviation_before_rad`` (of the program block before subdivision),
        ``deviation_after_m`` / ``axis_deviation_after_rad`` (of the written block),
        ``correction_m`` (largest change of an actuator from the nominal inverse kinematics).
    stopped : dict or None  ``{"line", "reason", "point"}`` of the first unreachable point or move.
    unreachable : list of dict  every unreachable program point or move found (line, reason).
    unresolved : int  feed moves still over a tolerance after the subdivision rounds.
    rounds : int  subdivision rounds.
    """

    program: Any
    built: Any
    settings: PostSettings
    waypoints: Waypoints
    rows: dict
    stopped: dict | None
    unreachable: list
    unresolved: int
    rounds: int

    def summary(self) -> dict:
        """The numbers of the summary table and ``--json`` (see :func:`summary`)."""
        return summary(self)


def _correct_all(built, program, offset: float, progress) -> tuple[Waypoints, Any]:
    parts = []
    for lo in range(0, len(program), CHUNK):
        sl = slice(lo, min(lo + CHUNK, len(program)))
        parts.append(corrected_waypoints(built, program.point[sl], -program.axis[sl], offset))
        if progress is not None:
            progress(sl.stop - sl.start)
    wp = parts[0][0]
    for p, _ in parts[1:]:
        wp.extend(p)
    reasons = np.concatenate([c.reasons for _, c in parts])
    reason = [r for _, c in parts for r in c.reason]
    return wp, (reasons, reason)


def _control_all(built, wp: Waypoints, ends: np.ndarray, settings: PostSettings, progress) -> ControlledPath:
    """:func:`control_path` of the feed moves ending at program points ``ends``, batch by batch."""
    motion = motion_model(settings.controller, built, settings.offset)
    parts = []
    for lo in range(0, len(ends), CHUNK):
        e = ends[lo:lo + CHUNK]
        parts.append((lo, control_path(built, wp, e - 1, e, motion, settings.tolerance, settings.offset)))
        if progress is not None:
            progress(len(e))
    if not parts:
        z = np.zeros(0)
        return ControlledPath(block=z.astype(int), ia=z.astype(int), ib=z.astype(int), point_m=z, axis_rad=z,
                              before_point_m=z, before_axis_rad=z, reasons=z.astype(int), reason=[], at=z,
                              unresolved=z.astype(bool), rounds=0)
    cat = np.concatenate
    return ControlledPath(
        block=cat([p.block + lo for lo, p in parts]), ia=cat([p.ia for _, p in parts]),
        ib=cat([p.ib for _, p in parts]), point_m=cat([p.point_m for _, p in parts]),
        axis_rad=cat([p.axis_rad for _, p in parts]), before_point_m=cat([p.before_point_m for _, p in parts]),
        before_axis_rad=cat([p.before_axis_rad for _, p in parts]), reasons=cat([p.reasons for _, p in parts]),
        reason=[r for _, p in parts for r in p.reason], at=cat([p.at for _, p in parts]),
        unresolved=cat([p.unresolved for _, p in parts]), rounds=max(p.rounds for _, p in parts))


def _check_rapids(built, wp: Waypoints, ends: np.ndarray, offset: float) -> tuple[np.ndarray, list]:
    """Flags (and their text) of rapid moves ending at program points ``ends`` along the joint-space move."""
    if ends.size == 0:
        return np.zeros(0, int), []
    s = np.broadcast_to(RAPID_SAMPLES, (len(ends), len(RAPID_SAMPLES)))
    mo = joint_motion(built, offset)(wp, ends - 1, ends, s)
    first = np.argmax(mo.reasons != 0, axis=1)
    reasons = mo.reasons[np.arange(len(ends)), first]
    text = [mo.reason[r * len(RAPID_SAMPLES) + first[r]] if reasons[r] else "" for r in range(len(ends))]
    return reasons, text


def post(built, program, settings: PostSettings, progress: Callable[[int], None] | None = None) -> PostedProgram:
    """Post ``program`` (a :class:`hkmu.post.apt.ClProgram`) for ``built`` (see the module docstring).

    ``progress(k)`` is called with the number of points corrected, then of feed moves controlled
    (``2 N`` in all).

    Raises
    ------
    DataFileError
        ``<program>: line N: <why>`` for the first unreachable point or move (unless
        ``settings.allow_unreachable``), or a feed move before any feed rate.
    """
    N = len(program)
    wp, (p_reasons, p_reason) = _correct_all(built, program, settings.offset, progress)
    problems = [(int(i), "point", p_reason[i]) for i in np.flatnonzero(p_reasons)]
    limit = problems[0][0] if problems else N
    ends = np.arange(1, limit)
    feed_ends, rapid_ends = ends[~program.rapid[ends]], ends[program.rapid[ends]]
    no_feed = feed_ends[~np.isfinite(program.feed[feed_ends])]
    if no_feed.size:
        raise DataFileError(program.source, f"line {program.line[no_feed[0]]}",
                            "a feed move before any FEDRAT record (give the feed rate first)")
    cp = _control_all(built, wp, feed_ends, settings, progress)
    r_reasons, r_reason = _check_rapids(built, wp, rapid_ends, settings.offset)
    problems += [(int(feed_ends[j]), "move", cp.reason[j]) for j in np.flatnonzero(cp.reasons)]
    problems += [(int(rapid_ends[j]), "rapid move", r_reason[j]) for j in np.flatnonzero(r_reasons)]
    problems.sort()
    unreachable = [{"line": int(program.line[i]), "point": i, "what": what, "reason": why}
                   for i, what, why in problems]
    stopped = unreachable[0] if unreachable else None
    if stopped is not None and not settings.allow_unreachable:
        what = stopped["what"]
        raise DataFileError(program.source, f"line {stopped['line']}",
                            f"the {what} cannot be reached: {stopped['reason']}"
                            + ("" if what == "point" else f" (from line {program.line[stopped['point'] - 1]})")
                            + "; --allow-unreachable writes the program up to it")
    stop = stopped["point"] if stopped else N
    rows = _rows(program, wp, cp, feed_ends, stop)
    _time_blocks(rows, wp, settings)
    return PostedProgram(program=program, built=built, settings=settings, waypoints=wp, rows=rows, stopped=stopped,
                         unreachable=unreachable, unresolved=int(cp.unresolved.sum()), rounds=cp.rounds)


def _rows(program, wp: Waypoints, cp: ControlledPath, feed_ends: np.ndarray, stop: int) -> dict:
    """Output rows up to (not including) program point ``stop``: the program points and, before the
    end point of each feed move, its inserted points in order."""
    keep = np.flatnonzero(feed_ends[cp.block] < stop)  # pieces in program order
    piece_end = cp.ib[keep]
    ins = keep[piece_end >= len(program)]
    ins_block_end = feed_ends[cp.block[ins]]
    prog = np.arange(stop)
    order = np.lexsort((np.concatenate([np.zeros(stop), ins]), np.concatenate([2.0 * prog, 2.0 * ins_block_end - 1])))
    w = np.concatenate([prog, cp.ib[ins]])[order]
    ev = np.concatenate([prog, ins_block_end])[order]
    rapid = np.concatenate([program.rapid[:stop], np.zeros(ins.size, bool)])[order]
    rapid[0] = True  # the first point is approached as a positioning move
    piece_at = np.full(len(wp), -1)
    piece_at[piece_end] = keep
    piece = piece_at[w]
    written = (piece >= 0) & ~rapid
    before_p, before_a = np.full(len(program), np.nan), np.full(len(program), np.nan)
    before_p[feed_ends], before_a[feed_ends] = cp.before_point_m, cp.before_axis_rad
    return {
        "waypoint": w, "line": program.line[ev], "rapid": rapid, "inserted": w >= len(program),
        "arc": np.concatenate([program.arc[:stop], np.zeros(ins.size, bool)])[order], "event_index": ev,
        "programmed_feed_m_per_min": np.where(rapid, np.nan, program.feed[ev]),
        "deviation_before_m": np.where(rapid, np.nan, before_p[ev]),
        "axis_deviation_before_rad": np.where(rapid, np.nan, before_a[ev]),
        "deviation_after_m": np.where(written, cp.point_m[np.maximum(piece, 0)], np.nan),
        "axis_deviation_after_rad": np.where(written, cp.axis_rad[np.maximum(piece, 0)], np.nan),
        "correction_m": np.abs(wp.d[w] - wp.nominal_d[w]).max(axis=-1),
    }


def _time_blocks(rows: dict, wp: Waypoints, settings: PostSettings) -> None:
    """Add ``time_min``, ``inverse_time``, ``feed_m_per_min`` and ``feed_reduced`` to ``rows`` (in place)."""
    w = rows["waypoint"]
    prev = np.concatenate([w[:1], w[:-1]])
    length = np.linalg.norm(wp.point[w] - wp.point[prev], axis=-1)
    travel = np.abs(wp.d[w] - wp.d[prev])
    F = rows["programmed_feed_m_per_min"]
    with np.errstate(invalid="ignore", divide="ignore"):
        time = np.where(length >= MIN_LENGTH_M, length, travel.max(axis=-1)) / F
        reduced = np.zeros(len(w), bool)
        if settings.max_speed_m_per_min is not None:
            need = (travel / np.asarray(settings.max_speed_m_per_min, float)).max(axis=-1)
            reduced = ~rows["rapid"] & (need > time * (1 + 1e-12))
            time = np.where(reduced, need, time)
            rows["rapid_time_min"] = np.where(rows["rapid"], need, np.nan)
        rows["time_min"] = np.where(rows["rapid"], np.nan, time)
        rows["inverse_time"] = 1.0 / rows["time_min"]
        rows["feed_m_per_min"] = np.where(rows["rapid"], np.nan,
                                          np.where(length >= MIN_LENGTH_M, length, travel.max(axis=-1)) / time)
    rows["feed_reduced"] = reduced
    rows["length_m"] = length


def program_from_targets(path, feed_m_per_min: float, origin=(0.0, 0.0, 0.0)):
    """A CL CSV (``x_m,y_m,z_m,i,j,k``, as ``hkmu correct`` reads it) as a program: a rapid move to
    the first row, then feed moves at ``feed_m_per_min``; ``line`` is the data row number."""
    from hkmu.calibration.measurement import read_targets
    from hkmu.post.apt import ClProgram

    t = read_targets(path)
    if t.kind != "cl" or t.point is None or t.cam_axis is None:
        raise DataFileError(str(path), "header", "hkmu post reads CL rows x_m,y_m,z_m,i,j,k, not nominal poses")
    N = len(t.point)
    rapid = np.zeros(N, bool)
    rapid[0] = True
    return ClProgram(source=str(path), units="m", point=t.point + np.asarray(origin, float), axis=t.cam_axis,
                     rapid=rapid, feed=np.where(rapid, np.nan, float(feed_m_per_min)), line=np.arange(1, N + 1),
                     arc=np.zeros(N, bool), events=(), carried=(), unknown=(), skipped=(), notes=(), partno=None)


def summary(posted: PostedProgram) -> dict:
    """Blocks read and written, points inserted, corrections, deviations, length, time, notes."""
    r, prog, s = posted.rows, posted.program, posted.settings
    feed = ~r["rapid"]

    def top(a, scale=1.0):
        a = np.asarray(a, float)[np.isfinite(a)]
        return float(a.max() * scale) if a.size else None

    built = posted.built
    return {
        "program": prog.source, "units": prog.units, "controller": s.controller,
        "machine": built.machine.name, "corrected": not built.is_nominal,
        "calibration": built.source or ("nominal machine (no actual errors)" if built.is_nominal else ""),
        "offset_m": s.offset, "path_tol_um": s.tolerance.point_m * 1e6,
        "axis_tol_deg": math.degrees(s.tolerance.axis_rad),
        "points_read": len(prog), "arc_points": int(prog.arc.sum()),
        "blocks_written": len(r["waypoint"]), "points_inserted": int(r["inserted"].sum()),
        "rapid_moves": int(r["rapid"].sum()), "feed_moves": int(feed.sum()),
        "largest_correction_um": top(r["correction_m"], 1e6),
        "deviation_before": {"max_um": top(r["deviation_before_m"], 1e6),
                             "max_axis_deg": top(np.degrees(r["axis_deviation_before_rad"]))},
        "deviation_after": {"max_um": top(r["deviation_after_m"], 1e6),
                            "max_axis_deg": top(np.degrees(r["axis_deviation_after_rad"]))},
        "path_length_m": float(r["length_m"][feed].sum()),
        "rapid_length_m": float(r["length_m"][r["rapid"]].sum()),
        "time_min": float(np.nansum(r["time_min"])),
        "feed_reductions": int(r["feed_reduced"].sum()),
        "unresolved_moves": posted.unresolved, "subdivision_rounds": posted.rounds,
        "unreachable": posted.unreachable, "stopped_at_line": posted.stopped["line"] if posted.stopped else None,
        "unknown_records": list(prog.unknown), "skipped_lines": list(prog.skipped), "notes": list(prog.notes),
    }


__all__ = ["PostSettings", "PostedProgram", "post", "program_from_targets", "summary", "block_deviation"]
