# ruff: noqa
# Frozen copy of src/hkmu/screws.py at commit 55d592e (before issue 14): the baseline of the
# benchmarks and of the tests that check the fast paths give the same results. Do not edit.
"""Screw algebra on batched numpy arrays: the one place that fixes the conventions.

Conventions (Modern Robotics, Lynch & Park 2017):

* A **twist** is ``V = (omega, v)``: angular velocity first, then the velocity of the
  point that sits at the origin of the frame the twist is written in.  Units rad and m
  (for a small displacement: rad and m; for a rate: rad/s and m/s).
* A **wrench** is ``F = (m, f)``: moment about the same origin first, then force.
  Units N m and N (or unit-free for a unit screw).
* With both written in the same frame and about the same point, the reciprocal
  (power) product is the plain dot product ``F @ V``.
* ``Ad(T)`` maps twists from frame b to frame a when ``T = T_a_b``;
  ``Ad(T)^-T`` maps wrenches from b to a.

The paper writes joint screws as ``[s; r x s]`` (axis first, which agrees with the order
above) but its error vectors ``[dx dy dz dpsi dtheta dphi]`` put the linear part first.
That order is used only at the user boundary (see :func:`to_paper_order`).

Every function takes leading batch axes (``...``) and never loops over them in Python.
"""

from __future__ import annotations

import numpy as np

ANGULAR = slice(0, 3)
"""Index of the angular part of a twist (omega) or the moment part of a wrench."""
LINEAR = slice(3, 6)
"""Index of the linear part of a twist (v) or the force part of a wrench."""


def check_vectors(a, size: int, name: str = "array") -> np.ndarray:
    """Return ``a`` as a float array of shape ``(..., size)``.

    Raises
    ------
    ValueError
        ``"<name>: expected shape (..., 6), got (5,)"`` when the last axis is wrong.
    """
    arr = np.asarray(a, dtype=float)
    if arr.ndim == 0 or arr.shape[-1] != size:
        raise ValueError(f"{name}: expected shape (..., {size}), got {arr.shape}")
    return arr


def check_twist(V, name: str = "twist") -> np.ndarray:
    """Validate a twist (or a stack of twists), shape ``(..., 6)``."""
    return check_vectors(V, 6, name)


def check_wrench(F, name: str = "wrench") -> np.ndarray:
    """Validate a wrench (or a stack of wrenches), shape ``(..., 6)``."""
    return check_vectors(F, 6, name)


def check_rotation(R, name: str = "rotation", atol: float = 1e-6) -> np.ndarray:
    """Validate rotation matrices, shape ``(..., 3, 3)``, orthonormal with det +1."""
    arr = np.asarray(R, dtype=float)
    if arr.ndim < 2 or arr.shape[-2:] != (3, 3):
        raise ValueError(f"{name}: expected shape (..., 3, 3), got {arr.shape}")
    err = np.abs(arr @ np.swapaxes(arr, -1, -2) - np.eye(3)).max(initial=0.0)
    if err > atol or np.any(np.linalg.det(arr) < 0):
        raise ValueError(f"{name}: not a rotation matrix (orthonormality error {err:.2e})")
    return arr


def check_transform(T, name: str = "transform") -> np.ndarray:
    """Validate homogeneous transforms, shape ``(..., 4, 4)``."""
    arr = np.asarray(T, dtype=float)
    if arr.ndim < 2 or arr.shape[-2:] != (4, 4):
        raise ValueError(f"{name}: expected shape (..., 4, 4), got {arr.shape}")
    check_rotation(arr[..., :3, :3], name=f"{name} rotation block")
    return arr


def normalize(a, axis: int = -1) -> np.ndarray:
    """Unit vectors along ``axis``; raises on zero-length input."""
    a = np.asarray(a, dtype=float)
    n = np.linalg.norm(a, axis=axis, keepdims=True)
    if np.any(n == 0):
        raise ValueError("normalize: zero-length vector")
    return a / n


def cross(a, b, axis: int = -1) -> np.ndarray:
    """Cross product along ``axis`` (default last) of broadcast arrays of 3-vectors.

    Same result as ``numpy.cross``, written with slices so that large batches of small
    vectors stay fast (no temporary copies or dtype casts).
    """
    a = np.moveaxis(np.asarray(a, dtype=float), axis, 0)
    b = np.moveaxis(np.asarray(b, dtype=float), axis, 0)
    out = np.stack([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])
    return np.moveaxis(out, 0, axis)


def skew(w) -> np.ndarray:
    r"""Skew-symmetric matrix of a 3-vector, :math:`[w]` with :math:`[w] x = w \times x`.

    Parameters
    ----------
    w : array_like, shape (..., 3)

    Returns
    -------
    ndarray, shape (..., 3, 3)
    """
    w = check_vectors(w, 3, "skew")
    S = np.zeros(w.shape[:-1] + (3, 3))
    S[..., 0, 1] = -w[..., 2]
    S[..., 0, 2] = w[..., 1]
    S[..., 1, 0] = w[..., 2]
    S[..., 1, 2] = -w[..., 0]
    S[..., 2, 0] = -w[..., 1]
    S[..., 2, 1] = w[..., 0]
    return S


