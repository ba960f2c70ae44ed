"""Typed, checked access to the fields of a TOML table (:class:`FieldReader`): each value read is
checked where it is read and refused with one line naming the file, the field's path and what is
allowed (:class:`hkmu.geometry.machine.MachineFileError`).  Lengths in m, angles where a field says.
"""

from __future__ import annotations

import math
import re
from typing import Any, NoReturn

import numpy as np

from hkmu.core.limits import MAX_COORDINATE_M
from hkmu.geometry.machine import MachineFileError

LENGTH_M = (1e-6, 1e3)
"""Allowed dimensions (link lengths, base height), m: 1 um to 1 km."""
MAX_DIRECTION_COMPONENT = 1e3
"""Largest |component| of a direction before it is normalised (its norm cannot overflow)."""
PLAIN_KEY = re.compile(r"[A-Za-z0-9_\-.*\[\]]+")
"""A key written bare in a field path (others are quoted); also the paths built here: errors[2], limbs[*].x."""


def shown(v: Any, limit: int = 60) -> str:
    """``repr`` of a value from a file, shortened to one short line."""
    text = repr(v)
    return text if len(text) <= limit else text[:limit - 4] + " ..."


def key_text(key: Any) -> str:
    """A key as it appears in a field path: bare when plain, else quoted with escapes."""
    key = str(key)
    return key if PLAIN_KEY.fullmatch(key) else ascii(key)


