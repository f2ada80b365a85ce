"""Learning environments: the twin as a dm_control task and a Gymnasium environment.

    env = twin.env.load("scenarios/paper_curve_1obs.toml")     # dm_env.Environment
    env = twin.env.GymEnv("scenarios/paper_curve_1obs.toml")   # gymnasium.Env, any file
    env = gymnasium.make("ubvms/paper_curve_1obs-v0")          # the shipped scenarios

One episode is one ``twin run`` with a policy in the autopilot's place: the same world, the
same sensors (ideal or realistic, the scenario's), disturbance, moving obstacles and faults,
stepped by the same scheduler (twin.run.loop.ClosedLoop.episode). The vehicle's estimators stay:
the ESO (velocity and disturbance) and the sonar's Kalman tracks, configured by the scenario's
``[controller]`` section. The policy takes their output and decides the fin frequencies, which
are held over one control period Ts.

- **action**: the two fin frequencies [left, right] (Hz), within +-``vehicle.fin_max_hz``.
- **observation** (all float64, only what the vehicle's instruments and estimators give):
  ``time`` (s); ``pose`` the last measured [x m, y m, psi rad] (world), ``pose_age`` (s) and
  ``pose_valid`` (0 before the first frame: pose and estimates are zero then); ``velocity``
  [u, v, r] and ``disturbance`` [N, N, N m] (the ESO's); ``fins`` the last commanded fin
  frequencies (Hz); ``obstacles`` (K, 5) the tracks [x m, y m, vx m/s, vy m/s, r_th m] the NMPC
  would take (world frame, the nearest K = the autopilot's obstacle slots), ``obstacles_body``
  (K, 4) the same relative to the vehicle, in the believed pose's body frame [dx, dy, dvx,
  dvy] (obstacle minus vehicle),
  ``obstacles_valid`` (K,) 1 for a track; ``path_ahead`` (P, 2) points of the path ahead of
  the believed pose in its body frame (m). With ``privileged=True``, ``truth`` [x, y, psi, u,
  v, r] and ``truth_obstacles`` (n, 4) [x, y, vx, vy] are added (the simulator's truth).
- **reward** per step (docs/environments.md gives the formula): path following at
  the desired speed shaped with ``dm_control.utils.rewards.tolerance``, minus a penalty for a
  step with a safety violation; at the goal the rest of the episode's steps are paid at 1.
- **end**: the goal (discount 0), a safety violation with ``terminate_on_collision``
  (discount 0), the scenario's duration or a physics divergence (truncation, discount 1).
"""

from __future__ import annotations

import math
import time
import weakref
from collections.abc import Generator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import dm_env
import gymnasium
import numpy as np
from dm_control.mujoco import Physics, wrapper
from dm_control.rl import control
from dm_control.utils import rewards
from dm_env import specs

from controllers.autopilot import Autopilot, Command, Estimate, Health, Plan, Planner, carry_pose
from twin.physics.sim import Twin, keep_mujoco_warnings
from twin.run.clocks import Tick
from twin.run.config import autopilot_config, control_steps
from twin.run.faults import FaultyNmpc, SolverFaultInjector, faulty_nmpc
from twin.run.loop import ClosedLoop, RunResult
from twin.scenario import SEED_MAX, Scenario, ScenarioError, load_scenario, shown

# dm_control's import routes MuJoCo's warnings to absl's log (stderr); the twin keeps them for
# its divergence messages and prints nothing (docs/cli.md), with or without this module.
keep_mujoco_warnings()

SCENARIOS_DIR = Path(__file__).resolve().parent.parent / "scenarios"
GYM_NAMESPACE = "ubvms"
# The path ahead in the observation: this many points, this far apart (m), from the believed
# position's closest path point on.
PATH_POINTS = 10
PATH_SPACING_M = 0.25
RENDER_SIZE = (240, 320)  # (height, width) of physics.render() and GymEnv.render()
SEED_SPACE = 2**31 - 1  # episode seeds drawn by an environment's own generator


