"""Command line interface: ``hkmu <command> [MACHINE] [options]``.

Every command reads the shipped reference machine unless a machine file is given.
Angles on the command line are degrees, lengths metres.  ``--json`` prints one JSON
document on stdout (progress and warnings go to stderr).  Bad input (a machine file, a
pose, an option value, an output path) prints one line
``hkmu: error: <file or argument>: <field>: <what is allowed>`` and exits with code 2, without
writing any output file; Ctrl-C prints one line and exits with code 130.  Every size argument
is bounded by what a 2-core machine does in minutes (the bounds are in ``--help``).
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import importlib
import math
import os
import signal
import sys
import threading
from pathlib import Path

import numpy as np

from . import __version__
from .accuracy import MAX_SAMPLES
from .exceptions import HkmuError, UsageError, one_line
from .files import (
    MATRIX_SUFFIXES,
    check_output_dir,
    check_output_file,
    check_report_dir,
    json_text,
    save_matrix,
    write_csv,
    write_json,
    write_text,
)
from .forked import MAX_PROCESSES, default_processes
from .machine import MAX_COORDINATE_M, load_machine
from .tables import (
    PAPER_COMPARISON_HEADER,
    accuracy_table,
    correction_table,
    minimality_by_closure,
    paper_comparison_rows,
    tables_markdown,
)

EXIT_USAGE = 2
EXIT_INTERRUPTED = 130
"""Exit code after Ctrl-C (128 + SIGINT); :data:`EXIT_TERMINATED` after SIGTERM."""
EXIT_TERMINATED = 143
"""Exit code after SIGTERM (128 + SIGTERM)."""

MAX_GRID = 101
"""``accuracy --grid``: 3 planes x 101^2 poses; exact statistics take ~10 s and 0.8 GB."""
MAX_COMPENSATION_GRID = 61
"""``compensate --grid``: four residual maps per pose; exact at 61 takes ~30 s and 2 GB."""
MAX_MC_WORK = 10_000_000_000
"""Largest poses x samples of one Monte Carlo run (~4 minutes on 2 cores)."""
MAX_POSES = 500
"""``validate --poses``: ~25 s and 2 GB."""
MAX_CHUNK = 1024
"""``accuracy --chunk``: poses per product, each chunk holds chunk x 4096 x 6 doubles (200 MB at 1024)."""
MAX_STEP_DEG = 30.0
MAX_STEP_M = 0.6
"""``workspace --step-deg`` / ``--step-m`` upper bounds; the scan is bounded in poses (too fine a grid)."""
MAX_SEED = 2**63 - 1


# ---------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------


def _stderr_console():
    from rich.console import Console

    return Console(stderr=True)


def _stdout_console():
    from rich.console import Console

    return Console()


@contextlib.contextmanager
def progress_bar(description: str, enabled: bool = True):
    """Context manager yielding a callback ``update(done, total)`` drawing a bar on stderr."""
    if not enabled:
        yield lambda done, total: None
        return
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(TextColumn("[bold]{task.description}"), BarColumn(), TextColumn("{task.percentage:>3.0f}%"),
                  TimeElapsedColumn(), console=_stderr_console(), transient=True) as prog:
        task = prog.add_task(description, total=None)

        def update(done, total):
            prog.update(task, completed=done, total=total)

        yield update


def parse_pose(text: str) -> np.ndarray:
    """``"psi,theta,x,y,z"`` (deg, deg, m, m, m) -> array (5,) in rad, rad, m, m, m."""
    shown = repr(text) if len(text) <= 80 else repr(text[:75]) + "..."
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 5:
        raise UsageError("--pose", f"expected 5 comma-separated numbers psi,theta,x,y,z (deg, deg, m, m, m), "
                                   f"got {shown}")
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        raise UsageError("--pose", f"not a number in {shown} (expected psi,theta,x,y,z)") from None
    if not all(math.isfinite(v) for v in vals):
        raise UsageError("--pose", f"values must be finite, got {shown}")
    if abs(vals[0]) >= 90 or abs(vals[1]) >= 90:
        raise UsageError("--pose", f"|psi| and |theta| must be below 90 deg, got psi={vals[0]:g}, theta={vals[1]:g}")
    return np.array([math.radians(vals[0]), math.radians(vals[1]), vals[2], vals[3], vals[4]])


def check_range(value, argument: str, low, high, unit: str = "", hint: str = ""):
    """``value`` if ``low <= value <= high`` (NaN is refused), else a :class:`UsageError` naming ``argument``."""
    if not low <= value <= high:
        u = f" {unit}" if unit else ""
        raise UsageError(argument, f"must be in [{_num(low)}, {_num(high)}]{u}, got {_num(value)}"
                         + (f" ({hint})" if hint else ""))
    return value


def _num(v) -> str:
    """An argument's value for a message: integers with thousands separators, floats short."""
    return f"{v:,}" if isinstance(v, int) else f"{v:,g}"


def _check_mc_work(n_poses: int, samples: int, what: str) -> None:
    if n_poses * samples > MAX_MC_WORK:
        raise UsageError("--samples", f"{samples:,} samples x {n_poses:,} poses ({what}) exceed {MAX_MC_WORK:.0e} "
                                      "(minutes on 2 cores); use fewer samples, a smaller --grid or --method exact")


def _tool_offset(value):
    if value is not None:
        check_range(value, "--tool-offset", 0.0, MAX_COORDINATE_M, "m")
    return value


@contextlib.contextmanager
def singular_as_error(source: str, what: str):
    """Turn a ``LinAlgError`` of a singular pose inside the block into one line naming ``source``.

    The root cause is a pose where ``J_e`` is not invertible; the line never carries numpy's
    text.  Used around the batched studies, which have no per-pose result for it.
    """
    try:
        yield
    except np.linalg.LinAlgError:
        raise HkmuError(source, what, "contains a pose where J_e is singular (not invertible) or not finite; "
                                      "no error map exists there (change the grid or the machine)") from None


def condition_at(machine, ik) -> float | None:
    """Condition number of ``J_e`` at an IK result (one pose): ``inf`` where ``J_e`` is singular,
    ``None`` where it cannot be evaluated (a link cannot close, or the pose is far outside)."""
    from .errors import ErrorModel

    if not np.all(np.isfinite(ik.d)):
        return None
    with np.errstate(all="ignore"):  # far outside the workspace the geometry overflows: handled below
        try:
            emap = ErrorModel(machine).from_state(ik)
        except np.linalg.LinAlgError:  # J_e exactly singular
            return math.inf
        if not np.all(np.isfinite(emap.Je)):
            return None
        try:
            cond = float(emap.condition)
        except np.linalg.LinAlgError:
            return None
    return cond if math.isfinite(cond) else math.inf


