"""Compensation of each method's compensable set (hkmu.statistics.compensation)."""

import numpy as np
import pytest

from hkmu.geometry.kinematics import inverse_kinematics
from hkmu.geometry.machine_file import load_machine
from hkmu.model.errors import ErrorModel
from hkmu.model.validation import random_reachable_poses
from hkmu.statistics.accuracy import accuracy_study
from hkmu.statistics.compensation import (
    compensated_sets,
    compensation_study,
    exact_machine_compensation,
    residual_maps,
)
from hkmu.statistics.gaussian_norm import twist_covariance
from hkmu.statistics.identification import modified_projection_method, projection_method, sample_poses

_S = {}


def setup():
    if not _S:
        model = ErrorModel(load_machine())
        poses = sample_poses(model.machine, 5)
        proj = projection_method(model, poses)
        _S.update(model=model, ident={"projection": proj,
                                      "modified": modified_projection_method(model, poses, projection=proj)})
    return _S


def _weighted_ms(model, R):
    """E |w r|^2 per pose for residual maps R (P, 6, n): rotations times L."""
    L = model.couple_length
    w = np.array([L, L, L, 1, 1, 1])
    C = twist_covariance(R * w[:, None], model.sigmas)
    return np.trace(C, axis1=-2, axis2=-1)


@pytest.mark.parametrize("zero_offsets", [True, False])
def test_residuals_never_exceed_the_uncompensated_error(zero_offsets):
    s = setup()
    model = s["model"]
    poses = random_reachable_poses(model.machine, 40, seed=21)
    ik = inverse_kinematics(model.machine, poses)
    maps = residual_maps(model, ik, compensated_sets(model, s["ident"], zero_offsets))
    none = _weighted_ms(model, maps.R["none"])
    for method in ("projection", "modified", "machine"):
        assert np.all(_weighted_ms(model, maps.R[method]) <= none * (1 + 1e-12)), method
    # the whole machine is at least as good as both paper methods
    machine = _weighted_ms(model, maps.R["machine"])
    assert np.all(machine <= _weighted_ms(model, maps.R["modified"]) + 1e-30)
    assert np.all(_weighted_ms(model, maps.R["modified"]) <= _weighted_ms(model, maps.R["projection"]) * (1 + 1e-12))


def test_machine_compensation_is_complete_to_first_order():
    s = setup()
    model = s["model"]
    ik = inverse_kinematics(model.machine, random_reachable_poses(model.machine, 20, seed=22))
    maps = residual_maps(model, ik, compensated_sets(model, s["ident"]))
    assert np.abs(maps.R["machine"]).max() < 1e-9 * np.abs(maps.R["none"]).max()
    assert maps.D["machine"].shape == (20, 5, 94)


def test_exact_nonlinear_machine_compensation():
    model = setup()["model"]
    out = exact_machine_compensation(model, random_reachable_poses(model.machine, 3, seed=23), n_machines=5)
    before, first, iterated = out["uncompensated"], out["first_order_correction"], out["iterated_correction"]
    assert first[0] < 1e-2 * before[0] and first[1] < 1e-2 * before[1]  # what is left is second order
    assert iterated[0] < 1e-6 and iterated[1] < 1e-9  # um and deg: exact to round-off


def test_study_uses_the_same_machines_as_the_accuracy_study():
    s = setup()
    comp = compensation_study(s["model"], s["ident"], "orientation", method="mc", samples=3000, seed=4, n=5)
    acc = accuracy_study(s["model"], "orientation", method="mc", samples=3000, seed=4, n=5)
    np.testing.assert_allclose(comp.stats["none"]["sigma_T"]["mean"], acc.stats["sigma_T"]["mean"], rtol=1e-12)
    tab = comp.table()
    assert tab["none"]["sigma_T_um"]["mean"] == pytest.approx(acc.summary()["sigma_T_um"]["mean"], rel=1e-12)
    assert tab["machine"]["sigma_T_um"]["mean"] < 1e-6 * tab["none"]["sigma_T_um"]["mean"]
    assert tab["projection"]["sigma_T_um"]["improvement_over_projection_mean_pct"] == pytest.approx(0.0)


def test_every_method_samples_its_residual_maps_as_the_plain_monte_carlo():
    """The concentrated products (accuracy.concentrate_columns) give the statistics of the residual
    maps themselves: the same machines, round-off apart."""
    from hkmu.statistics.accuracy import monte_carlo, study_grid

    s = setup()
    model = s["model"]
    comp = compensation_study(model, s["ident"], "orientation", method="mc", samples=30_000, seed=3, n=5)
    g = study_grid(model.machine, "orientation", 5)
    ik = inverse_kinematics(model.machine, g.poses[g.reachable], check=False)
    maps = residual_maps(model, ik, compensated_sets(model, s["ident"], True))
    for method in ("projection", "modified"):
        plain = monte_carlo(maps.R[method], model.sigmas, 30_000, seed=3)
        for name in ("sigma_T", "sigma_R"):
            for key in ("mean", "rms", "p", "max"):
                np.testing.assert_allclose(comp.stats[method][name][key][g.reachable], plain[name][key],
                                           rtol=1e-11, atol=1e-12 * plain[name][key].max())


def test_exact_and_monte_carlo_compensation_agree():
    s = setup()
    a = compensation_study(s["model"], s["ident"], "position", method="mc", samples=20000, seed=2, n=5).table()
    b = compensation_study(s["model"], s["ident"], "position", method="exact", n=5).table()
    for m in ("none", "projection", "modified"):
        assert a[m]["sigma_T_um"]["mean"] == pytest.approx(b[m]["sigma_T_um"]["mean"], rel=0.02)


def test_stroke_limits_bind_at_the_gantry_ends():
    s = setup()
    res = compensation_study(s["model"], s["ident"], "position", method="exact", n=5)
    g = res.grid
    x_end = np.isclose(np.abs(g.poses[..., 2]), 0.10)
    assert res.stroke_limited["machine"][g.reachable & x_end].all()
    # away from the stroke ends a 3-sigma correction (a few um) fits easily
    interior = g.reachable & (np.abs(g.poses[..., 2]) < 0.09) & (np.abs(g.poses[..., 3]) < 0.09)
    assert interior.any() and not res.stroke_limited["machine"][interior].any()
    assert not res.stroke_limited["none"].any()


def test_stroke_exceedance_against_a_hand_margin():
    """A pose 1 um inside the x stroke end: limited; 1 mm inside: not (corrections are a few um)."""
    from hkmu.statistics.compensation import stroke_exceedance

    s = setup()
    model = s["model"]
    poses = np.array([[0.0, 0.0, 0.1 - 1e-6, 0.0, 0.25], [0.0, 0.0, 0.1 - 1e-3, 0.0, 0.25]])
    ik = inverse_kinematics(model.machine, poses)
    D = residual_maps(model, ik, compensated_sets(model, s["ident"])).D["machine"]
    assert stroke_exceedance(model, ik, D).tolist() == [True, False]
