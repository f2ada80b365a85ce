"""``twin.io.plot``: the paper's figures from one real closed-loop run's output directory."""

from __future__ import annotations

import argparse
import csv
import json
from collections.abc import Callable
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest
from conftest import ROOT

from twin.io.outputs import summary_text, timeseries_text
from twin.io.plot import build_figures, cmd_plot, load_run, plot_run
from twin.run.loop import ClosedLoop
from twin.scenario import ScenarioError, load_scenario

ALL = [
    "path.png",
    "velocity.png",
    "disturbance.png",
    "input.png",
    "obstacle_velocity.png",
    "clearance.png",
    "cross_track.png",
]
IDEAL = {"sensors.camera.mode": '"ideal"', "sensors.sonar.mode": '"ideal"', "scenario.duration_s": "50"}


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real 50 s paper_curve_1obs run (ideal sensors, seed 0), written as ``twin run`` writes it."""
    sc = load_scenario(ROOT / "scenarios" / "paper_curve_1obs.toml", IDEAL)
    result = ClosedLoop(sc, seed=0).run()
    out = tmp_path_factory.mktemp("run")
    # As twin run writes them.
    (out / "timeseries.csv").write_text(timeseries_text(result.columns, result.rows))
    (out / "summary.json").write_text(summary_text(result.summary))
    return out


def _table(path: Path) -> dict[str, np.ndarray]:
    """The CSV read independently of twin.io.plot (numpy's structured reader)."""
    a = np.genfromtxt(path, delimiter=",", names=True, deletechars="")
    return {name: np.asarray(a[name], dtype=float) for name in a.dtype.names}


def _rewrite(src: Path, dst: Path, keep: Callable[[str], bool]) -> None:
    """Copy a CSV keeping only the columns ``keep`` accepts."""
    with src.open(newline="") as f:
        rows = list(csv.reader(f))
    idx = [j for j, name in enumerate(rows[0]) if keep(name)]
    with dst.open("w", newline="") as f:
        csv.writer(f).writerows([[row[j] for j in idx] for row in rows])


@pytest.mark.slow
def test_every_figure_is_a_real_png(run_dir: Path) -> None:
    paths = plot_run(run_dir)
    assert [p.name for p in paths] == ALL
    assert all(p.parent == run_dir / "figures" for p in paths)
    assert sorted(p.name for p in (run_dir / "figures").iterdir()) == sorted(ALL)  # no temporary leftovers
    for p in paths:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", p
        img = mpimg.imread(p)
        h, w = img.shape[:2]
        assert 400 <= h <= 2000 and 800 <= w <= 2000, (p.name, img.shape)
        rgb = img[..., :3]
        assert rgb.std() > 0.02, p.name  # not blank
        packed = (np.round(rgb * 255).astype(np.int64) * [65536, 256, 1]).sum(axis=-1)
        assert len(np.unique(packed)) > 50, p.name  # lines, text, antialiasing: not a flat image


@pytest.mark.slow
def test_path_figure_holds_the_track_and_marks_the_closest_approach(run_dir: Path) -> None:
    run = load_run(run_dir)
    fig = dict(build_figures(run))["path.png"]
    fig.draw_without_rendering()  # applies the equal aspect, which settles the limits
    ax = fig.axes[0]
    d = _table(run_dir / "timeseries.csv")
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    for xs, ys in ((d["x"], d["y"]), (d["obs0_x"], d["obs0_y"])):
        assert x0 <= np.nanmin(xs) and np.nanmax(xs) <= x1
        assert y0 <= np.nanmin(ys) and np.nanmax(ys) <= y1
    assert ax.get_aspect() == 1.0
    assert abs((x1 - x0) / (y1 - y0) - ax.bbox.width / ax.bbox.height) < 0.01  # equal axes on screen

    # Clearance recomputed from the positions with the paper's radii (0.3 m + 0.5 m).
    clearance = np.hypot(d["x"] - d["obs0_x"], d["y"] - d["obs0_y"]) - 0.3 - 0.5
    patches = {p.get_gid(): p for p in ax.patches}
    vehicle, obstacle = patches["closest0_vehicle"], patches["closest0_obstacle"]
    k = int(np.flatnonzero((d["x"] == vehicle.center[0]) & (d["y"] == vehicle.center[1]))[0])
    assert obstacle.center == pytest.approx((d["obs0_x"][k], d["obs0_y"][k]), abs=1e-12)
    assert vehicle.radius == pytest.approx(0.3) and obstacle.radius == pytest.approx(0.5, abs=1e-3)
    assert clearance[k] == pytest.approx(np.nanmin(clearance), abs=1e-4)  # the marked one is the closest
    assert clearance[k] == pytest.approx(d["obs0_clearance"][k], abs=1e-4)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert clearance[k] == pytest.approx(summary["clearance_m"], abs=0.02)  # 50 Hz there, 5 Hz here
    assert 30.0 < d["t"][k] < 50.0  # the obstacle crosses the path after 30 s
    # summary.json has no radii: the legend says where they came from.
    legend = [t.get_text() for t in fig.legends[0].get_texts()]
    assert "vehicle at closest approach, r 0.30 m (paper's default)" in legend
    assert "obstacle 0 at closest approach, safety r 0.50 m (from clearance)" in legend


@pytest.mark.slow
def test_radii_from_summary_json_when_it_has_them(run_dir: Path, tmp_path: Path) -> None:
    (tmp_path / "timeseries.csv").write_text((run_dir / "timeseries.csv").read_text())
    summary = json.loads((run_dir / "summary.json").read_text())
    summary |= {"vehicle_radius_m": 0.35, "safety_radii_m": [0.45]}
    (tmp_path / "summary.json").write_text(json.dumps(summary))
    fig = dict(build_figures(load_run(tmp_path)))["path.png"]
    patches = {p.get_gid(): p for p in fig.axes[0].patches}
    assert patches["closest0_vehicle"].radius == 0.35 and patches["closest0_obstacle"].radius == 0.45
    legend = [t.get_text() for t in fig.legends[0].get_texts()]
    assert "obstacle 0 at closest approach, safety r 0.45 m (summary.json)" in legend


@pytest.mark.slow
def test_figures_have_titles_labels_with_units_and_legends(run_dir: Path) -> None:
    for name, fig in build_figures(load_run(run_dir)):
        titles = fig.get_suptitle() + " ".join(ax.get_title() for ax in fig.axes)
        assert "paper_curve_1obs, seed 0" in titles, name
        for ax in fig.axes:
            assert ax.get_legend() is not None or fig.legends, name
            assert "(" in ax.get_ylabel() and ax.get_ylabel().endswith(")"), (name, ax.get_ylabel())
        assert fig.axes[-1].get_xlabel() == ("x (m)" if name == "path.png" else "t (s)")
    velocity = dict(build_figures(load_run(run_dir)))["velocity.png"]
    assert [ax.get_ylabel() for ax in velocity.axes] == [
        "surge u (m/s)",
        "sway v (m/s)",
        "yaw rate r (rad/s)",
    ]


@pytest.mark.slow
def test_without_obstacles_the_obstacle_figures_are_skipped(
    run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Also ``cmd_plot`` (``twin plot DIR``): one line per figure written, exit code 0."""
    _rewrite(run_dir / "timeseries.csv", tmp_path / "timeseries.csv", lambda name: not name.startswith("obs"))
    (tmp_path / "figures").mkdir()
    (tmp_path / "figures" / "clearance.png").write_bytes(b"stale")  # from an earlier run with obstacles
    assert cmd_plot(argparse.Namespace(dir=str(tmp_path))) == 0
    names = ["path.png", "velocity.png", "disturbance.png", "input.png", "cross_track.png"]
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == len(names)
    assert all(str(tmp_path / "figures" / name) in line for name, line in zip(names, lines, strict=True))
    assert sorted(p.name for p in (tmp_path / "figures").iterdir()) == sorted(names)  # the stale one is gone
    fig = dict(build_figures(load_run(tmp_path)))["path.png"]
    assert fig.axes[0].get_title().startswith(f"{tmp_path.name}, seed n/a")  # no summary.json


def _csv_text(run_dir: Path) -> str:
    return (run_dir / "timeseries.csv").read_text()


def _drop(column: str) -> Callable[[Path, Path], None]:
    def make(src: Path, d: Path) -> None:
        _rewrite(src / "timeseries.csv", d / "timeseries.csv", lambda name: name != column)

    return make


BAD: dict[str, tuple[Callable[[Path, Path], None], str]] = {
    "no directory": (lambda src, d: d.rmdir(), "no such directory"),
    "a file": (lambda src, d: (d.rmdir(), d.write_text("x")), "not a directory"),
    "no csv": (
        lambda src, d: (d / "summary.json").write_text("{}"),
        "no timeseries.csv (run `twin run` first)",
    ),
    "empty csv": (lambda src, d: (d / "timeseries.csv").write_text(""), "timeseries.csv: empty file"),
    "header only": (
        lambda src, d: (d / "timeseries.csv").write_text(_csv_text(src).splitlines()[0] + "\n"),
        "no data rows",
    ),
    "no x": (_drop("x"), "timeseries.csv: missing column 'x'"),
    "no obs0_vx_est": (_drop("obs0_vx_est"), "timeseries.csv: missing column 'obs0_vx_est'"),
    "not a number": (
        lambda src, d: (d / "timeseries.csv").write_text(_csv_text(src).replace("\n0.2,", "\nabc,", 1)),
        "line 3, column 't': not a number: 'abc'",
    ),
    "short row": (
        lambda src, d: (d / "timeseries.csv").write_text(
            _csv_text(src).rstrip("\n").rsplit(",", 1)[0] + "\n"
        ),
        "fields, the header has",
    ),
    "bad summary": (
        lambda src, d: (
            (d / "timeseries.csv").write_text(_csv_text(src)),
            (d / "summary.json").write_text("{not json"),
        ),
        "summary.json: not a readable JSON file",
    ),
}


@pytest.mark.slow
@pytest.mark.parametrize("case", BAD)
def test_bad_input_is_one_line_and_writes_nothing(case: str, run_dir: Path, tmp_path: Path) -> None:
    make, expected = BAD[case]
    target = tmp_path / "run"
    target.mkdir()
    make(run_dir, target)
    with pytest.raises(ScenarioError) as err:
        plot_run(target)
    message = str(err.value)
    assert "\n" not in message and expected in message and str(target) in message, message
    assert not (target / "figures").exists()
