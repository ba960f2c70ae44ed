"""Calibration study: many built machines, each measured, calibrated and corrected.

Machines are drawn from the tolerances (one Monte Carlo sample each).  Each is measured by a
campaign (planned by :mod:`hkmu.calibration.planning` or random), calibrated
(:func:`hkmu.calibration.fit_many.fit_many`: the exact model, all machines in one batch) and then
corrected over both study grids with its calibrated errors.  After correction the tool of a
machine with true errors ``theta`` and estimate ``theta_hat`` is off by

.. math:: e(q) = J_{true}(q)\\,\\theta - J_{model}(q)\\,\\hat\\theta

(first order in the errors: the correction cancels what the calibrated machine predicts, the
true machine does what it does; ``J_true`` and ``J_model`` differ when the machines settle by
another closure than the one calibrated).  The second-order remainder is about 1e-3 of a
residual of a few micrometres, far below what is reported; :func:`exact_check` measures it with
the exact model on a sample.  The predicted floor is the posterior's ``sqrt(tr(G E))``
(:func:`calibration.prediction_weights`, :func:`calibration.estimation_error_covariance`).

Cases: one main case (paper defaults: 40 planned commands, point targets at offsets 0 and
0.1 m, 5 um noise, tolerance prior) and sweeps over the number of commands (planned and
random), the noise, the kind of measurement, the prior and the closure.
"""

from __future__ import annotations

import mmap
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from hkmu.calibration.fit import (
    NominalState,
    build_problem,
    estimation_error_covariance,
    nominal_state,
    prediction_weights,
    study_poses,
)
from hkmu.calibration.fit_many import fit_many, simulate_values
from hkmu.calibration.planning import candidate_blocks, candidate_poses, command_campaign, plan
from hkmu.core.forked import CAN_FORK, ChildPool
from hkmu.core.linalg import single_threaded_blas
from hkmu.geometry.kinematics import inverse_kinematics
from hkmu.model.errors import ErrorModel
from hkmu.statistics.accuracy import draw_samples

DISTANCE_PIVOTS = ((0.0, 0.0, 0.0), (0.08, 0.0, 0.0), (0.0, 0.08, 0.0))
"""Ballbar pivots on the table (worktable frame, m) of the distance campaigns."""


@dataclass(frozen=True)
class Case:
    """One campaign design, applied to every machine of a study."""

    name: str
    kind: str = "point"
    n_commands: int = 40
    offsets: tuple = (0.0, 0.1)
    noise_um: float = 5.0
    noise_deg: float = 0.001
    planned: bool = True
    prior: str = "tolerances"
    true_closure: str = "paper"
    model_closure: str = "paper"


@dataclass(frozen=True, eq=False)
class CaseResult:
    """Errors over both study grids of every machine of one case, before and after.

    Attributes
    ----------
    before_m, after_m : ndarray (M, P)
        Tool-point error of each machine at each reachable grid pose, m.
    axis_before_rad, axis_after_rad : ndarray (M, P)
        Tool-axis error (rotation about the spindle axis left out), rad.
    predicted_rms_m, predicted_axis_rms_rad : float
        The posterior's prediction of the RMS after calibration and correction.
    converged : ndarray of bool (M,)
    seconds : float
    """

    case: Case
    before_m: np.ndarray
    after_m: np.ndarray
    axis_before_rad: np.ndarray
    axis_after_rad: np.ndarray
    predicted_rms_m: float
    predicted_axis_rms_rad: float
    converged: np.ndarray
    seconds: float

    def summary(self) -> dict:
        """Medians, RMS and 95th percentiles (um, deg) and the ratio to the predicted floor."""
        def stats(x, unit):
            return {"median": float(np.median(x)) * unit, "rms": float(np.sqrt(np.mean(x**2))) * unit,
                    "p95": float(np.percentile(x, 95)) * unit}

        rms_after = float(np.sqrt(np.mean(self.after_m**2)))
        return {
            "case": self.case.name, "kind": self.case.kind, "n_commands": self.case.n_commands,
            "noise_um": self.case.noise_um, "planned": self.case.planned, "prior": self.case.prior,
            "true_closure": self.case.true_closure, "model_closure": self.case.model_closure,
            "machines": int(self.before_m.shape[0]),
            "tool_before_um": stats(self.before_m, 1e6), "tool_after_um": stats(self.after_m, 1e6),
            "axis_before_deg": stats(self.axis_before_rad, 180 / np.pi),
            "axis_after_deg": stats(self.axis_after_rad, 180 / np.pi),
            "predicted_floor_um": self.predicted_rms_m * 1e6,
            "after_over_floor": rms_after / self.predicted_rms_m if self.predicted_rms_m > 0 else None,
            "converged": int(self.converged.sum()), "seconds": self.seconds,
        }


