"""Exact nonlinear error model: the linear one validated against it, the calibration's simulated
measurements and fits, built machines' motion (not in the paper).

The machine is rebuilt with every local frame displaced by a *finite* rigid transform
(frame ``j`` relative to frame ``j-1``: origin moved by ``(dx, dy, dz)``, orientation turned
by ``Exp(dpsi, dtheta, dphi)`` about the origin, both in frame ``j-1`` axes -- the finite
version of the definition in :mod:`hkmu.model.errors`), actuators displaced by their zero
offsets, and the loops closed numerically.  The terminal error is the exact displacement
of the tool point and the exact rotation of the platform relative to the (displaced)
worktable.

Overconstraint: the ``paper`` closure keeps, per limb, the actuation and the constraint
force and drops the constraint couple of each PRU limb.  Its exact counterpart releases
that couple: each U joint gets a virtual third rotation about the normal of its two axes
(the U becomes an S).  Then 6 platform coordinates plus 4 joint variables per limb meet
3 x 6 loop equations exactly, solved by Newton's method (batched over cases).

The ``lstsq`` closure minimises the weighted violations of all wrench equations.  Its exact
counterpart gives every limb virtual compliant joints, one per constraint wrench, whose
twists are dual to the limb's wrenches (``W_r . t_s = delta_rs``, reciprocal to its passive
joints), and frees the slider: then every limb follows any platform pose, and the pose is
the one that minimises ``sum (slider slack)^2 + (force-joint travel)^2 + (L couple-joint
angle)^2`` -- the same rows and weights as the linear least squares -- subject to the 18
loop equations (an equality-constrained least squares, Gauss-Newton on its KKT system).

Nothing here uses the wrenches or the error twists of the linear model, only the local
frames that define what each error means.

Layout: inside the loops the batch is the last axis (vectors (3, N), frames (3, 3, N), twists
(6, N)), so that every component is one contiguous row and each operation runs over whole rows
(about twice as fast as (N, 3, 3) stacks of small matrices); the results (:class:`ExactPose`,
:class:`ExactCommands`) have the batch first, as everywhere else.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from hkmu.core.exceptions import HkmuError
from hkmu.core.linalg import apply_last as _apply
from hkmu.core.linalg import apply_t_last as _apply_t
from hkmu.core.linalg import back_substitute_last as _back_substitute
from hkmu.core.linalg import mul_last as _mul
from hkmu.core.linalg import mul_t_last as _mul_t
from hkmu.core.linalg import orthonormal_columns_last as _orthonormal_columns
from hkmu.core.linalg import solve_small_batch_last
from hkmu.core.linalg import take_last as _take
from hkmu.core.linalg import tmul_last as _tmul
from hkmu.core.screws import (
    adjoint,
    cross,
    se3_exp_batch_last,
    so3_exp_batch_last,
    so3_log,
    so3_log_batch_last,
    transform,
    transform_inverse,
)
from hkmu.geometry.kinematics import inverse_kinematics, limb_joint_axes, limb_wrenches
from hkmu.geometry.machine import COMPONENTS, Machine
from hkmu.geometry.poses import IKResult, JointAxes, check_poses, joint_twists, serial_joint_axes
from hkmu.model.closure import RULES
from hkmu.model.errors import ErrorModel
from hkmu.model.frames import chain_frames


def _turned(R, q, first: int, second: int):
    """``R`` (3, 3, N) with its columns ``first``, ``second`` turned by angles ``q`` (N,): ``R @ Rz(q)``
    for columns 0, 1, ``R @ Rx(q)`` for 1, 2."""
    c, s = np.cos(q), np.sin(q)
    u, v = R[:, first], R[:, second]
    out = np.empty(R.shape[:-1] + q.shape)
    out[:, first] = c * u + s * v
    out[:, second] = c * v - s * u
    other = 3 - first - second
    out[:, other] = R[:, other]
    return out


def _selection(act: np.ndarray, N: int):
    """Index of the active rows: a slice (views, no copies) while all N are active."""
    return slice(None) if act.size == N else act


def _batch_last(a: np.ndarray, axes: int) -> np.ndarray:
    """(N, ...) with ``axes`` trailing axes -> (..., N) contiguous (the rows moved last)."""
    return np.ascontiguousarray(np.moveaxis(a, -axes - 1, -1))


def _batch_first(a: np.ndarray) -> np.ndarray:
    """(..., N) -> (N, ...) contiguous."""
    return np.ascontiguousarray(np.moveaxis(a, -1, 0))


def _twist(axis, point):
    """Unit twist ``(s, r x s)`` of a line, (6, N)."""
    return np.concatenate([axis, cross(point, axis, axis=0)], axis=0)


def _force(direction, point):
    """Unit force along a line as a wrench ``(r x f, f)``, (6, N)."""
    return np.concatenate([cross(point, direction, axis=0), direction], axis=0)


@dataclass(frozen=True, eq=False)
class _Chain:
    """Nominal relative frames of one chain at a batch of poses, and where its errors sit.

    Frame ``j`` relative to frame ``j-1`` (j = 1 .. n+1) has orientation ``R_rel[j-1]``
    and origin ``p_rel[j-1]`` (in frame ``j-1`` axes; joint-major, the batch last); the joints'
    deviations from the nominal are applied about (along) the z axis of their frame.
    ``wrenches`` (limbs only, (k, 6, N)): a basis of the wrenches reciprocal to the limb's passive
    joints (the virtual rotation of a released U included) at the nominal pose -- for a P-R-U/S limb
    the actuation force along the link and the constraint force along the R axis, through ``B_i``.
    """

    kinds: str
    sign: np.ndarray  # (n,)
    R_rel: np.ndarray  # (n+1, 3, 3, N)
    p_rel: np.ndarray  # (n+1, 3, N)
    R_end: np.ndarray  # (3, 3, N) nominal end frame (fixed frame)
    p_end: np.ndarray  # (3, N)
    slots: np.ndarray  # (n+1, 6): column of each (frame, component) in the error vector, -1 if not an error
    zero_cols: list  # (joint index, error column of its zero offset, actuator index)
    virtual_after: int | None  # joint index after which a virtual x-rotation is inserted (a released U)
    wrenches: np.ndarray | None = None
    actuated: int | None = 0  # joint index of the driven joint (None: a passive limb)
    actuator: int | None = None  # its actuator index (d1 = 0, ...)

    @property
    def stack(self) -> np.ndarray:
        """Joint index of each twist :func:`_forward` stacks (the virtual rotation is -1), (k,)."""
        joints = list(range(len(self.kinds)))
        if self.virtual_after is not None:
            joints.insert(self.virtual_after + 1, -1)
        return np.array(joints)

    @property
    def passive(self) -> np.ndarray:
        """Positions in :func:`_forward`'s twist stack of the passive joints (and the virtual one)."""
        return np.flatnonzero(self.stack != (-2 if self.actuated is None else self.actuated))

    @property
    def driven(self) -> int | None:
        """Position of the driven joint's twist in :func:`_forward`'s stack, or None."""
        return None if self.actuated is None else int(np.flatnonzero(self.stack == self.actuated)[0])


