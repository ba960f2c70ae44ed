"""``hkmu compare MACHINE MACHINE ...``: heads side by side on the same questions (:mod:`hkmu.io.compare`)."""

from __future__ import annotations

from hkmu.cli.common import _out_dir, _print_json, _stdout_console, check_range, progress_bar
from hkmu.core.exceptions import UsageError

DEFAULT_DIR = "hkmu-out/compare"


def cmd_compare(args) -> int:
    from hkmu.core.files import check_report_dir
    from hkmu.geometry.machine_file import load_grids, load_machine
    from hkmu.io.compare import CompareSettings, compare, table_rows, write_comparison

    if len(args.machines) < 1:
        raise UsageError("MACHINE", "give one or more machine files or shipped machines' names")
    check_range(args.points, "--points", 3, 41, hint="points per axis of each grid plane")
    if args.spec_um is not None:
        check_range(args.spec_um, "--spec-um", 1e-3, 1e5, "um")
    if args.spec_deg is not None:
        check_range(args.spec_deg, "--spec-deg", 1e-6, 10.0, "deg")
    out_dir = check_report_dir(_out_dir(args.out, DEFAULT_DIR), "--out", markers=("compare.json", "compare.html"))
    machines = [load_machine(m) for m in args.machines]
    common = load_grids(args.grid, machines[0]) if args.grid else None
    settings = CompareSettings(grid=args.points, spec_um=args.spec_um, spec_deg=args.spec_deg,
                               same_tolerances=args.same_tolerances)
    with progress_bar("comparison", enabled=not args.quiet) as update:
        result = compare(machines, settings, progress=lambda what, k, n: update(k, n), common_grid=common)
    files = write_comparison(out_dir, result)
    result["files"] = files
    if args.json:
        _print_json(result)
        return 0
    from rich.table import Table

    header, rows = table_rows(result)
    t = Table(title="Heads compared (each on its own study grids)")
    t.add_column(header[1], no_wrap=True)
    for h in header[2:]:
        t.add_column(h, overflow="fold")
    for r in rows:
        t.add_row(r[1], *(_cell(v) for v in r[2:]))
    con = _stdout_console()
    con.print(t)
    con.print(f"Report: {files['html']}; CSV {files['csv']}; JSON {files['json']}")
    return 0


def _cell(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def register(add) -> None:
    p = add("compare", cmd_compare, "heads side by side: workspace, accuracy, compensability, calibration and "
            "tolerance cost", machine=False)
    p.add_argument("machines", nargs="+", metavar="MACHINE", help="machine files or shipped machines' names")
    p.add_argument("--spec-um", type=float, default=40.0, help="tolerance design: per-pose mean sigma_T spec, um "
                                                               "(default 40)")
    p.add_argument("--spec-deg", type=float, default=0.01, help="tolerance design: per-pose mean sigma_R spec, deg "
                                                                "(default 0.01)")
    p.add_argument("--same-tolerances", action="store_true",
                   help="every machine with the first machine's tolerance classes (else each file's own)")
    p.add_argument("--grid", metavar="FILE", help="the common grids: a file holding a [study] table, or a machine "
                                                 "(file or shipped name) whose study grids they are (default: the "
                                                 "first machine's)")
    p.add_argument("--points", type=int, default=11, help="points per axis of each grid plane (default 11)")
    p.add_argument("--out", help=f"output folder (default {DEFAULT_DIR})")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
