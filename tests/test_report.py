"""The reproducible study (hkmu reproduce): its stages, what it writes, and the documentation example.

The quick study runs once per session (``quick_study`` in conftest); the tests read its files.
"""

import csv
import json
import math
import re
import runpy
from dataclasses import dataclass
from html.parser import HTMLParser
from pathlib import Path

import pytest

from conftest import coarse_settings, three_prs_machine
from hkmu.cli.app import main
from hkmu.io import report
from hkmu.io.report import CALIBRATION_TARGETS, STAGES

ROOT = Path(__file__).resolve().parents[1]
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


class _Collect(HTMLParser):
    def __init__(self):
        super().__init__()
        self.tags = []
        self.images = []

    def handle_starttag(self, tag, attrs):
        self.tags.append(tag)
        src = dict(attrs).get("src", "")
        if tag == "img" and src.startswith("data:image/png;base64,"):
            self.images.append(src)


def _read_csv(path: Path) -> list[list[str]]:
    with open(path, newline="", encoding="utf-8") as f:
        return [row for row in csv.reader(f) if row and not row[0].startswith("#")]


def _summary(folder: Path) -> dict:
    return json.loads((folder / "summary.json").read_text())


# ---------------------------------------------------------------------------------------
# what the quick study writes
# ---------------------------------------------------------------------------------------


def test_every_csv_is_a_rectangle_whose_header_matches_its_data(quick_study):
    files = sorted((quick_study / "tables").glob("*.csv"))
    assert {"tables_VIII_IX_compensation.csv", "calibration_study.csv", "correction.csv",
            "tolerance_sensitivity.csv"} <= {p.name for p in files}
    for path in files:
        rows = _read_csv(path)
        header, data = rows[0], rows[1:]
        assert data, path.name
        assert all(h.strip() for h in header) and len(set(header)) == len(header), (path.name, header)
        widths = {len(r) for r in data}
        assert widths == {len(header)}, (path.name, len(header), widths)


def test_the_compensation_table_has_as_many_header_fields_as_data_fields(quick_study):
    """The bug of issue 10: a header field with commas, written without quotes, gave 15 header fields
    for 13 data fields."""
    header, *data = _read_csv(quick_study / "tables" / "tables_VIII_IX_compensation.csv")
    assert len(header) == 13 and header[6] == "sigma_R roll-discounted avg (deg)"
    s = _summary(quick_study)["compensation"]
    row = next(r for r in data if r[:2] == ["orientation", "modified"])
    assert float(row[2]) == pytest.approx(s["modified"]["orientation"]["sigma_T_um"]["mean"], rel=1e-3)
    assert float(row[6]) == pytest.approx(s["modified"]["orientation"]["sigma_R_cut_deg"]["mean"], rel=1e-3)


def test_html_embeds_every_figure_and_markdown_links_each_once(quick_study):
    figures = sorted(p.name for p in (quick_study / "figures").glob("*.png"))
    assert all((quick_study / "figures" / f).read_bytes()[:8] == PNG_SIGNATURE for f in figures)
    parser = _Collect()
    parser.feed((quick_study / "report.html").read_text())
    assert "table" in parser.tags and len(parser.images) == len(figures)
    linked = re.findall(r"!\[[^\]]*\]\(figures/([^)]+)\)", (quick_study / "report.md").read_text())
    assert sorted(linked) == figures
    assert not list(quick_study.parent.glob(".study.*"))  # no temporary folder left


def test_one_section_one_summary_key_and_one_timing_per_stage(quick_study):
    s = _summary(quick_study)
    assert [st.key for st in STAGES if st.key not in s] == []
    assert list(s["timings_s"]) == [st.name for st in STAGES] + ["report"]
    headings = re.findall(r"^## (\d+)\. ", (quick_study / "report.md").read_text(), flags=re.M)
    assert headings == [str(k + 1) for k in range(len(STAGES))]


