"""Kinematics of any head from its joint chains: loop closure, inverse and forward kinematics.

Each limb is an open chain from the base to the platform, written as a product of exponentials
about the home pose: with ``xi_j`` the unit twist of one-DOF joint ``j`` at home (fixed frame)
and ``t_j = q_j - q_j,home`` its deviation,

.. math:: T_i(q) = e^{[\\xi_1] t_1} \\cdots e^{[\\xi_n] t_n}\\, T_{home}

and the head is assembled where every limb reaches the same platform pose ``T_X``.  The
independent coordinates ``(z, psi, theta)`` of ``T_X`` are given; the parasitic ``(x, y, phi)``
and every joint value are solved by Newton's method on the loop equations ``T_i(q_i) = T_X``,
batched over poses (the loop runs over iterations and limbs, never over poses).  The step is
reduced to the platform: with ``J_i`` the current joint twists of limb ``i`` and ``A`` the
platform twists of ``(x, y, phi)``, the part of ``e_i + A dc`` outside the span of ``J_i`` must
vanish (``e_i`` the twist from limb ``i``'s end to ``T_X``), which gives three normal equations
for ``dc``; then ``dq_i = J_i^+ (e_i + A dc)``.  A limb with six joints does not constrain the
platform and only follows: a UPS leg with its P on the line of its two centres (a Tricept's) is
solved in closed form once the platform is found (:class:`UpsLeg`: the S's centre fixes the P and
the U, two Paden-Kahan subproblems; the rotation left over fixes the S), any other such limb
follows in Newton's steps.  Converged to 1e-13 (m, rad) in 4-7 steps from home for tilts of
tens of degrees.

Layout: the batch is the last axis inside (vectors (3, N), frames (3, 3, N), twists (6, N)),
as in the exact model; the public results have the batch first.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np

from hkmu.core.linalg import (
    apply_last,
    mul_last,
    mul_t_last,
    orthonormal_columns_last,
    solve_small_batch_last,
    take_last,
)
from hkmu.core.screws import (
    angle_about,
    cross,
    rotation_xyz,
    skew,
    so3_exp_batch_last,
    so3_log_batch_last,
    two_axis_angles,
)
from hkmu.head.joints import JOINT_TYPES, REASON_PRISMATIC, REASON_STROKE
from hkmu.head.topology import Head, Limb

CLOSURE_TOLERANCE = 1e-13
"""Largest loop residual (m, rad) of a converged pose."""
REACHED = 1e-10
"""Largest loop residual (m, rad) of a pose that closes; above it the pose is unreachable (no closure)."""
MAX_STEPS = 40
STALLED_STEPS = 6
"""Newton steps in a row that do not halve a row's loop residual before the row stops, unclosed: a pose
the head does not reach (converging rows halve theirs at every step, quadratically near the end)."""
SINGULAR_CONDITION = 1e3
"""Condition number of the actuators' Jacobian ``d(d) / d(z, psi L, theta L)`` (``L`` the couple length)
above which a pose counts as singular: an actuator error then moves the platform 1000 times more
in one direction than in another."""
REASON_CLOSURE = 1
REASON_SINGULAR = 4096


@dataclass(frozen=True, eq=False)
class ChainPose:
    """One limb at a batch of poses (batch last).

    Attributes
    ----------
    axes, points : (n, 3, N)  current one-DOF axes and a point of each, fixed frame, m.
    R, p : (3, 3, N), (3, N)  the limb's end (the platform frame it reaches).
    bodies : (n + 1, 3, 3, N)  rotation of the body after each one-DOF joint relative to home
        (``bodies[0]`` the base: identity).
    """

    axes: np.ndarray
    points: np.ndarray
    R: np.ndarray
    p: np.ndarray
    bodies: np.ndarray

    def twists(self, kinds: str) -> np.ndarray:
        """Unit joint twists ``(omega, v)`` (6, n, N): ``(a, c x a)`` for R, ``(0, a)`` for P."""
        is_r = np.array([k == "R" for k in kinds])[:, None, None]
        w = self.axes * is_r
        v = np.where(is_r, cross(self.points, self.axes, axis=1), self.axes)
        return np.concatenate([w, v], axis=1).transpose(1, 0, 2)


def chain_forward(head: Head, limb: Limb, q: np.ndarray) -> ChainPose:
    """Product of exponentials of one limb at joint values ``q`` (n, N) (rad; m for P joints).

    Each R joint turns about its home axis ``a`` (a constant): ``e^{[a] t} = I + [a] sin t +
    [a]^2 (1 - cos t)`` (Rodrigues), and about its point ``c`` the origin moves by
    ``-([a] c sin t + [a]^2 c (1 - cos t))``; the bodies before the first R joint are not turned."""
    n, N = q.shape
    R: np.ndarray | None = None  # the identity until the first R joint
    p = np.zeros((3, N))
    axes, points, bodies = np.empty((n, 3, N)), np.empty((n, 3, N)), np.empty((n + 1, 3, 3, N))
    eye = np.broadcast_to(np.eye(3)[..., None], (3, 3, N))
    bodies[0] = eye
    a0, c0, t = limb.home_axes, limb.home_points, q - limb.q_home[:, None]
    for j, kind in enumerate(limb.kinds):
        if R is None:
            axes[j] = a0[j][:, None]
            points[j] = c0[j][:, None] + p
        else:
            axes[j] = apply_last(R, np.broadcast_to(a0[j][:, None], (3, N)))
            points[j] = apply_last(R, np.broadcast_to(c0[j][:, None], (3, N))) + p
        if kind == "R":
            K = skew(a0[j])
            KK = K @ K
            sin_t, versine = np.sin(t[j]), 2.0 * np.sin(0.5 * t[j]) ** 2
            E = K[..., None] * sin_t + KK[..., None] * versine
            for i in range(3):
                E[i, i] += 1.0
            shift = -(np.outer(K @ c0[j], sin_t) + np.outer(KK @ c0[j], versine))
            p = shift + p if R is None else apply_last(R, shift) + p
            R = E if R is None else mul_last(R, E)
        else:
            p = p + axes[j] * t[j]
        bodies[j + 1] = eye if R is None else R
    R = eye if R is None else R
    end = np.broadcast_to(head.home_rotation[..., None], (3, 3, N))
    return ChainPose(axes=axes, points=points, R=mul_last(R, end),
                     p=apply_last(R, np.broadcast_to(head.home_origin[:, None], (3, N))) + p, bodies=bodies)


def platform_frames(psi, theta, phi, x, y, z) -> tuple[np.ndarray, np.ndarray]:
    """Platform frames ``R = Rx(psi) Ry(theta) Rz(phi)`` (3, 3, N) and ``O' = (x, y, z)`` (3, N) (Eq A3)."""
    R = np.ascontiguousarray(np.moveaxis(rotation_xyz(psi, theta, phi), 0, -1)) if np.ndim(psi) else \
        rotation_xyz(psi, theta, phi)[..., None]
    return R, np.stack([x, y, z])