def unskew(S) -> np.ndarray:
    """The 3-vector of a skew-symmetric matrix (its antisymmetric part), shape (..., 3)."""
    S = np.asarray(S, dtype=float)
    return 0.5 * np.stack(
        [S[..., 2, 1] - S[..., 1, 2], S[..., 0, 2] - S[..., 2, 0], S[..., 1, 0] - S[..., 0, 1]],
        axis=-1,
    )


def rot_x(angle) -> np.ndarray:
    """Rotation about x by ``angle`` (rad), shape (..., 3, 3)."""
    a = np.asarray(angle, dtype=float)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2)


def rot_y(angle) -> np.ndarray:
    """Rotation about y by ``angle`` (rad), shape (..., 3, 3)."""
    a = np.asarray(angle, dtype=float)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)


def rot_z(angle) -> np.ndarray:
    """Rotation about z by ``angle`` (rad), shape (..., 3, 3)."""
    a = np.asarray(angle, dtype=float)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def rotation_xyz(psi, theta, phi) -> np.ndarray:
    r"""Platform orientation of paper Eq (A3), :math:`R = R_x(\psi) R_y(\theta) R_z(\varphi)`.

    Angles in rad, broadcast against each other; returns shape (..., 3, 3).
    """
    psi, theta, phi = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (psi, theta, phi)))
    return rot_x(psi) @ rot_y(theta) @ rot_z(phi)


def angles_xyz(R) -> np.ndarray:
    r"""Inverse of :func:`rotation_xyz`: ``(psi, theta, phi)`` in rad, shape (..., 3).

    Uses :math:`R_{13} = \sin\theta`, :math:`R_{23} = -\sin\psi\cos\theta`,
    :math:`R_{12} = -\sin\varphi\cos\theta` (Eq A3); valid for :math:`|\theta| < 90^\circ`.
    """
    R = np.asarray(R, dtype=float)
    theta = np.arcsin(np.clip(R[..., 0, 2], -1.0, 1.0))
    psi = np.arctan2(-R[..., 1, 2], R[..., 2, 2])
    phi = np.arctan2(-R[..., 0, 1], R[..., 0, 0])
    return np.stack([psi, theta, phi], axis=-1)


def so3_exp(w) -> np.ndarray:
    r"""Rotation matrix of a rotation vector (Rodrigues), :math:`\exp([w])`.

    Parameters
    ----------
    w : array_like, shape (..., 3)
        Rotation vector, rad.

    Returns
    -------
    ndarray, shape (..., 3, 3)
    """
    w = check_vectors(w, 3, "so3_exp")
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    K = skew(w)
    small = th < 1e-8
    # sin(t)/t and (1-cos t)/t^2 with series near zero
    th_safe = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th**2 / 6.0, np.sin(th_safe) / th_safe)
    b = np.where(small, 0.5 - th**2 / 24.0, (1.0 - np.cos(th_safe)) / th_safe**2)
    return np.eye(3) + a * K + b * (K @ K)


def so3_log(R) -> np.ndarray:
    r"""Rotation vector of a rotation matrix, inverse of :func:`so3_exp`, shape (..., 3).

    Accurate to machine precision for small angles (the case of error twists); valid
    for angles below :math:`\pi - 10^{-6}`.
    """
    R = np.asarray(R, dtype=float)
    cos_t = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    w_half = unskew(R)  # = sin(t) * axis
    sin_t = np.linalg.norm(w_half, axis=-1)
    t = np.arctan2(sin_t, cos_t)
    small = sin_t < 1e-8
    scale = np.where(small, 1.0 + t**2 / 6.0, t / np.where(small, 1.0, sin_t))
    return w_half * scale[..., None]


def se3_exp(V) -> np.ndarray:
    r"""Homogeneous transform of a twist (screw motion) ``V = (omega, v)``, :math:`\exp([V])`.

    .. math:: R = \exp([\omega]),\quad p = \Big(I + \frac{1-\cos\theta}{\theta^2}[\omega]
              + \frac{\theta-\sin\theta}{\theta^3}[\omega]^2\Big) v,\qquad \theta = |\omega|

    Parameters
    ----------
    V : array_like, shape (..., 6)
        rad and m.

    Returns
    -------
    ndarray, shape (..., 4, 4)
    """
    V = check_twist(V)
    w, v = V[..., :3], V[..., 3:]
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    K = skew(w)
    small = th < 1e-6
    ts = np.where(small, 1.0, th)
    b = np.where(small, 0.5 - th**2 / 24.0, (1.0 - np.cos(ts)) / ts**2)
    c = np.where(small, 1.0 / 6.0 - th**2 / 120.0, (ts - np.sin(ts)) / ts**3)
    G = np.eye(3) + b * K + c * (K @ K)
    return transform(so3_exp(w), np.einsum("...ij,...j->...i", G, v))


