"""Machine files: reading, validating and checking a TOML machine file (and tolerance files).

Every field is checked where it is read and refused with one line naming the file, the field and
what is allowed (:class:`hkmu.geometry.machine.MachineFileError`); the head is then checked as a
whole (a 1T2R head that assembles near home, :func:`hkmu.head.mobility.check_head`) and a file of
``[[limbs]]`` is converted to joint chains (:mod:`hkmu.head.classic`).  The shipped machines are
found by name (:func:`shipped_machines`).
"""

from __future__ import annotations

import json
import math
import os
import re
import stat
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from hkmu.core.limits import MAX_COORDINATE_M
from hkmu.geometry.fields import FieldReader, float_or_none, shown
from hkmu.geometry.machine import (
    COMPONENTS,
    JointLimits,
    Limb,
    Machine,
    MachineFileError,
    PostTable,
    SerialAxis,
    StudyGrids,
    Tolerances,
    cached_per_geometry,
    is_angle_error,
)
from hkmu.head import Head

SUPPORTED_JOINTS = ("PRU", "PRS")
JOINT_LETTERS = "PRUS"
REFERENCE_MACHINE = "hkmu_2pru_prs_xy.toml"
MAX_FILE_BYTES = 1 << 20
"""Largest machine or tolerance file read (1 MiB; the shipped machine file has 7 kB)."""
MAX_TOLERANCE = {"m": 1e-2, "deg": 5.0}
"""Largest tolerance (full width) of one error: 10 mm for positions and zero offsets, 5 deg for
orientations.  The error model is first order: tolerances are small against the machine."""


def _parse_error_lists(r: FieldReader, key: str, n_frames: int) -> tuple[tuple[str, ...], ...] | None:
    """Per-frame lists of kept components; at least one component in the chain (the model needs one)."""
    if not r.has(key):
        return None
    v = r.table[key]
    if not isinstance(v, list) or not all(isinstance(s, str) for s in v):
        r.fail(key, "must be a list of strings, one per local frame, e.g. \"x z psi\"")
    if len(v) != n_frames:
        r.fail(key, f"must list {n_frames} frames (one string each), got {len(v)}")
    out = []
    for k, s in enumerate(v):
        comps = tuple(s.split())
        bad = [c for c in comps if c not in COMPONENTS]
        if bad:
            r.fail(f"{key}[{k}]", f"unknown component {shown(bad[0])} (allowed: {' '.join(COMPONENTS)})")
        if len(set(comps)) != len(comps):
            r.fail(f"{key}[{k}]", f"repeated component in {shown(s)}")
        out.append(tuple(c for c in COMPONENTS if c in comps))
    if not any(out):
        r.fail(key, "every frame is empty: keep at least one error component in the chain "
                    "(omit the key to use the elimination rules)")
    return tuple(out)


_LIMB_KEYS = {"name", "joints", "base_point_m", "slider_axis", "revolute_axis", "platform_point_m",
              "platform_axis", "last_frame_x", "link_length_m", "stroke_m", "errors"}
_LIMB_NAME = (r"[A-Za-z0-9]{1,16}", "1 to 16 letters and digits (it is part of error names)")
_AXIS_NAME = (r"[A-Za-z][A-Za-z0-9_]{0,15}", "a letter then up to 15 letters, digits or _ (an actuator name)")


def _parse_joints(r: FieldReader) -> str:
    joints = r.string("joints")
    bad = [c for c in joints if c not in JOINT_LETTERS]
    if bad:
        r.fail("joints", f"unknown joint letter {shown(bad[0])} in {shown(joints)} (allowed letters: P, R, U, S)")
    if joints not in SUPPORTED_JOINTS:
        r.fail("joints", f"joint sequence {shown(joints)} is not supported (supported: {', '.join(SUPPORTED_JOINTS)})")
    return joints


