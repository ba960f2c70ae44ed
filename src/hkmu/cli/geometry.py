"""The machine and its geometry: ``machines``, ``info``, ``ik``, ``workspace``, ``errors``, ``model``.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from hkmu.cli.common import (
    MAX_STEP_DEG,
    MAX_STEP_M,
    SINGULAR_CONDITION,
    _finite_or_none,
    _m,
    _out_dir,
    _print_json,
    _stdout_console,
    _tool_offset,
    check_cl_sense,
    check_range,
    condition_at,
    load_machine,
    parse_pose,
    progress_bar,
)
from hkmu.core.exceptions import HkmuError, UsageError
from hkmu.core.files import (
    MATRIX_SUFFIXES,
    check_output_dir,
    check_output_file,
    save_matrix,
)
from hkmu.core.limits import MAX_COORDINATE_M


def cmd_machines(args) -> int:
    from hkmu.geometry.machine_file import shipped_machines
    from hkmu.head.mobility import released_couples

    rows: list[dict[str, Any]] = []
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


def _actual_errors(machine, lines: bool = False):
    """A built machine's errors described (or its lines for the table); ``None`` / ``[]`` for a nominal
    one, without importing the calibration layer (``hkmu info`` starts fast)."""
    if "actual_errors" not in machine.raw:
        return [] if lines else None
    from hkmu.calibration.built import actual_errors_lines, describe_machine

    return actual_errors_lines(machine) if lines else describe_machine(machine)


def cmd_info(args) -> int:
    machine = load_machine(args.machine)
    data = machine.to_dict()
    data["actual_errors"] = _actual_errors(machine)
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
    for line in _actual_errors(machine, lines=True):
        con.print(line)
    return 0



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


def _ik_batch(args) -> int:
    """``ik --poses F`` / ``ik --targets F``: the nominal commands of many rows, as ``hkmu correct`` writes them."""
    from hkmu.calibration.measurement import read_targets, write_commands
    from hkmu.calibration.motion import targets_from_cl, targets_from_poses
    from hkmu.geometry.kinematics import explain, inverse_kinematics

    if args.out is None:
        raise UsageError("--out", "--poses and --targets write a commands CSV: give --out FILE.csv")
    source = args.poses or args.targets
    out = check_output_file(args.out, "--out")
    if out.exists() and Path(source).exists() and out.resolve() == Path(source).resolve():
        raise UsageError("--out", f"{args.out}: is the input file; write to another file")
    machine = load_machine(args.machine)
    t = read_targets(source)
    if args.poses is not None and t.kind != "pose":
        raise UsageError("--poses", f"{source}: needs psi_deg,theta_deg,x_m,y_m,z_m (CL rows go to --targets)")
    offset = None if args.offset is None else check_range(args.offset, "--offset", 0.0, MAX_COORDINATE_M, "m")
    if t.kind == "cl":
        check_cl_sense(source, machine, t.cam_axis)
    targets = (targets_from_poses(machine, t.poses, offset) if t.kind == "pose"
               else targets_from_cl(machine, t.point, t.cam_axis, offset))
    N = len(targets)
    d = np.full((N, 5), np.nan)
    reason = ["no nominal pose has this tool point and axis"] * N
    has = np.isfinite(targets.pose).all(axis=-1)
    with np.errstate(all="ignore"):
        if has.any():
            res = inverse_kinematics(machine, targets.pose[has])
            d[has] = res.d
            for j, k in enumerate(np.flatnonzero(has)):
                reason[k] = explain(machine, res, j)
    ok = np.array([r == "" for r in reason])
    extra: dict[str, Any] = {f"nominal_d{k + 1}_m": d[:, k] for k in range(5)}
    extra["residual_m"] = np.where(ok, 0.0, np.nan)
    extra["axis_residual_deg"] = np.where(ok, 0.0, np.nan)
    extra["reachable"] = [str(int(r)) for r in ok]
    extra["reason"] = reason
    lines = [f"hkmu ik: nominal commands for the targets in {source} ({targets.kind}), tool point at "
             f"{targets.offset:g} m from O' along the spindle", "d1_m..d5_m = nominal_*: the nominal inverse "
             "kinematics (what a controller without compensation sends); residual 0: the nominal machine's own"]
    path = write_commands(out, d, extra, [f"machine: {machine.source} ({machine.name})"] + lines)
    if args.json:
        _print_json({"out": str(path), "rows": N, "reachable": int(ok.sum()), "offset_m": targets.offset})
        return 0
    _stdout_console().print(f"{int(ok.sum())} of {N} rows reachable; nominal commands written to {_m(path)}")
    return 0


def cmd_ik(args) -> int:
    from hkmu.geometry.kinematics import explain, inverse_kinematics

    if args.pose is None:
        return _ik_batch(args)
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
        angles: dict[str, list[float | None]] | list[dict]
        if machine.classic:
            angles = {k: [_finite_or_none(math.degrees(x)) if math.isfinite(x) else None for x in v]
                      for k, v in res.joint_angles.items()}
        else:  # per limb and joint: deflections from home, prismatic values, cone angles
            from hkmu.head.inverse import joint_report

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
    from hkmu.geometry.workspace import MAX_GRID_POINTS, PAPER_RANGES, scan_size, scan_workspace, summary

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
        from hkmu.io.plots import plot_workspace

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
    from hkmu.model.errors import error_directions, rule_differences, source_errors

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
    from hkmu.geometry.kinematics import explain, inverse_kinematics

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
    from hkmu.model.errors import ErrorModel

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


def register(add) -> None:
    """``machines``, ``info``, ``ik``, ``workspace``, ``errors``, ``model``."""
    add("machines", cmd_machines, "the shipped machines (each name works where a machine file is taken)",
        machine=False)
    add("info", cmd_info, "summary of the machine's parameters")
    p = add("ik", cmd_ik, "inverse kinematics d1..d5 of one pose, or the nominal commands of a CSV of poses or targets")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--pose", help="psi,theta,x,y,z in the worktable frame (deg, deg, m, m, m), e.g. "
                                  "10,20,0.05,0.07,0.26")
    g.add_argument("--poses", help="CSV of nominal poses psi_deg,theta_deg,x_m,y_m,z_m (needs --out)")
    g.add_argument("--targets", help="CSV of targets as hkmu correct reads them: poses or CL x_m,y_m,z_m,i,j,k "
                                     "(needs --out)")
    p.add_argument("--offset", type=float, default=None,
                   help="CL targets: tool point at this distance from O' along the spindle, m (default: the "
                        "machine's tool offset)")
    p.add_argument("--out", help="commands CSV for --poses / --targets (the columns hkmu correct writes)")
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
