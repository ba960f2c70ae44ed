"""Running a design sweep: tasks, engines, the output folder, resuming.

**Tasks.** The candidates are cut into blocks of :data:`TASK_SIZE` (a size that does not depend
on the engine or the worker count); task ``k`` holds candidates ``k * TASK_SIZE ...``.  A task's
rows depend only on its candidates (:func:`hkmu.design.sweep.evaluate_candidate`, BLAS on one
thread), so the results are the same bits whichever engine, worker count or order ran them.

**Engines** (:func:`run_tasks`): ``local`` (in this process, or ``processes`` worker processes
of this machine) and ``dask`` (a running ``dask.distributed`` scheduler at ``scheduler``, or a
``LocalCluster`` of ``workers`` processes started and stopped for the run).  Dask is imported
only here and only when asked for (``pip install .[dask]``); a task lost with a killed worker is
run again by the scheduler (``retries``).

**The output folder.** ``manifest.json`` (the sweep: machine, fields, sampling, seed,
settings, package version, task size) is written first; each finished task's rows go to
``tasks/task-NNNNNN.json`` (atomically); at the end the rows are gathered in task order into
``results.csv`` (and ``results.parquet`` with pyarrow).  Running the same command again skips
the finished tasks; a folder of another sweep is refused unless ``restart``.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hkmu.core.exceptions import UsageError
from hkmu.core.files import json_text, write_csv, write_text
from hkmu.design.sweep import FIGURES, SweepSettings, Vary, evaluate_candidate

TASK_SIZE = 16
"""Candidates per task, whatever the engine and the number of workers."""
ENGINES = ("local", "dask")
TASK_DIR = "tasks"
MANIFEST = "manifest.json"


@dataclass(frozen=True)
class Task:
    """One block of candidates: its index, the machine file's tables and the candidates' field values (k, F)."""

    index: int
    data: dict
    source: str
    varies: tuple
    values: np.ndarray
    settings: SweepSettings


def run_task(task: Task) -> list[dict]:
    """The rows of a task's candidates (a plain function: what every engine calls)."""
    from hkmu.core.linalg import single_threaded_blas

    with single_threaded_blas(), np.errstate(all="ignore"):
        rows = [evaluate_candidate(task.data, task.source, list(task.varies), v, task.settings) for v in task.values]
    start = task.index * TASK_SIZE
    return [{"candidate": start + k, **r} for k, r in enumerate(rows)]


def make_tasks(data: dict, source: str, varies: list[Vary], values: np.ndarray, settings: SweepSettings) -> list[Task]:
    return [Task(k, data, source, tuple(varies), values[lo:lo + TASK_SIZE], settings)
            for k, lo in enumerate(range(0, len(values), TASK_SIZE))]


# ---------------------------------------------------------------------------------------
# engines
# ---------------------------------------------------------------------------------------


def _local(tasks, processes: int, on_done) -> None:
    if processes <= 1:
        for t in tasks:
            on_done(t.index, run_task(t))
        return
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    with ProcessPoolExecutor(processes, mp_context=multiprocessing.get_context("fork")) as pool:
        futures = {pool.submit(run_task, t): t.index for t in tasks}
        for f in as_completed(futures):
            on_done(futures[f], f.result())


def _dask(tasks, scheduler: str | None, workers: int | None, on_done, say) -> None:
    from distributed import as_completed

    with _dask_client(scheduler, workers, say) as client:
        futures = client.map(run_task, tasks, key=[f"hkmu-design-task-{t.index}" for t in tasks], retries=3,
                             pure=False)
        index = {f.key: t.index for f, t in zip(futures, tasks, strict=True)}
        for f in as_completed(futures):
            on_done(index[f.key], f.result())


@contextlib.contextmanager
def engine_map(engine: str = "local", processes: int = 1, scheduler: str | None = None, workers: int | None = None,
               say: Callable[[str], None] = print) -> Iterator[Callable]:
    """A ``map(f, items) -> list`` (in order) on an engine, for as long as the context lasts
    (``differential_evolution(workers=...)``)."""
    if engine not in ENGINES:
        raise UsageError("--engine", f"must be one of {', '.join(ENGINES)}, got {engine!r}")
    if engine == "local" and processes <= 1:
        yield lambda f, items: list(map(f, items))
    elif engine == "local":
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(processes, mp_context=multiprocessing.get_context("fork")) as pool:
            yield lambda f, items: list(pool.map(f, items))
    else:
        with _dask_client(scheduler, workers, say) as client:
            yield lambda f, items: client.gather(client.map(f, list(items), pure=False, retries=3))


