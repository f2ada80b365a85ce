"""The MJCF models: they compile, step cleanly, and carry the paper's numbers."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
from conftest import ROOT, SCENARIOS

from twin import Twin, load_scenario
from twin.physics import native
from twin.physics.sim import mujoco_warnings
from twin.physics.world import rigid_body_inertia
from twin.scenario import scenario_from_dict

RAW_SCENES = [ROOT / "models" / "ubvms" / "scene.xml", ROOT / "models" / "pool" / "pool.xml"]


@pytest.mark.parametrize("path", RAW_SCENES, ids=lambda p: p.parent.name + "/" + p.name)
def test_raw_scene_steps_10s_under_random_controls(path) -> None:
    native.load()  # scene.xml declares the fluid plugin (the vehicle floats in water)
    model = mujoco.MjModel.from_xml_path(str(path))
    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    lo, hi = model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1]
    steps = round(10.0 / model.opt.timestep)
    for k in range(steps):
        if k % 100 == 0 and model.nu:
            data.ctrl[:] = rng.uniform(lo, hi)
        mujoco.mj_step(model, data)
    assert mujoco_warnings(data) == {}
    assert np.all(np.isfinite(data.qpos))


@pytest.mark.parametrize("path", SCENARIOS, ids=lambda p: p.stem)
def test_scenario_world_steps_10s_under_random_fin_commands(path) -> None:
    tw = Twin(load_scenario(path))
    rng = np.random.default_rng(1)
    lim = tw.world.fins.max_hz
    for _ in range(50):
        tw.set_fin_frequencies(*rng.uniform(-lim, lim, size=2))
        tw.set_arm_targets(shoulder_yaw=rng.uniform(-0.5, 0.5), elbow=rng.uniform(-1.0, 0.0))
        tw.advance(0.2)
    assert tw.time == pytest.approx(10.0)
    assert tw.mujoco_warnings() == {}
    assert np.all(np.isfinite(tw.truth()))


def test_vehicle_totals_are_the_papers() -> None:
    tw = Twin(scenario_from_dict({"scenario": {"name": "t"}}))
    mass, izz, com = rigid_body_inertia(tw.model)
    assert mass == pytest.approx(57.5, abs=1e-9)  # 55 kg vehicle + 2.5 kg arm (Table 1)
    hull = tw.model.body("ubvms/hull").id
    arm_mass = tw.model.body_subtreemass[tw.model.body("ubvms/arm_base").id]
    assert arm_mass == pytest.approx(2.5, abs=1e-9)
    assert tw.model.body_mass[hull] == pytest.approx(55.0)
    # Ballasted: combined centre of mass at the body origin with the arm stowed.
    origin = tw.data.xpos[hull]
    assert np.linalg.norm(com - origin) < 1e-5
    full = np.zeros((tw.model.nv, tw.model.nv))
    mujoco.mj_fullM(tw.model, tw.data, full)
    dofs = [tw.model.joint(f"ubvms/{j}").dofadr[0] for j in ("x", "y", "yaw")]
    np.testing.assert_allclose(np.diag(full)[dofs], [57.5, 57.5, 1.15], atol=1e-9)
    assert 0.0 < izz < 1.15


def test_fin_map_gives_the_papers_top_speed_and_yaw_rate() -> None:
    sc = scenario_from_dict({"scenario": {"name": "t"}, "disturbance": {"enabled": False}})
    tw = Twin(sc)
    tw.set_fin_frequencies(20.0, 20.0)
    tw.advance(15.0)
    assert tw.truth()[3] == pytest.approx(0.43, rel=1e-3)  # Table 1: max linear velocity
    tw.reset()
    tw.set_fin_frequencies(-20.0, 20.0)  # right fin forward, left back: turn left (+r)
    tw.advance(5.0)
    x, y, psi, u, v, r = tw.truth()
    assert r == pytest.approx(0.89, rel=1e-3)  # Table 1: max steering rate
    assert math.hypot(x, y) < 0.02


def test_fin_thrust_builds_up_with_first_order_lag() -> None:
    sc = scenario_from_dict({"scenario": {"name": "t"}, "disturbance": {"enabled": False}})
    tw = Twin(sc)
    fins = tw.world.fins
    tw.set_fin_frequencies(10.0, 30.0)  # the right one is clipped to the 20 Hz limit
    tw.advance(fins.time_constant_s)
    left, right = tw.fin_thrusts()
    expected = 1.0 - math.exp(-1.0)
    assert left == pytest.approx(10.0 * fins.gain_n_per_hz * expected, rel=0.02)
    assert right == pytest.approx(20.0 * fins.gain_n_per_hz * expected, rel=0.02)
    tw.advance(10 * fins.time_constant_s)
    assert tw.fin_thrusts()[1] == pytest.approx(20.0 * fins.gain_n_per_hz, rel=1e-3)


def test_vertical_thrusters_and_flippers_are_idle_in_the_plane() -> None:
    sc = scenario_from_dict({"scenario": {"name": "t"}, "disturbance": {"enabled": False}})
    tw = Twin(sc)
    for name in ("thruster_fl", "thruster_fr", "thruster_rl", "thruster_rr", "flipper_left", "flipper_right"):
        act = tw.model.actuator(f"ubvms/{name}").id
        tw.data.ctrl[act] = tw.model.actuator_ctrlrange[act, 1]
    tw.advance(2.0)
    np.testing.assert_allclose(tw.truth(), 0.0, atol=1e-12)


def test_sites_for_sensors_exist_on_the_hull() -> None:
    tw = Twin(scenario_from_dict({"scenario": {"name": "t"}}))
    hull = tw.model.body("ubvms/hull").id
    for site in ("sonar", "marker", "fin_left", "fin_right", "gripper"):
        s = tw.model.site(f"ubvms/{site}")
        assert s.id >= 0
    assert tw.model.site("ubvms/marker").bodyid[0] == hull
    assert tw.model.site("ubvms/sonar").bodyid[0] == hull


def _still_water(integrator: str) -> dict:
    return {
        "scenario": {"name": "arm"},
        "physics": {"integrator": integrator},
        "disturbance": {"enabled": False},
        "vehicle": {"d11": 0.0, "d22": 0.0, "d33": 0.0},
    }


# Euler's explicit Coriolis terms leak momentum while the arm swings; RK4 conserves it.
@pytest.mark.parametrize(("integrator", "rel_tol"), [("euler", 0.15), ("rk4", 0.01)])
def test_moving_the_arm_moves_the_hull(integrator: str, rel_tol: float) -> None:
    """With no damping and no external force along x, momentum is conserved: unfolding the arm
    forward pushes the hull back by m_arm * (arm's shift relative to the hull) / m_total."""
    tw = Twin(scenario_from_dict(_still_water(integrator)))
    m, d = tw.model, tw.data
    hull, arm = m.body("ubvms/hull").id, m.body("ubvms/arm_base").id
    m_arm, m_total = m.body_subtreemass[arm], m.body_subtreemass[hull]
    rel0 = d.subtree_com[arm][0] - d.xpos[hull][0]
    tw.set_arm_targets(shoulder_pitch=-1.5, elbow=-2.5)  # reach forward
    tw.advance(4.0)
    rel = d.subtree_com[arm][0] - d.xpos[hull][0]
    expected = -m_arm * (rel - rel0) / m_total
    assert expected < -0.005  # the arm really moved forward
    assert tw.truth()[0] == pytest.approx(expected, rel=rel_tol)
    # Yaw: turning the arm's shoulder turns the hull the other way.
    tw.reset()
    tw.set_arm_targets(shoulder_pitch=-1.5, shoulder_yaw=1.2)
    tw.advance(4.0)
    assert tw.truth()[2] < -0.01


def test_the_models_defaults_agree_everywhere() -> None:
    """One source per number: the planar parameters are controllers.model.ModelParams' defaults;
    the scenario's [vehicle] defaults, the MJCF's fluid-plugin configuration (scene.xml) and the
    compiled model agree with them, and the fins' values read from ubvms.xml without MuJoCo
    (what autopilot_config uses) are the compiled model's."""
    import xml.etree.ElementTree as ET

    from controllers.model import ModelParams
    from twin import autopilot_config
    from twin.scenario import VehicleConfig
    from twin.scenario.model_file import SCENE_XML, model_file_fins

    paper = ModelParams()
    assert (paper.m11, paper.m22, paper.m33, paper.d11, paper.d22, paper.d33) == (
        57.5,
        61.3,
        1.15,
        53.0,
        58.0,
        3.1,
    )
    vehicle = VehicleConfig()
    for k in ("m11", "m22", "m33", "d11", "d22", "d33"):
        assert getattr(vehicle, k) == getattr(paper, k), k
    config = {
        c.get("key"): c.get("value") for c in ET.parse(SCENE_XML).getroot().iter("config")
    }  # the fluid plugin's instance in scene.xml
    assert float(config["d11"]) == paper.d11 and float(config["d22"]) == paper.d22
    assert float(config["d33"]) == paper.d33
    assert float(config["a22r"]) == pytest.approx(paper.m22 - paper.m11, abs=1e-12)  # sway added mass
    assert float(config["munk"]) == pytest.approx(paper.m22 - paper.m11, abs=1e-12)  # Munk coefficient
    tw = Twin(scenario_from_dict({"scenario": {"name": "t"}}))
    mass, _, _ = rigid_body_inertia(tw.model)
    assert float(config["a_iso"]) == pytest.approx(paper.m11 - mass, abs=1e-9)  # no surge added mass
    assert float(config["a11r"]) == 0.0
    assert model_file_fins() == tw.world.fins  # the XML's numbers are what MuJoCo compiles
    sc = load_scenario(ROOT / "scenarios" / "paper_curve_1obs.toml")
    cfg = autopilot_config(sc)
    world = Twin(sc).world.fins
    assert (cfg.fins.gain_n_per_hz, cfg.fins.lever_arm_m, cfg.fins.max_hz) == (
        world.gain_n_per_hz,
        world.lever_arm_m,
        world.max_hz,
    )
    assert cfg.model == paper  # the controller's model is the plant's unless a scenario says otherwise
    changed = load_scenario(
        ROOT / "scenarios" / "paper_curve_1obs.toml",
        {"vehicle.fin_gain_n_per_hz": 0.6, "vehicle.fin_lever_arm_m": 0.15, "vehicle.fin_max_hz": 18.0},
    )
    cfg2, fins2 = autopilot_config(changed), Twin(changed).world.fins
    assert (cfg2.fins.gain_n_per_hz, cfg2.fins.lever_arm_m, cfg2.fins.max_hz) == (0.6, 0.15, 18.0)
    assert (fins2.gain_n_per_hz, fins2.lever_arm_m, fins2.max_hz) == (0.6, 0.15, 18.0)
