"""``hkmu calibrate``, ``calibrate plan``, ``calibrate study``: contracts, the whole loop, bad input."""

import csv
import itertools
import json
import re

import numpy as np
import pytest

from hkmu.calibration.built import MAX_TOLERANCE_MULTIPLE
from hkmu.cli.app import main
from hkmu.cli.calibrate import LINEAR_REFUSAL

CALIBRATE_KEYS = {"identified", "rank", "base_groups", "condition_number", "observability", "correlations",
                  "residual_rms_m", "iterations", "converged", "outliers", "frame", "predicted_rms_m",
                  "holdout_rms_m"}


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def loop(tmp_path_factory):
    """draw -> plan -> simulate: a built machine and its measurements (small sizes)."""
    d = tmp_path_factory.mktemp("loop")
    assert main(["draw", "--seed", "3", "--out", str(d / "built.toml")]) == 0
    assert main(["calibrate", "plan", "--n", "30", "--measure", "point", "--candidates", "300", "--out",
                 str(d / "plan.csv"), "--quiet"]) == 0
    assert main(["simulate", str(d / "built.toml"), "--commands", str(d / "plan.csv"), "--measure", "point",
                 "--offsets", "0,0.1", "--noise-um", "5", "--seed", "4", "--out", str(d / "m.csv")]) == 0
    return d


def test_plan_writes_commands_and_beats_random_sets(capsys, tmp_path):
    code, out, _ = run(capsys, "calibrate", "plan", "--n", "20", "--measure", "point", "--candidates", "200",
                       "--out", tmp_path / "c.csv", "--json", "--quiet")
    assert code == 0
    doc = json.loads(out)
    assert doc["predicted_rms_m"] < doc["random_rms_m"]["mean"]
    rows = list(csv.DictReader(line for line in open(tmp_path / "c.csv") if not line.startswith("#")))
    assert len(rows) == 20 and {"d1_m", "d5_m", "psi_deg", "z_m"} <= set(rows[0])


def test_the_whole_loop_puts_the_tool_on_target(capsys, loop, tmp_path):
    code, out, _ = run(capsys, "calibrate", loop / "built.toml", "--measurements", loop / "m.csv", "--out",
                       tmp_path / "cal.toml", "--json", "--quiet")
    assert code == 0
    doc = json.loads(out)
    assert CALIBRATE_KEYS <= set(doc)
    assert set(doc["identified"]["dx_1_1"]) >= {"value", "std", "identifiable"}
    assert doc["converged"] and doc["residual_rms_m"]["after"]["point"] < 2.5 * np.sqrt(3) * 5e-6
    targets = tmp_path / "t.csv"
    targets.write_text("psi_deg,theta_deg,x_m,y_m,z_m\n10,20,0.05,0.07,0.26\n-20,5,0,0,0.2\n0,0,0.05,-0.05,0.3\n")
    assert main(["correct", str(tmp_path / "cal.toml"), "--targets", str(targets), "--out", str(tmp_path / "c.csv"),
                 "--quiet"]) == 0
    capsys.readouterr()
    code, out, _ = run(capsys, "fk", loop / "built.toml", "--commands", tmp_path / "c.csv", "--json", "--quiet")
    rows = json.loads(out)["rows"]
    wanted = [(0.05, 0.07, 0.26), (0.0, 0.0, 0.2), (0.05, -0.05, 0.3)]
    miss = [np.linalg.norm(np.subtract(r["actual"]["tool_point_m"], w)) for r, w in zip(rows, wanted, strict=True)]
    assert max(miss) < 10e-6  # about 140 um before calibration


