"""Results as tables: what ``hkmu reproduce`` and the single commands both write.

One function per table, so that a command and the report write the same columns from the
same numbers: the per-pose accuracy grid (``hkmu accuracy``), the comparison of an
identification with the paper's lists (``hkmu identify --out``), the Tables V-VII analogues
(``hkmu identify --tables``) and the minimality of both closures (``hkmu validate``).  Each
returns a header and rows for :func:`hkmu.core.files.write_csv`, or text.
"""

from __future__ import annotations

import math

import numpy as np

from hkmu import paper
from hkmu.core.files import csv_text
from hkmu.geometry.machine import Machine
from hkmu.model.errors import ErrorModel, minimality
from hkmu.model.validation import random_reachable_poses
from hkmu.statistics.gaussian_norm import PERCENTILE

MINIMALITY_POSES = 200
"""Random reachable poses over which the error map is stacked for its rank."""
MINIMALITY_SEED = 1


def minimality_by_closure(machine: Machine) -> dict:
    """:func:`hkmu.model.errors.minimality` of both closures over the same random reachable poses
    (:data:`MINIMALITY_POSES`, seed :data:`MINIMALITY_SEED`): ``{"paper": ..., "lstsq": ...}``."""
    poses = random_reachable_poses(machine, MINIMALITY_POSES, seed=MINIMALITY_SEED)
    return {cl: minimality(ErrorModel(machine, cl), poses) for cl in ("paper", "lstsq")}


# ---------------------------------------------------------------------------------------
# accuracy over a grid
# ---------------------------------------------------------------------------------------


def accuracy_table(result) -> tuple[list[str], list[list[str]]]:
    """The per-pose statistics of an accuracy study (:class:`hkmu.statistics.accuracy.AccuracyResult`):
    header and rows, one per grid pose (um and deg; empty where a pose is unreachable)."""
    g = result.grid
    st = result.stats
    keys = [k for k in ("mean", "rms", "p", "max", "sem") if k in st["sigma_T"]]
    label = {"p": f"p{PERCENTILE:g}".replace(".", "")}
    head = ["z0_m", "psi_deg", "theta_deg", "x0_m", "y0_m", "reachable"]
    head += [f"sigma_T_{label.get(k, k)}_um" for k in keys] + [f"sigma_R_{label.get(k, k)}_deg" for k in keys]
    rows = []
    for idx in np.ndindex(g.shape):
        pose = g.poses[idx]
        row = [f"{pose[4]:.6g}", f"{math.degrees(pose[0]):.6g}", f"{math.degrees(pose[1]):.6g}", f"{pose[2]:.6g}",
               f"{pose[3]:.6g}", str(int(g.reachable[idx]))]
        row += [_g6(st["sigma_T"][k][idx] * 1e6) for k in keys] + [_g6(math.degrees(st["sigma_R"][k][idx]))
                                                                   for k in keys]
        rows.append(row)
    return head, rows


def _g6(v: float) -> str:
    return f"{v:.6g}" if np.isfinite(v) else ""


def _num(v: float | None, fmt: str) -> str:
    """A number of a table, empty where there is none (``None``, NaN: e.g. a ratio to a zero floor)."""
    return "" if v is None or not np.isfinite(v) else format(v, fmt)


def accuracy_csv(result) -> str:
    """:func:`accuracy_table` as CSV text."""
    return csv_text(*accuracy_table(result))


# ---------------------------------------------------------------------------------------
# identification against the paper
# ---------------------------------------------------------------------------------------

PAPER_COMPARISON_HEADER = ("name", "ours", "paper", "agree", "kind", "direction_home", "reason")


def paper_comparison_rows(comparison: dict) -> list[list]:
    """Rows (:data:`PAPER_COMPARISON_HEADER`) of :func:`hkmu.statistics.identification.compare_with_paper`:
    every source error's class, ours and the paper's, and the reason of each difference."""
    return [[r["name"], r["ours"], r["paper"], int(r["agree"]), r["kind"],
             " ".join(f"{v:g}" for v in r["direction_home"]), r["reason"]] for r in comparison["rows"]]


