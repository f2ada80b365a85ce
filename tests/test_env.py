"""The learning environments (twin/env.py) against the libraries' own checkers, against
``twin run`` itself, and against the physics' truth.

- dm_env's EnvironmentTestMixin and Gymnasium's check_env pass;
- the paper's autopilot as a policy over the observations gives ``twin run``'s trajectory to the
  bit, with the scanning sonar, the rendered camera and faults;
- the observation is the instruments' (a camera blackout freezes the pose, the truth moves on);
- same seed, same episode; the reward follows its formula's parts (violations, the goal);
- ``physics.render()`` is the overhead camera as MuJoCo's own renderer draws it.
"""

from __future__ import annotations

import subprocess
import sys
import unittest
from pathlib import Path

import gymnasium
import mujoco
import numpy as np
import pytest
from dm_env import test_utils
from gymnasium.utils.env_checker import check_env

import twin.env as te
from twin.run.loop import ClosedLoop
from twin.scenario import ScenarioError, load_scenario

ROOT = Path(__file__).resolve().parent.parent
LINE = ROOT / "scenarios" / "pool_line.toml"
CURVE = ROOT / "scenarios" / "paper_curve_1obs.toml"
SHORT = {"scenario.duration_s": 3.0, "sensors.camera.mode": "ideal"}


class DmEnvConformance(test_utils.EnvironmentTestMixin, unittest.TestCase):
    """dm_env's own interface tests (reset, steps, LAST then FIRST, specs): the 20-action
    sequence crosses the end of a 3 s episode (15 steps of Ts = 0.2 s)."""

    def make_object_under_test(self):
        return te.load(LINE, random=0, overrides=SHORT)


@pytest.mark.slow
def test_gymnasium_check_env_on_a_registered_scenario():
    assert "ubvms/paper_curve_1obs-v0" in gymnasium.registry
    assert set(te.SHIPPED_IDS) == {f"ubvms/{p.stem}-v0" for p in (ROOT / "scenarios").glob("*.toml")}
    env = gymnasium.make("ubvms/pool_line-v0", render_mode="rgb_array", overrides=SHORT)
    check_env(env.unwrapped, skip_render_check=False)
    env.close()
    # Gymnasium 1.x loads no plugins: in a fresh process the module prefix imports twin.env
    code = "import gymnasium; print(type(gymnasium.make('twin.env:ubvms/pool_line-v0').unwrapped).__name__)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert out.returncode == 0 and out.stdout.strip() == "GymEnv", out.stderr


def _episode(env, policy, seed):
    obs, _ = env.reset(seed=seed)
    out, rewards, done, info = [obs], [], False, {}
    while not done:
        obs, r, term, trunc, info = env.step(policy(obs))
        out.append(obs)
        rewards.append(r)
        done = term or trunc
    return out, np.array(rewards), term, info


@pytest.mark.slow
def test_same_seed_same_episode_and_other_seeds_differ():
    env = te.GymEnv(LINE, overrides={"scenario.duration_s": 4.0})  # rendered camera, ideal sonar
    a = _episode(env, te.RandomPolicy(env, seed=5), 11)
    b = _episode(env, te.RandomPolicy(env, seed=5), 11)
    c = _episode(env, te.RandomPolicy(env, seed=5), 12)
    assert len(a[0]) == len(b[0]) == 21
    for oa, ob in zip(a[0], b[0], strict=True):
        assert all(np.array_equal(oa[k], ob[k]) for k in oa)
    assert np.array_equal(a[1], b[1])
    assert not all(np.array_equal(oa["pose"], oc["pose"]) for oa, oc in zip(a[0], c[0], strict=True))
    env.close()