def _loop_residual(R_X, p_X, end: ChainPose) -> np.ndarray:
    """Twist (6, N) that carries the limb's end onto the platform frame (first order)."""
    Re = mul_t_last(R_X, end.R)
    return np.concatenate([so3_log_batch_last(Re), p_X - apply_last(Re, end.p)], axis=0)


def coordinate_twists(R_X: np.ndarray, p_X: np.ndarray, which: str) -> np.ndarray:
    """Platform twists (6, k, N) per unit change of the coordinates ``which`` (letters of
    ``"xyzabc"`` = x, y, z, psi, theta, phi), about the fixed origin.

    Rotations: about ``e_x``, ``Rx(psi) e_y`` and ``R e_z`` through ``O'`` (the rates of Eq A3).
    """
    N = p_X.shape[-1]
    out = np.zeros((6, len(which), N))
    ex = np.broadcast_to(np.array([1.0, 0.0, 0.0])[:, None], (3, N))
    for k, c in enumerate(which):
        if c in "xyz":
            out[3 + "xyz".index(c), k] = 1.0
            continue
        if c == "a":
            w = ex
        elif c == "b":
            w = _second_axis(R_X)
        else:
            w = R_X[:, 2]
        out[:3, k] = w
        out[3:, k] = cross(p_X, w, axis=0)
    return out


def _second_axis(R_X: np.ndarray) -> np.ndarray:
    """``Rx(psi) e_y = (0, cos psi, sin psi)`` from ``R = Rx(psi) Ry(theta) Rz(phi)``: with
    ``R e_z = (s theta, -s psi c theta, c psi c theta)`` it is ``(0, R_zz, -R_yz) / c theta``."""
    ez = R_X[:, 2]
    w = np.stack([np.zeros_like(ez[0]), ez[2], -ez[1]])
    return w / np.sqrt((w * w).sum(axis=0))


