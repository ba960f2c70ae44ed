"""Any head as joint chains: the shipped Tricept-, Exechon- and 3-PRS-like heads and the paper's unit.

The generic path (:mod:`hkmu.head`) against the closed form on the paper machine; for every shipped
head the identities of its kinematics (IK then FK, J_w against finite differences of FK), its
mobility, the two closures, the linear model against the exact one, and a calibration from
simulated measurements.
"""

import copy
from dataclasses import replace

import numpy as np
import pytest

from hkmu.calibration.fit import Campaign, calibrate, nominal_state, study_poses
from hkmu.calibration.fit_many import simulate_values, with_values
from hkmu.calibration.motion import nominal_fk
from hkmu.core.screws import so3_log
from hkmu.geometry.kinematics import inverse_kinematics
from hkmu.geometry.machine import MachineFileError
from hkmu.geometry.machine_file import load_machine, machine_from_dict, shipped_machines
from hkmu.head import chains
from hkmu.head.joints import spherical_axes
from hkmu.head.mobility import check_head, null_space, released_couples
from hkmu.model.errors import ErrorModel
from hkmu.model.validation import random_reachable_poses, validate

HEADS = ("hkmu_2pru_prs_xy", "tricept_xy", "exechon_xy", "prs3_xy")
OVERCONSTRAINED = {"hkmu_2pru_prs_xy": 2, "tricept_xy": 0, "exechon_xy": 2, "prs3_xy": 0}
"""Constraint rows beyond the platform's three (U cross-pins the paper closure releases)."""
IK_TOL = 1e-12
"""Largest difference of the generic and the closed-form inverse kinematics (m), and of a pose from
its IK -> FK round trip (rad, m)."""
MAP_TOL = 1e-10
"""Largest difference of the generic and the closed-form error maps (m per unit error)."""

_M = {}


def head(name):
    if name not in _M:
        _M[name] = load_machine(name)
    return _M[name]


def poses(m, n=40, seed=3):
    return random_reachable_poses(m, n, seed=seed, max_tilt_deg=25.0, z0=(0.25, 0.40))


def test_the_shipped_machines_are_the_four_heads():
    assert set(HEADS) <= set(shipped_machines())
    for name in HEADS:
        assert head(name).source == f"<shipped>/{name}.toml"


@pytest.mark.parametrize("closure", ["paper", "lstsq"])
def test_the_generic_path_is_the_closed_form_on_the_paper_machine(closure):
    m = head("hkmu_2pru_prs_xy")
    chains = replace(m, limbs=())  # the same head, solved from its joint chains
    assert m.classic and not chains.classic
    p = poses(m, 200)
    a, b = inverse_kinematics(m, p), inverse_kinematics(chains, p)
    np.testing.assert_allclose(b.d, a.d, rtol=0, atol=IK_TOL)
    np.testing.assert_array_equal(b.reasons, a.reasons)
    np.testing.assert_allclose(b.state.R, a.state.R, rtol=0, atol=IK_TOL)
    Ja, Jb = ErrorModel(m, closure)(p).J, ErrorModel(chains, closure)(p).J
    np.testing.assert_allclose(Jb, Ja, rtol=0, atol=MAP_TOL)


@pytest.mark.parametrize("name", HEADS)
def test_mobility_is_three_with_psi_theta_z_free(name):
    m = head(name)
    assert check_head(m.head) is None
    C = np.concatenate([null_space(lb.home_twists) for lb in m.head.limbs])
    assert null_space(C).shape[0] == 3
    assert len(released_couples(m.head)) == OVERCONSTRAINED[name]


@pytest.mark.parametrize("name", HEADS)
def test_inverse_then_forward_kinematics_is_the_identity(name):
    m = head(name)
    p = poses(m)
    ik = inverse_kinematics(m, p)
    assert ik.reachable.all()
    fk = nominal_fk(m, ik.d)
    assert fk.converged.all()
    np.testing.assert_allclose(fk.pose, p, rtol=0, atol=IK_TOL)


@pytest.mark.parametrize("name", HEADS)
def test_forward_kinematics_finds_the_pose_over_the_whole_reachable_box(name):
    """IK then FK over a thousand reachable poses to 40 deg of tilt and heights 0.15-0.45 m: the forward
    kinematics' start table leads every command back to its own assembly."""
    m = head(name)
    p = random_reachable_poses(m, 1000, seed=5, max_tilt_deg=40.0, z0=(0.15, 0.45))
    fk = nominal_fk(m, inverse_kinematics(m, p).d)
    assert fk.converged.all()
    np.testing.assert_allclose(fk.pose, p, rtol=0, atol=IK_TOL)


