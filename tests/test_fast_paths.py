"""The fast paths against the plain implementation they replaced (``tests/reference_core``).

The reference is the numerical core before them, frozen; the results must not change:
the error map to 1e-12, the frames bit for bit, the exact statistics to 1e-12, the Monte Carlo
statistics bit for bit, the identification's sets and the compensation tables to round-off.
"""

import numpy as np
import pytest
from hypothesis import given

import reference_core.accuracy as old_accuracy
import reference_core.compensation as old_compensation
import reference_core.errors as old_errors
import reference_core.identification as old_identification
import reference_core.kinematics as old_kinematics
import reference_core.screws as old_screws
from conftest import pose_strategy, three_prs_machine
from hkmu.core import screws
from hkmu.core.linalg import stacked_rank, unit_normal, weighted_lstsq  # noqa: E402
from hkmu.geometry import kinematics as K  # noqa: E402
from hkmu.geometry import poses as pose_types  # noqa: E402
from hkmu.geometry.machine_file import load_machine  # noqa: E402
from hkmu.model.errors import MAP_CHUNK, ErrorModel, error_twists  # noqa: E402
from hkmu.model.frames import chain_frames  # noqa: E402
from hkmu.statistics import accuracy, compensation, identification  # noqa: E402

MAP_TOL = 1e-12
"""Relative (or, for entries below 1, absolute) difference allowed between the map and the
baseline's; entries are m per m, and m per rad over lengths of a few tenths of a metre."""

_M = {}


def machines():
    if not _M:
        _M.update(paper=load_machine(), prs3=three_prs_machine())
    return _M


def workspace_poses(n=400, seed=0):
    rng = np.random.default_rng(seed)
    return np.column_stack([np.radians(rng.uniform(-35, 35, (n, 2))), rng.uniform(-0.08, 0.08, (n, 2)),
                            rng.uniform(0.15, 0.40, n)])


@pytest.mark.parametrize("closure", ["paper", "lstsq"])
@pytest.mark.parametrize("which", ["paper", "prs3"])
def test_error_map_equals_the_baseline(which, closure):
    m = machines()[which]
    poses = workspace_poses()
    new, old = ErrorModel(m, closure)(poses), old_errors.ErrorModel(m, closure)(poses)
    np.testing.assert_allclose(new.J, old.J, rtol=MAP_TOL, atol=MAP_TOL)
    np.testing.assert_allclose(new.Je, old.Je, rtol=MAP_TOL, atol=MAP_TOL)
    np.testing.assert_allclose(new.incompatibility, old.incompatibility, rtol=MAP_TOL, atol=MAP_TOL)
    np.testing.assert_allclose(new.tool_point, old.tool_point, rtol=0, atol=1e-15)


@given(pose_strategy())
def test_error_map_of_one_pose_equals_the_baseline(pose):
    m = machines()["paper"]
    np.testing.assert_allclose(ErrorModel(m)(pose).J, old_errors.ErrorModel(m)(pose).J, rtol=MAP_TOL, atol=MAP_TOL)


def test_error_map_does_not_depend_on_the_chunks():
    """Batches larger than a chunk, of any shape, give the map pose by pose."""
    model = ErrorModel(machines()["paper"], "lstsq")
    poses = workspace_poses(MAP_CHUNK + 37, seed=1)
    whole = model(poses)
    np.testing.assert_array_equal(model(poses.reshape(-1, 1, 5)).J[:, 0], whole.J)
    for k in (0, MAP_CHUNK - 1, MAP_CHUNK, MAP_CHUNK + 36):
        one = model(poses[k])
        np.testing.assert_allclose(one.J, whole.J[k], rtol=0, atol=1e-15)
        np.testing.assert_allclose(one.incompatibility, whole.incompatibility[k], rtol=0, atol=1e-15)


