"""Kinematics: parasitic motion, IK, FK, reachability (hkmu.geometry.kinematics)."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from conftest import pose_strategy
from hkmu import paper
from hkmu.geometry import kinematics as K

TYPICAL = np.array([np.radians(paper.TYPICAL_POSE["psi_deg"]), np.radians(paper.TYPICAL_POSE["theta_deg"]),
                    paper.TYPICAL_POSE["x_m"], paper.TYPICAL_POSE["y_m"], paper.TYPICAL_POSE["z_m"]])


@given(st.floats(-0.8, 0.8), st.floats(-0.9, 0.9), st.floats(-0.75, -0.35))
def test_closed_form_parasitic_matches_loop_closure(psi, theta, z):
    _, p_cf, phi_cf, _ = K.platform_pose(K_machine(), z, psi, theta, "closed_form")
    _, p_num, phi_num, ok = K.platform_pose(K_machine(), z, psi, theta, "numerical")
    assert ok
    np.testing.assert_allclose(p_num, p_cf, atol=1e-9)
    assert abs(phi_num - phi_cf) < 1e-9


_M = {}


def K_machine():
    if "m" not in _M:
        from hkmu.geometry.machine_file import load_machine

        _M["m"] = load_machine()
    return _M["m"]


def test_parasitic_satisfies_every_limb_constraint(machine):
    rng = np.random.default_rng(5)
    psi, theta = rng.uniform(-0.7, 0.7, (2, 200))
    z = rng.uniform(-0.75, -0.35, 200)
    for method in ("closed_form", "numerical"):
        R, p, _, _ = K.platform_pose(machine, z, psi, theta, method)
        res = K.constraint_residuals(machine, R, p)
        assert res.shape == (200, 5)  # 3 plane constraints + 2 U constraints
        assert np.abs(res).max() < 1e-12


def test_eq_a5_sign_from_limb_3(machine):
    """B3 stays in the plane y = 0 of limb 3's R joint only with y = -r_b sin(psi) sin(theta)."""
    psi, theta = 0.3, 0.5
    R, p, _, _ = K.platform_pose(machine, -0.5, psi, theta)
    B3 = p + R @ machine.limbs[2].platform_point
    assert abs(B3[1]) < 1e-15
    assert p[1] == pytest.approx(-machine.reference_dimensions()["r_b"] * np.sin(psi) * np.sin(theta))


def test_parasitic_of_a_3prs_head_closes(prs3_machine):
    rng = np.random.default_rng(6)
    psi, theta = rng.uniform(-0.3, 0.3, (2, 50))
    R, p, phi, ok = K.platform_pose(prs3_machine, -0.5, psi, theta)
    assert ok.all()
    assert np.abs(K.constraint_residuals(prs3_machine, R, p)).max() < 1e-12
    assert np.abs(phi).max() > 1e-6  # a 3-PRS head does have parasitic phi


@given(pose_strategy())
def test_closed_form_ik_matches_general_vector_loop(pose):
    m = K_machine()
    d_general = K.inverse_kinematics(m, pose, method="numerical").d
    d_closed = K.inverse_kinematics_closed_form(m, pose)
    np.testing.assert_allclose(d_general, d_closed, atol=1e-9)


def test_printed_eq2_is_not_consistent_with_eq_a5(machine):
    """Finding: Eq (2) as printed (signs of r_b s(psi)s(theta), r_b s(theta)c(psi)) misses the loop."""
    psi, theta, x0, y0, z0 = TYPICAL
    dims = machine.reference_dimensions()
    r_a, r_b, a = dims["r_a"], dims["r_b"], dims["a"]
    sp, cp, s_t, ct = np.sin(psi), np.cos(psi), np.sin(theta), np.cos(theta)
    h1 = np.hypot(-r_b * sp * s_t + r_a - r_b * cp, paper.BASE_HEIGHT_M - z0 - r_b * sp)
    c1 = (paper.BASE_HEIGHT_M - z0 - r_b * sp) / h1
    d1_printed = h1 * c1 - np.sqrt((h1 * c1) ** 2 + a**2 - h1**2)
    h3 = np.hypot(-r_a + r_b * ct, paper.BASE_HEIGHT_M - z0 - r_b * s_t * cp)
    c3 = (paper.BASE_HEIGHT_M - z0 - r_b * s_t * cp) / h3
    d3_printed = h3 * c3 - np.sqrt((h3 * c3) ** 2 + a**2 - h3**2)
    d = K.inverse_kinematics(machine, TYPICAL).d
    assert abs(d1_printed - d[0]) > 1e-3 and abs(d3_printed - d[2]) > 1e-2


