"""The ``[manipulator]`` schedule: validation, the servos following it in the closed loop, the
arm's reaction on the hull, and the arm plots in the Rerun recording. Real MuJoCo throughout."""

from __future__ import annotations

import math
from pathlib import Path

import mujoco
import numpy as np
import pytest
from conftest import ROOT
from test_recording import _read

from twin.io.recording import ARM_BODIES, Recorder, series
from twin.physics.sim import Twin
from twin.physics.world import ARM_ACTUATORS, VEHICLE_PREFIX
from twin.run.loop import ClosedLoop, RunResult, timeseries_columns
from twin.scenario import ARM_RANGES, ArmTarget, ScenarioError, load_scenario

PAPER_1OBS = ROOT / "scenarios" / "paper_curve_1obs.toml"
SHORT = {"sensors.camera.mode": '"ideal"', "sensors.sonar.mode": '"ideal"', "scenario.duration_s": "12"}
# Move the arm out at 2 s and stow it at 7 s; the shoulder yaw turns it out of the hull's plane of
# symmetry, so its reaction is lateral (sway and yaw) as well as in surge.
REACH = {"shoulder_yaw": 0.8, "shoulder_pitch": -1.2, "elbow": -1.0, "gripper": 0.02}
T_REACH, T_STOW = 2.0, 7.0
SCHEDULE = (
    f"[{{t_s = {T_REACH}, "
    + ", ".join(f"{j} = {v}" for j, v in REACH.items())
    + f"}}, {{t_s = {T_STOW}, "
    + ", ".join(f"{j} = 0.0" for j in REACH)
    + "}]"
)
ARM_COLS = [f"arm_{j}" for j in ARM_ACTUATORS]
SERVO_SMOOTHING_S = 0.5  # the arm's position actuators: timeconst in models/ubvms/ubvms.xml
BASE = '[scenario]\nname = "t"\n'


# ---------------------------------------------------------------------------------------------
# The section


def test_arm_ranges_are_the_models() -> None:
    tw = Twin(load_scenario(PAPER_1OBS))
    assert tuple(ARM_RANGES) == ARM_ACTUATORS
    for j, (lo, hi) in ARM_RANGES.items():
        act = tw.model.actuator(VEHICLE_PREFIX + j)
        np.testing.assert_allclose(act.ctrlrange, [lo, hi], err_msg=j)
        assert act.dynprm[0] == SERVO_SMOOTHING_S or j == "gripper"


def test_schedule_from_a_file(tmp_path: Path) -> None:
    path = tmp_path / "arm.toml"
    path.write_text(
        BASE + "[manipulator]\nschedule = [\n"
        "  { t_s = 20.0, shoulder_yaw = 0.0, shoulder_pitch = -1.2, elbow = -1.0 },\n"
        "  { t_s = 40.0, shoulder_pitch = 0.0, elbow = 0.0 },\n]\n",
        encoding="utf-8",
    )
    sched = load_scenario(path).manipulator.schedule
    assert sched == (
        ArmTarget(t_s=20.0, shoulder_yaw=0.0, shoulder_pitch=-1.2, elbow=-1.0),
        ArmTarget(t_s=40.0, shoulder_pitch=0.0, elbow=0.0),
    )
    assert sched[1].joints() == {"shoulder_pitch": 0.0, "elbow": 0.0}  # the others keep theirs
    assert load_scenario(PAPER_1OBS).manipulator.schedule == ()  # no section: stowed all run


def test_schedule_override_parses() -> None:
    sc = load_scenario(PAPER_1OBS, {"manipulator.schedule": "[{t_s = 1.0, elbow = -1.0}]"})
    assert sc.manipulator.schedule == (ArmTarget(t_s=1.0, elbow=-1.0),)


BAD = [
    ("decreasing", "[{t_s = 5.0, elbow = -1.0}, {t_s = 3.0, elbow = 0.0}]",
     "manipulator.schedule[1].t_s", "3.0", "must be > the previous entry's t_s (5 s)"),
    ("repeated", "[{t_s = 5.0, elbow = -1.0}, {t_s = 5.0, elbow = 0.0}]",
     "manipulator.schedule[1].t_s", "5.0", "must be > the previous entry's t_s (5 s)"),
    ("out_of_range", "[{t_s = 1.0, shoulder_pitch = 1.2}]",
     "manipulator.schedule[0].shoulder_pitch", "1.2", "must be within the joint's range [-1.75, 0.2] rad"),
    ("gripper_too_wide", "[{t_s = 2.0, gripper = 0.05}]",
     "manipulator.schedule[0].gripper", "0.05", "must be within the joint's range [0, 0.03] m"),
    ("unknown_joint", "[{t_s = 1.0, wrist_pitch = 0.3}]",
     "manipulator.schedule[0].wrist_pitch", "0.3", "unknown key; allowed: t_s, shoulder_yaw"),
    ("empty_entry", "[{t_s = 1.0}]",
     "manipulator.schedule[0]", "{'t_s': 1.0}", "must name at least one of shoulder_yaw"),
    ("negative_t", "[{t_s = -1.0, elbow = -1.0}]", "manipulator.schedule[0].t_s", "-1.0", "must be >= 0"),
    ("infinite_t", "[{t_s = inf, elbow = -1.0}]", "manipulator.schedule[0].t_s", "inf", "must be finite"),
    ("nan_value", "[{t_s = 1.0, elbow = nan}]", "manipulator.schedule[0].elbow", "nan", "not nan"),
    ("not_a_table", "[1.0]", "manipulator.schedule[0]", "1.0", "must be a table"),
    ("unknown_key", None, "manipulator.speed", "2", "unknown key; allowed: schedule"),
]  # fmt: skip


