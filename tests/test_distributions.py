"""hkmu.core.distributions against scipy.stats (which the library no longer imports: start-up time)."""

import subprocess
import sys

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import chi2, norm

from hkmu.core.distributions import chi2_quantile, normal_sf, special


@settings(max_examples=200, deadline=None)
@given(p=st.floats(0.0, 1.0), nu=st.floats(0.05, 500.0))
def test_chi2_quantile_is_scipy_stats_bit_for_bit(p, nu):
    assert np.array_equal(chi2_quantile(p, nu), chi2.ppf(p, nu), equal_nan=True)


def test_chi2_quantile_broadcasts_and_inverts_the_cdf():
    p, nu = np.array([0.5, 0.9973, 0.99]), np.array([[1.3], [3.0], [7.7]])
    x = chi2_quantile(p, nu)
    assert x.shape == (3, 3)
    assert np.allclose(chi2.cdf(x, nu), p, rtol=1e-12, atol=0)


def test_normal_sf_is_scipy_stats_bit_for_bit():
    z = np.concatenate([np.linspace(-40.0, 40.0, 4001), [0.0, np.inf, -np.inf]])
    assert np.array_equal(normal_sf(z), norm.sf(z))


def test_the_commands_start_without_scipy():
    """``scipy.special`` (0.25 s) is imported when a distribution or an integral is first needed:
    the command-line parser and the statistics' module load without any of scipy."""
    code = ("import sys; from hkmu.statistics import accuracy; from hkmu import cli; cli.build_parser(); "
            "print(sorted({m.split('.')[0] + '.' + m.split('.')[1] for m in sys.modules if m.startswith('scipy.')}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
    assert float(special().erf(0.0)) == 0.0 and special() is special()  # imported once, on first use