@dataclass(frozen=True)
class RewardConfig:
    """The reward's shape (docs/environments.md): the cross-track error's tolerance
    (m: reward 1 within ``cross_track_bound_m``, 0.1 at ``cross_track_margin_m`` beyond it), the
    along-path speed's (m/s: 1 within ``speed_bound_mps`` of the desired speed, 0.1 at the
    margin, default the desired speed itself), both Gaussian, and the penalty of a step in
    violation (inside an obstacle's safety circle, or a new contact with a wall or obstacle)."""

    cross_track_bound_m: float = 0.05
    cross_track_margin_m: float = 0.5
    speed_bound_mps: float = 0.02
    speed_margin_mps: float | None = None
    violation_penalty: float = 10.0


class TwinPhysics(Physics):
    """dm_control's Physics on a Twin's own MjModel and MjData (shared, not copied).

    ``step(n)`` advances the bound episode n physics steps, a whole control period, with its
    sensor events, obstacles and faults in between (twin.run.loop), never a bare ``mj_step``;
    ``reset`` and ``after_reset`` leave the data to the twin, whose reset places the vehicle,
    the obstacles and the fluid plugin's state. ``render()`` defaults to the overhead camera.
    """

    def reset(self, keyframe_id: int | None = None) -> None:
        """Nothing: the task's ``initialize_episode`` resets the twin (twin.physics.sim.Twin.reset)."""

    def after_reset(self) -> None:
        """Nothing: the twin's reset ran its own forward passes (an extra one would change the
        first step's added-mass term)."""

    def bind(self, tw: Twin, advance: Any) -> None:
        """Take ``tw``'s model and data (a new model per seed in plugin mode) and the episode's
        ``advance(n)``."""
        self._reload_from_data(wrapper.MjData(tw.data))
        self._advance = advance

    def step(self, nstep: int = 1) -> None:
        """Advance the episode ``nstep`` physics steps (one control period)."""
        advance = getattr(self, "_advance", None)
        if advance is None:
            raise RuntimeError("TwinPhysics.step: no episode is bound: reset the environment first")
        advance(nstep)

    def render(  # type: ignore[override]
        self,
        height: int = RENDER_SIZE[0],
        width: int = RENDER_SIZE[1],
        camera_id: int | str = "overhead",
        **kw: Any,
    ) -> np.ndarray:
        """An RGB image (height, width, 3) uint8, by default from the pool's overhead camera."""
        return super().render(height=height, width=width, camera_id=camera_id, **kw)


@dataclass
class _Episode:
    """One episode: the loop's generator, the vehicle's estimators and the last cycle."""

    loop: ClosedLoop
    perception: Autopilot
    steps: Generator[Tick, Command | None, RunResult]  # the loop's episode
    tick: Tick | None
    estimate: Estimate | None = None
    result: RunResult | None = None  # once the run has ended
    over: bool = False  # no more steps: goal, duration, collision (optional) or divergence
    fin_hz: tuple[float, float] = (0.0, 0.0)
    violation: bool = False  # the last step had a safety violation
    at_goal: bool = False
    truncated: bool = False
    prev_s: float = 0.0  # the true path progress at the step's start (m)
    path_s: float = 0.0  # the believed position's path progress, for path_ahead (m)
    steps_taken: int = 0
    reward: float = 0.0
    summary: dict = field(default_factory=dict)


def _rot(psi: float) -> np.ndarray:
    c, s = math.cos(psi), math.sin(psi)
    return np.array([[c, s], [-s, c]])  # world -> body


