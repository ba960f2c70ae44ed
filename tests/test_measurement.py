"""Measurements: models, noise, the CSV files and the commands fk / simulate / correct
(hkmu.calibration.measurement)."""

import json
import math

import numpy as np
import pytest
from scipy import stats

from hkmu.calibration.built import draw, load_built_machine, nominal, write_built_machine
from hkmu.calibration.measurement import (
    COMMAND_COLUMNS,
    model_jacobian,
    predict,
    read_commands,
    read_measurements,
    read_targets,
    simulate,
    write_measurements,
)
from hkmu.calibration.motion import forward_kinematics
from hkmu.cli.app import main
from hkmu.core.exceptions import DataFileError
from hkmu.core.screws import so3_exp
from hkmu.geometry.kinematics import inverse_kinematics
from hkmu.model.validation import random_reachable_poses

FALSE_ALARM = 1e-6
"""Two-sided false-alarm rate of the statistical tests on the simulated noise."""


@pytest.fixture(scope="module")
def motion(machine):
    poses = random_reachable_poses(machine, 40, seed=21)
    return forward_kinematics(draw(machine, 1), inverse_kinematics(machine, poses).d)


@pytest.mark.parametrize("kind", ["point", "pose", "distance"])
def test_model_jacobian_is_the_derivative(motion, kind):
    rng = np.random.default_rng(0)
    n = len(motion.d)
    offset = rng.uniform(0, 0.15, n)
    pivot = rng.uniform(-0.1, 0.1, (n, 3))
    ref = motion.p + rng.normal(size=(n, 3)) * 0.05
    J = model_jacobian(kind, motion.R, motion.p, motion.spindle_axis, offset, pivot, reference=ref)
    h = 1e-6
    for k in range(6):
        tw = np.zeros(6)
        tw[k] = h

        def moved(sign, tw=tw):
            Rw = so3_exp(sign * tw[:3])
            R = Rw @ motion.R
            p = ref + np.einsum("ij,nj->ni", Rw, motion.p - ref) + sign * tw[3:]  # rotation about ref, then v
            return predict(kind, R, p, motion.spindle_axis, offset, pivot)

        fd = (moved(1) - moved(-1)) / (2 * h)
        assert np.abs(fd - J[..., k]).max() < 1e-7, k


@pytest.mark.parametrize("kind", ["point", "pose", "distance"])
def test_simulate_write_read_gives_the_same_numbers(tmp_path, motion, machine, kind):
    meas = simulate(motion, kind, offsets=(0.0, 0.1), pivots=((0, 0, 0), (-0.1, 0.05, 0.0)), noise_m=5e-6,
                    noise_rad=math.radians(0.001), seed=3)
    path = write_measurements(tmp_path / "m.csv", meas, ["a comment", "units: m"])
    back = read_measurements(path, machine)
    assert back.kind == kind and back.comments == ("a comment", "units: m")
    for name in ("d", "values", "offset", "pivot", "sigma_m", "sigma_rad"):
        a, b = getattr(meas, name), getattr(back, name)
        assert (a is None and b is None) or np.array_equal(a, b), name
    assert len(back) == {"point": 80, "pose": 40, "distance": 160}[kind]


@pytest.mark.parametrize("kind", ["point", "pose", "distance"])
def test_noise_has_the_requested_sigma(machine, kind):
    """(measured - exact) / sigma over all values: chi-square test of the variance and z test of the mean."""
    poses = random_reachable_poses(machine, 400, seed=22)
    mo = forward_kinematics(nominal(machine), inverse_kinematics(machine, poses).d)
    sigma_m, sigma_rad = 5e-6, math.radians(0.002)
    meas = simulate(mo, kind, offsets=(0.0, 0.1), noise_m=sigma_m, noise_rad=sigma_rad, seed=11)
    exact = simulate(mo, kind, offsets=(0.0, 0.1))
    z = ((meas.values - exact.values) / meas.sigmas()).ravel()
    n = z.size
    lo, hi = stats.chi2.ppf([FALSE_ALARM / 2, 1 - FALSE_ALARM / 2], n)
    assert lo < np.sum(z**2) < hi
    assert abs(z.mean()) * math.sqrt(n) < stats.norm.isf(FALSE_ALARM / 2)
    assert meas.sigma_m[0] == sigma_m and (kind != "pose" or meas.sigma_rad[0] == sigma_rad)


