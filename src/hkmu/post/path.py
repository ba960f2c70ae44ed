"""Path control between corrected points: how far the machine strays from the intended path
between two points, and the points to insert so that it stays within the tolerances.

**The intended motion** between two CL points ``a`` and ``b`` (what CAM meant): the tool point
on the straight segment ``q(u) = q_a + u (q_b - q_a)`` and the tool axis along the great-circle
arc ``t(u) = slerp(t_a, t_b, u)``, ``u`` in [0, 1].

**The machine's motion** over the same block, ``s`` in [0, 1]: the controller interpolates
something and the built machine's exact model turns the commands into the actual tool point
``C(s)`` and axis ``A(s)``.  Two controllers (:data:`CONTROLLERS`):

* ``"joint"``: a joint-space program (G-code of actuator words) -- the five actuators move by
  linear interpolation, ``d(s) = d_a + s (d_b - d_a)``;
* ``"nominal"``: a controller running the nominal kinematics on pre-compensated CL data -- it
  interpolates the CL it is given (point linearly, axis by slerp) and commands the nominal
  inverse kinematics of it.

**The deviation** at ``s`` is measured from the nearest intended state: ``u*(s)`` minimises
``|C - q(u)|^2 / tol_p^2 + |A - t(u)|^2 / tol_a^2`` (two Gauss-Newton steps from ``u = s``,
clipped to [0, 1]), so a tool running ahead of or behind the intended state along the path
is not counted as off the path, and a pure reorientation or a pure translation is measured
the same way.  The tool-point deviation is ``|C(s) - q(u*)|`` (m), the axis deviation the
angle between ``A(s)`` and ``t(u*)`` (rad).

**The maximum over a block** (:func:`block_deviation`): the exact model at ``s = 1/4, 1/2, 3/4``;
each deviation vector is fitted by ``s (1 - s) (c0 + c1 s + c2 s^2)`` (it vanishes at the
corrected ends); the fit's largest norm on a grid of 65 values of ``s`` is located and the exact
model evaluated there too (unless everything stays below :data:`VERIFY_BELOW` of the
tolerances).  The block's deviation is the largest of the fit's maximum and the exact values;
``tests/test_post_path.py`` checks it against dense sampling.

**Subdivision** (:func:`control_path`): a block over either tolerance is cut into ``n`` equal
parts of the intended motion, ``n = ceil(1.2 sqrt(max(dev_p / tol_p, dev_a / tol_a)))`` (the
deviation of an interpolated chord falls with the square of its length); the new points are
corrected with the exact model and the new blocks checked again, until every block is within
both tolerances.

Shapes: ``N`` blocks, ``K`` samples per block.  Lengths in m, angles in rad; points and axes
in the worktable frame, axes as spindle axes (towards the workpiece).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from hkmu.calibration.motion import Correction, correct, forward_kinematics, nominal_fk, targets_from_cl
from hkmu.core.screws import slerp
from hkmu.geometry.kinematics import inverse_kinematics

CONTROLLERS = ("joint", "nominal")
"""How the controller interpolates between points: actuator values (``joint``) or nominal CL (``nominal``)."""
SAMPLES = np.array([0.25, 0.5, 0.75])
"""The values of ``s`` at which every block is evaluated with the exact model."""
FIT_GRID = np.linspace(0.0, 1.0, 65)
"""The values of ``s`` at which the fitted deviation is searched for its maximum."""
SPLIT_MARGIN = 1.2
"""Blocks are cut into ``ceil(SPLIT_MARGIN sqrt(ratio))`` parts, ``ratio`` the deviation over the tolerance."""
VERIFY_BELOW = 0.25
"""A block whose three samples and fit all stay below this share of both tolerances is not evaluated
again at the fit's maximum (an error of the fit four times its value would be needed to exceed them)."""
MAX_ROUNDS = 12
"""Subdivision rounds before a block that still exceeds the tolerance is reported as such."""
MAX_PARTS = 256
"""Most parts one block is cut into in one round."""


def _fit_basis(s: np.ndarray) -> np.ndarray:
    s = np.asarray(s, float)[:, None]
    return s * (1.0 - s) * s ** np.arange(3)


_FIT_ON_GRID = _fit_basis(FIT_GRID) @ np.linalg.inv(_fit_basis(SAMPLES))  # (65, 3): samples -> fitted values


@dataclass(frozen=True, eq=False)
class Tolerance:
    """Path tolerances: tool point (m) and tool axis (rad)."""

    point_m: float = 2e-6
    axis_rad: float = math.radians(0.01)


