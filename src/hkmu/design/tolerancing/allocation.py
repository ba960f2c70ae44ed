"""Allocation: the least-cost tolerances for an accuracy spec (:func:`allocate`), its KKT certificate
(:func:`kkt_check`) and uniform scaling (:func:`uniform_scale`)."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from hkmu.core.exceptions import UsageError
from hkmu.core.linalg import single_threaded_blas
from hkmu.core.screws import ANGULAR, LINEAR
from hkmu.design.tolerancing._common import INDICES, P_KEY, SPEC_RTOL
from hkmu.design.tolerancing.costs import Costs
from hkmu.design.tolerancing.indices import (
    P_OVER_RMS,
    _check_statistic,
    index_statistics,
    to_tolerance_gradient,
    variances,
)
from hkmu.design.tolerancing.maps import CalibrationErrorMap, ToolErrorMap


@dataclass(frozen=True, eq=False)
class Allocation:
    """The least-cost tolerances for a spec, or the best achievable figure when there are none.

    Attributes
    ----------
    tolerances : ndarray (n,)   full widths, SI (the tightest bounds when infeasible).
    cost : float
    feasible : bool
    statistic : str             ``mean``, ``p99.73`` or ``rms``.
    spec : dict                 index -> limit, SI (m, rad); indices without a spec are absent.
    values : dict               index -> (P,) the statistic at every pose of both grids.
    worst : dict                index -> the statistic at the worst pose, SI.
    worst_row : dict            index -> that pose's row.
    at_bound : ndarray (n,)     -1 at the tightest bound, +1 at the loosest, 0 between.
    kkt : dict                  :func:`kkt_check` of the solution (empty when infeasible).
    rounds, iterations : int    active-set rounds and SLSQP iterations.
    message : str
    time_s : float
    """

    tolerances: np.ndarray
    cost: float
    feasible: bool
    statistic: str
    spec: dict
    values: dict
    worst: dict
    worst_row: dict
    at_bound: np.ndarray
    kkt: dict = field(default_factory=dict)
    rounds: int = 0
    iterations: int = 0
    message: str = ""
    time_s: float = 0.0


def _all_values(tmap: ToolErrorMap, t, f: float, statistic: str, spec: dict | None = None) -> dict:
    """The statistic at every pose; with ``spec`` only for its indices, and exact only where it can
    exceed the spec (:func:`norm_values`)."""
    out = index_statistics(tmap, variances(t, f), statistic, grad=False, threshold=spec,
                           indices=INDICES if spec is None else tuple(spec))
    return {i: val for i, (val, _) in out.items()}


def _at_bound(t, costs: Costs, rtol: float = 1e-9) -> np.ndarray:
    return np.where(t <= costs.tightest * (1 + rtol), -1, np.where(t >= costs.loosest * (1 - rtol), 1, 0))


def _finish(tmap, costs, t, f, statistic, spec, feasible, **kw) -> Allocation:
    values = _all_values(tmap, t, f, statistic)
    worst_row = {i: int(np.argmax(values[i])) for i in INDICES}
    return Allocation(tolerances=t, cost=costs.value(t), feasible=feasible, statistic=statistic, spec=spec,
                      values=values, worst={i: float(values[i][worst_row[i]]) for i in INDICES},
                      worst_row=worst_row, at_bound=_at_bound(t, costs), **kw)


class _Constraints:
    """``log spec - log stat_p(t) >= 0`` at selected rows in ``y = log(t / reference)``, cached.

    The gradient of ``log stat_p`` in ``y`` is the vector of elasticities: well scaled whatever
    the units and sizes of the tolerances.
    """

    def __init__(self, tmap, costs, spec, statistic, f, rows):
        self.tmap, self.ref, self.spec, self.stat, self.f = tmap, costs.reference, spec, statistic, f
        self.rows = np.asarray(sorted(rows))
        self._y = None

    def _eval(self, y):
        if self._y is None or not np.array_equal(y, self._y):
            t = self.ref * np.exp(y)
            out = index_statistics(self.tmap, variances(t, self.f), self.stat, rows=self.rows, indices=tuple(self.spec))
            g, J = [], []
            for i, s in self.spec.items():
                val, grad = out[i]
                val = np.maximum(val, 1e-300)
                g.append(math.log(s) - np.log(val))
                J.append(-to_tolerance_gradient(grad, t, self.f) * t / val[:, None])
            self._y, self._g, self._J = y.copy(), np.concatenate(g), np.concatenate(J)
        return self._g, self._J

    def fun(self, y):
        return self._eval(y)[0]

    def jac(self, y):
        return self._eval(y)[1]


def _initial_rows(tmap, t, f, statistic, spec, per_index: int) -> set:
    """The worst poses at ``t`` and, per error, the pose where its column is largest."""
    vals = _all_values(tmap, t, f, statistic, {i: s * P_OVER_RMS[0] / P_OVER_RMS[1] for i, s in spec.items()})
    G = tmap.columns(variances(t, f))
    rows = set()
    for i in spec:
        rows.update(np.argsort(-vals[i])[:per_index].tolist())
        sl = LINEAR if i == "sigma_T" else ANGULAR
        norms = (G[:, sl, :] ** 2).sum(1)  # (P, n)
        rows.update(np.argmax(norms, axis=0)[norms.max(0) > 0].tolist())
    return rows


def _solve_rows(costs, cons: _Constraints, y0, lo, hi, maxiter: int):
    ref = costs.reference
    scale = max(costs.value(ref * np.exp(y0)), 1e-300)

    def objective(y):
        t = ref * np.exp(y)
        return costs.value(t) / scale, costs.gradient(t) * t / scale

    from scipy.optimize import minimize  # here: scipy.optimize costs every hkmu command 0.3 s to import

    return minimize(objective, y0, jac=True, method="SLSQP", bounds=list(zip(lo, hi, strict=True)),
                    constraints=[{"type": "ineq", "fun": cons.fun, "jac": cons.jac}],
                    options={"maxiter": maxiter, "ftol": 1e-14})


def _cholesky(H):
    """Cholesky factor of a symmetric positive (semi)definite matrix, with the smallest diagonal
    shift that round-off needs (the reduced KKT matrices mix scales of 1e12 near the end)."""
    from scipy.linalg import LinAlgError, cho_factor

    shift = 0.0
    scale = float(np.abs(H).max())
    while True:
        try:
            return cho_factor(H + shift * np.eye(len(H)) if shift else H)
        except LinAlgError:
            shift = max(10 * shift, 1e-15 * scale)


def _max_step(pairs) -> float:
    """Largest step in [0, 1] keeping every ``value + step * direction`` >= 0."""
    alpha = 1.0
    for val, d in pairs:
        neg = d < 0
        if neg.any():
            alpha = min(alpha, float(np.min(-val[neg] / d[neg])))
    return alpha


def _newton_direction(factor, A, rd, rp, point, comp):
    """Newton direction of the perturbed KKT system for complementarity residuals ``comp``.

    ``point = (x, s, z, sl, zl, su, zu)``; ``comp = (cs, cl, cu)`` are ``s z - ...``,
    ``sl zl - ...`` and ``su zu - ...``.  Returns the steps of the seven variables.
    """
    from scipy.linalg import cho_solve

    _, s, z, sl, zl, su, zu = point
    cs, cl, cu = comp
    D = z / s
    dx = cho_solve(factor, -rd + A.T @ (cs / s - D * rp) - cl / sl + cu / su)
    ds = -rp - A @ dx
    return dx, ds, -(cs + z * ds) / s, dx, -(cl + zl * dx) / sl, -dx, -(cu - zu * dx) / su


def _interior_point(fun, A, lo, hi, x0, tol: float = 1e-12, maxiter: int = 200) -> np.ndarray:
    """``min sum_k f_k(x_k)`` subject to ``A x <= 1`` and ``lo <= x <= hi``: a primal-dual interior-point method.

    ``fun(x) -> (value, gradient (n,), diagonal Hessian (n,))`` of a separable convex function;
    ``x0`` inside the box.  Mehrotra predictor-corrector steps on the perturbed KKT
    conditions, reduced to the ``n x n`` system ``(H + A^T D A + D_box) dx = r`` (one Cholesky
    factorisation per step), fraction-to-the-boundary step lengths and backtracking on the KKT
    residual.  The box slacks are variables of their own, so the iterates stay strictly inside
    the box, where ``f`` is defined.
    """
    m, n = A.shape
    x = np.clip(x0, lo + 1e-9 * (hi - lo), hi - 1e-9 * (hi - lo))
    point = (x, np.maximum(1.0 - A @ x, 1e-3), np.ones(m), x - lo, np.ones(n), hi - x, np.ones(n))
    n_comp = m + 2 * n

    def kkt_norm(pt, target):
        x, s, z, sl, zl, su, zu = pt
        parts = (fun(x)[1] + A.T @ z - zl + zu, A @ x + s - 1.0, s * z - target, sl * zl - target, su * zu - target)
        return math.sqrt(sum(float(r @ r) for r in parts))

    alpha = 1.0
    for _ in range(maxiter):
        x, s, z, sl, zl, su, zu = point
        mu = (s @ z + sl @ zl + su @ zu) / n_comp
        g, h = fun(x)[1:]
        rd, rp = g + A.T @ z - zl + zu, A @ x + s - 1.0
        small = np.abs(rd).max() < 100 * tol * max(1.0, np.abs(g).max()) and np.abs(rp).max(initial=0.0) < 100 * tol
        if (mu < tol and small) or alpha < 1e-10:  # converged, or stalled at the round-off floor
            break
        H = (A.T * (z / s)) @ A
        H[np.diag_indices(n)] += h + zl / sl + zu / su
        factor = _cholesky(H)
        aff = _newton_direction(factor, A, rd, rp, point, (s * z, sl * zl, su * zu))  # predictor
        pairs = tuple(zip(point[1:], aff[1:], strict=True))
        a_aff = _max_step(pairs)
        mu_aff = sum(float((v + a_aff * d) @ (w + a_aff * e)) for (v, d), (w, e) in
                     zip(pairs[0::2], pairs[1::2], strict=True)) / n_comp
        target = (mu_aff / mu) ** 3 * mu
        step = _newton_direction(factor, A, rd, rp, point, (s * z + aff[1] * aff[2] - target,
                                                             sl * zl + aff[3] * aff[4] - target,
                                                             su * zu + aff[5] * aff[6] - target))  # corrector
        alpha = min(1.0, 0.995 * _max_step(tuple(zip(point[1:], step[1:], strict=True))))
        r0 = kkt_norm(point, target)
        while alpha > 1e-12 and kkt_norm([p + alpha * d for p, d in zip(point, step, strict=True)], target) \
                > (1 - 1e-4 * alpha) * r0:
            alpha *= 0.5
        point = tuple(p + alpha * d for p, d in zip(point, step, strict=True))
    return np.clip(point[0], lo, hi)


WORKING_MARGIN = 0.1
"""Rows of ``A x <= 1`` with ``A x > 1 - WORKING_MARGIN`` at the start make the first working set of
:func:`_working_set_interior_point`."""


def _working_set_interior_point(fun, A, lo, hi, x0, tol: float = 1e-12) -> np.ndarray:
    """:func:`_interior_point` on a working set of the rows of ``A x <= 1``, grown until no row is violated.

    The problem on a subset of the rows is a relaxation of the full one, so its solution, once it
    meets every row (to the interior point's own feasibility tolerance ``100 tol``), is the full
    problem's solution.  The first set holds the rows within ``WORKING_MARGIN`` of being active at
    ``x0``; each round adds the ``2 n`` most violated rows.  Only the poses near the spec are ever
    in the set, so each Newton step costs a small share of the full ``A^T D A``.

    ``A`` (m, n), ``x0`` (n,) inside the box; returns ``x`` (n,).
    """
    m, n = A.shape
    rows = np.flatnonzero(A @ np.clip(x0, lo, hi) > 1.0 - WORKING_MARGIN)
    while True:
        x = _interior_point(fun, A[rows], lo, hi, x0, tol=tol)
        r = A @ x
        r[rows] = -math.inf
        over = np.flatnonzero(r > 1.0 + 100 * tol)
        if not over.size:
            return x
        rows = np.union1d(rows, over[np.argsort(-r[over])[:2 * n]])


def _tangent_rows(tmap, v, f, statistic, spec, vref):
    """Linear constraints in ``x = v / vref`` approximating ``stat_p(v) <= spec`` at every pose, rows ``A x <= 1``.

    ``rms``: ``sum_k |G_pk|^2 v_k <= spec^2`` (exact).  ``mean`` and the percentile: the
    tangent plane at ``v``; with the 1/2-homogeneity ``stat(v) = 2 grad stat(v) . v`` it reads
    ``grad stat_p(v) . v' <= spec - stat_p(v) / 2``.  The mean is concave in ``v`` (a mean of
    square roots of linear forms), so its tangent plane lies inside the feasible set.
    """
    rows = []
    if statistic == "rms":
        C = tmap.columns(v)
        for i, s in spec.items():
            sl = LINEAR if i == "sigma_T" else ANGULAR
            rows.append((C[:, sl, :] ** 2).sum(1) * vref / s**2)
        return np.concatenate(rows)
    for i, (val, grad) in index_statistics(tmap, v, statistic, indices=tuple(spec)).items():
        rhs = np.maximum(spec[i] - 0.5 * val, 1e-6 * spec[i])
        rows.append(grad * vref / rhs[:, None])
    return np.concatenate(rows)


def _solve_mm(tmap, costs, spec, statistic, f, t0, max_outer: int = 40, rtol: float = 1e-10):
    """Successive linearisation in the variances (majorise-minimise for the mean, exact for the RMS).

    Each step minimises the convex separable cost in ``v`` subject to the linear rows of
    :func:`_tangent_rows` at the current point (:func:`_working_set_interior_point`), until the cost
    changes by less than ``rtol``.  Returns ``(t, outer iterations)``.
    """
    vref = variances(costs.reference, f)
    lo, hi = variances(costs.tightest, f) / vref, variances(costs.loosest, f) / vref
    x = variances(t0, f) / vref
    scale = max(costs.in_variances(x * vref, f)[0], 1e-300)

    def fun(x):
        val, g, h = costs.in_variances(x * vref, f)
        return val / scale, g * vref / scale, h * vref**2 / scale

    last, outer = math.inf, 0
    while outer < max_outer:
        outer += 1
        A = _tangent_rows(tmap, x * vref, f, statistic, spec, vref)
        x = _working_set_interior_point(fun, A, lo, hi, x)
        cost = fun(x)[0]
        if statistic == "rms" or abs(last - cost) <= rtol * cost:
            break
        last = cost
    x = np.where(x <= lo * (1 + 1e-6), lo, np.where(x >= hi * (1 - 1e-6), hi, x))  # the interior point stops
    return np.sqrt(x * vref) / f, outer                                               # a hair inside the box


def _pull_inside(tmap, costs, t, f, statistic, spec) -> np.ndarray:
    """Move ``t`` towards the tightest bounds until every pose meets the spec.

    The statistics are convex in ``t`` and the tightest bounds are feasible, so on the segment
    ``lo + s (t - lo)`` each pose's statistic is at most ``(1 - s) stat(lo) + s stat(t)``: the
    largest ``s`` that keeps that bound within the spec is feasible (checked again).
    """
    lo = costs.tightest
    for _ in range(5):
        b = _all_values(tmap, t, f, statistic, spec)
        over = {i: np.flatnonzero(b[i] > lim) for i, lim in spec.items()}
        if not any(len(r) for r in over.values()):
            return t
        s = 1.0
        for i, rows in over.items():
            if len(rows):
                a = index_statistics(tmap, variances(lo, f), statistic, rows=rows, grad=False, indices=(i,))[i][0]
                s = min(s, float(np.min((spec[i] - a) / (b[i][rows] - a))))
        t = lo + s * (1.0 - 1e-12) * (t - lo)
    return t


SOLVERS = ("auto", "mm", "slsqp")


def _start(tmap, costs, spec, statistic, f) -> np.ndarray:
    """A feasible start: the reference tolerances scaled to the spec, within the bounds (by
    bisection on the scale when the map is not homogeneous)."""
    t = np.clip(costs.reference, costs.tightest, costs.loosest)
    if tmap.homogeneous:
        worst = max(_all_values(tmap, t, f, statistic, spec)[i].max() / s for i, s in spec.items())
        return _pull_inside(tmap, costs, np.clip(t / worst, costs.tightest, costs.loosest), f, statistic, spec)
    scale = uniform_scale(tmap, t, spec, statistic, f) or 1.0
    return _pull_inside(tmap, costs, np.clip(scale * t, costs.tightest, costs.loosest), f, statistic, spec)


def _solve_slsqp(tmap, costs, spec, statistic, f, t0, rows_per_index: int = 40, max_rounds: int = 12,
                 maxiter: int = 500):
    """SLSQP in ``log t`` on an active set of poses grown by the violated ones. Returns ``(t, rounds, iterations)``."""
    ref = costs.reference
    ylo, yhi = np.log(costs.tightest / ref), np.log(costs.loosest / ref)
    y = np.log(t0 / ref)
    rows = _initial_rows(tmap, t0, f, statistic, spec, rows_per_index)
    iterations, rounds = 0, 0
    while rounds < max_rounds:
        rounds += 1
        res = _solve_rows(costs, _Constraints(tmap, costs, spec, statistic, f, rows), y, ylo, yhi, maxiter)
        y, iterations = np.clip(res.x, ylo, yhi), iterations + res.nit
        vals = _all_values(tmap, ref * np.exp(y), f, statistic, spec)
        new = set()
        for i, s in spec.items():
            over = np.flatnonzero(vals[i] > s * (1 + SPEC_RTOL))
            new.update(over[np.argsort(-vals[i][over])][:rows_per_index].tolist())
        if not new - rows:
            break
        rows |= new
    return ref * np.exp(y), rounds, iterations


def allocate(tmap: ToolErrorMap, costs: Costs, spec: dict, statistic: str = "mean", sigma_fraction: float = 1 / 6,
             *, solver: str = "auto") -> Allocation:
    """Least-cost tolerances with the statistic within the spec at every pose of both grids.

    Minimise ``sum_k c_k(t_k)`` subject to ``stat_p(t) <= spec`` for every pose ``p`` and each
    index with a spec, ``tightest <= t <= loosest``.

    * ``solver="mm"``: successive linearisation in the variances (:func:`_solve_mm`), every
      pose of both grids in every step, each step a convex separable problem with linear
      constraints solved by an interior-point method.  Exact in one step for the RMS; for the
      mean (concave in the variances) every step is feasible and cheaper than the last.
    * ``solver="slsqp"``: SLSQP in ``log t`` with analytic gradients on an active set of poses
      (:func:`_solve_slsqp`).
    * ``solver="auto"`` (default): ``mm`` for the mean and the RMS, ``slsqp`` for the
      percentile (which is not concave in the variances: linearised, it converges slowly from
      outside the feasible set).

    Either result is pulled inside the feasible set if the solver's tolerance left it a hair
    outside (:func:`_pull_inside`), then certified by :func:`kkt_check`.

    Parameters
    ----------
    tmap : ToolErrorMap
    costs : Costs
    spec : dict
        ``{"sigma_T": m, "sigma_R": rad}``; a missing or ``None`` index is not constrained.
    statistic : {"mean", "p99.73", "rms"}
        The per-pose statistic the spec limits.
    sigma_fraction : float
        ``sigma = t * sigma_fraction``.

    Returns
    -------
    Allocation
        ``feasible`` is False when even the tightest bounds miss the spec; ``worst`` is then
        the best achievable figure (every statistic is increasing in every tolerance, so the
        tightest bounds minimise all of them at once).
    """

    _check_statistic(statistic)
    if solver not in SOLVERS:
        raise ValueError(f"solver must be one of {', '.join(SOLVERS)}, got {solver!r}")
    if solver == "auto":  # the linearisation needs a map linear in the variances
        solver = "slsqp" if statistic == P_KEY or isinstance(tmap, CalibrationErrorMap) else "mm"
    with single_threaded_blas():  # small dense products: one thread is fastest and steady
        return _allocate(tmap, costs, spec, statistic, sigma_fraction, solver)


def _allocate(tmap, costs, spec, statistic, sigma_fraction, solver) -> Allocation:
    start = time.perf_counter()
    spec = {i: float(s) for i, s in spec.items() if s is not None}
    if not spec:
        raise UsageError("--spec-um", "give a spec: --spec-um and/or --spec-deg")
    f = sigma_fraction
    best = _all_values(tmap, costs.tightest, f, statistic, spec)
    if any(best[i].max() > s for i, s in spec.items()):
        return _finish(tmap, costs, costs.tightest.copy(), f, statistic, spec, False,
                       message="the spec cannot be met within the tightest bounds", time_s=time.perf_counter() - start)
    loose = _all_values(tmap, costs.loosest, f, statistic, spec)
    if all(loose[i].max() <= s for i, s in spec.items()):
        t, rounds, iterations, message = costs.loosest.copy(), 0, 0, "the loosest bounds meet the spec"
    elif solver == "mm":
        t, rounds = _solve_mm(tmap, costs, spec, statistic, f, _start(tmap, costs, spec, statistic, f))
        iterations, message = rounds, "successive linearisation converged"
    else:
        t, rounds, iterations = _solve_slsqp(tmap, costs, spec, statistic, f, _start(tmap, costs, spec, statistic, f))
        message = "SLSQP on the active set"
    t = _pull_inside(tmap, costs, t, f, statistic, spec)
    alloc = _finish(tmap, costs, t, f, statistic, spec, True, rounds=rounds, iterations=iterations, message=message,
                    time_s=time.perf_counter() - start)
    return _with_kkt(tmap, costs, alloc, f)


def _with_kkt(tmap, costs, alloc: Allocation, f: float) -> Allocation:
    from dataclasses import replace

    return replace(alloc, kkt=kkt_check(tmap, costs, alloc, f))


def kkt_check(tmap: ToolErrorMap, costs: Costs, alloc: Allocation, sigma_fraction: float,
              active_rtol: float = 1e-6) -> dict:
    r"""First-order optimality certificate of an allocation (Karush-Kuhn-Tucker).

    With the constraints ``stat_p(t)/spec - 1 <= 0`` active within ``active_rtol`` and the
    bounds met, find multipliers ``lambda, mu >= 0`` (non-negative least squares) with

    .. math:: \nabla c + \sum_p \lambda_p \nabla(\mathrm{stat}_p/\mathrm{spec}) - \mu_{lo} + \mu_{hi} = 0

    in the variables ``y = log t`` (gradients times ``t``: each term is an elasticity, well
    scaled).  A small relative residual means no small feasible step lowers the cost (the
    problem is convex, so the point is the global optimum).

    Returns
    -------
    dict
        ``residual`` (relative to ``|grad c|``), ``active`` {index: rows}, ``multipliers``
        {index: (m,)} (cost per unit of the normalised constraint), ``marginal_cost``
        {index: cost saved per SI unit the spec is relaxed}, ``n_tightest``, ``n_loosest``.
    """
    t = alloc.tolerances
    gc = costs.gradient(t) * t
    v = variances(t, sigma_fraction)
    cols, active = [], {}
    for i, s in alloc.spec.items():
        rows = np.flatnonzero(alloc.values[i] >= s * (1 - active_rtol))
        active[i] = rows
        if rows.size:
            _, grad = index_statistics(tmap, v, alloc.statistic, rows=rows, indices=(i,))[i]
            cols.append((to_tolerance_gradient(grad, t, sigma_fraction) * t / s).T)
    at = _at_bound(t, costs)
    eye = np.eye(len(t))
    cols += [-eye[:, at == -1], eye[:, at == 1]]
    A = np.concatenate(cols, axis=1) if cols else np.zeros((len(t), 0))
    from scipy.optimize import nnls  # here: see _solve_rows

    y, _ = nnls(A, -gc, maxiter=50 * max(A.shape[1], 1)) if A.shape[1] else (np.zeros(0), 0.0)
    residual = float(np.linalg.norm(A @ y + gc) / max(float(np.linalg.norm(gc)), 1e-300))
    mult, k = {}, 0
    for i in alloc.spec:
        m = len(active[i])
        mult[i] = y[k:k + m]
        k += m
    return {"residual": residual, "active": active, "multipliers": mult,
            "marginal_cost": {i: float(mult[i].sum() / alloc.spec[i]) for i in alloc.spec},
            "n_tightest": int((at == -1).sum()), "n_loosest": int((at == 1).sum())}


def uniform_scale(tmap: ToolErrorMap, tolerances, spec: dict, statistic: str = "mean",
                  sigma_fraction: float = 1 / 6) -> float | None:
    """The largest ``s`` with ``s * tolerances`` within the spec at every pose (the cheapest uniform scaling).

    For a map linear in the variances every statistic is 1-homogeneous in the tolerances, so
    ``s = min_index spec / worst``; otherwise (after calibration) ``s`` is found by bisection,
    the statistics being increasing in ``s`` (0 when no scale meets the spec).  ``None`` when
    the tolerances have no effect (any scale meets the spec).
    """
    vals = _all_values(tmap, tolerances, sigma_fraction, statistic)
    ratio = max(vals[i].max() / s for i, s in spec.items() if s is not None)
    if ratio <= 0:
        return None
    if tmap.homogeneous:
        return 1.0 / ratio
    return _bisect_scale(tmap, np.asarray(tolerances, float), spec, statistic, sigma_fraction, 1.0 / ratio)


def _bisect_scale(tmap, t, spec, statistic, f, s0, rtol: float = 1e-9) -> float:
    """The largest ``s`` with ``s t`` within the spec, for statistics increasing in ``s``."""
    def over(s):
        vals = _all_values(tmap, s * t, f, statistic, spec)
        return max(vals[i].max() / lim for i, lim in spec.items()) > 1.0

    lo, hi = s0, s0
    while over(lo):
        lo /= 2.0
        if lo < 1e-12 * s0:
            return 0.0
    while not over(hi):
        hi *= 2.0
        if hi > 1e12 * s0:
            return hi
    while hi - lo > rtol * hi:
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if over(mid) else (mid, hi)
    return lo
