"""Corrected commands on the exact model: the actuator displacements that put a displaced machine's
tool point and spindle axis on targets (the paper closure), one Newton loop over the loop equations
of :mod:`hkmu.model.exact` and the five target conditions together.

Layout as in :mod:`hkmu.model.exact`: batch last inside the loops, batch first in the results.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hkmu.core.linalg import back_substitute_last as _back_substitute
from hkmu.core.linalg import matvec, solve_small
from hkmu.core.linalg import orthonormal_columns_last as _orthonormal_columns
from hkmu.core.linalg import take_last as _take
from hkmu.core.screws import cross, skew
from hkmu.geometry.poses import check_poses
from hkmu.model.errors import ErrorModel
from hkmu.model.exact import (
    ExactPose,
    _actuated,
    _add_passive,
    _batch_first,
    _Chain,
    _forward,
    _moved,
    _Nominal,
    _nominal,
    _passive_twists,
    _perturbed,
    _pose_error,
    _relative_pose,
    _selection,
)


def tangent_basis(axis: np.ndarray) -> np.ndarray:
    """Two unit vectors normal to unit vectors ``axis`` (N, 3) and to each other, (N, 2, 3)."""
    ref = np.where(np.abs(axis[:, :1]) < 0.9, np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))
    e1 = ref - np.einsum("ni,ni->n", ref, axis)[:, None] * axis
    e1 /= np.linalg.norm(e1, axis=-1, keepdims=True)
    return np.stack([e1, cross(axis, e1)], axis=1)


@dataclass(frozen=True, eq=False)
class ExactCommands:
    """Commands that put a displaced machine's tool on targets, from the exact model.

    Attributes
    ----------
    actuators : (N, 5)  displacements to add to the nominal inverse kinematics of the poses, m.
    pose : ExactPose  the platform at the solution.
    point_residual : (N,)  distance of the tool point from its target, m.
    axis_residual : (N,)  angle of the spindle axis from its target, rad.
    iterations : int
    """

    actuators: np.ndarray
    pose: ExactPose
    point_residual: np.ndarray
    axis_residual: np.ndarray
    iterations: int


def _serial_actuated(serial: _Chain, zero: np.ndarray, dd: np.ndarray) -> np.ndarray:
    """Serial joint deviations (n_joints, n) in chain order: zero offsets (n_joints, n) plus the
    actuators' displacements (n, n_act)."""
    q = zero.copy()
    for j, _, a in serial.zero_cols:
        q[j] += dd[:, a]
    return q


def _target_rows(serial: _Chain, R_T, p_T, tw_s, R_X, p_X, c, s, point, basis):
    """Tool-point and axis residual (n, 5) and their derivatives by the platform twist (n, 5, 6) and
    the gantries (n, 5, n_act), for the exact closure with commands (:func:`exact_commands`).

    ``R_T, p_T, R_X, p_X``: worktable and platform, (3, 3, n) and (3, n); ``tw_s`` (k, 6, n) the
    gantries' twists; ``point`` (n, 3), ``basis`` (n, 2, 3): the targets.  The results batch first.
    """
    R_T, p_T, R_X, p_X = _batch_first(R_T), _batch_first(p_T), _batch_first(R_X), _batch_first(p_X)
    tw_s = np.moveaxis(tw_s, -1, 0)
    n = len(p_X)
    Rt = np.swapaxes(R_T, -1, -2)
    P = p_X + R_X @ c  # tool point, fixed frame
    a_w = R_X @ s
    y = matvec(Rt, P - p_T)
    a = matvec(Rt, a_w)
    res = np.concatenate([y - point, np.einsum("nki,ni->nk", basis, a)], axis=-1)
    D_X = np.zeros((n, 5, 6))
    D_X[:, :3, :3] = -Rt @ skew(P)
    D_X[:, :3, 3:] = Rt
    D_X[:, 3:, :3] = -np.einsum("nki,nij->nkj", basis, Rt @ skew(a_w))
    n_act = 1 + max(act for _, _, act in serial.zero_cols)
    D_g = np.zeros((n, 5, n_act))
    for j, _, act in serial.zero_cols:
        D_g[:, :3, act] = -matvec(Rt, tw_s[:, j, 3:])
    return res, D_X, D_g


