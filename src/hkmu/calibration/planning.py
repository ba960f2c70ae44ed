"""Optimal measurement poses for calibration: greedy selection, then exchange (DETMAX).

Each candidate command ``c`` contributes a block ``A_c`` (r_c, n) of scaled measurement
equations (:mod:`hkmu.calibration.identifiability`: rows over their noise, columns times the prior
sigma).  A campaign ``S`` has the information matrix

.. math:: M_S = \\rho I + \\sum_{c \\in S} A_c^T A_c ,

with ``rho = 1`` the tolerance prior (MAP calibration).  Criteria, all to be optimised over
sets of ``N`` commands chosen from ``K`` candidates:

* ``D``: maximise ``log det M_S`` (D-optimality of the prior-augmented information);
* ``O1``: the same with a vanishing ridge ``rho`` (1e-6), i.e. the product of the nonzero
  singular values of the data Jacobian, which is what Borm & Menq's O1 measures;
* ``prediction``: minimise ``tr(G M_S^-1)`` with ``G = mean_poses J_x^T J_x`` (scaled), the
  mean squared tool-point error left after calibration and correction over the study poses.

Adding or removing one block changes ``M^-1`` by a rank-r update, so every candidate is scored
at once with the determinant lemma / Woodbury identity (batched over candidates, no loop):

.. math:: \\log\\det(M + A_c^T A_c) - \\log\\det M = \\log\\det(I + A_c M^{-1} A_c^T)

.. math:: \\mathrm{tr}(G (M + A_c^T A_c)^{-1}) = \\mathrm{tr}(G M^{-1})
          - \\mathrm{tr}\\big((I + A_c M^{-1} A_c^T)^{-1} A_c M^{-1} G M^{-1} A_c^T\\big)

Greedy selection builds ``N`` commands one at a time; then DETMAX (Mitchell 1974) makes
excursions: add the best candidate, remove the member whose removal costs least, until the
removed one is the one just added.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

CRITERIA = ("D", "O1", "prediction")
O1_RIDGE = 1e-6
"""Ridge standing in for "no prior" in the O1 criterion (scaled units: a millionth of the prior)."""
MAX_EXCHANGES = 500


@dataclass(frozen=True, eq=False)
class Plan:
    """A selected campaign.

    Attributes
    ----------
    selected : ndarray of int (N,)
        Indices of the chosen candidates, in the order they were chosen.
    criterion : str
    value : float
        ``log det M`` (D, O1) or ``sqrt(tr(G M^-1))`` (prediction, scaled units).
    exchanges : int
        DETMAX excursions that improved the set.
    """

    selected: np.ndarray
    criterion: str
    value: float
    exchanges: int


def _ridge(criterion: str) -> float:
    return O1_RIDGE if criterion == "O1" else 1.0


def criterion_value(blocks, selected, criterion: str = "D", G=None) -> float:
    """The criterion of a set (see the module docstring).

    Parameters
    ----------
    blocks : ndarray (K, r, n)
        Scaled measurement blocks of the candidates.
    selected : array_like of int
    G : ndarray (n, n), optional
        Prediction weight (needed for ``prediction``).
    """
    M = information_of(blocks, selected, _ridge(criterion))
    if criterion == "prediction":
        return float(np.sqrt(np.trace(np.linalg.solve(M, G))))
    return float(np.linalg.slogdet(M)[1])


def information_of(blocks, selected, ridge: float = 1.0) -> np.ndarray:
    """``ridge I + sum_{c in selected} A_c^T A_c``, (n, n)."""
    B = blocks[np.asarray(selected, int)]
    M = np.einsum("cri,crj->ij", B, B)
    M[np.diag_indices_from(M)] += ridge
    return M


def _gains(blocks, Minv, G=None, sign: float = 1.0) -> np.ndarray:
    """Improvement of the criterion by adding (sign +1) or removing (-1) each block, (K,).

    D / O1: ``log det(I + sign A_c M^-1 A_c^T)`` (the change of ``log det M``); prediction: the
    decrease of ``tr(G M^-1)``, ``sign tr((I + sign A_c M^-1 A_c^T)^-1 A_c M^-1 G M^-1 A_c^T)``
    (Woodbury).  A removal never improves: its value is minus what it costs.
    """
    B = blocks @ Minv  # A_c M^-1, (K, r, n)
    S = np.eye(blocks.shape[1]) + sign * (B @ np.swapaxes(blocks, -1, -2))  # I +- A M^-1 A^T
    if G is None:
        sgn, logdet = np.linalg.slogdet(S)
        return np.where(sgn > 0, logdet, -np.inf)
    T = (B @ G) @ np.swapaxes(B, -1, -2)  # A M^-1 G M^-1 A^T
    return sign * np.trace(np.linalg.solve(S, T), axis1=-2, axis2=-1)


def greedy(blocks, n_select: int, criterion: str = "D", G=None, start=()) -> np.ndarray:
    """Choose ``n_select`` candidates one at a time, each the best addition to those before.

    Returns
    -------
    ndarray of int (n_select,)
    """
    K, _, n = blocks.shape
    chosen = list(start)
    M = information_of(blocks, chosen, _ridge(criterion))
    Gp = G if criterion == "prediction" else None
    if Gp is None:
        return _greedy_logdet(blocks, n_select, chosen, np.linalg.inv(M))
    while len(chosen) < n_select:
        g = _gains(blocks, np.linalg.inv(M), Gp, +1.0)
        g[chosen] = -np.inf
        best = int(np.argmax(g))
        chosen.append(best)
        M += blocks[best].T @ blocks[best]
    return np.array(chosen, int)


def _greedy_logdet(blocks, n_select: int, chosen: list, Minv) -> np.ndarray:
    """:func:`greedy` for D and O1, updating ``W_c = A_c M^-1 A_c^T`` of every candidate by
    Woodbury after each addition (``K r^2 n`` per step instead of ``K r n^2``)."""
    W = (blocks @ Minv) @ np.swapaxes(blocks, -1, -2)  # (K, r, r)
    eye = np.eye(blocks.shape[1])
    while len(chosen) < n_select:
        sgn, g = np.linalg.slogdet(eye + W)
        g = np.where(sgn > 0, g, -np.inf)
        g[chosen] = -np.inf
        best = int(np.argmax(g))
        chosen.append(best)
        u = Minv @ blocks[best].T  # M^-1 a^T, (n, r)
        S_inv = np.linalg.inv(eye + blocks[best] @ u)
        V = blocks @ u  # A_c M^-1 a^T, (K, r, r)
        W -= V @ S_inv @ np.swapaxes(V, -1, -2)
        Minv = Minv - u @ S_inv @ u.T
    return np.array(chosen, int)


def detmax(blocks, selected, criterion: str = "D", G=None, max_exchanges: int = MAX_EXCHANGES
           ) -> tuple[np.ndarray, int]:
    """Improve a set by excursions: add the best candidate, drop the cheapest member.

    Stops when the member dropped is the one just added (no exchange improves the set) or
    after ``max_exchanges`` improving excursions.

    Returns
    -------
    selected : ndarray of int (N,)
    exchanges : int
    """
    sel = list(selected)
    Gp = G if criterion == "prediction" else None
    M = information_of(blocks, sel, _ridge(criterion))
    done = 0
    while done < max_exchanges:
        g_add = _gains(blocks, np.linalg.inv(M), Gp, +1.0)
        g_add[sel] = -np.inf
        new = int(np.argmax(g_add))
        M_plus = M + blocks[new].T @ blocks[new]
        members = np.array(sel + [new])
        g_drop = _gains(blocks[members], np.linalg.inv(M_plus), Gp, -1.0)  # larger = cheaper to drop
        drop = int(np.argmax(g_drop))
        if drop == len(sel) or g_add[new] + g_drop[drop] <= 1e-12 * max(1.0, abs(g_add[new])):
            break
        out = sel[drop]
        sel[drop] = new
        M = M_plus - blocks[out].T @ blocks[out]
        done += 1
    return np.array(sel, int), done


def plan(blocks, n_select: int, criterion: str = "D", G=None) -> Plan:
    """Greedy selection then DETMAX exchange (see the module docstring).

    Parameters
    ----------
    blocks : ndarray (K, r, n)
        Scaled blocks of the K candidates.
    n_select : int
        ``N <= K``.
    criterion : {"D", "O1", "prediction"}
    G : ndarray (n, n), optional
        Required for ``prediction``.
    """
    if criterion not in CRITERIA:
        raise ValueError(f"criterion must be one of {', '.join(CRITERIA)}, got {criterion!r}")
    if criterion == "prediction" and G is None:
        raise ValueError("the prediction criterion needs G")
    blocks = np.asarray(blocks, float)
    if not 1 <= n_select <= blocks.shape[0]:
        raise ValueError(f"n_select must be in [1, {blocks.shape[0]}], got {n_select}")
    first = greedy(blocks, n_select, criterion, G)
    sel, exchanges = detmax(blocks, first, criterion, G)
    return Plan(selected=sel, criterion=criterion, value=criterion_value(blocks, sel, criterion, G),
                exchanges=exchanges)


# ---------------------------------------------------------------------------------------
# Campaign planning on a machine
# ---------------------------------------------------------------------------------------

CANDIDATE_GRID = 7
"""Points per axis of the study grids whose reachable poses are candidates (both workspaces)."""
RANDOM_SETS = 20
"""Random campaigns of the same size the planned one is compared with."""


def candidate_poses(machine, n_candidates: int, seed: int = 0) -> np.ndarray:
    """Reachable poses of both study grids (7 x 7 per plane) topped up with random reachable poses
    (seeded) to ``n_candidates`` in all, (K, 5); the grid poses first."""
    from hkmu.calibration.fit import study_poses
    from hkmu.model.validation import random_reachable_poses

    grid = study_poses(machine, CANDIDATE_GRID)
    if n_candidates <= len(grid):
        return grid[np.random.default_rng(seed).permutation(len(grid))[:n_candidates]]
    return np.concatenate([grid, random_reachable_poses(machine, n_candidates - len(grid), seed=seed)])


def command_campaign(d, kind: str, offsets, pivots=None, noise_m: float = 5e-6, noise_rad: float = 1.7e-5):
    """The measurement rows of commands ``d`` (K, 5): one row per offset (and pivot), grouped by command.

    Point and distance rows repeat each command for every offset (distance rows also for every
    pivot); a pose row is one per command.  Values are zeros (a template to simulate or plan with).
    """
    from hkmu.calibration.fit import Campaign

    d = np.asarray(d, float)
    offs = np.asarray(offsets if kind != "pose" else (0.0,), float)
    piv = np.asarray(pivots if (kind == "distance" and pivots is not None) else [[np.nan] * 3], float)
    if kind == "distance" and np.isnan(piv).any():
        raise ValueError("distance rows need pivots")
    per = len(offs) * len(piv)
    K = d.shape[0]
    N = K * per
    return Campaign(d=np.repeat(d, per, axis=0), kind=np.full(N, kind), offset=np.tile(np.repeat(offs, len(piv)), K),
                    pivot=np.tile(piv, (K * len(offs), 1)), values=np.zeros((N, 6)),
                    sigma_m=np.full(N, float(noise_m)), sigma_rad=np.full(N, float(noise_rad)))


@dataclass(frozen=True, eq=False)
class CampaignPlan:
    """A planned campaign and what it is predicted to achieve.

    Attributes
    ----------
    poses, d : ndarray (N, 5)
        Nominal poses (rad, m) and commands (m) of the chosen candidates, in the order chosen.
    plan : Plan
    predicted_rms_m : float
        Tool-point error left after calibration and correction over the study workspaces
        (RMS, m), from the posterior of the planned campaign.
    random_rms_m : ndarray (RANDOM_SETS,)
        The same for random campaigns of the same size from the same candidates.
    """

    poses: np.ndarray
    d: np.ndarray
    plan: Plan
    predicted_rms_m: float
    random_rms_m: np.ndarray
    n_candidates: int


def candidate_blocks(model0, poses, kind: str, offsets, pivots=None, noise_m: float = 5e-6,
                     noise_rad: float = 1.7e-5) -> tuple[np.ndarray, np.ndarray]:
    """Scaled measurement blocks (K, r, n) of candidate poses (K, 5), and their commands (K, 5)."""
    from hkmu.calibration.fit import measurement_jacobian, nominal_state
    from hkmu.geometry.kinematics import inverse_kinematics

    d = inverse_kinematics(model0.machine, poses).d
    camp = command_campaign(d, kind, offsets, pivots, noise_m, noise_rad)
    state = nominal_state(model0, camp.d, np.repeat(poses, len(camp.d) // len(d), axis=0))  # grouped by command
    H, _ = measurement_jacobian(camp, state, model0.machine.spindle_axis)
    A = H / camp.slot_sigma[camp.mask][:, None] * model0.sigmas
    return A.reshape(len(d), -1, A.shape[1]), d


def plan_campaign(machine, n_commands: int, kind: str = "point", offsets=(0.0, 0.1), *, pivots=None,
                  n_candidates: int = 1000, criterion: str = "D", closure: str = "paper", noise_m: float = 5e-6,
                  noise_rad: float = 1.7e-5, seed: int = 0, grid: int = 21) -> CampaignPlan:
    """Choose ``n_commands`` reachable commands that maximise ``criterion`` under the tolerance prior.

    Candidates: :func:`candidate_poses`.  Reports the predicted tool-point error of the planned
    set next to that of :data:`RANDOM_SETS` random sets of the same size (module docstring).
    """
    from hkmu.calibration.fit import prediction_weights, study_poses
    from hkmu.model.errors import ErrorModel

    model0 = ErrorModel(machine, closure, tool_offset=0.0)
    poses = candidate_poses(machine, n_candidates, seed)
    blocks, d = candidate_blocks(model0, poses, kind, offsets, pivots, noise_m, noise_rad)
    G, _ = prediction_weights(ErrorModel(machine, closure), study_poses(machine, grid))
    p = plan(blocks, n_commands, criterion, G)
    rng = np.random.default_rng(seed + 1)
    rand = [criterion_value(blocks, rng.choice(len(blocks), n_commands, replace=False), "prediction", G)
            for _ in range(RANDOM_SETS)]
    return CampaignPlan(poses=poses[p.selected], d=d[p.selected], plan=p,
                        predicted_rms_m=criterion_value(blocks, p.selected, "prediction", G),
                        random_rms_m=np.array(rand), n_candidates=len(blocks))