def _join_negative_values(argv: list[str], options=("--pose",)) -> list[str]:
    """Let ``--pose -10,20,...`` work: argparse would take ``-10,...`` for an option."""
    out = []
    i = 0
    while i < len(argv):
        a = argv[i]
        if a in options and i + 1 < len(argv) and argv[i + 1].startswith("-") and len(argv[i + 1]) > 1 \
                and (argv[i + 1][1].isdigit() or argv[i + 1][1] == "."):
            out.append(f"{a}={argv[i + 1]}")
            i += 2
            continue
        out.append(a)
        i += 1
    return out


def _m(text) -> str:
    """User text (a machine name, a path) for a rich console: its brackets are not markup."""
    from rich.markup import escape

    return escape(str(text))


def _print_json(obj) -> None:
    """One JSON document on stdout; NaN and infinities (undefined values) become ``null``
    (:func:`hkmu.files.json_text`)."""
    sys.stdout.write(json_text(obj))


def _finite_or_none(x):
    x = float(x)
    return x if math.isfinite(x) else None


def _out_dir(path: str | None, default: str) -> Path:
    return Path(path) if path else Path(default)


# ---------------------------------------------------------------------------------------
# commands
# ---------------------------------------------------------------------------------------


def cmd_machines(args) -> int:
    from .head.mobility import released_couples
    from .machine import shipped_machines

    rows = []
    for name in shipped_machines():
        m = load_machine(name)
        rows.append({"name": name, "machine": m.name, "head": m.head.letters, "limbs": len(m.head.limbs),
                     "actuators": list(m.actuator_names), "overconstraint": len(released_couples(m.head)),
                     "closed_form": m.classic, "file": str(shipped_machines()[name])})
    if args.json:
        _print_json({"machines": rows})
        return 0
    from rich.table import Table

    t = Table(title="Shipped machines (use the name in place of a machine file: hkmu info tricept_xy)")
    for col in ("name", "head", "extra constraints", "kinematics"):
        t.add_column(col, no_wrap=True)
    for r in rows:
        t.add_row(r["name"], r["head"], str(r["overconstraint"]), "closed form" if r["closed_form"] else "joint chains")
    con = _stdout_console()
    con.print(t)
    for r in rows:
        con.print(f"{r['name']}: {_m(r['machine'])}")
    return 0


def cmd_info(args) -> int:
    machine = load_machine(args.machine)
    data = machine.to_dict()
    from .built import actual_errors_lines, describe_machine  # the [actual_errors] table, if any

    data["actual_errors"] = describe_machine(machine)
    if args.json:
        _print_json(data)
        return 0
    from rich.table import Table

    con = _stdout_console()
    con.print(f"[bold]{_m(machine.name)}[/bold]  ({_m(machine.source)})")
    if machine.notes:
        con.print(_m(machine.notes))
    if machine.classic:
        t = Table(title="Parallel limbs (fixed frame, m)")
        for col in ("limb", "joints", "A_i (m)", "B_i platform (m)", "slider", "R axis", "link a (m)", "stroke (m)"):
            t.add_column(col)
        for lb in machine.limbs:
            t.add_row(lb.name, lb.joints, _vec(lb.base_point), _vec(lb.platform_point), _vec(lb.slider_axis),
                      _vec(lb.revolute_axis), f"{lb.link_length:.4f}", f"[{lb.stroke[0]:g}, {lb.stroke[1]:g}]")
        con.print(t)
    con.print(_head_table(data["head"]))
    head = data["head"]
    released = ", ".join(head["paper_closure_releases"]) or "nothing (not overconstrained)"
    con.print(f"Head {head['topology']}: free coordinates psi, theta, z; parasitic x, y, phi; home z0 = "
              f"{head['home_z0_m']:.4f} m; {'closed-form' if head['closed_form'] else 'joint-chain'} kinematics; "
              f"the paper closure releases {released}")
    t = Table(title="Serial module (ISO 841: +d moves the tool along +direction, the table by -d)")
    for col in ("axis", "direction", "point (m)", "stroke (m)"):
        t.add_column(col)
    for a in machine.serial_axes:
        t.add_row(a.name, _vec(a.direction), _vec(a.point), f"[{a.stroke[0]:g}, {a.stroke[1]:g}]")
    con.print(t)
    if "joint_limits" in data:
        jl = data["joint_limits"]
        con.print(f"Joint limits (deg, from home): R {jl['revolute_deg']:g}, U {jl['universal_deg']}, "
                  f"S {jl['spherical_deg']:g}")
    con.print(f"Base height {machine.base_height:g} m;  tool offset {machine.tool_offset:g} m")
    if "derived" in data:
        d = data["derived"]
        con.print(f"Paper layout: r_a = {d['r_a_m']:g} m, r_b = {d['r_b_m']:g} m, a = {d['a_m']:g} m")
    for line in actual_errors_lines(machine):
        con.print(line)
    return 0



def _print_paper_comparison(con, out: dict) -> None:
    """The differences from the paper's lists (Eqs 26, 28), or one line saying there are none to compare."""
    if out.get("paper_comparison", 0) is None:
        con.print("The paper's lists (Eqs 26, 28) are those of its 2PRU-PRS unit: no comparison for this head.")
    if not out.get("paper_comparison"):
        return
    pc = out["paper_comparison"]
    cp = pc["counts_paper"]
    con.print(f"Paper ({pc['equation']}): {cp['compensable']} compensable, {cp['noncompensable']} noncompensable; "
              f"same class for {pc['n_agree']} of {pc['n_errors']} errors.")
    from rich.table import Table

    t = Table(title="Differences from the paper")
    for col in ("error", "ours", "paper", "reason"):
        t.add_column(col)
    for r in pc["rows"]:
        if not r["agree"]:
            t.add_row(r["name"], r["ours"], r["paper"], r["reason"])
    con.print(t)


def _head_table(head: dict):
    """The head's joints at home (fixed frame), one row per joint."""
    from rich.table import Table

    t = Table(title="Head: joints from the base at the home pose (fixed frame; m, deg)")
    for col in ("limb", "joint", "centre (m)", "axes", "limits", "driven"):
        t.add_column(col)
    for lb in head["limbs"]:
        for k, j in enumerate(lb["chain"]):
            axes = " ".join(_vec(np.round(a, 4) + 0.0) for a in j["axes"])
            limits = (f"[{j['stroke_m'][0]:g}, {j['stroke_m'][1]:g}] m" if j["type"] == "P"
                      else "+-" + "/".join(f"{x:g}" for x in j["limits_deg"]) + " deg")
            t.add_row(lb["name"] if k == 0 else "", f"{k + 1} {j['type']}", _vec(np.round(j["point_m"], 4) + 0.0), axes,
                      limits, lb["actuator"] if j["actuated"] else "")
    return t


def _vec(v) -> str:
    return "(" + ", ".join(f"{x:g}" for x in np.asarray(v)) + ")"


