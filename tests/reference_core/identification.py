# ruff: noqa
# Frozen copy of src/hkmu/identification.py at commit 55d592e (before issue 14): the baseline of the
# benchmarks and of the tests that check the fast paths give the same results. Do not edit.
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

``machine`` (ours, docs/architecture.md, section 4)
    At each pose the five actuators and the free rotation about the spindle axis span all
    six directions of the terminal twist: ``min |t + A dd + rho s_w|``.  Per error: the
    share of its effect that cancels, the stroke use, whether it strains the overconstrained
    head (with the spread between the ``paper`` and ``lstsq`` closures), and whether it can
    be identified at all from terminal measurements.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from hkmu import paper
from .accuracy import study_grid
from .errors import ErrorModel, chain_frames, error_directions, error_twists
from .kinematics import inverse_kinematics, limb_joint_axes, limb_wrenches, serial_joint_axes, serial_wrenches
from .screws import angles_xyz, so3_exp

THRESHOLD = 1e-9
"""Relative size below which a projection or residual counts as zero (see module docstring)."""

TOLERANCE_LEVELS = (0.01, 0.02, 0.05, 0.1)
"""Tolerance levels of Tables V-VII: mm for translations, degrees for rotations."""

METHODS = ("projection", "modified", "machine")


def typical_pose() -> np.ndarray:
    """The paper's typical pose of Tables V-VII: (psi, theta, x0, y0, z0) in rad and m."""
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


def own_module_projections(model: ErrorModel, poses) -> dict[str, dict[str, np.ndarray]]:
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
    n_limbs = len(m.limbs)
    out = {}
    chains = limb_joint_axes(m, ik.state)
    wrenches = limb_wrenches(m, ik.state, chains)
    for k, (limb, chain, W) in enumerate(zip(m.limbs, chains, wrenches)):
        R, O = chain_frames(chain)
        G = error_twists(R, O, model.components[k])  # (P, n_k, 6)
        act = np.einsum("pi,pei->pe", W["actuation"], G)[..., None]
        cons_rows = [W["constraint_forces"][:, 0]] + [W["constraint_couples"][:, c] * L
                                                      for c in range(W["constraint_couples"].shape[1])]
        cons = np.stack([np.einsum("pi,pei->pe", w, G) for w in cons_rows], axis=-1)
        labels = ["force along the R axis through B"] + ["couple normal to the U axes"] * (len(cons_rows) - 1)
        names = [f"d{c}_{limb.name}_{j}" for j, cs in enumerate(model.components[k], start=1) for c in cs]
        for e, name in enumerate(names):
            out[name] = {"actuation": act[:, e], "constraint": cons[:, e], "labels": labels}
    d_serial = ik.d[..., n_limbs:]
    schain = serial_joint_axes(m, d_serial)
    R, O = chain_frames(schain)
    G = error_twists(R, O, model.components[n_limbs])
    W = serial_wrenches(m, d_serial)
    act = np.einsum("pai,pei->pea", W["actuation"], G)
    cons_rows = np.concatenate([W["constraint_forces"], W["constraint_couples"] * L], axis=1)
    cons = np.einsum("pci,pei->pec", cons_rows, G)
    labels = ["vertical force"] + [f"couple about {a}" for a in "xyz"]
    serial_name = m.chain_names[-1]
    names = [f"d{c}_{serial_name}_{j}" for j, cs in enumerate(model.components[n_limbs], start=1) for c in cs]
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
    comp, non, evidence = [], [], {}
    for e in model.errors:
        if e.kind != "source":
            continue
        p = proj[e.name]
        s = _scale(model, e.name)
        cons = np.abs(p["constraint"]) / s  # (P, c)
        act = np.abs(p["actuation"]) / s
        k_pose, k_row = np.unravel_index(int(np.argmax(cons)), cons.shape)
        worst = float(cons[k_pose, k_row])
        is_comp = worst < THRESHOLD
        (comp if is_comp else non).append(e.name)
        evidence[e.name] = {
            "module": e.module,
            "max_constraint_projection": worst,
            "constraint": p["labels"][k_row],
            "pose": _pose_dict(poses[k_pose]),
            "max_actuation_projection": float(act.max()),
            "no_effect_on_module": bool(worst < THRESHOLD and act.max() < THRESHOLD),
        }
    return Identification("projection", comp, non, evidence, {"n_poses": int(len(poses)), "threshold": THRESHOLD})


