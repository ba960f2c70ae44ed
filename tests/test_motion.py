"""Motion of built machines: nominal and exact FK, corrected commands, the correction study
(hkmu.calibration.motion)."""

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from conftest import pose_strategy
from hkmu.calibration.built import draw, nominal
from hkmu.calibration.correction_study import correction_study
from hkmu.calibration.motion import (
    REASON_TARGET,
    actuator_jacobian,
    correct,
    forward_kinematics,
    nominal_fk,
    targets_from_cl,
    targets_from_poses,
)
from hkmu.geometry.kinematics import inverse_kinematics
from hkmu.model.errors import ErrorModel
from hkmu.model.exact import exact_pose, terminal_error
from hkmu.model.validation import random_reachable_poses

ROUND_TRIP = 1e-12
"""IK o FK and FK o IK agree to this (m, rad) on the nominal machine (the issue's figure)."""
CORRECTED = 1e-9
"""correct then fk returns the targets to this (m, rad) (the issue's figure)."""


def wide_poses(machine, n, seed=0):
    """Reachable poses over the whole workspace (tilts up to the joint limits)."""
    rng = np.random.default_rng(seed)
    P = np.column_stack([np.radians(rng.uniform(-50, 50, (8 * n, 2))), rng.uniform(-0.1, 0.1, (8 * n, 2)),
                         rng.uniform(0.0, 0.6, 8 * n)])
    return P[inverse_kinematics(machine, P).reachable][:n]


@pytest.mark.parametrize("which", ["reference", "3prs"])
def test_nominal_fk_round_trip(machine, prs3_machine, which):
    m = machine if which == "reference" else prs3_machine
    P = wide_poses(m, 300, seed=1)
    d = inverse_kinematics(m, P).d
    fk = nominal_fk(m, d)
    assert fk.converged.all()
    assert np.abs(fk.pose - P).max() < ROUND_TRIP
    assert np.abs(inverse_kinematics(m, fk.pose).d - d).max() < ROUND_TRIP
    # a warm start from nearby poses lands on the same poses
    warm = nominal_fk(m, d, guess=P + 1e-4)
    assert np.abs(warm.pose - P).max() < ROUND_TRIP and warm.iterations <= 4


@given(pose_strategy(max_tilt_deg=35, z=(0.1, 0.5)))
def test_nominal_fk_is_the_inverse_of_the_ik(pose):
    from hkmu.geometry.kinematics import inverse_kinematics as ik

    m = _machine()
    res = ik(m, pose)
    if not res.reachable:
        return
    fk = nominal_fk(m, res.d)
    assert fk.converged[0] and np.abs(fk.pose[0] - pose).max() < ROUND_TRIP


_M = {}


def _machine():
    if "m" not in _M:
        from hkmu.geometry.machine_file import load_machine

        _M["m"] = load_machine()
    return _M["m"]


def test_commands_without_a_pose_are_flagged(machine):
    """d2 - d1 = 0.3 m would need sin(psi) > 1: no pose; the row is kept and says so."""
    d = np.array([[0.0, 0.3, 0.0, 0.0, 0.0], [0.2, 0.2, 0.2, 0.0, 0.0], [0.2, 0.2, 0.2, 0.12, 0.0]])
    mo = forward_kinematics(nominal(machine), d)
    assert list(mo.reachable) == [False, True, False]
    assert mo.reason[0] == "no nominal pose found for these commands (the links cannot close there)"
    assert np.isnan(mo.p[0]).all() and not mo.converged[0]
    assert "d4 = 0.120000 m outside its stroke" in mo.reason[2] and np.isfinite(mo.p[2]).all()


def test_exact_fk_of_the_nominal_machine_is_the_nominal_pose(machine):
    P = random_reachable_poses(machine, 200, seed=2)
    mo = forward_kinematics(nominal(machine), inverse_kinematics(machine, P).d)
    assert mo.reachable.all() and mo.converged.all()
    assert np.abs(mo.p - P[:, 2:]).max() < ROUND_TRIP and np.abs(mo.error()).max() < ROUND_TRIP
    assert np.abs(mo.angles(False)[:, :2] - P[:, :2]).max() < ROUND_TRIP


def test_exact_fk_is_the_exact_model_at_the_nominal_pose(machine):
    b = draw(machine, 1)
    P = random_reachable_poses(machine, 50, seed=3)
    mo = forward_kinematics(b, inverse_kinematics(machine, P).d)
    te, _ = terminal_error(b.model, P, np.repeat(b.errors[None], len(P), 0))
    err = mo.error()
    assert np.abs(err[:, :3] - te[:, 3:]).max() < 1e-12 and np.abs(err[:, 3:] - te[:, :3]).max() < 1e-12
    assert 10e-6 < np.linalg.norm(err[:, :3], axis=-1).mean() < 1e-3  # a tolerance-sized machine: ~0.1 mm


