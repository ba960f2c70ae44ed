"""The benchmarks' baseline: an earlier commit of this repository, run beside the current code.

The baseline is the code at commit :data:`BASELINE_COMMIT` (or the one named by
``run_all.py --baseline COMMIT`` or the environment variable ``HKMU_BASELINE``).
:func:`baseline_src` checks that commit out once into a git worktree outside the repository
(``$TMPDIR/hkmu-baseline-<sha>``, reused by later runs) and returns its ``src`` folder.
:func:`measure` runs a function of a benchmark module in a fresh Python process whose
``PYTHONPATH`` is one ``src`` or the other, so that the same benchmark code times both;
:func:`alternate` runs the current code and the baseline in turns (current, baseline, current,
baseline, ...) and keeps each one's best times, because the speed of a shared machine drifts
over minutes.

A measured function takes JSON-able keyword arguments and ``out`` (an empty folder of its own,
for arrays to compare: ``np.save`` them there), and returns a JSON-able dict whose ``"times"``
maps names to seconds.  It should import ``hkmu`` inside its body: the benchmark module is also
imported by the parent process, which needs no ``hkmu``.

Run as a script, this module is that child process:
``python benchmarks/_worktree.py MODULE:FUNCTION ARGS.json RESULT.json``.
"""

from __future__ import annotations

import fcntl
import importlib
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

BENCHMARKS = Path(__file__).resolve().parent
REPO = BENCHMARKS.parent
CURRENT_SRC = REPO / "src"
"""The current code: the repository's working tree, uncommitted changes included."""

BASELINE_COMMIT = "e14a7f6c152999ca3ddd691430985edd71d65942"
"""The default baseline: commit e14a7f6 ("screws: one home for the exponentials'
coefficients"), the last commit before the head was made generic.  Its public API for what the
benchmarks time (``hkmu.model.errors.ErrorModel``, ``hkmu.statistics.accuracy``, ``hkmu.statistics.identification``,
``hkmu.statistics.compensation``, ``hkmu reproduce``) is today's, so the same code runs on both."""

ENV_BASELINE = "HKMU_BASELINE"
"""Environment variable naming another baseline commit (any name git understands)."""

ENV_CACHE = "HKMU_BASELINE_CACHE"
"""Environment variable naming the folder of the worktrees (default: the temporary folder)."""


def _git(*args: str, cwd: Path = REPO) -> str:
    done = subprocess.run(["git", "-C", str(cwd), *args], capture_output=True, text=True)
    if done.returncode:
        raise RuntimeError(f"git {' '.join(args)} (in {cwd}) failed: {done.stderr.strip()}")
    return done.stdout.strip()


def baseline_commit() -> str:
    """The baseline commit's full sha: ``$HKMU_BASELINE`` if set, else :data:`BASELINE_COMMIT`."""
    return resolve(os.environ.get(ENV_BASELINE) or BASELINE_COMMIT)


def resolve(commit: str) -> str:
    """The full sha of ``commit`` (a sha, a tag, a branch, ``HEAD~3``...)."""
    try:
        return _git("rev-parse", "--verify", "--quiet", f"{commit}^{{commit}}")
    except RuntimeError:
        raise RuntimeError(f"{commit!r} is no commit of {REPO}") from None


def describe(commit: str | None = None, width: int = 100) -> str:
    """``<short sha> (<date>) <subject>`` of the baseline commit (or of ``commit``), cut to
    ``width`` characters, for headers."""
    text = _git("log", "-1", "--format=%h (%cd) %s", "--date=format:%Y-%m-%d %H:%M",
                resolve(commit) if commit else baseline_commit())
    return text if len(text) <= width else text[:width - 3] + "..."


def add_arguments(ap, rounds: int | None) -> None:
    """The options ``--rounds N`` (default ``rounds``) and ``--baseline COMMIT`` of a benchmark's
    command line (``argparse``); :func:`use_options` applies the second."""
    ap.add_argument("--rounds", type=int, default=rounds,
                    help="processes per implementation, alternated (default "
                         + (f"{rounds})" if rounds else "each benchmark's own)"))
    ap.add_argument("--baseline", metavar="COMMIT",
                    help=f"the baseline commit (default ${ENV_BASELINE}, else {BASELINE_COMMIT[:7]})")


def use_options(opts) -> str:
    """Make ``opts.baseline`` (if given) the baseline of this process and its children; returns
    :func:`describe` of the baseline."""
    if getattr(opts, "baseline", None):
        os.environ[ENV_BASELINE] = resolve(opts.baseline)
    return describe()


def worktree_path(commit: str) -> Path:
    """Where the worktree of ``commit`` (a full sha) lives: ``<cache>/hkmu-baseline-<sha>``."""
    cache = Path(os.environ.get(ENV_CACHE) or tempfile.gettempdir())
    return cache / f"hkmu-baseline-{commit}"


def baseline_src(commit: str | None = None) -> Path:
    """The ``src`` folder of a worktree of ``commit`` (default :func:`baseline_commit`).

    The worktree is created with ``git worktree add --detach`` the first time and reused after
    (a lock keeps concurrent runs from creating it twice).  A folder at that place that is not
    a clean checkout of the commit is an error, not something to overwrite.
    """
    sha = resolve(commit) if commit else baseline_commit()
    path = worktree_path(sha)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.parent / f".hkmu-baseline-{sha}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not path.exists():
            # --force: the worktree may still be registered from a folder since deleted (a cleaned $TMPDIR)
            _git("worktree", "add", "--force", "--detach", str(path), sha)
        if not (path / ".git").is_file() or _git("rev-parse", "HEAD", cwd=path) != sha:
            raise RuntimeError(f"{path} is not a worktree of {sha}: remove it (git worktree remove --force {path})")
        if status := _git("status", "--porcelain", "--untracked-files=no", cwd=path):
            raise RuntimeError(f"the baseline worktree {path} has changes ({status.splitlines()[0]} ...): "
                               f"remove it (git worktree remove --force {path}) to recreate it")
    return path / "src"


