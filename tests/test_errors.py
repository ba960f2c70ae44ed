"""Screw-based error model (hkmu.model.errors, kinematics screw systems)."""

import copy

import numpy as np
import pytest
from hypothesis import given

from conftest import pose_strategy
from hkmu import paper
from hkmu.core.screws import adjoint, transform, transform_inverse
from hkmu.geometry import kinematics as K
from hkmu.geometry import poses
from hkmu.geometry.machine_file import load_machine, machine_from_dict
from hkmu.model.errors import (
    ErrorModel,
    error_directions,
    minimality,
    rule_differences,
    source_errors,
)
from hkmu.model.frames import chain_frames, common_normal, eliminate_redundant
from hkmu.model.validation import random_reachable_poses

_CACHE = {}


def model(closure="paper"):
    if closure not in _CACHE:
        _CACHE[closure] = ErrorModel(load_machine(), closure)
    return _CACHE[closure]


def test_counts_match_eqs_13_to_15(machine):
    errs = source_errors(machine)
    src = [e for e in errs if e.kind == "source"]
    assert len(src) == paper.N_SOURCE_ERRORS
    assert [e.name for e in errs if e.kind == "zero_offset"] == ["dw_1_1", "dw_2_1", "dw_3_1", "dw_4_1", "dw_4_2"]
    for limb, count in paper.ERRORS_PER_LIMB.items():
        assert sum(e.limb == limb for e in src) == count
    assert len({e.name for e in errs}) == 94


def test_elimination_rules_versus_paper_lists(machine):
    """The literal rules of Sec 2.2 keep dy_i_2 after the slider; the paper drops it (and it has no effect)."""
    assert rule_differences(machine) == {"rules_only": ["dy_1_2", "dy_2_2", "dy_3_2"], "file_only": []}
    assert eliminate_redundant("PRRR", [True, False, True]) == (
        ("x", "y", "z", "psi", "theta", "phi"), ("x", "y", "psi", "theta", "phi"),
        ("x", "z", "psi", "theta", "phi"), ("x", "z", "psi"), ("x", "y", "z", "psi", "theta", "phi"))
    assert eliminate_redundant("PP", [False])[1:] == (("x", "y", "psi", "theta", "phi"),) * 2


def test_rule_only_errors_duplicate_a_paper_error():
    """dy_i_2 moves frame 2 along the R axis, exactly as dz_i_3 moves frame 3: the paper drops it rightly."""
    raw = copy.deepcopy(load_machine().raw)
    for lb in raw["limbs"]:
        del lb["errors"]
    del raw["serial"]["errors"]
    rules = ErrorModel(machine_from_dict(raw), "lstsq")
    assert len(rules.errors) == 92 + 5
    poses = random_reachable_poses(rules.machine, 20, seed=2)
    J = rules(poses).J
    for limb in "123":
        a = J[..., rules.names.index(f"dy_{limb}_2")]
        b = J[..., rules.names.index(f"dz_{limb}_3")]
        assert np.abs(a).max() > 0.1
        np.testing.assert_allclose(a, -b, atol=1e-12)


def test_frames_are_right_handed_and_follow_the_rules(machine):
    ik = K.inverse_kinematics(machine, random_reachable_poses(machine, 30, seed=4))
    for chain in K.limb_joint_axes(machine, ik.state):
        R, O = chain_frames(chain)
        np.testing.assert_allclose(np.einsum("...ji,...jk->...ik", R, R), np.broadcast_to(np.eye(3), R.shape),
                                   atol=1e-12)
        assert np.all(np.linalg.det(R) > 0)
        np.testing.assert_allclose(R[..., 1:-1, :, 2], chain.axes, atol=1e-15)  # z_j along joint j
        # O_j lies on joint axis j
        rel = O[..., 1:-1, :] - chain.points
        assert np.abs(np.cross(rel, chain.axes)).max() < 1e-12
        # x_j is normal to z_j and z_{j+1}
        x = R[..., 1:-2, :, 0]
        assert np.abs(np.einsum("...i,...i->...", x, chain.axes[..., 1:, :])).max() < 1e-12


@given(pose_strategy())
def test_wrenches_are_reciprocal_to_the_joint_twists(pose):
    m = model().machine
    ik = K.inverse_kinematics(m, pose)
    for chain, W in zip(K.limb_joint_axes(m, ik.state), K.limb_wrenches(m, ik.state), strict=True):
        xi = poses.joint_twists(chain)
        cons = np.concatenate([W["constraint_forces"], W["constraint_couples"]], axis=-2)
        assert np.abs(cons @ xi.T).max() < 1e-12  # constraint: reciprocal to every joint
        assert np.abs(W["actuation"] @ xi[1:].T).max() < 1e-12  # actuation: to the passive joints
        assert W["actuation"] @ xi[0] > 0.5  # and it does work on the slider
        # they span the whole reciprocal space (SVD null space of the twists)
        ns = poses.null_space(xi, 6 - len(chain.kinds))
        proj = cons @ ns.T @ ns
        np.testing.assert_allclose(proj, cons, atol=1e-12)


