"""The report piece: the sensitivity ranking, one allocation and the paper fit
(:func:`tolerance_report`)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from hkmu.design.tolerancing._common import _DEG
from hkmu.design.tolerancing.costs import default_costs, error_class
from hkmu.design.tolerancing.design import ToleranceDesign, design_tolerances
from hkmu.design.tolerancing.maps import tool_error_map
from hkmu.design.tolerancing.paper_fit import PaperFit, fit_paper, paper_lists_apply
from hkmu.design.tolerancing.sensitivity import Sensitivity, sensitivities


@dataclass(frozen=True, eq=False)
class ToleranceReport:
    """Tolerance design for the report: the sensitivity ranking, one allocation for a stated spec
    against uniform scaling, and what the paper's numbers imply (``fit`` is ``None`` for a machine
    without the paper's error names, :func:`paper_lists_apply`)."""

    sensitivity: Sensitivity
    design: ToleranceDesign
    fit: PaperFit | None

    def summary(self, top: int = 10) -> dict:
        """JSON-ready summary: the top of the ranking, the allocation and the paper fit."""
        sens = self.sensitivity.to_dict(top=top)
        alloc = self.design.to_dict()
        alloc.pop("errors")
        return {"sensitivity": {k: sens[k] for k in ("after", "statistics", "ranked_by")} | {
                    "top": [{"name": r["name"], "class": r["class"], "share": r["share"],
                             "elasticity_sigma_T_mean_avg": r["elasticity"]["both"]["sigma_T"]["mean"]["avg"],
                             "elasticity_sigma_R_mean_avg": r["elasticity"]["both"]["sigma_R"]["mean"]["avg"]}
                            for r in sens["errors"]]},
                "allocation": alloc, "paper_fit": None if self.fit is None else self.fit.to_dict()}

    def report_section(self, rep, figures: dict) -> None:
        """Append the section to a :class:`hkmu.io.report.Report`.

        ``figures``: ``{key: path}`` of the figures of :func:`hkmu.io.plots.tolerance_report_figures`.
        """
        d = self.design.to_dict()
        rep.h(1, "Tolerance design")
        rep.p("Which tolerances to hold: each error's share of the study statistics (elasticity: the relative change "
              "of the statistic per relative change of the tolerance; the shares add up to 1), the least-cost "
              "tolerances for a spec at every pose of both grids, and the tolerances the paper's own figures imply.")
        s = self.sensitivity
        el = s.elasticity("both", "sigma_T", "mean", "avg")
        er = s.elasticity("both", "sigma_R", "mean", "avg")
        rows = [[s.errors[k].name, error_class(s.errors[k]), 100 * el[k], 100 * er[k],
                 100 * s.shares["both"]["sigma_T"][k]] for k in s.order()[:15]]
        rep.table(["error", "class", "share of avg sigma_T (%)", "share of avg sigma_R (%)",
                   "share of E sigma_T^2 (%)"], rows, "Sensitivity ranking (both grids, per-pose mean)")
        if "sensitivity" in figures:
            rep.figure(figures["sensitivity"], "Largest shares of the study statistics")
        spec = ", ".join(f"{k} <= {v:g}" for k, v in d["spec"].items() if v is not None)
        uniform = (f"against {d['uniform_cost']:.1f} for the cheapest uniform scaling of the machine's tolerances "
                   f"(scale {d['uniform_scale']:.3f}), a saving of {d['saving_pct']:.1f} %"
                   if d["saving_pct"] is not None else "(no uniform scaling of the machine's tolerances to compare "
                   "with: none meets the spec, or its cost is infinite, a zero tolerance)")
        rep.p(f"Allocation for the per-pose {d['statistic']} {spec} ({d['cost_model']} costs): cost "
              f"{d['cost']:.1f} {uniform}; "
              f"{len(d['binding'])} errors at a bound; KKT residual {d['kkt']['residual']:.1e}."
              if d["feasible"] else f"The spec {spec} cannot be met within the tightest bounds (best achievable: "
              f"{d['worst']}).")
        if "allocation" in figures:
            rep.figure(figures["allocation"], "Allocated tolerances relative to the machine's, and the per-pose "
                                              "statistic against the spec")
        if self.fit is None:
            rep.p("The paper fit is not shown: this machine's errors are not those of the paper's lists (Eqs 26 "
                  "and 28).")
            return
        fit = self.fit.to_dict()
        rep.table(["figure", "paper", "shipped tolerances", "best fit", "best plausible fit"],
                  [[f["key"], f["paper"], f["shipped"], f["free"], f["plausible"]] for f in fit["figures"]],
                  f"The paper's figures with our model and its own lists (tolerance groups by {self.fit.grouping})")
        if "paper_fit" in figures:
            rep.figure(figures["paper_fit"], "The paper's figures against the fits (ratio to the paper's value)")
        rep.note(fit["verdict"])


def tolerance_report(model, *, spec_um: float = 40.0, spec_deg: float | None = 0.01, statistic: str = "mean",
                     n: int = 21, samples: int = 100_000, seed: int = 0, grouping: str = "module", starts: int = 4,
                     progress: Callable[[str, int, int], None] | None = None) -> ToleranceReport:
    """The tolerance-design stage of the report: sensitivities (nothing removed), one allocation for
    ``spec_um`` / ``spec_deg`` with the default costs, and the paper fit."""
    tmap = tool_error_map(model, "none", n=n)
    sens = sensitivities(model, tmap)
    spec = {"sigma_T": spec_um * 1e-6, "sigma_R": None if spec_deg is None else spec_deg * _DEG}
    design = design_tolerances(model, tmap, default_costs(model.errors), spec, statistic, samples=samples, seed=seed,
                               progress=progress)
    fit = fit_paper(model, grouping, n=n, starts=starts,
                    progress=None if progress is None else (lambda d, k: progress("paper fit", d, k))) \
        if paper_lists_apply(model) else None
    return ToleranceReport(sensitivity=sens, design=design, fit=fit)