class UbvmsTask(control.Task):
    """The twin's path-following task for dm_control's ``control.Environment``.

    Args:
        scenario: the scenario.
        random: the episode seeds' generator: an int, a ``numpy.random.RandomState`` or None
            (dm_control's convention). ``seed_next_episode`` fixes the next one instead.
        privileged: add the truth to the observation (``truth``, ``truth_obstacles``).
        terminate_on_collision: end the episode at the first safety violation.
        reward: the reward's shape.
    """

    def __init__(
        self,
        scenario: Scenario,
        random: int | np.random.RandomState | None = None,
        privileged: bool = False,
        terminate_on_collision: bool = False,
        reward: RewardConfig | None = None,
    ) -> None:
        # dm_control's convention (suite.base.Task): the episodes' randomness from one RandomState.
        self.random = random if isinstance(random, np.random.RandomState) else np.random.RandomState(random)
        self.scenario = scenario
        self.privileged = bool(privileged)
        self.terminate_on_collision = bool(terminate_on_collision)
        self.reward_config = reward or RewardConfig()
        sc = scenario
        self._episode: _Episode | None = None
        self._next_seed: int | None = None
        self.episode_seed: int | None = None
        self._probe = Twin(sc)  # the compiled world of the scenario's seed: fins, model, timestep
        self.fins = self._probe.world.fins
        self.config = autopilot_config(sc)
        self.ts_s = self.config.nmpc.ts_s
        self.slots = self.config.obstacle_slots
        self.n_obstacles = len(sc.obstacles)
        self.n_ctrl = control_steps(sc)
        self.n_steps = round(sc.scenario.duration_s / sc.physics.timestep_s) // self.n_ctrl  # cycles in a run

    # ------------------------------------------------------------------ specs
    def action_spec(self, physics: TwinPhysics) -> specs.BoundedArray:
        """The fin frequencies [left, right] (Hz), within the fins' limit."""
        lim = self.fins.max_hz
        return specs.BoundedArray((2,), np.float64, -lim, lim, name="fin_hz")

    def observation_spec(self, physics: TwinPhysics) -> dict[str, specs.Array]:
        """The observation's arrays (module docstring); masks and fins are bounded."""
        k, lim = self.slots, self.fins.max_hz
        out: dict[str, specs.Array] = {
            "time": specs.Array((1,), np.float64, name="time"),
            "pose": specs.Array((3,), np.float64, name="pose"),
            "pose_age": specs.Array((1,), np.float64, name="pose_age"),
            "pose_valid": specs.BoundedArray((1,), np.float64, 0.0, 1.0, name="pose_valid"),
            "velocity": specs.Array((3,), np.float64, name="velocity"),
            "disturbance": specs.Array((3,), np.float64, name="disturbance"),
            "fins": specs.BoundedArray((2,), np.float64, -lim, lim, name="fins"),
            "obstacles": specs.Array((k, 5), np.float64, name="obstacles"),
            "obstacles_body": specs.Array((k, 4), np.float64, name="obstacles_body"),
            "obstacles_valid": specs.BoundedArray((k,), np.float64, 0.0, 1.0, name="obstacles_valid"),
            "path_ahead": specs.Array((PATH_POINTS, 2), np.float64, name="path_ahead"),
        }
        if self.privileged:
            out["truth"] = specs.Array((6,), np.float64, name="truth")
            out["truth_obstacles"] = specs.Array((self.n_obstacles, 4), np.float64, name="truth_obstacles")
        return out

    # ---------------------------------------------------------------- episode
    def seed_next_episode(self, seed: int) -> None:
        """The next episode runs with this seed (as ``twin run --seed``)."""
        self._next_seed = int(seed)

    @property
    def episode(self) -> _Episode | None:
        """The current episode (its loop, estimators and, once over, ``summary``)."""
        return self._episode

    def initialize_episode(self, physics: TwinPhysics) -> None:
        """A new run: a new closed loop with this episode's seed, bound to ``physics``."""
        if self._next_seed is not None:
            seed, self._next_seed = self._next_seed, None
        else:
            seed = int(self.random.randint(SEED_SPACE))
        self.close_episode()
        self.episode_seed = seed
        loop = ClosedLoop(self.scenario, seed=seed)
        perception = loop.controller
        assert isinstance(perception, Autopilot)
        steps = loop.episode()
        ep = _Episode(loop, perception, steps, None)
        # An episode left running closes its run (the camera's GL contexts) when it is dropped,
        # or at the interpreter's exit before the modules are torn down.
        weakref.finalize(ep, steps.close)
        self._episode = ep
        physics.bind(loop.tw, self._advance)
        self._arrive(ep, next(steps))

    def close_episode(self) -> None:
        """End the current episode's run (its result and summary are kept)."""
        ep = self._episode
        if ep is not None and ep.result is None:
            self._finish(ep)

    def _finish(self, ep: _Episode) -> None:
        """End the run and keep its summary: at the goal's or the duration's last cycle the
        loop logs it with the last command held (as ``twin run`` logs its last cycle); anywhere
        else (a violation with terminate_on_collision, a reset mid-run) it stops there."""
        if ep.result is None:
            last = ep.tick is not None and (ep.tick.at_goal or ep.tick.last)
            try:
                ep.steps.send(self._command(ep) if last else None)
            except StopIteration as end:
                ep.result = end.value
            finally:
                ep.steps.close()
        ep.over = True
        if ep.result is not None:
            ep.summary = ep.result.summary

    def _arrive(self, ep: _Episode, tick: Tick) -> None:
        """A new control cycle: the estimators' output at it (once a cycle, as the autopilot)."""
        ep.tick = tick
        ep.estimate = ep.perception.estimate(tick.t)

    def _command(self, ep: _Episode) -> Command:
        """The loop's record of the cycle: the commanded fins and the estimates behind them."""
        est, wrench = ep.estimate, ep.perception.wrench
        if est is None:
            return Command(ep.fin_hz, wrench)
        return Command(ep.fin_hz, wrench, pose_measured=est.pose_measured, velocity=est.velocity,
                       disturbance=est.disturbance, tracks=est.tracks)  # fmt: skip

    def before_step(self, action: np.ndarray, physics: TwinPhysics) -> None:
        """The policy's fin frequencies, commanded now (clipped to the fins' limit)."""
        a = np.asarray(action, dtype=float).reshape(-1)
        if a.shape != (2,) or not np.all(np.isfinite(a)):
            raise ValueError(f"action {shown(action)}: must be 2 finite fin frequencies [left, right] (Hz)")
        lim = self.fins.max_hz
        ep = self._episode
        if ep is None or ep.over:
            raise RuntimeError("UbvmsTask: the episode is over: reset the environment")
        ep.fin_hz = (min(max(float(a[0]), -lim), lim), min(max(float(a[1]), -lim), lim))

    def _advance(self, nstep: int) -> None:
        """physics.step(n): the command to the loop, then the loop to the next cycle."""
        ep = self._episode
        if ep is None or ep.over or ep.tick is None:
            raise RuntimeError("UbvmsTask: the episode is over: reset the environment")
        if nstep != self.n_ctrl:
            raise ValueError(f"TwinPhysics.step({nstep}): a step is one control period, {self.n_ctrl} steps")
        tw = ep.loop.tw
        before = (ep.loop.monitor.violation_samples, sum(tw.contact_counts.values()))
        ep.prev_s = ep.tick.s
        ep.perception.apply(ep.tick.t, ep.fin_hz)
        ep.steps_taken += 1
        try:
            self._arrive(ep, ep.steps.send(self._command(ep)))
        except StopIteration as end:  # the duration ended between cycles, or the physics diverged
            ep.result = end.value
            ep.truncated = True
            self._finish(ep)
        after = (ep.loop.monitor.violation_samples, sum(tw.contact_counts.values()))
        ep.violation = after[0] > before[0] or after[1] > before[1]

    def after_step(self, physics: TwinPhysics) -> None:
        """The step's end: the reward and whether the episode is over."""
        ep = self._episode
        assert ep is not None
        if ep.steps_taken == 0:
            ep.reward = 0.0
            return
        ep.reward = self._reward(ep)
        tick = ep.tick
        if ep.over or tick is None:
            return
        # The first that holds ends the episode: the goal, a violation (if it ends one), the duration.
        if tick.at_goal:
            ep.at_goal = True
        elif not (ep.violation and self.terminate_on_collision):
            if not tick.last:
                return
            ep.truncated = True
        self._finish(ep)

    def _reward(self, ep: _Episode) -> float:
        """r = tol(|e|) tol(v_s - u_d) - penalty [violation], + the remaining steps at the goal."""
        cfg, tick = self.reward_config, ep.tick
        assert tick is not None
        u_d = self.scenario.path.desired_speed_mps
        speed = (tick.s - ep.prev_s) / self.ts_s  # along the path (m/s)
        r_path = float(
            rewards.tolerance(
                abs(tick.cross_track_m),
                bounds=(0.0, cfg.cross_track_bound_m),
                margin=cfg.cross_track_margin_m,
                sigmoid="gaussian",
            )
        )
        b = cfg.speed_bound_mps
        r_speed = float(
            rewards.tolerance(
                speed - u_d,
                bounds=(-b, b),
                margin=cfg.speed_margin_mps if cfg.speed_margin_mps is not None else u_d,
                sigmoid="gaussian",
            )
        )
        r = r_path * r_speed - (cfg.violation_penalty if ep.violation else 0.0)
        if tick.at_goal and not ep.over:
            r += max(0, self.n_steps - ep.steps_taken)  # the absorbing goal: the rest at full reward
        return r

    def get_reward(self, physics: TwinPhysics) -> float:
        """The last step's reward (0 at the episode's first observation)."""
        ep = self._episode
        return ep.reward if ep is not None else 0.0

    def get_termination(self, physics: TwinPhysics) -> float | None:
        """0 at the goal or a violation (with ``terminate_on_collision``), 1 at the duration or
        a divergence, None while the episode goes on."""
        ep = self._episode
        if ep is None or not ep.over:
            return None
        return 1.0 if ep.truncated and not ep.at_goal else 0.0

    # ------------------------------------------------------------ observation
    def get_observation(self, physics: TwinPhysics) -> dict[str, np.ndarray]:
        """What the vehicle's instruments and estimators give now (module docstring)."""
        ep = self._episode
        assert ep is not None and ep.tick is not None
        k = self.slots
        est = ep.estimate
        obs = {
            "time": np.array([ep.tick.t]),
            "pose": np.zeros(3),
            "pose_age": np.zeros(1),
            "pose_valid": np.zeros(1),
            "velocity": np.zeros(3),
            "disturbance": np.zeros(3),
            "fins": np.array(ep.perception.fin_hz, dtype=float),
            "obstacles": np.zeros((k, 5)),
            "obstacles_body": np.zeros((k, 4)),
            "obstacles_valid": np.zeros(k),
            "path_ahead": np.zeros((PATH_POINTS, 2)),
        }
        if est is not None:
            obs["pose"] = est.pose_measured.copy()
            obs["pose_age"] = np.array([est.pose_age_s])
            obs["pose_valid"] = np.ones(1)
            obs["velocity"] = est.velocity.copy()
            obs["disturbance"] = est.disturbance.copy()
            m = len(est.obstacles)
            obs["obstacles"][:m] = est.obstacles
            obs["obstacles_valid"][:m] = 1.0
            xy, psi = est.state[:2], float(est.state[2])
            rot = _rot(psi)
            if m:
                rel = est.obstacles[:, 0:2] - xy
                obs["obstacles_body"][:m, 0:2] = rel @ rot.T
                # relative velocity: the obstacle's minus the vehicle's, both in the body frame
                obs["obstacles_body"][:m, 2:4] = est.obstacles[:, 2:4] @ rot.T - est.velocity[:2]
            path = ep.perception.path  # the vehicle's own (the planner's) path
            ep.path_s, _ = path.closest(float(xy[0]), float(xy[1]), s_hint=ep.path_s)
            ahead_s = ep.path_s + PATH_SPACING_M * np.arange(1, PATH_POINTS + 1)
            ahead = np.array([path.point(float(q))[:2] for q in ahead_s])
            obs["path_ahead"] = (ahead - xy) @ rot.T
        if self.privileged:
            tw = ep.loop.tw
            obs["truth"] = np.array(ep.tick.truth, dtype=float)
            obs["truth_obstacles"] = np.array(tw.obstacle_states(), dtype=float).reshape(self.n_obstacles, 4)
        return obs


