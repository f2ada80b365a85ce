"""The native fluid plugin "ubvms.fluid" (twin/physics/native/fluid.cc) against twin/physics/fluid.py.

Real MuJoCo and the library the package's install built. The worlds are composed here as
twin/physics/world.py composes them (pool + vehicle attached under "ubvms/", armatures from the
scenario's added mass), once without and once with the plugin instance on the hull.
"""

from __future__ import annotations

import copy
import math
import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest

from twin.physics import native
from twin.physics.fluid import AddedMassSplit, Current, Disturbance, FluidModel
from twin.physics.sim import Twin
from twin.physics.world import INTEGRATORS, POOL_XML, VEHICLE_PREFIX, VEHICLE_XML, rigid_body_inertia
from twin.rng import component_rng
from twin.scenario import Scenario, load_scenario

ROOT = Path(__file__).resolve().parent.parent
SCENARIO = ROOT / "scenarios" / "paper_curve_1obs.toml"
SCENE_XML = ROOT / "models" / "ubvms" / "scene.xml"
HULL = VEHICLE_PREFIX + "hull"
ROOT_JOINTS = tuple(VEHICLE_PREFIX + j for j in ("x", "y", "yaw"))

# Everything on: a time-varying current, the paper's sinusoids with phases, the random part.
ALL_ON = {
    "current.velocity_mps": [0.12, -0.05],
    "current.amplitude_mps": [0.08, 0.05],
    "current.period_s": 13.0,
    "disturbance.enabled": True,
    "disturbance.phase_rad": [0.3, -1.1, 2.0],
    "disturbance.random_std": [0.5, 0.4, 0.2],
    "disturbance.random_bandwidth_hz": 0.5,
}
# The paper's vehicle has all the anisotropic added mass in sway (a22r = 3.8 kg, a11r = 0);
# this one has a surge remainder instead (a11 = 5.5, a22 = 2.5 kg: a11r = 3, a22r = 0).
SURGE_HEAVY = {"vehicle.m11": 63.0, "vehicle.m22": 60.0}


@pytest.fixture(scope="module", autouse=True)
def _library() -> None:
    native.load()


def _scenario(**overrides: object) -> Scenario:
    return load_scenario(SCENARIO, dict(overrides))


def _spec(sc: Scenario) -> mujoco.MjSpec:
    """Pool + vehicle, as twin/physics/world.py composes them (no obstacles; the pool keeps its size)."""
    spec = mujoco.MjSpec.from_file(str(POOL_XML))
    spec.option.timestep = sc.physics.timestep_s
    spec.option.integrator = INTEGRATORS[sc.physics.integrator]
    frame = spec.worldbody.add_frame(pos=[0.0, 0.0, sc.pool.depth_m / 2])
    spec.attach(mujoco.MjSpec.from_file(str(VEHICLE_XML)), frame=frame, prefix=VEHICLE_PREFIX)
    return spec


def _root(model: mujoco.MjModel) -> tuple[list[int], list[int]]:
    """dof and qpos addresses of the root joints x, y, yaw."""
    return (
        [int(model.joint(j).dofadr[0]) for j in ROOT_JOINTS],
        [int(model.joint(j).qposadr[0]) for j in ROOT_JOINTS],
    )


def _compile(spec: mujoco.MjSpec, sc: Scenario) -> tuple[mujoco.MjModel, AddedMassSplit]:
    model = spec.compile()
    mass, izz, _ = rigid_body_inertia(model)
    split = AddedMassSplit.from_vehicle(sc.vehicle, mass, izz)
    dofs, _ = _root(model)
    model.dof_armature[dofs[0]] = split.a_iso
    model.dof_armature[dofs[1]] = split.a_iso
    model.dof_armature[dofs[2]] = split.a66
    return model, split


def _fluid(sc: Scenario, split: AddedMassSplit, seed: int = 0) -> FluidModel:
    """The twin's FluidModel, made as Twin.reset makes it."""
    return FluidModel(
        sc.vehicle,
        split,
        Current(sc.current),
        Disturbance(sc.disturbance, component_rng(seed, "disturbance")),
    )


