"""Writing files: the one home of hkmu's output (CSV, JSON, ``.npy`` / ``.mat``, atomic writes).

Every file is written to a temporary name next to it and renamed when complete, and a whole
report into a temporary folder that replaces the target only when complete
(:func:`replaced_dir`): an interrupted or failed run leaves nothing half-written behind.
Output destinations are checked before any work (:func:`check_output_file`,
:func:`check_output_dir`, :func:`check_report_dir`), so a bad ``--out`` is one line and no
computation.

CSV goes through the :mod:`csv` module (fields with commas or quotes are quoted; every row has
as many fields as the header, or :func:`csv_text` refuses it).  JSON follows one rule: numpy
values become Python ones and NaN or infinities (undefined values) become ``null``, so the
output is strict JSON that any reader accepts.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import os
import shutil
import tempfile
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np

from hkmu.core.exceptions import HkmuError, UsageError

__all__ = [
    "REPORT_MARKERS", "TMP_TAG", "atomic_write", "cell_text", "check_output_dir", "check_output_file",
    "check_report_dir", "csv_text", "finite_or_null", "json_text", "jsonable", "replaced_dir", "save_matrix",
    "write_csv", "write_json", "write_text",
]


# ---------------------------------------------------------------------------------------
# atomic files
# ---------------------------------------------------------------------------------------


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write(path: str | Path, writer: Callable[[IO[Any]], object], binary: bool = False) -> Path:
    """Write ``path`` through ``writer(file)`` into a temporary file, then rename it.

    On any exception the temporary file is removed and ``path`` is left untouched.

    Raises
    ------
    HkmuError
        ``<path>: cannot write (<reason>)`` when the file system refuses (no permission, no
        space, a file where a folder is needed).
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise HkmuError(str(path), f"cannot write ({exc.strerror or exc})") from None
    try:
        with (os.fdopen(fd, "wb") if binary else os.fdopen(fd, "w", encoding="utf-8")) as f:
            writer(f)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the usual permissions
        os.replace(tmp, path)
    except BaseException as exc:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(exc, OSError):
            raise HkmuError(str(path), f"cannot write ({exc.strerror or exc})") from None
        raise
    return path


def write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    return atomic_write(path, lambda f: f.write(text))


# ---------------------------------------------------------------------------------------
# CSV
# ---------------------------------------------------------------------------------------


def cell_text(value: object) -> str:
    """One CSV field: text as it is, integers in decimal, floats as the shortest text that reads
    back to the same float (``repr``), booleans as ``1`` / ``0``, ``None`` as an empty field."""
    if isinstance(value, str):
        return value
    if value is None:
        return ""
    if isinstance(value, (bool, np.bool_)):
        return str(int(value))
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        return repr(float(value))
    return str(value)


def csv_text(header: Sequence[str], rows: Iterable[Sequence[object]], comments: Iterable[str] = ()) -> str:
    """CSV text: ``# comment`` lines, one header line, then the rows (fields by :func:`cell_text`).

    Raises
    ------
    ValueError
        A row whose number of fields is not the header's (a bug in the caller, not user input).
    """
    header = [str(h) for h in header]
    buf = io.StringIO()
    for c in comments:
        buf.write(f"# {c}\n" if c else "#\n")
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for k, row in enumerate(rows):
        cells = [cell_text(v) for v in row]
        if len(cells) != len(header):
            raise ValueError(f"CSV row {k + 1} has {len(cells)} fields, the header {len(header)} ({header})")
        w.writerow(cells)
    return buf.getvalue()


def write_csv(path: str | Path, header: Sequence[str], rows: Iterable[Sequence[object]],
              comments: Iterable[str] = ()) -> Path:
    """Write a CSV file atomically (:func:`csv_text`); returns the path."""
    return write_text(path, csv_text(header, rows, comments))


# ---------------------------------------------------------------------------------------
# JSON
# ---------------------------------------------------------------------------------------


def jsonable(o: object) -> object:
    """``json.dumps`` default for numpy scalars and arrays and paths."""
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(type(o).__name__)


