"""The ubvms.obstacle and ubvms.monitor plugins (twin/physics/native/obstacles.cc) against the Python
reference they replace: twin/physics/obstacles.py MovingObstacle and Twin.step's contact episodes and
divergence check (python mode), on the real scenario worlds, stepped by real MuJoCo.

The plugin worlds are composed here as twin/physics/world.py composes a scenario's world (the same
private helpers, in the same order) with the plugins added before compiling;
test_builder_matches_build_world checks that the result is build_world's model.
"""

from __future__ import annotations

import ctypes
import dataclasses
import math
from pathlib import Path

import mujoco
import numpy as np
import pytest

from twin.physics import native
from twin.physics import world as W
from twin.physics.fluid import Current, Disturbance, FluidModel
from twin.physics.native import obstacles as NO
from twin.physics.obstacles import MovingObstacle
from twin.physics.sim import CONTACT_GAP_S, DIVERGED_SPEED_MPS, DIVERGED_YAW_RATE_RAD_S, PhysicsDiverged, Twin
from twin.rng import component_rng
from twin.scenario import Scenario, load_scenario

ROOT = Path(__file__).resolve().parent.parent
SCENARIO = ROOT / "scenarios" / "paper_curve_2obs.toml"


@pytest.fixture(scope="module")
def library() -> Path:
    return native.load()


# ------------------------------------------------------------------------------- harness


def _python_mode(sc: Scenario) -> Scenario:
    """The scenario with Python computing fluid forces and obstacle motion (the reference)."""
    if "fluid" in {f.name for f in dataclasses.fields(sc.physics)}:
        sc = dataclasses.replace(sc, physics=dataclasses.replace(sc.physics, fluid="python"))
    return sc


def _scenario(integrator: str = "euler", initial_state=None, obstacles=None) -> Scenario:
    sc = _python_mode(load_scenario(SCENARIO))
    sc = dataclasses.replace(sc, physics=dataclasses.replace(sc.physics, integrator=integrator))
    if initial_state is not None:
        sc = dataclasses.replace(
            sc, vehicle=dataclasses.replace(sc.vehicle, initial_state=tuple(initial_state))
        )
    if obstacles is not None:
        sc = dataclasses.replace(sc, obstacles=tuple(obstacles))
    return sc


def _bodies(sc: Scenario) -> list[str]:
    return [W.OBSTACLE_PREFIX + sc.obstacle_name(i) for i in range(len(sc.obstacles))]


def _spec(sc: Scenario) -> mujoco.MjSpec:
    """twin/physics/world.py build_world's composition, up to compile."""
    spec = mujoco.MjSpec.from_file(str(W.POOL_XML))
    spec.option.timestep = sc.physics.timestep_s
    spec.option.integrator = W.INTEGRATORS[sc.physics.integrator]
    W._resize_pool(spec, sc)
    vehicle = mujoco.MjSpec.from_file(str(W.VEHICLE_XML))
    frame = spec.worldbody.add_frame(pos=[0.0, 0.0, sc.pool.depth_m / 2])
    spec.attach(vehicle, frame=frame, prefix=W.VEHICLE_PREFIX)
    W._set_fins(spec, sc)
    W._add_obstacles(spec, sc)
    return spec


def _compile(spec: mujoco.MjSpec, sc: Scenario) -> mujoco.MjModel:
    """Compile and set the added-mass armatures, as build_world."""
    model = spec.compile()
    split = W._added_mass(model, sc)
    for j, a in (("x", split.a_iso), ("y", split.a_iso), ("yaw", split.a66)):
        model.dof_armature[model.joint(W.VEHICLE_PREFIX + j).dofadr[0]] = a
    return model


