"""Tolerance design: exact gradients, the allocation's optimality, costs and bounds, the paper fit, the CLI."""

import json
import math
import pickle

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import linprog, minimize

from conftest import background_job
from hkmu.cli.app import main
from hkmu.core.exceptions import DataFileError
from hkmu.design import tolerancing as tl
from hkmu.geometry.machine_file import load_machine, load_tolerances
from hkmu.model.errors import ErrorModel
from hkmu.statistics.accuracy import monte_carlo, variance_shares
from hkmu.statistics.gaussian_norm import exact_norm_stats, exact_stats

GRID = 7
"""A coarse grid (7 x 7 per plane) keeps the tests fast; the benchmark runs the paper's 21 x 21."""
SPEC_T = 60e-6
"""A spec between the best achievable (about 20 um) and the machine's tolerances (about 200 um)."""
SPEC_R = math.radians(0.02)


@pytest.fixture(scope="module")
def model():
    return ErrorModel(load_machine())


@pytest.fixture(scope="module")
def tmap(model):
    return tl.tool_error_map(model, n=GRID)


@pytest.fixture(scope="module")
def costs(model):
    return tl.default_costs(model.errors)


@pytest.fixture(scope="module")
def f(model):
    return model.machine.tolerances.sigma_fraction


def random_covariance(rng, P=40, n=6):
    G = rng.standard_normal((P, 3, n)) * np.exp(rng.normal(0, 1, (P, 1, n)))
    v = np.exp(rng.normal(0, 1, n))
    return G, v, np.einsum("pik,k,pjk->pij", G, v, G)


# ---------------------------------------------------------------------------------------
# statistics and their gradients
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("statistic,rtol", [("mean", 1e-6), (tl.P_KEY, 2e-5), ("rms", 1e-6)])
def test_gradient_against_finite_differences(statistic, rtol):
    rng = np.random.default_rng(3)
    G, v, C = random_covariance(rng)
    val, grad = tl.norm_stat_gradient(C, G, statistic)
    assert np.allclose(val, exact_norm_stats(C)[tl._STAT_KEY[statistic]], rtol=1e-12)
    for k in range(len(v)):
        h = 1e-5 * v[k]
        up, dn = v.copy(), v.copy()
        up[k] += h
        dn[k] -= h
        Cu, Cd = (np.einsum("pik,k,pjk->pij", G, w, G) for w in (up, dn))
        fd = (exact_norm_stats(Cu)[tl._STAT_KEY[statistic]] - exact_norm_stats(Cd)[tl._STAT_KEY[statistic]]) / (2 * h)
        assert np.allclose(grad[:, k], fd, rtol=rtol, atol=rtol * np.abs(grad).max())


def test_gradient_is_homogeneous():
    """Every statistic is 1/2-homogeneous in the variances: sum_k v_k dS/dv_k = S/2 (Euler)."""
    G, v, C = random_covariance(np.random.default_rng(4))
    for statistic in tl.STATISTICS:
        val, grad = tl.norm_stat_gradient(C, G, statistic)
        assert np.allclose(grad @ v, val / 2, rtol=1e-9)


@given(st.integers(0, 2**32 - 1), st.integers(1, 6))
def test_group_gradient_is_the_sum_of_the_error_gradients_over_the_group(seed, n_groups):
    """Variances equal within groups: the derivative by a group's variance is the sum of the
    derivatives by its errors' variances, from the group covariances alone."""
    rng = np.random.default_rng(seed)
    G, _, _ = random_covariance(rng, P=40)
    group_of = rng.integers(0, n_groups, G.shape[-1])
    G[:3, :, :] *= group_of == 0  # poses that only group 0 moves (a zero statistic if group 0 is empty)
    G[3:6, 1:, :] = 0.0  # rank-1 covariances (b vanishes on a great circle of the sphere rule)
    v_group = np.exp(rng.normal(0, 1, n_groups))
    C = np.einsum("pik,k,pjk->pij", G, v_group[group_of], G)
    C_groups = np.stack([G[:, :, group_of == g] @ np.swapaxes(G[:, :, group_of == g], -1, -2)
                         for g in range(n_groups)], axis=1)
    for statistic in tl.STATISTICS:
        val, grad = tl.norm_stat_gradient(C, G, statistic)
        val_g, grad_g = tl.norm_stat_group_gradient(C, C_groups, statistic)
        summed = np.stack([grad[:, group_of == g].sum(-1) for g in range(n_groups)], axis=-1)
        assert np.array_equal(val_g, val) and np.isfinite(grad_g).all()
        assert np.allclose(grad_g, summed, rtol=1e-12, atol=1e-12 * np.abs(summed).max())


def test_norm_values_match_exact_stats_and_the_screening_is_exact_above_the_threshold():
    _, _, C = random_covariance(np.random.default_rng(5), P=200)
    ref = exact_norm_stats(C)
    for statistic in tl.STATISTICS:
        assert np.allclose(tl.norm_values(C, statistic), ref[tl._STAT_KEY[statistic]], rtol=1e-12)
    threshold = np.median(ref["p"])
    screened = tl.norm_values(C, tl.P_KEY, threshold)
    above = ref["p"] > threshold
    assert np.allclose(screened[above], ref["p"][above], rtol=1e-12)
    assert np.all(screened >= ref["p"] * (1 - 1e-12))  # elsewhere an upper bound ...
    assert np.all((screened > threshold) == above)  # ... that keeps every comparison with the threshold


@given(st.lists(st.floats(1e-8, 1.0), min_size=3, max_size=3), st.floats(0.0, 6.0))
def test_percentile_over_rms_bounds(lam, spread):
    """``2.1722 <= p99.73 / RMS <= 3`` for any 3-D Gaussian (the screening bound, P_OVER_RMS)."""
    lam = np.array(lam) ** (1 + spread)
    s = exact_norm_stats(np.diag(lam)[None])
    ratio = s["p"][0] / s["rms"][0]
    assert tl.P_OVER_RMS[0] - 1e-4 <= ratio <= tl.P_OVER_RMS[1] + 1e-9


