"""What every command shares: limits of the arguments, consoles, progress, parsing and JSON output.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import sys
from pathlib import Path

import numpy as np

from hkmu.core.exceptions import HkmuError, UsageError
from hkmu.core.files import (
    check_output_file,
    json_text,
)
from hkmu.core.limits import MAX_COORDINATE_M

EXIT_USAGE = 2
EXIT_INTERRUPTED = 130
"""Exit code after Ctrl-C (128 + SIGINT); :data:`EXIT_TERMINATED` after SIGTERM."""
EXIT_TERMINATED = 143
"""Exit code after SIGTERM (128 + SIGTERM)."""

MAX_GRID = 101
"""``accuracy --grid``: 3 planes x 101^2 poses; exact statistics take ~10 s and 0.8 GB."""
MAX_COMPENSATION_GRID = 61
"""``compensate --grid``: four residual maps per pose; exact at 61 takes ~30 s and 2 GB."""
MAX_MC_WORK = 10_000_000_000
"""Largest poses x samples of one Monte Carlo run (~4 minutes on 2 cores)."""
MAX_POSES = 500
"""``validate --poses``: ~25 s and 2 GB."""
MAX_CHUNK = 1024
"""``accuracy --chunk``: poses per product, each chunk holds chunk x 4096 x 6 doubles (200 MB at 1024)."""
MAX_STEP_DEG = 30.0
MAX_STEP_M = 0.6
"""``workspace --step-deg`` / ``--step-m`` upper bounds; the scan is bounded in poses (too fine a grid)."""
MAX_SEED = 2**63 - 1


# ---------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------


def _stderr_console():
    from rich.console import Console

    return Console(stderr=True)


def _stdout_console():
    from rich.console import Console

    return Console()


@contextlib.contextmanager
def progress_bar(description: str, enabled: bool = True):
    """Context manager yielding a callback ``update(done, total)`` drawing a bar on stderr (only on a
    terminal: piped or redirected, stderr gets nothing but the messages)."""
    if not enabled or not sys.stderr.isatty():
        yield lambda done, total: None
        return
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(TextColumn("[bold]{task.description}"), BarColumn(), TextColumn("{task.percentage:>3.0f}%"),
                  TimeElapsedColumn(), console=_stderr_console(), transient=True) as prog:
        task = prog.add_task(description, total=None)

        def update(done, total):
            prog.update(task, completed=done, total=total)

        yield update


def parse_pose(text: str) -> np.ndarray:
    """``"psi,theta,x,y,z"`` (deg, deg, m, m, m) -> array (5,) in rad, rad, m, m, m."""
    shown = repr(text) if len(text) <= 80 else repr(text[:75]) + "..."
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 5:
        raise UsageError("--pose", f"expected 5 comma-separated numbers psi,theta,x,y,z (deg, deg, m, m, m), "
                                   f"got {shown}")
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        raise UsageError("--pose", f"not a number in {shown} (expected psi,theta,x,y,z)") from None
    if not all(math.isfinite(v) for v in vals):
        raise UsageError("--pose", f"values must be finite, got {shown}")
    if abs(vals[0]) >= 90 or abs(vals[1]) >= 90:
        raise UsageError("--pose", f"|psi| and |theta| must be below 90 deg, got psi={vals[0]:g}, theta={vals[1]:g}")
    return np.array([math.radians(vals[0]), math.radians(vals[1]), vals[2], vals[3], vals[4]])


def check_range(value, argument: str, low, high, unit: str = "", hint: str = ""):
    """``value`` if ``low <= value <= high`` (NaN is refused), else a :class:`UsageError` naming ``argument``."""
    if not low <= value <= high:
        u = f" {unit}" if unit else ""
        raise UsageError(argument, f"must be in [{_num(low)}, {_num(high)}]{u}, got {_num(value)}"
                         + (f" ({hint})" if hint else ""))
    return value


def _num(v) -> str:
    """An argument's value for a message: integers with thousands separators, floats short."""
    return f"{v:,}" if isinstance(v, int) else f"{v:,g}"


def _check_mc_work(n_poses: int, samples: int, what: str) -> None:
    if n_poses * samples > MAX_MC_WORK:
        raise UsageError("--samples", f"{samples:,} samples x {n_poses:,} poses ({what}) exceed {MAX_MC_WORK:.0e} "
                                      "(minutes on 2 cores); use fewer samples, a smaller --grid or --method exact")


