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

    Same result as ``numpy.cross``, written into one preallocated output so that large
    batches of small vectors stay fast (no stacking, no dtype casts); along an axis other
    than the last, the components are contiguous rows.
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    if axis == -1:
        a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
        b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
        o0, o1, o2 = out[..., 0], out[..., 1], out[..., 2]
    elif axis == 0 and a.ndim == b.ndim > 1:  # components first: rows (no axis moved)
        a0, a1, a2 = a
        b0, b1, b2 = b
        o0, o1, o2 = out
    else:
        a0, a1, a2 = np.moveaxis(a, axis, 0)
        b0, b1, b2 = np.moveaxis(b, axis, 0)
        o = np.moveaxis(out, axis, 0)
        o0, o1, o2 = o[0, ...], o[1, ...], o[2, ...]  # views, also of a single vector
    np.multiply(a1, b2, out=o0)
    o0 -= a2 * b1
    np.multiply(a2, b0, out=o1)
    o1 -= a0 * b2
    np.multiply(a0, b1, out=o2)
    o2 -= a1 * b0
    return out


def slerp(a, b, u) -> tuple[np.ndarray, np.ndarray]:
    """Spherical linear interpolation of unit vectors and its rate: ``a(u)`` and ``da/du``.

    ``a(u) = (sin((1 - u) W) a + sin(u W) b) / sin W`` with ``W`` the angle between ``a`` and
    ``b``: the great-circle arc from ``a`` (``u = 0``) to ``b`` (``u = 1``) at a constant angular
    rate ``W`` per unit ``u``.  Below ``W = 1e-6`` rad the chord, normalised, is used.

    Parameters
    ----------
    a, b : array_like (..., 3)
        Unit vectors (not opposite: the arc between opposite vectors is not unique).
    u : array_like (...)
        Parameters, broadcast against ``a[..., 0]``.

    Returns
    -------
    axis, rate : ndarray (..., 3)
        The unit vectors and their derivatives with respect to ``u``.
    """
    a, b, u = np.asarray(a, float), np.asarray(b, float), np.asarray(u, float)[..., None]
    cos_w = np.clip(np.einsum("...i,...i->...", a, b), -1.0, 1.0)[..., None]
    w = np.arccos(cos_w)
    small = w < 1e-6
    sin_w = np.where(small, 1.0, np.sin(w))
    wa, wb = np.where(small, 1.0 - u, np.sin((1.0 - u) * w) / sin_w), np.where(small, u, np.sin(u * w) / sin_w)
    da = np.where(small, -1.0, -w * np.cos((1.0 - u) * w) / sin_w)
    db = np.where(small, 1.0, w * np.cos(u * w) / sin_w)
    axis, rate = wa * a + wb * b, da * a + db * b
    n = np.linalg.norm(axis, axis=-1, keepdims=True)  # 1 on the arc; normalises the chord
    return axis / n, np.where(small, (rate - np.einsum("...i,...i->...", rate, axis / n)[..., None] * axis / n) / n,
                              rate)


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


def _elementary_rotation(angle, axis: int) -> np.ndarray:
    """Rotation by ``angle`` (rad) about coordinate axis ``axis`` (0 x, 1 y, 2 z), shape (..., 3, 3),
    written entry by entry (one array, no stacking)."""
    a = np.asarray(angle, dtype=float)
    c, s = np.cos(a), np.sin(a)
    i, j = (axis + 1) % 3, (axis + 2) % 3  # the plane it turns, in cyclic order: (y, z), (z, x), (x, y)
    R = np.zeros(a.shape + (3, 3))
    R[..., axis, axis] = 1.0
    R[..., i, i] = c
    R[..., j, j] = c
    R[..., i, j] = -s
    R[..., j, i] = s
    return R


def rot_x(angle) -> np.ndarray:
    """Rotation about x by ``angle`` (rad), shape (..., 3, 3)."""
    return _elementary_rotation(angle, 0)


def rot_y(angle) -> np.ndarray:
    """Rotation about y by ``angle`` (rad), shape (..., 3, 3)."""
    return _elementary_rotation(angle, 1)


def rot_z(angle) -> np.ndarray:
    """Rotation about z by ``angle`` (rad), shape (..., 3, 3)."""
    return _elementary_rotation(angle, 2)