def test_convexity_claims_on_random_segments():
    """The mean is concave in the variances (the majorise-minimise steps are feasible); the mean and
    the percentile are convex in the tolerances (the allocation is a convex problem)."""
    rng = np.random.default_rng(6)
    G = rng.standard_normal((800, 3, 5))
    a, b = np.exp(rng.normal(0, 2, (2, 800, 5)))

    def stat(s, key, power):
        return exact_norm_stats(np.einsum("pik,pk,pjk->pij", G, s**power, G))[key]

    for lam in (0.2, 0.5, 0.8):
        m = lam * a + (1 - lam) * b
        for key in ("mean", "p"):  # convex in sigma
            assert np.all(stat(m, key, 2) <= (lam * stat(a, key, 2) + (1 - lam) * stat(b, key, 2)) * (1 + 1e-9))
        # concave in v
        assert np.all(stat(m, "mean", 1) >= (lam * stat(a, "mean", 1) + (1 - lam) * stat(b, "mean", 1)) * (1 - 1e-9))


# ---------------------------------------------------------------------------------------
# sensitivities
# ---------------------------------------------------------------------------------------


def test_monte_carlo_by_workspace_is_the_monte_carlo_of_both_grids(model, tmap):
    """Sampled workspace by workspace on the same machines, the statistics are bit for bit those of
    one run over both grids, and the accuracy study's results of a grid are reused as they are."""
    from hkmu.statistics.accuracy import monte_carlo
    from hkmu.statistics.memo import MEMO

    MEMO.clear()
    together = monte_carlo(tmap.M, model.sigmas, 3000, 4)
    parts = tmap.monte_carlo(model.sigmas, 3000, 4)
    for name in tl.INDICES:
        for key in together[name]:
            assert np.array_equal(parts[name][key], together[name][key]), (name, key)
    rows = tmap.workspace == 1
    alone = monte_carlo(tmap.M[rows], model.sigmas, 3000, 4)
    assert np.array_equal(alone["sigma_T"]["p"], together["sigma_T"]["p"][rows])


@pytest.fixture(scope="module")
def sens(model, tmap):
    return tl.sensitivities(model, tmap)


def test_study_gradients_against_finite_differences(model, tmap, sens):
    """Central differences for the averages; for the maxima the forward difference (the derivative for a
    larger tolerance: mirror poses tie at the maximum, where it has a kink)."""
    t = model.tolerances
    for k in (0, 3, 25, 50, 75, 90):  # positions, angles, limb 3, gantries, a zero offset
        h = 1e-6 * t[k]
        up, dn = t.copy(), t.copy()
        up[k] += h
        dn[k] -= h
        su, sd = tl.sensitivities(model, tmap, up), tl.sensitivities(model, tmap, dn)
        for scope in tl.SCOPES:
            for index in tl.INDICES:
                for stat in ("mean", tl.P_KEY):
                    v = {a: sens.values[scope][index][stat][a] for a in ("avg", "max")}
                    up_, dn_ = su.values[scope][index][stat], sd.values[scope][index][stat]
                    fd = {"avg": (up_["avg"] - dn_["avg"]) / (2 * h), "max": (up_["max"] - v["max"]) / h}
                    for agg in ("avg", "max"):
                        g = sens.gradients[scope][index][stat][agg][k]
                        assert g == pytest.approx(fd[agg], rel=1e-3, abs=1e-5 * v[agg] / t[k]), \
                            (k, scope, index, stat, agg)


def test_elasticities_add_up_to_one(sens):
    """Euler's identity for 1-homogeneous statistics; at least 1 for a maximum with tied poses."""
    for scope in tl.SCOPES:
        for index in tl.INDICES:
            for stat in ("mean", tl.P_KEY):
                assert sens.elasticity(scope, index, stat, "avg").sum() == pytest.approx(1.0, abs=1e-9)
                assert sens.elasticity(scope, index, stat, "max").sum() >= 1.0 - 1e-9


def test_shares_match_the_accuracy_module(model, tmap, sens):
    vs = variance_shares(tmap.M, model.sigmas)
    for index, var in (("sigma_T", "var_T"), ("sigma_R", "var_R")):
        pooled = (vs[index] * vs[var][:, None]).sum(0) / vs[var].sum()
        assert np.allclose(sens.shares["both"][index], pooled, atol=1e-12)


def test_sensitivity_json_is_ranked_and_complete(sens):
    d = sens.to_dict()
    assert len(d["errors"]) == 94 and [r["rank"] for r in d["errors"]] == list(range(1, 95))
    e = [r["elasticity"]["both"]["sigma_T"]["mean"]["avg"] for r in d["errors"]]
    assert e == sorted(e, reverse=True)
    first = d["errors"][0]
    assert set(first["derivative"]["orientation"]) == {"sigma_T_um", "sigma_R_deg"}
    assert ("tolerance_um" in first) != ("tolerance_deg" in first)
    json.dumps(d, allow_nan=False)


def test_machine_compensation_leaves_nothing_to_allocate(model, costs, f):
    tm = tl.tool_error_map(model, "compensation", "machine", n=5)
    sens = tl.sensitivities(model, tm)
    assert sens.values["both"]["sigma_T"]["mean"]["max"] < 1e-12
    alloc = tl.allocate(tm, costs, {"sigma_T": 1e-6}, "mean", f)
    assert alloc.feasible and np.all(alloc.at_bound == 1)  # every tolerance at its loosest bound


# ---------------------------------------------------------------------------------------
# costs and bounds
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("model_name", tl.COST_MODELS)
def test_cost_gradients(model, model_name, f):
    c = tl.default_costs(model.errors, model_name)
    t = c.reference * np.exp(np.random.default_rng(1).normal(0, 0.5, len(c.reference)))
    h = 1e-6 * t
    fd = (c.per_error(t + h) - c.per_error(t - h)) / (2 * h)
    assert np.allclose(c.gradient(t), fd, rtol=1e-6)
    v = tl.variances(t, f)
    val, g, H = c.in_variances(v, f)
    assert val == pytest.approx(c.value(t))
    hv = 1e-6 * v
    assert np.allclose(g, [(c.in_variances(v + hv * e, f)[0] - c.in_variances(v - hv * e, f)[0]) / (2 * hv[k])
                           for k, e in enumerate(np.eye(len(v)))], rtol=1e-5)
    assert np.allclose(H, (c.in_variances(v + hv, f)[1] - c.in_variances(v - hv, f)[1]) / (2 * hv), rtol=1e-5)
    assert np.all(H > 0)  # convex in the variances