def _parse_limb(source: str, table: Any, index: int) -> Limb:
    r = FieldReader(source, table, f"limbs[{index}]", _LIMB_KEYS)
    name = r.name("name", str(index + 1), *_LIMB_NAME)
    joints = _parse_joints(r)
    slider = r.vector("slider_axis", unit_length=True)
    rev = r.vector("revolute_axis", unit_length=True)
    if abs(slider @ rev) > 1e-9:
        r.fail("revolute_axis", f"must be normal to slider_axis (cosine {slider @ rev:.3g}): the class of "
                                "limbs needs the R axis normal to the slider")
    paxis = r.vector("platform_axis", unit_length=True)
    if joints == "PRU" and abs(paxis @ rev) > 1e-9:
        r.fail("platform_axis", "second U axis must be normal to the first (revolute_axis) at the home pose")
    last_x = r.vector("last_frame_x", default=[1.0, 0.0, 0.0], unit_length=True)
    if np.linalg.norm(np.cross(last_x, paxis)) < 1e-6:
        r.fail("last_frame_x", "must not be parallel to platform_axis")
    limb = Limb(
        name=name,
        joints=joints,
        base_point=r.vector("base_point_m"),
        slider_axis=slider,
        revolute_axis=rev,
        platform_point=r.vector("platform_point_m"),
        platform_axis=paxis,
        last_frame_x=last_x,
        link_length=r.length("link_length_m"),
        stroke=r.stroke("stroke_m"),
        errors=None,
    )
    errors = _parse_error_lists(r, "errors", limb.n_joints + 1)
    return Limb(**{**limb.__dict__, "errors": errors})


def _parse_limbs(source: str, top: FieldReader) -> tuple[Limb, ...]:
    limbs_t = top.array_of_tables("limbs")
    if len(limbs_t) != 3:
        top.fail("limbs", f"the parallel module must have exactly 3 limbs (z, psi, theta), got {len(limbs_t)}")
    limbs = tuple(_parse_limb(source, t, k) for k, t in enumerate(limbs_t))
    names = [lb.name for lb in limbs]
    serial_name = str(len(limbs) + 1)  # Machine.chain_names: the serial module's errors are dx_4_<frame>
    if len(set(names)) != len(names) or serial_name in names:
        top.fail("limbs", f"limb names must differ from each other and from the serial module's {serial_name!r} "
                          f"(error names are dx_<name>_<frame>), got {names}")
    for key, pts in (("base_point_m", [lb.base_point for lb in limbs]),
                     ("platform_point_m", [lb.platform_point for lb in limbs])):
        if np.linalg.norm(np.cross(pts[1] - pts[0], pts[2] - pts[0])) < 1e-9:
            top.fail(f"limbs[*].{key}", "the three points must not be collinear (they span the base / platform)")
    return limbs


def _parse_axis(source: str, table: Any, k: int) -> SerialAxis:
    a = FieldReader(source, table, f"serial.axes[{k}]", {"name", "direction", "point_m", "stroke_m"})
    name = a.name("name", f"d{4 + k}", *_AXIS_NAME)
    direction = a.vector("direction", unit_length=True)
    if abs(direction[2]) > 1e-9:
        a.fail("direction", f"must be horizontal (z component 0), got {direction.tolist()}")
    return SerialAxis(name=name, direction=direction, point=a.vector("point_m"), stroke=a.stroke("stroke_m"))


def _parse_chain_order(s: FieldReader, names: list[str]) -> tuple[int, ...]:
    order = s.table.get("chain_order", names)
    if (not isinstance(order, list) or not all(isinstance(n, str) for n in order)
            or sorted(order) != sorted(names)):
        s.fail("chain_order", f"must list the axis names {names} from the base up, each once, got {shown(order)}")
    return tuple(names.index(n) for n in order)


def _parse_serial(source: str, r: FieldReader) -> tuple:
    s = r.sub("serial", {"base_height_m", "last_frame_x", "axes", "errors", "chain_order"})
    axes_t = s.array_of_tables("axes")
    if len(axes_t) != 2:
        s.fail("axes", f"the serial module must have exactly 2 prismatic axes (XY gantries), got {len(axes_t)}")
    axes = [_parse_axis(source, t, k) for k, t in enumerate(axes_t)]
    if abs(np.cross(axes[0].direction, axes[1].direction)[2]) < 1e-6:
        s.fail("axes", "the two axis directions must be independent")
    names = [a.name for a in axes]
    if len(set(names)) != len(names) or any(n in ("d1", "d2", "d3") for n in names):
        s.fail("axes", f"axis names must differ from each other and from d1..d3, got {names}")
    chain = _parse_chain_order(s, names)
    last_x = s.vector("last_frame_x", default=[0.0, 0.0, 1.0], unit_length=True)
    if np.linalg.norm(np.cross(last_x, axes[chain[-1]].direction)) < 1e-6:
        s.fail("last_frame_x", "must not be parallel to the last axis direction")
    errors = _parse_error_lists(s, "errors", len(axes) + 1)
    return tuple(axes), chain, last_x, errors, s.length("base_height_m")


