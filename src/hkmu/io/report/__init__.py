"""The whole study as a list of stages (``hkmu reproduce``), and the report it writes.

Each stage is one function ``stage_<name>(ctx) -> <Section>``: it calls the module that does
the work and returns a typed result (a dataclass) with two methods, ``summary()`` (its numbers
for ``summary.json``, under the stage's key) and ``render(out)`` (its part of the report).
:data:`STAGES` lists them in order; one loop (``study._run_study``) runs them.  Adding a stage is
one function (and its result type) and one line in :data:`STAGES`.  Everything is written into a
temporary folder that replaces the output folder only when the study is complete.

- :mod:`~hkmu.io.report.document`: the report document (:class:`Report`), Markdown and HTML.
- :mod:`~hkmu.io.report.settings`: the study's settings, context and output, and what a stage is.
- :mod:`~hkmu.io.report.stages_machine`: the machine and its workspace, the error model, validation.
- :mod:`~hkmu.io.report.stages_statistics`: accuracy, identification, compensation.
- :mod:`~hkmu.io.report.stages_built`: corrected motion, calibration, tolerance design.
- :mod:`~hkmu.io.report.study`: :data:`STAGES` and the runner (:func:`reproduce`).

The runner reads :data:`STAGES` and ``_run_study`` in :mod:`~hkmu.io.report.study`: patch them there.
"""

from hkmu.core.files import (  # noqa: F401 (re-exported: where they lived before hkmu.core.files)
    REPORT_MARKERS,
    TMP_TAG,
    atomic_write,
    check_output_dir,
    check_output_file,
    check_report_dir,
    jsonable,
    replaced_dir,
    write_csv,
    write_json,
    write_text,
)
from hkmu.io.report.document import Report
from hkmu.io.report.settings import Stage, StageResult, StudyContext, StudyOutput, StudySettings
from hkmu.io.report.stages_built import (
    CALIBRATION_TARGETS,
    CalibrationSection,
    CorrectionSection,
    ToleranceSection,
    stage_calibration,
    stage_correction,
    stage_tolerances,
)
from hkmu.io.report.stages_machine import (
    ErrorModelSection,
    ValidationSection,
    WorkspaceSection,
    stage_error_model,
    stage_validation,
    stage_workspace,
)
from hkmu.io.report.stages_statistics import (
    INDICES,
    WORKSPACES,
    AccuracySection,
    CompensationSection,
    IdentificationSection,
    stage_accuracy,
    stage_compensation,
    stage_identification,
)
from hkmu.io.report.study import STAGES, reproduce

__all__ = [
    "CALIBRATION_TARGETS", "INDICES", "STAGES", "WORKSPACES", "AccuracySection", "CalibrationSection",
    "CompensationSection", "CorrectionSection", "ErrorModelSection", "IdentificationSection", "Report", "Stage",
    "StageResult", "StudyContext", "StudyOutput", "StudySettings", "ToleranceSection", "ValidationSection",
    "WorkspaceSection", "reproduce", "stage_accuracy", "stage_calibration", "stage_compensation", "stage_correction",
    "stage_error_model", "stage_identification", "stage_tolerances", "stage_validation", "stage_workspace",
]
