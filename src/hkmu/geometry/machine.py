"""A machine as data: the :class:`Machine` dataclass, its parts, and what depends on its geometry.

Machine description: the TOML machine file, its validation, and the :class:`Machine` dataclass.

The class of machines covered: a parallel module of three limbs, each "actuated slider
(P), revolute joint (R), then a universal (U) or spherical (S) joint at the platform",
with a link of fixed length between the R and the U/S joint (2PRU-PRS and 3PRS spindle
heads), over a serial module of two horizontal prismatic axes that carry the worktable
(XY sliding gantries).  The independent coordinates of the parallel module are
``(z, psi, theta)``; ``(x, y, phi)`` are its parasitic motion.

Frames and conventions (see the README, "Conventions"):

* ``O-xyz`` is fixed to the base, ``z`` normal to the base plane and pointing **up**
  (away from the worktable); the platform hangs below the base, so its ``z`` is negative.
* ``O'-uvw`` is fixed to the platform; its orientation is
  ``R = Rx(psi) Ry(theta) Rz(phi)`` (Eq A3).
* ``P-x0y0z0`` is fixed to the worktable, parallel to ``O-xyz`` at every pose; at zero
  gantry displacement ``P`` lies ``base_height_m`` straight below ``O`` (the constant
  0.85 of Eq 2).
* Serial axes follow ISO 841: ``+d`` moves the tool in ``+direction`` relative to the
  workpiece, so the worktable itself moves by ``-d * direction``.  This is the reading
  under which Eq (1) ``d4 = y0 + r_b sin(theta) sin(psi)``, ``d5 = x0`` holds.

Units: every length in metres, every angle in the file in degrees (SI rad inside).
Field names carry their unit (``_m``, ``_deg``).
"""

from __future__ import annotations

import functools
import math
import pickle
import threading
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hkmu.core.exceptions import HkmuError
from hkmu.head import Head

COMPONENTS = ("x", "y", "z", "psi", "theta", "phi")
"""Components of a source error in the paper's order (Eq 12): position, then orientation."""

GEOMETRY_FIELDS = ("limbs", "serial_axes", "serial_chain", "serial_last_frame_x", "serial_errors", "base_height",
                   "spindle_axis", "tool_offset", "joint_limits", "head")
"""The fields of :class:`Machine` that its kinematics and error lists depend on: all but the name,
source, notes, tolerances and the parsed file (``head`` enters the key as its table of the file:
a head converted from ``[[limbs]]`` follows from the fields before it)."""


class MachineFileError(HkmuError, ValueError):
    """A machine (or tolerance) file that cannot be used; the message is one line.

    Attributes
    ----------
    source : str
        The file (or ``"<dict>"``).
    field : str
        Dotted path of the offending field, e.g. ``"limbs[2].link_length_m"``.
    """

    def __init__(self, source: str, *parts: str):
        """``source``, then the field and what is allowed, or only what is wrong for the whole file."""
        super().__init__(source, *parts)


