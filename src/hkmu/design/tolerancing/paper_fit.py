"""What the paper's numbers imply: the paper's figures and tolerance sets, and the fit of the model to
them (:func:`fit_paper`)."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from hkmu import paper
from hkmu.core.choices import GROUPINGS
from hkmu.core.exceptions import UsageError
from hkmu.core.linalg import single_threaded_blas
from hkmu.core.screws import ANGULAR, LINEAR
from hkmu.design.tolerancing._common import _DEG, INDICES
from hkmu.design.tolerancing.indices import norm_stat_group_gradient, variances
from hkmu.design.tolerancing.maps import _ident, compensation_maps
from hkmu.statistics.gaussian_norm import norm_mean

PLAUSIBLE = {"position": (1e-6, 5e-4), "angle": (0.001 * _DEG, 0.5 * _DEG), "zero_offset": (1e-6, 5e-4)}
"""Physically plausible full widths for a machine of this size (SI): 1 um to 0.5 mm, 0.001 to 0.5 deg
(a judgement: tighter is not manufactured, looser is not assembled into a machining unit)."""
FIT_REGULARISATION = 1e-2
"""Weight of ``log(t_g / t_shipped)`` in the fit: among tolerance sets that fit equally well, the one
closest to the shipped set (it barely moves the fit: a factor e costs as much as a 1 % misfit)."""


@dataclass(frozen=True)
class PaperFigure:
    """A figure the paper reports: a CEI statistic (um, deg) or an improvement of the modified over the
    projection method (%).  ``agg`` is ``avg`` or ``max`` over the grid of the per-pose mean."""

    key: str
    kind: str
    workspace: str
    index: str
    agg: str
    paper: float
    source: str


def paper_figures() -> list[PaperFigure]:
    """The figures of :mod:`hkmu.paper` a tolerance set can be fitted to (14: 8 CEI, 6 improvements)."""
    figs = []
    for ws, d in paper.CEI.items():
        for key, vals in d.items():
            index = key.rsplit("_", 1)[0]
            for agg, name in (("avg", "mean"), ("max", "max")):
                figs.append(PaperFigure(f"{ws} {key} {name}", "cei", ws, index, agg, float(vals[name]),
                                        "Sec 3, Figs 4-5"))
    seen = set()
    for ws, d in paper.COMPENSATION_IMPROVEMENT_PCT.items():
        for index, vals in d.items():
            for name, v in vals.items():
                agg = "avg" if name == "mean" else "max"
                seen.add((ws, index, agg))
                figs.append(PaperFigure(f"{ws} {index} improvement {name} (%)", "improvement", ws, index, agg,
                                        float(v), "Sec 4.3, Tables VIII-IX"))
    for ws, means in paper.CONCLUSION_IMPROVEMENT_PCT.items():
        for index, pct in means.items():
            if (ws, index, "avg") not in seen:
                figs.append(PaperFigure(f"{ws} {index} improvement mean (%)", "improvement", ws, index, "avg",
                                        float(pct), "Sec 5, conclusions"))
    return figs


def tolerance_groups(errors, grouping: str = "module") -> tuple[list[str], np.ndarray, list[str]]:
    """Groups of errors sharing one tolerance.

    ``module``: parallel / serial x position / angle, and the zero offsets (5 groups);
    ``frame``: one position and one angle group per local frame, and the zero offsets.

    Returns the group names, the group of each error (n,) and each group's kind
    (``position``, ``angle``, ``zero_offset``: a key of :data:`PLAUSIBLE`).
    """
    if grouping not in GROUPINGS:
        raise UsageError("--groups", f"must be one of {', '.join(GROUPINGS)}, got {grouping!r}")
    names, kinds, index = [], [], []
    for e in errors:
        kind = "zero_offset" if e.kind == "zero_offset" else ("angle" if e.unit == "rad" else "position")
        if kind == "zero_offset":
            name = "zero_offsets"
        elif grouping == "module":
            name = f"{e.module}_{kind}"
        else:
            name = f"frame_{e.limb}_{e.frame}_{kind}"
        if name not in names:
            names.append(name)
            kinds.append(kind)
        index.append(names.index(name))
    return names, np.array(index), kinds


def paper_lists_apply(model) -> bool:
    """Whether every error named in the paper's compensable lists (Eqs 26 and 28) is one of the model's."""
    names = set(model.names)
    listed = set(paper.EQ26_COMPENSABLE) | set(paper.EQ28_COMPENSABLE) | {
        member for name in paper.EQ28_NONCOMPENSABLE if "-" in name or "+" in name
        for member in name.replace("+", "-").split("-")}
    return listed <= names


def paper_sets(model) -> dict[str, np.ndarray]:
    """Masks (n,) of the paper's compensable lists: ``eq26`` (projection) and ``eq28`` (modified).

    A combined noncompensable ``dx_2_1-dx_1_1`` of Eq 28 means both members are known (their
    common mode is compensated, the difference is left), as in
    :func:`hkmu.statistics.compensation.compensated_sets`; the zero offsets are counted as calibrated in both.
    """
    col = {n: k for k, n in enumerate(model.names)}
    listed = {m for name in (*paper.EQ26_COMPENSABLE, *paper.EQ28_COMPENSABLE, *paper.EQ28_NONCOMPENSABLE)
              for m in name.replace("+", "-").split("-")}
    missing = sorted(listed - set(col))
    if missing:
        raise UsageError("--fit-paper", model.machine.source,
                         f"needs the paper's machine (its error names, such as {missing[0]}; "
                         f"{len(missing)} of the paper's names are not errors of this machine)")
    zero = np.array([e.kind == "zero_offset" for e in model.errors])
    out = {}
    for key, comp, non in (("eq26", paper.EQ26_COMPENSABLE, ()), ("eq28", paper.EQ28_COMPENSABLE,
                                                                   paper.EQ28_NONCOMPENSABLE)):
        mask = zero.copy()
        for name in comp:
            mask[col[name]] = True
        for name in non:
            if "-" in name or "+" in name:
                for member in name.replace("+", "-").split("-"):
                    mask[col[member]] = True
        out[key] = mask
    return out


class _PaperModel:
    """The paper's figures as functions of group log-tolerances ``y`` (``t_g = ref_g e^y_g``), with Jacobian.

    The variances are equal within a group, so each map's covariance is ``C = sum_g v_g C_g``
    with the group covariances ``C_g = sum_{k in g} M_k M_k^T`` of its linear and angular rows,
    formed once (:func:`norm_stat_group_gradient`): an evaluation costs the same for 5 groups
    of 94 errors as for 5 errors.
    """

    def __init__(self, maps: dict, figures, group_of, ref, f, lists=("eq26", "eq28")):
        self.maps, self.figures, self.group_of, self.ref, self.f = maps, figures, group_of, ref, f
        self.lists = lists
        self.n_groups = len(ref)
        self.group_covariances = {name: _group_covariances(maps[name].M, group_of, self.n_groups)
                                  for name in ("none",) + tuple(lists)}

    def tolerances(self, y) -> np.ndarray:
        return (self.ref * np.exp(y))[self.group_of]

    def _aggregates(self, y, jac: bool) -> dict:
        """``agg[(map, index, workspace, avg|max)] = (value SI, d value / d v_g (n_groups,))``."""
        v = variances(self.ref * np.exp(y), self.f)
        out = {}
        for name, Cg in self.group_covariances.items():
            workspace = self.maps[name].workspace
            C = np.tensordot(v, Cg, axes=(0, 1))
            for b, index in enumerate(INDICES):
                if jac:
                    val, grad = norm_stat_group_gradient(C[:, b], Cg[:, :, b], "mean")
                else:
                    val, grad = norm_mean(np.linalg.eigvalsh(C[:, b])), None
                for ws, mask in (("orientation", workspace == 0), ("position", workspace == 1)):
                    idx = np.flatnonzero(mask)
                    k = idx[np.argmax(val[idx])]
                    out[(name, index, ws, "avg")] = (val[idx].mean(), grad[idx].mean(0) if grad is not None else None)
                    out[(name, index, ws, "max")] = (val[k], grad[k] if grad is not None else None)
        return out

    def evaluate(self, y, jac: bool = True):
        """Figure values (um, deg or %) and their Jacobian with respect to ``y`` (n_figures, n_groups)."""
        agg = self._aggregates(y, jac)
        vals = np.empty(len(self.figures))
        J = np.zeros((len(self.figures), self.n_groups)) if jac else None
        for r, fig in enumerate(self.figures):
            if fig.kind == "cei":
                val, grad = agg[("none", fig.index, fig.workspace, fig.agg)]
                unit = 1e6 if fig.index == "sigma_T" else 180.0 / math.pi
                vals[r] = val * unit
                if J is not None:  # jac
                    J[r] = grad * unit
                continue
            (a, da), (b, db) = (agg[(m, fig.index, fig.workspace, fig.agg)] for m in self.lists)
            vals[r] = 100.0 * (1.0 - b / a) if a > 0 else 0.0
            if J is not None and a > 0:  # jac
                J[r] = 100.0 * (b * da / a**2 - db / a)
        if J is None:  # not jac
            return vals, None
        return vals, J * (2.0 * variances(self.ref * np.exp(y), self.f))  # v_g = (f ref_g e^y_g)^2


@dataclass(frozen=True, eq=False)
class PaperFitResult:
    """One fit: group tolerances (SI) and every figure's value next to the paper's."""

    bounds: str
    group_tolerances: np.ndarray
    values: np.ndarray
    ours: dict
    cost: float
    nfev: int


@dataclass(frozen=True, eq=False)
class PaperFit:
    """Tolerances that best reproduce the paper's figures with our model and the paper's lists (Eqs 26, 28).

    ``shipped`` holds the figures at the machine's tolerances; ``free`` the fit with any
    non-negative group tolerances; ``plausible`` the fit within :data:`PLAUSIBLE`.  ``ours`` of
    a fit: the improvements with our own compensable sets at the same tolerances.
    """

    grouping: str
    groups: list
    kinds: list
    figures: list
    shipped_groups: np.ndarray
    shipped: PaperFitResult
    free: PaperFitResult
    plausible: PaperFitResult
    timings: dict = field(default_factory=dict)

    def misfits(self, res: PaperFitResult) -> dict:
        """Largest relative misfit of the CEI figures and largest misfit of the improvements (points)."""
        cei = [k for k, fg in enumerate(self.figures) if fg.kind == "cei"]
        imp = [k for k, fg in enumerate(self.figures) if fg.kind == "improvement"]
        paper_vals = np.array([fg.paper for fg in self.figures])
        return {"cei_rel": float(np.max(np.abs(res.values[cei] / paper_vals[cei] - 1.0))),
                "improvement_points": float(np.max(np.abs(res.values[imp] - paper_vals[imp])))}

    def implausible(self, res: PaperFitResult) -> list[str]:
        return [g for g, t, k in zip(self.groups, res.group_tolerances, self.kinds, strict=True)
                if not PLAUSIBLE[k][0] * (1 - 1e-9) <= t <= PLAUSIBLE[k][1] * (1 + 1e-9)]

    def limb_asymmetry(self, res: PaperFitResult) -> float | None:
        """Largest ratio between the tolerances of the same frame of limbs 1 and 2 (identical by design)."""
        tol = dict(zip(self.groups, res.group_tolerances, strict=True))
        ratios = [max(tol[g], tol[h]) / min(tol[g], tol[h]) for g in self.groups if g.startswith("frame_1_")
                  for h in [g.replace("frame_1_", "frame_2_", 1)] if h in tol and min(tol[g], tol[h]) > 0]
        return max(ratios) if ratios else None

    def verdict(self) -> str:
        """What the fits say, computed from the numbers."""
        imp = [k for k, fg in enumerate(self.figures) if fg.kind == "improvement"]
        paper_imp = np.array([self.figures[k].paper for k in imp])
        pl, fr = self.plausible, self.free
        m_pl, m_fr = self.misfits(pl), self.misfits(fr)
        ours = np.array(list(pl.ours.values()))
        out = [f"At the shipped tolerances the paper's own lists (Eqs 26, 28) give improvements of "
               f"{_span(self.shipped.values[imp])} % in our model, against the paper's {_span(paper_imp)} %.",
               f"The best plausible tolerances (groups by {self.grouping}) bring them to {_span(pl.values[imp])} % "
               f"(misfit up to {m_pl['improvement_points']:.0f} points) with the CEI figures within "
               f"{100 * m_pl['cei_rel']:.0f} %."]
        bad = self.implausible(fr)
        if bad:
            out.append(f"Even implausible tolerances ({', '.join(bad)}) do no better: CEI within "
                       f"{100 * m_fr['cei_rel']:.0f} %, improvements within {m_fr['improvement_points']:.0f} points.")
        asym = self.limb_asymmetry(pl)
        if asym is not None and asym > 2:
            out.append(f"That fit gives limbs 1 and 2, identical by design, tolerances up to {asym:.0f} times apart.")
        if ours.size and ours.max() < 0.5 * pl.values[imp].max():
            out.append(f"At the same tolerances our own compensable sets give {_span(ours)} %: the fit works by "
                       "making the errors on which the paper's lists differ from ours dominate.")
        if m_pl["improvement_points"] <= 5.0 and m_pl["cei_rel"] <= 0.10:
            out.append("A plausible tolerance set explains the paper's figures: the gap between our compensation "
                       "ratios and the paper's can be a matter of tolerances.")
        else:
            out.append("No plausible tolerance set reproduces all the paper's figures: tolerances explain part of the "
                       f"gap (the improvements go from {_span(self.shipped.values[imp])} % to "
                       f"{_span(pl.values[imp])} %), "
                       "the rest lies in the method (the lists, and what compensating them does).")
        return " ".join(out)

    def to_dict(self) -> dict:
        """JSON-ready (``hkmu tolerances --fit-paper --json``)."""
        def group_table(res):
            out = {}
            for g, t, k in zip(self.groups, res.group_tolerances, self.kinds, strict=True):
                key = "tolerance_deg" if k == "angle" else "tolerance_um"
                val = math.degrees(t) if k == "angle" else t * 1e6
                out[g] = {key: float(val), "plausible": bool(PLAUSIBLE[k][0] <= t <= PLAUSIBLE[k][1])}
            return out

        fits = {}
        for res in (self.shipped, self.free, self.plausible):
            fits[res.bounds] = {"groups": group_table(res), "cost": None if math.isnan(res.cost) else res.cost,
                                "evaluations": res.nfev, **self.misfits(res), "implausible": self.implausible(res),
                                "limb_asymmetry": self.limb_asymmetry(res),
                                "figures": {fg.key: float(v) for fg, v in zip(self.figures, res.values, strict=True)},
                                "ours": res.ours}
        return {"grouping": self.grouping, "lists": "paper Eq 26 (projection) and Eq 28 (modified); zero offsets "
                "calibrated in both", "plausible": {"position_um": [1.0, 500.0], "angle_deg": [0.001, 0.5],
                                                    "zero_offset_um": [1.0, 500.0]},
                "figures": [{"key": fg.key, "paper": fg.paper, "source": fg.source, "kind": fg.kind,
                             "shipped": float(self.shipped.values[k]), "free": float(self.free.values[k]),
                             "plausible": float(self.plausible.values[k])} for k, fg in enumerate(self.figures)],
                "fits": fits, "verdict": self.verdict(), "timings_s": dict(self.timings)}


def _span(x) -> str:
    x = np.asarray(x, float)
    return f"{x.min():.1f}-{x.max():.1f}"


def _group_covariances(M, group_of, n_groups: int) -> np.ndarray:
    """``C_g = sum_{k in g} M_k M_k^T`` of the linear and the angular rows of a map M (P, 6, n):
    (P, n_groups, 2, 3, 3), in the order of :data:`INDICES`."""
    out = np.empty((M.shape[0], n_groups, 2, 3, 3))
    for g in range(n_groups):
        for b, rows in enumerate((LINEAR, ANGULAR)):
            Mg = M[:, rows][:, :, group_of == g]
            out[:, g, b] = Mg @ np.swapaxes(Mg, -1, -2)
    return out


def _fit_once(pm: _PaperModel, paper_vals, y0, lo, hi):
    def fun(y):
        v = pm.evaluate(y, jac=False)[0]
        return np.concatenate([v / paper_vals - 1.0, FIT_REGULARISATION * y])

    def jac(y):
        J = pm.evaluate(y)[1]
        return np.vstack([J / paper_vals[:, None], FIT_REGULARISATION * np.eye(len(y))])

    from scipy.optimize import least_squares  # here: see _solve_rows

    return least_squares(fun, np.clip(y0, lo, hi), jac=jac, bounds=(lo, hi), method="trf", x_scale=1.0,
                         max_nfev=60, xtol=1e-10, ftol=1e-10)


def _our_improvements(pm: _PaperModel, ours_model: _PaperModel, y) -> dict:
    vals = ours_model.evaluate(y, jac=False)[0]
    return {fg.key: float(v) for fg, v in zip(ours_model.figures, vals, strict=True) if fg.kind == "improvement"}


def fit_paper(model, grouping: str = "module", n: int = 21, starts: int = 4, seed: int = 0,
              progress: Callable[[int, int], None] | None = None) -> PaperFit:
    """Non-negative group tolerances that best reproduce the paper's figures (:func:`paper_figures`).

    Least squares on the relative misfits (``scipy.optimize.least_squares``, analytic Jacobian,
    log-tolerances so that every group stays non-negative, a weak pull towards the shipped set,
    :data:`FIT_REGULARISATION`), from the shipped set and ``starts - 1`` random starts, twice:
    with any tolerances, and within :data:`PLAUSIBLE`.  The improvements use the paper's own
    compensable lists (:func:`paper_sets`); each fit also gives the improvements with our sets.
    """

    from hkmu.statistics.compensation import compensated_sets

    t0 = time.perf_counter()
    groups, group_of, kinds = tolerance_groups(model.errors, grouping)
    ours = compensated_sets(model, _ident(model))
    maps = compensation_maps(model, {**paper_sets(model), "ours_projection": ours["projection"],
                                     "ours_modified": ours["modified"]}, n)
    f = model.machine.tolerances.sigma_fraction
    shipped = np.array([model.tolerances[group_of == g].mean() for g in range(len(groups))])
    # the fit's unit per group: the machine's tolerance, or where the machine holds a group at zero the middle of
    # its plausible range (the log-tolerances have no zero; the shipped set keeps it: y = -inf, t = 0)
    ref = np.where(shipped > 0, shipped, [math.sqrt(PLAUSIBLE[k][0] * PLAUSIBLE[k][1]) for k in kinds])
    y_shipped = np.where(shipped > 0, 0.0, -np.inf)
    figures = paper_figures()
    pm = _PaperModel(maps, figures, group_of, ref, f)
    ours_model = _PaperModel(maps, figures, group_of, ref, f, lists=("ours_projection", "ours_modified"))
    paper_vals = np.array([fg.paper for fg in figures])
    rng = np.random.default_rng(seed)
    y_starts = [np.zeros(len(groups))] + [rng.uniform(-2.0, 2.0, len(groups)) for _ in range(starts - 1)]
    boxes = {"free": (np.full(len(groups), -12.0), np.full(len(groups), 12.0)),
             "plausible": (np.log(np.array([PLAUSIBLE[k][0] for k in kinds]) / ref),
                           np.log(np.array([PLAUSIBLE[k][1] for k in kinds]) / ref))}
    results = {"shipped": PaperFitResult("shipped", shipped, pm.evaluate(y_shipped, jac=False)[0],
                                         _our_improvements(pm, ours_model, y_shipped), math.nan, 1)}
    total, done = len(boxes) * len(y_starts), 0
    with single_threaded_blas():
        for bounds, (lo, hi) in boxes.items():
            best = None
            for y0 in y_starts:
                res = _fit_once(pm, paper_vals, y0, lo, hi)
                best = res if best is None or res.cost < best.cost else best
                done += 1
                if progress is not None:
                    progress(done, total)
            assert best is not None  # y_starts holds the shipped set at least
            results[bounds] = PaperFitResult(bounds, ref * np.exp(best.x), pm.evaluate(best.x, jac=False)[0],
                                             _our_improvements(pm, ours_model, best.x), float(2 * best.cost),
                                             int(best.nfev))
    return PaperFit(grouping=grouping, groups=groups, kinds=kinds, figures=figures, shipped_groups=shipped,
                    shipped=results["shipped"], free=results["free"], plausible=results["plausible"],
                    timings={"fit_s": time.perf_counter() - t0})
