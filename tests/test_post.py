"""``hkmu post``: CL program in, corrected and path-controlled program out (hkmu.post.program,
hkmu.post.writers, hkmu.cli.post)."""

from __future__ import annotations

import csv
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from hkmu.calibration.built import draw, load_built_machine, nominal, write_built_machine
from hkmu.calibration.motion import forward_kinematics
from hkmu.cli.app import main
from hkmu.geometry.machine import MachineFileError
from hkmu.geometry.machine_file import load_machine, reference_machine_path
from hkmu.post.apt import parse_cl
from hkmu.post.path import Tolerance, chord_angle, path_deviation
from hkmu.post.program import PostSettings, post
from hkmu.post.writers import CSV_COLUMNS, cl_text

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "tilted_sweep.cl"
ORIGIN = "0,0,0.2"
FEED_RTOL = 0.005
"""G93 feeds reproduce the programmed feed along the intended path within 0.5 %."""
ISSUE_CSV_COLUMNS = ("line", "move", "d1_m", "d2_m", "d3_m", "d4_m", "d5_m", "x_m", "y_m", "z_m", "i", "j", "k",
                     "feed_m_per_min", "correction_um", "deviation_before_um", "deviation_after_um")


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def cl_program(points_mm, axes, feed="FEDRAT/2000,MMPM", header=("UNITS/MM", "MULTAX")) -> str:
    lines = list(header) + ["RAPID", "GOTO/" + ",".join(f"{v:.6f}" for v in (*points_mm[0], *axes[0])), feed]
    lines += ["GOTO/" + ",".join(f"{v:.6f}" for v in (*p, *a)) for p, a in zip(points_mm[1:], axes[1:], strict=True)]
    return "\n".join(lines + ["FINI"]) + "\n"


def cam_axis(psi_deg, theta_deg):
    """The CAM axis (tip towards the spindle) of the orientation Rx(psi) Ry(theta) of a -z spindle."""
    p, t = math.radians(psi_deg), math.radians(theta_deg)
    return (math.sin(t), -math.sin(p) * math.cos(t), math.cos(p) * math.cos(t))


@pytest.fixture(scope="module")
def built_file(tmp_path_factory):
    """A drawn machine with a [post] table of 6 decimals (rounding far below the path tolerance)."""
    path = tmp_path_factory.mktemp("post") / "built.toml"
    write_built_machine(draw(load_machine(None), seed=3), path, machine_path=reference_machine_path())
    path.write_text(path.read_text() + "\n[post]\ndecimals = 6\n")
    return path


@pytest.fixture(scope="module")
def tilted_line_file(tmp_path_factory):
    """A straight five-axis line with a large tilt change, and two short moves after it."""
    path = tmp_path_factory.mktemp("post") / "line.cl"
    pts = [(-50, -50, 50), (50, 50, 50), (50, 52, 50), (48, 52, 50)]
    axes = [cam_axis(-20, -25), cam_axis(20, 25), cam_axis(20, 25), cam_axis(18, 25)]
    path.write_text(cl_program(pts, axes))
    return path


def gcode_blocks(text: str, names=("U", "V", "W", "Y", "X")):
    """``(motion, d (5,) m, F or None)`` of every G0/G1 block."""
    out = []
    for line in text.splitlines():
        if line.startswith(("G0 ", "G1 ")):
            words = {w[0]: w[1:] for w in line[3:].split()}
            out.append((line[:2], np.array([float(words[n]) for n in names]) * 1e-3,
                        float(words["F"]) if "F" in words else None))
    return out


def read_csv(path: Path):
    with path.open() as f:
        rows = [r for r in f if not r.startswith("#")]
    reader = csv.DictReader(rows)
    return reader.fieldnames, list(reader)


def test_gcode_has_the_frame_words_and_one_block_per_row(capsys, tmp_path, built_file, tilted_line_file):
    out = tmp_path / "line.nc"
    code, stdout, err = run(capsys, "post", str(built_file), str(tilted_line_file), "--out", str(out),
                            "--origin", ORIGIN, "--json", "--quiet")
    assert code == 0, err
    s = json.loads(stdout)
    text = out.read_text()
    lines = text.splitlines()
    assert lines[0] == "%" and lines[-1] == "%" and "M30" in lines
    assert {"G21", "G90", "G93"} <= set(lines)
    blocks = gcode_blocks(text)
    assert len(blocks) == s["blocks_written"] == s["points_read"] + s["points_inserted"]
    assert s["points_inserted"] > 0 and s["deviation_before"]["max_um"] > 50
    assert s["deviation_after"]["max_um"] <= 2.0 and s["corrected"] is True
    assert blocks[0][0] == "G0" and all(b[0] == "G1" and b[2] > 0 for b in blocks[1:])