@dataclass(frozen=True, eq=False)
class _Nominal:
    """The nominal machine at a batch of poses, as the exact model uses it."""

    limbs: list[_Chain]
    serial: _Chain
    # None in a nominal machine taken at rows of another one (NominalMachine.take)
    ik: IKResult | None
    limb_axes: list[JointAxes] | None
    limb_frames: list[tuple[np.ndarray, np.ndarray]] | None


def _chain(axes: JointAxes, frames, name: str, col: dict, zero: list, virtual: int | None,
           wrenches: np.ndarray | None = None, actuated: int | None = 0, actuator: int | None = None) -> _Chain:
    R = _batch_last(frames[0], 3)  # (n+2, 3, 3, N), joint-major
    O = _batch_last(frames[1], 2)  # (n+2, 3, N)
    R_rel = _tmul(R[:-1], R[1:])
    p_rel = _apply_t(R[:-1], O[1:] - O[:-1])
    n = len(axes.kinds)
    slots = -np.ones((n + 1, 6), dtype=int)
    for j in range(1, n + 2):
        for c_idx, c in enumerate(COMPONENTS):
            slots[j - 1, c_idx] = col.get(f"d{c}_{name}_{j}", -1)
    return _Chain(kinds=axes.kinds, sign=axes.sign, R_rel=R_rel, p_rel=p_rel, R_end=R[-1], p_end=O[-1],
                  slots=slots, zero_cols=zero, virtual_after=virtual, wrenches=wrenches, actuated=actuated,
                  actuator=actuator)


