"""The error model's studies: ``validate``, ``accuracy``, ``identify``, ``compensate``, ``reproduce``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hkmu.cli.common import (
    MAX_CHUNK,
    MAX_COMPENSATION_GRID,
    MAX_GRID,
    MAX_MC_WORK,
    MAX_POSES,
    _check_mc_work,
    _m,
    _out_dir,
    _print_json,
    _seed,
    _stderr_console,
    _stdout_console,
    _tool_offset,
    add_engine_options,
    check_range,
    engine_mapper,
    load_machine,
    progress_bar,
    singular_as_error,
)
from hkmu.core.exceptions import HkmuError
from hkmu.core.files import (
    check_output_dir,
    check_report_dir,
    write_csv,
    write_json,
    write_text,
)
from hkmu.core.forked import MAX_PROCESSES, default_processes
from hkmu.core.limits import MAX_COORDINATE_M, MAX_SAMPLES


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


def cmd_validate(args) -> int:
    from hkmu.io.tables import minimality_by_closure
    from hkmu.model.errors import ErrorModel
    from hkmu.model.validation import random_reachable_poses, tolerance_check, validate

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
    from hkmu.statistics.accuracy import study_grid

    with np.errstate(all="ignore"):  # NaN where a link cannot close: those poses are unreachable
        grid = study_grid(machine, workspace, n)
    if not grid.reachable.any():
        raise HkmuError(machine.source, "workspace", f"no pose of the {workspace} grid is reachable "
                                                     "(check the strokes, link lengths and joint limits)")
    return grid


def _machine_with_tolerances(args):
    from hkmu.geometry.machine_file import load_tolerances

    machine = load_machine(args.machine)
    if getattr(args, "tolerances", None):
        machine = load_tolerances(machine, args.tolerances)
    return machine


def cmd_accuracy(args) -> int:
    from hkmu.io.plots import plot_accuracy_maps, plot_contributions
    from hkmu.io.tables import accuracy_table
    from hkmu.model.errors import ErrorModel
    from hkmu.statistics.accuracy import accuracy_study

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
            singular_as_error(machine.source, f"{args.workspace} grid"), engine_mapper(args) as mapper:
        result = accuracy_study(model, args.workspace, method=args.method, samples=args.samples, seed=args.seed,
                                n=args.grid, chunk=args.chunk, progress=update, grid=grid, mapper=mapper)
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
    from hkmu.io.tables import PAPER_COMPARISON_HEADER, correction_table, paper_comparison_rows, tables_markdown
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
    from hkmu.model.errors import ErrorModel
    from hkmu.statistics.identification import (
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
    from hkmu.io.report import StudySettings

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
    from hkmu.io.report import STAGES, reproduce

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
    from hkmu.model.errors import ErrorModel
    from hkmu.statistics.compensation import compensation_study
    from hkmu.statistics.identification import modified_projection_method, projection_method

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


def register(add) -> None:
    """``validate``, ``accuracy``, ``identify``, ``compensate``, ``reproduce``."""
    _add_accuracy_commands(add)
    _add_identification_commands(add)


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
    add_engine_options(p, "the Monte Carlo study (tasks of poses)")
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
