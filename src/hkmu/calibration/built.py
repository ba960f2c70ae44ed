"""Built machines: a machine plus the actual values of its source errors and zero offsets.

A :class:`BuiltMachine` is one physical unit: the nominal machine, one error vector (the 89
source errors and 5 zero offsets of the paper's unit, in the order of
``ErrorModel(machine).errors``, SI: m and rad) and the closure that decides how its
overconstrained head settles (``paper`` or ``lstsq``, :mod:`hkmu.model.exact`).  The nominal
machine is the built machine with zeros; a Monte Carlo sample is a built machine; a
calibrated machine is a built machine whose vector was estimated, possibly with standard
deviations.

In a machine file the table ``[actual_errors]`` carries it::

    [actual_errors]
    closure = "paper"                     # paper | lstsq
    values = { dx_1_1 = 1.2e-5, dpsi_3_1 = 0.003, dw_4_1 = -8e-6 }   # m and deg
    std = { dx_1_1 = 2e-6 }               # optional, same units
    source = "calibrated 2024-05-02"      # optional
    note = "..."                          # optional

Names are those of ``hkmu errors``; missing names are 0; lengths and zero offsets in m,
orientations in degrees (:func:`hkmu.geometry.machine.is_angle_error`).
"""

from __future__ import annotations

import datetime
import math
import re
import tomllib
from dataclasses import dataclass, replace
from functools import lru_cache
from pathlib import Path

import numpy as np

from hkmu.core.exceptions import UsageError
from hkmu.core.files import atomic_write
from hkmu.geometry.machine import Machine, MachineFileError, is_angle_error
from hkmu.geometry.machine_file import load_machine, machine_from_dict
from hkmu.geometry.machine_file import machine_path as resolve_machine_path
from hkmu.model.closure import CLOSURES
from hkmu.model.errors import ErrorModel
from hkmu.statistics.accuracy import draw_samples

TABLE = "actual_errors"
KEYS = ("closure", "values", "std", "source", "note")
MAX_TOLERANCE_MULTIPLE = 100.0
"""An actual error beyond this many times its tolerance is refused as a typing error."""


@dataclass(frozen=True, eq=False)
class BuiltMachine:
    """A machine with known actual errors.

    Attributes
    ----------
    machine : Machine
    errors : ndarray (n,)
        Actual source errors and zero offsets, SI (m, rad), in the order of ``model.errors``.
    closure : str
        ``"paper"`` or ``"lstsq"``.
    std : ndarray (n,) or None
        Standard deviations of the values (a calibrated machine), SI; NaN where unknown.
    source, note : str
        Where the values come from (``"drawn from the tolerances, seed 1"``) and a free note.
    """

    machine: Machine
    errors: np.ndarray
    closure: str = "paper"
    std: np.ndarray | None = None
    source: str = ""
    note: str = ""

    def __post_init__(self):
        if self.closure not in CLOSURES:
            raise ValueError(f"closure must be one of {', '.join(CLOSURES)}, got {self.closure!r}")
        n = len(self.model.errors)
        errors = np.asarray(self.errors, float)
        if errors.shape != (n,) or not np.all(np.isfinite(errors)):
            raise ValueError(f"errors: expected {n} finite values (m, rad), got shape {errors.shape}")
        object.__setattr__(self, "errors", errors)
        if self.std is not None:
            std = np.asarray(self.std, float)
            if std.shape != (n,):
                raise ValueError(f"std: expected shape ({n},), got {std.shape}")
            object.__setattr__(self, "std", std)

    @property
    def model(self) -> ErrorModel:
        """The error model (this closure, the machine's tool offset)."""
        return error_model(self.machine, self.closure)

    def model_at(self, tool_offset: float | None) -> ErrorModel:
        """The error model with another tool offset (m), or this one for ``None``."""
        if tool_offset is None or tool_offset == self.model.tool_offset:
            return self.model
        return ErrorModel(self.machine, self.closure, tool_offset=tool_offset)

    @property
    def names(self) -> list[str]:
        return self.model.names

    @property
    def is_nominal(self) -> bool:
        return not np.any(self.errors)

    def with_errors(self, errors, std=None, **changes) -> BuiltMachine:
        """The same machine with another error vector (SI), e.g. an estimate."""
        return replace(self, errors=np.asarray(errors, float), std=std, **changes)

    def file_values(self, values=None) -> dict[str, float]:
        """Nonzero values by name in file units (m, deg)."""
        values = self.errors if values is None else values
        return {n: (math.degrees(v) if is_angle_error(n) else float(v))
                for n, v in zip(self.names, values, strict=True) if v != 0 and np.isfinite(v)}


