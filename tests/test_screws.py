"""Screw algebra identities (hkmu.core.screws)."""

import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st

from hkmu.core import screws as S

vec = st.tuples(*[st.floats(-2, 2)] * 3).map(np.array)
small_vec = st.tuples(*[st.floats(-1.5, 1.5)] * 3).map(np.array)


def random_transform(rng):
    return S.transform(S.so3_exp(rng.normal(size=3)), rng.normal(size=3))


def test_skew_is_cross_product():
    rng = np.random.default_rng(0)
    w, x = rng.normal(size=(2, 10, 3))
    np.testing.assert_allclose(np.einsum("...ij,...j->...i", S.skew(w), x), np.cross(w, x), atol=1e-15)
    np.testing.assert_allclose(S.unskew(S.skew(w)), w, atol=1e-15)


@given(small_vec)
def test_so3_exp_log_roundtrip(w):
    R = S.so3_exp(w)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(S.so3_log(R), w, atol=1e-9)


def test_so3_log_small_angles_exact():
    w = np.array([1e-9, -2e-9, 3e-10])
    np.testing.assert_allclose(S.so3_log(S.so3_exp(w)), w, rtol=1e-12, atol=0)


@given(st.lists(small_vec, min_size=1, max_size=6), st.sampled_from([1e-12, 1e-7, 1.0]))
def test_batch_last_exp_and_log_are_so3_exp_and_log(ws, scale):
    """The batch-last kernels of the exact model against the batch-first ones, over both sides of
    the small-angle series (theta 1e-8) and with a leading batch axis."""
    w = np.array(ws) * scale  # (N, 3)
    wb = np.stack([w.T, -w.T])  # (2, 3, N)
    R = S.so3_exp_batch_last(wb)  # (2, 3, 3, N)
    assert R.shape == (2, 3, 3, len(w))
    for k, sign in enumerate((1.0, -1.0)):
        np.testing.assert_allclose(np.moveaxis(R[k], -1, 0), S.so3_exp(sign * w), rtol=0, atol=4e-16)
        np.testing.assert_allclose(S.so3_log_batch_last(R[k]).T, S.so3_log(S.so3_exp(sign * w)), rtol=0,
                                   atol=4e-16 * max(1.0, np.abs(w).max()))
    np.testing.assert_allclose(S.so3_log_batch_last(R), wb, rtol=1e-9, atol=1e-9 * scale)


@given(st.lists(st.tuples(small_vec, vec), min_size=1, max_size=6), st.sampled_from([1e-9, 1e-4, 1.0]))
def test_batch_last_screw_motion_is_se3_exp(twists, scale):
    V = np.array([np.concatenate([w * scale, v]) for w, v in twists])  # (N, 6), both sides of theta 1e-6
    R, p = S.se3_exp_batch_last(V.T)
    T = S.se3_exp(V)
    np.testing.assert_allclose(np.moveaxis(R, -1, 0), T[:, :3, :3], rtol=0, atol=4e-16)
    np.testing.assert_allclose(p.T, T[:, :3, 3], rtol=0, atol=1e-15)


def test_batch_last_exp_names_the_shape():
    with pytest.raises(ValueError, match=r"so3_exp_batch_last: expected shape \(\.\.\., 3, N\), got \(4, 3\)"):
        S.so3_exp_batch_last(np.zeros((4, 3)))
    with pytest.raises(ValueError, match=r"se3_exp_batch_last: expected shape \(\.\.\., 6, N\), got \(3, 6\)"):
        S.se3_exp_batch_last(np.zeros((3, 6)))
    with pytest.raises(ValueError, match=r"so3_log_batch_last: expected shape \(\.\.\., 3, 3, N\), got \(3, 3\)"):
        S.so3_log_batch_last(np.eye(3))


def test_rotation_xyz_matches_eq_a3():
    psi, theta, phi = 0.3, -0.5, 0.2
    cps, sps, ct, s_t, cph, sph = np.cos(psi), np.sin(psi), np.cos(theta), np.sin(theta), np.cos(phi), np.sin(phi)
    eq_a3 = np.array([
        [cph * ct, -sph * ct, s_t],
        [sph * cps + cph * s_t * sps, -sph * s_t * sps + cph * cps, -sps * ct],
        [sph * sps - cph * s_t * cps, sph * s_t * cps + cph * sps, ct * cps],
    ])
    np.testing.assert_allclose(S.rotation_xyz(psi, theta, phi), eq_a3, atol=1e-15)
    np.testing.assert_allclose(S.angles_xyz(eq_a3), [psi, theta, phi], atol=1e-14)


def test_adjoint_is_a_homomorphism():
    rng = np.random.default_rng(1)
    T1, T2 = random_transform(rng), random_transform(rng)
    np.testing.assert_allclose(S.adjoint(T1 @ T2), S.adjoint(T1) @ S.adjoint(T2), atol=1e-12)
    np.testing.assert_allclose(S.adjoint(S.transform_inverse(T1)), np.linalg.inv(S.adjoint(T1)), atol=1e-12)


def test_reciprocal_product_is_frame_invariant():
    rng = np.random.default_rng(2)
    T = random_transform(rng)
    V, F = rng.normal(size=(2, 6))
    lhs = S.reciprocal_product(S.adjoint_wrench(T) @ F, S.adjoint(T) @ V)
    assert lhs == pytest.approx(S.reciprocal_product(F, V), rel=1e-12)


