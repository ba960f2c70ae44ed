"""The stages on the machine and its model: the machine and its workspace, the error model, and the
linear model against the exact nonlinear model (sections 1-3)."""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import numpy as np

from hkmu import paper
from hkmu.geometry.kinematics import inverse_kinematics
from hkmu.geometry.machine import Machine, Tolerances
from hkmu.geometry.machine_file import machine_from_dict
from hkmu.geometry.workspace import WorkspaceScan, plane_coverage, scan_workspace
from hkmu.io import plots
from hkmu.io.report.settings import StudyContext, StudyOutput
from hkmu.io.tables import minimality_by_closure
from hkmu.model.errors import ErrorModel, rule_differences
from hkmu.model.validation import random_reachable_poses, tolerance_check, validate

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