def _scenario(scenario: str | Path | Scenario, overrides: dict[str, Any] | None) -> Scenario:
    if isinstance(scenario, Scenario):
        if overrides:
            raise ScenarioError("twin.env: overrides need a scenario file, not a Scenario object")
        return scenario
    return load_scenario(scenario, overrides)


def load(
    scenario: str | Path | Scenario,
    *,
    random: int | np.random.RandomState | None = None,
    privileged: bool = False,
    terminate_on_collision: bool = False,
    reward: RewardConfig | None = None,
    overrides: dict[str, Any] | None = None,
) -> control.Environment:
    """The scenario as a ``dm_control.rl.control.Environment`` (a ``dm_env.Environment``): one
    step is one control period Ts (module docstring; ``UbvmsTask`` for the arguments).

    Raises:
        ScenarioError: the file or an override is invalid (one line, naming file, key and value).
    """
    sc = _scenario(scenario, overrides)
    task = UbvmsTask(sc, random, privileged, terminate_on_collision, reward)
    physics = TwinPhysics(wrapper.MjData(task._probe.data))
    # The duration is the task's (its last cycle is the run's), not a step count of dm_control's.
    return control.Environment(physics, task, n_sub_steps=task.n_ctrl, legacy_step=False)


def _task_of(env: Any) -> UbvmsTask:
    """The UbvmsTask behind a twin.env environment (dm_env or Gymnasium, wrapped or not)."""
    task = getattr(getattr(env, "unwrapped", env), "task", None)
    if not isinstance(task, UbvmsTask):
        raise TypeError(f"{type(env).__name__}: not a twin.env environment (twin.env.load or GymEnv)")
    return task


