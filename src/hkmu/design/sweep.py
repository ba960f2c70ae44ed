"""Head design sweeps: candidate geometries from a machine file, and the figures of each.

A **field** is a dotted path into the machine file (its TOML tables as read): keys, list
indices (``limbs.0``), ``*`` for every item of a list (``limbs.*.link_length_m`` varies the same
field of every limb together), an item of an array of tables by its ``name``
(``serial.axes.d4.stroke_m``) and a component in brackets (``limbs.1.base_point_m[1]``,
``stroke_m[1]``); in a file of ``[head]``, ``limbs...`` means ``head.limbs...``.  Two derived
fields scale a file of ``[[limbs]]`` radially: ``base_radius_m``
(every limb's ``base_point_m`` to that distance from the z axis) and ``platform_radius_m``
(every ``platform_point_m``).

A **candidate** is the machine file with the fields replaced, read by the loader like any file:
one the loader refuses is a row with the reason (:func:`evaluate_candidate`).  Its figures:

* ``reachable_pct``: the reachable share of the required workspace (:class:`Requirement`: a grid
  of psi, theta at heights z0, x0 = y0 = 0; default the machine's orientation study grid);
* ``sigma_T_mean_um``, ``sigma_T_max_um``, ``sigma_R_mean_deg``, ``sigma_R_max_deg``: the average
  and the largest over the reachable required poses of the per-pose mean of sigma_T and
  sigma_R (Eq 25, exact statistics, the file's tolerances);
* ``modified_compensable`` / ``modified_noncompensable`` and ``machine_...``: the counts of the
  modified (Eq 28) and whole-machine methods;
* ``condition_max``: the worst condition number of ``J_e`` over the reachable required poses;
* with a spec, ``cost`` (and ``feasible``, ``binding``): the least tolerance cost meeting it at
  every reachable required pose (exact statistics, reciprocal costs).

Everything here is a plain function of numbers: a candidate's row depends only on the machine
file, the field values and the settings, never on which process computes it.
"""

from __future__ import annotations

import copy
import math
import re
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hkmu.core.exceptions import HkmuError, UsageError

SAMPLINGS = ("grid", "sobol", "lhs")
DERIVED_FIELDS = ("base_radius_m", "platform_radius_m")
MAX_CANDIDATES = 1_000_000
_STEP = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*|\d+|\*)(?:\[(\d+)\])?$")


# ---------------------------------------------------------------------------------------
# fields
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Vary:
    """One varied field: its path, range and (for a grid) its number of values."""

    path: str
    low: float
    high: float
    n: int | None = None

    def values(self) -> np.ndarray:
        return np.linspace(self.low, self.high, self.n or 2)


