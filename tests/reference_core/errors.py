# ruff: noqa
# Frozen copy of src/hkmu/errors.py at commit 55d592e (before issue 14): the baseline of the
# benchmarks and of the tests that check the fast paths give the same results. Do not edit.
"""Screw-based geometric error model (paper Sec 2.2-2.3, Eqs 12-24).

Pipeline at a batch of poses:

1. local frames of every joint by the rules of Sec 2.2 (:func:`chain_frames`);
2. the source errors of each frame, from the machine file's lists (the paper's Eqs 13-15)
   or from the three elimination rules (:func:`eliminate_redundant`);
3. the world twist of each unit source error (:func:`error_twists`, the columns
   ``Ad P`` of Eq 17);
4. per limb, projection on the actuation and constraint wrenches (Eqs 18-19); the stacked
   system solved for the platform's error twist (Eqs 20-21), with the overconstraint
   handled as ``paper`` (one constraint force per limb, square ``J_e``) or ``lstsq`` (all
   constraint wrenches, couple rows times a length, least squares);
5. the serial module's error twist of the worktable (Eq 22) and the terminal error twist of
   the tool point relative to the worktable (Eqs 23-24).

Conventions: a source error ``delta_{i,j} = (dx, dy, dz, dpsi, dtheta, dphi)`` is the small
displacement of local frame ``j`` relative to frame ``j-1``: its origin ``O_j`` moves by
``(dx, dy, dz)`` and it turns by ``(dpsi, dtheta, dphi)`` about ``O_j``, both in the axes of
frame ``j-1`` (frame 0 is ``O-xyz``; the last frame is the platform ``O'`` or the worktable
``P``).  A zero offset ``dw`` is an error of an actuator's displacement: actual = commanded +
dw.  Internally twists are ``(omega, v)``; the map ``J`` has rows
``(dpsi, dtheta, dphi, dx, dy, dz)`` of the terminal twist: rotation (rad) and
displacement of the tool point (m) relative to the worktable, in worktable axes.  Use
:meth:`ErrorMap.paper_order` for the paper's ``(dx, dy, dz, dpsi, dtheta, dphi)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from .kinematics import (
    JointAxes,
    _home_reference,
    inverse_kinematics,
    joint_twists,
    limb_joint_axes,
    limb_wrenches,
    serial_joint_axes,
)
from hkmu.model.closure import closure_named
from hkmu.geometry.machine import COMPONENTS, Machine
from .screws import cross

CLOSURES = ("paper", "lstsq")
_ROT = {"psi": 0, "theta": 1, "phi": 2}
_LIN = {"x": 0, "y": 1, "z": 2}


@dataclass(frozen=True)
class SourceError:
    """One geometric source error or zero offset of the unit.

    Attributes
    ----------
    name : str
        ``d<component>_<limb>_<frame>`` (``dx_1_1`` is the paper's delta x_{1,1}) or
        ``dw_<limb>_<k>`` for zero offsets.
    kind : str
        ``"source"`` or ``"zero_offset"``.
    module : str
        ``"parallel"`` or ``"serial"``.
    limb : str
        Limb number (``"4"`` is the serial module, as in the paper).
    frame : int
        ``j`` of ``delta_{i,j}`` (1-based); for zero offsets the actuated joint's index.
    component : str
        ``x y z psi theta phi`` or ``w``.
    unit : str
        ``"m"`` or ``"rad"``.
    tolerance : float
        Full tolerance width, SI (the standard deviation is ``tolerance * sigma_fraction``).
    actuator : str or None
        For zero offsets, the actuator (``d1`` .. ``d5``).
    """

    name: str
    kind: str
    module: str
    limb: str
    frame: int
    component: str
    unit: str
    tolerance: float
    actuator: str | None = None

    @property
    def is_rotation(self) -> bool:
        return self.component in _ROT


# ---------------------------------------------------------------------------------------
# Local frames (Sec 2.2)
# ---------------------------------------------------------------------------------------


def _dot(a, b):
    return np.einsum("...i,...i->...", a, b)


def _unit(a):
    return a / np.linalg.norm(a, axis=-1, keepdims=True)


def common_normal(p1, d1, p2, d2, ref1=None, eps: float = 1e-9):
    """Common normal of two lines: unit direction and its foot on the second line.

    Parameters
    ----------
    p1, d1, p2, d2 : (..., 3)
        A point and a unit direction of each line, m.
    ref1 : (..., 3), optional
        For parallel lines the normal is not unique: take the one through ``ref1``
        (a point of line 1); default ``p1``.

    Returns
    -------
    direction : (..., 3)
        ``d1 x d2`` normalised, pointing from line 1 to line 2 when they are skew; for
        parallel lines the perpendicular from ``ref1`` towards line 2.
    foot : (..., 3)
        Where the normal meets line 2 (the intersection for intersecting lines).
    distance : (...)
        Distance between the lines, m.
    """
    ref1 = p1 if ref1 is None else ref1
    c = cross(d1, d2)
    nc = np.linalg.norm(c, axis=-1)
    parallel = nc < eps
    w = p2 - p1
    b = _dot(d1, d2)
    den = np.where(parallel, 1.0, 1.0 - b**2)
    t2 = (b * _dot(w, d1) - _dot(w, d2)) / den
    t1 = _dot(w, d1) + t2 * b
    foot_skew = p2 + t2[..., None] * d2
    r = foot_skew - (p1 + t1[..., None] * d1)
    dist_skew = np.linalg.norm(r, axis=-1)
    dir_skew = c / np.where(parallel, 1.0, nc)[..., None]
    flip = (dist_skew > eps) & (_dot(r, dir_skew) < 0)
    dir_skew = np.where(flip[..., None], -dir_skew, dir_skew)
    # parallel: perpendicular from ref1 to line 2
    q = ref1 - p2
    foot_par = p2 + _dot(q, d2)[..., None] * d2
    perp = foot_par - ref1
    dist_par = np.linalg.norm(perp, axis=-1)
    dir_par = perp / np.where(dist_par > eps, dist_par, 1.0)[..., None]
    P = parallel[..., None]
    return (np.where(P, dir_par, dir_skew), np.where(P, foot_par, foot_skew),
            np.where(parallel, dist_par, dist_skew))


def chain_frames(chain: JointAxes) -> tuple[np.ndarray, np.ndarray]:
    """Local frames of a chain by the rules of Sec 2.2, at a batch of poses.

    ``z_j`` along joint ``j``; ``x_j`` along the common normal of ``z_j`` and ``z_{j+1}``
    (for the last joint: the machine's ``last_frame_x`` made normal to ``z_n``);
    ``O_1`` at the chain's origin (``A_i`` or ``P1``); ``O_j`` (j > 1) where the common
    normal ``x_{j-1}`` meets ``z_j``; ``y = z x x``.  Frame 0 is ``O-xyz``; frame ``n+1``
    is the chain's end (the platform ``O'`` or the worktable ``P``).

    Returns
    -------
    R : ndarray (..., n + 2, 3, 3)
        Orientations of frames 0 .. n+1 in the fixed frame (columns x, y, z).
    O : ndarray (..., n + 2, 3)
        Origins of frames 0 .. n+1, m.
    """
    n = len(chain.kinds)
    z = chain.axes
    pts = chain.points
    batch = z.shape[:-2]
    origins = [np.zeros(batch + (3,)), np.broadcast_to(chain.origin, batch + (3,))]
    xs = []
    for j in range(n):
        if j < n - 1:
            x, foot, _ = common_normal(pts[..., j, :], z[..., j, :], pts[..., j + 1, :], z[..., j + 1, :],
                                       ref1=origins[-1])
            origins.append(foot)
        else:
            lx = chain.last_x
            x = _unit(lx - _dot(lx, z[..., j, :])[..., None] * z[..., j, :])
        xs.append(x)
    x = np.stack(xs, axis=-2)
    y = cross(z, x)
    R_joints = np.stack([x, y, z], axis=-1)  # (..., n, 3, 3) columns x, y, z
    R = np.concatenate([np.broadcast_to(np.eye(3), batch + (1, 3, 3)), R_joints,
                        np.broadcast_to(chain.end_R, batch + (3, 3))[..., None, :, :]], axis=-3)
    O = np.stack(origins + [np.broadcast_to(chain.end_p, batch + (3,))], axis=-2)
    return R, O


def axes_intersect(chain: JointAxes, tol: float = 1e-9) -> list[bool]:
    """Whether consecutive joint axes j, j+1 meet (parallel axes do not), for one pose."""
    out = []
    for j in range(len(chain.kinds) - 1):
        d1, d2 = chain.axes[j], chain.axes[j + 1]
        if np.linalg.norm(np.cross(d1, d2)) < tol:
            out.append(False)
            continue
        _, _, dist = common_normal(chain.points[j], d1, chain.points[j + 1], d2)
        out.append(bool(dist < tol))
    return out


def eliminate_redundant(kinds: str, intersects: list[bool]) -> tuple[tuple[str, ...], ...]:
    """The three elimination rules of Sec 2.2 as a function of the joint sequence.

    For the error ``delta_j`` of frame ``j`` relative to frame ``j-1`` (j = 1 .. n+1):

    * ``j = 1`` (relative to the fixed frame): all six components;
    * rule 1: joint ``j-1`` prismatic: ``dz`` merges with its displacement;
    * rule 2: joint ``j-1`` not prismatic and its axis meets axis ``j``: no ``dy``, ``dtheta``;
      ``dphi`` merges with joint ``j-1``;
    * rule 3: joint ``j-1`` not prismatic, axes ``j-1`` and ``j`` do not meet: no ``dy``;
    * the last frame (``j = n+1``, no next axis): only rule 1 can apply.

    Parameters
    ----------
    kinds : str
        ``"P"``/``"R"`` per one-DOF joint.
    intersects : list of bool
        ``intersects[j]``: whether axes ``j`` and ``j+1`` meet (0-based, length n-1).

    Returns
    -------
    tuple of tuple of str
        Kept components per frame, n+1 entries.
    """
    n = len(kinds)
    out = [COMPONENTS]
    for j in range(2, n + 2):
        prev = kinds[j - 2]
        drop: set[str] = set()
        if prev == "P":
            drop = {"z"}
        elif j <= n:
            drop = {"y", "theta", "phi"} if intersects[j - 2] else {"y"}
        out.append(tuple(c for c in COMPONENTS if c not in drop))
    return tuple(out)


# ---------------------------------------------------------------------------------------
# The list of source errors
# ---------------------------------------------------------------------------------------


def _home_pose(machine: Machine) -> np.ndarray:
    z = float(_home_reference(machine)["z"])
    return np.array([0.0, 0.0, 0.0, 0.0, z + machine.base_height])


def _home_chains(machine: Machine) -> list[JointAxes]:
    ik = inverse_kinematics(machine, _home_pose(machine), check=False)
    return limb_joint_axes(machine, ik.state) + [serial_joint_axes(machine, ik.d[len(machine.limbs):])]


def _tolerance(machine: Machine, name: str, module: str, component: str) -> float:
    tol = machine.tolerances
    if name in tol.overrides:
        return tol.overrides[name]
    if component == "w":
        return tol.zero_offset
    return tol.angle[module] if component in _ROT else tol.position[module]


def rule_components(machine: Machine) -> list[tuple[tuple[str, ...], ...]]:
    """Components the elimination rules keep, per chain (limbs, then the serial module)."""
    return [eliminate_redundant(ch.kinds, axes_intersect(ch)) for ch in _home_chains(machine)]


def kept_components(machine: Machine) -> list[tuple[tuple[str, ...], ...]]:
    """Components used per chain: the machine file's lists where given, else the rules."""
    rules = rule_components(machine)
    files = [lb.errors for lb in machine.limbs] + [machine.serial_errors]
    return [f if f is not None else r for f, r in zip(files, rules)]


def rule_differences(machine: Machine) -> dict[str, list[str]]:
    """Errors where the rules and the machine file's lists differ.

    Returns ``{"rules_only": [...], "file_only": [...]}`` (error names).
    """
    names = list(machine.chain_names)
    rules_only, file_only = [], []
    for limb, r, k in zip(names, rule_components(machine), kept_components(machine)):
        for j, (rc, kc) in enumerate(zip(r, k), start=1):
            rules_only += [f"d{c}_{limb}_{j}" for c in rc if c not in kc]
            file_only += [f"d{c}_{limb}_{j}" for c in kc if c not in rc]
    return {"rules_only": rules_only, "file_only": file_only}


def source_errors(machine: Machine) -> tuple[SourceError, ...]:
    """All source errors (limbs in order, then the serial module), then the zero offsets.

    For the paper's unit: 24 + 24 + 25 + 16 = 89 source errors (Eqs 13-15) and 5 zero
    offsets ``dw_1_1, dw_2_1, dw_3_1`` (sliders d1..d3) and ``dw_4_1, dw_4_2`` (the
    gantries in chain order from the base: d5, then d4 for the shipped file).

    Raises
    ------
    MachineFileError
        When a tolerance override names an error this machine does not have.
    """
    out = []
    n_limbs = len(machine.limbs)
    serial_name = machine.chain_names[-1]
    for k, comps in enumerate(kept_components(machine)):
        module = "parallel" if k < n_limbs else "serial"
        limb = machine.limbs[k].name if k < n_limbs else serial_name
        for j, cs in enumerate(comps, start=1):
            for c in cs:
                name = f"d{c}_{limb}_{j}"
                out.append(SourceError(name=name, kind="source", module=module, limb=limb, frame=j, component=c,
                                       unit="rad" if c in _ROT else "m",
                                       tolerance=_tolerance(machine, name, module, c)))
    act = machine.actuator_names
    for k, lb in enumerate(machine.limbs):
        name = f"dw_{lb.name}_1"
        out.append(SourceError(name=name, kind="zero_offset", module="parallel", limb=lb.name, frame=1,
                               component="w", unit="m", tolerance=_tolerance(machine, name, "parallel", "w"),
                               actuator=act[k]))
    for k, axis in enumerate(machine.serial_chain_axes):  # dw_4_k: the k-th gantry from the base
        name = f"dw_{serial_name}_{k + 1}"
        out.append(SourceError(name=name, kind="zero_offset", module="serial", limb=serial_name, frame=k + 1,
                               component="w", unit="m", tolerance=_tolerance(machine, name, "serial", "w"),
                               actuator=axis.name))
    known = {e.name for e in out}
    unknown = sorted(set(machine.tolerances.overrides) - known)
    if unknown:
        from hkmu.geometry.machine import MachineFileError

        raise MachineFileError(machine.tolerances.source or machine.source, f"tolerances.errors.{unknown[0]}",
                               "not an error of this machine (hkmu errors lists them)")
    return tuple(out)


# ---------------------------------------------------------------------------------------
# Twists of unit source errors (Eq 17)
# ---------------------------------------------------------------------------------------


def _component_index(comps: tuple[tuple[str, ...], ...]):
    prev, axis, rot, origin = [], [], [], []
    for j, cs in enumerate(comps, start=1):
        for c in cs:
            prev.append(j - 1)
            origin.append(j)
            rot.append(c in _ROT)
            axis.append(_ROT[c] if c in _ROT else _LIN[c])
    return np.array(prev), np.array(axis), np.array(rot), np.array(origin)


def error_twists(R: np.ndarray, O: np.ndarray, comps: tuple[tuple[str, ...], ...]) -> np.ndarray:
    r"""Fixed-frame twists (about the fixed origin) of unit source errors of one chain.

    For ``delta_j`` the twist of a unit translation along axis ``k`` of frame ``j-1`` is
    :math:`(0, R_{j-1} e_k)`; of a unit rotation about that axis through ``O_j``,
    :math:`(R_{j-1} e_k, O_j \times R_{j-1} e_k)` -- the columns of
    :math:`Ad_{j-1} P_{j}` in Eq (17), written in the fixed frame.

    Parameters
    ----------
    R, O : (..., n+2, 3, 3), (..., n+2, 3)
        Frames from :func:`chain_frames`.
    comps : tuple of tuple of str
        Kept components per frame (n+1 entries).

    Returns
    -------
    ndarray, shape (..., n_errors, 6)
    """
    prev, axis, rot, origin = _component_index(comps)
    cols = np.swapaxes(R, -1, -2)[..., prev, axis, :]  # (..., n_err, 3) = R_{j-1} e_k
    pts = O[..., origin, :]
    w = np.where(rot[:, None], cols, 0.0)
    v = np.where(rot[:, None], cross(pts, cols), cols)
    return np.concatenate([w, v], axis=-1)


# ---------------------------------------------------------------------------------------
# The error mapping (Eqs 18-24)
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class ErrorMap:
    """The error mapping at a batch of poses.

    Attributes
    ----------
    J : ndarray (..., 6, n)
        Terminal error twist per unit error, rows ``(dpsi, dtheta, dphi, dx, dy, dz)``
        (rad, m per unit of the error, m or rad), columns in the order of ``errors``.
    errors : tuple of SourceError
    closure : str
        ``"paper"`` or ``"lstsq"``.
    incompatibility : ndarray (..., r, n)
        ``lstsq`` only: residual of the stacked wrench equations (m), the part of an
        error the overconstrained head cannot follow; zeros for ``paper``.
    Je : ndarray (..., r, 6)
        The stacked wrenches (Eq 20; unit forces, couples times ``couple_length``).
    couple_length : float
        m.
    tool_point : ndarray (..., 3)
        The point whose displacement the linear rows give, fixed frame, m.
    """

    J: np.ndarray
    errors: tuple
    closure: str
    incompatibility: np.ndarray
    Je: np.ndarray
    couple_length: float
    tool_point: np.ndarray

    @cached_property
    def condition(self) -> np.ndarray:
        """Condition number of ``J_e`` with rotations scaled by the couple length, shape (...)."""
        L = self.couple_length
        sv = np.linalg.svd(self.Je / np.array([L, L, L, 1.0, 1.0, 1.0]), compute_uv=False)
        return sv[..., 0] / sv[..., -1]

    @property
    def names(self) -> list[str]:
        return [e.name for e in self.errors]

    @property
    def J_eps(self) -> np.ndarray:
        """Columns of the source errors (Eq 24, hat J_epsilon), shape (..., 6, n_source)."""
        mask = np.array([e.kind == "source" for e in self.errors])
        return self.J[..., mask]

    @property
    def J_w(self) -> np.ndarray:
        """Columns of the zero offsets (Eq 24, hat J_omega), shape (..., 6, n_zero)."""
        mask = np.array([e.kind == "zero_offset" for e in self.errors])
        return self.J[..., mask]

    def paper_order(self) -> np.ndarray:
        """``J`` with rows ``(dx, dy, dz, dpsi, dtheta, dphi)`` as in the paper."""
        return np.concatenate([self.J[..., 3:, :], self.J[..., :3, :]], axis=-2)


class ErrorModel:
    """Error model of a machine: its source errors and the mapping at any poses.

    Parameters
    ----------
    machine : Machine
    closure : {"paper", "lstsq"}
        ``paper``: per limb the actuation wrench and the constraint force (the paper's
        square ``J_e``, Eq 20); ``lstsq``: all constraint wrenches, the couple rows
        multiplied by ``couple_length``, solved in the least-squares sense.
    couple_length : float, optional
        m; default: the mean platform radius ``|B_i|`` (``r_b`` for the paper's unit).
    tool_offset : float, optional
        Distance of the tool point from ``O'`` along the spindle axis, m; default the
        machine file's ``tool_offset_m`` (0: the paper's ``O'``).
    """

    def __init__(self, machine: Machine, closure: str = "paper", couple_length: float | None = None,
                 tool_offset: float | None = None):
        if closure not in CLOSURES:
            raise ValueError(f"closure must be one of {', '.join(CLOSURES)}, got {closure!r}")
        self.machine = machine
        self.closure = closure
        self.rule = closure_named(closure)  # what the current exact model (hkmu.model.exact) reads
        self.couple_length = float(couple_length if couple_length is not None else
                                   np.mean([np.linalg.norm(lb.platform_point) for lb in machine.limbs]))
        if self.couple_length <= 0:
            raise ValueError("couple_length must be > 0 m")
        self.tool_offset = machine.tool_offset if tool_offset is None else float(tool_offset)
        if not (np.isfinite(self.tool_offset) and self.tool_offset >= 0):
            raise ValueError(f"tool offset must be a finite distance >= 0 m along the spindle axis, "
                             f"got {self.tool_offset}")
        self.components = kept_components(machine)

    @cached_property
    def errors(self) -> tuple[SourceError, ...]:
        return source_errors(self.machine)

    @property
    def names(self) -> list[str]:
        return [e.name for e in self.errors]

    @cached_property
    def tolerances(self) -> np.ndarray:
        """Full tolerance widths, SI, shape (n,)."""
        return np.array([e.tolerance for e in self.errors])

    @cached_property
    def sigmas(self) -> np.ndarray:
        """Standard deviations ``tolerance * sigma_fraction`` (tol/6 by default), SI, shape (n,)."""
        return self.tolerances * self.machine.tolerances.sigma_fraction

    @cached_property
    def twist_weights(self) -> np.ndarray:
        """Row weights ``(L, L, L, 1, 1, 1)`` that make rotations lengths (``L`` the couple length), (6,)."""
        L = self.couple_length
        return np.array([L, L, L, 1.0, 1.0, 1.0])

    def spindle_roll(self, R) -> np.ndarray:
        """Unit twist of a rotation about the spindle axis through the tool point, as a terminal
        twist ``(omega, v)`` at that point: ``(R s, 0)``; shape (..., 6)."""
        s = np.einsum("...ij,j->...i", np.asarray(R, float), self.machine.spindle_axis)
        return np.concatenate([s, np.zeros_like(s)], axis=-1)

    def tool_point(self, R, p) -> np.ndarray:
        """Tool point ``O' + tool_offset * R spindle_axis`` in the fixed frame, (..., 3)."""
        return p + self.tool_offset * np.einsum("...ij,j->...i", R, self.machine.spindle_axis)

    def __call__(self, pose) -> ErrorMap:
        """Error mapping at poses ``(psi, theta, x0, y0, z0)`` (..., 5), rad and m."""
        return self.at(pose)

    def at(self, pose) -> ErrorMap:
        """Error mapping at poses ``(psi, theta, x0, y0, z0)`` (..., 5), rad and m."""
        ik = inverse_kinematics(self.machine, pose, check=False)
        return self.from_state(ik)

    def from_state(self, ik) -> ErrorMap:
        """Error mapping from an :class:`~hkmu.geometry.poses.IKResult` (no reachability check)."""
        m = self.machine
        state = ik.state
        batch = state.p.shape[:-1]
        n_limbs = len(m.limbs)
        n = len(self.errors)
        L = self.couple_length
        lstsq = self.closure == "lstsq"
        tool = self.tool_point(state.R, state.p)
        J = np.empty(batch + (6, n))

        def terminal(twists, sign):
            # (..., 6, k) twists about the origin -> motion of the tool point, times sign
            w = twists[..., :3, :]
            return sign * np.concatenate([w, twists[..., 3:, :] + cross(w, tool[..., :, None], axis=-2)], axis=-2)

        # ---- parallel module (Eqs 16-21): per limb the projections of its errors' twists on
        # its actuation wrench (normalised so that W . xi_actuated = 1, Eq 18) and on its
        # constraint wrenches (Eq 19); J_e stacks the wrenches.
        act, forces, couples, proj = [], [], [], []
        chains = limb_joint_axes(m, state)
        for k, (chain, W) in enumerate(zip(chains, limb_wrenches(m, state, chains))):
            R, O = chain_frames(chain)
            G = error_twists(R, O, self.components[k])  # (..., n_k, 6)
            xi0 = joint_twists(chain)[..., 0, :]
            wa = W["actuation"] / np.einsum("...i,...i->...", W["actuation"], xi0)[..., None]
            limb_rows = [wa, W["constraint_forces"][..., 0, :]]
            act.append(wa)
            forces.append(limb_rows[1])
            wc = [W["constraint_couples"][..., c, :] * L for c in range(W["constraint_couples"].shape[-2])]
            couples.extend(wc)
            if lstsq:
                limb_rows += wc
            proj.append(np.einsum("...ri,...ei->...re", np.stack(limb_rows, axis=-2), G))  # (..., r_k, n_k)
        rows = act + forces + (couples if lstsq else [])
        Je = np.stack(rows, axis=-2)  # (..., r, 6)
        if lstsq:
            Jinv = np.linalg.solve(np.einsum("...ri,...rj->...ij", Je, Je), np.swapaxes(Je, -1, -2))  # J_e^+
        else:
            Jinv = np.linalg.inv(Je)  # Eq 21: J_e^-1
        r_total = Je.shape[-2]
        incompat = np.zeros(batch + ((r_total if lstsq else 0), n))
        next_couple = 2 * n_limbs
        for k in range(n_limbs):
            idx = [k, n_limbs + k]
            if lstsq:
                n_c = proj[k].shape[-2] - 2
                idx += list(range(next_couple, next_couple + n_c))
                next_couple += n_c
            sl = self._cols[k]
            block = np.einsum("...ir,...re->...ie", Jinv[..., :, idx], proj[k])  # (..., 6, n_k)
            J[..., sl] = terminal(block, 1.0)
            zero = Jinv[..., :, k, None]  # zero offset: right-hand side 1 on the actuation row
            J[..., self._zero_col[k]] = terminal(zero, 1.0)[..., 0]
            if lstsq:
                rhs = np.zeros(batch + (r_total, sl.stop - sl.start))
                rhs[..., idx, :] = proj[k]
                incompat[..., sl] = rhs - np.einsum("...ri,...ie->...re", Je, block)
                e = np.zeros(r_total)
                e[k] = 1.0
                incompat[..., self._zero_col[k]] = e - np.einsum("...ri,...i->...r", Je, zero[..., 0])

        # ---- serial module: worktable error twist (Eq 22), entering the terminal twist
        # with a minus sign (Eq 23: the platform relative to the worktable)
        schain = serial_joint_axes(m, ik.d[..., n_limbs:])
        R, O = chain_frames(schain)
        J[..., self._cols[n_limbs]] = terminal(np.swapaxes(error_twists(R, O, self.components[n_limbs]), -1, -2), -1.0)
        J[..., self._zero_col[n_limbs:]] = terminal(np.swapaxes(joint_twists(schain), -1, -2), -1.0)  # (0, -s)
        return ErrorMap(J=J, errors=self.errors, closure=self.closure, incompatibility=incompat, Je=Je,
                        couple_length=L, tool_point=tool)

    @cached_property
    def _cols(self) -> list[slice]:
        """Columns of each chain's source errors (limbs, then the serial module)."""
        col_of = {e.name: k for k, e in enumerate(self.errors)}
        names = list(self.machine.chain_names)
        out = []
        for limb, comps in zip(names, self.components):
            cols = [col_of[f"d{c}_{limb}_{j}"] for j, cs in enumerate(comps, start=1) for c in cs]
            assert cols == list(range(cols[0], cols[-1] + 1)), "errors of a chain are contiguous"
            out.append(slice(cols[0], cols[-1] + 1))
        return out

    @cached_property
    def actuator_columns(self) -> np.ndarray:
        """Columns of the zero offsets in actuator order d1..d5 (the terminal twist per unit
        displacement of each actuator), shape (n_actuators,)."""
        col = {e.actuator: k for k, e in enumerate(self.errors) if e.kind == "zero_offset"}
        return np.array([col[a] for a in self.machine.actuator_names])

    @cached_property
    def _zero_col(self) -> np.ndarray:
        """Columns of the zero offsets: one per limb, then one per serial axis."""
        return np.array([k for k, e in enumerate(self.errors) if e.kind == "zero_offset"])


def error_directions(machine: Machine) -> dict[str, dict]:
    """Direction of every error in the fixed frame at the home pose (psi = theta = 0).

    Translations: the frame axis the error moves along; rotations: the axis it turns
    about and the point it turns about; zero offsets: the actuator's direction of motion
    (for gantries the tool's motion relative to the workpiece, ISO 841).

    Returns
    -------
    dict
        name -> ``{"direction": [3], "point": [3] or None}``.
    """
    out = {}
    chains = _home_chains(machine)
    names = list(machine.chain_names)
    for limb, chain, comps in zip(names, chains, kept_components(machine)):
        R, O = chain_frames(chain)
        for j, cs in enumerate(comps, start=1):
            for c in cs:
                k = _ROT[c] if c in _ROT else _LIN[c]
                d = R[j - 1][:, k]
                out[f"d{c}_{limb}_{j}"] = {"direction": _clean(d),
                                           "point": _clean(O[j]) if c in _ROT else None}
    for lb in machine.limbs:
        out[f"dw_{lb.name}_1"] = {"direction": _clean(lb.slider_axis), "point": None}
    for k, a in enumerate(machine.serial_chain_axes):
        out[f"dw_{names[-1]}_{k + 1}"] = {"direction": _clean(a.direction), "point": None}
    return out


def _clean(v) -> list[float]:
    v = np.asarray(v, float)
    return [float(round(x, 12)) + 0.0 for x in v]


def minimality(model: ErrorModel, poses) -> dict:
    """Identifiability of the error parameters: singular values of ``J`` stacked over poses.

    Rows are weighted ``(L, L, L, 1, 1, 1)`` (``L`` the couple length) so that rotations
    count as lengths; each column is scaled to unit norm.  An error whose column vanishes
    at every pose has no first-order effect; the rank counts the independent combinations
    of the rest (a minimal model would have rank equal to its number of errors).

    Parameters
    ----------
    model : ErrorModel
    poses : array_like, shape (P, 5)
        Poses ``(psi, theta, x0, y0, z0)``, rad and m (many and varied: the rank is over all).

    Returns
    -------
    dict
        ``rank``, ``n_errors``, ``no_effect`` (names), ``rank_by_module``,
        ``singular_values`` (descending, relative to the largest), ``n_poses``.
    """
    emap = model(poses)
    w = model.twist_weights
    A = (emap.J * w[:, None]).reshape(-1, len(model.errors))
    norm = np.linalg.norm(A, axis=0)
    effect = norm > 1e-9 * norm.max()

    def rank(cols):
        B = A[:, cols & effect]
        if B.shape[1] == 0:
            return 0, np.zeros(0)
        B = B / np.linalg.norm(B, axis=0)
        s = np.linalg.svd(B, compute_uv=False)
        return int((s > 1e-9 * s[0]).sum()), s / s[0]

    everything = np.ones(len(model.errors), bool)
    r, s = rank(everything)
    modules = np.array([e.module for e in model.errors])
    return {
        "closure": model.closure,
        "n_errors": len(model.errors),
        "n_poses": int(np.asarray(poses).reshape(-1, 5).shape[0]),
        "rank": r,
        "no_effect": [e.name for e, ok in zip(model.errors, effect) if not ok],
        "rank_by_module": {mod: rank(modules == mod)[0] for mod in ("parallel", "serial")},
        "singular_values": [float(x) for x in s],
    }