def exact_commands(model: ErrorModel, pose, delta, point, axis, *, tol: float = 1e-13, loop_tol: float = 1e-14,
                   max_iter: int = 30) -> ExactCommands:
    """The commands that put the displaced machine's tool point and spindle axis on targets (paper closure).

    One Newton loop solves the loop equations of the exact model (:func:`close_parallel`) and
    the five target conditions together: unknowns the platform, the passive joints and the
    five actuators' displacements from the nominal inverse kinematics of ``pose``; each limb's
    loop is reduced with its reciprocal wrenches (as in :func:`_newton_step`), then the
    platform's step follows from the actuators' and the five target equations (tool point,
    two tangent components of the axis; the roll about the spindle is free) give a 5 x 5
    system.  Rows stop one by one.

    Parameters
    ----------
    model : ErrorModel
        ``paper`` closure; its tool offset places the tool point.
    pose : (N, 5)  nominal poses near the targets (the start), rad and m.
    delta : (N, n_errors) or (n_errors,)  the machine's errors, SI.
    point : (N, 3)  targets of the tool point, worktable frame, m.
    axis : (N, 3)  unit targets of the spindle axis (towards the workpiece), worktable axes.
    tol, loop_tol : float
        Stop when the tool point is within ``tol`` (m) and the axis within ``tol`` (rad) of
        the target and the loops close to ``loop_tol``.

    Returns
    -------
    ExactCommands
    """
    if not model.rule.solves_commands:
        raise ValueError(f"exact_commands solves the paper closure, not {model.closure}; "
                         "use hkmu.calibration.motion.correct")
    delta = np.atleast_2d(np.asarray(delta, float))
    pose = np.atleast_2d(check_poses(pose))
    N = len(pose)
    if len(delta) != 1:
        delta = np.broadcast_to(delta, (N, delta.shape[-1]))
    axis = np.broadcast_to(np.asarray(axis, float), (N, 3))
    state = _CommandSolve(model, _nominal(model, pose), delta, np.broadcast_to(np.asarray(point, float), (N, 3)),
                          tangent_basis(axis / np.linalg.norm(axis, axis=-1, keepdims=True)))
    act = np.arange(N)
    iterations = 0
    for _ in range(max_iter):
        iterations += 1
        ev = state.evaluate(_selection(act, N))
        keep = (state.worst[act] >= loop_tol) | ~(np.abs(ev["r_t"]).max(axis=-1) < tol)
        keep &= np.isfinite(state.worst[act])
        if not keep.any():
            break
        act = act[keep]
        state.update(act, {k: ([None if x is None else _take(x, keep) for x in v] if isinstance(v, list) else v[keep])
                           for k, v in ev.items()})
    return state.result(iterations)


class _CommandSolve:
    """State of :func:`exact_commands`: joints, platform, worktable and commands of every row (the
    joints, platform and worktable batch last)."""

    def __init__(self, model: ErrorModel, nom: _Nominal, delta, point, basis):
        N = len(point)
        self.nominal, self.limbs, self.serial = nom, nom.limbs, nom.serial
        self.point, self.basis, self.N = point, basis, N
        m = model.machine
        self.c, self.s, self.n_act = model.tool_offset * m.spindle_axis, m.spindle_axis, len(m.actuator_names)
        self.frames = [_perturbed(ch, delta) for ch in self.limbs]
        self.s_frames = _perturbed(self.serial, delta)
        self.q = [_actuated(ch, delta, None) for ch in self.limbs]
        self.zero = [None if ch.actuated is None else qq[ch.actuated].copy() for ch, qq in zip(self.limbs, self.q,
                                                                                                   strict=True)]
        self.qs0 = _actuated(self.serial, delta, None)
        self.qv = [np.zeros(N) if ch.virtual_after is not None else None for ch in self.limbs]
        self.dd = np.zeros((N, self.n_act))
        self.R_X, self.p_X = self.limbs[0].R_end.copy(), self.limbs[0].p_end.copy()
        self.R_T, self.p_T = self.serial.R_end.copy(), self.serial.p_end.copy()
        self.res_t = np.full((N, 5), np.nan)
        self.worst = np.zeros(N)

    def evaluate(self, act) -> dict:
        """Loop and target residuals of the rows ``act``, with the twists of their joints."""
        twists, xis, res = [], [], []
        for i, ch in enumerate(self.limbs):
            zero, qv = self.zero[i], self.qv[i]
            if ch.actuated is not None:
                assert zero is not None  # a driven limb has its zero offset
                self.q[i][ch.actuated, act] = zero[act] + self.dd[act, ch.actuator]
            R_i, p_i = self.frames[i]
            R_F, p_F, tw = _forward(ch, _take(R_i, act), _take(p_i, act), _take(self.q[i], act),
                                    None if qv is None else qv[act])
            res.append(_pose_error(R_F, p_F, _take(self.R_X, act), _take(self.p_X, act)))
            twists.append(_passive_twists(ch, tw))
            xis.append(None if ch.driven is None else tw[ch.driven])
        R_s, p_s = self.s_frames
        R_T, p_T, tw_s = _forward(self.serial, _take(R_s, act), _take(p_s, act),
                                  _serial_actuated(self.serial, _take(self.qs0, act), self.dd[act]))
        self.R_T[..., act], self.p_T[..., act] = R_T, p_T
        r_t, D_X, D_g = _target_rows(self.serial, R_T, p_T, tw_s, _take(self.R_X, act), _take(self.p_X, act),
                                     self.c, self.s, self.point[act], self.basis[act])
        self.res_t[act] = r_t
        self.worst[act] = np.max([np.abs(r).max(axis=0) for r in res], axis=0)
        return {"twists": twists, "xis": xis, "res": res, "r_t": r_t, "D_X": D_X, "D_g": D_g}

    def update(self, act, ev: dict) -> None:
        """One Newton step on the rows ``act`` (``ev``: :meth:`evaluate` at those rows)."""
        dX, steps, step_d = _command_step(self.limbs, ev["twists"], ev["xis"], ev["res"], ev["r_t"], ev["D_X"],
                                          ev["D_g"], act, self.n_act)
        self.R_X[..., act], self.p_X[..., act] = _moved(_take(self.R_X, act), _take(self.p_X, act), dX)
        self.dd[act] += step_d
        for i, ch in enumerate(self.limbs):
            _add_passive(ch, self.q[i], self.qv[i], act, steps[i])

    def result(self, iterations: int) -> ExactCommands:
        ex = _relative_pose(self.nominal, self.R_T, self.p_T, self.R_X, self.p_X, self.worst)
        axis_res = np.arcsin(np.clip(np.linalg.norm(self.res_t[:, 3:], axis=-1), 0.0, 1.0))
        return ExactCommands(actuators=self.dd, pose=ex, point_residual=np.linalg.norm(self.res_t[:, :3], axis=-1),
                             axis_residual=axis_res, iterations=iterations)