# ---------------------------------------------------------------------------------------
# Spans of the actuators' terminal twists
# ---------------------------------------------------------------------------------------


def _weights(model: ErrorModel) -> np.ndarray:
    return model.twist_weights


def span_residual(A, t, w) -> tuple[np.ndarray, np.ndarray]:
    """Weighted least squares ``min |w (t + A x)|``: relative residual and x.

    Parameters
    ----------
    A : (P, 6, a)   directions (terminal twists per unit).
    t : (P, 6, k)   twists to cancel.
    w : (6,)        row weights (rotations times L).

    Returns
    -------
    rel : (P, k)   |w r| / |w t| (0 where t = 0).
    x : (P, a, k)  the minimiser.
    """
    Aw = A * w[:, None]
    tw = t * w[:, None]
    x = -np.linalg.lstsq(Aw, tw, rcond=None)[0] if Aw.ndim == 2 else -_batched_lstsq(Aw, tw)
    r = tw + Aw @ x
    nt = np.linalg.norm(tw, axis=-2)
    rel = np.linalg.norm(r, axis=-2) / np.where(nt > 0, nt, 1.0)
    return np.where(nt > 0, rel, 0.0), x


def _batched_lstsq(A, b):
    """x minimising |A x - b| for stacks A (P, m, n), b (P, m, k), via pseudo-inverse (SVD)."""
    return np.linalg.pinv(A) @ b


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
    delta : (n,)  error vector, SI.

    Returns
    -------
    dict with ``first_order`` (5,), ``corrected_pose`` (5,), ``phi_residual`` (rad),
    ``first_order_residual`` (relative), all in m.
    """
    from hkmu.model.exact import terminal_error

    pose = np.asarray(pose, float)
    mp = _maps(model, pose)
    t = mp.J[0] @ delta
    rel, x = span_residual(mp.Jw, t[None, :, None], _weights(model))
    exact, _ = terminal_error(model, pose, delta[None])
    omega, dp = exact[0, :3], exact[0, 3:]
    ik = inverse_kinematics(model.machine, pose)
    R = ik.state.R
    R_new = so3_exp(-omega) @ R
    psi, theta, phi = angles_xyz(R_new)
    tool = model.tool_point(ik.state.R, ik.state.p)
    new_tool = tool - dp
    # position of O' for the new orientation, then in worktable coordinates
    offset = model.tool_offset * (R_new @ model.machine.spindle_axis)
    o_prime = new_tool - offset
    table = ik.state.p - pose[2:5]  # worktable origin in the fixed frame (axes parallel)
    new_pose = np.array([psi, theta, *(o_prime - table)])
    d_new = inverse_kinematics(model.machine, new_pose, check=False).d
    return {"first_order": x[0, :, 0], "corrected_pose": d_new - mp.d[0], "phi_residual": float(phi),
            "first_order_residual": float(rel[0, 0]), "corrected": new_pose}


def _stroke_ok(machine, d, dd) -> np.ndarray:
    """Whether d + dd stays within every stroke; d (P, 5), dd (P, 5) -> (P,)."""
    s = machine.strokes
    new = d + dd
    return np.all((new >= s[:, 0] - 1e-12) & (new <= s[:, 1] + 1e-12), axis=-1)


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
    limbs and serial module").
    """
    if parallel_rule not in PARALLEL_RULES:
        raise ValueError(f"parallel_rule must be one of {', '.join(PARALLEL_RULES)}, got {parallel_rule!r}")
    m = model.machine
    poses = sample_poses(m) if poses is None else np.asarray(poses, float)
    proj = projection if projection is not None else projection_method(model, poses)
    mp = _maps(model, poses)
    mt = _maps(model, typical_pose())
    w = _weights(model)
    col = {n: k for k, n in enumerate(model.names)}
    tol = {e.name: e.tolerance for e in model.errors}
    serial_act = list(range(len(m.limbs), len(m.actuator_names)))  # the gantries, in actuator order
    evidence = {}
    transformable = {}
    non = list(proj.noncompensable)

    def stroke_check(vec_all, vec_typ):
        """Correct the error vector (per unit) at its tolerance within the strokes?"""
        _, x_all = span_residual(mp.Jw, np.einsum("pij,j->pi", mp.J, vec_all)[..., None], w)
        _, x_typ = span_residual(mt.Jw, np.einsum("pij,j->pi", mt.J, vec_typ)[..., None], w)
        ok_all = _stroke_ok(m, mp.d, x_all[..., 0])
        ok_typ = bool(_stroke_ok(m, mt.d, x_typ[..., 0])[0])
        return ok_typ, float(ok_all.mean()), x_typ[0, :, 0]

    def unit(name, scale=1.0):
        v = np.zeros(len(model.names))
        v[col[name]] = scale
        return v

    # step 2 (Sec 4.1): gantry errors through the parallel module
    for name in non:
        e = model.errors[col[name]]
        if e.module != "serial":
            continue
        t = mp.J[..., col[name]][..., None]
        rel, _ = span_residual(mp.Jw, t, w)
        rel_t, _ = span_residual(mt.Jw, mt.J[..., col[name]][..., None], w)
        worst = float(max(rel.max(), rel_t.max()))
        ok = worst < THRESHOLD
        rec = {"residual_outside_actuators": worst}
        if ok:
            ok_typ, frac, dd = stroke_check(unit(name, tol[name]), unit(name, tol[name]))
            rec.update({"within_strokes_at_typical_pose": ok_typ, "within_strokes_fraction": frac,
                        "dd_at_tolerance_m": dd.tolist()})
            if ok_typ:
                transformable[name] = {"via": "parallel", "check": "terminal twist in the span of the five "
                                       "actuators (platform z, psi, theta and the gantries); corrections within the "
                                       "strokes at the typical pose", **rec}
        evidence[name] = rec

    # step 3 (Sec 4.2): limb errors through the gantries, or with a partner
    partners = _partners(model)
    Jser = mp.Jw[..., serial_act]
    Jser_t = mt.Jw[..., serial_act]
    pending = []
    for name in non:
        e = model.errors[col[name]]
        if e.module != "parallel":
            continue
        t = mp.J[..., col[name]][..., None]
        rel_s, _ = span_residual(Jser, t, w)
        rel_s_t, _ = span_residual(Jser_t, mt.J[..., col[name]][..., None], w)
        rel_a, _ = span_residual(mp.Jw, t, w)
        worst_s = float(max(rel_s.max(), rel_s_t.max()))
        rec = {"residual_outside_gantries": worst_s, "residual_outside_actuators": float(rel_a.max())}
        rel_a_t, _ = span_residual(mt.Jw, mt.J[..., col[name]][..., None], w)
        worst_a = float(max(rel_a.max(), rel_a_t.max()))
        via = "serial" if worst_s < THRESHOLD else ("parallel" if parallel_rule == "actuators"
                                                     and worst_a < THRESHOLD else None)
        if via is not None:
            ok_typ, frac, dd = stroke_check(unit(name, tol[name]), unit(name, tol[name]))
            rec.update({"within_strokes_at_typical_pose": ok_typ, "within_strokes_fraction": frac,
                        "dd_at_tolerance_m": dd.tolist()})
            if ok_typ:
                what = ("the gantries' driving directions" if via == "serial"
                        else "the driving directions of the five actuators")
                transformable[name] = {"via": via, "check": f"terminal twist along {what}; corrections within the "
                                       "strokes at the typical pose", **rec}
        else:
            pending.append(name)
        evidence[name] = rec
    combined = {}
    taken = set()
    for name in pending:
        if name in taken:
            continue
        for partner, sign in partners.get(name, []):
            if partner not in pending or partner in taken:
                continue
            e, f = model.errors[col[name]], model.errors[col[partner]]
            first, second = (name, partner) if e.limb < f.limb else (partner, name)
            common = unit(first) + sign * unit(second)
            rel, _ = span_residual(mp.Jw, np.einsum("pij,j->pi", mp.J, common)[..., None], w)
            rel_t, _ = span_residual(mt.Jw, np.einsum("pij,j->pi", mt.J, common)[..., None], w)
            worst = float(max(rel.max(), rel_t.max()))
            if worst >= THRESHOLD:
                evidence[name].setdefault("partner_checks", []).append(
                    {"partner": partner, "common_mode_residual_outside_actuators": worst})
                continue
            level = tol[first]
            ok_typ, frac, dd = stroke_check(common * level, common * level)
            if not ok_typ:
                continue
            label = f"{second}-{first}" if sign > 0 else f"{second}+{first}"
            transformable[first] = {"via": "partner", "partner": second, "combined_noncompensable": label,
                                    "check": "common mode of the pair in the span of the actuators; the differential "
                                             "mode stays noncompensable",
                                    "common_mode_residual_outside_actuators": worst,
                                    "within_strokes_at_typical_pose": ok_typ, "within_strokes_fraction": frac,
                                    "dd_at_tolerance_m": dd.tolist()}
            combined[second] = label
            taken.update((first, second))
            break
    comp = list(proj.compensable) + [n for n in non if n in transformable]
    noncomp = []
    for n in non:
        if n in transformable:
            continue
        noncomp.append(combined.get(n, n))
    extra = {"transformable": transformable, "combined": {v: k for k, v in combined.items()},
             "added_over_projection": len(comp) - len(proj.compensable), "parallel_rule": parallel_rule,
             "n_poses": int(len(poses)), "typical_pose": paper.TYPICAL_POSE}
    ev = {**{k: dict(v) for k, v in proj.evidence.items()}}
    for k, v in evidence.items():
        ev.setdefault(k, {}).update(v)
    return Identification("modified", comp, noncomp, ev, extra)