def test_default_cost_models_agree_at_the_reference(model):
    rec, exp = (tl.default_costs(model.errors, m) for m in tl.COST_MODELS)
    ref = rec.reference
    assert np.allclose(rec.per_error(ref), exp.per_error(ref)) and np.allclose(rec.gradient(ref), exp.gradient(ref))
    assert set(rec.classes) == set(tl.DEFAULT_CLASSES)


def test_bounds_file_overrides(model, tmp_path):
    p = tmp_path / "b.toml"
    p.write_text('[classes.joint_orientation]\ntightest_deg = 0.01\nreciprocal = { a = 2.0, b = 0.1 }\n'
                 '[errors.dx_1_1]\nloosest_m = 1e-4\nweight = 3.0\n')
    c = tl.load_costs(p, model.errors)
    k_ang = model.names.index("dpsi_1_1")
    k_x = model.names.index("dx_1_1")
    assert c.tightest[k_ang] == pytest.approx(math.radians(0.01))
    assert c.a[k_ang] == 2.0 and c.b[k_ang] == pytest.approx(0.1 * math.pi / 180)  # cost x deg -> cost x rad
    assert c.loosest[k_x] == 1e-4 and c.a[k_x] == 3.0 and c.b[k_x] == pytest.approx(3.0 * 50e-6)
    assert c.source == str(p)


@pytest.mark.parametrize("text,field", [
    ("[classes.bogus]\ntightest_m = 1e-6\n", "classes.bogus"),
    ("[classes.joint_position]\ntightest_deg = 1e-6\n", "classes.joint_position.tightest_deg"),
    ("[classes.joint_position]\ntightest_m = -1e-6\n", "classes.joint_position.tightest_m"),
    ("[classes.joint_position]\ntightest_m = 1e-3\nloosest_m = 1e-4\n", "classes.joint_position"),
    ("[errors.dx_9_9]\ntightest_m = 1e-6\n", "errors.dx_9_9"),
    ("[classes.zero_offset]\nreciprocal = { a = 1 }\n", "classes.zero_offset.reciprocal"),
    ("[other]\n", "other"),
    ("not toml [", "not valid TOML"),
])
def test_bad_bounds_files(model, tmp_path, text, field):
    p = tmp_path / "b.toml"
    p.write_text(text)
    with pytest.raises(DataFileError) as exc:
        tl.load_costs(p, model.errors)
    assert f"{p}: {field}" in str(exc.value) and "\n" not in str(exc.value)


# ---------------------------------------------------------------------------------------
# allocation
# ---------------------------------------------------------------------------------------


def test_interior_point_against_slsqp():
    rng = np.random.default_rng(2)
    n, m = 8, 30
    A = np.abs(rng.standard_normal((m, n))) / n
    lo, hi = np.full(n, 0.05), np.full(n, 20.0)
    w = np.exp(rng.normal(0, 1, n))

    def fun(x):
        return float((w / np.sqrt(x)).sum()), -0.5 * w / x**1.5, 0.75 * w / x**2.5

    x = tl._interior_point(fun, A, lo, hi, np.full(n, 0.1))
    ref = minimize(lambda x: fun(x)[0], np.full(n, 0.1), jac=lambda x: fun(x)[1], method="SLSQP",
                   bounds=list(zip(lo, hi, strict=True)),
                   constraints=[{"type": "ineq", "fun": lambda x: 1 - A @ x, "jac": lambda x: -A}],
                   options={"ftol": 1e-14, "maxiter": 1000})
    assert np.all(A @ x <= 1 + 1e-9) and np.all((x >= lo) & (x <= hi))
    assert fun(x)[0] == pytest.approx(ref.fun, rel=1e-8)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), m=st.integers(1, 400))
def test_the_working_set_interior_point_solves_the_full_problem(seed, m):
    """Started from the rows near active at x0 (possibly none), grown by the violated ones: the same
    solution as the interior point on every row, and feasible for every row."""
    rng = np.random.default_rng(seed)
    n = 8
    A = np.abs(rng.standard_normal((m, n))) * rng.uniform(0.02, 1.0, (m, 1)) / n
    lo, hi = np.full(n, 0.05), np.full(n, 20.0)
    w = np.exp(rng.normal(0, 1, n))

    def fun(x):
        return float((w / np.sqrt(x)).sum()), -0.5 * w / x**1.5, 0.75 * w / x**2.5

    x0 = np.full(n, 0.1)
    full = tl._interior_point(fun, A, lo, hi, x0)
    x = tl._working_set_interior_point(fun, A, lo, hi, x0)
    assert np.all(A @ x <= 1 + 1e-9) and np.all((x >= lo) & (x <= hi))
    assert fun(x)[0] == pytest.approx(fun(full)[0], rel=1e-9)
    np.testing.assert_allclose(x, full, rtol=1e-5)


ALLOCATION_CASES = [("mean", "reciprocal"), (tl.P_KEY, "exponential"), ("rms", "reciprocal")]
"""(statistic, cost model) of the allocations checked for optimality."""


def allocations_job(out) -> int:
    """The allocations of :data:`ALLOCATION_CASES` on the shipped machine (a background job; seconds
    each): pickled to ``out/allocations.pickle``."""
    model = ErrorModel(load_machine())
    tmap, f = tl.tool_error_map(model, n=GRID), model.machine.tolerances.sigma_fraction
    done = []
    for statistic, cost_model in ALLOCATION_CASES:
        costs = tl.default_costs(model.errors, cost_model)
        scale = {"mean": 1.0, tl.P_KEY: 2.6, "rms": 1.1}[statistic]
        spec = {"sigma_T": SPEC_T * scale, "sigma_R": SPEC_R * scale}
        done.append((tl.allocate(tmap, costs, spec, statistic, f), costs))
    (out / "allocations.pickle").write_bytes(pickle.dumps(done))
    return 0


ALLOCATIONS = pytest.mark.background("tolerancing_allocations", "test_tolerancing:allocations_job")


@pytest.fixture(scope="module", params=range(len(ALLOCATION_CASES)), ids=[s for s, _ in ALLOCATION_CASES])
def allocation(request):
    job = background_job("tolerancing_allocations")
    assert job.run()[0] == 0
    return pickle.loads((job.out / "allocations.pickle").read_bytes())[request.param]


