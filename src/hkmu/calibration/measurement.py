"""Measurements of a built machine: kinds, models, noise, and the CSV files they come in.

Three kinds of instrument reading, each a function of the actual platform pose relative to
the worktable (``R``, ``p``: orientation and ``O'`` in worktable axes, from
:func:`hkmu.calibration.motion.forward_kinematics`):

``point``     a target (laser-tracker reflector, R-test sphere, probe tip) at ``offset_m``
              from ``O'`` along the spindle axis: its position ``x_m, y_m, z_m`` in the
              worktable frame.  Two or more offsets at one command make the tool axis
              observable.
``pose``      a 6-D probe: ``x_m, y_m, z_m`` of ``O'`` and the rotation vector
              ``rx_rad, ry_rad, rz_rad`` of the platform frame's orientation (worktable axes).
``distance``  a double ballbar between a pivot on the table (``px_m, py_m, pz_m``, worktable
              frame) and a target at ``offset_m``: ``distance_m``.

Noise is Gaussian and independent per value: ``sigma_m`` on lengths and coordinates,
``sigma_rad`` on each rotation-vector component; rows may carry their own ``sigma_m`` (and
``sigma_rad``).

CSV files (the interface to real instruments as much as to :func:`simulate`): ``#`` lines
are comments, then one header line, then one row per reading.  Every file has the commanded
actuator values ``d1_m .. d5_m``; the kind follows from the columns, and a file holds one
kind.  The *commands CSV* (``d1_m .. d5_m`` and any other columns) is read by ``hkmu fk``,
``hkmu simulate`` and the calibration; the *targets CSV* of ``hkmu correct`` holds nominal
poses ``psi_deg, theta_deg, x_m, y_m, z_m`` or CL data ``x_m, y_m, z_m, i, j, k``.  Readers
check everything and stop with one line, ``<file>: row 7 (line 12): x_m: <what is allowed>``
(rows count the data lines from 1).
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hkmu.core.exceptions import DataFileError
from hkmu.core.files import write_csv
from hkmu.core.screws import skew, so3_log
from hkmu.geometry.machine_file import MAX_COORDINATE_M

KINDS = ("point", "pose", "distance")
COMMAND_COLUMNS = ("d1_m", "d2_m", "d3_m", "d4_m", "d5_m")
VALUE_COLUMNS = {
    "point": ("offset_m", "x_m", "y_m", "z_m"),
    "pose": ("x_m", "y_m", "z_m", "rx_rad", "ry_rad", "rz_rad"),
    "distance": ("px_m", "py_m", "pz_m", "offset_m", "distance_m"),
}
"""Columns of each kind after the commands (the observed values and what places them)."""
OBSERVED = {"point": ("x_m", "y_m", "z_m"), "pose": ("x_m", "y_m", "z_m", "rx_rad", "ry_rad", "rz_rad"),
            "distance": ("distance_m",)}
"""The observed values of each kind, in the order of :func:`predict`."""
LENGTH_RANGE = (-MAX_COORDINATE_M, MAX_COORDINATE_M)
"""Measured positions, distances, target offsets and pivots, m (beyond, the products overflow)."""
ROTATION_RANGE = (-10.0, 10.0)
"""Measured rotation-vector components, rad."""
PLAUSIBLE_LENGTH_M = 10.0
"""A target's coordinate beyond this (m) belongs to no machining unit: the file is read as in mm."""
SIGMA_RANGES = {"m": (1e-12, MAX_COORDINATE_M), "rad": (1e-15, 10.0)}
"""Stated standard deviations: at least a picometre (or 1e-15 rad), so that the weights stay finite."""
SIGMA_COLUMNS = {"point": ("sigma_m",), "pose": ("sigma_m", "sigma_rad"), "distance": ("sigma_m",)}
_MARKERS = {"pose": ("rx_rad", "ry_rad", "rz_rad"), "distance": ("distance_m", "px_m", "py_m", "pz_m")}
POSE_TARGET_COLUMNS = ("psi_deg", "theta_deg", "x_m", "y_m", "z_m")
CL_TARGET_COLUMNS = ("x_m", "y_m", "z_m", "i", "j", "k")
DEFAULT_PIVOT_M = (0.0, 0.0, 0.0)
"""Default ballbar pivot: the worktable origin ``P``."""