def _parse_joint_limits(top: FieldReader) -> JointLimits:
    jl = top.sub("joint_limits", {"revolute_deg", "universal_deg", "spherical_deg"})
    u = jl.table.get("universal_deg")
    if float_or_none(u) is not None:
        u_lim = (jl.number("universal_deg", positive=True, low=0, high=180, unit="deg"),) * 2
    else:
        vals = [float_or_none(c) for c in u] if isinstance(u, list) else []
        if len(vals) != 2 or any(c is None or not (0 < c <= 180) for c in vals):
            jl.fail("universal_deg", f"must be a number or [first_axis, second_axis] in (0, 180] deg, got {shown(u)}")
        first, second = (float(c) for c in vals if c is not None)  # both in (0, 180] (checked above)
        u_lim = (first, second)
    return JointLimits(
        revolute=math.radians(jl.number("revolute_deg", positive=True, low=0, high=180, unit="deg")),
        universal=(math.radians(u_lim[0]), math.radians(u_lim[1])),
        spherical=math.radians(jl.number("spherical_deg", positive=True, low=0, high=180, unit="deg")),
    )


_ERROR_NAME = re.compile(r"d(x|y|z|psi|theta|phi)_[A-Za-z0-9]+_\d{1,3}|dw_[A-Za-z0-9]+_\d{1,3}")
"""An error name, matched in full (``fullmatch``: a trailing newline is not part of a name)."""


def _tolerance(r: FieldReader, key: str, unit: str, default: float | None = None) -> float:
    """A tolerance (full width) in ``unit`` (m or deg), within ``[0, MAX_TOLERANCE[unit]]``."""
    v = r.number(key, default, nonnegative=True, unit=unit)
    if v > MAX_TOLERANCE[unit]:
        r.fail(key, f"must be <= {MAX_TOLERANCE[unit]:g} {unit} (a tolerance of the first-order model), got {v:g}")
    return v


def _parse_tolerances(source: str, r: FieldReader) -> Tolerances:
    t = r.sub("tolerances", {"position_m", "angle_deg", "zero_offset_m", "sigma_fraction", "errors"})

    def by_module(key: str, unit: str) -> dict[str, float]:
        v = t.table.get(key)
        if isinstance(v, dict):
            sub = FieldReader(source, v, t.path(key), {"parallel", "serial"})
            return {m: _tolerance(sub, m, unit) for m in ("parallel", "serial")}
        x = _tolerance(t, key, unit)
        return {"parallel": x, "serial": x}

    position = by_module("position_m", "m")
    angle = {k: math.radians(v) for k, v in by_module("angle_deg", "deg").items()}
    overrides = {}
    if t.has("errors"):
        e = t.table["errors"]
        if not isinstance(e, dict):
            t.fail("errors", "must be a table of error name = tolerance")
        sub = FieldReader(source, e, t.path("errors"), set(e))
        for name in e:
            if not _ERROR_NAME.fullmatch(name):
                sub.fail(name, "not an error name (expected e.g. dx_1_1, dpsi_4_2, dw_3_1)")
            is_angle = is_angle_error(name)
            val = _tolerance(sub, name, "deg" if is_angle else "m")
            overrides[name] = math.radians(val) if is_angle else val
    return Tolerances(
        position=position,
        angle=angle,
        zero_offset=_tolerance(t, "zero_offset_m", "m"),
        overrides=overrides,
        sigma_fraction=t.number("sigma_fraction", default=1.0 / 6.0, positive=True, low=0, high=1, unit=""),
        source=source,
    )


