"""``hkmu design``: fields, candidates, engines, resuming (hkmu.design.sweep, .runs, .front)."""

from __future__ import annotations

import json
import math
import os
import signal
import threading
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hkmu.cli.app import main
from hkmu.core.exceptions import UsageError
from hkmu.design import runs
from hkmu.design.front import pareto_front
from hkmu.design.runs import make_tasks, run_task, run_tasks
from hkmu.design.sweep import (
    SweepSettings,
    candidate_values,
    default_requirement,
    evaluate_candidate,
    field_slots,
    parse_vary,
    with_fields,
)
from hkmu.geometry.machine_file import load_machine, parse_toml, shipped_machines, toml_text

SWEEP = ["--vary", "base_radius_m=0.18:0.22:3", "--vary", "limbs.*.link_length_m=0.30:0.33:6",
         "--spec-um", "40", "--spec-deg", "0.01", "--grid", "5", "--quiet"]
"""A small sweep of the paper machine: 18 candidates (two tasks), with the tolerance cost."""


def run_apart(*argv) -> int:
    """``hkmu`` in a process of its own: Dask's clusters leave threads and signal state behind them that
    would change how later tests in this process see their forked children."""
    import subprocess
    import sys

    return subprocess.run([sys.executable, "-m", "hkmu.cli", *argv], stdout=subprocess.DEVNULL,
                          stderr=subprocess.PIPE, check=False).returncode


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def machine():
    return load_machine(None)


def test_toml_text_reads_back_to_the_same_tables():
    for name in shipped_machines():
        m = load_machine(name)
        assert parse_toml(toml_text(m.raw), name) == m.raw


def test_fields_select_keys_indices_every_limb_names_and_components(machine):
    data = machine.raw
    assert len(field_slots(data, "limbs.*.link_length_m")) == 3
    assert len(field_slots(data, "limbs.1.base_point_m[1]")) == 1
    name = data["serial"]["axes"][0]["name"]
    assert len(field_slots(data, f"serial.axes.{name}.stroke_m[1]")) == 1
    new = with_fields(data, [parse_vary("limbs.*.link_length_m=0.3:0.4"), parse_vary("limbs.1.base_point_m[1]=-1:1")],
                      [0.35, -0.25])
    assert [lb["link_length_m"] for lb in new["limbs"]] == [0.35] * 3
    assert new["limbs"][1]["base_point_m"][1] == -0.25 and data["limbs"][1]["base_point_m"][1] == -0.2
    radial = with_fields(data, [parse_vary("base_radius_m=0.1:0.3")], [0.25])
    np.testing.assert_allclose([math.hypot(*lb["base_point_m"][:2]) for lb in radial["limbs"]], 0.25)


@pytest.mark.parametrize("vary,message", [
    ("limbs.*.link_lenght_m=0.3:0.4:3", "no key 'link_lenght_m' here"),
    ("limbs.7.link_length_m=0.3:0.4:3", "index 7 is past the 3 items"),
    ("limbs.*.joints=0.3:0.4:3", "must name a number, found str"),
    ("limbs.*.link_length_m=0.4:0.3:3", "LO < HI"),
    ("limbs.*.link_length_m=0.3:0.4:1", "N must be in [2, 1000]"),
    ("limbs.*.link_length_m", "expected FIELD=LO:HI[:N]"),
])
def test_bad_vary_is_refused_with_one_line_before_any_work(capsys, tmp_path, vary, message):
    out = tmp_path / "d"
    code, stdout, err = run(capsys, "design", "--vary", vary, "--out", str(out), "--quiet")
    assert code == 2 and stdout == "" and err.count("\n") == 1 and message in err and err.startswith(
        "hkmu: error: --vary: ")
    assert not out.exists()


def test_a_refused_candidate_is_a_row_with_the_loaders_reason(machine):
    st_ = SweepSettings(requirement=default_requirement(machine, 5))
    row = evaluate_candidate(machine.raw, machine.source, [parse_vary("limbs.*.link_length_m=0:1")], [0.0], st_)
    assert row["status"] == "refused" and row["reason"] == "limbs[0].link_length_m: must be > 0 m, got 0"
    assert math.isnan(row["sigma_T_mean_um"])


def test_sampling_is_reproducible_and_within_the_ranges():
    varies = [parse_vary("a=0:1"), parse_vary("b=-2:2")]
    for sampling in ("sobol", "lhs"):
        v = candidate_values(varies, sampling, 64, seed=3)
        np.testing.assert_array_equal(v, candidate_values(varies, sampling, 64, seed=3))
        assert v.shape == (64, 2) and (v[:, 0] >= 0).all() and (v[:, 1] <= 2).all()
    grid = candidate_values([parse_vary("a=0:1:3"), parse_vary("b=0:1:2")])
    assert grid.shape == (6, 2) and {tuple(r) for r in grid} == {(a, b) for a in (0, 0.5, 1) for b in (0, 1)}
    with pytest.raises(UsageError, match="a grid needs N values"):
        candidate_values(varies)


