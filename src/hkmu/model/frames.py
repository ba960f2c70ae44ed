"""Local frames of a chain of joints by the rules of the paper's Sec 2.2, and which source errors
they leave (the three elimination rules).

Frame ``j`` of a chain has its ``z`` along one-DOF joint ``j``'s axis and its ``x`` along the
common normal of that axis and the next (:func:`common_normal`); the last frame is the chain's end
(the platform ``O'`` or the worktable ``P``).  :func:`chain_frames` gives them at a batch of poses
(the rules in full in its docstring), :func:`eliminate_redundant` the components of
``(x, y, z, psi, theta, phi)`` each frame keeps.  Lengths in m.
"""

from __future__ import annotations

import numpy as np

from hkmu.core.screws import cross
from hkmu.geometry.machine import COMPONENTS
from hkmu.geometry.poses import JointAxes


def _dot(a, b):
    """Dot products of the 3-vectors along axis 0 of ``a`` and ``b`` (3, ...)."""
    out = a[0] * b[0]
    out += a[1] * b[1]
    out += a[2] * b[2]
    return out


def _norm(a):
    """Lengths of the 3-vectors along axis 0, (...)."""
    return np.sqrt(_dot(a, a))


def common_normal(p1, d1, p2, d2, ref1=None, eps: float = 1e-9):
    """Common normal of two lines: unit direction and its foot on the second line.

    Parameters
    ----------
    p1, d1, p2, d2 : (..., 3)
        A point and a unit direction of each line, m.
    ref1 : (..., 3), optional
        For parallel lines the normal is not unique: take the one through ``ref1``
        (a point of line 1); default ``p1``.

    Returns
    -------
    direction : (..., 3)
        ``d1 x d2`` normalised, pointing from line 1 to line 2 when they are skew; for
        parallel lines the perpendicular from ``ref1`` towards line 2.
    foot : (..., 3)
        Where the normal meets line 2 (the intersection for intersecting lines).
    distance : (...)
        Distance between the lines, m.
    """
    p1, d1, p2, d2, ref = (np.moveaxis(np.asarray(a, float), -1, 0)
                           for a in np.broadcast_arrays(p1, d1, p2, d2, p1 if ref1 is None else ref1))
    direction, foot, distance, parallel = _skew_normal(p1, d1, p2, d2, eps)
    if np.any(parallel):
        distance = np.array(distance)  # writable, also for one pair of lines
        _parallel_normal(ref, p2, d2, parallel, direction, foot, distance, eps)
    return np.moveaxis(direction, 0, -1), np.moveaxis(foot, 0, -1), distance


def _skew_normal(p1, d1, p2, d2, eps: float):
    """:func:`common_normal` of lines that are not parallel, and which are parallel, (...) bool
    (where they are, the direction, foot and distance returned are meaningless).  Vectors
    along axis 0: points and directions (3, ...), the direction and foot returned too."""
    c = cross(d1, d2, axis=0)
    nc = _norm(c)
    parallel = nc < eps
    w = p2 - p1
    b = _dot(d1, d2)
    wd1 = _dot(w, d1)
    t2 = (b * wd1 - _dot(w, d2)) / np.where(parallel, 1.0, 1.0 - b**2)
    foot = p2 + t2 * d2
    r = foot - (p1 + (wd1 + t2 * b) * d1)
    dist = _norm(r)
    direction = c / np.where(parallel, 1.0, nc)
    flip = (dist > eps) & (_dot(r, direction) < 0)  # from line 1 to line 2
    np.negative(direction, out=direction, where=flip)
    return direction, foot, dist, parallel


