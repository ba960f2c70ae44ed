"""Heads side by side: the same questions asked of several machines (``hkmu compare``).

For each machine, on its own study grids (``[study]``, or the paper's) and with its own file's
tolerances (or, with ``same_tolerances``, the first machine's tolerance classes):

* **workspace**: the reachable share of its orientation and position grids, and of the common
  grids (the first machine's, or those :func:`compare` is given);
* **accuracy**: the grid average and maximum of the per-pose mean sigma_T (um) and sigma_R (deg),
  exact statistics (Eq 25);
* **error model**: source errors, the rank of ``J`` over the grids, the errors without
  first-order effect; compensable counts by the projection, modified and whole-machine methods,
  and the residual mean sigma_T after compensating each method's set (exact, orientation grid);
* **calibration**: the predicted tool-point error after calibrating with the default campaign
  (20 planned point commands at two tool offsets, 5 um noise) and its observability O1;
* **tolerance design**: the least cost of tolerances meeting the spec (the per-pose mean of
  sigma_T and sigma_R at every pose of both grids) and the errors held at a bound.

Rows are dicts of plain numbers (JSON-ready); :func:`write_comparison` writes ``compare.html``
(self-contained, figures embedded), ``compare.csv``, ``compare.json`` and one figure per group.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from hkmu.calibration.identifiability import observability_indices, structural_rank
from hkmu.calibration.planning import candidate_blocks, plan_campaign
from hkmu.design.tolerancing import default_costs, design_tolerances, tool_error_map
from hkmu.geometry.kinematics import inverse_kinematics
from hkmu.geometry.machine import Machine
from hkmu.model.errors import ErrorModel, minimality
from hkmu.statistics.accuracy import accuracy_study, study_grid
from hkmu.statistics.compensation import compensation_study
from hkmu.statistics.identification import identify, sample_poses

WORKSPACES = ("orientation", "position")
METHODS = ("projection", "modified", "machine")


@dataclass(frozen=True)
class CompareSettings:
    """Sizes of the comparison (defaults: seconds per head on 2 cores).

    ``grid``: points per axis of each grid plane; ``spec_um`` / ``spec_deg``: the tolerance design's
    spec (None leaves that index free; both None skips the design); ``samples``: the design's Monte
    Carlo check; ``commands`` / ``candidates``: the calibration campaign.
    """

    grid: int = 11
    identification_grid: int = 5
    spec_um: float | None = 40.0
    spec_deg: float | None = 0.01
    samples: int = 20_000
    commands: int = 20
    candidates: int = 300
    same_tolerances: bool = False


def _with_tolerances(machine: Machine, reference: Machine) -> Machine:
    """``machine`` with ``reference``'s tolerance classes (per-error overrides left out: names differ)."""
    return replace(machine, tolerances=replace(reference.tolerances, overrides={}))


def workspace_row(machine: Machine, common: Machine, n: int) -> dict:
    """Reachable shares of the machine's own grids and of the common machine's grids."""
    out: dict = {}
    for ws in WORKSPACES:
        own = study_grid(machine, ws, n)
        out[f"{ws}_reachable_pct"] = 100.0 * float(own.reachable.mean())
        grid = study_grid(common, ws, n)
        reach = inverse_kinematics(machine, grid.poses.reshape(-1, 5)).reachable
        out[f"common_{ws}_reachable_pct"] = 100.0 * float(reach.mean())
    return out


def accuracy_row(model: ErrorModel, n: int) -> dict:
    """Grid average and maximum of the per-pose mean sigma_T (um) and sigma_R (deg), exact statistics."""
    out: dict = {}
    for ws in WORKSPACES:
        s = accuracy_study(model, ws, method="exact", n=n).summary()
        for key, name, unit in (("sigma_T_um", "sigma_T", "um"), ("sigma_R_deg", "sigma_R", "deg")):
            block = s[key] or {}
            out[f"{ws}_{name}_mean_{unit}"] = block.get("mean")
            out[f"{ws}_{name}_max_{unit}"] = block.get("max")
    return out