@dataclass(frozen=True, eq=False)
class Closure:
    """The assembled head at a batch of poses (batch last).

    Attributes
    ----------
    R, p : (3, 3, N), (3, N)  platform frame.
    parasitic : (3, N)  ``(x, y, phi)``, m, m, rad.
    q : list of (n_i, N)  joint values per limb.
    chains : list of ChainPose
    residual : (N,)  largest loop residual, m or rad.
    steps : int
    """

    R: np.ndarray
    p: np.ndarray
    parasitic: np.ndarray
    q: list
    chains: list
    residual: np.ndarray
    steps: int


def _projected(J: np.ndarray, vectors: np.ndarray) -> tuple[tuple, np.ndarray]:
    """Gram-Schmidt of J (6, m, N), and ``vectors`` (6, k, N) with the span of J projected out (NaN
    where J is singular: a pose that does not assemble, or a singular limb)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        Q, U = orthonormal_columns_last(J)
    return (Q, U), vectors - np.einsum("wmn,mkn->wkn", Q, np.einsum("wmn,wkn->mkn", Q, vectors))


def _joint_steps(basis: tuple, rhs: np.ndarray) -> np.ndarray:
    """``J^+ rhs`` (m, N) from the Gram-Schmidt ``J = Q U`` and rhs (6, N)."""
    from hkmu.core.linalg import back_substitute_last

    Q, U = basis
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        return back_substitute_last(U, np.einsum("wmn,wn->mn", Q, rhs))


def close_head(head: Head, z, psi, theta, q_start: list | None = None, parasitic_start=None, *,
               tol: float = CLOSURE_TOLERANCE, max_steps: int = MAX_STEPS) -> Closure:
    """Assemble the head at independent coordinates ``z, psi, theta`` (N,) (m, rad), by Newton's method.

    The limbs that constrain the platform, and the followers with no closed form, take Newton's
    steps together; the UPS legs that have a closed form (:class:`UpsLeg`) are then solved on the
    platform found (:func:`ups_leg_joints`), their loop residual counted with the others'.

    Parameters
    ----------
    q_start : list of (n_i, N), optional
        Starting joint values per limb; default home (unused for the closed-form followers).
    parasitic_start : (3, N), optional
        Starting ``(x, y, phi)``; default 0.

    Returns
    -------
    Closure
        Rows that do not converge (no assembly, or a singular one) keep a residual above ``tol``.
        A row stops moving one Newton step after its residual falls below ``tol`` (that step takes
        it to round-off), so that its result does not depend on the other rows of the batch (nor on
        how a batch is cut into chunks).
    """
    z, psi, theta = (np.atleast_1d(np.asarray(v, float)) for v in (z, psi, theta))
    N = z.shape[0]
    limbs = head.limbs
    q = [np.array(np.broadcast_to(lb.q_home[:, None], (lb.n_dof, N))) if q_start is None else
         np.array(q_start[i], float) for i, lb in enumerate(limbs)]
    c = np.array(np.broadcast_to(head.home_parasitic[:, None], (3, N)) if parasitic_start is None else
                 parasitic_start, float)
    legs = [ups_leg_of(lb) for lb in limbs]
    newton = [i for i, leg in enumerate(legs) if leg is None]
    residual, steps, last = _newton_close(head, newton, z, psi, theta, q, c, tol, max_steps)
    residual = np.where(np.isfinite(residual), residual, np.inf)  # no number (a NaN coordinate): no closure
    R_X, p_X = last[0] if last is not None else platform_frames(psi, theta, c[2], c[0], c[1], z)
    known = dict(zip(newton, last[1], strict=True)) if last is not None else {}
    out = []
    for i, (lb, w) in enumerate(zip(limbs, legs, strict=True)):
        if w is not None:
            q[i] = ups_leg_joints(head, w, R_X, p_X)
        out.append(known[i] if i in known else chain_forward(head, lb, q[i]))
        if w is not None:
            with np.errstate(invalid="ignore"):
                r = np.abs(_loop_residual(R_X, p_X, out[i])).max(axis=0)
            residual = np.maximum(residual, np.where(np.isfinite(r), r, np.inf))
    return Closure(R=R_X, p=p_X, parasitic=c, q=q, chains=out, residual=residual, steps=steps)


def _newton_close(head: Head, newton: list[int], z, psi, theta, q: list, c: np.ndarray, tol: float,
                  max_steps: int) -> tuple[np.ndarray, int, tuple | None]:
    """Newton's method on the loops of the limbs ``newton`` (indices into ``head.limbs``), moving ``q``
    and the parasitic ``c`` (3, N) in place.  Returns the largest loop residual (N,), the steps taken,
    and the last evaluation's platform frames and chains when it saw every row (else None)."""
    N = z.shape[0]
    limbs = [head.limbs[i] for i in newton]
    qn = [q[i] for i in newton]
    residual = np.full(N, np.inf) if limbs else np.zeros(N)
    below = np.zeros(N, bool)  # the residual was below tol at the last check
    stalled = np.zeros(N, int)  # steps in a row that did not halve the residual (a pose that does not assemble)
    last = np.full(N, np.inf)
    act = np.arange(N) if limbs else np.arange(0)  # the rows still moving: the only ones evaluated
    steps = 0
    for steps in range(max_steps + 1):  # noqa: B007 - the count is reported
        if not len(act):
            break
        every = len(act) == N  # every row still moves: no copies
        sub = qn if every else [take_last(qi, act) for qi in qn]
        c_a = c if every else take_last(c, act)
        R_X, p_X = platform_frames(*((psi, theta) if every else (psi[act], theta[act])), c_a[2], c_a[0], c_a[1],
                                   z if every else z[act])
        chains = [chain_forward(head, lb, sub[i]) for i, lb in enumerate(limbs)]
        e = [_loop_residual(R_X, p_X, ch) for ch in chains]
        res = np.max([np.abs(r).max(axis=0) for r in e], axis=0)
        residual[act] = res
        # a row stops one step after its residual first falls below tol (that step reaches round-off),
        # or after STALLED_STEPS steps without progress; so its result is its own, whatever the batch
        stalled[act] = np.where(res < 0.5 * last[act], 0, stalled[act] + 1)
        last[act] = res
        move = ~(below[act] & (res < tol)) & np.isfinite(res) & (stalled[act] < STALLED_STEPS)
        below[act] = res < tol
        if not move.any() or steps == max_steps:
            break
        if not move.all():
            keep = np.flatnonzero(move)
            act, e = act[keep], [take_last(r, keep) for r in e]
            R_X, p_X, chains = take_last(R_X, keep), take_last(p_X, keep), [_take_chain(ch, keep) for ch in chains]
        dc, dq = _newton_step(limbs, chains, e, R_X, p_X)
        if len(act) == N:
            c += dc
            for i in range(len(limbs)):
                qn[i] += dq[i]
        else:
            c[:, act] += dc
            for i in range(len(limbs)):
                qn[i][:, act] += dq[i]
    full = bool(limbs) and len(act) == N  # the last evaluation saw every row: its frames are the result
    return residual, steps, ((R_X, p_X), chains) if full else None