@lru_cache(maxsize=32)
def error_model(machine: Machine, closure: str = "paper") -> ErrorModel:
    """The :class:`~hkmu.model.errors.ErrorModel` of a machine and closure, built once (machines are immutable)."""
    return ErrorModel(machine, closure)


def nominal(machine: Machine, closure: str = "paper") -> BuiltMachine:
    """The machine without errors."""
    return BuiltMachine(machine, np.zeros(len(error_model(machine, closure).errors)), closure)


def _file_number(source: str, where: str, value, unit: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise MachineFileError(source, where, f"must be a finite number in {unit}, got {value!r}")
    return float(value)


def _named_values(source: str, table, where: str, model: ErrorModel, *, limit: bool) -> np.ndarray:
    """A ``{name = value}`` table (m, deg) as an SI vector in model order."""
    if not isinstance(table, dict):
        raise MachineFileError(source, where, "must be a table of error name = value (m, or deg for orientations)")
    index = {e.name: k for k, e in enumerate(model.errors)}
    out = np.zeros(len(index))
    for name, raw in table.items():
        path = f"{where}.{name}"
        if name not in index:
            raise MachineFileError(source, path, "not an error of this machine (hkmu errors lists them)")
        angle = is_angle_error(name)
        unit = "deg" if angle else "m"
        v = _file_number(source, path, raw, unit)
        si = math.radians(v) if angle else v
        tol = model.errors[index[name]].tolerance
        if limit and abs(si) > MAX_TOLERANCE_MULTIPLE * tol:
            shown = math.degrees(tol) if angle else tol
            raise MachineFileError(source, path, f"|{v:g}| {unit} is beyond {MAX_TOLERANCE_MULTIPLE:g} times its "
                                                 f"tolerance ({shown:g} {unit})")
        if not limit and si < 0:
            raise MachineFileError(source, path, f"a standard deviation must be >= 0 {unit}, got {v:g}")
        out[index[name]] = si
    return out


def parse_actual_errors(machine: Machine, table, source: str | None = None,
                        closure: str | None = None) -> BuiltMachine:
    """A :class:`BuiltMachine` from the ``[actual_errors]`` table of a machine file.

    Parameters
    ----------
    table : dict or None
        The parsed table; ``None`` gives the nominal machine.
    closure : str, optional
        Overrides the table's closure (default: the table's, else ``"paper"``).

    Raises
    ------
    MachineFileError
        One line naming the file and the field (``actual_errors.values.dx_1_1``).
    """
    source = machine.source if source is None else source
    if table is None:
        return nominal(machine, closure or "paper")
    if not isinstance(table, dict):
        raise MachineFileError(source, TABLE, "must be a table ([actual_errors])")
    unknown = sorted(set(table) - set(KEYS))
    if unknown:
        raise MachineFileError(source, f"{TABLE}.{unknown[0]}", f"unknown key (allowed: {', '.join(KEYS)})")
    cl = table.get("closure", "paper")
    if cl not in CLOSURES:
        raise MachineFileError(source, f"{TABLE}.closure", f"must be one of {', '.join(CLOSURES)}, got {cl!r}")
    for key in ("source", "note"):
        if not isinstance(table.get(key, ""), str):
            raise MachineFileError(source, f"{TABLE}.{key}", f"must be a string, got {table[key]!r}")
    model = error_model(machine, closure or cl)
    values = _named_values(source, table.get("values", {}), f"{TABLE}.values", model, limit=True)
    std = None
    if "std" in table:
        given = _named_values(source, table["std"], f"{TABLE}.std", model, limit=False)
        std = np.where([n in table["std"] for n in model.names], given, np.nan)
    return BuiltMachine(machine, values, closure or cl, std=std, source=table.get("source", ""),
                        note=table.get("note", ""))


def built_machine(machine: Machine, closure: str | None = None) -> BuiltMachine:
    """The built machine a machine file describes (its ``[actual_errors]``; nominal without one)."""
    return parse_actual_errors(machine, machine.raw.get(TABLE), machine.source, closure)


def load_built_machine(path: str | Path | None = None, closure: str | None = None) -> BuiltMachine:
    """Read a machine file and its ``[actual_errors]`` table (``None``: the shipped machine, nominal)."""
    return built_machine(load_machine(path), closure)


def draw(machine: Machine, seed: int = 0, closure: str = "paper") -> BuiltMachine:
    """A built machine drawn from the tolerances: ``N(0, sigma^2)``, ``sigma = tol * sigma_fraction``.

    It is sample 0 of the Monte Carlo machines of the same seed
    (:func:`hkmu.statistics.accuracy.draw_samples`), so ``hkmu draw --seed S`` gives the first machine of
    ``hkmu accuracy --seed S``.
    """
    model = error_model(machine, closure)
    return BuiltMachine(machine, draw_samples(model.sigmas, 1, seed)[0], closure,
                        source=f"drawn from the tolerances, seed {seed}")


# ---------------------------------------------------------------------------------------
# writing
# ---------------------------------------------------------------------------------------


def _toml_string(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'


def actual_errors_text(built: BuiltMachine, comment: str = "") -> str:
    """The ``[actual_errors]`` table of a built machine as TOML text (values in m and deg, exact repr)."""
    lines = [f"[{TABLE}]"]
    lines += [f"# {c}" for c in comment.splitlines() if c.strip()]
    lines.append(f"closure = {_toml_string(built.closure)}")
    for key in ("source", "note"):
        if getattr(built, key):
            lines.append(f"{key} = {_toml_string(getattr(built, key))}")
    lines += ["", f"[{TABLE}.values]", "# error name = actual value (m for positions and zero offsets, deg for "
                                       "orientations); missing names are 0"]
    lines += [f"{n} = {v!r}" for n, v in built.file_values().items()]
    if built.std is not None:
        std = {n: (math.degrees(v) if is_angle_error(n) else float(v))
               for n, v in zip(built.names, built.std, strict=True) if np.isfinite(v)}
        lines += ["", f"[{TABLE}.std]", "# standard deviation of each value, same units"]
        lines += [f"{n} = {v!r}" for n, v in std.items()]
    return "\n".join(lines) + "\n"


_HEADER = re.compile(r"^\s*\[\[?\s*([A-Za-z0-9_\-\".]+?)\s*\]\]?\s*(#.*)?$")


def _strip_table(text: str) -> str:
    """``text`` without its ``[actual_errors]`` and ``[actual_errors.*]`` tables (line based)."""
    out, skipping = [], False
    for line in text.splitlines(keepends=True):
        m = _HEADER.match(line)
        if m:
            name = m.group(1).replace('"', "")
            skipping = name == TABLE or name.startswith(TABLE + ".")
        if not skipping:
            out.append(line)
    return "".join(out)


def with_actual_errors(text: str, built: BuiltMachine, comment: str = "", source: str = "<machine>") -> str:
    """A machine file's text, unchanged, with its ``[actual_errors]`` table appended (or replaced).

    Raises
    ------
    MachineFileError
        When the table cannot be replaced line by line (e.g. written as an inline table
        at the top); the result is checked by parsing it back.
    """
    stripped = _strip_table(text)
    try:
        before, after = tomllib.loads(text), tomllib.loads(stripped)
    except tomllib.TOMLDecodeError as exc:
        raise MachineFileError(source, f"not valid TOML ({exc})") from None
    before.pop(TABLE, None)
    if TABLE in after or after != before:
        raise MachineFileError(source, TABLE, "cannot replace this table automatically (write it as an "
                                              "[actual_errors] table, or remove it) ")
    new = stripped.rstrip("\n") + "\n\n" + actual_errors_text(built, comment)
    back = built_machine(machine_from_dict(tomllib.loads(new), source), built.closure)
    if not np.allclose(back.errors, built.errors, rtol=1e-14, atol=0):
        raise AssertionError("the written [actual_errors] table does not read back")  # a bug, not bad input
    return new


def write_built_machine(built: BuiltMachine, out: str | Path, *, machine_path: str | Path | None = None,
                        comment: str = "") -> Path:
    """Write the machine file ``machine_path`` (default the shipped one) with ``built``'s table to ``out``.

    Refuses to overwrite the input machine file (:class:`~hkmu.core.exceptions.UsageError`).
    """
    src = resolve_machine_path(machine_path)[0]
    out = Path(out)
    if out.exists() and src.exists() and out.resolve() == src.resolve():
        raise UsageError("--out", f"{out}: is the input machine file; write the built machine to another file")
    if out.is_dir():
        raise UsageError("--out", f"{out}: is a folder; give a file name such as built.toml")
    source = str(machine_path) if machine_path is not None else built.machine.source
    text = with_actual_errors(src.read_text(encoding="utf-8"), built, comment, source)
    return atomic_write(out, lambda f: f.write(text))


def draw_comment(seed: int, sigma_fraction: float, closure: str) -> str:
    """The ``#`` comment ``hkmu draw`` writes into the table: seed, distribution, date."""
    today = datetime.date.today().isoformat()
    return (f"hkmu draw --seed {seed} --closure {closure} on {today}: every error drawn from N(0, sigma^2), "
            f"sigma = tolerance * {sigma_fraction:.6g} (Monte Carlo machine 0 of seed {seed})")


# ---------------------------------------------------------------------------------------
# showing
# ---------------------------------------------------------------------------------------


def describe(built: BuiltMachine, top: int = 8) -> dict:
    """Summary of a built machine for ``hkmu info``: closure, source, counts, largest errors (file units)."""
    tol = built.model.tolerances
    ratio = np.abs(built.errors) / np.where(tol > 0, tol, np.inf)
    order = [k for k in np.argsort(-ratio) if built.errors[k] != 0][:top]
    units = ["deg" if is_angle_error(n) else "m" for n in built.names]
    return {
        "closure": built.closure, "source": built.source, "note": built.note,
        "n_nonzero": int(np.count_nonzero(built.errors)), "n_errors": len(built.errors),
        "has_std": built.std is not None,
        "values": built.file_values(),
        "largest": [{"name": built.names[k], "value": built.file_values()[built.names[k]], "unit": units[k],
                     "tolerances": float(ratio[k])} for k in order],
    }


def describe_machine(machine: Machine) -> dict | None:
    """:func:`describe` of a machine file's ``[actual_errors]`` table (``None`` without one)."""
    return describe(built_machine(machine)) if TABLE in machine.raw else None


def actual_errors_lines(machine: Machine) -> list[str]:
    """Lines for ``hkmu info``: the machine's actual errors (empty when it has none)."""
    if TABLE not in machine.raw:
        return []
    d = describe(built_machine(machine))
    head = (f"Actual errors ({d['closure']} closure): {d['n_nonzero']} of {d['n_errors']} nonzero"
            + (f"; {d['source']}" if d["source"] else "") + ("; with standard deviations" if d["has_std"] else ""))
    big = ", ".join(f"{r['name']} = {r['value']:.3g} {r['unit']} ({r['tolerances']:.2f} tol)" for r in d["largest"])
    return [head] + ([f"  largest relative to the tolerance: {big}"] if big else []) + (
        [f"  note: {d['note']}"] if d["note"] else [])