def _parallel_normal(ref1, p2, d2, parallel, direction, foot, distance, eps: float) -> None:
    """Overwrite, where the lines are ``parallel``, the common normal by the perpendicular from
    ``ref1`` (a point of line 1) to line 2 (arrays of :func:`_skew_normal`, in place)."""
    foot_par = p2 + _dot(ref1 - p2, d2) * d2
    perp = foot_par - ref1
    dist_par = _norm(perp)
    np.copyto(direction, perp / np.where(dist_par > eps, dist_par, 1.0), where=parallel)
    np.copyto(foot, foot_par, where=parallel)
    np.copyto(distance, dist_par, where=parallel)


def chain_frames(chain: JointAxes) -> tuple[np.ndarray, np.ndarray]:
    """Local frames of a chain by the rules of Sec 2.2, at a batch of poses.

    ``z_j`` along joint ``j``; ``x_j`` along the common normal of ``z_j`` and ``z_{j+1}``
    (for the last joint: the machine's ``last_frame_x`` made normal to ``z_n``);
    ``O_1`` at the chain's origin (``A_i`` or ``P1``); ``O_j`` (j > 1) where the common
    normal ``x_{j-1}`` meets ``z_j``; ``y = z x x``.  Frame 0 is ``O-xyz``; frame ``n+1``
    is the chain's end (the platform ``O'`` or the worktable ``P``).  For parallel axes
    ``j-1, j`` the common normal is the one through ``O_{j-1}``; for coaxial ones (a prismatic and
    a revolute joint on one line) ``x_j`` is ``x_{j-1}`` made normal to the line (``e_x`` for the
    first pair) and ``O_{j+1} = O_j``.

    Returns
    -------
    R : ndarray (..., n + 2, 3, 3)
        Orientations of frames 0 .. n+1 in the fixed frame (columns x, y, z).
    O : ndarray (..., n + 2, 3)
        Origins of frames 0 .. n+1, m.
    """
    batch = chain.axes.shape[:-2]
    R, O = chain_frames_batch_last(chain)
    n2 = O.shape[1]
    return (np.ascontiguousarray(R.transpose(3, 2, 0, 1)).reshape(batch + (n2, 3, 3)),
            np.ascontiguousarray(O.transpose(2, 1, 0)).reshape(batch + (n2, 3)))


def _vectors_first(a, batch: tuple[int, ...], tail: tuple[int, ...], *, stack: bool = False) -> np.ndarray:
    """``a`` broadcast to ``batch + tail`` -- ``tail`` (3,) a vector, (3, 3) a matrix, or with ``stack``
    (n, 3) n vectors (also for n = 3) -- as a contiguous array with the batch flattened and last:
    (3,) -> (3, B), (3, 3) -> (3, 3, B) (row, column, pose), (n, 3) -> (3, n, B)."""
    a = np.asarray(a, float)
    if a.shape != batch + tail:
        a = np.broadcast_to(a, batch + tail)
    a = a.reshape((-1,) + tail)
    order = (2, 1, 0) if stack else {(3,): (1, 0), (3, 3): (1, 2, 0)}[tail]
    return np.ascontiguousarray(a.transpose(order))


