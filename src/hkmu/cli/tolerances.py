"""``hkmu tolerances``: sensitivities, least-cost allocation for an accuracy spec, the paper fit.

Three modes, one of which is required:

* ``--sensitivity``: every error's derivative and share of the study statistics, ranked, and a figure;
* ``--spec-um X [--spec-deg Y]``: the least-cost tolerances meeting the spec at every pose of both
  study grids, written as a tolerance file (``--out``) that ``hkmu accuracy --tolerances`` reads;
* ``--fit-paper``: the group tolerances that best reproduce the paper's reported figures.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

from hkmu.core.exceptions import UsageError
from hkmu.core.files import atomic_write, jsonable

DEFAULT_DIR = "hkmu-out/tolerances"


def _print_json(obj) -> None:
    sys.stdout.write(json.dumps(obj, indent=2, allow_nan=False, default=jsonable) + "\n")


def _console():
    from rich.console import Console

    return Console()


def _check_args(args) -> str:
    """Validate the options; returns the mode (``sensitivity``, ``allocate`` or ``fit``)."""
    from hkmu.statistics.accuracy import MAX_SAMPLES

    modes = [m for m, on in (("sensitivity", args.sensitivity), ("allocate", args.spec_um is not None
                                                                   or args.spec_deg is not None),
                             ("fit", args.fit_paper)) if on]
    if len(modes) != 1:
        raise UsageError("hkmu tolerances", "mode", "give exactly one of --sensitivity, --spec-um/--spec-deg, "
                                                    "--fit-paper")
    for name, value in (("--spec-um", args.spec_um), ("--spec-deg", args.spec_deg)):
        if value is not None and not (math.isfinite(value) and value > 0):
            raise UsageError(name, f"must be a finite number > 0, got {value:g}")
    if not 2 <= args.grid <= 401:
        raise UsageError("--grid", f"must be in [2, 401], got {args.grid}")
    if not 0 <= args.samples <= MAX_SAMPLES:
        raise UsageError("--samples", f"must be in [0, {MAX_SAMPLES}] (0 skips the Monte Carlo check), "
                                      f"got {args.samples}")
    if args.top < 1:
        raise UsageError("--top", f"must be >= 1, got {args.top}")
    if args.method is not None and args.after != "compensation":
        raise UsageError("--method", "only with --after compensation")
    if args.out is not None and Path(args.out).suffix.lower() != ".toml":
        raise UsageError("--out", f"must be a .toml file, got {args.out!r}")
    if args.starts < 1:
        raise UsageError("--starts", f"must be >= 1, got {args.starts}")
    return modes[0]


def _model(args):
    from hkmu.geometry.machine_file import load_machine, load_tolerances
    from hkmu.model.errors import ErrorModel

    machine = load_machine(args.machine)
    if args.tolerances:
        machine = load_tolerances(machine, args.tolerances)
    return ErrorModel(machine)


def cmd_tolerances(args) -> int:
    from hkmu.cli.common import progress_bar
    from hkmu.design.tolerancing import tool_error_map

    mode = _check_args(args)
    model = _model(args)
    if mode == "fit":
        return _fit(args, model)
    costs = None
    if mode == "allocate":  # read the bounds before any long work: a bad file stops at once
        costs = _costs(args, model)
    with progress_bar("error maps over both study grids", enabled=not args.quiet) as update:
        update(0, 1)
        tmap = tool_error_map(model, args.after, args.method, n=args.grid)
        update(1, 1)
    if mode == "sensitivity":
        return _sensitivity(args, model, tmap)
    return _allocate(args, model, tmap, costs)


def _costs(args, model):
    from hkmu.design.tolerancing import default_costs, load_costs

    if args.bounds:
        return load_costs(args.bounds, model.errors, args.cost)
    return default_costs(model.errors, args.cost)


# ---------------------------------------------------------------------------------------
# --sensitivity
# ---------------------------------------------------------------------------------------


def _sensitivity(args, model, tmap) -> int:
    from hkmu.cli.common import progress_bar
    from hkmu.design.tolerancing import P_KEY, error_class, sensitivities

    with progress_bar("exact sensitivities", enabled=not args.quiet) as update:
        update(0, 1)
        sens = sensitivities(model, tmap)
        update(1, 1)
    out = sens.to_dict()
    if not args.no_plot:
        from hkmu.io.plots import plot_sensitivities

        out["figure"] = str(plot_sensitivities(sens, Path(args.figures or DEFAULT_DIR) / "sensitivity.png",
                                               top=min(args.top, 40)))
    if args.json:
        _print_json(out)
        return 0
    from rich.table import Table

    con = _console()
    st = out["statistics"]["both"]
    con.print(f"[bold]Study statistics over both grids[/bold] ({tmap.n_poses} reachable poses, after: {tmap.after}"
              + (f", {tmap.method}" if tmap.method else "") + "): sigma_T per-pose mean "
              f"{st['sigma_T_um']['mean']['avg']:.1f} / {st['sigma_T_um']['mean']['max']:.1f} um (avg / max), "
              f"{P_KEY} max {st['sigma_T_um'][P_KEY]['max']:.1f} um; sigma_R {st['sigma_R_deg']['mean']['avg']:.4f} / "
              f"{st['sigma_R_deg']['mean']['max']:.4f} deg, {P_KEY} max {st['sigma_R_deg'][P_KEY]['max']:.4f} deg")
    t = Table(title=f"Shares (t/S) dS/dt of the statistics over both grids, ranked by avg T (top {args.top} of "
                    f"{len(out['errors'])}); T = sigma_T, R = sigma_R; avg = grid average of the per-pose mean, "
                    f"max p = maximum of the per-pose {P_KEY}")
    for col in ("#", "error", "tolerance", "d avg T / dt", "avg T", "max p T", "avg R", "max p R"):
        t.add_column(col, justify="right")
    for r in out["errors"][:args.top]:
        e = r["elasticity"]["both"]
        length = "tolerance_um" in r
        tol = f"{r['tolerance_um']:.3g} um" if length else f"{r['tolerance_deg']:.3g} deg"
        der = r["derivative"]["both"]["sigma_T_um"]["mean"]["avg"]
        t.add_row(str(r["rank"]), r["name"], tol, f"{der:.3g} um/{'um' if length else 'deg'}",
                  f"{100 * e['sigma_T']['mean']['avg']:.1f}%", f"{100 * e['sigma_T'][P_KEY]['max']:.1f}%",
                  f"{100 * e['sigma_R']['mean']['avg']:.1f}%", f"{100 * e['sigma_R'][P_KEY]['max']:.1f}%")
    con.print(t)
    by_class: dict = {}
    for k, e in enumerate(model.errors):
        c = error_class(e)
        by_class[c] = by_class.get(c, 0.0) + float(sens.elasticity("both", "sigma_T", "mean", "avg")[k])
    con.print("Share of avg sigma_T by class: " + ", ".join(f"{c} {100 * v:.1f}%" for c, v in by_class.items()))
    if tmap.after == "calibration":  # the map saturates: the shares do not add up to 1
        rest = 1.0 - sum(by_class.values())
        con.print(f"After calibration the tolerances set {100 * (1 - rest):.1f}% of avg sigma_T (the sum of the "
                  f"shares); the other {100 * rest:.1f}% is set by the campaign's measurement noise, which no "
                  "tolerance changes")
    if "figure" in out:
        con.print(f"Figure: {out['figure']}")
    return 0


# ---------------------------------------------------------------------------------------
# --spec-um / --spec-deg
# ---------------------------------------------------------------------------------------


def _allocate(args, model, tmap, costs) -> int:
    from hkmu.cli.common import progress_bar
    from hkmu.design.tolerancing import allocated_toml, design_tolerances

    spec = {"sigma_T": None if args.spec_um is None else args.spec_um * 1e-6,
            "sigma_R": None if args.spec_deg is None else math.radians(args.spec_deg)}
    with progress_bar("allocation", enabled=not args.quiet) as update:
        design = design_tolerances(model, tmap, costs, spec, args.statistic, samples=args.samples, seed=args.seed,
                                   progress=lambda stage, d, n: update(d, n))
    out = design.to_dict()
    if not design.feasible:
        if args.json:
            _print_json(out)
        raise UsageError(*_infeasible_message(args, design, out))
    out_path = Path(args.out or Path(DEFAULT_DIR) / "allocated.toml")
    out["out"] = str(atomic_write(out_path, lambda f: f.write(allocated_toml(design, args.machine or ""))))
    if not args.no_plot:
        from hkmu.io.plots import plot_allocation

        out["figure"] = str(plot_allocation(design, Path(args.figures or DEFAULT_DIR) / "allocation.png"))
    if args.json:
        _print_json(out)
        return 0
    _print_allocation(args, out)
    return 0


def _infeasible_message(args, design, out) -> tuple[str, str, str]:
    a = design.allocation
    on_T = args.spec_um is not None and (args.spec_deg is None or a.worst["sigma_T"] > a.spec["sigma_T"])
    where, value = ("--spec-um", f"{args.spec_um:g} um") if on_T else ("--spec-deg", f"{args.spec_deg:g} deg")
    if not a.feasible:
        return where, value, (f"cannot be met within the tightest bounds (best achievable per-pose {a.statistic} at "
                              f"the worst pose: sigma_T {out['worst']['sigma_T_um']:.2f} um, sigma_R "
                              f"{out['worst']['sigma_R_deg']:.4f} deg)")
    mc = out["monte_carlo"]["worst"]
    return where, value, (f"met by the exact statistic but not by its Monte Carlo estimate after tightening (sigma_T "
                          f"{mc['sigma_T_um']:.2f} um, sigma_R {mc['sigma_R_deg']:.4f} deg)")


def _shown(value: float | None, fmt: str) -> str:
    """A number of the allocation's output, or ``-`` where there is none (no uniform scaling meets the
    spec; an infinite cost: a zero tolerance in the machine's set)."""
    return "-" if value is None else format(value, fmt)