class PluginWorld:
    """A scenario's world with one ubvms.obstacle per obstacle and the ubvms.monitor, the
    obstacles' draws made for ``seed`` as Twin.reset(seed) makes them."""

    def __init__(self, sc: Scenario, seed: int, duration_s: float | None = None, **monitor) -> None:
        spec = _spec(sc)
        self.bodies = _bodies(sc)
        duration = sc.scenario.duration_s if duration_s is None else duration_s
        for i, ob in enumerate(sc.obstacles):
            rng = component_rng(seed, f"obstacle/{sc.obstacle_name(i)}")
            NO.add_obstacle_plugin(
                spec, self.bodies[i], NO.obstacle_config(ob, rng, duration, self.bodies[i])
            )
        NO.add_monitor_plugin(spec, NO.monitor_config(W.WALL_NAMES, self.bodies, **monitor))
        self.sc, self.seed = sc, seed
        self.model = _compile(spec, sc)
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.obstacles = [NO.instance_id(m, b, NO.OBSTACLE_PLUGIN) for b in self.bodies]
        self.monitor = NO.instance_id(m, "ubvms/monitor", NO.MONITOR_PLUGIN)
        self.mocap = [int(m.body(b).mocapid[0]) for b in self.bodies]
        self.dof = [int(m.joint(W.VEHICLE_PREFIX + j).dofadr[0]) for j in ("x", "y", "yaw")]
        self.qadr = [int(m.joint(W.VEHICLE_PREFIX + j).qposadr[0]) for j in ("x", "y", "yaw")]
        self.fluid = FluidModel(
            sc.vehicle,
            W._added_mass(m, sc),
            Current(sc.current),
            Disturbance(sc.disturbance, component_rng(seed, "disturbance")),
        )

    def reset_like(self, tw: Twin) -> None:
        """mj_resetData, the twin's initial qpos and qvel, mj_forward (Twin.reset)."""
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:] = tw.data.qpos
        self.data.qvel[:] = tw.data.qvel
        mujoco.mj_forward(self.model, self.data)

    def step(self, f_u: float, f_r: float) -> None:
        """Twin.step's fluid forces, then mj_step: the obstacles and the counts are the plugins'."""
        d = self.data
        dx, dy, dyaw = self.dof
        fx, fy, mz = self.fluid.world_force(
            d.time,
            d.qpos[self.qadr[2]],
            d.qvel[dx],
            d.qvel[dy],
            d.qvel[dyaw],
            d.qacc[dx],
            d.qacc[dy],
            f_u,
            f_r,
        )
        d.qfrc_applied[dx], d.qfrc_applied[dy], d.qfrc_applied[dyaw] = fx, fy, mz
        mujoco.mj_step(self.model, d)

    def obstacle(self, i: int) -> NO.ObstacleState:
        return NO.obstacle_state(self.model, self.data, self.obstacles[i])

    def monitor_state(self) -> NO.MonitorState:
        return NO.monitor_state(self.model, self.data, self.monitor)


def _compare_step(pw: PluginWorld, tw: Twin, worst: list[float]) -> None:
    """After one step of both: the same physics, obstacles and contact episodes."""
    d, r = pw.data, tw.data
    assert d.time == r.time
    np.testing.assert_array_equal(d.qpos, r.qpos)  # identical obstacles => identical physics
    for i, ob in enumerate(tw.obstacles):
        st = pw.obstacle(i)
        mp = d.mocap_pos[pw.mocap[i], :2]
        diff = max(abs(mp[0] - ob.position[0]), abs(mp[1] - ob.position[1]))
        worst[0] = max(worst[0], diff)
        assert diff <= 1e-12, (d.time, i, tuple(mp), ob.position)
        assert st.position == (mp[0], mp[1])
        assert st.velocity == ob.velocity
        assert st.active == ob.active
        assert st.activated_at == ob.activated_at
    ms = pw.monitor_state()
    assert ms.counts == dict(tw.contact_counts), d.time
    assert ms.per_obstacle == list(tw.contacts_per_obstacle)
    assert ms.in_contact == tw.in_contact()
    assert ms.divergence is None and ms.mujoco_reset_s is None


# With 35 N of surge from this heading the vehicle (turned left by the disturbance) activates
# both obstacles, hits "upper" at 13.7 s and the north wall at 25 s, where it chatters (touches
# broken for < CONTACT_GAP_S: one episode).
_HEADING = 0.25
_SURGE_N = 35.0