def _tool(m, d):
    """Tool point (m) and platform orientation of the nominal machine for commands d, worktable frame."""
    fk = nominal_fk(m, d)
    R = fk.R
    return fk.pose[:, 2:5] + m.tool_offset * (R @ m.spindle_axis), R


@pytest.mark.parametrize("name", HEADS)
def test_the_actuators_columns_are_the_derivatives_of_forward_kinematics(name):
    """J_w (the zero offsets' columns: the terminal twist per unit actuator motion) against central
    differences of the nominal forward kinematics."""
    m = head(name)
    p = poses(m, 6)
    model = ErrorModel(m)
    Jw = model(p).J[..., model.actuator_columns]  # (P, 6, 5)
    d = inverse_kinematics(m, p).d
    h = 1e-6
    for k in range(d.shape[1]):
        step = np.zeros(d.shape[1])
        step[k] = h
        (tp, Rp), (tm, Rm) = _tool(m, d + step), _tool(m, d - step)
        omega = so3_log(Rp @ np.swapaxes(Rm, -1, -2)) / (2 * h)
        np.testing.assert_allclose(omega, Jw[:, :3, k], rtol=0, atol=1e-7)
        np.testing.assert_allclose((tp - tm) / (2 * h), Jw[:, 3:, k], rtol=0, atol=1e-7)


def test_the_tricept_legs_in_closed_form_are_newtons_solution(monkeypatch):
    """The UPS legs solved on the platform (chains.ups_leg_joints) against Newton's method on every limb,
    over tilts to 50 deg and the strokes' heights, where the loops close."""
    h = head("tricept_xy").head
    assert [chains.ups_leg_of(lb) is not None for lb in h.limbs] == [True, True, True, False]
    rng = np.random.default_rng(7)
    n = 400
    z = h.home_z + rng.uniform(-0.3, 0.2, n)
    psi, theta = np.radians(rng.uniform(-50.0, 50.0, (2, n)))
    fast = chains.close_head(h, z, psi, theta)
    monkeypatch.setattr(chains, "ups_leg_of", lambda limb: None)
    newton = chains.close_head(h, z, psi, theta)
    closes = newton.residual < chains.CLOSURE_TOLERANCE
    assert closes.mean() > 0.9
    np.testing.assert_array_equal(fast.residual[closes] < chains.CLOSURE_TOLERANCE, True)
    for a, b in zip(fast.q, newton.q, strict=True):
        np.testing.assert_allclose(a[:, closes], b[:, closes], rtol=0, atol=IK_TOL)
    np.testing.assert_allclose(fast.parasitic[:, closes], newton.parasitic[:, closes], rtol=0, atol=IK_TOL)


def _ups_leg_variants():
    """The Tricept's leg 1 as shipped, with its P's point moved along the leg, and with its S's last axis
    at 60 deg to the link; each on the head as shipped and on one whose home has a parasitic motion."""
    h = head("tricept_xy").head
    lb = h.limbs[0]
    u, pj, s = lb.joints
    axis = pj.axes[0]
    moved = replace(pj, point=pj.point + 0.05 * axis, value_home=pj.value_home - 0.05)
    last = np.cos(np.radians(60.0)) * s.stud + np.sin(np.radians(60.0)) * s.axes[1]
    tilted_s = replace(s, axes=spherical_axes(s.stud, last / np.linalg.norm(last)))
    limbs = {"shipped": lb, "P point moved": replace(lb, joints=(u, moved, s)),
             "S axis at 60 deg": replace(lb, joints=(u, pj, tilted_s))}
    heads = {"home": h, "parasitic home": replace(h, home_parasitic=np.array([0.013, -0.021, 0.3]))}
    return [pytest.param(f"{ln}, {hn}", hh, limb, id=f"{ln}, {hn}") for ln, limb in limbs.items()
            for hn, hh in heads.items()]


