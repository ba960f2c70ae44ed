"""Exact nonlinear error model, used to validate the linear one (not in the paper).

The machine is rebuilt with every local frame displaced by a *finite* rigid transform
(frame ``j`` relative to frame ``j-1``: origin moved by ``(dx, dy, dz)``, orientation turned
by ``Exp(dpsi, dtheta, dphi)`` about the origin, both in frame ``j-1`` axes -- the finite
version of the definition in :mod:`hkmu.errors`), actuators displaced by their zero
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
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import ErrorModel, chain_frames
from .exceptions import HkmuError
from .kinematics import (
    check_poses,
    inverse_kinematics,
    joint_twists,
    limb_joint_axes,
    limb_wrenches,
    serial_joint_axes,
)
from .machine import COMPONENTS, Machine
from .screws import adjoint, rot_x, rot_z, se3_exp, so3_exp, so3_log, transform, transform_inverse

VALIDATION_SIZES = (1e-6, 1e-5, 1e-4)
"""Error sizes of ``hkmu validate`` (m for translations and zero offsets, rad for rotations)."""


def _rot_z(q):
    return transform(rot_z(q), np.zeros(np.shape(q) + (3,)))


def _rot_x(q):
    return transform(rot_x(q), np.zeros(np.shape(q) + (3,)))


def _trans_z(q):
    T = np.zeros(q.shape + (4, 4))
    T[..., 0, 0] = T[..., 1, 1] = T[..., 2, 2] = T[..., 3, 3] = 1.0
    T[..., 2, 3] = q
    return T


@dataclass(frozen=True, eq=False)
class _Chain:
    """Nominal relative transforms of one chain and where its errors sit in the error vector."""

    kinds: str
    sign: np.ndarray  # (n,)
    T_rel: np.ndarray  # (N, n+1, 4, 4): T_{j-1,j}, j = 1..n+1
    T_end: np.ndarray  # (N, 4, 4) nominal end frame
    slots: np.ndarray  # (n+1, 6): column of each (frame, component) in the error vector, -1 if not an error
    zero_cols: list  # columns of the zero offsets of the actuated joints (index of joint, column)
    virtual_after: int | None  # joint index after which a virtual x-rotation is inserted (PRU)


def _chains(model: ErrorModel, pose: np.ndarray) -> tuple[list[_Chain], _Chain, np.ndarray]:
    m = model.machine
    ik = inverse_kinematics(m, pose, check=False)
    n_limbs = len(m.limbs)
    col = {e.name: k for k, e in enumerate(model.errors)}
    raw_chains = limb_joint_axes(m, ik.state) + [serial_joint_axes(m, ik.d[..., n_limbs:])]
    names = list(m.chain_names)
    built = []
    for k, (chain, limb) in enumerate(zip(raw_chains, names)):
        R, O = chain_frames(chain)
        F = transform(R, O)  # (N, n+2, 4, 4)
        T_rel = np.einsum("...ij,...jk->...ik", transform_inverse(F[..., :-1, :, :]), F[..., 1:, :, :])
        n = len(chain.kinds)
        slots = -np.ones((n + 1, 6), dtype=int)
        for j in range(1, n + 2):
            for c_idx, c in enumerate(COMPONENTS):
                slots[j - 1, c_idx] = col.get(f"d{c}_{limb}_{j}", -1)
        if k < n_limbs:
            zero = [(0, col[f"dw_{limb}_1"])]
            virtual = 2 if m.limbs[k].joints == "PRU" else None  # after the first U axis (joint index 2)
        else:
            zero = [(j, col[f"dw_{limb}_{j + 1}"]) for j in range(n)]
            virtual = None
        built.append(_Chain(kinds=chain.kinds, sign=chain.sign, T_rel=T_rel, T_end=F[..., -1, :, :], slots=slots,
                            zero_cols=zero, virtual_after=virtual))
    return built[:n_limbs], built[n_limbs], model.tool_point(ik.state.R, ik.state.p)


def _perturbed(chain: _Chain, delta: np.ndarray) -> np.ndarray:
    """Relative transforms with the finite errors applied, (N, n+1, 4, 4)."""
    d = np.where(chain.slots >= 0, np.take(delta, np.maximum(chain.slots, 0), axis=-1), 0.0)  # (N, n+1, 6)
    T = chain.T_rel.copy()
    T[..., :3, :3] = np.einsum("...ij,...jk->...ik", so3_exp(d[..., 3:]), chain.T_rel[..., :3, :3])
    T[..., :3, 3] = chain.T_rel[..., :3, 3] + d[..., :3]
    return T


def _joint_transform(kind: str, sign: float, q):
    return _rot_z(q) if kind == "R" else _trans_z(sign * q)


def _forward(chain: _Chain, T_rel: np.ndarray, q: np.ndarray, qv=None, extra=None, ve=None):
    """End pose and joint twists (fixed frame, about the origin) of a chain at joint values q (N, n).

    ``qv``: the paper closure's virtual rotation after the first U axis; ``extra`` (N, m, 6)
    with values ``ve`` (N, m): the lstsq closure's virtual screw joints after the last joint,
    twists in the last joint frame.
    """
    N = T_rel.shape[0]
    F = np.broadcast_to(np.eye(4), (N, 4, 4))
    twists = []
    for j, kind in enumerate(chain.kinds):
        F = F @ T_rel[:, j]
        z, o = F[:, :3, 2], F[:, :3, 3]
        twists.append(np.concatenate([z, np.cross(o, z)], -1) if kind == "R"
                      else np.concatenate([np.zeros_like(z), chain.sign[j] * z], -1))
        F = F @ _joint_transform(kind, chain.sign[j], q[:, j])
        if chain.virtual_after == j and qv is not None:
            x, o = F[:, :3, 0], F[:, :3, 3]
            twists.append(np.concatenate([x, np.cross(o, x)], -1))
            F = F @ _rot_x(qv)
    if extra is not None:
        for k in range(extra.shape[1]):
            twists.append(np.einsum("nij,nj->ni", adjoint(F), extra[:, k]))
            F = F @ se3_exp(extra[:, k] * ve[:, k, None])
    F = F @ T_rel[:, -1]
    return F, np.stack(twists, axis=-2)


def _pose_error(F, X):
    """Twist-like residual of F relative to X: (log(R_F R_X^T), p_F - R_F R_X^T p_X), (N, 6)."""
    Re = np.einsum("...ij,...kj->...ik", F[:, :3, :3], X[:, :3, :3])
    pe = F[:, :3, 3] - np.einsum("...ij,...j->...i", Re, X[:, :3, 3])
    return np.concatenate([so3_log(Re), pe], axis=-1)


def _moved(X: np.ndarray, twist: np.ndarray) -> np.ndarray:
    """Poses X (N, 4, 4) moved by small fixed-frame twists (N, 6): rotation Exp(omega), then translation v."""
    Rw = so3_exp(twist[:, :3])
    out = X.copy()
    out[:, :3, :3] = Rw @ X[:, :3, :3]
    out[:, :3, 3] = np.einsum("...ij,...j->...i", Rw, X[:, :3, 3]) + twist[:, 3:6]
    return out


def close_parallel(limbs: list[_Chain], delta: np.ndarray, *, tol: float = 1e-15, max_iter: int = 30):
    """Platform pose of the displaced machine (paper closure), by Newton's method.

    Returns
    -------
    X : (N, 4, 4)  platform pose, fixed frame.
    residual : (N,)  largest loop residual (rad or m).
    """
    N = delta.shape[0]
    T_rel = [_perturbed(c, delta) for c in limbs]
    q = [np.zeros((N, len(c.kinds))) for c in limbs]
    for c, qq in zip(limbs, q):
        for j, col in c.zero_cols:
            qq[:, j] = delta[:, col]
    qv = [np.zeros(N) if c.virtual_after is not None else None for c in limbs]
    X = limbs[0].T_end.copy()
    n_free = [len(c.kinds) - 1 + (1 if c.virtual_after is not None else 0) for c in limbs]
    size = 6 + sum(n_free)
    for _ in range(max_iter):
        Jac = np.zeros((N, 6 * len(limbs), size))
        res = np.zeros((N, 6 * len(limbs)))
        off = 6
        for i, c in enumerate(limbs):
            F, tw = _forward(c, T_rel[i], q[i], qv[i])
            res[:, 6 * i:6 * i + 6] = _pose_error(F, X)
            free = tw[:, 1:, :]  # the actuated first joint is locked
            Jac[:, 6 * i:6 * i + 6, off:off + n_free[i]] = np.swapaxes(free, -1, -2)
            Jac[:, 6 * i:6 * i + 6, :6] = -np.eye(6)
            off += n_free[i]
        worst = np.abs(res).max(axis=-1)
        if worst.max() < tol:
            break
        step = np.linalg.solve(Jac, -res[..., None])[..., 0]
        X = _moved(X, step[:, :6])
        off = 6
        for i, c in enumerate(limbs):
            dq = step[:, off:off + n_free[i]]
            if c.virtual_after is not None:
                split = c.virtual_after  # free joints are 1..n-1 with the virtual one after joint index 2
                before = dq[:, :split]
                vq = dq[:, split]
                after = dq[:, split + 1:]
                q[i][:, 1:] += np.concatenate([before, after], axis=-1)
                qv[i] = qv[i] + vq
            else:
                q[i][:, 1:] += dq
            off += n_free[i]
    return X, worst


def _lstsq_virtual_joints(model: ErrorModel, pose: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per limb: twists (N, m, 6) of the virtual joints in the last joint frame and the row weights (m + 1,).

    The virtual twists are dual to the limb's constraint wrenches and reciprocal to its
    actuation wrench (normalised as in Eq 18); the weights are 1 for the slider's slack and the
    force joints, ``L`` for the couple joints (the lstsq closure's rows).
    """
    m = model.machine
    ik = inverse_kinematics(m, pose, check=False)
    chains = limb_joint_axes(m, ik.state)
    out = []
    for chain, W in zip(chains, limb_wrenches(m, ik.state, chains)):
        xi0 = joint_twists(chain)[..., 0, :]
        wa = W["actuation"] / np.einsum("...i,...i->...", W["actuation"], xi0)[..., None]
        rows = np.concatenate([wa[..., None, :], W["constraint_forces"], W["constraint_couples"]], axis=-2)
        dual = np.swapaxes(rows, -1, -2) @ np.linalg.inv(rows @ np.swapaxes(rows, -1, -2))  # (N, 6, r): W T = I
        R, O = chain_frames(chain)
        n = len(chain.kinds)
        F_last = transform(R[..., n, :, :], O[..., n, :])
        local = np.einsum("nij,njk->nki", adjoint(transform_inverse(F_last)), dual[..., 1:])  # (N, r-1, 6)
        weights = np.array([1.0] * (1 + W["constraint_forces"].shape[-2])
                           + [model.couple_length] * W["constraint_couples"].shape[-2])
        out.append((local, weights))
    return out