def machine_from_dict(data: dict, source: str = "<dict>") -> Machine:
    """Build and validate a :class:`Machine` from the parsed TOML tables.

    Every field is checked where it is read: types, finiteness, magnitudes (dimensions in
    :data:`hkmu.geometry.fields.LENGTH_M`, coordinates within :data:`MAX_COORDINATE_M`, tolerances below
    :data:`MAX_TOLERANCE`), names (unique across the limbs and the serial module, without
    control characters) and non-empty error lists.

    Raises
    ------
    MachineFileError
        With one line naming ``source``, the field and the allowed values.
    """
    top = FieldReader(source, data, "", {"machine", "platform", "limbs", "head", "joint_limits", "serial", "tolerances",
                                     "actual_errors", "study", "post"})  # [actual_errors]: hkmu.calibration.built
    m = top.sub("machine", {"name", "notes", "format"})
    fmt = m.number("format", default=2 if top.has("head") else 1, unit="")
    if fmt not in (1, 2):
        m.fail("format", f"unsupported format {fmt:g} (this version reads 1: [[limbs]], and 2: [head])")
    if fmt == 2 and not top.has("head"):
        top.fail("head", "missing table (format 2 describes the head as [[head.limbs]] of joints)")
    if fmt == 1 and top.has("head"):
        m.fail("format", "must be 2 for a file with [head] (format 1 describes the head as [[limbs]])")
    if top.has("head") and (top.has("limbs") or top.has("joint_limits")):
        top.fail("limbs" if top.has("limbs") else "joint_limits",
                 "not with [head]: a file describes its head either as [head] (format 2) or as [[limbs]] (format 1)")
    name = m.string("name")
    if "$" in name:  # figure titles carry the name, and matplotlib reads $...$ as mathematics
        m.fail("name", f"must not contain '$' (figure titles would read it as mathematics), got {shown(name)}")
    notes = m.string("notes", default="", allow="\n\t")
    p = top.sub("platform", {"spindle_axis", "tool_offset_m"})
    spindle = p.vector("spindle_axis", default=[0.0, 0.0, -1.0], unit_length=True)
    tool_offset = p.number("tool_offset_m", default=0.0, nonnegative=True, high=MAX_COORDINATE_M, unit="m")
    axes, serial_chain, serial_last_x, serial_errors, base_height = _parse_serial(source, top)
    limbs: tuple[Limb, ...] = ()
    joint_limits: JointLimits | None = None
    head: Head | None = None
    if top.has("head"):
        head = _parse_head(top, base_height)
    else:
        limbs, joint_limits = _parse_limbs(source, top), _parse_joint_limits(top)
    machine = Machine(
        name=name,
        source=source,
        limbs=limbs,
        serial_axes=axes,
        serial_chain=serial_chain,
        serial_last_frame_x=serial_last_x,
        serial_errors=serial_errors,
        base_height=base_height,
        spindle_axis=spindle,
        tool_offset=tool_offset,
        joint_limits=joint_limits,
        tolerances=_parse_tolerances(source, top),
        notes=notes,
        raw=data,
        study=_parse_study(top) if top.has("study") else None,
        post=_parse_post(top, 5),
        head=head,  # type: ignore[arg-type]  # a file of [[limbs]] gets its head below
    )
    return _checked_head(machine)


STUDY_KEYS = {"orientation", "position", "typical_pose"}


def _heights(r: FieldReader) -> tuple[float, ...]:
    """``z0_m``: the heights (working planes) of a study grid, m."""
    zs = r.table.get("z0_m")
    if not isinstance(zs, list) or not zs:
        r.fail("z0_m", f"must be a list of heights (m), got {shown(zs)}")
    return tuple(r.number_value(f"z0_m[{k}]", z, low=-MAX_COORDINATE_M, high=MAX_COORDINATE_M, unit="m")
                 for k, z in enumerate(zs))