def transform(R, p) -> np.ndarray:
    """Homogeneous transform from rotation (..., 3, 3) and translation (..., 3): (..., 4, 4)."""
    R = np.asarray(R, dtype=float)
    p = np.asarray(p, dtype=float)
    shape = np.broadcast_shapes(R.shape[:-2], p.shape[:-1])
    T = np.zeros(shape + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = p
    T[..., 3, 3] = 1.0
    return T


def transform_inverse(T) -> np.ndarray:
    """Inverse of homogeneous transforms, shape (..., 4, 4)."""
    T = np.asarray(T, dtype=float)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    return transform(Rt, -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3]))


def adjoint(T) -> np.ndarray:
    r"""Adjoint of ``T = T_a_b`` acting on twists (omega, v), shape (..., 6, 6).

    .. math:: \mathrm{Ad}_T = \begin{bmatrix} R & 0 \\ [p] R & R \end{bmatrix},
              \qquad V_a = \mathrm{Ad}_{T_{ab}} V_b

    This is the matrix written ``Ad`` in paper Eq (17), there with the blocks in the
    (linear, angular) order.
    """
    T = np.asarray(T, dtype=float)
    R, p = T[..., :3, :3], T[..., :3, 3]
    A = np.zeros(T.shape[:-2] + (6, 6))
    A[..., :3, :3] = R
    A[..., 3:, 3:] = R
    A[..., 3:, :3] = skew(p) @ R
    return A


def adjoint_wrench(T) -> np.ndarray:
    r"""Map of wrenches (m, f) from frame b to frame a for ``T = T_a_b``: :math:`\mathrm{Ad}_{T_{ba}}^{T}`.

    .. math:: F_a = \begin{bmatrix} R & [p] R \\ 0 & R \end{bmatrix} F_b

    Shape (..., 6, 6).  It preserves the reciprocal product:
    ``F_a @ V_a == F_b @ V_b``.
    """
    T = np.asarray(T, dtype=float)
    R, p = T[..., :3, :3], T[..., :3, 3]
    A = np.zeros(T.shape[:-2] + (6, 6))
    A[..., :3, :3] = R
    A[..., 3:, 3:] = R
    A[..., :3, 3:] = skew(p) @ R
    return A


def reciprocal_product(F, V) -> np.ndarray:
    """Reciprocal (power) product of wrenches and twists in the same frame, shape (...)."""
    F = check_wrench(F)
    V = check_twist(V)
    return np.einsum("...i,...i->...", F, V)


def revolute_twist(axis, point) -> np.ndarray:
    r"""Unit twist of a revolute joint, :math:`(s, r \times s)` (paper Eq 4), shape (..., 6).

    Parameters
    ----------
    axis : array_like, shape (..., 3)
        Unit axis direction.
    point : array_like, shape (..., 3)
        Any point of the axis, m, in the frame the twist is written in.
    """
    s = check_vectors(axis, 3, "axis")
    r = check_vectors(point, 3, "point")
    s, r = np.broadcast_arrays(s, r)
    return np.concatenate([s, np.cross(r, s)], axis=-1)


def prismatic_twist(axis) -> np.ndarray:
    """Unit twist of a prismatic joint, :math:`(0, s)` (paper Eq 4), shape (..., 6)."""
    s = check_vectors(axis, 3, "axis")
    return np.concatenate([np.zeros_like(s), s], axis=-1)


def force_wrench(direction, point) -> np.ndarray:
    r"""Unit force along a line, :math:`(r \times f, f)` (paper Eqs 5-9), shape (..., 6)."""
    f = check_vectors(direction, 3, "direction")
    r = check_vectors(point, 3, "point")
    f, r = np.broadcast_arrays(f, r)
    return np.concatenate([np.cross(r, f), f], axis=-1)


def couple_wrench(direction) -> np.ndarray:
    """Unit couple (pure moment), :math:`(c, 0)` (paper Eq 5), shape (..., 6)."""
    c = check_vectors(direction, 3, "direction")
    return np.concatenate([c, np.zeros_like(c)], axis=-1)


def shift_twist(V, point) -> np.ndarray:
    r"""Twist about the origin re-expressed as the motion of ``point`` (same axes).

    Returns :math:`(\omega, v + \omega \times r)`: the angular part and the velocity
    (small displacement) of the point ``r``; shape (..., 6).
    """
    V = check_twist(V)
    r = check_vectors(point, 3, "point")
    w = V[..., ANGULAR]
    return np.concatenate([w, V[..., LINEAR] + np.cross(w, r)], axis=-1)


def to_paper_order(V) -> np.ndarray:
    """Reorder twists (omega, v) into the paper's (dx, dy, dz, dpsi, dtheta, dphi)."""
    V = check_twist(V)
    return np.concatenate([V[..., LINEAR], V[..., ANGULAR]], axis=-1)


def from_paper_order(delta) -> np.ndarray:
    """Reorder the paper's (dx, dy, dz, dpsi, dtheta, dphi) into a twist (omega, v)."""
    delta = check_twist(delta, "delta")
    return np.concatenate([delta[..., 3:], delta[..., :3]], axis=-1)
