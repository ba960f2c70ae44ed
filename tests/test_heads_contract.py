"""Every command on every shipped machine, with the same options and the same JSON keys as on the paper's
unit (the keys a head of joint chains cannot have -- the closed-form class's [[limbs]] -- named)."""

import json

import pytest

from hkmu.cli import main

MACHINES = ("hkmu_2pru_prs_xy", "tricept_xy", "exechon_xy", "prs3_xy")
PAPER_ONLY = {"info": {"limbs", "joint_limits", "derived"}}
"""Top-level keys only the paper's unit (a file of [[limbs]]) has."""
TARGETS = "psi_deg,theta_deg,x_m,y_m,z_m\n0,0,0,0,0.30\n10,15,0.02,0.03,0.32\n"


def commands(folder: str) -> list[tuple[str, list[str]]]:
    """The commands, small sizes, as (name, argv after the machine); files in ``folder``."""
    f = folder
    return [
        ("info", ["info", "{m}"]),
        ("ik", ["ik", "{m}", "--pose", "10,15,0,0,0.30"]),
        ("workspace", ["workspace", "{m}", "--step-deg", "10", "--step-m", "0.1", "--no-plot", "--quiet"]),
        ("errors", ["errors", "{m}"]),
        ("model", ["model", "{m}", "--pose", "10,15,0,0,0.30"]),
        ("validate", ["validate", "{m}", "--poses", "2", "--quiet"]),
        ("accuracy", ["accuracy", "{m}", "--workspace", "orientation", "--method", "exact", "--grid", "5",
                      "--no-plot", "--quiet", "--out", f + "/acc"]),
        ("identify", ["identify", "{m}", "--method", "modified", "--quiet"]),
        ("compensate", ["compensate", "{m}", "--workspace", "position", "--method", "exact", "--grid", "5",
                        "--quiet"]),
        ("tolerances", ["tolerances", "{m}", "--sensitivity", "--grid", "5", "--no-plot", "--quiet",
                        "--figures", f + "/tol"]),
        ("draw", ["draw", "{m}", "--seed", "2", "--out", f + "/built.toml"]),
        ("calibrate plan", ["calibrate", "plan", f + "/built.toml", "--n", "8", "--candidates", "60", "--measure",
                            "point", "--out", f + "/plan.csv"]),
        ("simulate", ["simulate", f + "/built.toml", "--commands", f + "/plan.csv", "--measure", "point",
                      "--offsets", "0,0.1", "--out", f + "/meas.csv"]),
        ("calibrate", ["calibrate", f + "/built.toml", "--measurements", f + "/meas.csv", "--out", f + "/cal.toml"]),
        ("correct", ["correct", f + "/cal.toml", "--targets", f + "/targets.csv", "--out", f + "/cmd.csv"]),
        ("fk", ["fk", f + "/built.toml", "--commands", f + "/cmd.csv"]),
    ]


def outputs(machine: str, folder) -> dict:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "targets.csv").write_text(TARGETS)
    out = {}
    for name, argv in commands(str(folder)):
        import contextlib
        import io

        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            code = main([a.format(m=machine) for a in argv] + ["--json"])
        assert code == 0, (machine, name)
        out[name] = json.loads(buf.getvalue())
    return out


def contract_outputs(out) -> int:
    """Every command's JSON on every shipped machine (a background job): ``out/<machine>.json``."""
    for m in MACHINES:
        (out / f"{m}.json").write_text(json.dumps(outputs(m, out / m)))
    return 0


def _keys(value) -> set:
    if isinstance(value, dict):
        return set(value)
    if isinstance(value, list) and value and isinstance(value[0], dict):
        return set(value[0])
    return set()


@pytest.mark.background("heads_contract", "test_heads_contract:contract_outputs")
def test_every_command_gives_the_paper_units_json_keys_on_every_head(job):
    assert job.run()[0] == 0
    runs = {m: json.loads((job.out / f"{m}.json").read_text()) for m in MACHINES}
    paper = runs["hkmu_2pru_prs_xy"]
    for m in MACHINES[1:]:
        for name, data in runs[m].items():
            want = _keys(paper[name]) - PAPER_ONLY.get(name, set())
            assert _keys(data) == want, (m, name, _keys(data) ^ want)
    for m in MACHINES:
        assert runs[m]["ik"]["reachable"] is True
        assert runs[m]["calibrate"]["converged"] is True
        assert all(r["reachable"] for r in runs[m]["fk"]["rows"])
