"""Allocated tolerances as values a drawing states.

The rule (:func:`drawing_values`): each tolerance becomes the largest value of the 1-2-5 series
(..., 1, 2, 5, 10, 20, 50, ... um for lengths and zero offsets; the same steps in 0.001 deg for
angles) that is not looser than the allocated one.  The statistics of Eq 25 grow with every
tolerance, so the rounded set still meets the spec; :func:`drawing_check` evaluates it again
(exact statistics at every pose of the design's grids) with its cost.
"""

from __future__ import annotations

import math

import numpy as np

RULE = ("each tolerance rounded down to the 1-2-5 series (1, 2, 5, 10, 20, 50, ... um for lengths; the same steps "
        "in 0.001 deg for angles): never looser than allocated")
"""The rule, as the output states it."""
_UNIT = {"m": 1e-6, "rad": math.radians(0.001)}


def drawing_values(t, errors) -> np.ndarray:
    """The drawing values (SI, (n,)) of tolerances ``t`` (SI, (n,)) of ``errors`` (see the module docstring)."""
    t = np.asarray(t, float)
    unit = np.array([_UNIT["rad" if e.unit == "rad" else "m"] for e in errors])
    v = t / unit * (1.0 + 1e-12)  # a value on the series stays on it despite round-off
    k = np.floor(np.log10(v))
    mantissa = v / 10.0 ** k
    step = np.where(mantissa >= 5.0, 5.0, np.where(mantissa >= 2.0, 2.0, 1.0))
    return np.minimum(step * 10.0 ** k * unit, t)
