"""Costs and bounds: the cost classes of the errors, their costs as functions of the tolerance and
their bounds, and how they are read from a TOML file (:func:`load_costs`).

Costs
-----
Five classes, each with a reference tolerance ``t_ref`` (the precision the shipped machine
file assumes), a weight ``w`` (cost of a feature at its reference precision, relative to a
head joint feature) and bounds (tightest manufacturable, loosest sensible).  Reciprocal cost
``w + w t_ref / t`` (the precision-dependent part equals the fixed part at ``t_ref``);
exponential cost ``a exp(-b t)`` with the same value and slope at ``t_ref``
(``a = 2 w e^{1/2}``, ``b = 1 / (2 t_ref)``).  The numbers are engineering choices, not
measured costs; override them in a ``--bounds`` TOML file (:func:`load_costs`).

================== ================================================ ========= ===== =================
class              errors                                            t_ref     w     bounds
================== ================================================ ========= ===== =================
joint_position     translations of the head's joint frames           50 um     1     5 um .. 200 um
joint_orientation  rotations of the head's joint frames              0.05 deg  1     0.005 .. 0.2 deg
gantry_straightness translations of the gantry frames (straightness) 20 um     2     3 um .. 100 um
gantry_angle       rotations of the gantry frames (pitch, yaw, roll) 0.02 deg  2     0.002 .. 0.1 deg
zero_offset        actuator zero offsets (homing, calibration)       20 um     0.2   1 um .. 100 um
================== ================================================ ========= ===== =================

Where they come from: the references are the shipped machine file's tolerances; 5 um and
0.005 deg are what jig boring / grinding and careful assembly of bearing seats of this size
reach; 3 um and 0.002 deg per guideway are precision-grade linear guides over a 0.2 m stroke;
1 um is an encoder's homing repeatability; the loosest values are those beyond which a
machine of this class is no longer sensibly built.  Gantry features weigh 2 (long ground or
scraped guideways, laser alignment), zero offsets 0.2 (a setting found by calibration, not a
machined feature).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hkmu.core.choices import COST_MODELS
from hkmu.core.exceptions import DataFileError, UsageError
from hkmu.design.tolerancing._common import _DEG


@dataclass(frozen=True)
class CostClass:
    """Cost parameters of a class of errors (SI): reference tolerance, weight, bounds."""

    reference: float
    weight: float
    tightest: float
    loosest: float

    def parameters(self, model: str) -> tuple[float, float]:
        """``(a, b)`` of the cost ``a + b/t`` or ``a exp(-b t)`` (see the module docstring)."""
        if model == "reciprocal":
            return self.weight, self.weight * self.reference
        return 2.0 * self.weight * math.exp(0.5), 0.5 / self.reference


DEFAULT_CLASSES = {
    "joint_position": CostClass(50e-6, 1.0, 5e-6, 200e-6),
    "joint_orientation": CostClass(0.05 * _DEG, 1.0, 0.005 * _DEG, 0.2 * _DEG),
    "gantry_straightness": CostClass(20e-6, 2.0, 3e-6, 100e-6),
    "gantry_angle": CostClass(0.02 * _DEG, 2.0, 0.002 * _DEG, 0.1 * _DEG),
    "zero_offset": CostClass(20e-6, 0.2, 1e-6, 100e-6),
}
"""Default cost classes (engineering choices; see the module docstring)."""


def error_class(e) -> str:
    """Cost class of a :class:`~hkmu.model.errors.SourceError` (a key of :data:`DEFAULT_CLASSES`)."""
    if e.kind == "zero_offset":
        return "zero_offset"
    if e.module == "serial":
        return "gantry_angle" if e.unit == "rad" else "gantry_straightness"
    return "joint_orientation" if e.unit == "rad" else "joint_position"


@dataclass(frozen=True, eq=False)
class Costs:
    """Per-error costs ``c_k(t_k)`` and bounds, SI (``b`` in cost x m or rad, or 1/m or 1/rad).

    ``reference`` (n,) scales the tolerances for the solver (a tolerance of the order of
    its class's reference precision is ``x ~ 1``).
    """

    model: str
    a: np.ndarray
    b: np.ndarray
    tightest: np.ndarray
    loosest: np.ndarray
    reference: np.ndarray
    classes: tuple
    source: str = "defaults"

    def per_error(self, t) -> np.ndarray:
        """``c_k(t_k)`` (n,); a zero (or subnormal) tolerance costs ``inf`` in the reciprocal model."""
        t = np.asarray(t, float)
        if self.model == "reciprocal":
            with np.errstate(over="ignore"):
                return self.a + np.divide(self.b, t, out=np.full(np.broadcast(self.b, t).shape, np.inf), where=t > 0)
        return self.a * np.exp(-self.b * t)

    def value(self, t) -> float:
        """Total cost ``sum_k c_k(t_k)``."""
        return float(self.per_error(t).sum())

    def gradient(self, t) -> np.ndarray:
        """``dc_k / dt_k`` (n,)."""
        t = np.asarray(t, float)
        if self.model == "reciprocal":
            with np.errstate(over="ignore", under="ignore"):
                return -np.divide(self.b, t**2, out=np.full(np.broadcast(self.b, t).shape, np.inf), where=t > 0)
        return -self.a * self.b * np.exp(-self.b * t)

    def in_variances(self, v, sigma_fraction: float) -> tuple[float, np.ndarray, np.ndarray]:
        """Total cost, gradient and (diagonal) Hessian as functions of the variances ``v = (f t)^2``.

        Reciprocal: ``a + b f v^(-1/2)``; exponential: ``a exp(-(b/f) v^(1/2))``; both convex in ``v``.
        """
        v = np.asarray(v, float)
        r = np.sqrt(v)
        if self.model == "reciprocal":
            bf = self.b * sigma_fraction
            return float((self.a + bf / r).sum()), -0.5 * bf / (v * r), 0.75 * bf / (v * v * r)
        beta = self.b / sigma_fraction
        e = self.a * np.exp(-beta * r)
        return float(e.sum()), -0.5 * beta * e / r, e * (0.25 * beta**2 / v + 0.25 * beta / (v * r))


def default_costs(errors, model: str = "reciprocal") -> Costs:
    """The default per-class costs and bounds for ``errors`` (:data:`DEFAULT_CLASSES`)."""
    entries = [_entry_from_class(DEFAULT_CLASSES[error_class(e)]) for e in errors]
    return _costs_from_entries(errors, entries, model, "defaults")


def _entry_from_class(c: CostClass) -> dict:
    return {"reference": c.reference, "weight": c.weight, "tightest": c.tightest, "loosest": c.loosest,
            "reciprocal": None, "exponential": None}


def _costs_from_entries(errors, entries, model: str, source: str) -> Costs:
    if model not in COST_MODELS:
        raise UsageError("--cost", f"must be one of {', '.join(COST_MODELS)}, got {model!r}")
    ab = []
    for en in entries:
        explicit = en[model]
        ab.append(explicit if explicit is not None else CostClass(en["reference"], en["weight"], en["tightest"],
                                                                    en["loosest"]).parameters(model))
    a, b = np.array(ab, float).T
    return Costs(model=model, a=a, b=b, tightest=np.array([en["tightest"] for en in entries]),
                 loosest=np.array([en["loosest"] for en in entries]),
                 reference=np.array([en["reference"] for en in entries]),
                 classes=tuple(error_class(e) for e in errors), source=source)


_ENTRY_KEYS = ("tightest", "loosest", "reference")


def _number(source: str, where: str, value, *, positive: bool) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
            or (value <= 0 if positive else value < 0):
        raise DataFileError(source, where, f"must be a finite number {'> 0' if positive else '>= 0'}, got {value!r}")
    return float(value)


def _read_entry(source: str, where: str, table, angle: bool, base: dict) -> dict:
    """One ``[classes.X]`` or ``[errors.NAME]`` table over ``base`` (SI)."""
    if not isinstance(table, dict):
        raise DataFileError(source, where, "must be a table")
    unit, to_si = ("deg", _DEG) if angle else ("m", 1.0)
    allowed = {f"{k}_{unit}" for k in _ENTRY_KEYS} | {"weight", "reciprocal", "exponential"}
    out = dict(base)
    for key, val in table.items():
        if key not in allowed:
            raise DataFileError(source, f"{where}.{key}", f"unknown key (allowed: {', '.join(sorted(allowed))})")
        if key in COST_MODELS:
            if not isinstance(val, dict) or set(val) != {"a", "b"}:
                raise DataFileError(source, f"{where}.{key}", "must be a table {a = ..., b = ...}")
            a = _number(source, f"{where}.{key}.a", val["a"], positive=False)
            b = _number(source, f"{where}.{key}.b", val["b"], positive=True)
            # reciprocal b: cost x unit -> cost x SI; exponential b: 1/unit -> 1/SI
            out[key] = (a, b * to_si if key == "reciprocal" else b / to_si)
        elif key == "weight":
            out["weight"] = _number(source, f"{where}.weight", val, positive=False)
        else:
            out[key.rsplit("_", 1)[0]] = _number(source, f"{where}.{key}", val, positive=True) * to_si
    if out["tightest"] > out["loosest"]:
        raise DataFileError(source, where, f"tightest must not exceed loosest ({out['tightest']:g} > {out['loosest']:g}"
                                           f" {'rad' if angle else 'm'})")
    return out


def load_costs(path, errors, model: str = "reciprocal") -> Costs:
    """Costs and bounds from a TOML file over the defaults (``hkmu tolerances --bounds FILE``).

    ::

        [classes.joint_position]           # or joint_orientation, gantry_straightness, gantry_angle, zero_offset
        tightest_m = 5e-6                  # angles: tightest_deg, loosest_deg, reference_deg
        loosest_m = 2e-4
        reference_m = 5e-5                 # with weight, gives a and b as in the module docstring
        weight = 1.0
        reciprocal = { a = 1.0, b = 5e-5 } # or give a and b directly: cost a + b/t (b in cost x m)
        exponential = { a = 3.3, b = 1e4 } # cost a exp(-b t) (b in 1/m, or 1/deg)

        [errors.dpsi_3_1]                  # any error by name, same keys
        tightest_deg = 0.01

    Raises
    ------
    DataFileError
        One line naming the file, the field and what is allowed.
    """
    source = str(path)
    try:
        data = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise DataFileError(source, "no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DataFileError(source, f"cannot read ({getattr(exc, 'strerror', None) or exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise DataFileError(source, f"not valid TOML ({exc})") from None
    for key in data:
        if key not in ("classes", "errors"):
            raise DataFileError(source, key, "unknown table (allowed: classes, errors)")
    classes = {name: _entry_from_class(c) for name, c in DEFAULT_CLASSES.items()}
    for name, table in data.get("classes", {}).items():
        if name not in classes:
            raise DataFileError(source, f"classes.{name}", f"unknown class (allowed: {', '.join(DEFAULT_CLASSES)})")
        classes[name] = _read_entry(source, f"classes.{name}", table, name in ("joint_orientation", "gantry_angle"),
                                    classes[name])
    by_name = {e.name: e for e in errors}
    entries = {e.name: classes[error_class(e)] for e in errors}
    for name, table in data.get("errors", {}).items():
        if name not in by_name:
            raise DataFileError(source, f"errors.{name}", "not an error of this machine (see hkmu errors)")
        entries[name] = _read_entry(source, f"errors.{name}", table, by_name[name].unit == "rad", entries[name])
    return _costs_from_entries(errors, [entries[e.name] for e in errors], model, source)