def _run_against_twin(sc: Scenario, seconds: float, f_u: float, f_r: float, seed: int = 0) -> dict:
    tw = Twin(sc)
    tw.reset(seed)
    pw = PluginWorld(sc, seed)
    pw.reset_like(tw)
    tw.set_body_force(f_u, f_r)
    worst = [0.0]
    _compare_step(pw, tw, worst)  # after the reset
    was = tw.in_contact()
    switches = 0  # contact made or broken
    for _ in range(round(seconds / sc.physics.timestep_s)):
        tw.step()
        pw.step(f_u, f_r)
        _compare_step(pw, tw, worst)
        switches += tw.in_contact() != was
        was = tw.in_contact()
    return {
        "worst": worst[0],
        "counts": dict(tw.contact_counts),
        "per_obstacle": list(tw.contacts_per_obstacle),
        "activated": [ob.activated_at for ob in tw.obstacles],
        "segments": [NO.obstacle_segment(pw.model, pw.data, i) for i in pw.obstacles],
        "switches": switches,
    }


# ------------------------------------------------------------------------------- tests


def test_builder_matches_build_world(library):
    sc = _scenario()
    ref = W.build_world(sc).model
    ours = _compile(_spec(sc), sc)
    for size in ("nq", "nv", "nbody", "ngeom", "nmocap", "njnt", "nu", "nsite"):
        assert getattr(ours, size) == getattr(ref, size), size
    for arr in ("body_pos", "geom_size", "geom_pos", "dof_armature", "actuator_gainprm", "body_mass"):
        np.testing.assert_array_equal(getattr(ours, arr), getattr(ref, arr), err_msg=arr)
    assert ours.opt.timestep == ref.opt.timestep and ours.opt.integrator == ref.opt.integrator
    pw = PluginWorld(sc, 0)  # plugins add instances only: same ids, same arrays
    assert (pw.model.nbody, pw.model.ngeom, pw.model.nq) == (ref.nbody, ref.ngeom, ref.nq)
    np.testing.assert_array_equal(pw.model.body_pos, ref.body_pos)
    assert pw.model.nplugin == len(sc.obstacles) + 1


def test_activation_distance_is_pythons_hypot(library):
    """glibc's hypot differs from Python's math.hypot in the last bit for ~0.6 % of inputs: the
    plugin's port is Python's, bit for bit."""
    fn = ctypes.CDLL(str(library)).ubvms_py_hypot
    fn.restype, fn.argtypes = ctypes.c_double, [ctypes.c_double, ctypes.c_double]
    rng = np.random.default_rng(7)
    for scale in (1e-300, 1e-3, 3.0, 1e4, 1e300):
        a = rng.uniform(-scale, scale, 20000)
        b = a * rng.choice([1.0, 0.3, 1e-5, 1e-20], a.size) * rng.uniform(-1, 1, a.size)
        for x, y in zip(a.tolist(), b.tolist(), strict=True):
            assert fn(x, y) == math.hypot(x, y), (x, y)
    for x, y in ((0.0, 0.0), (-0.0, 3.0), (3.0, 4.0), (5e-324, 5e-324), (1e-310, 3e-310), (1.7e308, 1.7e308)):
        assert fn(x, y) == math.hypot(x, y), (x, y)
    assert fn(math.inf, math.nan) == math.inf and math.isnan(fn(math.nan, 1.0))


def test_draws_consume_the_generator_like_moving_obstacle():
    sc = _scenario()
    cfg = dataclasses.replace(sc.obstacles[0], activation_distance_m=math.inf)
    duration = 20.0
    draws = NO.draw_velocities(cfg, component_rng(3, "x"), duration)
    ref_rng = component_rng(3, "x")
    ob = MovingObstacle(cfg, ref_rng)  # active at 0: the activation draw
    seen = [ob.velocity]
    for k in range(1, len(draws)):
        ob.update(k * cfg.noise_interval_s, 0.0, 0.0)
        seen.append(ob.velocity)
    assert draws == seen
    assert len(draws) == 1 + math.ceil(duration / cfg.noise_interval_s) + NO.EXTRA_DRAWS
    ours = component_rng(3, "x")
    NO.draw_velocities(cfg, ours, duration)
    assert ours.bit_generator.state == ref_rng.bit_generator.state  # consumed the same
    still = dataclasses.replace(cfg, noise_std_mps=0.0)
    g = component_rng(3, "x")
    before = g.bit_generator.state
    assert NO.draw_velocities(still, g, duration) == [MovingObstacle(still, component_rng(3, "x")).velocity]
    assert g.bit_generator.state == before  # no noise: nothing drawn, as MovingObstacle


