"""The linear error model against the exact nonlinear one (:mod:`hkmu.model.exact`; not in the paper):
every error alone at sizes from 1e-6 (``hkmu validate``), every error at its tolerance and all of them
drawn together (:func:`tolerance_check`), at reachable poses drawn from a box of the workspace
(:func:`random_reachable_poses`).
"""

from __future__ import annotations

import numpy as np

from hkmu.core.exceptions import HkmuError
from hkmu.geometry.kinematics import inverse_kinematics
from hkmu.geometry.machine import Machine
from hkmu.model.errors import ErrorModel
from hkmu.model.exact import terminal_error

VALIDATION_SIZES = (1e-6, 1e-5, 1e-4)
"""Error sizes of ``hkmu validate`` (m for translations and zero offsets, rad for rotations)."""


def random_reachable_poses(machine: Machine, n: int, seed: int = 0, max_tilt_deg: float = 35.0,
                           z0: tuple[float, float] = (0.15, 0.40)) -> np.ndarray:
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

    Returns ``max_rel_single``, ``max_rel_combined`` and the worst single error's name; errors with a
    zero tolerance are not displaced (with every tolerance zero there is nothing to compare: 0 and
    ``None``).
    """
    w = model.twist_weights
    n_err, P = len(model.errors), len(poses)
    J = model(poses).J
    tol = model.tolerances
    col_norm = np.linalg.norm(J * w[:, None], axis=-2).max(axis=0)
    effect = (col_norm > 1e-9 * col_norm.max()) & (tol > 0)
    if not effect.any():
        return {"max_rel_single": 0.0, "worst_single": None, "max_rel_combined": 0.0, "n_combined": 0}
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


