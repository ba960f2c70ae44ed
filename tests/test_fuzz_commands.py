"""Property: the commands of built machines, calibration and tolerance design never crash on bad input.

Mutated ``[actual_errors]`` tables go through ``info`` and ``fk``; mutated measurement,
commands and targets CSVs through ``calibrate``, ``fk``, ``simulate`` and ``correct``; hostile
option values through every new command.  Each run ends in exit 0 or in exactly one
``hkmu: error:`` line with exit 2 (the classification of ``tests/fuzz_campaign.py``): no
traceback, no warning, no multi-line message, and an error line names the file or the argument.
"""

import random
import tempfile
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fuzz_campaign import classify, run_cli

NASTY = ["nan", "inf", "-inf", "1e400", "-1e308", "", " ", "x", "0x10", "1,2", "'", '"', "\u00e9", "\x00", "\x1b[31m",
         "9" * 400, "-0", "1e-400", "true", "[]", "{}", "\n"]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    return write_inputs(tmp_path_factory.mktemp("cmds"))


def write_inputs(d: Path) -> Path:
    """A drawn machine, its simulated measurements, targets and commands in ``d``."""
    assert run_cli(["draw", "--seed", "2", "--out", str(d / "built.toml")])["code"] == 0
    assert run_cli(["simulate", str(d / "built.toml"), "--random", "6", "--measure", "point", "--offsets", "0,0.1",
                    "--noise-um", "5", "--seed", "1", "--out", str(d / "m.csv")])["code"] == 0
    (d / "t.csv").write_text("psi_deg,theta_deg,x_m,y_m,z_m\n10,20,0.05,0.07,0.26\n0,0,0,0,0.25\n")
    (d / "c.csv").write_text("d1_m,d2_m,d3_m,d4_m,d5_m\n0.2,0.2,0.2,0,0\n0.25,0.2,0.22,0.01,-0.02\n")
    return d


def _assert_clean(run, source):
    assert run["code"] in (0, 2), run
    problems = classify(run, source)
    assert not problems, (problems, run["exception"] or run["stderr"][-400:])


def _mutate_text(text: str, rnd: random.Random) -> str:
    lines = text.split("\n")
    data = [k for k, ln in enumerate(lines) if ln and not ln.startswith("#")]
    kind = rnd.choice(["cell", "cell", "header", "drop_column", "dup_column", "truncate", "bytes", "extra_cells"])
    if kind == "truncate":
        return text[:rnd.randrange(len(text))]
    if kind == "bytes":
        b = bytearray(text.encode())
        for _ in range(rnd.randint(1, 4)):
            b[rnd.randrange(len(b))] = rnd.randrange(256)
        return b.decode("utf-8", "replace")
    head = data[0]
    cols = lines[head].split(",")
    if kind in ("header", "drop_column", "dup_column"):
        j = rnd.randrange(len(cols))
        if kind == "header":
            cols[j] = rnd.choice(NASTY + ["d1_m", "x_m", "offset_m", "rx_rad", "distance_m", "i", "psi_deg"])
        elif kind == "drop_column":
            cols.pop(j)
        else:
            cols.append(cols[j])
        lines[head] = ",".join(cols)
        return "\n".join(lines)
    row = rnd.choice(data[1:]) if len(data) > 1 else head
    cells = lines[row].split(",")
    if kind == "extra_cells":
        cells += [rnd.choice(NASTY)]
    else:
        cells[rnd.randrange(len(cells))] = rnd.choice(NASTY)
    lines[row] = ",".join(cells)
    return "\n".join(lines)


@settings(max_examples=40, deadline=None, derandomize=True)
@given(rnd=st.randoms(use_true_random=False), which=st.sampled_from(["commands", "targets", "measurements"]))
def check_mutated_csv_input(files: Path, rnd, which):
    """One mutated input CSV through the commands that read it (the property; ``files``: the
    inputs of :func:`write_inputs`, where each example's folder goes too)."""
    d = Path(tempfile.mkdtemp(prefix="csv", dir=files))
    src = {"commands": "c.csv", "targets": "t.csv", "measurements": "m.csv"}[which]
    bad = d / "bad.csv"
    bad.write_text(_mutate_text((files / src).read_text(), rnd), encoding="utf-8", errors="surrogateescape")
    built = str(files / "built.toml")
    if which == "commands":
        runs = [run_cli(["fk", built, "--commands", str(bad), "--quiet"]),
                run_cli(["simulate", built, "--commands", str(bad), "--measure", "pose", "--noise-um", "5",
                         "--noise-deg", "0.001", "--out", str(d / "o.csv"), "--quiet"])]
    elif which == "targets":
        runs = [run_cli(["correct", built, "--targets", str(bad), "--out", str(d / "o.csv"), "--quiet"])]
    else:
        runs = [run_cli(["calibrate", built, "--measurements", str(bad), "--out", str(d / "o.toml"), "--quiet"])]
    for run in runs:
        _assert_clean(run, str(bad))


def mutated_csv_inputs_job(out: Path) -> int:
    """The hypothesis search of :func:`check_mutated_csv_input`, a background job; a falsifying
    example raises, with hypothesis' report, in the test that reads it."""
    check_mutated_csv_input(files=write_inputs(Path(out)))
    return 0


@pytest.mark.background("fuzz_csv_inputs", "test_fuzz_commands:mutated_csv_inputs_job")
def test_mutated_csv_inputs(job):
    assert job.run() == (0, "", "")