def parse_vary(text: str) -> Vary:
    """``FIELD=LO:HI[:N]`` -> :class:`Vary` (refused with one line naming ``--vary``)."""
    path, eq, rng = str(text).partition("=")
    parts = rng.split(":")
    if not eq or not path or len(parts) not in (2, 3):
        raise UsageError("--vary", f"expected FIELD=LO:HI[:N], got {text!r}")
    try:
        lo, hi = float(parts[0]), float(parts[1])
        n = int(parts[2]) if len(parts) == 3 else None
    except ValueError:
        raise UsageError("--vary", f"LO, HI must be numbers and N a whole number in {text!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise UsageError("--vary", f"{path}: the range must be finite with LO < HI, got {lo:g}:{hi:g}")
    if n is not None and not 2 <= n <= 1000:
        raise UsageError("--vary", f"{path}: N must be in [2, 1000], got {n}")
    return Vary(path.strip(), lo, hi, n)


def _steps(path: str) -> list[tuple[str, int | None]]:
    steps = []
    for part in path.split("."):
        m = _STEP.match(part)
        if m is None:
            raise UsageError("--vary", f"{path}: {part!r} is not a key, an index, * or key[k]")
        steps.append((m.group(1), None if m.group(2) is None else int(m.group(2))))
    return steps


def _children(node: Any, key: str, path: str) -> list:
    """The items ``key`` selects in ``node``: a table's key, a list's index or ``*``, a named table."""
    if isinstance(node, dict):
        if key not in node:
            raise UsageError("--vary", f"{path}: no key {key!r} here (keys: {', '.join(sorted(map(str, node)))})")
        return [(node, key)]
    if isinstance(node, list):
        if key == "*":
            return [(node, k) for k in range(len(node))]
        if key.isdigit():
            if int(key) >= len(node):
                raise UsageError("--vary", f"{path}: index {key} is past the {len(node)} items")
            return [(node, int(key))]
        named = [k for k, item in enumerate(node) if isinstance(item, dict) and item.get("name") == key]
        if not named:
            raise UsageError("--vary", f"{path}: no item named {key!r}")
        return [(node, k) for k in named]
    raise UsageError("--vary", f"{path}: {key!r} cannot select inside a value")


def field_slots(data: dict, path: str) -> list[tuple[Any, Any, int | None]]:
    """Where ``path`` points in the file's tables: ``(container, key, component)`` per slot."""
    if path in DERIVED_FIELDS:
        if "limbs" not in data:
            raise UsageError("--vary", f"{path}: derived from [[limbs]] (files of format 1); vary the joints' "
                                       "point_m of a [head]")
        return []
    slots: list = [(None, None, None)]
    steps = _steps(path)
    if steps[0][0] not in data and isinstance(data.get("head"), dict) and steps[0][0] in data["head"]:
        steps = [("head", None)] + steps  # limbs.1.joints.0.point_m[1] of a [head] file: head.limbs...
    nodes: list = [data]
    for i, (key, comp) in enumerate(steps):
        slots = [s for node in nodes for s in _children(node, key, path)]
        last = i == len(steps) - 1
        if comp is not None or last:
            for container, k in slots:
                value = container[k]
                if comp is not None and not (isinstance(value, list) and comp < len(value)):
                    raise UsageError("--vary", f"{path}: [{comp}] needs a list of more than {comp} numbers")
                target = value[comp] if comp is not None else value
                if last and (isinstance(target, bool) or not isinstance(target, (int, float))):
                    raise UsageError("--vary", f"{path}: must name a number, found {type(target).__name__}")
        nodes = [c[k] if comp is None else c[k] for c, k in slots]
    return [(c, k, comp) for c, k in slots] if steps[-1][1] is not None else [(c, k, None) for c, k in slots]


def with_fields(data: dict, varies: list[Vary], values) -> dict:
    """A deep copy of the file's tables with each field of ``varies`` set to ``values[k]``."""
    out = copy.deepcopy(data)
    for v, x in zip(varies, values, strict=True):
        x = float(x)
        if v.path in DERIVED_FIELDS:
            key = "base_point_m" if v.path == "base_radius_m" else "platform_point_m"
            for limb in out["limbs"]:
                p = [float(c) for c in limb[key]]
                r = math.hypot(p[0], p[1])
                if r > 0:
                    limb[key] = [p[0] * x / r, p[1] * x / r, p[2]]
            continue
        for container, key, comp in field_slots(out, v.path):
            if comp is None:
                container[key] = x
            else:
                container[key][comp] = x
    return out


# ---------------------------------------------------------------------------------------
# sampling
# ---------------------------------------------------------------------------------------


def candidate_values(varies: list[Vary], sampling: str = "grid", n: int | None = None, seed: int = 0) -> np.ndarray:
    """The field values of every candidate, (M, F): the full grid of the ``N`` of each field, or ``n``
    points of a scrambled Sobol' sequence or a Latin hypercube (scipy.stats.qmc, ``seed``)."""
    if sampling not in SAMPLINGS:
        raise UsageError("--sample", f"must be one of {', '.join(SAMPLINGS)}, got {sampling!r}")
    if sampling == "grid":
        missing = [v.path for v in varies if v.n is None]
        if missing:
            raise UsageError("--vary", f"{missing[0]}: a grid needs N values (FIELD=LO:HI:N), or use --sample sobol")
        total = math.prod(v.n or 2 for v in varies)
        if total > MAX_CANDIDATES:
            raise UsageError("--vary", f"the grid has {total:,} candidates, at most {MAX_CANDIDATES:,}")
        mesh = np.meshgrid(*[v.values() for v in varies], indexing="ij")
        return np.stack([g.ravel() for g in mesh], axis=-1)
    if n is None or not 1 <= n <= MAX_CANDIDATES:
        raise UsageError("--n", f"{sampling} sampling needs --n in [1, {MAX_CANDIDATES:,}], got {n}")
    from scipy.stats import qmc

    d = len(varies)
    engine = qmc.Sobol(d, scramble=True, seed=seed) if sampling == "sobol" else qmc.LatinHypercube(d, seed=seed)
    unit = engine.random(n)
    lo, hi = np.array([v.low for v in varies]), np.array([v.high for v in varies])
    return lo + unit * (hi - lo)


# ---------------------------------------------------------------------------------------
# the required workspace and the figures of a candidate
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Requirement:
    """The workspace a design must reach: psi, theta ranges (deg) on ``n x n`` points at heights z0 (m)."""

    psi_deg: tuple[float, float]
    theta_deg: tuple[float, float]
    z0_m: tuple[float, ...]
    n: int = 9

    def poses(self) -> np.ndarray:
        a = np.radians(np.linspace(*self.psi_deg, self.n))
        b = np.radians(np.linspace(*self.theta_deg, self.n))
        A, B, Z = np.meshgrid(a, b, np.asarray(self.z0_m, float), indexing="ij")
        return np.stack([A, B, 0 * A, 0 * A, Z], -1).reshape(-1, 5)

    def to_dict(self) -> dict:
        return {"psi_deg": list(self.psi_deg), "theta_deg": list(self.theta_deg), "z0_m": list(self.z0_m),
                "n": self.n}


def default_requirement(machine, n: int = 9) -> Requirement:
    """The machine's orientation study grid as the required workspace."""
    from hkmu.statistics.accuracy import study_grid

    g = study_grid(machine, "orientation", 2)
    return Requirement(psi_deg=(float(g.a[0]), float(g.a[-1])), theta_deg=(float(g.b[0]), float(g.b[-1])),
                       z0_m=tuple(float(z) for z in g.planes), n=n)


def _range(text: str, key: str) -> tuple[float, float]:
    t = text.strip()
    try:
        if t.startswith("+-"):
            a = float(t[2:])
            return (-a, a)
        lo, hi = (float(x) for x in t.split(":"))
    except ValueError:
        raise UsageError("--require", f"{key}: expected +-A or LO:HI, got {text!r}") from None
    if not lo < hi:
        raise UsageError("--require", f"{key}: expected LO < HI, got {text!r}")
    return lo, hi


def parse_requirement(text: str, n: int = 9, planes: int = 3) -> Requirement:
    """``psi=+-40,theta=+-50,z=0.15:0.35`` (deg, deg, m; z on ``planes`` heights) -> :class:`Requirement`."""
    items = dict(part.split("=", 1) for part in text.split(",") if "=" in part)
    if set(items) != {"psi", "theta", "z"} or text.count("=") != 3:
        raise UsageError("--require", f"expected psi=...,theta=...,z=... (deg, deg, m), got {text!r}")
    psi, theta, z = _range(items["psi"], "psi"), _range(items["theta"], "theta"), _range(items["z"], "z")
    if max(abs(psi[0]), abs(psi[1]), abs(theta[0]), abs(theta[1])) >= 90:
        raise UsageError("--require", f"|psi| and |theta| must be below 90 deg, got {text!r}")
    return Requirement(psi_deg=psi, theta_deg=theta, z0_m=tuple(np.linspace(*z, planes)), n=n)


@dataclass(frozen=True)
class SweepSettings:
    """What each candidate is asked: the required workspace, the spec (SI; None: no cost), grid sizes."""

    requirement: Requirement
    spec: dict | None = None
    identification_grid: int = 5
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"requirement": self.requirement.to_dict(), "spec": self.spec,
                "identification_grid": self.identification_grid}