def results(out):
    return (out / "results.csv").read_bytes()


@pytest.fixture(scope="module")
def local_sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("design") / "local"
    assert main(["design", *SWEEP, "--out", str(out)]) == 0
    return out


def test_the_sweep_writes_results_front_best_and_figure(local_sweep):
    s = json.loads((local_sweep / "summary.json").read_text())
    assert s["candidates"] == 18 and s["refused"] == 0 and 1 <= s["pareto"] <= 18
    for name in ("results.csv", "pareto.csv", "pareto.png", "best.toml", "manifest.json"):
        assert (local_sweep / name).exists()
    best = load_machine(local_sweep / "best.toml")
    assert best.limbs[0].link_length == pytest.approx(s["best"]["limbs.*.link_length_m"])


def test_worker_processes_give_the_same_results_file(tmp_path, local_sweep):
    out = tmp_path / "p"
    assert main(["design", *SWEEP, "--out", str(out), "--processes", "2"]) == 0
    assert results(out) == results(local_sweep)


def test_dask_gives_the_same_results_files(tmp_path, local_sweep):
    pytest.importorskip("distributed")
    out = tmp_path / "dask"
    assert run_apart("design", *SWEEP, "--out", str(out), "--engine", "dask", "--workers", "2") == 0
    assert results(out) == results(local_sweep)
    if (local_sweep / "results.parquet").exists():
        assert (out / "results.parquet").read_bytes() == (local_sweep / "results.parquet").read_bytes()


def test_an_interrupted_sweep_resumes_to_the_same_results(tmp_path, local_sweep, monkeypatch, capsys):
    out = tmp_path / "r"
    saved = []
    real = runs.save_task

    def save_then_stop(folder, index, rows):
        real(folder, index, rows)
        saved.append(index)
        raise KeyboardInterrupt

    monkeypatch.setattr(runs, "save_task", save_then_stop)
    code, _, err = run(capsys, "design", *SWEEP, "--out", str(out))
    assert code == 130 and len(saved) == 1 and not (out / "results.csv").exists()
    monkeypatch.setattr(runs, "save_task", real)
    code, _, err = run(capsys, "design", *SWEEP[:-1], "--out", str(out))
    assert code == 0 and "resuming" in err and "1 of 2 tasks already done" in err
    assert results(out) == results(local_sweep)
    code, _, err = run(capsys, "design", *SWEEP, "--grid", "7", "--out", str(out))
    assert code == 2 and "holds another sweep" in err and results(out) == results(local_sweep)


def killed_worker_run(out: str) -> None:
    """Kill one of two LocalCluster workers after the first task's rows arrive; write every task's rows
    as they arrived, and the local engine's, to ``out`` (JSON).  Run in a process of its own."""
    import distributed

    machine = load_machine(None)
    varies = [parse_vary("limbs.*.link_length_m=0.30:0.33:40")]
    tasks = make_tasks(machine.raw, str(machine.source), varies, candidate_values(varies),
                       SweepSettings(requirement=default_requirement(machine, 3)))
    expected = {t.index: run_task(t) for t in tasks}
    got: dict = {}
    twice: list = []
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                  silence_logs=50) as cluster:
        pids = [w.process.pid for w in cluster.workers.values()]
        lock = threading.Lock()

        def on_done(index, rows):
            with lock:
                if index in got:
                    twice.append(index)
                got[index] = rows
                if len(got) == 1:
                    os.kill(pids[0], signal.SIGKILL)

        run_tasks(tasks, on_done, engine="dask", scheduler=cluster.scheduler_address, say=lambda t: None)
    with open(out, "w") as f:
        json.dump({"got": {str(k): v for k, v in got.items()}, "expected": {str(k): v for k, v in expected.items()},
                   "twice": twice}, f, sort_keys=True)


def test_a_killed_dask_worker_loses_nothing(tmp_path):
    """Kill one of two LocalCluster workers after the first task: its tasks run again elsewhere,
    every task's rows arrive once, and they are the rows of the local engine."""
    import subprocess
    import sys

    pytest.importorskip("distributed")
    out = tmp_path / "killed.json"
    code = ("import sys; sys.path.insert(0, 'tests'); import test_design_sweep as t; "
            f"t.killed_worker_run({str(out)!r})")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=str(Path(__file__).resolve().parent.parent),
                   capture_output=True)
    doc = json.loads(out.read_text())
    assert doc["twice"] == [] and sorted(doc["got"]) == sorted(doc["expected"])
    assert json.dumps(doc["got"], sort_keys=True) == json.dumps(doc["expected"], sort_keys=True)


