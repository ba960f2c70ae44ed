"""Optimising a head's geometry: ``scipy.optimize.differential_evolution`` over the varied fields.

The objective is a figure of :func:`hkmu.design.sweep.candidate_figures` to minimise
(:data:`hkmu.design.front.GOALS`: ``accuracy`` the mean sigma_T over the required workspace,
``cost`` the least tolerance cost meeting the spec), subject to the required workspace: a
candidate reaching less than ``min_reach`` percent of it, refused by the loader or without the
figure scores :data:`PENALTY` plus its shortfall, so that the search is pulled back towards the
feasible designs.  The population is evaluated through ``workers=`` -- the map of the engine the
sweep runs on (:func:`hkmu.design.runs.engine_map`) -- with ``updating="deferred"`` and a fixed
seed, so the result is the same on every engine.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hkmu.design.front import GOALS
from hkmu.design.sweep import SweepSettings, Vary, evaluate_candidate

PENALTY = 1e6
"""Score of a candidate that misses the required workspace (plus its shortfall in percent)."""


@dataclass(frozen=True)
class Objective:
    """The score of field values (a picklable callable, what the engine's map runs)."""

    data: dict
    source: str
    varies: tuple
    settings: SweepSettings
    goal: str
    min_reach: float

    def row(self, x) -> dict:
        from hkmu.core.linalg import single_threaded_blas

        with single_threaded_blas(), np.errstate(all="ignore"):
            return evaluate_candidate(self.data, self.source, list(self.varies), x, self.settings)

    def __call__(self, x) -> float:
        r = self.row(x)
        value, reach = r.get(GOALS[self.goal]), r.get("reachable_pct")
        if r["status"] != "ok" or value is None or reach is None or not (math.isfinite(value)
                                                                         and math.isfinite(reach)):
            return PENALTY + 100.0
        if reach < self.min_reach - 1e-9:
            return PENALTY + (self.min_reach - reach)
        return float(value)


@dataclass(frozen=True)
class Optimum:
    """The optimum's field values, its row, the score, and the search's counts."""

    x: np.ndarray
    row: dict
    score: float
    feasible: bool
    evaluations: int
    iterations: int
    message: str


def optimise(data: dict, source: str, varies: list[Vary], settings: SweepSettings, goal: str, min_reach: float,
             *, seed: int = 0, maxiter: int = 30, popsize: int = 10, tol: float = 1e-3, workers=map) -> Optimum:
    """Differential evolution of the fields within their ranges (see the module docstring)."""
    from scipy.optimize import differential_evolution

    if goal not in GOALS:
        raise ValueError(f"goal must be one of {', '.join(GOALS)}, got {goal!r}")
    f = Objective(data, source, tuple(varies), settings, goal, float(min_reach))
    bounds = [(v.low, v.high) for v in varies]
    res = differential_evolution(f, bounds, seed=seed, maxiter=maxiter, popsize=popsize, tol=tol, polish=False,
                                 updating="deferred", workers=workers, init="sobol")
    row = f.row(res.x)
    return Optimum(x=np.asarray(res.x, float), row=row, score=float(res.fun), feasible=bool(res.fun < PENALTY),
                   evaluations=int(res.nfev), iterations=int(res.nit), message=str(res.message))
