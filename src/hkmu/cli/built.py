"""Commands for built machines: ``hkmu draw``, ``fk``, ``simulate``, ``correct`` (registered by :func:`register`).

A built machine is a machine file with an ``[actual_errors]`` table (:mod:`hkmu.calibration.built`); a
file without one is the nominal machine.
"""

from __future__ import annotations

import datetime
import math
import sys
from dataclasses import replace

import numpy as np

from hkmu.cli.common import (
    _check_out,
    _console,
    _machine_file,
    _print_json,
    _progress,
    _seed,
    check_cl_sense,
    measurement_geometry,
    parse_numbers,
    say_if_nominal,
)
from hkmu.core.exceptions import DataFileError, UsageError

MAX_RANDOM = 1_000_000


# ---------------------------------------------------------------------------------------
# argument helpers
# ---------------------------------------------------------------------------------------


def _nonnegative(option: str, value: float | None, unit: str) -> float | None:
    if value is not None and not (math.isfinite(value) and value >= 0):
        raise UsageError(option, f"must be a finite number >= 0 {unit}, got {value}")
    return value


def _built(args):
    from hkmu.calibration.built import load_built_machine

    return load_built_machine(args.machine, getattr(args, "closure", None))


def _finite(x):
    x = float(x)
    return x if math.isfinite(x) else None


def _vec(v) -> list:
    return [_finite(x) for x in np.asarray(v, float)]


def _warn(text: str) -> None:
    print(f"hkmu: warning: {text}", file=sys.stderr)


def _rows_text(rows, limit: int = 8) -> str:
    rows = [int(r) + 1 for r in rows]
    return ", ".join(map(str, rows[:limit])) + (f" and {len(rows) - limit} more" if len(rows) > limit else "")


CHUNK_ROWS = 10_000
"""Rows per batch in the commands (results do not depend on it; the progress bar moves per batch)."""


def _in_chunks(update, n: int, work):
    """``work(rows)`` over consecutive slices of ``n`` rows, joined (:func:`hkmu.calibration.motion.concatenate`)."""
    from hkmu.calibration.motion import concatenate

    parts = []
    update(0, n)
    for start in range(0, n, CHUNK_ROWS):
        stop = min(start + CHUNK_ROWS, n)
        parts.append(work(slice(start, stop)))
        update(stop, n)
    return concatenate(parts)


def _header_comments(built, lines: list[str]) -> list[str]:
    m = built.machine
    err = (f"{built.closure} closure, {np.count_nonzero(built.errors)} of {len(built.errors)} errors nonzero"
           + (f" ({built.source})" if built.source else ""))
    return ([f"machine: {m.source} ({m.name})", f"actual errors: {err}"] + lines
            + [f"written by hkmu on {datetime.datetime.now().isoformat(timespec='seconds')}"])


# ---------------------------------------------------------------------------------------
# draw
# ---------------------------------------------------------------------------------------


def cmd_draw(args) -> int:
    from hkmu.calibration.built import describe, draw, draw_comment, write_built_machine
    from hkmu.geometry.machine_file import load_machine

    machine = load_machine(args.machine)
    out = _check_out(args.out, [_machine_file(args)])
    built = draw(machine, args.seed, args.closure)
    comment = draw_comment(args.seed, machine.tolerances.sigma_fraction, args.closure)
    path = write_built_machine(built, out, machine_path=args.machine, comment=comment)
    summary = describe(built)
    if args.json:
        _print_json({"out": str(path), "seed": args.seed, "closure": args.closure, "source": built.source,
                     "values": summary["values"], "largest": summary["largest"]})
        return 0
    con = _console()
    con.print(f"Built machine written to {path} ({summary['n_nonzero']} errors drawn from N(0, sigma^2), "
              f"sigma = tolerance * {machine.tolerances.sigma_fraction:.4g}, seed {args.seed}, {args.closure} closure)")
    con.print("Largest relative to the tolerance: " + ", ".join(
        f"{r['name']} = {r['value']:.3g} {r['unit']}" for r in summary["largest"][:5]))
    return 0


# ---------------------------------------------------------------------------------------
# fk
# ---------------------------------------------------------------------------------------