def close_parallel_lstsq(limbs: list[_Chain], virtual, delta: np.ndarray, *, tol: float = 1e-15,
                         max_iter: int = 40):
    """Platform pose of the displaced machine under the lstsq closure (see the module docstring).

    Gauss-Newton on the KKT system of ``min |r|^2`` subject to the loop equations, where
    ``r`` stacks, per limb, ``w (q_slider - dw)`` and ``w q_virtual``.

    Returns
    -------
    X : (N, 4, 4)  platform pose.
    residual : (N,)  largest loop residual.
    """
    N = delta.shape[0]
    T_rel = [_perturbed(c, delta) for c in limbs]
    q = [np.zeros((N, len(c.kinds))) for c in limbs]
    target = [delta[:, c.zero_cols[0][1]] for c in limbs]
    for qq, t in zip(q, target):
        qq[:, 0] = t
    v = [np.zeros((N, loc.shape[1])) for loc, _ in virtual]
    X = limbs[0].T_end.copy()
    sizes = [len(c.kinds) + loc.shape[1] for c, (loc, _) in zip(limbs, virtual)]
    nz = 6 + sum(sizes)
    n_eq = 6 * len(limbs)
    # the cost rows select the slider and the virtual joints of each limb, with their weights
    Jr_rows = []
    off = 6
    for c, (loc, wts), size in zip(limbs, virtual, sizes):
        cols = [off] + list(range(off + len(c.kinds), off + size))
        for col, wt in zip(cols, wts):
            row = np.zeros(nz)
            row[col] = wt
            Jr_rows.append(row)
        off += size
    Jr = np.array(Jr_rows)  # (n_r, nz)
    H = Jr.T @ Jr
    for _ in range(max_iter):
        A = np.zeros((N, n_eq, nz))
        res = np.zeros((N, n_eq))
        off = 6
        r_parts = []
        for i, (c, (loc, wts), size) in enumerate(zip(limbs, virtual, sizes)):
            F, tw = _forward(c, T_rel[i], q[i], extra=loc, ve=v[i])
            res[:, 6 * i:6 * i + 6] = _pose_error(F, X)
            A[:, 6 * i:6 * i + 6, :6] = -np.eye(6)
            A[:, 6 * i:6 * i + 6, off:off + size] = np.swapaxes(tw, -1, -2)
            r_parts.append(np.concatenate([(q[i][:, :1] - target[i][:, None]), v[i]], axis=-1) * wts)
            off += size
        r = np.concatenate(r_parts, axis=-1)
        K = np.zeros((N, nz + n_eq, nz + n_eq))
        K[:, :nz, :nz] = H
        K[:, :nz, nz:] = np.swapaxes(A, -1, -2)
        K[:, nz:, :nz] = A
        rhs = np.concatenate([-(r @ Jr), -res], axis=-1)
        step = np.linalg.solve(K, rhs[..., None])[..., 0][:, :nz]
        X = _moved(X, step[:, :6])
        off = 6
        for i, (c, size) in enumerate(zip(limbs, sizes)):
            q[i] = q[i] + step[:, off:off + len(c.kinds)]
            v[i] = v[i] + step[:, off + len(c.kinds):off + size]
            off += size
        if np.abs(res).max() < tol and np.abs(step).max() < 1e-15:
            break
    worst = np.zeros(N)
    for i, (c, (loc, _)) in enumerate(zip(limbs, virtual)):
        F, _ = _forward(c, T_rel[i], q[i], extra=loc, ve=v[i])
        worst = np.maximum(worst, np.abs(_pose_error(F, X)).max(axis=-1))
    return X, worst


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
    delta = np.atleast_2d(np.asarray(delta, float))
    pose = np.array(np.broadcast_to(check_poses(pose), (delta.shape[0], 5)))
    limbs, serial, tool = _chains(model, pose)
    if model.closure == "lstsq":
        X, residual = close_parallel_lstsq(limbs, _lstsq_virtual_joints(model, pose), delta)
    else:
        X, residual = close_parallel(limbs, delta)
    # worktable: the serial chain with errors and zero offsets (open chain)
    q = np.zeros((delta.shape[0], len(serial.kinds)))
    for j, col in serial.zero_cols:
        q[:, j] = delta[:, col]
    table, _ = _forward(serial, _perturbed(serial, delta), q)
    X0, table0 = limbs[0].T_end, serial.T_end
    rel = transform_inverse(table) @ X
    rel0 = transform_inverse(table0) @ X0
    c = np.linalg.solve(X0, np.concatenate([tool, np.ones((len(tool), 1))], axis=-1)[..., None])[..., 0]
    p = np.einsum("...ij,...j->...i", rel, c)[:, :3]
    p0 = np.einsum("...ij,...j->...i", rel0, c)[:, :3]
    dR = np.einsum("...ij,...kj->...ik", rel[:, :3, :3], rel0[:, :3, :3])
    return np.concatenate([so3_log(dR), p - p0], axis=-1), residual


