"""Built machines: the [actual_errors] table, drawing, writing, showing (hkmu.calibration.built, hkmu draw,
hkmu info)."""

import json
import math
import tomllib

import numpy as np
import pytest

from hkmu.calibration.built import (
    MAX_TOLERANCE_MULTIPLE,
    BuiltMachine,
    actual_errors_lines,
    draw,
    load_built_machine,
    nominal,
    parse_actual_errors,
    with_actual_errors,
    write_built_machine,
)
from hkmu.cli.app import main
from hkmu.core.exceptions import UsageError
from hkmu.geometry.machine import MachineFileError
from hkmu.geometry.machine_file import load_machine, reference_machine_path
from hkmu.model.errors import ErrorModel
from hkmu.statistics.accuracy import draw_samples

REFERENCE_TEXT = reference_machine_path().read_text()


def machine_file(tmp_path, table: str, name: str = "m.toml"):
    path = tmp_path / name
    path.write_text(REFERENCE_TEXT + "\n" + table)
    return path


def test_values_in_file_units_missing_names_zero(tmp_path, machine):
    path = machine_file(tmp_path, '[actual_errors]\nclosure = "lstsq"\nnote = "hand-made"\n'
                                  "values = { dx_1_1 = 1.2e-5, dpsi_3_1 = 0.003, dw_4_1 = -8e-6 }\n")
    b = load_built_machine(path)
    names = b.names
    assert b.closure == "lstsq" and b.note == "hand-made" and b.std is None
    assert b.errors[names.index("dx_1_1")] == 1.2e-5
    assert b.errors[names.index("dpsi_3_1")] == pytest.approx(math.radians(0.003), rel=1e-15)
    assert b.errors[names.index("dw_4_1")] == -8e-6
    assert np.count_nonzero(b.errors) == 3
    assert b.file_values() == pytest.approx({"dx_1_1": 1.2e-5, "dpsi_3_1": 0.003, "dw_4_1": -8e-6}, rel=1e-15)
    # the closure can be overridden, and a file without the table is the nominal machine
    assert load_built_machine(path, closure="paper").closure == "paper"
    assert load_built_machine().is_nominal


@pytest.mark.parametrize("table,field,text", [
    ("values = { dx_9_1 = 1e-6 }", "actual_errors.values.dx_9_1", "not an error of this machine"),
    ("values = { dx_1_1 = nan }", "actual_errors.values.dx_1_1", "finite number in m"),
    ("values = { dpsi_1_1 = inf }", "actual_errors.values.dpsi_1_1", "finite number in deg"),
    ('values = { dx_1_1 = "1e-6" }', "actual_errors.values.dx_1_1", "finite number"),
    ("values = { dx_1_1 = true }", "actual_errors.values.dx_1_1", "finite number"),
    ("values = { dx_1_1 = 0.01 }", "actual_errors.values.dx_1_1", "beyond 100 times its tolerance"),
    ("values = { dpsi_3_1 = 6.0 }", "actual_errors.values.dpsi_3_1", "beyond 100 times its tolerance (0.05 deg)"),
    ('closure = "rigid"', "actual_errors.closure", "must be one of paper, lstsq"),
    ("values = 3", "actual_errors.values", "must be a table"),
    ("std = { dx_1_1 = -1e-6 }", "actual_errors.std.dx_1_1", "must be >= 0"),
    ("note = 5", "actual_errors.note", "must be a string"),
    ("value = { dx_1_1 = 1e-6 }", "actual_errors.value", "unknown key"),
])
def test_bad_tables_are_one_line_errors(tmp_path, table, field, text):
    path = machine_file(tmp_path, "[actual_errors]\n" + table + "\n")
    with pytest.raises(MachineFileError) as exc:
        load_built_machine(path)
    msg = str(exc.value)
    assert exc.value.field == field and text in msg and "\n" not in msg and msg.startswith(str(path))


def test_limit_is_inclusive_and_std_is_kept(machine):
    model = ErrorModel(machine)
    k = model.names.index("dx_1_1")
    limit = MAX_TOLERANCE_MULTIPLE * model.tolerances[k]
    b = parse_actual_errors(machine, {"values": {"dx_1_1": limit}, "std": {"dx_1_1": 1e-6}})
    assert b.errors[k] == limit and b.std[k] == 1e-6 and np.isnan(b.std).sum() == len(b.std) - 1
    with pytest.raises(MachineFileError):
        parse_actual_errors(machine, {"values": {"dx_1_1": limit * (1 + 1e-12)}})


def test_draw_is_monte_carlo_sample_zero(machine):
    b = draw(machine, seed=3)
    sigmas = ErrorModel(machine).sigmas
    assert np.array_equal(b.errors, draw_samples(sigmas, 10, 3)[0])
    assert "seed 3" in b.source and not b.is_nominal