def test_pose_and_distance_models(motion):
    pose = predict("pose", motion.R, motion.p, motion.spindle_axis)
    np.testing.assert_allclose(so3_exp(pose[:, 3:]), motion.R, atol=1e-14)
    target = predict("point", motion.R, motion.p, motion.spindle_axis, np.full(len(motion.d), 0.1))
    np.testing.assert_allclose(target, motion.tool_point(True, 0.1), atol=1e-15)
    pivot = np.tile([0.01, -0.02, 0.0], (len(motion.d), 1))
    dist = predict("distance", motion.R, motion.p, motion.spindle_axis, np.full(len(motion.d), 0.1), pivot)
    np.testing.assert_allclose(dist[:, 0], np.linalg.norm(target - pivot, axis=-1), atol=1e-15)


# ---------------------------------------------------------------------------------------
# readers: every malformed file is one line naming the file, the row and the column
# ---------------------------------------------------------------------------------------

GOOD_POINT = "# c\nd1_m,d2_m,d3_m,d4_m,d5_m,offset_m,x_m,y_m,z_m\n0.2,0.2,0.2,0,0,0,0.001,0.002,0.3\n"


@pytest.mark.parametrize("text,where,what", [
    ("", "", "empty file"),
    ("# only\n", "", "empty file"),
    ("d1_m,d2_m,d3_m,d4_m,d5_m,offset_m,x_m,y_m,z_m\n", "", "no data rows"),
    ("d1_m,d2_m,d3_m,d4_m,d5_m,offset_m,x_m,y_m\n0.2,0.2,0.2,0,0,0,0,0\n", "header", "missing column z_m"),
    ("d1_m,d2_m,d3_m,d5_m,offset_m,x_m,y_m,z_m\n0.2,0.2,0.2,0,0,0,0,0\n", "header", "missing column d4_m"),
    ("d1_m,d2_m,d3_m,d4_m,d5_m,offset_m,x_m,x_m,z_m\n0.2,0.2,0.2,0,0,0,0,0,0.3\n", "line 1", "duplicate column x_m"),
    ("d1_m,d2_m,d3_m,d4_m,d5_m,offset_m,x_m,y_m,z_m\n0.2,0.2,0.2,0,0,0,nan,0,0.3\n", "row 1 (line 2): x_m",
     "finite number"),
    ("d1_m,d2_m,d3_m,d4_m,d5_m,offset_m,x_m,y_m,z_m\n0.2,0.2,0.2,0,0,0,abc,0,0.3\n", "row 1 (line 2): x_m",
     "not a number: 'abc'"),
    ("d1_m,d2_m,d3_m,d4_m,d5_m,offset_m,x_m,y_m,z_m\n0.2,0.2,0.2,0,0,0,,0,0.3\n", "row 1 (line 2): x_m", "empty cell"),
    ("# c\nd1_m,d2_m,d3_m,d4_m,d5_m,offset_m,x_m,y_m,z_m\n0.2,0.2,0.2,0,0,0,0,0,0.3\n0.2,0.2,0.2,0,0,0,0,0\n",
     "row 2 (line 4)", "8 fields, the header has 9"),
    ("d1_m,d2_m,d3_m,d4_m,d5_m,offset_m,x_m,y_m,z_m\n0.2,0.2,0.6,0,0,0,0,0,0.3\n", "row 1 (line 2): d3_m",
     "outside the stroke [0, 0.49] m"),
    ("d1_m,d2_m,d3_m,d4_m,d5_m,offset_m,x_m,y_m,z_m,distance_m\n0.2,0.2,0.2,0,0,0,0,0,0.3,0.3\n", "header",
     "more than one kind"),
    ("d1_m,d2_m,d3_m,d4_m,d5_m,offset_m,x_m,y_m,z_m,rx_rad,ry_rad,rz_rad\n0.2,0.2,0.2,0,0,0,0,0,0.3,0,0,0\n",
     "header", "more than one kind"),
    ("d1_m,d2_m,d3_m,d4_m,d5_m,q\n0.2,0.2,0.2,0,0,1\n", "header", "no measurement columns"),
    ("d1_m,d2_m,d3_m,d4_m,d5_m,offset_m,x_m,y_m,z_m,sigma_m\n0.2,0.2,0.2,0,0,0,0,0,0.3,0\n",
     "row 1 (line 2): sigma_m", "must be > 0"),
    ("d1_m,d2_m,d3_m,d4_m,d5_m,px_m,py_m,pz_m,offset_m,distance_m\n0.2,0.2,0.2,0,0,0,0,0,0,-1\n",
     "row 1 (line 2): distance_m", "must be >= 0"),
    # magnitudes whose products overflow (a fuzzed file had offset_m = -1e308: a LinAlgError traceback)
    ("d1_m,d2_m,d3_m,d4_m,d5_m,offset_m,x_m,y_m,z_m\n0.2,0.2,0.2,0,0,-1e308,0,0,0.3\n", "row 1 (line 2): offset_m",
     "must be in [-1000, 1000], got -1e308"),
    ("d1_m,d2_m,d3_m,d4_m,d5_m,offset_m,x_m,y_m,z_m\n0.2,0.2,0.2,0,0,0,0,2e3,0.3\n", "row 1 (line 2): y_m",
     "must be in [-1000, 1000], got 2e3"),
    ("d1_m,d2_m,d3_m,d4_m,d5_m,px_m,py_m,pz_m,offset_m,distance_m\n0.2,0.2,0.2,0,0,1e300,0,0,0,0.3\n",
     "row 1 (line 2): px_m", "must be in [-1000, 1000], got 1e300"),
    ("d1_m,d2_m,d3_m,d4_m,d5_m,x_m,y_m,z_m,rx_rad,ry_rad,rz_rad\n0.2,0.2,0.2,0,0,0,0,0.3,0,50,0\n",
     "row 1 (line 2): ry_rad", "must be in [-10, 10], got 50"),
    ("d1_m,d2_m,d3_m,d4_m,d5_m,offset_m,x_m,y_m,z_m,sigma_m\n0.2,0.2,0.2,0,0,0,0,0,0.3,1e-300\n",
     "row 1 (line 2): sigma_m", "must be in [1e-12, 1000], got 1e-300"),
])
def test_bad_measurement_files(tmp_path, machine, text, where, what):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(DataFileError) as exc:
        read_measurements(path, machine)
    msg = str(exc.value)
    assert msg.startswith(str(path)) and what in msg and "\n" not in msg
    assert where in msg


