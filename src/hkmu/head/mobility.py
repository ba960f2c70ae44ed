"""The head's screw system: constraint and actuation wrenches of any limb, mobility, checks on load.

With twists ``(omega, v)`` and wrenches ``(m, f)`` the reciprocal product is the dot product
(:mod:`hkmu.core.screws`), so a limb's *constraint wrenches* are the null space of its joint twists
(paper Eqs 5, 8 by reciprocity) and its *actuation wrench* is reciprocal to its passive joints
but not to the driven one (Eqs 6, 9).  Both are computed, never listed per limb type:

* a U joint's cross-pin couple (along the normal of its two axes) is a constraint wrench of its
  limb when every other rotation axis of the limb is normal to it (a PRU, UPR or UP limb); the
  ``paper`` closure may release it (a virtual rotation about that normal: the U becomes an S);
* the *force rows* of a limb are its constraint wrenches with every such couple released (the
  null space of the joint twists and the virtual rotations), orthonormal in their force parts
  (unit forces, as in Eqs 5, 8);
* the actuation wrench is the element of the null space of the passive twists (couples released)
  whose force is normal to the force rows', normalised so that its product with the driven
  joint's twist is 1 (Eq 18).

The head's mobility is 6 minus the rank of all constraint wrenches; a 1T2R head has 3, and its
free motions are ``(psi, theta, z)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hkmu.core.screws import cross
from hkmu.head.joints import JOINT_TYPES
from hkmu.head.topology import Head, Limb

RANK_TOLERANCE = 1e-9
"""Singular values below this (relative to the largest) count as zero in ranks and null spaces."""


def null_space(rows: np.ndarray, dim: int | None = None) -> np.ndarray:
    """Orthonormal basis (..., k, 6) of the 6-vectors orthogonal to ``rows`` (..., m, 6), by SVD;
    ``dim`` fixes k (else the numerical rank decides, for one set of rows)."""
    rows = np.asarray(rows, float)
    if rows.shape[-2] == 0:
        return np.broadcast_to(np.eye(6), rows.shape[:-2] + (6, 6)).copy()
    _, s, vh = np.linalg.svd(rows, full_matrices=True)
    if dim is None:
        rank = int(np.sum(s > RANK_TOLERANCE * max(s.max(), 1.0)))
        dim = 6 - rank
    return vh[..., 6 - dim:, :]


def cross_pins(limb: Limb, twists: np.ndarray) -> list[tuple[int, np.ndarray]]:
    """The U joints of a limb whose cross-pin couple is a constraint wrench of the limb: (index of
    the U's first one-DOF joint, the couple's unit direction (..., 3)) each, at the poses of
    ``twists`` (..., n, 6)."""
    out = []
    start = 0
    for j in limb.joints:
        if JOINT_TYPES[j.type].cross_pin(j) is not None:
            a, b = twists[..., start, :3], twists[..., start + 1, :3]
            n = cross(a, b)
            n = n / np.linalg.norm(n, axis=-1, keepdims=True)
            if np.all(np.abs(np.einsum("...ki,...i->...k", twists[..., :3], n)) < 1e-9):
                out.append((start, n))
        start += j.dof
    return out


def virtual_rotations(twists: np.ndarray, pins: list[tuple[int, np.ndarray]]) -> np.ndarray:
    """Twists (..., k, 6) of the rotations that release the cross-pins ``pins``: about each couple's
    direction through its U centre."""
    if not pins:
        return np.zeros(twists.shape[:-2] + (0, 6))
    rows = []
    for start, n in pins:
        # the U centre: where its first axis meets the second; twists (a, c x a) give c x a
        c = _meeting_point(twists[..., start, :], twists[..., start + 1, :])
        rows.append(np.concatenate([n, cross(c, n)], axis=-1))
    return np.stack(rows, axis=-2)


def _meeting_point(t1: np.ndarray, t2: np.ndarray) -> np.ndarray:
    """The point where the axes of two revolute twists meet (..., 3) (their common point)."""
    a, m1 = t1[..., :3], t1[..., 3:]
    b, m2 = t2[..., :3], t2[..., 3:]
    # c x a = m1, c x b = m2  ->  c = (a x m1 ... ) by least squares on the two lines
    A = np.concatenate([_skew_rows(a), _skew_rows(b)], axis=-2)  # c x a = -[a] c
    rhs = -np.concatenate([m1, m2], axis=-1)
    AtA = np.einsum("...ki,...kj->...ij", A, A)
    return np.linalg.solve(AtA, np.einsum("...ki,...k->...i", A, rhs)[..., None])[..., 0]


def _skew_rows(a: np.ndarray) -> np.ndarray:
    """``[a]`` (..., 3, 3): ``[a] c = a x c``."""
    z = np.zeros_like(a[..., 0])
    return np.stack([np.stack([z, -a[..., 2], a[..., 1]], -1), np.stack([a[..., 2], z, -a[..., 0]], -1),
                     np.stack([-a[..., 1], a[..., 0], z], -1)], axis=-2)


def _force_orthonormal(W: np.ndarray, couple_length: float) -> np.ndarray:
    """Rows (..., k, 6) recombined so that their force parts are orthonormal (unit forces); where the
    force parts are dependent (a pure couple among them), orthonormal in ``(m / L, f)``."""
    if W.shape[-2] == 0:
        return W
    F = W[..., 3:]
    G = np.einsum("...ki,...li->...kl", F, F)
    w, V = np.linalg.eigh(G)
    weak = w[..., :1] < 1e-12 * np.maximum(w[..., -1:], 1.0)
    if np.any(weak):
        scale = np.array([1 / couple_length] * 3 + [1.0] * 3)
        Ws = W * scale
        G = np.where(weak[..., None], np.einsum("...ki,...li->...kl", Ws, Ws), G)
        w, V = np.linalg.eigh(G)
    return np.einsum("...lk,...li->...ki", V / np.sqrt(w)[..., None, :], W)


@dataclass(frozen=True, eq=False)
class LimbWrenches:
    """One limb's wrenches at a batch of poses (fixed frame, about the origin).

    Attributes
    ----------
    actuation : (..., 6) or None  normalised so that its product with the driven joint's twist is 1.
    forces : (..., k_f, 6)  the constraint wrenches with the cross-pins released, unit forces.
    couples : (..., k_c, 6)  the cross-pin couples (unit), in joint order.
    pins : list of (first one-DOF index, direction (..., 3))  the U joints those couples belong to.
    """

    actuation: np.ndarray | None
    forces: np.ndarray
    couples: np.ndarray
    pins: list


def limb_wrenches(limb: Limb, twists: np.ndarray, couple_length: float) -> LimbWrenches:
    """The wrenches of one limb from its joint twists (..., n, 6) at a batch of poses."""
    pins = cross_pins(limb, twists)
    virtual = virtual_rotations(twists, pins)
    n = limb.n_dof
    k_forces = 6 - n - len(pins)
    released = np.concatenate([twists, virtual], axis=-2)
    forces = _force_orthonormal(null_space(released, k_forces) if k_forces > 0 else
                                np.zeros(twists.shape[:-2] + (0, 6)), couple_length)
    couples = np.stack([np.concatenate([d, np.zeros_like(d)], -1) for _, d in pins], axis=-2) if pins else \
        np.zeros(twists.shape[:-2] + (0, 6))
    act = limb.actuated_dof
    actuation = None
    if act is not None:
        passive = np.concatenate([np.delete(twists, act, axis=-2), virtual], axis=-2)
        N = null_space(passive, k_forces + 1)  # (..., k_f + 1, 6): the forces and one more
        if k_forces:
            Ff = forces[..., 3:]
            proj = np.einsum("...ki,...kj->...ij", Ff, Ff)  # projector on the force rows' forces
            resid = N[..., 3:] - np.einsum("...ij,...kj->...ki", proj, N[..., 3:])
            pick = np.argmax(np.linalg.norm(resid, axis=-1), axis=-1)
            W = np.take_along_axis(N, pick[..., None, None], axis=-2)[..., 0, :]
            coef = np.einsum("...ki,...i->...k", Ff, W[..., 3:])  # remove the force rows' part
            W = W - np.einsum("...k,...ki->...i", coef, forces)
        else:
            W = N[..., 0, :]
        work = np.einsum("...i,...i->...", W, twists[..., act, :])
        actuation = W / work[..., None]
    return LimbWrenches(actuation=actuation, forces=forces, couples=couples, pins=pins)


def released_couples(head: Head) -> list[int]:
    """Limbs whose cross-pin couples the ``paper`` closure releases, one entry per released couple:
    couples are dropped in limb order until the remaining constraint equations are as many as the
    platform's constrained freedoms (3); each limb releases its couples in joint order."""
    home = [limb_wrenches(lb, lb.home_twists, head.couple_length) for lb in head.limbs]
    rows = sum(w.forces.shape[-2] + w.couples.shape[-2] for w in home)
    excess = rows - 3
    out = []
    for k, w in enumerate(home):
        for _ in range(w.couples.shape[-2]):
            if excess > 0:
                out.append(k)
                excess -= 1
    return out


