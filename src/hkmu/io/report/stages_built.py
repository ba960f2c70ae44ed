"""The stages on built machines and their design: corrected motion, calibration and tolerance design
(sections 7-9)."""

from __future__ import annotations

from dataclasses import dataclass

from hkmu.calibration.correction_study import CorrectionStudy, correction_study
from hkmu.calibration.study import CalibrationStudy, calibration_study
from hkmu.core.files import write_csv
from hkmu.design.tolerancing import ToleranceReport, tolerance_report
from hkmu.io import plots
from hkmu.io.report.settings import StudyContext, StudyOutput
from hkmu.io.tables import calibration_study_table

# ---------------------------------------------------------------------------------------
# 7. Built machines: the exact model corrected
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class CorrectionSection:
    """One drawn machine over both grids before and after ``correct`` (exact model), and machines
    corrected with their own errors (:func:`hkmu.calibration.correction_study.correction_study`)."""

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
# 8. Calibration: plan, measure, identify, correct
# ---------------------------------------------------------------------------------------

CALIBRATION_TARGETS = {"median_after_um": 10.0, "after_over_floor": 1.5}
"""The calibration study's targets for the main case: median tool-point error after calibration and correction at
most 10 um over both grids, and within 1.5x of the predicted floor; planned commands beat random ones."""


@dataclass(frozen=True, eq=False)
class CalibrationSection:
    """Machines drawn from the tolerances, measured by a planned campaign, calibrated and corrected;
    the sweeps (:func:`hkmu.calibration.study.calibration_study`)."""

    study: CalibrationStudy

    def table(self) -> list[dict]:
        return self.study.table()

    def targets(self) -> list[dict]:
        """The targets of :data:`CALIBRATION_TARGETS`, computed: ``target``, ``required``, ``value``, ``met``."""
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
        out.table(["target", "required", "ours", "met"],
                  [[t["target"], t["required"], t["value"], "yes" if t["met"] else "no"] for t in self.targets()],
                  "The calibration targets, computed from the table", csv="calibration_targets.csv")
        out.figure("calibration_study.png", lambda path: plots.plot_calibration_study(table, path),
                   "Error after calibration against the number of commands, the noise and the campaign design")
        out.figure("calibration_errors.png", lambda path: plots.plot_calibration_errors(self.study.main, path),
                   "Main case: distribution of the tool-point and tool-axis error over machines and poses")


def stage_calibration(ctx: StudyContext) -> CalibrationSection:
    return CalibrationSection(calibration_study(ctx.machine, ctx.settings.calibration_settings()))


# ---------------------------------------------------------------------------------------
# 9. Tolerance design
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
