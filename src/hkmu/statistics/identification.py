"""Source error identification (paper Sec 4-4.2, Eqs 26-28, Tables V-VII) and ours.

Three methods sort the 89 source errors into compensable and noncompensable ones:

``projection`` (Eq 26)
    Project each error's twist on the driving (actuation) and constraint wrenches of its own
    module: a parallel-limb error on its limb's actuation wrench and constraint wrenches
    (force and, for a PRU, couple), a gantry error on the gantries' driving forces and the
    serial module's constraint wrenches (Eq 11).  Compensable when every constraint
    projection vanishes at every sampled pose.  Vanishing means below ``THRESHOLD`` times
    the error's natural scale (1 m per m for translations, ``L`` = r_b m per rad for
    rotations; constraint rows as forces in m and couples times ``L``).

``modified`` (Sec 4.1-4.2, Figs 6-7)
    Of the errors left noncompensable: a gantry error whose terminal twist lies in the span
    of the five actuators' terminal twists (the platform's driving directions z, psi, theta
    and the gantries) at every sampled pose and at the typical pose is *transformable*
    through the parallel module; a limb error is transformable when its terminal twist lies
    in the span of the gantries' driving directions (``via`` "serial"), or, with a partner
    error of the same kind and direction in another limb, when their common mode lies in the
    span of the actuators (``via`` "partner"): then the common mode is compensable and the
    differential mode remains as a combined noncompensable error named ``<partner>-<error>``
    (the paper's ``dx'_i = dx_2_i - dx_1_i``).  A transformable error must be correctable
    within the strokes at the typical pose: its first-order actuator corrections at its
    tolerance (``dd = -A^+ t``, equal to the corrected pose of Eq 27 run through the inverse
    kinematics to first order; :func:`corrections` does the latter exactly) keep d1..d5
    inside the strokes.  The share of sampled poses where they do is recorded as evidence.

``machine`` (ours)
    At each pose the five actuators and the free rotation about the spindle axis (a rotation
    of the tool about its own axis does not change the cut) span all six directions of the
    terminal twist: ``min |t + A dd + rho s_w|``.  Per error: the
    share of its effect that cancels, the stroke use, whether it strains the overconstrained
    head (with the spread between the ``paper`` and ``lstsq`` closures), and whether it can
    be identified at all from terminal measurements.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from itertools import permutations
from typing import Any

import numpy as np

from hkmu import paper
from hkmu.core.linalg import stacked_rank, weighted_lstsq, weighted_pinv
from hkmu.core.screws import angles_xyz, so3_exp
from hkmu.geometry.kinematics import inverse_kinematics, limb_joint_axes, limb_wrenches
from hkmu.geometry.poses import serial_joint_axes, serial_wrenches, stroke_margin
from hkmu.model.errors import ErrorModel, SourceError, error_directions, error_twists
from hkmu.model.exact import terminal_error
from hkmu.model.frames import chain_frames
from hkmu.statistics.accuracy import study_grid

THRESHOLD = 1e-9
"""Relative size below which a projection or residual counts as zero (see module docstring)."""

TOLERANCE_LEVELS = (0.01, 0.02, 0.05, 0.1)
"""Tolerance levels of Tables V-VII: mm for translations, degrees for rotations."""

METHODS = ("projection", "modified", "machine")


def typical_pose(machine=None) -> np.ndarray:
    """The typical pose of Tables V-VII: (psi, theta, x0, y0, z0) in rad and m -- the machine file's
    ``[study] typical_pose``, or the paper's."""
    study = getattr(machine, "study", None)
    if study is not None:
        return study.typical_pose.copy()
    t = paper.TYPICAL_POSE
    return np.array([math.radians(t["psi_deg"]), math.radians(t["theta_deg"]), t["x_m"], t["y_m"], t["z_m"]])


def sample_poses(machine, n: int = 7) -> np.ndarray:
    """Reachable poses covering both study workspaces: their grids at ``n x n`` per plane, (P, 5)."""
    out = []
    for ws in ("orientation", "position"):
        g = study_grid(machine, ws, n)
        out.append(g.poses[g.reachable])
    return np.concatenate(out)


# ---------------------------------------------------------------------------------------
# Projections on the own module's wrenches (Eq 26)
# ---------------------------------------------------------------------------------------


