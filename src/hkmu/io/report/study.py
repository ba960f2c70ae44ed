"""The study: :data:`STAGES` in order, and the loop that runs them and writes the report
(:func:`reproduce`)."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from hkmu import paper
from hkmu.core.files import check_report_dir, replaced_dir, write_json, write_text
from hkmu.core.forked import ChildPool
from hkmu.geometry.machine import Machine
from hkmu.geometry.machine_file import load_machine
from hkmu.io.report.document import Report
from hkmu.io.report.settings import Stage, StageResult, StudyContext, StudyOutput, StudySettings
from hkmu.io.report.stages_built import stage_calibration, stage_correction, stage_tolerances
from hkmu.io.report.stages_machine import stage_error_model, stage_validation, stage_workspace
from hkmu.io.report.stages_statistics import stage_accuracy, stage_compensation, stage_identification

# ---------------------------------------------------------------------------------------
# The study
# ---------------------------------------------------------------------------------------

STAGES: tuple[Stage, ...] = (
    Stage("workspace", stage_workspace, "workspace"),
    Stage("error model", stage_error_model, "error_model"),
    Stage("validation", stage_validation, "validation"),
    Stage("accuracy", stage_accuracy, "accuracy"),
    Stage("identification", stage_identification, "counts"),
    Stage("compensation", stage_compensation, "compensation"),
    Stage("correction", stage_correction, "correction", alone=True),
    Stage("calibration", stage_calibration, "calibration", alone=True),
    Stage("tolerances", stage_tolerances, "tolerances"),
)
"""The stages in order; the study ends with a last step, ``report``, that writes the documents."""


def reproduce(machine_path=None, out_dir: str | Path = "hkmu-out/reproduce", settings: StudySettings | None = None,
              progress=None, processes: int | None = None) -> dict:
    """The whole study of the paper on one machine, written to ``out_dir``.

    Produces ``report.html`` (figures embedded), ``report.md``, every figure as PNG, every table
    as CSV and ``summary.json``.  Everything is written into a temporary folder next to
    ``out_dir`` (``.<name>.hkmu-tmp-<pid>-...``) that replaces it only when complete: a failed
    or interrupted run leaves the previous report (or nothing) in place, and later runs remove
    the temporary folders of runs that were killed.  ``out_dir`` must be new, empty or a
    previous report (see :func:`hkmu.core.files.check_report_dir`).

    Parameters
    ----------
    machine_path : path, Machine or None
        Machine file (or a loaded machine); ``None`` for the shipped reference machine.
    settings : StudySettings
        Study sizes (default: the paper's, 10^5 samples on 21 x 21 grids).
    progress : callable(stage_name, stage_index, n_steps), optional
        Called before each stage and before the final ``report`` step (``n_steps`` is
        ``len(STAGES) + 1``).
    processes : int, optional
        Child processes drawing the figures while the stages go on (:mod:`hkmu.core.forked`; default
        one per usable core, on Linux), and the stages that need nothing from the others
        (:attr:`Stage.alone`) each start in a child of its own; 0 does everything in this
        process, in order.  ``timings_s`` holds each stage's wall time in the study's loop (for a
        stage that ran in a child: the wait for it and its report; its own time is in
        ``child_timings_s``); the ``report`` step's includes waiting for the last figures.

    Returns
    -------
    dict
        The summary (also written as ``summary.json``): one key per stage (:attr:`Stage.key`),
        ``machine``, ``settings``, ``timings_s`` and, when stages ran in children, ``child_timings_s``.
    """
    settings = settings or StudySettings()
    machine = machine_path if isinstance(machine_path, Machine) else load_machine(machine_path)  # validate first
    out_dir = check_report_dir(out_dir, "out_dir")
    with replaced_dir(out_dir) as tmp:
        summary = _run_study(machine, tmp, settings, progress, processes)
    return summary


def _run_study(machine: Machine, out: Path, s: StudySettings, progress, processes=None) -> dict:
    """Run :data:`STAGES` into the folder ``out``, then write the report and ``summary.json``."""
    started = time.perf_counter()
    ctx = StudyContext(machine, s)
    n_steps = len(STAGES) + 1
    report_progress: Callable[[str, int, int], Any] = progress or (lambda name, k, n: None)
    (out / "figures").mkdir()
    (out / "tables").mkdir()
    doc = Report(f"Geometric accuracy study: {machine.name}", numbered=True)
    _introduction(doc, s, machine)
    summary: dict = {"machine": machine.name, "settings": s.to_dict()}
    timings: dict[str, float] = {}
    in_children: dict[str, float] = {}
    with ChildPool(processes) as pool:  # an exception kills the children before ``out`` is removed
        output = StudyOutput(out, doc, s.figures, pool, paper_values=paper.applies_to(machine))
        early = {st.name: pool.call(st.name, _timed, st.run, ctx) for st in STAGES if st.alone}
        for k, stage in enumerate(STAGES):
            report_progress(stage.name, k, n_steps)
            t = time.perf_counter()
            result, seconds = early[stage.name].result() if stage.name in early else _timed(stage.run, ctx)
            ctx.results[type(result)] = result
            result.render(output)
            summary[stage.key] = result.summary()
            timings[stage.name] = time.perf_counter() - t
            if stage.name in early and pool.processes:
                in_children[stage.name] = seconds
            pool.poll()
        report_progress("report", len(STAGES), n_steps)
        t = time.perf_counter()
        pool.wait()
    timings["report"] = time.perf_counter() - t  # the figures still drawing, then the pages (below)
    doc.h(1, "Run", number=False)
    doc.table(["stage", "time (s)"], [[k, v] for k, v in timings.items()]
              + [["total (wall time; stages run in child processes overlap the others)",
                  time.perf_counter() - started]])
    write_text(out / "report.md", doc.markdown(out))
    write_text(out / "report.html", doc.html())
    timings["report"] = time.perf_counter() - t
    summary["timings_s"] = timings
    if in_children:
        summary["child_timings_s"] = in_children
    write_json(out / "summary.json", summary)
    return summary


def _timed(run: Callable[[StudyContext], StageResult], ctx: StudyContext) -> tuple[StageResult, float]:
    """``run(ctx)`` and the seconds it took where it ran (here or in a child)."""
    t = time.perf_counter()
    return run(ctx), time.perf_counter() - t


def _introduction(doc: Report, s: StudySettings, machine: Machine) -> None:
    if not paper.applies_to(machine):
        doc.p(f"The geometric accuracy of {machine.name} ({machine.head.letters} head), studied with hkmu by the "
              "method of Shen, Tang, Ye & Zhang (Robotica 2024) and what the paper does not have: exact nonlinear "
              "validation, exact statistics, whole-machine compensability, corrected motion of built machines, "
              "calibration and tolerance design. The paper's values (its ranges, indices, counts and lists of "
              "errors) are those of its 2PRU-PRS unit: their columns are left out for this head.")
        doc.p(f"Study sizes: {s.samples:,} Monte Carlo machines (seed {s.seed}), {s.grid} x {s.grid} points per "
              "plane.")
        return
    doc.p("Reproduction, with hkmu, of Shen, Tang, Ye & Zhang (Robotica 2024), 'Geometric error modeling and source "
          "error identification methodology for a serial-parallel hybrid kinematic machining unit with five axis', "
          "and what the paper does not have: exact nonlinear validation, exact statistics, whole-machine "
          "compensability, corrected motion of built machines, calibration and tolerance design. The paper's tables "
          "and figures are lost; its dimensions (Table I) and tolerances (Tables II-IV) are reconstructed, so its "
          "numbers are compared with ours for order and trend, not digit.")
    doc.p(f"Study sizes: {s.samples:,} Monte Carlo machines (seed {s.seed}), {s.grid} x {s.grid} points per plane.")