@pytest.mark.parametrize("which", ["paper", "prs3"])
def test_frames_are_the_baseline(which):
    """The exact nonlinear model builds its machines from these frames: for the paper's layout
    (closed-form parasitic motion) they did not change at all; for others the parasitic motion
    now solves with the analytic Jacobian, which moves its round-off."""
    m = machines()[which]
    same = np.testing.assert_array_equal if which == "paper" else (
        lambda a, b: np.testing.assert_allclose(a, b, rtol=0, atol=1e-14))
    poses = workspace_poses(200)
    ik = K.inverse_kinematics(m, poses, check=False)
    ik_old = old_kinematics.inverse_kinematics(m, poses, check=False)
    same(ik.d, ik_old.d)
    chains = K.limb_joint_axes(m, ik.state) + [pose_types.serial_joint_axes(m, ik.d[:, 3:])]
    chains_old = (old_kinematics.limb_joint_axes(m, ik_old.state)
                  + [old_kinematics.serial_joint_axes(m, ik_old.d[:, 3:])])
    for c, c_old in zip(chains, chains_old, strict=True):
        for a, b in zip(chain_frames(c), old_errors.chain_frames(c_old), strict=True):
            same(a, b)


def test_closed_form_wrenches_equal_the_eigen_decomposition():
    for m in machines().values():
        ik = K.inverse_kinematics(m, workspace_poses(200), check=False)
        for W, W_old in zip(K.limb_wrenches(m, ik.state), old_kinematics.limb_wrenches(m, ik.state), strict=True):
            for key in W:
                np.testing.assert_allclose(W[key], W_old[key], rtol=0, atol=1e-13)
        d = ik.d[:, 3:]
        for key, v in pose_types.serial_wrenches(m, d).items():
            np.testing.assert_allclose(v, old_kinematics.serial_wrenches(m, d)[key], rtol=0, atol=1e-15)


def test_error_twists_equal_the_baseline_for_every_chain():
    """The twists gathered from the frames laid out vectors first (what the map multiplies)."""
    for m in machines().values():
        model = ErrorModel(m)
        ik = K.inverse_kinematics(m, workspace_poses(50), check=False)
        chains = K.limb_joint_axes(m, ik.state) + [pose_types.serial_joint_axes(m, ik.d[:, 3:])]
        for k, chain in enumerate(chains):
            frames = chain_frames(chain)
            np.testing.assert_array_equal(error_twists(*frames, model.components[k]),
                                          old_errors.error_twists(*frames, model.components[k]))


def test_the_map_does_not_depend_on_threads_or_chunks():
    m = machines()["paper"]
    poses = workspace_poses(2 * MAP_CHUNK + 7)
    for closure in ("paper", "lstsq"):
        model = ErrorModel(m, closure)
        one, two = model.at(poses, workers=1), model.at(poses, workers=2)
        np.testing.assert_array_equal(one.J, two.J)
        np.testing.assert_array_equal(one.incompatibility, two.incompatibility)
        np.testing.assert_array_equal(model.at(poses[:5], workers=2).J, one.J[:5])
        from_ik = model.from_state(K.inverse_kinematics(m, poses, check=False), workers=2)
        np.testing.assert_array_equal(from_ik.J, one.J)  # the kinematics solved chunk by chunk or at once
        np.testing.assert_array_equal(from_ik.incompatibility, one.incompatibility)


def test_unit_normal_is_the_null_space_and_flags_parallel_vectors():
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=(2, 100, 3))
    n = unit_normal(a, b)
    np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1.0, rtol=1e-14)
    np.testing.assert_allclose(np.einsum("ki,ki->k", n, a), 0.0, atol=1e-14)
    np.testing.assert_allclose(np.einsum("ki,ki->k", n, b), 0.0, atol=1e-14)
    svd = np.linalg.svd(np.stack([a, b], axis=-2))[2][..., -1, :]  # the SVD null space, up to sign
    np.testing.assert_allclose(np.abs(np.einsum("ki,ki->k", n, svd)), 1.0, rtol=1e-12)
    assert np.all(np.einsum("ki,ki->k", n, np.cross(a, b)) > 0)  # the sign of a x b
    assert np.isnan(unit_normal(a[0], 2.5 * a[0])).all() and np.isnan(unit_normal(a[0], 0 * a[0])).all()