@settings(max_examples=30, deadline=None)
@given(st.lists(st.tuples(st.floats(0, 100), st.floats(1, 10), st.floats(1, 10)), min_size=1, max_size=25))
def test_the_pareto_front_is_exactly_the_non_dominated_rows(points):
    rows = [{"status": "ok", "reachable_pct": a, "sigma_T_mean_um": b, "cost": c} for a, b, c in points]
    front = set(pareto_front(rows, True))

    def dominates(p, q):
        return p[0] >= q[0] and p[1] <= q[1] and p[2] <= q[2] and (p[0] > q[0] or p[1] < q[1] or p[2] < q[2])

    for j, q in enumerate(points):
        assert (j in front) == (not any(dominates(p, q) for p in points))


def test_the_optimum_over_one_field_matches_a_dense_scan(machine):
    """Differential evolution over the platform radius lands within one step of a 13-point scan's best."""
    from hkmu.design.optimise import Objective, optimise
    from hkmu.design.sweep import parse_requirement

    st_ = SweepSettings(requirement=parse_requirement("psi=+-20,theta=+-20,z=0.2:0.3", n=5))
    varies = [parse_vary("platform_radius_m=0.08:0.20")]
    f = Objective(machine.raw, str(machine.source), tuple(varies), st_, "accuracy", 100.0)
    xs = np.linspace(0.08, 0.20, 13)
    scan = np.array([f([x]) for x in xs])
    assert scan.max() < 1e6  # every scanned design reaches the whole requirement
    opt = optimise(machine.raw, str(machine.source), varies, st_, "accuracy", 100.0, maxiter=30, popsize=8)
    assert opt.feasible and opt.row["reachable_pct"] == 100.0
    assert abs(opt.x[0] - xs[np.argmin(scan)]) <= xs[1] - xs[0]
    assert opt.score <= scan[np.argsort(scan)[1]]  # at least as good as the scan's second best


def test_optimise_from_the_command_line_writes_the_optimum(capsys, tmp_path):
    out = tmp_path / "opt"
    code, stdout, err = run(capsys, "design", "--vary", "platform_radius_m=0.10:0.18", "--require",
                            "psi=+-20,theta=+-20,z=0.2:0.3", "--grid", "3", "--optimise", "accuracy", "--maxiter",
                            "2", "--out", str(out), "--json", "--quiet")
    assert code == 0, err
    result = json.loads(stdout)
    assert result["feasible"] and 0.10 <= result["x"]["platform_radius_m"] <= 0.18
    best = load_machine(out / "best.toml")
    assert math.hypot(*best.limbs[0].platform_point[:2]) == pytest.approx(result["x"]["platform_radius_m"])
    code, _, err = run(capsys, "design", "--vary", "platform_radius_m=0.10:0.18", "--optimise", "cost", "--out",
                       str(tmp_path / "o2"), "--quiet")
    assert code == 2 and "cost needs a spec" in err


def test_the_monte_carlo_accuracy_study_on_dask_gives_the_same_grid(tmp_path):
    pytest.importorskip("distributed")
    base = ["accuracy", "--workspace", "position", "--samples", "5000", "--grid", "7", "--no-plot", "--quiet"]
    assert main([*base, "--out", str(tmp_path / "local")]) == 0
    assert run_apart(*base, "--out", str(tmp_path / "dask"), "--engine", "dask", "--workers", "2") == 0
    name = "position_grid.csv"
    assert (tmp_path / "local" / name).read_bytes() == (tmp_path / "dask" / name).read_bytes()


def test_the_calibration_study_on_dask_gives_the_same_cases(tmp_path):
    pytest.importorskip("distributed")
    base = ["calibrate", "study", "--quick", "--quiet"]
    assert main([*base, "--processes", "0", "--out", str(tmp_path / "local")]) == 0
    assert run_apart(*base, "--out", str(tmp_path / "dask"), "--engine", "dask", "--workers", "2") == 0

    def cases(folder):
        doc = json.loads((folder / "calibration_study.json").read_text())
        return [{k: v for k, v in c.items() if k != "seconds"} for c in doc["cases"]]

    assert cases(tmp_path / "dask") == cases(tmp_path / "local")


def test_limbs_of_a_head_file_are_found_under_head():
    tricept = load_machine("tricept_xy").raw
    assert field_slots(tricept, "limbs.1.joints.0.point_m[1]") == field_slots(tricept,
                                                                               "head.limbs.1.joints.0.point_m[1]")
    new = with_fields(tricept, [parse_vary("limbs.*.joints.0.point_m[2]=-1:1")], [0.01])
    assert {lb["joints"][0]["point_m"][2] for lb in new["head"]["limbs"]} == {0.01}


def test_an_output_that_is_a_file_is_refused(capsys, tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    code, _, err = run(capsys, "design", "--vary", "base_radius_m=0.18:0.22:2", "--out", str(f), "--quiet")
    assert code == 2 and err.startswith("hkmu: error: --out: ") and err.count("\n") == 1 and f.read_text() == "x"