def test_eq1_serial_part(machine):
    psi, theta, x0, y0, z0 = TYPICAL
    d = K.inverse_kinematics(machine, TYPICAL).d
    r_b = machine.reference_dimensions()["r_b"]
    assert d[3] == pytest.approx(y0 + r_b * np.sin(theta) * np.sin(psi), abs=1e-15)  # d4
    assert d[4] == pytest.approx(x0, abs=1e-15)  # d5


def test_typical_pose_is_reachable(machine):
    res = K.inverse_kinematics(machine, TYPICAL)
    assert bool(res.reachable), K.explain(machine, res)
    assert np.all(np.isfinite(res.d))


@given(pose_strategy())
def test_ik_then_fk_is_identity(pose):
    m = K_machine()
    res = K.inverse_kinematics(m, pose)
    coords, ok = K.forward_kinematics_parallel(m, res.d[:3])
    assert ok
    back = K.pose_from_coordinates(m, coords, res.d[3:])
    np.testing.assert_allclose(back, pose, atol=1e-9)


def test_fk_then_ik_is_identity(machine):
    rng = np.random.default_rng(7)
    pose = np.column_stack([rng.uniform(-0.6, 0.6, (100, 2)), np.zeros((100, 2)), rng.uniform(0.15, 0.45, 100)])
    res = K.inverse_kinematics(machine, pose)
    d = res.d[res.reachable, :3] + rng.uniform(-0.002, 0.002, (int(res.reachable.sum()), 3))
    coords, ok = K.forward_kinematics_parallel(machine, d)
    assert ok.all()
    R = K.platform_rotation(coords[:, 3], coords[:, 4], coords[:, 5])
    np.testing.assert_allclose(K.limb_state(machine, R, coords[:, :3]).d, d, atol=1e-10)


def test_ik_fk_roundtrip_for_3prs(prs3_machine):
    rng = np.random.default_rng(8)
    pose = np.column_stack([rng.uniform(-0.2, 0.2, (20, 2)), rng.uniform(-0.05, 0.05, (20, 2)),
                            rng.uniform(0.2, 0.35, 20)])
    res = K.inverse_kinematics(prs3_machine, pose)
    coords, ok = K.forward_kinematics_parallel(prs3_machine, res.d[:, :3])
    assert ok.all()
    np.testing.assert_allclose(K.pose_from_coordinates(prs3_machine, coords, res.d[:, 3:]), pose, atol=1e-9)


@given(pose_strategy(max_tilt_deg=35))
def test_mirror_symmetry_psi(pose):
    """Reflection y -> -y maps psi -> -psi and swaps limbs 1 and 2."""
    m = K_machine()
    mirror = pose * np.array([-1, 1, 1, -1, 1])
    d, dm = K.inverse_kinematics(m, pose).d, K.inverse_kinematics(m, mirror).d
    np.testing.assert_allclose(dm, [d[1], d[0], d[2], -d[3], d[4]], atol=1e-12)