def test_tables_hold_the_summary_numbers(quick_study):
    s = _summary(quick_study)
    rows = _read_csv(quick_study / "tables" / "cei_summary.csv")[1:]
    for ws, index, mc_mean, mc_max, ex_mean, *_ in rows:
        key = "sigma_T_um" if index.startswith("sigma_T") else "sigma_R_deg"
        assert float(mc_mean) == pytest.approx(s["accuracy"][ws]["mc"][key]["mean"], rel=1e-3)
        assert float(mc_max) == pytest.approx(s["accuracy"][ws]["mc"][key]["max"], rel=1e-3)
        assert float(ex_mean) == pytest.approx(s["accuracy"][ws]["exact"][key]["mean"], rel=1e-3)
    counts = {r[0].split(" ")[0]: (int(r[1]), int(r[2])) for r in _read_csv(quick_study / "tables" /
                                                                            "identification_counts.csv")[1:3]}
    for method in ("projection", "modified"):
        assert counts[method] == (s["counts"][method]["compensable"], s["counts"][method]["noncompensable"])


def test_the_calibration_targets_are_computed_from_the_table(quick_study):
    cal = _summary(quick_study)["calibration"]
    cases = {c["case"]: c for c in cal["cases"]}
    main_case = cal["cases"][0]
    expected = [main_case["tool_after_um"]["median"] <= CALIBRATION_TARGETS["median_after_um"],
                main_case["after_over_floor"] <= CALIBRATION_TARGETS["after_over_floor"]]
    expected += [cases[f"planned N={n}"]["tool_after_um"]["median"] < cases[f"random N={n}"]["tool_after_um"]["median"]
                 for n in sorted(c["n_commands"] for c in cal["cases"] if c["case"].startswith("random N="))]
    assert [t["met"] for t in cal["targets"]] == expected
    shown = [r[3] for r in _read_csv(quick_study / "tables" / "calibration_targets.csv")[1:]]
    assert shown == ["yes" if m else "no" for m in expected]
    assert main_case["tool_after_um"]["median"] < 0.1 * main_case["tool_before_um"]["median"]


def test_correction_stage_puts_the_tool_on_target(quick_study):
    c = _summary(quick_study)["correction"]
    for w in c["workspaces"].values():
        assert w["tool_point_um"]["before"]["mean"] > 10 and w["tool_point_um"]["after"]["max"] < 1e-5
    assert c["sample"]["tool_point_um"]["before"]["median"] > 10 and c["sample"]["tool_point_um"]["after"]["max"] < 1e-5


def test_tolerance_stage_allocation_meets_the_spec_for_less_than_uniform_scaling(quick_study):
    s = _summary(quick_study)
    alloc = s["tolerances"]["allocation"]
    spec = s["settings"]["tolerance_spec_um"]
    assert alloc["feasible"] and alloc["cost"] < alloc["uniform_cost"]
    assert alloc["worst"]["sigma_T_um"] <= spec * (1 + 1e-6)
    text = (quick_study / "report.md").read_text()
    assert "Tolerance design" in text and "saving of" in text and s["tolerances"]["paper_fit"]["verdict"] in text
    assert len(s["tolerances"]["sensitivity"]["top"]) == 10
    figures = {"tolerance_sensitivity.png", "tolerance_allocation.png", "tolerance_paper_fit.png"}
    assert all(f"figures/{f}" in text and (quick_study / "figures" / f).stat().st_size > 10_000 for f in figures)


_QUICK = report.StudySettings.quick()


@pytest.mark.background("report_commands",
                        ["accuracy", "--workspace", "orientation", "--samples", str(_QUICK.samples), "--grid",
                         str(_QUICK.grid), "--seed", "0", "--json", "--quiet", "--no-plot", "--out", "{out}/acc"],
                        ["identify", "--method", "projection", "--json", "--quiet", "--out", "{out}/id"])
