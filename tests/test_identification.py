"""Source error identification: projection, modified projection, whole-machine (hkmu.statistics.identification)."""

import json

import numpy as np
import pytest

from hkmu import paper
from hkmu.cli.app import main
from hkmu.geometry.machine_file import load_machine
from hkmu.model.errors import ErrorModel
from hkmu.model.exact import terminal_error
from hkmu.statistics.identification import (
    _maps,
    compare_with_paper,
    correction_tables,
    corrections,
    machine_method,
    modified_projection_method,
    projection_method,
    sample_poses,
    typical_pose,
)

_R = {}


def results():
    if not _R:
        model = ErrorModel(load_machine())
        poses = sample_poses(model.machine, 5)
        proj = projection_method(model, poses)
        _R.update(model=model, poses=poses, projection=proj,
                  modified=modified_projection_method(model, poses, projection=proj),
                  machine=machine_method(model, poses))
    return _R


def _base(name):
    return name.split("-")[0]  # a combined "b-a" stands in for b


def test_counts_add_up_to_89():
    r = results()
    for method in ("projection", "modified", "machine"):
        res = r[method]
        names = [_base(n) for n in res.compensable + res.noncompensable]
        assert len(names) == paper.N_SOURCE_ERRORS == len(set(names)), method
    combined = [n for n in r["modified"].noncompensable if "-" in n]
    assert len(combined) == len(r["modified"].extra["combined"]) > 0


def test_slider_axis_error_is_compensable_and_constrained_rotation_is_not():
    proj = results()["projection"]
    assert "dz_1_1" in proj.compensable  # A1 along the slider: the actuator absorbs it
    assert "dy_1_1" in proj.compensable  # A1 within the limb plane
    assert "dphi_1_1" in proj.noncompensable  # turns the R axis in the horizontal plane: the limb resists
    assert "dpsi_1_2" in proj.noncompensable  # tilts the R axis about its normal
    assert "dx_1_1" in proj.noncompensable  # out of the limb plane, along the constraint force
    ev = proj.evidence["dphi_1_1"]
    assert ev["max_constraint_projection"] > 1e-3 and ev["pose"]["z_m"] > 0


def test_modified_keeps_every_compensable_error_of_the_projection_method():
    r = results()
    proj, mod = r["projection"], r["modified"]
    assert set(proj.compensable) <= set(mod.compensable)
    assert not set(proj.compensable) & {n.split("-")[0] for n in mod.noncompensable}
    added = set(mod.compensable) - set(proj.compensable)
    tr = mod.extra["transformable"]
    assert added == set(tr)  # every addition is a transformable error with its accepting check
    assert all(tr[n]["within_strokes_at_typical_pose"] for n in added)
    partners = {v["partner"] for v in tr.values() if v["via"] == "partner"}
    assert partners <= {n.split("-")[0] for n in mod.noncompensable}  # the partner stays, as the combined error


def test_serial_transformable_errors_are_the_papers():
    """Sec 4.1: dz_4_1, dx_4_2, dx_4_3, dpsi_4_1, dphi_4_2, dtheta_4_3 (rotations about x, vertical moves)."""
    tr = results()["modified"].extra["transformable"]
    serial = {n for n, v in tr.items() if v["via"] == "parallel" and n.split("_")[1] == "4"}
    assert serial == set(paper.SERIAL_TRANSFORMABLE)


def test_partner_pairs_match_the_paper_by_direction():
    """Eq 28's dx'_1, dz'_3, dz'_4, dx'_5, dz'_5; the paper's dz_i_5 is our dy_i_5 (frame-5 axis labels)."""
    combined = set(results()["modified"].extra["combined"])
    assert combined == {"dx_2_1-dx_1_1", "dz_2_3-dz_1_3", "dz_2_4-dz_1_4", "dx_2_5-dx_1_5", "dy_2_5-dy_1_5"}


def test_every_difference_from_the_paper_has_a_reason():
    r = results()
    for method in ("projection", "modified"):
        cmp = compare_with_paper(r["model"], r[method])
        for row in cmp["rows"]:
            if not row["agree"]:
                assert row["reason"] and row["reason"] != "genuine disagreement", row