def test_missing_file_and_folder(tmp_path):
    for p, what in ((tmp_path / "none.csv", "no such file"), (tmp_path, "is a folder")):
        with pytest.raises(DataFileError, match=what):
            read_measurements(p)


def test_commands_file_flags_and_extra_columns(tmp_path, machine):
    path = tmp_path / "c.csv"
    path.write_text("d1_m,d2_m,d3_m,d4_m,d5_m,reachable,note\n0.2,0.2,0.2,0,0,1,a\nnan,nan,nan,nan,nan,0,b\n"
                    "0.9,0.2,0.2,0,0,0,c\n")
    c = read_commands(path, machine)
    assert list(c.flagged) == [False, True, True] and c.extra["note"] == ["a", "b", "c"]
    path.write_text("d1_m,d2_m,d3_m,d4_m,d5_m\nnan,0.2,0.2,0,0\n")
    with pytest.raises(DataFileError, match="row 1 \\(line 2\\): d1_m: must be a finite number"):
        read_commands(path, machine)


def test_targets_files(tmp_path):
    p = tmp_path / "t.csv"
    p.write_text("psi_deg,theta_deg,x_m,y_m,z_m\n10,20,0.05,0.07,0.26\n")
    t = read_targets(p)
    assert t.kind == "pose" and np.allclose(t.poses[0], [math.radians(10), math.radians(20), 0.05, 0.07, 0.26])
    p.write_text("x_m,y_m,z_m,i,j,k\n0,0,0.3,0,0,1.0000001\n")
    t = read_targets(p)
    assert t.kind == "cl" and np.allclose(t.cam_axis[0], [0, 0, 1]) and np.linalg.norm(t.cam_axis[0]) == 1.0
    for text, what in (("x_m,y_m,z_m,i,j,k\n0,0,0.3,0,0,0.9\n", "unit vector"),
                       ("psi_deg,theta_deg,x_m,y_m,z_m\n95,0,0,0,0.3\n", "below 90 deg"),
                       ("psi_deg,theta_deg,x_m,y_m\n1,0,0,0\n", "missing column z_m"),
                       ("psi_deg,theta_deg,x_m,y_m,z_m,i,j,k\n1,0,0,0,0.3,0,0,1\n", "one kind"),
                       ("x_m,y_m,z_m\n0,0,0.3\n", "missing columns i, j, k")):
        p.write_text(text)
        with pytest.raises(DataFileError, match=what):
            read_targets(p)