def test_reachability_reasons(machine):
    poses = np.array([
        TYPICAL,
        [np.radians(60), 0.0, 0.0, 0.0, 0.25],   # U joint limit
        [0.0, 0.0, 0.0, 0.0, 0.70],               # slider above its stroke end (d < 0)
        [0.0, 0.0, 0.15, 0.0, 0.25],              # gantry stroke
        [0.0, np.radians(80), 0.0, 0.0, 0.25],    # S and U limits
    ])
    res = K.inverse_kinematics(machine, poses)
    assert res.reachable.tolist() == [True, False, False, False, False]
    assert res.reasons[1] & K.REASON_UNIVERSAL
    assert res.reasons[2] & K.REASON_STROKE
    assert res.reasons[3] == K.REASON_SERIAL_STROKE
    assert "U (first axis) joint of limb" in K.explain(machine, res, 1)
    assert "d1 = " in K.explain(machine, res, 2) and "outside its stroke [0, 0.49] m" in K.explain(machine, res, 2)
    assert "d5 = 0.1500 m outside its stroke [-0.1, 0.1] m" in K.explain(machine, res, 3)
    assert K.explain(machine, res, 0) == ""


def test_joint_angles_are_zero_at_home(machine):
    res = K.inverse_kinematics(machine, np.array([0.0, 0.0, 0.0, 0.0, 0.3]))
    for k, v in res.joint_angles.items():
        assert np.nanmax(np.abs(v)) < 1e-12, k


def test_second_u_angle_equals_theta(machine):
    """With psi = 0 the platform turns about the second U axis by theta itself."""
    theta = np.radians(np.linspace(-50, 50, 11))
    pose = np.column_stack([0 * theta, theta, 0 * theta, 0 * theta, 0.3 + 0 * theta])
    u2 = K.inverse_kinematics(machine, pose).joint_angles["universal_2"][:, :2]
    np.testing.assert_allclose(np.abs(u2), np.abs(theta)[:, None] * np.ones((1, 2)), atol=1e-12)


def test_bad_pose_shape(machine):
    with pytest.raises(ValueError, match=r"pose: expected shape \(\.\.\., 5\)"):
        K.inverse_kinematics(machine, np.zeros(4))


def test_bisection_ends_where_floats_are_coarser_than_the_tolerance():
    """The home pose's root finder stops at the spacing of floats (a root near 1e3 m cannot be
    located to 1e-14 m) and finds roots to the tolerance elsewhere."""
    from hkmu.geometry.kinematics import _bisect

    root = 1000.0 + 1.0 / 3.0
    x = _bisect(lambda t: t - root, 999.0, 1001.0, xtol=1e-14)
    assert abs(x - root) <= 4 * np.spacing(root)
    assert abs(_bisect(lambda t: t**3 - 2.0, 0.0, 2.0, xtol=1e-14) - 2.0 ** (1 / 3)) < 1e-14


def sequential_bisection(f, a, b, xtol):
    """The plain bisection (one scalar evaluation per halving) that ``_bisect`` replaces."""
    fa = f(a)
    while b - a > xtol + 4.0 * np.finfo(float).eps * max(abs(a), abs(b)):
        m = 0.5 * (a + b)
        fm = f(m)
        if fm == 0.0 or m in (a, b):
            return m
        if (fm < 0.0) == (fa < 0.0):
            a, fa = m, fm
        else:
            b = m
    return 0.5 * (a + b)


@given(st.floats(-50.0, 50.0), st.floats(1e-3, 10.0), st.floats(1e-3, 10.0), st.integers(1, 9))
def test_tree_bisection_takes_the_steps_of_the_sequential_one(root, left, right, levels):
    """Several halvings per (batched) evaluation: the same float as one halving per scalar call."""
    from hkmu.geometry.kinematics import _bisect

    def f(t):
        return (t - root) * (1.0 + 0.3 * np.sin(t))  # sign changes once in the bracket

    a, b = root - left, root + right
    assert _bisect(f, a, b, 1e-14, levels=levels) == sequential_bisection(f, a, b, 1e-14)