def _observation_of(obs: Any) -> dict[str, np.ndarray]:
    return obs.observation if isinstance(obs, dm_env.TimeStep) else obs


def estimate_from_observation(obs: dict[str, np.ndarray], use_eso: bool = True) -> Estimate | None:
    """The planner's :class:`Estimate` from an observation: the measured pose carried by its
    age with the velocity estimate (as ``Autopilot.believed_pose``; the measured pose itself
    without the ESO), and the valid obstacle rows. None before the first pose."""
    if obs["pose_valid"][0] < 0.5:
        return None
    pose = np.array(obs["pose"], dtype=float)
    age = float(obs["pose_age"][0])
    vel = np.array(obs["velocity"], dtype=float)
    believed = carry_pose(pose, vel, age) if use_eso else pose
    return Estimate(
        pose_measured=pose,
        pose_age_s=age,
        state=np.array([*believed, *vel]),
        velocity=vel,
        disturbance=np.array(obs["disturbance"], dtype=float),
        obstacles=np.array(obs["obstacles"][obs["obstacles_valid"] > 0.5], dtype=float).reshape(-1, 5),
        tracks={},
    )


class AutopilotPolicy:
    """The paper's autopilot as a policy over the environment's observations: its
    :class:`controllers.autopilot.Planner` (spline guidance, the NMPC with the logistic
    collision cost and the scenario's solver faults, the fallback and safe stops, the fin
    allocation) on the observation's estimates, which come from the same ESO and Kalman tracks
    as the autopilot's own. An episode with it is ``twin run`` with the episode's seed, to the
    bit (tests/test_env.py).

    A new episode is seen at the first call and whenever the observation's time goes back (or
    call ``reset()``); its seed (for the scenario's solver faults) is then the environment's
    ``episode_seed``.
    """

    def __init__(self, env: Any) -> None:
        self.task = _task_of(env)
        sc = self.task.scenario
        # The observation's time, the solver faults' clock (a cell, not self: the planner keeps
        # the NMPC's factory, and a reference back to the policy would make a cycle).
        self._now = [0.0]
        # The scenario's solver faults, drawn afresh each episode (reset): the NMPC is built
        # once, its fault injector replaced.
        self._faults = SolverFaultInjector(sc.faults, sc.scenario.seed)
        now = self._now
        make = faulty_nmpc(self._faults, lambda: now[0])
        self.planner = Planner(self.task.config, sc.path.waypoints, sc.path.desired_speed_mps, make_nmpc=make)
        self.plan: Plan | None = None  # the last cycle's
        self.reset()

    @property
    def health(self) -> Health:
        """What the planner did about solver faults this episode (summary.json's counts)."""
        return self.planner.health

    def reset(self, seed: int | None = None) -> None:
        """A new episode; ``seed`` default the environment's current episode seed."""
        task = self.task
        if seed is None:
            seed = task.episode_seed if task.episode_seed is not None else task.scenario.scenario.seed
        self._faults = SolverFaultInjector(task.scenario.faults, seed)
        if self._faults.any and isinstance(self.planner.nmpc, FaultyNmpc):
            self.planner.nmpc.injector = self._faults
        self.planner.health = Health()
        self.planner.reset()
        self.plan = None
        self._tau = np.zeros(2)
        self._freqs = (0.0, 0.0)
        self._last_t: float | None = None

    def __call__(self, observation: Any) -> np.ndarray:
        """The fin frequencies [left, right] (Hz) for an observation (or a dm_env TimeStep)."""
        obs = _observation_of(observation)
        t = float(obs["time"][0])
        if self._last_t is None or t <= self._last_t:
            self.reset()  # the first call, or the time went back: a new episode, its seed now
        self._last_t = self._now[0] = t
        est = estimate_from_observation(obs, self.task.config.use_eso)
        if est is not None:  # before the first pose the fins stay off, as the autopilot's
            self._freqs, self.plan = self.planner.plan(t, est, self._tau)
            self._tau = np.array(self.task.config.fins.to_wrench(*self._freqs))
        return np.array(self._freqs, dtype=float)


