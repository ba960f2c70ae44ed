"""The whole study as a list of stages (``hkmu reproduce``), and the report it writes.

Each stage is one function ``stage_<name>(ctx) -> <Section>``: it calls the module that does
the work and returns a typed result (a dataclass) with two methods, ``summary()`` (its numbers
for ``summary.json``, under the stage's key) and ``render(out)`` (its part of the report:
text, tables, figures and CSV files).  :data:`STAGES` lists them in order; one loop
(:func:`_run_study`) runs them, reports progress and times each.  A stage may read the results
of earlier ones (``ctx.get(AccuracySection)``); nothing reaches back.  Adding a stage is one
function (and its result type) and one line in :data:`STAGES`.

Everything is written into a temporary folder that replaces the output folder only when the
study is complete (:func:`hkmu.core.files.replaced_dir`): nothing half-written is left behind.
"""

from __future__ import annotations

import base64
import copy
import html
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import Any, Protocol, TypeVar

import numpy as np

from hkmu import paper
from hkmu.calibration.motion import CorrectionStudy, correction_study
from hkmu.calibration.study import CalibrationStudy, calibration_study
from hkmu.calibration.study import StudySettings as CalibrationSettings
from hkmu.core.files import (  # noqa: F401 (re-exported: where they lived before hkmu.core.files)
    REPORT_MARKERS,
    TMP_TAG,
    atomic_write,
    check_output_dir,
    check_output_file,
    check_report_dir,
    jsonable,
    replaced_dir,
    write_csv,
    write_json,
    write_text,
)
from hkmu.core.forked import ChildPool
from hkmu.design.tolerancing import ToleranceReport, tolerance_report
from hkmu.geometry.kinematics import inverse_kinematics
from hkmu.geometry.machine import Machine, Tolerances
from hkmu.geometry.machine_file import load_machine, machine_from_dict
from hkmu.geometry.workspace import WorkspaceScan, plane_coverage, scan_workspace
from hkmu.io import plots
from hkmu.io.tables import (
    PAPER_COMPARISON_HEADER,
    accuracy_table,
    calibration_study_table,
    correction_table,
    dd_keys,
    minimality_by_closure,
    paper_comparison_rows,
    tables_markdown,
)
from hkmu.model.errors import ErrorModel, rule_differences
from hkmu.model.validation import random_reachable_poses, tolerance_check, validate
from hkmu.statistics.accuracy import AccuracyResult, accuracy_study, exact_stats
from hkmu.statistics.compensation import compensation_study, exact_machine_compensation
from hkmu.statistics.identification import (
    Identification,
    compare_with_paper,
    correction_tables,
    machine_method,
    modified_projection_method,
    projection_method,
    sample_poses,
)

WORKSPACES = ("orientation", "position")
INDICES = ("sigma_T_um", "sigma_R_deg")

# ---------------------------------------------------------------------------------------
# The report document
# ---------------------------------------------------------------------------------------


@dataclass
class Report:
    """Report content as blocks, rendered to Markdown and to self-contained HTML.

    With ``numbered``, level-1 headings are numbered in order (``3. Validation``) unless
    added with ``number=False``.
    """

    title: str
    blocks: list = field(default_factory=list)
    numbered: bool = False
    sections: int = 0

    def h(self, level: int, text: str, number: bool = True):
        if level == 1 and self.numbered and number:
            self.sections += 1
            text = f"{self.sections}. {text}"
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
            out += _markdown_block(b, base)
        return "\n".join(out)

    def html(self) -> str:
        out = ["<!DOCTYPE html>", "<html lang=\"en\"><head><meta charset=\"utf-8\">",
               f"<title>{html.escape(self.title)}</title><style>{_CSS}</style></head><body>",
               f"<h1>{html.escape(self.title)}</h1>"]
        for b in self.blocks:
            out += _html_block(b)
        out.append("</body></html>")
        return "\n".join(out)


_CSS = ("body{font-family:system-ui,sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;color:#222}"
        ".scroll{overflow-x:auto;max-width:100%;margin:0.5em 0 1.5em}table{border-collapse:collapse}"
        "td,th{border:1px solid #bbb;padding:3px 8px;"
        "text-align:right}th{background:#eee}td:first-child{text-align:left}img{max-width:100%}"
        "blockquote{border-left:4px solid #e0a000;margin:0;padding:0.3em 1em;background:#fff8e6}"
        "figcaption{font-style:italic;color:#555;margin-bottom:1.5em}caption{font-style:italic;text-align:left}")


def _markdown_block(b: tuple, base: Path) -> list[str]:
    kind = b[0]
    if kind == "h":
        return ["#" * (b[1] + 1) + " " + b[2], ""]
    if kind == "p":
        return [b[1], ""]
    if kind == "note":
        return ["> " + b[1], ""]
    if kind == "table":
        _, headers, rows, caption = b
        return (([f"*{caption}*", ""] if caption else []) + ["| " + " | ".join(headers) + " |",
                                                              "|" + "---|" * len(headers)]
                + ["| " + " | ".join(r) + " |" for r in rows] + [""])
    return [f"![{b[2]}]({b[1].relative_to(base).as_posix()})", "", f"*{b[2]}*", ""]