@dataclass(eq=False)
class Waypoints:
    """Corrected points of a program, growing as points are inserted.

    Attributes
    ----------
    point, axis : (M, 3)  intended tool point (m) and spindle axis.
    d : (M, 5)  corrected commands, m.
    pose : (M, 5)  nominal pose of ``d`` (a start for forward kinematics).
    cl_point, cl_axis : (M, 3)  the nominal machine's tool point and spindle axis at ``d``: the
        pre-compensated CL of a nominal controller.
    nominal_d : (M, 5)  the nominal inverse kinematics of the intended point (uncorrected), m.
    """

    point: np.ndarray
    axis: np.ndarray
    d: np.ndarray
    pose: np.ndarray
    cl_point: np.ndarray
    cl_axis: np.ndarray
    nominal_d: np.ndarray

    def __len__(self) -> int:
        return len(self.point)

    def extend(self, other: Waypoints) -> np.ndarray:
        """Append ``other``'s rows; returns their indices."""
        start = len(self)
        for f in ("point", "axis", "d", "pose", "cl_point", "cl_axis", "nominal_d"):
            setattr(self, f, np.concatenate([getattr(self, f), getattr(other, f)]))
        return np.arange(start, len(self))


def corrected_waypoints(built, point, axis, offset: float) -> tuple[Waypoints, Correction]:
    """Correct intended points ``point`` (N, 3) with spindle axes ``axis`` (N, 3) on a built machine.

    Rows that cannot be corrected keep NaN commands; the :class:`Correction` says why.
    """
    m = built.machine
    targets = targets_from_cl(m, point, -np.asarray(axis, float), offset)
    corr = correct(built, targets)
    ok = np.isfinite(corr.pose).all(axis=-1)
    cl_point = np.full_like(targets.point, np.nan)
    cl_axis = np.full_like(targets.point, np.nan)
    if ok.any():
        fk = nominal_fk(m, corr.d[ok], corr.pose[ok])
        cl_axis[ok] = fk.R @ m.spindle_axis
        cl_point[ok] = fk.pose[:, 2:5] + offset * cl_axis[ok]
    wp = Waypoints(point=targets.point, axis=targets.axis, d=corr.d, pose=corr.pose, cl_point=cl_point,
                   cl_axis=cl_axis, nominal_d=corr.nominal_d)
    return wp, corr


# ---------------------------------------------------------------------------------------
# the machine's motion over a block
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class BlockMotion:
    """The built machine over blocks at samples ``s``: tool point, axis (N, K, 3), flags (N, K)."""

    point: np.ndarray
    axis: np.ndarray
    reasons: np.ndarray
    reason: list = field(repr=False)
    d: np.ndarray = field(repr=False)


Motion = Callable[[Waypoints, np.ndarray, np.ndarray, np.ndarray], BlockMotion]
"""``motion(waypoints, ia, ib, s)``: the machine over blocks ``ia -> ib`` (N,) at parameters ``s`` (N, K)."""


def _moved(built, d: np.ndarray, guess: np.ndarray, offset: float, shape: tuple) -> BlockMotion:
    m = built.machine
    flat_d, flat_g = d.reshape(-1, 5), guess.reshape(-1, 5)
    fk = nominal_fk(m, flat_d, flat_g)
    mo = forward_kinematics(built, flat_d, offset, nominal=fk)
    return BlockMotion(point=mo.tool_point().reshape(*shape, 3), axis=mo.tool_axis().reshape(*shape, 3),
                       reasons=mo.reasons.reshape(shape), reason=mo.reason, d=d)


def joint_motion(built, offset: float) -> Motion:
    """The machine's motion when the controller interpolates the five actuators linearly."""

    def motion(wp: Waypoints, ia, ib, s) -> BlockMotion:
        w = s[..., None]
        d = wp.d[ia, None, :] + w * (wp.d[ib] - wp.d[ia])[:, None, :]
        guess = wp.pose[ia, None, :] + w * (wp.pose[ib] - wp.pose[ia])[:, None, :]
        return _moved(built, d, guess, offset, s.shape)

    return motion