def float_or_none(v: Any) -> float | None:
    """``float(v)`` for an int or a float (not a bool) that fits a float, else ``None``."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return None
    try:
        return float(v)
    except OverflowError:  # an integer literal of hundreds of digits
        return None


def has_control(text: str, allowed: str = "") -> bool:
    return any(not ch.isprintable() and ch not in allowed for ch in text)


class FieldReader:
    """Typed access to one TOML table with errors that name file and field."""

    def __init__(self, source: str, table: Any, where: str, allowed: set[str]):
        self.source = source
        self.where = where
        if not isinstance(table, dict):
            self.fail("", f"must be a table, got {type(table).__name__}")
        unknown = sorted(set(table) - allowed)
        if unknown:
            self.fail(unknown[0], f"unknown key (allowed: {', '.join(sorted(allowed))})")
        self.table = table

    def path(self, key: str) -> str:
        if not key:
            return self.where or "<top>"
        return f"{self.where}.{key_text(key)}" if self.where else key_text(key)

    def fail(self, key: str, message: str) -> NoReturn:
        raise MachineFileError(self.source, self.path(key), message)

    def has(self, key: str) -> bool:
        return key in self.table

    def string(self, key: str, default: str | None = None, *, allow: str = "") -> str:
        """A string without control characters (except those in ``allow``)."""
        if key not in self.table:
            if default is None:
                self.fail(key, "missing (a string)")
            return default
        v = self.table[key]
        if not isinstance(v, str):
            self.fail(key, f"must be a string, got {type(v).__name__} {shown(v)}")
        if has_control(v, allow):
            self.fail(key, f"must not contain control characters, got {shown(v)}")
        return v

    def name(self, key: str, default: str, pattern: str, what: str) -> str:
        """A name used in error or actuator names: ``pattern`` (a regular expression) in full."""
        v = self.string(key, default)
        if not re.fullmatch(pattern, v):
            self.fail(key, f"must be {what}, got {shown(v)}")
        return v

    def number(self, key: str, default: float | None = None, *, positive: bool = False,
               nonnegative: bool = False, low: float | None = None, high: float | None = None,
               unit: str = "") -> float:
        """A finite number; ``positive`` / ``nonnegative`` / ``[low, high]`` bound it."""
        if key not in self.table:
            if default is None:
                self.fail(key, f"missing (a number{', ' + unit if unit else ''})")
            return float(default)
        raw = self.table[key]
        v = float_or_none(raw)
        u = f" {unit}" if unit else ""
        if v is None and isinstance(raw, int) and not isinstance(raw, bool):
            self.fail(key, f"must be a finite number{' in ' + unit if unit else ''}, got an integer of about "
                           f"{int(raw.bit_length() * math.log10(2)) + 1} digits (too large for a float)")
        if v is None or not math.isfinite(v):
            self.fail(key, f"must be a finite number{' in ' + unit if unit else ''}, got {shown(raw)}")
        if positive and v <= 0:
            self.fail(key, f"must be > 0{u}, got {v:g}")
        if nonnegative and v < 0:
            self.fail(key, f"must be >= 0{u}, got {v:g}")
        if low is not None and high is not None and not (low <= v <= high):
            self.fail(key, f"must be in [{low:g}, {high:g}]{u}, got {v:g}")
        if low is not None and high is None and v < low:
            self.fail(key, f"must be >= {low:g}{u}, got {v:g}")
        if high is not None and low is None and v > high:
            self.fail(key, f"must be <= {high:g}{u}, got {v:g}")
        return v + 0.0 if nonnegative else v  # -0.0 is 0 (a cost 1/t of -inf otherwise)

    def length(self, key: str, default: float | None = None) -> float:
        """A dimension in m, within :data:`LENGTH_M`."""
        v = self.number(key, default, positive=True, unit="m")
        if not LENGTH_M[0] <= v <= LENGTH_M[1]:
            self.fail(key, f"must be in [{LENGTH_M[0]:g}, {LENGTH_M[1]:g}] m, got {v:g}")
        return v

    def _numbers(self, key: str, v: Any, n: int, what: str) -> list[float]:
        vals = [float_or_none(c) for c in v] if isinstance(v, list) else []
        if not isinstance(v, list) or len(v) != n or any(c is None or not math.isfinite(c) for c in vals):
            self.fail(key, f"must be {what}, got {shown(v)}")
        return [float(c) for c in vals if c is not None]  # all finite (checked above)

    def vector(self, key: str, default=None, *, unit_length: bool = False) -> np.ndarray:
        """A point (m, each component within :data:`MAX_COORDINATE_M`) or, with ``unit_length``,
        a direction (components within :data:`MAX_DIRECTION_COMPONENT`), returned normalised."""
        if key not in self.table:
            if default is None:
                self.fail(key, "missing (a list of 3 numbers)")
            v = default
        else:
            v = self.table[key]
        arr = np.array(self._numbers(key, v, 3, "a list of 3 finite numbers"), dtype=float)
        bound = MAX_DIRECTION_COMPONENT if unit_length else MAX_COORDINATE_M
        if np.abs(arr).max() > bound:
            self.fail(key, f"components must be within +-{bound:g}{'' if unit_length else ' m'}, got {shown(v)}")
        if unit_length:
            scale = np.abs(arr).max()
            n = scale * np.linalg.norm(arr / scale) if scale > 0 else 0.0
            if n < 1e-12:
                self.fail(key, f"must be a non-zero direction, got {shown(v)}")
            arr = arr / n
        return arr

    def interval(self, key: str, *, unit: str, low: float | None = None, high: float | None = None
                 ) -> tuple[float, float]:
        """``[min, max]`` with min < max; ``low`` / ``high`` bound it."""
        if key not in self.table:
            self.fail(key, f"missing ([min, max] in {unit})")
        lo, hi = self._numbers(key, self.table[key], 2, f"[min, max] in {unit}")
        if not lo < hi:
            self.fail(key, f"inverted or empty range [{lo:g}, {hi:g}] {unit}: min must be < max")
        if low is not None and lo < low:
            self.fail(key, f"min must be >= {low:g} {unit}, got {lo:g}")
        if high is not None and hi > high:
            self.fail(key, f"max must be <= {high:g} {unit}, got {hi:g}")
        return lo, hi

    def stroke(self, key: str) -> tuple[float, float]:
        return self.interval(key, unit="m", low=-MAX_COORDINATE_M, high=MAX_COORDINATE_M)

    def vector_value(self, key: str, value: Any, *, unit_length: bool = False) -> np.ndarray:
        """:meth:`vector` of a value that is not a key of this table (an item of a list), named ``key``."""
        return self.vector(key, default=value, unit_length=unit_length)

    def number_value(self, key: str, value: Any, **bounds) -> float:
        """:meth:`number` of a value that is not a key of this table (an item of a list), named ``key``."""
        return FieldReader(self.source, {key: value}, self.where, {key}).number(key, **bounds)

    def sub_at(self, key: str, index: int, allowed: set[str]) -> FieldReader:
        """Table ``index`` of the array of tables ``key``, whose keys must be among ``allowed``."""
        return FieldReader(self.source, self.table[key][index], f"{self.path(key)}[{index}]", allowed)

    def sub(self, key: str, allowed: set[str]) -> FieldReader:
        """The table ``key`` (required), whose keys must be among ``allowed``."""
        if key not in self.table:
            self.fail(key, "missing table")
        return FieldReader(self.source, self.table[key], self.path(key), allowed)

    def array_of_tables(self, key: str) -> list:
        v = self.table.get(key)
        if not isinstance(v, list) or not all(isinstance(t, dict) for t in v):
            self.fail(key, "missing or not an array of tables ([[...]])")
        return v
