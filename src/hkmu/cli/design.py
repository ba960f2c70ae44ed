"""``hkmu design``: sweeps of a head's geometry over many candidates, locally or on Dask."""

from __future__ import annotations

import contextlib
import math
import sys
from pathlib import Path

from hkmu import __version__
from hkmu.cli.common import _console, _m, _print_json, _stderr_console, check_range
from hkmu.core.exceptions import UsageError


def _spec(args) -> dict | None:
    if args.spec_um is None and args.spec_deg is None:
        return None
    if args.spec_um is not None:
        check_range(args.spec_um, "--spec-um", 0.1, 10_000.0, "um")
    if args.spec_deg is not None:
        check_range(args.spec_deg, "--spec-deg", 1e-5, 5.0, "deg")
    return {"sigma_T": None if args.spec_um is None else args.spec_um * 1e-6,
            "sigma_R": None if args.spec_deg is None else math.radians(args.spec_deg)}


@contextlib.contextmanager
def _bar(total: int, enabled: bool):
    """A progress bar of candidates: done, rate, time left (stderr)."""
    if not enabled:
        yield lambda k: None
        return
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    columns = (TextColumn("[bold]candidates"), BarColumn(), MofNCompleteColumn(),
               TextColumn("{task.fields[rate]}"), TimeRemainingColumn())
    with Progress(*columns, console=_stderr_console(), transient=True) as prog:
        task = prog.add_task("design", total=total, rate="")

        def advance(k: int) -> None:
            prog.advance(task, k)
            speed = prog.tasks[0].speed
            prog.update(task, rate=f"{speed:.1f}/s" if speed else "")

        yield advance


def _settings(args, machine):
    from hkmu.design.sweep import SweepSettings, default_requirement, parse_requirement

    check_range(args.grid, "--grid", 2, 41)
    req = parse_requirement(args.require, n=args.grid) if args.require else default_requirement(machine, args.grid)
    return SweepSettings(requirement=req, spec=_spec(args))


def _manifest(machine, varies, args, n_candidates: int, settings) -> dict:
    from hkmu.design.runs import TASK_SIZE

    return {"machine": machine.name, "source": str(machine.source), "fields": [v.__dict__ for v in varies],
            "sampling": args.sample, "n": n_candidates, "seed": args.seed, "settings": settings.to_dict(),
            "task_size": TASK_SIZE, "version": __version__}


def cmd_design(args) -> int:
    from hkmu.design.runs import make_tasks, prepare_folder, run_tasks, save_task
    from hkmu.design.sweep import candidate_values, field_slots, parse_vary
    from hkmu.geometry.machine_file import load_machine

    if not args.vary:
        raise UsageError("--vary", "give at least one FIELD=LO:HI[:N]")
    machine = load_machine(args.machine)
    varies = [parse_vary(v) for v in args.vary]
    for v in varies:
        field_slots(machine.raw, v.path)  # a bad path is refused before any work
    if args.processes is not None:
        check_range(args.processes, "--processes", 1, 64)
    if args.workers is not None:
        check_range(args.workers, "--workers", 1, 64)
    settings = _settings(args, machine)
    if args.optimise is not None:
        return _optimise(args, machine, varies, settings)
    values = candidate_values(varies, args.sample, args.n, args.seed)
    out = Path(args.out)
    done = set(prepare_folder(out, _manifest(machine, varies, args, len(values), settings), args.restart))
    tasks = make_tasks(machine.raw, str(machine.source), varies, values, settings)
    todo = [t for t in tasks if t.index not in done]
    if done and not args.quiet:
        print(f"hkmu: resuming {out}: {len(tasks) - len(todo)} of {len(tasks)} tasks already done", file=sys.stderr)
    with _bar(sum(len(t.values) for t in todo), not args.quiet) as advance:
        def on_done(index: int, rows: list) -> None:
            save_task(out, index, rows)
            advance(len(rows))

        run_tasks(todo, on_done, engine=args.engine, processes=args.processes or 1, scheduler=args.scheduler,
                  workers=args.workers, say=lambda text: print(f"hkmu: {text}", file=sys.stderr))
    summary = _finish(out, machine, varies, values, len(tasks), settings)
    if args.json:
        _print_json(summary)
    else:
        _print_summary(summary)
    return 0


