"""The whole method in the twin: paper_curve_1obs closed loop, determinism, the CLI."""

from __future__ import annotations

import csv
import json

import pytest
from conftest import ROOT, run_twin

from twin.loop import ClosedLoop, timeseries_columns
from twin.scenario import load_scenario

SUMMARY_KEYS = {
    "success", "reached_goal", "collisions", "contacts", "clearance_m", "travelled_m", "path_length_m",
    "cross_track_m", "nmpc_ms", "nmpc_failures", "sim_s", "wall_s", "realtime_factor", "seed", "scenario",
}  # fmt: skip
WALL_KEYS = {"wall_s", "realtime_factor", "nmpc_ms"}


@pytest.fixture(scope="module")
def one_obstacle_run() -> dict:
    return ClosedLoop(load_scenario(ROOT / "scenarios" / "paper_curve_1obs.toml"), seed=0).run().summary


def test_paper_curve_1obs_succeeds(one_obstacle_run: dict) -> None:
    s = one_obstacle_run
    assert set(s) == SUMMARY_KEYS
    assert s["success"] and s["reached_goal"]
    assert s["collisions"] == 0 and s["contacts"] == 0
    assert s["clearance_m"] > 0.0
    assert s["nmpc_failures"] == 0
    assert s["travelled_m"] >= s["path_length_m"] - 0.5


def test_same_seed_same_summary(one_obstacle_run: dict) -> None:
    again = ClosedLoop(load_scenario(ROOT / "scenarios" / "paper_curve_1obs.toml"), seed=0).run().summary
    assert {k: v for k, v in again.items() if k not in WALL_KEYS} == {
        k: v for k, v in one_obstacle_run.items() if k not in WALL_KEYS
    }


def test_without_avoidance_the_crossing_obstacle_collides() -> None:
    """Guards the scenario: it must be a real conflict (PAPER.md section 7)."""
    sc = load_scenario(
        ROOT / "scenarios" / "paper_curve_1obs.toml", {"controller.q_c": "0", "controller.q_cp": "0"}
    )
    s = ClosedLoop(sc, seed=0).run().summary
    assert s["collisions"] >= 1


def test_twin_run_writes_summary_and_timeseries(tmp_path) -> None:
    out = tmp_path / "run"
    res = run_twin("run", "scenarios/pool_line.toml", "--out", str(out), "--seed", "3")
    assert res.returncode == 0, res.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary) == SUMMARY_KEYS and summary["seed"] == 3
    with open(out / "timeseries.csv") as f:
        rows = list(csv.reader(f))
    assert rows[0] == timeseries_columns(1)
    assert len(rows) > 10 and all(len(r) == len(rows[0]) for r in rows)
    assert "\r" not in res.stderr  # no progress bar when output is piped


@pytest.mark.parametrize(
    "args",
    [
        ("run", "scenarios/missing.toml"),
        ("run", "scenarios/pool_line.toml", "--set", "controller.nc=0"),
        ("run", "scenarios/pool_line.toml", "--set", "controller.bogus=1"),
        ("run", "scenarios/pool_line.toml", "--set", "noequals"),
        ("run", "scenarios/pool_line.toml", "--seed", "x"),
    ],
)
def test_twin_run_bad_input_exits_2_with_one_line(args, tmp_path) -> None:
    res = run_twin(*args, "--out", str(tmp_path / "o"))
    assert res.returncode == 2, res.stderr
    assert len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert not (tmp_path / "o").exists()
