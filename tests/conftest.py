"""Shared fixtures: the shipped machine, a general (non-paper) machine, pose strategies, the
quick study (run once per session, in the background) and coarse study settings."""

import copy
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import settings
from hypothesis import strategies as st
from threadpoolctl import threadpool_limits

import background
from hkmu.calibration.study import StudySettings as CalibrationSettings
from hkmu.geometry.machine_file import load_machine, machine_from_dict
from hkmu.io.report import StudySettings

# The tests and the background worker fill the two cores: studies run in-process, figures and all
# (hkmu.core.forked; tests/test_forked.py and the signal tests run the forked children).
os.environ["HKMU_PROCESSES"] = "0"
# The tests and the background worker (tests/background.py) share the two cores: BLAS runs on one
# thread in each (and in the commands the tests start), so that their threads do not wait for each
# other.  Results do not depend on it.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
_ONE_BLAS_THREAD = threadpool_limits(1, user_api="blas")

settings.register_profile("ci", max_examples=40, deadline=None, derandomize=True)
settings.load_profile("ci")


@pytest.fixture(scope="session")
def machine():
    return load_machine()


def three_prs_machine():
    """A 3-PRS head at 120 deg (the family the kinematics also covers), on the same gantries."""
    base = load_machine()
    raw = copy.deepcopy(base.raw)
    r_a, r_b = 0.22, 0.13
    limbs = []
    for k in range(3):
        ang = np.radians(90.0 + 120.0 * k)
        c, s = np.cos(ang), np.sin(ang)
        radial = [c, s, 0.0]
        tangent = [-s, c, 0.0]
        limbs.append({
            "name": str(k + 1), "joints": "PRS",
            "base_point_m": [r_a * c, r_a * s, 0.0], "slider_axis": [0.0, 0.0, -1.0],
            "revolute_axis": tangent, "platform_point_m": [r_b * c, r_b * s, 0.0],
            "platform_axis": tangent, "last_frame_x": radial,
            "link_length_m": 0.33, "stroke_m": [0.0, 0.49],
        })
    raw["limbs"] = limbs
    return machine_from_dict(raw, "<3prs>")


@pytest.fixture(scope="session")
def prs3_machine():
    return three_prs_machine()


def pose_strategy(max_tilt_deg=30.0, z=(0.18, 0.40)):
    """Poses (psi, theta, x0, y0, z0), rad and m, well inside the reference workspace."""
    ang = st.floats(-np.radians(max_tilt_deg), np.radians(max_tilt_deg))
    return st.tuples(ang, ang, st.floats(-0.08, 0.08), st.floats(-0.08, 0.08), st.floats(*z)).map(np.array)


def coarse_settings(samples: int = 2000) -> StudySettings:
    """Study sizes far coarser than ``--quick`` and no figures (seconds), for tests that every stage
    runs and writes its part (not of its numbers; the quick study draws the figures)."""
    calibration = CalibrationSettings(machines=4, sweep_machines=2, candidates=60, grid=3, sweep_commands=(10,),
                                      sweep_noise_um=())
    return StudySettings(samples=samples, grid=5, workspace_step_deg=6.0, workspace_step_m=0.05, validation_poses=2,
                         identification_grid=3, nonlinear_machines=2, nonlinear_poses=2, correction_machines=2,
                         calibration=calibration, paper_fit_starts=1, figures=False)


QUICK_STUDY = ("quick_study", [["reproduce", "--quick", "--quiet", "--out", "{out}/study"]])
"""``hkmu reproduce --quick`` of the shipped machine: the first job of the background worker."""

_BACKGROUND: dict = {}
"""This session's background jobs: their folder (``root``), steps by name, and the worker process."""


def pytest_configure(config):
    config.addinivalue_line("markers", "background(name, *steps): the test reads the background job `name` "
                                       "(tests/background.py); steps are hkmu command lines or 'module:function'")
    root = Path(tempfile.mkdtemp(prefix="hkmu-test-jobs-"))
    _BACKGROUND.update(root=root, steps={}, worker=None, started=time.time())
    if os.environ.get("PYTEST_XDIST_WORKER") is None:  # started now: its imports overlap the collection
        _BACKGROUND["worker"] = subprocess.Popen([sys.executable, str(Path(__file__).with_name("background.py")),
                                                  str(root)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                                 text=True)


def _jobs_of(items) -> list[tuple[str, list]]:
    """The background jobs the selected tests read, in the order they are first needed."""
    jobs: dict[str, list] = {}
    for item in items:
        if "quick_study" in getattr(item, "fixturenames", ()):
            jobs.setdefault(*QUICK_STUDY)
        for mark in item.iter_markers("background"):
            name, *steps = mark.args
            assert jobs.setdefault(name, steps) == steps, f"two definitions of the background job {name!r}"
    return list(jobs.items())


def pytest_collection_modifyitems(session, config, items):
    """Run the tests that read the quick study last, and hand the worker (started by
    :func:`pytest_configure`) the selected tests' jobs, in the order the tests need them: whichever
    of the worker and the tests reaches a job first runs it, so the two processes share the work
    (not in pytest-xdist workers, which each collect every test: there every job runs in the test
    that needs it)."""
    items.sort(key=lambda item: "quick_study" in getattr(item, "fixturenames", ()))  # last: the longest job
    jobs = _jobs_of(items)
    _BACKGROUND["steps"] = dict(jobs)
    if _BACKGROUND["worker"] is not None:  # the worker waits for this file (no jobs: it stops)
        tmp = _BACKGROUND["root"] / ".jobs.json"
        tmp.write_text(json.dumps(jobs))
        os.replace(tmp, _BACKGROUND["root"] / background.JOBS)


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    """With -v: where each background job ran, how long it took and when it ended, seconds after
    pytest started (to balance the two processes)."""
    if config.option.verbose < 0 or "root" not in _BACKGROUND:
        return
    for name in _BACKGROUND["steps"]:
        job = background.read_job(_BACKGROUND["root"], name)
        ended = (background.job_dir(_BACKGROUND["root"], name) / background.RESULT).stat().st_mtime if job else 0.0
        state = f"{job.ran_in}, {job.seconds:.1f} s, ended at {ended - _BACKGROUND['started']:.1f} s" if job \
            else "not run"
        terminalreporter.write_line(f"background job {name}: {state}")


def pytest_unconfigure(config):
    worker = _BACKGROUND.get("worker")
    if worker is not None and worker.poll() is None:
        worker.kill()
        worker.wait()
    if worker is not None and worker.stderr is not None:
        worker.stderr.close()
    if "root" in _BACKGROUND:
        shutil.rmtree(_BACKGROUND["root"], ignore_errors=True)


def background_job(name: str) -> background.Job:
    """The finished job ``name`` (see tests/background.py)."""
    steps = _BACKGROUND["steps"][name]
    return background.get(_BACKGROUND["root"], name, steps, _BACKGROUND["worker"])


@pytest.fixture
def job(request) -> background.Job:
    """The background job named by the test's ``background`` mark, finished."""
    return background_job(request.node.get_closest_marker("background").args[0])


@pytest.fixture(scope="session")
def quick_study():
    """``hkmu reproduce --quick`` of the shipped machine, once per session (the background worker's first
    job): its output folder."""
    study = background_job(QUICK_STUDY[0])
    code, _, stderr = study.run()
    assert code == 0, f"hkmu reproduce --quick failed ({code}): {stderr[-3000:]}"
    return study.out / "study"
