"""The implementation before issue 14 (commit 55d592e), frozen: the benchmarks' baselines.

Every benchmark times a fast path of :mod:`hkmu` against its counterpart here in the same
process, and ``tests/test_fast_paths.py`` checks that both give the same numbers.  Only the
modules that issue 14 rewrote are copied; they import the unchanged ones (``machine``,
``paper``, ``validation``) from :mod:`hkmu`.
"""