def chain_frames_batch_last(chain: JointAxes) -> tuple[np.ndarray, np.ndarray]:
    """:func:`chain_frames` with the vectors first and the batch (flattened) last: R (3, 3, n+2, B)
    (``R[i, c, j]`` is row ``i`` of column ``c`` of frame ``j``), O (3, n+2, B).  Every operation
    runs over contiguous (n, B) blocks, not over trailing axes of length 3."""
    n = len(chain.kinds)
    batch = chain.axes.shape[:-2]
    z = _vectors_first(chain.axes, batch, (n, 3), stack=True)
    pts = _vectors_first(chain.points, batch, (n, 3), stack=True)
    B = z.shape[-1]
    R = np.empty((3, 3, n + 2, B))
    O = np.empty((3, n + 2, B))
    x = np.empty((3, n, B))
    O[:, 0] = 0.0
    O[:, 1] = _vectors_first(chain.origin, batch, (3,))
    if n > 1:  # every pair of consecutive axes at once, then the parallel pairs in order
        xs, O[:, 2:n + 1], dist, parallel = _skew_normal(pts[:, :-1], z[:, :-1], pts[:, 1:], z[:, 1:], 1e-9)
        for j in np.flatnonzero(parallel.any(axis=-1)):  # the normal through O_j
            _parallel_normal(O[:, j + 1], pts[:, j + 1], z[:, j + 1], parallel[j], xs[:, j], O[:, j + 2], dist[j], 1e-9)
            same = parallel[j] & (dist[j] <= 1e-9)
            if same.any():  # coaxial joints (a P and an R on one line): x_j continues x_{j-1}
                ref = xs[:, j - 1] if j else np.broadcast_to(np.array([[1.0], [0.0], [0.0]]), (3, B))
                ref = np.where(np.abs(_dot(ref, z[:, j])) > 0.9, np.array([[0.0], [1.0], [0.0]]), ref)
                normal = ref - _dot(ref, z[:, j]) * z[:, j]
                np.copyto(xs[:, j], normal / _norm(normal), where=same)
        x[:, :-1] = xs
    lx, zn = _vectors_first(chain.last_x, batch, (3,)), z[:, n - 1]
    xn = lx - _dot(lx, zn) * zn
    x[:, n - 1] = xn / _norm(xn)
    R[:, :, 0] = np.eye(3)[:, :, None]
    R[:, 0, 1:n + 1] = x
    R[:, 1, 1:n + 1] = cross(z, x, axis=0)
    R[:, 2, 1:n + 1] = z
    R[:, :, n + 1] = _vectors_first(chain.end_R, batch, (3, 3))
    O[:, n + 1] = _vectors_first(chain.end_p, batch, (3,))
    return R, O


def axes_intersect(chain: JointAxes, tol: float = 1e-9) -> list[bool]:
    """Whether consecutive joint axes j, j+1 meet (parallel axes do not), for one pose."""
    out = []
    for j in range(len(chain.kinds) - 1):
        d1, d2 = chain.axes[j], chain.axes[j + 1]
        if np.linalg.norm(np.cross(d1, d2)) < tol:
            out.append(False)
            continue
        _, _, dist = common_normal(chain.points[j], d1, chain.points[j + 1], d2)
        out.append(bool(dist < tol))
    return out


def eliminate_redundant(kinds: str, intersects: list[bool]) -> tuple[tuple[str, ...], ...]:
    """The three elimination rules of Sec 2.2 as a function of the joint sequence.

    For the error ``delta_j`` of frame ``j`` relative to frame ``j-1`` (j = 1 .. n+1):

    * ``j = 1`` (relative to the fixed frame): all six components;
    * rule 1: joint ``j-1`` prismatic: ``dz`` merges with its displacement;
    * rule 2: joint ``j-1`` not prismatic and its axis meets axis ``j``: no ``dy``, ``dtheta``;
      ``dphi`` merges with joint ``j-1``;
    * rule 3: joint ``j-1`` not prismatic, axes ``j-1`` and ``j`` do not meet: no ``dy``;
    * the last frame (``j = n+1``, no next axis): only rule 1 can apply.

    Parameters
    ----------
    kinds : str
        ``"P"``/``"R"`` per one-DOF joint.
    intersects : list of bool
        ``intersects[j]``: whether axes ``j`` and ``j+1`` meet (0-based, length n-1).

    Returns
    -------
    tuple of tuple of str
        Kept components per frame, n+1 entries.
    """
    n = len(kinds)
    out: list[tuple[str, ...]] = [COMPONENTS]
    for j in range(2, n + 2):
        prev = kinds[j - 2]
        drop: set[str] = set()
        if prev == "P":
            drop = {"z"}
        elif j <= n:
            drop = {"y", "theta", "phi"} if intersects[j - 2] else {"y"}
        out.append(tuple(c for c in COMPONENTS if c not in drop))
    return tuple(out)