def test_weighted_lstsq_and_stacked_rank():
    rng = np.random.default_rng(4)
    A, t = rng.normal(size=(7, 6, 5)), rng.normal(size=(7, 6, 3))
    w = np.array([0.2, 0.2, 0.2, 1.0, 1.0, 1.0])
    rel, x = weighted_lstsq(A, t, w)
    for p in range(7):
        x_ref = -np.linalg.lstsq(A[p] * w[:, None], t[p] * w[:, None], rcond=None)[0]
        np.testing.assert_allclose(x[p], x_ref, rtol=1e-10, atol=1e-12)
        r = (t[p] + A[p] @ x_ref) * w[:, None]
        np.testing.assert_allclose(rel[p], np.linalg.norm(r, axis=0) / np.linalg.norm(t[p] * w[:, None], axis=0))
    B = rng.normal(size=(30, 4)) @ rng.normal(size=(4, 9))  # rank 4
    rank, s, vt = stacked_rank(B, vectors=True)
    assert rank == 4 and s[0] == 1.0 and vt.shape == (9, 9)
    assert stacked_rank(B, np.zeros(9, bool))[0] == 0


def study_maps(n=9):
    m = machines()["paper"]
    model = ErrorModel(m)
    g = accuracy.study_grid(m, "orientation", n)
    return model(g.poses[g.reachable]).J, model.sigmas


BASELINE_MEAN_QUADRATURE_RTOL = 1e-8
"""The baseline's mean came from a 20 x 20 Gauss rule on the sphere, accurate to about 1e-10 on
these maps (1e-6 near rank-1 covariances); the mean is now exact (Carlson's R_G, checked against
an independent 1-D integral in test_accuracy), so it agrees with the baseline to the rule's error."""


def test_exact_statistics_equal_the_baseline():
    J, sig = study_maps()
    accuracy.clear_cache()
    new, old = accuracy.exact_stats(J, sig), old_accuracy.exact_stats(J, sig)
    for name in old:
        for key in old[name]:
            rtol = BASELINE_MEAN_QUADRATURE_RTOL if key == "mean" else 1e-12
            np.testing.assert_allclose(new[name][key], old[name][key], rtol=rtol, atol=0)


@pytest.mark.parametrize("n_samples", [1, 4095, 20_000, 30_001])
def test_monte_carlo_is_bit_for_bit_the_baseline(n_samples):
    """Both percentile paths (every value kept; the tail only), a short last block, one sample.

    One sample alone is now multiplied as two (``accuracy._squared_norms``): the baseline's
    matrix-vector product rounded with the number of poses sharing it, so its values moved with the
    chunking; they agree with the new ones to a few ulps (ONE_SAMPLE_RTOL)."""
    J, sig = study_maps(5)
    accuracy.clear_cache()
    new = accuracy.monte_carlo(J, sig, n_samples, seed=5)
    old = old_accuracy.monte_carlo(J, sig, n_samples, seed=5)
    for name in old:
        for key in old[name]:
            if n_samples == 1:
                np.testing.assert_allclose(new[name][key], old[name][key], rtol=ONE_SAMPLE_RTOL, atol=0)
            else:
                np.testing.assert_array_equal(new[name][key], old[name][key])


ONE_SAMPLE_RTOL = 2.0**-50
"""A few ulps: the rounding of one matrix-vector product against that of a matrix product."""


def test_monte_carlo_fallback_is_bit_for_bit_the_baseline(monkeypatch):
    """Where too few samples pass the threshold the pose is redone in full: the same numbers."""
    J, sig = study_maps(5)
    high = accuracy._tail_thresholds
    monkeypatch.setattr(accuracy, "_tail_thresholds",
                        lambda *a: {k: 3.0 * v for k, v in high(*a).items()})  # nobody passes
    accuracy.clear_cache()
    new = accuracy.monte_carlo(J[:6], sig, 25_000, seed=2)
    old = old_accuracy.monte_carlo(J[:6], sig, 25_000, seed=2)
    for name in old:
        for key in old[name]:
            np.testing.assert_array_equal(new[name][key], old[name][key])


def test_stored_statistics_are_copies():
    J, sig = study_maps(5)
    accuracy.clear_cache()
    a = accuracy.monte_carlo(J, sig, 3000, seed=1)
    a["sigma_T"]["mean"][:] = -1.0  # the caller's copy
    b = accuracy.monte_carlo(J, sig, 3000, seed=1)  # stored
    accuracy.clear_cache()
    c = accuracy.monte_carlo(J, sig, 3000, seed=1)  # computed
    for name in b:
        for key in b[name]:
            np.testing.assert_array_equal(b[name][key], c[name][key])
    assert np.all(b["sigma_T"]["mean"] > 0)