# ---------------------------------------------------------------------------------------
# the commands
# ---------------------------------------------------------------------------------------


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture()
def built_file(tmp_path, machine):
    path = tmp_path / "built.toml"
    write_built_machine(draw(machine, 1), path)
    return path


def test_fk_json_contract(capsys, built_file):
    code, out, _ = run(capsys, "fk", built_file, "--d", "0.2,0.22,0.25,0.01,0.02", "--offset", "0.1", "--json")
    data = json.loads(out)
    assert code == 0 and data["offset_m"] == 0.1 and len(data["rows"]) == 1
    row = data["rows"][0]
    assert row["d"] == [0.2, 0.22, 0.25, 0.01, 0.02] and row["reachable"] and row["converged"]
    for key in ("nominal", "actual"):
        assert {"psi_deg", "theta_deg", "x_m", "y_m", "z_m", "tool_point_m", "tool_axis"} <= set(row[key])
        assert len(row[key]["tool_point_m"]) == 3 and abs(np.linalg.norm(row[key]["tool_axis"]) - 1) < 1e-12
    assert set(row["error"]) == {"dx_m", "dy_m", "dz_m", "rotation_rad"} and len(row["error"]["rotation_rad"]) == 3
    n, a = row["nominal"], row["actual"]
    assert row["error"]["dx_m"] == pytest.approx(a["tool_point_m"][0] - n["tool_point_m"][0], abs=1e-15)
    assert n["x_m"] == pytest.approx(0.02)  # d5 = x0 (Eq 1)


def test_simulate_then_read_back(tmp_path, capsys, built_file, machine):
    out = tmp_path / "m.csv"
    code, _, _ = run(capsys, "simulate", built_file, "--random", 7, "--measure", "point", "--offsets", "0,0.1",
                     "--seed", 2, "--out", out, "--quiet")
    assert code == 0
    meas = read_measurements(out, machine)
    assert meas.kind == "point" and len(meas) == 14 and np.allclose(meas.sigma_m, 5e-6)
    assert any("seed 2" in c for c in meas.comments) and any("actual errors" in c for c in meas.comments)
    # the same numbers as simulating in the library with the same seed (the machine as read from its file)
    mo = forward_kinematics(load_built_machine(built_file), meas.d[::2])
    again = simulate(mo, "point", (0.0, 0.1), noise_m=5e-6, seed=2)
    assert np.array_equal(again.values, meas.values)


