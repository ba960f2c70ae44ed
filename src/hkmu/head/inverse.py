"""Inverse kinematics, joint axes and wrenches of any head, in the layouts the error model reads.

:func:`inverse_kinematics` assembles the head (:func:`hkmu.head.chains.close_head`) at poses
``(psi, theta, x0, y0, z0)`` and places the worktable with the serial module, returning the same
:class:`~hkmu.geometry.poses.IKResult` as the closed-form path, whose ``state`` is a
:class:`HeadState`.  :func:`joint_axes` and :func:`wrenches` give what
:func:`hkmu.geometry.kinematics.limb_joint_axes` and :func:`hkmu.geometry.kinematics.limb_wrenches` give for the
closed-form class.  Batch first at this level: poses (..., 5).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from hkmu.core.linalg import THREADS, run_chunks, sym_eig3
from hkmu.geometry.poses import (
    REASON_SERIAL_STROKE,
    REASON_TEXT,
    IKResult,
    JointAxes,
    joint_twists,
    serial_displacements,
)
from hkmu.head import chains, mobility
from hkmu.head.topology import Head

if TYPE_CHECKING:
    from hkmu.geometry.machine import Machine


@dataclass(frozen=True, eq=False)
class HeadState:
    """The assembled head at a batch of poses (batch first, fixed frame).

    Attributes
    ----------
    R : (..., 3, 3)  platform orientation.
    p : (..., 3)     platform centre ``O'``, m.
    q : tuple of (..., n_i)  one-DOF joint values per limb (rad; m for P joints).
    d : (..., n_act)  the head's actuator values (its actuated joints in limb order), m.
    closes : (...) bool  the loops closed (residual below :data:`hkmu.head.chains.REACHED`).
    residual : (...)  largest loop residual, m or rad.
    """

    R: np.ndarray
    p: np.ndarray
    q: tuple
    d: np.ndarray
    closes: np.ndarray
    residual: np.ndarray

    def flat(self) -> HeadState:
        """The same state with the batch axes flattened into one, (P, ...)."""
        P = int(np.prod(self.p.shape[:-1], dtype=int))
        return HeadState(R=self.R.reshape(P, 3, 3), p=self.p.reshape(P, 3),
                         q=tuple(q.reshape(P, -1) for q in self.q), d=self.d.reshape(P, -1),
                         closes=self.closes.reshape(P), residual=self.residual.reshape(P))

    def rows(self, index) -> HeadState:
        """The poses ``index`` of a flat state."""
        return HeadState(R=self.R[index], p=self.p[index], q=tuple(q[index] for q in self.q), d=self.d[index],
                         closes=self.closes[index], residual=self.residual[index])


def _batch_first(a: np.ndarray, shape: tuple) -> np.ndarray:
    return np.ascontiguousarray(np.moveaxis(a, -1, 0)).reshape(shape + a.shape[:-1])


def head_state(head: Head, cl: chains.Closure, shape: tuple) -> HeadState:
    """:class:`HeadState` (batch ``shape``) of a closure (batch last)."""
    d = np.stack([cl.q[i][head.limbs[i].actuated_dof] for i in head.actuated_limbs])
    closes = cl.residual < chains.REACHED
    return HeadState(R=_batch_first(cl.R, shape), p=_batch_first(cl.p, shape),
                     q=tuple(_batch_first(q, shape) for q in cl.q), d=_batch_first(d, shape),
                     closes=closes.reshape(shape), residual=cl.residual.reshape(shape))


IK_CHUNK = 8192
"""Poses per chunk of :func:`closure_of_poses` (working arrays of a few MB, in the processor's cache)."""


def closure_of_poses(head: Head, z, psi, theta) -> chains.Closure:
    """:func:`hkmu.head.chains.close_head` of (N,) poses in chunks of :data:`IK_CHUNK` on
    :data:`hkmu.core.linalg.THREADS` threads; the same rows as one call, bit for bit (a row's
    Newton steps are its own)."""
    N = len(z)
    if N <= IK_CHUNK:
        return chains.close_head(head, z, psi, theta)
    parts: dict[int, chains.Closure] = {}

    def work(rows: slice) -> None:
        parts[rows.start] = chains.close_head(head, z[rows], psi[rows], theta[rows])

    run_chunks(N, IK_CHUNK, work, THREADS)
    done = [parts[k] for k in sorted(parts)]

    def cat(get, axis=-1):
        return np.concatenate([get(c) for c in done], axis=axis)

    n_limbs = len(head.limbs)
    return chains.Closure(
        R=cat(lambda c: c.R), p=cat(lambda c: c.p), parasitic=cat(lambda c: c.parasitic),
        q=[cat(lambda c, i=i: c.q[i]) for i in range(n_limbs)],
        chains=[chains.ChainPose(**{f: cat(lambda c, i=i, f=f: getattr(c.chains[i], f))
                                    for f in ("axes", "points", "R", "p", "bodies")}) for i in range(n_limbs)],
        residual=cat(lambda c: c.residual), steps=max(c.steps for c in done))


def inverse_kinematics(machine: Machine, pose: np.ndarray, check: bool = True) -> IKResult:
    """Actuator values d1..d5 for poses ``(psi, theta, x0, y0, z0)`` (..., 5) of a head of joint chains.

    The head closes at ``(z0 - base_height, psi, theta)`` (the parasitic motion solved with it),
    the serial module places the worktable.  With ``check``: reachability and its reasons (no
    closure, strokes, joint limits, singularity) and the joint deflections per limb.
    """

    flat = pose.reshape(-1, 5)
    cl = closure_of_poses(machine.head, flat[:, 4] - machine.base_height, flat[:, 0], flat[:, 1])
    return ik_of_closure(machine, pose, cl, check)


def ik_of_closure(machine: Machine, pose: np.ndarray, cl: chains.Closure, check: bool = True) -> IKResult:
    """:func:`inverse_kinematics` of poses (..., 5) whose closure ``cl`` (batch last, the poses
    flattened) is known, e.g. the one a forward kinematics ended on."""
    head = machine.head
    shape = pose.shape[:-1]
    flat = pose.reshape(-1, 5)
    state = head_state(head, cl, shape)
    d = np.concatenate([state.d, serial_displacements(machine, state.p, pose[..., 2:5])], axis=-1)
    if not check:
        return IKResult(d=d, state=state, reachable=np.ones(shape, bool), reasons=np.zeros(shape, int),
                        joint_angles={})
    reasons = np.where(cl.residual < chains.REACHED, 0, chains.REASON_CLOSURE)
    reasons |= chains.limit_reasons(head, cl.q, cl.chains)
    serial = machine.strokes[head.n_actuators:]
    d_s = d.reshape(-1, d.shape[-1])[:, head.n_actuators:]
    reasons |= np.where(np.any((d_s < serial[:, 0] - 1e-12) | (d_s > serial[:, 1] + 1e-12), axis=-1),
                        REASON_SERIAL_STROKE, 0)
    reasons |= np.where(singular(head, cl, flat[:, 0]), chains.REASON_SINGULAR, 0)
    angles = {"deflections": tuple(_batch_first(q - lb.q_home[:, None], shape)
                                   for q, lb in zip(cl.q, head.limbs, strict=True)),
              "cones": [{k: v.reshape(shape) for k, v in chains.cone_angles(lb, ch).items()}
                        for lb, ch in zip(head.limbs, cl.chains, strict=True)]}
    reasons = reasons.reshape(shape)
    return IKResult(d=d, state=state, reachable=reasons == 0, reasons=reasons, joint_angles=angles)


def singular(head: Head, cl: chains.Closure, psi: np.ndarray) -> np.ndarray:
    """Poses (N,) whose actuators' Jacobian ``d(d) / d(z, L psi, L theta)`` has a condition number
    above :data:`hkmu.head.chains.SINGULAR_CONDITION` (or is not finite)."""

    ok = cl.residual < chains.REACHED
    out = ~ok
    if not ok.any():
        return out
    _, rates = chains.independent_rates(head, cl, psi)
    D = chains.actuator_rates(head, rates)  # (3, 3, N)
    D = D / np.array([1.0, head.couple_length, head.couple_length])[None, :, None]
    S = np.einsum("akn,aln->nkl", D, D)
    with np.errstate(invalid="ignore", divide="ignore"):
        ev = sym_eig3(np.where(np.isfinite(S), S, 0.0))
        cond = np.sqrt(ev[:, 2] / ev[:, 0])
    return out | ~(cond < chains.SINGULAR_CONDITION)


def _closure_of(head: Head, state: HeadState) -> chains.Closure:
    """The chains of a (flat) state, batch last, recomputed from its joint values."""
    q = [np.ascontiguousarray(qi.T) for qi in state.q]
    ch = [chains.chain_forward(head, lb, qi) for lb, qi in zip(head.limbs, q, strict=True)]
    R = np.ascontiguousarray(np.moveaxis(state.R, 0, -1))
    p = np.ascontiguousarray(state.p.T)
    return chains.Closure(R=R, p=p, parasitic=np.zeros((3, p.shape[-1])), q=q, chains=ch,
                          residual=state.residual, steps=0)


def joint_axes(machine: Machine, state) -> list[JointAxes]:
    """The one-DOF joints of every limb at the poses of ``state`` (batch (...)), as
    :class:`~hkmu.geometry.poses.JointAxes` (the local frames of the error model sit on them)."""

    head = machine.head
    batch = state.p.shape[:-1]
    cl = _closure_of(head, state.flat())
    out = []
    for lb, ch in zip(head.limbs, cl.chains, strict=True):
        n = lb.n_dof
        out.append(JointAxes(kinds=lb.kinds, axes=_batch_first(ch.axes, batch).reshape(batch + (n, 3)),
                             points=_batch_first(ch.points, batch).reshape(batch + (n, 3)),
                             origin=np.broadcast_to(lb.joints[0].point, batch + (3,)), end_R=state.R, end_p=state.p,
                             last_x=np.einsum("...ij,j->...i", state.R, lb.last_frame_x),
                             sign=np.ones(n)))
    return out


def wrenches(machine: Machine, chains_: list[JointAxes]) -> list[mobility.LimbWrenches]:
    """Every limb's wrenches at the poses of its joint axes (:func:`joint_axes`)."""
    head = machine.head
    return [mobility.limb_wrenches(lb, joint_twists(ax), head.couple_length)
            for lb, ax in zip(head.limbs, chains_, strict=True)]


def _limit_parts(lb, dev: np.ndarray, cones: dict) -> list[str]:
    """The joint limits one limb breaks, one phrase each (deflections ``dev`` (n,) from home, cone
    angles by S joint index)."""
    parts = []
    for k, j in enumerate(lb.joints):
        vals = dev[lb.joint_of == k]
        where = f"{j.type} joint {k + 1} of limb {lb.name}"
        if j.type == "P" and not j.actuated:
            value = vals[0] + j.value_home
            if not (j.limits[0] - 1e-12 <= value <= j.limits[1] + 1e-12):
                parts.append(f"{where} at {value:.4f} m outside [{j.limits[0]:g}, {j.limits[1]:g}] m")
        elif j.type in "RU":
            for a, (v, lim) in enumerate(zip(vals, j.limits, strict=True)):
                if abs(v) > lim + 1e-12:
                    axis = f" (axis {a + 1})" if j.type == "U" else ""
                    parts.append(f"{where}{axis} at {np.degrees(v):.1f} deg beyond +-{np.degrees(lim):.1f} deg")
        elif j.type == "S" and cones.get(k, 0.0) > j.limits[0] + 1e-12:
            parts.append(f"{where} at a cone angle of {np.degrees(cones[k]):.1f} deg beyond "
                         f"{np.degrees(j.limits[0]):.1f} deg")
    return parts


def explain(machine: Machine, result: IKResult, index=()) -> str:
    """One-line reason for the pose at ``index`` of a head of joint chains ("" when reachable)."""

    code = int(np.asarray(result.reasons)[index])
    if code == 0:
        return ""
    head = machine.head
    parts = []
    if code & chains.REASON_CLOSURE:
        parts.append("the head does not assemble there (its loops do not close)")
    d = np.asarray(result.d)[index]
    for k, (name, (lo, hi)) in enumerate(zip(machine.actuator_names, machine.strokes, strict=True)):
        if np.isfinite(d[k]) and not (lo - 1e-12 <= d[k] <= hi + 1e-12):
            parts.append(f"{name} = {d[k]:.4f} m outside its stroke [{lo:g}, {hi:g}] m")
    angles = result.joint_angles
    for i, lb in enumerate(head.limbs):
        dev = np.asarray(angles["deflections"][i])[index]
        cones = {k: float(np.asarray(v)[index]) for k, v in angles["cones"][i].items()}
        parts += _limit_parts(lb, dev, cones)
    if code & chains.REASON_SINGULAR:
        parts.append(REASON_TEXT[chains.REASON_SINGULAR])
    return "; ".join(parts)


def joint_report(machine: Machine, result: IKResult, index=()) -> list[dict]:
    """Per limb and joint of the pose at ``index``: its deflection from home (deg; a prismatic
    joint's value, m) and an S joint's cone angle, with the limits (``hkmu ik --json``)."""
    head = machine.head
    out = []
    for i, lb in enumerate(head.limbs):
        dev = np.asarray(result.joint_angles["deflections"][i])[index]
        cones = result.joint_angles["cones"][i]
        joints = []
        for k, j in enumerate(lb.joints):
            vals = dev[lb.joint_of == k]
            if j.type == "P":
                row = {"type": "P", "value_m": float(vals[0] + j.value_home), "range_m": list(j.limits)}
            else:
                row = {"type": j.type, "deflection_deg": [float(np.degrees(v)) for v in vals],
                       "limits_deg": [float(np.degrees(x)) for x in j.limits]}
                if j.type == "S":
                    row["cone_deg"] = float(np.degrees(np.asarray(cones[k])[index]))
            joints.append(row)
        out.append({"limb": lb.name, "joints": joints})
    return out
