"""Work done by forked children (hkmu.core.forked): figures the same files as drawn here, calls the same
values, failures and warnings carried back to the parent, children killed when the parent's block
fails, stages that need nothing from the others run alongside them with the same results."""

import os
import re
import signal
import time
import warnings

import matplotlib.pyplot as plt
import numpy as np
import pytest

from hkmu.core.exceptions import UsageError
from hkmu.core.forked import CAN_FORK, ENV_PROCESSES, ChildError, ChildPool, default_processes
from hkmu.io.plots import save_figure

needs_fork = pytest.mark.skipif(not CAN_FORK, reason="figures are drawn in forked children on Linux only")


def _line_figure(k: int):
    """A figure with text, a legend and a colour map: ``draw(path)``."""
    def draw(path):
        fig, ax = plt.subplots(figsize=(4, 3), layout="constrained")
        x = np.linspace(0.0, 1.0, 50)
        ax.plot(x, np.sin((k + 1) * x), label=f"k = {k}")
        ax.imshow(np.outer(x, x), extent=(0, 1, -1, 0))
        ax.set_title(f"figure {k}")
        ax.legend()
        return save_figure(fig, path)
    return draw


def _fail(path):
    raise ValueError("no such column: sigma_Q")


def _warn_then_draw(path):
    warnings.warn("a thin colour bar", UserWarning, stacklevel=2)
    return _line_figure(0)(path)


@needs_fork
def test_children_draw_the_same_files_as_this_process(tmp_path):
    here, there = tmp_path / "here", tmp_path / "there"
    with ChildPool(0) as pool:
        for k in range(3):
            pool.draw(_line_figure(k), here / f"f{k}.png")
    with ChildPool(2) as pool:
        for k in range(3):
            assert pool.draw(_line_figure(k), there / f"f{k}.png") == there / f"f{k}.png"
    for k in range(3):
        assert (there / f"f{k}.png").read_bytes() == (here / f"f{k}.png").read_bytes()


def test_no_processes_draws_at_once(tmp_path):
    pool = ChildPool(0)
    pool.draw(_line_figure(0), tmp_path / "f.png")
    assert (tmp_path / "f.png").stat().st_size > 0 and pool.processes == 0


@needs_fork
def test_a_busy_child_queues_the_figures_and_draws_them_all(tmp_path):
    with ChildPool(1) as pool:
        for k in range(4):
            pool.draw(_line_figure(k), tmp_path / f"f{k}.png")
        assert len(pool._children) == 1  # one child at most; the rest waits in the queue
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"f{k}.png" for k in range(4)]


@needs_fork
def test_a_failing_figure_raises_with_the_childs_traceback(tmp_path):
    with pytest.raises(ChildError) as info:
        with ChildPool(1) as pool:
            pool.draw(_fail, tmp_path / "bad.png")
    message = str(info.value)
    assert message.startswith("bad.png: failed in a child process")
    assert "in _fail" in message and "ValueError: no such column: sigma_Q" in message


@needs_fork
def test_warnings_of_a_child_are_issued_in_the_parent(tmp_path):
    with pytest.warns(UserWarning, match="a thin colour bar"):
        with ChildPool(1) as pool:
            pool.draw(_warn_then_draw, tmp_path / "w.png")
    assert (tmp_path / "w.png").exists()


def _slow(path):
    time.sleep(30)
    path.write_text("late")


@needs_fork
def test_an_error_in_the_parent_kills_the_children(tmp_path):
    t0 = time.perf_counter()
    with pytest.raises(KeyboardInterrupt):
        with ChildPool(2) as pool:
            pool.draw(_slow, tmp_path / "late.txt")
            pids = [c.pid for c in pool._children]
            raise KeyboardInterrupt
    assert time.perf_counter() - t0 < 10 and not (tmp_path / "late.txt").exists()
    for pid in pids:
        with pytest.raises(ChildProcessError):  # killed and reaped: no zombie left
            os.waitpid(pid, os.WNOHANG)


def test_default_processes_is_one_per_core_or_none(monkeypatch):
    monkeypatch.delenv(ENV_PROCESSES, raising=False)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1
    assert default_processes() == (cores if CAN_FORK and cores > 1 else 0)


@needs_fork
def test_the_environment_sets_the_default(monkeypatch):
    monkeypatch.setenv(ENV_PROCESSES, "3")
    assert default_processes() == 3 and ChildPool().processes == 3


