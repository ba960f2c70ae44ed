"""Shared helpers of the benchmarks: timing, the result row, the table."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

HERE = Path(__file__).resolve().parent


@dataclass
class Row:
    """One line of the benchmark table.

    ``value`` and ``baseline`` are in ``unit``; ``ratio`` is the speed-up of the current code
    over the baseline (the code at commit ``BASELINE_COMMIT``, see ``_worktree.py``) measured in
    the same run, the two alternated; ``higher_is_better`` for rates.
    """

    figure: str
    value: float
    baseline: float | None
    unit: str
    target: float
    higher_is_better: bool = False
    note: str = ""

    @property
    def ratio(self) -> float | None:
        if self.baseline is None:
            return None
        return self.value / self.baseline if self.higher_is_better else self.baseline / self.value

    @property
    def ok(self) -> bool:
        return self.value >= self.target if self.higher_is_better else self.value <= self.target

    def cells(self) -> list[str]:
        fmt = _fmt
        target = (">= " if self.higher_is_better else "<= ") + fmt(self.target)
        return [self.figure, f"{fmt(self.value)} {self.unit}",
                "-" if self.baseline is None else f"{fmt(self.baseline)} {self.unit}",
                "-" if self.ratio is None else f"{self.ratio:.1f}x", f"{target} {self.unit}",
                "ok" if self.ok else "MISSED"]


def _fmt(v: float) -> str:
    return f"{v:,.0f}" if abs(v) >= 1000 else f"{v:.3g}"


HEADERS = ["figure", "value", "baseline", "ratio", "target", "ok"]


def table(rows: list[Row]) -> str:
    """The rows as a Markdown table (notes below it)."""
    cells = [HEADERS] + [r.cells() for r in rows]
    widths = [max(len(c[k]) for c in cells) for k in range(len(HEADERS))]
    line = lambda c: "| " + " | ".join(x.ljust(w) for x, w in zip(c, widths, strict=True)) + " |"  # noqa: E731
    out = [line(cells[0]), "|" + "|".join("-" * (w + 2) for w in widths) + "|"] + [line(c) for c in cells[1:]]
    out += [f"* {r.figure}: {r.note}" for r in rows if r.note]
    return "\n".join(out)


def best_time(f: Callable[[], object], repeat: int = 3) -> float:
    """Smallest wall time of ``repeat`` calls of ``f``, s."""
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        f()
        best = min(best, time.perf_counter() - t0)
    return best