def test_compensating_a_transformable_error_removes_it_in_the_nonlinear_model():
    r = results()
    model, pose = r["model"], typical_pose()
    col = {n: k for k, n in enumerate(model.names)}
    for name in ("dpsi_4_1", "dz_4_1", "dx_1_1"):
        delta = np.zeros(len(model.names))
        delta[col[name]] = model.tolerances[col[name]]
        if name == "dx_1_1":  # its common mode with the partner
            delta[col["dx_2_1"]] = delta[col[name]]
        c = corrections(model, pose, delta)
        np.testing.assert_allclose(c["corrected_pose"], c["first_order"], atol=2e-3 * np.abs(c["first_order"]).max())
        assert abs(c["phi_residual"]) < 1e-3 * np.abs(delta).max() / model.couple_length  # second order only
        before, _ = terminal_error(model, pose, delta[None])
        fixed = delta.copy()
        fixed[model.actuator_columns] += c["corrected_pose"]
        after, _ = terminal_error(model, pose, fixed[None])
        assert np.linalg.norm(after) < 1e-3 * np.linalg.norm(before), name


def test_a_differential_mode_is_not_compensable():
    model = results()["model"]
    col = {n: k for k, n in enumerate(model.names)}
    delta = np.zeros(len(model.names))
    delta[col["dx_1_1"]], delta[col["dx_2_1"]] = -1e-5, 1e-5
    c = corrections(model, typical_pose(), delta)
    assert c["first_order_residual"] > 0.1  # the actuators alone leave most of it


def test_correction_tables_cover_the_transformable_errors():
    r = results()
    tables = correction_tables(r["model"], r["modified"], levels=(0.01, 0.1))
    n_tr = len(r["modified"].extra["transformable"])
    assert sum(len(v) for v in tables.values()) == 2 * n_tr
    row = next(x for x in tables["V"] if x["error"] == "dz_4_1" and x["level"] == "0.01 mm")
    assert [row[f"dd_d{k}_um"] for k in (1, 2, 3)] == pytest.approx([-10.0] * 3, abs=1e-6)  # lift the platform back
    assert all(x["residual_after_correction"] < 1e-2 for v in tables.values() for x in v)


def test_machine_method_spindle_roll_is_needed():
    """With the free spindle roll every error is compensable to first order; the naive split is not."""
    r = results()
    ma = r["machine"]
    assert len(ma.compensable) == paper.N_SOURCE_ERRORS
    model = r["model"]
    pose = np.array([0.3, 0.5, 0.0, 0.0, 0.3])
    mp = _maps(model, pose)
    t = mp.J[0][:, model.names.index("dphi_1_1")]
    L = model.couple_length
    w = np.array([L, L, L, 1, 1, 1])
    # naive: dd = -A^+ t, then discount the component of the rotation residual about the spindle axis
    A = mp.Jw[0]
    dd = -np.linalg.lstsq(A * w[:, None], t * w, rcond=None)[0]
    res = t + A @ dd
    from hkmu.geometry.poses import platform_rotation

    R = np.array(platform_rotation(pose[0], pose[1]))
    spindle = R @ model.machine.spindle_axis
    res[:3] -= (res[:3] @ spindle) * spindle
    assert np.linalg.norm(res * w) > 1e-3 * np.linalg.norm(t * w)  # the naive split leaves |r| sin(theta)
    assert ma.evidence["dphi_1_1"]["max_residual"] < 1e-9


def test_strain_flags_limbs_1_and_2_only():
    ma = results()["machine"]
    strained = set(ma.extra["strain_inducing"])
    assert strained and all(n.split("_")[1] in "12" for n in strained)
    assert "dx_1_1" in strained and "dz_1_1" not in strained
    assert ma.evidence["dx_1_1"]["closure_spread"] > 0.01


@pytest.mark.parametrize("method", ["projection", "modified", "machine"])
def test_identify_cli_contract(capsys, method):
    code = main(["identify", "--method", method, "--json", "--quiet"])
    out = json.loads(capsys.readouterr().out)
    assert code == 0 and out["method"] == method
    assert out["counts"]["compensable"] + out["counts"]["noncompensable"] == 89
    assert set(out["evidence"]) >= {_base(n) for n in out["compensable"] + out["noncompensable"]}
    if method == "modified":
        assert all(v["via"] in ("serial", "parallel", "partner") for v in out["transformable"].values())
    if method == "machine":
        assert {"compensable_fraction", "strain_inducing", "stroke_limited"} <= set(out)