def _command_step(limbs, twists, xis, res, r_t, D_X, D_g, rows, n_act):
    """Newton step of :func:`exact_commands`: platform twist (6, n), passive joints per limb (m_i, n),
    actuators (n, n_act).

    ``twists`` (m_i, 6, n), ``xis`` (6, n) (the driven joints' twists, None for a passive limb) and
    ``res`` (6, n) per limb; ``r_t``, ``D_X``, ``D_g``: :func:`_target_rows`.
    """
    n = len(rows)
    n_l = sum(ch.actuated is not None for ch in limbs)  # the head's actuators
    W_rows, rhs, bases = [], [], []
    for ch, tw, r in zip(limbs, twists, res, strict=True):
        Q, U = _orthonormal_columns(np.ascontiguousarray(np.swapaxes(tw, 0, 1)))
        W0 = _take(ch.wrenches, rows)
        W = np.moveaxis(W0 - np.einsum("amn,wmn->awn", np.einsum("awn,wmn->amn", W0, Q), Q), -1, 0)  # (n, k, 6)
        W_rows.append(W)
        rhs.append(np.einsum("nwi,in->nw", W, r))
        bases.append((Q, U))
    B = np.zeros((n, sum(W.shape[1] for W in W_rows), n_l))  # the loops' rows per unit head actuator
    start = 0
    for ch, W, xi in zip(limbs, W_rows, xis, strict=True):
        if ch.actuator is not None:
            B[:, start:start + W.shape[1], ch.actuator] = np.einsum("nwi,in->nw", W, xi)
        start += W.shape[1]
    # loops: M dX = W r + B dd_parallel  ->  dX = x0 + X1 dd_parallel
    sol = solve_small(np.concatenate(W_rows, axis=1), np.concatenate([np.concatenate(rhs, axis=1)[..., None], B],
                                                                     axis=-1))
    x0, X1 = sol[..., 0], sol[..., 1:]
    # targets: r_t + D_X dX + D_g dd = 0
    A = D_g.copy()
    A[:, :, :n_l] += D_X @ X1
    step_d = solve_small(A, -(r_t + np.einsum("nkj,nj->nk", D_X, x0)))
    dX = (x0 + np.einsum("nij,nj->ni", X1, step_d[:, :n_l])).T  # (6, n)
    steps = []
    for ch, (Q, U), r, xi in zip(limbs, bases, res, xis, strict=True):
        rest = dX - r if ch.actuator is None else dX - r - xi * step_d[:, ch.actuator]
        steps.append(_back_substitute(U, np.einsum("wmn,wn->mn", Q, rest)))
    return np.ascontiguousarray(dX), steps, step_d