@pytest.mark.parametrize("label,h,limb", _ups_leg_variants())
def test_the_closed_form_leg_closes_its_own_loop(label, h, limb):
    """chain_forward of ups_leg_joints reaches the platform frame (tilts to 50 deg, phi to 0.3 rad) to the
    closure's tolerance, whatever the P's point, the S's axes or the home's parasitic motion."""
    w = chains.ups_leg_of(limb)
    assert w is not None, label
    rng = np.random.default_rng(5)
    n = 2000
    psi, theta = np.radians(rng.uniform(-50.0, 50.0, (2, n)))
    R, p = chains.platform_frames(psi, theta, rng.uniform(-0.3, 0.3, n), *rng.uniform(-0.05, 0.05, (2, n)),
                                  h.home_z + rng.uniform(-0.25, 0.15, n))
    ch = chains.chain_forward(h, limb, chains.ups_leg_joints(h, w, R, p))
    residual = np.abs(chains._loop_residual(R, p, ch)).max(axis=0)
    assert residual.max() < chains.CLOSURE_TOLERANCE, label


def test_a_ups_leg_off_the_line_of_its_centres_is_left_to_newton():
    lb = head("tricept_xy").head.limbs[0]
    u, pj, s = lb.joints
    tilted = replace(pj, axes=(pj.axes + np.array([[1e-6, 0.0, 0.0]])) / np.linalg.norm(pj.axes + [1e-6, 0.0, 0.0]))
    assert chains.ups_leg_of(lb) is not None and chains.ups_leg_of(replace(lb, joints=(u, tilted, s))) is None


@pytest.mark.parametrize("name", HEADS)
def test_the_two_closures_coincide_unless_the_head_is_overconstrained(name):
    m = head(name)
    p = poses(m, 30)
    diff = np.abs(ErrorModel(m, "paper")(p).J - ErrorModel(m, "lstsq")(p).J).max()
    if OVERCONSTRAINED[name]:
        assert diff > 1e-4
    else:
        assert diff < MAP_TOL


@pytest.mark.parametrize("closure", ["paper", "lstsq"])
@pytest.mark.parametrize("name", HEADS[1:])
def test_the_linear_model_is_the_exact_one_to_first_order(name, closure):
    """The disagreement of the linear and the exact model grows 10x per decade of error size."""
    m = head(name)
    out = validate(ErrorModel(m, closure), poses(m, 3, seed=1))
    worst = np.array(out["max_rel_disagreement"])
    np.testing.assert_allclose(worst[1:] / worst[:-1], 10.0, rtol=0.02)
    assert out["max_closure_residual"] < 1e-13