def rotation_xyz(psi, theta, phi) -> np.ndarray:
    r"""Platform orientation of paper Eq (A3), :math:`R = R_x(\psi) R_y(\theta) R_z(\varphi)`.

    Angles in rad, broadcast against each other; returns shape (..., 3, 3).  :math:`R_x R_y` is
    written out (each entry is one product, so it is the matrix product exactly) and multiplied
    by :math:`R_z`: bit for bit ``rot_x(psi) @ rot_y(theta) @ rot_z(phi)``, in a fifth of the time
    for one pose.
    """
    psi, theta, phi = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (psi, theta, phi)))
    cp, sp, ct, st = np.cos(psi), np.sin(psi), np.cos(theta), np.sin(theta)
    A = np.zeros(psi.shape + (3, 3))
    A[..., 0, 0], A[..., 0, 2] = ct, st
    A[..., 1, 0], A[..., 1, 1], A[..., 1, 2] = sp * st, cp, -(sp * ct)
    A[..., 2, 0], A[..., 2, 1], A[..., 2, 2] = -(cp * st), sp, cp * ct
    return A @ rot_z(phi)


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


ROTATION_SERIES_BELOW = 1e-8
"""Rotation angle (rad) below which :func:`so3_exp` uses the series of its coefficients."""
SCREW_SERIES_BELOW = 1e-6
"""Rotation angle (rad) below which :func:`se3_exp` uses the series of its translation's coefficients."""


def _exp_coefficients(th, below: float):
    r""":math:`\sin\theta/\theta`, :math:`(1-\cos\theta)/\theta^2` and :math:`(\theta-\sin\theta)/\theta^3`
    of angles ``th`` (rad, any shape), by their series below ``below``."""
    small = th < below
    ts = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th**2 / 6.0, np.sin(ts) / ts)
    b = np.where(small, 0.5 - th**2 / 24.0, (1.0 - np.cos(ts)) / ts**2)
    c = np.where(small, 1.0 / 6.0 - th**2 / 120.0, (ts - np.sin(ts)) / ts**3)
    return a, b, c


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
    a, b, _ = _exp_coefficients(th, ROTATION_SERIES_BELOW)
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


def so3_exp_batch_last(w) -> np.ndarray:
    r""":func:`so3_exp` with the batch last: every component one contiguous row.

    :math:`\exp([w]) = I + a [w] + b [w]^2` with :math:`a = \sin\theta/\theta`,
    :math:`b = (1-\cos\theta)/\theta^2` and :math:`[w]^2 = w w^T - \theta^2 I`, written entry by
    entry (the same numbers as :func:`so3_exp` to round-off).

    Parameters
    ----------
    w : array_like, shape (..., 3, N)
        Rotation vectors, rad, component axis second to last.

    Returns
    -------
    ndarray, shape (..., 3, 3, N)
    """
    w = np.asarray(w, dtype=float)
    if w.ndim < 2 or w.shape[-2] != 3:
        raise ValueError(f"so3_exp_batch_last: expected shape (..., 3, N), got {w.shape}")
    x, y, z = w[..., 0, :], w[..., 1, :], w[..., 2, :]
    xx, yy, zz = x * x, y * y, z * z
    a, b, _ = _exp_coefficients(np.sqrt(xx + yy + zz), ROTATION_SERIES_BELOW)
    R = np.empty(w.shape[:-2] + (3, 3, w.shape[-1]))
    bxy, bxz, byz = b * x * y, b * x * z, b * y * z
    ax, ay, az = a * x, a * y, a * z
    R[..., 0, 0, :] = 1.0 - b * (yy + zz)
    R[..., 1, 1, :] = 1.0 - b * (xx + zz)
    R[..., 2, 2, :] = 1.0 - b * (xx + yy)
    R[..., 0, 1, :], R[..., 1, 0, :] = bxy - az, bxy + az
    R[..., 0, 2, :], R[..., 2, 0, :] = bxz + ay, bxz - ay
    R[..., 1, 2, :], R[..., 2, 1, :] = byz - ax, byz + ax
    return R


