"""The largest Monte Carlo estimate over poses by branch and bound (hkmu.statistics.largest)."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import quad

from hkmu.statistics import largest as lg
from hkmu.statistics.accuracy import INDEX_ROWS, SAMPLE_BLOCK, monte_carlo
from hkmu.statistics.gaussian_norm import norm_mean


def chi3_moment(u: float, beta: float) -> float:
    """``E[(G + beta)^2 (exp(u (G + beta)) - 1)]``, G ~ chi_3, by adaptive quadrature."""
    def integrand(g):
        y = g + beta
        return y * y * math.sqrt(2 / math.pi) * g * g * (math.exp(u * y - 0.5 * g * g) - math.exp(-0.5 * g * g))

    return quad(integrand, 0.0, 60.0, points=[1.0 + u, 3.0 + u], epsabs=0.0, epsrel=1e-12, limit=200)[0]


@pytest.mark.parametrize("iu, ib", [(0, 0), (0, 80), (20, 7), (40, 33), (55, 0), (55, 80)])
def test_the_pair_moments_bound_the_integral_from_above(iu, ib):
    table = lg._pair_moments()
    exact = chi3_moment(lg.PAIR_U[iu], ib * lg.PAIR_BETA_STEP)
    assert exact <= table[iu, ib] <= exact * (1 + 1e-5)


def close_maps(rng, P: int, n: int, spread: float) -> np.ndarray:
    """P maps (P, 6, n) near one common map: flat statistics over the poses."""
    base = rng.standard_normal((6, n))
    return base + spread * rng.standard_normal((P, 6, n))


@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), spread=st.sampled_from([0.02, 0.1, 0.5]))
def test_the_pair_bound_fails_no_more_often_than_it_claims(seed, spread):
    """The bound of each pose's sum over R fresh samples, from its leader's sum over the same samples,
    against the sums themselves: over 2000 trials the share above it stays below eps = 0.01.  (The
    Chernoff bound is conservative: a third of its excess over the mean already fails about as often
    as eps allows, so a bound off by a term or a sign fails here.)"""
    rng = np.random.default_rng(seed)
    P, n, R, trials, eps = 6, 10, 40, 2000, 0.01
    J = close_maps(rng, P, n, spread)
    sigmas = rng.uniform(0.5, 1.5, n)
    A = J[:, list(INDEX_ROWS["sigma_T"]), :] * sigmas
    center = norm_mean(np.linalg.eigvalsh(A @ np.swapaxes(A, 1, 2)))
    leaders, poses = np.array([0, 1]), np.arange(2, P)
    pairs = lg._Pairs.of(J, sigmas, "sigma_T", center, leaders, poses)
    z = rng.standard_normal((trials, R, n))
    sums = np.linalg.norm(np.einsum("pin,trn->tpri", A, z), axis=-1).sum(-1)  # (trials, P)
    use = poses[pairs.beta_col[poses] >= 0]
    assert use.size
    bound = np.stack([pairs.upper(use, np.zeros(use.size), sums[t, leaders], R, R, eps) for t in range(trials)])
    failures = (sums[:, use] / R > bound).mean(axis=0)
    assert np.all(failures <= eps)


def test_the_pair_bound_is_far_tighter_than_the_bound_alone_for_close_maps():
    rng = np.random.default_rng(4)
    J = close_maps(rng, 5, 12, 0.02)
    sigmas = np.ones(12)
    A = J[:, 3:6, :]
    lam = np.linalg.eigvalsh(A @ np.swapaxes(A, 1, 2))
    center = norm_mean(lam)
    pairs = lg._Pairs.of(J, sigmas, "sigma_T", center, np.array([0]), np.arange(1, 5))
    rest = 100_000
    leader_rest = np.array([rest * center[0]])
    pair = pairs.upper(np.arange(1, 5), np.zeros(4), leader_rest, rest, rest, 1e-12) - center[1:]
    alone = lg._final_bounds(np.zeros(4), center[1:], lam[1:, -1], "mean", rest, rest, 1e-12)[1] - center[1:]
    assert np.all(pair < 0.2 * alone)


@pytest.mark.parametrize("spread", [0.01, 0.3])
def test_the_largest_estimate_over_a_flat_maximum_is_the_full_runs_with_few_products(spread):
    """Many poses of nearly the same statistic: the same float as the full run's maximum, and with the
    pair bounds few of the (pose, block) products."""
    rng = np.random.default_rng(7)
    P, n = 300, 16
    J = close_maps(rng, P, n, spread)
    sigmas = rng.uniform(0.5, 1.5, n) * 1e-5
    N = 5 * SAMPLE_BLOCK + 17
    full = monte_carlo(J, sigmas, N, 3, indices=("sigma_T",))["sigma_T"]["mean"]
    A = J[:, 3:6, :] * sigmas
    lam = np.linalg.eigvalsh(A @ np.swapaxes(A, 1, 2))
    largest, done = lg.largest_estimate(J, sigmas, N, 3, "sigma_T", "mean", lam, eps=1e-15)
    assert largest == np.max(full)
    if spread == 0.01:
        assert done < 0.1 * P * 6


def test_a_block_of_one_sample_gives_the_full_runs_float():
    """One sample alone is multiplied as two: BLAS's matrix-vector product would round with the number
    of poses sharing it, and the leaders are a product of their own."""
    for seed in range(40):
        rng = np.random.default_rng(seed)
        P, n = 5 + seed % 7, 8 + seed % 13
        J = rng.standard_normal((P, 6, n))
        sigmas = rng.uniform(0.5, 1.5, n)
        A = J[:, 3:6] * sigmas
        lam = np.linalg.eigvalsh(A @ np.swapaxes(A, 1, 2))
        full = monte_carlo(J, sigmas, 1, seed, indices=("sigma_T",))["sigma_T"]["mean"]
        assert lg.largest_estimate(J, sigmas, 1, seed, "sigma_T", "mean", lam, eps=1e-15, chunk=3,
                                   workers=1)[0] == full.max(), seed


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"lam": np.full((4, 3), np.nan)}, "finite eigenvalues"),
    ({"lam": np.ones((3, 3))}, "finite eigenvalues"),
    ({"eps": 0.0}, "0 < eps < 1"),
    ({"eps": 2.0}, "0 < eps < 1"),
    ({"n_samples": 0}, "n_samples >= 1"),
])
def test_the_largest_estimate_refuses_what_would_give_a_wrong_maximum(kwargs, match):
    rng = np.random.default_rng(0)
    J, sigmas = rng.standard_normal((4, 6, 5)), np.ones(5)
    args = {"n_samples": 100, "eps": 1e-12, "lam": np.ones((4, 3))} | kwargs
    with pytest.raises(ValueError, match=match):
        lg.largest_estimate(J, sigmas, args["n_samples"], 0, "sigma_T", "mean", args["lam"], eps=args["eps"])
