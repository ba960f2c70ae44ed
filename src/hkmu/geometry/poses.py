"""Poses, joint axes and the serial module: what the closed-form and the joint-chain kinematics share.

The results of inverse kinematics (:class:`IKResult`), the one-DOF joints of a chain at a batch of
poses (:class:`JointAxes`, :func:`joint_twists`), the reachability reasons, and the serial module
(the gantries: displacements, worktable origin, joint axes and wrenches, ISO 841 sense).  Batched
over leading axes of poses.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from hkmu.core.linalg import unit_normal
from hkmu.core.screws import cross, force_wrench, rotation_xyz

# Reachability reasons, as bit flags so that a batch carries them in one int array (the joint
# types' own in hkmu.head.joints, the assembly's in hkmu.head.chains).
from hkmu.geometry.machine import Machine
from hkmu.head.chains import REASON_CLOSURE, Closure
from hkmu.head.chains import REASON_SINGULAR as REASON_HEAD_SINGULAR

if TYPE_CHECKING:
    from hkmu.geometry.kinematics import LimbState
    from hkmu.head.inverse import HeadState
from hkmu.head.joints import REASON_PRISMATIC, REASON_REVOLUTE, REASON_SPHERICAL, REASON_STROKE, REASON_UNIVERSAL

# Reachability reasons, as bit flags so that a batch carries them in one int array (the joint
# types' own in hkmu.head.joints, the assembly's in hkmu.head.chains).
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
    REASON_HEAD_SINGULAR: "near a singularity of the head (actuators' condition number above 1000)",
    REASON_PRISMATIC: "a passive prismatic joint outside its range",
}


def platform_rotation(psi, theta, phi=0.0) -> np.ndarray:
    """Platform orientation ``Rx(psi) Ry(theta) Rz(phi)`` (Eq A3), shape (..., 3, 3)."""
    return rotation_xyz(psi, theta, phi)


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


def stroke_margin(machine: Machine, d) -> np.ndarray:
    """Distance of each actuator value from the nearer end of its stroke, m (negative outside).

    Parameters
    ----------
    d : array_like, shape (..., n_actuators)
        d1..d5 in actuator order, m.

    Returns
    -------
    ndarray, shape (..., n_actuators)
    """
    s = machine.strokes
    d = np.asarray(d, float)
    return np.minimum(d - s[:, 0], s[:, 1] - d)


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
        ``universal_2``, ``spherical``; NaN where a limb has no such joint); for a head of joint
    chains ``deflections`` (per limb (..., n_i) one-DOF values from home, rad or m) and ``cones``
    (per limb, S joint index -> (...) cone angle, rad).
    """

    d: np.ndarray
    state: LimbState | HeadState
    reachable: np.ndarray
    reasons: np.ndarray
    joint_angles: dict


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
    out = np.empty(np.broadcast_shapes(chain.axes.shape, chain.points.shape)[:-1] + (6,))
    np.multiply(chain.axes, is_r, out=out[..., :3])
    out[..., 3:] = np.where(is_r, cross(chain.points, chain.axes), chain.axes * chain.sign[:, None])
    return out


def null_space(rows: np.ndarray, dim: int) -> np.ndarray:
    """Orthonormal basis (..., dim, 6) of the 6-vectors orthogonal to ``rows`` (..., k, 6), by SVD.

    With twists as rows this is the space of reciprocal wrenches (the plain dot product is
    the reciprocal product in the (omega, v) / (m, f) convention).
    """
    _, _, vh = np.linalg.svd(rows, full_matrices=True)
    return vh[..., -dim:, :]


def serial_wrenches(machine: Machine, d_serial) -> dict[str, np.ndarray]:
    r"""Driving and constraint wrenches of the serial module (Eqs 10-11), fixed frame.

    ``actuation`` (..., 2, 6): unit forces along each gantry direction through its guide
    point (Eq 10), in actuator order (d4, d5).  ``constraint_forces`` (..., 1, 6): the unit force along
    ``s_1 x s_2`` through the first guide point; ``constraint_couples`` (..., 3, 6): unit
    couples along x, y, z (Eq 11).  Both reciprocal to the gantry twists.
    """
    chain = serial_joint_axes(machine, d_serial)
    P1 = chain.points[..., 0, :]
    # a force through P1 is reciprocal to a prismatic twist (0, s) when it is normal to s
    f = unit_normal(chain.axes[..., 0, :], chain.axes[..., 1, :])
    force = force_wrench(f, P1)
    # pure moments are reciprocal to any prismatic twist: the constraint space holds all three
    batch = chain.axes.shape[:-2]
    couples = np.broadcast_to(np.concatenate([np.eye(3), np.zeros((3, 3))], axis=-1), batch + (3, 6))
    act = force_wrench(chain.axes, chain.points)
    act = act[..., np.argsort(machine.serial_chain), :]  # chain order -> actuator order
    return {"actuation": act, "constraint_forces": force[..., None, :], "constraint_couples": np.array(couples)}


@dataclass(frozen=True, eq=False)
class NominalFK:
    """Nominal forward kinematics of a batch of commands.

    Attributes
    ----------
    d : ndarray (N, 5)
        The commands, m (actuator order d1..d5).
    pose : ndarray (N, 5)
        ``(psi, theta, x0, y0, z0)`` of ``O'`` in the worktable frame, rad and m (NaN where
        the solve failed).
    phi : ndarray (N,)
        The parasitic rotation about the platform normal, rad.
    R, p : ndarray (N, 3, 3), (N, 3)
        Platform orientation and ``O'`` in the fixed frame.
    mismatch : ndarray (N,)
        Largest ``|d_i(pose) - d_i|`` of the parallel actuators left, m (NaN where a link
        cannot close).
    converged : ndarray of bool (N,)
        ``mismatch`` below the tolerance.
    iterations : int
    closure : hkmu.head.chains.Closure or None
        A head of joint chains: its closure at the solution (batch last), the state an inverse
        kinematics of ``pose`` would find (:func:`hkmu.head.inverse.ik_of_closure`); None for the
        closed-form class.
    """

    d: np.ndarray
    pose: np.ndarray
    phi: np.ndarray
    R: np.ndarray
    p: np.ndarray
    mismatch: np.ndarray
    converged: np.ndarray
    iterations: int
    closure: Closure | None = None
