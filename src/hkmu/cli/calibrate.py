"""``hkmu calibrate``: identify a built machine's errors from measurements; ``calibrate plan`` and
``calibrate study`` (registered by :func:`register`).

``hkmu calibrate [MACHINE] --measurements FILE.csv [...] --out calibrated.toml`` fits the errors;
``hkmu calibrate plan [MACHINE] --n N --measure KIND --out commands.csv`` plans the commands of a
campaign; ``hkmu calibrate study [MACHINE]`` runs the calibration study.  ``plan`` and ``study``
are read as the first positional word, so a machine file literally named ``plan`` is written
``./plan``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from hkmu.cli.common import (
    _check_out,
    _console,
    _print_json,
    _progress,
    _seed,
    add_engine_options,
    check_range,
    engine_mapper,
    measurement_geometry,
)
from hkmu.core.exceptions import DataFileError, UsageError
from hkmu.core.files import atomic_write, check_output_dir, csv_text, write_json
from hkmu.core.forked import MAX_PROCESSES, default_processes

MODES = ("identify", "plan", "study")
STUDY_FILES = ("calibration_study.png", "calibration_errors.png", "calibration_study.csv", "calibration_study.json")
MAX_COMMANDS = 5_000
MAX_CANDIDATES = 20_000
MAX_MACHINES = 5_000
MAX_NOISE_FACTOR = 1e4
LINEAR_REFUSAL = 100.0
"""Measurements whose linearised fit needs an error beyond this multiple of the refusal limit
(``MAX_TOLERANCE_MULTIPLE`` times its tolerance) are refused before the nonlinear fit: far
enough out that the fit could not bring it back within the limit."""
"""A fit whose residuals stay above 100 times the stated sigma (s^2 > 1e4) describes no machine."""
OPTIONS = {
    "identify": ("measurements", "frame", "prior", "loss", "holdout", "sigma_um", "sigma_deg"),
    "plan": ("n", "measure", "offsets", "pivot", "candidates", "criterion", "noise_um", "noise_deg"),
    "study": ("machines", "quick", "processes", "engine", "scheduler", "workers"),
}
"""Options that belong to one mode only (the others are shared)."""


def _mode(args) -> str:
    if args.machine in ("plan", "study"):
        mode, args.machine = args.machine, args.second
    else:
        _check_mode_word(args.machine)
        if args.second is not None:
            raise UsageError(args.second, "unexpected argument (give one machine file; the modes are "
                                          "'calibrate plan' and 'calibrate study')")
        mode = "identify"
    for other, names in OPTIONS.items():
        for name in names:
            value = getattr(args, name)
            if other != mode and value not in (None, False):
                flag = "--" + name.replace("_", "-")
                where = "hkmu calibrate" if other == "identify" else f"hkmu calibrate {other}"
                raise UsageError(flag, f"belongs to '{where}', not to '{_name(mode)}'")
    return mode


def _check_mode_word(word: str | None) -> None:
    """A MACHINE that is no file, no shipped machine and close to ``plan`` or ``study``: a mistyped mode."""
    import difflib
    from pathlib import Path

    from hkmu.geometry.machine_file import shipped_machines

    if word is None or Path(word).exists() or word in shipped_machines() or "/" in word or "." in word:
        return
    near = difflib.get_close_matches(word, ("plan", "study"), n=1, cutoff=0.6)
    if near:
        raise UsageError(word, f"not a machine file or a shipped machine, and not a mode of hkmu calibrate "
                               f"(plan, study): did you mean 'hkmu calibrate {near[0]}'?")


def _name(mode: str) -> str:
    return "hkmu calibrate" if mode == "identify" else f"hkmu calibrate {mode}"


def _in_range(option: str, value, lo, hi, unit: str = ""):
    if value is None or not (math.isfinite(value) and lo <= value <= hi):
        raise UsageError(option, f"must be in [{lo:g}, {hi:g}]{(' ' + unit) if unit else ''}, got {value}")
    return value


def _built(args):
    from hkmu.calibration.built import load_built_machine

    return load_built_machine(args.machine)


def cmd_calibrate(args) -> int:
    mode = _mode(args)
    return {"identify": _identify, "plan": _plan, "study": _study}[mode](args)


# ---------------------------------------------------------------------------------------
# identify
# ---------------------------------------------------------------------------------------


def _campaign(args, machine):
    from hkmu.calibration.fit import campaign_from_measurements
    from hkmu.calibration.measurement import read_measurements

    if not args.measurements:
        raise UsageError("--measurements", "give at least one measurement CSV")
    meas = [read_measurements(path, machine) for path in args.measurements]  # each has rows (or a one-line error)
    sigma_um = _in_range("--sigma-um", args.sigma_um if args.sigma_um is not None else 5.0, 1e-3, 1e4, "um")
    sigma_deg = _in_range("--sigma-deg", args.sigma_deg if args.sigma_deg is not None else 0.001, 1e-7, 10.0, "deg")
    return campaign_from_measurements(meas, sigma_um * 1e-6, math.radians(sigma_deg))


def _check_reachable(campaign, state):
    bad = np.flatnonzero(~state.ok)
    if bad.size:
        k = int(bad[0])
        raise DataFileError(campaign.label[k], "d1_m..d5_m", "the nominal machine cannot reach this command "
                                                              "(forward kinematics or joint limits); remove the row")


def _identify(args) -> int:
    from hkmu.calibration.built import MAX_TOLERANCE_MULTIPLE, BuiltMachine
    from hkmu.calibration.fit import ImplausibleMeasurements, calibrate, nominal_state
    from hkmu.model.errors import ErrorModel

    built = _built(args)
    machine = built.machine
    closure = args.closure or built.closure
    out = _check_out(args.out, list(args.measurements or []) + [args.machine])
    holdout = _in_range("--holdout", args.holdout or 0.0, 0.0, 0.5)
    campaign = _campaign(args, machine)
    _check_reachable(campaign, nominal_state(ErrorModel(machine, closure, tool_offset=0.0), campaign.d))
    if holdout and round(holdout * campaign.n_rows) < 1:
        raise UsageError("--holdout", f"{holdout:g} of {campaign.n_rows} rows holds out no row")
    with _progress(args, "calibrating") as update:
        update(0, 1)
        try:
            cal = calibrate(machine, campaign, closure=closure, frame=args.frame or "table",
                            prior=args.prior or "tolerances", loss=args.loss or "linear", holdout=holdout,
                            seed=args.seed, refuse_beyond=LINEAR_REFUSAL * MAX_TOLERANCE_MULTIPLE)
        except ImplausibleMeasurements as e:
            raise DataFileError(", ".join(args.measurements), "fit", f"the linearised fit needs {e.name} at "
                                f"{e.multiple:.3g} times its tolerance (at most {MAX_TOLERANCE_MULTIPLE:g}): "
                                f"{_implausible_hint(e.residual_rms, [], 'before')}") from None
        update(1, 1)
    _check_plausible(args, machine, cal)
    result = BuiltMachine(machine, cal.theta, closure, std=cal.std,
                          source=f"calibrated from {', '.join(args.measurements)}")
    from hkmu.calibration.built import write_built_machine

    write_built_machine(result, out, machine_path=args.machine, comment=_comment(args, cal))
    doc = cal.to_dict() | {"out": str(out)}
    if args.json:
        _print_json(doc)
    else:
        _print_calibration(doc, out)
    return 0


def _check_plausible(args, machine, cal) -> None:
    """Refuse a fit that needs errors a machine file cannot hold (beyond 100 times their tolerance):
    the measurements do not describe this machine (units, frame, commands, a gross outlier)."""
    from hkmu.calibration.built import MAX_TOLERANCE_MULTIPLE
    from hkmu.model.errors import ErrorModel

    tol = ErrorModel(machine).tolerances
    ratio = np.abs(cal.theta) / np.where(tol > 0, tol, np.inf)
    k = int(np.argmax(ratio))
    hint = _implausible_hint(cal.residual_rms["after"], cal.outliers, "after")
    files = ", ".join(args.measurements)
    if ratio[k] > MAX_TOLERANCE_MULTIPLE:
        raise DataFileError(files, "fit", f"the measurements need {cal.names[k]} at {ratio[k]:.3g} times its "
                                          f"tolerance (at most {MAX_TOLERANCE_MULTIPLE:g}): {hint}")
    if cal.noise_factor is not None and cal.noise_factor > MAX_NOISE_FACTOR:
        raise DataFileError(files, "fit", f"the residuals are {np.sqrt(cal.noise_factor):.3g} times the stated "
                                          f"sigma after the fit (at most {np.sqrt(MAX_NOISE_FACTOR):g}): {hint}")


def _implausible_hint(residual_rms: dict, outliers: list, when: str) -> str:
    rms = ", ".join(f"{kind} {1e6 * v['m']:.4g} um" for kind, v in residual_rms.items())
    rows = f"; outlier rows: {'; '.join(outliers[:3])}" if outliers else ""
    return (f"they do not describe this machine (check units, frame, commands; try --loss soft_l1 or --frame "
            f"unknown); residual RMS {when} the fit {rms}{rows}")


def _comment(args, cal) -> str:
    return (f"hkmu calibrate: {cal.n_rows} rows ({cal.n_equations} equations) of {', '.join(args.measurements)}; "
            f"{cal.closure} closure, prior {cal.prior}, loss {cal.loss}, frame "
            f"{'estimated' if cal.frame_estimated else 'the worktable'}; rank {cal.identifiability.rank}")


PLANNED_REFERENCE = {"commands": 40, "condition": 5.0e4}
"""What a good campaign gives, for the summary's reading of the condition number: ``hkmu draw --seed 3``,
``hkmu calibrate plan --n 40 --measure point`` (offsets 0, 0.1 m), ``hkmu simulate`` (5 um) and
``hkmu calibrate`` of the shipped machine gave 5.0e4 (60 random commands: 1.3e5)."""


def _print_calibration(doc: dict, out) -> None:
    con = _console()
    before, after = doc["residual_rms_m"]["before"], doc["residual_rms_m"]["after"]
    con.print(f"[bold]Calibrated machine written to {out}[/bold] ({doc['n_rows']} rows, {doc['n_equations']} "
              f"equations, {doc['closure']} closure, prior {doc['prior']}, loss {doc['loss']})")
    con.print("Residual RMS per measured point (the length of its residual, not per coordinate), before -> after "
              "the fit: " + ", ".join(f"{k} {1e6 * before[k]:.2f} -> {1e6 * after[k]:.2f} um" for k in before))
    ident = doc["identified"]
    counts = {s: sum(v["status"] == s for v in ident.values()) for s in ("alone", "combination", "none")}
    con.print(f"Identifiability: rank {doc['rank']} of {doc['n_parameters']}: these measurements determine "
              f"{doc['rank']} independent combinations of the {doc['n_parameters']} errors (what the corrected "
              f"commands need); {counts['alone']} errors identifiable alone, {counts['combination']} only in "
              f"combination ({len(doc['base_groups'])} groups), {counts['none']} not seen at all (left at the prior)")
    con.print(f"Condition number {doc['condition_number']:.3g}: of the base parameters' Jacobian, each error "
              f"scaled by its tolerance (1 is ideal; a {PLANNED_REFERENCE['commands']}-command planned point "
              f"campaign on the shipped machine gives {PLANNED_REFERENCE['condition']:.2g}); observability O1 "
              f"{doc['observability']['O1']:.3g}, O4 {doc['observability']['O4']:.3g}; "
              f"{len(doc['correlations'])} pairs with |correlation| > 0.9")
    nf = doc["noise_factor"]
    con.print("Residual variance factor s^2 = " + (f"{nf:.3g} over {doc['degrees_of_freedom']:.1f} degrees of "
                                                  "freedom" if nf is not None else
                                                  "not estimated: no degrees of freedom left (stated sigmas used)"))
    con.print(f"Predicted tool-point error after correction over the study workspaces: "
              f"{1e6 * doc['predicted_rms_m']:.2f} um RMS" + (
                  "; held-out rows: " + ", ".join(f"{k} {1e6 * v:.2f} um" for k, v in doc["holdout_rms_m"].items())
                  if doc["holdout_rms_m"] else ""))
    if doc["outliers"]:
        con.print(f"[yellow]Outlier rows ({len(doc['outliers'])}):[/yellow] " + "; ".join(doc["outliers"][:10]))
    if doc["frame"]["estimated"]:
        f = doc["frame"]
        con.print(f"Instrument frame: rotation vector {np.round(f['rotation_vector_rad'], 6).tolist()} rad, "
                  f"translation {np.round(f['translation_m'], 6).tolist()} m; it absorbs "
                  f"{', '.join(f['absorbs']) or 'no machine error'}")
    if not doc["converged"]:
        con.print("[red]The fit did not converge[/red] (see iterations in --json)")


# ---------------------------------------------------------------------------------------
# plan
# ---------------------------------------------------------------------------------------


def _study_row(r: dict) -> list[str]:
    """A case of the calibration study as the printed table's row; ``-`` for the ratio to a zero floor
    (a machine without errors)."""
    return [r["case"], str(r["machines"]), f"{r['tool_before_um']['median']:.1f}",
            f"{r['tool_after_um']['median']:.2f}", f"{r['tool_after_um']['rms']:.2f}", f"{r['predicted_floor_um']:.2f}",
            "-" if r["after_over_floor"] is None else f"{r['after_over_floor']:.2f}"]


def _plan(args) -> int:
    from hkmu.calibration.measurement import write_commands
    from hkmu.calibration.planning import plan_campaign
    from hkmu.geometry.kinematics import inverse_kinematics

    built = _built(args)
    machine = built.machine
    if args.n is None or args.measure is None:
        raise UsageError("--n" if args.n is None else "--measure", "required by 'hkmu calibrate plan'")
    out = _check_out(args.out, [args.machine])
    K = int(_in_range("--candidates", args.candidates or 1000, 10, MAX_CANDIDATES))
    n = int(_in_range("--n", args.n, 1, min(K, MAX_COMMANDS)))
    offsets, pivots = measurement_geometry(args)  # the checks of simulate's
    noise_m = _in_range("--noise-um", args.noise_um if args.noise_um is not None else 5.0, 1e-3, 1e4, "um") * 1e-6
    noise_rad = math.radians(_in_range("--noise-deg", args.noise_deg if args.noise_deg is not None else 0.001,
                                       1e-7, 10.0, "deg"))
    with _progress(args, "planning") as update:
        update(0, 1)
        cp = plan_campaign(machine, n, args.measure, offsets, pivots=pivots, n_candidates=K,
                           criterion=args.criterion or "D", closure=args.closure or built.closure, noise_m=noise_m,
                           noise_rad=noise_rad, seed=args.seed)
        update(1, 1)
    ik = inverse_kinematics(machine, cp.poses)
    extra = {"psi_deg": np.degrees(cp.poses[:, 0]), "theta_deg": np.degrees(cp.poses[:, 1]),
             "x_m": cp.poses[:, 2], "y_m": cp.poses[:, 3], "z_m": cp.poses[:, 4]}
    comments = [f"hkmu calibrate plan: {n} commands of {cp.n_candidates} candidates, {args.criterion or 'D'}-optimal "
                f"for {args.measure} measurements at offsets {', '.join(f'{o:g}' for o in offsets)} m",
                "columns after d1_m..d5_m: the nominal pose of each command (deg, m)"]
    write_commands(out, ik.d, extra, comments)
    doc = {"criterion": cp.plan.criterion, "value": cp.plan.value, "exchanges": cp.plan.exchanges, "n": n,
           "n_candidates": cp.n_candidates, "measure": args.measure, "offsets_m": offsets,
           "predicted_rms_m": cp.predicted_rms_m,
           "random_rms_m": {"mean": float(cp.random_rms_m.mean()), "min": float(cp.random_rms_m.min()),
                            "max": float(cp.random_rms_m.max()), "sets": len(cp.random_rms_m)},
           "out": str(out)}
    if args.json:
        _print_json(doc)
        return 0
    con = _console()
    con.print(f"[bold]{n} planned commands written to {out}[/bold] ({doc['criterion']} criterion, "
              f"{doc['exchanges']} exchanges, from {cp.n_candidates} candidates)")
    con.print(f"Predicted tool-point error after calibration and correction: {1e6 * cp.predicted_rms_m:.2f} um RMS; "
              f"random sets of {n}: {1e6 * doc['random_rms_m']['mean']:.2f} um on average "
              f"(best of {doc['random_rms_m']['sets']}: {1e6 * doc['random_rms_m']['min']:.2f} um)")
    return 0


# ---------------------------------------------------------------------------------------
# study
# ---------------------------------------------------------------------------------------


def study_csv(table: list[dict]) -> str:
    """The study's table as CSV text (um, deg), one row per case (:func:`hkmu.io.tables.calibration_study_table`,
    as in the report)."""
    from hkmu.io.tables import calibration_study_table

    return csv_text(*calibration_study_table(table))


def _study(args) -> int:
    from hkmu.calibration.study import StudySettings, calibration_study, cases
    from hkmu.io.plots import plot_calibration_errors, plot_calibration_study

    built = _built(args)
    s = StudySettings.quick() if args.quick else StudySettings()
    if args.machines is not None:
        s.machines = int(_in_range("--machines", args.machines, 2, MAX_MACHINES))
        s.sweep_machines = min(s.sweep_machines, s.machines)
    s.seed = args.seed
    processes = default_processes() if args.processes is None else check_range(args.processes, "--processes", 0,
                                                                                   MAX_PROCESSES)
    out_dir = check_output_dir(args.out or "hkmu-out/calibration-study", "--out", STUDY_FILES)
    with _progress(args, f"calibration study ({len(cases(s))} cases)") as update, engine_mapper(args) as mapper:
        study = calibration_study(built.machine, s, progress=update, processes=processes, mapper=mapper)
    table = study.table()
    png, errors_png, table_csv, table_json = (out_dir / f for f in STUDY_FILES)
    files = {"figure": plot_calibration_study(table, png), "errors": plot_calibration_errors(study.main, errors_png),
             "csv": atomic_write(table_csv, lambda f: f.write(study_csv(table)))}
    doc: dict[str, Any] = {"cases": table, "files": {k: str(v) for k, v in files.items()}}
    write_json(table_json, doc)
    if args.json:
        _print_json(doc)
        return 0
    from rich.table import Table

    t = Table(title="Calibration study: tool-point error over both study workspaces (um)")
    for col in ("case", "machines", "before (median)", "after (median)", "after (RMS)", "predicted floor (RMS)",
                "after / floor"):
        t.add_column(col, justify="right")
    for r in table:
        t.add_row(*_study_row(r))
    con = _console()
    con.print(t)
    con.print("Files: " + ", ".join(doc["files"].values()))
    return 0


# ---------------------------------------------------------------------------------------
# parser
# ---------------------------------------------------------------------------------------


def register(add) -> None:
    """Add ``calibrate`` (with its modes ``plan`` and ``study``) to the parser."""
    from hkmu.core.choices import CLOSURES

    p = add("calibrate", cmd_calibrate,
            "identify a built machine's errors from measurements (hkmu calibrate), plan a campaign "
            "(hkmu calibrate plan), or run the calibration study (hkmu calibrate study)")
    p.add_argument("second", nargs="?", default=None, help=argparse_suppress())
    p.add_argument("--closure", choices=CLOSURES, default=None,
                   help="overconstraint model fitted (default: the machine file's, else paper)")
    p.add_argument("--seed", type=_seed, default=0, help="seed (holdout rows, candidates, study machines)")
    p.add_argument("--out", help="calibrate: calibrated machine file (TOML, required); plan: commands CSV "
                                 "(required); study: output folder (default hkmu-out/calibration-study)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    g = p.add_argument_group("hkmu calibrate [MACHINE] --measurements FILE.csv [...] --out calibrated.toml")
    g.add_argument("--measurements", nargs="+", help="measurement CSVs (point, pose or distance; any mix of files)")
    g.add_argument("--frame", choices=("table", "unknown"), default=None,
                   help="table: the instrument is registered to the worktable (default); unknown: estimate its "
                        "6-D transform too")
    g.add_argument("--prior", choices=("tolerances", "none"), default=None,
                   help="tolerances: MAP with the tolerance prior (default); none: base parameters only")
    g.add_argument("--loss", choices=("linear", "soft_l1", "huber"), default=None,
                   help="robust losses down-weight outliers (default linear)")
    g.add_argument("--holdout", type=float, default=None, help="share of rows kept out to check the fit, 0..0.5")
    g.add_argument("--sigma-um", type=float, default=None,
                   help="standard deviation of rows without sigma_m, um (default 5)")
    g.add_argument("--sigma-deg", type=float, default=None,
                   help="standard deviation of pose angles of rows without sigma_rad, deg (default 0.001)")
    g = p.add_argument_group("hkmu calibrate plan [MACHINE] --n N --measure KIND --out commands.csv")
    g.add_argument("--n", type=int, default=None, help=f"commands to plan (1..{MAX_COMMANDS})")
    g.add_argument("--measure", choices=("point", "pose", "distance"), default=None)
    g.add_argument("--offsets", default=None, help="targets along the spindle axis from O', m (default 0,0.1)")
    g.add_argument("--pivot", action="append", default=None,
                   help="ballbar pivot x,y,z on the table, m (distance; repeatable; default 0,0,0)")
    g.add_argument("--candidates", type=int, default=None,
                   help=f"candidate commands: both study grids and random reachable poses (default 1000, "
                        f"at most {MAX_CANDIDATES})")
    g.add_argument("--criterion", choices=("D", "O1", "prediction"), default=None,
                   help="D: log det of the prior-augmented information (default); O1: product of the singular "
                        "values; prediction: tool-point error left over the study workspaces")
    g.add_argument("--noise-um", type=float, default=None, help="noise of the planned measurements, um (default 5)")
    g.add_argument("--noise-deg", type=float, default=None, help="noise of pose angles, deg (default 0.001)")
    g = p.add_argument_group("hkmu calibrate study [MACHINE]")
    g.add_argument("--machines", type=int, default=None,
                   help=f"machines of the main case (default 200; quick 20; at most {MAX_MACHINES})")
    g.add_argument("--quick", action="store_true", help="20 machines, coarse grids (seconds)")
    g.add_argument("--processes", type=int, default=None, metavar="N",
                   help="forked processes sharing the cases (default: $HKMU_PROCESSES, else one per usable core, "
                        f"on Linux; 0 or 1: this process only; 0..{MAX_PROCESSES})")
    add_engine_options(g, "the study's cases (one task per case)", default=None)


def argparse_suppress():
    import argparse

    return argparse.SUPPRESS