@pytest.mark.parametrize("text", ["-1", "65", "two", "", "1.5"])
def test_a_bad_environment_value_is_one_line_before_any_work(monkeypatch, capsys, tmp_path, text):
    from hkmu.cli.app import main

    monkeypatch.setenv(ENV_PROCESSES, text)
    with pytest.raises(UsageError, match=rf"must be an integer in \[0, 64\], got '{re.escape(text)}'"):
        default_processes()
    assert main(["reproduce", "--quick", "--quiet", "--out", str(tmp_path / "study")]) == 2
    out, err = capsys.readouterr()
    assert out == "" and err == f"hkmu: error: {ENV_PROCESSES}: must be an integer in [0, 64], got {text!r}\n"
    assert list(tmp_path.iterdir()) == []


@needs_fork
def test_an_interruption_while_forking_still_kills_the_child(tmp_path, monkeypatch):
    """A signal that arrives just as a child is forked is held until the child is recorded, so
    the child is killed with the others (else it would go on drawing into a removed folder)."""
    real_fork, pids = os.fork, []

    def fork_then_interrupted():
        pid = real_fork()
        if pid:
            pids.append(pid)
            os.kill(os.getpid(), signal.SIGINT)  # delivered when the pool lets it
        return pid

    monkeypatch.setattr(os, "fork", fork_then_interrupted)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)  # also when the suite runs as a
    try:  # shell's background job, which starts with SIGINT ignored
        with pytest.raises(KeyboardInterrupt):
            with ChildPool(1) as pool:
                pool.draw(_slow, tmp_path / "late.txt")
        with pytest.raises(ChildProcessError):  # killed and reaped
            os.waitpid(pids[0], os.WNOHANG)
    finally:
        signal.signal(signal.SIGINT, previous)
        for pid in pids:  # a child the pool lost: do not leave it behind
            try:
                os.kill(pid, signal.SIGKILL)
                os.waitpid(pid, 0)
            except (ProcessLookupError, ChildProcessError):
                pass


def _pid_and(value):
    return os.getpid(), value


def _user_error():
    raise UsageError("--grid", "must be in [2, 101], got 1")


def _bug():
    raise ValueError("shapes (3,) and (4,) not aligned")


@needs_fork
def test_a_call_runs_in_a_child_and_returns_its_value():
    value = np.arange(12.0).reshape(3, 4)
    with ChildPool(1) as pool:
        pending = pool.call("arrays", _pid_and, value)
        pid, back = pending.result()
    assert pid != os.getpid() and np.array_equal(back, value)


def test_without_processes_a_call_is_made_when_its_result_is_asked_for():
    made = []
    pool = ChildPool(0)
    pending = pool.call("later", lambda: made.append(os.getpid()) or 7)
    assert made == []
    assert pending.result() == 7 and made == [os.getpid()]


@needs_fork
def test_a_calls_user_error_is_itself_and_a_bug_keeps_its_traceback():
    with ChildPool(1) as pool:
        user, bug = pool.call("grid", _user_error), pool.call("stage x", _bug)
        with pytest.raises(UsageError, match=r"--grid: must be in \[2, 101\], got 1"):
            user.result()
        with pytest.raises(ChildError) as info:
            bug.result()
    message = str(info.value)
    assert message.startswith("stage x: failed in a child process") and "in _bug" in message
    assert "ValueError: shapes (3,) and (4,) not aligned" in message


class _Where:
    """A stage result that says where it was computed."""

    def __init__(self, name: str, pid: int):
        self.name, self.pid = name, pid

    def summary(self) -> dict:
        return {"name": self.name}

    def render(self, out) -> None:
        out.p(f"stage {self.name}")


@needs_fork
@pytest.mark.parametrize("processes", [0, 2])
def test_stages_that_need_nothing_run_alongside_with_the_same_report(tmp_path, monkeypatch, processes):
    from conftest import coarse_settings
    from hkmu.io import report

    where = {}

    def stage(name):
        def run(ctx):
            where[name] = os.getpid()  # seen here only when run here
            return _Where(name, os.getpid())
        return run

    stages = (report.Stage("first", stage("first"), "first"),
              report.Stage("alone", stage("alone"), "alone", alone=True),
              report.Stage("last", stage("last"), "last"))
    monkeypatch.setattr(report.study, "STAGES", stages)
    s = report.reproduce(None, tmp_path / "r", coarse_settings(), processes=processes)
    assert [s[k] for k in ("first", "alone", "last")] == [{"name": k} for k in ("first", "alone", "last")]
    assert list(s["timings_s"]) == ["first", "alone", "last", "report"]
    text = (tmp_path / "r" / "report.md").read_text()
    assert text.index("stage first") < text.index("stage alone") < text.index("stage last")
    assert where["first"] == where["last"] == os.getpid()
    assert ("alone" in where) == (processes == 0)  # with processes it ran in a child
    assert ("child_timings_s" in s) == (processes > 0)