@pytest.mark.slow
@pytest.mark.parametrize(("integrator", "seconds"), [("euler", 30.0), ("rk4", 30.0)])
def test_run_with_contacts_matches_python(library, integrator, seconds):
    """Driven past both obstacles (activation, noise), into one and then into a wall:
    after every step the plugin-moved mocap positions, the obstacles' states and the contact
    episodes are those of the Python path, and the physics stays bit-identical."""
    sc = _scenario(integrator, initial_state=(0.0, 0.0, _HEADING, 0.0, 0.0, 0.0))
    out = _run_against_twin(sc, seconds, f_u=_SURGE_N, f_r=0.0)
    assert out["worst"] == 0.0  # 1e-12 is asserted per step; it is in fact exact
    assert all(t is not None for t in out["activated"]), out
    assert out["per_obstacle"][0] >= 1 and out["counts"]["walls"] >= 1, out
    assert out["switches"] > 2 * (out["counts"]["obstacles"] + out["counts"]["walls"]), out  # chatter
    assert min(out["segments"]) >= 3, out  # the noise was redrawn several times


def test_variants_match_moving_obstacle(library):
    """Infinite activation (active at t = 0), no noise, a short interval, one that never
    activates: positions after every step equal MovingObstacle.update(d.time, qpos x, qpos y)."""
    base = _scenario().obstacles[0]
    obstacles = [
        dataclasses.replace(base, name="inf", position_m=(2.0, 2.0), activation_distance_m=math.inf),
        dataclasses.replace(
            base, name="still", position_m=(4.0, -1.0), noise_std_mps=0.0, activation_distance_m=2.5
        ),
        dataclasses.replace(
            base,
            name="fast",
            position_m=(1.0, 2.5),
            noise_interval_s=0.07,
            noise_std_mps=0.3,
            velocity_mps=(0.4, -0.2),
        ),
        dataclasses.replace(base, name="far", position_m=(8.0, 6.0), activation_distance_m=1.0),
    ]
    sc = _scenario(obstacles=obstacles)
    seed = 11
    pw = PluginWorld(sc, seed, duration_s=20.0)
    m, d = pw.model, pw.data
    ref = [
        MovingObstacle(ob, component_rng(seed, f"obstacle/{sc.obstacle_name(i)}"))
        for i, ob in enumerate(obstacles)
    ]
    mujoco.mj_resetData(m, d)
    mujoco.mj_forward(m, d)
    ix, iy = pw.qadr[0], pw.qadr[1]
    for ob in ref:
        ob.update(d.time, d.qpos[ix], d.qpos[iy])
    dx, dyaw = pw.dof[0], pw.dof[2]
    d.qfrc_applied[dx], d.qfrc_applied[dyaw] = 30.0, 0.4  # a curve through the pool
    for _ in range(8000):
        mujoco.mj_step(m, d)
        for i, ob in enumerate(ref):
            px, py = ob.update(d.time, d.qpos[ix], d.qpos[iy])
            st = pw.obstacle(i)
            assert (d.mocap_pos[pw.mocap[i], 0], d.mocap_pos[pw.mocap[i], 1]) == (px, py), (d.time, i)
            assert (st.velocity, st.active, st.activated_at) == (ob.velocity, ob.active, ob.activated_at)
    assert [ob.active for ob in ref] == [True, True, True, False]
    assert ref[0].activated_at == 0.0 and ref[1].activated_at > 0.0


