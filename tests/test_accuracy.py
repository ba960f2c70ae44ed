"""Composite error indices, exact and Monte Carlo statistics, variance shares (hkmu.statistics.accuracy)."""

import copy
import json

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy import stats as scipy_stats
from scipy.integrate import quad

from hkmu.cli.app import main
from hkmu.geometry.machine import MachineFileError
from hkmu.geometry.machine_file import load_machine, load_tolerances, machine_from_dict
from hkmu.model.errors import ErrorModel
from hkmu.statistics.accuracy import (
    accuracy_study,
    cei,
    concentrate_columns,
    monte_carlo,
    row_plan,
    study_grid,
    variance_shares,
)
from hkmu.statistics.gaussian_norm import PERCENTILE, exact_norm_stats, exact_stats

_M = {}


def model():
    if "m" not in _M:
        _M["m"] = ErrorModel(load_machine())
    return _M["m"]


def small_maps(n=5, workspace="orientation"):
    g = study_grid(model().machine, workspace, n)
    return g, model()(g.poses[g.reachable]).J


def test_cei_is_eq_25():
    t = np.array([0.3, 0.4, 0.0, 3.0, 4.0, 12.0])  # (omega, v)
    sT, sR = cei(t)
    assert sT == pytest.approx(13.0) and sR == pytest.approx(0.5)


def _mean_1d(lam):
    """E|x| by a 1-D integral, independent of the sphere rule.

    With the Laplace transform of |x|^2 (a sum of lam_i chi^2_1 variables),
    E|x| = 1/(2 sqrt(pi)) int_0^inf (1 - prod_i (1 + 2 s lam_i)^(-1/2)) s^(-3/2) ds.
    """
    f = lambda s: (1 - np.prod([(1 + 2 * s * x) ** -0.5 for x in lam])) * s**-1.5  # noqa: E731
    return quad(f, 0, np.inf, limit=400)[0] / (2 * np.sqrt(np.pi))


@given(st.lists(st.floats(0.0, 1.0), min_size=3, max_size=3).filter(lambda v: max(v) > 1e-3),
       st.integers(0, 2**31))
def test_exact_mean_matches_the_1d_integral(lam, seed):
    Q = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))[0]
    C = Q @ np.diag(lam) @ Q.T
    assert float(exact_norm_stats(C)["mean"]) == pytest.approx(_mean_1d(lam), rel=1e-6)


_P = PERCENTILE / 100.0
CLOSED_FORM_PERCENTILES = [
    ([1.0, 1.0, 1.0], np.sqrt(scipy_stats.chi2.ppf(_P, 3)), 1e-12),  # chi with 3 degrees of freedom
    ([0.0, 1.0, 1.0], np.sqrt(-2.0 * np.log1p(-_P)), 3e-11),  # Rayleigh
    ([0.0, 0.0, 4.0], 2.0 * scipy_stats.norm.ppf(0.5 + _P / 2.0), 2e-9),  # |N(0, 2^2)|: about 3 sigma
]
"""Covariances whose norm has a closed-form distribution, its percentile and the accuracy the sphere
rule reaches (singular covariances converge more slowly: 1.2e-11 for rank 2, 9.2e-10 for rank 1)."""


@pytest.mark.parametrize("lam,exact,rtol", CLOSED_FORM_PERCENTILES)
def test_exact_percentile_against_closed_forms(lam, exact, rtol):
    assert float(exact_norm_stats(np.diag(lam))["p"]) == pytest.approx(exact, rel=rtol)


def test_exact_percentile_against_sampling():
    """No closed form for an anisotropic covariance: the share of 2e6 sampled norms below the exact
    percentile is the percentile's probability within 5 of its binomial standard errors (1.8e-4 in
    probability, distribution-free: a percentile 1 % low or 0.5 % high fails)."""
    lam = np.array([1.0, 0.1, 0.01])
    n = 2_000_000
    z = np.random.default_rng(3).standard_normal((n, 3))
    r = float(exact_norm_stats(np.diag(lam))["p"])
    share = np.count_nonzero((z * z) @ lam <= r * r) / n
    assert abs(share - _P) < 5 * np.sqrt(_P * (1 - _P) / n)