def test_a_post_run_back_through_fk_stays_within_the_path_tolerance(capsys, tmp_path, built_file, tilted_line_file):
    """The G-code's actuator values interpolated linearly (20 samples a block) through the built
    machine's exact forward kinematics stay within the tolerance of the intended path."""
    out, table = tmp_path / "line.nc", tmp_path / "line.csv"
    for fmt, path in (("gcode", out), ("csv", table)):
        code, _, err = run(capsys, "post", str(built_file), str(tilted_line_file), "--out", str(path),
                           "--format", fmt, "--origin", ORIGIN, "--quiet")
        assert code == 0, err
    blocks = gcode_blocks(out.read_text())
    _, rows = read_csv(table)
    d = np.array([b[1] for b in blocks])
    target = np.array([[float(r[c]) for c in ("x_m", "y_m", "z_m")] for r in rows])
    axis = -np.array([[float(r[c]) for c in ("i", "j", "k")] for r in rows])
    built = load_built_machine(built_file)
    s = np.linspace(0, 1, 21)
    dd = d[:-1, None, :] + s[None, :, None] * (d[1:] - d[:-1])[:, None, :]
    mo = forward_kinematics(built, dd.reshape(-1, 5), 0.0)
    assert mo.reachable.all()
    C, A = mo.tool_point().reshape(-1, 21, 3), mo.tool_axis().reshape(-1, 21, 3)
    tol = Tolerance()
    ep, ea, _ = path_deviation(C, A, target[:-1], target[1:], axis[:-1], axis[1:], np.broadcast_to(s, C.shape[:2]), tol)
    feed = np.array([r["move"] == "feed" for r in rows[1:]])
    rounding = 1e-8  # 6 decimals in mm: 5e-10 m per actuator
    assert np.linalg.norm(ep, axis=-1)[feed].max() <= tol.point_m + rounding
    assert chord_angle(ea)[feed].max() <= tol.axis_rad * (1 + 1e-3)


def test_g93_feeds_reproduce_the_programmed_feed_along_the_intended_path(capsys, tmp_path, built_file):
    out, table = tmp_path / "sweep.nc", tmp_path / "sweep.csv"
    for fmt, path in (("gcode", out), ("csv", table)):
        code, _, err = run(capsys, "post", str(built_file), str(EXAMPLE), "--out", str(path), "--format", fmt,
                           "--origin", ORIGIN, "--quiet")
        assert code == 0, err
    blocks = gcode_blocks(out.read_text())
    _, rows = read_csv(table)
    program = parse_cl(EXAMPLE.read_text(), str(EXAMPLE), origin=(0, 0, 0.2))
    line_feed = dict(zip(program.line.tolist(), program.feed.tolist(), strict=False))
    target = np.array([[float(r[c]) for c in ("x_m", "y_m", "z_m")] for r in rows])
    length = np.linalg.norm(np.diff(target, axis=0), axis=-1)
    F = np.array([np.nan if b[2] is None else b[2] for b in blocks[1:]])
    feed = np.isfinite(F) & (length > 1e-6)
    programmed = np.array([line_feed[int(r["line"])] for r in rows[1:]])
    np.testing.assert_allclose((length * F)[feed], programmed[feed], rtol=FEED_RTOL)
    assert feed.sum() > 4000


def test_csv_columns_and_summary_keys(capsys, tmp_path, built_file, tilted_line_file):
    table = tmp_path / "line.csv"
    code, stdout, _ = run(capsys, "post", str(built_file), str(tilted_line_file), "--out", str(table),
                          "--format", "csv", "--origin", ORIGIN, "--json", "--quiet")
    assert code == 0
    header, rows = read_csv(table)
    assert tuple(header[:len(ISSUE_CSV_COLUMNS)]) == ISSUE_CSV_COLUMNS and tuple(header) == CSV_COLUMNS
    assert {r["move"] for r in rows} == {"rapid", "feed"}
    s = json.loads(stdout)
    for key in ("blocks_written", "points_inserted", "largest_correction_um", "deviation_before", "deviation_after",
                "path_length_m", "time_min", "feed_reductions", "unknown_records", "out", "format"):
        assert key in s
    assert len(rows) == s["blocks_written"]
    inserted = [r for r in rows if r["point"] == "inserted"]
    assert len(inserted) == s["points_inserted"] and all(r["move"] == "feed" for r in inserted)


