"""The two distribution functions the library needs, from ``scipy.special``.

``scipy.stats`` costs about a second to import (more than half of ``hkmu``'s start-up, so of
every ``hkmu`` command) for two one-line functions; these are the formulas ``scipy.stats``
itself evaluates, bit for bit (``tests/test_distributions.py`` compares them).
"""

from __future__ import annotations

import numpy as np
from scipy.special import gammaincinv, ndtr


def chi2_quantile(p, nu) -> np.ndarray:
    """Quantile ``x`` of the chi-square law with ``nu`` degrees of freedom: ``P(X <= x) = p``.

    ``p`` in [0, 1] and ``nu > 0`` (real), broadcast together; ``scipy.stats.chi2.ppf(p, nu)``.
    """
    return 2.0 * gammaincinv(np.asarray(nu, float) / 2.0, p)


def normal_sf(z) -> np.ndarray:
    """Upper tail ``P(Z > z)`` of the standard normal law; ``scipy.stats.norm.sf(z)``."""
    return ndtr(-np.asarray(z, float))