def test_write_appends_to_the_text_and_reads_back(tmp_path, machine):
    out = tmp_path / "built.toml"
    b = draw(machine, 1)
    write_built_machine(b, out, comment="drawn for a test")
    text = out.read_text()
    assert text.startswith(REFERENCE_TEXT.rstrip("\n"))  # the input text unchanged
    assert "# drawn for a test" in text
    back = load_built_machine(out)
    np.testing.assert_allclose(back.errors, b.errors, rtol=1e-15, atol=0)
    assert back.closure == "paper" and back.source == b.source
    # drawing again over a built machine replaces its table (one table, the new values)
    b2 = draw(machine, 2)
    out2 = tmp_path / "built2.toml"
    write_built_machine(b2, out2, machine_path=out)
    text2 = out2.read_text()
    assert text2.count("[actual_errors]") == 1 and text2.count("[actual_errors.values]") == 1
    np.testing.assert_allclose(load_built_machine(out2).errors, b2.errors, rtol=1e-15, atol=0)


def test_std_written_and_read(tmp_path, machine):
    b = draw(machine, 1)
    std = np.full(len(b.errors), np.nan)
    std[:3] = [1e-6, 2e-6, math.radians(0.01)]
    calibrated = b.with_errors(b.errors * 0.5, std=std, source="calibrated")
    out = tmp_path / "cal.toml"
    write_built_machine(calibrated, out)
    back = load_built_machine(out)
    np.testing.assert_allclose(back.std[:3], std[:3], rtol=1e-14)
    assert np.isnan(back.std[3:]).all() and back.source == "calibrated"


def test_refuses_to_overwrite_the_input(tmp_path, machine):
    src = machine_file(tmp_path, "")
    before = src.read_text()
    with pytest.raises(UsageError):
        write_built_machine(draw(machine, 1), src, machine_path=src)
    assert src.read_text() == before


def test_inline_table_cannot_be_replaced(machine):
    text = 'actual_errors = { closure = "paper" }\n' + REFERENCE_TEXT
    with pytest.raises(MachineFileError) as exc:
        with_actual_errors(text, draw(machine, 1))
    assert exc.value.field == "actual_errors"


def test_built_machine_checks_its_vector(machine):
    with pytest.raises(ValueError):
        BuiltMachine(machine, np.zeros(3))
    with pytest.raises(ValueError):
        BuiltMachine(machine, np.full(94, np.nan))
    with pytest.raises(ValueError):
        nominal(machine, "rigid")


def test_info_shows_the_actual_errors(tmp_path, capsys, machine):
    out = tmp_path / "built.toml"
    write_built_machine(draw(machine, 1), out)
    lines = actual_errors_lines(load_machine(out))
    assert lines[0].startswith("Actual errors (paper closure): 94 of 94 nonzero")
    assert actual_errors_lines(machine) == []
    assert main(["info", str(out), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["actual_errors"]["n_nonzero"] == 94 and len(data["actual_errors"]["values"]) == 94
    assert main(["info", str(out)]) == 0
    assert "Actual errors" in capsys.readouterr().out


def test_cli_draw(tmp_path, capsys):
    out = tmp_path / "b.toml"
    assert main(["draw", "--seed", "4", "--out", str(out), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["seed"] == 4 and data["out"] == str(out)
    parsed = tomllib.loads(out.read_text())
    assert parsed["actual_errors"]["closure"] == "paper" and len(parsed["actual_errors"]["values"]) == 94
    assert "hkmu draw --seed 4" in out.read_text()


def test_cli_draw_refuses_its_input(tmp_path, capsys):
    src = machine_file(tmp_path, "")
    before = src.read_text()
    code = main(["draw", str(src), "--seed", "1", "--out", str(src)])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "is an input file" in err
    assert src.read_text() == before


@pytest.mark.parametrize("table,field", [("values = { dx_1_1 = 0.5 }", "actual_errors.values.dx_1_1"),
                                         ("values = { dq_1_1 = 1e-6 }", "actual_errors.values.dq_1_1")])
@pytest.mark.parametrize("command", ["fk", "simulate", "correct"])
def test_cli_bad_actual_errors_exit_2(tmp_path, capsys, table, field, command):
    bad = machine_file(tmp_path, "[actual_errors]\n" + table + "\n")
    targets = tmp_path / "t.csv"
    targets.write_text("psi_deg,theta_deg,x_m,y_m,z_m\n0,0,0,0,0.3\n")
    out = tmp_path / "o.csv"
    extra = {"fk": ["--d", "0.2,0.2,0.2,0,0"], "simulate": ["--random", "3", "--measure", "point"],
             "correct": ["--targets", str(targets)]}[command]
    code = main([command, str(bad), *extra, "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and field in err and "Traceback" not in err
    assert not out.exists()
