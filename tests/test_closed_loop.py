"""The whole method in the twin: paper_curve_1obs closed loop, determinism, the CLI."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from conftest import ROOT, assert_same_run, run_twin, without_wall

from twin.run.loop import ClosedLoop, timeseries_columns
from twin.scenario import load_scenario

SUMMARY_KEYS = {
    "success", "reached_goal", "status", "diverged_at_s", "divergence", "collisions", "contacts",
    "clearance_m", "travelled_m", "reversing_s", "path_length_m", "cross_track_m", "nmpc_ms",
    "nmpc_failures", "nmpc_overruns", "sim_s",
    "wall_s", "realtime_factor", "timing", "seed", "scenario", "sensors", "faults",
}  # fmt: skip
TIMING_KEYS = {"physics_s", "solver_s", "camera_s", "sonar_s", "other_s"}


@pytest.fixture(scope="module")
def one_obstacle_run() -> dict:
    return ClosedLoop(load_scenario(ROOT / "scenarios" / "paper_curve_1obs.toml"), seed=0).run().summary


@pytest.mark.slow
def test_paper_curve_1obs_succeeds(one_obstacle_run: dict) -> None:
    """The whole method on the scenario's realistic sensors: the pose from rendered frames, the
    obstacle from a scanning sonar."""
    s = one_obstacle_run
    assert set(s) == SUMMARY_KEYS
    assert s["success"] and s["reached_goal"]
    assert s["collisions"] == 0 and s["contacts"] == 0
    assert s["clearance_m"] > 0.0
    assert s["nmpc_failures"] == 0
    assert s["travelled_m"] >= s["path_length_m"] - 0.5
    cam, son = s["sensors"]["camera"], s["sensors"]["sonar"]
    assert cam["mode"] == "rendered" and son["mode"] == "scanning"
    # 10 frames/s over the run, every one found, sub-centimetre against the truth.
    assert cam["frames"] == pytest.approx(10 * s["sim_s"], abs=2) and cam["misses"] == 0
    assert max(cam["pose_rms"]["x_m"], cam["pose_rms"]["y_m"]) < 0.01 and cam["pose_rms"]["psi_deg"] < 1.0
    # Full turns of 100 pings at 27.63 ms; the obstacle tracked, no false track.
    assert son["scan_period_s"] == pytest.approx(100 * (2 * 4.0 / 1500 + 0.0223))
    assert son["scans"] == int(s["sim_s"] / son["scan_period_s"] + 1e-9)
    assert son["pings"] == pytest.approx(100 * s["sim_s"] / son["scan_period_s"], abs=1)
    assert son["detections"] >= 5 and son["false_tracks"] == 0


def test_timing_splits_the_wall_time_among_the_parts_that_ran() -> None:
    """summary.json's timing: the parts add up to wall_s, and each part that ran took time: a
    short run with the rendered camera and the scanning sonar solves, renders and pings."""
    sc = load_scenario(ROOT / "scenarios" / "paper_curve_1obs.toml", {"scenario.duration_s": "3"})
    s = ClosedLoop(sc, seed=0).run().summary
    t = s["timing"]
    assert set(t) == TIMING_KEYS
    assert sum(t.values()) == pytest.approx(s["wall_s"], rel=1e-9)
    assert all(t[k] > 0.0 for k in ("physics_s", "solver_s", "camera_s", "sonar_s"))
    assert t["physics_s"] + t["solver_s"] + t["camera_s"] + t["sonar_s"] < s["wall_s"]


def test_a_camera_that_never_sees_the_marker_is_reported_not_fatal() -> None:
    """Lost sensor data: every frame is a miss (heavy blur), the controller never gets a pose and
    keeps the fins off; the run completes and says so."""
    sc = load_scenario(
        ROOT / "scenarios" / "pool_line.toml",
        {"sensors.camera.blur_sigma_px": "8", "scenario.duration_s": "3"},
    )
    res = ClosedLoop(sc, seed=0).run()
    s = res.summary
    cam = s["sensors"]["camera"]
    assert cam["frames"] == 31 and cam["misses"] == 31 and cam["detections"] == 0
    assert s["sensors"]["control_cycles_without_pose"] == 16  # t = 0, 0.2, ..., 3.0 s
    assert not s["reached_goal"] and s["nmpc_ms"]["median"] != s["nmpc_ms"]["median"]  # NaN: never solved
    cols = res.columns
    assert np.all(res.rows[:, [cols.index("fin_left_hz"), cols.index("fin_right_hz")]] == 0.0)


def test_missed_frames_make_the_eso_coast() -> None:
    """After a pose, a frame without the marker advances the autopilot's ESO on its model alone,
    with the input the autopilot applied itself."""
    from controllers.autopilot import Autopilot
    from sensors.camera import CameraParams, OverheadCamera
    from twin import autopilot_config
    from twin.physics.sim import Twin
    from twin.run.instruments import PoseSensing

    sc = load_scenario(ROOT / "scenarios" / "paper_curve_1obs.toml")
    tw = Twin(sc)
    tw.reset(0)
    ap = Autopilot(autopilot_config(sc), sc.path.waypoints, sc.path.desired_speed_mps)
    ps = PoseSensing(sc, tw, seed=0)
    ps.capture(0.0, tw.truth())
    for m in ps.deliver(0.05):
        ap.on_pose(m.t_capture, m.pose)
    assert ap.initialised and ap.t_eso == 0.0
    cmd = ap.control(0.05)  # the first cycle: an input the ESO integrates over the next interval
    assert cmd.plan.solved is not None and cmd.wrench[0] > 0.0
    blind = OverheadCamera(tw.model, tw.data, CameraParams(blur_sigma_px=8.0), np.random.default_rng(0))
    ps.close()
    ps.camera = blind
    u0 = ap.eso.velocity[0]
    ps.capture(0.1, tw.truth())
    delivered = ps.deliver(0.15)
    blind.close()
    assert blind.misses == 1 and [m.pose for m in delivered] == [None]
    for m in delivered:
        ap.on_pose(m.t_capture, m.pose)
    assert ap.t_eso == pytest.approx(0.1)  # the ESO moved on to the missed frame's time
    assert ap.eso.velocity[0] > u0  # coasting under the applied surge: the model accelerates it
    np.testing.assert_allclose(ap.last_pose, tw.truth()[:3], atol=0.005)  # still the last real pose


@pytest.mark.slow
def test_same_seed_same_summary(one_obstacle_run: dict) -> None:
    again = ClosedLoop(load_scenario(ROOT / "scenarios" / "paper_curve_1obs.toml"), seed=0).run().summary
    assert without_wall(again) == without_wall(one_obstacle_run)


@pytest.mark.slow
def test_without_avoidance_the_crossing_obstacle_collides() -> None:
    """Guards the scenario: it must be a real conflict (docs/method.md §12.29)."""
    sc = load_scenario(
        ROOT / "scenarios" / "paper_curve_1obs.toml", {"controller.q_c": "0", "controller.q_cp": "0"}
    )
    s = ClosedLoop(sc, seed=0).run().summary
    assert s["collisions"] >= 1


@pytest.mark.slow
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


def test_any_object_with_the_four_methods_can_be_the_controller() -> None:
    """A user's controller in the twin's loop: it gets the camera's poses and the sonar's scans
    (anonymous detections) and returns fin frequencies; the autopilot is not involved."""
    from controllers.autopilot import Command

    class Hold:
        """Holds the fins; counts what it is given."""

        def __init__(self) -> None:
            self.poses: list[tuple[float, object]] = []
            self.scans: list[tuple[float, list]] = []

        def on_pose(self, t_capture: float, pose: np.ndarray | None) -> None:
            self.poses.append((t_capture, pose))

        def believed_pose(self, t: float) -> tuple[np.ndarray, np.ndarray] | None:
            return None

        def on_scan(self, t: float, detections: list) -> list[int]:
            self.scans.append((t, detections))
            return list(range(len(detections)))

        def control(self, t: float) -> Command:
            pose = self.poses[-1][1] if self.poses else None
            return Command(
                fin_hz=(12.0, 11.0), pose_measured=pose if pose is not None else np.full(3, np.nan)
            )

    sc = load_scenario(
        ROOT / "scenarios" / "pool_line.toml", {"scenario.duration_s": 6.0, "sensors.camera.mode": "ideal"}
    )
    user = Hold()
    res = ClosedLoop(sc, seed=0, controller=user).run()
    s = res.summary
    assert (
        s["status"] == "completed"
        and s["nmpc_failures"] == 0
        and s["nmpc_ms"]["median"] != s["nmpc_ms"]["median"]
    )
    assert len(user.poses) == s["sensors"]["camera"]["frames"] == 301  # 50 Hz for 6 s, t = 0 included
    assert [t for t, _ in user.scans] == pytest.approx([2.0, 4.0, 6.0])  # the ideal sonar every 2 s
    assert all(len(d) == 1 and len(d[0]) == 3 for _, d in user.scans)  # (x, y, stamp), no true id
    cols = res.columns
    assert np.all(res.rows[:, cols.index("fin_left_hz")] == 12.0)
    assert np.all(np.isnan(res.rows[:, cols.index("obs0_x_est")]))  # it reported no tracks
    assert s["travelled_m"] > 0.5  # 12 and 11 Hz drive it forward, as twin drive does
    assert s["timing"]["solver_s"] == 0.0  # no NMPC of the twin's ran: its time is the user's


def test_kept_render_contexts_give_a_new_ones_run() -> None:
    """A rendered run whose camera takes the contexts the last run's gave back (what a study
    worker's second run does) is, to the bit, the run with new contexts."""
    from sensors import camera

    ov = {"scenario.duration_s": "8", "sensors.camera.mode": '"rendered"', "sensors.sonar.mode": '"ideal"'}
    sc = load_scenario(ROOT / "scenarios" / "paper_curve_1obs.toml", ov)
    camera.free_kept_render_contexts()
    ClosedLoop(sc, seed=3).run()
    reused = camera._VIEWS.reused
    kept = ClosedLoop(sc, seed=4).run()
    assert camera._VIEWS.reused == reused + 2
    camera.free_kept_render_contexts()
    new = ClosedLoop(sc, seed=4).run()
    assert kept.summary["sensors"]["camera"]["frames"] == 81  # 10 Hz for 8 s, t = 0 included
    assert_same_run(kept, new)


@pytest.mark.parametrize("solver", ["ipopt", "sqp_codegen"])
def test_a_kept_nmpc_gives_a_new_ones_run(solver: str) -> None:
    """NmpcPool (what a study worker uses): the second run with a kept NMPC is, to the bit, the
    run with a new one; the pool built one NMPC for both runs."""
    from controllers.autopilot import NmpcPool

    ov = {
        "scenario.duration_s": "12",
        "controller.solver": f'"{solver}"',
        "sensors.camera.mode": '"ideal"',
        "sensors.sonar.mode": '"ideal"',
    }
    sc = load_scenario(ROOT / "scenarios" / "paper_curve_1obs.toml", ov)
    pool = NmpcPool()
    ClosedLoop(sc, seed=3, make_nmpc=pool).run()
    kept = ClosedLoop(sc, seed=4, make_nmpc=pool).run()
    new = ClosedLoop(sc, seed=4).run()
    assert pool.built == 1
    assert_same_run(kept, new)