def test_monte_carlo_agrees_with_exact_within_standard_error():
    _, J = small_maps()
    mc = monte_carlo(J, model().sigmas, 50_000, seed=1)
    ex = exact_stats(J, model().sigmas)
    for name in ("sigma_T", "sigma_R"):
        z = (mc[name]["mean"] - ex[name]["mean"]) / mc[name]["sem"]
        assert np.abs(z).max() < 4.5
        np.testing.assert_allclose(mc[name]["rms"], ex[name]["rms"], rtol=0.02)
        np.testing.assert_allclose(mc[name]["p"], ex[name]["p"], rtol=0.04)
        assert np.all(mc[name]["max"] >= mc[name]["p"])


def test_results_do_not_depend_on_chunk_size_or_threads():
    _, J = small_maps()
    for n in (3000, 30_000):  # full partition and tail-selection paths
        a = monte_carlo(J, model().sigmas, n, seed=7, chunk=3, workers=2)
        b = monte_carlo(J, model().sigmas, n, seed=7, chunk=50, workers=1)
        for name in a:
            for key in a[name]:
                np.testing.assert_allclose(a[name][key], b[name][key], rtol=1e-12, atol=0)


def test_tail_selected_percentile_is_the_sample_quantile():
    from hkmu.statistics.accuracy import draw_samples

    _, J = small_maps(3)
    n = 30_000
    mc = monte_carlo(J, model().sigmas, n, seed=2)
    D = draw_samples(model().sigmas, n, seed=2)
    t = np.einsum("pij,nj->pni", J, D)
    np.testing.assert_allclose(mc["sigma_T"]["p"], np.quantile(np.linalg.norm(t[..., 3:], axis=-1), 0.9973, axis=1),
                               rtol=1e-12)


@pytest.mark.parametrize("workspace", ["orientation", "position"])
def test_maps_are_symmetric(workspace):
    """Orientation maps mirror about psi = 0, position maps about x0 = 0 (the first grid axis)."""
    res = accuracy_study(model(), workspace, method="exact", n=9)
    np.testing.assert_array_equal(res.grid.reachable, res.grid.reachable[:, ::-1, :])
    for name in ("sigma_T", "sigma_R"):
        for key in ("mean", "p"):
            a = res.stats[name][key]
            np.testing.assert_allclose(a, a[:, ::-1, :], rtol=1e-9, equal_nan=True)


def test_sigma_scales_with_a_common_tolerance_factor():
    raw = copy.deepcopy(model().machine.raw)
    tol = raw["tolerances"]
    for key in ("position_m", "angle_deg"):
        tol[key] = {k: 2.5 * v for k, v in tol[key].items()}
    tol["zero_offset_m"] *= 2.5
    scaled = ErrorModel(machine_from_dict(raw))
    _, J = small_maps(4)
    a = monte_carlo(J, model().sigmas, 2000, seed=5)
    b = monte_carlo(J, scaled.sigmas, 2000, seed=5)
    for name in a:
        np.testing.assert_allclose(b[name]["mean"], 2.5 * a[name]["mean"], rtol=1e-12)
    ea, eb = exact_stats(J, model().sigmas), exact_stats(J, scaled.sigmas)
    np.testing.assert_allclose(eb["sigma_T"]["p"], 2.5 * ea["sigma_T"]["p"], rtol=1e-9)


def test_variance_shares_sum_to_one():
    _, J = small_maps(4)
    sh = variance_shares(J, model().sigmas)
    np.testing.assert_allclose(sh["sigma_T"].sum(-1), 1.0, rtol=1e-12)
    np.testing.assert_allclose(sh["sigma_R"].sum(-1), 1.0, rtol=1e-12)
    ex = exact_stats(J, model().sigmas)
    np.testing.assert_allclose(np.sqrt(sh["var_T"]), ex["sigma_T"]["rms"], rtol=1e-12)
    res = accuracy_study(model(), "position", method="exact", n=4)
    c = res.summary()["contributions"]
    assert c["parallel"] + c["serial"] == pytest.approx(1.0)
    assert sum(res.shares["sigma_R"]) == pytest.approx(1.0)


def test_unreachable_poses_are_masked_and_counted():
    res = accuracy_study(model(), "position", method="exact", n=9)
    s = res.summary()
    assert s["masked"] == int((~res.grid.reachable).sum()) > 0  # |y0| > 0.10 m exceeds the gantry stroke
    assert s["masked"] + s["evaluated"] == res.grid.reachable.size
    assert np.all(np.isnan(res.stats["sigma_T"]["mean"][~res.grid.reachable]))


