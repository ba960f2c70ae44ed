"""Compare two ``summary.json`` files of ``hkmu reproduce``, timings aside.

Run: ``python benchmarks/compare_summaries.py before/summary.json after/summary.json [--allow-new]``.

Every key must be in both files; strings, booleans, integers and ``null`` must be equal;
floats must be equal to ``--rtol`` (default 1e-9) relative to the larger magnitude, or
within ``--atol`` (default 1e-9: the summary holds um, deg, % and ratios) where both are
round-off (the residual of the whole-machine compensation, 2e-12 um against 0, is zero).
In rankings (``[[name, value], ...]``) entries of equal value may come in either order, and
the last may be any of those tied with it.  Prints every difference and a one-line verdict;
exit code 0 when the summaries agree, 1 otherwise.  With ``--allow-new``, keys only in the
second file (a stage or a setting added since the first was written) are listed, not counted
as differences: the numbers both files hold must still agree.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Iterator

IGNORED_KEYS = frozenset({"timings_s", "timings", "child_timings_s"})


def differences(a, b, rtol: float, atol: float, path: str = "", allow_new: bool = False) -> Iterator[tuple[str, str]]:
    """Paths where ``a`` and ``b`` differ, with a description (timings skipped; with ``allow_new``,
    keys only in ``b`` too)."""
    if isinstance(a, dict) and isinstance(b, dict):
        for key in sorted(set(a) | set(b)):
            if key in IGNORED_KEYS or (allow_new and key not in a):
                continue
            if key not in a or key not in b:
                yield f"{path}/{key}", "only in " + ("the second" if key not in a else "the first")
                continue
            yield from differences(a[key], b[key], rtol, atol, f"{path}/{key}", allow_new)
    elif isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            yield path, f"lengths {len(a)} and {len(b)}"
            return
        a, b = _tie_order(a), _tie_order(b)
        for k, (x, y) in enumerate(zip(a, b, strict=True)):
            yield from differences(x, y, rtol, atol, f"{path}[{k}]", allow_new)
    elif isinstance(a, float) or isinstance(b, float):
        if not (isinstance(a, (int, float)) and isinstance(b, (int, float))) or isinstance(a, bool):
            yield path, f"{a!r} and {b!r}"
        elif not _close(float(a), float(b), rtol, atol):
            yield path, f"{a!r} and {b!r} (relative difference {abs(a - b) / max(abs(a), abs(b)):.1e})"
    elif a != b or type(a) is not type(b):
        yield path, f"{a!r} and {b!r}"


def _is_ranking(v: list) -> bool:
    return bool(v) and all(isinstance(x, list) and len(x) == 2 and isinstance(x[0], str)
                           and isinstance(x[1], (int, float)) for x in v)


def _tie_order(v: list) -> list:
    """A ranking ``[[name, value], ...]`` with the names of equal values (to 1e-12) in name
    order: which of two equal entries comes first is not a result (mirror-symmetric errors).
    The names of the last group, which may continue past the end of a top-k list, become
    ``"(tied at the end)"``."""
    if not _is_ranking(v):
        return v
    out, k = [list(x) for x in v], 0
    while k < len(out):
        j = k
        while j + 1 < len(out) and abs(out[j + 1][1] - out[k][1]) <= 1e-12 * max(abs(out[k][1]), 1e-300):
            j += 1
        out[k:j + 1] = sorted(out[k:j + 1], key=lambda x: x[0])
        k = j + 1
    last = out[-1][1]
    for x in out:
        if abs(x[1] - last) <= 1e-12 * max(abs(last), 1e-300):
            x[0] = "(tied at the end)"
    return out


def _close(a: float, b: float, rtol: float, atol: float) -> bool:
    if math.isnan(a) or math.isnan(b):
        return math.isnan(a) and math.isnan(b)
    return a == b or abs(a - b) <= max(rtol * max(abs(a), abs(b)), atol)


def max_relative_difference(a, b, atol: float) -> float:
    """Largest relative difference of the floats both summaries hold at the same path (values
    of round-off size, below ``atol``, aside)."""
    if isinstance(a, dict) and isinstance(b, dict):
        return max((max_relative_difference(a[k], b[k], atol) for k in set(a) & set(b) if k not in IGNORED_KEYS),
                   default=0.0)
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        return max((max_relative_difference(x, y, atol) for x, y in zip(a, b, strict=True)), default=0.0)
    if isinstance(a, float) and isinstance(b, float) and math.isfinite(a) and math.isfinite(b) and a != b:
        return abs(a - b) / max(abs(a), abs(b)) if max(abs(a), abs(b)) > atol else 0.0
    return 0.0


def added_keys(a, b, path: str = "") -> list[str]:
    """Paths of the keys only in ``b`` (timings aside)."""
    if not (isinstance(a, dict) and isinstance(b, dict)):
        return []
    out = []
    for key in b:
        if key in IGNORED_KEYS:
            continue
        out += [f"{path}/{key}"] if key not in a else added_keys(a[key], b[key], f"{path}/{key}")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("first")
    ap.add_argument("second")
    ap.add_argument("--rtol", type=float, default=1e-9)
    ap.add_argument("--atol", type=float, default=1e-9,
                    help="summaries hold um, deg, %% and ratios: 1e-9 is round-off")
    ap.add_argument("--allow-new", action="store_true",
                    help="keys only in the second file (new stages or settings) are listed, not differences")
    args = ap.parse_args(argv)
    with open(args.first, encoding="utf-8") as f:
        a = json.load(f)
    with open(args.second, encoding="utf-8") as f:
        b = json.load(f)
    diffs = list(differences(a, b, args.rtol, args.atol, allow_new=args.allow_new))
    for path, what in diffs:
        print(f"{path}: {what}")
    if args.allow_new and (new := added_keys(a, b)):
        print(f"new in the second ({len(new)}, not compared): {', '.join(new)}")
    worst = max_relative_difference(a, b, args.atol)
    if diffs:
        print(f"DIFFERENT: {len(diffs)} values differ beyond rtol {args.rtol:g} / atol {args.atol:g}")
        return 1
    print(f"same numbers (timings aside): largest relative difference of any float "
          f"above round-off {worst:.1e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
