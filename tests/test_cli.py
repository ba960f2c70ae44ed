"""The command line: output contracts, exit codes, one-line errors."""

import json

import pytest

from hkmu.cli.app import main
from hkmu.geometry.machine_file import reference_machine_path


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_ik_json_contract(capsys):
    code, out, _ = run(capsys, "ik", "--pose", "10,20,0.05,0.07,0.26", "--json")
    assert code == 0
    data = json.loads(out)
    assert len(data["d"]) == 5 and data["reachable"] is True and data["reason"] is None
    assert data["d"][4] == pytest.approx(0.05)
    assert 1 < data["condition_number"] < 1e3 and data["near_singular"] is False


def test_ik_negative_angle_and_unreachable(capsys):
    code, out, _ = run(capsys, "ik", "--pose", "-60,0,0,0,0.25", "--json")
    data = json.loads(out)
    assert code == 0 and data["reachable"] is False and "U (first axis)" in data["reason"]


@pytest.mark.background("workspace_contract", ["workspace", "--json", "--out", "{out}", "--step-deg", "3", "--quiet"])
def test_workspace_json_contract(job):
    code, out, _ = job.run()
    folder = job.out
    assert code == 0
    data = json.loads(out)
    for key in ("psi_deg", "theta_deg", "x_m", "y_m", "z_m"):
        assert len(data[key]) == 2 and data[key][0] < data[key][1]
    assert (folder / "workspace.png").stat().st_size > 10_000


def test_info_json(capsys):
    code, out, _ = run(capsys, "info", "--json")
    data = json.loads(out)
    assert code == 0 and data["limbs"][2]["joints"] == "PRS" and data["serial"]["base_height_m"] == 0.85


def test_bad_machine_file_exit_2_one_line(capsys, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(reference_machine_path().read_text().replace("link_length_m = 0.316", "link_length_m = 0", 1))
    code, out, err = run(capsys, "workspace", str(bad), "--out", str(tmp_path / "o"), "--quiet")
    assert code == 2 and out == ""
    assert err.strip().count("\n") == 0
    assert "bad.toml: limbs[0].link_length_m: must be > 0 m" in err
    assert not (tmp_path / "o").exists()  # no partial output


@pytest.mark.parametrize("pose,msg", [("1,2,3", "expected 5 comma-separated"), ("a,b,c,d,e", "not a number"),
                                      ("95,0,0,0,0.3", "below 90 deg")])
def test_bad_pose(capsys, pose, msg):
    code, _, err = run(capsys, "ik", "--pose", pose)
    assert code == 2 and msg in err and "Traceback" not in err


def test_errors_json_contract(capsys):
    code, out, _ = run(capsys, "errors", "--json")
    rows = json.loads(out)
    assert code == 0 and len(rows) == 94
    keys = {"name", "module", "limb", "frame", "component", "kind", "tolerance", "direction"}
    assert all(keys <= set(r) for r in rows)
    assert {r["module"] for r in rows} == {"parallel", "serial"}
    assert sum(r["kind"] == "zero_offset" for r in rows) == 5
    assert all(len(r["direction"]) == 3 for r in rows)


def test_model_json_and_save(capsys, tmp_path):
    target = tmp_path / "J.csv"
    code, out, _ = run(capsys, "model", "--pose", "10,20,0.05,0.07,0.26", "--json", "--save", str(target))
    data = json.loads(out)
    assert code == 0 and len(data["names"]) == 94 and len(data["J"]) == 6 and len(data["J"][0]) == 94
    assert data["rows"] == ["dx", "dy", "dz", "dpsi", "dtheta", "dphi"]
    assert target.read_text().splitlines()[0].startswith("row,dx_1_1,")


def test_model_refuses_unreachable_pose(capsys):
    code, _, err = run(capsys, "model", "--pose", "0,0,0,0,0.7")
    assert code == 2 and "outside the workspace" in err


def test_validate_json_contract(capsys):
    code, out, _ = run(capsys, "validate", "--json", "--poses", "2", "--quiet")
    data = json.loads(out)
    assert code == 0 and data["sizes"] == [1e-6, 1e-5, 1e-4]
    assert len(data["max_rel_disagreement"]) == 3 and len(data["per_error"]) == 94
    assert data["max_rel_disagreement"][2] / data["max_rel_disagreement"][0] == pytest.approx(100, rel=0.2)


@pytest.mark.parametrize("argv,msg", [
    (["model", "--pose", "10,20,0.05,0.07,0.26", "--tool-offset", "nan"],
     "--tool-offset: must be in [0, 1,000] m, got nan"),
    (["workspace", "--step-deg", "0.001", "--quiet"], "too fine"),
    (["accuracy", "--workspace", "orientation", "--seed", "-1"], "--seed"),
    (["accuracy", "--workspace", "orientation", "--grid", "1000"], "--grid: must be in [2, 101], got 1,000"),
])
def test_more_bad_input(capsys, tmp_path, argv, msg):
    with pytest.raises(SystemExit) if "--seed" in argv else _nullcontext():
        code = main(argv + ["--out", str(tmp_path / "o")] if argv[0] in ("workspace", "accuracy") else argv)
        assert code == 2
    err = capsys.readouterr().err
    assert msg in err and "Traceback" not in err
    assert not (tmp_path / "o").exists()


def test_unreachable_grid_is_an_error_not_a_traceback(capsys, tmp_path):
    bad = tmp_path / "high.toml"
    bad.write_text(reference_machine_path().read_text().replace("stroke_m = [0.0, 0.49]", "stroke_m = [0.6, 0.9]"))
    code = main(["accuracy", str(bad), "--workspace", "orientation", "--method", "exact", "--grid", "3",
                 "--out", str(tmp_path / "o"), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and "no pose of the orientation grid is reachable" in err
    assert not (tmp_path / "o").exists()
    code = main(["validate", str(bad), "--poses", "2", "--quiet"])
    assert code == 2 and "reachable poses found" in capsys.readouterr().err


class _nullcontext:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def test_the_parsers_choices_are_the_implementations_names():
    """The command line offers its choices from hkmu.core.choices (light to import); they must be the
    names the implementations register."""
    from hkmu.core import choices
    from hkmu.design import tolerancing
    from hkmu.model.closure import CLOSURES

    assert choices.CLOSURES == CLOSURES
    assert choices.P_KEY == tolerancing.P_KEY


def test_building_the_parser_imports_no_heavy_module():
    """``hkmu --help`` starts fast: building the parser loads none of the numerical layers."""
    import subprocess
    import sys

    code = ("import sys, hkmu.cli.app as a; a.build_parser(); "
            "print(' '.join(m for m in sys.modules if m.startswith(('hkmu.model', 'hkmu.statistics', "
            "'hkmu.design', 'hkmu.io', 'hkmu.calibration', 'hkmu.geometry.kinematics', 'scipy', 'matplotlib'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == []


def test_each_command_is_registered_by_the_module_the_map_names():
    from hkmu.cli.app import COMMAND_MODULES, COMMANDS, build_parser

    def names(parser):
        return set(parser._subparsers._group_actions[0].choices)

    assert names(build_parser()) == set(COMMANDS)
    for module in COMMAND_MODULES:
        assert names(build_parser(module)) == {c for c, m in COMMANDS.items() if m == module}