def own_module_projections(model: ErrorModel, poses) -> dict[str, dict[str, Any]]:
    """Projections of every source error's twist on its own module's wrenches.

    Returns
    -------
    dict
        name -> ``{"actuation": (P, a), "constraint": (P, c), "labels": [...]}``: reciprocal
        products with unit wrenches (forces in m, couples times ``L`` in m), per unit error.
    """
    m = model.machine
    L = model.couple_length
    ik = inverse_kinematics(m, poses, check=False)
    out: dict[str, dict[str, Any]] = {}
    chains = limb_joint_axes(m, ik.state)
    wrenches = limb_wrenches(m, ik.state, chains)
    for k, (limb, chain, W) in enumerate(zip(m.head.limbs, chains, wrenches, strict=True)):
        R, O = chain_frames(chain)
        G = error_twists(R, O, model.components[k])  # (P, n_k, 6)
        actuation, W_forces, W_couples = W["actuation"], W["constraint_forces"], W["constraint_couples"]
        assert W_forces is not None and W_couples is not None  # every limb has its constraint wrenches
        act = (np.einsum("pi,pei->pe", actuation, G)[..., None] if actuation is not None
               else np.zeros(G.shape[:2] + (0,)))
        forces = [W_forces[:, c] for c in range(W_forces.shape[1])]
        couples = [W_couples[:, c] * L for c in range(W_couples.shape[1])]
        cons = np.stack([np.einsum("pi,pei->pe", w, G) for w in forces + couples], axis=-1) if forces + couples \
            else np.zeros(G.shape[:2] + (0,))
        force_label = "force along the R axis through B" if m.classic else "constraint force"
        labels = [force_label] * len(forces) + ["couple normal to the U axes"] * len(couples)
        names = [f"d{c}_{limb.name}_{j}" for j, cs in enumerate(model.components[k], start=1) for c in cs]
        for e, name in enumerate(names):
            out[name] = {"actuation": act[:, e], "constraint": cons[:, e], "labels": labels}
    d_serial = ik.d[..., m.n_head_actuators:]
    schain = serial_joint_axes(m, d_serial)
    R, O = chain_frames(schain)
    G = error_twists(R, O, model.components[len(m.head.limbs)])
    W_serial = serial_wrenches(m, d_serial)
    act = np.einsum("pai,pei->pea", W_serial["actuation"], G)
    cons_rows = np.concatenate([W_serial["constraint_forces"], W_serial["constraint_couples"] * L], axis=1)
    cons = np.einsum("pci,pei->pec", cons_rows, G)
    labels = ["vertical force"] + [f"couple about {a}" for a in "xyz"]
    serial_name = m.chain_names[-1]
    names = [f"d{c}_{serial_name}_{j}" for j, cs in enumerate(model.components[len(m.head.limbs)], start=1) for c in cs]
    for e, name in enumerate(names):
        out[name] = {"actuation": act[:, e], "constraint": cons[:, e], "labels": labels}
    return out


@dataclass
class Identification:
    """Result of one identification method.

    ``compensable`` and ``noncompensable`` are lists of names (combined errors like
    ``dx_2_1-dx_1_1`` included); ``evidence`` explains each decision.
    """

    method: str
    compensable: list
    noncompensable: list
    evidence: dict
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        out = {"method": self.method, "compensable": list(self.compensable),
               "noncompensable": list(self.noncompensable),
               "counts": {"compensable": len(self.compensable), "noncompensable": len(self.noncompensable)},
               "evidence": self.evidence}
        out.update(self.extra)
        return out


def _scale(model: ErrorModel, name: str) -> float:
    """Natural scale of a unit error: 1 (m per m) for translations, L (m per rad) for rotations."""
    return model.couple_length if name.startswith(("dpsi", "dtheta", "dphi")) else 1.0


def _pose_dict(pose) -> dict:
    return {"psi_deg": math.degrees(pose[0]), "theta_deg": math.degrees(pose[1]), "x_m": float(pose[2]),
            "y_m": float(pose[3]), "z_m": float(pose[4])}


def projection_method(model: ErrorModel, poses=None) -> Identification:
    """The projection method (Eq 26) over the sampled poses.

    Parameters
    ----------
    poses : array_like (P, 5), optional
        ``(psi, theta, x0, y0, z0)`` in rad and m; default :func:`sample_poses`.

    Returns
    -------
    Identification
        With per-error evidence: the largest constraint projection (relative to the error's
        scale), on which wrench and at which pose, and the largest actuation projection.
    """
    poses = sample_poses(model.machine) if poses is None else np.asarray(poses, float)
    proj = own_module_projections(model, poses)
    comp: list[str] = []
    non: list[str] = []
    evidence: dict[str, dict[str, Any]] = {}
    for e in model.errors:
        if e.kind != "source":
            continue
        p = proj[e.name]
        s = _scale(model, e.name)
        cons = np.abs(p["constraint"]) / s  # (P, c)
        act = np.abs(p["actuation"]) / s
        act_max = float(act.max()) if act.size else 0.0  # a passive limb has no actuation wrench
        if cons.shape[-1]:
            k_pose, k_row = map(int, np.unravel_index(int(np.argmax(cons)), cons.shape))
            worst, label = float(cons[k_pose, k_row]), p["labels"][k_row]
        else:  # a limb that does not constrain the platform (six joint freedoms)
            k_pose, worst, label = 0, 0.0, "none (the limb does not constrain the platform)"
        is_comp = worst < THRESHOLD
        (comp if is_comp else non).append(e.name)
        evidence[e.name] = {
            "module": e.module,
            "max_constraint_projection": worst,
            "constraint": label,
            "pose": _pose_dict(poses[k_pose]),
            "max_actuation_projection": act_max,
            "no_effect_on_module": bool(worst < THRESHOLD and act_max < THRESHOLD),
        }
    return Identification("projection", comp, non, evidence, {"n_poses": int(len(poses)), "threshold": THRESHOLD})


