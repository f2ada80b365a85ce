"""The digital twin: a scenario's MuJoCo world stepped with the paper's fluid forces."""

from __future__ import annotations

import collections
import math

import mujoco
import numpy as np

from twin.physics import native
from twin.physics.fluid import Current, Disturbance, FluidModel
from twin.physics.native import obstacles as native_obstacles
from twin.physics.obstacles import MovingObstacle
from twin.physics.world import ARM_ACTUATORS, ARM_JOINTS, VEHICLE_PREFIX, World, build_world
from twin.rng import component_rng
from twin.scenario import Scenario

_NONE, _VEHICLE, _WALL, _OBSTACLE = 0, 1, 2, 3
# A contact that breaks for less than this and resumes belongs to the same episode: soft
# contacts chatter while one body pushes another, and a hull driven into a wall at 0.33 m/s
# rebounds and touches again 0.27 s later (measured).
CONTACT_GAP_S = 1.0

# Divergence bounds on the vehicle's velocity, checked after every physics step (Twin.step): far
# beyond anything a vehicle in a pool does (it swims at < 1 m/s, < 2 rad/s), far below MuJoCo's
# own "huge value" check (1e10), so a blow-up is caught within a few steps of leaving the
# physical range, before MuJoCo resets the data.
DIVERGED_SPEED_MPS = 50.0  # planar speed
DIVERGED_YAW_RATE_RAD_S = 100.0
_SPEED_SQ = DIVERGED_SPEED_MPS**2

_BAD = tuple(
    int(w)
    for w in (
        mujoco.mjtWarning.mjWARN_BADQPOS,
        mujoco.mjtWarning.mjWARN_BADQVEL,
        mujoco.mjtWarning.mjWARN_BADQACC,
    )
)

# MuJoCo's default warning handler prints to stdout and appends to MUJOCO_LOG.TXT in the working
# directory. Ours keeps the latest messages for reporting (PhysicsDiverged.reason,
# mujoco_messages()) and prints and writes nothing. Installed at import, so in every process that
# builds or steps a model: the twin package's __init__ imports this module, and so does every
# study worker.
_MESSAGES: collections.deque[str] = collections.deque(maxlen=16)


def _keep_warning(message: str) -> None:
    _MESSAGES.append(str(message))


def keep_mujoco_warnings() -> None:
    """MuJoCo's warnings go to :func:`mujoco_messages`, not to stderr (installed at import; a
    library that installs its own, as dm_control does at import, is overridden by calling it)."""
    mujoco.set_mju_user_warning(_keep_warning)


keep_mujoco_warnings()


def mujoco_messages() -> list[str]:
    """MuJoCo's latest warning messages in this process, oldest first (at most 16)."""
    return list(_MESSAGES)


class PhysicsDiverged(RuntimeError):
    """The physics went unstable in Twin.step.

    Attributes:
        time_s: the simulated time (s) at which it happened, before MuJoCo reset its data.
        reason: one line: MuJoCo's warning, or the vehicle state that left the bounds.
    """

    def __init__(self, time_s: float, reason: str) -> None:
        super().__init__(f"the physics diverged at t = {time_s:.4f} s: {reason}")
        self.time_s = float(time_s)
        self.reason = reason

    def __reduce__(self) -> tuple:  # picklable (a study worker's exception crosses processes)
        return (type(self), (self.time_s, self.reason))


# Both bits off skip the passive stage, plugins included.
_NO_PASSIVE = int(mujoco.mjtDisableBit.mjDSBL_SPRING) | int(mujoco.mjtDisableBit.mjDSBL_DAMPER)


def _velocity_divergence(t: float, speed: float, yaw_rate: float, x: float, y: float) -> PhysicsDiverged:
    return PhysicsDiverged(
        t,
        f"the vehicle's velocity left the bounds: speed = {speed:.4g} m/s, "
        f"yaw rate = {yaw_rate:.4g} rad/s (limits {DIVERGED_SPEED_MPS:g} m/s, "
        f"{DIVERGED_YAW_RATE_RAD_S:g} rad/s) at x = {x:.4g} m, y = {y:.4g} m",
    )


