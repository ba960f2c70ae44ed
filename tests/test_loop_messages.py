"""The loop as a machine builder runs it: verifying commands against targets, batch nominal commands,
and the messages that say what cannot be guessed (hkmu.cli)."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from hkmu.cli.app import main

POSES = "psi_deg,theta_deg,x_m,y_m,z_m\n10,20,0.01,0.02,0.26\n-5,15,0,0.05,0.3\n0,0,-0.02,0.01,0.2\n"
ROUND_OFF_M = 1e-9
"""Corrected commands put the built machine's tool on the target to the correction's tolerance."""


def run(capsys, *argv):
    try:
        code = main(list(argv))
    except SystemExit as exc:  # argparse's usage errors
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def loop(tmp_path_factory):
    """A built machine, targets, its corrected commands and the nominal commands of the same targets."""
    d = tmp_path_factory.mktemp("loop")
    built, targets = d / "built.toml", d / "targets.csv"
    targets.write_text(POSES)
    assert main(["draw", "--seed", "2", "--out", str(built)]) == 0
    assert main(["correct", str(built), "--targets", str(targets), "--out", str(d / "corrected.csv")]) == 0
    assert main(["ik", "--targets", str(targets), "--out", str(d / "nominal.csv")]) == 0
    return d


def header(path):
    with open(path) as f:
        return next(csv.reader(line for line in f if not line.startswith("#")))


def test_fk_targets_of_corrected_commands_is_round_off(capsys, loop):
    code, out, _ = run(capsys, "fk", str(loop / "built.toml"), "--commands", str(loop / "corrected.csv"),
                       "--targets", str(loop / "targets.csv"), "--json", "--quiet")
    assert code == 0
    doc = json.loads(out)
    te = doc["target_error"]
    assert set(te) >= {"mean_m", "max_m", "rms_m", "max_axis_deg"} and te["max_m"] < ROUND_OFF_M
    assert te["max_axis_deg"] < 1e-6
    for row in doc["rows"]:
        assert set(row["target_error"]) == {"tool_point_m", "distance_m", "axis_deg"}
    assert doc["offset_from"] == "the machine file's platform.tool_offset_m"


def test_fk_targets_of_nominal_commands_is_the_built_machines_error(capsys, loop):
    code, out, _ = run(capsys, "fk", str(loop / "built.toml"), "--commands", str(loop / "nominal.csv"),
                       "--targets", str(loop / "targets.csv"), "--json", "--quiet")
    doc = json.loads(out)
    for row in doc["rows"]:  # nominal commands: the nominal tool point is the target
        te = np.array(row["target_error"]["tool_point_m"])
        actual = np.array(row["actual"]["tool_point_m"]) - np.array(row["nominal"]["tool_point_m"])
        np.testing.assert_allclose(te, actual, atol=1e-12)
        assert row["target_error"]["distance_m"] > 1e-6  # the built machine's error, tens of um


def test_fk_without_targets_says_actual_minus_nominal(capsys, loop, tmp_path):
    code, out, _ = run(capsys, "fk", str(loop / "built.toml"), "--commands", str(loop / "corrected.csv"), "--quiet")
    assert code == 0 and "actual - nominal of the same commands (not the target error)" in " ".join(out.split())
    csv_out = tmp_path / "fk.csv"
    assert main(["fk", str(loop / "built.toml"), "--commands", str(loop / "corrected.csv"), "--targets",
                 str(loop / "targets.csv"), "--out", str(csv_out), "--quiet"]) == 0
    cols = header(csv_out)
    for c in ("axis_to_workpiece_x", "i", "j", "k", "target_error_distance_m", "target_error_axis_deg"):
        assert c in cols
    with open(csv_out) as f:
        rows = list(csv.DictReader(line for line in f if not line.startswith("#")))
    for r in rows:  # the CL sense is the opposite of the axis towards the workpiece
        assert float(r["k"]) == -float(r["axis_to_workpiece_z"])


def test_ik_batch_writes_the_columns_correct_writes(loop):
    assert header(loop / "nominal.csv") == header(loop / "corrected.csv")


def test_ik_poses_needs_out_and_pose_rows(capsys, loop, tmp_path):
    code, _, err = run(capsys, "ik", "--poses", str(loop / "targets.csv"))
    assert code == 2 and "--out: --poses and --targets write a commands CSV" in err


@pytest.mark.parametrize("command", ["fk", "correct", "simulate"])
def test_a_nominal_machine_is_said_so_once_and_a_built_one_not(capsys, loop, tmp_path, command):
    args = {"fk": ["--commands", str(loop / "nominal.csv"), "--quiet"],
            "correct": ["--targets", str(loop / "targets.csv"), "--out", str(tmp_path / "c.csv")],
            "simulate": ["--commands", str(loop / "nominal.csv"), "--measure", "point", "--out",
                         str(tmp_path / "m.csv")]}[command]
    code, _, err = run(capsys, command, *args)
    assert code == 0 and err.count("\n") == 1 and "it is the nominal machine" in err
    args = [a.replace("c.csv", "c2.csv").replace("m.csv", "m2.csv") for a in args]
    code, _, err = run(capsys, command, str(loop / "built.toml"), *args)
    assert code == 0 and err == ""


def test_targets_in_mm_are_named_as_such(capsys, tmp_path):
    t = tmp_path / "mm.csv"
    t.write_text("psi_deg,theta_deg,x_m,y_m,z_m\n10,20,10,20,260\n")
    code, out, err = run(capsys, "correct", "--targets", str(t), "--out", str(tmp_path / "o.csv"))
    assert code == 2 and out == "" and err.count("\n") == 1
    assert err.strip() == (f"hkmu: error: {t}: row 1 (line 2): y_m: 20 m is beyond any machining unit (at most 10 m): "
                           "lengths are in metres; in mm this is 0.02 m")


def test_commands_in_mm_are_named_as_such(capsys, loop, tmp_path):
    c = tmp_path / "mm.csv"
    c.write_text("d1_m,d2_m,d3_m,d4_m,d5_m\n250,250,250,10,20\n")
    code, _, err = run(capsys, "fk", str(loop / "built.toml"), "--commands", str(c), "--quiet")
    assert code == 2 and "d1_m: 250 m is outside the stroke" in err and "is the file in mm?" in err


def test_a_cl_axis_towards_the_workpiece_gets_the_cl_sense_hint(capsys, tmp_path):
    t = tmp_path / "down.csv"
    t.write_text("x_m,y_m,z_m,i,j,k\n0,0,0.25,0,0,-1\n")
    code, _, err = run(capsys, "correct", "--targets", str(t), "--out", str(tmp_path / "o.csv"))
    assert code == 2 and err.strip() == (
        f"hkmu: error: {t}: row 1: i,j,k: the tool axis (0, 0, -1) points towards the workpiece; CL data gives it "
        "from the tool tip towards the spindle (CAM's sense): (0, 0, 1) for the tool at home")


def test_error_lines_have_no_placeholder_and_nothing_before_them(capsys, tmp_path):
    code, out, err = run(capsys, "info", str(tmp_path / "missing.toml"))
    assert code == 2 and out == "" and err == f"hkmu: error: {tmp_path / 'missing.toml'}: no such file\n"
    bad = tmp_path / "bad.toml"
    bad.write_text("[machine\n")
    code, _, err = run(capsys, "info", str(bad))
    assert err.count("\n") == 1 and err.startswith(f"hkmu: error: {bad}: not valid TOML") and "<" not in err


def test_mistyped_words_are_named_with_the_nearest(capsys):
    code, _, err = run(capsys, "calibrate", "plam")
    assert code == 2 and "did you mean 'hkmu calibrate plan'?" in err
    code, _, err = run(capsys, "calibrat")
    assert code == 2 and "did you mean 'calibrate'?" in err and err.count("\n") == 1
    code, _, err = run(capsys, "tolerances", "--spec-um", "40", "--method", "modifed")
    assert code == 2 and "did you mean 'modified'?" in err


def test_negative_numbers_are_option_values(capsys, tmp_path):
    code, _, err = run(capsys, "simulate", "--random", "3", "--measure", "distance", "--pivot", "-0.1,0,0", "--out",
                       str(tmp_path / "m.csv"))
    assert code == 0, err
    code, out, _ = run(capsys, "ik", "--pose", "-10,-20,-0.01,0,0.3", "--json")
    assert code == 0 and json.loads(out)["pose"]["psi_deg"] == -10


def test_degrees_in_a_radian_column_are_named_as_such(capsys, tmp_path):
    m = tmp_path / "pose.csv"
    m.write_text("d1_m,d2_m,d3_m,d4_m,d5_m,x_m,y_m,z_m,rx_rad,ry_rad,rz_rad\n0.2,0.2,0.2,0,0,0,0,0.3,45,0,0\n")
    code, _, err = run(capsys, "calibrate", "--measurements", str(m), "--out", str(tmp_path / "c.toml"))
    assert code == 2 and err.strip() == (f"hkmu: error: {m}: row 1 (line 2): rx_rad: must be in [-10, 10], got 45 "
                                         "(angles are in rad: 45 looks like degrees, 0.785398 rad)")