def test_exact_fk_agrees_with_the_linear_map_to_first_order(machine):
    """Scale one drawn error vector by 1e-2, 1e-1, 1: the disagreement with J delta shrinks 10x per decade."""
    b = draw(machine, 5)
    P = random_reachable_poses(machine, 20, seed=4)
    d = inverse_kinematics(machine, P).d
    J = ErrorModel(machine)(P).J
    w = ErrorModel(machine).twist_weights
    rel = []
    for scale in (1e-2, 1e-1, 1.0):
        e = b.errors * scale
        mo = forward_kinematics(b.with_errors(e), d)
        exact = np.concatenate([mo.error()[:, 3:], mo.error()[:, :3]], axis=-1)  # (omega, dp)
        lin = np.einsum("nij,j->ni", J, e)
        rel.append((np.linalg.norm((exact - lin) * w, axis=-1) / np.linalg.norm(lin * w, axis=-1)).max())
    assert rel[0] < 1e-3
    assert 7 < rel[1] / rel[0] < 13 and 7 < rel[2] / rel[1] < 13


@pytest.mark.parametrize("offset", [0.0, 0.12])
def test_actuator_jacobian_is_the_zero_offset_columns(machine, prs3_machine, offset):
    for m in (machine, prs3_machine):
        P = random_reachable_poses(m, 30, seed=5, max_tilt_deg=20)
        model = ErrorModel(m, tool_offset=offset)
        A = actuator_jacobian(m, P, offset)
        assert np.abs(A - model(P).J[..., model.actuator_columns]).max() < 1e-12


def test_exact_model_does_not_depend_on_the_reference_pose(machine):
    """Paper closure: the displaced machine at commands d + dd is the same whether the exact model is taken at
    the nominal pose of d (actuators moved by dd) or at the nominal pose of d + dd -- what lets ``correct``
    solve at the targets' nominal poses."""
    b = draw(machine, 1)
    P = random_reachable_poses(machine, 30, seed=6)
    d = inverse_kinematics(machine, P).d
    dd = np.random.default_rng(0).normal(size=d.shape) * 1e-3
    a = exact_pose(b.model, P, b.errors, actuators=dd)
    c = exact_pose(b.model, nominal_fk(machine, d + dd).pose, b.errors)
    assert np.abs(a.p - c.p).max() < 1e-12 and np.abs(a.R - c.R).max() < 1e-12


def _corrected_tool(b, corr, targets):
    mo = forward_kinematics(b, corr.d, targets.offset)
    return mo.tool_point(), mo.tool_axis()


@pytest.mark.parametrize("offset", [0.0, 0.15])
def test_correct_then_fk_returns_the_targets(machine, offset):
    b = draw(machine, 1)
    tg = targets_from_poses(machine, random_reachable_poses(machine, 300, seed=7), offset)
    corr = correct(b, tg)
    ok = corr.reachable
    assert ok.mean() > 0.95
    assert (corr.residual_m[ok] < CORRECTED).all() and (corr.axis_residual_rad[ok] < CORRECTED).all()
    point, axis = _corrected_tool(b, corr, tg)
    assert np.abs(point - tg.point).max() < CORRECTED and np.abs(axis - tg.axis).max() < CORRECTED
    # the uncorrected commands miss by about the machine's error
    assert np.abs(corr.d - corr.nominal_d).max() > 1e-5


@given(st.integers(0, 10_000), st.lists(pose_strategy(max_tilt_deg=30, z=(0.15, 0.4)), min_size=1, max_size=6))
def test_correct_is_the_inverse_of_fk(seed, poses):
    """correct o fk = id over random reachable targets and random built machines."""
    m = _machine()
    poses = np.array(poses)
    poses = poses[inverse_kinematics(m, poses).reachable]
    if len(poses) == 0:
        return
    b = draw(m, seed)
    tg = targets_from_poses(m, poses)
    corr = correct(b, tg)
    ok = np.isfinite(corr.d).all(axis=-1)
    assert ok.all()
    point, axis = _corrected_tool(b, corr, tg)
    assert np.abs(point - tg.point).max() < CORRECTED and np.abs(axis - tg.axis).max() < CORRECTED