def test_reset_places_the_obstacles_like_twin_reset(library):
    """mj_resetData + mj_forward is Twin.reset: a vehicle starting within the activation distance
    activates the obstacle at t = 0 (draw consumed), a repeated mj_forward changes nothing."""
    sc = _scenario(initial_state=(4.0, 0.5, 0.0, 0.0, 0.0, 0.0))  # 2.0 m from "lower"
    tw = Twin(sc)
    pw = PluginWorld(sc, sc.scenario.seed)
    pw.reset_like(tw)
    lower = tw.obstacles[1]
    assert lower.active and lower.activated_at == 0.0
    for _ in range(2):
        for i, ob in enumerate(tw.obstacles):
            st = pw.obstacle(i)
            assert (st.position, st.velocity, st.active, st.activated_at) == (
                ob.position,
                ob.velocity,
                ob.active,
                ob.activated_at,
            )
            assert tuple(pw.data.mocap_pos[pw.mocap[i], :2]) == ob.position
        mujoco.mj_forward(pw.model, pw.data)
    # Moving the vehicle before the first step and mj_forward again: placed again from rest.
    pw.data.qpos[pw.qadr[0]] = -2.0
    mujoco.mj_forward(pw.model, pw.data)
    assert not pw.obstacle(1).active


def test_outlasting_the_draws_holds_the_last(library):
    base = dataclasses.replace(
        _scenario().obstacles[0], activation_distance_m=math.inf, noise_interval_s=0.5, noise_std_mps=0.1
    )
    sc = _scenario(obstacles=[base])
    pw = PluginWorld(sc, 5, duration_s=1.0)  # 1 + 2 + 2 draws
    draws = NO.draw_velocities(base, component_rng(5, f"obstacle/{sc.obstacle_name(0)}"), 1.0)
    m, d = pw.model, pw.data
    mujoco.mj_forward(m, d)
    mujoco.mj_step(m, d, nstep=round(4.0 / m.opt.timestep))  # 8 intervals
    st = pw.obstacle(0)
    assert st.velocity == draws[-1]
    assert NO.obstacle_segment(m, d, pw.obstacles[0]) >= 7 > len(draws)  # 4 s = 8 intervals, to rounding


def test_nstep_equals_single_steps(library):
    """mj_step(nstep=N) in chunks gives bit for bit the state of N single steps, contacts,
    obstacles and monitor included (nothing in Python per step)."""
    sc = _scenario(initial_state=(0.0, 0.0, _HEADING, 0.0, 0.0, 0.0))
    pw = PluginWorld(sc, 0)
    m = pw.model
    a, b = pw.data, mujoco.MjData(m)
    for d in (a, b):
        mujoco.mj_resetData(m, d)
        d.qpos[pw.qadr[2]] = _HEADING
        mujoco.mj_forward(m, d)
        d.qfrc_applied[pw.dof[0]] = _SURGE_N * math.cos(_HEADING)
        d.qfrc_applied[pw.dof[1]] = _SURGE_N * math.sin(_HEADING)
    n = 0
    for chunk in (1, 7, 250, 1000, 3742, 5000):
        mujoco.mj_step(m, a, nstep=chunk)
        for _ in range(chunk):
            mujoco.mj_step(m, b)
        n += chunk
        np.testing.assert_array_equal(a.plugin_state, b.plugin_state)
        np.testing.assert_array_equal(a.mocap_pos, b.mocap_pos)
        np.testing.assert_array_equal(a.qpos, b.qpos)
        assert a.time == b.time
    ms = NO.monitor_state(m, a, pw.monitor)
    assert ms.counts["obstacles"] + ms.counts["walls"] >= 1, ms  # it did make contacts
    assert all(pw.obstacle(i).active for i in range(2))


def _python_divergence(sc: Scenario, f_u: float, f_r: float) -> tuple[PhysicsDiverged, Twin]:
    tw = Twin(sc)
    tw.set_body_force(f_u, f_r)
    with pytest.raises(PhysicsDiverged) as exc:
        for _ in range(100000):
            tw.step()
    return exc.value, tw


