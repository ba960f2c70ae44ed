"""Benchmark: one calibration from 100 commands x 2 point targets (target < 5 s).

Prints the time of ``hkmu.calibration.fit.calibrate`` (exact model, the linear error map chained
with the measurement model as the Jacobian) and the ratio against a baseline run in the same
process: the same fit with a finite-difference Jacobian of the exact model (one exact
evaluation per error per Jacobian).  By default one finite-difference Jacobian is timed and the
baseline is that time per Jacobian the fast fit evaluated, plus the fast fit's own time; with
``--full`` the whole finite-difference fit runs (about 3 minutes).
Run: ``python benchmarks/bench_calibration.py [--full]``.
"""

import time

import numpy as np
from scipy.optimize import least_squares
from threadpoolctl import threadpool_limits

from hkmu.calibration.fit import build_problem, calibrate, nominal_state
from hkmu.calibration.fit_many import simulate_values, with_values
from hkmu.calibration.planning import command_campaign
from hkmu.geometry.kinematics import inverse_kinematics
from hkmu.geometry.machine_file import load_machine
from hkmu.model.errors import ErrorModel
from hkmu.model.validation import random_reachable_poses

TARGET_S = 5.0


def setup(n_commands: int = 100):
    machine = load_machine()
    model0 = ErrorModel(machine, tool_offset=0.0)
    d = inverse_kinematics(machine, random_reachable_poses(machine, n_commands, seed=21)).d
    template = command_campaign(d, "point", (0.0, 0.1))
    theta = np.random.default_rng(22).normal(size=len(model0.errors)) * model0.sigmas
    values = simulate_values(model0, nominal_state(model0, template.d), template, theta, np.random.default_rng(23))
    return machine, model0, with_values(template, values), theta


def finite_difference_fit(model0, campaign):
    problem = build_problem(model0, campaign, frame=False, prior=True)
    return least_squares(problem.residuals, np.zeros(problem.layout.size), jac="2-point", method="trf",
                         ftol=1e-12, xtol=1e-12, gtol=1e-12, max_nfev=60)


def one_finite_difference_jacobian(model0, campaign) -> float:
    """Seconds for one 2-point finite-difference Jacobian of the exact residuals."""
    from scipy.optimize._numdiff import approx_derivative

    problem = build_problem(model0, campaign, frame=False, prior=True)
    x = np.zeros(problem.layout.size)
    t0 = time.perf_counter()
    approx_derivative(problem.residuals, x, method="2-point")
    return time.perf_counter() - t0


def main(full: bool = False) -> dict:
    machine, model0, campaign, theta = setup()
    calibrate(machine, campaign.subset(np.arange(20)))  # warm caches and imports
    t0 = time.perf_counter()
    cal = calibrate(machine, campaign)
    fast = time.perf_counter() - t0
    with threadpool_limits(1):
        if full:
            t0 = time.perf_counter()
            ref = finite_difference_fit(model0, campaign)
            slow = time.perf_counter() - t0
            agree = np.abs(ref.x - cal.theta / model0.sigmas).max()
            note = f"full finite-difference fit, estimates agree to {agree:.1e} prior sigma"
        else:
            slow = fast + cal.iterations * one_finite_difference_jacobian(model0, campaign)
            note = f"{cal.iterations} finite-difference Jacobians (one timed) + the fit"
    print(f"calibrate, 100 commands x 2 targets: {fast:.2f} s (target {TARGET_S:g} s); baseline {slow:.2f} s "
          f"({note}); speed-up {slow / fast:.1f}x")
    return {"figure": "calibration, 100 commands x 2 targets (s)", "value": fast, "baseline": slow,
            "ratio": slow / fast, "target": TARGET_S, "ok": fast < TARGET_S}


if __name__ == "__main__":
    import sys

    main(full="--full" in sys.argv[1:])