def _commands_from_args(args, machine):
    """Commands (N, 5) from ``--d`` or ``--commands``, and the rows flagged unreachable in the file."""
    from hkmu.calibration.measurement import read_commands

    if args.d is not None:
        d = np.array([parse_numbers("--d", args.d, 5, "d1,d2,d3,d4,d5 (m)")])
        lo, hi = machine.strokes.T
        for k, name in enumerate(machine.actuator_names):
            if not lo[k] - 1e-12 <= d[0, k] <= hi[k] + 1e-12:
                raise UsageError("--d", f"{name} = {d[0, k]:g} m is outside its stroke [{lo[k]:g}, {hi[k]:g}] m")
        return d, np.zeros(1, bool)
    c = read_commands(args.commands, machine)
    return c.d, c.flagged


def _pose_json(angles, p, tool, axis) -> dict:
    return {"psi_deg": _finite(math.degrees(angles[0])), "theta_deg": _finite(math.degrees(angles[1])),
            "phi_deg": _finite(math.degrees(angles[2])), "x_m": _finite(p[0]), "y_m": _finite(p[1]),
            "z_m": _finite(p[2]), "tool_point_m": _vec(tool), "tool_axis": _vec(axis)}


def fk_rows(motion, flagged=None) -> list[dict]:
    """The JSON rows of ``hkmu fk`` (the issue's contract, plus flags)."""
    ang_n, ang_a = motion.angles(False), motion.angles(True)
    tn, ta = motion.tool_point(False), motion.tool_point(True)
    an, aa = motion.tool_axis(False), motion.tool_axis(True)
    err = motion.error()
    rows = []
    for k in range(len(motion.d)):
        flag = flagged is not None and flagged[k]
        has = np.isfinite(motion.p[k]).all() and not flag
        rows.append({
            "d": _vec(motion.d[k]),
            "nominal": _pose_json(ang_n[k], motion.nominal_p[k], tn[k], an[k]) if has else None,
            "actual": _pose_json(ang_a[k], motion.p[k], ta[k], aa[k]) if has else None,
            "error": {"dx_m": _finite(err[k, 0]), "dy_m": _finite(err[k, 1]), "dz_m": _finite(err[k, 2]),
                      "rotation_rad": _vec(err[k, 3:])} if has else None,
            "reachable": bool(motion.reachable[k]) and not flag,
            "converged": bool(motion.converged[k]) and not flag,
            "reason": ("flagged unreachable in the commands file" if flag else motion.reason[k]) or None,
        })
    return rows


def target_errors(motion, targets, flagged) -> dict:
    """Actual tool point and axis against targets, row by row: ``tool_point_m`` (N, 3) actual - target,
    ``distance_m`` (N,), ``axis_deg`` (N,) (NaN where a row has no pose or is flagged)."""
    from hkmu.core.screws import cross

    tool, axis = motion.tool_point(True), motion.tool_axis(True)
    ok = ~flagged & np.isfinite(motion.p).all(axis=-1)
    d = np.where(ok[:, None], tool - targets.point, np.nan)
    ang = np.degrees(np.arctan2(np.linalg.norm(cross(axis, targets.axis), axis=-1),
                                np.einsum("ni,ni->n", axis, targets.axis)))
    return {"tool_point_m": d, "distance_m": np.linalg.norm(d, axis=-1), "axis_deg": np.where(ok, ang, np.nan)}


def target_summary(te: dict) -> dict | None:
    """``mean_m``, ``max_m``, ``rms_m`` of the distances and ``max_axis_deg`` over the rows that have them."""
    dist, ang = te["distance_m"], te["axis_deg"]
    ok = np.isfinite(dist)
    if not ok.any():
        return None
    return {"rows": int(ok.sum()), "mean_m": float(dist[ok].mean()), "max_m": float(dist[ok].max()),
            "rms_m": float(np.sqrt(np.mean(dist[ok] ** 2))), "max_axis_deg": float(np.nanmax(ang))}


def _offset_source(args) -> str:
    return "--offset" if args.offset is not None else "the machine file's platform.tool_offset_m"


