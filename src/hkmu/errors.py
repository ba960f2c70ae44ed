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

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property, lru_cache

import numpy as np

from .kinematics import (
    IKResult,
    JointAxes,
    LimbState,
    home_pose,
    inverse_kinematics,
    joint_twists,
    limb_joint_axes,
    limb_wrenches,
    serial_joint_axes,
)
from .linalg import stacked_rank
from .machine import COMPONENTS, Machine, MachineFileError
from .screws import cross, shift_twist, to_paper_order

CLOSURES = ("paper", "lstsq")
MAP_CHUNK = 1024
"""Poses per chunk of :meth:`ErrorModel.from_state` (working arrays of a few MB)."""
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
    direction, foot, distance, parallel = _skew_normal(p1, d1, p2, d2, eps)
    if np.any(parallel):
        _parallel_normal(p1 if ref1 is None else ref1, p2, d2, parallel, direction, foot, distance, eps)
    return direction, foot, distance


def _skew_normal(p1, d1, p2, d2, eps: float):
    """:func:`common_normal` of lines that are not parallel, and which are parallel, (...) bool
    (where they are, the direction, foot and distance returned are meaningless)."""
    c = cross(d1, d2)
    nc = np.linalg.norm(c, axis=-1)
    parallel = nc < eps
    w = p2 - p1
    b = _dot(d1, d2)
    wd1 = _dot(w, d1)
    t2 = (b * wd1 - _dot(w, d2)) / np.where(parallel, 1.0, 1.0 - b**2)
    foot = p2 + t2[..., None] * d2
    r = foot - (p1 + (wd1 + t2 * b)[..., None] * d1)
    dist = np.linalg.norm(r, axis=-1)
    direction = c / np.where(parallel, 1.0, nc)[..., None]
    flip = (dist > eps) & (_dot(r, direction) < 0)  # from line 1 to line 2
    return np.where(flip[..., None], -direction, direction), foot, dist, parallel


def _parallel_normal(ref1, p2, d2, parallel, direction, foot, distance, eps: float) -> None:
    """Overwrite, where the lines are ``parallel``, the common normal by the perpendicular from
    ``ref1`` (a point of line 1) to line 2 (arrays of :func:`_skew_normal`, in place)."""
    foot_par = p2 + _dot(ref1 - p2, d2)[..., None] * d2
    perp = foot_par - ref1
    dist_par = np.linalg.norm(perp, axis=-1)
    P = parallel[..., None]
    np.copyto(direction, perp / np.where(dist_par > eps, dist_par, 1.0)[..., None], where=P)
    np.copyto(foot, foot_par, where=P)
    np.copyto(distance, dist_par, where=parallel)