def _nominal(model: ErrorModel, pose: np.ndarray) -> _Nominal:
    m = model.machine
    ik = inverse_kinematics(m, pose, check=False)
    n_act, limbs = m.n_head_actuators, m.head.limbs
    col = {e.name: k for k, e in enumerate(model.errors)}
    limb_axes = limb_joint_axes(m, ik.state)
    all_axes = limb_axes + [serial_joint_axes(m, ik.d[..., n_act:])]
    frames = [chain_frames(c) for c in all_axes]
    chains = []
    released = _released_pins(m)
    for k, (axes, fr, name) in enumerate(zip(all_axes, frames, m.chain_names, strict=True)):
        if k < len(limbs):
            lb = limbs[k]
            a = lb.actuated_dof
            actuator = m.head.actuated_limbs.index(k) if a is not None else None
            zero = [] if a is None else [(a, col[f"dw_{name}_{a + 1}"], actuator)]
            virtual = released[k]
            wrenches = _classic_wrenches(m, ik.state, k, len(pose)) if m.classic else \
                _passive_wrenches(axes, a, virtual)
            chains.append(_chain(axes, fr, name, col, zero, virtual, wrenches, a, actuator))
        else:
            zero = [(j, col[f"dw_{name}_{j + 1}"], n_act + m.serial_chain[j]) for j in range(len(axes.kinds))]
            chains.append(_chain(axes, fr, name, col, zero, None, None))
    return _Nominal(limbs=chains[:len(limbs)], serial=chains[len(limbs)], ik=ik, limb_axes=limb_axes,
                    limb_frames=frames[:len(limbs)])


def _released_pins(m: Machine) -> list[int | None]:
    """Per limb, the joint index after which the paper closure's virtual rotation sits (the first axis
    of the U whose cross-pin couple it releases), or None: the closed-form class releases every
    PRU limb's U (after joint index 2), a head of joint chains the couples of
    :func:`hkmu.head.mobility.released_couples`."""
    if m.classic:
        return [2 if lb.joints == "PRU" else None for lb in m.limbs]
    from hkmu.head.mobility import cross_pins, released_couples

    dropped = released_couples(m.head)
    out: list[int | None] = []
    for k, lb in enumerate(m.head.limbs):
        pins = cross_pins(lb, lb.home_twists)
        if dropped.count(k) > 1:
            raise HkmuError(m.source, f"head.limbs[{k}]", "the exact paper closure releases one U cross-pin per limb; "
                                                          "this limb would need more")
        out.append(pins[0][0] if dropped.count(k) else None)
    return out


def _classic_wrenches(m: Machine, st, k: int, N: int) -> np.ndarray:
    """The closed-form class's reciprocal wrenches of limb ``k``: the forces along the link and along
    the R axis through ``B`` (2, 6, N)."""
    B, sR = st.B[:, k].T, np.broadcast_to(np.reshape(m.limbs[k].revolute_axis, (3, 1)), (3, N))
    return np.stack([_force(st.link[:, k].T, B), _force(sR, B)], axis=0)


def _passive_wrenches(axes: JointAxes, actuated: int | None, virtual: int | None) -> np.ndarray:
    """A basis (k, 6, N) of the wrenches reciprocal to a limb's passive joints and its virtual rotation
    (the null space of their twists, :func:`hkmu.head.mobility.null_space`) at the nominal poses."""
    from hkmu.head.mobility import null_space, virtual_rotations

    tw = joint_twists(axes)  # (N, n, 6)
    rows = [np.delete(tw, actuated, axis=-2) if actuated is not None else tw]
    if virtual is not None:
        n = cross(tw[..., virtual, :3], tw[..., virtual + 1, :3])
        n = n / np.linalg.norm(n, axis=-1, keepdims=True)
        rows.append(virtual_rotations(tw, [(virtual, n)]))
    passive = np.concatenate(rows, axis=-2)
    return _batch_last(null_space(passive, 6 - passive.shape[-2]), 2)


