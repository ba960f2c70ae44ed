"""Bounds on sizes the tool accepts, shared by the readers and the command line (no heavy imports:
the command line's parser reads them before any command runs)."""

MAX_COORDINATE_M = 1e3
"""Largest |point| component, stroke end and tool offset, m."""
MAX_SAMPLES = 2_000_000
"""Most Monte Carlo samples (machines) of a study."""