def test_force_is_reciprocal_to_rotation_about_intersecting_axis():
    rng = np.random.default_rng(3)
    p, f, s = rng.normal(size=(3, 3))
    F = S.force_wrench(f / np.linalg.norm(f), p)
    V = S.revolute_twist(s / np.linalg.norm(s), p)  # axis through the same point
    assert abs(S.reciprocal_product(F, V)) < 1e-14
    couple = S.couple_wrench(np.cross(f, s))
    assert abs(S.reciprocal_product(couple, S.revolute_twist(f, p))) < 1e-14
    assert abs(S.reciprocal_product(couple, S.prismatic_twist(s))) < 1e-14


def test_shift_twist_is_velocity_of_point():
    rng = np.random.default_rng(4)
    V, r = rng.normal(size=6), rng.normal(size=3)
    # velocity of point r of a body with twist V about the origin: v + w x r
    np.testing.assert_allclose(S.shift_twist(V, r)[3:], V[3:] + np.cross(V[:3], r))
    # the same through the adjoint of a pure translation to r
    T = S.transform(np.eye(3), r)
    np.testing.assert_allclose(S.shift_twist(V, r), S.adjoint(S.transform_inverse(T)) @ V, atol=1e-14)


def test_paper_order_roundtrip():
    V = np.arange(6.0)
    np.testing.assert_array_equal(S.to_paper_order(V), [3, 4, 5, 0, 1, 2])
    np.testing.assert_array_equal(S.from_paper_order(S.to_paper_order(V)), V)


def test_validators_name_the_shape():
    with pytest.raises(ValueError, match=r"twist: expected shape \(\.\.\., 6\), got \(5,\)"):
        S.check_twist(np.zeros(5))
    with pytest.raises(ValueError, match=r"expected shape \(\.\.\., 3, 3\)"):
        S.check_rotation(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="not a rotation matrix"):
        S.check_rotation(np.diag([1.0, 1.0, -1.0]))


unit_vec = vec.filter(lambda v: np.linalg.norm(v) > 0.1).map(lambda v: v / np.linalg.norm(v))
angle = st.floats(-3.0, 3.0)


@given(unit_vec, unit_vec, angle)
def test_angle_about_recovers_the_rotation_that_made_y(a, x, t):
    x = x - (x @ a) * a
    assume(np.linalg.norm(x) > 0.1)
    y = S.so3_exp(a * t) @ x
    np.testing.assert_allclose(S.angle_about(a, x[:, None], y[:, None]), [t], atol=1e-12)


@given(unit_vec, unit_vec, unit_vec, angle, angle)
def test_two_axis_angles_solve_subproblem_two(a1, a2, u0, t1, t2):
    """Both branches carry u0 onto u; the one of the drawn angles' gamma sign is those angles."""
    assume(np.linalg.norm(np.cross(a1, a2)) > 0.2)
    u = S.so3_exp(a1 * t1) @ S.so3_exp(a2 * t2) @ u0
    c = S.so3_exp(a2 * t2) @ u0
    gamma = c @ np.cross(a1, a2)
    assume(abs(gamma) > 1e-3)  # where the two branches meet, the angles are ill-conditioned
    for branch in (1.0, -1.0):
        s1, s2 = S.two_axis_angles(a1, a2, u0, u[:, None], branch)
        np.testing.assert_allclose(S.so3_exp(a1 * s1[0]) @ S.so3_exp(a2 * s2[0]) @ u0, u, atol=1e-9)
    s1, s2 = S.two_axis_angles(a1, a2, u0, u[:, None], gamma)
    wrap = lambda d: (d + np.pi) % (2 * np.pi) - np.pi  # noqa: E731
    np.testing.assert_allclose(wrap(np.array([s1[0] - t1, s2[0] - t2])), 0.0, atol=1e-7)


def test_two_axis_angles_are_nan_where_no_rotation_reaches():
    """``e_y`` turned about ``e_y`` stays ``e_y``, and turned then about ``e_x`` stays in the y-z plane:
    ``e_x`` is out of reach."""
    ex, ey = np.eye(3)[0], np.eye(3)[1]
    t1, t2 = S.two_axis_angles(ex, ey, ey, ex[:, None], 1.0)
    assert np.isnan(t1).all() and np.isnan(t2).all()


GAMMA_SMALL_TOL = 1e-15
"""Largest miss of u by the angles found where the two branches nearly meet (gamma = 1e-6): round-off.
The forms that cancel there missed by 1.5e-10 (gamma^2 from |u0|^2 - alpha^2 - ...) and by 3e-11
(the angle from x . y - (a . x)(a . y))."""


@given(angle)
def test_two_axis_angles_keep_their_digits_where_the_branches_nearly_meet(t1):
    """About e_x then e_y, e_z carried to a middle vector whose component along e_x x e_y is 1e-6."""
    ex, ey, ez = np.eye(3)
    c = S.so3_exp(ey * np.arccos(1e-6)) @ ez
    u = S.so3_exp(ex * t1) @ c
    s1, s2 = S.two_axis_angles(ex, ey, ez, u[:, None], 1.0)
    np.testing.assert_allclose(S.so3_exp(ex * s1[0]) @ S.so3_exp(ey * s2[0]) @ ez, u, rtol=0, atol=GAMMA_SMALL_TOL)
