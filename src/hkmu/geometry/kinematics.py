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

from hkmu.core.linalg import unit_normal
from hkmu.core.screws import couple_wrench, cross, force_wrench
from hkmu.geometry.machine import Machine, cached_per_geometry

# Reachability reasons, as bit flags so that a batch carries them in one int array (the joint
# types' own in hkmu.head.joints, the assembly's in hkmu.head.chains).
from hkmu.geometry.poses import (
    REASON_PARASITIC,
    REASON_SERIAL_STROKE,
    REASON_TEXT,
    IKResult,
    JointAxes,
    check_poses,
    platform_rotation,
    serial_displacements,
    table_origin,
)
from hkmu.head.chains import REASON_CLOSURE
from hkmu.head.inverse import HeadState
from hkmu.head.joints import REASON_REVOLUTE, REASON_SPHERICAL, REASON_STROKE, REASON_UNIVERSAL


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


@lru_cache(maxsize=64)
def _reference_dimensions(machine: Machine) -> dict[str, float] | None:
    """``machine.reference_dimensions()``, computed once per machine (a machine is immutable)."""
    return machine.reference_dimensions()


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
    dims = _reference_dimensions(machine)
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
    redundant but consistent), with the Jacobian of :func:`_constraint_jacobian`.
    General for any machine of the class.  The iteration stops when every residual is below
    ``tol`` or no step moves a coordinate by more than 1e-15 (m or rad): the least-squares
    point of constraints that cannot all hold (a head whose geometry is inconsistent, which
    is then not converged) is reached in a few steps, not ``max_iter``.

    Returns
    -------
    xyphi : ndarray, shape (..., 3)
        m, m, rad.
    converged : ndarray of bool, shape (...)
    """
    z, psi, theta = np.broadcast_arrays(*(np.asarray(v, float) for v in (z, psi, theta)))
    q = np.zeros(z.shape + (3,))
    for _ in range(max_iter + 1):
        R = platform_rotation(psi, theta, q[..., 2])
        r = constraint_residuals(machine, R, np.stack([q[..., 0], q[..., 1], z], axis=-1))
        if np.all(np.abs(r) < tol):
            break
        J = _constraint_jacobian(machine, R)
        JtJ = np.einsum("...ki,...kj->...ij", J, J)
        Jtr = np.einsum("...ki,...k->...i", J, r)
        step = np.linalg.solve(JtJ, Jtr[..., None])[..., 0]
        q = q - step
        if not np.any(np.abs(step) > STEP_FLOOR):  # NaN steps (singular rows) do not hold it up
            R = platform_rotation(psi, theta, q[..., 2])
            r = constraint_residuals(machine, R, np.stack([q[..., 0], q[..., 1], z], axis=-1))
            break
    return q, np.all(np.abs(r) < 1e-10, axis=-1)


STEP_FLOOR = 1e-15
"""A Gauss-Newton step below this (m or rad) in every coordinate ends :func:`parasitic_numerical`."""


def _constraint_jacobian(machine: Machine, R: np.ndarray) -> np.ndarray:
    r"""Derivatives of :func:`constraint_residuals` with respect to ``(x, y, phi)``, (..., n_res, 3).

    ``R = Rx(psi) Ry(theta) Rz(phi)``, so :math:`\partial (R v) / \partial\varphi = R\,(e_z \times v)`;
    the plane residual :math:`(p + R b - A)\cdot s_R` moves with ``x`` and ``y`` by the first two
    components of :math:`s_R`; the U residual does not move with them.
    """
    L = _limb_arrays(machine)
    pru = L["is_pru"]
    ez = np.array([0.0, 0.0, 1.0])
    dB = np.einsum("...ij,kj->...ki", R, cross(ez, L["b"]))  # (..., n, 3)
    du = np.einsum("...ij,kj->...ki", R, cross(ez, L["u"][pru]))
    scale = np.linalg.norm(L["b"][pru], axis=-1)
    n_limbs, n_pru = len(L["b"]), int(pru.sum())
    J = np.zeros(R.shape[:-2] + (n_limbs + n_pru, 3))
    J[..., :n_limbs, :2] = L["sR"][:, :2]
    J[..., :n_limbs, 2] = np.einsum("...ki,ki->...k", dB, L["sR"])
    J[..., n_limbs:, 2] = np.einsum("...ki,ki->...k", du, L["sR"][pru]) * scale
    return J


def platform_pose(machine: Machine, z, psi, theta, method: str = "auto"):
    """Full platform pose in the fixed frame from the independent coordinates.

    Parameters
    ----------
    z, psi, theta : array_like, broadcast together
        Height of ``O'`` in the fixed frame (m, negative), tilt angles (rad).
    method : {"auto", "closed_form", "numerical"}
        ``auto`` takes the closed form (Eq A5) for the paper's layout and the numerical
        loop closure otherwise; a head of joint chains is always closed from its chains
        (:func:`hkmu.head.chains.close_head`).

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
    if not machine.classic:
        from hkmu.head.chains import REACHED, close_head

        cl = close_head(machine.head, z.ravel(), psi.ravel(), theta.ravel())
        shape = z.shape
        return (np.moveaxis(cl.R, -1, 0).reshape(shape + (3, 3)), cl.p.T.reshape(shape + (3,)),
                cl.parasitic[2].reshape(shape), (cl.residual < REACHED).reshape(shape))
    if method == "auto":
        method = "closed_form" if _reference_dimensions(machine) is not None else "numerical"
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

    def flat(self) -> LimbState:
        """The same state with the batch axes flattened into one, (P, ...)."""
        P = int(np.prod(self.p.shape[:-1], dtype=int))
        return LimbState(R=self.R.reshape(P, 3, 3), p=self.p.reshape(P, 3), B=self.B.reshape(P, -1, 3),
                         d=self.d.reshape(P, -1), M=self.M.reshape(P, -1, 3), link=self.link.reshape(P, -1, 3),
                         closes=self.closes.reshape(P, -1))

    def rows(self, index: slice | np.ndarray) -> LimbState:
        """The poses ``index`` (a slice or integer indices) of a flat state (see :meth:`flat`)."""
        return LimbState(R=self.R[index], p=self.p[index], B=self.B[index], d=self.d[index], M=self.M[index],
                         link=self.link[index], closes=self.closes[index])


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