def _class_table(out: dict, title: str):
    """One row per error class: errors, range of the allocated and drawing values, errors at a bound, cost share."""
    from rich.table import Table

    t = Table(title=title)
    for col in ("class", "errors", "allocated", "drawing", "at a bound", "cost", "share"):
        t.add_column(col, justify="right")
    total = sum(r["cost"] for r in out["errors"]) or 1.0
    for c in dict.fromkeys(r["class"] for r in out["errors"]):
        rows = [r for r in out["errors"] if r["class"] == c]
        unit = rows[0]["unit"]
        lo, hi = min(r["allocated"] for r in rows), max(r["allocated"] for r in rows)
        dlo, dhi = min(r["drawing"] for r in rows), max(r["drawing"] for r in rows)
        cost = sum(r["cost"] for r in rows)
        t.add_row(c, str(len(rows)), f"{lo:.3g}-{hi:.3g} {unit}", f"{dlo:.3g}-{dhi:.3g} {unit}",
                  str(sum(bool(r["bound"]) for r in rows)), f"{cost:.1f}", f"{100 * cost / total:.0f}%")
    return t


def _print_allocation(args, out) -> None:
    from rich.table import Table

    con = _console()
    spec = ", ".join(f"{k.replace('_um', '').replace('_deg', '')} <= {v:g} {'um' if k.endswith('um') else 'deg'}"
                     for k, v in out["spec"].items() if v is not None)
    after = out["after"] + (f", {out['method']}" if out["method"] else "")
    con.print(_class_table(out, f"By class: per-pose {out['statistic']} {spec} at every pose of both grids "
                                f"(after: {after})"))
    t = Table(title=f"Allocated tolerances, every error ({out['cost_model']} costs)")
    for col in ("error", "class", "machine's", "allocated", "drawing", "ratio", "bound", "cost"):
        t.add_column(col, justify="right")
    for r in out["errors"]:
        t.add_row(r["name"], r["class"], f"{r['shipped']:.4g} {r['unit']}", f"{r['allocated']:.4g} {r['unit']}",
                  f"{r['drawing']:.4g} {r['unit']}", "-" if r["ratio"] is None else f"{r['ratio']:.3f}", r["bound"],
                  f"{r['cost']:.3g}")
    con.print(t)
    d = out["drawing"]
    con.print(f"Drawing values: {d['rule']}; cost {d['cost']:.2f}, worst pose sigma_T {d['worst']['sigma_T_um']:.4g} "
              f"um, sigma_R {d['worst']['sigma_R_deg']:.4g} deg: the spec is "
              + ("met" if d["meets_spec"] else "[red]not met[/red]")
              + (f"; {d['below_tightest']} below their class's tightest bound" if d["below_tightest"] else ""))
    con.print(f"Cost: {out['cost_unit']}")
    mc = out["monte_carlo"]
    worst = ", ".join(f"{k} {v:.4g}" for k, v in out["worst"].items())
    con.print(f"[bold]cost {out['cost']:.2f}[/bold]; cheapest uniform scaling of the machine's tolerances meeting the "
              f"same spec: scale {_shown(out['uniform_scale'], '.4f')}, cost {_shown(out['uniform_cost'], '.2f')}"
              + ("" if out["uniform_within_bounds"] else " (outside the bounds)")
              + f"; saving {_shown(out['saving_pct'], '.1f')}%  (machine's tolerances as they are: "
                f"{_shown(out['shipped_cost'], '.2f')})")
    con.print(f"worst pose (exact): {worst}"
              + ("" if mc is None else f"; Monte Carlo ({mc['samples']:,} machines, seed {mc['seed']}): "
                 + ", ".join(f"{k} {v:.4g}" for k, v in mc["worst"].items())
                 + (f" after {mc['rounds']} tightening round(s) of the limits" if mc["rounds"] else "")))
    k = out["kkt"]
    con.print(f"{len(out['binding'])} errors at a bound; KKT residual {k['residual']:.1e} on "
              + ", ".join(f"{n} active poses {v}" for n, v in k["active_poses"].items())
              + "; marginal cost " + ", ".join(f"{v:.3g} per {u.split('_')[1]} of spec"
                                              for u, v in k["marginal_cost"].items()))
    con.print(f"Written: {out['out']}" + (f"; figure {out['figure']}" if "figure" in out else "")
              + f"  (time {sum(out['timings_s'].values()):.1f} s)")


