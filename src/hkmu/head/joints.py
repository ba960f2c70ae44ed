"""Joint types of a limb: P, R, U and S, each one small unit.

A joint of the machine file becomes one or more *one-DOF joints* (a U is two revolute axes, an S
three, Sec 2.1 of the paper), each a screw ``(omega, v)`` in the fixed frame at the home pose.
What differs between the types lives here and nowhere else:

* ``kinds``: the one-DOF decomposition (``"P"``, ``"R"``, ``"RR"``, ``"RRR"``);
* ``split_axes``: the directions of those one-DOF axes at home (the paper's local frames sit on
  them, so they fix what each source error means);
* ``limit_exceeded``: which joint limit a configuration breaks (the reachability reason);
* ``cross_pin``: the couple a U transmits about the normal of its two axes, the constraint the
  ``paper`` closure may release (a virtual third rotation, the U becomes an S).

Adding a type (a cylindrical C = R + P on one axis, an actuated R) is one more class here and
one more entry of :data:`JOINT_TYPES`.

Units: m and rad inside; the machine file gives limits in degrees (``limit_deg``,
``limits_deg``, ``cone_deg``) and prismatic values in m (``stroke_m``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

REASON_STROKE = 2
"""Reachability bits (:mod:`hkmu.geometry.kinematics`), one per limit kind: an actuated joint outside its stroke;"""
REASON_REVOLUTE = 4
REASON_UNIVERSAL = 8
REASON_SPHERICAL = 16
REASON_PRISMATIC = 8192
"""A passive prismatic joint outside its range."""


@dataclass(frozen=True, eq=False)
class Joint:
    """One joint of a limb, at the home pose, in the fixed frame ``O-xyz``.

    Attributes
    ----------
    type : str
        ``"P"``, ``"R"``, ``"U"`` or ``"S"``.
    point : ndarray (3,)
        The joint's centre (R: a point of its axis; U, S: the centre; P: the origin of its value), m.
    axes : ndarray (k, 3)
        Unit directions of its one-DOF axes at home (P, R: 1; U: 2, first on the base side; S: 3).
    actuated : bool
        The driven joint of its limb (at most one per limb).
    limits : tuple of float
        P: ``(min, max)`` of its value, m; R: ``(deflection,)``; U: ``(first, second)``;
        S: ``(cone,)``; rad, each from the home pose.
    value_home : float
        P: its value at home (m): the distance along its axis from ``point`` to the next joint's
        centre (or ``O'``); 0 for the others.
    stud : ndarray (3,)
        S: the direction whose tilt the cone limit bounds (the link that carries the ball), unit;
        zeros for the others.
    """

    type: str
    point: np.ndarray
    axes: np.ndarray
    actuated: bool
    limits: tuple[float, ...]
    value_home: float = 0.0
    stud: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @property
    def kinds(self) -> str:
        return JOINT_TYPES[self.type].kinds

    @property
    def dof(self) -> int:
        return len(self.kinds)


class JointType:
    """What one joint type contributes; subclasses set ``letter``, ``kinds`` and ``reason``."""

    letter = ""
    kinds = ""
    reason = 0
    name = ""

    @staticmethod
    def cross_pin(joint: Joint) -> np.ndarray | None:
        """Unit direction of the couple the joint transmits about the normal of its axes, or None."""
        return None

    @staticmethod
    def limit_exceeded(joint: Joint, q: np.ndarray, cone: np.ndarray | None) -> np.ndarray:
        """Whether the deflections ``q`` (..., dof) (rad; P: the value, m) break the joint's
        limits; ``cone`` (...) is the S joint's cone angle.  Shape (...)."""
        raise NotImplementedError


class Prismatic(JointType):
    letter, kinds, reason, name = "P", "P", REASON_PRISMATIC, "P"

    @staticmethod
    def limit_exceeded(joint: Joint, q: np.ndarray, cone: np.ndarray | None) -> np.ndarray:
        lo, hi = joint.limits
        return (q[..., 0] < lo - 1e-12) | (q[..., 0] > hi + 1e-12)


class Revolute(JointType):
    letter, kinds, reason, name = "R", "R", REASON_REVOLUTE, "R"

    @staticmethod
    def limit_exceeded(joint: Joint, q: np.ndarray, cone: np.ndarray | None) -> np.ndarray:
        return np.abs(q[..., 0]) > joint.limits[0] + 1e-12


class Universal(JointType):
    letter, kinds, reason, name = "U", "RR", REASON_UNIVERSAL, "U"

    @staticmethod
    def cross_pin(joint: Joint) -> np.ndarray | None:
        n = np.cross(joint.axes[0], joint.axes[1])
        return n / np.linalg.norm(n)

    @staticmethod
    def limit_exceeded(joint: Joint, q: np.ndarray, cone: np.ndarray | None) -> np.ndarray:
        return (np.abs(q[..., 0]) > joint.limits[0] + 1e-12) | (np.abs(q[..., 1]) > joint.limits[1] + 1e-12)


class Spherical(JointType):
    letter, kinds, reason, name = "S", "RRR", REASON_SPHERICAL, "S"

    @staticmethod
    def limit_exceeded(joint: Joint, q: np.ndarray, cone: np.ndarray | None) -> np.ndarray:
        assert cone is not None, "an S joint's limit is its cone angle"
        return np.nan_to_num(cone, nan=0.0) > joint.limits[0] + 1e-12


JOINT_TYPES: dict[str, type[JointType]] = {t.letter: t for t in (Prismatic, Revolute, Universal, Spherical)}
"""The joint types by their letter in the machine file."""
ACTUATED_TYPES = ("P",)
"""Types that may carry ``actuated = true`` (the actuator value of a P is its value, m)."""


def unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _normal_to(v: np.ndarray) -> np.ndarray:
    """A unit vector normal to ``v``: the fixed frame's y axis (else x) made normal to it."""
    ref = np.array([0.0, 1.0, 0.0]) if abs(v[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    return unit(ref - (ref @ v) * v)


def spherical_axes(stud: np.ndarray, last: np.ndarray | None) -> np.ndarray:
    """The three axes an S joint is split into at home, (3, 3): along the stud (the link), then
    normal to the stud and the last axis, then the last axis (the side away from the stud:
    ``last`` from the file, default a direction normal to the stud).  The paper's PRS split:
    link, ``(R u) x p``, ``R u``."""
    a3 = _normal_to(stud) if last is None else last
    return np.stack([stud, unit(np.cross(a3, stud)), a3])
