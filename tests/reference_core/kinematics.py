# ruff: noqa
# Frozen copy of src/hkmu/kinematics.py at commit 55d592e (before issue 14): the baseline of the
# benchmarks and of the tests that check the fast paths give the same results. Do not edit.
"""Kinematics of the unit: parasitic motion, inverse and forward kinematics, reachability.

Everything is batched over leading axes of poses and written with numpy; the iterative
solvers loop over Newton iterations, never over poses.

Pose coordinates
----------------
* The user-facing pose is ``(psi, theta, x0, y0, z0)``: orientation angles (rad inside,
  degrees at the CLI) and the position of the platform centre ``O'`` in the worktable
  frame ``P-x0y0z0`` (m), as in paper Eq (1).
* The platform pose in the fixed frame is ``(x, y, z, psi, theta, phi)`` with
  ``R = Rx(psi) Ry(theta) Rz(phi)`` (Eq A3); ``z`` is negative (the platform hangs below
  the base) and ``z = z0 - base_height``.

Sign conventions that differ from the printed equations
-------------------------------------------------------
The loop closure with the conventions of :mod:`hkmu.geometry.machine_file` gives (and the tests check)

* Eq (A5): ``x = 0``, ``phi = 0``, ``y = -r_b sin(psi) sin(theta)`` -- as printed.
* Eq (1): ``d4 = y0 + r_b sin(theta) sin(psi)``, ``d5 = x0`` -- as printed, with the table
  moving by ``-d`` (ISO 841 axis sense).
* Eq (2): the printed horizontal offsets of limbs 1-2 carry ``-r_b s(psi) s(theta)`` and
  the vertical offset of limb 3 ``0.85 - z0 - r_b s(theta) c(psi)``.  Both agree with
  ``y = +r_b s(psi) s(theta)`` and ``theta`` of the opposite sense, not with Eq (A5).
  We follow the derivation: horizontal offset of limb 1
  ``r_a - r_b c(psi) + r_b s(psi) s(theta)`` and vertical offset of limb 3
  ``0.85 - z0 + r_b s(theta) c(psi)`` (see :func:`inverse_kinematics_closed_form`).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from hkmu.geometry.machine import Machine
from .screws import couple_wrench, cross, force_wrench, prismatic_twist, revolute_twist, rotation_xyz

# Reachability reasons, as bit flags so that a batch carries them in one int array.
REASON_CLOSURE = 1
REASON_STROKE = 2
REASON_REVOLUTE = 4
REASON_UNIVERSAL = 8
REASON_SPHERICAL = 16
REASON_SERIAL_STROKE = 32
REASON_PARASITIC = 64
REASON_TEXT = {
    REASON_CLOSURE: "link cannot close (platform point farther from the slider axis than the link length)",
    REASON_STROKE: "parallel actuator outside its stroke",
    REASON_REVOLUTE: "R joint beyond its limit",
    REASON_UNIVERSAL: "U joint beyond its limit",
    REASON_SPHERICAL: "S joint beyond its limit",
    REASON_SERIAL_STROKE: "gantry outside its stroke",
    REASON_PARASITIC: "parasitic motion did not converge",
}


def platform_rotation(psi, theta, phi=0.0) -> np.ndarray:
    """Platform orientation ``Rx(psi) Ry(theta) Rz(phi)`` (Eq A3), shape (..., 3, 3)."""
    return rotation_xyz(psi, theta, phi)


@lru_cache(maxsize=64)
def _limb_arrays(machine: Machine) -> dict[str, np.ndarray]:
    """Limb geometry stacked over limbs: each array has a leading axis of limbs."""
    limbs = machine.limbs
    return {
        "A": np.array([lb.base_point for lb in limbs]),
        "s": np.array([lb.slider_axis for lb in limbs]),
        "sR": np.array([lb.revolute_axis for lb in limbs]),
        "b": np.array([lb.platform_point for lb in limbs]),
        "u": np.array([lb.platform_axis for lb in limbs]),
        "a": np.array([lb.link_length for lb in limbs]),
        "is_pru": np.array([lb.joints == "PRU" for lb in limbs]),
        "stroke": np.array([lb.stroke for lb in limbs]),
    }


# ---------------------------------------------------------------------------------------
# Parasitic motion
# ---------------------------------------------------------------------------------------


def constraint_residuals(machine: Machine, R, p) -> np.ndarray:
    r"""Limb constraints on the platform, zero on every admissible pose.

    For each limb the platform point stays in the plane through ``A_i`` normal to the R
    axis, :math:`(B_i - A_i)\cdot s_{R,i} = 0` (the constraint force of Eqs 5, 8); for a PRU
    limb also :math:`(R\,u_i)\cdot s_{R,i} = 0`, the two U axes stay normal (the constraint
    couple of Eq 5).  These do not involve ``d_i``: the R axis is normal to the slider.

    Parameters
    ----------
    R : array_like, shape (..., 3, 3)
    p : array_like, shape (..., 3)
        Platform orientation and position in the fixed frame, m.

    Returns
    -------
    ndarray, shape (..., n_limbs + n_PRU)
        Plane residuals (m) of every limb, then the U residuals (unit-free) times the
        platform radius of the limb, so that all are lengths.
    """
    L = _limb_arrays(machine)
    R = np.asarray(R, dtype=float)
    p = np.asarray(p, dtype=float)
    B = p[..., None, :] + np.einsum("...ij,kj->...ki", R, L["b"])
    plane = np.einsum("...ki,ki->...k", B - L["A"], L["sR"])
    u_w = np.einsum("...ij,kj->...ki", R, L["u"][L["is_pru"]])
    scale = np.linalg.norm(L["b"][L["is_pru"]], axis=-1)
    couple = np.einsum("...ki,ki->...k", u_w, L["sR"][L["is_pru"]]) * scale
    return np.concatenate([plane, couple], axis=-1)


def parasitic_closed_form(machine: Machine, psi, theta) -> np.ndarray:
    r"""Parasitic motion of the paper's 2PRU-PRS layout, Eq (A5).

    .. math:: \varphi = 0,\quad x = 0,\quad y = -r_b \sin\psi \sin\theta

    Returns
    -------
    ndarray, shape (..., 3)
        ``(x, y, phi)`` in m, m, rad.

    Raises
    ------
    ValueError
        If the machine does not have the paper's layout.
    """
    dims = machine.reference_dimensions()
    if dims is None:
        raise ValueError("parasitic_closed_form: the machine does not have the paper's 2PRU-PRS layout")
    psi, theta = np.broadcast_arrays(np.asarray(psi, float), np.asarray(theta, float))
    y = -dims["r_b"] * np.sin(psi) * np.sin(theta)
    return np.stack([np.zeros_like(y), y, np.zeros_like(y)], axis=-1)


def parasitic_numerical(machine: Machine, z, psi, theta, *, tol: float = 1e-14, max_iter: int = 30
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Parasitic motion ``(x, y, phi)`` from the limb constraints by batched Gauss-Newton.

    Solves :func:`constraint_residuals` = 0 for ``(x, y, phi)`` given ``(z, psi, theta)``
    (least squares over all constraints, which the overconstrained 2PRU-PRS makes
    redundant but consistent).  General for any machine of the class.

    Returns
    -------
    xyphi : ndarray, shape (..., 3)
        m, m, rad.
    converged : ndarray of bool, shape (...)
    """
    z, psi, theta = np.broadcast_arrays(*(np.asarray(v, float) for v in (z, psi, theta)))
    q = np.zeros(z.shape + (3,))

    def residual(q):
        R = platform_rotation(psi, theta, q[..., 2])
        p = np.stack([q[..., 0], q[..., 1], z], axis=-1)
        return constraint_residuals(machine, R, p)

    h = 1e-7
    eye = np.eye(3) * h
    for _ in range(max_iter):
        r = residual(q)
        if np.all(np.abs(r) < tol):
            break
        J = np.stack([(residual(q + eye[k]) - residual(q - eye[k])) / (2 * h) for k in range(3)], axis=-1)
        JtJ = np.einsum("...ki,...kj->...ij", J, J)
        Jtr = np.einsum("...ki,...k->...i", J, r)
        q = q - np.linalg.solve(JtJ, Jtr[..., None])[..., 0]
    converged = np.all(np.abs(residual(q)) < 1e-10, axis=-1)
    return q, converged