def _worlds(sc: Scenario, seed: int = 0) -> tuple[mujoco.MjModel, mujoco.MjModel, FluidModel]:
    """(model without the plugin, model with it, the FluidModel both stand for)."""
    plain, split = _compile(_spec(sc), sc)
    fluid = _fluid(sc, split, seed)
    spec = _spec(sc)
    native.add_fluid_plugin(spec, HULL, native.fluid_config(fluid))
    with_plugin, split2 = _compile(spec, sc)
    assert split2 == split
    return plain, with_plugin, fluid


def _passive(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    """qfrc_passive for data's qpos, qvel, qacc and time, without touching qacc."""
    mujoco.mj_fwdPosition(model, data)
    mujoco.mj_fwdVelocity(model, data)
    return data.qfrc_passive.copy()


# --------------------------------------------------------------------------- (a) the force
@pytest.mark.parametrize("vehicle", [{}, SURGE_HEAVY], ids=["paper", "surge_remainder"])
def test_plugin_force_is_fluid_model_world_force(vehicle: dict) -> None:
    sc = _scenario(**ALL_ON, **vehicle)
    plain, model, fluid = _worlds(sc)
    assert fluid.disturbance._random and not fluid.current.still
    assert (fluid.a11r > 0) == bool(vehicle) and (fluid.a22r > 0) != bool(vehicle)
    inst = native.fluid_instance(model)
    adr = native.fluid_state_adr(model, inst)
    dofs, qadr = _root(model)
    d0, d1 = mujoco.MjData(plain), mujoco.MjData(model)
    rng = np.random.default_rng(7)
    offsets = np.random.default_rng(8)  # its own stream: the draws above are unchanged
    worst = 0.0
    for k in range(250):
        t = float(rng.uniform(0.0, 400.0))
        qpos = model.qpos0.copy()
        qpos[qadr] = rng.uniform([-5.0, -5.0, -20.0], [5.0, 5.0, 20.0])
        qvel = rng.normal(0.0, 0.5, model.nv)
        qvel[dofs] = rng.uniform([-1.0, -1.0, -2.0], [1.0, 1.0, 2.0])
        qacc = rng.normal(0.0, 1.0, model.nv)
        qacc[dofs] = rng.uniform([-3.0, -3.0, -6.0], [3.0, 3.0, 6.0])
        f_u, f_r = rng.uniform(-25.0, 25.0), rng.uniform(-3.0, 3.0)
        for d in (d0, d1):
            d.time, d.qpos[:], d.qvel[:], d.qacc[:] = t, qpos, qvel, qacc
        native.set_body_force(model, d1, inst, f_u, f_r)
        assert d1.plugin_state[adr + native.FLUID_STATE_FU] == f_u
        # A current offset on every other sample (twin.physics.fluid.Current.set_offset, the same step).
        ox, oy = offsets.uniform(-0.4, 0.4, 2) if k % 2 else (0.0, 0.0)
        native.set_current_offset(model, d1, inst, ox, oy)
        fluid.current.set_offset(ox, oy)
        assert d1.plugin_state[adr + native.FLUID_STATE_CURRENT_VY] == oy
        got = (_passive(model, d1) - _passive(plain, d0))[dofs]
        np.testing.assert_array_equal(d1.qacc, qacc)  # untouched: the plugin saw the qacc set above
        want = fluid.world_force(t, qpos[qadr[2]], *qvel[dofs], qacc[dofs[0]], qacc[dofs[1]], f_u, f_r)
        err = float(np.max(np.abs(got - np.asarray(want))))
        worst = max(worst, err)
        assert err <= 1e-9, (t, got, want)
    # And only on the root joints: every other dof's passive force is the plain model's.
    other = np.setdiff1d(np.arange(model.nv), dofs)
    np.testing.assert_array_equal(_passive(model, d1)[other], _passive(plain, d0)[other])
    print(f"max |plugin - FluidModel.world_force| = {worst:.3g}")


def test_body_force_state_is_zeroed_on_reset_and_copied() -> None:
    sc = _scenario()
    _, model, _ = _worlds(sc)
    inst = native.fluid_instance(model)
    assert int(model.plugin_statenum[inst]) == native.FLUID_NSTATE == 4
    d = mujoco.MjData(model)
    native.set_body_force(model, d, native.FLUID_INSTANCE, 4.0, -0.5)
    native.set_current_offset(model, d, native.FLUID_INSTANCE, 0.25, -0.125)
    adr = native.fluid_state_adr(model)
    dup = copy.copy(d)  # mj_copyData: the copy has its own plugin instance and the same state
    assert list(dup.plugin_state[adr : adr + 4]) == [4.0, -0.5, 0.25, -0.125]
    mujoco.mj_resetData(model, d)
    assert list(d.plugin_state[adr : adr + 4]) == [0.0, 0.0, 0.0, 0.0]
    # At rest at t = 0 (the paper's sinusoids are 0 there), heading 0: the body force, and the
    # damping and Munk moment of the water passing the hull at (0.25, -0.125) m/s.
    dofs, _ = _root(model)
    v = sc.vehicle
    ur, vr = -0.25, 0.125  # the hull's velocity relative to the water
    want = [4.0 - v.d11 * ur, -v.d22 * vr, -0.5 - (v.m22 - v.m11) * ur * vr]
    np.testing.assert_allclose(_passive(model, dup)[dofs], want, atol=1e-12)
    np.testing.assert_allclose(_passive(model, d)[dofs], [0.0, 0.0, 0.0], atol=1e-12)


# ---------------------------------------------------------------------- (b) a trajectory
# Fin frequencies (left, right) Hz from each time (s) on, and body forces (f_u N, f_r N m).
FIN_SCHEDULE = ((0.0, 16.0, 16.0), (4.0, 20.0, 6.0), (9.0, -4.0, 12.0), (13.0, 10.0, 10.0), (17.0, 0.0, 0.0))
BODY_FORCE = ((0.0, 0.0, 0.0), (6.0, 3.0, -0.4), (11.0, -2.0, 0.6), (15.0, 0.0, 0.0))


def _schedule_at(table: tuple, t: float) -> tuple[float, float]:
    row = table[0]
    for r in table:
        if t + 1e-9 >= r[0]:
            row = r
    return row[1], row[2]


@pytest.mark.parametrize("vehicle", [{}, SURGE_HEAVY], ids=["paper", "surge_remainder"])
def test_trajectory_with_plugin_matches_python_path(vehicle: dict) -> None:
    """20 s, Euler: the plugin inside mj_step against Twin.step's Python path (the force from
    the previous step's qacc written to qfrc_applied before every mj_step).

    Both start from the same "previous" acceleration: the one mj_forward gives at the initial
    state with the fluid force evaluated at qacc = 0, which is what the plugin's mj_forward does
    after mj_resetData. (Twin.reset's Python path starts from the fluid-free mj_forward
    acceleration instead; that first-step difference alone leaves ~1e-5 m after 20 s.)"""
    sc = _scenario(**ALL_ON, **vehicle)
    plain, model, fluid = _worlds(sc)
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    dofs, qadr = _root(model)
    fins = [model.actuator(VEHICLE_PREFIX + f).id for f in ("fin_left", "fin_right")]
    inst = native.fluid_instance(model)
    dt = model.opt.timestep
    chunk = round(0.1 / dt)  # the plugin run steps in chunks, as the twin does between events
    n_chunks = round(20.0 / (chunk * dt))

    def start(m: mujoco.MjModel) -> mujoco.MjData:
        d = mujoco.MjData(m)  # qacc = 0
        d.qpos[qadr] = [0.5, 1.0, 0.3]
        d.qvel[dofs] = [0.1, 0.05, 0.0]
        return d

    py, nat = start(plain), start(model)
    mujoco.mj_forward(model, nat)
    q, v, a = py.qpos, py.qvel, py.qacc
    py.qfrc_applied[dofs] = fluid.world_force(0.0, q[qadr[2]], *v[dofs], a[dofs[0]], a[dofs[1]])
    mujoco.mj_forward(plain, py)
    worst_pos = worst_yaw = 0.0
    for k in range(n_chunks):
        t = k * chunk * dt
        left, right = _schedule_at(FIN_SCHEDULE, t)
        f_u, f_r = _schedule_at(BODY_FORCE, t)
        for d in (py, nat):
            d.ctrl[fins] = [left, right]
        native.set_body_force(model, nat, inst, f_u, f_r)
        mujoco.mj_step(model, nat, nstep=chunk)
        for _ in range(chunk):
            q, v, a = py.qpos, py.qvel, py.qacc
            py.qfrc_applied[dofs] = fluid.world_force(
                py.time, q[qadr[2]], v[dofs[0]], v[dofs[1]], v[dofs[2]], a[dofs[0]], a[dofs[1]], f_u, f_r
            )
            mujoco.mj_step(plain, py)
        assert nat.time == pytest.approx(py.time, abs=1e-12)
        worst_pos = max(worst_pos, float(np.max(np.abs(nat.qpos[qadr[:2]] - py.qpos[qadr[:2]]))))
        worst_yaw = max(worst_yaw, abs(float(nat.qpos[qadr[2]] - py.qpos[qadr[2]])))
    assert py.time == pytest.approx(20.0)
    travelled = float(np.hypot(*(py.qpos[qadr[:2]] - [0.5, 1.0])))
    assert travelled > 2.0  # it swam
    assert py.ncon == 0 and nat.ncon == 0
    assert worst_pos <= 1e-6 and worst_yaw <= 1e-6, (worst_pos, worst_yaw)
    print(f"20 s: max position difference {worst_pos:.3g} m, yaw {worst_yaw:.3g} rad")


# -------------------------------------------------------------------- (c) scene.xml, surge
def _dof(model: mujoco.MjModel, local: str) -> int:
    """dof of a root joint: "x" in scene.xml, "ubvms/x" in a composed world."""
    name = (
        local if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, local) >= 0 else VEHICLE_PREFIX + local
    )
    return int(model.joint(name).dofadr[0])