class RandomPolicy:
    """Fin frequencies drawn uniformly within the fins' limits each step, from its own
    generator (``seed``): the floor a learned policy should clear."""

    def __init__(self, env: Any, seed: int = 0) -> None:
        self.limit = _task_of(env).fins.max_hz
        self.rng = np.random.default_rng(seed)

    def __call__(self, observation: Any) -> np.ndarray:
        """A random action [left, right] (Hz)."""
        return self.rng.uniform(-self.limit, self.limit, size=2)


def _box(spec: specs.Array) -> gymnasium.spaces.Box:
    lo = getattr(spec, "minimum", -np.inf)
    hi = getattr(spec, "maximum", np.inf)
    return gymnasium.spaces.Box(
        low=np.broadcast_to(lo, spec.shape).astype(spec.dtype),
        high=np.broadcast_to(hi, spec.shape).astype(spec.dtype),
        shape=spec.shape,
        dtype=spec.dtype,
    )


class GymEnv(gymnasium.Env):
    """The scenario as a Gymnasium environment: the dm_env task (:func:`load`) behind
    Gymnasium's API, spaces from its specs. ``reset(seed=s)`` runs the episode with seed s,
    ``twin run --seed s``'s; without a seed, the episode seed is drawn from the environment's
    generator. ``terminated`` at the goal (or a violation with ``terminate_on_collision``),
    ``truncated`` at the duration or a divergence. ``info`` has the truth's metrics (never in
    the observation): ``t``, ``cross_track_m``, ``clearance_m``, ``collisions``,
    ``violation``, and at the episode's end the run's ``summary`` (summary.json's dict).

    Args:
        scenario_path: any scenario file.
        render_mode: None or "rgb_array" (the overhead camera, RENDER_SIZE).
        privileged, terminate_on_collision, reward, overrides: as :func:`load`'s.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}  # noqa: RUF012 (Gymnasium's convention)

    def __init__(
        self,
        scenario_path: str | Path,
        render_mode: str | None = None,
        *,
        privileged: bool = False,
        terminate_on_collision: bool = False,
        reward: RewardConfig | None = None,
        overrides: dict[str, Any] | None = None,
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode {shown(render_mode)}: allowed: None, 'rgb_array'")
        self.render_mode = render_mode
        self.dm = load(
            scenario_path,
            privileged=privileged,
            terminate_on_collision=terminate_on_collision,
            reward=reward,
            overrides=overrides,
        )
        self.task: UbvmsTask = self.dm.task
        self.observation_space = gymnasium.spaces.Dict(
            {k: _box(v) for k, v in self.dm.observation_spec().items()}
        )
        self.action_space = _box(self.dm.action_spec())
        self.metadata = {**self.metadata, "render_fps": round(1.0 / self.task.ts_s)}
        self._over = True

    def _info(self) -> dict[str, Any]:
        ep = self.task.episode
        assert ep is not None and ep.tick is not None
        mon = ep.loop.monitor
        info: dict[str, Any] = {
            "t": float(ep.tick.t),
            "cross_track_m": float(ep.tick.cross_track_m),
            "clearance_m": float(mon.min_clearance_m) if self.task.n_obstacles else None,
            "collisions": int(mon.collisions),
            "violation": bool(ep.violation),
        }
        if ep.over and ep.summary:
            info["summary"] = dict(ep.summary)
        return info

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """A new episode: with ``seed`` (an int in [0, 2^32 - 1]) that seed's run."""
        if seed is not None and not (isinstance(seed, int | np.integer) and 0 <= int(seed) <= SEED_MAX):
            raise ValueError(f"reset(seed={seed!r}): must be an int in [0, {SEED_MAX}]")
        super().reset(seed=seed)
        episode_seed = int(seed) if seed is not None else int(self.np_random.integers(SEED_SPACE))
        self.task.seed_next_episode(episode_seed)
        ts = self.dm.reset()
        self._over = False
        return dict(ts.observation), self._info()

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        """One control period with these fin frequencies [left, right] (Hz)."""
        if self._over:
            raise RuntimeError("GymEnv.step: the episode is over (or not started): call reset()")
        ts = self.dm.step(action)
        terminated = truncated = False
        if ts.last():
            self._over = True
            terminated = ts.discount == 0.0
            truncated = not terminated
        return dict(ts.observation), float(ts.reward), terminated, truncated, self._info()

    def render(self) -> np.ndarray | None:  # type: ignore[override]
        """The overhead camera's RGB image (render_mode "rgb_array"), else None."""
        if self.render_mode != "rgb_array":
            return None
        return self.dm.physics.render()

    def close(self) -> None:
        """End the episode's run and free the physics' rendering contexts (idempotent)."""
        self.task.close_episode()
        self.dm.physics.free()