def _optimise(args, machine, varies, settings) -> int:
    """``--optimise``: differential evolution on the engine; the optimum's machine file and row."""
    from hkmu.core.files import check_output_dir, json_text, write_text
    from hkmu.design.optimise import optimise
    from hkmu.design.runs import engine_map
    from hkmu.design.sweep import with_fields
    from hkmu.geometry.machine_file import toml_text

    if args.optimise == "cost" and settings.spec is None:
        raise UsageError("--optimise", "cost needs a spec (--spec-um and/or --spec-deg)")
    check_range(args.min_reach, "--min-reach", 0.0, 100.0, "%")
    check_range(args.maxiter, "--maxiter", 1, 1000)
    out = check_output_dir(args.out, "--out", ["optimum.json", "best.toml"])
    say = (lambda text: None) if args.quiet else (lambda text: print(f"hkmu: {text}", file=sys.stderr))
    say(f"optimising {args.optimise} over {', '.join(v.path for v in varies)} (differential evolution)")
    with engine_map(args.engine, args.processes or 1, args.scheduler, args.workers, say) as workers:
        opt = optimise(machine.raw, str(machine.source), varies, settings, args.optimise, args.min_reach,
                       seed=args.seed, maxiter=args.maxiter, workers=workers)
    fields = ", ".join(f"{v.path} = {float(x):g}" for v, x in zip(varies, opt.x, strict=True))
    write_text(out / "best.toml", f"# The optimum ({args.optimise}) of hkmu design ({fields}) of {machine.source}\n"
               + toml_text(with_fields(machine.raw, varies, opt.x)))
    result = {"goal": args.optimise, "min_reach_pct": args.min_reach, "feasible": opt.feasible,
              "x": {v.path: float(x) for v, x in zip(varies, opt.x, strict=True)}, "row": opt.row,
              "score": opt.score, "evaluations": opt.evaluations, "iterations": opt.iterations,
              "message": opt.message, "out": str(out)}
    write_text(out / "optimum.json", json_text(result))
    if args.json:
        _print_json(result)
        return 0
    c = _console()
    c.print(f"{'optimum' if opt.feasible else 'no design reaches --min-reach; the closest'}: {_m(fields)} "
            f"({opt.evaluations} candidates, {opt.iterations} generations); written to {_m(out)}")
    _print_summary({"out": str(out), "candidates": opt.evaluations, "refused": 0, "pareto": 0, "best": opt.row,
                    "files": ["optimum.json", "best.toml"]}, brief=True)
    return 0


def _finish(out: Path, machine, varies, values, n_tasks: int, settings) -> dict:
    """Results, Pareto front, best machine file, figure and summary of a finished sweep."""
    from hkmu.core.files import json_text, write_csv, write_text
    from hkmu.design.front import best_candidate, pareto_front
    from hkmu.design.runs import columns, gather, write_results
    from hkmu.design.sweep import with_fields
    from hkmu.geometry.machine_file import toml_text
    from hkmu.io.design_plots import plot_pareto

    rows = gather(out, n_tasks)
    files = write_results(out, rows, varies)
    with_cost = settings.spec is not None
    front = pareto_front(rows, with_cost)
    header = columns(varies)
    write_csv(out / "pareto.csv", header, [[rows[i].get(c) for c in header] for i in front])
    best = best_candidate(rows, "cost" if with_cost else "accuracy")
    if best is not None:
        text = toml_text(with_fields(machine.raw, varies, values[best]))
        fields = ", ".join(f"{v.path} = {float(values[best][k]):g}" for k, v in enumerate(varies))
        write_text(out / "best.toml", f"# The best candidate of hkmu design ({fields}) of {machine.source}\n" + text)
    plot_pareto(rows, front, best, with_cost, out / "pareto.png")
    refused = sum(r["status"] == "refused" for r in rows)
    summary = {"out": str(out), "candidates": len(rows), "refused": refused, "pareto": len(front),
               "best": None if best is None else rows[best], "files": files + ["pareto.csv", "pareto.png"]
               + (["best.toml"] if best is not None else []), "fields": [v.path for v in varies]}
    write_text(out / "summary.json", json_text(summary))
    return summary