@dataclass(frozen=True, eq=False)
class UpsLeg:
    """A follower limb with a closed-form solution: a U at the base, a P along the line from the U's
    centre ``b`` to the centre ``s0`` of an S at the platform (a Tricept's or a hexapod's UPS leg).
    Six one-DOF joints: it does not constrain the platform, and its joints follow from it.

    Attributes
    ----------
    b, s0 : (3,)  the U's and the S's centres at home, fixed frame, m.
    prismatic_axis : (3,)  the P's direction at home (along ``s0 - b``).
    length_home : float  ``|s0 - b|``, m.
    prismatic_home : float  the P's value at home, m.
    u_axes, s_axes : (2, 3), (3, 3)  the one-DOF axes of the U and the S at home.
    u_branch : float  the sign that picks home's assembly of the U (:func:`hkmu.core.screws.two_axis_angles`).
    """

    b: np.ndarray
    s0: np.ndarray
    prismatic_axis: np.ndarray
    length_home: float
    prismatic_home: float
    u_axes: np.ndarray
    s_axes: np.ndarray
    u_branch: float


UPS_OFF_LINE_M = 1e-2 * CLOSURE_TOLERANCE
"""Largest distance (m) of the S's centre from the P's line through the U's centre for a UPS limb to be
solved in closed form: the closed form's loop residual is that distance, so it stays far below
:data:`CLOSURE_TOLERANCE` (the shipped Tricept's legs: 7e-18 m)."""
UPS_SINGULAR_HOME = 1e-9
"""Smallest ``|d . (a1 x a2)|`` (the leg's direction ``d`` on the U's axes' normal) at home: below it home
sits where the U's two assemblies meet, and the limb is left to Newton's method."""
_UPS_LEGS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
""":func:`ups_leg_of` by limb, for as long as the limb lives."""


def _frozen(a: np.ndarray) -> np.ndarray:
    out = np.array(a, dtype=float)
    out.setflags(write=False)
    return out


