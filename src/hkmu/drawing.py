"""Figures drawn by child processes while the study goes on.

Half the time of ``hkmu reproduce --quick`` (a sixth of the full study) is matplotlib drawing
and encoding figures, one core at a time, while the study's numbers need nothing from them.
:class:`FigurePool` draws each figure in a forked copy of the process: the data are shared
copy-on-write (nothing is pickled), at most ``processes`` children run at once, and the study
continues in the parent.  Without ``fork`` (Windows), on macOS (system libraries that are not
fork-safe) and with ``processes=0`` figures are drawn in the process itself, one after the other.

A child sends back a pickled report: the warnings its figure raised (issued again in the parent
when the child is reaped) and, if drawing failed, its traceback (:class:`FigureError`).  On an
error or an interruption in the parent the children are killed and reaped before the ``with``
block ends, so none writes into a folder that its caller is about to remove.
"""

from __future__ import annotations

import contextlib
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

from .exceptions import UsageError

CAN_FORK = hasattr(os, "fork") and sys.platform.startswith("linux")
"""Whether figures can be drawn in forked children here."""


MAX_PROCESSES = 64
"""At most this many children (each holds a copy-on-write view of the study)."""
ENV_PROCESSES = "HKMU_FIGURE_PROCESSES"
"""Environment variable that sets the default number of children (an integer, 0 to :data:`MAX_PROCESSES`)."""


def default_processes() -> int:
    """Children drawing figures by default: :data:`ENV_PROCESSES` if set, else one per core this
    process may use (none on one core).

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
    cores = len(os.sched_getaffinity(0))
    return cores if cores > 1 else 0


class FigureError(RuntimeError):
    """A figure failed in its child process; the message holds the child's traceback."""


@dataclass
class _Child:
    pid: int
    fd: int  # read end (non-blocking) of the pipe the child writes its report to
    paths: list[Path]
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


class FigurePool:
    """Draw figures in at most ``processes`` forked children (``0``: here, at once).

    :meth:`draw` never waits for a child: a figure that finds every child busy is queued, and
    the queue is handed to the next free child as one batch, at the next :meth:`poll` (called by
    :meth:`draw` and :meth:`wait`; the study also calls it after each stage).  Use as a context
    manager: leaving the block normally waits for every figure (the first failure is raised as
    :class:`FigureError`); leaving it by an exception kills the children.
    """

    def __init__(self, processes: int | None = None):
        n = default_processes() if processes is None else int(processes)
        self.processes = n if CAN_FORK else 0
        self._children: list[_Child] = []
        self._queue: list[tuple[Callable[[Path], object], Path]] = []

    def __enter__(self) -> FigurePool:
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
        self._queue.append((draw, path))
        self.poll()
        return path

    def poll(self, one_each: bool = False) -> None:
        """Reap the children that are done and share the queue among the free slots: in equal
        batches, or (``one_each``, while :meth:`wait` is watching) one figure per new child."""
        for child in [c for c in self._children if c.finished()]:
            self._children.remove(child)
            self._reap(child)
        free = self.processes - len(self._children)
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
        """Draw the queue and reap every child; the first failure is raised."""
        try:
            while self._children or self._queue:
                self.poll(one_each=True)
                if self._children:  # until one of them writes or ends
                    select.select([c.fd for c in self._children], [], [])
        except BaseException:
            self.kill()
            raise

    def kill(self) -> None:
        """Kill and reap the children still running, drop the queue (those figures are lost)."""
        with _signals_held():  # a second interruption must not leave a child drawing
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
        os.close(child.fd)
        _, status = os.waitpid(child.pid, 0)
        names = ", ".join(p.name for p in child.paths)
        if not child.data:
            raise FigureError(f"{names}: the process drawing them ended without a report (wait status {status})")
        report = pickle.loads(bytes(child.data))
        for category, message in report["warnings"]:
            warnings.warn(message, category, stacklevel=3)
        if report["error"] is not None:
            raise FigureError(f"{report['path']}: drawing failed in a child process:\n{report['error']}")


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


def _fork(batch: list[tuple[Callable[[Path], object], Path]]) -> _Child:
    r, w = os.pipe()
    with warnings.catch_warnings():  # Python >= 3.12 warns of fork in a threaded process: the child only draws
        warnings.simplefilter("ignore", DeprecationWarning)
        pid = os.fork()
    if pid == 0:  # pragma: no cover - the child process (its report is what the tests check)
        os.close(r)
        _child(batch, w)
    os.close(w)
    os.set_blocking(r, False)
    return _Child(pid, r, [path for _, path in batch])


def _child(batch, fd: int) -> None:  # pragma: no cover - runs in the child
    """Draw the batch in order (up to a failure), write the report to ``fd`` and leave at once
    (no cleanup of the parent's state: ``os._exit``)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, HELD_SIGNALS)  # held by the parent while it forked
    code = 0
    report: dict[str, Any] = {"warnings": [], "error": None, "path": None}
    try:
        sys.stdout = sys.stderr = open(os.devnull, "w")  # never the parent's streams (their locks)
        with warnings.catch_warnings(record=True) as caught:
            for draw, path in batch:
                report["path"] = path.name
                draw(path)
        report["warnings"] = [(w.category, str(w.message)) for w in caught]
    except BaseException:  # noqa: BLE001 - sent to the parent, which raises it
        code, report["error"] = 1, traceback.format_exc()
    try:
        try:
            data = pickle.dumps(report)
        except Exception:  # noqa: BLE001 - a warning category that does not pickle
            data = pickle.dumps(report | {"warnings": [(UserWarning, m) for _, m in report["warnings"]]})
        with os.fdopen(fd, "wb") as f:
            f.write(data)
    finally:
        os._exit(code)