@dataclass
class StudySettings:
    """Sizes of the calibration study (``quick``: seconds)."""

    machines: int = 200
    sweep_machines: int = 50
    n_commands: int = 40
    candidates: int = 1000
    grid: int = 21
    seed: int = 0
    sweep_commands: tuple = (10, 20, 40, 80, 160)
    sweep_noise_um: tuple = (1.0, 2.0, 5.0, 10.0, 20.0)

    @classmethod
    def quick(cls) -> StudySettings:
        return cls(machines=20, sweep_machines=10, candidates=300, grid=7, sweep_commands=(10, 40, 160),
                   sweep_noise_um=(1.0, 5.0, 20.0))


def cases(s: StudySettings) -> list[tuple[Case, int]]:
    """The main case and the sweeps, each with its number of machines."""
    main = Case("main", n_commands=s.n_commands)
    out = [(main, s.machines)]
    for n in s.sweep_commands:
        out += [(replace(main, name=f"planned N={n}", n_commands=n), s.sweep_machines),
                (replace(main, name=f"random N={n}", n_commands=n, planned=False), s.sweep_machines)]
    out += [(replace(main, name=f"noise {v:g} um", noise_um=v), s.sweep_machines) for v in s.sweep_noise_um
            if v != main.noise_um]
    out += [(replace(main, name="pose (6-D probe)", kind="pose"), s.sweep_machines),
            (replace(main, name="distance (ballbar)", kind="distance"), s.sweep_machines),
            (replace(main, name="no prior (base parameters)", prior="none"), s.sweep_machines),
            (replace(main, name="drawn lstsq, calibrated paper", true_closure="lstsq"), s.sweep_machines),
            (replace(main, name="drawn paper, calibrated lstsq", model_closure="lstsq"), s.sweep_machines)]
    return out


class _Context:
    """What the cases share: models, grid maps, candidates, drawn machines (computed once each)."""

    def __init__(self, machine, s: StudySettings):
        self.machine, self.s = machine, s
        self.poses = study_poses(machine, s.grid)
        self.candidates = candidate_poses(machine, s.candidates, s.seed)
        self._models: dict[tuple[str, float | None], ErrorModel] = {}
        self._maps: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self._weights: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self._blocks: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}
        self._plans: dict[tuple, np.ndarray] = {}
        self._states: dict[tuple[str, bytes], NominalState] = {}
        model = self.model("paper", 0.0)
        self.thetas = draw_samples(model.sigmas, max(s.machines, s.sweep_machines), seed=s.seed + 12)

    def model(self, closure, tool_offset=None) -> ErrorModel:
        key = (closure, tool_offset)
        if key not in self._models:
            self._models[key] = ErrorModel(self.machine, closure, tool_offset=tool_offset)
        return self._models[key]

    def grid_map(self, closure):
        """(J at the tool point, tool axis) over the grid poses, (P, 6, n) and (P, 3)."""
        if closure not in self._maps:
            ik = inverse_kinematics(self.machine, self.poses, check=False)
            self._maps[closure] = (self.model(closure).from_state(ik).J, ik.state.R @ self.machine.spindle_axis)
        return self._maps[closure]

    def weights(self, closure):
        if closure not in self._weights:
            self._weights[closure] = prediction_weights(self.model(closure), self.poses)
        return self._weights[closure]

    def blocks(self, case: Case):
        """The candidates' information blocks and commands for the campaign of ``case``."""
        key = (case.model_closure, case.kind, case.offsets, case.noise_um, case.noise_deg)
        if key not in self._blocks:
            pivots = DISTANCE_PIVOTS if case.kind == "distance" else None
            self._blocks[key] = candidate_blocks(self.model(case.model_closure, 0.0), self.candidates, case.kind,
                                                 case.offsets, pivots, case.noise_um * 1e-6,
                                                 np.radians(case.noise_deg))
        return key, self._blocks[key]

    def planned(self, case: Case) -> np.ndarray:
        """Indices of the candidates the D-optimal plan of ``case`` selects."""
        key, (blocks, _) = self.blocks(case)
        if (key, case.n_commands) not in self._plans:
            G, _ = self.weights(case.model_closure)
            self._plans[key, case.n_commands] = plan(blocks, case.n_commands, "D", G).selected
        return self._plans[key, case.n_commands]

    def state(self, closure, d, guess=None) -> NominalState:
        """The nominal state of the model of ``closure`` (tool offset 0) at commands ``d`` (``guess``: the
        poses they came from, where a head of joint chains starts its forward kinematics)."""
        key = (closure, np.asarray(d, float).tobytes())
        if key not in self._states:
            self._states[key] = nominal_state(self.model(closure, 0.0), d, guess)
        return self._states[key]


