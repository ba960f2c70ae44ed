"""Bad input never crashes (issue 9): one test per failure class, the messages pinned.

Every user error is an ``HkmuError`` whose message is one line
``<file or argument>: <field>: <what is allowed>``; the CLI prints it as ``hkmu: error: ...``,
exits with code 2 and writes nothing.  Genuine bugs keep their traceback.
"""

import copy
import glob
import json
import os
import signal
import subprocess
import sys
import threading
import time
import tomllib
import warnings

import numpy as np
import pytest

from hkmu.cli import common as cli_common
from hkmu.cli import geometry as cli_geometry
from hkmu.cli.app import main
from hkmu.core.exceptions import HkmuError, UsageError
from hkmu.core.forked import CAN_FORK
from hkmu.geometry.machine import MachineFileError
from hkmu.geometry.machine_file import (
    MAX_FILE_BYTES,
    load_machine,
    load_tolerances,
    machine_from_dict,
    reference_machine_path,
)
from hkmu.geometry.workspace import scan_size
from hkmu.io import report

POSE = "10,20,0.05,0.07,0.26"


@pytest.fixture()
def raw():
    return tomllib.loads(reference_machine_path().read_text())


def _fails(raw, match, source="bad.toml"):
    with pytest.raises(MachineFileError, match=match) as exc:
        machine_from_dict(raw, source)
    msg = str(exc.value)
    assert msg.startswith(f"{source}: ") and "\n" not in msg and msg.isprintable()
    return exc.value


def run(capsys, *argv):
    """``main(argv)`` with warnings shown as in a fresh process: (code, stdout, stderr)."""
    with warnings.catch_warnings():
        warnings.simplefilter("always")
        try:
            code = main(list(argv))
        except SystemExit as e:
            code = e.code
    out, err = capsys.readouterr()
    return code, out, err


def one_error_line(err: str, start: str) -> str:
    assert err.count("\n") == 1 and err.startswith(f"hkmu: error: {start}"), err
    assert "Traceback" not in err and "Warning" not in err
    return err


def write_machine(path, raw):
    from fuzz_campaign import dump_toml

    path.write_text(dump_toml(raw), encoding="utf-8")
    return str(path)


# ---------------------------------------------------------------------------------------
# 1. wrong types where a list of names or a table is expected
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("value", [["d5", 4], True, [], {}, ["d5", "d5"], ["d4"], "d5 d4"])
def test_chain_order_of_wrong_type(raw, value):
    raw["serial"]["chain_order"] = value
    err = _fails(raw, r"bad\.toml: serial\.chain_order: must list the axis names \['d4', 'd5'\] from the base up, "
                      r"each once, got ")
    assert err.field == "serial.chain_order"


@pytest.mark.parametrize("key,value,match", [
    ("limbs", True, r"limbs: missing or not an array of tables"),
    ("limbs", [], r"limbs: the parallel module must have exactly 3 limbs \(z, psi, theta\), got 0"),
    ("serial", [1, 2], r"serial: must be a table, got list"),
    ("platform", "up", r"platform: must be a table, got str"),
])
def test_table_of_wrong_type(raw, key, value, match):
    raw[key] = value
    _fails(raw, match)


def test_error_list_and_names_of_wrong_type(raw):
    r = copy.deepcopy(raw)
    r["limbs"][0]["errors"] = ["x y", 3, "x", "x", "x"]
    _fails(r, r"limbs\[0\]\.errors: must be a list of strings, one per local frame")
    r = copy.deepcopy(raw)
    r["limbs"][1]["name"] = 2
    _fails(r, r"limbs\[1\]\.name: must be a string, got int 2")
    r = copy.deepcopy(raw)
    r["joint_limits"]["universal_deg"] = [39.0, "52"]
    _fails(r, r"joint_limits\.universal_deg: must be a number or \[first_axis, second_axis\] in \(0, 180\] deg")


# ---------------------------------------------------------------------------------------
# 2. numbers that do not fit a float, norms that overflow, magnitudes out of bounds
# ---------------------------------------------------------------------------------------


def test_integer_literal_of_400_digits(raw):
    raw["limbs"][0]["link_length_m"] = 10**400
    _fails(raw, r"limbs\[0\]\.link_length_m: must be a finite number in m, got an integer of about 401 digits "
                r"\(too large for a float\)")
    raw["limbs"][0]["link_length_m"] = 0.316
    raw["limbs"][0]["stroke_m"] = [0, 10**400]
    _fails(raw, r"limbs\[0\]\.stroke_m: must be \[min, max\] in m, got \[0, 1000000000")
    raw["limbs"][0]["stroke_m"] = [0, 0.49]
    raw["limbs"][0]["base_point_m"] = [0, -(10**400), 0]
    _fails(raw, r"limbs\[0\]\.base_point_m: must be a list of 3 finite numbers")