def test_chunks_concatenate(machine):
    from hkmu.calibration.motion import concatenate

    b = draw(machine, 1)
    P = random_reachable_poses(machine, 30, seed=12)
    d = inverse_kinematics(machine, P).d
    whole, parts = forward_kinematics(b, d), [forward_kinematics(b, d[k:k + 10]) for k in range(0, 30, 10)]
    joined = concatenate(parts)
    assert np.allclose(joined.p, whole.p, atol=1e-14)
    assert joined.reason == whole.reason and joined.offset == whole.offset
    tg = targets_from_poses(machine, P)
    c = concatenate([correct(b, tg.rows(slice(k, k + 15))) for k in (0, 15)])
    assert np.allclose(c.d, correct(b, tg).d, atol=1e-14, rtol=0) and len(c.reason) == 30


def test_joint_and_iterated_corrections_agree(machine):
    b = draw(machine, 2)
    tg = targets_from_poses(machine, random_reachable_poses(machine, 40, seed=8), 0.05)
    a, c = correct(b, tg, method="joint"), correct(b, tg, method="iterate")
    assert np.abs(a.d - c.d).max() < 1e-12


def test_lstsq_closure_correct_then_fk(machine):
    b = draw(machine, 3, closure="lstsq")
    tg = targets_from_poses(machine, random_reachable_poses(machine, 12, seed=9))
    corr = correct(b, tg)
    point, axis = _corrected_tool(b, corr, tg)
    assert np.abs(point - tg.point).max() < CORRECTED and np.abs(axis - tg.axis).max() < CORRECTED
    # the closure matters: the paper closure's commands differ
    other = correct(replace(b, closure="paper"), tg)
    assert np.abs(other.d - corr.d).max() > 1e-7


def test_cl_targets_are_the_pose_targets(machine):
    P = random_reachable_poses(machine, 50, seed=10)
    tg = targets_from_poses(machine, P, 0.1)
    cl = targets_from_cl(machine, tg.point, -tg.axis, 0.1)  # CAM's axis points to the spindle
    assert np.abs(cl.pose - P).max() < 1e-12 and np.abs(cl.axis - tg.axis).max() < 1e-15


def test_cl_targets_for_a_general_spindle_axis(prs3_machine):
    import copy

    from hkmu.geometry.machine_file import machine_from_dict

    raw = copy.deepcopy(prs3_machine.raw)
    raw["platform"]["spindle_axis"] = [0.1, 0.05, -1.0]
    m = machine_from_dict(raw, "<tilted spindle>")
    P = random_reachable_poses(m, 20, seed=11, max_tilt_deg=15)
    tg = targets_from_poses(m, P, 0.05)
    cl = targets_from_cl(m, tg.point, -tg.axis, 0.05)
    assert np.abs(cl.pose - P).max() < 1e-9


def test_unreachable_targets_are_kept_and_flagged(machine):
    P = np.array([[0.0, 0.0, 0.0, 0.0, 0.3], [0.0, 0.0, 0.0, 0.0, 0.58], [0.0, 0.0, 0.099, 0.0, 0.3]])
    tg = targets_from_poses(machine, P)
    up = targets_from_cl(machine, np.array([[0.0, 0.0, 0.3]]), np.array([[0.0, 0.0, -1.0]]))  # tool pointing up
    corr = correct(draw(machine, 1), tg)
    assert corr.reachable[0] and not corr.reachable[1]
    assert "outside its stroke" in corr.reason[1]
    assert len(corr.d) == 3 and np.isfinite(corr.d[1]).all()  # kept, with its commands
    nothing = correct(draw(machine, 1), up)
    assert nothing.reasons[0] & REASON_TARGET and np.isnan(nothing.d[0]).all() and nothing.reason[0]


def test_correction_study(machine):
    study = correction_study(machine, seed=1, n_machines=3, grid=5, poses_per_machine=10)
    s = study.summary()
    for ws in ("orientation", "position"):
        w = s["workspaces"][ws]
        assert w["tool_point_um"]["before"]["mean"] > 20 and w["tool_point_um"]["after"]["max"] < 1e-3
        assert w["tool_axis_deg"]["after"]["max"] < 1e-7
        assert study.before_um[ws].shape == study.grids[ws].shape
    assert s["sample"]["cases"] == 30 and s["sample"]["tool_point_um"]["after"]["max"] < 1e-3
    assert np.array_equal(study.built.errors, draw(machine, 1).errors)
    rows = study.table_rows()
    assert len(rows) == 3 and all(len(r) == len(study.TABLE_HEADER) for r in rows)