def chain_frames(chain: JointAxes) -> tuple[np.ndarray, np.ndarray]:
    """Local frames of a chain by the rules of Sec 2.2, at a batch of poses.

    ``z_j`` along joint ``j``; ``x_j`` along the common normal of ``z_j`` and ``z_{j+1}``
    (for the last joint: the machine's ``last_frame_x`` made normal to ``z_n``);
    ``O_1`` at the chain's origin (``A_i`` or ``P1``); ``O_j`` (j > 1) where the common
    normal ``x_{j-1}`` meets ``z_j``; ``y = z x x``.  Frame 0 is ``O-xyz``; frame ``n+1``
    is the chain's end (the platform ``O'`` or the worktable ``P``).  For parallel axes
    ``j-1, j`` the common normal is the one through ``O_{j-1}``.

    Returns
    -------
    R : ndarray (..., n + 2, 3, 3)
        Orientations of frames 0 .. n+1 in the fixed frame (columns x, y, z).
    O : ndarray (..., n + 2, 3)
        Origins of frames 0 .. n+1, m.
    """
    n = len(chain.kinds)
    z, pts = chain.axes, chain.points
    batch = z.shape[:-2]
    R = np.empty(batch + (n + 2, 3, 3))
    O = np.empty(batch + (n + 2, 3))
    x = np.empty(batch + (n, 3))
    O[..., 0, :] = 0.0
    O[..., 1, :] = chain.origin
    if n > 1:  # every pair of consecutive axes at once, then the parallel pairs in order
        xs, O[..., 2:n + 1, :], dist, parallel = _skew_normal(pts[..., :-1, :], z[..., :-1, :], pts[..., 1:, :],
                                                              z[..., 1:, :], 1e-9)
        for j in np.flatnonzero(parallel.reshape(-1, n - 1).any(axis=0)):  # the normal through O_j
            _parallel_normal(O[..., j + 1, :], pts[..., j + 1, :], z[..., j + 1, :], parallel[..., j], xs[..., j, :],
                             O[..., j + 2, :], dist[..., j], 1e-9)
        x[..., :-1, :] = xs
    lx, zn = chain.last_x, z[..., n - 1, :]
    x[..., n - 1, :] = _unit(lx - _dot(lx, zn)[..., None] * zn)
    R[..., 0, :, :] = np.eye(3)
    R[..., 1:n + 1, :, 0] = x
    R[..., 1:n + 1, :, 1] = cross(z, x)
    R[..., 1:n + 1, :, 2] = z
    R[..., n + 1, :, :] = chain.end_R
    O[..., n + 1, :] = chain.end_p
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
    out: list[tuple[str, ...]] = [COMPONENTS]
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


def _home_chains(machine: Machine) -> list[JointAxes]:
    ik = inverse_kinematics(machine, home_pose(machine), check=False)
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
    return [f if f is not None else r for f, r in zip(files, rules, strict=True)]


def rule_differences(machine: Machine) -> dict[str, list[str]]:
    """Errors where the rules and the machine file's lists differ.

    Returns ``{"rules_only": [...], "file_only": [...]}`` (error names).
    """
    names = list(machine.chain_names)
    rules_only, file_only = [], []
    for limb, r, k in zip(names, rule_components(machine), kept_components(machine), strict=True):
        for j, (rc, kc) in enumerate(zip(r, k, strict=True), start=1):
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
        raise MachineFileError(machine.tolerances.source or machine.source, f"tolerances.errors.{unknown[0]}",
                               "not an error of this machine (hkmu errors lists them)")
    return tuple(out)


# ---------------------------------------------------------------------------------------
# Twists of unit source errors (Eq 17)
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class _ComponentIndex:
    """Where the errors of one chain take their directions and points from the flattened frames.

    ``rot`` / ``lin``: positions (within the chain's errors) of the rotations and of the
    translations; ``rot_dir`` / ``lin_dir`` (k, 3): indices of ``R_{j-1} e_k`` in
    ``R.reshape(..., -1)``; ``rot_point`` (k, 3): indices of ``O_j`` in ``O.reshape(..., -1)``.
    """

    rot: np.ndarray
    lin: np.ndarray
    rot_dir: np.ndarray
    lin_dir: np.ndarray
    rot_point: np.ndarray


@lru_cache(maxsize=64)
def _component_index(comps: tuple[tuple[str, ...], ...]) -> _ComponentIndex:
    rot, lin, rot_dir, lin_dir, rot_point = [], [], [], [], []
    e = 0
    for j, cs in enumerate(comps, start=1):
        for c in cs:
            column = [9 * (j - 1) + 3 * i + (_ROT[c] if c in _ROT else _LIN[c]) for i in range(3)]  # of R_{j-1}
            if c in _ROT:
                rot.append(e)
                rot_dir.append(column)
                rot_point.append([3 * j + i for i in range(3)])
            else:
                lin.append(e)
                lin_dir.append(column)
            e += 1
    arr = lambda v: np.array(v, dtype=np.intp).reshape(len(v), -1)  # noqa: E731
    return _ComponentIndex(rot=np.array(rot, dtype=np.intp), lin=np.array(lin, dtype=np.intp), rot_dir=arr(rot_dir),
                           lin_dir=arr(lin_dir), rot_point=arr(rot_point))