@ALLOCATIONS
def test_allocation_is_feasible_at_every_pose(allocation, model, tmap, f):
    alloc, costs = allocation
    assert alloc.feasible
    assert np.all(alloc.tolerances >= costs.tightest * (1 - 1e-12)) and np.all(alloc.tolerances <= costs.loosest)
    exact = exact_stats(tmap.M, alloc.tolerances * f)  # the accuracy module's own statistics
    for index, limit in alloc.spec.items():
        assert exact[index][tl._STAT_KEY[alloc.statistic]].max() <= limit * (1 + 1e-9)
    assert max(alloc.worst[i] / s for i, s in alloc.spec.items()) == pytest.approx(1.0, abs=1e-6)  # it binds


@ALLOCATIONS
def test_allocation_passes_the_kkt_check(allocation):
    alloc, _ = allocation
    assert alloc.kkt["residual"] < 1e-5
    assert sum(len(r) for r in alloc.kkt["active"].values()) >= 1
    assert all(np.all(m >= 0) for m in alloc.kkt["multipliers"].values())


@ALLOCATIONS
def test_no_small_feasible_step_lowers_the_cost(allocation, tmap, f):
    """Linearised: no direction keeps the active constraints and the bounds and lowers the cost (an LP);
    nonlinear: small random steps, pulled back into the feasible set, never cost less."""
    alloc, costs = allocation
    t = alloc.tolerances
    v = tl.variances(t, f)
    rows = []
    for i, active in alloc.kkt["active"].items():
        if len(active):
            grad = tl.index_statistics(tmap, v, alloc.statistic, rows=active, indices=(i,))[i][1]
            rows.append(tl.to_tolerance_gradient(grad, t, f) * t / alloc.spec[i])
    A = np.concatenate(rows)
    lo = np.where(alloc.at_bound == -1, 0.0, -1.0)  # a step in log t, at most 1 in each coordinate
    hi = np.where(alloc.at_bound == 1, 0.0, 1.0)
    lp = linprog(costs.gradient(t) * t, A_ub=A, b_ub=np.zeros(len(A)), bounds=list(zip(lo, hi, strict=True)))
    assert lp.status == 0 and lp.fun >= -1e-5 * np.abs(costs.gradient(t) * t).sum()
    rng = np.random.default_rng(0)
    for _ in range(20):
        trial = np.clip(t * np.exp(rng.normal(0, 1e-3, len(t))), costs.tightest, costs.loosest)
        trial = tl._pull_inside(tmap, costs, trial, f, alloc.statistic, alloc.spec)
        vals = tl._all_values(tmap, trial, f, alloc.statistic)
        assert all(vals[i].max() <= s for i, s in alloc.spec.items())
        assert costs.value(trial) >= alloc.cost * (1 - 1e-9)


def test_solvers_agree(model, tmap, costs, f):
    spec = {"sigma_T": SPEC_T, "sigma_R": SPEC_R}
    mm = tl.allocate(tmap, costs, spec, "mean", f, solver="mm")
    sq = tl.allocate(tmap, costs, spec, "mean", f, solver="slsqp")
    assert mm.cost == pytest.approx(sq.cost, rel=1e-6)
    assert np.allclose(mm.tolerances, sq.tolerances, rtol=1e-3)


def test_allocation_is_cheaper_than_uniform_scaling(model, tmap, costs, f):
    spec = {"sigma_T": SPEC_T}
    alloc = tl.allocate(tmap, costs, spec, "mean", f)
    s = tl.uniform_scale(tmap, model.tolerances, spec, "mean", f)
    uniform = s * model.tolerances
    assert tl._all_values(tmap, uniform, f, "mean")["sigma_T"].max() == pytest.approx(SPEC_T, rel=1e-9)
    assert np.all((uniform >= costs.tightest) & (uniform <= costs.loosest))  # a feasible point of the problem
    assert alloc.cost < costs.value(uniform)


def test_infeasible_spec_reports_the_best_achievable(model, tmap, costs, f):
    alloc = tl.allocate(tmap, costs, {"sigma_T": 5e-6}, "mean", f)
    best = exact_stats(tmap.M, costs.tightest * f)["sigma_T"]["mean"].max()
    assert not alloc.feasible and np.all(alloc.at_bound == -1)
    assert alloc.worst["sigma_T"] == pytest.approx(best, rel=1e-12) and best > 5e-6


def test_design_meets_the_spec_in_monte_carlo_and_the_file_round_trips(model, tmap, costs, f, tmp_path):
    spec = {"sigma_T": SPEC_T}
    design = tl.design_tolerances(model, tmap, costs, spec, "mean", samples=8000, seed=3)
    assert design.feasible
    mc = monte_carlo(tmap.M, design.allocation.tolerances * f, 8000, seed=3)
    assert mc["sigma_T"]["mean"].max() <= SPEC_T * (1 + 1e-12)
    assert design.monte_carlo["uniform_worst"]["sigma_T"] <= SPEC_T * (1 + 1e-12)
    assert design.monte_carlo["worst"]["sigma_T"] == mc["sigma_T"]["mean"].max()  # the screening lost nothing
    d = design.to_dict()
    for key in ("tolerances", "cost", "uniform_cost", "uniform_scale", "feasible", "worst", "binding"):
        assert key in d
    assert d["saving_pct"] == pytest.approx(100 * (1 - d["cost"] / d["uniform_cost"]))
    json.dumps(d, allow_nan=False, default=float)
    path = tmp_path / "allocated.toml"
    path.write_text(tl.allocated_toml(design))
    loaded = ErrorModel(load_tolerances(model.machine, path))
    assert np.allclose(loaded.tolerances, design.allocation.tolerances, rtol=1e-14)
    assert exact_stats(tmap.M, loaded.sigmas)["sigma_T"]["mean"].max() <= SPEC_T * (1 + 1e-9)