@pytest.mark.parametrize(
    "overrides",
    [
        # the paper's sensors: rendered camera at 10 Hz with 50 ms latency, scanning sonar
        {"scenario.duration_s": 14.0},
        # faults of every group that reaches the policy's inputs or its solver
        {
            "scenario.duration_s": 12.0,
            "sensors.camera.mode": "ideal",
            "faults.camera.drop_probability": 0.3,
            "faults.sonar.miss_probability": 0.3,
            "faults.solver.nan_probability": 0.2,
            "faults.fins.thrust_gain": 0.7,
            "faults.fins.thrust_loss_from_s": 3.0,
        },
    ],
    ids=["paper-sensors", "faults"],
)
@pytest.mark.slow
def test_autopilot_policy_is_twin_run_to_the_bit(overrides):
    sc = load_scenario(CURVE, overrides)
    ref = ClosedLoop(sc, seed=4).run()
    env = te.load(CURVE, overrides=overrides)
    policy = te.AutopilotPolicy(env)
    env.task.seed_next_episode(4)
    ts = env.reset()
    while not ts.last():
        ts = env.step(policy(ts))
    got = env.task.episode.result
    cols = ref.columns
    assert got.columns == cols and got.rows.shape == ref.rows.shape
    # Every column but the last cycle's command (the env holds the last action there) and the
    # NMPC's timing (the policy's solver, not the loop's controller).
    skip = {"f_u", "f_r", "fin_left_hz", "fin_right_hz", "nmpc_ms", "nmpc_ok"}
    for j, c in enumerate(cols):
        if c in skip:
            same = np.array_equal(got.rows[:-1, j], ref.rows[:-1, j], equal_nan=True)
            assert same or c.startswith("nmpc"), c
        else:
            assert np.array_equal(got.rows[:, j], ref.rows[:, j], equal_nan=True), c
    s, r = env.task.episode.summary, ref.summary
    for k in (
        "travelled_m",
        "clearance_m",
        "collisions",
        "contacts",
        "cross_track_m",
        "sensors",
        "reached_goal",
    ):
        assert s[k] == r[k], k
    if "faults.solver.nan_probability" in overrides:
        h = policy.health.as_dict()
        assert h["failed_solves"] == r["faults"]["autopilot"]["failed_solves"] > 0
        assert h["fallbacks"] == r["faults"]["autopilot"]["fallbacks"]
        assert s["faults"]["injected"]["camera"] == r["faults"]["injected"]["camera"]


def test_observation_is_the_instruments_not_the_truth():
    """A camera blackout: the measured pose freezes and its age grows by Ts a step, while the
    privileged truth moves on; outside it, the pose is the camera's (within its noise), and the
    body-frame track is the world-frame one seen from the vehicle (the vehicle turning)."""
    env = te.GymEnv(
        LINE,
        privileged=True,
        overrides={
            "scenario.duration_s": 8.0,
            "sensors.camera.mode": "ideal",
            "faults.camera.blackout_window_s": [3.0, 5.0],
        },
    )
    plain = te.GymEnv(LINE, overrides={"scenario.duration_s": 1.0})
    assert "truth" not in plain.observation_space.spaces and "truth" in env.observation_space.spaces
    obs, _ = env.reset(seed=2)
    ts = env.task.ts_s
    seen, rel_err = [], []
    done = False
    while not done:
        obs, _, term, trunc, info = env.step(np.array([14.0, 6.0]))  # turning: psi to -1.6 rad
        seen.append((info["t"], obs["pose"].copy(), float(obs["pose_age"][0]), obs["truth"][:2].copy()))
        if obs["obstacles_valid"][0] and obs["pose_age"][0] < 0.1:
            # the track relative to the vehicle, in its body frame, against the truth's
            x, y, psi = obs["truth"][:3]
            c, s = np.cos(psi), np.sin(psi)
            d = obs["truth_obstacles"][0, :2] - (x, y)
            body = np.hypot(*(obs["obstacles_body"][0, :2] - (c * d[0] + s * d[1], -s * d[0] + c * d[1])))
            world = np.hypot(*(obs["obstacles"][0, :2] - obs["truth_obstacles"][0, :2]))
            rel_err.append(body - world)  # the frame adds nothing to the track's own error
        done = term or trunc
    inside = [x for x in seen if 3.1 <= x[0] < 4.95]  # frames from 3 s on are lost, to 5 s
    assert len(inside) >= 7
    assert all(np.array_equal(x[1], inside[0][1]) for x in inside)
    ages = np.diff([x[2] for x in inside])
    assert np.allclose(ages, ts, atol=1e-9)
    assert np.hypot(*(inside[-1][3] - inside[0][3])) > 0.1  # the vehicle moved
    outside = [x for x in seen if x[0] < 2.9 or x[0] > 5.5]
    err = [np.hypot(*(x[1][:2] - x[3])) for x in outside]
    assert max(err) < 0.15  # the last frame's pose, up to Ts + latency of motion at ~0.3 m/s
    assert len(rel_err) > 10 and max(rel_err) < 0.02
    env.close()
    plain.close()


def test_reward_penalises_violations_and_collision_can_end_the_episode():
    """Straight at full thrust through the crossing obstacle's safety circle: those steps pay
    the penalty; with terminate_on_collision the first one ends the episode (discount 0)."""
    over = {"scenario.duration_s": 20.0, "sensors.camera.mode": "ideal"}
    env = te.GymEnv(LINE, overrides=over)
    _, rewards, _, info = _episode(env, lambda obs: np.array([8.0, 8.0]), 1)
    assert info["summary"]["collisions"] >= 1
    penalty = te.RewardConfig().violation_penalty
    assert rewards.min() < -penalty + 1.0 + 1e-9  # a violating step: at most 1 - penalty
    assert np.all(rewards[:-1] <= 1.0 + 1e-12)  # at most 1 a step (more only at the goal)
    stop = te.GymEnv(LINE, terminate_on_collision=True, overrides=over)
    _, r2, term, info2 = _episode(stop, lambda obs: np.array([8.0, 8.0]), 1)
    assert term and info2["violation"] and info2["summary"]["status"] == "stopped"
    assert len(r2) < len(rewards) and r2[-1] < 0.0
    env.close()
    stop.close()


