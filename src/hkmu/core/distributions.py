"""The two distribution functions the library needs, from ``scipy.special`` (imported on first use).

``scipy.stats`` costs about a second to import (more than half of ``hkmu``'s start-up, so of
every ``hkmu`` command) for two one-line functions; these are the formulas ``scipy.stats``
itself evaluates, bit for bit (``tests/test_distributions.py`` compares them).
"""

from __future__ import annotations

import functools

import numpy as np


@functools.cache
def special():
    """``scipy.special``, imported when a distribution or an integral is first evaluated: it costs
    0.25 s, a third of the start-up of the commands that never evaluate one (``info``, ``ik``,
    ``errors``, ``model``)."""
    import scipy.special

    return scipy.special


def chi2_quantile(p, nu) -> np.ndarray:
    """Quantile ``x`` of the chi-square law with ``nu`` degrees of freedom: ``P(X <= x) = p``.

    ``p`` in [0, 1] and ``nu > 0`` (real), broadcast together; ``scipy.stats.chi2.ppf(p, nu)``.
    """
    return 2.0 * special().gammaincinv(np.asarray(nu, float) / 2.0, p)


def normal_sf(z) -> np.ndarray:
    """Upper tail ``P(Z > z)`` of the standard normal law; ``scipy.stats.norm.sf(z)``."""
    return special().ndtr(-np.asarray(z, float))