@pytest.mark.parametrize("statistic", tl.STATISTICS)
def test_monte_carlo_estimates_leave_their_bounds_no_more_often_than_promised(statistic):
    """The interval of :func:`mc_estimate_bounds` at a loose ``eps`` against the scatter of the estimates
    over 400 independent runs of 2000 machines (each side at most eps, up to three standard errors)."""
    rng = np.random.default_rng(11)
    G, _, C = random_covariance(rng, P=4, n=5)
    C[3] = np.diag([4.0, 1e-4, 0.0]) * np.trace(C[0])  # nearly rank 1
    runs, n, eps = 400, 2000, 0.05
    lo, hi = tl.mc_estimate_bounds(C, statistic, n, eps=eps)
    assert np.all(lo < hi)
    L = np.linalg.cholesky(C + 1e-30 * np.eye(3))
    z = rng.standard_normal((runs * n, 3))
    r = np.stack([np.sqrt(((z @ Lp.T) ** 2).sum(-1)).reshape(runs, n) for Lp in L], axis=1)  # (runs, P, n)
    est = {"mean": lambda: r.mean(-1), "rms": lambda: np.sqrt((r**2).mean(-1)),
           tl.P_KEY: lambda: np.quantile(r, tl.PERCENTILE / 100.0, axis=-1)}[statistic]()
    allowed = eps + 3 * np.sqrt(eps * (1 - eps) / runs)
    assert np.all((est > hi).mean(0) <= allowed) and np.all((est < lo).mean(0) <= allowed)
    exact = exact_norm_stats(C)[tl._STAT_KEY[statistic]]
    assert np.all((lo <= exact) & (exact <= hi))


def test_the_monte_carlo_check_samples_only_poses_that_can_hold_the_largest_estimate(model, tmap, f):
    """The screened worst equals the worst over every pose bit for bit, at a fraction of the poses;
    a subset's statistics are the full run's at those poses."""
    t = model.tolerances * np.where(np.arange(len(model.tolerances)) % 3 == 0, 0.5, 1.0)
    for statistic in tl.STATISTICS:
        worst, sampled = tl._mc_worst(tmap, t, f, statistic, 20_000, 5, None)
        full = tmap.monte_carlo(t * f, 20_000, 5)
        assert worst == {i: float(np.max(full[i][tl._STAT_KEY[statistic]])) for i in tl.INDICES}
        assert sampled < tmap.n_poses
    rows = np.array([3, 1, tmap.n_poses - 1])
    part = tmap.monte_carlo(t * f, 20_000, 5, rows=rows)
    outside = np.setdiff1d(np.arange(tmap.n_poses), rows)
    assert all(np.array_equal(part[i][k][rows], full[i][k][rows]) and np.isnan(part[i][k][outside]).all()
               for i in part for k in part[i])
    assert tl.mc_candidate_rows(tmap, (t * f) ** 2, "mean", tl.MC_SCREEN_MIN_SAMPLES - 1).size == tmap.n_poses


def test_each_index_is_sampled_only_at_its_own_candidates(model, tmap, f):
    """Each index's candidate set holds the pose of its largest estimate over every pose, the union is
    :func:`mc_candidate_rows`, and one index sampled alone gives the full run's floats."""
    t = model.tolerances * np.where(np.arange(len(model.tolerances)) % 3 == 0, 0.5, 1.0)
    full = tmap.monte_carlo(t * f, 20_000, 5)
    for statistic in tl.STATISTICS:
        sets = tl.mc_candidate_sets(tmap, (t * f) ** 2, statistic, 20_000)
        for i in tl.INDICES:
            assert np.argmax(full[i][tl._STAT_KEY[statistic]]) in sets[i]
            assert 0 < sets[i].size < tmap.n_poses
        assert not np.array_equal(sets["sigma_T"], sets["sigma_R"])
        assert np.array_equal(tl.mc_candidate_rows(tmap, (t * f) ** 2, statistic, 20_000),
                              np.union1d(sets["sigma_T"], sets["sigma_R"]))
    rows = np.array([0, 5, tmap.n_poses - 2])
    for i in tl.INDICES:
        one = tmap.monte_carlo(t * f, 20_000, 5, rows=rows, indices=(i,))
        assert list(one) == [i] and all(np.array_equal(one[i][k][rows], full[i][k][rows]) for k in full[i])
    every = tl.mc_candidate_sets(tmap, (t * f) ** 2, "mean", tl.MC_SCREEN_MIN_SAMPLES - 1)
    assert all(np.array_equal(every[i], np.arange(tmap.n_poses)) for i in tl.INDICES)


