"""Forward kinematics of any head: the pose of the nominal machine for actuator commands.

Newton's method on ``d(z, psi, theta) = d`` -- the head's actuator values as functions of its free
coordinates, each evaluation a loop closure (:func:`hkmu.head.chains.close_head`, warm-started
from the last one) -- with the Jacobian of :func:`hkmu.head.chains.independent_rates`, a step
halved where it would not reduce the mismatch, rows stopping one by one.  Starting points: the
nearest pose (by its actuator values) of a table of closures over the strokes and +-60 deg of
tilt, built once per geometry.  Batch first at this level: commands (N, 5).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from hkmu.core.linalg import solve_small, sym_eig3
from hkmu.geometry.machine import cached_per_geometry
from hkmu.geometry.poses import NominalFK
from hkmu.head import chains

if TYPE_CHECKING:
    from hkmu.geometry.machine import Machine

START_TILT_DEG = 60.0
START_STEP_DEG = 4.0
START_HEIGHTS = 21


@cached_per_geometry(maxsize=16)
def start_table(machine: Machine):
    """``(z, psi, theta)`` of the starting poses (K, 3) and their actuator values (K, 3) in a k-d
    tree (poses within the joint limits only: another assembly's commands must not start there),
    once per geometry."""
    from scipy.spatial import cKDTree

    from hkmu.geometry.kinematics import inverse_kinematics
    from hkmu.geometry.poses import REASON_SERIAL_STROKE
    from hkmu.head.joints import REASON_STROKE

    head = machine.head
    span = float(np.ptp(machine.strokes[:head.n_actuators]))
    z = np.linspace(head.home_z - span, head.home_z + span, START_HEIGHTS)
    tilt = np.radians(np.arange(-START_TILT_DEG, START_TILT_DEG + 1e-9, START_STEP_DEG))
    Z, PSI, TH = (a.ravel() for a in np.meshgrid(z, tilt, tilt, indexing="ij"))
    zero = np.zeros_like(Z)
    ik = inverse_kinematics(machine, np.stack([PSI, TH, zero, zero, Z + machine.base_height], axis=-1))
    keep = ((ik.reasons & ~(REASON_STROKE | REASON_SERIAL_STROKE)) == 0) & np.isfinite(ik.d).all(axis=-1)
    return cKDTree(ik.d[keep, :head.n_actuators]), np.stack([Z, PSI, TH], axis=-1)[keep]


def _evaluate(machine: Machine, c: np.ndarray, warm) -> tuple[chains.Closure, np.ndarray]:
    """The closure at ``(z, psi, theta)`` (N, 3) and its actuator values (N, n_act)."""
    head = machine.head
    q0, par0 = warm if warm is not None else (None, None)
    cl = chains.close_head(head, c[:, 0], c[:, 1], c[:, 2], q_start=q0, parasitic_start=par0)
    d = np.stack([cl.q[i][head.limbs[i].actuated_dof] for i in head.actuated_limbs], axis=-1)
    return cl, np.where((cl.residual < chains.REACHED)[:, None], d, np.nan)


def _damped_step(machine: Machine, dp, c, step, cl, err):
    """The full Newton step where it reduces the mismatch, else halved up to 12 times; rows without
    any improvement stay.  Only the rows still looking for a step are closed again at each halving;
    when every row takes the full step its closure is the result.  Returns the coordinates, their
    closure, actuator values, mismatch and whether any row moved."""
    alpha = 1.0
    pending = np.ones(len(c), bool)
    new_c = c.copy()
    for k in range(13):
        rows = np.flatnonzero(pending)
        trial = c[rows] + alpha * step[rows]
        cl_t, dc_t = _evaluate(machine, trial, ([q[:, rows] for q in cl.q], cl.parasitic[:, rows]))
        err_t = np.abs(dp[rows] - dc_t).max(axis=-1)
        good = err_t < err[rows]
        if k == 0 and good.all():  # every row takes the full step: its closure is the result
            return trial, cl_t, dc_t, err_t, True
        new_c[rows[good]] = trial[good]
        pending[rows[good]] = False
        if not pending.any():
            break
        alpha = alpha / 2
    cl_n, dc_n = _evaluate(machine, new_c, (cl.q, cl.parasitic))
    err_n = np.abs(dp - dc_n).max(axis=-1)
    return new_c, cl_n, dc_n, np.where(err_n < err, err_n, err), bool((~pending).any())


def nominal_fk(machine: Machine, d, guess=None, *, tol: float, polish: float, max_iter: int = 40) -> NominalFK:
    """Pose of the nominal machine for commands ``d`` (N, 5) (see the module docstring), as
    :class:`hkmu.geometry.poses.NominalFK`."""
    from hkmu.geometry.poses import table_origin

    head = machine.head
    n = head.n_actuators
    d = np.atleast_2d(np.asarray(d, float))
    dp = d[:, :n]
    if guess is None:
        tree, coords = start_table(machine)
        c = coords[tree.query(np.where(np.isfinite(dp), dp, 0.0))[1]].copy()
    else:
        g = np.atleast_2d(np.asarray(guess, float))
        c = np.stack([g[:, 4] - machine.base_height, g[:, 0], g[:, 1]], axis=-1)
    c = np.where(np.isfinite(c), c, 0.0)
    cl, dc = _evaluate(machine, c, None)
    err = np.abs(dp - dc).max(axis=-1)
    iterations = 0
    for iterations in range(1, max_iter + 1):  # noqa: B007 - the count is reported
        if not np.any(~(err < polish)):
            break
        _, rates = chains.independent_rates(head, cl, c[:, 1])
        D = np.moveaxis(chains.actuator_rates(head, rates), -1, 0)  # (N, 3, 3)
        with np.errstate(all="ignore"):
            step = solve_small(np.where(np.isfinite(D), D, 0.0), dp - dc)
        step = np.where(np.isfinite(step), step, 0.0)
        c, cl, dc, err, moved = _damped_step(machine, dp, c, step, cl, err)
        if not moved:
            break
    converged = err < tol
    R = np.ascontiguousarray(np.moveaxis(cl.R, -1, 0))
    p = np.ascontiguousarray(cl.p.T)
    pose = np.concatenate([c[:, 1:3], p - table_origin(machine, d[:, n:])], axis=-1)
    pose[~converged] = np.nan
    return NominalFK(d=d, pose=pose, phi=cl.parasitic[2].copy(), R=R, p=p, mismatch=err, converged=converged,
                     iterations=iterations, closure=cl)


def condition_number(machine: Machine, pose: np.ndarray, closure: chains.Closure | None = None) -> np.ndarray:
    """Condition number of ``d(d) / d(z, L psi, L theta)`` (``L`` the couple length) at poses (N, 5);
    inf where the head does not assemble or is singular.  ``closure``: the head's closure at the
    poses when it is known (a forward kinematics' result), else closed here."""
    head = machine.head
    cl = closure if closure is not None else chains.close_head(head, pose[:, 4] - machine.base_height, pose[:, 0],
                                                               pose[:, 1])
    _, rates = chains.independent_rates(head, cl, pose[:, 0])
    D = chains.actuator_rates(head, rates) / np.array([1.0, head.couple_length, head.couple_length])[None, :, None]
    S = np.einsum("akn,aln->nkl", D, D)
    with np.errstate(divide="ignore", invalid="ignore"):
        ev = sym_eig3(np.where(np.isfinite(S), S, 0.0))
        cond = np.sqrt(ev[:, 2] / ev[:, 0])
    return np.where(np.isfinite(cond) & (ev[:, 0] > 0) & (cl.residual < chains.REACHED), cond, np.inf)


def actuator_twists(machine: Machine, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Platform twists about the fixed origin per unit head actuator (N, 6, n_act), and the platform
    ``R`` (N, 3, 3), ``p`` (N, 3) at poses (N, 5)."""
    head = machine.head
    cl = chains.close_head(head, pose[:, 4] - machine.base_height, pose[:, 0], pose[:, 1])
    twists, rates = chains.independent_rates(head, cl, pose[:, 0])
    D = np.moveaxis(chains.actuator_rates(head, rates), -1, 0)  # (N, n, 3)
    T = np.moveaxis(twists, -1, 0) @ np.linalg.inv(D)  # (N, 6, n)
    return T, np.ascontiguousarray(np.moveaxis(cl.R, -1, 0)), np.ascontiguousarray(cl.p.T)