def measure(src: Path, target: str, kwargs: dict | None = None, out: Path | None = None,
            timeout: float | None = None) -> dict:
    """Run ``target`` (``"module:function"``, a module of ``benchmarks/``) in a new Python process
    with ``PYTHONPATH=src``, with ``kwargs`` (and ``out``), and return what it returned.

    ``result["times"]["process wall"]`` is the wall time of the whole process (start-up and
    imports included).  The child's stderr is passed on to this process's stderr (and its
    stdout too if it fails).
    """
    with tempfile.TemporaryDirectory(prefix="hkmu-bench-") as tmp:
        args, result = Path(tmp) / "args.json", Path(tmp) / "result.json"
        args.write_text(json.dumps({**(kwargs or {}), **({"out": str(out)} if out is not None else {})}))
        env = {**os.environ, "PYTHONPATH": str(src)}  # replaced, not extended: only this hkmu
        t0 = time.perf_counter()
        done = subprocess.run([sys.executable, str(Path(__file__).resolve()), target, str(args), str(result)],
                              cwd=tmp, env=env, capture_output=True, text=True, timeout=timeout)
        wall = time.perf_counter() - t0
        for text in ((done.stdout, done.stderr) if done.returncode else (done.stderr,)):
            if text.strip():
                print(text.rstrip(), file=sys.stderr)
        if done.returncode:
            raise RuntimeError(f"{target} with PYTHONPATH={src} ended with exit code {done.returncode} "
                               "(its output above)")
        data = json.loads(result.read_text())
    data.setdefault("times", {})["process wall"] = wall
    return data


@dataclass
class Side:
    """One side of :func:`alternate`: the best time of each name over the rounds, every round's
    result, and the ``out`` folder each round had."""

    name: str
    src: Path
    times: dict[str, float] = field(default_factory=dict)
    results: list[dict] = field(default_factory=list)
    outs: list[Path] = field(default_factory=list)

    def add(self, result: dict, out: Path) -> None:
        for key, seconds in result.get("times", {}).items():
            self.times[key] = min(self.times.get(key, float("inf")), seconds)
        self.results.append(result)
        self.outs.append(out)

    @property
    def result(self) -> dict:
        """The first round's result (its numbers; the times are in :attr:`times`)."""
        return self.results[0]


def alternate(target: str, kwargs: dict | None, rounds: int, out: Path, baseline: str | None = None,
              timeout: float | None = None) -> tuple[Side, Side]:
    """``target`` on the current code and on the baseline (default :func:`baseline_commit`), in
    turns: current, baseline, current, baseline ... ``rounds`` times each.

    Each run gets a new empty folder ``out/<side>-<round>`` as ``out``.  Returns the two
    :class:`Side` objects, current first; their ``times`` are the best of the rounds.
    """
    sides = (Side("current", CURRENT_SRC), Side("baseline", baseline_src(baseline)))
    for k in range(rounds):
        for side in sides:
            folder = out / f"{side.name}-{k}"
            folder.mkdir(parents=True)
            print(f"    {target} ({side.name}, round {k + 1} of {rounds})", file=sys.stderr, flush=True)
            side.add(measure(side.src, target, kwargs, folder, timeout), folder)
    return sides


def plain(x):
    """``x`` with NumPy arrays and scalars, tuples and sets made JSON's lists and numbers."""
    if isinstance(x, dict):
        return {str(k): plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [plain(v) for v in x]
    if isinstance(x, (set, frozenset)):
        return sorted(plain(v) for v in x)
    if hasattr(x, "tolist"):  # NumPy arrays and scalars
        return plain(x.tolist())
    return x


def rounds_note(rounds: int) -> str:
    """How :func:`alternate` ran, for a row's note."""
    return "one process each" if rounds == 1 else f"best of {rounds} processes each, alternated"


def _child(argv: list[str]) -> int:
    """The child process of :func:`measure`."""
    target, args, result = argv
    module_name, function = target.split(":")
    import hkmu

    expected = Path(os.environ["PYTHONPATH"]).resolve()
    if not Path(hkmu.__file__).resolve().is_relative_to(expected):
        raise RuntimeError(f"hkmu imported from {hkmu.__file__}, not from PYTHONPATH={expected}")
    func = getattr(importlib.import_module(module_name), function)
    data = func(**json.loads(Path(args).read_text()))
    Path(result).write_text(json.dumps(plain(data)))
    return 0


LEGACY = {"calibration.fit": "calibration", "calibration.study": "calibration_study", "cli.app": "cli"}
"""Modules whose name in the flat layout of earlier commits is not the last part of their path."""


def hkmu_module(path: str):
    """The module ``hkmu.<path>`` of the code this process runs (``"statistics.accuracy"``), or for a
    baseline of the flat layout (before the sub-packages) ``hkmu.<last part>``: the measured functions
    import through it, so that one benchmark times both layouts."""
    import importlib

    try:
        return importlib.import_module(f"hkmu.{path}")
    except ModuleNotFoundError:
        return importlib.import_module(f"hkmu.{LEGACY.get(path, path.rsplit('.', 1)[-1])}")


if __name__ == "__main__":
    sys.exit(_child(sys.argv[1:]))