def random_reachable_poses(machine: Machine, n: int, seed: int = 0, max_tilt_deg: float = 35.0,
                           z0=(0.15, 0.40)) -> np.ndarray:
    """``n`` reachable poses drawn uniformly from a box of the workspace (fixed seed), (n, 5).

    Raises
    ------
    HkmuError
        ``<machine file>: workspace: fewer than n reachable poses ...`` when the box holds too few.
    """
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(50):
        cand = np.column_stack([np.radians(rng.uniform(-max_tilt_deg, max_tilt_deg, (4 * n, 2))),
                                rng.uniform(-0.08, 0.08, (4 * n, 2)), rng.uniform(*z0, 4 * n)])
        out.append(cand[inverse_kinematics(machine, cand).reachable])
        if sum(len(o) for o in out) >= n:
            return np.concatenate(out)[:n]
    raise HkmuError(machine.source, "workspace", f"fewer than {n} reachable poses found in |psi|, |theta| <= "
                    f"{max_tilt_deg:g} deg, z0 in [{z0[0]:g}, {z0[1]:g}] m (check the strokes and joint limits)")


def validate(model: ErrorModel, poses: np.ndarray, sizes=VALIDATION_SIZES, scale_length: float | None = None):
    """Linear prediction against the exact model for every error, pose and size.

    The disagreement of one case is ``|t_exact - J delta|_L / |J delta|_L`` with
    ``|(omega, v)|_L = sqrt(|L omega|^2 + |v|^2)`` and ``L`` the couple length (r_b).  Errors
    whose column of ``J`` vanishes (no first-order effect) are reported separately with the
    size of their exact (second-order) effect.

    Returns
    -------
    dict
        ``sizes``, ``max_rel_disagreement`` (per size, over errors with an effect),
        ``per_error`` (name -> per-size worst relative disagreement, or ``None``),
        ``no_first_order_effect`` (name -> per-size worst exact effect / size),
        ``max_closure_residual``.
    """
    L = model.couple_length if scale_length is None else scale_length
    w = np.array([L, L, L, 1.0, 1.0, 1.0])
    names = model.names
    n_err = len(names)
    P = len(poses)
    J = model(poses).J  # (P, 6, n)
    col_norm = np.linalg.norm(J * w[:, None], axis=-2).max(axis=0)  # (n,)
    has_effect = col_norm > 1e-9 * max(col_norm.max(), 1e-300)
    # one case per (size, error, pose)
    S = len(sizes)
    size_arr = np.repeat(np.asarray(sizes, float), n_err * P)
    err_idx = np.tile(np.repeat(np.arange(n_err), P), S)
    pose_idx = np.tile(np.arange(P), S * n_err)
    delta = np.zeros((len(size_arr), n_err))
    delta[np.arange(len(size_arr)), err_idx] = size_arr
    exact, residual = terminal_error(model, poses[pose_idx], delta)
    linear = J[pose_idx, :, err_idx] * size_arr[:, None]
    diff = np.linalg.norm((exact - linear) * w, axis=-1)
    lin_norm = np.linalg.norm(linear * w, axis=-1)
    rel = np.where(has_effect[err_idx], diff / np.where(lin_norm > 0, lin_norm, 1.0), np.nan)
    rel = rel.reshape(S, n_err, P)
    second = (np.linalg.norm(exact * w, axis=-1) / size_arr).reshape(S, n_err, P)
    worst = np.full((S, n_err), np.nan)
    worst[:, has_effect] = rel[:, has_effect, :].max(axis=-1)
    per_error = {name: ([float(worst[s, k]) for s in range(S)] if has_effect[k] else None)
                 for k, name in enumerate(names)}
    none = {name: [float(second[s, k].max()) for s in range(S)] for k, name in enumerate(names) if not has_effect[k]}
    return {
        "sizes": [float(s) for s in sizes],
        "max_rel_disagreement": [float(np.nanmax(worst[s])) for s in range(S)],
        "per_error": per_error,
        "no_first_order_effect": none,
        "n_poses": P,
        "scale_length_m": L,
        "max_closure_residual": float(residual.max()),
    }