def _surge_decay(
    model: mujoco.MjModel, u0: float, seconds: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Start at surge speed u0, heading 0, and coast: the times, the surge speeds (every step)
    and the final (x, y, yaw) velocities."""
    d = mujoco.MjData(model)
    dofs = [_dof(model, j) for j in ("x", "y", "yaw")]
    d.qvel[dofs[0]] = u0
    mujoco.mj_forward(model, d)
    ts, us = [0.0], [u0]
    for _ in range(round(seconds / model.opt.timestep)):
        mujoco.mj_step(model, d)
        ts.append(d.time)
        us.append(float(d.qvel[dofs[0]]))
    return np.array(ts), np.array(us), d.qvel[dofs].copy()


def _surge_inertia(model: mujoco.MjModel) -> float:
    """M[x, x]: the rigid mass plus the slide's armature (a_iso)."""
    d = mujoco.MjData(model)
    mujoco.mj_forward(model, d)
    full = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, d, full)
    dof = _dof(model, "x")
    return float(full[dof, dof])


def test_scene_xml_vehicle_coasts_to_a_stop_as_the_damping_says() -> None:
    model = mujoco.MjModel.from_xml_path(str(SCENE_XML))
    cfg = mujoco.MjSpec.from_file(str(SCENE_XML)).plugins[0].config
    sc = _scenario()
    v = sc.vehicle
    # The default scenario's vehicle, disturbance off: m11 is the rigid mass (no armature, no
    # surge remainder), a22 = m22 - m11 in sway, the Munk coefficient likewise.
    assert float(cfg["d11"]) == v.d11 and float(cfg["d22"]) == v.d22 and float(cfg["d33"]) == v.d33
    assert float(cfg["a22r"]) == pytest.approx(v.m22 - v.m11) == float(cfg["munk"])
    assert float(cfg["a11r"]) == 0.0 == float(cfg["a_iso"]) and cfg["disturbance"] == "0"
    m11 = _surge_inertia(model)
    assert m11 == pytest.approx(v.m11, abs=1e-9)
    ts, us, (_, vy, r) = _surge_decay(model, 0.3, 3.0)
    want = 0.3 * np.exp(-v.d11 * ts / v.m11)
    assert np.max(np.abs(us - want)) <= 0.002 * 0.3  # Euler's O(dt) against the closed form
    assert us[-1] < 0.3 * 0.07  # 3 s = 2.8 time constants
    assert abs(vy) < 1e-12 and abs(r) < 1e-12  # pure surge stays pure surge


