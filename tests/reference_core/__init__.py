"""The plain numerical core of commit 55d592e, frozen: the reference the fast paths are tested against.

``tests/test_fast_paths.py`` checks that the vectorised, chunked and concentrated paths of
:mod:`hkmu` give this straightforward implementation's numbers (the error map to 1e-12, the Monte
Carlo bit for bit, ...).  Only the modules the fast paths rewrote are here; they import the others
(``machine``, ``paper``, ``validation``) from :mod:`hkmu`.  (The benchmarks time the code against an
earlier commit run from a git worktree instead: ``benchmarks/_worktree.py``.)
"""