def test_cl_output_reposted_for_the_nominal_machine_gives_the_built_machines_commands(tmp_path, built_file,
                                                                                     tilted_line_file, capsys):
    built = load_built_machine(built_file)
    program = parse_cl(tilted_line_file.read_text(), str(tilted_line_file), origin=(0, 0, 0.2))
    posted = post(built, program, PostSettings(offset=0.0, controller="nominal"))
    pre = tmp_path / "pre.cl"
    pre.write_text(cl_text(posted, (0, 0, 0.2)))
    table = tmp_path / "repost.csv"
    code, _, err = run(capsys, "post", str(reference_machine_path()), str(pre), "--out", str(table), "--format", "csv",
                       "--origin", ORIGIN, "--path-tol-um", "1000", "--axis-tol-deg", "5", "--quiet")
    assert code == 0, err
    assert "nominal" in err
    _, rows = read_csv(table)
    d = np.array([[float(r[f"d{k}_m"]) for k in range(1, 6)] for r in rows if r["point"] != "inserted"])
    expected = posted.waypoints.d[posted.rows["waypoint"]]
    assert d.shape == expected.shape
    np.testing.assert_allclose(d, expected, rtol=0, atol=5e-9)  # 1e-6 mm / 1e-9 rad in the CL text


def test_nominal_machine_says_so_and_posts_its_inverse_kinematics(capsys, tmp_path, tilted_line_file):
    out = tmp_path / "n.nc"
    code, stdout, err = run(capsys, "post", str(tilted_line_file), "--out", str(out), "--origin", ORIGIN, "--json",
                            "--quiet")
    assert code == 0 and "nominal" in err and err.count("\n") == 1
    s = json.loads(stdout)
    assert s["corrected"] is False and s["largest_correction_um"] == 0.0


def test_speed_limits_lower_the_feed_and_are_counted(tmp_path, built_file, tilted_line_file):
    path = tmp_path / "slow.toml"
    path.write_text(built_file.read_text().replace("decimals = 6", "decimals = 6\nmax_speed_m_per_min = 0.5"))
    built = load_built_machine(path)
    program = parse_cl(tilted_line_file.read_text(), str(tilted_line_file), origin=(0, 0, 0.2))
    limit = built.machine.post.max_speed_m_per_min
    posted = post(built, program, PostSettings(offset=0.0, max_speed_m_per_min=limit))
    r, wp = posted.rows, posted.waypoints
    assert posted.summary()["feed_reductions"] > 0
    w = r["waypoint"]
    travel = np.abs(np.diff(wp.d[w], axis=0))
    speed = travel / r["time_min"][1:, None]
    feed = ~r["rapid"][1:]
    assert speed[feed].max() <= 0.5 * (1 + 1e-9)
    slowed = r["feed_reduced"]
    assert np.all(r["feed_m_per_min"][slowed] < r["programmed_feed_m_per_min"][slowed])


def test_unreachable_point_stops_with_its_line_and_writes_nothing(capsys, tmp_path, built_file):
    prog = tmp_path / "far.cl"
    prog.write_text(cl_program([(0, 0, 50), (10, 0, 50), (10, 0, 900)], [(0, 0, 1)] * 3))
    out = tmp_path / "far.nc"
    code, stdout, err = run(capsys, "post", str(built_file), str(prog), "--out", str(out), "--origin", ORIGIN,
                            "--quiet")
    assert code == 2 and stdout == "" and not out.exists()
    assert err.count("\n") == 1 and f"{prog}: line 7: the point cannot be reached" in err
    code, stdout, err = run(capsys, "post", str(built_file), str(prog), "--out", str(out), "--origin", ORIGIN,
                            "--allow-unreachable", "--json", "--quiet")
    assert code == 0
    s = json.loads(stdout)
    assert s["stopped_at_line"] == 7 and s["blocks_written"] == 2 and s["unreachable"][0]["line"] == 7
    assert len(gcode_blocks(out.read_text())) == 2


@pytest.mark.parametrize("text,where", [
    ("UNITS/MM\nGOTO/1,2\nFINI\n", "line 2"),
    ("UNITS/MM\nFEDRAT/100\nGOTO/0,0,0\nGOTO/1,2,x\nFINI\n", "line 4"),
    ("GOTO/0,0,0\nFINI\n", "UNITS"),
])
def test_malformed_programs_give_one_line_and_write_nothing(capsys, tmp_path, text, where):
    prog = tmp_path / "bad.cl"
    prog.write_text(text)
    out = tmp_path / "bad.nc"
    code, stdout, err = run(capsys, "post", str(prog), "--out", str(out), "--quiet")
    assert code == 2 and stdout == "" and not out.exists()
    assert err.count("\n") == 1 and err.startswith(f"hkmu: error: {prog}: {where}")


def test_a_feed_move_before_any_feed_rate_is_refused(capsys, tmp_path):
    prog = tmp_path / "nofeed.cl"
    prog.write_text("UNITS/MM\nGOTO/0,0,50\nGOTO/1,0,50\nFINI\n")
    code, _, err = run(capsys, "post", str(prog), "--out", str(tmp_path / "o.nc"), "--origin", ORIGIN, "--quiet")
    assert code == 2 and "line 3: a feed move before any FEDRAT record" in err