def tolerance_check(model: ErrorModel, poses: np.ndarray, seed: int = 0, samples_per_pose: int = 16) -> dict:
    """Linear vs exact model at tolerance-sized errors.

    * single: every error alone at its full tolerance (m or rad);
    * combined: all errors at once, drawn from ``N(0, sigma^2)`` with ``sigma = tol/6``.

    Returns ``max_rel_single``, ``max_rel_combined`` and the worst single error's name.
    """
    w = model.twist_weights
    n_err, P = len(model.errors), len(poses)
    J = model(poses).J
    tol = model.tolerances
    col_norm = np.linalg.norm(J * w[:, None], axis=-2).max(axis=0)
    effect = col_norm > 1e-9 * col_norm.max()
    idx = np.flatnonzero(effect)
    err_idx = np.repeat(idx, P)
    pose_idx = np.tile(np.arange(P), len(idx))
    delta = np.zeros((len(err_idx), n_err))
    delta[np.arange(len(err_idx)), err_idx] = tol[err_idx]
    exact, _ = terminal_error(model, poses[pose_idx], delta)
    lin = np.einsum("nij,nj->ni", J[pose_idx], delta)
    rel = np.linalg.norm((exact - lin) * w, axis=-1) / np.linalg.norm(lin * w, axis=-1)
    worst = int(np.argmax(rel))
    rng = np.random.default_rng(seed)
    pose_c = np.repeat(np.arange(P), samples_per_pose)
    delta_c = rng.normal(size=(len(pose_c), n_err)) * model.sigmas
    exact_c, _ = terminal_error(model, poses[pose_c], delta_c)
    lin_c = np.einsum("nij,nj->ni", J[pose_c], delta_c)
    rel_c = np.linalg.norm((exact_c - lin_c) * w, axis=-1) / np.linalg.norm(lin_c * w, axis=-1)
    return {"max_rel_single": float(rel.max()), "worst_single": model.names[err_idx[worst]],
            "max_rel_combined": float(rel_c.max()), "n_combined": int(len(pose_c))}