# ---------------------------------------------------------------------------------------
# Spans of the actuators' terminal twists
# ---------------------------------------------------------------------------------------


def span_residual(A, t, w) -> tuple[np.ndarray, np.ndarray]:
    """Weighted least squares ``min |w (t + A x)|``: relative residual and x (see
    :func:`hkmu.core.linalg.weighted_lstsq`); A (P, 6, a), t (P, 6, k), w (6,) -> (P, k), (P, a, k)."""
    return weighted_lstsq(A, t, w)


@dataclass(frozen=True, eq=False)
class _Maps:
    poses: np.ndarray
    J: np.ndarray  # (P, 6, n)
    Jw: np.ndarray  # (P, 6, 5) actuators
    names: list
    d: np.ndarray  # (P, 5)


def _maps(model: ErrorModel, poses) -> _Maps:
    poses = np.atleast_2d(np.asarray(poses, float))
    ik = inverse_kinematics(model.machine, poses, check=False)
    emap = model.from_state(ik)
    return _Maps(poses=poses, J=emap.J, Jw=emap.J[..., model.actuator_columns], names=model.names, d=ik.d)


class _Spans:
    """The maps at the sampled poses and at the typical pose, and the spans the modified
    method tests terminal twists against (``actuators``: all five; ``gantries``: the serial
    actuators), each with its weighted pseudo-inverse computed once."""

    def __init__(self, model: ErrorModel, poses: np.ndarray):
        self.model = model
        self.w = model.twist_weights
        self.maps = (_maps(model, poses), _maps(model, typical_pose(model.machine)))
        gantries = list(range(model.machine.n_head_actuators, len(model.machine.actuator_names)))
        self.spans = {"actuators": [mp.Jw for mp in self.maps], "gantries": [mp.Jw[..., gantries] for mp in self.maps]}
        self._pinv = {k: [weighted_pinv(A, self.w) for A in v] for k, v in self.spans.items()}

    def _solve(self, span: str, vectors: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """Relative residual (P, k) and minimiser (P, a, k) of ``min |w (J v + A x)|`` per error
        vector v (k, n), at the sampled poses and at the typical pose."""
        out = []
        for mp, A, Ap in zip(self.maps, self.spans[span], self._pinv[span], strict=True):
            t = mp.J @ vectors.T  # (P, 6, k)
            x = -(Ap @ t)
            tw = t * self.w[:, None]
            nt = np.linalg.norm(tw, axis=-2)
            rel = np.linalg.norm(tw + (A @ x) * self.w[:, None], axis=-2) / np.where(nt > 0, nt, 1.0)
            out.append((np.where(nt > 0, rel, 0.0), x))
        return out

    def worst_residual(self, span: str, vectors: np.ndarray) -> np.ndarray:
        """Largest relative residual outside ``span`` over all poses and the typical pose, (k,)."""
        (rel, _), (rel_t, _) = self._solve(span, vectors)
        return np.maximum(rel.max(axis=0), rel_t.max(axis=0))

    def stroke_check(self, vectors: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Do the first-order corrections of error vectors (k, n) keep d1..d5 within the strokes?

        Returns ``ok`` at the typical pose (k,), the share of sampled poses where they do (k,)
        and the corrections at the typical pose (k, 5), m.
        """
        (_, x), (_, x_t) = self._solve("actuators", vectors)
        m, (mp, mt) = self.model.machine, self.maps
        ok_all = np.all(stroke_margin(m, mp.d[:, None, :] + np.swapaxes(x, -1, -2)) >= -1e-12, axis=-1)  # (P, k)
        ok_typ = np.all(stroke_margin(m, mt.d[:, None, :] + np.swapaxes(x_t, -1, -2)) >= -1e-12, axis=-1)[0]
        return ok_typ, ok_all.mean(axis=0), np.swapaxes(x_t[0], 0, 1)


# ---------------------------------------------------------------------------------------
# Corrected pose and actuator corrections (Eq 27, Tables V-VII)
# ---------------------------------------------------------------------------------------


def corrections(model: ErrorModel, pose, delta) -> dict[str, np.ndarray]:
    """Actuator corrections that cancel an error vector at one pose, two ways.

    * ``first_order``: ``dd = -A^+ t`` with ``A`` the actuators' terminal twists (6 x 5)
      and ``t = J delta``;
    * ``corrected_pose``: the exact terminal error of the displaced machine (the nonlinear
      model) turned into a corrected platform pose -- orientation ``Exp(-omega) R`` (Eq 27:
      a rotation by the error angle about its axis, the opposite way) and position moved
      back by the tool point's displacement -- and ``dd = IK(corrected) - IK(nominal)``.
      ``phi_residual`` is the rotation about the platform normal that the corrected pose
      would need and the unit cannot make (0 for a transformable error).

    Parameters
    ----------
    pose : (5,)   rad and m.
    delta : (n,) or (k, n)  error vector(s), SI.

    Returns
    -------
    dict with ``first_order`` (5,), ``corrected_pose`` (5,), ``phi_residual`` (rad),
    ``first_order_residual`` (relative), ``corrected`` (the corrected pose, 5), in m and
    rad; with a leading axis (k,) for k error vectors.
    """
    pose = np.asarray(pose, float)
    deltas = np.atleast_2d(np.asarray(delta, float))
    mp = _maps(model, pose)
    rel, x = weighted_lstsq(mp.Jw[0], mp.J[0] @ deltas.T, model.twist_weights)  # (k,), (5, k)
    exact, _ = terminal_error(model, pose, deltas)
    omega, dp = exact[:, :3], exact[:, 3:]
    ik = inverse_kinematics(model.machine, pose)
    R_new = so3_exp(-omega) @ ik.state.R  # (k, 3, 3)
    angles = angles_xyz(R_new)
    new_tool = model.tool_point(ik.state.R, ik.state.p) - dp
    # position of O' for the new orientation, then in worktable coordinates
    o_prime = new_tool - model.tool_offset * (R_new @ model.machine.spindle_axis)
    table = ik.state.p - pose[2:5]  # worktable origin in the fixed frame (axes parallel)
    new_pose = np.concatenate([angles[:, :2], o_prime - table], axis=-1)
    d_new = inverse_kinematics(model.machine, new_pose, check=False).d
    out = {"first_order": x.T, "corrected_pose": d_new - mp.d[0], "phi_residual": angles[:, 2],
           "first_order_residual": rel, "corrected": new_pose}
    if np.ndim(delta) == 1:
        out = {k: (float(v[0]) if v.ndim == 1 else v[0]) for k, v in out.items()}
    return out


# ---------------------------------------------------------------------------------------
# Modified projection method (Eq 28)
# ---------------------------------------------------------------------------------------


def _partners(model: ErrorModel) -> dict[str, list[tuple[str, float]]]:
    """Same-kind errors of other limbs whose home direction is parallel: name -> [(partner, sign)]."""
    dirs = error_directions(model.machine)
    errs = [e for e in model.errors if e.kind == "source" and e.module == "parallel"]
    out: dict[str, list[tuple[str, float]]] = {}
    for e in errs:
        for f in errs:
            if f.limb == e.limb or f.frame != e.frame or f.component != e.component:
                continue
            c = float(np.dot(dirs[e.name]["direction"], dirs[f.name]["direction"]))
            if abs(abs(c) - 1.0) < 1e-9:
                out.setdefault(e.name, []).append((f.name, math.copysign(1.0, c)))
    return out


PARALLEL_RULES = ("gantries", "actuators")


def modified_projection_method(model: ErrorModel, poses=None, projection: Identification | None = None,
                               parallel_rule: str = "gantries") -> Identification:
    """The modified projection method of Sec 4.1-4.2 (Eq 28) over the sampled poses.

    ``parallel_rule`` decides which single limb errors are transformable: ``gantries`` (a
    limb error whose terminal twist lies along the gantries' driving directions, the rule
    as the issue states it) or ``actuators`` (along the driving directions of all five
    actuators, the reading of the paper's Sec 4 step 3, "the driving direction of the other
    limbs and serial module").  Step 2 (:func:`_serial_step`), step 3 (:func:`_limb_step`)
    and the partner pairs (:func:`_partner_step`) each test all their errors at once.
    """
    if parallel_rule not in PARALLEL_RULES:
        raise ValueError(f"parallel_rule must be one of {', '.join(PARALLEL_RULES)}, got {parallel_rule!r}")
    poses = sample_poses(model.machine) if poses is None else np.asarray(poses, float)
    proj = projection if projection is not None else projection_method(model, poses)
    spans = _Spans(model, poses)
    non = list(proj.noncompensable)
    evidence: dict[str, dict] = {}
    transformable: dict[str, dict] = {}
    _serial_step(spans, [n for n in non if _error(model, n).module == "serial"], evidence, transformable)
    pending = _limb_step(spans, [n for n in non if _error(model, n).module == "parallel"], parallel_rule, evidence,
                         transformable)
    combined = _partner_step(spans, pending, evidence, transformable)
    comp = list(proj.compensable) + [n for n in non if n in transformable]
    noncomp = [combined.get(n, n) for n in non if n not in transformable]
    extra = {"transformable": transformable, "combined": {v: k for k, v in combined.items()},
             "added_over_projection": len(comp) - len(proj.compensable), "parallel_rule": parallel_rule,
             "n_poses": int(len(poses)), "typical_pose": paper.TYPICAL_POSE}
    ev = {k: dict(v) for k, v in proj.evidence.items()}
    for k, v in evidence.items():
        ev.setdefault(k, {}).update(v)
    return Identification("modified", comp, noncomp, ev, extra)


def _error(model: ErrorModel, name: str) -> SourceError:
    return model.errors[model.names.index(name)]


def _unit_vectors(model: ErrorModel, names: list[str], scales=None) -> np.ndarray:
    """Error vectors (k, n): ``scales[i]`` (default 1) at the column of ``names[i]``."""
    col = {n: k for k, n in enumerate(model.names)}
    v = np.zeros((len(names), len(model.names)))
    v[np.arange(len(names)), [col[n] for n in names]] = 1.0 if scales is None else scales
    return v


def _stroke_record(spans: _Spans, vectors: np.ndarray) -> list[dict]:
    """Per error vector at its tolerance: within the strokes at the typical pose, the share of
    sampled poses where it is, and the corrections at the typical pose."""
    ok_typ, frac, dd = spans.stroke_check(vectors)
    return [{"within_strokes_at_typical_pose": bool(o), "within_strokes_fraction": float(f),
             "dd_at_tolerance_m": d.tolist()} for o, f, d in zip(ok_typ, frac, dd, strict=True)]


def _serial_step(spans: _Spans, names: list[str], evidence: dict, transformable: dict) -> None:
    """Step 2 (Sec 4.1): gantry errors whose terminal twist lies in the span of the five actuators."""
    if not names:
        return
    worst = spans.worst_residual("actuators", _unit_vectors(spans.model, names))
    ok = [n for n, r in zip(names, worst, strict=True) if r < THRESHOLD]
    tol = {e.name: e.tolerance for e in spans.model.errors}
    records = dict(zip(ok, _stroke_record(spans, _unit_vectors(spans.model, ok, [tol[n] for n in ok])), strict=True)) \
        if ok else {}
    for name, r in zip(names, worst, strict=True):
        rec = {"residual_outside_actuators": float(r)} | records.get(name, {})
        if name in records and rec["within_strokes_at_typical_pose"]:
            transformable[name] = {"via": "parallel", "check": "terminal twist in the span of the five "
                                   "actuators (platform z, psi, theta and the gantries); corrections within the "
                                   "strokes at the typical pose", **rec}
        evidence[name] = rec


def _limb_step(spans: _Spans, names: list[str], parallel_rule: str, evidence: dict, transformable: dict) -> list[str]:
    """Step 3 (Sec 4.2): limb errors along the gantries (or, with ``parallel_rule="actuators"``,
    along all five actuators).  Returns the errors left for the partner pairs."""
    if not names:
        return []
    vectors = _unit_vectors(spans.model, names)
    worst_s = spans.worst_residual("gantries", vectors)
    worst_a = spans.worst_residual("actuators", vectors)
    (rel_a, _), _ = spans._solve("actuators", vectors)
    via = ["serial" if s < THRESHOLD else ("parallel" if parallel_rule == "actuators" and a < THRESHOLD else None)
           for s, a in zip(worst_s, worst_a, strict=True)]
    candidates = [n for n, v in zip(names, via, strict=True) if v is not None]
    tol = {e.name: e.tolerance for e in spans.model.errors}
    records = dict(zip(candidates, _stroke_record(spans, _unit_vectors(spans.model, candidates,
                                                                       [tol[n] for n in candidates])),
                       strict=True)) if candidates else {}
    pending = []
    for k, name in enumerate(names):
        rec = {"residual_outside_gantries": float(worst_s[k]), "residual_outside_actuators": float(rel_a[:, k].max())}
        if via[k] is None:
            pending.append(name)
        else:
            rec.update(records[name])
            if rec["within_strokes_at_typical_pose"]:
                what = ("the gantries' driving directions" if via[k] == "serial"
                        else "the driving directions of the five actuators")
                transformable[name] = {"via": via[k], "check": f"terminal twist along {what}; corrections within "
                                       "the strokes at the typical pose", **rec}
        evidence[name] = rec
    return pending


def _partner_step(spans: _Spans, pending: list[str], evidence: dict, transformable: dict) -> dict[str, str]:
    """Partner pairs (Sec 4.2): the common mode of two same-kind, parallel limb errors in the
    span of the actuators.  Returns ``{second member: combined name}``."""
    model = spans.model
    partners = _partners(model)
    pairs = []
    for name in pending:
        for partner, sign in partners.get(name, []):
            if partner in pending:
                e, f = _error(model, name), _error(model, partner)
                first, second = (name, partner) if e.limb < f.limb else (partner, name)
                pairs.append((name, partner, first, second, sign))
    if not pairs:
        return {}
    common = np.array([_unit_vectors(model, [p[2]])[0] + p[4] * _unit_vectors(model, [p[3]])[0] for p in pairs])
    worst = spans.worst_residual("actuators", common)
    tol = {e.name: e.tolerance for e in model.errors}
    strokes = _stroke_record(spans, common * np.array([tol[p[2]] for p in pairs])[:, None])
    combined: dict[str, str] = {}
    taken: set[str] = set()
    for (name, partner, first, second, sign), w, rec in zip(pairs, worst, strokes, strict=True):
        if name in taken or partner in taken:
            continue
        if w >= THRESHOLD:
            evidence[name].setdefault("partner_checks", []).append(
                {"partner": partner, "common_mode_residual_outside_actuators": float(w)})
            continue
        if not rec["within_strokes_at_typical_pose"]:
            continue
        label = f"{second}-{first}" if sign > 0 else f"{second}+{first}"
        transformable[first] = {"via": "partner", "partner": second, "combined_noncompensable": label,
                                "check": "common mode of the pair in the span of the actuators; the differential "
                                         "mode stays noncompensable",
                                "common_mode_residual_outside_actuators": float(w), **rec}
        combined[second] = label
        taken.update((first, second))
    return combined


# ---------------------------------------------------------------------------------------
# Whole-machine compensability (ours)
# ---------------------------------------------------------------------------------------


def machine_method(model: ErrorModel, poses=None) -> Identification:
    """Whole-machine compensability: five actuators plus the free spindle roll.

    A rotation of the tool about its own axis does not change the cut, so the actuators and
    that roll together span all six directions of the terminal twist at a regular pose.

    Parameters
    ----------
    poses : array_like (P, 5), optional
        ``(psi, theta, x0, y0, z0)`` in rad and m; default :func:`sample_poses`.

    Returns
    -------
    Identification
        Compensable when ``min |t + A dd + rho s_w|_W`` vanishes at every pose (first order);
        ``extra`` holds ``compensable_fraction``, ``strain_inducing``, ``stroke_limited``
        (share of poses where the correction at tolerance leaves a stroke),
        ``not_identifiable`` and ``no_effect``.
    """
    m = model.machine
    poses = sample_poses(m) if poses is None else np.asarray(poses, float)
    mp = _maps(model, poses)
    w = model.twist_weights
    ik = inverse_kinematics(m, poses, check=False)
    A = np.concatenate([mp.Jw, model.spindle_roll(ik.state.R)[..., None]], axis=-1)  # (P, 6, 6): with the roll
    src = [k for k, e in enumerate(model.errors) if e.kind == "source"]
    T = mp.J[..., src]  # (P, 6, 89)
    rel, x = weighted_lstsq(A, T, w)
    use = np.abs(x[:, :5, :] * model.tolerances[src]) / np.maximum(stroke_margin(m, mp.d)[..., None], 1e-12)
    strain, spread, eff = _strain(model, ik, T, src)
    ident = _identifiable(model, mp.J)
    evidence, fraction, limited_frac, strain_list = {}, {}, {}, []
    comp: list[str] = []
    non: list[str] = []
    names = [model.names[k] for k in src]
    for j, name in enumerate(names):
        scale = _scale(model, name)
        has_effect = bool(eff[:, j].max() > THRESHOLD * scale)
        frac = float(1.0 - np.mean(rel[:, j] ** 2)) if has_effect else 1.0
        if strain[j] > THRESHOLD * scale:
            strain_list.append(name)
        fraction[name] = frac
        limited_frac[name] = float(np.any(use[:, :, j] > 1.0, axis=1).mean())
        (comp if frac > 1.0 - 1e-9 else non).append(name)
        evidence[name] = {
            "has_effect": has_effect,
            "max_residual": float(rel[:, j].max()),
            "max_stroke_use_at_tolerance": float(use[:, :, j].max()),
            "stroke_use_worst_pose": _pose_dict(poses[int(np.argmax(use[:, :, j].max(axis=1)))]),
            "strain_m_per_unit": float(strain[j]),
            "closure_spread": float(spread[:, j].max()) if has_effect else 0.0,
            "identifiable": bool(ident[src[j]]),
            "spindle_roll_used": float(np.abs(x[:, 5, j]).max()),
        }
    robust = [n for n in comp if n not in strain_list and evidence[n]["has_effect"]]
    other = model.rule.other
    extra = {"compensable_fraction": fraction, "strain_inducing": strain_list, "stroke_limited": limited_frac,
             "compensable_without_strain": robust,
             "not_identifiable": [n for n in names if not evidence[n]["identifiable"]],
             "no_effect": [n for n in names if not evidence[n]["has_effect"]],
             "max_condition": float(np.linalg.cond(A * w[:, None]).max()), "n_poses": int(len(poses)),
             "closures": {"model": model.closure, "compared_with": other}}
    return Identification("machine", comp, non, evidence, extra)


def _strain(model: ErrorModel, ik, T: np.ndarray, src: list[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Strain of the overconstrained head per error: the largest incompatibility of the
    stacked wrench equations in the ``lstsq`` closure (m per unit error, (n_src,)); the
    spread between the two closures' terminal twists relative to the effect (P, n_src); and
    the weighted effect itself (P, n_src)."""
    other = ErrorModel(model.machine, model.rule.other, couple_length=model.couple_length,
                       tool_offset=model.tool_offset)
    omap = other.from_state(ik)
    lst = omap if other.rule.has_incompatibility else model.from_state(ik)
    strain = np.linalg.norm(lst.incompatibility[..., src], axis=-2).max(axis=0)
    w = model.twist_weights[:, None]
    eff = np.linalg.norm(T * w, axis=-2)
    spread = np.linalg.norm((T - omap.J[..., src]) * w, axis=-2) / np.where(eff > 0, eff, 1.0)
    return strain, spread, eff


def _identifiable(model: ErrorModel, J: np.ndarray) -> np.ndarray:
    """Per error (n,): identifiable from terminal measurements, i.e. its column (weighted, over
    all poses) is not in the span of the others (no null vector of the stacked map uses it)."""
    B = (J * model.twist_weights[:, None]).reshape(-1, J.shape[-1])
    norm = np.linalg.norm(B, axis=0)
    effect = norm > THRESHOLD * norm.max()
    _, sv, vt = stacked_rank(B, effect, rtol=1e-8, vectors=True)
    assert vt is not None  # vectors=True
    null = vt[sv < 1e-8]
    ident = np.zeros(B.shape[1], bool)
    ident[np.flatnonzero(effect)] = np.abs(null).max(axis=0) < 1e-6 if len(null) else True
    return ident


def identify(model: ErrorModel, method: str, poses=None, parallel_rule: str = "gantries") -> Identification:
    """Run one identification method (``projection``, ``modified`` or ``machine``)."""
    if method == "projection":
        return projection_method(model, poses)
    if method == "modified":
        return modified_projection_method(model, poses, parallel_rule=parallel_rule)
    if method == "machine":
        return machine_method(model, poses)
    raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")


# ---------------------------------------------------------------------------------------
# Comparison with the paper's Eqs 26 and 28
# ---------------------------------------------------------------------------------------


def _base_name(name: str) -> str:
    """The error a name stands for: a combined ``b-a`` (or ``b+a``) replaces ``b``."""
    return name.replace("+", "-").split("-")[0]


def compare_with_paper(model: ErrorModel, result: Identification) -> dict:
    """Our sets next to the paper's Eq 26 (projection) or Eq 28 (modified), with reasons.

    Each error whose class differs gets a reason, first match wins: a known inconsistency of
    the paper (``paper.KNOWN_INCONSISTENCIES``); no first-order effect on its module in our
    frames; an axis labelling of its local frame (our classes of that frame equal the
    paper's after one permutation of x, y, z applied to translations and rotations alike);
    the rule for single limb errors (limb-3 errors lie in the actuators' span but not along
    the gantries); otherwise "genuine disagreement".
    """
    which = {"projection": (paper.EQ26_COMPENSABLE, paper.EQ26_NONCOMPENSABLE, "Eq 26"),
             "modified": (paper.EQ28_COMPENSABLE, paper.EQ28_NONCOMPENSABLE, "Eq 28")}
    if result.method not in which:
        raise ValueError("compare_with_paper: only the projection and modified methods have paper results")
    p_comp, p_non, label = which[result.method]
    p_class = {n: "compensable" for n in p_comp} | {_base_name(n): "noncompensable" for n in p_non}
    ours = {n: "compensable" for n in result.compensable} | {_base_name(n): "noncompensable"
                                                              for n in result.noncompensable}
    dirs = error_directions(model.machine)
    errs = {e.name: e for e in model.errors if e.kind == "source"}
    no_effect = {n for n, ev in result.evidence.items() if ev.get("no_effect_on_module")}
    relabel = _axis_relabelings(errs, ours, p_class)
    rows, agree = [], 0
    for name, e in errs.items():
        ours_c, paper_c = ours.get(name), p_class.get(name)
        same = ours_c == paper_c
        agree += same
        reason = ""
        if not same:
            key = (result.method, name)
            if key in paper.KNOWN_INCONSISTENCIES:
                reason = "paper: " + paper.KNOWN_INCONSISTENCIES[key]
            elif name in no_effect:
                reason = "no first-order effect on its module in our frames (a motion its own joint absorbs)"
            elif name in relabel:
                reason = "frame axis labelling: " + relabel[name]
            elif result.method == "modified" and e.limb == "3" and result.evidence.get(name, {}).get(
                    "residual_outside_actuators", 1.0) < THRESHOLD:
                reason = ("rule for single limb errors: its terminal twist lies in the span of the five actuators "
                          "but not along the gantries alone (parallel_rule='actuators' accepts it)")
            else:
                reason = "genuine disagreement"
        rows.append({"name": name, "ours": ours_c, "paper": paper_c, "agree": same,
                     "direction_home": dirs[name]["direction"], "kind": "rotation" if e.is_rotation else "translation",
                     "reason": reason})
    return {"equation": label, "n_agree": agree, "n_errors": len(errs),
            "counts_ours": {"compensable": len(result.compensable), "noncompensable": len(result.noncompensable)},
            "counts_paper": {"compensable": len(p_comp), "noncompensable": len(p_non)}, "rows": rows}


def _axis_relabelings(errs, ours, theirs) -> dict:
    """Per error, an explanation by a relabelling of its local frame's axes, where one exists.

    For each frame, the permutation of (x, y, z) -- applied to translations and rotations
    alike -- that makes the most of our classes equal the paper's; an error whose paper
    class equals our class of its relabelled name is explained by it.
    """
    frames: dict = {}
    for e in errs.values():
        frames.setdefault((e.limb, e.frame), []).append(e)
    lin, rot = ("x", "y", "z"), ("psi", "theta", "phi")
    out = {}
    for members in frames.values():
        comps = {e.component for e in members}
        best, best_score = None, sum(ours.get(e.name) == theirs.get(e.name) for e in members)
        for perm in permutations(range(3)):
            m = {lin[i]: lin[perm[i]] for i in range(3)} | {rot[i]: rot[perm[i]] for i in range(3)}
            if perm == (0, 1, 2) or {m[c] for c in comps} != comps:
                continue
            score = sum(ours.get(e.name.replace(f"d{e.component}_", f"d{m[e.component]}_", 1)) == theirs.get(e.name)
                        for e in members)
            if score > best_score:
                best, best_score = m, score
        if best is None:
            continue
        for e in members:
            other = e.name.replace(f"d{e.component}_", f"d{best[e.component]}_", 1)
            if ours.get(e.name) != theirs.get(e.name) and ours.get(other) == theirs.get(e.name):
                out[e.name] = (f"the paper's {e.name} is our {other} "
                               f"(axes of local frame {e.frame} labelled differently)")
    return out


# ---------------------------------------------------------------------------------------
# Tables V-VII analogues
# ---------------------------------------------------------------------------------------


def correction_tables(model: ErrorModel, modified: Identification, levels=TOLERANCE_LEVELS) -> dict:
    """Actuator corrections that compensate each transformable error at the typical pose.

    Table V: gantry errors made compensable through the parallel module; Table VI: single
    limb errors; Table VII: the partner pairs (both errors at the level, ``a~b``).  Levels
    in mm for translations and degrees for rotations.  Each row gives dd1..dd5 (um) from the
    corrected pose and the inverse kinematics (Eq 27), the first-order value, the rotation
    about the platform normal the correction would need (deg), and the exact residual after
    applying the correction, relative to the uncompensated error (nonlinear model).  All
    rows are evaluated at once.

    Returns ``{"V": rows, "VI": rows, "VII": rows}``; the corrections are keyed
    ``dd_<actuator>_um`` (``dd_d1_um`` .. ``dd_d5_um``).
    """
    pose = typical_pose(model.machine)
    col = {n: k for k, n in enumerate(model.names)}
    errs = {e.name: e for e in model.errors}
    w = model.twist_weights
    cases, deltas = [], []
    for name, info in modified.extra["transformable"].items():
        e = errs[name]
        members = [name] + ([info["partner"]] if info["via"] == "partner" else [])
        table = "V" if e.module == "serial" else ("VII" if info["via"] == "partner" else "VI")
        for level in levels:
            delta = np.zeros(len(model.names))
            for n in members:
                delta[col[n]] = math.radians(level) if errs[n].is_rotation else level * 1e-3
            cases.append((table, members, e, level))
            deltas.append(delta)
    tables: dict[str, list] = {"V": [], "VI": [], "VII": []}
    if not cases:
        return tables
    deltas_arr = np.array(deltas)
    c = corrections(model, pose, deltas_arr)
    base, _ = terminal_error(model, pose, deltas_arr)
    comp = deltas_arr.copy()
    comp[:, model.actuator_columns] += c["corrected_pose"]
    after, _ = terminal_error(model, pose, comp)
    rel = np.linalg.norm(after * w, axis=-1) / np.maximum(np.linalg.norm(base * w, axis=-1), 1e-300)
    for k, (table, members, e, level) in enumerate(cases):
        tables[table].append({
            "error": "~".join(members), "via": modified.extra["transformable"][members[0]]["via"],
            "level": f"{level:g} {'deg' if e.is_rotation else 'mm'}",
            **{f"dd_{a}_um": float(v * 1e6) for a, v in zip(model.machine.actuator_names, c["corrected_pose"][k],
                                                              strict=True)},
            "first_order_um": [float(v * 1e6) for v in c["first_order"][k]],
            "phi_needed_deg": math.degrees(c["phi_residual"][k]),
            "residual_after_correction": float(rel[k]),
        })
    return tables