def test_the_csv_is_the_interface_column_order_comments_extra_columns(capsys, loop, tmp_path):
    """Data written by another program: other column order, extra columns, no sigma columns."""
    lines = [line for line in open(loop / "m.csv") if not line.startswith("#")]
    rows = list(csv.DictReader(lines))
    cols = ["x_m", "z_m", "y_m", "offset_m", "d5_m", "d4_m", "d3_m", "d2_m", "d1_m", "operator"]
    other = tmp_path / "other.csv"
    with open(other, "w", newline="") as f:
        f.write("# exported by another instrument's software\n")
        w = csv.DictWriter(f, cols, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow(r | {"operator": "tracker-2"})
    args = ["--out", tmp_path / "a.toml", "--json", "--quiet"]
    a = json.loads(run(capsys, "calibrate", "--measurements", loop / "m.csv", *args)[1])
    args[1] = tmp_path / "b.toml"
    b = json.loads(run(capsys, "calibrate", "--measurements", other, "--sigma-um", "5", *args)[1])
    assert a["identified"]["dw_1_1"]["value"] == pytest.approx(b["identified"]["dw_1_1"]["value"], rel=1e-9)


def test_holdout_and_unknown_frame_options(capsys, loop, tmp_path):
    code, out, _ = run(capsys, "calibrate", "--measurements", loop / "m.csv", "--holdout", "0.2", "--frame", "unknown",
                       "--loss", "soft_l1", "--out", tmp_path / "cal.toml", "--json", "--quiet")
    assert code == 0
    doc = json.loads(out)
    assert doc["holdout_rms_m"]["point"] < 3 * np.sqrt(3) * 5e-6 and doc["frame"]["estimated"]
    assert "dw_4_1" in doc["frame"]["absorbs"]


def _bad(tmp_path, text):
    f = tmp_path / "bad.csv"
    f.write_text(text)
    return f


@pytest.mark.parametrize("text,match", [
    ("d1_m,d2_m,d3_m,d4_m,d5_m,offset_m,x_m,y_m,z_m\n", "no data rows"),
    ("d1_m,d2_m,d3_m,d4_m,d5_m,offset_m,x_m\n0.2,0.2,0.2,0,0,0,0.1\n", "missing columns"),
    ("d1_m,d2_m,d3_m,d4_m,d5_m,offset_m,x_m,y_m,z_m\n0.2,0.2,0.2,0,0,0,nan,0,0.3\n", "x_m"),
    ("d1_m,d2_m,d3_m,d4_m,d5_m,offset_m,x_m,y_m,z_m\n0.2,0.2,0.9,0,0,0,0,0,0.3\n", "outside the stroke"),
    ("d1_m,d2_m,d3_m,d4_m,d5_m,offset_m,x_m,y_m,z_m,rx_rad,ry_rad,rz_rad\n0.2,0.2,0.2,0,0,0,0,0,0.3,0,0,0\n",
     "more than one kind"),
])
def test_bad_measurements_one_line_exit_2_no_output(capsys, tmp_path, text, match):
    code, out, err = run(capsys, "calibrate", "--measurements", _bad(tmp_path, text), "--out", tmp_path / "o.toml")
    assert code == 2 and out == "" and err.count("\n") == 1 and err.startswith("hkmu: error: ")
    assert match in err
    assert not (tmp_path / "o.toml").exists()


def test_options_of_another_mode_are_refused(capsys, tmp_path, monkeypatch):
    code, _, err = run(capsys, "calibrate", "plan", "--n", "5", "--measure", "point", "--loss", "huber",
                       "--out", tmp_path / "c.csv")
    assert code == 2 and "--loss: belongs to 'hkmu calibrate'" in err and err.count("\n") == 1
    code, _, err = run(capsys, "calibrate", "plan", "--measure", "point", "--out", tmp_path / "c.csv")
    assert code == 2 and "--n: required" in err
    code, _, err = run(capsys, "calibrate", "plan", "--n", "5", "--measure", "point", "--processes", "2",
                       "--out", tmp_path / "c.csv")
    assert code == 2 and "--processes: belongs to 'hkmu calibrate study'" in err and err.count("\n") == 1
    code, _, err = run(capsys, "calibrate", "study", "--quick", "--processes", "65", "--out", tmp_path / "s")
    assert code == 2 and err == "hkmu: error: --processes: must be in [0, 64], got 65\n"
    monkeypatch.setenv("HKMU_PROCESSES", "many")
    code, _, err = run(capsys, "calibrate", "study", "--quick", "--out", tmp_path / "s")
    assert code == 2 and err == "hkmu: error: HKMU_PROCESSES: must be an integer in [0, 64], got 'many'\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_cases_in_forked_processes_are_the_cases_in_one(machine):
    """Cases shared among two forked children give what one process gives, in the same order
    (the first three cases of the coarse study)."""
    from conftest import coarse_settings
    from hkmu.calibration.study import _cases_here, _cases_in_children, _Context, cases
    from hkmu.core.forked import CAN_FORK

    if not CAN_FORK:
        pytest.skip("no fork here")
    s = coarse_settings().calibration
    todo = cases(s)[:3]
    seen = []
    one = _cases_here(_Context(machine, s), todo, None)
    two = _cases_in_children(_Context(machine, s), todo, 2, lambda done, total: seen.append((done, total)))
    assert [r.case for r in two] == [case for case, _ in todo]
    for a, b in zip(one, two, strict=True):
        for name in ("before_m", "after_m", "axis_before_rad", "axis_after_rad", "converged"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), (a.case.name, name)
        assert (a.predicted_rms_m, a.predicted_axis_rms_rad) == (b.predicted_rms_m, b.predicted_axis_rms_rad)
    assert seen[0] == (0, 3) and seen[-1] == (3, 3)  # and in between the cases the children finished
    assert all(a[0] < b[0] and b[1] == 3 for a, b in itertools.pairwise(seen))  # reported once per count


@pytest.mark.background("calibrate_study", ["calibrate", "study", "--quick", "--machines", "6", "--out", "{out}",
                                            "--json", "--quiet", "--processes", "2"])
def test_study_quick_writes_its_files(job):
    code, out, _ = job.run()
    folder = job.out
    assert code == 0
    doc = json.loads(out)
    main_case = doc["cases"][0]
    assert main_case["tool_after_um"]["median"] < 0.1 * main_case["tool_before_um"]["median"]
    with open(folder / "calibration_study.csv") as f:
        table = list(csv.reader(f))
    assert len(table) == len(doc["cases"]) + 1 and all(len(r) == len(table[0]) for r in table)
    assert (folder / "calibration_study.png").stat().st_size > 10_000


def test_measurements_in_the_wrong_unit_are_refused_not_fitted(capsys, loop, tmp_path):
    """Positions written in mm instead of m would need absurd errors: one line, no calibrated file."""
    lines = open(loop / "m.csv").read().splitlines()
    head = next(k for k, line in enumerate(lines) if not line.startswith("#"))
    cols = lines[head].split(",")
    ix = cols.index("x_m")
    for k in range(head + 1, len(lines)):
        cells = lines[k].split(",")
        cells[ix] = repr(float(cells[ix]) * 1000)
        lines[k] = ",".join(cells)
    bad = tmp_path / "mm.csv"
    bad.write_text("\n".join(lines) + "\n")
    code, out, err = run(capsys, "calibrate", "--measurements", bad, "--out", tmp_path / "cal.toml", "--quiet")
    assert code == 2 and out == "" and err.count("\n") == 1
    assert "do not describe this machine" in err and not (tmp_path / "cal.toml").exists()
    # refused by the linearised fit, before the nonlinear one: far beyond the limit
    multiple = float(re.search(r"the linearised fit needs \S+ at (\S+) times its tolerance \(at most 100\)", err)[1])
    assert multiple > LINEAR_REFUSAL * MAX_TOLERANCE_MULTIPLE


def test_the_study_table_of_a_machine_without_errors_has_no_ratio():
    from hkmu.cli.calibrate import _study_row

    row = {"case": "main", "machines": 2, "tool_before_um": {"median": 0.0},
           "tool_after_um": {"median": 0.0, "rms": 0.0}, "predicted_floor_um": 0.0, "after_over_floor": None}
    assert _study_row(row) == ["main", "2", "0.0", "0.00", "0.00", "0.00", "-"]
    assert _study_row({**row, "after_over_floor": 1.234})[-1] == "1.23"