def gym_id(scenario_path: str | Path) -> str:
    """The Gymnasium id of a shipped scenario file: ``ubvms/<file stem>-v0``."""
    return f"{GYM_NAMESPACE}/{Path(scenario_path).stem}-v0"


def register_shipped() -> list[str]:
    """Register every shipped scenario (scenarios/*.toml) with Gymnasium; returns the ids."""
    ids = []
    for path in sorted(SCENARIOS_DIR.glob("*.toml")):
        env_id = gym_id(path)
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point="twin.env:GymEnv", kwargs={"scenario_path": str(path)})
        ids.append(env_id)
    return ids


SHIPPED_IDS = register_shipped()


@dataclass(frozen=True)
class PolicyScore:
    """One policy over N episodes: returns, success rate, clearance (m, None without
    obstacles) and the environment's speed (steps per wall-clock second)."""

    policy: str
    episodes: int
    mean_return: float
    std_return: float
    success_rate: float
    clearance_mean_m: float | None
    clearance_min_m: float | None
    steps: int
    steps_per_s: float


POLICIES = ("autopilot", "random")


def evaluate(env: GymEnv, policy: str, seeds: Sequence[int]) -> PolicyScore:
    """Run ``policy`` ("autopilot" or "random", each with its episode's seed) for one episode
    per seed; success and clearance are the run's summary's (as ``twin run``'s)."""
    if policy not in POLICIES:
        raise ValueError(f"policy {shown(policy)}: allowed: {', '.join(POLICIES)}")
    returns, success, clear = [], [], []
    steps, wall = 0, 0.0
    auto = AutopilotPolicy(env) if policy == "autopilot" else None
    for seed in seeds:
        act = auto if auto is not None else RandomPolicy(env, seed=seed)
        t0 = time.perf_counter()
        obs, _ = env.reset(seed=int(seed))
        total, done, info = 0.0, False, {}
        while not done:
            obs, r, term, trunc, info = env.step(act(obs))
            total += r
            steps += 1
            done = term or trunc
        wall += time.perf_counter() - t0
        summary = info["summary"]
        returns.append(total)
        success.append(bool(summary["success"]))
        if summary["clearance_m"] is not None:
            clear.append(float(summary["clearance_m"]))
    return PolicyScore(
        policy=policy,
        episodes=len(returns),
        mean_return=float(np.mean(returns)),
        std_return=float(np.std(returns)),
        success_rate=float(np.mean(success)),
        clearance_mean_m=float(np.mean(clear)) if clear else None,
        clearance_min_m=float(np.min(clear)) if clear else None,
        steps=steps,
        steps_per_s=steps / wall if wall > 0 else float("nan"),
    )