PoseState = LimbState | HeadState
"""The geometry of the head at a batch of poses: the closed-form class's or a head of joint chains'."""


def inverse_kinematics(machine: Machine, pose, method: str = "auto", check: bool = True) -> IKResult:
    """Actuator values d1..d5 for poses ``(psi, theta, x0, y0, z0)`` in the worktable frame.

    Parallel module: ``z = z0 - base_height``, parasitic ``(x, y, phi)`` from
    :func:`platform_pose`, then :func:`limb_state` (the closed-form class); any other head, or
    ``method="chains"``, is assembled from its joint chains (:mod:`hkmu.head.inverse`).  Serial module:
    :func:`serial_displacements`.  With ``check`` the reachability (strokes, link closure,
    joint limits) is evaluated too.

    Parameters
    ----------
    pose : array_like, shape (..., 5)
        rad, rad, m, m, m.
    """
    pose = check_poses(pose)
    if not machine.classic or method == "chains":
        from hkmu.head.inverse import inverse_kinematics as chain_ik

        return chain_ik(machine, pose, check)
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
    dims = _reference_dimensions(machine)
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


def _bisect(f, a: float, b: float, xtol: float, levels: int = 6) -> float:
    """A root of ``f`` in ``[a, b]``, where it changes sign, to ``xtol`` plus the spacing of floats
    there (``scipy.optimize`` would cost every command 0.2 s to import for this one root).

    Bisection, ``levels`` halvings per call of ``f``: ``f`` takes an array of points (k,) and
    returns their values (k,); each call evaluates every midpoint the next ``levels`` halvings
    can visit (``2**levels - 1`` points), and the walk down that tree takes the same steps, and
    returns the same float, as one halving per scalar call (about 50 for the home pose; 9 calls).
    """
    fa = f(np.array([a]))[0]
    width = 2 ** levels
    while True:
        lo, hi = np.empty(width), np.empty(width)  # the intervals of the tree's nodes, heap order
        lo[1], hi[1] = a, b
        for node in range(1, width // 2):
            m = 0.5 * (lo[node] + hi[node])
            lo[2 * node], hi[2 * node], lo[2 * node + 1], hi[2 * node + 1] = lo[node], m, m, hi[node]
        mids = 0.5 * (lo[1:] + hi[1:])
        values = np.empty(width)
        values[1:] = f(mids)
        node = 1
        for _ in range(levels):
            if not b - a > xtol + 4.0 * np.finfo(float).eps * max(abs(a), abs(b)):
                return 0.5 * (a + b)
            m, fm = mids[node - 1], values[node]
            if fm == 0.0 or m in (a, b):
                return float(m)
            if (fm < 0.0) == (fa < 0.0):
                a, fa, node = float(m), fm, 2 * node + 1
            else:
                b, node = float(m), 2 * node


@cached_per_geometry(maxsize=32)
def _home_reference(machine: Machine) -> dict[str, np.ndarray]:
    """Joint references at the home pose: psi = theta = 0 with limb 1 at mid stroke."""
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
    z = _bisect(lambda t: d1(t) - target, zs[k], zs[k + 1], xtol=1e-14)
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


def home_pose(machine: Machine) -> np.ndarray:
    """The home pose ``(psi, theta, x0, y0, z0)``: no tilt, limb 1 at mid stroke, gantries at zero.

    The reference of the joint angles (:func:`joint_angles`) and of the error directions
    (:func:`hkmu.model.errors.error_directions`); rad and m, shape (5,).
    """
    if not machine.classic:
        return np.array([0.0, 0.0, 0.0, 0.0, machine.head.home_z + machine.base_height])
    z = float(_home_reference(machine)["z"])
    return np.array([0.0, 0.0, 0.0, 0.0, z + machine.base_height])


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
    lim = machine.limits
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
    if not machine.classic:
        from hkmu.head.inverse import explain as chain_explain

        return chain_explain(machine, result, index)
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
    lim = machine.limits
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


def limb_joint_axes(machine: Machine, state: PoseState) -> list[JointAxes]:
    """Joint axes of every parallel limb at the poses of ``state`` (Eqs 4, 7).

    PRU: slider ``s`` at ``A``; R axis ``s_R`` at ``M``; U first axis ``s_R`` at ``B``;
    U second axis ``R u`` at ``B`` (platform-fixed).  PRS: slider; R; S split into the link
    direction ``p`` (a line through ``M`` and ``B``, so it meets the R axis), the normal
    ``(R u) x p`` and the platform-fixed ``R u``, all at ``B``.  A head of joint chains: its
    joints at the state's poses (:func:`hkmu.head.inverse.joint_axes`).
    """
    if not machine.classic:
        from hkmu.head.inverse import joint_axes

        return joint_axes(machine, state)
    assert isinstance(state, LimbState), "the closed-form class's state"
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


def _oriented(v: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """``v`` with its sign flipped where it points against ``ref`` (both (..., 3))."""
    return v * np.where(np.einsum("...i,...i->...", v, ref) < 0, -1.0, 1.0)[..., None]


def limb_wrenches(machine: Machine, state: PoseState, chains: list | None = None
                  ) -> list[dict[str, np.ndarray | None]]:
    r"""Actuation and constraint wrenches of every limb by reciprocity (Eqs 5, 6, 8, 9).

    The limb ends in a U or S joint at ``B_i``, so a wrench reciprocal to its rotations is
    a force through ``B_i`` plus, for a U, a couple along the normal of its two axes.  A
    force ``f`` through ``B_i`` is reciprocal to a twist exactly when ``f`` is normal to the
    velocity that twist gives the point ``B_i``; a couple ``c`` when it is normal to the
    twist's angular velocity.  Of the joints of :func:`limb_joint_axes`, the slider moves
    ``B_i`` along ``s_i``, the R joint along :math:`v_R = s_R \times (B_i - M_i)` and the U/S
    axes, which pass through ``B_i``, not at all.  So, in closed form:

    * ``constraint_forces`` (..., 1, 6): the unit force through ``B_i`` along
      :math:`s_i \times v_R`, normal to both (Eq 5 second line, Eq 8: along the R axis);
    * ``constraint_couples`` (..., c, 6): the unit couple along :math:`s_R \times R u`, normal
      to every rotation axis of a PRU limb (Eq 5 first line: along ``s_{i,3} x s_{i,4}``);
      none for a PRS limb, whose rotation axes span all directions;
    * ``actuation`` (..., 6): the unit force through ``B_i`` normal to :math:`v_R` (reciprocal
      to the passive joints) and to the constraint force (Eqs 6, 9: along the link ``p_i``).

    Signs: forces along ``+s_R`` and along the link from ``M_i`` to ``B_i``; couples along
    ``s_R x (R u)``.  The tests check these against the SVD null space of the joint twists
    (:func:`null_space`).  At a singular configuration (link normal to its slider) the
    wrenches are NaN.  A head of joint chains: :func:`hkmu.head.mobility.limb_wrenches` (its
    ``actuation`` None for a limb without an actuator).
    """
    out: list[dict[str, np.ndarray | None]] = []
    chains = limb_joint_axes(machine, state) if chains is None else chains
    if not machine.classic:
        from hkmu.head.inverse import wrenches

        return [{"actuation": w.actuation, "constraint_forces": w.forces, "constraint_couples": w.couples}
                for w in wrenches(machine, chains)]
    assert isinstance(state, LimbState), "the closed-form class's state"
    for k, (limb, chain) in enumerate(zip(machine.limbs, chains, strict=True)):
        B = state.B[..., k, :]
        s, sR = chain.axes[..., 0, :], chain.axes[..., 1, :]
        v_R = cross(sR, B - chain.points[..., 1, :])  # velocity of B under the R joint (through M)
        fc = _oriented(unit_normal(s, v_R), limb.revolute_axis)
        a = _oriented(unit_normal(fc, v_R), state.link[..., k, :])
        couples = np.zeros(B.shape[:-1] + (0, 6))
        if limb.joints == "PRU":
            c = unit_normal(chain.axes[..., 2, :], chain.axes[..., 3, :])  # s_{i,3} x s_{i,4}
            couples = couple_wrench(c)[..., None, :]
        out.append({
            "actuation": force_wrench(a, B),
            "constraint_forces": force_wrench(fc, B)[..., None, :],
            "constraint_couples": couples,
        })
    return out