def test_surge_inertia_is_armature_plus_remainder() -> None:
    """m11 = rigid mass + a11 with a11 = a_iso (slide armature) + a11r (the plugin's force from
    the previous step's acceleration): the decay follows m11, not the armature alone."""
    sc = _scenario(**SURGE_HEAVY, **{"disturbance.enabled": False})
    _, model, fluid = _worlds(sc)
    assert fluid.a11r == pytest.approx(3.0) and fluid.a_iso == pytest.approx(2.5)
    assert _surge_inertia(model) == pytest.approx(60.0, abs=1e-9)  # 57.5 rigid + 2.5 armature
    ts, us, (_, vy, r) = _surge_decay(model, 0.3, 3.0)
    want = 0.3 * np.exp(-sc.vehicle.d11 * ts / sc.vehicle.m11)
    assert np.max(np.abs(us - want)) <= 0.002 * 0.3
    # After 3 s, within 1 % of the closed form with m11 = 63 kg; 13 % off the armature's 60 kg.
    assert us[-1] == pytest.approx(want[-1], rel=0.01)
    assert us[-1] > 1.1 * 0.3 * math.exp(-sc.vehicle.d11 * 3.0 / 60.0)
    assert abs(vy) < 1e-12 and abs(r) < 1e-12


def test_view_check_compiles_and_steps_the_scene() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "twin.physics.native.view", "--check"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    assert "scene.xml: compiled" in out.stdout and "1 plugin instance" in out.stdout


