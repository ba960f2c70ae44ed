"""Property: a mutated machine file never crashes hkmu (issue 9).

Every mutation of the shipped machine file (``fuzz_campaign.MUTATIONS``: deleted keys, changed
types, non-finite / huge / negative numbers, swapped ranges, wrong vector lengths, unknown
letters, duplicate names, unicode and control characters, empty error lists, tolerances,
truncation, byte flips, deep nesting, ...) goes through ``load_machine``, ``hkmu info``,
``hkmu ik`` and, when the file loads, a small ``hkmu accuracy --method exact --grid 3``.  Each
run ends in exit 0 or in exactly one ``hkmu: error: <file>: ...`` line with exit 2: no
traceback, no warning, no multi-line message.  ``tests/fuzz_campaign.py`` runs the same
mutations on thousands of files by hand.
"""

import random
import tempfile
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fuzz_campaign import MUTATIONS, POSES, check_load, classify, mutate, run_case, run_cli

EXAMPLES = 80
"""Mutated files per test run (3-6 s on the shared 2-core machine); every kind also goes through every
command once in ``test_every_mutation_kind_once_and_figures_of_an_odd_machine``."""


def _problems(runs, path):
    return {name: (classify(run, path), run["exception"] or run["stderr"][-300:]) for name, run in runs.items()
            if classify(run, path)}


@settings(max_examples=EXAMPLES, deadline=None, derandomize=True)
@given(kind=st.sampled_from(MUTATIONS), rnd=st.randoms(use_true_random=False), pose=st.sampled_from(POSES))
def check_mutated_machine_file(root: Path, kind, rnd, pose):
    """One mutated file through every command (the property; ``root``: where its folders go)."""
    work = Path(tempfile.mkdtemp(prefix="fuzz", dir=root))
    path = work / "machine.toml"
    path.write_bytes(mutate(kind, rnd))
    runs = run_case(str(path), str(work / "out"), pose, accuracy=True, plots=False)
    assert not _problems(runs, str(path))
    for run in runs.values():
        assert run["code"] in (0, 2)
        if run["code"] == 2:
            assert run["stderr"].startswith(f"hkmu: error: {path}: ") and run["stderr"].count("\n") == 1
    assert runs["load"]["loaded"] == (runs["info"]["code"] == 0)  # info fails exactly when loading fails


def mutated_machine_files_job(out: Path) -> int:
    """The hypothesis search of :func:`check_mutated_machine_file`, a background job (it runs where a
    core is free); a falsifying example raises, with hypothesis' report, in the test that reads it."""
    check_mutated_machine_file(root=Path(out))
    return 0


@pytest.mark.background("fuzz_machine_files", "test_fuzz:mutated_machine_files_job")
def test_mutated_machine_file_ends_in_exit_0_or_one_error_line(job):
    assert job.run() == (0, "", "")


def every_mutation_kind_job(out: Path) -> int:
    """Each kind once through every command (accuracy when the file loads); then accuracy with its
    figures on a perturbed machine that loads.  A background job: a problem raises, with the kind,
    in the test that reads it."""
    for k, kind in enumerate(MUTATIONS):
        path = out / f"m{k}.toml"
        path.write_bytes(mutate(kind, random.Random(k)))
        runs = run_case(str(path), str(out / "out"), POSES[k % len(POSES)], accuracy=True, plots=False)
        assert not _problems(runs, str(path)), kind
    seeds = (s for s in range(50) if check_load(_write(out / "p.toml", mutate("perturb", random.Random(s))))
             ["loaded"])
    path = str(out / "p.toml")
    _write(path, mutate("perturb", random.Random(next(seeds))))
    runs = run_case(path, str(out / "out"), POSES[0], accuracy=True, plots=True)
    assert "accuracy" in runs and not _problems(runs, path)
    return 0


@pytest.mark.background("fuzz_every_kind", "test_fuzz:every_mutation_kind_job")
def test_every_mutation_kind_once_and_figures_of_an_odd_machine(job):
    assert job.run() == (0, "", "")


def _write(path, data: bytes) -> str:
    with open(path, "wb") as f:
        f.write(data)
    return str(path)


def test_mutations_are_what_they_say(tmp_path):
    """The mutation library itself: the textual kinds change bytes, the shipped file loads."""
    from fuzz_campaign import reference_text

    ref = reference_text().encode()
    assert mutate("truncate", random.Random(1)) != ref
    assert len(mutate("big", random.Random(3))) > len(ref)
    path = tmp_path / "ref.toml"
    path.write_bytes(ref)
    assert check_load(str(path))["loaded"]
    assert run_cli(["info", str(path)])["code"] == 0
