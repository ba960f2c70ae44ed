"""Work done by forked children while the study goes on: its figures, and the stages that need
nothing from the others.

Half the time of ``hkmu reproduce --quick`` (a sixth of the full study) is matplotlib drawing
and encoding figures, one core at a time, while the study's numbers need nothing from them; the
calibration study (a quarter of the full study) needs only the machine and the settings.
:class:`ChildPool` draws each figure (:meth:`ChildPool.draw`) and runs each such call
(:meth:`ChildPool.call`) in a forked copy of the process: the data are shared copy-on-write
(only a call's result is pickled back), at most ``processes`` children draw at once, and the
study continues in the parent.  Without ``fork`` (Windows), on macOS (system libraries that are
not fork-safe) and with ``processes=0`` everything runs in the process itself, in order.

A child sends back a pickled report: the warnings it raised (issued again in the parent when the
child is reaped), a call's value and, if it failed, its traceback (:class:`ChildError`; a user
error, :class:`~hkmu.core.exceptions.HkmuError`, is raised as itself).  On an error or an
interruption in the parent the children are killed and reaped before the ``with`` block ends, so
none writes into a folder that its caller is about to remove.
"""

from __future__ import annotations

import contextlib
import functools
import os
import pickle
import select
import signal
import sys
import traceback
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hkmu.core.exceptions import HkmuError, UsageError
from hkmu.core.linalg import usable_cores

CAN_FORK = hasattr(os, "fork") and sys.platform.startswith("linux")
"""Whether work can be done in forked children here."""


MAX_PROCESSES = 64
"""At most this many children (each holds a copy-on-write view of the study)."""
ENV_PROCESSES = "HKMU_PROCESSES"
"""Environment variable that sets the default number of children (an integer, 0 to :data:`MAX_PROCESSES`)."""


def default_processes() -> int:
    """Children drawing figures by default: :data:`ENV_PROCESSES` if set, else one per core this
    process may use (none on one core; ``0`` also runs the calls in the process).

    As many children as cores, not one fewer: a child idles whenever its queue is empty while the
    study computes, so the cores are busiest (and ``reproduce --quick`` on two cores fastest:
    26 s in one process, 22 s with one child, 17 s with two) when the children outnumber the
    spare cores.
    """
    text = os.environ.get(ENV_PROCESSES)
    if text is not None:
        n = int(text) if text.strip().isdigit() else -1
        if not 0 <= n <= MAX_PROCESSES:
            raise UsageError(ENV_PROCESSES, f"must be an integer in [0, {MAX_PROCESSES}], got {text!r}")
        return n if CAN_FORK else 0
    if not CAN_FORK:
        return 0
    cores = usable_cores()
    return cores if cores > 1 else 0


class ChildError(RuntimeError):
    """Work failed in a child process; the message holds the child's traceback."""


Step = tuple[str, Callable[[], object]]
"""A label (a figure's file name, a stage's name) and the work, run in the child."""


@dataclass
class _Child:
    pid: int
    fd: int  # read end (non-blocking) of the pipe the child writes its report to
    labels: list[str]
    pending: Pending | None = None  # the call whose value the child computes (None: figures)
    data: bytearray = field(default_factory=bytearray)

    def finished(self) -> bool:
        """Read what the child has written; True once it closed the pipe (it exits right after)."""
        while True:
            try:
                chunk = os.read(self.fd, 1 << 16)
            except BlockingIOError:
                return False
            if not chunk:
                return True
            self.data += chunk


class Pending:
    """The value of a :meth:`ChildPool.call`: :meth:`result` waits for it (or raises its error).

    Without a pool (no processes) the call is made by :meth:`result` itself, in order.
    """

    def __init__(self, pool: ChildPool | None = None, thunk: Callable[[], object] | None = None):
        self._pool, self._thunk = pool, thunk
        self._value: object = None
        self._error: BaseException | None = None
        self.done = False

    def _set(self, value, error: BaseException | None) -> None:
        self._value, self._error, self.done = value, error, True

    def result(self):
        if self._thunk is not None and not self.done:
            self._set(self._thunk(), None)
        while not self.done:
            assert self._pool is not None
            self._pool._wait_for(self)
        if self._error is not None:
            raise self._error
        return self._value


