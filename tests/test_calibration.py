"""Calibration of built machines (hkmu.calibration.fit): the estimator against what it predicts."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from hkmu.calibration.fit import (
    Campaign,
    actual_platform,
    build_problem,
    calibrate,
    frame_from_twist,
    measurement_jacobian,
    nominal_state,
    predict,
    register_points,
    study_poses,
)
from hkmu.calibration.fit_many import fit_many, simulate_values, with_values
from hkmu.calibration.identifiability import identifiability, posterior_covariance
from hkmu.core.screws import so3_log
from hkmu.geometry.kinematics import inverse_kinematics
from hkmu.geometry.machine_file import load_machine
from hkmu.model.errors import ErrorModel
from hkmu.model.validation import random_reachable_poses

NOISE_M = 5e-6
NOISE_RAD = 1e-5
OFFSETS = (0.0, 0.1)

_CACHE = {}


def setup():
    if not _CACHE:
        m = load_machine()
        model0 = ErrorModel(m, tool_offset=0.0)
        d = inverse_kinematics(m, random_reachable_poses(m, 40, seed=5)).d
        _CACHE.update(machine=m, model0=model0, d=d, sig=model0.sigmas)
    return _CACHE


def template(kind="point", n_commands=40, offsets=OFFSETS):
    s = setup()
    d = s["d"][:n_commands]
    offs = offsets if kind != "pose" else (0.0,)
    dd = np.repeat(d, len(offs), axis=0)
    N = len(dd)
    pivot = np.tile([0.02, -0.03, 0.0], (N, 1)) if kind == "distance" else np.full((N, 3), np.nan)
    return Campaign(d=dd, kind=np.array([kind] * N), offset=np.tile(offs, len(d)), pivot=pivot,
                    values=np.zeros((N, 6)), sigma_m=np.full(N, NOISE_M), sigma_rad=np.full(N, NOISE_RAD))


def measured(camp, theta, seed=None, T=None):
    s = setup()
    state = nominal_state(s["model0"], camp.d)
    rng = None if seed is None else np.random.default_rng(seed)
    return with_values(camp, simulate_values(s["model0"], state, camp, theta, rng, T))


def drawn(seed, n=1):
    s = setup()
    return np.random.default_rng(seed).normal(size=(n, len(s["sig"]))) * s["sig"]


def test_machines_platform_solves_each_command_once_and_equals_the_row_by_row_solve(monkeypatch):
    """Rows sharing a command (two offsets here) get the platform solved once per machine; the frames
    are those of solving every row of every machine on its own."""
    import hkmu.calibration.fit_many as cal
    from hkmu.calibration.fit_many import machines_platform

    s = setup()
    camp = template("point", n_commands=5)
    state = nominal_state(s["model0"], camp.d)
    thetas = drawn(8, n=3)
    solved = []
    monkeypatch.setattr(cal, "actual_platform",
                        lambda m0, st, th: solved.append(len(th)) or actual_platform(m0, st, th))
    R, p = machines_platform(s["model0"], state, camp.d, thetas)
    monkeypatch.undo()
    assert solved == [3 * 5] and camp.n_rows == 2 * 5
    N = camp.n_rows
    for m, theta in enumerate(thetas):
        R1, p1 = actual_platform(s["model0"], state, np.tile(theta, (N, 1)))
        np.testing.assert_allclose(R[m * N:(m + 1) * N], R1, rtol=0, atol=1e-14)
        np.testing.assert_allclose(p[m * N:(m + 1) * N], p1, rtol=0, atol=1e-14)
    assert not np.allclose(R[:N], R[N:2 * N])  # different machines, different frames


@pytest.mark.parametrize("kind", ["point", "pose", "distance"])
def test_measurement_jacobian_is_the_derivative_of_the_exact_predictions(kind):
    s = setup()
    camp = template(kind, n_commands=6)
    state = nominal_state(s["model0"], camp.d)
    H, _ = measurement_jacobian(camp, state, s["machine"].spindle_axis)
    h = 1e-7
    cols = [0, 20, 40, 60, 75, 85, 90, 93]
    fd = []
    for k in cols:
        th = np.zeros(len(s["sig"]))
        th[k] = h
        R, p = actual_platform(s["model0"], state, th)
        R0, p0 = actual_platform(s["model0"], state, np.zeros_like(th))
        diff = predict(camp, R, p, s["machine"].spindle_axis) - predict(camp, R0, p0, s["machine"].spindle_axis)
        fd.append(diff[camp.mask] / h)
    fd = np.array(fd).T
    scale = np.abs(H[:, cols]).max()
    assert np.abs(fd - H[:, cols]).max() < 1e-5 * scale


@given(st.lists(st.floats(-1, 1), min_size=3, max_size=3), st.lists(st.floats(-2, 2), min_size=3, max_size=3))
def test_point_registration_recovers_a_transform(w, t):
    pts = np.random.default_rng(0).normal(size=(10, 3)) * 0.1
    T = frame_from_twist(np.array(w + t), np.eye(4))
    assert np.allclose(register_points(pts, pts @ T[:3, :3].T + T[:3, 3]), T, atol=1e-10)


def test_noise_free_data_recover_the_base_parameters_exactly():
    """A machine whose errors are only base parameters: the exact model fits it exactly."""
    s = setup()
    camp = template()
    problem = build_problem(s["model0"], camp, frame=False, prior=False)
    base = identifiability(problem.A).base
    theta = np.zeros(len(s["sig"]))
    theta[base] = drawn(1)[0, base]
    cal = calibrate(s["machine"], measured(camp, theta), prior="none")
    assert np.abs(cal.theta - theta).max() < 1e-9
    assert cal.residual_rms["after"]["point"]["m"] < 1e-11


def test_errors_the_data_cannot_see_stay_at_the_prior():
    s = setup()
    cal = calibrate(s["machine"], measured(template(), drawn(2)[0]))
    none = cal.identifiability.status == "none"
    assert none.sum() >= 10
    assert np.abs(cal.theta[none] / s["sig"][none]).max() < 1e-6
    assert np.allclose(cal.std[none], s["sig"][none], rtol=1e-6)
    seen = ~none  # the data reduce the spread of every error they see
    assert np.all(cal.std[seen] < s["sig"][seen])


def test_batched_gauss_newton_reaches_the_least_squares_estimate():
    s = setup()
    camp = template()
    theta = drawn(3)
    noisy = measured(camp, theta[0], seed=4)
    cal = calibrate(s["machine"], noisy)
    problem = build_problem(s["model0"], camp, frame=False, prior=True)
    est, converged, _ = fit_many(problem, noisy.values[None])
    assert converged.all()
    assert np.abs((est[0] - cal.theta) / s["sig"]).max() < 1e-7


def test_a_machines_estimate_does_not_depend_on_its_batch(monkeypatch):
    """fit_many stops each machine on its own step: the batch gives each machine's fit alone (to
    round-off, far below ``tol``), and evaluates each machine only as often as its own fit needs."""
    import hkmu.calibration.fit_many as calibration

    s = setup()
    camp = template()
    state = nominal_state(s["model0"], camp.d)
    problem = build_problem(s["model0"], camp, frame=False, prior=True, state=state)
    thetas = drawn(11, n=4) * np.array([[0.1], [1.0], [3.0], [10.0]])  # from near-linear to far
    values = simulate_values(s["model0"], state, camp, thetas, np.random.default_rng(12))
    alone = [fit_many(problem, values[k:k + 1]) for k in range(4)]
    evaluated = []
    exact = calibration.machines_platform
    monkeypatch.setattr(calibration, "machines_platform", lambda m, st, d, th: evaluated.append(len(th))
                        or exact(m, st, d, th))
    est, converged, iterations = fit_many(problem, values)
    assert converged.all() and iterations == max(a[2] for a in alone)
    assert len({a[2] for a in alone}) > 1  # the machines need different numbers of iterations
    assert sum(evaluated) == sum(a[2] - 1 for a in alone)  # the first step starts from the nominal state
    for k, (e, c, _) in enumerate(alone):
        assert c.all() and np.abs((e[0] - est[k]) / s["sig"]).max() < 1e-10


def test_posterior_matches_the_scatter_over_machines_and_campaigns():
    """Machines drawn from the prior, each measured with fresh noise: the covariance of the
    estimation error is the posterior (checked on its trace and on the predicted tool error)."""
    s = setup()
    camp = template()
    state = nominal_state(s["model0"], camp.d)
    problem = build_problem(s["model0"], camp, frame=False, prior=True, state=state)
    thetas = drawn(5, n=60)
    values = simulate_values(s["model0"], state, camp, thetas, np.random.default_rng(6))
    est, converged, _ = fit_many(problem, values)
    assert converged.all()
    E = (est - thetas) / s["sig"]
    P = posterior_covariance(problem.A, True)
    assert np.trace(E.T @ E / len(E)) == pytest.approx(np.trace(P), rel=0.2)
    model = ErrorModel(s["machine"])
    poses = study_poses(s["machine"], 5)
    J = model(poses).J[:, 3:, :] * s["sig"]
    empirical = np.mean(np.sum((J @ E.T) ** 2, axis=1))
    predicted = np.trace(np.einsum("pin,pim->nm", J, J) / len(poses) @ P)
    assert empirical == pytest.approx(predicted, rel=0.2)


def test_calibration_and_prediction_meet_what_the_posterior_says():
    s = setup()
    theta = drawn(7)[0]
    cal = calibrate(s["machine"], measured(template(), theta, seed=8))
    assert cal.converged and cal.outliers == []
    assert cal.noise_factor == pytest.approx(1.0, abs=0.25)
    model = ErrorModel(s["machine"])
    J = model(study_poses(s["machine"], 7)).J
    after = np.sqrt(np.mean(np.sum((J[:, 3:] @ (cal.theta - theta)) ** 2, axis=-1)))
    population = np.sqrt(np.mean(np.sum((J[:, 3:] * s["sig"]) ** 2, axis=(-1, -2))))  # RMS over machines
    assert after < 0.1 * population
    assert 0.5 < after / cal.predicted_rms_m < 2.0


def test_unknown_frame_is_recovered():
    s = setup()
    T = frame_from_twist(np.array([0.1, -0.2, 0.4, 1.5, -0.4, 0.8]), np.eye(4))
    camp = template()
    probe = calibrate(s["machine"], measured(camp, np.zeros(len(s["sig"])), T=T), frame="unknown")
    absorbed = set(probe.absorbed_by_frame)
    assert {"dx_4_1", "dy_4_1", "dz_4_1", "dw_4_1", "dw_4_2"} <= absorbed
    assert all(n.split("_")[1] == "4" for n in absorbed)  # only the serial module's errors
    theta = drawn(9)[0]
    theta[[s["model0"].names.index(n) for n in absorbed]] = 0.0  # what the frame cannot tell apart
    cal = calibrate(s["machine"], measured(camp, theta, seed=10, T=T), frame="unknown")
    assert np.linalg.norm(so3_log(cal.frame[:3, :3] @ T[:3, :3].T)) < 1e-4
    assert np.linalg.norm(cal.frame[:3, 3] - T[:3, 3]) < 5e-5
    assert cal.residual_rms["after"]["point"]["m"] < 2.5 * NOISE_M


def test_robust_loss_finds_an_outlier_and_ignores_it():
    s = setup()
    camp = template()
    theta = drawn(11)[0]
    clean = measured(camp, theta, seed=12)
    dirty = with_values(camp, clean.values[None].copy())
    dirty.values[17, :3] += [3e-4, -2e-4, 1e-4]
    robust = calibrate(s["machine"], dirty, loss="soft_l1")
    assert robust.outliers == ["row 18"]
    linear = calibrate(s["machine"], dirty)
    reference = calibrate(s["machine"], clean)
    assert np.linalg.norm(robust.theta - reference.theta) < 0.3 * np.linalg.norm(linear.theta - reference.theta)


def test_no_degrees_of_freedom_left_is_reported():
    s = setup()
    camp = template("pose", n_commands=3)  # 18 equations
    cal = calibrate(s["machine"], measured(camp, drawn(13)[0], seed=14), prior="none")
    assert cal.identifiability.rank == 18
    assert cal.noise_factor is None and cal.dof == pytest.approx(0.0)


def test_holdout_predicts_at_the_noise_level():
    s = setup()
    cal = calibrate(s["machine"], measured(template(), drawn(15)[0], seed=16), holdout=0.25)
    assert cal.n_rows == 60
    assert cal.holdout_rms["point"]["m"] < 3 * np.sqrt(3) * NOISE_M


@pytest.mark.parametrize("kind", ["point", "pose"])
def test_frame_jacobian_is_the_derivative_of_the_predictions(kind):
    s = setup()
    camp = template(kind, n_commands=6)
    state = nominal_state(s["model0"], camp.d)
    T0 = frame_from_twist(np.array([0.3, -0.2, 0.5, 1.0, 0.4, -0.7]), np.eye(4))
    _, F = measurement_jacobian(camp, state, s["machine"].spindle_axis, T0)
    y0 = predict(camp, state.R, state.p, s["machine"].spindle_axis, T0)
    h = 1e-7
    for k in range(6):
        xi = np.zeros(6)
        xi[k] = h
        y1 = predict(camp, state.R, state.p, s["machine"].spindle_axis, frame_from_twist(xi, T0))
        assert np.abs((y1 - y0)[camp.mask] / h - F[:, k]).max() < 1e-5


def test_implausible_measurements_are_refused_before_the_nonlinear_fit(monkeypatch):
    """Positions in mm read as m: the linearised fit already needs errors of about 1e6 tolerances,
    so refuse_beyond stops the calibration before any exact evaluation of the fit; plausible data
    (and a robust loss, which may discount gross outliers) pass."""
    import hkmu.calibration.fit as calibration

    s = setup()
    good = measured(template(), drawn(13)[0], seed=14)
    bad = with_values(good, good.values[None] * 1000.0)
    fits = []
    monkeypatch.setattr(calibration, "fit", lambda *a, **k: fits.append(1) or pytest.fail("fitted"))
    with pytest.raises(calibration.ImplausibleMeasurements) as info:
        calibrate(s["machine"], bad, refuse_beyond=1e4)
    assert info.value.multiple > 1e4 and info.value.name in {e.name for e in s["model0"].errors}
    assert not fits
    monkeypatch.undo()
    assert calibrate(s["machine"], good, refuse_beyond=1e4).converged
