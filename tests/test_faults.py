"""Faults at run time ([faults], twin/run/faults.py): each one fires, the run survives, summary.json
counts it, and its effect goes the way the fault says.

Real closed loops on ``paper_curve_2obs`` cut short, with the study's sensors (the ideal camera on
the rendered camera's clock, 10 frames/s and 50 ms; the scanning sonar at 2.76 s a turn) and the
generated SQP. Counts are checked against what the fault's definition gives independently: a
window's frames, a binomial or Poisson draw's bounds, the head angles a sector covers, Ts times a
number of cycles.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from conftest import FAULT_SCENARIO, FAULT_SENSORS, FAULT_TS, run_twin

from sensors.sonar import ScanningSonar
from twin.run.faults import ActuatorFaults, in_sector
from twin.run.loop import ClosedLoop
from twin.scenario import Scenario, load_scenario
from twin.study import load_study

SCENARIO, BASE, TS = FAULT_SCENARIO, FAULT_SENSORS, FAULT_TS


def scenario(duration_s: float, **faults: object) -> Scenario:
    """paper_curve_2obs for ``duration_s`` with the given ``faults.<group>.<key>`` overrides (a
    double underscore separates the parts: camera__drop_probability)."""
    ov = {**BASE, "scenario.duration_s": duration_s}
    for k, v in faults.items():
        ov["faults." + k.replace("__", ".")] = f'"{v}"' if isinstance(v, str) else v
    return load_scenario(SCENARIO, ov)


def run(duration_s: float, seed: int = 0, **faults: object) -> tuple[dict, ClosedLoop, dict]:
    loop = ClosedLoop(scenario(duration_s, **faults), seed)
    res = loop.run()
    series = {c: res.rows[:, i] for i, c in enumerate(res.columns)}
    return res.summary, loop, series


def health(summary: dict) -> dict:
    return summary["faults"]["autopilot"]


def binomial_ok(k: int, n: int, p: float, z: float = 4.0) -> bool:
    return abs(k - n * p) <= z * math.sqrt(n * p * (1 - p)) + 1


# ------------------------------------------------------------------------------- no fault
@pytest.mark.slow
def test_no_fault_changes_nothing() -> None:
    """All keys written at their defaults run bit for bit as no [faults] at all; nothing fired."""
    a, _, sa = run(8.0)
    b, _, sb = run(
        8.0,
        camera__drop_probability=0.0,
        sonar__clutter_per_scan=0.0,
        fins__thrust_gain=1.0,
        solver__nan_probability=0.0,
        water__current_step_mps=[0.0, 0.0],
    )
    assert a["faults"]["injected"] == {} and b["faults"]["injected"] == {}
    assert all(v == 0 for v in health(a).values())
    for key in ("x", "y", "psi", "fin_left_hz", "fin_right_hz"):
        np.testing.assert_array_equal(sa[key], sb[key])


# ------------------------------------------------------------------------------- camera
@pytest.mark.slow
def test_dropped_frames_fire_binomially_and_make_the_path_error_no_smaller() -> None:
    p, duration = 0.8, 30.0
    s, _, _ = run(duration, camera__drop_probability=p)
    frames = round(duration * 10) + 1  # captures at 0, 0.1, ..., duration
    lost = s["faults"]["injected"]["camera"]["drop"]["frames_lost"]
    assert binomial_ok(lost, frames, p), (lost, frames)
    assert lost + s["sensors"]["camera"]["frames"] == frames
    assert s["status"] == "completed"
    assert health(s)["coasting_s"] > 0.0  # cycles with no new pose: the ESO on its model
    # Over seeds, more dropped frames never give a lower mean cross-track error.
    means = []
    for prob in (0.0, 0.6, 0.9):
        ct = [
            run(duration, seed, camera__drop_probability=prob)[0]["cross_track_m"]["mean"] for seed in (0, 1)
        ]
        means.append(float(np.mean(ct)))
    assert means == sorted(means), means


@pytest.mark.slow
def test_late_frames_arrive_after_newer_ones_and_are_dropped() -> None:
    s, _, _ = run(20.0, camera__latency_spike_probability=0.3, camera__latency_spike_s=0.35)
    late = s["faults"]["injected"]["camera"]["latency_spike"]["frames_late"]
    frames = s["sensors"]["camera"]["frames"]
    assert binomial_ok(late, frames, 0.3)
    # 0.35 s late at 10 frames/s: the next frames overtake it, so the autopilot, whose ESO is
    # past it, drops every late frame (but those still in flight at the end).
    stale = health(s)["stale_frames"]
    assert late - 4 <= stale <= late


@pytest.mark.slow
def test_blackout_loses_its_frames_and_stops_the_fins_past_the_pose_timeout() -> None:
    s, _, ts = run(16.0, camera__blackout_window_s=[10.0, 13.0])
    assert s["faults"]["injected"]["camera"]["blackout"]["frames_lost"] == 30  # 10.0, ..., 12.9
    h = health(s)
    assert h["pose_timeouts"] == 1
    # The last pose (captured 9.9 s) is older than 1 s from the cycle at 11.0 s; the first after
    # (captured 13.0 s, delivered 13.05 s) reaches the cycle at 13.2 s: cycles 11.0 ... 13.0.
    assert h["pose_lost_s"] == pytest.approx(11 * TS)
    t = ts["t"]
    stopped = (t > 11.0 - 1e-6) & (t < 13.0 + 1e-6)
    assert np.all(ts["fin_left_hz"][stopped] == 0.0) and np.all(ts["fin_right_hz"][stopped] == 0.0)
    assert np.any(ts["fin_left_hz"][t > 13.1] != 0.0)  # and run again once a pose comes
    assert h["coasting_s"] == pytest.approx(round(3.2 / TS) * TS, abs=TS + 1e-9)


# ------------------------------------------------------------------------------- sonar
@pytest.mark.slow
def test_missed_scans_blind_the_vehicle() -> None:
    s, _, _ = run(45.0, sonar__miss_probability=1.0)
    lost = s["faults"]["injected"]["sonar"]["missed_scans"]["scans_lost"]
    assert lost >= s["sensors"]["sonar"]["scans"] >= 15  # every scan (and the one under way)
    assert s["sensors"]["sonar"]["detections"] == 0
    clear, _, _ = run(45.0)
    assert clear["sensors"]["sonar"]["detections"] > 0
    assert s["clearance_m"] < clear["clearance_m"]  # no tracks: no evasion


@pytest.mark.slow
def test_clutter_makes_false_tracks_at_its_rate() -> None:
    lam = 3.0
    s, _, _ = run(30.0, sonar__clutter_per_scan=lam)
    n = s["faults"]["injected"]["sonar"]["clutter"]["false_returns"]
    scans = s["sensors"]["sonar"]["scans"] + 1  # the scan under way at the end drew its clutter
    assert abs(n - lam * scans) <= 4 * math.sqrt(lam * scans) + 1, (n, scans)
    clean, _, _ = run(30.0)
    assert s["sensors"]["sonar"]["false_tracks"] > clean["sensors"]["sonar"]["false_tracks"]


@pytest.mark.slow
def test_blind_sector_blanks_the_pings_whose_head_angle_is_in_it() -> None:
    sector = (-45.0, 45.0)
    s, loop, _ = run(12.0, sonar__blind_sector_deg=list(sector))
    son = loop.obstacles.sonar
    assert isinstance(son, ScanningSonar)
    want = sum(in_sector(son.head_angle(k), sector) for k in range(son.pings))
    assert s["faults"]["injected"]["sonar"]["blind_sector"]["blanked"] == want
    # 90 deg of 3.6 deg steps: 25 or 26 pings of every full turn (the head starts at the stern).
    scans = s["sensors"]["sonar"]["scans"]
    assert scans >= 4 and 25 * scans <= want <= 26 * (scans + 1)
    # A sector the other way round (counter-clockwise from 45 to -45 deg) is the other 270 deg.
    assert in_sector(math.radians(180.0), (45.0, -45.0)) and not in_sector(0.0, (45.0, -45.0))


@pytest.mark.slow
def test_stuck_head_holds_the_angle_and_delays_the_scans() -> None:
    s, loop, _ = run(20.0, sonar__stuck_window_s=[5.0, 10.0])
    free, _, _ = run(20.0)
    son = loop.obstacles.sonar
    ping_s = son.params.ping_time_s
    stuck = s["faults"]["injected"]["sonar"]["stuck_head"]["stuck"]
    assert abs(stuck - 5.0 / ping_s) <= 2
    # The scan under way when the head stuck completes that many pings later.
    assert s["sensors"]["sonar"]["scans"] == math.floor(
        (s["sensors"]["sonar"]["pings"] - stuck) / son.params.pings_per_scan
    )
    assert s["sensors"]["sonar"]["scans"] < free["sensors"]["sonar"]["scans"]


# ------------------------------------------------------------------------------- fins, water
def test_fin_command_closed_form() -> None:
    sc = scenario(
        1.0, fins__stuck_fin="left", fins__stuck_hz=0.5, fins__stuck_from_s=2.0, fins__thrust_gain=0.5
    )
    act = ActuatorFaults(sc.faults)
    assert act.fin_command(1.0, 3.0, -9.0, 2.0) == (1.0, -1.0)  # clipped, then the loss
    assert act.fin_command(2.0, 3.0, -9.0, 2.0) == (0.25, -1.0)  # the left fin stuck at 0.5 Hz


@pytest.mark.slow
def test_stuck_fin_and_thrust_loss_reach_the_actuators() -> None:
    s, loop, ts = run(20.0, fins__stuck_fin="right", fins__stuck_from_s=4.0)
    right = loop.tw.data.ctrl[loop.tw._fin_act[1]]
    assert right == 0.0 and ts["fin_right_hz"][-1] != 0.0  # commanded, but stuck
    assert s["faults"]["injected"]["fins"]["fin_stuck"]["active_s"] == pytest.approx(20.0 - 4.0)
    # One fin left: every surge force comes with a yaw moment, so the vehicle crabs along the
    # path, slower and off its heading (measured: 1.6 m against 2.9 m in 20 s, 0.41 rad mean
    # heading error against 0.06 rad).
    _, _, tf = run(20.0)
    assert ts["s"][-1] < 0.8 * tf["s"][-1]
    assert np.mean(np.abs(ts["psi"] - ts["psi_ref"])) > 3 * np.mean(np.abs(tf["psi"] - tf["psi_ref"]))

    s, loop, ts = run(12.0, fins__thrust_gain=0.5)
    left = loop.tw.data.ctrl[loop.tw._fin_act[0]]
    assert left == pytest.approx(0.5 * ts["fin_left_hz"][-1])
    # The ESO sees the lost thrust as a disturbance: the autopilot commands more to make up for it.
    assert np.mean(np.abs(ts["fin_left_hz"])) > 1.2 * np.mean(np.abs(run(12.0)[2]["fin_left_hz"]))


@pytest.mark.slow
def test_current_step_pushes_the_vehicle_off_the_path() -> None:
    s, loop, ts = run(20.0, water__current_step_mps=[0.0, 0.15], water__current_step_window_s=[5.0, 15.0])
    assert s["faults"]["injected"]["water"]["current_step"]["active_s"] == pytest.approx(10.0, abs=TS)
    free, _, tf = run(20.0)
    assert s["cross_track_m"]["max"] > free["cross_track_m"]["max"] + 0.02
    assert tuple(loop.tw.current_offset) == (0.0, 0.0)  # the gust is over


# ------------------------------------------------------------------------------- solver
@pytest.mark.slow
def test_iteration_limit_fails_solves_and_the_fins_stop_past_the_limit() -> None:
    s, _, ts = run(15.0, solver__max_iter=1, solver__max_iter_window_s=[5.0, 10.0])
    h = health(s)
    limited = s["faults"]["injected"]["solver"]["iteration_limit"]["solves_limited"]
    assert limited == 25  # the cycles at 5.0, 5.2, ..., 9.8 s
    assert h["failed_solves"] == limited == h["fallbacks"]
    # Five failures in a row apply the previous plan; from the sixth the fins stop (safe state).
    assert h["safe_stops"] == 1
    assert h["safe_stop_s"] == pytest.approx((limited - 5) * TS)
    t = ts["t"]
    assert np.all(ts["fin_left_hz"][(t > 6.0 - 1e-6) & (t < 9.8 + 1e-6)] == 0.0)
    assert s["status"] == "completed"


@pytest.mark.slow
def test_nan_parameters_fail_their_solves_and_fall_back() -> None:
    s, _, ts = run(15.0, solver__nan_probability=0.2)
    h = health(s)
    nans = s["faults"]["injected"]["solver"]["nan_parameters"]["solves"]
    assert nans > 0 and h["failed_solves"] == nans == h["fallbacks"] == s["nmpc_failures"]
    assert np.all(np.isfinite(ts["fin_left_hz"])) and np.all(np.isfinite(ts["fin_right_hz"]))


@pytest.mark.slow
def test_slow_solves_miss_the_deadline() -> None:
    s, _, _ = run(15.0, solver__slow_probability=0.2)
    h = health(s)
    slow = s["faults"]["injected"]["solver"]["slow_solve"]["solves"]
    assert slow > 0 and h["deadline_misses"] == slow == h["fallbacks"]
    assert h["failed_solves"] == 0
    # Every solve late: the previous plan five times, then the fins stop and the vehicle waits.
    s, _, _ = run(15.0, solver__slow_probability=1.0)
    assert health(s)["safe_stops"] == 1 and s["travelled_m"] < 0.2


# ------------------------------------------------------------------------------- the rest
@pytest.mark.slow
def test_the_same_seed_gives_the_same_faulty_run() -> None:
    faults = dict(camera__drop_probability=0.5, sonar__clutter_per_scan=2.0, solver__nan_probability=0.1)
    a, _, sa = run(12.0, 3, **faults)
    b, _, sb = run(12.0, 3, **faults)
    assert a["faults"] == b["faults"]
    np.testing.assert_array_equal(sa["x"], sb["x"])


@pytest.mark.parametrize(
    ("setting", "message"),
    [
        ("faults.camera.blackout_window_s=[5, 2]", "faults.camera.blackout_window_s = [5.0, 2.0]: must be"),
        ("faults.camera.drop_probability=1.5", "faults.camera.drop_probability = 1.5: must be <= 1"),
        ('faults.fins.stuck_fin="up"', "faults.fins.stuck_fin = 'up': must be one of"),
        ("faults.camera.occlusion_fraction=0.3", 'needs sensors.camera.mode = "rendered"'),
        ("faults.solver.slow_solve_s=0.1", "faults.solver.slow_solve_s = 0.1: must exceed controller.ts_s"),
    ],
)
def test_bad_fault_settings_exit_2_with_one_line(setting: str, message: str) -> None:
    extra = ["--set", "faults.solver.slow_probability=0.5"] if "slow_solve_s" in setting else []
    res = run_twin(
        "run",
        "scenarios/pool_line.toml",
        "--set",
        'sensors.camera.mode="ideal"',
        "--set",
        setting,
        *extra,
        "--out",
        "/nonexistent/never",
    )
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], res.stderr


@pytest.mark.slow
def test_a_study_can_grid_any_fault_key(tmp_path: Path) -> None:
    study = tmp_path / "grid.toml"
    study.write_text(
        f'[study]\nname = "g"\nscenarios = ["{SCENARIO}"]\nseeds = 1\n\n[grid]\n'
        "faults.camera.drop_probability = [0.0, 0.5]\n"
        "faults.sonar.blind_sector_deg = [[-30.0, 30.0], [90.0, -90.0]]\n",
        encoding="utf-8",
    )
    jobs = load_study(study).jobs()
    assert len(jobs) == 4
    last = dict(jobs[-1].overrides)
    assert last == {"faults.camera.drop_probability": 0.5, "faults.sonar.blind_sector_deg": [90.0, -90.0]}
    sc = load_scenario(SCENARIO, last)
    assert sc.faults.camera.drop_probability == 0.5 and sc.faults.sonar.blind_sector_deg == (90.0, -90.0)