@dataclass(frozen=True, eq=False)
class Limb:
    """One limb of the parallel module (all vectors unit length unless they are points).

    Attributes
    ----------
    name : str
        Limb number as used in error names (``dx_<name>_<frame>``).
    joints : str
        ``"PRU"`` or ``"PRS"``; the first joint (P) is the actuated one.
    base_point : ndarray (3,)
        ``A_i``, start of the slider axis, m, fixed frame.
    slider_axis : ndarray (3,)
        Direction of ``+d_i`` (carriage displacement ``M_i = A_i + d_i s``), fixed frame.
    revolute_axis : ndarray (3,)
        Axis of the R joint at ``M_i`` (constant in the fixed frame: the carriage only
        translates); also the first U axis.
    platform_point : ndarray (3,)
        ``B_i``, centre of the U/S joint, m, platform frame.
    platform_axis : ndarray (3,)
        Platform-fixed joint axis at ``B_i``: the second U axis, or the third of the three
        axes an S joint is split into (platform frame).
    last_frame_x : ndarray (3,)
        Platform-frame vector whose part normal to the last joint axis is the ``x`` axis
        of the last joint frame (the rules of Sec 2.2 leave it free).
    link_length : float
        ``a``, distance ``M_i B_i``, m.
    stroke : tuple of float
        Allowed ``d_i`` range, m.
    errors : tuple of tuple of str or None
        Source-error components kept per local frame (the paper's lists, Eqs 13-14), or
        ``None`` to use the elimination rules of Sec 2.2.
    """

    name: str
    joints: str
    base_point: np.ndarray
    slider_axis: np.ndarray
    revolute_axis: np.ndarray
    platform_point: np.ndarray
    platform_axis: np.ndarray
    last_frame_x: np.ndarray
    link_length: float
    stroke: tuple[float, float]
    errors: tuple[tuple[str, ...], ...] | None = None

    @property
    def n_joints(self) -> int:
        """Number of one-DOF joints (U = 2 R, S = 3 R): 4 for PRU, 5 for PRS."""
        return 4 if self.joints == "PRU" else 5


@dataclass(frozen=True, eq=False)
class SerialAxis:
    """One prismatic axis of the serial module (a sliding gantry).

    Attributes
    ----------
    name : str
        Actuator name, e.g. ``"d4"``.
    direction : ndarray (3,)
        Unit direction of tool motion relative to the workpiece for ``+d`` (ISO 841);
        the worktable moves by ``-d * direction``.  Fixed frame, horizontal.
    point : ndarray (3,)
        A point of the axis line at zero displacement, m, fixed frame (``P1`` for the
        first axis: the centre of the gantry).
    stroke : tuple of float
        Allowed ``d`` range, m.
    """

    name: str
    direction: np.ndarray
    point: np.ndarray
    stroke: tuple[float, float]


@dataclass(frozen=True, eq=False)
class JointLimits:
    """Joint deflection limits, rad, each measured from the home pose (psi = theta = 0).

    ``revolute``: rotation of the link about the R axis; ``universal``: the two U
    rotations (first axis, second axis); ``spherical``: cone angle between the link
    direction seen from the platform and its home direction.
    """

    revolute: float
    universal: tuple[float, float]
    spherical: float


@dataclass(frozen=True, eq=False)
class Tolerances:
    """Tolerances (full width, the paper's ``tol``; the standard deviation is tol/6).

    ``position`` (m) and ``angle`` (rad) are the defaults by kind for the source errors
    of each module; ``zero_offset`` (m) for the actuators; ``overrides`` by error name in
    SI units (m or rad).
    """

    position: dict[str, float]
    angle: dict[str, float]
    zero_offset: float
    overrides: dict[str, float] = field(default_factory=dict)
    sigma_fraction: float = 1.0 / 6.0
    source: str = ""


@dataclass(frozen=True)
class PostTable:
    """How ``hkmu post`` writes programs for a machine (the ``[post]`` table).

    ``names``: the G-code words of the actuators d1..d5; ``decimals``: digits after the point of
    their values in mm; ``max_speed_m_per_min``: per actuator, or ``None`` for no limit.
    """

    names: tuple[str, ...] = ("U", "V", "W", "Y", "X")
    decimals: int = 4
    max_speed_m_per_min: tuple[float, ...] | None = None