def test_report_numbers_equal_the_commands(quick_study, job):
    s = _summary(quick_study)
    tmp_path = job.out
    acc = json.loads(job.run(0)[1])
    assert acc["sigma_T_um"] == s["accuracy"]["orientation"]["mc"]["sigma_T_um"]
    assert acc["sigma_R_deg"] == s["accuracy"]["orientation"]["mc"]["sigma_R_deg"]
    assert _read_csv(tmp_path / "acc" / "orientation_grid.csv") == _read_csv(quick_study / "tables" /
                                                                             "orientation_cei_grid.csv")
    ident = json.loads(job.run(1)[1])
    assert ident["counts"] == s["counts"]["projection"]
    assert _read_csv(tmp_path / "id" / "identify_projection_vs_paper.csv") == _read_csv(
        quick_study / "tables" / "projection_vs_paper.csv")


# ---------------------------------------------------------------------------------------
# the stage loop
# ---------------------------------------------------------------------------------------


def test_a_failing_stage_fails_at_the_first_stage_and_leaves_the_previous_report(tmp_path, monkeypatch):
    out = tmp_path / "study"
    out.mkdir()
    (out / "report.html").write_text("previous")
    seen = []

    def boom(ctx):
        raise RuntimeError("stage failed")

    monkeypatch.setattr(report.study, "STAGES", (report.Stage("workspace", boom, "workspace"),) + STAGES[1:])
    with pytest.raises(RuntimeError, match="stage failed"):
        report.reproduce(None, out, coarse_settings(), progress=lambda name, k, n: seen.append(name))
    assert seen == ["workspace"]
    assert (out / "report.html").read_text() == "previous"  # the old report is untouched
    assert [p.name for p in tmp_path.iterdir()] == ["study"]


@dataclass(frozen=True)
class _Extra:
    name: str

    def summary(self) -> dict:
        return {"machine_name_length": len(self.name)}

    def render(self, out) -> None:
        out.h(1, "An extra stage")
        out.table(["quantity", "value"], [["name length", len(self.name)], ["pi", math.pi]], csv="extra.csv")


def test_adding_a_stage_is_one_function_and_one_line(tmp_path, monkeypatch):
    def stage_extra(ctx):
        return _Extra(ctx.machine.name)

    monkeypatch.setattr(report.study, "STAGES", (report.Stage("extra", stage_extra, "extra"),))
    steps = []
    s = report.reproduce(None, tmp_path / "r", coarse_settings(),
                         progress=lambda name, k, n: steps.append((name, k, n)))
    assert steps == [("extra", 0, 2), ("report", 1, 2)]
    assert s["extra"] == {"machine_name_length": len(s["machine"])} == _summary(tmp_path / "r")["extra"]
    assert list(s["timings_s"]) == ["extra", "report"]
    assert "## 1. An extra stage" in (tmp_path / "r" / "report.md").read_text()
    assert _read_csv(tmp_path / "r" / "tables" / "extra.csv") == [["quantity", "value"], ["name length",
                                                                                         str(len(s["machine"]))],
                                                                   ["pi", "3.142"]]


def test_summary_json_is_strict_json(tmp_path, monkeypatch):
    """Undefined values are null, as in every --json output."""
    @dataclass(frozen=True)
    class Undefined:
        def summary(self):
            return {"ratio": math.nan, "limit": math.inf}

        def render(self, out):
            out.p("nothing")

    monkeypatch.setattr(report.study, "STAGES", (report.Stage("undefined", lambda ctx: Undefined(), "undefined"),))
    report.reproduce(None, tmp_path / "r", coarse_settings())
    text = (tmp_path / "r" / "summary.json").read_text()
    assert "NaN" not in text and "Infinity" not in text
    assert json.loads(text)["undefined"] == {"ratio": None, "limit": None}