def nominal_motion(built, offset: float) -> Motion:
    """The machine's motion when a nominal controller interpolates pre-compensated CL data."""
    m = built.machine

    def motion(wp: Waypoints, ia, ib, s) -> BlockMotion:
        n, K = s.shape
        point = wp.cl_point[ia, None, :] + s[..., None] * (wp.cl_point[ib] - wp.cl_point[ia])[:, None, :]
        axis, _ = slerp(wp.cl_axis[ia, None, :], wp.cl_axis[ib, None, :], s)
        t = targets_from_cl(m, point.reshape(-1, 3), -axis.reshape(-1, 3), offset)
        d = np.full((n * K, 5), np.nan)
        ok = np.isfinite(t.pose).all(axis=-1)
        if ok.any():
            d[ok] = inverse_kinematics(m, t.pose[ok], check=False).d
        guess = np.where(ok[:, None], t.pose, 0.0)
        return _moved(built, np.where(np.isfinite(d), d, 0.0).reshape(n, K, 5), guess.reshape(n, K, 5), offset,
                      (n, K))

    return motion


def motion_model(controller: str, built, offset: float) -> Motion:
    """The motion of :data:`CONTROLLERS` ``controller``."""
    if controller not in CONTROLLERS:
        raise ValueError(f"controller must be one of {CONTROLLERS}, got {controller!r}")
    return (joint_motion if controller == "joint" else nominal_motion)(built, offset)


# ---------------------------------------------------------------------------------------
# deviation from the intended path
# ---------------------------------------------------------------------------------------