def _perturbed(chain: _Chain, delta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Relative frames with the finite errors applied: (n+1, 3, 3, N) and (n+1, 3, N) (``delta`` (N, n_errors)
    or one error vector (1, n_errors) for every row)."""
    d = np.where(chain.slots >= 0, delta[:, np.maximum(chain.slots, 0)], 0.0)  # (N or 1, n+1, 6)
    d = np.ascontiguousarray(np.transpose(d, (1, 2, 0)))  # (n+1, 6, N or 1)
    return _mul(so3_exp_batch_last(d[:, 3:]), chain.R_rel), chain.p_rel + d[:, :3]


def _actuated(chain: _Chain, delta: np.ndarray, actuators: np.ndarray | None) -> np.ndarray:
    """Initial joint deviations (n, N): zero offsets (plus the extra actuator motion) on the actuated joints."""
    q = np.zeros((len(chain.kinds), chain.R_rel.shape[-1]))
    for j, col, act in chain.zero_cols:
        q[j] = delta[:, col] + (actuators[:, act] if actuators is not None else 0.0)
    return q


def _forward(chain: _Chain, R_rel, p_rel, q, qv=None, extra=None, ve=None):
    """End frame and joint twists (fixed frame, about the origin) of a chain (n >= 1 joints) at joint
    deviations q (n, N).

    ``R_rel``, ``p_rel``: the chain's relative frames (:func:`_perturbed`).
    ``qv`` (N,): the paper closure's virtual rotation after the first U axis; ``extra`` (m, 6, N)
    with values ``ve`` (m, N): the lstsq closure's virtual screw joints after the last joint,
    twists in the last joint frame.

    Returns
    -------
    R, p : (3, 3, N), (3, N)  the chain's end frame.
    twists : (k, 6, N)  unit twists of the joints (then the virtual ones) at the current configuration.
    """
    N = q.shape[-1]
    R = np.broadcast_to(R_rel[0], (3, 3, N))  # frame 1 (frame 0 is the fixed frame)
    p = np.broadcast_to(p_rel[0], (3, N))
    twists = []
    for j, kind in enumerate(chain.kinds):
        if j:
            p = p + _apply(R, p_rel[j])
            R = _mul(R, R_rel[j])
        z = R[:, 2]
        if kind == "R":
            twists.append(_twist(z, p))
            R = _turned(R, q[j], 0, 1)
        else:
            twists.append(np.concatenate([np.zeros_like(z), chain.sign[j] * z], axis=0))
            p = p + (chain.sign[j] * q[j]) * z
        if chain.virtual_after == j and qv is not None:
            twists.append(_twist(R[:, 0], p))
            R = _turned(R, qv, 1, 2)
    if extra is not None:
        for k in range(extra.shape[0]):
            w = _apply(R, extra[k, :3])
            twists.append(np.concatenate([w, cross(p, w, axis=0) + _apply(R, extra[k, 3:])], axis=0))
            R_E, p_E = se3_exp_batch_last(extra[k] * ve[k])
            p = p + _apply(R, p_E)
            R = _mul(R, R_E)
    p = p + _apply(R, p_rel[-1])
    R = _mul(R, R_rel[-1])
    return R, p, np.stack(twists, axis=0)


def _pose_error(R_F, p_F, R_X, p_X):
    """Twist-like residual of frame F relative to X: (log(R_F R_X^T), p_F - R_F R_X^T p_X), (6, N)."""
    Re = _mul_t(R_F, R_X)
    return np.concatenate([so3_log_batch_last(Re), p_F - _apply(Re, p_X)], axis=0)


def _moved(R_X, p_X, twist):
    """Frames (3, 3, N), (3, N) moved by small fixed-frame twists (6, N): rotation Exp(omega), then translation v."""
    Rw = so3_exp_batch_last(twist[:3])
    return _mul(Rw, R_X), _apply(Rw, p_X) + twist[3:6]


def _newton_step(limbs: list[_Chain], twists: list[np.ndarray], res: list[np.ndarray], rows) -> tuple:
    """The Newton step of the paper closure, reduced to the platform: ``J_i dq_i - dX = -r_i`` for every limb.

    The wrenches reciprocal to limb i's passive joints (the nominal ones, ``_Chain.wrenches``,
    with the span of the current joint twists projected out) give ``W_i dX = W_i r_i``: six
    equations for the platform's step ``dX``; then ``dq_i`` from ``J_i dq_i = dX - r_i``.
    The same step as the full (6 + sum m_i)-square Newton system, at a fraction of its cost.

    Parameters
    ----------
    twists : list of (m_i, 6, n)  passive joint twists per limb; res : list of (6, n) loop residuals.
    rows : (n,)  rows of the batch (to pick the limbs' wrenches).

    Returns ``dX`` (6, n) and the per-limb joint steps (m_i, n).
    """
    bases, W_rows, rhs = [], [], []
    for c, tw, r in zip(limbs, twists, res, strict=True):
        Q, U = _orthonormal_columns(np.ascontiguousarray(np.swapaxes(tw, 0, 1)))  # (6, m, n)
        assert c.wrenches is not None  # a limb's chain has its wrenches
        W0 = _take(c.wrenches, rows)  # (2, 6, n)
        W = W0 - np.einsum("amn,wmn->awn", np.einsum("awn,wmn->amn", W0, Q), Q)  # the span of Q projected out
        W_rows.append(W)
        rhs.append(np.einsum("awn,wn->an", W, r))
        bases.append((Q, U))
    dX = solve_small_batch_last(np.concatenate(W_rows, axis=0), np.concatenate(rhs, axis=0)[:, None])[:, 0]
    steps = []
    for (Q, U), r in zip(bases, res, strict=True):
        steps.append(_back_substitute(U, np.einsum("wmn,wn->mn", Q, dX - r)))  # U^-1 Q^T (dX - r), (m, n)
    return dX, steps


def _passive_twists(chain: _Chain, tw: np.ndarray) -> np.ndarray:
    """The twists (m, 6, n) of a chain's passive joints (and virtual rotation) among all its twists."""
    return tw[1:] if chain.actuated == 0 else np.take(tw, chain.passive, axis=0)


def _add_passive(chain: _Chain, q: np.ndarray, qv, rows, dq: np.ndarray) -> None:
    """Add a Newton step (m, n) to a limb's passive joints q (n_joints, N) (and its virtual rotation), in place."""
    if chain.actuated == 0:  # the driven joint first (a slider at the base): slices, no index arrays
        split = chain.virtual_after
        if split is None:
            q[1:, rows] += dq
        else:  # free joints 1..n-1, the virtual one after joint index ``split``
            q[1:, rows] += np.concatenate([dq[:split], dq[split + 1:]], axis=0)
            qv[rows] += dq[split]
        return
    targets = chain.stack[chain.passive]
    joints = targets >= 0
    q[np.ix_(targets[joints], np.asarray(rows))] += dq[joints]
    if not joints.all():
        qv[rows] += dq[np.flatnonzero(~joints)[0]]


def close_parallel(limbs: list[_Chain], delta: np.ndarray, actuators: np.ndarray | None = None, *,
                   tol: float = 1e-15, max_iter: int = 30):
    """Platform pose of the displaced machine (paper closure), by Newton's method.

    Unknowns: the platform pose and, per limb, the passive joints (the virtual rotation of a
    PRU included); the actuated slider is locked at its zero offset (plus ``actuators``).
    Each row stops when its largest loop residual is below ``tol``.

    Returns
    -------
    R, p : (3, 3, N), (3, N)  platform pose, fixed frame.
    residual : (N,)  largest loop residual (rad or m); NaN where the step failed.
    """
    N = limbs[0].R_rel.shape[-1]
    frames = [_perturbed(c, delta) for c in limbs]
    q = [_actuated(c, delta, actuators) for c in limbs]
    qv = [np.zeros(N) if c.virtual_after is not None else None for c in limbs]
    R_X, p_X = limbs[0].R_end.copy(), limbs[0].p_end.copy()
    worst = np.zeros(N)
    act = np.arange(N)
    for _ in range(max_iter):
        twists, res = [], []
        sel = _selection(act, N)
        for i, c in enumerate(limbs):
            R_i, p_i = frames[i]
            qv_i = qv[i]
            R_F, p_F, tw = _forward(c, _take(R_i, sel), _take(p_i, sel), _take(q[i], sel),
                                    None if qv_i is None else qv_i[sel])
            res.append(_pose_error(R_F, p_F, _take(R_X, sel), _take(p_X, sel)))
            twists.append(_passive_twists(c, tw))  # the driven joint is locked
        worst[sel] = np.max([np.abs(r).max(axis=0) for r in res], axis=0)
        keep = worst[act] >= tol  # Newton steps only where the loops are still open (NaN: failed, stop)
        if not keep.any():
            break
        act, twists, res = act[keep], [_take(t, keep) for t in twists], [_take(r, keep) for r in res]
        dX, steps = _newton_step(limbs, twists, res, act)
        R_X[..., act], p_X[..., act] = _moved(_take(R_X, act), _take(p_X, act), dX)
        for i, c in enumerate(limbs):
            _add_passive(c, q[i], qv[i], act, steps[i])
    return R_X, p_X, worst


def _lstsq_virtual_joints(model: ErrorModel, nom: _Nominal) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per limb: twists (m, 6, N) of the virtual joints in the last joint frame and the row weights (m + 1,).

    The virtual twists are dual to the limb's constraint wrenches and reciprocal to its
    actuation wrench (normalised as in Eq 18); the weights are 1 for the slider's slack and the
    force joints, ``L`` for the couple joints (the lstsq closure's rows).
    """
    m = model.machine
    out = []
    assert nom.ik is not None and nom.limb_axes is not None and nom.limb_frames is not None  # not a taken one
    wrenches = limb_wrenches(m, nom.ik.state, nom.limb_axes)
    for chain, c, (R, O), W in zip(nom.limb_axes, nom.limbs, nom.limb_frames, wrenches, strict=True):
        forces, couples = W["constraint_forces"], W["constraint_couples"]
        assert forces is not None and couples is not None
        blocks = [forces, couples]
        if c.actuated is not None:
            actuation = W["actuation"]
            assert actuation is not None  # a limb with a driven joint has an actuation wrench
            xi = joint_twists(chain)[..., c.actuated, :]
            wa = actuation / np.einsum("...i,...i->...", actuation, xi)[..., None]
            blocks.insert(0, wa[..., None, :])
        rows = np.concatenate(blocks, axis=-2)
        dual = np.swapaxes(rows, -1, -2) @ np.linalg.inv(rows @ np.swapaxes(rows, -1, -2))  # (N, 6, r): W T = I
        n = len(chain.kinds)
        F_last = transform(R[..., n, :, :], O[..., n, :])
        first = 0 if c.actuated is None else 1  # the actuation's dual is the driven joint itself
        local = np.einsum("nij,njk->nki", adjoint(transform_inverse(F_last)), dual[..., first:])  # (N, r-1, 6)
        weights = np.array([1.0] * (first + forces.shape[-2]) + [model.couple_length] * couples.shape[-2])
        out.append((_batch_last(local, 2), weights))
    return out


def _lstsq_step(blocks: list) -> tuple[np.ndarray, list]:
    """Gauss-Newton step of the lstsq closure with the loop equations eliminated.

    Each limb has as many joints (slider, passive, virtual) as the loop has equations, so its
    linearised loop ``J_i dz_i - dX = -r_i`` gives ``dz_i = J_i^-1 (dX - r_i)``; the weighted
    cost rows (the slider's slack and the virtual joints) then give 6 normal equations for the
    platform's step ``dX`` -- the same step as the KKT system of the constrained least squares.

    Parameters
    ----------
    blocks : list of (twists (6, 6, n), residual (6, n), cost values (k, n), weights (k,), cost rows (k,))

    Returns ``dX`` (6, n) and the joint steps ``dz_i`` (6, n) per limb.
    """
    n = blocks[0][1].shape[-1]
    AtA, Atb, sols = np.zeros((6, 6, n)), np.zeros((6, n)), []
    eye = np.broadcast_to(np.eye(6)[..., None], (6, 6, n))
    for tw, r, cur, wts, sel in blocks:
        sol = solve_small_batch_last(np.swapaxes(tw, 0, 1), np.concatenate([eye, -r[:, None]], axis=1))
        M, z0 = sol[:, :6], sol[:, 6]  # dz = z0 + M dX
        A = wts[:, None, None] * M[sel]
        b = wts[:, None] * (cur + z0[sel])
        AtA += np.einsum("kin,kjn->ijn", A, A)
        Atb += np.einsum("kin,kn->in", A, b)
        sols.append((M, z0))
    dX = solve_small_batch_last(AtA, -Atb[:, None])[:, 0]
    return dX, [z0 + np.einsum("ijn,jn->in", M, dX) for M, z0 in sols]


STEP_ROUND_OFF = 1e-15
"""A Gauss-Newton step of the lstsq closure below this (m or rad) is round-off: the row has converged."""
STEP_FLOOR = 1e-13
"""Below this, a step that is not half the last one is round-off too (about 1e-15 m on the shipped machine)."""


def close_parallel_lstsq(limbs: list[_Chain], virtual, delta: np.ndarray, actuators: np.ndarray | None = None, *,
                         tol: float = 1e-15, max_iter: int = 40):
    """Platform pose of the displaced machine under the lstsq closure (see the module docstring).

    Gauss-Newton on ``min |r|^2`` subject to the loop equations (:func:`_lstsq_step`), where
    ``r`` stacks, per limb, ``w (q_slider - dw)`` and ``w q_virtual``; each row stops when its
    loops close to ``tol`` and its step is below :data:`STEP_ROUND_OFF` or, below
    :data:`STEP_FLOOR`, shrinks by less than half: the steps have reached round-off (on the
    shipped machine after 4-5 steps; waiting for a step below 1e-15 took up to 17).

    Returns
    -------
    R, p : (3, 3, N), (3, N)  platform pose.
    residual : (N,)  largest loop residual.
    """
    N = limbs[0].R_rel.shape[-1]
    frames = [_perturbed(c, delta) for c in limbs]
    q = [_actuated(c, delta, actuators) for c in limbs]
    driven = [[] if c.actuated is None else [c.actuated] for c in limbs]
    target = [qq[d].copy() for qq, d in zip(q, driven, strict=True)]
    v = [np.zeros((loc.shape[0], N)) for loc, _ in virtual]
    sel = [np.array(d + list(range(len(c.kinds), len(c.kinds) + loc.shape[0])), dtype=int)
           for c, d, (loc, _) in zip(limbs, driven, virtual, strict=True)]
    R_X, p_X = limbs[0].R_end.copy(), limbs[0].p_end.copy()
    act = np.arange(N)
    last = np.full(N, np.inf)  # each row's last step
    for _ in range(max_iter):
        ix = _selection(act, N)
        blocks, worst = [], np.zeros(len(act))
        for i, (c, (loc, wts)) in enumerate(zip(limbs, virtual, strict=True)):
            R_i, p_i = frames[i]
            R_F, p_F, tw = _forward(c, _take(R_i, ix), _take(p_i, ix), _take(q[i], ix), extra=_take(loc, ix),
                                    ve=_take(v[i], ix))
            r = _pose_error(R_F, p_F, _take(R_X, ix), _take(p_X, ix))
            worst = np.maximum(worst, np.abs(r).max(axis=0))
            cur = np.concatenate([_take(q[i][driven[i]], ix) - _take(target[i], ix), _take(v[i], ix)], axis=0)
            blocks.append((tw, r, cur, wts, sel[i]))
        dX, dz = _lstsq_step(blocks)
        R_X[..., act], p_X[..., act] = _moved(_take(R_X, act), _take(p_X, act), dX)
        big = np.abs(dX).max(axis=0)
        for i, c in enumerate(limbs):
            n_j = len(c.kinds)
            q[i][:, act] += dz[i][:n_j]
            v[i][:, act] += dz[i][n_j:]
            big = np.maximum(big, np.abs(dz[i]).max(axis=0))
        at_floor = (big < STEP_ROUND_OFF) | ((big < STEP_FLOOR) & (big > 0.5 * last[act]))
        last[act] = big
        act = act[~((worst < tol) & at_floor) & np.isfinite(big)]
        if act.size == 0:
            break
    worst = np.zeros(N)
    for i, (c, (loc, _)) in enumerate(zip(limbs, virtual, strict=True)):
        R_F, p_F, _ = _forward(c, *frames[i], q[i], extra=loc, ve=v[i])
        worst = np.maximum(worst, np.abs(_pose_error(R_F, p_F, R_X, p_X)).max(axis=0))
    return R_X, p_X, worst


@dataclass(frozen=True, eq=False)
class ExactPose:
    """The platform of a displaced machine relative to its (displaced) worktable, from the exact model.

    Attributes
    ----------
    R, p : ndarray (N, 3, 3), (N, 3)
        Actual orientation of the platform frame and position of ``O'`` in the frame of the
        actual worktable (worktable axes), rad-free and m.
    R0, p0 : ndarray (N, 3, 3), (N, 3)
        The same for the nominal machine at the nominal pose (``p0`` is ``(x0, y0, z0)``).
    residual : ndarray (N,)
        Largest loop-closure residual left by Newton's method (rad or m).
    """

    R: np.ndarray
    p: np.ndarray
    R0: np.ndarray
    p0: np.ndarray
    residual: np.ndarray


@dataclass(frozen=True, eq=False)
class NominalMachine:
    """The exact model's nominal machine at a batch of poses, prepared once for many error vectors.

    Build it with :func:`prepare_exact`; :meth:`take` repeats its rows (e.g. the same commands
    for many machines) without recomputing the frames.
    """

    nominal: _Nominal
    virtual: list | None  # lstsq closure: per limb (virtual twists (m, 6, N), weights)

    @property
    def n_rows(self) -> int:
        return int(self.nominal.serial.R_end.shape[-1])

    def take(self, rows) -> NominalMachine:
        """The nominal machine at ``rows`` of this one (indices, repeats allowed)."""
        rows = np.asarray(rows, int)
        nom = self.nominal
        virtual = None if self.virtual is None else [(_take(local, rows), w) for local, w in self.virtual]
        taken = _Nominal(limbs=[_take_chain(c, rows) for c in nom.limbs], serial=_take_chain(nom.serial, rows),
                         ik=None, limb_axes=None, limb_frames=None)
        return NominalMachine(nominal=taken, virtual=virtual)


def _take_chain(c: _Chain, rows) -> _Chain:
    return replace(c, R_rel=_take(c.R_rel, rows), p_rel=_take(c.p_rel, rows), R_end=_take(c.R_end, rows),
                   p_end=_take(c.p_end, rows), wrenches=None if c.wrenches is None else _take(c.wrenches, rows))


def prepare_exact(model: ErrorModel, pose) -> NominalMachine:
    """The nominal machine of the exact model at poses ``(psi, theta, x0, y0, z0)`` (N, 5)."""
    nom = _nominal(model, np.atleast_2d(check_poses(pose)))
    prepare = model.rule.prepare
    return NominalMachine(nominal=nom, virtual=None if prepare is None else prepare(model, nom))


def exact_pose(model: ErrorModel, pose, delta, actuators=None, *, tol: float = 1e-15,
               prepared: NominalMachine | None = None) -> ExactPose:
    """Exact pose of the platform of displaced machines relative to their worktable.

    Parameters
    ----------
    model : ErrorModel
        Its closure (``paper`` or ``lstsq``) decides how the overconstraint is resolved.
    pose : array_like (N, 5) or (5,)
        Nominal poses ``(psi, theta, x0, y0, z0)``, rad and m: the actuators are at the
        nominal inverse kinematics of these poses.  Ignored when ``prepared`` is given.
    delta : array_like (N, n_errors) or (n_errors,)
        Error vectors, SI, in the order of ``model.errors`` (broadcast against ``pose``).
    actuators : array_like (N, 5), optional
        Extra actuator displacements added to the commands (actuator order d1..d5), m.
    tol : float
        Newton's method stops on each row when its loop residual is below this (m or rad).
    prepared : NominalMachine, optional
        The nominal machine at the poses (:func:`prepare_exact`), to reuse across calls.

    Returns
    -------
    ExactPose
    """
    delta = np.atleast_2d(np.asarray(delta, float))
    if prepared is None:
        pose = np.atleast_2d(check_poses(pose))
        prepared = prepare_exact(model, np.broadcast_to(pose, (max(len(pose), len(delta)), 5)))
    N = prepared.n_rows
    if len(delta) != 1:  # one error vector (a built machine) stays one row: its frames are perturbed once
        delta = np.broadcast_to(delta, (N, delta.shape[-1]))
    if actuators is not None:
        actuators = np.broadcast_to(np.asarray(actuators, float), (N, len(model.machine.actuator_names)))
    nom = prepared.nominal
    assert model.rule.close is not None, "hkmu.model.exact registers each closure's exact counterpart"
    R_X, p_X, residual = model.rule.close(nom.limbs, prepared.virtual, delta, actuators, tol=tol)
    R_T, p_T, _ = _forward(nom.serial, *_perturbed(nom.serial, delta), _actuated(nom.serial, delta, actuators))
    return _relative_pose(nom, R_T, p_T, R_X, p_X, residual)


def _relative_pose(nom: _Nominal, R_T, p_T, R_X, p_X, residual) -> ExactPose:
    """The platform (R_X, p_X) relative to the worktable (R_T, p_T), both (3, 3, N), (3, N) in the fixed
    frame, and the nominal one, batch first."""
    T0, X0 = nom.serial, nom.limbs[0]
    p0 = _apply_t(T0.R_end, X0.p_end - T0.p_end)
    return ExactPose(R=_batch_first(_tmul(R_T, R_X)), p=_batch_first(_apply_t(R_T, p_X - p_T)),
                     R0=_batch_first(_tmul(T0.R_end, X0.R_end)), p0=_batch_first(p0), residual=residual)


def terminal_error(model: ErrorModel, pose, delta) -> tuple[np.ndarray, np.ndarray]:
    """Exact terminal error of the displaced machine, (omega, dp) per case.

    Parameters
    ----------
    model : ErrorModel
        Its closure (``paper`` or ``lstsq``) decides how the overconstraint is resolved.
    pose : array_like (N, 5) or (5,)
        Poses ``(psi, theta, x0, y0, z0)``, rad and m (broadcast against ``delta``).
    delta : array_like (N, n_errors)
        Error vectors, SI, in the order of ``model.errors``.

    Returns
    -------
    twist : ndarray (N, 6)
        ``(omega, dp)``: exact rotation vector of the platform relative to the worktable and
        displacement of the tool point, both in worktable axes (rad, m).
    residual : ndarray (N,)
        Largest loop-closure residual left by Newton's method.
    """
    ex = exact_pose(model, pose, delta)
    c = model.tool_offset * model.machine.spindle_axis  # the tool point in the platform frame
    dp = ex.p + ex.R @ c - (ex.p0 + ex.R0 @ c)
    dR = ex.R @ np.swapaxes(ex.R0, -1, -2)
    return np.concatenate([so3_log(dR), dp], axis=-1), ex.residual


def _close_paper(limbs: list[_Chain], virtual, delta: np.ndarray, actuators: np.ndarray | None = None, *,
                 tol: float = 1e-15):
    """The paper closure's exact counterpart (:func:`close_parallel`; ``virtual`` is not used)."""
    return close_parallel(limbs, delta, actuators, tol=tol)


RULES["paper"].close = _close_paper
RULES["lstsq"].prepare = _lstsq_virtual_joints
RULES["lstsq"].close = close_parallel_lstsq