def _parse_study(top: FieldReader) -> StudyGrids:
    st = top.sub("study", STUDY_KEYS)
    o = st.sub("orientation", {"psi_deg", "theta_deg", "n", "z0_m"})
    psi_deg, theta_deg = o.interval("psi_deg", unit="deg", low=-90, high=90), o.interval("theta_deg", unit="deg",
                                                                                      low=-90, high=90)
    orientation = {"psi": tuple(np.radians(psi_deg)), "theta": tuple(np.radians(theta_deg)), "psi_deg": psi_deg,
                   "theta_deg": theta_deg, "n": int(o.number("n", low=2, high=401, unit="")), "z0": _heights(o)}
    q = st.sub("position", {"x0_m", "y0_m", "n", "z0_m", "psi_deg", "theta_deg"})
    position = {"x0": q.stroke("x0_m"), "y0": q.stroke("y0_m"), "n": int(q.number("n", low=2, high=401, unit="")),
                "z0": _heights(q),
                "psi": float(np.radians(q.number("psi_deg", default=0.0, low=-90, high=90, unit="deg"))),
                "theta": float(np.radians(q.number("theta_deg", default=0.0, low=-90, high=90, unit="deg")))}
    t = st.sub("typical_pose", {"psi_deg", "theta_deg", "x0_m", "y0_m", "z0_m"})
    typical = np.array([np.radians(t.number("psi_deg", low=-90, high=90, unit="deg")),
                        np.radians(t.number("theta_deg", low=-90, high=90, unit="deg"))]
                       + [t.number(k, low=-MAX_COORDINATE_M, high=MAX_COORDINATE_M, unit="m")
                          for k in ("x0_m", "y0_m", "z0_m")])
    return StudyGrids(orientation=orientation, position=position, typical_pose=typical)


RESERVED_WORDS = frozenset("GMFSTNOP")
"""G-code words an actuator cannot be named (motion, feed, spindle, tool, block number, program)."""


def _parse_post(top: FieldReader, n_actuators: int) -> PostTable:
    """``[post]``: actuator words, decimals and speed limits of ``hkmu post`` (defaults without it)."""
    if not top.has("post"):
        return PostTable()
    r = top.sub("post", {"names", "decimals", "max_speed_m_per_min"})
    names = r.table.get("names", list(PostTable.names))
    if (not isinstance(names, list) or len(names) != n_actuators
            or not all(isinstance(w, str) and re.fullmatch(r"[A-Z]", w) and w[0] not in RESERVED_WORDS
                       for w in names) or len(set(names)) != len(names)):
        r.fail("names", f"must be {n_actuators} different G-code words for d1..d{n_actuators} (a capital "
                        f"letter, not G, M, F, S, T, N, O or P), got {shown(names)}")
    decimals = r.number("decimals", default=PostTable.decimals, low=0, high=9, unit="")
    if decimals != int(decimals):
        r.fail("decimals", f"must be a whole number of digits in [0, 9], got {decimals:g}")
    speed = None
    if r.has("max_speed_m_per_min"):
        v = r.table["max_speed_m_per_min"]
        values = v if isinstance(v, list) else [v] * n_actuators
        if len(values) != n_actuators:
            r.fail("max_speed_m_per_min", f"must be one number or {n_actuators} (m/min, d1..d{n_actuators}), "
                                          f"got {shown(v)}")
        speed = tuple(r.number_value(f"max_speed_m_per_min[{k}]", x, positive=True, high=1e4, unit="m/min")
                      for k, x in enumerate(values))
    return PostTable(names=tuple(names), decimals=int(decimals), max_speed_m_per_min=speed)


def _parse_head(top: FieldReader, base_height: float) -> Head:
    """``[head]`` and its ``[[head.limbs]]`` of joints (:mod:`hkmu.head.topology`)."""
    from hkmu.head.topology import HEAD_KEYS, LIMB_KEYS, mean_platform_radius, parse_limb

    h = top.sub("head", HEAD_KEYS)
    z0 = h.number("home_z0_m", low=-MAX_COORDINATE_M, high=MAX_COORDINATE_M, unit="m")
    origin = np.array([0.0, 0.0, z0 - base_height])
    tables = h.array_of_tables("limbs")
    limbs = tuple(parse_limb(h.sub_at("limbs", k, LIMB_KEYS), k, origin, _LIMB_NAME, _parse_error_lists)
                  for k in range(len(tables)))
    names = [lb.name for lb in limbs]
    serial_name = str(len(limbs) + 1)
    if len(set(names)) != len(names) or serial_name in names:
        h.fail("limbs", f"limb names must differ from each other and from the serial module's {serial_name!r} "
                        f"(error names are dx_<name>_<frame>), got {names}")
    couple = h.length("couple_length_m", default=mean_platform_radius(limbs, origin))
    return Head(limbs=limbs, home_z=float(origin[2]), couple_length=couple)