def constraint_rank(head: Head, twists: list[np.ndarray]) -> int:
    """Rank of all the limbs' constraint wrenches at one pose (twists per limb (n_i, 6))."""
    C = np.concatenate([null_space(t) for t in twists], axis=0)
    if C.shape[0] == 0:
        return 0
    s = np.linalg.svd(C, compute_uv=False)
    return int(np.sum(s > RANK_TOLERANCE * s.max()))


FREE_COORDINATES = ("psi", "theta", "z")
CHECK_TILTS_DEG = ((5.0, 5.0), (-5.0, 5.0), (5.0, -5.0), (-5.0, -5.0))
"""The poses near home (psi, theta in deg, at the home height) where the mobility is checked again."""


def _free_motion_problem(head: Head, C: np.ndarray) -> str | None:
    """Why the motions the constraints ``C`` (k, 6) leave free are not ``(psi, theta, z)``, or None."""
    T = null_space(C)  # (m, 6) free twists about the origin
    m = T.shape[0]
    if m != 3:
        if m < 3:
            hint = "the limbs lock some of psi, theta, z"
        elif not C.shape[0]:
            hint = "no limb constrains it (a constraining limb has fewer than 6 joint freedoms)"
        else:
            hint = (f"the limbs' {C.shape[0]} constraint wrenches have rank {6 - m} (forces through one point, "
                    f"or parallel, leave more freedom)")
        freedom = "degree" if m == 1 else "degrees"
        return f"the platform has {m} {freedom} of freedom at home, not 3 (psi, theta, z): {hint}"
    o = head.home_origin
    at_o = np.concatenate([T[:, :3], T[:, 3:] + np.cross(T[:, :3], o)], axis=-1)  # motion of O'
    free = at_o[:, [0, 1, 5]]  # omega_x, omega_y, v_z
    s = np.linalg.svd(free * np.array([head.couple_length, head.couple_length, 1.0]), compute_uv=False)
    if s[-1] < 1e-6 * max(s[0], 1e-12):
        return ("the platform's 3 freedoms at home are not psi, theta and z (with psi, theta, z held it can "
                "still move: its free coordinates must be psi, theta, z, the parasitic ones x, y, phi)")
    return None