@dataclass(frozen=True, eq=False)
class Machine:
    """A hybrid kinematic machining unit: parallel head over an XY serial module.

    Build it with :func:`load_machine`.  Lengths in m, angles in rad.
    """

    name: str
    source: str
    limbs: tuple[Limb, ...]
    serial_axes: tuple[SerialAxis, ...]
    serial_chain: tuple[int, ...]
    serial_last_frame_x: np.ndarray
    serial_errors: tuple[tuple[str, ...], ...] | None
    base_height: float
    spindle_axis: np.ndarray
    tool_offset: float
    joint_limits: JointLimits | None
    tolerances: Tolerances
    notes: str = ""
    raw: dict = field(default_factory=dict, repr=False)
    head: Head = field(default=None, repr=False)  # type: ignore[assignment]  # set by machine_from_dict
    study: StudyGrids | None = None
    post: PostTable = field(default_factory=PostTable)

    @functools.cached_property
    def geometry_key(self) -> bytes:
        """The fields of :data:`GEOMETRY_FIELDS` as bytes: machines with equal keys have the same
        kinematics, joint limits and error lists (they may differ in name, source, notes and
        tolerances).  The key of :func:`cached_per_geometry`."""
        values = tuple(self.raw.get("head") if f == "head" else getattr(self, f) for f in GEOMETRY_FIELDS)
        return pickle.dumps(values, protocol=pickle.HIGHEST_PROTOCOL)

    @property
    def classic(self) -> bool:
        """Whether the head is of the closed-form class (read from ``[[limbs]]``: P-R-U / P-R-S limbs);
        the others are solved from their joint chains (:mod:`hkmu.head`)."""
        return bool(self.limbs)

    @property
    def limits(self) -> JointLimits:
        """The joint limits of the closed-form class (``[joint_limits]``); a head of joint chains has
        its limits on its joints."""
        assert self.joint_limits is not None, "a head of joint chains has no [joint_limits]"
        return self.joint_limits

    @property
    def n_head_actuators(self) -> int:
        """Actuators of the head (``d1 .. d<n>``); the serial module's follow."""
        return self.head.n_actuators

    @property
    def actuator_names(self) -> tuple[str, ...]:
        """``d1 .. d5``: the head's actuated joints in limb order, then the serial axes in the file's order."""
        return tuple(f"d{i + 1}" for i in range(self.head.n_actuators)) + tuple(a.name for a in self.serial_axes)

    @property
    def chain_names(self) -> tuple[str, ...]:
        """Names of the chains in error names: the limbs', then the serial module's (``"4"`` after three limbs)."""
        return tuple(lb.name for lb in self.head.limbs) + (str(len(self.head.limbs) + 1),)

    @property
    def serial_chain_axes(self) -> tuple[SerialAxis, ...]:
        """The serial axes in chain order, from the base to the worktable (frames 1, 2 of limb 4)."""
        return tuple(self.serial_axes[k] for k in self.serial_chain)

    @property
    def strokes(self) -> np.ndarray:
        """Actuator ranges, shape (5, 2), m, in the order of :attr:`actuator_names`."""
        head = [self.head.limbs[k].stroke for k in self.head.actuated_limbs]
        return np.array(head + [a.stroke for a in self.serial_axes])

    @property
    def home_table_origin(self) -> np.ndarray:
        """Worktable origin ``P`` at zero gantry displacement, fixed frame, m."""
        return np.array([0.0, 0.0, -self.base_height])

    def reference_dimensions(self) -> dict[str, float] | None:
        """``{"r_a", "r_b", "a"}`` when the layout is the paper's 2PRU-PRS, else ``None``.

        The paper's layout: ``A = (0, +-r_a, 0), (r_a, 0, 0)``, ``B`` likewise with
        ``r_b`` in the platform frame, vertical sliders, R axes along x, x, y, U axes
        along the platform's v axis, equal links.  The closed forms (Eqs 1-2, A5) hold
        only for it.
        """
        if len(self.limbs) != 3 or tuple(lb.joints for lb in self.limbs) != ("PRU", "PRU", "PRS"):
            return None
        l1, l2, l3 = self.limbs
        r_a, r_b, a = l1.base_point[1], l1.platform_point[1], l1.link_length
        ex, ey, ez = np.eye(3)
        expected = [
            (l1.base_point, [0, r_a, 0]), (l2.base_point, [0, -r_a, 0]), (l3.base_point, [r_a, 0, 0]),
            (l1.platform_point, [0, r_b, 0]), (l2.platform_point, [0, -r_b, 0]),
            (l3.platform_point, [r_b, 0, 0]),
            (l1.revolute_axis, ex), (l2.revolute_axis, ex), (l3.revolute_axis, ey),
            (l1.platform_axis, ey), (l2.platform_axis, ey),
            (l1.slider_axis, -ez), (l2.slider_axis, -ez), (l3.slider_axis, -ez),
        ]
        ok = all(np.allclose(u, np.asarray(v, float), atol=1e-12) for u, v in expected)
        ok = ok and bool(np.isclose(l2.link_length, a) and np.isclose(l3.link_length, a)) and r_a > 0 and r_b > 0
        return {"r_a": float(r_a), "r_b": float(r_b), "a": float(a)} if ok else None

    def head_dict(self) -> dict[str, Any]:
        """The head as joint chains at the home pose (fixed frame; m, deg), the topology and its
        closure: what ``hkmu info`` shows for every head."""
        from hkmu.head.mobility import released_couples

        head = self.head
        limbs = []
        for lb in head.limbs:
            joints = []
            for j in lb.joints:
                d: dict[str, Any] = {"type": j.type, "point_m": j.point.tolist(), "axes": j.axes.tolist(),
                                     "actuated": j.actuated}
                if j.type == "P":
                    d |= {"stroke_m": list(j.limits), "value_at_home_m": j.value_home}
                else:
                    d["limits_deg"] = [math.degrees(x) for x in j.limits]
                joints.append(d)
            limbs.append({"name": lb.name, "joints": "".join(j.type for j in lb.joints), "chain": joints,
                          "actuator": (self.actuator_names[head.actuated_limbs.index(k)]
                                       if (k := head.limbs.index(lb)) in head.actuated_limbs else None)})
        released = released_couples(head)
        return {"topology": head.letters, "home_z0_m": head.home_z + self.base_height,
                "couple_length_m": head.couple_length, "closed_form": self.classic, "limbs": limbs,
                "paper_closure_releases": [f"U cross-pin of limb {head.limbs[k].name}" for k in released]}

    def to_dict(self) -> dict[str, Any]:
        """The machine's parameters by the names of the machine file (lengths in m, angles in deg)."""
        if not self.classic:
            return self._head_machine_dict()
        limbs = []
        for lb in self.limbs:
            d = {
                "name": lb.name,
                "joints": lb.joints,
                "base_point_m": lb.base_point.tolist(),
                "slider_axis": lb.slider_axis.tolist(),
                "revolute_axis": lb.revolute_axis.tolist(),
                "platform_point_m": lb.platform_point.tolist(),
                "platform_axis": lb.platform_axis.tolist(),
                "last_frame_x": lb.last_frame_x.tolist(),
                "link_length_m": lb.link_length,
                "stroke_m": list(lb.stroke),
            }
            if lb.errors is not None:
                d["errors"] = [" ".join(c) for c in lb.errors]
            limbs.append(d)
        serial = {
            "base_height_m": self.base_height,
            "chain_order": [a.name for a in self.serial_chain_axes],
            "last_frame_x": self.serial_last_frame_x.tolist(),
            "axes": [
                {"name": a.name, "direction": a.direction.tolist(), "point_m": a.point.tolist(),
                 "stroke_m": list(a.stroke)}
                for a in self.serial_axes
            ],
        }
        if self.serial_errors is not None:
            serial["errors"] = [" ".join(c) for c in self.serial_errors]
        tol = self.tolerances
        out = {
            "machine": {"name": self.name, "source": self.source},
            "platform": {"spindle_axis": self.spindle_axis.tolist(), "tool_offset_m": self.tool_offset},
            "limbs": limbs,
            "joint_limits": {
                "revolute_deg": math.degrees(self.limits.revolute),
                "universal_deg": [math.degrees(v) for v in self.limits.universal],
                "spherical_deg": math.degrees(self.limits.spherical),
            },
            "serial": serial,
            "tolerances": {
                "position_m": dict(tol.position),
                "angle_deg": {k: math.degrees(v) for k, v in tol.angle.items()},
                "zero_offset_m": tol.zero_offset,
                "sigma_fraction": tol.sigma_fraction,
                "errors": {k: (math.degrees(v) if is_angle_error(k) else v) for k, v in tol.overrides.items()},
            },
        }
        dims = self.reference_dimensions()
        if dims is not None:
            out["derived"] = {"r_a_m": dims["r_a"], "r_b_m": dims["r_b"], "a_m": dims["a"]}
        out["head"] = self.head_dict()
        return out

    def _serial_and_tolerances(self) -> dict[str, Any]:
        serial = {
            "base_height_m": self.base_height,
            "chain_order": [a.name for a in self.serial_chain_axes],
            "last_frame_x": self.serial_last_frame_x.tolist(),
            "axes": [{"name": a.name, "direction": a.direction.tolist(), "point_m": a.point.tolist(),
                      "stroke_m": list(a.stroke)} for a in self.serial_axes],
        }
        tol = self.tolerances
        return {"serial": serial, "tolerances": {
            "position_m": dict(tol.position), "angle_deg": {k: math.degrees(v) for k, v in tol.angle.items()},
            "zero_offset_m": tol.zero_offset, "sigma_fraction": tol.sigma_fraction,
            "errors": {k: (math.degrees(v) if is_angle_error(k) else v) for k, v in tol.overrides.items()}}}

    def _head_machine_dict(self) -> dict[str, Any]:
        """:meth:`to_dict` of a machine whose head is given as ``[head]``."""
        return {"machine": {"name": self.name, "source": self.source},
                "platform": {"spindle_axis": self.spindle_axis.tolist(), "tool_offset_m": self.tool_offset},
                "head": self.head_dict(), **self._serial_and_tolerances()}