ACTUAL_VALUES = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**30, 10**30),
                          st.text(max_size=5), st.booleans(), st.lists(st.floats(), max_size=2))


@settings(max_examples=40, deadline=None)
@given(name=st.one_of(st.sampled_from(["dx_1_1", "dpsi_3_1", "dw_4_2", "dz_4_3", "dx_9_1", "dw_1_2"]),
                      st.text(min_size=1, max_size=8)),
       value=ACTUAL_VALUES, closure=st.sampled_from(["paper", "lstsq", "PAPER", "", "x"]),
       extra=st.sampled_from(["", "std = { dx_1_1 = -1.0 }", "note = 3", "colour = 'red'", "values = 5",
                              "std = { dx_1_1 = 1e-7 }"]))
def test_mutated_actual_errors(tmp_path_factory, name, value, closure, extra):
    from hkmu.geometry.machine_file import reference_machine_path

    d = tmp_path_factory.mktemp("built")
    path = d / "m.toml"
    val = repr(value).lower() if isinstance(value, bool) else (f'"{value}"' if isinstance(value, str) else
                                                                repr(value).replace("inf", "inf").replace("nan", "nan"))
    key = name if name.isidentifier() else f'"{name}"'.replace("\\", "\\\\")
    table = f'\n[actual_errors]\nclosure = "{closure}"\n{extra}\n[actual_errors.values]\n{key} = {val}\n'
    path.write_text(reference_machine_path().read_text() + table, encoding="utf-8", errors="surrogateescape")
    for argv in (["info", str(path)], ["fk", str(path), "--d", "0.2,0.2,0.2,0,0", "--quiet"]):
        _assert_clean(run_cli(argv), str(path))


HOSTILE = [
    ["calibrate", "plan", "--n", "-1", "--measure", "point", "--out", "{d}/p.csv"],
    ["calibrate", "plan", "--n", "5", "--measure", "point", "--candidates", "1000000000", "--out", "{d}/p.csv"],
    ["calibrate", "plan", "--n", "5", "--measure", "distance", "--pivot", "1,2", "--out", "{d}/p.csv"],
    ["calibrate", "plan", "--n", "5", "--measure", "point", "--offsets", "a,b", "--out", "{d}/p.csv"],
    ["calibrate", "plan", "--n", "5", "--measure", "point", "--noise-um", "nan", "--out", "{d}/p.csv"],
    ["calibrate", "--measurements", "{m}", "--holdout", "2", "--out", "{d}/c.toml"],
    ["calibrate", "--measurements", "{m}", "--sigma-um", "-3", "--out", "{d}/c.toml"],
    ["calibrate", "--measurements", "{m}", "--out", "{m}"],
    ["calibrate", "--measurements", "{d}", "--out", "{d}/c.toml"],
    ["calibrate", "study", "--machines", "0", "--quick", "--out", "{d}/s"],
    ["calibrate", "study", "--quick", "--out", "{m}"],
    ["calibrate", "study", "--quick", "--processes", "-1", "--out", "{d}/s"],
    ["calibrate", "study", "--quick", "--processes", "two", "--out", "{d}/s"],
    ["calibrate", "--n", "5", "--measurements", "{m}", "--out", "{d}/c.toml"],
    ["fk", "--d", "1e300,0,0,0,0"],
    ["fk", "--d", "0.2,0.2,0.2,0"],
    ["fk", "--d", "0.2,0.2,0.2,0,0", "--offset", "-1"],
    ["simulate", "--random", "-4", "--measure", "point", "--out", "{d}/s.csv"],
    ["simulate", "--random", "3", "--measure", "point", "--noise-um", "inf", "--out", "{d}/s.csv"],
    ["simulate", "--random", "3", "--measure", "distance", "--pivot", "x,y,z", "--out", "{d}/s.csv"],
    ["simulate", "--random", "3", "--measure", "point", "--offsets", "0,1e308", "--out", "{d}/s.csv"],
    ["simulate", "--random", "3", "--measure", "distance", "--pivot", "1e308,0,0", "--out", "{d}/s.csv"],
    ["calibrate", "plan", "--n", "3", "--measure", "distance", "--pivot", "0,0,1e300", "--out", "{d}/p.csv"],
    ["correct", "--targets", "{d}/nothing.csv", "--out", "{d}/o.csv"],
    ["draw", "--seed", "-1", "--out", "{d}/b.toml"],
    ["draw", "--seed", "1", "--out", "{d}"],
    ["tolerances", "--spec-um", "nan", "--out", "{d}/a.toml"],
    ["tolerances", "--spec-um", "20", "--spec-deg", "-1", "--out", "{d}/a.toml"],
    ["tolerances", "--sensitivity", "--grid", "1000"],
    ["tolerances", "--fit-paper", "--groups", "limb"],
]


@pytest.mark.parametrize("argv", HOSTILE, ids=lambda a: " ".join(a[:4]))
def test_hostile_arguments_give_one_line(files, tmp_path, argv):
    args = [a.format(d=tmp_path, m=files / "m.csv") for a in argv]
    run = run_cli(args + ["--quiet"] if args[0] != "tolerances" else args + ["--quiet", "--no-plot"])
    _assert_clean(run, None)
    assert run["code"] == 2 and run["stdout"] == ""
    assert (files / "m.csv").stat().st_size > 0  # an input named as output is never overwritten