# ---------------------------------------------------------------------------------------
# --fit-paper
# ---------------------------------------------------------------------------------------


def _fit(args, model) -> int:
    from hkmu.cli.common import progress_bar
    from hkmu.design.tolerancing import fit_paper

    with progress_bar(f"fitting the paper's figures (groups by {args.groups})", enabled=not args.quiet) as update:
        fit = fit_paper(model, args.groups, n=args.grid, starts=args.starts, seed=args.seed, progress=update)
    out = fit.to_dict()
    if not args.no_plot:
        from hkmu.io.plots import plot_paper_fit

        out["figure"] = str(plot_paper_fit(fit, Path(args.figures or DEFAULT_DIR) / f"paper_fit_{args.groups}.png"))
    if args.json:
        _print_json(out)
        return 0
    from rich.table import Table

    con = _console()
    con.print(f"[bold]{out['verdict']}[/bold]")
    t = Table(title=f"The paper's figures with our model and its own lists (Eqs 26, 28); tolerance groups by "
                    f"{args.groups}")
    for col in ("figure", "paper", "shipped tolerances", "best fit", "best plausible fit", "plausible, our lists"):
        t.add_column(col, justify="right")
    ours = out["fits"]["plausible"]["ours"]
    for f in out["figures"]:
        t.add_row(f["key"], f"{f['paper']:g}", f"{f['shipped']:.4g}", f"{f['free']:.4g}", f"{f['plausible']:.4g}",
                  f"{ours[f['key']]:.4g}" if f["key"] in ours else "")
    con.print(t)
    g = Table(title="Group tolerances (full widths)")
    for col in ("group", "shipped", "best fit", "best plausible fit"):
        g.add_column(col, justify="right")
    fits = out["fits"]
    for name in fits["shipped"]["groups"]:
        cells = []
        for which in ("shipped", "free", "plausible"):
            rec = fits[which]["groups"][name]
            val = rec.get("tolerance_um", rec.get("tolerance_deg"))
            unit = "um" if "tolerance_um" in rec else "deg"
            cells.append(f"{val:.4g} {unit}" + ("" if rec["plausible"] else " (implausible)"))
        g.add_row(name, *cells)
    con.print(g)
    if "figure" in out:
        con.print(f"Figure: {out['figure']}")
    return 0


