"""The study's settings (:class:`StudySettings`), what its stages share (:class:`StudyContext`), where
their results go (:class:`StudyOutput`) and what a stage is (:class:`Stage`, :class:`StageResult`)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Protocol, TypeVar

from hkmu.calibration.study import StudySettings as CalibrationSettings
from hkmu.core.files import write_csv, write_json, write_text
from hkmu.core.forked import ChildPool
from hkmu.geometry.machine import Machine
from hkmu.io.report.document import Report, _cell
from hkmu.model.errors import ErrorModel

# ---------------------------------------------------------------------------------------
# Settings, context, output, stages
# ---------------------------------------------------------------------------------------


@dataclass
class StudySettings:
    """Sizes of the study: ``quick`` (coarse grids, 10^4 samples) or the paper's sizes.

    ``calibration`` sizes the calibration study (its seed is the study's ``seed``); the
    tolerance stage allocates for ``tolerance_spec_um`` / ``tolerance_spec_deg`` (the per-pose
    mean of sigma_T and sigma_R at every pose of both grids) and fits the paper's figures from
    ``paper_fit_starts`` starts (one: on the shipped machine four starts, the default of
    ``hkmu tolerances --fit-paper``, reach the same optimum, misfit 1.62384176425 from each, in
    four times the time).  ``figures=False`` leaves the figures out (the numbers and tables are
    the same).
    """

    samples: int = 100_000
    grid: int = 21
    seed: int = 0
    workspace_step_deg: float = 1.0
    workspace_step_m: float = 0.02
    validation_poses: int = 12
    identification_grid: int = 7
    nonlinear_machines: int = 20
    nonlinear_poses: int = 10
    correction_machines: int = 20
    calibration: CalibrationSettings = field(default_factory=CalibrationSettings)
    tolerance_spec_um: float = 40.0
    tolerance_spec_deg: float = 0.01
    paper_fit_starts: int = 1
    figures: bool = True

    @classmethod
    def quick(cls, samples: int | None = None) -> StudySettings:
        return cls(samples=samples or 10_000, grid=7, workspace_step_deg=3.0, workspace_step_m=0.03,
                   validation_poses=3, identification_grid=5, nonlinear_machines=8, nonlinear_poses=4,
                   correction_machines=8, calibration=CalibrationSettings.quick(), paper_fit_starts=1)

    def calibration_settings(self) -> CalibrationSettings:
        """The calibration study's sizes with the study's seed."""
        return replace(self.calibration, seed=self.seed)

    def to_dict(self) -> dict:
        """JSON-ready (``summary.json``'s ``settings``)."""
        return asdict(self) | {"calibration": asdict(self.calibration_settings())}


Section = TypeVar("Section")


class StageResult(Protocol):
    """What a stage returns: its numbers and its part of the report."""

    def summary(self) -> dict: ...

    def render(self, out: StudyOutput) -> None: ...


@dataclass
class StudyContext:
    """What the stages share: the machine, the settings, the error model and earlier results."""

    machine: Machine
    settings: StudySettings
    results: dict = field(default_factory=dict)
    _model: ErrorModel | None = None

    @property
    def model(self) -> ErrorModel:
        """The machine's error model (paper closure, tool offset of the machine file)."""
        if self._model is None:
            self._model = ErrorModel(self.machine)
        return self._model

    def get(self, kind: type[Section]) -> Section:
        """The result of the earlier stage that returned a ``kind``."""
        return self.results[kind]


class StudyOutput:
    """Where a stage's result goes: the report's blocks, ``figures/`` and ``tables/``.

    :meth:`table` shows a table and, with ``csv=``, writes the same rows to ``tables/<csv>``,
    so that the report and its CSV files cannot disagree.
    """

    def __init__(self, root: Path, doc: Report, draw_figures: bool = True, pool: ChildPool | None = None,
                 paper_values: bool = True):
        self.root, self.doc, self.draw_figures = root, doc, draw_figures
        self.paper = paper_values  # the paper's values stand beside ours (its 2PRU-PRS unit only)
        self.figures, self.tables = root / "figures", root / "tables"
        self.pool = pool or ChildPool(0)

    def h(self, level: int, text: str) -> None:
        self.doc.h(level, text)

    def p(self, text: str) -> None:
        self.doc.p(text)

    def note(self, text: str) -> None:
        self.doc.note(text)

    def figure(self, name: str, draw: Callable[[Path], Path], caption: str) -> None:
        """``draw(figures/<name>)`` and show it, unless the settings say ``figures=False``."""
        if self.draw_figures:
            self.doc.figure(self.draw(name, draw), caption)

    def draw(self, name: str, draw: Callable[[Path], object]) -> Path:
        """``figures/<name>``, drawn by ``draw(path)`` in the pool's children (it may still be drawing)."""
        return self.pool.draw(draw, self.figures / name)

    def table(self, headers, rows, caption: str = "", csv: str | None = None, csv_headers=None) -> None:
        self.doc.table(headers, rows, caption)
        if csv is not None:
            self.csv(csv, csv_headers or headers, rows)

    def csv(self, name: str, headers, rows) -> Path:
        """``tables/<name>``: the rows' cells as the report shows them."""
        return write_csv(self.tables / name, headers, [[c if isinstance(c, str) else _cell(c) for c in r]
                                                       for r in rows])

    def text(self, name: str, text: str) -> Path:
        return write_text(self.tables / name, text)

    def json(self, name: str, obj) -> Path:
        return write_json(self.tables / name, obj)


@dataclass(frozen=True)
class Stage:
    """One stage of the study: ``run(ctx)`` returns its typed result; ``key`` is its place in ``summary.json``.

    ``alone``: the stage reads only the machine and the settings (no earlier result), so it may
    run in a child process from the start of the study, alongside the others (:mod:`hkmu.core.forked`).
    """

    name: str
    run: Callable[[StudyContext], StageResult]
    key: str
    alone: bool = False