def platform_pose(machine: Machine, z, psi, theta, method: str = "auto"):
    """Full platform pose in the fixed frame from the independent coordinates.

    Parameters
    ----------
    z, psi, theta : array_like, broadcast together
        Height of ``O'`` in the fixed frame (m, negative), tilt angles (rad).
    method : {"auto", "closed_form", "numerical"}
        ``auto`` takes the closed form (Eq A5) for the paper's layout and the numerical
        loop closure otherwise.

    Returns
    -------
    R : ndarray (..., 3, 3)
    p : ndarray (..., 3)
        Orientation and position of ``O'``, m.
    phi : ndarray (...)
        The parasitic rotation about w, rad.
    converged : ndarray of bool (...)
    """
    z, psi, theta = np.broadcast_arrays(*(np.asarray(v, float) for v in (z, psi, theta)))
    if method == "auto":
        method = "closed_form" if machine.reference_dimensions() is not None else "numerical"
    if method == "closed_form":
        q = parasitic_closed_form(machine, psi, theta)
        converged = np.ones(z.shape, dtype=bool)
    elif method == "numerical":
        q, converged = parasitic_numerical(machine, z, psi, theta)
    else:
        raise ValueError(f"platform_pose: method must be auto, closed_form or numerical, got {method!r}")
    R = platform_rotation(psi, theta, q[..., 2])
    p = np.stack([q[..., 0], q[..., 1], z], axis=-1)
    return R, p, q[..., 2], converged


# ---------------------------------------------------------------------------------------
# Inverse kinematics
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class LimbState:
    """Geometry of the parallel limbs at a batch of poses (fixed frame, m).

    Attributes
    ----------
    R : (..., 3, 3)  platform orientation.
    p : (..., 3)     platform centre ``O'``.
    B : (..., n, 3)  platform points ``B_i``.
    d : (..., n)     actuator displacements ``d_i`` (NaN where the link cannot close).
    M : (..., n, 3)  carriage points ``M_i = A_i + d_i s_i``.
    link : (..., n, 3)  unit link directions ``p_i`` from ``M_i`` to ``B_i`` (Eq 6).
    closes : (..., n) bool  whether the link reaches.
    """

    R: np.ndarray
    p: np.ndarray
    B: np.ndarray
    d: np.ndarray
    M: np.ndarray
    link: np.ndarray
    closes: np.ndarray