# --------------------------------------------------------------------- (d) bad attributes
def _config() -> tuple[Scenario, dict[str, str]]:
    sc = _scenario(**ALL_ON)
    _, split = _compile(_spec(sc), sc)
    return sc, native.fluid_config(_fluid(sc, split))


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"d22": "abc"}, "attribute 'd22' = 'abc': not a number"),
        ({"d11": None}, "attribute 'd11' is missing (required)"),
        ({"d33": "-1"}, "attribute 'd33' = -1: must be >= 0"),
        ({"munk": "nan"}, "attribute 'munk' = 'nan': must be finite"),
        ({"dist_amp": "0.5 0.4"}, "attribute 'dist_amp' = '0.5 0.4': expected 3 numbers, got 2"),
        ({"dist_rw": None}, "attribute 'dist_rw' is missing (required) when dist_ramp is non-zero"),
        ({"dist_rphase": "1 2 3"}, "attributes 'dist_rw' and 'dist_rphase': 72 and 3 numbers"),
        ({"current_period": "0"}, "attribute 'current_period' = 0: must be > 0"),
        ({"disturbance": "2"}, "attribute 'disturbance' = 2: must be 0 or 1"),
        ({"body": "nowhere"}, "attribute 'body' = 'nowhere': no body of that name"),
        (
            {"body": "ubvms/arm_base"},
            "attribute 'body' = 'ubvms/arm_base' but the instance is attached to body 'ubvms/hull'",
        ),
    ],
)
def test_bad_attribute_is_a_clear_compile_error(change: dict, message: str) -> None:
    sc, cfg = _config()
    for k, v in change.items():
        if v is None:
            del cfg[k]
        else:
            cfg[k] = v
    spec = _spec(sc)
    native.add_fluid_plugin(spec, HULL, cfg)
    with pytest.raises(ValueError, match="plugin->init failed") as err:
        spec.compile()
    assert f"plugin 'ubvms.fluid' instance 'fluid': {message}" in str(err.value)