def test_wrenches_match_eqs_5_to_9(machine):
    pose = np.array([0.2, -0.3, 0.02, -0.03, 0.3])
    ik = K.inverse_kinematics(machine, pose)
    for k, (limb, chain, W) in enumerate(zip(machine.limbs, K.limb_joint_axes(machine, ik.state),
                                             K.limb_wrenches(machine, ik.state), strict=True)):
        B = ik.state.B[k]
        f = W["constraint_forces"][0]
        np.testing.assert_allclose(f[3:], limb.revolute_axis, atol=1e-12)  # along s_{i,2}
        np.testing.assert_allclose(f[:3], np.cross(B, f[3:]), atol=1e-12)  # through B (r_{i,3})
        a = W["actuation"]
        np.testing.assert_allclose(a[3:], ik.state.link[k], atol=1e-12)  # along p_i
        np.testing.assert_allclose(a[:3], np.cross(B, a[3:]), atol=1e-12)
        if limb.joints == "PRU":
            c = W["constraint_couples"][0]
            n = np.cross(chain.axes[2], chain.axes[3])
            np.testing.assert_allclose(c[:3], n / np.linalg.norm(n), atol=1e-12)  # s_{i,3} x s_{i,4}
            np.testing.assert_allclose(c[3:], 0, atol=1e-15)


def test_serial_wrenches_match_eqs_10_11(machine):
    W = poses.serial_wrenches(machine, np.array([0.03, -0.02]))
    np.testing.assert_allclose(W["actuation"][:, 3:], [[0, 1, 0], [1, 0, 0]], atol=1e-15)
    np.testing.assert_allclose(np.abs(W["constraint_forces"][0, 3:]), [0, 0, 1], atol=1e-15)
    assert W["constraint_couples"].shape == (3, 6)


def test_overconstraint_rank(machine):
    """Without errors the five constraint wrenches of the head have rank 3.

    The platform keeps three freedoms (z, psi, theta), so its constraint space is 6 - 3 = 3
    dimensional: two of the five wrenches (the PRU couples with the forces) are redundant,
    which is the overconstraint the closures resolve.
    """
    ik = K.inverse_kinematics(machine, random_reachable_poses(machine, 10, seed=5))
    W = K.limb_wrenches(machine, ik.state)
    cons = np.concatenate([np.concatenate([w["constraint_forces"], w["constraint_couples"]], -2) for w in W], -2)
    assert cons.shape[-2] == 5
    assert np.all(np.linalg.matrix_rank(cons, tol=1e-9) == 3)


def test_map_shape_and_paper_order():
    emap = model()(np.array([0.1, 0.2, 0.0, 0.0, 0.3]))
    assert emap.J.shape == (6, 94) and emap.J_eps.shape == (6, 89) and emap.J_w.shape == (6, 5)
    np.testing.assert_array_equal(emap.paper_order()[:3], emap.J[3:])


def test_zero_offsets_move_the_tool_along_each_actuator(machine):
    """d4, d5 zero offsets translate the tool by +1 along the gantry (ISO 841); a slider's is a platform motion."""
    emap = model()(np.array([0.1, 0.2, 0.0, 0.0, 0.3]))
    names = model().names
    cols = dict(zip(machine.actuator_names, model().actuator_columns, strict=True))
    np.testing.assert_allclose(emap.J[:, cols["d4"]], [0, 0, 0, 0, 1, 0], atol=1e-15)  # y gantry
    np.testing.assert_allclose(emap.J[:, cols["d5"]], [0, 0, 0, 1, 0, 0], atol=1e-15)  # x gantry
    errs = {e.name: e for e in model().errors}
    assert errs["dw_4_1"].actuator == "d5" and errs["dw_4_2"].actuator == "d4"  # the x gantry is first
    # the three slider offsets together with the platform's freedoms: z, psi, theta span
    Jw = emap.J[:, [names.index(f"dw_{k}_1") for k in "123"]]
    assert np.linalg.matrix_rank(Jw) == 3


def test_closures_agree_on_compatible_errors():
    """Zero offsets and slider-axis errors move the platform within its freedom: no strain, same twist."""
    pose = random_reachable_poses(model().machine, 8, seed=6)
    a, b = model("paper")(pose), model("lstsq")(pose)
    names = model().names
    for name in ("dw_1_1", "dw_2_1", "dw_3_1", "dz_1_1", "dz_3_1", "dx_4_1"):
        k = names.index(name)
        np.testing.assert_allclose(a.J[..., k], b.J[..., k], atol=1e-12)
        assert np.abs(b.incompatibility[..., k]).max() < 1e-12


