"""Slow, self-contained runs of the test suite done ahead of the tests that read them.

A test names such a run (a *job*) with ``@pytest.mark.background(name, step, ...)``: each step is
a command line of ``hkmu`` (a list of arguments, ``{out}`` standing for the job's own folder)
or ``"module:function"``, called as ``function(out)``.  ``conftest.py`` starts this file
as one worker process when pytest starts (its imports overlap the collection) and, once the tests
are collected, writes the selected jobs to ``jobs.json``: the worker runs them one after another on
the second core while the other tests run.
A test that needs a job the worker has not started yet runs it itself, in-process (so a job
is never waited for behind others); one the worker is running, it waits for.  Either way the
job's runs are the same calls of ``hkmu.cli.app`` and its files land in its folder.

Run as ``python tests/background.py ROOT``: ``ROOT/jobs.json`` lists the jobs in the order the
worker takes them.
"""

from __future__ import annotations

import contextlib
import importlib
import io
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

JOBS = "jobs.json"
CLAIM = "claimed"
RESULT = "result.json"


@dataclass(frozen=True)
class Job:
    """A finished job: its folder and, per step, exit code, stdout, stderr and any escaping exception."""

    name: str
    out: Path
    runs: list[dict]
    ran_in: str  # "worker" or "test"
    seconds: float = 0.0

    def run(self, k: int = 0) -> tuple[int | None, str, str]:
        """(code, stdout, stderr) of step ``k``; a step that raised fails here with its traceback."""
        r = self.runs[k]
        assert r["exception"] is None, f"job {self.name!r}, step {k} raised:\n{r['exception']}"
        return r["code"], r["stdout"], r["stderr"]


def job_dir(root: Path, name: str) -> Path:
    return root / name


def claim(root: Path, name: str) -> bool:
    """Take the job (True) unless the worker or a test took it first (atomic: one ``mkdir``)."""
    d = job_dir(root, name)
    d.mkdir(parents=True, exist_ok=True)
    try:
        os.mkdir(d / CLAIM)
    except FileExistsError:
        return False
    return True


def _step(step, out: Path) -> dict:
    out_text, err_text = io.StringIO(), io.StringIO()
    code, exc = None, None
    with contextlib.redirect_stdout(out_text), contextlib.redirect_stderr(err_text):
        try:
            if isinstance(step, str):
                module, func = step.split(":")
                code = getattr(importlib.import_module(module), func)(out)
            else:
                from hkmu.cli.app import main

                code = main([a.format(out=out) for a in step])
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
        except Exception:  # noqa: BLE001 - reported by the test that reads the job
            import traceback

            exc = traceback.format_exc()[-4000:]
    return {"code": code, "stdout": out_text.getvalue(), "stderr": err_text.getvalue(), "exception": exc}


def run_job(root: Path, name: str, steps: list, ran_in: str) -> Job:
    """Run a claimed job and write its result (the file appears whole: written, then renamed)."""
    out = job_dir(root, name)
    t0 = time.perf_counter()
    runs = [_step(step, out) for step in steps]
    seconds = time.perf_counter() - t0
    tmp = out / f".{RESULT}.tmp"
    tmp.write_text(json.dumps({"runs": runs, "ran_in": ran_in, "seconds": seconds}))
    os.replace(tmp, out / RESULT)
    return Job(name, out, runs, ran_in, seconds)


def read_job(root: Path, name: str) -> Job | None:
    path = job_dir(root, name) / RESULT
    if not path.exists():
        return None
    doc = json.loads(path.read_text())
    return Job(name, job_dir(root, name), doc["runs"], doc["ran_in"], doc["seconds"])


def get(root: Path, name: str, steps: list, worker=None, timeout: float = 900.0) -> Job:
    """The job's result: read, run here when nobody took it, or waited for while the worker runs it."""
    if claim(root, name):
        return run_job(root, name, steps, "test")
    deadline = time.monotonic() + timeout
    while (job := read_job(root, name)) is None:
        if worker is not None and worker.poll() is not None and read_job(root, name) is None:
            raise AssertionError(f"the background worker stopped ({worker.returncode}) during job {name!r}: "
                                 f"{worker.stderr.read()[-3000:] if worker.stderr else ''}")
        assert time.monotonic() < deadline, f"job {name!r} did not finish in {timeout:.0f} s"
        time.sleep(0.02)
    return job


def _wait_for_jobs(path: Path, timeout: float = 900.0) -> list:
    """The jobs, once the tests' collection has written them; none if the tests went away first."""
    parent, deadline = os.getppid(), time.monotonic() + timeout
    while not path.exists():
        if os.getppid() != parent or time.monotonic() > deadline:
            return []
        time.sleep(0.02)
    return json.loads(path.read_text())


def main(root: str) -> int:

    base = Path(root)
    for name, steps in _wait_for_jobs(base / JOBS):
        if claim(base, name):
            run_job(base, name, steps, "worker")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