# ---------------------------------------------------------------------------------------
# measurement models
# ---------------------------------------------------------------------------------------


def point_model(R, p, spindle_axis, offset) -> np.ndarray:
    """Target at ``offset`` (N,) from ``O'`` along the spindle axis, worktable frame, (N, 3), m."""
    return p + np.asarray(offset, float)[..., None] * (R @ np.asarray(spindle_axis, float))


def pose_model(R, p) -> np.ndarray:
    """``O'`` and the rotation vector of the platform orientation, (N, 6), m and rad."""
    return np.concatenate([p, so3_log(R)], axis=-1)


def distance_model(R, p, spindle_axis, offset, pivot) -> np.ndarray:
    """Distance from a table pivot (N, 3) to the target at ``offset``, (N, 1), m."""
    return np.linalg.norm(point_model(R, p, spindle_axis, offset) - pivot, axis=-1)[..., None]


def predict(kind: str, R, p, spindle_axis, offset=None, pivot=None) -> np.ndarray:
    """The values an instrument of ``kind`` reads at actual poses (R, p): (N, 3), (N, 6) or (N, 1)."""
    if kind == "point":
        return point_model(R, p, spindle_axis, offset)
    if kind == "pose":
        return pose_model(R, p)
    if kind == "distance":
        return distance_model(R, p, spindle_axis, offset, pivot)
    raise ValueError(f"kind must be one of {', '.join(KINDS)}, got {kind!r}")


def _so3_left_jacobian_inverse(r: np.ndarray) -> np.ndarray:
    r"""Inverse left Jacobian of SO(3) at rotation vectors r (N, 3): ``d log(exp(w) exp(r)) / dw`` at w = 0.

    .. math:: J_l^{-1}(r) = I - \tfrac12 [r]
              + \Big(\frac{1}{\theta^2} - \frac{1 + \cos\theta}{2\theta\sin\theta}\Big)[r]^2
    """
    th = np.linalg.norm(r, axis=-1)
    small = th < 1e-6
    ts = np.where(small, 1.0, th)
    coef = np.where(small, 1.0 / 12.0 + th**2 / 720.0, 1.0 / ts**2 - (1 + np.cos(ts)) / (2 * ts * np.sin(ts)))
    K = skew(r)
    return np.eye(3) - 0.5 * K + coef[:, None, None] * (K @ K)


def model_jacobian(kind: str, R, p, spindle_axis, offset=None, pivot=None, reference=None) -> np.ndarray:
    """Derivatives of :func:`predict` by a small platform twist ``(omega, v)``, (N, k, 6).

    The twist moves the platform relative to the worktable: ``omega`` its rotation and ``v``
    the displacement of the point ``reference`` (N, 3), both in worktable axes (default
    ``O'``); chained with the linear error map (whose rows are such a twist at the tool point)
    it gives the measurements' sensitivity to the errors.
    """
    R = np.asarray(R, float)
    p = np.asarray(p, float)
    ref = p if reference is None else np.broadcast_to(np.asarray(reference, float), p.shape)
    N = len(p)

    def moving(x):  # d x / d twist for a platform point x: v + omega x (x - ref)
        J = np.zeros((N, 3, 6))
        J[:, :, :3] = -skew(x - ref)
        J[:, :, 3:] = np.eye(3)
        return J

    if kind == "point":
        return moving(point_model(R, p, spindle_axis, offset))
    if kind == "pose":
        J = np.zeros((N, 6, 6))
        J[:, :3] = moving(p)
        J[:, 3:, :3] = _so3_left_jacobian_inverse(so3_log(R))
        return J
    if kind == "distance":
        t = point_model(R, p, spindle_axis, offset)
        u = t - pivot
        u = u / np.linalg.norm(u, axis=-1, keepdims=True)
        return np.einsum("ni,nij->nj", u, moving(t))[:, None, :]
    raise ValueError(f"kind must be one of {', '.join(KINDS)}, got {kind!r}")