@pytest.mark.parametrize(("case", "schedule", "key", "value", "allowed"), BAD, ids=[b[0] for b in BAD])
def test_bad_schedule_is_one_line(
    tmp_path: Path, case: str, schedule: str | None, key: str, value: str, allowed: str
) -> None:
    path = tmp_path / "bad.toml"
    body = f"schedule = {schedule}\n" if schedule is not None else "speed = 2\n"
    path.write_text(BASE + "[manipulator]\n" + body, encoding="utf-8")
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith(f"{path}: {key} = {value}: "), msg
    assert allowed in msg, msg
    if schedule is not None:  # the same through an override, as `--set` passes it
        with pytest.raises(ScenarioError) as info:
            load_scenario(PAPER_1OBS, {"manipulator.schedule": schedule})
        assert f": {key} = {value}: " in str(info.value) and "\n" not in str(info.value)


def test_arm_columns_come_last() -> None:
    """The arm columns are appended, so every earlier column keeps its position."""
    for n in (0, 2):
        cols = timeseries_columns(n)
        assert cols[-5:] == ARM_COLS and len(set(cols)) == len(cols)
        assert cols[-6] == ("nmpc_ok" if n == 0 else f"obs{n - 1}_clearance")


# ---------------------------------------------------------------------------------------------
# The closed loop: the arm run is recorded, the stowed run is the reference


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> tuple[RunResult, RunResult, Path]:
    rrd = tmp_path_factory.mktemp("arm") / "recording.rrd"
    sc = load_scenario(PAPER_1OBS, {**SHORT, "manipulator.schedule": SCHEDULE})
    recorder = Recorder(sc, path=rrd)
    try:
        arm = ClosedLoop(sc, seed=0).run(recorder=recorder)
    finally:
        recorder.close()
    still = ClosedLoop(load_scenario(PAPER_1OBS, SHORT), seed=0).run()
    return arm, still, rrd


def _col(res: RunResult, name: str) -> np.ndarray:
    return res.rows[:, res.columns.index(name)]


def _at(res: RunResult, t: float) -> dict[str, float]:
    k = int(np.argmin(np.abs(_col(res, "t") - t)))
    assert abs(_col(res, "t")[k] - t) < 1e-6
    return dict(zip(res.columns, res.rows[k], strict=True))


def _static_sag(target: dict[str, float]) -> dict[str, float]:
    """How far each hinge servo sits off its target at rest under the arm's own weight: the
    gravity moment on the joint over the servo's stiffness kp (both from the model)."""
    tw = Twin(load_scenario(PAPER_1OBS))
    m, d = tw.model, tw.data
    for j, v in target.items():
        if j != "gripper":
            d.qpos[m.joint(VEHICLE_PREFIX + j).qposadr[0]] = v
    mujoco.mj_forward(m, d)
    return {
        j: d.qfrc_bias[m.joint(VEHICLE_PREFIX + j).dofadr[0]] / m.actuator(VEHICLE_PREFIX + j).gainprm[0]
        for j in target
        if j != "gripper"
    }


@pytest.mark.slow
def test_the_servos_follow_the_schedule(runs) -> None:
    arm, _, _ = runs
    t = _col(arm, "t")
    # Stowed before the first entry: only the hull's accelerations swing the arm (measured 0.6 mrad).
    before = arm.rows[t < T_REACH - 1e-6][:, [arm.columns.index(c) for c in ARM_COLS]]
    assert np.abs(before).max() < 2e-3
    # At the targets 3 s after the reach: the 0.5 s target smoothing leaves exp(-3 / 0.5) = 0.25 %
    # of the step; each hinge then sits off its target by its static sag under the arm's weight
    # (gravity moment / kp: 39 mrad shoulder pitch, 45 mrad elbow, 5 mrad on the soft wrist);
    # 5 mrad more for the joint's own lag and the hull's motion. The gripper servo (50 N/m)
    # holds the mean finger opening to 0.5 mm (measured 0.2 mm).
    target = {j: REACH.get(j, 0.0) for j in ARM_ACTUATORS}
    sag = _static_sag(target)
    assert sag["elbow"] == pytest.approx(0.045, abs=0.005)  # the sag is real, not a rounding error
    now = _at(arm, T_REACH + 3.0)
    residual = math.exp(-3.0 / SERVO_SMOOTHING_S)
    for j in ARM_ACTUATORS:
        if j == "gripper":
            assert now["arm_gripper"] == pytest.approx(REACH["gripper"], abs=5e-4)
            continue
        expect = target[j] - sag[j]
        tol = residual * abs(target[j]) + 5e-3
        assert now[f"arm_{j}"] == pytest.approx(expect, abs=tol), j
    # Back near zero 4 s after the stow: exp(-8) of the step is 0.4 mrad; the stowed arm hangs
    # plumb, so there is no sag.
    back = _at(arm, T_STOW + 4.0)
    for j in ARM_ACTUATORS:
        assert abs(back[f"arm_{j}"]) < (5e-4 if j == "gripper" else 3e-3), j