def cmd_fk(args) -> int:
    from hkmu.calibration.motion import forward_kinematics

    built = _built(args)
    offset = _nonnegative("--offset", args.offset, "m")
    out = _check_out(args.out, [args.commands, args.targets, _machine_file(args)]) if args.out else None
    d, flagged = _commands_from_args(args, built.machine)
    targets = None
    if args.targets is not None:
        targets = _targets(args, built.machine, offset)
        if len(targets) != len(d):
            raise UsageError("--targets", f"{args.targets}: {len(targets)} rows, the commands {len(d)}: one target "
                                          "per command, in the same order")
    say_if_nominal(built)
    d_run = np.where(flagged[:, None], built.machine.strokes.mean(axis=1), d)  # flagged rows: any valid command
    with _progress(args, f"exact forward kinematics of {len(d)} commands") as update:
        motion = _in_chunks(update, len(d), lambda rows: forward_kinematics(built, d_run[rows], offset))
    motion = replace(motion, d=d)
    te = None if targets is None else target_errors(motion, targets, flagged)
    if out is not None:
        _write_fk_csv(out, motion, flagged, built, args, te)
    if args.json:
        rows = fk_rows(motion, flagged)
        doc = {"machine": built.machine.source, "closure": built.closure, "offset_m": motion.offset,
               "offset_from": _offset_source(args), "error_is": "actual - nominal of the same commands"}
        if te is not None:
            for k, r in enumerate(rows):
                r["target_error"] = None if not np.isfinite(te["distance_m"][k]) else {
                    "tool_point_m": _vec(te["tool_point_m"][k]), "distance_m": _finite(te["distance_m"][k]),
                    "axis_deg": _finite(te["axis_deg"][k])}
            doc["target_error"] = target_summary(te)
        _print_json(doc | {"rows": rows})
        return 0
    _print_fk(motion, flagged, te, _offset_source(args))
    return 0


def _write_fk_csv(out, motion, flagged, built, args, te=None):
    from hkmu.calibration.measurement import write_commands

    ang_n, ang_a, err = motion.angles(False), motion.angles(True), motion.error()
    ok = ~flagged & np.isfinite(motion.p).all(axis=-1)
    cols = {}
    for tag, ang, p, tool in (("nominal", ang_n, motion.nominal_p, motion.tool_point(False)),
                              ("actual", ang_a, motion.p, motion.tool_point(True))):
        for k, c in enumerate(("psi", "theta", "phi")):
            cols[f"{tag}_{c}_deg"] = np.where(ok, np.degrees(ang[:, k]), np.nan)
        for k, c in enumerate("xyz"):
            cols[f"{tag}_{c}_m"] = np.where(ok, p[:, k], np.nan)
        for k, c in enumerate("xyz"):
            cols[f"{tag}_tool_{c}_m"] = np.where(ok, tool[:, k], np.nan)
    axis = motion.tool_axis(True)
    for k, c in enumerate("xyz"):
        cols[f"axis_to_workpiece_{c}"] = np.where(ok, axis[:, k], np.nan)  # the actual one, as the JSON's
    for k, c in enumerate("ijk"):  # the CL sense: from the tool tip towards the spindle
        cols[c] = np.where(ok, -axis[:, k], np.nan)
    for k, c in enumerate(("dx_m", "dy_m", "dz_m", "rx_rad", "ry_rad", "rz_rad")):
        cols[f"error_{c}"] = np.where(ok, err[:, k], np.nan)
    if te is not None:
        for k, c in enumerate("xyz"):
            cols[f"target_error_d{c}_m"] = te["tool_point_m"][:, k]
        cols["target_error_distance_m"] = te["distance_m"]
        cols["target_error_axis_deg"] = te["axis_deg"]
    cols["reachable"] = [str(int(r and not f)) for r, f in zip(motion.reachable, flagged, strict=True)]
    cols["reason"] = ["flagged unreachable in the commands file" if f else r
                      for r, f in zip(motion.reason, flagged, strict=True)]
    lines = [f"hkmu fk: offset_m {motion.offset:g} (from {_offset_source(args)})",
             "units: m, deg, rad; worktable frame; error_*: actual - nominal of the same commands"
             + ("; target_error_*: actual - target" if te is not None else "")]
    write_commands(out, motion.d, cols, _header_comments(built, lines))


