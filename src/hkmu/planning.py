"""Optimal measurement poses for calibration: greedy selection, then exchange (DETMAX).

Each candidate command ``c`` contributes a block ``A_c`` (r_c, n) of scaled measurement
equations (:mod:`hkmu.identifiability`: rows over their noise, columns times the prior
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
    B = np.einsum("crj,jk->crk", blocks, Minv)  # A_c M^-1, (K, r, n)
    S = np.eye(blocks.shape[1]) + sign * np.einsum("crk,csk->crs", B, blocks)  # I +- A M^-1 A^T
    if G is None:
        sgn, logdet = np.linalg.slogdet(S)
        return np.where(sgn > 0, logdet, -np.inf)
    T = np.einsum("crk,kl,csl->crs", B, G, B)  # A M^-1 G M^-1 A^T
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
    while len(chosen) < n_select:
        g = _gains(blocks, np.linalg.inv(M), Gp, +1.0)
        g[chosen] = -np.inf
        best = int(np.argmax(g))
        chosen.append(best)
        M += blocks[best].T @ blocks[best]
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