def limb_state(machine: Machine, R, p) -> LimbState:
    r"""Inverse kinematics of the parallel limbs for platform poses in the fixed frame.

    With :math:`V_i = (B_i - A_i)\cdot s_i` and :math:`H_i^2 = |B_i - A_i|^2 - V_i^2`,

    .. math:: d_i = V_i - \sqrt{a^2 - H_i^2}

    (the general vector loop of Eq A2; for the paper's layout it is Eq 1 with
    ``V = h cos(theta_hat)``, ``H = h sin(theta_hat)``).  The minus root puts the carriage
    on the base side of the platform point, as in Eq (1).
    """
    L = _limb_arrays(machine)
    R = np.asarray(R, dtype=float)
    p = np.asarray(p, dtype=float)
    B = p[..., None, :] + np.einsum("...ij,kj->...ki", R, L["b"])
    rel = B - L["A"]
    V = np.einsum("...ki,ki->...k", rel, L["s"])
    H2 = np.einsum("...ki,...ki->...k", rel, rel) - V**2
    disc = L["a"] ** 2 - H2
    closes = disc >= 0
    root = np.sqrt(np.where(closes, disc, np.nan))
    d = V - root
    M = L["A"] + d[..., None] * L["s"]
    link = (B - M) / L["a"][:, None]
    return LimbState(R=R, p=p, B=B, d=d, M=M, link=link, closes=closes)


def serial_displacements(machine: Machine, p, position_in_table) -> np.ndarray:
    r"""Gantry displacements that put the platform centre at ``position_in_table``.

    The worktable origin is :math:`P = P_{home} - \sum_k d_k s_k` (ISO 841: the table
    moves by ``-d``), so :math:`\sum_k d_k s_k = x_{table} - p + P_{home}` in the
    horizontal plane.  For the paper's unit this is Eq (1):
    ``d4 = y0 - y = y0 + r_b s(theta) s(psi)``, ``d5 = x0 - x = x0``.

    Parameters
    ----------
    p : (..., 3)  platform centre in the fixed frame, m.
    position_in_table : (..., 3)  wanted ``(x0, y0, z0)``, m.

    Returns
    -------
    ndarray, shape (..., n_serial)
    """
    S = np.array([a.direction[:2] for a in machine.serial_axes]).T  # (2, n_serial)
    delta = np.asarray(position_in_table, float) - np.asarray(p, float) + machine.home_table_origin
    return np.einsum("ij,...j->...i", np.linalg.inv(S), delta[..., :2])


def table_origin(machine: Machine, d_serial) -> np.ndarray:
    """Worktable origin ``P`` in the fixed frame for gantry displacements (..., n_serial), m."""
    S = np.array([a.direction for a in machine.serial_axes])
    return machine.home_table_origin - np.einsum("...k,ki->...i", np.asarray(d_serial, float), S)


def check_poses(pose, name: str = "pose") -> np.ndarray:
    """Validate poses ``(psi, theta, x0, y0, z0)`` (rad, rad, m, m, m), shape (..., 5)."""
    arr = np.asarray(pose, dtype=float)
    if arr.ndim == 0 or arr.shape[-1] != 5:
        raise ValueError(f"{name}: expected shape (..., 5) as (psi, theta, x0, y0, z0), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains NaN or infinite values")
    return arr


@dataclass(frozen=True, eq=False)
class IKResult:
    """Inverse kinematics of a batch of poses.

    Attributes
    ----------
    d : (..., 5)  actuator values d1..d5, m (NaN where a link cannot close).
    state : LimbState  geometry of the parallel limbs.
    reachable : (...) bool
    reasons : (...) int  bit flags ``REASON_*`` (0 when reachable).
    joint_angles : dict of (..., n) arrays, rad (``revolute``, ``universal_1``,
        ``universal_2``, ``spherical``; NaN where a limb has no such joint).
    """

    d: np.ndarray
    state: LimbState
    reachable: np.ndarray
    reasons: np.ndarray
    joint_angles: dict


def inverse_kinematics(machine: Machine, pose, method: str = "auto", check: bool = True) -> IKResult:
    """Actuator values d1..d5 for poses ``(psi, theta, x0, y0, z0)`` in the worktable frame.

    Parallel module: ``z = z0 - base_height``, parasitic ``(x, y, phi)`` from
    :func:`platform_pose`, then :func:`limb_state`.  Serial module:
    :func:`serial_displacements`.  With ``check`` the reachability (strokes, link closure,
    joint limits) is evaluated too.

    Parameters
    ----------
    pose : array_like, shape (..., 5)
        rad, rad, m, m, m.
    """
    pose = check_poses(pose)
    psi, theta, x0, y0, z0 = np.moveaxis(pose, -1, 0)
    R, p, _, converged = platform_pose(machine, z0 - machine.base_height, psi, theta, method)
    state = limb_state(machine, R, p)
    d_serial = serial_displacements(machine, p, pose[..., 2:5])
    d = np.concatenate([state.d, d_serial], axis=-1)
    if not check:
        return IKResult(d=d, state=state, reachable=np.ones(psi.shape, bool), reasons=np.zeros(psi.shape, int),
                        joint_angles={})
    angles = joint_angles(machine, state)
    reasons = _reasons(machine, state, d, angles)
    reasons |= np.where(converged, 0, REASON_PARASITIC)
    return IKResult(d=d, state=state, reachable=reasons == 0, reasons=reasons, joint_angles=angles)