def _print_fk(motion, flagged, te=None, offset_from: str = "") -> None:
    from rich.table import Table

    err = motion.error()
    if te is not None:  # the error against the targets: tool point and axis (deg -> urad for the column)
        err = np.concatenate([te["tool_point_m"], np.radians(te["axis_deg"])[:, None], np.zeros((len(err), 2))],
                             axis=1)
    what = "actual - target" if te is not None else "actual - nominal of the same commands (not the target error)"
    ang = np.degrees(motion.angles(False))
    con = _console()
    t = Table(title=f"Exact forward kinematics: {what}; tool point {motion.offset:g} m from O' ({offset_from}), "
                    "worktable frame")
    for col in ("row", "nominal psi, theta (deg)", "nominal x, y, z (mm)", "tool point (um)", "|.| (um)",
                "axis (urad)" if te is not None else "rotation (urad)", "reachable"):
        t.add_column(col, justify="right" if col.startswith(("row", "|")) else "left")
    for k in range(min(len(motion.d), 20)):
        ok = np.isfinite(motion.p[k]).all() and not flagged[k]
        cells = ([f"{ang[k, 0]:.3f}, {ang[k, 1]:.3f}", ", ".join(f"{v * 1e3:.3f}" for v in motion.nominal_p[k]),
                  ", ".join(f"{v * 1e6:.2f}" for v in err[k, :3]), f"{np.linalg.norm(err[k, :3]) * 1e6:.2f}",
                  f"{np.linalg.norm(err[k, 3:]) * 1e6:.1f}"] if ok else ["-"] * 5)
        reach = "yes" if motion.reachable[k] and not flagged[k] else (
            "no: flagged in the file" if flagged[k] else f"no: {motion.reason[k]}")
        t.add_row(str(k + 1), *cells, reach)
    con.print(t)
    if len(motion.d) > 20:
        con.print(f"(first 20 of {len(motion.d)} rows; --json or --out FILE.csv for all)")
    ok = np.isfinite(err).all(axis=-1) & ~flagged
    if ok.any():
        dist = np.linalg.norm(err[ok, :3], axis=-1) * 1e6
        con.print(f"Tool-point error ({what}) over {int(ok.sum())} rows: mean {dist.mean():.2f} um, max "
                  f"{dist.max():.2f} um" + (f", largest axis error {np.nanmax(te['axis_deg']):.2g} deg"
                                            if te is not None else "")
                  + f"; {int((~motion.reachable | flagged).sum())} rows not reachable.")


# ---------------------------------------------------------------------------------------
# simulate
# ---------------------------------------------------------------------------------------


def _simulation_commands(args, machine):
    """Commands (N, 5) to measure at, and a description for the file's comments."""
    from hkmu.calibration.measurement import read_commands, read_targets
    from hkmu.geometry.kinematics import explain, inverse_kinematics

    if args.commands:
        c = read_commands(args.commands, machine)
        if c.flagged.any():
            _warn(f"{args.commands}: skipped {int(c.flagged.sum())} rows flagged unreachable (rows "
                  f"{_rows_text(np.flatnonzero(c.flagged))})")
        return c.d[~c.flagged], f"commands: {args.commands}" + (
            f" ({int(c.flagged.sum())} rows flagged unreachable skipped)" if c.flagged.any() else "")
    if args.poses:
        t = read_targets(args.poses)
        if t.kind != "pose":
            raise DataFileError(args.poses, "header", "--poses needs nominal poses psi_deg,theta_deg,x_m,y_m,z_m")
        ik = inverse_kinematics(machine, t.poses)
        bad = np.flatnonzero(~ik.reachable)
        if bad.size:
            raise DataFileError(args.poses, f"row {bad[0] + 1}", f"pose unreachable: {explain(machine, ik, bad[0])}")
        return ik.d, f"commands: nominal inverse kinematics of the poses in {args.poses}"
    from hkmu.model.validation import random_reachable_poses

    if not 1 <= args.random <= MAX_RANDOM:
        raise UsageError("--random", f"must be in [1, {MAX_RANDOM}], got {args.random}")
    try:
        poses = random_reachable_poses(machine, args.random, seed=args.seed)
    except ValueError as exc:  # the machine reaches too little of the sampled box
        raise UsageError("--random", str(exc)) from None
    return inverse_kinematics(machine, poses).d, (f"commands: nominal inverse kinematics of {args.random} random "
                                                  f"reachable poses (seed {args.seed})")