def ups_leg_of(limb: Limb) -> UpsLeg | None:
    """The limb's :class:`UpsLeg` when it is a UPS with its P on the line of the two centres (and home is
    not where its U's two assemblies meet), else None; kept per limb (read-only copies of its geometry)."""
    try:
        return _UPS_LEGS[limb]
    except KeyError:
        pass
    w = None
    if limb.letters == "UPS":
        u, pj, s = limb.joints
        b, s0, axis = u.point, s.point, pj.axes[0]
        span = s0 - b
        length = float(np.linalg.norm(span))
        normal = float(axis @ np.cross(u.axes[0], u.axes[1]))
        if length > 0.0 and span @ axis > 0 and np.linalg.norm(np.cross(span, axis)) <= UPS_OFF_LINE_M \
                and abs(normal) >= UPS_SINGULAR_HOME:
            w = UpsLeg(b=_frozen(b), s0=_frozen(s0), prismatic_axis=_frozen(axis), length_home=length,
                      prismatic_home=float(pj.value_home), u_axes=_frozen(u.axes), s_axes=_frozen(s.axes),
                      u_branch=float(np.sign(normal)))
    _UPS_LEGS[limb] = w
    return w


def ups_leg_joints(head: Head, w: UpsLeg, R_X: np.ndarray, p_X: np.ndarray) -> np.ndarray:
    """Joint values (6, N) of a :class:`UpsLeg` limb reaching the platform frames ``R_X`` (3, 3, N),
    ``p_X`` (3, N): the S's centre on the platform fixes the P's value and the U's two angles
    (:func:`hkmu.core.screws.two_axis_angles`), the platform's rotation left over the S's three
    (home's assembly: the branch that passes through home).  NaN where the U cannot point the leg."""
    H = head.home_rotation
    s = apply_last(R_X, np.broadcast_to((H.T @ (w.s0 - head.home_origin))[:, None], p_X.shape)) + p_X
    span = s - w.b[:, None]
    length = np.sqrt((span * span).sum(axis=0))
    a1, a2 = w.u_axes
    with np.errstate(invalid="ignore", divide="ignore"):  # the S's centre on the U's (or no frame): NaN
        direction = span / length
    t1, t2 = two_axis_angles(a1, a2, w.prismatic_axis, direction, w.u_branch)
    R_U = mul_last(so3_exp_batch_last(a1[:, None] * t1), so3_exp_batch_last(a2[:, None] * t2))
    G = np.einsum("jin,jkn,lk->iln", R_U, R_X, H)  # the S's rotation R_U^T R_X H^T
    b1, b2, b3 = w.s_axes
    t3, t4 = two_axis_angles(b1, b2, b3, apply_last(G, np.broadcast_to(b3[:, None], p_X.shape)), 1.0)
    E = mul_last(so3_exp_batch_last(b1[:, None] * t3), so3_exp_batch_last(b2[:, None] * t4))
    t5 = angle_about(b3, b2[:, None], np.einsum("jin,jkn,k->in", E, G, b2))
    return np.stack([t1, t2, w.prismatic_home + length - w.length_home, t3, t4, t5])


def _take_chain(ch: ChainPose, rows) -> ChainPose:
    return ChainPose(axes=take_last(ch.axes, rows), points=take_last(ch.points, rows), R=take_last(ch.R, rows),
                     p=take_last(ch.p, rows), bodies=take_last(ch.bodies, rows))


def take_closure(cl: Closure, rows) -> Closure:
    """The rows ``rows`` (a mask or indices) of a closure's batch."""
    return Closure(R=take_last(cl.R, rows), p=take_last(cl.p, rows), parasitic=take_last(cl.parasitic, rows),
                   q=[take_last(q, rows) for q in cl.q], chains=[_take_chain(ch, rows) for ch in cl.chains],
                   residual=np.asarray(cl.residual)[rows], steps=cl.steps)