def cmd_ik(args) -> int:
    from .kinematics import explain, inverse_kinematics

    pose = parse_pose(args.pose)
    machine = load_machine(args.machine)
    with np.errstate(all="ignore"):  # NaN where a link cannot close: reported as not reachable
        res = inverse_kinematics(machine, pose)
        reason = explain(machine, res)
    reachable = bool(res.reachable)
    d = [_finite_or_none(v) for v in res.d]
    cond = condition_at(machine, res)
    near_singular = cond is not None and cond > SINGULAR_CONDITION
    if args.json:
        if machine.classic:
            angles = {k: [_finite_or_none(math.degrees(x)) if math.isfinite(x) else None for x in v]
                      for k, v in res.joint_angles.items()}
        else:  # per limb and joint: deflections from home, prismatic values, cone angles
            from .head.inverse import joint_report

            angles = joint_report(machine, res)
        _print_json({
            "pose": {"psi_deg": math.degrees(pose[0]), "theta_deg": math.degrees(pose[1]),
                     "x_m": pose[2], "y_m": pose[3], "z_m": pose[4]},
            "d": d,
            "actuators": list(machine.actuator_names),
            "reachable": reachable,
            "reason": reason or None,
            "joint_angles_deg": angles,
            "platform_fixed_frame": {"x_m": float(res.state.p[0]), "y_m": float(res.state.p[1]),
                                     "z_m": float(res.state.p[2])},
            "condition_number": _finite_or_none(cond) if cond is not None else None,
            "near_singular": near_singular,
        })
        return 0
    con = _stdout_console()
    con.print("Actuator values (m): " + ", ".join(
        f"{n} = {v:.6f}" if v is not None else f"{n} = n/a" for n, v in zip(machine.actuator_names, d, strict=True)))
    if reachable:
        con.print("[green]reachable[/green]")
    else:
        con.print(f"[red]not reachable:[/red] {reason}")
    if cond is None:
        con.print("condition number of J_e: n/a (not defined at this pose)")
    elif math.isinf(cond):
        con.print("condition number of J_e: inf [red](a singular pose: J_e is not invertible)[/red]")
    else:
        con.print(f"condition number of J_e: {cond:.3g}"
                  + (" [red](near a singularity)[/red]" if near_singular else ""))
    return 0


def cmd_workspace(args) -> int:
    from .workspace import MAX_GRID_POINTS, PAPER_RANGES, scan_size, scan_workspace, summary

    for arg, value, high, unit in (("--step-deg", args.step_deg, MAX_STEP_DEG, "deg"),
                                   ("--step-m", args.step_m, MAX_STEP_M, "m")):
        if not 0 < value <= high:
            raise UsageError(arg, f"must be > 0 and <= {high:g} {unit}, got {value:g}")
    n_points = scan_size(step_deg=args.step_deg, step_m=args.step_m)
    if n_points > MAX_GRID_POINTS:
        raise UsageError("--step-deg", f"a grid of {n_points:,} poses is too fine (at most {MAX_GRID_POINTS:,}); "
                                       "use larger steps")
    out_dir = _out_dir(args.out, "hkmu-out")
    if not args.no_plot:
        check_output_dir(out_dir, "--out", ["workspace.png"])
    machine = load_machine(args.machine)
    with progress_bar("workspace grid", enabled=not args.quiet) as update, np.errstate(invalid="ignore"):
        scan = scan_workspace(machine, step_deg=args.step_deg, step_m=args.step_m, progress=update)
    if not scan.reachable.any():
        raise HkmuError(machine.source, "workspace", "no reachable pose on the scanned grid "
                                                     "(check the strokes, link lengths and joint limits)")
    out = summary(machine, scan)
    if not args.no_plot:
        from .plots import plot_workspace

        out["figure"] = str(plot_workspace(machine, scan, out_dir / "workspace.png"))
    if args.json:
        _print_json(out)
        return 0
    from rich.table import Table

    t = Table(title=f"Reachable workspace of {_m(machine.name)}")
    for col in ("coordinate", "computed min", "computed max", "paper min", "paper max"):
        t.add_column(col, justify="right")
    for key, label in (("psi_deg", "psi (deg)"), ("theta_deg", "theta (deg)"), ("x_m", "x0 (m)"),
                       ("y_m", "y0 (m)"), ("z_m", "z0 (m)")):
        lo, hi = scan.ranges[key]
        plo, phi = PAPER_RANGES[key]
        t.add_row(label, f"{lo:.3f}", f"{hi:.3f}", f"{plo:g}", f"{phi:g}")
    con = _stdout_console()
    con.print(t)
    cov = out["orientation_grid_coverage"]
    con.print("Reachable share of the paper's orientation grid (|psi|, |theta| <= 40 deg): "
              + ", ".join(f"z0 = {k} m: {100 * v:.1f}%" for k, v in cov.items()))
    if scan.at_grid_edge:
        con.print(f"[yellow]warning:[/yellow] ranges at the edge of the scanned grid: {', '.join(scan.at_grid_edge)}")
    if "figure" in out:
        con.print(f"Figure: {_m(out['figure'])}")
    return 0


def _paper_symbol(e) -> str:
    if e.kind == "zero_offset":
        return f"δω_{{{e.limb},{e.frame}}}"
    sym = {"x": "δx", "y": "δy", "z": "δz", "psi": "δψ", "theta": "δθ", "phi": "δφ"}[e.component]
    return f"{sym}_{{{e.limb},{e.frame}}}"


def cmd_errors(args) -> int:
    from .errors import error_directions, rule_differences, source_errors

    machine = load_machine(args.machine)
    errors = source_errors(machine)
    dirs = error_directions(machine)
    diff = rule_differences(machine)
    rows = []
    for e in errors:
        rows.append({
            "name": e.name, "paper": _paper_symbol(e), "module": e.module, "limb": e.limb, "frame": e.frame,
            "component": e.component, "kind": e.kind, "unit": e.unit, "tolerance": e.tolerance,
            "tolerance_display": (f"{math.degrees(e.tolerance):.4g} deg" if e.unit == "rad"
                                  else f"{e.tolerance * 1e6:.4g} um"),
            "direction": dirs[e.name]["direction"], "point": dirs[e.name]["point"], "actuator": e.actuator,
        })
    if args.json:
        _print_json(rows)
        return 0
    from rich.table import Table

    t = Table(title=f"Source errors and zero offsets of {_m(machine.name)} (directions: fixed frame, home pose)")
    for col in ("name", "paper", "module", "kind", "tolerance", "direction", "about point (m)"):
        t.add_column(col)
    for r in rows:
        t.add_row(r["name"], r["paper"], r["module"], r["kind"] + (f" ({r['actuator']})" if r["actuator"] else ""),
                  r["tolerance_display"], _vec(r["direction"]), _vec(r["point"]) if r["point"] else "")
    con = _stdout_console()
    con.print(t)
    n_src = sum(e.kind == "source" for e in errors)
    con.print(f"{n_src} source errors and {len(errors) - n_src} zero offsets.")
    if diff["rules_only"] or diff["file_only"]:
        con.print("The machine file's lists differ from the elimination rules of Sec 2.2: rules also keep "
                  f"{', '.join(diff['rules_only']) or 'nothing'}; the file also keeps "
                  f"{', '.join(diff['file_only']) or 'nothing'}.")
    return 0


