"""The linear error model against the exact nonlinear model (hkmu.model.exact, hkmu.model.validation)."""

from itertools import pairwise

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from conftest import pose_strategy
from hkmu.geometry.machine_file import load_machine
from hkmu.model.errors import ErrorModel
from hkmu.model.validation import random_reachable_poses, terminal_error, tolerance_check, validate

_M = {}


def model():
    if "m" not in _M:
        _M["m"] = ErrorModel(load_machine())
    return _M["m"]


def test_first_order_agreement_for_every_error():
    poses = random_reachable_poses(model().machine, 4, seed=11)
    out = validate(model(), poses)
    rel = out["max_rel_disagreement"]
    assert out["max_closure_residual"] < 1e-13
    assert rel[0] < 1e-3
    for a, b in pairwise(rel):
        assert 8.0 < b / a < 12.0  # shrinks linearly: about 10x per decade
    assert len(out["per_error"]) == 94
    # errors without first-order effect have (at most) a second-order one
    for name, eff in out["no_first_order_effect"].items():
        assert eff[-1] < 1e-2, name


@given(st.integers(0, 93), pose_strategy(max_tilt_deg=30), st.sampled_from([-1.0, 1.0]))
def test_linear_model_is_the_derivative_of_the_exact_one(k, pose, sign):
    m = model()
    J = m(pose).J[:, k]
    size = 1e-6 * sign
    delta = np.zeros((2, 94))
    delta[0, k], delta[1, k] = size, 10 * size
    exact, residual = terminal_error(m, pose, delta)
    assert residual.max() < 1e-13
    L = m.couple_length
    w = np.array([L, L, L, 1, 1, 1])
    scale = np.linalg.norm(J * w)
    if scale < 1e-9:
        assert np.linalg.norm(exact[0] * w) < 1e-9 * abs(size)  # no first-order effect
        return
    e1 = np.linalg.norm((exact[0] - J * size) * w) / (scale * abs(size))
    e10 = np.linalg.norm((exact[1] - J * 10 * size) * w) / (scale * 10 * abs(size))
    assert e1 < 1e-3
    assert e10 == pytest.approx(10 * e1, rel=0.15, abs=1e-9)


def test_tolerance_sized_errors_below_one_percent():
    out = tolerance_check(model(), random_reachable_poses(model().machine, 4, seed=12), samples_per_pose=8)
    assert out["max_rel_single"] < 0.01
    assert out["max_rel_combined"] < 0.01


def test_exact_model_without_errors_is_the_nominal_machine():
    poses = random_reachable_poses(model().machine, 5, seed=13)
    exact, residual = terminal_error(model(), poses, np.zeros((5, 94)))
    assert np.abs(exact).max() < 1e-14 and residual.max() < 1e-14


def test_lstsq_closure_has_its_exact_counterpart():
    """All five constraint wrenches resolved by weighted least squares: linear and exact agree to first order."""
    model = ErrorModel(load_machine(), "lstsq")
    poses = random_reachable_poses(model.machine, 3, seed=14)
    exact, residual = terminal_error(model, poses, np.zeros((3, 94)))
    assert np.abs(exact).max() < 1e-14 and residual.max() < 1e-14
    out = validate(model, poses)
    rel = out["max_rel_disagreement"]
    assert out["max_closure_residual"] < 1e-13 and rel[0] < 1e-3
    assert 8.0 < rel[1] / rel[0] < 12.0 and 8.0 < rel[2] / rel[1] < 12.0
    # the two closures differ for an error that strains the head (limb 1's A1 moved along x)
    k = model.names.index("dx_1_1")
    delta = np.zeros((1, 94))
    delta[0, k] = 1e-5
    a, _ = terminal_error(model, poses[:1], delta)
    b, _ = terminal_error(ErrorModel(model.machine), poses[:1], delta)
    assert np.linalg.norm(a - b) > 0.1 * np.linalg.norm(b)


def test_lstsq_closure_stops_at_round_off(monkeypatch):
    """Gauss-Newton of the lstsq closure stops once its steps are round-off: a handful of steps for
    tolerance-sized errors (waiting for every step to fall below 1e-15 took up to 17), and the
    pose it stops at is the one a further step would not move."""
    import hkmu.model.exact as V

    model = ErrorModel(load_machine(), "lstsq")
    poses = random_reachable_poses(model.machine, 200, seed=15)
    delta = np.random.default_rng(16).normal(size=(200, 94)) * model.sigmas
    steps = []
    step = V._lstsq_step
    monkeypatch.setattr(V, "_lstsq_step", lambda blocks: steps.append(blocks[0][1].shape[-1]) or step(blocks))
    ex = V.exact_pose(model, poses, delta)
    assert len(steps) <= 7 and ex.residual.max() < 1e-15
    again = V.exact_pose(model, poses, delta, tol=0.0)  # every row to max_iter steps
    assert np.abs(again.p - ex.p).max() < 2e-15 and np.abs(again.R - ex.R).max() < 2e-14


def test_first_order_agreement_for_a_3prs_head(prs3_machine):
    """The exact model and the linear one agree for another machine of the class too."""
    model = ErrorModel(prs3_machine)
    out = validate(model, random_reachable_poses(prs3_machine, 3, seed=1, max_tilt_deg=20))
    rel = out["max_rel_disagreement"]
    assert out["max_closure_residual"] < 1e-13 and rel[0] < 1e-3
    assert 8.0 < rel[1] / rel[0] < 12.0 and 8.0 < rel[2] / rel[1] < 12.0
