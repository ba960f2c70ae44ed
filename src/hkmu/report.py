"""Reports: atomic output files, tables as CSV/Markdown, and the whole study (``hkmu reproduce``).

Every file is written to a temporary name and renamed, and the study into a temporary
folder that replaces the target only when complete: nothing half-written is left behind.
"""

from __future__ import annotations

import base64
import html
import json
import math
import os
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from .exceptions import HkmuError, UsageError


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write(path: str | Path, writer: Callable, binary: bool = False) -> Path:
    """Write ``path`` through ``writer(file)`` into a temporary file, then rename it.

    On any exception the temporary file is removed and ``path`` is left untouched.

    Raises
    ------
    HkmuError
        ``<path>: cannot write (<reason>)`` when the file system refuses (no permission, no
        space, a file where a folder is needed).
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise HkmuError(str(path), f"cannot write ({exc.strerror or exc})") from None
    try:
        with os.fdopen(fd, "wb" if binary else "w", **({} if binary else {"encoding": "utf-8"})) as f:
            writer(f)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the usual permissions
        os.replace(tmp, path)
    except BaseException as exc:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(exc, OSError):
            raise HkmuError(str(path), f"cannot write ({exc.strerror or exc})") from None
        raise
    return path


# ---------------------------------------------------------------------------------------
# Output destinations: checked before any work
# ---------------------------------------------------------------------------------------


def _exists(path: Path, argument: str) -> bool:
    try:
        return path.exists() or path.is_symlink()
    except OSError as exc:  # e.g. no permission to look
        raise UsageError(argument, f"{path}: cannot check ({exc.strerror or exc})") from None


def _check_parent(path: Path, argument: str) -> None:
    """The nearest existing ancestor of ``path`` is a folder where files can be created."""
    anc = path.parent
    while not _exists(anc, argument) and anc != anc.parent:
        anc = anc.parent
    if not anc.is_dir():
        raise UsageError(argument, f"{path}: lies under {anc}, which is not a folder")
    try:  # the one reliable test (read-only file systems, /proc, permissions as any user)
        fd, probe = tempfile.mkstemp(prefix=".hkmu-probe-", dir=anc)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise UsageError(argument, f"{path}: cannot write in {anc} ({exc.strerror or exc})") from None


def check_output_file(path: str | Path, argument: str) -> Path:
    """Refuse an output file that cannot be written, before any work.

    ``path`` may be a new file or an existing regular file (it is replaced: the user named
    it); a folder, a device, a FIFO, a broken link or a path under a file is refused.

    Raises
    ------
    UsageError
        ``<argument>: <path>: <what is wrong>``.
    """
    path = Path(path)
    if _exists(path, argument):
        if not path.is_file():
            raise UsageError(argument, f"{path}: exists and is not a regular file")
        if not os.access(path.parent, os.W_OK | os.X_OK):
            raise UsageError(argument, f"{path}: cannot write in {path.parent} (permission denied)")
    _check_parent(path, argument)
    return path


def check_output_dir(path: str | Path, argument: str, files=()) -> Path:
    """Refuse an output folder that cannot be written, before any work.

    ``path`` may be new (it is created when the results are written) or an existing folder;
    a regular file, a path under a file, an unwritable location and, for each name in
    ``files``, an existing entry that is not a regular file are refused.

    Raises
    ------
    UsageError
        ``<argument>: <path>: <what is wrong>``.
    """
    path = Path(path)
    if _exists(path, argument):
        if not path.is_dir():
            raise UsageError(argument, f"{path}: exists and is not a folder")
        _check_parent(path / "x", argument)
        for name in files:
            if _exists(path / name, argument) and not (path / name).is_file():
                raise UsageError(argument, f"{path / name}: exists and is not a regular file")
    else:
        _check_parent(path, argument)
    return path


REPORT_MARKERS = ("summary.json", "report.html")
"""Files that mark a folder as a previous report, which ``reproduce`` may replace."""
TMP_TAG = ".hkmu-tmp-"
"""Temporary study folders are named ``.<out>.hkmu-tmp-<pid>-<random>`` next to the output."""


def check_report_dir(path: str | Path, argument: str) -> Path:
    """:func:`check_output_dir` for a report that replaces the folder: an existing folder must
    be empty or a previous report (it holds ``summary.json`` or ``report.html``)."""
    path = check_output_dir(path, argument)
    if path.is_dir() and any(path.iterdir()) and not any((path / m).is_file() for m in REPORT_MARKERS):
        raise UsageError(argument, f"{path}: exists and is not an hkmu report (it would be replaced); "
                                   "name a new or empty folder")
    return path


def _remove_stale_temporaries(out_dir: Path) -> None:
    """Remove temporary folders of earlier runs for ``out_dir`` whose process is gone."""
    prefix = f".{out_dir.name}{TMP_TAG}"
    try:
        entries = list(out_dir.parent.iterdir())
    except OSError:
        return
    for p in entries:
        if not p.name.startswith(prefix) or not p.is_dir() or p.is_symlink():
            continue
        pid_text = p.name[len(prefix):].split("-", 1)[0]
        if pid_text.isdigit() and int(pid_text) != os.getpid() and not _process_alive(int(pid_text)):
            shutil.rmtree(p, ignore_errors=True)


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # exists, owned by someone else
        return True
    return True


# ---------------------------------------------------------------------------------------
# Tables as text
# ---------------------------------------------------------------------------------------


def accuracy_csv(result) -> str:
    """The per-pose statistics of an accuracy study as CSV text (um and deg)."""
    g = result.grid
    st = result.stats
    keys = [k for k in ("mean", "rms", "p", "max", "sem") if k in st["sigma_T"]]
    from .accuracy import PERCENTILE

    label = {"p": f"p{PERCENTILE:g}".replace(".", "")}
    head = ["z0_m", "psi_deg", "theta_deg", "x0_m", "y0_m", "reachable"]
    head += [f"sigma_T_{label.get(k, k)}_um" for k in keys] + [f"sigma_R_{label.get(k, k)}_deg" for k in keys]
    lines = [",".join(head)]
    for idx in np.ndindex(g.shape):
        pose = g.poses[idx]
        row = [f"{pose[4]:.6g}", f"{math.degrees(pose[0]):.6g}", f"{math.degrees(pose[1]):.6g}", f"{pose[2]:.6g}",
               f"{pose[3]:.6g}", str(int(g.reachable[idx]))]
        row += [("" if not np.isfinite(st["sigma_T"][k][idx]) else f"{st['sigma_T'][k][idx] * 1e6:.6g}") for k in keys]
        row += [("" if not np.isfinite(st["sigma_R"][k][idx]) else f"{math.degrees(st['sigma_R'][k][idx]):.6g}")
                for k in keys]
        lines.append(",".join(row))
    return "\n".join(lines) + "\n"


def tables_markdown(tables: dict) -> str:
    """Tables V-VII analogues as Markdown."""
    titles = {"V": "Table V analogue: gantry errors compensated through the parallel module",
              "VI": "Table VI analogue: single limb errors", "VII": "Table VII analogue: pairs of limb errors"}
    from . import paper

    t = paper.TYPICAL_POSE
    out = [f"# Actuator corrections at the typical pose (psi {t['psi_deg']:g} deg, theta {t['theta_deg']:g} deg, "
           f"x {t['x_m']:g}, y {t['y_m']:g}, z {t['z_m']:g} m)", "",
           "dd in um from the corrected pose (Eq 27) and the inverse kinematics; 'residual' is the exact terminal "
           "error left after applying them, relative to the uncompensated error (nonlinear model).", ""]
    for key in ("V", "VI", "VII"):
        out += [f"## {titles[key]}", ""]
        rows = tables[key]
        if not rows:
            out += ["(no transformable error of this kind)", ""]
            continue
        names = [k[3:-3] for k in _dd_keys(rows[0])]
        out += ["| error | level | " + " | ".join(f"d{n[1:]} (um)" if n.startswith("d") else n for n in names)
                + " | residual |", "|---|---|" + "---|" * len(names) + "---|"]
        for r in rows:
            out.append(f"| {r['error']} | {r['level']} | " + " | ".join(f"{r[k]:.2f}" for k in _dd_keys(r))
                       + f" | {r['residual_after_correction']:.1e} |")
        out.append("")
    return "\n".join(out)


def _dd_keys(row: dict) -> list[str]:
    """The correction columns of a Tables V-VII row, in actuator order (``dd_d1_um`` ...)."""
    return [k for k in row if k.startswith("dd_") and k.endswith("_um")]


def tables_csv(tables: dict) -> str:
    """Tables V-VII analogues as CSV (one table column)."""
    keys = next((_dd_keys(rows[0]) for rows in tables.values() if rows), [])
    lines = [",".join(["table", "error", "via", "level"] + keys + ["phi_needed_deg", "residual_after_correction"])]
    for key, rows in tables.items():
        for r in rows:
            lines.append(",".join([key, r["error"], r["via"], r["level"]] + [f"{r[k]:.6g}" for k in keys]
                                  + [f"{r['phi_needed_deg']:.3g}", f"{r['residual_after_correction']:.3g}"]))
    return "\n".join(lines) + "\n"



# ---------------------------------------------------------------------------------------
# The reproducible study (hkmu reproduce)
# ---------------------------------------------------------------------------------------



@dataclass
class StudySettings:
    """Sizes of the study: ``quick`` (coarse grids, 10^4 samples) or the paper's sizes."""

    samples: int = 100_000
    grid: int = 21
    seed: int = 0
    workspace_step_deg: float = 1.0
    workspace_step_m: float = 0.02
    validation_poses: int = 12
    identification_grid: int = 7
    nonlinear_machines: int = 20
    nonlinear_poses: int = 10

    @classmethod
    def quick(cls, samples: int | None = None) -> "StudySettings":
        return cls(samples=samples or 10_000, grid=7, workspace_step_deg=3.0, workspace_step_m=0.03,
                   validation_poses=3, identification_grid=5, nonlinear_machines=8, nonlinear_poses=4)