def _model_poses(args, machine, pose):
    from .kinematics import explain, inverse_kinematics

    with np.errstate(all="ignore"):  # NaN where a link cannot close: reported as outside the workspace
        res = inverse_kinematics(machine, pose)
        reason = explain(machine, res)
    if not bool(res.reachable) and not args.allow_unreachable:
        raise UsageError("--pose", f"{args.pose} is outside the workspace ({reason}); "
                                   "use --allow-unreachable to compute anyway")
    return res


def _error_map_at(model, pose):
    """The error map at one pose, or one line when it does not exist there (singular, not finite)."""
    with np.errstate(all="ignore"):
        try:
            emap = model(pose)
            ok = bool(np.all(np.isfinite(emap.J)) and np.all(np.isfinite(emap.Je)))
            cond = float(emap.condition) if ok else math.nan
        except np.linalg.LinAlgError:
            ok = False
    if not ok:
        raise UsageError("--pose", "J_e is singular or not finite at this pose: the error map does not exist there")
    return emap, cond


def cmd_model(args) -> int:
    from .errors import ErrorModel

    pose = parse_pose(args.pose)
    _tool_offset(args.tool_offset)
    if args.save:
        check_output_file(args.save, "--save")
        if Path(args.save).suffix.lower() not in MATRIX_SUFFIXES:
            raise UsageError("--save", f"unsupported file type {Path(args.save).suffix!r} (use .npy, .csv or .mat)")
    machine = load_machine(args.machine)
    res = _model_poses(args, machine, pose)
    model = ErrorModel(machine, closure=args.closure, tool_offset=args.tool_offset)
    emap, cond = _error_map_at(model, pose)
    J = emap.paper_order()
    rows = ["dx", "dy", "dz", "dpsi", "dtheta", "dphi"]
    out = {
        "pose": {"psi_deg": math.degrees(pose[0]), "theta_deg": math.degrees(pose[1]), "x_m": pose[2],
                 "y_m": pose[3], "z_m": pose[4]},
        "closure": args.closure, "tool_offset_m": model.tool_offset,
        "rows": rows, "names": model.names, "J": J.tolist(),
        "units": "rows dx, dy, dz in m and dpsi, dtheta, dphi in rad, per unit error (m or rad)",
        "reachable": bool(res.reachable), "condition_number": cond,
    }
    if args.save:
        save_matrix(args.save, J, model.names, rows)
        out["saved"] = args.save
    if cond > SINGULAR_CONDITION:
        print(f"hkmu: warning: near a singularity (condition number {cond:.3g})", file=sys.stderr)
    if args.json:
        _print_json(out)
        return 0
    from rich.table import Table

    t = Table(title=f"Error mapping at psi={math.degrees(pose[0]):g} deg, theta={math.degrees(pose[1]):g} deg, "
                    f"x0={pose[2]:g}, y0={pose[3]:g}, z0={pose[4]:g} m ({args.closure}); "
                    "dx..dz in um, dpsi..dphi in mdeg, per unit-tolerance error")
    t.add_column("error")
    for r in rows:
        t.add_column(r, justify="right")
    sig = model.tolerances
    for k, name in enumerate(model.names):
        col = J[:, k] * sig[k]
        t.add_row(name, *[f"{col[i] * 1e6:.2f}" for i in range(3)], *[f"{math.degrees(col[i]) * 1e3:.3f}"
                                                                        for i in range(3, 6)])
    con = _stdout_console()
    con.print(t)
    con.print(f"condition number of J_e: {cond:.3g}" + (f"; saved to {_m(args.save)}" if args.save else ""))
    return 0


SINGULAR_CONDITION = 1e3
"""Condition number of J_e above which a pose is reported as near a singularity."""


def cmd_validate(args) -> int:
    from .errors import ErrorModel
    from .validation import random_reachable_poses, tolerance_check, validate

    check_range(args.poses, "--poses", 1, MAX_POSES)
    machine = load_machine(args.machine)
    model = ErrorModel(machine, closure=args.closure)
    poses = random_reachable_poses(machine, args.poses, seed=args.seed)
    with progress_bar("validating against the exact model", enabled=not args.quiet) as update, \
            singular_as_error(machine.source, "validation poses"), \
            np.errstate(divide="ignore", invalid="ignore"):  # an error of zero tolerance: its ratio is NaN (null)
        update(0, 3)
        out = validate(model, poses)
        update(1, 3)
        out["tolerance_sized"] = tolerance_check(model, poses, seed=args.seed)
        update(2, 3)
        out["minimality"] = minimality_by_closure(machine)  # as in hkmu reproduce
        update(3, 3)
    ratios = [out["max_rel_disagreement"][k] / out["max_rel_disagreement"][k + 1]
              for k in range(len(out["sizes"]) - 1)]
    out["ratio_per_decade"] = [1.0 / r if r else None for r in ratios]
    out["closure"] = args.closure
    if args.json:
        _print_json(out)
        return 0
    from rich.table import Table

    con = _stdout_console()
    t = Table(title=f"Linear model vs exact nonlinear model ({out['n_poses']} random reachable poses, "
                    f"{args.closure} closure)")
    t.add_column("error size (m or rad)", justify="right")
    t.add_column("worst relative disagreement", justify="right")
    for s, v in zip(out["sizes"], out["max_rel_disagreement"], strict=True):
        t.add_row(f"{s:.0e}", f"{v:.3e}")
    con.print(t)
    con.print("Ratio per decade: " + ", ".join(f"{r:.2f}" for r in out["ratio_per_decade"])
              + " (first order: 10)")
    ts = out["tolerance_sized"]
    con.print(f"At tolerance size: worst single error {ts['max_rel_single']:.2e}, all errors at once "
              f"(random, sigma = tol/6) {ts['max_rel_combined']:.2e}")
    worst = sorted(((v[-1], k) for k, v in out["per_error"].items() if v is not None), reverse=True)[:5]
    con.print("Largest at 1e-4: " + ", ".join(f"{k} {v:.2e}" for v, k in worst))
    con.print(f"No first-order effect ({args.closure} closure): {', '.join(out['no_first_order_effect'])}")
    for cl, mm in out["minimality"].items():
        con.print(f"Minimality ({cl}): rank {mm['rank']} of {mm['n_errors']} errors "
                  f"(parallel {mm['rank_by_module']['parallel']}, serial {mm['rank_by_module']['serial']}); "
                  f"{len(mm['no_effect'])} without effect")
    return 0


def _reachable_grid(machine, workspace: str, n: int):
    """The study grid, refused with one line naming the machine when no pose of it is reachable."""
    from .accuracy import study_grid

    with np.errstate(all="ignore"):  # NaN where a link cannot close: those poses are unreachable
        grid = study_grid(machine, workspace, n)
    if not grid.reachable.any():
        raise HkmuError(machine.source, "workspace", f"no pose of the {workspace} grid is reachable "
                                                     "(check the strokes, link lengths and joint limits)")
    return grid