def _newton_step(limbs, chains: list[ChainPose], e: list, R_X, p_X) -> tuple[np.ndarray, list]:
    """One Newton step of the rows given: the parasitic step ``dc`` (3, n) from the constraining limbs'
    projected normal equations, then each limb's joint step (n_i, n); non-finite steps are 0."""
    N = p_X.shape[-1]
    A = coordinate_twists(R_X, p_X, "xyc")
    M, b, bases = np.zeros((3, 3, N)), np.zeros((3, N)), []
    constraining = False
    for lb, ch, ei in zip(limbs, chains, e, strict=True):
        J = ch.twists(lb.kinds)
        if lb.n_dof < 6:
            basis, perp = _projected(J, np.concatenate([A, ei[:, None]], axis=1))
            M += np.einsum("wkn,wln->kln", perp[:, :3], perp[:, :3])
            b -= np.einsum("wkn,wn->kn", perp[:, :3], perp[:, 3])
            constraining = True
        else:
            basis, _ = _projected(J, A[:, :0])
        bases.append(basis)
    with np.errstate(invalid="ignore", over="ignore"):
        dc = solve_small_batch_last(M, b[:, None])[:, 0] if constraining else np.zeros((3, N))
    dc = np.where(np.isfinite(dc), dc, 0.0)
    dq = []
    for basis, ei in zip(bases, e, strict=True):
        step = _joint_steps(basis, ei + np.einsum("wkn,kn->wn", A, dc))
        dq.append(np.where(np.isfinite(step), step, 0.0))
    return dc, dq


def independent_rates(head: Head, cl: Closure, psi) -> tuple[np.ndarray, list]:
    """Platform twists per unit ``(z, psi, theta)`` with the parasitic motion implied (6, 3, N), and per
    limb the joint rates ``dq_i / d(z, psi, theta)`` (n_i, 3, N).

    The parasitic rates keep every limb's loop closed: the part of the platform twist outside the
    span of each constraining limb's joint twists vanishes (least squares over the limbs, exact at
    an assembled pose).
    """
    N = cl.p.shape[-1]
    A_ind = coordinate_twists(cl.R, cl.p, "zab")
    A_dep = coordinate_twists(cl.R, cl.p, "xyc")
    M, b, bases = np.zeros((3, 3, N)), np.zeros((3, 3, N)), []
    for lb, ch in zip(head.limbs, cl.chains, strict=True):
        J = ch.twists(lb.kinds)
        basis, perp = _projected(J, np.concatenate([A_dep, A_ind], axis=1))
        bases.append(basis)
        if lb.n_dof < 6:
            M += np.einsum("wkn,wln->kln", perp[:, :3], perp[:, :3])
            b -= np.einsum("wkn,wln->kln", perp[:, :3], perp[:, 3:])
    with np.errstate(invalid="ignore", over="ignore"):
        rates = solve_small_batch_last(M, b)  # d(x, y, phi) / d(z, psi, theta), (3, 3, N)
    twists = A_ind + np.einsum("wkn,kln->wln", A_dep, rates)
    joint = [np.stack([_joint_steps(basis, twists[:, k]) for k in range(3)], axis=1) for basis in bases]
    return twists, joint


def actuator_rates(head: Head, joint_rates: list) -> np.ndarray:
    """``d(d_1..d_k) / d(z, psi, theta)`` (k, 3, N) from :func:`independent_rates`'s joint rates."""
    return np.stack([joint_rates[i][head.limbs[i].actuated_dof] for i in head.actuated_limbs])


def cone_angles(limb: Limb, chain: ChainPose) -> dict[int, np.ndarray]:
    """Cone angle (N,) of each S joint of the limb (by joint index): the tilt of its stud (the link
    that carries the ball) between the bodies before and after it, rad."""
    out = {}
    start = 0
    for k, j in enumerate(limb.joints):
        if j.type == "S":
            rel = np.einsum("jin,jkn->ikn", chain.bodies[start], chain.bodies[start + 3])
            c = np.einsum("i,ikn,k->n", j.stud, rel, j.stud)
            out[k] = np.arccos(np.clip(c, -1.0, 1.0))
        start += j.dof
    return out


def limit_reasons(head: Head, q: list, chains: list) -> np.ndarray:
    """Reachability bits (N,) of the joint limits: strokes of the actuated joints, ranges of the
    passive prismatic ones, and the R, U and S limits (deflections from home)."""
    N = q[0].shape[-1]
    reasons = np.zeros(N, dtype=int)
    for lb, qi, ch in zip(head.limbs, q, chains, strict=True):
        cones = cone_angles(lb, ch)
        for k, j in enumerate(lb.joints):
            rows = np.flatnonzero(lb.joint_of == k)
            values = qi[rows].T if j.type == "P" else (qi[rows] - lb.q_home[rows, None]).T
            bad = JOINT_TYPES[j.type].limit_exceeded(j, values, cones.get(k))
            bit = (REASON_STROKE if j.actuated else REASON_PRISMATIC) if j.type == "P" else JOINT_TYPES[j.type].reason
            reasons |= np.where(bad, bit, 0)
    return reasons