def error_twist_parts(R: np.ndarray, O: np.ndarray, comps) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    r"""The nonzero parts of the unit error twists of one chain (see :func:`error_twists`), as columns.

    Returns
    -------
    rot_axis : (..., 3, n_rot)
        :math:`R_{j-1} e_k` of the rotation errors (their angular part).
    rot_moment : (..., 3, n_rot)
        :math:`O_j \times R_{j-1} e_k` (their linear part).
    lin_dir : (..., 3, n_lin)
        :math:`R_{j-1} e_k` of the translation errors (their linear part; no angular part).

    Rotations and translations each in the chain's error order (``_component_index``).
    Columns, not rows: the maps applied to them (:meth:`ErrorModel._apply`) multiply
    contiguous matrices.
    """
    idx = _component_index(tuple(tuple(c) for c in comps))
    batch = R.shape[:-3]
    Rf = R.reshape(batch + (-1,))
    rot_axis = np.take(Rf, idx.rot_dir.T, axis=-1)
    rot_moment = cross(np.take(O.reshape(batch + (-1,)), idx.rot_point.T, axis=-1), rot_axis, axis=-2)
    return rot_axis, rot_moment, np.take(Rf, idx.lin_dir.T, axis=-1)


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
    idx = _component_index(tuple(tuple(c) for c in comps))
    rot_axis, rot_moment, lin_dir = error_twist_parts(R, O, comps)
    G = np.zeros(R.shape[:-3] + (len(idx.rot) + len(idx.lin), 6))
    G[..., idx.rot, :3] = np.swapaxes(rot_axis, -1, -2)
    G[..., idx.rot, 3:] = np.swapaxes(rot_moment, -1, -2)
    G[..., idx.lin, 3:] = np.swapaxes(lin_dir, -1, -2)
    return G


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
        error the overconstrained head cannot follow; zeros (r = 0) for ``paper``.
        Computed when first read.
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
    Je: np.ndarray
    couple_length: float
    tool_point: np.ndarray
    compute_incompatibility: Callable[[], np.ndarray] = field(repr=False)

    @cached_property
    def incompatibility(self) -> np.ndarray:
        return self.compute_incompatibility()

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
        """``J`` with rows ``(dx, dy, dz, dpsi, dtheta, dphi)`` as in the paper, (..., 6, n)."""
        return np.swapaxes(to_paper_order(np.swapaxes(self.J, -1, -2)), -1, -2)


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

    def from_state(self, ik: IKResult) -> ErrorMap:
        """Error mapping from an :class:`~hkmu.kinematics.IKResult` (no reachability check).

        The parallel module's wrenches (Eqs 18-20) and the closure (Eq 21 or least squares)
        give, per limb, the terminal twist per unit error twist of that limb (a 6 x 6 map at
        each pose); applied to the limb's error twists (Eq 17) it gives the limb's columns.
        The serial module's columns are its error twists at the tool point (Eqs 22-23).
        """
        batch = ik.state.p.shape[:-1]
        J, Je, tool = self._evaluate(ik, incompatibility=False)
        if self.closure == "lstsq":
            def incompat() -> np.ndarray:
                out = self._evaluate(ik, incompatibility=True)[0]
                return out.reshape(batch + out.shape[1:])
        else:
            def incompat() -> np.ndarray:
                return np.zeros(batch + (0, len(self.errors)))
        return ErrorMap(J=J.reshape(batch + J.shape[1:]), errors=self.errors, closure=self.closure,
                        Je=Je.reshape(batch + Je.shape[1:]), couple_length=self.couple_length,
                        tool_point=tool.reshape(batch + (3,)), compute_incompatibility=incompat)

    def _evaluate(self, ik: IKResult, incompatibility: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(J, J_e, tool point)`` at the poses of ``ik`` flattened to (P, ...), or with
        ``incompatibility`` (``lstsq``) the residual of the wrench equations (P, r, n) instead
        of ``J``.  Chunks of ``MAP_CHUNK`` poses, whose working arrays stay in the
        processor's cache (the results do not depend on the chunking)."""
        state = ik.state.flat()
        P, n = state.p.shape[0], len(self.errors)
        d_serial = ik.d.reshape(P, -1)[:, len(self.machine.limbs):]
        tool = self.tool_point(state.R, state.p)
        n_rows = 1 + max(max(r) for r in self._limb_rows)
        out = np.empty((P, n_rows if incompatibility else 6, n))
        Je = np.empty((P, n_rows, 6))
        for start in range(0, P, MAP_CHUNK):
            rows = slice(start, min(start + MAP_CHUNK, P))
            sub = state.rows(rows)
            chains = limb_joint_axes(self.machine, sub)
            Je[rows] = self._stacked_wrenches(sub, chains)
            Jinv, Q = self._closure_solve(Je[rows])
            if incompatibility:
                assert Q is not None, "the incompatibility exists for the lstsq closure only"
                out[rows, :, self._cols[-1]] = 0.0  # the serial module's errors do not strain the head
                out[rows, :, self._zero_col[len(chains):]] = 0.0
                self._parallel_columns(out[rows], chains, Je[rows], Q)
            else:
                Jt = shift_twist(np.swapaxes(Jinv, -1, -2), tool[rows, None, :])  # (..., r, 6) at the tool point
                self._parallel_columns(out[rows], chains, Je[rows], np.swapaxes(Jt, -1, -2))
                self._serial_columns(out[rows], d_serial[rows], tool[rows])
        return out, Je, tool

    def _stacked_wrenches(self, state: LimbState, chains: list[JointAxes]) -> np.ndarray:
        """``J_e`` (..., r, 6) of Eq 20: per limb the actuation wrench normalised so that
        ``W . xi_actuated = 1`` (Eq 18), then the constraint forces (Eq 19), then -- for
        ``lstsq`` -- the constraint couples times the couple length."""
        act, forces, couples = [], [], []
        for chain, W in zip(chains, limb_wrenches(self.machine, state, chains), strict=True):
            # the slider's twist is (0, s): the reciprocal product is the force along s
            work = np.einsum("...i,...i->...", W["actuation"][..., 3:], chain.axes[..., 0, :])
            act.append(W["actuation"] / work[..., None])
            forces.append(W["constraint_forces"][..., 0, :])
            couples += [W["constraint_couples"][..., c, :] * self.couple_length
                        for c in range(W["constraint_couples"].shape[-2])]
        return np.stack(act + forces + (couples if self.closure == "lstsq" else []), axis=-2)

    def _closure_solve(self, Je: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """Platform twist per unit right-hand side of the wrench equations, (..., 6, r).

        ``paper``: :math:`J_e^{-1}` (Eq 21), no residual.  ``lstsq``: :math:`J_e^+` and the
        residual projector :math:`I - J_e J_e^+` (..., r, r): the part of a right-hand side
        the overconstrained head cannot follow.
        """
        if self.closure == "paper":
            return np.linalg.inv(Je), None
        Jinv = np.linalg.solve(np.einsum("...ri,...rj->...ij", Je, Je), np.swapaxes(Je, -1, -2))
        return Jinv, np.eye(Je.shape[-2]) - Je @ Jinv

    def _parallel_columns(self, out: np.ndarray, chains: list[JointAxes], Je: np.ndarray, X: np.ndarray) -> None:
        """``out[..., cols of limb k] = X[..., :, rows k] @ W_k @ G_k^T`` for every limb, with
        ``W_k`` its rows of ``J_e`` and ``G_k`` its unit error twists; the zero offset of its
        actuator (right-hand side 1 on its actuation row) gets ``X[..., :, k]``.

        With ``X`` the platform's twist at the tool point per unit right-hand side this gives
        the map; with the residual projector ``I - J_e J_e^+`` the incompatibility.
        """
        for k, chain in enumerate(chains):
            rows = self._limb_rows[k]
            self._apply(out, X[..., :, rows] @ Je[..., rows, :], chain_frames(chain), k)
            out[..., self._zero_col[k]] = X[..., :, k]

    def _serial_columns(self, J, d_serial, tool) -> None:
        """Fill the serial module's columns: the worktable's error twists (Eq 22) at the tool
        point, with a minus sign (Eq 23: the platform relative to the worktable)."""
        schain = serial_joint_axes(self.machine, d_serial)
        k = len(self.machine.limbs)
        idx = self._component_index[k]
        rot_axis, rot_moment, lin_dir = error_twist_parts(*chain_frames(schain), self.components[k])
        cols = self._cols[k].start
        rot = np.empty(rot_axis.shape[:-2] + (6, rot_axis.shape[-1]))  # -(w, m + w x tool): at the tool point
        np.negative(rot_axis, out=rot[..., :3, :])
        np.subtract(cross(tool[..., :, None], rot_axis, axis=-2), rot_moment, out=rot[..., 3:, :])
        J[..., cols + idx.rot] = rot
        J[..., :3, cols + idx.lin] = 0.0
        J[..., 3:, cols + idx.lin] = -lin_dir
        zero = shift_twist(joint_twists(schain), tool[..., None, :])  # (0, -s): the table moves by -d
        J[..., self._zero_col[k:]] = -np.swapaxes(zero, -1, -2)

    def _apply(self, out: np.ndarray, N: np.ndarray, frames: tuple[np.ndarray, np.ndarray], k: int) -> None:
        """``out[..., cols of chain k] = N @ G_k^T``: a map N (..., m, 6) of twists applied to the
        unit error twists G_k of chain ``k`` (:func:`error_twists`), rotations and translations
        apart (a translation's twist has no angular part)."""
        idx = self._component_index[k]
        rot_axis, rot_moment, lin_dir = error_twist_parts(frames[0], frames[1], self.components[k])
        cols = self._cols[k].start
        out[..., cols + idx.rot] = N @ np.concatenate([rot_axis, rot_moment], axis=-2)
        out[..., cols + idx.lin] = N[..., 3:] @ lin_dir

    @cached_property
    def _component_index(self) -> list[_ComponentIndex]:
        return [_component_index(tuple(tuple(c) for c in comps)) for comps in self.components]

    @cached_property
    def _limb_rows(self) -> list[list[int]]:
        """Rows of ``J_e`` that belong to each limb: its actuation, its force, its couples (lstsq)."""
        limbs = self.machine.limbs
        n = len(limbs)
        rows, next_couple = [], 2 * n
        for k, limb in enumerate(limbs):
            r = [k, n + k]
            if self.closure == "lstsq" and limb.joints == "PRU":
                r.append(next_couple)
                next_couple += 1
            rows.append(r)
        return rows

    @cached_property
    def _cols(self) -> list[slice]:
        """Columns of each chain's source errors (limbs, then the serial module)."""
        col_of = {e.name: k for k, e in enumerate(self.errors)}
        names = list(self.machine.chain_names)
        out = []
        for limb, comps in zip(names, self.components, strict=True):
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
    for limb, chain, comps in zip(names, chains, kept_components(machine), strict=True):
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
    r, s, _ = stacked_rank(A, effect)
    modules = np.array([e.module for e in model.errors])
    return {
        "closure": model.closure,
        "n_errors": len(model.errors),
        "n_poses": int(np.asarray(poses).reshape(-1, 5).shape[0]),
        "rank": r,
        "no_effect": [e.name for e, ok in zip(model.errors, effect, strict=True) if not ok],
        "rank_by_module": {mod: stacked_rank(A, (modules == mod) & effect)[0] for mod in ("parallel", "serial")},
        "singular_values": [float(x) for x in s],
    }