def _commands(ctx: _Context, case: Case) -> tuple[np.ndarray, np.ndarray]:
    """The commands of the campaign of ``case`` and the candidate poses they come from."""
    _, (_, d) = ctx.blocks(case)
    if case.planned:
        rows = ctx.planned(case)
    else:
        rng = np.random.default_rng(ctx.s.seed + case.n_commands)
        rows = rng.choice(len(d), case.n_commands, replace=False)
    return d[rows], ctx.candidates[rows]


def _twists(J: np.ndarray, errors: np.ndarray) -> np.ndarray:
    """Tool twists (M, P, 6) of M machines' errors (M, n) at P poses of maps J (P, 6, n): one product."""
    return np.moveaxis((J.reshape(-1, J.shape[-1]) @ errors.T).reshape(J.shape[0], 6, len(errors)), -1, 0)


def _tilt(omega: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """Norm of the rotations omega (M, P, 3) across the tool axes (P, 3) (unit): the tilt of the
    spindle, rad (the roll about it does not move the cut)."""
    return np.linalg.norm(omega - (omega * axis).sum(axis=-1)[..., None] * axis, axis=-1)


def run_case(ctx: _Context, case: Case, n_machines: int) -> CaseResult:
    """Measure, calibrate and correct ``n_machines`` machines with the campaign of ``case``."""
    t0 = time.perf_counter()
    thetas = ctx.thetas[:n_machines]
    pivots = DISTANCE_PIVOTS if case.kind == "distance" else None
    d, poses = _commands(ctx, case)
    camp = command_campaign(d, case.kind, case.offsets, pivots, case.noise_um * 1e-6, np.radians(case.noise_deg))
    guess = np.repeat(poses, len(camp.d) // len(d), axis=0)  # the campaign's rows are grouped by command
    true0, model0 = ctx.model(case.true_closure, 0.0), ctx.model(case.model_closure, 0.0)
    rng = np.random.default_rng([ctx.s.seed, n_machines, case.n_commands, int(case.noise_um * 1000)])
    values = simulate_values(true0, ctx.state(case.true_closure, camp.d, guess), camp, thetas, rng)
    problem = build_problem(model0, camp, frame=False, prior=case.prior == "tolerances",
                            state=ctx.state(case.model_closure, camp.d, guess))
    if case.prior == "none":
        from hkmu.calibration.identifiability import identifiability

        problem = build_problem(model0, camp, frame=False, prior=False, free=identifiability(problem.A).base,
                                state=problem.state)
    est, converged, _ = fit_many(problem, values)
    J_true, axis = ctx.grid_map(case.true_closure)
    J_model, _ = ctx.grid_map(case.model_closure)
    before = _twists(J_true, thetas)
    after = before - _twists(J_model, est)
    E = estimation_error_covariance(problem.A, problem.prior, problem.layout.free)
    Gp, Ga = ctx.weights(case.model_closure)
    return CaseResult(
        case=case, before_m=np.linalg.norm(before[..., 3:], axis=-1), after_m=np.linalg.norm(after[..., 3:], axis=-1),
        axis_before_rad=_tilt(before[..., :3], axis), axis_after_rad=_tilt(after[..., :3], axis),
        predicted_rms_m=float(np.sqrt(np.trace(Gp @ E))), predicted_axis_rms_rad=float(np.sqrt(np.trace(Ga @ E))),
        converged=converged, seconds=time.perf_counter() - t0)


@dataclass(frozen=True, eq=False)
class CalibrationStudy:
    """All cases of a study; ``results[0]`` is the main case."""

    results: list = field(default_factory=list)
    settings: StudySettings | None = None

    def table(self) -> list[dict]:
        return [r.summary() for r in self.results]

    @property
    def main(self) -> CaseResult:
        return self.results[0]


def calibration_study(machine, settings: StudySettings | None = None,
                      progress: Callable[[int, int], None] | None = None, processes: int = 0,
                      mapper: Callable | None = None) -> CalibrationStudy:
    """Run the main case and the sweeps (module docstring); ``progress(done, total)`` per case.

    ``processes`` >= 2 (where :mod:`hkmu.core.forked` can fork): the cases shared among that many
    forked children (:func:`_cases_in_children`); ``mapper`` (``mapper(f, tasks) -> list`` in order,
    an engine's map such as Dask's): one task per case.  Every case draws its own random numbers
    from its parameters, so the results are those of one process either way.
    """
    s = settings or StudySettings()
    with single_threaded_blas():
        ctx = _Context(machine, s)
        todo = cases(s)
        if mapper is not None:
            results = mapper(_case_task, [(machine, s, case, n) for case, n in todo])
            if progress:
                progress(len(todo), len(todo))
        elif processes >= 2 and CAN_FORK and len(todo) > 1:
            results = _cases_in_children(ctx, todo, processes, progress)
        else:
            results = _cases_here(ctx, todo, progress)
    return CalibrationStudy(results=results, settings=s)


def _case_task(task: tuple) -> CaseResult:
    """One case of a study on an engine's worker: ``(machine, settings, case, n_machines)``."""
    machine, s, case, n = task
    with single_threaded_blas():
        return run_case(_Context(machine, s), case, n)


def _cases_here(ctx: _Context, todo: list[tuple[Case, int]], progress) -> list[CaseResult]:
    results = []
    for k, (case, n) in enumerate(todo):
        if progress:
            progress(k, len(todo))
        results.append(run_case(ctx, case, n))
    if progress:
        progress(len(todo), len(todo))
    return results


def case_cost(case: Case, n_machines: int) -> float:
    """Relative cost of a case, for sharing the cases among processes: machines times commands
    (plus 500), five times that when the model fitted has the lstsq closure (its exact model at
    every fit iteration), 1.5 times when only the drawn machines have it (one evaluation) and for
    distances (three pivots).  On the shipped machine's default study the seconds per unit of
    cost of the 20 cases lie within 30 % of their mean (0.74-1.27 times)."""
    lstsq = 5.0 if case.model_closure == "lstsq" else 1.5 if case.true_closure == "lstsq" else 1.0
    return (n_machines * case.n_commands + 500.0) * lstsq * (1.5 if case.kind == "distance" else 1.0)


def _cases_in_children(ctx: _Context, todo: list[tuple[Case, int]], processes: int, progress) -> list[CaseResult]:
    """The cases in ``processes`` forked children, each a share of about equal :func:`case_cost`
    (the costliest case first to the least loaded).  What every case uses (the grid maps, the
    prediction weights, the main case's candidates and plan) is computed here first, so the
    children inherit it instead of computing it each."""
    main = todo[0][0]
    for closure in sorted({c.model_closure for c, _ in todo} | {c.true_closure for c, _ in todo}):
        ctx.grid_map(closure)
    ctx.weights(main.model_closure)
    ctx.planned(main)
    shares: list[list[int]] = [[] for _ in range(min(processes, len(todo)))]
    loads = [0.0] * len(shares)
    for i in sorted(range(len(todo)), key=lambda i: -case_cost(*todo[i])):
        k = loads.index(min(loads))
        shares[k].append(i)
        loads[k] += case_cost(*todo[i])
    done = np.frombuffer(mmap.mmap(-1, 8 * len(shares)), dtype=np.int64)  # shared: cases each child finished
    if progress:
        progress(0, len(todo))
    with ChildPool(len(shares)) as pool:
        pending = [pool.call(f"calibration cases {', '.join(todo[i][0].name for i in share)}", _run_cases, ctx,
                             [todo[i] for i in share], done, k) for k, share in enumerate(shares)]
        reported = 0
        while not all(part.done for part in pending):
            if progress and done.sum() > reported:
                reported = int(done.sum())
                progress(reported, len(todo))
            pool.wait_briefly(PROGRESS_INTERVAL_S)
        results: list = [None] * len(todo)
        for share, part in zip(shares, pending, strict=True):
            for i, result in zip(share, part.result(), strict=True):
                results[i] = result
    if progress and reported < len(todo):
        progress(len(todo), len(todo))
    return results


PROGRESS_INTERVAL_S = 0.1
"""How often (at least) the parent looks at the cases its children finished, s."""


def _run_cases(ctx: _Context, todo: list[tuple[Case, int]], done: np.ndarray, k: int) -> list[CaseResult]:
    """The cases of one child; ``done[k]`` counts those finished (memory shared with the parent)."""
    results = []
    for case, n in todo:
        results.append(run_case(ctx, case, n))
        done[k] += 1
    return results