def test_a_cl_csv_is_posted_with_the_feed_given(capsys, tmp_path):
    table = tmp_path / "t.csv"
    table.write_text("x_m,y_m,z_m,i,j,k\n0,0,0.25,0,0,1\n0.01,0,0.25,0,0,1\n")
    code, _, err = run(capsys, "post", str(table), "--out", str(tmp_path / "o.nc"), "--quiet")
    assert code == 2 and "--feed: a CL CSV carries no feed rate" in err
    code, stdout, err = run(capsys, "post", str(table), "--out", str(tmp_path / "o.nc"), "--feed", "1.5", "--json",
                            "--quiet")
    assert code == 0, err
    blocks = gcode_blocks((tmp_path / "o.nc").read_text())
    assert blocks[1][2] == pytest.approx(1.5 / 0.01, rel=1e-5)


@pytest.mark.parametrize("table,message", [
    ('names = ["U", "V", "W"]', "post.names: must be 5 different G-code words"),
    ('names = ["U", "V", "W", "Y", "F"]', "not G, M, F, S, T, N, O or P"),
    ("decimals = 2.5", "post.decimals: must be a whole number of digits in [0, 9], got 2.5"),
    ("max_speed_m_per_min = [1, 2]", "post.max_speed_m_per_min: must be one number or 5"),
    ("max_speed_m_per_min = -1", "post.max_speed_m_per_min[0]: must be > 0 m/min, got -1"),
    ("colour = 1", "post.colour: unknown key"),
])
def test_post_table_refusals(tmp_path, table, message):
    path = tmp_path / "m.toml"
    path.write_text(reference_machine_path().read_text() + f"\n[post]\n{table}\n")
    with pytest.raises(MachineFileError, match=re.escape(message)):
        load_machine(path)


def test_post_table_words_and_decimals_are_used(capsys, tmp_path, tilted_line_file):
    path = tmp_path / "m.toml"
    path.write_text(reference_machine_path().read_text() + '\n[post]\nnames = ["A", "B", "C", "Y", "X"]\n'
                                                           "decimals = 3\n")
    out = tmp_path / "o.nc"
    code, _, err = run(capsys, "post", str(path), str(tilted_line_file), "--out", str(out), "--origin", ORIGIN,
                       "--quiet")
    assert code == 0, err
    block = next(line for line in out.read_text().splitlines() if line.startswith("G1"))
    assert re.fullmatch(r"G1 A-?\d+\.\d{3} B-?\d+\.\d{3} C-?\d+\.\d{3} Y-?\d+\.\d{3} X-?\d+\.\d{3} F[0-9.]+", block)


def test_the_example_posts_within_tolerance_with_its_figure(capsys, tmp_path, built_file):
    out, fig = tmp_path / "sweep.nc", tmp_path / "sweep.png"
    code, stdout, err = run(capsys, "post", str(built_file), str(EXAMPLE), "--out", str(out), "--origin", ORIGIN,
                            "--figure", str(fig), "--json", "--quiet")
    assert code == 0, err
    s = json.loads(stdout)
    assert s["points_read"] > 2000 and s["points_inserted"] > 0 and s["arc_points"] > 0
    assert s["deviation_before"]["max_um"] > s["path_tol_um"] >= s["deviation_after"]["max_um"]
    assert s["deviation_after"]["max_axis_deg"] <= s["axis_tol_deg"]
    assert fig.stat().st_size > 20_000
    text = out.read_text()
    assert "T1 M6" in text and "S12000 M3" in text and "M8" in text and "M9" in text and "M5" in text


def test_posted_program_without_errors_equals_nominal_inverse_kinematics(tilted_line_file):
    m = load_machine(None)
    program = parse_cl(tilted_line_file.read_text(), str(tilted_line_file), origin=(0, 0, 0.2))
    posted = post(nominal(m), program, PostSettings(offset=0.0))
    w = posted.rows["waypoint"]
    np.testing.assert_array_equal(posted.waypoints.d[w], posted.waypoints.nominal_d[w])


@pytest.mark.parametrize("head", ["tricept_xy", "exechon_xy", "prs3_xy"])
def test_every_shipped_head_posts_within_tolerance(head):
    """A short five-axis pass on each head of joint chains (a drawn machine): within the tolerances."""
    built = draw(load_machine(head), seed=1)
    pts = [(-10, 0, 0), (10, 0, 0), (10, 4, 2)]
    axes = [cam_axis(-8, -10), cam_axis(8, 10), cam_axis(0, 12)]
    program = parse_cl(cl_program(pts, axes), "pass.cl", origin=(0, 0, 0.3))
    posted = post(built, program, PostSettings(offset=0.0))
    s = posted.summary()
    assert s["corrected"] and s["blocks_written"] >= 3 and posted.stopped is None
    assert s["deviation_after"]["max_um"] <= s["path_tol_um"] and s["deviation_after"]["max_axis_deg"] <= 0.01