class NativeObstacle:
    """An obstacle moved by its "ubvms.obstacle" plugin instance: MovingObstacle's read-outs
    (``position``, ``velocity``, ``active``, ``activated_at``) from the plugin's state."""

    def __init__(self, twin: Twin, instance: int) -> None:
        # The twin's model and data, not the twin: a reference back would make a cycle, and every
        # run's MjModel and MjData would wait for a full garbage collection (measured: 40 MB per
        # 20 runs in one worker, bench/bench_memory.py). Twin.reset makes new obstacles whenever
        # it makes a new model, so these never go stale.
        self._model, self._data, self._instance = twin.model, twin.data, instance

    def _state(self) -> native_obstacles.ObstacleState:
        return native_obstacles.obstacle_state(self._model, self._data, self._instance)

    @property
    def position(self) -> tuple[float, float]:
        """Position (m, world)."""
        return self._state().position

    @property
    def velocity(self) -> tuple[float, float]:
        """Velocity (m/s, world); zero until active."""
        return self._state().velocity

    @property
    def active(self) -> bool:
        """Whether it has started moving."""
        return self._state().active

    @property
    def activated_at(self) -> float | None:
        """When it started moving (s), None before."""
        return self._state().activated_at


class Twin:
    """The physical world of one scenario.

    The state follows the paper's convention: ``[x, y, psi, u, v, r]`` with
    x, y (m) and psi (rad, counter-clockwise, not wrapped) in the world frame and
    u, v (m/s), r (rad/s) in the body frame.

    Inputs are held until changed: fin frequencies go through the fin model
    (MuJoCo actuators with a first-order thrust lag); a body force bypasses the
    fins and adds to whatever they produce; a current offset (a fault: a current
    step or gust) adds to the scenario's water current.
    """

    def __init__(self, scenario: Scenario, seed: int | None = None) -> None:
        self.scenario = scenario
        # physics.fluid = "plugin": the native plugins compute the fluid forces, move the obstacles
        # and watch contacts and divergence inside mj_step, so the physics runs in chunks.
        self.native = scenario.physics.fluid == "plugin"
        self._build(scenario.scenario.seed if seed is None else int(seed))
        self.reset(self._built_seed)

    def _build(self, seed: int) -> None:
        """Compile the world; in plugin mode the seed's random draws are plugin attributes."""
        self.world: World = build_world(self.scenario, seed=seed)
        self._built_seed = seed
        self.model = self.world.model
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._dof = tuple(int(m.joint(VEHICLE_PREFIX + j).dofadr[0]) for j in ("x", "y", "yaw"))
        self._qadr = tuple(int(m.joint(VEHICLE_PREFIX + j).qposadr[0]) for j in ("x", "y", "yaw"))
        self._fin_act = (
            m.actuator(VEHICLE_PREFIX + "fin_left").id,
            m.actuator(VEHICLE_PREFIX + "fin_right").id,
        )
        self._arm_act = {a: m.actuator(VEHICLE_PREFIX + a).id for a in ARM_ACTUATORS}
        self._arm_qadr = [int(m.joint(VEHICLE_PREFIX + j).qposadr[0]) for j in ARM_JOINTS]
        self._finger_qadr = [
            int(m.joint(VEHICLE_PREFIX + f).qposadr[0]) for f in ("finger_left", "finger_right")
        ]
        self._hull = m.body(VEHICLE_PREFIX + "hull").id
        kind = np.zeros(m.ngeom, dtype=np.int8)
        owner = np.full(m.ngeom, -1, dtype=np.int32)
        kind[m.body_rootid[m.geom_bodyid] == self._hull] = _VEHICLE
        for i, g in enumerate(self.world.wall_geom_ids):
            kind[g], owner[g] = _WALL, i
        for i, b in enumerate(self.world.obstacle_body_ids):
            sel = m.geom_bodyid == b
            kind[sel], owner[sel] = _OBSTACLE, i
        self._geom_kind, self._geom_owner = kind, owner

    # ----------------------------------------------------------------- set-up
    def reset(self, seed: int | None = None) -> None:
        """Back to the scenario's initial state; every random stream restarts from ``seed``
        (default: the scenario's seed)."""
        sc = self.scenario
        self.seed = sc.scenario.seed if seed is None else int(seed)
        if self.native and self.seed != self._built_seed:
            # The plugins hold the seed's draws as attributes: a new seed is a new model (and data).
            self._build(self.seed)
        mujoco.mj_resetData(self.model, self.data)
        d = self.data
        x, y, psi, u, v, r = sc.vehicle.initial_state
        ix, iy, iyaw = self._qadr
        d.qpos[ix], d.qpos[iy], d.qpos[iyaw] = x, y, psi
        c, s = math.cos(psi), math.sin(psi)
        dx, dy, dyaw = self._dof
        d.qvel[dx], d.qvel[dy], d.qvel[dyaw] = c * u - s * v, s * u + c * v, r
        self.disturbance = Disturbance(sc.disturbance, component_rng(self.seed, "disturbance"))
        self.current = Current(sc.current)
        self.fluid = FluidModel(sc.vehicle, self.world.split, self.current, self.disturbance)
        self.obstacles: list[MovingObstacle] | list[NativeObstacle]
        if self.native:
            w = self.world
            native_obstacles.reset_monitor(self.model, self.data, w.monitor_instance)
            self.obstacles = [NativeObstacle(self, i) for i in w.obstacle_instances]
            # Views into the plugins' states, read after every chunk and every metrics sample.
            self._diverged_flag = native_obstacles.monitor_divergence_view(
                self.model, self.data, w.monitor_instance
            )
            index = [native_obstacles.obstacle_state_index(self.model, i) for i in w.obstacle_instances]
            self._obstacle_index = np.array(index, dtype=np.intp).reshape(-1, 4)
        else:
            self.obstacles = [
                MovingObstacle(ob, component_rng(self.seed, f"obstacle/{sc.obstacle_name(i)}"))
                for i, ob in enumerate(sc.obstacles)
            ]
        self._f_u = 0.0
        self._f_r = 0.0
        self._active_pairs: set[tuple[int, int]] = set()
        self._last_touch: dict[tuple[int, int], float] = {}
        self._contact_counts = {"obstacles": 0, "walls": 0}
        self._contacts_per_obstacle = [0] * len(self.obstacles)
        # A view into data's bad-acceleration counter (mj_resetData zeroes it), read every step.
        self._bad_acc = self.data.warning[_BAD[2]]
        if not self.native:
            self._sync_obstacles()
            mujoco.mj_forward(self.model, self.data)
            return
        # The added-mass remainder of the first step uses the acceleration of this forward pass.
        # The Python reference computes it with no fluid force (its force is written at the first
        # step), so the plugin gets the same: a pass with the passive stage off (at rest the arm's
        # joint damping, the only other passive force, is zero), then one with it on, which places
        # the obstacles for t = 0 (their plugin's passive stage), keeping the first acceleration.
        m, d = self.model, self.data
        flags = m.opt.disableflags
        m.opt.disableflags = flags | _NO_PASSIVE
        mujoco.mj_forward(m, d)
        qacc, warm = d.qacc.copy(), d.qacc_warmstart.copy()
        m.opt.disableflags = flags
        mujoco.mj_forward(m, d)
        d.qacc[:], d.qacc_warmstart[:] = qacc, warm

    # ----------------------------------------------------------------- inputs
    def set_body_force(self, f_u: float, f_r: float) -> None:
        """Apply a body-frame surge force f_u (N) and yaw moment f_r (N m) directly,
        bypassing the fins; held until changed."""
        f_u, f_r = float(f_u), float(f_r)
        if not (math.isfinite(f_u) and math.isfinite(f_r)):
            raise ValueError(f"set_body_force: f_u = {f_u}, f_r = {f_r}: must be finite")
        self._f_u, self._f_r = f_u, f_r
        if self.native:
            native.set_body_force(self.model, self.data, self.world.fluid_instance, f_u, f_r)

    def set_current_offset(self, vx: float, vy: float) -> None:
        """Add (vx, vy) (m/s, world frame) to the scenario's water current from now on: a
        current step or gust fault. Held until changed, replacing any earlier offset; (0, 0)
        removes it (the physics is then bit-identical to a run without one); :meth:`reset`
        zeroes it.

        A step: the water's velocity changes at once, with no Froude-Krylov impulse (the
        offset adds to the current's velocity, not to its time derivative); the vehicle then
        follows through its damping and its added mass. Both fluid paths apply it the same way
        (twin.physics.fluid.Current.set_offset, twin.physics.native.set_current_offset).
        """
        vx, vy = float(vx), float(vy)
        if not (math.isfinite(vx) and math.isfinite(vy)):
            raise ValueError(f"set_current_offset: vx = {vx}, vy = {vy}: must be finite")
        # Twin.current is the truth in both modes; in python mode it is what FluidModel uses.
        self.current.set_offset(vx, vy)
        if self.native:
            native.set_current_offset(self.model, self.data, self.world.fluid_instance, vx, vy)

    def set_fin_frequencies(self, left_hz: float, right_hz: float) -> None:
        """Command the left and right ribbon-fin frequencies (Hz), clipped to +-fin_max_hz;
        held until changed. Thrust builds up with the fin model's first-order lag."""
        left_hz, right_hz = float(left_hz), float(right_hz)
        if not (math.isfinite(left_hz) and math.isfinite(right_hz)):
            raise ValueError(f"set_fin_frequencies: left = {left_hz}, right = {right_hz}: must be finite")
        lim = self.world.fins.max_hz
        self.data.ctrl[self._fin_act[0]] = min(max(left_hz, -lim), lim)
        self.data.ctrl[self._fin_act[1]] = min(max(right_hz, -lim), lim)

    def set_arm_targets(self, **targets: float) -> None:
        """Position targets of the manipulator: shoulder_yaw, shoulder_pitch, elbow,
        wrist_roll (rad) and gripper (finger opening, m). Zero is the stowed pose.
        Values are clipped to the joint ranges."""
        for name, value in targets.items():
            if name not in self._arm_act:
                raise ValueError(
                    f"set_arm_targets: unknown joint {name!r}; allowed: {', '.join(self._arm_act)}"
                )
            act = self._arm_act[name]
            lo, hi = self.model.actuator_ctrlrange[act]
            self.data.ctrl[act] = min(max(float(value), lo), hi)

    # ---------------------------------------------------------------- stepping
    def advance(self, seconds: float) -> None:
        """Integrate the physics for ``seconds`` (s), rounded to whole time steps.

        Raises:
            PhysicsDiverged: see :meth:`step`.
        """
        if not (seconds >= 0.0 and math.isfinite(seconds)):
            raise ValueError(f"advance: seconds = {seconds}: must be finite and >= 0")
        self.advance_steps(round(seconds / self.model.opt.timestep))

    def advance_steps(self, n: int) -> None:
        """Integrate ``n`` physics steps: in plugin mode one ``mj_step(nstep=n)`` call, nothing in
        Python per step; in python mode ``n`` calls of :meth:`step`.

        Raises:
            PhysicsDiverged: see :meth:`step`. In plugin mode it is raised after the chunk, with
                the time of the first step that went wrong.
        """
        if n <= 0:
            return
        if not self.native:
            for _ in range(n):
                self.step()
            return
        t0 = self.data.time
        mujoco.mj_step(self.model, self.data, nstep=n)
        if self._bad_acc.number or self._diverged_flag[0]:
            raise self._native_divergence(t0)

    def step(self) -> None:
        """One physics step: fluid forces are applied, MuJoCo steps, obstacles move on.

        Raises:
            PhysicsDiverged: MuJoCo found a NaN, infinite or huge (> 1e10) acceleration and
                reset its data (time back to 0), or the vehicle's velocity left the DIVERGED_*
                bounds. The twin is then unusable until :meth:`reset`: a further step raises
                again or runs on from MuJoCo's reset state.
        """
        if self.native:
            self.advance_steps(1)
            return
        d = self.data
        qpos, qvel, qacc, qfrc = d.qpos, d.qvel, d.qacc, d.qfrc_applied
        dx, dy, dyaw = self._dof
        t = d.time
        fx, fy, mz = self.fluid.world_force(
            t,
            qpos[self._qadr[2]],
            qvel[dx],
            qvel[dy],
            qvel[dyaw],
            qacc[dx],  # the previous step's acceleration drives the added-mass remainder
            qacc[dy],
            self._f_u,
            self._f_r,
        )
        qfrc[dx], qfrc[dy], qfrc[dyaw] = fx, fy, mz
        mujoco.mj_step(self.model, d)
        # Cheap (~1 us): MuJoCo's bad-acceleration counter (a NaN or huge acceleration comes before
        # any bad velocity or position; then MuJoCo has reset the data) and the vehicle's
        # velocity (a NaN anywhere in the tree reaches it through the mass matrix). The position
        # is not checked: it integrates the checked velocity.
        xd, yd, r = qvel[dx], qvel[dy], qvel[dyaw]
        if self._bad_acc.number or not (
            xd * xd + yd * yd <= _SPEED_SQ and -DIVERGED_YAW_RATE_RAD_S <= r <= DIVERGED_YAW_RATE_RAD_S
        ):
            raise self._divergence(t)
        if d.ncon or self._active_pairs:
            self._count_contacts()
        if self.obstacles:
            # Positions for the new time: what obstacle_states() reports and the next step uses.
            self._sync_obstacles()

    def _divergence(self, t_before: float) -> PhysicsDiverged:
        """What went wrong in the step that started at ``t_before`` (s)."""
        d, m = self.data, self.model
        bad = [i for i in _BAD if d.warning[i].number]
        if bad:  # MuJoCo reset the data: its warning says why
            dof = int(d.warning[bad[-1]].lastinfo)
            text = mujoco.mju_warningText(bad[-1], dof)
            if _MESSAGES and _MESSAGES[-1].startswith(text):  # the same, with "Time = ..."
                text = _MESSAGES[-1]
            if 0 <= dof < m.nv:
                text += f" (DOF {dof} is joint {m.joint(int(m.dof_jntid[dof])).name})"
            return PhysicsDiverged(t_before, "MuJoCo: " + " ".join(text.split()))
        x, y, psi, u, v, r = self.truth()
        return _velocity_divergence(float(d.time), math.hypot(u, v), r, x, y)

    def _monitor(self) -> native_obstacles.MonitorState:
        return native_obstacles.monitor_state(self.model, self.data, self.world.monitor_instance)

    def _native_divergence(self, t_chunk: float) -> PhysicsDiverged:
        """The divergence of a chunk that started at ``t_chunk`` (s): MuJoCo's warning (its
        message has the time of the step that failed) or the monitor's velocity record."""
        mon = self._monitor()
        rec = mon.divergence  # the first event of the chunk when set: it survives MuJoCo's reset
        if rec is not None:
            return _velocity_divergence(rec.time_s, rec.speed_mps, rec.yaw_rate_rad_s, rec.x_m, rec.y_m)
        # The monitor keeps the start time of the step MuJoCo reset the data in.
        return self._divergence(mon.mujoco_reset_s if mon.mujoco_reset_s is not None else t_chunk)

    def _sync_obstacles(self) -> None:
        d = self.data
        x, y = d.qpos[self._qadr[0]], d.qpos[self._qadr[1]]
        t = d.time
        for ob, mid in zip(self.obstacles, self.world.obstacle_mocap_ids, strict=True):
            px, py = ob.update(t, x, y)
            d.mocap_pos[mid, 0] = px
            d.mocap_pos[mid, 1] = py

    def _count_contacts(self) -> None:
        """Count contact *episodes*: a vehicle-obstacle or vehicle-wall pair that touches
        now and has not touched for CONTACT_GAP_S."""
        d = self.data
        kind, owner = self._geom_kind, self._geom_owner
        now: set[tuple[int, int]] = set()
        for g1, g2 in d.contact.geom[: d.ncon]:
            k1, k2 = kind[g1], kind[g2]
            if k1 == _VEHICLE and k2 in (_WALL, _OBSTACLE):
                now.add((int(k2), int(owner[g2])))
            elif k2 == _VEHICLE and k1 in (_WALL, _OBSTACLE):
                now.add((int(k1), int(owner[g1])))
        t = float(d.time)
        for pair in now - self._active_pairs:
            last = self._last_touch.get(pair)
            if last is not None and t - last <= CONTACT_GAP_S:
                continue  # the same episode, resumed after chatter
            k, i = pair
            if k == _OBSTACLE:
                self._contact_counts["obstacles"] += 1
                self._contacts_per_obstacle[i] += 1
            else:
                self._contact_counts["walls"] += 1
        for pair in now:
            self._last_touch[pair] = t
        self._active_pairs = now

    # ---------------------------------------------------------------- readouts
    @property
    def time(self) -> float:
        """Simulated time (s)."""
        return float(self.data.time)

    @property
    def current_offset(self) -> tuple[float, float]:
        """The current offset (vx m/s, vy m/s), world frame, of :meth:`set_current_offset`;
        (0.0, 0.0) after :meth:`reset`."""
        return self.current.offset  # reset makes a new Current; mj_resetData zeroes the plugin's

    def truth(self) -> np.ndarray:
        """True state [x m, y m, psi rad, u m/s, v m/s, r rad/s] (paper's convention)."""
        d = self.data
        ix, iy, iyaw = self._qadr
        dx, dy, dyaw = self._dof
        psi = float(d.qpos[iyaw])
        c, s = math.cos(psi), math.sin(psi)
        xd, yd = float(d.qvel[dx]), float(d.qvel[dy])
        return np.array([d.qpos[ix], d.qpos[iy], psi, c * xd + s * yd, -s * xd + c * yd, d.qvel[dyaw]])

    def fin_thrusts(self) -> tuple[float, float]:
        """Current thrust of the left and right fin (N), after the build-up lag."""
        f = self.data.actuator_force
        return float(f[self._fin_act[0]]), float(f[self._fin_act[1]])

    def arm_positions(self) -> np.ndarray:
        """Measured manipulator positions [shoulder_yaw, shoulder_pitch, elbow, wrist_roll rad,
        gripper m]; the gripper is the finger opening its servo controls (the mean of the two
        fingers' slides). Zero is the stowed pose."""
        q = self.data.qpos
        fl, fr = self._finger_qadr
        return np.array([*q[self._arm_qadr], 0.5 * (q[fl] + q[fr])])

    def obstacle_states(self) -> np.ndarray:
        """True obstacle states, one row each: [x m, y m, vx m/s, vy m/s] (world frame)."""
        if self.native:  # one gather from the plugins' states
            return self.data.plugin_state[self._obstacle_index]
        return np.array([[*ob.position, *ob.velocity] for ob in self.obstacles]).reshape(-1, 4)

    @property
    def contact_counts(self) -> dict[str, int]:
        """Contact episodes so far: {"obstacles": n, "walls": n}."""
        if self.native:
            return dict(self._monitor().counts)
        return dict(self._contact_counts)

    @property
    def contacts_per_obstacle(self) -> list[int]:
        """Contact episodes with each obstacle so far."""
        if self.native:
            return list(
                native_obstacles.monitor_state(
                    self.model, self.data, self.world.monitor_instance
                ).per_obstacle
            )
        return list(self._contacts_per_obstacle)

    def disturbance_now(self) -> tuple[float, float, float]:
        """The true tau_d at the current time (N, N, N m), body frame."""
        return self.disturbance(self.time)

    def in_contact(self) -> bool:
        """Whether the vehicle touches an obstacle or a wall right now."""
        if self.native:
            return native_obstacles.monitor_state(
                self.model, self.data, self.world.monitor_instance
            ).in_contact
        return bool(self._active_pairs)

    def mujoco_warnings(self) -> dict[str, int]:
        """MuJoCo's warning counters that are non-zero, by name."""
        return mujoco_warnings(self.data)


def mujoco_warnings(data: mujoco.MjData) -> dict[str, int]:
    """The non-zero warning counters of any MjData, by name."""
    out = {}
    for name, member in mujoco.mjtWarning.__members__.items():
        idx = int(member)
        if idx < len(data.warning) and data.warning[idx].number:
            out[name] = int(data.warning[idx].number)
    return out
