"""The degraded mode (``controller.degraded_mode``, controllers/degraded.py): "stop" is the
paper's autopilot, bit for bit; "avoid" dead-reckons through a lost pose and plans its own way
after failed solves, and so survives what stops the paper's vehicle among moving obstacles.

Real closed loops on ``paper_curve_2obs`` with the faults study's sensors (the ideal camera at 10
frames/s and 50 ms, the scanning sonar at 2.76 s a turn) and the generated SQP; the evasive plan
against an integration of the paper's model. Seeds below 1000 (the studies use 1000 on, the
degraded mode was tuned on 3500-3509).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import FAULT_SCENARIO, FAULT_SENSORS, FAULT_TS, assert_same_run, run_twin, without_wall
from scipy.integrate import solve_ivp

from controllers.autopilot import carry_pose
from controllers.degraded import DEAD_RECKONING_SPEED_ERROR_MPS, dead_reckoning_growth_m, evasive_wrench
from controllers.model import state_derivative
from twin.run.config import autopilot_config
from twin.run.loop import ClosedLoop
from twin.run.metrics import REVERSING_MPS
from twin.scenario import load_scenario

SCENARIO, BASE, TS = FAULT_SCENARIO, FAULT_SENSORS, FAULT_TS


def loop(mode: str, seed: int, duration_s: float | None = None, **overrides: object) -> ClosedLoop:
    ov = {**BASE, "controller.degraded_mode": f'"{mode}"', **overrides}
    if duration_s is not None:
        ov["scenario.duration_s"] = duration_s
    return ClosedLoop(load_scenario(SCENARIO, ov), seed)


def series(res) -> dict[str, np.ndarray]:
    return {c: res.rows[:, i] for i, c in enumerate(res.columns)}


def test_avoid_is_the_stop_run_bit_for_bit_while_no_limit_is_passed() -> None:
    """The degraded mode acts only past a limit: without one the two modes are the same run."""
    a = loop("stop", 0, 25.0).run()
    b = loop("avoid", 0, 25.0).run()
    assert a.summary["faults"]["autopilot"]["degraded_s"] == 0.0
    assert_same_run(a, b)
    sa = series(a)
    # reversing_s: the cycles that start with the true surge below -0.02 m/s, times Ts.
    assert a.summary["reversing_s"] == pytest.approx(np.count_nonzero(sa["u"] < REVERSING_MPS) * TS)


def test_stop_mode_counts_its_stopped_time_as_degraded() -> None:
    """In the stop mode the time in the degraded mode is the time the fins were stopped."""
    res = loop("stop", 0, 16.0, **{"faults.camera.blackout_window_s": [10.0, 13.0]}).run()
    h = res.summary["faults"]["autopilot"]
    assert h["pose_lost_s"] == pytest.approx(11 * TS)  # the cycles 11.0 ... 13.0 s (test_faults)
    assert h["degraded_s"] == pytest.approx(h["pose_lost_s"] + h["safe_stop_s"])


def test_without_the_eso_an_old_pose_still_stops_the_fins() -> None:
    """Nothing to dead-reckon with: the avoid mode stops the fins past the pose timeout as the
    stop mode does, the same run."""
    over = {"faults.camera.blackout_window_s": [10.0, 13.0], "controller.use_eso": "false"}
    a = loop("stop", 0, 16.0, **over).run()
    b = loop("avoid", 0, 16.0, **over).run()
    assert a.summary["faults"]["autopilot"]["pose_lost_s"] == pytest.approx(11 * TS)
    assert without_wall(a.summary) == without_wall(b.summary)
    np.testing.assert_array_equal(series(a)["fin_left_hz"], series(b)["fin_left_hz"])


@pytest.mark.slow
def test_dead_reckoning_holds_the_pose_to_its_bound_and_grows_every_safety_radius() -> None:
    """A 10 s blackout in the avoid mode: the fins keep going, the believed pose (the ESO coasted
    through the applied inputs) stays within the growth bound of the truth, every safety radius
    the NMPC takes has grown by that bound, and the last pose carried with the last velocity,
    what the stop mode believes, is far worse."""
    cl = loop("avoid", 2, 40.0, **{"faults.camera.blackout_window_s": [15.0, 25.0]})
    ctl, seen = cl.controller, []
    control = ctl.control

    def spy(t: float):
        dead = ctl.initialised and ctl._dead_reckoning(t)
        if dead:
            believed, _ = ctl.believed_pose(t)
            carried = carry_pose(ctl.last_pose, ctl.eso.velocity, t - ctl.t_measured)
        cmd = control(t)
        if dead:
            truth = cl.tw.truth()
            age = t - ctl.t_measured
            seen.append((age, believed, carried, truth, cmd))
        return cmd

    ctl.control = spy
    res = cl.run()
    assert res.summary["status"] == "completed"
    assert len(seen) >= 40  # the cycles from 16.0 s to 25.0 s
    for age, believed, _, truth, cmd in seen:
        err = math.hypot(believed[0] - truth[0], believed[1] - truth[1])
        assert err <= DEAD_RECKONING_SPEED_ERROR_MPS * age, (age, err)
        assert cmd.fin_hz != (0.0, 0.0) and cmd.plan.degraded == "pose" and cmd.plan.safe_stop == ""
        for now, r_th in zip(cmd.plan.obstacles_now, cmd.plan.r_th, strict=True):
            kf = min(cmd.tracks.values(), key=lambda tr: float(np.hypot(*(tr[0] - now))))
            assert r_th == pytest.approx(kf[2] + dead_reckoning_growth_m(age))
    age, _, carried, truth, _ = seen[-1]
    assert math.hypot(carried[0] - truth[0], carried[1] - truth[1]) > 5 * DEAD_RECKONING_SPEED_ERROR_MPS * age
    h = res.summary["faults"]["autopilot"]
    assert h["degraded_s"] == pytest.approx(len(seen) * TS) and h["pose_timeouts"] == 1


def _fly(track: np.ndarray, evade: bool, seconds: float = 12.0) -> float:
    """The least gap between the vehicle and a track's safety circle (m) over ``seconds``: the
    paper's model integrated with the evasive plan's input recomputed every Ts (or the fins
    off), the track moving at its constant velocity."""
    cfg = autopilot_config(load_scenario(SCENARIO, BASE))
    p, fins = cfg.model, cfg.fins
    f_max, m_max = 2.0 * fins.max_thrust_n, 2.0 * fins.lever_arm_m * fins.max_thrust_n
    s = np.zeros(6)
    least = math.inf
    for k in range(round(seconds / TS)):
        now = track.copy()
        now[:2] += k * TS * track[2:4]
        gap = math.hypot(s[0] - now[0], s[1] - now[1]) - now[4]
        least = min(least, gap)
        tau = evasive_wrench(s, now[None, :], (5.0, 0.0), p, 0.2, f_max, m_max) if evade else (0.0, 0.0)
        rhs = lambda _t, z, tau=tau: state_derivative(z, tau, (0.0, 0.0, 0.0), p)  # noqa: E731
        s = solve_ivp(rhs, (0.0, TS), s, rtol=1e-9).y[:, -1]
    return least


@pytest.mark.parametrize(
    "track",
    [
        [2.0, 0.0, -0.15, 0.0, 0.6],  # head on, on the path
        [0.0, -2.0, 0.0, 0.2, 0.6],  # crossing from the right, through the vehicle
    ],
)
def test_the_evasive_plan_keeps_off_a_track_that_runs_into_a_stopped_vehicle(track: list[float]) -> None:
    """With the fins off the track runs into the vehicle; with the evasive plan it does not."""
    tr = np.array(track)
    assert _fly(tr, evade=False) < 0.0
    assert _fly(tr, evade=True) > 0.05


@pytest.mark.slow
@pytest.mark.parametrize(
    "fault",
    [
        {"faults.camera.blackout_window_s": [25.0, 35.0]},
        {"faults.solver.max_iter": 3},
    ],
    ids=["blackout_10s", "max_iter_3"],
)
def test_the_stopped_vehicle_is_hit_and_the_avoiding_one_arrives(fault: dict) -> None:
    """The faults study's two hard cases that stop the fins: the stopped vehicle is run into by
    the crossing obstacle, the avoiding one reaches the goal without a collision."""
    stop = loop("stop", 3, **fault).run().summary
    avoid = loop("avoid", 3, **fault).run().summary
    assert stop["collisions"] > 0
    assert avoid["success"] and avoid["collisions"] == 0
    assert avoid["faults"]["autopilot"]["degraded_s"] > 0.0


def test_a_bad_degraded_mode_exits_2_with_one_line() -> None:
    res = run_twin(
        "run",
        "scenarios/pool_line.toml",
        "--set",
        'controller.degraded_mode="drift"',
        "--out",
        "/nonexistent/never",
    )
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "controller.degraded_mode = 'drift': must be one of" in lines[0], res.stderr