class ChildPool:
    """Draw figures in at most ``processes`` forked children, run calls in children of their own
    (``processes=0``: everything here, at once).

    :meth:`draw` never waits for a child: a figure that finds every child busy is queued, and
    the queue is handed to the next free children, at the next :meth:`poll` (called by
    :meth:`draw` and :meth:`wait`; the study also calls it after each stage).  Use as a context
    manager: leaving the block normally waits for every child (the first failed figure is raised
    as :class:`ChildError`); leaving it by an exception kills the children.
    """

    def __init__(self, processes: int | None = None):
        n = default_processes() if processes is None else int(processes)
        self.processes = n if CAN_FORK else 0
        self._children: list[_Child] = []
        self._queue: list[Step] = []

    def __enter__(self) -> ChildPool:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.wait()
        else:
            self.kill()

    def draw(self, draw: Callable[[Path], object], path: str | Path) -> Path:
        """``draw(path)`` in a child (now or, if all are busy, later) or here; returns ``path``."""
        path = Path(path)
        if self.processes <= 0:
            draw(path)
            return path
        self._queue.append((path.name, functools.partial(draw, path)))
        self.poll()
        return path

    def call(self, label: str, fn: Callable, *args) -> Pending:
        """``fn(*args)`` in a child of its own, started now (without processes: here, when its
        result is asked for)."""
        if self.processes <= 0:
            return Pending(thunk=functools.partial(fn, *args))
        pending = Pending(self)
        with _signals_held():
            self._children.append(_fork([(label, functools.partial(fn, *args))], pending))
        return pending

    def poll(self, one_each: bool = False) -> None:
        """Reap the children that are done and share the queue among the free slots: in equal
        batches, or (``one_each``, while :meth:`wait` is watching) one figure per new child."""
        for child in [c for c in self._children if c.finished()]:
            self._children.remove(child)
            self._reap(child)
        free = self.processes - sum(c.pending is None for c in self._children)
        if not self._queue or free <= 0:
            return
        n = free if one_each else min(free, len(self._queue))
        batches = [self._queue[k::n] for k in range(n)] if not one_each else [[f] for f in self._queue[:n]]
        self._queue = [] if not one_each else self._queue[n:]
        with _signals_held():  # an interruption lands after the child is recorded (and so killed)
            for batch in batches:
                if batch:
                    self._children.append(_fork(batch))

    def wait(self) -> None:
        """Draw the queue and reap every child; the first failed figure is raised."""
        try:
            while self._children or self._queue:
                self.poll(one_each=True)
                if self._children:  # until one of them writes or ends
                    select.select([c.fd for c in self._children], [], [])
        except BaseException:
            self.kill()
            raise

    def wait_briefly(self, timeout: float) -> None:
        """Until some child writes or ends, at most ``timeout`` s, then :meth:`poll`: for a caller
        that reports progress while its calls run (a child's report is read as it arrives)."""
        if self._children:
            select.select([c.fd for c in self._children], [], [], timeout)
        self.poll()

    def _wait_for(self, pending: Pending) -> None:
        """Until some child writes or ends, then :meth:`poll` (the queue goes on while ``pending``'s
        child computes)."""
        if not any(c.pending is pending for c in self._children):
            raise ChildError("the child process of this call was killed")
        select.select([c.fd for c in self._children], [], [])
        self.poll()

    def kill(self) -> None:
        """Kill and reap the children still running, drop the queue (that work is lost)."""
        with _signals_held():  # a second interruption must not leave a child running
            children, self._children, self._queue = self._children, [], []
            for c in children:
                try:
                    os.kill(c.pid, signal.SIGKILL)
                except ProcessLookupError:  # already gone: reaped below
                    pass
            for c in children:
                os.waitpid(c.pid, 0)
                os.close(c.fd)

    @staticmethod
    def _reap(child: _Child) -> None:
        """Reap a finished child; a failed figure raises, a call's value or error goes to its Pending."""
        os.close(child.fd)
        _, status = os.waitpid(child.pid, 0)
        error: BaseException | None
        report: dict[str, Any]
        if not child.data:
            error = ChildError(f"{', '.join(child.labels)}: the child process ended without a report "
                               f"(wait status {status})")
            report = {"warnings": [], "value": None}
        else:
            report = pickle.loads(bytes(child.data))
            error = _error_of(report)
        for category, message in report["warnings"]:
            warnings.warn(message, category, stacklevel=3)
        if child.pending is not None:
            child.pending._set(report["value"], error)
        elif error is not None:
            raise error


def _error_of(report: dict) -> BaseException | None:
    """The error a child reported: a user error as itself, anything else as :class:`ChildError`."""
    if report["error"] is None:
        return None
    try:
        exc = pickle.loads(report["exception"]) if report["exception"] is not None else None
    except Exception:  # noqa: BLE001 - an exception that does not unpickle: its traceback says it all
        exc = None
    if isinstance(exc, HkmuError):
        return exc
    return ChildError(f"{report['label']}: failed in a child process:\n{report['error']}")


HELD_SIGNALS = {signal.SIGINT, signal.SIGTERM}
"""Held while a child is forked and recorded, and while children are killed."""


@contextlib.contextmanager
def _signals_held():
    """Hold :data:`HELD_SIGNALS` (delivered when the block ends: the handlers run then)."""
    old = signal.pthread_sigmask(signal.SIG_BLOCK, HELD_SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def _fork(steps: list[Step], pending: Pending | None = None) -> _Child:
    r, w = os.pipe()
    with warnings.catch_warnings():  # Python >= 3.12 warns of fork in a threaded process: the child only computes
        warnings.simplefilter("ignore", DeprecationWarning)
        pid = os.fork()
    if pid == 0:  # pragma: no cover - the child process (its report is what the tests check)
        os.close(r)
        _child(steps, w)
    os.close(w)
    os.set_blocking(r, False)
    return _Child(pid, r, [label for label, _ in steps], pending)


def _child(steps: list[Step], fd: int) -> None:  # pragma: no cover - runs in the child
    """Run the steps in order (up to a failure), write the report to ``fd`` and leave at once
    (no cleanup of the parent's state: ``os._exit``)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, HELD_SIGNALS)  # held by the parent while it forked
    code = 0
    report: dict[str, Any] = {"warnings": [], "error": None, "exception": None, "label": None, "value": None}
    try:
        sys.stdout = sys.stderr = open(os.devnull, "w")  # never the parent's streams (their locks)
        with warnings.catch_warnings(record=True) as caught:
            for label, step in steps:
                report["label"] = label
                report["value"] = step()
        report["warnings"] = [(w.category, str(w.message)) for w in caught]
    except BaseException as exc:  # noqa: BLE001 - sent to the parent, which raises it
        code, report["error"] = 1, traceback.format_exc()
        with contextlib.suppress(Exception):
            report["exception"] = pickle.dumps(exc)
    try:
        try:
            data = pickle.dumps(report)
        except Exception:  # noqa: BLE001 - a value or a warning category that does not pickle
            data = pickle.dumps(report | {"value": None, "warnings": [(UserWarning, m) for _, m in report["warnings"]],
                                          "error": report["error"] or traceback.format_exc()})
        with os.fdopen(fd, "wb") as f:
            f.write(data)
    finally:
        os._exit(code)
