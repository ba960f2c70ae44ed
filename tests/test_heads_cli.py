"""The commands on every shipped head, by name: the loop from a drawn machine to corrected commands."""

import json
import os

import numpy as np
import pytest

from hkmu.cli.app import main
from hkmu.geometry.machine_file import load_machine, shipped_machines

HEADS = ("tricept_xy", "exechon_xy", "prs3_xy")


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_machines_lists_the_shipped_files(capsys):
    code, out, _ = run(capsys, "machines", "--json")
    rows = {r["name"]: r for r in json.loads(out)["machines"]}
    assert code == 0 and set(rows) == set(shipped_machines())
    assert rows["tricept_xy"]["head"] == "UPS-UPS-UPS-UP" and rows["tricept_xy"]["overconstraint"] == 0
    assert rows["exechon_xy"]["overconstraint"] == 2 and rows["hkmu_2pru_prs_xy"]["closed_form"] is True


def test_a_file_named_like_a_shipped_machine_is_the_file(tmp_path, monkeypatch):
    """A shipped machine's name is the shipped file unless a file of that name is there."""
    monkeypatch.chdir(tmp_path)
    assert load_machine("prs3_xy").source == "<shipped>/prs3_xy.toml"
    (tmp_path / "prs3_xy").write_text(shipped_machines()["tricept_xy"].read_text())
    assert load_machine("prs3_xy").source == "prs3_xy" and load_machine("prs3_xy").head.letters == "UPS-UPS-UPS-UP"


@pytest.mark.parametrize("name", HEADS)
def test_the_geometry_and_model_commands_run_on_every_head(capsys, tmp_path, name):
    code, out, _ = run(capsys, "info", name, "--json")
    assert code == 0 and json.loads(out)["head"]["topology"] == load_machine(name).head.letters
    code, out, _ = run(capsys, "ik", name, "--pose", "10,15,0,0,0.30", "--json")
    data = json.loads(out)
    assert code == 0 and data["reachable"] is True and len(data["d"]) == 5
    code, out, _ = run(capsys, "workspace", name, "--json", "--step-deg", "5", "--step-m", "0.05", "--no-plot",
                       "--quiet")
    assert code == 0 and json.loads(out)["psi_deg"][1] >= 25.0
    code, out, _ = run(capsys, "errors", name, "--json")
    n = len(json.loads(out))  # one entry per error and zero offset
    code, out, _ = run(capsys, "model", name, "--pose", "10,15,0,0,0.30", "--json", "--save",
                       str(tmp_path / "J.npy"))
    assert code == 0 and np.load(tmp_path / "J.npy").shape == (6, n)
    for method in ("projection", "modified", "machine"):
        code, out, _ = run(capsys, "identify", name, "--method", method, "--json", "--quiet")
        data = json.loads(out)
        assert code == 0 and sum(data["counts"].values()) >= 1


def test_the_loop_runs_on_a_tricept(capsys, tmp_path):
    """draw, plan, simulate, calibrate, correct, and the true machine's fk of the commands on the targets."""
    os.chdir(tmp_path)
    assert run(capsys, "validate", "tricept_xy", "--poses", "3", "--json", "--quiet")[0] == 0
    assert run(capsys, "draw", "tricept_xy", "--seed", "3", "--out", "built.toml")[0] == 0
    assert run(capsys, "calibrate", "plan", "built.toml", "--n", "20", "--measure", "point", "--out",
               "plan.csv")[0] == 0
    assert run(capsys, "simulate", "built.toml", "--commands", "plan.csv", "--measure", "point", "--offsets",
               "0,0.1", "--out", "meas.csv")[0] == 0
    code, out, _ = run(capsys, "calibrate", "built.toml", "--measurements", "meas.csv", "--out", "cal.toml",
                       "--json")
    assert code == 0 and json.loads(out)["converged"] is True
    (tmp_path / "targets.csv").write_text("psi_deg,theta_deg,x_m,y_m,z_m\n0,0,0,0,0.30\n10,20,0.05,0.07,0.30\n")
    assert run(capsys, "correct", "cal.toml", "--targets", "targets.csv", "--out", "cmd.csv")[0] == 0
    code, out, _ = run(capsys, "fk", "built.toml", "--commands", "cmd.csv", "--json")
    rows = json.loads(out)["rows"]
    got = np.array([r["actual"]["tool_point_m"] for r in rows])
    want = np.array([[0.0, 0.0, 0.30], [0.05, 0.07, 0.30]])
    assert np.abs(got - want).max() < 10e-6  # the calibration's floor (5 um noise, 40 points)


def heads_study(out) -> int:
    """The study of each joint-chain head with coarse settings, figures included (a background job):
    ``out/<name>``."""
    from dataclasses import replace

    from conftest import coarse_settings
    from hkmu.io import report

    for name in HEADS:  # the figures of one head (they take most of the time)
        report.reproduce(name, out / name, replace(coarse_settings(), figures=name == FIGURES_OF))
    return 0


FIGURES_OF = "tricept_xy"


SECTIONS = ("The machine", "Error model", "Linear model against the exact", "Composite error indices",
            "Source error identification", "Compensation and comparison", "Built machines", "Calibration of built",
            "Tolerance design")


def _numbers(obj):
    if isinstance(obj, dict):
        for v in obj.values():
            yield from _numbers(v)
    elif isinstance(obj, list):
        for v in obj:
            yield from _numbers(v)
    elif isinstance(obj, float):
        yield obj


@pytest.mark.background("heads_study", "test_heads_cli:heads_study")
def test_the_study_runs_on_every_head(job):
    """Every section of the report, its figures and no NaN in summary.json (JSON null where a value is
    undefined), the paper's columns left out and said so once."""
    assert job.run()[0] == 0
    for name in HEADS:
        folder = job.out / name
        md = (folder / "report.md").read_text()
        for title in SECTIONS:
            assert title in md, (name, title)
        assert md.count("their columns are left out for this head") == 1
        assert "paper average" not in md and "paper (Eqs 13-15)" not in md and "_vs_paper" not in md
        summary = json.loads((folder / "summary.json").read_text())
        assert all(np.isfinite(x) for x in _numbers(summary))
        if name == FIGURES_OF:
            assert len(list((folder / "figures").glob("*.png"))) >= 10