def check_head(head: Head) -> tuple[str, str] | None:
    """The first reason the head is not a usable 1T2R head, as ``(field, message)``, or None.

    Checked at home from the screw system: three actuated joints, mobility 3 with ``(psi, theta, z)``
    free, and with the actuators locked no motion left (not singular); then the head must assemble
    at the tilts of :data:`CHECK_TILTS_DEG` with the same mobility.
    """
    from hkmu.head.chains import REACHED, close_head

    if head.n_actuators != 3:
        return "head.limbs", (f"a 1T2R head needs 3 actuated joints (one per limb, actuated = true), "
                              f"got {head.n_actuators}")
    C = np.concatenate([null_space(lb.home_twists) for lb in head.limbs], axis=0)
    problem = _free_motion_problem(head, C)
    if problem:
        return "head.limbs", problem
    rows = []
    for k in head.actuated_limbs:
        lb = head.limbs[k]
        W = limb_wrenches(lb, lb.home_twists, head.couple_length).actuation
        if W is None or not np.all(np.isfinite(W)):
            return f"head.limbs[{k}]", f"limb {lb.name}: its actuated joint does not act on the platform at home"
        rows.append(W)
    act = np.stack(rows)
    s = np.linalg.svd(np.concatenate([C, act], axis=0) * np.array([1 / head.couple_length] * 3 + [1.0] * 3),
                      compute_uv=False)
    if s[-1] < 1e-6 * s[0]:
        return "head.limbs", ("singular at home: with the actuated joints locked the platform can still move "
                              "(the actuators do not determine psi, theta, z)")
    tilts = np.radians(np.array(CHECK_TILTS_DEG))
    cl = close_head(head, np.full(len(tilts), head.home_z), tilts[:, 0], tilts[:, 1],
                    parasitic_start=np.broadcast_to(head.home_parasitic[:, None], (3, len(tilts))))
    for row, (psi, theta) in enumerate(CHECK_TILTS_DEG):
        if not cl.residual[row] < REACHED:
            return "head.limbs", (f"the head does not assemble at psi = {psi:g}, theta = {theta:g} deg near home "
                                  f"(loop residual {cl.residual[row]:.2g}): check the joints' points and axes")
        twists = [ch.twists(lb.kinds)[..., row].T for lb, ch in zip(head.limbs, cl.chains, strict=True)]
        C = np.concatenate([null_space(t) for t in twists], axis=0)
        if null_space(C).shape[0] != 3:
            return "head.limbs", (f"the head's mobility changes near home (at psi = {psi:g}, theta = {theta:g} deg "
                                  f"it has {null_space(C).shape[0]} degrees of freedom, not 3)")
    return None