def test_correct_writes_a_commands_file_fk_reads(tmp_path, capsys, built_file, machine):
    targets = tmp_path / "t.csv"
    targets.write_text("psi_deg,theta_deg,x_m,y_m,z_m\n10,20,0.05,0.07,0.26\n0,0,0,0,0.3\n0,0,0,0,0.58\n")
    out = tmp_path / "c.csv"
    code, _, err = run(capsys, "correct", built_file, "--targets", targets, "--out", out, "--quiet")
    assert code == 0 and "1 of 3 targets are not reachable" in err
    header = [ln for ln in out.read_text().splitlines() if not ln.startswith("#")][0].split(",")
    assert header == list(COMMAND_COLUMNS) + [f"nominal_d{k}_m" for k in range(1, 6)] + [
        "residual_m", "axis_residual_deg", "reachable", "reason"]
    code, js, _ = run(capsys, "fk", built_file, "--commands", out, "--json")
    rows = json.loads(js)["rows"]
    assert code == 0 and [r["reachable"] for r in rows] == [True, True, False]
    assert rows[0]["actual"]["tool_point_m"] == pytest.approx([0.05, 0.07, 0.26], abs=1e-9)
    assert rows[1]["actual"]["tool_axis"] == pytest.approx([0, 0, -1], abs=1e-9)
    # the corrected file drives simulate too (the flagged row is skipped with a warning)
    code, _, err = run(capsys, "simulate", built_file, "--commands", out, "--measure", "pose", "--out",
                       tmp_path / "p.csv", "--quiet")
    assert code == 0 and "skipped 1 rows flagged unreachable" in err
    assert len(read_measurements(tmp_path / "p.csv")) == 2


@pytest.mark.parametrize("argv,text", [
    (["fk", "--d", "0.2,0.2,0.2,0"], "--d: expected 5 comma-separated numbers"),
    (["fk", "--d", "0.2,0.2,0.2,0,0.5"], "d5 = 0.5 m is outside its stroke"),
    (["fk", "--d", "0.2,0.2,0.2,0,0", "--offset", "-1"], "--offset: must be a finite number >= 0"),
    (["simulate", "--random", "0", "--measure", "point"], "--random: must be in [1"),
    (["simulate", "--random", "3", "--measure", "pose", "--offsets", "0,0.1"], "pose measurements have no targets"),
    (["simulate", "--random", "3", "--measure", "point", "--offsets", "0,x"], "--offsets: expected comma-separated"),
    (["simulate", "--random", "3", "--measure", "distance", "--pivot", "0,0"], "--pivot: expected 3"),
    (["simulate", "--random", "3", "--measure", "point", "--noise-um", "nan"], "--noise-um: must be a finite"),
    (["simulate", "--random", "3", "--measure", "pose", "--noise-deg", "0"], "need both --noise-um and --noise-deg"),
    (["calibrate", "plan", "--n", "5", "--measure", "pose", "--offsets", "0.1"], "pose measurements have no targets"),
    (["calibrate", "plan", "--n", "5", "--measure", "point", "--pivot", "0,0,0"], "only distance (ballbar)"),
    (["calibrate", "plan", "--n", "5", "--measure", "point", "--offsets", "0,0"], "--offsets: repeated offset"),
    (["calibrate", "plan", "--n", "5", "--measure", "point", "--offsets", "0,-0.1"], "must be >= 0 m"),
])
def test_bad_arguments_one_line_no_output(tmp_path, capsys, argv, text):
    out = tmp_path / "o.csv"
    code, stdout, err = run(capsys, *argv, "--out", out)
    assert code == 2 and stdout == "" and err.count("\n") == 1 and text in err and "Traceback" not in err
    assert not out.exists()