# ---------------------------------------------------------------------------------------
# data
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Measurements:
    """One file's readings (one kind), SI.

    Attributes
    ----------
    kind : str  ``point``, ``pose`` or ``distance``.
    d : (N, 5)  commanded actuator values, m.
    values : (N, k)  the observed values (:data:`OBSERVED` of the kind).
    offset : (N,) or None  target distance from ``O'`` along the spindle axis (point, distance), m.
    pivot : (N, 3) or None  ballbar pivot on the table (distance), m.
    sigma_m, sigma_rad : (N,) or None  per-row standard deviations.
    source : str  the file (or ``"<simulated>"``).
    comments : tuple of str  the ``#`` lines (without ``#``).
    extra : dict  other columns, name -> list of the cells' text.
    """

    kind: str
    d: np.ndarray
    values: np.ndarray
    offset: np.ndarray | None = None
    pivot: np.ndarray | None = None
    sigma_m: np.ndarray | None = None
    sigma_rad: np.ndarray | None = None
    source: str = "<simulated>"
    comments: tuple = ()
    extra: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.d)

    def predict(self, R, p, spindle_axis) -> np.ndarray:
        """What these readings would be at actual poses (R, p), one per row."""
        return predict(self.kind, R, p, spindle_axis, self.offset, self.pivot)

    def sigmas(self) -> np.ndarray | None:
        """Standard deviation of every value (N, k), or None when the rows carry none."""
        if self.sigma_m is None:
            return None
        if self.kind != "pose":
            return np.repeat(self.sigma_m[:, None], self.values.shape[1], axis=1)
        rad = self.sigma_rad if self.sigma_rad is not None else np.full(len(self), np.nan)
        return np.concatenate([np.repeat(self.sigma_m[:, None], 3, 1), np.repeat(rad[:, None], 3, 1)], axis=1)


def add_noise(values: np.ndarray, kind: str, sigma_m: float, sigma_rad: float, rng: np.random.Generator
              ) -> np.ndarray:
    """Gaussian noise: ``sigma_m`` on lengths and coordinates, ``sigma_rad`` on rotation-vector components."""
    scale = np.full(values.shape[1], sigma_m)
    if kind == "pose":
        scale[3:] = sigma_rad
    return values + rng.standard_normal(values.shape) * scale


def simulate(motion, kind: str, offsets=(0.0,), pivots=(DEFAULT_PIVOT_M,), *, noise_m: float = 0.0,
             noise_rad: float = 0.0, seed: int = 0) -> Measurements:
    """What an instrument reads on a built machine at the poses of a :class:`hkmu.calibration.motion.Motion`.

    One row per command and offset (point), per command (pose), or per command, pivot and
    offset (distance); rows in that order.  Gaussian noise with a fixed seed; the rows carry
    ``sigma_m`` (and ``sigma_rad``) when the noise is not zero.
    """
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {', '.join(KINDS)}, got {kind!r}")
    if kind == "pose" and (noise_m > 0) != (noise_rad > 0):
        raise ValueError("pose measurements need both noises > 0 (their rows carry sigma_m and sigma_rad), or both 0")
    N = len(motion.d)
    offsets = np.atleast_1d(np.asarray(offsets, float))
    pivots = np.atleast_2d(np.asarray(pivots, float))
    if kind == "pose":
        idx, off, piv = np.arange(N), None, None
    elif kind == "point":
        idx, off, piv = np.repeat(np.arange(N), len(offsets)), np.tile(offsets, N), None
    else:
        idx = np.repeat(np.arange(N), len(pivots) * len(offsets))
        piv = np.tile(np.repeat(pivots, len(offsets), axis=0), (N, 1))
        off = np.tile(offsets, N * len(pivots))
    values = predict(kind, motion.R[idx], motion.p[idx], motion.spindle_axis, off, piv)
    rng = np.random.default_rng(seed)
    noisy = add_noise(values, kind, noise_m, noise_rad, rng)
    has_noise = noise_m > 0 or (kind == "pose" and noise_rad > 0)
    n = len(idx)
    return Measurements(kind=kind, d=motion.d[idx], values=noisy, offset=off, pivot=piv,
                        sigma_m=np.full(n, noise_m) if has_noise else None,
                        sigma_rad=np.full(n, noise_rad) if has_noise and kind == "pose" else None)