def _checked_head(machine: Machine) -> Machine:
    """The machine with its head checked (a 1T2R head that assembles near home) and, for a file of
    ``[[limbs]]``, converted to joint chains; refused with one line otherwise."""
    from dataclasses import replace

    if machine.head is None:
        _check_home_pose(machine)
    head, problem = _head_and_problem(machine)
    if problem is not None:
        raise MachineFileError(machine.source, *problem)
    if machine.head is not head:
        machine = replace(machine, head=head)
    if machine.study is None and top_has_head(machine):
        machine = replace(machine, study=derived_study(machine))
    return machine


def top_has_head(machine: Machine) -> bool:
    """Whether the file described its head as ``[head]`` (format 2)."""
    return "head" in machine.raw


DERIVED_TILT_STEP_DEG = 5.0
DERIVED_GRID_N = 21


@cached_per_geometry(maxsize=32)
def derived_study(machine: Machine) -> StudyGrids:
    """Study grids for a ``[head]`` file without ``[study]``, from its reachable workspace at the home
    height ``z0_h``: orientations psi, theta in +-a, ``a`` the largest multiple of 5 deg (up to 60)
    whose whole grid is reachable at ``z0_h``, on the planes ``z0_h - 0.05``, ``z0_h``, ``z0_h + 0.05`` m;
    positions over the gantry strokes at psi = theta = 0 on the same planes; the typical pose
    ``(a/4, a/2, a quarter of each stroke, z0_h)``."""
    from hkmu.geometry.kinematics import inverse_kinematics

    z0 = machine.head.home_z + machine.base_height
    best = 0.0
    for a in np.arange(DERIVED_TILT_STEP_DEG, 60.0 + 1e-9, DERIVED_TILT_STEP_DEG):
        g = np.radians(np.linspace(-a, a, 9))
        P, T = (x.ravel() for x in np.meshgrid(g, g, indexing="ij"))
        pose = np.stack([P, T, 0 * P, 0 * P, z0 + 0 * P], axis=-1)
        if not inverse_kinematics(machine, pose).reachable.all():
            break
        best = float(a)
    a = best or DERIVED_TILT_STEP_DEG
    planes = (z0 - 0.05, z0, z0 + 0.05)
    (x_lo, x_hi), (y_lo, y_hi) = _stroke_along(machine, 0), _stroke_along(machine, 1)
    orientation = {"psi": (math.radians(-a), math.radians(a)), "theta": (math.radians(-a), math.radians(a)),
                   "psi_deg": (-a, a), "theta_deg": (-a, a), "n": DERIVED_GRID_N, "z0": planes}
    position = {"x0": (x_lo, x_hi), "y0": (y_lo, y_hi), "n": DERIVED_GRID_N, "z0": planes, "psi": 0.0, "theta": 0.0}
    typical = np.array([math.radians(a / 4), math.radians(a / 2), 0.25 * x_hi, 0.25 * y_hi, z0])
    return StudyGrids(orientation=orientation, position=position, typical_pose=typical)


def _stroke_along(machine: Machine, k: int) -> tuple[float, float]:
    """The worktable travel (m) along the fixed frame's axis ``k`` (0: x, 1: y): the stroke of the gantry
    most nearly along it (ISO 841: x0 follows +d along +direction)."""
    axis = max(machine.serial_axes, key=lambda a: abs(a.direction[k]))
    lo, hi = sorted(v * float(axis.direction[k]) for v in axis.stroke)
    return lo, hi


@cached_per_geometry(maxsize=32)
def _head_and_problem(machine: Machine) -> tuple[Head, tuple[str, str] | None]:
    """The machine's head (converted from ``[[limbs]]`` where it has none) and the first reason it is
    refused (:func:`hkmu.head.mobility.check_head`), once per geometry."""
    from hkmu.head.classic import head_from_classic
    from hkmu.head.mobility import check_head

    head = machine.head if machine.head is not None else head_from_classic(machine)
    with np.errstate(all="ignore"):  # a refused head may not assemble at all
        return head, check_head(head)


