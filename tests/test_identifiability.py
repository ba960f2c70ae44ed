"""Linear algebra of calibration: identifiability, posterior, residual variance, planning."""

import itertools

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from hkmu.calibration.identifiability import (
    base_groups,
    effective_parameters,
    identifiability,
    observability_indices,
    outlier_rows,
    posterior_covariance,
    residual_variance,
    strong_correlations,
)
from hkmu.calibration.planning import criterion_value, detmax, greedy, plan


def structured_jacobian(seed=0, m=40):
    """Columns: 0, 1 independent; 2 = 2*c0 - 0.5*c1 (only in combination); 3 zero (no effect);
    4 independent of all (alone)."""
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(m, 5))
    A[:, 2] = 2.0 * A[:, 0] - 0.5 * A[:, 1]
    A[:, 3] = 0.0
    return A


def test_status_rank_and_groups_of_a_known_structure():
    A = structured_jacobian()
    ident = identifiability(A)
    assert ident.rank == 3
    assert list(ident.status) == ["combination", "combination", "combination", "none", "alone"]
    # the base estimates absorb the columns outside the base with their coefficients: A_N = A_B C
    outside = sorted(set(range(5)) - set(ident.base.tolist()))
    assert 4 in ident.base.tolist() and 3 in outside and len(outside) == 2
    for k in outside:
        recon = sum(A[:, g["base"]] * g["members"].get(k, 0.0) for g in ident.groups)
        assert np.allclose(recon, A[:, k], atol=1e-10)
    assert np.isfinite(ident.condition_number) and ident.condition_number >= 1.0


def test_group_coefficients_in_si_units():
    A = structured_jacobian()
    sigma = np.array([1e-5, 2e-5, 4e-5, 1e-5, 3e-4])
    ident = identifiability(A, prior_sigma=sigma)
    raw = identifiability(A)
    for g, h in zip(ident.groups, raw.groups, strict=True):
        for k, c in g["members"].items():
            assert c == pytest.approx(h["members"][k] * sigma[g["base"]] / sigma[k])


@given(st.integers(0, 10_000), st.integers(3, 8), st.integers(1, 7))
def test_base_groups_reproduce_the_dependent_columns(seed, n, r):
    rng = np.random.default_rng(seed)
    r = min(r, n)
    A = rng.normal(size=(30, r)) @ rng.normal(size=(r, n))  # rank r
    base, groups = base_groups(A, r)
    rest = sorted(set(range(n)) - set(base.tolist()))
    C = np.zeros((r, len(rest)))
    for g in groups:
        i = list(base).index(g["base"])
        for k, c in g["members"].items():
            C[i, rest.index(k)] = c
    assert np.allclose(A[:, base] @ C, A[:, rest], atol=1e-8 * np.abs(A).max())


def test_observability_indices_are_their_formulas():
    s = np.array([4.0, 2.0, 0.5])
    o1, o4 = observability_indices(s, 9)
    assert o1 == pytest.approx((4.0 * 2.0 * 0.5) ** (1 / 3) / 3.0)
    assert o4 == pytest.approx(0.25 / 4.0)


def test_effective_parameters_is_the_trace_of_the_hat_matrix():
    A = np.random.default_rng(3).normal(size=(20, 6)) * [10, 3, 1, 0.3, 0.1, 0.01]
    hat = A @ np.linalg.inv(A.T @ A + np.eye(6)) @ A.T
    assert effective_parameters(A, prior=True) == pytest.approx(np.trace(hat))
    assert effective_parameters(A, prior=False) == 6


def test_posterior_matches_the_scatter_of_map_estimates():
    """Machines drawn from the prior, noisy campaigns: the covariance of u_hat - u is the posterior."""
    rng = np.random.default_rng(7)
    m, n, trials = 30, 6, 20_000
    A = rng.normal(size=(m, n)) * [5, 2, 1, 0.5, 0.2, 0.05]
    u = rng.normal(size=(trials, n))
    y = u @ A.T + rng.normal(size=(trials, m))
    u_hat = np.linalg.solve(A.T @ A + np.eye(n), (y @ A).T).T
    scatter = np.cov((u_hat - u).T)
    P = posterior_covariance(A, prior=True)
    assert np.allclose(np.diag(scatter), np.diag(P), rtol=0.05)