def _machine_with_tolerances(args):
    from .machine import load_tolerances

    machine = load_machine(args.machine)
    if getattr(args, "tolerances", None):
        machine = load_tolerances(machine, args.tolerances)
    return machine


def cmd_accuracy(args) -> int:
    from .accuracy import accuracy_study
    from .errors import ErrorModel
    from .plots import plot_accuracy_maps, plot_contributions

    check_range(args.grid, "--grid", 2, MAX_GRID)
    check_range(args.samples, "--samples", 1, MAX_SAMPLES, hint="--method exact gives exact statistics without "
                                                                "sampling")
    check_range(args.chunk, "--chunk", 1, MAX_CHUNK)
    _tool_offset(args.tool_offset)
    if args.method == "mc":
        _check_mc_work(3 * args.grid**2, args.samples, f"--grid {args.grid}")
    out_dir = _out_dir(args.out, f"hkmu-out/accuracy-{args.workspace}")
    ws = args.workspace
    check_output_dir(out_dir, "--out", [f"{ws}_{name}" for name in ("cei_maps.png", "contributions.png", "grid.csv",
                                                                   "summary.json")])
    machine = _machine_with_tolerances(args)
    model = ErrorModel(machine, closure=args.closure, tool_offset=args.tool_offset)
    grid = _reachable_grid(machine, args.workspace, args.grid)
    with progress_bar(f"{args.workspace} workspace, {args.method}", enabled=not args.quiet) as update, \
            singular_as_error(machine.source, f"{args.workspace} grid"):
        result = accuracy_study(model, args.workspace, method=args.method, samples=args.samples, seed=args.seed,
                                n=args.grid, chunk=args.chunk, progress=update, grid=grid)
    summary = result.summary()
    files = {} if args.no_plot else {
        "maps": plot_accuracy_maps(result, out_dir / f"{args.workspace}_cei_maps.png"),
        "contributions": plot_contributions(result, out_dir / f"{args.workspace}_contributions.png"),
    }
    files["csv"] = write_csv(out_dir / f"{args.workspace}_grid.csv", *accuracy_table(result))
    summary["files"] = {k: str(v) for k, v in files.items()}
    write_json(out_dir / f"{args.workspace}_summary.json", summary)
    if args.json:
        _print_json(summary)
        return 0
    from rich.table import Table

    ref = summary["paper"]
    t = Table(title=f"Composite error indices, {args.workspace} workspace ({args.method}"
                    + (f", {args.samples:,} machines" if args.method == "mc" else "") + "): per-pose mean, "
                    "average and maximum over the grid")
    for col in ("plane z0 (m)", "sigma_T avg (um)", "sigma_T max (um)", "sigma_R avg (deg)", "sigma_R max (deg)"):
        t.add_column(col, justify="right")
    for z, b in summary["planes"].items():
        if b["sigma_T_um"] is None:
            t.add_row(z, "-", "-", "-", "-")
            continue
        t.add_row(z, f"{b['sigma_T_um']['mean']:.1f}", f"{b['sigma_T_um']['max']:.1f}",
                  f"{b['sigma_R_deg']['mean']:.4f}", f"{b['sigma_R_deg']['max']:.4f}")
    t.add_row("all", f"{summary['sigma_T_um']['mean']:.1f}", f"{summary['sigma_T_um']['max']:.1f}",
              f"{summary['sigma_R_deg']['mean']:.4f}", f"{summary['sigma_R_deg']['max']:.4f}", style="bold")
    t.add_row("paper", f"{ref['sigma_T_um']['mean']:g}", f"{ref['sigma_T_um']['max']:g}",
              f"{ref['sigma_R_deg']['mean']:g}", f"{ref['sigma_R_deg']['max']:g}", style="dim")
    con = _stdout_console()
    con.print(t)
    c = summary["contributions"]
    con.print(f"Share of E sigma_T^2: parallel module {100 * c['parallel']:.1f}%, serial {100 * c['serial']:.1f}%; "
              f"of E sigma_R^2: parallel {100 * c['sigma_R']['parallel']:.1f}%")
    con.print("Largest contributors to sigma_T: " + ", ".join(f"{n} {100 * v:.1f}%" for n, v in c["top"][:6]))
    con.print(f"{summary['masked']} of {summary['masked'] + summary['evaluated']} grid poses are unreachable "
              "(masked).  Files: " + _m(", ".join(summary["files"].values())))
    return 0


def _write_identification(out_dir: Path, method: str, out: dict, tables: dict | None) -> None:
    """``identify --out/--tables`` files (the same tables as the report's); adds ``out["tables"]``
    (the paths) when there are tables."""
    write_json(out_dir / f"identify_{method}.json", out)
    if "paper_comparison" in out:
        write_csv(out_dir / f"identify_{method}_vs_paper.csv", PAPER_COMPARISON_HEADER,
                  paper_comparison_rows(out["paper_comparison"]))
    if tables is not None:
        out["tables"] = {k: str(write_csv(out_dir / f"table_{k}.csv", *correction_table({k: tables[k]})))
                         for k in tables}
        out["tables"]["markdown"] = str(write_text(out_dir / "tables_V_VII.md", tables_markdown(tables)))


def cmd_identify(args) -> int:
    from .errors import ErrorModel
    from .identification import (
        compare_with_paper,
        correction_tables,
        identify,
        modified_projection_method,
        sample_poses,
    )

    out_dir = _out_dir(args.out, "hkmu-out/identify")
    if args.out or args.tables:
        check_output_dir(out_dir, "--out")
    machine = _machine_with_tolerances(args)
    model = ErrorModel(machine, closure=args.closure)
    with np.errstate(all="ignore"):  # NaN where a link cannot close: those poses are not sampled
        poses = sample_poses(machine)
    if not len(poses):
        raise HkmuError(machine.source, "workspace", "no pose of the orientation or position grid is reachable "
                                                     "(check the strokes, link lengths and joint limits)")
    with progress_bar(f"identification ({args.method})", enabled=not args.quiet) as update, \
            singular_as_error(machine.source, "identification poses"):
        update(0, 2)
        result = identify(model, args.method, poses=poses, parallel_rule=args.parallel_rule)
        update(1, 2)
        out = result.to_dict()
        if args.method in ("projection", "modified"):
            out["paper_comparison"] = (compare_with_paper(model, result) if machine.reference_dimensions() is not None
                                       else None)  # the paper's lists name its 2PRU-PRS unit's errors
        tables = None
        if args.tables:
            mod = result if args.method == "modified" else modified_projection_method(
                model, poses, parallel_rule=args.parallel_rule)
            tables = correction_tables(model, mod)
        update(2, 2)
    out["zero_offsets"] = {"compensable": [e.name for e in model.errors if e.kind == "zero_offset"],
                           "note": "actuator zero offsets are compensable by calibration by definition"}
    if args.out or args.tables:
        _write_identification(out_dir, args.method, out, tables)
    if args.json:
        _print_json(out)
        return 0
    con = _stdout_console()
    c = out["counts"]
    con.print(f"[bold]{args.method}[/bold] ({model.closure} closure, {out.get('n_poses', '?')} sampled poses): "
              f"{c['compensable']} compensable, {c['noncompensable']} noncompensable source errors")
    _print_paper_comparison(con, out)
    _print_method_details(con, args.method, out)
    if tables is not None:
        con.print("Tables V-VII analogues: " + _m(out["tables"]["markdown"]))
    return 0