def test_plugin_on_the_wrong_body_is_a_clear_compile_error() -> None:
    sc, cfg = _config()
    spec = _spec(sc)
    native.add_fluid_plugin(spec, VEHICLE_PREFIX + "arm_base", cfg)
    with pytest.raises(ValueError, match="body 'ubvms/arm_base' is not a child of the world"):
        spec.compile()


def test_root_body_needs_the_planar_joints() -> None:
    sc, cfg = _config()
    spec = _spec(sc)
    body = spec.worldbody.add_body(name="boat")
    body.add_joint(name="bx", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[1, 0, 0])
    body.add_joint(name="byaw", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 0, 1])
    body.add_geom(size=[0.1, 0, 0], mass=1.0)
    native.add_fluid_plugin(spec, "boat", cfg, name="boat_fluid")
    with pytest.raises(ValueError, match=r"body 'boat' must have exactly three joints.*found 2"):
        spec.compile()


def test_add_fluid_plugin_rejects_unknown_names() -> None:
    sc, cfg = _config()
    with pytest.raises(ValueError, match="unknown attribute"):
        native.add_fluid_plugin(_spec(sc), HULL, {**cfg, "d44": "1"})
    with pytest.raises(ValueError, match="no body 'ubvms/keel'"):
        native.add_fluid_plugin(_spec(sc), VEHICLE_PREFIX + "keel", cfg)
    plain, _ = _compile(_spec(sc), sc)
    with pytest.raises(ValueError, match="no plugin instance 'fluid'"):
        native.fluid_instance(plain)


# ------------------------------------------------------------------- (e) the version check
def test_version_mismatch_is_refused_with_a_clear_message(monkeypatch: pytest.MonkeyPatch) -> None:
    assert native.load() == native.load()  # idempotent
    monkeypatch.setattr(native, "_loaded", None)
    monkeypatch.setattr(native, "_header_version", lambda lib: 3_003_000)
    running = mujoco.mj_versionString()
    with pytest.raises(native.PluginLibraryError) as err:
        native.load()
    assert str(err.value) == (
        f"libubvms_plugins.so was built against MuJoCo 3.3.0, running {running}: "
        "reinstall with pip install -e ."
    )


def test_library_for_another_mujoco_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    """After a MuJoCo upgrade the library does not even load: it needs the old libmujoco."""

    def cdll(path: str) -> None:
        raise OSError("libmujoco.so.4.0.1: cannot open shared object file: No such file or directory")

    monkeypatch.setattr(native, "_loaded", None)
    monkeypatch.setattr(native.ctypes, "CDLL", cdll)
    with pytest.raises(native.PluginLibraryError, match=r"built against MuJoCo 4\.0\.1, running "):
        native.load()


