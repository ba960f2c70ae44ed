"""Screw-based geometric error model (paper Sec 2.2-2.3, Eqs 12-24).

Pipeline at a batch of poses:

1. local frames of every joint by the rules of Sec 2.2 (:func:`hkmu.model.frames.chain_frames`);
2. the source errors of each frame, from the machine file's lists (the paper's Eqs 13-15)
   or from the three elimination rules (:func:`hkmu.model.frames.eliminate_redundant`);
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

from hkmu.core.linalg import THREADS, run_chunks, stacked_rank
from hkmu.core.screws import cross, shift_twist, to_paper_order
from hkmu.geometry.kinematics import PoseState, home_pose, inverse_kinematics, limb_joint_axes, limb_wrenches
from hkmu.geometry.machine import Machine, MachineFileError, cached_per_geometry
from hkmu.geometry.poses import IKResult, JointAxes, check_poses, joint_twists, serial_joint_axes
from hkmu.model.closure import closure_named
from hkmu.model.frames import axes_intersect, chain_frames, chain_frames_batch_last, eliminate_redundant

MAP_CHUNK = 1024
"""Poses per chunk of :meth:`ErrorModel.from_state` (working arrays of a few MB)."""
MAP_WORKERS = THREADS
"""Threads of :meth:`ErrorModel.from_state` over its chunks (maps of more than one chunk)."""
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
# The list of source errors
# ---------------------------------------------------------------------------------------


def _home_chains(machine: Machine) -> list[JointAxes]:
    ik = inverse_kinematics(machine, home_pose(machine), check=False)
    return limb_joint_axes(machine, ik.state) + [serial_joint_axes(machine, ik.d[machine.n_head_actuators:])]


def _tolerance(machine: Machine, name: str, module: str, component: str) -> float:
    tol = machine.tolerances
    if name in tol.overrides:
        return tol.overrides[name]
    if component == "w":
        return tol.zero_offset
    return tol.angle[module] if component in _ROT else tol.position[module]


def rule_components(machine: Machine) -> list[tuple[tuple[str, ...], ...]]:
    """Components the elimination rules keep, per chain (limbs, then the serial module)."""
    return list(_rule_components(machine))


@cached_per_geometry(maxsize=32)
def _rule_components(machine: Machine) -> tuple[tuple[tuple[str, ...], ...], ...]:
    """:func:`rule_components`, once per machine geometry (every error model and error list of a
    machine asks)."""
    return tuple(eliminate_redundant(ch.kinds, axes_intersect(ch)) for ch in _home_chains(machine))


def kept_components(machine: Machine) -> list[tuple[tuple[str, ...], ...]]:
    """Components used per chain: the machine file's lists where given, else the rules."""
    rules = rule_components(machine)
    files = [lb.errors for lb in machine.head.limbs] + [machine.serial_errors]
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
    limbs = machine.head.limbs
    n_limbs = len(limbs)
    serial_name = machine.chain_names[-1]
    for k, comps in enumerate(kept_components(machine)):
        module = "parallel" if k < n_limbs else "serial"
        limb = limbs[k].name if k < n_limbs else serial_name
        for j, cs in enumerate(comps, start=1):
            for c in cs:
                name = f"d{c}_{limb}_{j}"
                out.append(SourceError(name=name, kind="source", module=module, limb=limb, frame=j, component=c,
                                       unit="rad" if c in _ROT else "m",
                                       tolerance=_tolerance(machine, name, module, c)))
    act = machine.actuator_names
    for a, k in enumerate(machine.head.actuated_limbs):  # dw_<limb>_<frame of the driven joint>
        lb = limbs[k]
        frame = (lb.actuated_dof or 0) + 1
        name = f"dw_{lb.name}_{frame}"
        out.append(SourceError(name=name, kind="zero_offset", module="parallel", limb=lb.name, frame=frame,
                               component="w", unit="m", tolerance=_tolerance(machine, name, "parallel", "w"),
                               actuator=act[a]))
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
    """Where the errors of one chain take their directions and points from the frames.

    ``rot`` / ``lin``: positions (within the chain's errors) of the rotations and of the
    translations; ``*_axis`` / ``*_frame``: the column ``k`` and the frame ``j-1`` of the
    direction ``R_{j-1} e_k``; ``rot_origin``: the frame ``j`` of the point ``O_j``.
    """

    rot: np.ndarray
    lin: np.ndarray
    rot_axis: np.ndarray
    rot_frame: np.ndarray
    rot_origin: np.ndarray
    lin_axis: np.ndarray
    lin_frame: np.ndarray


