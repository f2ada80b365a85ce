"""Studies (twin/study/): a tiny real study run locally and on a local Ray, killed and
resumed, a failing run, the report recomputed from results.csv, bad study files."""

from __future__ import annotations

import csv
import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT, run_twin
from scipy.stats import binomtest

from twin.scenario import ScenarioError
from twin.study import TIMING_COLUMNS, check_ray_address, load_study, read_results, run_study

STUDIES = sorted((ROOT / "scenarios" / "studies").glob("*.toml"))
SCENARIO = (ROOT / "scenarios" / "paper_curve_1obs.toml").as_posix()

# 2 x 2 grid x 2 seeds on a shortened scenario with the ideal sensors: 8 runs of 8 s.
TINY = f"""
[study]
name = "tiny"
description = "2 x 2 grid, 2 seeds, 8 s runs"
scenarios = ["{SCENARIO}"]
seeds = 2

[fixed]
sensors.camera.mode = "ideal"
sensors.sonar.mode = "ideal"
scenario.duration_s = 8.0

[grid]
controller.use_prior = [true, false]
controller.qu = [[0.1, 0.1], [1.0, 1.0]]
"""


def _write(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


def _comparable(rows: list[dict[str, str]]) -> list[dict[str, str]]:
    """results.csv rows sorted by run id, without the wall-clock columns."""
    out = [{k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in rows]
    return sorted(out, key=lambda r: r["run_id"])


@pytest.fixture(scope="module")
def tiny_local(tmp_path_factory: pytest.TempPathFactory) -> Path:
    base = tmp_path_factory.mktemp("tiny_local")
    study = _write(base / "tiny.toml", TINY)
    res = run_twin("study", str(study), "--out", str(base / "out"), "--workers", "2", timeout=600)
    assert res.returncode == 0, res.stderr
    assert "8 runs, 0 already done, 8 run now, 0 failed" in res.stdout
    return base / "out"


@pytest.mark.slow
def test_a_study_writes_one_row_per_run_with_every_summary_field(tiny_local: Path) -> None:
    rows = read_results(tiny_local / "results.csv")
    assert len(rows) == 8 and len({r["run_id"] for r in rows}) == 8
    assert {r["seed"] for r in rows} == {"1000", "1001"}  # study seeds start at 1000
    assert {(r["controller.use_prior"], r["controller.qu"]) for r in rows} == {
        ("true", "[0.1, 0.1]"), ("true", "[1.0, 1.0]"), ("false", "[0.1, 0.1]"), ("false", "[1.0, 1.0]"),
    }  # fmt: skip
    for r in rows:
        assert r["status"] == "ok" and r["error"] == ""
        summary = json.loads((tiny_local / "runs" / r["run_id"] / "summary.json").read_text())
        # Every summary field flattened, same values.
        assert float(r["cross_track_m.mean"]) == summary["cross_track_m"]["mean"]
        assert int(r["sensors.sonar.scans"]) == summary["sensors"]["sonar"]["scans"]
        assert float(r["sim_s"]) == pytest.approx(8.0, abs=0.01)
        assert (tiny_local / "runs" / r["run_id"] / "timeseries.csv").is_file()
        assert not (tiny_local / "runs" / r["run_id"] / "recording.rrd").exists()  # off in studies
    # A heavier input weight is a different run; another seed is a different run.
    by = {(r["controller.qu"], r["seed"], r["controller.use_prior"]): r for r in rows}
    assert (
        by[("[0.1, 0.1]", "1000", "true")]["travelled_m"] != by[("[1.0, 1.0]", "1000", "true")]["travelled_m"]
    )
    assert (
        by[("[0.1, 0.1]", "1000", "true")]["travelled_m"] != by[("[0.1, 0.1]", "1001", "true")]["travelled_m"]
    )


@pytest.mark.slow
def test_the_report_is_recomputed_from_results_csv(tiny_local: Path) -> None:
    """Each cell's figures in cells.csv and report.md, recomputed here from results.csv with
    independent code (scipy's Wilson interval, numpy's statistics)."""
    rows = read_results(tiny_local / "results.csv")
    cells = list(csv.DictReader(open(tiny_local / "cells.csv", encoding="utf-8")))
    assert len(cells) == 4
    report = (tiny_local / "report.md").read_text()
    first = report.split("\n| scenario |", 1)[1].split("\n\n", 1)[0]  # the cells' table
    table = [line for line in first.splitlines() if line.startswith("| paper_curve_1obs |")]
    assert len(table) == 4
    for cell, line in zip(cells, table, strict=True):
        members = [
            r
            for r in rows
            if r["controller.use_prior"] == cell["controller.use_prior"]
            and r["controller.qu"] == cell["controller.qu"]
        ]
        assert len(members) == int(cell["runs"]) == 2
        k = sum(r["success"] == "true" for r in members)
        ci = binomtest(k, len(members)).proportion_ci(method="wilson")
        assert float(cell["success_lo"]) == pytest.approx(ci.low, abs=1e-12)
        assert float(cell["success_hi"]) == pytest.approx(ci.high, abs=1e-12)
        clear = np.array([float(r["clearance_m"]) for r in members])
        assert float(cell["clearance_mean"]) == pytest.approx(clear.mean(), abs=1e-12)
        assert float(cell["clearance_std"]) == pytest.approx(clear.std(ddof=1), abs=1e-12)
        assert float(cell["clearance_min"]) == pytest.approx(clear.min(), abs=1e-12)
        assert float(cell["clearance_p5"]) == pytest.approx(np.percentile(clear, 5), abs=1e-12)
        travelled = np.mean([float(r["travelled_m"]) for r in members])
        assert float(cell["travelled_mean"]) == pytest.approx(travelled, abs=1e-12)
        # The markdown row shows the same numbers, rounded.
        cols = [c.strip() for c in line.strip("|").split("|")]
        assert cols[4] == f"{k}/2 ({100 * k / 2:.0f} %)"
        assert cols[5] == f"{100 * ci.low:.0f} %-{100 * ci.high:.0f} %"
        assert cols[6] == f"{clear.mean():.3f}" and cols[8] == f"{clear.min():.3f}"
        assert cols[10] == f"{travelled:.2f}"
    for png in ("success.png", "clearance.png"):
        assert (tiny_local / "figures" / png).stat().st_size > 10_000
        assert f"figures/{png}" in report


@pytest.mark.slow
def test_a_local_ray_gives_the_same_results(tiny_local: Path, tmp_path: Path) -> None:
    """The same study through `--ray` (a local Ray started by the study, two CPUs) gives the
    same results.csv as the local pool, row order and wall-clock columns aside."""
    study = _write(tmp_path / "tiny.toml", TINY)
    res = run_twin(
        "study", str(study), "--out", str(tmp_path / "out"), "--ray", "--workers", "2", timeout=600
    )
    assert res.returncode == 0, res.stderr
    ray_rows = _comparable(read_results(tmp_path / "out" / "results.csv"))
    local_rows = _comparable(read_results(tiny_local / "results.csv"))
    assert ray_rows == local_rows


@pytest.mark.slow
def test_ray_in_process_with_an_existing_local_instance(
    tiny_local: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """ray.init(num_cpus=2) first, then the study joins that instance (the test's own Ray)."""
    ray = pytest.importorskip("ray")
    monkeypatch.setenv("RAY_worker_niceness", "0")  # as a study's own local Ray (twin/study/)
    ctx = ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        # --ray HOST:PORT is checked with a real GCS call first: the real GCS passes it.
        check_ray_address(ctx.address_info["gcs_address"])
        study = load_study(_write(tmp_path / "tiny.toml", TINY), seeds=1)
        outcome = run_study(study, tmp_path / "out", ray_address=None)
    finally:
        ray.shutdown()
    assert (outcome.total, outcome.ran, outcome.failed, outcome.lost) == (4, 4, 0, 0)
    got = _comparable(read_results(tmp_path / "out" / "results.csv"))
    want = [r for r in _comparable(read_results(tiny_local / "results.csv")) if r["seed"] == "1000"]
    assert got == want


def _children(pid: int) -> list[int]:
    try:
        text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    except OSError:
        return []
    return [int(c) for c in text.split()]


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().split()[2]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.slow
def test_a_killed_study_resumes_with_nothing_lost_and_nothing_twice(tiny_local: Path, tmp_path: Path) -> None:
    """SIGKILL the `twin study` process once some runs are stored; its workers exit on their own;
    the same command then runs only what is missing, and results.csv equals the uninterrupted
    study's, with no duplicated row."""
    study = _write(tmp_path / "tiny.toml", TINY)
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "twin.cli", "study", str(study), "--out", str(out), "--workers", "2"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 300
    while len(list(out.glob("runs/*/summary.json"))) < 2:
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline
        time.sleep(0.05)
    workers = _children(proc.pid)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done_before = {p.parent.name: p.stat().st_mtime_ns for p in out.glob("runs/*/summary.json")}
    assert 2 <= len(done_before) < 8, "the kill came too late to test a resume"
    # The workers notice their driver is gone and exit (no orphan goes on computing).
    deadline = time.monotonic() + 10
    while any(_alive(w) for w in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(_alive(w) for w in workers)

    res = run_twin("study", str(study), "--out", str(out), "--workers", "2", timeout=600)
    assert res.returncode == 0, res.stderr
    m = re.search(r"8 runs, (\d+) already done, (\d+) run now, 0 failed", res.stdout)
    assert m, res.stdout
    # Runs stored before the kill are not run again (their files are untouched).
    assert int(m.group(1)) >= len(done_before) and int(m.group(1)) + int(m.group(2)) == 8
    for rid, mtime in done_before.items():
        assert (out / "runs" / rid / "summary.json").stat().st_mtime_ns == mtime
    rows = read_results(out / "results.csv")
    assert len(rows) == 8 and len({r["run_id"] for r in rows}) == 8
    assert _comparable(rows) == _comparable(read_results(tiny_local / "results.csv"))
    assert not list(out.rglob(".*"))  # no temporary file left
    # Started again when complete: nothing to run.
    res = run_twin("study", str(study), "--out", str(out), timeout=120)
    assert res.returncode == 0 and "8 already done, 0 run now" in res.stdout


@pytest.mark.slow
def test_a_run_that_raises_is_a_failed_row_not_the_end_of_the_study(tmp_path: Path) -> None:
    """One base scenario becomes unreadable after the study was checked (a file changed under a
    running study): its runs are failed rows with a one-line error; the other scenario's runs
    complete, and the report counts the failures."""
    good = tmp_path / "good.toml"
    bad = tmp_path / "bad.toml"
    text = (ROOT / "scenarios" / "paper_curve_1obs.toml").read_text()
    _write(good, text)
    _write(bad, text.replace('name = "paper_curve_1obs"', 'name = "doomed"'))
    study_file = _write(
        tmp_path / "s.toml",
        TINY.replace(f'["{SCENARIO}"]', '["good.toml", "bad.toml"]').replace(
            "controller.qu = [[0.1, 0.1], [1.0, 1.0]]\n", ""
        ),
    )
    study = load_study(study_file, seeds=1)
    bad.write_text("this is not TOML [", encoding="utf-8")
    outcome = run_study(study, tmp_path / "out", workers=2)
    assert (outcome.total, outcome.ran, outcome.failed) == (4, 4, 2)
    rows = read_results(tmp_path / "out" / "results.csv")
    failed = [r for r in rows if r["status"] == "failed"]
    assert len(rows) == 4 and {r["scenario"] for r in failed} == {"doomed"} and len(failed) == 2
    for r in failed:
        assert "not valid TOML" in r["error"] and "\n" not in r["error"]
        assert r["success"] == ""
    assert all(r["status"] == "ok" and r["success"] in ("true", "false") for r in rows if r not in failed)
    report = (tmp_path / "out" / "report.md").read_text()
    assert "## Runs that raised" in report and report.count("not valid TOML") == 2


def test_the_shipped_studies_load_with_their_sizes() -> None:
    names = {p.stem for p in STUDIES}
    assert {"table2", "scan_period", "sensor_realism", "eso_ablation"} <= names
    sizes = {p.stem: load_study(p) for p in STUDIES}
    # Only the fault studies (written with cases) have cases: the others' study.json pins are
    # what they were before cases existed.
    with_cases = {"faults", "degraded_mode", "degraded_mode_robust"}
    assert not any("cases" in s.identity() or s.cases for name, s in sizes.items() if name not in with_cases)
    faults = sizes["faults"]
    assert len(faults.cases) == 30 and len(faults.runs()) == 30 * 20 and min(faults.seeds) >= 1000
    # The degraded mode: both modes on the same 50 seeds, on cases that are the faults study's.
    dm = sizes["degraded_mode"]
    assert tuple(dict(dm.grid)["controller.degraded_mode"]) == ("stop", "avoid") and len(dm.seeds) == 50
    same = dict(faults.cases)
    assert all(same.get(label) == keys for label, keys in dm.cases)
    assert len(dm.runs()) == len(dm.cases) * 2 * 50
    t2 = sizes["table2"]
    assert len(t2.runs()) == 3 * 2 * 50 and min(t2.seeds) >= 1000
    assert len(t2.references) == 6
    sp = sizes["scan_period"]
    periods = dict(sp.grid)["sensors.sonar.scan_period_s"]
    assert len(periods) >= 6 and min(periods) <= 1.0 and max(periods) >= 12.0 and len(sp.seeds) >= 20
    assert dict(sp.fixed)["sensors.camera.mode"] == "ideal"
    sr = sizes["sensor_realism"]
    assert len(sr.runs()) == 3 * 2 * 2 * 2 * len(sr.seeds) and len(sr.seeds) >= 20
    # The robust method: both methods side by side up to 8 s at 50 seeds a point; the full factorial of
    # the robust method's four changes.
    rs = sizes["robust_sweep"]
    assert len(rs.scenario_names) == 6 and len(rs.seeds) >= 50
    assert max(dict(rs.grid)["sensors.sonar.scan_period_s"]) >= 8.0
    ra = sizes["robust_ablation"]
    assert len(ra.cells()) == 2 * 2**4 and dict(ra.fixed)["sensors.sonar.mode"] == "scanning"
    # Held-out seeds, except the solver check: the solver check defines "the same closed loop as IPOPT"
    # on the tests' seeds 0-4, and it tunes nothing.
    assert all(min(s.seeds) >= 1000 for name, s in sizes.items() if name != "solver_equivalence")
    assert tuple(sizes["solver_equivalence"].seeds) == (0, 1, 2, 3, 4)
    # Tuning is done on seeds no measuring study uses.
    tuned = {seed for name, s in sizes.items() if name.startswith("tuning_") for seed in s.seeds}
    measured = {seed for name, s in sizes.items() if not name.startswith("tuning_") for seed in s.seeds}
    assert tuned and not tuned & measured, sorted(tuned & measured)
    # --seeds N takes the first N.
    assert load_study(STUDIES[0], seeds=2).seeds == load_study(STUDIES[0]).seeds[:2]


HEAD = '[study]\nname = "x"\nscenarios = ["{s}"]\nseeds = 2\n'
BAD_STUDIES = [
    ("not toml [", "not valid TOML"),
    (HEAD + "bogus = 1\n", "study.bogus"),
    ('[study]\nname = "x"\nscenarios = []\nseeds = 2\n', "study.scenarios"),
    ('[study]\nname = "x"\nscenarios = ["missing.toml"]\nseeds = 2\n', "no such scenario file"),
    ('[study]\nname = "x"\nscenarios = ["{s}"]\nseeds = 0\n', "study.seeds = 0"),
    ('[study]\nname = "x"\nscenarios = ["{s}"]\nseeds = [1, 1]\n', "distinct"),
    ('[study]\nname = "../x"\nscenarios = ["{s}"]\nseeds = 2\n', "study.name"),
    (HEAD + "[grid]\ncontroller.k = 3\n", "grid.controller.k"),
    (HEAD + "[grid]\ncontroller.k = []\n", "non-empty"),
    (
        HEAD + "[grid]\nsensors.sonar.scan_period_s = [2, -1]\n",
        "sensors.sonar.scan_period_s = -1",
    ),
    (
        HEAD + "[fixed]\ncontroller.bogus = 1\n",
        "controller.bogus",
    ),
    (
        HEAD + "[fixed]\ncontroller.k = 1.0\n[grid]\ncontroller.k = [1.0, 2.0]\n",
        "also in [fixed]",
    ),
    (HEAD + '[report]\nx = "controller.k"\n', "report.x"),
    (HEAD + "[surprise]\n", "unknown key"),
    (HEAD + '[[case]]\nlabel = "typo"\ncontroller.bogus = 1\n', "with case=typo: "),
]


@pytest.mark.parametrize(("text", "needle"), BAD_STUDIES)
def test_bad_study_files_exit_2_with_one_line_and_write_nothing(
    tmp_path: Path, text: str, needle: str
) -> None:
    study = _write(tmp_path / "bad.toml", text.replace("{s}", SCENARIO))
    out = tmp_path / "out"
    res = run_twin("study", str(study), "--out", str(out))
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and "bad.toml" in lines[0], res.stderr
    assert not out.exists()


@pytest.mark.slow
def test_bad_arguments_and_a_foreign_directory(tmp_path: Path, tiny_local: Path) -> None:
    study = _write(tmp_path / "tiny.toml", TINY)
    for args, needle in (
        (("--workers", "0"), "--workers: '0': must be an integer in [1, 256]"),
        (("--seeds", "0"), "--seeds: '0': must be an integer in [1, 100000]"),
        (("--seeds", "x"), "--seeds: 'x': must be an integer"),
    ):
        res = run_twin("study", str(study), "--out", str(tmp_path / "o"), *args)
        assert res.returncode == 2 and needle in res.stderr and len(res.stderr.strip().splitlines()) == 1
        assert not (tmp_path / "o").exists()
    # The same DIR with a different study file: refused, nothing touched.
    other = _write(tmp_path / "other.toml", TINY.replace("controller.use_prior = [true, false]", ""))
    before = (tiny_local / "results.csv").read_bytes()
    res = run_twin("study", str(other), "--out", str(tiny_local))
    assert res.returncode == 2 and "different study" in res.stderr, res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
    assert (tiny_local / "results.csv").read_bytes() == before
    # A directory that holds something else is not taken over.
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "notes.txt").write_text("mine")
    res = run_twin("study", str(study), "--out", str(tmp_path / "busy"))
    assert res.returncode == 2 and "not empty" in res.stderr


def test_ray_missing_says_how_to_install_it(tmp_path: Path) -> None:
    """Without Ray, --ray exits 2 with one line saying how to install it. Ray's absence is made
    with a package directory that shadows it and fails to import, as a missing one does."""
    shadow = tmp_path / "shadow" / "ray"
    shadow.mkdir(parents=True)
    (shadow / "__init__.py").write_text("raise ImportError(\"No module named 'ray'\")\n")
    study = _write(tmp_path / "tiny.toml", TINY)
    env = {**os.environ, "PYTHONPATH": str(tmp_path / "shadow")}
    res = subprocess.run(
        [sys.executable, "-m", "twin.cli", "study", str(study), "--out", str(tmp_path / "o"), "--ray"],
        capture_output=True, text=True, cwd=ROOT, env=env, timeout=120,
    )  # fmt: skip
    assert res.returncode == 2, res.stderr
    assert res.stderr.strip().splitlines() == [
        "twin: --ray: Ray is not installed; install it with: pip install -e '.[cluster]'"
    ]
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_progress_bar_on_a_terminal_only(tmp_path: Path, tiny_local: Path) -> None:
    """tqdm's bar over runs on a terminal (here a pseudo-terminal); nothing of it when piped."""
    import pty

    study = _write(tmp_path / "tiny.toml", TINY)
    out = tmp_path / "out"
    # Piped: the first invocation runs one seed; no bar on stderr.
    res = run_twin("study", str(study), "--out", str(out), "--seeds", "1", timeout=300)
    assert res.returncode == 0 and "\r" not in res.stderr and "run/s" not in res.stderr, res.stderr
    # On a terminal: the remaining runs with a bar counting done / total from what is done.
    master, slave = pty.openpty()
    proc = subprocess.Popen(
        [sys.executable, "-m", "twin.cli", "study", str(study), "--out", str(out)],
        cwd=ROOT, stdin=slave, stdout=subprocess.PIPE, stderr=slave, text=True,
    )  # fmt: skip
    os.close(slave)
    chunks = []
    while True:
        try:
            data = os.read(master, 4096)
        except OSError:
            break
        if not data:
            break
        chunks.append(data)
    proc.wait(timeout=300)
    os.close(master)
    screen = b"".join(chunks).decode(errors="replace")
    assert proc.returncode == 0
    assert "tiny:" in screen and "4/8" in screen and "8/8" in screen and "failed=0" in screen, screen


def test_wilson_interval_edges() -> None:
    from twin.study.report import wilson

    assert all(math.isnan(v) for v in wilson(0, 0))  # no runs, no interval
    for k, n in ((0, 10), (10, 10), (3, 7), (49, 50)):
        lo, hi = wilson(k, n)
        ci = binomtest(k, n).proportion_ci(method="wilson")
        assert math.isclose(lo, ci.low, abs_tol=1e-12) and math.isclose(hi, ci.high, abs_tol=1e-12)


def test_study_errors_name_the_study_file(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match=r"s\.toml: study\.seeds = -2: must be a seed count in \[1, "):
        load_study(
            _write(tmp_path / "s.toml", f'[study]\nname = "x"\nscenarios = ["{SCENARIO}"]\nseeds = -2\n')
        )


@pytest.mark.slow
def test_twin_plot_on_a_study_run_and_on_bad_input(tiny_local: Path, tmp_path: Path) -> None:
    """`twin plot DIR` as a user runs it, on one of a study's run directories (a study writes
    what `twin run` writes), and exit 2 with one line on a directory without a run."""
    run_dir = tmp_path / "run"
    src = tiny_local / "runs" / "paper_curve_1obs.use_prior=true.qu=0.1_0.1.seed1000"
    run_dir.mkdir()
    for name in ("timeseries.csv", "summary.json"):
        (run_dir / name).write_bytes((src / name).read_bytes())
    res = run_twin("plot", str(run_dir))
    assert res.returncode == 0, res.stderr
    pngs = sorted(p.name for p in (run_dir / "figures").glob("*.png"))
    assert pngs == sorted(
        ["path.png", "velocity.png", "disturbance.png", "input.png", "obstacle_velocity.png",
         "clearance.png", "cross_track.png"]
    )  # fmt: skip
    res = run_twin("plot", str(tmp_path / "nothing"))
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert not (tmp_path / "nothing").exists()


@pytest.mark.slow
def test_record_keeps_one_recording_per_run(tmp_path: Path) -> None:
    """--record (here run_study(record=True)): each run's recording.rrd, readable by Rerun's own
    reader, with as many vehicle poses as the run's time series has rows."""
    from rerun.chunk import RrdReader

    text = TINY.replace("seeds = 2", "seeds = [1000]").replace(
        "scenario.duration_s = 8.0", "scenario.duration_s = 3.0"
    )
    # A grid key that is also a summary field: the grid keeps its column, the summary's value
    # (the period the ideal sonar really had) gets its own.
    text = text.replace("controller.qu = [[0.1, 0.1], [1.0, 1.0]]\n", "").replace(
        "controller.use_prior = [true, false]", "sensors.sonar.scan_period_s = [1.0]"
    )
    study = load_study(_write(tmp_path / "rec.toml", text))
    outcome = run_study(study, tmp_path / "out", workers=1, record=True)
    assert (outcome.total, outcome.failed) == (1, 0)
    (row,) = read_results(tmp_path / "out" / "results.csv")
    assert (
        row["sensors.sonar.scan_period_s"] == "1.0"
        and float(row["summary.sensors.sonar.scan_period_s"]) == 1.0
    )
    assert int(row["sensors.sonar.scans"]) == 3  # at 1, 2 and 3 s
    run = tmp_path / "out" / "runs" / "paper_curve_1obs.scan_period_s=1.seed1000"
    n_rows = len((run / "timeseries.csv").read_text().splitlines()) - 1
    poses = sum(
        c.num_rows for c in RrdReader(str(run / "recording.rrd")).stream().to_chunks()
        if str(c.entity_path).lstrip("/") == "world/vehicle" and not c.is_static
    )  # fmt: skip
    assert n_rows == 16 and poses == n_rows  # t = 0, 0.2, ..., 3.0 s


# Cases: one-at-a-time variants (x the grid). TINY's fixed keys, a grid of one key and three
# cases: a baseline with no keys, one with a dotted key, one with a nested table.
CASES = f"""
[study]
name = "cases"
scenarios = ["{SCENARIO}"]
seeds = [1000, 1001]

[fixed]
sensors.camera.mode = "ideal"

[[case]]
label = "baseline"

[[case]]
label = "short"
scenario.duration_s = 4.0

[[case]]
label = "slow_scan-4.0"
[case.sensors.sonar]
scan_period_s = 4.0

[grid]
controller.use_prior = [true, false]
"""


def test_cases_times_the_grid_give_the_run_ids_and_overrides(tmp_path: Path) -> None:
    from twin.study import results_columns

    study = load_study(_write(tmp_path / "cases.toml", CASES))
    assert study.cell_keys == ["case", "controller.use_prior"]
    assert [dict(c) for c in study.cells()] == [
        {"case": case, "controller.use_prior": prior}
        for case in ("baseline", "short", "slow_scan-4.0")
        for prior in (True, False)
    ]  # cases outer
    ids = [rid for rid, *_ in study.runs()]
    assert ids == [
        f"paper_curve_1obs.case={case}.use_prior={prior}.seed{seed}"
        for case in ("baseline", "short", "slow_scan-4.0")
        for prior in ("true", "false")
        for seed in (1000, 1001)
    ]
    jobs = {j.run_id: j for j in study.jobs()}
    camera = ("sensors.camera.mode", '"ideal"')
    # fixed, then the case's keys, then the grid cell.
    assert jobs["paper_curve_1obs.case=baseline.use_prior=true.seed1000"].overrides == (
        camera, ("controller.use_prior", True),
    )  # fmt: skip
    assert jobs["paper_curve_1obs.case=short.use_prior=false.seed1001"].overrides == (
        camera, ("scenario.duration_s", 4.0), ("controller.use_prior", False),
    )  # fmt: skip
    assert jobs["paper_curve_1obs.case=slow_scan-4.0.use_prior=true.seed1000"].overrides == (
        camera, ("sensors.sonar.scan_period_s", 4.0), ("controller.use_prior", True),
    )  # fmt: skip
    ident = study.identity()
    assert ident["cases"] == [
        ["baseline", []], ["short", [["scenario.duration_s", 4.0]]],
        ["slow_scan-4.0", [["sensors.sonar.scan_period_s", 4.0]]],
    ]  # fmt: skip
    assert json.loads(json.dumps(ident)) == ident  # what study.json pins
    # The case is a column after the seed; its keys are not columns (the label says them).
    assert results_columns(study, []) == ["run_id", "scenario", "seed", "case", "controller.use_prior",
                                          "status", "error"]  # fmt: skip
    # No grid: the run id is the case alone; cases count against the cell bound.
    text = CASES.replace("[grid]\ncontroller.use_prior = [true, false]\n", "")
    alone = load_study(_write(tmp_path / "alone.toml", text), seeds=1)
    assert [rid for rid, *_ in alone.runs()] == [
        "paper_curve_1obs.case=baseline.seed1000", "paper_curve_1obs.case=short.seed1000",
        "paper_curve_1obs.case=slow_scan-4.0.seed1000",
    ]  # fmt: skip


def test_a_study_without_cases_keeps_its_identity() -> None:
    """Output directories are pinned by identity(): a study with no [[case]] has no "cases"
    entry (the shipped results keep no study.json to compare with; every shipped study is
    checked in the test above), and its run ids and results.csv columns are those of its
    shipped results."""
    from twin.study import results_columns

    t2 = load_study(ROOT / "scenarios" / "studies" / "table2.toml")
    ident = t2.identity()
    assert list(ident) == ["format", "name", "scenarios", "fixed", "grid"] and "cases" not in ident
    assert t2.cases == () and t2.cell_keys == t2.grid_keys
    shipped = ROOT / "scenarios" / "studies" / "results" / "table2" / "results.csv"
    assert [r["run_id"] for r in read_results(shipped)] == [rid for rid, *_ in t2.runs()]
    header = next(csv.reader(open(shipped, encoding="utf-8")))
    assert results_columns(t2, [])[:6] == header[:6] == [
        "run_id", "scenario", "seed", "controller.use_prior", "status", "error",
    ]  # fmt: skip


CASE_HEAD = f'[study]\nname = "x"\nscenarios = ["{SCENARIO}"]\nseeds = 1\n'
BAD_CASES = [
    ("case = 1\n" + CASE_HEAD, "case = 1: must be an array of tables [[case]]"),
    (CASE_HEAD + "[[case]]\ncontroller.use_prior = true\n", "case.0.label = None: every case needs a label"),
    (CASE_HEAD + '[[case]]\nlabel = "a/b"\n', "case.0.label = 'a/b': every case needs a label"),
    (CASE_HEAD + '[[case]]\nlabel = "a"\n[[case]]\nlabel = "a"\n',
     "case.1.label = 'a': labels must be unique; case.0 has it too"),
    (CASE_HEAD + '[fixed]\nscenario.duration_s = 4.0\n[[case]]\nlabel = "a"\nscenario.duration_s = 2.0\n',
     "case.0.scenario.duration_s = 2.0: is also in [fixed]"),
    (CASE_HEAD + '[[case]]\nlabel = "a"\n[[case]]\nlabel = "b"\ncontroller.use_prior = true\n'
     "[grid]\ncontroller.use_prior = [true, false]\n",
     "case.1.controller.use_prior = True: is also a grid key"),
    (CASE_HEAD + '[[case]]\nlabel = "ok"\n[[case]]\nlabel = "typo"\ncontroller.bogus = 1\n',
     "paper_curve_1obs.toml with case=typo: "),
    (CASE_HEAD + '[[case]]\nlabel = "a"\n[[reference]]\nscenario = "paper_curve_1obs"\n'
     'where = { case = "b" }\n', "reference.0.where.case = 'b': must be a case label: a"),
]  # fmt: skip


@pytest.mark.parametrize(("text", "needle"), BAD_CASES)
def test_bad_cases_fail_with_one_line(tmp_path: Path, text: str, needle: str) -> None:
    with pytest.raises(ScenarioError) as info:
        load_study(_write(tmp_path / "bad.toml", text))
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith(str(tmp_path / "bad.toml")) and needle in msg, msg
    if "typo" in needle:  # the scenario's own message names the key and the value
        assert "controller.bogus = 1" in msg


@pytest.mark.slow
def test_a_study_with_cases_runs_each_case_as_its_own_scenario(tmp_path: Path) -> None:
    """Two cases, one seed, 2 s and 1 s runs: results.csv and cells.csv have the case column,
    the cases really ran different scenarios, and the report and its figures group by case."""
    import dataclasses

    from twin.study.report import write_report

    text = f"""
[study]
name = "two_cases"
scenarios = ["{SCENARIO}"]
seeds = [1000]

[fixed]
sensors.camera.mode = "ideal"
sensors.sonar.mode = "ideal"

[[case]]
label = "long"
scenario.duration_s = 2.0

[[case]]
label = "short"
scenario.duration_s = 1.0

[grid]
sensors.sonar.scan_period_s = [1.0]

[report]
x = "sensors.sonar.scan_period_s"

[[reference]]
scenario = "paper_curve_1obs"
where = {{ case = "short" }}
travelled_m = 0.5
"""
    study = load_study(_write(tmp_path / "two.toml", text))
    out = tmp_path / "out"
    outcome = run_study(study, out, workers=1)
    assert (outcome.total, outcome.ran, outcome.failed) == (2, 2, 0)
    rows = read_results(out / "results.csv")
    header = next(csv.reader(open(out / "results.csv", encoding="utf-8")))
    assert header[:7] == [
        "run_id",
        "scenario",
        "seed",
        "case",
        "sensors.sonar.scan_period_s",
        "status",
        "error",
    ]
    assert "scenario.duration_s" not in header
    by = {r["case"]: r for r in rows}
    assert by["long"]["run_id"] == "paper_curve_1obs.case=long.scan_period_s=1.seed1000"
    assert float(by["long"]["sim_s"]) == pytest.approx(2.0, abs=0.01)
    assert float(by["short"]["sim_s"]) == pytest.approx(1.0, abs=0.01)
    assert float(by["short"]["travelled_m"]) < float(by["long"]["travelled_m"])
    cells = list(csv.DictReader(open(out / "cells.csv", encoding="utf-8")))
    assert [(c["case"], c["runs"]) for c in cells] == [("long", "1"), ("short", "1")]
    assert list(cells[0])[:3] == ["scenario", "case", "sensors.sonar.scan_period_s"]
    report = (out / "report.md").read_text()
    assert "Cases: `long`: `scenario.duration_s = 2.0`; `short`: `scenario.duration_s = 1.0`." in report
    assert "| paper_curve_1obs | long | 1.0 | 1 |" in report
    # The reference row found its cell by the case alone (our travelled distance, not n/a).
    (ref_line,) = [
        line for line in report.splitlines() if line.startswith("| paper_curve_1obs | case=short |")
    ]
    assert ref_line.rstrip(" |").endswith(f"{float(by['short']['travelled_m']):.2f}")
    for png in ("success.png", "clearance.png"):  # curves against x, one per case
        assert (out / "figures" / png).stat().st_size > 10_000
    # Without an x axis: one bar per cell, labelled with its case.
    (out / "figures" / "success.png").unlink()
    write_report(dataclasses.replace(study, x_key=None), out, rows)
    assert (out / "figures" / "success.png").stat().st_size > 10_000


@pytest.mark.parametrize("with_cases", [False, True])
def test_the_reference_section_is_headed_by_its_label(tmp_path: Path, with_cases: bool) -> None:
    """[report] reference_label heads the report's comparison, with or without [[case]] tables
    (it was once overwritten by the cases' loop variable: "## Against None")."""
    from twin.study import write_report

    text = (
        f'[study]\nname = "x"\nscenarios = ["{SCENARIO}"]\nseeds = 1\n'
        + ('[[case]]\nlabel = "base"\n' if with_cases else "")
        + '[report]\nreference_label = "the paper\'s Table 2"\n'
        '[[reference]]\nscenario = "paper_curve_1obs"\nsuccess_rate = 1.0\n'
    )
    study = load_study(_write(tmp_path / "s.toml", text))
    assert study.reference_label == "the paper's Table 2"
    write_report(study, tmp_path, [])
    report = (tmp_path / "report.md").read_text()
    assert "## Against the paper's Table 2\n" in report and "Against None" not in report, report