def _check_home_pose(machine: Machine) -> None:
    """The head must assemble at its home pose (psi = theta = 0, limb 1 at mid stroke): every
    pose and error is measured from there."""
    from hkmu.geometry.kinematics import _home_reference

    with np.errstate(all="ignore"):  # the search scans heights where the links cannot close
        try:
            _home_reference(machine)
        except ValueError:
            raise MachineFileError(machine.source, "limbs[0].stroke_m",
                                   "limb 1 cannot reach mid stroke at psi = theta = 0 (check the link lengths, "
                                   "strokes and points of the limbs)") from None


def reference_machine_path() -> Path:
    """Path of the shipped reference machine file (the paper's unit)."""
    return Path(str(resources.files("hkmu") / "machines" / REFERENCE_MACHINE))


def shipped_machines() -> dict[str, Path]:
    """The shipped machine files by name (the file name without ``.toml``), sorted by name."""
    folder = resources.files("hkmu") / "machines"
    return {Path(f.name).stem: Path(str(f)) for f in sorted(folder.iterdir(), key=lambda f: f.name)
            if f.name.endswith(".toml")}


def machine_path(path: str | Path | None) -> tuple[Path, str]:
    """The file a machine argument names and how messages name it: ``None`` is the shipped reference
    machine, a shipped machine's name (``tricept_xy``) its file -- unless a file of that name exists
    here -- and anything else a path."""
    if path is None:
        return reference_machine_path(), f"<shipped>/{REFERENCE_MACHINE}"
    text = str(path)
    shipped = shipped_machines()
    if text in shipped and not Path(text).exists():
        return shipped[text], f"<shipped>/{shipped[text].name}"
    return Path(path), text


def read_text_file(path: str | Path, source: str, max_bytes: int = MAX_FILE_BYTES) -> str:
    """The text of a small user file (machine, tolerances), refused with one line if it cannot be one.

    Refuses, before reading, anything that is not a regular file (a directory, a FIFO,
    ``/dev/zero``) and files over ``max_bytes``; decodes UTF-8 (a byte-order mark is allowed).

    Raises
    ------
    MachineFileError
        ``<source>: <what is wrong>`` naming the problem (for a decoding error, the byte offset and line).
    """
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise MachineFileError(source, "no such file") from None
    except OSError as exc:
        raise MachineFileError(source, f"cannot read ({exc.strerror or exc})") from None
    if stat.S_ISDIR(st.st_mode):
        raise MachineFileError(source, "cannot read: a directory, not a regular file")
    if not stat.S_ISREG(st.st_mode):
        raise MachineFileError(source, "cannot read: not a regular file (a FIFO, device or socket)")
    too_big = f"cannot read: larger than {max_bytes:,} bytes (not a machine or tolerance file)"
    if st.st_size > max_bytes:
        raise MachineFileError(source, too_big)
    try:
        with open(path, "rb") as f:
            data = f.read(max_bytes + 1)
    except OSError as exc:
        raise MachineFileError(source, f"cannot read ({exc.strerror or exc})") from None
    if len(data) > max_bytes:
        raise MachineFileError(source, too_big)
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        raise MachineFileError(source, f"cannot read: not UTF-8 text (byte 0x{data[exc.start]:02x} at "
                                                 f"offset {exc.start}, line {line})") from None


def parse_toml(text: str, source: str) -> dict:
    """``tomllib.loads`` with its errors (also a nesting too deep for the parser) as one line."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise MachineFileError(source, f"not valid TOML ({exc})") from None
    except RecursionError:
        raise MachineFileError(source, "not valid TOML (arrays or tables nested too deeply)") from None


def _toml_key(k: str) -> str:
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else json.dumps(k)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # a TOML basic string: JSON's escapes are TOML's
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"no TOML form for {type(v).__name__}")


def _is_table_array(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)


def _toml_table(prefix: str, table: dict, out: list[str]) -> None:
    for k, v in table.items():
        if not isinstance(v, dict) and not _is_table_array(v):
            out.append(f"{_toml_key(k)} = {_toml_value(v)}")
    for k, v in table.items():
        name = f"{prefix}.{_toml_key(k)}" if prefix else _toml_key(k)
        if isinstance(v, dict):
            out += ["", f"[{name}]"]
            _toml_table(name, v, out)
        elif _is_table_array(v):
            for item in v:
                out += ["", f"[[{name}]]"]
                _toml_table(name, item, out)


def toml_text(data: dict) -> str:
    """TOML text of a machine file's tables (what :func:`parse_toml` reads back to ``data``)."""
    out: list[str] = []
    _toml_table("", data, out)
    return "\n".join(out).lstrip("\n") + "\n"