def test_direction_whose_norm_would_overflow_is_refused_where_it_is_read(raw):
    raw["limbs"][0]["slider_axis"] = [0.0, 0.0, -1e200]
    err = _fails(raw, r"limbs\[0\]\.slider_axis: components must be within \+-1000, got \[0\.0, 0\.0, -1e\+200\]")
    assert err.field == "limbs[0].slider_axis"
    raw["limbs"][0]["slider_axis"] = [0.0, 0.0, -1e-200]  # underflows: a zero direction, not [0, 0, 0] silently
    _fails(raw, r"limbs\[0\]\.slider_axis: must be a non-zero direction, got \[0\.0, 0\.0, -1e-200\]")


def test_direction_norm_without_overflow(raw):
    raw["limbs"][0]["slider_axis"] = [0.0, 0.0, -1000.0]
    raw["serial"]["axes"][0]["direction"] = [0.0, 3e-11, 0.0]  # tiny but exact: scaled before the norm
    m = machine_from_dict(raw)
    np.testing.assert_array_equal(m.limbs[0].slider_axis, [0.0, 0.0, -1.0])
    np.testing.assert_array_equal(m.serial_axes[0].direction, [0.0, 1.0, 0.0])


@pytest.mark.parametrize("where,value,match", [
    (("limbs", 2, "link_length_m"), 1e-9, r"limbs\[2\]\.link_length_m: must be in \[1e-06, 1000\] m, got 1e-09"),
    (("limbs", 2, "link_length_m"), 5e3, r"limbs\[2\]\.link_length_m: must be in \[1e-06, 1000\] m, got 5000"),
    (("serial", "base_height_m"), 1e300, r"serial\.base_height_m: must be in \[1e-06, 1000\] m, got 1e\+300"),
    (("limbs", 1, "base_point_m"), [0.0, 2e3, 0.0], r"limbs\[1\]\.base_point_m: components must be within "
                                                    r"\+-1000 m, got \[0\.0, 2000\.0, 0\.0\]"),
    (("limbs", 0, "stroke_m"), [0.0, 1e5], r"limbs\[0\]\.stroke_m: max must be <= 1000 m, got 100000"),
    (("platform", "tool_offset_m"), 1e6, r"platform\.tool_offset_m: must be <= 1000 m, got 1e\+06"),
    (("tolerances", "sigma_fraction"), 2.0, r"tolerances\.sigma_fraction: must be in \[0, 1\], got 2"),
    (("machine", "format"), float("nan"), r"machine\.format: must be a finite number, got nan"),
])
def test_magnitudes_are_bounded(raw, where, value, match):
    t = raw
    for k in where[:-1]:
        t = t[k]
    t[where[-1]] = value
    _fails(raw, match)


# ---------------------------------------------------------------------------------------
# 3. empty or partial per-frame error lists
# ---------------------------------------------------------------------------------------


def test_all_empty_error_lists_are_refused(raw):
    r = copy.deepcopy(raw)
    r["limbs"][1]["errors"] = ["", "", "", "", ""]
    _fails(r, r"limbs\[1\]\.errors: every frame is empty: keep at least one error component in the chain "
              r"\(omit the key to use the elimination rules\)")
    r = copy.deepcopy(raw)
    r["serial"]["errors"] = ["", "", ""]
    _fails(r, r"serial\.errors: every frame is empty")


def test_partly_empty_error_lists_work_end_to_end(raw, tmp_path, capsys):
    raw["limbs"][1]["errors"][2] = ""
    raw["serial"]["errors"][1] = " "
    path = write_machine(tmp_path / "partial.toml", raw)
    m = load_machine(path)
    assert m.limbs[1].errors[2] == () and m.serial_errors[1] == ()
    code, out, err = run(capsys, "ik", path, "--pose", POSE, "--json")
    assert code == 0 and err == "" and json.loads(out)["reachable"] is True
    code, out, err = run(capsys, "accuracy", path, "--workspace", "orientation", "--method", "exact", "--grid", "3",
                         "--out", str(tmp_path / "o"), "--quiet", "--no-plot", "--json")
    assert code == 0 and err == "" and json.loads(out)["evaluated"] > 0


# ---------------------------------------------------------------------------------------
# 4. names: unique across limbs and the serial chain, no control characters
# ---------------------------------------------------------------------------------------


def test_limb_named_like_the_serial_chain(raw):
    raw["limbs"][1]["name"] = "4"
    _fails(raw, r"bad\.toml: limbs: limb names must differ from each other and from the serial module's '4' "
                r"\(error names are dx_<name>_<frame>\), got \['1', '4', '3'\]")