def _tool_offset(value):
    if value is not None:
        check_range(value, "--tool-offset", 0.0, MAX_COORDINATE_M, "m")
    return value


@contextlib.contextmanager
def singular_as_error(source: str, what: str):
    """Turn a ``LinAlgError`` of a singular pose inside the block into one line naming ``source``.

    The root cause is a pose where ``J_e`` is not invertible; the line never carries numpy's
    text.  Used around the batched studies, which have no per-pose result for it.
    """
    try:
        yield
    except np.linalg.LinAlgError:
        raise HkmuError(source, what, "contains a pose where J_e is singular (not invertible) or not finite; "
                                      "no error map exists there (change the grid or the machine)") from None


def condition_at(machine, ik) -> float | None:
    """Condition number of ``J_e`` at an IK result (one pose): ``inf`` where ``J_e`` is singular,
    ``None`` where it cannot be evaluated (a link cannot close, or the pose is far outside)."""
    from hkmu.model.errors import ErrorModel

    if not np.all(np.isfinite(ik.d)):
        return None
    with np.errstate(all="ignore"):  # far outside the workspace the geometry overflows: handled below
        try:
            emap = ErrorModel(machine).from_state(ik)
        except np.linalg.LinAlgError:  # J_e exactly singular
            return math.inf
        if not np.all(np.isfinite(emap.Je)):
            return None
        try:
            cond = float(emap.condition)
        except np.linalg.LinAlgError:
            return None
    return cond if math.isfinite(cond) else math.inf


def _m(text) -> str:
    """User text (a machine name, a path) for a rich console: its brackets are not markup."""
    from rich.markup import escape

    return escape(str(text))


def _print_json(obj) -> None:
    """One JSON document on stdout; NaN and infinities (undefined values) become ``null``
    (:func:`hkmu.core.files.json_text`)."""
    sys.stdout.write(json_text(obj))


def _finite_or_none(x):
    x = float(x)
    return x if math.isfinite(x) else None


def _out_dir(path: str | None, default: str) -> Path:
    return Path(path) if path else Path(default)


# ---------------------------------------------------------------------------------------
# commands
# ---------------------------------------------------------------------------------------


SINGULAR_CONDITION = 1e3
"""Condition number of J_e above which a pose is reported as near a singularity."""