def _html_block(b: tuple) -> list[str]:
    kind = b[0]
    if kind == "h":
        return [f"<h{b[1] + 1}>{html.escape(b[2])}</h{b[1] + 1}>"]
    if kind == "p":
        return [f"<p>{html.escape(b[1])}</p>"]
    if kind == "note":
        return [f"<blockquote>{html.escape(b[1])}</blockquote>"]
    if kind == "table":
        _, headers, rows, caption = b
        return (["<div class=\"scroll\"><table>" + (f"<caption>{html.escape(caption)}</caption>" if caption else ""),
                 "<tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in headers) + "</tr>"]
                + ["<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in rows]
                + ["</table></div>"])
    data = base64.b64encode(b[1].read_bytes()).decode("ascii")
    return [f"<figure><img alt=\"{html.escape(b[2])}\" src=\"data:image/png;base64,{data}\">"
            f"<figcaption>{html.escape(b[2])}</figcaption></figure>"]


def _cell(v) -> str:
    """A table cell as shown (and written to the report's CSV files): floats to 4 digits, ``-`` when undefined."""
    if v is None:
        return "-"
    if isinstance(v, float):
        if not math.isfinite(v):
            return "-"
        return f"{v:.4g}"
    return str(v)


# ---------------------------------------------------------------------------------------
# Settings, context, output, stages
# ---------------------------------------------------------------------------------------


@dataclass
class StudySettings:
    """Sizes of the study: ``quick`` (coarse grids, 10^4 samples) or the paper's sizes.

    ``calibration`` sizes the calibration study (its seed is the study's ``seed``); the
    tolerance stage allocates for ``tolerance_spec_um`` / ``tolerance_spec_deg`` (the per-pose
    mean of sigma_T and sigma_R at every pose of both grids) and fits the paper's figures from
    ``paper_fit_starts`` starts (one: on the shipped machine four starts, the default of
    ``hkmu tolerances --fit-paper``, reach the same optimum, misfit 1.62384176425 from each, in
    four times the time).  ``figures=False`` leaves the figures out (the numbers and tables are
    the same).
    """

    samples: int = 100_000
    grid: int = 21
    seed: int = 0
    workspace_step_deg: float = 1.0
    workspace_step_m: float = 0.02
    validation_poses: int = 12
    identification_grid: int = 7
    nonlinear_machines: int = 20
    nonlinear_poses: int = 10
    correction_machines: int = 20
    calibration: CalibrationSettings = field(default_factory=CalibrationSettings)
    tolerance_spec_um: float = 40.0
    tolerance_spec_deg: float = 0.01
    paper_fit_starts: int = 1
    figures: bool = True

    @classmethod
    def quick(cls, samples: int | None = None) -> StudySettings:
        return cls(samples=samples or 10_000, grid=7, workspace_step_deg=3.0, workspace_step_m=0.03,
                   validation_poses=3, identification_grid=5, nonlinear_machines=8, nonlinear_poses=4,
                   correction_machines=8, calibration=CalibrationSettings.quick(), paper_fit_starts=1)

    def calibration_settings(self) -> CalibrationSettings:
        """The calibration study's sizes with the study's seed."""
        return replace(self.calibration, seed=self.seed)

    def to_dict(self) -> dict:
        """JSON-ready (``summary.json``'s ``settings``)."""
        return asdict(self) | {"calibration": asdict(self.calibration_settings())}


Section = TypeVar("Section")


class StageResult(Protocol):
    """What a stage returns: its numbers and its part of the report."""

    def summary(self) -> dict: ...

    def render(self, out: StudyOutput) -> None: ...


@dataclass
class StudyContext:
    """What the stages share: the machine, the settings, the error model and earlier results."""

    machine: Machine
    settings: StudySettings
    results: dict = field(default_factory=dict)
    _model: ErrorModel | None = None

    @property
    def model(self) -> ErrorModel:
        """The machine's error model (paper closure, tool offset of the machine file)."""
        if self._model is None:
            self._model = ErrorModel(self.machine)
        return self._model

    def get(self, kind: type[Section]) -> Section:
        """The result of the earlier stage that returned a ``kind``."""
        return self.results[kind]


class StudyOutput:
    """Where a stage's result goes: the report's blocks, ``figures/`` and ``tables/``.

    :meth:`table` shows a table and, with ``csv=``, writes the same rows to ``tables/<csv>``,
    so that the report and its CSV files cannot disagree.
    """

    def __init__(self, root: Path, doc: Report, draw_figures: bool = True, pool: ChildPool | None = None,
                 paper_values: bool = True):
        self.root, self.doc, self.draw_figures = root, doc, draw_figures
        self.paper = paper_values  # the paper's values stand beside ours (its 2PRU-PRS unit only)
        self.figures, self.tables = root / "figures", root / "tables"
        self.pool = pool or ChildPool(0)

    def h(self, level: int, text: str) -> None:
        self.doc.h(level, text)

    def p(self, text: str) -> None:
        self.doc.p(text)

    def note(self, text: str) -> None:
        self.doc.note(text)

    def figure(self, name: str, draw: Callable[[Path], Path], caption: str) -> None:
        """``draw(figures/<name>)`` and show it, unless the settings say ``figures=False``."""
        if self.draw_figures:
            self.doc.figure(self.draw(name, draw), caption)

    def draw(self, name: str, draw: Callable[[Path], object]) -> Path:
        """``figures/<name>``, drawn by ``draw(path)`` in the pool's children (it may still be drawing)."""
        return self.pool.draw(draw, self.figures / name)

    def table(self, headers, rows, caption: str = "", csv: str | None = None, csv_headers=None) -> None:
        self.doc.table(headers, rows, caption)
        if csv is not None:
            self.csv(csv, csv_headers or headers, rows)

    def csv(self, name: str, headers, rows) -> Path:
        """``tables/<name>``: the rows' cells as the report shows them."""
        return write_csv(self.tables / name, headers, [[c if isinstance(c, str) else _cell(c) for c in r]
                                                       for r in rows])

    def text(self, name: str, text: str) -> Path:
        return write_text(self.tables / name, text)

    def json(self, name: str, obj) -> Path:
        return write_json(self.tables / name, obj)


@dataclass(frozen=True)
class Stage:
    """One stage of the study: ``run(ctx)`` returns its typed result; ``key`` is its place in ``summary.json``.

    ``alone``: the stage reads only the machine and the settings (no earlier result), so it may
    run in a child process from the start of the study, alongside the others (:mod:`hkmu.core.forked`).
    """

    name: str
    run: Callable[[StudyContext], StageResult]
    key: str
    alone: bool = False


# ---------------------------------------------------------------------------------------
# 1. The machine and its workspace (Table I, Figures 1-3)
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class WorkspaceSection:
    """Table I (the machine's dimensions), the reachable workspace (Figure 3), the reachable share
    of each orientation plane and the spread of limb 1's link tilt that limits it."""

    machine: Machine
    scan: WorkspaceScan
    coverage: dict
    link_tilt_deg: float | None  # the paper's layout only (the note on its grid's corners)

    def summary(self) -> dict:
        return {k: list(v) for k, v in self.scan.ranges.items()} | {"orientation_grid_coverage": self.coverage}

    def table_I(self) -> list[list]:
        m = self.machine
        d = m.to_dict()
        if "joint_limits" not in d:  # a head of joint chains: its topology, strokes and limits by joint
            return _head_table_I(m)
        dims, jl = d.get("derived", {}), d["joint_limits"]
        return [["r_a (base radius)", dims.get("r_a_m"), "m"], ["r_b (platform radius)", dims.get("r_b_m"), "m"],
                ["a (link length)", dims.get("a_m"), "m"], ["slider strokes d1..d3", str(m.limbs[0].stroke), "m"],
                ["gantry strokes d4, d5", str([a.stroke for a in m.serial_axes]), "m"],
                ["base height (Eq 2)", m.base_height, "m"],
                ["R / U / S joint limits", f"{jl['revolute_deg']:g} / {jl['universal_deg']} / {jl['spherical_deg']:g}",
                 "deg"]]

    def render(self, out: StudyOutput) -> None:
        m, scan = self.machine, self.scan
        out.h(1, "The machine (Table I, Figures 1-2)")
        out.table(["parameter", "value", "unit"], self.table_I(),
                  "Table I analogue (reconstructed: the paper's Table I is lost)" if out.paper else
                  "Table I analogue: the head's joints (strokes and limits from home) and the gantries",
                  csv="table_I_machine.csv")
        if m.notes:
            out.note(m.notes)
        out.figure("fig1_2_machine_frames.png", lambda path: plots.plot_machine(m, path),
                   "Figures 1-2 analogue: the unit and the local frames that define the source errors")
        out.h(2, "Workspace (Figure 3)")
        if paper.applies_to(m):
            rows = [[k, scan.ranges[k][0], scan.ranges[k][1], v[0], v[1]] for k, v in paper.WORKSPACE_RANGES.items()]
            out.table(["coordinate", "ours min", "ours max", "paper min", "paper max"], rows, "Reachable ranges",
                      csv="workspace_ranges.csv", csv_headers=["coordinate", "ours_min", "ours_max", "paper_min",
                                                               "paper_max"])
        else:
            rows = [[k, scan.ranges[k][0], scan.ranges[k][1]] for k in paper.WORKSPACE_RANGES]
            out.table(["coordinate", "min", "max"], rows, "Reachable ranges", csv="workspace_ranges.csv",
                      csv_headers=["coordinate", "min", "max"])
        out.figure("fig3_workspace.png", lambda path: plots.plot_workspace(m, scan, path),
                   "Figure 3 analogue: workspace")
        share = ", ".join(f"z0 = {k} m: {100 * v:.0f}%" for k, v in self.coverage.items())
        if self.link_tilt_deg is None:
            out.note(f"Reachable share of the study's orientation grid per plane: {share}.")
            return
        out.note(f"The orientation grid is not fully reachable: at psi = 40 deg the parasitic motion y = -r_b s(psi) "
                 f"s(theta) changes limb 1's link tilt by {self.link_tilt_deg:.1f} deg over theta in [-52, 52] deg, "
                 "so a U-joint limit that bounds psi near the paper's 40 deg also cuts corners of the +-40 x +-40 deg "
                 f"grid. Reachable share per plane: {share}.")


def stage_workspace(ctx: StudyContext) -> WorkspaceSection:
    s = ctx.settings
    scan = scan_workspace(ctx.machine, step_deg=s.workspace_step_deg, step_m=s.workspace_step_m)
    tilt = _link_tilt_spread(ctx.machine) if paper.applies_to(ctx.machine) else None
    return WorkspaceSection(ctx.machine, scan, plane_coverage(ctx.machine), tilt)


def _head_table_I(m: Machine) -> list[list]:
    """Table I of a head of joint chains: its topology, the strokes and the joint limits by limb."""
    head = m.head_dict()
    rows: list[list] = [["head", head["topology"], ""], ["home z0", head["home_z0_m"], "m"]]
    for lb in head["limbs"]:
        for k, j in enumerate(lb["chain"]):
            what = f"limb {lb['name']}, joint {k + 1} ({j['type']}{', ' + lb['actuator'] if j['actuated'] else ''})"
            if j["type"] == "P":
                rows.append([what + " stroke", str(j["stroke_m"]), "m"])
            else:
                rows.append([what + " limit", "/".join(f"{x:g}" for x in j["limits_deg"]), "deg"])
    rows += [["gantry strokes " + ", ".join(a.name for a in m.serial_axes), str([a.stroke for a in m.serial_axes]),
              "m"], ["base height (Eq 2)", m.base_height, "m"]]
    return rows


def _link_tilt_spread(machine: Machine, psi_deg: float = 40.0, theta_deg: float = 52.0) -> float:
    """Spread (deg) of limb 1's R-joint angle over theta in [-theta_deg, theta_deg] at psi = psi_deg."""
    th = np.radians(np.linspace(-theta_deg, theta_deg, 105))
    pose = np.column_stack([np.full_like(th, math.radians(psi_deg)), th, 0 * th, 0 * th, 0.3 + 0 * th])
    r = inverse_kinematics(machine, pose).joint_angles["revolute"][:, 0]
    return float(np.degrees(np.nanmax(r) - np.nanmin(r)))


# ---------------------------------------------------------------------------------------
# 2. The error model (Eqs 12-24)
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class ErrorModelSection:
    """The source errors per module against Eqs 13-15, where the elimination rules and the machine
    file's lists differ, the tolerances and the rank of the error map (minimality)."""

    per_limb: dict
    rules_only: list
    file_only: list
    duplicates: dict
    errors: tuple
    tolerances: Tolerances
    minimality: dict

    def summary(self) -> dict:
        return {"n_source": sum(self.per_limb.values()), "per_limb": self.per_limb, "rules_only": self.rules_only,
                "minimality": {cl: {k: v[k] for k in ("rank", "no_effect", "rank_by_module")}
                               for cl, v in self.minimality.items()}}

    def render(self, out: StudyOutput) -> None:
        out.h(1, "Error model (Eqs 12-24)")
        if out.paper:
            rows = [[f"limb {k}" if k != "4" else "gantries", self.per_limb.get(k, 0), v]
                    for k, v in paper.ERRORS_PER_LIMB.items()]
            rows.append(["total", sum(self.per_limb.values()), paper.N_SOURCE_ERRORS])
            out.table(["module", "source errors (ours)", "paper (Eqs 13-15)"], rows,
                      "Source errors after redundancy elimination")
        else:
            serial = max(self.per_limb, key=lambda k: int(k) if k.isdigit() else 0)
            rows = [[f"limb {k}" if k != serial else "gantries", v] for k, v in self.per_limb.items()]
            rows.append(["total", sum(self.per_limb.values())])
            out.table(["module", "source errors"], rows, "Source errors after redundancy elimination")
        if self.rules_only or self.file_only:
            dup = self.duplicates
            out.p("The elimination rules of Sec 2.2 applied literally also keep " + (", ".join(self.rules_only) or
                  "nothing") + " and drop " + (", ".join(self.file_only) or "nothing") + " of the machine file's "
                  "lists, which are used. " + "; ".join(f"{a} equals {b} at every sampled pose" for a, b in dup.items())
                  + ("." if dup else ""))
        else:
            out.p("The machine file's error lists are those of the elimination rules of Sec 2.2.")
        out.csv("tables_II_IV_tolerances.csv", ["name", "module", "limb", "frame", "component", "kind", "tolerance",
                                                "unit"],
                [[e.name, e.module, e.limb, e.frame, e.component, e.kind,
                  (math.degrees(e.tolerance) if e.unit == "rad" else e.tolerance * 1e3),
                  "deg" if e.unit == "rad" else "mm"] for e in self.errors])
        tol = self.tolerances
        out.table(["kind", "parallel module", "serial module"],
                  [["position (mm)", tol.position["parallel"] * 1e3, tol.position["serial"] * 1e3],
                   ["orientation (deg)", math.degrees(tol.angle["parallel"]), math.degrees(tol.angle["serial"])],
                   ["zero offsets (mm)", tol.zero_offset * 1e3, tol.zero_offset * 1e3]],
                  ("Tables II-IV analogue: tolerances (engineering defaults; the paper's are lost)" if out.paper
                   else "Tables II-IV analogue: the machine file's tolerances")
                  + f"; sigma = tol x {tol.sigma_fraction:.4g}")
        mm = self.minimality
        out.p(f"Minimality: J stacked over {mm['paper']['n_poses']} poses has rank {mm['paper']['rank']} of "
              f"{mm['paper']['n_errors']} (paper closure) and {mm['lstsq']['rank']} (lstsq closure); the gantries "
              f"alone rank {mm['paper']['rank_by_module']['serial']} (Everett's 4 n_R + 2 n_P + 6 = 10 for a PP "
              f"chain). {len(mm['paper']['no_effect'])} errors have no first-order effect in the paper closure: "
              + ", ".join(mm["paper"]["no_effect"]) + ".")


def stage_error_model(ctx: StudyContext) -> ErrorModelSection:
    model, machine = ctx.model, ctx.machine
    per_limb: dict = {}
    for e in model.errors:
        if e.kind == "source":
            per_limb[e.limb] = per_limb.get(e.limb, 0) + 1
    diff = rule_differences(machine)
    dup = _rule_only_duplicates(machine, diff["rules_only"]) if diff["rules_only"] or diff["file_only"] else {}
    return ErrorModelSection(per_limb=per_limb, rules_only=diff["rules_only"], file_only=diff["file_only"],
                             duplicates=dup, errors=tuple(model.errors), tolerances=machine.tolerances,
                             minimality=minimality_by_closure(machine))


def _rule_only_duplicates(machine: Machine, names) -> dict:
    """For errors only the literal rules keep: the paper-list error with the same (or opposite) column."""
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
        tol = 1e-12 * max(np.abs(ja).max(), 1e-300)
        match = next(((b, sign) for b in rules.names if b not in names for sign in (1.0, -1.0)
                      if np.abs(ja - sign * J[..., rules.names.index(b)]).max() < tol), None)
        if match is not None:
            out[a] = match[0] if match[1] > 0 else f"minus {match[0]}"
    return out


# ---------------------------------------------------------------------------------------
# 3. The linear model against the exact nonlinear model (ours)
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class ValidationSection:
    """:func:`hkmu.model.validation.validate` of both closures at random reachable poses, and the check
    at tolerance size (paper closure)."""

    paper: dict
    lstsq: dict

    def summary(self) -> dict:
        val, val_l = self.paper, self.lstsq
        return {k: val[k] for k in ("sizes", "max_rel_disagreement", "max_closure_residual")} | {
            "tolerance_sized": val["tolerance_sized"],
            "lstsq": {k: val_l[k] for k in ("max_rel_disagreement", "max_closure_residual")}}

    def render(self, out: StudyOutput) -> None:
        val, val_l = self.paper, self.lstsq
        out.h(1, "Linear model against the exact nonlinear model (not in the paper)")
        out.p("The exact model rebuilds the machine with every local frame displaced by a finite transform and closes "
              "the loops numerically: for the paper closure each U joint is released about the normal of its axes "
              "(the dropped couple); for the lstsq closure every limb gets virtual compliant joints dual to its "
              "constraint wrenches and the pose minimises the same weighted violations as the linear least squares.")
        rows = [[f"{sz:.0e}", a, b] for sz, a, b in zip(val["sizes"], val["max_rel_disagreement"],
                                                       val_l["max_rel_disagreement"], strict=True)]
        out.table(["error size (m or rad)", "worst relative disagreement, paper closure", "lstsq closure"], rows,
                  csv="validation.csv", csv_headers=["size", "max_rel_disagreement_paper",
                                                     "max_rel_disagreement_lstsq"])
        out.figure("validation.png", lambda path: plots.plot_validation(val, path),
                   "Every error at every sampled pose: the disagreement shrinks linearly with the error size")
        ts = val["tolerance_sized"]
        out.p(f"At tolerance size the worst single error disagrees by {ts['max_rel_single']:.1e} and all errors at "
              f"once by {ts['max_rel_combined']:.1e}; loop-closure residual {val['max_closure_residual']:.1e}.")


def stage_validation(ctx: StudyContext) -> ValidationSection:
    s = ctx.settings
    poses = random_reachable_poses(ctx.machine, s.validation_poses, seed=s.seed)
    val = validate(ctx.model, poses)
    val["tolerance_sized"] = tolerance_check(ctx.model, poses, seed=s.seed)
    return ValidationSection(paper=val, lstsq=validate(ErrorModel(ctx.machine, "lstsq"), poses))


# ---------------------------------------------------------------------------------------
# 4. Composite error indices over the workspaces (Eq 25, Figures 4-5)
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class AccuracySection:
    """Monte Carlo and exact statistics of the composite error indices over both grids, and how the
    masked (unreachable) poses compare."""

    mc: dict          # workspace -> AccuracyResult (Monte Carlo)
    exact: dict       # workspace -> AccuracyResult (exact, same grid)
    mc_summary: dict  # workspace -> AccuracyResult.summary()
    exact_summary: dict
    masked: dict      # workspace -> _masked_comparison

    def summary(self) -> dict:
        return {ws: {"mc": self.mc_summary[ws], "exact": {k: self.exact_summary[ws][k]
                                                          for k in ("sigma_T_um", "sigma_R_deg", "planes")}}
                for ws in self.mc}

    def rows(self, with_paper: bool = True) -> list[list]:
        rows = []
        for ws in self.mc:
            sm, se, ref = self.mc_summary[ws], self.exact_summary[ws], paper.CEI[ws]
            rows += [[ws, label, sm[k]["mean"], sm[k]["max"], se[k]["mean"], se[k]["max"]]
                     + ([ref[k]["mean"], ref[k]["max"]] if with_paper else [])
                     for k, label in (("sigma_T_um", "sigma_T (um)"), ("sigma_R_deg", "sigma_R (deg)"))]
        return rows

    def render(self, out: StudyOutput) -> None:
        out.h(1, "Composite error indices over the workspaces (Eq 25, Figures 4-5)")
        for k, (ws, res) in enumerate(self.mc.items()):
            fig_no = 4 + k
            out.figure(f"fig{fig_no}_{ws}_cei.png", partial(plots.plot_accuracy_maps, res),
                       f"Figure {fig_no} analogue: mean sigma_T and sigma_R over the {ws} workspace")
            out.figure(f"{ws}_contributions.png", partial(plots.plot_contributions, res),
                       f"Which tolerances matter: shares of E sigma^2 over the {ws} workspace")
            write_csv(out.tables / f"{ws}_cei_grid.csv", *accuracy_table(res))
            sm = self.mc_summary[ws]
            c = sm["contributions"]
            out.p(f"{ws.capitalize()} workspace: the parallel module carries {100 * c['parallel']:.0f}% of E "
                  f"sigma_T^2 and {100 * c['sigma_R']['parallel']:.0f}% of E sigma_R^2; largest contributors "
                  + ", ".join(f"{n} ({100 * v:.0f}%)" for n, v in c["top"][:4]) + f". {sm['masked']} of "
                  f"{sm['masked'] + sm['evaluated']} grid poses are unreachable and masked.")
        headers = ["workspace", "index", "MC average", "MC maximum", "exact average", "exact maximum"]
        if out.paper:
            out.table(headers + ["paper average", "paper maximum"], self.rows(),
                      "Average and maximum over the grid of the per-pose mean (paper's values beside)",
                      csv="cei_summary.csv")
        else:
            out.table(headers, self.rows(with_paper=False), "Average and maximum over the grid of the per-pose mean",
                      csv="cei_summary.csv")
        out.note((self._paper_ratio_text() if out.paper else "")
                 + "".join(_masked_text(ws, m) for ws, m in self.masked.items())
                 + "The trends can be read in the figures: symmetry about psi = 0 and x = 0, change away from home "
                 "and with z, and the module shares above.")

    def _paper_ratio_text(self) -> str:
        ratios = {k: [self.mc_summary[ws][k][stat] / paper.CEI[ws][k][stat] for ws in self.mc
                      for stat in ("mean", "max")] for k in INDICES}
        return (f"Ours over the paper's (averages and maxima): sigma_T {min(ratios['sigma_T_um']):.2f}-"
                f"{max(ratios['sigma_T_um']):.2f}, sigma_R {min(ratios['sigma_R_deg']):.2f}-"
                f"{max(ratios['sigma_R_deg']):.2f}; the level follows the tolerances, which are ours (the paper's are "
                "lost). ")


def _masked_text(ws: str, m: dict) -> str:
    return (f"{ws.capitalize()} grid: {m['n_masked']} of {m['n']} poses unreachable"
            + (f" ({m['n_y_stroke']} of them because |y0| exceeds the y-gantry stroke at psi = theta = 0)"
               if m["n_y_stroke"] else "")
            + (f"; where their error map exists, their mean sigma_T reaches {m['masked_max_um']:.1f} um "
               f"against {m['reachable_max_um']:.1f} um on reachable poses" if m["masked_max_um"] else "") + ". ")


def stage_accuracy(ctx: StudyContext) -> AccuracySection:
    s, model = ctx.settings, ctx.model
    mc, exact, masked = {}, {}, {}
    for ws in WORKSPACES:
        mc[ws] = accuracy_study(model, ws, method="mc", samples=s.samples, seed=s.seed, n=s.grid)
        exact[ws] = accuracy_study(model, ws, method="exact", n=s.grid, grid=mc[ws].grid)
        masked[ws] = _masked_comparison(model, mc[ws].grid, exact[ws])
    return AccuracySection(mc=mc, exact=exact, mc_summary={ws: r.summary() for ws, r in mc.items()},
                           exact_summary={ws: r.summary() for ws, r in exact.items()}, masked=masked)


def _masked_comparison(model: ErrorModel, grid, exact_result: AccuracyResult) -> dict:
    """How the masked (unreachable) poses of a grid compare: counts and exact mean sigma_T where the map exists."""
    masked = ~grid.reachable
    poses = grid.poses[masked]
    along_y = [a for a in model.machine.serial_axes if abs(a.direction[1]) > 1 - 1e-9]  # the y gantry, if any
    stroke = along_y[0].stroke if along_y else None
    n_y = int((np.abs(poses[:, 3]) > max(abs(stroke[0]), abs(stroke[1])) + 1e-12).sum()) if stroke else 0
    out = {"n": int(grid.reachable.size), "n_masked": int(masked.sum()), "n_y_stroke": n_y, "masked_max_um": None,
           "reachable_max_um": float(np.nanmax(exact_result.stats["sigma_T"]["mean"]) * 1e6)}
    if len(poses):
        ik = inverse_kinematics(model.machine, poses, check=False)
        ok = np.all(np.isfinite(ik.d), axis=-1)
        if ok.any():
            st = exact_stats(model(poses[ok]).J, model.sigmas)
            out["masked_max_um"] = float(st["sigma_T"]["mean"].max() * 1e6)
    return out


# ---------------------------------------------------------------------------------------
# 5. Source error identification (Eqs 26-28, Figures 6-7, Tables V-VII)
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class IdentificationSection:
    """The three methods (and the modified one with limb errors judged against all actuators), their
    comparison with Eqs 26 and 28, and the Tables V-VII analogues."""

    model: ErrorModel
    projection: Identification
    modified: Identification
    modified_actuators: Identification
    machine: Identification
    comparisons: dict  # method -> compare_with_paper (projection, modified)
    tables: dict       # Tables V-VII analogues

    def summary(self) -> dict:
        out = {"projection": self.projection.to_dict()["counts"], "modified": self.modified.to_dict()["counts"],
               "modified_actuators": self.modified_actuators.to_dict()["counts"],
               "machine": self.machine.to_dict()["counts"], "paper_projection": paper.COUNTS_PROJECTION,
               "paper_modified": paper.COUNTS_MODIFIED}
        for method, cmp in self.comparisons.items():
            out[f"{method}_agree_with_paper"] = cmp["n_agree"]
        return out

    def render(self, out: StudyOutput) -> None:
        out.h(1, "Source error identification (Eqs 26-28, Figures 6-7, Tables V-VII)")
        self._render_counts(out)
        for method, label in (("projection", "Eq 26"), ("modified", "Eq 28")) if out.paper else ():
            cmp = self.comparisons[method]
            rows = [[r["name"], r["ours"], r["paper"], r["reason"]] for r in cmp["rows"] if not r["agree"]]
            out.table(["error", "ours", "paper", "reason"], rows, f"{method}: {cmp['n_agree']} of {cmp['n_errors']} in "
                      f"the paper's class ({label}); the differences")
            write_csv(out.tables / f"{method}_vs_paper.csv", PAPER_COMPARISON_HEADER, paper_comparison_rows(cmp))
        out.p("Transformable errors (modified method): " + ", ".join(
            f"{k} (via {v['via']}" + (f", leaves {v['combined_noncompensable']})" if v["via"] == "partner" else ")")
            for k, v in self.modified.extra["transformable"].items()) + ".")
        if out.paper:
            out.note(self._against_paper_text())
        self._render_tables(out)
        out.p(self._machine_text())
        for res in (self.projection, self.modified, self.machine):
            out.json(f"identify_{res.method}.json", res.to_dict())

    def _render_counts(self, out: StudyOutput) -> None:
        pc, pm = paper.COUNTS_PROJECTION, paper.COUNTS_MODIFIED
        rows = [[label, len(r.compensable), len(r.noncompensable), *paper_counts] for label, r, paper_counts in (
            ("projection (Eq 26)", self.projection, (pc["compensable"], pc["noncompensable"])),
            ("modified (Eq 28)", self.modified, (pm["compensable"], pm["noncompensable"])),
            ("modified, limb errors along all actuators", self.modified_actuators, ("-", "-")),
            ("whole machine (ours, first order)", self.machine, ("-", "-")))]
        if out.paper:
            out.table(["method", "compensable", "noncompensable", "paper compensable", "paper noncompensable"], rows,
                      csv="identification_counts.csv", csv_headers=["method", "compensable", "noncompensable",
                                                                    "paper_compensable", "paper_noncompensable"])
        else:
            out.table(["method", "compensable", "noncompensable"], [r[:3] for r in rows],
                      csv="identification_counts.csv", csv_headers=["method", "compensable", "noncompensable"])
        c = self.summary()
        counts = {"projection": c["projection"], "modified": c["modified"],
                  "modified (all actuators)": c["modified_actuators"], "whole machine": c["machine"]}
        marks = {"projection": pc["compensable"], "modified": pm["compensable"]} if out.paper else {}
        out.figure("fig6_7_identification.png", lambda path: plots.plot_identification(counts, path, marks),
                   "Figures 6-7 analogue: what each identification step finds")

    def _against_paper_text(self) -> str:
        model, mod = self.model, self.modified
        tr = mod.extra["transformable"]
        serial_tr = sorted(n for n, v in tr.items() if v["via"] == "parallel"
                           and model.errors[model.names.index(n)].module == "serial")
        paper_serial = sorted(paper.SERIAL_TRANSFORMABLE)
        ours_comb = sorted(mod.extra["combined"])
        paper_comb = sorted(n for n in paper.EQ28_NONCOMPENSABLE if "-" in n)
        limb3 = {label: sorted(n for n in res.extra["transformable"] if n.split("_")[1] == "3")
                 for label, res in (("rule as stated", mod), ("all actuators", self.modified_actuators))}
        return (f"Gantry errors made transformable: ours {', '.join(serial_tr) or 'none'}; the paper's (Sec 4.1) "
                f"{', '.join(paper_serial)} ({'the same set' if serial_tr == paper_serial else 'they differ'}). "
                f"Combined errors: ours {', '.join(ours_comb) or 'none'}; the paper's {', '.join(paper_comb)}. "
                f"Limb-3 errors the paper accepts (Sec 4.2): {', '.join(paper.PARALLEL_TRANSFORMABLE)}; ours with the "
                f"rule as stated: {', '.join(limb3['rule as stated']) or 'none'}; with the limb errors' terminal "
                f"twists judged against all five actuators: {len(limb3['all actuators'])} "
                f"({', '.join(limb3['all actuators'])}).")

    def _render_tables(self, out: StudyOutput) -> None:
        tables = self.tables
        write_csv(out.tables / "tables_V_VII.csv", *correction_table(tables))
        out.text("tables_V_VII.md", tables_markdown(tables))
        for key, title in (("V", "Table V analogue: gantry errors through the parallel module"),
                           ("VI", "Table VI analogue: single limb errors"), ("VII", "Table VII analogue: pairs")):
            if not tables[key]:
                out.p(f"{title}: no error of this kind is transformable under the stated rule.")
                continue
            keys = dd_keys(tables[key][0])
            rows = [[r["error"], r["level"]] + [r[k] for k in keys] + [r["residual_after_correction"]]
                    for r in tables[key]]
            out.table(["error", "level"] + [f"{k[3:-3]} (um)" for k in keys] + ["residual after"], rows,
                      title + " (typical pose; corrected pose, Eq 27, and inverse kinematics)")

    def _machine_text(self) -> str:
        mach = self.machine
        strain = mach.extra["strain_inducing"]
        return (f"Whole machine (ours): {len(mach.compensable)} of {len(mach.compensable) + len(mach.noncompensable)} "
                f"source errors are compensable to first order by the five actuators and the free roll about the "
                f"spindle axis (largest residual {max(v['max_residual'] for v in mach.evidence.values()):.1e}); "
                f"{len(strain)} errors of limbs {', '.join(sorted({n.split('_')[1] for n in strain})) or '(none)'} "
                f"strain the overconstrained head (their effect depends on how the overconstraint resolves: closure "
                f"spread up to {max((mach.evidence[n]['closure_spread'] for n in strain), default=0.0):.2f}); "
                f"{len(mach.extra['not_identifiable'])} cannot be identified one by one from terminal measurements.")


def stage_identification(ctx: StudyContext) -> IdentificationSection:
    model = ctx.model
    poses = sample_poses(ctx.machine, ctx.settings.identification_grid)
    proj = projection_method(model, poses)
    mod = modified_projection_method(model, poses, projection=proj)
    mod_a = modified_projection_method(model, poses, projection=proj, parallel_rule="actuators")
    return IdentificationSection(model=model, projection=proj, modified=mod, modified_actuators=mod_a,
                                 machine=machine_method(model, poses),
                                 comparisons={r.method: compare_with_paper(model, r) for r in (proj, mod)}
                                 if paper.applies_to(ctx.machine) else {},
                                 tables=correction_tables(model, mod))


# ---------------------------------------------------------------------------------------
# 6. Compensation and comparison of the methods (Tables VIII-IX)
# ---------------------------------------------------------------------------------------

_MEAN_MAX = ("mean", "max")


def _mean_max(row: dict, keys=INDICES) -> dict:
    return {k: {kk: row[k][kk] for kk in _MEAN_MAX} for k in keys}


def _improvements(row: dict) -> dict:
    return {k: {kk: row[k].get(f"improvement_over_projection_{kk}_pct") for kk in _MEAN_MAX} for k in INDICES}


@dataclass(frozen=True, eq=False)
class CompensationSection:
    """Residual statistics after compensating each method's set over both grids (Monte Carlo on the
    accuracy study's machines, and exact), without the zero offsets, with the modified method's
    limb errors judged against all actuators, and the whole machine in the exact nonlinear model."""

    mc: dict            # workspace -> CompensationResult.table() (Monte Carlo)
    exact: dict         # workspace -> table (exact)
    no_zero: dict       # workspace -> table (exact, zero offsets not calibrated)
    actuators: dict     # workspace -> the modified method's row with the all-actuators rule (exact)
    stroke_limited: dict  # workspace -> CompensationResult where a whole-machine correction runs out of stroke
    nonlinear: dict
    top_contributors: list  # [[name, share of E sigma_T^2]], orientation grid
    modified_compensable: frozenset

    def summary(self) -> dict:
        out: dict = {}
        for ws, tab in self.mc.items():
            for m, row in tab.items():
                out.setdefault(m, {})[ws] = _mean_max(row) | {
                    "exact": _mean_max(self.exact[ws][m]), "stroke_limited_poses": row["stroke_limited_poses"],
                    "without_zero_offsets_exact": _mean_max(self.no_zero[ws][m]),
                    "sigma_R_cut_deg": {kk: row["sigma_R_cut_deg"][kk] for kk in _MEAN_MAX}}
            out.setdefault("modified_actuators", {})[ws] = _mean_max(self.actuators[ws]) | {
                "improvement_over_projection_pct": _improvements(self.actuators[ws])}
        out["machine"]["exact_nonlinear"] = self.nonlinear
        return out

    def rows(self) -> list[list]:
        rows = []
        for ws, tab in self.mc.items():
            for m, row in list(tab.items()) + [("modified (all actuators), exact", self.actuators[ws])]:
                imp = _improvements(row)
                rows.append([ws, m, row["sigma_T_um"]["mean"], row["sigma_T_um"]["max"], row["sigma_R_deg"]["mean"],
                             row["sigma_R_deg"]["max"], row["sigma_R_cut_deg"]["mean"], row["sigma_R_cut_deg"]["max"],
                             imp["sigma_T_um"]["mean"], imp["sigma_T_um"]["max"], imp["sigma_R_deg"]["mean"],
                             imp["sigma_R_deg"]["max"], row["stroke_limited_poses"] if m in tab else "-"])
        return rows

    def render(self, out: StudyOutput) -> None:
        out.h(1, "Compensation and comparison of the methods (Tables VIII-IX)")
        for ws, res in self.stroke_limited.items():
            out.figure(f"{ws}_stroke_limited.png", partial(plots.plot_stroke_limited, res),
                       f"Poses of the {ws} grid where a 3-sigma whole-machine correction runs out of stroke")
        headers = ["workspace", "method", "sigma_T avg (um)", "sigma_T max (um)", "sigma_R avg (deg)",
                   "sigma_R max (deg)", "sigma_R roll-discounted avg (deg)", "sigma_R roll-discounted max (deg)",
                   "T avg vs projection (%)", "T max vs projection (%)", "R avg vs projection (%)",
                   "R max vs projection (%)", "stroke-limited poses"]
        out.table(headers, self.rows(), "Tables VIII-IX analogue: residual after compensation (Monte Carlo, same "
                  "machines for every method; zero offsets calibrated); improvement = reduction relative to the "
                  "projection method's residual. sigma_R is Eq 25's, except that the whole machine uses the free roll "
                  "about the spindle axis; the roll-discounted columns (exact) compare all methods alike",
                  csv="tables_VIII_IX_compensation.csv")
        nz_rows = [[ws, m, r["sigma_T_um"]["mean"], r["sigma_T_um"]["max"], r["sigma_R_deg"]["mean"],
                    r["sigma_R_deg"]["max"]] for ws, t in self.no_zero.items() for m, r in t.items()]
        out.table(["workspace", "method", "sigma_T avg (um)", "sigma_T max (um)", "sigma_R avg (deg)",
                   "sigma_R max (deg)"], nz_rows, "The same with the zero offsets left uncalibrated (exact statistics)",
                  csv="compensation_without_zero_offsets.csv")
        out.figure("tables_VIII_IX_compensation.png", lambda path: plots.plot_compensation(self.mc, path),
                   "Residual indices after compensating each method's compensable set")
        if out.paper:
            out.table(["quantity", "paper", "ours (rule as stated)", "ours (all actuators)"], self._headline_rows(),
                      "The paper's headline numbers next to ours")
        nl = self.nonlinear
        out.p(f"Whole-machine compensation in the exact nonlinear model ({nl['n_cases']} machines x poses): max "
              f"sigma_T {nl['uncompensated'][0]:.1f} um uncompensated, {nl['first_order_correction'][0]:.3g} um after "
              f"the first-order correction (a second-order residual), {nl['iterated_correction'][0]:.2g} um after "
              f"{nl['iterations']} Newton steps; sigma_R {nl['uncompensated'][1]:.3g} -> "
              f"{nl['first_order_correction'][1]:.2g} -> {nl['iterated_correction'][1]:.2g} deg (roll about the "
              "spindle axis discounted).")
        top = self.top_contributors[:3]
        out.note("The largest contributors to sigma_T over the orientation workspace are " + ", ".join(
            f"{n} ({100 * v:.0f}%, {'compensable' if n in self.modified_compensable else 'noncompensable'} for the "
            "modified method)" for n, v in top) + ". What a method cannot compensate among these bounds its gain"
            + ("; the paper's gains depend on its lost tolerances, which decide its dominant errors." if out.paper
               else "."))

    def _headline_rows(self) -> list[list]:
        imp = paper.COMPENSATION_IMPROVEMENT_PCT
        ours = {ws: _improvements(self.mc[ws]["modified"]) for ws in self.mc}
        alt = {ws: _improvements(self.actuators[ws]) for ws in self.actuators}
        return [[f"{label} (%)", imp[ws][index][stat], ours[ws][key][stat], alt[ws][key][stat]]
                for label, ws, index, key, stat in (
                    ("orientation: mean sigma_T, modified vs projection", "orientation", "sigma_T", "sigma_T_um",
                     "mean"),
                    ("orientation: max sigma_T", "orientation", "sigma_T", "sigma_T_um", "max"),
                    ("position: mean sigma_R", "position", "sigma_R", "sigma_R_deg", "mean"),
                    ("position: max sigma_R", "position", "sigma_R", "sigma_R_deg", "max"))]


def stage_compensation(ctx: StudyContext) -> CompensationSection:
    s, model = ctx.settings, ctx.model
    ident = ctx.get(IdentificationSection)
    methods = {"projection": ident.projection, "modified": ident.modified}
    methods_a = {"projection": ident.projection, "modified": ident.modified_actuators}
    mc, exact, no_zero, actuators, limited = {}, {}, {}, {}, {}
    for ws in WORKSPACES:
        res = compensation_study(model, methods, ws, method="mc", samples=s.samples, seed=s.seed, n=s.grid)
        mc[ws] = res.table()
        no_zero[ws] = compensation_study(model, methods, ws, method="exact", n=s.grid, zero_offsets=False).table()
        if res.stroke_limited["machine"].any():
            limited[ws] = res
        actuators[ws] = compensation_study(model, methods_a, ws, method="exact", n=s.grid).table()["modified"]
        exact[ws] = compensation_study(model, methods, ws, method="exact", n=s.grid).table()
    poses = random_reachable_poses(ctx.machine, s.nonlinear_poses, seed=s.seed + 5)
    nonlinear = exact_machine_compensation(model, poses, n_machines=s.nonlinear_machines, seed=s.seed + 1)
    top = ctx.get(AccuracySection).mc_summary["orientation"]["contributions"]["top"]
    return CompensationSection(mc=mc, exact=exact, no_zero=no_zero, actuators=actuators, stroke_limited=limited,
                               nonlinear=nonlinear, top_contributors=top,
                               modified_compensable=frozenset(ident.modified.compensable))


# ---------------------------------------------------------------------------------------
# 7. Built machines: the exact model corrected (issue 11)
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class CorrectionSection:
    """One drawn machine over both grids before and after ``correct`` (exact model), and machines
    corrected with their own errors (:func:`hkmu.calibration.motion.correction_study`)."""

    study: CorrectionStudy

    def summary(self) -> dict:
        return self.study.summary()

    def render(self, out: StudyOutput) -> None:
        st = self.study
        s = st.summary()
        out.h(1, "Built machines: exact motion and corrected commands (not in the paper)")
        out.p(f"A machine drawn from the tolerances (Monte Carlo machine 0 of seed {st.seed}, {s['closure']} "
              "closure) is moved by the nominal commands of every reachable pose of both grids, then by the commands "
              "hkmu correct computes for it; the tool point and tool axis are compared with the targets in the exact "
              "nonlinear model (the roll about the spindle axis is free). Then "
              f"{st.n_machines} more machines, each corrected with its own errors at random poses of both grids.")
        out.table(list(CorrectionStudy.TABLE_HEADER), st.table_rows(),
                  "Tool error of built machines before and after correction (exact model)", csv="correction.csv")
        out.figure("correction_maps.png", lambda path: plots.plot_correction_maps(st, path),
                   "The drawn machine's tool-point error with the nominal commands, and after correction")
        out.figure("correction_distribution.png", lambda path: plots.plot_correction_distribution(st, path),
                   "Machines corrected with their own errors: the tool-point error left is round-off")
        after = max(w["tool_point_um"]["after"]["max"] for w in s["workspaces"].values() if w["tool_point_um"]["after"])
        out.note(f"With its errors known, the exact correction leaves at most {after:.2g} um of the drawn machine's "
                 f"error and {s['sample']['tool_point_um']['after']['max']:.2g} um on the corrected sample: what "
                 "limits a real machine is how well its errors are known (calibration), not the "
                 "correction. The first-order compensation tables above predict the residual of a method from the "
                 "tolerances; this is the same idea carried out exactly on single machines.")


def stage_correction(ctx: StudyContext) -> CorrectionSection:
    s = ctx.settings
    return CorrectionSection(correction_study(ctx.machine, seed=s.seed + 1, n_machines=s.correction_machines,
                                              grid=s.grid))


# ---------------------------------------------------------------------------------------
# 8. Calibration: plan, measure, identify, correct (issue 12)
# ---------------------------------------------------------------------------------------

CALIBRATION_TARGETS = {"median_after_um": 10.0, "after_over_floor": 1.5}
"""Issue 12's targets for the main case: median tool-point error after calibration and correction at
most 10 um over both grids, and within 1.5x of the predicted floor; planned commands beat random ones."""


@dataclass(frozen=True, eq=False)
class CalibrationSection:
    """Machines drawn from the tolerances, measured by a planned campaign, calibrated and corrected;
    the sweeps (:func:`hkmu.calibration.study.calibration_study`)."""

    study: CalibrationStudy

    def table(self) -> list[dict]:
        return self.study.table()

    def targets(self) -> list[dict]:
        """Issue 12's targets, computed: ``target``, ``required``, ``value``, ``met``."""
        table = self.table()
        main = table[0]
        out = [{"target": "median tool-point error after, main case (um)",
                "required": f"<= {CALIBRATION_TARGETS['median_after_um']:g}",
                "value": main["tool_after_um"]["median"],
                "met": main["tool_after_um"]["median"] <= CALIBRATION_TARGETS["median_after_um"]},
               {"target": "RMS after over the predicted floor, main case",
                "required": f"<= {CALIBRATION_TARGETS['after_over_floor']:g}", "value": main["after_over_floor"],
                "met": main["after_over_floor"] is not None
                and main["after_over_floor"] <= CALIBRATION_TARGETS["after_over_floor"]}]
        by_name = {r["case"]: r for r in table}
        for n in sorted({r["n_commands"] for r in table if r["case"].startswith("random N=")}):
            planned = by_name.get(f"planned N={n}") or (main if n == main["n_commands"] else None)
            random = by_name[f"random N={n}"]
            if planned is not None:
                p, r = planned["tool_after_um"]["median"], random["tool_after_um"]["median"]
                out.append({"target": f"planned beats random, N = {n}: median after (um), planned",
                            "required": f"< random ({r:.3g})", "value": p, "met": p < r})
        return out

    def summary(self) -> dict:
        table = self.table()
        return {"cases": [{k: v for k, v in r.items() if k != "seconds"} for r in table],
                "targets": self.targets(), "timings_s": {r["case"]: r["seconds"] for r in table}}

    def render(self, out: StudyOutput) -> None:
        table = self.table()
        main = table[0]
        out.h(1, "Calibration of built machines (not in the paper)")
        out.p(f"{main['machines']} machines drawn from the tolerances, each measured by a planned campaign "
              f"({main['n_commands']} D-optimal commands, point targets at offsets 0 and 0.1 m, "
              f"{main['noise_um']:g} um noise), calibrated (nonlinear least squares on the exact model, tolerance "
              "prior) and corrected with its estimate; tool-point error over both study grids. Sweeps: commands "
              "(planned and random), noise, instrument, prior, and the closure the machines settle by against the "
              "one calibrated.")
        rows = [[r["case"], r["machines"], r["tool_before_um"]["median"], r["tool_after_um"]["median"],
                 r["tool_after_um"]["rms"], r["predicted_floor_um"], r["after_over_floor"]] for r in table]
        out.table(["case", "machines", "before: median (um)", "after: median (um)", "after: RMS (um)",
                   "predicted floor: RMS (um)", "after RMS / floor"], rows,
                  "Tool-point error before and after calibration and correction (both study grids)")
        write_csv(out.tables / "calibration_study.csv", *calibration_study_table(table))  # as hkmu calibrate study
        out.table(["target (issue 12)", "required", "ours", "met"],
                  [[t["target"], t["required"], t["value"], "yes" if t["met"] else "no"] for t in self.targets()],
                  "The calibration targets, computed from the table", csv="calibration_targets.csv")
        out.figure("calibration_study.png", lambda path: plots.plot_calibration_study(table, path),
                   "Error after calibration against the number of commands, the noise and the campaign design")
        out.figure("calibration_errors.png", lambda path: plots.plot_calibration_errors(self.study.main, path),
                   "Main case: distribution of the tool-point and tool-axis error over machines and poses")


def stage_calibration(ctx: StudyContext) -> CalibrationSection:
    return CalibrationSection(calibration_study(ctx.machine, ctx.settings.calibration_settings()))


# ---------------------------------------------------------------------------------------
# 9. Tolerance design (issue 13)
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class ToleranceSection:
    """The sensitivity ranking, one allocation for the stated spec against uniform scaling, and the
    paper fit (:func:`hkmu.design.tolerancing.tolerance_report`)."""

    report: ToleranceReport

    def summary(self) -> dict:
        return self.report.summary()

    def render(self, out: StudyOutput) -> None:
        rep = self.report
        figures = ({key: out.draw(name, draw) for key, (name, draw) in plots.tolerance_report_figures(rep).items()}
                   if out.draw_figures else {})
        rep.report_section(out.doc, figures)
        s = rep.sensitivity.to_dict()
        out.csv("tolerance_sensitivity.csv", ["rank", "name", "class", "tolerance", "unit", "share_sigma_T_mean_avg",
                                              "share_sigma_R_mean_avg", "share_E_sigma_T2"],
                [[r["rank"], r["name"], r["class"], r.get("tolerance_um", r.get("tolerance_deg")),
                  "um" if "tolerance_um" in r else "deg", r["elasticity"]["both"]["sigma_T"]["mean"]["avg"],
                  r["elasticity"]["both"]["sigma_R"]["mean"]["avg"], r["share"]["sigma_T"]] for r in s["errors"]])
        if rep.design.feasible:
            out.csv("tolerance_allocation.csv", ["name", "class", "unit", "shipped", "allocated", "ratio", "bound",
                                                 "cost"],
                    [[r[k] for k in ("name", "class", "unit", "shipped", "allocated", "ratio", "bound", "cost")]
                     for r in rep.design.rows()])
        if rep.fit is not None:
            out.csv("tolerance_paper_fit.csv", ["figure", "paper", "shipped", "free", "plausible"],
                    [[f["key"], f["paper"], f["shipped"], f["free"], f["plausible"]]
                     for f in rep.fit.to_dict()["figures"]])


def stage_tolerances(ctx: StudyContext) -> ToleranceSection:
    s = ctx.settings
    return ToleranceSection(tolerance_report(ctx.model, spec_um=s.tolerance_spec_um, spec_deg=s.tolerance_spec_deg,
                                             n=s.grid, samples=s.samples, seed=s.seed, starts=s.paper_fit_starts))


# ---------------------------------------------------------------------------------------
# The study
# ---------------------------------------------------------------------------------------

STAGES: tuple[Stage, ...] = (
    Stage("workspace", stage_workspace, "workspace"),
    Stage("error model", stage_error_model, "error_model"),
    Stage("validation", stage_validation, "validation"),
    Stage("accuracy", stage_accuracy, "accuracy"),
    Stage("identification", stage_identification, "counts"),
    Stage("compensation", stage_compensation, "compensation"),
    Stage("correction", stage_correction, "correction", alone=True),
    Stage("calibration", stage_calibration, "calibration", alone=True),
    Stage("tolerances", stage_tolerances, "tolerances"),
)
"""The stages in order; the study ends with a last step, ``report``, that writes the documents."""


def reproduce(machine_path=None, out_dir: str | Path = "hkmu-out/reproduce", settings: StudySettings | None = None,
              progress=None, processes: int | None = None) -> dict:
    """The whole study of the paper on one machine, written to ``out_dir``.

    Produces ``report.html`` (figures embedded), ``report.md``, every figure as PNG, every table
    as CSV and ``summary.json``.  Everything is written into a temporary folder next to
    ``out_dir`` (``.<name>.hkmu-tmp-<pid>-...``) that replaces it only when complete: a failed
    or interrupted run leaves the previous report (or nothing) in place, and later runs remove
    the temporary folders of runs that were killed.  ``out_dir`` must be new, empty or a
    previous report (see :func:`hkmu.core.files.check_report_dir`).

    Parameters
    ----------
    machine_path : path, Machine or None
        Machine file (or a loaded machine); ``None`` for the shipped reference machine.
    settings : StudySettings
        Study sizes (default: the paper's, 10^5 samples on 21 x 21 grids).
    progress : callable(stage_name, stage_index, n_steps), optional
        Called before each stage and before the final ``report`` step (``n_steps`` is
        ``len(STAGES) + 1``).
    processes : int, optional
        Child processes drawing the figures while the stages go on (:mod:`hkmu.core.forked`; default
        one per usable core, on Linux), and the stages that need nothing from the others
        (:attr:`Stage.alone`) each start in a child of its own; 0 does everything in this
        process, in order.  ``timings_s`` holds each stage's wall time in the study's loop (for a
        stage that ran in a child: the wait for it and its report; its own time is in
        ``child_timings_s``); the ``report`` step's includes waiting for the last figures.

    Returns
    -------
    dict
        The summary (also written as ``summary.json``): one key per stage (:attr:`Stage.key`),
        ``machine``, ``settings``, ``timings_s`` and, when stages ran in children, ``child_timings_s``.
    """
    settings = settings or StudySettings()
    machine = machine_path if isinstance(machine_path, Machine) else load_machine(machine_path)  # validate first
    out_dir = check_report_dir(out_dir, "out_dir")
    with replaced_dir(out_dir) as tmp:
        summary = _run_study(machine, tmp, settings, progress, processes)
    return summary


def _run_study(machine: Machine, out: Path, s: StudySettings, progress, processes=None) -> dict:
    """Run :data:`STAGES` into the folder ``out``, then write the report and ``summary.json``."""
    started = time.perf_counter()
    ctx = StudyContext(machine, s)
    n_steps = len(STAGES) + 1
    report_progress: Callable[[str, int, int], Any] = progress or (lambda name, k, n: None)
    (out / "figures").mkdir()
    (out / "tables").mkdir()
    doc = Report(f"Geometric accuracy study: {machine.name}", numbered=True)
    _introduction(doc, s, machine)
    summary: dict = {"machine": machine.name, "settings": s.to_dict()}
    timings: dict[str, float] = {}
    in_children: dict[str, float] = {}
    with ChildPool(processes) as pool:  # an exception kills the children before ``out`` is removed
        output = StudyOutput(out, doc, s.figures, pool, paper_values=paper.applies_to(machine))
        early = {st.name: pool.call(st.name, _timed, st.run, ctx) for st in STAGES if st.alone}
        for k, stage in enumerate(STAGES):
            report_progress(stage.name, k, n_steps)
            t = time.perf_counter()
            result, seconds = early[stage.name].result() if stage.name in early else _timed(stage.run, ctx)
            ctx.results[type(result)] = result
            result.render(output)
            summary[stage.key] = result.summary()
            timings[stage.name] = time.perf_counter() - t
            if stage.name in early and pool.processes:
                in_children[stage.name] = seconds
            pool.poll()
        report_progress("report", len(STAGES), n_steps)
        t = time.perf_counter()
        pool.wait()
    timings["report"] = time.perf_counter() - t  # the figures still drawing, then the pages (below)
    doc.h(1, "Run", number=False)
    doc.table(["stage", "time (s)"], [[k, v] for k, v in timings.items()]
              + [["total (wall time; stages run in child processes overlap the others)",
                  time.perf_counter() - started]])
    write_text(out / "report.md", doc.markdown(out))
    write_text(out / "report.html", doc.html())
    timings["report"] = time.perf_counter() - t
    summary["timings_s"] = timings
    if in_children:
        summary["child_timings_s"] = in_children
    write_json(out / "summary.json", summary)
    return summary


def _timed(run: Callable[[StudyContext], StageResult], ctx: StudyContext) -> tuple[StageResult, float]:
    """``run(ctx)`` and the seconds it took where it ran (here or in a child)."""
    t = time.perf_counter()
    return run(ctx), time.perf_counter() - t


def _introduction(doc: Report, s: StudySettings, machine: Machine) -> None:
    if not paper.applies_to(machine):
        doc.p(f"The geometric accuracy of {machine.name} ({machine.head.letters} head), studied with hkmu by the "
              "method of Shen, Tang, Ye & Zhang (Robotica 2024) and what the paper does not have: exact nonlinear "
              "validation, exact statistics, whole-machine compensability, corrected motion of built machines, "
              "calibration and tolerance design. The paper's values (its ranges, indices, counts and lists of "
              "errors) are those of its 2PRU-PRS unit: their columns are left out for this head.")
        doc.p(f"Study sizes: {s.samples:,} Monte Carlo machines (seed {s.seed}), {s.grid} x {s.grid} points per "
              "plane.")
        return
    doc.p("Reproduction, with hkmu, of Shen, Tang, Ye & Zhang (Robotica 2024), 'Geometric error modeling and source "
          "error identification methodology for a serial-parallel hybrid kinematic machining unit with five axis', "
          "and what the paper does not have: exact nonlinear validation, exact statistics, whole-machine "
          "compensability, corrected motion of built machines, calibration and tolerance design. The paper's tables "
          "and figures are lost; its dimensions (Table I) and tolerances (Tables II-IV) are reconstructed, so its "
          "numbers are compared with ours for order and trend, not digit.")
    doc.p(f"Study sizes: {s.samples:,} Monte Carlo machines (seed {s.seed}), {s.grid} x {s.grid} points per plane.")