# ---------------------------------------------------------------------------------------
# CSV
# ---------------------------------------------------------------------------------------


def _num(v: float | np.floating | np.integer) -> str:
    return repr(float(v))  # shortest text that reads back to the same float


def _write_csv(path: str | Path, header: list[str], columns: list, comments=()) -> Path:
    """Write columns (each a sequence of numbers or strings) as a CSV file, atomically
    (:func:`hkmu.core.files.write_csv`); every number as the shortest text that reads back to it."""
    cells = [[_num(v) if isinstance(v, (float, np.floating, int, np.integer)) and not isinstance(v, bool) else v
              for v in col] for col in columns]
    return write_csv(path, header, zip(*cells, strict=True), comments)


def measurement_columns(meas: Measurements) -> tuple[list[str], list]:
    """Header and columns of a measurement file (the issue's column names, in this order)."""
    header = list(COMMAND_COLUMNS)
    cols = [meas.d[:, k] for k in range(5)]
    if meas.kind == "point":
        assert meas.offset is not None  # a point file has its offsets
        header += ["offset_m", "x_m", "y_m", "z_m"]
        cols += [meas.offset] + [meas.values[:, k] for k in range(3)]
    elif meas.kind == "pose":
        header += list(VALUE_COLUMNS["pose"])
        cols += [meas.values[:, k] for k in range(6)]
    else:
        assert meas.pivot is not None and meas.offset is not None  # a distance file has its pivots and offsets
        header += ["px_m", "py_m", "pz_m", "offset_m", "distance_m"]
        cols += [meas.pivot[:, k] for k in range(3)] + [meas.offset, meas.values[:, 0]]
    if meas.sigma_m is not None:
        header.append("sigma_m")
        cols.append(meas.sigma_m)
    if meas.sigma_rad is not None:
        header.append("sigma_rad")
        cols.append(meas.sigma_rad)
    return header, cols


def write_measurements(path: str | Path, meas: Measurements, comments=()) -> Path:
    """Write a measurement CSV (``#`` comments, header, one row per reading)."""
    header, cols = measurement_columns(meas)
    return _write_csv(path, header, cols, comments)


def _unit_hint(column: str, value: float) -> str:
    """A hint for a value out of range that looks like another unit: degrees in a ``_rad`` column, mm in ``_m``."""
    if column.endswith("_rad") and abs(value) <= 360:
        return f" (angles are in rad: {value:g} looks like degrees, {math.radians(value):.6g} rad)"
    if column.endswith("_m") and abs(value / 1000) <= MAX_COORDINATE_M:
        return f" (lengths are in m: {value:g} mm would be {value / 1000:g} m)"
    return ""


@dataclass(frozen=True, eq=False)
class Table:
    """A parsed CSV: comments, header and the data rows as text, with their line numbers."""

    source: str
    comments: tuple
    header: list
    rows: list
    lines: list

    def fail(self, row: int, column: str, message: str):
        raise DataFileError(self.source, f"row {row + 1} (line {self.lines[row]})" + (f": {column}" if column else ""),
                            message)

    def column(self, name: str) -> list[str]:
        k = self.header.index(name)
        return [r[k] for r in self.rows]

    def numbers(self, name: str, *, low: float | None = None, positive: bool = False, allow_nan=None,
                within: tuple[float, float] | None = None) -> np.ndarray:
        """A column as floats, each finite (and >= low / > 0 / in ``within``); ``allow_nan`` (N,) bool:
        rows where nan is allowed."""
        out = np.empty(len(self.rows))
        for i, text in enumerate(self.column(name)):
            t = text.strip()
            try:
                v = float(t)
            except ValueError:
                self.fail(i, name, f"not a number: {t!r}" if t else "empty cell (a number is needed)")
            if not math.isfinite(v) and not (allow_nan is not None and allow_nan[i] and math.isnan(v)):
                self.fail(i, name, f"must be a finite number, got {t}")
            if low is not None and v < low:
                self.fail(i, name, f"must be >= {low:g}, got {t}")
            if positive and not v > 0:
                self.fail(i, name, f"must be > 0, got {t}")
            if within is not None and not within[0] <= v <= within[1]:
                self.fail(i, name, f"must be in [{within[0]:g}, {within[1]:g}], got {t}" + _unit_hint(name, v))
            out[i] = v
        return out

    def require(self, names, what: str) -> None:
        missing = [c for c in names if c not in self.header]
        if missing:
            raise DataFileError(self.source, "header", f"missing column{'s' if len(missing) > 1 else ''} "
                                                      f"{', '.join(missing)} ({what}: {', '.join(names)})")