@pytest.mark.parametrize("statistic", ["mean", "rms"])
def test_the_largest_estimate_dropping_poses_block_by_block_is_the_full_maximum(model, tmap, f, statistic):
    """Branch and bound over the sample blocks: the same float as the maximum over a full run at every
    pose, with fewer products than every pose x every block; chunks and threads change nothing."""
    from hkmu.statistics.accuracy import SAMPLE_BLOCK
    from hkmu.statistics.largest import largest_estimate

    t = model.tolerances * np.where(np.arange(len(model.tolerances)) % 3 == 0, 0.5, 1.0)
    n = 6 * SAMPLE_BLOCK + 123  # a short last block
    full = tmap.monte_carlo(t * f, n, 9)
    C = tmap.covariance((t * f) ** 2)
    blocks = -(-n // SAMPLE_BLOCK)
    for i, rows in (("sigma_T", slice(3, 6)), ("sigma_R", slice(0, 3))):
        lam = np.linalg.eigvalsh(C[:, rows, rows])
        largest, done = largest_estimate(tmap.M, t * f, n, 9, i, statistic, lam, eps=1e-15)
        assert largest == np.max(full[i][tl._STAT_KEY[statistic]])
        assert 4 * blocks <= done < 0.5 * tmap.n_poses * blocks
        again, _ = largest_estimate(tmap.M, t * f, n, 9, i, statistic, lam, eps=1e-15, chunk=3, workers=1)
        assert again == largest
    with pytest.raises(ValueError, match="mean or rms"):
        largest_estimate(tmap.M, t * f, n, 9, "sigma_T", "p", lam, eps=1e-15)


@pytest.fixture(scope="module")
def cal_map(model):
    return tl.tool_error_map(model, "calibration", n=GRID)


def test_after_calibration_columns_are_the_derivative_of_the_covariance(model, cal_map):
    v = model.sigmas**2
    G = cal_map.columns(v)
    for k in (0, 30, 60, 93):  # P(v) inverts an ill-conditioned matrix: a wider step keeps round-off out
        h = 1e-3 * v[k]
        up, dn = v.copy(), v.copy()
        up[k] += h
        dn[k] -= h
        fd = (cal_map.covariance(up) - cal_map.covariance(dn)) / (2 * h)
        exact = np.einsum("pi,pj->pij", G[:, :, k], G[:, :, k])
        assert np.abs(fd - exact).max() < 1e-4 * np.abs(exact).max()


def test_after_calibration_is_the_calibration_posterior(model, cal_map):
    """The map's RMS tool-point error is the calibration's predicted one for the same campaign, and
    it stays near the noise floor whatever the tolerances: the floor is set by the measurements."""
    from hkmu.calibration.fit import estimation_error_covariance, prediction_weights

    v = model.sigmas**2
    C = cal_map.covariance(v)
    rms = np.sqrt(np.mean(np.trace(C[:, 3:, 3:], axis1=1, axis2=2)))
    w, U = np.linalg.eigh(cal_map.F)
    A = (np.sqrt(np.clip(w, 0, None))[:, None] * U.T) * model.sigmas  # a scaled campaign Jacobian: A^T A = F
    Gp, _ = prediction_weights(model, cal_map.poses)
    predicted = np.sqrt(np.trace(Gp @ estimation_error_covariance(A, True, None)))
    assert rms == pytest.approx(predicted, rel=1e-9)
    loose = cal_map.covariance(25 * v)  # tolerances 5 x wider
    assert np.sqrt(np.mean(np.trace(loose[:, 3:, 3:], axis1=1, axis2=2))) < 2 * rms


def test_after_calibration_monte_carlo_agrees_with_the_exact_statistics(model, cal_map):
    exact = tl.norm_values(cal_map.covariance(model.sigmas**2)[:, 3:, 3:], "mean")
    mc = cal_map.monte_carlo(model.sigmas, 20_000, seed=3)["sigma_T"]
    assert np.abs(mc["mean"] - exact).max() < 5 * np.max(mc["sem"])


AFTER_CALIBRATION_SPEC = {"sigma_T": 2.6e-6}
"""A mean sigma_T spec (m) that only a calibrated machine meets with the tolerances' bounds."""


def after_calibration_design_job(out) -> int:
    """The design for :data:`AFTER_CALIBRATION_SPEC` after calibration (a background job: seconds):
    pickled to ``out/design.pickle``."""
    model = ErrorModel(load_machine())
    cal_map = tl.tool_error_map(model, "calibration", n=GRID)
    design = tl.design_tolerances(model, cal_map, tl.default_costs(model.errors), AFTER_CALIBRATION_SPEC, "mean",
                                  samples=0)
    (out / "design.pickle").write_bytes(pickle.dumps(design))
    return 0


@pytest.mark.background("after_calibration_design", "test_tolerancing:after_calibration_design_job")
def test_after_calibration_allocation_beats_uniform_scaling(job, model, cal_map):
    assert job.run()[0] == 0
    spec = AFTER_CALIBRATION_SPEC
    design = pickle.loads((job.out / "design.pickle").read_bytes())
    assert design.allocation.feasible
    vals = tl.norm_values(cal_map.covariance(tl.variances(design.allocation.tolerances, 1 / 6))[:, 3:, 3:], "mean")
    assert vals.max() <= spec["sigma_T"] * (1 + 1e-6)
    uniform = tl.norm_values(cal_map.covariance((design.uniform_scale * model.sigmas) ** 2)[:, 3:, 3:], "mean")
    assert uniform.max() <= spec["sigma_T"] * (1 + 1e-6)  # the bisection's scale meets the spec
    assert design.allocation.cost < design.uniform_cost


# ---------------------------------------------------------------------------------------
# the paper fit
# ---------------------------------------------------------------------------------------


def test_paper_figures_and_lists(model):
    figs = tl.paper_figures()
    assert len(figs) == 14 and sum(f.kind == "cei" for f in figs) == 8
    sets = tl.paper_sets(model)
    zero = sum(e.kind == "zero_offset" for e in model.errors)
    assert sets["eq26"].sum() == 32 + zero
    assert sets["eq28"].sum() >= 50 + zero and sets["eq28"][model.names.index("dx_2_1")]  # partner of dx_1_1


@pytest.mark.parametrize("grouping", tl.GROUPINGS)
def test_paper_model_jacobian(model, grouping):
    groups, group_of, _ = tl.tolerance_groups(model.errors, grouping)
    maps = tl.compensation_maps(model, tl.paper_sets(model), n=5)
    ref = np.array([model.tolerances[group_of == g].mean() for g in range(len(groups))])
    pm = tl._PaperModel(maps, tl.paper_figures(), group_of, ref, model.machine.tolerances.sigma_fraction)
    y = np.random.default_rng(0).normal(0, 0.3, len(groups))
    _, J = pm.evaluate(y)
    for g in range(0, len(groups), max(1, len(groups) // 6)):
        h = np.zeros(len(groups))
        h[g] = 1e-6
        fd = (pm.evaluate(y + h, jac=False)[0] - pm.evaluate(y - h, jac=False)[0]) / 2e-6
        assert np.allclose(J[:, g], fd, rtol=1e-4, atol=1e-6 * np.abs(J).max())


def test_fit_improves_on_the_shipped_set(model):
    fit = tl.fit_paper(model, "module", n=5, starts=1)
    paper_vals = np.array([fg.paper for fg in fit.figures])

    def misfit(res):
        return float(((res.values / paper_vals - 1) ** 2).sum())

    assert misfit(fit.free) < misfit(fit.shipped)
    assert not fit.implausible(fit.plausible)
    d = fit.to_dict()
    assert len(d["figures"]) == 14 and d["verdict"] and set(d["fits"]) == {"shipped", "free", "plausible"}
    json.dumps(d, allow_nan=False)


# ---------------------------------------------------------------------------------------
# the command line
# ---------------------------------------------------------------------------------------


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.background("tolerances_allocation",
                        ["tolerances", "--spec-um", "60", "--grid", str(GRID), "--samples", "2000",
                         "--out", "{out}/allocated.toml", "--figures", "{out}", "--json", "--quiet"],
                        ["accuracy", "--tolerances", "{out}/allocated.toml", "--workspace", "position", "--method",
                         "exact", "--grid", str(GRID), "--out", "{out}/acc", "--json", "--quiet", "--no-plot"])
def test_cli_allocation_json_contract(job):
    folder = job.out
    out_file = folder / "allocated.toml"
    code, out, _ = job.run(0)
    assert code == 0
    d = json.loads(out)
    assert d["feasible"] is True and len(d["tolerances"]) == 94 and d["cost"] < d["uniform_cost"]
    assert d["worst"]["sigma_T_um"] <= 60 and set(d["binding"].values()) <= {"tightest", "loosest"}
    assert out_file.exists() and (folder / "allocation.png").stat().st_size > 10_000
    code, out, _ = job.run(1)  # accuracy with the allocated file
    assert code == 0 and json.loads(out)["sigma_T_um"]["max"] <= 60 * (1 + 1e-9)


def test_cli_infeasible_exit_2_one_line(capsys, tmp_path):
    out_file = tmp_path / "allocated.toml"
    code, out, err = run(capsys, "tolerances", "--spec-um", "5", "--grid", str(GRID), "--out", str(out_file),
                         "--quiet")
    assert code == 2 and out == "" and err.strip().count("\n") == 0
    assert "hkmu: error: --spec-um: 5 um: cannot be met within the tightest bounds (best achievable" in err
    assert not out_file.exists()


@pytest.mark.parametrize("argv,msg", [
    ((), "give exactly one of --sensitivity"),
    (("--sensitivity", "--fit-paper"), "give exactly one of"),
    (("--sensitivity", "--method", "machine"), "--method: only with --after compensation"),
    (("--spec-um", "-3"), "--spec-um: must be a finite number > 0"),
    (("--spec-um", "20", "--out", "x.txt"), "--out: must be a .toml file"),
    (("--spec-um", "20", "--bounds", "/nonexistent.toml"), "/nonexistent.toml: no such file"),
])
def test_cli_bad_input(capsys, argv, msg):
    code, out, err = run(capsys, "tolerances", *argv, "--quiet", "--no-plot")
    assert code == 2 and out == "" and msg in err and err.strip().count("\n") == 0


@pytest.mark.background("tolerances_sensitivity",
                        ["tolerances", "--sensitivity", "--after", "compensation", "--method", "modified", "--grid",
                         "5", "--figures", "{out}", "--json", "--quiet"])
def test_cli_sensitivity_after_compensation(job):
    code, out, _ = job.run()
    folder = job.out
    d = json.loads(out)
    assert code == 0 and d["after"] == "compensation" and d["method"] == "modified"
    assert (folder / "sensitivity.png").exists()


def more_starts_job(out) -> int:
    """The study fits from one start; on the shipped machine more starts find the same misfit
    (a background job: a difference raises in the test that reads it)."""
    model = ErrorModel(load_machine())
    one, three = (tl.fit_paper(model, "module", n=5, starts=k) for k in (1, 3))
    for bounds in ("free", "plausible"):
        assert getattr(three, bounds).cost == pytest.approx(getattr(one, bounds).cost, rel=1e-6), bounds
    return 0


@pytest.mark.background("tolerancing_more_starts", "test_tolerancing:more_starts_job")
def test_more_starts_reach_the_same_optimum(job):
    assert job.run() == (0, "", "")


def test_cli_fit_paper_needs_the_papers_error_names(capsys, tmp_path):
    """A machine without the paper's error names (here the serial frame 2 loses its dy, which
    Eq 26 lists) cannot be fitted to the paper's figures: one line, exit 2, nothing written."""
    from hkmu.geometry.machine_file import reference_machine_path

    text = reference_machine_path().read_text()
    serial = 'errors = ["x y z psi theta phi", "x y psi theta phi", "x y psi theta phi"]'
    assert text.count(serial) == 1
    path = tmp_path / "no_dy_4_2.toml"
    path.write_text(text.replace(serial, 'errors = ["x y z psi theta phi", "x psi theta phi", "x y psi theta phi"]'))
    code, out, err = run(capsys, "tolerances", str(path), "--fit-paper", "--grid", "5", "--quiet", "--no-plot")
    assert code == 2 and out == "" and err.strip().count("\n") == 0
    assert f"hkmu: error: --fit-paper: {path}: needs the paper's machine (its error names, such as dy_4_2" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["no_dy_4_2.toml"]


# ---------------------------------------------------------------------------------------
# a machine that holds a class of errors at zero tolerance
# ---------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def zero_angle_model():
    """The shipped machine with its parallel angle tolerances at -0.0 (read as 0): 38 errors held exactly."""
    import copy

    from hkmu.geometry.machine_file import machine_from_dict

    raw = copy.deepcopy(load_machine().raw)
    raw["tolerances"]["angle_deg"]["parallel"] = -0.0
    return ErrorModel(machine_from_dict(raw, "zero.toml"))


def test_a_zero_tolerance_costs_without_bound_and_reads_as_plus_zero(zero_angle_model):
    t = zero_angle_model.tolerances
    assert (t == 0).sum() == 38 and not np.signbit(t).any()  # -0.0 in the file is 0
    costs = tl.default_costs(zero_angle_model.errors)
    per = costs.per_error(t)
    assert np.all(np.isinf(per[t == 0]) & (per[t == 0] > 0)) and np.isfinite(per[t > 0]).all()
    assert np.all(np.isinf(costs.gradient(t)[t == 0]))


def test_allocation_and_paper_fit_of_a_machine_with_zero_tolerances(zero_angle_model):
    """The allocation's JSON has no infinite cost (null: uniform scaling keeps the zeros, an infinite
    reciprocal cost); the paper fit parametrises a group held at zero from its plausible range and
    reports the shipped group at zero."""
    model = zero_angle_model
    tmap = tl.tool_error_map(model, n=5)
    design = tl.design_tolerances(model, tmap, tl.default_costs(model.errors), {"sigma_T": SPEC_T}, "mean",
                                  samples=2000)
    d = design.to_dict()
    assert design.feasible and d["shipped_cost"] is None and d["uniform_cost"] is None and d["saving_pct"] is None
    json.dumps(d, allow_nan=False, default=float)
    fit = tl.fit_paper(model, "module", n=5, starts=1)
    zero_groups = [k for k, g in enumerate(fit.groups) if g == "parallel_angle"]
    assert fit.shipped_groups[zero_groups[0]] == 0.0 and fit.shipped.group_tolerances[zero_groups[0]] == 0.0
    assert np.isfinite(fit.plausible.values).all() and fit.plausible.group_tolerances[zero_groups[0]] > 0
    json.dumps(fit.to_dict(), allow_nan=False)


def test_the_tolerance_check_skips_errors_held_at_zero(zero_angle_model):
    from hkmu.model.validation import tolerance_check

    poses = np.array([[0.1, -0.1, 0.0, 0.0, 0.3], [0.0, 0.2, 0.02, 0.0, 0.28]])
    out = tolerance_check(zero_angle_model, poses, samples_per_pose=2)
    assert np.isfinite(out["max_rel_single"]) and out["worst_single"] not in {
        e.name for e, t in zip(zero_angle_model.errors, zero_angle_model.tolerances, strict=True) if t == 0}


def test_the_allocation_prints_a_dash_for_the_cost_it_cannot_give(tmp_path, capsys):
    from hkmu.geometry.machine_file import reference_machine_path

    text = reference_machine_path().read_text()
    path = tmp_path / "zero.toml"
    path.write_text(text.replace("angle_deg = { parallel = 0.05,", "angle_deg = { parallel = -0.0,", 1))
    code = main(["tolerances", str(path), "--spec-um", "60", "--grid", "5", "--samples", "0", "--no-plot", "--quiet",
                 "--out", str(tmp_path / "allocated.toml")])
    out = capsys.readouterr()
    assert code == 0 and out.err == ""
    text = " ".join(out.out.split())
    assert "scaling of the machine's tolerances meeting the same spec: scale 0.9" in text
    assert all(piece in text for piece in ("cost - (", "saving -%", "tolerances as they are: -)"))


def subnormal_tolerance_job(out) -> int:
    """The design and its figure for a machine whose zero offsets have a tolerance of 5e-324 m (a
    background job), every warning recorded: ``(design, warnings)`` pickled to ``out/design.pickle``,
    the figure ``out/allocation.png``."""
    import copy
    import warnings

    from hkmu.geometry.machine_file import machine_from_dict
    from hkmu.io.plots import plot_allocation

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        raw = copy.deepcopy(load_machine().raw)
        raw["tolerances"]["zero_offset_m"] = 5e-324
        model = ErrorModel(machine_from_dict(raw, "tiny.toml"))
        tmap = tl.tool_error_map(model, n=3)
        design = tl.design_tolerances(model, tmap, tl.default_costs(model.errors), {"sigma_T": SPEC_T}, "mean",
                                      samples=0)
        design.to_dict()
        plot_allocation(design, out / "allocation.png")
    (out / "design.pickle").write_bytes(pickle.dumps((design, [f"{w.category.__name__}: {w.message}" for w in caught])))
    return 0


@pytest.mark.background("subnormal_tolerance", "test_tolerancing:subnormal_tolerance_job")
def test_a_subnormal_tolerance_gives_no_infinite_number_and_no_warning(job):
    """A machine's tolerance of 5e-324 m: its cost and ratio overflow; the JSON says null, the figure
    leaves the bar out, nothing warns."""
    assert job.run()[0] == 0
    design, caught = pickle.loads((job.out / "design.pickle").read_bytes())
    assert caught == []
    d = design.to_dict()
    json.dumps(d, allow_nan=False, default=float)
    tiny = [r for r in d["errors"] if r["class"] == "zero_offset"]
    assert tiny and all(r["ratio"] is None for r in tiny) and d["shipped_cost"] is None
    assert np.isnan(design.ratios()[design.shipped < 1e-300]).all()
    assert (job.out / "allocation.png").stat().st_size > 10_000


@pytest.mark.parametrize(("excesses", "rounds"), [((0.5,), 0), ((2.0, 0.5), 1), ((2.0, 3.0, 0.9), 2)])
def test_monte_carlo_check_stops_within_the_spec_tolerance(model, tmap, costs, monkeypatch, excesses, rounds):
    """The check tightens only while the estimate exceeds the spec by more than MC_ACCEPT_RTOL (in
    units of MC_ACCEPT_RTOL here)."""
    spec = {"sigma_T": SPEC_T}
    estimates = iter([{"sigma_T": SPEC_T * (1 + e * tl.MC_ACCEPT_RTOL), "sigma_R": 0.0} for e in excesses])
    calls = []

    def fake_worst(tmap_, t, f_, statistic, samples, seed, progress):
        calls.append(progress)
        return (next(estimates) if len(calls) <= len(excesses) else {"sigma_T": SPEC_T, "sigma_R": 0.0}), 1

    monkeypatch.setattr(tl.design, "_mc_worst", fake_worst)  # the module that calls it
    design = tl.design_tolerances(model, tmap, costs, spec, "mean", samples=8000, seed=3)
    assert design.monte_carlo["rounds"] == rounds
    assert len(calls) == rounds + 2  # the checks, then the uniform design's run
    assert design.feasible


def test_drawing_values_follow_the_1_2_5_rule_and_never_loosen():
    from hkmu.design.drawing import drawing_values

    errors = [type("E", (), {"unit": u})() for u in ("m", "m", "m", "m", "rad", "rad")]
    t = np.array([31.4e-6, 20e-6, 4.99e-6, 0.7e-6, math.radians(0.0133), math.radians(0.005)])
    d = drawing_values(t, errors)
    np.testing.assert_allclose(d[:4] * 1e6, [20.0, 20.0, 2.0, 0.5], rtol=1e-12)
    np.testing.assert_allclose(np.degrees(d[4:]) * 1e3, [10.0, 5.0], rtol=1e-12)
    assert np.all(d <= t)


def test_the_drawing_set_meets_the_spec_and_costs_more(capsys, tmp_path):
    from hkmu.cli.app import main

    assert main(["tolerances", "--spec-um", "40", "--spec-deg", "0.01", "--samples", "0", "--json", "--quiet",
                 "--no-plot", "--out", str(tmp_path / "allocated.toml")]) == 0
    out = json.loads(capsys.readouterr().out)
    d = out["drawing"]
    assert d["meets_spec"] and d["worst"]["sigma_T_um"] <= 40 * (1 + 1e-9) and d["cost"] >= out["cost"]
    assert all(r["drawing"] <= r["allocated"] * (1 + 1e-12) for r in out["errors"])
    assert "relative units" in out["cost_unit"]
