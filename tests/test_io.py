"""hkmu.core.files: CSV, JSON, matrices, atomic files and folders (the one home of the output)."""

import csv
import io
import json
import math
import os

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from hkmu.calibration.measurement import write_commands
from hkmu.core import files
from hkmu.core.exceptions import HkmuError
from hkmu.io.tables import PAPER_COMPARISON_HEADER, paper_comparison_rows

text_cells = st.text(alphabet=st.characters(blacklist_categories=("Cs",), blacklist_characters="\r\x00"), max_size=12)


def _parse(text: str) -> list[list[str]]:
    return list(csv.reader(io.StringIO(text)))


# ---------------------------------------------------------------------------------------
# CSV
# ---------------------------------------------------------------------------------------


@given(st.lists(st.floats(allow_nan=False, allow_infinity=False), min_size=1, max_size=6))
def test_floats_read_back_to_the_same_float(values):
    rows = _parse(files.csv_text(["v"], [[v] for v in values]))
    assert [float(r[0]) for r in rows[1:]] == values


@given(st.lists(st.lists(text_cells, min_size=3, max_size=3), min_size=1, max_size=5))
def test_any_text_reads_back_as_written(rows):
    """Commas, quotes and newlines inside a field are quoted: the file stays a rectangle."""
    header = ["a, with comma", 'b "quoted"', "c"]
    parsed = _parse(files.csv_text(header, rows))
    assert parsed == [header] + rows


def test_cells_and_comments():
    text = files.csv_text(["n", "x", "flag", "missing", "np"], [[3, 0.1, True, None, np.float64(2.5)]],
                          comments=["machine: m.toml", ""])
    assert text == "# machine: m.toml\n#\nn,x,flag,missing,np\n3,0.1,1,,2.5\n"


def test_a_row_of_the_wrong_width_is_refused():
    with pytest.raises(ValueError, match="row 2 has 2 fields, the header 3"):
        files.csv_text(["a", "b", "c"], [[1, 2, 3], [1, 2]])


def test_the_commands_csv_keeps_its_bytes(tmp_path):
    """The commands CSV is a contract read by other programs: header, number format and quoting."""
    d = np.array([[0.1, 0.2, 1 / 3, -0.01, 0.0]])
    path = write_commands(tmp_path / "c.csv", d, {"reachable": ["0"], "reason": ["d4 beyond stroke, by 1 mm"]},
                          ["hkmu test"])
    assert path.read_text() == ("# hkmu test\nd1_m,d2_m,d3_m,d4_m,d5_m,reachable,reason\n"
                                "0.1,0.2,0.3333333333333333,-0.01,0.0,0,\"d4 beyond stroke, by 1 mm\"\n")


def test_the_paper_comparison_rows_have_the_header_width():
    cmp = {"rows": [{"name": "dx_1_1", "ours": "compensable", "paper": None, "agree": False, "kind": "translation",
                     "direction_home": [1.0, 0.0, -0.5], "reason": "a, b"}]}
    parsed = _parse(files.csv_text(PAPER_COMPARISON_HEADER, paper_comparison_rows(cmp)))
    assert parsed[1] == ["dx_1_1", "compensable", "", "0", "translation", "1 0 -0.5", "a, b"]


# ---------------------------------------------------------------------------------------
# JSON
# ---------------------------------------------------------------------------------------


def _strict(text: str):
    def refuse(name):
        raise ValueError(f"not JSON: {name}")

    return json.loads(text, parse_constant=refuse)


def test_json_is_strict_with_undefined_values_as_null():
    obj = {"a": math.nan, "b": [np.float64(1.5), np.inf, -np.inf], "c": np.arange(3), "d": np.int64(7),
           "e": {"f": float("nan")}, "path": files.Path("x/y")}
    assert _strict(files.json_text(obj)) == {"a": None, "b": [1.5, None, None], "c": [0, 1, 2], "d": 7,
                                             "e": {"f": None}, "path": "x/y"}


@given(st.floats(allow_nan=False, allow_infinity=False))
def test_json_floats_read_back_exactly(x):
    assert _strict(files.json_text({"x": x}))["x"] == x


def test_unknown_objects_are_a_bug_not_a_silent_string():
    with pytest.raises(TypeError):
        files.json_text({"x": object()})


# ---------------------------------------------------------------------------------------
# matrices
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("suffix", [".npy", ".csv", ".mat"])
def test_matrices_read_back(tmp_path, suffix):
    rng = np.random.default_rng(0)
    J = rng.normal(size=(6, 4)) * 10.0 ** rng.integers(-8, 3, size=(6, 4))
    names, rows = ["dx_1_1", "dy_1_1", "dz_1_1", "dw_4_1"], ["dx", "dy", "dz", "dpsi", "dtheta", "dphi"]
    path = files.save_matrix(tmp_path / f"J{suffix}", J, names, rows)
    if suffix == ".npy":
        back = np.load(path)
    elif suffix == ".csv":
        table = _parse(path.read_text())
        assert table[0] == ["row"] + names and [r[0] for r in table[1:]] == rows
        back = np.array([[float(v) for v in r[1:]] for r in table[1:]])
    else:
        from scipy.io import loadmat

        back = loadmat(path)["J"]
    assert np.array_equal(back, J)


def test_an_unknown_matrix_type_is_refused(tmp_path):
    with pytest.raises(ValueError, match="unsupported"):
        files.save_matrix(tmp_path / "J.txt", np.eye(2), ["a", "b"], ["r", "s"])


# ---------------------------------------------------------------------------------------
# atomic files and folders
# ---------------------------------------------------------------------------------------


def test_a_failed_write_leaves_the_previous_file_and_no_temporary(tmp_path):
    target = tmp_path / "out.csv"
    target.write_text("previous")

    def half(f):
        f.write("half")
        raise RuntimeError("disk gone")

    with pytest.raises(RuntimeError, match="disk gone"):
        files.atomic_write(target, half)
    assert target.read_text() == "previous" and [p.name for p in tmp_path.iterdir()] == ["out.csv"]


def test_written_files_get_the_usual_permissions(tmp_path):
    mask = os.umask(0o022)
    try:
        path = files.write_text(tmp_path / "a.txt", "x")
    finally:
        os.umask(mask)
    assert path.stat().st_mode & 0o777 == 0o644


def test_a_file_where_a_folder_is_needed_is_one_line(tmp_path):
    (tmp_path / "f").write_text("x")
    with pytest.raises(HkmuError, match=r"f/a\.json: cannot write \("):
        files.write_json(tmp_path / "f" / "a.json", {})


def test_a_folder_replaces_the_previous_one_only_when_complete(tmp_path):
    out = tmp_path / "report"
    out.mkdir()
    (out / "summary.json").write_text("old")
    with pytest.raises(KeyboardInterrupt), files.replaced_dir(out) as tmp:
        (tmp / "summary.json").write_text("half")
        raise KeyboardInterrupt
    assert (out / "summary.json").read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["report"]
    with files.replaced_dir(out) as tmp:
        (tmp / "summary.json").write_text("new")
        assert tmp.parent == tmp_path and tmp.name.startswith(f".report{files.TMP_TAG}{os.getpid()}-")
    assert (out / "summary.json").read_text() == "new" and [p.name for p in tmp_path.iterdir()] == ["report"]