def test_tolerance_files(tmp_path):
    m = model().machine
    f = tmp_path / "tol.toml"
    f.write_text("[tolerances]\nangle_deg = 0.1\n")
    m2 = load_tolerances(m, f)
    assert m2.tolerances.angle["serial"] == pytest.approx(np.radians(0.1))
    assert m2.tolerances.position == m.tolerances.position
    c = tmp_path / "tol.csv"
    c.write_text("name,tolerance\ndpsi_3_1,0.2\ndx_1_1,1e-4\n")
    m3 = load_tolerances(m, c)
    em = ErrorModel(m3)
    assert em.tolerances[em.names.index("dpsi_3_1")] == pytest.approx(np.radians(0.2))
    assert em.tolerances[em.names.index("dx_1_1")] == pytest.approx(1e-4)
    c.write_text("dq_1_1,1\n")
    with pytest.raises(MachineFileError, match=r"tol\.csv: line 1: 'dq_1_1' is not an error name"):
        load_tolerances(m, c)


@pytest.mark.background("accuracy_contract", ["accuracy", "--workspace", "orientation", "--samples", "2000", "--grid",
                                              "5", "--json", "--out", "{out}", "--quiet"])
def test_accuracy_cli_contract(job):
    code, stdout, _ = job.run()
    out = json.loads(stdout)
    folder = job.out
    assert code == 0
    for key in ("workspace", "method", "samples", "sigma_T_um", "sigma_R_deg", "planes", "masked", "evaluated",
                "contributions"):
        assert key in out
    assert set(out["planes"]) == {"0.15", "0.25", "0.35"}
    assert {"mean", "max"} <= set(out["sigma_T_um"]) and {"parallel", "serial", "top"} <= set(out["contributions"])
    assert (folder / "orientation_cei_maps.png").exists() and (folder / "orientation_grid.csv").exists()


