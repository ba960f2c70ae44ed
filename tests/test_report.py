"""The reproducible study (hkmu reproduce) and the documentation example."""

import json
import runpy
from html.parser import HTMLParser
from pathlib import Path

import pytest

from conftest import coarse_settings
from hkmu import report
from hkmu.cli import main

ROOT = Path(__file__).resolve().parents[1]


class _Collect(HTMLParser):
    def __init__(self):
        super().__init__()
        self.tags = []
        self.images = 0

    def handle_starttag(self, tag, attrs):
        self.tags.append(tag)
        if tag == "img" and dict(attrs).get("src", "").startswith("data:image/png;base64,"):
            self.images += 1


@pytest.fixture
def quick_run(quick_study):
    return quick_study


def test_reproduce_quick_writes_a_parsable_report(quick_run):
    for name in ("report.html", "report.md", "summary.json"):
        assert (quick_run / name).stat().st_size > 1000
    parser = _Collect()
    parser.feed((quick_run / "report.html").read_text())
    assert "table" in parser.tags and parser.images == len(list((quick_run / "figures").glob("*.png"))) >= 8
    assert len(list((quick_run / "tables").glob("*.csv"))) >= 10
    assert not list(quick_run.parent.glob(".study.*"))  # no temporary folder left


def test_summary_contract(quick_run):
    s = json.loads((quick_run / "summary.json").read_text())
    for method in ("none", "projection", "modified", "machine"):
        for ws in ("orientation", "position"):
            for key in ("sigma_T_um", "sigma_R_deg"):
                assert set(s["compensation"][method][ws][key]) >= {"mean", "max"}
    for method in ("projection", "modified", "machine"):
        c = s["counts"][method]
        assert c["compensable"] + c["noncompensable"] == 89
    assert set(s["timings_s"]) >= {"workspace", "accuracy", "identification", "compensation"}


def test_report_numbers_equal_the_commands(quick_run, capsys):
    s = json.loads((quick_run / "summary.json").read_text())
    st = report.StudySettings.quick()
    main(["accuracy", "--workspace", "orientation", "--samples", str(st.samples), "--grid", str(st.grid), "--seed",
          "0", "--json", "--quiet", "--out", str(quick_run.parent / "acc")])
    acc = json.loads(capsys.readouterr().out)
    assert acc["sigma_T_um"] == s["accuracy"]["orientation"]["mc"]["sigma_T_um"]
    assert acc["sigma_R_deg"] == s["accuracy"]["orientation"]["mc"]["sigma_R_deg"]
    main(["identify", "--method", "projection", "--json", "--quiet"])
    ident = json.loads(capsys.readouterr().out)
    assert ident["counts"] == s["counts"]["projection"]


def test_failed_run_leaves_no_report(tmp_path, monkeypatch):
    out = tmp_path / "study"
    out.mkdir()
    (out / "report.html").write_text("previous")

    def boom(*a, **k):
        raise RuntimeError("interrupted")

    monkeypatch.setattr("hkmu.compensation.compensation_study", boom)
    with pytest.raises(RuntimeError):
        report.reproduce(None, out, coarse_settings())
    assert (out / "report.html").read_text() == "previous"  # the old report is untouched
    assert [p.name for p in tmp_path.iterdir()] == ["study"]


def test_bad_machine_file_writes_nothing(tmp_path, capsys):
    bad = tmp_path / "m.toml"
    bad.write_text("[machine]\nname = 'x'\n")
    code = main(["reproduce", str(bad), "--quick", "--out", str(tmp_path / "o"), "--quiet"])
    assert code == 2 and "m.toml" in capsys.readouterr().err and not (tmp_path / "o").exists()


def test_docs_tour_runs(capsys):
    runpy.run_path(str(ROOT / "docs" / "tour.py"), run_name="__main__")
    out = capsys.readouterr().out
    assert "d1..d5" in out and "residual sigma_T" in out


def test_reproduce_a_3prs_head(tmp_path):
    """Machines of the same class work end to end, e.g. a 3-PRS head (no PRU limb, no strain)."""
    from conftest import three_prs_machine

    from hkmu.errors import source_errors

    machine = three_prs_machine()
    n_source = sum(e.kind == "source" for e in source_errors(machine))
    assert n_source == 3 * 26 + 16  # the rules of Sec 2.2 keep dy after each slider
    s = report.reproduce(machine, tmp_path / "prs", coarse_settings())
    assert s["counts"]["machine"]["compensable"] + s["counts"]["machine"]["noncompensable"] == n_source
    assert (tmp_path / "prs" / "report.html").exists()