@contextlib.contextmanager
def _dask_client(scheduler: str | None, workers: int | None, say: Callable[[str], None]):
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise UsageError("--engine", "dask is not installed (pip install '.[dask]')") from None
    cluster = None
    if scheduler is None:
        import dask

        with dask.config.set({"distributed.worker.multiprocessing-method": "fork"}):  # workers start warm
            cluster = LocalCluster(n_workers=workers or 2, threads_per_worker=1, processes=True,
                                   dashboard_address=":0", silence_logs=40)
    try:
        with Client(scheduler or cluster) as client:
            if client.dashboard_link:
                say(f"Dask dashboard: {client.dashboard_link}")
            yield client
    finally:
        if cluster is not None:
            cluster.close()


def run_tasks(tasks: list[Task], on_done: Callable[[int, list], None], *, engine: str = "local",
              processes: int = 1, scheduler: str | None = None, workers: int | None = None,
              say: Callable[[str], None] = print) -> None:
    """Run ``tasks`` on an engine (see the module docstring); ``on_done(index, rows)`` as each finishes."""
    if engine not in ENGINES:
        raise UsageError("--engine", f"must be one of {', '.join(ENGINES)}, got {engine!r}")
    if not tasks:
        return
    if engine == "local":
        _local(tasks, processes, on_done)
    else:
        _dask(tasks, scheduler, workers, on_done, say)


# ---------------------------------------------------------------------------------------
# the output folder
# ---------------------------------------------------------------------------------------


def task_path(out: Path, index: int) -> Path:
    return out / TASK_DIR / f"task-{index:06d}.json"


def prepare_folder(out: Path, manifest: dict, restart: bool) -> list[int]:
    """Write the manifest, or check it against the folder's; the indices of the tasks already done."""
    from hkmu.core.files import check_output_dir

    out = check_output_dir(out, "--out", [MANIFEST, "results.csv", "results.parquet", "pareto.csv", "pareto.png",
                                          "best.toml", "summary.json"])
    path = out / MANIFEST
    if path.exists():
        try:
            old = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            old = None
        if old != json.loads(json_text(manifest)) and not restart:
            raise UsageError("--out", f"{out} holds another sweep (its {MANIFEST} differs from this command's); "
                                      "give another folder or --restart to start it again")
        if restart:
            for f in (out / TASK_DIR).glob("task-*.json"):
                f.unlink()
    elif out.exists() and any(out.iterdir()):
        raise UsageError("--out", f"{out} is not empty and holds no sweep ({MANIFEST}); give a new or empty folder")
    out.mkdir(parents=True, exist_ok=True)
    write_text(path, json_text(manifest))
    done = []
    for f in sorted((out / TASK_DIR).glob("task-*.json")):
        try:
            json.loads(f.read_text(encoding="utf-8"))
            done.append(int(f.stem.split("-")[1]))
        except (OSError, ValueError):  # an unreadable task file is run again
            continue
    return done


def save_task(out: Path, index: int, rows: list[dict]) -> None:
    write_text(task_path(out, index), json_text(rows, indent=None))


def gather(out: Path, n_tasks: int) -> list[dict]:
    """Every task's rows, in task order."""
    rows: list[dict] = []
    for k in range(n_tasks):
        rows.extend(json.loads(task_path(out, k).read_text(encoding="utf-8")))
    return rows


def columns(varies: Iterable[Vary]) -> list[str]:
    return ["candidate", *[v.path for v in varies], "status", "reason", *FIGURES]


def write_results(out: Path, rows: list[dict], varies: list[Vary]) -> list[str]:
    """``results.csv`` (and ``results.parquet`` when pyarrow is installed); the names of the files written."""
    header = columns(varies)
    table = [[None if (isinstance(r.get(c), float) and r[c] != r[c]) else r.get(c) for c in header] for r in rows]
    write_csv(out / "results.csv", header, table)
    written = ["results.csv"]
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return written
    cols = {c: [row[k] for row in table] for k, c in enumerate(header)}
    tmp = out / ".results.parquet.tmp"
    pq.write_table(pa.table(cols), tmp)
    tmp.replace(out / "results.parquet")
    return written + ["results.parquet"]
