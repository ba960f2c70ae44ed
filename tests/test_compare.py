"""``hkmu compare``: heads side by side (hkmu.io.compare)."""

import json
from dataclasses import replace

import pytest

from hkmu.cli import main
from hkmu.geometry.machine_file import load_machine
from hkmu.io.compare import GROUP_TITLES, CompareSettings, compare

SMALL = CompareSettings(grid=5, identification_grid=3, samples=2000, commands=12, candidates=60)
"""Sizes far below the command's defaults: seconds per machine."""
TOLERANCE_FREE = {"workspace": None, "error_model": ("source_errors", "zero_offsets", "rank", "no_effect",
                                                    "projection_compensable", "projection_noncompensable",
                                                    "modified_compensable", "modified_noncompensable",
                                                    "machine_compensable", "machine_noncompensable")}
"""The rows that do not depend on the tolerances (None: the whole group)."""

_R = {}


def paper_against_itself_and_a_copy():
    if not _R:
        m = load_machine()
        doubled = {"dtheta_3_1": 2 * m.tolerances.angle["parallel"]}
        wider = replace(m, tolerances=replace(m.tolerances, overrides=doubled), name="one tolerance doubled")
        _R["result"] = compare([m, m, wider], SMALL)
    return _R["result"]


def test_a_machine_against_itself_gives_identical_columns():
    first, second, _ = paper_against_itself_and_a_copy()["machines"]
    for group in GROUP_TITLES:
        assert first[group] == second[group], group


def test_one_tolerance_doubled_moves_exactly_the_rows_that_depend_on_it():
    first, _, wider = paper_against_itself_and_a_copy()["machines"]
    for group, keys in TOLERANCE_FREE.items():
        for key in keys or first[group]:
            assert first[group][key] == wider[group][key], (group, key)
    for key in ("orientation_sigma_T_mean_um", "orientation_sigma_R_mean_deg", "position_sigma_R_max_deg"):
        assert wider["accuracy"][key] > first["accuracy"][key], key
    assert wider["error_model"]["residual_none_sigma_T_mean_um"] > first["error_model"]["residual_none_sigma_T_mean_um"]
    assert wider["calibration"]["predicted_floor_um"] != first["calibration"]["predicted_floor_um"]


COMPARE_CLI = ["compare", "hkmu_2pru_prs_xy", "prs3_xy", "--points", "5", "--grid", "prs3_xy", "--json", "--quiet",
               "--out", "{out}/cmp"]
"""The background job ``compare_cli``: a comparison of two heads, its page in ``cmp/compare.html`` (also
read by tests/test_report_browser.py)."""


@pytest.mark.background("compare_cli", COMPARE_CLI)
def test_compare_writes_its_page_and_its_json(job):
    code, out, _ = job.run()
    assert code == 0
    data = json.loads(out)
    assert [m["head"] for m in data["machines"]] == ["PRU-PRU-PRS", "PRS-PRS-PRS"]
    assert data["common_grid_of"] == "<shipped>/prs3_xy.toml"
    assert data["machines"][1]["workspace"]["common_orientation_reachable_pct"] == \
        data["machines"][1]["workspace"]["orientation_reachable_pct"]
    for m in data["machines"]:
        assert set(GROUP_TITLES) <= set(m)
        assert m["workspace"]["common_orientation_reachable_pct"] <= 100.0
        assert m["tolerances"]["feasible"] in (True, False)
    folder = job.out / "cmp"
    html = (folder / "compare.html").read_text()
    assert html.count("data:image/png;base64,") == len(GROUP_TITLES)
    assert (folder / "compare.csv").read_text().startswith("group,quantity,")


def test_compare_refuses_a_bad_grid_with_one_line(capsys):
    assert main(["compare", "hkmu_2pru_prs_xy", "--points", "1"]) == 2
    assert capsys.readouterr().err == ("hkmu: error: --points: must be in [3, 41], got 1 (points per axis of each "
                                       "grid plane)\n")


def _study_only_file(tmp_path, machine_name: str):
    """A file holding only the ``[study]`` table of a shipped machine."""
    from hkmu.geometry.machine_file import toml_text

    path = tmp_path / "grids.toml"
    path.write_text(toml_text({"study": load_machine(machine_name).raw["study"]}))
    return path


def test_a_study_table_alone_gives_the_same_common_grids_as_its_machine(tmp_path):
    from hkmu.geometry.machine_file import load_grids
    from hkmu.io.compare import workspace_row

    paper, prs3 = load_machine(), load_machine("prs3_xy")
    common = load_grids(_study_only_file(tmp_path, "prs3_xy"), paper)
    assert common.source == str(tmp_path / "grids.toml") and common.tolerances is paper.tolerances
    for m in (paper, prs3):
        by_file, by_machine = workspace_row(m, common, 5), workspace_row(m, prs3, 5)
        assert by_file == by_machine
    assert by_file["common_orientation_reachable_pct"] == by_file["orientation_reachable_pct"]


def test_a_bad_study_table_is_refused_with_one_line(tmp_path, capsys):
    path = _study_only_file(tmp_path, "prs3_xy")
    path.write_text(path.read_text().replace("n = 21", "n = 1", 1))
    assert main(["compare", "hkmu_2pru_prs_xy", "--grid", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"hkmu: error: {path}: study.orientation.n: ") and err.count("\n") == 1
    assert not (tmp_path / "out").exists()


def test_same_tolerances_are_the_first_machines_whatever_the_grid():
    """The common grids change the workspace rows only: the tolerance classes stay the first machine's."""
    settings = replace(SMALL, spec_um=None, spec_deg=None, same_tolerances=True)
    paper, prs3 = load_machine(), load_machine("prs3_xy")
    plain = compare([paper, prs3], settings)["machines"][1]
    gridded = compare([paper, prs3], settings, common_grid=prs3)["machines"][1]
    assert plain["accuracy"] == gridded["accuracy"] and plain["calibration"] == gridded["calibration"]
    assert plain["workspace"] != gridded["workspace"]