def test_bad_machine_file_writes_nothing(tmp_path, capsys):
    bad = tmp_path / "m.toml"
    bad.write_text("[machine]\nname = 'x'\n")
    code = main(["reproduce", str(bad), "--quick", "--out", str(tmp_path / "o"), "--quiet"])
    assert code == 2 and "m.toml" in capsys.readouterr().err and not (tmp_path / "o").exists()


def test_docs_tour_runs(capsys):
    runpy.run_path(str(ROOT / "docs" / "tour.py"), run_name="__main__")
    out = capsys.readouterr().out
    assert "d1..d5" in out and "residual sigma_T" in out


def prs3_study(out: Path) -> int:
    """The study of the 3-PRS head with coarse settings (a background job): ``out/prs``."""
    report.reproduce(three_prs_machine(), out / "prs", coarse_settings())
    return 0


@pytest.mark.background("prs3_study", "test_report:prs3_study")
def test_reproduce_a_3prs_head(job, prs3_machine):
    """Machines of the same class work end to end, every stage: e.g. a 3-PRS head (no PRU limb, not
    overconstrained, none of the paper's error names after the first frames)."""
    from hkmu.model.errors import source_errors

    n_source = sum(e.kind == "source" for e in source_errors(prs3_machine))
    assert n_source == 3 * 26 + 16  # the rules of Sec 2.2 keep dy after each slider
    assert job.run()[0] == 0
    tmp_path = job.out
    s = _summary(tmp_path / "prs")
    assert s["counts"]["machine"]["compensable"] + s["counts"]["machine"]["noncompensable"] == n_source
    machine_method = json.loads((tmp_path / "prs" / "tables" / "identify_machine.json").read_text())
    assert machine_method["strain_inducing"] == []  # three constraint forces: nothing to strain
    assert s["correction"]["sample"]["tool_point_um"]["after"]["max"] < 1e-5
    main_case = s["calibration"]["cases"][0]
    assert main_case["tool_after_um"]["median"] < 0.1 * main_case["tool_before_um"]["median"]
    assert s["tolerances"]["paper_fit"] is None  # the paper's lists name errors this machine does not have
    assert "The paper fit is not shown" in (tmp_path / "prs" / "report.md").read_text()


def perfect_machine_study(out: Path) -> int:
    """The study of a machine without errors (every tolerance 0) with coarse settings (a background
    job): ``out/perfect``."""
    import copy

    from hkmu.geometry.machine_file import load_machine, machine_from_dict

    raw = copy.deepcopy(load_machine().raw)
    raw["tolerances"].update(position_m={"parallel": 0.0, "serial": 0.0}, angle_deg={"parallel": 0.0, "serial": 0.0},
                             zero_offset_m=0.0)
    report.reproduce(machine_from_dict(raw, "perfect.toml"), out / "perfect", coarse_settings(500))
    return 0


@pytest.mark.background("perfect_study", "test_report:perfect_machine_study")
def test_reproduce_a_machine_without_errors(job):
    """Every tolerance zero is a machine, not an error: every stage runs (no warning: warnings fail the
    tests), the errors are zero and the ratios to them are missing (its figures: test_plots)."""
    assert job.run()[0] == 0
    s = _summary(job.out / "perfect")
    assert s["accuracy"]["orientation"]["mc"]["sigma_T_um"]["max"] == 0.0
    main_case = s["calibration"]["cases"][0]
    assert main_case["tool_before_um"]["median"] == 0.0 and main_case["after_over_floor"] is None
    assert s["tolerances"]["allocation"]["uniform_cost"] is None


def test_the_command_prints_the_newer_stages_from_the_summary(quick_study):
    from hkmu.cli.analysis import _newer_stages_lines

    s = _summary(quick_study)
    lines = _newer_stages_lines(s)
    met = sum(t["met"] for t in s["calibration"]["targets"])
    assert len(lines) == 3 and f"{met} of {len(s['calibration']['targets'])} targets met" in lines[1]
    assert f"{s['tolerances']['allocation']['cost']:.1f}" in lines[2]