def _read_text(path: str | Path) -> str:
    source = str(path)
    try:
        return Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise DataFileError(source, "no such file") from None
    except IsADirectoryError:
        raise DataFileError(source, "is a folder, not a CSV file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DataFileError(source, f"cannot read ({getattr(exc, 'strerror', None) or exc})") from None


def _header(source: str, cells: list[str], lineno: int) -> list[str]:
    header = [c.strip() for c in cells]
    if any(not c for c in header):
        raise DataFileError(source, f"line {lineno}", "header has an empty column name")
    dup = sorted({c for c in header if header.count(c) > 1})
    if dup:
        raise DataFileError(source, f"line {lineno}", f"duplicate column {dup[0]}")
    return header


def read_table(path: str | Path) -> Table:
    """Read a CSV with ``#`` comment lines and a header; check the header and the row lengths.

    Raises
    ------
    DataFileError
        No such file, not text, no header, an empty or duplicate column name, a row with the
        wrong number of fields, no data rows.
    """
    source = str(path)
    comments: list[str] = []
    header: list[str] | None = None
    rows: list[list[str]] = []
    lines: list[int] = []
    for lineno, line in enumerate(_read_text(path).splitlines(), start=1):
        s = line.strip()
        if s.startswith("#"):
            comments.append(s[1:].strip())
        elif s and header is None:
            header = _header(source, next(csv.reader([line])), lineno)
        elif s:
            assert header is not None  # the first non-comment line is the header
            cells = next(csv.reader([line]))
            if len(cells) != len(header):
                raise DataFileError(source, f"row {len(rows) + 1} (line {lineno})",
                                    f"{len(cells)} fields, the header has {len(header)}")
            rows.append(cells)
            lines.append(lineno)
    if header is None:
        raise DataFileError(source, "empty file (expected '#' comments, a header line and data rows)")
    if not rows:
        raise DataFileError(source, "no data rows after the header")
    return Table(source=source, comments=tuple(comments), header=header, rows=rows, lines=lines)


def _flagged(table: Table) -> np.ndarray:
    """Rows marked unreachable by a ``reachable`` column (0 / false), e.g. in the output of ``hkmu correct``."""
    if "reachable" not in table.header:
        return np.zeros(len(table.rows), bool)
    return np.array([c.strip().lower() in ("0", "false", "no") for c in table.column("reachable")])


def _commands(table: Table, machine=None) -> tuple[np.ndarray, np.ndarray]:
    """The d1_m..d5_m columns (N, 5), checked against the strokes, and the rows flagged unreachable."""
    table.require(COMMAND_COLUMNS, "commanded actuator values")
    flagged = _flagged(table)
    d = np.stack([table.numbers(c, allow_nan=flagged) for c in COMMAND_COLUMNS], axis=-1)
    if machine is not None:
        lo, hi = machine.strokes.T
        for i in np.flatnonzero(~flagged):
            for k, c in enumerate(COMMAND_COLUMNS):
                if not lo[k] - 1e-12 <= d[i, k] <= hi[k] + 1e-12:
                    mm = lo[k] <= d[i, k] / 1000 <= hi[k]
                    table.fail(int(i), c, f"{d[i, k]:g} m is outside the stroke [{lo[k]:g}, {hi[k]:g}] m of "
                                     f"{machine.actuator_names[k]}" + (f" (commands are in m: {d[i, k]:g} mm = "
                                                                       f"{d[i, k] / 1000:g} m would be inside; is "
                                                                       "the file in mm?)" if mm else ""))
    return d, flagged


@dataclass(frozen=True, eq=False)
class Commands:
    """A commands CSV: d1..d5 per row (m), rows flagged unreachable, and the other columns as text."""

    d: np.ndarray
    flagged: np.ndarray
    source: str
    comments: tuple
    extra: dict


def read_commands(path: str | Path, machine=None) -> Commands:
    """Read a commands CSV (``d1_m .. d5_m``, other columns kept as text).

    With ``machine`` the commands are checked against its strokes, except on rows that a
    ``reachable`` column marks 0 (the output of ``hkmu correct``), where NaN is allowed too.
    """
    t = read_table(path)
    d, flagged = _commands(t, machine)
    extra = {c: t.column(c) for c in t.header if c not in COMMAND_COLUMNS}
    return Commands(d=d, flagged=flagged, source=t.source, comments=t.comments, extra=extra)


def write_commands(path: str | Path, d: np.ndarray, extra: dict | None = None, comments=()) -> Path:
    """Write a commands CSV: ``d1_m .. d5_m`` then the ``extra`` columns (name -> values) in order."""
    extra = extra or {}
    return _write_csv(path, list(COMMAND_COLUMNS) + list(extra), [d[:, k] for k in range(5)] + list(extra.values()),
                      comments)


def measurement_kind(table: Table) -> str:
    """The kind of a measurement table from its columns; one kind per file."""
    cols = set(table.header)
    found = [k for k, marks in _MARKERS.items() if cols & set(marks)]
    if not found and cols & {"offset_m", "x_m", "y_m", "z_m"}:
        found = ["point"]
    if "pose" in found and "offset_m" in cols:
        found.append("point")
    if "distance" in found and cols & {"x_m", "y_m", "z_m"}:
        found.append("point")
    if len(found) > 1:
        raise DataFileError(table.source, "header", f"columns of more than one kind ({' and '.join(found)}); "
                                                    "a file holds one kind: point, pose or distance")
    if not found:
        raise DataFileError(table.source, "header", "no measurement columns: point needs offset_m,x_m,y_m,z_m; "
                                                    "pose x_m,y_m,z_m,rx_rad,ry_rad,rz_rad; "
                                                    "distance px_m,py_m,pz_m,offset_m,distance_m")
    return found[0]


def read_measurements(path: str | Path, machine=None) -> Measurements:
    """Read a measurement CSV of any kind (see the module docstring); ``machine`` checks the strokes."""
    t = read_table(path)
    kind = measurement_kind(t)
    t.require(COMMAND_COLUMNS + VALUE_COLUMNS[kind], f"{kind} measurements")
    d, flagged = _commands(t, machine)
    if flagged.any():
        t.fail(int(np.flatnonzero(flagged)[0]), "reachable", "a measurement row cannot be flagged unreachable")
    values = np.stack([t.numbers(c, low=0.0 if c == "distance_m" else None,
                                 within=ROTATION_RANGE if c.endswith("_rad") else LENGTH_RANGE)
                       for c in OBSERVED[kind]], axis=-1)
    offset = t.numbers("offset_m", within=LENGTH_RANGE) if kind != "pose" else None
    pivot = (np.stack([t.numbers(c, within=LENGTH_RANGE) for c in ("px_m", "py_m", "pz_m")], axis=-1)
             if kind == "distance" else None)
    sig_m = t.numbers("sigma_m", positive=True, within=SIGMA_RANGES["m"]) if "sigma_m" in t.header else None
    sig_rad = t.numbers("sigma_rad", positive=True, within=SIGMA_RANGES["rad"]) if "sigma_rad" in t.header else None
    if sig_rad is not None and kind != "pose":
        raise DataFileError(t.source, "header", "sigma_rad belongs to pose measurements only")
    if kind == "pose" and (sig_m is None) != (sig_rad is None):
        raise DataFileError(t.source, "header", "pose measurements give both sigma_m and sigma_rad, or neither")
    used = set(COMMAND_COLUMNS + VALUE_COLUMNS[kind] + SIGMA_COLUMNS[kind])
    extra = {c: t.column(c) for c in t.header if c not in used}
    return Measurements(kind=kind, d=d, values=values, offset=offset, pivot=pivot, sigma_m=sig_m, sigma_rad=sig_rad,
                        source=t.source, comments=t.comments, extra=extra)


@dataclass(frozen=True, eq=False)
class TargetRows:
    """A targets CSV: nominal poses (``kind="pose"``, rad and m) or CL data (``kind="cl"``: point, CAM axis)."""

    kind: str
    poses: np.ndarray | None
    point: np.ndarray | None
    cam_axis: np.ndarray | None
    source: str
    comments: tuple


def _target_lengths(t: Table) -> np.ndarray:
    """``x_m, y_m, z_m`` (N, 3), refusing values no machining unit has (a file in mm read as m) with that hint."""
    pos = np.stack([t.numbers(c) for c in ("x_m", "y_m", "z_m")], axis=-1)
    big = np.argwhere(np.abs(pos) > PLAUSIBLE_LENGTH_M)
    if big.size:
        i, k = (int(v) for v in big[0])
        t.fail(i, ("x_m", "y_m", "z_m")[k], f"{pos[i, k]:g} m is beyond any machining unit (at most "
                                            f"{PLAUSIBLE_LENGTH_M:g} m): lengths are in metres; in mm this is "
                                            f"{pos[i, k] / 1000:g} m")
    return pos


def read_targets(path: str | Path) -> TargetRows:
    """Read a targets CSV: ``psi_deg,theta_deg,x_m,y_m,z_m`` or ``x_m,y_m,z_m,i,j,k``.

    CL axes ``(i, j, k)`` point from the tool tip towards the spindle (CAM's sense) and must be
    unit vectors to 1e-3 (they are normalised).
    """
    t = read_table(path)
    cols = set(t.header)
    is_pose, is_cl = cols >= set(POSE_TARGET_COLUMNS), cols >= {"i", "j", "k"}
    if is_pose and is_cl:
        raise DataFileError(t.source, "header", "both pose (psi_deg, theta_deg) and CL (i, j, k) columns; "
                                                "a targets file holds one kind")
    if is_pose or cols & {"psi_deg", "theta_deg"}:
        t.require(POSE_TARGET_COLUMNS, "nominal pose targets")
        ang = np.stack([t.numbers(c) for c in ("psi_deg", "theta_deg")], axis=-1)
        for i, row in enumerate(ang):
            if np.any(np.abs(row) >= 90):
                t.fail(i, "psi_deg" if abs(row[0]) >= 90 else "theta_deg", "|angle| must be below 90 deg")
        pos = _target_lengths(t)
        return TargetRows("pose", np.concatenate([np.radians(ang), pos], axis=-1), None, None, t.source, t.comments)
    t.require(CL_TARGET_COLUMNS, "targets: nominal poses psi_deg,theta_deg,x_m,y_m,z_m or CL data")
    point = _target_lengths(t)
    ijk = np.stack([t.numbers(c) for c in ("i", "j", "k")], axis=-1)
    norm = np.linalg.norm(ijk, axis=-1)
    bad = np.flatnonzero(np.abs(norm - 1) > 1e-3)
    if bad.size:
        t.fail(int(bad[0]), "i,j,k", f"the tool axis must be a unit vector, its length is {norm[bad[0]]:.6g}")
    return TargetRows("cl", None, point, ijk / norm[:, None], t.source, t.comments)


__all__ = [
    "KINDS", "COMMAND_COLUMNS", "VALUE_COLUMNS", "OBSERVED", "Measurements", "Commands", "TargetRows", "predict",
    "point_model", "pose_model", "distance_model", "model_jacobian", "add_noise", "simulate", "read_table",
    "read_commands", "write_commands", "read_measurements", "write_measurements", "read_targets",
]
