"""A tolerance design: the allocation, its Monte Carlo check and the comparison with uniform scaling
(:func:`design_tolerances`); the allocated tolerances as a machine file (:func:`allocated_toml`)."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hkmu.core import distributions
from hkmu.core.screws import ANGULAR, LINEAR
from hkmu.design.drawing import RULE as DRAWING_RULE
from hkmu.design.drawing import drawing_values
from hkmu.design.tolerancing._common import _DEG, _STAT_KEY, INDICES, P_KEY, SPEC_RTOL, WORKSPACES
from hkmu.design.tolerancing.allocation import Allocation, _all_values, allocate, uniform_scale
from hkmu.design.tolerancing.costs import Costs
from hkmu.design.tolerancing.indices import _check_statistic
from hkmu.design.tolerancing.maps import ToolErrorMap, _progress_share
from hkmu.design.tolerancing.sensitivity import _user_key, _user_value
from hkmu.statistics.accuracy import (
    PERCENTILE,
    SAMPLE_BLOCK,
    OrderStatistic,
)
from hkmu.statistics.gaussian_norm import exact_norm_stats, norm_mean
from hkmu.statistics.largest import largest_estimate


@dataclass(frozen=True, eq=False)
class ToleranceDesign:
    """An allocation checked by Monte Carlo, next to the cheapest uniform scaling of the machine's tolerances.

    Attributes
    ----------
    allocation : Allocation       the final allocation (solved for ``target``).
    spec, target : dict           the spec and the (possibly tightened) limits it was solved for, SI.
    shipped : ndarray (n,)        the machine's tolerances, SI.
    uniform_scale, uniform_cost   the largest ``s`` with ``s * shipped`` within the spec (exact and Monte
                                  Carlo) and its cost; ``None`` when the tolerances have no effect (the
                                  cost also when it is infinite: a zero tolerance, reciprocal costs).
    uniform_within_bounds : bool  whether ``s * shipped`` lies within the bounds.
    monte_carlo : dict or None    ``samples``, ``seed``, ``worst`` and ``uniform_worst`` {index: SI} at the
                                  final designs, ``rounds`` of tightening, ``poses_sampled`` {run: count}
                                  of the ``poses`` (only those that can hold the largest estimate,
                                  :func:`mc_candidate_rows`; for the mean and the RMS some of them are
                                  dropped before any sample, :func:`_mc_worst`).
    """

    allocation: Allocation
    errors: tuple
    costs: Costs
    sigma_fraction: float
    tmap: ToolErrorMap
    spec: dict
    target: dict
    shipped: np.ndarray
    uniform_scale: float | None
    uniform_cost: float | None
    uniform_within_bounds: bool
    monte_carlo: dict | None
    timings: dict = field(default_factory=dict)

    @property
    def feasible(self) -> bool:
        mc_ok = self.monte_carlo is None or all(self.monte_carlo["worst"][i] <= s * (1 + MC_ACCEPT_RTOL)
                                                 for i, s in self.spec.items())
        return self.allocation.feasible and mc_ok

    @property
    def saving(self) -> float | None:
        """``1 - cost / uniform_cost`` (the allocation's saving against uniform scaling)."""
        if self.uniform_cost is None or not self.feasible:
            return None
        return 1.0 - self.allocation.cost / self.uniform_cost

    def uniform_values(self) -> dict | None:
        """The statistic at every pose for the uniform scaling, {index: (P,)} SI (None without one)."""
        if self.uniform_scale is None:
            return None
        return _all_values(self.tmap, self.uniform_scale * self.shipped, self.sigma_fraction,
                           self.allocation.statistic)

    def ratios(self) -> np.ndarray:
        """Allocated / the machine's tolerance (n,); NaN where that is not a finite number (a machine's
        tolerance of 0, or so small that the ratio overflows)."""
        with np.errstate(over="ignore"):
            ratio = np.divide(self.allocation.tolerances, self.shipped, out=np.full(len(self.shipped), np.nan),
                              where=self.shipped > 0)
        return np.where(np.isfinite(ratio), ratio, np.nan)

    def rows(self) -> list[dict]:
        """One row per error: shipped and allocated tolerance (um or deg), ratio, bound, cost."""
        a = self.allocation
        per = self.costs.per_error(a.tolerances)
        ratio = self.ratios()
        drawn = drawing_values(a.tolerances, self.errors) if self.feasible else a.tolerances
        out = []
        for k, e in enumerate(self.errors):
            conv = math.degrees if e.unit == "rad" else (lambda x: x * 1e6)
            out.append({"name": e.name, "class": self.costs.classes[k], "unit": "deg" if e.unit == "rad" else "um",
                        "shipped": conv(self.shipped[k]), "allocated": conv(a.tolerances[k]),
                        "drawing": conv(drawn[k]),
                        "ratio": _finite_or_none(ratio[k]),
                        "bound": {-1: "tightest", 1: "loosest"}.get(int(a.at_bound[k]), ""), "cost": float(per[k])})
        return out

    def to_dict(self) -> dict:
        """JSON-ready (the output contract of ``hkmu tolerances --spec-um ... --json``)."""
        a = self.allocation
        worst_pose = {}
        for i in INDICES:
            p = self.tmap.poses[a.worst_row[i]]
            worst_pose[_user_key(i)] = {"workspace": WORKSPACES[int(self.tmap.workspace[a.worst_row[i]])],
                                        "psi_deg": math.degrees(p[0]), "theta_deg": math.degrees(p[1]),
                                        "x_m": float(p[2]), "y_m": float(p[3]), "z_m": float(p[4])}
        mc = None
        if self.monte_carlo is not None:
            m = self.monte_carlo
            mc = {"samples": m["samples"], "seed": m["seed"], "rounds": m["rounds"],
                  "worst": {_user_key(i): _user_value(i, v) for i, v in m["worst"].items()},
                  "uniform_worst": {_user_key(i): _user_value(i, v) for i, v in m["uniform_worst"].items()},
                  "poses_sampled": dict(m["poses_sampled"]), "poses": m["poses"]}
        return {
            "spec": {_user_key(i): (_user_value(i, self.spec[i]) if i in self.spec else None) for i in INDICES},
            "target": {_user_key(i): _user_value(i, s) for i, s in self.target.items()},
            "statistic": a.statistic, "after": self.tmap.after, "method": self.tmap.method,
            "cost_model": self.costs.model, "bounds": self.costs.source, "sigma_fraction": self.sigma_fraction,
            "feasible": self.feasible,
            "tolerances": {e.name: (math.degrees(t) if e.unit == "rad" else float(t))
                           for e, t in zip(self.errors, a.tolerances, strict=True)},
            "cost": a.cost, "uniform_cost": self.uniform_cost, "uniform_scale": self.uniform_scale,
            "uniform_within_bounds": self.uniform_within_bounds,
            "saving_pct": None if self.saving is None else 100.0 * self.saving,
            "shipped_cost": _finite_or_none(self.costs.value(self.shipped)),
            "worst": {_user_key(i): _user_value(i, a.worst[i]) for i in INDICES},
            "worst_pose": worst_pose,
            "binding": {e.name: {-1: "tightest", 1: "loosest"}[int(b)]
                        for e, b in zip(self.errors, a.at_bound, strict=True) if b},
            "kkt": {"residual": a.kkt.get("residual"),
                    "active_poses": {i: int(len(r)) for i, r in a.kkt.get("active", {}).items()},
                    "marginal_cost": {("per_um" if i == "sigma_T" else "per_deg"):
                                      v * (1e-6 if i == "sigma_T" else _DEG)
                                      for i, v in a.kkt.get("marginal_cost", {}).items()}},
            "monte_carlo": mc, "message": a.message, "timings_s": dict(self.timings),
            "poses": {"orientation": int((self.tmap.workspace == 0).sum()),
                      "position": int((self.tmap.workspace == 1).sum())},
            "errors": self.rows(),
            "drawing": self._drawing(),
            "cost_unit": COST_UNIT,
        }

    def _drawing(self) -> dict | None:
        """The drawing values (:mod:`hkmu.design.drawing`): cost, worst statistics (um, deg) over every pose
        of the grids, whether they meet the spec, how many are below their class's tightest bound."""
        if not self.feasible:
            return None
        a = self.allocation
        td = drawing_values(a.tolerances, self.errors)
        values = _all_values(self.tmap, td, self.sigma_fraction, a.statistic)
        worst = {i: float(np.max(values[i])) for i in INDICES}
        meets = all(worst[i] <= s * (1 + SPEC_RTOL) for i, s in self.spec.items() if s is not None)
        return {"rule": DRAWING_RULE, "cost": float(self.costs.value(td)),
                "worst": {_user_key(i): _user_value(i, worst[i]) for i in INDICES}, "meets_spec": bool(meets),
                "below_tightest": int(np.sum(td < self.costs.tightest * (1 - 1e-12)))}


COST_UNIT = ("relative units: an error's cost is w (1 + t_ref / t) with its class's weight w and reference t_ref "
             "(reciprocal model; exponential: 2 w e^(1/2 - t / (2 t_ref))), so an error at its class's reference "
             "tolerance costs 2 w")
"""What the tolerance cost's numbers are (the output says it)."""


MC_SCREEN_EPS = 1e-15
"""Probability, per pose and side, that a Monte Carlo estimate falls outside the interval of
:func:`mc_estimate_bounds` (a pose the screening of :func:`_mc_worst` skips could hold the
largest estimate with a probability below ``2 x poses x`` this)."""
MC_SCREEN_MIN_SAMPLES = 1000
"""Fewer machines than this: every pose is sampled (the intervals would cover nearly everything)."""
MC_ACCEPT_RTOL = 1e-6
"""Relative excess of the Monte Carlo estimate over the spec within which the check accepts a design
(and stops tightening): a thousandth of the estimate's own standard error at 10^5 machines (about
1e-3 of the value).  Each round tightens by the excess; the round after one of 1e-3 is left an
excess of about 1e-6 by the change in the allocation it causes, and a further round would only
chase that."""


def mc_estimate_bounds(C, statistic: str, samples: int, eps: float = MC_SCREEN_EPS) -> tuple[np.ndarray, np.ndarray]:
    r"""An interval (lo, hi), each (P,), that the Monte Carlo estimate of ``statistic`` of ``|x|``,
    x ~ N(0, C) (P, 3, 3), over ``samples`` machines leaves with probability below ``eps`` on each side.

    * ``mean`` and ``rms``: the sample mean of ``|x_i|`` and the sample RMS are
      :math:`\sqrt{\lambda_{max}/N}`-Lipschitz functions of the N standard normal vectors
      behind the samples, so by Gaussian concentration they exceed their expectation by ``t``
      (or fall short of it) with probability at most :math:`e^{-N t^2 / (2\lambda_{max})}`; the
      sample mean's expectation is the exact mean, the sample RMS's lies in
      :math:`[\sqrt{RMS^2 - \lambda_{max}/N}, RMS]` (Poincare's inequality, Jensen's).
    * the percentile (numpy's interpolation between the order statistics ``k_lo``, ``k_hi``):
      it exceeds the exact quantile at level ``1 - q`` only if at least ``N - k_hi`` samples
      do, a binomial tail :math:`I_q(N - k_{hi}, k_{hi} + 1)`; ``q`` is where that tail is
      ``eps`` (``scipy.special.betaincinv``), and likewise below.
    """
    _check_statistic(statistic)
    C = np.asarray(C, float)
    N = int(samples)
    if statistic != P_KEY:
        lam = np.maximum(np.linalg.eigvalsh(C), 0.0)
        t = np.sqrt(2.0 * lam[..., -1] * math.log(1.0 / eps) / N)
        if statistic == "mean":
            mean = norm_mean(lam)
            return mean - t, mean + t
        ms = lam.sum(-1)
        return np.sqrt(np.maximum(ms - lam[..., -1] / N, 0.0)) - t, np.sqrt(ms) + t
    order = OrderStatistic.of(N, PERCENTILE / 100.0)
    special = distributions.special()
    m_up, m_lo = N - order.k_hi, N - order.k_lo - 1  # samples above the bound needed / allowed
    level_hi = 1.0 - float(special.betaincinv(m_up, N - m_up + 1, eps))
    level_lo = float(special.betaincinv(N - m_lo, m_lo + 1, eps)) if m_lo < N else 0.0
    hi = exact_norm_stats(C, percentile=100.0 * level_hi)["p"]
    lo = exact_norm_stats(C, percentile=100.0 * level_lo)["p"] if level_lo > 0 else np.zeros(hi.shape)
    return lo, hi


def mc_candidate_sets(tmap: ToolErrorMap, v, statistic: str, samples: int) -> dict[str, np.ndarray]:
    """Per index, the poses (ascending indices into the map's P poses) whose Monte Carlo estimate of
    ``statistic`` can be the largest of that index over all poses (:func:`mc_estimate_bounds`): the
    interval's top reaches the largest bottom.  Every pose for fewer than ``MC_SCREEN_MIN_SAMPLES``
    machines, or for an index without finite bounds.  ``v`` (n,) the variances, SI.

    Returns
    -------
    dict
        ``sigma_T``, ``sigma_R`` -> ndarray of int (k,), the candidates of each index.
    """
    return _candidates(tmap, v, statistic, samples)[0]


def _candidates(tmap: ToolErrorMap, v, statistic: str, samples: int) -> tuple[dict, dict | None]:
    """:func:`mc_candidate_sets` and the covariances (P, 3, 3) of each index (None without screening)."""
    every = np.arange(tmap.n_poses)
    if samples < MC_SCREEN_MIN_SAMPLES:
        return {name: every for name in INDICES}, None
    C = tmap.covariance(v)
    out, parts = {}, {}
    for name, rows in (("sigma_T", LINEAR), ("sigma_R", ANGULAR)):
        parts[name] = C[:, rows, rows]
        lo, hi = mc_estimate_bounds(parts[name], statistic, samples)
        finite = np.isfinite(lo).all() and np.isfinite(hi).all()  # else no bound to screen with: every pose
        out[name] = np.flatnonzero(hi >= np.max(lo)) if finite else every
    return out, parts


def mc_candidate_rows(tmap: ToolErrorMap, v, statistic: str, samples: int) -> np.ndarray:
    """The poses (ascending indices) that can hold the largest Monte Carlo estimate of ``statistic`` of
    either index: the union of :func:`mc_candidate_sets`."""
    sets = mc_candidate_sets(tmap, v, statistic, samples)
    return np.union1d(sets["sigma_T"], sets["sigma_R"])


def _finite_or_none(x: float) -> float | None:
    """``x`` where it is finite, else ``None`` (JSON has no infinity)."""
    x = float(x)
    return x if math.isfinite(x) else None


def _mc_worst(tmap, t, f, statistic, samples, seed, progress) -> tuple[dict, int]:
    """The largest Monte Carlo estimate of each index over all poses, and how many poses were sampled.

    Each index is sampled only at the poses that can hold its largest estimate
    (:func:`mc_candidate_sets`), with only its rows of the maps (the same floats as a run of both
    indices at every pose); both in one run where the two sets are the same.  For the mean and the
    RMS of a map sampled as it is, the poses are further dropped block by block of samples once they
    cannot hold it (:func:`hkmu.statistics.largest.largest_estimate`, each block's bounds at
    ``MC_SCREEN_EPS`` over the number of blocks).  The count is that of the union of the sets.
    """
    sets, C = _candidates(tmap, (t * f) ** 2, statistic, samples)
    union = np.union1d(sets["sigma_T"], sets["sigma_R"])
    if C is not None and statistic in ("mean", "rms") and tmap.sampled_as_is and union.size < tmap.n_poses:
        eps = MC_SCREEN_EPS / -(-samples // SAMPLE_BLOCK)
        worst = {}
        for k, i in enumerate(INDICES):
            sub = None if progress is None else (lambda d, n, k=k: progress(k * n + d, 2 * n))
            lam = np.linalg.eigvalsh(C[i][sets[i]])
            worst[i], _ = largest_estimate(tmap.M[sets[i]], t * f, samples, seed, i, statistic, lam, eps=eps,
                                           progress=sub)
        return worst, int(union.size)
    runs = [INDICES] if np.array_equal(sets["sigma_T"], sets["sigma_R"]) else [(i,) for i in INDICES]
    parts = [sets[run[0]] for run in runs]
    worst = {}
    for k, run in enumerate(runs):
        sub = None if progress is None else _progress_share(progress, parts, k)
        mc = tmap.monte_carlo(t * f, samples, seed, progress=sub, rows=parts[k], indices=run)
        worst.update({i: float(np.nanmax(mc[i][_STAT_KEY[statistic]])) for i in run})
    return worst, int(union.size)


def design_tolerances(model, tmap: ToolErrorMap, costs: Costs, spec: dict, statistic: str = "mean", *,
                      samples: int = 100_000, seed: int = 0, solver: str = "auto", max_rounds: int = 4,
                      progress: Callable[[str, int, int], None] | None = None) -> ToleranceDesign:
    """Allocate for a spec, check by Monte Carlo and tighten, and compare with uniform scaling.

    1. :func:`allocate` on the exact statistic.
    2. Monte Carlo (``samples`` machines, fixed ``seed``) of the allocated set, each index at every
       pose that can hold its largest estimate (:func:`mc_candidate_sets`, and for the mean and RMS
       only as long as it can, :func:`_mc_worst`: the largest is that of a full run, the others
       below it but with probability ~1e-12): if
       its estimate exceeds the spec somewhere (by more than ``MC_ACCEPT_RTOL``), the limits are
       tightened by spec / estimate and the allocation solved again (at most ``max_rounds``
       times), so that the exact statistic and its Monte Carlo estimate both meet the spec.
    3. The cheapest uniform scaling of the machine's tolerances meeting the same spec, by the
       exact statistic and by the same Monte Carlo machines (the statistics are 1-homogeneous,
       so one run at the shipped tolerances gives its scale exactly).

    ``samples=0`` skips the Monte Carlo steps.  ``progress(stage, done, total)``.
    """
    f = model.machine.tolerances.sigma_fraction
    spec = {i: float(s) for i, s in spec.items() if s is not None}
    timings = {}
    t0 = time.perf_counter()
    alloc = allocate(tmap, costs, spec, statistic, f, solver=solver)
    timings["allocation_s"] = time.perf_counter() - t0
    target = dict(spec)
    mc: dict[str, Any] | None = None

    def stage(name):
        return None if progress is None else (lambda d, n: progress(name, d, n))

    if samples and alloc.feasible:
        t1 = time.perf_counter()
        rounds, sampled = 0, {}
        while True:
            worst, sampled["allocation"] = _mc_worst(tmap, alloc.tolerances, f, statistic, samples, seed,
                                                     stage("Monte Carlo check"))
            over = {i: s / worst[i] for i, s in spec.items() if worst[i] > s * (1 + MC_ACCEPT_RTOL)}
            if not over or rounds >= max_rounds:
                break
            rounds += 1
            target = {i: target[i] * over.get(i, 1.0) for i in target}
            alloc = allocate(tmap, costs, target, statistic, f, solver=solver)
            if not alloc.feasible:
                break
        shipped_worst, sampled["shipped"] = _mc_worst(tmap, model.tolerances, f, statistic, samples, seed,
                                                      stage("Monte Carlo, uniform"))
        mc = {"samples": samples, "seed": seed, "rounds": rounds, "worst": worst, "shipped_worst": shipped_worst,
              "poses_sampled": sampled, "poses": tmap.n_poses}
        timings["monte_carlo_s"] = time.perf_counter() - t1
    scale = uniform_scale(tmap, model.tolerances, spec, statistic, f)
    if scale is not None and mc is not None and tmap.homogeneous:
        scale = min([scale] + [s / mc["shipped_worst"][i] for i, s in spec.items() if mc["shipped_worst"][i] > 0])
    if mc is not None and tmap.homogeneous:
        mc["uniform_worst"] = {i: v * (scale if scale is not None else 1.0) for i, v in mc["shipped_worst"].items()}
    elif mc is not None:  # not homogeneous: the uniform design needs its own Monte Carlo run
        mc["uniform_worst"], sampled["uniform"] = _mc_worst(tmap, (scale if scale is not None else 1.0)
                                                            * model.tolerances, f, statistic, samples, seed,
                                                            stage("Monte Carlo, uniform"))
    uniform = None if scale is None else scale * model.tolerances
    within = uniform is not None and bool(np.all((uniform >= costs.tightest * (1 - 1e-12))
                                                 & (uniform <= costs.loosest * (1 + 1e-12))))
    return ToleranceDesign(allocation=alloc, errors=model.errors, costs=costs, sigma_fraction=f, tmap=tmap,
                           spec=spec, target=target, shipped=model.tolerances.copy(), uniform_scale=scale,
                           uniform_cost=None if uniform is None else _finite_or_none(costs.value(uniform)),
                           uniform_within_bounds=within, monte_carlo=mc, timings=timings)


def allocated_toml(design: ToleranceDesign, machine_source: str = "") -> str:
    """The allocated tolerances as a ``[tolerances]`` table that ``hkmu accuracy --tolerances`` reads.

    Per-error values in ``[tolerances.errors]`` (m for positions and zero offsets, deg for
    orientations, exact to round-trip), with ``sigma_fraction``.
    """
    d = design.to_dict()
    spec = ", ".join(f"{k} <= {v:g}" for k, v in d["spec"].items() if v is not None)
    lines = [
        "# Tolerances allocated by `hkmu tolerances`: the least-cost set meeting the spec at every pose",
        f"# of both study grids. Machine: {machine_source or 'the shipped reference machine'}.",
        f"# Spec: per-pose {d['statistic']} {spec}; after: {d['after']}"
        + (f" ({d['method']})" if d["method"] else "") + f"; cost model: {d['cost_model']}; bounds: {d['bounds']}.",
        f"# Cost {d['cost']:.6g}"
        + (f"; the cheapest uniform scaling of the machine's tolerances meeting the same spec (scale "
           f"{d['uniform_scale']:.4g}) costs {d['uniform_cost']:.6g}." if d["uniform_cost"] is not None else "."),
        "# Read with: hkmu accuracy --tolerances allocated.toml. Values: m (positions, zero offsets), deg (angles).",
        "",
        "[tolerances]",
        f"sigma_fraction = {design.sigma_fraction!r}",
        "",
        "[tolerances.errors]",
    ]
    for e, t in zip(design.errors, design.allocation.tolerances, strict=True):
        value = math.degrees(t) if e.unit == "rad" else float(t)
        lines.append(f"{e.name} = {value!r}")
    return "\n".join(lines) + "\n"