def path_deviation(C, A, qa, qb, ta, tb, s, tol: Tolerance) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Deviation vectors of actual states from the nearest intended ones.

    Parameters
    ----------
    C, A : (N, K, 3)  actual tool points (m) and unit axes at samples ``s`` (K,).
    qa, qb, ta, tb : (N, 3)  the blocks' intended end points and end axes.

    Returns
    -------
    point : (N, K, 3)  ``C - q(u*)``, m.
    axis : (N, K, 3)  ``A - t(u*)`` (its norm is ``2 sin(angle / 2)``).
    u : (N, K)  the nearest intended parameter ``u*``.
    """
    dq = (qb - qa)[:, None, :]
    wp, wa = 1.0 / tol.point_m ** 2, 1.0 / tol.axis_rad ** 2
    u = np.broadcast_to(np.asarray(s, float), C.shape[:2]).copy()
    for _ in range(2):
        t, rate = slerp(ta[:, None, :], tb[:, None, :], u)
        rp, ra = C - qa[:, None, :] - u[..., None] * dq, A - t
        num = wp * np.einsum("nki,nki->nk", rp, np.broadcast_to(dq, rp.shape)) + wa * np.einsum("nki,nki->nk", ra,
                                                                                                  rate)
        den = wp * np.einsum("nki,nki->nk", np.broadcast_to(dq, rp.shape), np.broadcast_to(dq, rp.shape)) \
            + wa * np.einsum("nki,nki->nk", rate, rate)
        u = np.clip(u + np.where(den > 0, num / np.where(den > 0, den, 1.0), 0.0), 0.0, 1.0)
    t, _ = slerp(ta[:, None, :], tb[:, None, :], u)
    return C - qa[:, None, :] - u[..., None] * dq, A - t, u


def chord_angle(v: np.ndarray) -> np.ndarray:
    """The angle (rad) between two unit vectors whose difference is ``v`` (..., 3)."""
    return 2.0 * np.arcsin(np.clip(np.linalg.norm(v, axis=-1) / 2.0, 0.0, 1.0))


@dataclass(frozen=True, eq=False)
class BlockDeviation:
    """The largest deviation of blocks from their intended motion (see the module docstring).

    Attributes
    ----------
    point_m, axis_rad : (N,)  largest tool-point (m) and axis (rad) deviation over the block.
    reasons : (N,) int  the first nonzero flag of the block's samples (0: reachable all along).
    reason : list of str  its text per block (``""`` when reachable).
    at : (N,)  the ``s`` of the flagged sample (NaN when reachable).
    """

    point_m: np.ndarray
    axis_rad: np.ndarray
    reasons: np.ndarray
    reason: list
    at: np.ndarray


def block_deviation(wp: Waypoints, ia, ib, motion: Motion, tol: Tolerance) -> BlockDeviation:
    """The largest deviation over blocks ``ia -> ib`` (indices into ``wp``), (N,) each."""
    ia, ib = np.asarray(ia, int), np.asarray(ib, int)
    n = len(ia)
    qa, qb, ta, tb = wp.point[ia], wp.point[ib], wp.axis[ia], wp.axis[ib]
    s = np.broadcast_to(SAMPLES, (n, len(SAMPLES)))
    mo = motion(wp, ia, ib, s)
    ep, ea, _ = path_deviation(mo.point, mo.axis, qa, qb, ta, tb, s, tol)
    fit_p, fit_a = np.einsum("gk,nki->ngi", _FIT_ON_GRID, ep), np.einsum("gk,nki->ngi", _FIT_ON_GRID, ea)
    ratio = np.maximum(np.linalg.norm(fit_p, axis=-1) / tol.point_m, chord_angle(fit_a) / tol.axis_rad)
    best = np.where(np.isfinite(ratio), ratio, np.inf).max(axis=1)
    point = np.maximum(np.linalg.norm(ep, axis=-1).max(axis=1), np.linalg.norm(fit_p, axis=-1).max(axis=1))
    axis = np.maximum(chord_angle(ea).max(axis=1), chord_angle(fit_a).max(axis=1))
    flags = np.concatenate([mo.reasons, np.zeros((n, 1), int)], axis=1)
    s_max = FIT_GRID[np.argmax(np.where(np.isfinite(ratio), ratio, -1.0), axis=1)][:, None]
    check = np.flatnonzero(~(best <= VERIFY_BELOW))
    mo_max = None
    if check.size:  # the exact model where the fit is largest
        mo_max = motion(wp, ia[check], ib[check], s_max[check])
        ep_max, ea_max, _ = path_deviation(mo_max.point, mo_max.axis, qa[check], qb[check], ta[check], tb[check],
                                           s_max[check], tol)
        point[check] = np.maximum(point[check], np.linalg.norm(ep_max[:, 0], axis=-1))
        axis[check] = np.maximum(axis[check], chord_angle(ea_max[:, 0]))
        flags[check, -1] = mo_max.reasons[:, 0]
    first = np.argmax(flags != 0, axis=1)
    rows = np.arange(n)
    reasons = flags[rows, first]
    texts = [""] * n
    at_check = np.full(n, -1)
    at_check[check] = np.arange(check.size)
    for r in np.flatnonzero(reasons):  # the first flagged sample of each flagged block
        k = first[r]
        texts[r] = mo.reason[r * s.shape[1] + k] if k < s.shape[1] or mo_max is None else mo_max.reason[at_check[r]]
    at = np.where(reasons != 0, np.concatenate([s, s_max], axis=1)[rows, first], np.nan)
    return BlockDeviation(point_m=point, axis_rad=axis, reasons=reasons, reason=texts, at=at)


# ---------------------------------------------------------------------------------------
# subdivision
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class ControlledPath:
    """Blocks after subdivision (see :func:`control_path`).

    Attributes
    ----------
    block : (P,) int  the program block each piece belongs to; pieces in program order.
    ia, ib : (P,) int  the pieces' end points (indices into the waypoints).
    point_m, axis_rad : (P,)  largest deviation of each piece.
    before_point_m, before_axis_rad : (N,)  largest deviation of each program block before subdivision.
    reasons : (N,) int  0, or the flags of the first unreachable sample or inserted point of a block.
    reason : list of str  its text (``""`` when reachable).
    at : (N,)  where on the block (its ``u``) it was found (NaN when reachable).
    unresolved : (N,) bool  blocks still over a tolerance after :data:`MAX_ROUNDS` rounds.
    rounds : int  subdivision rounds run.
    """

    block: np.ndarray
    ia: np.ndarray
    ib: np.ndarray
    point_m: np.ndarray
    axis_rad: np.ndarray
    before_point_m: np.ndarray
    before_axis_rad: np.ndarray
    reasons: np.ndarray
    reason: list
    at: np.ndarray
    unresolved: np.ndarray
    rounds: int


def parts_needed(point_m, axis_rad, tol: Tolerance) -> np.ndarray:
    """Equal parts to cut a block into for its deviation to fall within ``tol`` (chord error ~ length^2), (N,)."""
    ratio = np.maximum(np.asarray(point_m) / tol.point_m, np.asarray(axis_rad) / tol.axis_rad)
    return np.clip(np.ceil(SPLIT_MARGIN * np.sqrt(np.maximum(ratio, 1.0))), 2, MAX_PARTS).astype(int)


def _split(wp: Waypoints, ia, ib, u0, u1, n):
    """New intended points cutting pieces ``ia -> ib`` into ``n`` equal parts: their points and axes, the
    piece each belongs to, its position among the parts, each piece's first part, the part's piece, and
    the parts' ``u`` on the program block."""
    total = int(n.sum())
    group = np.repeat(np.arange(len(n)), n - 1)
    offset = np.cumsum(n) - n
    k = np.arange(group.size) - np.repeat(np.cumsum(n - 1) - (n - 1), n - 1) + 1
    frac = k / n[group]
    a, b = ia[group], ib[group]
    point = wp.point[a] + frac[:, None] * (wp.point[b] - wp.point[a])
    axis, _ = slerp(wp.axis[a], wp.axis[b], frac)
    local = np.arange(total) - np.repeat(offset, n)
    whole = np.repeat(np.arange(len(n)), n)
    lo = u0[whole] + (u1 - u0)[whole] * local / n[whole]
    hi = u0[whole] + (u1 - u0)[whole] * (local + 1) / n[whole]
    return point, axis, group, offset[group] + k, offset, whole, lo, hi