def test_duplicate_limb_and_axis_names(raw):
    r = copy.deepcopy(raw)
    r["limbs"][2]["name"] = "1"
    _fails(r, r"limbs: limb names must differ .* got \['1', '2', '1'\]")
    r = copy.deepcopy(raw)
    r["serial"]["axes"][1]["name"] = "d4"
    _fails(r, r"serial\.axes: axis names must differ from each other and from d1\.\.d3, got \['d4', 'd4'\]")


@pytest.mark.parametrize("where,name,match", [
    (("limbs", 0, "name"), "1\n", r"limbs\[0\]\.name: must not contain control characters, got '1\\n'"),
    (("limbs", 0, "name"), "1-a", r"limbs\[0\]\.name: must be 1 to 16 letters and digits \(it is part of error "
                                  r"names\), got '1-a'"),
    (("serial", "axes", 0, "name"), "d4\x1b[31m", r"serial\.axes\[0\]\.name: must not contain control characters, "
                                                 r"got 'd4\\x1b\[31m'"),
    (("serial", "axes", 0, "name"), "", r"serial\.axes\[0\]\.name: must be a letter then up to 15 letters"),
    (("machine", "name"), "HKMU\u2028", r"machine\.name: must not contain control characters, got 'HKMU\\u2028'"),
])
def test_names_without_control_characters(raw, where, name, match):
    t = raw
    for k in where[:-1]:
        t = t[k]
    t[where[-1]] = name
    _fails(raw, match)


def test_notes_may_have_lines_and_tolerance_names_are_matched_in_full(raw):
    raw["machine"]["notes"] = "line one\n\tline two"
    assert machine_from_dict(raw).notes.count("\n") == 1
    raw["tolerances"]["errors"] = {"dx_1_1\n": 1e-5}
    _fails(raw, r"tolerances\.errors\.'dx_1_1\\n': not an error name \(expected e\.g\. dx_1_1, dpsi_4_2, dw_3_1\)")


def test_names_are_text_not_markup(raw, tmp_path, capsys):
    raw["machine"]["name"] = "[/x] unit [bold]"  # rich markup in a name is printed, not interpreted
    path = write_machine(tmp_path / "markup.toml", raw)
    code, out, err = run(capsys, "info", path)
    assert code == 0 and err == "" and "[/x] unit [bold]" in out
    raw["machine"]["name"] = "cost $x^{$"  # figure titles carry the name: matplotlib would parse it
    _fails(raw, r"machine\.name: must not contain '\$' \(figure titles would read it as mathematics\), "
                r"got 'cost \$x\^\{\$'")


def test_control_characters_in_keys_are_shown_escaped_on_one_line(raw):
    raw["limbs"][0]["name\n\x1b"] = "1"
    err = _fails(raw, r"limbs\[0\]\.'name\\n\\x1b': unknown key \(allowed: base_point_m, errors, ")
    assert "\x1b" not in str(err)


def test_error_messages_are_one_printable_line():
    e = HkmuError("a\nb.toml", "x\ty", "must be  \x00 ok")
    assert str(e) == "a\\nb.toml: x\\ty: must be \\x00 ok" and e.source == "a\nb.toml"
    assert str(UsageError("--grid", "must be in [2, 101], got 401")) == "--grid: must be in [2, 101], got 401"


# ---------------------------------------------------------------------------------------
# 5. pathological files: deep nesting, FIFO, /dev/zero, directories, encodings, size
# ---------------------------------------------------------------------------------------


def _load_fails(path, match):
    with pytest.raises(MachineFileError, match=match) as exc:
        load_machine(path)
    assert "\n" not in str(exc.value)


def test_deep_nesting_is_one_line(tmp_path):
    f = tmp_path / "deep.toml"
    f.write_text("x = " + "[" * 3000 + "]" * 3000 + "\n")
    _load_fails(f, r"deep\.toml: not valid TOML \(arrays or tables nested too deeply\)")


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="needs FIFOs")
def test_fifo_and_devices_are_refused_without_reading(tmp_path):
    fifo = tmp_path / "machine.toml"
    os.mkfifo(fifo)
    result = {}

    def load():
        try:
            load_machine(fifo)
        except MachineFileError as exc:
            result["msg"] = str(exc)

    t = threading.Thread(target=load, daemon=True)
    t.start()
    t.join(10)
    assert not t.is_alive(), "load_machine blocked on a FIFO"
    assert result["msg"] == f"{fifo}: cannot read: not a regular file (a FIFO, device or socket)"
    _load_fails("/dev/zero", r"^/dev/zero: cannot read: not a regular file \(a FIFO, device or socket\)$")
    _load_fails(tmp_path, r": cannot read: a directory, not a regular file")


