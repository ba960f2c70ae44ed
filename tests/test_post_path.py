"""Path control of the post-processor: deviation of the machine's motion between corrected points
from the intended path, its maximum, and subdivision (hkmu.post.path)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hkmu.calibration.built import draw, nominal
from hkmu.core.screws import slerp
from hkmu.geometry.machine_file import load_machine
from hkmu.post.path import (
    Tolerance,
    block_deviation,
    chord_angle,
    control_path,
    corrected_waypoints,
    joint_motion,
    nominal_motion,
    parts_needed,
    path_deviation,
)

DENSE = np.linspace(0.0, 1.0, 201)
"""Dense sampling of a block, against which the located maximum is checked."""
TOL = Tolerance(point_m=2e-6, axis_rad=math.radians(0.01))
LINE_BEFORE_UM = 50.0
"""The straight five-axis line below deviates by more than this without subdivision (the issue's figure)."""


def cl_axis(psi_deg: float, theta_deg: float) -> np.ndarray:
    """The spindle axis (towards the workpiece) of the orientation ``Rx(psi) Ry(theta)``, spindle -z."""
    p, t = math.radians(psi_deg), math.radians(theta_deg)
    return np.array([-math.sin(t), math.sin(p) * math.cos(t), -math.cos(p) * math.cos(t)])


@pytest.fixture(scope="module")
def machine():
    return load_machine(None)


@pytest.fixture(scope="module")
def built(machine):
    return draw(machine, seed=3)


def dense_deviation(wp, ia, ib, motion, tol=TOL):
    """Largest point (m) and axis (rad) deviation of each block on :data:`DENSE`, by the exact model."""
    s = np.broadcast_to(DENSE, (len(ia), len(DENSE)))
    mo = motion(wp, ia, ib, s)
    ep, ea, _ = path_deviation(mo.point, mo.axis, wp.point[ia], wp.point[ib], wp.axis[ia], wp.axis[ib], s, tol)
    return np.linalg.norm(ep, axis=-1).max(axis=1), chord_angle(ea).max(axis=1)


def tilted_line(built, offset=0.0):
    q = np.array([[-0.05, -0.05, 0.25], [0.05, 0.05, 0.25]])
    a = np.array([cl_axis(-20, -25), cl_axis(20, 25)])
    return corrected_waypoints(built, q, a, offset)


def test_slerp_is_the_unit_great_circle_at_constant_rate():
    a, b = cl_axis(-20, -25), cl_axis(20, 25)
    u = np.linspace(0, 1, 11)
    v, rate = slerp(a, b, u)
    angle = math.acos(float(a @ b))
    np.testing.assert_allclose(np.linalg.norm(v, axis=-1), 1.0, atol=1e-15)
    np.testing.assert_allclose(v[0], a, atol=1e-15)
    np.testing.assert_allclose(v[-1], b, atol=1e-15)
    np.testing.assert_allclose(np.arccos(np.clip(v @ a, -1, 1)), u * angle, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(rate, axis=-1), angle, rtol=1e-12)
    h = 1e-6
    fd = (slerp(a, b, u[1:-1] + h)[0] - slerp(a, b, u[1:-1] - h)[0]) / (2 * h)
    np.testing.assert_allclose(rate[1:-1], fd, atol=1e-8)


def test_the_tilted_line_needs_subdivision_and_gets_within_tolerance_everywhere(built):
    """Without subdivision the joint-space interpolation misses the line by more than 50 um (dense
    sampling of the exact model); after it every dense sample of every block is within tolerance."""
    nom = nominal(built.machine)
    wp, corr = tilted_line(nom)
    assert corr.reachable.all()
    motion = joint_motion(nom, 0.0)
    before_p, _ = dense_deviation(wp, np.array([0]), np.array([1]), motion)
    assert before_p[0] * 1e6 > LINE_BEFORE_UM
    cp = control_path(nom, wp, np.array([0]), np.array([1]), motion, TOL, 0.0)
    assert len(cp.ia) > 1 and not cp.unresolved.any() and not cp.reasons.any()
    np.testing.assert_array_equal(cp.ia[1:], cp.ib[:-1])  # the pieces chain from the start to the end
    assert cp.ia[0] == 0 and cp.ib[-1] == 1
    p, a = dense_deviation(wp, cp.ia, cp.ib, motion)
    assert p.max() <= TOL.point_m * (1 + 1e-6)
    assert a.max() <= TOL.axis_rad * (1 + 1e-6)
    # the inserted points are on the intended segment and the great circle of the axes
    ins = np.arange(2, len(wp))
    d = wp.point[ins] - wp.point[0]
    line = wp.point[1] - wp.point[0]
    np.testing.assert_allclose(np.linalg.norm(np.cross(d, line), axis=-1) / np.linalg.norm(line), 0.0, atol=1e-15)
    normal = np.cross(wp.axis[0], wp.axis[1])
    np.testing.assert_allclose(wp.axis[ins] @ normal, 0.0, atol=1e-14)


def test_the_located_maximum_matches_dense_sampling(built):
    """The block deviation (three samples, a fit, the exact model at the fit's maximum) against the
    largest of 201 samples of the exact model, on blocks of many lengths and tilt changes."""
    rng = np.random.default_rng(4)
    n = 40
    centre = np.column_stack([rng.uniform(-0.05, 0.05, (n, 2)), rng.uniform(0.2, 0.3, n)])
    step = rng.normal(size=(n, 3)) * rng.uniform(0.001, 0.03, (n, 1))
    q = np.concatenate([centre - step / 2, centre + step / 2])
    ang = rng.uniform(-25, 25, (2 * n, 2))
    ang[n:] = ang[:n] + rng.uniform(-8, 8, (n, 2))
    a = np.array([cl_axis(*x) for x in ang])
    wp, corr = corrected_waypoints(built, q, a, 0.05)
    ok = corr.reachable[:n] & corr.reachable[n:]
    assert ok.sum() >= 30
    ia, ib = np.arange(n)[ok], np.arange(n, 2 * n)[ok]
    motion = joint_motion(built, 0.05)
    dev = block_deviation(wp, ia, ib, motion, TOL)
    p, ax = dense_deviation(wp, ia, ib, motion)
    assert (p > TOL.point_m).any()  # the test covers blocks over and under the tolerance
    np.testing.assert_allclose(dev.point_m, p, rtol=0.02)
    np.testing.assert_allclose(dev.axis_rad, ax, rtol=0.02)
    assert np.all(dev.point_m >= p * (1 - 1e-3))  # never below the sampled maximum by more than round-off


@settings(max_examples=15, deadline=None)
@given(psi=st.floats(-25, 25), theta=st.floats(-25, 25), dpsi=st.floats(-10, 10), dtheta=st.floats(-10, 10),
       length=st.floats(0.0, 0.05), tol_um=st.sampled_from([0.5, 2.0, 10.0]))
def test_subdivided_blocks_are_within_tolerance_on_dense_samples(built, psi, theta, dpsi, dtheta, length, tol_um):
    tol = Tolerance(point_m=tol_um * 1e-6, axis_rad=TOL.axis_rad)
    q = np.array([[-length / 2, 0.01, 0.25], [length / 2, -0.01, 0.24]])
    a = np.array([cl_axis(psi, theta), cl_axis(psi + dpsi, theta + dtheta)])
    wp, corr = corrected_waypoints(built, q, a, 0.0)
    motion = joint_motion(built, 0.0)
    cp = control_path(built, wp, np.array([0]), np.array([1]), motion, tol, 0.0)
    assert not cp.unresolved.any()
    p, ax = dense_deviation(wp, cp.ia, cp.ib, motion, tol)
    assert p.max() <= tol.point_m * 1.01
    assert ax.max() <= tol.axis_rad * 1.01


def test_parts_needed_follows_the_square_law():
    assert parts_needed([TOL.point_m * 0.5], [0.0], TOL)[0] == 2  # at least two parts when cut
    assert parts_needed([TOL.point_m * 100], [0.0], TOL)[0] == math.ceil(1.2 * 10)
    assert parts_needed([0.0], [TOL.axis_rad * 25], TOL)[0] == 6


def test_nominal_controller_with_the_nominal_machine_follows_the_cl_exactly(machine):
    """A nominal controller interpolating the CL of a nominal machine moves exactly along it."""
    nom = nominal(machine)
    wp, _ = tilted_line(nom)
    p, a = dense_deviation(wp, np.array([0]), np.array([1]), nominal_motion(nom, 0.0))
    assert p[0] < 1e-10 and a[0] < 1e-10


def test_nominal_controller_on_a_built_machine_is_controlled_too(built):
    wp, _ = tilted_line(built)
    motion = nominal_motion(built, 0.0)
    cp = control_path(built, wp, np.array([0]), np.array([1]), motion, TOL, 0.0)
    p, a = dense_deviation(wp, cp.ia, cp.ib, motion)
    assert p.max() <= TOL.point_m * 1.01 and a.max() <= TOL.axis_rad * 1.01


def test_a_block_with_an_unreachable_sample_is_flagged_with_its_reason_and_not_cut(built):
    """A motion whose middle is unreachable (a stand-in for a joint limit between two reachable
    points): the block is flagged with the sample's reason and where it is, and not cut further."""
    from dataclasses import replace

    wp, _ = tilted_line(built)
    inner = joint_motion(built, 0.0)

    def motion(wp, ia, ib, s):
        mo = inner(wp, ia, ib, s)
        bad = (s > 0.4) & (s < 0.6)
        return replace(mo, reasons=np.where(bad, 4, mo.reasons),
                       reason=["in the middle" if b else r for b, r in zip(bad.ravel(), mo.reason, strict=True)])

    n_before = len(wp)
    cp = control_path(built, wp, np.array([0]), np.array([1]), motion, TOL, 0.0)
    assert cp.reasons[0] == 4 and cp.reason[0] == "in the middle" and cp.at[0] == 0.5
    assert len(wp) == n_before  # nothing inserted into a flagged block
