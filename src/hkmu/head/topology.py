"""The head as data: limbs as chains of joints from the base to the platform.

A :class:`Head` holds its limbs (:class:`Limb`: the joints from the base, the body after the last
joint being the platform), which joint of each limb is driven, and the home pose the geometry is
given at.  The independent coordinates of every head are ``(z, psi, theta)`` of the platform;
``(x, y, phi)`` are its parasitic motion (checked when the file is loaded, see
:mod:`hkmu.head.mobility`).

Geometry convention (the machine file's ``[[head.limbs.joints]]``): every point and axis is given
at the *home pose* -- ``psi = theta = 0``, no parasitic motion, ``O'`` at height ``home_z0_m`` above
the worktable reference -- either in the fixed frame ``O-xyz`` (``frame = "base"``, the default) or
in the platform frame ``O'-uvw`` (``frame = "platform"``; at home it is ``O-xyz`` moved to ``O'``).
A limb's joints are listed from the base; the body after the last one is the platform (a limb
"fixed to the platform", like a Tricept's central tube, ends with the joint whose moving part is
bolted to it).  Each joint's values are measured from home: rotations from 0, a prismatic joint's
value is the distance along its axis from its ``point_m`` to the next joint's centre (or to ``O'``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np

from hkmu.head.joints import ACTUATED_TYPES, JOINT_TYPES, Joint, spherical_axes, unit


@dataclass(frozen=True, eq=False)
class Limb:
    """One limb of the head: its joints from the base to the platform.

    Attributes
    ----------
    name : str
        Used in error names (``dx_<name>_<frame>``).
    joints : tuple of Joint
    last_frame_x : ndarray (3,)
        Platform-frame vector whose part normal to the last one-DOF axis is the x axis of the last
        joint frame (the paper's rules leave it free).
    errors : tuple of tuple of str, or None
        Source-error components kept per local frame (one more frame than one-DOF joints), or
        ``None`` for the elimination rules.
    """

    name: str
    joints: tuple[Joint, ...]
    last_frame_x: np.ndarray
    errors: tuple[tuple[str, ...], ...] | None = None

    @property
    def letters(self) -> str:
        """The joint letters from the base, e.g. ``"UPS"``."""
        return "".join(j.type for j in self.joints)

    @property
    def kinds(self) -> str:
        """The one-DOF joints, ``"P"``/``"R"`` each, e.g. ``"RRPRRR"`` for a UPS limb."""
        return "".join(j.kinds for j in self.joints)

    @property
    def n_dof(self) -> int:
        return len(self.kinds)

    @cached_property
    def joint_of(self) -> np.ndarray:
        """For each one-DOF joint, the index of its joint in :attr:`joints`, (n_dof,)."""
        return np.repeat(np.arange(len(self.joints)), [j.dof for j in self.joints])

    @property
    def actuated_joint(self) -> int | None:
        """Index in :attr:`joints` of the driven joint, or ``None`` (a passive constraining limb)."""
        return next((k for k, j in enumerate(self.joints) if j.actuated), None)

    @property
    def actuated_dof(self) -> int | None:
        """Index of the driven one-DOF joint (its frame is ``actuated_dof + 1``), or ``None``."""
        k = self.actuated_joint
        return None if k is None else int(np.flatnonzero(self.joint_of == k)[0])

    @property
    def stroke(self) -> tuple[float, float]:
        """The actuated joint's range, m."""
        k = self.actuated_joint
        assert k is not None, f"limb {self.name} has no actuated joint"
        lo, hi = self.joints[k].limits
        return lo, hi

    @cached_property
    def home_axes(self) -> np.ndarray:
        """Directions of the one-DOF axes at home, fixed frame, (n_dof, 3)."""
        return np.concatenate([j.axes for j in self.joints], axis=0)

    @cached_property
    def home_points(self) -> np.ndarray:
        """A point of each one-DOF axis at home, fixed frame, m, (n_dof, 3)."""
        return np.repeat(np.array([j.point for j in self.joints]), [j.dof for j in self.joints], axis=0)

    @cached_property
    def q_home(self) -> np.ndarray:
        """One-DOF joint values at home, (n_dof,): 0 for rotations, the prismatic value (m)."""
        return np.concatenate([np.full(j.dof, j.value_home) for j in self.joints])

    @cached_property
    def home_twists(self) -> np.ndarray:
        """Unit joint twists ``(omega, v)`` at home, fixed frame, (n_dof, 6)."""
        is_r = np.array([c == "R" for c in self.kinds])[:, None]
        return np.concatenate([self.home_axes * is_r,
                               np.where(is_r, np.cross(self.home_points, self.home_axes), self.home_axes)], axis=-1)


@dataclass(frozen=True, eq=False)
class Head:
    """The parallel head: its limbs and the home pose their geometry is given at.

    Attributes
    ----------
    limbs : tuple of Limb
    home_z : float
        ``z`` of ``O'`` in the fixed frame at home, m (negative: the platform hangs below the base).
    couple_length : float
        m: the length that makes couple rows (rad) lengths in the ``lstsq`` closure.
    home_parasitic : ndarray (3,)
        ``(x, y, phi)`` of the platform at home (m, m, rad): zero for a head described in the
        ``[head]`` format (its geometry is given there), the loop closure's for a converted file.
    """

    limbs: tuple[Limb, ...]
    home_z: float
    couple_length: float
    home_parasitic: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @property
    def actuated_limbs(self) -> tuple[int, ...]:
        """Indices of the limbs with a driven joint, in limb order (actuators ``d1, d2, ...``)."""
        return tuple(k for k, lb in enumerate(self.limbs) if lb.actuated_joint is not None)

    @property
    def n_actuators(self) -> int:
        return len(self.actuated_limbs)

    @property
    def home_origin(self) -> np.ndarray:
        """``O'`` at home, fixed frame, m."""
        return np.array([self.home_parasitic[0], self.home_parasitic[1], self.home_z])

    @property
    def home_rotation(self) -> np.ndarray:
        """The platform's orientation at home, ``Rz(phi_home)``, (3, 3)."""
        c, s = np.cos(self.home_parasitic[2]), np.sin(self.home_parasitic[2])
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    @property
    def letters(self) -> str:
        """e.g. ``"PRU-PRU-PRS"``."""
        return "-".join(lb.letters for lb in self.limbs)


# ---------------------------------------------------------------------------------------
# Reading [head] and [[head.limbs]] of a machine file
# ---------------------------------------------------------------------------------------

U_NORMAL_COSINE = 1e-4
"""Largest cosine between the two axes of a U joint in a file (0.006 deg: the digits written); the
second axis is then made exactly normal to the first."""
JOINT_KEYS = {"type", "frame", "point_m", "axis", "axes", "actuated", "stroke_m", "limit_deg", "limits_deg", "cone_deg"}
LIMB_KEYS = {"name", "joints", "last_frame_x", "errors"}
HEAD_KEYS = {"home_z0_m", "couple_length_m", "limbs"}


def _limit(r: Any, key: str) -> float:
    return float(np.radians(r.number(key, positive=True, low=0, high=180, unit="deg")))


def _frame(r: Any) -> str:
    frame = r.string("frame", default="base")
    if frame not in ("base", "platform"):
        r.fail("frame", f"must be \"base\" or \"platform\" (the frame of point_m and the axes), got {frame!r}")
    return frame


def _raw_joint(r: Any, origin: np.ndarray) -> dict:
    """The fields of one joint as given (points moved to the fixed frame at home)."""
    jtype = r.string("type")
    if jtype not in JOINT_TYPES:
        r.fail("type", f"unknown joint type {jtype!r} (allowed: {', '.join(JOINT_TYPES)})")
    shift = origin if _frame(r) == "platform" else np.zeros(3)
    actuated = r.table.get("actuated", False)
    if not isinstance(actuated, bool):
        r.fail("actuated", f"must be true or false, got {actuated!r}")
    if actuated and jtype not in ACTUATED_TYPES:
        article = "an" if jtype in "RSU" else "a"  # the letters as read aloud: an R, an S, a P
        r.fail("actuated", f"{article} {jtype} joint cannot be actuated (actuated joints: {', '.join(ACTUATED_TYPES)})")
    out: dict = {"type": jtype, "actuated": actuated, "reader": r,
                 "point": r.vector("point_m") + shift if r.has("point_m") or jtype != "P" else None}
    allowed = {"P": {"axis", "stroke_m"}, "R": {"axis", "limit_deg"}, "U": {"axes", "limits_deg"},
               "S": {"axis", "cone_deg"}}[jtype] | {"type", "frame", "point_m", "actuated"}
    extra = sorted(set(r.table) - allowed)
    if extra:
        r.fail(extra[0], f"not a key of a {jtype} joint (allowed: {', '.join(sorted(allowed))})")
    if jtype == "P":
        out["axis"] = r.vector("axis", unit_length=True) if r.has("axis") else None
        out["limits"] = r.stroke("stroke_m")
    elif jtype == "R":
        out["axes"] = r.vector("axis", unit_length=True)[None]
        out["limits"] = (_limit(r, "limit_deg"),)
    elif jtype == "U":
        out["axes"], out["limits"] = _universal(r)
    else:
        out["last"] = r.vector("axis", unit_length=True) if r.has("axis") else None
        out["limits"] = (_limit(r, "cone_deg"),)
    return out


def _universal(r: Any) -> tuple[np.ndarray, tuple[float, float]]:
    axes = r.table.get("axes")
    if not isinstance(axes, list) or len(axes) != 2:
        r.fail("axes", f"must be [first_axis, second_axis], two directions (first on the base side), got {axes!r}")
    pair = [r.vector_value(f"axes[{k}]", axes[k], unit_length=True) for k in range(2)]
    if abs(pair[0] @ pair[1]) > U_NORMAL_COSINE:
        r.fail("axes", f"the two U axes must be normal to each other at home (cosine {pair[0] @ pair[1]:.3g}, "
                       f"at most {U_NORMAL_COSINE:g})")
    pair[1] = unit(pair[1] - (pair[1] @ pair[0]) * pair[0])  # normal to round-off: the file's digits
    lim = r.table.get("limits_deg")
    if isinstance(lim, (int, float)) and not isinstance(lim, bool):
        limits = (_limit(r, "limits_deg"),) * 2
    else:
        if not isinstance(lim, list) or len(lim) != 2:
            r.fail("limits_deg", f"must be a number or [first_axis, second_axis] in (0, 180] deg, got {lim!r}")
        vals = [r.number_value(f"limits_deg[{k}]", lim[k], positive=True, low=0, high=180, unit="deg")
                for k in range(2)]
        limits = (float(np.radians(vals[0])), float(np.radians(vals[1])))
    return np.stack(pair), limits


def _centre(raw: list[dict], k: int, origin: np.ndarray) -> np.ndarray:
    """The centre of joint ``k`` (``O'`` past the last joint)."""
    return origin if k >= len(raw) else raw[k]["point"]


def _complete_prismatic(raw: list[dict], k: int, origin: np.ndarray) -> Joint:
    j, r = raw[k], raw[k]["reader"]
    if j["point"] is None:
        if k == 0:
            r.fail("point_m", "missing: a P joint at the base needs the origin of its value")
        j["point"] = raw[k - 1]["point"]
    if raw[k + 1:] and raw[k + 1]["point"] is None:
        r.fail("point_m", "two P joints in a row need the second's point_m")
    nxt = _centre(raw, k + 1, origin)
    axis = j["axis"]
    if axis is None:
        span = nxt - j["point"]
        if np.linalg.norm(span) < 1e-9:
            r.fail("axis", "missing, and the next joint's centre coincides with point_m (give the axis)")
        axis = unit(span)
    lo, hi = j["limits"]
    return Joint(type="P", point=j["point"], axes=axis[None], actuated=j["actuated"], limits=(lo, hi),
                 value_home=float((nxt - j["point"]) @ axis))


def _stud(raw: list[dict], k: int, origin: np.ndarray) -> np.ndarray:
    """The link that carries an S joint's ball: from the nearest joint before it at another point,
    else towards the nearest one after it (or ``O'``)."""
    here = raw[k]["point"]
    before = [raw[i]["point"] for i in range(k - 1, -1, -1) if raw[i]["point"] is not None]
    after = [raw[i]["point"] for i in range(k + 1, len(raw)) if raw[i]["point"] is not None] + [origin]
    for others, sign in ((before, 1.0), (after, -1.0)):
        for other in others:
            if np.linalg.norm(here - other) > 1e-9:
                return sign * unit(here - other)
    raw[k]["reader"].fail("point_m", "an S joint needs a neighbour joint (or O') at another point")
    raise AssertionError("fail raises")  # for the type checker


def parse_limb(r: Any, index: int, origin: np.ndarray, limb_name: tuple[str, str], error_lists) -> Limb:
    """One ``[[head.limbs]]`` table (``r`` a :class:`hkmu.geometry.fields.FieldReader`)."""
    name = r.name("name", str(index + 1), *limb_name)
    tables = r.array_of_tables("joints")
    if not tables:
        r.fail("joints", "a limb needs at least one joint")
    raw = [_raw_joint(r.sub_at("joints", k, JOINT_KEYS), origin) for k in range(len(tables))]
    joints = []
    for k, j in enumerate(raw):
        if j["type"] == "P":
            joints.append(_complete_prismatic(raw, k, origin))
        elif j["type"] == "S":
            stud = _stud(raw, k, origin)
            last = j["last"]
            if last is not None and np.linalg.norm(np.cross(last, stud)) < 1e-6:
                j["reader"].fail("axis", "an S joint's axis must not be along its link (the split would be singular)")
            joints.append(Joint(type="S", point=j["point"], axes=spherical_axes(stud, last), actuated=False,
                                limits=j["limits"], stud=stud))
        else:
            joints.append(Joint(type=j["type"], point=j["point"], axes=j["axes"], actuated=j["actuated"],
                                limits=j["limits"]))
    actuated = [k for k, j in enumerate(joints) if j.actuated]
    if len(actuated) > 1:
        r.fail(f"joints[{actuated[1]}].actuated", f"limb {name} has {len(actuated)} actuated joints "
                                                 f"(joints {actuated[0]} and {actuated[1]}); a limb drives at most one")
    n_dof = sum(j.dof for j in joints)
    if n_dof > 6:
        r.fail("joints", f"limb {name} has {n_dof} one-DOF joints ({''.join(j.type for j in joints)}); at most 6")
    last_axis = joints[-1].axes[-1]
    default_x = np.array([1.0, 0.0, 0.0]) if np.linalg.norm(np.cross(last_axis, [1.0, 0, 0])) > 1e-6 \
        else np.array([0.0, 1.0, 0.0])
    last_x = r.vector("last_frame_x", default=default_x.tolist(), unit_length=True)
    if np.linalg.norm(np.cross(last_x, last_axis)) < 1e-6:
        r.fail("last_frame_x", "must not be parallel to the limb's last joint axis")
    return Limb(name=name, joints=tuple(joints), last_frame_x=last_x,
                errors=error_lists(r, "errors", n_dof + 1))


def mean_platform_radius(limbs: tuple[Limb, ...], origin: np.ndarray) -> float:
    """Mean distance from ``O'`` of the centres of the joints that carry the platform (the last joints
    that are not prismatic) at home: the platform radius, the default couple length, m."""
    radii = [np.linalg.norm(lb.joints[-1].point - origin) for lb in limbs if lb.joints[-1].type != "P"]
    positive = [x for x in radii if x > 1e-9]
    return float(np.mean(positive)) if positive else 1.0
