"""Shared fixtures: the shipped machine, a general (non-paper) machine, pose strategies, the
quick study (run once per session, in the background) and coarse study settings."""

import copy
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import settings
from hypothesis import strategies as st

from hkmu.calibration_study import StudySettings as CalibrationSettings
from hkmu.machine import load_machine, machine_from_dict
from hkmu.report import StudySettings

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


_QUICK_STUDY: dict = {}
"""The background ``hkmu reproduce --quick`` of this session: its process and output folder."""


def _start_quick_study() -> None:
    """Start ``hkmu reproduce --quick`` in its own process (the second core), once."""
    if _QUICK_STUDY:
        return
    root = Path(tempfile.mkdtemp(prefix="hkmu-quick-study-"))
    out = root / "study"
    proc = subprocess.Popen([sys.executable, "-m", "hkmu.cli", "reproduce", "--quick", "--quiet", "--out", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    _QUICK_STUDY.update(root=root, out=out, proc=proc)


def pytest_collection_modifyitems(session, config, items):
    """When a selected test needs the quick study, start it now: it runs while the other tests do
    (not in pytest-xdist workers, which each collect every test: there it starts when first needed)."""
    needed = any("quick_study" in getattr(item, "fixturenames", ()) for item in items)
    if needed and os.environ.get("PYTEST_XDIST_WORKER") is None:
        _start_quick_study()


def pytest_sessionfinish(session, exitstatus):
    proc = _QUICK_STUDY.get("proc")
    if proc is not None and proc.poll() is None:
        proc.kill()
        proc.wait()
    if "root" in _QUICK_STUDY:
        shutil.rmtree(_QUICK_STUDY["root"], ignore_errors=True)


@pytest.fixture(scope="session")
def quick_study():
    """``hkmu reproduce --quick`` of the shipped machine, once per session (started in the background
    when the tests are collected): its output folder."""
    _start_quick_study()
    proc = _QUICK_STUDY["proc"]
    _, stderr = proc.communicate(timeout=900)
    assert proc.returncode == 0, f"hkmu reproduce --quick failed ({proc.returncode}): {stderr[-3000:]}"
    return _QUICK_STUDY["out"]