def test_home_pose_equals_the_sequential_bisection(machine, prs3_machine):
    """The home height of the shipped, the 3-PRS and perturbed heads is the float the scalar
    bisection finds (the tree evaluates the same midpoints in batches)."""
    import copy

    from hkmu.geometry.machine_file import machine_from_dict

    rng = np.random.default_rng(3)
    machines = [machine, prs3_machine]
    for _ in range(6):
        raw = copy.deepcopy(machine.raw)
        for limb in raw["limbs"]:
            limb["link_length_m"] *= 1.0 + rng.normal(0.0, 0.02)
            limb["base_point_m"] = list(np.array(limb["base_point_m"]) + rng.normal(0.0, 0.005, 3))
        machines.append(machine_from_dict(raw, "<perturbed>"))
    for m in machines:
        target = 0.5 * sum(m.limbs[0].stroke)

        def d1(z, m=m, target=target):
            R, p, _, _ = K.platform_pose(m, z, 0.0, 0.0)
            return K.limb_state(m, R, p).d[..., 0] - target

        z = K.home_pose(m)[4] - m.base_height
        lo, hi = z - 1e-3, z + 1e-3
        assert K._bisect(d1, lo, hi, 1e-14) == sequential_bisection(lambda t, d1=d1: float(d1(np.array(t))), lo, hi,
                                                                    1e-14)


def test_parasitic_numerical_stops_at_the_least_squares_point_of_an_inconsistent_head(monkeypatch):
    """A head whose constraints cannot all hold (limb 2's second U axis tilted out of the platform
    plane, as a fuzzed machine file had it) has a least-squares point with a nonzero residual: the
    iteration stops once its steps vanish, in a few steps instead of max_iter, at the point a
    longer iteration reaches, and says the poses are not converged.  (The loader refuses such a
    file: its head has 2 degrees of freedom; the solver is tested on the machine built without it.)"""
    import copy
    from dataclasses import replace

    import hkmu.geometry.kinematics as kinematics
    from hkmu.geometry.machine import MachineFileError
    from hkmu.geometry.machine_file import load_machine, machine_from_dict

    m0 = load_machine()
    raw = copy.deepcopy(m0.raw)
    raw["limbs"][1]["platform_axis"][2] = -0.3
    with pytest.raises(MachineFileError, match=r"^<tilted U axis>: head.limbs: the platform has 2 degrees of freedom"):
        machine_from_dict(raw, "<tilted U axis>")
    axis = np.array([0.0, 1.0, -0.3]) / np.linalg.norm([0.0, 1.0, -0.3])
    m = replace(m0, limbs=(m0.limbs[0], replace(m0.limbs[1], platform_axis=axis), m0.limbs[2]))
    z, psi, theta = np.full(40, 0.3), np.linspace(-0.3, 0.3, 40), np.linspace(-0.2, 0.2, 40)
    long_q, long_ok = kinematics.parasitic_numerical(m, z, psi, theta, max_iter=60)
    evaluations = []
    residuals = kinematics.constraint_residuals
    monkeypatch.setattr(kinematics, "constraint_residuals", lambda *a: evaluations.append(1) or residuals(*a))
    q, ok = kinematics.parasitic_numerical(m, z, psi, theta)
    assert not ok.any() and not long_ok.any()
    assert len(evaluations) < 12 and np.abs(q - long_q).max() < 1e-14


def test_the_home_reference_is_computed_once_per_machine(monkeypatch):
    """Every inverse kinematics reads the joint references at the home pose: they are found once
    per machine (a root search of ~50 platform poses), not at each call."""
    import copy

    import hkmu.geometry.kinematics as kinematics
    from hkmu.geometry.machine_file import load_machine, machine_from_dict

    m = machine_from_dict(copy.deepcopy(load_machine().raw), "<fresh>")
    kinematics.home_pose(m)
    calls = []
    pose = kinematics.platform_pose
    monkeypatch.setattr(kinematics, "platform_pose", lambda *a, **k: calls.append(1) or pose(*a, **k))
    kinematics.home_pose(m)
    kinematics.inverse_kinematics(m, kinematics.home_pose(m))
    assert len(calls) == 1  # the inverse kinematics' own platform pose