def cmd_simulate(args) -> int:
    from hkmu.calibration.measurement import simulate, write_measurements
    from hkmu.calibration.motion import forward_kinematics

    built = _built(args)
    noise_um = _nonnegative("--noise-um", args.noise_um, "um")
    noise_deg = _nonnegative("--noise-deg", args.noise_deg, "deg")
    assert noise_um is not None and noise_deg is not None  # the options have defaults
    if args.measure == "pose" and (noise_um > 0) != (noise_deg > 0):
        raise UsageError("--noise-deg" if noise_deg == 0 else "--noise-um",
                         "pose measurements need both --noise-um and --noise-deg > 0 (the rows carry sigma_m and "
                         "sigma_rad), or both 0 for exact values")
    offsets, pivots = measurement_geometry(args)
    out = _check_out(args.out, [args.commands, args.poses, _machine_file(args)])
    d, described = _simulation_commands(args, built.machine)
    with _progress(args, f"simulating {args.measure} measurements at {len(d)} commands") as update:
        motion = _in_chunks(update, len(d), lambda rows: forward_kinematics(built, d[rows]))
        bad = np.flatnonzero(~motion.reachable)
        if bad.size:
            src = args.commands or args.poses or "--random"
            raise DataFileError(src, f"row {bad[0] + 1}", f"commands not reachable: {motion.reason[bad[0]]}")
        meas = simulate(motion, args.measure, offsets, pivots, noise_m=noise_um / 1e6,
                        noise_rad=math.radians(noise_deg), seed=args.seed)
    say_if_nominal(built, "the measurements are the nominal machine's")
    lines = [f"hkmu simulate: {args.measure} measurements, {len(meas)} rows", described,
             f"noise: Gaussian, {noise_um:g} um on lengths" + (f", {noise_deg:g} deg on angles" if args.measure ==
                                                               "pose" else "") + f", seed {args.seed}"]
    if args.measure != "pose":
        lines.append("offsets_m: " + ", ".join(f"{v:g}" for v in offsets) + " (targets along the spindle axis)")
    if args.measure == "distance":
        lines.append("pivots_m: " + "; ".join(",".join(f"{v:g}" for v in p) for p in pivots) + " (worktable frame)")
    lines.append("units: m and rad; positions in the frame of the actual worktable, worktable axes")
    path = write_measurements(out, meas, _header_comments(built, lines))
    if args.json:
        _print_json({"out": str(path), "kind": meas.kind, "rows": len(meas), "commands": len(d),
                     "noise_um": noise_um, "noise_deg": noise_deg if args.measure == "pose" else None,
                     "seed": args.seed, "closure": built.closure})
        return 0
    _console().print(f"{len(meas)} {meas.kind} measurements at {len(d)} commands written to {path}")
    return 0


# ---------------------------------------------------------------------------------------
# correct
# ---------------------------------------------------------------------------------------


def _targets(args, machine, offset):
    from hkmu.calibration.measurement import read_targets
    from hkmu.calibration.motion import targets_from_cl, targets_from_poses

    t = read_targets(args.targets)
    if t.kind == "pose":
        return targets_from_poses(machine, t.poses, offset)
    check_cl_sense(args.targets, machine, t.cam_axis)
    return targets_from_cl(machine, t.point, t.cam_axis, offset)


def cmd_correct(args) -> int:
    from hkmu.calibration.measurement import write_commands
    from hkmu.calibration.motion import correct

    built = _built(args)
    offset = _nonnegative("--offset", args.offset, "m")
    out = _check_out(args.out, [args.targets, _machine_file(args)])
    targets = _targets(args, built.machine, offset)
    with _progress(args, f"correcting {len(targets)} targets (exact model)") as update:
        corr = _in_chunks(update, len(targets), lambda rows: correct(built, targets.rows(rows)))
    bad = np.flatnonzero(~corr.reachable)
    if bad.size == len(corr.d):
        raise DataFileError(args.targets, f"row {bad[0] + 1}", f"no target is reachable ({corr.reason[bad[0]]})")
    say_if_nominal(built, "the commands are its nominal inverse kinematics")
    extra = {f"nominal_d{k + 1}_m": corr.nominal_d[:, k] for k in range(5)}
    extra["residual_m"] = corr.residual_m
    extra["axis_residual_deg"] = np.degrees(corr.axis_residual_rad)
    extra["reachable"] = [str(int(r)) for r in corr.reachable]
    extra["reason"] = corr.reason
    lines = [f"hkmu correct: commands for the targets in {args.targets} ({targets.kind}), tool point at "
             f"{targets.offset:g} m from O' along the spindle", "d1_m..d5_m: corrected commands; nominal_*: the "
             "nominal inverse kinematics of the targets; residual_m, axis_residual_deg: exact model"]
    path = write_commands(out, corr.d, extra, _header_comments(built, lines))
    if bad.size:
        _warn(f"{bad.size} of {len(corr.d)} targets are not reachable after correction (rows {_rows_text(bad)}); "
              "they are kept in the output with reachable = 0 and the reason")
    if args.json:
        _print_json({"out": str(path), "targets": len(corr.d), "reachable": int(corr.reachable.sum()),
                     "offset_m": targets.offset, "closure": built.closure, "rows": [
                         {"d": _vec(corr.d[k]), "nominal_d": _vec(corr.nominal_d[k]),
                          "residual_m": _finite(corr.residual_m[k]),
                          "axis_residual_deg": _finite(math.degrees(corr.axis_residual_rad[k])),
                          "reachable": bool(corr.reachable[k]), "reason": corr.reason[k] or None}
                         for k in range(len(corr.d))]})
        return 0
    ok = corr.reachable
    dd = np.abs(corr.d[ok] - corr.nominal_d[ok]).max(axis=-1) * 1e6
    _console().print(f"{int(ok.sum())} of {len(corr.d)} targets corrected (largest change of a command "
                     f"{dd.max():.2f} um, largest residual {np.nanmax(corr.residual_m[ok]):.2g} m / "
                     f"{np.nanmax(corr.axis_residual_rad[ok]):.2g} rad); commands written to {path}")
    return 0