@pytest.mark.slow
def test_autopilot_policy_beats_random_and_the_goal_pays_the_rest():
    over = {"sensors.camera.mode": "ideal"}
    env = te.GymEnv(LINE, overrides=over)
    _, r_auto, term, info = _episode(env, te.AutopilotPolicy(env), 3)
    assert term and info["summary"]["success"]
    # the absorbing goal: the rest of the 200 cycles (40 s / Ts) at 1 each
    assert r_auto[-1] > 200 - len(r_auto) - 1.0
    _, r_rand, _, info_r = _episode(env, te.RandomPolicy(env, seed=0), 3)
    assert not info_r["summary"]["reached_goal"]
    assert r_auto.sum() > r_rand.sum() + 50.0
    env.close()


def test_physics_render_is_the_overhead_camera():
    env = te.load(LINE, overrides=SHORT)
    env.reset()
    for _ in range(3):
        env.step(np.array([10.0, 10.0]))
    # the truth by name, dm_control's way, is the loop's own
    truth = env.task.episode.tick.truth
    assert (
        env.physics.named.data.qpos["ubvms/x"][0] == truth[0]
        and env.physics.time() == env.task.episode.tick.t
    )
    img = env.physics.render()
    assert img.shape == (te.RENDER_SIZE[0], te.RENDER_SIZE[1], 3) and img.dtype == np.uint8
    tw = env.task.episode.loop.tw
    with mujoco.Renderer(tw.model, *te.RENDER_SIZE) as r:
        r.update_scene(tw.data, camera="overhead")
        ref = r.render()
    assert np.abs(img.astype(int) - ref.astype(int)).mean() < 2.0
    assert img.std() > 5.0  # not blank


def test_bad_input_is_refused_clearly(tmp_path):
    with pytest.raises(ScenarioError, match=r"scenario\.duration_s"):
        te.GymEnv(LINE, overrides={"scenario.duration_s": -1})
    env = te.GymEnv(LINE, overrides=SHORT)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(2))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="seed"):
        env.reset(seed=-1)
    with pytest.raises(ValueError, match="render_mode"):
        te.GymEnv(LINE, render_mode="human")
    env.close()


@pytest.mark.slow
def test_bench_env_cli_prints_each_policy(tmp_path):
    cmd = [sys.executable, "-m", "twin.cli", "bench-env", str(LINE), "--episodes", "2"]
    cmd += ["--set", "scenario.duration_s=6", "--set", "sensors.camera.mode=ideal"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    lines = {ln.split()[0]: ln.split() for ln in out.stdout.splitlines() if ln.split()}
    assert {"autopilot", "random"} <= set(lines)
    # 6 s at Ts 0.2 s: 30 control cycles, each paying at most 1
    assert "maximum return 30 (one per control cycle of the 6 s run)" in out.stdout, out.stdout
    assert all(float(lines[p][2]) <= 30.0 for p in ("autopilot", "random"))
    bad = subprocess.run(
        [sys.executable, "-m", "twin.cli", "bench-env", str(tmp_path / "none.toml")],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
    )
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1 and "none.toml" in bad.stderr


@pytest.mark.slow
def test_gymnasium_wrappers_for_learning_libraries():
    """A flat Box observation and a [-1, 1] action, as most learning libraries want them,
    from Gymnasium's own wrappers; an episode left running is closed at exit (no warning)."""
    from gymnasium.wrappers import FlattenObservation, RescaleAction

    inner = te.GymEnv(LINE, overrides=SHORT)
    env = RescaleAction(FlattenObservation(inner), -1.0, 1.0)
    size = sum(int(np.prod(s.shape)) for s in inner.observation_space.spaces.values())
    assert env.observation_space.shape == (size,)
    obs, _ = env.reset(seed=0)
    obs, *_ = env.step(np.array([1.0, -0.5]))
    assert obs.shape == (size,) and np.all(np.isfinite(obs))
    lim = inner.task.fins.max_hz
    assert inner.task.episode.fin_hz == (lim, -0.5 * lim)
    code = (
        "import numpy as np, twin.env as te; "
        f"e = te.GymEnv({str(LINE)!r}, overrides={{'scenario.duration_s': 2.0}}); "
        "e.reset(seed=0); e.step(np.zeros(2))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert out.returncode == 0 and "Exception ignored" not in out.stderr, out.stderr