def _print_method_details(con, method: str, out: dict) -> None:
    if method == "modified":
        tr = out["transformable"]
        con.print(f"Transformable ({len(tr)}, rule for limb errors: {out['parallel_rule']}): " + ", ".join(
            f"{k} via {v['via']}" + (f" with {v['partner']} -> {v['combined_noncompensable']}" if v["via"] == "partner"
                                     else "") for k, v in tr.items()))
    if method == "machine":
        c = out["counts"]
        con.print(f"Compensable to first order with the five actuators and the spindle roll: {c['compensable']} "
                  f"(without straining the head: {len(out['compensable_without_strain'])}).")
        con.print(f"Strain the overconstrained head ({len(out['strain_inducing'])}): "
                  + ", ".join(out["strain_inducing"]))
        con.print(f"No first-order effect ({len(out['no_effect'])}); not identifiable one by one from terminal "
                  f"measurements: {len(out['not_identifiable'])}")
        worst = sorted(out["stroke_limited"].items(), key=lambda kv: -kv[1])[:5]
        con.print("Largest share of sampled poses where a tolerance-sized correction runs out of stroke: "
                  + ", ".join(f"{k} {100 * v:.0f}%" for k, v in worst))


def cmd_reproduce(args) -> int:
    from .report import StudySettings

    if args.samples is not None:
        check_range(args.samples, "--samples", 1, MAX_SAMPLES)
    if args.processes is not None:
        check_range(args.processes, "--processes", 0, MAX_PROCESSES)
    else:
        args.processes = default_processes()  # checks HKMU_PROCESSES before any work
    settings = StudySettings.quick(args.samples) if args.quick else StudySettings(
        **({"samples": args.samples} if args.samples else {}))
    settings.seed = args.seed
    out_dir = check_report_dir(_out_dir(args.out, "hkmu-out/reproduce"), "--out")
    machine = load_machine(args.machine)
    for n in sorted({settings.grid, settings.identification_grid}):  # the study needs both grids
        for ws in ("orientation", "position"):
            _reachable_grid(machine, ws, n)
    with singular_as_error(machine.source, "study poses"):
        summary = _reproduce(args, machine, out_dir, settings)
    return _print_reproduce_summary(args, summary, out_dir)