_ID = {}


def identifications():
    if not _ID:
        m = machines()["paper"]
        for label, ident, model in (("new", identification, ErrorModel(m)),
                                    ("old", old_identification, old_errors.ErrorModel(m))):
            poses = ident.sample_poses(m, 5)
            proj = ident.projection_method(model, poses)
            _ID[label] = {"model": model, "projection": proj,
                          "modified": ident.modified_projection_method(model, poses, projection=proj),
                          "actuators": ident.modified_projection_method(model, poses, projection=proj,
                                                                        parallel_rule="actuators"),
                          "machine": ident.machine_method(model, poses)}
    return _ID


@pytest.mark.parametrize("method", ["projection", "modified", "actuators", "machine"])
def test_identification_equals_the_baseline(method):
    new, old = identifications()["new"][method], identifications()["old"][method]
    assert new.compensable == old.compensable and new.noncompensable == old.noncompensable
    for key in ("transformable", "combined", "strain_inducing", "not_identifiable", "no_effect"):
        if key in old.extra:
            got, want = new.extra[key], old.extra[key]
            assert (set(got) == set(want)) if key == "transformable" else (got == want), key
    for name, ev in old.evidence.items():  # decisions and the numbers that are not round-off
        for key in ("within_strokes_at_typical_pose", "has_effect", "identifiable", "module"):
            if key in ev:
                assert new.evidence[name][key] == ev[key], (name, key)
        if ev.get("within_strokes_at_typical_pose") is not None:
            np.testing.assert_allclose(new.evidence[name]["dd_at_tolerance_m"], ev["dd_at_tolerance_m"],
                                       rtol=1e-9, atol=1e-15)


def test_correction_tables_equal_the_baseline():
    ids = identifications()
    new = identification.correction_tables(ids["new"]["model"], ids["new"]["modified"], levels=(0.01, 0.1))
    old = old_identification.correction_tables(ids["old"]["model"], ids["old"]["modified"], levels=(0.01, 0.1))
    for key in old:
        assert [r["error"] for r in new[key]] == [r["error"] for r in old[key]]
        for a, b in zip(new[key], old[key], strict=True):
            for k in b:
                if k.startswith("dd_") or k == "first_order_um":
                    np.testing.assert_allclose(a[k], b[k], rtol=1e-9, atol=1e-9)  # um
            assert abs(a["residual_after_correction"] - b["residual_after_correction"]) < 1e-9


def test_compensation_tables_equal_the_baseline():
    ids = identifications()
    tables = {}
    for label, comp in (("new", compensation), ("old", old_compensation)):
        ident = {"projection": ids[label]["projection"], "modified": ids[label]["modified"]}
        tables[label] = comp.compensation_study(ids[label]["model"], ident, "position", method="exact", n=5).table()
    for method, row in tables["old"].items():
        for key, stats in row.items():
            if isinstance(stats, dict):
                for stat, value in stats.items():
                    np.testing.assert_allclose(tables["new"][method][key][stat], value, rtol=1e-9, atol=1e-7,
                                               err_msg=f"{method} {key} {stat}")  # um, deg, %: 1e-7 is round-off
            else:
                assert tables["new"][method][key] == stats


@pytest.mark.parametrize("shape", [(), (7,), (20, 30)])
def test_rotations_equal_the_baseline_bit_for_bit(shape):
    """Eq (A3) written out for R_x R_y is the matrix product exactly: the same bits as before."""
    psi, theta, phi = np.random.default_rng(len(shape)).uniform(-3.2, 3.2, (3,) + shape)
    for name in ("rot_x", "rot_y", "rot_z"):
        np.testing.assert_array_equal(getattr(screws, name)(psi), getattr(old_screws, name)(psi))
    np.testing.assert_array_equal(screws.rotation_xyz(psi, theta, phi), old_screws.rotation_xyz(psi, theta, phi))
    np.testing.assert_array_equal(screws.rotation_xyz(psi, 0.2, phi), old_screws.rotation_xyz(psi, 0.2, phi))