def inverse_kinematics_closed_form(machine: Machine, pose) -> np.ndarray:
    r"""Eqs (1)-(2) of the paper for its layout, with the signs of the derivation.

    .. math::
        \hat h_i^2 = H_i^2 + V_i^2,\quad d_i = V_i - \sqrt{a^2 - H_i^2},\\
        H_{1,2} = r_a - r_b c\psi \pm r_b s\psi s\theta,\quad V_{1,2} = 0.85 - z_0 \mp r_b s\psi,\\
        H_3 = r_a - r_b c\theta,\quad V_3 = 0.85 - z_0 + r_b s\theta c\psi,\\
        d_4 = y_0 + r_b s\theta s\psi,\quad d_5 = x_0

    (0.85 is ``base_height``).  The printed Eq (2) has the opposite sign on the
    ``r_b s(psi) s(theta)`` and ``r_b s(theta) c(psi)`` terms; see the module docstring.

    Returns
    -------
    ndarray, shape (..., 5)
        d1..d5, m.
    """
    dims = machine.reference_dimensions()
    if dims is None:
        raise ValueError("inverse_kinematics_closed_form: the machine does not have the paper's layout")
    if [a.direction.tolist() for a in machine.serial_axes] != [[0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]:
        raise ValueError("inverse_kinematics_closed_form: serial axes must be (y, x) as in Eq (1)")
    pose = check_poses(pose)
    psi, theta, x0, y0, z0 = np.moveaxis(pose, -1, 0)
    r_a, r_b, a = dims["r_a"], dims["r_b"], dims["a"]
    h = machine.base_height
    sp, cp, st, ct = np.sin(psi), np.cos(psi), np.sin(theta), np.cos(theta)
    H = np.stack([r_a - r_b * cp + r_b * sp * st, r_a - r_b * cp - r_b * sp * st, r_a - r_b * ct], -1)
    V = np.stack([h - z0 - r_b * sp, h - z0 + r_b * sp, h - z0 + r_b * st * cp], -1)
    d123 = V - np.sqrt(a**2 - H**2)
    return np.concatenate([d123, (y0 + r_b * st * sp)[..., None], x0[..., None]], axis=-1)


# ---------------------------------------------------------------------------------------
# Joint angles and reachability
# ---------------------------------------------------------------------------------------


def _unit_or_nan(a) -> np.ndarray:
    """Unit vectors along the last axis; NaN where the input has zero length."""
    n = np.linalg.norm(a, axis=-1, keepdims=True)
    return a / np.where(n > 1e-12, n, np.nan)


def _signed_angle(a, b, axis) -> np.ndarray:
    """Signed angle from a to b about axis (all (..., 3)), rad."""
    return np.arctan2(np.einsum("...i,...i->...", cross(a, b), axis), np.einsum("...i,...i->...", a, b))


@lru_cache(maxsize=32)
def _home_reference(machine: Machine) -> dict[str, np.ndarray]:
    """Joint references at the home pose: psi = theta = 0 with limb 1 at mid stroke."""
    from scipy.optimize import brentq

    L = _limb_arrays(machine)
    target = 0.5 * sum(machine.limbs[0].stroke)

    def d1(z):
        R, p, _, _ = platform_pose(machine, z, 0.0, 0.0)
        return limb_state(machine, R, p).d[..., 0]

    span = 2.0 * (np.abs(L["A"]).max() + L["a"].max() + np.abs(L["stroke"]).max()) + 1.0
    zs = np.linspace(-span, span, 2001)
    f = d1(zs) - target
    sign_change = np.flatnonzero(np.isfinite(f[:-1]) & np.isfinite(f[1:]) & (np.sign(f[:-1]) != np.sign(f[1:])))
    if sign_change.size == 0:
        raise ValueError(f"{machine.source}: limb 1 cannot reach mid stroke at psi = theta = 0")
    k = sign_change[0]
    z = brentq(lambda t: float(d1(np.array(t)) - target), zs[k], zs[k + 1], xtol=1e-14)
    R0, p0, _, _ = platform_pose(machine, z, 0.0, 0.0)
    st = limb_state(machine, R0, p0)
    n_w = _unit_or_nan(cross(L["sR"], np.einsum("ij,kj->ki", R0, L["u"])))
    return {
        "z": np.asarray(z),
        "link": st.link,  # (n, 3) fixed frame
        "link_platform": np.einsum("ji,kj->ki", R0, st.link),  # in the platform frame
        "cross_platform": np.einsum("ji,kj->ki", R0, n_w),  # U cross normal, platform frame
        "cross_link_angle": _signed_angle(st.link, -n_w, L["sR"]),
    }


def joint_angles(machine: Machine, state: LimbState) -> dict[str, np.ndarray]:
    """Joint deflections from the home pose (rad), each shape (..., n_limbs).

    * ``revolute``: rotation of the link about the R axis.
    * ``universal_1``: rotation about the first U axis (the R axis direction) of the U
      cross relative to the link; ``universal_2``: rotation about the second U axis
      (platform-fixed) of the platform relative to the cross.
    * ``spherical``: cone angle between the link direction seen from the platform and
      its home direction.

    Entries of limbs without that joint are NaN.
    """
    L = _limb_arrays(machine)
    home = _home_reference(machine)
    sR = np.broadcast_to(L["sR"], state.link.shape)
    revolute = _signed_angle(home["link"], state.link, sR)
    u_w = np.einsum("...ij,kj->...ki", state.R, L["u"])
    n_w = _unit_or_nan(cross(sR, u_w))
    u1 = _signed_angle(state.link, -n_w, sR) - home["cross_link_angle"]
    n0_w = np.einsum("...ij,kj->...ki", state.R, home["cross_platform"])
    u2 = _signed_angle(n0_w, n_w, u_w)
    link_p = np.einsum("...ji,...kj->...ki", state.R, state.link)
    cone = np.arccos(np.clip(np.einsum("...ki,ki->...k", link_p, home["link_platform"]), -1.0, 1.0))
    pru = L["is_pru"]
    nan = np.nan
    return {
        "revolute": revolute,
        "universal_1": np.where(pru, u1, nan),
        "universal_2": np.where(pru, u2, nan),
        "spherical": np.where(pru, nan, cone),
    }


def _reasons(machine: Machine, state: LimbState, d, angles) -> np.ndarray:
    lim = machine.joint_limits
    strokes = machine.strokes
    n = len(machine.limbs)
    reasons = np.where(np.all(state.closes, axis=-1), 0, REASON_CLOSURE)
    dpar = d[..., :n]
    bad_stroke = np.any((dpar < strokes[:n, 0] - 1e-12) | (dpar > strokes[:n, 1] + 1e-12), axis=-1)
    reasons |= np.where(bad_stroke & np.all(state.closes, -1), REASON_STROKE, 0)
    dser = d[..., n:]
    bad_serial = np.any((dser < strokes[n:, 0] - 1e-12) | (dser > strokes[n:, 1] + 1e-12), axis=-1)
    reasons |= np.where(bad_serial, REASON_SERIAL_STROKE, 0)

    def over(a, limit):
        return np.any(np.nan_to_num(np.abs(a), nan=0.0) > limit + 1e-12, axis=-1)

    reasons |= np.where(over(angles["revolute"], lim.revolute), REASON_REVOLUTE, 0)
    reasons |= np.where(over(angles["universal_1"], lim.universal[0]) | over(angles["universal_2"], lim.universal[1]),
                        REASON_UNIVERSAL, 0)
    reasons |= np.where(over(angles["spherical"], lim.spherical), REASON_SPHERICAL, 0)
    return reasons


def explain(machine: Machine, result: IKResult, index=()) -> str:
    """One-line reason for the pose at ``index`` of an :class:`IKResult` ("" when reachable)."""
    code = int(np.asarray(result.reasons)[index])
    if code == 0:
        return ""
    parts = []
    names = machine.actuator_names
    strokes = machine.strokes
    d = np.asarray(result.d)[index]
    if code & REASON_CLOSURE:
        bad = [machine.limbs[k].name for k, c in enumerate(np.asarray(result.state.closes)[index]) if not c]
        parts.append(f"link of limb {', '.join(bad)} cannot close")
    for k, name in enumerate(names):
        lo, hi = strokes[k]
        if np.isfinite(d[k]) and not (lo - 1e-12 <= d[k] <= hi + 1e-12):
            parts.append(f"{name} = {d[k]:.4f} m outside its stroke [{lo:g}, {hi:g}] m")
    lim = machine.joint_limits
    for key, limit, label in (("revolute", lim.revolute, "R"), ("universal_1", lim.universal[0], "U (first axis)"),
                              ("universal_2", lim.universal[1], "U (second axis)"),
                              ("spherical", lim.spherical, "S")):
        vals = np.asarray(result.joint_angles[key])[index]
        for k, v in enumerate(vals):
            if np.isfinite(v) and abs(v) > limit + 1e-12:
                parts.append(f"{label} joint of limb {machine.limbs[k].name} at {np.degrees(v):.1f} deg "
                             f"beyond +-{np.degrees(limit):.1f} deg")
    if code & REASON_PARASITIC:
        parts.append(REASON_TEXT[REASON_PARASITIC])
    return "; ".join(parts)


# ---------------------------------------------------------------------------------------
# Forward kinematics of the parallel module
# ---------------------------------------------------------------------------------------


def forward_kinematics_parallel(machine: Machine, d, guess=None, *, tol: float = 1e-13, max_iter: int = 60
                                ) -> tuple[np.ndarray, np.ndarray]:
    """Platform pose from the parallel actuators d1..d3 by numerical loop closure.

    Solves the link-length equations :math:`|B_i - M_i| = a_i` together with the
    constraints of :func:`constraint_residuals` for the six platform coordinates
    ``(x, y, z, psi, theta, phi)`` (fixed frame, m and rad) by batched
    Levenberg-Marquardt (a damping factor per pose).

    Parameters
    ----------
    d : array_like, shape (..., n_limbs)
        m.
    guess : array_like, shape (..., 6), optional
        Starting coordinates; default: the home pose moved by the linearised inverse
        kinematics, ``(z, psi, theta) = home + J_home^-1 (d - d_home)``.

    Returns
    -------
    coords : ndarray (..., 6)
        ``(x, y, z, psi, theta, phi)``.
    converged : ndarray of bool (...)
        All residuals below 1e-10 m.
    """
    L = _limb_arrays(machine)
    d = np.asarray(d, dtype=float)
    if d.ndim == 0 or d.shape[-1] != len(machine.limbs):
        raise ValueError(f"forward_kinematics_parallel: expected shape (..., {len(machine.limbs)}), got {d.shape}")
    if guess is None:
        q = _fk_guess(machine, d)
    else:
        q = np.array(np.broadcast_to(guess, d.shape[:-1] + (6,)), dtype=float)

    def residual(q):
        R = platform_rotation(q[..., 3], q[..., 4], q[..., 5])
        p = q[..., :3]
        B = p[..., None, :] + np.einsum("...ij,kj->...ki", R, L["b"])
        M = L["A"] + d[..., None] * L["s"]
        length = np.linalg.norm(B - M, axis=-1) - L["a"]
        return np.concatenate([length, constraint_residuals(machine, R, p)], axis=-1)

    h = 1e-7
    eye = np.eye(6) * h
    lam = np.full(d.shape[:-1], 1e-6)
    r = residual(q)
    cost = np.einsum("...k,...k->...", r, r)
    for _ in range(max_iter):
        if np.all(np.abs(r) < tol):
            break
        J = np.stack([(residual(q + eye[k]) - residual(q - eye[k])) / (2 * h) for k in range(6)], axis=-1)
        JtJ = np.einsum("...ki,...kj->...ij", J, J)
        Jtr = np.einsum("...ki,...k->...i", J, r)
        damp = lam[..., None, None] * (np.eye(6) * (np.diagonal(JtJ, axis1=-2, axis2=-1)[..., None, :] + 1e-12))
        step = np.linalg.solve(JtJ + damp, Jtr[..., None])[..., 0]
        q_new = q - step
        r_new = residual(q_new)
        cost_new = np.einsum("...k,...k->...", r_new, r_new)
        better = np.isfinite(cost_new) & (cost_new <= cost)
        q = np.where(better[..., None], q_new, q)
        r = np.where(better[..., None], r_new, r)
        cost = np.where(better, cost_new, cost)
        lam = np.where(better, np.maximum(lam / 5.0, 1e-12), lam * 8.0)
    converged = np.all(np.abs(r) < 1e-10, axis=-1)
    return q, converged


def _fk_guess(machine: Machine, d) -> np.ndarray:
    """Linearised inverse kinematics about the home pose, solved for (z, psi, theta)."""
    home = _home_reference(machine)
    base = np.array([float(home["z"]), 0.0, 0.0])
    h = 1e-6

    def d_of(zpt):
        R, p, _, _ = platform_pose(machine, zpt[..., 0], zpt[..., 1], zpt[..., 2])
        return limb_state(machine, R, p).d

    d0 = d_of(base)
    J = np.stack([(d_of(base + h * e) - d_of(base - h * e)) / (2 * h) for e in np.eye(3)], axis=-1)
    zpt = base + np.einsum("ij,...j->...i", np.linalg.inv(J), d - d0)
    zpt[..., 1:] = np.clip(zpt[..., 1:], -1.0, 1.0)
    q = np.zeros(d.shape[:-1] + (6,))
    q[..., 2:5] = zpt
    return q


def pose_from_coordinates(machine: Machine, coords, d_serial) -> np.ndarray:
    """Worktable-frame pose ``(psi, theta, x0, y0, z0)`` from platform coordinates and gantries.

    The inverse of :func:`inverse_kinematics` given the forward kinematics of the parallel
    module (:func:`forward_kinematics_parallel`).

    Parameters
    ----------
    coords : (..., 6)  ``(x, y, z, psi, theta, phi)`` of the platform, fixed frame, m and rad.
    d_serial : (..., n_serial)  gantry displacements d4, d5, m.

    Returns
    -------
    ndarray, shape (..., 5)
        rad, rad, m, m, m.
    """
    coords = np.asarray(coords, float)
    P = table_origin(machine, d_serial)
    pos = coords[..., :3] - P
    return np.concatenate([coords[..., 3:5], pos], axis=-1)


# ---------------------------------------------------------------------------------------
# Joint screw systems (paper Sec 2.1, Eqs 3-11)
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class JointAxes:
    """The one-DOF joints of a chain at a batch of poses (fixed frame).

    A U joint is split into two revolute axes and an S joint into three (Sec 2.1).

    Attributes
    ----------
    kinds : str
        ``"P"`` or ``"R"`` per joint, e.g. ``"PRRR"`` for a PRU limb.
    axes : ndarray (..., n, 3)
        Unit axis directions.
    points : ndarray (..., n, 3)
        A point of each axis line, m (for P joints the line is only a reference: the
        slider axis through ``A_i``, the gantry axis through its given point).
    origin : ndarray (..., 3)
        Origin of the first local frame (``A_i``, or ``P1`` for the serial module).
    end_R, end_p : ndarray (..., 3, 3), (..., 3)
        The chain's last frame: the platform ``O'`` or the worktable ``P``.
    last_x : ndarray (..., 3)
        Fixed-frame direction whose part normal to the last axis is the last joint
        frame's x axis (from ``last_frame_x`` of the machine file).
    sign : ndarray (n,)
        Displacement of the chain per unit joint variable: +1, or -1 for gantries (the
        table moves by -d, ISO 841).
    """

    kinds: str
    axes: np.ndarray
    points: np.ndarray
    origin: np.ndarray
    end_R: np.ndarray
    end_p: np.ndarray
    last_x: np.ndarray
    sign: np.ndarray


def limb_joint_axes(machine: Machine, state: LimbState) -> list[JointAxes]:
    """Joint axes of every parallel limb at the poses of ``state`` (Eqs 4, 7).

    PRU: slider ``s`` at ``A``; R axis ``s_R`` at ``M``; U first axis ``s_R`` at ``B``;
    U second axis ``R u`` at ``B`` (platform-fixed).  PRS: slider; R; S split into the link
    direction ``p`` (a line through ``M`` and ``B``, so it meets the R axis), the normal
    ``(R u) x p`` and the platform-fixed ``R u``, all at ``B``.
    """
    L = _limb_arrays(machine)
    out = []
    batch = state.p.shape[:-1]
    for k, limb in enumerate(machine.limbs):
        A = np.broadcast_to(L["A"][k], batch + (3,))
        s = np.broadcast_to(L["s"][k], batch + (3,))
        sR = np.broadcast_to(L["sR"][k], batch + (3,))
        B = state.B[..., k, :]
        M = state.M[..., k, :]
        u_w = np.einsum("...ij,j->...i", state.R, L["u"][k])
        if limb.joints == "PRU":
            axes = np.stack([s, sR, sR, u_w], axis=-2)
            points = np.stack([A, M, B, B], axis=-2)
            kinds = "PRRR"
        else:
            p = state.link[..., k, :]
            s2 = cross(u_w, p)
            s2 = s2 / np.linalg.norm(s2, axis=-1, keepdims=True)
            axes = np.stack([s, sR, p, s2, u_w], axis=-2)
            points = np.stack([A, M, B, B, B], axis=-2)
            kinds = "PRRRR"
        out.append(JointAxes(kinds=kinds, axes=axes, points=points, origin=A, end_R=state.R, end_p=state.p,
                             last_x=np.einsum("...ij,j->...i", state.R, limb.last_frame_x),
                             sign=np.ones(len(kinds))))
    return out


def serial_joint_axes(machine: Machine, d_serial) -> JointAxes:
    """Gantry axes at displacements ``d_serial`` (..., 2) given in actuator order (d4, d5).

    The axes come in chain order, from the base (``Machine.serial_chain``).  The guide of
    the first axis is fixed to the base; the guide of the second rides on
    the first carriage, which has moved by ``-d_1 s_1`` (ISO 841); the worktable frame
    ``P`` is at ``P_home - sum_k d_k s_k`` with the fixed frame's orientation.
    """
    d_act = np.asarray(d_serial, float)
    d = d_act[..., list(machine.serial_chain)]  # actuator order -> chain order
    batch = d.shape[:-1]
    axes_list = machine.serial_chain_axes
    dirs = np.array([a.direction for a in axes_list])
    pts = np.array([a.point for a in axes_list])
    shift = -np.einsum("...k,ki->...ki", d, dirs)  # each carriage's own displacement
    upstream = np.cumsum(np.concatenate([np.zeros(batch + (1, 3)), shift[..., :-1, :]], axis=-2), axis=-2)
    points = pts + upstream
    axes = np.broadcast_to(dirs, batch + dirs.shape)
    end_p = table_origin(machine, d_act)
    end_R = np.broadcast_to(np.eye(3), batch + (3, 3))
    return JointAxes(kinds="P" * len(axes_list), axes=axes, points=points, origin=points[..., 0, :],
                     end_R=end_R, end_p=end_p,
                     last_x=np.broadcast_to(machine.serial_last_frame_x, batch + (3,)),
                     sign=-np.ones(len(axes_list)))


def joint_twists(chain: JointAxes) -> np.ndarray:
    r"""Unit joint twists ``(omega, v)`` in the fixed frame (Eqs 4, 7, 10), shape (..., n, 6).

    Revolute: :math:`(s, r \times s)`; prismatic: :math:`(0, \pm s)` with the sign of
    :attr:`JointAxes.sign` (gantries move the table by ``-d``).
    """
    is_r = np.array([c == "R" for c in chain.kinds])[:, None]
    return np.where(is_r, revolute_twist(chain.axes, chain.points), prismatic_twist(chain.axes * chain.sign[:, None]))


def null_space(rows: np.ndarray, dim: int) -> np.ndarray:
    """Orthonormal basis (..., dim, 6) of the 6-vectors orthogonal to ``rows`` (..., k, 6), by SVD.

    With twists as rows this is the space of reciprocal wrenches (the plain dot product is
    the reciprocal product in the (omega, v) / (m, f) convention).
    """
    _, _, vh = np.linalg.svd(rows, full_matrices=True)
    return vh[..., -dim:, :]


def _complement(vectors: np.ndarray, dim: int) -> np.ndarray:
    """Orthonormal basis (..., dim, 3) of the directions orthogonal to all ``vectors`` (..., k, 3).

    Eigenvectors of the Gram matrix ``sum v v^T`` for its ``dim`` smallest eigenvalues.
    """
    gram = np.einsum("...ki,...kj->...ij", vectors, vectors)
    _, vecs = np.linalg.eigh(gram)
    return np.swapaxes(vecs[..., :, :dim], -1, -2)


def _oriented(v: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """``v`` with its sign flipped where it points against ``ref`` (both (..., 3))."""
    return v * np.where(np.einsum("...i,...i->...", v, ref) < 0, -1.0, 1.0)[..., None]


def limb_wrenches(machine: Machine, state: LimbState, chains: list | None = None) -> list[dict[str, np.ndarray]]:
    r"""Actuation and constraint wrenches of every limb by reciprocity (Eqs 5, 6, 8, 9).

    The limb ends in a U or S joint at ``B_i``, so a wrench reciprocal to its rotations is
    a force through ``B_i`` plus, for a U, a couple along the normal of its two axes.  A
    force ``f`` through ``B_i`` is reciprocal to a twist exactly when ``f`` is normal to the
    velocity that twist gives the point ``B_i``; a couple ``c`` when it is normal to the
    twist's angular velocity.  So, from the joint twists of :func:`joint_twists`:

    * ``constraint_forces`` (..., 1, 6): the unit force through ``B_i`` normal to the
      velocities of ``B_i`` of all joints (Eq 5 second line, Eq 8: along the R axis);
    * ``constraint_couples`` (..., c, 6): unit couples normal to all joint rotation axes
      (Eq 5 first line: along ``s_{i,3} x s_{i,4}``; none for an S joint);
    * ``actuation`` (..., 6): the unit force through ``B_i`` reciprocal to the passive
      joints and normal to the constraint force (Eqs 6, 9: along the link ``p_i``).

    Signs: forces along ``+s_R`` and along the link from ``M_i`` to ``B_i``; couples along
    ``s_R x (R u)``.  (The tests check these against the SVD null space of the twists.)
    """
    out = []
    chains = limb_joint_axes(machine, state) if chains is None else chains
    for k, (limb, chain) in enumerate(zip(machine.limbs, chains)):
        xi = joint_twists(chain)
        B = state.B[..., k, :]
        vB = xi[..., 3:] + cross(xi[..., :3], B[..., None, :])  # velocity of B per joint
        fc = _oriented(_complement(vB, 1)[..., 0, :], limb.revolute_axis)
        plane = _complement(vB[..., 1:, :], 2)  # forces through B reciprocal to the passive joints
        a = cross(fc, cross(plane[..., 0, :], plane[..., 1, :]))
        a = _oriented(a / np.linalg.norm(a, axis=-1, keepdims=True), state.link[..., k, :])
        couples = np.zeros(B.shape[:-1] + (0, 6))
        if limb.joints == "PRU":
            c = _oriented(_complement(xi[..., :3], 1)[..., 0, :], cross(chain.axes[..., 2, :], chain.axes[..., 3, :]))
            couples = couple_wrench(c)[..., None, :]
        out.append({
            "actuation": force_wrench(a, B),
            "constraint_forces": force_wrench(fc, B)[..., None, :],
            "constraint_couples": couples,
        })
    return out


def serial_wrenches(machine: Machine, d_serial) -> dict[str, np.ndarray]:
    r"""Driving and constraint wrenches of the serial module (Eqs 10-11), fixed frame.

    ``actuation`` (..., 2, 6): unit forces along each gantry direction through its guide
    point (Eq 10), in actuator order (d4, d5).  ``constraint_forces`` (..., 1, 6): the unit force along
    ``s_1 x s_2`` through the first guide point; ``constraint_couples`` (..., 3, 6): unit
    couples along x, y, z (Eq 11).  Both computed by reciprocity to the gantry twists.
    """
    chain = serial_joint_axes(machine, d_serial)
    xi = joint_twists(chain)
    P1 = chain.points[..., 0, :]
    vP = xi[..., 3:] + cross(xi[..., :3], P1[..., None, :])  # velocity of P1 per joint
    normal = cross(chain.axes[..., 0, :], chain.axes[..., 1, :])
    f = _oriented(_complement(vP, 1)[..., 0, :], normal)
    force = force_wrench(f, P1)
    # pure moments are reciprocal to any prismatic twist: the constraint space holds all three
    batch = xi.shape[:-2]
    couples = np.broadcast_to(np.concatenate([np.eye(3), np.zeros((3, 3))], axis=-1), batch + (3, 6))
    act = force_wrench(chain.axes, chain.points)
    act = act[..., np.argsort(machine.serial_chain), :]  # chain order -> actuator order
    return {"actuation": act, "constraint_forces": force[..., None, :], "constraint_couples": np.array(couples)}