def _reproduce(args, machine, out_dir: Path, settings) -> dict:
    from .report import STAGES, reproduce  # here: the report imports every stage's module and the plots

    if args.quiet:
        return reproduce(machine, out_dir, settings, processes=args.processes)
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(TextColumn("[bold]{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                  TimeElapsedColumn(), console=_stderr_console(), transient=True) as prog:
        task = prog.add_task("study", total=len(STAGES) + 1)

        def update(name, k, n):
            prog.update(task, completed=k, total=n, description=f"stage: {name}")

        return reproduce(machine, out_dir, settings, progress=update, processes=args.processes)


def _print_reproduce_summary(args, summary: dict, out_dir: Path) -> int:
    if args.json:
        _print_json(summary)
        return 0
    out = _stdout_console()
    comp = summary["compensation"]
    out.print(f"[bold]Study written to {_m(out_dir)}/report.html[/bold] (and report.md, figures/, tables/, "
              "summary.json)")
    acc = summary["accuracy"]
    for ws in ("orientation", "position"):
        sm = acc[ws]["mc"]
        out.print(f"{ws:11s}: sigma_T {sm['sigma_T_um']['mean']:.1f} / {sm['sigma_T_um']['max']:.1f} um, sigma_R "
                  f"{sm['sigma_R_deg']['mean']:.4f} / {sm['sigma_R_deg']['max']:.4f} deg (mean / max; paper "
                  f"{sm['paper']['sigma_T_um']['mean']} / {sm['paper']['sigma_T_um']['max']} um, "
                  f"{sm['paper']['sigma_R_deg']['mean']} / {sm['paper']['sigma_R_deg']['max']} deg)")
    c = summary["counts"]
    pp, pm = c["paper_projection"], c["paper_modified"]
    out.print(f"identification (compensable / noncompensable): projection {c['projection']['compensable']} / "
              f"{c['projection']['noncompensable']} (paper {pp['compensable']} / {pp['noncompensable']}), modified "
              f"{c['modified']['compensable']} / {c['modified']['noncompensable']} (paper {pm['compensable']} / "
              f"{pm['noncompensable']}), whole machine {c['machine']['compensable']} / "
              f"{c['machine']['noncompensable']}")
    for m in ("none", "projection", "modified", "machine"):
        o = comp[m]["orientation"]
        out.print(f"compensation {m:10s}: orientation sigma_T {o['sigma_T_um']['mean']:.2f} / "
                  f"{o['sigma_T_um']['max']:.2f} um")
    for line in _newer_stages_lines(summary):
        out.print(line)
    out.print("timings (s): " + ", ".join(f"{k} {v:.1f}" for k, v in summary["timings_s"].items()))
    return 0


def _newer_stages_lines(summary: dict) -> list[str]:
    """One line each for the corrected motion, calibration and tolerance stages of a summary."""
    lines = []
    if "correction" in summary:
        w = summary["correction"]["workspaces"]["orientation"]["tool_point_um"]
        lines.append(f"corrected motion: drawn machine's tool point {w['before']['mean']:.1f} um (mean, orientation "
                     f"grid) before, {w['after']['max']:.2g} um (max) after hkmu correct")
    if "calibration" in summary:
        cal = summary["calibration"]
        main_case, met = cal["cases"][0], sum(t["met"] for t in cal["targets"])
        lines.append(f"calibration: median tool-point error {main_case['tool_before_um']['median']:.1f} um before, "
                     f"{main_case['tool_after_um']['median']:.2f} um after ({main_case['machines']} machines); "
                     f"{met} of {len(cal['targets'])} targets met")
    alloc = summary.get("tolerances", {}).get("allocation")
    if alloc:
        uniform = "-" if alloc["uniform_cost"] is None else f"{alloc['uniform_cost']:.1f}"
        lines.append(f"tolerance allocation: cost {alloc['cost']:.1f} against {uniform} for "
                     "uniform scaling" if alloc["feasible"] else "tolerance allocation: the spec cannot be met")
    return lines


def cmd_compensate(args) -> int:
    from .compensation import compensation_study
    from .errors import ErrorModel
    from .identification import modified_projection_method, projection_method

    check_range(args.samples, "--samples", 1, MAX_SAMPLES)
    check_range(args.grid, "--grid", 2, MAX_COMPENSATION_GRID)
    if args.method == "mc":
        _check_mc_work(4 * 3 * args.grid**2, args.samples, f"four methods on --grid {args.grid}")
    machine = _machine_with_tolerances(args)
    model = ErrorModel(machine)
    _reachable_grid(machine, args.workspace, args.grid)
    with progress_bar(f"compensation, {args.workspace} workspace", enabled=not args.quiet) as update, \
            singular_as_error(machine.source, f"{args.workspace} grid"):
        proj = projection_method(model)
        ident = {"projection": proj, "modified": modified_projection_method(model, projection=proj,
                                                                            parallel_rule=args.parallel_rule)}
        res = compensation_study(model, ident, args.workspace, method=args.method, samples=args.samples,
                                 seed=args.seed, n=args.grid, zero_offsets=not args.no_zero_offsets, progress=update)
    tab = res.table()
    out = {"workspace": args.workspace, "method": args.method, "samples": res.samples, "seed": args.seed,
           "parallel_rule": args.parallel_rule, "zero_offsets_compensated": not args.no_zero_offsets, "methods": tab}
    if args.json:
        _print_json(out)
        return 0
    from rich.table import Table

    t = Table(title=f"Residual after compensation, {args.workspace} workspace ({args.method})")
    for col in ("method", "sigma_T avg (um)", "sigma_T max (um)", "sigma_R avg (deg)", "sigma_R max (deg)",
                "T avg vs projection", "stroke-limited poses"):
        t.add_column(col, justify="right")
    for m, row in tab.items():
        imp = row["sigma_T_um"].get("improvement_over_projection_mean_pct")
        t.add_row(m, f"{row['sigma_T_um']['mean']:.2f}", f"{row['sigma_T_um']['max']:.2f}",
                  f"{row['sigma_R_deg']['mean']:.5f}", f"{row['sigma_R_deg']['max']:.5f}",
                  "-" if imp is None else f"{imp:.1f}%", str(row["stroke_limited_poses"]))
    _stdout_console().print(t)
    return 0


# ---------------------------------------------------------------------------------------
# parser
# ---------------------------------------------------------------------------------------


def _seed(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer in [0, 2^63), got {text[:40]!r}") from None
    if not 0 <= v <= MAX_SEED:
        raise argparse.ArgumentTypeError(f"must be an integer in [0, 2^63), got {v:.3g}")
    return v


class OneLineParser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose usage errors are one line, ``hkmu: error: <argument>: <message>``
    (exit 2); ``--help`` still prints the usage."""

    def error(self, message: str):
        self.exit(EXIT_USAGE, f"hkmu: error: {usage_message(message)} (see {self.prog} --help)\n")


def usage_message(message: str) -> str:
    """argparse's message as ``<argument>: <what is wrong>``."""
    if message.startswith("argument "):
        arg, _, rest = message[len("argument "):].partition(": ")
        return one_line(f"{arg.split('/')[0]}: {rest}")
    for prefix, what in (("the following arguments are required: ", "required"),
                         ("unrecognized arguments: ", "unrecognized argument")):
        if message.startswith(prefix):
            return one_line(f"{message[len(prefix):]}: {what}")
    return one_line(message)


def _late_bound(func):
    """``func`` looked up by name in its module when the command runs, so that the parser, built once
    per process (:func:`build_parser`), calls what the module holds then."""
    module, name = func.__module__, func.__name__

    def command(args):
        return getattr(sys.modules[module], name)(args)

    return command


@functools.cache
def build_parser() -> argparse.ArgumentParser:
    """The command-line parser, built once per process (5 ms): parsing leaves it unchanged."""
    parser = OneLineParser(
        prog="hkmu",
        description="Geometric accuracy of serial-parallel hybrid kinematic machining units "
                    "(the paper's 2PRU-PRS + XY unit is shipped as the default machine).",
    )
    parser.add_argument("--version", action="version", version=f"hkmu {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    def add(name, func, help_text):
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.add_argument("machine", nargs="?", default=None, metavar="MACHINE",
                       help="machine file (TOML); default: the shipped reference machine")
        p.add_argument("--json", action="store_true", help="print JSON on stdout")
        p.set_defaults(func=_late_bound(func))
        return p

    p = sub.add_parser("machines", help="the shipped machines (each name works where a machine file is taken)",
                       description="the shipped machines (each name works where a machine file is taken)")
    p.add_argument("--json", action="store_true", help="print JSON on stdout")
    p.set_defaults(func=_late_bound(cmd_machines))
    _add_geometry_commands(add)
    _add_accuracy_commands(add)
    _add_identification_commands(add)
    for module in COMMAND_MODULES:
        importlib.import_module(f".{module}", __package__).register(add)
    return parser


def _add_geometry_commands(add) -> None:
    """``info``, ``ik``, ``workspace``, ``errors``, ``model``."""
    add("info", cmd_info, "summary of the machine's parameters")
    p = add("ik", cmd_ik, "inverse kinematics d1..d5 of one pose")
    p.add_argument("--pose", required=True,
                   help="psi,theta,x,y,z in the worktable frame (deg, deg, m, m, m), e.g. 10,20,0.05,0.07,0.26")
    p = add("workspace", cmd_workspace, "reachable workspace: ranges of psi, theta, x, y, z and a figure")
    p.add_argument("--out", help="output folder for the figure (default: ./hkmu-out)")
    p.add_argument("--step-deg", type=float, default=1.0,
                   help=f"grid step of psi and theta, deg (default 1; at most {MAX_STEP_DEG:g})")
    p.add_argument("--step-m", type=float, default=0.02,
                   help=f"grid step of z0, m (default 0.02; at most {MAX_STEP_M:g}); the grid is at most "
                        "20,000,000 poses")
    p.add_argument("--no-plot", action="store_true", help="do not write the figure")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add("errors", cmd_errors, "list the source errors and zero offsets with their meaning")
    p = add("model", cmd_model, "the error mapping J (6 x 94) at one pose")
    p.add_argument("--pose", required=True, help="psi,theta,x,y,z (deg, deg, m, m, m)")
    p.add_argument("--closure", choices=("paper", "lstsq"), default="paper",
                   help="overconstraint: paper (one constraint force per limb) or lstsq (all, least squares)")
    p.add_argument("--tool-offset", type=float, default=None,
                   help=f"tool point below O' along the spindle, m (0..{MAX_COORDINATE_M:g})")
    p.add_argument("--save", help="also write J to FILE (.npy, .csv or .mat; an existing file is replaced)")
    p.add_argument("--allow-unreachable", action="store_true", help="compute even outside the workspace")


def _add_accuracy_commands(add) -> None:
    """``validate``, ``accuracy``."""
    p = add("validate", cmd_validate, "check the linear error model against the exact nonlinear model")
    p.add_argument("--poses", type=int, default=12, help=f"random reachable poses (default 12; 1..{MAX_POSES})")
    p.add_argument("--closure", choices=("paper", "lstsq"), default="paper",
                   help="overconstraint model checked (each has its exact counterpart)")
    p.add_argument("--seed", type=_seed, default=0)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p = add("accuracy", cmd_accuracy, "composite error indices over the orientation or position workspace")
    p.add_argument("--workspace", choices=("orientation", "position"), required=True)
    p.add_argument("--method", choices=("mc", "exact"), default="mc",
                   help="mc: Monte Carlo over built machines; exact: Gaussian statistics without sampling")
    p.add_argument("--samples", type=int, default=100_000,
                   help=f"Monte Carlo machines (default 100000; 1..{MAX_SAMPLES:,}, and 3 x grid^2 x samples "
                        f"<= {MAX_MC_WORK:.0e})")
    p.add_argument("--grid", type=int, default=21, help=f"points per axis of each plane (default 21; 2..{MAX_GRID})")
    p.add_argument("--seed", type=_seed, default=0, help="Monte Carlo seed (default 0)")
    p.add_argument("--chunk", type=int, default=32,
                   help=f"poses per matrix product (default 32; 1..{MAX_CHUNK}; results do not depend on it)")
    p.add_argument("--tolerances", help="TOML ([tolerances] table) or CSV (name,tolerance) overriding the machine's")
    p.add_argument("--closure", choices=("paper", "lstsq"), default="paper")
    p.add_argument("--tool-offset", type=float, default=None,
                   help=f"tool point below O' along the spindle, m (0..{MAX_COORDINATE_M:g})")
    p.add_argument("--out", help="output folder (default ./hkmu-out/accuracy-WORKSPACE)")
    p.add_argument("--no-plot", action="store_true", help="do not write the figures (CSV and JSON only)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _add_identification_commands(add) -> None:
    """``identify``, ``compensate``, ``reproduce``."""
    p = add("identify", cmd_identify, "sort the source errors into compensable and noncompensable ones")
    p.add_argument("--method", choices=("projection", "modified", "machine"), default="modified")
    p.add_argument("--parallel-rule", choices=("gantries", "actuators"), default="gantries",
                   help="modified method: a single limb error is transformable along the gantries' driving "
                        "directions (default) or along all five actuators'")
    p.add_argument("--closure", choices=("paper", "lstsq"), default="paper")
    p.add_argument("--tables", action="store_true", help="write the Tables V-VII analogues (CSV and Markdown)")
    p.add_argument("--tolerances", help="TOML or CSV tolerance file overriding the machine's")
    p.add_argument("--out",
                   help="output folder (default ./hkmu-out/identify); files are written with --out or --tables")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p = add("compensate", cmd_compensate, "residual errors after compensating each method's compensable set")
    p.add_argument("--workspace", choices=("orientation", "position"), required=True)
    p.add_argument("--method", choices=("mc", "exact"), default="mc")
    p.add_argument("--samples", type=int, default=100_000,
                   help=f"Monte Carlo machines (default 100000; 1..{MAX_SAMPLES:,}, and 4 x 3 x grid^2 x samples "
                        f"<= {MAX_MC_WORK:.0e})")
    p.add_argument("--grid", type=int, default=21,
                   help=f"points per axis of each plane (default 21; 2..{MAX_COMPENSATION_GRID})")
    p.add_argument("--seed", type=_seed, default=0)
    p.add_argument("--parallel-rule", choices=("gantries", "actuators"), default="gantries")
    p.add_argument("--no-zero-offsets", action="store_true", help="do not count the zero offsets as calibrated")
    p.add_argument("--tolerances", help="TOML or CSV tolerance file overriding the machine's")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p = add("reproduce", cmd_reproduce, "the whole study of the paper into one report (HTML, Markdown, PNG, CSV, JSON)")
    p.add_argument("--out", help="output folder (default ./hkmu-out/reproduce): new, empty or a previous report, "
                                 "which is replaced when the study is complete")
    p.add_argument("--samples", type=int, default=None,
                   help=f"Monte Carlo machines (default 100000; quick 10000; 1..{MAX_SAMPLES:,})")
    p.add_argument("--seed", type=_seed, default=0)
    p.add_argument("--quick", action="store_true", help="coarse grids and 10^4 samples (seconds)")
    p.add_argument("--quiet", action="store_true", help="no progress display")
    p.add_argument("--processes", type=int, default=None, metavar="N",
                   help="child processes drawing the figures while the study goes on, besides one per stage that "
                        "needs nothing from the others (default: $HKMU_PROCESSES, else one per usable core, on "
                        f"Linux; 0 does everything in this process; 0..{MAX_PROCESSES})")

COMMAND_MODULES: tuple[str, ...] = ("cli_built", "cli_calibrate", "cli_tolerances")
"""Modules of ``hkmu`` that add commands: each has ``register(add)``, where
``add(name, func, help) -> argparse.ArgumentParser`` creates a command that takes the optional
MACHINE and ``--json`` (see :func:`build_parser`)."""


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised like Ctrl-C so that temporary files are removed on the way out."""


@contextlib.contextmanager
def _terminate_as_interrupt():
    """While a command runs in the main thread, SIGTERM unwinds the stack like Ctrl-C."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise Terminated()

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _quiet_broken_pipe() -> None:
    """After the reader of stdout went away (``| head``), keep Python's exit flush silent."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError, AttributeError):  # stdout is not a real file (tests)
        pass


def main(argv: list[str] | None = None) -> int:
    """Run one command; returns the exit code: 0, 2 for bad input (one line on stderr), 130 after
    Ctrl-C (143 after SIGTERM).  Genuine bugs keep their traceback."""
    try:
        with _terminate_as_interrupt():
            return _run(list(sys.argv[1:] if argv is None else argv))
    except HkmuError as exc:
        print(f"hkmu: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt as exc:
        terminated = isinstance(exc, Terminated)
        print(f"hkmu: {'terminated' if terminated else 'interrupted'}", file=sys.stderr)
        return EXIT_TERMINATED if terminated else EXIT_INTERRUPTED
    except BrokenPipeError:  # e.g. piped into head
        _quiet_broken_pipe()
        return 0


def _run(argv: list[str]) -> int:
    parser = build_parser()
    args = parser.parse_args(_join_negative_values(argv))  # usage errors: one line, SystemExit(2)
    if args.command is None:
        names = ", ".join(parser._subparsers._group_actions[0].choices)  # argparse has no public API for it
        raise UsageError("COMMAND", f"missing; one of {names} (see hkmu --help)")
    return int(args.func(args) or 0)


def run() -> None:
    """The ``hkmu`` command (and ``python -m hkmu.cli``): :func:`main`'s code as the process's exit code.

    After Ctrl-C or SIGTERM (the message printed, temporary files and child processes gone) the
    process leaves by ``os._exit`` once its streams are flushed: when the interruption came while
    scipy's modules were loading inside a study, CPython 3.11 went on to end the process by SIGINT
    (exit -2) instead of the 130 that :func:`main` returned (tests/test_robustness.py, the signal
    tests, with a second process competing for the cores).
    """
    code = main()
    if code in (EXIT_INTERRUPTED, EXIT_TERMINATED):
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(Exception):  # a closed or broken stream: leave anyway
                stream.flush()
        os._exit(code)
    sys.exit(code)


if __name__ == "__main__":
    run()