# ---------------------------------------------------------------------------------------
# Whole-machine compensability (ours)
# ---------------------------------------------------------------------------------------


def machine_method(model: ErrorModel, poses=None) -> Identification:
    """Whole-machine compensability: five actuators plus the free spindle roll (docs/architecture.md, section 4).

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
    w = _weights(model)
    ik = inverse_kinematics(m, poses, check=False)
    s_w = model.spindle_roll(ik.state.R)[..., None]  # rotation about the spindle through the tool
    A = np.concatenate([mp.Jw, s_w], axis=-1)  # (P, 6, 6)
    src = [k for k, e in enumerate(model.errors) if e.kind == "source"]
    T = mp.J[..., src]  # (P, 6, 89)
    rel, x = span_residual(A, T, w)
    # stroke use at tolerance
    tol = model.tolerances[src]
    dd = x[:, :5, :] * tol  # (P, 5, 89)
    s = m.strokes
    margin = np.minimum(mp.d - s[:, 0], s[:, 1] - mp.d)[..., None]  # (P, 5, 1)
    use = np.abs(dd) / np.maximum(margin, 1e-12)
    limited = np.any(use > 1.0, axis=1)  # (P, 89)
    # strain: incompatibility of the stacked wrench equations in the lstsq closure; spread of closures
    other = ErrorModel(m, "lstsq" if model.closure == "paper" else "paper", couple_length=model.couple_length,
                       tool_offset=model.tool_offset)
    omap = other.from_state(ik)
    lst = omap if other.closure == "lstsq" else model.from_state(ik)
    strain = np.linalg.norm(lst.incompatibility[..., src], axis=-2).max(axis=0)  # (89,)
    Jo = omap.J[..., src]
    wn = lambda a: np.linalg.norm(a * w[:, None], axis=-2)  # noqa: E731
    eff = wn(T)
    spread = wn(T - Jo) / np.where(eff > 0, eff, 1.0)
    # identifiability from terminal measurements: column in the span of the others over the poses
    B = (mp.J * w[:, None]).reshape(-1, mp.J.shape[-1])
    norm = np.linalg.norm(B, axis=0)
    effect = norm > THRESHOLD * norm.max()
    Bn = B[:, effect] / norm[effect]
    U, sv, Vt = np.linalg.svd(Bn, full_matrices=False)
    null = Vt[sv < 1e-8 * sv[0]]
    ident = np.zeros(B.shape[1], bool)
    ident[np.flatnonzero(effect)] = np.abs(null).max(axis=0) < 1e-6 if len(null) else True
    evidence, fraction, limited_frac, strain_list = {}, {}, {}, []
    comp, non = [], []
    names = [model.names[k] for k in src]
    for j, name in enumerate(names):
        scale = _scale(model, name)
        has_effect = bool(eff[:, j].max() > THRESHOLD * scale)
        frac = float(1.0 - np.mean(rel[:, j] ** 2)) if has_effect else 1.0
        strained = bool(strain[j] > THRESHOLD * scale)
        if strained:
            strain_list.append(name)
        fraction[name] = frac
        limited_frac[name] = float(limited[:, j].mean())
        (comp if frac > 1.0 - 1e-9 else non).append(name)
        k_pose = int(np.argmax(use[:, :, j].max(axis=1)))
        evidence[name] = {
            "has_effect": has_effect,
            "max_residual": float(rel[:, j].max()),
            "max_stroke_use_at_tolerance": float(use[:, :, j].max()),
            "stroke_use_worst_pose": _pose_dict(poses[k_pose]),
            "strain_m_per_unit": float(strain[j]),
            "closure_spread": float(spread[:, j].max()) if has_effect else 0.0,
            "identifiable": bool(ident[src[j]]),
            "spindle_roll_used": float(np.abs(x[:, 5, j]).max()),
        }
    cond = np.linalg.cond(A * w[:, None])
    robust = [n for n in comp if n not in strain_list and evidence[n]["has_effect"]]
    extra = {"compensable_fraction": fraction, "strain_inducing": strain_list, "stroke_limited": limited_frac,
             "compensable_without_strain": robust,
             "not_identifiable": [n for n in names if not evidence[n]["identifiable"]],
             "no_effect": [n for n in names if not evidence[n]["has_effect"]],
             "max_condition": float(cond.max()), "n_poses": int(len(poses)),
             "closures": {"model": model.closure, "compared_with": other.closure}}
    return Identification("machine", comp, non, evidence, extra)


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
    from itertools import permutations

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
                out[e.name] = f"the paper's {e.name} is our {other} (axes of local frame {e.frame} labelled differently)"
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
    applying the correction, relative to the uncompensated error (nonlinear model).

    Returns ``{"V": rows, "VI": rows, "VII": rows}``; the corrections are keyed
    ``dd_<actuator>_um`` (``dd_d1_um`` .. ``dd_d5_um``).
    """
    from hkmu.model.exact import terminal_error

    pose = typical_pose()
    col = {n: k for k, n in enumerate(model.names)}
    errs = {e.name: e for e in model.errors}
    w = model.twist_weights
    tables = {"V": [], "VI": [], "VII": []}
    act_cols = model.actuator_columns
    for name, info in modified.extra["transformable"].items():
        e = errs[name]
        members = [name] + ([info["partner"]] if info["via"] == "partner" else [])
        table = "V" if e.module == "serial" else ("VII" if info["via"] == "partner" else "VI")
        for level in levels:
            delta = np.zeros(len(model.names))
            for n in members:
                delta[col[n]] = math.radians(level) if errs[n].is_rotation else level * 1e-3
            c = corrections(model, pose, delta)
            base, _ = terminal_error(model, pose, delta[None])
            comp = delta.copy()
            comp[act_cols] += c["corrected_pose"]
            after, _ = terminal_error(model, pose, comp[None])
            rel = float(np.linalg.norm(after[0] * w) / max(np.linalg.norm(base[0] * w), 1e-300))
            tables[table].append({
                "error": "~".join(members), "via": info["via"],
                "level": f"{level:g} {'deg' if e.is_rotation else 'mm'}",
                **{f"dd_{a}_um": float(v * 1e6) for a, v in zip(model.machine.actuator_names, c["corrected_pose"])},
                "first_order_um": [float(v * 1e6) for v in c["first_order"]],
                "phi_needed_deg": math.degrees(c["phi_residual"]),
                "residual_after_correction": rel,
            })
    return tables