@pytest.mark.slow
def test_the_moving_arm_disturbs_the_hull(runs) -> None:
    """The same seed with and without the schedule: bit-identical until the first entry, then the
    arm's reaction moves the hull in yaw by more than the camera's heading noise can hide."""
    arm, still, _ = runs
    t = _col(arm, "t")
    np.testing.assert_array_equal(t, _col(still, "t"))
    keep = [i for i, c in enumerate(arm.columns) if c != "nmpc_ms"]  # nmpc_ms is wall time
    pre = t <= T_REACH + 1e-6  # the row at t = 2 s is logged before the first step with the targets
    assert np.array_equal(arm.rows[pre][:, keep], still.rows[pre][:, keep], equal_nan=True)
    noise_psi = load_scenario(PAPER_1OBS, SHORT).sensors.camera.noise_std[2]
    for lo, hi in ((T_REACH, T_REACH + 3.0), (T_STOW, T_STOW + 3.0)):
        win = (t > lo + 1e-6) & (t <= hi + 1e-6)
        d_r = np.abs(_col(arm, "r")[win] - _col(still, "r")[win]).max()
        d_psi = np.abs(_col(arm, "psi")[win] - _col(still, "psi")[win]).max()
        assert d_r > 5e-3, (lo, d_r)  # rad/s; measured 0.022 (reach) and 0.054 (stow)
        assert d_psi > noise_psi, (lo, d_psi)  # rad; measured 0.010 and 0.026 against 0.0035
    # The arm really moved in the arm run and not in the other.
    assert np.abs(_col(still, "arm_shoulder_pitch")).max() < 2e-3
    assert _col(arm, "arm_shoulder_pitch").min() < -1.1


@pytest.mark.slow
def test_the_recording_plots_the_arm(runs) -> None:
    arm, _, rrd = runs
    ents = _read(rrd)
    n = len(arm.rows)
    t = _col(arm, "t")
    arm_series = {e: cols[0] for e, cols in series(1).items() if e.startswith("plots/arm/")}
    assert set(arm_series) == {f"plots/arm/{j}" for j in ARM_ACTUATORS}
    for entity, col in arm_series.items():
        e = ents[entity]
        assert e["static"] and e["rows"] == n + 1, (entity, e["rows"])  # style + one per cycle
        order = np.argsort(e["cols"]["sim_time"])
        np.testing.assert_allclose(np.array(e["cols"]["sim_time"])[order], t, atol=1e-6)
        vals = np.array([s for s in e["cols"]["Scalars:scalars"] if s is not None], dtype=float)[order]
        np.testing.assert_allclose(vals[:, 0], _col(arm, col), atol=1e-6)  # measured (float32)
        j = entity.rsplit("/", 1)[1]
        target = np.where(t < T_REACH - 1e-6, 0.0, np.where(t < T_STOW - 1e-6, REACH.get(j, 0.0), 0.0))
        np.testing.assert_allclose(vals[:, 1], target, atol=1e-6)  # the commanded target


@pytest.mark.slow
def test_the_recording_moves_the_arm_links(runs) -> None:
    """The arm bodies' logged world poses follow the schedule: the wrist leaves its stowed place
    relative to the hull while reaching and comes back after stowing; the hull's own geoms stay."""
    arm, _, rrd = runs
    ents = _read(rrd)

    def track(entity: str) -> tuple[np.ndarray, np.ndarray]:
        e = ents[entity]
        t = np.array(e["cols"]["sim_time"])
        xyz = np.array(e["cols"]["Transform3D:translation"], dtype=float).reshape(-1, 3)
        order = np.argsort(t)
        return t[order], xyz[order]

    t, hull = track("world/vehicle")
    for body in ARM_BODIES:
        tb, _ = track(f"world/arm/{body}")
        np.testing.assert_allclose(tb, t, atol=1e-6)  # one pose per control cycle
    _, wrist = track("world/arm/wrist")
    rel = np.linalg.norm(wrist - hull, axis=1)  # wrist to hull origin (m)
    stowed = rel[t < T_REACH - 0.1]
    reached = rel[(t > T_REACH + 2.0) & (t < T_STOW - 0.1)]
    back = rel[t > T_STOW + 3.0]
    assert np.ptp(stowed) < 2e-3  # still while stowed
    assert abs(np.median(reached) - np.median(stowed)) > 0.05  # the reach moves it by centimetres
    assert abs(np.median(back) - np.median(stowed)) < 0.01  # and stowing brings it back