def test_base_parameter_covariance_matches_the_scatter_without_prior():
    rng = np.random.default_rng(8)
    m, n, trials = 25, 4, 20_000
    A = rng.normal(size=(m, n))
    u = rng.normal(size=n)
    y = A @ u + rng.normal(size=(trials, m))
    u_hat = np.linalg.lstsq(A, y.T, rcond=None)[0].T
    P = posterior_covariance(A, prior=False)
    assert np.allclose(np.diag(np.cov(u_hat.T)), np.diag(P), rtol=0.05)


def test_residual_variance_uses_the_degrees_of_freedom():
    """Least squares residuals have E[sum r^2] = (m - p) s^2: dividing by m - p is unbiased,
    and half the sum of squares (least_squares' cost) would be wrong by a factor 2(m - p)/m."""
    rng = np.random.default_rng(9)
    m, p, trials = 12, 8, 20_000
    A = rng.normal(size=(m, p))
    Hres = np.eye(m) - A @ np.linalg.pinv(A)
    e = rng.normal(size=(trials, m)) * 3.0
    r = e @ Hres.T
    s2 = np.array([residual_variance(ri, m, p)[0] for ri in r[:2000]])
    assert s2.mean() == pytest.approx(9.0, rel=0.05)
    assert residual_variance(r[0], m, m) == (None, 0.0)


def test_strong_correlations_lists_pairs_above_threshold():
    P = np.array([[1.0, 0.95, 0.1], [0.95, 1.0, -0.2], [0.1, -0.2, 1.0]])
    pairs = strong_correlations(P, ["a", "b", "c"])
    assert pairs == [{"a": "a", "b": "b", "correlation": pytest.approx(0.95)}]


def test_outlier_rows_finds_a_gross_error_and_nothing_in_clean_data():
    rng = np.random.default_rng(11)
    rows = np.repeat(np.arange(200), 3)
    r = rng.normal(size=600)
    assert outlier_rows(r, rows).size == 0
    r[3 * 57 + 1] += 12.0
    assert outlier_rows(r, rows).tolist() == [57]


# ---------------------------------------------------------------------------------------
# planning
# ---------------------------------------------------------------------------------------


def candidate_blocks(seed=0, K=14, r=3, n=5):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(K, r, n)) * rng.uniform(0.1, 3.0, size=(K, 1, 1))


@pytest.mark.parametrize("criterion", ["D", "O1", "prediction"])
def test_greedy_takes_the_best_single_addition(criterion):
    blocks = candidate_blocks()
    G = np.diag([1.0, 2.0, 0.5, 1.0, 3.0])
    first = greedy(blocks, 1, criterion, G)[0]
    values = [criterion_value(blocks, [c], criterion, G) for c in range(len(blocks))]
    best = np.argmin(values) if criterion == "prediction" else np.argmax(values)
    assert first == best


@pytest.mark.parametrize("criterion", ["D", "O1"])
def test_greedy_each_step_is_the_best_addition_by_the_full_criterion(criterion):
    """The Woodbury-updated greedy picks, at every step, the candidate whose addition gives the
    largest criterion recomputed from scratch."""
    blocks = candidate_blocks(seed=5, K=25, r=3, n=6)
    chosen = greedy(blocks, 8, criterion)
    for k in range(len(chosen)):
        values = [criterion_value(blocks, [*chosen[:k], c], criterion) if c not in chosen[:k] else -np.inf
                  for c in range(len(blocks))]
        assert chosen[k] == int(np.argmax(values))


@pytest.mark.parametrize("criterion", ["D", "prediction"])
def test_detmax_is_never_worse_than_greedy_and_close_to_exhaustive(criterion):
    blocks = candidate_blocks(seed=2)
    G = np.eye(5)
    sign = -1 if criterion == "prediction" else 1
    g = greedy(blocks, 3, criterion, G)
    d, _ = detmax(blocks, g, criterion, G)
    vg, vd = criterion_value(blocks, g, criterion, G), criterion_value(blocks, d, criterion, G)
    assert sign * vd >= sign * vg - 1e-12
    best = max(sign * criterion_value(blocks, list(c), criterion, G)
               for c in itertools.combinations(range(len(blocks)), 3))
    assert sign * vd >= best - 0.05 * abs(best)


def test_plan_finds_the_dominant_candidates():
    blocks = candidate_blocks(seed=4, K=20) * 0.01
    strong = [3, 11, 17]
    for k, c in enumerate(strong):  # three large blocks that see complementary directions
        blocks[c] = 0.0
        blocks[c][:, [k, k + 2 if k + 2 < 5 else 1]] = np.eye(3)[:, :2] * 50
    p = plan(blocks, 3, "D")
    assert sorted(p.selected.tolist()) == strong
