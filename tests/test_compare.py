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


@pytest.mark.background("compare_cli", ["compare", "hkmu_2pru_prs_xy", "prs3_xy", "--points", "5", "--grid", "prs3_xy",
                                        "--json", "--quiet", "--out", "{out}/cmp"])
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
