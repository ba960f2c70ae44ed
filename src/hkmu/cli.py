"""Command line interface: ``hkmu <command> [MACHINE] [options]``.

Every command reads the shipped reference machine unless a machine file is given.
Angles on the command line are degrees, lengths metres.  ``--json`` prints one JSON
document on stdout (progress and warnings go to stderr).  Bad input (a machine file, a
pose, an option value) prints one line ``hkmu: error: ...`` and exits with code 2,
without writing any output file.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import json
import math
import sys
from pathlib import Path

import numpy as np

from . import __version__
from .accuracy import MAX_SAMPLES
from .exceptions import HkmuError
from .machine import load_machine
from .report import accuracy_csv, jsonable, tables_csv, tables_markdown

EXIT_USAGE = 2


class UsageError(HkmuError):
    """Bad input from the command line; printed as one line, exit code 2."""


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
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 5:
        raise UsageError(f"--pose: expected 5 comma-separated numbers psi,theta,x,y,z (deg, deg, m, m, m), "
                         f"got {text!r}")
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        raise UsageError(f"--pose: not a number in {text!r} (expected psi,theta,x,y,z)") from None
    if not all(math.isfinite(v) for v in vals):
        raise UsageError(f"--pose: values must be finite, got {text!r}")
    if abs(vals[0]) >= 90 or abs(vals[1]) >= 90:
        raise UsageError(f"--pose: |psi| and |theta| must be below 90 deg, got psi={vals[0]:g}, theta={vals[1]:g}")
    return np.array([math.radians(vals[0]), math.radians(vals[1]), vals[2], vals[3], vals[4]])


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


def _print_json(obj) -> None:
    sys.stdout.write(json.dumps(obj, indent=2, allow_nan=False, default=jsonable) + "\n")


def _finite_or_none(x):
    x = float(x)
    return x if math.isfinite(x) else None


def _out_dir(path: str | None, default: str) -> Path:
    return Path(path) if path else Path(default)


# ---------------------------------------------------------------------------------------
# commands
# ---------------------------------------------------------------------------------------


def cmd_info(args) -> int:
    machine = load_machine(args.machine)
    data = machine.to_dict()
    if args.json:
        _print_json(data)
        return 0
    from rich.table import Table

    con = _stdout_console()
    con.print(f"[bold]{machine.name}[/bold]  ({machine.source})")
    if machine.notes:
        con.print(machine.notes)
    t = Table(title="Parallel limbs (fixed frame, m)")
    for col in ("limb", "joints", "A_i (m)", "B_i platform (m)", "slider", "R axis", "link a (m)", "stroke (m)"):
        t.add_column(col)
    for lb in machine.limbs:
        t.add_row(lb.name, lb.joints, _vec(lb.base_point), _vec(lb.platform_point), _vec(lb.slider_axis),
                  _vec(lb.revolute_axis), f"{lb.link_length:.4f}", f"[{lb.stroke[0]:g}, {lb.stroke[1]:g}]")
    con.print(t)
    t = Table(title="Serial module (ISO 841: +d moves the tool along +direction, the table by -d)")
    for col in ("axis", "direction", "point (m)", "stroke (m)"):
        t.add_column(col)
    for a in machine.serial_axes:
        t.add_row(a.name, _vec(a.direction), _vec(a.point), f"[{a.stroke[0]:g}, {a.stroke[1]:g}]")
    con.print(t)
    jl = data["joint_limits"]
    con.print(f"Joint limits (deg, from home): R {jl['revolute_deg']:g}, U {jl['universal_deg']}, "
              f"S {jl['spherical_deg']:g};  base height {machine.base_height:g} m;  "
              f"tool offset {machine.tool_offset:g} m")
    if "derived" in data:
        d = data["derived"]
        con.print(f"Paper layout: r_a = {d['r_a_m']:g} m, r_b = {d['r_b_m']:g} m, a = {d['a_m']:g} m")
    return 0


def _vec(v) -> str:
    return "(" + ", ".join(f"{x:g}" for x in np.asarray(v)) + ")"


def cmd_ik(args) -> int:
    from .kinematics import explain, inverse_kinematics

    machine = load_machine(args.machine)
    pose = parse_pose(args.pose)
    res = inverse_kinematics(machine, pose)
    reachable = bool(res.reachable)
    reason = explain(machine, res)
    d = [_finite_or_none(v) for v in res.d]
    cond = None
    if all(v is not None for v in d):
        from .errors import ErrorModel

        cond = float(ErrorModel(machine).from_state(res).condition)
    near_singular = cond is not None and cond > SINGULAR_CONDITION
    if args.json:
        angles = {k: [_finite_or_none(math.degrees(x)) if math.isfinite(x) else None for x in v]
                  for k, v in res.joint_angles.items()}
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
            "condition_number": cond, "near_singular": near_singular,
        })
        return 0
    con = _stdout_console()
    con.print("Actuator values (m): " + ", ".join(
        f"{n} = {v:.6f}" if v is not None else f"{n} = n/a" for n, v in zip(machine.actuator_names, d)))
    if reachable:
        con.print("[green]reachable[/green]")
    else:
        con.print(f"[red]not reachable:[/red] {reason}")
    if cond is not None:
        con.print(f"condition number of J_e: {cond:.3g}" + (" [red](near a singularity)[/red]" if near_singular else ""))
    return 0


def cmd_workspace(args) -> int:
    from .workspace import PAPER_RANGES, scan_workspace, summary

    machine = load_machine(args.machine)
    if args.step_deg <= 0 or args.step_m <= 0:
        raise UsageError("--step-deg and --step-m must be > 0")
    with progress_bar("workspace grid", enabled=not args.quiet) as update:
        scan = scan_workspace(machine, step_deg=args.step_deg, step_m=args.step_m, progress=update)
    if not scan.reachable.any():
        raise UsageError(f"{machine.source}: no reachable pose on the scanned grid")
    out = summary(machine, scan)
    if not args.no_plot:
        from .plots import plot_workspace

        out_dir = _out_dir(args.out, "hkmu-out")
        out["figure"] = str(plot_workspace(machine, scan, out_dir / "workspace.png"))
    if args.json:
        _print_json(out)
        return 0
    from rich.table import Table

    t = Table(title=f"Reachable workspace of {machine.name}")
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
        con.print(f"Figure: {out['figure']}")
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

    t = Table(title=f"Source errors and zero offsets of {machine.name} (directions: fixed frame, home pose)")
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


def _model_poses(args, machine):
    from .kinematics import explain, inverse_kinematics

    pose = parse_pose(args.pose)
    res = inverse_kinematics(machine, pose)
    if not bool(res.reachable) and not args.allow_unreachable:
        raise UsageError(f"--pose {args.pose}: outside the workspace ({explain(machine, res)}); "
                         "use --allow-unreachable to compute anyway")
    return pose, res


def cmd_model(args) -> int:
    from .errors import ErrorModel

    machine = load_machine(args.machine)
    pose, res = _model_poses(args, machine)
    if args.save and Path(args.save).suffix.lower() not in (".npy", ".csv", ".mat"):
        raise UsageError(f"--save: unsupported file type {Path(args.save).suffix!r} (use .npy, .csv or .mat)")
    model = ErrorModel(machine, closure=args.closure, tool_offset=args.tool_offset)
    emap = model(pose)
    J = emap.paper_order()
    cond = float(emap.condition)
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
        _save_matrix(Path(args.save), J, model.names, rows)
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
    con.print(f"condition number of J_e: {cond:.3g}" + (f"; saved to {args.save}" if args.save else ""))
    return 0


SINGULAR_CONDITION = 1e3
"""Condition number of J_e above which a pose is reported as near a singularity."""


def _save_matrix(path: Path, J, names, rows) -> None:
    from .report import atomic_write

    suffix = path.suffix.lower()
    if suffix == ".npy":
        atomic_write(path, lambda f: np.save(f, J), binary=True)
    elif suffix == ".csv":
        lines = ["row," + ",".join(names)] + [r + "," + ",".join(f"{v:.17g}" for v in J[i]) for i, r in enumerate(rows)]
        atomic_write(path, lambda f: f.write("\n".join(lines) + "\n"))
    else:
        from scipy.io import savemat

        atomic_write(path, lambda f: savemat(f, {"J": J, "names": np.array(names, dtype=object),
                                                 "rows": np.array(rows, dtype=object)}), binary=True)


def cmd_validate(args) -> int:
    from .errors import ErrorModel, minimality
    from .validation import random_reachable_poses, tolerance_check, validate

    machine = load_machine(args.machine)
    if args.poses < 1:
        raise UsageError("--poses must be >= 1")
    model = ErrorModel(machine, closure=args.closure)
    poses = random_reachable_poses(machine, args.poses, seed=args.seed)
    with progress_bar("validating against the exact model", enabled=not args.quiet) as update:
        update(0, 3)
        out = validate(model, poses)
        update(1, 3)
        out["tolerance_sized"] = tolerance_check(model, poses, seed=args.seed)
        update(2, 3)
        out["minimality"] = {cl: minimality(ErrorModel(machine, cl), random_reachable_poses(machine, 200, seed=1))
                             for cl in ("paper", "lstsq")}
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
    for s, v in zip(out["sizes"], out["max_rel_disagreement"]):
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
    from .report import atomic_write

    if not 2 <= args.grid <= 401:
        raise UsageError(f"--grid must be in [2, 401], got {args.grid}")
    if not 1 <= args.samples <= MAX_SAMPLES:
        raise UsageError(f"--samples must be in [1, {MAX_SAMPLES}], got {args.samples} "
                         "(--method exact gives exact statistics without sampling)")
    if args.chunk < 1:
        raise UsageError(f"--chunk must be >= 1, got {args.chunk}")
    machine = _machine_with_tolerances(args)
    model = ErrorModel(machine, closure=args.closure, tool_offset=args.tool_offset)
    with progress_bar(f"{args.workspace} workspace, {args.method}", enabled=not args.quiet) as update:
        result = accuracy_study(model, args.workspace, method=args.method, samples=args.samples, seed=args.seed,
                                n=args.grid, chunk=args.chunk, progress=update)
    summary = result.summary()
    out_dir = _out_dir(args.out, f"hkmu-out/accuracy-{args.workspace}")
    files = {
        "maps": plot_accuracy_maps(result, out_dir / f"{args.workspace}_cei_maps.png"),
        "contributions": plot_contributions(result, out_dir / f"{args.workspace}_contributions.png"),
        "csv": atomic_write(out_dir / f"{args.workspace}_grid.csv", lambda f: f.write(accuracy_csv(result))),
    }
    summary["files"] = {k: str(v) for k, v in files.items()}
    atomic_write(out_dir / f"{args.workspace}_summary.json",
                 lambda f: f.write(json.dumps(summary, indent=2, default=jsonable)))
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
              "(masked).  Files: " + ", ".join(summary["files"].values()))
    return 0


def cmd_identify(args) -> int:
    from .errors import ErrorModel
    from .identification import compare_with_paper, correction_tables, identify, modified_projection_method
    from .report import atomic_write

    machine = _machine_with_tolerances(args)
    model = ErrorModel(machine, closure=args.closure)
    with progress_bar(f"identification ({args.method})", enabled=not args.quiet) as update:
        update(0, 2)
        result = identify(model, args.method, parallel_rule=args.parallel_rule)
        update(1, 2)
        out = result.to_dict()
        if args.method in ("projection", "modified"):
            out["paper_comparison"] = compare_with_paper(model, result)
        tables = None
        if args.tables:
            mod = result if args.method == "modified" else modified_projection_method(
                model, parallel_rule=args.parallel_rule)
            tables = correction_tables(model, mod)
        update(2, 2)
    out["zero_offsets"] = {"compensable": [e.name for e in model.errors if e.kind == "zero_offset"],
                           "note": "actuator zero offsets are compensable by calibration by definition"}
    out_dir = _out_dir(args.out, "hkmu-out/identify")
    if args.out or args.tables:
        atomic_write(out_dir / f"identify_{args.method}.json",
                     lambda f: f.write(json.dumps(out, indent=2, default=jsonable)))
        if "paper_comparison" in out:
            rows = out["paper_comparison"]["rows"]
            atomic_write(out_dir / f"identify_{args.method}_vs_paper.csv", lambda f: f.write(
                "name,ours,paper,agree,kind,direction_home,reason\n" + "".join(
                    f"{r['name']},{r['ours']},{r['paper']},{int(r['agree'])},{r['kind']},"
                    f"\"{' '.join(f'{v:g}' for v in r['direction_home'])}\",\"{r['reason']}\"\n" for r in rows)))
    if tables is not None:
        out["tables"] = {k: str(atomic_write(out_dir / f"table_{k}.csv", lambda f, k=k: f.write(
            tables_csv({k: tables[k]})))) for k in tables}
        out["tables"]["markdown"] = str(atomic_write(out_dir / "tables_V_VII.md",
                                                     lambda f: f.write(tables_markdown(tables))))
    if args.json:
        _print_json(out)
        return 0
    con = _stdout_console()
    c = out["counts"]
    con.print(f"[bold]{args.method}[/bold] ({model.closure} closure, {out.get('n_poses', '?')} sampled poses): "
              f"{c['compensable']} compensable, {c['noncompensable']} noncompensable source errors")
    if "paper_comparison" in out:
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
    if args.method == "modified":
        tr = out["transformable"]
        con.print(f"Transformable ({len(tr)}, rule for limb errors: {out['parallel_rule']}): " + ", ".join(
            f"{k} via {v['via']}" + (f" with {v['partner']} -> {v['combined_noncompensable']}" if v["via"] == "partner"
                                     else "") for k, v in tr.items()))
    if args.method == "machine":
        con.print(f"Compensable to first order with the five actuators and the spindle roll: {c['compensable']} "
                  f"(without straining the head: {len(out['compensable_without_strain'])}).")
        con.print(f"Strain the overconstrained head ({len(out['strain_inducing'])}): "
                  + ", ".join(out["strain_inducing"]))
        con.print(f"No first-order effect ({len(out['no_effect'])}); not identifiable one by one from terminal "
                  f"measurements: {len(out['not_identifiable'])}")
        worst = sorted(out["stroke_limited"].items(), key=lambda kv: -kv[1])[:5]
        con.print("Largest share of sampled poses where a tolerance-sized correction runs out of stroke: "
                  + ", ".join(f"{k} {100 * v:.0f}%" for k, v in worst))
    if tables is not None:
        con.print("Tables V-VII analogues: " + out["tables"]["markdown"])
    return 0


def cmd_reproduce(args) -> int:
    from .report import STAGES, StudySettings, reproduce

    if args.samples is not None and not 1 <= args.samples <= MAX_SAMPLES:
        raise UsageError(f"--samples must be in [1, {MAX_SAMPLES}], got {args.samples}")
    settings = StudySettings.quick(args.samples) if args.quick else StudySettings(
        **({"samples": args.samples} if args.samples else {}))
    settings.seed = args.seed
    out_dir = _out_dir(args.out, "hkmu-out/reproduce")
    con = _stderr_console()
    if args.quiet:
        summary = reproduce(args.machine, out_dir, settings)
    else:
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

        with Progress(TextColumn("[bold]{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                      TimeElapsedColumn(), console=con, transient=True) as prog:
            task = prog.add_task("study", total=len(STAGES))

            def update(name, k, n):
                prog.update(task, completed=k, description=f"stage: {name}")

            summary = reproduce(args.machine, out_dir, settings, progress=update)
    if args.json:
        _print_json(summary)
        return 0
    out = _stdout_console()
    comp = summary["compensation"]
    out.print(f"[bold]Study written to {out_dir}/report.html[/bold] (and report.md, figures/, tables/, summary.json)")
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
              f"{pm['noncompensable']}), whole machine {c['machine']['compensable']} / {c['machine']['noncompensable']}")
    for m in ("none", "projection", "modified", "machine"):
        o = comp[m]["orientation"]
        out.print(f"compensation {m:10s}: orientation sigma_T {o['sigma_T_um']['mean']:.2f} / "
                  f"{o['sigma_T_um']['max']:.2f} um")
    out.print("timings (s): " + ", ".join(f"{k} {v:.1f}" for k, v in summary["timings_s"].items()))
    return 0


def cmd_compensate(args) -> int:
    from .compensation import compensation_study
    from .errors import ErrorModel
    from .identification import modified_projection_method, projection_method

    if not 1 <= args.samples <= MAX_SAMPLES:
        raise UsageError(f"--samples must be in [1, {MAX_SAMPLES}], got {args.samples}")
    if not 2 <= args.grid <= 401:
        raise UsageError(f"--grid must be in [2, 401], got {args.grid}")
    machine = _machine_with_tolerances(args)
    model = ErrorModel(machine)
    with progress_bar(f"compensation, {args.workspace} workspace", enabled=not args.quiet) as update:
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
        raise argparse.ArgumentTypeError(f"must be an integer >= 0, got {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be an integer >= 0, got {v}")
    return v


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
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
        p.set_defaults(func=func)
        return p

    add("info", cmd_info, "summary of the machine's parameters")
    p = add("ik", cmd_ik, "inverse kinematics d1..d5 of one pose")
    p.add_argument("--pose", required=True,
                   help="psi,theta,x,y,z in the worktable frame (deg, deg, m, m, m), e.g. 10,20,0.05,0.07,0.26")
    p = add("workspace", cmd_workspace, "reachable workspace: ranges of psi, theta, x, y, z and a figure")
    p.add_argument("--out", help="output folder for the figure (default: ./hkmu-out)")
    p.add_argument("--step-deg", type=float, default=1.0, help="grid step of psi and theta, deg (default 1)")
    p.add_argument("--step-m", type=float, default=0.02, help="grid step of z0, m (default 0.02)")
    p.add_argument("--no-plot", action="store_true", help="do not write the figure")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add("errors", cmd_errors, "list the source errors and zero offsets with their meaning")
    p = add("model", cmd_model, "the error mapping J (6 x 94) at one pose")
    p.add_argument("--pose", required=True, help="psi,theta,x,y,z (deg, deg, m, m, m)")
    p.add_argument("--closure", choices=("paper", "lstsq"), default="paper",
                   help="overconstraint: paper (one constraint force per limb) or lstsq (all, least squares)")
    p.add_argument("--tool-offset", type=float, default=None, help="tool point below O' along the spindle, m")
    p.add_argument("--save", help="also write J to FILE (.npy, .csv or .mat)")
    p.add_argument("--allow-unreachable", action="store_true", help="compute even outside the workspace")
    p = add("validate", cmd_validate, "check the linear error model against the exact nonlinear model")
    p.add_argument("--poses", type=int, default=12, help="random reachable poses (default 12)")
    p.add_argument("--closure", choices=("paper", "lstsq"), default="paper",
                   help="overconstraint model checked (each has its exact counterpart)")
    p.add_argument("--seed", type=_seed, default=0)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p = add("accuracy", cmd_accuracy, "composite error indices over the orientation or position workspace")
    p.add_argument("--workspace", choices=("orientation", "position"), required=True)
    p.add_argument("--method", choices=("mc", "exact"), default="mc",
                   help="mc: Monte Carlo over built machines; exact: Gaussian statistics without sampling")
    p.add_argument("--samples", type=int, default=100_000, help="Monte Carlo machines (default 100000)")
    p.add_argument("--grid", type=int, default=21, help="points per axis of each plane (default 21)")
    p.add_argument("--seed", type=_seed, default=0, help="Monte Carlo seed (default 0)")
    p.add_argument("--chunk", type=int, default=32, help="poses per matrix product (results do not depend on it)")
    p.add_argument("--tolerances", help="TOML ([tolerances] table) or CSV (name,tolerance) overriding the machine's")
    p.add_argument("--closure", choices=("paper", "lstsq"), default="paper")
    p.add_argument("--tool-offset", type=float, default=None, help="tool point below O' along the spindle, m")
    p.add_argument("--out", help="output folder (default ./hkmu-out/accuracy-WORKSPACE)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p = add("identify", cmd_identify, "sort the source errors into compensable and noncompensable ones")
    p.add_argument("--method", choices=("projection", "modified", "machine"), default="modified")
    p.add_argument("--parallel-rule", choices=("gantries", "actuators"), default="gantries",
                   help="modified method: a single limb error is transformable along the gantries' driving "
                        "directions (default) or along all five actuators'")
    p.add_argument("--closure", choices=("paper", "lstsq"), default="paper")
    p.add_argument("--tables", action="store_true", help="write the Tables V-VII analogues (CSV and Markdown)")
    p.add_argument("--tolerances", help="TOML or CSV tolerance file overriding the machine's")
    p.add_argument("--out", help="output folder (default ./hkmu-out/identify); files are written with --out or --tables")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p = add("compensate", cmd_compensate, "residual errors after compensating each method's compensable set")
    p.add_argument("--workspace", choices=("orientation", "position"), required=True)
    p.add_argument("--method", choices=("mc", "exact"), default="mc")
    p.add_argument("--samples", type=int, default=100_000)
    p.add_argument("--grid", type=int, default=21)
    p.add_argument("--seed", type=_seed, default=0)
    p.add_argument("--parallel-rule", choices=("gantries", "actuators"), default="gantries")
    p.add_argument("--no-zero-offsets", action="store_true", help="do not count the zero offsets as calibrated")
    p.add_argument("--tolerances", help="TOML or CSV tolerance file overriding the machine's")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p = add("reproduce", cmd_reproduce, "the whole study of the paper into one report (HTML, Markdown, PNG, CSV, JSON)")
    p.add_argument("--out", help="output folder (default ./hkmu-out/reproduce)")
    p.add_argument("--samples", type=int, default=None, help="Monte Carlo machines (default 100000; quick 10000)")
    p.add_argument("--seed", type=_seed, default=0)
    p.add_argument("--quick", action="store_true", help="coarse grids and 10^4 samples (seconds)")
    p.add_argument("--quiet", action="store_true", help="no progress display")
    for module in COMMAND_MODULES:
        importlib.import_module(f".{module}", __package__).register(add)
    return parser


COMMAND_MODULES: tuple[str, ...] = ("cli_tolerances",)
"""Modules of ``hkmu`` that add commands: each has ``register(add)``, where
``add(name, func, help) -> argparse.ArgumentParser`` creates a command that takes the optional
MACHINE and ``--json`` (see :func:`build_parser`)."""


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    args = parser.parse_args(_join_negative_values(argv))
    if args.command is None:
        parser.print_help()
        return EXIT_USAGE
    try:
        return int(args.func(args) or 0)
    except (HkmuError, ValueError) as exc:
        print(f"hkmu: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except BrokenPipeError:  # e.g. piped into head
        return 0


if __name__ == "__main__":
    sys.exit(main())