def so3_log_batch_last(R) -> np.ndarray:
    """:func:`so3_log` with the batch last: R (..., 3, 3, N) -> rotation vectors (..., 3, N), rad."""
    R = np.asarray(R, dtype=float)
    if R.ndim < 3 or R.shape[-3:-1] != (3, 3):
        raise ValueError(f"so3_log_batch_last: expected shape (..., 3, 3, N), got {R.shape}")
    cos_t = np.clip((R[..., 0, 0, :] + R[..., 1, 1, :] + R[..., 2, 2, :] - 1.0) / 2.0, -1.0, 1.0)
    w_half = 0.5 * np.stack([R[..., 2, 1, :] - R[..., 1, 2, :], R[..., 0, 2, :] - R[..., 2, 0, :],
                             R[..., 1, 0, :] - R[..., 0, 1, :]], axis=-2)  # = sin(t) * axis
    sin_t = np.sqrt((w_half * w_half).sum(axis=-2))
    t = np.arctan2(sin_t, cos_t)
    small = sin_t < 1e-8
    scale = np.where(small, 1.0 + t**2 / 6.0, t / np.where(small, 1.0, sin_t))
    return w_half * scale[..., None, :]


def angle_about(a, x, y) -> np.ndarray:
    r"""The rotation angle ``t`` about the unit axis ``a`` that carries ``x`` onto ``y`` as nearly as a
    rotation about ``a`` can: their parts normal to ``a`` (Paden-Kahan subproblem 1),

    .. math:: t = \operatorname{atan2}\big(a \cdot (X \times Y),\; X \cdot Y\big),\quad X = a \times x,\; Y = a \times y

    (the parts normal to ``a`` turned a quarter: no cancellation where ``x`` and ``y`` lie near ``a``), in
    ``[-pi, pi]``, rad.

    Parameters
    ----------
    a : array_like, shape (3,)
    x, y : array_like, shape (3, N) (or broadcasting against it), batch last.

    Returns
    -------
    ndarray, shape (N,)
    """
    a = np.asarray(a, dtype=float)
    x, y = np.broadcast_arrays(np.asarray(x, dtype=float), np.asarray(y, dtype=float))
    a_col = np.broadcast_to(a.reshape((3,) + (1,) * (x.ndim - 1)), x.shape)
    X, Y = cross(a_col, x, axis=0), cross(a_col, y, axis=0)
    return np.arctan2(np.einsum("i,i...->...", a, cross(X, Y, axis=0)), (X * Y).sum(axis=0))


def two_axis_angles(a1, a2, u0, u, branch: float) -> tuple[np.ndarray, np.ndarray]:
    r"""Angles ``(t1, t2)`` with :math:`e^{[a_1] t_1} e^{[a_2] t_2} u_0 = u` about two unit axes through
    one point (Paden-Kahan subproblem 2), batch last.

    The middle vector :math:`c = e^{[a_2] t_2} u_0 = e^{-[a_1] t_1} u` keeps ``a2 . u0`` and ``a1 . u``:
    :math:`c = \alpha a_1 + \beta a_2 + \gamma\, a_1 \times a_2` with

    .. math:: \alpha = \frac{a_1 \cdot u - \kappa\, a_2 \cdot u_0}{1 - \kappa^2},\quad
              \beta = \frac{a_2 \cdot u_0 - \kappa\, a_1 \cdot u}{1 - \kappa^2},\quad
              \gamma^2 = \frac{|a_1 \times u|^2}{|a_1 \times a_2|^2} - \beta^2,

    ``kappa = a1 . a2`` (``|a1 x c| = |a1 x u|``: the rotation about ``a1`` keeps it; written so, ``gamma^2``
    does not cancel where ``gamma`` is small and ``beta`` is 0, as for a U normal to its leg or an S).  Of
    the two solutions, the one with ``gamma`` of the sign of ``branch``.

    Parameters
    ----------
    a1, a2 : array_like, shape (3,)
        Unit axes, not parallel; ``a1`` is applied last (the base side of a chain).
    u0 : array_like, shape (3,)
    u : array_like, shape (3, N)
        Of the length of ``u0``.
    branch : float
        The sign of ``gamma`` to take (a configuration's, e.g. home's: ``u = u0`` has ``c = u0``).

    Returns
    -------
    t1, t2 : ndarray, shape (N,)
        rad, in ``(-pi, pi]``; NaN where no rotation about the two axes carries ``u0`` onto ``u``.
    """
    a1, a2, u0 = (np.asarray(v, dtype=float) for v in (a1, a2, u0))
    u = np.asarray(u, dtype=float)
    kappa = float(a1 @ a2)
    n = np.cross(a1, a2)
    a1u, a2u0 = np.einsum("i,in->n", a1, u), float(a2 @ u0)
    alpha = (a1u - kappa * a2u0) / (1.0 - kappa * kappa)
    beta = (a2u0 - kappa * a1u) / (1.0 - kappa * kappa)
    w = cross(a1[:, None], u, axis=0)
    nn = float(n @ n)
    gamma2 = (w * w).sum(axis=0) / nn - beta * beta
    reach = gamma2 >= -1e-14 * float(u0 @ u0) / nn  # round-off of a reachable u, relative to its length
    with np.errstate(invalid="ignore"):
        gamma = np.where(reach, np.sqrt(np.maximum(gamma2, 0.0)), np.nan) * (1.0 if branch >= 0 else -1.0)
    c = alpha * a1[:, None] + beta * a2[:, None] + gamma * n[:, None]
    return angle_about(a1, c, u), angle_about(a2, u0[:, None], c)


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
    _, b, c = _exp_coefficients(th, SCREW_SERIES_BELOW)
    G = np.eye(3) + b * K + c * (K @ K)
    return transform(so3_exp(w), np.einsum("...ij,...j->...i", G, v))