# ---------------------------------------------------------------------------------------
# Tables V-VII: actuator corrections at the typical pose
# ---------------------------------------------------------------------------------------

CORRECTION_TITLES = {"V": "Table V analogue: gantry errors compensated through the parallel module",
                     "VI": "Table VI analogue: single limb errors", "VII": "Table VII analogue: pairs of limb errors"}


def dd_keys(row: dict) -> list[str]:
    """The correction columns of a Tables V-VII row, in actuator order (``dd_d1_um`` ...)."""
    return [k for k in row if k.startswith("dd_") and k.endswith("_um")]


def correction_table(tables: dict) -> tuple[list[str], list[list[str]]]:
    """Tables V-VII analogues (:func:`hkmu.statistics.identification.correction_tables`) as one table with a
    ``table`` column: header and rows."""
    keys = next((dd_keys(rows[0]) for rows in tables.values() if rows), [])
    head = ["table", "error", "via", "level"] + keys + ["phi_needed_deg", "residual_after_correction"]
    rows = [[key, r["error"], r["via"], r["level"]] + [f"{r[k]:.6g}" for k in keys]
            + [f"{r['phi_needed_deg']:.3g}", f"{r['residual_after_correction']:.3g}"]
            for key, table in tables.items() for r in table]
    return head, rows


def tables_csv(tables: dict) -> str:
    """:func:`correction_table` as CSV text."""
    return csv_text(*correction_table(tables))


def tables_markdown(tables: dict) -> str:
    """Tables V-VII analogues as Markdown."""
    t = paper.TYPICAL_POSE
    out = [f"# Actuator corrections at the typical pose (psi {t['psi_deg']:g} deg, theta {t['theta_deg']:g} deg, "
           f"x {t['x_m']:g}, y {t['y_m']:g}, z {t['z_m']:g} m)", "",
           "dd in um from the corrected pose (Eq 27) and the inverse kinematics; 'residual' is the exact terminal "
           "error left after applying them, relative to the uncompensated error (nonlinear model).", ""]
    for key in ("V", "VI", "VII"):
        out += [f"## {CORRECTION_TITLES[key]}", ""]
        rows = tables[key]
        if not rows:
            out += ["(no transformable error of this kind)", ""]
            continue
        names = [k[3:-3] for k in dd_keys(rows[0])]
        out += ["| error | level | " + " | ".join(f"d{n[1:]} (um)" if n.startswith("d") else n for n in names)
                + " | residual |", "|---|---|" + "---|" * len(names) + "---|"]
        for r in rows:
            out.append(f"| {r['error']} | {r['level']} | " + " | ".join(f"{r[k]:.2f}" for k in dd_keys(r))
                       + f" | {r['residual_after_correction']:.1e} |")
        out.append("")
    return "\n".join(out)


# ---------------------------------------------------------------------------------------
# the calibration study
# ---------------------------------------------------------------------------------------

CALIBRATION_STUDY_HEADER = (
    "case", "kind", "n_commands", "noise_um", "planned", "prior", "true_closure", "model_closure", "machines",
    "tool_before_median_um", "tool_after_median_um", "tool_after_rms_um", "tool_after_p95_um",
    "axis_after_median_deg", "predicted_floor_um", "after_over_floor", "seconds")


def calibration_study_table(table: list[dict]) -> tuple[list[str], list[list[str]]]:
    """:meth:`hkmu.calibration.study.CalibrationStudy.table` (um, deg) as a header and one row per case."""
    rows = [[r["case"], r["kind"], str(r["n_commands"]), str(r["noise_um"]), str(int(r["planned"])), r["prior"],
             r["true_closure"], r["model_closure"], str(r["machines"]), _num(r["tool_before_um"]["median"], ".6g"),
             _num(r["tool_after_um"]["median"], ".6g"), _num(r["tool_after_um"]["rms"], ".6g"),
             _num(r["tool_after_um"]["p95"], ".6g"), _num(r["axis_after_deg"]["median"], ".6g"),
             _num(r["predicted_floor_um"], ".6g"), _num(r["after_over_floor"], ".4g"), _num(r["seconds"], ".3g")]
            for r in table]
    return list(CALIBRATION_STUDY_HEADER), rows