def _print_summary(s: dict, brief: bool = False) -> None:
    from rich.table import Table

    c = _console()
    if not brief:
        c.print(f"{s['candidates']} candidates ({s['refused']} refused by the loader), {s['pareto']} on the Pareto "
                f"front; written to {_m(s['out'])}: {', '.join(s['files'])}")
    if s["best"] is None:
        c.print("no candidate reaches any of the required workspace")
        return
    t = Table(title="The best candidate (most of the required workspace, then the least cost or error)",
              title_justify="left")
    t.add_column("")
    t.add_column("value", justify="right")
    for k, v in s["best"].items():
        if k in ("status", "reason"):
            continue
        t.add_row(k, "-" if v is None else f"{v:.6g}" if isinstance(v, float) else str(v))
    c.print(t)


def register(add) -> None:
    """Add ``design`` to the parser (see ``hkmu.cli.app.build_parser``)."""
    p = add("design", cmd_design, "sweep a head's geometry: workspace, accuracy, compensability, conditioning and "
                                  "tolerance cost of many candidates, on this machine or on Dask")
    p.add_argument("--vary", action="append", metavar="FIELD=LO:HI[:N]",
                   help="a machine-file field to vary (dotted path: limbs.*.link_length_m, serial.axes.d4.stroke_m[1], "
                        "base_radius_m, platform_radius_m); repeat for more fields")
    p.add_argument("--sample", choices=("grid", "sobol", "lhs"), default="grid",
                   help="grid: every combination of the N values; sobol, lhs: --n points (default grid)")
    p.add_argument("--n", type=int, default=None, help="candidates of sobol or lhs sampling")
    p.add_argument("--seed", type=int, default=0, help="seed of the sampling (default 0)")
    p.add_argument("--spec-um", type=float, default=None, help="spec of the per-pose mean sigma_T, um: adds the "
                                                              "least tolerance cost meeting it")
    p.add_argument("--spec-deg", type=float, default=None, help="spec of the per-pose mean sigma_R, deg")
    p.add_argument("--require", default=None, help="required workspace psi=+-A,theta=+-B,z=LO:HI (deg, deg, m); "
                                                   "default the machine's orientation study grid")
    p.add_argument("--grid", type=int, default=9, help="points per angle of the required workspace (default 9)")
    p.add_argument("--out", default="hkmu-out/design", help="output folder (resumed when it holds this sweep)")
    p.add_argument("--restart", action="store_true", help="start the sweep in --out again")
    p.add_argument("--engine", choices=("local", "dask"), default="local", help="where the tasks run")
    p.add_argument("--processes", type=int, default=None, help="local engine: worker processes (default 1)")
    p.add_argument("--scheduler", default=None, help="dask engine: address of a running dask.distributed scheduler")
    p.add_argument("--workers", type=int, default=None, help="dask engine without --scheduler: LocalCluster workers "
                                                             "(default 2)")
    p.add_argument("--optimise", choices=("accuracy", "cost"), default=None,
                   help="search the fields' ranges by differential evolution for the least mean sigma_T (accuracy) "
                        "or tolerance cost (cost, needs a spec) instead of sweeping")
    p.add_argument("--min-reach", type=float, default=100.0,
                   help="--optimise: the share of the required workspace a design must reach, %% (default 100)")
    p.add_argument("--maxiter", type=int, default=30, help="--optimise: most generations (default 30)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


__all__ = ["cmd_design", "register"]