def load_machine(path: str | Path | None = None) -> Machine:
    """Read and validate a machine file; ``None`` gives the shipped reference machine, a shipped
    machine's name (:func:`shipped_machines`) that machine.

    Raises
    ------
    MachineFileError
        When the file is missing, is not a small regular UTF-8 file (see
        :func:`read_text_file`), is not TOML, or a field is invalid.
    """
    p, source = machine_path(path)
    return machine_from_dict(parse_toml(read_text_file(p, source), source), source)


def load_grids(path: str | Path, machine: Machine) -> Machine:
    """The study grids a file gives, as ``machine`` with them: a file holding only a ``[study]``
    table (grids for comparing heads), or a machine file or shipped machine's name, whose study grids
    (the ``[study]`` table, derived ones or the paper's) are taken whole.  ``source`` names the file.

    Raises
    ------
    MachineFileError
        As :func:`load_machine`, and for an invalid ``[study]`` table.
    """
    from dataclasses import replace

    p, source = machine_path(path)
    data = parse_toml(read_text_file(p, source), source)
    if set(data) == {"study"}:
        return replace(machine, study=_parse_study(FieldReader(source, data, "", {"study"})), source=source)
    return machine_from_dict(data, source)


def _csv_overrides(text: str, source: str, overrides: dict[str, float]) -> dict[str, float]:
    """Rows ``name,tolerance`` (m or deg) of a tolerance CSV, merged into ``overrides`` (SI)."""
    import csv

    overrides = dict(overrides)
    rows = csv.reader(text.splitlines())
    lineno = 0
    while True:
        try:
            row = next(rows)
        except StopIteration:
            return overrides
        except csv.Error as exc:
            raise MachineFileError(source, f"line {lineno + 1}", f"not CSV ({exc})") from None
        lineno = rows.line_num
        if not row or row[0].strip().startswith("#") or (lineno == 1 and row[0].strip() == "name"):
            continue
        where = f"line {lineno}"
        if len(row) != 2:
            raise MachineFileError(source, where, f"expected 'name,tolerance', got {shown(','.join(row))}")
        name, val = row[0].strip(), row[1].strip()
        if not _ERROR_NAME.fullmatch(name):
            raise MachineFileError(source, where, f"{shown(name)} is not an error name (e.g. dx_1_1, dw_4_1)")
        try:
            x = float(val)
        except ValueError:
            raise MachineFileError(source, where, f"tolerance {shown(val)} is not a number") from None
        unit = "deg" if is_angle_error(name) else "m"
        if not (math.isfinite(x) and 0 <= x <= MAX_TOLERANCE[unit]):
            raise MachineFileError(source, where, f"tolerance must be in [0, {MAX_TOLERANCE[unit]:g}] {unit}, "
                                                  f"got {shown(val)}")
        overrides[name] = math.radians(x) if unit == "deg" else x


def load_tolerances(machine: Machine, path: str | Path) -> Machine:
    """The machine with its tolerances replaced from a TOML or CSV file.

    * TOML: a ``[tolerances]`` table as in the machine file (any key omitted keeps the
      machine's value).
    * CSV: rows ``name,tolerance`` (header optional), m for positions and zero offsets,
      degrees for orientations; they override single errors.

    Raises
    ------
    MachineFileError
        Naming the file, the field (or line) and the allowed values.
    """
    from dataclasses import replace

    source = str(path)
    text = read_text_file(path, source)
    if Path(path).suffix.lower() == ".csv":
        overrides = _csv_overrides(text, source, machine.tolerances.overrides)
        return replace(machine, tolerances=replace(machine.tolerances, overrides=overrides, source=source))
    top = FieldReader(source, parse_toml(text, source), "", {"tolerances"})
    merged = dict(machine.raw.get("tolerances", {}))
    if not isinstance(top.table.get("tolerances"), dict):
        top.fail("tolerances", "missing table")
    merged.update(top.table["tolerances"])
    return replace(machine, tolerances=_parse_tolerances(source, FieldReader(source, {"tolerances": merged}, "",
                                                                           {"tolerances"})))
