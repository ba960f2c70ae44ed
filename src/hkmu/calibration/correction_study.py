"""The correction study (a report stage): a drawn machine's tool error over the study grids before
and after :func:`hkmu.calibration.motion.correct`, and the error left on a sample of machines each
corrected with its own errors (round-off when the model is right).

Lengths in m inside, um and deg in the results; poses ``(psi, theta, x0, y0, z0)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from hkmu.calibration.built import BuiltMachine, draw, error_model
from hkmu.calibration.motion import correct, forward_kinematics, nominal_fk, targets_from_poses
from hkmu.core.screws import cross
from hkmu.geometry.kinematics import inverse_kinematics
from hkmu.geometry.machine import Machine
from hkmu.model.exact import exact_pose
from hkmu.model.exact_commands import exact_commands
from hkmu.statistics.accuracy import draw_samples, study_grid


def tool_errors(R, p, point, axis, spindle_axis, offset: float) -> tuple[np.ndarray, np.ndarray]:
    """Tool-point distance (m) and spindle-axis angle (rad) of actual poses (R, p) from targets, (N,) each."""
    a = R @ spindle_axis
    dist = np.linalg.norm(p + offset * a - point, axis=-1)
    ang = np.arctan2(np.linalg.norm(cross(a, axis), axis=-1), np.einsum("ni,ni->n", a, axis))
    return dist, ang


@dataclass(frozen=True, eq=False)
class CorrectionStudy:
    """A drawn machine before and after :func:`correct` over the study grids, and a sample of corrected machines.

    Attributes
    ----------
    built : BuiltMachine  the drawn machine (Monte Carlo machine 0 of ``seed``).
    grids : dict  workspace -> :class:`hkmu.statistics.accuracy.Grid`.
    before_um, after_um : dict  workspace -> (planes, n, n) tool-point error, um (NaN: unreachable or flagged).
    before_axis_deg, after_axis_deg : dict  the same for the spindle axis, deg.
    flagged : dict  workspace -> number of reachable grid poses whose corrected commands are flagged.
    sample_before_um, sample_after_um, sample_after_axis_deg : ndarray
        Machines 1..n_machines of ``seed``, each corrected with its own errors at random poses of
        both grids: tool-point error (um) before and after, axis error after (deg).
    """

    built: BuiltMachine
    seed: int
    grids: dict
    before_um: dict
    after_um: dict
    before_axis_deg: dict
    after_axis_deg: dict
    flagged: dict
    n_machines: int
    sample_before_um: np.ndarray
    sample_after_um: np.ndarray
    sample_after_axis_deg: np.ndarray
    timings_s: dict

    TABLE_HEADER = ("workspace", "poses", "tool point before: mean / max (um)", "after: max (um)",
                    "tool axis before: max (deg)", "after: max (deg)", "flagged after correction")

    def table_rows(self) -> list[list[str]]:
        """Rows of a report table (:attr:`TABLE_HEADER`): per workspace, then the corrected sample."""
        s = self.summary()
        rows = []
        for ws, w in s["workspaces"].items():
            tb, ta = w["tool_point_um"]["before"], w["tool_point_um"]["after"]
            ab, aa = w["tool_axis_deg"]["before"], w["tool_axis_deg"]["after"]
            rows.append([ws, str(w["poses"]), f"{tb['mean']:.1f} / {tb['max']:.1f}", f"{ta['max']:.2g}",
                         f"{ab['max']:.4f}", f"{aa['max']:.2g}", str(w["flagged_after_correction"])])
        sm = s["sample"]
        tb, ta = sm["tool_point_um"]["before"], sm["tool_point_um"]["after"]
        rows.append([f"{sm['machines']} machines, own errors", str(sm["cases"]), f"{tb['mean']:.1f} / {tb['max']:.1f}",
                     f"{ta['max']:.2g}", "-", f"{sm['tool_axis_deg_after']['max']:.2g}", "-"])
        return rows

    def summary(self) -> dict:
        """JSON-ready numbers: per workspace mean / max before and after, the sample's distribution."""
        def stats(a):
            a = np.asarray(a, float)
            a = a[np.isfinite(a)]
            if a.size == 0:
                return None
            return {"mean": float(a.mean()), "median": float(np.median(a)), "p99": float(np.percentile(a, 99)),
                    "max": float(a.max())}

        out: dict[str, Any] = {"seed": self.seed, "closure": self.built.closure, "workspaces": {},
                               "timings_s": self.timings_s}
        for ws in self.grids:
            out["workspaces"][ws] = {
                "poses": int(self.grids[ws].reachable.sum()), "flagged_after_correction": int(self.flagged[ws]),
                "tool_point_um": {"before": stats(self.before_um[ws]), "after": stats(self.after_um[ws])},
                "tool_axis_deg": {"before": stats(self.before_axis_deg[ws]), "after": stats(self.after_axis_deg[ws])},
            }
        out["sample"] = {"machines": self.n_machines, "cases": int(self.sample_after_um.size),
                         "tool_point_um": {"before": stats(self.sample_before_um),
                                           "after": stats(self.sample_after_um)},
                         "tool_axis_deg_after": stats(self.sample_after_axis_deg)}
        return out