def test_non_utf8_byte_names_file_offset_and_line(tmp_path):
    text = reference_machine_path().read_bytes()
    offset = text.index(b"link_length_m")
    f = tmp_path / "latin1.toml"
    f.write_bytes(text[:offset] + b"\xe9" + text[offset:])
    line = text[:offset].count(b"\n") + 1
    _load_fails(f, rf"latin1\.toml: cannot read: not UTF-8 text \(byte 0xe9 at offset {offset}, "
                   rf"line {line}\)")


def test_byte_order_mark_is_accepted_and_size_is_capped(tmp_path):
    f = tmp_path / "bom.toml"
    f.write_bytes(b"\xef\xbb\xbf" + reference_machine_path().read_bytes())
    assert load_machine(f).reference_dimensions() is not None
    big = tmp_path / "big.toml"
    big.write_bytes(reference_machine_path().read_bytes() + b"#" * MAX_FILE_BYTES)
    _load_fails(big, r"big\.toml: cannot read: larger than 1,048,576 bytes \(not a machine or tolerance "
                     r"file\)")


def test_raw_newline_in_a_key_is_a_toml_error(tmp_path):
    f = tmp_path / "nl.toml"
    f.write_text(reference_machine_path().read_text().replace('name = "1"', 'na\nme = "1"', 1))
    _load_fails(f, r"nl\.toml: not valid TOML \(.*line \d+")


def test_machine_that_cannot_assemble_at_home(raw):
    for limb in raw["limbs"]:
        limb["link_length_m"] = 0.01  # shorter than |A_i - B_i| horizontally: the links never close
    _fails(raw, r"limbs\[0\]\.stroke_m: limb 1 cannot reach mid stroke at psi = theta = 0 \(check the link "
                r"lengths, strokes and points of the limbs\)")


def test_tolerance_files(tmp_path, machine):
    f = tmp_path / "t.csv"
    f.write_bytes(b"dx_1_1,1e-5\n\x00\n")
    with pytest.raises(MachineFileError, match=r"t\.csv: line 2: expected 'name,tolerance', got '\\x00'"):
        load_tolerances(machine, f)
    f.write_text("dx_1_1,1e300\n")
    with pytest.raises(MachineFileError, match=r"t\.csv: line 1: tolerance must be in \[0, 0\.01\] m, got '1e300'"):
        load_tolerances(machine, f)
    f.write_text("dpsi_1_1,6\n")
    with pytest.raises(MachineFileError, match=r"line 1: tolerance must be in \[0, 5\] deg, got '6'"):
        load_tolerances(machine, f)
    g = tmp_path / "t.toml"
    g.write_text("[tolerances]\nposition_m = 1e300\n")
    with pytest.raises(MachineFileError, match=r"t\.toml: tolerances\.position_m: must be <= 0\.01 m \(a tolerance "
                                               r"of the first-order model\), got 1e\+300"):
        load_tolerances(machine, g)


# ---------------------------------------------------------------------------------------
# 6. output paths: checked before any work; a user's file is never moved or overwritten
# ---------------------------------------------------------------------------------------


ACC = ["accuracy", "--workspace", "orientation", "--method", "exact", "--grid", "3", "--quiet"]
OUT_COMMANDS = [
    (ACC + ["--out"], "--out"),
    (["workspace", "--quiet", "--step-deg", "10", "--out"], "--out"),
    (["identify", "--method", "projection", "--quiet", "--out"], "--out"),
    (["reproduce", "--quick", "--quiet", "--out"], "--out"),
    (["model", "--pose", POSE, "--save"], "--save"),
]


def _snapshot(root):
    return sorted((str(p.relative_to(root)), p.read_bytes() if p.is_file() else None) for p in root.rglob("*"))


@pytest.mark.parametrize("argv,arg", OUT_COMMANDS, ids=[a[0][0] for a in OUT_COMMANDS])
def test_output_is_a_regular_file(capsys, tmp_path, argv, arg):
    f = tmp_path / ("user.npy" if arg == "--save" else "user")
    f.write_text("the user's data")
    target = f if arg != "--save" else tmp_path / "user.npy" / "J.npy"
    before = _snapshot(tmp_path)
    code, out, err = run(capsys, *argv, str(target))
    expected = (f"{arg}: {target}: exists and is not a folder" if arg != "--save" else
                f"{arg}: {target}: lies under {f}, which is not a folder")
    assert code == 2 and out == "" and one_error_line(err, expected)
    assert _snapshot(tmp_path) == before  # nothing written, renamed or removed