def score_table(scores: Sequence[PolicyScore]) -> str:
    """The scores as a text table, one line a policy."""
    head = f"{'policy':<10} {'episodes':>8} {'return':>16} {'success':>8} {'clearance m':>18} {'steps/s':>8}"
    lines = [head, f"{'':<10} {'':>8} {'mean +- sd':>16} {'':>8} {'mean / min':>18}"]
    for sc in scores:
        cl = (
            f"{sc.clearance_mean_m:+.3f} / {sc.clearance_min_m:+.3f}"
            if sc.clearance_mean_m is not None
            else "-"
        )
        ret = f"{sc.mean_return:.1f} +- {sc.std_return:.1f}"
        rate = f"{sc.success_rate:.0%}"
        lines.append(f"{sc.policy:<10} {sc.episodes:>8} {ret:>16} {rate:>8} {cl:>18} {sc.steps_per_s:>8.0f}")
    return "\n".join(lines)


__all__ = [
    "GYM_NAMESPACE",
    "POLICIES",
    "SHIPPED_IDS",
    "AutopilotPolicy",
    "GymEnv",
    "PolicyScore",
    "RandomPolicy",
    "RewardConfig",
    "TwinPhysics",
    "UbvmsTask",
    "estimate_from_observation",
    "evaluate",
    "gym_id",
    "load",
    "register_shipped",
    "score_table",
]
