"""Benchmark: tolerance design over both study grids.

Both workspaces, 3 planes, 21 x 21 grids (the reachable poses of 2646), the shipped machine:

* sensitivities: exact gradients of the 24 study statistics for all 94 tolerances, against
  central finite differences (measured on a few tolerances and extrapolated to 94);
* allocation for a spec on the per-pose mean (successive linearisation + interior point) and
  on the 99.73th percentile (SLSQP on an active set), against SLSQP with analytic gradients and
  SLSQP with finite-difference gradients (a few iterations measured, extrapolated to the
  analytic run's iteration count);
* Monte Carlo (10^5 machines) of the allocated set at every pose, and its cost against the
  cheapest uniform scaling of the shipped tolerances meeting the same spec.

Targets on a 2-core machine: each allocation < 10 s; the allocated set meets the spec in Monte
Carlo at every pose.  Run: ``python benchmarks/bench_tolerancing.py [samples]``.
"""

import math
import sys
import time

import numpy as np
from scipy.optimize import minimize
from threadpoolctl import threadpool_limits

from hkmu.design import tolerancing as tl
from hkmu.geometry.machine_file import load_machine
from hkmu.model.errors import ErrorModel

SPECS = {"mean": {"sigma_T": 40e-6, "sigma_R": math.radians(0.01)},
         tl.P_KEY: {"sigma_T": 100e-6, "sigma_R": math.radians(0.03)}}


def _fd_sensitivity_time(model, tmap, n_errors: int = 3) -> float:
    """Central differences of all study statistics for ``n_errors`` tolerances, extrapolated to all."""
    t = model.tolerances
    t0 = time.perf_counter()
    for k in range(n_errors):
        for sign in (1, -1):
            tt = t.copy()
            tt[k] *= 1 + sign * 1e-6
            tl.sensitivities(model, tmap, tt)  # (its gradients are not used: the values are what FD needs)
    return (time.perf_counter() - t0) / n_errors * len(t)


def _fd_slsqp_time(tmap, costs, spec, statistic, f, iterations: int, probe: int = 3) -> float:
    """SLSQP with finite-difference constraint Jacobians: ``probe`` iterations timed, extrapolated."""
    t0v = tl._start(tmap, costs, spec, statistic, f)
    rows = sorted(tl._initial_rows(tmap, t0v, f, statistic, spec, 40))
    cons = tl._Constraints(tmap, costs, spec, statistic, f, rows)
    ref = costs.reference

    def obj(y):
        t = ref * np.exp(y)
        return costs.value(t), costs.gradient(t) * t

    y0 = np.log(t0v / ref)
    t0 = time.perf_counter()
    res = minimize(obj, y0, jac=True, method="SLSQP", constraints=[{"type": "ineq", "fun": cons.fun}],
                   bounds=list(zip(np.log(costs.tightest / ref), np.log(costs.loosest / ref), strict=True)),
                   options={"maxiter": probe})
    return (time.perf_counter() - t0) / max(res.nit, 1) * iterations


def main(samples: int = 100_000) -> None:
    machine = load_machine()
    model = ErrorModel(machine)
    f = machine.tolerances.sigma_fraction
    t0 = time.perf_counter()
    tmap = tl.tool_error_map(model, n=21)
    print(f"{tmap.n_poses} reachable poses of both grids (21 x 21 x 3 each); error maps "
          f"{time.perf_counter() - t0:.2f} s")

    t0 = time.perf_counter()
    tl.sensitivities(model, tmap)
    t_sens = time.perf_counter() - t0
    t_fd = _fd_sensitivity_time(model, tmap)
    print(f"sensitivities (94 tolerances x 24 statistics): exact {t_sens:6.2f} s   finite differences "
          f"(extrapolated) {t_fd:7.1f} s   ratio {t_fd / t_sens:5.0f}x")

    costs = tl.default_costs(model.errors)
    for statistic, spec in SPECS.items():
        label = ", ".join(f"{i} <= {v * 1e6:g} um" if i == "sigma_T" else f"{i} <= {math.degrees(v):g} deg"
                          for i, v in spec.items())
        t0 = time.perf_counter()
        alloc = tl.allocate(tmap, costs, spec, statistic, f)
        t_alloc = time.perf_counter() - t0
        line = (f"allocation, per-pose {statistic} ({label}): {t_alloc:6.2f} s (cost {alloc.cost:.2f}, KKT residual "
                f"{alloc.kkt['residual']:.0e})")
        if statistic != tl.P_KEY:  # the default solver for the percentile is SLSQP itself
            t0 = time.perf_counter()
            ref = tl.allocate(tmap, costs, spec, statistic, f, solver="slsqp")
            t_ref = time.perf_counter() - t0
            line += f"   SLSQP {t_ref:6.2f} s (cost {ref.cost:.2f}) ratio {t_ref / t_alloc:4.1f}x"
            iterations = ref.iterations
        else:
            iterations = alloc.iterations
        with threadpool_limits(limits=1, user_api="blas"):
            t_fd = _fd_slsqp_time(tmap, costs, spec, statistic, f, iterations)
        line += (f"   SLSQP with FD gradients (extrapolated) {t_fd:7.0f} s ratio {t_fd / t_alloc:5.0f}x   "
                 f"target < 10 s: {'ok' if t_alloc < 10 else 'MISSED'}")
        print(line)
        t0 = time.perf_counter()
        design = tl.design_tolerances(model, tmap, costs, spec, statistic, samples=samples)
        d = design.to_dict()
        mc = d["monte_carlo"]
        ok = all(design.monte_carlo["worst"][i] <= s for i, s in spec.items())
        print(f"  Monte Carlo ({samples:,} machines, {time.perf_counter() - t0:.1f} s with the checks): worst pose "
              + ", ".join(f"{k} {v:.4g}" for k, v in mc["worst"].items())
              + f" ({mc['rounds']} tightening round(s), limits x "
              + ", ".join(f"{design.target[i] / spec[i]:.4f}" for i in spec) + f"): {'meets' if ok else 'MISSES'} "
              f"the spec at every pose")
        print(f"  cost {d['cost']:.2f} vs cheapest uniform scaling {d['uniform_cost']:.2f} (scale "
              f"{d['uniform_scale']:.4f}{'' if d['uniform_within_bounds'] else ', outside the bounds'}): "
              f"{d['saving_pct']:.1f} % cheaper; {len(d['binding'])} errors at a bound")


if __name__ == "__main__":
    main(*(int(a) for a in sys.argv[1:]))
