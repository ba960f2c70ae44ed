"""Motion of a built machine: nominal and exact forward kinematics, corrected commands.

* :func:`nominal_fk`: the pose of the nominal machine for actuator commands, by Newton's
  method on the independent coordinates ``(z, psi, theta)`` of the parallel module with an
  analytic Jacobian (the actuation wrenches normalised as in Eq 18, ``W . xi_actuated = 1``,
  are the rows of ``d(d_i) / d(platform twist)``), the parasitic motion implied (Eq A5).
* :func:`forward_kinematics`: the nominal pose, then the exact nonlinear model of the built
  machine at that pose with the actuators at their commanded values plus zero offsets
  (:func:`hkmu.model.exact.exact_pose`): the actual pose relative to the actual worktable.
* :func:`correct`: the commands that put the built machine's tool point and tool axis on
  targets (Newton on the five commands with the exact model).
* :mod:`hkmu.calibration.correction_study` (its own module): a drawn machine's error over the
  study grids before and after :func:`correct`, and the error left on a sample of machines
  corrected with their own errors.

Everything is batched over rows (leading axis N); the solvers loop over Newton iterations
only.  Lengths in m, angles in rad; poses ``(psi, theta, x0, y0, z0)`` of ``O'`` in the
worktable frame.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from functools import partial
from typing import Any

import numpy as np

from hkmu.core.linalg import inv3, matvec, solve_small, sym_eig3
from hkmu.core.screws import angles_xyz, cross, so3_log
from hkmu.geometry.kinematics import explain, inverse_kinematics, limb_state, platform_pose
from hkmu.geometry.machine import Machine, cached_per_geometry
from hkmu.geometry.poses import REASON_SERIAL_STROKE, REASON_TEXT, NominalFK, table_origin
from hkmu.head.chains import REASON_CLOSURE
from hkmu.head.joints import REASON_STROKE
from hkmu.model.exact import exact_pose
from hkmu.model.exact_commands import exact_commands, tangent_basis

FK_TOLERANCE_M = 1e-13
"""Nominal forward kinematics has converged when every actuator agrees with its command to this (m)."""
POLISH_M = 1e-15
"""... and it goes on while it improves, down to this (m)."""


# ---------------------------------------------------------------------------------------
# small batched linear algebra (3 x 3, closed forms: no per-matrix LAPACK calls)
# ---------------------------------------------------------------------------------------


# ---------------------------------------------------------------------------------------
# nominal forward kinematics
# ---------------------------------------------------------------------------------------


def _limb_geometry(machine: Machine) -> dict[str, np.ndarray]:
    limbs = machine.limbs
    pru = np.array([lb.joints == "PRU" for lb in limbs])
    return {
        "s": np.array([lb.slider_axis for lb in limbs]),
        "sR": np.array([lb.revolute_axis for lb in limbs]),
        "u": np.array([lb.platform_axis for lb in limbs])[pru],
        "sR_pru": np.array([lb.revolute_axis for lb in limbs])[pru],
        "scale_pru": np.array([np.linalg.norm(lb.platform_point) for lb in limbs])[pru],
    }


def _coordinate_twists(R: np.ndarray, p: np.ndarray, psi: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Platform twists (about the fixed origin) per unit change of ``(x, y, z, psi, theta, phi)``, (N, 6, 6).

    Columns: translations ``(0, e_k)``; rotations about ``e_x``, ``Rx(psi) e_y`` and
    ``Rx(psi) Ry(theta) e_z`` through ``O'`` (the rates of ``R = Rx Ry Rz``, Eq A3).
    """
    N = len(p)
    T = np.zeros((N, 6, 6))
    T[:, 3:, :3] = np.eye(3)
    c, s = np.cos(psi), np.sin(psi)
    ct, st = np.cos(theta), np.sin(theta)
    zero, one = np.zeros(N), np.ones(N)
    axes = np.stack([np.stack([one, zero, zero], -1), np.stack([zero, c, s], -1),
                     np.stack([st, -s * ct, c * ct], -1)], axis=1)  # (N, 3, 3): one axis per row
    T[:, :3, 3:] = np.swapaxes(axes, -1, -2)
    T[:, 3:, 3:] = np.swapaxes(cross(p[:, None, :], axes), -1, -2)
    return T


