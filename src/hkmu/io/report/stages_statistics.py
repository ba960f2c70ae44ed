"""The statistical stages: composite error indices over the workspaces, source error identification,
and compensation and comparison of the methods (sections 4-6)."""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import numpy as np

from hkmu import paper
from hkmu.core.files import write_csv
from hkmu.geometry.kinematics import inverse_kinematics
from hkmu.io import plots
from hkmu.io.report.settings import StudyContext, StudyOutput
from hkmu.io.tables import (
    PAPER_COMPARISON_HEADER,
    accuracy_table,
    correction_table,
    dd_keys,
    paper_comparison_rows,
    tables_markdown,
)
from hkmu.model.errors import ErrorModel
from hkmu.model.validation import random_reachable_poses
from hkmu.statistics.accuracy import AccuracyResult, accuracy_study
from hkmu.statistics.compensation import compensation_study, exact_machine_compensation
from hkmu.statistics.gaussian_norm import exact_stats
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