def test_reference_point_change_two_ways():
    """Moving the tool point by h along the spindle: via the model's tool offset, or via Ad of a translation."""
    m = model().machine
    h = 0.12
    pose = np.array([0.2, -0.25, 0.03, 0.04, 0.3])
    shifted = ErrorModel(m, tool_offset=h)(pose)
    base = model()(pose)
    ik = K.inverse_kinematics(m, pose)
    offset = h * ik.state.R @ m.spindle_axis
    T = transform(np.eye(3), offset)  # frame at the new point, axes parallel to the table
    np.testing.assert_allclose(shifted.J, adjoint(transform_inverse(T)) @ base.J, atol=1e-12)


def _mirror_signs(machine):
    """For each limb-1 error, the sign relating its home direction mirrored (y -> -y) to limb 2's."""
    dirs = error_directions(machine)
    S = np.diag([1.0, -1.0, 1.0])
    signs = {}
    for e in source_errors(machine):
        if e.limb != "1":
            continue
        d1 = np.array(dirs[e.name]["direction"])
        d2 = np.array(dirs[e.name.replace("_1_", "_2_", 1)]["direction"])
        mirrored = -S @ d1 if e.is_rotation else S @ d1  # rotations are pseudovectors
        sign = float(np.round(mirrored @ d2))
        assert abs(sign) == 1.0, e.name
        signs[e.name] = sign
    return signs


@given(pose_strategy(max_tilt_deg=30))
def test_mirror_symmetry_of_limb_1_and_2_errors(pose):
    m = model().machine
    signs = _mirror_signs(m)
    mirror_pose = pose * np.array([-1, 1, 1, -1, 1])
    J, Jm = model()(pose).J, model()(mirror_pose).J
    S = np.diag([1.0, -1.0, 1.0])
    names = model().names
    for name, sign in signs.items():
        t1 = J[:, names.index(name)]
        t2 = Jm[:, names.index(name.replace("_1_", "_2_", 1))]
        # a twist (omega, v) mirrors as (-S omega, S v); a rotation error's own sense flips too
        expected = np.concatenate([-S @ t1[:3], S @ t1[3:]]) * sign
        np.testing.assert_allclose(t2, expected, atol=1e-12, err_msg=name)


def test_minimality_report(machine):
    poses = random_reachable_poses(machine, 60, seed=7)
    mm = minimality(model(), poses)
    assert mm["rank_by_module"]["serial"] == 10  # Everett: 4 n_R + 2 n_P + 6 for a PP chain
    assert mm["rank"] < mm["n_errors"]
    assert "dtheta_1_2" in mm["no_effect"]  # rotation about the R axis itself
    assert set(minimality(model("lstsq"), poses)["no_effect"]) < set(mm["no_effect"])


def test_bad_closure():
    with pytest.raises(ValueError, match="closure must be one of paper, lstsq, got 'exact'"):
        ErrorModel(load_machine(), "exact")


def test_directions_cover_every_error(machine):
    dirs = error_directions(machine)
    assert set(dirs) == {e.name for e in source_errors(machine)}
    for d in dirs.values():
        assert np.linalg.norm(d["direction"]) == pytest.approx(1.0)


def test_common_normal_of_skew_and_parallel_lines():
    """The normal is perpendicular to both lines, its foot lies on line 2 at the lines' distance
    from line 1; parallel lines take the perpendicular through the reference point."""
    rng = np.random.default_rng(5)
    p1, p2 = rng.normal(size=(2, 50, 3))
    d1, d2 = (v / np.linalg.norm(v, axis=-1, keepdims=True) for v in rng.normal(size=(2, 50, 3)))
    n, foot, dist = common_normal(p1, d1, p2, d2)
    assert np.allclose(np.einsum("ki,ki->k", n, d1), 0, atol=1e-12)
    assert np.allclose(np.einsum("ki,ki->k", n, d2), 0, atol=1e-12)
    assert np.allclose(np.linalg.norm(np.cross(foot - p2, d2), axis=-1), 0, atol=1e-12)  # on line 2
    assert np.allclose(dist, np.abs(np.einsum("ki,ki->k", p2 - p1, n)), atol=1e-12)
    back = foot - dist[:, None] * n  # the normal's other end lies on line 1
    assert np.allclose(np.linalg.norm(np.cross(back - p1, d1), axis=-1), 0, atol=1e-10)
    ref = p1 + 0.7 * d1
    n, foot, dist = common_normal(p1[0], d1[0], p2[0], d1[0], ref1=ref[0])  # one pair, parallel
    assert np.isclose(n @ d1[0], 0, atol=1e-12) and np.allclose(foot, ref[0] + dist * n, atol=1e-12)
    assert np.isclose(dist, np.linalg.norm(np.cross(p2[0] - p1[0], d1[0])), atol=1e-12)