def error_model_row(model: ErrorModel, settings: CompareSettings) -> dict:
    """Source errors, rank, errors without effect; compensable counts and the residual after compensation."""
    poses = np.concatenate([g.poses[g.reachable] for g in (study_grid(model.machine, ws, settings.grid)
                                                            for ws in WORKSPACES)])
    mm = minimality(model, poses)
    n_source = sum(e.kind == "source" for e in model.errors)
    out: dict = {"source_errors": n_source, "zero_offsets": len(model.errors) - n_source, "rank": mm["rank"],
                 "no_effect": len(mm["no_effect"])}
    sample = sample_poses(model.machine, settings.identification_grid)
    ident = {m: identify(model, m, poses=sample) for m in METHODS}
    for m, res in ident.items():
        out[f"{m}_compensable"] = len(res.compensable)
        out[f"{m}_noncompensable"] = len(res.noncompensable)
    table = compensation_study(model, {"projection": ident["projection"], "modified": ident["modified"]},
                               "orientation", method="exact", n=settings.grid).table()
    for m, row in table.items():
        out[f"residual_{m.split(',')[0].replace(' ', '_')}_sigma_T_mean_um"] = row["sigma_T_um"]["mean"]
    return out


def calibration_row(machine: Machine, settings: CompareSettings) -> dict:
    """The predicted floor after calibration with the default campaign, and its observability O1."""
    cp = plan_campaign(machine, settings.commands, "point", (0.0, 0.1), n_candidates=settings.candidates,
                       grid=settings.grid)
    blocks, _ = candidate_blocks(ErrorModel(machine, tool_offset=0.0), cp.poses, "point", (0.0, 0.1))
    A = blocks.reshape(-1, blocks.shape[-1])
    s = np.linalg.svd(A, compute_uv=False)
    rank = structural_rank(s)
    o1, _ = observability_indices(s[:rank], A.shape[0])
    return {"predicted_floor_um": cp.predicted_rms_m * 1e6, "random_sets_um": float(np.mean(cp.random_rms_m) * 1e6),
            "O1": o1, "identifiable_rank": rank}


def tolerance_row(model: ErrorModel, settings: CompareSettings) -> dict:
    """The least cost meeting the spec at every pose of both grids, and the errors held at a bound."""
    if settings.spec_um is None and settings.spec_deg is None:
        return {}
    spec = {"sigma_T": None if settings.spec_um is None else settings.spec_um * 1e-6,
            "sigma_R": None if settings.spec_deg is None else math.radians(settings.spec_deg)}
    tmap = tool_error_map(model, "none", n=settings.grid)
    design = design_tolerances(model, tmap, default_costs(model.errors), spec, "mean", samples=settings.samples)
    d = design.to_dict()
    return {"feasible": d["feasible"], "cost": d["cost"] if d["feasible"] else None, "uniform_cost": d["uniform_cost"],
            "binding": len(d["binding"]), "binding_errors": sorted(d["binding"])}


def _machine_row(m: Machine, common: Machine, reference: Machine, settings: CompareSettings,
                 report: Callable[[str, int], None]) -> dict:
    """Every group of one machine (see the module docstring): ``common`` gives the common grids,
    ``reference`` the tolerance classes of ``settings.same_tolerances``."""
    mt = _with_tolerances(m, reference) if settings.same_tolerances else m
    model = ErrorModel(mt)
    row: dict = {"machine": m.name, "source": m.source, "head": m.head.letters}
    works = (("workspace", lambda: workspace_row(m, common, settings.grid)),
             ("accuracy", lambda: accuracy_row(model, settings.grid)),
             ("error_model", lambda: error_model_row(model, settings)),
             ("calibration", lambda: calibration_row(mt, settings)),
             ("tolerances", lambda: tolerance_row(model, settings)))
    for j, (group, work) in enumerate(works):
        report(group, j)
        with np.errstate(all="ignore"):  # unreachable and singular poses are masked results
            row[group] = work()
    return row


def compare(machines: list[Machine], settings: CompareSettings = CompareSettings(),
            progress: Callable[[str, int, int], None] | None = None, common_grid: Machine | None = None) -> dict:
    """The comparison of ``machines``: ``{"machines": [row per machine], ...}``.  The common grids are the
    study grids of ``common_grid`` (default the first machine); with ``settings.same_tolerances`` every
    machine gets the first machine's tolerance classes."""
    report = progress or (lambda what, k, n: None)
    common = machines[0] if common_grid is None else common_grid
    rows = []
    steps = len(machines) * 5
    for k, m in enumerate(machines):
        def step(group: str, j: int, k: int = k, m: Machine = m) -> None:
            report(f"{m.source}: {group}", 5 * k + j, steps)

        rows.append(_machine_row(m, common, machines[0], settings, step))
    report("done", steps, steps)
    return {"common_grid_of": common.source, "same_tolerances": settings.same_tolerances,
            "settings": settings.__dict__, "machines": rows}