def se3_exp_batch_last(V) -> tuple[np.ndarray, np.ndarray]:
    """:func:`se3_exp` with the batch last: twists V (..., 6, N), rad and m -> rotation (..., 3, 3, N)
    and translation (..., 3, N), with ``G v = v + b (w x v) + c (w x (w x v))`` (the coefficients of
    :func:`se3_exp`)."""
    V = np.asarray(V, dtype=float)
    if V.ndim < 2 or V.shape[-2] != 6:
        raise ValueError(f"se3_exp_batch_last: expected shape (..., 6, N), got {V.shape}")
    w, v = V[..., :3, :], V[..., 3:, :]
    _, b, c = _exp_coefficients(np.sqrt((w * w).sum(axis=-2)), SCREW_SERIES_BELOW)
    wv = cross(w, v, axis=-2)
    return so3_exp_batch_last(w), v + b[..., None, :] * wv + c[..., None, :] * cross(w, wv, axis=-2)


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
    out = np.empty(np.broadcast_shapes(s.shape, r.shape)[:-1] + (6,))
    out[..., :3] = s
    out[..., 3:] = cross(r, s)
    return out


def prismatic_twist(axis) -> np.ndarray:
    """Unit twist of a prismatic joint, :math:`(0, s)` (paper Eq 4), shape (..., 6)."""
    s = check_vectors(axis, 3, "axis")
    return np.concatenate([np.zeros_like(s), s], axis=-1)


def force_wrench(direction, point) -> np.ndarray:
    r"""Unit force along a line, :math:`(r \times f, f)` (paper Eqs 5-9), shape (..., 6)."""
    f = check_vectors(direction, 3, "direction")
    r = check_vectors(point, 3, "point")
    out = np.empty(np.broadcast_shapes(f.shape, r.shape)[:-1] + (6,))
    out[..., :3] = cross(r, f)
    out[..., 3:] = f
    return out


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
    out = np.empty(np.broadcast_shapes(V.shape[:-1], r.shape[:-1]) + (6,))
    out[..., :3] = w
    np.add(V[..., LINEAR], cross(w, r), out=out[..., 3:])
    return out


def to_paper_order(V) -> np.ndarray:
    """Reorder twists (omega, v) into the paper's (dx, dy, dz, dpsi, dtheta, dphi)."""
    V = check_twist(V)
    return np.concatenate([V[..., LINEAR], V[..., ANGULAR]], axis=-1)


def from_paper_order(delta) -> np.ndarray:
    """Reorder the paper's (dx, dy, dz, dpsi, dtheta, dphi) into a twist (omega, v)."""
    delta = check_twist(delta, "delta")
    return np.concatenate([delta[..., 3:], delta[..., :3]], axis=-1)