@pytest.mark.parametrize(("f_u", "f_r"), [(5.0e4, 0.0), (0.0, 4.0e3)])
def test_divergence_recorded_like_twin_step(library, f_u, f_r):
    """Speed (f_u) and yaw rate (f_r) bounds: the first step out of bounds, the time after it,
    the values, as Twin.step reports; in one chunk the record stays the first one."""
    sc = _scenario()
    exc, tw = _python_divergence(sc, f_u, f_r)
    steps = round(exc.time_s / sc.physics.timestep_s)
    assert steps > 5  # it took a few steps, not the first
    for chunked in (False, True):
        pw = PluginWorld(sc, sc.scenario.seed)
        pw.reset_like(Twin(sc))
        if chunked:  # constant forces as the fluid's at t = 0 would not be the same run: step in Python
            for _ in range(steps - 3):
                pw.step(f_u, f_r)
            # then one chunk well past the divergence with the last forces held
            mujoco.mj_step(pw.model, pw.data, nstep=500)
        else:
            for _ in range(steps + 20):
                pw.step(f_u, f_r)
        rec = pw.monitor_state().divergence
        assert rec is not None
        if not chunked:
            assert rec.time_s == exc.time_s
            x, y, psi, u, v, r = tw.truth()
            assert (rec.x_m, rec.y_m, rec.yaw_rate_rad_s) == (x, y, r)
            assert rec.speed_mps == pytest.approx(math.hypot(u, v), rel=1e-12)
            assert (
                f"{rec.speed_mps:.4g} m/s" in exc.reason and f"{rec.yaw_rate_rad_s:.4g} rad/s" in exc.reason
            )
        else:
            assert steps - 3 < round(rec.time_s / sc.physics.timestep_s) <= steps + 500
        assert rec.speed_mps > DIVERGED_SPEED_MPS or abs(rec.yaw_rate_rad_s) > DIVERGED_YAW_RATE_RAD_S
        # A later MuJoCo reset (NaN) keeps the first record and the kind.
        pw.data.qfrc_applied[pw.dof[0]] = math.nan
        mujoco.mj_step(pw.model, pw.data, nstep=3)
        assert pw.monitor_state().divergence == rec and pw.monitor_state().mujoco_reset_s is None


def test_no_divergence_on_a_normal_run(library):
    sc = _scenario()
    pw = PluginWorld(sc, 0)
    pw.reset_like(Twin(sc))
    pw.data.ctrl[pw.model.actuator(W.VEHICLE_PREFIX + "fin_left").id] = 1.0
    for _ in range(3000):
        pw.step(0.0, 0.0)
    ms = pw.monitor_state()
    assert ms.divergence is None and ms.mujoco_reset_s is None
    assert pw.data.qpos[pw.qadr[0]] > 0.05  # it did move


def _into_the_wall() -> tuple[Scenario, Twin, PluginWorld]:
    """Obstacles moving from t = 0, the vehicle pushed into the east wall for 2 s."""
    obstacles = [dataclasses.replace(o, activation_distance_m=math.inf) for o in _scenario().obstacles]
    sc = _scenario(initial_state=(10.0, 0.0, 0.0, 0.3, 0.0, 0.0), obstacles=obstacles)
    tw = Twin(sc)
    pw = PluginWorld(sc, sc.scenario.seed)
    pw.reset_like(tw)
    tw.set_body_force(20.0, 0.0)
    for _ in range(1000):
        tw.step()
        pw.step(20.0, 0.0)
    assert pw.monitor_state().counts == dict(tw.contact_counts)
    assert tw.contact_counts["walls"] >= 1
    return sc, tw, pw


def test_mujoco_reset_keeps_the_state_from_before(library):
    """A huge force: MuJoCo finds a bad acceleration, resets the data (time 0) and steps on. The
    monitor keeps the counts and reports the failing step's start time (Twin.step's
    PhysicsDiverged time); the obstacles hold their positions from before, as Python's do after
    the raise. (A NaN force does not reach qacc here, see the next test.)"""
    sc, tw, pw = _into_the_wall()
    arm = int(pw.model.joint(W.VEHICLE_PREFIX + W.ARM_JOINTS[0]).dofadr[0])
    before = [pw.obstacle(i) for i in range(2)]
    counts = pw.monitor_state().counts
    tw.data.qfrc_applied[arm] = 1e25
    with pytest.raises(PhysicsDiverged, match="MuJoCo") as exc:
        tw.step()
    pw.data.qfrc_applied[arm] = 1e25
    pw.step(20.0, 0.0)
    assert pw.data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number == 1
    assert pw.data.time < 0.01  # MuJoCo reset the data
    ms = pw.monitor_state()
    assert ms.mujoco_reset_s == exc.value.time_s
    assert ms.divergence is None and ms.counts == counts == dict(tw.contact_counts)
    mujoco.mj_step(pw.model, pw.data, nstep=50)  # and on from the reset state
    assert pw.monitor_state().counts == counts
    for i in range(2):
        assert pw.obstacle(i) == before[i]
        assert tuple(pw.data.mocap_pos[pw.mocap[i], :2]) == before[i].position
        assert before[i].position == tw.obstacles[i].position
    mujoco.mj_resetData(pw.model, pw.data)  # a reset clears it all
    ms = pw.monitor_state()
    assert ms.counts == {"obstacles": 0, "walls": 0} and ms.mujoco_reset_s is None
    assert pw.obstacle(0).position == tuple(sc.obstacles[0].position_m)