# ---------------------------------------------------------------------------------------
# registration
# ---------------------------------------------------------------------------------------


def register(add) -> None:
    """Add ``hkmu tolerances`` to the parser (see :func:`hkmu.cli.app.build_parser`)."""
    from hkmu.cli.common import _seed
    from hkmu.core.choices import AFTER, COMPENSATION_METHODS, COST_MODELS, GROUPINGS, STATISTICS

    p = add("tolerances", cmd_tolerances, "tolerance design: sensitivities, least-cost allocation for an accuracy "
                                          "spec, the tolerances the paper's figures imply")
    mode = p.add_argument_group("mode (one of)")
    mode.add_argument("--sensitivity", action="store_true",
                      help="derivatives and shares of the study statistics for every tolerance, ranked")
    mode.add_argument("--spec-um", type=float, default=None,
                      help="allocate: limit of sigma_T at every pose of both grids, um")
    mode.add_argument("--spec-deg", type=float, default=None,
                      help="allocate: limit of sigma_R at every pose of both grids, deg")
    mode.add_argument("--fit-paper", action="store_true",
                      help="group tolerances that best reproduce the paper's reported figures")
    p.add_argument("--statistic", choices=STATISTICS, default="mean",
                   help="per-pose statistic the spec limits: mean (the CEI of Eq 25, default), p99.73 or rms")
    p.add_argument("--after", choices=AFTER, default="none",
                   help="what is removed before the error reaches the tool (default none)")
    p.add_argument("--method", choices=COMPENSATION_METHODS, default=None,
                   help="with --after compensation: the method whose compensable set is removed (default modified)")
    p.add_argument("--cost", choices=COST_MODELS, default="reciprocal",
                   help="cost model: reciprocal a + b/t (default) or exponential a exp(-b t)")
    p.add_argument("--bounds", help="TOML file overriding the per-class costs and bounds (see the README)")
    p.add_argument("--out", help=f"allocated tolerances (.toml; default {DEFAULT_DIR}/allocated.toml)")
    p.add_argument("--groups", choices=GROUPINGS, default="module",
                   help="--fit-paper: one tolerance per module x position/angle (default) or per local frame")
    p.add_argument("--starts", type=int, default=4, help="--fit-paper: starting points of the fit (default 4)")
    p.add_argument("--grid", type=int, default=21, help="points per axis of each plane (default 21, the paper's)")
    p.add_argument("--samples", type=int, default=100_000,
                   help="Monte Carlo machines checking the allocation (default 100000; 0 skips)")
    p.add_argument("--seed", type=_seed, default=0)
    p.add_argument("--tolerances", help="TOML or CSV tolerance file replacing the machine's (the sensitivities' "
                                        "point, the uniform scaling's base)")
    p.add_argument("--top", type=int, default=20, help="--sensitivity: rows shown (default 20)")
    p.add_argument("--figures", help=f"folder of the figures (default {DEFAULT_DIR})")
    p.add_argument("--no-plot", action="store_true", help="do not write figures")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