FIGURES = ("reachable_pct", "sigma_T_mean_um", "sigma_T_max_um", "sigma_R_mean_deg", "sigma_R_max_deg",
           "modified_compensable", "modified_noncompensable", "machine_compensable", "machine_noncompensable",
           "condition_max", "feasible", "cost", "binding")
"""The figures of a candidate's row, after its field values (see the module docstring)."""


def candidate_figures(machine, settings: SweepSettings) -> dict:
    """The figures of one machine (see the module docstring); NaN where a figure is undefined."""
    from hkmu.design.tolerancing import ToolErrorMap, allocate, default_costs
    from hkmu.geometry.kinematics import inverse_kinematics
    from hkmu.model.errors import ErrorModel
    from hkmu.statistics.gaussian_norm import exact_stats
    from hkmu.statistics.identification import identify, sample_poses

    out: dict = dict.fromkeys(FIGURES, math.nan)
    poses = settings.requirement.poses()
    reach = inverse_kinematics(machine, poses).reachable
    out["reachable_pct"] = 100.0 * float(reach.mean())
    if not reach.any():
        return out
    model = ErrorModel(machine)
    with np.errstate(all="ignore"):
        emap = model(poses[reach])
        st = exact_stats(emap.J, model.sigmas)
        mt, mr = st["sigma_T"]["mean"], st["sigma_R"]["mean"]
        out.update(sigma_T_mean_um=float(mt.mean() * 1e6), sigma_T_max_um=float(mt.max() * 1e6),
                   sigma_R_mean_deg=float(np.degrees(mr.mean())), sigma_R_max_deg=float(np.degrees(mr.max())),
                   condition_max=float(np.max(emap.condition)))
        sample = sample_poses(machine, settings.identification_grid)
        if len(sample):
            for method in ("modified", "machine"):
                res = identify(model, method, poses=sample)
                out[f"{method}_compensable"], out[f"{method}_noncompensable"] = (len(res.compensable),
                                                                                   len(res.noncompensable))
        if settings.spec:
            P = int(reach.sum())
            tmap = ToolErrorMap("none", None, emap.J, np.zeros(P, int), poses[reach], ())
            alloc = allocate(tmap, default_costs(model.errors), settings.spec, "mean",
                             machine.tolerances.sigma_fraction)
            out["feasible"] = bool(alloc.feasible)
            out["cost"] = float(alloc.cost) if alloc.feasible else math.nan
            out["binding"] = int(np.sum(alloc.at_bound)) if alloc.feasible else math.nan
    return out


def evaluate_candidate(data: dict, source: str, varies: list[Vary], values, settings: SweepSettings) -> dict:
    """The row of one candidate: its field values, ``status`` (``ok`` or ``refused``), ``reason``, figures."""
    from hkmu.geometry.machine_file import machine_from_dict

    row: dict = {v.path: float(x) for v, x in zip(varies, values, strict=True)}
    try:
        machine = machine_from_dict(with_fields(data, varies, values), source)
    except HkmuError as exc:  # the loader's one line, without the file name
        row.update(status="refused", reason=str(exc).removeprefix(f"{source}: "), **dict.fromkeys(FIGURES, math.nan))
        return row
    row.update(status="ok", reason="", **candidate_figures(machine, settings))
    return row