def _seed(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer in [0, 2^63), got {text[:40]!r}") from None
    if not 0 <= v <= MAX_SEED:
        raise argparse.ArgumentTypeError(f"must be an integer in [0, 2^63), got {v:.3g}")
    return v


# ---- shared by the built-machine and calibration commands


def parse_numbers(option: str, text: str, count: int | None = None, what: str = "") -> list[float]:
    """``"a,b,c"`` -> floats, all finite (``count`` of them when given)."""
    parts = [p.strip() for p in str(text).split(",")]
    expected = f"{count} comma-separated numbers" if count else "comma-separated numbers"
    expected += f" {what}" if what else ""
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        raise UsageError(option, f"expected {expected}, got {text!r}") from None
    if count is not None and len(vals) != count:
        raise UsageError(option, f"expected {expected}, got {text!r}")
    if not all(math.isfinite(v) for v in vals):
        raise UsageError(option, f"values must be finite, got {text!r}")
    return vals


def pivot_points(texts) -> list:
    """The ``--pivot`` options as points (default the worktable origin), each within
    ``MAX_COORDINATE_M`` of it."""
    pivots = [parse_numbers("--pivot", p, 3, "x,y,z (m)") for p in (texts or ["0,0,0"])]
    for p in pivots:
        if max(abs(v) for v in p) > MAX_COORDINATE_M:
            raise UsageError("--pivot", f"coordinates must be within {MAX_COORDINATE_M:g} m, got "
                                        f"{','.join(f'{v:g}' for v in p)}")
    return pivots


def load_machine(path=None):
    """:func:`hkmu.geometry.machine_file.load_machine`, imported when a command needs it (the parser starts fast)."""
    from hkmu.geometry.machine_file import load_machine as load

    return load(path)


def check_cl_sense(source: str, machine, cam_axis, field=lambda k: f"row {k + 1}: i,j,k") -> None:
    """Refuse CL axes ``(i, j, k)`` (N, 3) that point towards the workpiece: CL data gives the tool axis from
    the tip towards the spindle (CAM's sense), opposite to the spindle axis of the machine file."""
    from hkmu.core.exceptions import DataFileError

    cam = np.asarray(cam_axis, float).reshape(-1, 3)
    wrong = np.flatnonzero(cam @ np.asarray(machine.spindle_axis, float) > 0)
    if wrong.size:
        k = int(wrong[0])
        up = ", ".join(f"{-v + 0.0:g}" for v in machine.spindle_axis)
        raise DataFileError(source, field(k), f"the tool axis ({', '.join(f'{v:.4g}' for v in cam[k])}) points "
                                              f"towards the workpiece; CL data gives it from the tool tip towards the "
                                              f"spindle (CAM's sense): ({up}) for the tool at home")


def add_engine_options(p, what: str, default: str | None = "local") -> None:
    """``--engine local|dask``, ``--scheduler``, ``--workers`` (``what``: the work the engine runs)."""
    p.add_argument("--engine", choices=("local", "dask"), default=default,
                   help=f"where {what} runs: local (this process) or dask (a dask.distributed cluster; "
                        "pip install '.[dask]'); the results are the same bit for bit")
    p.add_argument("--scheduler", default=None, help="dask engine: address of a running dask.distributed scheduler")
    p.add_argument("--workers", type=int, default=None,
                   help="dask engine without --scheduler: LocalCluster workers started for the run (default 2)")


@contextlib.contextmanager
def engine_mapper(args):
    """The ``map`` of ``--engine`` for as long as the command runs (``None`` for the local engine)."""
    if getattr(args, "engine", None) in (None, "local"):
        yield None
        return
    from hkmu.design.runs import engine_map

    if args.workers is not None:
        check_range(args.workers, "--workers", 1, 64)
    with engine_map("dask", scheduler=args.scheduler, workers=args.workers,
                    say=lambda text: print(f"hkmu: {text}", file=sys.stderr)) as mapper:
        yield mapper


def say_if_nominal(built, consequence: str = "") -> None:
    """One line on stderr when a built machine has no actual errors (its results are the nominal machine's)."""
    if built.is_nominal:
        print(f"hkmu: note: {built.machine.name} has no [actual_errors]: it is the nominal machine"
              + (f"; {consequence}" if consequence else "")
              + " (draw a built one with hkmu draw, or calibrate one with hkmu calibrate)", file=sys.stderr)


def _machine_file(args) -> Path:
    from hkmu.geometry.machine_file import machine_path

    return machine_path(args.machine)[0]


def _check_out(out: str, inputs: list) -> Path:
    """The output file, refused before any work when it cannot be written
    (:func:`hkmu.core.files.check_output_file`) or is one of the command's input files."""
    p = check_output_file(out, "--out")
    for src in inputs:
        if src is not None and p.exists() and Path(src).exists() and p.resolve() == Path(src).resolve():
            raise UsageError("--out", f"{out}: is an input file of this command; write to another file")
    return p


def _console():
    from rich.console import Console

    return Console()


def _progress(args, text):
    from hkmu.cli.common import progress_bar

    return progress_bar(text, enabled=not getattr(args, "quiet", False))


def measurement_geometry(args) -> tuple[list[float], list]:
    """``--offsets`` (targets along the spindle axis, m) and ``--pivot`` (ballbar pivots) of
    ``simulate`` and ``calibrate plan``, checked against ``--measure`` and each other."""
    if args.measure == "pose" and (args.offsets is not None or args.pivot):
        raise UsageError("--offsets" if args.offsets is not None else "--pivot",
                         "pose measurements have no targets or pivots (point and distance have)")
    if args.measure == "point" and args.pivot:
        raise UsageError("--pivot", "only distance (ballbar) measurements have a pivot")
    offsets = parse_numbers("--offsets", args.offsets if args.offsets is not None else "0,0.1",
                            what="offsets along the spindle axis (m)")
    if any(v < 0 for v in offsets):
        raise UsageError("--offsets", f"offsets along the spindle axis towards the workpiece must be >= 0 m, "
                                      f"got {args.offsets}")
    if any(v > MAX_COORDINATE_M for v in offsets):
        raise UsageError("--offsets", f"offsets must be at most {MAX_COORDINATE_M:g} m, got {args.offsets}")
    if len(set(offsets)) != len(offsets):
        raise UsageError("--offsets", f"repeated offset in {args.offsets}")
    return offsets, pivot_points(args.pivot)
