"""Constants shared by the tolerancing modules: the indices, the percentile's key, the study grids and the
relative tolerance on a spec."""

from __future__ import annotations

import math

from hkmu.statistics.gaussian_norm import PERCENTILE

INDICES = ("sigma_T", "sigma_R")
"""The composite error indices of Eq 25: tool-point position (m) and tool orientation (rad)."""
P_KEY = f"p{PERCENTILE:g}"
"""Name of the high percentile statistic (``p99.73``)."""
SCOPES = ("orientation", "position", "both")
"""The study grids, and both pooled."""
WORKSPACES = ("orientation", "position")
SPEC_RTOL = 1e-9
"""Relative excess of an exact statistic over a spec within which a design meets it (the solver's
round-off): the allocation's active set counts a pose as violated above it, and the drawing values
are checked against it.  The Monte Carlo check has its own, ``MC_ACCEPT_RTOL``."""
_STAT_KEY = {"mean": "mean", P_KEY: "p", "rms": "rms"}  # keys of exact_norm_stats / monte_carlo
_SQRT_2_PI = math.sqrt(2.0 / math.pi)
_DEG = math.pi / 180.0
