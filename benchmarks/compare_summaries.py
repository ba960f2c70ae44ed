"""Compare two ``summary.json`` files of ``hkmu reproduce``, timings aside.

Run: ``python benchmarks/compare_summaries.py before/summary.json after/summary.json``.

Every key must be in both files; strings, booleans, integers and ``null`` must be equal;
floats must be equal to ``--rtol`` (default 1e-9) relative to the larger magnitude, or
within ``--atol`` (default 1e-12) where both are round-off (a residual of 1e-16 against one of
3e-16 is the same zero).  Prints every difference and a one-line verdict; exit code 0 when
the summaries agree, 1 otherwise.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Iterator

IGNORED_KEYS = frozenset({"timings_s", "timings"})


def differences(a, b, rtol: float, atol: float, path: str = "") -> Iterator[tuple[str, str]]:
    """Paths where ``a`` and ``b`` differ, with a description (timings skipped)."""
    if isinstance(a, dict) and isinstance(b, dict):
        for key in sorted(set(a) | set(b)):
            if key in IGNORED_KEYS:
                continue
            if key not in a or key not in b:
                yield f"{path}/{key}", "only in " + ("the second" if key not in a else "the first")
                continue
            yield from differences(a[key], b[key], rtol, atol, f"{path}/{key}")
    elif isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            yield path, f"lengths {len(a)} and {len(b)}"
            return
        for k, (x, y) in enumerate(zip(a, b, strict=True)):
            yield from differences(x, y, rtol, atol, f"{path}[{k}]")
    elif isinstance(a, float) or isinstance(b, float):
        if not (isinstance(a, (int, float)) and isinstance(b, (int, float))) or isinstance(a, bool):
            yield path, f"{a!r} and {b!r}"
        elif not _close(float(a), float(b), rtol, atol):
            yield path, f"{a!r} and {b!r} (relative difference {abs(a - b) / max(abs(a), abs(b)):.1e})"
    elif a != b or type(a) is not type(b):
        yield path, f"{a!r} and {b!r}"


def _close(a: float, b: float, rtol: float, atol: float) -> bool:
    if math.isnan(a) or math.isnan(b):
        return math.isnan(a) and math.isnan(b)
    return a == b or abs(a - b) <= max(rtol * max(abs(a), abs(b)), atol)


def max_relative_difference(a, b, atol: float) -> float:
    """Largest relative difference of the floats both summaries hold at the same path (round-off aside)."""
    if isinstance(a, dict) and isinstance(b, dict):
        return max((max_relative_difference(a[k], b[k], atol) for k in set(a) & set(b) if k not in IGNORED_KEYS),
                   default=0.0)
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        return max((max_relative_difference(x, y, atol) for x, y in zip(a, b, strict=True)), default=0.0)
    if isinstance(a, float) and isinstance(b, float) and math.isfinite(a) and math.isfinite(b) and a != b:
        return abs(a - b) / max(abs(a), abs(b)) if abs(a - b) > atol else 0.0
    return 0.0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("first")
    ap.add_argument("second")
    ap.add_argument("--rtol", type=float, default=1e-9)
    ap.add_argument("--atol", type=float, default=1e-12)
    args = ap.parse_args(argv)
    with open(args.first, encoding="utf-8") as f:
        a = json.load(f)
    with open(args.second, encoding="utf-8") as f:
        b = json.load(f)
    diffs = list(differences(a, b, args.rtol, args.atol))
    for path, what in diffs:
        print(f"{path}: {what}")
    worst = max_relative_difference(a, b, args.atol)
    if diffs:
        print(f"DIFFERENT: {len(diffs)} values differ beyond rtol {args.rtol:g} / atol {args.atol:g}")
        return 1
    print(f"same numbers (timings aside): largest relative difference of any float "
          f"above round-off {worst:.1e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