def test_accuracy_cli_bad_input(capsys, tmp_path):
    code = main(["accuracy", "--workspace", "position", "--samples", "0", "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err
    assert code == 2 and "--samples: must be in" in err and not (tmp_path / "x").exists()


@pytest.mark.parametrize("lam", [[0.0, 1.0, 5e-5], [1e-3, 0.5, 0.7], [0.0, 0.0, 1.0], [1.0, 1.0, 1.0]])
def test_exact_mean_is_exact_near_rank_one(lam):
    """Carlson's R_G gives the mean to the 1-D integral's accuracy where a sphere rule loses
    digits (2.9e-6 for the first case with the old 20 x 20 rule)."""
    from hkmu.statistics.gaussian_norm import norm_mean

    assert float(norm_mean(np.array(lam))) == pytest.approx(_mean_1d(lam), rel=1e-10)


def test_exact_mean_gradient_against_finite_differences():
    from hkmu.statistics.gaussian_norm import norm_mean, norm_mean_gradient

    lam = np.array([[0.3, 0.2, 0.01], [1.0, 1e-3, 0.5], [2.0, 2.0, 2.0]])
    grad = norm_mean_gradient(lam)
    h = 1e-5 * lam.min(axis=1)  # central differences: truncation (h / lambda)^2, round-off 1e-16 / h
    for i in range(3):
        up, dn = lam.copy(), lam.copy()
        up[:, i] += h
        dn[:, i] -= h
        assert np.allclose((norm_mean(up) - norm_mean(dn)) / (2 * h), grad[:, i], rtol=1e-7)


def test_the_last_standard_normal_draws_are_kept_and_give_the_same_machines(monkeypatch):
    import hkmu.statistics.accuracy as acc

    acc.clear_cache()
    sig = np.linspace(1e-6, 1e-5, 7)
    first = acc.draw_samples(sig, 5000, seed=4)
    Z = acc.standard_normals(5000, 7, seed=4)
    assert acc.standard_normals(5000, 7, seed=4) is Z and not Z.flags.writeable  # kept, and nobody can change it
    acc.clear_cache()
    assert np.array_equal(acc.draw_samples(sig, 5000, seed=4), first)  # the same machines drawn afresh
    assert np.array_equal(first, acc.standard_normals(5000, 7, seed=4) * sig)
    assert not np.array_equal(acc.standard_normals(5000, 7, seed=5), Z)
    monkeypatch.setattr(acc, "NORMALS_KEPT_BYTES", 1000)
    assert acc.standard_normals(5000, 7, seed=6) is not acc.standard_normals(5000, 7, seed=6)  # too big to keep


def _residual_like(J, columns, seed=0):
    """Maps J (P, 6, n) whose ``columns`` are projected off five random directions per pose:
    rank 1 in those columns, like a residual after compensation by the five actuators."""
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((len(J), 6, 5))
    P = np.eye(6) - A @ np.linalg.pinv(A)
    R = J.copy()
    R[..., columns] = P @ J[..., columns]
    return R


@given(st.integers(0, 2**32 - 1), st.integers(1, 93))
def test_concentrated_columns_keep_both_twist_norms(seed, n_columns):
    if "maps4" not in _M:
        _M["maps4"] = small_maps(4)[1]
    J = _M["maps4"]
    columns = np.zeros(J.shape[-1], bool)
    columns[np.random.default_rng(seed).permutation(J.shape[-1])[:n_columns]] = True
    R = _residual_like(J, columns, seed)
    rotated, support = concentrate_columns(R, columns, 1e-12 * np.abs(J).max())
    assert support is not None
    np.testing.assert_array_equal(rotated[:, ~support], 0.0)  # exact zeros where the support says so
    assert not support[[1, 2, 4, 5]][:, columns].any()  # rank 1 (or 0) in each part: only its first row uses them
    x = np.random.default_rng(seed + 1).standard_normal((J.shape[-1], 7))
    for part in (slice(0, 3), slice(3, 6)):
        np.testing.assert_allclose(np.linalg.norm(rotated[:, part] @ x, axis=1),
                                   np.linalg.norm(R[:, part] @ x, axis=1), rtol=1e-12, atol=1e-12 * np.abs(R).max())


def test_row_plan_groups_nested_supports_and_falls_back_to_one_product():
    support = np.ones((6, 5), bool)
    assert row_plan(support).dense
    support[[1, 2, 4, 5], :2] = False
    support[3, 0] = False
    plan = row_plan(support)
    assert plan.groups == (((0,), 5), ((3,), 4), ((1, 2, 4, 5), 3))
    np.testing.assert_array_equal(support[:, plan.order].sum(axis=1), [5, 3, 3, 4, 3, 3])
    support[0, 4] = False  # rows 0 and 3 now miss different columns: not nested
    assert row_plan(support).dense


def test_monte_carlo_of_concentrated_maps_equals_the_plain_products():
    J = small_maps()[1][::4]  # a dozen poses across the grid
    columns = np.arange(J.shape[-1]) % 3 == 0
    R = _residual_like(J, columns)
    rotated, support = concentrate_columns(R, columns, 1e-12 * np.abs(J).max())
    for n in (3000, 30_000):  # full partition and tail-selection paths
        plain = monte_carlo(R, model().sigmas, n, seed=4)
        fast = monte_carlo(rotated, model().sigmas, n, seed=4, support=support, chunk=7)
        for name in plain:
            for key in plain[name]:
                np.testing.assert_allclose(fast[name][key], plain[name][key], rtol=1e-12, atol=0)
    with pytest.raises(ValueError, match="not zero outside the given support"):
        monte_carlo(R, model().sigmas, 100, support=support)


def test_concentrated_maps_redone_in_full_give_the_plain_products(monkeypatch):
    """Where too few samples pass the threshold a pose is redone in full (``_all_values``): with the
    columns in the plan's order, as in the tallies."""
    import hkmu.statistics.accuracy as accuracy

    J = small_maps()[1][::8]
    columns = np.arange(J.shape[-1]) % 4 == 1
    R = _residual_like(J, columns, seed=3)
    rotated, support = concentrate_columns(R, columns, 1e-12 * np.abs(J).max())
    high = accuracy._tail_thresholds
    monkeypatch.setattr(accuracy, "_tail_thresholds", lambda *a: {k: 3.0 * v for k, v in high(*a).items()})
    calls = []
    all_values = accuracy._all_values
    monkeypatch.setattr(accuracy, "_all_values", lambda *a: calls.append(1) or all_values(*a))
    accuracy.clear_cache()
    plain = monte_carlo(R, model().sigmas, 25_000, seed=6)
    fast = monte_carlo(rotated, model().sigmas, 25_000, seed=6, support=support)
    assert len(calls) == 2 * 2 * len(J)  # every pose, both indices, both runs
    for name in plain:
        for key in plain[name]:
            np.testing.assert_allclose(fast[name][key], plain[name][key], rtol=1e-12, atol=0)


def test_monte_carlo_of_maps_with_rows_that_are_zero():
    """Rows with no column at all (a residual whose compensated part has rank 0 in a block and no
    uncompensated column) multiply nothing and count as 0."""
    J = small_maps()[1][::4].copy()
    J[:, [1, 2, 4, 5]] = 0.0
    support = np.ones(J.shape[-2:], bool)
    support[[1, 2, 4, 5]] = False
    assert row_plan(support).groups == (((0, 3), J.shape[-1]), ((1, 2, 4, 5), 0))
    plain = monte_carlo(J, model().sigmas, 3000, seed=5)
    fast = monte_carlo(J, model().sigmas, 3000, seed=5, support=support)
    for name in plain:
        for key in plain[name]:
            np.testing.assert_allclose(fast[name][key], plain[name][key], rtol=1e-12, atol=0)


@pytest.mark.parametrize("samples", [3000, 30_000])  # full partition and tail-selection paths
def test_monte_carlo_of_one_index_is_the_run_of_both_bit_for_bit(samples):
    """Only the linear (sigma_T) or the angular (sigma_R) rows multiplied, at odd and even numbers of
    poses and chunks (the products of 3 rows per pose are padded to an even number of rows): exactly
    the floats of the run of both indices."""
    import hkmu.statistics.accuracy as acc

    J = small_maps()[1]
    sig = model().sigmas
    acc.clear_cache()
    both = monte_carlo(J, sig, samples, seed=8)
    for name in ("sigma_T", "sigma_R"):
        for rows, chunk in ((slice(None), 32), (slice(0, 1), 32), (slice(1, 8), 3), (slice(2, 27), 5)):
            acc.clear_cache()  # computed, not taken from the kept run of both
            one = monte_carlo(J[rows], sig, samples, seed=8, indices=(name,), chunk=chunk)
            assert list(one) == [name]
            for key in both[name]:
                assert np.array_equal(one[name][key], both[name][key][rows]), (name, rows, key)


def test_monte_carlo_of_one_index_with_a_support_and_from_the_kept_run():
    """With a row plan (concentrated maps) the groups of the other index's rows are left out, the
    statistics unchanged; a kept run of both indices gives one index without a new run."""
    import hkmu.statistics.accuracy as acc

    J = small_maps()[1][::4]
    columns = np.arange(J.shape[-1]) % 3 == 0
    rotated, support = concentrate_columns(_residual_like(J, columns), columns, 1e-12 * np.abs(J).max())
    plan = row_plan(support)  # (0, 3) and (1, 2, 4, 5): each group holds rows of both indices, all kept
    assert plan.restricted(("sigma_T",)).groups == plan.groups == plan.restricted(("sigma_R",)).groups
    assert row_plan(np.ones((6, 4), bool)).restricted(("sigma_T",)).groups == (((3, 4, 5), 4),)
    linear_fewer = J.copy()
    linear_fewer[:, 3:, columns] = 0.0
    support_fewer = np.ones(J.shape[-2:], bool)
    support_fewer[3:, columns] = False  # groups (0, 1, 2) and (3, 4, 5): each of one index
    plan = row_plan(support_fewer)
    for name, rows in (("sigma_T", {3, 4, 5}), ("sigma_R", {0, 1, 2})):
        kept = plan.restricted((name,))
        assert {r for group, _ in kept.groups for r in group} == rows
    for maps, supp in ((rotated, support), (linear_fewer, support_fewer)):  # the same chunks: a group of 3 rows
        acc.clear_cache()  # per pose makes odd products in both runs, whose last rows round by their count
        both = monte_carlo(maps, model().sigmas, 3000, seed=4, support=supp, chunk=7)
        for name in ("sigma_T", "sigma_R"):
            acc.clear_cache()
            one = monte_carlo(maps, model().sigmas, 3000, seed=4, support=supp, chunk=7, indices=(name,))
            assert all(np.array_equal(one[name][k], both[name][k]) for k in both[name])
    acc.clear_cache()
    both = monte_carlo(J, model().sigmas, 3000, seed=4)
    calls = []
    original = acc._monte_carlo
    try:
        acc._monte_carlo = lambda *a: calls.append(1) or original(*a)
        one = monte_carlo(J, model().sigmas, 3000, seed=4, indices=("sigma_R",))
    finally:
        acc._monte_carlo = original
    assert not calls and all(np.array_equal(one["sigma_R"][k], both["sigma_R"][k]) for k in both["sigma_R"])
    for bad in ((), ("sigma_X",)):
        with pytest.raises(ValueError, match="indices must be"):
            monte_carlo(J, model().sigmas, 100, indices=bad)