def test_nan_velocity_is_a_divergence(library):
    """A NaN force on an arm joint makes the velocities NaN without a bad-acceleration warning:
    Twin.step's bound check catches it (NaN is a violation), so does the monitor, at the same
    time; the next step's MuJoCo reset (bad qpos) keeps that record and the counts."""
    _, tw, pw = _into_the_wall()
    arm = int(pw.model.joint(W.VEHICLE_PREFIX + W.ARM_JOINTS[0]).dofadr[0])
    counts = pw.monitor_state().counts
    tw.data.qfrc_applied[arm] = math.nan
    with pytest.raises(PhysicsDiverged, match="velocity left the bounds") as exc:
        tw.step()
    pw.data.qfrc_applied[arm] = math.nan
    pw.step(20.0, 0.0)
    rec = pw.monitor_state().divergence
    assert rec is not None and rec.time_s == exc.value.time_s and math.isnan(rec.speed_mps)
    mujoco.mj_step(pw.model, pw.data, nstep=20)
    assert pw.data.warning[mujoco.mjtWarning.mjWARN_BADQPOS].number >= 1  # NaN qpos: reset
    ms = pw.monitor_state()
    assert ms.divergence.time_s == rec.time_s and ms.counts == counts and ms.mujoco_reset_s is None


def test_contact_gap_merges_chatter(library):
    """The episode logic's gap on its own: with gap 0 every re-touch is a new episode, with the
    twin's gap the same run counts no more, and in_contact follows the contacts."""
    sc = _scenario(initial_state=(10.0, 0.0, 0.0, 0.5, 0.0, 0.0))
    counts = {}
    for gap in (0.0, CONTACT_GAP_S):
        pw = PluginWorld(sc, 0, contact_gap_s=gap)
        mujoco.mj_resetData(pw.model, pw.data)
        pw.data.qpos[pw.qadr[0]] = 10.0
        mujoco.mj_forward(pw.model, pw.data)
        pw.data.qfrc_applied[pw.dof[0]] = 60.0  # pushed into the wall, rebounds, pushed again
        touching = 0
        for _ in range(20):
            mujoco.mj_step(pw.model, pw.data, nstep=100)
            touching += pw.monitor_state().in_contact
        counts[gap] = pw.monitor_state().counts["walls"]
        assert touching > 0
    assert counts[0.0] >= counts[CONTACT_GAP_S] >= 1


def test_bad_configs_are_refused(library):
    sc = _scenario()
    with pytest.raises(ValueError, match="unknown attribute"):
        NO.add_monitor_plugin(_spec(sc), {"walls": "x"})
    with pytest.raises(ValueError, match="whitespace"):
        NO.monitor_config(["wall east"], [])
    spec = _spec(sc)
    NO.add_obstacle_plugin(spec, "o", {"mocap_body": "no_such_body", "start": "0 0"})
    with pytest.raises(ValueError, match="no mocap body named 'no_such_body'"):
        spec.compile()  # compiling makes a data: the plugin's init reads the attributes
    m = PluginWorld(sc, 0).model
    with pytest.raises(ValueError, match=r"not a ubvms\.monitor"):
        NO.monitor_state(m, mujoco.MjData(m), 0)