@pytest.mark.parametrize("option,text,what", [
    ("--commands", "d1_m,d2_m,d3_m,d4_m,d5_m\n0.2,0.2,nan,0,0\n", "row 1 (line 2): d3_m: must be a finite number"),
    ("--commands", "d1_m,d2_m,d3_m,d4_m\n0.2,0.2,0.2,0\n", "missing column d5_m"),
    ("--commands", "d1_m,d2_m,d3_m,d4_m,d5_m\n0.0,0.3,0.0,0,0\n", "row 1: commands not reachable: no nominal pose"),
    ("--poses", "psi_deg,theta_deg,x_m,y_m,z_m\n0,0,0,0,0.3\n0,0,0,0,0.7\n", "row 2: pose unreachable"),
    ("--poses", "x_m,y_m,z_m,i,j,k\n0,0,0.3,0,0,1\n", "--poses needs nominal poses"),
])
def test_simulate_bad_files_one_line_no_output(tmp_path, capsys, option, text, what):
    src = tmp_path / "in.csv"
    src.write_text(text)
    out = tmp_path / "o.csv"
    code, _, err = run(capsys, "simulate", option, src, "--measure", "point", "--out", out, "--quiet")
    assert code == 2 and err.count("\n") == 1 and what in err and not out.exists()


def test_correct_with_no_reachable_target_exit_2(tmp_path, capsys):
    targets = tmp_path / "t.csv"
    targets.write_text("psi_deg,theta_deg,x_m,y_m,z_m\n0,0,0,0,0.7\n")
    out = tmp_path / "c.csv"
    code, _, err = run(capsys, "correct", "--targets", targets, "--out", out, "--quiet")
    assert code == 2 and "no target is reachable" in err and err.count("\n") == 1 and not out.exists()
    code, _, err = run(capsys, "correct", "--targets", targets, "--out", targets, "--quiet")
    assert code == 2 and "is an input file" in err and targets.read_text().startswith("psi_deg")


def test_fk_csv_output(tmp_path, capsys, built_file):
    cmd = tmp_path / "c.csv"
    cmd.write_text("# log\nd1_m,d2_m,d3_m,d4_m,d5_m\n0.2,0.22,0.25,0.01,0.02\n0.3,0.3,0.3,0,0\n")
    out = tmp_path / "fk.csv"
    code, text, _ = run(capsys, "fk", built_file, "--commands", cmd, "--out", out, "--quiet")
    assert code == 0 and "Tool-point error" in text
    assert len([ln for ln in out.read_text().splitlines() if not ln.startswith("#")]) == 3


def test_correct_cl_targets_and_simulate_poses(tmp_path, capsys, built_file):
    """CL data as CAM writes it (axis towards the spindle) reaches the same commands as the pose targets."""
    poses = tmp_path / "p.csv"
    poses.write_text("psi_deg,theta_deg,x_m,y_m,z_m\n0,0,0.01,0.02,0.3\n")
    cl = tmp_path / "cl.csv"
    cl.write_text("x_m,y_m,z_m,i,j,k\n0.01,0.02,0.2,0,0,1\n")  # tool point 0.1 m below O'
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    assert main(["correct", str(built_file), "--targets", str(poses), "--out", str(a), "--offset", "0.1",
                 "--quiet"]) == 0
    assert main(["correct", str(built_file), "--targets", str(cl), "--out", str(b), "--offset", "0.1", "--quiet"]) == 0
    capsys.readouterr()
    da, db = read_commands(a).d, read_commands(b).d
    assert np.abs(da - db).max() < 1e-12
    out = tmp_path / "m.csv"
    assert main(["simulate", str(built_file), "--poses", str(poses), "--measure", "distance", "--pivot",
                 "0,0,0", "--pivot=-0.1,0.05,0", "--offsets", "0.1", "--out", str(out), "--quiet"]) == 0
    meas = read_measurements(out)
    assert meas.kind == "distance" and len(meas) == 2 and np.allclose(meas.pivot[1], [-0.1, 0.05, 0.0])