def control_path(built, wp: Waypoints, ia, ib, motion: Motion, tol: Tolerance, offset: float) -> ControlledPath:
    """Cut program blocks ``ia -> ib`` (N,) until the machine's motion stays within ``tol`` on every piece.

    New points are on the intended motion (:func:`_split`) and corrected with the exact model
    (:func:`corrected_waypoints`, appended to ``wp``).  A block with an unreachable sample or
    inserted point is not cut further; its flags are returned.
    """
    ia, ib = np.asarray(ia, int), np.asarray(ib, int)
    N = len(ia)
    reasons, reason, at = np.zeros(N, int), [""] * N, np.full(N, np.nan)
    unresolved = np.zeros(N, bool)
    pend = {"block": np.arange(N), "ia": ia, "ib": ib, "u0": np.zeros(N), "u1": np.ones(N)}
    dev = block_deviation(wp, ia, ib, motion, tol)
    before_p, before_a = dev.point_m.copy(), dev.axis_rad.copy()
    done: list[dict] = []
    rounds = 0
    while pend["ia"].size:
        blk = pend["block"]
        bad = dev.reasons != 0
        for j in np.flatnonzero(bad & (reasons[blk] == 0)):
            b = blk[j]
            reasons[b], reason[b] = dev.reasons[j], dev.reason[j]
            at[b] = pend["u0"][j] + dev.at[j] * (pend["u1"][j] - pend["u0"][j])
        ok = ~bad & (dev.point_m <= tol.point_m) & (dev.axis_rad <= tol.axis_rad)
        last = rounds >= MAX_ROUNDS
        keep = ok | bad | last
        unresolved[blk[~ok & ~bad & last]] = True
        done.append({k: v[keep] for k, v in pend.items()}
                    | {"point_m": dev.point_m[keep], "axis_rad": dev.axis_rad[keep]})
        cut = np.flatnonzero(~keep)
        if cut.size == 0:
            break
        rounds += 1
        pend, dev = _cut_round(built, wp, {k: v[cut] for k, v in pend.items()},
                               parts_needed(dev.point_m[cut], dev.axis_rad[cut], tol), motion, tol, offset,
                               reasons, reason, at)
    out = {k: np.concatenate([d[k] for d in done]) for k in done[0]}
    order = np.lexsort((out["u0"], out["block"]))
    return ControlledPath(block=out["block"][order], ia=out["ia"][order], ib=out["ib"][order],
                          point_m=out["point_m"][order], axis_rad=out["axis_rad"][order], before_point_m=before_p,
                          before_axis_rad=before_a, reasons=reasons, reason=reason, at=at, unresolved=unresolved,
                          rounds=rounds)


def _cut_round(built, wp, pend, n, motion, tol, offset, reasons, reason, at):
    """One subdivision round: new corrected points, the new pieces and their deviations."""
    point, axis, group, pos, first, whole, lo, hi = _split(wp, pend["ia"], pend["ib"], pend["u0"], pend["u1"], n)
    new, corr = corrected_waypoints(built, point, axis, offset)
    idx = wp.extend(new)
    total = int(n.sum())
    starts, ends = np.empty(total, int), np.empty(total, int)
    starts[first], ends[first + n - 1] = pend["ia"], pend["ib"]
    starts[pos], ends[pos - 1] = idx, idx
    for j in np.flatnonzero(~corr.reachable):  # an inserted point that cannot be reached
        b = pend["block"][group[j]]
        if reasons[b] == 0:
            reasons[b], reason[b], at[b] = corr.reasons[j], corr.reason[j], lo[pos[j]]
    blocked = reasons[pend["block"][whole]] != 0
    new_pend = {"block": pend["block"][whole], "ia": starts, "ib": ends, "u0": lo, "u1": hi}
    if blocked.any():  # pieces of a block that cannot be reached are not evaluated further
        new_pend = {k: v[~blocked] for k, v in new_pend.items()}
    dev = block_deviation(wp, new_pend["ia"], new_pend["ib"], motion, tol)
    return new_pend, dev
