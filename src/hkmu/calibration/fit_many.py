"""Calibration of many machines at once (the calibration study): one campaign's rows measured on
machines drawn with their errors (:func:`simulate_values`, the exact model with noise) and
identified together (:func:`fit_many`: one pseudo-inverse of the constant linear map for all,
Gauss-Newton on the exact model).

Lengths in m, angles in rad; machines ``thetas`` (M, n) in the order of the model's errors, values
(M, N, 6) per machine and campaign row.
"""

from __future__ import annotations

import numpy as np

from hkmu.calibration.fit import (
    SLOTS,
    Campaign,
    NominalState,
    Problem,
    actual_platform,
    predict,
    weighted_residuals,
)
from hkmu.model.errors import ErrorModel


def with_values(campaign: Campaign, values) -> Campaign:
    """``M`` copies of a campaign's rows with measured values ``values`` (M, N, 6), as one campaign."""
    values = np.asarray(values, float)
    M, N = values.shape[:2]
    rep = campaign.subset(np.tile(np.arange(N), M))
    return Campaign(d=rep.d, kind=rep.kind, offset=rep.offset, pivot=rep.pivot, values=values.reshape(M * N, SLOTS),
                    sigma_m=rep.sigma_m, sigma_rad=rep.sigma_rad, label=rep.label)


def simulate_values(model0: ErrorModel, state: NominalState, campaign: Campaign, thetas, rng=None,
                    T=None) -> np.ndarray:
    """Exact measurements of ``campaign``'s rows on machines ``thetas`` (M, n), with Gaussian noise
    of each row's sigma when ``rng`` is given; (M, N, 6) padded with NaN.

    The noise is independent per value, like :func:`hkmu.calibration.measurement.add_noise` (rotation-vector
    components of pose rows get ``sigma_rad``).
    """
    thetas = np.atleast_2d(np.asarray(thetas, float))
    M, N = thetas.shape[0], campaign.n_rows
    R, p = machines_platform(model0, state, campaign.d, thetas)
    rep = with_values(campaign, np.zeros((M, N, SLOTS)))
    pred = predict(rep, R, p, model0.machine.spindle_axis, T)
    if rng is not None:  # independent Gaussian noise of each value's sigma (hkmu.calibration.measurement.add_noise)
        pred += rng.standard_normal(pred.shape) * rep.slot_sigma
    pred[~rep.mask] = np.nan
    return pred.reshape(M, N, SLOTS)


def machines_platform(model0: ErrorModel, state: NominalState, d, thetas) -> tuple[np.ndarray, np.ndarray]:
    """Exact platform frames of machines ``thetas`` (M, n) at every row of ``state`` (commands
    ``d`` (N, 5)): ``R`` (M*N, 3, 3) and ``p`` (M*N, 3), machine-major.

    Rows that share a command (targets at several offsets, several kinds at one command) share
    the platform, so each distinct command is solved once per machine.
    """
    thetas = np.atleast_2d(np.asarray(thetas, float))
    M = thetas.shape[0]
    _, first, inverse = np.unique(np.asarray(d, float), axis=0, return_index=True, return_inverse=True)
    U = len(first)
    R, p = actual_platform(model0, state.take(np.tile(first, M)), np.repeat(thetas, U, axis=0))
    rows = (np.arange(M)[:, None] * U + np.ravel(inverse)[None, :]).ravel()
    return R[rows], p[rows]


def fit_many(problem: Problem, values, *, max_iter: int = 30, tol: float = 1e-8
             ) -> tuple[np.ndarray, np.ndarray, int]:
    """Gauss-Newton fits of many machines measured by the same campaign (linear loss, no frame).

    Every machine has the same constant Jacobian (the linear map at the nominal poses), so one
    pseudo-inverse serves all; each iteration evaluates the exact model for the machines still
    moving, all their rows in one batch (none in the first: at zero errors the exact model is the
    nominal state, to round-off).  This is the iteration ``least_squares`` performs,
    without its trust region (the tests check both reach the same estimate).  A machine stops
    when none of its scaled parameters moves by more than ``tol`` (1e-8 of its prior sigma; the
    round-off floor is about 3e-11), so its estimate does not depend on the other machines.

    Parameters
    ----------
    problem : Problem
        Built by :func:`build_problem` with ``frame=False`` on the campaign template.
    values : ndarray (M, N, 6)
        Measured values of each machine.

    Returns
    -------
    thetas : ndarray (M, n)
        Identified errors, SI.
    converged : ndarray of bool (M,)
    iterations : int
        Of the machine that took the most.
    """
    if problem.layout.frame:
        raise ValueError("fit_many does not estimate a frame")
    values = np.asarray(values, float)
    M = values.shape[0]
    pinv = np.linalg.pinv(problem.jacobian())
    free = problem.layout.free
    X = np.zeros((M, len(free)))
    sig = problem.sigma0
    converged = np.zeros(M, bool)
    active = np.arange(M)  # the machines still moving
    iterations = 0
    while iterations < max_iter and active.size:
        iterations += 1
        if iterations == 1:  # every machine at zero errors: the exact model there is the nominal state
            R, p = np.tile(problem.state.R, (M, 1, 1)), np.tile(problem.state.p, (M, 1))
        else:
            theta = np.zeros((active.size, len(sig)))
            theta[:, free] = X[active] * sig[free]
            R, p = machines_platform(problem.model0, problem.state, problem.campaign.d, theta)
        camp = with_values(problem.campaign, values[active])
        r = -weighted_residuals(camp, predict(camp, R, p, problem.model0.machine.spindle_axis)).reshape(active.size, -1)
        if problem.prior:
            r = np.concatenate([r, X[active]], axis=1)
        step = -r @ pinv.T
        X[active] += step
        done = np.abs(step).max(axis=1, initial=0.0) < tol  # no free error: done at once
        converged[active[done]] = True
        active = active[~done]
    theta = np.zeros((M, len(sig)))
    theta[:, problem.layout.free] = X * sig[problem.layout.free]
    return theta, converged, iterations