def test_missing_library_is_a_clear_error(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setattr(native, "_loaded", None)
    monkeypatch.setenv(native.LIBRARY_ENV, str(tmp_path / "libubvms_plugins.so"))
    with pytest.raises(native.PluginLibraryError, match=r"not found .*reinstall with pip install -e \."):
        native.load()


def test_version_text() -> None:
    assert native._version_text(4_001_000) == "4.1.0"
    assert native._version_text(3_003_007) == "3.3.7"
    assert native._version_text(330) == "3.3.0"
    assert native._header_version(native.ctypes.CDLL(str(native.load()))) == mujoco.mj_version()


# ------------------------------------------------- (f) the current offset: a step / gust fault
# Moving water for the offset to add to (a steady and an oscillating current, the disturbance
# with its random part), and an initial velocity: tests/test_physics_chunks.py's hard case.
MOVING_WATER = {
    "vehicle.initial_state": [0.5, 0.2, 0.3, 0.2, 0.05, 0.1],
    "current.velocity_mps": [0.02, -0.01],
    "current.amplitude_mps": [0.01, 0.015],
    "current.period_s": 7.0,
    "disturbance.random_std": [0.3, 0.2, 0.05],
}
# Current offsets (vx, vy) m/s from each time (s) on: a step, a second step, back to none.
OFFSETS = ((0.0, 0.0, 0.0), (3.0, 0.12, -0.08), (6.0, -0.05, 0.1), (8.0, 0.0, 0.0))


def _twin(fluid: str, **overrides: object) -> Twin:
    return Twin(_scenario(**{"physics.fluid": fluid, **overrides}))


def _run(tw: Twin, chunks: list[int], offsets: tuple | None) -> np.ndarray:
    """Time and state after each chunk of physics steps, with the fins and body forces of (b)
    and, unless ``offsets`` is None, the current offsets of that table (set at chunk starts)."""
    out = []
    for n in chunks:
        t = tw.time
        tw.set_fin_frequencies(*_schedule_at(FIN_SCHEDULE, t))
        tw.set_body_force(*_schedule_at(BODY_FORCE, t))
        if offsets is not None:
            tw.set_current_offset(*_schedule_at(offsets, t))
        tw.advance_steps(n)
        out.append(np.r_[tw.time, tw.truth()])
    return np.array(out)


def _chunks(seconds: float, dt: float, seed: int = 5) -> list[int]:
    rng = np.random.default_rng(seed)
    chunks: list[int] = []
    while sum(chunks) < round(seconds / dt):
        chunks.append(int(rng.integers(1, 60)))
    return chunks


def test_current_offset_mid_run_plugin_matches_python_path() -> None:
    """10 s in chunks, the offset stepped at 3 s and 6 s and removed at 8 s: Twin in plugin mode
    against the Python reference, to tests/test_physics_chunks.py's 1e-9."""
    ref, tw = _twin("python", **MOVING_WATER), _twin("plugin", **MOVING_WATER)
    assert tw.native and not ref.native
    chunks = _chunks(10.0, tw.model.opt.timestep)
    want = _run(ref, chunks, OFFSETS)
    got = _run(tw, chunks, OFFSETS)
    assert tw.current_offset == ref.current_offset == (0.0, 0.0)  # OFFSETS ends with none
    np.testing.assert_allclose(got, want, rtol=0.0, atol=1e-9)
    # The offset acted: without it the run ends elsewhere.
    plain = _run(_twin("python", **MOVING_WATER), chunks, None)
    assert float(np.max(np.abs(plain[-1, 1:3] - want[-1, 1:3]))) > 0.05


@pytest.mark.parametrize(
    ("axis", "vehicle"),
    [("surge", {}), ("surge", SURGE_HEAVY), ("sway", {})],
    ids=["surge_paper", "surge_remainder", "sway_paper"],
)
@pytest.mark.parametrize("fluid", ["plugin", "python"])
def test_vehicle_at_rest_follows_a_current_step_as_the_damping_says(
    fluid: str, axis: str, vehicle: dict
) -> None:
    """At rest, heading 0.5 rad, fins off, no disturbance: a current step of 0.15 m/s along the
    heading (surge) or across it (sway). The water-relative velocity decays as in free coasting,
    so u(t) = V (1 - exp(-d11 t / m11)) (sway: d22, m22), with m11, m22 the full inertias: the
    rigid mass, the slides' armature a_iso and the remainder the fluid force applies from the
    previous step's acceleration. A step has no Froude-Krylov impulse: u starts from 0."""
    psi0, speed = 0.5, 0.15
    tw = _twin(
        fluid,
        **{"disturbance.enabled": False, "vehicle.initial_state": [0.0, 0.0, psi0, 0.0, 0.0, 0.0]},
        **vehicle,
    )
    v, split = tw.scenario.vehicle, tw.world.split
    assert tw.current.still
    heading = psi0 + (math.pi / 2 if axis == "sway" else 0.0)
    vx, vy = speed * math.cos(heading), speed * math.sin(heading)
    tw.set_fin_frequencies(0.0, 0.0)
    tw.set_current_offset(vx, vy)
    assert tw.current_offset == (vx, vy)
    assert tw.current(1.0) == (vx, vy, 0.0, 0.0)  # the velocity steps, its derivative does not
    ts, states = [0.0], [tw.truth()]
    every = round(0.02 / tw.model.opt.timestep)
    for _ in range(200):  # 4 s = 3.7 time constants, every 0.02 s
        tw.advance_steps(every)
        ts.append(tw.time)
        states.append(tw.truth())
    t, x = np.array(ts), np.array(states)
    assert t[-1] == pytest.approx(4.0)
    d, m, along, across = (v.d22, v.m22, 4, 3) if axis == "sway" else (v.d11, v.m11, 3, 4)
    want = speed * (1.0 - np.exp(-d * t / m))
    assert np.max(np.abs(x[:, along] - want)) <= 0.002 * speed  # Euler's O(dt), as (c)
    # The mass MuJoCo integrates alone (rigid + armature) would be visibly off where the
    # remainder is non-zero: the closed form tells them apart.
    armature_only = speed * (1.0 - np.exp(-d * t / (split.rigid_mass + split.a_iso)))
    if m - (split.rigid_mass + split.a_iso) > 1.0:
        assert np.max(np.abs(want - armature_only)) > 5 * 0.002 * speed
    # The world velocity approaches the current's, along it: within 3.5 % of it after 4 s.
    c, s = np.cos(x[:, 2]), np.sin(x[:, 2])
    world = np.c_[c * x[:, 3] - s * x[:, 4], s * x[:, 3] + c * x[:, 4]]
    np.testing.assert_allclose(world, want[:, None] * [vx / speed, vy / speed], atol=0.002 * speed)
    assert float(np.hypot(*(world[-1] - [vx, vy]))) < 0.035 * speed
    if axis == "surge":  # pure surge stays pure surge
        assert np.max(np.abs(x[:, across])) < 1e-12 and np.max(np.abs(x[:, 5])) < 1e-12
    else:  # the hull's yaw coupling (arm, mass off the yaw axis) stays small
        assert np.max(np.abs(x[:, across])) < 1e-4 * speed and np.max(np.abs(x[:, 5])) < 1e-3
    assert tw.contact_counts == {"obstacles": 0, "walls": 0}


@pytest.mark.parametrize("water", ["still", "moving"])
@pytest.mark.parametrize("fluid", ["plugin", "python"])
def test_zero_current_offset_is_bit_identical_to_none(fluid: str, water: str) -> None:
    """Setting the offset to (0, 0), or -0.0, now and then changes nothing, to the bit."""
    extra = MOVING_WATER if water == "moving" else {}
    a, b = _twin(fluid, **extra), _twin(fluid, **extra)
    assert a.current.still == (water == "still")
    chunks = _chunks(6.0, a.model.opt.timestep, seed=6)
    zeros = ((0.0, 0.0, 0.0), (2.0, -0.0, 0.0), (4.0, 0.0, -0.0))
    want = _run(a, chunks, None)
    got = _run(b, chunks, zeros)
    np.testing.assert_array_equal(got, want)
    assert b.current_offset == (0.0, 0.0)


@pytest.mark.parametrize("fluid", ["plugin", "python"])
def test_reset_zeroes_the_current_offset(fluid: str) -> None:
    tw = _twin(fluid, **MOVING_WATER)
    chunks = _chunks(3.0, tw.model.opt.timestep, seed=7)
    fresh = _run(_twin(fluid, **MOVING_WATER), chunks, None)
    tw.set_current_offset(0.2, -0.1)
    tw.advance(1.0)
    assert tw.current_offset == (0.2, -0.1)
    if fluid == "plugin":
        adr = native.fluid_state_adr(tw.model, tw.world.fluid_instance)
        assert list(tw.data.plugin_state[adr + 2 : adr + 4]) == [0.2, -0.1]
    tw.reset()
    assert tw.current_offset == (0.0, 0.0) and tw.current.offset == (0.0, 0.0)
    if fluid == "plugin":
        assert list(tw.data.plugin_state[adr + 2 : adr + 4]) == [0.0, 0.0]
    np.testing.assert_array_equal(_run(tw, chunks, None), fresh)
    for bad in ((math.nan, 0.0), (0.0, math.inf)):
        with pytest.raises(ValueError, match=r"set_current_offset: .*must be finite"):
            tw.set_current_offset(*bad)
    assert tw.current_offset == (0.0, 0.0)