def finite_or_null(obj: Any) -> Any:
    """``obj`` (plain JSON types) with every NaN and infinity replaced by ``None``."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite_or_null(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [finite_or_null(v) for v in obj]
    return obj


def json_text(obj: object, indent: int | None = 2) -> str:
    """Strict JSON text of ``obj`` and a newline: numpy values as Python ones, NaN and
    infinities as ``null``."""
    plain = json.loads(json.dumps(obj, default=jsonable))
    return json.dumps(finite_or_null(plain), indent=indent, allow_nan=False) + "\n"


def write_json(path: str | Path, obj: object, indent: int | None = 2) -> Path:
    """Write :func:`json_text` of ``obj`` to ``path`` atomically."""
    return write_text(path, json_text(obj, indent))


# ---------------------------------------------------------------------------------------
# matrices
# ---------------------------------------------------------------------------------------

MATRIX_SUFFIXES = (".npy", ".csv", ".mat")


def save_matrix(path: str | Path, matrix: np.ndarray, columns: Sequence[str], rows: Sequence[str]) -> Path:
    """Write a labelled matrix (``rows`` x ``columns``) as ``.npy`` (the numbers only), ``.csv``
    (a ``row`` column, then one column per name, 17 significant digits) or ``.mat`` (variables
    ``J``, ``names``, ``rows``), chosen by the suffix."""
    path = Path(path)
    suffix = path.suffix.lower()
    matrix = np.asarray(matrix, float)
    if suffix == ".npy":
        return atomic_write(path, lambda f: np.save(f, matrix), binary=True)
    if suffix == ".csv":
        return write_csv(path, ["row", *columns], [[r, *(f"{v:.17g}" for v in matrix[i])] for i, r in enumerate(rows)])
    if suffix == ".mat":
        from scipy.io import savemat

        return atomic_write(path, lambda f: savemat(f, {"J": matrix, "names": np.array(list(columns), dtype=object),
                                                        "rows": np.array(list(rows), dtype=object)}), binary=True)
    raise ValueError(f"unsupported matrix file type {suffix!r} (one of {', '.join(MATRIX_SUFFIXES)})")


# ---------------------------------------------------------------------------------------
# output destinations: checked before any work
# ---------------------------------------------------------------------------------------


def _exists(path: Path, argument: str) -> bool:
    try:
        return path.exists() or path.is_symlink()
    except OSError as exc:  # e.g. no permission to look
        raise UsageError(argument, f"{path}: cannot check ({exc.strerror or exc})") from None


def _check_parent(path: Path, argument: str) -> None:
    """The nearest existing ancestor of ``path`` is a folder where files can be created."""
    anc = path.parent
    while not _exists(anc, argument) and anc != anc.parent:
        anc = anc.parent
    if not anc.is_dir():
        raise UsageError(argument, f"{path}: lies under {anc}, which is not a folder")
    try:  # the one reliable test (read-only file systems, /proc, permissions as any user)
        fd, probe = tempfile.mkstemp(prefix=".hkmu-probe-", dir=anc)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise UsageError(argument, f"{path}: cannot write in {anc} ({exc.strerror or exc})") from None


def check_output_file(path: str | Path, argument: str) -> Path:
    """Refuse an output file that cannot be written, before any work.

    ``path`` may be a new file or an existing regular file (it is replaced: the user named
    it); a folder, a device, a FIFO, a broken link or a path under a file is refused.

    Raises
    ------
    UsageError
        ``<argument>: <path>: <what is wrong>``.
    """
    path = Path(path)
    if _exists(path, argument):
        if not path.is_file():
            raise UsageError(argument, f"{path}: exists and is not a regular file")
        if not os.access(path.parent, os.W_OK | os.X_OK):
            raise UsageError(argument, f"{path}: cannot write in {path.parent} (permission denied)")
    _check_parent(path, argument)
    return path


def check_output_dir(path: str | Path, argument: str, files: Iterable[str] = ()) -> Path:
    """Refuse an output folder that cannot be written, before any work.

    ``path`` may be new (it is created when the results are written) or an existing folder;
    a regular file, a path under a file, an unwritable location and, for each name in
    ``files``, an existing entry that is not a regular file are refused.

    Raises
    ------
    UsageError
        ``<argument>: <path>: <what is wrong>``.
    """
    path = Path(path)
    if _exists(path, argument):
        if not path.is_dir():
            raise UsageError(argument, f"{path}: exists and is not a folder")
        _check_parent(path / "x", argument)
        for name in files:
            if _exists(path / name, argument) and not (path / name).is_file():
                raise UsageError(argument, f"{path / name}: exists and is not a regular file")
    else:
        _check_parent(path, argument)
    return path


REPORT_MARKERS = ("summary.json", "report.html")
"""Files that mark a folder as a previous report, which ``reproduce`` may replace."""
TMP_TAG = ".hkmu-tmp-"
"""Temporary report folders are named ``.<out>.hkmu-tmp-<pid>-<random>`` next to the output."""


def check_report_dir(path: str | Path, argument: str, markers: tuple[str, ...] = REPORT_MARKERS) -> Path:
    """:func:`check_output_dir` for a report that replaces the folder: an existing folder must
    be empty or a previous report (it holds one of ``markers``: ``summary.json`` or ``report.html``)."""
    path = check_output_dir(path, argument)
    if path.is_dir() and any(path.iterdir()) and not any((path / m).is_file() for m in markers):
        raise UsageError(argument, f"{path}: exists and is not an hkmu report (it would be replaced); "
                                   "name a new or empty folder")
    return path


# ---------------------------------------------------------------------------------------
# atomic folders
# ---------------------------------------------------------------------------------------


@contextlib.contextmanager
def replaced_dir(out_dir: str | Path) -> Iterator[Path]:
    """A new temporary folder next to ``out_dir`` that replaces it when the block completes.

    The folder is ``.<name>.hkmu-tmp-<pid>-<random>``; temporary folders of earlier runs
    whose process is gone are removed first.  If the block raises (also ``KeyboardInterrupt``),
    the temporary folder is removed and ``out_dir`` is left as it was; a previous report at
    ``out_dir`` is removed only once the new one is in place.  Check ``out_dir`` first
    (:func:`check_report_dir`).
    """
    out_dir = Path(out_dir)
    _remove_stale_temporaries(out_dir)
    try:
        out_dir.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}{TMP_TAG}{os.getpid()}-", dir=out_dir.parent))
    except OSError as exc:
        raise HkmuError(str(out_dir), f"cannot write ({exc.strerror or exc})") from None
    try:
        os.chmod(tmp, 0o777 & ~_umask())
        yield tmp
        _replace_dir(tmp, out_dir)
    except BaseException:  # nothing half-written is left behind
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _replace_dir(new: Path, out_dir: Path) -> None:
    """Put the finished folder ``new`` at ``out_dir``; a previous report there is removed."""
    if not out_dir.exists():
        os.replace(new, out_dir)
        return
    old = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}{TMP_TAG}{os.getpid()}-old-", dir=out_dir.parent))
    os.replace(out_dir, old)  # onto the empty folder just made: no name of the user's is touched
    try:
        os.replace(new, out_dir)
    except BaseException:
        os.replace(old, out_dir)
        raise
    shutil.rmtree(old, ignore_errors=True)


def _remove_stale_temporaries(out_dir: Path) -> None:
    """Remove temporary folders of earlier runs for ``out_dir`` whose process is gone."""
    prefix = f".{out_dir.name}{TMP_TAG}"
    try:
        entries = list(out_dir.parent.iterdir())
    except OSError:
        return
    for p in entries:
        if not p.name.startswith(prefix) or not p.is_dir() or p.is_symlink():
            continue
        pid_text = p.name[len(prefix):].split("-", 1)[0]
        if pid_text.isdigit() and int(pid_text) != os.getpid() and not _process_alive(int(pid_text)):
            shutil.rmtree(p, ignore_errors=True)


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # exists, owned by someone else
        return True
    return True