def correction_study(machine: Machine, seed: int = 1, n_machines: int = 20, grid: int = 21, *,
                     poses_per_machine: int = 50, closure: str = "paper", offset: float | None = None,
                     progress=None) -> CorrectionStudy:
    """The drawn machine of ``seed`` over both study grids before and after :func:`correct` (exact model),
    and ``n_machines`` more machines of the same seed corrected with their own errors.

    "Before": the nominal commands of each grid pose; "after": the corrected commands, checked
    by exact forward kinematics.  The roll about the spindle is free, so the tool is compared by
    its point and its axis.  ``grid``: points per axis of each plane (:func:`hkmu.statistics.accuracy.study_grid`);
    ``progress(done, total)`` is called after each step.
    """
    import time

    progress = progress or (lambda done, total: None)
    built = draw(machine, seed, closure)
    L = machine.tool_offset if offset is None else float(offset)
    model = built.model_at(L)
    times: dict[str, float] = {}
    out: dict[str, dict[str, Any]] = {k: {} for k in ("before", "after", "before_axis", "after_axis", "flagged")}
    grids = {}
    for k, ws in enumerate(("orientation", "position")):
        t0 = time.perf_counter()
        g = grids[ws] = study_grid(machine, ws, grid)
        poses = g.poses[g.reachable]
        tg = targets_from_poses(machine, poses, L)
        ex = exact_pose(model, poses, built.errors)
        before = tool_errors(ex.R, ex.p, tg.point, tg.axis, machine.spindle_axis, L)
        corr = correct(built, tg)
        ok = np.isfinite(corr.d).all(axis=-1)
        mo = forward_kinematics(built, corr.d[ok], L)
        after = [np.full(len(poses), np.nan) for _ in range(2)]
        for a, v in zip(after, tool_errors(mo.R, mo.p, tg.point[ok], tg.axis[ok], machine.spindle_axis, L),
                        strict=True):
            a[ok] = v
        for a in after:
            a[~corr.reachable] = np.nan
        out["before"][ws], out["before_axis"][ws] = g.fill(before[0] * 1e6), g.fill(np.degrees(before[1]))
        out["after"][ws], out["after_axis"][ws] = g.fill(after[0] * 1e6), g.fill(np.degrees(after[1]))
        out["flagged"][ws] = int((~corr.reachable).sum())
        times[ws] = time.perf_counter() - t0
        progress(k + 1, 3)
    t0 = time.perf_counter()
    em = error_model(machine, closure) if L == machine.tool_offset else model
    deltas = draw_samples(em.sigmas, n_machines + 1, seed)[1:]
    pool = np.concatenate([g.poses[g.reachable] for g in grids.values()])
    rng = np.random.default_rng([seed, 1])
    pick = rng.integers(0, len(pool), (n_machines, poses_per_machine)).ravel()
    poses, delta = pool[pick], np.repeat(deltas, poses_per_machine, axis=0)
    tg = targets_from_poses(machine, poses, L)
    ex = exact_pose(model, poses, delta)
    s_before = tool_errors(ex.R, ex.p, tg.point, tg.axis, machine.spindle_axis, L)[0]
    if model.rule.solves_commands:
        d = inverse_kinematics(machine, poses, check=False).d + exact_commands(model, poses, delta, tg.point,
                                                                              tg.axis).actuators
    else:  # each machine through the public path
        d = np.concatenate([correct(built.with_errors(dl), tg.rows(slice(k * poses_per_machine,
                                                                          (k + 1) * poses_per_machine))).d
                            for k, dl in enumerate(deltas)])
    fk = nominal_fk(machine, d, poses)
    ex = exact_pose(model, np.where(fk.converged[:, None], fk.pose, poses), delta)
    s_after = tool_errors(ex.R, ex.p, tg.point, tg.axis, machine.spindle_axis, L)
    times["sample"] = time.perf_counter() - t0
    progress(3, 3)
    return CorrectionStudy(built=built, seed=seed, grids=grids, before_um=out["before"], after_um=out["after"],
                           before_axis_deg=out["before_axis"], after_axis_deg=out["after_axis"],
                           flagged=out["flagged"], n_machines=n_machines, sample_before_um=s_before * 1e6,
                           sample_after_um=np.where(fk.converged, s_after[0] * 1e6, np.nan),
                           sample_after_axis_deg=np.where(fk.converged, np.degrees(s_after[1]), np.nan),
                           timings_s=times)