@lru_cache(maxsize=64)
def _component_index(comps: tuple[tuple[str, ...], ...]) -> _ComponentIndex:
    rot: list[tuple[int, int, int, int]] = []  # (error, axis, frame j-1, frame j)
    lin: list[tuple[int, int, int]] = []
    e = 0
    for j, cs in enumerate(comps, start=1):
        for c in cs:
            if c in _ROT:
                rot.append((e, _ROT[c], j - 1, j))
            else:
                lin.append((e, _LIN[c], j - 1))
            e += 1
    r = np.array(rot, dtype=np.intp).reshape(-1, 4).T
    t = np.array(lin, dtype=np.intp).reshape(-1, 3).T
    return _ComponentIndex(rot=r[0], lin=t[0], rot_axis=r[1], rot_frame=r[2], rot_origin=r[3], lin_axis=t[1],
                           lin_frame=t[2])


def _unit_twists(R: np.ndarray, O: np.ndarray, comps: tuple[tuple[str, ...], ...]) -> np.ndarray:
    """:func:`error_twists` from the frames of :func:`hkmu.model.frames.chain_frames_batch_last`
    (R (3, 3, n+2, B), O (3, n+2, B)), twists first: (6, n_errors, B)."""
    idx = _component_index(tuple(tuple(c) for c in comps))
    G = np.zeros((6, len(idx.rot) + len(idx.lin), R.shape[-1]))
    axis = R[:, idx.rot_axis, idx.rot_frame]  # (3, n_rot, B)
    G[:3, idx.rot] = axis
    G[3:, idx.rot] = cross(O[:, idx.rot_origin], axis, axis=0)
    G[3:, idx.lin] = R[:, idx.lin_axis, idx.lin_frame]
    return G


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
    batch, n2 = R.shape[:-3], R.shape[-3]
    G = _unit_twists(R.reshape(-1, n2, 3, 3).transpose(2, 3, 1, 0), O.reshape(-1, n2, 3).transpose(2, 1, 0), comps)
    return np.ascontiguousarray(G.transpose(2, 1, 0)).reshape(batch + G.shape[1::-1])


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
        self.rule = closure_named(closure)
        self.machine = machine
        self.closure = self.rule.name
        self.couple_length = float(couple_length if couple_length is not None else
                                   machine.head.couple_length)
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

    def at(self, pose, *, workers: int = MAP_WORKERS) -> ErrorMap:
        """Error mapping at poses ``(psi, theta, x0, y0, z0)`` (..., 5), rad and m: :meth:`from_state`
        of their inverse kinematics (no reachability check), solved chunk by chunk on the threads."""
        pose = check_poses(pose)
        flat = pose.reshape(-1, 5)
        n_limbs = self.machine.n_head_actuators

        def states(rows: slice) -> tuple[PoseState, np.ndarray]:
            ik = inverse_kinematics(self.machine, flat[rows], check=False)
            return ik.state, ik.d[:, n_limbs:]

        return self._map(pose.shape[:-1], states, workers)

    def from_state(self, ik: IKResult, *, workers: int = MAP_WORKERS) -> ErrorMap:
        """Error mapping from an :class:`~hkmu.geometry.poses.IKResult` (no reachability check).

        The parallel module's wrenches (Eqs 18-20) and the closure (Eq 21 or least squares)
        give, per limb, the terminal twist per unit error twist of that limb (a 6 x 6 map at
        each pose); applied to the limb's error twists (Eq 17) it gives the limb's columns.
        The serial module's columns are its error twists at the tool point (Eqs 22-23).
        Chunks of ``MAP_CHUNK`` poses on ``workers`` threads (the map does not depend on either).
        """
        state = ik.state.flat()
        d_serial = ik.d.reshape(state.p.shape[0], -1)[:, self.machine.n_head_actuators:]
        return self._map(ik.state.p.shape[:-1], lambda rows: (state.rows(rows), d_serial[rows]), workers)

    def _map(self, batch: tuple[int, ...], states: Callable[[slice], tuple[PoseState, np.ndarray]],
             workers: int) -> ErrorMap:
        """The :class:`ErrorMap` of the poses whose flat rows ``states(rows)`` gives (the limb state
        and the serial axes' displacements)."""
        J, Je, tool = self._evaluate(batch, states, incompatibility=False, workers=workers)
        if self.rule.has_incompatibility:
            def incompat() -> np.ndarray:
                out = self._evaluate(batch, states, incompatibility=True, workers=workers)[0]
                return out.reshape(batch + out.shape[1:])
        else:
            def incompat() -> np.ndarray:
                return np.zeros(batch + (0, len(self.errors)))
        return ErrorMap(J=J.reshape(batch + J.shape[1:]), errors=self.errors, closure=self.closure,
                        Je=Je.reshape(batch + Je.shape[1:]), couple_length=self.couple_length,
                        tool_point=tool.reshape(batch + (3,)), compute_incompatibility=incompat)

    def _evaluate(self, batch: tuple[int, ...], states: Callable[[slice], tuple[PoseState, np.ndarray]],
                  incompatibility: bool, workers: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(J, J_e, tool point)`` at the poses of ``states`` flattened to (P, ...), or with
        ``incompatibility`` (``lstsq``) the residual of the wrench equations (P, r, n) instead
        of ``J``.  Chunks of ``MAP_CHUNK`` poses, whose working arrays stay in the
        processor's cache, on ``workers`` threads (the results do not depend on either)."""
        P, n = int(np.prod(batch, dtype=int)), len(self.errors)
        n_rows = 1 + max(max(r) for r in self._limb_rows)
        out = np.empty((P, n_rows if incompatibility else 6, n))
        Je = np.empty((P, n_rows, 6))
        tool = np.empty((P, 3))
        self._cols, self._zero_col  # noqa: B018 - cached before the threads read them

        def chunk(rows: slice) -> None:
            sub, d_serial = states(rows)
            tool[rows] = self.tool_point(sub.R, sub.p)
            chains = limb_joint_axes(self.machine, sub)
            Je[rows] = self._stacked_wrenches(sub, chains)
            Jinv, Q = self._closure_solve(Je[rows])
            if incompatibility:
                assert Q is not None, "the incompatibility exists for the lstsq closure only"
                out[rows, :, self._cols[-1]] = 0.0  # the serial module's errors do not strain the head
                out[rows, :, self._zero_col[self.machine.n_head_actuators:]] = 0.0
                self._parallel_columns(out[rows], chains, Je[rows], Q)
            else:
                Jt = shift_twist(np.swapaxes(Jinv, -1, -2), tool[rows, None, :])  # (..., r, 6) at the tool point
                self._parallel_columns(out[rows], chains, Je[rows], np.swapaxes(Jt, -1, -2))
                self._serial_columns(out[rows], d_serial, tool[rows])

        run_chunks(P, MAP_CHUNK, chunk, workers)
        return out, Je, tool

    def _stacked_wrenches(self, state: PoseState, chains: list[JointAxes]) -> np.ndarray:
        """``J_e`` (..., r, 6) of Eq 20: per actuated limb the actuation wrench normalised so that
        ``W . xi_actuated = 1`` (Eq 18), then the constraint forces (Eq 19), then the constraint
        couples times the couple length: for ``lstsq`` all of them, for ``paper`` those the closure
        keeps (:func:`hkmu.head.mobility.released_couples`; none of the closed-form class's)."""
        if not self.machine.classic:
            return self._chain_wrenches(chains)
        act, forces, couples = [], [], []
        for chain, W in zip(chains, limb_wrenches(self.machine, state, chains), strict=True):
            wa, wf, wc = W["actuation"], W["constraint_forces"], W["constraint_couples"]
            assert wa is not None and wf is not None and wc is not None, "every P-R-U/S limb is driven"
            # the slider's twist is (0, s): the reciprocal product is the force along s
            work = np.einsum("...i,...i->...", wa[..., 3:], chain.axes[..., 0, :])
            act.append(wa / work[..., None])
            forces.append(wf[..., 0, :])
            couples += [wc[..., c, :] * self.couple_length for c in range(wc.shape[-2])]
        return np.stack(act + forces + (couples if self.rule.keeps_couples else []), axis=-2)

    def _chain_wrenches(self, chains: list[JointAxes]) -> np.ndarray:
        """:meth:`_stacked_wrenches` of a head of joint chains (:mod:`hkmu.head.mobility`)."""
        from hkmu.head.inverse import wrenches

        ws = wrenches(self.machine, chains)
        act = [ws[k].actuation for k in self.machine.head.actuated_limbs]
        forces = [w.forces[..., r, :] for w in ws for r in range(w.forces.shape[-2])]
        couples = [w.couples[..., r, :] * self.couple_length for k, w in enumerate(ws)
                   for r in range(self._released[k], w.couples.shape[-2])]
        return np.stack(act + forces + couples, axis=-2)

    @cached_property
    def _released(self) -> list[int]:
        """Cross-pin couples each limb's rows leave out: those the ``paper`` closure releases, none
        for ``lstsq``."""
        return self.rule.released(self.machine.head)

    def _closure_solve(self, Je: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """Platform twist per unit right-hand side of the wrench equations, (..., 6, r), and for
        ``lstsq`` the residual projector (:meth:`hkmu.model.closure.Closure.solve`)."""
        return self.rule.solve(Je)

    def _parallel_columns(self, out: np.ndarray, chains: list[JointAxes], Je: np.ndarray, X: np.ndarray) -> None:
        """``out[..., cols of limb k] = X[..., :, rows k] @ W_k @ G_k^T`` for every limb, with
        ``W_k`` its rows of ``J_e`` and ``G_k`` its unit error twists; the zero offset of its
        actuator (right-hand side 1 on its actuation row) gets ``X[..., :, k]``.

        With ``X`` the platform's twist at the tool point per unit right-hand side this gives
        the map; with the residual projector ``I - J_e J_e^+`` the incompatibility.
        """
        for k, chain in enumerate(chains):
            rows = self._limb_rows[k]
            G = _unit_twists(*chain_frames_batch_last(chain), self.components[k])  # (6, n_k, P)
            np.matmul(X[..., :, rows] @ Je[..., rows, :], np.ascontiguousarray(G.transpose(2, 0, 1)),
                      out=out[..., self._cols[k]])
            a = self._actuator_of[k]
            if a is not None:
                out[..., self._zero_col[a]] = X[..., :, a]

    def _serial_columns(self, J, d_serial, tool) -> None:
        """Fill the serial module's columns: the worktable's error twists (Eq 22) at the tool
        point, with a minus sign (Eq 23: the platform relative to the worktable)."""
        schain = serial_joint_axes(self.machine, d_serial)
        k = len(self.machine.head.limbs)
        G = _unit_twists(*chain_frames_batch_last(schain), self.components[k])  # (6, n_k, P) about the origin
        G[3:] -= cross(tool.T[:, None, :], G[:3], axis=0)  # ... at the tool point
        np.negative(G.transpose(2, 0, 1), out=J[..., self._cols[k]])
        zero = shift_twist(joint_twists(schain), tool[..., None, :])  # (0, -s): the table moves by -d
        J[..., self._zero_col[self.machine.n_head_actuators:]] = -np.swapaxes(zero, -1, -2)

    @cached_property
    def _limb_rows(self) -> list[list[int]]:
        """Rows of ``J_e`` that belong to each limb: its actuation, its forces, its couples (those kept)."""
        head = self.machine.head
        if self.machine.classic:
            counts = [(1, 1 if self.rule.keeps_couples and lb.joints == "PRU" else 0) for lb in self.machine.limbs]
        else:
            from hkmu.head.mobility import limb_wrenches as chain_wrenches

            home = [chain_wrenches(lb, lb.home_twists, head.couple_length) for lb in head.limbs]
            counts = [(w.forces.shape[-2], w.couples.shape[-2] - self._released[k]) for k, w in enumerate(home)]
        n_act = head.n_actuators
        next_force, next_couple = n_act, n_act + sum(f for f, _ in counts)
        rows = []
        for k, (n_f, n_c) in enumerate(counts):
            a = self._actuator_of[k]
            rows.append(([] if a is None else [a]) + list(range(next_force, next_force + n_f))
                        + list(range(next_couple, next_couple + n_c)))
            next_force += n_f
            next_couple += n_c
        return rows

    @cached_property
    def _actuator_of(self) -> list[int | None]:
        """Each limb's actuator index (its actuation row of ``J_e``), or None for a passive limb."""
        acted = self.machine.head.actuated_limbs
        return [acted.index(k) if k in acted else None for k in range(len(self.machine.head.limbs))]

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
    for k in machine.head.actuated_limbs:  # the driven joint's direction at home
        lb = machine.head.limbs[k]
        j = lb.actuated_dof or 0
        out[f"dw_{lb.name}_{j + 1}"] = {"direction": _clean(chains[k].axes[j]), "point": None}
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