# ---------------------------------------------------------------------------------------
# registration
# ---------------------------------------------------------------------------------------


def register(add) -> None:
    """Add ``draw``, ``fk``, ``simulate`` and ``correct`` to the parser (see ``hkmu.cli.app.build_parser``)."""
    from hkmu.core.choices import CLOSURES

    p = add("draw", cmd_draw, "write a built machine: the machine file with actual errors drawn from the tolerances")
    p.add_argument("--seed", type=_seed, default=0, help="seed (the same machine as Monte Carlo sample 0 of it)")
    p.add_argument("--closure", choices=CLOSURES, default="paper", help="how the overconstrained head settles")
    p.add_argument("--out", required=True, help="output machine file (TOML); never the input file")

    p = add("fk", cmd_fk, "exact forward kinematics of a built machine: nominal and actual pose of commands")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--d", help="d1,d2,d3,d4,d5 in m (one command)")
    g.add_argument("--commands", help="commands CSV with columns d1_m,d2_m,d3_m,d4_m,d5_m")
    p.add_argument("--offset", type=float, default=None, help="tool point at this distance from O' along the "
                                                              "spindle axis, m (default: the machine's tool offset)")
    p.add_argument("--targets", default=None, help="the targets the commands were made for (as hkmu correct reads "
                                                   "them, one per command row): the error against each target")
    p.add_argument("--closure", choices=CLOSURES, default=None, help="override the machine file's closure")
    p.add_argument("--out", help="also write all rows as CSV")
    p.add_argument("--quiet", action="store_true", help="no progress bar")

    p = add("simulate", cmd_simulate, "what an instrument reads on a built machine (measurement CSV)")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--commands", help="commands CSV (d1_m..d5_m)")
    g.add_argument("--poses", help="CSV of nominal poses psi_deg,theta_deg,x_m,y_m,z_m, commanded by the nominal IK")
    g.add_argument("--random", type=int, help="N random reachable poses (seed --seed), commanded by the nominal IK")
    p.add_argument("--measure", choices=("point", "pose", "distance"), required=True)
    p.add_argument("--offsets", default=None, help="targets along the spindle axis from O', m (point, distance; "
                                                   "default 0,0.1)")
    p.add_argument("--pivot", action="append", help="ballbar pivot x,y,z on the table, m (repeatable; default "
                                                    "0,0,0, the worktable origin; write --pivot=-0.1,0,0 for a "
                                                    "negative first value)")
    p.add_argument("--noise-um", type=float, default=5.0, help="standard deviation on lengths, um (default 5)")
    p.add_argument("--noise-deg", type=float, default=0.001, help="standard deviation on angles (pose), deg "
                                                                  "(default 0.001)")
    p.add_argument("--seed", type=_seed, default=0, help="noise (and --random) seed")
    p.add_argument("--closure", choices=CLOSURES, default=None, help="override the machine file's closure")
    p.add_argument("--out", required=True, help="output measurement CSV")
    p.add_argument("--quiet", action="store_true", help="no progress bar")

    p = add("correct", cmd_correct, "corrected commands: what makes the built machine's tool reach the targets")
    p.add_argument("--targets", required=True, help="CSV of nominal poses psi_deg,theta_deg,x_m,y_m,z_m or "
                                                    "CL data x_m,y_m,z_m,i,j,k (i,j,k from the tool tip towards "
                                                    "the spindle, as CAM writes it)")
    p.add_argument("--out", required=True, help="output commands CSV")
    p.add_argument("--offset", type=float, default=None, help="the targets' tool point from O' along the spindle, m "
                                                              "(default: the machine's tool offset)")
    p.add_argument("--closure", choices=CLOSURES, default=None, help="override the machine file's closure")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