@dataclass
class Report:
    """Report content as blocks, rendered to Markdown and to self-contained HTML."""

    title: str
    blocks: list = field(default_factory=list)

    def h(self, level: int, text: str):
        self.blocks.append(("h", level, text))

    def p(self, text: str):
        self.blocks.append(("p", text))

    def note(self, text: str):
        self.blocks.append(("note", text))

    def table(self, headers, rows, caption: str = ""):
        self.blocks.append(("table", list(headers), [list(map(_cell, r)) for r in rows], caption))

    def figure(self, path: Path, caption: str):
        self.blocks.append(("figure", Path(path), caption))

    def markdown(self, base: Path) -> str:
        out = [f"# {self.title}", ""]
        for b in self.blocks:
            if b[0] == "h":
                out += ["#" * (b[1] + 1) + " " + b[2], ""]
            elif b[0] == "p":
                out += [b[1], ""]
            elif b[0] == "note":
                out += ["> " + b[1], ""]
            elif b[0] == "table":
                _, headers, rows, caption = b
                if caption:
                    out += [f"*{caption}*", ""]
                out.append("| " + " | ".join(headers) + " |")
                out.append("|" + "---|" * len(headers))
                out += ["| " + " | ".join(r) + " |" for r in rows]
                out.append("")
            elif b[0] == "figure":
                out += [f"![{b[2]}]({b[1].relative_to(base).as_posix()})", "", f"*{b[2]}*", ""]
        return "\n".join(out)

    def html(self) -> str:
        css = ("body{font-family:system-ui,sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;color:#222}"
               "table{border-collapse:collapse;margin:0.5em 0 1.5em}td,th{border:1px solid #bbb;padding:3px 8px;"
               "text-align:right}th{background:#eee}td:first-child{text-align:left}img{max-width:100%}"
               "blockquote{border-left:4px solid #e0a000;margin:0;padding:0.3em 1em;background:#fff8e6}"
               "figcaption{font-style:italic;color:#555;margin-bottom:1.5em}caption{font-style:italic;text-align:left}")
        out = ["<!DOCTYPE html>", "<html lang=\"en\"><head><meta charset=\"utf-8\">",
               f"<title>{html.escape(self.title)}</title><style>{css}</style></head><body>",
               f"<h1>{html.escape(self.title)}</h1>"]
        for b in self.blocks:
            if b[0] == "h":
                out.append(f"<h{b[1] + 1}>{html.escape(b[2])}</h{b[1] + 1}>")
            elif b[0] == "p":
                out.append(f"<p>{html.escape(b[1])}</p>")
            elif b[0] == "note":
                out.append(f"<blockquote>{html.escape(b[1])}</blockquote>")
            elif b[0] == "table":
                _, headers, rows, caption = b
                out.append("<table>" + (f"<caption>{html.escape(caption)}</caption>" if caption else ""))
                out.append("<tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in headers) + "</tr>")
                out += ["<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in rows]
                out.append("</table>")
            elif b[0] == "figure":
                data = base64.b64encode(b[1].read_bytes()).decode("ascii")
                out.append(f"<figure><img alt=\"{html.escape(b[2])}\" src=\"data:image/png;base64,{data}\">"
                           f"<figcaption>{html.escape(b[2])}</figcaption></figure>")
        out.append("</body></html>")
        return "\n".join(out)


def _cell(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        if not math.isfinite(v):
            return "-"
        return f"{v:.4g}"
    return str(v)


def _csv(path: Path, headers, rows) -> Path:
    def esc(c):
        s = _cell(c) if not isinstance(c, str) else c
        return f'"{s}"' if ("," in s or '"' in s) else s

    return atomic_write(path, lambda f: f.write("\n".join([",".join(headers)] + [",".join(esc(c) for c in r)
                                                                                  for r in rows]) + "\n"))


STAGES = ("workspace", "error model", "validation", "accuracy", "identification", "compensation", "report")


def reproduce(machine_path=None, out_dir: str | Path = "hkmu-out/reproduce", settings: StudySettings | None = None,
              progress=None) -> dict:
    """The whole study of the paper on one machine, written to ``out_dir``.

    Produces ``report.html`` (figures embedded), ``report.md``, every figure as PNG, every table
    as CSV and ``summary.json``.  Everything is written into a temporary folder next to
    ``out_dir`` (``.<name>.hkmu-tmp-<pid>-...``) that replaces it only when complete: a failed
    or interrupted run leaves the previous report (or nothing) in place, and later runs remove
    the temporary folders of runs that were killed.  ``out_dir`` must be new, empty or a
    previous report (see :func:`check_report_dir`).

    Parameters
    ----------
    machine_path : path, Machine or None
        Machine file (or a loaded machine); ``None`` for the shipped reference machine.
    settings : StudySettings
        Study sizes (default: the paper's, 10^5 samples on 21 x 21 grids).
    progress : callable(stage_name, stage_index, n_stages), optional

    Returns
    -------
    dict
        The summary (also written as ``summary.json``).
    """
    from . import paper
    from .machine import Machine, load_machine

    settings = settings or StudySettings()
    machine = machine_path if isinstance(machine_path, Machine) else load_machine(machine_path)  # validate first
    out_dir = check_report_dir(out_dir, "out_dir")
    _remove_stale_temporaries(out_dir)
    try:
        out_dir.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}{TMP_TAG}{os.getpid()}-", dir=out_dir.parent))
    except OSError as exc:
        raise HkmuError(str(out_dir), f"cannot write ({exc.strerror or exc})") from None
    os.chmod(tmp, 0o777 & ~_umask())
    try:
        summary = _run_study(machine, tmp, settings, progress, paper)
        _replace_dir(tmp, out_dir)
    except BaseException:  # also KeyboardInterrupt: nothing half-written is left behind
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return summary


def _replace_dir(new: Path, out_dir: Path) -> None:
    """Put the finished folder ``new`` at ``out_dir``; a previous report there is removed."""
    if not out_dir.exists():
        os.replace(new, out_dir)
        return
    old = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}{TMP_TAG}{os.getpid()}-old-", dir=out_dir.parent))
    os.replace(out_dir, old)  # onto the empty folder just made: no name of the user's is touched
    try:
        os.replace(new, out_dir)
    except BaseException:
        os.replace(old, out_dir)
        raise
    shutil.rmtree(old, ignore_errors=True)


def _run_study(machine, out: Path, s: StudySettings, progress, paper) -> dict:  # noqa: C901 (one straight pipeline)
    from . import plots
    from .accuracy import accuracy_study
    from .compensation import compensation_study, exact_machine_compensation
    from .errors import ErrorModel, minimality, rule_differences
    from .identification import (
        compare_with_paper,
        correction_tables,
        machine_method,
        modified_projection_method,
        projection_method,
        sample_poses,
    )
    from .validation import random_reachable_poses, tolerance_check, validate
    from .workspace import plane_coverage, scan_workspace

    timings = {}
    fig_dir, tab_dir = out / "figures", out / "tables"
    fig_dir.mkdir()
    tab_dir.mkdir()
    rep = Report(f"Geometric accuracy study: {machine.name}")
    summary = {"machine": machine.name, "settings": s.__dict__.copy()}

    def stage(k):
        if progress is not None:
            progress(STAGES[k], k, len(STAGES))
        return time.perf_counter()

    rep.p("Reproduction, with hkmu, of Shen, Tang, Ye & Zhang (Robotica 2024), 'Geometric error modeling and source "
          "error identification methodology for a serial-parallel hybrid kinematic machining unit with five axis', "
          "and what the paper does not have: exact nonlinear validation, exact statistics, whole-machine "
          "compensability. The paper's tables and figures are lost; its dimensions (Table I) and tolerances "
          "(Tables II-IV) are reconstructed, so its numbers are compared with ours for order and trend, not digit.")
    rep.p(f"Study sizes: {s.samples:,} Monte Carlo machines (seed {s.seed}), {s.grid} x {s.grid} points per plane.")

    # ---- 1. machine and workspace (Table I, Figs 1-3) --------------------------------
    t = stage(0)
    rep.h(1, "1. The machine (Table I, Figures 1-2)")
    d = machine.to_dict()
    dims = d.get("derived", {})
    rows = [["r_a (base radius)", dims.get("r_a_m"), "m"], ["r_b (platform radius)", dims.get("r_b_m"), "m"],
            ["a (link length)", dims.get("a_m"), "m"], ["slider strokes d1..d3", str(machine.limbs[0].stroke), "m"],
            ["gantry strokes d4, d5", str([a.stroke for a in machine.serial_axes]), "m"],
            ["base height (Eq 2)", machine.base_height, "m"],
            ["R / U / S joint limits", f"{d['joint_limits']['revolute_deg']:g} / {d['joint_limits']['universal_deg']}"
                                        f" / {d['joint_limits']['spherical_deg']:g}", "deg"]]
    rep.table(["parameter", "value", "unit"], rows, "Table I analogue (reconstructed: the paper's Table I is lost)")
    _csv(tab_dir / "table_I_machine.csv", ["parameter", "value", "unit"], rows)
    if machine.notes:
        rep.note(machine.notes)
    rep.figure(plots.plot_machine(machine, fig_dir / "fig1_2_machine_frames.png"),
               "Figures 1-2 analogue: the unit and the local frames that define the source errors")
    scan = scan_workspace(machine, step_deg=s.workspace_step_deg, step_m=s.workspace_step_m)
    rep.h(2, "Workspace (Figure 3)")
    rows = [[k, scan.ranges[k][0], scan.ranges[k][1], v[0], v[1]] for k, v in paper.WORKSPACE_RANGES.items()]
    rep.table(["coordinate", "ours min", "ours max", "paper min", "paper max"], rows, "Reachable ranges")
    _csv(tab_dir / "workspace_ranges.csv", ["coordinate", "ours_min", "ours_max", "paper_min", "paper_max"], rows)
    cov = plane_coverage(machine)
    rep.figure(plots.plot_workspace(machine, scan, fig_dir / "fig3_workspace.png"), "Figure 3 analogue: workspace")
    tilt = _link_tilt_spread(machine)
    rep.note(f"The orientation grid is not fully reachable: at psi = 40 deg the parasitic motion y = -r_b s(psi) "
             f"s(theta) changes limb 1's link tilt by {tilt:.1f} deg over theta in [-52, 52] deg, so a U-joint limit "
             f"that bounds psi near the paper's 40 deg also cuts corners of the +-40 x +-40 deg grid. Reachable share "
             "per plane: " + ", ".join(f"z0 = {k} m: {100 * v:.0f}%" for k, v in cov.items()) + ".")
    summary["workspace"] = {k: list(v) for k, v in scan.ranges.items()} | {"orientation_grid_coverage": cov}
    timings["workspace"] = time.perf_counter() - t

    # ---- 2. error model ------------------------------------------------------------
    t = stage(1)
    model = ErrorModel(machine)
    rep.h(1, "2. Error model (Eqs 12-24)")
    counts = {}
    for e in model.errors:
        if e.kind == "source":
            counts[e.limb] = counts.get(e.limb, 0) + 1
    rows = [[f"limb {k}" if k != "4" else "gantries", counts.get(k, 0), v] for k, v in paper.ERRORS_PER_LIMB.items()]
    rows.append(["total", sum(counts.values()), paper.N_SOURCE_ERRORS])
    rep.table(["module", "source errors (ours)", "paper (Eqs 13-15)"], rows, "Source errors after redundancy elimination")
    diff = rule_differences(machine)
    if diff["rules_only"] or diff["file_only"]:
        dup = _rule_only_duplicates(machine, diff["rules_only"])
        rep.p("The elimination rules of Sec 2.2 applied literally also keep " + (", ".join(diff["rules_only"]) or
              "nothing") + " and drop " + (", ".join(diff["file_only"]) or "nothing") + " of the machine file's "
              "lists, which are used. " + "; ".join(f"{a} equals {b} at every sampled pose" for a, b in dup.items())
              + ("." if dup else ""))
    else:
        rep.p("The machine file's error lists are those of the elimination rules of Sec 2.2.")
    err_rows = [[e.name, e.module, e.limb, e.frame, e.component, e.kind,
                 (math.degrees(e.tolerance) if e.unit == "rad" else e.tolerance * 1e3),
                 "deg" if e.unit == "rad" else "mm"] for e in model.errors]
    _csv(tab_dir / "tables_II_IV_tolerances.csv", ["name", "module", "limb", "frame", "component", "kind",
                                                    "tolerance", "unit"], err_rows)
    tol = machine.tolerances
    rep.table(["kind", "parallel module", "serial module"],
              [["position (mm)", tol.position["parallel"] * 1e3, tol.position["serial"] * 1e3],
               ["orientation (deg)", math.degrees(tol.angle["parallel"]), math.degrees(tol.angle["serial"])],
               ["zero offsets (mm)", tol.zero_offset * 1e3, tol.zero_offset * 1e3]],
              f"Tables II-IV analogue: tolerances (engineering defaults; the paper's are lost); sigma = tol x "
              f"{tol.sigma_fraction:.4g}")
    mm = {cl: minimality(ErrorModel(machine, cl), random_reachable_poses(machine, 200, seed=1))
          for cl in ("paper", "lstsq")}
    rep.p(f"Minimality: J stacked over {mm['paper']['n_poses']} poses has rank {mm['paper']['rank']} of "
          f"{mm['paper']['n_errors']} (paper closure) and "
          f"{mm['lstsq']['rank']} (lstsq closure); the gantries alone rank {mm['paper']['rank_by_module']['serial']} "
          f"(Everett's 4 n_R + 2 n_P + 6 = 10 for a PP chain). {len(mm['paper']['no_effect'])} errors have no "
          "first-order effect in the paper closure: " + ", ".join(mm["paper"]["no_effect"]) + ".")
    summary["error_model"] = {"n_source": sum(counts.values()), "per_limb": counts, "rules_only": diff["rules_only"],
                              "minimality": {cl: {k: v[k] for k in ("rank", "no_effect", "rank_by_module")}
                                             for cl, v in mm.items()}}
    timings["error model"] = time.perf_counter() - t

    # ---- 3. validation (ours) -------------------------------------------------------
    t = stage(2)
    poses = random_reachable_poses(machine, s.validation_poses, seed=s.seed)
    val = validate(model, poses)
    val["tolerance_sized"] = tolerance_check(model, poses, seed=s.seed)
    val_l = validate(ErrorModel(machine, "lstsq"), poses)
    rep.h(1, "3. Linear model against the exact nonlinear model (not in the paper)")
    rep.p("The exact model rebuilds the machine with every local frame displaced by a finite transform and closes "
          "the loops numerically: for the paper closure each U joint is released about the normal of its axes (the "
          "dropped couple); for the lstsq closure every limb gets virtual compliant joints dual to its constraint "
          "wrenches and the pose minimises the same weighted violations as the linear least squares.")
    rows = [[f"{sz:.0e}", a, b] for sz, a, b in zip(val["sizes"], val["max_rel_disagreement"],
                                                   val_l["max_rel_disagreement"])]
    rep.table(["error size (m or rad)", "worst relative disagreement, paper closure", "lstsq closure"], rows)
    _csv(tab_dir / "validation.csv", ["size", "max_rel_disagreement_paper", "max_rel_disagreement_lstsq"], rows)
    rep.figure(plots.plot_validation(val, fig_dir / "validation.png"),
               "Every error at every sampled pose: the disagreement shrinks linearly with the error size")
    ts = val["tolerance_sized"]
    rep.p(f"At tolerance size the worst single error disagrees by {ts['max_rel_single']:.1e} and all errors at once "
          f"by {ts['max_rel_combined']:.1e}; loop-closure residual {val['max_closure_residual']:.1e}.")
    summary["validation"] = {k: val[k] for k in ("sizes", "max_rel_disagreement", "max_closure_residual")} | {
        "tolerance_sized": ts, "lstsq": {k: val_l[k] for k in ("max_rel_disagreement", "max_closure_residual")}}
    timings["validation"] = time.perf_counter() - t

    # ---- 4. accuracy maps (Eq 25, Figs 4-5) ------------------------------------------
    t = stage(3)
    rep.h(1, "4. Composite error indices over the workspaces (Eq 25, Figures 4-5)")
    summary["accuracy"] = {}
    acc_rows = []
    masked_exact = {}
    for k, ws in enumerate(("orientation", "position")):
        res = accuracy_study(model, ws, method="mc", samples=s.samples, seed=s.seed, n=s.grid)
        ex = accuracy_study(model, ws, method="exact", n=s.grid, grid=res.grid)
        masked_exact[ws] = _masked_comparison(model, res.grid, ex)
        sm, se = res.summary(), ex.summary()
        summary["accuracy"][ws] = {"mc": sm, "exact": {k2: se[k2] for k2 in ("sigma_T_um", "sigma_R_deg", "planes")}}
        ref = paper.CEI[ws]
        acc_rows += [[ws, "sigma_T (um)", sm["sigma_T_um"]["mean"], sm["sigma_T_um"]["max"], se["sigma_T_um"]["mean"],
                      se["sigma_T_um"]["max"], ref["sigma_T_um"]["mean"], ref["sigma_T_um"]["max"]],
                     [ws, "sigma_R (deg)", sm["sigma_R_deg"]["mean"], sm["sigma_R_deg"]["max"],
                      se["sigma_R_deg"]["mean"], se["sigma_R_deg"]["max"], ref["sigma_R_deg"]["mean"],
                      ref["sigma_R_deg"]["max"]]]
        fig_no = 4 + k
        rep.figure(plots.plot_accuracy_maps(res, fig_dir / f"fig{fig_no}_{ws}_cei.png"),
                   f"Figure {fig_no} analogue: mean sigma_T and sigma_R over the {ws} workspace")
        rep.figure(plots.plot_contributions(res, fig_dir / f"{ws}_contributions.png"),
                   f"Which tolerances matter: shares of E sigma^2 over the {ws} workspace")
        atomic_write(tab_dir / f"{ws}_cei_grid.csv", lambda f, res=res: f.write(accuracy_csv(res)))
        c = sm["contributions"]
        rep.p(f"{ws.capitalize()} workspace: the parallel module carries {100 * c['parallel']:.0f}% of E sigma_T^2 "
              f"and {100 * c['sigma_R']['parallel']:.0f}% of E sigma_R^2; largest contributors "
              + ", ".join(f"{n} ({100 * v:.0f}%)" for n, v in c["top"][:4]) + f". {sm['masked']} of "
              f"{sm['masked'] + sm['evaluated']} grid poses are unreachable and masked.")
    headers = ["workspace", "index", "MC average", "MC maximum", "exact average", "exact maximum", "paper average",
               "paper maximum"]
    rep.table(headers, acc_rows, "Average and maximum over the grid of the per-pose mean (paper's values beside)")
    _csv(tab_dir / "cei_summary.csv", headers, acc_rows)
    ratios = {(ws, k, stat): summary["accuracy"][ws]["mc"][k][stat] / paper.CEI[ws][k][stat]
              for ws in ("orientation", "position") for k in ("sigma_T_um", "sigma_R_deg") for stat in ("mean", "max")}
    lo_hi = {k: (min(v for kk, v in ratios.items() if kk[1] == k), max(v for kk, v in ratios.items() if kk[1] == k))
             for k in ("sigma_T_um", "sigma_R_deg")}
    text = (f"Ours over the paper's (averages and maxima): sigma_T {lo_hi['sigma_T_um'][0]:.2f}-"
            f"{lo_hi['sigma_T_um'][1]:.2f}, sigma_R {lo_hi['sigma_R_deg'][0]:.2f}-{lo_hi['sigma_R_deg'][1]:.2f}; the "
            "level follows the tolerances, which are ours (the paper's are lost). ")
    for ws, res_ex in masked_exact.items():
        text += (f"{ws.capitalize()} grid: {res_ex['n_masked']} of {res_ex['n']} poses unreachable"
                 + (f" ({res_ex['n_y_stroke']} of them because |y0| exceeds the y-gantry stroke at psi = theta = 0)"
                    if res_ex["n_y_stroke"] else "")
                 + (f"; where their error map exists, their mean sigma_T reaches {res_ex['masked_max_um']:.1f} um "
                    f"against {res_ex['reachable_max_um']:.1f} um on reachable poses" if res_ex["masked_max_um"] else "")
                 + ". ")
    rep.note(text + "The trends can be read in the figures: symmetry about psi = 0 and x = 0, change away from home "
             "and with z, and the module shares above.")
    timings["accuracy"] = time.perf_counter() - t

    # ---- 5. identification (Eqs 26-28, Figs 6-7, Tables V-VII) ----------------------
    t = stage(4)
    rep.h(1, "5. Source error identification (Eqs 26-28, Figures 6-7, Tables V-VII)")
    id_poses = sample_poses(machine, s.identification_grid)
    proj = projection_method(model, id_poses)
    mod = modified_projection_method(model, id_poses, projection=proj)
    mod_a = modified_projection_method(model, id_poses, projection=proj, parallel_rule="actuators")
    mach = machine_method(model, id_poses)
    summary["counts"] = {"projection": proj.to_dict()["counts"], "modified": mod.to_dict()["counts"],
                         "modified_actuators": mod_a.to_dict()["counts"], "machine": mach.to_dict()["counts"],
                         "paper_projection": paper.COUNTS_PROJECTION, "paper_modified": paper.COUNTS_MODIFIED}
    pc, pm = paper.COUNTS_PROJECTION, paper.COUNTS_MODIFIED
    rows = [["projection (Eq 26)", len(proj.compensable), len(proj.noncompensable), pc["compensable"],
             pc["noncompensable"]],
            ["modified (Eq 28)", len(mod.compensable), len(mod.noncompensable), pm["compensable"], pm["noncompensable"]],
            ["modified, limb errors along all actuators", len(mod_a.compensable), len(mod_a.noncompensable), "-", "-"],
            ["whole machine (ours, first order)", len(mach.compensable), len(mach.noncompensable), "-", "-"]]
    rep.table(["method", "compensable", "noncompensable", "paper compensable", "paper noncompensable"], rows)
    _csv(tab_dir / "identification_counts.csv", ["method", "compensable", "noncompensable", "paper_compensable",
                                                 "paper_noncompensable"], rows)
    rep.figure(plots.plot_identification({"projection": summary["counts"]["projection"],
                                          "modified": summary["counts"]["modified"],
                                          "modified (all actuators)": summary["counts"]["modified_actuators"],
                                          "whole machine": summary["counts"]["machine"]},
                                         fig_dir / "fig6_7_identification.png",
                                         {"projection": pc["compensable"], "modified": pm["compensable"]}),
               "Figures 6-7 analogue: what each identification step finds")
    for res, label in ((proj, "Eq 26"), (mod, "Eq 28")):
        cmp = compare_with_paper(model, res)
        rows = [[r["name"], r["ours"], r["paper"], r["reason"]] for r in cmp["rows"] if not r["agree"]]
        rep.table(["error", "ours", "paper", "reason"], rows,
                  f"{res.method}: {cmp['n_agree']} of {cmp['n_errors']} in the paper's class ({label}); the differences")
        _csv(tab_dir / f"{res.method}_vs_paper.csv", ["name", "ours", "paper", "agree", "reason"],
             [[r["name"], r["ours"], r["paper"], int(r["agree"]), r["reason"]] for r in cmp["rows"]])
        summary["counts"][f"{res.method}_agree_with_paper"] = cmp["n_agree"]
    tr = mod.extra["transformable"]
    rep.p("Transformable errors (modified method): " + ", ".join(
        f"{k} (via {v['via']}" + (f", leaves {v['combined_noncompensable']})" if v["via"] == "partner" else ")")
        for k, v in tr.items()) + ".")
    serial_tr = sorted(n for n, v in tr.items() if v["via"] == "parallel"
                       and model.errors[model.names.index(n)].module == "serial")
    paper_serial = sorted(paper.SERIAL_TRANSFORMABLE)
    ours_comb = sorted(mod.extra["combined"])
    paper_comb = sorted(n for n in paper.EQ28_NONCOMPENSABLE if "-" in n)
    limb3 = {label: sorted(n for n, v in res.extra["transformable"].items() if n.split("_")[1] == "3")
             for label, res in (("rule as stated", mod), ("all actuators", mod_a))}
    rep.note(f"Gantry errors made transformable: ours {', '.join(serial_tr) or 'none'}; the paper's (Sec 4.1) "
             f"{', '.join(paper_serial)} ({'the same set' if serial_tr == paper_serial else 'they differ'}). "
             f"Combined errors: ours {', '.join(ours_comb) or 'none'}; the paper's {', '.join(paper_comb)}. "
             f"Limb-3 errors the paper accepts (Sec 4.2): {', '.join(paper.PARALLEL_TRANSFORMABLE)}; ours with the "
             f"rule as stated: {', '.join(limb3['rule as stated']) or 'none'}; with the limb errors' terminal twists "
             f"judged against all five actuators: {len(limb3['all actuators'])} ({', '.join(limb3['all actuators'])}).")
    tables = correction_tables(model, mod)
    atomic_write(tab_dir / "tables_V_VII.csv", lambda f: f.write(tables_csv(tables)))
    atomic_write(tab_dir / "tables_V_VII.md", lambda f: f.write(tables_markdown(tables)))
    for key, title in (("V", "Table V analogue: gantry errors through the parallel module"),
                       ("VI", "Table VI analogue: single limb errors"), ("VII", "Table VII analogue: pairs")):
        keys = [k for k in (tables[key][0] if tables[key] else {}) if k.startswith("dd_")]
        rows = [[r["error"], r["level"]] + [r[k] for k in keys] + [r["residual_after_correction"]]
                for r in tables[key]]
        if rows:
            rep.table(["error", "level"] + [f"{k[3:-3]} (um)" for k in keys] + ["residual after"], rows,
                      title + " (typical pose; corrected pose, Eq 27, and inverse kinematics)")
        else:
            rep.p(f"{title}: no error of this kind is transformable under the stated rule.")
    rep.p(f"Whole machine (ours): {len(mach.compensable)} of {len(mach.compensable) + len(mach.noncompensable)} "
          f"source errors are compensable to first order by the five actuators and the free roll about the spindle "
          f"axis (largest residual {max(v['max_residual'] for v in mach.evidence.values()):.1e}); "
          f"{len(mach.extra['strain_inducing'])} errors of limbs "
          f"{', '.join(sorted({n.split('_')[1] for n in mach.extra['strain_inducing']})) or '(none)'} strain the "
          f"overconstrained head (their effect depends on how the overconstraint resolves: closure spread up to "
          f"{max((mach.evidence[n]['closure_spread'] for n in mach.extra['strain_inducing']), default=0.0):.2f}); "
          f"{len(mach.extra['not_identifiable'])} cannot be identified one by one from terminal measurements.")
    for res in (proj, mod, mach):
        atomic_write(out / "tables" / f"identify_{res.method}.json",
                     lambda f, res=res: f.write(json.dumps(res.to_dict(), indent=1, default=jsonable)))
    timings["identification"] = time.perf_counter() - t

    # ---- 6. compensation (Tables VIII-IX) -------------------------------------------
    t = stage(5)
    rep.h(1, "6. Compensation and comparison of the methods (Tables VIII-IX)")
    ident = {"projection": proj, "modified": mod}
    ident_a = {"projection": proj, "modified": mod_a}
    summary["compensation"] = {}
    tabs = {}
    rows = []
    no_zero = {}
    for ws in ("orientation", "position"):
        res = compensation_study(model, ident, ws, method="mc", samples=s.samples, seed=s.seed, n=s.grid)
        tab = res.table()
        no_zero[ws] = compensation_study(model, ident, ws, method="exact", n=s.grid, zero_offsets=False).table()
        if res.stroke_limited["machine"].any():
            rep.figure(plots.plot_stroke_limited(res, fig_dir / f"{ws}_stroke_limited.png"),
                       f"Poses of the {ws} grid where a 3-sigma whole-machine correction runs out of stroke")
        alt = compensation_study(model, ident_a, ws, method="exact", n=s.grid).table()["modified"]
        tab_ex = compensation_study(model, ident, ws, method="exact", n=s.grid).table()
        tabs[ws] = tab
        for m, row in tab.items():
            summary["compensation"].setdefault(m, {})[ws] = {k: {kk: row[k][kk] for kk in ("mean", "max")}
                                                             for k in ("sigma_T_um", "sigma_R_deg")}
            summary["compensation"][m][ws]["exact"] = {k: {kk: tab_ex[m][k][kk] for kk in ("mean", "max")}
                                                       for k in ("sigma_T_um", "sigma_R_deg")}
            summary["compensation"][m][ws]["stroke_limited_poses"] = row["stroke_limited_poses"]
            summary["compensation"][m][ws]["without_zero_offsets_exact"] = {
                k: {kk: no_zero[ws][m][k][kk] for kk in ("mean", "max")} for k in ("sigma_T_um", "sigma_R_deg")}
            summary["compensation"][m][ws]["sigma_R_cut_deg"] = {kk: row["sigma_R_cut_deg"][kk] for kk in ("mean", "max")}
            rows.append([ws, m, row["sigma_T_um"]["mean"], row["sigma_T_um"]["max"], row["sigma_R_deg"]["mean"],
                         row["sigma_R_deg"]["max"], row["sigma_R_cut_deg"]["mean"], row["sigma_R_cut_deg"]["max"],
                         row["sigma_T_um"].get("improvement_over_projection_mean_pct"),
                         row["sigma_T_um"].get("improvement_over_projection_max_pct"),
                         row["sigma_R_deg"].get("improvement_over_projection_mean_pct"),
                         row["sigma_R_deg"].get("improvement_over_projection_max_pct"),
                         row["stroke_limited_poses"]])
        summary["compensation"].setdefault("modified_actuators", {})[ws] = {
            k: {kk: alt[k][kk] for kk in ("mean", "max")} for k in ("sigma_T_um", "sigma_R_deg")} | {
            "improvement_over_projection_pct": {k: {kk: alt[k].get(f"improvement_over_projection_{kk}_pct")
                                                    for kk in ("mean", "max")} for k in ("sigma_T_um", "sigma_R_deg")}}
        rows.append([ws, "modified (all actuators), exact", alt["sigma_T_um"]["mean"], alt["sigma_T_um"]["max"],
                     alt["sigma_R_deg"]["mean"], alt["sigma_R_deg"]["max"], alt["sigma_R_cut_deg"]["mean"],
                     alt["sigma_R_cut_deg"]["max"],
                     alt["sigma_T_um"].get("improvement_over_projection_mean_pct"),
                     alt["sigma_T_um"].get("improvement_over_projection_max_pct"),
                     alt["sigma_R_deg"].get("improvement_over_projection_mean_pct"),
                     alt["sigma_R_deg"].get("improvement_over_projection_max_pct"), "-"])
    headers = ["workspace", "method", "sigma_T avg (um)", "sigma_T max (um)", "sigma_R avg (deg)", "sigma_R max (deg)",
               "sigma_R, roll discounted, avg (deg)", "max (deg)", "T avg vs projection (%)",
               "T max vs projection (%)", "R avg vs projection (%)",
               "R max vs projection (%)", "stroke-limited poses"]
    rep.table(headers, rows, "Tables VIII-IX analogue: residual after compensation (Monte Carlo, same machines for "
                             "every method; zero offsets calibrated); improvement = reduction relative to the "
                             "projection method's residual. sigma_R is Eq 25's, except that the whole machine uses the "
                             "free roll about the spindle axis; the roll-discounted columns (exact) compare all methods "
                             "alike")
    _csv(tab_dir / "tables_VIII_IX_compensation.csv", headers, rows)
    nz_rows = [[ws, m, r["sigma_T_um"]["mean"], r["sigma_T_um"]["max"], r["sigma_R_deg"]["mean"], r["sigma_R_deg"]["max"]]
               for ws, t in no_zero.items() for m, r in t.items()]
    nz_headers = ["workspace", "method", "sigma_T avg (um)", "sigma_T max (um)", "sigma_R avg (deg)", "sigma_R max (deg)"]
    rep.table(nz_headers, nz_rows, "The same with the zero offsets left uncalibrated (exact statistics)")
    _csv(tab_dir / "compensation_without_zero_offsets.csv", nz_headers, nz_rows)
    rep.figure(plots.plot_compensation(tabs, fig_dir / "tables_VIII_IX_compensation.png"),
               "Residual indices after compensating each method's compensable set")
    imp = paper.COMPENSATION_IMPROVEMENT_PCT
    m_o, m_p = tabs["orientation"]["modified"], tabs["position"]["modified"]
    a_o = summary["compensation"]["modified_actuators"]["orientation"]["improvement_over_projection_pct"]
    a_p = summary["compensation"]["modified_actuators"]["position"]["improvement_over_projection_pct"]
    rep.table(["quantity", "paper", "ours (rule as stated)", "ours (all actuators)"], [
        ["orientation: mean sigma_T, modified vs projection (%)", imp["orientation"]["sigma_T"]["mean"],
         m_o["sigma_T_um"].get("improvement_over_projection_mean_pct"), a_o["sigma_T_um"]["mean"]],
        ["orientation: max sigma_T (%)", imp["orientation"]["sigma_T"]["max"],
         m_o["sigma_T_um"].get("improvement_over_projection_max_pct"), a_o["sigma_T_um"]["max"]],
        ["position: mean sigma_R (%)", imp["position"]["sigma_R"]["mean"],
         m_p["sigma_R_deg"].get("improvement_over_projection_mean_pct"), a_p["sigma_R_deg"]["mean"]],
        ["position: max sigma_R (%)", imp["position"]["sigma_R"]["max"],
         m_p["sigma_R_deg"].get("improvement_over_projection_max_pct"), a_p["sigma_R_deg"]["max"]]],
        "The paper's headline numbers next to ours")
    nl_poses = random_reachable_poses(machine, s.nonlinear_poses, seed=s.seed + 5)
    nl = exact_machine_compensation(model, nl_poses, n_machines=s.nonlinear_machines, seed=s.seed + 1)
    summary["compensation"]["machine"]["exact_nonlinear"] = nl
    rep.p(f"Whole-machine compensation in the exact nonlinear model ({nl['n_cases']} machines x poses): max sigma_T "
          f"{nl['uncompensated'][0]:.1f} um uncompensated, {nl['first_order_correction'][0]:.3g} um after the "
          f"first-order correction (a second-order residual), {nl['iterated_correction'][0]:.2g} um after "
          f"{nl['iterations']} Newton steps; sigma_R {nl['uncompensated'][1]:.3g} -> {nl['first_order_correction'][1]:.2g} -> "
          f"{nl['iterated_correction'][1]:.2g} deg (roll about the spindle axis discounted).")
    top = summary["accuracy"]["orientation"]["mc"]["contributions"]["top"][:3]
    cls = {n: ("compensable" if n in mod.compensable else "noncompensable") for n, _ in top}
    rep.note("The largest contributors to sigma_T over the orientation workspace are " + ", ".join(
        f"{n} ({100 * v:.0f}%, {cls[n]} for the modified method)" for n, v in top) + ". What a method cannot "
        "compensate among these bounds its gain; the paper's gains depend on its lost tolerances, which decide its "
        "dominant errors.")
    timings["compensation"] = time.perf_counter() - t

    # ---- 7. write ------------------------------------------------------------------
    t = stage(6)
    timings["report"] = 0.0
    summary["timings_s"] = timings
    rep.h(1, "Run")
    rep.table(["stage", "time (s)"], [[k, v] for k, v in timings.items() if k != "report"])
    atomic_write(out / "report.md", lambda f: f.write(rep.markdown(out)))
    atomic_write(out / "report.html", lambda f: f.write(rep.html()))
    timings["report"] = time.perf_counter() - t
    atomic_write(out / "summary.json", lambda f: f.write(json.dumps(summary, indent=2, default=jsonable)))
    return summary


def _rule_only_duplicates(machine, names) -> dict:
    """For errors only the literal rules keep: the paper-list error with the same (or opposite) column."""
    import copy

    from .errors import ErrorModel
    from .machine import machine_from_dict
    from .validation import random_reachable_poses

    if not names:
        return {}
    raw = copy.deepcopy(machine.raw)
    for lb in raw.get("limbs", []):
        lb.pop("errors", None)
    raw.get("serial", {}).pop("errors", None)
    rules = ErrorModel(machine_from_dict(raw, machine.source), "lstsq")
    J = rules(random_reachable_poses(machine, 20, seed=3)).J
    out = {}
    for a in names:
        ja = J[..., rules.names.index(a)]
        for b in rules.names:
            if b in names:
                continue
            jb = J[..., rules.names.index(b)]
            for sign, label in ((1.0, b), (-1.0, f"minus {b}")):
                if np.abs(ja - sign * jb).max() < 1e-12 * max(np.abs(ja).max(), 1e-300):
                    out[a] = label
                    break
            if a in out:
                break
    return out


def _masked_comparison(model, grid, exact_result) -> dict:
    """How the masked (unreachable) poses of a grid compare: counts and exact mean sigma_T where the map exists."""
    from .kinematics import inverse_kinematics

    masked = ~grid.reachable
    poses = grid.poses[masked]
    stroke = model.machine.serial_axes[0].stroke if model.machine.serial_axes[0].name == "d4" else None
    n_y = int((np.abs(poses[:, 3]) > max(abs(stroke[0]), abs(stroke[1])) + 1e-12).sum()) if stroke else 0
    out = {"n": int(grid.reachable.size), "n_masked": int(masked.sum()), "n_y_stroke": n_y, "masked_max_um": None,
           "reachable_max_um": float(np.nanmax(exact_result.stats["sigma_T"]["mean"]) * 1e6)}
    if len(poses):
        ik = inverse_kinematics(model.machine, poses, check=False)
        ok = np.all(np.isfinite(ik.d), axis=-1)
        if ok.any():
            from .accuracy import exact_stats

            st = exact_stats(model(poses[ok]).J, model.sigmas)
            out["masked_max_um"] = float(st["sigma_T"]["mean"].max() * 1e6)
    return out


def _link_tilt_spread(machine, psi_deg: float = 40.0, theta_deg: float = 52.0) -> float:
    """Spread (deg) of limb 1's R-joint angle over theta in [-theta_deg, theta_deg] at psi = psi_deg."""
    from .kinematics import inverse_kinematics

    th = np.radians(np.linspace(-theta_deg, theta_deg, 105))
    pose = np.column_stack([np.full_like(th, math.radians(psi_deg)), th, 0 * th, 0 * th, 0.3 + 0 * th])
    r = inverse_kinematics(machine, pose).joint_angles["revolute"][:, 0]
    return float(np.degrees(np.nanmax(r) - np.nanmin(r)))


def jsonable(o):
    """``json.dumps`` default for numpy scalars and arrays and paths."""
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(type(o).__name__)