GROUP_TITLES = {"workspace": "Reachable workspace (%)", "accuracy": "Accuracy: per-pose mean, exact statistics",
                "error_model": "Error model and compensability", "calibration": "Calibration (default campaign)",
                "tolerances": "Tolerance design (least cost meeting the spec)"}


def label(source: str) -> str:
    """A machine's column name: a shipped machine's name, else its file."""
    return source.removeprefix("<shipped>/").removesuffix(".toml") if source.startswith("<shipped>/") else source


def table_rows(result: dict) -> tuple[list[str], list[list]]:
    """One row per quantity, one column per machine: ``(header, rows)``."""
    machines = result["machines"]
    header = ["group", "quantity"] + [label(m["source"]) for m in machines]
    rows = []
    for group in GROUP_TITLES:
        keys = [k for k in machines[0].get(group, {}) if not isinstance(machines[0][group][k], list)]
        for key in keys:
            rows.append([group, key] + [m.get(group, {}).get(key) for m in machines])
    return header, rows


def plot_group(result: dict, group: str, path: str | Path) -> Path:
    """One bar chart per quantity of a group, one bar per machine (small multiples), ``path`` (PNG)."""
    from hkmu.io.plots import save_figure, subplots

    machines = result["machines"]
    keys = [k for k, v in machines[0].get(group, {}).items() if isinstance(v, (int, float)) and not isinstance(v, bool)]
    cols = min(4, max(len(keys), 1))
    rows = max(1, math.ceil(len(keys) / cols))
    fig, axes = subplots(rows, cols, figsize=(3.2 * cols, 2.4 * rows + 0.6), squeeze=False, left=0.55, right=0.15,
                         bottom=0.55, top=0.55, wgap=0.6, hgap=0.75)
    names = [label(m["source"]) for m in machines]
    for ax, key in zip(axes.ravel(), keys, strict=False):
        values = [m[group].get(key) for m in machines]
        ax.bar(range(len(values)), [np.nan if v is None else v for v in values], color=[f"C{i}" for i in
                                                                                      range(len(values))])
        ax.set_title(key, fontsize=8)
        ax.set_xticks(range(len(values)), names, fontsize=6, rotation=20)
        ax.tick_params(axis="y", labelsize=7)
    for ax in axes.ravel()[len(keys):]:
        ax.set_visible(False)
    fig.suptitle(GROUP_TITLES[group], fontsize=10)
    return save_figure(fig, path)


def write_comparison(out_dir: str | Path, result: dict) -> dict:
    """``compare.html`` (self-contained), ``compare.md``, ``compare.csv``, ``compare.json`` and the figures
    ``figures/<group>.png`` in ``out_dir`` (a folder replaced as a whole); returns the paths."""
    from hkmu.core.files import replaced_dir, write_csv, write_json, write_text
    from hkmu.io.report import Report

    header, rows = table_rows(result)
    with replaced_dir(out_dir) as tmp:
        (tmp / "figures").mkdir()
        doc = Report("Heads compared: " + ", ".join(m["head"] for m in result["machines"]), numbered=False)
        doc.p("The same questions asked of each machine, on its own study grids and with "
              + ("the first machine's tolerance classes" if result["same_tolerances"] else "its own file's tolerances")
              + f"; the common grids are those of {result['common_grid_of']}. Accuracy: the grid average and "
              "maximum of the per-pose mean sigma_T (um) and sigma_R (deg), exact statistics (Eq 25); residuals "
              "after compensating each method's set on the orientation grid; calibration: the predicted tool-point "
              "error after calibrating with 20 planned point commands at two tool offsets (5 um noise) and its "
              "observability O1; tolerance design: the least cost of tolerances meeting the spec at every pose.")
        for group, title in GROUP_TITLES.items():
            group_rows = [r[1:] for r in rows if r[0] == group]
            if not group_rows:
                continue
            doc.h(1, title, number=False)
            doc.table(header[1:], group_rows)
            doc.figure(plot_group(result, group, tmp / "figures" / f"{group}.png"), title)
        for m in result["machines"]:
            b = m.get("tolerances", {}).get("binding_errors")
            if b:
                doc.p(f"{label(m['source'])}: errors held at a bound by the tolerance design: {', '.join(b)}.")
        write_text(tmp / "compare.html", doc.html())
        write_text(tmp / "compare.md", doc.markdown(tmp))
        write_csv(tmp / "compare.csv", header, rows)
        write_json(tmp / "compare.json", result)
    out = Path(out_dir)
    return {"html": str(out / "compare.html"), "csv": str(out / "compare.csv"), "json": str(out / "compare.json")}
