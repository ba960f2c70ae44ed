"""The names the command line offers as choices, with no heavy imports (the parser is built before
any command runs).  The modules that implement them import these tuples; ``tests/test_cli.py``
checks the closures against :data:`hkmu.model.closure.CLOSURES`, the registry."""

CLOSURES = ("paper", "lstsq")
"""How the overconstrained head settles (:mod:`hkmu.model.closure`)."""
P_KEY = "p99.73"
"""The percentile statistic's name."""
STATISTICS = ("mean", P_KEY, "rms")
"""Per-pose statistics of an index: the mean (Eq 25's CEI), the 99.73th percentile, the RMS."""
AFTER = ("none", "compensation", "calibration")
"""What the tool's error is taken after (tolerance design)."""
COMPENSATION_METHODS = ("projection", "modified", "machine")
"""The identification methods whose compensable sets are compensated."""
COST_MODELS = ("reciprocal", "exponential")
"""Tolerance cost models."""
GROUPINGS = ("module", "frame")
"""How ``--fit-paper`` groups the tolerances."""
