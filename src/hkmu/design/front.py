"""The Pareto front of a sweep and its best candidate.

Objectives (:data:`OBJECTIVES`): the reachable share of the required workspace (higher is
better), the accuracy ``sigma_T_mean_um`` (lower) and, when the sweep has a spec, the least
tolerance ``cost`` (lower).  A candidate is on the front when no other is at least as good in
every objective and better in one.  Refused candidates and those without a figure are left out.
"""

from __future__ import annotations

import math

import numpy as np

OBJECTIVES = {"reachable_pct": "max", "sigma_T_mean_um": "min", "cost": "min"}
"""Objective -> sense."""
GOALS = {"accuracy": "sigma_T_mean_um", "cost": "cost"}
"""``--optimise`` / the best candidate's goal -> the figure it minimises."""



def objective_matrix(rows: list[dict], with_cost: bool) -> tuple[np.ndarray, np.ndarray]:
    """Objectives as minimisation columns (K, m) of the rows that have them all, and those rows' indices."""
    names = [n for n in OBJECTIVES if with_cost or n != "cost"]
    vals = np.array([[math.nan if r.get(n) is None else float(r[n]) for n in names] for r in rows], float)
    vals = vals.reshape(len(rows), len(names))
    sign = np.array([-1.0 if OBJECTIVES[n] == "max" else 1.0 for n in names])
    ok = np.array([r.get("status") == "ok" for r in rows], bool) & np.isfinite(vals).all(axis=1)
    return vals[ok] * sign, np.flatnonzero(ok)


def pareto_front(rows: list[dict], with_cost: bool) -> list[int]:
    """Indices (into ``rows``) of the non-dominated candidates, in row order."""
    F, idx = objective_matrix(rows, with_cost)
    if len(F) == 0:
        return []
    le = (F[:, None, :] <= F[None, :, :]).all(-1)
    lt = (F[:, None, :] < F[None, :, :]).any(-1)
    dominated = (le & lt).any(axis=0)  # j is dominated when some i is <= everywhere and < somewhere
    return [int(i) for i in idx[~dominated]]


def best_candidate(rows: list[dict], goal: str) -> int | None:
    """The candidate reaching the most of the required workspace that is best at ``goal`` (ties: the first)."""
    key = GOALS[goal]
    ok = [i for i, r in enumerate(rows) if r.get("status") == "ok" and r.get(key) is not None
          and r.get("reachable_pct") is not None and math.isfinite(float(r[key]))]
    if not ok:
        return None
    top = max(float(rows[i]["reachable_pct"]) for i in ok)
    full = [i for i in ok if float(rows[i]["reachable_pct"]) >= top - 1e-9]
    return min(full, key=lambda i: (float(rows[i][key]), i))