@pytest.mark.parametrize("name", HEADS[1:])
def test_calibration_recovers_a_drawn_machines_tool_error_to_its_floor(name):
    """A machine drawn from the tolerances, measured at 40 commands with two tool offsets (5 um noise),
    calibrated: its tool-point error over the study grids after correction is a tenth of the
    population's and within a factor 2 of what the posterior predicts."""
    m = head(name)
    model0 = ErrorModel(m, tool_offset=0.0)
    d = np.repeat(inverse_kinematics(m, poses(m, 40, seed=5)).d, 2, axis=0)
    N = len(d)
    camp = Campaign(d=d, kind=np.array(["point"] * N), offset=np.tile([0.0, 0.1], N // 2),
                    pivot=np.full((N, 3), np.nan), values=np.zeros((N, 6)), sigma_m=np.full(N, 5e-6),
                    sigma_rad=np.full(N, 1e-5))
    rng = np.random.default_rng(7)
    theta = rng.normal(size=len(model0.sigmas)) * model0.sigmas
    values = simulate_values(model0, nominal_state(model0, d), camp, theta[None], rng)
    cal = calibrate(m, with_values(camp, values))
    assert cal.converged
    J = ErrorModel(m)(study_poses(m, 7)).J
    after = np.sqrt(np.mean(np.sum((J[:, 3:] @ (cal.theta - theta)) ** 2, axis=-1)))
    population = np.sqrt(np.mean(np.sum((J[:, 3:] * model0.sigmas) ** 2, axis=(-1, -2))))
    assert after < 0.1 * population
    assert 0.5 < after / cal.predicted_rms_m < 2.0


# ---------------------------------------------------------------------------------------
# What the loader refuses, with one line
# ---------------------------------------------------------------------------------------


def _refused(edit, name="prs3_xy"):
    raw = copy.deepcopy(head(name).raw)
    edit(raw)
    with pytest.raises(MachineFileError) as info:
        machine_from_dict(raw, "<edited>")
    return str(info.value)


def test_an_unknown_joint_type_is_refused():
    msg = _refused(lambda r: r["head"]["limbs"][0]["joints"][1].update(type="C"))
    assert msg == "<edited>: head.limbs[0].joints[1].type: unknown joint type 'C' (allowed: P, R, U, S)"


def test_two_actuated_joints_in_one_limb_are_refused():
    def edit(r):
        r["head"]["limbs"][0]["joints"][0]["actuated"] = True
        r["head"]["limbs"][0]["joints"].insert(1, {"type": "P", "point_m": [0.14, 0.0, -0.1],
                                                    "axis": [0.0, 0.0, -1.0], "stroke_m": [0.0, 0.5],
                                                    "actuated": True})
    msg = _refused(edit)
    assert msg == ("<edited>: head.limbs[0].joints[1].actuated: limb 1 has 2 actuated joints (joints 0 and 1); "
                   "a limb drives at most one")


def test_a_head_with_two_degrees_of_freedom_is_refused():
    """The Tricept's central limb without its prismatic joint (a U alone): the platform can only turn."""
    msg = _refused(lambda r: r["head"]["limbs"][3]["joints"].pop(), "tricept_xy")
    assert msg == ("<edited>: head.limbs: the platform has 2 degrees of freedom at home, not 3 (psi, theta, z): "
                   "the limbs lock some of psi, theta, z")


def test_a_head_without_a_constraining_limb_is_refused():
    """The Tricept's three UPS legs without its central limb: the platform is free in six directions."""
    msg = _refused(lambda r: r["head"]["limbs"].pop(), "tricept_xy")
    assert msg == ("<edited>: head.limbs: the platform has 6 degrees of freedom at home, not 3 (psi, theta, z): "
                   "no limb constrains it (a constraining limb has fewer than 6 joint freedoms)")


def test_concurrent_constraint_forces_are_refused_with_their_rank():
    """3-PRS with limb 1's R axis radial: the three constraint forces meet in one point."""
    msg = _refused(lambda r: r["head"]["limbs"][0]["joints"][1].update(axis=[1.0, 0.0, 0.0]))
    assert msg == ("<edited>: head.limbs: the platform has 4 degrees of freedom at home, not 3 (psi, theta, z): "
                   "the limbs' 3 constraint wrenches have rank 2 (forces through one point, or parallel, leave "
                   "more freedom)")


def test_format_one_with_a_head_table_is_refused():
    msg = _refused(lambda r: r["machine"].update(format=1))
    assert msg == ("<edited>: machine.format: must be 2 for a file with [head] (format 1 describes the head as "
                   "[[limbs]])")


def test_an_actuated_revolute_joint_is_refused():
    msg = _refused(lambda r: r["head"]["limbs"][0]["joints"][1].update(actuated=True))
    assert msg == "<edited>: head.limbs[0].joints[1].actuated: an R joint cannot be actuated (actuated joints: P)"


def test_a_head_with_two_actuators_is_refused():
    msg = _refused(lambda r: r["head"]["limbs"][0]["joints"][0].update(actuated=False))
    assert msg == ("<edited>: head.limbs: a 1T2R head needs 3 actuated joints (one per limb, actuated = true), "
                   "got 2")


def test_u_axes_that_are_not_normal_are_refused():
    msg = _refused(lambda r: r["head"]["limbs"][0]["joints"][0].update(axes=[[0.0, 1.0, 0.0], [0.1, 1.0, 0.0]]),
                   "exechon_xy")
    assert msg.startswith("<edited>: head.limbs[0].joints[0].axes: the two U axes must be normal to each other")


def test_a_head_without_study_grids_gets_them_from_its_workspace():
    """A [head] file without [study]: the largest +-5 deg multiple of tilt whose grid is reachable at the
    home height, the gantry strokes for positions."""
    from hkmu.statistics.accuracy import study_grid

    raw = copy.deepcopy(head("exechon_xy").raw)
    raw.pop("study")
    m = machine_from_dict(raw, "<no study>")
    a = m.study.orientation["psi_deg"][1]
    assert a % 5 == 0 and 5 <= a <= 60
    home = m.head.home_z + m.base_height
    grid = study_grid(m, "orientation", 9, planes=[home])
    assert grid.reachable.all()
    wider = np.radians(np.linspace(-(a + 5), a + 5, 9))
    P, T = (x.ravel() for x in np.meshgrid(wider, wider, indexing="ij"))
    assert not inverse_kinematics(m, np.stack([P, T, 0 * P, 0 * P, home + 0 * P], -1)).reachable.all()
    assert m.study.position["x0"] == (-0.40, 0.40) and m.study.position["y0"] == (-0.40, 0.40)