# ---------------------------------------------------------------------------------------
# Loading and validation
# ---------------------------------------------------------------------------------------


def is_angle_error(name: str) -> bool:
    """Whether an error name is an orientation error (its tolerance is an angle)."""
    return name.startswith(("dpsi", "dtheta", "dphi"))


@dataclass(frozen=True, eq=False)
class StudyGrids:
    """The grids a machine's study uses (the ``[study]`` table; angles rad, lengths m).

    ``orientation``: ``psi``, ``theta`` ``(min, max)`` on ``n`` x ``n`` points at the heights
    ``z0`` (x0 = y0 = 0); ``position``: ``x0``, ``y0`` ``(min, max)`` on ``n`` x ``n`` points at the
    orientation ``(psi, theta)`` and the heights ``z0``; ``typical_pose``: ``(psi, theta, x0, y0, z0)``.
    """

    orientation: dict
    position: dict
    typical_pose: np.ndarray


def cached_per_geometry(maxsize: int) -> Callable:
    """Decorator: cache ``f(machine, *args)`` by ``(machine.geometry_key, args)``, least recently used
    first out, for functions of a machine's geometry only (the home reference, the start table of the
    forward kinematics, the elimination rules' components).  Machines that differ only in name,
    source or tolerances (every load of one file; the variants of a tolerance study) share one
    result.  Thread-safe; a call that raises is not cached.  ``f.cache_clear()`` empties it."""

    def decorate(f: Callable) -> Callable:
        cache: OrderedDict = OrderedDict()
        lock = threading.Lock()

        @functools.wraps(f)
        def cached(machine: Machine, *args):
            key = (machine.geometry_key, args)
            with lock:
                if key in cache:
                    cache.move_to_end(key)
                    return cache[key]
            value = f(machine, *args)
            with lock:
                cache[key] = value
                while len(cache) > maxsize:
                    cache.popitem(last=False)
            return value

        cached.cache_clear = cache.clear  # type: ignore[attr-defined]
        return cached

    return decorate