def _constraint_rows(geo: dict, R: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Derivatives of the limb constraints (``kinematics.constraint_residuals``) by the platform twist, (N, c, 6).

    Plane of each limb ``(B_i - A_i) . s_R``: ``(B_i x s_R, s_R)``; U axes of a PRU
    ``scale (R u) . s_R``: ``(scale (R u) x s_R, 0)``.
    """
    sR = np.broadcast_to(geo["sR"], B.shape)
    planes = np.concatenate([cross(B, sR), sR], axis=-1)
    u_w = np.einsum("nij,kj->nki", R, geo["u"])
    couples = cross(u_w, np.broadcast_to(geo["sR_pru"], u_w.shape)) * geo["scale_pru"][:, None]
    couples = np.concatenate([couples, np.zeros_like(couples)], axis=-1)
    return np.concatenate([planes, couples], axis=1)


def _actuation_rows(geo: dict, state) -> np.ndarray:
    """``d(d_i) / d(platform twist)``, (N, n_limbs, 6): the actuation force along the link through
    ``B_i``, normalised so that its product with the slider twist is 1 (Eq 18)."""
    link, B = state.link, state.B
    rows = np.concatenate([cross(B, link), link], axis=-1)
    return rows / np.einsum("nki,ki->nk", link, geo["s"])[..., None]


def _independent_jacobian(geo: dict, R, p, psi, theta, state) -> tuple[np.ndarray, np.ndarray]:
    """Platform twist per unit ``(z, psi, theta)`` with the parasitic motion implied (N, 6, 3), and
    ``d(d_1..d_3) / d(z, psi, theta)`` (N, 3, 3).

    The parasitic ``(x, y, phi)`` keep the constraints satisfied, so their rates are
    ``-(G T_dep)^+ G T_ind`` with ``G`` the constraint rows (exact for the closed form and the
    numerical loop closure alike).
    """
    T = _coordinate_twists(R, p, psi, theta)
    ind, dep = T[:, :, [2, 3, 4]], T[:, :, [0, 1, 5]]
    G = _constraint_rows(geo, R, state.B)
    Gd, Gi = G @ dep, G @ ind  # (N, c, 3)
    inv, _ = inv3(np.swapaxes(Gd, -1, -2) @ Gd)
    rates = -inv @ (np.swapaxes(Gd, -1, -2) @ Gi)  # (N, 3, 3): d(x, y, phi) / d(z, psi, theta)
    twists = ind + dep @ rates
    return twists, _actuation_rows(geo, state) @ twists


def _start_height(machine: Machine, d: np.ndarray) -> np.ndarray:
    """Height ``z`` of the level platform whose mean slider value is the mean of ``d`` (N,), by secants."""
    target = d.mean(axis=-1)
    eye = np.broadcast_to(np.eye(3), (len(d), 3, 3))
    drop = float(np.mean([lb.link_length for lb in machine.limbs]))  # a link hanging about straight down
    z = np.mean([lb.base_point[2] + target * lb.slider_axis[2] for lb in machine.limbs], axis=0) - drop

    def mean_d(zz):
        return limb_state(machine, eye, np.stack([0 * zz, 0 * zz, zz], -1)).d.mean(axis=-1)

    f = mean_d(z) - target
    for _ in range(8):
        h = 1e-6
        slope = (mean_d(z + h) - mean_d(z - h)) / (2 * h)
        z = z - np.where(np.isfinite(f) & (slope != 0), f / np.where(slope != 0, slope, 1.0), 0.0)
        f = mean_d(z) - target
        if np.all(np.abs(np.nan_to_num(f, nan=0.0)) < 1e-9):
            break
    return z


START_GRID_DEG = 4.0
"""Tilt step of the table of starting points of :func:`nominal_fk` (deg)."""


@cached_per_geometry(maxsize=16)
def _start_table(machine: Machine):
    """Starting points of :func:`nominal_fk`: ``(z, psi, theta)`` on a grid over the strokes and
    +-60 deg of tilt, with a k-d tree of their slider values (built once per machine geometry)."""

    strokes = machine.strokes[:len(machine.limbs)]
    ends = _start_height(machine, np.array([[strokes[:, 0].min()] * 3, [strokes[:, 1].max()] * 3]))
    lo, hi = np.sort(ends)
    span = hi - lo
    z = np.linspace(lo - 0.1 * span, hi + 0.1 * span, 21)
    tilt = np.radians(np.arange(-60.0, 60.0 + 1e-9, START_GRID_DEG))
    Z, PSI, TH = (a.ravel() for a in np.meshgrid(z, tilt, tilt, indexing="ij"))
    zero = np.zeros_like(Z)
    ik = inverse_kinematics(machine, np.stack([PSI, TH, zero, zero, Z + machine.base_height], axis=-1))
    # only poses within the joint limits: the commands of another assembly mode must not start there
    keep = ((ik.reasons & ~(REASON_STROKE | REASON_SERIAL_STROKE)) == 0) & np.isfinite(ik.d).all(axis=-1)
    from scipy.spatial import cKDTree  # here: scipy.spatial costs every command that imports this module 0.27 s
    # (an interruption while it loads leaves by exit 130 too: hkmu.cli.app.run)

    return cKDTree(ik.d[keep, :len(machine.limbs)]), np.stack([Z, PSI, TH], axis=-1)[keep]


def _start(machine: Machine, d: np.ndarray) -> np.ndarray:
    """``(z, psi, theta)`` (N, 3) of the tabulated pose nearest to each row of parallel commands ``d`` (N, 3)."""
    tree, coords = _start_table(machine)
    _, idx = tree.query(np.where(np.isfinite(d), d, 0.0))
    return coords[idx].copy()


def nominal_fk(machine: Machine, d, guess=None, *, tol: float = FK_TOLERANCE_M, max_iter: int = 40) -> NominalFK:
    """Pose of the nominal machine for commands ``d`` (N, 5), by Newton's method.

    Unknowns ``(z, psi, theta)`` of the parallel module (the parasitic ``x, y, phi`` follow
    from :func:`hkmu.geometry.kinematics.platform_pose`); the step solves the linearised
    ``d_i(z, psi, theta) = d_i`` with the analytic Jacobian of :func:`_independent_jacobian`
    and is halved where it would not reduce the mismatch (or would open a link).  Rows stop
    one by one when they match.  The gantries then place the worktable (ISO 841,
    :func:`hkmu.geometry.poses.table_origin`).

    Parameters
    ----------
    d : array_like (N, 5) or (5,)
        Commands d1..d5, m.
    guess : array_like (N, 5), optional
        Starting poses ``(psi, theta, x0, y0, z0)`` (e.g. the previous solution when the
        commands changed a little); default the nearest pose of a table (:func:`_start_table`).

    Returns
    -------
    NominalFK
    """
    if not machine.classic:
        from hkmu.head.forward import nominal_fk as chain_fk

        return chain_fk(machine, d, guess, tol=tol, polish=POLISH_M, max_iter=max_iter)
    d = np.atleast_2d(np.asarray(d, float))
    n = len(machine.limbs)
    geo = _limb_geometry(machine)
    dp = d[:, :n]
    if guess is None:
        c = _start(machine, dp)
    else:
        g = np.atleast_2d(np.asarray(guess, float))
        c = np.stack([g[:, 4] - machine.base_height, g[:, 0], g[:, 1]], axis=-1)
    c = np.where(np.isfinite(c), c, 0.0)

    def evaluate(cc, rows):
        R, p, phi, ok = platform_pose(machine, cc[:, 0], cc[:, 1], cc[:, 2])
        st = limb_state(machine, R, p)
        err = np.abs(dp[rows] - st.d).max(axis=-1)
        return st, phi, np.where(ok, err, np.nan)

    st, phi, err = evaluate(c, slice(None))
    R, p = st.R.copy(), st.p.copy()
    done = err < POLISH_M
    iterations = 0
    for _ in range(max_iter):
        rows = np.flatnonzero(~done)
        if rows.size == 0:
            break
        iterations += 1
        sub = st.rows(rows)
        _, Jd = _independent_jacobian(geo, sub.R, sub.p, c[rows, 1], c[rows, 2], sub)
        inv, _ = inv3(Jd)
        step = matvec(inv, dp[rows] - sub.d)
        step = np.where(np.isfinite(step), step, 0.0)
        halvings = np.where(err[rows] < tol, 0, 12)  # a converged row only tries the full (polishing) step
        new_c, new_st, new_phi, new_err = _damped(partial(evaluate, rows=rows), c[rows], step, err[rows], halvings)
        done[rows] = ~(new_err < err[rows]) | (new_err < POLISH_M)  # finished, or no more progress
        c[rows], err[rows], phi[rows] = new_c, new_err, new_phi
        R[rows], p[rows] = new_st.R, new_st.p
        _set_rows(st, rows, new_st)
    converged = err < tol
    pose = np.concatenate([c[:, 1:3], p - table_origin(machine, d[:, n:])], axis=-1)
    pose[~converged] = np.nan
    return NominalFK(d=d, pose=pose, phi=phi, R=R, p=p, mismatch=err, converged=converged, iterations=iterations)


def _set_rows(state, rows, new) -> None:
    """Write the poses of ``new`` into the rows ``rows`` of the flat :class:`~hkmu.geometry.kinematics.LimbState`
    ``state``, in place (its arrays are the caller's own)."""
    for f in fields(state):
        getattr(state, f.name)[rows] = getattr(new, f.name)


def _damped(evaluate, c, step, err, halvings):
    """One damped Newton update of some rows: the full step where it reduces the mismatch, else halved
    (up to ``halvings`` (n,) times); a row without any improvement stays.  Returns the new
    coordinates and ``evaluate`` at them (limb state, phi, mismatch)."""
    alpha = np.ones(len(c))
    pending = np.ones(len(c), bool)
    accepted = c.copy()
    bound = np.where(np.isfinite(err), err, np.inf)
    for k in range(int(np.max(halvings, initial=0)) + 1):
        pending &= halvings >= k
        trial = np.where(pending[:, None], c + alpha[:, None] * step, accepted)
        out = evaluate(trial)
        good = pending & (out[2] < bound)
        accepted[good] = trial[good]
        pending &= ~good
        if not pending.any():
            return accepted, *out
        alpha = alpha / 2
    return accepted, *evaluate(accepted)


# ---------------------------------------------------------------------------------------
# reachability of commands
# ---------------------------------------------------------------------------------------

REASON_NO_POSE = 128
REASON_SINGULAR = 256
REASON_OPEN_LOOP = 512
REASON_NOT_CONVERGED = 1024
REASON_TARGET = 2048
MOTION_REASON_TEXT = {
    REASON_NO_POSE: "no nominal pose found for these commands (the links cannot close there)",
    REASON_SINGULAR: "near a singularity",
    REASON_OPEN_LOOP: "the exact model's loops did not close",
    REASON_NOT_CONVERGED: "the correction did not converge",
    REASON_TARGET: "the target itself is outside the workspace",
}
SINGULAR_CONDITION = 1e3
"""Condition number of ``d(d1..d3) / d(z, L psi, L theta)`` (``L`` the couple length) above which a
pose is reported as near a singularity."""
CLOSURE_TOLERANCE = 1e-12
"""Largest loop residual (m or rad) of the exact model for a converged row."""
EXACT_TOLERANCE = 1e-13
"""Newton's method on the exact model's loops stops on a row below this residual (m or rad)."""


def condition_number(machine: Machine, R, p, psi, theta, closure=None) -> np.ndarray:
    """Condition number of ``d(d1..d3) / d(z, L psi, L theta)`` at nominal poses (N,); inf where singular.

    ``L`` is the mean platform radius, so that both kinds of column are lengths.  ``closure``: a head
    of joint chains' closure at the poses, when a forward kinematics found it.
    """
    if not machine.classic:
        from hkmu.head.forward import condition_number as chain_condition

        z = np.asarray(p)[:, 2] + machine.base_height
        return chain_condition(machine, np.stack([psi, theta, 0 * z, 0 * z, z], axis=-1), closure)
    geo = _limb_geometry(machine)
    state = limb_state(machine, R, p)
    _, Jd = _independent_jacobian(geo, R, p, psi, theta, state)
    L = float(np.mean([np.linalg.norm(lb.platform_point) for lb in machine.limbs]))
    Jd = Jd / np.array([1.0, L, L])
    ev = sym_eig3(np.swapaxes(Jd, -1, -2) @ Jd)
    with np.errstate(divide="ignore", invalid="ignore"):
        cond = np.sqrt(ev[:, 2] / ev[:, 0])
    return np.where(np.isfinite(cond) & (ev[:, 0] > 0), cond, np.inf)


def stroke_reasons(machine: Machine, d: np.ndarray) -> np.ndarray:
    """Flags ``REASON_STROKE`` / ``REASON_SERIAL_STROKE`` of commands outside their strokes (N,)."""
    lo, hi = machine.strokes.T
    out = (d < lo - 1e-12) | (d > hi + 1e-12)
    n = machine.n_head_actuators
    return np.where(out[:, :n].any(-1), REASON_STROKE, 0) | np.where(out[:, n:].any(-1), REASON_SERIAL_STROKE, 0)


def explain_reasons(machine: Machine, reasons: np.ndarray, d: np.ndarray, pose: np.ndarray,
                    condition: np.ndarray | None = None) -> list[str]:
    """One line per row saying why it is not reachable (``""`` when it is)."""
    out = [""] * len(reasons)
    bad = np.flatnonzero(reasons)
    if bad.size == 0:
        return out
    finite = np.isfinite(pose[bad]).all(-1)
    ik = inverse_kinematics(machine, np.where(finite[:, None], pose[bad], 0.0))
    names, (lo, hi) = machine.actuator_names, machine.strokes.T
    for j, k in enumerate(bad):
        parts = []
        for a in range(len(names)):
            if np.isfinite(d[k, a]) and not (lo[a] - 1e-12 <= d[k, a] <= hi[a] + 1e-12):
                parts.append(f"{names[a]} = {d[k, a]:.6f} m outside its stroke [{lo[a]:g}, {hi[a]:g}] m")
        if finite[j]:
            parts += [t for t in explain(machine, ik, j).split("; ") if t and "outside its stroke" not in t]
        for flag, text in MOTION_REASON_TEXT.items():
            if reasons[k] & flag:
                extra = f" (condition number {condition[k]:.3g})" if flag == REASON_SINGULAR and condition is not None \
                    else ""
                parts.append(text + extra)
        if not parts:
            parts = [t for f, t in REASON_TEXT.items() if reasons[k] & f]
        out[k] = "; ".join(dict.fromkeys(parts))
    return out


# ---------------------------------------------------------------------------------------
# exact forward kinematics of a built machine
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Motion:
    """Nominal and actual poses of a built machine for a batch of commands.

    All in the worktable frame (worktable axes; for the actual pose, the actual worktable).

    Attributes
    ----------
    d : (N, 5)  commands, m.
    nominal_R, nominal_p : (N, 3, 3), (N, 3)  nominal platform orientation and ``O'``.
    R, p : (N, 3, 3), (N, 3)  actual ones (exact model; NaN where there is no pose).
    spindle_axis : (3,)  platform frame.
    offset : float  tool offset ``L`` used for the tool point, m.
    reasons : (N,) int  flags (0: reachable), see :func:`explain_reasons`.
    reason : list of str  one line per row.
    residual : (N,)  loop residual of the exact model.
    condition : (N,)  condition number at the nominal pose (:func:`condition_number`).
    """

    d: np.ndarray
    nominal_R: np.ndarray
    nominal_p: np.ndarray
    R: np.ndarray
    p: np.ndarray
    spindle_axis: np.ndarray
    offset: float
    reasons: np.ndarray
    reason: list
    residual: np.ndarray
    condition: np.ndarray

    @property
    def reachable(self) -> np.ndarray:
        return self.reasons == 0

    @property
    def converged(self) -> np.ndarray:
        """A nominal pose exists and the exact model's loops closed."""
        return self.residual <= CLOSURE_TOLERANCE

    def tool_axis(self, actual: bool = True) -> np.ndarray:
        """Unit spindle axis towards the workpiece, (N, 3)."""
        return (self.R if actual else self.nominal_R) @ self.spindle_axis

    def tool_point(self, actual: bool = True, offset: float | None = None) -> np.ndarray:
        """The point at ``offset`` (default :attr:`offset`) from ``O'`` along the spindle axis, (N, 3), m."""
        L = self.offset if offset is None else offset
        return (self.p if actual else self.nominal_p) + L * self.tool_axis(actual)

    def angles(self, actual: bool = True) -> np.ndarray:
        """``(psi, theta, phi)`` of the platform orientation (Eq A3), (N, 3), rad."""
        return angles_xyz(self.R if actual else self.nominal_R)

    def error(self, offset: float | None = None) -> np.ndarray:
        """Actual minus nominal: tool point ``(dx, dy, dz)`` (m) and the rotation vector (rad), (N, 6)."""
        rot = so3_log(self.R @ np.swapaxes(self.nominal_R, -1, -2))
        return np.concatenate([self.tool_point(True, offset) - self.tool_point(False, offset), rot], axis=-1)


def forward_kinematics(built, d, offset: float | None = None, *, nominal: NominalFK | None = None) -> Motion:
    """Exact forward kinematics of a built machine for commands ``d`` (N, 5), m.

    The nominal pose (:func:`nominal_fk`), then the exact model at it with the actuators at
    their commands plus zero offsets (:func:`hkmu.model.exact.exact_pose`).  Rows without a
    nominal pose, outside the strokes or the joint limits, or near a singularity are flagged.

    Parameters
    ----------
    built : BuiltMachine
    offset : float, optional
        Tool offset ``L`` (m) of the tool point; default the machine's.
    nominal : NominalFK, optional
        The nominal forward kinematics of ``d`` when already computed.
    """
    m = built.machine
    d = np.atleast_2d(np.asarray(d, float))
    N = len(d)
    fk = nominal_fk(m, d) if nominal is None else nominal
    ok = fk.converged
    R = np.full((N, 3, 3), np.nan)
    p = np.full((N, 3), np.nan)
    residual = np.full(N, np.inf)
    cond = np.full(N, np.inf)
    closure = _closure_rows(fk, ok) if ok.any() else None
    if ok.any():
        ex = exact_pose(built.model, fk.pose[ok], built.errors[None, :], tol=EXACT_TOLERANCE)
        R[ok], p[ok], residual[ok] = ex.R, ex.p, ex.residual
        cond[ok] = condition_number(m, fk.R[ok], fk.p[ok], fk.pose[ok, 0], fk.pose[ok, 1], closure)
    reasons = stroke_reasons(m, d)
    reasons |= np.where(ok, 0, REASON_NO_POSE | REASON_CLOSURE)
    reasons |= np.where(ok & (cond > SINGULAR_CONDITION), REASON_SINGULAR, 0)
    reasons |= np.where(ok & ~(residual <= CLOSURE_TOLERANCE), REASON_OPEN_LOOP, 0)
    reasons |= _limit_reasons(m, fk.pose, ok, closure)
    return Motion(d=d, nominal_R=fk.R, nominal_p=fk.pose[:, 2:5], R=R, p=p, spindle_axis=m.spindle_axis,
                  offset=m.tool_offset if offset is None else float(offset), reasons=reasons,
                  reason=explain_reasons(m, reasons, d, fk.pose, cond), residual=residual, condition=cond)


def _limit_reasons(machine: Machine, pose: np.ndarray, ok: np.ndarray, closure=None) -> np.ndarray:
    """Joint-limit and link-closure flags of the nominal poses (0 where there is no pose); ``closure``:
    a head of joint chains' closure at ``pose[ok]``, when a forward kinematics found it."""
    out = np.zeros(len(pose), int)
    if ok.any():
        if closure is None:
            out[ok] = inverse_kinematics(machine, pose[ok]).reasons
        else:
            from hkmu.head.inverse import ik_of_closure

            out[ok] = ik_of_closure(machine, pose[ok], closure).reasons
    return out


def _closure_rows(fk: NominalFK, rows: np.ndarray):
    """The forward kinematics' closure at ``rows`` (a mask of its commands), None for the closed-form class."""
    if fk.closure is None:
        return None
    from hkmu.head.chains import take_closure

    return take_closure(fk.closure, rows)


# ---------------------------------------------------------------------------------------
# targets and corrected commands
# ---------------------------------------------------------------------------------------


def actuator_jacobian(machine: Machine, pose, offset: float | None = None) -> np.ndarray:
    """Terminal twists per unit actuator motion at nominal poses, (N, 6, 5).

    Rows ``(omega, v)`` of the tool point (at ``offset`` along the spindle, default the
    machine's) relative to the worktable, worktable axes; columns d1..d5.  The same as the
    zero-offset columns of the linear error map (``ErrorModel(...).J[..., actuator_columns]``).
    """
    pose = np.atleast_2d(np.asarray(pose, float))
    L = machine.tool_offset if offset is None else float(offset)
    if machine.classic:
        R, p, _, _ = platform_pose(machine, pose[:, 4] - machine.base_height, pose[:, 0], pose[:, 1])
        state = limb_state(machine, R, p)
        tw, Jd = _independent_jacobian(_limb_geometry(machine), R, p, pose[:, 0], pose[:, 1], state)
        T = tw @ inv3(Jd)[0]  # (N, 6, 3) platform twists about the fixed origin
    else:
        from hkmu.head.forward import actuator_twists

        T, R, p = actuator_twists(machine, pose)
    P = p + L * (R @ machine.spindle_axis)
    w = T[:, :3]
    par = np.concatenate([w, T[:, 3:] + np.swapaxes(cross(np.swapaxes(w, 1, 2), P[:, None, :]), 1, 2)], axis=1)
    ser = np.array([np.concatenate([np.zeros(3), a.direction]) for a in machine.serial_axes]).T  # ISO 841
    return np.concatenate([par, np.broadcast_to(ser, (len(pose), 6, len(machine.serial_axes)))], axis=-1)


@dataclass(frozen=True, eq=False)
class Targets:
    """Where the tool should be: tool point and spindle axis in the worktable frame.

    Attributes
    ----------
    point : (N, 3)  tool point (at ``offset`` from ``O'`` along the spindle), m.
    axis : (N, 3)  unit spindle axis towards the workpiece.
    pose : (N, 5)  the nominal pose with that tool point and axis (NaN where there is none).
    offset : float  m.
    kind : str  ``"pose"`` or ``"cl"``.
    """

    point: np.ndarray
    axis: np.ndarray
    pose: np.ndarray
    offset: float
    kind: str

    def __len__(self) -> int:
        return len(self.point)

    def rows(self, rows) -> Targets:
        """The targets of some rows (a slice or indices)."""
        return replace(self, point=self.point[rows], axis=self.axis[rows], pose=self.pose[rows])


def targets_from_poses(machine: Machine, poses, offset: float | None = None) -> Targets:
    """Targets of nominal poses ``(psi, theta, x0, y0, z0)`` (N, 5): their nominal tool point and axis."""
    poses = np.atleast_2d(np.asarray(poses, float))
    L = machine.tool_offset if offset is None else float(offset)
    R, _, _, _ = platform_pose(machine, poses[:, 4] - machine.base_height, poses[:, 0], poses[:, 1])
    axis = R @ machine.spindle_axis
    return Targets(point=poses[:, 2:5] + L * axis, axis=axis, pose=poses.copy(), offset=L, kind="pose")


def targets_from_cl(machine: Machine, point, cam_axis, offset: float | None = None, *, max_iter: int = 30) -> Targets:
    """Targets of cutter-location data: tool points and CAM tool-axis vectors ``(i, j, k)``, (N, 3) each.

    CAM (APT CLDATA) writes the tool axis from the tool tip towards the spindle, so the spindle
    axis towards the workpiece is ``-(i, j, k)``.  The nominal pose follows from the axis
    (``R(psi, theta, phi) s = axis`` with the parasitic ``phi``, by Newton's method on
    ``(psi, theta)``) and ``O' = point - offset * axis``.
    """
    point = np.atleast_2d(np.asarray(point, float))
    axis = -np.atleast_2d(np.asarray(cam_axis, float))
    axis = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    L = machine.tool_offset if offset is None else float(offset)
    origin = point - L * axis
    z = origin[:, 2] - machine.base_height
    s = machine.spindle_axis
    # start: exact for s = -z and phi = 0 (the paper's layout): R s = (-s_theta, s_psi c_theta, -c_psi c_theta)
    ang = np.stack([np.arctan2(axis[:, 1], -axis[:, 2]), np.arcsin(np.clip(-axis[:, 0], -1, 1))], axis=-1)
    if not np.allclose(s, [0.0, 0.0, -1.0]):
        ang[:] = 0.0
    basis = tangent_basis(axis)

    def residual(a, rows):
        R, _, _, ok = platform_pose(machine, z[rows], a[:, 0], a[:, 1])
        a_w = R @ s
        f = np.einsum("nki,ni->nk", basis[rows], a_w)
        return np.where((ok & (np.einsum("ni,ni->n", a_w, axis[rows]) > 0))[:, None], f, np.nan)

    f = residual(ang, slice(None))
    h = 1e-7
    for _ in range(max_iter):
        rows = np.flatnonzero(~(np.abs(f).max(axis=-1) < 1e-15) & np.isfinite(f).all(axis=-1))
        if rows.size == 0:
            break
        a = ang[rows]
        J = np.stack([residual(a + e, rows) - residual(a - e, rows) for e in np.eye(2) * h], axis=-1) / (2 * h)
        det = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]
        fr = f[rows]
        step = np.stack([J[:, 1, 1] * fr[:, 0] - J[:, 0, 1] * fr[:, 1],
                         J[:, 0, 0] * fr[:, 1] - J[:, 1, 0] * fr[:, 0]], axis=-1) / det[:, None]
        new = a - np.clip(np.nan_to_num(step, nan=0.0), -0.3, 0.3)
        f_new = residual(new, rows)
        better = ~(np.abs(f_new).max(axis=-1) >= np.abs(fr).max(axis=-1))  # stop rows that stall
        ang[rows[better]], f[rows[better]] = new[better], f_new[better]
        f[rows[~better]] = np.where(np.abs(fr[~better]) < 1e-12, 0.0, np.nan)
    ok = np.abs(f).max(axis=-1) < 1e-12
    pose = np.concatenate([ang, origin], axis=-1)
    pose[~ok] = np.nan
    return Targets(point=point, axis=axis, pose=pose, offset=L, kind="cl")


CORRECTION_TOLERANCE = 1e-9
"""A corrected row has converged when its tool point is within this (m) and its axis within this (rad)."""


@dataclass(frozen=True, eq=False)
class Correction:
    """Corrected commands of a built machine for a batch of targets.

    Attributes
    ----------
    d : (N, 5)  corrected commands, m (NaN where the target has no nominal pose).
    nominal_d : (N, 5)  the nominal inverse kinematics of the targets' nominal poses, m.
    residual_m : (N,)  distance of the actual tool point from the target, m.
    axis_residual_rad : (N,)  angle of the actual spindle axis from the target, rad.
    pose : (N, 5)  the nominal pose of the corrected commands.
    reasons : (N,) int, reason : list of str  why a row is not reachable (0 / ``""`` when it is).
    condition : (N,)  condition number at the corrected commands' nominal pose.
    iterations : int
    """

    d: np.ndarray
    nominal_d: np.ndarray
    residual_m: np.ndarray
    axis_residual_rad: np.ndarray
    pose: np.ndarray
    reasons: np.ndarray
    reason: list
    condition: np.ndarray
    iterations: int

    @property
    def reachable(self) -> np.ndarray:
        return self.reasons == 0


def correct(built, targets: Targets, *, method: str = "auto") -> Correction:
    """The commands that put a built machine's tool point and spindle axis on the targets (exact model).

    Five unknowns (the commands), five conditions (tool point, two tangent components of the
    axis; the roll about the spindle is free).  ``method``: ``"joint"`` (paper closure) solves
    the exact model's loops and the targets in one Newton loop
    (:func:`hkmu.model.exact_commands.exact_commands`); ``"iterate"`` (any closure; the lstsq closure's
    exact model depends on the nominal pose it is taken at) repeats exact forward kinematics
    at the nominal pose of the current commands and Newton steps on the commands with the
    actuator columns of the linear error map as the Jacobian.  ``"auto"``: ``joint`` for the
    paper closure, else ``iterate``.  Rows are flagged when the corrected commands leave the
    strokes or the joint limits, are near a singularity, or did not converge.
    """
    m = built.machine
    if method == "auto":
        method = "joint" if built.model.rule.solves_commands else "iterate"
    model = built.model_at(targets.offset)
    N = len(targets.point)
    nominal_d = np.full((N, 5), np.nan)
    rows = np.flatnonzero(np.isfinite(targets.pose).all(axis=-1))
    if rows.size:
        nominal_d[rows] = inverse_kinematics(m, targets.pose[rows], check=False).d
    rows = rows[np.isfinite(nominal_d[rows]).all(axis=-1)]
    d = np.full((N, 5), np.nan)
    res_m, res_rad = np.full(N, np.nan), np.full(N, np.nan)
    iterations = 0
    if rows.size:
        solve = _correct_joint if method == "joint" else _correct_iterating
        d[rows], res_m[rows], res_rad[rows], iterations = solve(built, model, targets, rows, nominal_d[rows])
    return _checked_correction(m, targets, d, nominal_d, res_m, res_rad, iterations)


def _correct_joint(built, model, targets: Targets, rows, nominal_d):
    ec = exact_commands(model, targets.pose[rows], built.errors, targets.point[rows], targets.axis[rows])
    return nominal_d + ec.actuators, ec.point_residual, ec.axis_residual, ec.iterations


def _correct_iterating(built, model, targets: Targets, rows, nominal_d, *, max_iter: int = 30):
    m = built.machine
    point, axis, guess = targets.point[rows], targets.axis[rows], targets.pose[rows].copy()
    basis = tangent_basis(axis)
    A = actuator_jacobian(m, guess, targets.offset)
    tilt = np.einsum("nki,nij->nkj", cross(axis[:, None, :], basis), A[:, :3])  # (a x e_k) . omega
    jac = np.concatenate([A[:, 3:], tilt], axis=1)  # (n, 5, 5)
    d = nominal_d.copy()
    res = np.full((len(rows), 5), np.nan)
    act = np.arange(len(rows))
    iterations = 0
    for _ in range(max_iter):
        iterations += 1
        fk = nominal_fk(m, d[act], guess[act])
        ok = fk.converged
        r = np.full((len(act), 5), np.nan)
        if ok.any():
            ex = exact_pose(model, fk.pose[ok], built.errors, tol=EXACT_TOLERANCE)
            a_w = ex.R @ m.spindle_axis
            tool = ex.p + targets.offset * a_w
            r[ok] = np.concatenate([tool - point[act[ok]], np.einsum("nki,ni->nk", basis[act[ok]], a_w)], axis=-1)
            guess[act[ok]] = fk.pose[ok]
        res[act] = r
        keep = ~(np.abs(r).max(axis=-1) < 1e-13) & np.isfinite(r).all(axis=-1)
        if not keep.any():
            break
        act = act[keep]
        d[act] -= solve_small(jac[act], r[keep])
    axis_res = np.arcsin(np.clip(np.linalg.norm(res[:, 3:], axis=-1), 0.0, 1.0))
    return d, np.linalg.norm(res[:, :3], axis=-1), axis_res, iterations


def _checked_correction(m: Machine, targets: Targets, d, nominal_d, res_m, res_rad, iterations) -> Correction:
    """Reachability of corrected commands: strokes, joint limits and singularity at their nominal pose, convergence."""
    N = len(d)
    has = np.isfinite(d).all(axis=-1)
    pose = np.full((N, 5), np.nan)
    cond = np.full(N, np.inf)
    fk_ok = np.zeros(N, bool)
    closure = None
    if has.any():
        fk = nominal_fk(m, d[has], targets.pose[has])
        pose[has], fk_ok[has] = fk.pose, fk.converged
        good = np.flatnonzero(has)[fk.converged]
        closure = _closure_rows(fk, fk.converged) if fk.converged.any() else None
        cond[good] = condition_number(m, fk.R[fk.converged], fk.p[fk.converged], fk.pose[fk.converged, 0],
                                      fk.pose[fk.converged, 1], closure)
    reasons = np.where(has, stroke_reasons(m, np.where(has[:, None], d, 0.0)), REASON_TARGET)
    reasons |= np.where(has & ~fk_ok, REASON_NO_POSE | REASON_CLOSURE, 0)
    reasons |= np.where(has & (cond > SINGULAR_CONDITION), REASON_SINGULAR, 0)
    reasons |= _limit_reasons(m, pose, fk_ok, closure)
    converged = (res_m <= CORRECTION_TOLERANCE) & (res_rad <= CORRECTION_TOLERANCE)
    reasons |= np.where(has & ~converged, REASON_NOT_CONVERGED, 0)
    reason = explain_reasons(m, reasons, np.where(has[:, None], d, nominal_d), pose, cond)
    return Correction(d=d, nominal_d=nominal_d, residual_m=res_m, axis_residual_rad=res_rad, pose=pose,
                      reasons=reasons, reason=reason, condition=cond, iterations=iterations)


def concatenate(parts: list):
    """One :class:`Motion` or :class:`Correction` from those of consecutive chunks of rows."""
    first = parts[0]
    out: dict[str, Any] = {}
    for f in fields(first):
        values = [getattr(p, f.name) for p in parts]
        if isinstance(values[0], np.ndarray) and values[0].ndim and f.name != "spindle_axis":
            out[f.name] = np.concatenate(values)
        elif isinstance(values[0], list):
            out[f.name] = [x for v in values for x in v]
        elif f.name == "iterations":
            out[f.name] = max(values)
        else:
            out[f.name] = values[0]
    return type(first)(**out)