@pytest.mark.parametrize("argv,arg", OUT_COMMANDS, ids=[a[0][0] for a in OUT_COMMANDS])
def test_output_under_a_file_and_under_proc(capsys, tmp_path, argv, arg):
    f = tmp_path / "file"
    f.write_text("x")
    code, _, err = run(capsys, *argv, str(f / "sub" / "J.csv"))
    assert code == 2 and one_error_line(err, f"{arg}: {f / 'sub' / 'J.csv'}: lies under {f}, which is not a folder")
    if os.path.isdir("/proc"):
        code, _, err = run(capsys, *argv, "/proc/hkmu-out/J.csv")
        assert code == 2 and one_error_line(err, f"{arg}: /proc/hkmu-out/J.csv: cannot write in /proc (")
    assert [p.name for p in tmp_path.iterdir()] == ["file"]


@pytest.mark.skipif(hasattr(os, "geteuid") and os.geteuid() == 0, reason="root may write in read-only folders")
def test_output_under_a_read_only_folder(capsys, tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        code, _, err = run(capsys, *ACC, "--out", str(ro / "o"))
        assert code == 2 and one_error_line(err, f"--out: {ro / 'o'}: cannot write in {ro} (Permission denied)")
    finally:
        ro.chmod(0o755)


def test_save_refuses_devices_and_folders(capsys, tmp_path):
    code, _, err = run(capsys, "model", "--pose", POSE, "--save", "/dev/null")
    assert code == 2 and one_error_line(err, "--save: /dev/null: exists and is not a regular file")
    d = tmp_path / "J.npy"
    d.mkdir()
    code, _, err = run(capsys, "model", "--pose", POSE, "--save", str(d))
    assert code == 2 and one_error_line(err, f"--save: {d}: exists and is not a regular file")


def test_accuracy_refuses_a_folder_in_place_of_an_output_file(capsys, tmp_path):
    (tmp_path / "orientation_grid.csv").mkdir()
    code, _, err = run(capsys, *ACC, "--out", str(tmp_path))
    assert code == 2 and one_error_line(err, f"--out: {tmp_path / 'orientation_grid.csv'}: exists and is not a "
                                             "regular file")


def test_atomic_write_failure_is_one_line(tmp_path):
    (tmp_path / "f").write_text("x")
    with pytest.raises(HkmuError, match=r"f/a\.txt: cannot write \(") as exc:
        report.atomic_write(tmp_path / "f" / "a.txt", lambda f: f.write("y"))
    assert "\n" not in str(exc.value)


def _fake_study(machine, out, settings, progress, paper):
    (out / "summary.json").write_text("{}")
    (out / "report.html").write_text("new")
    return {}


def test_reproduce_refuses_a_folder_that_is_not_a_report(capsys, tmp_path, monkeypatch):
    monkeypatch.setattr(report.study, "_run_study", _fake_study)
    home = tmp_path / "home"
    home.mkdir()
    (home / "thesis.tex").write_text("years of work")
    code, _, err = run(capsys, "reproduce", "--quiet", "--json", "--out", str(home))
    assert code == 2 and one_error_line(err, f"--out: {home}: exists and is not an hkmu report (it would be "
                                             "replaced); name a new or empty folder")
    assert (home / "thesis.tex").read_text() == "years of work"
    with pytest.raises(UsageError, match="out_dir: .* exists and is not an hkmu report"):
        report.reproduce(None, home)


def test_reproduce_replaces_only_its_own_report(capsys, tmp_path, monkeypatch):
    monkeypatch.setattr(report.study, "_run_study", _fake_study)
    out = tmp_path / "study"
    out.mkdir()
    (out / "report.html").write_text("old")
    user_old = tmp_path / ".study.old"  # the name earlier versions used for the previous report
    user_old.mkdir()
    (user_old / "keep.txt").write_text("mine")
    code, _, err = run(capsys, "reproduce", "--quiet", "--json", "--out", str(out))
    assert code == 0 and err == ""
    assert (out / "report.html").read_text() == "new"
    assert (user_old / "keep.txt").read_text() == "mine"
    assert sorted(p.name for p in tmp_path.iterdir()) == [".study.old", "study"]


# ---------------------------------------------------------------------------------------
# 7. interrupts and temporary folders
# ---------------------------------------------------------------------------------------


def test_ctrl_c_is_one_line_exit_130_and_removes_the_temporary_folder(capsys, tmp_path, monkeypatch):
    def interrupted(machine, out, *a):
        (out / "partial.png").write_bytes(b"half")
        raise KeyboardInterrupt

    monkeypatch.setattr(report.study, "_run_study", interrupted)
    out = tmp_path / "study"
    out.mkdir()
    (out / "summary.json").write_text("previous")
    code, stdout, err = run(capsys, "reproduce", "--quiet", "--out", str(out))
    assert code == cli_common.EXIT_INTERRUPTED == 130 and stdout == "" and err == "hkmu: interrupted\n"
    assert [p.name for p in tmp_path.iterdir()] == ["study"]
    assert (out / "summary.json").read_text() == "previous"


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_stale_temporary_folders_of_killed_runs_are_removed(capsys, tmp_path, monkeypatch):
    monkeypatch.setattr(report.study, "_run_study", _fake_study)
    dead = tmp_path / f".study{report.TMP_TAG}{_dead_pid()}-abcd1234"
    live = tmp_path / f".study{report.TMP_TAG}{os.getppid()}-efgh5678"  # a running process (the parent)
    other = tmp_path / f".other{report.TMP_TAG}{_dead_pid()}-ijkl9012"  # another output's: not ours to judge
    mine = tmp_path / ".study.hkmu-tmp-notes"  # not of our naming (no process id)
    for d in (dead, live, other, mine):
        d.mkdir()
        (d / "f").write_text("x")
    code, _, _ = run(capsys, "reproduce", "--quiet", "--json", "--out", str(tmp_path / "study"))
    assert code == 0
    assert not dead.exists() and live.exists() and other.exists() and mine.exists()


def _spawn_reproduce(out):
    """``hkmu reproduce --quick`` as a user runs it, its figures drawn by a forked child (and two stages
    in children of their own), with Ctrl-C's default disposition: a shell's background job (``... &``)
    starts with SIGINT ignored, the tests with it, and a command started from them would rightly
    ignore the SIGINT these tests send (a caught signal is reset to the default in the new program,
    an ignored one stays ignored)."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONWARNINGS"}  # what a user sees
    ignored = signal.getsignal(signal.SIGINT) == signal.SIG_IGN
    if ignored:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        return subprocess.Popen([sys.executable, "-m", "hkmu.cli", "reproduce", "--quick", "--quiet", "--out",
                                 str(out), "--processes", "1"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    finally:
        if ignored:
            signal.signal(signal.SIGINT, signal.SIG_IGN)


def _children_of(pid: int) -> list[int]:
    """The processes whose parent is ``pid`` (Linux ``/proc``; none elsewhere)."""
    out = []
    for stat in glob.glob("/proc/[0-9]*/stat"):
        try:
            with open(stat) as f:
                state_and_ppid = f.read().rsplit(")", 1)[1].split()[:2]
        except OSError:  # gone meanwhile
            continue
        if int(state_and_ppid[1]) == pid:
            out.append(int(stat.split("/")[2]))
    return out


def _wait_inside_the_study(p, out, children: bool):
    """Until the study's folder exists (and, ``children``, the study's first children: the stages
    that run alone): the pattern of its folder."""
    deadline = time.monotonic() + 60
    pattern = str(out.parent / f".{out.name}{report.TMP_TAG}*")
    while (not glob.glob(pattern) or (children and not _children_of(p.pid))) and p.poll() is None \
            and time.monotonic() < deadline:
        time.sleep(0.02)
    time.sleep(0.2)  # inside the study
    assert p.poll() is None and glob.glob(pattern), "the study did not start"
    return pattern


SIGNALS = [(signal.SIGINT, 130, "hkmu: interrupted\n"), (signal.SIGTERM, 143, "hkmu: terminated\n")]


@pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")
@pytest.mark.parametrize("sig,code,line", SIGNALS)
def test_signal_during_reproduce_in_a_real_process(tmp_path, sig, code, line):
    """A real ``hkmu reproduce --quick`` process, started here (one started beside the other signal's
    test had at times finished its study by the time that test was done) and signalled inside its study."""
    out = tmp_path / "study"
    p = _spawn_reproduce(out)
    try:
        _signalled_inside_the_study(p, out, sig, code, line)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()


def _signalled_inside_the_study(p, out, sig, code, line):
    pattern = _wait_inside_the_study(p, out, children=sig == signal.SIGINT)
    children = _children_of(p.pid)
    assert children or sig != signal.SIGINT or not CAN_FORK
    p.send_signal(sig)
    stdout, stderr = p.communicate(timeout=60)
    assert (p.returncode, stdout, stderr) == (code, "", line), stderr[-2000:]
    assert not glob.glob(pattern) and not out.exists()
    for pid in children:  # killed and reaped by the study before it exited
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)


@pytest.mark.parametrize("code", [0, 2, 130, 143])
def test_the_command_leaves_with_mains_code(monkeypatch, code):
    """``hkmu`` (``cli.run``) exits with :func:`main`'s code; after an interruption by ``os._exit``, its
    streams flushed (the real processes above: with SIGINT's -2 otherwise, at times)."""
    import hkmu.cli.app as cli

    def leave(c):
        raise SystemExit(f"os._exit({c})")

    monkeypatch.setattr(cli, "main", lambda: code)
    monkeypatch.setattr(cli.os, "_exit", leave)
    with pytest.raises(SystemExit) as e:
        cli.run()
    assert e.value.code == (f"os._exit({code})" if code in (130, 143) else code)


# ---------------------------------------------------------------------------------------
# 8. numerical failures are results or one clear line, never a LinAlgError text
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("pose", ["0,0,0,0,1e20", "0,0,1e300,-1e300,0.3", "0,0,0,0,2"])
def test_far_poses_are_not_reachable_results(capsys, pose):
    code, out, err = run(capsys, "ik", "--pose", pose, "--json")
    assert code == 0 and err == ""
    data = json.loads(out)
    assert data["reachable"] is False and data["reason"]
    code, out, err = run(capsys, "ik", "--pose", pose)
    assert code == 0 and err == "" and "not reachable" in out


def _singular(*a, **k):
    raise np.linalg.LinAlgError("Singular matrix")


def test_singular_pose_is_a_result_of_ik_and_one_line_elsewhere(capsys, tmp_path, monkeypatch):
    from hkmu.model.errors import ErrorModel

    monkeypatch.setattr(ErrorModel, "_closure_solve", _singular)  # J_e not invertible at every pose
    code, out, err = run(capsys, "ik", "--pose", POSE, "--json")
    data = json.loads(out)
    assert code == 0 and err == "" and data["near_singular"] is True and data["condition_number"] is None
    code, out, err = run(capsys, "ik", "--pose", POSE)
    assert code == 0 and "a singular pose: J_e is not invertible" in out
    code, _, err = run(capsys, "model", "--pose", POSE)
    assert code == 2 and one_error_line(err, "--pose: J_e is singular or not finite at this pose: the error map "
                                             "does not exist there")
    code, _, err = run(capsys, *ACC, "--out", str(tmp_path / "o"))
    assert code == 2 and one_error_line(err, "<shipped>/hkmu_2pru_prs_xy.toml: orientation grid: contains a pose "
                                             "where J_e is singular (not invertible) or not finite")
    assert "Singular matrix" not in err and not (tmp_path / "o").exists()


def test_model_far_outside_is_one_line(capsys):
    code, _, err = run(capsys, "model", "--pose", "0,0,0,0,1e20", "--allow-unreachable", "--json")
    assert code == 2 and one_error_line(err, "--pose: J_e is singular or not finite at this pose")


def test_huge_tolerances_are_refused_at_the_boundary(capsys, tmp_path, raw):
    raw["tolerances"]["angle_deg"] = {"parallel": 1e300, "serial": 0.02}
    path = write_machine(tmp_path / "tol.toml", raw)
    code, _, err = run(capsys, *ACC, path, "--out", str(tmp_path / "o"))
    assert code == 2 and one_error_line(err, f"{path}: tolerances.angle_deg.parallel: must be <= 5 deg (a tolerance "
                                             "of the first-order model), got 1e+300")


# ---------------------------------------------------------------------------------------
# 9. sizes are bounded (and the bounds are in --help)
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("argv,line", [
    (["validate", "--poses", "100000000"], "--poses: must be in [1, 500], got 100,000,000"),
    (ACC[:5] + ["--grid", "401"], "--grid: must be in [2, 101], got 401"),
    (["accuracy", "--workspace", "position", "--samples", "0"], "--samples: must be in [1, 2,000,000], got 0"),
    (["accuracy", "--workspace", "position", "--grid", "101", "--samples", "2000000"],
     "--samples: 2,000,000 samples x 30,603 poses (--grid 101) exceed 1e+10"),
    (["accuracy", "--workspace", "position", "--chunk", "100000"], "--chunk: must be in [1, 1,024], got 100,000"),
    (["compensate", "--workspace", "position", "--grid", "101"], "--grid: must be in [2, 61], got 101"),
    (["reproduce", "--samples", "1000000000"], "--samples: must be in [1, 2,000,000], got 1,000,000,000"),
    (["reproduce", "--processes", "-1"], "--processes: must be in [0, 64], got -1"),
    (["workspace", "--step-deg", "0.001"], f"--step-deg: a grid of {scan_size(step_deg=0.001):,} poses is too fine "
                                           "(at most 20,000,000); use larger steps"),
    (["workspace", "--step-m", "nan"], "--step-m: must be > 0 and <= 0.6 m, got nan"),
    (["model", "--pose", POSE, "--tool-offset", "1e300"], "--tool-offset: must be in [0, 1,000] m, got 1e+300"),
])
def test_size_arguments_are_bounded(capsys, tmp_path, argv, line):
    code, out, err = run(capsys, *argv)
    assert code == 2 and out == "" and one_error_line(err, line)


def test_bounds_are_in_the_help(capsys):
    for command, text in (("accuracy", "2..101"), ("validate", "1..500"), ("compensate", "2..61"),
                          ("workspace", "20,000,000 poses"), ("reproduce", "1..2,000,000")):
        with pytest.raises(SystemExit):
            main([command, "--help"])
        assert text in " ".join(capsys.readouterr().out.split()), command


# ---------------------------------------------------------------------------------------
# 10. messages: no warnings before an error line, argparse errors on one line, bugs keep tracebacks
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("argv,line", [
    (["accuracy", "--workspace", "orientation", "--grid", "x"], "--grid: invalid int value: 'x' (see hkmu accuracy "
                                                                "--help)"),
    (["accuracy"], "--workspace: required (see hkmu accuracy --help)"),
    (["ik", "--pose", POSE, "--frobnicate"], "--frobnicate: unrecognized argument (see hkmu --help)"),
    (["frob"], "COMMAND: invalid choice: 'frob' (choose from "),
    ([], "COMMAND: missing; one of machines, info, ik, "),
    (["validate", "--seed", "-1"], "--seed: must be an integer in [0, 2^63), got -1"),
    (["identify", "--method", "best\nguess"], "--method: invalid choice: 'best\\nguess' (choose from "),
])
def test_usage_errors_are_one_line(capsys, argv, line):
    code, out, err = run(capsys, *argv)
    assert code == 2 and out == "" and one_error_line(err, line)


def test_no_runtime_warning_before_or_instead_of_a_result(capsys, tmp_path, raw):
    raw["limbs"][0]["stroke_m"] = [0.0, 0.05]  # most of the grid unreachable: NaN handled, no warning
    path = write_machine(tmp_path / "short.toml", raw)
    code, _, err = run(capsys, *ACC, path, "--out", str(tmp_path / "o"), "--no-plot")  # warnings would be in err
    assert code == 2 and one_error_line(err, f"{path}: workspace: no pose of the orientation grid is reachable")
    for pose in ("0,0,0,0,2", "60,60,0,0,0.3", "0,0,0,0,-5"):
        code, _, err = run(capsys, "ik", path, "--pose", pose)
        assert code == 0 and err == ""


def test_unreachable_study_grids_are_one_line_in_every_study(capsys, tmp_path, raw):
    for limb in raw["limbs"]:
        limb["stroke_m"] = [0.0, 0.01]  # the head cannot lower the platform to any study plane
    path = write_machine(tmp_path / "short.toml", raw)
    for argv, line in ((["identify", "--method", "projection", "--quiet"], "workspace: no pose of the orientation "
                                                                           "or position grid is reachable"),
                       (["compensate", "--workspace", "position", "--method", "exact", "--grid", "3", "--quiet"],
                        "workspace: no pose of the position grid is reachable"),
                       (["reproduce", "--quick", "--quiet", "--out", str(tmp_path / "r")],
                        "workspace: no pose of the orientation grid is reachable"),
                       (["validate", "--poses", "2", "--quiet"], "workspace: fewer than 2 reachable poses found")):
        code, _, err = run(capsys, argv[0], path, *argv[1:])
        assert code == 2 and one_error_line(err, f"{path}: {line}"), argv
    assert [p.name for p in tmp_path.iterdir()] == ["short.toml"]


def test_zero_tolerances_give_undefined_ratios_not_warnings(capsys, tmp_path, raw):
    raw["tolerances"]["zero_offset_m"] = 0.0  # the zero offsets have no size: their linear prediction is 0
    path = write_machine(tmp_path / "zero.toml", raw)
    code, out, err = run(capsys, "validate", path, "--poses", "2", "--quiet", "--json")
    assert code == 0 and err == ""  # the 0 / 0 ratios are undefined (JSON null), not a printed RuntimeWarning
    assert set(json.loads(out)["tolerance_sized"]) >= {"max_rel_single", "max_rel_combined"}


def test_genuine_bugs_keep_their_traceback(monkeypatch):
    def bug(args):
        raise ValueError("a bug, not bad input")

    monkeypatch.setattr(cli_geometry, "cmd_info", bug)
    with pytest.raises(ValueError, match="a bug, not bad input"):
        main(["info"])
